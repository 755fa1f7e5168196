"""Replay a recorded session (MCAP, :mod:`core.recording`) in the console.

* :class:`ReplaySource` — the recording's snapshots (and raw frames) in time order
  under a playhead: ``play()``, ``pause()``, ``seek(t)``, ``set_speed(x)``;
  ``advance()`` moves the playhead by the elapsed (injectable) clock time × speed
  and returns the latest snapshot at or before it. Seeking uses the recording's
  chunk index, so it is fast anywhere in a long file.
* :class:`ReplayFeed` — a :class:`~console.feed.SnapshotFeed` (read-only: it has no
  ``submit``, so the console locks every control that would move hardware) driven
  by a thread that advances a ReplaySource at the display rate.
* :class:`TimelinePanel` — the GUI: a **Time (s)** slider, a **Play/Pause**
  button, a **Playback speed** dropdown and a time readout.

Read-only by construction: nothing here can reach a device.

A recording that cannot be replayed at all (not an MCAP file, no readable snapshot)
raises :class:`~core.recording.RecordingError` from ``ReplayFeed(path)`` (a ValueError:
the console prints it as a one-line error). A damaged one plays what can be read: each
damaged place is logged once as a warning when the playhead reaches it, and the
timeline shows how many messages were unreadable so far.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from console.feed import SnapshotFeed
from core.control_types import Snapshot
from core.layout import grid_positions
from core.recording import RecordingError, RecordingReader
from core.session import RecordingStatus
from core.types import MagFrame, SensorCalibration, field_magnitudes

SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
MAX_SPEED = 64.0
#: when the playhead runs further ahead than this (recording s) of what was decoded,
#: jump there through the index instead of decoding every message in between
CATCH_UP_S = 1.0

_log = logging.getLogger(__name__)


class ReplaySource:
    """Snapshots of a recording under a playhead (thread-safe; times in s, recording clock).

    reader : an open :class:`RecordingReader`
    speed  : playback speed (× real time), 0 < speed ≤ 64
    clock  : wall clock in s (``time.monotonic``); injectable for tests
    frames : also follow the raw frames (for the sensor colours)
    """

    def __init__(
        self,
        reader: RecordingReader,
        speed: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        frames: bool = True,
    ):
        self.reader = reader
        self.clock = clock
        self._want_frames = bool(frames)
        self._lock = threading.RLock()
        self.t_start, self.t_end = reader.time_range
        first = next(reader.snapshots(), None)  # the timeline starts at the first snapshot
        if first is not None:
            self.t_start = min(max(self.t_start, first.t), self.t_end)
        self._speed = 1.0
        self.set_speed(speed)
        self._playing = False
        self._last_clock: float | None = None
        self._playhead = self.t_start
        self._snap_it: Iterator[Snapshot] = iter(())
        self._frame_it: Iterator[MagFrame] = iter(())
        self._next_snap: Snapshot | None = None
        self._next_frame: MagFrame | None = None
        self._current: Snapshot | None = None
        self._frame: MagFrame | None = None
        self._decoded_t = -math.inf
        self.seeks = 0
        self._restart(self.t_start)

    # ------------------------------------------------------------ state
    @property
    def playing(self) -> bool:
        return self._playing

    @property
    def speed(self) -> float:
        return self._speed

    @property
    def position(self) -> float:
        """The playhead (s, recording clock)."""
        return self._playhead

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start

    @property
    def finished(self) -> bool:
        return self._playhead >= self.t_end and self._next_snap is None

    @property
    def snapshot(self) -> Snapshot | None:
        """The latest snapshot at or before the playhead (None before the first)."""
        return self._current

    @property
    def frame(self) -> MagFrame | None:
        """The latest raw frame at or before the playhead."""
        return self._frame

    # ------------------------------------------------------------ control
    def play(self) -> None:
        with self._lock:
            if self.finished:  # play at the end starts over
                self._jump(self.t_start)
            self._playing = True
            self._last_clock = self.clock()

    def pause(self) -> None:
        with self._lock:
            self._advance_clock()
            self._playing = False

    def toggle(self) -> bool:
        """Play ↔ pause; returns ``playing``."""
        if self._playing:
            self.pause()
        else:
            self.play()
        return self._playing

    def set_speed(self, speed: float) -> None:
        speed = float(speed)
        if not (0.0 < speed <= MAX_SPEED and math.isfinite(speed)):
            raise ValueError(f"playback speed must be in (0, {MAX_SPEED:g}]×, got {speed!r}")
        with self._lock:
            if getattr(self, "_playing", False):
                self._advance_clock()  # time so far at the old speed
            self._speed = speed

    def seek(self, t: float) -> Snapshot | None:
        """Move the playhead to ``t`` (clamped to the recording); returns the snapshot shown
        there: the last one at or before ``t`` (the first one if ``t`` precedes it)."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"seek time must be finite, got {t!r}")
        with self._lock:
            self._jump(min(max(t, self.t_start), self.t_end))
            if self._current is None:  # before the first snapshot: show the first
                self._current = self._next_snap
            if self._playing:
                self._last_clock = self.clock()
            self.seeks += 1
            return self._current

    def advance(self) -> Snapshot | None:
        """Move the playhead by the clock time since the last call × speed (when playing)
        and return the snapshot to show. Pauses itself at the end of the recording."""
        with self._lock:
            self._advance_clock()
            if self._playhead - self._decoded_t > CATCH_UP_S:
                self._restart(self._playhead - 0.5 * CATCH_UP_S)
            self._consume()
            if self.finished:
                self._playing = False
            return self._current

    # ------------------------------------------------------------ internals
    def _advance_clock(self) -> None:
        now = self.clock()
        if self._playing and self._last_clock is not None:
            step = (now - self._last_clock) * self._speed
            self._playhead = min(self.t_end, self._playhead + step)
        self._last_clock = now

    def _jump(self, t: float) -> None:
        """Put the playhead at ``t`` (s, inside the recording) and decode up to it."""
        self._restart(t)
        self._playhead = t
        self._consume()

    def _restart(self, t: float) -> None:
        # start a little before t so that "the last snapshot at or before t" is found
        t0 = max(self.t_start, t - 0.5)
        self._snap_it = self.reader.snapshots(start=t0)
        self._next_snap = next(self._snap_it, None)
        self._current = None
        if self._want_frames:
            self._frame_it = self.reader.frames(start=t0)
            self._next_frame = next(self._frame_it, None)
            self._frame = None
        self._decoded_t = t0

    def _consume(self) -> None:
        head = self._playhead + 1e-9
        while self._next_snap is not None and self._next_snap.t <= head:
            self._current = self._next_snap
            self._next_snap = next(self._snap_it, None)
        if self._want_frames:
            while self._next_frame is not None and self._next_frame.t <= head:
                self._frame = self._next_frame
                self._next_frame = next(self._frame_it, None)
        self._decoded_t = self._playhead


