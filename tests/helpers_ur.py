"""A stand-in for ur_rtde's control, receive and dashboard interfaces (shared by the UR5
driver, config, back-to-back interface and emulator tests): one :class:`FakeRobot`
holding the state, the interfaces recording every call on it, and a config and start
pose for :class:`hardware.ur5.UR5Arm`, and a wait that polls an arm at its own pace.

Import as ``from helpers_ur import FakeRobot, ...`` (tests/ is on sys.path under pytest).
"""

from __future__ import annotations

import numpy as np
from conftest import wait_for

from core.actuation import rot_x
from core.frames import axis_frame, make_transform, transform_to_pose


class FakeRobot:
    """Shared state of the stand-in robot: instant tracking of the last target."""

    def __init__(self, tcp_pose):
        self.tcp = list(tcp_pose)
        self.calls: list[tuple] = []
        self.protective = False
        self.estop = False
        self.robot_mode = 7
        self.safety_mode = 1
        self.program_running = True
        self.connect_failures = 0
        self.hosts: list[tuple] = []
        self.tcp_offset = [0.0] * 6
        self.timestamp = 0.0

    def sent(self, name):
        """The recorded calls named ``name`` (``(name, *args)`` each), in order."""
        return [c for c in self.calls if c[0] == name]


class FakeDashboard:
    """ur_rtde's DashboardClient: reports a PolyScope version."""

    def __init__(self, host, version="3.15.7.106331"):
        self.version = version

    def polyscopeVersion(self):
        return self.version

    def disconnect(self):
        pass


class FakeControl:
    """ur_rtde's RTDEControlInterface on a :class:`FakeRobot`: records every call in
    ``robot.calls``, moves the TCP to each target at once; fails to connect while
    ``robot.connect_failures`` > 0."""

    def __init__(self, robot: FakeRobot, host, frequency):
        if robot.connect_failures > 0:
            robot.connect_failures -= 1
            raise RuntimeError(f"Could not connect to: {host}")
        robot.hosts.append(("control", host, frequency))
        self.r = robot

    def _rec(self, name, *args):
        self.r.calls.append((name, *args))

    def setTcp(self, pose):
        self._rec("setTcp", list(pose))
        self.r.tcp_offset = list(pose)
        return True

    def getTCPOffset(self):
        return list(self.r.tcp_offset)

    def isConnected(self):
        return True

    def getAsyncOperationProgress(self):
        return -1

    def moveL(self, pose, speed, acceleration, asynchronous=False):
        self._rec("moveL", list(pose), speed, acceleration)
        self.r.tcp = list(pose)
        return True

    def servoL(self, pose, speed, acceleration, time, lookahead_time, gain):
        self._rec("servoL", list(pose), speed, acceleration, time, lookahead_time, gain)
        self.r.tcp = list(pose)
        return True

    def servoStop(self, a):
        self._rec("servoStop", a)

    def stopL(self, a):
        self._rec("stopL", a)

    def setWatchdog(self, f):
        self._rec("setWatchdog", f)

    def kickWatchdog(self):
        self._rec("kickWatchdog")

    def isProgramRunning(self):
        return self.r.program_running

    def reuploadScript(self):
        self._rec("reuploadScript")
        self.r.program_running = True

    def stopScript(self):
        self._rec("stopScript")

    def disconnect(self):
        self._rec("disconnect_control")


class FakeReceive:
    """ur_rtde's RTDEReceiveInterface on a :class:`FakeRobot`: its TCP pose, modes and
    stop flags; a timestamp advancing 8 ms per read."""

    def __init__(self, robot: FakeRobot, host, frequency):
        robot.hosts.append(("receive", host, frequency))
        self.r = robot

    def getActualTCPPose(self):
        return list(self.r.tcp)

    def isConnected(self):
        return True

    def getTimestamp(self):
        self.r.timestamp += 0.008
        return self.r.timestamp

    def isProtectiveStopped(self):
        return self.r.protective

    def isEmergencyStopped(self):
        return self.r.estop

    def getRobotMode(self):
        return self.r.robot_mode

    def getSafetyMode(self):
        return self.r.safety_mode

    def disconnect(self):
        self.r.calls.append(("disconnect_receive",))


#: a UR5 arm's config table (base and magnet poses in SI: m, deg for the rpy)
ARM_TOML = {
    "arm": {
        "backend": "ur5",
        "host": "10.0.0.5",
        "retry_delay_s": 0.0,
        "base_in_bed": {"position_m": [-0.5, 0.1, 0.02], "rpy_deg": [0.0, 0.0, 90.0]},
        "magnet_in_flange": {
            "position_m": [0.0, 0.0, 0.085],
            "motor_axis": [0.0, 0.0, 1.0],
            "zero_dir": [1.0, 0.0, 0.0],
        },
    }
}

#: a bed pose of the magnet (m) and its axis, where the stand-in robot starts
P0 = np.array([0.0, 0.0, 0.30])
AXIS0 = np.array([1.0, 0.0, 0.0])


def start_pose(cfg, p=P0, axis=AXIS0, roll=0.3):
    """TCP pose (magnet frame in the base frame) for a bed pose with a given roll."""
    T_bed_mag = make_transform(axis_frame(axis) @ rot_x(roll), p)
    return transform_to_pose(np.linalg.inv(cfg.T_bed_base) @ T_bed_mag)


def wait_for_arm(predicate, what: str, timeout: float = 30.0):
    """conftest's ``wait_for`` polling every 5 ms: a predicate reading a
    :class:`hardware.ur5.UR5Arm`'s state or status feeds its RTDE watchdog (as the
    controller's 100 Hz reads do), so a coarser poll could starve the watchdog it waits on.
    ``timeout`` (s) only ends a hung test."""
    return wait_for(predicate, timeout, what, interval=0.005)
