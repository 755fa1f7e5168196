"""The acquisition's calibration manoeuvre: the phases, their goals and their ends (SI).

At the safe approach height above the operating pose, before the descent onto it
(``ControllerConfig.calibration_*``; there the magnet's forces on the capsule are ≈ 5×
weaker than at d, ∝ 1/d⁴, so the sweeps do not propel it):

1. ``sweep``  — the motor sweeps θ_ax through ±θ_ar and back (an RRMA cycle), ω̂_a as
   the operating pose has it;
2. ``turn``   — the motor holds, the arm turns ω̂_a by ``calibration_turn`` about the
   vertical (about the bed's x axis if ω̂_a is nearly vertical);
3. ``sweep2`` — the motor sweeps again, about the turned axis;
4. ``return`` — the arm turns ω̂_a back; then propulsion starts.

The actuator's moment thereby sweeps two non-parallel planes, so its field at every
sensor spans all three directions and the localizer's self-calibration
(:mod:`core.localization.selfcal`) learns each sensor's full 3 × 3 gain. The capsule
rolls back and forth with the field (no net roll: no twist) and so shows its axis.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from core.actuation import rot_x, rot_z
from core.controller.config import ControllerConfig
from core.geometry import angle_between
from core.schedules import Mode, ScheduleParams


class ManoeuvrePhase(StrEnum):
    SWEEP = "sweep"
    TURN = "turn"
    SWEEP2 = "sweep2"
    RETURN = "return"


PHASES = tuple(ManoeuvrePhase)


def turned_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """``axis`` turned by ``angle`` (rad) about the vertical, or about the bed's x axis
    when it is within ≈ 25° of the vertical (a turn about z would barely move it)."""
    a = np.asarray(axis, dtype=float)
    r = rot_x(angle) if abs(a[2]) > 0.9 else rot_z(angle)
    return r @ a


class CalibrationManoeuvre:
    """Which phase of the manoeuvre runs, and when it ends. ``phase`` is None when none
    runs; :meth:`start` begins one."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.phase: ManoeuvrePhase | None = None
        self._t0 = 0.0

    def start(self, t: float) -> None:
        self.phase, self._t0 = PHASES[0], t

    @property
    def sweeping(self) -> bool:
        """The motor sweeps (in this phase its schedule is :meth:`schedule`)."""
        return self.phase in (ManoeuvrePhase.SWEEP, ManoeuvrePhase.SWEEP2)

    def schedule(self) -> ScheduleParams:
        cfg = self.config
        return ScheduleParams(Mode.RRMA, cfg.calibration_theta_ar, cfg.calibration_speed,
                              cfg.motor_accel)

    def goal_axis(self, operating_axis: np.ndarray) -> np.ndarray:
        """ω̂_a the arm should have now, for the operating pose's ``operating_axis``."""
        if self.phase in (ManoeuvrePhase.TURN, ManoeuvrePhase.SWEEP2):
            return turned_axis(operating_axis, self.config.calibration_turn)
        return np.asarray(operating_axis, dtype=float)

    def advance(self, t: float, axis_now: np.ndarray, goal_axis: np.ndarray,
                at_rest: bool) -> bool:
        """Move to the next phase when this one is over (a sweep after
        ``calibration_sweep_s``, a turn when ω̂_a is within ``axis_tolerance`` of its goal
        and the arm at rest). Returns True when the phase changed."""
        cfg = self.config
        if self.phase is None:
            return False
        if self.sweeping:
            done = t - self._t0 >= cfg.calibration_sweep_s - 1e-9
        else:
            done = at_rest and angle_between(axis_now, goal_axis) < cfg.axis_tolerance
        if not done:
            return False
        i = PHASES.index(self.phase)
        self.phase = PHASES[i + 1] if i + 1 < len(PHASES) else None
        self._t0 = t
        return True
