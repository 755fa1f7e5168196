"""What the controller derives from the estimates: heading, filtered position, progress,
speed and net roll (SI; see the package doc for the definitions)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from core.controller.config import ControllerConfig
from core.geometry import rotate_towards, unit
from core.types import CapsuleEstimate


class Heading:
    """ω̂_dc: the estimated axis, low-pass filtered and rate-limited, its sign continuous
    with the heading in use (which starts at the operator's ``initial_heading``): it
    never flips. The localizer gives the unsigned axis from the moment's sweep plane and
    its sign from real progress only (``core.localization.axis``; it is seeded with the
    same heading at Start); only estimates it reports as observed (``axis_source``
    ``normal`` or ``trajectory``) with a 1-σ below ``heading_max_axis_std`` are used.

    ``status``: ``"assumed"`` until the axis has been observed (it needs the capsule to
    rotate or to move: under DMA at rest it is not), then ``"observed"`` while it is and
    ``"held"`` while it is not (the last observation is kept). The first observation
    replaces the assumption at once (its sign still the assumed one's); later ones are
    filtered and rate-limited."""

    #: the localizer's axis sources that are an observation (else: none, or held)
    OBSERVED = ("normal", "trajectory")

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.value = unit(config.initial_heading)
        self.status = "assumed"

    def update(self, est: CapsuleEstimate) -> None:
        cfg, dt = self.config, self.config.period
        info = est.info or {}
        axis_std = float(info.get("axis_std_rad", 0.0))
        observed = est.axis is not None and info.get("axis_source", "normal") in self.OBSERVED
        if not observed or axis_std > cfg.heading_max_axis_std:
            if self.status == "observed":
                self.status = "held"
            return
        a = unit(est.axis)
        if a @ self.value < 0:
            a = -a
        if self.status == "assumed":  # the first observation replaces the assumption
            self.value = a
        else:
            self.value = rotate_towards(self.value, a, cfg.heading_max_rate * dt,
                                        min(1.0, dt / cfg.heading_tau))
        self.status = "observed"


@dataclass(frozen=True)
class ProgressMark:
    """The travelled distance ``travelled`` (m) at controller time ``t`` (s)."""

    t: float
    travelled: float


class Progress:
    """Travelled distance (signed, along the heading, in quanta of ``progress_step``),
    speed over ``speed_window`` and net roll (turns) since the last :meth:`reset`.

    ``path`` (m) is the same signed progress without the quanta: the low-pass filtered
    position's steps along the heading, summed tick by tick (the autopilot's speed over
    its window; localization noise does not add up in it, the filter's steps telescope)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.travelled = 0.0  # m, in quanta of progress_step
        self.path = 0.0  # m, unquantized
        self.speed = 0.0  # m/s, over speed_window
        self.net_roll = 0.0  # turns
        self.stuck_ref = ProgressMark(0.0, 0.0)  # where the stuck rule counts from
        self._anchor: np.ndarray | None = None  # m, where the current quantum started
        self._p_prog: np.ndarray | None = None  # m, the low-pass filtered position
        self._prev_m: np.ndarray | None = None  # the last moment direction (unit)
        self._roll_axis: np.ndarray | None = None  # the axis the roll is counted about
        self._hist: deque[ProgressMark] = deque()  # over speed_window
        self.reset(0.0)

    def reset(self, t: float) -> None:
        self.travelled = 0.0
        self.path = 0.0
        self.speed = 0.0
        self.net_roll = 0.0
        self._anchor = None
        self._p_prog = None
        self._prev_m = None
        self._roll_axis = None
        self._hist = deque()
        self.mark(t)

    def mark(self, t: float) -> None:
        """Progress is counted for stuck detection from here (Start, Resume)."""
        self.stuck_ref = ProgressMark(t, self.travelled)

    def update(self, t: float, p: np.ndarray, moment_dir, heading: np.ndarray,
               roll_axis: np.ndarray | None = None) -> None:
        """One estimate. ``roll_axis``: the capsule's own axis where it is known (the
        normal of the plane its moment sweeps); the net roll is counted about it, else
        about the heading. (About the heading in use, which swung past 90° from the axis
        while the capsule was dragged through bends, a capsule that turned 5.5 times
        read at most 0.56 turns: the long intestine, seed 1, in Auto; about its axis the
        count follows the simulated truth there.)"""
        cfg, dt = self.config, self.config.period
        if self._p_prog is None:
            self._p_prog = p.copy()
            self._anchor = p.copy()
        else:
            dp = min(1.0, dt / cfg.progress_tau) * (p - self._p_prog)
            self._p_prog += dp
            self.path += float(dp @ heading)
        step = self._p_prog - self._anchor
        if np.linalg.norm(step) >= cfg.progress_step:
            self.travelled += float(step @ heading)
            self._anchor = self._p_prog.copy()
        self._update_speed(t)
        a = heading if roll_axis is None else np.asarray(roll_axis, float)
        q = heading if self._roll_axis is None else self._roll_axis
        if float(a @ q) < 0.0:  # one sense of roll (the heading's), whatever the source
            a = -a
        self._roll_axis = a
        self._update_roll(np.asarray(moment_dir, float), a)

    def _update_speed(self, t: float) -> None:
        hist = self._hist
        hist.append(ProgressMark(t, self.travelled))
        while hist and hist[0].t < t - self.config.speed_window:
            hist.popleft()
        t_old, s_old = hist[0].t, hist[0].travelled
        self.speed = (self.travelled - s_old) / (t - t_old) if t > t_old else 0.0

    def _update_roll(self, m: np.ndarray, h: np.ndarray) -> None:
        """Net roll: the moment's angle about the heading, unwrapped tick to tick."""
        m = m - (m @ h) * h
        nm = math.sqrt(float(m @ m))
        if nm <= 1e-6:
            return
        m = m / nm
        q = self._prev_m
        if q is not None:  # signed angle q → m about h: atan2(h·(q × m), q·m)
            cx = q[1] * m[2] - q[2] * m[1]
            cy = q[2] * m[0] - q[0] * m[2]
            cz = q[0] * m[1] - q[1] * m[0]
            d = math.atan2(float(h[0] * cx + h[1] * cy + h[2] * cz), float(q @ m))
            self.net_roll += d / (2.0 * math.pi)
        self._prev_m = m

    def stuck(self, t: float) -> bool:
        """No ``min_progress`` for ``stuck_time`` (moves the reference on progress)."""
        cfg = self.config
        t_ref, s_ref = self.stuck_ref.t, self.stuck_ref.travelled
        if abs(self.travelled - s_ref) >= cfg.min_progress:  # moving, either way
            self.stuck_ref = ProgressMark(t, self.travelled)
            return False
        return t - t_ref > cfg.stuck_time


class PositionFilter:
    """Low-pass of the estimated position used for the arm target (``position_tau``)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.value: np.ndarray | None = None

    def update(self, p: np.ndarray) -> None:
        cfg = self.config
        if self.value is None:
            self.value = p.copy()
        else:
            self.value += min(1.0, cfg.period / cfg.position_tau) * (p - self.value)
