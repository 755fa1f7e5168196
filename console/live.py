"""The live system in this process as the console's session: :class:`LiveSystem`
(``hardware.system.build_system`` with the real-time runner) — and the controller
overrides the console's options make (:func:`controller_overrides`)."""

from __future__ import annotations

import threading
import uuid

import numpy as np

from core.control_types import Command, OperatorParams, Snapshot
from core.runner import RealtimeRunner
from core.session import RecordingStatus
from hardware.system import FrameTap, InProcessSession, geometry, runner_stats


def controller_overrides(twist_action: str | None) -> dict | None:
    """ControllerConfig overrides for the console's options (None: the configuration's)."""
    return None if twist_action is None else {"net_roll_action": twist_action}



class LiveSystem:
    """The one system (``hardware.system.build_system``, real-time runner) in this
    process as the console's :class:`core.session.LiveSession`: what to draw (sensors,
    tube, arm base) and the session itself, delegated to the system's
    :class:`hardware.system.InProcessSession` — which Reset world replaces with a new
    one while the console stays."""

    read_only = False
    can_reset_world = True

    def __init__(self, config_path: str | None = None, record_dir: str | None = None,
                 stop_on_recording_failure: bool = False, twist_action: str | None = None,
                 controller: dict | None = None, rt_priority: int | None = None):
        try:
            from core.recording import default_recording_path
            from hardware.system import build_system
        except ImportError as e:  # a part of the stack is missing from this install
            raise RuntimeError(f"the live console needs {e.name}, which is not available") from e
        self._build_system, self._recording_path = build_system, default_recording_path
        self.worlds = 0  # systems built (1 + the Reset worlds)
        self.session_id = uuid.uuid4().hex  # the console session's, in every recording
        overrides = {**(controller or {}), **(controller_overrides(twist_action) or {})}
        self._args = (config_path, record_dir, stop_on_recording_failure, overrides or None)
        self._rt_priority = rt_priority  # the loop thread's SCHED_FIFO priority, or None
        self._lock = threading.RLock()
        self.field = FrameTap()
        self._build()

    def _build(self) -> None:
        config_path, record_dir, stop_on_failure, overrides = self._args
        # a new file per world (a timestamped name: a Reset world never truncates one)
        record = None if record_dir is None else self._recording_path(record_dir,
                                                                      prefix="console")
        self.worlds += 1
        self.system = self._build_system(config_path, runner="realtime", record=record,
                                         record_metadata={"tool": "rrma-console",
                                                          "session_id": self.session_id,
                                                          "world": self.worlds},
                                         stop_on_recording_failure=stop_on_failure,
                                         controller=overrides, rt_priority=self._rt_priority)
        sys_ = self.system
        self.config, self.devices, self.world = sys_.config, sys_.devices, sys_.world
        self.controller, self.runner, self.recorder = sys_.controller, sys_.runner, sys_.recorder
        assert sys_.source is not None
        self.source: InProcessSession = sys_.source
        array = sys_.array
        self.sensor_positions = np.asarray(array.sensor_positions, dtype=float)
        self.field.set_calibration(getattr(array, "calibration", None))
        self.controller.subscribe_frames(self.field)

    # -- the console's source ---------------------------------------------------
    @property
    def snapshot(self) -> Snapshot | None:
        return self.source.snapshot

    @property
    def params(self) -> OperatorParams:
        return self.controller.params

    def submit(self, cmd: Command) -> None:
        self.source.submit(cmd)

    def emergency_stop_now(self, client: str = "local") -> None:
        self.source.emergency_stop_now(client)

    def reset_world(self) -> None:
        """Close the system (propulsion stopped, devices safe, recording closed) and build
        it again from the same configuration: a fresh simulated world (on hardware: the
        devices reopened). Blocks until the new loop runs."""
        with self._lock:
            self.system.close()
            self._build()
            self.start()

    @property
    def arm_base(self) -> np.ndarray:
        """Where the configured arm's base stands (bed frame, m)."""
        return geometry(self.system).arm_base

    @property
    def tube(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(centreline (M, 3) m, radius (M,) m) of the simulated lumen, None on hardware."""
        return geometry(self.system).tube

    def loop_stats(self) -> dict:
        """The real-time runner's statistics: ``ticks``, ``missed_ticks``, ``tick_ms_p99``
        and ``tick_ms_max`` (over the last 500 ticks, ms), ``period_s``; ``search``: the
        capsule search's (hardware.system.runner_stats)."""
        return runner_stats(self.runner, self.system.localizer)

    def recording(self) -> RecordingStatus:
        return self.source.recording()

    def field_magnitudes(self) -> np.ndarray | None:
        """|B| per sensor (N,) T of the latest frame (the sensor colours)."""
        return self.field.magnitudes()

    def loop_summary(self) -> dict:
        """The runner's summary (ticks, tick p50/p99, missed ticks, …)."""
        runner = self.runner
        assert isinstance(runner, RealtimeRunner)  # the console runs in real time
        return dict(runner.stats.summary())

    def describe_close(self) -> str:
        return self.system.describe_close()

    def record_event(self, kind: str, details: dict) -> None:
        """Record a console event (kind, details) on the session's /events channel."""
        self.source.record_event(kind, details)

    def start(self) -> None:
        self.system.start()

    def close(self) -> None:
        """Stop propulsion, stop the loop, leave the devices safe, close the recording."""
        self.system.close()
