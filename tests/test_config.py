"""Configuration: parsing, errors naming the key, backend registry, device construction."""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from helpers_ur import FakeControl, FakeDashboard, FakeReceive, FakeRobot, start_pose

from hardware.base import ConfigError, DeviceUnavailable
from hardware.config import (
    BACKENDS,
    SystemConfig,
    backend_class,
    load_config,
)
from hardware.opening import open_devices
from hardware.rmd import RmdMotor

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def write(tmp_path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_defaults_are_all_sim():
    c = load_config(None)
    assert (c.arm.backend, c.motor.backend, c.array.backend) == ("sim", "sim", "sim")
    assert c.needs_world
    assert c.motor.bitrate == 1_000_000 and c.limits.reach_m == 0.85


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    load_config(path)


def test_shipped_configs_parse():
    sim = load_config(CONFIGS / "sim.toml")
    assert sim.arm.backend == "sim" and sim.sim.tube == "colon155"  # the loose pig colon
    assert load_config(CONFIGS / "phantom.toml").sim.tube == "phantom"  # one flag away
    hw = load_config(CONFIGS / "example-hardware.toml")
    assert (hw.arm.backend, hw.motor.backend, hw.array.backend) == ("ur5", "rmd", "serial")
    assert hw.motor.channel == "can0" and hw.motor.interface == "socketcan"
    np.testing.assert_allclose(hw.arm.T_bed_base[:3, 3], [-0.55, 0.0, 0.0])
    T = hw.arm.T_flange_magnet
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.085])
    np.testing.assert_allclose(T[:3, 0], [0, 0, 1], atol=1e-12)
    assert not hw.needs_world


def test_transform_rpy(tmp_path):
    c = load_config(write(tmp_path, """
[arm.base_in_bed]
position_m = [1.0, 2.0, 3.0]
rpy_deg = [0.0, 0.0, 90.0]
"""))
    T = c.arm.T_bed_base
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # yaw 90°
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])


@pytest.mark.parametrize(
    "text, key, allowed",
    [
        ('[arm]\nbackend = "ur10"', "arm.backend", "sim, ur5"),
        ('[motor]\nbackend = "odrive"', "motor.backend", "sim, rmd"),
        ('[array]\nbackend = "usb"', "array.backend", "sim, serial"),
        ('[motor]\nmotor_id = 40', "motor.motor_id", "1…32"),
        ('[motor]\ninterface = "can"', "motor.interface", "socketcan"),
        ('[motor]\ntimeout_s = -1', "motor.timeout_s", "(0.0"),
        ('[arm]\ngain = 50', "arm.gain", "[100.0, 2000.0]"),
        ('[arm]\nlookahead_time_s = 0.5', "arm.lookahead_time_s", "[0.03, 0.2]"),
        ('[limits]\nreach_m = 2.0', "limits.reach_m", "0.85"),
        ('[limits]\nworkspace_min_m = [0, 0]', "limits.workspace_min_m", "3 finite numbers"),
        ('[sim]\narray_via_link = 1', "sim.array_via_link", "true or false"),
        ('[array]\naxis_map = "xyz"', "array.axis_map", "ak8963_in_mpu9250, identity"),
        ('[motor]\nprotocol = "v2"', "motor.protocol", "auto, v1, v3"),
        ('[motor]\ncomm_timeout_ms = -1', "motor.comm_timeout_ms", "60000"),
        ('[sim]\nmotor_protocol = "auto"', "sim.motor_protocol", "v1, v3"),
        ('[array]\nlatency_ms = -1', "array.latency_ms", "[0.0, 255.0]"),
        ('[array]\nreopen_interval_s = 0', "array.reopen_interval_s", "(0.0, 60.0]"),
        ('[sim]\narray_link = "usb"', "sim.array_link", "direct, socket, pty"),
        ('[sim]\narray_via_link = true\narray_link = "direct"', "sim.array_via_link",
         'array_link = "socket"'),
    ],
)
def test_bad_values_name_key_value_and_allowed(tmp_path, text, key, allowed):
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, text))
    msg = str(ei.value)
    assert key in msg and allowed in msg


def test_unknown_keys_are_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown key arm\.hots .*allowed keys.*host"):
        load_config(write(tmp_path, '[arm]\nhots = "x"'))
    with pytest.raises(ConfigError, match=r"arm\.base_in_bed\.xyz"):
        load_config(write(tmp_path, "[arm.base_in_bed]\nxyz = [0, 0, 0]"))
    with pytest.raises(ConfigError, match="top-level"):
        load_config(write(tmp_path, "[robot]\nx = 1"))


