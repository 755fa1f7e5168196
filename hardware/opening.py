"""Opening the configured devices: :func:`open_devices` builds what a
:class:`hardware.config.SystemConfig` names (real backends import their libraries lazily,
a registry name → module, class, as python-can does, so a missing vendor library fails
only for the backend that needs it) and :class:`Devices` holds them and leaves them safe.

On ``socketcan`` the interface's bitrate is read back (``ip -details -json link show``;
python-can's socketcan backend ignores ``bitrate``) and a mismatch is refused with the
command that fixes it (:func:`read_socketcan_bitrate`).

Parsing lives in :mod:`hardware.config`; the drivers import only that, so nothing here is
imported by a driver (no cycle).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import re
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.devices import ConfigError, DeviceUnavailable
from core.layout import grid_positions
from hardware import array_link as al
from hardware.config import (
    DEVICES,
    ArrayConfig,
    MotorConfig,
    SystemConfig,
    arm_limits,
    backend_class,
)
from hardware.sim.board import PtyBoard, StepSampler
from hardware.sim.can_link import MotorLink
from hardware.sim.emulated_arm import EmulatedArmView, flange_pose_for
from hardware.sim.ur_controller import EmulatorConfig, UREmulator, free_loopback_host

log = logging.getLogger(__name__)


@dataclass
class Devices:
    """The opened devices; a context manager that leaves everything safe (twice-safe)."""

    config: SystemConfig
    arm: Any = None
    motor: Any = None
    array: Any = None
    world: Any = None
    buses: list = field(default_factory=list)
    peers: list = field(default_factory=list)  # simulated peers (MotorLink, SimulatedBoard)
    motor_link: Any = None  # the simulated motor's hardware.sim.can_link.MotorLink
    ur_emulator: Any = None  # hardware.sim.ur_controller.UREmulator (sim.ur_emulator)
    owns_world: bool = True  # False: the caller's world; its arm is stopped, not closed
    closed: bool = False
    #: after close(): what failed to stop or close ("arm stop: DeviceFault: …"), in order
    close_errors: list = field(default_factory=list)

    def __enter__(self) -> Devices:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the arm first (the part that can hurt), then close the motor, the arm, the
        array, the peers, the buses and an owned world. Never raises: every failure is
        logged with what failed and the rest is closed all the same (``close_errors``)."""
        if self.closed:
            return
        self.closed = True
        self.close_errors = []

        def attempt(what: str, f) -> None:
            try:
                f()
            except Exception as e:  # noqa: BLE001 - logged; keep closing the rest
                self.close_errors.append(f"{what}: {type(e).__name__}: {e}")
                log.error("closing devices: %s failed: %s: %s", what, type(e).__name__, e)

        world_devs = () if self.world is None else (
            getattr(self.world, "arm", None), getattr(self.world, "array", None))
        if self.arm is not None:
            attempt("arm stop", self.arm.stop)
        for name, dev in (("motor", self.motor), ("arm", self.arm), ("array", self.array)):
            if dev is None:
                continue
            if not self.owns_world and any(dev is w for w in world_devs):
                continue  # the caller's world: left safe (stopped above), kept usable
            attempt(f"{name} close", dev.close)
        for peer in self.peers:
            for meth in ("shutdown", "stop", "close"):
                f = getattr(peer, meth, None)
                if callable(f):
                    attempt(f"{type(peer).__name__}.{meth}", f)
                    break
        for bus in self.buses:
            attempt(f"CAN bus {getattr(bus, 'channel_info', bus)!s} shutdown", bus.shutdown)
        if self.world is not None and self.owns_world:
            f = getattr(self.world, "close", None)
            if callable(f):
                attempt("simulated world close", f)


