"""``rrma-bench realtime``: the wall-clock runner on the simulated world, tick timing.

Runs :class:`core.runner.RealtimeRunner` (100 Hz, ``time.perf_counter`` deadlines) with
the full loop — simulated array → localization → controller → simulated arm and the
motor over CAN — propelling the capsule, and reports the tick compute time (localization
+ control + commands: p50/p99/max ms), the whole loop including the world's physics
step, missed ticks (a tick that ends after the next deadline), how often the capsule was
lost and found again, and the capsule search off the tick (core.localization.search: its
compute times, late adoptions). Targets: tick p99 ≤ 3 ms, max ≤ 20 ms, no missed ticks
over 5 minutes, the capsule lost and found at least once. ``--record DIR`` records the
run as the console does (the Foxglove views included) and reports the frames recorded
against the ticks run, and the size; ``--foxglove [PORT]`` also serves it live
(console.foxglove_live) to a subscriber of every channel in a process of its own;
``--compare-recording N`` runs N interleaved rounds of "off", "record" and
"record+live", and ``--alternate-recording`` one run with the recorder and the live view
fed in alternate blocks: the recording's impact on the loop
(:mod:`bench.recording_impact`); the loop itself is :mod:`bench.realtime_loop`.
"""

from __future__ import annotations

import sys

from bench import recording_impact
from bench.propulsion import parse_modes
from bench.realtime_loop import nan_none, one_run
from core.cli.args import SEED, bounded, emit_report, output_dir, output_file

HELP = "real-time runner on the simulated world: tick p50/p99 (ms) and missed ticks"


#: wall-clock seconds: the run lasts exactly this long (target 300 = 5 min; 1 h at most:
#: a longer soak is a loop of these)
DURATION_S = bounded(0.1, 3600, "s")
#: SCHED_FIFO priorities on Linux
RT_PRIORITY = bounded(1, 99, integer=True)
#: --foxglove PORT (0: any free port) and the rounds of --compare-recording
LIVE_PORT = bounded(0, 65535, integer=True)
ROUNDS = bounded(1, 50, integer=True)
#: s between blindings of the simulated array (0: never) and how long each lasts
LOSE_EVERY_S = bounded(0, 3600, "s")
BLIND_S = bounded(0.01, 10, "s")
#: ms: sys.setswitchinterval (rrma-console: 1 ms)
SWITCH_MS = bounded(0.1, 100, "ms")


