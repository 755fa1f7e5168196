"""Mode Auto (core.controller.autopilot): each rule against a scripted world where the
right answer is known, hysteresis, freeze, limits (hypothesis over worlds and operator
ranges), Stop / E-stop preempting Auto, and the closed loop on the simulated world.

The scripted world is a function of the parameters: the speed of progress (m/s), the
rate of pole slips (1/s), the fraction of frames whose localization is not ok, and the
net roll, which follows the actuator angle (a capsule rolling with the field) plus a
drift. Time advances in coarse steps (Auto decides on windows of seconds).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from helpers_controller import make, run, start_propelling
from helpers_recording import assert_autopilot_equal
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core import magnetics
from core.control_types import (
    OPERATOR_LIMIT_BY_FIELD,
    Command,
    CommandKind,
    ControllerState,
    OperatorParams,
)
from core.controller import ControllerConfig, validate_params
from core.controller.autopilot import (
    LADDER,
    TUNED,
    Autopilot,
    AutopilotConfig,
    Observation,
    moment_lag,
    operator_ranges,
)
from core.schedules import AngleSchedule, Mode, ScheduleParams

DEG = math.pi / 180.0
MM = 1e-3
CFG = ControllerConfig()
RANGES = operator_ranges(CFG.min_distance, CFG.max_distance, CFG.motor_max_speed)
PAPER = OperatorParams(mode=Mode.AUTO)


class Drive:
    """The part of the controller's MotorDrive that Auto touches: ``schedule``."""

    def __init__(self, params: OperatorParams):
        self.schedule = AngleSchedule(ScheduleParams(Mode.RRMA, params.theta_ar, params.speed))

    def set_params(self, params: OperatorParams) -> None:
        self.schedule.set_params(ScheduleParams(Mode.RRMA, params.theta_ar, params.speed))


class World:
    """A scripted world. ``speed(p)`` m/s, ``slips(p)`` 1/s, ``bad(p)`` fraction of frames
    not ok, ``drift(p)`` turns/s of net roll besides the rolling with the field;
    ``coupling`` (±1): turns of roll per turn of θ_ax."""

    def __init__(self, speed=None, slips=None, bad=None, drift=None, coupling=1.0,
                 noise=0.3 * MM, seed=0):
        self.speed = speed or (lambda p: 1.0 * MM)
        self.slips = slips or (lambda p: 0.0)
        self.bad = bad or (lambda p: 0.0)
        self.drift = drift or (lambda p: 0.0)
        self.coupling = coupling
        self.rng = np.random.default_rng(seed)
        self.noise = noise


class Run:
    """Auto against a World, ``dt`` s a step; records every parameter set and event."""

    def __init__(self, world: World, params: OperatorParams = PAPER, ap: Autopilot | None = None,
                 feasible=None, alarm: float = 3.0, dt: float = 0.05):
        self.world, self.params, self.dt, self.alarm = world, params, dt, alarm
        self.ap = ap or Autopilot(RANGES)
        self.feasible = feasible
        self.drive = Drive(params)
        self.theta0 = self.drive.schedule.theta
        self.t = self.path = self.drift = self.lag = 0.0  # path: the true one (m)
        self.history: list[tuple[float, OperatorParams]] = [(0.0, params)]
        self.events: list[tuple[float, str]] = []
        self.rolls: list[float] = []
        self.pause: str | None = None
        self.ap.reset(0.0)

    @property
    def roll(self) -> float:
        w = self.world
        return w.coupling * (self.drive.schedule.theta - self.theta0) / (2 * math.pi) + self.drift

    def run(self, seconds: float) -> Run:
        w, dt = self.world, self.dt
        end = self.t + seconds
        while self.t < end - 1e-9 and self.pause is None:
            self.t += dt
            p = self.params
            theta = self.drive.schedule.step(dt)
            self.path += w.speed(p) * dt
            self.drift += w.drift(p) * dt
            slip_p = w.slips(p) * dt
            self.lag = (self.lag + 2 * math.pi * slip_p + math.pi) % (2 * math.pi) - math.pi \
                if slip_p > 0 else 0.1 * math.sin(theta)
            for _ in range(5):  # 100 Hz frames
                self.ap.note_frame(self.t, bool(w.rng.random() >= w.bad(p)), 0.2 * MM)
            measured = self.path + w.rng.normal(0.0, w.noise)  # the filtered estimate's error
            obs = Observation(self.t, measured, self.roll, theta, self.alarm, "", self.lag)
            self.rolls.append(obs.net_roll)
            dec = self.ap.step(obs, p, self.drive, self.feasible)
            self.events += [(self.t, e) for e in dec.events]
            if dec.changes:
                self.params = validate_params(replace(p, **dec.changes), CFG)
                self.drive.set_params(self.params)
                self.history.append((self.t, self.params))
            self.pause = dec.pause
        return self

    def values(self, name: str, since: float = 0.0) -> list[float]:
        return [getattr(p, name) for t, p in self.history if t >= since]

    def changes(self, name: str, since: float = 0.0, until: float = math.inf) -> int:
        vals = [getattr(p, name) for t, p in self.history if since <= t < until]
        return int(np.count_nonzero(np.diff(vals))) if len(vals) > 1 else 0