def _make_world(config: SystemConfig):
    cls = backend_class("arm", "sim")
    sim = config.sim
    kw = {}
    if sim.actuator_moment_error or any(sim.actuator_mount_error_mm):
        import dataclasses

        from hardware.sim.params import WorldParams

        ex, ey, ez = (x * 1e-3 for x in sim.actuator_mount_error_mm)
        kw["params"] = dataclasses.replace(
            WorldParams(), actuator_moment_error=sim.actuator_moment_error,
            actuator_mount_error_x_m=ex, actuator_mount_error_y_m=ey, actuator_mount_error_z_m=ez)
    try:
        return cls(tube=config.sim.tube, seed=config.sim.seed, **kw)
    except (ValueError, KeyError) as e:
        raise ConfigError(f"sim.tube = {config.sim.tube!r} / sim.seed = {config.sim.seed}: {e}") \
            from e


def parse_ip_link_bitrate(output: str) -> int | None:
    """The CAN bitrate (bit/s) in ``ip -details [-json] link show DEV`` output, or None if
    it shows none (not a CAN interface, or no bit timing configured). JSON: the first
    link's ``linkinfo.info_data.bittiming.bitrate``; text: the ``bitrate N`` field (not
    CAN FD's ``dbitrate``)."""
    text = output.strip()
    if text.startswith(("[", "{")):
        try:
            data = json.loads(text)
        except ValueError:
            data = None
        if data is not None:
            for link in data if isinstance(data, list) else [data]:
                info = (link.get("linkinfo") or {}).get("info_data") or {}
                rate = (info.get("bittiming") or {}).get("bitrate")
                if rate is not None:
                    return int(rate)
            return None
    m = re.search(r"(?<![A-Za-z_])bitrate (\d+)", text)
    return int(m.group(1)) if m else None


def read_socketcan_bitrate(channel: str, run=subprocess.run) -> tuple[int | None, str]:
    """(bitrate in bit/s or None, how it was read or why not) for a SocketCAN interface,
    from ``ip -details -json link show CHANNEL`` (``run``: subprocess.run, replaceable)."""
    cmd = ["ip", "-details", "-json", "link", "show", channel]
    try:
        out = run(cmd, capture_output=True, text=True, timeout=5.0)
    except FileNotFoundError:
        return None, "not read back: the ip command (iproute2) is not installed"
    except (OSError, subprocess.SubprocessError) as e:
        return None, f"not read back: {' '.join(cmd)} failed: {e}"
    if out.returncode != 0:
        return None, (f"not read back: {' '.join(cmd)} exited {out.returncode}: "
                      f"{(out.stderr or '').strip()}")
    rate = parse_ip_link_bitrate(out.stdout)
    if rate is None:
        return None, f"not read back: {' '.join(cmd)} shows no CAN bit timing for {channel}"
    return rate, f"{rate} bit/s, read back with {' '.join(cmd)}"


def bitrate_fix_command(channel: str, bitrate: int) -> str:
    return (f"sudo ip link set {channel} down && sudo ip link set {channel} type can "
            f"bitrate {bitrate} && sudo ip link set {channel} up")


def check_can_bitrate(cfg: MotorConfig, run=subprocess.run) -> str:
    """How ``motor.bitrate`` was checked (one line for ``rrma-hw check``); a SocketCAN
    interface running at another bitrate is :class:`DeviceUnavailable` with the fix."""
    if cfg.interface == "virtual":
        return "not readable: python-can's virtual interface has no bit timing"
    if cfg.interface != "socketcan":
        return f"set by python-can's {cfg.interface} backend at open (not read back)"
    rate, how = read_socketcan_bitrate(cfg.channel, run)
    if rate is not None and rate != cfg.bitrate:
        raise DeviceUnavailable(
            f"motor (rmd): CAN interface {cfg.channel} runs at {rate} bit/s but "
            f"motor.bitrate = {cfg.bitrate} (python-can's socketcan backend cannot set it); "
            f"fix it with: {bitrate_fix_command(cfg.channel, cfg.bitrate)}")
    return how


