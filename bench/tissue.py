"""``rrma-bench tissue``: the wall's resistance against speed (contract 10).

A capsule is pushed along the tube at constant speed with no magnet
(:meth:`hardware.sim.world.SimWorld.drive`, as a tissue test rig pushes a dummy): for
each speed the mean axial resistance (Coulomb + mucus film + nose/peel, plus the
stricture-opening term where there is one) over the second half of a push of
``--push-s`` seconds, without rotation and with the capsule rolling at ``--roll-dps``
relative to a held wall (the slip law's relief), and rolling against the free wall
(which twists with the capsule). JSON (SI unless the key says otherwise):
``speeds_mm_s``, ``resistance_N`` (no rotation), ``resistance_rotating_N`` (rolling,
wall held), ``resistance_rotating_free_wall_N`` and ``twist_free_wall_deg`` (rolling,
wall free, at the end of the push), ``normal_load_N`` (no rotation), ``roll_dps``,
``push_s``, ``tube``, ``seed``, ``measured_band`` (PHYSICS.md's figures to compare
with), ``effective_cof`` (F/N per speed) and ``cof_in_band`` (at 1–5 mm/s, at the
capsule's load), ``effective_cof_sled_load`` and ``cof_in_band_at_sled_load`` (the same
slip law's F/N under the measured band's own 1.5–2 N sled load, ``sled_load_N``: the
calibration per unit load), ``params`` (the WorldParams used).
"""

from __future__ import annotations

import dataclasses
import math

from core import tissue_figures
from core.cli.args import SEED, BoundedList, bounded, emit_report, output_file

HELP = "the wall's resistance on a capsule pushed at constant speed, with and without roll " \
       "(contract 10)"

#: push speeds (mm/s): from creeping to faster than any capsule here
SPEED_MM_S = bounded(0.01, 100.0, "mm/s")
SPEEDS = BoundedList(SPEED_MM_S, 40)
ROLL_DPS = bounded(0.0, 3600.0, "°/s")
PUSH_S = bounded(0.1, 60.0, "s")
DEFAULT_SPEEDS_MM_S = (0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 7.5, 10.0)

#: PHYSICS.md's measured resistance (N) for calibration (not the paper's Table I)
#: the measured coefficient of friction per unit load (PHYSICS.md "Calibrate per unit
#: load": the sled's absolute forces came from a 1.5–2 N sled, not a 0.1 N capsule)
COF_BAND = {
    "Lyle et al. 2013b: steel sled on small-bowel lumen, rising with speed": [0.007, 0.054],
    "Lyle et al. 2013a: polymers and steel on small-bowel lumen": [0.0004, 0.018],
}
MEASURED_BAND = {
    "tens of mN at 1-5 mm/s for a capsule this size (PHYSICS.md)": [0.01, 0.1],
    "Lyle, Terry, Schoen, Rentschler 2013: steel sled on small-bowel lumen": [0.013, 0.08],
    "Guo et al. 2020: 26 x 11 mm capsule in small bowel, several conditions": [0.007, 4.5],
}


def add_arguments(parser) -> None:
    parser.add_argument("--tube", default="colon155",
                        help="tube name (straight, colon155, intestine, phantom) or a tube file")
    parser.add_argument("--seed", type=SEED, default=0, help=f"world seed, in {SEED}")
    parser.add_argument("--speeds-mm-s", type=SPEEDS, default=list(DEFAULT_SPEEDS_MM_S),
                        help=f"push speeds, {SPEEDS} (default "
                             f"{','.join(f'{v:g}' for v in DEFAULT_SPEEDS_MM_S)})")
    parser.add_argument("--roll-dps", type=ROLL_DPS, default=360.0,
                        help=f"roll rate of the rotating pushes, in {ROLL_DPS} (default 360)")
    parser.add_argument("--push-s", type=PUSH_S, default=2.0,
                        help=f"duration of each push, in {PUSH_S} (default 2; the mean is "
                             "over its second half)")
    parser.add_argument("--set", dest="set_params", action="append", default=[],
                        metavar="NAME=VALUE",
                        help="a WorldParams field (repeatable), e.g. --set mu=0.02")
    parser.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                        help="write the JSON result ('-': stdout); its directory must exist")
    parser.add_argument("--plot", metavar="PNG", default=None, type=output_file(),
                        help="plot resistance against speed with the measured band")


