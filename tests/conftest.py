"""Shared test helpers: waiting on events (never on the wall clock alone), a stand-in
live session validated by the real rules, a simulated ground truth and a propelling
snapshot for the console's tests, and this machine's non-loopback address.

Import them as ``from conftest import StandInSession, make_truth, wait_for`` (tests/ is on
sys.path under pytest). Larger helpers shared by several test modules live beside this
file, named for what they hold, and are imported the same way (``from helpers_x import``):

* ``helpers_controller``: the controller's doubles (arm, motor, array, scripted localizer)
  and ``make``/``run``/``start_propelling``;
* ``helpers_recording``: a recorded session (frames, snapshots, ``record_session``) and
  the equality of what is read back;
* ``helpers_ur``: the stand-in for ur_rtde's interfaces, a UR5 config and start pose.

No test module imports another (tests/test_layers.py checks it).
"""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time

import numpy as np
import pytest

from core import actuation
from core.control_types import (
    Command,
    CommandKind,
    ControllerState,
    ForceSplit,
    OperatorParams,
    Snapshot,
)
from core.controller.autopilot import Autopilot, operator_ranges
from core.controller.config import ControllerConfig, apply_changes
from core.session import RecordingStatus
from core.types import CapsuleEstimate, SimTruth

#: the shared helper modules beside this file: their asserts explain a failure as a test
#: module's do (pytest rewrites them too; registered before any test module imports them)
HELPER_MODULES = ("helpers_controller", "helpers_recording", "helpers_ur")
pytest.register_assert_rewrite(*HELPER_MODULES)


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    """Poll ``predicate`` until it returns something true (returned) or ``timeout`` s
    pass (AssertionError naming ``what``). The timeout is a bound on a hang, not a
    measurement: make it generous."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class StandInSession:
    """A :class:`core.session.LiveSession` with no loop behind it, for console tests.

    ``snapshot`` is what the test sets; while ``alive`` its ``published_monotonic`` is
    refreshed at every read (a running loop publishes every 10 ms), and when ``alive`` is
    set False it ages (a stopped loop). ``submit`` refuses what
    :meth:`core.controller.Controller.submit` refuses, by the controller's own rules (a
    TypeError for what is not a Command; a SET_PARAMS by
    ``core.controller.config.apply_changes``, then applied; an AUTOPILOT command by the
    autopilot's ``check_command``, over the same ranges as the controller's: the same
    ValueError) and records every command accepted; ``emergency_stop_now`` records its
    client in ``direct``; ``record_event`` in ``events``; ``recording_status`` is what
    ``recording()`` reports. ``reset_world`` is not offered (``can_reset_world``).
    """

    read_only = False
    can_reset_world = False

    def __init__(self, snapshot: Snapshot | None = None, *, alive: bool = False,
                 config: ControllerConfig | None = None):
        self._snapshot = snapshot
        self.alive = alive
        self.config = config or ControllerConfig()
        cfg = self.config
        #: the checks of mode Auto's commands, built as the controller builds its own
        self._autopilot = Autopilot(operator_ranges(cfg.min_distance, cfg.max_distance,
                                                    cfg.motor_max_speed))
        self._params = snapshot.params if snapshot is not None else OperatorParams()
        self.commands: list[Command] = []
        self.direct: list[str] = []
        self.events: list[tuple[str, dict]] = []
        self.recording_status = RecordingStatus()
        self.stats: dict | None = None
        self._lock = threading.Lock()

    @property
    def snapshot(self) -> Snapshot | None:
        snap = self._snapshot
        if self.alive and snap is not None:
            snap = self._snapshot = dataclasses.replace(
                snap, published_monotonic=time.monotonic())
        return snap

    @snapshot.setter
    def snapshot(self, snap: Snapshot | None) -> None:
        self._snapshot = snap

    @property
    def params(self) -> OperatorParams:
        return self._params

    def field_magnitudes(self):
        return None

    def submit(self, cmd: Command) -> None:
        if not isinstance(cmd, Command):
            raise TypeError(f"cmd must be a Command, got {type(cmd).__name__}")
        if cmd.kind == CommandKind.SET_PARAMS:
            self._params = apply_changes(self._params, cmd.params, self.config)
        elif cmd.kind == CommandKind.AUTOPILOT:
            self._autopilot.check_command(cmd.params)
        with self._lock:
            self.commands.append(cmd)

    def kinds(self) -> list[CommandKind]:
        return [c.kind for c in self.commands]

    def emergency_stop_now(self, client: str = "local") -> None:
        self.direct.append(client)

    def loop_stats(self) -> dict | None:
        return self.stats

    def recording(self) -> RecordingStatus:
        return self.recording_status

    def record_event(self, kind: str, details: dict) -> None:
        self.events.append((kind, details))

    def reset_world(self) -> None:
        raise NotImplementedError("a stand-in session has no world to reset")


def make_truth(**fields) -> SimTruth:
    """A :class:`core.types.SimTruth` of a capsule at rest 8 cm above the array's centre,
    along x̂ with its moment along ŷ, untwisted, nothing loaded; ``fields`` (SimTruth
    field names, SI) override any of it."""
    base: dict = {name: 0.0 for name in (f.name for f in dataclasses.fields(SimTruth))}
    base.update(capsule_position_m=np.array([0.0, 0.0, 0.08]),
                capsule_axis_dir=np.array([1.0, 0.0, 0.0]),
                capsule_moment_dir=np.array([0.0, 1.0, 0.0]), magnetic_force_N=np.zeros(3),
                s_m=0.0175, lumen_radius_m=0.012, pole_slip_count=0,
                twist_limit_exceeded=False, synchronous=True, finished=False)
    base.update(fields)
    return SimTruth(**base)


def make_live_snapshot(**fields) -> Snapshot:
    """A plausible propelling snapshot for the console (geometry from the RRMA model, SI):
    the capsule at (1, 2, 5) cm heading along (1, 0.2, 0), the actuator at the pose of
    ``params`` (default :class:`OperatorParams`), θ_ax = ``theta_ax`` (rad, default 2),
    its force split from :func:`core.actuation.force_split`; ``fields`` (Snapshot field
    names) override any of it."""
    p_c = np.array([0.01, 0.02, 0.05])
    heading = actuation.unit([1.0, 0.2, 0.0])
    params = fields.pop("params", OperatorParams())
    pose = actuation.actuator_pose(p_c, heading, params.d, params.alpha, params.beta)
    theta = fields.pop("theta_ax", 2.0)
    fs = actuation.force_split(pose, theta, 67.7, 0.93)
    est = CapsuleEstimate(1.0, p_c, np.cross(heading, [0, 0, 1.0]), heading, 0.93, 4e-7,
                          1.2e-3, True)
    base = dict(
        t=1.0, tick=100, state=ControllerState.PROPELLING, reason="", params=params,
        estimate=est, heading=heading, actuator_target=pose.p_actuator,
        actuator_axis=pose.axis, theta_ax=theta, actuator_actual=pose.p_actuator,
        motor_angle_deg=math.degrees(theta), travelled_m=0.0123, speed_m_s=0.0025,
        net_roll_turns=0.25, forces=ForceSplit(fs.f_p[0], fs.f_l[0], fs.f_r[0], theta),
        tick_ms=1.5, loop_hz=100.0,
    )
    base.update(fields)
    return Snapshot(**base)


def non_loopback_address() -> str | None:
    """This machine's address on its default route (IPv4), or None."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent: picks the outgoing interface
            addr = s.getsockname()[0]
    except OSError:
        return None
    return None if addr.startswith("127.") else addr


#: modules whose every test starts a process of its own (the UR emulator, the loop
#: process, a Dask cluster, a script): marked ``slow``, left out by ``make test-fast``
_PROCESS_MODULES = {"test_ur_emulator", "test_emulated_bench", "test_console_loop_process",
                    "test_study", "test_examples"}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Each phase's report on the test item (``item.rep_call`` …): fixtures' teardowns
    see whether the test failed (the browser tests then report their pages)."""
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)


def _module_name(item) -> str:
    return item.module.__name__.rsplit(".", 1)[-1] if item.module else ""


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = _module_name(item)
        cls = item.cls.__name__ if item.cls is not None else ""
        if module in _PROCESS_MODULES or cls.endswith("Emulated"):
            item.add_marker(pytest.mark.slow)
