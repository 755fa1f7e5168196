"""The pieces that put the simulated world behind the real drivers (configs/emulated.toml).

* a board that samples the world once per step (hardware.sim.board.StepSampler);
* a serial reader that hands the control loop its newest frame and counts the others
  (``SerialMagnetometerArray(latest=True)``), and a sensor watchdog that does not take
  the frames a late loop passed over for a gap in the stream;
* the real-time runner stepping a world on the wall clock (peers that run on it);
* the emulated arm: the real UR5 driver against the UR controller emulator, and the
  world's magnet where the emulated robot holds it.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for

from core.controller.config import ControllerConfig
from core.controller.controller import FrameWatchdog
from core.devices import ConfigError, DeviceTimeout
from core.types import MagFrame
from hardware import array_link as al
from hardware.sim.board import StepSampler

N = 4


class FakeWorld:
    def __init__(self):
        self.t = 0.0
        self.listeners = []
        self.array = FakeArray()

    def add_step_listener(self, f):
        self.listeners.append(f)

    def step(self, dt):
        self.t += dt
        self.array.value = self.t
        for f in self.listeners:
            f(self.t)


class FakeArray:
    def __init__(self):
        self.value = 0.0
        self.reads: list[str] = []

    def read_frame(self, timeout=None):
        self.reads.append(threading.current_thread().name)
        r = np.full((N, 3), self.value * 1e-6)
        return MagFrame(seq=len(self.reads), t=self.value, readings=r, valid=np.ones(N, bool))


def test_step_sampler_sends_one_frame_per_period_of_each_step_sampled_at_its_end():
    w = FakeWorld()
    src = StepSampler(w, period=0.01, timeout_s=0.05)
    first = src()  # power-on: the world as it stands
    assert first[0][0, 0] == 0.0
    with pytest.raises(DeviceTimeout):
        src()  # no step yet: stale, the board skips
    threading.current_thread().name = "loop"
    try:
        w.step(0.01)
        w.step(0.05)  # a late tick: five periods
    finally:
        threading.current_thread().name = "MainThread"
    out = [src() for _ in range(6)]
    # the field is read in the stepping thread, once per step, at its end
    assert w.array.reads[-2:] == ["loop", "loop"]
    stamps = [o[2] for o in out]
    assert np.all(np.diff(stamps) > 0)
    # the five frames of the long step are spread over it, all with its field
    assert all(o[0][0, 0] == pytest.approx(0.06e-6) for o in out[1:])
    gaps = np.diff(stamps[1:])
    # (equal to a nanosecond: the stamps are monotonic-clock seconds, whose resolution at
    # a machine's uptime of hours is ≈ 1e-11 s — a relative tolerance on gaps of a few µs
    # failed after 9 h of uptime)
    np.testing.assert_allclose(gaps, gaps[0], rtol=0, atol=1e-9)
    with pytest.raises(DeviceTimeout):
        src()


def test_step_sampler_rejects_a_bad_period():
    with pytest.raises(ValueError, match="period"):
        StepSampler(FakeWorld(), period=0.0)


def _frames(n, t0=0.0, period=0.01):
    return [al.encode_frame(k, int(round((t0 + k * period) * 1e6)),
                            np.zeros((N, 3), np.int16), np.zeros(N, np.uint8))
            for k in range(n)]


@pytest.mark.parametrize("latest", [False, True])
def test_a_reader_that_fell_behind_hands_over_the_newest_frame_and_counts_the_rest(latest):
    reader, writer = al.loopback_pair()
    arr = al.SerialMagnetometerArray(reader, sensor_positions=np.zeros((N, 3)),
                                     axis_map=np.eye(3), latest=latest, latency_s=0.0)
    try:
        for b in _frames(6):
            writer.write(b)
        wait_for(lambda: arr._frames.qsize() >= 6, 30, "the reader thread to decode the frames",
                 interval=0.002)
        f = arr.read_frame(timeout=1.0)
        if latest:
            assert f.seq == 5 and arr.superseded == 5
        else:
            assert f.seq == 0 and arr.superseded == 0
            assert [arr.read_frame(timeout=1.0).seq for _ in range(5)] == [1, 2, 3, 4, 5]
    finally:
        arr.close()
        writer.close()


def test_the_sensor_watchdog_counts_passed_over_frames_as_intervals_not_a_gap():
    cfg = ControllerConfig()
    wd = FrameWatchdog(cfg)

    def frame(seq, t):
        return MagFrame(seq=seq, t=t, readings=np.zeros((N, 3)), valid=np.ones(N, bool))

    assert wd.accept(frame(0, 0.0)) is None
    late = cfg.watchdog_timeout * 2  # one long tick: 2 watchdog timeouts later
    n_between = int(round(late / cfg.period)) - 1
    assert wd.accept(frame(1 + n_between, late), passed_over=n_between) is None
    # the same gap with nothing passed over is a gap in the stream
    wd2 = FrameWatchdog(cfg)
    wd2.accept(frame(0, 0.0))
    assert "sensor stream gap" in wd2.accept(frame(1, late))


class _Ctl:
    """A controller stand-in whose third tick is long (the runner's clock is tested)."""

    def __init__(self, config):
        self.config = config
        self.last_frame_fresh = True
        self.n = 0

    def tick(self, frame=None):
        from core.control_types import Snapshot  # noqa: F401 - the runner keeps tick_ms

        self.n += 1
        if self.n == 3:
            time.sleep(0.05)

        class S:
            tick_ms = 0.0

        return S()

    def device_fault(self, where, e):
        raise AssertionError(f"{where}: {e}")

    def safe_stop(self, *a, **k):
        pass


class _World:
    def __init__(self):
        self.dts: list[float] = []
        self.t = 0.0
        self.array = FakeArray()

    def step(self, dt):
        self.dts.append(dt)
        self.t += dt


@pytest.mark.parametrize("clock", ["sim", "wall"])
def test_the_runner_steps_a_wall_clock_world_by_the_time_that_passed(clock):
    from core.runner import RealtimeRunner

    cfg = ControllerConfig()
    world = _World()
    ctl = _Ctl(cfg)
    run = RealtimeRunner(ctl, world=world, period=cfg.period, world_clock=clock)
    with run:
        assert run.wait_ticks(6, timeout=60.0)
    if clock == "sim":
        assert set(world.dts[:6]) == {cfg.period}
    else:
        assert world.dts[0] == cfg.period
        assert world.dts[3] >= 0.05  # the step after the long tick spans it
        assert all(0 < d <= RealtimeRunner.MAX_WALL_STEP_S for d in world.dts)
        # the periods the long step spans are counted as passed over, not lost
        assert world.array.superseded >= 4
    with pytest.raises(ValueError, match="world_clock"):
        RealtimeRunner(ctl, world=world, world_clock="gps")


# -- the emulated arm -----------------------------------------------------------------------


def _toml(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, key", [
    ('[sim]\nur_emulator = "cb3"', "arm.backend"),
    ('[arm]\nbackend = "ur5"\nhost = "192.168.1.10"\n[sim]\nur_emulator = "cb3"', "loopback"),
    ('[arm]\nbackend = "ur5"\nhost = "auto"', "sim.ur_emulator"),
    ('[sim]\nur_emulator = "cb2"', "sim.ur_emulator"),
])
def test_emulator_configuration_errors_name_the_key(tmp_path, text, key):
    from hardware.config import load_config

    with pytest.raises(ConfigError, match=key):
        load_config(_toml(tmp_path, text))


