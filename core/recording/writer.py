"""The writer: :class:`Recorder` records one session to MCAP from one background thread.

:class:`Recorder` takes frames, snapshots, operator commands, events and
configuration from the control loop and writes them from **one background
thread** through a bounded queue, so the 100 Hz loop never waits for the disk.
The MCAP chunk in progress is closed and flushed to the OS at least every
``flush_interval_s`` (1 s), followed by a footer (:mod:`core.recording.mcap_file`): a
process killed mid-session leaves a complete MCAP file, readable by the official
readers too, that misses at most the last second. Log times are Unix-epoch ns: the
wall clock at the first message minus its controller time, plus the controller time
(``rrma.clock`` metadata: the offset; every message still carries ``t``, the
controller clock). The writer thread also encodes the Foxglove views
(:mod:`core.recording.foxglove`) and hands every message to the taps (a live view).
On a write failure (disk full, folder
not writable) the recorder stops, sets :attr:`Recorder.error` and calls
``on_error`` — it never raises into the caller's loop; what the controller does
then (carry on, pause) is the controller's policy.

Metadata records: ``rrma.session`` (format, software version, start time, the
caller's ``provenance`` — e.g. the git commit, which core does not look up — and
``metadata``), ``rrma.clock`` (the log-time offset, at the first message),
``rrma.config`` (the configuration as JSON), ``rrma.session_end`` (statistics,
written by :meth:`Recorder.close`).

Inside: :class:`Recorder` is the caller's side (non-blocking ``write_*``, the queue,
the thread's lifecycle); :class:`_ItemWriter` is the thread's side (queued items →
MCAP messages, derived events, Foxglove views, statistics); :class:`_Output` stamps
log times and feeds the file and the taps; ``mcap_file.McapFile`` owns the open file.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import functools
import json
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from core.control_types import Command, Snapshot
from core.recording.foxglove import STATIC_SCENE_TOPIC, FoxgloveEncoder
from core.recording.foxglove_schemas import LOG_INFO
from core.recording.mcap_file import COMPRESSION, McapFile, NullFile
from core.recording.messages import (
    command_message,
    dumps_json,
    event_message,
    frame_message,
    geometry_message,
    layout_message,
    metadata_strings,
    snapshot_messages,
    to_jsonable,
    to_ns,
)
from core.recording.schemas import FORMAT, PROFILE, SCHEMAS
from core.types import MagFrame

_STOP = object()
_FLUSH = object()

# --------------------------------------------------------------------------
# Session metadata and file names
# --------------------------------------------------------------------------


@functools.cache
def software_version() -> str:
    """The installed rrma-console version (``importlib.metadata``), or "unknown"."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rrma-console")
    except PackageNotFoundError:
        return "unknown"


def _utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.UTC)


def default_recording_path(dir: str | os.PathLike = "recordings", prefix: str = "session") -> Path:
    """``DIR/PREFIX-YYYYmmddTHHMMSS.ffffffZ.mcap`` (UTC; never an existing file)."""
    base = Path(dir)
    stamp = _utc_now().strftime("%Y%m%dT%H%M%S.%fZ")
    p = base / f"{prefix}-{stamp}.mcap"
    k = 1
    while p.exists():
        p = base / f"{prefix}-{stamp}-{k}.mcap"
        k += 1
    return p


def world_recording_path(first: str | os.PathLike, world: int) -> Path:
    """Where world number ``world`` (≥ 2: after a Reset world) of the console session
    whose first world records to ``first`` records: ``<first stem>-world<N>.mcap`` beside
    it (never an existing file: a reset never truncates a recording)."""
    if int(world) < 2:
        raise ValueError(f"world must be >= 2 (the first world records to {first}), "
                         f"got {world}")
    f = Path(first)
    p = f.with_name(f"{f.stem}-world{int(world)}{f.suffix or '.mcap'}")
    k = 1
    while p.exists():
        p = f.with_name(f"{f.stem}-world{int(world)}-{k}{f.suffix or '.mcap'}")
        k += 1
    return p


