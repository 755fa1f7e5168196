"""What mode Auto measures between its decisions (SI; turns for the net roll).

Each is a window over the propelling ticks (or frames) that
:class:`core.controller.autopilot.Autopilot` feeds and reads:

* :class:`SlipCounter` — pole slips: the field's lag ahead of the measured moment
  wrapping past ±180° from one tick to the next;
* :class:`Coupling` — how θ_ax moves the net roll (the sign says which way turns back);
* :class:`RollWindow` — the net roll over the last ``outrun_window_s`` (its rate: the
  tumble guard);
* :class:`LocalizationWindow` — the frames not ``ok`` and the mean 1-σ position over
  ``loc_window_s``;
* :class:`ProgressWindow` — the progress window of one evaluation (it starts
  ``settle_s`` after a change).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from core.controller.autopilot_types import AutopilotConfig


class SlipCounter:
    """Pole slips within the last ``window_s`` (s), and in all since the last reset."""

    def __init__(self, window_s: float):
        self.window_s = window_s
        self.recent: deque[float] = deque()  # s, the times of the slips in the window
        self.total = 0
        self._lag_prev: float | None = None

    def restart(self) -> None:
        """Propulsion (re)starts: the window is empty, the last lag unknown."""
        self.recent.clear()
        self._lag_prev = None

    def observe(self, t: float, lag: float | None) -> None:
        """The lag (rad, None: unknown) at ``t`` (s)."""
        prev = self._lag_prev
        if lag is not None and prev is not None and abs(lag - prev) > math.pi:
            self.recent.append(t)  # the lag wrapped past ±180°: a pole slip
            self.total += 1
        self._lag_prev = lag
        while self.recent and self.recent[0] < t - self.window_s:
            self.recent.popleft()


class Coupling:
    """How θ_ax couples to the net roll: a decaying sum of Δθ_ax · Δroll over ticks."""

    def __init__(self) -> None:
        self.corr = 0.0  # rad · turns
        self._theta: float | None = None  # rad, θ_ax of the last tick
        self._roll = 0.0  # turns, the net roll of the last tick

    def restart(self) -> None:
        """Propulsion (re)starts: no last tick (the sum is kept)."""
        self._theta = None

    def observe(self, theta_ax: float, net_roll: float) -> None:
        if self._theta is not None:
            self.corr = 0.999 * self.corr + ((theta_ax - self._theta) * (net_roll - self._roll))
        self._theta, self._roll = theta_ax, net_roll

    def back_direction(self, roll: float) -> float:
        """The θ_ax direction (±1) that lowers |roll| (from how θ_ax moved the roll)."""
        couple = 1.0 if self.corr >= 0 else -1.0
        return -couple if roll >= 0 else couple


@dataclass(frozen=True)
class RollSample:
    t: float  # s, controller time
    net_roll: float  # turns


class RollWindow:
    """The net roll over the last ``window_s`` (s)."""

    def __init__(self, window_s: float):
        self.window_s = window_s
        self._samples: deque[RollSample] = deque()

    def clear(self) -> None:
        self._samples.clear()

    def add(self, t: float, net_roll: float) -> None:
        s = self._samples
        s.append(RollSample(t, net_roll))
        while t - s[0].t > self.window_s + 1e-9:
            s.popleft()

    def rate(self, t: float, net_roll: float, min_span: float) -> float | None:
        """|Δ net roll| / Δt (turns/s) from the oldest sample to (``t``, ``net_roll``);
        None until the window spans ``min_span`` (s)."""
        if not self._samples:
            return None
        first = self._samples[0]
        if t - first.t < min_span:
            return None
        return abs(net_roll - first.net_roll) / (t - first.t)


@dataclass(frozen=True)
class LocSample:
    t: float  # s, controller time
    ok: bool
    position_std: float  # m, 1-σ of an ok frame (0 for a frame not ok)


class LocalizationWindow:
    """Localization quality over ``loc_window_s``: ``bad`` frames not ok, ``std_sum``
    (m) the sum of the ok frames' 1-σ position."""

    def __init__(self, config: AutopilotConfig):
        self.config = config
        self._samples: deque[LocSample] = deque()
        self.bad = 0
        self.std_sum = 0.0

    def __len__(self) -> int:
        return len(self._samples)

    def clear(self) -> None:
        self._samples.clear()
        self.bad, self.std_sum = 0, 0.0

    def note(self, t: float, ok: bool, position_std: float) -> None:
        """One fresh frame at ``t`` (s): ``ok`` and its 1-σ position (m)."""
        std = position_std if ok and math.isfinite(position_std) else 0.0
        s = self._samples
        s.append(LocSample(t, bool(ok), std))
        self.bad += 0 if ok else 1
        self.std_sum += std
        while s and s[0].t < t - self.config.loc_window_s:
            old = s.popleft()
            self.bad -= 0 if old.ok else 1
            self.std_sum -= old.position_std

    def poor(self, t: float) -> bool:
        """More than ``loc_bad_fraction`` of the frames not ok, or a mean 1-σ above
        ``loc_std_bad``, over a window that spans most of ``loc_window_s``."""
        cfg, s = self.config, self._samples
        if len(s) < 20 or t - s[0].t < 0.8 * cfg.loc_window_s:
            return False
        n_ok = len(s) - self.bad
        return (self.bad > cfg.loc_bad_fraction * len(s)
                or (n_ok > 0 and self.std_sum / n_ok > cfg.loc_std_bad))


class ProgressWindow:
    """One evaluation's window of progress: it starts at ``t0`` (s) and takes the path
    (m) there as its start."""

    def __init__(self) -> None:
        self.t0 = 0.0  # s, when the window may start
        self.path0: float | None = None  # m, the path at its start (None: not started)
        self.start = 0.0  # s, when it started

    def restart(self, t: float, settle_s: float) -> None:
        """A new window from ``t + settle_s`` (s)."""
        self.t0 = t + settle_s
        self.path0 = None

    def observe(self, t: float, path: float) -> None:
        if self.path0 is None and t >= self.t0:
            self.path0, self.start = path, t

    def done(self, t: float, window_s: float) -> bool:
        return self.path0 is not None and t - self.start >= window_s - 1e-9

    def speed(self, t: float, path: float) -> float:
        """m/s over the window up to (``t``, ``path``)."""
        assert self.path0 is not None
        return (path - self.path0) / max(t - self.start, 1e-9)
