"""Static conformance of the session implementations (checked by mypy in
tests/test_session.py): each assignment fails to type-check if a class drifts from
core.session's Protocols."""

from __future__ import annotations

from conftest import StandInSession

from console.feed import SnapshotFeed
from console.live import LiveSystem
from console.replay import ReplayFeed
from core.session import LiveSession, SessionView
from hardware.loop_process import LoopProcess
from hardware.system import InProcessSession


def live(a: LiveSystem, b: LoopProcess, c: InProcessSession,
         d: StandInSession) -> list[LiveSession]:
    return [a, b, c, d]


def views(e: SnapshotFeed, f: ReplayFeed) -> list[SessionView]:
    return [e, f]