def _texts(run: Run) -> str:
    return "\n".join(e for _, e in run.events)


# ------------------------------------------------------------------ each rule


def test_theta_ar_rises_where_progress_rises_with_it():
    world = World(speed=lambda p: 0.5 * MM * (p.theta_ar / (90 * DEG)) ** 2)
    r = Run(world).run(300)
    # up to the twist budget's share (0.6 × 180° = 108°: the swing alone winds the wall)
    assert r.params.theta_ar == pytest.approx(108 * DEG)
    assert "θ_ar 105° kept" in _texts(r) or "θ_ar 108° kept" in _texts(r)
    # the other parameters do not help here: they end at the paper's point, but for one
    # probe that may be running (once θ_ar is at its cap, a window's ±5 % noise can get a
    # probe of them kept and then undone: not asserted)
    off = [n for n in ("speed", "alpha", "d") if getattr(r.params, n) != getattr(PAPER, n)]
    assert len(off) <= 1


def test_speed_settles_below_the_loss_of_synchrony_with_hysteresis():
    """Faster is better until 500°/s; above it the capsule slips a pole every 0.5 s."""
    world = World(speed=lambda p: 1.0 * MM * p.speed / (360 * DEG),
                  slips=lambda p: 2.0 if p.speed > 500 * DEG else 0.0)
    r = Run(world).run(1800)
    speeds = np.array(r.values("speed"))
    assert speeds.max() <= 540 * DEG + 1e-9  # one step above the limit at most
    assert r.params.speed == pytest.approx(480 * DEG)  # the fastest synchronous step
    assert "pole slips" in _texts(r)
    # the ceiling's hold doubles each time it is hit again: brief visits above the limit,
    # ever rarer (no oscillation)
    times = np.array([t for t, p in r.history])
    visits = times[1:][np.diff((speeds > 500 * DEG).astype(int)) == 1]
    assert 1 <= len(visits) <= 6
    gaps = np.diff(visits)
    assert np.all(np.diff(gaps) > 0), visits  # each gap longer than the one before
    assert r.changes("speed", since=1200) <= 4


def test_twist_rising_with_speed_keeps_the_net_roll_under_the_alarm():
    """Speed helps progress but winds the tissue: the net roll drifts faster with speed."""
    world = World(speed=lambda p: 1.0 * MM * p.speed / (360 * DEG),
                  drift=lambda p: 0.02 * (p.speed / (360 * DEG)) ** 2)
    r = Run(world).run(1200)
    assert max(abs(x) for x in r.rolls) <= 3.0  # the alarm
    assert "turning back" in _texts(r)
    assert max(abs(x) for x in r.rolls) <= 0.6 * 3.0 + 0.1  # the guard acts at 60 %


def test_net_roll_guard_finds_the_way_back_whatever_the_coupling():
    for coupling in (1.0, -1.0):
        world = World(drift=lambda p: 0.05, coupling=coupling)
        r = Run(world).run(300)
        assert max(abs(x) for x in r.rolls) <= 0.6 * 3.0 + 0.1, coupling
        assert abs(r.rolls[-1]) < 1.5


