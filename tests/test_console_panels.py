"""Server-side tests of the console (no browser): panels, arbitration, scene geometry.

A viser server runs in-process on a free port; panels are built on its GUI and
driven through their handles (value assignment runs the same callbacks a
browser update does; button clicks call the registered click callbacks). A
small controller stand-in records the Commands it receives.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
import viser
from conftest import StandInSession, make_live_snapshot, make_truth

from console import meshes
from console.app import STATUS_EVERY as STATUS_EVERY_STEPS
from console.app import Console, build_console, main, network_warning
from console.feed import SnapshotFeed
from console.indicators import LoopHealth, LoopReport, MotionWatch, state_banner_html
from console.notifier import warning_kinds
from console.panels import (
    MODES,
    SLIDERS,
    AutopilotPanel,
    ControlArbiter,
    ControlPanel,
    History,
    PlotsPanel,
    StatusPanel,
    autopilot_html,
    status_markdown,
)
from console.scene import (
    SceneView,
    actuator_rotation,
    capsule_rotation,
    field_colors,
)
from console.warning_text import warning_texts
from core import actuation
from core.control_types import (
    AutoPhase,
    AutopilotLogEntry,
    AutopilotStatus,
    Command,
    CommandKind,
    ControllerState,
    OperatorParams,
    Snapshot,
)
from core.layout import ARM_BASE_IN_BED_M, grid_positions
from core.schedules import Mode
from core.session import RecordingStatus
from core.types import CapsuleEstimate, MagFrame, SensorCalibration
from hardware.system import FrameTap, InProcessSession

# ---------------------------------------------------------------------------
# stand-ins
# ---------------------------------------------------------------------------


class StandInController(StandInSession):
    """A live session stand-in (tests/conftest.py): records commands, rejects what the
    real controller's rules reject."""


class StandInCamera:
    """A page's camera as Console uses it: its canvas size and update callbacks."""

    def __init__(self, image_width: int = 0):
        self.image_width = image_width
        self.callbacks: list = []

    def on_update(self, cb):
        self.callbacks.append(cb)
        return cb

    def report(self, image_width: int) -> None:
        """The page sent a camera message with this canvas width (px)."""
        self.image_width = image_width
        for cb in list(self.callbacks):
            cb(self)


class StandInClient:
    """What Console needs of a viser ClientHandle (id, gui, notifications, camera)."""

    def __init__(self, client_id: int, gui):
        self.client_id = client_id
        self.gui = gui
        self.notifications: list[tuple[str, str]] = []
        self.camera = StandInCamera()

    def add_notification(self, title, body, **_kw):
        self.notifications.append((title, body))


def click(button) -> None:
    """Run a button's click callbacks as a browser click would."""
    for cb in list(button._impl.update_cb):
        cb(viser.GuiEvent(client=None, client_id=None, target=button))


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


# ---------------------------------------------------------------------------
# ControlPanel
# ---------------------------------------------------------------------------


def test_labels_ranges_and_defaults_are_the_contract(server):
    ctl = StandInController()
    panel = ControlPanel(server.gui, ctl.submit)
    try:
        assert MODES == ("DMA", "CRMA", "RRMA", "Auto")  # contract 14: Auto too
        assert panel.gui_mode.label == "Mode" and tuple(panel.gui_mode.options) == MODES
        labels = [s.label for s in SLIDERS]
        assert labels[:4] == ["θ_ar (°)", "α (°)", "β (°)", "d (mm)"]
        assert [b.label for b in (panel.gui_start, panel.gui_stop, panel.gui_estop)] == [
            "Start", "Stop", "Emergency stop"]
        assert panel.gui_estop.color == "red"
        # defaults = the paper's operating point, read back in SI
        p = panel.get_params()
        ref = OperatorParams()
        assert p.mode == ref.mode
        for f in ("theta_ar", "alpha", "beta", "d", "speed"):
            assert getattr(p, f) == pytest.approx(getattr(ref, f))
        # the default lies strictly inside each slider's range
        for s in SLIDERS:
            h = panel.gui_sliders[s.field]
            assert h.min < h.value < h.max or (s.field == "beta" and h.value == 0.0)
        assert ctl.commands == []  # building the panel sends nothing
    finally:
        panel.remove()


def test_mode_and_slider_changes_reach_the_controller_in_si(server):
    ctl = StandInController()
    panel = ControlPanel(server.gui, ctl.submit, client_name="tester")
    try:
        panel.gui_mode.value = "CRMA"
        panel.gui_sliders["alpha"].value = 20.0
        panel.gui_sliders["d"].value = 180.0
        panel.gui_sliders["speed"].value = 250.0
        sets = [c for c in ctl.commands if c.kind == CommandKind.SET_PARAMS]
        assert [list(c.params) for c in sets] == [["mode"], ["alpha"], ["d"], ["speed"]]
        assert Mode.parse(sets[0].params["mode"]) == Mode.CRMA
        assert sets[1].params["alpha"] == pytest.approx(math.radians(20.0))
        assert sets[2].params["d"] == pytest.approx(0.180)
        assert sets[3].params["speed"] == pytest.approx(math.radians(250.0))
        assert all(c.client == "tester" for c in sets)
        # Start sends the full current settings first, then START
        n = len(ctl.commands)
        click(panel.gui_start)
        first, second = ctl.commands[n:]
        assert first.kind == CommandKind.SET_PARAMS and second.kind == CommandKind.START
        sent = OperatorParams(**first.params)
        assert sent == panel.get_params()
        click(panel.gui_stop)
        click(panel.gui_estop)
        click(panel.gui_reset)
        assert ctl.kinds()[-3:] == [CommandKind.STOP, CommandKind.ESTOP, CommandKind.RESET]
    finally:
        panel.remove()


def test_watcher_cannot_command_but_can_emergency_stop(server):
    ctl = StandInController()
    allowed = {"v": False}
    panel = ControlPanel(server.gui, ctl.submit, may_control=lambda: allowed["v"])
    try:
        panel.set_access(False, ControllerState.PROPELLING)
        assert panel.gui_mode.disabled and panel.gui_start.disabled and panel.gui_stop.disabled
        assert all(h.disabled for h in panel.gui_sliders.values())
        assert not panel.gui_estop.disabled and panel.gui_request.visible
        before = panel.get_params()
        panel.gui_sliders["beta"].value = 30.0  # e.g. a stale browser that still sent it
        panel.gui_mode.value = "DMA"
        assert ctl.commands == []
        assert panel.get_params() == before  # snapped back to the accepted values
        assert panel.start() is False and panel.stop() is False
        click(panel.gui_estop)
        assert ctl.kinds() == [CommandKind.ESTOP]
        # granted control: the same controls now work
        allowed["v"] = True
        panel.set_access(True, ControllerState.PROPELLING)
        assert not panel.gui_mode.disabled and panel.gui_start.disabled  # already running
        assert not panel.gui_stop.disabled and panel.gui_reset.disabled
        panel.gui_sliders["beta"].value = 30.0
        assert ctl.commands[-1].params == {"beta": pytest.approx(math.radians(30.0))}
    finally:
        panel.remove()


@pytest.mark.parametrize(
    ("state", "start", "stop", "reset"),
    [
        (ControllerState.IDLE, True, False, False),
        (ControllerState.ACQUIRING, False, True, False),
        (ControllerState.PROPELLING, False, True, False),
        (ControllerState.PAUSED, True, True, False),
        (ControllerState.ESTOP, False, False, True),
        (ControllerState.FAULT, False, False, True),
    ],
)
def test_buttons_follow_the_controller_state(server, state, start, stop, reset):
    panel = ControlPanel(server.gui, StandInController().submit)
    try:
        panel.set_access(True, state)
        assert (not panel.gui_start.disabled, not panel.gui_stop.disabled,
                not panel.gui_reset.disabled) == (start, stop, reset)
        assert not panel.gui_estop.disabled
    finally:
        panel.remove()


def test_showing_controller_params_sends_nothing_and_rejected_values_snap_back(server):
    ctl = StandInController()
    panel = ControlPanel(server.gui, ctl.submit)
    try:
        shown = OperatorParams(mode=Mode.DMA, theta_ar=math.radians(45), alpha=math.radians(-5),
                               beta=math.radians(12), d=0.2, speed=math.radians(180))
        panel.set_params(shown)
        assert ctl.commands == []
        got = panel.get_params()
        for f in ("theta_ar", "alpha", "beta", "d", "speed"):
            assert getattr(got, f) == pytest.approx(getattr(shown, f))
        assert got.mode == Mode.DMA
        # the stand-in rejects d > 250 mm (ValueError): nothing recorded, slider restored
        panel._params = replace(got, d=0.3)  # pretend a previous value outside its limit
        panel.gui_sliders["d"].value = 250.0
        assert ctl.commands[-1].params == {"d": pytest.approx(0.25)}
    finally:
        panel.remove()


def test_readonly_panel_has_no_working_buttons(server):
    panel = ControlPanel(server.gui, None)
    try:
        assert panel.gui_estop.disabled and panel.gui_start.disabled
        assert panel.emergency_stop() is False and panel.start() is False
        assert not panel.gui_request.visible
    finally:
        panel.remove()


# ---------------------------------------------------------------------------
# ControlArbiter
# ---------------------------------------------------------------------------


def test_arbiter_first_client_holds_requests_queue_and_disconnect_frees():
    arb = ControlArbiter()
    changes = []
    arb.on_change(lambda: changes.append(arb.holder))
    assert arb.connect(1) and arb.holds(1)
    assert not arb.connect(2) and not arb.holds(2)
    assert arb.request(2) is False and arb.requests == (2,)
    assert arb.release(2) == 1  # only the holder can release
    assert arb.release(1) == 2 and arb.holds(2) and arb.requests == ()
    arb.disconnect(2)  # the holder's page closes: control is free, nothing else happens
    assert arb.holder is None
    assert arb.request(1) is True and arb.holds(1)
    arb.disconnect(1)
    assert arb.connect(3) and arb.holds(3)  # a page opened while control is free takes it
    assert changes[0] == 1 and None in changes


# ---------------------------------------------------------------------------
# Status and plots
# ---------------------------------------------------------------------------


