"""The localizer's global search for the capsule, off the control tick.

When the capsule is first found or its fit is lost, the localizer searches the whole
volume over the array (:func:`global_search`: a grid scan with the moment solved linearly
per candidate, then Levenberg–Marquardt from the best few). That is ≈ 40–120 ms of one
core, ten times a 10 ms control tick. The localizer therefore hands it to an
:class:`~.offload.Offload`: it submits the frame's fitting problem, goes on reporting the
capsule lost (or tracking it, if the track comes back), and adopts the search's start
position ``latency_frames`` frames later, polished against the frame of that tick.

:class:`InlineSearch` computes in the caller and delivers after exactly
``latency_frames`` frames (deterministic: simulated time, offline tools; 0: adopted in
the frame that asked); :class:`ProcessSearch` computes in a process of its own and the
tick never waits for it (:mod:`.offload`: late answers counted, a worker that ended
reported and replaced by searching in the tick, so the capsule can still be found).
"""

from __future__ import annotations

import numpy as np

from core.localization.model import Problem, Solution, linear_moment_scan, solve
from core.localization.offload import InlineWorker, ProcessWorker

#: the candidates polished by Levenberg–Marquardt: the best of the scan, at least
#: ``PICK_SPACING_M`` apart
PICKS = 5
PICK_SPACING_M = 0.05


def global_search(pr: Problem, grid: np.ndarray) -> Solution | None:
    """The best of a grid scan (the moment solved linearly at each candidate) and a few
    Levenberg–Marquardt fits from the best, well-spaced candidates; None if none fits."""
    costs, moms = linear_moment_scan(pr, grid)
    order = np.argsort(costs)
    picked: list[int] = []
    h2 = PICK_SPACING_M * PICK_SPACING_M
    for i in order:
        if all(np.sum((grid[i] - grid[j]) ** 2) > h2 for j in picked):
            picked.append(int(i))
        if len(picked) >= PICKS:
            break
    best = None
    for i in picked:
        m0 = moms[i]
        nm = np.sqrt(m0 @ m0)
        if not nm > 0:
            continue
        sol = solve(pr, grid[i], m0 * (pr.m0 / nm), None, max_iter=40)
        if best is None or sol.cost < best.cost:
            best = sol
    return best


class InlineSearch(InlineWorker):
    """The global search in the caller, delivered ``latency_frames`` frames later."""

    def __init__(self, latency_frames: int = 0):
        super().__init__(global_search, latency_frames)


class ProcessSearch(ProcessWorker):
    """The global search in a process of its own (the grid is sent once)."""

    def __init__(self, latency_frames: int, start_timeout_s: float = 60.0):
        super().__init__(global_search, latency_frames, start_timeout_s, name="capsule search")
