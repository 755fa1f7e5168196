"""System configuration (one TOML file); opening the devices it names is
:mod:`hardware.opening`.

``load_config(path)`` reads the file (``None`` → the all-simulated defaults) and
checks every key: an unknown key or a bad value raises :class:`ConfigError`
naming the dotted key, the value and what is allowed. A file key (``layout_file``,
``calibration_file``, ``background_file``) must name an existing file (the error gives
the resolved path); a key that only a real backend uses (``arm.host``;
``motor.interface``, ``channel``, ``bitrate``; ``array.port``, ``baud``) in a section
without a ``backend`` key is an error, not a silently simulated device.
``hardware.opening.open_devices(config)`` builds the configured backends.

Sections (units in the key names; see ``configs/sim.toml`` and
``configs/example-hardware.toml``)::

    [arm]     backend = "sim" | "ur5", host, frequency_hz, servo_time_s, lookahead_time_s,
              gain, move_speed_m_s, move_accel_m_s2, watchdog_hz, connect_retries,
              retry_delay_s
    [arm.base_in_bed]       position_m = [x, y, z], rpy_deg = [roll, pitch, yaw]
    [arm.magnet_in_flange]  position_m, motor_axis, zero_dir   (flange frame)
    [motor]   backend = "sim" | "rmd", interface, channel, bitrate, motor_id, timeout_s,
              protocol = "auto" | "v1" | "v3", comm_timeout_ms
    [array]   backend = "sim" | "serial", port, baud, layout_file, calibration_file,
              background_file, axis_map, period_s, stale_margin, latency_ms,
              reopen_interval_s
    [sim]     tube, seed, array_link = "direct" | "socket" | "pty", array_via_link
              (old spelling of array_link = "socket"), motor_link,
              motor_protocol = "v1" | "v3", ur_emulator = "none" | "cb3" | "e-series"
    [limits]  min_height_m, max_capsule_distance_m, arm_max_speed_m_s,
              arm_max_accel_m_s2, arm_max_angular_speed_deg_s, reach_m,
              workspace_min_m, workspace_max_m, motor_max_speed_dps

``rpy_deg`` is the extrinsic x-y-z (roll about bed x, then pitch about bed y, then
yaw about bed z) rotation of the child frame in the parent frame.
"""

from __future__ import annotations

import importlib
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from core.devices import ArmLimits, ConfigError, DeviceUnavailable
from core.frames import magnet_frame_in_flange
from core.layout import ARM_BASE_IN_BED_M

#: backend name → (module, class) per device; imported only when chosen
BACKENDS: dict[str, dict[str, tuple[str, str]]] = {
    "arm": {"sim": ("hardware.sim.world", "SimWorld"), "ur5": ("hardware.ur5", "UR5Arm")},
    "motor": {"sim": ("hardware.sim.rmd", "SimRmdMotor"), "rmd": ("hardware.rmd", "RmdMotor")},
    "array": {
        "sim": ("hardware.sim.world", "SimWorld"),
        "serial": ("hardware.array_link", "SerialMagnetometerArray"),
    },
}

CAN_INTERFACES = ("socketcan", "slcan", "pcan", "kvaser", "vector", "virtual", "gs_usb",
                  "canalystii", "ixxat", "serial", "usb2can")
AXIS_MAPS = ("ak8963_in_mpu9250", "identity")
#: how a simulated array reaches the controller: "direct" (the world's array object),
#: "socket" (the serial codec and reader over a socket pair), "pty" (the real serial
#: driver, pyserial, over a pseudo-terminal to the simulated board: hardware.sim.board)
SIM_ARRAY_LINKS = ("direct", "socket", "pty")
DEVICES = ("arm", "motor", "array")
SIM_MOTOR_LINKS = ("virtual", "inline")  # hardware.sim.can_link.CAN_KINDS
RMD_PROTOCOLS = ("auto", "v1", "v3")  # hardware.rmd.PROTOCOLS
SIM_MOTOR_PROTOCOLS = ("v1", "v3")  # hardware.sim.rmd.SIM_PROTOCOLS
SIM_UR_EMULATORS = ("none", "cb3", "e-series")  # hardware.sim.ur_controller.PROFILES


