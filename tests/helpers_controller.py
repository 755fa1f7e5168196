"""The controller's test doubles (shared by the controller, alarm, autopilot and
frame-alignment tests): :mod:`hardware.base`'s ABCs with trivial kinematics: the arm goes
where it is servoed, the motor is where it is commanded (at the next frame), and the
"localizer" reports a scripted capsule (position, moment turning with the roll angle).

``make()`` wires them into a :class:`core.controller.Controller`; ``run`` and
``start_propelling`` tick it. Import as ``from helpers_controller import make, ...``
(tests/ is on sys.path under pytest).
"""

from __future__ import annotations

import math

import numpy as np

from core.control_types import Command, CommandKind, ControllerState
from core.controller import Controller, ControllerConfig
from core.types import CapsuleEstimate, MagFrame
from hardware.base import (
    Arm,
    ArmLimits,
    ArmState,
    ArmStatus,
    MagnetometerArray,
    Motor,
    MotorStatus,
    StaleFrame,
)

#: the scripted array's frame period (s), the controller's tick
PERIOD = 0.01


class FakeArm(Arm):
    #: the arm's limits agree with make()'s controller config (arm_max_speed 0.5 m/s)
    LIMITS = ArmLimits(max_speed=0.5, max_angular_speed=math.pi)

    def __init__(self, p=(0.0, 0.0, 0.35), axis=(0.0, 1.0, 0.0)):
        super().__init__(self.LIMITS)
        self.p = np.array(p, float)
        self.axis = np.array(axis, float)
        self.status_ = ArmStatus()
        self.stops = 0
        self.servos = 0
        self.raise_on_servo: Exception | None = None

    def _move_to(self, p_actuator, axis, speed):
        self._servo(p_actuator, axis)

    def _now(self):
        return 0.0

    def _servo(self, p_actuator, axis):
        if self.raise_on_servo is not None:
            raise self.raise_on_servo
        self.servos += 1
        self.p = np.array(p_actuator, float)
        self.axis = np.array(axis, float)

    def state(self):
        return ArmState(0.0, self.p.copy(), self.axis.copy(), 0.0, self.status_)

    def _stop(self):
        self.stops += 1

    def _shutdown(self):
        pass


class FakeMotor(Motor):
    def __init__(self):
        super().__init__()
        self.deg = 180.0
        self.target: float | None = None
        self.stops = 0
        self.positions: list[float] = []
        self.fail: Exception | None = None
        self.errors: tuple[str, ...] = ()

    def _check(self):
        if self.fail is not None:
            raise self.fail

    def run(self):
        self._check()

    def stop(self):
        self.stops += 1
        self._check()

    def off(self):
        self._check()

    def set_speed(self, dps):
        self._check()

    def set_position(self, deg, max_speed_dps):
        self._check()
        self.positions.append(deg)
        self.target = float(deg)

    def advance(self):
        """Time passes (a new frame): the shaft reaches the last position command."""
        if self.target is not None:
            self.deg = self.target

    def read_multi_turn_angle(self):
        self._check()
        return self.deg

    def read_status(self):
        self._check()
        return MotorStatus(30.0, 0, 0.0, 0, self.errors)


class FakeArray(MagnetometerArray):
    def __init__(self, on_frame=None):
        super().__init__()
        self.seq = 0
        self.stalled = False
        self.on_frame = on_frame

    @property
    def sensor_positions(self):
        return np.zeros((4, 3))

    @property
    def period(self):
        return PERIOD

    def read_frame(self, timeout=None):
        if self.stalled:
            raise StaleFrame("no frame")
        self.seq += 1
        if self.on_frame is not None:
            self.on_frame()
        return MagFrame(self.seq, self.seq * PERIOD, np.zeros((4, 3)), np.ones(4, bool))

    def _shutdown(self):
        pass


class FakeLocalizer:
    """A scripted capsule: position p, axis, moment at angle ``roll`` about the axis."""

    def __init__(self):
        self.p = np.array([0.0, 0.0, 0.03])
        self.axis: np.ndarray | None = np.array([1.0, 0.0, 0.0])
        self.roll = 0.0
        self.ok = True
        self.calls = []

    def seed_heading(self, direction):  # (the controller seeds the axis's sign at Start)
        pass

    def update(self, frame, actuator_position=None, actuator_moment=None):
        self.calls.append((frame.seq, actuator_position, actuator_moment))
        m = np.array([0.0, -math.sin(self.roll), math.cos(self.roll)])
        return CapsuleEstimate(frame.t, self.p.copy(), m, self.axis, 0.93, 1e-7, 1e-3, self.ok)


def make(config=None, params=None):
    """A controller on fresh doubles: ``(controller, arm, motor, array, localizer)``;
    ``config`` defaults to a quick acquisition (3 ok ticks) and the arm's 0.5 m/s."""
    arm, motor, loc = FakeArm(), FakeMotor(), FakeLocalizer()
    array = FakeArray(on_frame=motor.advance)
    cfg = config or ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, arm_max_speed=0.5,
                                     arm_max_accel=5.0)
    c = Controller(arm, motor, array, loc, cfg, params)
    return c, arm, motor, array, loc


def run(c, n):
    """Tick ``c`` ``n`` times; the last snapshot (None for n = 0)."""
    snap = None
    for _ in range(n):
        snap = c.tick()
    return snap


def start_propelling(c, max_ticks=2000):
    """START, then tick until PROPELLING (its snapshot) or fail after ``max_ticks``."""
    c.submit(Command(CommandKind.START))
    for _ in range(max_ticks):
        snap = c.tick()
        if snap.state == ControllerState.PROPELLING:
            return snap
    raise AssertionError(f"never reached propelling: {c.state} {c.reason} phase "
                         f"{c._acquisition.phase}")
