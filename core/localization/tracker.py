"""A causal tracker over the per-frame fits: a constant-velocity Kalman filter (SI units).

State x = (p (3) m, v (3) m/s); the capsule's acceleration is white noise of spectral
density ``accel_psd`` (m²/s³, per axis). Each frame's fit is one measurement of p with
its own covariance R (3 × 3, m², from the fit's inverse information matrix), so a
frame with few sensors or a poor fit counts for less. With R from a 0.3–1.6 mm
per-frame fit (the capsule 8–14 cm above the array) and the default density, the
filter's position time constant is ≈ 0.2 s and its steady 1-σ is ≈ ¼ of the fit's.

A measurement whose innovation is beyond ``gate_sigma`` (Mahalanobis) is not used; after
``max_rejects`` such frames in a row the track restarts at the fit (a real jump, e.g.
after the global search). Everything is written in 3 × 3 blocks (P_pp, P_pv, P_vv), so
a frame costs a handful of small numpy operations.
"""

from __future__ import annotations

import math

import numpy as np

#: *estimate*: the capsule accelerates by ~1 mm/s per s, per axis (speeds 0–5 mm/s that
#: change over seconds; RRMA's reciprocation adds a ±0.3 mm motion at ~1 Hz that the track
#: follows with ≈ 0.2 s lag)
ACCEL_PSD = 1e-6


class ConstantVelocityTracker:
    """Kalman filter of the capsule's position and velocity (bed frame, SI)."""

    def __init__(self, accel_psd: float = ACCEL_PSD, gate_sigma: float = 6.0,
                 max_rejects: int = 5, initial_speed_std: float = 0.005):
        if not (accel_psd > 0 and math.isfinite(accel_psd)):
            raise ValueError(f"accel_psd must be > 0 m²/s³, got {accel_psd}")
        if not gate_sigma > 0:
            raise ValueError(f"gate_sigma must be > 0, got {gate_sigma}")
        self.q = float(accel_psd)
        self.gate2 = float(gate_sigma) ** 2
        self.max_rejects = int(max_rejects)
        self.v0_var = float(initial_speed_std) ** 2
        self.reset()

    def reset(self) -> None:
        """No track: the next measurement starts one."""
        self.t: float | None = None
        self.p = np.full(3, np.nan)
        self.v = np.zeros(3)
        self.Ppp = np.full((3, 3), np.nan)
        self.Ppv = np.zeros((3, 3))
        self.Pvv = np.eye(3) * self.v0_var
        self.rejects = 0
        self.last_d2 = 0.0

    @property
    def active(self) -> bool:
        return self.t is not None

    def _start(self, t: float, z: np.ndarray, R: np.ndarray) -> None:
        self.t = t
        self.p = z.copy()
        self.v = np.zeros(3)
        self.Ppp = R.copy()
        self.Ppv = np.zeros((3, 3))
        self.Pvv = np.eye(3) * self.v0_var
        self.rejects = 0
        self.last_d2 = 0.0

    def predict(self, t: float) -> None:
        """Propagate the state to time ``t`` (s); no-op without a track or for t ≤ now."""
        if self.t is None or t <= self.t:
            return
        dt = t - self.t
        q = self.q
        self.p = self.p + dt * self.v
        pv, vv = self.Ppv, self.Pvv
        self.Ppp = (self.Ppp + dt * (pv + pv.T) + (dt * dt) * vv
                    + np.eye(3) * (q * dt**3 / 3.0))
        self.Ppv = pv + dt * vv + np.eye(3) * (q * dt * dt / 2.0)
        self.Pvv = vv + np.eye(3) * (q * dt)
        self.t = t

    def update(self, t: float, z: np.ndarray, R: np.ndarray) -> bool:
        """Fuse the fit ``z`` (3,) m with covariance ``R`` (3, 3) m² at time ``t`` (s).
        Returns False when the measurement was gated out (the track is kept)."""
        if self.t is None:
            self._start(t, z, R)
            return True
        self.predict(t)
        S = self.Ppp + R
        try:
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return False
        e = z - self.p
        d2 = float(e @ Si @ e)
        self.last_d2 = d2
        if not d2 <= self.gate2:
            self.rejects += 1
            if self.rejects >= self.max_rejects:
                self._start(t, z, R)
                return True
            return False
        self.rejects = 0
        Kp = self.Ppp @ Si
        Kv = self.Ppv.T @ Si
        self.p = self.p + Kp @ e
        self.v = self.v + Kv @ e
        pp, pv = self.Ppp, self.Ppv
        self.Ppp = pp - Kp @ pp
        self.Ppv = pv - Kp @ pv
        self.Pvv = self.Pvv - Kv @ pv
        self.Ppp = 0.5 * (self.Ppp + self.Ppp.T)
        self.Pvv = 0.5 * (self.Pvv + self.Pvv.T)
        return True

    @property
    def position_std(self) -> float:
        """RMS over the axes of the position's 1-σ (m)."""
        return math.sqrt(max(float(np.trace(self.Ppp)), 0.0) / 3.0)