def test_the_emulated_config_drives_the_world_through_the_real_driver():
    pytest.importorskip("rtde_control")
    from hardware.config import load_config
    from hardware.opening import open_devices
    from hardware.sim.emulated_arm import EmulatedArmView
    from hardware.ur5 import UR5Arm

    cfg = load_config("configs/emulated.toml")
    assert cfg.needs_world and cfg.sim.ur_emulator == "cb3"
    with open_devices(cfg, devices=["arm"]) as devs:
        arm, view = devs.arm, devs.world.arm
        assert isinstance(arm, UR5Arm) and isinstance(view, EmulatedArmView)
        assert devs.ur_emulator.alive() and arm.config.host.startswith("127.")
        s = arm.state()
        np.testing.assert_allclose(view.position, s.p_actuator, atol=1e-4)
        np.testing.assert_allclose(view.axis, s.axis, atol=1e-4)
        assert view.roll == pytest.approx(s.roll, abs=1e-4)
        target = np.asarray(s.p_actuator) + [0.01, 0.0, 0.0]
        arm.move_to(target, s.axis)
        view.refresh()  # the world's next chunk reads the robot where it went
        np.testing.assert_allclose(view.position, target, atol=1e-3)
        # the robot's safety state reaches the world's view
        devs.ur_emulator.inject("protective_stop")

        def stopped() -> bool:
            if view.state().status.protective_stop:
                return True
            view.refresh()
            return False

        wait_for(stopped, 30, "the world's view to see the protective stop", interval=0.005)
        emu = devs.ur_emulator
    assert not emu.alive()  # stopped with the devices


