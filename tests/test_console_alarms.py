"""Managed alarms (console.alarms, console.alarm_view; issue 26): latching until
acknowledged, IEC 60601-1-8's ordering (clinical before technical, then priority), the
log and its recording, the twist alarm's acknowledgement, the high-priority sound."""

from __future__ import annotations

import io
import wave

import numpy as np
import pytest
from conftest import make_live_snapshot

from console.alarms import SPECS, AlarmManager, Condition, Priority, banner_line


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_an_alarm_is_latched_until_acknowledged_and_a_return_is_a_new_alarm():
    clock, events = Clock(), []
    m = AlarmManager(clock=clock, on_event=events.append)
    m.update({"backward": Condition("3.1 mm/s against the heading")})
    clock.t += 4.0
    m.update({})  # the slide ended: still shown, marked ended, until acknowledged
    (a,) = m.alarms
    assert a.code == "backward" and not a.active and a.ended_at == 1004.0
    assert a.raised_at == 1000.0 and "(ended)" in banner_line(a)
    clock.t += 60.0
    m.update({})
    assert [x.code for x in m.alarms] == ["backward"]  # 60 s later: still there
    m.acknowledge("Console 1")
    assert m.alarms == []
    m.update({"backward": Condition("again")})
    assert m.alarms[0].number == 2  # a new alarm
    assert [(e.kind, e.who) for e in events] == [
        ("raised", ""), ("ended", ""), ("acknowledged", "Console 1"), ("raised", "")]
    assert events[2].as_dict()["category"] == "clinical"


def test_acknowledged_while_ongoing_it_stays_marked_until_it_ends():
    clock = Clock()
    m = AlarmManager(clock=clock)
    m.update({"lost": Condition("for 3 s")})
    assert [a.code for a in m.unacknowledged_high] == ["lost"]
    m.acknowledge("Console 2")
    m.update({"lost": Condition("for 4 s")})
    (a,) = m.alarms
    assert a.acknowledged and a.active and a.text == "for 4 s" and m.unacknowledged_high == []
    assert "acknowledged" in banner_line(a)
    m.update({})  # ended after acknowledgement: it goes
    assert m.alarms == []
    assert [e.kind for e in m.log] == ["raised", "acknowledged", "ended"]


def test_clinical_alarms_come_before_technical_ones_then_by_priority():
    clock = Clock()
    m = AlarmManager(clock=clock)
    m.update({"loop": Condition("tick p99 6 ms"), "recording": Condition("disk full")})
    clock.t += 1
    m.update({"loop": Condition(), "recording": Condition(),
              "end_of_tube": Condition("end"), "twist": Condition("+3.2 turns")})
    order = [a.code for a in m.alarms]
    assert order == ["twist", "end_of_tube", "recording", "loop"]
    # every clinical one before every technical one, whatever the priorities
    kinds = [SPECS[c].clinical for c in order]
    assert kinds == sorted(kinds, reverse=True)
    m.acknowledge("x", ["twist"])
    m.update({"twist": Condition(), "end_of_tube": Condition(), "loop": Condition(),
              "recording": Condition(), "uncommanded": Condition("2.5 mm/s")})
    assert [a.code for a in m.alarms][:2] == ["uncommanded", "twist"]  # unacknowledged first


def test_an_ongoing_alarm_comes_before_an_ended_one_of_its_rank():
    """Of two unacknowledged high clinical alarms, the one whose condition is still on
    heads the banner, though the ended one is newer (a CI screenshot had "HIGH (ended) ·
    Capsule moving while not propelled" above the ongoing twist and force alarms)."""
    clock = Clock()
    m = AlarmManager(clock=clock)
    m.update({"twist": Condition("+3.2 turns")})
    clock.t += 1
    m.update({"twist": Condition("+3.3 turns"), "uncommanded": Condition("1.1 mm/s")})
    assert [a.code for a in m.alarms] == ["uncommanded", "twist"]  # both on: newest first
    clock.t += 1
    m.update({"twist": Condition("+3.4 turns")})  # the uncommanded motion ended
    assert [(a.code, a.active) for a in m.alarms] == [("twist", True), ("uncommanded", False)]
    assert "(ended)" in banner_line(m.alarms[1]) and "(ended)" not in banner_line(m.alarms[0])


def test_every_alarm_has_a_priority_a_category_and_operator_advice():
    for code, spec in SPECS.items():
        assert spec.code == code and isinstance(spec.priority, Priority)
        assert spec.advice and spec.title and "µT" not in spec.advice
    for code in ("backward", "uncommanded", "twist", "force", "lost", "fault"):
        assert SPECS[code].clinical and SPECS[code].priority == Priority.HIGH
    assert not SPECS["loop"].clinical and not SPECS["recording"].clinical
    with pytest.raises(ValueError, match="unknown alarm code.*'nope'.*known"):
        AlarmManager().update({"nope": Condition()})


