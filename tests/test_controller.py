"""The SMAL controller's state machine, safety and observables, against test doubles.

The doubles (tests/helpers_controller.py) implement hardware.base's ABCs with trivial
kinematics: the arm goes where it is servoed, the motor is where it is commanded, and the
"localizer" reports a scripted capsule (position, moment turning with the actuator angle).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from helpers_controller import (
    PERIOD,
    FakeArm,
    FakeArray,
    FakeLocalizer,
    FakeMotor,
    make,
    run,
    start_propelling,
)

from core import actuation
from core.control_types import Command, CommandKind, ControllerState, OperatorParams
from core.controller import Controller, ControllerConfig, validate_params
from core.controller.actuator_history import actuator_moment
from core.controller.manoeuvre import turned_axis
from core.schedules import Mode
from hardware.base import ArmStatus, DeviceTimeout

S = ControllerState


# ---------------------------------------------------------------- states


def test_full_cycle_idle_acquire_propel_pause_resume_stop():
    c, arm, motor, array, loc = make()
    assert run(c, 3).state == S.IDLE
    assert arm.servos == 0 and motor.positions == []  # idle commands nothing
    snap = start_propelling(c)
    # at the operating pose for the scripted capsule
    pose = actuation.actuator_pose(loc.p, [1, 0, 0], 0.15, math.radians(10), 0.0)
    assert np.allclose(arm.p, pose.p_actuator, atol=0.004)
    assert np.allclose(arm.axis, pose.axis, atol=0.06)
    # the approach went through the safe height
    snap = run(c, 20)
    assert snap.state == S.PROPELLING and len(motor.positions) >= 19  # from the next tick
    c.submit(Command(CommandKind.PAUSE))
    snap = c.tick()
    assert snap.state == S.PAUSED and motor.stops >= 1
    n = len(motor.positions)
    run(c, 10)
    assert len(motor.positions) == n  # paused: no motor commands
    c.submit(Command(CommandKind.RESUME))
    assert c.tick().state == S.PROPELLING
    c.submit(Command(CommandKind.STOP))
    snap = c.tick()
    assert snap.state == S.IDLE and "stopped" in snap.reason


def test_approach_rises_to_safe_height_before_descending():
    c, arm, *_ = make()
    arm.p = np.array([0.2, 0.1, 0.12])
    zs = []
    c.subscribe(lambda s: zs.append(None if s.actuator_target is None else s.actuator_target[2]))
    start_propelling(c)
    zs = [z for z in zs if z is not None]
    assert max(zs) >= c.config.approach_height - 1e-6
    first_high = next(i for i, z in enumerate(zs) if z >= c.config.approach_height - 1e-6)
    assert all(np.diff(zs[: first_high + 1]) >= -1e-9)  # monotone rise first


@pytest.mark.parametrize("latch", ["estop", "fault"])
def test_latched_states_ignore_commands_until_reset(latch):
    c, arm, motor, array, loc = make()
    start_propelling(c)
    if latch == "estop":
        c.submit(Command(CommandKind.ESTOP, client="test"))
        expected = S.ESTOP
    else:
        arm.status_ = ArmStatus(ok=False, protective_stop=True)
        expected = S.FAULT
    snap = c.tick()
    assert snap.state == expected and snap.reason
    for kind in (CommandKind.START, CommandKind.RESUME, CommandKind.STOP, CommandKind.PAUSE):
        c.submit(Command(kind))
        assert c.tick().state == expected
    arm.status_ = ArmStatus()
    c.submit(Command(CommandKind.RESET))
    snap = c.tick()
    assert snap.state == S.IDLE and snap.reason == ""
    start_propelling(c)


def test_estop_overrides_fault_and_fault_does_not_override_estop():
    c, arm, motor, *_ = make()
    start_propelling(c)
    c.submit(Command(CommandKind.ESTOP))
    c.tick()
    arm.status_ = ArmStatus(ok=False, protective_stop=True)
    assert c.tick().state == S.ESTOP


# ---------------------------------------------------------------- faults


def _assert_safe_now(c, arm, motor, snap, expected_state=S.FAULT, text=""):
    assert snap.state == expected_state, (snap.state, snap.reason)
    assert text in snap.reason
    assert motor.stops >= 1 and arm.stops >= 1


def test_arm_protective_stop_reaches_safe_state_in_one_tick():
    c, arm, motor, *_ = make()
    start_propelling(c)
    arm.stops = motor.stops = 0
    arm.status_ = ArmStatus(ok=False, protective_stop=True)
    _assert_safe_now(c, arm, motor, c.tick(), text="protective stop")


def test_arm_exception_on_servo_reaches_safe_state_in_one_tick():
    from hardware.base import ProtectiveStop

    c, arm, motor, *_ = make()
    start_propelling(c)
    arm.stops = motor.stops = 0
    arm.raise_on_servo = ProtectiveStop("protective stop")
    _assert_safe_now(c, arm, motor, c.tick(), text="ProtectiveStop")


def test_can_timeout_reaches_safe_state_in_one_tick():
    c, arm, motor, *_ = make()
    start_propelling(c)
    arm.stops = motor.stops = 0
    motor.fail = DeviceTimeout("no reply from motor 1 within 50 ms")
    _assert_safe_now(c, arm, motor, c.tick(), text="DeviceTimeout")


@pytest.mark.parametrize("phase", range(0, 30, 3))
def test_motor_error_flags_fault_within_100_ms(phase):
    c, arm, motor, *_ = make()
    start_propelling(c)
    run(c, phase)  # whatever tick of the polling cycle the fault appears at
    motor.errors = ("over_temperature",)
    ticks = 1
    while c.tick().state != S.FAULT:
        ticks += 1
        assert ticks * c.config.period <= 0.1, "motor fault not latched within 100 ms"
    assert "over_temperature" in c.reason


def test_a_dead_motor_never_delays_the_arm_stop():
    """safe_stop commands the arm first, whatever the motor's stop does (a silent CAN
    motor blocks for its timeout)."""
    c, arm, motor, *_ = make()
    start_propelling(c)
    order = []
    arm_stop, motor_stop = arm._stop, motor.stop

    def slow_motor_stop():
        order.append("motor")
        time.sleep(0.2)  # the stand-in of a silent motor: blocks for its timeout
        motor_stop()
        raise DeviceTimeout("no reply within 200 ms")

    def arm_stop_logged():
        order.append("arm")
        arm_stop()

    arm._stop, motor.stop = arm_stop_logged, slow_motor_stop
    c.safe_stop("test")
    # the arm's stop was commanded before the motor's began: nothing the motor does can
    # delay it (the order of the calls, whatever the machine's speed)
    assert order == ["arm", "motor"] and c.state == S.FAULT


def test_operator_lost_pauses_propulsion_and_needs_an_explicit_start():
    c, arm, motor, *_ = make()
    start_propelling(c)
    stops = motor.stops, arm.stops
    c.submit(Command(CommandKind.OPERATOR_LOST, client="console-3"))
    snap = c.tick()
    assert snap.state == S.PAUSED and "operator lost" in snap.reason
    assert motor.stops > stops[0] and arm.stops > stops[1]  # motor stopped, arm holding
    n = len(motor.positions)
    assert run(c, 20).state == S.PAUSED and len(motor.positions) == n
    kinds = [e[1].get("kind") for e in c.pop_events() if e[0] == "command"]
    assert "operator_lost" in kinds  # recorded
    c.submit(Command(CommandKind.START, client="console-4"))
    assert c.tick().state == S.PROPELLING


def test_operator_lost_during_acquisition_stops():
    c, arm, motor, *_ = make()
    c.submit(Command(CommandKind.START))
    run(c, 5)
    assert c.state == S.ACQUIRING
    c.submit(Command(CommandKind.OPERATOR_LOST, client="console-1"))
    assert c.tick().state == S.IDLE and "operator lost" in c.reason
    c.submit(Command(CommandKind.OPERATOR_LOST, client="console-1"))
    assert c.tick().state == S.IDLE  # idle stays idle


def test_d_at_the_top_of_its_range_never_faults_but_a_runaway_does():
    c, arm, motor, array, loc = make(params=OperatorParams(d=0.25))
    start_propelling(c)
    assert run(c, 100).state == S.PROPELLING
    loc.p = loc.p + np.array([0.0, 0.0, -0.02])  # capsule 20 mm further: d ≈ 270 mm
    assert run(c, 100).state == S.PROPELLING  # within the tracking margin
    loc.p = loc.p + np.array([0.0, 0.0, -0.2])  # far out of reach
    snap = run(c, 60)
    assert snap.state == S.FAULT and "distance" in snap.reason


def test_stale_frames_trip_the_watchdog():
    c, arm, motor, array, loc = make()
    start_propelling(c)
    arm.stops = motor.stops = 0
    array.stalled = True
    n_watch = round(c.config.watchdog_timeout / c.config.period)
    states = [c.tick().state for _ in range(n_watch)]
    assert states[-1] == S.FAULT and S.FAULT not in states[:-1]
    snap = c.snapshot
    _assert_safe_now(c, arm, motor, snap, text="stalled")


def test_repeated_frame_counts_as_stale():
    c, arm, motor, array, loc = make()
    start_propelling(c)
    frame = array.read_frame()
    c.tick(frame)
    states = [c.tick(frame).state for _ in range(5)]
    assert states[-1] == S.FAULT


def test_lost_localization_holds_then_stops():
    c, arm, motor, array, loc = make()
    start_propelling(c)
    cfg = c.config
    loc.ok = False
    run(c, cfg.lost_hold_ticks - 1)
    servos = arm.servos
    snap = c.tick()
    assert snap.state == S.PROPELLING and any("holding" in w for w in snap.warnings)
    run(c, 5)
    assert arm.servos == servos  # holds
    # recovery resumes without a jump
    loc.ok = True
    snap = run(c, 3)
    assert snap.state == S.PROPELLING and arm.servos > servos
    loc.ok = False
    snaps = [c.tick() for _ in range(cfg.lost_stop_ticks)]
    assert snaps[-1].state == S.FAULT and "localization lost" in snaps[-1].reason
    assert all(s.state == S.PROPELLING for s in snaps[:-1])


def test_capsule_not_found_faults_after_timeout():
    cfg = ControllerConfig(acquire_timeout=0.5)
    c, arm, motor, array, loc = make(cfg)
    loc.ok = False
    c.submit(Command(CommandKind.START))
    snap = run(c, 60)
    assert snap.state == S.FAULT and "not found" in snap.reason


# ------------------------------------------------------- parameter changes


def test_invalid_parameters_rejected_naming_the_parameter():
    c, *_ = make()
    with pytest.raises(ValueError, match="theta_ar"):
        c.submit(Command(CommandKind.SET_PARAMS, {"theta_ar": 4.0}))
    with pytest.raises(ValueError, match="d must be"):
        c.submit(Command(CommandKind.SET_PARAMS, {"d": 1.0}))
    with pytest.raises(ValueError, match="unknown parameter"):
        c.submit(Command(CommandKind.SET_PARAMS, {"gain": 1.0}))
    with pytest.raises(ValueError, match="mode"):
        c.submit(Command(CommandKind.SET_PARAMS, {"mode": "helical"}))
    with pytest.raises(ValueError, match="speed"):
        validate_params(OperatorParams(speed=-1.0))


def test_live_parameter_changes_do_not_jump():
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5)
    c, arm, motor, array, loc = make(cfg)
    start_propelling(c)
    thetas, targets = [], []

    def rec(s):
        thetas.append(s.theta_ax)
        targets.append(s.actuator_target)

    c.subscribe(rec)
    changes = [
        {"mode": "crma"},
        {"d": 0.12, "alpha": math.radians(25)},
        {"mode": Mode.RRMA, "theta_ar": math.radians(30)},
        {"mode": "DMA", "beta": math.radians(20)},
        {"speed": math.radians(720)},
    ]
    for ch in changes:
        run(c, 37)
        c.submit(Command(CommandKind.SET_PARAMS, ch))
    run(c, 200)
    assert c.params.mode == Mode.DMA and c.params.d == pytest.approx(0.12)
    dth = np.abs(np.diff(thetas))
    assert dth.max() <= math.radians(720) * PERIOD + 1e-9
    dp = np.linalg.norm(np.diff(np.array(targets), axis=0), axis=1)
    assert dp.max() <= cfg.arm_max_speed * PERIOD + 1e-9
    dv = np.linalg.norm(np.diff(np.diff(np.array(targets), axis=0), axis=0), axis=1) / PERIOD**2
    assert dv.max() <= cfg.arm_max_accel + 1e-6
    # the new d is reached
    pose = actuation.actuator_pose(loc.p, c.snapshot.heading, 0.12, math.radians(25),
                                   math.radians(20))
    assert np.allclose(c.snapshot.actuator_target, pose.p_actuator, atol=2e-3)


def test_motor_command_is_theta_minus_roll_and_follows_the_schedule():
    c, arm, motor, *_ = make()
    start_propelling(c)
    snaps = [c.tick() for _ in range(100)]
    th = np.array([s.theta_ax for s in snaps])
    # RRMA about 180° with θ_ar = 90°: stays within [90°, 270°] and reverses
    assert th.min() >= math.radians(90) - 1e-6 and th.max() <= math.radians(270) + 1e-6
    assert np.allclose(np.degrees(th), motor.positions[-100:])  # roll = 0 for FakeArm


def test_submit_is_thread_safe():
    c, *_ = make()
    start_propelling(c)
    c.pop_events()
    n = 200

    def worker(k):
        for i in range(n):
            c.submit(Command(CommandKind.SET_PARAMS, {"theta_ar": math.radians(10 + (i % 80))},
                             client=f"t{k}"))

    ts = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in ts:
        t.start()
    while any(t.is_alive() for t in ts):
        c.tick()
    for t in ts:
        t.join()
    c.tick()
    ev = [e for e in c.pop_events() if e[0] == "command"]
    assert len(ev) == 4 * n
    assert c.state == S.PROPELLING


# ------------------------------------------------------------ observables


def test_travelled_speed_and_heading_sign():
    c, arm, motor, array, loc = make()
    loc.axis = np.array([-1.0, 0.0, 0.0])  # the localizer's sign is arbitrary
    start_propelling(c)
    v = 0.002  # m/s along +x
    snap = None
    for _ in range(1000):
        loc.p = loc.p + np.array([v * PERIOD, 0.0, 0.0])
        snap = c.tick()
    assert snap.heading @ np.array([1.0, 0.0, 0.0]) > 0.999
    assert snap.travelled_m == pytest.approx(10 * v, abs=0.003)
    assert snap.speed_m_s == pytest.approx(v, rel=0.25)


def test_speed_is_continuous_below_the_travelled_quantum():
    """A capsule at 0.5 mm/s: the snapshot's speed reads 0.5 mm/s at every tick once its
    window has filled (of the unquantized path: the 2 mm quanta of ``travelled`` made it
    read 0 and 1 mm/s by turns), while ``travelled`` still counts in quanta."""
    c, arm, motor, array, loc = make()
    loc.axis = np.array([1.0, 0.0, 0.0])
    start_propelling(c)
    v = 0.0005  # m/s along +x
    speeds, travelled = [], set()
    for k in range(1500):
        loc.p = loc.p + np.array([v * PERIOD, 0.0, 0.0])
        snap = c.tick()
        if k >= 500:  # the window (2 s) and the position filter settled
            speeds.append(snap.speed_m_s)
            travelled.add(round(snap.travelled_m, 6))
    assert min(speeds) == pytest.approx(v, rel=0.1) and max(speeds) == pytest.approx(v, rel=0.1)
    steps = np.diff(sorted(travelled))
    assert len(steps) >= 2 and steps.min() >= 0.99 * c.config.progress_step


def test_heading_is_rate_limited():
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, arm_max_speed=0.5)
    c, arm, motor, array, loc = make(cfg)
    start_propelling(c)
    # 55° from the operator's heading (within heading_max_path_angle of it: observed)
    turned = np.array([math.cos(math.radians(55.0)), math.sin(math.radians(55.0)), 0.0])
    loc.axis = turned
    hs = [c.tick().heading for _ in range(600)]
    ang = [math.acos(np.clip(a @ b, -1, 1)) for a, b in zip(hs[:-1], hs[1:], strict=True)]
    assert max(ang) <= cfg.heading_max_rate * PERIOD + 1e-9
    assert hs[-1] @ turned > 0.99


@pytest.mark.parametrize("rate_turns_s", [0.5, -0.25])
def test_net_roll_counts_turns(rate_turns_s):
    c, arm, motor, array, loc = make()
    start_propelling(c)
    r0 = c.snapshot.net_roll_turns
    for _ in range(400):
        loc.roll += 2 * math.pi * rate_turns_s * PERIOD
        snap = c.tick()
    # roll about +x: m = (0, −sin r, cos r) = Rx(r) ẑ turns positively about +x
    assert snap.net_roll_turns - r0 == pytest.approx(4.0 * rate_turns_s, abs=0.02)


def test_net_roll_alarm_warns():
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, net_roll_alarm=0.5)
    c, arm, motor, array, loc = make(cfg)
    start_propelling(c)
    for _ in range(150):
        loc.roll += 2 * math.pi * PERIOD
        snap = c.tick()
    assert any("net roll" in w for w in snap.warnings)


def test_stuck_capsule_pauses():
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, stuck_time=1.0)
    c, arm, motor, array, loc = make(cfg)
    start_propelling(c)
    states = [c.tick().state for _ in range(150)]
    assert states[-1] == S.PAUSED and "stuck" in c.reason


def test_forces_in_snapshot_match_force_split():
    c, arm, motor, array, loc = make()
    start_propelling(c)
    while True:
        snap = c.tick()
        if snap.tick % c.config.forces_every == 0 and snap.tick > 50:
            break
    pose = c._pose.last
    assert snap.forces is not None and snap.forces.theta_ax == snap.theta_ax
    fs = actuation.force_split(pose, snap.theta_ax, c.config.m_actuator, c.config.m_capsule)
    for k in ("f_p", "f_l", "f_r"):
        assert np.allclose(getattr(snap.forces, k), getattr(fs, k)[0])
    # f_p lies along the heading
    f_p = snap.forces.f_p
    assert abs(np.linalg.norm(f_p) - abs(f_p @ snap.heading)) < 1e-12


def test_localizer_gets_the_actual_actuator_moment():
    c, arm, motor, array, loc = make()
    start_propelling(c)
    run(c, 5)
    c.tick()
    st, deg = arm.state(), motor.deg  # the motor moves only when time passes (next frame)
    seq, p_a, m_a = loc.calls[-1]
    taz, tay = actuation.direction_angles(st.axis)
    expect = c.config.m_actuator * actuation.actuator_moment_dir(math.radians(deg), taz, tay)
    assert np.allclose(p_a, st.p_actuator) and np.allclose(m_a, expect)


def test_height_limit_clamps_target():
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, min_height=0.25)
    c, arm, motor, array, loc = make(cfg)
    start_propelling(c)
    snap = run(c, 10)
    assert snap.actuator_target[2] >= 0.25 - 1e-9
    assert any("height" in w for w in snap.warnings)


def test_scalar_actuator_moment_matches_eq2():
    c, arm, motor, *_ = make()
    rng = np.random.default_rng(5)
    for _ in range(50):
        axis = rng.standard_normal(3)
        arm.axis = axis / np.linalg.norm(axis)
        motor.deg = float(rng.uniform(-720, 720))
        c.tick()
        taz, tay = actuation.direction_angles(arm.axis)
        ref = c.config.m_actuator * actuation.actuator_moment_dir(math.radians(motor.deg),
                                                                  taz, tay)
        assert np.allclose(actuator_moment(c.config.m_actuator, math.radians(motor.deg),
                                           arm.axis), ref, rtol=0, atol=1e-12)


def test_failed_motor_is_not_polled_every_tick_while_faulted():
    c, arm, motor, *_ = make()
    start_propelling(c)
    motor.fail = DeviceTimeout("no reply")
    calls = []
    orig = motor.read_multi_turn_angle

    def counting():
        calls.append(c._tick)
        return orig()

    motor.read_multi_turn_angle = counting
    assert c.tick().state == S.FAULT
    calls.clear()
    run(c, 120)
    assert len(calls) <= 120 // c.config.failed_device_retry_ticks + 1
    motor.fail = None
    c.submit(Command(CommandKind.RESET))
    assert c.tick().state == S.IDLE
    run(c, 3)
    assert len(calls) >= 3  # polled every tick again after Reset


# ------------------------------------------------------- issue 14: manoeuvre, heading


class SeededLocalizer(FakeLocalizer):
    """Records the heading the controller seeds the axis's sign with."""

    def __init__(self):
        super().__init__()
        self.seeds: list[np.ndarray] = []

    def seed_heading(self, direction):
        self.seeds.append(np.asarray(direction, float).copy())


