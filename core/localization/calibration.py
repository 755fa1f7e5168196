"""In-situ calibration of the array with the actuator magnet (capsule absent).

The arm sweeps the actuator sphere over the array; its field (an exact dipole) is
known at every pose, so each sensor's affine model ``raw = G·B + c`` can be fitted
by linear least squares (12 unknowns per sensor: the 3 × 3 gain/misalignment G and
the constant c = G·B_earth + offset). With a background capture given, c is the
background and only G (9 unknowns) is fitted.

The Earth field and the offset are inseparable in c (both constant per sensor). The
returned ``offset`` is therefore c − G·B_earth when ``earth_field_T`` is given, else
c itself — i.e. the background at calibration time: subtracting it removes the Earth
field too, which is what the localizer needs (it then needs no background).

``rrma-hw array calibrate`` drives the sweep on the real hardware; here are the
fitting and the sweep poses (:func:`calibration_sweep`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.magnetics import ACTUATOR_N42_SPHERE_50MM, dipole_field
from core.types import SensorCalibration

AK8963_RANGE_T = 4912e-6  # AKM AK8963 datasheet MS1356-E-02


def calibration_sweep(
    sensor_positions,
    heights=(0.15, 0.2, 0.25),
    spacing: float = 0.09,
    moment: float = ACTUATOR_N42_SPHERE_50MM.moment,
    margin: float = 0.03,
):
    """Actuator poses for the sweep: a grid over the array footprint (+ ``margin``, m)
    at ``heights`` (m above the highest sensor) × six moment directions (±x, ±y, ±z).

    Returns (positions (K, 3) m, moments (K, 3) A·m²).
    """
    s = np.asarray(sensor_positions, dtype=float)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"sensor_positions must have shape (N, 3), got {s.shape}")
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 m, got {spacing}")
    h = np.asarray(heights, dtype=float).reshape(-1)
    if np.any(h <= 0):
        raise ValueError(f"heights must be > 0 m, got {h}")
    lo, hi = s[:, :2].min(axis=0) - margin, s[:, :2].max(axis=0) + margin
    xs = np.linspace(lo[0], hi[0], max(int(np.ceil((hi[0] - lo[0]) / spacing)) + 1, 2))
    ys = np.linspace(lo[1], hi[1], max(int(np.ceil((hi[1] - lo[1]) / spacing)) + 1, 2))
    zs = s[:, 2].max() + h
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    pos = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    dirs = np.vstack([np.eye(3), -np.eye(3)])
    P = np.repeat(pos, len(dirs), axis=0)
    M = np.tile(dirs * moment, (len(pos), 1))
    return P, M


def fit_calibration(
    actuator_positions,
    actuator_moments,
    readings,
    sensor_positions,
    background=None,
    valid=None,
    earth_field_T=None,
    saturation_T: float = AK8963_RANGE_T,
) -> SensorCalibration:
    """Fit each sensor's offset and 3 × 3 gain from a sweep with the capsule absent.

    actuator_positions (K, 3) m, actuator_moments (K, 3) A·m², readings (K, N, 3) T raw,
    sensor_positions (N, 3) m; background (N, 3) T optional; valid (K, N) optional
    (readings at ≥ 99 % of ``saturation_T`` are dropped in any case).
    """
    P = np.asarray(actuator_positions, dtype=float)
    M = np.asarray(actuator_moments, dtype=float)
    R = np.asarray(readings, dtype=float)
    S = np.asarray(sensor_positions, dtype=float)
    if S.ndim != 2 or S.shape[1] != 3:
        raise ValueError(f"sensor_positions must have shape (N, 3), got {S.shape}")
    n = len(S)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"actuator_positions must have shape (K, 3), got {P.shape}")
    k = len(P)
    if M.shape != (k, 3):
        raise ValueError(f"actuator_moments must have shape ({k}, 3), got {M.shape}")
    if R.shape != (k, n, 3):
        raise ValueError(f"readings must have shape ({k}, {n}, 3), got {R.shape}")
    use = np.all(np.abs(R) < 0.99 * saturation_T, axis=2) & np.all(np.isfinite(R), axis=2)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != (k, n):
            raise ValueError(f"valid must have shape ({k}, {n}), got {v.shape}")
        use &= v
    B = dipole_field(S[None, :, :], P[:, None, :], M[:, None, :])  # (K, N, 3)
    if background is not None:
        bg = np.asarray(background, dtype=float)
        if bg.shape != (n, 3):
            raise ValueError(f"background must have shape ({n}, 3), got {bg.shape}")
        X = B
        Y = R - bg[None]
    else:
        X = np.concatenate([B, np.ones((k, n, 1))], axis=2)
        Y = R
    q = X.shape[2]
    W = use.astype(float)[:, :, None]
    Xw = X * W
    H = np.einsum("kni,knj->nij", Xw, X)  # (N, q, q)
    g = np.einsum("kni,knj->nij", Xw, Y)  # (N, q, 3)
    counts = use.sum(axis=0)
    bad = counts < 2 * q
    scale = np.trace(H, axis1=1, axis2=2) / q
    H = H + (1e-12 * scale + 1e-300)[:, None, None] * np.eye(q)
    C = np.linalg.solve(H, g)  # (N, q, 3): Y ≈ X C
    gain = np.swapaxes(C[:, 0:3, :], 1, 2)  # raw = G B → G = Cᵀ
    if background is not None:
        c = bg.copy()
    else:
        c = C[:, 3, :]
    if earth_field_T is not None:
        e = np.asarray(earth_field_T, dtype=float).reshape(3)
        offset = c - gain @ e
    else:
        offset = c
    if np.any(bad):
        gain[bad] = np.eye(3)
        if background is None:
            offset[bad] = 0.0
    return SensorCalibration(offset=offset, gain=gain)


@dataclass(frozen=True)
class ActuatorFit:
    """The actuator magnet as a calibration sweep measured it (:func:`fit_actuator`):
    ``moment_scale`` its moment over the given one, ``offset_m`` (3,) its centre relative
    to the given positions (in the axes of the rotations given, else world), their 1-σ,
    and the sweep's poses used."""

    moment_scale: float
    offset_m: np.ndarray
    moment_scale_std: float
    offset_std_m: np.ndarray
    poses: int


