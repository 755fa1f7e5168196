"""RMD CAN protocol: codec bytes, driver ↔ simulated motor on python-can's virtual bus."""

from __future__ import annotations

import struct
import threading
import time
import uuid

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hardware import rmd
from hardware.base import DeviceTimeout, MotorStatus
from hardware.rmd import RmdMotor
from hardware.sim import SimRmdMotor
from hardware.sim.motor_model import MotorModel


class ManualClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


@pytest.fixture
def channel():
    return f"test-rmd-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def rig(channel):
    """(driver, sim, model, clock, sniffer bus) on one virtual channel."""
    clock = ManualClock()
    model = MotorModel(clock=clock)
    bus_drv = can.Bus(interface="virtual", channel=channel)
    bus_sim = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    sim = SimRmdMotor(bus_sim, motor_id=1, model=model)
    drv = RmdMotor(bus_drv, motor_id=1, timeout=0.5)  # protocol "auto": probes with 0x9A
    probe = sniffed(sniffer, 2)
    assert [(m.arbitration_id, bytes(m.data)) for m in probe] == [
        (0x141, bytes.fromhex("9A 00 00 00 00 00 00 00")), (0x141, probe[1].data)]
    assert drv.protocol == "v1"
    yield drv, sim, model, clock, sniffer
    drv.close()
    sim.shutdown()
    for b in (bus_drv, bus_sim, sniffer):
        b.shutdown()


def sniffed(sniffer, n: int = 2, timeout: float = 1.0) -> list[can.Message]:
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        m = sniffer.recv(timeout=0.05)
        if m is not None:
            out.append(m)
    return out


# -- codec ------------------------------------------------------------------------------


def test_speed_90_dps_bytes():
    assert rmd.encode_speed(90.0) == bytes.fromhex("A2 00 00 00 28 23 00 00")


def test_negative_speed_bytes():
    # -90 dps = -9000 = 0xFFFFDCD8
    assert rmd.encode_speed(-90.0) == bytes.fromhex("A2 00 00 00 D8 DC FF FF")


def test_position_with_speed_limit_bytes():
    # 0xA4, byte 1 null, bytes 2-3 max speed 360 dps = 0x0168, bytes 4-7 -90.5 deg = -9050
    assert rmd.encode_position(-90.5, 360) == bytes.fromhex("A4 00 68 01 A6 DC FF FF")
    assert rmd.encode_position(180.0) == bytes.fromhex("A3 00 00 00 50 46 00 00")


def test_single_turn_and_torque_bytes():
    assert rmd.encode_single_turn(90.0, rmd.DIR_CCW) == bytes.fromhex("A5 01 00 00 28 23 00 00")
    assert rmd.encode_single_turn(450.0, rmd.DIR_CW, 100) == bytes.fromhex(
        "A6 00 64 00 28 23 00 00"
    )
    assert rmd.encode_torque(-100) == bytes.fromhex("A1 00 00 00 9C FF 00 00")


def test_simple_commands_are_zero_padded():
    for cmd in (0x80, 0x81, 0x88, 0x90, 0x92, 0x94, 0x9A, 0x9B, 0x9C):
        assert rmd.encode_simple(cmd) == bytes([cmd]) + bytes(7)


def test_status2_decoding_of_known_frame():
    # temp 50 C, iq -2 (FE FF), speed 300 dps (2C 01), encoder 0x1234
    s = rmd.decode_status2(bytes.fromhex("9C 32 FE FF 2C 01 34 12"))
    assert (s.temperature, s.iq, s.speed, s.encoder) == (50, -2, 300, 0x1234)


def test_status1_and_error_flags():
    s = rmd.decode_status1(bytes.fromhex("9A 28 00 F0 00 00 00 09"))
    assert s.temperature == 40
    assert s.voltage == pytest.approx(24.0)
    assert s.errors == ("low_voltage", "over_temperature")
    assert rmd.decode_errors(0x10) == ("unknown_0x10",)


def test_multi_turn_int56():
    data = bytes.fromhex("92 18 FC FF FF FF FF FF")  # -1000 → -10.00 deg
    assert rmd.decode_int56(data) == -1000
    assert rmd.encode_int56(0x92, -1000) == data


@given(st.integers(-(2**55), 2**55 - 1))
def test_int56_roundtrip(v):
    assert rmd.decode_int56(rmd.encode_int56(rmd.CMD_READ_MULTI_TURN, v)) == v


@given(st.floats(-2e7, 2e7, allow_nan=False), st.integers(0, 65535))
def test_position_roundtrip(deg, spd):
    data = rmd.encode_position(deg, spd)
    assert len(data) == 8 and data[0] == 0xA4
    assert struct.unpack_from("<H", data, 2)[0] == spd
    assert struct.unpack_from("<i", data, 4)[0] == round(deg * 100)


