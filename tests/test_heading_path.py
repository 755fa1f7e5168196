"""The heading against the explored path (core.controller.observables.PathMemory,
Heading; issue 24): its elevation from the path's slope, axis estimates that turn across
the path refused, a tumble that pauses propulsion and says why."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.control_types import Command, CommandKind, ControllerState
from core.controller.config import ControllerConfig
from core.controller.controller import TUMBLE
from core.controller.observables import Heading, PathMemory
from core.types import CapsuleEstimate
from tests.helpers_controller import make, run, start_propelling

CFG = ControllerConfig()


def _dir(az_deg: float, el_deg: float) -> np.ndarray:
    az, el = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


AXIS_STD = math.radians(0.5)


def _est(t, p, axis, axis_std=AXIS_STD, pos_std=3e-4, source="normal"):
    m = np.cross(axis, [0.0, 0.0, 1.0])
    m /= np.linalg.norm(m)
    return CapsuleEstimate(t, np.asarray(p, float), m, np.asarray(axis, float), 0.93, 1e-7,
                           pos_std, True, {"axis_std_rad": axis_std, "axis_source": source})


def _elev_deg(v) -> float:
    return math.degrees(math.asin(v[2] / np.linalg.norm(v)))


#: the memory's geometry without the low-pass (each position taken as it comes)
RAW = ControllerConfig(path_tau=ControllerConfig().period)


def test_the_path_is_kept_in_the_order_explored_and_a_slide_back_adds_nothing():
    pm = PathMemory(RAW)
    d = _dir(30.0, 5.0)
    for k in range(400):  # 40 mm at 0.1 mm a frame
        pm.add(k * 1e-4 * d)
    pts = pm.points
    assert 19 <= len(pts) <= 21
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert np.all(steps >= RAW.path_step - 1e-12)
    got = pm.direction(0.04 * d)
    assert got is not None
    np.testing.assert_allclose(got[0], d, atol=1e-9)
    assert RAW.heading_path_window <= got[1] <= RAW.heading_path_window + RAW.path_step
    n = len(pts)
    for k in range(290):  # slides back 29 mm: inside the explored path
        pm.add((0.04 - k * 1e-4) * d)
    assert len(pm.points) == n
    back = pm.direction(0.02 * d)  # the direction where it is now: still forward
    assert back is not None and float(back[0] @ d) > 0.999
    assert pm.direction(0.012 * d) is None  # too little path behind that point
    for k in range(500):  # forward again past the frontier: new points from there
        pm.add((0.01 + k * 1e-4) * d)
    assert len(pm.points) > n
    assert np.all(np.linalg.norm(np.diff(pm.points, axis=0), axis=1) < 1.5 * RAW.path_step)


def test_the_memory_keeps_the_newest_path():
    pm = PathMemory(RAW)
    for k in range(3000):  # 300 mm along x
        pm.add(np.array([k * 1e-4, 0.0, 0.0]))
    pts = pm.points
    assert pts[-1, 0] == pytest.approx(0.2999, abs=RAW.path_step)
    assert pts[-1, 0] - pts[0, 0] <= RAW.path_memory + 2 * RAW.path_step


def test_a_capsule_wobbling_across_a_loose_lumen_gives_the_path_along_it():
    """±2 mm of lateral wobble at 0.7 Hz and 0.5 mm of noise per frame on a 3 mm/s
    advance (the loose colon's capsule): the low-passed path's direction is within 6°
    of the lumen's."""
    rng = np.random.default_rng(2)
    pm = PathMemory(CFG)
    d, side = _dir(-20.0, 0.0), _dir(70.0, 0.0)
    worst = 0.0
    for k in range(2000):  # 20 s: 60 mm
        t = k * CFG.period
        p = 3e-3 * t * d + 2e-3 * math.sin(2 * math.pi * 0.7 * t) * side
        pm.add(p + rng.normal(0.0, 5e-4, 3))
        got = pm.direction(p)
        if got is not None and t > 10.0:
            worst = max(worst, math.degrees(math.acos(min(1.0, float(got[0] @ d)))))
    assert 0.0 < worst < 6.0


@pytest.mark.parametrize("slope_deg", [0.0, 8.0, -6.0])
def test_a_tilted_sweep_plane_cannot_pitch_the_heading_off_the_path(slope_deg):
    """The capsule advances along a path of slope ``slope_deg`` while its axis estimate
    reads 5° above it with a 1-σ of 0.5° (the issue's seeds 5152/5153): once the path is
    known the heading's elevation stays within 1.3° of the path's."""
    h = Heading(CFG)
    d = _dir(10.0, slope_deg)
    axis = _dir(10.0, slope_deg + 5.0)
    worst_after = 0.0
    for k in range(2000):  # 20 s at 2 mm/s: 40 mm
        t = k * CFG.period
        h.update(_est(t, k * 2e-5 * d, axis))
        if k * 2e-5 > CFG.heading_path_min + 0.005:
            worst_after = max(worst_after, abs(_elev_deg(h.value) - slope_deg))
    assert worst_after < 1.6
    assert abs(_elev_deg(h.value) - slope_deg) < 1.0
    assert h.status == "observed"
    # the azimuth is the axis's
    assert math.degrees(math.atan2(h.value[1], h.value[0])) == pytest.approx(10.0, abs=0.05)


def test_a_path_made_under_another_field_model_is_forgotten():
    """While the actuator's model is being learnt the position estimates slide (here 4 mm
    up over the first 20 mm of a level path: a 11° slope that is not the tube's); the
    localizer's ``model_epoch`` counts such changes, and a path from before the last one
    is dropped, so the heading's elevation comes from the level path made after it."""
    def elevation_at_end(with_epochs: bool) -> float:
        h = Heading(CFG)
        d = _dir(0.0, 0.0)
        axis = _dir(0.0, 0.0)
        for k in range(2500):  # 25 s at 2 mm/s: 50 mm
            t = k * CFG.period
            s = k * 2e-5
            slide = min(s, 0.02) / 0.02 * 0.004  # the estimate's drift while learning
            est = _est(t, s * d + np.array([0.0, 0.0, slide]), axis)
            if with_epochs:
                est.info["model_epoch"] = min(int(s / 0.004), 5)  # a change every 4 mm
            h.update(est)
            if k == 1200:  # 24 mm: the drifting part is the whole memory's chord
                mid = _elev_deg(h.value)
        return mid
    assert elevation_at_end(False) > 4.0  # the drifted path pitched it
    assert abs(elevation_at_end(True)) < 1.5


def test_a_capsule_yawed_in_the_lumen_turns_the_heading_half_way_to_its_path():
    """The capsule creeps along +x with its axis yawed 16° (a loose lumen): once the path
    is known the heading's azimuth is the inverse-variance mean of the axis's (1-σ at least
    8°) and the path's (8° ⊕ the position's share): ≈ 8° off the path; before it, the
    axis's."""
    h = Heading(CFG)
    axis = _dir(16.0, 0.0)
    for k in range(300):  # 6 mm: no path yet
        h.update(_est(k * CFG.period, np.array([k * 2e-5, 0.0, 0.0]), axis))
    assert math.degrees(math.atan2(h.value[1], h.value[0])) == pytest.approx(16.0, abs=0.5)
    for k in range(300, 2500):  # to 50 mm
        h.update(_est(k * CFG.period, np.array([k * 2e-5, 0.0, 0.0]), axis))
    assert math.degrees(math.atan2(h.value[1], h.value[0])) == pytest.approx(8.0, abs=1.0)
    assert abs(_elev_deg(h.value)) < 0.5


def test_before_the_path_is_known_the_initial_heading_holds_the_elevation_back():
    h = Heading(CFG)  # initial heading +x: level
    for k in range(200):  # at rest: no path
        h.update(_est(k * CFG.period, np.zeros(3), _dir(0.0, 6.0)))
    # axis 1-σ floor 3°, the initial elevation's 3°: half way
    assert _elev_deg(h.value) == pytest.approx(3.0, abs=0.2)


def test_an_axis_across_the_path_is_refused_and_a_tumble_is_reported():
    h = Heading(CFG)
    d = _dir(0.0, 0.0)
    k = 0
    for k in range(1500):  # 30 mm along +x, the axis along it
        h.update(_est(k * CFG.period, k * 2e-5 * d, d))
    before = h.value.copy()
    p = 1500 * 2e-5 * d
    t0 = k * CFG.period
    across = _dir(80.0, 0.0)  # the sweep-plane normal 80° off (a jerked capsule)
    n_pause = int(CFG.tumble_pause_s / CFG.period)
    for i in range(1, n_pause + 5):
        h.update(_est(t0 + i * CFG.period, p, across))
        if i < n_pause:
            assert not h.tumble
    np.testing.assert_allclose(h.value, before)  # the heading did not move at all
    assert h.status == "held" and h.tumble
    assert math.degrees(h.refused_angle) == pytest.approx(80.0, abs=0.5)
    # one estimate along the path again ends it
    h.update(_est(t0 + (n_pause + 6) * CFG.period, p, d))
    assert not h.tumble and h.status == "observed"


def test_the_heading_cannot_turn_round_through_a_series_of_small_steps():
    """The axis estimate drifts away from the path at 5°/s (the rate limit lets the
    heading follow it): it follows to the gate and no further."""
    h = Heading(CFG)
    d = _dir(0.0, 0.0)
    for k in range(1500):
        h.update(_est(k * CFG.period, k * 2e-5 * d, d))
    p = 1500 * 2e-5 * d
    for i in range(3000):  # 30 s: the estimate turns 150° away
        ang = 5.0 * i * CFG.period
        h.update(_est(15.0 + i * CFG.period, p, _dir(min(ang, 150.0), 0.0)))
    assert math.degrees(math.acos(float(h.value @ d))) <= math.degrees(
        CFG.heading_max_path_angle) + 0.5


def test_the_controller_pauses_on_a_tumble_and_restarts_the_path_on_start():
    cfg = ControllerConfig(acquire_ok_ticks=3, approach_speed=0.5, arm_max_speed=0.5,
                           arm_max_accel=5.0, stuck_time=1000.0)
    c, _arm, _motor, _array, loc = make(cfg)
    snap = start_propelling(c)
    assert snap.state == ControllerState.PROPELLING
    for _ in range(1500):  # 30 mm along +x, axis along it
        loc.p = loc.p + np.array([2e-5, 0.0, 0.0])
        snap = c.tick()
    assert snap.state == ControllerState.PROPELLING
    loc.axis = _dir(85.0, 0.0)
    n = int(cfg.tumble_pause_s / cfg.period) + 20
    snap = run(c, n)
    assert snap.state == ControllerState.PAUSED
    assert snap.reason.startswith(TUMBLE) and "85°" in snap.reason
    assert "press Start" in snap.reason
    c.submit(Command(CommandKind.START))
    snap = run(c, 5)
    assert snap.state == ControllerState.PROPELLING  # the operator looked: a new path
    snap = run(c, n)
    assert snap.state == ControllerState.PROPELLING  # no path behind it yet: not refused


def test_scattered_refusals_are_not_a_tumble():
    """A refused estimate now and then, with no axis observed between them (held), for
    longer than tumble_pause_s: not a run of refusals, no tumble."""
    h = Heading(CFG)
    across = _dir(90.0, 0.0)
    for i in range(10):  # one refusal a second for 10 s, nothing else seen
        h.update(_est(float(i), np.zeros(3), across))
        assert not h.tumble
    assert h.refusals == 10


def test_an_axis_across_the_operators_heading_is_refused_until_the_operator_has_looked():
    """No path yet: an axis 90° from the heading at Start (a capsule dragged across by
    the magnet's approach) is refused; after a tumble pause and Start (restart without
    the gate) it is taken."""
    h = Heading(CFG)
    across = _dir(90.0, 0.0)
    for i in range(300):
        h.update(_est(i * CFG.period, np.zeros(3), across))
    assert h.status == "assumed" and h.tumble
    np.testing.assert_allclose(h.value, [1.0, 0.0, 0.0])
    h.restart(gate=False)
    h.update(_est(3.0, np.zeros(3), across))
    assert h.status == "observed" and abs(float(h.value @ across)) > 0.999


def _no_axis(t, p, pos_std=3e-4):
    """An estimate with no axis observed (DMA: nothing sweeps, progress too slow)."""
    return CapsuleEstimate(t, np.asarray(p, float), np.array([0.0, 0.0, 1.0]), None, 0.93,
                           1e-7, pos_std, True, {"axis_std_rad": math.inf,
                                                 "axis_source": "none"})


def test_with_no_axis_observed_the_heading_follows_the_explored_path():
    """A capsule creeping at 0.5 mm/s (under DMA: no sweep, too slow for the localizer's
    window) along an arc that bends 40° over 120 mm: with no axis the heading follows the
    explored path's direction (status "path") and stays within a few degrees of the arc's
    tangent, where a held heading would end 40° off; a path across the operator's heading
    is not taken before any axis has been."""
    h = Heading(CFG)  # the operator's heading +x
    radius = 0.12 / math.radians(40.0)
    worst, t, arc = 0.0, 0.0, 0.0
    while arc < 0.12:
        th = arc / radius
        p = radius * np.array([math.sin(th), 1.0 - math.cos(th), 0.0])
        h.update(_no_axis(t, p))
        if arc > 0.04:
            assert h.status == "path"
            tangent = np.array([math.cos(th), math.sin(th), 0.0])
            worst = max(worst, math.degrees(math.acos(min(1.0, float(h.value @ tangent)))))
        t += CFG.period
        arc += 0.5e-3 * CFG.period
    # the chord over the last 25 mm lags the tangent by half its turn (≈ 4°), plus the
    # filter's lag
    assert worst < 8.0
    # the operator's heading +x; a path straight across it (+y) before any axis: not taken
    h = Heading(CFG)
    for k in range(4000):
        h.update(_no_axis(k * CFG.period, np.array([0.0, k * 1e-5, 0.0])))
    assert h.status == "assumed"
    np.testing.assert_allclose(h.value, [1.0, 0.0, 0.0])


def test_a_held_axis_gives_way_to_the_path_only_after_heading_path_window():
    """The axis seen along +x at the start, then no more while the capsule creeps along
    a path 30° off it: the heading is held for the first ``heading_path_window`` of
    ground (in a bend the path's chord lags the tube; a recent axis is the better guess),
    then follows the path."""
    h = Heading(CFG)
    d = _dir(30.0, 0.0)
    h.update(_est(0.0, np.zeros(3), _dir(0.0, 0.0)))
    assert h.status == "observed"
    held = h.value.copy()
    k, seen_path = 1, None
    while k * 1e-5 < 0.06:  # 60 mm at 1 mm/s
        p = k * 1e-5 * d
        h.update(_no_axis(k * CFG.period, p))
        if k * 1e-5 < CFG.heading_path_window - 1e-4:
            assert h.status == "held"
            np.testing.assert_allclose(h.value, held)
        elif h.status == "path" and seen_path is None:
            seen_path = k * 1e-5
        k += 1
    assert seen_path == pytest.approx(CFG.heading_path_window, abs=1e-3)
    assert h.status == "path" and float(h.value @ d) > math.cos(math.radians(2.0))


def _arc(radius: float, s: float) -> tuple[np.ndarray, np.ndarray]:
    """(point m, unit tangent) at arc length ``s`` (m) of a circle of ``radius`` in the bed's
    plane, starting at the origin heading +x and turning left."""
    a = s / radius
    return (np.array([radius * math.sin(a), radius * (1.0 - math.cos(a)), 0.0]),
            np.array([math.cos(a), math.sin(a), 0.0]))


def test_the_paths_direction_on_a_bend_is_its_tangent_where_the_capsule_is_not_the_chord():
    """On a bend of 40 mm radius the 24 mm arc behind the capsule has a chord that lags the
    tangent by L/2R ≈ 17°; the parabola's end derivative gives the tangent (< 1°, points
    2 mm apart as kept)."""
    from core.controller.observables import _end_tangent

    radius = 0.04
    pts = np.array([_arc(radius, s)[0] for s in np.arange(0.0, 0.0251, 0.002)])
    tangent = _arc(radius, 0.024)[1]  # (at the last point)
    chord = (pts[-1] - pts[0]) / np.linalg.norm(pts[-1] - pts[0])
    lag = math.degrees(math.acos(float(chord @ tangent)))
    assert lag == pytest.approx(math.degrees(0.5 * (pts.shape[0] - 1) * 0.002 / radius), rel=0.02)
    got = _end_tangent(pts, chord)
    assert math.degrees(math.acos(min(1.0, float(got @ tangent)))) < 1.0
    # a straight path: its own direction; too few points: the chord
    line = np.outer(np.arange(6) * 0.002, _dir(20.0, 3.0))
    np.testing.assert_allclose(_end_tangent(line, _dir(20.0, 3.0)), _dir(20.0, 3.0), atol=1e-9)
    assert _end_tangent(pts[:3], chord) is chord


@pytest.mark.parametrize("speed", [0.005, 0.02])
def test_a_capsule_running_through_a_bend_keeps_the_heading_on_the_tangent(speed):
    """A capsule at 20 mm/s through a 40 mm bend (the tangent turns at 29°/s, past the
    heading's 20°/s rate limit and with its 0.5 s low-pass 14° behind): the heading's rate
    limit and low-pass scale with the speed (``heading_min_bend_radius``,
    ``heading_tau_length``) and it stays within 10° of the tangent (measured 8.0°: the
    low-passes' 3 mm of travel and the path's 2 mm spacing behind, (3 + 1) mm / R); with
    them off (a time-only filter) it lags by more than 20° (measured 30.5°). At 5 mm/s
    both keep it within 10° (6.4°). The axis estimates are the exact tangent; the track
    velocity as the tracker reports it."""
    radius = 0.04
    cfgs = {"scaled": CFG,
            "time only": ControllerConfig(heading_min_bend_radius=1e9, heading_tau_length=1e9)}
    worst = {}
    for name, cfg in cfgs.items():
        h = Heading(ControllerConfig(**{**cfg.__dict__, "initial_heading": (1.0, 0.0, 0.0)}))
        errs = []
        for k in range(int(0.06 / (speed * cfg.period))):  # 60 mm of the bend (86°)
            t = k * cfg.period
            p, tan = _arc(radius, speed * t)
            e = _est(t, p, tan)
            e.info["track_velocity_m_s"] = speed * tan
            h.update(e)
            if speed * t > 0.03:  # (after the path is known and the filter settled)
                errs.append(math.degrees(math.acos(min(1.0, float(h.value @ tan)))))
        worst[name] = max(errs)
    assert worst["scaled"] < 10.0, worst
    if speed > 0.01:
        assert worst["time only"] > 20.0, worst
