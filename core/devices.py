"""The device contract: one interface per device and the one exception tree.

The controller (``core.controller``) programs against these classes and catches
faults by type; ``hardware/`` implements them (real drivers beside their simulated
peers, as python-can's backends are peers of its ``virtual`` bus).

Exception hierarchy (every device error derives from :class:`HardwareError`)::

    HardwareError
     ├── ConfigError            bad configuration: names the key and the allowed values
     ├── DeviceUnavailable      library missing or device unreachable (says device, setting, tries)
     ├── DeviceTimeout          no reply / no frame within the configured time
     │    └── StaleFrame        the magnetometer stream stalled (> one frame period)
     ├── UnsupportedCommand     the connected firmware lacks the command (nothing was sent)
     ├── LimitViolation         a command would leave the operating limits (nothing was sent)
     │    └── WorkspaceError    a pose target outside the arm's workspace
     └── DeviceFault            the device reports a fault state
          ├── DeviceClosed      a command to a device that was closed
          ├── ProtectiveStop    arm protective stop
          └── EmergencyStop     arm or system emergency stop

Limits are checked once, in the base class, as python-can's ``BusABC.recv()``
filters before calling a backend's ``_recv_internal()``: :meth:`Arm.servo` and
:meth:`Arm.move_to` check the pose (finite, unit axis), the workspace and the speed
against :class:`ArmLimits`, then call the backend's :meth:`Arm._servo` /
:meth:`Arm._move_to`. Every backend therefore raises the same error for the same
violation.

Every device is a context manager; ``close()`` is safe to call twice and always
leaves the device safe (motor stopped, arm stopped). Units: SI inside (m, rad,
T); the motor interface speaks the RMD's degrees and dps, as contract 5 fixes.
"""

from __future__ import annotations

import math
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from core.geometry import angle_between
from core.layout import ARM_BASE_IN_BED_M
from core.types import MagFrame, SensorCalibration


class HardwareError(Exception):
    """Base of all hardware errors."""


class ConfigError(HardwareError, ValueError):
    """Configuration error; the message names the key and the allowed values."""


class DeviceUnavailable(HardwareError):
    """A backend's library is missing or its device cannot be reached."""


class DeviceTimeout(HardwareError, TimeoutError):
    """A device did not answer within the configured time."""


class StaleFrame(DeviceTimeout):
    """The magnetometer array delivered no new frame within one frame period."""


class UnsupportedCommand(HardwareError, NotImplementedError):
    """The connected device's firmware has no such command (nothing was sent); the
    message names the device, the command and the firmware."""


class LimitViolation(HardwareError, ValueError):
    """A command would leave the configured operating limits (nothing was sent)."""


class WorkspaceError(LimitViolation):
    """A pose target lies outside the arm's workspace (message: target and limit)."""


class DeviceFault(HardwareError):
    """The device reports a fault (see ``faults``)."""


class DeviceClosed(DeviceFault):
    """A command was sent to a device after ``close()``."""


class ProtectiveStop(DeviceFault):
    """The arm is in protective stop."""


class EmergencyStop(DeviceFault):
    """An emergency stop is engaged."""


class Device(ABC):
    """Common lifecycle: context manager, idempotent ``close()`` that leaves it safe."""

    name: str = "device"

    def __init__(self) -> None:
        self._closed = False
        self._close_lock = threading.Lock()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Make the device safe and release it. Safe to call more than once."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._shutdown()

    def _ensure_open(self) -> None:
        if self._closed:
            raise DeviceClosed(f"{self.name}: closed")

    @abstractmethod
    def _shutdown(self) -> None:
        """Stop the device and release resources (called once)."""


# --------------------------------------------------------------------------
# Arm
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmStatus:
    ok: bool = True
    protective_stop: bool = False
    emergency_stop: bool = False
    program_running: bool = True
    faults: tuple[str, ...] = ()


@dataclass(frozen=True)
class ArmState:
    """Actual actuator pose carried by the arm (bed frame).

    p_actuator : (3,) m, magnet centre
    axis       : (3,) unit, the motor's rotation axis ω̂_a
    roll       : rad, angle from the paper's θ_ax = 0 direction (m̂_a(0) of eq. 2
                 for this axis) to the motor's zero direction, measured about
                 ``axis``: θ_ax = motor_angle + roll
    t          : s, time of the reading
    """

    t: float
    p_actuator: np.ndarray
    axis: np.ndarray
    roll: float = 0.0
    status: ArmStatus = field(default_factory=ArmStatus)