def test_the_fast_runner_refuses_a_wall_clock_emulator():
    from hardware.system import build_system

    with pytest.raises(ValueError, match="ur_emulator"):
        build_system("configs/emulated.toml", runner="fast")


def test_the_emulated_benchmark_defaults_to_the_repository_config():
    from bench import emulated

    assert emulated.CONFIG == Path(__file__).resolve().parents[1] / "configs" / "emulated.toml"
    assert emulated.CONFIG.is_file()


def test_the_emulated_benchmark_checks_its_arguments(capsys):
    from bench.cli import main

    assert main(["emulated", "--parts", "tracking,nonsense"]) == 2
    assert "--parts: unknown nonsense" in capsys.readouterr().err
    assert main(["emulated", "--session-s", "5"]) == 2  # below its 10 s
    assert "--session-s" in capsys.readouterr().err
    assert main(["emulated", "--config", "configs/sim.toml"]) == 2
    assert "sim.ur_emulator" in capsys.readouterr().err
    assert main(["emulated", "--alignment-s", "1"]) == 2  # below its 5 s
    assert "--alignment-s" in capsys.readouterr().err


@pytest.mark.timing
def test_the_alignment_part_pairs_frames_with_the_actuator_of_their_sampling(tmp_path):
    """On configs/emulated.toml (the array over a pty, the arm through ur_rtde to the
    emulator): frames arrive late, and on the frames read a step or more after their
    sampling the moment each was fitted with is nearer the world's at its sampling than
    the reading tick's own state (turned on by a step) would be. (Frames read in their
    own tick have the tick's state: there the two are alike, and their medians over all
    frames are a coin toss.)"""
    import json

    from bench.cli import main

    # a copy of the config: the session's self-calibration is saved next to it (here, in
    # tmp_path), not next to the repository's, where a later session would start from it
    config = tmp_path / "emulated.toml"
    config.write_text((Path(__file__).resolve().parents[1] / "configs" / "emulated.toml")
                      .read_text())
    out = tmp_path / "a.json"
    assert main(["emulated", "--config", str(config), "--parts", "alignment",
                 "--alignment-s", "8", "--json", str(out)]) == 0
    a = json.loads(out.read_text())["alignment"]
    assert a["frames"] > 50, a
    assert a["frame_age_ms"]["p50"] > 0  # late, as over any real link
    if a["late_frames"] >= 10:
        assert a["late_aligned_deg_mean"] < a["late_tick_state_deg_mean"], a
    assert a["aligned_deg"]["p50"] < 2.0, a


# -- the motor's direction and zero against eq. (2), through the array ----------------------


class _Skewed:
    """A motor whose reported angle is ``sign``·physical + ``offset`` (deg): a drive
    mounted reversed, or a magnet turned in its holder."""

    def __init__(self, motor, sign=1.0, offset=0.0):
        self.m, self.sign, self.offset = motor, sign, offset

    def read_multi_turn_angle(self):
        return self.sign * self.m.read_multi_turn_angle() + self.offset

    def set_position(self, deg, dps):
        return self.m.set_position((deg - self.offset) / self.sign, dps)

    def __getattr__(self, name):
        return getattr(self.m, name)


@pytest.mark.parametrize("sign, offset, ok", [(1.0, 0.0, True), (-1.0, 0.0, False),
                                              (1.0, 30.0, False)])
def test_the_direction_check_finds_a_reversed_motor_and_a_turned_magnet(sign, offset, ok):
    from hardware.config import SystemConfig
    from hardware.motor_check import direction_check
    from hardware.opening import open_devices

    with open_devices(SystemConfig()) as devs:
        devs.motor.run()
        devs.motor = _Skewed(devs.motor, sign, offset)
        res = direction_check(devs, frames=5, wait=devs.world.step)
    assert res["ok"] is ok and res["sign"] == (1 if sign > 0 else -1)
    if sign > 0:
        # the fitted moment's north sits ``offset`` behind where eq. (2) puts it
        assert res["zero_offset_deg"] == pytest.approx(-offset, abs=3.0)
        # the moment's size: the 50 mm N42 sphere, ≈ 67 A·m² (core.magnetics)
        assert all(50 < r["moment_Am2"] < 85 for r in res["angles"])
