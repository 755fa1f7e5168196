"""Recording write rate, file size per minute, 100 Hz pacing and replay start-up time.

Three measurements on a synthetic session (80-sensor frames of a moving capsule with
Earth field and sensor noise, plus a full controller snapshot per tick, the arm base and
a 30 cm tube for the 3--D scene):

1. *throughput*: ``--minutes`` of 100 Hz data written as fast as possible → ticks/s,
   MB/s, MB per minute of session, max queue depth, dropped messages, worst flush —
   with the Foxglove views (transforms, scene, pose, log) and, for comparison, without
   them (``throughput_no_foxglove``; ``--no-foxglove`` skips the first);
2. *paced*: ``--paced-seconds`` at 100 Hz wall-clock → the caller's cost per tick
   (p50/p99/max µs: the control loop never waits for the disk), dropped frames, and the
   compute time of a stand-in tick (≈ 0.7 ms of numpy field evaluations, as the
   localizer does) while the writer thread encodes: p50/p99 ms with the Foxglove views
   and without them (``paced_100hz_no_foxglove``): the views' impact on the loop;
3. *replay*: a ``--replay-minutes`` recording (30 by default) → time to open it,
   seek to the middle and get the first snapshot there (target < 2 s), for the
   finished file (indexed) and for a copy cut at 90 % (a crashed session: linear
   index walk).

``--replay-file FILE`` times an existing recording instead: one that cannot be read is a
one-line error before any measurement; a damaged one is timed, with a warning line
saying what could not be read.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.cli.args import bounded, emit_report, input_file, output_dir, output_file
from core.control_types import ControllerState, ForceSplit, OperatorParams, Snapshot
from core.layout import grid_positions
from core.magnetics import dipole_field
from core.recording import Recorder, RecordingReader
from core.types import CapsuleEstimate, MagFrame, SimTruth
from hardware.provenance import source_provenance

HELP = "recording: MCAP write rate, MB per minute, 100 Hz pacing, replay start-up time"

PERIOD_S = 0.01  # 100 Hz, the array's rate (paper Sec. IV-A)
EARTH_T = np.array([2.0e-5, 0.0, -4.4e-5])  # T, typical mid-latitude Earth field (estimate)
NOISE_T = 0.3e-6  # T, 1-σ sensor noise, ~2 LSB of the AK8963 (0.15 µT/LSB, datasheet)


def _truth(t: float, p_c: np.ndarray, m_dir: np.ndarray, roll: float) -> SimTruth:
    """A simulated session's ground truth (every field, as the world records it) for the
    capsule at ``p_c`` (m) with the moment along ``m_dir``, rolled by ``roll`` (rad), on
    the 30 cm tube along x from x = −0.2 m."""
    s = float(p_c[0]) + 0.2
    return SimTruth(
        t_s=t, capsule_position_m=p_c, capsule_axis_dir=np.array([1.0, 0.0, 0.0]),
        capsule_moment_dir=m_dir, s_m=s, progress_fraction=(s - 0.0175) / 0.265,
        speed_m_s=0.0025, lateral_offset_m=1e-4, lateral_speed_m_s=0.0, yaw_rad=0.01,
        yaw_rate_rad_s=0.0, roll_rad=roll, roll_rate_rad_s=math.pi * math.cos(t),
        twist_rad=0.3 * roll, twist_rate_rad_s=0.3 * math.pi * math.cos(t),
        peak_twist_rad=0.3 * math.pi, twist_limit_exceeded=False, normal_force_N=0.11,
        normal_bottom_N=0.1, normal_top_N=0.01, normal_side_N=0.0, twist_constriction_N=0.0,
        friction_N=0.004, friction_axial_N=0.003, film_axial_N=0.001, nose_force_N=0.002,
        friction_torque_N_m=2e-5, slip_m_s=0.01, env_resistance_N=0.0,
        magnetic_force_N=np.array([0.004, 0.0, -0.3]), magnetic_force_axial_N=0.004,
        magnetic_torque_axial_N_m=1e-4, magnetic_torque_yaw_N_m=1e-6, pole_slip_count=0,
        lag_rad=0.2, lumen_radius_m=0.012, synchronous=True, finished=False,
    )


class SyntheticSession:
    """Frames and snapshots of a capsule moving at 2.5 mm/s, 10 cm above the array."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.pos = grid_positions()
        self.n = len(self.pos)

    def tick(self, k: int) -> tuple[MagFrame, Snapshot]:
        t = k * PERIOD_S
        p_c = np.array([-0.2 + 0.0025 * t, 0.0, 0.10])
        roll = 2 * math.pi * 0.5 * math.sin(t)
        m_c = 0.93 * np.array([0.0, math.cos(roll), math.sin(roll)])
        b = dipole_field(self.pos, p_c, m_c) + EARTH_T
        b = b + self.rng.normal(0.0, NOISE_T, b.shape)
        frame = MagFrame(seq=k, t=t, readings=b, valid=np.ones(self.n, bool))
        est = CapsuleEstimate(
            t=t, position=p_c + self.rng.normal(0, 1e-3, 3), moment_dir=m_c / 0.93,
            axis=np.array([1.0, 0.0, 0.0]), moment=0.93, residual_rms_T=2e-7,
            position_std_m=1e-3, ok=True, info={"iterations": 3},
        )
        p_a = p_c + np.array([0.0, 0.0, 0.15])
        snap = Snapshot(
            t=t, tick=k, state=ControllerState.PROPELLING, reason="", params=OperatorParams(),
            estimate=est, heading=np.array([1.0, 0.0, 0.0]), actuator_target=p_a,
            actuator_axis=np.array([0.98, 0.0, 0.17]), theta_ax=2 * math.pi * t,
            actuator_actual=p_a + 1e-4, motor_angle_deg=360.0 * t, travelled_m=0.0025 * t,
            speed_m_s=0.0025, net_roll_turns=0.01,
            forces=ForceSplit(np.array([0.05, 0, 0]), np.array([0, 0.01, 0]),
                              np.array([0, 0, -0.3])),
            tick_ms=1.2, loop_hz=100.0,
            truth=_truth(t, p_c, m_c / 0.93, roll),
        )
        return frame, snap

    def write_static(self, rec: Recorder) -> None:
        """The layout and the scene geometry (arm base, a straight 30 cm tube)."""
        rec.write_layout(self.pos, background=np.broadcast_to(EARTH_T, (self.n, 3)),
                         capsule_moment=0.93, actuator_moment=67.7, period=PERIOD_S)
        s = np.linspace(0.0, 0.3, 301)
        line = np.stack([s - 0.2, 0.0 * s, 0.0 * s + 0.10], axis=1)
        rec.write_geometry(arm_base=[0.45, 0.35, 0.0], tube=(line, np.full(len(s), 0.012)))


