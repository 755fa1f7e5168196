"""UR5 arm over RTDE (the ``ur_rtde`` package): carries the actuator magnet and its motor.

Frames (4×4 homogeneous, parent-from-child, as ``T_parent_child``):

* ``T_bed_base``      the robot base in the bed (world) frame, from the config
* ``T_flange_magnet`` the magnet frame in the flange frame: origin at the magnet
  centre, x̂ = the motor's rotation axis, ẑ = the magnet moment's direction at
  motor angle 0 (the motor turns the moment about +x̂: m̂ = Rx(φ) ẑ)

At connect the driver sets the robot's TCP to ``T_flange_magnet``, so every TCP
pose it sends or reads is the magnet frame in the robot base frame
(``[x, y, z, rx, ry, rz]``: m and an axis-angle rotation vector, rad).

An actuator pose the controller wants (magnet centre p_a, rotation axis ω̂_a,
bed frame) fixes the magnet frame up to a roll about ω̂_a. With
F = Rz(θaz) Ry(−θay) (eq. 5′: F x̂ = ω̂_a) the magnet frame is R = F Rx(roll), so
the moment at motor angle φ is F Rx(roll + φ) ẑ = m̂_a(θ_ax = φ + roll) of eq. (2):
θ_ax = motor_angle + roll. The roll is chosen to keep R closest (smallest
rotation) to the previous commanded frame, and reported in :class:`ArmState`.

Limits (workspace box in the bed frame, minimum magnet height above the bed,
reach of the flange from the base, linear and angular speed) are enforced by the
:class:`core.devices.Arm` base *before* anything is sent, as for every arm backend; a
violation raises :class:`LimitViolation` naming the value and the limit. Faults read
from the receive interface (protective stop, emergency stop, robot not running, program
stopped) raise on the next command.
"""

from __future__ import annotations

import importlib
import math
import time

import numpy as np
from scipy.spatial.transform import Rotation

from core.actuation import direction_angles, rot_x, rot_y, rot_z, unit
from core.devices import (
    Arm,
    ArmState,
    ArmStatus,
    DeviceClosed,
    DeviceFault,
    DeviceUnavailable,
    EmergencyStop,
    ProtectiveStop,
)

ROBOT_MODE_RUNNING = 7  # UR robot mode (RTDE robot_mode)
SAFETY_MODES = {
    1: "normal",
    2: "reduced",
    3: "protective_stop",
    4: "recovery",
    5: "safeguard_stop",
    6: "system_emergency_stop",
    7: "robot_emergency_stop",
    8: "violation",
    9: "fault",
    10: "validate_joint_id",
    11: "undefined_safety_mode",
    12: "automatic_mode_safeguard_stop",
    13: "system_three_position_enabling_stop",
}
_SAFETY_OK = {1, 2}


# --------------------------------------------------------------------------
# Pose helpers (pure)
# --------------------------------------------------------------------------


def make_transform(R, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, float)
    T[:3, 3] = np.asarray(p, float).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, p = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ p)


