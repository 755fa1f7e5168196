"""``rrma-bench realtime``: the wall-clock runner on the simulated world, tick timing.

Runs :class:`core.runner.RealtimeRunner` (100 Hz, ``time.perf_counter``
deadlines) with the full loop — simulated array → localization → controller →
simulated arm and the motor over CAN — propelling the capsule, and reports the
tick compute time (localization + control + commands: p50/p99/max ms), the
whole loop including the world's physics step, and missed ticks (a tick that
ends after the next deadline). Targets: tick p99 ≤ 5 ms, no missed ticks over
5 minutes. ``--record DIR`` records the run as the console does (the Foxglove views
included) and reports the frames recorded against the ticks run, and the size.
"""

from __future__ import annotations

import json
import math
import sys
import time

from core.cli.args import SEED, bounded, output_dir, output_file

HELP = "real-time runner on the simulated world: tick p50/p99 (ms) and missed ticks"


#: wall-clock seconds: the run lasts exactly this long (target 300 = 5 min; 1 h at most:
#: a longer soak is a loop of these)
DURATION_S = bounded(0.1, 3600, "s")
#: SCHED_FIFO priorities on Linux
RT_PRIORITY = bounded(1, 99, integer=True)


def add_arguments(p) -> None:
    p.add_argument("--duration", type=DURATION_S, default=60.0, metavar="S",
                   help=f"wall-clock seconds to run, in {DURATION_S} (default 60; target: "
                   "300 = 5 min)")
    p.add_argument("--tube", default="intestine", help="tube name (long tube: no early end)")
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
    p.add_argument("--record", metavar="DIR", type=output_dir(), default=None,
                   help="record the session into DIR (MCAP, with the Foxglove views, as the "
                   "console does) and report the frames recorded")


def realtime_system(args, mode: str, record=None):
    """The console's stack (hardware.system.build_system, real-time runner) on a seeded
    simulated world, propelling in ``mode``."""
    from core.control_types import OperatorParams
    from core.schedules import Mode
    from hardware.benchmarks.propulsion import operator_heading
    from hardware.config import SimConfig, SystemConfig
    from hardware.sim.world import SimWorld
    from hardware.system import build_system

    world = SimWorld(tube=args.tube, seed=args.seed)
    config = SystemConfig(sim=SimConfig(tube=args.tube, seed=args.seed, motor_link=args.can))
    return build_system(
        config, runner="realtime", world=world, rt_priority=args.rt_priority,
        controller={"stuck_time": 1e6,
                    "initial_heading": operator_heading(world.truth()["capsule_axis"])},
        params=OperatorParams(mode=Mode.parse(mode)),
        record=record, record_metadata={"tool": "rrma-bench realtime"},
    )


def _run_for(runner, duration: float, progress: bool) -> float:
    """Run the loop thread for ``duration`` wall seconds (a progress bar); wall time."""
    from tqdm import tqdm

    n_total = int(round(duration / runner.period))
    bar = tqdm(total=n_total, desc="realtime", unit="tick", file=sys.stderr,
               disable=not progress, mininterval=1.0)
    wall0 = time.perf_counter()
    with runner:
        done = 0
        while done < n_total and runner.running:
            time.sleep(0.2)
            now = min(runner.stats.ticks, n_total)
            bar.update(now - done)
            done = now
    bar.close()
    return time.perf_counter() - wall0


def run(args) -> int:
    DURATION_S.check("--duration", args.duration)
    if args.rt_priority is not None:
        RT_PRIORITY.check("--rt-priority", args.rt_priority)
    from core.control_types import Command, CommandKind
    from hardware.benchmarks.propulsion import parse_modes

    (mode,) = parse_modes(args.mode)[:1]
    record = None
    if getattr(args, "record", None):
        from core.recording import default_recording_path

        record = default_recording_path(args.record, prefix=f"realtime-{mode}")
    with realtime_system(args, mode, record) as system:
        runner, ctl, world = system.runner, system.controller, system.world
        ctl.submit(Command(CommandKind.START, client="rrma-bench"))
        wall = _run_for(runner, args.duration, not args.no_progress)
        snap = ctl.snapshot
        out = {
            "tool": "rrma-bench realtime",
            "tube": args.tube, "mode": mode.upper(), "seed": args.seed, "can": args.can,
            "duration_s": wall,
            "period_s": runner.period,
            **runner.stats.summary(),
            "final_state": str(snap.state) if snap else None,
            "final_reason": snap.reason if snap else None,
            "sim_seconds": world.t,
            "wall_seconds": wall,
            "realtime_factor": world.t / wall if wall > 0 else None,
            "targets": {"tick_ms_p99_max": 5.0, "missed_ticks": 0},
            "error": None if runner.error is None else repr(runner.error),
            "rt_priority": args.rt_priority,
            "rt_priority_error": runner.rt_priority_error,
        }
    if record is not None:
        out["recording"] = _recorded(record, out["ticks"])
    _report(out, mode, args)
    return 0


def _report(out: dict, mode: str, args) -> None:
    txt = (f"rrma-bench realtime — {out['ticks']} ticks in {out['wall_seconds']:.1f} s "
           f"({mode.upper()}, tube {args.tube}): tick p50 {out['tick_ms_p50']:.2f} ms, p99 "
           f"{out['tick_ms_p99']:.2f} ms, max {out['tick_ms_max']:.2f} ms; loop (with world "
           f"physics) p99 {out['loop_ms_p99']:.2f} ms; missed ticks {out['missed_ticks']}; "
           f"final state {out['final_state']} {out['final_reason'] or ''}")
    if "recording" in out:
        r = out["recording"]
        txt += (f"; recorded {r['frames']} frames of {r['ticks']} ticks "
                f"({100 * (r['frames_fraction'] or 0):.1f} %), {r['file_mb']:.1f} MB "
                f"({r['mb_per_minute'] or 0:.1f} MB/min)")
    if args.json == "-":
        print(txt, file=sys.stderr)
        json.dump(out, sys.stdout, indent=1, default=_nan_none)
        sys.stdout.write("\n")
    else:
        print(txt)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=1, default=_nan_none)


def _recorded(path, ticks: int) -> dict:
    """What the recording of the run holds: frames (of the loop's ticks), messages, size."""
    from core.recording import RecordingReader

    with RecordingReader(path) as rd:
        counts = rd.message_counts()
        t0, t1 = rd.time_range
    frames = counts.get("/array/frame", 0)
    size = path.stat().st_size
    return {"file": str(path), "frames": frames, "ticks": ticks,
            "frames_fraction": frames / ticks if ticks else None,
            "messages": sum(counts.values()), "file_mb": size / 1e6,
            "mb_per_minute": size / 1e6 / ((t1 - t0) / 60.0) if t1 > t0 else None}


def _nan_none(v):
    return None if isinstance(v, float) and not math.isfinite(v) else str(v)
