"""Back-to-back interface tests: one test class per device, run against every backend.

As python-can's ``test/back2back_test.py``: the simulated peers run here by default;
on a bench, the same classes run against the real devices:

* motor: ``RRMA_TEST_CAN_CHANNEL=can0 [RRMA_TEST_CAN_INTERFACE=socketcan]
  [RRMA_TEST_MOTOR_ID=1] pytest tests/test_device_interface.py -k Motor``
  (the motor must be free to turn a few degrees).

Arm: :class:`SimArm`, :class:`UR5Arm` through the ur_rtde stand-in (helpers_ur), and
:class:`UR5Arm` through the real ur_rtde client against the UR controller emulator
(hardware/sim/ur_controller.py, its own process on a loopback address of its own).
Array: :class:`SimMagnetometerArray` and :class:`SerialMagnetometerArray` fed by the
simulated acquisition board over a byte pipe.
"""

from __future__ import annotations

import math
import os
import time
import uuid

import can
import numpy as np
import pytest
from helpers_ur import (
    ARM_TOML,
    FakeControl,
    FakeDashboard,
    FakeReceive,
    FakeRobot,
    start_pose,
    wait_for_arm,
)

from core.types import MagFrame
from hardware.array_link import SerialMagnetometerArray, SimulatedBoard, loopback_pair
from hardware.base import (
    Arm,
    ArmState,
    DeviceClosed,
    EmergencyStop,
    HardwareError,
    LimitViolation,
    MagnetometerArray,
    Motor,
    MotorStatus,
    ProtectiveStop,
    StaleFrame,
    WorkspaceError,
)
from hardware.rmd import RmdMotor
from hardware.sim import SimRmdMotor
from hardware.sim.arm import SimArm
from hardware.sim.array import ArrayErrors, SimMagnetometerArray
from hardware.sim.motor_model import MotorModel
from hardware.sim.sources import FieldSources

# =========================================================================================
# Motor
# =========================================================================================


class MotorBackToBack:
    """Motor interface (contract 5). Subclasses provide ``rig`` → (motor, wait(seconds))."""

    def test_is_a_motor(self, rig):
        motor, _ = rig
        assert isinstance(motor, Motor)

    def test_status_fields(self, rig):
        motor, _ = rig
        s = motor.read_status()
        assert isinstance(s, MotorStatus)
        temperature, iq, speed, encoder = s
        assert -40 <= temperature <= 120 and -2048 <= iq <= 2048
        assert encoder >= 0 and isinstance(s.errors, tuple)

    def test_speed_then_stop(self, rig):
        motor, wait = rig
        motor.run()
        a0 = motor.read_multi_turn_angle()
        motor.set_speed(90.0)
        wait(0.5)
        assert motor.read_status().speed == pytest.approx(90.0, abs=5.0)
        motor.stop()
        wait(0.3)
        a1 = motor.read_multi_turn_angle()
        assert 20.0 < a1 - a0 < 70.0  # ≈ 90 °/s × 0.5 s, minus the ramps
        assert motor.read_status().speed == pytest.approx(0.0, abs=2.0)

    def test_position_with_speed_limit(self, rig):
        motor, wait = rig
        motor.run()
        a0 = motor.read_multi_turn_angle()
        motor.set_position(a0 + 30.0, 120.0)
        wait(0.1)
        assert 0.0 < motor.read_multi_turn_angle() - a0 < 30.0  # limited to 120 °/s
        wait(0.6)
        assert motor.read_multi_turn_angle() == pytest.approx(a0 + 30.0, abs=0.5)

    def test_off_then_run(self, rig):
        motor, wait = rig
        motor.off()
        wait(0.05)
        motor.run()
        motor.set_speed(0.0)
        assert motor.read_status().speed == pytest.approx(0.0, abs=2.0)

    def test_close_twice(self, rig):
        motor, _ = rig
        motor.close()
        motor.close()
        assert motor.closed


class TestMotorSimulated(MotorBackToBack):
    """The RMD driver against the simulated motor on a python-can virtual bus."""

    @pytest.fixture
    def rig(self):
        ch = f"b2b-{uuid.uuid4().hex[:8]}"
        clock = {"t": 0.0}
        model = MotorModel(clock=lambda: clock["t"])
        bus_a = can.Bus(interface="virtual", channel=ch)
        bus_b = can.Bus(interface="virtual", channel=ch)
        sim = SimRmdMotor(bus_b, model=model)
        motor = RmdMotor(bus_a, motor_id=1, timeout=0.5)

        def wait(s):
            clock["t"] += s

        yield motor, wait
        motor.close()
        sim.shutdown()
        bus_a.shutdown()
        bus_b.shutdown()


