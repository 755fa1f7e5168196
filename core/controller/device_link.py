"""The arm and the motor as the controller calls them in its tick.

* No device is commanded to move (``servo``, ``move_to``, ``run``, ``set_position``,
  ``set_speed``) while a fault or E-stop is latched — possibly latched by
  ``Controller.emergency_stop_now`` from another thread while the tick was in flight.
* A motor that failed is not called again in the same tick, nor, while latched, until
  ``failed_device_retry_ticks`` have passed (a silent CAN motor would cost its timeout
  each call and stall the loop).
* Every device error is reported (``on_fault``: a fault, or an E-stop for an
  :class:`~core.devices.EmergencyStop`), none is lost; the call then returns None.
* Feedback: the arm's pose and status every tick, the motor's error flags every
  ``motor_status_every`` ticks; the motor's part of the tick is its
  :class:`~core.controller.motor_drive.MotorDrive` (one CAN exchange).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

from core.controller.actuator_history import ActuatorTrack
from core.controller.config import ControllerConfig
from core.controller.motor_drive import MotorDrive
from core.devices import Arm, ArmState, EmergencyStop, Motor
from core.schedules import ScheduleParams

log = logging.getLogger(__name__)

#: device methods that make something move: never sent while FAULT or ESTOP is latched
MOTION_COMMANDS = frozenset({"servo", "move_to", "run", "set_position", "set_speed"})


class DeviceLink:
    """The controller's arm and motor (module doc). ``latched()``: whether a fault or
    E-stop is latched now; ``on_fault(text, estop)``: what the controller does about a
    device's fault (``estop``: it was an emergency stop). ``tick`` is the controller's
    tick number (it sets it each tick); ``arm_state`` the last state the arm reported."""

    def __init__(self, arm: Arm, motor: Motor, config: ControllerConfig,
                 latched: Callable[[], bool], on_fault: Callable[[str, bool], None]):
        self.arm, self.motor, self.config = arm, motor, config
        self._latched = latched
        self._on_fault = on_fault
        self.drive = MotorDrive(config, lambda m, *a: self.call(self.motor, m, *a))
        self.arm_state: ArmState | None = None
        self.tick = 0

    def call(self, dev, method: str, *args):
        """``dev.method(*args)`` under the rules of the module doc; None if not sent or
        if it raised."""
        if method in MOTION_COMMANDS and self._latched():
            return None
        if dev is self.motor and self.motor_resting():
            return None
        try:
            return getattr(dev, method)(*args)
        except Exception as e:  # every device error acts (fault or e-stop), none is lost
            if dev is self.motor:
                self.drive.failed_tick = self.tick
            name = getattr(dev, "name", type(dev).__name__)
            self._on_fault(f"{name}: {type(e).__name__}: {e}", isinstance(e, EmergencyStop))
            return None

    def motor_resting(self) -> bool:
        """The motor failed this tick, or failed and is latched with no retry due."""
        failed = self.drive.failed_tick
        if failed is None:
            return False
        return failed == self.tick or (self._latched() and not self.drive.retry_due(self.tick))

    def read_feedback(self) -> None:
        """The arm's state (its emergency or protective stop, or not ok: a fault) and,
        every ``motor_status_every`` ticks, the motor's error flags (a fault)."""
        st = self.call(self.arm, "state")
        if st is not None:
            self.arm_state = st
            s = st.status
            if s.emergency_stop:
                self._on_fault("arm: emergency stop", True)
            elif s.protective_stop:
                self._on_fault("arm: protective stop", False)
            elif not s.ok:
                self._on_fault("arm: " + (", ".join(s.faults) or "not ok"), False)
        if self.tick % self.config.motor_status_every == 0:
            ms = self.call(self.motor, "read_status")
            if ms is not None and ms.errors:
                self._on_fault("motor: " + ", ".join(ms.errors), False)

    def motor_step(self, run: bool, schedule: ScheduleParams, speed: float) -> None:
        """The motor's command for this tick (``schedule`` at ``speed`` rad/s, if ``run``)
        and its angle at this tick (one CAN exchange); nothing while it rests."""
        if self.motor_resting():
            return
        roll = None if self.arm_state is None else float(self.arm_state.roll)
        self.drive.step(self.tick, run, roll, schedule, speed)

    def servo(self, p_actuator, axis) -> None:
        self.call(self.arm, "servo", p_actuator, axis)

    def hold(self) -> None:
        """Stop arm and motor motion (the arm first); the motor's schedule is dropped."""
        self.call(self.arm, "stop")
        self.call(self.motor, "stop")
        self.drive.hold()

    def stop_all(self) -> None:
        """Arm stopped, then motor stopped, each whatever the other does (straight to the
        devices: the safe state), the motor's schedule dropped."""
        for dev in (self.arm, self.motor):
            try:
                dev.stop()
            except Exception as e:  # the device may be the one that failed (logged)
                log.warning("safe_stop: %s.stop() failed: %s", dev.name, e)
        self.drive.hold()

    def record_state(self, track: ActuatorTrack, m0: float, m1: float) -> None:
        """The state this tick read (θ_ax, the arm's pose) into ``track``, stamped at the
        middle of the motor's exchange (host times ``m0``, ``m1``: ``time.monotonic()`` s);
        nothing while a state is unknown or the motor failed this tick."""
        if not self.ready or self.drive.failed_tick == self.tick:
            return
        st = self.arm_state
        assert st is not None
        track.record(0.5 * (m0 + m1), self.theta_actual(), st.p_actuator, st.axis)

    @property
    def ready(self) -> bool:
        """Both the arm's state and the motor's angle are known."""
        return self.arm_state is not None and self.drive.deg is not None

    def theta_actual(self) -> float:
        """θ_ax (rad) now: the motor's angle plus the arm's roll."""
        assert self.drive.deg is not None and self.arm_state is not None
        return math.radians(self.drive.deg) + float(self.arm_state.roll)
