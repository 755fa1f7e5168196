"""The actuator's field and force at the capsule, in the bilinear form the world integrates.

Over one chunk of :meth:`hardware.sim.world.SimWorld.step` the actuator's moment is
m_a(θ_ax) = cos θ_ax·e_c + sin θ_ax·e_s (A·m², :func:`actuator_basis`) and the capsule's
m_c(φ) = M_c·(cos φ·u1' + sin φ·u2'): the dipole field is linear in m_a and the dipole
force bilinear in (m_a, m_c), so the field for e_c, e_s and the force for the four pairs
(e_c, e_s) × (u1', u2') give both exactly at any θ_ax and φ (:func:`magnetic_load`).

The coefficients are :mod:`core.magnetics`' point dipole — field (paper eq. 5) and force
(eq. 7), μ0 = :data:`core.magnetics.MU0` — written out in plain floats and projected on
the frames the integrator works in. At 3-vectors numpy's per-call cost dominates: the
same coefficients through :func:`core.magnetics.dipole_field` and
:func:`core.magnetics.dipole_force` took ≈ 80 µs a chunk against ≈ 14 µs here, and the
world alone (``rrma-bench sim --no-sensors``) ran 1.5× slower.
``tests/test_sim_world.py`` holds every coefficient to :mod:`core.magnetics`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from core.magnetics import MU0_OVER_4PI

_K = MU0_OVER_4PI  # μ0/4π (T·m/A), core.magnetics

Vec3 = tuple[float, float, float]


class FieldCoefficients(NamedTuple):
    """The actuator's field and force at the capsule for one chunk, bilinear in
    (cos θ_ax, sin θ_ax) × (cos φ, sin φ).

    ``Bt``, ``B1``, ``B2`` (T per unit of (cos θ_ax, sin θ_ax)): the field along the
    capsule's axis c and its roll frame (u1', u2'); ``Ft``, ``Fv``, ``Fl`` (N per A·m² of
    the capsule, flattened (cc, cs, sc, ss)): the force along the tube frame (t, n_v, n_l)
    (tangent, in-section vertical, lateral); ``g`` the weight (N) along (t, n_v, n_l);
    ``frame`` the capsule frame ``(p, c, u1', u2', r0)`` (position with the lateral
    offset, axis with the yaw; r0 the lumen's natural radius); ``lateral``
    ``(n_l, n_v, γ, κ_l)`` (see :meth:`hardware.sim.tubes.Tube.lateral_fast`).
    """

    Bt: list[float]
    B1: list[float]
    B2: list[float]
    Ft: list[float]
    Fv: list[float]
    Fl: list[float]
    g: Vec3
    frame: tuple
    lateral: tuple


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def actuator_basis(axis, moment_Am2: float) -> tuple[Vec3, Vec3]:
    """(e_c, e_s) (A·m², tuples): m_a(θ_ax) = cos θ_ax·e_c + sin θ_ax·e_s for the arm
    axis ``axis`` (3,) unit and the actuator's moment ``moment_Am2`` (A·m²).

    e_c = M·Rz(θaz)Ry(−θay)ẑ, e_s = −M·Rz(θaz)Ry(−θay)ŷ (eq. 2, with the angles of the
    axis as in :func:`core.actuation.direction_angles`, written out in floats).
    """
    ax0, ax1, ax2 = float(axis[0]), float(axis[1]), float(axis[2])
    cb = math.hypot(ax0, ax1)
    sb = ax2
    if cb > 1e-12:
        ca, sa = ax0 / cb, ax1 / cb
    else:
        ca, sa = 1.0, 0.0
    ma = moment_Am2
    return (-sb * ca * ma, -sb * sa * ma, cb * ma), (sa * ma, -ca * ma, 0.0)


def field_coefficients(frame: tuple, lateral: tuple, t: Vec3, p_actuator, basis: tuple,
                       weight_N: float) -> FieldCoefficients:
    """The bilinear coefficients at the capsule frame ``frame`` ``(p (m), c, u1', u2',
    r0 (m))`` with the tube's lateral frame ``lateral`` ``(n_l, n_v, γ, κ_l)`` and tangent
    ``t``, for the actuator at ``p_actuator`` (3,) m with the moment basis ``basis``
    ``(e_c, e_s)`` (A·m²) and the capsule's weight ``weight_N`` (N)."""
    pos, c, v1, v2, _ = frame
    nl, nv = lateral[0], lateral[1]
    pa = p_actuator
    r = (pos[0] - float(pa[0]), pos[1] - float(pa[1]), pos[2] - float(pa[2]))
    r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    inv_r2 = 1.0 / r2
    inv_r3 = inv_r2 / math.sqrt(r2)
    kf, kb = 3.0 * _K * inv_r3 * inv_r2, _K * inv_r3
    fbasis = (t, nv, nl)  # force components along the tube frame
    cbasis = (c, v1, v2)  # field components along the capsule frame
    rq = [_dot(r, q) for q in fbasis]
    rb = [_dot(r, q) for q in cbasis]
    mq = ([_dot(v1, q) for q in fbasis], [_dot(v2, q) for q in fbasis])
    b_all: list[list[float]] = [[], [], []]  # along (c, u1', u2'), per e
    fq: list[list[float]] = [[], [], []]  # q index → (cc, cs, sc, ss)
    for e in basis:
        a_k = _dot(e, r)
        ar = 3.0 * a_k * inv_r2
        eb = [_dot(e, q) for q in cbasis]
        eq = [_dot(e, q) for q in fbasis]
        for i in range(3):  # eq. 5: B = K (3 (m·r) r / r⁵ − m / r³)
            b_all[i].append(kb * (ar * rb[i] - eb[i]))
        for li in (0, 1):  # capsule moment basis u1', u2' (unit; scaled by m_c later)
            c_l, d_kl, m_l = rb[li + 1], eb[li + 1], mq[li]
            w5 = 5.0 * a_k * c_l * inv_r2
            for qi in range(3):  # eq. 7
                fq[qi].append(kf * (a_k * m_l[qi] + c_l * eq[qi] + (d_kl - w5) * rq[qi]))
    return FieldCoefficients(
        b_all[0], b_all[1], b_all[2], fq[0], fq[1], fq[2],
        (-weight_N * t[2], -weight_N * nv[2], -weight_N * nl[2]), frame, lateral,
    )


def magnetic_load(
    c: FieldCoefficients, m_capsule: float, ct: float, st: float, cp: float, sp: float
) -> tuple[float, float, float, float, float, float, float]:
    """(τ_m (N·m) about the capsule's axis, f_t, f_v, f_l (N) along the tube frame,
    b_t, b_1, b_2 (T) along the capsule frame) for cos/sin θ_ax = ct, st and cos/sin φ =
    cp, sp: the bilinear forms of ``c`` evaluated (``m_capsule`` in A·m²)."""
    Bt, B1, B2, Ft, Fv, Fl = c[0], c[1], c[2], c[3], c[4], c[5]
    b1 = ct * B1[0] + st * B1[1]
    b2 = ct * B2[0] + st * B2[1]
    bt = ct * Bt[0] + st * Bt[1]
    w_cc, w_cs, w_sc, w_ss = ct * cp, ct * sp, st * cp, st * sp
    return (
        m_capsule * (cp * b2 - sp * b1),
        m_capsule * (w_cc * Ft[0] + w_cs * Ft[1] + w_sc * Ft[2] + w_ss * Ft[3]),
        m_capsule * (w_cc * Fv[0] + w_cs * Fv[1] + w_sc * Fv[2] + w_ss * Fv[3]),
        m_capsule * (w_cc * Fl[0] + w_cs * Fl[1] + w_sc * Fl[2] + w_ss * Fl[3]),
        bt, b1, b2,
    )


def field_roll(c: FieldCoefficients, theta_rad: float) -> float:
    """Roll angle (rad, from u1') of the actuator's in-plane field at the capsule for
    θ_ax = ``theta_rad``."""
    b1 = math.cos(theta_rad) * c.B1[0] + math.sin(theta_rad) * c.B1[1]
    b2 = math.cos(theta_rad) * c.B2[0] + math.sin(theta_rad) * c.B2[1]
    return math.atan2(b2, b1)
