"""GYEMS / MyActuator RMD servo (RMD-L-90) over CAN, protocol V1.6x/V2 (contract 5).

Frames are standard 11-bit data frames, DLC 8, little-endian, at 1 Mbit/s.
Requests go to ``0x140 + motor_id``; the motor answers from the same id (V1/V2
drivers). Newer V3 drivers answer from ``0x240 + motor_id``; both are accepted.
Byte 0 of every frame is the command; a reply carries the command byte of its
request, which is how replies are matched (frames for other ids or commands are
skipped).

========  =====================================  ==================================
command   request bytes 1–7                      reply
========  =====================================  ==================================
0x80      motor off                              echo
0x81      motor stop (hold, speed → 0)           echo
0x88      motor run (resume after stop)          echo
0x90      read encoder                           2–3 encoder, 4–5 raw, 6–7 offset (u16)
0x92      read multi-turn angle                  1–7 int56, 0.01 °/LSB
0x94      read single-turn angle                 6–7 u16, 0.01 °/LSB (0…35999)
0x9A      read status 1 + error flags            1 temp int8 °C, 3–4 voltage u16
                                                 0.1 V/LSB, 7 error bits
0x9B      clear error flags                      as 0x9A
0x9C      read status 2                          1 temp int8 °C, 2–3 iq int16,
                                                 4–5 speed int16 dps, 6–7 encoder u16
0xA1      torque loop: 4–5 iq int16              as 0x9C
0xA2      speed loop: 4–7 int32 0.01 dps/LSB     as 0x9C
0xA3      multi-turn position: 4–7 int32 0.01 °  as 0x9C
0xA4      as 0xA3 + 2–3 u16 max speed 1 dps/LSB  as 0x9C
0xA5      single-turn: 1 direction, 4–5 u16 0.01°  as 0x9C
0xA6      as 0xA5 + 2–3 u16 max speed 1 dps/LSB  as 0x9C
========  =====================================  ==================================

Error bits (0x9A byte 7): 0x01 low voltage, 0x08 over-temperature. iq is raw
(−2048…2048 ↔ −33…33 A on the RMD-L-90). Single-turn direction byte: 0x00
clockwise, 0x01 counter-clockwise.

The pure codec functions (``encode_*`` / ``decode_*``) are shared with the
simulated peer :class:`hardware.sim.SimRmdMotor`, which answers the same frames.
"""

from __future__ import annotations

import math
import operator
import struct
import threading
import time
from dataclasses import dataclass

from core.devices import (
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
    Motor,
    MotorReply,
    MotorStatus,
)

REQUEST_BASE_ID = 0x140
REPLY_BASE_ID_V3 = 0x240
BITRATE = 1_000_000

CMD_OFF = 0x80
CMD_STOP = 0x81
CMD_RUN = 0x88
CMD_READ_ENCODER = 0x90
CMD_READ_MULTI_TURN = 0x92
CMD_READ_SINGLE_TURN = 0x94
CMD_READ_STATUS1 = 0x9A
CMD_CLEAR_ERRORS = 0x9B
CMD_READ_STATUS2 = 0x9C
CMD_TORQUE = 0xA1
CMD_SPEED = 0xA2
CMD_POSITION_MULTI = 0xA3
CMD_POSITION_MULTI_SPEED = 0xA4
CMD_POSITION_SINGLE = 0xA5
CMD_POSITION_SINGLE_SPEED = 0xA6

COMMAND_NAMES = {
    CMD_OFF: "motor off (0x80)",
    CMD_STOP: "motor stop (0x81)",
    CMD_RUN: "motor run (0x88)",
    CMD_READ_ENCODER: "read encoder (0x90)",
    CMD_READ_MULTI_TURN: "read multi-turn angle (0x92)",
    CMD_READ_SINGLE_TURN: "read single-turn angle (0x94)",
    CMD_READ_STATUS1: "read status 1 (0x9A)",
    CMD_CLEAR_ERRORS: "clear errors (0x9B)",
    CMD_READ_STATUS2: "read status 2 (0x9C)",
    CMD_TORQUE: "torque control (0xA1)",
    CMD_SPEED: "speed control (0xA2)",
    CMD_POSITION_MULTI: "multi-turn position (0xA3)",
    CMD_POSITION_MULTI_SPEED: "multi-turn position with speed limit (0xA4)",
    CMD_POSITION_SINGLE: "single-turn position (0xA5)",
    CMD_POSITION_SINGLE_SPEED: "single-turn position with speed limit (0xA6)",
}

ERROR_LOW_VOLTAGE = 0x01
ERROR_OVER_TEMPERATURE = 0x08
ERROR_BITS = {ERROR_LOW_VOLTAGE: "low_voltage", ERROR_OVER_TEMPERATURE: "over_temperature"}