def test_calibration_manoeuvre_sweeps_the_motor_and_turns_the_axis_at_the_safe_height():
    """Before propulsion, at the safe height above the operating pose: the motor sweeps
    ±45° about 180° twice, the arm turns ω̂_a by 60° and back; then the descent."""
    c, arm, motor, array, loc = make(ControllerConfig(
        acquire_ok_ticks=3, approach_speed=0.5, arm_max_speed=0.5, arm_max_accel=5.0,
        calibration_manoeuvre=True))
    cfg = c.config
    log = []  # (state, motor command count, arm height, arm axis) per tick
    c.subscribe(lambda s: log.append((s.state, len(motor.positions), arm.p[2], arm.axis.copy())))
    start_propelling(c)
    acq = [x for x in log if x[0] == S.ACQUIRING]
    assert motor.positions, "the motor never moved before propulsion"
    swept = np.array(motor.positions) - 180.0  # all commanded while acquiring
    assert swept.min() == pytest.approx(-45.0, abs=3.0) and swept.max() == pytest.approx(45.0,
                                                                                         abs=3.0)
    # every sweep command came at the safe height, before the descent
    moving = [x for i, x in enumerate(acq) if i and x[1] > acq[i - 1][1]]
    assert all(x[2] >= cfg.approach_height - 1e-6 for x in moving)
    ref = moving[0][3]  # the operating axis, when the first sweep began
    first = next(i for i, x in enumerate(acq) if x is moving[0])
    turned = [math.degrees(math.acos(np.clip(x[3] @ ref, -1, 1))) for x in acq[first:]]
    goal = turned_axis(ref, cfg.calibration_turn)  # 60° about the vertical
    want = math.degrees(math.acos(np.clip(goal @ ref, -1, 1)))
    assert want > 45.0  # two clearly non-parallel sweep planes
    assert max(turned) == pytest.approx(want, abs=2.0 + math.degrees(cfg.axis_tolerance))
    assert np.allclose(arm.axis, ref, atol=0.06)  # turned back onto the operating axis
    # the second sweep was about the turned axis
    second = [x for x in moving if x[3] @ goal > math.cos(cfg.axis_tolerance + 0.01)]
    assert len(second) >= 0.4 * len(moving)


