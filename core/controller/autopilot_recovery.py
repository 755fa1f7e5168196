"""Mode Auto's recovery ladder: what it tries when the capsule is stuck, in order, and the
undoing of its closer d and larger α when the net roll winds (SI; turns for the roll).

The steps (``LADDER``): a larger θ_ar (``recover_theta_ar``), the magnet closer
(``recover_d``), d down to its limit, a larger α (``recover_alpha``), a one-way turn of
``spin_turns`` within the twist budget (then the same back); a step that cannot change
anything (frozen, at its limit, out of the envelope) is skipped with its reason. The
ladder restarts from its first step when propulsion (re)starts or progress returns.
"""

from __future__ import annotations

from dataclasses import dataclass

from core.control_types import OPERATOR_LIMIT_BY_FIELD
from core.controller.autopilot_memory import BoundKind, DecisionContext, Envelope
from core.controller.autopilot_monitor import Coupling
from core.controller.autopilot_turns import TurnKind, Turns
from core.controller.autopilot_types import LADDER, AutopilotConfig, show
from core.controller.pose import FORCE_LIMIT_WORDS


@dataclass(frozen=True)
class RecoveryChange:
    """A recovery step (``step``, 1-based on the ladder) that set ``name`` (d closer or
    α larger) from ``before`` (SI), still in force."""

    name: str
    before: float
    step: int


class RecoveryLadder:
    """The ladder's position (``step``: the steps taken, 0 none) and its changes still in
    force (``changes``: kept across a pause and resume, as the settings are); ``relaxed``
    counts the changes undone. ``turns`` and ``coupling`` are Auto's (the one-way turn)."""

    def __init__(self, config: AutopilotConfig, envelope: Envelope, turns: Turns,
                 coupling: Coupling):
        self.config, self.envelope, self.turns, self.coupling = config, envelope, turns, coupling
        self.step = 0
        self.changes: list[RecoveryChange] = []
        self.relaxed = 0
        #: the step the operator's force limit refused (its words), else None: Auto asks
        #: before pushing harder into what may be an obstruction (issue 26)
        self.force_refused: str | None = None

    def next(self, ctx: DecisionContext, v: float, drive) -> bool:
        """The next step that changes something (its events in ``ctx``); False when the
        ladder is exhausted (it starts again from its first step). ``v``: the window's
        speed (m/s)."""
        cfg, p = self.config, ctx.params
        why = (f"stuck: progress {v * 1e3:.2f} mm/s < {cfg.stuck_speed * 1e3:.1f} mm/s over "
               f"{cfg.window_s:.0f} s")
        while self.step < len(LADDER):
            stepname = LADDER[self.step]
            self.step += 1
            k = f"recovery {self.step}/{len(LADDER)}"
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
            if no is not None and FORCE_LIMIT_WORDS in no:
                self.force_refused = f"{k}: {no}"
                ctx.dec.events.append(f"{k} refused: {no}")
                self.step = 0
                return False
            if no is None:
                for name in ("d", "alpha"):
                    if name in ctx.dec.changes and ctx.value(name) != getattr(p, name):
                        self.changes.append(RecoveryChange(name, float(getattr(p, name)),
                                                           self.step))
                return True
            ctx.dec.events.append(f"{k} skipped: {no}")
        self.step = 0
        return False

    def relax(self, ctx: DecisionContext, why: str) -> None:
        """The net roll winds past the turn-back level: every recovery step that brought
        the magnet closer or tilted it more and is still in force is undone, latest first,
        each held there (a floor for d, a ceiling for α). Close and tilted, the field's
        gradient tumbles a freed capsule, whose roll then no longer follows θ_ax: the
        long intestine's seed 1 at d 100 mm, α 30° wound 0.4 → 2.9 turns (244° of wall
        twist) while the turn back ran."""
        t, env = ctx.obs.t, self.envelope
        while self.changes:
            step = self.changes.pop()
            name = step.name
            old = env.clamp(name, step.before, t)  # (the operator may have narrowed it)
            cur = ctx.value(name)
            if name in env.frozen or not (old > cur + 1e-12 if name == "d"
                                          else old < cur - 1e-12):
                continue  # frozen since, or already as far back (a probe, a guard)
            prev = env.bounds.get(name)
            kind = BoundKind.FLOOR if name == "d" else BoundKind.CEILING
            hold = env.bounds.set(name, kind, old, t)
            word = "no closer than" if name == "d" else "no more than"
            no = ctx.change(name, old, f"{why}: recovery step {step.step}/{len(LADDER)} "
                                       f"undone; {word} {show(name, old)} for {hold:.0f} s",
                            snap=False)
            if no is None:
                self.relaxed += 1
            else:
                env.bounds.restore(name, prev)

    def _closest_d(self, ctx: DecisionContext, reason: str) -> str | None:
        lo, _ = self.envelope.range("d", ctx.obs.t)
        q = OPERATOR_LIMIT_BY_FIELD["d"].step * OPERATOR_LIMIT_BY_FIELD["d"].si_per_unit
        d, why = lo, "d at its limit"
        while d < ctx.params.d - 1e-9:
            why = ctx.change("d", d, reason) or ""
            if not why:
                return None
            d += q
        return why

    def _start_spin(self, ctx: DecisionContext, drive, why: str) -> str | None:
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
        self.turns.start(ctx.obs, ctx.params, drive, TurnKind.SPIN,
                         self.coupling.back_direction(obs.net_roll), turns)
        ctx.dec.events.append(f"{why}: a one-way turn of {turns:.2f} turns at "
                              f"{show('speed', ctx.params.speed)}, then the same back)")
        return None
