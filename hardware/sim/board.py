"""The acquisition board's simulated peer on a real serial line: a pseudo-terminal.

:class:`PtyBoard` runs a :class:`hardware.array_link.SimulatedBoard` whose bytes go into
the master side of a pty (``os.openpty()``); the reader opens the slave side by name
with pyserial, exactly as it opens ``/dev/ttyACM0`` (termios, ``in_waiting``, select
timeouts, EIO on hang-up are the kernel's, not a stand-in's).

``port`` is a stable name: a symlink in a temporary folder (or ``link_dir``) pointing at
the current pty slave. :meth:`drop` emulates pulling the USB cable — the symlink is
removed and the pty closed (the reader's next read fails with EIO, and the name does
not exist) — and :meth:`reconnect` plugs it back: a new pty, the same name, the
board restarted (seq and clock from 0) unless ``reset=False``. A Linux USB-CDC device
disappears and comes back the same way, often under the same name.

While dropped the board keeps sampling (it is powered on its own) and its bytes are
lost (``bytes_lost``). Bytes the pty cannot take within ``write_timeout_s`` (nobody
reading) are dropped as a board FIFO overflows (``bytes_overflowed``), so the stream the
reader sees may hold a cut-off frame, as a real one does.
"""

from __future__ import annotations

import collections
import errno
import os
import select
import tempfile
import threading
import time
import tty
from pathlib import Path

from core.devices import DeviceTimeout
from hardware.array_link import AK8963_IN_MPU9250, SimulatedBoard


