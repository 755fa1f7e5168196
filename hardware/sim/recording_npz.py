"""Simulated localization runs and the contract-3 ``.npz`` that ``rrma-localize`` reads.

A capsule moves along a gently curving path in a plane above the array (speed,
heading and turn rate given), its axis along the path; the actuator is held at
the paper's operating point over it (α, β, d; :func:`core.actuation.actuator_pose`)
and turns by a DMA/CRMA/RRMA schedule; the capsule's moment follows the
actuator's field about the capsule's axis (paper eq. 6). The frames come from
:class:`hardware.sim.array.SimMagnetometerArray`.

Error sources (all optional): sensor errors (:class:`ArrayErrors`), the capsule's
true moment differing from its nominal value (``capsule_moment_error``, relative),
the actuator's true moment differing from the recorded one (``actuator_moment_error``),
the capsule's moment lagging the field (``moment_lag_s``: its roll follows the field's
in-plane direction as a first-order lag of that time constant, ≈ 7° at 360°/s and 20 ms).

``manoeuvre_s`` > 0 starts the run with the acquisition's calibration manoeuvre (the
capsule at rest): in four equal parts, the motor sweeps θ_ax through ±90° and back
about the operating axis; the arm turns the axis by 90° about the vertical; the
motor sweeps again; the arm turns back. Then the capsule moves.

``python -m hardware.sim.recording_npz OUT.npz --mode rrma --seconds 3`` writes one.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.actuation import (
    actuator_moment_dir,
    actuator_pose,
    capsule_moment_dir,
    direction_angles,
    rot_z,
)
from core.localization.model import tangent_basis
from core.magnetics import ACTUATOR_N42_SPHERE_50MM, CAPSULE_N38SH_RING, dipole_field
from core.schedules import AngleSchedule, Mode, ScheduleParams
from hardware.sim.array import ArrayErrors, RingGeometry, SimMagnetometerArray
from hardware.sim.sources import FieldSources


@dataclass
class RunSpec:
    """One simulated run (SI units; angles in rad)."""

    mode: str = "RRMA"
    duration_s: float = 3.0
    period_s: float = 0.01
    speed_m_s: float = 0.0025  # paper: 2.48 mm/s under RRMA
    start: tuple[float, float, float] = (-0.04, -0.02, 0.05)  # m; ~5 cm above the sensors
    heading_rad: float = math.radians(20.0)
    turn_rate_rad_s: float = math.radians(2.0)
    climb_rad: float = 0.0  # path slope out of the horizontal plane
    d_m: float = 0.15
    alpha_rad: float = math.radians(10.0)
    beta_rad: float = 0.0
    theta_ar_rad: float = math.radians(90.0)
    actuator_speed_rad_s: float = math.radians(360.0)
    reverse_rotation: bool = False  # turn the actuator the other way (θ_ax → 2π − θ_ax)
    capsule_moment: float = CAPSULE_N38SH_RING.moment  # nominal (A·m²)
    actuator_moment: float = ACTUATOR_N42_SPHERE_50MM.moment  # nominal (A·m²)
    capsule_moment_error: float = 0.0  # true = nominal·(1 + e)
    actuator_moment_error: float = 0.0  # true = nominal·(1 + e)
    #: m, the magnet's true centre off the recorded one, in the actuator's frame (its
    #: rotation axis, and two directions ⟂ it: core.localization.model.tangent_basis) —
    #: the magnet-in-flange transform measured by hand to a millimetre or two
    actuator_center_error_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    errors: ArrayErrors = field(default_factory=ArrayErrors)
    geometry: RingGeometry = field(default_factory=RingGeometry)
    point_dipole: bool = False  # capsule as a point dipole (model checks only)
    sensor_positions: np.ndarray | None = None
    seed: int = 0
    with_actuator: bool = True
    moment_lag_s: float = 0.0  # time constant of the capsule's roll behind the field (s)
    manoeuvre_s: float = 0.0  # length of the calibration manoeuvre at the start (s)


def _manoeuvre(spec: RunSpec, t: float, pose, theta_sched: float):
    """(θ_ax (rad), actuator axis (3,)) at time ``t`` (s) of the calibration manoeuvre, or
    the schedule's θ and the pose's axis after it (see the module doc)."""
    q = spec.manoeuvre_s / 4.0
    if t >= spec.manoeuvre_s:
        return theta_sched, pose.axis
    phase, u = int(t // q), (t % q) / q
    turned = rot_z(0.5 * math.pi) @ pose.axis
    if phase in (0, 2):  # sweep: θ = π + (π/2) sin(2π u)
        return math.pi + 0.5 * math.pi * math.sin(2.0 * math.pi * u), (
            pose.axis if phase == 0 else turned)
    a = 0.5 * math.pi * (u if phase == 1 else 1.0 - u)
    return math.pi, rot_z(a) @ pose.axis


def _capsule_roll(spec: RunSpec, b_c: np.ndarray, w: np.ndarray, prev: np.ndarray | None):
    """m̂_c: the field's in-plane direction (eq. 6), or lagging behind it."""
    target = capsule_moment_dir(b_c, w)
    if prev is None or spec.moment_lag_s <= 0:
        return target
    prev = prev - (prev @ w) * w
    prev = prev / np.linalg.norm(prev)
    ang = math.atan2(float(np.cross(prev, target) @ w), float(prev @ target))
    ang *= 1.0 - math.exp(-spec.period_s / spec.moment_lag_s)
    c, sn = math.cos(ang), math.sin(ang)
    return prev * c + np.cross(w, prev) * sn + w * (w @ prev) * (1.0 - c)


