"""Per-sensor 1-σ of the localizer's residuals (step 3 of
:meth:`core.localization.Localizer.update`; SI units).

σ² = noise² ⊕ the gains' remaining error on the subtracted actuator field ⊕ (gain ⊕
ring-vs-dipole model) error of the capsule's predicted dipole field, with
|B_dipole|² from :func:`core.magnetics.dipole_field_sq_at`: sensors next to the actuator
are down-weighted, less and less as the session's gains converge.
"""

from __future__ import annotations

import math

import numpy as np

from core.localization.selfcal import SelfCalibration
from core.magnetics import dipole_field_sq_at


def ring_model_rel_error(r: np.ndarray, length_m: float = 0.015) -> np.ndarray:
    """Relative error (dimensionless) of the point-dipole model of the capsule's ring at
    distance r (m): the ring's leading correction is octupolar, ∝ (ℓ/r)². The
    coefficient 0.12 with ℓ = magnet length bounds the worst direction for the
    capsule's ring (OD 12.8 / ID 9 / L 15 mm) against the exact ring field
    (measured up to 5.8 % at 2 cm, 0.75 % at 5 cm, 0.15 % at 12 cm; see
    tests/test_sim_array.py)."""
    return 0.12 * (length_m / r) ** 2


class SensorSigma:
    """The error model behind the per-sensor weights.

    noise_T        : sensor noise RMS per axis (T)
    gain_rel_sigma : relative error of a computed field at a sensor before the session's
                     self-calibration (its prior; used when there is none)
    ring_length_m  : capsule magnet length for the ring-model error term
                     (:func:`ring_model_rel_error` = cl / r², cl = 0.12 ℓ²) (m)
    """

    def __init__(self, noise_T: float, gain_rel_sigma: float, ring_length_m: float):
        self.noise_T = float(noise_T)
        self.gain_rel_sigma = float(gain_rel_sigma)
        self.ring_length_m = float(ring_length_m)

    def sigma(self, s, b_act, p_pred, m_pred, sc: SelfCalibration | None, use=None):
        """(σ (n,) T at the sensors ``s`` (n, 3) m, the self-calibration's relative error
        on the actuator field ``b_act`` (n, 3) T, or None without either).

        The actuator term needs ``b_act``; the capsule term a predicted pose
        (``p_pred`` (3,) m, ``m_pred`` (3,) A·m²). The gain errors are the
        self-calibration's posterior ``sc`` over the sensors ``use`` (the prior
        ``gain_rel_sigma`` without one)."""
        g2 = self.gain_rel_sigma**2
        var = self.noise_T**2
        rel = None
        if b_act is not None:
            if sc is not None:
                va = sc.prediction_var(b_act, use)
                rel = math.sqrt(va.sum() / max(np.einsum("ij,ij->", b_act, b_act), 1e-300))
                var = var + va
            else:
                var = var + g2 * np.einsum("ij,ij->i", b_act, b_act)
        if p_pred is not None:
            r = s - p_pred
            inv_r2 = 1.0 / np.einsum("ij,ij->i", r, r)
            cl = 0.12 * self.ring_length_m**2  # ring_model_rel_error = cl / r²
            b2 = dipole_field_sq_at(r, m_pred)
            gc = sc.element_var(use) if sc is not None else g2
            var = var + (gc + cl * cl * inv_r2 * inv_r2) * b2
        if np.ndim(var) == 0:
            return np.full(len(s), math.sqrt(var)), rel
        return np.sqrt(var), rel

    def learning_sigma(self, s, p, m) -> np.ndarray:
        """(n,) T: noise ⊕ ring-model error of the fitted dipole (``p`` (3,) m, ``m`` (3,)
        A·m²) at the sensors ``s`` (n, 3) m — the weights of a frame that joins the
        self-calibration (whose gains are the unknowns there)."""
        r = s - p
        inv_r2 = 1.0 / np.einsum("ij,ij->i", r, r)
        b2 = dipole_field_sq_at(r, m)
        cl = 0.12 * self.ring_length_m**2
        return np.sqrt(self.noise_T**2 + cl * cl * inv_r2 * inv_r2 * b2)