def test_stuck_runs_the_recovery_ladder_in_order_then_asks_the_operator():
    r = Run(World(speed=lambda p: 0.0)).run(400)
    assert r.pause is not None and r.pause.startswith("stuck: Auto's recovery")
    text = _texts(r)
    order = ["θ_ar 90° → 108°", "d 150 mm → 130 mm", "d 130 mm → 100 mm", "α 10° → 20°",
             "a one-way turn of 0.", "one-way turn done", "turn over",
             "operator needed"]
    pos = [text.find(s) for s in order]
    assert all(p >= 0 for p in pos), (order, pos, text)
    assert pos == sorted(pos)
    assert len(LADDER) == 5
    # the turn went one way, never past the twist budget (0.5 turn), and came back
    peak = max(abs(x) for x in r.rolls)
    assert 0.25 <= peak <= 0.5 + 0.05
    assert abs(r.rolls[-1]) <= 0.35
    assert r.ap.asks == 1
    assert r.t < 120  # five windows of 8 s after 2 s settling, the turn and back


def test_recovery_stops_when_progress_returns():
    world = World(speed=lambda p: 1.0 * MM if p.d <= 0.131 else 0.0)
    r = Run(world).run(200)
    assert r.pause is None
    assert "recovered: progress" in _texts(r)
    assert r.params.d <= 0.131
    assert "one-way turn" not in _texts(r)


def test_poor_localization_backs_the_magnet_off_and_holds_a_floor():
    """Closer is faster, but below 120 mm a fifth of the frames are not ok."""
    world = World(speed=lambda p: 1.0 * MM * (0.15 / p.d) ** 4,
                  bad=lambda p: 0.2 if p.d < 0.1199 else 0.0)
    r = Run(world).run(1500)
    assert "localization poor" in _texts(r)
    ds = np.array(r.values("d"))
    assert r.params.d == pytest.approx(0.120)
    assert np.count_nonzero(np.diff((ds < 0.1199).astype(int)) == 1) <= 4  # rare visits


def test_no_oscillation_on_a_peaked_world():
    """Progress peaks at θ_ar = 120° (noise on top): Auto gets there and stays."""
    world = World(speed=lambda p: max(0.4 * MM, 1.5 * MM - 0.6 * MM * ((p.theta_ar - 120 * DEG)
                                                                      / (30 * DEG)) ** 2),
                  noise=0.5 * MM)
    r = Run(world).run(2400)
    assert abs(r.params.theta_ar - 120 * DEG) <= 15 * DEG + 1e-9
    first = sum(r.changes(n, 0, 1200) for n in TUNED)
    last = sum(r.changes(n, 1200, 2400) for n in TUNED)
    assert last < first  # probing dies down (the back-off doubles, up to 640 s)
    # each of the 8 directions probes about twice in 1200 s once its back-off has grown
    # (probe + undo: 2 changes each)
    assert last <= 8 * 2 * 2 + 4
    kept = [(t, e) for t, e in r.events if " kept" in e and t >= 1200]
    assert len(kept) <= 2  # no walking back and forth between kept settings
    # between probes θ_ar is at the peak
    settled = [p.theta_ar for t, p in r.history if t >= 1200 and r.ap.phase != "probe"]
    assert all(abs(x - 120 * DEG) <= 15 * DEG + 1e-9 for x in settled)


def test_frozen_parameters_stay_as_set():
    ap = Autopilot(RANGES)
    events = ap.command({"freeze": ["theta_ar", "d"]}, "Console 1", PAPER)
    assert events == ["θ_ar frozen at 90° by Console 1", "d frozen at 150 mm by Console 1"]
    r = Run(World(speed=lambda p: 0.0), ap=ap).run(400)
    assert set(r.values("theta_ar")) == {PAPER.theta_ar}
    assert set(r.values("d")) == {PAPER.d}
    assert "recovery 1/5 skipped: θ_ar frozen" in _texts(r)
    assert r.pause is not None  # the rest of the ladder ran, then it asked


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frozen=st.sets(st.sampled_from(TUNED)),
       gains=st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4),
       seed=st.integers(0, 1000))