def _tick_work(pos: np.ndarray) -> None:
    """A stand-in for the control loop's compute (≈ 0.7 ms: field evaluations, as the
    localizer's fit does)."""
    for k in range(40):
        dipole_field(pos, np.array([0.001 * k, 0.0, 0.1]), np.array([0.0, 0.93, 0.0]))


def _write_session(path: Path, ticks: int, compression: str, fsync: bool, desc: str,
                   progress: bool = True, foxglove: bool = True) -> dict:
    sess = SyntheticSession()
    rec = Recorder(path, metadata={"benchmark": "rrma-bench recording"},
                   compression=compression, fsync=fsync, provenance=source_provenance(),
                   foxglove=foxglove)
    sess.write_static(rec)
    t0 = time.perf_counter()
    it = range(ticks)
    if progress:
        it = tqdm(it, desc=desc, unit="tick", file=sys.stderr, leave=False)
    for k in it:
        frame, snap = sess.tick(k)
        while not rec.write_frame(frame, snap.actuator_actual, [0, 0, 67.7]):
            if rec.error:
                raise RuntimeError(rec.error)
            time.sleep(0.001)  # as fast as possible, but never drop: wait for the writer
        while not rec.write_snapshot(snap):
            if rec.error:
                raise RuntimeError(rec.error)
            time.sleep(0.001)
    st = rec.close(timeout=600)
    wall = time.perf_counter() - t0
    if st["error"]:
        raise RuntimeError(st["error"])
    st["wall_s"] = wall
    return st