def test_no_manoeuvre_when_switched_off():
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, arm_max_speed=0.5,
                           arm_max_accel=5.0, calibration_manoeuvre=False)
    c, arm, motor, array, loc = make(cfg)
    start_propelling(c)
    assert motor.positions == []


def test_start_seeds_the_localizers_heading_and_the_heading_never_flips():
    arm, motor, loc = FakeArm(), FakeMotor(), SeededLocalizer()
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, arm_max_speed=0.5,
                           arm_max_accel=5.0, initial_heading=(0.0, 1.0, 0.0))
    c = Controller(arm, motor, FakeArray(on_frame=motor.advance), loc, cfg)
    loc.axis = np.array([0.0, 1.0, 0.0])
    start_propelling(c)
    assert len(loc.seeds) == 1 and loc.seeds[0] @ np.array([0.0, 1.0, 0.0]) > 0.999
    for k in range(300):  # an estimate whose sign jitters: the heading keeps its own
        loc.axis = np.array([0.05, 1.0, 0.0]) * (1 if k % 3 else -1)
        snap = c.tick()
        assert snap.heading @ np.array([0.0, 1.0, 0.0]) > 0.99


def test_heading_is_assumed_until_the_axis_is_observed():
    """No axis (the capsule neither rotates nor moves, as under DMA at rest): the snapshot
    says ``heading: assumed`` (the console shows its warnings); once the localizer observes
    the axis, the heading takes it and the warning is gone; when it is no longer observed
    the heading is held, not assumed."""
    c, arm, motor, array, loc = make()
    loc.axis = None
    snap = start_propelling(c)
    for _ in range(50):
        snap = c.tick()
    assert c.heading_status == "assumed"
    assert any(w.startswith("heading: assumed") for w in snap.warnings)
    np.testing.assert_allclose(snap.heading, [1.0, 0.0, 0.0])  # the operator's
    turned = np.array([math.cos(math.radians(50.0)), math.sin(math.radians(50.0)), 0.0])
    loc.axis = turned
    snap = c.tick()
    assert c.heading_status == "observed"
    assert not any(w.startswith("heading") for w in snap.warnings)
    assert snap.heading @ turned > 0.999  # the first observation replaces it
    loc.axis = None
    snap = c.tick()
    assert c.heading_status == "held" and not any(w.startswith("heading") for w in snap.warnings)