def test_inconsistent_limits(tmp_path):
    with pytest.raises(ConfigError, match=r"workspace_min_m\[2\]"):
        load_config(write(tmp_path, "[limits]\nworkspace_min_m = [0, 0, 1]\n"
                                    "workspace_max_m = [1, 1, 0.5]"))
    with pytest.raises(ConfigError, match="move_speed_m_s"):
        load_config(write(tmp_path, "[arm]\nmove_speed_m_s = 0.5\n"))
    with pytest.raises(ConfigError, match="zero_dir"):
        load_config(write(tmp_path, "[arm.magnet_in_flange]\nmotor_axis = [0, 0, 1]\n"
                                    "zero_dir = [0, 0, 2]"))


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[arm\n"))


def test_relative_files_resolve_against_the_config(tmp_path):
    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "c.npz").write_bytes(b"")
    c = load_config(write(tmp_path, '[array]\ncalibration_file = "cal/c.npz"'))
    assert c.array.calibration_file == tmp_path.resolve() / "cal" / "c.npz"


@pytest.mark.parametrize("key", ["layout_file", "calibration_file", "background_file"])
def test_a_missing_file_names_the_key_and_the_resolved_path(tmp_path, key):
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, f'[array]\nbackend = "serial"\n{key} = "nope/x.npz"'))
    msg = str(ei.value)
    assert f"array.{key}" in msg and "does not exist" in msg
    assert str(tmp_path.resolve() / "nope" / "x.npz") in msg
    with pytest.raises(ConfigError, match=f"array.{key} = '.' is a directory"):
        load_config(write(tmp_path, f'[array]\n{key} = "."'))


@pytest.mark.parametrize(
    "text, key, backend",
    [
        ('[arm]\nhost = "10.1.2.3"', "arm.host", "ur5"),
        ('[motor]\ninterface = "slcan"', "motor.interface", "rmd"),
        ('[motor]\nchannel = "can1"', "motor.channel", "rmd"),
        ('[motor]\nbitrate = 500000', "motor.bitrate", "rmd"),
        ('[array]\nport = "/dev/ttyUSB0"', "array.port", "serial"),
        ('[array]\nbaud = 115200', "array.baud", "serial"),
    ],
)
def test_real_device_keys_without_a_backend_are_errors(tmp_path, text, key, backend):
    """A real device's address without ``backend``: not silently the simulated device."""
    dev = key.split(".")[0]
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, text))
    msg = str(ei.value)
    assert msg.startswith(f'{key} is set but {dev}.backend is "sim" (default)')
    assert f'set {dev}.backend = "{backend}"' in msg
    # an explicit backend (sim or real) is the user's choice: no error
    c = load_config(write(tmp_path, f'{text}\nbackend = "sim"'))
    assert getattr(c, dev).backend == "sim"
    c = load_config(write(tmp_path, f'{text}\nbackend = "{backend}"'))
    assert getattr(c, dev).backend == backend


def test_registry_imports_lazily():
    assert backend_class("motor", "rmd") is RmdMotor
    with pytest.raises(ConfigError, match="allowed values are sim, ur5"):
        backend_class("arm", "kuka")
    assert set(BACKENDS) == {"arm", "motor", "array"}


# -- devices ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world():
    from hardware.sim.world import SimWorld

    return SimWorld(tube="straight", seed=0)


def test_all_sim_devices_share_the_world(world):
    with open_devices(SystemConfig(), world=world) as devs:
        assert devs.world is world
        assert devs.arm is world.arm and devs.array is world.array
        assert isinstance(devs.motor, RmdMotor)  # the real driver over a virtual bus
        world.motor_model.set_angle_origin(33.0)
        assert devs.motor.read_multi_turn_angle() == pytest.approx(33.0)
        devs.motor.set_speed(90.0)
        world.step(0.5)
        assert world.motor_model.angle_deg == pytest.approx(33.0 + 90 * 0.5, abs=2.0)
    assert devs.closed
    devs.close()  # twice-safe
    assert not devs.peers[0].sim.running  # the simulated motor's thread ended


