"""A causal tracker over the per-frame fits: a constant-velocity Kalman filter (SI units).

State x = (p (3) m, v (3) m/s); the capsule's acceleration is white noise of spectral
density ``accel_psd`` (m²/s³, per axis). Each frame's fit is one measurement of p with
its own covariance R (3 × 3, m², from the fit's inverse information matrix), so a
frame with few sensors or a poor fit counts for less. With R from a 0.3–1.6 mm
per-frame fit (the capsule 8–14 cm above the array) and the default density, the
filter's position time constant is ≈ 0.2 s and its steady 1-σ is ≈ ¼ of the fit's.

The covariance update is Joseph's form (positive definite to rounding), and an innovation
whose covariance is not positive definite (d² < 0) restarts the track at the fit. A
measurement whose innovation is beyond ``gate_sigma`` (Mahalanobis) is not used; after
``max_rejects`` such frames in a row the track restarts at the fit (a real jump, e.g.
after the global search). A frame costs a handful of 6 × 6 products (≈ 15 µs).

**The track never runs away.** A measurement that is not finite (a NaN fit or covariance)
is not used and counts as a rejected frame; an innovation covariance that cannot be
inverted, or a state that is not finite, restarts the track at the next finite fit; and
a track whose own 1-σ has grown past ``max_track_std_m`` (no accepted frame for long:
the capsule was not where the track predicted it) restarts at the fit. Before these
rules, one non-invertible innovation left the filter predicting for ever, its position
integrating a stale velocity (2·10⁴⁷ mm in one closed-loop run, reported under an ``ok``
fit).

**Manoeuvres.** A capsule does not always creep: it slips free of a fold, is dragged by
the magnet at tens of mm/s in a rigid phantom, stops dead. With the creeping density the
track would lag such motion by centimetres, and a controller that places the magnet
relative to the track would then pull the capsule back (measured on the phantom: 5 mm
of progress in 8 s instead of 265 mm). So the innovations are watched: their normalized
squared size (NIS, 1 per axis when the model holds) is averaged over ``nis_tau_s``; when
the average exceeds ``nis_high`` the process noise is raised (×4 per frame, at most
``max_q_scale``), when it is back under ``nis_low`` it decays (÷1.25 per frame) to the
creeping density — an adaptive (fading-memory) Kalman filter. A single outlier counts at
most the gate in the average, so it is gated without opening the filter.
"""

from __future__ import annotations

import math

import numpy as np

#: *estimate*: the capsule accelerates by ~1 mm/s per s, per axis (speeds 0–5 mm/s that
#: change over seconds; RRMA's reciprocation adds a ±0.3 mm motion at ~1 Hz that the track
#: follows with ≈ 0.2 s lag)
ACCEL_PSD = 1e-6
#: *estimate*: the most the process noise is raised during a manoeuvre (density 1e-2
#: m²/s³: a capsule that goes from rest to 30 mm/s in ≈ 0.3 s, a slip off a fold or the
#: phantom's drag, is followed within a few frames)
MAX_Q_SCALE = 1e4