@dataclass(frozen=True)
class ArmLimits:
    """The operating limits every arm backend enforces (bed frame, SI).

    The defaults are *estimates* for a cautious bench (the configuration's
    ``[limits]`` section sets them; ``hardware.config.arm_limits``).
    """

    workspace_min: tuple[float, float, float] = (-0.50, -0.40, 0.05)  # m, box corner
    workspace_max: tuple[float, float, float] = (0.50, 0.40, 0.60)  # m, box corner
    min_height: float = 0.10  # m, magnet centre above the sensor plane z = 0
    base_position: tuple[float, float, float] = ARM_BASE_IN_BED_M  # m, the arm's base
    reach: float = 0.85  # m, UR5 datasheet: 850 mm (of the reach point from the base)
    max_speed: float = 0.10  # m/s, magnet centre (UR5 allows ~1 m/s)
    max_angular_speed: float = math.radians(90.0)  # rad/s, turn rate of the axis
    servo_period: float = 0.01  # s, nominal time between servo targets (100 Hz)

    def __post_init__(self) -> None:
        for name in ("min_height", "reach", "max_speed", "max_angular_speed", "servo_period"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"ArmLimits.{name} must be a finite number > 0, got {v!r}")
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(f"ArmLimits.workspace_min {self.workspace_min} must be below "
                             f"workspace_max {self.workspace_max} on every axis (m)")


#: servo speed checks allow this relative rounding margin over the limit
_SPEED_MARGIN = 1.0 + 1e-6


