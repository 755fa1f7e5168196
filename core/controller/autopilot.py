"""Mode Auto: the autopilot that tunes θ_ar, the actuator speed, α and d while propelling.

The paper (Sec. III-B, IV) sets α = 10°, d = 15 cm, θ_ar = 90°, 360°/s "empirically";
the best setting changes along the bowel. Auto starts from the operator's settings (the
paper's point by default: OperatorParams) and adapts them within the operator's limits
(``OPERATOR_LIMITS``, narrowed by the controller's own limits and by any range the
operator gives Auto) and the safety envelope (the arm's workspace and reach, the
magnet's minimum height), from what the controller measures:

* progress: the signed, filtered path along the heading (``Progress.path``: the
  tracker's estimate low-pass filtered, unquantized), as a speed over a window of
  ``window_s`` that starts ``settle_s`` after the last change — never from one frame;
* the net roll (turns) and the twist alarm's state;
* synchrony: pole slips, counted when the measured moment's lag behind the actuator's
  field (both projected on the plane normal to the heading) wraps past ±180°;
* localization quality: the fraction of frames not ``ok`` and the mean 1-σ position.

Method: a rule set with hysteresis around a perturb-and-observe climb (a discrete
extremum seeker), see ``docs/controller.md`` for why. Per tick, in this order:

0. the winding guard (|net roll| past ``roll_ask_budgets`` × the twist budget) and the
   tumble guard (the net roll outrunning the field ``outrun_ratio`` ×: the recovery's
   closer d and larger α undone) pause and ask the operator, a turn included;
1. a one-way turn or a turn back in progress runs to its end (nothing else changes);
2. while the twist alarm acts (``TwistAlarm.status``), nothing changes;
3. guards, at once: |net roll| above ``roll_unwind`` × the alarm (or
   ``roll_turn_budgets`` × the twist budget) → the recovery's closer d and larger α
   undone, and turn back (the ``rewinds``-th turn back within ``rewind_window_s`` asks
   the operator instead); ``slip_count`` pole slips in ``slip_window_s`` → speed
   one step down and a ceiling there for ``ceiling_hold_s`` (doubling each time it is
   hit again); localization poor → d one step up and a floor there for ``floor_hold_s``
   (doubling); the magnet held at its minimum height → d one step up;
4. at the end of a window: a probe running is kept if the speed rose by
   ``accept_gain`` (relative) and ``accept_abs``, else reverted, and that direction of
   that parameter waits ``backoff_s`` before its next probe (doubling each rejection up
   to ``backoff_max_s``: the probing dies down where nothing helps; a probe that looks
   better is confirmed over a second window and kept on the mean of both); else below
   ``stuck_speed`` the recovery ladder takes its next step (a larger θ_ar, d closer,
   d down to its limit, a larger α, a one-way turn of ``spin_turns`` with the same turn
   back after), and when it is exhausted Auto pauses and asks the operator; else the
   next probe: one step of one parameter (speed, θ_ar, d, α in turn, the last good
   direction first).

Every change is an event with its reason (``Decision.events``); a frozen parameter
(``freeze``) is never changed; Stop and E-stop act in the controller before Auto runs.
Units: SI (m, rad, rad/s, s, turns for the net roll).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields, replace
from typing import Any

from core import magnetics
from core.control_types import OPERATOR_LIMIT_BY_FIELD, OperatorParams
from core.controller.alarms import UnwindSchedule
from core.schedules import AngleSchedule, Mode, ScheduleParams

#: the parameters Auto adapts (β, the offset's tilt about the heading, is left as set)
TUNED = ("speed", "theta_ar", "d", "alpha")
#: the climb's first direction per parameter: faster, wider, closer, more forward tilt
FIRST_DIRECTION = {"speed": 1, "theta_ar": 1, "d": -1, "alpha": 1}
SYMBOL = {"theta_ar": "θ_ar", "speed": "speed", "alpha": "α", "d": "d", "beta": "β"}
#: the recovery ladder, in order (then: pause and ask the operator)
LADDER = ("theta_ar", "d", "d_limit", "alpha", "turn")
_TWO_PI = 2.0 * math.pi
#: events kept in ``Autopilot.log`` (the snapshot's ``autopilot["log"]``)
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


@dataclass
class _Turn:
    kind: str  # "spin" (one-way), "back" (the spin's return), "roll" (net roll guard)
    direction: float
    t0: float
    roll0: float
    goal: float  # turns
    t_max: float
    sched: UnwindSchedule
    sign: float = 0.0  # "back": the sign of the spin's roll change
    probed: bool = False


def moment_lag(p_c, m_c, heading, p_a, m_a) -> float | None:
    """The angle (rad, (−π, π]) from the capsule's measured moment ``m_c`` to the
    actuator's dipole field at ``p_c``, both projected on the plane normal to ``heading``
    (positive: the field ahead about the heading); None when either projection vanishes
    (or the field is not finite: ``p_c`` at ``p_a``). ``p_c``, ``p_a`` (3,) m; ``m_c``
    direction; ``heading`` unit (3,); ``m_a`` (3,) A·m². The field is
    :func:`core.magnetics.dipole_field` (T; only its direction matters), the projections
    scalar arithmetic (once a tick)."""
    b0, b1, b2 = (float(v) for v in magnetics.dipole_field(p_c, p_a, m_a))
    h0, h1, h2 = float(heading[0]), float(heading[1]), float(heading[2])
    m = (float(m_c[0]), float(m_c[1]), float(m_c[2]))
    bb = b0 * b0 + b1 * b1 + b2 * b2
    bh = b0 * h0 + b1 * h1 + b2 * h2
    mh = m[0] * h0 + m[1] * h1 + m[2] * h2
    b = (b0 - bh * h0, b1 - bh * h1, b2 - bh * h2)
    m = (m[0] - mh * h0, m[1] - mh * h1, m[2] - mh * h2)
    nb = b[0] * b[0] + b[1] * b[1] + b[2] * b[2]
    nm = m[0] * m[0] + m[1] * m[1] + m[2] * m[2]
    if not nb > 1e-30 * bb or nm <= 1e-12:  # (False for a non-finite field too)
        return None
    cx = m[1] * b[2] - m[2] * b[1]
    cy = m[2] * b[0] - m[0] * b[2]
    cz = m[0] * b[1] - m[1] * b[0]
    return math.atan2(h0 * cx + h1 * cy + h2 * cz, m[0] * b[0] + m[1] * b[1] + m[2] * b[2])


def show(name: str, value: float) -> str:
    """``value`` (SI) in the console's unit: "90°", "360°/s", "150 mm"."""
    lim = OPERATOR_LIMIT_BY_FIELD[name]
    unit = lim.label[lim.label.rfind("(") + 1:-1]
    v = value / lim.si_per_unit
    text = f"{v:.0f}" if abs(v - round(v)) < 0.05 else f"{v:.1f}"
    return f"{text} {unit}" if unit == "mm" else f"{text}{unit}"