def test_open_subset_of_devices(world):
    with open_devices(SystemConfig(), devices=["motor"], world=world) as devs:
        assert devs.arm is None and devs.array is None and devs.motor is not None
    with pytest.raises(ConfigError, match="unknown device"):
        open_devices(SystemConfig(), devices=["gripper"])


def test_array_via_link_uses_the_real_reader(tmp_path, world):
    from hardware.array_link import SerialMagnetometerArray

    c = load_config(write(tmp_path, "[sim]\narray_via_link = true"))
    with open_devices(c, devices=["array"], world=world) as devs:
        assert isinstance(devs.array, SerialMagnetometerArray)
        f = devs.array.read_frame(timeout=2.0)
        assert f.readings.shape == (80, 3) and f.valid.any()


def test_array_link_spellings_agree(tmp_path):
    c = load_config(write(tmp_path, "[sim]\narray_via_link = true"))
    assert (c.sim.array_link, c.sim.array_via_link) == ("socket", True)
    c = load_config(write(tmp_path, '[sim]\narray_link = "pty"'))
    assert (c.sim.array_link, c.sim.array_via_link) == ("pty", True)
    c = load_config(write(tmp_path, '[sim]\narray_link = "direct"\narray_via_link = false'))
    assert (c.sim.array_link, c.sim.array_via_link) == ("direct", False)
    c = load_config(write(tmp_path, '[array]\nlatency_ms = 1\nreopen_interval_s = 2.0'))
    assert (c.array.latency_ms, c.array.reopen_interval_s) == (1.0, 2.0)


def test_array_link_pty_runs_the_serial_driver_over_a_pty(world, tmp_path):
    """sim.array_link = "pty": the real serial driver (pyserial) on a pty to the simulated
    board of the world's array, one frame per world step; closing the devices closes the
    pty and its name."""
    import os

    from hardware.array_link import SerialMagnetometerArray
    from hardware.sim.board import PtyBoard

    c = load_config(write(tmp_path, '[array]\nlatency_ms = 16\n[sim]\narray_link = "pty"'))
    assert c.sim.array_link == "pty" and c.array.latency_ms == 16.0
    with open_devices(c, devices=["array"], world=world) as devs:
        arr = devs.array
        assert isinstance(arr, SerialMagnetometerArray) and arr.latency_s == 0.016
        (board,) = [p for p in devs.peers if isinstance(p, PtyBoard)]
        assert arr.port == board.port and os.path.islink(board.port)
        f = arr.read_frame(timeout=5.0)
        assert f.readings.shape == (80, 3) and f.valid.any()
        assert arr.latest  # the control loop acts on the newest frame
        # the board sends when the world has stepped: a new field, a new frame
        world.step(0.01)
        g = arr.read_frame(timeout=5.0)
        assert g.seq > f.seq and g.t > f.t
        assert arr.stats.link_drops == 0
    assert arr.closed and not os.path.lexists(board.port) and not board.connected


def test_serial_backend_on_a_pty_board(tmp_path):
    from hardware.array_link import AK8963_IN_MPU9250
    from hardware.sim.board import PtyBoard

    b = np.full((80, 3), 30e-6)
    with PtyBoard(lambda: (b, np.ones(80, bool)), AK8963_IN_MPU9250, n_sensors=80) as board:
        board.start()
        c = load_config(write(tmp_path, f'[array]\nbackend = "serial"\nport = "{board.port}"\n'
                                        "latency_ms = 1\nreopen_interval_s = 0.2"))
        with open_devices(c, devices=["array"]) as devs:
            arr = devs.array
            assert (arr.port, arr.latency_s, arr.reopen_interval_s) == (board.port, 0.001, 0.2)
            f = arr.read_frame(timeout=5.0)
            np.testing.assert_allclose(f.readings, b, atol=0.15e-6)


def test_mixed_config_real_driver_on_virtual_can(tmp_path, world):
    from hardware.sim import SimRmdMotor

    ch = f"test-cfg-{uuid.uuid4().hex[:8]}"
    c = load_config(write(tmp_path, f'[motor]\nbackend = "rmd"\ninterface = "virtual"\n'
                                    f'channel = "{ch}"\nmotor_id = 4'))
    peer_bus = can.Bus(interface="virtual", channel=ch)
    peer = SimRmdMotor(peer_bus, motor_id=4)
    try:
        with open_devices(c, world=world) as devs:
            assert devs.arm is world.arm
            assert devs.motor.motor_id == 4
            assert devs.motor.read_status().temperature == 30
    finally:
        peer.shutdown()
        peer_bus.shutdown()