def pose_to_transform(pose) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] (m, axis-angle rad) → 4×4."""
    pose = np.asarray(pose, float).reshape(6)
    return make_transform(Rotation.from_rotvec(pose[3:]).as_matrix(), pose[:3])


def transform_to_pose(T: np.ndarray) -> list[float]:
    """4×4 → UR pose [x, y, z, rx, ry, rz] (m, axis-angle rad)."""
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return [float(v) for v in (*T[:3, 3], *rv)]


def magnet_frame_in_flange(position, motor_axis, zero_dir) -> np.ndarray:
    """T_flange_magnet from the magnet centre (m), motor axis and zero direction (flange)."""
    x = unit(motor_axis, "arm.magnet_in_flange.motor_axis")
    z = np.asarray(zero_dir, float)
    z = unit(z - np.dot(z, x) * x, "arm.magnet_in_flange.zero_dir (must not be parallel "
             "to motor_axis)")
    return make_transform(np.column_stack([x, np.cross(z, x), z]), position)


def axis_frame(axis) -> np.ndarray:
    """F = Rz(θaz) Ry(−θay) for ω̂_a (eq. 5′): F x̂ = ω̂_a, F ẑ = m̂_a at θ_ax = 0."""
    taz, tay = direction_angles(axis, "omega_a")
    return rot_z(taz) @ rot_y(-tay)


def closest_roll(F: np.ndarray, R_prev: np.ndarray | None, fallback: float = 0.0) -> float:
    """The roll r maximizing trace(R_prevᵀ F Rx(r)) (smallest rotation to R_prev)."""
    if R_prev is None:
        return fallback
    M = R_prev.T @ F
    s, c = M[1, 2] - M[2, 1], M[1, 1] + M[2, 2]
    if math.hypot(s, c) < 1e-9:
        return fallback
    return math.atan2(s, c)


def roll_of(R_bed_magnet: np.ndarray) -> tuple[np.ndarray, float]:
    """(axis ω̂_a, roll) of a magnet frame: R = F(ω̂_a) Rx(roll)."""
    axis = R_bed_magnet[:, 0]
    F = axis_frame(axis)
    Rx = F.T @ R_bed_magnet
    return axis / np.linalg.norm(axis), math.atan2(Rx[2, 1], Rx[1, 1])


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (rad) of the rotation taking Ra to Rb."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))


# --------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------


def _rtde_interface(module: str, cls: str, host: str, frequency: float):
    """ur_rtde's ``module.cls(host, frequency)``, imported only when a UR5 is configured."""
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise DeviceUnavailable(
            f"arm (ur5): the ur_rtde package ({module}) is not installed: {e}"
        ) from e
    return getattr(mod, cls)(host, frequency)


def _default_control(host: str, frequency: float):
    return _rtde_interface("rtde_control", "RTDEControlInterface", host, frequency)


def _default_receive(host: str, frequency: float):
    return _rtde_interface("rtde_receive", "RTDEReceiveInterface", host, frequency)


