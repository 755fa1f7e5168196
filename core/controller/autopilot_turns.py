"""Mode Auto's turns: the recovery's one-way turn, its way back, the net-roll guard's turn
back (SI; turns for the net roll).

A turn swaps the motor drive's schedule for an :class:`~core.controller.alarms.UnwindSchedule`
(θ_ax turning steadily one way, taking over the angle and speed of the schedule it
replaces), brakes it when its goal is reached (or at its time limit), and, at rest, hands
the angle back to the RRMA reciprocation. A schedule swapped away by someone else (a hold,
the twist alarm, a stop) ends the turn.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from core.control_types import AutoPhase, OperatorParams
from core.controller.alarms import UnwindSchedule
from core.controller.autopilot_types import TWO_PI, AutopilotConfig, Observation
from core.schedules import AngleSchedule, Mode, ScheduleParams


class TurnKind(StrEnum):
    SPIN = "spin"  # the recovery's one-way turn
    BACK = "back"  # the one-way turn's way back
    ROLL = "roll"  # the net-roll guard's turn back


@dataclass
class Turn:
    """The turn running: θ_ax turns in ``direction`` (±1) from ``t0`` (s), when the net
    roll was ``roll0`` (turns), until ``goal`` (turns: SPIN the roll turned, BACK the roll
    left of the spin's, ROLL |net roll|) or ``t_max`` (s). ``sign``: BACK, the sign of the
    spin's roll change; ``probed``: ROLL, whether its direction has been checked."""

    kind: TurnKind
    direction: float
    t0: float
    roll0: float
    goal: float
    t_max: float
    sched: UnwindSchedule
    sign: float = 0.0
    probed: bool = False


def rrma_params(sched: ScheduleParams, params: OperatorParams) -> ScheduleParams:
    """The RRMA schedule parameters of Auto's current settings."""
    return ScheduleParams(Mode.RRMA, params.theta_ar, params.speed, sched.accel)


class Turns:
    """The turn Auto runs, if any (``current``). ``drive`` is the controller's MotorDrive
    (its ``schedule`` is swapped)."""

    def __init__(self, config: AutopilotConfig):
        self.config = config
        self.current: Turn | None = None

    def start(self, obs: Observation, params: OperatorParams, drive, kind: TurnKind,
              direction: float, goal: float) -> AutoPhase:
        """A SPIN or ROLL turn from now; returns the phase it puts Auto in."""
        s = drive.schedule
        sched = UnwindSchedule(rrma_params(s.params, params), float(s.theta),
                               float(getattr(s, "omega", 0.0)), direction)
        drive.schedule = sched
        turns = goal if kind == TurnKind.SPIN else abs(obs.net_roll) + 1.0
        t_max = obs.t + 2.0 * turns * TWO_PI / params.speed + 2.0
        self.current = Turn(kind, direction, obs.t, obs.net_roll, goal, t_max, sched)
        return AutoPhase.ONE_WAY_TURN if kind == TurnKind.SPIN else AutoPhase.TURNING_BACK

    def step(self, obs: Observation, params: OperatorParams, drive,
             events: list[str]) -> AutoPhase | None:
        """One tick of the turn running; its events appended to ``events``. Returns the
        phase Auto is in when the turn ended (``current`` None) or became its way back,
        else None (it goes on)."""
        tr = self.current
        assert tr is not None
        if drive is None or drive.schedule is not tr.sched:  # dropped (hold, alarm, stop)
            self.current = None
            return AutoPhase.CLIMB
        if tr.sched.braking:
            return self._rested(obs, params, drive, events) if tr.sched.at_rest else None
        moved = obs.net_roll - tr.roll0
        if tr.kind == TurnKind.SPIN:  # it stops in time: the braking distance counts (≈ 18°
            sp = tr.sched.params  # from 360°/s at 3600°/s², past a 0.5-turn budget otherwise)
            braking = tr.sched.omega * tr.sched.omega / (2.0 * sp.accel * TWO_PI)
            done = abs(moved) + braking >= tr.goal
        elif tr.kind == TurnKind.BACK:
            done = moved * tr.sign <= tr.goal
        else:
            done = abs(obs.net_roll) <= tr.goal
            if not tr.probed and obs.t - tr.t0 >= self.config.turn_probe_s:
                tr.probed = True
                if abs(obs.net_roll) > abs(tr.roll0) + 0.05:  # it winds further: reverse
                    tr.sched.direction = -tr.sched.direction
        if done or obs.t >= tr.t_max:
            tr.sched.brake()
        return None

    def _rested(self, obs: Observation, params: OperatorParams, drive,
                events: list[str]) -> AutoPhase:
        tr = self.current
        assert tr is not None
        moved = obs.net_roll - tr.roll0
        if tr.kind == TurnKind.SPIN and abs(moved) >= 0.1:
            sched = UnwindSchedule(tr.sched.params, tr.sched.theta, 0.0, -tr.direction)
            drive.schedule = sched
            self.current = Turn(TurnKind.BACK, -tr.direction, obs.t, tr.roll0, 0.1,
                                obs.t + 1.5 * (obs.t - tr.t0) + 2.0, sched,
                                sign=1.0 if moved > 0 else -1.0)
            events.append(f"one-way turn done ({moved:+.2f} turns of net roll): turning "
                          "the same back")
            return AutoPhase.TURNING_BACK
        drive.schedule = AngleSchedule(rrma_params(tr.sched.params, params),
                                       theta0=tr.sched.theta)
        self.current = None
        events.append(f"turn over: net roll {obs.net_roll:+.2f} turns; reciprocation again")
        return AutoPhase.RECOVER if tr.kind != TurnKind.ROLL else AutoPhase.CLIMB

    def hand_over(self, drive, params: OperatorParams) -> None:
        """The mode changes away from Auto: a turn in progress hands its angle and speed
        to the new mode's schedule (no jump; it brakes under its limits)."""
        tr = self.current
        if tr is not None and drive is not None and drive.schedule is tr.sched:
            s = AngleSchedule(rrma_params(tr.sched.params, params), theta0=tr.sched.theta)
            s.omega = tr.sched.omega
            drive.schedule = s
        self.current = None
