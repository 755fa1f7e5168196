"""RMD CAN protocol: codec bytes, driver ↔ simulated motor on python-can's virtual bus."""

from __future__ import annotations

import struct
import threading
import time
import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus
from hypothesis import given
from hypothesis import strategies as st

from hardware import rmd
from hardware.base import DeviceFault, DeviceTimeout, MotorStatus, UnsupportedCommand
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


def sniffed(sniffer, n: int = 2, timeout: float = 10.0) -> list[can.Message]:
    """The next ``n`` frames on the bus (fewer if ``timeout`` s pass: a bound on a hang)."""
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
        # (0.5 s: the peer is a thread of this process; on a loaded machine it missed the
        # default 50 ms — this test is of the model's clock, not of the timeout)
        drv = RmdMotor(bus_drv, timeout=0.5)
        drv.set_speed(360)
        time.sleep(0.1)  # wall time passes (any amount will do): the model integrates it
        assert drv.read_multi_turn_angle() > 0.0
        assert sim.requests_answered == 3  # the protocol probe (0x9A), 0xA2, 0x92
    bus_drv.shutdown()
    bus_sim.shutdown()


# == both protocols ========================================================================
# V1 facts: GYEMS "RMD-L series servo motor control protocol V1.61"; V3 facts and example
# frames: MyActuator "Motor Motion Protocol V4.2" (2024.05), section numbers as given.


def test_v1_torque_command_range_is_2000_for_32_amps():
    # V1.61 0xA1: iqControl -2000..2000 <-> -32..32 A (replies report +-2048 <-> +-33 A)
    assert rmd.encode_torque(2000) == bytes.fromhex("A1 00 00 00 D0 07 00 00")
    with pytest.raises(ValueError, match="iq = 2048"):
        rmd.encode_torque(2048)
    assert rmd.V1.encode_current(-32.0) == bytes.fromhex("A1 00 00 00 30 F8 00 00")
    with pytest.raises(ValueError, match="current"):
        rmd.V1.encode_current(33.0)
    assert rmd.V1.decode_reply(bytes.fromhex("9C 32 00 08 00 00 00 00")).iq_a == \
        pytest.approx(33.0)


def test_v3_multi_turn_angle_is_int32_in_bytes_4_to_7():
    # V4.2 §2.12.4: reply 0x241 92 00 00 00 A0 8C 00 00 = 36000 * 0.01 = 360 deg
    data = bytes.fromhex("92 00 00 00 A0 8C 00 00")
    assert rmd.V3.decode_multi_turn(data) == pytest.approx(360.0)
    assert rmd.V3.encode_multi_turn(360.0) == data
    assert rmd.V3.decode_multi_turn(bytes.fromhex("92 00 00 00 60 73 FF FF")) == \
        pytest.approx(-360.0)
    # the old (V1) decode of the same frame: 2**24 times too large
    assert rmd.decode_int56(data) * 0.01 == pytest.approx(360.0 * 2**24)


def test_v3_status1_voltage_brake_and_16_bit_error_state():
    # V4.2 §2.14.4: 9A 32 00 01 E5 01 04 00 = 50 C, brake released, 48.5 V, 0x0004 low voltage
    s = rmd.V3.decode_status1(bytes.fromhex("9A 32 00 01 E5 01 04 00"))
    assert (s.temperature, s.brake_released, s.error_bits) == (50, True, 0x0004)
    assert s.voltage == pytest.approx(48.5)
    assert s.errors == ("low_voltage",)
    assert rmd.V3.encode_status1(0x9A, 50, 48.5, 0x0004) == bytes.fromhex("9A 32 00 01 E5 01 04 00")
    # §2.14.3 remark 2: 0x0016 = stall + low voltage + over-current
    assert rmd.V3.decode_errors(0x0016) == ("stall", "low_voltage", "over_current")
    s = rmd.V3.decode_status1(bytes.fromhex("9A 28 00 00 F0 00 00 10"))
    assert s.errors == ("over_temperature",)  # 0x1000 (V1's decode read "unknown")
    assert rmd.V3.decode_errors(0x2108) == ("over_voltage", "speeding",
                                            "encoder_calibration_error")
    assert rmd.V3.decode_errors(0x4001) == ("unknown_0x4001",)
    # the same bits in V1's byte 7 layout mean something else
    assert rmd.V1.decode_status1(bytes.fromhex("9A 28 00 F0 00 00 00 09")).errors == \
        ("low_voltage", "over_temperature")