def _paced(path: Path, seconds: float, compression: str, fsync: bool,
           foxglove: bool = True) -> dict:
    sess = SyntheticSession(1)
    ticks = int(round(seconds / PERIOD_S))
    pre = [sess.tick(k) for k in range(min(ticks, 500))]  # synthesis is not the loop's cost
    rec = Recorder(path, compression=compression, fsync=fsync, provenance=source_provenance(),
                   foxglove=foxglove)
    sess.write_static(rec)
    cost = np.zeros(ticks)
    work = np.zeros(ticks)
    late = 0
    t0 = time.perf_counter()
    for k in range(ticks):
        deadline = t0 + k * PERIOD_S
        now = time.perf_counter()
        if deadline > now:
            time.sleep(deadline - now)
        elif now - deadline > PERIOD_S:
            late += 1
        frame, snap = pre[k % len(pre)]
        frame = MagFrame(seq=k, t=k * PERIOD_S, readings=frame.readings, valid=frame.valid)
        c0 = time.perf_counter()
        _tick_work(sess.pos)
        c1 = time.perf_counter()
        rec.write_frame(frame)
        rec.write_snapshot(snap)
        cost[k] = time.perf_counter() - c1
        work[k] = c1 - c0
    st = rec.close()
    with RecordingReader(path) as rd:
        seqs = [m.data["seq"] for m in rd.iter("/array/frame")]
    return {
        "seconds": seconds,
        "frames_written": len(seqs),
        "frames_missing": ticks - len(seqs),
        "in_order_no_gaps": seqs == list(range(ticks)),
        "dropped": st["dropped"],
        "queue_high_water": st["queue_high_water"],
        "caller_us_p50": float(np.percentile(cost, 50) * 1e6),
        "caller_us_p99": float(np.percentile(cost, 99) * 1e6),
        "caller_us_max": float(cost.max() * 1e6),
        "tick_work_ms_p50": float(np.percentile(work, 50) * 1e3),
        "tick_work_ms_p99": float(np.percentile(work, 99) * 1e3),
        "foxglove": foxglove,
        "foxglove_messages": st["foxglove_messages"],
        "writer_cpu_ms_per_s": st["writer_cpu_s"] * 1e3 / seconds,
        "late_ticks": late,
        "flush_ms_max": st["flush_ms_max"],
    }


def _time_open_seek(path: Path) -> dict:
    t0 = time.perf_counter()
    rd = RecordingReader(path)
    rd.layout()  # what the console's replay reads first (sensor positions)
    t_open = time.perf_counter() - t0
    t_lo, t_hi = rd.time_range
    mid = 0.5 * (t_lo + t_hi)
    snap = rd.seek(mid)
    t_seek = time.perf_counter() - t0 - t_open
    frame = next(rd.frames(start=mid), None)
    total = time.perf_counter() - t0
    problems = [str(p) for p in rd.problems]
    out = {
        "open_s": t_open,
        "seek_first_snapshot_s": t_seek,
        "open_seek_first_frame_s": total,
        "indexed": rd.indexed,
        "truncated": rd.truncated,
        "duration_s": t_hi - t_lo,
        "snapshot_t": None if snap is None else snap.t,
        "frame_t": None if frame is None else frame.t,
        "unreadable": rd.unreadable,
        "problems": problems,
    }
    rd.close()
    if problems:
        more = f"; +{len(problems) - 1} more" if len(problems) > 1 else ""
        print(f"rrma-bench recording: warning: {path}: damaged ({problems[0]}{more}); "
              "timed what could be read", file=sys.stderr)
    return out