# --------------------------------------------------------------------------
# Config dataclasses (SI inside; degrees only where the key says _deg)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class LimitsConfig:
    """Operating limits. Defaults are *estimates* for a cautious bench set-up."""

    min_height_m: float = 0.10  # magnet centre above the bed (sensor plane) — estimate
    max_capsule_distance_m: float = 0.25  # capsule–magnet distance — estimate (d = 0.15 nominal)
    arm_max_speed_m_s: float = 0.10  # TCP linear speed — estimate
    arm_max_accel_m_s2: float = 0.50  # TCP linear acceleration — estimate
    arm_max_angular_speed_deg_s: float = 90.0  # TCP angular speed — estimate
    reach_m: float = 0.85  # UR5 reach (UR5 datasheet: 850 mm)
    workspace_min_m: tuple[float, float, float] = (-0.50, -0.40, 0.05)  # bed frame — estimate
    workspace_max_m: tuple[float, float, float] = (0.50, 0.40, 0.60)  # bed frame — estimate
    motor_max_speed_dps: float = 720.0  # paper runs the actuator at 360 °/s


@dataclass(frozen=True)
class ArmConfig:
    backend: str = "sim"
    host: str = "192.168.1.10"
    #: RTDE rate (Hz): 125 on a CB3, up to 500 on an e-Series; -1: the controller's own
    frequency_hz: float = -1.0
    #: servoL "time" (s): a multiple of the controller period (CB3 8 ms, e-Series 2 ms)
    servo_time_s: float = 0.008
    lookahead_time_s: float = 0.1  # servoL lookahead, ur_rtde range [0.03, 0.2]
    gain: float = 300.0  # servoL gain, ur_rtde range [100, 2000]
    move_speed_m_s: float = 0.05  # moveL speed to the approach pose
    move_accel_m_s2: float = 0.25
    watchdog_hz: float = 10.0  # RTDE watchdog minimum frequency; 0 disables
    connect_retries: int = 3
    retry_delay_s: float = 1.0
    #: the RTDE timestamp not advancing this long is a lost link (two 100 Hz ticks)
    link_timeout_s: float = 0.02
    #: upload → control script running, at most (s)
    program_start_timeout_s: float = 5.0
    T_bed_base: np.ndarray = field(default_factory=lambda: _translation(ARM_BASE_IN_BED_M))
    T_flange_magnet: np.ndarray = field(
        default_factory=lambda: _magnet_in_flange((0.0, 0.0, 0.08), (0, 0, 1), (1, 0, 0))
    )
    limits: LimitsConfig = field(default_factory=LimitsConfig)


@dataclass(frozen=True)
class MotorConfig:
    backend: str = "sim"
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    motor_id: int = 1
    timeout_s: float = 0.05
    #: the drive's firmware: "auto" probes at connect (hardware.rmd.RmdMotor)
    protocol: str = "auto"
    #: V3 communication-interruption timeout set at connect (0xB3), ms; 0 = off
    comm_timeout_ms: int = 100


@dataclass(frozen=True)
class ArrayConfig:
    backend: str = "sim"
    port: str = "/dev/ttyACM0"
    baud: int = 921600
    layout_file: Path | None = None  # None: the paper's 8 × 10 grid, 6 cm pitch
    calibration_file: Path | None = None
    background_file: Path | None = None
    axis_map: str = "ak8963_in_mpu9250"
    period_s: float = 0.01
    stale_margin: float = 0.5
    #: how long the USB bridge may hold bytes back (ms): an FTDI's latency timer is 16 ms
    #: by default (frames then arrive in bursts); a USB-CDC board needs ~1 ms
    latency_ms: float = 16.0
    reopen_interval_s: float = 0.5  # between attempts to reopen a failed port


