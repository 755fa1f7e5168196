"""Simulated RMD servo: answers the RMD CAN protocol (see :mod:`hardware.rmd`) on any bus.

A peer of the real motor, not a mock: it listens on a python-can bus from its
own thread, decodes the same frames with the same codec, drives a :class:`MotorModel`
and replies as the chosen firmware does (``protocol``):

* ``"v1"`` (default) — GYEMS V1.6x: replies from ``0x140 + motor_id``, V1 encodings;
* ``"v3"`` — MyActuator V3 (Motor Motion Protocol V4.2): replies from ``0x240 + motor_id``,
  V3 encodings; ignores (does not answer) the commands V4.2 lacks (0x88, 0x9B, 0xA3,
  0xA5); answers 0xB2 (version date), 0xB3 (communication-interruption timeout) and
  0xB5 (model). With a 0xB3 timeout set, it cuts its output (the shaft is brought to
  rest, mode "off") when no frame for it has arrived for that long, on the model's
  clock; the next frame restores communication and the next control command runs again.

With python-can's ``virtual`` interface, give the simulated motor its own bus instance on
the driver's channel (a virtual bus does not receive its own messages).

Simulation parameters (units, sources):
* encoder_bits 14 (0…16383 per turn) — *estimate* for the RMD-L-90's encoder.
* voltage_v 24 V — the RMD-L-90's rated supply (GYEMS catalogue).
* iq_a_per_dps 0.0008 A per dps — *estimate*, viscous load of the bearing/magnet
  (≈ 0.05 V1 LSB per dps).
* model_name "L-90V3" and version_date 20220206 (V3 only) — placeholders: the V4.2
  document's examples, not a real drive's values.
* Torque control (0xA1) is not modelled: the shaft keeps its current command.
"""

from __future__ import annotations

import struct
import threading
from collections import Counter
from collections.abc import Callable

from hardware import rmd
from hardware.sim.motor_model import MotorModel

SIM_PROTOCOLS = ("v1", "v3")