def test_unreachable_devices_name_the_setting(tmp_path):
    c = load_config(write(tmp_path, '[array]\nbackend = "serial"\nport = "/dev/nonexistent-rrma"'))
    with pytest.raises(DeviceUnavailable, match=r"array\.port='/dev/nonexistent-rrma'"):
        open_devices(c, devices=["array"])
    c = load_config(write(tmp_path, '[motor]\nbackend = "rmd"\ninterface = "socketcan"\n'
                                    'channel = "rrmacan9"'))
    with pytest.raises(DeviceUnavailable, match=r"motor\.channel='rrmacan9'"):
        open_devices(c, devices=["motor"])


def test_failure_closes_what_was_opened(tmp_path, world):
    c = load_config(write(tmp_path, '[array]\nbackend = "serial"\nport = "/dev/nonexistent-rrma"'))
    opened = []
    import hardware.opening as hc

    real = hc._open_motor

    def spy(config, devs):
        m = real(config, devs)
        opened.append((m, devs))
        return m

    hc._open_motor = spy
    try:
        with pytest.raises(DeviceUnavailable):
            open_devices(c, world=world)
    finally:
        hc._open_motor = real
    (motor, devs), = opened
    assert motor.closed and devs.closed


def test_bad_calibration_file_names_the_key(tmp_path, world):
    np.savez(tmp_path / "cal.npz", offset=np.zeros((3, 3)), gain=np.zeros((3, 3, 3)))
    c = load_config(write(tmp_path, '[array]\nbackend = "serial"\ncalibration_file = "cal.npz"'))
    with pytest.raises(ConfigError, match=r"array\.calibration_file"):
        open_devices(c, devices=["array"])


def test_mixed_real_arm_and_sim_devices_construct(tmp_path, world, monkeypatch):
    import hardware.ur5 as ur5

    c = load_config(write(tmp_path, '[arm]\nbackend = "ur5"\nhost = "10.1.2.3"\n'))
    robot = FakeRobot(start_pose(c.arm))
    monkeypatch.setattr(ur5, "_default_control", lambda h, f: FakeControl(robot, h, f))
    monkeypatch.setattr(ur5, "_default_receive", lambda h, f: FakeReceive(robot, h, f))
    monkeypatch.setattr(ur5, "_default_dashboard", FakeDashboard)
    with open_devices(c, world=world) as devs:
        assert isinstance(devs.arm, ur5.UR5Arm) and devs.array is world.array
        assert devs.arm.state().status.ok
    assert ("control", "10.1.2.3", -1.0) in robot.hosts
    assert [k[0] for k in robot.calls].count("stopScript") == 1  # closed safely


def test_sim_package_exports_lazily():
    import hardware.sim as hs

    assert hs.SimRmdMotor.__module__ == "hardware.sim.rmd"
    assert hs.SimulatedBoard.__module__ == "hardware.array_link"
    assert hs.PtyBoard.__module__ == "hardware.sim.board"
    with pytest.raises(AttributeError, match="no attribute"):
        hs.NoSuchThing  # noqa: B018


# -- [motor] protocol, [sim] motor_protocol, CAN bitrate readback -----------------------------


def test_motor_protocol_keys(tmp_path):
    c = load_config(None)
    assert (c.motor.protocol, c.motor.comm_timeout_ms, c.sim.motor_protocol) == ("auto", 100, "v1")
    c = load_config(write(tmp_path, '[motor]\nbackend = "rmd"\nprotocol = "v3"\n'
                                    'comm_timeout_ms = 250'))
    assert (c.motor.protocol, c.motor.comm_timeout_ms) == ("v3", 250)
    with pytest.raises(ConfigError, match=r"motor.protocol = 'v1' .*sim.motor_protocol = 'v3'"):
        load_config(write(tmp_path, '[motor]\nprotocol = "v1"\n[sim]\nmotor_protocol = "v3"'))
    from hardware import rmd
    from hardware.config import RMD_PROTOCOLS, SIM_MOTOR_PROTOCOLS
    from hardware.sim.rmd import SIM_PROTOCOLS

    assert RMD_PROTOCOLS == rmd.PROTOCOLS and SIM_MOTOR_PROTOCOLS == SIM_PROTOCOLS


