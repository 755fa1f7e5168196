"""Mode Auto's settings, names and interface records (SI; turns for the net roll).

:class:`AutopilotConfig` (its rules' settings, all *estimates*), the tuned parameters
and their display (``SYMBOL``, :func:`show`: the console's units), the ranges Auto may
use (:func:`operator_ranges`), and what passes between the controller and
:class:`core.controller.autopilot.Autopilot` each tick: an :class:`Observation` in, a
:class:`Decision` out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from core.control_types import OPERATOR_LIMIT_BY_FIELD

#: the parameters Auto adapts (β, the offset's tilt about the heading, is left as set)
TUNED = ("speed", "theta_ar", "d", "alpha")
#: the climb's first direction per parameter: faster, wider, closer, more forward tilt
FIRST_DIRECTION = {"speed": 1, "theta_ar": 1, "d": -1, "alpha": 1}
SYMBOL = {"theta_ar": "θ_ar", "speed": "speed", "alpha": "α", "d": "d", "beta": "β"}
#: the recovery ladder, in order (then: pause and ask the operator)
LADDER = ("theta_ar", "d", "d_limit", "alpha", "turn")
TWO_PI = 2.0 * math.pi
#: events kept in ``Autopilot.log`` (the snapshot's ``AutopilotStatus.log``)
LOG_LENGTH = 8


@dataclass(frozen=True)
class AutopilotConfig:
    """The autopilot's settings (SI). All are *estimates* (choices), stated in the docs."""

    window_s: float = 8.0  # s, progress window of one evaluation
    settle_s: float = 2.0  # s after a change before the window starts
    stuck_speed: float = 0.3e-3  # m/s: below it over a window → the recovery ladder
    accept_gain: float = 0.10  # a probe is kept if the speed rose by this fraction …
    accept_abs: float = 0.05e-3  # m/s … and by at least this much
    backoff_s: float = 40.0  # s before a rejected direction is probed again (doubles)
    backoff_max_s: float = 640.0  # s
    step_speed: float = math.radians(60.0)  # rad/s, one climb step of each parameter
    step_theta_ar: float = math.radians(15.0)  # rad
    step_alpha: float = math.radians(2.0)  # rad
    step_d: float = 0.005  # m
    recover_theta_ar: float = math.radians(45.0)  # rad, recovery: a larger reciprocation
    recover_d: float = 0.020  # m, recovery: the magnet this much closer
    recover_alpha: float = math.radians(10.0)  # rad, recovery: a larger tilt
    spin_turns: float = 0.5  # turns of the capsule in the one-way turn (then back) …
    #: … and at most this |net roll| (turns) at its end: the ≈ 180° of twist beyond which
    #: obstruction follows clinically (PHYSICS.md). Where the capsule grips the wall the
    #: tissue's twist follows its net roll turn for turn (the long intestine, seed 0: a
    #: 2-turn one-way turn twisted the wall −722°, against ±75° for RRMA at θ_ar 90°)
    twist_budget_turns: float = 0.5
    #: Auto widens θ_ar at most to this fraction of the budget (0.6 → 108°): the
    #: reciprocation alone swings the capsule, and a gripped wall, by ±θ_ar, and the
    #: rest (72°) is left for what the capsule's roll does not show: the wall's creep
    #: (the long intestine, seed 2, at 135°: 217° of twist at 0.44 turn, 158°, of roll)
    #: and the mean roll (*estimate*; 0.75 before, 135°)
    theta_ar_budget_frac: float = 0.6
    #: × the budget (1 turn): a net roll beyond it is a winding, not the reciprocation's
    #: swing (≤ 0.3 turn at 108°); Auto pauses and asks the operator, again at every
    #: further turn, whatever the twist alarm is set to
    roll_ask_budgets: float = 2.0
    #: × the budget (0.75 turn): the net-roll guard turns back from here, or from
    #: ``roll_unwind`` × the alarm if that is lower, to half the budget
    roll_turn_budgets: float = 1.5
    #: the net-roll guard turning back this many times within ``rewind_window_s`` means
    #: something other than θ_ax winds the capsule (it tumbles, or the count lost the
    #: true roll): Auto pauses and asks the operator (the long intestine, seed 1: a turn
    #: back every 1.5 s for an hour while the wall's twist grew to 426°)
    rewinds: int = 3
    rewind_window_s: float = 60.0  # s
    #: the net roll turning faster than this × the field's rotation (the actuator's
    #: speed) over ``outrun_window_s``: the capsule cannot follow a field it outruns, so
    #: it tumbles (its axis swinging through the field) or the count slipped; its roll,
    #: and so the wall's twist, is no longer known → undo the recovery and ask. Measured
    #: (rrma-bench autopilot runs): ≤ 1.8 on study draws 0–4 and intestine seeds 0, 2, 3
    #: (it never tripped on the 10 draws), 3.4 in
    #: the long intestine's seed-1 tumble, where the true roll jumped 1 turn in 0.2 s
    #: and the count lost 2 turns (*estimate*)
    outrun_ratio: float = 2.5
    outrun_window_s: float = 0.2  # s
    slip_window_s: float = 5.0  # s
    slip_count: int = 2  # pole slips in the window → speed down
    ceiling_hold_s: float = 60.0  # s, the speed ceiling after slips (doubles when hit again)
    loc_window_s: float = 5.0  # s
    loc_bad_fraction: float = 0.05  # frames not ok in the window → d up
    loc_std_bad: float = 2e-3  # m, mean 1-σ position in the window → d up
    floor_hold_s: float = 120.0  # s, the d floor after poor localization (doubles)
    roll_guard: float = 0.4  # × alarm: above, no probe of more speed or θ_ar, no turn
    roll_unwind: float = 0.6  # × alarm: above, turn back …
    roll_unwind_to: float = 0.15  # × alarm: … until |net roll| is below this
    turn_probe_s: float = 1.0  # s: a turn back that winds further after this reverses
    height_margin: float = 0.005  # m above the controller's min_height for a new pose

    def validated(self) -> AutopilotConfig:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"AutopilotConfig.{f.name} must be > 0, got {v!r}")
        if not self.roll_unwind_to < self.roll_guard < self.roll_unwind < 1.0:
            raise ValueError("AutopilotConfig needs roll_unwind_to < roll_guard < roll_unwind < 1")
        return self

    def step(self, name: str) -> float:
        """One climb step of ``name`` (SI)."""
        return float(getattr(self, "step_" + name))


