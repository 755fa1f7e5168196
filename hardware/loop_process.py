"""The control loop in a process of its own, so that no display can hold it.

:class:`LoopProcess` starts a child process (``multiprocessing`` "spawn") that builds the
one system (``hardware.system.build_system``, real-time runner, the recording) and runs
its loop. The display side — the console's web server, its display thread, the browser's
websocket traffic — then shares no interpreter lock with the loop: the loop's only
neighbours are its own devices' threads and the recorder.

* **Snapshots out, through shared memory.** Every second tick the loop thread pickles
  the latest :class:`~core.control_types.Snapshot` (with the simulated truth), the
  sensors' |B| and the runner's statistics (≈ 30 µs) into one shared-memory slot under a
  sequence lock (:class:`SnapshotSlot`): the writer never waits, the reader retries a
  torn read. A display that is slow or gone costs the loop nothing.
* **Commands in, over a pipe.** ``submit(Command)`` is checked here against the
  operator limits and the controller's configuration (a rejected change raises
  ValueError at once, as ``Controller.submit`` does) and sent to the child, whose
  command thread puts it on the controller's channel.
* **Emergency stop without the loop thread.** An ESTOP is queued like every command
  and the command thread waits ``ESTOP_GRACE_S`` for the loop to apply it; if the loop
  has not, the command thread stops the devices itself
  (``Controller.emergency_stop_now``). ``emergency_stop_now(client)`` (the console's
  direct path when it sees no fresh snapshot) goes to the devices from the command thread
  at once. If the child does not answer at all, :meth:`LoopProcess.close` terminates it
  (SIGTERM: the child stops the devices and closes the recording; SIGKILL after
  ``KILL_AFTER_S``).
* **The child never outlives the console unattended.** It ignores SIGINT (the console
  owns Ctrl-C and tells it to close); when its pipe to the parent breaks (the console
  died) it closes the system — propulsion stopped, devices safe, recording closed.

The console uses it through the same interface as its in-process ``LiveSystem``:
``snapshot``, ``params``, ``submit``, ``emergency_stop_now``, ``record_event``,
``loop_stats``, ``field_magnitudes``, ``recording``, ``reset_world``, ``start``,
``close``, ``loop_summary``, ``describe_close`` and the geometry to draw
(``sensor_positions``, ``tube``, ``arm_base``). Units: SI.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import multiprocessing as mp
import os
import pickle
import signal
import struct
import sys
import threading
import time
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from core.control_types import Command, CommandKind, ControllerState, OperatorParams, Snapshot
from core.controller import apply_changes
from core.recording import world_recording_path
from core.session import RecordingStatus
from hardware.system import FrameTap, build_system, geometry, recording_status, runner_stats

log = logging.getLogger(__name__)

SLOT_BYTES = 1 << 20  # one snapshot payload is a few kB
_HEADER = struct.Struct("<QQ")  # sequence (odd while writing), payload length
PUBLISH_EVERY = 2  # ticks between published snapshots (50 Hz at 100 Hz)
STATS_EVERY = 50  # ticks between runner-statistics updates (2 Hz)
ESTOP_GRACE_S = 0.03  # s for the loop to apply a queued ESTOP before the direct stop
START_TIMEOUT_S = 120.0
KILL_AFTER_S = 5.0


# ---------------------------------------------------------------------------
# the shared-memory slot (sequence lock: one writer, any readers)
# ---------------------------------------------------------------------------
class SnapshotSlot:
    """One payload (bytes) in shared memory under a sequence lock: ``write`` never
    blocks; ``read`` returns the latest complete payload (None before the first, or
    after ``tries`` torn reads in a row) and its sequence number."""

    def __init__(self, name: str | None = None, size: int = SLOT_BYTES):
        self.shm = shared_memory.SharedMemory(name=name, create=name is None,
                                              size=size if name is None else 0)
        self.name = self.shm.name
        buf = self.shm.buf
        assert buf is not None  # open until close()
        self._buf: memoryview = buf
        self._owner = name is None
        self._seq = 0
        if self._owner:
            _HEADER.pack_into(self._buf, 0, 0, 0)

    def write(self, payload: bytes) -> bool:
        n = len(payload)
        buf = self._buf
        if n > len(buf) - _HEADER.size:
            return False
        self._seq += 1  # odd: being written
        _HEADER.pack_into(buf, 0, self._seq, n)
        buf[_HEADER.size:_HEADER.size + n] = payload
        self._seq += 1
        _HEADER.pack_into(buf, 0, self._seq, n)
        return True

    def read(self, tries: int = 20) -> tuple[int, bytes | None]:
        buf = self._buf
        for _ in range(tries):
            seq, n = _HEADER.unpack_from(buf, 0)
            if seq == 0:
                return 0, None
            if seq % 2:
                time.sleep(0)
                continue
            data = bytes(buf[_HEADER.size:_HEADER.size + n])
            if _HEADER.unpack_from(buf, 0)[0] == seq:
                return seq, data
        return -1, None

    def close(self) -> None:
        try:
            self._buf.release()
            self.shm.close()
            if self._owner:
                self.shm.unlink()
        except (FileNotFoundError, BufferError):
            pass


# ---------------------------------------------------------------------------
# |B| per sensor from the controller's frames
# ---------------------------------------------------------------------------
# ---------------------------------------------------------------------------
# the child
# ---------------------------------------------------------------------------
@dataclasses.dataclass
class _Child:
    """The child's system and what it publishes; built again by a world reset."""

    kwargs: dict
    slot: SnapshotSlot
    system: Any = None
    tap: FrameTap = dataclasses.field(default_factory=FrameTap)
    stats: dict = dataclasses.field(default_factory=dict)

    builds: int = 0

    def build(self) -> dict:
        """Build the system; after a world reset its recording goes to a new file beside
        the first (core.recording.world_recording_path): nothing is overwritten."""
        self.builds += 1
        kw = dict(self.kwargs)
        meta = dict(kw.get("record_metadata") or {})
        meta["world"] = self.builds
        kw["record_metadata"] = meta
        if self.builds > 1 and kw.get("record") is not None:
            kw["record"] = world_recording_path(kw["record"], self.builds)
        self.system = sys_ = build_system(runner="realtime", **kw)
        self.tap.set_calibration(getattr(sys_.array, "calibration", None))
        sys_.controller.subscribe_frames(self.tap)
        sys_.controller.subscribe(self._on_snapshot)
        return self.info()

    def info(self) -> dict:
        """What the console draws and checks against (sent once per build)."""
        sys_ = self.system
        geo = geometry(sys_)
        return {"sensor_positions": geo.sensor_positions, "tube": geo.tube,
                "arm_base": geo.arm_base,
                "controller_config": sys_.controller.config,
                "params": sys_.controller.params, "pid": os.getpid()}

    def _on_snapshot(self, snap: Snapshot) -> None:  # the loop thread: ≈ 40 µs / 2 ticks
        if snap.tick % PUBLISH_EVERY:
            return
        sys_ = self.system
        if snap.tick % STATS_EVERY == 0:
            self.stats = runner_stats(sys_.runner, sys_.localizer)
            self.stats["recording"] = recording_status(sys_.recorder)
        truth = getattr(sys_.source, "truth", None)
        if truth is not None:
            snap = dataclasses.replace(snap, truth=truth)
        payload = pickle.dumps((snap, self.tap.magnitudes(), self.stats), protocol=5)
        self.slot.write(payload)

    def handle(self, msg: tuple, conn) -> bool:
        """One message from the console; False when the child should end."""
        kind = msg[0]
        ctl = self.system.controller
        if kind == "submit":
            cmd: Command = msg[1]
            ctl.submit(cmd)
            if cmd.kind == CommandKind.ESTOP:
                self._estop_check(cmd.client)
        elif kind == "estop_now":
            ctl.emergency_stop_now(msg[1])
        elif kind == "event":
            if self.system.recorder is not None:
                self.system.recorder.write_event(msg[1], msg[2])
        elif kind == "start":
            self.system.start()
        elif kind == "reset":
            self.system.close()
            info = self.build()
            self.system.start()
            conn.send(("ready", info))
        elif kind == "close":
            conn.send(("closed", self.close()))
            return False
        return True

    def _estop_check(self, client: str) -> None:
        """The ESTOP is queued; if the loop has not applied it within ESTOP_GRACE_S (a
        stalled loop), stop the devices from this thread."""
        ctl = self.system.controller
        deadline = time.monotonic() + ESTOP_GRACE_S
        while time.monotonic() < deadline:
            if ctl.state == ControllerState.ESTOP:
                return
            time.sleep(0.002)
        log.warning("loop process: ESTOP not applied by the loop within %.0f ms: stopping "
                    "the devices directly", ESTOP_GRACE_S * 1e3)
        ctl.emergency_stop_now(client)

    def close(self) -> dict:
        sys_ = self.system
        summary = dict(sys_.runner.stats.summary()) if sys_.runner is not None else {}
        sys_.close()
        return {"summary": summary, "describe_close": sys_.describe_close()}


