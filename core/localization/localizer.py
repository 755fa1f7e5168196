"""Frame-by-frame 6-D capsule localization: preprocessing, dipole fit, quality, axis.

Pipeline of :meth:`Localizer.update` (one call per 10 ms frame):

1. raw → field: ``B = gain⁻¹ (raw − background)`` (or ``raw − offset`` without a
   background capture, and then a uniform offset field is estimated);
2. the actuator's field, exact for a sphere, is computed from its pose and moment
   and subtracted; invalid (saturated, dead) sensors are dropped;
3. per-sensor σ: noise ⊕ relative error of the subtracted actuator field ⊕ relative
   error of the capsule's predicted field (sensor gains, ring-vs-dipole model) —
   sensors next to the actuator are thereby down-weighted;
4. LM fit of position + moment vector (+ uniform field, + actuator-moment scale),
   warm-started from the last frame; a global re-initialization (grid scan with the
   moment solved linearly per candidate, then LM on the best few) when the capsule is
   first found or the fit is lost;
5. quality: residual RMS, reduced χ², position/direction σ from the Jacobian, ``ok``;
6. axis ω̂_c from the recent history (:mod:`core.localization.axis`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from core.localization.axis import AxisEstimator
from core.localization.model import Problem, Solution, linear_moment_scan, solve
from core.magnetics import CAPSULE_N38SH_RING, MU0
from core.types import CapsuleEstimate, MagFrame, SensorCalibration

_K = MU0 / (4.0 * np.pi)

#: Default sensor noise, RMS per axis (T). *Estimate*: the AK8963 datasheet gives no
#: noise figure; PHYSICS.md quotes 0.3–1 µT at 100 Hz; we take 0.6 µT (≈ 4 LSB).
DEFAULT_NOISE_T = 0.6e-6


class _Fit(NamedTuple):
    """One frame's fit with its problem and :meth:`Localizer._quality` verdict."""

    sol: Solution
    pr: Problem
    ok: bool
    position_std_m: float
    moment_dir_std_rad: float
    chi2_red: float
    reason: str


