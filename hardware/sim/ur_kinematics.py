"""UR5 kinematics for the controller emulator: DH forward kinematics, the geometric
Jacobian and a damped least-squares inverse (numpy, no device libraries).

DH parameters (m, rad) of the UR5 (CB3 and e-Series UR5 share them for our purpose;
source: Universal Robots, "DH parameters for calculations of kinematics and dynamics",
universal-robots.com support article, UR5 row)::

    joint   a (m)      d (m)      alpha (rad)
    1       0          0.089159   π/2
    2      −0.425      0          0
    3      −0.39225    0          0
    4       0          0.10915    π/2
    5       0          0.09465   −π/2
    6       0          0.0823     0

Joint limits ±2π rad on every joint and 180 °/s joint speed (UR5 technical
specifications); the reach (850 mm) is what the inverse finds or fails to find.
Poses are UR poses ``[x, y, z, rx, ry, rz]`` (m, axis-angle rad) of the flange (or
a TCP) in the robot base frame.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

UR5_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
UR5_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
UR5_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
JOINT_LIMIT_RAD = 2.0 * math.pi
JOINT_SPEED_MAX_RAD_S = math.pi  # 180 °/s (UR5 specification)
#: a pose that holds the flange over the front of the base, tool pointing down
HOME_Q = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)


def pose_to_T(pose) -> np.ndarray:
    p = np.asarray(pose, dtype=float).reshape(6)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    T[:3, 3] = p[:3]
    return T


def T_to_pose(T: np.ndarray) -> list[float]:
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return [float(v) for v in (*T[:3, 3], *rv)]


def _dh(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def fk_chain(q) -> list[np.ndarray]:
    """The base-from-link transforms T_0i, i = 0…6 (T_00 = I, T_06 = the flange)."""
    T = np.eye(4)
    out = [T]
    for i in range(6):
        T = T @ _dh(UR5_A[i], UR5_D[i], UR5_ALPHA[i], float(q[i]))
        out.append(T)
    return out


def fk(q) -> np.ndarray:
    """Base-from-flange 4×4 for joint angles ``q`` (rad)."""
    return fk_chain(q)[-1]


def jacobian(q, T_flange_tcp: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(J (6×6: linear rows then angular, base frame), T_base_tcp) at ``q``."""
    chain = fk_chain(q)
    T_end = chain[-1] if T_flange_tcp is None else chain[-1] @ T_flange_tcp
    p_e = T_end[:3, 3]
    J = np.empty((6, 6))
    for i in range(6):
        z = chain[i][:3, 2]
        p = chain[i][:3, 3]
        J[:3, i] = np.cross(z, p_e - p)
        J[3:, i] = z
    return J, T_end


def pose_error(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """6-vector (position m, rotation-vector rad, base frame) taking T to T_target."""
    dp = T_target[:3, 3] - T[:3, 3]
    dR = T_target[:3, :3] @ T[:3, :3].T
    dw = Rotation.from_matrix(dR).as_rotvec()
    return np.concatenate([dp, dw])


def ik(T_target: np.ndarray, q_seed, T_flange_tcp: np.ndarray | None = None, *,
       tol_m: float = 1e-6, tol_rad: float = 1e-6, max_iter: int = 60) -> np.ndarray | None:
    """Joint angles (rad) putting the TCP at ``T_target`` (base frame), nearest the seed's
    branch; None if it does not converge (out of reach, a singularity) or leaves the joint
    limits."""
    q = np.array(q_seed, dtype=float).reshape(6)
    lam = 1e-3
    for _ in range(max_iter):
        J, T = jacobian(q, T_flange_tcp)
        e = pose_error(T_target, T)
        if np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < tol_rad:
            if np.any(np.abs(q) > JOINT_LIMIT_RAD):
                return None
            return q
        # damped least squares; the step is capped so that a far target converges
        JJt = J @ J.T + (lam ** 2) * np.eye(6)
        dq = J.T @ np.linalg.solve(JJt, e)
        n = float(np.max(np.abs(dq)))
        if n > 0.5:
            dq *= 0.5 / n
        q = q + dq
    return None
