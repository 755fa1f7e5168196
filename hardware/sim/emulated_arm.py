"""The simulated world's actuator carried by the UR controller emulator.

With ``[sim] ur_emulator = "cb3" | "e-series"`` the controller drives the arm through the
real UR5 driver (hardware/ur5.py) and the installed ur_rtde client, against the emulator
(hardware/sim/ur_controller.py) in its own process on a loopback address. The physics must
then see the magnet where the *emulated robot* holds it, not where a simulated arm would:
:class:`EmulatedArmView` takes the world's ``arm`` place and reads the emulator's flange pose
(shared memory, published every controller period) composed with the *true* mounting —
T_bed_base and T_flange_magnet as they are on the bench, which the driver only believes.

The world steps on the wall clock (the real-time runner), as the emulator does; the view
refreshes once per world chunk (``advance``). The emulated robot's faults are the
emulator's (``inject``); the world's own fault injection forwards to it.
"""

from __future__ import annotations

import math

import numpy as np

from core.actuation import rot_x
from core.devices import ArmState, ArmStatus
from core.frames import axis_frame, make_transform, pose_to_transform, roll_of, transform_to_pose

#: the emulator's safety modes that are a protective / emergency stop (UR RTDE guide)
_PSTOP_MODES = (3,)
_ESTOP_MODES = (5, 6, 7)


class EmulatedArmView:
    """The world's view of the emulated robot's magnet (bed frame).

    emulator        : a started :class:`hardware.sim.ur_controller.UREmulator`
    T_bed_base      : (4, 4) the arm base in the bed frame, as it truly stands
    T_flange_magnet : (4, 4) the magnet frame in the flange frame, as truly mounted
                      (the magnet frame's x axis is the motor's rotation axis)
    """

    name = "emulated-ur5-view"

    def __init__(self, emulator, T_bed_base, T_flange_magnet):
        self.emulator = emulator
        self.T_bed_base = np.asarray(T_bed_base, float).copy()
        self.T_flange_magnet = np.asarray(T_flange_magnet, float).copy()
        self._T = np.eye(4)
        self._p = np.zeros(3)
        self._axis = np.array([1.0, 0.0, 0.0])
        self._roll = 0.0
        self._safety = 1
        self._running = True
        self._t = 0.0
        self.closed = False
        self.refresh()

    # -- the emulator's state --------------------------------------------------------
    def refresh(self) -> None:
        """Read the emulator's latest published flange pose."""

        sh = self.emulator.shared()
        T = self.T_bed_base @ pose_to_transform(sh["flange_pose"]) @ self.T_flange_magnet
        self._T = T
        self._p = T[:3, 3].copy()
        axis, roll = roll_of(T[:3, :3])
        self._axis = np.asarray(axis, float)
        self._roll = float(roll)
        self._safety = int(sh["safety_mode"])
        self._running = int(sh["runtime_state"]) == 2
        self._t = float(sh["timestamp"])

    def advance(self, dt: float) -> None:
        """The world's chunk: the robot moved on by itself (wall clock); read where it is."""
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a finite number > 0 s, got {dt}")
        if not self.closed:
            self.refresh()

    @property
    def position(self) -> np.ndarray:
        """The magnet centre (3,) m, bed frame (a view: do not modify)."""
        return self._p

    @property
    def axis(self) -> np.ndarray:
        """The motor's rotation axis (3,) unit, bed frame (a view: do not modify)."""
        return self._axis

    @property
    def roll(self) -> float:
        """The magnet frame's roll about the axis (rad), as the UR5 driver reports it."""
        return self._roll

    @property
    def velocity(self) -> np.ndarray:
        return np.zeros(3)

    def state(self) -> ArmState:
        prot = self._safety in _PSTOP_MODES
        estop = self._safety in _ESTOP_MODES
        faults = tuple(f for f, on in (("protective_stop", prot), ("emergency_stop", estop),
                                       ("program_stopped", not self._running)) if on)
        status = ArmStatus(ok=not faults, protective_stop=prot, emergency_stop=estop,
                           program_running=self._running, faults=faults)
        return ArmState(self._t, self._p.copy(), self._axis.copy(), self._roll, status)

    # -- faults, as the simulated arm offers them (bench.safety) ----------
    def inject_protective_stop(self) -> None:
        self.emulator.inject("protective_stop")

    def inject_estop(self) -> None:
        self.emulator.inject("emergency_stop")

    def clear_faults(self) -> None:
        self.emulator.inject("release")

    def reset_pose(self, p_actuator, axis, check: bool = True) -> None:
        raise RuntimeError("the world's arm is the UR emulator: it cannot be put at a pose "
                           "instantly (restart the session, or move it with the driver)")

    def close(self) -> None:
        """The emulator itself is stopped by whoever started it (Devices.close)."""
        self.closed = True


def flange_pose_for(T_bed_base, T_flange_magnet, p_actuator, axis, roll: float = 0.0):
    """The UR flange pose (base frame) that puts the magnet at (p, ω̂, roll) in the bed."""

    T_bed_mag = make_transform(axis_frame(axis) @ rot_x(roll), p_actuator)
    T = np.linalg.inv(T_bed_base) @ T_bed_mag @ np.linalg.inv(T_flange_magnet)
    return tuple(float(v) for v in transform_to_pose(T))
