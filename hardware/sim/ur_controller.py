"""A UR controller emulator: the UR5's simulated peer at the protocol level.

The installed ``ur_rtde`` client (``RTDEControlInterface``, ``RTDEReceiveInterface``)
connects to it as to a real controller: nothing here knows about our driver.

Ports (on one loopback address of its own, 127.0.0.N, so that parallel tests never
collide on UR's fixed ports):

* **30004 RTDE** (protocol version 2): ``V`` protocol version, ``v`` controller version,
  ``O`` output recipe (frequency + names → recipe id + types, ``NOT_FOUND`` for a name the
  controller lacks), ``I`` input recipe (names → id + types, ``IN_USE`` for a register a
  fieldbus adapter or another client holds), ``S``/``P`` start/pause, ``U`` data packages
  both ways (big-endian). Outputs are sent at the recipe's frequency, at most the
  controller's rate (125 Hz CB3, 500 Hz e-Series; a higher one is refused).
* **29999 dashboard**: the welcome line, ``PolyscopeVersion``, ``get serial number``,
  ``is in remote control``, ``stop``, ``play``, ``running``, ``programState``,
  ``robotmode``, ``safetymode``/``safetystatus``, ``unlock protective stop`` (refused
  within 5 s of the stop, as PolyScope does), ``close safety popup``, ``power on``,
  ``brake release``, ``quit``.
* **30003 / 30002 script**: an uploaded program (``def …: … end``) replaces the running one
  and starts after ``start_delay_s``. The ur_rtde control script is recognised and its
  register protocol is run natively: command in ``input_int_register_0``, arguments in
  ``input_double_register_0…``, ready (1) / done (2) in ``output_int_register_0``, the
  async progress word in ``output_int_register_2``, query results in
  ``output_double_register_0…5`` (the register offset the client injects is honoured).
  A new program starts with the *installation's* TCP and payload: ``set_tcp`` lasts only
  while the program runs, as on a real controller.

Robot: UR5 DH kinematics (:mod:`hardware.sim.ur_kinematics`) with ±2π joint limits; an
inverse that fails (out of reach) or a limit stops the program, as the real script's
``get_inverse_kin`` does. ``servoj`` tracking: velocity feed-forward of the streamed
targets plus a proportional term ``gain / (300·lookahead)`` 1/s (*estimate*, 10 1/s at
ur_rtde's defaults), joint speed ≤ 180 °/s, acceleration ≤ 15 rad/s² (*estimate*).
``movel``: a trapezoidal profile along the straight line (speed, acceleration as
given), orientation slerped. Stops (``stopl``, ``servoStop``, program stop)
decelerate the joints at a / 0.4 m rad/s² (*estimate*: a 0.4 m lever).

RTDE watchdog (``rtde_set_watchdog(var, f, "stop")``, UR script manual): the program
stops when no data package updating ``var`` arrived within 1/f s; watchdogs end with the
program.

Faults (:meth:`URControllerCore.inject`): ``protective_stop`` (safety mode 3, program
paused), ``emergency_stop`` (safety mode 7, program stopped), ``program_stop`` (the
pendant's stop button), ``link_drop`` (silent: nothing sent, nothing read, connections
refused — a pulled cable) and ``link_restore``; ``release`` clears a protective or
emergency stop.

:class:`UREmulator` runs it as its own process (ur_rtde's client blocks while holding
the GIL, which would stall an in-process emulator) and shares the flange pose with the
parent so that the simulated world can take the actuator's pose from it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import random
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hardware.sim import ur_kinematics as kin

log = logging.getLogger(__name__)

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, SECONDARY_PORT = 30004, 29999, 30003, 30002
PORTS = (RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, SECONDARY_PORT)

# RTDE message types (UR RTDE guide)
MSG_PROTOCOL_VERSION = ord("V")
MSG_CONTROLLER_VERSION = ord("v")
MSG_TEXT = ord("M")
MSG_DATA = ord("U")
MSG_SETUP_OUTPUTS = ord("O")
MSG_SETUP_INPUTS = ord("I")
MSG_START = ord("S")
MSG_PAUSE = ord("P")

# runtime states, robot modes, safety modes (UR RTDE guide)
RUNTIME_STOPPED, RUNTIME_PLAYING, RUNTIME_PAUSED = 1, 2, 4
ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 7
# safety_status_bits
SSB_NORMAL, SSB_PROTECTIVE, SSB_ROBOT_ESTOP, SSB_ESTOP = 0, 2, 6, 7
# robot_status_bits
RSB_POWER_ON, RSB_PROGRAM_RUNNING = 0, 1

# ur_rtde control-script commands (its script's process_cmd)
CMD_NONE, CMD_MOVEJ, CMD_MOVEL = 0, 1, 3
CMD_SERVOJ, CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_SET_PAYLOAD = 11, 15, 16, 17
CMD_SERVOL, CMD_SET_TCP, CMD_PROTECTIVE_STOP = 24, 29, 31
CMD_STOPL, CMD_STOPJ, CMD_SET_WATCHDOG, CMD_GET_TCP_OFFSET = 33, 34, 35, 40
CMD_GET_ACTUAL_TOOL_FLANGE_POSE = 58
CMD_STOP_SCRIPT = 255
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58}
READY, DONE = 1, 2

JOINT_ACCEL_MAX = 15.0  # rad/s², servoj — estimate
STOP_LEVER_M = 0.4  # m: tool deceleration → joint deceleration — estimate
UNLOCK_PSTOP_AFTER_S = 5.0  # PolyScope refuses to unlock a protective stop sooner
#: s, a program that has just ended still answers the dashboard's stop with "Stopped"
#: (*estimate*: PolyScope tears the program down; range 0-2 s)
STOP_TEARDOWN_S = 1.0

#: RTDE output variables (name → type) as the UR RTDE guide lists them
_V6 = "VECTOR6D"
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE", "target_q": _V6, "target_qd": _V6, "target_qdd": _V6,
    "target_current": _V6, "target_moment": _V6, "actual_q": _V6, "actual_qd": _V6,
    "actual_current": _V6, "joint_control_output": _V6, "actual_TCP_pose": _V6,
    "actual_TCP_speed": _V6, "actual_TCP_force": _V6, "target_TCP_pose": _V6,
    "target_TCP_speed": _V6, "actual_digital_input_bits": "UINT64",
    "joint_temperatures": _V6, "actual_execution_time": "DOUBLE", "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32", "safety_mode": "INT32", "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE", "actual_joint_voltage": _V6,
    "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE", "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE", "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32", "payload": "DOUBLE",
    "payload_cog": "VECTOR3D", "payload_inertia": _V6, "ft_raw_wrench": _V6,
    "script_control_line": "UINT32", "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
}
for _i in range(48):
    OUTPUT_TYPES[f"output_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"output_double_register_{_i}"] = "DOUBLE"
    OUTPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"

#: RTDE input variables (name → type)
INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
}
for _i in range(48):
    INPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    INPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"

_FMT = {"DOUBLE": "d", "INT32": "i", "UINT32": "I", "UINT64": "Q", "UINT8": "B",
        "BOOL": "?", "VECTOR6D": "6d", "VECTOR3D": "3d", "VECTOR6INT32": "6i",
        "VECTOR6UINT32": "6I"}


def recipe_struct(types: list[str]) -> struct.Struct:
    """The big-endian layout of one data package's values for an RTDE recipe."""
    return struct.Struct(">" + "".join(_FMT[t] for t in types))