def _check_positions(sensor_positions) -> np.ndarray:
    s = np.asarray(sensor_positions, dtype=float)
    if s.ndim != 2 or s.shape[1] != 3 or len(s) < 4:
        raise ValueError(f"sensor_positions must have shape (N, 3) with N >= 4, got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("sensor_positions must be finite")
    return s


def init_grid(sensor_positions: np.ndarray, n_target: int = 1500) -> np.ndarray:
    """Candidate positions (C, 3) m for the global search: the array's bounding box,
    padded (0.2 m along a flat direction, else 3 cm + 10 %), points within 1 cm of a
    sensor removed. Works for any array geometry."""
    s = np.asarray(sensor_positions, dtype=float)
    lo, hi = s.min(axis=0), s.max(axis=0)
    ext = hi - lo
    pad = np.where(ext < 0.1 * max(ext.max(), 1e-9), 0.2, 0.03 + 0.1 * ext)
    lo, hi = lo - pad, hi + pad
    size = hi - lo
    h = (np.prod(size) / n_target) ** (1.0 / 3.0)
    axes = [np.linspace(lo[k], hi[k], max(int(round(size[k] / h)) + 1, 2)) for k in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    d2 = ((g[:, None, :] - s[None, :, :]) ** 2).sum(-1).min(axis=1)
    return g[d2 > 0.01**2]


def ring_model_rel_error(r: np.ndarray, length_m: float = 0.015) -> np.ndarray:
    """Relative error (dimensionless) of the point-dipole model of the capsule's ring at
    distance r (m): the ring's leading correction is octupolar, ∝ (ℓ/r)². The
    coefficient 0.12 with ℓ = magnet length bounds the worst direction for the
    capsule's ring (OD 12.8 / ID 9 / L 15 mm) against the exact ring field
    (measured up to 5.8 % at 2 cm, 0.75 % at 5 cm, 0.15 % at 12 cm; see
    tests/test_sim_array.py)."""
    return 0.12 * (length_m / r) ** 2


class Localizer:
    """Stateful 6-D localizer for one capsule magnet over an array of 3-axis sensors.

    Parameters (SI)
    ----------
    sensor_positions : (N, 3) m
    calibration      : per-sensor offset/gain; identity if None
    background       : (N, 3) T raw readings with no magnet present (Earth + offsets);
                       if None, a uniform offset field is estimated each frame
    capsule_moment   : nominal capsule moment magnitude (A·m²)
    actuator_moment  : if given, the magnitude (A·m²) used for the actuator moment
                       passed to :meth:`update` (its direction is kept)
    estimate_moment  : fit |m| too (6-D + nuisance) instead of a known magnitude (5-D)
    noise_T          : sensor noise RMS per axis (T)
    history_s        : window of the axis estimate (s)
    gain_rel_sigma   : relative error of a computed field at a sensor (gain,
                       misalignment): 1 % per the sensors' pre-calibration spread
    estimate_actuator_scale : fit a scale error of the actuator moment (prior
                       ``actuator_scale_prior``, 1-σ relative)
    moment_prior_rel : 1-σ prior on |m| relative to ``capsule_moment`` (None: no prior)
    estimate_uniform : fit a uniform offset field; default: only without background
    max_position_std_m, max_chi2_red : ``ok`` gates
    reinit_interval_s: while lost, global searches are at most this often (s)
    ring_length_m    : capsule magnet length for the ring-model error term (m)
    init_candidates  : size of the global-search grid
    step_tol_sigma   : a Gauss–Newton step smaller than this many conditional σ of
                       every parameter ends the fit (the step itself is taken on the
                       linearization; what is left is ~ the convergence rate (≈ 0.02)
                       times the step, far below σ)
    axis_every       : full axis re-estimation every this many frames; in between the
                       last axis is re-orthogonalized to the current moment (the
                       heading changes ≪ 1° in 40 ms)
    """

    def __init__(
        self,
        sensor_positions,
        calibration: SensorCalibration | None = None,
        background: np.ndarray | None = None,
        capsule_moment: float = CAPSULE_N38SH_RING.moment,
        actuator_moment: float | None = None,
        estimate_moment: bool = True,
        noise_T: float = DEFAULT_NOISE_T,
        history_s: float = 1.0,
        gain_rel_sigma: float = 0.01,
        estimate_actuator_scale: bool = True,
        actuator_scale_prior: float = 0.02,
        moment_prior_rel: float | None = 0.05,
        estimate_uniform: bool | None = None,
        max_position_std_m: float = 0.005,
        max_chi2_red: float = 25.0,
        reinit_interval_s: float = 0.1,
        ring_length_m: float = 0.015,
        init_candidates: int = 1500,
        step_tol_sigma: float = 3.0,
        axis_every: int = 4,
    ):
        self.s = _check_positions(sensor_positions)
        n = len(self.s)
        if calibration is not None:
            if calibration.offset.shape != (n, 3) or calibration.gain.shape != (n, 3, 3):
                raise ValueError(
                    f"calibration must have offset ({n}, 3) and gain ({n}, 3, 3), got "
                    f"{calibration.offset.shape} and {calibration.gain.shape}"
                )
            self._offset = np.asarray(calibration.offset, dtype=float)
            gain = np.asarray(calibration.gain, dtype=float)
            self._ginv: np.ndarray | None = (
                None if np.allclose(gain, np.eye(3)) else np.linalg.inv(gain)
            )
        else:
            self._offset = np.zeros((n, 3))
            self._ginv = None
        self._bg: np.ndarray | None = None
        if background is not None:
            bg = np.asarray(background, dtype=float)
            if bg.shape != (n, 3):
                raise ValueError(f"background must have shape ({n}, 3), got {bg.shape}")
            self._bg = bg
        for name, v in (("capsule_moment", capsule_moment), ("noise_T", noise_T)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if actuator_moment is not None and not (actuator_moment > 0):
            raise ValueError(f"actuator_moment must be > 0 A·m², got {actuator_moment}")
        self.m0 = float(capsule_moment)
        self.actuator_moment = actuator_moment
        self.estimate_moment = bool(estimate_moment)
        self.noise_T = float(noise_T)
        self.gain_rel_sigma = float(gain_rel_sigma)
        self.estimate_actuator_scale = bool(estimate_actuator_scale)
        self.actuator_scale_prior = actuator_scale_prior
        self.moment_prior_rel = moment_prior_rel
        self.uniform = (background is None) if estimate_uniform is None else bool(estimate_uniform)
        self.max_position_std_m = float(max_position_std_m)
        self.max_chi2_red = float(max_chi2_red)
        self.reinit_interval_s = float(reinit_interval_s)
        self.ring_length_m = float(ring_length_m)
        self.step_tol_sigma = float(step_tol_sigma)
        if int(axis_every) < 1:
            raise ValueError(f"axis_every must be >= 1 frame, got {axis_every}")
        self.axis_every = int(axis_every)
        self._grid = init_grid(self.s, init_candidates)
        self._axis = AxisEstimator(history_s)
        self.reset()

    # ------------------------------------------------------------------
    # ------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the track (next frame runs the global search) and the axis history."""
        self._p: np.ndarray | None = None
        self._m: np.ndarray | None = None
        self._lin: np.ndarray | None = None
        self._m_prev: np.ndarray | None = None
        self._hint: np.ndarray | None = None
        self._last_reinit_t = -np.inf
        #: the fitting problem and start of the last frame (for benchmarks/diagnostics)
        self.last_problem: Problem | None = None
        self.last_start: tuple[np.ndarray, np.ndarray] | None = None
        self._axis.reset()
        self._n_axis = -1

    def seed(self, position) -> None:
        """Start the next fit near ``position`` (3,) m instead of a global search (the
        moment is solved linearly there). If that fit is not ``ok``, the search runs."""
        p = np.asarray(position, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"position must be a finite (3,) vector in m, got {position!r}")
        self.reset()
        self._hint = p

    def _predict_moment(self, m1: np.ndarray) -> np.ndarray:
        """The last moment ``m1`` turned once more by the last frame-to-frame rotation
        (the capsule's spin is smooth over 10 ms), as the warm start."""
        m0 = self._m_prev
        if m0 is None:
            return m1
        a0, a1, a2 = float(m0[0]), float(m0[1]), float(m0[2])
        b0, b1, b2 = float(m1[0]), float(m1[1]), float(m1[2])
        c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        n0n1 = math.sqrt((a0 * a0 + a1 * a1 + a2 * a2) * (b0 * b0 + b1 * b1 + b2 * b2))
        sn = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) / n0n1
        if sn < 1e-9 or sn > 0.5:  # no rotation, or a jump: no extrapolation
            return m1
        k0, k1, k2 = c0 / (sn * n0n1), c1 / (sn * n0n1), c2 / (sn * n0n1)
        cs = (a0 * b0 + a1 * b1 + a2 * b2) / n0n1
        kb = (k0 * b0 + k1 * b1 + k2 * b2) * (1.0 - cs)
        # Rodrigues: rotate m1 about k by the same angle
        return np.array([
            b0 * cs + (k1 * b2 - k2 * b1) * sn + k0 * kb,
            b1 * cs + (k2 * b0 - k0 * b2) * sn + k1 * kb,
            b2 * cs + (k0 * b1 - k1 * b0) * sn + k2 * kb,
        ])

    # ------------------------------------------------------------------
    def field(self, readings: np.ndarray) -> np.ndarray:
        """(N, 3) T: calibrated field with the background (or the offsets) removed."""
        d = readings - (self._bg if self._bg is not None else self._offset)
        if self._ginv is not None:
            d = np.einsum("nij,nj->ni", self._ginv, d)
        return d

    def actuator_field(self, actuator_position, actuator_moment) -> np.ndarray:
        """(N, 3) T: the actuator sphere's (exact dipole) field at the sensors."""
        pa = np.asarray(actuator_position, dtype=float).reshape(3)
        ma = np.asarray(actuator_moment, dtype=float).reshape(3)
        if self.actuator_moment is not None:
            nm = math.sqrt(ma @ ma)
            if nm > 0:
                ma = ma * (self.actuator_moment / nm)
        r = self.s - pa
        r2 = np.einsum("ij,ij->i", r, r)
        inv_r = 1.0 / np.sqrt(r2)
        k3 = _K * inv_r**3
        mr = (r @ ma) * inv_r * inv_r
        return k3[:, None] * (3.0 * mr[:, None] * r - ma)

    def _sigma(self, s, b_act, p_pred, m_pred):
        """Per-sensor 1-σ (T): noise ⊕ gain error of the subtracted actuator field ⊕
        (gain ⊕ ring-model) error of the capsule's predicted dipole field, using
        |B_dipole|² = (μ0/4π)² (|m|² + 3 (m·r̂)²) / r⁶."""
        g2 = self.gain_rel_sigma**2
        var = self.noise_T**2
        if b_act is not None:
            var = var + g2 * np.einsum("ij,ij->i", b_act, b_act)
        if p_pred is not None:
            r = s - p_pred
            inv_r2 = 1.0 / np.einsum("ij,ij->i", r, r)
            mr = r @ m_pred
            cl = 0.12 * self.ring_length_m**2  # ring_model_rel_error = cl / r²
            b2 = (_K * _K) * inv_r2 * inv_r2 * inv_r2 * (m_pred @ m_pred + 3.0 * mr * mr * inv_r2)
            var = var + (g2 + cl * cl * inv_r2 * inv_r2) * b2
        if np.ndim(var) == 0:
            return np.full(len(s), math.sqrt(var))
        return np.sqrt(var)

    def _problem(self, s, b, sigma, b_act) -> Problem:
        return Problem(
            s=s,
            b=b,
            sigma=sigma,
            b_act=b_act if (b_act is not None and self.estimate_actuator_scale) else None,
            uniform=self.uniform,
            m0=self.m0,
            moment="free" if self.estimate_moment else "fixed",
            m_prior_rel=self.moment_prior_rel,
            act_prior_rel=self.actuator_scale_prior,
        )

    def _quality(self, sol: Solution, pr: Problem, n_used: int) -> _Fit:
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
        elif not (0.5 * self.m0 < nm < 2.0 * self.m0):
            reason = "moment implausible"
        elif dmin < 0.005:
            reason = "at a sensor"
        return _Fit(sol, pr, reason == "", pos_std, dir_std, chi2_red, reason)

    def _global_search(self, pr: Problem):
        costs, moms = linear_moment_scan(pr, self._grid)
        order = np.argsort(costs)
        picked: list[int] = []
        h = 0.05
        for i in order:
            if all(np.sum((self._grid[i] - self._grid[j]) ** 2) > h * h for j in picked):
                picked.append(int(i))
            if len(picked) >= 5:
                break
        best = None
        for i in picked:
            m0 = moms[i]
            nm = np.sqrt(m0 @ m0)
            if not nm > 0:
                continue
            m0 = m0 * (self.m0 / nm)
            sol = solve(pr, self._grid[i], m0, None, max_iter=40)
            if best is None or sol.cost < best.cost:
                best = sol
        return best

    # ------------------------------------------------------------------
    def update(
        self, frame: MagFrame, actuator_position=None, actuator_moment=None
    ) -> CapsuleEstimate:
        """Localize the capsule in one frame; the actuator's field is removed if given."""
        s, b, b_act, n_used = self._frame_data(frame, actuator_position, actuator_moment)
        info: dict = {"n_used": n_used, "reinit": False}
        fit = None
        if n_used >= 8:
            if self._p is None and self._hint is not None:
                self._start_at_hint(s, b, b_act, self._hint)
            if self._p is not None and self._m is not None:
                fit = self._track(s, b, b_act, n_used, self._p, self._m)
            if (fit is None or not fit.ok) and (
                frame.t - self._last_reinit_t >= self.reinit_interval_s - 1e-12
            ):
                self._last_reinit_t = frame.t
                info["reinit"] = True
                fit = self._reinitialize(s, b, b_act, n_used, fit)
        if fit is None:
            self.last_problem = None
            self._p = None
            nan3 = np.full(3, np.nan)
            info.update(reason="no fit")
            return CapsuleEstimate(frame.t, nan3, nan3, None, np.nan, np.nan, np.inf, False, info)
        self._keep_track(fit, info["reinit"])
        self.last_problem = fit.pr
        return self._estimate(frame.t, fit, info)

    def _frame_data(self, frame: MagFrame, actuator_position, actuator_moment):
        """(s (n, 3) m, b (n, 3) T, b_act (n, 3) T or None, n_used) over the usable sensors:
        the calibrated field minus the actuator's (when its pose is given)."""
        raw = frame.readings
        if raw.shape != self.s.shape:
            raise ValueError(
                f"frame.readings must have shape {self.s.shape}, got {raw.shape}"
            )
        b_all = self.field(raw)
        use = frame.valid & np.isfinite(b_all).all(axis=1)
        b_act_all = None
        if actuator_position is not None and actuator_moment is not None:
            b_act_all = self.actuator_field(actuator_position, actuator_moment)
            b_all -= b_act_all
        n_used = int(use.sum())
        if n_used == len(use):
            return self.s, b_all, b_act_all, n_used
        b_act = b_act_all[use] if b_act_all is not None else None
        return self.s[use], b_all[use], b_act, n_used

    def _start_at_hint(self, s, b, b_act, hint: np.ndarray) -> None:
        """Take the :meth:`seed` position ``hint`` as the track, the moment solved linearly
        there."""
        sig = self._sigma(s, b_act, None, None)
        _, mh = linear_moment_scan(self._problem(s, b, sig, b_act), hint[None])
        if np.all(np.isfinite(mh)) and np.any(mh[0] != 0):
            self._p, self._m = hint, mh[0] * (self.m0 / np.linalg.norm(mh[0]))
        self._hint = None

    def _track(self, s, b, b_act, n_used: int, p: np.ndarray, m: np.ndarray) -> _Fit:
        """The fit warm-started from the last track (position ``p``, moment ``m``)."""
        sig = self._sigma(s, b_act, p, m)
        pr = self._problem(s, b, sig, b_act)
        lin0 = self._lin if self._lin is not None and len(self._lin) == pr.n_lin else None
        m_start = self._predict_moment(m)
        self.last_start = (p.copy(), m_start.copy())
        sol = solve(pr, p, m_start, lin0, max_iter=15, tol_sigma=self.step_tol_sigma)
        return self._quality(sol, pr, n_used)

    def _reinitialize(self, s, b, b_act, n_used: int, fit: _Fit | None) -> _Fit | None:
        """Global search, re-weighted with the found capsule's field and polished; it
        replaces ``fit`` if there was none, if it is ok, or if its χ² is lower."""
        sig = self._sigma(s, b_act, None, None)
        cand = self._global_search(self._problem(s, b, sig, b_act))
        if cand is None:
            return fit
        sig = self._sigma(s, b_act, cand.p, cand.m)
        pr = self._problem(s, b, sig, b_act)
        cand = solve(pr, cand.p, cand.m, cand.lin, max_iter=20)
        q = self._quality(cand, pr, n_used)
        if fit is None or q.ok or cand.chi2 < fit.sol.chi2:
            self.last_start = (cand.p.copy(), cand.m.copy())
            return q
        return fit

    def _keep_track(self, fit: _Fit, reinit: bool) -> None:
        """Warm start for the next frame: an ok fit becomes the track; a failed tracking fit
        keeps the last good track; a failed search drops it (search again when allowed)."""
        if fit.ok:
            self._m_prev = None if reinit else self._m
            self._p, self._m, self._lin = fit.sol.p.copy(), fit.sol.m.copy(), fit.sol.lin.copy()
        elif reinit:
            self._p = None
            self._m_prev = None

    def _estimate(self, t: float, fit: _Fit, info: dict) -> CapsuleEstimate:
        """The frame's :class:`CapsuleEstimate`, with the axis from the recent history."""
        sol, pr, ok, pos_std, dir_std, chi2_red, reason = fit
        m_norm = float(np.sqrt(sol.m @ sol.m))
        m_dir = sol.m / m_norm
        if ok:
            self._axis.push(t, sol.p.copy(), m_dir)
        self._n_axis += 1
        ax = None
        if self._n_axis % self.axis_every:
            ax = self._axis.cached(m_dir)
        if ax is None:
            ax = self._axis.estimate(m_dir)
        info.update(
            iterations=sol.iterations,
            chi2_red=chi2_red,
            moment_dir_std_rad=dir_std,
            axis_std_rad=ax.std_rad,
            axis_source=ax.source,
            speed_m_s=ax.speed_m_s,
            reason=reason,
        )
        if self.uniform:
            info["uniform_field_T"] = sol.lin[0:3].copy()
        if pr.b_act is not None:
            info["actuator_scale_error"] = float(sol.lin[-1])
        return CapsuleEstimate(
            t=t,
            position=sol.p.copy(),
            moment_dir=m_dir,
            axis=ax.axis,
            moment=m_norm,
            residual_rms_T=sol.residual_rms_T,
            position_std_m=pos_std,
            ok=bool(ok),
            info=info,
        )