def test_v3_status2_and_control_replies():
    # V4.2 §2.15.4: 9C 32 64 00 F4 01 2D 00 = 50 C, iq 1 A, 500 dps, shaft at 45 deg
    r = rmd.V3.decode_reply(bytes.fromhex("9C 32 64 00 F4 01 2D 00"))
    assert (r.temperature, r.iq, r.speed, r.angle_deg) == (50, 100, 500, 45.0)
    assert r.iq_a == pytest.approx(1.0)
    assert r.encoder == 45 * 16384 // 360 == rmd.degrees_to_counts(45.0)  # 14-bit scale
    # §2.19.4 example 2: A1 32 9C FF 0C FE D3 FF = -1 A, -500 dps, -45 deg
    r = rmd.V3.decode_reply(bytes.fromhex("A1 32 9C FF 0C FE D3 FF"))
    assert (r.iq, r.speed, r.angle_deg) == (-100, -500, -45.0)
    assert r.iq_a == pytest.approx(-1.0) and r.encoder == rmd.degrees_to_counts(-45.0)
    assert rmd.V3.encode_reply(0xA1, 50, -1.0, -500, -45.0, 0) == \
        bytes.fromhex("A1 32 9C FF 0C FE D3 FF")
    # §2.22.4: the 0xA6 reply carries the encoder (1000 pulses), not an angle
    r = rmd.V3.decode_reply(bytes.fromhex("A6 32 64 00 F4 01 E8 03"))
    assert (r.encoder, r.angle_deg) == (1000, None)
    # the V1 decode of a V1 frame: iq raw +-2048 <-> +-33 A, encoder u16
    r = rmd.V1.decode_reply(bytes.fromhex("9C 32 FE FF 2C 01 34 12"))
    assert (r.iq, r.encoder, r.angle_deg) == (-2, 0x1234, None)


def test_v3_requests_from_the_document():
    assert rmd.V3.encode_current(1.0) == bytes.fromhex("A1 00 00 00 64 00 00 00")  # §2.19.4
    assert rmd.V3.encode_current(-1.0) == bytes.fromhex("A1 00 00 00 9C FF 00 00")
    assert rmd.V3.encode_speed(100.0) == bytes.fromhex("A2 00 00 00 10 27 00 00")  # §2.20.4
    assert rmd.V3.encode_speed(-100.0) == bytes.fromhex("A2 00 00 00 F0 D8 FF FF")
    assert rmd.V3.encode_position(360.0, 500) == bytes.fromhex("A4 00 F4 01 A0 8C 00 00")
    assert rmd.V3.encode_position(-360.0, 500) == bytes.fromhex("A4 00 F4 01 60 73 FF FF")
    # no 0xA3 in V4.2: "no limit" is 0xA4 with max speed 0 (§2.21.1)
    assert rmd.V3.encode_position(180.0) == bytes.fromhex("A4 00 00 00 50 46 00 00")
    assert rmd.V3.encode_single_turn(90.0, rmd.DIR_CCW, 500) == \
        bytes.fromhex("A6 01 F4 01 28 23 00 00")
    with pytest.raises(ValueError, match="max_speed_dps is required on v3"):
        rmd.V3.encode_single_turn(90.0, rmd.DIR_CW)
    assert rmd.V3.encode_comm_timeout(1000) == bytes.fromhex("B3 00 00 00 E8 03 00 00")  # §2.30
    assert rmd.V3.encode_comm_timeout(0) == bytes.fromhex("B3 00 00 00 00 00 00 00")
    with pytest.raises(ValueError, match="communication timeout"):
        rmd.V3.encode_comm_timeout(-1)