def pack_message(msg_type: int, payload: bytes = b"") -> bytes:
    """One RTDE message: u16 size (header included), u8 type, payload (big-endian)."""
    return struct.pack(">HB", 3 + len(payload), msg_type) + payload


@dataclass(frozen=True)
class Profile:
    """A controller generation: its control period and the versions it reports."""

    name: str
    period_s: float
    version: tuple[int, int, int, int]
    polyscope: str
    serial: str


PROFILES = {
    "cb3": Profile("cb3", 0.008, (3, 15, 7, 106331), "URSoftware 3.15.7.106331 (Jan 12 2022)",
                   "2018300001"),
    "e-series": Profile("e-series", 0.002, (5, 11, 1, 108318),
                        "URSoftware 5.11.1.108318 (Mar 22 2021)", "20195500001"),
}


@dataclass
class EmulatorConfig:
    """What one emulated controller is (picklable: it crosses into the child process).

    host            : loopback address to serve on (127.0.0.N)
    profile         : "cb3" (125 Hz) or "e-series" (500 Hz)
    initial_q       : joint angles (rad) at power-on (default: the UR5 home pose)
    initial_flange_pose : or a flange pose [x, y, z, rx, ry, rz] (base frame) to solve for
    installation_tcp: the TCP a new program starts with ([0]*6: the flange)
    payload_kg      : the installation's payload (kg) — *estimate* for the magnet holder
    start_delay_s   : upload → program running (s) — *estimate* for PolyScope's compile
    taken_registers : input registers a fieldbus adapter holds (answered ``IN_USE``)
    remote_control  : what ``is in remote control`` answers (e-Series)
    """

    host: str = "127.0.0.2"
    profile: str = "cb3"
    initial_q: tuple[float, ...] = kin.HOME_Q
    initial_flange_pose: tuple[float, ...] | None = None
    installation_tcp: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    payload_kg: float = 1.6
    start_delay_s: float = 0.15
    taken_registers: tuple[str, ...] = ()
    remote_control: bool = True
    ports: dict[str, int] = field(default_factory=lambda: {
        "rtde": RTDE_PORT, "dashboard": DASHBOARD_PORT, "script": SCRIPT_PORT,
        "secondary": SECONDARY_PORT})

    def __post_init__(self):
        if self.profile not in PROFILES:
            raise ValueError(f"profile = {self.profile!r}: allowed {', '.join(PROFILES)}")


# --------------------------------------------------------------------------
# The controller (no sockets): stepped by tick(now)
# --------------------------------------------------------------------------


class _Trapezoid:
    """Normalized trapezoidal profile s(t) ∈ [0, 1] over a length L (m) at v, a."""

    def __init__(self, length: float, v: float, a: float):
        self.L = max(float(length), 1e-9)
        v, a = max(float(v), 1e-6), max(float(a), 1e-6)
        t_acc = v / a
        if a * t_acc * t_acc >= self.L:  # triangular
            t_acc = math.sqrt(self.L / a)
            v = a * t_acc
        self.v, self.a, self.t_acc = v, a, t_acc
        self.t_flat = (self.L - a * t_acc * t_acc) / v
        self.T = 2 * t_acc + self.t_flat

    def s(self, t: float) -> float:
        a, v, ta, tf = self.a, self.v, self.t_acc, self.t_flat
        if t <= 0:
            return 0.0
        if t < ta:
            d = 0.5 * a * t * t
        elif t < ta + tf:
            d = 0.5 * a * ta * ta + v * (t - ta)
        elif t < self.T:
            r = self.T - t
            d = self.L - 0.5 * a * r * r
        else:
            d = self.L
        return min(1.0, d / self.L)