class Arm(Device):
    """A robot arm that carries the actuator magnet (its centre and rotation axis).

    Public commands check the limits (:class:`ArmLimits`) and then call the
    backend's ``_servo`` / ``_move_to`` / ``_stop``; a backend never re-checks
    them. ``limits`` may be replaced (e.g. by the system configuration) while the
    arm is idle.
    """

    name = "arm"

    def __init__(self, limits: ArmLimits | None = None) -> None:
        super().__init__()
        self.limits = limits if limits is not None else ArmLimits()
        self._last_target: tuple[np.ndarray, np.ndarray, float] | None = None

    # -- checks (once, here) ---------------------------------------------------
    def check_pose(self, p_actuator, axis) -> tuple[np.ndarray, np.ndarray]:
        """The pose as ((3,) m, (3,) unit) if it lies inside the limits, else
        :class:`WorkspaceError` / :class:`LimitViolation` naming value and limit."""
        p = np.asarray(p_actuator, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise LimitViolation(f"{self.name}: p_actuator must be 3 finite numbers (m), "
                                 f"got {p_actuator!r}")
        a = np.asarray(axis, dtype=float).reshape(-1)
        n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
        if a.shape != (3,) or not np.all(np.isfinite(a)) or n < 1e-12:
            raise LimitViolation(f"{self.name}: axis must be 3 finite numbers, not all zero, "
                                 f"got {axis!r}")
        a = a / n
        self._check_workspace(p, a)
        return p, a

    def _check_workspace(self, p: np.ndarray, axis: np.ndarray) -> None:
        lim = self.limits
        if p[2] < lim.min_height:
            raise WorkspaceError(
                f"{self.name}: magnet height {p[2]:.4f} m above the bed is below the minimum "
                f"height {lim.min_height} m (limits.min_height_m)")
        lo, hi = lim.workspace_min, lim.workspace_max
        for k, name in enumerate("xyz"):
            if not lo[k] <= p[k] <= hi[k]:
                raise WorkspaceError(
                    f"{self.name}: magnet {name} = {p[k]:.4f} m outside the workspace box "
                    f"[{lo[k]}, {hi[k]}] m (limits.workspace_min_m/_max_m)")
        q = self._reach_point(p, axis)
        dist = float(np.linalg.norm(q - np.asarray(lim.base_position, float)))
        if dist > lim.reach:
            raise WorkspaceError(
                f"{self.name}: target {np.round(p, 4).tolist()} m needs {dist:.3f} m from the "
                f"arm base {list(lim.base_position)} m; the reach is {lim.reach} m "
                "(limits.reach_m)")

    def _reach_point(self, p_actuator: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """The point whose distance from the base the reach limits (bed frame, m):
        the magnet centre by default; a backend that knows its flange offset overrides."""
        return p_actuator

    def _check_speed(self, p: np.ndarray, axis: np.ndarray, now: float) -> None:
        """A servo target may move at most ``max_speed`` (and turn ``max_angular_speed``)
        from where the arm was last told to be, or from where it is now."""
        lim = self.limits
        last = self._last_target
        if last is None:
            return
        dt = min(max(now - last[2], lim.servo_period), 2.0 * lim.servo_period)
        v = float(np.linalg.norm(p - last[0])) / dt
        w = angle_between(axis, last[1]) / dt
        if v <= lim.max_speed * _SPEED_MARGIN and w <= lim.max_angular_speed * _SPEED_MARGIN:
            return
        actual = self.state()  # the target may be close to where the arm has got to
        v = min(v, float(np.linalg.norm(p - actual.p_actuator)) / dt)
        w = min(w, angle_between(axis, np.asarray(actual.axis, float)) / dt)
        if v > lim.max_speed * _SPEED_MARGIN:
            raise LimitViolation(
                f"{self.name}: servo target needs {v:.4f} m/s, above limits.arm_max_speed_m_s "
                f"= {lim.max_speed} m/s")
        if w > lim.max_angular_speed * _SPEED_MARGIN:
            raise LimitViolation(
                f"{self.name}: servo target needs {math.degrees(w):.1f} deg/s, above "
                f"limits.arm_max_angular_speed_deg_s = {math.degrees(lim.max_angular_speed):g} "
                "deg/s")

    # -- commands ----------------------------------------------------------------
    def servo(self, p_actuator, axis) -> None:
        """Stream a pose target (bed frame, non-blocking; one call per control tick)."""
        self._ensure_open()
        self._check_ready()
        p, a = self.check_pose(p_actuator, axis)
        now = self._now()
        self._check_speed(p, a, now)
        self._servo(p, a)
        self._last_target = (p, a, now)

    def move_to(self, p_actuator, axis, speed: float | None = None) -> None:
        """Blocking move to a pose (bed frame) at ``speed`` m/s (default: the backend's)."""
        self._ensure_open()
        self._check_ready()
        p, a = self.check_pose(p_actuator, axis)
        v = self.default_move_speed() if speed is None else speed
        if not (isinstance(v, int | float) and math.isfinite(v)
                and 0 < v <= self.limits.max_speed):
            raise LimitViolation(f"{self.name}: move speed {v} m/s outside (0, "
                                 f"limits.arm_max_speed_m_s = {self.limits.max_speed}] m/s")
        self._move_to(p, a, float(v))
        self._last_target = (p, a, self._now())

    def stop(self) -> None:
        """Stop all motion now (decelerate within the arm's limits)."""
        self._last_target = None
        self._stop()

    def status(self) -> ArmStatus:
        return self.state().status

    def recover(self) -> None:
        """After a fault, when the operator resets: bring the device back to a state it
        can move from (a real arm restarts its control program and re-verifies its tool
        frame), or raise the fault that still holds. The default has nothing to do."""

    def default_move_speed(self) -> float:
        """``move_to``'s speed when none is given (m/s)."""
        return min(0.05, self.limits.max_speed)

    # -- the backend's part ----------------------------------------------------------
    def _check_ready(self) -> None:
        """Raise the device's own fault (protective stop, emergency stop, …) before any
        command is checked or sent; the default has none to report."""

    @abstractmethod
    def _servo(self, p_actuator: np.ndarray, axis: np.ndarray) -> None:
        """Send one checked pose target."""

    @abstractmethod
    def _move_to(self, p_actuator: np.ndarray, axis: np.ndarray, speed: float) -> None:
        """Blocking move to a checked pose at a checked speed."""

    @abstractmethod
    def _stop(self) -> None:
        """Decelerate to rest."""

    @abstractmethod
    def state(self) -> ArmState:
        """The actual pose and status."""

    @abstractmethod
    def _now(self) -> float:
        """The arm's clock (s): simulated time for a simulated arm."""


# --------------------------------------------------------------------------
# Motor (contract 5 speaks degrees and dps)
# --------------------------------------------------------------------------


class _MotorStatusFields(NamedTuple):
    temperature: float  # °C
    iq: int  # torque current, raw as the drive sends it (see ``iq_a`` for amperes)
    speed: float  # dps
    encoder: int  # single-turn encoder count (14-bit scale, 0…16383)


class MotorStatus(_MotorStatusFields):
    """Motor status (contract 5): unpacks as ``temperature, iq, speed, encoder``.

    ``iq`` is the drive's raw torque current, whose unit depends on the firmware: GYEMS
    V1.6x ±2048 ↔ ±33 A (≈ 0.0161 A/LSB), MyActuator V3 0.01 A/LSB. ``iq_a`` is the same
    current in amperes (None if the backend does not know it). ``encoder`` is a
    single-turn count on the 14-bit scale (V3 replies carry a 1 °/LSB shaft angle
    instead, converted to that scale; ``angle_deg`` then holds the angle itself).

    ``errors`` (decoded error flags, e.g. ``("over_temperature",)``), ``iq_a`` and
    ``angle_deg`` ride along as attributes and are not part of the tuple (so 4-way
    unpacking keeps working).
    """

    errors: tuple[str, ...] = ()
    iq_a: float | None = None
    angle_deg: float | None = None

    def __new__(cls, temperature, iq, speed, encoder, errors=(), iq_a=None, angle_deg=None):
        self = super().__new__(cls, temperature, iq, speed, encoder)
        self.errors = tuple(errors)
        self.iq_a = None if iq_a is None else float(iq_a)
        self.angle_deg = None if angle_deg is None else float(angle_deg)
        return self

    def __repr__(self) -> str:
        return (
            f"MotorStatus(temperature={self.temperature!r}, iq={self.iq!r}, "
            f"speed={self.speed!r}, encoder={self.encoder!r}, errors={self.errors!r}, "
            f"iq_a={self.iq_a!r}, angle_deg={self.angle_deg!r})"
        )


@dataclass(frozen=True)
class MotorReply:
    """A drive's reply to a control command (speed or position): what the controller
    reads back in the same exchange. temperature °C, iq raw (firmware unit, see
    :class:`MotorStatus`), speed dps, encoder single-turn count on the 14-bit scale (the
    RMD's 0x9C/0xA1–0xA6 reply); ``iq_a`` the current in A, ``angle_deg`` the shaft angle
    (deg) where the reply carries one (MyActuator V3), else None."""

    temperature: int
    iq: int
    speed: int
    encoder: int
    iq_a: float | None = None
    angle_deg: float | None = None


class Motor(Device):
    """The servo that turns the actuator magnet about ω̂_a."""

    name = "motor"

    @abstractmethod
    def run(self) -> None: ...

    @abstractmethod
    def stop(self) -> None: ...

    @abstractmethod
    def off(self) -> None: ...

    @abstractmethod
    def set_speed(self, dps: float) -> MotorReply | None:
        """Turn at ``dps`` (°/s); the drive's reply, if it gives one."""

    @abstractmethod
    def set_position(self, deg: float, max_speed_dps: float) -> MotorReply | None:
        """Go to the multi-turn angle ``deg`` at most ``max_speed_dps``; returns the
        drive's reply (its ``encoder`` gives the shaft angle at this tick), if any."""

    @abstractmethod
    def read_multi_turn_angle(self) -> float:
        """Multi-turn shaft angle (deg)."""

    @abstractmethod
    def read_status(self) -> MotorStatus: ...

    def _shutdown(self) -> None:  # default: stop the motor
        self.stop()


# --------------------------------------------------------------------------
# Magnetometer array
# --------------------------------------------------------------------------


class MagnetometerArray(Device):
    """A synchronous array of 3-axis magnetometers."""

    name = "array"

    @property
    @abstractmethod
    def sensor_positions(self) -> np.ndarray:
        """(N, 3) sensor positions in the bed frame (m)."""

    @property
    @abstractmethod
    def period(self) -> float:
        """Nominal frame period (s), 0.01 at 100 Hz."""

    @property
    def calibration(self) -> SensorCalibration:
        """Per-sensor calibration known to the array (identity if none)."""
        return SensorCalibration.identity(len(self.sensor_positions))

    @abstractmethod
    def read_frame(self, timeout: float | None = None) -> MagFrame:
        """The next frame; raises :class:`StaleFrame` if none arrives in time.

        ``timeout`` defaults to one frame period plus a small margin.
        """
