"""Small vector helpers shared by the controller and the simulated arm (unit vectors, SI)."""

from __future__ import annotations

import math

import numpy as np


def unit(v) -> np.ndarray:
    """``v / |v|`` as a float array (no check: callers validate at the boundary)."""
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def checked_unit(v, name: str) -> np.ndarray:
    """A (3,) unit vector from 3 finite, non-zero numbers; ValueError names ``name``."""
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError(f"{name} must be non-zero, got {v!r}")
    return a / n


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between unit vectors ``a`` and ``b``, in [0, π]."""
    return math.acos(max(-1.0, min(1.0, float(a @ b))))


def rotate_towards(a: np.ndarray, b: np.ndarray, max_angle: float, frac: float = 1.0):
    """Turn unit ``a`` towards unit ``b`` (shortest arc) by ``frac`` of the angle between
    them, at most ``max_angle`` (rad). Antiparallel inputs turn about any perpendicular."""
    c = float(np.clip(a @ b, -1.0, 1.0))
    ang = math.acos(c)
    if ang < 1e-12:
        return np.array(b, dtype=float)
    step = min(ang * frac, max_angle)
    if step >= ang:
        return np.array(b, dtype=float)
    perp = b - c * a
    n = np.linalg.norm(perp)
    if n < 1e-12:  # opposite: pick any perpendicular
        perp = np.cross(a, [0.0, 0.0, 1.0])
        if np.linalg.norm(perp) < 1e-9:
            perp = np.cross(a, [1.0, 0.0, 0.0])
        n = np.linalg.norm(perp)
    perp = perp / n
    out = math.cos(step) * a + math.sin(step) * perp
    return out / np.linalg.norm(out)


def accelerate_towards(v: np.ndarray, v_des: np.ndarray, a_max: float, dt: float) -> np.ndarray:
    """The velocity (m/s) after ``dt`` (s) of turning ``v`` towards ``v_des`` with an
    acceleration of at most ``a_max`` (m/s²) — the rate limiter of the controller's arm
    target and of the simulated arm."""
    dv = v_des - v
    n = float(np.linalg.norm(dv))
    if n > a_max * dt:
        dv = dv * (a_max * dt / n)
    return v + dv