def test_v3_version_date_and_model():
    assert rmd.V3.decode_version_date(bytes.fromhex("B2 00 00 00 2E 89 34 01")) == 20220206
    assert rmd.V3.encode_version_date(20220206) == bytes.fromhex("B2 00 00 00 2E 89 34 01")
    assert rmd.V3.decode_model(bytes.fromhex("B5 58 38 53 32 56 31 30")) == "X8S2V10"
    assert rmd.V3.encode_model("X8S2V10") == bytes.fromhex("B5 58 38 53 32 56 31 30")


def test_command_sets():
    for cmd in (0x88, 0x9B, 0xA3, 0xA5):
        assert rmd.V1.supports(cmd) and not rmd.V3.supports(cmd)
    for cmd in (0xB2, 0xB3, 0xB5):
        assert rmd.V3.supports(cmd) and not rmd.V1.supports(cmd)
    assert rmd.V1.reply_base_id == 0x140 and rmd.V3.reply_base_id == 0x240


@given(st.integers(-128, 127), st.integers(-32768, 32767), st.integers(-32768, 32767),
       st.integers(-32768, 32767))
def test_v3_reply_roundtrip(t, iq, spd, ang):
    r = rmd.V3.decode_reply(rmd.V3.encode_reply(0x9C, t, iq * 0.01, spd, ang, 0))
    assert (r.temperature, r.iq, r.speed, r.angle_deg) == (t, iq, spd, float(ang))


@given(st.integers(-(2**31), 2**31 - 1))
def test_v3_multi_turn_roundtrip(raw):
    assert round(rmd.V3.decode_multi_turn(rmd.V3.encode_multi_turn(raw * 0.01)) * 100) == raw


# -- the driver against both simulated firmwares -------------------------------------------


def _pair(channel, protocol, motor_id=1, **drv_kw):
    """(driver, sim, model, clock, sniffer, buses) with the sniffer opened before the
    driver connects (so it sees the probe and 0xB3)."""
    clock = ManualClock()
    model = MotorModel(clock=clock)
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    sim = SimRmdMotor(buses[1], motor_id=motor_id, model=model, protocol=protocol)
    drv = RmdMotor(buses[0], motor_id=motor_id, timeout=0.5, **drv_kw)
    return drv, sim, model, clock, buses[2], buses


def _close(drv, sim, buses):
    drv.close()
    sim.shutdown()
    for b in buses:
        b.shutdown()


def drain(sniffer) -> list[can.Message]:
    out = []
    while (m := sniffer.recv(timeout=0.2)) is not None:
        out.append(m)
    return out


@pytest.mark.parametrize("protocol, reply_id", [("v1", 0x141), ("v3", 0x241)])
def test_auto_probe_picks_the_protocol_from_the_reply_id(channel, protocol, reply_id):
    drv, sim, model, clock, sniffer, buses = _pair(channel, protocol)
    try:
        assert drv.protocol == protocol and drv.codec is rmd.CODECS[protocol]
        assert drv.reply_ids == (reply_id,)
        frames = drain(sniffer)
        assert (frames[0].arbitration_id, bytes(frames[0].data)) == (0x141, rmd.frame(0x9A))
        assert frames[1].arbitration_id == reply_id and frames[1].data[0] == 0x9A
        model.set_angle_origin(1234.56)
        assert drv.read_multi_turn_angle() == pytest.approx(1234.56)
        assert f"protocol='{protocol}'" in repr(drv)
    finally:
        _close(drv, sim, buses)


def test_v3_drive_never_receives_a_v1_only_command(channel):
    drv, sim, model, clock, sniffer, buses = _pair(channel, "v3")
    try:
        drv.run()
        drv.set_position(-90.5, 360.0)
        drv.set_position_unlimited(10.0)
        drv.set_speed(30.0)
        drv.stop()
        drv.run()
        drv.off()
        drv.read_status()
        for call in (drv.clear_errors, lambda: drv.set_single_turn(10.0)):
            with pytest.raises((UnsupportedCommand, ValueError)):
                call()
        with pytest.raises(UnsupportedCommand, match=r"0x9B.*MyActuator V3.*nothing was sent"):
            drv.clear_errors()
        drv.close()
        requests = [bytes(m.data) for m in drain(sniffer) if m.arbitration_id == 0x141]
        sent = [r[0] for r in requests]
        assert not {0x88, 0x9B, 0xA3, 0xA5} & set(sent)
        assert not {0x88, 0x9B, 0xA3, 0xA5} & set(sim.commands_seen)
        assert sim.requests_ignored == 0
        assert rmd.frame(0xA4, bytes.fromhex("00 00 00 E8 03 00 00")) in requests  # 10 deg, 0
        assert sent[-1] == 0x81  # close() stops the motor
    finally:
        _close(drv, sim, buses)