def test_the_twist_alarm_acknowledged_while_over_is_not_raised_again_until_it_ends():
    from console.indicators import TwistAlarmLatch

    latch = TwistAlarmLatch()
    over = make_live_snapshot(net_roll_turns=3.5, net_roll_alarm_turns=3.0)
    back = make_live_snapshot(net_roll_turns=1.0, net_roll_alarm_turns=3.0)
    assert latch.observe(over) and latch.raised
    latch.acknowledge()
    for _ in range(5):
        assert not latch.observe(over)  # no new toast, no box
    assert not latch.raised and latch.active
    assert not latch.observe(back) and not latch.active
    assert latch.observe(over)  # ended, then over again: raised anew


def test_the_high_priority_sound_is_iec_s_burst_and_plays_once_per_new_alarm():
    from console.alarm_view import AlarmPanel, high_priority_wav

    with wave.open(io.BytesIO(high_priority_wav())) as w:
        rate = w.getframerate()
        x = np.frombuffer(w.readframes(w.getnframes()), "<i2").astype(float)
    loud = np.abs(x) > 2000
    frames = loud.reshape(-1, rate // 100).any(axis=1)  # 10 ms frames
    starts = np.flatnonzero(np.diff(frames.astype(int)) == 1)
    assert len(starts) + int(frames[0]) == 5  # 3 + 2 pulses

    class Html:
        def __init__(self):
            self.content, self.visible = "", True

    class Gui:
        def add_folder(self, *a, **k):
            class F:
                def __enter__(s):
                    return s

                def __exit__(s, *a):
                    return None
            return F()

        def add_html(self, content, **k):
            h = Html()
            h.content = content
            return h

        def add_button(self, *a, **k):
            class B(Html):
                def on_click(self, cb):
                    self.cb = cb
            return B()

    clock = Clock()
    m = AlarmManager(clock=clock)
    panel = AlarmPanel(Gui(), m, lambda cid: None)
    m.update({"lost": Condition("for 1 s")})
    panel.update(clock.t)
    first = panel.gui_sound.content
    assert "<audio autoplay" in first and 'data-alarm="1"' in first
    assert panel.gui_ack.visible and "rrma-flash" in panel.gui_list.content
    m.update({"lost": Condition("for 2 s")})
    panel.update(clock.t)
    assert panel.gui_sound.content == first  # the same alarm: no new sound
    m.acknowledge("op")
    panel.update(clock.t)
    assert not panel.gui_ack.visible and "rrma-flash" not in panel.gui_list.content.split(
        "</style>")[1]


def test_force_over_the_limit_and_an_obstruction_are_alarms():
    """ForceWatch: the model force beyond the snapshot's limit is the ``force`` alarm; stuck
    (Auto recovering) with the force risen 1.5× since the start of propulsion is an
    ``obstruction``; the strip shows the force against its limit, red beyond it."""
    import dataclasses

    from console.indicators import ForceWatch, PathPosition, strip_readings_html
    from core.control_types import AutoPhase, ControllerState, ForceSplit

    def snap(t, f_N, state=ControllerState.PROPELLING, phase=None, reason=""):
        base = make_live_snapshot(t=t, state=state, reason=reason, force_limit_N=0.15)
        forces = ForceSplit(np.array([f_N, 0.0, 0.0]), np.zeros(3), np.zeros(3))
        auto = None
        if phase is not None:
            auto = dataclasses.replace(base.autopilot, phase=phase) if base.autopilot else None
        return dataclasses.replace(base, forces=forces, autopilot=auto)

    w = ForceWatch()
    w.observe(snap(0.0, 0.0, ControllerState.IDLE))
    w.observe(snap(0.1, 0.0, ControllerState.ACQUIRING))
    for k in range(50):
        w.observe(snap(1.0 + 0.1 * k, 0.06))  # 60 mN over the first 5 s
    assert w.baseline_mN == pytest.approx(60.0)
    assert w.over_limit(snap(7.0, 0.12)) is None
    assert w.over_limit(snap(7.0, 0.16)) == pytest.approx(160.0)
    s_stuck = snap(8.0, 0.10, ControllerState.PAUSED, reason="stuck: less than 5 mm in 30 s")
    w.observe(s_stuck)  # (not propelling: no force; the last one stays)
    w.observe(snap(8.0, 0.10))
    assert w.obstruction(s_stuck) == pytest.approx((100.0, 60.0))
    assert w.obstruction(snap(8.1, 0.10)) is None  # propelling, not stuck
    html_text = strip_readings_html(snap(9.0, 0.16), PathPosition(), None)
    assert "160 mN (limit 150 mN)" in html_text and "#c92a2a" in html_text
    assert AutoPhase.RECOVER == "recover"


def test_a_low_priority_technical_alarm_goes_when_its_condition_ends():
    m = AlarmManager(clock=Clock())
    m.update({"loop": Condition("3 missed ticks"), "recording": Condition("disk full")})
    m.update({})
    assert [a.code for a in m.alarms] == ["recording"]  # latching; the loop's is not
    assert SPECS["loop"].latching is False and SPECS["recording"].latching
