"""The RRMA actuation model, paper eqs. (1)–(8), Section III-A.

All angles in radians, lengths in m, moments in A·m², forces in N.
Rotations follow the paper: ``Rot_k(θ)`` turns by θ about +k, and

* ω̂_dc = Rz(θcz) Ry(−θcy) x̂                                (eq. 1)
* m̂_a  = Rz(θaz) Ry(−θay) Rx(θax) ẑ                          (eq. 2)
* ω̂_a  = normalize((3 r̂ r̂ᵀ − I) ω̂_dc)                        (eq. 3)
* r = p_c − p_a = d Rz(θcz) Ry(−θcy) Rx(β) Ry(α) (0, 0, −1)   (eq. 4)
* ω̂_a  = Rz(θaz) Ry(−θay) x̂                                 (eq. 5′, angles of ω_a)
* b_c  = dipole field of the actuator at the capsule          (eq. 5)
* m̂_c  = normalize(b_c − (b_cᵀ ω̂_c) ω̂_c)                      (eq. 6)
* f    = dipole force on the capsule                          (eq. 7)

Functions are vectorized over θ_ax where it makes sense; degenerate inputs
raise :class:`ValueError` naming the argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core import magnetics

_EPS = 1e-12


# --------------------------------------------------------------------------
# Rotation matrices (vectorized over the angle)
# --------------------------------------------------------------------------


def rot_x(theta) -> np.ndarray:
    """Rot_x(θ), shape (..., 3, 3), θ in rad."""
    t = np.asarray(theta, dtype=float)
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(t.shape + (3, 3))


def rot_y(theta) -> np.ndarray:
    """Rot_y(θ), shape (..., 3, 3), θ in rad."""
    t = np.asarray(theta, dtype=float)
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(t.shape + (3, 3))


def rot_z(theta) -> np.ndarray:
    """Rot_z(θ), shape (..., 3, 3), θ in rad."""
    t = np.asarray(theta, dtype=float)
    c, s = np.cos(t), np.sin(t)
    o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(t.shape + (3, 3))


def unit(v, name: str = "vector") -> np.ndarray:
    """Normalize a vector (..., 3); raise naming ``name`` if any is (near) zero."""
    v = np.asarray(v, dtype=float)
    if v.shape == () or v.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {v.shape}")
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {v}")
    if np.any(n < _EPS):
        raise ValueError(f"{name} must be non-zero, got {v}")
    return v / n


# --------------------------------------------------------------------------
# Eqs. (1), (5'): direction <-> angles
# --------------------------------------------------------------------------


def direction_angles(w, name: str = "omega_dc") -> tuple[float, float]:
    """(θz, θy) in rad with ŵ = Rz(θz) Ry(−θy) x̂ (eqs. 1 and 5′).

    θz ∈ [0, 2π) (atan2 of the horizontal part; 0 for a vertical ŵ), θy ∈ [−π/2, π/2].
    """
    w = unit(w, name)
    tz = float(np.mod(np.arctan2(w[1], w[0]), 2 * np.pi))
    if tz >= 2 * np.pi:  # mod of a tiny negative angle rounds up to 2π
        tz = 0.0
    # = arcsin(ŵ_z), but well conditioned near the vertical (arcsin loses √ε there)
    ty = float(np.arctan2(w[2], np.hypot(w[0], w[1])))
    return tz, ty


def direction_from_angles(theta_z, theta_y) -> np.ndarray:
    """ŵ = Rz(θz) Ry(−θy) x̂ = (cos θy cos θz, cos θy sin θz, sin θy)."""
    tz, ty = np.asarray(theta_z, float), np.asarray(theta_y, float)
    return np.stack([np.cos(ty) * np.cos(tz), np.cos(ty) * np.sin(tz), np.sin(ty)], axis=-1)


def heading_frame(omega_dc) -> np.ndarray:
    """Rz(θcz) Ry(−θcy): the rotation taking x̂ to ω̂_dc (3×3)."""
    tz, ty = direction_angles(omega_dc, "omega_dc")
    return rot_z(tz) @ rot_y(-ty)


# --------------------------------------------------------------------------
# Eq. (4): actuator offset; eq. (3): actuator axis; eq. (2): actuator moment
# --------------------------------------------------------------------------


def actuator_offset(d: float, alpha: float, beta: float, omega_dc) -> np.ndarray:
    """r = p_c − p_a (m), eq. (4).

    d (m) > 0 is the capsule–actuator distance; α, β (rad) as in Fig. 2(a)(b).
    """
    if not np.isfinite(d) or d <= 0:
        raise ValueError(f"d must be > 0 m, got {d}")
    for nm, v in (("alpha", alpha), ("beta", beta)):
        if not np.isfinite(v):
            raise ValueError(f"{nm} must be finite, got {v}")
    frame = heading_frame(omega_dc)
    return d * (frame @ rot_x(beta) @ rot_y(alpha) @ np.array([0.0, 0.0, -1.0]))


def actuator_axis(r, omega_dc) -> np.ndarray:
    """ω̂_a = normalize((3 r̂ r̂ᵀ − I) ω̂_dc), eq. (3) (Mahoney & Abbott 2014).

    ``r`` (m) is p_c − p_a; the returned axis makes the actuator's field at p_c
    rotate about ω̂_dc. |(3 r̂ r̂ᵀ − I) ω̂| ≥ 1, so the axis is always defined.
    """
    rh = unit(r, "r")
    w = unit(omega_dc, "omega_dc")
    return unit(3.0 * rh * np.dot(rh, w) - w, "omega_a")


def actuator_moment_dir(theta_ax, theta_az: float, theta_ay: float) -> np.ndarray:
    """m̂_a = Rz(θaz) Ry(−θay) Rx(θax) ẑ, eq. (2); θ_ax may be an array → (..., 3)."""
    t = np.asarray(theta_ax, dtype=float)
    local = np.stack([np.zeros_like(t), -np.sin(t), np.cos(t)], axis=-1)  # Rx(θ) ẑ
    frame = rot_z(theta_az) @ rot_y(-theta_ay)
    return local @ frame.T


def magnet_frame(axis, roll: float) -> np.ndarray:
    """(3, 3): the actuator magnet's mounting frame in bed axes, its columns (x, y, z): x the
    motor's zero direction m̂_a(θ_ax = roll) (:class:`core.devices.ArmState`: θ_ax =
    motor angle + roll), z the rotation axis, y = z × x. Fixed to the flange (it does not
    turn with the motor): a centre offset of the magnet in it is a mounting error."""
    z = unit(axis, "axis")
    x = actuator_moment_dir(roll, *direction_angles(z, "axis"))
    return np.column_stack([x, np.cross(z, x), z])


def capsule_moment_dir(b_c, omega_c) -> np.ndarray:
    """m̂_c = normalize(b_c − (b_cᵀ ω̂_c) ω̂_c), eq. (6): the moment turns about ω̂_c only.

    ``b_c`` (T) may be (..., 3); raises if the field is parallel to ω̂_c.
    """
    b = np.asarray(b_c, dtype=float)
    w = unit(omega_c, "omega_c")
    perp = b - np.einsum("...i,i->...", b, w)[..., None] * w
    n = np.linalg.norm(perp, axis=-1, keepdims=True)
    scale = np.max(np.linalg.norm(b, axis=-1)) if b.size else 0.0
    if np.any(n <= 1e-9 * max(scale, _EPS)):
        raise ValueError("b_c is parallel to omega_c: the capsule moment (eq. 6) is undefined")
    return perp / n


# --------------------------------------------------------------------------
# The actuator pose for a capsule pose, and the force split
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ActuatorPose:
    """Where the actuator goes for a capsule at ``p_capsule`` (all world frame, SI).

    p_actuator = p_capsule − r;  axis = ω̂_a;  (theta_az, theta_ay) its eq. (5′) angles.
    """

    p_capsule: np.ndarray  # (3,) m
    omega_dc: np.ndarray  # (3,) unit
    r: np.ndarray  # (3,) m, p_c − p_a
    p_actuator: np.ndarray  # (3,) m
    axis: np.ndarray  # (3,) unit ω̂_a
    theta_az: float  # rad
    theta_ay: float  # rad

    def moment_dir(self, theta_ax) -> np.ndarray:
        """m̂_a for rotation angle(s) θ_ax (rad), eq. (2)."""
        return actuator_moment_dir(theta_ax, self.theta_az, self.theta_ay)

    def plane_normal(self) -> np.ndarray:
        """Unit normal of plane U (spanned by r and ω̂_dc): n̂ = normalize(r × ω̂_dc)."""
        return unit(np.cross(self.r, self.omega_dc), "r x omega_dc (heading parallel to r)")


def actuator_pose(p_capsule, omega_dc, d: float, alpha: float, beta: float) -> ActuatorPose:
    """Actuator position and rotation axis for the operator's (α, β, d), eqs. (3)–(5′).

    The same as :func:`actuator_offset`, :func:`actuator_axis` and
    :func:`direction_angles` composed (tested), written out in floats: the controller and
    the simulated open loop ask for it every tick."""
    p_c = np.asarray(p_capsule, dtype=float).reshape(3)
    w = unit(omega_dc, "omega_dc")
    if not math.isfinite(d) or d <= 0:
        raise ValueError(f"d must be > 0 m, got {d}")
    for nm, v in (("alpha", alpha), ("beta", beta)):
        if not math.isfinite(v):
            raise ValueError(f"{nm} must be finite, got {v}")
    r, axis, taz, tay = _pose_floats(float(w[0]), float(w[1]), float(w[2]), float(d),
                                     float(alpha), float(beta))
    r_a = np.array(r)
    return ActuatorPose(p_c, w, r_a, p_c - r_a, np.array(axis), taz, tay)


def _angles(x: float, y: float, z: float) -> tuple[float, float]:
    """:func:`direction_angles` of a unit (x, y, z), in floats."""
    tz = math.atan2(y, x) % (2 * math.pi)
    if tz >= 2 * math.pi:
        tz = 0.0
    return tz, math.atan2(z, math.hypot(x, y))


def _pose_floats(w0: float, w1: float, w2: float, d: float, alpha: float, beta: float):
    """(r, ω̂_a, θaz, θay) of eqs. (3)–(5′) for a unit heading (w0, w1, w2): r = d·F·Rx(β)
    Ry(α)(0, 0, −1) with F = Rz(θcz) Ry(−θcy), whose columns are ω̂_dc, Rz(θcz) ŷ and
    Rz(θcz) Ry(−θcy) ẑ."""
    tz, ty = _angles(w0, w1, w2)
    cz, sz, cy, sy = math.cos(tz), math.sin(tz), math.cos(ty), math.sin(ty)
    sa, ca, sb, cb = math.sin(alpha), math.cos(alpha), math.sin(beta), math.cos(beta)
    v0, v1, v2 = -sa, sb * ca, -cb * ca  # Rx(β) Ry(α) (0, 0, −1)
    f0 = (cy * cz, cy * sz, sy)  # F x̂
    f1 = (-sz, cz, 0.0)  # F ŷ
    f2 = (-sy * cz, -sy * sz, cy)  # F ẑ
    r = tuple(d * (v0 * f0[k] + v1 * f1[k] + v2 * f2[k]) for k in range(3))
    n = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    rh = (r[0] / n, r[1] / n, r[2] / n)
    rw = rh[0] * w0 + rh[1] * w1 + rh[2] * w2
    a = (3.0 * rh[0] * rw - w0, 3.0 * rh[1] * rw - w1, 3.0 * rh[2] * rw - w2)
    na = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])  # ≥ 1: always defined
    axis = (a[0] / na, a[1] / na, a[2] / na)
    taz, tay = _angles(*axis)
    return r, axis, taz, tay


@dataclass(frozen=True)
class ForceSplit:
    """f and its parts over θ_ax (all (n, 3), N, world frame)."""

    theta_ax: np.ndarray  # (n,) rad
    f: np.ndarray
    f_p: np.ndarray  # along ω̂_dc
    f_l: np.ndarray  # along the normal of plane U
    f_r: np.ndarray  # the rest: f − f_p − f_l
    m_capsule_dir: np.ndarray  # (n, 3) m̂_c used


def force_split(
    pose: ActuatorPose,
    theta_ax,
    m_actuator: float,
    m_capsule: float,
    omega_c=None,
) -> ForceSplit:
    """Magnetic force on the capsule and its f_p / f_l / f_r split (eqs. 6–7, Fig. 2(d)).

    ``m_actuator``, ``m_capsule`` are moment magnitudes (A·m²); ``omega_c`` is the
    capsule's current axis (defaults to ω̂_dc, as in Fig. 2(e)).
    """
    if not m_actuator > 0:
        raise ValueError(f"m_actuator must be > 0 A·m², got {m_actuator}")
    if not m_capsule > 0:
        raise ValueError(f"m_capsule must be > 0 A·m², got {m_capsule}")
    t = np.atleast_1d(np.asarray(theta_ax, dtype=float))
    wc = pose.omega_dc if omega_c is None else unit(omega_c, "omega_c")
    ma = m_actuator * pose.moment_dir(t)  # (n, 3)
    b = magnetics.dipole_field(pose.p_capsule, pose.p_actuator, ma)
    mc_dir = capsule_moment_dir(b, wc)
    f = magnetics.dipole_force(pose.p_actuator, ma, pose.p_capsule, m_capsule * mc_dir)
    w = pose.omega_dc
    n = pose.plane_normal()
    f_p = (f @ w)[:, None] * w
    f_l = (f @ n)[:, None] * n
    return ForceSplit(t, f, f_p, f_l, f - f_p - f_l, mc_dir)
