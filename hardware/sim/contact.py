"""The lumen wall the capsule slides on: its loads, its friction and the one slip law.

:class:`WallContact` holds what the wall of one tube is — the friction coefficient along it
(seeded smooth heterogeneity), the distension load of a bore held open, the per-lumen
constants of the trough, the side wall, the twist's constriction and a stricture — and
the slip law :meth:`hardware.sim.world.SimWorld.step` applies in every sub-step: the
nose/peel term, the shear-thinning mucus film and the isotropic Coulomb disc
(:func:`coulomb_disc_force4`), all implicit. Equations: ``docs/simulation.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hardware.sim.params import WorldParams
from hardware.sim.tubes import Tube, _smooth_noise

Vec3 = tuple[float, float, float]


@dataclass(slots=True)
class ContactLoads:
    """Loads at the end of the last chunk (SI; vectors in the tube frame (t, n_v, n_l))."""

    normal: float = 0.0  # N, total wall normal load (all contacts)
    bottom: float = 0.0  # N, bottom contact (trough)
    top: float = 0.0  # N, top contact (draped wall, or the lift against it)
    side: float = 0.0  # N, side wall (capsule ends against the taut side)
    constriction: float = 0.0  # N, twisted segment pressing on the capsule
    friction: float = 0.0  # N, |Coulomb + film friction| on the slip
    friction_axial: float = 0.0  # N, axial friction (Coulomb + film)
    film_axial: float = 0.0  # N, the film's axial part
    nose: float = 0.0  # N, the nose/peel force (axial)
    friction_torque: float = 0.0  # N·m, torque on the wall
    fmag: Vec3 = (0.0, 0.0, 0.0)  # N, magnetic force (t, n_v, n_l)
    env: float = 0.0  # N, environmental (stricture-opening) resistance
    lag: float = 0.0  # rad, in-plane field direction ahead of the moment (wrapped)
    tau_m: float = 0.0  # N·m, magnetic torque about the axis
    tau_yaw: float = 0.0  # N·m, magnetic torque turning the axis towards n_l
    slip: float = 0.0  # m/s, |slip| relative to the wall


def coulomb_disc_force(vs: float, us: float, a1: float, a2: float,
                       fmax: float) -> tuple[float, float]:
    """Isotropic Coulomb friction, implicit: (f1, f2) (N) on two slip directions
    (:func:`coulomb_disc_force4` with the other two slips zero)."""
    f1, f2, _, _ = coulomb_disc_force4(vs, us, 0.0, 0.0, a1, a2, 1.0, 1.0, fmax)
    return f1, f2


def coulomb_disc_force4(
    u1: float, u2: float, u3: float, u4: float,
    a1: float, a2: float, a3: float, a4: float, fmax: float,
) -> tuple[float, float, float, float]:
    """Isotropic Coulomb friction, implicit, on four slip components: (f1..f4) (N).

    ``u_i`` (m/s): the free slip the step would reach without this friction; ``a_i``
    (m/s per N): how much a friction force reduces each; ``fmax`` (N): the disc
    |f| ≤ μN. Sticks when the force that stops every slip lies in the disc; otherwise
    slips along u_i·λ/(λ + a_i·fmax), λ = |slip| ≥ 0 the root of the convex decreasing
    Σ(u_i/(λ + a_i·fmax))² = 1 (Newton from 0, monotone). The returned f_i has the sign
    of the slip (it reduces it): the force on the capsule is −f_i.
    """
    if fmax <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    b1, b2, b3, b4 = a1 * fmax, a2 * fmax, a3 * fmax, a4 * fmax
    q1, q2, q3, q4 = u1 / b1, u2 / b2, u3 / b3, u4 / b4
    if q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4 <= 1.0:  # stick
        return u1 / a1, u2 / a2, u3 / a3, u4 / a4
    # start left of the root: each term ≤ 1 there, so λ ≥ |u_i| − b_i for every i
    lam = max(0.0, abs(u1) - b1, abs(u2) - b2, abs(u3) - b3, abs(u4) - b4)
    for _ in range(40):
        d1, d2, d3, d4 = lam + b1, lam + b2, lam + b3, lam + b4
        e1, e2, e3, e4 = u1 / d1, u2 / d2, u3 / d3, u4 / d4
        gval = e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4 - 1.0
        if gval < 1e-12:
            break
        lam += gval / (2.0 * (e1 * e1 / d1 + e2 * e2 / d2 + e3 * e3 / d3 + e4 * e4 / d4))
    return (fmax * u1 / (lam + b1), fmax * u2 / (lam + b2), fmax * u3 / (lam + b3),
            fmax * u4 / (lam + b4))


class ChunkConstants(NamedTuple):
    """Per-chunk constants of the sub-step loop (plain floats; see :meth:`WallContact.chunk`)."""

    wd: float  # N, drape weight on top
    kt: float  # 1/m, trough curvature: k_y = N_bottom·kt
    room: float  # m, lateral room before the side wall is taut
    k_side: float  # N/m, side-wall stiffness
    dfe: float  # N, lumen-opening loss ΔF
    tau_e: float  # s/m, τ/ℓ of the lumen-opening resistance
    k_tw: float  # N, constriction scale E·h·π·D·L_c/r0
    g_tw: float  # 1/rad, tan γ per rad of twist: r0/L
    cg: float  # cos γ of the in-section vertical in the (u1, u2) frame
    sg: float  # sin γ
    kappa: float  # 1/m, curvature of the centreline towards n_l


def side_wall(k: ChunkConstants, y: float, chi: float, half: float):
    """(normal load (N), lateral force (N), yaw moment (N·m), stiffness (N/m)) of the
    taut side wall on the capsule's ends at ±``half`` (m) for the lateral offset y (m) and
    yaw χ (rad): each end beyond the lateral room presses with k_side × its penetration."""
    n_side = fs = ms = stiff = 0.0
    for arm in (half, -half):
        ye = y + arm * math.sin(chi)
        pen = abs(ye) - k.room
        if pen > 0.0:
            f = -k.k_side * pen if ye > 0 else k.k_side * pen
            fs += f
            ms += arm * f
            n_side += k.k_side * pen
            stiff += k.k_side
    return n_side, fs, ms, stiff


class WallContact:
    """The wall of ``tube`` under the capsule (``params``; ``seed`` shapes the friction's
    heterogeneity along the tube).

    ``held_open``: a bore held open (no drape, no nose term, a closed ring in torsion)
    rather than a loose, flattened lumen. After each :meth:`slip_law`,
    ``film_axial_N`` and ``nose_force_N`` (N) are its film's and nose term's axial parts.
    """

    def __init__(self, tube: Tube, params: WorldParams, seed: int):
        p = self.params = params
        self.held_open = tube.wall == "open"
        self._R = p.capsule_radius_m
        # the slip law: Coulomb + film everywhere; the nose/peel term opens a collapsed lumen
        # (none ahead in a bore held open)
        self._film = (p.film_coefficient_N_s_m, p.film_exponent - 1.0,
                      1.0 / p.film_ref_speed_m_s, p.film_plateau_speed_m_s)
        self._nose = 0.0 if self.held_open else p.nose_resistance_N
        self._chunk_r0 = math.nan
        self._chunk_k: ChunkConstants | None = None
        self.film_axial_N, self.nose_force_N = 0.0, 0.0
        # the wall's friction coefficient along the tube (seeded smooth heterogeneity)
        s_grid, _, r_grid = tube.samples
        rng = np.random.default_rng([0x5EED, int(seed)])
        noise = _smooth_noise(rng, s_grid, p.mu_variation_wavelength_m)
        self._mu_grid = (p.mu * np.maximum(0.2, 1.0 + p.mu_variation * noise)).tolist()
        self._ndist_grid = [p.distension_load_N(r) for r in r_grid.tolist()]
        self._ds = tube.length / (len(s_grid) - 1)

    def wall_at(self, s_m: float) -> tuple[float, float]:
        """(μ, distension load (N)) of the wall at arc length ``s_m`` (m), on the tube's
        sample grid."""
        i = min(int(s_m / self._ds), len(self._mu_grid) - 1)
        return self._mu_grid[i], self._ndist_grid[i]

    def chunk(self, r0: float, lateral: tuple) -> ChunkConstants:
        """The per-chunk constants at natural radius r0 (m) and the lateral frame; the
        r0-dependent part is kept for the last r0 (most chunks see the same lumen)."""
        if r0 != self._chunk_r0 or self._chunk_k is None:
            p, held = self.params, self.held_open
            r = self._R
            dfe = tau_e = 0.0
            if r0 < r:
                dfe, ell = p.env_loss(r0)
                tau_e = p.wall_relaxation_s / ell
            kt = 1.0 / max(r0 - r, 1e-4) if held else 1.0 / p.trough_radius_m
            k_tw = (p.wall_modulus_Pa * p.wall_thickness_m * math.pi * p.capsule_diameter_m
                    * p.contact_length_m / r0)
            self._chunk_r0 = r0
            self._chunk_k = ChunkConstants(
                wd=0.0 if held else p.drape_weight_N(r0), kt=kt,
                room=p.lateral_room_m(r0, held_open=held),
                k_side=p.side_wall_stiffness_N_m(r0),
                dfe=dfe, tau_e=tau_e, k_tw=k_tw, g_tw=r0 / p.twist_free_length_m,
                cg=1.0, sg=0.0, kappa=0.0,
            )
        _, _, gamma, kappa = lateral
        return self._chunk_k._replace(cg=math.cos(gamma), sg=math.sin(gamma), kappa=kappa)

    def film_force_N(self, slip_m_s: float, coefficient_at_m_s: float | None = None) -> float:
        """|F_film| (N) of the shear-thinning film at the slip speed |u| (m/s), its
        coefficient taken at ``coefficient_at_m_s`` (default: at |u|; the slip law takes the
        previous sub-step's slip)."""
        cf, nm1, inv_ref, u0 = self._film
        if cf <= 0.0:
            return 0.0
        u = abs(slip_m_s)
        uc = u if coefficient_at_m_s is None else abs(coefficient_at_m_s)
        return cf * ((uc if uc > u0 else u0) * inv_ref) ** nm1 * u

    def slip_law(self, vs: float, us: float, ys: float, cs: float, a1: float, a2: float,
                 a3: float, a4: float, fmax: float, slip_prev: float):
        """The one slip law on the free slips (axial, roll, lateral, yaw·ℓ) (m/s) with
        their compliances (m/s per N): the rate-independent nose term as an exact axial
        projection, the shear-thinning film as a linear drag at the coefficient of the
        previous slip ``slip_prev`` (m/s), the Coulomb disc |f| ≤ ``fmax`` exactly. Returns
        the total friction (f_axial, f_roll, f_lateral, f_yaw) (N, signed like the slip:
        the force on the capsule is −f), the Coulomb roll part and the new |slip|."""
        fh = self._nose * a1
        if vs > fh:
            vs, fn = vs - fh, self._nose
        elif vs < -fh:
            vs, fn = vs + fh, -self._nose
        else:
            vs, fn = 0.0, vs / a1
        cf, nm1, inv_ref, u0 = self._film
        cf = cf * ((slip_prev if slip_prev > u0 else u0) * inv_ref) ** nm1 if cf > 0 else 0.0
        d1, d2, d3, d4 = 1.0 + a1 * cf, 1.0 + a2 * cf, 1.0 + a3 * cf, 1.0 + a4 * cf
        vs, us, ys, cs = vs / d1, us / d2, ys / d3, cs / d4
        a1, a2, a3, a4 = a1 / d1, a2 / d2, a3 / d3, a4 / d4
        f1, f2, f3, f4 = coulomb_disc_force4(vs, us, ys, cs, a1, a2, a3, a4, fmax)
        u1, u2, u3, u4 = vs - a1 * f1, us - a2 * f2, ys - a3 * f3, cs - a4 * f4
        self.film_axial_N, self.nose_force_N = cf * u1, fn
        return (fn + f1 + cf * u1, f2 + cf * u2, f3 + cf * u3, f4 + cf * u4, f2,
                math.sqrt(u1 * u1 + u2 * u2 + u3 * u3 + u4 * u4))

    def report(self, o: ContactLoads, loads: tuple, forces: tuple, lag: float,
               env: float) -> None:
        """The last sub-step's loads (bottom, top, total, side, constriction) (N), friction
        forces (:meth:`slip_law`'s result), lag (rad) and stricture resistance (N) into
        ``o``."""
        o.bottom, o.top, o.normal, o.side, o.constriction = loads
        f1, f2, f3, f4 = forces[0], forces[1], forces[2], forces[3]
        o.friction = math.sqrt(f1 * f1 + f2 * f2 + f3 * f3 + f4 * f4)
        o.friction_axial, o.friction_torque = f1, self._R * f2
        o.film_axial, o.nose = self.film_axial_N, self.nose_force_N
        o.env, o.lag, o.slip = env, lag, forces[5]
