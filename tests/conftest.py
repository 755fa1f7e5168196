"""Shared test helpers: waiting on events (never on the wall clock alone), a stand-in
live session validated by the real rules and a simulated ground truth to put in a snapshot.

Import them as ``from conftest import StandInSession, make_truth, wait_for`` (tests/ is on
sys.path under pytest).
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from core.control_types import Command, CommandKind, OperatorParams, Snapshot
from core.controller.config import ControllerConfig, apply_changes
from core.session import RecordingStatus
from core.types import SimTruth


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
    set False it ages (a stopped loop). ``submit`` applies a SET_PARAMS with the
    controller's own rules (``core.controller.config.apply_changes``: a ValueError as the
    controller raises) and records every command; ``emergency_stop_now`` records its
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
        if cmd.kind == CommandKind.SET_PARAMS:
            self._params = apply_changes(self._params, cmd.params, self.config)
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


#: modules whose every test starts a process of its own (the UR emulator, the loop
#: process, a Dask cluster, a script): marked ``slow``, left out by ``make test-fast``
_PROCESS_MODULES = {"test_ur_emulator", "test_emulated_bench", "test_console_loop_process",
                    "test_study", "test_examples"}


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        cls = item.cls.__name__ if item.cls is not None else ""
        if module in _PROCESS_MODULES or cls.endswith("Emulated"):
            item.add_marker(pytest.mark.slow)