class ConstantVelocityTracker:
    """Kalman filter of the capsule's position and velocity (bed frame, SI)."""

    def __init__(self, accel_psd: float = ACCEL_PSD, gate_sigma: float = 6.0,
                 max_rejects: int = 5, initial_speed_std: float = 0.005,
                 adapt: bool = True, max_q_scale: float = MAX_Q_SCALE,
                 nis_tau_s: float = 0.1, nis_high: float = 2.0, nis_low: float = 1.2,
                 max_track_std_m: float = 0.01):
        if not (accel_psd > 0 and math.isfinite(accel_psd)):
            raise ValueError(f"accel_psd must be > 0 m²/s³, got {accel_psd}")
        if not gate_sigma > 0:
            raise ValueError(f"gate_sigma must be > 0, got {gate_sigma}")
        self.q = float(accel_psd)
        self.gate2 = float(gate_sigma) ** 2
        self.max_rejects = int(max_rejects)
        self.v0_var = float(initial_speed_std) ** 2
        if not (max_q_scale >= 1 and nis_tau_s > 0 and 0 < nis_low < nis_high):
            raise ValueError(f"need max_q_scale >= 1, nis_tau_s > 0 s, 0 < nis_low < nis_high, "
                             f"got {max_q_scale}, {nis_tau_s}, {nis_low}, {nis_high}")
        if not (max_track_std_m > 0 and math.isfinite(max_track_std_m)):
            raise ValueError(f"max_track_std_m must be > 0 m, got {max_track_std_m}")
        self.max_track_std_m = float(max_track_std_m)
        self.adapt = bool(adapt)
        self.max_q_scale = float(max_q_scale)
        self.nis_tau_s = float(nis_tau_s)
        self.nis_high, self.nis_low = float(nis_high), float(nis_low)
        self._model: tuple[float, np.ndarray, np.ndarray] | None = None  # (dt, F, Q)
        self.reset()

    def reset(self) -> None:
        """No track: the next measurement starts one."""
        self.t: float | None = None
        self.x = np.zeros(6)  # (p, v)
        self.P = np.eye(6) * np.nan
        self.rejects = 0
        self.last_d2 = 0.0
        self.nis = 1.0  # the innovations' averaged normalized squared size, per axis
        self.q_scale = 1.0  # the process noise's current factor over ``accel_psd``

    @property
    def active(self) -> bool:
        return self.t is not None

    @property
    def p(self) -> np.ndarray:
        """(3,) m, the position."""
        return self.x[:3]

    @property
    def v(self) -> np.ndarray:
        """(3,) m/s, the velocity."""
        return self.x[3:]

    def _start(self, t: float, z: np.ndarray, R: np.ndarray) -> None:
        self.t = t
        self.x = np.concatenate([z, np.zeros(3)])
        self.P = np.zeros((6, 6))
        self.P[:3, :3] = R
        self.P[3:, 3:] = np.eye(3) * self.v0_var
        self.rejects = 0
        self.last_d2 = 0.0

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(F, Q) for a step of ``dt`` s (kept for the last dt: frames are periodic)."""
        if self._model is None or abs(self._model[0] - dt) > 1e-9:
            f = np.eye(6)
            f[:3, 3:] = np.eye(3) * dt
            q = self.q * np.kron([[dt**3 / 3.0, dt * dt / 2.0], [dt * dt / 2.0, dt]], np.eye(3))
            self._model = (dt, f, q)
        q = self._model[2]
        return self._model[1], (q if self.q_scale == 1.0 else q * self.q_scale)

    def predict(self, t: float) -> None:
        """Propagate the state to time ``t`` (s); no-op without a track or for t ≤ now."""
        if self.t is None or t <= self.t:
            return
        f, q = self._transition(t - self.t)
        self.x = f @ self.x
        self.P = f @ self.P @ f.T + q
        self.t = t

    def update(self, t: float, z: np.ndarray, R: np.ndarray) -> bool:
        """Fuse the fit ``z`` (3,) m with covariance ``R`` (3, 3) m² at time ``t`` (s).
        Returns False when the measurement was gated out (the track is kept)."""
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R)) and math.isfinite(t)):
            if math.isfinite(t):
                self.predict(t)
            self.rejects += 1
            return False
        if self.t is None or not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.P))):
            self._start(t, z, R)
            return True
        dt = t - self.t
        self.predict(t)
        S = self.P[:3, :3] + R
        si = _inv3(S)
        if si is None or self.position_std > self.max_track_std_m:
            self._start(t, z, R)  # the track cannot weigh this fit, or has lost its way
            return True
        e = z - self.x[:3]
        d2 = float(e @ (si @ e))
        self.last_d2 = d2
        if not d2 >= 0.0:  # S is not positive definite: the fit's R or P is unusable
            self._start(t, z, R)
            return True
        if self.adapt:
            self._adapt(d2, dt)
        if not d2 <= self.gate2:
            self.rejects += 1
            if self.rejects >= self.max_rejects:
                self._start(t, z, R)
                return True
            return False
        self.rejects = 0
        ph = self.P[:, :3]
        k = ph @ si  # (6, 3)
        self.x = self.x + k @ e
        # Joseph's form (I − KH) P (I − KH)ᵀ + K R Kᵀ: positive definite to rounding, where
        # P − K Hᵀ P lost it under a manoeuvre's process noise (velocity variance 10⁴×
        # the position's; measured: an indefinite S gave a negative d², passed the gate and
        # sent the track off at 1 m/s in a closed-loop run)
        ikh = np.eye(6)
        ikh[:, :3] -= k
        p_new = ikh @ self.P @ ikh.T + k @ R @ k.T
        self.P = 0.5 * (p_new + p_new.T)
        return True

    def _adapt(self, d2: float, dt_s: float) -> None:
        """Average the NIS (each frame's capped at the gate) and set the process noise's
        factor from it (module doc)."""
        beta = min(1.0, max(dt_s, 0.0) / self.nis_tau_s)
        self.nis += beta * (min(d2, self.gate2) / 3.0 - self.nis)
        if self.nis > self.nis_high:
            self.q_scale = min(self.q_scale * 4.0, self.max_q_scale)
        elif self.nis < self.nis_low:
            self.q_scale = max(self.q_scale / 1.25, 1.0)

    @property
    def position_std(self) -> float:
        """RMS over the axes of the position's 1-σ (m)."""
        return math.sqrt(max(float(self.P[0, 0] + self.P[1, 1] + self.P[2, 2]), 0.0) / 3.0)

    @property
    def position_cov(self) -> np.ndarray:
        """(3, 3) m², the position's covariance."""
        return self.P[:3, :3].copy()


def _inv3(a: np.ndarray) -> np.ndarray | None:
    """Inverse of a 3 × 3 matrix by cofactors (None if singular): cheaper than LAPACK's
    call overhead at this size."""
    a00, a01, a02 = float(a[0, 0]), float(a[0, 1]), float(a[0, 2])
    a10, a11, a12 = float(a[1, 0]), float(a[1, 1]), float(a[1, 2])
    a20, a21, a22 = float(a[2, 0]), float(a[2, 1]), float(a[2, 2])
    c00, c01, c02 = a11 * a22 - a12 * a21, a12 * a20 - a10 * a22, a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if not (det != 0.0 and math.isfinite(det)):
        return None
    inv = 1.0 / det
    return np.array([
        [c00 * inv, (a02 * a21 - a01 * a22) * inv, (a01 * a12 - a02 * a11) * inv],
        [c01 * inv, (a00 * a22 - a02 * a20) * inv, (a02 * a10 - a00 * a12) * inv],
        [c02 * inv, (a01 * a20 - a00 * a21) * inv, (a00 * a11 - a01 * a10) * inv],
    ])
