"""A frame is fitted with the actuator as it was when the field was sampled.

The ring of actuator states (interpolation, clamping, order), the controller's pairing
of a late frame (``MagFrame.t_host``) with the state of that moment, the serial reader's
mapping of the board clock onto the host's, and the whole chain on the simulated world
behind a pty (the actuator moment the localizer gets against the world's own).
"""

from __future__ import annotations

import bisect
import math
import threading
import time

import numpy as np
import pytest
from helpers_controller import PERIOD, make, run, start_propelling

from core import actuation
from core.controller.actuator_history import ActuatorHistory
from core.types import MagFrame


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------- the ring of states
def test_history_interpolates_a_linear_motion_exactly():
    h = ActuatorHistory(size=8)
    for k in range(6):
        h.record(1.0 + 0.01 * k, 0.1 * k, [0.001 * k, 0.0, 0.15], [1.0, 0.0, 0.0])
    for t in (1.0, 1.013, 1.0255, 1.049):
        theta, p, axis = h.at(t)
        k = (t - 1.0) / 0.01
        assert theta == pytest.approx(0.1 * k, abs=1e-12)
        assert p == pytest.approx([0.001 * k, 0.0, 0.15], abs=1e-12)
        assert axis == pytest.approx([1.0, 0.0, 0.0])
    assert h.outside == 0 and h.ahead == 0


def test_history_axis_is_a_unit_vector_between_two_axes():
    h = ActuatorHistory()
    h.record(0.0, 0.0, [0, 0, 0.15], [1.0, 0.0, 0.0])
    h.record(0.01, 0.0, [0, 0, 0.15], [0.0, 1.0, 0.0])
    _, _, axis = h.at(0.005)
    assert np.linalg.norm(axis) == pytest.approx(1.0)
    assert axis == pytest.approx(_unit([1, 1, 0]))


def test_history_clamps_outside_its_span_and_counts_it():
    h = ActuatorHistory(size=4)
    for k in range(10):  # the ring keeps the last 4: t = 0.06 … 0.09
        h.record(0.01 * k, float(k), [0, 0, 0.15], [0, 0, 1.0])
    assert len(h) == 4
    assert h.at(0.0)[0] == 6.0 and h.outside == 1  # older than the oldest kept
    assert h.at(1.0)[0] == 9.0 and h.ahead == 1  # newer than the newest
    assert h.at(0.09)[0] == 9.0 and h.ahead == 1  # exactly the newest: not "ahead"
    assert h.at(0.075)[0] == pytest.approx(7.5)


def test_history_refuses_time_going_back_and_an_empty_lookup():
    h = ActuatorHistory()
    with pytest.raises(LookupError):
        h.at(0.0)
    h.record(1.0, 0.0, [0, 0, 0.15], [0, 0, 1.0])
    with pytest.raises(ValueError, match="older than the last"):
        h.record(0.5, 0.0, [0, 0, 0.15], [0, 0, 1.0])
    with pytest.raises(ValueError, match="size"):
        ActuatorHistory(size=1)


# ------------------------------------------------------------- the controller's pairing
class _FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        self.t += 1e-4  # each reading of the clock takes 0.1 ms
        return self.t


def _expected_moment(c, deg, axis):
    taz, tay = actuation.direction_angles(axis)
    return c.config.m_actuator * actuation.actuator_moment_dir(math.radians(deg), taz, tay)


def test_a_late_frame_is_fitted_with_the_motor_angle_of_its_sampling():
    c, arm, motor, array, loc = make()
    clock = c.host_clock = _FakeClock()
    start_propelling(c)
    run(c, 5)
    # the ticks' states: (host time of the motor exchange, motor angle) from the ring
    h = c._track.actuator.history
    newest = (h._n - 1) % h._size
    t1, th1, ax1 = h._t[newest], h._theta[newest], h._axis[newest].copy()
    t0, th0, ax0 = h._t[newest - 1], h._theta[newest - 1], h._axis[newest - 1].copy()
    assert th1 != th0  # RRMA turns the magnet every tick
    t_mid = 0.5 * (t0 + t1)
    frame = MagFrame(array.seq + 1, (array.seq + 1) * PERIOD, np.zeros((4, 3)),
                     np.ones(4, bool), t_host=t_mid)
    array.seq += 1
    c.tick(frame)
    _, p_a, m_a = loc.calls[-1]
    expect = _expected_moment(c, math.degrees(0.5 * (th0 + th1)), _unit(ax0 + ax1))
    assert m_a == pytest.approx(expect, abs=1e-12)
    # the same frame without t_host would get this tick's angle, which differs
    newest = (h._n - 1) % h._size
    now = _expected_moment(c, math.degrees(h._theta[newest]), h._axis[newest])
    assert not np.allclose(m_a, now, atol=1e-3)
    assert c.frame_lag_s == pytest.approx(clock.t - t_mid, abs=2e-4)


