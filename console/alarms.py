"""Managed alarms after IEC 60601-1-8's model (issue 26): every alarm condition the console
detects has a priority (high / medium / low) and a category (clinical: the patient and the
capsule; technical: the equipment), and is *latched*: raised with its time, shown until
the operator acknowledges it — also after its condition has ended — and logged (raised,
ended, acknowledged, by whom) on the page and in the session's recording.

A non-latching alarm (``AlarmSpec.latching`` False: the loop running late, a low-priority
technical one) goes when its condition ends.

Acknowledging an alarm whose condition persists keeps it on screen, marked acknowledged
(no flashing, no sound, no new toast) until the condition ends; one whose condition has
ended is removed. A condition that returns after that is a new alarm.

Ordering (the banner, the Alarms panel): clinical before technical, then high before
medium before low, then unacknowledged first, then ongoing before ended (latched), then
newest first — so a technical alarm never crowds out a clinical one, and an alarm whose
condition has ended (still shown until acknowledged) never heads the banner above one that
is still going on.

Pure logic (no viser): :class:`AlarmManager` is fed the conditions present at each
display step (:meth:`AlarmManager.update`) by console.status_view; console.alarm_view
draws it.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum


class Priority(IntEnum):
    """IEC 60601-1-8 alarm priorities (higher value: more urgent)."""

    LOW = 1
    MEDIUM = 2
    HIGH = 3

    @property
    def word(self) -> str:
        return self.name


@dataclass(frozen=True)
class AlarmSpec:
    """What an alarm condition is: its priority, category, operator-language title and
    what to do (the engineering detail comes with each occurrence)."""

    code: str
    priority: Priority
    clinical: bool
    title: str
    advice: str
    #: latched until acknowledged (IEC 60601-1-8 lets a low-priority technical alarm go
    #: when its condition ends: nothing to do at the bed)
    latching: bool = True


#: every alarm condition the console raises, by code
SPECS: dict[str, AlarmSpec] = {s.code: s for s in (
    AlarmSpec("backward", Priority.HIGH, True, "Capsule sliding BACKWARD",
              "Stop. Then lower α or bring the magnet closer (smaller d) before Start."),
    AlarmSpec("uncommanded", Priority.HIGH, True, "Capsule moving while not propelled",
              "Check the patient and the magnet; Emergency stop if the magnet is moving."),
    AlarmSpec("twist", Priority.HIGH, True, "Twist alarm: the capsule has turned too far",
              "Switch Mode to RRMA (it does not wind the bowel up), or Stop and unwind."),
    AlarmSpec("force", Priority.HIGH, True, "Force on the capsule above the limit",
              "Stop, or lower α / move the magnet away (larger d): the capsule may be "
              "pressing on an obstruction."),
    AlarmSpec("obstruction", Priority.HIGH, True, "Capsule stuck: possible obstruction",
              "Do not push harder. Stop, check the position, then try RRMA or another "
              "heading."),
    AlarmSpec("lost", Priority.HIGH, True, "Capsule not located",
              "Propulsion holds the magnet still. Keep the patient still; if it persists, "
              "Stop and check the sensor array."),
    AlarmSpec("fault", Priority.HIGH, True, "Device fault: propulsion stopped",
              "Check the device named below, then press Reset."),
    AlarmSpec("end_of_tube", Priority.LOW, True, "End of the tube reached (simulation)",
              "Stop, or Reset world to start again."),
    AlarmSpec("recording", Priority.MEDIUM, False, "Recording failed",
              "The session goes on unrecorded: note what happens, check the disk."),
    AlarmSpec("loop", Priority.LOW, False, "Control loop running late",
              "Nothing to do at the bed; close other programs on this computer.",
              latching=False),
)}


@dataclass(frozen=True)
class Condition:
    """An alarm condition present now: its live text and the engineering detail."""

    text: str = ""
    detail: str = ""


@dataclass
class Alarm:
    """One latched alarm (times: the manager's clock, Unix s)."""

    spec: AlarmSpec
    raised_at: float
    text: str
    detail: str = ""
    active: bool = True  # its condition is present
    ended_at: float = math.nan
    acknowledged_by: str | None = None
    acknowledged_at: float = math.nan
    number: int = 0  # the session's alarm count when raised (a new alarm: a new number)

    @property
    def code(self) -> str:
        return self.spec.code

    @property
    def acknowledged(self) -> bool:
        return self.acknowledged_by is not None

    def sort_key(self) -> tuple:
        return (not self.spec.clinical, -int(self.spec.priority), self.acknowledged,
                not self.active, -self.raised_at)


@dataclass(frozen=True)
class AlarmEvent:
    """A line of the alarm log: ``kind`` "raised", "ended" or "acknowledged"."""

    t: float
    kind: str
    code: str
    priority: str
    clinical: bool
    text: str
    who: str = ""
    number: int = 0

    def as_dict(self) -> dict:
        return {"t": self.t, "event": self.kind, "code": self.code,
                "priority": self.priority, "category": "clinical" if self.clinical
                else "technical", "text": self.text, "who": self.who, "number": self.number}


@dataclass
class AlarmManager:
    """The latched alarms and their log (module doc). ``clock``: Unix s; ``on_event``
    receives every :class:`AlarmEvent` (the recording, a log line); ``log_size`` events
    are kept for the page."""

    clock: Callable[[], float] = time.time
    on_event: Callable[[AlarmEvent], object] | None = None
    log_size: int = 200
    _alarms: dict[str, Alarm] = field(default_factory=dict)
    log: deque = field(default_factory=deque)
    count: int = 0

    def update(self, present: Mapping[str, Condition]) -> list[AlarmEvent]:
        """The conditions present at this step, by code (a code not in :data:`SPECS` is a
        ValueError naming it): new ones raise an alarm, ended ones stay latched until
        acknowledged (or go, when already acknowledged)."""
        unknown = sorted(set(present) - set(SPECS))
        if unknown:
            raise ValueError(f"unknown alarm code(s) {unknown}; known: {sorted(SPECS)}")
        now, events = self.clock(), []
        for code, cond in present.items():
            a = self._alarms.get(code)
            if a is None:
                self.count += 1
                a = Alarm(SPECS[code], now, cond.text, cond.detail, number=self.count)
                self._alarms[code] = a
                events.append(self._event(now, "raised", a))
            else:
                a.text, a.detail = cond.text or a.text, cond.detail or a.detail
                if not a.active:  # back before it was acknowledged: still the same alarm
                    a.active, a.ended_at = True, math.nan
        for code, a in list(self._alarms.items()):
            if code in present or not a.active:
                continue
            a.active, a.ended_at = False, now
            events.append(self._event(now, "ended", a))
            if a.acknowledged or not a.spec.latching:
                del self._alarms[code]
        return events

    def acknowledge(self, who: str, codes: Iterable[str] | None = None) -> list[AlarmEvent]:
        """The operator ``who`` acknowledges the alarms ``codes`` (None: all shown)."""
        now, events = self.clock(), []
        for code in list(self._alarms) if codes is None else list(codes):
            a = self._alarms.get(code)
            if a is None or a.acknowledged:
                continue
            a.acknowledged_by, a.acknowledged_at = who, now
            events.append(self._event(now, "acknowledged", a, who))
            if not a.active:
                del self._alarms[code]
        return events

    def reset(self) -> None:
        """A new world: nothing latched carries over (the log stays)."""
        self._alarms.clear()

    @property
    def alarms(self) -> list[Alarm]:
        """The alarms shown, most urgent first (module doc)."""
        return sorted(self._alarms.values(), key=Alarm.sort_key)

    def get(self, code: str) -> Alarm | None:
        return self._alarms.get(code)

    @property
    def unacknowledged_high(self) -> list[Alarm]:
        """High-priority clinical alarms not yet acknowledged (flash, sound)."""
        return [a for a in self.alarms if a.spec.clinical and a.spec.priority == Priority.HIGH
                and not a.acknowledged]

    def _event(self, now: float, kind: str, a: Alarm, who: str = "") -> AlarmEvent:
        ev = AlarmEvent(now, kind, a.code, a.spec.priority.word, a.spec.clinical,
                        a.text or a.spec.title, who, a.number)
        self.log.append(ev)
        while len(self.log) > self.log_size:
            self.log.popleft()
        if self.on_event is not None:
            self.on_event(ev)
        return ev


def banner_line(a: Alarm) -> str:
    """One alarm in the banner: priority, what, the live text and what to do."""
    state = "" if a.active else " (ended)"
    ack = " · acknowledged" if a.acknowledged else ""
    live = f": {a.text}" if a.text else ""
    return f"{a.spec.priority.word}{state}{ack} · {a.spec.title}{live} — {a.spec.advice}"