def push(world, speed_m_s: float, roll_rad_s: float, seconds: float,
         hold_wall: bool = False) -> dict:
    """Push the capsule from the middle of the tube at constant speed (and roll) for
    ``seconds``; the means over the second half: resistance (N), normal load (N), and the
    twist at the end (rad)."""
    span = world._s_max - world._s_min
    world.place_capsule(world._s_min + 0.5 * span - 0.5 * speed_m_s * seconds)
    world.drive(speed_m_s, roll_rad_s, hold_wall=hold_wall)
    n = max(2, int(round(seconds / 0.01)))
    res = load = 0.0
    for i in range(n):
        world.step(0.01)
        if i >= n // 2:
            tr = world.truth()
            res += tr.friction_axial_N + tr.env_resistance_N
            load += tr.normal_force_N
    world.drive(None)
    k = n - n // 2
    return {"resistance_N": res / k, "normal_load_N": load / k, "twist_rad": world.psi}


def measure(tube: str, seed: int, params, speeds_mm_s, roll_dps: float,
            push_s: float) -> dict:
    """The bench's numbers (see the module doc) for a WorldParams ``params``."""
    from hardware.sim.world import SimWorld

    p = params.replace(actuator_moment_Am2=1e-12)  # no magnet: the wall alone
    world = SimWorld(tube, params=p, seed=seed, sensors=False)
    out: dict[str, list] = {k: [] for k in ("resistance_N", "resistance_rotating_N",
                                            "resistance_rotating_free_wall_N",
                                            "twist_free_wall_deg", "normal_load_N")}
    w = math.radians(roll_dps)
    for v_mm in speeds_mm_s:
        v = 1e-3 * v_mm
        still = push(world, v, 0.0, push_s)
        held = push(world, v, w, push_s, hold_wall=True)
        free = push(world, v, w, push_s)
        out["resistance_N"].append(still["resistance_N"])
        out["normal_load_N"].append(still["normal_load_N"])
        out["resistance_rotating_N"].append(held["resistance_N"])
        out["resistance_rotating_free_wall_N"].append(free["resistance_N"])
        out["twist_free_wall_deg"].append(math.degrees(free["twist_rad"]))
    world.close()
    # the effective coefficient per unit load, F/N without rotation, and its range over
    # the pushes at 1–5 mm/s against the measured band (PHYSICS.md)
    cof = [f / n if n > 0 else math.nan for f, n in zip(out["resistance_N"],
                                                        out["normal_load_N"], strict=True)]
    in_range = [c for v_mm, c in zip(speeds_mm_s, cof, strict=True) if 1.0 <= v_mm <= 5.0]
    lo_b = min(b[0] for b in COF_BAND.values())
    hi_b = max(b[1] for b in COF_BAND.values())
    span = [min(in_range), max(in_range)] if in_range else None
    # the same slip law under the measured band's own load, a 1.5–2 N sled: the film's drag
    # does not scale with load, so this is the figure the band calibrates
    sled = list(params.sled_cof_span())
    return {"tool": "rrma-bench tissue", "tube": world.tube.name, "wall": world.tube.wall,
            "seed": seed, "speeds_mm_s": list(speeds_mm_s), **out, "roll_dps": roll_dps,
            "push_s": push_s, "measured_band": MEASURED_BAND,
            "effective_cof": cof, "effective_cof_1_5_mm_s": span, "cof_band": COF_BAND,
            "cof_in_band": None if span is None else bool(lo_b <= span[0] and span[1] <= hi_b),
            "sled_load_N": list(tissue_figures.SLED_LOAD_N), "effective_cof_sled_load": sled,
            "cof_in_band_at_sled_load": bool(params.in_cof_band()),
            "params": {k: v for k, v in dataclasses.asdict(params).items()}}