def _session_metadata(
    flush_interval_s: float,
    compression: str,
    provenance: dict[str, str] | None,
    metadata: dict | None,
) -> dict[str, Any]:
    """The ``rrma.session`` record: what core knows, then ``provenance``, then ``metadata``."""
    session: dict[str, Any] = {
        "format": FORMAT,
        "software_version": software_version(),
        "started_utc": _utc_now().isoformat(),
        "python": sys.version.split()[0],
        "flush_interval_s": flush_interval_s,
        "compression": compression,
    }
    session.update(provenance or {})
    session.update(metadata or {})
    return session


def _check_arguments(
    flush_interval_s: float, compression: str, queue_size: int, block_s: float
) -> None:
    if not (flush_interval_s > 0 and math.isfinite(flush_interval_s)):
        raise ValueError(f"flush_interval_s must be > 0 s, got {flush_interval_s!r}")
    if compression not in COMPRESSION:
        raise ValueError(f"compression must be one of zstd, lz4, none, got {compression!r}")
    if queue_size < 1:
        raise ValueError(f"queue_size must be >= 1, got {queue_size}")
    if not (block_s >= 0 and math.isfinite(block_s)):
        raise ValueError(f"block_s must be >= 0 s, got {block_s!r}")


# --------------------------------------------------------------------------
# The file and the writer thread's side
# --------------------------------------------------------------------------


@dataclasses.dataclass
class _Stats:
    """Counters of one recording: the caller counts drops and queue depth, the writer
    thread the rest; :meth:`Recorder.stats` reads them."""

    messages: int = 0
    frames: int = 0
    snapshots: int = 0
    dropped: int = 0
    bad: int = 0  # items that could not be encoded (skipped, reported on /events)
    high_water: int = 0
    bytes: int = 0
    flushes: int = 0
    flush_ms_max: float = 0.0
    foxglove: int = 0  # Foxglove view messages written (part of ``messages``)
    writer_cpu_s: float = 0.0  # CPU time of the writer thread (set when it ends)
    foxglove_errors: int = 0
    tap_errors: list[str] = dataclasses.field(default_factory=list)
    t_first: float | None = None  # data clock (s) of the earliest / latest message
    t_last: float | None = None

    def note_message(self, t: float) -> None:
        self.messages += 1
        if self.t_first is None or t < self.t_first:
            self.t_first = t
        if self.t_last is None or t > self.t_last:
            self.t_last = t

    @property
    def duration_s(self) -> float:
        if self.t_first is None or self.t_last is None:
            return 0.0
        return self.t_last - self.t_first


class _Output:
    """Where the writer thread's messages go: the file (log time = Unix-epoch ns, module
    doc), then every tap. Keeps the latest message of :data:`LATCHED_TOPICS` for taps
    added later (a live view that connects mid-session needs the layout and the static
    scene)."""

    def __init__(self, mcap: McapFile | NullFile, stats: _Stats) -> None:
        self.mcap = mcap
        self.stats = stats
        self.offset_ns: int | None = None  # Unix ns at controller clock 0
        self.taps: list[Callable[[str, int, bytes], object]] = []
        self.latched: dict[str, tuple[int, bytes]] = {}

    def log_ns(self, t: float) -> int:
        """The log time (Unix-epoch ns) of controller time ``t`` (s). The offset is fixed
        at the first message: the wall clock then, minus its controller time."""
        if self.offset_ns is None:
            self.offset_ns = max(0, time.time_ns() - to_ns(t))
            self.mcap.add_metadata("rrma.clock", clock_metadata(self.offset_ns))
        return self.offset_ns + to_ns(t)

    def add(self, topic: str, t: float, data: bytes) -> None:
        ns = self.log_ns(t)
        self.mcap.add(topic, ns, data, self.stats.messages, time.time_ns())
        self.stats.note_message(t)
        if topic in LATCHED_TOPICS:
            self.latched[topic] = (ns, data)
        for tap in list(self.taps):
            self._call(tap, topic, ns, data)

    def add_tap(self, tap: Callable[[str, int, bytes], object]) -> None:
        """Start calling ``tap(topic, log_time_ns, json_bytes)``, the latched messages first."""
        self.taps.append(tap)
        for topic, (ns, data) in list(self.latched.items()):
            self._call(tap, topic, ns, data)

    def _call(self, tap, topic: str, ns: int, data: bytes) -> None:
        try:
            tap(topic, ns, data)
        except Exception as e:  # noqa: BLE001 (a broken view must not stop the recording)
            if tap in self.taps:
                self.taps.remove(tap)
            self.stats.tap_errors.append(f"{type(e).__name__}: {e}")


