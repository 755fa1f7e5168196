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

Structure: :mod:`.autopilot_types` (settings, names, the Observation in and the Decision
out), :mod:`.autopilot_monitor` (what Auto measures: slips, roll, localization, progress
windows), :mod:`.autopilot_memory` (what it remembers: the climb's probes and back-offs,
its bounds, the operator's freezes and ranges), :mod:`.autopilot_turns` (the one-way turn
and the turns back); here the rules.
"""

from __future__ import annotations

import math
from collections import deque

from core import magnetics
from core.control_types import AutoPhase, AutopilotLogEntry, AutopilotStatus, OperatorParams
from core.controller.autopilot_memory import (
    BoundKind,
    Bounds,
    Climb,
    DecisionContext,
    DecisionCost,
    Envelope,
    Probe,
)
from core.controller.autopilot_monitor import (
    Coupling,
    LocalizationWindow,
    ProgressWindow,
    RollWindow,
    SlipCounter,
)
from core.controller.autopilot_recovery import RecoveryLadder
from core.controller.autopilot_turns import TurnKind, Turns
from core.controller.autopilot_types import (
    FIRST_DIRECTION,
    LADDER,
    LOG_LENGTH,
    SYMBOL,
    TUNED,
    TWO_PI,
    AutopilotConfig,
    Decision,
    Observation,
    change_text,
    operator_ranges,
    show,
)
from core.controller.pose import FORCE_LIMIT_WORDS

__all__ = [
    "FIRST_DIRECTION", "LADDER", "LOG_LENGTH", "SYMBOL", "TUNED", "Autopilot",
    "AutopilotConfig", "Decision", "Observation", "change_text", "moment_lag",
    "operator_ranges", "show",
]


def moment_lag(p_c, m_c, heading, p_a, m_a) -> float | None:
    """The angle (rad, (−π, π]) from the capsule's measured moment ``m_c`` to the
    actuator's dipole field at ``p_c``, both projected on the plane normal to ``heading``
    (positive: the field ahead about the heading); None when either projection vanishes
    (or the field is not finite: ``p_c`` at ``p_a``). ``p_c``, ``p_a`` (3,) m; ``m_c``
    direction; ``heading`` unit (3,); ``m_a`` (3,) A·m². The field is
    :func:`core.magnetics.dipole_field` (T; only its direction matters), the projections
    scalar arithmetic (once a tick)."""
    b0, b1, b2 = magnetics.dipole_field(p_c, p_a, m_a).tolist()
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
        cfg = self.config = (config or AutopilotConfig()).validated()
        #: the limits, the operator's freezes and Auto ranges (kept over a Start), the
        #: bounds Auto set itself (forgotten at a Start)
        self.envelope = Envelope(ranges, cfg)
        #: the latest events, newest last (``note``): the console shows them from any
        #: snapshot, whichever ticks it samples
        self.log: deque[AutopilotLogEntry] = deque(maxlen=LOG_LENGTH)
        self.n_events = 0
        # what is learnt, forgotten at a Start (reset)
        self.climb = Climb()
        self.coupling = Coupling()
        self.turns = Turns(cfg)
        self.ladder = RecoveryLadder(cfg, self.envelope, self.turns, self.coupling)
        self.cost = DecisionCost()
        self.asks = self.n_changes = 0
        self._ask_roll = cfg.roll_ask_budgets * cfg.twist_budget_turns  # turns
        self._rewinds: deque[float] = deque()  # s, times the net-roll guard turned back
        # what holds while propelling, forgotten when it (re)starts (begin)
        self.phase = AutoPhase.CLIMB
        self.slips = SlipCounter(cfg.slip_window_s)
        self.rolls = RollWindow(cfg.outrun_window_s)  # the tumble guard's
        self.loc = LocalizationWindow(cfg)
        self.window = ProgressWindow()
        self._v_ref: float | None = None  # m/s, the last window's speed outside a probe
        self.v_last: float | None = None  # m/s, the last window's speed
        self._height_t = -math.inf  # s, when the minimum-height guard last acted
        self._ranges_dirty = True  # the operator's Auto ranges to enforce at the next tick
        self._held = False  # the controller held the devices on lost localization
        self.reset(0.0)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, t: float) -> None:
        """Forget everything learned (Start from IDLE); frozen parameters and the
        operator's ranges stay."""
        cfg = self.config
        self.envelope.bounds = Bounds(cfg)
        self.climb = Climb()
        #: (parameter, direction) probes the force limit has refused, said once each until
        #: the next Start (issue 26: they were skipped without a word; at every window
        #: they would be routine noise)
        self._force_skipped: set[tuple[str, int]] = set()
        self.slips = SlipCounter(cfg.slip_window_s)
        self.asks = 0
        self.n_changes = 0
        self.cost = DecisionCost()
        self.coupling = Coupling()
        self._ask_roll = cfg.roll_ask_budgets * cfg.twist_budget_turns
        self.turns.current = None
        self.ladder = RecoveryLadder(cfg, self.envelope, self.turns, self.coupling)
        self._rewinds = deque()
        self.begin(t)

    def begin(self, t: float) -> None:
        """Propulsion (re)starts: a fresh window, the ladder from its first step."""
        self.phase = AutoPhase.CLIMB
        self.climb.drop()
        self.ladder.step = 0
        self._v_ref = None
        self.v_last = None
        self.slips.restart()
        self.rolls.clear()
        self.loc.clear()
        self.coupling.restart()
        self._height_t = -math.inf
        self._ranges_dirty = True
        self._held = False
        self._restart(t)

    def held(self, t: float) -> None:
        """Propulsion goes on after the controller held on lost localization: the window
        starts again and the localization guard acts at the next tick."""
        self._held = True
        self.climb.drop()
        self._restart(t)

    def leave(self, drive, params: OperatorParams) -> None:
        """The mode changes away from Auto: a turn in progress hands its angle and speed
        to the new mode's schedule (no jump; it brakes under its limits)."""
        self.turns.hand_over(drive, params)
        self.phase = AutoPhase.OFF

    def _restart(self, t: float, settle: bool = True) -> None:
        self.window.restart(t, self.config.settle_s if settle else 0.0)

    # ------------------------------------------------------------------ operator
    @property
    def frozen(self) -> set[str]:
        """The parameters the operator froze (never changed by Auto)."""
        return self.envelope.frozen

    def range(self, name: str, t: float, bounds: bool = True) -> tuple[float, float]:
        """The range (SI) Auto may use for ``name`` now (:meth:`Envelope.range`)."""
        return self.envelope.range(name, t, bounds)

    def check_command(self, params: dict) -> None:
        """ValueError naming what is wrong in an AUTOPILOT command's ``params``."""
        self.envelope.check_command(params)

    def command(self, params: dict, client: str, current: OperatorParams) -> list[str]:
        """Apply the operator's Auto settings (checked); returns the events."""
        self.check_command(params)
        env, out = self.envelope, []
        for name in params.get("freeze", []):
            env.frozen.add(name)
            if self.climb.probe is not None and self.climb.probe.name == name:
                self.climb.drop()
            out.append(f"{SYMBOL[name]} frozen at {show(name, getattr(current, name))} by "
                       f"{client}")
        for name in params.get("unfreeze", []):
            env.frozen.discard(name)
            out.append(f"{SYMBOL[name]} released to Auto by {client}")
        for name, (lo, hi) in dict(params.get("ranges", {})).items():
            env.ranges[name] = (float(lo), float(hi))
            self._ranges_dirty = True
            out.append(f"Auto's range of {SYMBOL[name]} set to [{show(name, lo)}, "
                       f"{show(name, hi)}] by {client}")
        return out

    def note(self, t: float, texts) -> None:
        """Events (Auto's decisions, the operator's freezes) at controller time ``t``."""
        for text in texts:
            self.log.append(AutopilotLogEntry(float(t), str(text)))
            self.n_events += 1

    def status(self) -> AutopilotStatus:
        """The snapshot's ``autopilot`` field."""
        c, env, probe = self.cost, self.envelope, self.climb.probe
        return AutopilotStatus(
            log=tuple(self.log),
            events=self.n_events,
            phase=self.phase,
            frozen=tuple(sorted(env.frozen)),
            ranges=dict(env.ranges),
            speed_m_s=self.v_last,
            probe=None if probe is None else probe.name,
            recovery_step=self.ladder.step,
            pole_slips=self.slips.total,
            relaxed=self.ladder.relaxed,
            operator_requests=self.asks,
            changes=self.n_changes,
            decision_s_mean=c.mean_s,
            decision_s_max=c.max_s,
            decision_ticks=c.ticks,
            decision_ticks_over_0_1ms=c.ticks_over_0_1ms,
        )

    def account(self, seconds: float) -> None:
        """The compute (CPU) time of one tick of Auto: the controller measures its whole
        hook (the lag, the observation, this step and applying the decision)."""
        self.cost.add(seconds)

    # ------------------------------------------------------------------ measuring
    def note_frame(self, t: float, ok: bool, position_std: float) -> None:
        """One fresh frame's localization quality (while propelling in Auto)."""
        self.loc.note(t, ok, position_std)

    def _observe(self, obs: Observation) -> None:
        self.slips.observe(obs.t, obs.lag)
        self.coupling.observe(obs.theta_ax, obs.net_roll)
        self.rolls.add(obs.t, obs.net_roll)
        self.window.observe(obs.t, obs.path)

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
            ctx0 = DecisionContext(self.envelope, obs, params, feasible, dec)
            self._enforce_ranges(ctx0)
            params = ctx0.params
        if self.turns.current is not None:
            phase = self.turns.step(obs, params, drive, dec.events)
            if phase is not None:
                self.phase = phase
                if self.turns.current is None:  # over (or dropped): a fresh window
                    self._restart(obs.t)
        elif obs.alarm_status:
            self.phase = AutoPhase.TWIST_ALARM
            self.climb.drop()  # not judged: the alarm's action changed the motion
            self._restart(obs.t)
        else:
            if self.phase in (AutoPhase.TWIST_ALARM, AutoPhase.OFF):
                self.phase = AutoPhase.CLIMB
            ctx = DecisionContext(self.envelope, obs, params, feasible, dec)
            if not self._guards(ctx, drive) and self.window.done(obs.t, self.config.window_s):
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
        cfg = self.config
        rate = self.rolls.rate(obs.t, obs.net_roll, 0.9 * cfg.outrun_window_s)
        if rate is None or params.speed <= 0:
            return False
        field = params.speed / TWO_PI
        if rate <= cfg.outrun_ratio * field:
            return False
        self.rolls.clear()
        why = (f"net roll ran at {rate:.1f} turns/s, {rate / field:.1f}× the field's "
               f"{field:.1f} turns/s: the capsule may tumble, its roll count is not sure")
        self.ladder.relax(DecisionContext(self.envelope, obs, params, feasible, dec), why)
        return self._ask(dec, f"{why}: operator needed (check the capsule, its net roll and "
                              "its heading: turned end over end it would lead the magnet "
                              "backwards; Start resumes)")

    def _ask(self, dec: Decision, reason: str) -> bool:
        """Pause and ask the operator with ``reason`` (also the event); a turn or a probe
        in progress is dropped (the controller holds the devices). Returns True."""
        self.turns.current = None
        self.climb.drop()
        self.asks += 1
        self.phase = AutoPhase.ASKED
        dec.pause = reason
        dec.events.append(reason)
        return True

    # ------------------------------------------------------------------ ranges
    def _enforce_ranges(self, ctx: DecisionContext) -> None:
        """A parameter outside the operator's Auto range (at the start, or just narrowed)
        moves into it (once; the guards keep the envelope)."""
        for name in TUNED:
            if name in self.envelope.frozen:
                continue
            v = getattr(ctx.params, name)
            lo, hi = self.envelope.range(name, ctx.obs.t, bounds=False)
            if not lo - 1e-12 <= v <= hi + 1e-12:
                ctx.change(name, min(hi, max(lo, v)), f"the operator's Auto range "
                                                        f"[{show(name, lo)}, {show(name, hi)}]",
                           snap=False, check=False)

    # ------------------------------------------------------------------ guards
    def _guards(self, ctx: DecisionContext, drive) -> bool:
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
            self.ladder.relax(ctx, why)
            self.phase = self.turns.start(obs, ctx.params, drive, TurnKind.ROLL,
                                          self.coupling.back_direction(roll), goal)
            ctx.dec.events.append(f"{why}: turning back to ±{goal:.2f} turns")
            return True
        if len(self.slips.recent) >= cfg.slip_count:
            return self._slip_guard(ctx)
        if self._held or self.loc.poor(obs.t):
            return self._loc_guard(ctx)
        if obs.height_limited and obs.t - self._height_t > cfg.settle_s:
            self._height_t = obs.t
            self._cancel_probe(ctx, "the magnet reached its minimum height")
            ctx.change("d", ctx.params.d + cfg.step_d, "the magnet is held at its minimum "
                                                       "height (the pose's d is not reached)")
            self.envelope.bounds.set("d", BoundKind.FLOOR, ctx.value("d"), obs.t)
            return True
        return False

    def _slip_guard(self, ctx: DecisionContext) -> bool:
        cfg, t = self.config, ctx.obs.t
        n = len(self.slips.recent)
        self.slips.recent.clear()
        why = (f"{n} pole slips in {cfg.slip_window_s:.0f} s (the capsule's moment lost the "
               "field)")
        self._cancel_probe(ctx, "pole slips", keep="speed")
        new = self.envelope.snap("speed", ctx.params.speed - cfg.step_speed, t)
        if "speed" in self.envelope.frozen or new >= ctx.params.speed:
            ctx.dec.events.append(f"{why}: speed {show('speed', ctx.params.speed)} "
                                  + ("frozen" if "speed" in self.envelope.frozen
                                     else "at its lowest")
                                  + ", not changed")
            self._restart(t)
            return True
        hold = self.envelope.bounds.set("speed", BoundKind.CEILING, new, t)
        ctx.change("speed", new, f"{why}; no faster than {show('speed', new)} for {hold:.0f} s")
        self._restart(t)
        return True

    def _loc_guard(self, ctx: DecisionContext) -> bool:
        cfg, t, loc = self.config, ctx.obs.t, self.loc
        n = max(1, len(loc))
        why = (f"localization poor ({loc.bad / n:.0%} of frames not ok, mean 1-σ "
               f"{loc.std_sum / max(1, n - loc.bad) * 1e3:.1f} mm over "
               f"{cfg.loc_window_s:.0f} s)")
        if self._held:
            why = "localization lost: the controller held the magnet"
            self._held = False
        loc.clear()
        self._cancel_probe(ctx, "localization poor", keep="d")
        if "d" in self.envelope.frozen:
            ctx.dec.events.append(f"{why}: d frozen, not changed")
            return True
        new = self.envelope.snap("d", ctx.params.d + cfg.step_d, t)
        if new > ctx.params.d:
            hold = self.envelope.bounds.set("d", BoundKind.FLOOR, new, t)
            ctx.change("d", new, f"{why}; no closer than {show('d', new)} for {hold:.0f} s",
                       snap=False)
        self._restart(t)
        return True

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, ctx: DecisionContext, drive) -> None:
        """End of a window: judge a probe, or recover when stuck, or the next probe."""
        cfg, t = self.config, ctx.obs.t
        v = self.v_last = self.window.speed(ctx.obs.t, ctx.obs.path)
        if self.climb.probe is not None:
            self._judge_probe(ctx, v)
        elif v < cfg.stuck_speed:
            self._recover(ctx, v, drive)
        else:
            if self.ladder.step:
                ctx.dec.events.append(f"recovered: progress {v * 1e3:.2f} mm/s over "
                                      f"{cfg.window_s:.0f} s after recovery step "
                                      f"{self.ladder.step}/{len(LADDER)}")
                self.ladder.step = 0
            self.phase = AutoPhase.CLIMB
            self._v_ref = v
            self._next_probe(ctx, v)
        if self.turns.current is None:
            self._restart(t, settle=bool(ctx.dec.changes))

    def _judge_probe(self, ctx: DecisionContext, v: float) -> None:
        cfg, t, climb = self.config, ctx.obs.t, self.climb
        p = climb.probe
        assert p is not None
        need = max(cfg.accept_gain * abs(p.v_ref), cfg.accept_abs)
        word = "up" if p.direction > 0 else "down"
        if v - p.v_ref >= need and climb.confirm is None:  # better: confirm over one more
            climb.confirm = v  # window
            return
        if climb.confirm is not None:  # kept on the mean of both windows
            v = 0.5 * (v + climb.confirm)
            climb.confirm = None
        climb.probe = None
        if v - p.v_ref >= need:
            climb.kept(p.name, p.direction)
            self._v_ref = v
            ctx.dec.events.append(f"{SYMBOL[p.name]} {show(p.name, p.new)} kept: progress "
                                  f"{v * 1e3:.2f} mm/s vs {p.v_ref * 1e3:.2f} mm/s before")
            return
        hold = climb.rejected(p.name, p.direction, t, cfg)
        ctx.change(p.name, self.envelope.clamp(p.name, p.old, t),
                   f"probe rejected: progress {v * 1e3:.2f} mm/s vs "
                   f"{p.v_ref * 1e3:.2f} mm/s before (needs +{need * 1e3:.2f}); "
                   f"next {SYMBOL[p.name]} {word} probe in {hold:.0f} s",
                   snap=False, check=False)

    def _cancel_probe(self, ctx: DecisionContext, why: str, keep: str | None = None) -> None:
        """A guard acts during a probe: the probe is undone (unless it was of ``keep``,
        which the guard changes itself) and not judged."""
        p = self.climb.probe
        if p is None:
            return
        self.climb.drop()
        if p.name != keep:
            ctx.change(p.name, self.envelope.clamp(p.name, p.old, ctx.obs.t),
                       f"probe undone: {why}", snap=False, check=False)

    def _next_probe(self, ctx: DecisionContext, v: float) -> None:
        cfg, t = self.config, ctx.obs.t
        guarded = abs(ctx.obs.net_roll) > min(cfg.roll_guard * ctx.obs.alarm,
                                              cfg.twist_budget_turns)
        for name, direction in self.climb.candidates(t):
            if name in self.envelope.frozen:
                continue
            if guarded and direction > 0 and name in ("speed", "theta_ar"):
                continue
            cur = getattr(ctx.params, name)
            word = "up" if direction > 0 else "down"
            why = ctx.change(name, cur + direction * cfg.step(name),
                             f"probe {word}: progress {v * 1e3:.2f} mm/s over "
                             f"{cfg.window_s:.0f} s")
            if why is None:
                self.climb.start(Probe(name, cur, ctx.value(name), v, direction))
                self.phase = AutoPhase.PROBE
                return
            key = (name, 1 if direction > 0 else -1)
            if FORCE_LIMIT_WORDS in why and key not in self._force_skipped:
                self._force_skipped.add(key)
                ctx.dec.events.append(f"{SYMBOL[name]} {word} not tried: {why}")
        self.phase = AutoPhase.SETTLED

    def _recover(self, ctx: DecisionContext, v: float, drive) -> None:
        """Stuck: the ladder's next step (:mod:`.autopilot_recovery`); exhausted: ask."""
        if self.ladder.next(ctx, v, drive):
            self.phase = (AutoPhase.RECOVER if self.turns.current is None
                          else AutoPhase.ONE_WAY_TURN)
            return
        p = ctx.params
        refused, self.ladder.force_refused = self.ladder.force_refused, None
        if refused is not None:  # stuck, and the next step would push harder than allowed
            self._ask(ctx.dec, f"stuck ({v * 1e3:.2f} mm/s) and Auto's next step would push "
                               f"harder than the force limit allows ({refused}): possible "
                               "obstruction — operator needed (check the position; raise "
                               "the limit only if it is safe; Start resumes)")
            return
        self._ask(ctx.dec, f"stuck: Auto's recovery did not restore progress "
                           f"({v * 1e3:.2f} mm/s; θ_ar {show('theta_ar', p.theta_ar)}, d "
                           f"{show('d', p.d)}, α {show('alpha', p.alpha)}, a one-way turn): "
                           "operator needed (Start resumes)")
