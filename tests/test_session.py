"""The session layer (core.session): every implementation conforms to its Protocol
(statically, by mypy, and member by member at run time), a front end given a source
that lacks part of its interface refuses it, naming what is missing, and the console
tests' stand-in refuses the commands the controller refuses."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import StandInSession
from helpers_controller import make

from console.feed import SnapshotFeed
from console.live import LiveSystem
from console.replay import ReplayFeed
from core.control_types import Command, CommandKind
from core.controller import ControllerConfig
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


#: commands the controller takes or refuses (SI): the stand-in must agree on each
COMMANDS = [
    Command(CommandKind.SET_PARAMS, {"d": 0.2, "alpha": math.radians(20)}),
    Command(CommandKind.SET_PARAMS, {"d": 0.6}),  # beyond the operator's limit
    Command(CommandKind.SET_PARAMS, {"speed": 1e3}),  # beyond the motor's
    Command(CommandKind.SET_PARAMS, {"alpha": math.nan}),
    Command(CommandKind.SET_PARAMS, {"mode": "HELICAL"}),
    Command(CommandKind.SET_PARAMS, {"gain": 1.0}),  # no such parameter
    Command(CommandKind.AUTOPILOT, {"freeze": ["d", "theta_ar"]}),
    Command(CommandKind.AUTOPILOT, {"freeze": "theta_ar"}),  # not a list
    Command(CommandKind.AUTOPILOT, {"ranges": {"d": [0.0, 1.0]}}),  # beyond the limits
    Command(CommandKind.AUTOPILOT, {"thaw": ["d"]}),  # no such key
    Command(CommandKind.START, client="test"),
    ("START", {}),  # not a Command
]


def _outcome(session, cmd) -> tuple[type, str] | None:
    """None if ``session.submit(cmd)`` took it, else the error's type and text."""
    try:
        session.submit(cmd)
    except (TypeError, ValueError) as e:
        return type(e), str(e)
    return None


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: (
    f"{c.kind.value} {c.params}" if isinstance(c, Command) else "not a Command"))
def test_the_stand_in_refuses_what_the_controller_refuses(cmd):
    cfg = ControllerConfig()
    controller = make(cfg)[0]
    stand_in = StandInSession(config=cfg)
    expected = _outcome(controller, cmd)
    assert _outcome(stand_in, cmd) == expected
    if expected is None and cmd.kind == CommandKind.SET_PARAMS:
        controller.tick()  # applied by the loop at its next tick
        assert stand_in.params == controller.params
    assert stand_in.commands == ([] if expected else [cmd])
