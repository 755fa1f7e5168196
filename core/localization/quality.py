"""A fit's verdict (step 7 of :meth:`core.localization.Localizer.update`; SI units):
reduced χ², the position and moment-direction σ from the solver's covariance (inflated
by χ²_red when > 1), and the ``ok`` gates with the reason a fit fails them."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from core.localization.model import Problem, Solution


class Fit(NamedTuple):
    """One frame's fit with its problem and :meth:`FitGate.judge` verdict."""

    sol: Solution
    pr: Problem
    ok: bool
    position_std_m: float
    moment_dir_std_rad: float
    chi2_red: float
    reason: str

    def position_cov(self) -> np.ndarray:
        """(3, 3) m²: the fit's position covariance, inflated by χ²_red when > 1."""
        c = self.sol.cov
        if c is None or not np.all(np.isfinite(c[0:3, 0:3])):
            # σ² on the diagonal, 0 off it (not eye × σ²: 0 × ∞ is NaN for an unbounded σ)
            return np.diag(np.full(3, self.position_std_m**2))
        return c[0:3, 0:3] * max(1.0, self.chi2_red)


class FitGate:
    """The ``ok`` gates of a fit.

    sensor_positions   : (N, 3) m (a fit within 5 mm of a sensor is not ok)
    nominal_moment     : the capsule's nominal |m| (A·m²); ok within a factor 2 of it
    max_position_std_m : largest position σ (m)
    max_chi2_red       : largest reduced χ²
    """

    def __init__(self, sensor_positions: np.ndarray, nominal_moment: float,
                 max_position_std_m: float, max_chi2_red: float):
        self.s = sensor_positions
        self.nominal_moment = float(nominal_moment)
        self.max_position_std_m = float(max_position_std_m)
        self.max_chi2_red = float(max_chi2_red)

    def judge(self, sol: Solution, pr: Problem, n_used: int) -> Fit:
        """The fit with its verdict: ok, position_std_m, moment_dir_std_rad, chi2_red, reason."""
        chi2_red = sol.chi2 / sol.dof
        infl = max(1.0, math.sqrt(chi2_red))
        pos_std = math.inf
        dir_std = math.inf
        c = sol.cov
        if c is not None:
            tp = c[0, 0] + c[1, 1] + c[2, 2]
            nm2 = sol.m @ sol.m
            if pr.moment == "free":
                C = c[3:6, 3:6]
                tm = (C[0, 0] + C[1, 1] + C[2, 2] - (sol.m @ C @ sol.m) / nm2) / nm2
            else:
                tm = c[3, 3] + c[4, 4]
            if math.isfinite(tp) and math.isfinite(tm):
                pos_std = math.sqrt(max(tp, 0.0) / 3.0) * infl
                dir_std = math.sqrt(max(tm, 0.0) / 2.0) * infl
        nm = math.sqrt(sol.m @ sol.m)
        d = self.s - sol.p
        dmin = math.sqrt(np.einsum("ij,ij->i", d, d).min())
        reason = ""
        if not (math.isfinite(sol.p[0]) and math.isfinite(sol.p[1]) and math.isfinite(sol.p[2])):
            reason = "non-finite"
        elif n_used < pr.n_params + 3:
            reason = "too few sensors"
        elif not sol.converged:
            reason = "not converged"
        elif chi2_red > self.max_chi2_red:
            reason = "residual too large"
        elif pos_std > self.max_position_std_m:
            reason = "position uncertain"
        elif not (0.5 * self.nominal_moment < nm < 2.0 * self.nominal_moment):
            reason = "moment implausible"
        elif dmin < 0.005:
            reason = "at a sensor"
        return Fit(sol, pr, reason == "", pos_std, dir_std, chi2_red, reason)