@dataclass(frozen=True)
class SimConfig:
    tube: str = "colon155"  # the loose pig colon (docs/simulation.md); "phantom": the easy bore
    seed: int = 0
    #: SIM_ARRAY_LINKS; "socket" or "pty" stream the sim array through the frame codec
    array_link: str = "direct"
    array_via_link: bool = False  # old spelling: True = array_link "socket" (or "pty")
    #: the simulated motor's CAN transport (hardware.sim.can_link): "virtual" (python-can's
    #: threaded virtual bus, like a real drive) or "inline" (the peer answers in send())
    motor_link: str = "virtual"
    #: the simulated drive's firmware: "v1" (GYEMS V1.6x) or "v3" (MyActuator V4.2)
    motor_protocol: str = "v1"
    #: SIM_UR_EMULATORS: "none", or the UR controller generation to emulate for an
    #: ``[arm] backend = "ur5"`` on a loopback host (the real driver and ur_rtde against
    #: hardware.sim.ur_controller; the world's magnet follows the emulated robot)
    ur_emulator: str = "none"
    #: the simulated actuator against the configured one (WorldParams): its true moment is
    #: the configured × (1 + actuator_moment_error), its centre actuator_mount_error_mm off
    #: the configured mounting in the magnet frame (core.actuation.magnet_frame)
    actuator_moment_error: float = 0.0
    actuator_mount_error_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.array_link not in SIM_ARRAY_LINKS:
            raise ConfigError(f"sim.array_link = {self.array_link!r}: allowed values are "
                              f"{', '.join(SIM_ARRAY_LINKS)}")
        # the two spellings agree: array_via_link is "through any link"
        if self.array_via_link and self.array_link == "direct":
            object.__setattr__(self, "array_link", "socket")
        object.__setattr__(self, "array_via_link", self.array_link != "direct")


