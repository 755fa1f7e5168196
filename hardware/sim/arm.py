"""Simulated UR5-like arm: a Cartesian tracker of the actuator centre and rotation axis.

The arm is *advanced by its owner* (the simulated world calls :meth:`SimArm.advance`
each step; nothing here reads a wall clock), so runs are deterministic and as fast
as the world steps.

* position: time-optimal tracking of the target under a speed limit (m/s) and an
  acceleration limit (m/s²), braking in time to stop on the target;
* axis: turns towards the target axis at most ``slew_rad_s`` (rad/s), about the
  axis ⟂ both (shortest arc);
* limits: checked by the :class:`core.devices.Arm` base (as for every arm backend);
  by default a sphere of ``arm_reach_m`` around ``arm_base_position_m`` and the
  minimum height ``arm_min_height_m`` (:func:`sim_arm_limits`); the system
  configuration replaces them with its ``[limits]``;
* faults: :meth:`inject_protective_stop`, :meth:`inject_estop` halt the arm at
  once and make :meth:`servo` / :meth:`move_to` raise until :meth:`clear_faults`.

``move_to`` is blocking in *simulated* time: it sets the target and then calls
the ``step`` callable given at construction (the world passes its own
``SimWorld.step``, so the whole world advances while the arm moves) until the arm
has arrived. Without a ``step`` callable it advances the arm alone.
Defaults from :class:`hardware.sim.params.WorldParams` (UR5 figures, sources there).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from core.devices import (
    Arm,
    ArmLimits,
    ArmState,
    ArmStatus,
    EmergencyStop,
    HardwareError,
    ProtectiveStop,
    WorkspaceError,
)
from core.geometry import accelerate_towards, rotate_towards
from core.geometry import checked_unit as _unit
from core.schedules import stopping_speed
from hardware.sim.params import WorldParams

__all__ = ["SimArm", "WorkspaceError", "sim_arm_limits"]


def sim_arm_limits(p: WorldParams) -> ArmLimits:
    """The simulated UR5's own limits: the sphere of its reach around its base above the
    minimum height (no box), at the arm's speed and wrist slew (WorldParams)."""
    base = np.asarray(p.arm_base_position_m, dtype=float)
    r = float(p.arm_reach_m)
    return ArmLimits(
        workspace_min=(-math.inf, -math.inf, -math.inf),
        workspace_max=(math.inf, math.inf, math.inf),
        min_height=float(p.arm_min_height_m),
        base_position=(float(base[0]), float(base[1]), float(base[2])),
        reach=r,
        max_speed=float(p.arm_speed_m_s),
        max_angular_speed=float(p.arm_slew_rad_s),
    )