class URControllerCore:
    """The controller's state and its cycle; thread-safe through :attr:`lock`."""

    def __init__(self, config: EmulatorConfig, clock=time.monotonic):
        self.config = config
        self.profile = PROFILES[config.profile]
        self.period = self.profile.period_s
        self.lock = threading.RLock()
        self.clock = clock
        self.t0 = clock()
        self.timestamp = 0.0
        q0 = np.array(config.initial_q, dtype=float)
        if config.initial_flange_pose is not None:
            q = kin.ik(kin.pose_to_T(config.initial_flange_pose), q0)
            if q is None:
                raise ValueError(f"initial_flange_pose {config.initial_flange_pose} is out of "
                                 "the UR5's reach (no inverse kinematics)")
            q0 = q
        self.q = q0
        self.qd = np.zeros(6)
        self.q_target = q0.copy()
        self.installation_tcp = kin.pose_to_T(config.installation_tcp)
        self.tcp = self.installation_tcp.copy()
        self.payload = float(config.payload_kg)
        self.speed_scaling = 1.0
        self.runtime_state = RUNTIME_STOPPED
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.pstop_time = -math.inf
        self.inputs: dict[str, Any] = {n: (0.0 if t == "DOUBLE" else 0)
                                       for n, t in INPUT_TYPES.items() if t in ("DOUBLE", "INT32")}
        self.input_updated: dict[str, float] = {}
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        # the running program
        self.program: str | None = None  # "rtde_control" or "other"
        self.pending_start: float | None = None
        self.reg_off_int = self.reg_off_float = 0
        self.executing_cmd = False
        self.blocking: Any = None  # a motion the script's main loop waits for
        self.motion: Any = None  # what the joints do now
        self.servo: dict | None = None
        self.watchdogs: dict[str, float] = {}
        self.async_wr_count = self.async_op_id = 0
        self.link_down = False
        self.stopped_at = -math.inf
        self.messages: list[tuple[float, str]] = []
        self.stats: dict[str, Any] = {"programs_started": 0, "uploads": 0, "set_tcp": 0,
                      "get_tcp_offset": 0,
                      "watchdog_stops": 0, "program_stops": 0, "ik_failures": 0,
                      "servo_commands": 0, "rtde_connections": 0, "data_packages_in": 0,
                      "last_stop_reason": ""}

    # -- helpers ----------------------------------------------------------------
    def now(self) -> float:
        return self.clock() - self.t0

    def textmsg(self, text: str) -> None:
        self.messages.append((self.timestamp, text))
        del self.messages[:-200]
        log.debug("ur emulator: %s", text)

    def in_int(self, i: int) -> int:
        return int(self.inputs.get(f"input_int_register_{i + self.reg_off_int}", 0))

    def in_double(self, i: int) -> float:
        return float(self.inputs.get(f"input_double_register_{i + self.reg_off_float}", 0.0))

    def in_pose(self, i: int = 0) -> list[float]:
        return [self.in_double(i + k) for k in range(6)]

    def set_out_int(self, i: int, v: int) -> None:
        self.out_int[i + self.reg_off_int] = int(v)

    def set_out_double(self, i: int, v: float) -> None:
        self.out_double[i + self.reg_off_float] = float(v)

    def flange_T(self, q=None) -> np.ndarray:
        return kin.fk(self.q if q is None else q)

    def tcp_T(self, q=None) -> np.ndarray:
        return self.flange_T(q) @ self.tcp

    @property
    def program_running(self) -> bool:
        return self.runtime_state == RUNTIME_PLAYING

    # -- program lifecycle --------------------------------------------------------
    def upload(self, text: str) -> None:
        """A program arrived on the script port: replace the running one."""
        self.stats["uploads"] += 1
        if self.runtime_state != RUNTIME_STOPPED:
            self.stop_program("replaced by a new program")
        if self.safety_mode != SAFETY_NORMAL:
            self.textmsg("program not started: robot not in normal safety mode")
            return
        self.program = "rtde_control" if "signal_ready" in text and "rtde_cmd" in text \
            else "other"
        m_i = re.search(r"reg_offset_int\s*=\s*(\d+)", text)
        m_f = re.search(r"reg_offset_float\s*=\s*(\d+)", text)
        self._pending_offsets = (int(m_i.group(1)) if m_i else 0,
                                 int(m_f.group(1)) if m_f else 0)
        self.pending_start = self.now() + self.config.start_delay_s

    def _start_program(self) -> None:
        self.pending_start = None
        self.reg_off_int, self.reg_off_float = self._pending_offsets
        self.runtime_state = RUNTIME_PLAYING
        self.tcp = self.installation_tcp.copy()  # set_tcp ended with the last program
        self.payload = float(self.config.payload_kg)
        self.executing_cmd = False
        self.blocking = None
        self.servo = None
        self.watchdogs.clear()
        self.stats["programs_started"] += 1
        if self.program == "rtde_control":
            self.textmsg("RTDE Control Script Loaded")
            self._async_progress(-1)
            self.set_out_int(0, READY)

    def stop_program(self, reason: str) -> None:
        if self.runtime_state == RUNTIME_STOPPED and self.pending_start is None:
            return
        self.pending_start = None
        self.runtime_state = RUNTIME_STOPPED
        self.watchdogs.clear()
        self.servo = None
        self.blocking = None
        self.stats["program_stops"] += 1
        self.stats["last_stop_reason"] = reason
        self.stopped_at = self.now()
        self.textmsg(f"program stopped: {reason}")
        self._begin_stop(4.0)

    def _begin_stop(self, dec_m_s2: float) -> None:
        self.motion = ("stop", max(dec_m_s2, 0.1) / STOP_LEVER_M)

    def inject(self, fault: str) -> None:
        if fault == "protective_stop":
            self.safety_mode = SAFETY_PROTECTIVE_STOP
            self.pstop_time = self.now()
            self.qd[:] = 0.0
            self.motion = None
            self.servo = None
            self.blocking = None
            if self.runtime_state == RUNTIME_PLAYING:
                self.runtime_state = RUNTIME_PAUSED
            self.textmsg("protective stop")
        elif fault == "emergency_stop":
            self.safety_mode = SAFETY_ROBOT_EMERGENCY_STOP
            self.qd[:] = 0.0
            self.stop_program("emergency stop")
            self.motion = None
        elif fault == "program_stop":
            self.stop_program("stopped on the teach pendant")
        elif fault == "link_drop":
            self.link_down = True
        elif fault == "link_restore":
            self.link_down = False
        elif fault == "release":
            self.safety_mode = SAFETY_NORMAL
            if self.runtime_state == RUNTIME_PAUSED:
                self.runtime_state = RUNTIME_STOPPED
        else:
            raise ValueError(f"fault = {fault!r}: allowed protective_stop, emergency_stop, "
                             "program_stop, link_drop, link_restore, release")

    def unlock_protective_stop(self) -> str:
        if self.safety_mode != SAFETY_PROTECTIVE_STOP:
            return "Cannot unlock protective stop, safety mode is not protective stop"
        if self.now() - self.pstop_time < UNLOCK_PSTOP_AFTER_S:
            return "Cannot unlock protective stop until 5s after occurrence. Always inspect " \
                   "cause of protective stop before unlocking"
        self.safety_mode = SAFETY_NORMAL
        return "Protective stop releasing"

    # -- inputs ------------------------------------------------------------------
    def apply_inputs(self, names: list[str], values) -> None:
        t = self.now()
        self.stats["data_packages_in"] += 1
        for n, v in zip(names, values, strict=True):
            self.inputs[n] = v
            self.input_updated[n] = t

    # -- the cycle ---------------------------------------------------------------
    def tick(self) -> None:
        """One control period: program start, watchdogs, the script, the joints."""
        dt = self.period
        self.timestamp += dt
        now = self.now()
        if self.pending_start is not None and now >= self.pending_start:
            self._start_program()
        if self.program_running:
            for var, f in list(self.watchdogs.items()):
                last = self.input_updated.get(var, -math.inf)
                if now - last > 1.0 / f:
                    self.stats["watchdog_stops"] += 1
                    self.stop_program(f"RTDE watchdog: {var} not updated for "
                                      f"{1000 * (now - max(last, 0)):.0f} ms (min {f:g} Hz)")
                    break
        if self.program_running and self.program == "rtde_control":
            self._script_step()
        self._move(dt)

    def _script_step(self) -> None:
        if self.blocking is not None:
            done = self.blocking()
            if done:
                self.blocking = None
                self.set_out_int(0, DONE)
            return
        cmd = self.in_int(0)
        if cmd in REALTIME_CMDS:
            self._process(cmd)
            if self.program_running:
                self.set_out_int(0, READY)
        elif cmd == CMD_NONE:
            self.executing_cmd = False
            self.set_out_int(0, READY)
        elif not self.executing_cmd:
            self.executing_cmd = True
            keep = self._process(cmd)
            if keep and self.blocking is None and self.program_running:
                self.set_out_int(0, DONE)

    def _async_progress(self, value: int) -> None:
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.set_out_int(2, reg)

    def _process(self, cmd: int) -> bool:
        """The control script's process_cmd; False ends the program (stop script)."""
        if cmd == CMD_SERVOL:
            self.stats["servo_commands"] += 1
            T = kin.pose_to_T(self.in_pose(0))
            seed = self.servo["q"] if self.servo else self.q
            q = kin.ik(T @ np.linalg.inv(self.tcp), seed)
            if q is None:
                self.stats["ik_failures"] += 1
                self.stop_program(f"get_inverse_kin failed for servol target {self.in_pose(0)}")
                return False
            self._set_servo(q, self.in_double(8), self.in_double(9), self.in_double(10))
        elif cmd == CMD_SERVOJ:
            self.stats["servo_commands"] += 1
            q = np.array([self.in_double(k) for k in range(6)])
            if np.any(np.abs(q) > kin.JOINT_LIMIT_RAD):
                self.stop_program("servoj target beyond the joint limits")
                return False
            self._set_servo(q, self.in_double(8), self.in_double(9), self.in_double(10))
        elif cmd in (CMD_MOVEL, CMD_MOVEJ):
            target = self.in_pose(0)
            v, a, asyn = self.in_double(6), self.in_double(7), self.in_int(1)
            self.servo = None
            mv = self._linear_move(target, v, a) if cmd == CMD_MOVEL else \
                self._joint_move(np.array(target), v, a)
            if mv is None:
                return False
            if asyn == 1:
                self._async_progress(0)
                self.motion = ("path", mv, True)
            else:
                self.motion = ("path", mv, False)
                self.blocking = lambda: self.motion is None or self.motion[0] != "path"
        elif cmd in (CMD_SERVO_STOP, CMD_SPEED_STOP, CMD_STOPL, CMD_STOPJ):
            self.servo = None
            if self.motion is not None and self.motion[0] == "path" and self.motion[2]:
                self._async_progress(-1)
            self._begin_stop(self.in_double(0))
            if not (cmd in (CMD_STOPL, CMD_STOPJ) and self.in_int(1) == 1):
                self.blocking = lambda: self.motion is None
        elif cmd == CMD_SET_TCP:
            self.stats["set_tcp"] += 1
            self.tcp = kin.pose_to_T(self.in_pose(0))
            self.textmsg("set_tcp done")
        elif cmd == CMD_GET_TCP_OFFSET:
            self.stats["get_tcp_offset"] += 1
            for k, v in enumerate(kin.T_to_pose(self.tcp)):
                self.set_out_double(k, v)
        elif cmd == CMD_GET_ACTUAL_TOOL_FLANGE_POSE:
            for k, v in enumerate(kin.T_to_pose(self.flange_T())):
                self.set_out_double(k, v)
        elif cmd == CMD_SET_WATCHDOG:
            f = self.in_double(0)
            if f > 0:
                self.watchdogs[f"input_int_register_{self.reg_off_int}"] = f
            self.textmsg(f"set_watchdog {f:g} Hz")
        elif cmd == CMD_SET_PAYLOAD:
            self.payload = self.in_double(0)
        elif cmd == CMD_PROTECTIVE_STOP:
            self.inject("protective_stop")
            return False
        elif cmd == CMD_STOP_SCRIPT:
            self.stop_program("stop script command")
            return False
        else:
            self.textmsg(f"command {cmd} is not emulated (ignored)")
        return True

    def _set_servo(self, q: np.ndarray, t: float, lookahead: float, gain: float) -> None:
        now = self.now()
        s = self.servo
        t = max(float(t), self.period)
        v = np.zeros(6) if s is None else (q - s["q"]) / max(now - s["t_recv"], t * 0.5)
        if s is None and self.motion is not None and self.motion[0] == "path":
            if self.motion[2]:
                self._async_progress(-1)
        self.servo = {"q": q, "v": v, "t_recv": now, "t": t,
                      "k": max(gain, 1.0) / (300.0 * max(lookahead, 0.03))}
        self.motion = ("servo",)

    def _linear_move(self, pose, v: float, a: float):
        T0, T1 = self.tcp_T(), kin.pose_to_T(pose)
        dp = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
        ang = float((rots[0].inv() * rots[1]).magnitude())
        prof = _Trapezoid(max(dp, ang * 0.05), v, a)
        slerp = Slerp([0.0, 1.0], rots)
        inv_tcp = np.linalg.inv(self.tcp)
        state: dict[str, Any] = {"t": 0.0, "q": self.q.copy()}
        q_end = kin.ik(T1 @ inv_tcp, self.q)
        if q_end is None:
            self.stats["ik_failures"] += 1
            self.stop_program(f"get_inverse_kin failed for movel target {list(pose)}")
            return None

        def step(dt: float):
            state["t"] += dt
            s = prof.s(state["t"])
            T = np.eye(4)
            T[:3, :3] = slerp([s]).as_matrix()[0]
            T[:3, 3] = T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3])
            q = kin.ik(T @ inv_tcp, state["q"])
            if q is None:
                return None
            state["q"] = q
            return q, state["t"] >= prof.T

        return step

    def _joint_move(self, q1: np.ndarray, v: float, a: float):
        q0 = self.q.copy()
        if np.any(np.abs(q1) > kin.JOINT_LIMIT_RAD):
            self.stop_program("movej target beyond the joint limits")
            return None
        prof = _Trapezoid(float(np.abs(q1 - q0).max()), v, a)
        state: dict[str, Any] = {"t": 0.0}

        def step(dt: float):
            state["t"] += dt
            return q0 + prof.s(state["t"]) * (q1 - q0), state["t"] >= prof.T

        return step

    def _move(self, dt: float) -> None:
        m = self.motion
        q_prev = self.q.copy()
        if m is None:
            self.qd[:] = 0.0
            return
        if m[0] == "servo" and self.servo is not None and self.program_running:
            s = self.servo
            age = min(self.now() - s["t_recv"], s["t"])
            q_ref = s["q"] + s["v"] * age
            qd_cmd = s["v"] + s["k"] * (q_ref - self.q)
            dv = np.clip(qd_cmd - self.qd, -JOINT_ACCEL_MAX * dt, JOINT_ACCEL_MAX * dt)
            self.qd = np.clip(self.qd + dv, -kin.JOINT_SPEED_MAX_RAD_S, kin.JOINT_SPEED_MAX_RAD_S)
            self.q = self.q + self.qd * dt
        elif m[0] == "path" and self.program_running:
            out = m[1](dt)
            if out is None:
                self.stats["ik_failures"] += 1
                self.stop_program("get_inverse_kin failed along the movel path")
                return
            q, done = out
            self.qd = (q - self.q) / dt
            self.q = q
            if done:
                self.qd[:] = 0.0
                if m[2]:
                    self._async_progress(-1)
                self.motion = None
        elif m[0] == "stop" or not self.program_running:
            dec = m[1] if m[0] == "stop" else 4.0 / STOP_LEVER_M
            sp = np.abs(self.qd)
            new = np.maximum(sp - dec * dt, 0.0)
            self.qd = np.sign(self.qd) * new
            self.q = self.q + self.qd * dt
            if not np.any(new > 0):
                self.motion = None
        else:
            self.motion = None
        if np.any(np.abs(self.q) > kin.JOINT_LIMIT_RAD):
            self.q = q_prev
            self.qd[:] = 0.0
            self.motion = None
            self.stop_program("joint position limit")

    # -- outputs ------------------------------------------------------------------
    def value(self, name: str):
        """The current value of an RTDE output variable."""
        if name == "timestamp":
            return self.timestamp
        if name in ("actual_q", "target_q"):
            return tuple(self.q)
        if name in ("actual_qd", "target_qd"):
            return tuple(self.qd)
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return tuple(kin.T_to_pose(self.tcp_T()))
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            J, _ = kin.jacobian(self.q, self.tcp)
            return tuple(J @ self.qd)
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_mode":
            return self.robot_mode
        if name in ("safety_mode", "safety_status"):
            return self.safety_mode
        if name == "safety_status_bits":
            bits = 0
            if self.safety_mode == SAFETY_NORMAL:
                bits |= 1 << SSB_NORMAL
            if self.safety_mode == SAFETY_PROTECTIVE_STOP:
                bits |= 1 << SSB_PROTECTIVE
            if self.safety_mode == SAFETY_ROBOT_EMERGENCY_STOP:
                bits |= (1 << SSB_ROBOT_ESTOP) | (1 << SSB_ESTOP)
            return bits
        if name == "robot_status_bits":
            return (1 << RSB_POWER_ON) | ((1 << RSB_PROGRAM_RUNNING)
                                          if self.program_running else 0)
        if name in ("speed_scaling", "target_speed_fraction"):
            return self.speed_scaling
        if name == "payload":
            return self.payload
        if name == "joint_mode":
            return (253,) * 6  # JOINT_RUNNING_MODE
        if name == "joint_temperatures":
            return (32.0,) * 6
        if name == "actual_main_voltage":
            return 48.0
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name.startswith(("input_int_register_", "input_double_register_")):
            return self.inputs.get(name, 0)
        t = OUTPUT_TYPES[name]
        n = {"VECTOR6D": 6, "VECTOR3D": 3, "VECTOR6INT32": 6}.get(t)
        return (0,) * n if n else 0