def simulate_run(spec: RunSpec) -> dict:
    """Simulate ``spec``; returns the contract-3 arrays plus ``true_*`` ground truth and
    ``valid`` (T, N)."""
    if not spec.duration_s > 0:
        raise ValueError(f"duration_s must be > 0 s, got {spec.duration_s}")
    n_t = int(round(spec.duration_s / spec.period_s))
    mode = Mode.parse(spec.mode)
    sched = AngleSchedule(ScheduleParams(mode=mode, theta_ar=spec.theta_ar_rad,
                                         speed=spec.actuator_speed_rad_s))
    state: dict = {}

    def sources() -> FieldSources:
        return state["src"]

    arr = SimMagnetometerArray(sources, spec.sensor_positions, spec.errors, spec.seed,
                               spec.period_s, spec.geometry,
                               capsule_point_dipole=spec.point_dipole)
    s = arr.sensor_positions
    n = len(s)
    out: dict[str, Any] = {
        "readings": np.empty((n_t, n, 3)),
        "valid": np.empty((n_t, n), bool),
        "timestamps": np.empty(n_t),
        "actuator_positions": np.empty((n_t, 3)),
        "actuator_moments": np.empty((n_t, 3)),
        "true_positions": np.empty((n_t, 3)),
        "true_axes": np.empty((n_t, 3)),
        "true_moment_dirs": np.empty((n_t, 3)),
    }
    p = np.array(spec.start, dtype=float)
    m_true_c = spec.capsule_moment * (1.0 + spec.capsule_moment_error)
    m_true_a = spec.actuator_moment * (1.0 + spec.actuator_moment_error)
    mc_dir = None
    t_move = 0.0  # time since the capsule started moving (after the manoeuvre)
    for k in range(n_t):
        t = k * spec.period_s
        head = spec.heading_rad + spec.turn_rate_rad_s * t_move
        w = np.array([math.cos(head) * math.cos(spec.climb_rad),
                      math.sin(head) * math.cos(spec.climb_rad), math.sin(spec.climb_rad)])
        pose = actuator_pose(p, w, spec.d_m, spec.alpha_rad, spec.beta_rad)
        theta, axis = _manoeuvre(spec, t, pose, 0.0)
        if t >= spec.manoeuvre_s:
            theta = sched.step(spec.period_s)
        if spec.reverse_rotation:
            theta = 2.0 * math.pi - theta
        ma_dir = actuator_moment_dir(theta, *direction_angles(axis, "actuator axis"))
        pa_true = pose.p_actuator
        if any(spec.actuator_center_error_m):
            ax = np.asarray(axis, float) / np.linalg.norm(axis)
            frame = np.column_stack([ax, tangent_basis(ax)])
            pa_true = pose.p_actuator + frame @ np.asarray(spec.actuator_center_error_m, float)
        b_c = dipole_field(p, pa_true, ma_dir * m_true_a)
        mc_dir = _capsule_roll(spec, b_c, w, mc_dir)
        if spec.with_actuator:
            pa, ma = pa_true, ma_dir * m_true_a
        else:
            pa, ma = np.array([0.0, 0.0, 10.0]), np.zeros(3)
        state["src"] = FieldSources(t, p.copy(), w, mc_dir * m_true_c, pa, ma, True)
        f = arr.read_frame()
        out["readings"][k] = f.readings
        out["valid"][k] = f.valid
        out["timestamps"][k] = t
        out["actuator_positions"][k] = pose.p_actuator if spec.with_actuator else pa
        out["actuator_moments"][k] = ma_dir * spec.actuator_moment if spec.with_actuator else 0
        out["true_positions"][k] = p
        out["true_axes"][k] = w
        out["true_moment_dirs"][k] = mc_dir
        if t >= spec.manoeuvre_s:
            p = p + w * spec.speed_m_s * spec.period_s
            t_move += spec.period_s
    out["sensor_positions"] = s
    out["background"] = arr.background()
    out["capsule_moment"] = np.float64(spec.capsule_moment)
    out["array"] = arr
    return out


def write_npz(path, run: dict, background: bool = True, actuator: bool = True,
              initial_position: bool = False, truth: bool = True) -> None:
    """Write a contract-3 input (optional keys as chosen) plus ``true_*`` keys."""
    keys = {
        "sensor_positions": run["sensor_positions"],
        "readings": run["readings"],
        "timestamps": run["timestamps"],
        "capsule_moment": run["capsule_moment"],
    }
    if background:
        keys["background"] = run["background"]
    if actuator:
        keys["actuator_positions"] = run["actuator_positions"]
        keys["actuator_moments"] = run["actuator_moments"]
    if initial_position:
        keys["initial_position"] = run["true_positions"][0]
    if truth:
        for k in ("true_positions", "true_axes", "true_moment_dirs", "valid"):
            keys[k] = run[k]
    np.savez(path, **keys)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hardware.sim.recording_npz",
                                 description="write a simulated contract-3 localization input")
    ap.add_argument("out", help="output .npz")
    ap.add_argument("--mode", default="RRMA", help="DMA, CRMA or RRMA")
    ap.add_argument("--seconds", type=float, default=3.0, help="duration (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-background", action="store_true")
    ap.add_argument("--no-actuator", action="store_true",
                    help="actuator absent (no actuator keys written)")
    a = ap.parse_args(argv)
    try:
        spec = RunSpec(mode=a.mode, duration_s=a.seconds, seed=a.seed,
                       with_actuator=not a.no_actuator)
        if a.no_background:
            spec.errors = ArrayErrors(offset_max_T=0.0)
        run = simulate_run(spec)
    except ValueError as e:
        print(f"recording_npz: error: {e}", file=sys.stderr)
        return 2
    write_npz(a.out, run, background=not a.no_background, actuator=not a.no_actuator)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