DIR_CW = 0x00
DIR_CCW = 0x01

_I32 = (-(2**31), 2**31 - 1)
_I16 = (-(2**15), 2**15 - 1)
_U16 = (0, 2**16 - 1)
IQ_LIMIT = 2048  # raw, ↔ 33 A


# --------------------------------------------------------------------------
# Codec (pure; shared by the driver and the simulated motor)
# --------------------------------------------------------------------------


def _check_range(name: str, value: int, lo: int, hi: int, unit_note: str) -> int:
    if not lo <= value <= hi:
        raise ValueError(f"{name} = {value} out of range [{lo}, {hi}] {unit_note}")
    return value


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value}")
    return v


def frame(cmd: int, payload: bytes = b"") -> bytes:
    """An 8-byte frame: command byte + ``payload`` (7 bytes max), zero-padded."""
    if len(payload) > 7:
        raise ValueError(f"payload must be <= 7 bytes, got {len(payload)}")
    return bytes([cmd]) + payload + bytes(7 - len(payload))


def encode_simple(cmd: int) -> bytes:
    """Requests without arguments (0x80, 0x81, 0x88, 0x90, 0x92, 0x94, 0x9A–0x9C)."""
    return frame(cmd)


def encode_speed(dps: float) -> bytes:
    """0xA2 speed loop; ``dps`` at 0.01 dps/LSB in bytes 4–7 (int32)."""
    raw = round(_finite("speed (dps)", dps) * 100.0)
    _check_range("speed", raw, *_I32, "(0.01 dps/LSB, int32)")
    return frame(CMD_SPEED, bytes(3) + struct.pack("<i", raw))


def encode_torque(iq: int) -> bytes:
    """0xA1 torque loop; raw iq (−2048…2048) in bytes 4–5 (int16)."""
    iq = int(iq)
    _check_range("iq", iq, -IQ_LIMIT, IQ_LIMIT, "(raw, ±2048 ↔ ±33 A)")
    return frame(CMD_TORQUE, bytes(3) + struct.pack("<h", iq) + bytes(2))


def encode_position(deg: float, max_speed_dps: float | None = None) -> bytes:
    """0xA3 (no speed limit) or 0xA4 (bytes 2–3 u16 max speed, 1 dps/LSB); angle int32 0.01°."""
    raw = round(_finite("angle (deg)", deg) * 100.0)
    _check_range("angle", raw, *_I32, "(0.01 °/LSB, int32)")
    if max_speed_dps is None:
        return frame(CMD_POSITION_MULTI, bytes(3) + struct.pack("<i", raw))
    spd = round(abs(_finite("max speed (dps)", max_speed_dps)))
    _check_range("max speed", spd, *_U16, "(1 dps/LSB, uint16)")
    return frame(CMD_POSITION_MULTI_SPEED, b"\x00" + struct.pack("<Hi", spd, raw))


def encode_single_turn(deg: float, direction: int, max_speed_dps: float | None = None) -> bytes:
    """0xA5 / 0xA6: single-turn target 0…359.99° (u16 0.01°), direction 0 CW / 1 CCW."""
    if direction not in (DIR_CW, DIR_CCW):
        raise ValueError(f"direction must be 0 (CW) or 1 (CCW), got {direction}")
    raw = round(_finite("angle (deg)", deg) % 360.0 * 100.0) % 36000
    if max_speed_dps is None:
        return frame(CMD_POSITION_SINGLE, struct.pack("<BxxH", direction, raw))
    spd = round(abs(_finite("max speed (dps)", max_speed_dps)))
    _check_range("max speed", spd, *_U16, "(1 dps/LSB, uint16)")
    return frame(CMD_POSITION_SINGLE_SPEED, struct.pack("<BHH", direction, spd, raw))


def decode_int56(data: bytes) -> int:
    """Signed 56-bit little-endian integer in bytes 1–7."""
    return int.from_bytes(bytes(data[1:8]), "little", signed=True)


def encode_int56(cmd: int, value: int) -> bytes:
    return bytes([cmd]) + int(value).to_bytes(7, "little", signed=True)


#: Reply of 0x9C and of the control commands 0xA1–0xA6 (temperature °C, iq raw, speed
#: dps, encoder raw): the device contract's MotorReply
Status2 = MotorReply


def decode_status2(data: bytes) -> Status2:
    t, iq, spd, enc = struct.unpack_from("<bhhH", bytes(data), 1)
    return Status2(t, iq, spd, enc)


def encode_status2(cmd: int, temperature: int, iq: int, speed: int, encoder: int) -> bytes:
    return bytes([cmd]) + struct.pack(
        "<bhhH",
        max(-128, min(127, int(temperature))),
        max(-IQ_LIMIT, min(IQ_LIMIT, int(iq))),
        max(_I16[0], min(_I16[1], int(speed))),
        int(encoder) & 0xFFFF,
    )


