"""Configuration: parsing, errors naming the key, backend registry, device construction."""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from hardware.base import ConfigError, DeviceUnavailable
from hardware.config import (
    BACKENDS,
    SystemConfig,
    backend_class,
    load_config,
    open_devices,
)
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


def test_emulated_config_runs_the_serial_driver_over_a_pty(world):
    """configs/emulated.toml: the real serial driver (pyserial) on a pty to the simulated
    board of the world's array; closing the devices closes the pty and its name."""
    import os

    from hardware.array_link import SerialMagnetometerArray
    from hardware.sim.board import PtyBoard

    c = load_config(CONFIGS / "emulated.toml")
    assert c.sim.array_link == "pty" and c.array.latency_ms == 16.0
    with open_devices(c, devices=["array"], world=world) as devs:
        arr = devs.array
        assert isinstance(arr, SerialMagnetometerArray) and arr.latency_s == 0.016
        (board,) = [p for p in devs.peers if isinstance(p, PtyBoard)]
        assert arr.port == board.port and os.path.islink(board.port)
        f = arr.read_frame(timeout=5.0)
        assert f.readings.shape == (80, 3) and f.valid.any()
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
    import hardware.config as hc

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

    try:
        from test_ur5 import FakeControl, FakeReceive, FakeRobot, start_pose
    except ImportError:  # tests/ as a package
        from tests.test_ur5 import FakeControl, FakeReceive, FakeRobot, start_pose

    c = load_config(write(tmp_path, '[arm]\nbackend = "ur5"\nhost = "10.1.2.3"\n'))
    robot = FakeRobot(start_pose(c.arm))
    monkeypatch.setattr(ur5, "_default_control", lambda h, f: FakeControl(robot, h, f))
    monkeypatch.setattr(ur5, "_default_receive", lambda h, f: FakeReceive(robot, h, f))
    with open_devices(c, world=world) as devs:
        assert isinstance(devs.arm, ur5.UR5Arm) and devs.array is world.array
        assert devs.arm.state().status.ok
    assert ("control", "10.1.2.3", 125.0) in robot.hosts
    assert [k[0] for k in robot.calls].count("stopScript") == 1  # closed safely


def test_sim_package_exports_lazily():
    import hardware.sim as hs

    assert hs.SimRmdMotor.__module__ == "hardware.sim.rmd"
    assert hs.SimulatedBoard.__module__ == "hardware.array_link"
    assert hs.PtyBoard.__module__ == "hardware.sim.board"
    with pytest.raises(AttributeError, match="no attribute"):
        hs.NoSuchThing  # noqa: B018
