"""The global search off the tick (core.localization.search): the inline worker delivers
exactly ``latency_frames`` later; the process worker delivers the very same solution on
the same frame when it is on time, never blocks the frame that polls it, drops a cancelled
search, reports a search that raised, and searches inline once its process has ended; the
localizer reports the capsule lost while a search is pending and tracks it after; a live
system searches in a process, a simulated-time one inline with the same delay."""

from __future__ import annotations

import logging
import os
import signal

import numpy as np
import pytest
from conftest import wait_for

from core.localization import Localizer
from core.localization.model import Problem
from core.localization.search import InlineSearch, ProcessSearch, global_search
from core.magnetics import dipole_field_at
from core.types import MagFrame


def _sensors() -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(8) * 0.06, np.arange(10) * 0.06, indexing="ij")
    return np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])


S = _sensors()
P_TRUE = np.array([0.21, 0.27, 0.10])
M0 = 0.2
M_TRUE = M0 * np.array([0.0, 0.6, 0.8])


def _problem(p=P_TRUE, m=M_TRUE, noise=0.0, seed=0) -> Problem:
    rng = np.random.default_rng(seed)
    b = dipole_field_at(S - p, m) + noise * rng.standard_normal(S.shape)
    return Problem(s=S, b=b, sigma=np.full(len(S), 1e-6), m0=M0, moment="free")


GRID = np.stack(np.meshgrid(np.linspace(-0.05, 0.47, 14), np.linspace(-0.05, 0.59, 16),
                            np.linspace(0.03, 0.2, 6), indexing="ij"), -1).reshape(-1, 3)


def test_global_search_finds_a_noiseless_dipole():
    sol = global_search(_problem(), GRID)
    assert sol is not None
    np.testing.assert_allclose(sol.p, P_TRUE, atol=1e-6)
    np.testing.assert_allclose(sol.m, M_TRUE, rtol=1e-5, atol=1e-7)


def test_inline_search_delivers_exactly_latency_frames_later():
    w = InlineSearch(3)
    assert not w.pending and w.poll(0) is None
    assert w.submit(10, _problem(), GRID)
    assert w.pending and not w.submit(11, _problem(), GRID)  # one at a time
    assert [w.poll(f) for f in (10, 11, 12)] == [None, None, None]
    found = w.poll(13)
    assert found is not None and found.waited_frames == 3 and found.compute_ms > 0
    np.testing.assert_allclose(found.solution.p, P_TRUE, atol=1e-6)
    assert not w.pending and w.poll(14) is None
    st = w.stats()
    assert st["jobs"] == 1 and st["late"] == 0 and st["where"] == "inline"
    w.submit(20, _problem(), GRID)
    w.cancel()
    assert not w.pending and w.poll(30) is None


@pytest.mark.parametrize("bad", [-1, 1.5, "2", None])
def test_latency_must_be_a_whole_number_of_frames(bad):
    with pytest.raises(ValueError, match="latency_frames"):
        InlineSearch(bad)


@pytest.fixture
def worker():
    w = ProcessSearch(4)
    yield w
    w.close()
    assert not w._proc.is_alive()


def _answered(w: ProcessSearch) -> bool:
    return w.answered


def test_the_process_worker_gives_the_inline_solution_on_the_same_frame(worker):
    pr = _problem(noise=1e-6, seed=3)
    inline = InlineSearch(4)
    inline.submit(7, pr, GRID)
    assert worker.submit(7, pr, GRID)
    assert worker.poll(7) is None  # (returns at once: nothing is due)
    wait_for(lambda: _answered(worker), 60, "the worker's answer")
    assert worker.poll(10) is None  # answered, not due yet
    a, b = inline.poll(11), worker.poll(11)
    assert a is not None and b is not None and b.waited_frames == a.waited_frames == 4
    for name in ("p", "m", "lin"):
        np.testing.assert_array_equal(getattr(a.solution, name), getattr(b.solution, name))
    assert a.solution.cost == b.solution.cost
    # the next search sends no grid again and still finds the capsule
    assert worker.submit(20, _problem(), GRID)
    wait_for(lambda: _answered(worker), 60, "the second answer")
    found = worker.poll(24)
    np.testing.assert_allclose(found.solution.p, P_TRUE, atol=1e-6)
    st = worker.stats()
    assert st["jobs"] == 2 and st["late"] == 0 and st["error"] is None


def test_a_late_answer_is_delivered_when_it_comes_and_counted(worker):
    assert worker.submit(0, _problem(), GRID)
    wait_for(lambda: _answered(worker), 60, "the worker's answer")
    found = worker.poll(9)  # due at 4; the tick looked again only at 9: there, not late
    assert found is not None and found.waited_frames == 9
    assert worker.stats()["late"] == 0
    big = np.stack(np.meshgrid(*(np.linspace(-0.3, 0.7, 60),) * 2, np.linspace(0.03, 0.3, 40),
                               indexing="ij"), -1).reshape(-1, 3)  # (a slow search)
    assert worker.submit(10, _problem(), big)
    assert worker.poll(14) is None or worker.stats()["late"] == 0  # due, maybe not done
    wait_for(lambda: worker.poll(15) is not None, 120, "the slow search")
    late = worker.stats()["late"]
    assert late in (0, 1) and worker.stats()["jobs"] == 2