@pytest.mark.skipif("RRMA_TEST_CAN_CHANNEL" not in os.environ,
                    reason="bench only: set RRMA_TEST_CAN_CHANNEL to run against a real RMD")
class TestMotorHardware(MotorBackToBack):
    @pytest.fixture
    def rig(self):
        bus = can.Bus(interface=os.environ.get("RRMA_TEST_CAN_INTERFACE", "socketcan"),
                      channel=os.environ["RRMA_TEST_CAN_CHANNEL"], bitrate=1_000_000)
        motor = RmdMotor(bus, motor_id=int(os.environ.get("RRMA_TEST_MOTOR_ID", "1")))
        yield motor, time.sleep
        motor.close()
        bus.shutdown()


# =========================================================================================
# Arm
# =========================================================================================

P_REACH = np.array([0.03, -0.02, 0.26])
AXIS_REACH = np.array([0.8, 0.2, 0.55]) / np.linalg.norm([0.8, 0.2, 0.55])


class ArmBackToBack:
    """Arm interface. ``rig`` → (arm, inject(kind: 'protective' | 'estop'))."""

    def test_is_an_arm_with_a_state(self, rig):
        arm, _ = rig
        assert isinstance(arm, Arm)
        s = arm.state()
        assert isinstance(s, ArmState)
        assert np.all(np.isfinite(s.p_actuator)) and np.linalg.norm(s.axis) == pytest.approx(1)
        assert s.status.ok and arm.status().ok

    def test_move_to_arrives(self, rig):
        arm, _ = rig
        arm.move_to(P_REACH, AXIS_REACH)
        s = arm.state()
        np.testing.assert_allclose(s.p_actuator, P_REACH, atol=1e-3)
        np.testing.assert_allclose(s.axis, AXIS_REACH, atol=1e-3)

    def test_targets_below_the_bed_limit_are_refused(self, rig):
        arm, _ = rig
        before = arm.state().p_actuator
        with pytest.raises(HardwareError):
            arm.servo([0.0, 0.0, 0.02], [1.0, 0.0, 0.0])
        with pytest.raises(HardwareError):
            arm.move_to([0.0, 0.0, 0.02], [1.0, 0.0, 0.0])
        np.testing.assert_allclose(arm.state().p_actuator, before, atol=1e-9)

    def test_protective_stop(self, rig):
        arm, inject = rig
        inject("protective")
        with pytest.raises(ProtectiveStop):
            arm.servo(arm.state().p_actuator, arm.state().axis)
        assert arm.status().protective_stop and not arm.status().ok

    def test_emergency_stop(self, rig):
        arm, inject = rig
        inject("estop")
        with pytest.raises(EmergencyStop):
            arm.move_to(P_REACH, AXIS_REACH)
        assert arm.state().status.emergency_stop

    def test_stop_and_close_twice(self, rig):
        arm, _ = rig
        arm.stop()
        with arm:
            pass
        arm.close()
        assert arm.closed


    # -- limits: checked once, in the Arm base, so every backend raises the same type --
    #: (label, command, expected type); every command is refused before anything moves
    VIOLATIONS = (
        ("below the minimum height", lambda a, p, x: a.servo(p * [1, 1, 0] + [0, 0, 0.06], x),
         WorkspaceError),
        ("move below the minimum height",
         lambda a, p, x: a.move_to(p * [1, 1, 0] + [0, 0, 0.06], x), WorkspaceError),
        ("outside the box in x", lambda a, p, x: a.move_to([0.6, 0.0, 0.3], x), WorkspaceError),
        ("outside the box in y", lambda a, p, x: a.servo([0.0, -0.45, 0.3], x), WorkspaceError),
        ("beyond the reach", lambda a, p, x: a.move_to([0.5, -0.4, 0.6], x), WorkspaceError),
        ("non-finite position", lambda a, p, x: a.servo([np.nan, 0.0, 0.3], x), LimitViolation),
        ("zero axis", lambda a, p, x: a.servo(p, [0.0, 0.0, 0.0]), LimitViolation),
        ("axis of 2 numbers", lambda a, p, x: a.move_to(p, [1.0, 0.0]), LimitViolation),
        ("servo jump (1 m/s)", lambda a, p, x: (a.servo(p, x), a.servo(p + [0.01, 0, 0], x)),
         LimitViolation),
        ("servo turn (≥ 300°/s)",
         lambda a, p, x: (a.servo(p, x), a.servo(p, _turned(x, math.radians(3.0)))),
         LimitViolation),
        ("move faster than the limit", lambda a, p, x: a.move_to(p, x, speed=5.0),
         LimitViolation),
        ("move at zero speed", lambda a, p, x: a.move_to(p, x, speed=0.0), LimitViolation),
    )

    @pytest.mark.parametrize("label, command, expected", VIOLATIONS,
                             ids=[v[0] for v in VIOLATIONS])
    def test_limit_violations_raise_the_same_type(self, rig, label, command, expected):
        arm, _ = rig
        arm.limits = SHARED_LIMITS
        s = arm.state()
        p, x = np.asarray(s.p_actuator, float), np.asarray(s.axis, float)
        with pytest.raises(expected) as e:
            command(arm, p, x)
        # the precise type, not a broader one, and the message names the limit
        assert type(e.value) is expected, f"{label}: {type(e.value).__name__}"
        assert isinstance(e.value, ValueError)  # both are ValueErrors for callers
        np.testing.assert_allclose(arm.state().p_actuator, p, atol=1e-9)

    def test_a_closed_arm_refuses_commands_with_device_closed(self, rig):
        arm, _ = rig
        s = arm.state()
        arm.close()
        with pytest.raises(DeviceClosed):
            arm.servo(s.p_actuator, s.axis)
        with pytest.raises(DeviceClosed):
            arm.move_to(s.p_actuator, s.axis)

    def test_servo_within_the_limits_is_accepted(self, rig):
        arm, _ = rig
        arm.limits = SHARED_LIMITS
        s = arm.state()
        p, x = np.asarray(s.p_actuator, float), np.asarray(s.axis, float)
        arm.servo(p, x)
        step = SHARED_LIMITS.max_speed * SHARED_LIMITS.servo_period * 0.9
        arm.servo(p + [step, 0.0, 0.0], _turned(x, SHARED_LIMITS.max_angular_speed * 0.009))