def test_status_text_reports_the_snapshot():
    snap = make_live_snapshot(warnings=("net roll above 3 turns",))
    loop = LoopReport(rate_hz=100.0, missed=0, missed_recent=0, tick_ms_p99=1.5)
    text = status_markdown(snap, recording="console-1.mcap", loop=loop)
    assert "Travelled: 12 mm" in text
    assert "PROPELLING" in text and "100.0 Hz" in text and "tick p99 1.50 ms" in text
    assert "In use: RRMA · θ_ar 90° · α 10° · β 0° · d 150 mm · 360 °/s" in text
    assert "residual 0.40 µT" in text and "σ 1.2 mm" in text
    assert "Capsule speed: +2.5 mm/s · forward 2.5 mm/s" in text and "+0.25 turns" in text
    assert "REC console-1.mcap" in text and "net roll above 3 turns" in text
    fp = float(np.dot(snap.forces.f_p, snap.heading)) * 1e3
    assert f"f_p {fp:+.1f}" in text
    assert "Travelled: 0 mm" in status_markdown(None)
    assert "Travelled: 0 mm" in status_markdown(make_live_snapshot(travelled_m=0.0))
    assert "Recording: off" in status_markdown(make_live_snapshot())


def test_status_shows_what_the_session_learnt_of_the_gains_and_the_actuator():
    """The Calibration line: the gains' state and the actuator magnet's estimated moment and
    centre (issue 24), with units; 'as configured' before anything was learnt; no line
    without the localizer's report."""
    base = make_live_snapshot()
    assert "Calibration:" not in status_markdown(base)  # (an estimate without the info)
    est = replace(base.estimate, info={"calibrated": False, "selfcal_rel_std": 0.006})
    text = status_markdown(replace(base, estimate=est))
    assert "Calibration: sensor gains being learnt (±0.6 %) · actuator magnet: as " \
           "configured" in text
    est = replace(base.estimate, info={
        "calibrated": True, "selfcal_rel_std": 0.0012, "actuator_moment_scale": 1.0147,
        "actuator_offset_m": np.array([0.0012, -0.0004, 0.0009])})
    text = status_markdown(replace(base, estimate=est))
    assert ("Calibration: sensor gains learnt (±0.1 %) · actuator magnet: moment +1.5 % of "
            "configured, centre 1.6 mm from the arm's pose (x +1.2, y -0.4, z +0.9 mm)") in text
    # what a converged session shows (seen in the browser as "±0.0 %" and "-0.0 %")
    est = replace(base.estimate, info={
        "calibrated": True, "selfcal_rel_std": 0.0004, "actuator_moment_scale": 0.99996,
        "actuator_offset_m": np.array([0.0, 0.0, -0.0001])})
    text = status_markdown(replace(base, estimate=est))
    assert "sensor gains learnt (±0.04 %)" in text and "moment +0.0 % of configured" in text


def test_backward_motion_is_negative_and_stale_numbers_are_blank():
    """Travelled is signed (backward shows negative); speed and forces are blank while not
    propelling (the controller does not update them then)."""
    back = status_markdown(make_live_snapshot(travelled_m=-0.170, speed_m_s=-0.0625))
    assert "Travelled: -170 mm (backward)" in back and "BACKWARD 62.5 mm/s" in back
    paused = status_markdown(make_live_snapshot(state=ControllerState.PAUSED, speed_m_s=-0.0625))
    assert "Capsule speed: — (not propelling, not moving)" in paused and "62.5" not in paused
    assert "Force at capsule (model, mN): — (not propelling)" in paused
    h = History(dt_s=0.1)
    for k, st in enumerate([ControllerState.PROPELLING] * 3 + [ControllerState.IDLE] * 2):
        h.add(make_live_snapshot(t=0.1 * k, state=st))
    _t, v = h.arrays()
    assert np.isfinite(v[:3, 0]).all() and np.isnan(v[3:, :4]).all()  # a gap, not a line
    assert np.isfinite(v[:, 4]).all()  # net roll is a state: always shown


def test_loop_health_counts_ticks_against_wall_time_and_flags_degradation():
    now = [0.0]
    health = LoopHealth(clock=lambda: now[0])
    for k in range(0, 301, 4):  # a loop at 80 Hz seen by a 25 Hz display
        now[0] = k / 80.0
        health.observe(make_live_snapshot(tick=k, published_monotonic=1.0 + k / 80.0))
    rep = health.report({"ticks": 300, "missed_ticks": 0, "tick_ms_p99": 1.0, "period_s": 0.01})
    assert rep.rate_hz == pytest.approx(80.0) and "80.0 Hz" in rep.degraded[0]
    now[0] += 1.0
    rep = health.report({"missed_ticks": 3, "tick_ms_p99": 7.5, "period_s": 0.01})
    assert rep.missed == 3 and rep.missed_recent == 3
    assert any("3 missed ticks" in w for w in rep.degraded)
    assert any("tick p99 7.5 ms > 5 ms" in w for w in rep.degraded)
    assert "missed ticks 3 (3 in the last 10 s)" in rep.text()
    # the capsule search off the tick: its longest time and its late adoptions shown; a
    # worker that ended is a degradation, said in its own words
    search = {"where": "process", "compute_ms_max": 84.4, "late": 2, "error": None}
    rep = health.report({"missed_ticks": 3, "period_s": 0.01, "search": search,
                         "tick_ms_p99": 1.4, "tick_ms_max": 3.38})
    assert "capsule search ≤ 84 ms (off the tick, 2 late)" in rep.text()
    assert "tick p99 1.40 ms (max 3.4 ms)" in rep.text()
    err = "the search worker (pid 7, exit code -9) ended (…): searching in the control tick"
    rep = health.report({"missed_ticks": 3, "period_s": 0.01,
                         "search": {**search, "where": "process", "error": err}})
    assert err in rep.degraded


def test_motion_while_not_propelled_is_reported_signed_along_the_heading():
    watch = MotionWatch()
    base = make_live_snapshot(state=ControllerState.IDLE)
    watch.observe(base)
    for k in range(30):  # dragged backward at 60 mm/s during the acquisition
        p = base.estimate.position - base.heading * 0.06 * (0.1 * k)
        est = replace(base.estimate, position=p)
        watch.observe(replace(base, t=1.0 + 0.1 * k, state=ControllerState.ACQUIRING,
                              estimate=est))
    rep = watch.report(replace(base, state=ControllerState.ACQUIRING))
    assert rep.uncommanded and rep.speed_mm_s == pytest.approx(-60.0, rel=1e-6)
    assert rep.since_start_mm == pytest.approx(-174.0, rel=1e-6)
    # then the capsule is lost: no speed from the old track, no "moving" warning
    nan3 = np.full(3, np.nan)
    lost = replace(base, t=1.0 + 0.1 * 29 + 1.0, state=ControllerState.ACQUIRING,
                   estimate=replace(base.estimate, position=nan3, moment_dir=nan3, ok=False))
    watch.observe(lost)
    rep = watch.report(lost)
    assert rep.speed_mm_s is None and not rep.uncommanded
    assert rep.since_start_mm == pytest.approx(-174.0, rel=1e-6)  # where it was last seen


def test_the_motion_of_propulsion_just_ended_is_not_uncommanded():
    """Propelled at 4 mm/s, then paused: for the window's 2 s the estimates still hold the
    propelled motion — no 'moving while not propelled' until every estimate in the window
    is from after the pause; motion that goes on after it is."""
    watch = MotionWatch()
    base = make_live_snapshot()
    S = ControllerState

    def at(t, x, state):
        est = replace(base.estimate, position=base.estimate.position + base.heading * x)
        snap = replace(base, t=t, state=state, estimate=est)
        watch.observe(snap)
        return watch.report(snap)

    for k in range(30):
        at(0.1 * k, 0.004 * 0.1 * k, S.PROPELLING)
    reps = [at(3.0 + 0.1 * k, 0.0116 + 0.004 * 0.1 * k, S.PAUSED) for k in range(40)]
    assert not any(r.uncommanded for r in reps[:19])  # the window still holds propulsion
    assert reps[-1].uncommanded  # still moving 4 s after the pause: uncommanded


@pytest.mark.parametrize(("state", "title", "action"), [
    (ControllerState.IDLE, "IDLE", "press Start"),
    (ControllerState.ACQUIRING, "ACQUIRING", "Stop to abort"),
    (ControllerState.PROPELLING, "PROPELLING", "Stop to halt"),
    (ControllerState.PAUSED, "PAUSED", "Start to resume"),
    (ControllerState.FAULT, "FAULT", "Reset to clear"),
    (ControllerState.ESTOP, "EMERGENCY STOP", "Reset to clear"),
])
def test_the_state_banner_names_the_state_its_reason_and_the_next_action(state, title,
                                                                          action):
    text = state_banner_html(make_live_snapshot(state=state, reason="because"))
    assert f'data-state="{title}"' in text and "because" in text and action in text
    assert 'data-state="CONTROL LOOP STOPPED"' in state_banner_html(make_live_snapshot(),
                                                                    loop_stopped=True)


def test_status_panel_updates_its_markdown(server):
    panel = StatusPanel(server.gui)
    try:
        panel.update(make_live_snapshot(travelled_m=0.0421))
        assert "Travelled: 42 mm" in panel.gui_text.content
    finally:
        panel.folder.remove()


def test_history_keeps_the_last_minute_in_time_order():
    h = History(window_s=60.0, dt_s=0.1)
    base = make_live_snapshot()  # one force split, not 10 000: the history reads t and speed
    for k in range(10000):  # 100 s of snapshots at 100 Hz: sampled every 0.1 s
        h.add(dataclasses.replace(base, t=k * 0.01, speed_m_s=k * 1e-6))
    t, v = h.arrays()
    assert len(t) == len(h) == 601
    assert t[-1] == 0.0 and t[0] == pytest.approx(-60.0, abs=0.02)
    assert np.all(np.diff(t) > 0)
    assert np.all(np.diff(v[:, 0]) > 0)  # speed rises with time, in order
    assert v[-1, 0] == pytest.approx(9990 * 1e-6 * 1e3)
    h.add(make_live_snapshot(t=0.0))  # controller restarted: history starts afresh
    assert len(h) == 1


