"""Frame-by-frame 6-D capsule localization: preprocessing, dipole fit, self-calibration,
tracking, quality, axis.

Pipeline of :meth:`Localizer.update` (one call per 10 ms frame):

1. raw → field: ``B = Ĝ⁻¹ G_bench⁻¹ (raw − background)`` (or ``raw − offset`` without a
   background capture, and then a uniform offset field is estimated), Ĝ the session's
   self-calibrated gain matrices (:mod:`core.localization.selfcal`;
   :mod:`core.localization.inputs`);
2. the actuator's field, exact for a sphere, is computed from its pose and moment
   and subtracted; invalid (saturated, dead) sensors are dropped;
3. per-sensor σ (:mod:`core.localization.weights`): noise ⊕ the gains' remaining error
   on the subtracted actuator field ⊕ (gain ⊕ ring-vs-dipole model) error of the
   capsule's predicted field — sensors next to the actuator are thereby down-weighted,
   less and less as Ĝ converges;
4. LM fit, warm-started from the last frame: while the gains are being learnt,
   position + moment vector + actuator-moment scale (+ uniform field); once they have
   converged, the session's moment magnitude is fixed and the actuator scale dropped
   (the gains absorbed it): the efficient 5-D known-moment fit. A global
   re-initialization (grid scan with the moment solved linearly per candidate, then LM
   on the best few) when the capsule is first found or the fit is lost;
5. self-calibration: the frame's fitted capsule field plus the actuator's is what each
   sensor should have read; Ĝ is re-solved every few frames;
6. tracking: a constant-velocity Kalman filter over the fits, with each fit's covariance
   (:mod:`core.localization.tracker`): ``position`` and ``position_std_m`` are the
   track's (the fit's are in ``info``);
7. quality (:mod:`core.localization.quality`): residual RMS, reduced χ², position/direction
   σ from the Jacobian, ``ok``;
8. axis ω̂_c from the recent history (:mod:`core.localization.axis`): unsigned from the
   moment's sweep plane, its sign from real progress (or the seed).
"""

from __future__ import annotations

import math

import numpy as np

from core import compiled
from core.localization.axis import AxisEstimator
from core.localization.inputs import SensorInputs
from core.localization.model import Problem, linear_moment_scan, solve
from core.localization.offload import Offload
from core.localization.quality import Fit, FitGate
from core.localization.search import InlineSearch
from core.localization.selfcal import SelfCalibration
from core.localization.tracker import ACCEL_PSD, ConstantVelocityTracker
from core.localization.weights import SensorSigma
from core.localization.weights import ring_model_rel_error as ring_model_rel_error  # moved
from core.magnetics import CAPSULE_N38SH_RING, dipole_field_at
from core.types import CapsuleEstimate, MagFrame, SensorCalibration

#: Default sensor noise, RMS per axis (T). *Estimate*: the AK8963 datasheet gives no
#: noise figure; PHYSICS.md quotes 0.3–1 µT at 100 Hz; we take 0.6 µT (≈ 4 LSB).
DEFAULT_NOISE_T = 0.6e-6
#: without a background capture, the self-calibration learns each sensor's constant too:
#: its prior 1-σ (T), the offsets' ±300 µT (PS-MPU-9250A-01 §3.3) plus the Earth field
OFFSET_PRIOR_T = 500e-6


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


