"""Actuation modes as angle schedules θ_ax(t) with motor speed and acceleration limits.

* DMA  — dragging: the actuator holds θ_ax = 180° (mod 360°).
* CRMA — continuous rotation at ``speed`` (rad/s) in +θ_ax.
* RRMA — reciprocation between 180° − θ_ar and 180° + θ_ar at ``speed``.
* Auto — the autopilot (:mod:`core.controller.autopilot`): the RRMA schedule with the
  θ_ar and speed the autopilot sets (a schedule given ``Auto`` runs as RRMA).

The schedule is a small stateful integrator (angle, angular velocity): each
``step(dt)`` moves towards the mode's target with |ω| ≤ speed and |dω/dt| ≤
``accel``, braking in time for RRMA reversals, so the commanded angle is
physically realizable by the motor. The angle is kept *unwrapped* (rad), so a
change of mode or parameter mid-run never makes the angle jump: the new mode
picks the 180° centre nearest the current angle.

Defaults: the paper's operating point (θ_ar = 90°, 360°/s, Sec. IV); the
acceleration limit 3600°/s² is an *estimate* well inside the RMD-L-90's
capability (rated torque ~ 1 N·m with the 50 mm sphere's inertia
2/5·m·r² ≈ 3.2e-4 kg·m² allows > 10⁵ °/s²); it is a configuration value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

TWO_PI = 2.0 * math.pi


class Mode(StrEnum):
    """Actuation mode names as shown to users."""

    DMA = "DMA"
    CRMA = "CRMA"
    RRMA = "RRMA"
    AUTO = "Auto"

    @classmethod
    def parse(cls, value: str | Mode) -> Mode:
        """The mode named ``value`` (any case, surrounding spaces ignored)."""
        if isinstance(value, Mode):
            return value
        key = str(value).strip().upper()
        for m in cls:
            if m.value.upper() == key:
                return m
        allowed = ", ".join(m.value for m in cls)
        raise ValueError(f"mode must be one of {allowed}, got {value!r}")

    @property
    def reciprocating(self) -> bool:
        """The schedule reciprocates (RRMA, and Auto which runs the RRMA schedule)."""
        return self in (Mode.RRMA, Mode.AUTO)


@dataclass(frozen=True)
class ScheduleParams:
    """Parameters of a schedule (SI: rad, rad/s, rad/s²)."""

    mode: Mode = Mode.RRMA
    theta_ar: float = math.radians(90.0)  # RRMA half-range (rad), in (0, π]
    speed: float = math.radians(360.0)  # actuator speed (rad/s), > 0
    accel: float = math.radians(3600.0)  # motor acceleration limit (rad/s²), > 0

    def validated(self) -> ScheduleParams:
        mode = Mode.parse(self.mode)
        if not (0.0 < self.theta_ar <= math.pi):
            raise ValueError(
                f"theta_ar must be in (0°, 180°], got {math.degrees(self.theta_ar):.6g}°"
            )
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"speed must be > 0 °/s, got {math.degrees(self.speed):.6g}°/s")
        if not (self.accel > 0 and math.isfinite(self.accel)):
            raise ValueError(f"accel must be > 0 °/s², got {math.degrees(self.accel):.6g}°/s²")
        return replace(self, mode=mode)


def stopping_speed(distance: float, accel: float, dt: float) -> float:
    """Largest speed for this step from which a discrete brake stops exactly in ``distance``.

    The brake lowers the speed by ``accel·dt`` a step and moves by speed·dt after each
    update, so from speed v it covers D(v) = dt·Σ_{j=0..k} (v − j·accel·dt) with
    k = ⌊v / (accel·dt)⌋. This returns the v with D(v) = distance (≥ 0); the next step's
    value is this one minus accel·dt, so braking never overshoots. Units: any consistent
    set (rad, rad/s, rad/s² or m, m/s, m/s²; dt in s).
    """
    adt = accel * dt
    k = math.floor(math.sqrt(0.25 + 2.0 * distance / (adt * dt)) - 0.5)
    return (distance / dt + adt * k * (k + 1) / 2.0) / (k + 1)


class AngleSchedule:
    """θ_ax(t) generator. ``step(dt)`` → angle (rad, unwrapped); see module doc."""

    def __init__(self, params: ScheduleParams | None = None, theta0: float = math.pi):
        self._p = (params or ScheduleParams()).validated()
        self.theta = float(theta0)  # rad, unwrapped
        self.omega = 0.0  # rad/s
        self._direction = 1.0  # RRMA: +1 heading to the upper bound, −1 to the lower
        self._centre = self._nearest_centre()

    # -- parameters -------------------------------------------------------
    @property
    def params(self) -> ScheduleParams:
        return self._p

    def set_params(self, params: ScheduleParams) -> None:
        """Change mode/θ_ar/speed/accel; the angle and velocity carry over (no jump)."""
        new = params.validated()
        if new.mode != self._p.mode:
            self._centre = self._nearest_centre()
            if new.mode.reciprocating:
                self._direction = 1.0 if self.omega >= 0 else -1.0
        self._p = new

    def _nearest_centre(self) -> float:
        """The 180° (mod 360°) angle nearest the current angle (rad)."""
        return math.pi + TWO_PI * round((self.theta - math.pi) / TWO_PI)

    # -- integration --------------------------------------------------------
    def _track(self, target: float, dt: float) -> None:
        """Move toward ``target`` time-optimally under the speed/accel limits."""
        p = self._p
        e = target - self.theta
        v_des = math.copysign(min(p.speed, stopping_speed(abs(e), p.accel, dt)), e)
        # brake-aware in discrete time: do not overshoot in one step
        if abs(e) < abs(v_des) * dt:
            v_des = e / dt
        dv = max(-p.accel * dt, min(p.accel * dt, v_des - self.omega))
        self.omega += dv
        self.theta += self.omega * dt

    def step(self, dt: float) -> float:
        """Advance by ``dt`` (s) and return θ_ax (rad, unwrapped)."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        p = self._p
        if p.mode == Mode.DMA:
            self._track(self._centre, dt)
        elif p.mode == Mode.CRMA:
            dv = max(-p.accel * dt, min(p.accel * dt, p.speed - self.omega))
            self.omega += dv
            self.theta += self.omega * dt
        else:
            lo, hi = self._centre - p.theta_ar, self._centre + p.theta_ar
            # if a parameter change left us outside the range, come back first
            if self.theta > hi + 1e-12:
                self._direction = -1.0
            elif self.theta < lo - 1e-12:
                self._direction = 1.0
            target = hi if self._direction > 0 else lo
            self._track(target, dt)
            if abs(target - self.theta) < 1e-9 and abs(self.omega) < p.accel * dt + 1e-12:
                self._direction = -self._direction
        return self.theta

    @property
    def theta_wrapped(self) -> float:
        """θ_ax in [0, 2π) (rad)."""
        return self.theta % TWO_PI