def test_frozen_parameters_stay_frozen_in_any_world(frozen, gains, seed):
    ap = Autopilot(RANGES)
    ap.command({"freeze": sorted(frozen)}, "op", PAPER)

    def speed(p):
        x = sum(g * (getattr(p, n) - getattr(PAPER, n)) / OPERATOR_LIMIT_BY_FIELD[n].hi_si
                for g, n in zip(gains, TUNED, strict=True))
        return max(0.0, 0.5 * MM * (1.0 + x))

    r = Run(World(speed=speed, seed=seed), ap=ap, dt=0.1).run(300)
    for name in frozen:
        assert set(r.values(name)) == {getattr(PAPER, name)}


def _range_strategy(name):
    lo, hi = RANGES[name]
    lim = OPERATOR_LIMIT_BY_FIELD[name]
    q = lim.step * lim.si_per_unit
    n = int(round((hi - lo) / q))
    return st.tuples(st.integers(0, n), st.integers(0, n)).map(
        lambda ab: (lo + min(ab) * q, lo + max(ab) * q))


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ranges=st.fixed_dictionaries({n: _range_strategy(n) for n in TUNED}),
       later=st.fixed_dictionaries({n: _range_strategy(n) for n in TUNED}),
       gains=st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4),
       slip_above=st.floats(100 * DEG, 800 * DEG), bad_below=st.floats(0.05, 0.2),
       stuck=st.booleans(), wind=st.sampled_from([0.0, 0.4, 3.0]),
       seed=st.integers(0, 1000))
def test_no_limit_is_ever_exceeded(ranges, later, gains, slip_above, bad_below, stuck, wind,
                                   seed):
    """… over worlds (progress, slips, localization, a winding or a tumble when the magnet
    is close) and operator ranges, given at the start and narrowed or moved mid-run."""
    ap = Autopilot(RANGES)
    ap.command({"ranges": {k: list(v) for k, v in ranges.items()}}, "op", PAPER)

    def speed(p):
        if stuck:
            return 0.0
        x = sum(g * (getattr(p, n) - getattr(PAPER, n)) / OPERATOR_LIMIT_BY_FIELD[n].hi_si
                for g, n in zip(gains, TUNED, strict=True))
        return max(0.0, 0.8 * MM * (1.0 + x))

    world = World(speed=speed, slips=lambda p: 3.0 if p.speed > slip_above else 0.0,
                  bad=lambda p: 0.3 if p.d < bad_below else 0.0,
                  drift=lambda p: wind if p.d < 0.125 else 0.0, seed=seed)
    r = Run(world, ap=ap, dt=0.1).run(250)
    if r.pause is not None:  # the operator resumes whatever Auto asked
        r.pause = None
        ap.begin(r.t)
    t_later = r.t
    ap.command({"ranges": {k: list(v) for k, v in later.items()}}, "op", r.params)
    r.run(250)
    for t, p in r.history[1:]:
        validate_params(p, CFG)  # the operator limits and the controller's
        for name in TUNED:
            lo, hi = (ranges if t <= t_later else later)[name]
            if t > t_later and not lo - 1e-9 <= getattr(p, name) <= hi + 1e-9:
                # just narrowed: moved into the new range at the next tick, never after
                assert t <= t_later + 0.1 + 1e-9, (t, name, getattr(p, name))
                continue
            assert lo - 1e-9 <= getattr(p, name) <= hi + 1e-9, (t, name, getattr(p, name))
    assert max(abs(x) for x in r.rolls) <= 3.0


def test_the_envelope_refuses_a_pose_below_the_minimum_height():
    def feasible(changes):
        d = changes.get("d")
        return "magnet below its minimum height" if d is not None and d < 0.1299 else None

    r = Run(World(speed=lambda p: 1.0 * MM * (0.15 / p.d) ** 4), feasible=feasible).run(900)
    assert min(r.values("d")) >= 0.13 - 1e-9
    assert r.params.d == pytest.approx(0.13)


