"""Tissue twist at the capsule: a Burgers body with local damping, driven by a torque.

The wall at the capsule turns by ψ (rad) about the tube axis. The torque T (N·m)
the capsule applies to the wall (friction + viscous drag) is resisted by

    c0·ψ̇ = T − τ_s,        τ_s = k1·(ψ − ψ_k − ψ_f)       (spring k1 to the body)
    c2·ψ̇_k = τ_s − k2·ψ_k                                  (Kelvin: delayed elasticity)
    c3·ψ̇_f = τ_s                                           (Maxwell dashpot: creep)

so a sustained one-way torque makes ψ grow without bound (ψ_f creeps at T/c3), while
a zero-mean alternating torque leaves ψ bounded (ψ_f integrates a zero-mean torque).
k1 = G·J/L over the free length L to the nearest fixation, with the torsion constant of
a flattened tube, an open section: J = P·h³/3 (perimeter P, wall h; PHYSICS.md), about
40× softer than a closed ring; the time constants c2/k2, c3/k1, c0/k1 and the ratio
k2/k1 are *estimates* in :class:`~hardware.sim.params.WorldParams` (PHYSICS.md: no
torsional data found).

One step of these equations is :func:`twist_step` (implicit in the spring, stable at
any step), the one kernel of the model: :meth:`TissueTwist.advance` applies it to a
prescribed torque, and :class:`hardware.sim.world.SimWorld` to the torque its implicit
contact solve passes to the wall in each sub-step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hardware.sim.params import WorldParams


def twist_step(
    psi: float, psi_k: float, psi_f: float, torque_N_m: float, dt: float,
    k1: float, k2: float, c0: float, c2: float, c3: float,
) -> tuple[float, float, float, float]:
    """Advance the Burgers twist by ``dt`` (s) under the torque T (N·m) on the wall.

    State in: ψ, ψ_k, ψ_f (rad); coefficients k1, k2 (N·m/rad), c0, c2, c3 (N·m·s/rad)
    as in :class:`TwistCoefficients`. The spring k1 is implicit in ψ̇ (c0 + k1·dt), so the
    step is stable at any ``dt``; ψ_k is implicit, ψ_f explicit in the updated spring
    torque. Returns the new (ψ, ψ̇ (rad/s), ψ_k, ψ_f). Plain floats: the world calls this
    in every physics sub-step.
    """
    psidot = (torque_N_m - k1 * (psi - psi_k - psi_f)) / (c0 + k1 * dt)
    psi += dt * psidot
    tau_s = k1 * (psi - psi_k - psi_f)
    psi_k = (psi_k + dt * tau_s / c2) / (1.0 + dt * k2 / c2)
    psi_f += dt * tau_s / c3
    return psi, psidot, psi_k, psi_f


@dataclass(frozen=True)
class TwistCoefficients:
    """k1, k2 (N·m/rad); c0, c2, c3 (N·m·s/rad)."""

    k1: float
    k2: float
    c0: float
    c2: float
    c3: float

    @classmethod
    def from_params(cls, p: WorldParams, k1: float | None = None) -> TwistCoefficients:
        """The coefficients of ``p`` (k1 = ``p.twist_stiffness_N_m_rad``, the loose colon's
        open section, unless given in N·m/rad)."""
        k1 = p.twist_stiffness_N_m_rad if k1 is None else float(k1)
        k2 = k1 * p.twist_delayed_ratio
        return cls(k1=k1, k2=k2, c0=k1 * p.twist_damping_ratio_s, c2=k2 * p.twist_delay_s,
                   c3=k1 * p.twist_creep_s)


class TissueTwist:
    """State (ψ, ψ_k, ψ_f) (rad) of the Burgers twist body; see the module doc."""

    def __init__(self, coefficients: TwistCoefficients | WorldParams | None = None):
        if coefficients is None:
            coefficients = WorldParams()
        if isinstance(coefficients, WorldParams):
            coefficients = TwistCoefficients.from_params(coefficients)
        self.c = coefficients
        self.psi = 0.0
        self.psi_k = 0.0
        self.psi_f = 0.0
        self.psidot = 0.0

    @property
    def spring_torque(self) -> float:
        """τ_s (N·m): the restoring torque the body exerts now."""
        return self.c.k1 * (self.psi - self.psi_k - self.psi_f)

    def advance(self, torque_N_m: float, dt: float) -> float:
        """Apply torque T (N·m) for dt (s); returns ψ (rad)."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        c = self.c
        self.psi, self.psidot, self.psi_k, self.psi_f = twist_step(
            self.psi, self.psi_k, self.psi_f, torque_N_m, dt, c.k1, c.k2, c.c0, c.c2, c.c3
        )
        return self.psi

    def static_twist(self, torque_N_m: float, t_s: float) -> float:
        """Creep ψ(t) under a constant torque applied at t = 0 from rest (quasi-static, c0 → 0).

        ψ = T/k1 + T/k2·(1 − e^(−t·k2/c2)) + T·t/c3: the Burgers creep compliance.
        """
        c = self.c
        return torque_N_m * (
            1.0 / c.k1 + (1.0 - math.exp(-t_s * c.k2 / c.c2)) / c.k2 + t_s / c.c3
        )