@dataclass(frozen=True)
class SystemConfig:
    arm: ArmConfig = field(default_factory=ArmConfig)
    motor: MotorConfig = field(default_factory=MotorConfig)
    array: ArrayConfig = field(default_factory=ArrayConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    source: Path | None = None

    @property
    def needs_world(self) -> bool:
        return ("sim" in (self.arm.backend, self.motor.backend, self.array.backend)
                or self.sim.ur_emulator != "none")


def _translation(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def arm_limits(limits: LimitsConfig, arm: ArmConfig) -> ArmLimits:
    """The :class:`core.devices.ArmLimits` every arm backend enforces, from ``[limits]``
    and the arm's base (``[arm.base_in_bed]``)."""
    return ArmLimits(
        workspace_min=tuple(float(v) for v in limits.workspace_min_m),  # type: ignore[arg-type]
        workspace_max=tuple(float(v) for v in limits.workspace_max_m),  # type: ignore[arg-type]
        min_height=limits.min_height_m,
        base_position=tuple(float(v) for v in np.asarray(arm.T_bed_base)[:3, 3]),  # type: ignore[arg-type]
        reach=limits.reach_m,
        max_speed=limits.arm_max_speed_m_s,
        max_angular_speed=math.radians(limits.arm_max_angular_speed_deg_s),
        # servo targets come once per control tick (100 Hz), whatever the servoL time
        servo_period=ArmLimits.servo_period,
    )


def _magnet_in_flange(position, motor_axis, zero_dir) -> np.ndarray:

    return magnet_frame_in_flange(position, motor_axis, zero_dir)


# --------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------


class _Section:
    """Takes typed values out of one TOML table and complains about leftovers."""

    def __init__(self, table: Any, path: str, base: Path | None):
        if not isinstance(table, dict):
            raise ConfigError(f"[{path}] must be a table, got {table!r}")
        self.t = dict(table)
        self.present = frozenset(self.t)  # the keys the file gave
        self.path = path
        self.base = base
        self.known: list[str] = []

    def key(self, k: str) -> str:
        return f"{self.path}.{k}"

    def _get(self, k: str):
        self.known.append(k)
        return self.t.pop(k, None)

    def choice(self, k: str, default: str, allowed: Iterable[str]) -> str:
        v = self._get(k)
        allowed = tuple(allowed)
        if v is None:
            return default
        if v not in allowed:
            raise ConfigError(f"{self.key(k)} = {v!r}: allowed values are {', '.join(allowed)}")
        return v

    def string(self, k: str, default: str) -> str:
        v = self._get(k)
        if v is None:
            return default
        if not isinstance(v, str) or not v:
            raise ConfigError(f"{self.key(k)} = {v!r}: expected a non-empty string")
        return v

    def boolean(self, k: str, default: bool) -> bool:
        v = self._get(k)
        if v is None:
            return default
        if not isinstance(v, bool):
            raise ConfigError(f"{self.key(k)} = {v!r}: expected true or false")
        return v

    def number(self, k: str, default: float, lo: float = -math.inf, hi: float = math.inf,
               lo_open: bool = False) -> float:
        v = self._get(k)
        if v is None:
            return default
        bad = isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v)
        if bad or v < lo or v > hi or (lo_open and v <= lo):
            lb = "(" if lo_open else "["
            raise ConfigError(f"{self.key(k)} = {v!r}: allowed range {lb}{lo}, {hi}]")
        return float(v)

    def integer(self, k: str, default: int, lo: int, hi: int) -> int:
        v = self._get(k)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(f"{self.key(k)} = {v!r}: allowed values are integers {lo}…{hi}")
        return v

    def vector(self, k: str, default) -> tuple[float, float, float]:
        v = self._get(k)
        if v is None:
            return tuple(default)
        ok = (
            isinstance(v, list)
            and len(v) == 3
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            and all(math.isfinite(x) for x in v)
        )
        if not ok:
            raise ConfigError(f"{self.key(k)} = {v!r}: expected 3 finite numbers [x, y, z]")
        return (float(v[0]), float(v[1]), float(v[2]))

    def file(self, k: str) -> Path | None:
        """An existing file (relative paths against the config's folder)."""
        v = self._get(k)
        if v is None or v == "":
            return None
        if not isinstance(v, str):
            raise ConfigError(f"{self.key(k)} = {v!r}: expected a file path string")
        p = Path(v).expanduser()
        if not p.is_absolute() and self.base is not None:
            p = self.base / p
        if not p.is_file():
            what = "is a directory, not a file" if p.is_dir() else "does not exist"
            raise ConfigError(
                f"{self.key(k)} = {v!r} {what} (resolved to {str(p)!r}); remove or comment "
                "out the key until the file exists"
            )
        return p

    def real_backend_keys(self, real: str, keys: Iterable[str]) -> None:
        """A key only the real backend ``real`` uses, with no ``backend`` key: an error (the
        simulated device would run silently instead of the configured one)."""
        if "backend" in self.present:
            return
        for k in keys:
            if k in self.present:
                raise ConfigError(
                    f'{self.key(k)} is set but {self.key("backend")} is "sim" (default): set '
                    f'{self.key("backend")} = "{real}" to use the real device, or remove '
                    f"{self.key(k)} (or set {self.key('backend')} = \"sim\" explicitly)"
                )

    def table(self, k: str) -> _Section:
        v = self._get(k)
        return _Section({} if v is None else v, self.key(k), self.base)

    def done(self) -> None:
        if self.t:
            k = next(iter(self.t))
            raise ConfigError(
                f"unknown key {self.key(k)} = {self.t[k]!r}: allowed keys in [{self.path}] are "
                f"{', '.join(self.known)}"
            )


def _transform(sec: _Section, default_pos) -> np.ndarray:
    pos = sec.vector("position_m", default_pos)
    rpy = sec.vector("rpy_deg", (0.0, 0.0, 0.0))
    sec.done()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy, degrees=True).as_matrix()
    T[:3, 3] = pos
    return T


