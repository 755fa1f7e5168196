"""The arm's frames (pure): homogeneous transforms, UR poses (x, y, z, axis-angle), the
magnet's frame in the flange and its roll about the rotation axis ω̂_a (eq. 5′). SI: m,
rad. Used by the UR5 driver, its emulator, the configuration and the tools.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from core.actuation import direction_angles, rot_y, rot_z, unit


def make_transform(R, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, float)
    T[:3, 3] = np.asarray(p, float).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, p = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ p)


def pose_to_transform(pose) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] (m, axis-angle rad) → 4×4."""
    pose = np.asarray(pose, float).reshape(6)
    return make_transform(Rotation.from_rotvec(pose[3:]).as_matrix(), pose[:3])


def transform_to_pose(T: np.ndarray) -> list[float]:
    """4×4 → UR pose [x, y, z, rx, ry, rz] (m, axis-angle rad)."""
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return [float(v) for v in (*T[:3, 3], *rv)]


def magnet_frame_in_flange(position, motor_axis, zero_dir) -> np.ndarray:
    """T_flange_magnet from the magnet centre (m), motor axis and zero direction (flange)."""
    x = unit(motor_axis, "arm.magnet_in_flange.motor_axis")
    z = np.asarray(zero_dir, float)
    z = unit(z - np.dot(z, x) * x, "arm.magnet_in_flange.zero_dir (must not be parallel "
             "to motor_axis)")
    return make_transform(np.column_stack([x, np.cross(z, x), z]), position)


def axis_frame(axis) -> np.ndarray:
    """F = Rz(θaz) Ry(−θay) for ω̂_a (eq. 5′): F x̂ = ω̂_a, F ẑ = m̂_a at θ_ax = 0."""
    taz, tay = direction_angles(axis, "omega_a")
    return rot_z(taz) @ rot_y(-tay)


def closest_roll(F: np.ndarray, R_prev: np.ndarray | None, fallback: float = 0.0) -> float:
    """The roll r maximizing trace(R_prevᵀ F Rx(r)) (smallest rotation to R_prev)."""
    if R_prev is None:
        return fallback
    M = R_prev.T @ F
    s, c = M[1, 2] - M[2, 1], M[1, 1] + M[2, 2]
    if math.hypot(s, c) < 1e-9:
        return fallback
    return math.atan2(s, c)


def roll_of(R_bed_magnet: np.ndarray) -> tuple[np.ndarray, float]:
    """(axis ω̂_a, roll) of a magnet frame: R = F(ω̂_a) Rx(roll)."""
    axis = R_bed_magnet[:, 0]
    F = axis_frame(axis)
    Rx = F.T @ R_bed_magnet
    return axis / np.linalg.norm(axis), math.atan2(Rx[2, 1], Rx[1, 1])


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (rad) of the rotation taking Ra to Rb."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))


def poses_equal(a, b, tol_m: float = 1e-6, tol_rad: float = 1e-5) -> bool:
    """Two UR poses equal as transforms (axis-angle has two spellings near π)."""
    Ta, Tb = pose_to_transform(a), pose_to_transform(b)
    return (float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])) <= tol_m
            and rotation_angle(Ta[:3, :3], Tb[:3, :3]) <= tol_rad)