class PtyBoard:
    """A simulated acquisition board behind a pty (``start()``, ``stop()``, ``port``).

    source     : a :class:`MagnetometerArray` or a callable ``() -> (readings (N, 3) T,
                 valid (N,))`` (as :class:`SimulatedBoard`)
    axis_map   : the reader's axis map (the board sends sensor axes)
    period     : s between frames (wall clock); None: as fast as the source allows
    hold_s     : s, a bridge's latency timer (FTDI: 0.016): frames arrive in bursts
    link_dir   : folder of the stable name (default: a temporary folder, removed on stop)
    name       : file name of the stable name in it
    write_timeout_s : s a write may wait for room in the pty before bytes are dropped

    Fault injection: :meth:`corrupt_next`, :meth:`truncate_next`, :attr:`paused`
    (stall), :meth:`drop` / :meth:`reconnect`. Counters: ``board.sent``,
    ``board.corrupted``, ``board.truncated``, ``drops``, ``bytes_lost``,
    ``bytes_overflowed``. A context manager; :meth:`stop` is safe to call twice and
    closes every fd it opened.
    """

    def __init__(self, source, axis_map=AK8963_IN_MPU9250, period: float | None = 0.01, *,
                 n_sensors: int | None = None, hold_s: float = 0.0,
                 link_dir: str | os.PathLike | None = None, name: str = "ttyACM-rrma",
                 write_timeout_s: float = 0.05):
        if not 0 < write_timeout_s <= 5.0:
            raise ValueError(f"write_timeout_s must be in (0, 5] s, got {write_timeout_s}")
        if not name or "/" in name:
            raise ValueError(f"name must be a file name (no '/'), got {name!r}")
        self._tmp = (tempfile.TemporaryDirectory(prefix="rrma-pty-")
                     if link_dir is None else None)
        folder = Path(self._tmp.name if self._tmp is not None else link_dir)  # type: ignore[arg-type]
        self.port = str(folder / name)
        self.write_timeout_s = float(write_timeout_s)
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_path: str | None = None  # the current /dev/pts/N (None while dropped)
        self.drops = 0
        self.bytes_lost = 0  # written while dropped
        self.bytes_overflowed = 0  # the pty had no room within write_timeout_s
        self._stopped = False
        self.board = SimulatedBoard(source, self, axis_map=axis_map, period=period,
                                    n_sensors=n_sensors, hold_s=hold_s)
        try:
            self._attach()
        except BaseException:
            self._cleanup_dir()
            raise

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> PtyBoard:
        self.board.start()
        return self

    def stop(self) -> None:
        """Stop the board, close the pty, remove the name (safe to call twice)."""
        if self._stopped:
            return
        self._stopped = True
        self.board.stop()
        self._detach()
        self._cleanup_dir()

    def __enter__(self) -> PtyBoard:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- fault injection -------------------------------------------------------------
    @property
    def paused(self) -> threading.Event:
        """Set → the board stalls (no frames); clear → it streams again."""
        return self.board.paused

    def corrupt_next(self, frames: int = 1, offset: int | None = None) -> None:
        self.board.corrupt_next(frames, offset)

    def truncate_next(self, frames: int = 1, keep_bytes: int | None = None) -> None:
        self.board.truncate_next(frames, keep_bytes)

    @property
    def connected(self) -> bool:
        return self._master is not None

    def drop(self) -> None:
        """Pull the cable: the name vanishes and the pty closes (the reader gets EIO)."""
        if self._stopped:
            raise RuntimeError("PtyBoard.drop() after stop()")
        self._detach()
        self.drops += 1

    def reconnect(self, reset: bool = True) -> None:
        """Plug it back: a new pty under the same name; ``reset``: the board restarted."""
        if self._stopped:
            raise RuntimeError("PtyBoard.reconnect() after stop()")
        if self.connected:
            raise RuntimeError(f"PtyBoard {self.port}: reconnect() while connected")
        if reset:
            self.board.reset()
        self._attach()

    # -- the board's writer ------------------------------------------------------------
    def write(self, data: bytes) -> int:
        """The board's output: into the pty master (non-blocking, bounded wait)."""
        view = memoryview(data)
        with self._lock:
            fd = self._master
            if fd is None:
                self.bytes_lost += len(view)
                return len(data)
            while view:
                try:
                    k = os.write(fd, view)
                    view = view[k:]
                    continue
                except BlockingIOError:
                    pass
                except OSError as e:
                    if e.errno != errno.EIO:
                        raise
                    # no slave open at the moment (the reader is between close and reopen)
                    self.bytes_lost += len(view)
                    return len(data)
                _, w, _ = select.select([], [fd], [], self.write_timeout_s)
                if not w:
                    self.bytes_overflowed += len(view)
                    break
        return len(data)

    # -- pty plumbing ------------------------------------------------------------------
    def _attach(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # no echo, no CR/LF translation (pyserial sets raw again)
            os.set_blocking(master, False)
            path = os.ttyname(slave)
            tmp = f"{self.port}.new"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(path, tmp)
            os.replace(tmp, self.port)  # atomic: the name never names a half-made link
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        with self._lock:
            self._master, self._slave, self.slave_path = master, slave, path

    def _detach(self) -> None:
        with self._lock:
            master, slave = self._master, self._slave
            self._master = self._slave = self.slave_path = None
        try:
            os.unlink(self.port)
        except FileNotFoundError:
            pass
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)

    def _cleanup_dir(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


class StepSampler:
    """A board source that samples a simulated array once per world step.

    A simulated world exists only at its steps: a board thread reading it on its own
    clock pairs the field of one step with the actuator state the controller reads at
    the next (up to a period later, plus the thread's scheduling), which no real board
    does to a real field. This source waits for a step (``world.add_step_listener``),
    then reads the array and sends at once (the board's ``period`` is None). A step of
    several periods (a late loop on the wall clock) gives that many frames, as a real
    board would have sent over that time (the reader passes over the older ones).
    ``timeout_s`` without a step: the source is stale (the board skips).
    """

    def __init__(self, world, array=None, period: float = 0.01, timeout_s: float = 0.1):
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        self.array = array if array is not None else world.array
        self.period = float(period)
        self.timeout_s = float(timeout_s)
        self._cond = threading.Condition()
        now = time.monotonic()
        #: sample times (wall s) of the frames still to send; the first: at power-on
        self._stamps: collections.deque[float] = collections.deque([now], maxlen=64)
        self._last_t = float(world.t)
        self._last_wall = now
        self._frame: tuple | None = None
        world.add_step_listener(self._on_step)

    def _on_step(self, t: float) -> None:
        # the field is sampled here, in the stepping thread, at the step's end: the
        # world as it is now, never half-way through the next step
        f = self.array.read_frame()
        with self._cond:
            n = max(1, int((t - self._last_t) / self.period + 0.5))
            now = time.monotonic()
            w0 = self._last_wall
            self._stamps.extend(w0 + (now - w0) * k / n for k in range(1, n + 1))
            self._last_t, self._last_wall = t, now
            self._frame = (f.readings, f.valid)
            self._cond.notify_all()

    def __call__(self):
        """(readings, valid, sample time on the wall clock): a step of n periods gives n
        frames stamped evenly from the previous step to this one, sent in order (a board
        thread that fell behind sends the backlog, up to 64 frames)."""

        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._stamps), self.timeout_s):
                raise DeviceTimeout(f"no world step within {self.timeout_s} s")
            stamp = self._stamps.popleft()
            frame = self._frame
        if frame is None:
            f = self.array.read_frame()
            frame = (f.readings, f.valid)
            with self._cond:
                self._frame = frame
        return frame[0], frame[1], stamp
