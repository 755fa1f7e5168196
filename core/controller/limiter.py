"""The arm target's second-order rate limiter (bed frame, SI)."""

from __future__ import annotations

import math

import numpy as np

from core.geometry import accelerate_towards, rotate_towards, unit


class PoseLimiter:
    """Rate limiter of the arm target: |v| ≤ v_max, |a| ≤ a_max, axis turn ≤ w_max.

    ``p`` (3,) m and ``axis`` (3,) unit are the limited target; ``v`` (3,) m/s its rate.
    """

    def __init__(self, p, axis):
        self.p = np.array(p, dtype=float)
        self.v = np.zeros(3)
        self.axis = unit(axis)

    def step(self, goal, goal_axis, dt: float, v_max: float, a_max: float,
             w_max: float) -> None:
        """Advance the target one period ``dt`` (s) towards ``goal`` (m) / ``goal_axis``."""
        e = np.asarray(goal, dtype=float) - self.p
        dist = float(np.linalg.norm(e))
        if dist > 1e-12:
            v_lim = min(v_max, math.sqrt(2.0 * a_max * dist))
            v_des = e * (min(v_lim, dist / dt) / dist)
        else:
            v_des = np.zeros(3)
        self.v = accelerate_towards(self.v, v_des, a_max, dt)
        self.p = self.p + self.v * dt
        self.axis = rotate_towards(self.axis, unit(goal_axis), w_max * dt)

    def at_rest_near(self, goal, tol: float) -> bool:
        """Within ``tol`` (m) of ``goal`` and (nearly) at rest."""
        return bool(np.linalg.norm(self.p - goal) < tol and np.linalg.norm(self.v) < 1e-3)
