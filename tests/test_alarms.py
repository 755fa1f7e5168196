"""The twist (net-roll) alarm's actions against scripted net rolls (core.controller.alarms),
and the controller acting on them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_controller import make, start_propelling

from core.controller import ControllerConfig
from core.controller.alarms import TwistAlarm, UnwindSchedule, check_action
from core.schedules import AngleSchedule, Mode, ScheduleParams

DT = 0.01
CRMA = ScheduleParams(Mode.CRMA, speed=math.radians(360.0))


class Drive:
    """What the alarm uses of the controller's MotorDrive: the schedule it steps."""

    def __init__(self, params: ScheduleParams = CRMA):
        self.schedule = AngleSchedule(params, theta0=math.pi)
        for _ in range(100):  # up to speed
            self.schedule.step(DT)

    def step(self) -> float:
        if self.schedule is None:  # as MotorDrive: a new schedule from the actual angle
            self.schedule = AngleSchedule(CRMA, theta0=math.pi)
        return self.schedule.step(DT)


def alarm(action: str, **kw) -> TwistAlarm:
    return TwistAlarm(ControllerConfig(net_roll_alarm=3.0, net_roll_action=action, **kw))


def test_actions_are_checked():
    assert check_action("unwind") == "unwind"
    with pytest.raises(ValueError, match="warn, pause, unwind"):
        check_action("ignore")
    with pytest.raises(ValueError, match="net_roll_action"):
        ControllerConfig(net_roll_action="ignore").validated()


def test_warn_warns_above_the_alarm_only_and_never_pauses():
    a, drive = alarm("warn"), Drive()
    script = [0.0, 2.9, 3.1, 5.0, 2.0, -3.5]
    steps = [a.step(k * DT, r, drive, CRMA) for k, r in enumerate(script)]
    assert [bool(s.warnings) for s in steps] == [False, False, True, True, False, True]
    assert all(s.pause is None for s in steps)
    assert "net roll -3.5 turns exceeds alarm 3.0" in steps[-1].warnings[0]
    assert steps[-1].fields == [{"net_roll_turns": -3.5, "alarm_turns": 3.0,
                                 "unwinding": False, "unwind_to_turns": a.unwind_to}]
    assert a.snapshot_fields()["twist_alarm"] == "warn"
    assert a.snapshot_fields()["net_roll_alarm_turns"] == 3.0


def test_pause_pauses_at_the_alarm_then_at_each_further_turn_and_rearms_below():
    a, drive = alarm("pause"), Drive()
    script = [1.0, 3.05, 3.2, 3.9, 4.05, 4.5, 2.0, 3.1]
    paused = [a.step(k * DT, r, drive, CRMA).pause is not None for k, r in enumerate(script)]
    # 3.05: crosses the alarm; 3.2 and 3.9: resumed, still the same turn; 4.05: one more
    # turn; below the alarm (2.0) re-arms it: 3.1 pauses again
    assert paused == [False, True, False, False, True, False, False, True]
    assert a.status == "pause"


def test_unwind_reverses_until_under_the_threshold_then_the_mode_resumes():
    a, drive = alarm("unwind", net_roll_unwind_to=0.5), Drive()
    roll = 3.5
    theta0 = drive.schedule.theta
    a.step(0.0, roll, drive, CRMA)
    assert isinstance(drive.schedule, UnwindSchedule) and a.status == "unwinding"
    thetas, t = [], 0.0
    while a.status == "unwinding" and t < 20.0:
        thetas.append(drive.step())
        t += DT
        roll = 3.5 + (thetas[-1] - theta0) / (2 * math.pi)  # the capsule follows the field
        a.step(t, roll, drive, CRMA)
    assert abs(roll) <= 0.5 + 0.05 and a.status == "braking"
    w = np.diff(thetas) / DT
    assert w[-1] == pytest.approx(-math.radians(360.0))  # turned back at the mode's speed
    assert np.all(np.abs(np.diff(w)) <= math.radians(3600.0) * DT + 1e-9)  # accel-limited
    while a.status == "braking":
        drive.step()
        t += DT
        a.step(t, roll, drive, CRMA)
    assert a.status == "" and drive.schedule is None  # the mode's schedule takes over
    drive.step()
    assert isinstance(drive.schedule, AngleSchedule)


def test_unwind_turns_round_when_the_first_direction_winds_further():
    a, drive = alarm("unwind"), Drive()
    theta0 = drive.schedule.theta
    roll, t = 3.5, 0.0
    a.step(t, roll, drive, CRMA)
    first = drive.schedule.direction
    while t < 1.2:
        th = drive.step()
        t += DT
        roll = 3.5 - (th - theta0) / (2 * math.pi)  # this capsule rolls the other way
        a.step(t, roll, drive, CRMA)
    assert drive.schedule.direction == -first