def _open_can_bus(cfg: MotorConfig):
    try:
        import can
    except ImportError as e:
        raise DeviceUnavailable(f"motor (rmd): python-can is not installed: {e}") from e
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
    except Exception as e:  # noqa: BLE001 - python-can raises CanError/OSError/ImportError
        raise DeviceUnavailable(
            f"motor (rmd): cannot open CAN motor.interface={cfg.interface!r} "
            f"motor.channel={cfg.channel!r} at motor.bitrate={cfg.bitrate}: {e}"
        ) from e


def _open_motor(config: SystemConfig, devs: Devices):
    cfg = config.motor
    if cfg.backend == "rmd":
        RmdMotor = backend_class("motor", "rmd")
        bitrate_check = check_can_bitrate(cfg)
        bus = _open_can_bus(cfg)
        devs.buses.append(bus)
        motor = RmdMotor(bus, cfg.motor_id, cfg.timeout_s, cfg.protocol,
                         comm_timeout_ms=cfg.comm_timeout_ms)
        motor.bitrate_check = bitrate_check
        return motor
    backend_class("motor", "sim")  # a missing python-can fails here, naming the backend

    # the link knows its peer's firmware: the driver is told it (no probe) unless
    # [motor] protocol names one (parse_config checks that it matches)
    link = MotorLink(getattr(devs.world, "motor_model", None), config.sim.motor_link,
                     motor_id=cfg.motor_id, protocol=config.sim.motor_protocol,
                     driver_protocol=None if cfg.protocol == "auto" else cfg.protocol,
                     comm_timeout_ms=cfg.comm_timeout_ms,
                     answer_clock=getattr(devs.world, "device_time", None))
    link.motor.bitrate_check = "not readable: simulated motor on python-can's virtual bus"
    devs.peers.insert(0, link)
    devs.motor_link = link
    return link.motor


def _array_files(cfg: ArrayConfig):

    amap = al.AK8963_IN_MPU9250 if cfg.axis_map == "ak8963_in_mpu9250" else np.eye(3)
    try:
        if cfg.layout_file is not None:
            pos, amap = al.load_layout(cfg.layout_file, amap)
        else:
            pos = grid_positions()
            amap = al.check_axis_map(amap, len(pos))
    except (OSError, ValueError) as e:
        raise ConfigError(f"array.layout_file = {str(cfg.layout_file)!r}: {e}") from e
    cal = bg = None
    try:
        if cfg.calibration_file is not None:
            cal = al.load_calibration(cfg.calibration_file, len(pos))
    except (OSError, ValueError) as e:
        raise ConfigError(f"array.calibration_file = {str(cfg.calibration_file)!r}: {e}") from e
    try:
        if cfg.background_file is not None:
            bg = al.load_background(cfg.background_file, len(pos))
    except (OSError, ValueError) as e:
        raise ConfigError(f"array.background_file = {str(cfg.background_file)!r}: {e}") from e
    return pos, amap, cal, bg


def _open_array(config: SystemConfig, devs: Devices):
    cfg = config.array
    link = config.sim.array_link
    if cfg.backend == "sim" and link == "direct":
        return devs.world.array
    al = importlib.import_module("hardware.array_link")
    Serial = backend_class("array", "serial")
    pos, amap, cal, bg = _array_files(cfg)
    timing = dict(period=cfg.period_s, stale_margin=cfg.stale_margin,
                  latency_s=cfg.latency_ms * 1e-3, reopen_interval_s=cfg.reopen_interval_s)
    if cfg.backend == "serial":
        # the control loop acts on the newest frame (superseded ones are counted)
        return Serial(port=cfg.port, baudrate=cfg.baud, sensor_positions=pos, axis_map=amap,
                      calibration=cal, background=bg, latest=True, **timing)
    # the simulated array streamed through the real frame codec and reader
    sim_array = devs.world.array
    sim_pos = np.asarray(sim_array.sensor_positions)
    if bg is None:
        # the bench's no-magnet capture, as `rrma-hw array background` takes on hardware
        # (without one the localizer would fit the Earth field and the sensor offsets)
        bg = np.asarray(sim_array.background(), dtype=float)
    if link == "pty":
        # the real serial driver (pyserial) over a pseudo-terminal to the simulated board

        # one frame per world step, sent when the step is done (see StepSampler)
        pty = PtyBoard(StepSampler(devs.world, sim_array, cfg.period_s), axis_map=amap, period=None,
                       n_sensors=len(sim_pos))
        devs.peers.append(pty)
        arr = Serial(port=pty.port, baudrate=cfg.baud, sensor_positions=sim_pos,
                     axis_map=amap, calibration=cal, background=bg, latest=True, **timing)
        pty.start()
        return arr
    reader, writer = al.loopback_pair()
    board = al.SimulatedBoard(sim_array, writer, axis_map=amap, period=cfg.period_s)
    devs.peers.append(board)
    arr = Serial(reader, sensor_positions=sim_pos, axis_map=amap, calibration=cal,
                 background=bg, latest=True, **timing)
    board.start()
    devs.peers.append(writer)
    return arr