def test_every_warning_has_its_code_in_the_same_order():
    """Snapshot.warning_codes names each warning's kind (WARNING_CODES), same order, so
    a front end dedupes by kind, not by text that carries live numbers."""
    from core.control_types import WARNING_CODES

    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, min_height=0.25)
    c, arm, motor, array, loc = make(cfg)
    start_propelling(c)
    snaps = [c.tick() for _ in range(5)]
    c.submit(Command(CommandKind.ESTOP))
    snaps.append(c.tick())
    c.submit(Command(CommandKind.START))  # latched until Reset: ignored, said so
    snaps += [c.tick() for _ in range(3)]
    seen = set()
    fields: dict[str, dict] = {}
    for snap in snaps:
        assert len(snap.warning_codes) == len(snap.warnings) == len(snap.warning_fields)
        assert all(code in WARNING_CODES for code in snap.warning_codes)
        seen.update(zip(snap.warning_codes, snap.warnings, strict=True))
        fields.update(zip(snap.warning_codes, snap.warning_fields, strict=True))
    codes = {code for code, _ in seen}
    assert {"height_limited", "command_ignored"} <= codes
    assert all(("height" in w) == (code == "height_limited") for code, w in seen)
    # what each is about, in SI and names: the console words it (console.warning_text)
    assert fields["height_limited"] == {"min_height_m": 0.25}
    assert fields["command_ignored"] == {"command": "start", "state": "emergency stop"}