@dataclass(frozen=True)
class Status1:
    """Reply of 0x9A / 0x9B."""

    temperature: int  # °C
    voltage: float  # V
    error_bits: int

    @property
    def errors(self) -> tuple[str, ...]:
        return decode_errors(self.error_bits)


def decode_errors(bits: int) -> tuple[str, ...]:
    names = [name for bit, name in ERROR_BITS.items() if bits & bit]
    unknown = bits & ~sum(ERROR_BITS)
    if unknown:
        names.append(f"unknown_0x{unknown:02X}")
    return tuple(names)


def decode_status1(data: bytes) -> Status1:
    t = struct.unpack_from("<b", bytes(data), 1)[0]
    (v,) = struct.unpack_from("<H", bytes(data), 3)
    return Status1(t, v * 0.1, bytes(data)[7])


def encode_status1(cmd: int, temperature: int, voltage: float, error_bits: int) -> bytes:
    v = max(0, min(0xFFFF, round(voltage * 10.0)))
    return bytes([cmd]) + struct.pack(
        "<bxHxxB", max(-128, min(127, int(temperature))), v, error_bits & 0xFF
    )


def decode_single_turn(data: bytes) -> float:
    """0x94 reply → deg in [0, 360)."""
    return struct.unpack_from("<H", bytes(data), 6)[0] * 0.01


def encode_single_turn_reply(deg: float) -> bytes:
    return frame(CMD_READ_SINGLE_TURN, bytes(5) + struct.pack("<H", round(deg % 360 * 100) % 36000))


@dataclass(frozen=True)
class EncoderReading:
    encoder: int  # raw − offset, wrapped
    raw: int
    offset: int


def decode_encoder(data: bytes) -> EncoderReading:
    e, r, o = struct.unpack_from("<HHH", bytes(data), 2)
    return EncoderReading(e, r, o)


def encode_encoder_reply(encoder: int, raw: int, offset: int) -> bytes:
    return frame(CMD_READ_ENCODER, b"\x00" + struct.pack("<HHH", encoder, raw, offset))


# --------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------


def check_motor_id(motor_id) -> int:
    """The RMD CAN id ``motor_id`` as an int in [1, 32]; ValueError naming it otherwise."""
    try:
        value = operator.index(motor_id)
    except TypeError:
        raise ValueError(f"motor_id must be an integer in [1, 32], got {motor_id!r}") from None
    if not 1 <= value <= 32:
        raise ValueError(f"motor_id must be an integer in [1, 32], got {motor_id!r}")
    return value