def test_out_of_range_values_name_the_parameter():
    with pytest.raises(ValueError, match="max speed"):
        rmd.encode_position(0.0, 70000)
    with pytest.raises(ValueError, match="speed"):
        rmd.encode_speed(3e7)
    with pytest.raises(ValueError, match="iq"):
        rmd.encode_torque(5000)
    with pytest.raises(ValueError, match="finite"):
        rmd.encode_speed(float("nan"))


# -- driver against the simulated motor ------------------------------------------------------


def test_set_speed_on_the_wire_and_reply(rig):
    drv, sim, model, clock, sniffer = rig
    reply = drv.set_speed(90.0)
    req, rep = sniffed(sniffer, 2)
    assert req.arbitration_id == 0x141 and not req.is_extended_id
    assert bytes(req.data) == bytes.fromhex("A2 00 00 00 28 23 00 00")
    assert rep.arbitration_id == 0x141 and rep.data[0] == 0xA2
    assert reply.speed == 0  # no simulated time has passed
    clock.t = 1.0
    s = drv.read_status()
    assert s.speed == pytest.approx(90.0)
    assert drv.read_multi_turn_angle() == pytest.approx(model.angle_deg, abs=0.01)


def test_set_position_moves_the_model(rig):
    drv, sim, model, clock, sniffer = rig
    drv.run()
    drv.set_position(-90.5, 360.0)
    _, _, req, rep = sniffed(sniffer, 4)
    assert rep.data[0] == 0xA4
    assert bytes(req.data) == bytes.fromhex("A4 00 68 01 A6 DC FF FF")
    clock.t = 2.0
    assert drv.read_multi_turn_angle() == pytest.approx(-90.5, abs=0.01)


def test_read_status_is_unpackable_and_has_attributes(rig):
    drv, sim, model, clock, _ = rig
    model.temperature_c = 42.0
    s = drv.read_status()
    assert isinstance(s, MotorStatus)
    temperature, iq, speed, encoder = s
    assert (temperature, s.temperature) == (42, 42)
    assert (iq, speed, encoder) == (s.iq, s.speed, s.encoder)
    assert s.errors == ()


def test_encoder_and_single_turn_angle(rig):
    drv, sim, model, clock, _ = rig
    model.set_angle_origin(370.0)  # one turn + 10 deg
    assert drv.read_single_turn_angle() == pytest.approx(10.0, abs=0.01)
    e = drv.read_encoder()
    assert e.raw == round(10.0 / 360.0 * 2**14)
    assert drv.read_status().encoder == e.encoder
    assert drv.read_multi_turn_angle() == pytest.approx(370.0)


def test_error_flags_decoded_and_cleared(rig):
    drv, sim, model, clock, _ = rig
    model.errors.add("over_temperature")
    assert drv.read_status().errors == ("over_temperature",)
    assert drv.read_status1().error_bits == rmd.ERROR_OVER_TEMPERATURE
    assert drv.clear_errors().errors == ()
    assert drv.read_status().errors == ()


def test_stop_off_run_echo(rig):
    drv, sim, model, clock, sniffer = rig
    drv.set_speed(100)
    drv.stop()
    assert model.mode == "speed"
    drv.off()
    assert model.mode == "off"
    drv.run()
    frames = sniffed(sniffer, 8)
    cmds = [(m.arbitration_id, bytes(m.data)) for m in frames]
    for c in (0x81, 0x80, 0x88):
        assert cmds.count((0x141, bytes([c]) + bytes(7))) == 2  # request and echoed reply


def test_single_turn_direction_ccw_goes_down(rig):
    drv, sim, model, clock, _ = rig
    drv.set_single_turn(350.0, rmd.DIR_CCW, 100)  # from 0 deg: -10 deg counter-clockwise
    clock.t = 5.0
    assert drv.read_multi_turn_angle() == pytest.approx(-10.0, abs=0.01)
    drv.set_single_turn(20.0, rmd.DIR_CW)  # clockwise = increasing: to +20
    clock.t = 10.0
    assert drv.read_multi_turn_angle() == pytest.approx(20.0, abs=0.01)


def test_timeout_names_motor_command_and_time(channel):
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        drv = RmdMotor(bus, motor_id=3, timeout=0.02, protocol="v1")  # no probe at connect
        with pytest.raises(DeviceTimeout) as ei:
            drv.read_multi_turn_angle()
        msg = str(ei.value)
        assert "motor 3" in msg and "0x92" in msg and "0.02" in msg
        drv.close()  # never raises, even with nobody answering
        drv.close()
    finally:
        bus.shutdown()