def test_unwind_that_cannot_bring_the_roll_back_pauses():
    a, drive = alarm("unwind"), Drive()
    a.step(0.0, 3.5, drive, CRMA)
    step = a.step(0.5, 4.6, drive, CRMA)  # wound a further turn while unwinding
    assert step.pause is not None and "unwinding failed" in step.pause
    assert drive.schedule is None and a.status == "pause"


def test_a_held_drive_ends_the_unwinding():
    a, drive = alarm("unwind"), Drive()
    a.step(0.0, 3.5, drive, CRMA)
    drive.schedule = None  # the controller held the motor (Stop, Pause, a fault)
    a.step(0.1, 1.0, drive, CRMA)
    assert a.status == "" and drive.schedule is None


def _controller(action: str):
    from core.control_types import OperatorParams

    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, arm_max_speed=0.5,
                           arm_max_accel=5.0, net_roll_alarm=1.0, net_roll_action=action,
                           net_roll_unwind_to=0.25, stuck_time=1e3)
    c, _arm, motor, _array, loc = make(cfg, OperatorParams(mode=Mode.CRMA))
    start_propelling(c)
    return c, motor, loc


def test_the_controller_pauses_on_the_alarm():
    """With ``pause``, a net roll over the alarm leaves PROPELLING with the alarm's reason;
    the snapshot carries the alarm's fields."""
    from core.control_types import ControllerState

    c, _motor, loc = _controller("pause")
    for _ in range(300):
        loc.roll += 2 * math.pi * DT  # one turn a second, scripted
        snap = c.tick()
        if snap.state != ControllerState.PROPELLING:
            break
    assert snap.state == ControllerState.PAUSED and "twist alarm" in snap.reason
    assert snap.twist_alarm == "pause" and snap.twist_alarm_action == "pause"
    assert snap.net_roll_alarm_turns == 1.0 and snap.net_roll_turns > 1.0


def test_the_controller_unwinds_a_capsule_that_follows_the_field():
    """With ``unwind``, a capsule rolling with the actuator (CRMA) is turned back under the
    threshold and propulsion goes on in the mode."""
    from core.control_types import ControllerState

    c, motor, loc = _controller("unwind")
    deg0 = motor.deg
    phases, rolls = [], []
    for _ in range(1500):
        loc.roll = math.radians(motor.deg - deg0)  # the capsule follows the field
        snap = c.tick()
        phases.append(snap.twist_alarm)
        rolls.append(snap.net_roll_turns)
        assert snap.state == ControllerState.PROPELLING, snap.reason
    assert "unwinding" in phases and "braking" in phases
    k = phases.index("braking")
    assert max(rolls[:k]) > 1.0 and abs(rolls[k]) <= 0.25 + 0.05
    assert phases[-1] in ("", "unwinding")  # back to the mode (and round again)


def test_the_operator_unwinds_a_paused_alarm_from_the_page():
    """``pause`` action: the alarm pauses; the operator's UNWIND command resumes with the
    actuator turned back until |net roll| ≤ the unwind level (a capsule that follows the
    field), then the mode goes on; UNWIND while IDLE is refused with a warning."""
    from core.control_types import Command, CommandKind, ControllerState

    c, motor, loc = _controller("pause")
    deg0 = motor.deg
    snap = None
    for _ in range(600):
        loc.roll = math.radians(motor.deg - deg0)
        snap = c.tick()
        if snap.state == ControllerState.PAUSED:
            break
    assert snap.state == ControllerState.PAUSED and snap.net_roll_turns > 1.0
    c.submit(Command(CommandKind.UNWIND, client="test"))
    phases, rolls = [], []
    for _ in range(1500):
        loc.roll = math.radians(motor.deg - deg0)
        snap = c.tick()
        phases.append(snap.twist_alarm)
        rolls.append(snap.net_roll_turns)
        if snap.twist_alarm == "" and "braking" in phases:
            break
    assert snap.state == ControllerState.PROPELLING, snap.reason
    assert "unwinding" in phases and "braking" in phases
    assert abs(rolls[phases.index("braking")]) <= 0.25 + 0.05
    c.submit(Command(CommandKind.STOP, client="test"))
    c.tick()
    c.submit(Command(CommandKind.UNWIND, client="test"))
    snap = c.tick()
    assert snap.state == ControllerState.IDLE
    assert "command_ignored" in snap.warning_codes