@pytest.mark.parametrize("motor_protocol", ["auto", "v3"])
def test_emulated_config_runs_the_driver_against_a_simulated_v3_drive(tmp_path, world,
                                                                        motor_protocol):
    c = load_config(write(tmp_path, f'[motor]\nprotocol = "{motor_protocol}"\n'
                                    '[sim]\nmotor_protocol = "v3"'))
    with open_devices(c, devices=["motor"], world=world) as devs:
        m, sim = devs.motor, devs.motor_link.sim
        assert isinstance(m, RmdMotor) and (m.protocol, sim.protocol) == ("v3", "v3")
        assert m.reply_ids == (0x241,) and sim.comm_timeout_ms == 100
        m.run()
        m.set_position(30.0, 360.0)
        assert abs(m.read_multi_turn_angle() - world.motor_model.angle_deg) < 0.01
        assert 0x88 not in sim.commands_seen and 0xB3 in sim.commands_seen


def test_real_driver_config_passes_protocol(tmp_path, world):
    from hardware.sim import SimRmdMotor

    ch = f"test-cfg-{uuid.uuid4().hex[:8]}"
    c = load_config(write(tmp_path, f'[motor]\nbackend = "rmd"\ninterface = "virtual"\n'
                                    f'channel = "{ch}"\nmotor_id = 3\ncomm_timeout_ms = 0'))
    peer_bus = can.Bus(interface="virtual", channel=ch)
    peer = SimRmdMotor(peer_bus, motor_id=3, protocol="v3")
    try:
        with open_devices(c, devices=["motor"], world=world) as devs:
            assert devs.motor.protocol == "v3" and devs.motor.comm_timeout_ms is None
            assert "virtual" in devs.motor.bitrate_check
            assert devs.motor.bus_state == "ACTIVE"
    finally:
        peer.shutdown()
        peer_bus.shutdown()


# ``ip -details -json link show can0`` of a gs_usb adaptor at 1 Mbit/s (iproute2 6.x), cut
IP_JSON_1M = """[{"ifindex":4,"ifname":"can0","flags":["NOARP","UP","LOWER_UP","ECHO"],
"mtu":16,"qdisc":"pfifo_fast","operstate":"UP","linkmode":"DEFAULT","group":"default",
"txqlen":10,"link_type":"can","promiscuity":0,"min_mtu":0,"max_mtu":0,
"linkinfo":{"info_kind":"can","info_data":{"ctrlmode":[],"state":"ERROR-ACTIVE",
"berr_counter":{"tx":0,"rx":0},"restart_ms":0,"bittiming":{"bitrate":1000000,
"sample_point":"0.875","tq":12,"prop_seg":34,"phase_seg1":35,"phase_seg2":10,"sjw":1,
"brp":1},"bittiming_const":{"name":"gs_usb","tseg1":{"min":1,"max":16},"tseg2":{"min":1,
"max":8},"sjw":{"min":1,"max":4},"brp":{"min":1,"max":1024},"brp_inc":1},
"clock":80000000}},"num_tx_queues":1,"num_rx_queues":1}]"""
# the same interface, text output, brought up at 500 kbit/s
IP_TEXT_500K = ("4: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 qdisc pfifo_fast state UP mode "
                "DEFAULT group default qlen 10\n") + """\
    link/can  promiscuity 0 allmulti 0 minmtu 0 maxmtu 0
    can state ERROR-ACTIVE (berr-counter tx 0 rx 0) restart-ms 0
\t  bitrate 500000 sample-point 0.875
\t  tq 25 prop-seg 34 phase-seg1 35 phase-seg2 10 sjw 1 brp 2
\t  gs_usb: tseg1 1..16 tseg2 1..8 sjw 1..4 brp 1..1024 brp_inc 1
\t  clock 80000000 numtxqueues 1 numrxqueues 1"""
# CAN FD: the data phase's dbitrate must not be taken for the bitrate
IP_TEXT_FD = """    can <FD> state ERROR-ACTIVE restart-ms 0
\t  bitrate 1000000 sample-point 0.800
\t  dbitrate 5000000 dsample-point 0.750"""
# an interface that is down and was never given a bitrate: no bittiming at all
IP_JSON_UNSET = """[{"ifindex":5,"ifname":"can1","link_type":"can",
"linkinfo":{"info_kind":"can","info_data":{"ctrlmode":[],"state":"STOPPED",
"restart_ms":0,"clock":80000000}}}]"""


