"""``rrma-bench magnetics``: speed of the vectorized dipole model against references.

Two cases, each run side by side in the same process:

* **field at the array** — the field of one dipole at the paper's 80 sensors
  (8 × 10 grid, 6 cm pitch) by :func:`core.magnetics.dipole_field`, by
  magpylib's ``getB`` for a ``Dipole`` on the same points (if magpylib is
  installed: it is a test extra) and by a naive per-sensor Python loop;
* **force for many poses** — :func:`core.actuation.force_split` for N actuator
  angles θ_ax in one vectorized call, against a per-pose Python loop over the
  same function and (if installed) magpylib's ``getFT`` with a ``Dipole`` source
  and target moving along an N-step path.

Times are medians over repeats (µs per evaluation of the whole case). Results are
also checked for agreement, so a fast wrong answer cannot pass unnoticed.
"""

from __future__ import annotations

import math
import platform
import sys
import time
from typing import Any

import numpy as np

from core import actuation, layout, magnetics
from core.cli.args import bounded, emit_report, output_file

HELP = "time the vectorized dipole field (80 sensors) and force split vs magpylib / loops"


#: timed repeats and poses of the force case: the naive per-pose loop runs 3 × N poses
#: (≈ 0.15 ms each: 100 000 poses ≈ 45 s) and magpylib's getFT every 30th repeat (≈ 30 ms
#: per 10 000 poses); both at their maximum the run stays within a few minutes
REPEATS = bounded(3, 10_000, "repeats", integer=True)
POSES = bounded(1, 100_000, "poses", integer=True)


def add_arguments(parser) -> None:
    parser.add_argument("--repeats", type=REPEATS, default=300, metavar="N",
                        help=f"timed repeats of each fast case, in {REPEATS} (default 300)")
    parser.add_argument("--poses", type=POSES, default=10_000, metavar="N",
                        help=f"number of θ_ax poses in the force case, in {POSES} "
                        "(default 10000)")
    parser.add_argument("--json", metavar="PATH|-", type=output_file(stdout=True),
                        help="write JSON to PATH ('-' = stdout only); its directory must exist")


def _median_us(fn, repeats: int, inner: int = 1) -> float:
    """Median wall time (µs) of one call of ``fn`` over ``repeats`` samples of ``inner`` calls."""
    fn()  # warm-up (imports, caches)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(inner):
            fn()
        samples.append((time.perf_counter_ns() - t0) / inner / 1e3)
    return float(np.median(samples))


def _rotation_z_to(v: np.ndarray):
    """scipy Rotations taking +z to each row of ``v`` (n, 3) (for magpylib orientation paths)."""
    from scipy.spatial.transform import Rotation

    z = np.array([0.0, 0.0, 1.0])
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    axis = np.cross(z, v)
    s = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(s, v @ z)
    axis = np.where(s[:, None] > 1e-15, axis / np.where(s > 1e-15, s, 1.0)[:, None], [1, 0, 0])
    return Rotation.from_rotvec(axis * angle[:, None])


