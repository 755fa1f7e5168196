"""The twist (net-roll) alarm and what it does: warn, pause, or unwind.

The net roll (turns, ``Progress.net_roll``) is the observable proxy for the tissue's
twist. While propelling, ``|net roll| > net_roll_alarm`` (ControllerConfig, turns) raises
the alarm; the configured ``net_roll_action`` says what follows:

* ``warn``   — a warning in the snapshot, propulsion goes on;
* ``pause``  — propulsion pauses (motor stopped, arm holding; reason in the state). After a
  resume it pauses again at each further whole turn beyond the level it paused at, and is
  re-armed at the alarm level once |net roll| is back under it;
* ``unwind`` — the actuator turns the other way (the direction that brings the net roll
  back: tried first against the mode's rotation, reversed if |net roll| still grows after
  ``UNWIND_PROBE_S``) at the operator's speed until ``|net roll| ≤ net_roll_unwind_to``,
  brakes to rest, and the mode's schedule takes over again from the actual angle.

:class:`TwistAlarm` is stepped by the controller once per propelling tick
(``Controller._propel_step``); ``snapshot_fields()`` is what the snapshot carries
(``twist_alarm``, ``twist_alarm_action``, ``net_roll_alarm_turns``,
``net_roll_unwind_to_turns``). Units: turns, rad, rad/s, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from core.controller.config import NET_ROLL_ACTIONS, ControllerConfig
from core.schedules import ScheduleParams

#: s of unwinding after which the direction is checked (|net roll| must have dropped)
UNWIND_PROBE_S = 1.0
#: turns: the drop in |net roll| over the probe that confirms the unwinding direction
UNWIND_PROBE_TURNS = 0.05


class UnwindSchedule:
    """θ_ax turning steadily in ``direction`` (±1) at the schedule's speed under its
    acceleration limit, taking over the angle and velocity of the schedule it replaces
    (no jump); ``brake()`` brings it to rest. The interface of
    :class:`core.schedules.AngleSchedule` that the motor drive uses."""

    def __init__(self, params: ScheduleParams, theta: float, omega: float, direction: float):
        self._p = params.validated()
        self.theta, self.omega = float(theta), float(omega)
        self.direction = 1.0 if direction >= 0 else -1.0
        self.braking = False

    @property
    def params(self) -> ScheduleParams:
        return self._p

    def set_params(self, params: ScheduleParams) -> None:
        self._p = params.validated()  # the operator's speed and acceleration apply

    def brake(self) -> None:
        self.braking = True

    @property
    def at_rest(self) -> bool:
        return self.omega == 0.0

    def step(self, dt: float) -> float:
        """Advance by ``dt`` (s); returns θ_ax (rad, unwrapped)."""
        target = 0.0 if self.braking else self.direction * self._p.speed
        a = self._p.accel * dt
        self.omega += max(-a, min(a, target - self.omega))
        self.theta += self.omega * dt
        return self.theta


@dataclass(frozen=True)
class _DirectionCheck:
    """When the unwinding's direction is checked: from ``t`` (s), with |net roll| then
    ``abs_roll`` (turns)."""

    t: float
    abs_roll: float


@dataclass
class AlarmStep:
    """What one tick of the alarm asks of the controller: warnings to publish and, for
    ``pause``, the reason to pause with (None: go on)."""

    warnings: list[str] = field(default_factory=list)
    #: what each warning is about (same order): net_roll_turns, alarm_turns, unwinding,
    #: unwind_to_turns (turns)
    fields: list[dict] = field(default_factory=list)
    pause: str | None = None


def check_action(action: str) -> str:
    """The action's name, or ValueError listing the valid ones."""
    if action not in NET_ROLL_ACTIONS:
        raise ValueError(f"net_roll_action must be one of {', '.join(NET_ROLL_ACTIONS)}, "
                         f"got {action!r}")
    return action