def test_plots_panel_refresh_sends_the_history(server):
    plots = PlotsPanel(server.gui)
    try:
        for k in range(50):  # no forces for the first 10 samples (no pose yet)
            plots.add(make_live_snapshot(t=k * 0.1, net_roll_turns=k * 0.01,
                                    **({"forces": None} if k < 10 else {})))
        plots.refresh()
        t, roll = plots.gui_roll.data
        assert len(t) == 50 and roll[-1] == pytest.approx(0.49)
        tf, fp, fl, fr = plots.gui_forces.data  # the samples without forces are a gap
        assert len(tf) == 50 and np.isnan(fp[:10]).all() and np.isfinite(fp[10:]).all()
        assert tf[-1] == 0.0
        # then a minute and more without propelling: the charts are emptied (all gaps),
        # the old speed is not left standing as if it were recent
        for k in range(50, 700):
            plots.add(make_live_snapshot(t=k * 0.1, state=ControllerState.IDLE))
        plots.refresh()
        ts, speed = plots.gui_speed.data
        assert len(ts) == 601 and np.isnan(speed).all()
    finally:
        plots.folder.remove()


# ---------------------------------------------------------------------------
# Scene geometry
# ---------------------------------------------------------------------------


def test_actuator_frame_shows_the_moment_of_eq2():
    rng = np.random.default_rng(1)
    for _ in range(20):
        axis = actuation.unit(rng.normal(size=3))
        theta = rng.uniform(-10, 10)
        R = actuator_rotation(axis, theta)
        taz, tay = actuation.direction_angles(axis)
        np.testing.assert_allclose(R @ [0, 0, 1], actuation.actuator_moment_dir(theta, taz, tay),
                                   atol=1e-12)
        np.testing.assert_allclose(R @ [1, 0, 0], axis, atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_capsule_frame_long_axis_and_moment():
    axis = actuation.unit([1.0, 1.0, 0.2])
    m = actuation.unit(np.cross(axis, [0, 0, 1]))
    R = capsule_rotation(axis, m)
    np.testing.assert_allclose(R @ [0, 0, 1], axis, atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], m, atol=1e-12)
    R2 = capsule_rotation(None, m)  # axis unknown yet: still a rotation, x along m̂
    np.testing.assert_allclose(R2 @ [1, 0, 0], m, atol=1e-12)
    assert np.linalg.det(R2) == pytest.approx(1.0)


def test_the_arm_has_the_ur5_dimensions_and_holds_the_magnet_tool_down():
    from console.arm import TOOL_M, UR5_A2, UR5_A3, UR5_D1, UR5_D4, UR5_D5, UR5_D6, ur5_joints

    base = np.array([0.0, 0.45, 0.0])
    j = ur5_joints(base, np.array([0.05, 0.0, 0.25]))
    np.testing.assert_allclose(j["base"], base)

    def length(a, b):
        return float(np.linalg.norm(j[b] - j[a]))

    assert length("base", "shoulder") == pytest.approx(UR5_D1)  # 89.159 mm
    assert length("shoulder", "elbow") == pytest.approx(UR5_A2)  # 425 mm
    assert length("elbow", "wrist1") == pytest.approx(UR5_A3)  # 392.25 mm
    assert length("wrist1", "wrist2") == pytest.approx(UR5_D4)  # 109.15 mm
    assert length("wrist2", "wrist3") == pytest.approx(UR5_D5)  # 94.65 mm
    assert length("wrist3", "flange") == pytest.approx(UR5_D6)  # 82.3 mm
    np.testing.assert_allclose(j["flange"] - j["magnet"], [0, 0, TOOL_M])  # tool down
    # the shoulder, elbow and wrist 1 lie in one vertical plane through the base axis,
    # the wrist offset d4 across it, along the joints' common axis
    n = j["axis"]
    for k in ("shoulder", "elbow", "wrist1"):
        assert abs(float((j[k] - base) @ n)) < 1e-9
    np.testing.assert_allclose(j["wrist2"] - j["wrist1"], UR5_D4 * n, atol=1e-12)
    assert j["elbow"][2] > j["shoulder"][2]  # elbow up


def test_field_colours_are_monotonic_on_the_log_scale():
    b = np.geomspace(1e-6, 1e-2, 50)
    c = field_colors(b).astype(float)
    lum = c @ [0.2126, 0.7152, 0.0722]
    assert np.all(np.diff(lum) >= -1e-9)  # viridis: brightness rises with |B|
    np.testing.assert_array_equal(field_colors([1e-9])[0], field_colors([10e-6])[0])
    assert tuple(field_colors([np.nan])[0]) == (160, 160, 160)


def test_the_sensor_colours_are_sent_at_the_slow_cadence_and_only_when_seen_to_change(server):
    """viser rebuilds the point cloud's material on every change of its colours (a shader
    program: most of a software-rendered frame rate). The squares get their colours at the
    first update, then at most every SLOW_EVERY_UPDATES-th, and only when one moved by
    MIN_CHANGE; what is sent is field_colors of that update's field."""
    from console.scene import SLOW_EVERY_UPDATES, SensorGrid

    sp = grid_positions()
    view = SceneView(server.scene, sp)
    sent: list[tuple[int, np.ndarray]] = []
    writer = view.sensors._writer
    real = writer.set

    def spy(handle, name, value):
        if handle is view.sensors.node and name == "colors":
            sent.append((view.updates, np.array(value)))
        real(handle, name, value)

    writer.set = spy
    snap = make_live_snapshot()
    b0 = np.geomspace(2e-6, 4e-3, len(sp))
    fields = []
    for k in range(40):  # a field drifting by 0.2 % an update, then a step of 30 %
        fields.append(b0 * (1.002 ** k) * (1.3 if k >= 23 else 1.0))
        view.update(snap, fields[-1])
    ticks = [u for u, _ in sent]
    assert ticks[0] == 1  # at once
    assert all((u - 1) % SLOW_EVERY_UPDATES == 0 for u in ticks), ticks
    assert 26 in ticks  # the step, at the first slow update after it (update 24)
    for u, c in sent:
        np.testing.assert_array_equal(c, field_colors(fields[u - 1]))
    # between two sends no colour was seen to move less than MIN_CHANGE
    for (_u0, c0), (_u1, c1) in zip(sent, sent[1:], strict=False):
        assert np.abs(c1.astype(int) - c0.astype(int)).max() >= SensorGrid.MIN_CHANGE
    assert len(sent) < 40 // SLOW_EVERY_UPDATES + 1  # (the drift alone is not each)


def test_meshes_have_the_paper_dimensions():
    cap = meshes.load_capsule_mesh()
    np.testing.assert_allclose(cap.bounds[1] - cap.bounds[0], [0.016, 0.016, 0.035], atol=1e-4)
    assert cap.is_watertight
    for north in (True, False):
        v, f = meshes.hemisphere(0.025, north)
        h = trimesh.Trimesh(v, f)
        assert h.is_watertight and h.volume > 0  # outward winding
        assert h.volume == pytest.approx(2 / 3 * math.pi * 0.025**3, rel=0.02)
        assert (v[:, 2] >= -1e-12).all() if north else (v[:, 2] <= 1e-12).all()
    s = np.linspace(0, 1, 40)
    c = np.stack([0.3 * s, 0.05 * np.sin(5 * s), 0.04 + 0 * s], axis=1)
    r = 0.01 + 0.002 * s
    v, f = meshes.tube_mesh(c, r, n_sides=16)
    dist = np.linalg.norm(v.reshape(40, 16, 3) - c[:, None, :], axis=2)
    np.testing.assert_allclose(dist, np.broadcast_to(r[:, None], (40, 16)), rtol=1e-5)
    assert f.max() < len(v)


def test_scene_follows_the_snapshot(server):
    sp = grid_positions()
    centreline = np.stack([np.linspace(-0.2, 0.2, 30), np.zeros(30), np.full(30, 0.05)], 1)
    view = SceneView(server.scene, sp, tube=(centreline, np.full(30, 0.008)))
    snap = make_live_snapshot(truth=make_truth(capsule_position_m=np.array([0.0, 0.0, 0.05]),
                                          capsule_axis_dir=np.array([1.0, 0.0, 0.0])))
    view.update(snap, field_T=np.full(len(sp), 1e-3))
    np.testing.assert_allclose(view.capsule.node.position, snap.estimate.position)
    np.testing.assert_allclose(view.actuator.frame.position, snap.actuator_actual)
    R = vtf_matrix(view.actuator.frame.wxyz)
    taz, tay = actuation.direction_angles(snap.actuator_axis)
    np.testing.assert_allclose(R @ [0, 0, 1],
                               actuation.actuator_moment_dir(snap.theta_ax, taz, tay), atol=1e-5)
    assert view.ghost.node.visible and view.heading_arrow.node.visible
    assert view.geometry.lines.visible and view.arm.nodes["upper_arm"].visible
    assert "d 150 mm" in view.geometry.label.text and "α 10°" in view.geometry.label.text
    idle = replace(snap, state=ControllerState.IDLE,
                   params=replace(snap.params, alpha=math.radians(20.0)))
    view.update(idle)  # not applied yet: said so, not mixed with the measured d
    assert view.geometry.label.text == ("magnet 150 mm away · set: d 150 mm · α 20° · β 0° "
                                        "(applied at Start)")
    view.update(snap)
    assert len(view.tube_nodes) == 2
    view.update(replace(snap, estimate=None, truth=None))
    assert not view.capsule.node.visible and not view.ghost.node.visible
    assert not view.heading_arrow.node.visible and not view.geometry.lines.visible


def test_scene_arm_stands_on_the_given_base(server):
    base = np.array([0.1, -0.5, 0.0])
    view = SceneView(server.scene, grid_positions(), arm_base=base)
    snap = make_live_snapshot()
    view.update(snap)
    np.testing.assert_allclose(view.arm.joints["base"], base)
    np.testing.assert_allclose(view.arm.joints["magnet"], snap.actuator_actual)
    np.testing.assert_allclose(view.arm.nodes["base"].position, base)  # the drawn column
    default = SceneView(server.scene, grid_positions())
    np.testing.assert_allclose(default.arm.base, ARM_BASE_IN_BED_M)
    with pytest.raises(ValueError, match="arm_base"):
        SceneView(server.scene, grid_positions(), arm_base=(0.0, 0.45))