def test_command_checks_names_and_ranges():
    ap = Autopilot(RANGES)
    with pytest.raises(ValueError, match="unknown key"):
        ap.check_command({"frobnicate": 1})
    with pytest.raises(ValueError, match="freeze"):
        ap.check_command({"freeze": ["beta"]})
    with pytest.raises(ValueError, match="d needs"):
        ap.check_command({"ranges": {"d": [0.05, 0.12]}})
    with pytest.raises(ValueError, match="d needs"):
        ap.check_command({"ranges": {"d": [0.14, 0.12]}})
    with pytest.raises(ValueError, match="a dict"):
        ap.check_command({"ranges": [["d", 0.1, 0.2]]})
    with pytest.raises(ValueError, match="must be > 0"):
        AutopilotConfig(window_s=0.0).validated()


def test_moment_lag_agrees_with_the_dipole_field():
    rng = np.random.default_rng(3)
    for _ in range(50):
        p_a, p_c = rng.normal(size=3) * 0.1 + [0, 0, 0.2], rng.normal(size=3) * 0.03
        m_a = rng.normal(size=3) * 60.0
        h = rng.normal(size=3)
        h /= np.linalg.norm(h)
        m_c = rng.normal(size=3)
        b = magnetics.dipole_field(p_c, p_a, m_a)
        bp, mp = b - (b @ h) * h, m_c - (m_c @ h) * h
        want = math.atan2(float(h @ np.cross(mp, bp)), float(mp @ bp))
        assert moment_lag(p_c, m_c, h, p_a, m_a) == pytest.approx(want, abs=1e-9)
    # the moment along the heading has no roll angle
    assert moment_lag(np.zeros(3), [1.0, 0, 0], [1.0, 0, 0], [0, 0, 0.15], [0, 0, 60.0]) is None


# ------------------------------------------------------------------ in the controller


def _controller(params=None):
    """The controller's doubles (helpers_controller), the scripted capsule's moment
    following the actuator's field (its in-plane direction, eq. 6): a capsule that rolls
    with the field."""
    c, arm, motor, array, loc = make(params=params or OperatorParams(mode=Mode.AUTO))
    plain = loc.update

    def update(frame, actuator_position=None, actuator_moment=None):
        est = plain(frame, actuator_position, actuator_moment)
        b = magnetics.dipole_field(est.position, actuator_position, actuator_moment)
        a = np.asarray(est.axis, float)
        m = b - (b @ a) * a
        return replace(est, moment_dir=m / np.linalg.norm(m))

    loc.update = update
    return c, arm, motor, array, loc


def test_auto_runs_the_rrma_schedule_and_reports_in_the_snapshot():
    c, arm, motor, _array, loc = _controller()
    snap = start_propelling(c)
    snap = run(c, 300)
    assert snap.state == ControllerState.PROPELLING and snap.params.mode == Mode.AUTO
    assert snap.autopilot is not None and snap.autopilot.phase in ("climb", "probe",
                                                                    "recover")
    assert c._drive.schedule.params.mode == Mode.RRMA
    th = np.degrees(np.unwrap(np.radians(motor.positions[-200:])))
    assert th.max() - th.min() == pytest.approx(180.0, abs=8.0)  # ±θ_ar = ±90°


def test_stuck_in_the_controller_pauses_with_auto_s_reason_not_the_stuck_rule():
    c, arm, motor, _array, loc = _controller()
    start_propelling(c)
    events, warnings = [], []
    c.subscribe(lambda s: (events.extend(s.autopilot_events), warnings.extend(s.warnings)))
    snap = run(c, 12000)  # the scripted capsule never moves
    assert snap.state == ControllerState.PAUSED
    assert snap.reason.startswith("stuck: Auto's recovery")
    assert any(e.startswith("θ_ar 90° → 108°") for e in events)
    recorded = [d["text"] for k, d in c.pop_events() if k == "autopilot"]
    assert recorded == events  # every decision is an event of the controller, with its reason
    assert "Auto: " + events[0] in warnings  # and shown (the console notifies warnings)
    # … and kept in the snapshot's log for a display that samples only some ticks: the
    # latest ones, in order, each at the controller time it was decided
    log = snap.autopilot.log
    assert [e.text for e in log] == events[-len(log):] and len(log) == 8
    times = [e.t for e in log]
    assert times == sorted(times) and times[-1] <= snap.t
    assert snap.autopilot.events == len(events)