def test_a_frame_read_at_once_is_fitted_with_this_ticks_state():
    c, arm, motor, array, loc = make()
    start_propelling(c)
    run(c, 5)
    _, p_a, m_a = loc.calls[-1]
    h = c._track.actuator.history  # this tick's state, as it was recorded before the fit
    newest = (h._n - 1) % h._size
    assert np.allclose(p_a, h._p[newest])
    assert math.degrees(h._theta[newest]) == pytest.approx(motor.deg)
    assert m_a == pytest.approx(_expected_moment(c, motor.deg, h._axis[newest]), abs=1e-12)
    assert c.frame_lag_s == 0.0


# ------------------------------------------------------------ the serial reader's clock
def test_serial_frames_carry_a_host_time_between_sampling_and_arrival():
    from hardware.array_link import SerialMagnetometerArray, SimulatedBoard, loopback_pair

    n = 4
    sampled: list[float] = []

    def source():
        sampled.append(time.monotonic())
        return np.full((n, 3), 1e-5), np.ones(n, bool)

    reader, writer = loopback_pair()
    board = SimulatedBoard(source, writer, period=0.01, n_sensors=n)
    arr = SerialMagnetometerArray(reader, sensor_positions=np.zeros((n, 3)), period=0.01)
    board.start()
    try:
        frames, arrivals = [], []
        while len(frames) < 40:
            f = arr.read_frame(timeout=5.0)
            arrivals.append(time.monotonic())
            frames.append(f)
    finally:
        board.stop()
        arr.close()
        writer.close()
    t0 = board.t0
    for f, arrived in zip(frames, arrivals, strict=True):
        assert f.t_host is not None
        true_sample = t0 + f.t  # the board stamps clock() − t0 (s, µs resolution)
        # the minimum filter's offset is the least-held frame's delay (≥ 0): never
        # before the sampling, never after this frame reached the consumer
        assert true_sample - 1e-6 <= f.t_host <= arrived


# ------------------------------------------- the whole chain: simulated world behind a pty
@pytest.mark.timing
def test_the_closed_loop_behind_a_pty_fits_the_actuator_of_the_frames_moment(tmp_path):
    """The world sampled once per step and sent over a pty, read by the real serial
    driver, while RRMA turns the magnet: a frame read a tick late is fitted with the
    moment of its sampling, not the reading tick's, which has turned on by a step (3.6°);
    in every regime the fitted moment stays within 2° (median) of the world's."""
    from core.control_types import Command, CommandKind
    from hardware.config import load_config
    from hardware.system import build_system

    p = tmp_path / "pty.toml"
    p.write_text('[sim]\ntube = "colon155"\nseed = 0\narray_link = "pty"\n')
    system = build_system(load_config(p))
    ctl, world, runner = system.controller, system.world, system.runner
    steps_t: list[float] = []
    steps_m: list[np.ndarray] = []
    lock = threading.Lock()

    def on_step(t):  # in the stepping thread, as the board samples the field
        with lock:
            steps_t.append(time.monotonic())
            steps_m.append(world.actuator_moment_vector().copy())

    errors: list[float] = []
    tick_errors: list[float] = []
    lags: list[float] = []

    def angle(a, b):
        c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
        return math.degrees(math.acos(min(1.0, max(-1.0, c))))
    enough = threading.Event()

    def on_frame(frame, p_a, m_a):
        if ctl.state.name != "PROPELLING" or frame.t_host is None:
            return
        with lock:
            i = bisect.bisect_right(steps_t, frame.t_host) - 1
            m_true = steps_m[i] if i >= 0 else None
        if m_true is None:
            return
        errors.append(angle(m_true, m_a))
        tick_errors.append(angle(m_true, ctl.moment_at_read()))  # this tick's own state
        lags.append(ctl.frame_lag_s)
        if len(errors) >= 300:
            enough.set()

    world.add_step_listener(on_step, first=True)  # (the truth before the board samples)
    ctl.subscribe_frames(on_frame)
    try:
        with runner:
            ctl.submit(Command(CommandKind.START))
            assert enough.wait(120.0), (f"{len(errors)} frames while propelling: "
                                        f"{ctl.state} {ctl.reason}")
    finally:
        system.close()
    e, u, lag = np.asarray(errors), np.asarray(tick_errors), np.asarray(lags)
    late = lag > 0.5 * PERIOD  # sampled a step or more before the tick that read it
    report = (f"aligned {np.percentile(e, [50, 90, 99])}°, tick's state "
              f"{np.percentile(u, [50, 90, 99])}°, {int(late.sum())} late frames")
    # two regimes, decided by the scheduler: every frame read a tick late (the tick's
    # state is one step, 3.6°, on), or every frame read in the tick of its step (then the
    # tick's state is the frame's, and the aligned one carries the simulated world's
    # small bias: its state changes at the step, the tick stamps it a little later)
    if late.sum() >= 10:
        # on the late frames the tick's state has turned on; the aligned one has not
        assert float(e[late].mean()) < 0.5 * float(u[late].mean()), report
    assert float(np.median(e)) < 2.0, report
    assert max(lags) > 0, report  # never ahead of the read: the frames came over a link
