"""Fast and real-time runners: same controller code, same trajectory for the same seed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from core.control_types import Command, CommandKind, ControllerState
from core.runner import FastRunner, RealtimeRunner


def _system(seed=3, runner="fast", link="inline"):
    """The whole stack (hardware.system.build_system) on colon155, started."""
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    system = build_system(SystemConfig(sim=SimConfig(tube="colon155", seed=seed,
                                                     motor_link=link)), runner=runner)
    system.controller.submit(Command(CommandKind.START, client="test"))
    return system


def _trajectory(snaps):
    return np.array([[s.t, s.theta_ax, *(s.actuator_target if s.actuator_target is not None
                                         else (np.nan,) * 3),
                      *(s.estimate.position if s.estimate is not None else (np.nan,) * 3)]
                     for s in snaps])


def test_fast_and_realtime_runners_give_the_same_trajectory():
    n = 150  # 1.5 s
    with _system() as fast_system:
        fast = []
        fast_system.controller.subscribe(fast.append)
        assert isinstance(fast_system.runner, FastRunner)
        fast_system.runner.run(max_ticks=n)

    with _system(runner="realtime") as rt_system:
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


def test_fast_runner_run_arguments():
    with _system() as system:
        r, world = system.runner, system.world
        with pytest.raises(ValueError, match="duration"):
            r.run()
        snap = r.run(duration=0.05)
        assert snap.tick == 5 and world.t == pytest.approx(0.05)
        snap = r.run(until=lambda s: s.tick >= 8)
        assert snap.tick == 8


def test_realtime_runner_stop_before_start_and_crash_is_safe():
    system = _system()
    world, ctl = system.world, system.controller
    r = RealtimeRunner(ctl, world=world)
    r.stop()  # never started

    class Boom:
        def step(self, dt):
            raise RuntimeError("physics exploded")

    r2 = RealtimeRunner(ctl, world=Boom())
    r2.start()
    deadline = time.monotonic() + 5
    while r2.running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(r2.error, RuntimeError)
    assert ctl.state == ControllerState.FAULT and "crashed" in ctl.reason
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
