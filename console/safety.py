"""The console's safety behaviour, apart from the page: a stopped control loop, the
direct emergency stop, the operator in control going away, a failed recording.

:class:`SafetyWatch` knows the session (:class:`core.session.LiveSession`, or None for a
read-only view, which has no safety path) and speaks through three callables the
console gives it — ``announce(title, body, color, close_s)`` (a toast to every page),
``alert(key, text | None)`` (a persistent red banner line, None clears it) and
``record(kind, details)`` (the session's event record) — so it is tested without viser.
Times are ``time.monotonic()`` s (``clock``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from core.control_types import Command, CommandKind, ControllerState
from core.session import LiveSession, RecordingStatus

log = logging.getLogger("console.app")

#: s: a live controller publishes every 10 ms; a snapshot older than this, seen at two
#: display steps in a row, means the control loop stopped (banner; E-stop goes direct)
LOOP_STALE_S = 0.2
#: s: a toast for what the banner keeps on screen anyway closes itself after this long
TOAST_S = 20.0
#: s: "Control loop stopped" is toasted at most this often (the banner line stays)
LOOP_TOAST_REPEAT_S = 30.0


class SafetyWatch:
    """Loop liveness, the direct E-stop, operator lost and recording failure (module doc)."""

    def __init__(self, session: LiveSession | None, *,
                 announce: Callable[[str, str, str, float | None], object],
                 alert: Callable[[str, str | None], object],
                 record: Callable[[str, dict], object],
                 clock: Callable[[], float] = time.monotonic):
        self.session = session
        self._announce, self._alert, self._record = announce, alert, record
        self.clock = clock
        self._stale_steps = 0  # display steps in a row that saw a stale snapshot
        self._loop_told_at = -float("inf")  # when "Control loop stopped" was last toasted
        self._loop_told = False  # whether it was, for the stop in progress
        self.recording_failed = False

    # -- the control loop's liveness --------------------------------------------------
    def loop_age(self) -> float | None:
        """s since the loop published its latest snapshot; None when unknown (a view, no
        snapshot yet, a snapshot without a publication stamp)."""
        snap = None if self.session is None else self.session.snapshot
        if snap is None or not snap.published_monotonic > 0:
            return None
        return self.clock() - snap.published_monotonic

    def loop_stopped(self) -> bool:
        age = self.loop_age()
        return age is not None and age > LOOP_STALE_S

    @property
    def loop_down(self) -> bool:
        """The loop has been seen stopped at two display steps in a row (the banner)."""
        return self._stale_steps >= 2

    def check_loop(self) -> None:
        """One display step: a banner line, a toast and a record when the loop stops
        publishing; cleared (and told) when it is back."""
        age = self.loop_age()
        was = self.loop_down
        stale = age is not None and age > LOOP_STALE_S
        self._stale_steps = self._stale_steps + 1 if stale else 0
        now = self.loop_down
        if now == was:
            return
        if now:
            assert age is not None
            since = time.strftime("%H:%M:%S", time.localtime(time.time() - age))
            text = (f"Control loop stopped: no controller update since {since}; the display "
                    "is frozen. Emergency stop goes straight to the devices.")
            self._alert("loop", text)  # the banner and this line stay while it lasts
            t = self.clock()
            self._loop_told = t - self._loop_told_at >= LOOP_TOAST_REPEAT_S
            if self._loop_told:  # one toast per LOOP_TOAST_REPEAT_S, not a pile of them
                self._announce("Control loop stopped", text, "red", TOAST_S)
                self._loop_told_at = t
            log.error("rrma-console: %s", text)
            self._record("console", {"note": "control loop stopped", "age_s": age})
        else:
            self._alert("loop", None)
            if self._loop_told:  # the pages were told it stopped: tell them it runs
                self._announce("Control loop running", "Controller updates again.",
                               "green", 5.0)

    # -- emergency stop -----------------------------------------------------------------
    def emergency_stop_direct(self, client_name: str) -> bool:
        """While the loop publishes nothing (it would never apply a queued command): the
        emergency stop straight to the devices. True if done so; False (queue it as
        usual) when the loop runs or the direct path failed (logged)."""
        if self.session is None or not self.loop_stopped():
            return False
        log.warning("rrma-console: control loop stopped: emergency stop by %s sent to the "
                    "devices directly", client_name)
        try:
            self.session.emergency_stop_now(client_name)
        except Exception:  # noqa: BLE001 - the caller queues it too, and we say why
            log.exception("rrma-console: direct emergency stop failed")
            return False
        self._announce("Emergency stop", f"By {client_name}: sent to the devices directly "
                       "(the control loop is not running).", "red", TOAST_S)
        return True

    # -- the operator in control went away --------------------------------------------
    def operator_lost(self, name: str) -> None:
        """Nobody may drive unattended: OPERATOR_LOST pauses propulsion (stops an
        acquisition); every page is told what happened."""
        if self.session is None:
            return
        snap = self.session.snapshot
        state = None if snap is None else ControllerState(snap.state)
        try:
            self.session.submit(Command(CommandKind.OPERATOR_LOST, client=name))
        except Exception:  # noqa: BLE001 - tell the watchers anyway
            log.exception("rrma-console: submitting OPERATOR_LOST for %s failed", name)
        what = {ControllerState.PROPELLING: "propulsion paused",
                ControllerState.ACQUIRING: "acquisition stopped"}.get(
                    state, "control is free")  # type: ignore[arg-type]
        log.warning("rrma-console: operator %s disconnected: %s", name, what)
        self._announce(f"Operator {name} disconnected: {what}",
                       "Take control and press Start to resume." if state in (
                           ControllerState.PROPELLING, ControllerState.ACQUIRING)
                       else "Press Take control to operate.", "yellow", None)

    # -- the recording ----------------------------------------------------------------
    def check_recording(self, status: RecordingStatus, label: str | None) -> None:
        """A banner line and a toast when the recording fails (``label``: its status
        text), cleared when it records again."""
        failed = bool(status.failed)
        if failed == self.recording_failed:
            return
        self.recording_failed = failed
        if failed:
            text = f"Recording {label}: this session is not being recorded."
            self._alert("recording", text)
            self._announce("Recording failed", text, "red", TOAST_S)
        else:
            self._alert("recording", None)
            self._announce("Recording", "Recording again.", "green", 5.0)