class UR5Arm(Arm):
    """UR5 through ur_rtde.

    config          : :class:`hardware.config.ArmConfig` with the limits attached
                      (``config.limits``: :class:`hardware.config.LimitsConfig`)
    control_factory : ``(host, frequency) -> RTDEControlInterface``-like (default: ur_rtde)
    receive_factory : ``(host, frequency) -> RTDEReceiveInterface``-like (default: ur_rtde)
    clock, sleep    : time source and sleep (s) for the speed check and the retries
    """

    def __init__(self, config, control_factory=None, receive_factory=None, *,
                 limits=None, clock=time.monotonic, sleep=time.sleep):
        from hardware.config import arm_limits

        lim_cfg = limits if limits is not None else config.limits
        super().__init__(arm_limits(lim_cfg, config))
        #: m/s², deceleration of stops and the moveL acceleration cap (limits.arm_max_accel)
        self.accel_limit_m_s2 = float(lim_cfg.arm_max_accel_m_s2)
        self.config = config
        self._clock = clock
        self._sleep = sleep
        self.T_bed_base = np.asarray(config.T_bed_base, float)
        self.T_base_bed = invert(self.T_bed_base)
        self.T_flange_magnet = np.asarray(config.T_flange_magnet, float)
        self._control_factory = control_factory or _default_control
        self._receive_factory = receive_factory or _default_receive
        self.control = None
        self.receive = None
        self._last_R: np.ndarray | None = None  # last commanded magnet frame (bed)
        self._roll = 0.0
        self._streaming = False
        self._watchdog_set = False
        self._connect()

    # -- connection ------------------------------------------------------------
    def _connect(self) -> None:
        cfg = self.config
        tries = max(1, int(cfg.connect_retries))
        last: BaseException | None = None
        for attempt in range(1, tries + 1):
            try:
                self.receive = self._receive_factory(cfg.host, cfg.frequency_hz)
                self.control = self._control_factory(cfg.host, cfg.frequency_hz)
                break
            except DeviceUnavailable:
                raise
            except Exception as e:  # noqa: BLE001 - ur_rtde raises RuntimeError
                last = e
                self._disconnect_quietly()
                if attempt < tries:
                    self._sleep(cfg.retry_delay_s)
        else:
            raise DeviceUnavailable(
                f"arm (ur5): cannot connect to arm.host={cfg.host!r} (RTDE at "
                f"{cfg.frequency_hz} Hz) after {tries} tries "
                f"(arm.connect_retries={cfg.connect_retries}): {last}"
            )
        self.control.setTcp(transform_to_pose(self.T_flange_magnet))
        T_actual = self._actual_T_bed_magnet()
        _, self._roll = roll_of(T_actual[:3, :3])
        self._last_R = T_actual[:3, :3].copy()

    def _disconnect_quietly(self) -> None:
        for itf in (self.control, self.receive):
            if itf is not None:
                try:
                    itf.disconnect()
                except Exception:  # noqa: BLE001 - best effort
                    pass
        self.control = self.receive = None

    # -- conversion --------------------------------------------------------------
    def target_transform(self, p_actuator, axis) -> tuple[np.ndarray, float]:
        """T_bed_magnet for (p_a, ω̂_a) with the roll closest to the last pose, and that roll."""
        p = np.asarray(p_actuator, float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"p_actuator must be finite, got {p}")
        F = axis_frame(axis)
        roll = closest_roll(F, self._last_R, self._roll)
        return make_transform(F @ rot_x(roll), p), roll

    def tcp_pose(self, p_actuator, axis) -> tuple[list[float], float]:
        """UR TCP pose (base frame) for an actuator pose (bed frame), and the roll (rad)."""
        T_bed_mag, roll = self.target_transform(p_actuator, axis)
        return transform_to_pose(self.T_base_bed @ T_bed_mag), roll

    def _actual_T_bed_magnet(self) -> np.ndarray:
        return self.T_bed_base @ pose_to_transform(self.receive.getActualTCPPose())

    # -- limits (checked by the Arm base; here only what the UR5 adds) -------------
    def _reach_point(self, p_actuator: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """The flange (bed frame, m): the UR5's reach limits the flange, not the magnet."""
        T_bed_mag, _ = self.target_transform(p_actuator, axis)
        return (T_bed_mag @ invert(self.T_flange_magnet))[:3, 3]

    # -- faults -------------------------------------------------------------------
    def _read_status(self) -> ArmStatus:
        r = self.receive
        prot = bool(r.isProtectiveStopped())
        estop = bool(r.isEmergencyStopped())
        mode = int(r.getRobotMode())
        safety = int(r.getSafetyMode())
        running = bool(self.control.isProgramRunning())
        faults = []
        if prot:
            faults.append("protective_stop")
        if estop:
            faults.append("emergency_stop")
        if safety not in _SAFETY_OK:
            name = SAFETY_MODES.get(safety, f"safety_mode_{safety}")
            if name not in faults:
                faults.append(name)
        if mode != ROBOT_MODE_RUNNING:
            faults.append(f"robot_mode_{mode}")
        if not running:
            faults.append("program_stopped")
        return ArmStatus(
            ok=not faults,
            protective_stop=prot or safety == 3,
            emergency_stop=estop or safety in (6, 7),
            program_running=running,
            faults=tuple(faults),
        )

    def _raise_on_fault(self, status: ArmStatus) -> None:
        if status.emergency_stop:
            raise EmergencyStop(f"arm (ur5 at {self.config.host}): emergency stop "
                                f"({', '.join(status.faults)})")
        if status.protective_stop:
            raise ProtectiveStop(f"arm (ur5 at {self.config.host}): protective stop "
                                 f"({', '.join(status.faults)})")
        if not status.ok:
            raise DeviceFault(f"arm (ur5 at {self.config.host}): {', '.join(status.faults)}")

    def _ensure_open(self) -> None:
        if self.closed or self.control is None:
            raise DeviceClosed("arm (ur5): driver is closed")

    def _check_ready(self) -> None:
        self._raise_on_fault(self._read_status())

    def move_to(self, p_actuator, axis, speed: float | None = None) -> None:
        """As :meth:`Arm.move_to`; a control script ended by the RTDE watchdog (or a stop)
        is restarted first (a stopped script while *streaming* stays a fault)."""
        self._ensure_open()
        if self._read_status().faults == ("program_stopped",):
            self.control.reuploadScript()
            self.control.setTcp(transform_to_pose(self.T_flange_magnet))
            self._watchdog_set = False
        super().move_to(p_actuator, axis, speed)

    def _now(self) -> float:
        return self._clock()

    def default_move_speed(self) -> float:
        return self.config.move_speed_m_s

    # -- interface -----------------------------------------------------------------
    def _move_to(self, p_actuator: np.ndarray, axis: np.ndarray, speed: float) -> None:
        """Blocking ``moveL`` to the actuator pose (bed frame), at ``speed`` m/s."""
        cfg = self.config
        acc = min(cfg.move_accel_m_s2, self.accel_limit_m_s2)
        T, roll = self.target_transform(p_actuator, axis)
        if self._streaming:
            self.control.servoStop(self.accel_limit_m_s2 * 4)
            self._streaming = False
        ok = self.control.moveL(transform_to_pose(self.T_base_bed @ T), speed, acc)
        if ok is False:
            self._raise_on_fault(self._read_status())
            raise DeviceFault(f"arm (ur5 at {cfg.host}): moveL was not executed")
        self._remember(T, roll)

    def _servo(self, p_actuator: np.ndarray, axis: np.ndarray) -> None:
        """Stream one ``servoL`` target (call at the controller rate)."""
        cfg = self.config
        T, roll = self.target_transform(p_actuator, axis)
        if cfg.watchdog_hz > 0 and not self._watchdog_set:
            self.control.setWatchdog(cfg.watchdog_hz)
            self._watchdog_set = True
        if self._watchdog_set:
            self.control.kickWatchdog()
        self.control.servoL(
            transform_to_pose(self.T_base_bed @ T),
            0.0,
            0.0,
            cfg.servo_time_s,
            cfg.lookahead_time_s,
            cfg.gain,
        )
        self._streaming = True
        self._remember(T, roll)

    def _remember(self, T: np.ndarray, roll: float) -> None:
        self._last_R = T[:3, :3].copy()
        self._roll = roll

    def state(self) -> ArmState:
        self._ensure_open()
        T = self._actual_T_bed_magnet()
        axis, roll = roll_of(T[:3, :3])
        return ArmState(self._clock(), T[:3, 3].copy(), axis, roll, self._read_status())

    def status(self) -> ArmStatus:
        self._ensure_open()
        return self._read_status()

    def _stop(self) -> None:
        """Decelerate now (``servoStop`` while streaming, else ``stopL``)."""
        if self.control is None:
            return
        dec = self.accel_limit_m_s2 * 4
        if self._streaming:
            self.control.servoStop(dec)
            self._streaming = False
        else:
            self.control.stopL(dec)

    @property
    def roll(self) -> float:
        """Roll (rad) of the last commanded pose: θ_ax = motor_angle + roll."""
        return self._roll

    def _shutdown(self) -> None:
        try:
            self._stop()
        except Exception:  # noqa: BLE001 - close() must never raise
            pass
        try:
            if self.control is not None:
                self.control.stopScript()
        except Exception:  # noqa: BLE001
            pass
        self._disconnect_quietly()