@pytest.mark.parametrize("kind", [CommandKind.STOP, CommandKind.ESTOP])
def test_stop_and_estop_preempt_auto_within_one_tick(kind):
    c, arm, motor, _array, loc = _controller()
    start_propelling(c)
    run(c, 1500)  # into the ladder: a change or a turn is due any tick
    stops = motor.stops
    n = len(motor.positions)
    c.submit(Command(kind, client="test"))
    snap = c.tick()
    assert snap.state == (ControllerState.IDLE if kind == CommandKind.STOP
                          else ControllerState.ESTOP)
    assert motor.stops > stops and len(motor.positions) == n
    params = snap.params
    run(c, 300)
    assert len(motor.positions) == n and c.params == params  # Auto changes nothing now


def test_freeze_by_command_through_the_controller():
    c, *_ = _controller()
    with pytest.raises(ValueError, match="freeze"):
        c.submit(Command(CommandKind.AUTOPILOT, {"freeze": "theta_ar"}))
    c.submit(Command(CommandKind.AUTOPILOT, {"freeze": ["theta_ar", "d", "alpha", "speed"]},
                     client="Console 1"))
    start_propelling(c)
    snap = run(c, 6000)
    assert (snap.params.theta_ar, snap.params.d, snap.params.alpha, snap.params.speed) == (
        PAPER.theta_ar, PAPER.d, PAPER.alpha, PAPER.speed)
    assert snap.autopilot.frozen == ("alpha", "d", "speed", "theta_ar")


def test_leaving_auto_mid_turn_hands_over_without_a_jump():
    c, arm, motor, _array, loc = _controller()
    start_propelling(c)
    for _ in range(20000):
        c.tick()
        if c._auto.phase == "one-way turn":
            break
    assert c._auto.phase == "one-way turn"
    run(c, 30)
    c.submit(Command(CommandKind.SET_PARAMS, {"mode": "RRMA"}))
    before = motor.positions[-1]
    run(c, 200)
    steps = np.abs(np.diff([before, *motor.positions[-200:]]))
    assert steps.max() <= math.degrees(c.params.speed) * 0.01 * 1.01 + 1e-6
    assert c._drive.schedule.params.mode == Mode.RRMA and c._auto.phase == "off"


def test_auto_is_a_mode_everywhere():
    from bench.propulsion import parse_modes
    from console.panels import MODES

    assert "Auto" in MODES
    assert parse_modes("rrma,AUTO") == ["rrma", "auto"]
    assert Mode.parse("auto") is Mode.AUTO and Mode.parse(" Auto ") is Mode.AUTO


# ------------------------------------------------------------------ closed loop


def test_closed_loop_auto_makes_progress_on_the_simulated_colon():
    """colon155 (the loose-lumen tissue world) from the paper's point: Auto moves the
    capsule, decides with reasons, and stays within the limits."""
    from hardware.sim.trial import trial_system

    spec = {"seed": 0, "tube": "colon155", "params": {"mode": "AUTO"}}
    events: list[str] = []
    with trial_system(spec) as system:
        world, ctl = system.world, system.controller
        s0 = world.truth().s_m
        ctl.subscribe(lambda s: events.extend(s.autopilot_events))
        ctl.submit(Command(CommandKind.START, client="test"))
        snap = system.runner.run(duration=70.0)
        travelled = world.truth().s_m - s0
    assert snap.state == ControllerState.PROPELLING or world.truth().finished
    assert travelled >= 0.010, (travelled, events)
    assert events and all(":" in e for e in events)  # every change with its reason
    validate_params(snap.params, CFG)


def test_auto_s_state_and_events_are_recorded_with_the_snapshot():
    from core.recording.messages import snapshot_from_messages, snapshot_messages

    c, *_ = _controller()
    start_propelling(c)
    snaps = []
    c.subscribe(lambda s: snaps.append(s) if s.autopilot_events else None)
    run(c, 1500)
    snap = snaps[0]
    back = snapshot_from_messages(dict(snapshot_messages(snap)))
    assert back.autopilot_events == snap.autopilot_events
    assert_autopilot_equal(snap.autopilot, back.autopilot)  # (SI again within an ulp)
    assert back.params.mode == Mode.AUTO


