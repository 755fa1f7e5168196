"""Heavy localization work off the control tick: one job at a time, adopted later.

Some of the localizer's work is ten times a 10 ms tick: the global search for the capsule
(:mod:`.search`) and the self-calibration's window solve (:mod:`.selfcal`). Both are pure
functions of data the tick has; the tick hands them to a :class:`Offload` and adopts the
result ``latency_frames`` frames later:

* :class:`InlineWorker` computes in the caller at once and delivers after exactly
  ``latency_frames`` frames: deterministic, for simulated time and offline tools
  (``latency_frames=0``: the result is adopted in the frame that asked for it).
* :class:`ProcessWorker` computes in a process of its own (spawned: it shares no
  interpreter lock with the control loop): the tick only sends the arguments and, on
  later frames, looks whether the answer has come; it never waits. The answer is adopted
  at the first frame ≥ ``latency_frames`` after the submit at which it has arrived — the
  same frame as :class:`InlineWorker` when the worker is on time; one not there yet at
  the first poll from its due frame on is counted (``late``). An argument that is the
  very object sent last time is not sent again (a constant grid, say). If the worker
  process ends, the error is logged and the work goes on inline (in the tick):
  ``stats()['error']`` says so; a job that raises in the worker is logged with its
  traceback and delivers None. The worker runs at normal priority (SCHED_OTHER), also
  when it is spawned from a real-time (SCHED_FIFO) loop: it is background work.

Both report each job's compute time and the frames from submit to adoption (:meth:`stats`).
Times in ms where a name says so.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

log = logging.getLogger(__name__)

#: s between a search's (or a window solve's) submit and its adoption in a live session:
#: a search takes 40–120 ms of one core (measured: ``rrma-bench realtime`` reports it); the
#: rest is room for a loaded machine. A capsule that moves ≤ 5 mm/s moves ≤ 1.25 mm
#: meanwhile (the polish and the tracker take that up).
OFFLOAD_LATENCY_S = 0.25


@dataclasses.dataclass(frozen=True)
class Found:
    """A job delivered: its value (None if it raised), its compute time and the frames
    since it was submitted."""

    value: Any
    compute_ms: float
    waited_frames: int

    @property
    def solution(self) -> Any:
        """(the search's name for its value)"""
        return self.value


class Offload(Protocol):
    """Where one kind of job runs (one at a time)."""

    latency_frames: int

    @property
    def pending(self) -> bool:
        """A job was submitted and not yet delivered."""

    def submit(self, frame: int, *args) -> bool:
        """Start the job on ``args`` at frame number ``frame``; False if one is pending or
        the worker is still busy with a cancelled one (try again on a later frame)."""

    def poll(self, frame: int) -> Found | None:
        """The job, once it is due at frame number ``frame`` and done; else None."""

    def cancel(self) -> None:
        """Forget the pending job (its answer, if it comes, is dropped)."""

    def stats(self) -> dict:
        """where, latency_frames, jobs, late, compute_ms_last/max, waited_frames_max,
        error."""

    def close(self) -> None:
        """Release the worker (safe twice)."""


class _Stats:
    def __init__(self, latency_frames: int, where: str) -> None:
        self.latency_frames = latency_frames
        self.where = where
        self.jobs = 0
        self.late = 0
        self.compute_ms_last = float("nan")
        self.compute_ms_max = 0.0
        self.waited_frames_max = 0
        self.error: str | None = None

    def delivered(self, found: Found, late: bool = False) -> None:
        self.jobs += 1
        if np.isfinite(found.compute_ms):
            self.compute_ms_last = found.compute_ms
            self.compute_ms_max = max(self.compute_ms_max, found.compute_ms)
        self.waited_frames_max = max(self.waited_frames_max, found.waited_frames)
        if late:
            self.late += 1

    def as_dict(self) -> dict:
        return {"where": self.where, "latency_frames": self.latency_frames,
                "jobs": self.jobs, "late": self.late,
                "compute_ms_last": self.compute_ms_last, "compute_ms_max": self.compute_ms_max,
                "waited_frames_max": self.waited_frames_max, "error": self.error}


def _check_latency(latency_frames) -> int:
    if isinstance(latency_frames, bool) or not isinstance(latency_frames, (int, np.integer)) \
            or latency_frames < 0:
        raise ValueError(f"latency_frames must be an integer >= 0 frames, got "
                         f"{latency_frames!r}")
    return int(latency_frames)


def _timed(fn: Callable, args: tuple) -> tuple[Any, float]:
    t0 = time.perf_counter()
    value = fn(*args)
    return value, (time.perf_counter() - t0) * 1e3


class InlineWorker:
    """``fn(*args)`` in the caller, delivered exactly ``latency_frames`` frames later."""

    def __init__(self, fn: Callable, latency_frames: int = 0):
        self.fn = fn
        self.latency_frames = _check_latency(latency_frames)
        self._job: tuple[int, Any, float] | None = None  # (frame, value, ms)
        self._stats = _Stats(self.latency_frames, "inline")

    @property
    def pending(self) -> bool:
        return self._job is not None

    def submit(self, frame: int, *args) -> bool:
        if self._job is not None:
            return False
        value, ms = _timed(self.fn, args)
        self._job = (frame, value, ms)
        return True

    def poll(self, frame: int) -> Found | None:
        if self._job is None or frame - self._job[0] < self.latency_frames:
            return None
        f0, value, ms = self._job
        self._job = None
        found = Found(value, ms, frame - f0)
        self._stats.delivered(found)
        return found

    def cancel(self) -> None:
        self._job = None

    def stats(self) -> dict:
        return self._stats.as_dict()

    def close(self) -> None:
        self._job = None


class _Same:
    """Stands for "the object sent last time at this position"."""


_SAME = _Same()


def _serve(conn, fn: Callable) -> None:
    """The worker process: (job id, args) → (job id, True, value, compute ms) or (job id,
    False, traceback text, nan); None ends it."""
    import os
    import traceback

    if hasattr(os, "sched_setscheduler"):  # Linux: background work, never real-time
        try:  # (spawned from a SCHED_FIFO loop it would inherit the loop's priority)
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError as e:  # (lowering one's own priority is always permitted)
            log.warning("%s worker: normal scheduling refused (%s)", fn.__name__, e)
    from core import compiled

    compiled.warm_up()  # (the fits it runs: compiled or loaded before it says ready)
    last: tuple = ()
    conn.send("ready")
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the control loop's process is gone
            return
        if msg is None:
            return
        job_id, sent = msg
        args = tuple(last[i] if isinstance(a, _Same) else a for i, a in enumerate(sent))
        last = args
        try:
            value, ms = _timed(fn, args)
            conn.send((job_id, True, value, ms))
        except Exception:  # noqa: BLE001 - reported to the tick, which logs it
            conn.send((job_id, False, traceback.format_exc(), float("nan")))


class ProcessWorker:
    """``fn(*args)`` in a process of its own; the tick never waits for it.

    fn             : a module-level function (the worker imports it by name)
    latency_frames : frames from a submit to the earliest adoption (the same frame as
                     :class:`InlineWorker` gives when the worker is on time)
    start_timeout_s : the constructor waits this long for the worker to have started
                     (imported its code), so that the first job is not late
    name           : the process's name (and in the messages)
    """

    def __init__(self, fn: Callable, latency_frames: int, start_timeout_s: float = 60.0,
                 name: str = "rrma-offload"):
        self.fn = fn
        self.name = name
        self.latency_frames = _check_latency(latency_frames)
        ctx = mp.get_context("spawn")  # no fork of a threaded process
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, fn), name=name, daemon=True)
        self._proc.start()
        child.close()
        try:
            ready = self._conn.poll(start_timeout_s) and self._conn.recv() == "ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            self._stop_process()
            raise RuntimeError(f"the {name} worker did not start within {start_timeout_s:g} s "
                               f"(exit code {self._proc.exitcode})")
        self._next_id = 0
        self._job: tuple[int, int] | None = None  # (job id, frame) of the pending job
        self._late = False  # the pending job was not there when it was due
        self._in_flight: set[int] = set()  # sent, not yet answered (cancelled ones too)
        self._answer: tuple[Any, float] | None = None  # for the pending job
        self._last_sent: tuple = ()
        self._inline: InlineWorker | None = None  # after the worker ended
        self._stats = _Stats(self.latency_frames, "process")
        self._closed = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def pending(self) -> bool:
        if self._inline is not None:
            return self._inline.pending
        return self._job is not None

    @property
    def answered(self) -> bool:
        """The pending job's answer has arrived (never waits)."""
        self._drain()
        return self._inline is not None or self._answer is not None

    def submit(self, frame: int, *args) -> bool:
        if self._inline is not None:
            return self._inline.submit(frame, *args)
        if self._closed:
            raise RuntimeError(f"the {self.name} worker is closed")
        self._drain()
        if self._inline is not None:  # (it ended just now)
            return self._inline.submit(frame, *args)
        if self._job is not None or self._in_flight:
            return False
        self._next_id += 1
        last = self._last_sent
        sent = tuple(_SAME if i < len(last) and a is last[i] else a for i, a in enumerate(args))
        try:
            self._conn.send((self._next_id, sent))
        except (OSError, EOFError) as e:
            self._worker_ended(f"sending a job failed: {type(e).__name__}: {e}")
            return self._inline.submit(frame, *args) if self._inline else False
        self._last_sent = args
        self._job = (self._next_id, frame)
        self._late = False
        self._in_flight.add(self._next_id)
        self._answer = None
        return True

    def poll(self, frame: int) -> Found | None:
        if self._inline is not None:
            return self._inline.poll(frame)
        self._drain()
        if self._inline is not None:
            return None
        if self._job is None:
            return None
        job_id, f0 = self._job
        if frame - f0 < self.latency_frames:
            return None
        if self._answer is None:
            self._late = True
            return None
        value, ms = self._answer
        self._job, self._answer = None, None
        found = Found(value, ms, frame - f0)
        self._stats.delivered(found, self._late)
        return found

    def _drain(self) -> None:
        """Take every answer that has arrived (never waits)."""
        if self._inline is not None:
            return
        try:
            while self._in_flight and self._conn.poll():
                job_id, ok, value, ms = self._conn.recv()
                self._in_flight.discard(job_id)
                if self._job is None or job_id != self._job[0]:
                    continue  # a cancelled job
                if not ok:
                    log.error("a %s job raised in its worker:\n%s", self.name, value)
                    self._stats.error = f"a job raised: {str(value).strip().splitlines()[-1]}"
                    self._answer = (None, float("nan"))
                else:
                    self._answer = (value, float(ms))
        except (EOFError, OSError) as e:
            self._worker_ended(f"{type(e).__name__}: {e}")
            return
        if self._in_flight and not self._proc.is_alive():
            self._worker_ended("it is no longer running")

    def _worker_ended(self, why: str) -> None:
        self._stats.error = (f"the {self.name} worker (pid {self._proc.pid}, exit code "
                             f"{self._proc.exitcode}) ended ({why}): working in the control "
                             "tick")
        log.error("%s", self._stats.error)
        self._inline = InlineWorker(self.fn, self.latency_frames)
        self._inline._stats = self._stats
        self._job, self._answer = None, None
        self._in_flight.clear()

    def cancel(self) -> None:
        if self._inline is not None:
            self._inline.cancel()
        self._job, self._answer = None, None

    def stats(self) -> dict:
        return self._stats.as_dict()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop_process()

    def _stop_process(self) -> None:
        try:
            if self._proc.is_alive():
                try:
                    self._conn.send(None)
                except (OSError, EOFError):
                    pass
                self._proc.join(2.0)
                if self._proc.is_alive():
                    self._proc.terminate()  # its own PID
                    self._proc.join(2.0)
        finally:
            self._conn.close()