def change_text(name: str, old: float, new: float, reason: str) -> str:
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


class Autopilot:
    """The decision logic of mode Auto (module doc). The controller calls
    :meth:`note_frame` for every fresh frame while propelling in Auto, :meth:`step`
    once per propelling tick, :meth:`begin` when propulsion (re)starts, :meth:`leave`
    when the mode changes away, and :meth:`command` for the operator's Auto settings.

    ``ranges``: name → (lo, hi) SI, the limits it may use (``operator_ranges``).
    ``step(..., drive, feasible)``: ``drive`` is the controller's MotorDrive (its
    ``schedule`` is swapped for a one-way turn, as the twist alarm does); ``feasible``
    (``dict`` of changes → None, or the reason the pose would leave the envelope) checks
    a new α or d against the arm's limits and the magnet's minimum height.
    """

    def __init__(self, ranges: dict[str, tuple[float, float]],
                 config: AutopilotConfig | None = None):
        self.config = (config or AutopilotConfig()).validated()
        self.limits = {k: (float(lo), float(hi)) for k, (lo, hi) in ranges.items()}
        self.frozen: set[str] = set()
        self.ranges: dict[str, tuple[float, float]] = {}  # the operator's, for Auto
        #: the latest events, [t (s, controller time), text], newest last (``note``): the
        #: console shows them from any snapshot, whichever ticks it samples
        self.log: deque[list] = deque(maxlen=LOG_LENGTH)
        self.n_events = 0
        self.reset(0.0)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, t: float) -> None:
        """Forget everything learned (Start from IDLE); frozen parameters and the
        operator's ranges stay."""
        self._bounds: dict[str, tuple[str, float, float, float]] = {}  # name → kind, v, until, hold
        self._backoff: dict[tuple[str, int], tuple[float, float]] = {}  # → (until, hold)
        self._pref = dict(FIRST_DIRECTION)
        self._order = 0
        self._repeat: str | None = None
        self.slips_total = 0
        self.relaxed = 0
        self.asks = 0
        self.n_changes = 0
        self.cost = [0.0, 0.0, 0, 0]  # step(): Σ s, max s, ticks, ticks over 0.1 ms
        self._corr = 0.0
        self._ask_roll = self.config.roll_ask_budgets * self.config.twist_budget_turns
        self._turn: _Turn | None = None
        #: the recovery's d/α changes still in force, (name, value before, step), kept
        #: across a pause and resume (the settings are): ``_relax`` undoes them
        self._undo: list[tuple[str, float, int]] = []
        self._rewinds: deque[float] = deque()  # times the net-roll guard turned back
        self.begin(t)

    def begin(self, t: float) -> None:
        """Propulsion (re)starts: a fresh window, the ladder from its first step."""
        self.phase = "climb"
        self._probe: tuple[str, float, float, float, int] | None = None
        self._confirm: float | None = None  # a probe's first window's speed, if it was better
        self._ladder = 0
        self._v_ref: float | None = None
        self.v_last: float | None = None
        self._slips: deque[float] = deque()
        self._rolls: deque[tuple[float, float]] = deque()  # (t, net roll), outrun window
        self._lag_prev: float | None = None
        self._loc: deque[tuple[float, bool, float]] = deque()
        self._loc_sum = [0, 0.0]  # frames not ok, Σ position 1-σ
        self._prev: tuple[float, float] | None = None  # (θ_ax, roll) of the last tick
        self._height_t = -math.inf
        self._ranges_dirty = True
        self._held = False
        self._restart(t)

    def held(self, t: float) -> None:
        """Propulsion goes on after the controller held on lost localization: the window
        starts again and the localization guard acts at the next tick."""
        self._held = True
        self._probe = self._confirm = None
        self._restart(t)

    def leave(self, drive, params: OperatorParams) -> None:
        """The mode changes away from Auto: a turn in progress hands its angle and speed
        to the new mode's schedule (no jump; it brakes under its limits)."""
        tr = self._turn
        if tr is not None and drive is not None and drive.schedule is tr.sched:
            s = AngleSchedule(_rrma(tr.sched.params, params), theta0=tr.sched.theta)
            s.omega = tr.sched.omega
            drive.schedule = s
        self._turn = None
        self.phase = "off"

    def _restart(self, t: float, settle: bool = True) -> None:
        self._win_t0 = t + (self.config.settle_s if settle else 0.0)
        self._win_path: float | None = None

    # ------------------------------------------------------------------ operator
    def check_command(self, params: dict) -> None:
        """ValueError naming what is wrong in an AUTOPILOT command's ``params``."""
        unknown = sorted(set(params) - {"freeze", "unfreeze", "ranges"})
        if unknown:
            raise ValueError(f"autopilot command: unknown key(s) {unknown}; allowed: "
                             "freeze, unfreeze, ranges")
        for key in ("freeze", "unfreeze"):
            names = params.get(key, [])
            if not isinstance(names, list | tuple | set) or not all(n in TUNED for n in names):
                raise ValueError(f"autopilot {key}: a list of {', '.join(TUNED)}, got {names!r}")
        ranges = params.get("ranges", {})
        if not isinstance(ranges, dict):
            raise ValueError(f"autopilot ranges: a dict name → [lo, hi] (SI), got {ranges!r}")
        for name, r in ranges.items():
            if name not in TUNED:
                raise ValueError(f"autopilot ranges: unknown parameter {name!r}; allowed: "
                                 f"{', '.join(TUNED)}")
            lo, hi = self.limits[name]
            ok = (isinstance(r, list | tuple) and len(r) == 2
                  and all(isinstance(x, int | float) and math.isfinite(x) for x in r))
            tol = 1e-9 * max(abs(lo), abs(hi))
            if not ok or not lo - tol <= r[0] <= r[1] <= hi + tol:
                raise ValueError(f"autopilot ranges: {name} needs [lo, hi] within "
                                 f"[{show(name, lo)}, {show(name, hi)}], got {r!r}")

    def command(self, params: dict, client: str, current: OperatorParams) -> list[str]:
        """Apply the operator's Auto settings (checked); returns the events."""
        self.check_command(params)
        out = []
        for name in params.get("freeze", []):
            self.frozen.add(name)
            if self._probe is not None and self._probe[0] == name:
                self._probe = self._confirm = None
            out.append(f"{SYMBOL[name]} frozen at {show(name, getattr(current, name))} by "
                       f"{client}")
        for name in params.get("unfreeze", []):
            self.frozen.discard(name)
            out.append(f"{SYMBOL[name]} released to Auto by {client}")
        for name, (lo, hi) in dict(params.get("ranges", {})).items():
            self.ranges[name] = (float(lo), float(hi))
            self._ranges_dirty = True
            out.append(f"Auto's range of {SYMBOL[name]} set to [{show(name, lo)}, "
                       f"{show(name, hi)}] by {client}")
        return out

    def note(self, t: float, texts) -> None:
        """Events (Auto's decisions, the operator's freezes) at controller time ``t``."""
        for text in texts:
            self.log.append([float(t), str(text)])
            self.n_events += 1

    def status(self) -> dict:
        """The snapshot's ``autopilot`` field."""
        c = self.cost
        return {
            "log": list(self.log),  # (its entries are never changed once noted)
            "events": self.n_events,
            "phase": self.phase,
            "frozen": sorted(self.frozen),
            "ranges": {k: list(v) for k, v in self.ranges.items()},
            "speed_mm_s": None if self.v_last is None else self.v_last * 1e3,
            "probe": None if self._probe is None else self._probe[0],
            "recovery_step": self._ladder,
            "pole_slips": self.slips_total,
            "relaxed": self.relaxed,
            "operator_requests": self.asks,
            "changes": self.n_changes,
            "decision_ms_mean": c[0] / c[2] * 1e3 if c[2] else 0.0,
            "decision_ms_max": c[1] * 1e3,
            "decision_ticks": c[2],
            "decision_ticks_over_0_1ms": c[3],
        }

    # ------------------------------------------------------------------ measuring
    def note_frame(self, t: float, ok: bool, position_std: float) -> None:
        """One fresh frame's localization quality (while propelling in Auto)."""
        std = position_std if ok and math.isfinite(position_std) else 0.0
        self._loc.append((t, bool(ok), std))
        self._loc_sum[0] += 0 if ok else 1
        self._loc_sum[1] += std
        while self._loc and self._loc[0][0] < t - self.config.loc_window_s:
            _, o, s = self._loc.popleft()
            self._loc_sum[0] -= 0 if o else 1
            self._loc_sum[1] -= s

    def _observe(self, obs: Observation) -> None:
        lag, prev = obs.lag, self._lag_prev
        if lag is not None and prev is not None and abs(lag - prev) > math.pi:
            self._slips.append(obs.t)  # the lag wrapped past ±180°: a pole slip
            self.slips_total += 1
        self._lag_prev = lag
        while self._slips and self._slips[0] < obs.t - self.config.slip_window_s:
            self._slips.popleft()
        if self._prev is not None:  # how θ_ax couples to the roll: the way to turn back
            self._corr = 0.999 * self._corr + ((obs.theta_ax - self._prev[0])
                                               * (obs.net_roll - self._prev[1]))
        self._prev = (obs.theta_ax, obs.net_roll)
        rolls = self._rolls
        rolls.append((obs.t, obs.net_roll))
        while obs.t - rolls[0][0] > self.config.outrun_window_s + 1e-9:
            rolls.popleft()
        if self._win_path is None and obs.t >= self._win_t0:
            self._win_path, self._win_start = obs.path, obs.t

    # ------------------------------------------------------------------ the tick
    def step(self, obs: Observation, params: OperatorParams, drive=None,
             feasible=None) -> Decision:
        """One propelling tick in Auto (module doc); returns what to change."""
        dec = Decision()
        self._observe(obs)
        if self._wound(obs, dec) or self._outrun(obs, params, feasible, dec):
            return dec
        if self._ranges_dirty:  # at once, a turn or the twist alarm's action included
            self._ranges_dirty = False
            ctx0 = _Ctx(self, obs, params, feasible, dec)
            self._enforce_ranges(ctx0)
            params = ctx0.params
        if self._turn is not None:
            self._turn_step(obs, params, drive, dec)
        elif obs.alarm_status:
            self.phase = "twist alarm"
            self._probe = self._confirm = None  # not judged: the alarm's action changed the motion
            self._restart(obs.t)
        else:
            if self.phase in ("twist alarm", "off"):
                self.phase = "climb"
            ctx = _Ctx(self, obs, params, feasible, dec)
            if not self._guards(ctx, drive) and self._window_done(obs):
                self._evaluate(ctx, drive)
        self.n_changes += len(dec.changes)
        return dec

    def _wound(self, obs: Observation, dec: Decision) -> bool:
        """The winding guard (before everything, a turn included): |net roll| past
        ``roll_ask_budgets`` × the twist budget pauses and asks the operator; the next ask
        comes a turn further, or again once the roll was back within the budget."""
        cfg = self.config
        budget = cfg.twist_budget_turns
        roll = abs(obs.net_roll)
        if roll < budget:
            self._ask_roll = cfg.roll_ask_budgets * budget
        if roll <= self._ask_roll:
            return False
        self._ask_roll = roll + 1.0
        return self._ask(dec, f"net roll {obs.net_roll:+.2f} turns: beyond "
                              f"{cfg.roll_ask_budgets:.0f}× Auto's twist budget of "
                              f"{budget:.2f} turns the tissue may be twisted past ≈ 180°: "
                              "operator needed (unwind, or Start resumes)")

    def _outrun(self, obs: Observation, params: OperatorParams, feasible,
                dec: Decision) -> bool:
        """The tumble guard (after the winding guard, a turn included): the net roll
        outran the field (``outrun_ratio``) → the recovery's closer d and larger α are
        undone and Auto pauses and asks the operator."""
        cfg, rolls = self.config, self._rolls
        if not rolls or obs.t - rolls[0][0] < 0.9 * cfg.outrun_window_s or params.speed <= 0:
            return False
        dt = obs.t - rolls[0][0]
        rate = abs(obs.net_roll - rolls[0][1]) / dt
        field = params.speed / _TWO_PI
        if rate <= cfg.outrun_ratio * field:
            return False
        rolls.clear()
        why = (f"net roll ran at {rate:.1f} turns/s, {rate / field:.1f}× the field's "
               f"{field:.1f} turns/s: the capsule may tumble, its roll count is not sure")
        self._relax(_Ctx(self, obs, params, feasible, dec), why)
        return self._ask(dec, f"{why}: operator needed (check the capsule, its net roll and "
                              "its heading: turned end over end it would lead the magnet "
                              "backwards; Start resumes)")

    def _ask(self, dec: Decision, reason: str) -> bool:
        """Pause and ask the operator with ``reason`` (also the event); a turn or a probe
        in progress is dropped (the controller holds the devices). Returns True."""
        self._turn = None
        self._probe = self._confirm = None
        self.asks += 1
        self.phase = "asked"
        dec.pause = reason
        dec.events.append(reason)
        return True

    def account(self, seconds: float) -> None:
        """The compute (CPU) time of one tick of Auto: the controller measures its whole
        hook (the lag, the observation, this step and applying the decision)."""
        c = self.cost
        c[0] += seconds
        c[1] = max(c[1], seconds)
        c[2] += 1
        c[3] += seconds > 1e-4

    def _window_done(self, obs: Observation) -> bool:
        return (self._win_path is not None
                and obs.t - self._win_start >= self.config.window_s - 1e-9)

    # ------------------------------------------------------------------ ranges
    def range(self, name: str, t: float, bounds: bool = True) -> tuple[float, float]:
        """The range (SI) Auto may use for ``name`` now: the limits, the operator's Auto
        range, and (``bounds``) a speed ceiling or d floor still in force."""
        lo, hi = self.limits[name]
        r = self.ranges.get(name)
        if r is not None:
            lo, hi = max(lo, r[0]), min(hi, r[1])
        if name == "theta_ar":  # the twist budget's share for the reciprocation's swing
            cfg = self.config  # (an operator's Auto range wholly above it wins)
            hi = max(lo, min(hi, _TWO_PI * cfg.twist_budget_turns * cfg.theta_ar_budget_frac))
        b = self._bounds.get(name)
        if bounds and b is not None and t < b[2]:
            if b[0] == "hi":
                hi = max(lo, min(hi, b[1]))
            else:
                lo = min(hi, max(lo, b[1]))
        return lo, hi

    def _clamp(self, name: str, value: float, t: float) -> float:
        """``value`` inside the limits and the operator's Auto range (a value from before
        the operator narrowed it: a probe's old value, a recovery step's)."""
        lo, hi = self.range(name, t, bounds=False)
        return min(hi, max(lo, value))

    def _snap(self, name: str, value: float, t: float) -> float:
        """``value`` on the console slider's grid, inside :meth:`range`."""
        lim = OPERATOR_LIMIT_BY_FIELD[name]
        q = lim.step * lim.si_per_unit
        lo, hi = self.range(name, t)
        v = round(value / q) * q
        return min(hi, max(lo, v))

    def _enforce_ranges(self, ctx: _Ctx) -> None:
        """A parameter outside the operator's Auto range (at the start, or just narrowed)
        moves into it (once; the guards keep the envelope)."""
        for name in TUNED:
            if name in self.frozen:
                continue
            v = getattr(ctx.params, name)
            lo, hi = self.range(name, ctx.obs.t, bounds=False)
            if not lo - 1e-12 <= v <= hi + 1e-12:
                ctx.change(name, min(hi, max(lo, v)), f"the operator's Auto range "
                                                        f"[{show(name, lo)}, {show(name, hi)}]",
                           snap=False, check=False)

    def _set_bound(self, name: str, kind: str, value: float, t: float) -> float:
        """A ceiling (``hi``) or floor (``lo``) for ``name`` from ``t``; its hold doubles
        when it is set again while (or soon after) the last one held. Returns the hold."""
        cfg = self.config
        base = cfg.ceiling_hold_s if kind == "hi" else cfg.floor_hold_s
        old = self._bounds.get(name)
        hold = base
        if old is not None and t < old[2] + old[3]:
            hold = min(16.0 * base, 2.0 * old[3])
        self._bounds[name] = (kind, value, t + hold, hold)
        return hold

    # ------------------------------------------------------------------ guards
    def _guards(self, ctx: _Ctx, drive) -> bool:
        """The fast rules (module doc, 3); True if one acted this tick."""
        obs, cfg = ctx.obs, self.config
        roll = obs.net_roll
        budget = cfg.twist_budget_turns
        at = min(cfg.roll_unwind * obs.alarm, cfg.roll_turn_budgets * budget)
        if abs(roll) > at and drive is not None and drive.schedule is not None:
            self._cancel_probe(ctx, "the net roll rose")
            goal = min(cfg.roll_unwind_to * obs.alarm, 0.5 * budget)
            limit = (f"{cfg.roll_unwind:.0%} of the alarm ({obs.alarm:.1f} turns)"
                     if at < cfg.roll_turn_budgets * budget else
                     f"{cfg.roll_turn_budgets:.1f}× the twist budget ({budget:.2f} turns)")
            why = f"net roll {roll:+.2f} turns > {at:.2f} turns, {limit}"
            rw = self._rewinds
            while rw and rw[0] < obs.t - cfg.rewind_window_s:
                rw.popleft()
            if len(rw) + 1 >= cfg.rewinds:
                rw.clear()
                return self._ask(ctx.dec, f"{why}, {cfg.rewinds} times in "
                                          f"{cfg.rewind_window_s:.0f} s: turning back does "
                                          "not hold (the capsule may tumble, or its roll "
                                          "count may be off): operator needed (unwind, or "
                                          "Start resumes)")
            rw.append(obs.t)
            self._relax(ctx, why)
            self._start_turn(ctx, drive, "roll", self._back_direction(roll), goal,
                             f"{why}: turning back to ±{goal:.2f} turns")
            return True
        if len(self._slips) >= cfg.slip_count:
            return self._slip_guard(ctx)
        if self._loc_poor(obs.t):
            return self._loc_guard(ctx)
        if obs.height_limited and obs.t - self._height_t > cfg.settle_s:
            self._height_t = obs.t
            self._cancel_probe(ctx, "the magnet reached its minimum height")
            ctx.change("d", ctx.params.d + cfg.step_d, "the magnet is held at its minimum "
                                                       "height (the pose's d is not reached)")
            self._set_bound("d", "lo", ctx.value("d"), obs.t)
            return True
        return False

    def _relax(self, ctx: _Ctx, why: str) -> None:
        """The net roll winds past the turn-back level: every recovery step that brought
        the magnet closer or tilted it more and is still in force is undone, latest first,
        each held there (a floor for d, a ceiling for α). Close and tilted, the field's
        gradient tumbles a freed capsule, whose roll then no longer follows θ_ax: the
        long intestine's seed 1 at d 100 mm, α 30° wound 0.4 → 2.9 turns (244° of wall
        twist) while the turn back ran."""
        t = ctx.obs.t
        while self._undo:
            name, old, k = self._undo.pop()
            old = self._clamp(name, old, t)  # (the operator may have narrowed the range)
            cur = ctx.value(name)
            if name in self.frozen or not (old > cur + 1e-12 if name == "d"
                                           else old < cur - 1e-12):
                continue  # frozen since, or already as far back (a probe, a guard)
            prev = self._bounds.get(name)
            hold = self._set_bound(name, "lo" if name == "d" else "hi", old, t)
            word = "no closer than" if name == "d" else "no more than"
            no = ctx.change(name, old, f"{why}: recovery step {k}/{len(LADDER)} undone; "
                                       f"{word} {show(name, old)} for {hold:.0f} s",
                            snap=False)
            if no is None:
                self.relaxed += 1
            elif prev is None:
                self._bounds.pop(name, None)
            else:
                self._bounds[name] = prev

    def _slip_guard(self, ctx: _Ctx) -> bool:
        cfg, t = self.config, ctx.obs.t
        n = len(self._slips)
        self._slips.clear()
        why = (f"{n} pole slips in {cfg.slip_window_s:.0f} s (the capsule's moment lost the "
               "field)")
        self._cancel_probe(ctx, "pole slips", keep="speed")
        new = self._snap("speed", ctx.params.speed - cfg.step_speed, t)
        if "speed" in self.frozen or new >= ctx.params.speed:
            ctx.dec.events.append(f"{why}: speed {show('speed', ctx.params.speed)} "
                                  + ("frozen" if "speed" in self.frozen else "at its lowest")
                                  + ", not changed")
            self._restart(t)
            return True
        hold = self._set_bound("speed", "hi", new, t)
        ctx.change("speed", new, f"{why}; no faster than {show('speed', new)} for {hold:.0f} s")
        self._restart(t)
        return True

    def _loc_poor(self, t: float) -> bool:
        cfg, loc = self.config, self._loc
        if self._held:
            return True
        if len(loc) < 20 or t - loc[0][0] < 0.8 * cfg.loc_window_s:
            return False
        bad, s = self._loc_sum
        n_ok = len(loc) - bad
        return bad > cfg.loc_bad_fraction * len(loc) or (n_ok > 0 and s / n_ok > cfg.loc_std_bad)

    def _loc_guard(self, ctx: _Ctx) -> bool:
        cfg, t = self.config, ctx.obs.t
        bad, s = self._loc_sum
        n = max(1, len(self._loc))
        why = (f"localization poor ({bad / n:.0%} of frames not ok, mean 1-σ "
               f"{s / max(1, n - bad) * 1e3:.1f} mm over {cfg.loc_window_s:.0f} s)")
        if self._held:
            why = "localization lost: the controller held the magnet"
            self._held = False
        self._loc.clear()
        self._loc_sum = [0, 0.0]
        self._cancel_probe(ctx, "localization poor", keep="d")
        if "d" in self.frozen:
            ctx.dec.events.append(f"{why}: d frozen, not changed")
            return True
        new = self._snap("d", ctx.params.d + cfg.step_d, t)
        if new > ctx.params.d:
            hold = self._set_bound("d", "lo", new, t)
            ctx.change("d", new, f"{why}; no closer than {show('d', new)} for {hold:.0f} s",
                       snap=False)
        self._restart(t)
        return True

    # ------------------------------------------------------------------ evaluation
    def _window_speed(self, obs: Observation) -> float:
        assert self._win_path is not None
        return (obs.path - self._win_path) / max(obs.t - self._win_start, 1e-9)

    def _evaluate(self, ctx: _Ctx, drive) -> None:
        """End of a window: judge a probe, or recover when stuck, or the next probe."""
        cfg, t = self.config, ctx.obs.t
        v = self.v_last = self._window_speed(ctx.obs)
        if self._probe is not None:
            self._judge_probe(ctx, v)
        elif v < cfg.stuck_speed:
            self._recover(ctx, v, drive)
        else:
            if self._ladder:
                ctx.dec.events.append(f"recovered: progress {v * 1e3:.2f} mm/s over "
                                      f"{cfg.window_s:.0f} s after recovery step "
                                      f"{self._ladder}/{len(LADDER)}")
                self._ladder = 0
            self.phase = "climb"
            self._v_ref = v
            self._next_probe(ctx, v)
        if self._turn is None:
            self._restart(t, settle=bool(ctx.dec.changes))

    def _judge_probe(self, ctx: _Ctx, v: float) -> None:
        cfg, t = self.config, ctx.obs.t
        assert self._probe is not None
        name, old, new, v_ref, direction = self._probe
        need = max(cfg.accept_gain * abs(v_ref), cfg.accept_abs)
        word = "up" if direction > 0 else "down"
        if v - v_ref >= need and self._confirm is None:  # better: confirm over one more window
            self._confirm = v
            return
        if self._confirm is not None:  # kept on the mean of both windows
            v = 0.5 * (v + self._confirm)
            self._confirm = None
        self._probe = None
        if v - v_ref >= need:
            self._backoff.pop((name, direction), None)
            self._pref[name] = direction
            self._repeat = name
            self._v_ref = v
            ctx.dec.events.append(f"{SYMBOL[name]} {show(name, new)} kept: progress "
                                  f"{v * 1e3:.2f} mm/s vs {v_ref * 1e3:.2f} mm/s before")
            return
        until, hold = self._backoff.get((name, direction), (0.0, 0.0))
        hold = cfg.backoff_s if hold == 0.0 else min(cfg.backoff_max_s, 2.0 * hold)
        self._backoff[(name, direction)] = (t + hold, hold)
        self._pref[name] = -direction
        self._repeat = None
        ctx.change(name, self._clamp(name, old, t),
                   f"probe rejected: progress {v * 1e3:.2f} mm/s vs "
                   f"{v_ref * 1e3:.2f} mm/s before (needs +{need * 1e3:.2f}); "
                   f"next {SYMBOL[name]} {word} probe in {hold:.0f} s",
                   snap=False, check=False)

    def _cancel_probe(self, ctx: _Ctx, why: str, keep: str | None = None) -> None:
        """A guard acts during a probe: the probe is undone (unless it was of ``keep``,
        which the guard changes itself) and not judged."""
        p = self._probe
        if p is None:
            return
        self._probe = self._confirm = None
        if p[0] != keep:
            ctx.change(p[0], self._clamp(p[0], p[1], ctx.obs.t), f"probe undone: {why}",
                       snap=False, check=False)

    def _next_probe(self, ctx: _Ctx, v: float) -> None:
        cfg, t = self.config, ctx.obs.t
        guarded = abs(ctx.obs.net_roll) > min(cfg.roll_guard * ctx.obs.alarm,
                                              cfg.twist_budget_turns)
        names = list(TUNED[self._order:] + TUNED[:self._order])
        if self._repeat in names:
            names.remove(self._repeat)
            names.insert(0, self._repeat)
        for name in names:
            if name in self.frozen:
                continue
            for direction in (self._pref[name], -self._pref[name]):
                if self._backoff.get((name, direction), (0.0,))[0] > t:
                    continue
                if guarded and direction > 0 and name in ("speed", "theta_ar"):
                    continue
                cur = getattr(ctx.params, name)
                word = "up" if direction > 0 else "down"
                if ctx.change(name, cur + direction * cfg.step(name),
                              f"probe {word}: progress {v * 1e3:.2f} mm/s over "
                              f"{cfg.window_s:.0f} s") is None:
                    self._probe = (name, cur, ctx.value(name), v, direction)
                    self._order = (TUNED.index(name) + 1) % len(TUNED)
                    self.phase = "probe"
                    return
        self.phase = "settled"

    # ------------------------------------------------------------------ recovery
    def _recover(self, ctx: _Ctx, v: float, drive) -> None:
        """The next step of the ladder that changes something; exhausted: ask."""
        cfg, p = self.config, ctx.params
        why = (f"stuck: progress {v * 1e3:.2f} mm/s < {cfg.stuck_speed * 1e3:.1f} mm/s over "
               f"{cfg.window_s:.0f} s")
        while self._ladder < len(LADDER):
            stepname = LADDER[self._ladder]
            self._ladder += 1
            k = f"recovery {self._ladder}/{len(LADDER)}"
            if stepname == "theta_ar":
                no = ctx.change("theta_ar", p.theta_ar + cfg.recover_theta_ar,
                                f"{why} ({k}: a larger reciprocation)")
            elif stepname == "d":
                no = ctx.change("d", p.d - cfg.recover_d, f"{why} ({k}: the magnet closer)")
            elif stepname == "d_limit":
                no = self._closest_d(ctx, f"{why} ({k}: the magnet down to its limit)")
            elif stepname == "alpha":
                no = ctx.change("alpha", p.alpha + cfg.recover_alpha,
                                f"{why} ({k}: a larger tilt, more propulsive force)")
            else:
                no = self._start_spin(ctx, drive, f"{why} ({k}")
            if no is None:
                for name in ("d", "alpha"):
                    if name in ctx.dec.changes and ctx.value(name) != getattr(p, name):
                        self._undo.append((name, float(getattr(p, name)), self._ladder))
                if self._turn is None:
                    self.phase = "recover"
                return
            ctx.dec.events.append(f"{k} skipped: {no}")
        self._ladder = 0
        self._ask(ctx.dec, f"stuck: Auto's recovery did not restore progress "
                           f"({v * 1e3:.2f} mm/s; θ_ar {show('theta_ar', p.theta_ar)}, d "
                           f"{show('d', p.d)}, α {show('alpha', p.alpha)}, a one-way turn): "
                           "operator needed (Start resumes)")

    def _closest_d(self, ctx: _Ctx, reason: str) -> str | None:
        lo, _ = self.range("d", ctx.obs.t)
        q = OPERATOR_LIMIT_BY_FIELD["d"].step * OPERATOR_LIMIT_BY_FIELD["d"].si_per_unit
        d, why = lo, "d at its limit"
        while d < ctx.params.d - 1e-9:
            why = ctx.change("d", d, reason) or ""
            if not why:
                return None
            d += q
        return why

    def _start_spin(self, ctx: _Ctx, drive, why: str) -> str | None:
        cfg, obs = self.config, ctx.obs
        if drive is None or drive.schedule is None:
            return "the motor is not running"
        if abs(obs.net_roll) > cfg.roll_guard * obs.alarm:
            return f"net roll {obs.net_roll:+.2f} turns too close to the alarm"
        turns = min(cfg.spin_turns, 0.8 * obs.alarm - abs(obs.net_roll),
                    cfg.twist_budget_turns - abs(obs.net_roll))
        if turns < 0.25:
            return (f"no room for a one-way turn under the twist budget "
                    f"({cfg.twist_budget_turns:.2f} turns, net roll {obs.net_roll:+.2f})")
        self._start_turn(ctx, drive, "spin", self._back_direction(obs.net_roll), turns,
                         f"{why}: a one-way turn of {turns:.2f} turns at "
                         f"{show('speed', ctx.params.speed)}, then the same back)")
        return None

    # ------------------------------------------------------------------ turns
    def _back_direction(self, roll: float) -> float:
        """The θ_ax direction (±1) that lowers |roll| (from how θ_ax moved the roll)."""
        couple = 1.0 if self._corr >= 0 else -1.0
        return -couple if roll >= 0 else couple

    def _start_turn(self, ctx: _Ctx, drive, kind: str, direction: float, goal: float,
                    text: str) -> None:
        obs, s = ctx.obs, drive.schedule
        sched = UnwindSchedule(_rrma(s.params, ctx.params), float(s.theta),
                               float(getattr(s, "omega", 0.0)), direction)
        drive.schedule = sched
        turns = goal if kind == "spin" else abs(obs.net_roll) + 1.0
        t_max = obs.t + 2.0 * turns * _TWO_PI / ctx.params.speed + 2.0
        self._turn = _Turn(kind, direction, obs.t, obs.net_roll, goal, t_max, sched)
        self.phase = {"spin": "one-way turn", "roll": "turning back"}[kind]
        ctx.dec.events.append(text)

    def _turn_step(self, obs: Observation, params: OperatorParams, drive,
                   dec: Decision) -> None:
        tr = self._turn
        assert tr is not None
        if drive is None or drive.schedule is not tr.sched:  # dropped (hold, alarm, stop)
            self._turn = None
            self.phase = "climb"
            self._restart(obs.t)
            return
        if tr.sched.braking:
            if tr.sched.at_rest:
                self._turn_rested(obs, params, drive, dec)
            return
        moved = obs.net_roll - tr.roll0
        if tr.kind == "spin":  # it stops in time: the braking distance counts (≈ 18° from
            sp = tr.sched.params  # 360°/s at 3600°/s², past a 0.5-turn budget otherwise)
            braking = tr.sched.omega * tr.sched.omega / (2.0 * sp.accel * _TWO_PI)
            done = abs(moved) + braking >= tr.goal
        elif tr.kind == "back":
            done = moved * tr.sign <= tr.goal
        else:
            done = abs(obs.net_roll) <= tr.goal
            if not tr.probed and obs.t - tr.t0 >= self.config.turn_probe_s:
                tr.probed = True
                if abs(obs.net_roll) > abs(tr.roll0) + 0.05:  # it winds further: reverse
                    tr.sched.direction = -tr.sched.direction
        if done or obs.t >= tr.t_max:
            tr.sched.brake()

    def _turn_rested(self, obs: Observation, params: OperatorParams, drive,
                     dec: Decision) -> None:
        tr = self._turn
        assert tr is not None
        moved = obs.net_roll - tr.roll0
        if tr.kind == "spin" and abs(moved) >= 0.1:
            sched = UnwindSchedule(tr.sched.params, tr.sched.theta, 0.0, -tr.direction)
            drive.schedule = sched
            self._turn = _Turn("back", -tr.direction, obs.t, tr.roll0, 0.1,
                               obs.t + 1.5 * (obs.t - tr.t0) + 2.0, sched,
                               sign=1.0 if moved > 0 else -1.0)
            self.phase = "turning back"
            dec.events.append(f"one-way turn done ({moved:+.2f} turns of net roll): turning "
                              "the same back")
            return
        drive.schedule = AngleSchedule(_rrma(tr.sched.params, params), theta0=tr.sched.theta)
        self._turn = None
        self.phase = "recover" if tr.kind != "roll" else "climb"
        dec.events.append(f"turn over: net roll {obs.net_roll:+.2f} turns; reciprocation "
                          "again")
        self._restart(obs.t)