def test_a_winding_the_turn_back_cannot_undo_pauses_and_asks_within_two_budgets():
    """The capsule is wound by something the actuator's rotation does not undo (dragged
    and tumbling, the long intestine's seed 1): whatever the alarm (3 turns), Auto pauses
    and asks the operator once |net roll| passes 2 × its twist budget (1 turn)."""
    for sign in (1.0, -1.0):
        world = World(drift=lambda p, s=sign: 0.2 * s, coupling=0.0)
        r = Run(world).run(300)
        assert r.pause is not None and "twist budget" in r.pause, (sign, r.pause)
        assert "operator needed" in r.pause
        assert 1.0 < max(abs(x) for x in r.rolls) <= 1.0 + 0.05
        assert r.ap.asks == 1
        assert "turning back" in _texts(r)  # the turn back was tried first (at 0.75 turn)


def test_auto_widens_theta_ar_at_most_to_the_twist_budgets_share():
    """The reciprocation alone swings a gripped wall by ±θ_ar: Auto's θ_ar stops at
    0.6 × the 180° budget (108°) even where wider would be faster, unless the operator's
    own Auto range for θ_ar lies above it."""
    world = World(speed=lambda p: 0.5 * MM * (p.theta_ar / (90 * DEG)) ** 4)
    r = Run(world).run(300)
    assert max(r.values("theta_ar")) == pytest.approx(108 * DEG)
    ap = Autopilot(RANGES)
    ap.command({"ranges": {"theta_ar": [150 * DEG, 170 * DEG]}}, "op", PAPER)
    assert ap.range("theta_ar", 0.0) == pytest.approx((150 * DEG, 150 * DEG))


def test_the_one_way_turn_stops_in_time_within_the_twist_budget():
    """The turn brakes at the motor's acceleration limit: the braking distance (18° from
    360°/s at 3600°/s²) counts, so the roll it leaves is within the 0.5-turn budget (it
    was 0.54 turn, 194°, before: the long intestine's seed 0). θ_ar frozen at 10° so the
    turn starts from a roll near 0 and needs (nearly) the whole budget."""
    lo = OPERATOR_LIMIT_BY_FIELD["theta_ar"].lo_si
    params = replace(PAPER, theta_ar=max(lo, 10 * DEG))
    ap = Autopilot(RANGES)
    ap.command({"freeze": ["theta_ar"]}, "op", params)
    r = Run(World(speed=lambda p: 0.0), params=params, ap=ap, dt=CFG.period).run(300)
    assert "one-way turn done" in _texts(r)
    assert 0.4 <= max(abs(x) for x in r.rolls) <= ap.config.twist_budget_turns


def _tumbling(p: OperatorParams) -> float:
    """Stuck; at d ≤ 100 mm with α ≥ 20° (the recovery's closest, most tilted pose) the
    capsule winds 0.4 turn/s beyond the field's rotation (the long intestine's seed 1:
    freed and tumbling under the magnet, its roll no longer followed θ_ax)."""
    return 0.4 if p.d <= 0.1005 and p.alpha >= 19.9 * DEG else 0.0


def test_a_winding_under_the_recovery_s_pose_undoes_the_recovery_latest_first():
    r = Run(World(speed=lambda p: 0.0, drift=_tumbling)).run(200)
    text = _texts(r)
    undone = [e.split(":")[0] for _, e in r.events if "undone" in e]
    assert undone == ["α 20° → 10°", "d 100 mm → 130 mm", "d 130 mm → 150 mm"], text
    i = next(i for i, (_, e) in enumerate(r.events) if "undone" in e)
    assert "recovery step 4/5 undone; no more than 10° for 60 s" in r.events[i][1]
    assert "turning back" in r.events[i + 3][1] and r.events[i + 3][0] == r.events[i][0]
    assert r.ap.status().relaxed == 3
    # held: no recovery brings the magnet closer again while the floors hold
    t_undo = r.events[i][0]
    assert min(r.values("d", since=t_undo)) >= 0.150 - 1e-9
    assert max(abs(x) for x in r.rolls) <= 0.75 + 0.1  # (+ the reversal and braking)


