"""The operating pose the arm follows, whether a new (α, d) keeps it inside the envelope,
and the model forces at it for the display (bed frame, SI).

The operating pose is the RRMA actuator pose (eqs. 3–5′, ``core.actuation.actuator_pose``)
of the filtered capsule position for the heading in use and the operator's (α, β, d); its
target is raised to ``min_height`` (the magnet's centre above the bed, z = 0) when the
pose would put it lower.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from core import actuation
from core.control_types import ForceSplit, OperatorParams
from core.controller.config import ControllerConfig
from core.devices import Arm, LimitViolation

log = logging.getLogger(__name__)

#: r and ω̂_a depend only on the heading and (α, β, d): they are recomputed when the
#: heading has turned by more than 1e-3 rad (d·1e-3 ≤ 0.25 mm at the actuator, below the
#: arm's and the localization's resolution)
_COS_POSE_CACHE = math.cos(1e-3)


@dataclass(frozen=True)
class PoseTarget:
    """The operating pose and the arm's target for it: ``target`` (3,) m is
    ``pose.p_actuator`` raised to the minimum height if ``height_limited``."""

    pose: actuation.ActuatorPose
    target: np.ndarray
    height_limited: bool


@dataclass(frozen=True)
class _Cached:
    params: OperatorParams  # the parameters it was computed for (by identity)
    heading: np.ndarray  # (3,) unit ω̂_dc it was computed for
    pose: actuation.ActuatorPose


class OperatingPose:
    """The operating pose per tick (module doc), its offset and axis cached on the
    heading; ``last``: the pose of the last tick that computed one (None before)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.last: actuation.ActuatorPose | None = None
        self._cache: _Cached | None = None

    def at(self, p_capsule: np.ndarray, heading: np.ndarray,
           params: OperatorParams) -> PoseTarget:
        """The pose for the capsule at ``p_capsule`` (3,) m and the unit ``heading``."""
        p, h, c = params, heading, self._cache
        if c is None or c.params is not p or float(c.heading @ h) < _COS_POSE_CACHE:
            pose = actuation.actuator_pose(p_capsule, h, p.d, p.alpha, p.beta)
            self._cache = _Cached(p, h.copy(), pose)
        else:
            q, pc = c.pose, p_capsule.copy()
            pose = actuation.ActuatorPose(pc, q.omega_dc, q.r, pc - q.r, q.axis, q.theta_az,
                                          q.theta_ay)
        target = pose.p_actuator.copy()
        limited = bool(target[2] < self.config.min_height)
        if limited:
            target[2] = self.config.min_height
        self.last = pose
        return PoseTarget(pose, target, limited)


#: the words of a refusal by the force limit (Auto asks the operator on one)
FORCE_LIMIT_WORDS = "above the force limit"


def peak_force(pose: actuation.ActuatorPose, m_actuator: float, m_capsule: float,
               n: int = 24) -> float:
    """N: the largest |F| of the model force on the capsule over a whole actuator turn
    (``n`` angles) at ``pose`` — what any mode can make there."""
    theta = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    f = actuation.force_split(pose, theta, m_actuator, m_capsule).f
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", f, f))))


def force_beyond_limit(p_capsule: np.ndarray | None, heading: np.ndarray,
                       params: OperatorParams, changes: dict, limit: float,
                       m_actuator: float, m_capsule: float) -> str | None:
    """Why ``changes`` (α, d; SI) would raise the model force on the capsule past
    ``limit`` (N), or None: a change is refused only when its peak force is above the
    limit *and* above the current one (a step back towards the limit is always allowed)."""
    if p_capsule is None or not changes:
        return None
    p = replace(params, **changes)
    new = peak_force(actuation.actuator_pose(p_capsule, heading, p.d, p.alpha, p.beta),
                     m_actuator, m_capsule)
    if new <= limit:
        return None
    now = peak_force(actuation.actuator_pose(p_capsule, heading, params.d, params.alpha,
                                             params.beta), m_actuator, m_capsule)
    if new <= now:
        return None
    return (f"the force on the capsule would peak at {new * 1e3:.0f} mN, {FORCE_LIMIT_WORDS} "
            f"of {limit * 1e3:.0f} mN")


def pose_infeasible(p_capsule: np.ndarray | None, heading: np.ndarray,
                    params: OperatorParams, changes: dict, z_min: float,
                    arm: Arm) -> str | None:
    """None if the operating pose for ``params`` with ``changes`` (α, d; SI) keeps the
    magnet's centre at least ``z_min`` (m) above the bed and inside ``arm``'s limits,
    else why not."""
    if p_capsule is None:
        return "no capsule position"
    p = replace(params, **changes)
    pose = actuation.actuator_pose(p_capsule, heading, p.d, p.alpha, p.beta)
    z = float(pose.p_actuator[2])
    if z < z_min:
        return f"magnet {z * 1e3:.0f} mm above the bed, below {z_min * 1e3:.0f} mm"
    try:
        arm.check_pose(pose.p_actuator, pose.axis)
    except LimitViolation as e:
        return str(e)
    return None


class ModelForces:
    """The model forces at the capsule for the display, recomputed every
    ``forces_every`` ticks (between, the last ones)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self._last: ForceSplit | None = None
        self.refused = 0  # poses the force model refused (no forces shown for them)

    def at(self, tick: int, pose: actuation.ActuatorPose | None,
           theta_ax: float) -> ForceSplit | None:
        """f_p, f_l, f_r (3,) N at actuator angle ``theta_ax`` (rad) for ``pose`` (None
        before the first pose, or if the model refuses it)."""
        if pose is None:
            return None
        if tick % self.config.forces_every != 0:
            return self._last
        cfg = self.config
        try:
            fs = actuation.force_split(pose, theta_ax, cfg.m_actuator, cfg.m_capsule)
            forces: ForceSplit | None = ForceSplit(fs.f_p[0], fs.f_l[0], fs.f_r[0],
                                                   float(theta_ax))
        except ValueError as e:  # the model refuses the pose: no forces shown, logged once
            if self.refused == 0:
                log.warning("the force model refuses the actuator pose (%s): no forces "
                            "shown while it does", e)
            self.refused += 1
            forces = None
        self._last = forces
        return forces