def _real_time(priority: int | None) -> str | None:
    """SCHED_FIFO at ``priority`` for this thread and every thread it starts later (the
    loop, the devices' threads, the recorder: they inherit it); why not, or None."""
    if not priority:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as e:  # not Linux, or not permitted
        log.warning("loop process: SCHED_FIFO %d refused (%s): the loop runs at normal "
                    "priority", priority, e)
        return f"SCHED_FIFO {priority} refused: {e}"
    return None


def _child_main(slot_name: str, conn, kwargs: dict, rt_priority: int | None = None) -> None:
    """The loop process: build, tell the console, then serve its messages until
    ``close`` or until the console is gone (then close the system: devices safe)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the console's to handle
    sys.setswitchinterval(0.001)
    _real_time(rt_priority)
    child = _Child(kwargs, SnapshotSlot(slot_name))

    def on_term(_sig, _frame):
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)
    try:
        try:
            conn.send(("ready", child.build()))
        except Exception as e:  # noqa: BLE001 - the console prints it as one line
            conn.send(("error", f"{type(e).__name__}: {e}"))
            return
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the console is gone
                log.error("loop process: the console went away: closing the system")
                break
            try:
                if not child.handle(msg, conn):
                    return
            except Exception:  # noqa: BLE001 - one bad message must not end the loop
                log.exception("loop process: handling %r failed", msg[0])
    finally:
        if child.system is not None:
            child.system.close()  # safe to call twice
        child.slot.close()


# ---------------------------------------------------------------------------
# the console's side
# ---------------------------------------------------------------------------
class LoopProcess:
    """The system's control loop in a child process (module doc); the console's source.

    ``build_kwargs``: ``hardware.system.build_system`` keywords (``config``, ``record``,
    ``record_metadata``, ``controller``, ``stop_on_recording_failure``…; the runner is
    always "realtime"). ``rt_priority`` (1–99, or None): the loop process's threads run
    SCHED_FIFO at this priority, so that no other process (a browser rendering the scene
    on the CPU) delays a tick; refused without the privilege (a warning, normal priority).
    """

    read_only = False
    can_reset_world = True

    def __init__(self, rt_priority: int | None = None, **build_kwargs):
        self._ctx = mp.get_context("spawn")
        self.slot = SnapshotSlot()
        self._conn, child_conn = self._ctx.Pipe(duplex=True)
        self._send_lock = threading.Lock()
        self._reply_lock = threading.Lock()  # one waiter for an answer at a time
        self._kwargs = build_kwargs
        self._proc = self._ctx.Process(target=_child_main, name="rrma-loop",
                                       args=(self.slot.name, child_conn, build_kwargs,
                                             rt_priority))
        self._proc.start()
        child_conn.close()
        self._seq = 0
        self._latest: tuple[Snapshot | None, np.ndarray | None, dict] = (None, None, {})
        self._closed = False
        self.close_result: dict = {}
        try:
            self._take_info(self._wait_reply("ready"))
        except BaseException:
            self._terminate()
            self.slot.close()
            raise

    # -- set-up -------------------------------------------------------------------
    def _request(self, msg: tuple, kind: str, timeout: float = START_TIMEOUT_S):
        """Send ``msg`` and wait for the child's answer of ``kind`` (other senders, an
        E-stop among them, are not held up meanwhile)."""
        with self._reply_lock:
            self._send(*msg)
            return self._wait_reply(kind, timeout)

    def _wait_reply(self, kind: str, timeout: float = START_TIMEOUT_S):
        if not self._conn.poll(timeout):
            raise RuntimeError(f"the loop process did not answer within {timeout:.0f} s")
        try:
            msg = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the loop process exited (code {self._proc.exitcode})") from None
        if msg[0] == "error":
            raise RuntimeError(msg[1])
        if msg[0] != kind:
            raise RuntimeError(f"the loop process answered {msg[0]!r}, expected {kind!r}")
        return msg[1]

    def _take_info(self, info: dict) -> None:
        self.sensor_positions = np.asarray(info["sensor_positions"], dtype=float)
        self.tube = info["tube"]
        self.arm_base = np.asarray(info["arm_base"], dtype=float)
        self.controller_config = info["controller_config"]
        self._params0: OperatorParams = info["params"]
        self.pid = int(info["pid"])

    def _send(self, *msg) -> None:
        with self._send_lock:
            self._conn.send(msg)

    # -- what the console reads ---------------------------------------------------------
    def _read(self) -> tuple[Snapshot | None, np.ndarray | None, dict]:
        if self._closed:  # the slot is gone: the last snapshot read (a display may ask on)
            return self._latest
        seq, data = self.slot.read()
        if data is not None and seq != self._seq:
            self._seq = seq
            self._latest = pickle.loads(data)
        return self._latest

    @property
    def snapshot(self) -> Snapshot | None:
        return self._read()[0]

    @property
    def params(self) -> OperatorParams:
        snap = self.snapshot
        return self._params0 if snap is None else snap.params

    def field_magnitudes(self) -> np.ndarray | None:
        return self._read()[1]

    def loop_stats(self) -> dict:
        return {k: v for k, v in self._read()[2].items() if k != "recording"}

    def recording(self) -> RecordingStatus:
        return self._read()[2].get("recording") or RecordingStatus()

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    # -- what the console sends --------------------------------------------------------
    def submit(self, cmd: Command) -> None:
        """Queue ``cmd`` at the loop (thread-safe). A SET_PARAMS outside the limits raises
        ValueError here, before anything is sent (as ``Controller.submit``)."""
        if not isinstance(cmd, Command):
            raise TypeError(f"cmd must be a Command, got {type(cmd).__name__}")
        if cmd.kind == CommandKind.SET_PARAMS:

            apply_changes(self.params, cmd.params, self.controller_config)
        self._send("submit", cmd)

    def emergency_stop_now(self, client: str = "local") -> None:
        """Straight to the devices from the loop process's command thread (not the loop)."""
        self._send("estop_now", client)

    def record_event(self, kind: str, details: dict) -> None:
        self._send("event", kind, details)

    def start(self) -> None:
        self._send("start")

    def reset_world(self) -> None:
        """Close the system in the loop process and build it again (a fresh simulated
        world); blocks until the new loop runs."""
        self._take_info(self._request(("reset",), "ready"))
        self._latest = (None, None, {})

    # -- shutdown ---------------------------------------------------------------------
    def close(self) -> None:
        """Stop propulsion, the loop, leave the devices safe, close the recording (in the
        loop process), then end it. Safe to call twice; never raises."""
        if self._closed:
            return
        self._closed = True
        try:
            self.close_result = self._request(("close",), "closed", timeout=30.0)
        except Exception as e:  # noqa: BLE001 - ended below whatever happened
            log.error("loop process: no clean close (%s): terminating it", e)
        self._terminate()
        self.slot.close()

    def _terminate(self) -> None:
        p = self._proc
        p.join(KILL_AFTER_S if self.close_result else 0.5)
        if p.is_alive():
            p.terminate()  # SIGTERM: the child closes the system
            p.join(KILL_AFTER_S)
        if p.is_alive():
            log.error("loop process %s did not end: killed", p.pid)
            p.kill()
            p.join(1.0)

    def loop_summary(self) -> dict:
        """The runner's summary at close (ticks, tick p50/p99, missed ticks, …)."""
        return dict(self.close_result.get("summary", {}))

    def describe_close(self) -> str:
        return self.close_result.get("describe_close", "devices: loop process did not "
                                                       "report (terminated)")

    def age_s(self) -> float:
        """s since the latest snapshot was published (inf before the first)."""
        snap = self.snapshot
        return math.inf if snap is None else time.monotonic() - snap.published_monotonic


if __name__ == "__main__":  # the loop alone is a benchmark: bench/loop_alone.py
    sys.exit("python -m hardware.loop_process: moved to `rrma-bench loop` (the same flags)")
