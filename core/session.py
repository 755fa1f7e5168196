"""The session layer: what a console (or any front end) may ask of the system it shows.

Two declared interfaces, checked by the type checker where they are implemented and by
:func:`require` where a front end is given one:

* :class:`SessionView` — read-only: the latest snapshot, the operator parameters in
  force, the sensor colours. A replay, a snapshot feed, a watcher.
* :class:`LiveSession` — a running system: commands in, the safety path that bypasses a
  stopped loop (:meth:`LiveSession.emergency_stop_now`), the loop's health, the
  recording's state, the session's own event record, and a world reset.

Implementations: ``console.live.LiveSystem`` (in this process) and
``hardware.loop_process.LoopProcess`` (the loop in a child process) are live;
``console.feed.SnapshotFeed`` and ``console.replay.ReplayFeed`` are views. Nothing here
imports a device or a UI library.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from core.control_types import Command, OperatorParams, Snapshot


@dataclass(frozen=True)
class SessionGeometry:
    """What a front end draws around the capsule, in the bed frame (m): the sensors
    (N, 3), the simulated lumen (centreline (M, 3), radius (M,); None on hardware) and
    where the arm's base stands (3,)."""

    sensor_positions: np.ndarray
    tube: tuple[np.ndarray, np.ndarray] | None
    arm_base: np.ndarray


@dataclass(frozen=True)
class RecordingStatus:
    """The session's recording: ``path`` (None: not recording), ``failed`` with the
    reason ``error`` (the recorder stopped writing: the session goes on unrecorded unless
    configured to stop), ``size_bytes`` written so far; ``replay``: the view plays
    ``path`` back and records nothing."""

    path: str | None = None
    failed: bool = False
    error: str = ""
    size_bytes: int = 0
    replay: bool = False

    @property
    def recording(self) -> bool:
        return self.path is not None and not self.failed and not self.replay


@runtime_checkable
class SessionView(Protocol):
    """What a read-only front end shows (replays, feeds, watchers)."""

    @property
    def read_only(self) -> bool:
        """True for a view that takes no commands (a replay); False for a
        :class:`LiveSession`."""
        ...

    @property
    def snapshot(self) -> Snapshot | None:
        """The latest published snapshot (None before the first)."""
        ...

    def field_magnitudes(self) -> np.ndarray | None:
        """|B| per sensor (N,) T of the latest frame (None: not known)."""
        ...

    def recording(self) -> RecordingStatus:
        """The session's recording now (a replay: the file it plays)."""
        ...


@runtime_checkable
class LiveSession(SessionView, Protocol):
    """A running system a console drives (``read_only`` False)."""

    @property
    def params(self) -> OperatorParams:
        """The operator parameters in force (before the first snapshot too)."""
        ...

    def submit(self, cmd: Command) -> None:
        """Queue a command for the loop's next tick (ValueError: parameters rejected)."""
        ...

    def emergency_stop_now(self, client: str = "local") -> None:
        """Stop every device now, from the caller's thread (the loop may be dead)."""
        ...

    def loop_stats(self) -> dict | None:
        """The loop's health: ``ticks``, ``missed_ticks``, ``tick_ms_p99``, ``period_s``."""
        ...

    @property
    def can_reset_world(self) -> bool:
        """Whether :meth:`reset_world` can rebuild this session (the console offers it)."""
        ...

    def record_event(self, kind: str, details: dict) -> None:
        """Add a front-end event (a refused input, the loop stopping) to the record."""
        ...

    def reset_world(self) -> None:
        """Close and rebuild the system from its configuration (blocks until it runs)."""
        ...


#: the members each interface requires, for :func:`missing`
_MEMBERS: dict[type, tuple[str, ...]] = {
    SessionView: ("read_only", "snapshot", "field_magnitudes", "recording"),
    LiveSession: ("read_only", "snapshot", "field_magnitudes", "recording", "params",
                  "submit", "emergency_stop_now", "loop_stats", "can_reset_world",
                  "record_event", "reset_world"),
}


def missing(source: object, interface: type = LiveSession) -> list[str]:
    """The members of ``interface`` that ``source`` lacks (methods must be callable)."""
    out = []
    for name in _MEMBERS[interface]:
        try:
            v = getattr(source, name)
        except AttributeError:
            out.append(name)
            continue
        except Exception:  # noqa: BLE001 - a property that fails now still exists
            continue
        if name not in ("read_only", "snapshot", "params", "can_reset_world") \
                and not callable(v):
            out.append(name)
    return out


def require(source: object) -> SessionView:
    """``source`` as a :class:`LiveSession` (``read_only`` False) or a
    :class:`SessionView`; TypeError naming what it lacks. A live session missing its
    emergency-stop path must never pass as one that has it."""
    ro = getattr(source, "read_only", None)
    if not isinstance(ro, bool):
        raise TypeError(f"{type(source).__name__} is not a session: it needs a boolean "
                        f"read_only (True for a view, False for a live session), got {ro!r}")
    gaps = missing(source, SessionView if ro else LiveSession)
    if gaps:
        kind = "SessionView" if ro else "LiveSession"
        raise TypeError(f"{type(source).__name__} is not a {kind}: it lacks "
                        + ", ".join(gaps))
    return source  # type: ignore[return-value]