class RmdMotor(Motor):
    """Driver for one RMD servo on a python-can bus (contract 5).

    bus      : a ``can.BusABC`` (not owned: the caller shuts it down)
    motor_id : 1…32; requests to ``0x140 + motor_id``
    timeout  : s, how long to wait for each reply before :class:`DeviceTimeout`

    Thread-safe (one request/reply exchange at a time). ``close()`` stops the
    motor (0x81), falling back to motor off (0x80); it never raises.
    """

    def __init__(self, bus, motor_id: int = 1, timeout: float = 0.05):
        super().__init__()
        motor_id = check_motor_id(motor_id)
        try:
            timeout = float(timeout)
        except (TypeError, ValueError):
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}") from None
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}")
        self.bus = bus
        self.motor_id = motor_id
        self.timeout = float(timeout)
        self.request_id = REQUEST_BASE_ID + motor_id
        self.reply_ids = (REQUEST_BASE_ID + motor_id, REPLY_BASE_ID_V3 + motor_id)
        self._lock = threading.Lock()
        self.skipped_frames = 0  # unrelated frames seen while waiting for replies
        self.status1_timeouts = 0  # read_status(): 0x9C answered but 0x9A did not

    # -- transport -----------------------------------------------------------
    def request(self, data: bytes) -> bytes:
        """Send one 8-byte request and return the matching reply's 8 data bytes."""
        import can  # python-can is a core dependency; imported here to keep it lazy

        if self.closed and data[0] not in (CMD_STOP, CMD_OFF):
            raise DeviceFault(f"motor {self.motor_id}: driver is closed")
        cmd = data[0]
        msg = can.Message(arbitration_id=self.request_id, data=data, is_extended_id=False)
        with self._lock:
            try:
                reply = self._exchange(msg, cmd)
            except (can.CanError, OSError) as e:
                raise DeviceUnavailable(
                    f"motor {self.motor_id} (CAN id 0x{self.request_id:03X}): bus error during "
                    f"{COMMAND_NAMES.get(cmd, f'0x{cmd:02X}')}: {e}"
                ) from e
        if reply is not None:
            return reply
        raise DeviceTimeout(
            f"motor {self.motor_id} (CAN id 0x{self.request_id:03X}): no reply to "
            f"{COMMAND_NAMES.get(cmd, f'0x{cmd:02X}')} within timeout={self.timeout} s"
        )

    def _exchange(self, msg, cmd: int) -> bytes | None:
        """Send ``msg`` and wait for the matching reply (None on timeout)."""
        self._drain()
        self.bus.send(msg, timeout=self.timeout)
        deadline = time.monotonic() + self.timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            reply = self.bus.recv(timeout=remaining)
            if reply is None:
                return None
            if (
                not reply.is_extended_id
                and not reply.is_remote_frame
                and reply.arbitration_id in self.reply_ids
                and len(reply.data) >= 8
                and reply.data[0] == cmd
            ):
                return bytes(reply.data[:8])
            self.skipped_frames += 1

    def _drain(self) -> None:
        """Discard stale frames already queued (late replies to timed-out requests)."""
        while True:
            m = self.bus.recv(timeout=0.0)
            if m is None:
                return
            self.skipped_frames += 1

    # -- contract 5 ----------------------------------------------------------
    def run(self) -> None:
        self.request(encode_simple(CMD_RUN))

    def stop(self) -> None:
        self.request(encode_simple(CMD_STOP))

    def off(self) -> None:
        self.request(encode_simple(CMD_OFF))

    def set_speed(self, dps: float) -> Status2:
        """Speed loop (0xA2) at ``dps`` (°/s); returns the motor's status reply."""
        return decode_status2(self.request(encode_speed(dps)))

    def set_position(self, deg: float, max_speed_dps: float) -> Status2:
        """Multi-turn position (0xA4) to ``deg`` at most ``max_speed_dps`` (°/s)."""
        return decode_status2(self.request(encode_position(deg, max_speed_dps)))

    def read_multi_turn_angle(self) -> float:
        """Multi-turn shaft angle (deg), 0x92."""
        return decode_int56(self.request(encode_simple(CMD_READ_MULTI_TURN))) * 0.01

    def read_status(self) -> MotorStatus:
        """Status 2 (0x9C) plus the error flags of status 1 (0x9A).

        A missing 0x9C reply raises :class:`DeviceTimeout`. If only the 0x9A follow-up
        goes unanswered (firmware without it), ``errors`` is ``("status1_unavailable",)``
        and ``status1_timeouts`` counts it.
        """
        s2 = decode_status2(self.request(encode_simple(CMD_READ_STATUS2)))
        try:
            errors = self.read_status1().errors
        except DeviceTimeout:
            self.status1_timeouts += 1
            errors = ("status1_unavailable",)
        return MotorStatus(s2.temperature, s2.iq, float(s2.speed), s2.encoder, errors)

    # -- the rest of the protocol --------------------------------------------
    def read_status1(self) -> Status1:
        """Temperature (°C), bus voltage (V) and error flags, 0x9A."""
        return decode_status1(self.request(encode_simple(CMD_READ_STATUS1)))

    def clear_errors(self) -> Status1:
        """Clear the error flags (0x9B); returns the status after clearing."""
        return decode_status1(self.request(encode_simple(CMD_CLEAR_ERRORS)))

    def read_encoder(self) -> EncoderReading:
        return decode_encoder(self.request(encode_simple(CMD_READ_ENCODER)))

    def read_single_turn_angle(self) -> float:
        """Single-turn angle (deg, 0…360), 0x94."""
        return decode_single_turn(self.request(encode_simple(CMD_READ_SINGLE_TURN)))

    def set_torque(self, iq: int) -> Status2:
        """Torque loop (0xA1), raw iq −2048…2048 (↔ ±33 A)."""
        return decode_status2(self.request(encode_torque(iq)))

    def set_position_unlimited(self, deg: float) -> Status2:
        """Multi-turn position (0xA3) at the drive's configured maximum speed."""
        return decode_status2(self.request(encode_position(deg)))

    def set_single_turn(
        self, deg: float, direction: int = DIR_CW, max_speed_dps: float | None = None
    ) -> Status2:
        """Single-turn position (0xA5, or 0xA6 with a speed limit)."""
        return decode_status2(self.request(encode_single_turn(deg, direction, max_speed_dps)))

    # -- lifecycle -----------------------------------------------------------
    def _shutdown(self) -> None:
        for cmd in (CMD_STOP, CMD_OFF):
            try:
                self.request(encode_simple(cmd))
                return
            except Exception:  # noqa: BLE001 - close() must never raise; try the next
                continue

    def __repr__(self) -> str:
        return f"RmdMotor(motor_id={self.motor_id}, timeout={self.timeout})"
