"""The motor's part of a tick: the θ_ax schedule as position commands, and the shaft
angle from the reply's encoder (one CAN exchange a tick while propelling)."""

from __future__ import annotations

import math
from collections.abc import Callable

from core.controller.config import ControllerConfig
from core.schedules import AngleSchedule, ScheduleParams


class MotorDrive:
    """Schedule, shaft angle and hold state of the actuator motor.

    ``call(method, *args)`` calls the motor and returns None if it raised (the
    controller's device-error handling has then already acted).
    """

    def __init__(self, config: ControllerConfig, call: Callable[..., object]):
        self.config = config
        self._call = call
        self.schedule: AngleSchedule | None = None
        self.theta_cmd = math.pi  # rad, commanded θ_ax (unwrapped)
        self.holding = True  # stopped by us: the next command needs run()
        self.active = False  # the schedule drives the motor (from the next tick)
        self.deg: float | None = None  # multi-turn shaft angle (deg), feedback
        self.failed_tick: int | None = None  # tick of the last motor error
        self._enc_ref: int | None = None
        self._enc_ref_tick = 0

    def hold(self) -> None:
        """Forget the schedule: motion restarts from the actual angle."""
        self.holding = True
        self.active = False
        self.schedule = None

    def restart(self) -> None:
        """The schedule is rebuilt from the actual angle at the next command."""
        self.schedule = None
        self.active = True

    def set_params(self, params: ScheduleParams) -> None:
        if self.schedule is not None:
            self.schedule.set_params(params)

    def retry_due(self, tick: int) -> bool:
        """A failed (e.g. silent CAN) motor is retried now and then, not every tick."""
        return (self.failed_tick is None
                or tick - self.failed_tick >= self.config.failed_device_retry_ticks)

    def step(self, tick: int, propelling: bool, roll: float | None,
             params: ScheduleParams, speed: float) -> None:
        """Command this tick's θ_ax while propelling (``roll``: the arm's, rad) and
        update the shaft angle from the reply, or read the multi-turn angle."""
        cfg = self.config
        reply = None
        if self.active and propelling and roll is not None and self.deg is not None:
            if self.schedule is None:
                self.schedule = AngleSchedule(params, theta0=math.radians(self.deg) + roll)
            self.theta_cmd = self.schedule.step(cfg.period)
            max_dps = min(math.degrees(cfg.motor_max_speed),
                          math.degrees(speed) * cfg.motor_speed_margin)
            if self.holding:
                self._call("run")
                self.holding = False
            reply = self._call("set_position", math.degrees(self.theta_cmd - roll), max_dps)
        enc = getattr(reply, "encoder", None)
        if (enc is None or self._enc_ref is None or self.deg is None
                or tick - self._enc_ref_tick >= cfg.motor_resync_ticks):
            deg = self._call("read_multi_turn_angle")
            if deg is not None:
                self.deg = float(deg)  # type: ignore[arg-type]
                self._enc_ref = None if enc is None else int(enc)
                self._enc_ref_tick = tick
            return
        self._unwrap(int(enc))

    def _unwrap(self, enc: int) -> None:
        n = self.config.motor_encoder_counts
        assert self._enc_ref is not None and self.deg is not None
        d = (enc - self._enc_ref) % n
        if d > n // 2:
            d -= n
        self.deg += d * 360.0 / n
        self._enc_ref = enc