def test_v1_drive_gets_0x88_and_no_v3_commands(channel):
    drv, sim, model, clock, sniffer, buses = _pair(channel, "v1")
    try:
        drv.run()
        assert drv.comm_timeout_ms is None
        with pytest.raises(UnsupportedCommand, match="0xB5"):
            drv.read_model()
        on_wire = [m.data[0] for m in drain(sniffer)]  # V1: requests and replies on 0x141
        assert on_wire == [0x9A, 0x9A, 0x88, 0x88]  # probe, run (each echoed); no 0xB3/0xB5
        assert dict(sim.commands_seen) == {0x9A: 1, 0x88: 1}
    finally:
        _close(drv, sim, buses)


def test_v3_sim_ignores_commands_v4_2_lacks(channel):
    bus_drv, bus_sim = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    sim = SimRmdMotor(bus_sim, protocol="v3")
    try:
        drv = RmdMotor(bus_drv, timeout=0.05, protocol="v1")  # a driver speaking V1 to it
        with pytest.raises(DeviceTimeout, match="0x88"):
            drv.run()
        assert sim.commands_seen[0x88] == 1 and sim.requests_ignored == 1
        assert sim.requests_answered == 0
    finally:
        sim.shutdown()
        bus_drv.shutdown()
        bus_sim.shutdown()


def test_v3_status_voltage_errors_current_and_angle(channel):
    # protection off: the clock jumps 1 s between frames here
    drv, sim, model, clock, sniffer, buses = _pair(channel, "v3", comm_timeout_ms=0)
    try:
        model.errors.update({"low_voltage", "over_temperature"})
        model.temperature_c = 71.0
        s1 = drv.read_status1()
        assert s1.error_bits == 0x1004 and s1.protocol == "v3" and s1.brake_released
        assert s1.voltage == pytest.approx(24.0)
        drv.set_speed(500.0)
        clock.t = 1.0
        s = drv.read_status()
        assert set(s.errors) == {"low_voltage", "over_temperature"}
        assert s.temperature == 71 and s.speed == pytest.approx(500.0)
        assert s.iq == round(0.0008 * 500 / 0.01) and s.iq_a == pytest.approx(0.40)
        assert s.angle_deg == round(model.angle_deg)
        assert s.encoder == rmd.degrees_to_counts(round(model.angle_deg))
        assert drv.read_model() == "L-90V3" and drv.read_version_date() == 20220206
    finally:
        _close(drv, sim, buses)


def test_v3_comm_timeout_set_at_connect_and_the_sim_stops_after_silence(channel):
    drv, sim, model, clock, sniffer, buses = _pair(channel, "v3")
    try:
        assert drv.comm_timeout_ms == rmd.DEFAULT_COMM_TIMEOUT_MS == 100
        assert sim.comm_timeout_ms == 100
        frames = [(m.arbitration_id, bytes(m.data)) for m in drain(sniffer)]
        assert (0x141, bytes.fromhex("B3 00 00 00 64 00 00 00")) in frames
        assert (0x241, bytes.fromhex("B3 00 00 00 64 00 00 00")) in frames  # the echo
        drv.set_speed(90.0)
        clock.t = 0.05  # frames keep coming within 100 ms: no cut
        drv.read_status()
        clock.t = 0.1
        assert drv.read_status().speed == pytest.approx(90.0)
        assert not sim.comm_timeout_event.is_set()
        clock.t = 0.5  # then 0.4 s of silence on the drive's clock
        assert sim.comm_timeout_event.wait(10.0)
        assert model.mode == "off" and sim.comm_timeouts == 1
        clock.t = 1.0
        assert model.speed_dps == pytest.approx(0.0)
        drv.set_speed(45.0)  # communication restored: the next command runs again
        clock.t = 1.05
        assert model.mode == "speed" and drv.read_status().speed == pytest.approx(45.0)
        assert sim.comm_timeouts == 1
    finally:
        _close(drv, sim, buses)


