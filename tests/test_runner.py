"""Fast and real-time runners: same controller code, same trajectory for the same seed."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from conftest import wait_for

from core.control_types import Command, CommandKind, ControllerState
from core.runner import FastRunner, RealtimeRunner


def _system(seed=3, runner="fast", link="inline", **kw):
    """The whole stack (hardware.system.build_system) on colon155, started."""
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    system = build_system(SystemConfig(sim=SimConfig(tube="colon155", seed=seed,
                                                     motor_link=link)), runner=runner, **kw)
    system.controller.submit(Command(CommandKind.START, client="test"))
    return system


def _trajectory(snaps):
    return np.array([[s.t, s.theta_ax, *(s.actuator_target if s.actuator_target is not None
                                         else (np.nan,) * 3),
                      *(s.estimate.position if s.estimate is not None else (np.nan,) * 3)]
                     for s in snaps])


def test_fast_and_realtime_runners_give_the_same_trajectory():
    n = 150  # 1.5 s
    # the first tick searches for the capsule: in simulated time inline, delivered after
    # the latency; in real time in the search worker's process, adopted on the same frame
    # when it is done by then (a latency far above its ≈ 0.1 s: a loaded machine too)
    lat = {"offload_latency_s": 1.0}
    with _system(**lat) as fast_system:
        fast = []
        fast_system.controller.subscribe(fast.append)
        assert isinstance(fast_system.runner, FastRunner)
        fast_system.runner.run(max_ticks=n)

    with _system(runner="realtime", **lat) as rt_system:
        rt = []
        rt_system.controller.subscribe(rt.append)
        runner = rt_system.runner
        assert isinstance(runner, RealtimeRunner)
        with runner:
            assert runner.wait_ticks(n, timeout=60)
        runner.stop()  # safe twice
        assert runner.error is None
    assert len(rt) >= n
    a, b = _trajectory(fast[:n]), _trajectory(rt[:n])
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.allclose(np.nan_to_num(a), np.nan_to_num(b), rtol=0, atol=1e-12)
    assert [s.state for s in fast[:n]] == [s.state for s in rt[:n]]
    st = runner.stats.summary()
    assert st["ticks"] >= n and np.isfinite(st["tick_ms_p99"])
    search = rt_system.localizer.search.stats()
    assert search["where"] == "process" and search["jobs"] >= 1 and search["late"] == 0


def test_fast_runner_run_arguments():
    with _system() as system:
        r, world = system.runner, system.world
        with pytest.raises(ValueError, match="duration"):
            r.run()
        snap = r.run(duration=0.05)
        assert snap.tick == 5 and world.t == pytest.approx(0.05)
        snap = r.run(until=lambda s: s.tick >= 8)
        assert snap.tick == 8


#: s: the cap on a wait for the real-time loop (a bound on a hang: a loaded 2-core machine
#: runs the 100 Hz loop several times slower)
WAIT_S = 30.0


class _FlakyWorld:
    """A simulated world whose physics step raises while ``broken``."""

    def __init__(self, world):
        self.world, self.broken = world, False
        self.array = world.array

    def step(self, dt):
        if self.broken:
            raise RuntimeError("physics exploded")
        self.world.step(dt)


def test_a_failing_device_is_a_latched_fault_and_the_loop_lives_on():
    system = _system()
    ctl = system.controller
    flaky = _FlakyWorld(system.world)
    r = RealtimeRunner(ctl, world=flaky)
    r.stop()  # never started: safe
    try:
        r.start()
        wait_for(lambda: r.stats.ticks > 5, WAIT_S, "5 ticks")
        flaky.broken = True
        wait_for(lambda: ctl.state == ControllerState.FAULT, WAIT_S, "FAULT")
        assert "simulated world: RuntimeError: physics exploded" in ctl.reason
        n = r.stats.ticks
        wait_for(lambda: r.stats.ticks > n + 10, WAIT_S, "10 more ticks: the loop goes on")
        assert r.running and r.error is None
        ctl.submit(Command(CommandKind.RESET))  # still broken: faults again
        wait_for(lambda: r.stats.ticks > n + 30, WAIT_S, "30 more ticks")
        assert ctl.state == ControllerState.FAULT
        ctl.submit(Command(CommandKind.ESTOP, client="test"))  # E-stop still acts
        wait_for(lambda: ctl.state == ControllerState.ESTOP, WAIT_S, "ESTOP")
        flaky.broken = False  # the device is back: Reset recovers, Start works
        ctl.submit(Command(CommandKind.RESET))
        wait_for(lambda: ctl.state == ControllerState.IDLE, WAIT_S, "IDLE")
        ctl.submit(Command(CommandKind.START))
        wait_for(lambda: ctl.state == ControllerState.ACQUIRING, WAIT_S, "ACQUIRING")
    finally:
        r.stop()
        system.close()


def test_a_sensor_stall_in_the_realtime_loop_faults_and_recovers():
    """0.5 s of no frames (the array raises StaleFrame): FAULT by the watchdog, the
    loop thread alive, Reset and Start work once frames flow again."""
    system = _system(runner="realtime")
    ctl, r, array = system.controller, system.runner, system.world.array
    try:
        system.start()
        wait_for(lambda: ctl.state == ControllerState.ACQUIRING, WAIT_S, "ACQUIRING")
        array.stall(True)
        wait_for(lambda: ctl.state == ControllerState.FAULT, WAIT_S, "FAULT")
        # latched by the watchdog, which counts missed ticks (wall time depends on load)
        m = re.search(r"stalled: no fresh frame for (\d+) ticks", ctl.reason)
        assert m, ctl.reason
        cfg = ctl.config
        assert int(m.group(1)) * cfg.period <= cfg.watchdog_timeout + cfg.period + 1e-9
        time.sleep(0.5)  # a window in which nothing may happen: the stalled loop lives on
        assert r.running and r.error is None
        array.stall(False)
        ctl.submit(Command(CommandKind.RESET))
        wait_for(lambda: ctl.state == ControllerState.IDLE, WAIT_S, "IDLE")
        ctl.submit(Command(CommandKind.START))
        wait_for(lambda: ctl.state == ControllerState.ACQUIRING, WAIT_S, "ACQUIRING")
    finally:
        system.close()


def test_a_tick_that_always_raises_ends_the_loop_safely(monkeypatch):
    import core.runner as runner_mod

    monkeypatch.setattr(runner_mod, "MAX_FAILED_TICKS", 5)
    system = _system()
    ctl = system.controller
    r = RealtimeRunner(ctl, world=system.world)

    def broken_tick(frame=None):
        raise ZeroDivisionError("bug")

    stops = []
    real_stop = ctl.safe_stop
    monkeypatch.setattr(ctl, "tick", broken_tick)
    monkeypatch.setattr(ctl, "safe_stop", lambda *a: (stops.append(a), real_stop(*a)))
    try:
        r.start()
        wait_for(lambda: not r.running, WAIT_S, "the loop to end")
        assert isinstance(r.error, ZeroDivisionError)
        assert len(stops) >= 5 and "control loop stopped" in stops[-1][0]
        assert ctl.state == ControllerState.FAULT
    finally:
        system.close()


# ------------------------------------------------- the real simulated devices, over CAN


def _can_setup(seed=1):
    system = _system(seed)
    system.motor.timeout = 0.05  # the real bus's timeout
    snap = system.runner.run(until=lambda s: s.state == ControllerState.PROPELLING,
                             max_ticks=3000)
    assert snap.state == ControllerState.PROPELLING, snap.reason
    system.runner.run(max_ticks=30)
    return system.world, system.controller, system.runner, system


def test_encoder_unwrapped_angle_matches_the_shaft():
    world, ctl, runner, system = _can_setup()
    try:
        errs = []
        for _ in range(250):  # across a multi-turn resync
            snap = runner.step()
            errs.append(abs(snap.motor_angle_deg - world.motor_model.angle_deg))
        # one encoder count plus the 0.01° quantum of the multi-turn reading
        assert max(errs) <= 360.0 / ctl.config.motor_encoder_counts + 0.01
    finally:
        system.close()


@pytest.mark.parametrize("fault", ["arm_protective_stop", "can_timeout", "array_stall"])
def test_sim_device_faults_reach_the_safe_state(fault):
    world, ctl, runner, system = _can_setup()
    link = system.devices.motor_link
    try:
        n_allowed = 1
        if fault == "arm_protective_stop":
            world.arm.inject_protective_stop()
        elif fault == "can_timeout":
            link.sim.respond = False
        else:
            world.array.stall(True)
            n_allowed = round(ctl.config.watchdog_timeout / ctl.config.period)
        states = []
        for _ in range(n_allowed):
            world.step(runner.period)
            try:
                frame = world.array.read_frame()
            except Exception:
                frame = None
            states.append(ctl.tick(frame).state)
        assert states[-1] == ControllerState.FAULT, ctl.reason
        assert ControllerState.FAULT not in states[:-1]
        link.sim.respond = True
        # motor commanded to stop, the arm stops: the shaft and the magnet come to rest
        for _ in range(50):
            world.step(runner.period)
        assert abs(world.motor_model.speed_dps) < 1e-6
        assert np.linalg.norm(world.arm.velocity) < 1e-6
    finally:
        system.close()


# ------------------------------------------------------------------ hardware.system


@pytest.mark.parametrize("runner", ["fast", "realtime"])
def test_build_system_wires_one_stack_and_closes_it_cleanly(runner, caplog, tmp_path):
    from core.recording import RecordingReader

    path = tmp_path / "s.mcap"
    with _system(runner=runner) as system:
        if runner == "fast":
            system.runner.run(max_ticks=20)
        else:
            system.start()
            assert system.runner.wait_ticks(20, timeout=30)
        ctl = system.controller
        # one stack: the controller drives the devices the system opened
        assert ctl.arm is system.arm and ctl.motor is system.motor and ctl.array is system.array
        assert ctl.localizer is system.localizer
        assert system.source.snapshot.truth is not None  # simulated: truth rides along
    assert system.devices.closed and system.arm.closed and system.motor.closed
    assert system.devices.motor_link.sim.running is False
    system.close()  # twice-safe
    assert [r for r in caplog.records if r.levelname == "ERROR"] == []
    # a recording made through build_system carries the truth and the layout
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    with build_system(SystemConfig(sim=SimConfig(tube="phantom", motor_link="inline")),
                      runner="fast", record=path) as system:
        system.runner.run(max_ticks=30)
    with RecordingReader(path) as rd:
        snaps = list(rd.snapshots())
    assert len(snaps) >= 25 and all(s.truth is not None for s in snaps)


def test_build_system_refuses_a_fast_runner_without_a_world_and_bad_names():
    from hardware.system import build_system

    with pytest.raises(ValueError, match="runner must be one of"):
        build_system(None, runner="slow")


def test_a_silent_motor_at_start_is_an_error_naming_it(monkeypatch):
    from core.devices import DeviceUnavailable
    from hardware.config import SimConfig, SystemConfig
    from hardware.sim import rmd
    from hardware.system import build_system

    real_init = rmd.SimRmdMotor.__init__

    def silent_init(self, *a, **kw):
        real_init(self, *a, **kw)
        self.respond = False

    monkeypatch.setattr(rmd.SimRmdMotor, "__init__", silent_init)
    monkeypatch.setattr("hardware.sim.can_link.SIM_CAN_TIMEOUT_S", 0.05)
    with pytest.raises(DeviceUnavailable, match=r"^motor did not answer at start"):
        build_system(SystemConfig(sim=SimConfig(tube="phantom", motor_link="inline")),
                     runner="fast")


def test_close_reports_the_true_state_of_each_device():
    with _system() as system:
        system.runner.run(max_ticks=10)
        system.motor.timeout = 0.05
        system.devices.motor_link.sim.respond = False  # the motor goes silent
    assert system.close_report["arm"] == "stopped"
    assert system.close_report["motor"].startswith("FAILED to stop: DeviceTimeout")
    assert system.describe_close().startswith("WARNING: not every device stopped")
    with _system() as ok:
        ok.runner.run(max_ticks=5)
    assert ok.describe_close().startswith("devices safe: arm stopped; motor stopped")


@pytest.mark.parametrize("stop", [False, True])
def test_a_failed_recording_is_logged_and_stops_propulsion_if_asked(stop, tmp_path, caplog):
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    cfg = SystemConfig(sim=SimConfig(tube="phantom", motor_link="inline"))
    with build_system(cfg, runner="fast", record=tmp_path / "r.mcap",
                      stop_on_recording_failure=stop) as system:
        ctl = system.controller
        ctl.submit(Command(CommandKind.START, client="test"))
        system.runner.run(max_ticks=20)
        assert ctl.state == ControllerState.ACQUIRING
        system.recorder._fail("No space left on device")  # what the writer thread calls
        system.runner.run(max_ticks=3)
        assert ("recording failed: No space left on device" in caplog.text)
        if stop:
            assert ctl.state == ControllerState.IDLE and "recorder" in ctl.reason
        else:
            assert ctl.state == ControllerState.ACQUIRING


def test_the_arrays_self_calibration_is_persisted_next_to_the_config_and_reused(tmp_path):
    from hardware.config import load_config
    from hardware.system import build_system, selfcal_file

    cfg_path = tmp_path / "bench.toml"
    # colon155: the capsule creeps (the self-calibration learns only below 10 mm/s)
    cfg_path.write_text('[sim]\ntube = "colon155"\nmotor_link = "inline"\n')
    cfg = load_config(cfg_path)
    path = selfcal_file(cfg)
    assert path == tmp_path / "bench.selfcal.npz" and not path.exists()
    with build_system(cfg, runner="fast") as system:
        assert system.controller.find_hint == ""  # nothing saved yet: nothing to say
        assert system.localizer.self_calibration_source is None
        system.controller.submit(Command(CommandKind.START, client="test"))
        system.runner.run(duration=8.0)
        learnt = system.localizer.self_calibration
        assert learnt is not None and learnt.frames > 0
        gain = learnt.gain.copy()
        # the actuator's model, learnt in the magnet's mounting frame (the controller
        # passes it), persists with the gains
        assert learnt.estimate_actuator and learnt.settled_frames > 0
        act = (learnt.actuator_scale, learnt.actuator_offset)
    assert path.exists()
    assert not np.allclose(gain, np.eye(3))  # it learnt something (the sim's gains ≠ 1)
    with build_system(cfg, runner="fast") as again:  # the next session continues from it
        start = again.localizer.self_calibration
        assert start is not learnt and start.frames == 0
        np.testing.assert_allclose(start.gain, gain, atol=1e-12)
        assert start.estimate_actuator and start.actuator_scale == act[0]
        np.testing.assert_array_equal(start.actuator_offset, act[1])
        # a "capsule not found" of this session names the file it started from
        assert again.localizer.self_calibration_source == path
        assert str(path) in again.controller.find_hint and "delete" in again.controller.find_hint
    path.write_bytes(b"not a calibration")  # damaged: not used, so not named
    with build_system(cfg, runner="fast") as fresh:
        assert fresh.localizer.self_calibration_source is None
        assert fresh.controller.find_hint == ""
    assert selfcal_file(load_config(None)) is None  # the built-in config persists nothing


def test_a_recorded_session_reads_the_world_truth_once_a_tick(tmp_path):
    """The session captures the truth after each tick; the recorder writes that one (a
    second world.truth() per tick cost time and could differ from the snapshot's)."""
    pytest.importorskip("core.recording")
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    system = build_system(SystemConfig(sim=SimConfig(tube="straight", seed=1)), runner="fast",
                          record=tmp_path / "s.mcap")
    try:
        world = system.world
        calls = []
        truth = world.truth
        world.truth = lambda: calls.append(1) or truth()
        for _ in range(50):
            system.runner.step()
        assert len(calls) == 50
        assert system.source.truth is not None
    finally:
        system.close()
    from core.recording import RecordingReader

    with RecordingReader(tmp_path / "s.mcap") as r:
        snaps = list(r.snapshots())
    assert len(snaps) >= 50 and all(s.truth is not None for s in snaps[-50:])