def _open_arm(config: SystemConfig, devs: Devices):
    if config.arm.backend == "sim":
        arm = devs.world.arm
        # the simulated arm enforces the bench's configured limits, as the UR5 does
        arm.limits = arm_limits(config.limits, config.arm)
        return arm
    UR5Arm = backend_class("arm", "ur5")
    if config.sim.ur_emulator != "none":
        return _open_emulated_arm(config, devs, UR5Arm)
    return UR5Arm(config.arm, limits=config.limits)


def _open_emulated_arm(config: SystemConfig, devs: Devices, UR5Arm):
    """The real driver against the UR controller emulator; the world's magnet follows the
    emulated robot (hardware.sim.emulated_arm)."""

    cfg = config.arm
    host = free_loopback_host() if cfg.host == "auto" else cfg.host
    if host != cfg.host:
        cfg = dataclasses.replace(cfg, host=host)
    world = devs.world
    sim_arm = world.arm
    # the robot powers on holding the magnet where the world's session starts
    pose = flange_pose_for(cfg.T_bed_base, cfg.T_flange_magnet, sim_arm.position,
                           sim_arm.axis)
    emu = UREmulator(EmulatorConfig(host=host, profile=config.sim.ur_emulator,
                                    initial_flange_pose=pose))
    try:
        emu.start()
    except RuntimeError as e:
        raise DeviceUnavailable(f"arm (UR emulator, sim.ur_emulator = "
                                f"{config.sim.ur_emulator!r}) on {host}: {e}") from e
    devs.peers.append(emu)
    devs.ur_emulator = emu
    world.arm = EmulatedArmView(emu, cfg.T_bed_base, cfg.T_flange_magnet)
    sim_arm.close()
    return UR5Arm(cfg, limits=config.limits)


def open_devices(config: SystemConfig | None = None, devices: Iterable[str] = DEVICES,
                 world=None) -> Devices:
    """Open the configured devices (all, or the ones named in ``devices``).

    ``world``: an existing simulated world to use for the sim backends (default: a new
    ``SimWorld(tube=config.sim.tube, seed=config.sim.seed)`` when any backend is sim).
    On an error, whatever was opened is closed again before raising.
    """
    config = config or SystemConfig()
    wanted = tuple(devices)
    for d in wanted:
        if d not in DEVICES:
            raise ConfigError(f"unknown device {d!r}: allowed {', '.join(DEVICES)}")
    devs = Devices(config, owns_world=world is None)
    try:
        if any(getattr(config, d).backend == "sim" for d in wanted) or (
                "arm" in wanted and config.sim.ur_emulator != "none"):
            devs.world = world if world is not None else _make_world(config)
        if "motor" in wanted:
            devs.motor = _open_motor(config, devs)
        if "array" in wanted:
            devs.array = _open_array(config, devs)
        if "arm" in wanted:
            devs.arm = _open_arm(config, devs)
    except BaseException:
        devs.close()
        raise
    return devs