def test_bitrate_readback_parsing():
    from hardware.opening import parse_ip_link_bitrate

    assert parse_ip_link_bitrate(IP_JSON_1M) == 1_000_000
    assert parse_ip_link_bitrate(IP_TEXT_500K) == 500_000
    assert parse_ip_link_bitrate(IP_TEXT_FD) == 1_000_000
    assert parse_ip_link_bitrate("dbitrate 2000000") is None
    assert parse_ip_link_bitrate(IP_JSON_UNSET) is None
    assert parse_ip_link_bitrate('[{"ifname":"lo","link_type":"loopback"}]') is None
    assert parse_ip_link_bitrate("") is None


class FakeRun:
    def __init__(self, stdout="", returncode=0, stderr="", exc=None):
        self.stdout, self.returncode, self.stderr, self.exc = stdout, returncode, stderr, exc
        self.calls = []

    def __call__(self, cmd, **kw):
        self.calls.append(cmd)
        if self.exc is not None:
            raise self.exc
        import subprocess

        return subprocess.CompletedProcess(cmd, self.returncode, self.stdout, self.stderr)


def test_bitrate_mismatch_is_refused_with_the_fix():
    from hardware.config import MotorConfig
    from hardware.opening import check_can_bitrate

    cfg = MotorConfig(backend="rmd", interface="socketcan", channel="can0", bitrate=1_000_000)
    run = FakeRun(IP_TEXT_500K)
    with pytest.raises(DeviceUnavailable) as ei:
        check_can_bitrate(cfg, run)
    msg = str(ei.value)
    assert "can0 runs at 500000 bit/s" in msg and "motor.bitrate = 1000000" in msg
    assert ("sudo ip link set can0 down && sudo ip link set can0 type can bitrate 1000000 "
            "&& sudo ip link set can0 up") in msg
    assert run.calls == [["ip", "-details", "-json", "link", "show", "can0"]]
    assert check_can_bitrate(cfg, FakeRun(IP_JSON_1M)).startswith("1000000 bit/s, read back")
    # where it cannot be read, say so (and open the bus anyway: python-can will fail if
    # the interface is missing)
    assert "shows no CAN bit timing" in check_can_bitrate(cfg, FakeRun(IP_JSON_UNSET))
    assert "exited 1: Device \"can0\" does not exist." in check_can_bitrate(
        cfg, FakeRun(returncode=1, stderr='Device "can0" does not exist.'))
    assert "iproute2" in check_can_bitrate(cfg, FakeRun(exc=FileNotFoundError("ip")))
    virtual = MotorConfig(backend="rmd", interface="virtual", channel="x")
    assert check_can_bitrate(virtual, FakeRun(exc=AssertionError("not called"))) == \
        "not readable: python-can's virtual interface has no bit timing"
    pcan = MotorConfig(backend="rmd", interface="pcan", channel="PCAN_USBBUS1")
    assert "set by python-can's pcan backend" in check_can_bitrate(pcan, FakeRun())


def test_devices_close_stops_the_arm_first_and_logs_every_failure(caplog):
    """Devices.close: the arm is stopped before anything else; a device that fails to
    close is logged and named in close_errors, and the rest is closed all the same."""
    from hardware.config import SystemConfig
    from hardware.opening import Devices

    order: list[str] = []

    class Dev:
        def __init__(self, name, fail=None):
            self.name, self.fail = name, fail

        def stop(self):
            order.append(f"{self.name}.stop")

        def close(self):
            order.append(f"{self.name}.close")
            if self.fail:
                raise self.fail

    class Bus:
        channel_info = "virtual vcan-test"

        def shutdown(self):
            order.append("bus.shutdown")
            raise OSError("already gone")

    devs = Devices(SystemConfig(), arm=Dev("arm"), motor=Dev("motor", RuntimeError("CAN timeout")),
                   array=Dev("array"), buses=[Bus()])
    with caplog.at_level("ERROR", logger="hardware.opening"):
        devs.close()
        devs.close()  # twice-safe
    assert order == ["arm.stop", "motor.close", "arm.close", "array.close", "bus.shutdown"]
    assert devs.close_errors == ["motor close: RuntimeError: CAN timeout",
                                 "CAN bus virtual vcan-test shutdown: OSError: already gone"]
    assert "motor close failed: RuntimeError: CAN timeout" in caplog.text
