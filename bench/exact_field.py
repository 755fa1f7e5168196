"""``rrma-bench exact-field``: the localizer on RRMA sessions whose field comes from an exact
field library (magpylib: the capsule's ring as a ``CylinderSegment``, the actuator as a
``Sphere``) instead of our own dipole model, with the simulated array's uncalibrated
sensor errors (1 % gains, 0.5° misalignment, offsets, noise, quantization) and the
actuator's moment and centre off what the localizer is told (issue 24).

Cases: for each capsule height, the actuator exact, its moment +1.5 % with its centre
(+1.5, 0, 0) mm off, and −2 % with (0, +2, −2) mm (world axes: the sessions' pose does not
turn). The session (:func:`hardware.sim.recording_npz.simulate_run`) gives the motion and
the sensors; its readings are replaced by the exact field's. JSON: ``cases`` [{
``height_m``, ``actuator_moment_error`` (relative), ``actuator_offset_m`` (3,), ``runs``
[{``seed``, ``position_error_median_mm``, ``moment_dir_error_median_deg``,
``axis_error_median_deg``, ``actuator_moment_scale``, ``actuator_offset_m``}] (medians
from ``--eval-after-s`` on)}], ``seconds``, ``eval_after_s``.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from core.cli.args import BoundedList, bounded, emit_report, output_file

HELP = ("the localizer on RRMA sessions made with magpylib (exact ring and sphere), the "
        "actuator's moment and centre off (issue 24)")

SECONDS = bounded(6.0, 120.0, "s")
EVAL_AFTER = bounded(0.0, 60.0, "s")
HEIGHT_CM = bounded(5.0, 20.0, "cm")
HEIGHTS = BoundedList(HEIGHT_CM, 8)
SEEDS = bounded(1, 10, "seeds", integer=True)
#: (moment error (relative), centre offset (m, world)): exact, then the issue's two cases
CASES = ((0.0, (0.0, 0.0, 0.0)), (0.015, (0.0015, 0.0, 0.0)), (-0.02, (0.0, 0.002, -0.002)))
#: the actuator sphere's diameter (m): the paper's 50 mm N42 sphere
SPHERE_D_M = 0.05


def add_arguments(parser) -> None:
    parser.add_argument("--seconds", type=SECONDS, default=15.0,
                        help=f"session length, in {SECONDS} (default 15)")
    parser.add_argument("--eval-after-s", type=EVAL_AFTER, default=5.0,
                        help=f"errors from this time on, in {EVAL_AFTER} (default 5)")
    parser.add_argument("--heights-cm", type=HEIGHTS, default=[8.0, 11.0, 14.0],
                        help=f"capsule heights, {HEIGHTS} (default 8,11,14)")
    parser.add_argument("--seeds", type=SEEDS, default=2,
                        help=f"sessions per case (seeds 0…N−1), in {SEEDS} (default 2)")
    parser.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                        help="write the JSON result ('-': stdout); its directory must exist")


def _frame(z: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose z column is ``z`` and whose x column is ``x`` made ⟂ to it."""
    z = z / np.linalg.norm(z)
    x = x - (x @ z) * z
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def exact_session(seed: int, height_m: float, seconds: float, moment_error: float,
                  offset_m) -> dict:
    """A simulated RRMA session (the array's errors and motion) with its readings from
    magpylib's exact ring and sphere; the actuator truly ``1 + moment_error`` times the
    moment the session records and ``offset_m`` (3,) m off its recorded centre."""
    import magpylib as magpy
    from scipy.spatial.transform import Rotation

    from bench.localization import NOISE_T
    from core.magnetics import MU0
    from hardware.sim.array import ArrayErrors, RingGeometry
    from hardware.sim.recording_npz import RunSpec, simulate_run

    spec = RunSpec(mode="rrma", duration_s=seconds, seed=seed, start=(-0.04, -0.02, height_m),
                   errors=ArrayErrors(noise_T=NOISE_T), capsule_moment_error=0.0,
                   moment_lag_s=0.02)
    r = simulate_run(spec)
    s, n_t = r["sensor_positions"], len(r["timestamps"])
    geo = RingGeometry()
    vol = math.pi * ((geo.od / 2) ** 2 - (geo.id / 2) ** 2) * geo.length
    rots = Rotation.from_matrix(np.stack([_frame(r["true_axes"][k], r["true_moment_dirs"][k])
                                          for k in range(n_t)]))
    ring = magpy.magnet.CylinderSegment(
        dimension=(geo.id / 2, geo.od / 2, geo.length, 0, 360),
        polarization=(float(r["capsule_moment"]) * MU0 / vol, 0, 0),
        position=r["true_positions"], orientation=rots)
    ma = r["actuator_moments"]
    nm = np.linalg.norm(ma, axis=1)
    j_a = nm[0] * (1.0 + moment_error) * MU0 / (math.pi / 6.0 * SPHERE_D_M**3)
    arots = Rotation.from_matrix(np.stack([_frame(ma[k] / nm[k], np.array([1.0, 0.3, 0.1]))
                                           for k in range(n_t)]))
    sphere = magpy.magnet.Sphere(diameter=SPHERE_D_M, polarization=(0, 0, j_a),
                                 position=r["actuator_positions"] + np.asarray(offset_m),
                                 orientation=arots)
    field = magpy.getB([ring, sphere], s, sumup=True)  # (T, n, 3) T
    arr = r["array"]
    for k in range(n_t):
        r["readings"][k], r["valid"][k] = arr.sense(field[k] + arr.earth_field_T)
    return r


