"""``rrma-bench loop``: the console's loop process alone, no console and no browser (was
``python -m hardware.loop_process``; the baseline of ``bench/console_rate.py``).

Starts :class:`hardware.loop_process.LoopProcess` (its loop in a process of its own,
SCHED_FIFO by default, as the console runs it) on the simulated ``--tube``, propels in
``--mode`` with the stuck pause off for ``--seconds`` of wall time, closes it and reports
the runner's summary (ticks, tick p50/p99/max in ms, missed ticks).
"""

from __future__ import annotations

import dataclasses
import math
import time

from core.cli.args import bounded, emit_report, output_file

HELP = "the console's loop process alone (no console, no browser): tick p50/p99, missed ticks"

#: wall-clock seconds of propulsion (1 h at most: a longer soak is a loop of these)
SECONDS = bounded(1.0, 3600.0, "s")
#: SCHED_FIFO priority; 0: normal scheduling
RT_PRIORITY = bounded(0, 99, integer=True)


def add_arguments(p) -> None:
    p.add_argument("--seconds", type=SECONDS, default=60.0,
                   help=f"wall-clock seconds to propel, in {SECONDS} (default 60)")
    p.add_argument("--tube", default="intestine",
                   help="simulated tube (default intestine: 3 m, propelling all along)")
    p.add_argument("--mode", default="RRMA", choices=("DMA", "CRMA", "RRMA"))
    p.add_argument("--rt-priority", type=RT_PRIORITY, default=10, metavar="N",
                   help=f"SCHED_FIFO priority, in {RT_PRIORITY} (default 10, as the console; "
                   "0: normal scheduling)")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write the result as JSON ('-': stdout); its directory must exist")


def run(args) -> int:
    from core.control_types import Command, CommandKind, OperatorParams
    from hardware.config import load_config
    from hardware.loop_process import LoopProcess

    SECONDS.check("--seconds", args.seconds)
    RT_PRIORITY.check("--rt-priority", args.rt_priority)
    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, tube=args.tube))
    proc = LoopProcess(rt_priority=args.rt_priority or None, config=cfg,
                       controller={"stuck_time": 1e6},
                       params=OperatorParams(mode=args.mode))
    try:
        proc.start()
        proc.submit(Command(CommandKind.START, client="rrma-bench"))
        time.sleep(args.seconds)  # the measurement: the loop runs this long
        state = None if proc.snapshot is None else str(proc.snapshot.state)
    finally:
        proc.close()
    out = {"tool": "rrma-bench loop", "tube": args.tube, "mode": args.mode,
           "seconds": args.seconds, "final_state": state, "loop": proc.loop_summary()}
    loop = out["loop"]
    text = (f"loop process alone — {loop.get('ticks')} ticks in {args.seconds:g} s: tick p50 "
            f"{loop.get('tick_ms_p50', math.nan):.2f} ms, p99 "
            f"{loop.get('tick_ms_p99', math.nan):.2f} ms, max "
            f"{loop.get('tick_ms_max', math.nan):.1f} ms, missed {loop.get('missed_ticks')}; "
            f"final state {state}")
    emit_report(text, out, args.json)
    return 0
