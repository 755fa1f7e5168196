"""``rrma-bench sim``: the simulated world alone, open loop (contract 7).

The actuator is kept at the operating point (α, β, d of ``WorldParams``) over the
*true* capsule (:class:`hardware.sim.world.OpenLoop`), the motor follows the mode's
angle schedule, one sensor frame is read per 10 ms tick (unless ``--no-sensors``).
JSON (SI unless the key says otherwise): ``sim_seconds``, ``wall_seconds``,
``realtime_factor`` (sim s per wall s), ``cpu_seconds`` and ``realtime_factor_cpu`` (sim
s per CPU second of this process: the cost on one core, whatever else the machine runs),
plus ``tube``, ``mode``, ``seed``, ``ticks``, ``frames``, ``travelled_mm``,
``mean_speed_mm_s``, ``progress``, ``finished``, ``peak_twist_deg``, ``final_twist_deg``,
``synchronous_fraction``,
``per_tick_ms``, and (contract 11) ``lateral_offset_mm`` (time-mean signed offset of the
capsule centre from the centreline along t̂ × ẑ, to the right looking along the tube),
``max_abs_lateral_offset_mm``, ``max_yaw_deg`` (capsule axis vs the local tangent),
``mean_normal_load_N``, ``mean_yaw_deg``, ``world_overrides``; with ``--profile``,
``profile`` (a text summary also on stderr).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from core.cli.args import SEED, bounded, emit_report, operator_range, output_file
from hardware.sim.params import parse_overrides

HELP = "simulated world alone, open loop at the operating point: realtime factor (contract 7)"


#: simulated seconds: one tick … 1 h (≈ 50× real time here: ≈ 75 s of wall time)
DURATION_S = bounded(0.01, 3600, "s")
#: the open loop runs the console's operating ranges (core.control_types.OPERATOR_LIMITS)
THETA_AR_DEG = operator_range("theta_ar")
SPEED_DPS = operator_range("speed")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tube", default="colon155",
                        help="tube name (straight, colon155, intestine) or a .json/.csv/.npz file")
    parser.add_argument("--seed", type=SEED, default=0,
                        help=f"seed (tube shape, wall, sensors), in {SEED}")
    parser.add_argument("--mode", default="rrma", type=str.lower, choices=["dma", "crma", "rrma"],
                        help="actuation mode (default rrma)")
    parser.add_argument("--duration", type=DURATION_S, default=20.0,
                        help=f"simulated seconds, in {DURATION_S} (default 20)")
    parser.add_argument("--theta-ar-deg", type=THETA_AR_DEG, default=90.0,
                        help=f"RRMA half-range θ_ar, in {THETA_AR_DEG} (default 90)")
    parser.add_argument("--speed-dps", type=SPEED_DPS, default=360.0,
                        help=f"actuator speed, in {SPEED_DPS} (default 360)")
    parser.add_argument("--sensors", dest="sensors", action="store_true", default=True,
                        help="read one sensor frame per tick (default)")
    parser.add_argument("--no-sensors", dest="sensors", action="store_false",
                        help="skip the sensor frames")
    parser.add_argument("--set", dest="set_params", action="append", default=[],
                        metavar="NAME=VALUE",
                        help="a WorldParams field (repeatable), e.g. --set mu=0.02")
    parser.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                        help="write the JSON result ('-': stdout); its directory must exist")
    parser.add_argument("--profile", action="store_true",
                        help="profile with pyinstrument and print where the time goes")
    parser.add_argument("--no-progress", dest="progress", action="store_false", default=True,
                        help="no progress bar")


def _make_world(args):
    from pathlib import Path

    from hardware.sim.params import WorldParams
    from hardware.sim.tubes import TUBE_NAMES, load_tube
    from hardware.sim.world import SimWorld

    tube = args.tube
    if tube.lower() not in TUBE_NAMES:
        if Path(tube).suffix.lower() in (".json", ".csv", ".npz"):
            tube = load_tube(tube)
        else:
            raise ValueError(
                f"--tube must be one of {', '.join(TUBE_NAMES)} or a .json/.csv/.npz file, "
                f"got {args.tube!r}"
            )
    params = WorldParams().replace(**parse_overrides(getattr(args, "set_params", None)))
    return SimWorld(tube, params=params, seed=args.seed, sensors=args.sensors)


def _profiler(enabled: bool):
    """A pyinstrument profiler (not started) if asked for, else None."""
    if not enabled:
        return None
    try:
        import pyinstrument
    except ModuleNotFoundError:
        raise ValueError("--profile needs pyinstrument (pip install .[profile])") from None
    return pyinstrument.Profiler(interval=0.0005)


def _progress_bar(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="tick", file=sys.stderr, mininterval=0.5,
                leave=False)


def _run_ticks(loop, n: int, profiler, bar, lateral: list) -> tuple[int, int, float, float]:
    """Tick the open loop ``n`` times or until the capsule reaches the tube's end;
    returns (ticks, synchronous ticks, wall seconds and CPU seconds of the loop alone);
    ``lateral`` gets Σy, max|y| (m), Σχ, max|χ| (rad), ΣN (N) over the ticks."""
    world = loop.world
    if profiler is not None:
        profiler.start()
    w0, c0 = time.perf_counter(), time.process_time()
    ticks = sync_ticks = 0
    for i in range(n):
        loop.tick()
        ticks += 1
        sync_ticks += world.synchronous
        y, chi = world.y, world.chi
        lateral[0] += y
        lateral[1] = max(lateral[1], abs(y))
        lateral[2] += chi
        lateral[3] = max(lateral[3], abs(chi))
        lateral[4] += world._out.normal
        if bar is not None and (i & 63) == 63:
            bar.update(64)
        if world.finished or world.torn:
            break
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    if profiler is not None:
        profiler.stop()
    if bar is not None:
        bar.close()
    return ticks, sync_ticks, wall, cpu


def _result(args, loop, mode: str, s0: float, ticks: int, sync_ticks: int,
            times: tuple[float, float], lateral: list) -> dict:
    """The JSON of contracts 7 and 11 (SI unless the key says otherwise)."""
    world = loop.world
    tr = world.truth()
    sim_s = world.t
    k = max(ticks, 1)
    wall, cpu = times
    return {
        "tube": world.tube.name,
        "tube_length_m": world.tube.length,
        "mode": mode,
        "seed": args.seed,
        "sensors": world.array is not None,
        "sim_seconds": sim_s,
        "wall_seconds": wall,
        "realtime_factor": sim_s / wall if wall > 0 else math.inf,
        # the process's CPU time: what the loop costs on one core, whatever else runs
        "cpu_seconds": cpu,
        "realtime_factor_cpu": sim_s / cpu if cpu > 0 else math.inf,
        "ticks": ticks,
        "frames": loop.frames,
        "per_tick_ms": 1e3 * wall / max(ticks, 1),
        "travelled_mm": 1e3 * (world.s - s0),
        "mean_speed_mm_s": 1e3 * (world.s - s0) / sim_s if sim_s > 0 else 0.0,
        "progress": tr.progress_fraction,
        "finished": bool(tr.finished),
        "torn": bool(tr.torn),
        "peak_twist_deg": math.degrees(tr.peak_twist_rad),
        "final_twist_deg": math.degrees(tr.twist_rad),
        # contract 18: the wall's torque against what could hold it, its fibres, its squeeze
        "max_wall_torque_ratio": world.max_wall_torque_ratio,
        "max_fibre_strain": world.max_fibre_strain,
        "peak_constriction_N": world.peak_constriction,
        "synchronous_fraction": sync_ticks / max(ticks, 1),
        "lateral_offset_mm": 1e3 * lateral[0] / k,
        "max_abs_lateral_offset_mm": 1e3 * lateral[1],
        "mean_yaw_deg": math.degrees(lateral[2] / k),
        "max_yaw_deg": math.degrees(lateral[3]),
        "mean_normal_load_N": lateral[4] / k,
        "world_overrides": parse_overrides(getattr(args, "set_params", None)),
    }


def _summary(out: dict) -> str:
    """The run in one line."""
    return (f"{out['tube']} {out['mode']}: {out['sim_seconds']:.2f} sim s in "
            f"{out['wall_seconds']:.2f} wall s = {out['realtime_factor']:.1f}x real time "
            f"({out['realtime_factor_cpu']:.1f}x per CPU second); "
            f"travelled {out['travelled_mm']:.2f} mm, peak twist {out['peak_twist_deg']:.1f} deg, "
            f"lateral {out['lateral_offset_mm']:+.2f} mm "
            f"(max {out['max_abs_lateral_offset_mm']:.2f}), max yaw {out['max_yaw_deg']:.1f} deg, "
            f"mean N {1e3 * out['mean_normal_load_N']:.0f} mN")


def run(args) -> int:
    from core.schedules import Mode, ScheduleParams
    from hardware.sim.world import OpenLoop

    world = _make_world(args)
    sched = ScheduleParams(
        mode=Mode.parse(args.mode),
        theta_ar=math.radians(args.theta_ar_deg),
        speed=math.radians(args.speed_dps),
    )
    loop = OpenLoop(world, sched, dt=0.01)
    n = int(round(args.duration / loop.dt))
    s0 = world.s
    profiler = _profiler(args.profile)
    bar = _progress_bar(args.progress, n, f"sim {world.tube.name} {sched.mode}")
    lateral = [0.0] * 5
    ticks, sync_ticks, wall, cpu = _run_ticks(loop, n, profiler, bar, lateral)
    out = _result(args, loop, str(sched.mode), s0, ticks, sync_ticks, (wall, cpu), lateral)
    if profiler is not None:
        text = profiler.output_text(unicode=False, color=False)
        out["profile"] = text
        print(text, file=sys.stderr)
    emit_report(_summary(out), out, args.json)
    return 0
