"""Where the actuator magnet is for the UR5: the chain bed → robot base → flange → magnet
(4 × 4 homogeneous transforms, m), as the configuration states it (``arm.T_bed_base``,
``arm.T_flange_magnet``), and the roll about the rotation axis that the driver keeps
from pose to pose (the roll closest to the last commanded one, so the wrist never turns
half a turn to reach the same axis).

Used by :class:`hardware.ur5.UR5Arm`; pure geometry, no client calls."""

from __future__ import annotations

import numpy as np

from core.actuation import rot_x
from core.frames import (
    axis_frame,
    closest_roll,
    invert,
    make_transform,
    pose_to_transform,
    roll_of,
    transform_to_pose,
)


class MagnetMount:
    """The magnet on the UR5 (module doc).

    T_bed_base      : (4, 4) the robot base in the bed frame
    T_flange_magnet : (4, 4) the magnet frame in the flange frame (the TCP to set)
    """

    def __init__(self, T_bed_base, T_flange_magnet):
        self.T_bed_base = np.asarray(T_bed_base, float)
        self.T_base_bed = invert(self.T_bed_base)
        self.T_flange_magnet = np.asarray(T_flange_magnet, float)
        #: the TCP offset the controller must hold: T_flange_magnet as a UR pose
        #: [x, y, z, rx, ry, rz] (m, rad)
        self.tcp_offset = transform_to_pose(self.T_flange_magnet)
        self._last_R: np.ndarray | None = None  # the last commanded magnet frame (bed)
        self.roll = 0.0  # rad: the roll of the last commanded (or read) pose

    def target(self, p_actuator, axis) -> tuple[np.ndarray, float]:
        """T_bed_magnet for (p_a (3,) m, ω̂_a) with the roll closest to the last pose, and
        that roll (rad). A non-finite position is a ValueError."""
        p = np.asarray(p_actuator, float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"p_actuator must be finite, got {p}")
        F = axis_frame(axis)
        roll = closest_roll(F, self._last_R, self.roll)
        return make_transform(F @ rot_x(roll), p), roll

    def tcp_target(self, T_bed_magnet: np.ndarray) -> list[float]:
        """The UR TCP pose (base frame) that puts the magnet at ``T_bed_magnet``."""
        return transform_to_pose(self.T_base_bed @ T_bed_magnet)

    def flange_point(self, p_actuator, axis) -> np.ndarray:
        """The flange (bed frame, m) for an actuator pose: the UR5's reach limits it."""
        T_bed_mag, _ = self.target(p_actuator, axis)
        return (T_bed_mag @ invert(self.T_flange_magnet))[:3, 3]

    def magnet_in_bed(self, tcp_pose) -> np.ndarray:
        """T_bed_magnet from the controller's actual TCP pose (base frame)."""
        return self.T_bed_base @ pose_to_transform(tcp_pose)

    def remember(self, T_bed_magnet: np.ndarray, roll: float) -> None:
        """The pose just commanded: the next target keeps its roll."""
        self._last_R = T_bed_magnet[:3, :3].copy()
        self.roll = float(roll)

    def adopt(self, T_bed_magnet: np.ndarray) -> None:
        """The pose the arm stands in (at connect): the next target starts from its roll."""
        _, roll = roll_of(T_bed_magnet[:3, :3])
        self.remember(T_bed_magnet, roll)
