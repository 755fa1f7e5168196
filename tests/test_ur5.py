"""UR5 driver against an injected stand-in for ur_rtde's control and receive interfaces
(tests/helpers_ur.py): the pose conversion, the limits and the fault mapping, call by
call. The driver against the real ur_rtde client and the UR controller emulator:
tests/test_ur_emulator.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_ur import (
    ARM_TOML,
    AXIS0,
    P0,
    FakeControl,
    FakeDashboard,
    FakeReceive,
    FakeRobot,
    start_pose,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.actuation import actuator_moment_dir, direction_angles, rot_x
from core.frames import axis_frame, closest_roll, pose_to_transform
from hardware.base import (
    DeviceFault,
    DeviceUnavailable,
    EmergencyStop,
    LimitViolation,
    ProtectiveStop,
)
from hardware.config import parse_config
from hardware.ur5 import UR5Arm


@pytest.fixture
def cfg():
    return parse_config(ARM_TOML).arm


@pytest.fixture
def robot(cfg):
    return FakeRobot(start_pose(cfg))


@pytest.fixture
def arm(cfg, robot):
    a = UR5Arm(
        cfg,
        control_factory=lambda h, f: FakeControl(robot, h, f),
        receive_factory=lambda h, f: FakeReceive(robot, h, f),
        dashboard_factory=FakeDashboard,
        clock=lambda: 0.0,
        sleep=lambda s: None,
    )
    yield a
    a.close()


def bed_transform(cfg, pose):
    return cfg.T_bed_base @ pose_to_transform(pose)


# -- connection ----------------------------------------------------------------------------


def test_connect_sets_tcp_to_the_magnet(arm, robot, cfg):
    assert ("receive", "10.0.0.5", -1.0) in robot.hosts
    assert ("control", "10.0.0.5", -1.0) in robot.hosts
    (call,) = robot.sent("setTcp")
    T = pose_to_transform(call[1])
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 0.085], atol=1e-12)
    np.testing.assert_allclose(T[:3, 0], [0.0, 0.0, 1.0], atol=1e-12)  # x̂_magnet = motor axis
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)  # ẑ_magnet = zero dir
    assert arm.roll == pytest.approx(0.3)


def test_connect_retries_then_succeeds(cfg):
    robot = FakeRobot(start_pose(cfg))
    robot.connect_failures = 2
    sleeps = []
    UR5Arm(cfg, lambda h, f: FakeControl(robot, h, f), lambda h, f: FakeReceive(robot, h, f),
           dashboard_factory=FakeDashboard, sleep=sleeps.append).close()
    assert len(sleeps) == 2 and robot.hosts.count(("control", "10.0.0.5", -1.0)) == 1


def test_connect_gives_up_naming_host_and_tries(cfg):
    robot = FakeRobot(start_pose(cfg))
    robot.connect_failures = 10
    with pytest.raises(DeviceUnavailable) as ei:
        UR5Arm(cfg, lambda h, f: FakeControl(robot, h, f), lambda h, f: FakeReceive(robot, h, f),
               dashboard_factory=FakeDashboard, sleep=lambda s: None)
    msg = str(ei.value)
    assert "arm.host='10.0.0.5'" in msg and "3 tries" in msg and "Could not connect" in msg


def test_default_factories_use_ur_rtde(cfg):
    import dataclasses

    c = dataclasses.replace(cfg, host="127.0.0.1", connect_retries=1)
    with pytest.raises(DeviceUnavailable, match="127.0.0.1"):
        UR5Arm(c)


# -- pose conversion ------------------------------------------------------------------------


def test_move_to_sends_moveL_with_the_converted_pose(arm, robot, cfg):
    p, axis = np.array([0.05, -0.02, 0.28]), np.array([0.8, 0.0, 0.6])
    arm.move_to(p, axis)
    (call,) = robot.sent("moveL")
    _, pose, speed, acc = call
    assert (speed, acc) == (cfg.move_speed_m_s, cfg.move_accel_m_s2)
    T = bed_transform(cfg, pose)
    np.testing.assert_allclose(T[:3, 3], p, atol=1e-9)
    np.testing.assert_allclose(T[:3, 0], axis / np.linalg.norm(axis), atol=1e-9)


def test_roll_references_the_motor_angle_to_theta_ax(arm, robot, cfg):
    """θ_ax = motor_angle + roll: the moment the motor produces equals eq. (2)."""
    axis = np.array([0.3, 0.5, 0.81])
    arm.move_to([0.02, 0.03, 0.3], axis)
    st_ = arm.state()
    R = bed_transform(cfg, robot.tcp)[:3, :3]
    taz, tay = direction_angles(axis)
    for phi in (0.0, 0.7, 2.5, -1.2):
        m_motor = R @ rot_x(phi) @ [0.0, 0.0, 1.0]  # magnet frame: m̂ = Rx(φ) ẑ
        m_eq2 = actuator_moment_dir(phi + st_.roll, taz, tay)
        np.testing.assert_allclose(m_motor, m_eq2, atol=1e-9)
    assert st_.roll == pytest.approx(arm.roll, abs=1e-9)
    np.testing.assert_allclose(st_.axis, axis / np.linalg.norm(axis), atol=1e-9)


def test_roll_stays_continuous_along_a_smooth_path(arm, robot, cfg):
    rolls, frames = [], []
    for k in range(60):
        a = 0.05 * k
        axis = [math.cos(a), math.sin(a) * 0.5, 0.3 + 0.01 * k]
        arm.move_to([0.0, 0.0, 0.3], axis)
        rolls.append(arm.roll)
        frames.append(bed_transform(cfg, robot.tcp)[:3, :3])
    steps = [Rotation.from_matrix(a.T @ b).magnitude() for a, b in zip(frames, frames[1:],
                                                                         strict=False)]
    assert max(steps) < 0.1  # each commanded frame stays close to the previous one


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.lists(st.floats(-3, 3),
       min_size=3, max_size=3))
def test_closest_roll_beats_every_other_roll(axis, rv_prev):
    if np.linalg.norm(axis) < 1e-3:
        return
    F = axis_frame(axis)
    R_prev = Rotation.from_rotvec(rv_prev).as_matrix()
    r = closest_roll(F, R_prev)
    # compared on the trace it maximizes (the rotation angle is arccos((tr − 1)/2): near
    # 180° a trace 1e-10 larger reads as an angle 1e-5 rad smaller, so the angle cannot
    # rank two rolls there; hypothesis found such a case)
    best = np.trace(R_prev.T @ F @ rot_x(r))
    grid = np.linspace(-np.pi, np.pi, 721)
    others = np.trace(R_prev.T @ F @ rot_x(grid), axis1=-2, axis2=-1)
    assert best >= others.max() - 1e-9


# -- streaming -------------------------------------------------------------------------------


def test_servo_sends_servoL_with_config_and_state_reads_feed_the_watchdog(cfg, robot):
    """servoL's own data package feeds the watchdog; a state read with no servo since the
    last one (a hold) kicks it, so that a pause never starves the RTDE watchdog."""
    t = [0.0]
    arm = UR5Arm(cfg, lambda h, f: FakeControl(robot, h, f), lambda h, f: FakeReceive(robot, h, f),
                 dashboard_factory=FakeDashboard, clock=lambda: t[0], sleep=lambda s: None)
    for k in range(5):
        t[0] = 0.01 * k
        arm.servo(P0 + [0.0005 * k, 0.0, 0.0], AXIS0)
    calls = robot.sent("servoL")
    assert len(calls) == 5
    for k, c in enumerate(calls):
        _, pose, speed, acc, time_, lookahead, gain = c
        assert (speed, acc, time_, lookahead, gain) == (0.0, 0.0, 0.008, 0.1, 300.0)
        np.testing.assert_allclose(bed_transform(cfg, pose)[:3, 3], P0 + [0.0005 * k, 0, 0],
                                   atol=1e-9)
    assert robot.sent("setWatchdog") == [("setWatchdog", 10.0)]
    assert robot.sent("kickWatchdog") == []
    arm.state()  # the tick's read right after a servo: fed by that servo
    assert robot.sent("kickWatchdog") == []
    arm.stop()
    for _ in range(3):  # holding: every read feeds it
        arm.state()
    assert len(robot.sent("kickWatchdog")) == 3
    arm.close()
    assert ("servoStop", cfg.limits.arm_max_accel_m_s2 * 4) in robot.calls


def test_speed_limit_checked_before_sending(arm, robot, cfg):
    arm.servo(P0, AXIS0)
    n = len(robot.sent("servoL"))
    with pytest.raises(LimitViolation, match="arm_max_speed_m_s"):
        arm.servo(P0 + [0.01, 0.0, 0.0], AXIS0)  # 1 cm in 10 ms = 1 m/s
    assert len(robot.sent("servoL")) == n
    with pytest.raises(LimitViolation, match="move speed"):
        arm.move_to(P0, AXIS0, speed=0.5)
    assert robot.sent("moveL") == []


def test_angular_speed_limit(arm, robot):
    arm.servo(P0, AXIS0)
    with pytest.raises(LimitViolation, match="deg/s"):
        arm.servo(P0, [0.0, 1.0, 0.0])  # 90° in one tick


@pytest.mark.parametrize(
    "p, match",
    [
        ([0.0, 0.0, 0.06], "min_height_m"),
        ([0.6, 0.0, 0.3], "workspace box"),
        ([0.0, 0.45, 0.3], "workspace box"),
    ],
)
def test_workspace_enforced_before_sending(arm, robot, p, match):
    with pytest.raises(LimitViolation, match=match):
        arm.move_to(p, AXIS0)
    with pytest.raises(LimitViolation, match=match):
        arm.servo(p, AXIS0)
    assert robot.sent("moveL") == [] and robot.sent("servoL") == []


def test_reach_limit(cfg, robot):
    import dataclasses

    lim = dataclasses.replace(cfg.limits, reach_m=0.4)
    arm = UR5Arm(cfg, lambda h, f: FakeControl(robot, h, f), lambda h, f: FakeReceive(robot, h, f),
                 dashboard_factory=FakeDashboard, sleep=lambda s: None, limits=lim)
    with pytest.raises(LimitViolation, match="reach_m"):
        arm.move_to([0.2, 0.0, 0.3], AXIS0)
    arm.close()


# -- faults -----------------------------------------------------------------------------------


def test_protective_stop_raises_and_sends_nothing(arm, robot):
    robot.protective = True
    robot.safety_mode = 3
    with pytest.raises(ProtectiveStop):
        arm.servo(P0, AXIS0)
    assert robot.sent("servoL") == []
    s = arm.status()
    assert s.protective_stop and not s.ok and "protective_stop" in s.faults


def test_emergency_stop_raises(arm, robot):
    robot.estop = True
    robot.safety_mode = 7
    with pytest.raises(EmergencyStop):
        arm.move_to(P0, AXIS0)
    assert arm.state().status.emergency_stop


def test_stopped_program_is_a_fault_while_streaming(arm, robot):
    robot.program_running = False
    with pytest.raises(DeviceFault, match="program_stopped"):
        arm.servo(P0, AXIS0)
    assert not arm.status().program_running


def test_move_to_restarts_a_stopped_script(arm, robot):
    robot.program_running = False
    arm.move_to(P0, AXIS0)
    assert robot.sent("reuploadScript") and robot.sent("moveL")


def test_robot_not_running_is_reported(arm, robot):
    robot.robot_mode = 5  # idle
    assert "robot_mode_5" in arm.status().faults
    with pytest.raises(DeviceFault):
        arm.servo(P0, AXIS0)


# -- lifecycle ----------------------------------------------------------------------------------


def test_close_is_safe_twice_and_stops(cfg, robot):
    arm = UR5Arm(cfg, lambda h, f: FakeControl(robot, h, f), lambda h, f: FakeReceive(robot, h, f),
                 dashboard_factory=FakeDashboard, sleep=lambda s: None)
    with arm:
        arm.move_to(P0, AXIS0)
    arm.close()
    names = [c[0] for c in robot.calls]
    assert names.count("stopL") == 1 and names.count("stopScript") == 1
    assert names.count("disconnect_control") == 1 and names.count("disconnect_receive") == 1
    with pytest.raises(DeviceFault, match="closed"):
        arm.servo(P0, AXIS0)