def _parse_limits(sec: _Section) -> LimitsConfig:
    d = LimitsConfig()
    lim = LimitsConfig(
        min_height_m=sec.number("min_height_m", d.min_height_m, 0.0, 2.0),
        max_capsule_distance_m=sec.number(
            "max_capsule_distance_m", d.max_capsule_distance_m, 0.0, 1.0, lo_open=True
        ),
        arm_max_speed_m_s=sec.number("arm_max_speed_m_s", d.arm_max_speed_m_s, 0.0, 1.0,
                                     lo_open=True),
        arm_max_accel_m_s2=sec.number("arm_max_accel_m_s2", d.arm_max_accel_m_s2, 0.0, 5.0,
                                      lo_open=True),
        arm_max_angular_speed_deg_s=sec.number(
            "arm_max_angular_speed_deg_s", d.arm_max_angular_speed_deg_s, 0.0, 360.0,
            lo_open=True,
        ),
        reach_m=sec.number("reach_m", d.reach_m, 0.0, 0.85, lo_open=True),
        workspace_min_m=sec.vector("workspace_min_m", d.workspace_min_m),
        workspace_max_m=sec.vector("workspace_max_m", d.workspace_max_m),
        motor_max_speed_dps=sec.number("motor_max_speed_dps", d.motor_max_speed_dps, 0.0,
                                       1500.0, lo_open=True),
    )
    sec.done()
    for k, (lo, hi) in enumerate(zip(lim.workspace_min_m, lim.workspace_max_m, strict=True)):
        if lo >= hi:
            raise ConfigError(
                f"limits.workspace_min_m[{k}] = {lo} must be < limits.workspace_max_m[{k}] = {hi}"
            )
    return lim


def _rtde_frequency(sec: _Section, default: float) -> float:
    """``arm.frequency_hz``: -1 (the controller's own rate, as ur_rtde takes it) or 1…500."""
    f = sec.number("frequency_hz", default, -1.0, 500.0)
    if f != -1.0 and f < 1.0:
        raise ConfigError(f"{sec.key('frequency_hz')} = {f}: allowed -1 (the controller's own "
                          "rate: 125 Hz on a CB3, 500 Hz on an e-Series) or 1…500 Hz, at most "
                          "the controller's rate")
    return f


def _parse_arm(sec: _Section, limits: LimitsConfig) -> ArmConfig:
    d = ArmConfig()
    backend = sec.choice("backend", d.backend, BACKENDS["arm"])
    base = _transform(sec.table("base_in_bed"), ARM_BASE_IN_BED_M)
    mf = sec.table("magnet_in_flange")
    pos = mf.vector("position_m", (0.0, 0.0, 0.08))
    axis = mf.vector("motor_axis", (0.0, 0.0, 1.0))
    zero = mf.vector("zero_dir", (1.0, 0.0, 0.0))
    mf.done()
    try:
        T_fm = _magnet_in_flange(pos, axis, zero)
    except ValueError as e:
        raise ConfigError(f"arm.magnet_in_flange: {e} (motor_axis={axis}, zero_dir={zero})") \
            from e
    cfg = ArmConfig(
        backend=backend,
        host=sec.string("host", d.host),
        frequency_hz=_rtde_frequency(sec, d.frequency_hz),
        servo_time_s=sec.number("servo_time_s", d.servo_time_s, 0.002, 0.1),
        lookahead_time_s=sec.number("lookahead_time_s", d.lookahead_time_s, 0.03, 0.2),
        gain=sec.number("gain", d.gain, 100.0, 2000.0),
        move_speed_m_s=sec.number("move_speed_m_s", d.move_speed_m_s, 0.0, 1.0, lo_open=True),
        move_accel_m_s2=sec.number("move_accel_m_s2", d.move_accel_m_s2, 0.0, 5.0,
                                   lo_open=True),
        watchdog_hz=sec.number("watchdog_hz", d.watchdog_hz, 0.0, 500.0),
        connect_retries=sec.integer("connect_retries", d.connect_retries, 1, 100),
        retry_delay_s=sec.number("retry_delay_s", d.retry_delay_s, 0.0, 60.0),
        link_timeout_s=sec.number("link_timeout_s", d.link_timeout_s, 0.0, 5.0, lo_open=True),
        program_start_timeout_s=sec.number("program_start_timeout_s",
                                           d.program_start_timeout_s, 0.0, 60.0, lo_open=True),
        T_bed_base=base,
        T_flange_magnet=T_fm,
        limits=limits,
    )
    sec.done()
    sec.real_backend_keys("ur5", ("host",))
    if cfg.move_speed_m_s > limits.arm_max_speed_m_s:
        raise ConfigError(
            f"arm.move_speed_m_s = {cfg.move_speed_m_s} exceeds limits.arm_max_speed_m_s = "
            f"{limits.arm_max_speed_m_s}"
        )
    return cfg