def clock_metadata(offset_ns: int) -> dict[str, str]:
    """The ``rrma.clock`` metadata record (how log times relate to the controller clock)."""
    return {"log_time": "unix_epoch_ns", "log_time_offset_ns": str(int(offset_ns)),
            "controller_clock": "t (s) = (log_time - log_time_offset_ns) / 1e9"}


class _ItemWriter:
    """The writer thread's side: queued items → MCAP messages, derived events, the
    Foxglove views (:class:`~core.recording.foxglove.FoxgloveEncoder`), statistics.

    Items: ``("frame", frame, p_a, m_a)``, ``("snapshot", s)``, ``("command", cmd, t)``,
    ``("event", kind, data, t)``, ``("raw", topic, msg)``, ``("metadata", name, data)``,
    ``("tap", fn)``. Commands, events and raw messages without a time, written before any
    frame or snapshot, are held back and stamped with the time of the first one.
    """

    def __init__(self, mcap: McapFile | NullFile, stats: _Stats, foxglove: bool = True,
                 started: str = "") -> None:
        self.out = _Output(mcap, stats)
        self.mcap = mcap
        self.stats = stats
        self.fox = FoxgloveEncoder() if foxglove else None
        self._deferred: list = []
        self._last_state: str | None = None
        self._last_faults: tuple[str, ...] = ()
        self._started = started
        self._ended = False

    def handle_safely(self, item) -> None:
        """Write one item; a message that cannot be encoded is skipped and reported as an
        event (it must not end the recording); I/O errors propagate (they do)."""
        try:
            self._handle(item)
        except OSError:
            raise
        except Exception as e:  # noqa: BLE001
            self.stats.bad += 1
            if self.stats.bad <= 10:
                t = self.stats.t_last if self.stats.t_last is not None else 0.0
                self._add("/events", t, event_message("recorder", {
                    "error": f"message skipped: {type(e).__name__}: {e}",
                    "item": str(item[0])}, t))

    def flush(self) -> None:
        t0 = time.perf_counter()
        self.stats.bytes = self.mcap.flush()
        self.stats.flushes += 1
        self.stats.flush_ms_max = max(self.stats.flush_ms_max, (time.perf_counter() - t0) * 1e3)

    def closing(self) -> None:
        """The last messages, before the last flush: what is held back (no data ever came:
        at t = 0) and the log line that the recording ends (once)."""
        if self._deferred:
            self._write_deferred(0.0)
        st = self.stats
        if st.t_last is not None and not self._ended:
            self._ended = True
            self._fox(st.t_last, "note", LOG_INFO,
                      f"recording ended ({st.frames} frames, {st.snapshots} snapshots, "
                      f"{st.duration_s:.1f} s)")

    def finish(self, end_stats: Callable[[], dict[str, Any]]) -> None:
        """Write what is held back, the ``rrma.session_end`` record (``end_stats()``) and
        the summary; close the file."""
        self.closing()
        self.mcap.add_metadata("rrma.session_end", metadata_strings({
            "ended_utc": _utc_now().isoformat(),
            "log_time_offset_ns": self.out.offset_ns,
            **{k: v for k, v in end_stats().items() if k not in ("path", "error")},
        }))
        self.stats.bytes = self.mcap.finish()

    # ---------------------------------------------------------------- items

    def _add(self, topic: str, t: float, msg: dict, plain: bool = False) -> None:
        """Write one message; ``plain``: msg is JSON data already (skip the conversion)."""
        first = self.out.offset_ns is None
        self.out.add(topic, t, dumps_json(msg if plain else to_jsonable(msg)))
        if first:
            self._fox(t, "note", LOG_INFO, f"recording started{self._started}")

    def _fox(self, t: float, method: str, *args) -> None:
        """The Foxglove messages of ``FoxgloveEncoder.<method>(*args, ns)`` at ``t`` (s).
        A view that cannot be encoded is counted and reported once; it never costs the
        project's own messages (already written)."""
        if self.fox is None:
            return
        try:
            out = getattr(self.fox, method)(*args, self.out.log_ns(t))
            for topic, msg in out:
                self.out.add(topic, t, msg if isinstance(msg, bytes) else dumps_json(msg))
                self.stats.foxglove += 1
        except OSError:
            raise
        except Exception as e:  # noqa: BLE001
            self.stats.foxglove_errors += 1
            if self.stats.foxglove_errors == 1:
                self._add("/events", t, event_message("recorder", {
                    "error": f"Foxglove view not written: {type(e).__name__}: {e}"}, t))

    def _handle(self, item) -> None:
        kind = item[0]
        if kind in ("frame", "snapshot") and self._deferred:
            self._write_deferred(float(item[1].t))
        elif self._needs_time(item):
            self._deferred.append(item)
            return
        if kind == "frame":
            _, frame, p_a, m_a = item
            self._add("/array/frame", float(frame.t), frame_message(frame, p_a, m_a), True)
            self.stats.frames += 1
            if self.fox is not None:
                self.fox.frame(frame)
        elif kind == "snapshot":
            self._write_snapshot(item[1])
        elif kind in ("command", "event", "raw"):
            self._write_message(item)
        elif kind == "metadata":
            _, name, data = item
            self.mcap.add_metadata(name, data)
        elif kind == "tap":
            self.out.add_tap(item[1])

    def _write_message(self, item) -> None:
        """An operator command, an event or a ready message (layout, geometry)."""
        kind = item[0]
        if kind == "command":
            _, cmd, t = item
            msg = command_message(cmd, t)
            self._add("/operator", t, msg)
            self._fox(t, "command", to_jsonable(msg))
        elif kind == "event":
            _, ekind, data, t = item
            self._add("/events", t, event_message(ekind, data, t))
            self._fox(t, "event", ekind, to_jsonable(data))
        else:
            _, topic, msg = item
            t = float(msg.get("t", 0.0))
            self._add(topic, t, msg)
            if topic in _FOX_OF_RAW:
                self._fox(t, _FOX_OF_RAW[topic], msg)

    @staticmethod
    def _needs_time(item) -> bool:
        kind = item[0]
        if kind in ("command", "event"):
            return item[-1] is None
        return kind == "raw" and item[2].get("t") is None

    @staticmethod
    def _stamp(item, t: float):
        kind = item[0]
        if kind == "command":
            return (kind, item[1], t)
        if kind == "event":
            return (kind, item[1], item[2], t)
        return (kind, item[1], {**item[2], "t": t})  # raw

    def _write_deferred(self, t: float) -> None:
        pending, self._deferred = self._deferred, []
        for it in pending:
            self._handle(self._stamp(it, t))

    def _write_snapshot(self, s: Snapshot) -> None:
        """The snapshot's topics, then a ``state`` event when the state changed and a
        ``fault`` event for faults that were not in the previous snapshot, then the
        Foxglove views."""
        t = float(s.t)
        for topic, msg in snapshot_messages(s):
            self._add(topic, t, msg, True)
        self.stats.snapshots += 1
        state = str(s.state.value if isinstance(s.state, enum.Enum) else s.state)
        if state != self._last_state:
            self._write_message(("event", "state", {
                "from": self._last_state, "to": state, "reason": s.reason}, t))
            self._last_state = state
        new = [f for f in s.faults if f not in self._last_faults]
        if new:
            self._write_message(("event", "fault", {"faults": list(new)}, t))
        self._last_faults = tuple(s.faults)
        self._fox(t, "snapshot", s)