class Localizer:
    """Stateful 6-D localizer for one capsule magnet over an array of 3-axis sensors.

    Parameters (SI)
    ----------
    sensor_positions : (N, 3) m
    calibration      : per-sensor offset/gain (a bench calibration); identity if None
    background       : (N, 3) T raw readings with no magnet present (Earth + offsets);
                       if None, a uniform offset field is estimated each frame
    capsule_moment   : nominal capsule moment magnitude (A·m²)
    actuator_moment  : if given, the magnitude (A·m²) used for the actuator moment
                       passed to :meth:`update` (its direction is kept)
    estimate_moment  : fit |m| too (6-D + nuisance) until the session's magnitude is
                       known, instead of the nominal magnitude throughout (5-D)
    noise_T          : sensor noise RMS per axis (T)
    history_s        : window of the axis estimate (s)
    gain_rel_sigma   : relative error of a computed field at a sensor (gain,
                       misalignment) before this session's self-calibration: 1 % per the
                       sensors' pre-calibration spread; the self-calibration's prior
    estimate_actuator_scale : fit a scale error of the actuator moment (prior
                       ``actuator_scale_prior``, 1-σ relative) until the gains absorb it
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
    self_calibrate   : learn the gains in the session (:mod:`.selfcal`; needs the
                       actuator's pose, and ``gain_rel_sigma`` > 0)
    self_calibration : a :class:`SelfCalibration` to continue (e.g. loaded from the
                       array's file); default: a new one with the prior above
    session_moment   : once the gains have converged, fix |m| at the session's estimate
                       and drop the actuator scale (the efficient 5-D fit)
    calibration_min_s, calibration_converged_rel : that happens no earlier than this
                       long (s) after the first self-calibrated frame, and when the
                       joint window knows |m| to this (relative 1-σ)
    track            : report the constant-velocity tracker's position (else the fit's)
    tracker_accel_psd: the tracker's acceleration noise density (m²/s³)
    search           : where the global searches run (:mod:`.search`); default an
                       :class:`~core.localization.search.InlineSearch` adopted in the
                       frame that asked for it. A live session gives a
                       :class:`~core.localization.search.ProcessSearch` (off the tick)
    estimate_actuator: estimate the actuator's model in the session's self-calibration
                       (:mod:`.selfcal`): its moment scale and its centre's offset (world
                       axes) from where the given poses put it; the actuator's field
                       removed from each frame is then the corrected one
    selfcal_solver   : where the self-calibration's window solves run (:mod:`.offload`,
                       :func:`~core.localization.selfcal.window_solve`); default inline,
                       adopted in the frame that asked
    path_sigma_m     : the self-calibration's 1-σ (m) of the capsule's path off each
                       window's straight line, horizontally (vertically
                       ``selfcal.PATH_SIGMA_Z_M``); 0 (default): the strict line, right for
                       a capsule that moves smoothly; the closed loop, whose capsule the
                       actuator drives in step with its turn, gives
                       ``selfcal.PATH_SIGMA_M`` (:func:`hardware.system.make_localizer`)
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
        self_calibrate: bool = True,
        self_calibration: SelfCalibration | None = None,
        session_moment: bool = True,
        calibration_min_s: float = 1.0,
        calibration_converged_rel: float = 0.003,
        track: bool = True,
        tracker_accel_psd: float = ACCEL_PSD,
        search: Offload | None = None,
        selfcal_solver: Offload | None = None,
        estimate_actuator: bool = True,
        path_sigma_m: float = 0.0,
    ):
        self.s = _check_positions(sensor_positions)
        self._inputs = SensorInputs(self.s, calibration, background)
        for name, v in (("capsule_moment", capsule_moment), ("noise_T", noise_T)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if actuator_moment is not None and not (actuator_moment > 0):
            raise ValueError(f"actuator_moment must be > 0 A·m², got {actuator_moment}")
        if int(axis_every) < 1:
            raise ValueError(f"axis_every must be >= 1 frame, got {axis_every}")
        self.m0 = float(capsule_moment)
        self.actuator_moment = actuator_moment
        self.estimate_moment = bool(estimate_moment)
        #: the per-sensor error model (noise_T, gain_rel_sigma, ring_length_m)
        self.sigma_model = SensorSigma(noise_T, gain_rel_sigma, ring_length_m)
        self.estimate_actuator_scale = bool(estimate_actuator_scale)
        self.actuator_scale_prior = actuator_scale_prior
        self.moment_prior_rel = moment_prior_rel
        self.uniform = (background is None) if estimate_uniform is None else bool(estimate_uniform)
        #: the ``ok`` gates (max_position_std_m, max_chi2_red)
        self.gate = FitGate(self.s, self.m0, max_position_std_m, max_chi2_red)
        #: only fits this consistent teach the self-calibration (*estimate*: a fit the
        #: model explains to its noise has χ²_red ≈ 1; an ``ok`` one may reach 25)
        self.learn_max_chi2_red = 4.0
        self.reinit_interval_s = float(reinit_interval_s)
        self.step_tol_sigma = float(step_tol_sigma)
        self.axis_every = int(axis_every)
        self.session_moment = bool(session_moment)
        self.estimate_actuator = bool(estimate_actuator)
        if not (math.isfinite(path_sigma_m) and path_sigma_m >= 0):
            raise ValueError(f"path_sigma_m must be finite and >= 0 m, got {path_sigma_m}")
        self.path_sigma_m = float(path_sigma_m)
        self._act_nominal: tuple | None = None  # this frame's (position, moment, frame)
        self._offset_world = np.zeros(3)  # the offset (m) in bed axes at the last frame
        self.calibration_min_s = float(calibration_min_s)
        self.calibration_converged_rel = float(calibration_converged_rel)
        self._grid = init_grid(self.s, init_candidates)
        #: where the global searches run; ``search.stats()`` their times
        self.search: Offload = InlineSearch(0) if search is None else search
        self._frames = 0  # frames seen (the search worker's clock)
        self._axis = AxisEstimator(history_s)
        self._tracker = ConstantVelocityTracker(tracker_accel_psd) if track else None
        self.self_calibration = self._init_self_calibration(self_calibrate, self_calibration)
        #: where ``self_calibration`` was loaded from (its caller says: a path), or None
        self.self_calibration_source: object | None = None
        if self.self_calibration is not None and selfcal_solver is not None:
            self.self_calibration.use_solver(selfcal_solver)
        self.reset_session()
        compiled.warm_up()  # the frame fit compiled or loaded now, not in a tick

    def _init_self_calibration(self, enabled: bool, given: SelfCalibration | None):
        if not enabled or self.gain_rel_sigma <= 0:
            return None
        n = len(self.s)
        if given is not None:
            if given.n != n:
                raise ValueError(f"self_calibration is for {given.n} sensors, not {n}")
            return given
        # without a background capture the constant (Earth field + offset) is learnt too
        mp = None if not self.moment_prior_rel else (self.m0, self.moment_prior_rel * self.m0)
        return SelfCalibration(self.s, prior_gain_sigma=self.gain_rel_sigma,
                               offset_sigma_T=(0.0 if self._inputs.background is not None
                                               else OFFSET_PRIOR_T),
                               moment_prior=mp, estimate_actuator=self.estimate_actuator,
                               path_sigma_m=self.path_sigma_m)

    # ------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the track (next frame runs the global search), the tracker and the axis
        history; the session's calibration (gains, moment magnitude) stays."""
        self._p: np.ndarray | None = None
        self._m: np.ndarray | None = None
        self._lin: np.ndarray | None = None
        self._m_prev: np.ndarray | None = None
        self._hint: np.ndarray | None = None
        self._last_reinit_t = -np.inf
        self.search.cancel()
        #: the fitting problem and start of the last frame (for benchmarks/diagnostics)
        self.last_problem: Problem | None = None
        self.last_start: tuple[np.ndarray, np.ndarray] | None = None
        self._axis.reset()
        self._n_axis = -1
        if self._tracker is not None:
            self._tracker.reset()
        if self.self_calibration is not None:
            self.self_calibration.restart()

    def reset_session(self) -> None:
        """:meth:`reset`, and forget the session's gains and moment magnitude too."""
        if self.self_calibration is not None:
            self.self_calibration.reset()
        #: the session's moment magnitude (A·m²) once fixed, else None
        self.session_moment_Am2: float | None = None
        self._cal_t0: float | None = None
        self._sc_rel = math.inf
        self.reset()

    @property
    def calibrated(self) -> bool:
        """The session's gains have converged and its moment magnitude is fixed."""
        return self.session_moment_Am2 is not None

    @property
    def max_position_std_m(self) -> float:
        """The ``ok`` gate on the position σ (m)."""
        return self.gate.max_position_std_m

    @property
    def max_chi2_red(self) -> float:
        """The ``ok`` gate on the reduced χ²."""
        return self.gate.max_chi2_red

    @property
    def noise_T(self) -> float:
        """Sensor noise RMS per axis (T)."""
        return self.sigma_model.noise_T

    @property
    def gain_rel_sigma(self) -> float:
        """Relative gain error before the session's self-calibration (its prior)."""
        return self.sigma_model.gain_rel_sigma

    @property
    def ring_length_m(self) -> float:
        """Capsule magnet length of the ring-model error term (m)."""
        return self.sigma_model.ring_length_m

    def offload_stats(self) -> dict:
        """The work off the tick (:mod:`.offload`): ``search`` and, with a
        self-calibration, ``selfcal`` — each its worker's ``stats()``."""
        out = {"search": self.search.stats()}
        if self.self_calibration is not None:
            out["selfcal"] = self.self_calibration.solver.stats()
        return out

    def seed(self, position) -> None:
        """Start the next fit near ``position`` (3,) m instead of a global search (the
        moment is solved linearly there). If that fit is not ``ok``, the search runs."""
        p = np.asarray(position, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"position must be a finite (3,) vector in m, got {position!r}")
        self.reset()
        self._hint = p

    def seed_heading(self, direction) -> None:
        """The axis's sign until real progress decides it: a direction (3,) (the operator's
        initial heading, the tube's entry direction), or None."""
        self._axis.seed(direction)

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
        return self._inputs.corrected(self._inputs.reading(readings), self.self_calibration)

    def actuator_field(self, actuator_position, actuator_moment,
                       actuator_rotation=None) -> np.ndarray:
        """(N, 3) T: the actuator sphere's (exact dipole) field at the sensors, at the
        session's estimate of its moment scale and centre (:meth:`actuator_model`; the
        offset in the axes of ``actuator_rotation`` (3, 3), world if None)."""
        pa, ma = self._nominal_actuator(actuator_position, actuator_moment)
        sc = self.self_calibration
        if sc is not None and sc.estimate_actuator:
            off = sc.actuator_offset
            if actuator_rotation is not None:
                off = actuator_rotation @ off
            self._offset_world = off
            return dipole_field_at(self.s - (pa + off), ma * sc.actuator_scale)
        return dipole_field_at(self.s - pa, ma)

    def _nominal_actuator(self, actuator_position, actuator_moment):
        """(position (3,) m, moment (3,) A·m²) as given (``actuator_moment``'s magnitude)."""
        pa = np.asarray(actuator_position, dtype=float).reshape(3)
        ma = np.asarray(actuator_moment, dtype=float).reshape(3)
        if self.actuator_moment is not None:
            nm = math.sqrt(ma @ ma)
            if nm > 0:
                ma = ma * (self.actuator_moment / nm)
        return pa, ma

    def actuator_model(self) -> dict | None:
        """The session's actuator model, or None when it is not estimated (no
        self-calibration, or ``estimate_actuator`` off): ``moment_scale`` (its true moment
        over the given one), ``offset_m`` (3,) (its centre relative to the given positions,
        world axes), their 1-σ ``moment_scale_std``, ``offset_std_m`` (3,), and
        ``settled_frames`` (the frames it is learnt from); with a mounting frame given to
        :meth:`update`, ``offset_m`` is in bed axes at the last frame and ``mount_offset_m``
        (3,) in the mounting frame (as are the 1-σ then)."""
        sc = self.self_calibration
        if sc is None or not sc.estimate_actuator:
            return None
        s_std, off_std = sc.actuator_std
        rot = None if self._act_nominal is None else self._act_nominal[2]
        out = {"moment_scale": sc.actuator_scale, "moment_scale_std": s_std,
               "offset_m": sc.actuator_offset if rot is None else rot @ sc.actuator_offset,
               "offset_std_m": off_std, "settled_frames": sc.settled_frames}
        if rot is not None:
            out["mount_offset_m"] = sc.actuator_offset
        return out

    def _sigma(self, s, b_act, p_pred, m_pred, use=None) -> np.ndarray:
        """Per-sensor 1-σ (T) (:class:`~core.localization.weights.SensorSigma`), with the
        session's gain errors; keeps their relative error on the actuator field."""
        sig, rel = self.sigma_model.sigma(s, b_act, p_pred, m_pred, self.self_calibration, use)
        if rel is not None:
            self._sc_rel = rel
        return sig

    def _moment_model(self) -> tuple[str, float, bool]:
        """(moment parameterization, |m| nominal or fixed (A·m²), fit the actuator scale)."""
        if self.session_moment_Am2 is not None:
            return "fixed", self.session_moment_Am2, False
        return ("free" if self.estimate_moment else "fixed"), self.m0, self.estimate_actuator_scale

    def _problem(self, s, b, sigma, b_act) -> Problem:
        moment, m0, act = self._moment_model()
        return Problem(
            s=s,
            b=b,
            sigma=sigma,
            b_act=b_act if (b_act is not None and act) else None,
            uniform=self.uniform,
            m0=m0,
            moment=moment,
            m_prior_rel=self.moment_prior_rel,
            act_prior_rel=self.actuator_scale_prior,
        )

    # ------------------------------------------------------------------
    def update(
        self, frame: MagFrame, actuator_position=None, actuator_moment=None,
        actuator_rotation=None,
    ) -> CapsuleEstimate:
        """Localize the capsule in one frame; the actuator's field is removed if given.
        ``actuator_rotation`` (3, 3): the magnet's mounting frame in bed axes
        (:func:`core.actuation.magnet_frame`), in which the session estimates its centre's
        offset; None: world axes (the offset then assumed fixed in the bed)."""
        b_act_all = None
        self._act_nominal = None
        if actuator_position is not None and actuator_moment is not None:
            rot = None if actuator_rotation is None else np.asarray(actuator_rotation, float)
            self._act_nominal = (actuator_position, actuator_moment, rot)
            b_act_all = self.actuator_field(actuator_position, actuator_moment, rot)
        s, b, b_act, n_used, use, y = self._inputs.frame_data(frame, b_act_all,
                                                              self.self_calibration)
        info: dict = {"n_used": n_used, "reinit": False}
        self._frames += 1
        fit = None
        if n_used >= 8:
            if self._p is None and self._hint is not None:
                self._start_at_hint(s, b, b_act, use, self._hint)
            if self._p is not None and self._m is not None:
                fit = self._track(s, b, b_act, use, n_used, self._p, self._m)
            if (fit is None or not fit.ok) and not self.search.pending and (
                frame.t - self._last_reinit_t >= self.reinit_interval_s - 1e-12
            ):
                sig = self._sigma(s, b_act, None, None, use)
                if self.search.submit(self._frames, self._problem(s, b, sig, b_act),
                                      self._grid):
                    self._last_reinit_t = frame.t
            found = self.search.poll(self._frames)
            if found is not None:
                info["reinit"] = True
                info["search_ms"] = found.compute_ms
                info["search_waited_frames"] = found.waited_frames
                fit = self._adopt(found.solution, s, b, b_act, use, n_used, fit)
        if fit is None:
            self.last_problem = None
            self._p = None
            if self._tracker is not None:
                self._tracker.predict(frame.t)
            nan3 = np.full(3, np.nan)
            info.update(reason="searching" if self.search.pending else "no fit")
            return CapsuleEstimate(frame.t, nan3, nan3, None, np.nan, np.nan, np.inf, False, info)
        self._keep_track(fit, info["reinit"])
        self.last_problem = fit.pr
        ma_dir = None
        if actuator_moment is not None:
            ma = np.asarray(actuator_moment, dtype=float).reshape(3)
            nma = math.sqrt(ma @ ma)
            ma_dir = ma / nma if nma > 0 else None
        if fit.ok:
            m_dir = fit.sol.m / math.sqrt(fit.sol.m @ fit.sol.m)
            self._axis.push(frame.t, fit.sol.p.copy(), m_dir, ma_dir,
                            None if actuator_position is None else
                            np.asarray(actuator_position, dtype=float))
            if b_act is not None and fit.chi2_red <= self.learn_max_chi2_red:
                self._learn(fit, s, b_act, y, use, frame.t)
        return self._estimate(frame.t, fit, info)

    def _start_at_hint(self, s, b, b_act, use, hint: np.ndarray) -> None:
        """Take the :meth:`seed` position ``hint`` as the track, the moment solved linearly
        there."""
        sig = self._sigma(s, b_act, None, None, use)
        pr = self._problem(s, b, sig, b_act)
        _, mh = linear_moment_scan(pr, hint[None])
        if np.all(np.isfinite(mh)) and np.any(mh[0] != 0):
            self._p, self._m = hint, mh[0] * (pr.m0 / np.linalg.norm(mh[0]))
        self._hint = None

    def _track(self, s, b, b_act, use, n_used: int, p: np.ndarray, m: np.ndarray) -> Fit:
        """The fit warm-started from the last track (position ``p``, moment ``m``)."""
        sig = self._sigma(s, b_act, p, m, use)
        pr = self._problem(s, b, sig, b_act)
        lin0 = self._lin if self._lin is not None and len(self._lin) == pr.n_lin else None
        m_start = self._predict_moment(m)
        self.last_start = (p.copy(), m_start.copy())
        sol = solve(pr, p, m_start, lin0, max_iter=15, tol_sigma=self.step_tol_sigma)
        return self.gate.judge(sol, pr, n_used)

    def _adopt(self, cand, s, b, b_act, use, n_used: int, fit: Fit | None) -> Fit | None:
        """A global search's solution ``cand`` (:mod:`.search`), re-weighted with its
        capsule's field and polished on this frame; it replaces ``fit`` if there was none,
        if it is ok, or if its χ² is lower."""
        if cand is None:
            return fit
        sig = self._sigma(s, b_act, cand.p, cand.m, use)
        pr = self._problem(s, b, sig, b_act)
        lin0 = cand.lin if len(cand.lin) == pr.n_lin else None  # (the model may have changed)
        cand = solve(pr, cand.p, cand.m, lin0, max_iter=20)
        q = self.gate.judge(cand, pr, n_used)
        if fit is None or q.ok or cand.chi2 < fit.sol.chi2:
            self.last_start = (cand.p.copy(), cand.m.copy())
            return q
        return fit

    def _keep_track(self, fit: Fit, reinit: bool) -> None:
        """Warm start for the next frame: an ok fit becomes the track; a failed tracking fit
        keeps the last good track; a failed search drops it (search again when allowed)."""
        if fit.ok:
            self._m_prev = None if reinit else self._m
            self._p, self._m, self._lin = fit.sol.p.copy(), fit.sol.m.copy(), fit.sol.lin.copy()
        elif reinit:
            self._p = None
            self._m_prev = None

    # ------------------------------------------------------------------ the session
    def _learn(self, fit: Fit, s, b_act, y, use, t: float) -> None:
        """Self-calibration (:mod:`.selfcal`): this frame's readings, actuator field and fit
        join the joint window; then, once converged, the session's moment magnitude."""
        sc = self.self_calibration
        if sc is None:
            return
        if not sc.wants():
            sc.skip()
            return
        sol = fit.sol
        sig = self.sigma_model.learning_sigma(s, sol.p, sol.m)
        basis = None
        if sc.estimate_actuator and self._act_nominal is not None:
            pa, ma = self._nominal_actuator(*self._act_nominal[:2])
            basis = sc.actuator_linearization(s, pa, ma, self._act_nominal[2])
        if not sc.add_frame(t, y, b_act, sig, sol.p, sol.m, use, act_basis=basis):
            return
        if not (self.estimate_moment and self.session_moment):
            return
        if self._cal_t0 is None:
            self._cal_t0 = t
        m_win = sc.window_moment
        if m_win is not None and (self.session_moment_Am2 is not None or (
                t - self._cal_t0 >= self.calibration_min_s
                and sc.moment_std <= self.calibration_converged_rel * m_win)):
            # fixed from now on, at the joint window's estimate (refined at every iteration)
            self.session_moment_Am2 = m_win

    def _estimate(self, t: float, fit: Fit, info: dict) -> CapsuleEstimate:
        """The frame's :class:`CapsuleEstimate`: the track's position, the fit's moment,
        the axis from the recent history."""
        sol, pr, ok, pos_std, dir_std, chi2_red, reason = fit
        m_norm = float(np.sqrt(sol.m @ sol.m))
        m_dir = sol.m / m_norm
        pos, std = sol.p.copy(), pos_std
        tr = self._tracker
        cov = fit.position_cov()
        if tr is not None:
            if ok:
                # (the tracker restarts itself at the fit rather than run away)
                info["track_gated"] = not tr.update(t, sol.p, cov)
                pos, std, cov = tr.p.copy(), tr.position_std, tr.position_cov
                info["track_velocity_m_s"] = tr.v.copy()
            else:
                tr.predict(t)
        info["position_cov_m2"] = cov  # of `position` (the track's, else the fit's)
        self._n_axis += 1
        ax = None
        if self._n_axis % self.axis_every:
            ax = self._axis.cached(m_dir)
        if ax is None:
            sc = self.self_calibration
            # while the gains are being learnt, the fits move with them: no real progress
            progress_ok = sc is None or sc.solves == 0 or self.calibrated
            ax = self._axis.estimate(m_dir, std if tr is not None else 0.0, progress_ok)
            info["axis_refused"] = self._axis.normal_refused
            info["axis_diagnostics"] = dict(self._axis.diagnostics)
        info.update(
            iterations=sol.iterations,
            chi2_red=chi2_red,
            moment_dir_std_rad=dir_std,
            axis_std_rad=ax.std_rad,
            axis_source=ax.source,
            axis_sign=ax.sign,
            speed_m_s=ax.speed_m_s,
            reason=reason,
            fit_position=sol.p.copy(),
            fit_position_std_m=pos_std,
            calibrated=self.session_moment_Am2 is not None,
            selfcal_rel_std=self._sc_rel,
        )
        sc = self.self_calibration
        if sc is not None and sc.estimate_actuator:
            # (positions from another epoch of the actuator's model are not comparable)
            info["model_epoch"] = sc.model_epoch
            if sc.settled_frames:
                info["actuator_moment_scale"] = sc.actuator_scale
                info["actuator_offset_m"] = self._offset_world.copy()
        if self.uniform:
            info["uniform_field_T"] = sol.lin[0:3].copy()
        if pr.b_act is not None:
            info["actuator_scale_error"] = float(sol.lin[-1])
        return CapsuleEstimate(
            t=t,
            position=pos,
            moment_dir=m_dir,
            axis=ax.axis,
            moment=m_norm,
            residual_rms_T=sol.residual_rms_T,
            position_std_m=std,
            ok=bool(ok),
            info=info,
        )