class ReplayFeed(SnapshotFeed):
    """``ReplayFeed(path, speed=1.0, loop=False, autoplay=True)``: a recording as the
    console's (read-only) snapshot source; ``start()``, ``close()``, and the timeline
    controls ``play()``, ``pause()``, ``seek(t)``, ``set_speed(x)``."""

    def __init__(self, path, speed: float = 1.0, loop: bool = False, autoplay: bool = True,
                 rate_hz: float = 50.0, clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no such recording: {self.path}")
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0 Hz, got {rate_hz}")
        self.name = self.path.name
        self._reader = RecordingReader(self.path)
        self._reported: set[str] = set()
        self._errors: set[str] = set()
        try:
            self._check_replayable()
            layout = self._reader.layout() or {}
            sp = layout.get("sensor_positions")
            positions = np.asarray(sp, dtype=float) if sp is not None else grid_positions()
            super().__init__(positions)
            self._n_sensors = len(positions)
            self._calibration = self._layout_calibration(layout)
            self.source = ReplaySource(self._reader, speed=speed, clock=clock)
        except BaseException:
            self._reader.close()
            raise
        self.loop, self.autoplay = bool(loop), bool(autoplay)
        self.period = 1.0 / rate_hz
        self.finished = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_frame: MagFrame | None = None
        self._publish()

    def _check_replayable(self) -> None:
        """RecordingError when not one snapshot can be read; warn about damage seen."""
        if next(self._reader.snapshots(), None) is None:
            report = self._reader.report(0, "/controller/state")
            what = "no controller snapshots: nothing to replay"
            if report.lossy:
                what = f"no readable controller snapshots ({report.summary('snapshots')})"
            raise RecordingError(self.path, what)
        self._warn_damage()

    def _warn_damage(self) -> None:
        """Log each damaged place of the recording once, when it is first met."""
        for p in self._reader.problems:
            text = str(p)
            if text not in self._reported:
                self._reported.add(text)
                _log.warning("%s: %s (what can be read is replayed)", self.name, text)

    @property
    def unreadable(self) -> int:
        """Messages found unreadable so far (damaged parts of the recording)."""
        return sum(self._reader.unreadable.values())

    @property
    def damaged(self) -> bool:
        """True once a damaged part of the recording was met."""
        return bool(self._reported)

    # the timeline controls (thread-safe: ReplaySource locks)
    @property
    def speed(self) -> float:
        return self.source.speed

    def play(self) -> None:
        self.finished.clear()
        self.source.play()

    def pause(self) -> None:
        self.source.pause()

    def seek(self, t: float) -> Snapshot | None:
        snap = self.source.seek(t)
        self._publish()
        return snap

    def set_speed(self, speed: float) -> None:
        self.source.set_speed(speed)

    def start(self) -> ReplayFeed:
        if self._thread is None:
            if self.autoplay:
                self.play()
            self._thread = threading.Thread(target=self._run, name="console-replay", daemon=True)
            self._thread.start()
        return self

    def step(self) -> Snapshot | None:
        """Advance and publish once (what the thread does every period)."""
        self.source.advance()
        self._publish()
        self._warn_damage()
        if self.source.finished:
            if self.loop:
                self.source.seek(self.source.t_start)
                self.source.play()
            else:
                self.finished.set()
        return self.source.snapshot

    def _publish(self) -> None:
        snap = self.source.snapshot
        frame = self.source.frame
        field = None
        if frame is not None and frame is not self._last_frame:
            field = self._magnitudes(frame)
            self._last_frame = frame
        if snap is not None:
            self.push(snap, field)

    def _magnitudes(self, frame: MagFrame) -> np.ndarray:
        return field_magnitudes(frame, self._calibration)

    def _layout_calibration(self, layout: dict) -> SensorCalibration | None:
        """The recorded array's calibration (for the sensor colours), None without one; a
        calibration that does not fit the recorded sensors is reported and not used."""
        off, gain = layout.get("calibration_offset"), layout.get("calibration_gain")
        if off is None and gain is None:
            return None
        try:
            return SensorCalibration.from_parts(self._n_sensors, off, gain)
        except ValueError as e:
            _log.warning("%s: the recorded calibration is not used for the sensor colours: %s",
                         self.name, e)
            return None

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.step()
            except Exception as e:  # noqa: BLE001 (a bad message must not kill the replay thread)
                text = f"{type(e).__name__}: {e}"
                if text not in self._errors:  # once each, not 50 times a second
                    self._errors.add(text)
                    _log.error("%s: replay step failed: %s", self.name, text)

    def add_timeline(self, gui, on_seek: Callable[[], None] | None = None,
                     order: float = 5.0) -> TimelinePanel:
        """Put the timeline controls on a viser GUI (``server.gui``: shared by all clients)."""
        return TimelinePanel(gui, self, on_seek=on_seek, order=order)

    def recording(self) -> RecordingStatus:
        """The recording played back (a replay records nothing)."""
        return RecordingStatus(path=str(self.path), replay=True)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._reader.close()


def _speed_label(x: float) -> str:
    return f"{x:g}×"


class TimelinePanel:
    """Replay controls: **Time (s)** slider, **Play**/**Pause**, **Playback speed**.

    Small class over viser handles (callers use ``feed``'s methods, never GUI types);
    ``refresh()`` (called by its own thread at 5 Hz) moves the slider with the playhead.
    """

    def __init__(self, gui, feed: ReplayFeed, on_seek: Callable[[], None] | None = None,
                 order: float = 5.0, refresh_hz: float = 5.0):
        self.feed = feed
        src = feed.source
        self._on_seek = on_seek
        self._lo = round(src.t_start, 2)
        self._hi = max(round(src.t_end, 2), self._lo + 0.01)
        self.folder = gui.add_folder("Replay", order=order)
        with self.folder:
            self.gui_info = gui.add_markdown(self._info_text())
            self.gui_time = gui.add_slider(
                "Time (s)", min=self._lo, max=self._hi, step=0.01,
                initial_value=self._clamp(src.position),
            )
            self.gui_play = gui.add_button("Pause" if src.playing else "Play")
            options = tuple(_speed_label(x) for x in SPEEDS)
            self.gui_speed = gui.add_dropdown("Playback speed", options,
                                              initial_value=_speed_label(src.speed))

        @self.gui_time.on_update
        def _(event) -> None:
            if event.client is None:  # our own refresh() moved it
                return
            self.feed.seek(float(self.gui_time.value))
            if self._on_seek is not None:
                self._on_seek()

        @self.gui_play.on_click
        def _(_event) -> None:
            if self.feed.source.playing:
                self.feed.pause()
            else:
                self.feed.play()
            self.gui_play.label = "Pause" if self.feed.source.playing else "Play"

        @self.gui_speed.on_update
        def _(event) -> None:
            if event.client is None:
                return
            self.feed.set_speed(float(self.gui_speed.value.rstrip("×")))

        self._stop = threading.Event()
        self._period = 1.0 / refresh_hz
        self._thread = threading.Thread(target=self._run, name="replay-timeline", daemon=True)
        self._thread.start()

    def _info_text(self) -> str:
        src = self.feed.source
        state = "playing" if src.playing else ("end" if src.finished else "paused")
        text = (f"**{self.feed.name}** — t = {src.position - src.t_start:.2f} s of "
                f"{src.duration:.2f} s ({state}, {_speed_label(src.speed)}). Read-only replay.")
        if self.feed.damaged:
            text += (f" ⚠ Damaged recording: {self.feed.unreadable} messages unreadable so "
                     "far (see the log).")
        return text

    def _clamp(self, t: float) -> float:
        return min(max(round(t, 2), self._lo), self._hi)

    def refresh(self) -> None:
        src = self.feed.source
        self.gui_time.value = self._clamp(src.position)
        self.gui_play.label = "Pause" if src.playing else "Play"
        self.gui_info.content = self._info_text()

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            try:
                self.refresh()
            except Exception:  # noqa: BLE001 (server gone while shutting down)
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
