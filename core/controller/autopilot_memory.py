"""What mode Auto remembers between ticks: the climb's probes and back-offs, the bounds it
set itself, the operator's freezes and ranges, the recovery's changes, its decision cost.

Records are frozen dataclasses (SI: m, rad, rad/s, s; speeds of progress in m/s); the
classes around them are the bookkeeping that
:class:`core.controller.autopilot.Autopilot` decides with:

* :class:`Climb` — the perturb-and-observe climb: the :class:`Probe` running (and its
  first window's speed while it is being confirmed), the preferred direction per
  parameter, the order of the next probes, and the :class:`Backoff` of each rejected
  direction (its wait doubles with each rejection);
* :class:`Bounds` — the ceilings and floors Auto sets itself (a speed ceiling after pole
  slips, a d floor after poor localization or the minimum height, an α ceiling after a
  recovery step is undone), each a :class:`Bound` whose hold doubles when it is set
  again while, or soon after, the last one held;
* :class:`Envelope` — the range Auto may use per parameter now: the limits, the
  operator's Auto range and freezes, the twist budget's share for θ_ar and the bounds;
* :class:`DecisionCost` — the compute time of its ticks;
* :class:`DecisionContext` — one tick's decision under way: every change goes through it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any

from core.control_types import OPERATOR_LIMIT_BY_FIELD, OperatorParams
from core.controller.autopilot_types import (
    FIRST_DIRECTION,
    SYMBOL,
    TUNED,
    TWO_PI,
    AutopilotConfig,
    Decision,
    Observation,
    change_text,
    show,
)
from core.controller.config import FORCE_LIMIT_RANGE_N


@dataclass(frozen=True)
class Probe:
    """One climb step being judged: ``name`` moved from ``old`` to ``new`` (SI) in
    ``direction`` (±1) when the progress was ``v_ref`` (m/s)."""

    name: str
    old: float
    new: float
    v_ref: float  # m/s, the window's speed before the step
    direction: int  # +1 up, −1 down


@dataclass(frozen=True)
class Backoff:
    """A rejected probe direction waits until ``until`` (s); ``hold`` (s) is the wait it
    was given (the next rejection doubles it)."""

    until: float  # s, controller time
    hold: float  # s


class Climb:
    """The perturb-and-observe climb's memory (module doc)."""

    def __init__(self) -> None:
        self.pref: dict[str, int] = dict(FIRST_DIRECTION)  # name → the direction tried first
        self.order = 0  # index in TUNED of the parameter probed next
        self.repeat: str | None = None  # the parameter whose last probe was kept: first again
        self.backoffs: dict[tuple[str, int], Backoff] = {}  # (name, direction) → its wait
        self.probe: Probe | None = None
        self.confirm: float | None = None  # m/s, a probe's first window's speed (better)

    def drop(self) -> None:
        """The probe running (if any) is no longer judged."""
        self.probe = self.confirm = None

    def candidates(self, t: float) -> Iterator[tuple[str, int]]:
        """(name, direction) of the next probes in order at time ``t`` (s): the parameter
        kept last first, then the others from ``order``, each's preferred direction
        first; directions still backed off are left out."""
        names = list(TUNED[self.order:] + TUNED[:self.order])
        if self.repeat in names:
            names.remove(self.repeat)
            names.insert(0, self.repeat)
        for name in names:
            for direction in (self.pref[name], -self.pref[name]):
                b = self.backoffs.get((name, direction))
                if (0.0 if b is None else b.until) > t:
                    continue
                yield name, direction

    def start(self, probe: Probe) -> None:
        """``probe`` runs; the next probe starts from the parameter after it."""
        self.probe = probe
        self.order = (TUNED.index(probe.name) + 1) % len(TUNED)

    def kept(self, name: str, direction: int) -> None:
        """The probe of ``name`` in ``direction`` was better: that way first, again."""
        self.backoffs.pop((name, direction), None)
        self.pref[name] = direction
        self.repeat = name

    def rejected(self, name: str, direction: int, t: float, config: AutopilotConfig) -> float:
        """The probe was not better: that direction waits ``backoff_s`` (doubling up to
        ``backoff_max_s``), the other is tried first. Returns the wait (s)."""
        old = self.backoffs.get((name, direction))
        hold = (config.backoff_s if old is None or old.hold == 0.0
                else min(config.backoff_max_s, 2.0 * old.hold))
        self.backoffs[(name, direction)] = Backoff(t + hold, hold)
        self.pref[name] = -direction
        self.repeat = None
        return hold


class BoundKind(StrEnum):
    """Which side of a parameter's range a :class:`Bound` limits."""

    CEILING = "hi"  # no more than the value
    FLOOR = "lo"  # no less than the value


@dataclass(frozen=True)
class Bound:
    """A ceiling or floor (``kind``) at ``value`` (SI) in force until ``until`` (s),
    set with the hold ``hold`` (s)."""

    kind: BoundKind
    value: float
    until: float  # s, controller time
    hold: float  # s