def _parse_motor(sec: _Section) -> MotorConfig:
    d = MotorConfig()
    cfg = MotorConfig(
        backend=sec.choice("backend", d.backend, BACKENDS["motor"]),
        interface=sec.choice("interface", d.interface, CAN_INTERFACES),
        channel=sec.string("channel", d.channel),
        bitrate=sec.integer("bitrate", d.bitrate, 10_000, 1_000_000),
        motor_id=sec.integer("motor_id", d.motor_id, 1, 32),
        timeout_s=sec.number("timeout_s", d.timeout_s, 0.0, 5.0, lo_open=True),
        protocol=sec.choice("protocol", d.protocol, RMD_PROTOCOLS),
        comm_timeout_ms=sec.integer("comm_timeout_ms", d.comm_timeout_ms, 0, 60_000),
    )
    sec.done()
    sec.real_backend_keys("rmd", ("interface", "channel", "bitrate"))
    return cfg


def _parse_array(sec: _Section) -> ArrayConfig:
    d = ArrayConfig()
    cfg = ArrayConfig(
        backend=sec.choice("backend", d.backend, BACKENDS["array"]),
        port=sec.string("port", d.port),
        baud=sec.integer("baud", d.baud, 9600, 100_000_000),
        layout_file=sec.file("layout_file"),
        calibration_file=sec.file("calibration_file"),
        background_file=sec.file("background_file"),
        axis_map=sec.choice("axis_map", d.axis_map, AXIS_MAPS),
        period_s=sec.number("period_s", d.period_s, 0.0, 1.0, lo_open=True),
        stale_margin=sec.number("stale_margin", d.stale_margin, 0.0, 10.0),
        latency_ms=sec.number("latency_ms", d.latency_ms, 0.0, 255.0),
        reopen_interval_s=sec.number("reopen_interval_s", d.reopen_interval_s, 0.0, 60.0,
                                     lo_open=True),
    )
    sec.done()
    sec.real_backend_keys("serial", ("port", "baud"))
    return cfg


def _mount_error(sec: _Section) -> tuple[float, float, float]:
    v = sec.vector("actuator_mount_error_mm", (0.0, 0.0, 0.0))
    if max(abs(x) for x in v) > 20.0:
        raise ConfigError(f"{sec.key('actuator_mount_error_mm')} = {list(v)!r}: allowed range "
                          f"[-20, 20] mm per axis")
    return v


def _parse_sim(sec: _Section) -> SimConfig:
    d = SimConfig()
    link = sec.choice("array_link", d.array_link, SIM_ARRAY_LINKS)
    via = sec.boolean("array_via_link", d.array_via_link)
    if "array_via_link" in sec.present and "array_link" in sec.present and \
            via != (link != "direct"):
        raise ConfigError(
            f"sim.array_via_link = {str(via).lower()} contradicts sim.array_link = {link!r}: "
            f'remove sim.array_via_link (the old spelling of array_link = "socket")')
    cfg = SimConfig(
        tube=sec.string("tube", d.tube),
        seed=sec.integer("seed", d.seed, 0, 2**32 - 1),
        array_link=link,
        array_via_link=via,
        motor_link=sec.choice("motor_link", d.motor_link, SIM_MOTOR_LINKS),
        motor_protocol=sec.choice("motor_protocol", d.motor_protocol, SIM_MOTOR_PROTOCOLS),
        ur_emulator=sec.choice("ur_emulator", d.ur_emulator, SIM_UR_EMULATORS),
        actuator_moment_error=sec.number("actuator_moment_error", d.actuator_moment_error,
                                         -0.2, 0.2),
        actuator_mount_error_mm=_mount_error(sec),
    )
    sec.done()
    return cfg