def fit_actuator(actuator_positions, actuator_moments, readings, sensor_positions,
                 background=None, valid=None, rotations=None, noise_T: float = 0.6e-6,
                 gain_sigma: float = 0.01, offset_sigma_T: float = 1e-3,
                 saturation_T: float = AK8963_RANGE_T, iterations: int = 6) -> ActuatorFit:
    """The actuator's moment scale and centre offset from a sweep with the capsule absent,
    every sensor's gain (prior ``gain_sigma`` about the identity: the sensors' spread)
    and constant (prior ``offset_sigma_T``; none with a ``background``) eliminated — the
    same estimator as the session's (:func:`core.localization.selfcal.actuator_system`),
    on the sweep's poses. ``rotations`` (K, 3, 3): the magnet's mounting frame at each pose
    (:func:`core.actuation.magnet_frame`), in which the offset is estimated (a mounting
    error turns with the flange); None: world axes. ``noise_T``: the 1-σ of one reading
    (T; of an average, the frame noise over √frames). Gauss–Newton, relinearized at each
    iteration (the model is exact in the scale, first order in the offset per step).
    Arguments otherwise as :func:`fit_calibration`."""
    from core.localization.selfcal import (
        _NB,
        ACTUATOR_OFFSET_SIGMA_M,
        ACTUATOR_SCALE_SIGMA,
        actuator_system,
        linearize_actuator,
    )

    P = np.asarray(actuator_positions, dtype=float)
    M = np.asarray(actuator_moments, dtype=float)
    R = np.asarray(readings, dtype=float)
    S = np.asarray(sensor_positions, dtype=float)
    n, k_poses = len(S), len(P)
    if P.shape != (k_poses, 3) or M.shape != (k_poses, 3) or R.shape != (k_poses, n, 3):
        raise ValueError(f"expected actuator_positions, actuator_moments (K, 3) and readings "
                         f"(K, {n}, 3); got {P.shape}, {M.shape}, {R.shape}")
    if not (noise_T > 0 and gain_sigma > 0 and offset_sigma_T > 0):
        raise ValueError(f"noise_T, gain_sigma and offset_sigma_T must be > 0, got "
                         f"{noise_T}, {gain_sigma}, {offset_sigma_T}")
    rot = None if rotations is None else np.asarray(rotations, dtype=float)
    if rot is not None and rot.shape != (k_poses, 3, 3):
        raise ValueError(f"rotations must have shape ({k_poses}, 3, 3), got {rot.shape}")
    use = np.all(np.abs(R) < 0.99 * saturation_T, axis=2) & np.all(np.isfinite(R), axis=2)
    if valid is not None:
        use &= np.asarray(valid, dtype=bool).reshape(k_poses, n)
    if background is not None:
        y = R - np.asarray(background, dtype=float).reshape(n, 3)[None]
        kk = 3
    else:
        y, kk = R, 4
    y = np.where(use[..., None], y, 0.0)
    w = use.astype(float) / noise_T**2  # (K, n)
    r0 = np.zeros((n, 3, kk))
    r0[:, :, :3] = np.eye(3)
    lam0 = np.zeros((n, kk, kk))
    lam0[:, [0, 1, 2], [0, 1, 2]] = gain_sigma**-2
    if kk == 4:
        lam0[:, 3, 3] = offset_sigma_T**-2
    a0 = np.array([1.0, 0.0, 0.0, 0.0])
    alam0 = np.diag([ACTUATOR_SCALE_SIGMA**-2] + [ACTUATOR_OFFSET_SIGMA_M**-2] * 3)
    a = a0.copy()
    cov = np.linalg.inv(alam0)
    for _ in range(max(1, int(iterations))):
        # every pose's field linearized about the current model (exact in s)
        mm = np.zeros((k_poses, n, kk, _NB))
        for i in range(k_poses):
            mm[i, :, :3, :] = linearize_actuator(S, P[i], M[i], a,
                                                 None if rot is None else rot[i])
        if kk == 4:
            mm[:, :, 3, -1] = 1.0
        mn = mm.reshape(k_poses, n, kk * _NB).transpose(1, 0, 2)
        mw = mn * w.T[:, :, None]
        q = mw.transpose(0, 2, 1) @ mn
        yy = y.transpose(1, 2, 0) @ mw
        grad, h, _ = actuator_system(q, yy, r0, lam0, a, a0, alam0)
        cov = np.linalg.inv(h)
        da = cov @ grad
        a = a + da
        if abs(da[0]) < 1e-6 and np.all(np.abs(da[1:]) < 1e-7):
            break
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return ActuatorFit(float(a[0]), a[1:].copy(), float(sd[0]), sd[1:], int(k_poses))
