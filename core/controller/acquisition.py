"""The acquisition sequence (state ACQUIRING): find the capsule, then bring the magnet onto
the operating pose (bed frame, SI).

Phases (:class:`AcquirePhase`):

1. ``find``     — wait for ``acquire_ok_ticks`` consecutive good estimates (FAULT after
   ``acquire_timeout``); the arm and the motor hold;
2. ``rise``     — the magnet straight up to the safe approach height;
3. ``traverse`` — across, at that height, to above the operating pose; there, when
   ``calibration_manoeuvre`` is on and about the operating axis, the calibration
   manoeuvre runs once (:mod:`.manoeuvre`: its sweeps and turns);
4. ``descend``  — down onto the operating pose; at it (position and axis, commanded and
   measured, within ``pose_tolerance`` / ``axis_tolerance``) propulsion starts.

Every move is rate-limited at ``approach_speed`` (the controller's
:class:`~core.controller.limiter.PoseLimiter`); the whole approach must end within
10 × ``acquire_timeout`` of the rise.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from core.actuation import ActuatorPose
from core.controller.config import ControllerConfig
from core.controller.limiter import PoseLimiter
from core.controller.manoeuvre import CalibrationManoeuvre
from core.controller.motor_drive import MotorDrive
from core.devices import ArmState
from core.geometry import angle_between, unit


class AcquirePhase(StrEnum):
    FIND = "find"
    RISE = "rise"
    TRAVERSE = "traverse"
    DESCEND = "descend"


class Acquisition:
    """Which phase of the acquisition runs (module doc) since when (``t0``, s), and the
    calibration manoeuvre's state (``manoeuvre``; ``manoeuvre_done`` once it ran)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.phase = AcquirePhase.FIND
        self.t0 = 0.0  # s, controller time the phase (find, then the approach) began
        self.manoeuvre = CalibrationManoeuvre(config)
        self.manoeuvre_done = False

    def start(self, t: float) -> None:
        """Start at ``t`` (s): finding the capsule, the manoeuvre still to run."""
        self.interrupt()
        self.phase, self.t0 = AcquirePhase.FIND, t

    def interrupt(self) -> None:
        """The devices were held: an interrupted manoeuvre runs again from its start."""
        self.manoeuvre.phase = None
        self.manoeuvre_done = False

    @property
    def finding(self) -> bool:
        return self.phase == AcquirePhase.FIND

    @property
    def sweeping(self) -> bool:
        """The manoeuvre sweeps the motor (its schedule: ``manoeuvre.schedule()``)."""
        return self.manoeuvre.sweeping

    def find(self, t: float, found: bool) -> str | None:
        """One tick of finding at ``t`` (s); ``found``: enough good estimates in a row and
        a filtered position. Returns the fault text when the time is up."""
        cfg = self.config
        if found:
            self.phase, self.t0 = AcquirePhase.RISE, t
        elif t - self.t0 > cfg.acquire_timeout:
            return f"capsule not found within {cfg.acquire_timeout:.0f} s"
        return None

    def goal(self, target: np.ndarray, p_now: np.ndarray,
             operating_axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p_a m, ω̂_a) the arm goes to now, from the limited target ``p_now`` (m),
        for the operating pose's ``target`` (m) and axis."""
        z_safe = max(self.config.approach_height, float(target[2]))
        if self.phase == AcquirePhase.RISE:
            goal = np.array([p_now[0], p_now[1], max(z_safe, float(p_now[2]))])
        elif self.phase == AcquirePhase.TRAVERSE:
            goal = np.array([target[0], target[1], p_now[2]])
        else:
            goal = target
        man = self.manoeuvre
        return goal, (operating_axis if man.phase is None else man.goal_axis(operating_axis))

    def advance(self, t: float, pose: ActuatorPose, target: np.ndarray, goal: np.ndarray,
                goal_axis: np.ndarray, lim: PoseLimiter, arm: ArmState,
                drive: MotorDrive) -> bool:
        """After the arm was servoed towards (``goal``, ``goal_axis``): the next phase when
        this one is over (the manoeuvre's sweeps restart and hold ``drive``). Returns True
        at the operating pose (``pose``, its ``target`` after the height limit; ``arm``:
        the measured state): propulsion starts."""
        cfg, man = self.config, self.manoeuvre
        near = lim.at_rest_near(goal, cfg.pose_tolerance)
        if man.phase is not None:
            was_sweeping = man.sweeping
            if man.advance(t, lim.axis, goal_axis, near):
                if man.sweeping:
                    drive.restart()
                elif was_sweeping:
                    drive.hold()
        elif self.phase == AcquirePhase.RISE and near:
            self.phase = AcquirePhase.TRAVERSE
        elif self.phase == AcquirePhase.TRAVERSE and near:
            if not (cfg.calibration_manoeuvre and not self.manoeuvre_done):
                self.phase = AcquirePhase.DESCEND
            elif angle_between(lim.axis, unit(pose.axis)) < cfg.axis_tolerance:
                # at the safe height above the operating pose, about its axis: the magnet's
                # forces on the capsule are ≈ 5× weaker than at d (∝ 1/d⁴), so the sweeps
                # do not propel it
                self.manoeuvre_done = True
                man.start(t)
                drive.restart()
        elif self.phase == AcquirePhase.DESCEND:
            return self._at_operating_pose(pose, target, lim, arm)
        return False

    def timed_out(self, t: float) -> bool:
        """The approach has taken over 10 × ``acquire_timeout`` at ``t`` (s)."""
        return t - self.t0 > 10 * self.config.acquire_timeout

    def _at_operating_pose(self, pose: ActuatorPose, target: np.ndarray, lim: PoseLimiter,
                           arm: ArmState) -> bool:
        cfg = self.config
        actual = np.asarray(arm.p_actuator, float)
        return bool(np.linalg.norm(actual - target) < cfg.pose_tolerance
                    and np.linalg.norm(lim.p - target) < cfg.pose_tolerance
                    and angle_between(unit(arm.axis), pose.axis) < cfg.axis_tolerance)
