"""``rrma-bench propulsion``: the closed loop headless, per actuation mode (contract 4).

Each run is one trial of :mod:`hardware.sim.trial` (:func:`~hardware.sim.trial.run_trial`:
a seeded simulated world → its array → our localizer → the controller → the simulated arm
and the motor through the CAN protocol, in simulated time), ended at the tube's end
(success), the time limit, a stuck pause or a fault. A mode's ``mean_speed_mm_s``
averages the runs' mean speeds over the successful runs (as the paper's Table I does).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable

import numpy as np

from core.cli.args import (
    SEED,
    Bounded,
    bounded,
    emit_report,
    operator_range,
    output_dir,
    output_file,
)
from core.control_types import OPERATOR_LIMIT_BY_FIELD
from core.schedules import Mode
from hardware.sim.can_link import CAN_KINDS  # the simulated motor's CAN transports
from hardware.sim.trial import default_time_limit, run_trial

HELP = "closed-loop propulsion study per mode (array → localization → controller → arm/CAN motor)"

#: the controller's modes, lower case: dma, crma, rrma and auto (the autopilot, issue 17)
ALLOWED_MODES = tuple(m.value.lower() for m in Mode)

# --------------------------------------------------------------------------- CLI


#: runs per mode: 10× the paper's 5; 3 modes × 50 runs on colon155 (≈ 37 CPU-s a run at
#: its default 465 s limit, 12.7× real time per CPU second) ≈ 1 h on 2 cores
TRIALS = bounded(1, 50, "runs", integer=True)
#: worker processes: more than this machine's CPUs only adds contention
JOBS = bounded(1, max(1, os.cpu_count() or 1), "processes", integer=True)
#: simulated seconds per run: one 100 Hz tick … 1 h (the cap of the default limit)
TIME_LIMIT_S = bounded(0.01, 3600, "s")
#: the stuck window; any value above the time limit never triggers (1e6 switches it off)
STUCK_TIME_S = bounded(1, 1e6, "s")


def add_common_arguments(p: argparse.ArgumentParser, trials_default: int,
                         trials: Bounded = TRIALS) -> None:
    p.add_argument("--modes", default="dma,crma,rrma",
                   help=f"comma-separated actuation modes among {', '.join(ALLOWED_MODES)} "
                        "(any case; auto: the autopilot)")
    p.add_argument("--trials", type=trials, default=trials_default,
                   help=f"runs per mode, in {trials} (default {trials_default})")
    p.add_argument("--tube", default="colon155",
                   help="tube name of hardware.sim.tubes (phantom, straight, colon155, intestine) "
                        "or a tube file (.json/.csv/.npz)")
    p.add_argument("--seed", type=SEED, default=0,
                   help=f"trial k uses world seed SEED+k; SEED in {SEED}")
    p.add_argument("--jobs", type=JOBS, default=min(2, os.cpu_count() or 1),
                   help=f"worker processes, in {JOBS} (default: 2, both cores)")
    p.add_argument("--time-limit", type=TIME_LIMIT_S, default=None, metavar="S",
                   help=f"simulated seconds per run, in {TIME_LIMIT_S} (default: 3 × tube "
                        "length at 1 mm/s, within [60, 3600] s)")
    for flag, field, default, what in _OPERATOR_FLAG_HELP:
        rng = operator_range(field)
        p.add_argument(flag, type=rng, default=default,
                       help=f"{what}, in {rng} (the console's range; default {default:g})")
    p.add_argument("--stuck-time-s", type=STUCK_TIME_S, default=30.0,
                   help=f"no 5 mm of progress for this long → stuck (ends the run); in "
                        f"{STUCK_TIME_S}, default 30")
    p.add_argument("--can", default="inline", choices=CAN_KINDS,
                   help="CAN transport to the simulated motor: inline (peer answers in send(), "
                        "default) or virtual (python-can's threaded virtual bus)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


#: (flag, OperatorParams field, default, help) of the operating point's flags
_OPERATOR_FLAG_HELP = (
    ("--theta-ar-deg", "theta_ar", 90.0, "RRMA θ_ar"),
    ("--alpha-deg", "alpha", 10.0, "α"),
    ("--beta-deg", "beta", 0.0, "β"),
    ("--d-mm", "d", 150.0, "capsule–actuator distance d"),
    ("--speed-dps", "speed", 360.0, "actuator speed"),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, trials_default=5)
    p.add_argument("--set", dest="set_params", action="append", default=[],
                   metavar="NAME=VALUE",
                   help="a WorldParams field of every run's world (repeatable; SI units as "
                        "the field's name says), e.g. --set twist_free_length_m=0.15")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write results as JSON ('-': stdout); its directory must exist")
    p.add_argument("--record", metavar="DIR", default=None, type=output_dir(),
                   help="write one MCAP recording per run into DIR (created if missing)")


def parse_modes(text: str) -> list[str]:
    modes = [m.strip().lower() for m in str(text).split(",") if m.strip()]
    bad = [m for m in modes if m not in ALLOWED_MODES]
    if not modes or bad:
        raise ValueError(
            f"--modes: unknown mode(s) {', '.join(bad) or repr(text)}; "
            f"allowed: {', '.join(ALLOWED_MODES)} (comma-separated, any case)"
        )
    return list(dict.fromkeys(modes))


def check_common(args, trials: Bounded = TRIALS) -> None:
    """The common flags' ranges again, for ``args`` not made by the parser (the parser's
    types check them already); ValueError names the flag, the value and the range."""
    trials.check("--trials", args.trials)
    JOBS.check("--jobs", args.jobs)
    SEED.check("--seed", args.seed)
    if args.time_limit is not None:
        TIME_LIMIT_S.check("--time-limit", args.time_limit)
    for flag, field in _OPERATOR_FLAGS:
        lim = OPERATOR_LIMIT_BY_FIELD[field]
        v = getattr(args, flag.lstrip("-").replace("-", "_"))
        if not lim.contains_si(lim.to_si(v)):
            unit = lim.label[lim.label.rfind("(") + 1:-1]
            raise ValueError(f"{flag} must be in [{lim.lo:g}, {lim.hi:g}] {unit} (the "
                             f"console's range: {lim.reason}), got {v}")
    STUCK_TIME_S.check("--stuck-time-s", args.stuck_time_s)


#: flag → OperatorParams field: the CLI checks the same table as the console's sliders
_OPERATOR_FLAGS = (("--theta-ar-deg", "theta_ar"), ("--alpha-deg", "alpha"),
                   ("--beta-deg", "beta"), ("--d-mm", "d"), ("--speed-dps", "speed"))


def operator_params(args, mode: str) -> dict:
    return {
        "mode": mode.upper(),
        "theta_ar": math.radians(args.theta_ar_deg),
        "alpha": math.radians(args.alpha_deg),
        "beta": math.radians(args.beta_deg),
        "d": args.d_mm * 1e-3,
        "speed": math.radians(args.speed_dps),
    }


# --------------------------------------------------------------------- the study


def run_specs(specs: list[dict], jobs: int, progress: bool, desc: str) -> list[dict]:
    """Run specs (in a spawn pool when jobs > 1), with a tqdm bar on stderr."""
    from tqdm import tqdm

    bar = tqdm(total=len(specs), desc=desc, unit="run", file=sys.stderr, disable=not progress)
    out: list[dict | None] = [None] * len(specs)
    try:
        if jobs <= 1 or len(specs) == 1:
            for i, s in enumerate(specs):
                out[i] = run_trial(s)
                bar.update(1)
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with ctx.Pool(min(jobs, len(specs))) as pool:
                for i, r in pool.imap_unordered(_indexed, list(enumerate(specs))):
                    out[i] = r
                    bar.update(1)
    finally:
        bar.close()
    return out  # type: ignore[return-value]


def _indexed(item):
    i, spec = item
    return i, run_trial(spec)


def summarize(runs: list[dict]) -> dict:
    ok = [r for r in runs if r["success"]]

    def mean(key, rs):
        v = [r[key] for r in rs if r.get(key) is not None]
        return float(np.mean(v)) if v else None

    return {
        "trials": len(runs),
        "success_rate": len(ok) / len(runs) if runs else 0.0,
        "mean_speed_mm_s": mean("mean_speed_mm_s", ok),
        "mean_speed_all_mm_s": mean("mean_speed_mm_s", runs),
        "peak_twist_deg": max((r["peak_twist_deg"] for r in runs), default=0.0),
        "mean_peak_twist_deg": mean("peak_twist_deg", runs),
        "twist_limit_exceeded_rate": (sum(bool(r.get("twist_limit_exceeded")) for r in runs)
                                      / len(runs) if runs else 0.0),
        "mean_abs_net_roll_turns": float(np.mean([abs(r["net_roll_turns"]) for r in runs])),
        "mean_loc_error_mm": mean("mean_loc_error_mm", runs),
        "mean_heading_error_deg": mean("mean_heading_error_deg", runs),
        "max_heading_error_deg": max((r.get("max_heading_error_deg") or 0.0 for r in runs),
                                     default=0.0),
        "max_abs_heading_elevation_error_deg": max(
            (r.get("max_abs_heading_elevation_error_deg") or 0.0 for r in runs), default=0.0),
        "mean_travelled_mm": mean("travelled_mm", runs),
        "mean_lateral_offset_mm": mean("mean_lateral_offset_mm", runs),
        "mean_abs_lateral_offset_mm": _mean_abs(runs, "mean_lateral_offset_mm"),
        "max_abs_lateral_offset_mm": max((r["max_abs_lateral_offset_mm"] or 0.0 for r in runs),
                                         default=0.0),
        "mean_yaw_deg": mean("mean_yaw_deg", runs),
        "mean_abs_yaw_deg": _mean_abs(runs, "mean_yaw_deg"),
        "max_abs_yaw_deg": max((r["max_abs_yaw_deg"] or 0.0 for r in runs), default=0.0),
        "mean_normal_load_N": mean("mean_normal_load_N", runs),
        "reasons": {k: sum(r["reason"].split(":")[0] == k for r in runs)
                    for k in sorted({r["reason"].split(":")[0] for r in runs})},
        "runs": runs,
    }


def _mean_abs(runs: list[dict], key: str) -> float | None:
    """Mean over the runs of |run[key]| (runs without it left out), or None."""
    v = [abs(r[key]) for r in runs if r.get(key) is not None]
    return float(np.mean(v)) if v else None


def _cell(v, fmt: str, suffix: str = "") -> str:
    """One value as the table shows it ("—" when there is none)."""
    return "—" if v is None else format(v, fmt) + suffix


#: the table's columns: (header, the cell from one mode's results); every header and its
#: cells are right-aligned to one width (the widest of them), so nothing drifts
_TABLE_COLUMNS: tuple[tuple[str, Callable[[dict], str]], ...] = (
    ("trials", lambda r: f"{r['trials']:d}"),
    ("success", lambda r: _cell(r["success_rate"] * 100, ".0f", "%")),
    ("speed mm/s (successes)", lambda r: _cell(r["mean_speed_mm_s"], ".2f")),
    ("speed mm/s (all runs)", lambda r: _cell(r["mean_speed_all_mm_s"], ".3f")),
    ("peak twist °", lambda r: _cell(r["peak_twist_deg"], ".1f")),
    ("twist > limit", lambda r: _cell(r.get("twist_limit_exceeded_rate", 0.0) * 100, ".0f",
                                      "%")),
    ("|net roll| turns", lambda r: _cell(r["mean_abs_net_roll_turns"], ".2f")),
    ("loc err mm", lambda r: _cell(r["mean_loc_error_mm"], ".2f")),
    ("heading err ° (max)", lambda r: f"{_cell(r['mean_heading_error_deg'], '.1f')} "
                                      f"({r.get('max_heading_error_deg', 0.0):.1f})"),
    ("elev err ° (max)", lambda r: f"{r.get('max_abs_heading_elevation_error_deg', 0.0):.1f}"),
    ("travelled mm", lambda r: _cell(r["mean_travelled_mm"], ".1f")),
    ("lateral mm (max)", lambda r: f"{_cell(r.get('mean_abs_lateral_offset_mm'), '.2f')} "
                                   f"({r.get('max_abs_lateral_offset_mm', 0.0):.2f})"),
    ("yaw ° (max)", lambda r: f"{_cell(r.get('mean_abs_yaw_deg'), '.1f')} "
                              f"({r.get('max_abs_yaw_deg', 0.0):.1f})"),
)


def format_table(results: dict, title: str = "") -> str:
    """The results as a text table: one row per mode, every column as wide as its widest
    cell or header (a header never sits off its numbers), then the end reasons."""
    rows = [[mode.upper(), *(cell(r) for _h, cell in _TABLE_COLUMNS),
             ", ".join(f"{k} {n}" for k, n in r["reasons"].items())]
            for mode, r in results.items()]
    header = ["mode", *(h for h, _c in _TABLE_COLUMNS), "reasons"]
    widths = [max(len(x) for x in col) for col in zip(header, *rows, strict=True)]

    def line(cells: list[str]) -> str:
        first, *mid, last = cells
        return "  ".join([first.ljust(widths[0]),
                          *(c.rjust(w) for c, w in zip(mid, widths[1:-1], strict=True)),
                          last]).rstrip()

    head = line(header)
    out = [title] if title else []
    return "\n".join([*out, head, "-" * len(head), *(line(r) for r in rows)])


def run(args) -> int:
    modes = parse_modes(args.modes)
    check_common(args)
    from hardware.sim.params import parse_overrides
    from hardware.sim.tubes import make_tube

    world = parse_overrides(getattr(args, "set_params", None))

    try:
        tube = make_tube(args.tube, args.seed)
    except (KeyError, ValueError) as e:
        raise ValueError(f"--tube: {e}") from None
    if args.record:
        try:
            import core.recording  # noqa: F401
        except ImportError:
            raise ValueError("--record: recording not available (core.recording missing)") from None
        os.makedirs(args.record, exist_ok=True)
    specs = []
    for mode in modes:
        for k in range(args.trials):
            specs.append({
                "mode": mode, "seed": args.seed + k, "tube": args.tube,
                "params": operator_params(args, mode), "world": dict(world),
                "time_limit": args.time_limit, "stuck_time": args.stuck_time_s,
                "record": args.record, "can": args.can,
            })
    wall0 = time.perf_counter()
    runs = run_specs(specs, args.jobs, not args.no_progress, "propulsion")
    wall = time.perf_counter() - wall0
    results = {}
    for mode in modes:
        results[mode] = summarize([r for r, s in zip(runs, specs, strict=True)
                                   if s["mode"] == mode])
    sim_s = float(sum(r["sim_seconds"] for r in runs))
    run_wall = float(sum(r["wall_seconds"] for r in runs))
    run_cpu = float(sum(r["cpu_seconds"] for r in runs))
    out = {
        "tool": "rrma-bench propulsion",
        "tube": args.tube,
        "tube_length_mm": float(tube.length * 1e3),
        "seed": args.seed,
        "seeding": "trial k uses world seed SEED+k: sensor errors (gain, offset, "
                   "misalignment) and noise, the wall's friction heterogeneity, and the path "
                   "of seeded tubes (intestine); colon155 keeps its shape; the capsule starts "
                   "at rest aligned with the actuator's field (not seeded)",
        "params": {"theta_ar_deg": args.theta_ar_deg, "alpha_deg": args.alpha_deg,
                   "beta_deg": args.beta_deg, "d_mm": args.d_mm, "speed_dps": args.speed_dps},
        "world_overrides": world,
        "time_limit_s": args.time_limit or default_time_limit(tube.length),
        "jobs": args.jobs,
        "can": args.can,
        "results": results,
        "sim_seconds": sim_s,
        "wall_seconds": float(wall),
        "realtime_factor": sim_s / wall if wall > 0 else None,
        "realtime_factor_per_process": sim_s / run_wall if run_wall > 0 else None,
        "realtime_factor_per_cpu_second": sim_s / run_cpu if run_cpu > 0 else None,
    }
    table = format_table(results, f"rrma-bench propulsion — tube {args.tube} "
                                  f"({tube.length * 1e3:.0f} mm), seeds {args.seed}.."
                                  f"{args.seed + args.trials - 1}")
    table += (f"\nsimulated {sim_s:.0f} s in {wall:.1f} s wall: {out['realtime_factor']:.1f}× "
              f"real time ({out['realtime_factor_per_process']:.1f}× per process wall, "
              f"{out['realtime_factor_per_cpu_second']:.1f}× per CPU second)")
    emit_report(table, out, args.json)
    return 0