#: session minutes of the throughput and replay tests: 2 h ≈ 2 GB on disk at the measured
#: 11–17 MB per minute (0 skips the test)
MINUTES = bounded(0, 120, "min")
#: the paced test runs in real time: 10 min at most (0 skips it)
PACED_S = bounded(0, 600, "s")
#: the files this benchmark writes in --dir (removed afterwards unless --keep)
_FILES = ("throughput.mcap", "throughput-nofox.mcap", "paced.mcap", "replay.mcap",
          "replay-crashed.mcap")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=MINUTES, default=1.0,
                   help=f"session length for the throughput test, in {MINUTES} (default 1)")
    p.add_argument("--paced-seconds", type=PACED_S, default=10.0,
                   help=f"wall-clock 100 Hz test length, in {PACED_S} (default 10; 0 to skip)")
    p.add_argument("--replay-minutes", type=MINUTES, default=30.0,
                   help=f"recording length for the replay start-up test, in {MINUTES} "
                   "(default 30; 0 skips)")
    p.add_argument("--replay-file", metavar="FILE", type=input_file(),
                   help="time the replay start-up on this recording instead of a synthetic one")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    p.add_argument("--fsync", action="store_true", help="fsync at every flush")
    p.add_argument("--no-foxglove", action="store_true",
                   help="only the project's channels (no Foxglove views): the recording as "
                   "before them")
    p.add_argument("--dir", metavar="DIR", type=output_dir(),
                   help="where to write (created if missing; default: a temporary folder)")
    p.add_argument("--keep", action="store_true", help="keep the files written")
    p.add_argument("--json", metavar="PATH|-", type=output_file(stdout=True),
                   help="write the results as JSON ('-': stdout); its directory must exist")


def _clean(base: Path, created: bool) -> None:
    """Remove what the run wrote: the whole folder if the run made it, else only its files
    (a --dir that already held other files keeps them)."""
    if created:
        shutil.rmtree(base, ignore_errors=True)
        return
    for name in _FILES:
        (base / name).unlink(missing_ok=True)


def _throughput(path: Path, args, foxglove: bool) -> dict:
    ticks = int(round(args.minutes * 60 / PERIOD_S))
    st = _write_session(path, ticks, args.compression, args.fsync,
                        "throughput" if foxglove else "throughput (no Foxglove)",
                        foxglove=foxglove)
    return {
        "session_minutes": args.minutes,
        "ticks": ticks,
        "foxglove": foxglove,
        "messages": st["messages"],
        "writer_cpu_ms_per_tick": st["writer_cpu_s"] * 1e3 / ticks,
        "foxglove_messages": st["foxglove_messages"],
        "wall_s": st["wall_s"],
        "ticks_per_s": ticks / st["wall_s"],
        "realtime_factor": ticks * PERIOD_S / st["wall_s"],
        "write_mb_per_s": st["bytes"] / 1e6 / st["wall_s"],
        "file_mb": st["bytes"] / 1e6,
        "mb_per_session_minute": st["bytes"] / 1e6 / args.minutes,
        "queue_high_water": st["queue_high_water"],
        "dropped": st["dropped"],
        "flush_ms_max": st["flush_ms_max"],
    }


def _replay(base: Path, args) -> dict:
    path = base / "replay.mcap"
    ticks = int(round(args.replay_minutes * 60 / PERIOD_S))
    st = _write_session(path, ticks, args.compression, False, "replay file",
                        foxglove=not args.no_foxglove)
    out = {"session_minutes": args.replay_minutes, "file_mb": st["bytes"] / 1e6,
           "finished": _time_open_seek(path)}
    cut = base / "replay-crashed.mcap"
    with open(path, "rb") as src, open(cut, "wb") as dst:
        shutil.copyfileobj(src, dst)
        dst.truncate(int(path.stat().st_size * 0.9))
    out["crashed_90pct"] = _time_open_seek(cut)
    return out


