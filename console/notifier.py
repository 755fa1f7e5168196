"""Toasts for what the controller reports: a new fault, a new kind of warning (by its
code, :data:`core.control_types.WARNING_CODES`, so that a warning whose text carries a
live number is one warning), the emergency stop and a fault state. A recurring kind is
toasted once while it persists and at most every :data:`WARNING_REPEAT_S`; the banner
and Status keep it on screen meanwhile."""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable

from console.safety import TOAST_S
from console.warning_text import warning_texts
from core.control_types import ControllerState, Snapshot

WARNING_REPEAT_S = 30.0  # s: a recurring kind of warning is notified at most this often
#: the warning codes that are routine decisions, toasted as information (blue), not as a
#: warning (issue 26: every Auto decision was a yellow Warning every ≈ 10 s)
INFORMATION_CODES = frozenset({"auto"})
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?")

#: (title, body, color, close_s): a toast to every page (console.clients.ClientRegistry)
Broadcast = Callable[[str, str, str, float | None], object]


def warning_kinds(snap: Snapshot) -> tuple[str, ...]:
    """The kind of each of ``snap.warnings``: its code (``Snapshot.warning_codes``); for a
    snapshot without codes (an old recording) its text with the numbers taken out (the
    text may carry a live number: "net roll +78.5 turns …")."""
    if len(snap.warning_codes) == len(snap.warnings):
        return tuple(snap.warning_codes)
    return tuple("text:" + _NUMBER.sub("#", w) for w in snap.warnings)


class Notifier:
    """Decides which of a snapshot's faults and warnings become toasts (module doc).
    ``clock``: monotonic s."""

    def __init__(self, broadcast: Broadcast, clock: Callable[[], float] = time.monotonic,
                 replay: bool = False):
        if replay:  # a replay's toasts say they are the recording's and ask for nothing
            def recorded(title: str, body: str, color: str, close_s: float | None = None):
                return broadcast(f"Recorded: {title}", body, color, close_s)
            self._broadcast: Broadcast = recorded
        else:
            self._broadcast = broadcast
        self.clock = clock
        self._last_faults: tuple[str, ...] = ()
        self._last_warnings: frozenset[str] = frozenset()
        self._warned_at: dict[str, float] = {}

    def state_changed(self, snap: Snapshot | None) -> None:
        """The controller's state changed: the emergency stop and a fault are told."""
        if snap is None:
            return
        state = ControllerState(snap.state)
        if state == ControllerState.ESTOP:
            self._broadcast("Emergency stop", snap.reason or "Motor and arm stopped.", "red",
                            TOAST_S)
        elif state == ControllerState.FAULT:
            self._broadcast("Fault", snap.reason or "Propulsion stopped.", "red", TOAST_S)

    def new(self, snap: Snapshot) -> None:
        """One display step: toast the faults and the kinds of warning not seen at the
        previous one (a fault while in ESTOP/FAULT is the state's own toast)."""
        faults = tuple(snap.faults)
        halted = ControllerState(snap.state) in (ControllerState.ESTOP, ControllerState.FAULT)
        for f in faults:
            if f not in self._last_faults and not halted:
                self._broadcast("Fault", f, "red", TOAST_S)
        self._last_faults = faults
        now = self.clock()
        kinds: dict[str, str] = {}
        for code, w in zip(warning_kinds(snap), warning_texts(snap), strict=True):
            kinds.setdefault(code, w)
        for kind, text in kinds.items():
            if kind in self._last_warnings:
                continue
            if now - self._warned_at.get(kind, -math.inf) >= WARNING_REPEAT_S:
                if kind in INFORMATION_CODES:  # a routine decision: information
                    self._broadcast("Auto", text, "blue", 5.0)
                else:
                    self._broadcast("Warning", text, "yellow", 8.0)
                self._warned_at[kind] = now
        self._last_warnings = frozenset(kinds)