class TwistAlarm:
    """The net-roll alarm's state and action (module doc). ``status``: "" (normal),
    "warn", "pause" (paused by the alarm), "unwinding" or "braking"."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.threshold = float(config.net_roll_alarm)
        self.action = check_action(config.net_roll_action)
        self.unwind_to = min(float(config.net_roll_unwind_to), self.threshold)
        self.status = ""
        self._pause_level = self.threshold
        #: the operator asked to unwind (request_unwind): this alarm unwinds once, to
        #: unwind_to, whatever its configured action
        self._manual = False
        self._unwinder: UnwindSchedule | None = None
        self._probe: _DirectionCheck | None = None
        self._started_at = 0.0  # |roll| when the unwinding started

    def snapshot_fields(self) -> dict:
        return {"twist_alarm": self.status, "twist_alarm_action": self.action,
                "net_roll_alarm_turns": self.threshold,
                "net_roll_unwind_to_turns": self.unwind_to if self.action == "unwind"
                else math.nan}

    def step(self, t: float, roll: float, drive, params: ScheduleParams) -> AlarmStep:
        """One propelling tick at controller time ``t`` (s) with net roll ``roll`` (turns);
        ``drive`` is the controller's MotorDrive (its ``schedule`` is swapped to unwind)."""
        out = AlarmStep()
        if self._unwinder is not None and drive.schedule is not self._unwinder:
            self._end_unwind()  # the drive dropped it (hold, restart): the phase is over
        over = abs(roll) > self.threshold
        if over or self._unwinder is not None:
            out.warnings.append(f"net roll {roll:+.1f} turns exceeds alarm "
                                f"{self.threshold:.1f}" if over else
                                f"unwinding: net roll {roll:+.1f} turns, to "
                                f"±{self.unwind_to:.1f}")
            out.fields.append({"net_roll_turns": float(roll), "alarm_turns": self.threshold,
                               "unwinding": not over, "unwind_to_turns": self.unwind_to})
        if self._manual or self._unwinder is not None and self.action != "unwind":
            self._unwind_step(t, roll, drive, params, out)
        elif self.action == "warn":
            self.status = "warn" if over else ""
        elif self.action == "pause":
            self._pause_step(roll, out)
        else:
            self._unwind_step(t, roll, drive, params, out)
        return out

    def _pause_step(self, roll: float, out: AlarmStep) -> None:
        if abs(roll) < self.threshold:
            self._pause_level = self.threshold  # re-armed
            self.status = ""
        elif abs(roll) > self._pause_level:
            out.pause = (f"twist alarm: net roll {roll:+.1f} turns beyond ±"
                         f"{self._pause_level:.1f}: paused (press Start to go on)")
            self._pause_level = math.floor(abs(roll)) + 1.0
            self.status = "pause"

    def _unwind_step(self, t: float, roll: float, drive, params: ScheduleParams,
                     out: AlarmStep) -> None:
        u = self._unwinder
        if u is None:
            level = self.unwind_to if self._manual else self.threshold
            if abs(roll) > level and drive.schedule is not None:
                self._start_unwind(t, roll, drive, params)
                self._manual = False  # (this unwinding is the one asked for)
            elif self._manual and abs(roll) <= level:
                self._manual = False  # nothing to unwind
                self.status = ""
            elif not self._manual:
                self.status = ""
            return
        if u.braking:
            if u.at_rest:
                drive.schedule = None  # the mode's schedule restarts from the actual angle
                self._end_unwind()
            return
        if abs(roll) <= self.unwind_to:
            u.brake()
            self.status = "braking"
            return
        probe = self._probe
        if probe is not None and t - probe.t >= UNWIND_PROBE_S:
            if abs(roll) > probe.abs_roll - UNWIND_PROBE_TURNS:  # the wrong way: turn round
                u.direction = -u.direction
            self._probe = None  # checked once
        if abs(roll) > self._started_at + 1.0:  # it winds further whichever way: stop
            out.pause = (f"twist alarm: unwinding failed (net roll {roll:+.1f} turns): "
                         "paused")
            drive.schedule = None
            self._end_unwind()
            self.status = "pause"

    def request_unwind(self) -> None:
        """The operator asks to unwind now (CommandKind.UNWIND): from the next propelling
        tick the actuator turns back until |net roll| ≤ ``unwind_to`` (module doc), then the
        mode's schedule goes on — with any configured action."""
        if self._unwinder is None:
            self._manual = True

    def _start_unwind(self, t: float, roll: float, drive, params: ScheduleParams) -> None:
        s = drive.schedule
        omega = float(getattr(s, "omega", 0.0))
        # against the rotation that wound it up (CRMA turns +θ_ax); the probe corrects it
        direction = -1.0 if omega >= 0 else 1.0
        self._unwinder = UnwindSchedule(params, float(s.theta), omega, direction)
        drive.schedule = self._unwinder
        self._probe = _DirectionCheck(t, abs(roll))
        self._started_at = abs(roll)
        self.status = "unwinding"

    def _end_unwind(self) -> None:
        self._unwinder = None
        self._probe = None
        self.status = ""
