"""The real-time loop of ``rrma-bench realtime`` and of its recording-impact designs
(:mod:`bench.recording_impact`): the console's stack on a seeded simulated world, one timed
run of it, and a live Foxglove subscriber in a process of its own. Times in s unless a
name says ``_ms``.
"""

from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import time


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
                    "initial_heading": operator_heading(world.truth().capsule_axis_dir)},
        params=OperatorParams(mode=Mode.parse(mode)),
        record=record, record_metadata={"tool": "rrma-bench realtime"},
    )


def run_for(runner, duration: float, progress: bool, array=None, lose_every_s: float = 0.0,
            blind_s: float = 0.3) -> float:
    """Run the loop thread for ``duration`` wall seconds (a progress bar); wall time.
    With the simulated ``array`` and ``lose_every_s`` > 0: blind it for ``blind_s`` every
    ``lose_every_s`` s (the first halfway through the first interval)."""
    from tqdm import tqdm

    n_total = int(round(duration / runner.period))
    bar = tqdm(total=n_total, desc="realtime", unit="tick", file=sys.stderr,
               disable=not progress, mininterval=1.0)
    wall0 = time.perf_counter()
    blind_at = wall0 + 0.5 * lose_every_s if array is not None and lose_every_s > 0 else None
    with runner:
        done = 0
        while done < n_total and runner.running:
            time.sleep(0.05)
            if blind_at is not None and time.perf_counter() >= blind_at:
                array.blind(True)
                time.sleep(blind_s)
                array.blind(False)
                blind_at += lose_every_s
            now = min(runner.stats.ticks, n_total)
            bar.update(now - done)
            done = now
    bar.close()
    return time.perf_counter() - wall0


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
            client = live_client(system, live_port)
        found = FoundCount()
        ctl.subscribe(found)
        ctl.submit(Command(CommandKind.START, client="rrma-bench"))
        lose = float(getattr(args, "lose_capsule_every", 0.0) or 0.0)
        wall = run_for(runner, args.duration, not args.no_progress, world.array, lose,
                       float(getattr(args, "blind_s", 0.3)))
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
            "targets": {"tick_ms_p99_max": 3.0, "tick_ms_max_max": 20.0, "missed_ticks": 0,
                        "lost_and_found_min": 1},
            "capsule_lost": found.lost, "capsule_found_again": found.found_again,
            "lose_capsule_every_s": lose,
            **system.localizer.offload_stats(),
            "loop_ms_max": max(runner.stats.loop_ms[1:], default=float("nan")),
            "error": None if runner.error is None else repr(runner.error),
            "rt_priority": args.rt_priority,
            "rt_priority_error": runner.rt_priority_error,
            "switch_interval_ms": sys.getswitchinterval() * 1e3,
        }
        if client is not None:
            out["foxglove_live"] = client_result(client)
    if record is not None:
        out["recording"] = recorded(record, out["ticks"])
    return out


class FoundCount:
    """Counts, from the snapshots (the loop thread), how often the localization lost the
    capsule after having it, and how often it found it again."""

    def __init__(self) -> None:
        self.lost = 0
        self.found_again = 0
        self._had = False
        self._lost = False

    def __call__(self, snap) -> None:
        ok = snap.estimate is not None and bool(snap.estimate.ok)
        if ok:
            if self._lost:
                self.found_again += 1
            self._had, self._lost = True, False
        elif self._had and not self._lost:
            self.lost += 1
            self._lost = True


def live_client(system, port: int) -> subprocess.Popen:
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


def client_result(proc: subprocess.Popen) -> dict:
    """What the subscriber received (its JSON line), once told to stop."""
    try:
        text, _ = proc.communicate(input="", timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return {"error": "the Foxglove client did not stop"}
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {"error": f"client exit {proc.returncode}"}


def recorded(path, ticks: int) -> dict:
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


def nan_none(v):
    return None if isinstance(v, float) and not math.isfinite(v) else str(v)