# --------------------------------------------------------------------------
# The servers (sockets and threads around the core)
# --------------------------------------------------------------------------


class _RtdeSession:
    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.outputs: list[str] = []
        self.out_struct: struct.Struct | None = None
        self.out_recipe_id = 0
        self.out_period = 0.0
        self.next_send = 0.0
        self.started = False
        self.inputs: dict[int, tuple[list[str], struct.Struct]] = {}
        self.next_input_id = 1  # input recipe ids count from 1 on each connection
        self.send_lock = threading.Lock()


class URControllerServer:
    """The core behind RTDE, dashboard and script sockets, cycled by its own thread."""

    def __init__(self, config: EmulatorConfig, shared=None):
        self.config = config
        self.core = URControllerCore(config)
        self.shared = shared
        self._stop = threading.Event()
        self._listeners: dict[str, socket.socket] = {}
        self._clients: set[socket.socket] = set()
        self._sessions: list[_RtdeSession] = []
        self._register_owner: dict[str, _RtdeSession] = {}
        self._threads: list[threading.Thread] = []

    # -- lifecycle -----------------------------------------------------------------
    def start(self) -> None:
        self._listen()
        with self.core.lock:
            self._publish()  # the power-on pose is published before anyone is told "ready"
        t = threading.Thread(target=self._cycle, name="ur-emulator-cycle", daemon=True)
        t.start()
        self._threads.append(t)

    def _listen(self) -> None:
        for kind, port in self.config.ports.items():
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((self.config.host, port))
            s.listen(8)
            self._listeners[kind] = s
            t = threading.Thread(target=self._accept, args=(kind, s), daemon=True,
                                 name=f"ur-emulator-{kind}")
            t.start()

    def _close_listeners(self) -> None:
        for s in self._listeners.values():
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
        self._listeners.clear()

    def _close_clients(self) -> None:
        for c in list(self._clients):
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.close()
        self._clients.clear()
        with self.core.lock:
            self._sessions.clear()
            self._register_owner.clear()

    def stop(self) -> None:
        self._stop.set()
        self._close_listeners()
        self._close_clients()

    def inject(self, fault: str) -> None:
        with self.core.lock:
            was_down = self.core.link_down
            self.core.inject(fault)
        if fault == "link_drop" and not was_down:
            self._close_listeners()
        elif fault == "link_restore" and was_down:
            self._close_clients()  # the old connections did not survive the outage
            self._listen()

    # -- the cycle -----------------------------------------------------------------
    def _cycle(self) -> None:
        period = self.core.period
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.25:
                nxt = time.monotonic()  # fell far behind (a loaded machine): do not burst
            out: list[tuple[_RtdeSession, bytes]] = []
            with self.core.lock:
                try:
                    self.core.tick()
                except Exception as e:  # noqa: BLE001 - a fault of the emulated program
                    log.exception("ur emulator tick")
                    self.core.stop_program(f"emulator error: {e}")
                now = self.core.now()
                if not self.core.link_down:
                    for s in self._sessions:
                        if s.started and s.out_struct is not None and now >= s.next_send:
                            s.next_send = max(s.next_send + s.out_period, now - s.out_period)
                            vals: list[Any] = []
                            for n in s.outputs:
                                v = self.core.value(n)
                                vals.extend(v if isinstance(v, tuple) else (v,))
                            out.append((s, pack_message(
                                MSG_DATA, bytes([s.out_recipe_id]) + s.out_struct.pack(*vals))))
                self._publish()
            for s, data in out:
                try:
                    with s.send_lock:
                        s.sock.sendall(data)
                except OSError:
                    s.started = False

    def _publish(self) -> None:
        if self.shared is None:
            return
        c = self.core
        T_flange = c.flange_T()
        vals = [c.timestamp, *kin.T_to_pose(T_flange), *kin.T_to_pose(c.tcp),
                float(c.runtime_state), float(c.safety_mode),
                *kin.T_to_pose(T_flange @ c.tcp)]
        with self.shared.get_lock():
            self.shared[0] += 1.0
            self.shared[1:1 + len(vals)] = vals

    # -- sockets -------------------------------------------------------------------
    def _accept(self, kind: str, lsock: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                c, _ = lsock.accept()
            except OSError:
                return
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients.add(c)
            target = {"rtde": self._serve_rtde, "dashboard": self._serve_dashboard}.get(
                kind, self._serve_script)
            threading.Thread(target=self._guard, args=(target, c), daemon=True,
                             name=f"ur-emulator-{kind}-client").start()

    def _guard(self, target, c: socket.socket) -> None:
        try:
            target(c)
        except OSError as e:
            log.debug("ur emulator: client closed (%s)", e)
        except Exception:  # noqa: BLE001 - a client's garbage must not end the emulator
            log.exception("ur emulator: client handler")
        finally:
            self._clients.discard(c)
            with contextlib.suppress(OSError):
                c.close()

    @staticmethod
    def _read_exact(c: socket.socket, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = c.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    def _serve_rtde(self, c: socket.socket) -> None:
        sess = _RtdeSession(c)
        with self.core.lock:
            self._sessions.append(sess)
            self.core.stats["rtde_connections"] += 1
        try:
            while not self._stop.is_set():
                size, mtype = struct.unpack(">HB", self._read_exact(c, 3))
                payload = self._read_exact(c, size - 3) if size > 3 else b""
                if self.core.link_down:
                    continue  # a pulled cable: nothing reaches the controller
                reply = self._rtde_message(sess, mtype, payload)
                if reply is not None:
                    with sess.send_lock:
                        c.sendall(reply)
        finally:
            with self.core.lock:
                if sess in self._sessions:
                    self._sessions.remove(sess)
                for k in [k for k, v in self._register_owner.items() if v is sess]:
                    del self._register_owner[k]

    def _rtde_message(self, sess: _RtdeSession, mtype: int, payload: bytes) -> bytes | None:
        core = self.core
        if mtype == MSG_PROTOCOL_VERSION:
            (ver,) = struct.unpack(">H", payload[:2])
            return pack_message(mtype, bytes([1 if ver in (1, 2) else 0]))
        if mtype == MSG_CONTROLLER_VERSION:
            return pack_message(mtype, struct.pack(">IIII", *core.profile.version))
        if mtype == MSG_SETUP_OUTPUTS:
            (freq,) = struct.unpack(">d", payload[:8])
            names = [n for n in payload[8:].decode("ascii", "replace").split(",") if n]
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            max_f = 1.0 / core.period
            if not 0 < freq <= max_f + 1e-9:
                core.textmsg(f"RTDE output frequency {freq:g} Hz refused (1…{max_f:g} Hz)")
                return pack_message(mtype, bytes([0]) + b"NOT_FOUND")
            rid = 0
            if "NOT_FOUND" not in types:
                rid = 1  # one output recipe per connection (protocol v2)
                with core.lock:
                    sess.outputs, sess.out_struct = names, recipe_struct(types)
                    sess.out_recipe_id, sess.out_period = rid, 1.0 / freq
            return pack_message(mtype, bytes([rid]) + ",".join(types).encode())
        if mtype == MSG_SETUP_INPUTS:
            names = [n for n in payload.decode("ascii", "replace").split(",") if n]
            types = []
            with core.lock:
                for n in names:
                    owner = self._register_owner.get(n)
                    if n in self.config.taken_registers or (owner is not None and owner is not sess
                                                            and owner in self._sessions):
                        types.append("IN_USE")
                    else:
                        types.append(INPUT_TYPES.get(n, "NOT_FOUND"))
                rid = 0
                if not any(t in ("IN_USE", "NOT_FOUND") for t in types):
                    rid = sess.next_input_id
                    sess.next_input_id += 1
                    sess.inputs[rid] = (names, recipe_struct(types))
                    for n in names:
                        self._register_owner[n] = sess
            return pack_message(mtype, bytes([rid]) + ",".join(types).encode())
        if mtype == MSG_START:
            with core.lock:
                sess.started = sess.out_struct is not None or bool(sess.inputs)
                sess.next_send = core.now()
            return pack_message(mtype, bytes([1]))
        if mtype == MSG_PAUSE:
            sess.started = False
            return pack_message(mtype, bytes([1]))
        if mtype == MSG_DATA:
            rid = payload[0]
            rec = sess.inputs.get(rid)
            if rec is None:
                return None
            names, st = rec
            if len(payload) - 1 < st.size:
                return None
            vals = st.unpack(payload[1:1 + st.size])
            with core.lock:
                core.apply_inputs(names, vals)
            return None
        return None

    def _serve_dashboard(self, c: socket.socket) -> None:
        c.sendall(b"Connected: Universal Robots Dashboard Server\n")
        f = c.makefile("rb")
        for raw in f:
            if self.core.link_down:
                continue
            line = raw.decode("utf-8", "replace").strip()
            reply = self._dashboard(line)
            c.sendall((reply + "\n").encode())
            if line == "quit":
                return

    def _dashboard(self, line: str) -> str:
        core = self.core
        cmd = line.lower()
        with core.lock:
            if cmd == "polyscopeversion":
                return core.profile.polyscope
            if cmd == "get serial number":
                return core.profile.serial
            if cmd == "is in remote control":
                return "true" if self.config.remote_control else "false"
            if cmd == "stop":
                # a program that ended within the last second is still being torn down by
                # PolyScope (*estimate*): ur_rtde's reuploadScript sends stop right after
                # its stop-script command and expects "Stopped"
                if core.runtime_state == RUNTIME_STOPPED and \
                        core.now() - core.stopped_at > STOP_TEARDOWN_S:
                    return "Failed to execute: stop"
                core.stop_program("dashboard stop")
                return "Stopped"
            if cmd == "play":
                return "Failed to execute: play"
            if cmd == "pause":
                return "Failed to execute: pause"
            if cmd == "running":
                return f"Program running: {str(core.program_running).lower()}"
            if cmd == "programstate":
                st = {RUNTIME_PLAYING: "PLAYING", RUNTIME_PAUSED: "PAUSED"}.get(
                    core.runtime_state, "STOPPED")
                return f"{st} {'rtde_control' if core.program else '<unnamed>'}"
            if cmd == "robotmode":
                return {ROBOT_MODE_RUNNING: "Robotmode: RUNNING", ROBOT_MODE_IDLE:
                        "Robotmode: IDLE"}.get(core.robot_mode, "Robotmode: POWER_OFF")
            if cmd in ("safetymode", "safetystatus"):
                name = {SAFETY_NORMAL: "NORMAL", SAFETY_PROTECTIVE_STOP: "PROTECTIVE_STOP",
                        SAFETY_ROBOT_EMERGENCY_STOP: "ROBOT_EMERGENCY_STOP"}[core.safety_mode]
                return f"{'Safetymode' if cmd == 'safetymode' else 'Safetystatus'}: {name}"
            if cmd == "unlock protective stop":
                return core.unlock_protective_stop()
            if cmd == "close safety popup":
                return "closing safety popup"
            if cmd == "close popup":
                return "closing popup"
            if cmd == "power on":
                return "Powering on"
            if cmd == "brake release":
                return "Brake releasing"
            if cmd == "quit":
                return "Disconnected"
            if cmd.startswith("addtolog"):
                return "Added log message"
        return f"could not understand: '{line}'"

    def _serve_script(self, c: socket.socket) -> None:
        buf = b""
        c.settimeout(0.05)
        while not self._stop.is_set():
            try:
                chunk = c.recv(65536)
            except TimeoutError:
                chunk = None
            if chunk:
                buf += chunk
            text = buf.decode("utf-8", "replace")
            # a program is complete when its first line's def has its closing end
            m = re.match(r"\s*(def|sec)\s+\w+\(\)\s*:", text)
            complete = m is not None and re.search(r"\nend\s*\n?\s*$", text) is not None
            if complete or (chunk == b"" and text.strip()):
                if not self.core.link_down and m is not None:
                    with self.core.lock:
                        self.core.upload(text)
                buf = b""
            if chunk == b"":
                return


def _serve_forever(config: EmulatorConfig, conn, shared) -> None:
    """The child process: serve until the parent says stop or goes away."""
    logging.basicConfig(level=logging.WARNING)
    server = URControllerServer(config, shared)
    try:
        server.start()
    except OSError as e:
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", os.getpid()))
    parent = os.getppid()
    try:
        while True:
            if conn.poll(0.2):
                try:
                    req = conn.recv()
                except EOFError:
                    break
                op = req[0]
                if op == "shutdown":
                    conn.send(("ok", None))
                    break
                try:
                    if op == "inject":
                        server.inject(req[1])
                        conn.send(("ok", None))
                    elif op == "stats":
                        with server.core.lock:
                            st = dict(server.core.stats)
                            st.update(runtime_state=server.core.runtime_state,
                                      safety_mode=server.core.safety_mode,
                                      tcp=kin.T_to_pose(server.core.tcp),
                                      q=[float(v) for v in server.core.q],
                                      watchdogs=dict(server.core.watchdogs),
                                      messages=[m for _, m in server.core.messages[-20:]])
                        conn.send(("ok", st))
                    elif op == "set":
                        with server.core.lock:
                            setattr(server.core, req[1], req[2])
                        conn.send(("ok", None))
                    else:
                        conn.send(("error", f"unknown request {op!r}"))
                except Exception as e:  # noqa: BLE001 - report, keep serving
                    conn.send(("error", f"{type(e).__name__}: {e}"))
            if os.getppid() != parent:
                break
    finally:
        server.stop()


# --------------------------------------------------------------------------
# The parent's handle
# --------------------------------------------------------------------------


def loopback_host_free(host: str, ports=PORTS) -> bool:
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind((host, port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def free_loopback_host(rng: random.Random | None = None) -> str:
    """A loopback address 127.0.0.N (N in 2…254) whose UR ports are free."""
    rng = rng or random.Random()
    for _ in range(200):
        host = f"127.0.0.{rng.randint(2, 254)}"
        if loopback_host_free(host):
            return host
    raise RuntimeError("no free loopback address 127.0.0.2…254 for the UR emulator")


#: layout of the shared pose array
SHARED_FIELDS = ("seq", "timestamp", "flange_pose", "tcp_pose", "runtime_state", "safety_mode")
_SHARED_LEN = 1 + 1 + 6 + 6 + 1 + 1 + 6


class UREmulator:
    """The emulator as its own process; a context manager. Stop it with :meth:`stop`."""

    def __init__(self, config: EmulatorConfig | None = None, **kw):
        self.config = config or EmulatorConfig(**kw)
        if not self.config.host.startswith("127."):
            raise ValueError(f"host = {self.config.host!r}: the emulator serves only on a "
                             "loopback address (127.0.0.N)")
        ctx = mp.get_context("spawn")
        self._shared = ctx.Array("d", _SHARED_LEN)
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve_forever, args=(self.config, child, self._shared),
                                 name=f"ur-emulator-{self.config.host}", daemon=True)
        self._child_conn = child
        self._lock = threading.Lock()
        self.pid: int | None = None

    @property
    def host(self) -> str:
        return self.config.host

    def start(self, timeout: float = 60.0) -> UREmulator:
        self._proc.start()
        self._child_conn.close()
        if not self._conn.poll(timeout):
            self.stop()
            raise RuntimeError(f"UR emulator on {self.host} did not start within {timeout} s")
        try:
            kind, val = self._conn.recv()
        except EOFError:
            kind, val = "error", ("the emulator process ended at start (a script that starts "
                                  "it needs an `if __name__ == \"__main__\":` guard: the "
                                  "process is spawned)")
        if kind != "ready":
            self.stop()
            raise RuntimeError(f"UR emulator on {self.host} failed to start: {val}")
        self.pid = val
        return self

    def _request(self, *req, timeout: float = 10.0):
        with self._lock:
            self._conn.send(req)
            if not self._conn.poll(timeout):
                raise RuntimeError(f"UR emulator on {self.host}: no answer to {req[0]!r}")
            kind, val = self._conn.recv()
        if kind != "ok":
            raise RuntimeError(f"UR emulator on {self.host}: {val}")
        return val

    def inject(self, fault: str) -> None:
        """protective_stop, emergency_stop, program_stop, link_drop, link_restore, release."""
        self._request("inject", fault)

    def stats(self) -> dict:
        return self._request("stats")

    def set_speed_scaling(self, value: float) -> None:
        self._request("set", "speed_scaling", float(value))

    def shared(self) -> dict:
        """The latest published state: seq, timestamp (s), flange_pose and tcp_pose (base
        frame, UR pose), tcp_offset (the TCP in the flange frame, as ``get_tcp_offset``),
        runtime_state, safety_mode."""
        with self._shared.get_lock():
            v = list(self._shared[:])
        return {"seq": v[0], "timestamp": v[1], "flange_pose": v[2:8], "tcp_offset": v[8:14],
                "runtime_state": int(v[14]), "safety_mode": int(v[15]), "tcp_pose": v[16:22]}

    def alive(self) -> bool:
        return self._proc.is_alive()

    def stop(self) -> None:
        if self._proc.is_alive():
            with contextlib.suppress(Exception):
                self._request("shutdown", timeout=5.0)
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.terminate()  # its own PID, never by name
                self._proc.join(5.0)
        with contextlib.suppress(Exception):
            self._conn.close()

    def __enter__(self) -> UREmulator:
        return self.start() if self.pid is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