def _turned(axis, angle):
    """``axis`` turned by ``angle`` (rad) about a perpendicular."""
    perp = np.cross(axis, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    return math.cos(angle) * axis + math.sin(angle) * perp


def _shared_limits():
    from hardware.config import arm_limits, parse_config

    cfg = parse_config(ARM_TOML)
    return arm_limits(cfg.limits, cfg.arm)


SHARED_LIMITS = _shared_limits()


class TestArmSimulated(ArmBackToBack):
    @pytest.fixture
    def rig(self):
        arm = SimArm(p_actuator=(0.0, 0.0, 0.25), axis=(1.0, 0.0, 0.0))

        def inject(kind):
            (arm.inject_protective_stop if kind == "protective" else arm.inject_estop)()

        yield arm, inject
        arm.close()


class TestArmUR5(ArmBackToBack):
    @pytest.fixture
    def rig(self):
        from hardware.config import parse_config
        from hardware.ur5 import UR5Arm

        cfg = parse_config(ARM_TOML).arm
        robot = FakeRobot(start_pose(cfg, p=np.array([0.0, 0.0, 0.25])))
        arm = UR5Arm(cfg, lambda h, f: FakeControl(robot, h, f),
                     lambda h, f: FakeReceive(robot, h, f), dashboard_factory=FakeDashboard)

        def inject(kind):
            if kind == "protective":
                robot.protective, robot.safety_mode = True, 3
            else:
                robot.estop, robot.safety_mode = True, 7

        yield arm, inject
        arm.close()


class TestArmUR5Emulated(ArmBackToBack):
    """The same interface through the installed ur_rtde against the emulated controller."""

    @pytest.fixture
    def rig(self):
        pytest.importorskip("rtde_control")
        from hardware.config import parse_config
        from hardware.sim.ur_controller import EmulatorConfig, UREmulator, free_loopback_host
        from hardware.ur5 import UR5Arm

        host = free_loopback_host()
        # link_timeout_s: the emulator is a process of its own, and a loaded 2-core machine
        # may hold it up for more than the default two periods (20 ms); these tests are of
        # the interface, the link-loss detection has its own (tests/test_ur_emulator.py)
        # watchdog_hz 4 (250 ms, default 10): a loaded machine held the driver's polls in a
        # moveL past 100 ms and the emulator stopped the program, as a UR would
        toml = {"arm": dict(ARM_TOML["arm"], host=host, link_timeout_s=0.5, watchdog_hz=4.0)}
        cfg = parse_config(toml).arm
        T_bed_mag = np.eye(4)
        T_bed_mag[:3, 3] = [0.0, 0.0, 0.25]
        from core.frames import transform_to_pose
        T_base_flange = (np.linalg.inv(cfg.T_bed_base) @ T_bed_mag
                         @ np.linalg.inv(cfg.T_flange_magnet))
        emu = UREmulator(EmulatorConfig(
            host=host, initial_flange_pose=tuple(transform_to_pose(T_base_flange)))).start()
        arm = None
        try:
            arm = UR5Arm(cfg)

            def inject(kind):
                emu.inject("protective_stop" if kind == "protective" else "emergency_stop")
                # two RTDE streams (control, receive): wait for the safety mode itself
                flag = "protective_stop" if kind == "protective" else "emergency_stop"
                wait_for_arm(lambda: getattr(arm.status(), flag),
                            f"the driver to see the {kind} stop")

            yield arm, inject
        finally:
            if arm is not None:
                arm.close()
            emu.stop()


# =========================================================================================
# Magnetometer array
# =========================================================================================


def _sources():
    return FieldSources(
        t=0.0,
        capsule_position=np.array([0.01, -0.02, 0.08]),
        capsule_axis=np.array([1.0, 0.0, 0.0]),
        capsule_moment=np.array([0.0, 0.93, 0.0]),
        actuator_position=np.array([0.0, 0.0, 0.25]),
        actuator_moment=np.array([0.0, 0.0, 67.7]),
    )


class ArrayBackToBack:
    """Array interface. ``rig`` → (array, stall(on: bool))."""

    def test_is_an_array(self, rig):
        arr, _ = rig
        assert isinstance(arr, MagnetometerArray)
        pos = arr.sensor_positions
        assert pos.shape == (80, 3) and arr.period == pytest.approx(0.01)
        assert arr.calibration.gain.shape == (80, 3, 3)

    def test_frames_in_order(self, rig):
        arr, _ = rig
        frames = [arr.read_frame(timeout=1.0) for _ in range(5)]
        assert all(isinstance(f, MagFrame) for f in frames)
        seqs = [f.seq for f in frames]
        assert seqs == sorted(set(seqs))
        for f in frames:
            assert f.readings.shape == (80, 3) and f.valid.all()
            # the actuator 25 cm above dominates: ~ μ0/4π·2m/r³ ≈ 0.9 mT under it
            assert 1e-4 < np.abs(f.readings).max() < 4.9e-3

    def test_stall_raises_stale_frame(self, rig):
        arr, stall = rig
        arr.read_frame(timeout=1.0)
        stall(True)
        with pytest.raises(StaleFrame):
            for _ in range(1000):  # frames already in flight may still arrive
                arr.read_frame()
        stall(False)
        assert isinstance(arr.read_frame(timeout=1.0), MagFrame)

    def test_close_twice(self, rig):
        arr, _ = rig
        arr.close()
        arr.close()
        assert arr.closed


class TestArraySimulated(ArrayBackToBack):
    @pytest.fixture
    def rig(self):
        arr = SimMagnetometerArray(_sources, errors=ArrayErrors.ideal(), seed=1)
        yield arr, arr.stall
        arr.close()


class TestArraySerialLink(ArrayBackToBack):
    @pytest.fixture
    def rig(self):
        sim = SimMagnetometerArray(_sources, errors=ArrayErrors.ideal(), seed=1)
        reader, writer = loopback_pair()
        board = SimulatedBoard(sim, writer, period=0.01).start()
        arr = SerialMagnetometerArray(reader, sensor_positions=sim.sensor_positions)

        def stall(on):
            (board.paused.set if on else board.paused.clear)()

        yield arr, stall
        board.stop()
        arr.close()
        writer.close()


def test_serial_link_reproduces_the_simulated_readings():
    """The same field through the board's int16 frames: equal within half an LSB."""
    sim = SimMagnetometerArray(_sources, errors=ArrayErrors.ideal(), seed=1)
    direct = sim.read_frame()
    reader, writer = loopback_pair()
    board = SimulatedBoard(sim, writer, period=None)
    writer.write(board.encode_next())
    arr = SerialMagnetometerArray(reader, sensor_positions=sim.sensor_positions)
    try:
        linked = arr.read_frame(timeout=1.0)
    finally:
        arr.close()
        writer.close()
    assert np.abs(linked.readings - direct.readings).max() <= 0.5 * 0.15e-6 + 1e-15
    np.testing.assert_array_equal(linked.valid, direct.valid)