def test_a_pose_the_force_model_refuses_shows_no_forces_and_is_logged_once(monkeypatch,
                                                                            caplog):
    """core.controller.pose.ModelForces: the model's ValueError is no forces (None), said
    once in the log and counted, not swallowed; the next good pose has forces again."""
    import logging

    from core import actuation
    from core.controller import ControllerConfig
    from core.controller.pose import ModelForces

    mf = ModelForces(ControllerConfig(forces_every=1))
    pose = actuation.actuator_pose(np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.15,
                                   math.radians(10), 0.0)
    assert mf.at(0, pose, 0.3) is not None
    real = actuation.force_split

    def refuse(*a, **k):
        raise ValueError("no such pose")

    monkeypatch.setattr(actuation, "force_split", refuse)
    with caplog.at_level(logging.WARNING, logger="core.controller.pose"):
        assert mf.at(1, pose, 0.3) is None and mf.at(2, pose, 0.3) is None
    assert mf.refused == 2
    assert [r.getMessage() for r in caplog.records if "refuses" in r.getMessage()] == [
        "the force model refuses the actuator pose (no such pose): no forces shown while "
        "it does"]
    monkeypatch.setattr(actuation, "force_split", real)
    assert mf.at(3, pose, 0.3) is not None


def test_the_force_limit_refuses_auto_a_step_that_would_raise_the_force_past_it():
    """Auto's envelope includes the operator's force limit (the model force's peak over a
    turn): d 150 → 100 mm (290–330 mN) is refused under 150 mN, d → 130 mm (≈ 120 mN) is
    not, and a step back towards the limit always is allowed; the limit is set by an
    AUTOPILOT command (refused outside 20–1000 mN, naming the range) and published."""
    from core.actuation import actuator_pose
    from core.control_types import Command, CommandKind
    from core.controller.pose import force_beyond_limit, peak_force

    c, arm, motor, array, loc = make()
    start_propelling(c)
    p, h = np.array([0.0, 0.0, 0.08]), np.array([1.0, 0.0, 0.0])
    par = OperatorParams(d=0.15, alpha=math.radians(10.0))
    m_a, m_c = c.config.m_actuator, c.config.m_capsule
    op = peak_force(actuator_pose(p, h, 0.15, math.radians(10.0), 0.0), m_a, m_c)
    assert 0.05 < op < 0.1  # the paper's operating point: ≈ 72 mN
    why = force_beyond_limit(p, h, par, {"d": 0.10}, 0.15, m_a, m_c)
    assert why is not None and "above the force limit of 150 mN" in why
    assert force_beyond_limit(p, h, par, {"d": 0.13}, 0.15, m_a, m_c) is None
    close = OperatorParams(d=0.10, alpha=math.radians(10.0))
    assert force_beyond_limit(p, h, close, {"d": 0.11}, 0.15, m_a, m_c) is None  # back
    assert c.tick().force_limit_N == pytest.approx(c.config.force_limit)
    assert c._auto_feasible({"d": 0.10}) is not None  # the controller's envelope has it
    c.submit(Command(CommandKind.AUTOPILOT, {"force_limit": 0.5}))
    assert c.tick().force_limit_N == pytest.approx(0.5)
    assert c._auto_feasible({"d": 0.13}) is None
    with pytest.raises(ValueError, match="force_limit.*20–1000 mN.*5.0"):
        c.submit(Command(CommandKind.AUTOPILOT, {"force_limit": 5.0}))
    assert c.tick().force_limit_N == pytest.approx(0.5)


def test_not_finding_the_capsule_says_what_the_system_adds():
    """FAULT after ``acquire_timeout`` without the capsule: the reason is "capsule not found
    within … s" followed by the controller's ``find_hint`` (the system's: e.g. the saved
    self-calibration the session started from)."""
    c, *_rest, loc = make(ControllerConfig(acquire_ok_ticks=3, acquire_timeout=1.0))
    loc.ok = False
    c.find_hint = " (hint)"
    c.submit(Command(CommandKind.START))
    snap = run(c, 150)
    assert snap.state == ControllerState.FAULT
    assert snap.reason == "capsule not found within 1 s (hint)"