def add_arguments(p) -> None:
    p.add_argument("--duration", type=DURATION_S, default=60.0, metavar="S",
                   help=f"wall-clock seconds to run, in {DURATION_S} (default 60; target: "
                   "300 = 5 min)")
    p.add_argument("--tube", default="intestine", help="tube name (long tube: no early end)")
    p.add_argument("--lose-capsule-every", type=LOSE_EVERY_S, default=60.0, metavar="S",
                   help=f"every S wall seconds, blind the simulated array for "
                   f"--blind-s so that the capsule is lost and found again by the global "
                   f"search, in {LOSE_EVERY_S} (default 60; 0: never)")
    p.add_argument("--blind-s", type=BLIND_S, default=0.3, metavar="S",
                   help=f"how long each blinding lasts, in {BLIND_S} (default 0.3: shorter "
                   "than the controller's 1 s to a localization FAULT)")
    p.add_argument("--mode", default="rrma", help="dma, crma or rrma (any case)")
    p.add_argument("--seed", type=SEED, default=0, help=f"world seed, in {SEED} (default 0)")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write the results as JSON ('-': stdout); its directory must exist")
    p.add_argument("--can", default="virtual", choices=("inline", "virtual"),
                   help="CAN transport to the simulated motor: virtual (python-can's threaded "
                        "virtual bus, default: a peer with its own thread like a real drive) or "
                        "inline (the peer answers inside send())")
    p.add_argument("--rt-priority", type=RT_PRIORITY, default=None, metavar="N",
                   help=f"run the loop thread SCHED_FIFO at priority N, in {RT_PRIORITY} (Linux, "
                   "needs the privilege)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--switch-interval-ms", type=SWITCH_MS, default=1.0, metavar="MS",
                   help=f"the interpreter's thread switch interval, in {SWITCH_MS} (default "
                   "1 ms, as rrma-console sets it: a tick never waits long for the GIL that "
                   "the recorder's writer thread or the world's peers hold; Python's own "
                   "default is 5)")
    p.add_argument("--record", metavar="DIR", type=output_dir(), default=None,
                   help="record the session into DIR (MCAP, with the Foxglove views, as the "
                   "console does) and report the frames recorded")
    p.add_argument("--foxglove", nargs="?", const=0, default=None, type=LIVE_PORT,
                   metavar="PORT", help=f"also serve the run live over the Foxglove WebSocket "
                   f"protocol on PORT, in {LIVE_PORT} (loopback; default 0: any free port) to "
                   "a subscriber of every channel in a process of its own, and report what it "
                   "received")
    p.add_argument("--compare-recording", type=ROUNDS, default=None, metavar="N",
                   help=f"N rounds, in {ROUNDS}, of three interleaved runs of --duration s: "
                   "not recording, recording, recording + the live Foxglove view with a "
                   "subscriber; tick p99 per condition and paired differences "
                   "(bench/recording_impact.py)")
    p.add_argument("--alternate-recording", action="store_true",
                   help="one run of --duration s, recording + the live view (with a "
                   "subscriber) fed in alternate 2-s blocks: tick and loop p50/p99 of the "
                   "on and off blocks, and their p99 difference per 20-s segment")


def run(args) -> int:
    DURATION_S.check("--duration", args.duration)
    if args.rt_priority is not None:
        RT_PRIORITY.check("--rt-priority", args.rt_priority)
    (mode,) = parse_modes(args.mode)[:1]
    switch = getattr(args, "switch_interval_ms", None)
    if switch is not None:
        SWITCH_MS.check("--switch-interval-ms", switch)
    old_switch = sys.getswitchinterval()
    try:
        if switch is not None:
            sys.setswitchinterval(switch / 1e3)
        if getattr(args, "compare_recording", None) or getattr(args, "alternate_recording",
                                                                False):
            return recording_impact.run(args, mode)
        out = one_run(args, mode, getattr(args, "record", None),
                      getattr(args, "foxglove", None))
    finally:
        sys.setswitchinterval(old_switch)
    _report(out, mode, args)
    return 0


def _report(out: dict, mode: str, args) -> None:
    txt = (f"rrma-bench realtime — {out['ticks']} ticks in {out['wall_seconds']:.1f} s "
           f"({mode.upper()}, tube {args.tube}): tick p50 {out['tick_ms_p50']:.2f} ms, p99 "
           f"{out['tick_ms_p99']:.2f} ms, max {out['tick_ms_max']:.2f} ms; loop (with world "
           f"physics) p99 {out['loop_ms_p99']:.2f} ms, max {out['loop_ms_max']:.2f} ms; "
           f"missed ticks {out['missed_ticks']}; capsule lost {out['capsule_lost']}×, found "
           f"again {out['capsule_found_again']}×; capsule search ({out['search']['where']}) "
           f"{out['search']['jobs']}× ≤ {out['search']['compute_ms_max']:.0f} ms, "
           f"{out['search']['late']} late; "
           f"final state {out['final_state']} {out['final_reason'] or ''}")
    if "recording" in out:
        r = out["recording"]
        txt += (f"; recorded {r['frames']} frames of {r['ticks']} ticks "
                f"({100 * (r['frames_fraction'] or 0):.1f} %), {r['file_mb']:.1f} MB "
                f"({r['mb_per_minute'] or 0:.1f} MB/min)")
    emit_report(txt, out, args.json, default=nan_none)
