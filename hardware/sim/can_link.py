"""The simulated motor's CAN link: :class:`hardware.rmd.RmdMotor` talking to
:class:`hardware.sim.rmd.SimRmdMotor` over a python-can bus, exactly as to a real drive.

Two transports (``kind``):

* ``"virtual"`` — python-can's threaded virtual bus on a private channel: the peer
  answers from its own thread, like a real drive (console, real-time runs);
* ``"inline"`` — :class:`InlinePeerBus`, whose peer answers inside ``send()``: the same
  frames, encoded, decoded and answered by the same codec, without the thread hand-off
  whose wake-up latency (ms on a loaded machine) would dominate a simulated-time study.

One reply timeout for the simulated motor, :data:`SIM_CAN_TIMEOUT_S`.
"""

from __future__ import annotations

import itertools
import os
import time
from collections import deque

import can

from hardware.rmd import DEFAULT_COMM_TIMEOUT_MS, RmdMotor
from hardware.sim.rmd import SimRmdMotor

#: CAN reply timeout (s) of the RmdMotor talking to the *simulated* drive. A real bus
#: uses the configured 0.05 s; the simulated peer answers from a thread of a (shared,
#: possibly loaded) CPU while simulated time stands still, so a longer wait changes
#: nothing physical but avoids spurious faults.
SIM_CAN_TIMEOUT_S = 1.0

CAN_KINDS = ("inline", "virtual")

_channels = itertools.count()


class InlinePeerBus(can.BusABC):
    """A python-can bus whose peer (a :class:`SimRmdMotor`) answers inside ``send()``.

    Unanswered requests time out as on a real bus.
    """

    def __init__(self, peer: SimRmdMotor, channel: str = "inline", **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"inline peer {peer.motor_id}"
        self._peer = peer
        self._rx: deque[can.Message] = deque()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        p = self._peer
        if (msg.is_extended_id or msg.is_remote_frame or msg.arbitration_id != p.request_id
                or len(msg.data) < 8 or not p.respond):
            return
        reply = p.handle(bytes(msg.data[:8]))
        if reply is not None:
            self._rx.append(can.Message(arbitration_id=p.reply_id, data=reply,
                                        is_extended_id=False))
            p.requests_answered += 1

    def _recv_internal(self, timeout: float | None):
        if self._rx:
            return self._rx.popleft(), False
        if timeout:
            time.sleep(timeout)
        return None, False


class MotorLink:
    """RmdMotor ↔ SimRmdMotor over CAN (``kind``: "inline" or "virtual", module doc).

    ``protocol``: the simulated drive's firmware ("v1" or "v3"); ``driver_protocol``: the
    driver's (default: the same, so connecting sends no probe; "auto" probes the peer);
    ``comm_timeout_ms``: the V3 communication-interruption timeout the driver sets (the
    simulated drive measures it on its model's clock, simulated time in a study);
    ``answer_clock``: the time the drive answers at (SimRmdMotor; a world's
    ``device_time``).
    ``motor`` is the driver the controller uses; ``sim`` the simulated drive; ``close()``
    closes the driver, the peer and the buses (safe to call twice).
    """

    def __init__(self, model=None, kind: str = "virtual", motor_id: int = 1,
                 timeout: float = SIM_CAN_TIMEOUT_S, protocol: str = "v1",
                 driver_protocol: str | None = None,
                 comm_timeout_ms: int = DEFAULT_COMM_TIMEOUT_MS,
                 answer_clock=None):
        if kind not in CAN_KINDS:
            raise ValueError(f"CAN link kind must be one of {', '.join(CAN_KINDS)}, "
                             f"got {kind!r}")
        channel = f"rrma-sim-motor-{os.getpid()}-{next(_channels)}"
        self.kind = kind
        self._closed = False
        self._buses: list[can.BusABC] = [can.Bus(interface="virtual", channel=channel)]
        try:
            self.sim = SimRmdMotor(self._buses[0], motor_id=motor_id, model=model,
                                   protocol=protocol, answer_clock=answer_clock)
            if kind == "virtual":
                self._buses.append(can.Bus(interface="virtual", channel=channel))
            else:  # the peer's own thread listens on a channel nobody else uses
                self._buses.append(InlinePeerBus(self.sim))
            self.motor = RmdMotor(self._buses[1], motor_id=motor_id, timeout=timeout,
                                  protocol=driver_protocol or protocol,
                                  comm_timeout_ms=comm_timeout_ms)
        except BaseException:
            sim = getattr(self, "sim", None)
            if sim is not None:
                sim.shutdown()
            for b in self._buses:
                b.shutdown()
            raise

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.motor.close()
        self.sim.shutdown()
        for b in self._buses:
            b.shutdown()

    def __enter__(self) -> MotorLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
