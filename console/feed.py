"""A read-only Snapshot source: the hook that lets the console show something other
than a live controller (a recording, a remote stream, a test).

A :class:`core.session.SessionView` drives :func:`console.app.build_console` read-only;
:class:`SnapshotFeed` is the simplest: whoever produces Snapshots calls ``push()``.
It has no ``submit``, so every console shows read-only controls.
"""

from __future__ import annotations

import threading

import numpy as np

from core.control_types import Snapshot
from core.session import RecordingStatus


class SnapshotFeed:
    """Latest-value holder for Snapshots pushed from any thread (read-only source)."""

    read_only = True

    def __init__(self, sensor_positions=None) -> None:
        self.sensor_positions = (
            None if sensor_positions is None else np.asarray(sensor_positions, dtype=float)
        )
        self._snapshot: Snapshot | None = None
        self._field: np.ndarray | None = None
        self._lock = threading.Lock()
        self.count = 0

    @property
    def snapshot(self) -> Snapshot | None:
        return self._snapshot

    def push(self, snapshot: Snapshot, field_T=None) -> None:
        """Publish a snapshot (and optionally |B| per sensor (N,) T for the sensor colours)."""
        if not isinstance(snapshot, Snapshot):
            raise TypeError(f"snapshot must be a Snapshot, got {type(snapshot).__name__}")
        with self._lock:
            self._snapshot = snapshot
            if field_T is not None:
                self._field = np.asarray(field_T, dtype=float).reshape(-1)
            self.count += 1

    def field_magnitudes(self) -> np.ndarray | None:
        return self._field

    def recording(self) -> RecordingStatus:
        """A feed records nothing."""
        return RecordingStatus()
