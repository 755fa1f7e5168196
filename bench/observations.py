"""``rrma-bench observations``: what the simulated world gives for the paper's qualitative
observations (issue 23; ../shared/PHYSICS.md "Observations of the paper"), open loop over
the true capsule at the operating point, per mode and seed:

* the moment's lag behind the field (°: median and 90th percentile of |lag|; the paper:
  ≈ 5° on a held wall);
* the wall's turning: the fraction of ticks it turns, the number of separate turning
  episodes (intermittent, not a wind-up, under CRMA), its peak and final twist (°; no
  visible twist under RRMA);
* the capsule's mean lateral offset (mm, + to the right looking along the tube: the
  paper's sideways deflection under CRMA) and how far the segment itself slid sideways on
  its bench (mm, largest |·|: colon155), its mean speed and whether it reached the end.

JSON: ``runs`` (one per mode and seed, the keys above), ``tube``, ``seconds``,
``world_overrides``.
"""

from __future__ import annotations

import math

from core.cli.args import SEED, bounded, emit_report, output_file

HELP = "the paper's observations in the simulated world: lag, intermittent wall turning, " \
       "twist, sideways deflection (open loop)"

SECONDS = bounded(0.1, 600.0, "s")
SEEDS = bounded(1, 1000, "seeds", integer=True)


def add_arguments(parser) -> None:
    parser.add_argument("--tube", default="colon155", help="tube name (default colon155)")
    parser.add_argument("--modes", default="crma,rrma",
                        help="comma-separated among dma, crma, rrma (default crma,rrma)")
    parser.add_argument("--seeds", type=SEEDS, default=3,
                        help=f"how many seeds from --seed on, in {SEEDS} (default 3)")
    parser.add_argument("--seed", type=SEED, default=0, help=f"first seed, in {SEED}")
    parser.add_argument("--seconds", type=SECONDS, default=20.0,
                        help=f"simulated seconds per run, in {SECONDS} (default 20)")
    parser.add_argument("--set", dest="set_params", action="append", default=[],
                        metavar="NAME=VALUE", help="a WorldParams field (repeatable)")
    parser.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                        help="write the JSON result ('-': stdout)")


def observe(tube: str, mode: str, seed: int, seconds: float, params) -> dict:
    """One open-loop run's observations (module doc)."""
    import numpy as np

    from core.schedules import Mode, ScheduleParams
    from hardware.sim.world import OpenLoop, SimWorld

    w = SimWorld(tube, seed=seed, params=params, sensors=False)
    loop = OpenLoop(w, ScheduleParams(mode=Mode[mode.upper()]))
    s0 = w.s
    lag, turning, lateral, slid = [], [], [], []
    for _ in range(int(round(seconds / loop.dt))):
        loop.tick()
        t = w.truth()
        lag.append(abs(math.degrees(t.lag_rad)))
        turning.append(t.twist_rate_rad_s != 0.0)
        lateral.append(t.lateral_offset_m)
        slid.append(abs(t.bench_offset_m))
        if w.finished or w.torn:
            break
    turn = np.array(turning, dtype=bool)
    episodes = int(turn[0]) + int(np.sum(turn[1:] & ~turn[:-1]))
    out = {"mode": mode.upper(), "seed": seed,
           "lag_median_deg": float(np.median(lag)), "lag_p90_deg": float(np.percentile(lag, 90)),
           "wall_turning_fraction": float(turn.mean()), "wall_turning_episodes": episodes,
           "peak_twist_deg": math.degrees(w.peak_twist), "final_twist_deg": math.degrees(w.psi),
           "lateral_offset_mean_mm": 1e3 * float(np.mean(lateral)),
           "bench_slide_max_mm": 1e3 * float(np.max(slid)),
           "mean_speed_mm_s": 1e3 * (w.s - s0) / w.t if w.t > 0 else 0.0,
           "finished": bool(w.finished), "torn": bool(w.torn)}
    w.close()
    return out


def run(args) -> int:
    from hardware.sim.params import WorldParams, parse_overrides

    modes = [m.strip().lower() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in ("dma", "crma", "rrma")]
    if bad or not modes:
        raise ValueError(f"--modes: unknown mode(s) {bad or args.modes!r}; allowed: dma, crma, "
                         "rrma")
    overrides = parse_overrides(args.set_params)
    params = WorldParams().replace(**overrides)
    runs = [observe(args.tube, m, args.seed + k, args.seconds, params)
            for m in modes for k in range(int(args.seeds))]
    rows = [f"{'mode':<5} {'seed':>4} {'lag med °':>9} {'lag p90 °':>9} {'turning %':>9} "
            f"{'episodes':>8} {'peak twist °':>12} {'lateral mm':>10} {'tube slid mm':>12} "
            f"{'speed mm/s':>10}"]
    for r in runs:
        rows.append(f"{r['mode']:<5} {r['seed']:>4} {r['lag_median_deg']:9.2f} "
                    f"{r['lag_p90_deg']:9.2f} {100 * r['wall_turning_fraction']:9.2f} "
                    f"{r['wall_turning_episodes']:8d} {r['peak_twist_deg']:12.2f} "
                    f"{r['lateral_offset_mean_mm']:10.2f} {r['bench_slide_max_mm']:12.4f} "
                    f"{r['mean_speed_mm_s']:10.2f}")
    out = {"tool": "rrma-bench observations", "tube": args.tube, "seconds": args.seconds,
           "world_overrides": overrides, "runs": runs}
    emit_report("\n".join(rows), out, args.json)
    return 0
