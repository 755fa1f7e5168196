"""console.safety.SafetyWatch without viser: a stopped loop, the direct emergency stop,
the operator lost, a failed recording — what each says, records and sends."""

from __future__ import annotations

import dataclasses

import pytest
from conftest import StandInSession, make_live_snapshot

from console.safety import LOOP_STALE_S, SafetyWatch
from core.control_types import CommandKind, ControllerState
from core.session import RecordingStatus


class Clock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def _watch(state=ControllerState.PROPELLING):
    clock = Clock()
    sess = StandInSession(make_live_snapshot(state=state, published_monotonic=clock.t))
    said, alerts, records = [], {}, []
    w = SafetyWatch(sess, announce=lambda *a: said.append(a),
                    alert=lambda k, text: alerts.__setitem__(k, text),
                    record=lambda kind, d: records.append((kind, d)), clock=clock)
    return w, sess, clock, said, alerts, records


def test_a_stopped_loop_is_bannered_after_two_steps_and_cleared_when_it_is_back():
    w, sess, clock, said, alerts, records = _watch()
    w.check_loop()
    assert not w.loop_down and not w.loop_stopped()
    clock.t += LOOP_STALE_S + 0.05  # no new snapshot
    assert w.loop_stopped()
    w.check_loop()
    assert not w.loop_down and "loop" not in alerts  # one stale step is not yet a stop
    w.check_loop()
    assert w.loop_down and alerts["loop"].startswith("Control loop stopped")
    assert [s[0] for s in said] == ["Control loop stopped"]
    assert records[-1][0] == "console" and records[-1][1]["note"] == "control loop stopped"
    sess.snapshot = dataclasses.replace(sess.snapshot, published_monotonic=clock.t)
    w.check_loop()
    assert not w.loop_down and alerts["loop"] is None
    assert said[-1][0] == "Control loop running"
    # stopping again within 30 s: the banner line again, not another toast
    clock.t += LOOP_STALE_S + 0.05
    w.check_loop(), w.check_loop()
    assert alerts["loop"] and [s[0] for s in said].count("Control loop stopped") == 1


def test_the_emergency_stop_goes_direct_only_while_the_loop_is_stopped():
    w, sess, clock, said, _, _ = _watch()
    assert w.emergency_stop_direct("Console 1") is False and sess.direct == []
    clock.t += LOOP_STALE_S + 0.05
    assert w.emergency_stop_direct("Console 1") is True
    assert sess.direct == ["Console 1"] and said[-1][0] == "Emergency stop"

    def broken(client="local"):
        raise RuntimeError("CAN down")

    sess.emergency_stop_now = broken  # type: ignore[method-assign]
    assert w.emergency_stop_direct("Console 2") is False  # the caller queues it as well


@pytest.mark.parametrize("state, what", [(ControllerState.PROPELLING, "propulsion paused"),
                                         (ControllerState.ACQUIRING, "acquisition stopped"),
                                         (ControllerState.IDLE, "control is free")])
def test_operator_lost_submits_and_says_what_it_did(state, what):
    w, sess, _, said, _, _ = _watch(state)
    w.operator_lost("Console 3")
    assert sess.kinds() == [CommandKind.OPERATOR_LOST]
    assert sess.commands[0].client == "Console 3"
    assert said[-1][0] == f"Operator Console 3 disconnected: {what}"


def test_a_failed_recording_is_bannered_until_it_records_again():
    w, _, _, said, alerts, _ = _watch()
    ok = RecordingStatus(path="/r/console-1.mcap")
    w.check_recording(ok, "console-1.mcap")
    assert said == [] and "recording" not in alerts
    bad = RecordingStatus(path="/r/console-1.mcap", failed=True, error="OSError: disk full")
    w.check_recording(bad, "FAILED (OSError: disk full)")
    assert w.recording_failed and "disk full" in alerts["recording"]
    assert said[-1][0] == "Recording failed"
    w.check_recording(bad, "FAILED (OSError: disk full)")
    assert len(said) == 1  # told once
    w.check_recording(ok, "console-1.mcap")
    assert not w.recording_failed and alerts["recording"] is None
    assert said[-1][0] == "Recording"


def test_a_view_has_no_safety_path():
    w = SafetyWatch(None, announce=lambda *a: None, alert=lambda *a: None,
                    record=lambda *a: None)
    assert w.loop_age() is None and not w.loop_stopped()
    assert w.emergency_stop_direct("Console 1") is False
    w.operator_lost("Console 1")  # nothing to pause: no error