@dataclass
class Observation:
    """What Auto sees in one propelling tick (SI; turns for the roll)."""

    t: float  # s, controller time
    path: float  # m, signed filtered progress along the heading (Progress.path)
    net_roll: float  # turns
    theta_ax: float = math.pi  # rad, commanded actuator angle (unwrapped)
    alarm: float = 3.0  # turns, the net-roll alarm level
    alarm_status: str = ""  # TwistAlarm.status ("" when it does not act)
    lag: float | None = None  # rad, the field ahead of the measured moment (None: unknown)
    height_limited: bool = False  # the magnet is held at its minimum height this tick


@dataclass
class Decision:
    """What one tick of Auto asks of the controller."""

    changes: dict[str, float] = field(default_factory=dict)  # OperatorParams fields (SI)
    events: list[str] = field(default_factory=list)  # each change with its reason
    pause: str | None = None  # pause and ask the operator, with this reason


def show(name: str, value: float) -> str:
    """``value`` (SI) in the console's unit: "90°", "360°/s", "150 mm"."""
    lim = OPERATOR_LIMIT_BY_FIELD[name]
    unit = lim.label[lim.label.rfind("(") + 1:-1]
    v = value / lim.si_per_unit
    text = f"{v:.0f}" if abs(v - round(v)) < 0.05 else f"{v:.1f}"
    return f"{text} {unit}" if unit == "mm" else f"{text}{unit}"


def change_text(name: str, old: float, new: float, reason: str) -> str:
    """The event of a change: "θ_ar 90° → 105°: reason"."""
    return f"{SYMBOL[name]} {show(name, old)} → {show(name, new)}: {reason}"


def operator_ranges(min_distance: float, max_distance: float,
                    motor_max_speed: float) -> dict[str, tuple[float, float]]:
    """The tuned parameters' ranges (SI): OPERATOR_LIMITS narrowed by the controller's
    limits exactly as ``core.controller.config.validate_params`` checks them."""
    out = {}
    for name in TUNED:
        lim = OPERATOR_LIMIT_BY_FIELD[name]
        lo, hi = lim.lo_si, lim.hi_si
        if name == "d":
            lo, hi = max(lo, min_distance), min(hi, max_distance)
        elif name == "speed":
            hi = min(hi, motor_max_speed)
        out[name] = (lo, hi)
    return out