class Bounds:
    """The bounds Auto sets itself (module doc), one per parameter at most."""

    def __init__(self, config: AutopilotConfig):
        self.config = config
        self._by_name: dict[str, Bound] = {}

    def get(self, name: str) -> Bound | None:
        return self._by_name.get(name)

    def set(self, name: str, kind: BoundKind, value: float, t: float) -> float:
        """A ``kind`` bound at ``value`` for ``name`` from ``t`` (s): held
        ``ceiling_hold_s`` (a ceiling) or ``floor_hold_s`` (a floor), doubled (up to
        16 ×) when the last one still held or ended less than its hold ago. Returns the
        hold (s)."""
        cfg = self.config
        base = cfg.ceiling_hold_s if kind == BoundKind.CEILING else cfg.floor_hold_s
        old = self._by_name.get(name)
        hold = base
        if old is not None and t < old.until + old.hold:
            hold = min(16.0 * base, 2.0 * old.hold)
        self._by_name[name] = Bound(kind, value, t + hold, hold)
        return hold

    def restore(self, name: str, bound: Bound | None) -> None:
        """``name``'s bound as it was (``bound``; None: none)."""
        if bound is None:
            self._by_name.pop(name, None)
        else:
            self._by_name[name] = bound

    def clip(self, name: str, lo: float, hi: float, t: float) -> tuple[float, float]:
        """(lo, hi) narrowed by ``name``'s bound if it is in force at ``t`` (s)."""
        b = self._by_name.get(name)
        if b is not None and t < b.until:
            if b.kind == BoundKind.CEILING:
                hi = max(lo, min(hi, b.value))
            else:
                lo = min(hi, max(lo, b.value))
        return lo, hi


class Envelope:
    """The range Auto may use for each tuned parameter (SI): ``limits`` (name → (lo,
    hi), ``core.controller.autopilot_types.operator_ranges``), the operator's Auto
    ``ranges`` and ``frozen`` names (they persist over a Start), θ_ar's share of the
    twist budget, and ``bounds`` (Auto's own, forgotten at a Start)."""

    def __init__(self, limits: dict[str, tuple[float, float]], config: AutopilotConfig):
        self.config = config
        self.limits = {k: (float(lo), float(hi)) for k, (lo, hi) in limits.items()}
        self.frozen: set[str] = set()
        self.ranges: dict[str, tuple[float, float]] = {}  # the operator's, for Auto
        self.bounds = Bounds(config)

    def check_command(self, params: dict) -> None:
        """ValueError naming what is wrong in an AUTOPILOT command's ``params``."""
        unknown = sorted(set(params) - {"freeze", "unfreeze", "ranges", "force_limit"})
        if unknown:
            raise ValueError(f"autopilot command: unknown key(s) {unknown}; allowed: "
                             "freeze, unfreeze, ranges, force_limit")
        if "force_limit" in params:  # N (the controller keeps it: Controller.force_limit)
            lo, hi = FORCE_LIMIT_RANGE_N
            v = params["force_limit"]
            if not (isinstance(v, int | float) and lo <= v <= hi):
                raise ValueError(f"autopilot force_limit: N within [{lo:g}, {hi:g}] "
                                 f"({lo * 1e3:.0f}–{hi * 1e3:.0f} mN), got {v!r}")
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

    def range(self, name: str, t: float, bounds: bool = True) -> tuple[float, float]:
        """The range (SI) Auto may use for ``name`` at ``t`` (s): the limits, the
        operator's Auto range, and (``bounds``) a ceiling or floor still in force."""
        lo, hi = self.limits[name]
        r = self.ranges.get(name)
        if r is not None:
            lo, hi = max(lo, r[0]), min(hi, r[1])
        if name == "theta_ar":  # the twist budget's share for the reciprocation's swing
            cfg = self.config  # (an operator's Auto range wholly above it wins)
            hi = max(lo, min(hi, TWO_PI * cfg.twist_budget_turns * cfg.theta_ar_budget_frac))
        if bounds:
            lo, hi = self.bounds.clip(name, lo, hi, t)
        return lo, hi

    def clamp(self, name: str, value: float, t: float) -> float:
        """``value`` inside the limits and the operator's Auto range (a value from before
        the operator narrowed it: a probe's old value, a recovery step's)."""
        lo, hi = self.range(name, t, bounds=False)
        return min(hi, max(lo, value))

    def snap(self, name: str, value: float, t: float) -> float:
        """``value`` on the console slider's grid, inside :meth:`range`."""
        lim = OPERATOR_LIMIT_BY_FIELD[name]
        q = lim.step * lim.si_per_unit
        lo, hi = self.range(name, t)
        v = round(value / q) * q
        return min(hi, max(lo, v))


class DecisionCost:
    """The compute (CPU) time of Auto's ticks (s)."""

    def __init__(self) -> None:
        self.total_s = 0.0
        self.max_s = 0.0
        self.ticks = 0
        self.ticks_over_0_1ms = 0

    def add(self, seconds: float) -> None:
        self.total_s += seconds
        self.max_s = max(self.max_s, seconds)
        self.ticks += 1
        self.ticks_over_0_1ms += int(seconds > 1e-4)

    @property
    def mean_s(self) -> float:
        """s per tick (0 before the first)."""
        return self.total_s / self.ticks if self.ticks else 0.0


class DecisionContext:
    """One tick's decision context: the observation, the parameters as changed so far
    this tick (SI), and the Decision being built; :meth:`change` is the one way a rule
    changes a parameter (frozen, grid, range and envelope checked, the event written)."""

    def __init__(self, env: Envelope, obs: Observation, params: OperatorParams, feasible,
                 dec: Decision):
        self.env, self.obs, self.params, self.feasible, self.dec = env, obs, params, feasible, dec

    def value(self, name: str) -> float:
        """``name``'s value (SI) as changed so far this tick."""
        return float(self.dec.changes.get(name, getattr(self.params, name)))

    def change(self, name: str, value: float, reason: str, snap: bool = True,
               check: bool = True) -> str | None:
        """Set ``name`` to ``value`` (on the grid and in range when ``snap``; against the
        envelope when ``check``); None when changed, else why not."""
        if name in self.env.frozen:
            return f"{SYMBOL[name]} frozen"
        cur = self.value(name)
        new = self.env.snap(name, value, self.obs.t) if snap else float(value)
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
