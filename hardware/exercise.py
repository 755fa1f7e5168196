"""``rrma-hw arm exercise`` (DESIGN.md contract 16): the arm's first-day drill.

Connects the configured arm as the console does (:func:`hardware.opening.open_devices`),
then, at the control rate (the controller's period, 100 Hz):

1. ``circle``  — servo targets on a horizontal circle of radius R about the magnet pose
   read at connect (the axis unchanged), one turn in ``duration_s``;
2. ``hold``    — ``stop()`` once, then one ``state()`` a tick for ``hold_s``, exactly as
   the controller holds the arm while PAUSED;
3. ``circle_again`` — the circle again (the same program must still run);
4. ``approach`` — the blocking approach move (``move_to``) back to the start pose;
5. ``stop`` and ``disconnect``.

Each phase reports its duration and, for the circles, the tracking error (the magnet
position read back against the target of the tick before, mm). A fault ends the drill at
once: one stderr line beginning ``rrma-hw`` that names the device, the phase and the
fault, then a best-effort stop and close bounded in time (a vanished controller must not
hang the command).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from hardware.base import DeviceFault, EmergencyStop, ProtectiveStop
from hardware.opening import open_devices

#: s, the control period the exercise streams at (the controller's, 100 Hz)
CONTROL_PERIOD_S = 0.01
#: s, how long stopping and disconnecting may take after a fault before we give up
CLEANUP_BUDGET_S = 3.0


class ExerciseFault(Exception):
    """A phase failed: ``phase``, the device's exception as ``cause``."""

    def __init__(self, phase: str, cause: BaseException):
        self.phase = phase
        self.cause = cause
        kind = type(cause).__name__
        extra = " (protective stop)" if isinstance(cause, ProtectiveStop) and \
            "protective" not in str(cause).lower() else ""
        super().__init__(f"arm, phase {phase}: {kind}: {cause}{extra}")


def _check(status, where: str) -> None:
    """Raise the typed fault for a status that is not ok (as the controller sees it)."""
    if status.ok:
        return
    faults = ", ".join(status.faults)
    if status.emergency_stop:
        raise EmergencyStop(f"emergency stop {where} ({faults})")
    if status.protective_stop:
        raise ProtectiveStop(f"protective stop {where} ({faults})")
    raise DeviceFault(f"arm status not ok {where}: {faults}")


def _pct(x: list[float], q: float) -> float | None:
    return float(np.percentile(x, q)) if x else None


def _circle_point(p0: np.ndarray, radius: float, frac: float) -> np.ndarray:
    """The circle through p0 (its start), centre p0 − (R, 0, 0), at ``frac`` of a turn."""
    a = 2.0 * math.pi * frac
    return p0 + radius * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])


class _Pacer:
    """Tick at ``period`` on the wall clock, or step a simulated world (simulated time)."""

    def __init__(self, devs, period: float):
        self.period = period
        self.world = devs.world if devs.arm is getattr(devs.world, "arm", None) else None
        self._next = time.perf_counter()

    def wait(self) -> None:
        if self.world is not None:
            self.world.step(self.period)
            return
        self._next += self.period
        delay = self._next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:
            self._next = time.perf_counter()  # late: do not catch up in a burst


def _stream_circle(arm, pacer: _Pacer, p0, axis, radius: float, duration: float) -> dict:
    n = max(1, int(round(duration / pacer.period)))
    errs: list[float] = []
    prev = None
    for k in range(1, n + 1):
        target = _circle_point(p0, radius, k / n)
        arm.servo(target, axis)
        pacer.wait()
        s = arm.state()
        _check(s.status, "while streaming")
        if prev is not None:
            errs.append(1e3 * float(np.linalg.norm(np.asarray(s.p_actuator) - prev)))
        prev = target
    return {"ticks": n, "radius_mm": radius * 1e3,
            "tracking_error_mm_p50": _pct(errs, 50), "tracking_error_mm_p99": _pct(errs, 99),
            "tracking_error_mm_max": max(errs) if errs else None}


def _hold(arm, pacer: _Pacer, hold_s: float) -> dict:
    arm.stop()
    n = max(0, int(round(hold_s / pacer.period)))
    for _ in range(n):
        pacer.wait()
        _check(arm.state().status, "while held")
    return {"ticks": n, "state_reads": n}


def _bounded(fn: Callable[[], object], budget: float) -> str | None:
    """Run ``fn`` in a daemon thread for at most ``budget`` s; why it failed, or None."""
    out: list[str | None] = [f"did not finish within {budget:.1f} s"]

    def run():
        try:
            fn()
            out[0] = None
        except Exception as e:  # noqa: BLE001 - reported, never raised past the fault
            out[0] = f"{type(e).__name__}: {e}"

    t = threading.Thread(target=run, daemon=True, name="rrma-hw-cleanup")
    t.start()
    t.join(budget)
    return out[0]