def test_scene_trail_is_sent_every_few_updates_and_resets(server):
    from console.scene import TRAIL_EVERY_UPDATES

    view = SceneView(server.scene, grid_positions())
    snap = make_live_snapshot()
    est = snap.estimate
    for k in range(TRAIL_EVERY_UPDATES - 1):
        moved = replace(est, position=est.position + [0.002 * k, 0.0, 0.0])
        view.update(replace(snap, estimate=moved))
    assert not view.trail.node.visible  # not yet re-sent
    view.update(replace(snap, estimate=replace(est, position=est.position + [0.05, 0, 0])))
    assert view.trail.node.visible
    # segments: the last step (a 34 mm jump) is a gap, not drawn (TRAIL_MAX_STEP_M)
    assert len(view.trail.node.points) == TRAIL_EVERY_UPDATES - 2
    view.update(snap, trail=False)  # a replayed jump adds nothing
    view.reset_trail()
    view.flush_trail_now()
    assert not view.trail.node.visible


def vtf_matrix(wxyz) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3(np.asarray(wxyz, dtype=float)).as_matrix()


# ---------------------------------------------------------------------------
# Console: per-client panels, arbitration, display loop
# ---------------------------------------------------------------------------


@pytest.fixture
def console(server):
    ctl = StandInController(make_live_snapshot(state=ControllerState.IDLE))
    con = build_console(server, ctl, sensor_positions=grid_positions(), start=False)
    yield con, ctl
    for ui in con.clients.values():
        ui.control.remove()
        ui.view.folder.remove()
        if ui.auto is not None:
            ui.auto.remove()


def test_a_narrow_page_folds_the_left_column_once_and_only_its_own(server, console,
                                                                    monkeypatch):
    """A page whose 3-D view is narrower than MIN_SCENE_PX gets one collapse of the left
    column's panel, on its own GUI channel (viser's message, the client scope's run id),
    at its first narrow camera message only; a wide page gets none."""
    from viser._messages import GuiSetPanelCollapsedMessage

    from console.page import MIN_SCENE_PX

    con, _ctl = console
    sent: list = []
    monkeypatch.setattr(server.gui._websock_interface, "queue_message", sent.append)
    wide, narrow = StandInClient(201, server.gui), StandInClient(202, server.gui)
    con.connect(wide)
    con.connect(narrow)
    sent.clear()
    wide.camera.report(MIN_SCENE_PX + 100)
    assert not [m for m in sent if isinstance(m, GuiSetPanelCollapsedMessage)]
    narrow.camera.report(0)  # (a page not laid out yet says 0: nothing)
    narrow.camera.report(MIN_SCENE_PX - 1)
    folds = [m for m in sent if isinstance(m, GuiSetPanelCollapsedMessage)]
    assert len(folds) == 1 and folds[0].collapsed
    assert folds[0].uuid == con.page.plots_panel._impl.uuid
    assert folds[0].run_id == server.gui._layout_run_id
    narrow.camera.report(MIN_SCENE_PX - 200)  # the operator unfolded it, or resized: kept
    narrow.camera.report(MIN_SCENE_PX - 1)
    assert len([m for m in sent if isinstance(m, GuiSetPanelCollapsedMessage)]) == 1
    con.disconnect(wide)
    con.disconnect(narrow)


def test_console_one_client_controls_the_others_watch(server, console):
    con, ctl = console
    a, b = StandInClient(101, server.gui), StandInClient(102, server.gui)
    con.connect(a)
    con.connect(b)
    pa, pb = con.control_panel(101), con.control_panel(102)
    assert con.arbiter.holder == 101
    assert not pa.gui_mode.disabled and pb.gui_mode.disabled and not pb.gui_estop.disabled
    assert "You have control" in pa.gui_banner.content
    assert "Watching" in pb.gui_banner.content
    pb.gui_sliders["alpha"].value = -20.0
    assert ctl.commands == []
    pa.gui_sliders["alpha"].value = 25.0
    assert ctl.commands[-1].params == {"alpha": pytest.approx(math.radians(25))}
    assert ctl.commands[-1].client == "Console 102"  # one naming: viser's id + 1
    # the controller applies it; the display step mirrors it on the watcher's controls
    ctl.snapshot = replace(ctl.snapshot,
                           params=replace(ctl.snapshot.params, alpha=math.radians(25)))
    con.step()
    assert pb.gui_sliders["alpha"].value == pytest.approx(25.0)
    assert len(ctl.commands) == 1  # mirroring sends nothing
    # a watcher asks; the holder hands over
    click(pb.gui_request)
    assert con.arbiter.requests == (102,)
    assert any("asks for control" in body for _t, body in a.notifications)
    click(pa.gui_release)
    assert con.arbiter.holder == 102 and not pb.gui_mode.disabled and pa.gui_mode.disabled
    # the holder's page closes: OPERATOR_LOST (the controller pauses whatever runs),
    # the watchers are told, control becomes free to take
    n = len(ctl.commands)
    con.disconnect(b)
    assert [(c.kind, c.client) for c in ctl.commands[n:]] == [
        (CommandKind.OPERATOR_LOST, "Console 103")]
    assert ("Operator Console 103 disconnected: control is free",
            "Press Take control to operate.") in a.notifications
    assert con.arbiter.holder is None
    assert "free" in pa.gui_banner.content and pa.gui_request.label == "Take control"
    click(pa.gui_request)
    assert con.arbiter.holder == 101


def test_console_step_updates_status_and_notifies_faults(server, console):
    con, ctl = console
    a = StandInClient(201, server.gui)
    con.connect(a)
    for _ in range(5):
        con.step()
    assert "Travelled: 12 mm" in con.status.gui_text.content
    ctl.snapshot = replace(ctl.snapshot, state=ControllerState.ESTOP,
                           reason="emergency stop by Console 202",
                           faults=("emergency stop by Console 202",))
    con.step()
    assert "EMERGENCY STOP" in con.status.gui_text.content
    assert ("Emergency stop", "emergency stop by Console 202") in a.notifications
    p = con.control_panel(201)
    assert not p.gui_reset.disabled and p.gui_start.disabled
    ctl.snapshot = replace(ctl.snapshot, warnings=("arm height clamped",))
    con.step()
    assert ("Warning", "arm height clamped") in a.notifications


def test_console_on_a_readonly_feed(server):
    feed = SnapshotFeed(grid_positions())
    con = Console(server, feed, sensor_positions=feed.sensor_positions)
    c = StandInClient(301, server.gui)
    con.connect(c)
    try:
        p = con.control_panel(301)
        assert con.read_only and con.arbiter.holder is None
        assert p.gui_mode.disabled and p.gui_estop.disabled and "Replay" in p.gui_banner.content
        with pytest.raises(TypeError):
            feed.push("not a snapshot")
        feed.push(make_live_snapshot(travelled_m=0.1), field_T=np.full(80, 2e-4))
        con.step()
        assert "Travelled: 100 mm" in con.status.gui_text.content
        assert feed.field_magnitudes().shape == (80,)
    finally:
        p.remove()
        con.clients[301].view.folder.remove()


def test_field_tap_and_truth_merge():
    cal = SensorCalibration(np.full((3, 3), 1e-5), np.broadcast_to(2 * np.eye(3), (3, 3, 3)))
    tap = FrameTap(cal)
    assert tap.magnitudes() is None
    raw = np.array([[1e-5 + 2e-4, 1e-5, 1e-5], [1e-5, 1e-5, 1e-5], [1.0, 1.0, 1.0]])
    tap(MagFrame(1, 0.0, raw, np.array([True, True, False])))
    m = tap.magnitudes()
    assert m[0] == pytest.approx(1e-4) and m[1] == pytest.approx(0.0) and np.isnan(m[2])

    class Ctl:
        snapshot = None
        params = OperatorParams()

        def __init__(self):
            self.subs, self.sent = [], []

        def subscribe(self, cb):
            self.subs.append(cb)

        def submit(self, cmd):
            self.sent.append(cmd)

    truth = make_truth(capsule_position_m=np.zeros(3))

    class World:
        def truth(self):
            return truth

    ctl = Ctl()
    src = InProcessSession(ctl, World())
    assert src.snapshot is None
    ctl.snapshot = make_live_snapshot()
    ctl.subs[0](ctl.snapshot)
    assert src.snapshot.truth is truth  # the one captured after the tick
    src.submit(Command(CommandKind.STOP))
    assert ctl.sent[0].kind == CommandKind.STOP


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------


