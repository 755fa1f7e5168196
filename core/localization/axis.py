"""The capsule's axis ω̂_c (its 6th DoF and moving direction) from a short history.

A diametrically magnetized ring's moment is ⟂ its axis, so one frame gives the
axis only up to a rotation about m̂_c. The recent past gives the rest (after IMOT,
Xu et al. 2020, as cited by the RRMA paper, Sec. III-C), in two separate parts:

* **the unsigned axis** — while the capsule rotates (CRMA, RRMA, the acquisition's
  calibration manoeuvre), m̂_c sweeps the plane ⟂ ω̂_c: the normal is the eigenvector
  of the smallest eigenvalue of the scatter Σ m̂ m̂ᵀ over the window. Usable when the
  in-plane spread (second eigenvalue) shows a sweep of more than ~±20°; its variance
  ≈ λ₃ / (K_eff λ₂). Without rotation (DMA) the axis is the direction of real
  progress (below), and unobservable while the capsule does not move.
* **its sign, from real progress only** — the slope of a least-squares line through
  the window's positions, fitted *together with* the actuator's moment direction as
  regressors: a position error (or a real wobble) that is periodic with the actuator
  is absorbed by those and never counts as motion. The motion is real when the slope
  is beyond ``progress_sigma`` of its standard error *and* the displacement over the
  window beyond ``min_progress_m`` and ``progress_sigma`` × √2 × the tracker's position
  σ, in two estimates in a row, and while the positions are comparable (not while the
  self-calibration is still changing the gains: that moves the fits too); and the
  displacement must also pass ``actuator_bias_ratio`` × how far the actuator's position
  relative to the capsule moved within the window — the approach, the step to the
  operating point, a new (α, d) — since an error in the actuator's model biases the fit
  by an amount that follows that relative pose (on colon155 under DMA the descent moved
  the estimate 0.8 mm sideways while the capsule moved 0.3 mm, and that "progress"
  turned the heading 37° away from the tube; a capsule the magnet lags behind moves
  the relative pose by as much as it moves itself, and still counts). Until then
  the sign is the seed's (:meth:`AxisEstimator.seed`: the operator's initial heading,
  the tube's entry direction) or, without one, arbitrary; the first real progress sets
  it, and from then on it is continuous: the axis never flips.

The result is made ⟂ m̂_c. ``AxisResult.sign`` says where the sign came from
(``"progress"``, ``"seed"``, ``"arbitrary"``), ``source`` where the direction did
(``"normal"``, ``"trajectory"``, ``"held"``: the last one kept, ``"none"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def slerp(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """Spherical interpolation between unit vectors a (w = 0) and b (w = 1)."""
    c = float(np.clip(a @ b, -1.0, 1.0))
    om = np.arccos(c)
    if om < 1e-9:
        return a.copy()
    so = np.sin(om)
    v = (np.sin((1.0 - w) * om) * a + np.sin(w * om) * b) / so
    return v / np.sqrt(v @ v)


def sym3_smallest_eig(S: np.ndarray):
    """Eigenvalues (ascending) of a symmetric 3 × 3 matrix and the unit eigenvector of the
    smallest (closed form: trigonometric solution of the characteristic cubic; the
    vector is the largest cross product of two rows of S − λI). Vector None if S is
    (numerically) a multiple of the identity."""
    a, b, c = float(S[0, 0]), float(S[1, 1]), float(S[2, 2])
    d, e, f = float(S[0, 1]), float(S[1, 2]), float(S[0, 2])
    q = (a + b + c) / 3.0
    p1 = d * d + e * e + f * f
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * p1
    if p2 <= 1e-30:
        return (q, q, q), None
    p = math.sqrt(p2 / 6.0)
    ba, bb, bc = (a - q) / p, (b - q) / p, (c - q) / p
    bd, be, bf = d / p, e / p, f / p
    r = 0.5 * (ba * (bb * bc - be * be) - bd * (bd * bc - be * bf) + bf * (bd * be - bb * bf))
    phi = math.acos(max(-1.0, min(1.0, r))) / 3.0
    l1 = q + 2.0 * p * math.cos(phi)
    l3 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    r0 = (a - l3, d, f)
    r1 = (d, b - l3, e)
    r2 = (f, e, c - l3)
    best, bn = None, 0.0
    for x, y in ((r0, r1), (r0, r2), (r1, r2)):
        cx = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
        n2 = cx[0] * cx[0] + cx[1] * cx[1] + cx[2] * cx[2]
        if n2 > bn:
            best, bn = cx, n2
    if best is None or bn <= 0.0:
        return (l3, l2, l1), None
    inv = 1.0 / math.sqrt(bn)
    return (l3, l2, l1), np.array([best[0] * inv, best[1] * inv, best[2] * inv])


@dataclass
class AxisResult:
    axis: np.ndarray | None  # (3,) unit, or None
    std_rad: float  # 1-σ angular uncertainty (rad), inf when unknown
    source: str  # "none", "normal", "trajectory", "held"
    normal_std_rad: float
    trajectory_std_rad: float
    speed_m_s: float  # |slope| of the window's positions, periodic part removed (m/s)
    sign: str = "none"  # "progress", "seed", "arbitrary", "none"
    progress_m: float = 0.0  # displacement over the window if it is real progress, else 0


class AxisEstimator:
    """Sliding-window axis estimate from positions and moment directions.

    history_s      : window length (s)
    min_span_frac  : the window must span at least this fraction of ``history_s``
                     before an axis is reported
    min_sweep_l2   : minimum in-plane spread λ₂ of m̂ for the normal fit (≈ ±20° sweep)
    corr_frames    : frames per independent sample in the window (errors of
                     consecutive frames are correlated; *estimate*)
    floor_rad      : the sweep plane's systematic tilt, in every normal's 1-σ
                     (*estimate*: 2.5°; the moment's errors that follow the actuator's
                     phase — the sensors' misalignment out of its plane, which RRMA at a
                     fixed pose cannot observe, and the self-calibration's locked-in
                     errors — tilt the plane by a per-run median 0.9–4.1° on colon155,
                     seeds 0–19; with 0.5° the 1-σ held the true error in 29 % of ticks,
                     with 2.5° in 80 % (65 % on the held-out seeds 5151–5155))
    min_progress_m : displacement over the window below which motion is never real (m)
    progress_sigma : how many standard errors real progress needs
    actuator_bias_ratio : real progress must exceed this fraction of how far the
                     actuator's position relative to the capsule moved within the window
                     (*estimate*: 0.1; an actuator model ≈ 1.5 % and 1.5 mm off moved the
                     fit ≈ 1.3 mm over a 70 mm approach, a ratio of 0.02; 0.05 still let the
                     step to the operating point through on colon155, seed 3)
    """

    #: buffer columns: [1, t, p (3), m̂ (3), m̂_actuator (3), p_actuator − p (3), has it]
    _COLS = 15
    _X = np.array([0, 1, 8, 9, 10])  # trajectory regressors: 1, t, m̂_actuator
    _Y = np.array([2, 3, 4])

    def __init__(
        self,
        history_s: float = 1.0,
        min_span_frac: float = 0.5,
        min_sweep_l2: float = 0.03,
        corr_frames: float = 5.0,
        floor_rad: float = np.radians(2.5),
        min_progress_m: float = 0.001,
        progress_sigma: float = 3.0,
        max_flatness: float = 0.004,
        max_half_angle_rad: float = np.radians(10.0),
        max_path_rms_m: float = 0.002,
        actuator_bias_ratio: float = 0.1,
    ):
        if not history_s > 0:
            raise ValueError(f"history_s must be > 0 s, got {history_s}")
        self.history_s = float(history_s)
        self.min_span = float(min_span_frac) * self.history_s
        self.min_sweep_l2 = float(min_sweep_l2)
        self.corr_frames = float(corr_frames)
        self.floor_rad = float(floor_rad)
        self.min_progress_m = float(min_progress_m)
        self.progress_sigma = float(progress_sigma)
        self.max_flatness = float(max_flatness)
        self.max_half_angle_rad = float(max_half_angle_rad)
        self.max_path_rms_m = float(max_path_rms_m)
        if not 0 <= actuator_bias_ratio < 1:
            raise ValueError(f"actuator_bias_ratio must be in [0, 1), got {actuator_bias_ratio}")
        self.actuator_bias_ratio = float(actuator_bias_ratio)
        #: the last window's largest move (m) of the actuator relative to the capsule
        self.actuator_shift_m = 0.0
        #: why the last window gave no normal: "", "sweep", "flatness", "halves", "jerked"
        self.normal_refused = ""
        #: the last window's flatness λ₃/λ₂, path RMS (m), half-windows' angle (rad)
        self.diagnostics: dict[str, float] = {}
        self._seed: np.ndarray | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the history and the axis (the seed stays)."""
        # window in one buffer (see _COLS); rows [_a, _b) are live. All window
        # statistics come from one Gram matrix of the live rows.
        self._buf = np.zeros((256, self._COLS))
        self._a = 0
        self._b = 0
        self._last: np.ndarray | None = None
        self._last_res: AxisResult | None = None
        self._sign = "none"
        self._progress_dir: np.ndarray | None = None

    def seed(self, direction) -> None:
        """The sign to use until real progress decides it (a direction, e.g. the
        operator's initial heading; None: none)."""
        if direction is None:
            self._seed = None
            return
        d = np.asarray(direction, dtype=float).reshape(3)
        nd = math.sqrt(float(d @ d))
        if not (nd > 0 and math.isfinite(nd)):
            raise ValueError(f"seed direction must be a finite non-zero (3,) vector, got {d}")
        self._seed = d / nd
        if self._sign != "progress":
            self._last = None  # the seed decides the sign of the next estimate
            self._sign = "none"

    @property
    def sign_source(self) -> str:
        return self._sign

    def cached(self, m_dir_now: np.ndarray) -> AxisResult | None:
        """The last estimate, made ⟂ the current moment (cheap; for the frames between
        full updates). None if there is none."""
        r = self._last_res
        if r is None or r.axis is None:
            return r
        a = r.axis - (r.axis @ m_dir_now) * m_dir_now
        na = math.sqrt(a @ a)
        if na < 1e-6:
            return None
        return AxisResult(a / na, r.std_rad, r.source, r.normal_std_rad,
                          r.trajectory_std_rad, r.speed_m_s, r.sign, r.progress_m)

    def push(self, t: float, p: np.ndarray, m_dir: np.ndarray,
             actuator_dir: np.ndarray | None = None,
             actuator_position: np.ndarray | None = None) -> None:
        """Add one trusted frame (t s, position m, unit moment direction, the actuator's
        unit moment direction or None, the actuator's position (m) or None)."""
        if self._b == len(self._buf):
            live = self._buf[self._a : self._b]
            if len(live) > len(self._buf) // 2:
                self._buf = np.vstack([live, np.zeros_like(self._buf)])
            else:
                self._buf[: len(live)] = live.copy()
            self._a, self._b = 0, len(live)
        row = self._buf[self._b]
        row[0] = 1.0
        row[1] = t
        row[2:5] = p
        row[5:8] = m_dir
        row[8:11] = 0.0 if actuator_dir is None else actuator_dir
        if actuator_position is None:
            row[11:15] = 0.0
        else:
            row[11:14] = np.asarray(actuator_position, float).reshape(3) - p
            row[14] = 1.0
        self._b += 1
        ts = self._buf[self._a : self._b, 1]
        if ts[0] < t - self.history_s:
            self._a += int(np.searchsorted(ts, t - self.history_s, side="left"))

    def _normal(self, w: np.ndarray, S: np.ndarray, k: int, path_rms_m: float):
        """Normal of the moment's sweep plane from the scatter S = mean(m̂ m̂ᵀ) of the
        window ``w`` (its rows), or (None, inf) when the window does not show one plane:

        * too little sweep (λ₂ < ``min_sweep_l2``);
        * not flat (λ₃/λ₂ > ``max_flatness``: healthy sweeps ≤ 0.0015, noise ≤ 0.004): a
          sweep whose out-of-plane spread outgrows its in-plane spread swaps the
          eigenvectors and would report a normal 90° off;
        * the two half-windows' normals more than ``max_half_angle_rad`` apart;
        * the capsule jerked: its positions off the window's line (actuator-periodic part
          removed) by more than ``max_path_rms_m`` RMS.

        The 1-σ, of the axis now: √(λ₃ / (K_eff λ₂)) (the mean plane's, white scatter
        about it) ⊕ √(λ₃/λ₂) (the axis's own wobble about the mean within the window) ⊕
        half the half-windows' disagreement (systematic non-planarity, which the first
        treats as noise) ⊕ ``floor_rad``."""
        (l3, l2, _), v = sym3_smallest_eig(S)
        l3 = max(l3, 0.0)
        self.normal_refused = ""
        self.diagnostics = {"flatness": l3 / l2 if l2 > 0 else math.inf,
                            "path_rms_m": path_rms_m, "half_angle_rad": math.nan}
        if l2 < self.min_sweep_l2 or v is None:
            self.normal_refused = "sweep"
            return None, np.inf
        if l3 > self.max_flatness * l2:
            self.normal_refused = "flatness"
            return None, np.inf
        if path_rms_m > self.max_path_rms_m:
            self.normal_refused = "jerked"
            return None, np.inf
        h = k // 2
        halves: list[np.ndarray] = []
        for part in (w[:h, 5:8], w[h:, 5:8]):
            (_, hl2, _), hv = sym3_smallest_eig(part.T @ part / len(part))
            if hv is None or hl2 < 0.5 * self.min_sweep_l2:
                halves = []
                break
            halves.append(hv)
        spread = 0.0
        if halves:
            spread = math.acos(min(1.0, abs(float(halves[0] @ halves[1]))))
            self.diagnostics["half_angle_rad"] = spread
            if spread > self.max_half_angle_rad:
                self.normal_refused = "halves"
                return None, np.inf
        k_eff = max(k / self.corr_frames, 1.0)
        # the window's mean plane to √(λ₃/(K_eff λ₂)); the axis *now* anywhere in the
        # wobble about it, RMS √(λ₃/λ₂) (a capsule yawing with each reversal)
        std = math.sqrt(l3 / l2 * (1.0 / k_eff + 1.0) + (0.5 * spread) ** 2
                        + self.floor_rad**2)
        return v, std

    def _regress(self, g: np.ndarray):
        """The window's line p(t) = β0 + β1 t + β_a·m̂_a(t) (t, p centred on the newest
        frame) from its Gram matrix: (β (5, 3), (XᵀX)⁻¹ (5, 5), residual per axis (m²),
        independent samples), or None."""
        k = g[0, 0]
        X, Y = self._X, self._Y
        gxx = g[np.ix_(X, X)]
        gxx[[2, 3, 4], [2, 3, 4]] += 1e-6 * k  # the actuator terms: ridge (DMA: constant)
        gxy = g[np.ix_(X, Y)]
        try:
            ixx = np.linalg.inv(gxx)
        except np.linalg.LinAlgError:
            return None
        beta = ixx @ gxy
        ss = g[2, 2] + g[3, 3] + g[4, 4] - float(np.einsum("ij,ij->", beta, gxy))
        var_p = max(ss, 0.0) / max(k - len(X), 1) / 3.0
        return beta, ixx, var_p, max(k / self.corr_frames, 2.0)

    def _trajectory(self, g: np.ndarray, span: float, track_std_m: float):
        """Real progress from the Gram matrix g of the window: (direction or None, its
        angular σ, speed (m/s), speed σ (m/s), displacement (m) if real else 0, the
        positions' RMS off the line (m))."""
        reg = self._regress(g)
        if reg is None:
            return None, np.inf, 0.0, 0.0, 0.0, math.inf
        beta, ixx, var_p, k_eff = reg
        rms = math.sqrt(3.0 * var_p)
        v = beta[1]  # slope (m/s)
        var_v = var_p * max(ixx[1, 1], 0.0) * (g[0, 0] / k_eff)
        speed = float(np.sqrt(v @ v))
        sv = float(np.sqrt(var_v))
        disp = speed * span
        need = max(self.min_progress_m, self.progress_sigma * math.sqrt(2.0) * track_std_m,
                   self.actuator_bias_ratio * self.actuator_shift_m)
        if speed == 0.0 or speed < self.progress_sigma * sv or disp < need:
            return None, np.inf, speed, sv, 0.0, rms
        return v / speed, float(np.sqrt(2.0 * var_v) / speed), speed, sv, disp, rms

    def estimate(self, m_dir_now: np.ndarray, track_std_m: float = 0.0,
                 progress_ok: bool = True) -> AxisResult:
        """The axis for the current moment direction (unit); ``track_std_m`` (m): the
        tracker's position σ (motion below it is never real); ``progress_ok``: False while
        the positions are not comparable over the window (the gains are being learnt: a
        change of the gains moves the fits), so no motion is real."""
        self._last_res = self._estimate(m_dir_now, track_std_m, progress_ok)
        return self._last_res

    def _estimate(self, m_dir_now: np.ndarray, track_std_m: float,
                  progress_ok: bool) -> AxisResult:
        none = AxisResult(None, np.inf, "none", np.inf, np.inf, 0.0, self._sign)
        w = self._buf[self._a : self._b]
        k = len(w)
        if k < 5 or w[-1, 1] - w[0, 1] < self.min_span:
            return self._hold(none, m_dir_now)
        span = float(w[-1, 1] - w[0, 1])
        self.actuator_shift_m = self._actuator_shift(w)
        # centre t and p on the newest sample for conditioning
        shift = np.zeros(self._COLS)
        shift[1:5] = w[-1, 1:5]
        w = w - shift
        g = w.T @ w
        d, st, speed, sv, disp, rms = self._trajectory(g, span, track_std_m)
        n, sn = self._normal(w, g[5:8, 5:8] / k, k, rms)
        if not progress_ok:
            d, st, disp = None, np.inf, 0.0
        # real progress must hold for two estimates in a row, the same way
        prev, self._progress_dir = self._progress_dir, d
        if d is not None and (prev is None or float(d @ prev) < 0.5):
            d, st, disp = None, np.inf, 0.0
        if n is None and d is None:
            return self._hold(AxisResult(None, np.inf, "none", sn, st, speed, self._sign),
                              m_dir_now)
        a, std, src = (n, sn, "normal") if n is not None else (d, st, "trajectory")
        a = self._signed(a, d)
        a = a - (a @ m_dir_now) * m_dir_now
        na = np.sqrt(a @ a)
        if na < 1e-6:
            return self._hold(AxisResult(None, np.inf, "none", sn, st, speed, self._sign),
                              m_dir_now)
        a = a / na
        self._last = a
        return AxisResult(a, std, src, sn, st, speed, self._sign, disp)

    @staticmethod
    def _actuator_shift(w: np.ndarray) -> float:
        """The largest distance (m) of the actuator's position relative to the capsule in
        the window ``w`` from its newest (rows that carry one; 0 if none or one)."""
        has = w[:, 14] > 0.5
        if int(np.count_nonzero(has)) < 2:
            return 0.0
        rel = w[has, 11:14]
        d = rel - rel[-1]
        return float(math.sqrt(float(np.max(np.einsum("ij,ij->i", d, d)))))

    def _signed(self, a: np.ndarray, progress_dir: np.ndarray | None) -> np.ndarray:
        """``a`` with its sign: the first real progress decides it, then continuity with
        the last axis; before any progress, the seed's (else arbitrary)."""
        ref = None
        if progress_dir is not None and self._sign != "progress":
            ref, self._sign = progress_dir, "progress"
        elif self._last is not None:
            ref = self._last
        elif self._seed is not None:
            ref, self._sign = self._seed, "seed"
        else:
            self._sign = "arbitrary"
        if ref is not None and a @ ref < 0:
            return -a
        return a

    def _hold(self, res: AxisResult, m_dir_now: np.ndarray) -> AxisResult:
        """Keep the last known axis (made ⟂ the current moment) when no new estimate."""
        if self._last is None:
            return res
        a = self._last - (self._last @ m_dir_now) * m_dir_now
        na = np.sqrt(a @ a)
        if na < 1e-6:
            return res
        a = a / na
        self._last = a
        return AxisResult(a, np.inf, "held", res.normal_std_rad, res.trajectory_std_rad,
                          res.speed_m_s, self._sign)