def run_case(seed: int, height_m: float, seconds: float, eval_after_s: float,
             moment_error: float, offset_m) -> dict:
    """One session localized by the full pipeline; its errors and actuator estimate."""
    from bench.localization import _localizer, _run_localizer

    r = exact_session(seed, height_m, seconds, moment_error, offset_m)
    loc = _localizer(r, "new")
    out = _run_localizer(r, loc, f"{height_m * 100:.0f} cm seed {seed}", eval_after_s)
    am = loc.actuator_model()
    return {
        "seed": seed,
        "position_error_median_mm": out["position_error_median_mm"],
        "moment_dir_error_median_deg": out["moment_dir_error_median_deg"],
        "axis_error_median_deg": out["axis_error_median_deg"],
        "actuator_moment_scale": None if am is None else float(am["moment_scale"]),
        "actuator_offset_m": None if am is None else [float(x) for x in am["offset_m"]],
    }


def run(args) -> int:
    try:
        import magpylib  # noqa: F401
    except ImportError:
        print("rrma-bench exact-field: needs magpylib (pip install -e '.[test]')",
              file=sys.stderr)
        return 1
    cases = []
    lines = ["rrma-bench exact-field — RRMA, magpylib ring + sphere, uncalibrated sensors, "
             f"{args.seconds:g} s, medians from {args.eval_after_s:g} s",
             "height  actuator moment, centre off   position mm      moment °    axis °  "
             "  scale − 1 (truth)   offset mm (truth)"]
    for h_cm in args.heights_cm:
        for me, off in CASES:
            runs = [run_case(sd, h_cm * 1e-2, args.seconds, args.eval_after_s, me, off)
                    for sd in range(args.seeds)]
            cases.append({"height_m": h_cm * 1e-2, "actuator_moment_error": me,
                          "actuator_offset_m": list(off), "runs": runs})
            for r in runs:
                sc = r["actuator_moment_scale"]
                est = "—" if sc is None else f"{(sc - 1) * 100:+.2f} % ({me * 100:+.1f} %)"
                o = "—" if r["actuator_offset_m"] is None else " ".join(
                    f"{x * 1e3:+.2f}" for x in r["actuator_offset_m"])
                ax = r["axis_error_median_deg"]
                lines.append(
                    f"{h_cm:4.0f} cm  {me * 100:+5.1f} %, "
                    f"({', '.join(f'{x * 1e3:.1f}' for x in off)}) mm  "
                    f"{r['position_error_median_mm']:8.2f}  "
                    f"{r['moment_dir_error_median_deg']:10.2f}"
                    f"  {'—' if ax is None else f'{ax:8.2f}'}   {est:>20}   {o} "
                    f"({' '.join(f'{x * 1e3:+.1f}' for x in off)})")
    out = {"tool": "rrma-bench exact-field", "seconds": args.seconds,
           "eval_after_s": args.eval_after_s, "cases": cases}
    emit_report("\n".join(lines), out, args.json)
    return 0