def test_comm_timeout_is_configurable_and_can_be_off(channel):
    drv, sim, model, clock, sniffer, buses = _pair(channel, "v3", comm_timeout_ms=0)
    try:
        assert drv.comm_timeout_ms is None and sim.comm_timeout_ms == 0
        assert 0xB3 not in sim.commands_seen
        drv.set_comm_timeout(250)
        assert sim.comm_timeout_ms == 250 and drv.comm_timeout_ms == 250
    finally:
        _close(drv, sim, buses)
    with pytest.raises(ValueError, match="comm_timeout_ms"):
        RmdMotor(None, comm_timeout_ms=-5)
    with pytest.raises(ValueError, match="protocol must be one of auto, v1, v3"):
        RmdMotor(None, protocol="v2")
    with pytest.raises(ValueError, match="protocol must be one of v1, v3"):
        SimRmdMotor(None, protocol="auto")


def test_a_drive_answering_neither_id_names_what_was_tried(channel):
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with pytest.raises(DeviceTimeout) as ei:
            RmdMotor(bus, motor_id=7, timeout=0.02)
        msg = str(ei.value)
        for part in ("motor 7", "0x9A", "0x147", "0x247", "2 time(s)", "timeout=0.02",
                     "bus state ACTIVE"):
            assert part in msg, part
    finally:
        bus.shutdown()


class StateBus(VirtualBus):
    """A virtual bus whose python-can state a test sets (a real controller reports it)."""

    forced_state = can.BusState.ACTIVE

    @property
    def state(self):
        return self.forced_state


def test_bus_off_at_connect_is_a_fault_naming_the_state(channel):
    bus = StateBus(channel=channel)
    bus.forced_state = can.BusState.ERROR
    try:
        with pytest.raises(DeviceFault, match=r"motor 1 .*state is ERROR \(bus-off\) at connect"):
            RmdMotor(bus, protocol="v1")
    finally:
        bus.shutdown()


def test_bus_state_checked_when_a_request_fails(channel):
    bus = StateBus(channel=channel)
    bus_sim = can.Bus(interface="virtual", channel=channel)
    sim = SimRmdMotor(bus_sim)
    try:
        drv = RmdMotor(bus, timeout=0.5)  # (the probe at connect: a loaded machine's margin)
        assert drv.bus_state == "ACTIVE" and drv.protocol == "v1"
        sim.respond = False
        bus.forced_state = can.BusState.PASSIVE
        with pytest.raises(DeviceTimeout, match="bus state PASSIVE"):
            drv.read_multi_turn_angle()
        bus.forced_state = can.BusState.ERROR
        with pytest.raises(DeviceFault, match=r"ERROR \(bus-off\) when read multi-turn"):
            drv.read_multi_turn_angle()
        assert drv.bus_state == "ERROR"
    finally:
        sim.shutdown()
        bus.shutdown()
        bus_sim.shutdown()


def test_bus_state_name_of_a_backend_that_cannot_tell():
    class NoState:
        @property
        def state(self):
            raise NotImplementedError("not on this adaptor")

    assert rmd.bus_state_name(NoState()) == "unknown (NotImplementedError: not on this adaptor)"
    assert rmd.bus_state_name(None).startswith("unknown (AttributeError")


def test_v3_set_position_reply_feeds_the_controllers_encoder_unwrap(channel):
    """The controller unwraps MotorReply.encoder on the 14-bit scale: a V3 reply's 1 deg/LSB
    angle arrives on that scale."""
    drv, sim, model, clock, sniffer, buses = _pair(channel, "v3")
    try:
        model.set_angle_origin(100.0)
        r = drv.set_position(100.0, 360.0)
        assert r.angle_deg == 100.0 and r.encoder == rmd.degrees_to_counts(100.0)
    finally:
        _close(drv, sim, buses)
