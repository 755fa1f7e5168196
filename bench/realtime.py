"""``rrma-bench realtime``: the wall-clock runner on the simulated world, tick timing.

Runs :class:`core.runner.RealtimeRunner` (100 Hz, ``time.perf_counter``
deadlines) with the full loop — simulated array → localization → controller →
simulated arm and the motor over CAN — propelling the capsule, and reports the
tick compute time (localization + control + commands: p50/p99/max ms), the
whole loop including the world's physics step, and missed ticks (a tick that
ends after the next deadline). Targets: tick p99 ≤ 5 ms, no missed ticks over
5 minutes. ``--record DIR`` records the run as the console does (the Foxglove views
included) and reports the frames recorded against the ticks run, and the size;
``--foxglove [PORT]`` also serves it live (console.foxglove_live) to a subscriber of every
channel in a process of its own; ``--compare-recording N`` runs N interleaved rounds of
"off", "record" and "record+live", and ``--alternate-recording`` one run with the
recorder and the live view fed in alternate blocks: the recording's impact on the loop
(:mod:`bench.recording_impact`).
"""

from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import time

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
#: ms: sys.setswitchinterval (rrma-console: 1 ms)
SWITCH_MS = bounded(0.1, 100, "ms")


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


def realtime_system(args, mode: str, record=None):
    """The console's stack (hardware.system.build_system, real-time runner) on a seeded
    simulated world, propelling in ``mode``."""
    from core.control_types import OperatorParams
    from core.schedules import Mode
    from hardware.config import SimConfig, SystemConfig
    from hardware.sim.trial import operator_heading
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
    from bench.propulsion import parse_modes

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
            from bench import recording_impact

            return recording_impact.run(args, mode)
        out = one_run(args, mode, getattr(args, "record", None),
                      getattr(args, "foxglove", None))
    finally:
        sys.setswitchinterval(old_switch)
    _report(out, mode, args)
    return 0


def one_run(args, mode: str, record_dir: str | None, live_port: int | None) -> dict:
    """One run of ``args.duration`` s: recorded into ``record_dir`` (None: not) and served
    live on ``live_port`` (None: not; 0: any free port) to a subscriber of every channel
    in a process of its own; the runner's statistics, the recording's and the client's."""
    from core.control_types import Command, CommandKind

    record = None
    if record_dir:
        from core.recording import default_recording_path

        record = default_recording_path(record_dir, prefix=f"realtime-{mode}")
    client = None
    with realtime_system(args, mode, record) as system:
        runner, ctl, world = system.runner, system.controller, system.world
        if live_port is not None:
            client = _live_client(system, live_port)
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
            "switch_interval_ms": sys.getswitchinterval() * 1e3,
        }
        if client is not None:
            out["foxglove_live"] = _client_result(client)
    if record is not None:
        out["recording"] = _recorded(record, out["ticks"])
    return out


def _live_client(system, port: int) -> subprocess.Popen:
    """Serve ``system`` live (console.foxglove_live, loopback) and start a subscriber of
    every channel (console.foxglove_client) in a process of its own, as a Foxglove app
    beside the console would be; returns once it has subscribed."""
    from console.foxglove_live import serve_system

    live = serve_system(system, "127.0.0.1", port)
    proc = subprocess.Popen([sys.executable, "-m", "console.foxglove_client", live.url],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    ready, _w, _x = select.select([proc.stdout], [], [], 30.0)
    if not ready or "ready" not in proc.stdout.readline():
        proc.kill()
        raise RuntimeError(f"the Foxglove client did not subscribe to {live.url}")
    return proc


def _client_result(proc: subprocess.Popen) -> dict:
    """What the subscriber received (its JSON line), once told to stop."""
    try:
        text, _ = proc.communicate(input="", timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return {"error": "the Foxglove client did not stop"}
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {"error": f"client exit {proc.returncode}"}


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
    emit_report(txt, out, args.json, default=_nan_none)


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
