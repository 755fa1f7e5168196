"""GYEMS / MyActuator RMD servo (RMD-L-90) over CAN, both firmware protocols (contracts 5, 17).

Frames are standard 11-bit data frames, DLC 8, little-endian, at 1 Mbit/s. Requests
always go to ``0x140 + motor_id``. Byte 0 of every frame is the command; a reply
carries the command byte of its request, which is how replies are matched (frames for
other ids or commands are skipped). Two firmware families answer differently:

* ``"v1"`` — GYEMS "RMD-L series servo motor control protocol V1.61" (V1.6x/V2 drivers):
  replies from ``0x140 + motor_id``.
* ``"v3"`` — MyActuator "Motor Motion Protocol V4.2" (the V3 driver, 2024.05): replies
  from ``0x240 + motor_id`` (V4.2 §1.1.2), other encodings, other commands.

``RmdMotor(bus, protocol="auto")`` probes at connect: it sends read status 1 (0x9A,
harmless, in both) and picks ``"v1"`` or ``"v3"`` from the reply's id.

V1.61 frame table (bytes 1–7; ``-``: all zero):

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
                                                 0.1 V/LSB, 7 error bits (u8)
0x9B      clear error flags                      as 0x9A
0x9C      read status 2                          1 temp int8 °C, 2–3 iq int16 (±2048 ↔
                                                 ±33 A), 4–5 speed int16 dps, 6–7
                                                 encoder u16 (14 bit)
0xA1      torque loop: 4–5 iq int16 (±2000 ↔     as 0x9C
          ±32 A)
0xA2      speed loop: 4–7 int32 0.01 dps/LSB     as 0x9C
0xA3      multi-turn position: 4–7 int32 0.01 °  as 0x9C
0xA4      as 0xA3 + 2–3 u16 max speed 1 dps/LSB  as 0x9C
0xA5      single-turn: 1 direction, 4–5 u16 0.01°  as 0x9C
0xA6      as 0xA5 + 2–3 u16 max speed 1 dps/LSB  as 0x9C
========  =====================================  ==================================

V1 error bits (0x9A byte 7): 0x01 low voltage, 0x08 over-temperature.

MyActuator V4.2 frame table (section numbers of the document):

========  =====================================  ==================================
command   request bytes 1–7                      reply (from 0x240 + id)
========  =====================================  ==================================
0x80      motor shutdown (§2.17)                 echo
0x81      motor stop (§2.18)                     echo
0x90      read single-turn encoder (§2.11)       as V1
0x92      read multi-turn angle (§2.12)          4–7 int32, 0.01 °/LSB
0x94      read single-turn angle (§2.13)         as V1
0x9A      read status 1 + error flags (§2.14)    1 temp int8 °C, 3 brake (1 released),
                                                 4–5 voltage u16 0.1 V/LSB, 6–7 error
                                                 state u16
0x9C      read status 2 (§2.15)                  1 temp int8 °C, 2–3 iq int16 0.01 A/LSB,
                                                 4–5 speed int16 1 dps/LSB, 6–7 shaft
                                                 angle int16 1 °/LSB (±32767°)
0xA1      torque loop: 4–5 iq int16 0.01 A/LSB   as 0x9C
0xA2      speed loop: 4–7 int32 0.01 dps/LSB     as 0x9C
0xA4      position: 2–3 u16 max speed 1 dps/LSB  as 0x9C
          (0: no limit), 4–7 int32 0.01 °
0xA6      single-turn: 1 direction, 2–3 max      as 0x9C but 6–7 encoder u16
          speed, 4–5 u16 0.01 °
0xB2      read firmware version date (§2.29)     4–7 u32, e.g. 20220206
0xB3      communication-interruption timeout     echo; 4–7 u32 ms (0 = off), kept in ROM
          (§2.30): 4–7 u32 ms
0xB5      read motor model (§2.32)               1–7 ASCII
========  =====================================  ==================================

V3 error state (0x9A bytes 6–7, §2.14 table 1): 0x0002 stall, 0x0004 low voltage, 0x0008
over-voltage, 0x0010 over-current, 0x0040 power overrun, 0x0080 calibration parameter
write error, 0x0100 speeding, 0x1000 over-temperature, 0x2000 encoder calibration error.
V4.2 has no 0x88 (run), 0x9B (clear errors), 0xA3 or 0xA5: a V3 drive is never sent them
(:class:`core.devices.UnsupportedCommand`, nothing sent). Single-turn direction byte (both):
0x00 clockwise, 0x01 counter-clockwise.

The pure codecs :data:`V1` and :data:`V3` (``CODECS[protocol]``) are shared with the
simulated peer :class:`hardware.sim.SimRmdMotor`, which answers as either firmware. The
module-level ``encode_*`` / ``decode_*`` functions are the V1 codec's.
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
    UnsupportedCommand,
)

REQUEST_BASE_ID = 0x140
REPLY_BASE_ID_V1 = 0x140
REPLY_BASE_ID_V3 = 0x240
BITRATE = 1_000_000

#: ``RmdMotor(protocol=...)`` and ``[motor] protocol``: probe at connect, or fixed
PROTOCOLS = ("auto", "v1", "v3")
FIRMWARE_NAMES = {"v1": "GYEMS V1.6x", "v3": "MyActuator V3 (Motor Motion Protocol V4.2)"}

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
CMD_READ_VERSION_DATE = 0xB2  # V3 only
CMD_COMM_TIMEOUT = 0xB3  # V3 only
CMD_READ_MODEL = 0xB5  # V3 only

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
    CMD_READ_VERSION_DATE: "read firmware version date (0xB2)",
    CMD_COMM_TIMEOUT: "set communication-interruption timeout (0xB3)",
    CMD_READ_MODEL: "read motor model (0xB5)",
}


def command_name(cmd: int) -> str:
    return COMMAND_NAMES.get(cmd, f"0x{cmd:02X}")


ERROR_LOW_VOLTAGE = 0x01  # V1
ERROR_OVER_TEMPERATURE = 0x08  # V1
ERROR_BITS = {ERROR_LOW_VOLTAGE: "low_voltage", ERROR_OVER_TEMPERATURE: "over_temperature"}
#: V3 error state (V4.2 §2.14, System_errorState table 1)
ERROR_BITS_V3 = {
    0x0002: "stall",
    0x0004: "low_voltage",
    0x0008: "over_voltage",
    0x0010: "over_current",
    0x0040: "power_overrun",
    0x0080: "calibration_write_error",
    0x0100: "speeding",
    0x1000: "over_temperature",
    0x2000: "encoder_calibration_error",
}

DIR_CW = 0x00
DIR_CCW = 0x01

_I32 = (-(2**31), 2**31 - 1)
_I16 = (-(2**15), 2**15 - 1)
_U16 = (0, 2**16 - 1)
_U32 = (0, 2**32 - 1)
#: V1 torque command range (0xA1 bytes 4–5): ±2000 ↔ ±32 A (V1.61)
IQ_LIMIT = 2000
IQ_LIMIT_AMPS_V1 = 32.0
#: V1 status replies report iq in ±2048 ↔ ±33 A (V1.61, 0x9C)
IQ_REPLY_LIMIT = 2048
IQ_REPLY_AMPS_V1 = 33.0
#: V3 current: 0.01 A/LSB (V4.2 §2.15, §2.19)
AMPS_PER_LSB_V3 = 0.01
#: the single-turn count scale of ``MotorReply.encoder`` (the RMD-L-90's 14-bit encoder);
#: V3 replies carry a 1 °/LSB angle, converted to this scale
ENCODER_COUNTS = 16384
#: V3 communication-interruption timeout set at connect (0xB3), ms: the controller sends
#: at least one frame every 10 ms tick (100 Hz), so 100 ms is 10 missed ticks (room for
#: a loaded machine's scheduling stalls) while a hung or killed controller leaves the
#: magnet turning for at most 0.1 s before the drive cuts its output
DEFAULT_COMM_TIMEOUT_MS = 100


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


def _clamp(v: float, lo: int, hi: int) -> int:
    return max(lo, min(hi, int(round(v))))


def frame(cmd: int, payload: bytes = b"") -> bytes:
    """An 8-byte frame: command byte + ``payload`` (7 bytes max), zero-padded."""
    if len(payload) > 7:
        raise ValueError(f"payload must be <= 7 bytes, got {len(payload)}")
    return bytes([cmd]) + payload + bytes(7 - len(payload))


def encode_simple(cmd: int) -> bytes:
    """Requests without arguments (0x80, 0x81, 0x88, 0x90, 0x92, 0x94, 0x9A–0x9C, 0xB2, 0xB5)."""
    return frame(cmd)


def encode_speed(dps: float) -> bytes:
    """0xA2 speed loop (both protocols); ``dps`` at 0.01 dps/LSB in bytes 4–7 (int32)."""
    raw = round(_finite("speed (dps)", dps) * 100.0)
    _check_range("speed", raw, *_I32, "(0.01 dps/LSB, int32)")
    return frame(CMD_SPEED, bytes(3) + struct.pack("<i", raw))


def encode_torque(iq: int) -> bytes:
    """V1 0xA1 torque loop; raw iq (−2000…2000 ↔ −32…32 A) in bytes 4–5 (int16)."""
    iq = int(iq)
    _check_range("iq", iq, -IQ_LIMIT, IQ_LIMIT, "(raw, ±2000 ↔ ±32 A)")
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
    """Signed 56-bit little-endian integer in bytes 1–7 (V1 0x92)."""
    return int.from_bytes(bytes(data[1:8]), "little", signed=True)


def encode_int56(cmd: int, value: int) -> bytes:
    return bytes([cmd]) + int(value).to_bytes(7, "little", signed=True)


#: Reply of 0x9C and of the control commands 0xA1–0xA6 (temperature °C, iq raw, speed
#: dps, encoder count; iq_a in A, angle_deg where the reply has one): the device
#: contract's MotorReply
Status2 = MotorReply


def decode_status2(data: bytes) -> Status2:
    """V1 0x9C / 0xA1–0xA6 reply."""
    t, iq, spd, enc = struct.unpack_from("<bhhH", bytes(data), 1)
    return Status2(t, iq, spd, enc, iq_a=iq * IQ_REPLY_AMPS_V1 / IQ_REPLY_LIMIT)


def encode_status2(cmd: int, temperature: int, iq: int, speed: int, encoder: int) -> bytes:
    """V1 0x9C / 0xA1–0xA6 reply from raw values (clamped to their fields)."""
    return bytes([cmd]) + struct.pack(
        "<bhhH",
        _clamp(temperature, -128, 127),
        _clamp(iq, -IQ_REPLY_LIMIT, IQ_REPLY_LIMIT),
        _clamp(speed, *_I16),
        int(encoder) & 0xFFFF,
    )


@dataclass(frozen=True)
class Status1:
    """Reply of 0x9A (and V1's 0x9B): temperature °C, supply voltage V, error bits as sent
    (V1: u8; V3: u16), the firmware that sent it, and V3's brake state."""

    temperature: int  # °C
    voltage: float  # V
    error_bits: int
    protocol: str = "v1"
    brake_released: bool | None = None  # V3 byte 3; None on V1

    @property
    def errors(self) -> tuple[str, ...]:
        return CODECS[self.protocol].decode_errors(self.error_bits)


def _decode_errors(bits: int, table: dict[int, str], width: int) -> tuple[str, ...]:
    names = [name for bit, name in table.items() if bits & bit]
    unknown = bits & ~sum(table)
    if unknown:
        names.append(f"unknown_0x{unknown:0{width}X}")
    return tuple(names)


def decode_errors(bits: int) -> tuple[str, ...]:
    """V1 error bits → names (unknown bits as ``unknown_0xNN``)."""
    return _decode_errors(bits, ERROR_BITS, 2)


def decode_status1(data: bytes) -> Status1:
    """V1 0x9A / 0x9B reply."""
    t = struct.unpack_from("<b", bytes(data), 1)[0]
    (v,) = struct.unpack_from("<H", bytes(data), 3)
    return Status1(t, v * 0.1, bytes(data)[7], "v1")


def encode_status1(cmd: int, temperature: int, voltage: float, error_bits: int) -> bytes:
    v = _clamp(voltage * 10.0, *_U16)
    return bytes([cmd]) + struct.pack(
        "<bxHxxB", _clamp(temperature, -128, 127), v, error_bits & 0xFF
    )


def decode_single_turn(data: bytes) -> float:
    """0x94 reply → deg in [0, 360) (both protocols)."""
    return struct.unpack_from("<H", bytes(data), 6)[0] * 0.01


def encode_single_turn_reply(deg: float) -> bytes:
    return frame(CMD_READ_SINGLE_TURN, bytes(5) + struct.pack("<H", round(deg % 360 * 100) % 36000))


@dataclass(frozen=True)
class EncoderReading:
    encoder: int  # raw − offset, wrapped
    raw: int
    offset: int


def decode_encoder(data: bytes) -> EncoderReading:
    """0x90 reply (both protocols)."""
    e, r, o = struct.unpack_from("<HHH", bytes(data), 2)
    return EncoderReading(e, r, o)


def encode_encoder_reply(encoder: int, raw: int, offset: int) -> bytes:
    return frame(CMD_READ_ENCODER, b"\x00" + struct.pack("<HHH", encoder, raw, offset))


def degrees_to_counts(deg: float, counts: int = ENCODER_COUNTS) -> int:
    """A shaft angle (deg) as a single-turn count on a ``counts``-per-turn scale."""
    return int(round((deg % 360.0) / 360.0 * counts)) % counts


class RmdCodec:
    """One firmware's frame encodings (pure). :data:`V1` and :data:`V3` are the instances.

    ``commands``: the requests this firmware knows (anything else is never sent to it).
    Encoders of requests take SI/RMD units (deg, dps, A); ``decode_*`` give them back.
    The ``encode_*_reply`` methods build what the drive sends (used by the simulated drive).
    """

    protocol = ""
    reply_base_id = 0
    commands: frozenset[int] = frozenset()
    error_bits: dict[int, str] = {}

    @property
    def firmware(self) -> str:
        return FIRMWARE_NAMES[self.protocol]

    def supports(self, cmd: int) -> bool:
        return cmd in self.commands

    # -- requests ----------------------------------------------------------
    def encode_speed(self, dps: float) -> bytes:
        return encode_speed(dps)

    def encode_position(self, deg: float, max_speed_dps: float | None = None) -> bytes:
        return encode_position(deg, max_speed_dps)

    def encode_single_turn(self, deg: float, direction: int,
                           max_speed_dps: float | None = None) -> bytes:
        return encode_single_turn(deg, direction, max_speed_dps)

    def encode_torque(self, iq: int) -> bytes:
        raise NotImplementedError

    def encode_current(self, amps: float) -> bytes:
        raise NotImplementedError

    # -- replies -----------------------------------------------------------
    def decode_reply(self, data: bytes) -> Status2:
        raise NotImplementedError

    def encode_reply(self, cmd: int, temperature_c: float, iq_a: float, speed_dps: float,
                     angle_deg: float, encoder: int) -> bytes:
        raise NotImplementedError

    def decode_status1(self, data: bytes) -> Status1:
        raise NotImplementedError

    def encode_status1(self, cmd: int, temperature_c: float, voltage_v: float, error_bits: int,
                       brake_released: bool = True) -> bytes:
        raise NotImplementedError

    def decode_errors(self, bits: int) -> tuple[str, ...]:
        raise NotImplementedError

    def decode_multi_turn(self, data: bytes) -> float:
        """0x92 reply → multi-turn angle (deg)."""
        raise NotImplementedError

    def encode_multi_turn(self, deg: float) -> bytes:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"RmdCodec({self.protocol})"


class V1Codec(RmdCodec):
    """GYEMS RMD-L V1.61 (module docstring, first table)."""

    protocol = "v1"
    reply_base_id = REPLY_BASE_ID_V1
    commands = frozenset({CMD_OFF, CMD_STOP, CMD_RUN, CMD_READ_ENCODER, CMD_READ_MULTI_TURN,
                          CMD_READ_SINGLE_TURN, CMD_READ_STATUS1, CMD_CLEAR_ERRORS,
                          CMD_READ_STATUS2, CMD_TORQUE, CMD_SPEED, CMD_POSITION_MULTI,
                          CMD_POSITION_MULTI_SPEED, CMD_POSITION_SINGLE,
                          CMD_POSITION_SINGLE_SPEED})
    error_bits = ERROR_BITS

    def encode_torque(self, iq: int) -> bytes:
        return encode_torque(iq)

    def encode_current(self, amps: float) -> bytes:
        a = _finite("current (A)", amps)
        if abs(a) > IQ_LIMIT_AMPS_V1:
            raise ValueError(f"current = {a} A out of range [-32, 32] A (V1 0xA1)")
        return encode_torque(round(a * IQ_LIMIT / IQ_LIMIT_AMPS_V1))

    def decode_reply(self, data: bytes) -> Status2:
        return decode_status2(data)

    def encode_reply(self, cmd, temperature_c, iq_a, speed_dps, angle_deg, encoder) -> bytes:
        return encode_status2(cmd, round(temperature_c),
                              round(iq_a * IQ_REPLY_LIMIT / IQ_REPLY_AMPS_V1),
                              round(speed_dps), encoder)

    def decode_status1(self, data: bytes) -> Status1:
        return decode_status1(data)

    def encode_status1(self, cmd, temperature_c, voltage_v, error_bits,
                       brake_released=True) -> bytes:
        return encode_status1(cmd, round(temperature_c), voltage_v, error_bits)

    def decode_errors(self, bits: int) -> tuple[str, ...]:
        return decode_errors(bits)

    def decode_multi_turn(self, data: bytes) -> float:
        return decode_int56(data) * 0.01

    def encode_multi_turn(self, deg: float) -> bytes:
        return encode_int56(CMD_READ_MULTI_TURN, round(deg * 100.0))


class V3Codec(RmdCodec):
    """MyActuator Motor Motion Protocol V4.2 (module docstring, second table)."""

    protocol = "v3"
    reply_base_id = REPLY_BASE_ID_V3
    commands = frozenset({CMD_OFF, CMD_STOP, CMD_READ_ENCODER, CMD_READ_MULTI_TURN,
                          CMD_READ_SINGLE_TURN, CMD_READ_STATUS1, CMD_READ_STATUS2,
                          CMD_TORQUE, CMD_SPEED, CMD_POSITION_MULTI_SPEED,
                          CMD_POSITION_SINGLE_SPEED, CMD_READ_VERSION_DATE, CMD_COMM_TIMEOUT,
                          CMD_READ_MODEL})
    error_bits = ERROR_BITS_V3

    def encode_position(self, deg: float, max_speed_dps: float | None = None) -> bytes:
        """0xA4 only (V4.2 has no 0xA3): no limit is max speed 0 (§2.21: 0 leaves the
        speed to the position controller)."""
        return encode_position(deg, 0.0 if max_speed_dps is None else max_speed_dps)

    def encode_single_turn(self, deg: float, direction: int,
                           max_speed_dps: float | None = None) -> bytes:
        if max_speed_dps is None:
            raise ValueError("max_speed_dps is required on v3 (V4.2 has no 0xA5, only 0xA6 "
                             "with a speed limit)")
        return encode_single_turn(deg, direction, max_speed_dps)

    def encode_torque(self, iq: int) -> bytes:
        """0xA1 with raw iq at 0.01 A/LSB (int16)."""
        iq = int(iq)
        _check_range("iq", iq, *_I16, "(raw, 0.01 A/LSB, int16)")
        return frame(CMD_TORQUE, bytes(3) + struct.pack("<h", iq) + bytes(2))

    def encode_current(self, amps: float) -> bytes:
        return self.encode_torque(round(_finite("current (A)", amps) / AMPS_PER_LSB_V3))

    def decode_reply(self, data: bytes) -> Status2:
        """0x9C / 0xA1 / 0xA2 / 0xA4 (§2.15…): bytes 6–7 the shaft angle int16 1 °/LSB,
        given as ``angle_deg`` and on the 14-bit ``encoder`` scale; 0xA6 (§2.22.3): bytes
        6–7 the encoder count itself."""
        data = bytes(data)
        if data[0] == CMD_POSITION_SINGLE_SPEED:
            t, iq, spd, enc = struct.unpack_from("<bhhH", data, 1)
            return Status2(t, iq, spd, enc, iq_a=iq * AMPS_PER_LSB_V3)
        t, iq, spd, ang = struct.unpack_from("<bhhh", data, 1)
        return Status2(t, iq, spd, degrees_to_counts(ang), iq_a=iq * AMPS_PER_LSB_V3,
                       angle_deg=float(ang))

    def encode_reply(self, cmd, temperature_c, iq_a, speed_dps, angle_deg, encoder) -> bytes:
        last = (int(encoder) & 0xFFFF if cmd == CMD_POSITION_SINGLE_SPEED
                else _clamp(angle_deg, *_I16) & 0xFFFF)
        return bytes([cmd]) + struct.pack(
            "<bhhH",
            _clamp(temperature_c, -128, 127),
            _clamp(iq_a / AMPS_PER_LSB_V3, *_I16),
            _clamp(speed_dps, *_I16),
            last,
        )

    def decode_status1(self, data: bytes) -> Status1:
        t, brake, v, err = struct.unpack_from("<bxBHH", bytes(data), 1)
        return Status1(t, v * 0.1, err, "v3", bool(brake))

    def encode_status1(self, cmd, temperature_c, voltage_v, error_bits,
                       brake_released=True) -> bytes:
        return bytes([cmd]) + struct.pack(
            "<bxBHH", _clamp(temperature_c, -128, 127), 1 if brake_released else 0,
            _clamp(voltage_v * 10.0, *_U16), error_bits & 0xFFFF)

    def decode_errors(self, bits: int) -> tuple[str, ...]:
        return _decode_errors(bits, ERROR_BITS_V3, 4)

    def decode_multi_turn(self, data: bytes) -> float:
        """§2.12: int32 in bytes 4–7, 0.01 °/LSB."""
        return struct.unpack_from("<i", bytes(data), 4)[0] * 0.01

    def encode_multi_turn(self, deg: float) -> bytes:
        return frame(CMD_READ_MULTI_TURN, bytes(3) + struct.pack("<i", _clamp(deg * 100.0, *_I32)))

    # -- V3-only commands ------------------------------------------------------
    @staticmethod
    def encode_comm_timeout(ms: int) -> bytes:
        """0xB3 (§2.30): the communication-interruption timeout, u32 ms in bytes 4–7."""
        ms = int(ms)
        _check_range("communication timeout", ms, *_U32, "(ms, uint32; 0 = off)")
        return frame(CMD_COMM_TIMEOUT, bytes(3) + struct.pack("<I", ms))

    @staticmethod
    def decode_comm_timeout(data: bytes) -> int:
        return struct.unpack_from("<I", bytes(data), 4)[0]

    @staticmethod
    def decode_version_date(data: bytes) -> int:
        """0xB2 (§2.29): u32 in bytes 4–7, yyyymmdd."""
        return struct.unpack_from("<I", bytes(data), 4)[0]

    @staticmethod
    def encode_version_date(date: int) -> bytes:
        return frame(CMD_READ_VERSION_DATE, bytes(3) + struct.pack("<I", int(date)))

    @staticmethod
    def decode_model(data: bytes) -> str:
        """0xB5 (§2.32): 7 ASCII characters in bytes 1–7 (trailing NULs/spaces dropped)."""
        return bytes(data[1:8]).decode("ascii", errors="replace").rstrip("\x00 ")

    @staticmethod
    def encode_model(model: str) -> bytes:
        raw = model.encode("ascii")
        if len(raw) > 7:
            raise ValueError(f"motor model must be <= 7 ASCII characters, got {model!r}")
        return frame(CMD_READ_MODEL, raw)


V1 = V1Codec()
V3 = V3Codec()
CODECS: dict[str, RmdCodec] = {"v1": V1, "v3": V3}


def codec_for(protocol: str) -> RmdCodec:
    try:
        return CODECS[protocol]
    except KeyError:
        raise ValueError(f"protocol must be one of v1, v3, got {protocol!r}") from None


# --------------------------------------------------------------------------
# Bus state
# --------------------------------------------------------------------------


def bus_state_name(bus) -> str:
    """The python-can bus's state: "ACTIVE", "PASSIVE", "ERROR" (bus-off) or
    "unknown (<why>)" where the backend cannot tell."""
    try:
        state = bus.state
    except Exception as e:  # noqa: BLE001 - any backend failure is reported as the state
        return f"unknown ({type(e).__name__}: {e})"
    name = getattr(state, "name", None)
    return str(name) if name is not None else f"unknown ({state!r})"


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
    """Driver for one RMD servo on a python-can bus (contracts 5, 17).

    bus      : a ``can.BusABC`` (not owned: the caller shuts it down)
    motor_id : 1…32; requests to ``0x140 + motor_id``
    timeout  : s, how long to wait for each reply before :class:`DeviceTimeout`
    protocol : "auto" (probe at connect with 0x9A: a reply from 0x140 + id is V1, from
               0x240 + id is V3), "v1" or "v3"; the choice is :attr:`protocol`
    comm_timeout_ms : V3 only: the communication-interruption timeout set at connect
               (0xB3; 0 leaves the protection off). The drive keeps it in ROM.
    probe_tries : how many 0x9A probes "auto" sends before giving up

    Connecting checks the bus state: a bus in python-can's ERROR state (bus-off) is a
    :class:`DeviceFault` naming the state, at connect and when a request fails.
    Commands the connected firmware lacks raise :class:`UnsupportedCommand` and send
    nothing (a V3 drive never receives 0x88, 0x9B, 0xA3 or 0xA5).

    Thread-safe (one request/reply exchange at a time). ``close()`` stops the
    motor (0x81), falling back to motor off (0x80); it never raises.
    """

    def __init__(self, bus, motor_id: int = 1, timeout: float = 0.05, protocol: str = "auto",
                 *, comm_timeout_ms: int = DEFAULT_COMM_TIMEOUT_MS, probe_tries: int = 2):
        super().__init__()
        motor_id = check_motor_id(motor_id)
        try:
            timeout = float(timeout)
        except (TypeError, ValueError):
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}") from None
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be > 0 s, got {timeout!r}")
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        if isinstance(comm_timeout_ms, bool) or not isinstance(comm_timeout_ms, int) \
                or not 0 <= comm_timeout_ms <= 60_000:
            raise ValueError(f"comm_timeout_ms must be an integer in [0, 60000] ms (0 = off), "
                             f"got {comm_timeout_ms!r}")
        if isinstance(probe_tries, bool) or not isinstance(probe_tries, int) or probe_tries < 1:
            raise ValueError(f"probe_tries must be an integer >= 1, got {probe_tries!r}")
        self.bus = bus
        self.motor_id = motor_id
        self.timeout = float(timeout)
        self.request_id = REQUEST_BASE_ID + motor_id
        self.requested_protocol = protocol
        self._lock = threading.Lock()
        self.skipped_frames = 0  # unrelated frames seen while waiting for replies
        self.status1_timeouts = 0  # read_status(): 0x9C answered but 0x9A did not
        #: how the bus's bitrate was checked (set by whoever opened the bus, e.g.
        #: hardware.config; the driver cannot see it)
        self.bitrate_check = "not checked (bus opened by the caller)"
        self.bus_state = self._check_bus_state("at connect")
        # until the protocol is known, a reply from either id is accepted
        self.reply_ids: tuple[int, ...] = (REPLY_BASE_ID_V1 + motor_id,
                                           REPLY_BASE_ID_V3 + motor_id)
        self.protocol = self._probe(probe_tries) if protocol == "auto" else protocol
        self.codec = CODECS[self.protocol]
        self.reply_ids = (self.codec.reply_base_id + motor_id,)
        self.comm_timeout_ms: int | None = None  # as set at connect (V3), else None
        if self.protocol == "v3" and comm_timeout_ms > 0:
            self.set_comm_timeout(comm_timeout_ms)

    # -- connect -------------------------------------------------------------
    def _where(self) -> str:
        return f"motor {self.motor_id} (CAN id 0x{self.request_id:03X})"

    def _check_bus_state(self, when: str) -> str:
        """The bus state's name; a bus-off (ERROR) bus is a DeviceFault naming it."""
        name = bus_state_name(self.bus)
        self.bus_state = name
        if name == "ERROR":
            raise DeviceFault(
                f"{self._where()}: CAN bus state is ERROR (bus-off) {when}: the controller "
                f"has left the bus; check wiring, termination (120 Ω at both ends) and that "
                f"every node runs at {BITRATE} bit/s, then restart the interface")
        return name

    def _probe(self, tries: int) -> str:
        """Send 0x9A (read status 1, harmless in both protocols) and read the reply's id."""
        import can

        v1_id, v3_id = REPLY_BASE_ID_V1 + self.motor_id, REPLY_BASE_ID_V3 + self.motor_id
        msg = can.Message(arbitration_id=self.request_id, data=encode_simple(CMD_READ_STATUS1),
                          is_extended_id=False)
        for _ in range(tries):
            with self._lock:
                try:
                    got = self._exchange(msg, CMD_READ_STATUS1)
                except (can.CanError, OSError) as e:
                    self._check_bus_state("during the protocol probe")
                    raise DeviceUnavailable(
                        f"{self._where()}: bus error during the protocol probe "
                        f"(read status 1, 0x9A): {e}") from e
            if got is not None:
                return "v1" if got[0] == v1_id else "v3"
        state = self._check_bus_state("after the protocol probe went unanswered")
        raise DeviceTimeout(
            f"{self._where()}: no reply to the protocol probe: sent read status 1 (0x9A) "
            f"{tries} time(s) to 0x{self.request_id:03X}, waited timeout={self.timeout} s each "
            f"for a reply from 0x{v1_id:03X} ({FIRMWARE_NAMES['v1']}) or 0x{v3_id:03X} "
            f"({FIRMWARE_NAMES['v3']}); bus state {state}. Check power, wiring, motor_id "
            f"and bitrate, or set protocol = \"v1\" / \"v3\"")

    # -- transport -----------------------------------------------------------
    def request(self, data: bytes) -> bytes:
        """Send one 8-byte request and return the matching reply's 8 data bytes."""
        import can  # python-can is a core dependency; imported here to keep it lazy

        cmd = data[0]
        codec = getattr(self, "codec", None)
        if codec is not None and not codec.supports(cmd):
            raise UnsupportedCommand(
                f"{self._where()}: {command_name(cmd)} does not exist in {codec.firmware} "
                f"(protocol {self.protocol!r}); nothing was sent")
        if self.closed and cmd not in (CMD_STOP, CMD_OFF):
            raise DeviceFault(f"motor {self.motor_id}: driver is closed")
        msg = can.Message(arbitration_id=self.request_id, data=data, is_extended_id=False)
        with self._lock:
            try:
                got = self._exchange(msg, cmd)
            except (can.CanError, OSError) as e:
                self._check_bus_state(f"during {command_name(cmd)}")
                raise DeviceUnavailable(
                    f"{self._where()}: bus error during {command_name(cmd)}: {e}") from e
        if got is not None:
            return got[1]
        state = self._check_bus_state(f"when {command_name(cmd)} went unanswered")
        raise DeviceTimeout(
            f"{self._where()}: no reply to {command_name(cmd)} within timeout={self.timeout} s "
            f"(bus state {state})"
        )

    def _exchange(self, msg, cmd: int) -> tuple[int, bytes] | None:
        """Send ``msg`` and wait for the matching reply: (its id, its 8 bytes), or None."""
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
                and getattr(reply, "is_rx", True)  # not our own frame echoed back
                and reply.arbitration_id in self.reply_ids
                and len(reply.data) >= 8
                and reply.data[0] == cmd
            ):
                return reply.arbitration_id, bytes(reply.data[:8])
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
        """V1: motor run (0x88). V3 has no run command (the next control command runs the
        motor): it reads status 1 (0x9A) instead, so a silent drive still raises."""
        if self.protocol == "v1":
            self.request(encode_simple(CMD_RUN))
        else:
            self.read_status1()

    def stop(self) -> None:
        self.request(encode_simple(CMD_STOP))

    def off(self) -> None:
        self.request(encode_simple(CMD_OFF))

    def set_speed(self, dps: float) -> Status2:
        """Speed loop (0xA2) at ``dps`` (°/s); returns the motor's status reply."""
        return self.codec.decode_reply(self.request(self.codec.encode_speed(dps)))

    def set_position(self, deg: float, max_speed_dps: float) -> Status2:
        """Multi-turn position (0xA4) to ``deg`` at most ``max_speed_dps`` (°/s)."""
        return self.codec.decode_reply(self.request(self.codec.encode_position(deg,
                                                                               max_speed_dps)))

    def read_multi_turn_angle(self) -> float:
        """Multi-turn shaft angle (deg), 0x92."""
        return self.codec.decode_multi_turn(self.request(encode_simple(CMD_READ_MULTI_TURN)))

    def read_status(self) -> MotorStatus:
        """Status 2 (0x9C) plus the error flags of status 1 (0x9A).

        ``iq`` is the drive's raw value (V1 ±2048 ↔ ±33 A, V3 0.01 A/LSB), ``iq_a`` the
        same in A; on V3 ``angle_deg`` is the reply's 1 °/LSB shaft angle. A missing 0x9C
        reply raises :class:`DeviceTimeout`. If only the 0x9A follow-up goes unanswered
        (firmware without it), ``errors`` is ``("status1_unavailable",)`` and
        ``status1_timeouts`` counts it.
        """
        s2 = self.codec.decode_reply(self.request(encode_simple(CMD_READ_STATUS2)))
        try:
            errors = self.read_status1().errors
        except DeviceTimeout:
            self.status1_timeouts += 1
            errors = ("status1_unavailable",)
        return MotorStatus(s2.temperature, s2.iq, float(s2.speed), s2.encoder, errors,
                           iq_a=s2.iq_a, angle_deg=s2.angle_deg)

    # -- the rest of the protocol --------------------------------------------
    def read_status1(self) -> Status1:
        """Temperature (°C), bus voltage (V) and error flags, 0x9A."""
        return self.codec.decode_status1(self.request(encode_simple(CMD_READ_STATUS1)))

    def clear_errors(self) -> Status1:
        """Clear the error flags (0x9B, V1 only); returns the status after clearing."""
        return self.codec.decode_status1(self.request(encode_simple(CMD_CLEAR_ERRORS)))

    def read_encoder(self) -> EncoderReading:
        return decode_encoder(self.request(encode_simple(CMD_READ_ENCODER)))

    def read_single_turn_angle(self) -> float:
        """Single-turn angle (deg, 0…360), 0x94."""
        return decode_single_turn(self.request(encode_simple(CMD_READ_SINGLE_TURN)))

    def set_torque(self, iq: int) -> Status2:
        """Torque loop (0xA1), raw iq: V1 −2000…2000 (↔ ±32 A), V3 0.01 A/LSB."""
        return self.codec.decode_reply(self.request(self.codec.encode_torque(iq)))

    def set_current(self, amps: float) -> Status2:
        """Torque loop (0xA1) at ``amps`` (A), encoded for the connected firmware."""
        return self.codec.decode_reply(self.request(self.codec.encode_current(amps)))

    def set_position_unlimited(self, deg: float) -> Status2:
        """Multi-turn position at the drive's configured maximum speed (V1 0xA3; V3 0xA4
        with max speed 0)."""
        return self.codec.decode_reply(self.request(self.codec.encode_position(deg)))

    def set_single_turn(
        self, deg: float, direction: int = DIR_CW, max_speed_dps: float | None = None
    ) -> Status2:
        """Single-turn position (0xA5, or 0xA6 with a speed limit; V3: 0xA6 only)."""
        return self.codec.decode_reply(
            self.request(self.codec.encode_single_turn(deg, direction, max_speed_dps)))

    def set_comm_timeout(self, ms: int) -> None:
        """V3: the communication-interruption timeout (0xB3, ms; 0 = off): the drive
        cuts its output if no frame reaches it for that long."""
        self.request(V3.encode_comm_timeout(ms))
        self.comm_timeout_ms = int(ms)

    def read_model(self) -> str:
        """V3: the motor model (0xB5, 7 ASCII characters)."""
        return V3.decode_model(self.request(encode_simple(CMD_READ_MODEL)))

    def read_version_date(self) -> int:
        """V3: the firmware version date (0xB2) as yyyymmdd."""
        return V3.decode_version_date(self.request(encode_simple(CMD_READ_VERSION_DATE)))

    # -- lifecycle -----------------------------------------------------------
    def _shutdown(self) -> None:
        for cmd in (CMD_STOP, CMD_OFF):
            try:
                self.request(encode_simple(cmd))
                return
            except Exception:  # noqa: BLE001 - close() must never raise; try the next
                continue

    def __repr__(self) -> str:
        return (f"RmdMotor(motor_id={self.motor_id}, timeout={self.timeout}, "
                f"protocol={getattr(self, 'protocol', self.requested_protocol)!r})")
