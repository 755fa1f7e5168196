"""Runners of the controller loop: simulated time (fast) and wall clock (real time).

Both call the very same :meth:`core.controller.Controller.tick`; with a simulated
world each tick is ``world.step(period)`` → ``world.array.read_frame()`` →
``controller.tick(frame)``, so the trajectory depends only on the seed, not on
how fast the machine is.

* :class:`FastRunner` — as fast as the CPU allows (benchmarks, studies).
* :class:`RealtimeRunner` — a thread paced by ``time.perf_counter`` deadlines
  (console, hardware). Without a world it lets the array's blocking
  ``read_frame`` pace the loop (one tick per frame). It records the compute time
  of every tick (``Snapshot.tick_ms``: localization + control + commands) and
  counts missed ticks (a tick that ends after the next tick's deadline).

The world needs ``step(dt)``, ``t`` and ``array.read_frame()`` (``hardware.sim``).
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from core.control_types import Snapshot
from core.devices import DeviceTimeout

log = logging.getLogger(__name__)

#: consecutive ticks that raise before a real-time loop gives up (the console then shows
#: "control loop stopped"); a single failing tick is a latched FAULT and the loop goes on
MAX_FAILED_TICKS = 100


def sense(world, period: float, controller):
    """Advance the simulated world by ``period`` and read its frame (None when the
    controller reads its own array through a link). Never raises: a
    stalled array gives None (the controller's watchdog counts it), any other error of
    the world or the array becomes a latched FAULT of the controller and None."""

    try:
        world.step(period)
    except Exception as e:  # the simulated devices failed: a fault, shown, the loop goes on
        controller.device_fault("simulated world", e)
        return None
    array: Any = world.array
    own: Any = getattr(controller, "array", None)
    if own is not array:
        # the controller has its own array (the simulated board streamed through the
        # serial driver, sim.array_link): it reads its frame itself, as on hardware
        return None
    try:
        return array.read_frame()
    except DeviceTimeout:  # StaleFrame: the watchdog acts after watchdog_timeout
        return None
    except Exception as e:
        controller.device_fault("array", e)
        return None


class FastRunner:
    """Step a simulated world and the controller in simulated time."""

    def __init__(self, world, controller, period: float | None = None):
        self.world = world
        self.controller = controller
        self.period = float(period or controller.config.period)
        if not self.period > 0:
            raise ValueError(f"period must be > 0 s, got {self.period}")
        self.ticks = 0

    def step(self) -> Snapshot:
        """One tick: advance the world by one period, read its frame, tick the controller."""
        frame = sense(self.world, self.period, self.controller)
        self.ticks += 1
        return self.controller.tick(frame)

    def run(
        self,
        duration: float | None = None,
        until: Callable[[Snapshot], bool] | None = None,
        max_ticks: int | None = None,
    ) -> Snapshot | None:
        """Tick until ``duration`` (s of simulated time) has passed, ``until(snapshot)``
        is true, or ``max_ticks``; returns the last snapshot."""
        if duration is None and until is None and max_ticks is None:
            raise ValueError("give duration, until or max_ticks (the run would never end)")
        n = None if duration is None else int(round(duration / self.period))
        if max_ticks is not None:
            n = max_ticks if n is None else min(n, max_ticks)
        snap = None
        k = 0
        while n is None or k < n:
            snap = self.step()
            k += 1
            if until is not None and until(snap):
                break
        return snap


class TickStats:
    """Tick timing statistics (ms) accumulated by a runner."""

    def __init__(self) -> None:
        self.tick_ms: list[float] = []
        self.loop_ms: list[float] = []  # world step + tick, with a world
        self.late_ms: list[float] = []  # start of a tick after its deadline
        self.missed = 0
        self.ticks = 0
        self.startup_ms = float("nan")  # the first tick (initial capsule search), not timed

    def summary(self) -> dict:
        def pct(v, q):
            return float(np.percentile(v, q)) if len(v) else float("nan")

        t = np.asarray(self.tick_ms)
        return {
            "ticks": self.ticks,
            "missed_ticks": self.missed,
            "startup_tick_ms": self.startup_ms,
            "tick_ms_p50": pct(t, 50),
            "tick_ms_p99": pct(t, 99),
            "tick_ms_max": float(t.max()) if len(t) else float("nan"),
            "loop_ms_p50": pct(self.loop_ms, 50),
            "loop_ms_p99": pct(self.loop_ms, 99),
            "late_ms_p99": pct(self.late_ms, 99),
        }


class RealtimeRunner:
    """Run the controller in a thread at wall-clock pace (``start()``/``stop()``).

    world  : a simulated world stepped by one period per tick, or None (hardware:
             the array's ``read_frame`` blocks until the next frame)
    period : s (default: the controller's)
    rt_priority : if given (1–99), the loop thread asks Linux for SCHED_FIFO at this
             priority (needs the privilege; if refused the loop runs normally and
             ``rt_priority_error`` says why). For a dedicated control PC.
    world_clock : "sim" (each tick steps the world by one period: a late tick delays the
             world with the loop) or "wall" (each tick steps it by the wall time since the
             last, at most MAX_WALL_STEP_S: for worlds whose peers run on the wall clock —
             the UR controller emulator, a simulated board behind a pty)
    """

    #: s, the longest wall-clock step of a "wall" world (a stalled process resumes here)
    MAX_WALL_STEP_S = 0.25

    def __init__(self, controller, world=None, period: float | None = None,
                 rt_priority: int | None = None, world_clock: str = "sim"):
        if world_clock not in ("sim", "wall"):
            raise ValueError(f"world_clock must be 'sim' or 'wall', got {world_clock!r}")
        self.world_clock = world_clock
        self._world_wall: float | None = None
        if rt_priority is not None and not (isinstance(rt_priority, int)
                                            and 1 <= rt_priority <= 99):
            raise ValueError(f"rt_priority must be an integer in [1, 99], got {rt_priority!r}")
        self.rt_priority = rt_priority
        self.rt_priority_error: str | None = None
        self.controller = controller
        self.world = world
        self.period = float(period or controller.config.period)
        if not self.period > 0:
            raise ValueError(f"period must be > 0 s, got {self.period}")
        on_wall = getattr(world, "run_on_wall_clock", None)
        if world_clock == "wall" and on_wall is not None:
            # its devices run on between steps (a simulated drive answers where its shaft
            # is when asked), at most one longest step ahead: never past the next step
            on_wall(self.MAX_WALL_STEP_S)
        self.stats = TickStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.error: BaseException | None = None

    # -- lifecycle -----------------------------------------------------------
    def start(self) -> RealtimeRunner:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return self
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, name="rrma-control", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the loop and wait for it (safe to call twice, or before start)."""
        self._stop.set()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> RealtimeRunner:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait_ticks(self, n: int, timeout: float | None = None) -> bool:
        """Block until ``n`` ticks have run in total (True) or ``timeout`` s passed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.stats.ticks < n:
            if not self.running:
                return False
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(self.period / 2)
        return True

    # -- the loop ------------------------------------------------------------
    def _set_priority(self) -> None:
        import os

        assert self.rt_priority is not None
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
        except (AttributeError, OSError) as e:  # not Linux, or not permitted
            self.rt_priority_error = f"SCHED_FIFO {self.rt_priority} refused: {e}"
            log.warning("real-time priority: %s", self.rt_priority_error)

    def _loop(self) -> None:
        if self.rt_priority is not None:
            self._set_priority()
        gc.freeze()  # long-lived set-up objects leave the collector: shorter gen-2 pauses
        self._next_t = time.perf_counter()
        failed = 0
        try:
            while not self._stop.is_set():
                try:
                    self._one_tick()
                    failed = 0
                except Exception as e:  # a tick that raises: FAULT now, the loop goes on
                    failed += 1
                    log.exception("control tick failed (%d in a row)", failed)
                    self.controller.safe_stop(f"control tick failed: {type(e).__name__}: {e}")
                    if failed >= MAX_FAILED_TICKS:
                        raise
                    self._stop.wait(self.period)
        except BaseException as e:  # keep the devices safe whatever happened
            self.error = e
            log.exception("control loop stopped")
            try:
                self.controller.safe_stop(f"control loop stopped: {type(e).__name__}: {e}")
            except Exception:
                log.exception("safe_stop after the loop stopped failed")

    def _one_tick(self) -> None:
        st, period = self.stats, self.period
        start = time.perf_counter()
        if self.world is not None:
            st.late_ms.append(max(0.0, start - self._next_t) * 1e3)
            dt = period
            if self.world_clock == "wall":
                if self._world_wall is not None:
                    dt = min(max(start - self._world_wall, 1e-4), self.MAX_WALL_STEP_S)
                self._world_wall = start
                arr = getattr(self.world, "array", None)
                if arr is not None and dt > 1.5 * period:
                    # the periods this late tick spans had frames the loop did not take: a
                    # late loop (counted in missed ticks), not a gap in the sensor stream
                    arr.superseded = getattr(arr, "superseded", 0) + int(dt / period + 0.5) - 1
            frame = sense(self.world, dt, self.controller)
        else:
            frame = None
        snap = self.controller.tick(frame)
        end = time.perf_counter()
        st.ticks += 1
        st.tick_ms.append(snap.tick_ms)
        st.loop_ms.append((end - start) * 1e3)
        if self.world is None:
            # the array's blocking read paces the loop; a failing array returns at once,
            # so without a fresh frame wait one period (no busy loop)
            if not self.controller.last_frame_fresh:
                self._stop.wait(period)
            return
        self._next_t += period
        if st.ticks == 1:
            # start-up: the first tick runs the global search for the capsule
            # (tens of ms, once); the deadline clock starts after it
            st.startup_ms = (end - start) * 1e3
            self._next_t = end + period
        elif end > self._next_t:  # this tick overran its period
            n_late = int((end - self._next_t) // period) + 1
            st.missed += n_late
            self._next_t += (n_late - 1) * period
            return
        self._stop.wait(max(0.0, self._next_t - time.perf_counter()))