def parse_config(data: dict, source: Path | None = None) -> SystemConfig:
    """A :class:`SystemConfig` from a parsed TOML mapping (relative files against ``source``)."""
    base = source.parent if source is not None else None
    root = _Section(data, "config", base)
    root.path = ""
    sections = {k: root.t.pop(k, {}) for k in ("arm", "motor", "array", "sim", "limits")}
    if root.t:
        k = next(iter(root.t))
        raise ConfigError(
            f"unknown key {k} = {root.t[k]!r}: allowed top-level tables are "
            "arm, motor, array, sim, limits"
        )
    limits = _parse_limits(_Section(sections["limits"], "limits", base))
    motor = _parse_motor(_Section(sections["motor"], "motor", base))
    arm = _parse_arm(_Section(sections["arm"], "arm", base), limits)
    sim = _parse_sim(_Section(sections["sim"], "sim", base))
    if sim.ur_emulator != "none":
        if arm.backend != "ur5":
            raise ConfigError(
                f"sim.ur_emulator = {sim.ur_emulator!r} emulates the UR controller for the "
                f"real driver: it needs arm.backend = \"ur5\", got {arm.backend!r}")
        if not (arm.host == "auto" or arm.host.startswith("127.")):
            raise ConfigError(
                f"sim.ur_emulator = {sim.ur_emulator!r}: arm.host = {arm.host!r} must be a "
                "loopback address (127.0.0.N) or \"auto\" (a free one): the emulator never "
                "serves on a network a robot may be on")
    elif arm.backend == "ur5" and arm.host == "auto":
        raise ConfigError('arm.host = "auto" picks a loopback address for sim.ur_emulator; '
                          "a real UR5 needs its IP address")
    if motor.backend == "sim" and motor.protocol not in ("auto", sim.motor_protocol):
        raise ConfigError(
            f"motor.protocol = {motor.protocol!r} but the simulated drive speaks "
            f"sim.motor_protocol = {sim.motor_protocol!r}: set motor.protocol to "
            f"\"auto\" or {sim.motor_protocol!r}, or sim.motor_protocol to {motor.protocol!r}")
    return SystemConfig(
        arm=arm,
        motor=motor,
        array=_parse_array(_Section(sections["array"], "array", base)),
        sim=sim,
        limits=limits,
        source=source,
    )


def load_config(path: str | Path | None = None) -> SystemConfig:
    """Read a TOML configuration; ``None`` gives the all-simulated defaults."""
    if path is None:
        return SystemConfig()
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError as e:
        raise ConfigError(f"config file {str(p)!r} not found") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {e}") from e
    return parse_config(data, p.resolve())


def with_backends(config: SystemConfig, **backends: str) -> SystemConfig:
    """A copy with some backends replaced, e.g. ``with_backends(cfg, arm="sim")``."""
    for dev, name in backends.items():
        if dev not in BACKENDS:
            raise ConfigError(f"unknown device {dev!r}: allowed {', '.join(BACKENDS)}")
        if name not in BACKENDS[dev]:
            raise ConfigError(f"{dev}.backend = {name!r}: allowed {', '.join(BACKENDS[dev])}")
        config = replace(config, **{dev: replace(getattr(config, dev), backend=name)})
    return config


# --------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------


def backend_class(device: str, name: str):
    """Import the class registered for ``device`` / ``name`` (lazily)."""
    try:
        modname, clsname = BACKENDS[device][name]
    except KeyError:
        allowed = ", ".join(BACKENDS.get(device, {}))
        raise ConfigError(f"{device}.backend = {name!r}: allowed values are {allowed}") from None
    try:
        mod = importlib.import_module(modname)
    except ImportError as e:
        raise DeviceUnavailable(
            f"{device}: backend {name!r} needs module {modname} which cannot be imported: {e}"
        ) from e
    return getattr(mod, clsname)