def test_cli_rejects_bad_flags(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--port", "70000"])
    assert e.value.code != 0
    assert "--port" in capsys.readouterr().err
    assert main(["--replay", "/nonexistent/x.mcap"]) == 2
    err = capsys.readouterr().err
    assert "--replay" in err and "/nonexistent/x.mcap" in err
    assert main(["--replay", "a.mcap", "--config", "b.toml"]) == 2
    assert main(["--config", "/nonexistent/rig.toml"]) == 2
    err = capsys.readouterr().err
    assert "--config /nonexistent/rig.toml" in err and "not found" in err


def test_network_warning_only_off_loopback():
    assert network_warning("127.0.0.1") is None and network_warning("localhost") is None
    w = network_warning("0.0.0.0")
    assert w is not None and "0.0.0.0" in w and "network" in w


# ---------------------------------------------------------------------------
# bench.console_rate (no browser: its parts on hand-made frames)
# ---------------------------------------------------------------------------


def _viser_frame(messages: list[dict]) -> bytes:
    """One websocket frame in viser's wire format (16-byte header, zstd msgpack)."""
    import msgspec
    import zstandard

    inner = msgspec.msgpack.encode({"messages": messages})
    comp = zstandard.ZstdCompressor().compress(inner)
    return len(inner).to_bytes(8, "little") + len(comp).to_bytes(8, "little") + comp


def test_bench_rate_counts_frames_that_move_the_actuator(monkeypatch):
    from bench import console_rate as br

    moved = _viser_frame([{"type": "SetPositionMessage", "name": "/actuator"}])
    other = _viser_frame([{"type": "SetPositionMessage", "name": "/trail"}])
    assert br.decode_window(moved) == [{"type": "SetPositionMessage", "name": "/actuator"}]
    counter = br.FrameCounter()
    counter.on_frame(moved)  # not counting yet
    assert counter.frames == 0
    counter.counting = True
    clock = iter([10.0, 10.05, 10.2])
    monkeypatch.setattr(br.time, "perf_counter", lambda: next(clock))
    for payload in (moved, other, moved, b"garbage", "text", moved):
        counter.on_frame(payload)
    assert counter.frames == 5 and len(counter.stamps) == 3  # the str frame is skipped
    assert counter.rate_hz == pytest.approx(2 / 0.2)
    assert counter.max_gap_ms == pytest.approx(150.0)
    args = br._parse_args(["--seconds", "2", "--mode", "CRMA"])
    counter.states = ["ACQUIRING", "PROPELLING", "PROPELLING", "PAUSED"]
    out = br._result(args, counter, 2.0, "State: PROPELLING — a reason\nTravelled: 3 mm",
                     'rrma-console: loop summary {"ticks": 200, "missed_ticks": 0}', 0)
    assert out["final_state"] == "PROPELLING" and out["loop"]["ticks"] == 200
    assert out["final_reason"] == "a reason"
    assert out["scene_updates"] == 3 and out["ws_frames"] == 5
    assert out["ws_frames_undecodable"] == 1 and out["ws_first_decode_error"]  # b"garbage"
    assert out["states_seen"] == {"ACQUIRING": 1, "PROPELLING": 2, "PAUSED": 1}
    assert out["propelling_fraction"] == 0.5
    assert "10.0 Hz" in br._summary_line(out) and "200 ticks" in br._summary_line(out)
    assert br.moves_node([{"type": "SetPositionMessage", "name": "/capsule/estimate"}])


def test_bench_rate_runs_on_a_long_tube(tmp_path):
    """A 5-minute run must keep propelling: the console gets a copy of the simulated
    configuration on the 3 m intestine (the phantom's end stops it within a minute)."""
    import tomllib

    from bench import console_rate as br

    assert br._parse_args([]).tube == "intestine"
    cfg = tomllib.loads(Path(br.sim_config("intestine", str(tmp_path))).read_text())
    assert cfg["sim"]["tube"] == "intestine" and cfg["arm"]["backend"] == "sim"


def test_bench_rate_rejects_bad_flags(capsys):
    from bench import console_rate as br

    assert br.parse_viewport("800X600") == (800, 600)
    for bad in ("10x10", "abc", "800x600x2", "5000x600"):
        with pytest.raises(ValueError, match="--viewport"):
            br.parse_viewport(bad)
    assert br.main(["--seconds", "0.5"]) == 2
    assert "--seconds" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# Hardening: nobody drives unattended, limits enforced, loop and recording alarms
# ---------------------------------------------------------------------------


class RecordingStandIn(StandInController):
    """A stand-in whose console refusal records and direct E-stops the tests read."""

    @property
    def direct_estops(self) -> list[str]:
        return self.direct


@pytest.fixture
def live_console(server):
    """A console over a propelling stand-in whose snapshots are fresh (stamped at every
    read, as a running loop publishes: however slowly the machine runs the test)."""
    ctl = RecordingStandIn(make_live_snapshot(), alive=True)
    con = build_console(server, ctl, sensor_positions=grid_positions(), start=False)
    yield con, ctl
    for ui in con.clients.values():
        ui.control.remove()
        ui.view.folder.remove()
    con.alerts.gui_html.remove()


def test_one_name_per_browser_in_every_message():
    from console.panels import client_label

    assert [client_label(i) for i in (0, 1, 9)] == ["Console 1", "Console 2", "Console 10"]


def test_controlling_client_lost_mid_propulsion_pauses_and_tells_the_watchers(
        server, live_console):
    con, ctl = live_console
    holder, watcher = StandInClient(400, server.gui), StandInClient(401, server.gui)
    con.connect(holder)
    con.connect(watcher)
    con.disconnect(watcher)  # a watcher leaving changes nothing
    assert ctl.commands == [] and con.arbiter.holder == 400
    con.connect(watcher := StandInClient(402, server.gui))
    con.disconnect(holder)
    assert [(c.kind, c.client) for c in ctl.commands] == [
        (CommandKind.OPERATOR_LOST, "Console 401")]
    assert ("Operator Console 401 disconnected: propulsion paused",
            "Take control and press Start to resume.") in watcher.notifications
    assert con.arbiter.holder is None


FORGED = [("d", 60.0), ("alpha", 80.0), ("d", math.nan), ("speed", math.inf),
          ("theta_ar", -5.0), ("beta", 46.0)]


@pytest.mark.parametrize(("field", "value"), FORGED)
def test_values_outside_the_table_are_refused_recorded_and_snap_back(
        server, live_console, field, value):
    con, ctl = live_console
    client = StandInClient(410, server.gui)
    con.connect(client)
    panel = con.control_panel(410)
    before = panel.gui_sliders[field].value
    panel.gui_sliders[field].value = value  # as viser applies an incoming update
    assert ctl.commands == []  # never sent
    assert panel.gui_sliders[field].value == before  # snapped back
    assert panel.get_params() == OperatorParams()
    (refused,) = con.refusals
    assert refused["client"] == "Console 411" and refused["field"] == field
    assert ctl.events == [("refused_input", refused)]
    assert any(t == "Refused" and "must be a number in" in b for t, b in client.notifications)


def test_an_unknown_mode_is_refused_without_a_traceback(server, live_console, caplog):
    con, ctl = live_console
    con.connect(client := StandInClient(420, server.gui))
    panel = con.control_panel(420)
    with caplog.at_level("WARNING"):
        panel.gui_mode.value = "BOGUS"
    assert ctl.commands == [] and panel.gui_mode.value == "RRMA"
    assert con.refusals[-1]["field"] == "mode" and con.refusals[-1]["value"] == "'BOGUS'"
    assert ("Refused", "Mode must be one of DMA, CRMA, RRMA, Auto (got 'BOGUS'); the control "
            "shows the last accepted value.") in client.notifications
    assert not [r for r in caplog.records if r.exc_info]  # logged, no traceback
    # a forged value in flight never leaks into what Start sends
    panel._syncing += 1
    panel.gui_sliders["d"].value = 60.0
    panel._syncing -= 1
    click(panel.gui_start)
    assert ctl.commands[0].params["d"] == pytest.approx(0.15)
    # the range's own ends are accepted
    panel.gui_sliders["d"].value = 100.0
    panel.gui_sliders["d"].value = 250.0
    assert [c.params for c in ctl.commands[-2:]] == [{"d": pytest.approx(0.10)},
                                                     {"d": pytest.approx(0.25)}]


def test_sanitize_updates_keeps_only_a_value_of_the_inputs_type():
    from console.access import sanitize_updates

    assert sanitize_updates(150.0, {"value": 60}) == {"value": 60.0}
    for bad in ("abc", None, [1.0], {"x": 1}, True):
        (v,) = sanitize_updates(150.0, {"value": bad}).values()
        assert math.isnan(v)  # the panel refuses NaN and snaps back
    assert sanitize_updates(150.0, {"value": 60.0, "min": 0.0, "disabled": False}) == {
        "value": 60.0}
    assert sanitize_updates(150.0, {"min": 0.0}) == {}
    assert sanitize_updates("RRMA", {"value": 3}) == {}
    assert sanitize_updates("RRMA", {"value": "BOGUS"}) == {"value": "BOGUS"}
    assert sanitize_updates(False, {"value": True}) == {"value": True}
    assert sanitize_updates(False, {"value": "yes"}) == {}
    assert sanitize_updates((1.0, 2.0), {"value": [3.0, 4.0]}) == {"value": [3.0, 4.0]}
    assert sanitize_updates((1.0, 2.0), {"value": [3.0]}) == {}
    assert sanitize_updates(1.0, "not a dict") == {}


def test_a_stopped_loop_raises_the_banner_and_estop_goes_to_the_devices(server, live_console):
    con, ctl = live_console
    con.connect(client := StandInClient(430, server.gui))
    panel = con.control_panel(430)
    con.step()
    con.step()
    assert not con.loop_stopped() and not con.alerts.gui_html.visible
    click(panel.gui_estop)  # loop alive: the command goes through the loop
    assert ctl.kinds() == [CommandKind.ESTOP] and ctl.direct_estops == []
    # the loop stops publishing: its last snapshot ages
    ctl.alive = False
    ctl.snapshot = replace(ctl.snapshot, published_monotonic=time.monotonic() - 0.5)
    con.step()
    assert con.loop_stopped() and not con.alerts.gui_html.visible  # one step: not yet
    con.step()
    assert con.alerts.gui_html.visible
    assert "Control loop stopped" in con.alerts.gui_html.content
    assert any(t == "Control loop stopped" for t, _b in client.notifications)
    click(panel.gui_estop)
    assert ctl.direct_estops == ["Console 431"] and ctl.kinds() == [CommandKind.ESTOP]
    # a watcher's E-stop too (E-stop never needs control)
    con.connect(StandInClient(431, server.gui))
    click(con.control_panel(431).gui_estop)
    assert ctl.direct_estops == ["Console 431", "Console 432"]
    # the loop is back: banner cleared
    ctl.alive = True
    con.step()
    assert not con.alerts.gui_html.visible and not con.alerts.lines


def test_a_replay_is_never_a_stopped_loop(server):
    feed = SnapshotFeed(grid_positions())
    con = Console(server, feed, sensor_positions=feed.sensor_positions)
    try:
        feed.push(make_live_snapshot(published_monotonic=1.0))  # recorded long ago
        for _ in range(3):
            con.step()
        assert con.loop_age() is None and not con.alerts.gui_html.visible
    finally:
        con.alerts.gui_html.remove()


def test_a_failed_recording_is_notified_and_bannered_until_fine(server):
    ctl = StandInController(make_live_snapshot(), alive=True)  # a running loop
    ctl.recording_status = RecordingStatus(path="/tmp/rec/console-1.mcap")
    con = build_console(server, ctl, sensor_positions=grid_positions(), start=False)
    con.connect(a := StandInClient(440, server.gui))
    con.connect(b := StandInClient(441, server.gui))
    try:
        for _ in range(5):
            con.step()
        assert not con.alerts.gui_html.visible
        ctl.recording_status = RecordingStatus(
            path="/tmp/rec/console-1.mcap", failed=True,
            error="OSError: [Errno 28] No space left on device")
        for _ in range(5):
            con.step()
        for c in (a, b):
            assert any(t == "Recording failed" and "No space left" in body
                       for t, body in c.notifications)
        assert con.alerts.gui_html.visible and "No space left" in con.alerts.gui_html.content
        assert "**FAILED (OSError" in con.status.gui_text.content
        n = len(a.notifications)
        for _ in range(10):
            con.step()
        assert len(a.notifications) == n  # notified once, banner persists
        assert con.alerts.gui_html.visible
        ctl.recording_status = RecordingStatus(path="/tmp/rec/console-2.mcap")
        for _ in range(5):
            con.step()
        assert not con.alerts.gui_html.visible
    finally:
        for ui in con.clients.values():
            ui.control.remove()
            ui.view.folder.remove()
        con.alerts.gui_html.remove()


def test_cli_passes_stop_on_recording_failure(monkeypatch, capsys):
    import console.app as app

    seen = []

    class FakeSystem:
        def __init__(self, config, record_dir, stop_on_recording_failure=False, **_kw):
            seen.append(stop_on_recording_failure)
            raise RuntimeError("stand-in: not starting")

    class FakeProcess:
        def __init__(self, stop_on_recording_failure=False, **_kw):
            seen.append(("process", stop_on_recording_failure))
            raise RuntimeError("stand-in: not starting")

    monkeypatch.setattr(app, "LiveSystem", FakeSystem)
    monkeypatch.setattr(app, "LoopProcess", FakeProcess)
    assert main(["--no-record", "--stop-on-recording-failure", "--in-process"]) == 2
    assert main(["--no-record", "--in-process"]) == 2
    assert main(["--no-record", "--stop-on-recording-failure"]) == 2  # the loop process
    assert seen == [True, False, ("process", True)]
    capsys.readouterr()


def test_a_refused_value_is_in_the_session_recording(server, tmp_path):
    """The live system's recording gets every refusal on /events (kind refused_input)."""
    from console.live import LiveSystem
    from core.recording import RecordingReader

    system = LiveSystem(None, str(tmp_path))
    try:
        con = build_console(server, system, sensor_positions=system.sensor_positions,
                            start=False)
        con.connect(StandInClient(450, server.gui))
        con.control_panel(450).gui_sliders["alpha"].value = 80.0
        con.control_panel(450).remove()
        con.clients[450].view.folder.remove()
        con.alerts.gui_html.remove()
        path = system.recorder.path
    finally:
        system.close()
    with RecordingReader(path) as reader:
        events = [m.data for m in reader.iter("/events")]
    refused = [e["data"] for e in events if e["kind"] == "refused_input"]
    assert len(refused) == 1 and refused[0]["field"] == "alpha"
    assert refused[0]["client"] == "Console 451" and refused[0]["value"] == "80.0"


def test_the_twist_latch_holds_until_acknowledged_and_the_gauge_scales_to_the_alarm():
    from console.indicators import TwistAlarmLatch, roll_gauge_html

    latch = TwistAlarmLatch()
    calm = make_live_snapshot(net_roll_turns=1.0, net_roll_alarm_turns=3.0,
                         twist_alarm_action="unwind")
    assert not latch.observe(calm) and not latch.raised
    over = replace(calm, net_roll_turns=3.6, twist_alarm="unwinding")
    assert latch.observe(over) and not latch.observe(over)  # raised once
    assert latch.observe(replace(calm, net_roll_turns=0.2)) is False and latch.raised
    assert "+3.6 turns" in latch.text and "UNWINDING" in latch.text
    latch.acknowledge()
    assert not latch.raised
    gauge = roll_gauge_html(3.6, 3.0, "unwind", 0.5, twist_deg=37.0)
    assert "alarm ±3 turns → unwind (turn back)" in gauge and "−4.5" in gauge
    assert "tube twist (sim) +37°" in gauge and "#c0392b" in gauge  # over: red marker


def test_progress_along_the_simulated_tube_and_the_minimap():
    from console.indicators import MotionReport, tube_progress_text
    from console.minimap import minimap_svg

    truth = make_truth(s_m=0.1234, progress_fraction=0.62, finished=True)
    text = tube_progress_text(truth, 0.155, MotionReport(tube_since_start_mm=45.0))
    # no percentage beside the figures, no second distance since Start (PathPosition's)
    assert text == "Along the tube (sim): centre at 123 mm of 155 mm · **END OF TUBE reached**"
    assert tube_progress_text(None, None, MotionReport()) is None
    trail = np.array([[0.0, 0.0, 0.05], [0.01, 0.002, 0.05], [0.02, 0.004, 0.05]])
    svg = minimap_svg(grid_positions(), tube_xy=trail, trail_xy=trail, capsule_xy=trail[-1],
                      truth_xy=trail[-1][:2], end_reached=True)
    assert svg.count("<polyline") == 2 and "END REACHED" in svg and "100 mm" in svg


def test_theta_ar_is_disabled_outside_rrma(server):
    panel = ControlPanel(server.gui, StandInController().submit)
    try:
        assert not panel.gui_sliders["theta_ar"].disabled
        panel.gui_mode.value = "CRMA"
        assert panel.gui_sliders["theta_ar"].disabled
        assert "RRMA and Auto only" in panel.gui_sliders["theta_ar"].hint
        panel.gui_mode.value = "RRMA"
        assert not panel.gui_sliders["theta_ar"].disabled
        panel.gui_mode.value = "AUTO"  # Auto runs RRMA and tunes θ_ar (a start it may move)
        assert not panel.gui_sliders["theta_ar"].disabled
    finally:
        panel.remove()


def lost_estimate(snap: Snapshot) -> CapsuleEstimate:
    """What the localizer reports when it lost the capsule: no finite pose."""
    nan3 = np.full(3, np.nan)
    return replace(snap.estimate, position=nan3, moment_dir=nan3, axis=None,
                   position_std_m=math.nan, ok=False, info={"position_cov_m2": np.eye(3)})


def test_a_lost_capsule_is_drawn_grey_where_last_located_and_never_raises(server):
    sp = grid_positions()
    view = SceneView(server.scene, sp)
    snap = make_live_snapshot()
    lost = replace(snap, estimate=lost_estimate(snap), state=ControllerState.PAUSED)
    view.update(lost)  # lost before it was ever located: nothing to draw, no exception
    assert view.lost and not view.capsule.node.visible and not view.lost_label.visible
    view.update(snap)
    assert not view.lost and view.capsule.node.visible and view.quality.node.visible
    view.update(lost)
    assert view.lost and view.capsule.node.visible and view.lost_label.visible
    np.testing.assert_allclose(view.capsule.node.position, snap.estimate.position)
    assert tuple(view.capsule.node.color) == (150, 150, 150)
    assert not view.quality.node.visible and not view.heading_arrow.node.visible
    assert not view.capsule.moment.visible and view.capsule_position is None
    view.update(snap)  # found again: in its quality colour, no label
    assert not view.lost_label.visible and tuple(view.capsule.node.color) != (150, 150, 150)


def test_the_console_shows_a_lost_capsule_as_lost(server):
    snap = make_live_snapshot()
    ctl = StandInController(replace(snap, estimate=lost_estimate(snap)))
    con = build_console(server, ctl, sensor_positions=grid_positions(), start=False)
    for _ in range(STATUS_EVERY_STEPS):
        con.step()
    assert "Localization: **LOST**" in con.status.gui_text.content
    assert "LOCALIZATION LOST for" in con.state_banner._content
    assert "nan" not in con.page.minimap.content.lower()
    assert 'data-code="lost" data-priority="HIGH"' in con.alarm_panel.gui_list.content
    assert "rrma-flash" in con.state_banner._content  # high priority, unacknowledged
    ctl.snapshot = snap  # found again: the alarm stays latched, marked ended
    for _ in range(STATUS_EVERY_STEPS):
        con.step()
    assert "HIGH (ended) · Capsule not located" in con.state_banner._content
    assert "Localization: **good**" in con.status.gui_text.content
    con.actions.acknowledge_alarms(None)  # acknowledged (and ended): it goes
    for _ in range(STATUS_EVERY_STEPS):
        con.step()
    assert "LOCALIZATION LOST" not in con.state_banner._content
    assert "No alarms." in con.alarm_panel.gui_list.content
    assert [e.kind for e in con.alarms.log] == ["raised", "ended", "acknowledged"]
    recorded = [d for k, d in ctl.events if k == "alarm"]  # the recording's event log
    assert [(d["event"], d["code"], d["priority"], d["category"]) for d in recorded] == [
        ("raised", "lost", "HIGH", "clinical"), ("ended", "lost", "HIGH", "clinical"),
        ("acknowledged", "lost", "HIGH", "clinical")]
    assert recorded[2]["who"] == "local"


def test_the_twist_stripe_turns_by_the_tubes_twist_at_the_capsule_and_not_beyond_its_span():
    from console.scene_aids import TWIST_SPAN_M, twisted_stripe

    n_pts = 200
    c = np.stack([np.linspace(0.0, 0.3, n_pts), np.zeros(n_pts), np.full(n_pts, 0.05)], 1)
    r = np.full(n_pts, 0.01)
    t, normals = meshes.transport_frames(c)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    b = np.cross(t[0], normals[0])

    def angle_at(pts, x):  # the stripe's angle about the tube axis at x (rad)
        p = pts[np.argmin(np.abs(pts[:, 0] - x))] - [x, 0.0, 0.05]
        return math.atan2(float(p @ b), float(p @ normals[0]))

    straight = twisted_stripe(c, r, normals, s, 0.15, 0.0)
    np.testing.assert_allclose(np.linalg.norm(straight[:, 1:] - [0, 0.05], axis=1), 0.0102,
                               rtol=1e-6)  # on the wall, one straight line
    assert abs(angle_at(straight, 0.15)) < 1e-9
    psi = math.radians(120.0)
    pts = twisted_stripe(c, r, normals, s, 0.15, psi)
    assert angle_at(pts, 0.15) == pytest.approx(psi, abs=math.radians(2))
    assert angle_at(pts, 0.15 + TWIST_SPAN_M / 2) == pytest.approx(psi / 2, abs=math.radians(3))
    assert abs(angle_at(pts, 0.15 + 1.1 * TWIST_SPAN_M)) < 1e-6  # untwisted beyond the span


def test_the_uncertainty_ellipsoid_is_the_3_sigma_surface_of_the_covariance():
    from console.scene_aids import ELLIPSOID_SIGMAS, ellipsoid_mesh, position_cov

    cov = np.diag([4e-6, 1e-6, 0.25e-6])  # σ = 2, 1, 0.5 mm
    v, f = ellipsoid_mesh(cov)
    m = np.einsum("ni,ij,nj->n", v.astype(float), np.linalg.inv(cov), v.astype(float))
    np.testing.assert_allclose(m, ELLIPSOID_SIGMAS**2, rtol=1e-4)
    assert f.max() < len(v)
    est = make_live_snapshot().estimate
    np.testing.assert_allclose(position_cov(replace(est, info={"position_cov_m2": cov})), cov)
    np.testing.assert_allclose(position_cov(est), np.eye(3) * est.position_std_m**2)
    assert position_cov(replace(est, position_std_m=math.nan)) is None  # nothing to draw


def test_the_scene_shows_the_truth_error_the_quality_and_the_tube_twist(server):
    from console.indicators import LOC_FAIR_MM, localization_quality

    sp = grid_positions()
    n_pts = 60
    c = np.stack([np.linspace(-0.2, 0.2, n_pts), np.zeros(n_pts), np.full(n_pts, 0.05)], 1)
    view = SceneView(server.scene, sp, tube=(c, np.full(n_pts, 0.008)))
    snap = make_live_snapshot()
    p_true = snap.estimate.position + np.array([0.003, 0.004, 0.0])  # 5 mm off
    truth = make_truth(capsule_position_m=p_true, capsule_axis_dir=snap.heading, s_m=0.22,
                       twist_rad=math.pi)
    for _ in range(5):  # (the twist is redrawn every few updates)
        view.update(replace(snap, truth=truth))
    assert view.error.label.visible and "error 5.0 mm" in view.error.label.text
    assert tuple(view.quality.node.color) == localization_quality(snap.estimate).rgb
    assert view.quality.node.visible
    poor = replace(snap.estimate, position_std_m=2 * LOC_FAIR_MM * 1e-3)
    view.update(replace(snap, estimate=poor, truth=truth))
    assert localization_quality(poor).word == "poor"
    assert tuple(view.quality.node.color) == localization_quality(poor).rgb
    assert view.twist.node.visible and "+180°" in view.twist.label.text
    assert view.twist.label.visible and tuple(view.twist.node.colors[0, 0]) == (192, 57, 43)
    for _ in range(5):  # untwisted: the stripe stays (straight, green), the label goes
        view.update(replace(snap, truth=replace(truth, twist_rad=0.0)))
    assert view.twist.node.visible and not view.twist.label.visible


def test_the_banner_keeps_its_height_whatever_the_alarms():
    """The strip never grows or shrinks (the panels below it would jump under the
    operator's pointer): two alarm lines, the rest summed up on the second."""
    from console.indicators import BANNER_PX, alarm_lines

    heights = set()
    for extra in ((), ("one",), ("one", "two"), ("one", "two", "three", "four")):
        text = state_banner_html(make_live_snapshot(), extra=extra)
        heights.add(re.search(r"height:(\d+)px", text).group(1))
    assert heights == {str(BANNER_PX)}
    assert alarm_lines(()) == ["", ""] and alarm_lines(("a",)) == ["a", ""]
    assert alarm_lines(("a", "b", "c")) == ["a", "(+2 more, see Alarms) b · c"]


# ---------------------------------------------------------------------------
# Mode Auto (issue 17): its decisions shown, its parameters frozen from the page
# ---------------------------------------------------------------------------


def auto_status(**kw) -> AutopilotStatus:
    log = tuple(AutopilotLogEntry(10.0 + i, f"event {i}") for i in range(7)) + (
        AutopilotLogEntry(30.0, "θ_ar 90° → 105°: probe up: <b>progress</b> 1.23 mm/s over 8 s"),)
    base = dict(phase=AutoPhase.PROBE, probe="theta_ar", frozen=("d",), ranges={},
                speed_m_s=1.234e-3, recovery_step=0, pole_slips=1, relaxed=2,
                operator_requests=0, changes=7, events=9, log=log, decision_s_mean=2e-5,
                decision_s_max=1e-4, decision_ticks=900, decision_ticks_over_0_1ms=0)
    base.update(kw)
    return AutopilotStatus(**base)


def test_autopilot_html_shows_the_state_the_settings_and_the_latest_decisions_first():
    params = OperatorParams(mode=Mode.AUTO, theta_ar=math.radians(105), d=0.13)
    text = autopilot_html(auto_status(), params, now_t=32.0)
    assert "Auto: probe</b> (θ_ar)" in text and "progress +1.23 mm/s" in text
    assert "7 changes" in text
    assert "1 pole slip · 2 recovery steps undone · 0 operator requests" in text
    assert "θ_ar 105°" in text and "speed 360°/s" in text and "d 130 mm <b>(frozen)</b>" in text
    assert "α 10°" in text and "α 10° <b>(frozen)" not in text
    items = re.findall(r"<li>(.*?)</li>", text)
    assert len(items) == 6  # the latest six, newest first, each with its controller time
    assert items[0].startswith("<span style='color:#555'>t 30.0 s (2 s ago)</span>")
    assert "&lt;b&gt;progress&lt;/b&gt;" in items[0]  # escaped, never markup
    assert [re.search(r"event (\d)", i).group(1) for i in items[1:]] == list("65432")
    assert "Auto: ready (IDLE): press Start" in autopilot_html(auto_status(), params, 32.0,
                                                               ControllerState.IDLE)
    assert "Auto: asked (PAUSED)" in autopilot_html(auto_status(phase=AutoPhase.ASKED, probe=None),
                                                    params, 32.0, ControllerState.PAUSED)
    idle = autopilot_html(None, None)
    assert "Auto is not active" in idle and "<li>" not in idle
    assert "No decision yet" in autopilot_html(auto_status(log=()), params)


def test_the_holder_freezes_and_releases_auto_s_parameters_watchers_cannot(server, console):
    con, ctl = console
    params = OperatorParams(mode=Mode.AUTO)
    ctl.snapshot = make_live_snapshot(params=params, autopilot=auto_status(frozen=()))
    a, b = StandInClient(301, server.gui), StandInClient(302, server.gui)
    con.connect(a)
    con.connect(b)
    for _ in range(STATUS_EVERY_STEPS):
        con.step()
    pa, pb = con.clients[301].auto, con.clients[302].auto
    assert isinstance(pa, AutopilotPanel) and isinstance(pb, AutopilotPanel)
    assert "Auto: probe" in pa.gui_text.content and "event 6" in pb.gui_text.content
    assert not pa.gui_freeze["d"].disabled and pb.gui_freeze["d"].disabled
    n = len(ctl.commands)
    pa.gui_freeze["theta_ar"].value = True
    assert [(c.kind, c.params, c.client) for c in ctl.commands[n:]] == [
        (CommandKind.AUTOPILOT, {"freeze": ["theta_ar"]}, "Console 302")]
    # until the controller applies it, a refresh keeps the holder's tick (no flicker)
    for _ in range(STATUS_EVERY_STEPS):
        con.step()
    assert pa.gui_freeze["theta_ar"].value is True
    pb.gui_freeze["alpha"].value = True  # a watcher: nothing sent, the box snaps back
    assert len(ctl.commands) == n + 1 and pb.gui_freeze["alpha"].value is False
    # the controller applies the freeze: every page shows it
    ctl.snapshot = replace(ctl.snapshot, autopilot=auto_status(frozen=("theta_ar",)))
    for _ in range(STATUS_EVERY_STEPS):
        con.step()
    assert pb.gui_freeze["theta_ar"].value is True and pa.gui_freeze["theta_ar"].value
    pa.gui_freeze["theta_ar"].value = False
    assert ctl.commands[-1].params == {"unfreeze": ["theta_ar"]}
    # outside Auto the boxes are disabled for everyone
    ctl.snapshot = make_live_snapshot(params=OperatorParams(mode=Mode.RRMA))
    for _ in range(STATUS_EVERY_STEPS):
        con.step()
    assert pa.gui_freeze["d"].disabled and "Auto is not active" in pa.gui_text.content
    assert not any(h.visible for h in pa.gui_freeze.values())  # (shown in Auto only)


def test_in_auto_the_holder_s_sliders_show_what_auto_set_and_send_nothing(server, console):
    con, ctl = console
    params = OperatorParams(mode=Mode.AUTO)
    ctl.snapshot = make_live_snapshot(params=params, autopilot=auto_status())
    a = StandInClient(401, server.gui)
    con.connect(a)
    con.step()
    assert con.arbiter.holds(401)
    n = len(ctl.commands)
    ctl.snapshot = replace(ctl.snapshot, params=replace(params, theta_ar=math.radians(120),
                                                        d=0.13))
    con.step()
    pa = con.control_panel(401)
    assert pa.gui_sliders["theta_ar"].value == pytest.approx(120.0)
    assert pa.gui_sliders["d"].value == pytest.approx(130.0)
    assert len(ctl.commands) == n  # showing Auto's settings sends nothing
    pa.gui_sliders["alpha"].value = 14.0  # the operator's own change still goes out
    assert ctl.commands[-1].params == {"alpha": pytest.approx(math.radians(14))}
    # the holder picks RRMA; before the controller applies it Auto changes d once more:
    # the page keeps the operator's choice (it is not reset to Auto)
    pa.gui_mode.value = "RRMA"
    assert ctl.commands[-1].params == {"mode": Mode.RRMA}
    ctl.snapshot = replace(ctl.snapshot, params=replace(ctl.snapshot.params, d=0.125))
    con.step()
    assert pa.gui_mode.value == "RRMA"


def test_warnings_are_notified_once_per_code_not_per_text(console):
    """Two texts of one kind (Auto's notes, their numbers changing) are one toast; a
    warning of another kind is another; an old recording's snapshot (no codes) falls
    back to the text without its numbers."""
    con, ctl = console
    con.connect(client := StandInClient(470, con.server.gui))
    snap = make_live_snapshot(warnings=("Auto: d 150 → 140 mm", "Auto: θ_ar 90° → 120°",
                                   "magnet height limited to 100 mm above the bed"),
                         warning_codes=("auto", "auto", "height_limited"))
    con.notifier.new(snap)
    warned = [b for t, b in client.notifications if t in ("Warning", "Auto")]
    assert warned == ["Auto: d 150 → 140 mm", "magnet height limited to 100 mm above the bed"]
    # Auto's routine decision is information (a blue "Auto" toast), not a warning
    assert [b for t, b in client.notifications if t == "Warning"] == [warned[1]]
    con.notifier.new(replace(snap, warnings=("Auto: d 140 → 130 mm",), warning_codes=("auto",)))
    assert len([t for t, _ in client.notifications if t in ("Warning", "Auto")]) == 2
    # worded by the console from the fields (SI → mm), the controller's line without them
    worded = make_live_snapshot(
        warnings=("magnet height limited to 0.100 m above the bed",
                  "holding: localization not ok for 5 ticks"),
        warning_codes=("height_limited", "holding_lost"),
        warning_fields=({"min_height_m": 0.1}, {}))
    assert warning_texts(worded) == ("Magnet height limited to 100 mm above the bed",
                                     "holding: localization not ok for 5 ticks")
    old = make_live_snapshot(warnings=("holding: localization not ok for 5 ticks",
                                  "holding: localization not ok for 6 ticks"))
    assert len(set(warning_kinds(old))) == 1


def test_the_one_position_figure_adds_up_over_starts_and_the_strip_shows_it():
    """PathPosition: since Start is the controller's travelled; in all sums the Starts (the
    controller counts from zero at each Start from IDLE); a new world starts afresh. The
    strip's readings carry each figure with its unit, speed the same as Status's."""
    from console.indicators import PathPosition, strip_readings_html

    S = ControllerState
    path = PathPosition()
    for state, travelled in ((S.IDLE, 0.0), (S.ACQUIRING, 0.0), (S.PROPELLING, 0.020),
                             (S.PAUSED, 0.031), (S.PROPELLING, 0.035), (S.IDLE, 0.035),
                             (S.ACQUIRING, 0.0), (S.PROPELLING, -0.012)):
        path.observe(make_live_snapshot(state=state, travelled_m=travelled))
    assert path.since_start_mm == pytest.approx(-12.0)
    assert path.since_session_mm == pytest.approx(23.0)
    snap = make_live_snapshot(travelled_m=-0.012, speed_m_s=-0.0031, net_roll_alarm_turns=3.0)
    html_text = strip_readings_html(snap, path, None)
    assert "-12 mm since Start · +23 mm in all" in html_text
    assert "-3.1 mm/s · BACKWARD 3.1 mm/s" in html_text and "#c92a2a" in html_text
    assert "Capsule speed: -3.1 mm/s" in status_markdown(snap, path=path)
    assert "+23 mm in all" in status_markdown(snap, path=path)
    f = snap.forces
    mag = float(np.linalg.norm(np.asarray(f.f_p) + np.asarray(f.f_l) + np.asarray(f.f_r))) * 1e3
    assert f"{mag:.0f} mN" in html_text and "turns (alarm ±3)" in html_text
    path.reset()
    assert path.since_session_mm == 0.0 and path.since_start_mm == 0.0


def test_a_replay_says_replay_first_and_its_toasts_are_the_recordings(server):
    """Read-only (a replay): the banner's title is REPLAY (violet), the recorded state
    after it; the recorded emergency stop is toasted as "Recorded: …"; nothing offers a
    Reset world."""
    from console.indicators import REPLAY_BG

    feed = SnapshotFeed(grid_positions())
    con = Console(server, feed, sensor_positions=feed.sensor_positions)
    c = StandInClient(302, server.gui)
    con.connect(c)
    try:
        feed.push(make_live_snapshot(state=ControllerState.ESTOP, reason="emergency stop by x"))
        for _ in range(STATUS_EVERY_STEPS):
            con.step()
        banner = con.state_banner._content
        assert 'data-state="REPLAY"' in banner and REPLAY_BG in banner
        assert "recorded state: EMERGENCY STOP" in banner
        assert banner.index("REPLAY") < banner.index("EMERGENCY STOP")
        titles = [t for t, _ in c.notifications]
        assert "Recorded: Emergency stop" in titles and "Emergency stop" not in titles
        assert not con.control_panel(302).gui_reset_world.visible
    finally:
        con.control_panel(302).remove()
        con.clients[302].view.folder.remove()


def test_the_trail_draws_no_line_across_a_glitch_or_lost_frames():
    """A 40 mm jump of the estimate (a glitch, then back) and a gap of lost frames are not
    drawn: the trail's segments are its steps ≤ 15 mm between points not separated by a
    gap; the top view draws the same pieces (issue 26: long dark spikes off the tube)."""
    from console.minimap import minimap_svg
    from console.scene import TRAIL_MAX_STEP_M, Trail

    class Scene:
        def add_line_segments(self, *a, **k):
            class N:
                points, visible = None, False
            return N()

    tr = Trail(Scene())
    xs = [0.0, 0.002, 0.004, 0.006]
    for x in xs:
        tr.add(np.array([x, 0.0, 0.05]))
    tr.add(np.array([0.006, 0.040, 0.05]))  # a glitch 40 mm off
    tr.add(np.array([0.008, 0.0, 0.05]))  # back
    tr.gap()  # lost frames
    tr.add(np.array([0.012, 0.0, 0.05]))
    tr.add(np.array([0.014, 0.0, 0.05]))
    seg = tr.segments()
    lengths = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    assert len(seg) == 4 and lengths.max() <= TRAIL_MAX_STEP_M  # 3 + 1: no spike, no bridge
    pieces = tr.pieces()
    assert [len(q) for q in pieces] == [4, 1, 1, 2]
    svg = minimap_svg(grid_positions(), trail_xy=pieces)
    assert svg.count("<polyline") == 2  # the two pieces with a line; the lone points none
    tr.reset()
    assert len(tr.segments()) == 0 and tr.pieces() == []


def test_the_operator_types_a_name_shown_on_every_page_and_recorded(server, console):
    """The holder types a name (no password): its messages and records carry it, the
    watchers' access line says who has control, every page says which console it is; the
    name is kept Markdown-safe and printable, and a page that goes forgets it."""
    from console.panels import OPERATOR_NAMES, client_label

    con, ctl = console
    a, b = StandInClient(111, server.gui), StandInClient(112, server.gui)
    con.connect(a)
    con.connect(b)
    pa, pb = con.control_panel(111), con.control_panel(112)
    assert "**You have control.**" in pa.gui_banner.content
    assert "this page: Console 112" in pa.gui_banner.content
    pa.gui_name.value = "  Dr *Berg*\x07 "
    assert client_label(111) == "Dr *Berg* (Console 112)"
    assert "**You have control** as **Dr \\*Berg\\***." in pa.gui_banner.content
    assert "Dr \\*Berg\\* (Console 112) has control" in pb.gui_banner.content
    assert "this page: Console 113" in pb.gui_banner.content
    assert ("operator", {"console": "Console 112", "name": "Dr *Berg*",
                         "before": "Console 112"}) in ctl.events
    click(pa.gui_stop)  # (a command carries the name)
    assert ctl.commands[-1].client == "Dr *Berg* (Console 112)"
    con.disconnect(a)
    assert 111 not in OPERATOR_NAMES


def test_a_page_whose_connection_closed_is_no_longer_among_the_connected():
    """Between a page's connection closing and viser's disconnect callback, the registry
    no longer hands it out to be written to (get still finds it, for its removal)."""
    import inspect
    import types

    import viser

    from console.clients import ClientRegistry, ClientUI, connected

    def page(cid: int, done: bool):
        buf = types.SimpleNamespace(done=done)
        conn = types.SimpleNamespace(get_message_buffer=lambda: buf)
        client = types.SimpleNamespace(client_id=cid, _websock_connection=conn)
        return ClientUI(client=client, control=None, view=None), buf  # type: ignore[arg-type]

    reg = ClientRegistry()
    (a, _), (b, b_buf) = page(1, False), page(2, False)
    reg.add(a)
    reg.add(b)
    assert sorted(reg.all()) == [1, 2]
    b_buf.done = True  # its websocket closed; the callback has not run yet
    assert sorted(reg.all()) == [1] and reg.get(2) is b and not connected(b.client)
    assert connected(types.SimpleNamespace())  # (a stand-in without a connection: yes)
    # the attributes read are viser's own (a rename would make every page "connected")
    assert "_websock_connection" in inspect.getsource(viser.ClientHandle.__init__)
    from viser.infra._async_message_buffer import AsyncMessageBuffer
    assert "self.done" in inspect.getsource(AsyncMessageBuffer)


def test_the_display_loop_pauses_after_every_step_even_when_behind(console, monkeypatch):
    """Console._run: a step slower than the display period is followed by a pause of at
    least MIN_PAUSE_FRACTION of the period (not the next step at once): viser sends nothing
    shared while the scene's atomic block is open, and the control loop and the pages'
    callbacks need the interpreter too. The rate drops instead."""
    import console.app as app

    con, _ctl = console
    waits: list[float] = []
    steps = {"n": 0}

    def slow_step() -> None:  # a step that always overruns (the clock moved on 2 periods)
        steps["n"] += 1
        clock["t"] += 2.0 * con.period

    def wait(delay: float) -> bool:
        waits.append(delay)
        clock["t"] += delay
        return len(waits) >= 5  # stop after five steps

    clock = {"t": 100.0}
    import types

    # (console.app's own name for the time module: the server's threads keep the real one)
    monkeypatch.setattr(app, "time", types.SimpleNamespace(monotonic=lambda: clock["t"]))
    monkeypatch.setattr(con, "step", slow_step)
    monkeypatch.setattr(con._stop, "wait", wait)
    monkeypatch.setattr(con._stop, "is_set", lambda: len(waits) >= 5)
    con._run()
    assert steps["n"] == 5 and len(waits) == 5
    assert all(w == pytest.approx(app.MIN_PAUSE_FRACTION * con.period) for w in waits)
    assert 0.2 <= app.MIN_PAUSE_FRACTION <= 0.5