class SimArm(Arm):
    """Cartesian actuator-pose tracker with UR5 limits (see module doc)."""

    name = "sim-arm"

    def __init__(
        self,
        p_actuator=(0.0, 0.0, 0.25),
        axis=(1.0, 0.0, 0.0),
        params: WorldParams | None = None,
        step: Callable[[float], None] | None = None,
        clock: Callable[[], float] | None = None,
        tick_s: float = 0.01,
    ):
        p = params or WorldParams()
        super().__init__(sim_arm_limits(p))
        self.speed_m_s = float(p.arm_speed_m_s)
        self.accel_m_s2 = float(p.arm_accel_m_s2)
        self.slew_rad_s = float(p.arm_slew_rad_s)
        self._step = step
        self._clock = clock
        self._own_t = 0.0
        self.tick_s = float(tick_s)
        p0, _ = self.check_pose(p_actuator, axis)
        self._p = p0.copy()
        self._v = np.zeros(3)
        self._axis = _unit(axis, "axis")
        self._target_p = self._p.copy()
        self._target_axis = self._axis.copy()
        self._pstop = False
        self._estop = False
        self._speed_cap = self.speed_m_s
        self._idle = True

    # -- workspace -------------------------------------------------------------------
    @property
    def base_position(self) -> np.ndarray:
        return np.asarray(self.limits.base_position, dtype=float)

    def check_workspace(self, p_actuator, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
        """Raise :class:`WorkspaceError` unless the point (m) is reachable; return it."""
        return self.check_pose(p_actuator, axis)[0]

    # -- commands (limits are checked by the Arm base) ------------------------------
    def _check_ready(self) -> None:
        self._check_faults()

    def _check_faults(self) -> None:
        if self._estop:
            raise EmergencyStop("sim arm: emergency stop engaged; call clear_faults()")
        if self._pstop:
            raise ProtectiveStop("sim arm: protective stop; call clear_faults()")

    def _servo(self, p_actuator: np.ndarray, axis: np.ndarray) -> None:
        """Set the pose target (m, unit axis); the arm tracks it as the world advances."""
        self._check_faults()
        self._target_p = p_actuator.copy()
        self._target_axis = axis.copy()
        self._speed_cap = self.speed_m_s
        self._idle = False

    def default_move_speed(self) -> float:
        return min(self.speed_m_s, self.limits.max_speed)

    def _move_to(self, p_actuator: np.ndarray, axis: np.ndarray, speed: float,
                 timeout_s: float = 30.0) -> None:
        """Go to the pose and return when there (blocking in simulated time, see module doc)."""
        self._servo(p_actuator, axis)
        self._speed_cap = min(self.speed_m_s, speed)
        waited = 0.0
        while not self.arrived():
            if waited > timeout_s:
                raise HardwareError(f"sim arm: move_to did not arrive within {timeout_s} s")
            if self._step is not None:
                self._step(self.tick_s)
            else:
                self.advance(self.tick_s)
            self._check_faults()
            waited += self.tick_s
        self._speed_cap = self.speed_m_s

    def reset_pose(self, p_actuator, axis, check: bool = True) -> None:
        """Put the arm at a pose at rest instantly (simulation set-up; no motion limits).

        ``check=False`` skips the workspace check (for analytic test set-ups only).
        """
        q = self.check_workspace(p_actuator) if check else np.asarray(p_actuator, float)
        self._p = q.reshape(3).copy()
        self._v = np.zeros(3)
        self._axis = _unit(axis, "axis")
        self._target_p = self._p.copy()
        self._target_axis = self._axis.copy()
        self._last_target = None
        self._idle = True

    def arrived(self, tol_m: float = 1e-4, tol_rad: float = 1e-3) -> bool:
        dp = float(np.linalg.norm(self._target_p - self._p))
        da = math.acos(max(-1.0, min(1.0, float(self._axis @ self._target_axis))))
        return dp < tol_m and da < tol_rad and float(np.linalg.norm(self._v)) < 1e-3

    def _stop(self) -> None:
        """Decelerate to rest (target = the stopping point under the acceleration limit)."""
        v = float(np.linalg.norm(self._v))
        stop_p = self._p + (self._v / v) * v * v / (2 * self.accel_m_s2) if v > 0 else self._p
        self._target_p = stop_p
        self._target_axis = self._axis.copy()
        self._idle = False

    def inject_protective_stop(self) -> None:
        self._pstop = True
        self._halt()

    def inject_estop(self) -> None:
        self._estop = True
        self._halt()

    def clear_faults(self) -> None:
        self._pstop = False
        self._estop = False

    def _halt(self) -> None:
        self._v[:] = 0.0
        self._target_p = self._p.copy()
        self._target_axis = self._axis.copy()

    def _shutdown(self) -> None:
        self._stop()

    # -- state ------------------------------------------------------------------------------
    def _now(self) -> float:
        return self._clock() if self._clock is not None else self._own_t


    def state(self) -> ArmState:
        faults = tuple(
            f for f, on in (("protective_stop", self._pstop), ("emergency_stop", self._estop)) if on
        )
        status = ArmStatus(
            ok=not faults,
            protective_stop=self._pstop,
            emergency_stop=self._estop,
            program_running=not self.closed,
            faults=faults,
        )
        return ArmState(self._now(), self._p.copy(), self._axis.copy(), 0.0, status)

    @property
    def position(self) -> np.ndarray:
        """Actual actuator centre (3,) m (a view: do not modify)."""
        return self._p

    @property
    def axis(self) -> np.ndarray:
        """Actual rotation axis (3,) unit (a view: do not modify)."""
        return self._axis

    @property
    def roll(self) -> float:
        """Roll of the actuator frame about its axis (rad): always 0 for this arm."""
        return 0.0

    @property
    def velocity(self) -> np.ndarray:
        return self._v.copy()

    # -- dynamics ------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Move for ``dt`` seconds towards the target within the limits."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self._own_t += dt
        if self._pstop or self._estop or self._idle:
            return
        a, vmax = self.accel_m_s2, self._speed_cap
        e = self._target_p - self._p
        dist = float(np.linalg.norm(e))
        if dist > 1e-12 or np.any(self._v):
            if dist > 1e-12:
                v_stop = stopping_speed(dist, a, dt)
                v_des = (e / dist) * min(vmax, v_stop)
                if dist < min(vmax, v_stop) * dt:
                    v_des = e / dt
            else:
                v_des = np.zeros(3)
            self._v = accelerate_towards(self._v, v_des, a, dt)
            self._p += self._v * dt
            if dist < 1e-9 and float(np.linalg.norm(self._v)) < a * dt:
                self._p = self._target_p.copy()
                self._v[:] = 0.0
        # axis slew (shortest arc, at most slew·dt)
        if not np.array_equal(self._axis, self._target_axis):
            self._axis = rotate_towards(self._axis, self._target_axis, self.slew_rad_s * dt)
        self._idle = (
            not np.any(self._v)
            and np.array_equal(self._p, self._target_p)
            and np.array_equal(self._axis, self._target_axis)
        )