def test_turning_back_again_and_again_pauses_and_asks():
    """Something winds the capsule faster than the reciprocation unwinds it (+0.5 turn/s:
    the turn back at 1 turn/s brings it back, then it winds again): the third turn back
    within 60 s pauses and asks the operator instead."""
    r = Run(World(drift=lambda p: 0.5)).run(120)
    assert r.pause is not None and "3 times in 60 s: turning back does not hold" in r.pause
    assert "operator needed" in r.pause
    assert sum("turning back to" in e for _, e in r.events) == 2
    assert r.ap.asks == 1 and max(abs(x) for x in r.rolls) <= 0.75 + 0.15


def test_a_roll_that_outruns_the_field_pauses_and_asks_within_a_fraction_of_a_second():
    """The capsule's roll jumps ahead of the field (3 turns/s against the field's 1 turn/s
    at 360°/s: a tumble, seen as a 1-turn jump in 0.2 s on the long intestine's seed 1):
    its roll count is no longer sure. Auto pauses and asks within the 0.2-s window, having
    undone the recovery's closer d and larger α. The reciprocation's own swing (1× the
    field) never trips it."""
    spin = [0.0]
    r = Run(World(speed=lambda p: 0.0, drift=lambda p: spin[0]), dt=CFG.period)
    r.run(150)  # stuck: the ladder has brought the magnet closer and tilted it
    assert r.pause is not None and r.pause.startswith("stuck")  # (the ladder asked first)
    assert "outran" not in _texts(r) and "ran at" not in _texts(r)
    r.pause = None
    r.ap.begin(r.t)  # the operator resumes
    closer = r.params
    assert closer.d < 0.150 and closer.alpha > 10 * DEG
    r.run(3)
    spin[0] = 3.0
    t0 = r.t
    r.run(2)
    assert r.pause is not None and "× the field's 1.0 turns/s" in r.pause, r.pause
    assert "operator needed" in r.pause
    assert r.t - t0 <= r.ap.config.outrun_window_s + 3 * r.dt
    assert r.params.d == pytest.approx(0.150) and r.params.alpha == pytest.approx(10 * DEG)


def test_stuck_under_the_force_limit_asks_before_pushing_harder():
    """A feasibility that refuses d closer than 130 mm by the force limit (its words, as
    core.controller.pose.force_beyond_limit says it): Auto takes the larger θ_ar and d
    → 130 mm, then at the step to 100 mm it does not skip to α and a turn: it pauses and
    asks the operator, naming the force (issue 26: it escalated to 300 mN unasked)."""
    from core.controller.pose import FORCE_LIMIT_WORDS

    def feasible(changes):
        d = changes.get("d")
        if d is not None and d < 0.13 - 1e-9:
            return f"the force on the capsule would peak at 330 mN, {FORCE_LIMIT_WORDS} of 150 mN"
        return None

    r = Run(World(speed=lambda p: 0.0), feasible=feasible).run(400)
    assert r.pause is not None and "force limit" in r.pause and "obstruction" in r.pause
    assert min(r.values("d")) == pytest.approx(0.13)  # never closer
    assert max(r.values("alpha")) == pytest.approx(PAPER.alpha)  # nor tilted more
    assert "one-way turn of" not in _texts(r) and r.ap.asks == 1


def test_a_probe_the_force_limit_refuses_is_said_once_not_skipped_silently():
    """Climbing at a steady speed, the probes of d closer are refused by the force limit
    (its words): the log says so once per refused probe direction — not at every window,
    and not never (issue 26: they were skipped without a word) — and d never goes closer."""
    from core.controller.pose import FORCE_LIMIT_WORDS

    def feasible(changes):
        d = changes.get("d")
        if d is not None and d < 0.15 - 1e-9:
            return f"the force on the capsule would peak at 200 mN, {FORCE_LIMIT_WORDS} of 150 mN"
        return None

    r = Run(World(speed=lambda p: 0.002), feasible=feasible).run(600)
    said = [t for t in _texts(r).splitlines() if "not tried" in t and FORCE_LIMIT_WORDS in t]
    assert len(said) == 1, said
    assert said[0].startswith("d down not tried")
    assert min(r.values("d")) == pytest.approx(0.15)
