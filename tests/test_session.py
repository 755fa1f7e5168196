"""The session layer (core.session): every implementation conforms to its Protocol
(statically, by mypy, and member by member at run time), and a front end given a source
that lacks part of its interface refuses it, naming what is missing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import StandInSession

from console.feed import SnapshotFeed
from console.live import LiveSystem
from console.replay import ReplayFeed
from core.session import LiveSession, RecordingStatus, SessionView, missing, require
from hardware.loop_process import LoopProcess
from hardware.system import InProcessSession, recording_status

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("cls", [LiveSystem, LoopProcess, InProcessSession, StandInSession])
def test_each_live_implementation_has_every_member(cls):
    assert missing(cls, LiveSession) == []
    assert cls.read_only is False


@pytest.mark.parametrize("cls", [SnapshotFeed, ReplayFeed])
def test_each_view_has_every_member_and_is_read_only(cls):
    assert missing(cls, SessionView) == []
    assert cls.read_only is True


@pytest.mark.slow
def test_the_type_checker_agrees():
    """mypy on tests/session_types.py: each class assigned to its Protocol."""
    r = subprocess.run([sys.executable, "-m", "mypy", "--follow-imports=silent",
                        "--ignore-missing-imports", "--no-incremental",
                        "tests/session_types.py", "core/session.py"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


class _NoDirectStop(StandInSession):
    emergency_stop_now = None  # type: ignore[assignment]  (misspelt or missing)


def test_a_live_source_without_its_direct_emergency_stop_is_refused():
    with pytest.raises(TypeError, match="is not a LiveSession: it lacks emergency_stop_now"):
        require(_NoDirectStop())


def test_a_source_must_say_whether_it_is_read_only():
    class Vague:
        snapshot = None

    with pytest.raises(TypeError, match="needs a boolean read_only"):
        require(Vague())


def test_a_view_needs_only_the_view_members():
    feed = SnapshotFeed()
    assert require(feed) is feed
    assert feed.recording() == RecordingStatus()


def test_the_console_refuses_an_incomplete_live_source():
    import viser

    from console.app import Console
    from core.layout import grid_positions

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        with pytest.raises(TypeError, match="emergency_stop_now"):
            Console(server, _NoDirectStop(), sensor_positions=grid_positions())
    finally:
        server.stop()


def test_recording_status_of_a_recorder():
    class Rec:
        path = "/tmp/x/console-1.mcap"
        error = None
        bytes_written = 1234

    st = recording_status(Rec())
    assert st == RecordingStatus(path="/tmp/x/console-1.mcap", size_bytes=1234)
    assert st.recording
    Rec.error = "OSError: disk full"
    st = recording_status(Rec())
    assert st.failed and not st.recording and st.error == "OSError: disk full"
    assert recording_status(None) == RecordingStatus() and not RecordingStatus().recording


def test_an_in_process_session_without_a_rebuild_says_so():
    from core.devices import UnsupportedCommand

    class Ctl:
        snapshot = None
        params = None

        def subscribe(self, cb):
            pass

    s = InProcessSession(Ctl())
    assert s.can_reset_world is False and s.loop_stats() is None
    with pytest.raises(UnsupportedCommand, match="cannot reset its world"):
        s.reset_world()