def _field_case(repeats: int) -> dict:
    sensors = layout.grid_positions()  # (80, 3) m
    p_src = np.array([0.012, -0.021, 0.15])  # m, actuator ~15 cm above the array
    m = magnetics.ACTUATOR_N42_SPHERE_50MM.moment * np.array([0.3, -0.2, 0.932])  # A·m²

    def ours():
        return magnetics.dipole_field(sensors, p_src, m)

    def naive():
        # deliberately independent of core.magnetics (its own loop, formula and 1e-7 for
        # μ0/4π): the reference "naive_max_rel_diff" checks the kernel against
        out = np.empty((len(sensors), 3))
        for i, p in enumerate(sensors):
            r = p - p_src
            rn = math.sqrt(float(r @ r))
            out[i] = 1e-7 * (3.0 * float(m @ r) * r / rn**5 - m / rn**3)
        return out

    b = ours()
    res: dict[str, Any] = {
        "sensors": len(sensors),
        "ours_us": _median_us(ours, repeats, inner=10),
        "naive_loop_us": _median_us(naive, max(3, repeats // 10)),
        "naive_max_rel_diff": float(np.max(np.abs(naive() - b)) / np.max(np.abs(b))),
    }
    try:
        import magpylib as magpy
    except ImportError:
        res["magpylib"] = None
    else:
        src = magpy.misc.Dipole(position=p_src, moment=m)

        def mp():
            return magpy.getB(src, sensors)

        res["magpylib"] = magpy.__version__
        res["magpylib_getB_us"] = _median_us(mp, repeats)
        res["magpylib_max_rel_diff"] = float(np.max(np.abs(mp() - b)) / np.max(np.abs(b)))
        res["speedup_vs_magpylib"] = res["magpylib_getB_us"] / res["ours_us"]
    res["speedup_vs_naive"] = res["naive_loop_us"] / res["ours_us"]
    return res


def _force_case(repeats: int, poses: int) -> dict:
    m_a = magnetics.ACTUATOR_N42_SPHERE_50MM.moment
    m_c = magnetics.CAPSULE_N38SH_RING.moment
    pose = actuation.actuator_pose(np.zeros(3), [0.8, 0.5, 0.3], 0.15, math.radians(10), 0.2)
    theta = np.linspace(0.0, 2 * math.pi, poses, endpoint=False)

    def ours():
        return actuation.force_split(pose, theta, m_a, m_c)

    def naive():
        return [actuation.force_split(pose, t, m_a, m_c) for t in theta]

    split = ours()
    loop = naive()
    f_loop = np.concatenate([s.f for s in loop])
    scale = np.max(np.abs(split.f))
    res: dict[str, Any] = {
        "poses": poses,
        "ours_us": _median_us(ours, max(3, repeats // 10)),
        "naive_loop_us": _median_us(naive, 3),
        "naive_max_rel_diff": float(np.max(np.abs(f_loop - split.f)) / scale),
    }
    res["speedup_vs_naive"] = res["naive_loop_us"] / res["ours_us"]
    try:
        import magpylib as magpy
    except ImportError:
        res["magpylib"] = None
        return res
    # magpylib: Dipole source and Dipole target on an N-step path (force by finite
    # differences inside magpylib). Only the force evaluation is timed; the capsule
    # moment directions (eq. 6) come from our split, as magpylib has no RRMA model.
    src = magpy.misc.Dipole(position=np.tile(pose.p_actuator, (poses, 1)),
                            orientation=_rotation_z_to(pose.moment_dir(theta)),
                            moment=(0.0, 0.0, m_a))
    tgt = magpy.misc.Dipole(position=np.zeros((poses, 3)),
                            orientation=_rotation_z_to(split.m_capsule_dir),
                            moment=(0.0, 0.0, m_c))

    def mp():
        return magpy.getFT(src, tgt)[0]

    res["magpylib"] = magpy.__version__
    res["magpylib_getFT_us"] = _median_us(mp, max(3, repeats // 30))
    res["magpylib_max_rel_diff"] = float(np.max(np.abs(mp() - split.f)) / scale)
    res["speedup_vs_magpylib"] = res["magpylib_getFT_us"] / res["ours_us"]
    return res


def _kernels_case(repeats: int) -> dict:
    """The two per-frame hot paths, compiled (core.compiled) vs their numpy references:
    the localizer's frame fit (a tracking solve at 11 cm: fixed moment, uniform field,
    actuator scale, its prior; a warm start 0.5 mm off) and the simulated array's field
    (the ring capsule's dipole + l = 2 term, the actuator's dipole). Both are checked to
    agree."""
    from core import compiled
    from core.localization.model import Problem, solve
    from hardware.sim.array import ring_l2_field, ring_shape_moment

    res: dict[str, Any] = {"kernel": compiled.KERNEL}
    if compiled.KERNEL != "numba":
        return res
    compiled.warm_up()
    rng = np.random.default_rng(0)
    s = layout.grid_positions()
    p = np.array([0.21, 0.27, 0.11])
    m = 0.93 * np.array([0.96, 0.2, 0.2]) / np.linalg.norm([0.96, 0.2, 0.2])
    ba = magnetics.dipole_field_at(s - np.array([0.2, 0.25, 0.26]), np.array([0, 30.0, 60.0]))
    b = magnetics.dipole_field_at(s - p, m) + 0.01 * ba + rng.normal(0, 1e-6, s.shape)
    pr = Problem(s=s, b=b, sigma=np.full(len(s), 1.2e-6), b_act=ba, uniform=True, m0=0.93,
                 moment="fixed", act_prior_rel=0.02)
    p0 = p + np.array([5e-4, -3e-4, 2e-4])

    def fit_c():
        return solve(pr, p0, m, max_iter=15)

    def fit_np():
        return solve(pr, p0, m, max_iter=15, kernel="numpy")

    a, c = np.array([0.0, 1.0, 0.0]), np.array([0.2, 0.3, 0.09])
    pa, ma = np.array([0.2, 0.25, 0.26]), np.array([0.0, 30.0, 60.0])
    q2 = ring_shape_moment(0.0128, 0.009, 0.015)

    def frame_c():
        out = np.zeros_like(s)
        compiled.add_dipole_field(s, c, m, out)
        compiled.add_ring_l2_field(s, c, a, m, q2, out)
        compiled.add_dipole_field(s, pa, ma, out)
        return out

    def frame_np():
        return (ring_l2_field(s, c, a, m, q2, with_dipole=True)
                + magnetics.dipole_field_at(s - pa, ma))

    fc, fn = fit_c(), fit_np()
    res.update(
        numba=compiled._numba.__version__,
        fit_iterations=fc.iterations,
        fit_compiled_us=_median_us(fit_c, repeats, inner=5),
        fit_numpy_us=_median_us(fit_np, repeats),
        fit_max_position_diff_m=float(np.max(np.abs(fc.p - fn.p))),
        frame_compiled_us=_median_us(frame_c, repeats, inner=10),
        frame_numpy_us=_median_us(frame_np, repeats, inner=5),
        frame_max_rel_diff=float(np.max(np.abs(frame_c() - frame_np()))
                                 / np.max(np.abs(frame_np()))),
    )
    res["fit_speedup"] = res["fit_numpy_us"] / res["fit_compiled_us"]
    res["frame_speedup"] = res["frame_numpy_us"] / res["frame_compiled_us"]
    return res


def run(args) -> int:
    REPEATS.check("--repeats", args.repeats)
    POSES.check("--poses", args.poses)
    from tqdm import tqdm

    out = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "repeats": args.repeats,
    }
    cases = [("field_80_sensors", lambda: _field_case(args.repeats)),
             ("force_split", lambda: _force_case(args.repeats, args.poses)),
             ("compiled_kernels", lambda: _kernels_case(args.repeats))]
    for name, fn in tqdm(cases, desc="magnetics benchmark", unit="case", file=sys.stderr,
                         leave=False):
        out[name] = fn()

    emit_report(format_report(out), out, args.json, allow_nan=False)
    return 0


def format_report(out: dict) -> str:
    """The timings as text: µs per evaluation, and the ratios."""
    f, g = out["field_80_sensors"], out["force_split"]
    lines = [f"field of one dipole at {f['sensors']} sensors (median, µs per evaluation)",
             f"  core.magnetics.dipole_field  {f['ours_us']:10.1f}"]
    if f.get("magpylib"):
        lines.append(f"  magpylib {f['magpylib']} getB(Dipole) {f['magpylib_getB_us']:10.1f}   "
                     f"ratio {f['speedup_vs_magpylib']:.1f}× (max rel diff "
                     f"{f['magpylib_max_rel_diff']:.1e})")
    else:
        lines.append("  magpylib not installed: compared with the naive loop only")
    lines += [f"  naive per-sensor loop        {f['naive_loop_us']:10.1f}   "
              f"ratio {f['speedup_vs_naive']:.1f}×",
              f"force split for {g['poses']} poses (median, µs per evaluation of all poses)",
              f"  core.actuation.force_split   {g['ours_us']:10.1f}"]
    if g.get("magpylib"):
        lines.append(f"  magpylib getFT(Dipole path)  {g['magpylib_getFT_us']:10.1f}   "
                     f"ratio {g['speedup_vs_magpylib']:.1f}× (force only; max rel diff "
                     f"{g['magpylib_max_rel_diff']:.1e})")
    lines.append(f"  naive per-pose loop          {g['naive_loop_us']:10.1f}   "
                 f"ratio {g['speedup_vs_naive']:.1f}×")
    k = out.get("compiled_kernels", {})
    if k.get("kernel") == "numba":
        lines += [f"per-frame hot paths, compiled (numba {k['numba']}) vs numpy (median, µs)",
                  f"  frame fit, 80 sensors, {k['fit_iterations']} iterations   "
                  f"{k['fit_compiled_us']:8.1f} vs {k['fit_numpy_us']:8.1f}   "
                  f"{k['fit_speedup']:.1f}× (positions agree to "
                  f"{k['fit_max_position_diff_m']:.1e} m)",
                  f"  simulated frame field (ring + actuator)  {k['frame_compiled_us']:8.1f} "
                  f"vs {k['frame_numpy_us']:8.1f}   {k['frame_speedup']:.1f}× (max rel diff "
                  f"{k['frame_max_rel_diff']:.1e})"]
    else:
        lines.append("per-frame hot paths: numpy (RRMA_KERNEL=numpy or numba unavailable)")
    lines += ["(2-core machine shared with other jobs: absolute numbers are pessimistic)"]
    return "\n".join(lines)