def test_the_worker_runs_at_normal_priority_under_a_real_time_loop():
    """Spawned from a SCHED_FIFO thread (the loop process), the worker does not keep it."""
    import threading

    if not hasattr(os, "sched_setscheduler"):
        pytest.skip("not Linux")
    got: dict = {}

    def spawn():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
        except OSError as e:
            got["skip"] = str(e)
            return
        w = ProcessSearch(0)
        got["policy"] = os.sched_getscheduler(w.pid)
        w.close()

    t = threading.Thread(target=spawn)
    t.start()
    t.join(120)
    if "skip" in got:
        pytest.skip(f"SCHED_FIFO not permitted here: {got['skip']}")
    assert got["policy"] == os.SCHED_OTHER


def test_a_cancelled_search_is_dropped_and_the_next_one_waits_for_the_worker(worker):
    assert worker.submit(0, _problem(), GRID)
    worker.cancel()
    assert not worker.pending
    # the worker may still be busy with the cancelled search: a new one starts after it
    wait_for(lambda: worker.submit(1, _problem(p=P_TRUE + [0.03, 0, 0]), GRID), 60,
             "the worker free again")
    wait_for(lambda: _answered(worker), 60, "the answer")
    found = worker.poll(5)
    np.testing.assert_allclose(found.solution.p, P_TRUE + [0.03, 0, 0], atol=1e-6)


def test_a_search_that_raises_is_reported_and_delivers_nothing(worker, caplog):
    bad = Problem(s=S, b=np.zeros((3, 3)), sigma=np.ones(len(S)), m0=M0)  # b of 3 sensors
    assert worker.submit(0, bad, GRID)
    with caplog.at_level(logging.ERROR, logger="core.localization.offload"):
        wait_for(lambda: _answered(worker), 60, "the worker's answer")
    found = worker.poll(4)
    assert found is not None and found.solution is None
    assert "raised" in worker.stats()["error"]
    assert any("Traceback" in r.getMessage() for r in caplog.records)


def test_a_dead_worker_is_reported_and_searches_go_on_in_the_tick(worker, caplog):
    os.kill(worker.pid, signal.SIGKILL)  # our own child, by its PID
    worker._proc.join(30)
    with caplog.at_level(logging.ERROR, logger="core.localization.offload"):
        worker.submit(0, _problem(), GRID)
        found = [worker.poll(f) for f in range(0, 5)]
    err = worker.stats()["error"]
    assert err and f"pid {worker.pid}" in err and "in the control tick" in err
    assert any("capsule search worker" in r.getMessage() for r in caplog.records)
    got = [f for f in found if f is not None]
    assert len(got) == 1 and got[0].waited_frames == 4
    np.testing.assert_allclose(got[0].solution.p, P_TRUE, atol=1e-6)


def _frames(n: int):
    for k in range(n):
        p = P_TRUE + [0.0005 * k, 0.0, 0.0]
        b = dipole_field_at(S - p, M_TRUE)
        yield MagFrame(seq=k, t=0.01 * k, readings=b, valid=np.ones(len(S), bool))


def _localizer(search) -> Localizer:
    return Localizer(S, capsule_moment=M0, self_calibrate=False, background=np.zeros_like(S),
                     search=search)


def test_the_localizer_is_lost_while_searching_then_tracks():
    loc = _localizer(InlineSearch(3))
    est = [loc.update(f) for f in _frames(8)]
    assert [e.ok for e in est[:3]] == [False] * 3
    assert all(e.info["reason"] == "searching" for e in est[:3])
    assert est[3].ok and est[3].info["reinit"] and est[3].info["search_waited_frames"] == 3
    assert all(e.ok and not e.info["reinit"] for e in est[4:])
    np.testing.assert_allclose(est[-1].info["fit_position"], P_TRUE + [0.0035, 0, 0],
                               atol=1e-5)
    loc.update(MagFrame(seq=99, t=1.0, readings=np.zeros_like(S), valid=np.ones(len(S), bool)))
    loc.reset()
    assert not loc.search.pending


def test_a_localizer_on_the_process_worker_gives_the_inline_estimates():
    inline = _localizer(InlineSearch(3))
    ref = [inline.update(f) for f in _frames(6)]
    w = ProcessSearch(3)
    try:
        loc = _localizer(w)
        got = []
        for f in _frames(6):
            if w.pending and len(got) == 2:  # the due frame next: let the worker answer
                wait_for(lambda: _answered(w), 60, "the worker's answer")
            got.append(loc.update(f))
    finally:
        w.close()
    for a, b in zip(ref, got, strict=True):
        assert a.ok == b.ok
        np.testing.assert_array_equal(a.position, b.position)


def test_a_live_system_searches_in_a_process_a_simulated_one_inline():
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    cfg = SystemConfig(sim=SimConfig(tube="phantom"))
    from core.localization.offload import InlineWorker, ProcessWorker

    with build_system(cfg, runner="fast") as fast:
        s, w = fast.localizer.search, fast.localizer.self_calibration.solver
        assert isinstance(s, InlineSearch) and s.latency_frames == 25
        assert isinstance(w, InlineWorker) and w.latency_frames == 25
    live = build_system(cfg, runner="realtime")
    s, w = live.localizer.search, live.localizer.self_calibration.solver
    assert isinstance(s, ProcessSearch) and s.latency_frames == 25 and s.alive
    assert isinstance(w, ProcessWorker) and w.latency_frames == 25 and w.alive
    assert set(live.source.loop_stats()) >= {"search", "selfcal", "tick_ms_max"}
    live.close()
    assert not s.alive and not w.alive
    with pytest.raises(ValueError, match="offload_latency_s"):
        build_system(cfg, runner="fast", offload_latency_s=0.0)