class SimRmdMotor:
    """Answers RMD frames for ``motor_id`` on ``bus`` until :meth:`shutdown`.

    bus      : python-can ``BusABC`` (not owned)
    motor_id : 1…32
    model    : the shaft dynamics to drive (default: a new wall-clock MotorModel)
    protocol : "v1" (GYEMS V1.6x, default) or "v3" (MyActuator V4.2), module docstring
    comm_timeout_ms : V3: the communication-interruption timeout at power-up (0 = off;
               0xB3 changes it)
    answer_clock : the time (the model's clock, s) each request is answered at: the model
               is brought up to it before it answers or obeys (a real drive's shaft turns
               between the host's requests). Default: the model's own clock. A world
               stepped on the wall clock gives its ``device_time`` (hardware.sim.world).
    """

    def __init__(
        self,
        bus,
        motor_id: int = 1,
        model: MotorModel | None = None,
        *,
        protocol: str = "v1",
        encoder_bits: int = 14,
        voltage_v: float = 24.0,
        iq_a_per_dps: float = 0.0008,
        comm_timeout_ms: int = 0,
        model_name: str = "L-90V3",
        version_date: int = 20220206,
        poll_s: float = 0.02,
        answer_clock: Callable[[], float] | None = None,
    ):
        motor_id = rmd.check_motor_id(motor_id)
        if protocol not in SIM_PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(SIM_PROTOCOLS)}, "
                             f"got {protocol!r}")
        if not 8 <= encoder_bits <= 16:
            raise ValueError(f"encoder_bits must be in [8, 16], got {encoder_bits}")
        if not 0 <= int(comm_timeout_ms) <= 2**32 - 1:
            raise ValueError(f"comm_timeout_ms must be in [0, 2**32 - 1] ms, got "
                             f"{comm_timeout_ms}")
        rmd.V3.encode_model(model_name)  # checks: at most 7 ASCII characters
        self.bus = bus
        self.motor_id = motor_id
        self.protocol = protocol
        self.codec = rmd.CODECS[protocol]
        self.model = model if model is not None else MotorModel()
        self.answer_clock = answer_clock
        self.encoder_bits = encoder_bits
        self.voltage_v = float(voltage_v)
        self.iq_a_per_dps = float(iq_a_per_dps)
        self.model_name = model_name
        self.version_date = int(version_date)
        self.request_id = rmd.REQUEST_BASE_ID + motor_id
        self.reply_id = self.codec.reply_base_id + motor_id
        self.poll_s = float(poll_s)
        self.encoder_offset = 0
        self.requests_answered = 0
        self.requests_ignored = 0  # frames for us with a command this firmware lacks
        self.commands_seen: Counter[int] = Counter()  # command byte → frames for us
        self.respond = True  # set False to simulate a silent (unplugged) motor
        self.comm_timeout_ms = int(comm_timeout_ms)
        self.comm_timeouts = 0  # how often the interruption protection cut the output
        #: set when the interruption protection cuts the output (tests wait for it)
        self.comm_timeout_event = threading.Event()
        self._last_frame_t: float | None = None  # model clock of the last frame for us
        self._cut = False  # the protection has cut the output; cleared by the next frame
        self._wd_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._loop, name=f"SimRmdMotor-{motor_id}", daemon=True
        )
        self._thread.start()

    # -- lifecycle -----------------------------------------------------------
    def shutdown(self) -> None:
        """Stop answering; safe to call twice. The bus is left open (not owned)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    # -- the firmware ----------------------------------------------------------
    def _loop(self) -> None:
        import can

        while not self._stop.is_set():
            self.check_comm_timeout()
            try:
                msg = self.bus.recv(timeout=self.poll_s)
            except (can.CanError, OSError, ValueError):
                # bus closed or failing: back off instead of spinning, until shutdown()
                if self._stop.wait(self.poll_s):
                    return
                continue
            if (
                msg is None
                or msg.is_extended_id
                or msg.is_remote_frame
                or msg.arbitration_id != self.request_id
                or len(msg.data) < 8
                or not self.respond
            ):
                continue
            reply = self.handle(bytes(msg.data[:8]))
            if reply is None:
                continue
            try:
                self.bus.send(can.Message(arbitration_id=self.reply_id, data=reply,
                                          is_extended_id=False))
                self.requests_answered += 1
            except (can.CanError, OSError, ValueError):
                if self._stop.is_set():
                    return

    def check_comm_timeout(self) -> bool:
        """V3 communication-interruption protection: cut the output if no frame for us
        has arrived for ``comm_timeout_ms`` (model clock). True if it cut it now."""
        if self.protocol != "v3" or self.comm_timeout_ms <= 0:
            return False
        with self._wd_lock:
            if self._cut or self._last_frame_t is None:
                return False
            if self.model.clock() - self._last_frame_t <= self.comm_timeout_ms * 1e-3:
                return False
            self._cut = True
            self.comm_timeouts += 1
        self.model.off()
        self.comm_timeout_event.set()
        return True

    def _frame_seen(self, cmd: int) -> None:
        self.check_comm_timeout()  # a late frame: the silence before it still counts
        with self._wd_lock:
            self._last_frame_t = self.model.clock()
            self._cut = False
        self.commands_seen[cmd] += 1

    def _encoder(self, angle_deg: float) -> int:
        return rmd.degrees_to_counts(angle_deg, 1 << self.encoder_bits)

    def _error_bits(self) -> int:
        flag = {name: bit for bit, name in self.codec.error_bits.items()}
        bits = 0
        for name in self.model.errors:
            bits |= flag.get(name, 0)
        return bits

    def _status2(self, cmd: int) -> bytes:
        angle = self.model.angle_deg
        speed = self.model.speed_dps
        iq_a = 0.0 if self.model.mode == "off" else self.iq_a_per_dps * speed
        enc = (self._encoder(angle) - self.encoder_offset) % (1 << self.encoder_bits)
        return self.codec.encode_reply(cmd, self.model.temperature_c, iq_a, speed, angle, enc)

    def _status1(self, cmd: int) -> bytes:
        return self.codec.encode_status1(cmd, self.model.temperature_c, self.voltage_v,
                                         self._error_bits(), brake_released=True)

    def handle(self, data: bytes) -> bytes | None:
        """The reply to one request frame (None for commands the firmware ignores)."""
        cmd = data[0]
        if self.answer_clock is not None:
            self.model.advance_to(self.answer_clock())
        self._frame_seen(cmd)
        if not self.codec.supports(cmd):
            self.requests_ignored += 1
            return None
        m = self.model
        if cmd in (rmd.CMD_OFF, rmd.CMD_STOP, rmd.CMD_RUN):
            {rmd.CMD_OFF: m.off, rmd.CMD_STOP: m.stop, rmd.CMD_RUN: m.run}[cmd]()
            return rmd.frame(cmd)
        if cmd == rmd.CMD_READ_MULTI_TURN:
            return self.codec.encode_multi_turn(m.angle_deg)
        if cmd == rmd.CMD_READ_SINGLE_TURN:
            return rmd.encode_single_turn_reply(m.angle_deg)
        if cmd == rmd.CMD_READ_ENCODER:
            raw = self._encoder(m.angle_deg)
            off = self.encoder_offset
            return rmd.encode_encoder_reply((raw - off) % (1 << self.encoder_bits), raw, off)
        if cmd == rmd.CMD_READ_STATUS1:
            return self._status1(cmd)
        if cmd == rmd.CMD_CLEAR_ERRORS:
            m.errors.clear()
            return self._status1(cmd)
        if cmd in (rmd.CMD_READ_STATUS2, rmd.CMD_TORQUE):
            return self._status2(cmd)
        if cmd == rmd.CMD_SPEED:
            (raw,) = struct.unpack_from("<i", data, 4)
            m.set_speed(raw * 0.01)
            return self._status2(cmd)
        if cmd in (rmd.CMD_POSITION_MULTI, rmd.CMD_POSITION_MULTI_SPEED):
            (raw,) = struct.unpack_from("<i", data, 4)
            limit = None
            if cmd == rmd.CMD_POSITION_MULTI_SPEED:
                (limit,) = struct.unpack_from("<H", data, 2)
            m.set_position(raw * 0.01, limit or None)
            return self._status2(cmd)
        if cmd in (rmd.CMD_POSITION_SINGLE, rmd.CMD_POSITION_SINGLE_SPEED):
            direction = data[1]
            (limit,) = struct.unpack_from("<H", data, 2)
            (raw,) = struct.unpack_from("<H", data, 4)
            now = m.angle_deg
            delta = (raw * 0.01 - now) % 360.0  # clockwise = increasing angle
            if direction == rmd.DIR_CCW and delta > 0:
                delta -= 360.0
            speed = limit if cmd == rmd.CMD_POSITION_SINGLE_SPEED and limit else None
            m.set_position(now + delta, speed)
            return self._status2(cmd)
        if cmd == rmd.CMD_COMM_TIMEOUT:
            self.comm_timeout_ms = rmd.V3.decode_comm_timeout(data)
            return bytes(data)  # §2.30.3: the reply repeats the request
        if cmd == rmd.CMD_READ_VERSION_DATE:
            return rmd.V3.encode_version_date(self.version_date)
        if cmd == rmd.CMD_READ_MODEL:
            return rmd.V3.encode_model(self.model_name)
        self.requests_ignored += 1
        return None
