"""Force model: the RRMA force on the capsule over one revolution of the actuator magnet.

The actuator (a Ø 50 mm NdFeB sphere, 67.7 A·m²) is placed at the operating point
(α, β, d) relative to the capsule (paper eq. 4) and turns about its axis ω̂_a (eq. 3).
For every rotation angle θ_ax, ``core.actuation.force_split`` gives the dipole force on
the capsule's ring magnet (eqs. 5–7) and splits it into f_p along the heading ω̂_dc, f_l
along the normal of plane U, and the rest f_r. The same force is then recomputed from
the lower tier, ``core.magnetics.dipole_force`` on plain arrays, as a check.

Run it:

    .venv/bin/python examples/01_force_model.py
    .venv/bin/python examples/01_force_model.py --d-m 0.11 --plot forces.png

It prints the actuator's pose and the range over the revolution of the propulsive force
f_p (signed, along the heading), |f_l| and |f_r|, all in mN. At the paper's operating
point (α = 10°, β = 0, d = 15 cm) f_p stays within 6.1–6.5 mN: the drive is nearly
independent of θ_ax, which is what lets RRMA reciprocate without losing thrust.
``rrma-analyze forces`` is the command-line tool built on the same functions.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from core import actuation, magnetics


def main(
    alpha_deg: float = 10.0,
    beta_deg: float = 0.0,
    d_m: float = 0.15,
    step_deg: float = 1.0,
    plot: Path | None = None,
) -> dict:
    """Force split over θ_ax = 0…360° at (α, β, d); returns the ranges (N) it prints (mN).

    Args:
        alpha_deg: α, the tilt of the actuator offset in plane U (°), in (-90, 90)
        beta_deg: β, the rotation of plane U about the heading (°)
        d_m: capsule–actuator distance d (m)
        step_deg: θ_ax step (°)
        plot: write a figure of f_p, |f_l|, |f_r| against θ_ax to this PNG
    """
    heading = np.array([1.0, 0.0, 0.0])  # ω̂_dc: the capsule's axis, along the bed
    p_capsule = np.zeros(3)  # m, world frame
    pose = actuation.actuator_pose(p_capsule, heading, d_m, math.radians(alpha_deg),
                                   math.radians(beta_deg))
    m_a = magnetics.ACTUATOR_N42_SPHERE_50MM.moment  # A·m²
    m_c = magnetics.CAPSULE_N38SH_RING.moment  # A·m²
    theta_ax = np.radians(np.arange(0.0, 360.0 + step_deg / 2, step_deg))  # (n,) rad

    split = actuation.force_split(pose, theta_ax, m_a, m_c)  # every array (n, 3), N
    f_p = split.f @ heading  # signed: + pushes the capsule forward
    f_l = np.linalg.norm(split.f_l, axis=1)
    f_r = np.linalg.norm(split.f_r, axis=1)

    # the same force from the plain-array tier: F = ∇(m_c · B) by central differences,
    # the capsule's moment held fixed; dipole_field takes (n, 3) arrays and loops nowhere
    m_capsule = m_c * split.m_capsule_dir  # (n, 3) A·m²
    m_actuator = m_a * pose.moment_dir(theta_ax)  # (n, 3) A·m²
    h = 1e-6  # m
    f_check = np.empty_like(split.f)
    for k, e in enumerate(np.eye(3)):
        b_plus = magnetics.dipole_field(p_capsule + h * e, pose.p_actuator, m_actuator)
        b_minus = magnetics.dipole_field(p_capsule - h * e, pose.p_actuator, m_actuator)
        f_check[:, k] = np.sum(m_capsule * (b_plus - b_minus), axis=1) / (2 * h)
    max_dev = float(np.max(np.abs(f_check - split.f)))

    print(f"actuator at {np.round(pose.p_actuator * 1e3, 1).tolist()} mm, "
          f"axis ω_a = {(np.round(pose.axis, 3) + 0.0).tolist()}")  # + 0.0: no -0.0
    print(f"over one revolution ({len(theta_ax)} angles, α = {alpha_deg:g}°, "
          f"β = {beta_deg:g}°, d = {d_m * 1e3:.0f} mm):")
    for name, v in (("f_p (along heading)", f_p), ("|f_l|", f_l), ("|f_r|", f_r)):
        print(f"  {name:<20} {v.min() * 1e3:7.2f} … {v.max() * 1e3:7.2f} mN")
    print(f"force_split vs the numerical gradient of m_c·B: max difference {max_dev:.1e} N")

    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")  # headless: write a file, open no window
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
        deg = np.degrees(theta_ax)
        ax.plot(deg, f_p * 1e3, label="f_p (signed)")
        ax.plot(deg, f_l * 1e3, label="|f_l|")
        ax.plot(deg, f_r * 1e3, label="|f_r|")
        ax.set_xlabel("θ_ax (°)")
        ax.set_ylabel("force (mN)")
        ax.set_xticks(range(0, 361, 45))
        ax.legend()
        ax.set_title(f"α = {alpha_deg:g}°, β = {beta_deg:g}°, d = {d_m * 1e3:.0f} mm")
        fig.savefig(plot, dpi=120)
        plt.close(fig)
        print(f"wrote {plot}")

    return {
        "f_p_N": (float(f_p.min()), float(f_p.max())),
        "f_l_N": (float(f_l.min()), float(f_l.max())),
        "f_r_N": (float(f_r.min()), float(f_r.max())),
        "max_deviation_N": max_dev,
    }


if __name__ == "__main__":
    from _cli import run

    run(main)
