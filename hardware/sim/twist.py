"""The wall's twist at the capsule from one strain energy (issue 23; ../shared/PHYSICS.md
"Twist: one strain energy, so torque and constriction agree").

The wall at the capsule turns by ψ (rad) about the tube's axis. Each side i of the capsule
is a length ℓ_i of wall (m) from the edge of the capsule's contact to the side's end or
fixation, held there by one of :data:`END_CONDITIONS`:

* ``free``    — no torsional and no axial restraint: the side turns with the wall, no energy;
* ``pinned``  — torsion restrained, axially free: the open section's torsion only;
* ``clamped`` — both restrained: the torsion and the fibres' helical stretch.

With the wall wrung onto the capsule at the wrap radius r_w (the capsule's radius R for a
loose colon, the bore r0 for a bore held open), modulus E, thickness h, shear modulus
G = E/3 (incompressible) and the open section's torsion constant J = P·h³/3 (a bore held
open: the closed ring's 2π·r0³·h),

    U_i(ψ, r_w) = ½·G·J·ψ²/ℓ_i  +  π·r_w·ℓ_i·E·h·ε_i²,    ε_i = √(1 + t_i²) − 1,  t_i = r_w·ψ/ℓ_i

(the helical term for clamped sides only). The wall's torque and the constriction both
derive from it: T = Σ ∂U_i/∂ψ, and the wall presses on the capsule with the share of the
helical fibres' radial force that lies over the capsule's half contact length on each side,
N_tw = Σ (L_c/2)/ℓ_i · ∂U_h,i/∂r_w (small twist: π·E·h·L_c·t⁴ for two equal sides, the
PHYSICS.md formula). Closed forms (c_i = 1/√(1 + t_i²)):

    T_i  = G·J·ψ/ℓ_i + (2π·E·h·r_w³/ℓ_i)·ψ·(1 − c_i)
    dT_i = G·J/ℓ_i  + (2π·E·h·r_w³/ℓ_i)·((1 − c_i) + t_i²·c_i³)
    N_i  = (L_c/2)·π·E·h·ε_i·(ε_i + 2·t_i²·c_i)

These are the *relaxed* (long-time) responses at E; the wall is a standard linear solid
(quasi-linear viscoelastic: instantaneous modulus ratio E₀/E∞, one relaxation time), so the
torque and the constriction each carry an internal variable q with
q̇ = −q/τ + (E₀/E∞ − 1)·d(relaxed response)/dt — bounded creep under a held torque (from
T∞⁻¹(T/ratio) to T∞⁻¹(T)), never the Burgers body's unbounded flow. A separate fixation slip
ψ_s relieves the elastic twist when the wall's torque passes the fixation's threshold; the
energy, the torque and the constriction use the elastic twist ψ_e = ψ − ψ_s only.

Everything here is plain floats: the world calls :func:`twist_response` in every physics
sub-step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: how a side of the twisted wall is held at its end (module doc)
END_CONDITIONS = ("free", "pinned", "clamped")


def end_condition(code: float) -> str:
    """The end condition of a drawn or configured code (0 free, 1 pinned, 2 clamped; a
    draw from [0, 2] is rounded to the nearest)."""
    i = int(round(float(code)))
    if not 0 <= i < len(END_CONDITIONS) or not math.isfinite(float(code)):
        raise ValueError(f"end condition code must be 0 (free), 1 (pinned) or 2 (clamped), "
                         f"got {code!r}")
    return END_CONDITIONS[i]


@dataclass(frozen=True)
class TwistWall:
    """The constants of the twisted wall (SI): ``gj`` G·J (N·m²), ``eh`` E·h (N/m) at the
    relaxed modulus, ``r_w`` the wrap radius (m), ``half_contact`` L_c/2 (m), ``ratio``
    E₀/E∞ (≥ 1), ``tau`` the relaxation time (s), ``failure_strain`` (1)."""

    gj: float
    eh: float
    r_w: float
    half_contact: float
    ratio: float
    tau: float
    failure_strain: float

    def side(self, psi_e: float, ell: float, condition: str) -> tuple[float, float, float,
                                                                     float, float]:
        """(U (J), T (N·m), dT/dψ (N·m/rad), N (N), ε (1)) of one side of length ``ell``
        (m) held by ``condition`` at the elastic twist ``psi_e`` (rad), relaxed."""
        if condition == "free":
            return 0.0, 0.0, 0.0, 0.0, 0.0
        gj = self.gj / ell
        u, t, dt = 0.5 * gj * psi_e * psi_e, gj * psi_e, gj
        if condition == "pinned":
            return u, t, dt, 0.0, 0.0
        r = self.r_w
        tt = r * psi_e / ell
        t2 = tt * tt
        c = 1.0 / math.sqrt(1.0 + t2)
        eps = t2 / (math.sqrt(1.0 + t2) + 1.0)  # √(1 + t²) − 1 without cancellation
        a = 2.0 * math.pi * self.eh * r**3 / ell
        u += math.pi * r * ell * self.eh * eps * eps
        t += a * psi_e * (1.0 - c)
        dt += a * ((1.0 - c) + t2 * c**3)
        n = self.half_contact * math.pi * self.eh * eps * (eps + 2.0 * t2 * c)
        return u, t, dt, n, eps

    def response(self, psi_e: float, ells: tuple[float, float],
                 conditions: tuple[str, str]) -> tuple[float, float, float, float, float]:
        """(U, T, dT/dψ, N, max ε) of both sides (relaxed; :meth:`side`)."""
        u1, t1, d1, n1, e1 = self.side(psi_e, ells[0], conditions[0])
        u2, t2, d2, n2, e2 = self.side(psi_e, ells[1], conditions[1])
        return u1 + u2, t1 + t2, d1 + d2, n1 + n2, max(e1, e2)

    def energy(self, psi_e: float, ells: tuple[float, float], conditions: tuple[str, str],
               r_w: float | None = None) -> float:
        """U (J), relaxed, optionally at another wrap radius (for the constriction's
        finite-difference check: N_i = (L_c/2)/ℓ_i · ∂U_h,i/∂r_w)."""
        w = self if r_w is None else TwistWall(self.gj, self.eh, float(r_w), self.half_contact,
                                               self.ratio, self.tau, self.failure_strain)
        return w.response(psi_e, ells, conditions)[0]


def side_lengths(s_m: float, tube_length_m: float, contact_length_m: float,
                 fixation_m: float, end_code: float, min_length_m: float
                 ) -> tuple[tuple[float, float], tuple[str, str]]:
    """((ℓ_1, ℓ_2) (m), (condition_1, condition_2)) for the capsule's centre at arc length
    ``s_m`` of a tube ``tube_length_m`` long: each side runs from the contact's edge to the
    tube's end where that is nearer than the fixation spacing ``fixation_m`` (the segment's
    end, held as ``end_code`` says: :func:`end_condition`), else to the next fixation (the
    mesentery: pinned); never shorter than ``min_length_m``."""
    half = 0.5 * contact_length_m
    out_l, out_c = [], []
    for to_end in (s_m - half, tube_length_m - s_m - half):
        if to_end < fixation_m:
            out_l.append(max(to_end, min_length_m))
            out_c.append(end_condition(end_code))
        else:
            out_l.append(max(fixation_m, min_length_m))
            out_c.append("pinned")
    return (out_l[0], out_l[1]), (out_c[0], out_c[1])