def run_exercise(config, duration_s: float = 2.0, hold_s: float = 5.0,
                 radius_m: float = 0.005, stderr=None, clock=time.monotonic) -> dict:
    """The drill; returns the JSON-able result (``ok``, ``phases``, ``error``).

    While it runs, what the client libraries print on file descriptor 2 (ur_rtde's
    "control script is not running!", its reconnect attempts) is captured into the
    result's ``client_output``: the only line on stderr is ours, naming the fault."""
    if stderr is not None:
        return _run(config, duration_s, hold_s, radius_m, stderr, clock)
    with _CapturedOutput() as cap:
        res = _run(config, duration_s, hold_s, radius_m, cap.original, clock)
    if cap.text:
        res["client_output"] = cap.text[-4000:]
    return res


def _run(config, duration_s: float, hold_s: float, radius_m: float, stderr, clock) -> dict:

    phases: list[dict] = []
    result: dict = {"ok": False, "phases": phases, "error": None,
                    "duration_s": duration_s, "hold_s": hold_s, "radius_mm": radius_m * 1e3,
                    "control_period_s": CONTROL_PERIOD_S}
    devs = None
    phase = "connect"
    t_phase = clock()

    def done(name: str, **info) -> None:
        nonlocal t_phase
        now = clock()
        phases.append({"name": name, "ok": True, "seconds": now - t_phase, **info})
        t_phase = now

    try:
        devs = open_devices(config, devices=["arm"])
        arm = devs.arm
        s0 = arm.state()
        _check(s0.status, "at connect")
        p0, axis = np.asarray(s0.p_actuator, float).copy(), np.asarray(s0.axis, float).copy()
        done("connect", p_actuator_mm=(1e3 * p0).tolist(), axis=axis.tolist(),
             backend=config.arm.backend)
        pacer = _Pacer(devs, CONTROL_PERIOD_S)
        phase = "circle"
        done(phase, **_stream_circle(arm, pacer, p0, axis, radius_m, duration_s))
        phase = "hold"
        done(phase, **_hold(arm, pacer, hold_s))
        phase = "circle_again"
        pacer = _Pacer(devs, CONTROL_PERIOD_S)
        done(phase, **_stream_circle(arm, pacer, p0, axis, radius_m, duration_s))
        phase = "approach"
        arm.move_to(p0, axis)
        s = arm.state()
        done(phase, error_mm=1e3 * float(np.linalg.norm(np.asarray(s.p_actuator) - p0)))
        phase = "stop"
        arm.stop()
        done(phase)
        counters = getattr(arm, "counters", None)
        if counters is not None:
            result["arm_counters"] = dict(counters)
        phase = "disconnect"
        devs.close()
        devs = None
        done(phase)
        result["ok"] = True
        return result
    except Exception as e:  # noqa: BLE001 - every fault ends the drill, named
        fault = ExerciseFault(phase, e)
        print(f"rrma-hw arm exercise: {fault}", file=stderr, flush=True)
        phases.append({"name": phase, "ok": False, "seconds": clock() - t_phase,
                       "error": f"{type(e).__name__}: {e}"})
        result["error"] = str(fault)
        result["failed_phase"] = phase
        if devs is not None:
            d = devs
            why = _bounded(lambda: (d.arm.stop() if d.arm is not None else None), 1.0)
            why2 = _bounded(d.close, CLEANUP_BUDGET_S - 1.0)
            if why or why2:
                result["cleanup"] = "; ".join(x for x in (why, why2) if x)
        return result


class _CapturedOutput:
    """File descriptors 1 and 2 into a temporary file for a while (C++ libraries
    included): ``original`` is a file on the real stderr for our own lines; stdout stays
    clean for the JSON written after."""

    def __init__(self):
        self.text = ""
        self.original = sys.stderr  # where our own lines go (the real stderr)
        self._saved: dict[int, int] = {}

    def __enter__(self):
        import os
        import tempfile

        sys.stdout.flush()
        sys.stderr.flush()
        self._tmp = tempfile.TemporaryFile(mode="w+b")
        try:
            for fd in (1, 2):
                self._saved[fd] = os.dup(fd)
                os.dup2(self._tmp.fileno(), fd)
            self.original = os.fdopen(os.dup(self._saved[2]), "w", buffering=1)
        except OSError:
            self._restore()
        return self

    def _restore(self) -> None:
        import os

        for fd, saved in self._saved.items():
            os.dup2(saved, fd)
            os.close(saved)
        self._saved.clear()

    def __exit__(self, *exc):
        sys.stdout.flush()
        sys.stderr.flush()
        self._restore()
        if self.original is not sys.stderr:
            self.original.close()
        self._tmp.seek(0)
        self.text = self._tmp.read().decode("utf-8", "replace")
        self._tmp.close()
        return False