def _rrma(sched: ScheduleParams, params: OperatorParams) -> ScheduleParams:
    """The RRMA schedule parameters of Auto's current settings."""
    return ScheduleParams(Mode.RRMA, params.theta_ar, params.speed, sched.accel)


class _Ctx:
    """One tick's decision context: the observation, the parameters as changed so far
    this tick, and the Decision being built."""

    def __init__(self, ap: Autopilot, obs: Observation, params: OperatorParams, feasible,
                 dec: Decision):
        self.ap, self.obs, self.params, self.feasible, self.dec = ap, obs, params, feasible, dec

    def value(self, name: str) -> float:
        return float(self.dec.changes.get(name, getattr(self.params, name)))

    def change(self, name: str, value: float, reason: str, snap: bool = True,
               check: bool = True) -> str | None:
        """Set ``name`` to ``value`` (on the grid and in range when ``snap``; against the
        envelope when ``check``); None when changed, else why not."""
        ap = self.ap
        if name in ap.frozen:
            return f"{SYMBOL[name]} frozen"
        cur = self.value(name)
        new = ap._snap(name, value, self.obs.t) if snap else float(value)
        if abs(new - cur) <= 1e-12:
            return f"{SYMBOL[name]} at its limit ({show(name, cur)})"
        if check and name in ("d", "alpha") and self.feasible is not None:
            why = self.feasible({**self.dec.changes, name: new})
            if why:
                return f"{SYMBOL[name]} {show(name, new)} leaves the envelope: {why}"
        self.dec.changes[name] = new
        self.dec.events.append(change_text(name, cur, new, reason))
        kw: dict[str, Any] = {name: new}
        self.params = replace(self.params, **kw)
        return None