#: ready messages whose topic has a Foxglove view: topic → FoxgloveEncoder method
_FOX_OF_RAW = {"/array/layout": "layout", "/scene/geometry": "geometry"}
#: topics a tap added later gets the latest message of first
LATCHED_TOPICS = frozenset({"/array/layout", "/scene/geometry", STATIC_SCENE_TOPIC})


# --------------------------------------------------------------------------
# Recorder
# --------------------------------------------------------------------------


class Recorder:
    """Record one session to ``path`` (MCAP) from a background writer thread.

    path            : the .mcap file (parent folders are created); None: no file, only
                      the taps (:meth:`add_tap`: a live view of a session not recorded)
    metadata        : extra key/values for the ``rrma.session`` metadata record
    flush_interval_s: the chunk in progress is closed and flushed at least this often (s)
    compression     : "zstd" (default), "lz4" or "none"
    fsync           : also ``os.fsync`` at every flush (survives a power cut, not just a
                      killed process; costs a disk sync per second)
    queue_size      : messages buffered between the caller and the writer thread
                      (default 60 000 ≈ 60 s of a 100 Hz session with snapshots)
    on_error        : called once with the error text, from the writer thread the moment a
                      write fails (data reaches the file at every flush, so within one
                      ``flush_interval_s`` of the disk filling up), or from the caller when
                      the file cannot be opened; :attr:`error` is already set then
    block_s         : how long (s) a write may wait for queue space before the message is
                      dropped: 0 (default) for real-time loops, which must never wait;
                      e.g. 60 for headless runs faster than real time, which should not drop
    provenance      : where the software came from, for the ``rrma.session`` record
                      (``git_commit``, ``software_version``, …; the tools pass
                      ``hardware.provenance.source_provenance()``). None: only what core
                      knows (the package version and the start time)
    foxglove        : also write the Foxglove views (transforms, scene, capsule pose,
                      log: :mod:`core.recording.foxglove`), encoded by the writer thread

    Every ``write_*`` method is non-blocking, never raises for I/O problems and
    returns False when the message was not queued (recorder failed or closed, or
    queue full — counted in ``stats()["dropped"]``).
    """

    def __init__(
        self,
        path: str | os.PathLike | None,
        metadata: dict | None = None,
        flush_interval_s: float = 1.0,
        *,
        compression: str = "zstd",
        fsync: bool = False,
        queue_size: int = 60_000,
        on_error: Callable[[str], None] | None = None,
        block_s: float = 0.0,
        provenance: dict[str, str] | None = None,
        foxglove: bool = True,
    ) -> None:
        _check_arguments(flush_interval_s, compression, queue_size, block_s)
        self.block_s = float(block_s)
        self.path = None if path is None else Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = bool(fsync)
        self._on_error = on_error
        self._error: str | None = None
        self._error_lock = threading.Lock()
        self._closed = False
        self._close_lock = threading.Lock()
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._last_t: float | None = None  # data clock (s) of the latest frame/snapshot
        self._stats = _Stats()
        self._wall_start = time.monotonic()
        self._wall_end: float | None = None
        self._thread: threading.Thread | None = None
        self._unsubscribe: list[Callable[[], None]] = []
        session = _session_metadata(self.flush_interval_s, compression, provenance, metadata)
        mcap = self._open(compression, session)
        if mcap is not None:
            started = f" ({session.get('tool', 'rrma-console')} {session['software_version']})"
            self._thread = threading.Thread(
                target=self._run, args=(_ItemWriter(mcap, self._stats, foxglove, started),),
                name="rrma-recorder", daemon=True,
            )
            self._thread.start()

    def _open(self, compression: str, session: dict) -> McapFile | NullFile | None:
        if self.path is None:
            return NullFile()
        try:
            return McapFile(self.path, compression, session, self.fsync, SCHEMAS, PROFILE)
        except OSError as e:
            self._fail(f"cannot write recording {self.path}: {e.strerror or e}")
            return None

    # ---------------------------------------------------------------- status

    @property
    def error(self) -> str | None:
        """None while healthy, else the text of the failure (recording has stopped)."""
        return self._error

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        return self._closed

    @property
    def recording(self) -> bool:
        """True while ``write_*`` calls are accepted: not closed and no failure."""
        return not self._closed and self._error is None

    def stats(self) -> dict[str, Any]:
        """messages, frames, snapshots, bytes, duration_s (data clock), mb_per_min,
        queue_high_water, queue_size, dropped, flushes, flush_ms_max, error."""
        st = self._stats
        dur = st.duration_s
        wall_end = self._wall_end if self._wall_end is not None else time.monotonic()
        return {
            "path": None if self.path is None else str(self.path),
            "messages": st.messages,
            "frames": st.frames,
            "snapshots": st.snapshots,
            "bytes": st.bytes,
            "duration_s": dur,
            "wall_s": wall_end - self._wall_start,
            "mb_per_min": (st.bytes / 1e6) / (dur / 60.0) if dur > 0 else 0.0,
            "queue_high_water": st.high_water,
            "queue_size": self._q.maxsize,
            "dropped": st.dropped,
            "skipped_bad": st.bad,
            "flushes": st.flushes,
            "flush_ms_max": st.flush_ms_max,
            "foxglove_messages": st.foxglove,
            "writer_cpu_s": st.writer_cpu_s,
            "foxglove_errors": st.foxglove_errors,
            "tap_errors": list(st.tap_errors),
            "error": self._error,
        }

    # ---------------------------------------------------------------- writing

    def _put(self, item) -> bool:
        if self._closed or self._error is not None:
            return False
        try:
            if self.block_s > 0:
                self._q.put(item, timeout=self.block_s)
            else:
                self._q.put_nowait(item)
        except queue.Full:
            self._stats.dropped += 1
            if self._stats.dropped == 1:
                # reported once; the session record keeps the count
                self._notify(f"recording queue full ({self._q.maxsize} messages): "
                             "the disk is not keeping up, messages are being dropped")
            return False
        n = self._q.qsize()
        if n > self._stats.high_water:
            self._stats.high_water = n
        return True

    def write_frame(self, frame: MagFrame, actuator_position=None, actuator_moment=None) -> bool:
        """Record a raw magnetometer frame (optionally the actuator pose/moment at it)."""
        self._note_time(frame)
        return self._put(("frame", frame, actuator_position, actuator_moment))

    def write_snapshot(self, snapshot: Snapshot) -> bool:
        """Record a controller snapshot (split over the snapshot topics)."""
        self._note_time(snapshot)
        return self._put(("snapshot", snapshot))

    def _note_time(self, obj) -> None:
        t = getattr(obj, "t", None)  # a malformed object is the writer's problem, not ours
        if isinstance(t, int | float) and math.isfinite(t):
            self._last_t = float(t)

    def write_command(self, cmd: Command, t: float | None = None) -> bool:
        """Record an operator action (kind, changed params, client); ``t`` defaults to the
        time of the latest frame/snapshot (the controller clock; before any: the first)."""
        t = self._last_t if t is None else float(t)
        return self._put(("command", cmd, t))

    def write_event(self, kind: str, data: dict | None = None, t: float | None = None) -> bool:
        """Record an event (fault, state change, note, …)."""
        t = self._last_t if t is None else float(t)
        return self._put(("event", str(kind), dict(data or {}), t))

    def write_layout(
        self,
        sensor_positions,
        *,
        background=None,
        calibration=None,
        capsule_moment: float | None = None,
        actuator_moment: float | None = None,
        period: float | None = None,
        t: float | None = None,
    ) -> bool:
        """Record the array layout (m), background (T), calibration and magnet moments (A·m²)."""
        msg = layout_message(
            sensor_positions, background=background, calibration=calibration,
            capsule_moment=capsule_moment, actuator_moment=actuator_moment, period=period,
            t=self._last_t if t is None else float(t),
        )
        return self._put(("raw", "/array/layout", msg))

    def write_geometry(self, arm_base=None, tube=None, t: float | None = None) -> bool:
        """Record what the 3-D view draws that no snapshot carries: the arm base (3,) m and,
        in simulation, the tube ``(centreline (M, 3) m, radius (M,) m)`` (/scene/geometry
        and the static Foxglove scene)."""
        msg = geometry_message(arm_base, tube, self._last_t if t is None else float(t))
        return self._put(("raw", "/scene/geometry", msg))

    def add_tap(self, tap: Callable[[str, int, bytes], object]) -> bool:
        """Also hand every message the writer thread writes to ``tap(topic, log_time_ns,
        json_bytes)``, from that thread, in order (the latest layout, geometry and static
        scene first). A tap that raises is dropped (``stats()["tap_errors"]``)."""
        return self._put(("tap", tap))

    def write_config(self, config: dict) -> bool:
        """Record the configuration as the ``rrma.config`` metadata record."""
        return self._put(("metadata", "rrma.config", {"json": json.dumps(to_jsonable(config))}))

    def write_metadata(self, name: str, data: dict) -> bool:
        """Record a metadata record ``name`` (values: strings, or JSON-encoded)."""
        return self._put(("metadata", str(name), metadata_strings(data)))

    def flush(self) -> bool:
        """Ask the writer thread to close the current chunk now (non-blocking)."""
        return self._put(_FLUSH)

    # ---------------------------------------------------------------- subscriber

    def close(self, timeout: float = 10.0) -> dict[str, Any]:
        """Write what is queued, the summary and index, and close the file (idempotent).

        Returns :meth:`stats`. Never raises for I/O problems (see :attr:`error`).
        """
        with self._close_lock:
            if self._closed:
                return self.stats()
            self._closed = True
        for unsub in self._unsubscribe:
            try:
                unsub()
            except Exception:  # noqa: BLE001, S110
                pass
        if self._thread is not None:
            self._stop_thread(self._thread, time.monotonic() + timeout)
        self._wall_end = time.monotonic()
        return self.stats()

    def _stop_thread(self, thread: threading.Thread, deadline: float) -> None:
        while True:
            try:
                self._q.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                if self._error is not None or time.monotonic() > deadline:
                    break
        thread.join(timeout=max(0.0, deadline - time.monotonic()))

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- errors

    def _notify(self, text: str) -> None:
        if self._on_error is not None:
            try:
                self._on_error(text)
            except Exception:  # noqa: BLE001, S110 (never into the control loop)
                pass

    def _fail(self, text: str) -> None:
        """Stop for good: ``error`` is set first, then ``on_error`` is called, once."""
        with self._error_lock:
            if self._error is not None:
                return
            self._error = text
        self._notify(text)

    # ---------------------------------------------------------------- the thread

    def _run(self, w: _ItemWriter) -> None:
        cpu0 = time.thread_time()
        try:
            self._write_until_stopped(w)
            self._stats.writer_cpu_s = time.thread_time() - cpu0
            w.finish(self.stats)
        except Exception as e:  # noqa: BLE001 (disk full, EIO, …: stop, report, never raise)
            text = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            self._fail(f"recording to {self.path} stopped: {text} ({type(e).__name__})")
            w.mcap.close_quietly()
            # drain so that producers never see a full queue after a failure
            try:
                while True:
                    self._q.get_nowait()
            except queue.Empty:
                pass

    def _write_until_stopped(self, w: _ItemWriter) -> None:
        """Write queued items, flushing at least every ``flush_interval_s``, until _STOP."""
        next_flush = time.monotonic() + self.flush_interval_s
        stop = False
        while not stop:
            stop, force = self._write_batch(w, next_flush)
            if stop:
                w.closing()  # in the last chunk
            now = time.monotonic()
            if now >= next_flush or stop or force:
                w.flush()
                if now >= next_flush:
                    # keep the cadence: the next deadline counts from this one, not
                    # from the end of a (possibly slow) flush
                    next_flush = max(next_flush + self.flush_interval_s,
                                     time.monotonic() + 0.1 * self.flush_interval_s)

    def _write_batch(self, w: _ItemWriter, next_flush: float) -> tuple[bool, bool]:
        """Write queued items until the queue is empty, the flush deadline passes or a
        sentinel comes; (stop, flush now)."""
        try:
            item = self._q.get(timeout=max(0.0, next_flush - time.monotonic()))
        except queue.Empty:
            return False, False
        while True:
            if item is _STOP:
                return True, False
            if item is _FLUSH:
                return False, True
            w.handle_safely(item)
            if time.monotonic() >= next_flush:
                return False, False
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return False, False