def _measure(base: Path, args, res: dict) -> None:
    """The measurements ``args`` asks for, into ``res``."""
    if args.minutes > 0:
        if not args.no_foxglove:
            res["throughput"] = _throughput(base / "throughput.mcap", args, True)
        res["throughput_no_foxglove"] = _throughput(base / "throughput-nofox.mcap", args, False)
    if args.paced_seconds > 0:
        for key, fox in (("paced_100hz", True), ("paced_100hz_no_foxglove", False)):
            if fox and args.no_foxglove:
                continue
            res[key] = _paced(base / "paced.mcap", args.paced_seconds, args.compression,
                              args.fsync, foxglove=fox)
    if args.replay_file:
        path = Path(args.replay_file)
        res["replay_file"] = {"file": args.replay_file, "file_mb": path.stat().st_size / 1e6,
                              "finished": _time_open_seek(path)}
    elif args.replay_minutes > 0:
        res["replay"] = _replay(base, args)


def run(args) -> int:
    MINUTES.check("--minutes", args.minutes)
    PACED_S.check("--paced-seconds", args.paced_seconds)
    MINUTES.check("--replay-minutes", args.replay_minutes)
    created = not args.dir or not Path(args.dir).exists()
    _check_paths(args)
    base = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="rrma-bench-rec-"))
    base.mkdir(parents=True, exist_ok=True)
    res: dict = {"compression": args.compression, "fsync": bool(args.fsync),
                 "cpu_count": os.cpu_count()}
    try:
        _measure(base, args, res)
    finally:
        if not args.keep:
            _clean(base, created)
    text = io.StringIO()
    _print(res, text)
    emit_report(text.getvalue().rstrip("\n"), res, args.json)
    return 0


def _check_paths(args) -> None:
    """The recording to time is readable, before any measurement (RecordingError, a
    ValueError naming the file: a one-line error); output paths are checked by their
    argparse types."""
    if args.replay_file:
        with RecordingReader(args.replay_file):
            pass


def _present(res: dict, *keys: str) -> list[dict]:
    return [res[k] for k in keys if k in res]


def _print(res: dict, out) -> None:
    """The measurements as text, written to ``out``."""
    for t in _present(res, "throughput", "throughput_no_foxglove"):
        fox = "with" if t["foxglove"] else "without"
        print(f"throughput ({res['compression']}, fsync={res['fsync']}, {fox} Foxglove views): "
              f"{t['ticks_per_s']:.0f} ticks/s = {t['realtime_factor']:.1f}x real time, "
              f"{t['write_mb_per_s']:.2f} MB/s; {t['mb_per_session_minute']:.2f} MB per minute "
              f"of 100 Hz session; queue max {t['queue_high_water']}, dropped {t['dropped']}, "
              f"worst flush {t['flush_ms_max']:.1f} ms; writer CPU "
              f"{t['writer_cpu_ms_per_tick']:.2f} ms per tick", file=out)
    for p in _present(res, "paced_100hz", "paced_100hz_no_foxglove"):
        print(f"paced 100 Hz, {p['seconds']:.0f} s, {'with' if p['foxglove'] else 'without'} "
              f"Foxglove views: frames missing {p['frames_missing']}, "
              f"in order {p['in_order_no_gaps']}, dropped {p['dropped']}, queue max "
              f"{p['queue_high_water']}; caller cost per tick p50 {p['caller_us_p50']:.0f} µs, "
              f"p99 {p['caller_us_p99']:.0f} µs, max {p['caller_us_max']:.0f} µs; tick work "
              f"p50 {p['tick_work_ms_p50']:.2f} ms, p99 {p['tick_work_ms_p99']:.2f} ms; "
              f"writer CPU {p['writer_cpu_ms_per_s']:.0f} ms per s", file=out)
    for r in _present(res, "replay", "replay_file"):
        for k, x in ((k, r[k]) for k in ("finished", "crashed_90pct") if k in r):
            print(f"replay {r.get('session_minutes', x['duration_s'] / 60):.0f} min "
                  f"({r['file_mb']:.0f} MB), {k}: open "
                  f"{x['open_s']:.3f} s, seek+first snapshot {x['seek_first_snapshot_s']:.3f} s,"
                  f" total to first frame {x['open_seek_first_frame_s']:.3f} s "
                  f"(indexed={x['indexed']})", file=out)
