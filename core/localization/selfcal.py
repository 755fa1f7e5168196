"""Self-calibration of the array's gains in the session, from the actuator's known field.

The actuator sphere's field at every sensor is known from the arm's pose and the motor
angle (an exact dipole) and is 10–100× the capsule's at 8–15 cm. So, frame after frame,
each sensor's gain matrix (per-axis gain and misalignment) is a linear regression of
what the sensor reads on what it should read (SI units)::

    y_i = G_i x_i (+ c_i) + noise,     x_i = B_actuator,i (nominal) + B_capsule,i (the fit)

with ``y_i`` the reading with the background (or the bench calibration's offset)
removed, and the constant ``c_i`` only without a background capture. Each row of
G_i (the same regressor for the three output axes) has the Gaussian prior
N(row of ``prior_gain``, ``prior_gain_sigma``² I): a sensor axis the field has not yet
swept keeps its prior, so a gain seen along one plane only (RRMA at a fixed pose) is
right in that plane and no worse than the prior elsewhere; a sweep through two
non-parallel planes (the acquisition's calibration manoeuvre) makes the whole 3 × 3
observable. Per sensor the sufficient statistics are k × k and 3 × k (k = 3 or 4),
accumulated every frame in one vectorized outer product; the posterior is solved
every ``update_every`` frames (80 batched 4 × 4 solves).

A common error of the actuator's moment (its magnitude is known to ~1 %) is a common
gain scale here: G absorbs it, and the capsule's fitted moment absorbs its inverse,
so neither needs to stay free once this has converged (:class:`Localizer` then fixes
the session's moment magnitude and drops the actuator-scale nuisance).

The posterior (mean and precision) persists per array: :meth:`save` / :meth:`load`
(``.npz``, checked against the sensor positions); a loaded one is the next session's
prior, its precision capped at ``reuse_floor`` (relative std) so gains that drifted
are relearnt.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: *estimate*: the sensors' pre-calibration spread (gain 1 % per axis, misalignment 0.5°
#: ≈ 0.9 % off the diagonal), the prior's 1-σ on every element of G
PRIOR_GAIN_SIGMA = 0.01
#: the file format's version (a load refuses another)
_VERSION = 1


def selfcal_path(config_path) -> Path:
    """Where the self-calibration of the array configured in ``config_path`` lives: next
    to the configuration, ``<config stem>.selfcal.npz``."""
    p = Path(config_path)
    return p.with_name(p.stem + ".selfcal.npz")


class SelfCalibration:
    """Online Bayesian regression of every sensor's 3 × 3 gain (+ offset) on the model field.

    n                : number of sensors
    prior_gain       : (n, 3, 3) prior mean of G (identity if None)
    prior_gain_sigma : 1-σ prior on each element of G (dimensionless)
    offset_sigma_T   : 1-σ prior on the constant c_i (T); 0: no constant (a background
                       capture removed it)
    update_every     : frames between posterior solves
    reuse_floor      : a loaded posterior's relative std is at least this (drift)
    """

    def __init__(self, n: int, prior_gain: np.ndarray | None = None,
                 prior_gain_sigma: float = PRIOR_GAIN_SIGMA, offset_sigma_T: float = 0.0,
                 update_every: int = 10, prior_precision: np.ndarray | None = None,
                 reuse_floor: float = 1e-3):
        if n < 1:
            raise ValueError(f"n must be >= 1 sensor, got {n}")
        if not (prior_gain_sigma > 0 and np.isfinite(prior_gain_sigma)):
            raise ValueError(f"prior_gain_sigma must be > 0, got {prior_gain_sigma}")
        if not offset_sigma_T >= 0:
            raise ValueError(f"offset_sigma_T must be >= 0 T, got {offset_sigma_T}")
        if int(update_every) < 1:
            raise ValueError(f"update_every must be >= 1 frame, got {update_every}")
        self.n = int(n)
        self.k = 4 if offset_sigma_T > 0 else 3
        self.prior_gain_sigma = float(prior_gain_sigma)
        self.offset_sigma_T = float(offset_sigma_T)
        self.update_every = int(update_every)
        self.reuse_floor = float(reuse_floor)
        g0 = np.broadcast_to(np.eye(3), (n, 3, 3)) if prior_gain is None else prior_gain
        g0 = np.asarray(g0, dtype=float)
        if g0.shape != (n, 3, 3):
            raise ValueError(f"prior_gain must have shape ({n}, 3, 3), got {g0.shape}")
        self._m0 = np.zeros((n, 3, self.k))  # prior mean of the rows [G | c]
        self._m0[:, :, :3] = g0
        if prior_precision is None:
            lam = np.zeros((n, self.k, self.k))
            lam[:, [0, 1, 2], [0, 1, 2]] = 1.0 / self.prior_gain_sigma**2
            if self.k == 4:
                lam[:, 3, 3] = 1.0 / self.offset_sigma_T**2
        else:
            lam = np.asarray(prior_precision, dtype=float)
            if lam.shape != (n, self.k, self.k):
                raise ValueError(f"prior_precision must have shape ({n}, {self.k}, "
                                 f"{self.k}), got {lam.shape}")
        self._lam0 = lam
        self._m0lam = self._m0 @ lam  # (n, 3, k)
        self.reset()

    def reset(self) -> None:
        """Forget the session's data (back to the prior)."""
        k = self.k
        self._S = np.zeros((self.n, k + 3, k + 3))  # Σ w z zᵀ, z = [x, (1), y]
        self.frames = 0
        self._since = 0
        self._solve()

    # ------------------------------------------------------------------ data
    def accumulate(self, x: np.ndarray, y: np.ndarray, sigma: np.ndarray,
                   use: np.ndarray | None = None) -> bool:
        """Add one frame: model field ``x`` (m, 3) T, measured ``y`` (m, 3) T, per-sensor
        1-σ ``sigma`` (m,) T, for the sensors ``use`` (indices or a mask into n; all if
        None, then m = n). Returns True when the posterior was re-solved this frame."""
        k = self.k
        z = np.empty((len(x), k + 3))
        z[:, :3] = x
        if k == 4:
            z[:, 3] = 1.0
        z[:, k:] = y
        zw = z * (1.0 / (sigma * sigma))[:, None]
        outer = zw[:, :, None] * z[:, None, :]
        if use is None:
            self._S += outer
        else:
            self._S[use] += outer
        self.frames += 1
        self._since += 1
        if self._since >= self.update_every:
            self._solve()
            return True
        return False

    def _solve(self) -> None:
        """Posterior: precision A = Σ w z zᵀ + Λ0, rows [G | c] = (Σ w y zᵀ + M0 Λ0) A⁻¹."""
        k = self.k
        a = self._S[:, :k, :k] + self._lam0
        p = np.linalg.inv(a)
        rows = (self._S[:, k:, :k] + self._m0lam) @ p  # (n, 3, k)
        self._p = p
        self._rows = rows
        self.gain = np.ascontiguousarray(rows[:, :, :3])
        self.offset = rows[:, :, 3].copy() if k == 4 else np.zeros((self.n, 3))
        self.gain_inv = np.linalg.inv(self.gain)
        self._pg = np.ascontiguousarray(p[:, :3, :3])
        self._since = 0

    # ------------------------------------------------------------------ outputs
    def prediction_var(self, b: np.ndarray, use: np.ndarray | None = None) -> np.ndarray:
        """(m,) T²: variance, per axis, of the error (G − Ĝ)·b of a computed field ``b``
        (m, 3) T at the sensors ``use`` — the self-calibration's part of the per-sensor σ."""
        pg = self._pg if use is None else self._pg[use]
        return np.einsum("ni,nij,nj->n", b, pg, b)

    def element_var(self, use: np.ndarray | None = None) -> np.ndarray:
        """(m,) mean posterior variance of an element of G (relative error², for a field
        whose direction is not known, e.g. the capsule's)."""
        pg = self._pg if use is None else self._pg[use]
        return (pg[:, 0, 0] + pg[:, 1, 1] + pg[:, 2, 2]) / 3.0

    def relative_std(self, b: np.ndarray, use: np.ndarray | None = None) -> float:
        """RMS relative std of the computed field ``b`` (m, 3) T after the correction: how
        well the gains are known along the fields the sensors actually see."""
        v = self.prediction_var(b, use)
        return float(np.sqrt(v.sum() / max(np.einsum("ij,ij->", b, b), 1e-300)))

    # ------------------------------------------------------------------ persistence
    def save(self, path, sensor_positions) -> None:
        """Write the posterior (mean, precision) for the array at ``sensor_positions``."""
        s = np.asarray(sensor_positions, dtype=float)
        if s.shape != (self.n, 3):
            raise ValueError(f"sensor_positions must have shape ({self.n}, 3), got {s.shape}")
        a = self._S[:, :self.k, :self.k] + self._lam0
        with open(Path(path), "wb") as f:
            np.savez(f, version=_VERSION, sensor_positions=s, rows=self._rows, precision=a,
                     prior_gain_sigma=self.prior_gain_sigma, offset_sigma_T=self.offset_sigma_T,
                     frames=self.frames)

    @classmethod
    def load(cls, path, sensor_positions, **kw) -> SelfCalibration:
        """The next session's self-calibration, its prior the posterior saved in ``path``
        (precision capped so the relative std is ≥ ``reuse_floor``). ValueError if the
        file is for another array (sensor positions differ by > 1 mm) or another format."""
        s = np.asarray(sensor_positions, dtype=float)
        with np.load(Path(path), allow_pickle=False) as z:
            if int(z["version"]) != _VERSION:
                raise ValueError(f"{path}: self-calibration format {int(z['version'])}, "
                                 f"expected {_VERSION}")
            saved_s, rows, a = z["sensor_positions"], z["rows"], z["precision"]
            sigma, off = float(z["prior_gain_sigma"]), float(z["offset_sigma_T"])
        if saved_s.shape != s.shape or np.max(np.abs(saved_s - s)) > 1e-3:
            raise ValueError(f"{path}: self-calibration of another array "
                             f"({len(saved_s)} sensors, positions differ)")
        kw.setdefault("prior_gain_sigma", sigma)
        kw.setdefault("offset_sigma_T", off)
        floor = float(kw.get("reuse_floor", 1e-3))
        lam_max = np.linalg.eigvalsh(a[:, :3, :3])[:, -1]
        scale = np.minimum(1.0, 1.0 / (floor**2 * lam_max))
        cal = cls(len(s), prior_gain=rows[:, :, :3], prior_precision=a * scale[:, None, None],
                  **kw)
        if cal.k == 4:  # the offsets' prior mean as saved
            cal._m0[:, :, 3] = rows[:, :, 3]
            cal._m0lam = cal._m0 @ cal._lam0
            cal._solve()
        return cal
