"""SimArm: limits, workspace, blocking moves in simulated time, faults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.base import Arm, EmergencyStop, HardwareError, ProtectiveStop
from hardware.sim.arm import SimArm, WorkspaceError
from hardware.sim.params import WorldParams

P0 = (0.0, 0.0, 0.25)


def test_is_an_arm_and_reports_state():
    arm = SimArm(P0, (1, 0, 0))
    assert isinstance(arm, Arm)
    st = arm.state()
    np.testing.assert_allclose(st.p_actuator, P0)
    np.testing.assert_allclose(st.axis, [1, 0, 0])
    assert st.roll == 0.0 and st.status.ok


def test_workspace_refuses_far_and_low_targets():
    p = WorldParams()
    arm = SimArm(P0, (1, 0, 0), params=p)
    far = np.asarray(p.arm_base_position_m) + [0.0, -0.9, 0.3]
    with pytest.raises(WorkspaceError) as e:
        arm.servo(far, (1, 0, 0))
    assert "reach" in str(e.value) and "0.85" in str(e.value)
    with pytest.raises(WorkspaceError, match="minimum height"):
        arm.servo((0.0, 0.0, 0.05), (1, 0, 0))
    assert isinstance(e.value, HardwareError)
    with pytest.raises(ValueError, match="axis"):
        arm.servo(P0, (0, 0, 0))
    # the whole array area is reachable at the operating height
    for x in (-0.27, 0.27):
        for y in (-0.21, 0.21):
            arm.check_workspace((x, y, 0.23))


def test_speed_and_acceleration_limits_are_respected():
    p = WorldParams()
    arm = SimArm(P0, (1, 0, 0), params=p)
    target = np.array([0.3, -0.2, 0.35])
    arm.servo(target, (0, 1, 0))
    dt = 0.002
    prev_v = np.zeros(3)
    prev_axis = arm.axis.copy()
    peak = 0.0
    for _ in range(2000):
        arm.advance(dt)
        v = arm.velocity
        assert np.linalg.norm(v) <= p.arm_speed_m_s + 1e-9
        assert np.linalg.norm(v - prev_v) <= p.arm_accel_m_s2 * dt + 1e-9
        turn = math.acos(np.clip(arm.axis @ prev_axis, -1, 1))
        assert turn <= p.arm_slew_rad_s * dt + 1e-9
        prev_v, prev_axis = v, arm.axis.copy()
        peak = max(peak, float(np.linalg.norm(v)))
    np.testing.assert_allclose(arm.position, target, atol=1e-9)
    np.testing.assert_allclose(arm.axis, [0, 1, 0], atol=1e-9)
    # a 0.42 m move at 1.2 m/s²: the peak speed of a triangle profile √(a·d)
    dist = float(np.linalg.norm(target - np.asarray(P0)))
    assert peak == pytest.approx(min(p.arm_speed_m_s, math.sqrt(p.arm_accel_m_s2 * dist)), rel=0.02)


def test_move_to_blocks_in_simulated_time_through_the_step_callable():
    calls = []
    holder = {}

    def step(dt):
        calls.append(dt)
        holder["arm"].advance(dt)

    arm = SimArm(P0, (1, 0, 0), step=step)
    holder["arm"] = arm
    arm.move_to((0.1, 0.1, 0.3), (0, 0, 1))
    assert arm.arrived()
    assert len(calls) > 10
    np.testing.assert_allclose(arm.state().p_actuator, [0.1, 0.1, 0.3], atol=1e-6)
    with pytest.raises(ValueError, match="speed"):
        arm.move_to(P0, (1, 0, 0), speed=5.0)


def test_move_to_without_a_world_advances_the_arm_alone():
    arm = SimArm(P0, (1, 0, 0))
    arm.move_to((0.0, 0.1, 0.25), (1, 0, 0), speed=0.1)
    assert arm.arrived()
    assert arm.state().t > 1.0  # 0.1 m at ≤ 0.1 m/s takes > 1 s of simulated time


def test_faults_halt_and_refuse_until_cleared():
    arm = SimArm(P0, (1, 0, 0))
    arm.servo((0.2, 0.0, 0.25), (1, 0, 0))
    for _ in range(20):
        arm.advance(0.01)
    arm.inject_protective_stop()
    here = arm.position.copy()
    arm.advance(0.1)
    np.testing.assert_array_equal(arm.position, here)
    st = arm.state().status
    assert st.protective_stop and not st.ok and "protective_stop" in st.faults
    with pytest.raises(ProtectiveStop):
        arm.servo(P0, (1, 0, 0))
    arm.clear_faults()
    arm.move_to(P0, (1, 0, 0))  # servo would be a 1 m/s jump
    arm.inject_estop()
    with pytest.raises(EmergencyStop):
        arm.move_to(P0, (1, 0, 0))
    assert arm.state().status.emergency_stop
    arm.clear_faults()
    assert arm.state().status.ok


def test_stop_decelerates_within_the_limit_and_close_is_idempotent():
    p = WorldParams()
    arm = SimArm(P0, (1, 0, 0), params=p)
    arm.servo((0.3, 0.0, 0.25), (1, 0, 0))
    for _ in range(30):
        arm.advance(0.01)
    v0 = float(np.linalg.norm(arm.velocity))
    assert v0 > 0.2
    arm.stop()
    prev = arm.velocity
    for _ in range(100):
        arm.advance(0.01)
        assert np.linalg.norm(arm.velocity - prev) <= p.arm_accel_m_s2 * 0.01 + 1e-9
        prev = arm.velocity
    assert np.linalg.norm(arm.velocity) < 1e-9
    arm.close()
    arm.close()
    assert arm.closed
    with pytest.raises(HardwareError):
        arm.servo(P0, (1, 0, 0))