def test_unrelated_frames_are_skipped(rig, channel):
    drv, sim, model, clock, _ = rig
    noise_bus = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def noise():
        while not stop.is_set():
            noise_bus.send(can.Message(arbitration_id=0x142, data=bytes.fromhex("92 FF FF FF FF FF FF 7F"), is_extended_id=False))  # noqa: E501
            noise_bus.send(can.Message(arbitration_id=0x141, data=bytes.fromhex("9C 00 00 00 00 00 00 00"), is_extended_id=False))  # noqa: E501
            time.sleep(0.0005)

    th = threading.Thread(target=noise, daemon=True)
    th.start()
    try:
        model.set_angle_origin(12.34)
        for _ in range(20):
            assert drv.read_multi_turn_angle() == pytest.approx(12.34)
    finally:
        stop.set()
        th.join()
        noise_bus.shutdown()
    assert drv.skipped_frames > 0


def test_v3_reply_id_accepted(channel):
    # was: a sim with reply_base_id=0x240 but V1 encodings, a drive that does not exist;
    # a V3 drive (0x240 + id) also encodes 0x92 as V3 does (int32 in bytes 4-7)
    bus_drv = can.Bus(interface="virtual", channel=channel)
    bus_sim = can.Bus(interface="virtual", channel=channel)
    model = MotorModel(clock=ManualClock())
    model.set_angle_origin(-5.0)
    sim = SimRmdMotor(bus_sim, motor_id=2, model=model, protocol="v3")
    try:
        drv = RmdMotor(bus_drv, motor_id=2, timeout=0.5)
        assert drv.protocol == "v3" and drv.reply_ids == (0x242,)
        assert drv.read_multi_turn_angle() == pytest.approx(-5.0)
    finally:
        sim.shutdown()
        bus_drv.shutdown()
        bus_sim.shutdown()


def test_other_motor_id_gets_no_answer(channel):
    bus_drv = can.Bus(interface="virtual", channel=channel)
    bus_sim = can.Bus(interface="virtual", channel=channel)
    sim = SimRmdMotor(bus_sim, motor_id=1)
    try:
        with pytest.raises(DeviceTimeout, match="motor 2"):  # the probe at connect
            RmdMotor(bus_drv, motor_id=2, timeout=0.05)
        drv = RmdMotor(bus_drv, motor_id=2, timeout=0.05, protocol="v1")
        with pytest.raises(DeviceTimeout, match="motor 2"):
            drv.read_status()
    finally:
        sim.shutdown()
        bus_drv.shutdown()
        bus_sim.shutdown()


def test_status_from_a_responder_without_0x9A(channel):
    """A hand-written peer that answers only 0x9C with fixed bytes."""
    bus_drv = can.Bus(interface="virtual", channel=channel)
    bus_peer = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def peer():
        while not stop.is_set():
            m = bus_peer.recv(timeout=0.01)
            if m is not None and m.arbitration_id == 0x141 and m.data[0] == 0x9C:
                bus_peer.send(can.Message(arbitration_id=0x141, is_extended_id=False,
                                          data=bytes.fromhex("9C 2D 10 00 B4 00 FF 3F")))

    th = threading.Thread(target=peer, daemon=True)
    th.start()
    try:
        drv = RmdMotor(bus_drv, timeout=0.05, protocol="v1")
        temperature, iq, speed, encoder = s = drv.read_status()
        assert (temperature, iq, speed, encoder) == (45, 16, 180.0, 0x3FFF)
        assert s.errors == ("status1_unavailable",) and drv.status1_timeouts == 1
    finally:
        stop.set()
        th.join()
        bus_drv.shutdown()
        bus_peer.shutdown()


def test_send_failure_is_device_unavailable(channel):
    from hardware.base import DeviceUnavailable

    bus = can.Bus(interface="virtual", channel=channel)
    drv = RmdMotor(bus, motor_id=5, protocol="v1")
    bus.shutdown()  # a bus that went away
    with pytest.raises(DeviceUnavailable, match="motor 5"):
        drv.set_speed(10)
    drv.close()  # still never raises


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="motor_id"):
        RmdMotor(None, motor_id=0)
    with pytest.raises(ValueError, match="timeout"):
        RmdMotor(None, motor_id=1, timeout=0)


def test_close_stops_the_motor_and_is_twice_safe(rig):
    drv, sim, model, clock, _ = rig
    drv.set_speed(200)
    clock.t = 1.0
    drv.close()
    drv.close()
    assert model.mode == "speed" and model._target == 0.0  # stop command (0x81) reached it
    sim.shutdown()
    sim.shutdown()
    assert not sim.running


def test_default_model_uses_wall_clock(channel):
    bus_drv = can.Bus(interface="virtual", channel=channel)
    bus_sim = can.Bus(interface="virtual", channel=channel)
    with SimRmdMotor(bus_sim) as sim:
        drv = RmdMotor(bus_drv)
        drv.set_speed(360)
        time.sleep(0.1)
        assert drv.read_multi_turn_angle() > 0.0
        assert sim.requests_answered == 3  # the protocol probe (0x9A), 0xA2, 0x92
    bus_drv.shutdown()
    bus_sim.shutdown()