def plot(result: dict, path: str) -> None:
    """Resistance against speed (log axes), the three series and the measured bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = result["speeds_mm_s"]
    fig, ax = plt.subplots(figsize=(10.5, 4.8))
    ax.fill_between([1.0, 5.0], 0.013, 0.08, color="tab:green", alpha=0.18,
                    label="measured: steel sled on bowel, 13–80 mN (Lyle 2013)")
    ax.fill_between([1.0, 5.0], 0.01, 0.1, color="tab:green", alpha=0.08,
                    label="PHYSICS.md: tens of mN at 1–5 mm/s")
    ax.plot(v, result["resistance_N"], "o-", color="tab:blue", label="no rotation")
    ax.plot(v, result["resistance_rotating_N"], "s-", color="tab:orange",
            label=f"rolling {result['roll_dps']:.0f}°/s, wall held")
    ax.plot(v, result["resistance_rotating_free_wall_N"], "^--", color="tab:red",
            label=f"rolling {result['roll_dps']:.0f}°/s, wall free (after "
                  f"{result['push_s']:g} s)")
    ax.plot(v, result["normal_load_N"], ":", color="0.4", label="normal load (no rotation)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("push speed (mm/s)")
    ax.set_ylabel("axial resistance, normal load (N)")
    ax.set_title(f"rrma-bench tissue — {result['tube']} ({result['wall']} wall), no magnet")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    from hardware.sim.params import WorldParams, parse_overrides
    from hardware.sim.tubes import TUBE_NAMES

    overrides = parse_overrides(args.set_params)
    if args.tube.lower() not in TUBE_NAMES and not args.tube.lower().endswith(
            (".json", ".csv", ".npz")):
        raise ValueError(f"--tube must be one of {', '.join(TUBE_NAMES)} or a .json/.csv/.npz "
                         f"file, got {args.tube!r}")
    result = measure(args.tube, args.seed, WorldParams().replace(**overrides),
                     args.speeds_mm_s, args.roll_dps, args.push_s)
    if args.plot:
        plot(result, args.plot)
    emit_report(format_table(result), result, args.json)
    return 0


def format_table(result: dict) -> str:
    """One row per speed: the resistances (mN), the free wall's twist (°), the normal load."""
    rows = [f"{'v mm/s':>7} {'still mN':>9} {'rolling mN':>10} {'free wall mN':>12} "
            f"{'twist °':>8} {'N mN':>7} {'F/N':>7}"]
    for i, v in enumerate(result["speeds_mm_s"]):
        rows.append(f"{v:7.2f} {1e3 * result['resistance_N'][i]:9.2f} "
                    f"{1e3 * result['resistance_rotating_N'][i]:10.2f} "
                    f"{1e3 * result['resistance_rotating_free_wall_N'][i]:12.2f} "
                    f"{result['twist_free_wall_deg'][i]:8.1f} "
                    f"{1e3 * result['normal_load_N'][i]:7.1f} "
                    f"{result['effective_cof'][i]:7.4f}")
    span = result.get("effective_cof_1_5_mm_s")
    if span:
        rows.append(f"F/N at 1–5 mm/s: {span[0]:.4f}–{span[1]:.4f}; measured 0.0004–0.054 "
                    f"(Lyle 2013a/b): {'in' if result['cof_in_band'] else 'OUTSIDE'} the band "
                    "at the capsule's own load")
    sled = result.get("effective_cof_sled_load")
    if sled:
        lo_n, hi_n = result["sled_load_N"]
        rows.append(f"F/N at 1–5 mm/s under the band's own {lo_n:g}–{hi_n:g} N sled load: "
                    f"{sled[0]:.4f}–{sled[1]:.4f}: "
                    f"{'in' if result['cof_in_band_at_sled_load'] else 'OUTSIDE'} the band")
    return "\n".join(rows)
