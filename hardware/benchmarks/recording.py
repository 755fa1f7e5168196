"""Recording write rate, file size per minute, 100 Hz pacing and replay start-up time.

Three measurements on a synthetic session (80-sensor frames of a moving capsule with
Earth field and sensor noise, plus a full controller snapshot per tick):

1. *throughput*: ``--minutes`` of 100 Hz data written as fast as possible → ticks/s,
   MB/s, MB per minute of session, max queue depth, dropped messages, worst flush;
2. *paced*: ``--paced-seconds`` at 100 Hz wall-clock → the caller's cost per tick
   (p50/p99/max µs: the control loop never waits for the disk), dropped frames;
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
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.cli.args import bounded, input_file, output_dir, output_file
from core.control_types import ControllerState, OperatorParams, Snapshot
from core.layout import grid_positions
from core.magnetics import dipole_field
from core.recording import Recorder, RecordingReader
from core.types import CapsuleEstimate, MagFrame
from hardware.provenance import source_provenance

HELP = "recording: MCAP write rate, MB per minute, 100 Hz pacing, replay start-up time"

PERIOD_S = 0.01  # 100 Hz, the array's rate (paper Sec. IV-A)
EARTH_T = np.array([2.0e-5, 0.0, -4.4e-5])  # T, typical mid-latitude Earth field (estimate)
NOISE_T = 0.3e-6  # T, 1-σ sensor noise, ~2 LSB of the AK8963 (0.15 µT/LSB, datasheet)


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
            forces={"f_p": np.array([0.05, 0, 0]), "f_l": np.array([0, 0.01, 0]),
                    "f_r": np.array([0, 0, -0.3])},
            tick_ms=1.2, loop_hz=100.0,
            truth={"capsule_position": p_c.tolist(), "twist_deg": 1.0},
        )
        return frame, snap


def _write_session(path: Path, ticks: int, compression: str, fsync: bool, desc: str,
                   progress: bool = True) -> dict:
    sess = SyntheticSession()
    rec = Recorder(path, metadata={"benchmark": "rrma-bench recording"},
                   compression=compression, fsync=fsync, provenance=source_provenance())
    rec.write_layout(sess.pos, background=np.broadcast_to(EARTH_T, (sess.n, 3)),
                     capsule_moment=0.93, actuator_moment=67.7, period=PERIOD_S)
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


def _paced(path: Path, seconds: float, compression: str, fsync: bool) -> dict:
    sess = SyntheticSession(1)
    ticks = int(round(seconds / PERIOD_S))
    pre = [sess.tick(k) for k in range(min(ticks, 500))]  # synthesis is not the loop's cost
    rec = Recorder(path, compression=compression, fsync=fsync, provenance=source_provenance())
    cost = np.zeros(ticks)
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
        rec.write_frame(frame)
        rec.write_snapshot(snap)
        cost[k] = time.perf_counter() - c0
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
_FILES = ("throughput.mcap", "paced.mcap", "replay.mcap", "replay-crashed.mcap")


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
        if args.minutes > 0:
            ticks = int(round(args.minutes * 60 / PERIOD_S))
            st = _write_session(base / "throughput.mcap", ticks, args.compression, args.fsync,
                                "throughput")
            res["throughput"] = {
                "session_minutes": args.minutes,
                "ticks": ticks,
                "messages": st["messages"],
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
        if args.paced_seconds > 0:
            res["paced_100hz"] = _paced(base / "paced.mcap", args.paced_seconds,
                                        args.compression, args.fsync)
        if args.replay_file:
            path = Path(args.replay_file)
            res["replay_file"] = {"file": args.replay_file, "file_mb": path.stat().st_size / 1e6,
                                  "finished": _time_open_seek(path)}
        elif args.replay_minutes > 0:
            path = base / "replay.mcap"
            ticks = int(round(args.replay_minutes * 60 / PERIOD_S))
            st = _write_session(path, ticks, args.compression, False, "replay file")
            res["replay"] = {"session_minutes": args.replay_minutes,
                             "file_mb": st["bytes"] / 1e6,
                             "finished": _time_open_seek(path)}
            cut = base / "replay-crashed.mcap"
            with open(path, "rb") as src, open(cut, "wb") as dst:
                shutil.copyfileobj(src, dst)
                dst.truncate(int(path.stat().st_size * 0.9))
            res["replay"]["crashed_90pct"] = _time_open_seek(cut)
    finally:
        if not args.keep:
            _clean(base, created)
    _print(res)
    if args.json:
        text = json.dumps(res, indent=2)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text)
    return 0


def _check_paths(args) -> None:
    """The recording to time is readable, before any measurement (RecordingError, a
    ValueError naming the file: a one-line error); output paths are checked by their
    argparse types."""
    if args.replay_file:
        with RecordingReader(args.replay_file):
            pass


def _print(res: dict) -> None:
    out = sys.stderr
    if "throughput" in res:
        t = res["throughput"]
        print(f"throughput ({res['compression']}, fsync={res['fsync']}): "
              f"{t['ticks_per_s']:.0f} ticks/s = {t['realtime_factor']:.1f}x real time, "
              f"{t['write_mb_per_s']:.2f} MB/s; {t['mb_per_session_minute']:.2f} MB per minute "
              f"of 100 Hz session; queue max {t['queue_high_water']}, dropped {t['dropped']}, "
              f"worst flush {t['flush_ms_max']:.1f} ms", file=out)
    if "paced_100hz" in res:
        p = res["paced_100hz"]
        print(f"paced 100 Hz, {p['seconds']:.0f} s: frames missing {p['frames_missing']}, "
              f"in order {p['in_order_no_gaps']}, dropped {p['dropped']}, queue max "
              f"{p['queue_high_water']}; caller cost per tick p50 {p['caller_us_p50']:.0f} µs, "
              f"p99 {p['caller_us_p99']:.0f} µs, max {p['caller_us_max']:.0f} µs", file=out)
    for key in ("replay", "replay_file"):
        if key not in res:
            continue
        r = res[key]
        for k in ("finished", "crashed_90pct"):
            if k not in r:
                continue
            x = r[k]
            print(f"replay {r.get('session_minutes', x['duration_s'] / 60):.0f} min "
                  f"({r['file_mb']:.0f} MB), {k}: open "
                  f"{x['open_s']:.3f} s, seek+first snapshot {x['seek_first_snapshot_s']:.3f} s,"
                  f" total to first frame {x['open_seek_first_frame_s']:.3f} s "
                  f"(indexed={x['indexed']})", file=out)
