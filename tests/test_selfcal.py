"""Self-calibration of the gains in the session: the window's eliminated Gauss–Newton step
against a dense one built by finite differences; the gains converge to the simulated
array's true gains (the whole 3 × 3 with the calibration manoeuvre); nothing is learnt
without a turning field (DMA); persistence per array."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from core.layout import grid_positions
from core.localization import Localizer
from core.localization.selfcal import (
    SelfCalibration,
    _tangents,
    dipole_fields,
    selfcal_path,
    window_step,
)
from core.magnetics import dipole_field
from core.types import MagFrame
from hardware.sim.array import ArrayErrors
from hardware.sim.recording_npz import RunSpec, simulate_run


def _pred(s, tt, ba, u, mu, p0, v, gain, x, dev=None):
    """The readings the window's model predicts for parameters x = (δp₀, δv, δμ, per frame
    δ_t (2) and, with ``dev`` (T, 3) m given, δd_t (3)): the line plus dev + δd."""
    nt = len(tt)
    nf = 2 if dev is None else 5
    dp, dv, dmu = x[:3], x[3:6], x[6]
    own = x[7:7 + nf * nt].reshape(nt, nf)
    uu = u + (_tangents(u) @ own[:, :2, None])[..., 0]
    uu /= np.linalg.norm(uu, axis=1)[:, None]
    pos = (p0 + dp) + tt[:, None] * (v + dv)
    if dev is not None:
        pos = pos + dev + own[:, 2:5]
    b, _, _ = dipole_fields(s, pos, (mu + dmu) * uu)
    z = ba + b
    if gain.shape[2] == 4:
        z = np.concatenate([z, np.ones(z.shape[:2] + (1,))], axis=2)
    return np.einsum("nrl,tnl->tnr", gain, z), z


@pytest.mark.parametrize("k, path", [(3, False), (4, False), (3, True), (4, True)])
def test_window_step_matches_a_dense_gauss_newton(k, path):
    """Same linearization point, same priors: the eliminated step (δp₀, δv, δμ, δû, δG, and
    with ``path`` each frame's deviation off the line under its Gaussian prior) equals the
    dense normal equations' over every unknown (capsule part by central finite
    differences, the gains' exactly)."""
    rng = np.random.default_rng(4)
    s = grid_positions()[::4]  # 20 sensors
    n, nt = len(s), 6
    tt = np.linspace(-0.4, 0.0, nt)
    u = rng.standard_normal((nt, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    mu, p0, v = 0.93, np.array([0.01, 0.02, 0.08]), np.array([2e-3, 0.0, 0.0])
    ba = np.stack([dipole_field(s, [0.02 * t, 0.0, 0.25], [40.0, 30.0 * t, 50.0]) for t in tt])
    gain = np.zeros((n, 3, k))
    gain[:, :, :3] = np.eye(3) + 0.01 * rng.standard_normal((n, 3, 3))
    if k == 4:
        gain[:, :, 3] = 1e-6 * rng.standard_normal((n, 3))
    nf = 5 if path else 2
    dev = 1e-3 * rng.standard_normal((nt, 3)) if path else None
    rho = 1.0 / (1.5e-3) ** 2 if path else 0.0
    nc = 7 + nf * nt
    y = _pred(s, tt, ba, u, mu, p0, v, gain, np.zeros(nc), dev)[0] + 1e-6 * rng.standard_normal(
        (nt, n, 3))
    w = rng.uniform(0.5, 2.0, (nt, n)) * 1e12
    lam = np.broadcast_to(np.eye(k) * 1e4, (n, k, k)).copy()
    lmean = (np.eye(3, k)[None] + 0.002 * rng.standard_normal((n, 3, k))) @ lam
    dp, dv, dmu, du, dd, dg, _, _ = window_step(s, tt, y, ba, w, u, mu, p0, v, gain, lmean,
                                                lam, dev=dev, dev_prec=rho)

    base, z = _pred(s, tt, ba, u, mu, p0, v, gain, np.zeros(nc), dev)
    jc = np.empty((nt, n, 3, nc))
    h = np.full(nc, 1e-7)
    for j in range(nc):
        e = np.zeros(nc)
        e[j] = h[j]
        jc[..., j] = (_pred(s, tt, ba, u, mu, p0, v, gain, e, dev)[0]
                      - _pred(s, tt, ba, u, mu, p0, v, gain, -e, dev)[0]) / (2 * h[j])
    jg = np.zeros((nt, n, 3, n, 3, k))  # ∂pred_r / ∂G[n, r, l] = z_l
    for i in range(n):
        for r in range(3):
            jg[:, i, r, i, r, :] = z[:, i, :]
    jac = np.concatenate([jc, jg.reshape(nt, n, 3, -1)], axis=3).reshape(-1, nc + 3 * n * k)
    ww = np.repeat(w.reshape(-1), 3)
    hmat = jac.T @ (jac * ww[:, None])
    g = jac.T @ (ww * (y - base).reshape(-1))
    for i in range(n):
        for r in range(3):
            sl = slice(nc + (i * 3 + r) * k, nc + (i * 3 + r + 1) * k)
            hmat[sl, sl] += lam[i]
            g[sl] += lmean[i, r] - lam[i] @ gain[i, r]
    if path:  # the deviations' prior ½ρ|d + δd|²
        idx = (7 + nf * np.arange(nt)[:, None] + np.arange(2, 5)[None, :]).reshape(-1)
        hmat[idx, idx] += rho
        g[idx] -= rho * dev.reshape(-1)
    dx = np.linalg.solve(hmat, g)
    own = dx[7:nc].reshape(nt, nf)
    dense_du = (_tangents(u) @ own[:, :2, None])[..., 0]
    # (the step's 1e-6 diagonal damping moves the line by ≈ 3e-4 of itself when the path's
    # deviations, whose mean trades against p₀ under their prior only, are unknowns too)
    tol = 1e-3 if path else 1e-4
    np.testing.assert_allclose(dp, dx[:3], rtol=tol, atol=1e-9)
    np.testing.assert_allclose(dv, dx[3:6], rtol=tol, atol=1e-9)
    assert dmu == pytest.approx(dx[6], rel=1e-4, abs=1e-9)
    np.testing.assert_allclose(du, dense_du, atol=1e-4 * np.abs(dense_du).max())
    if path:
        np.testing.assert_allclose(dd, own[:, 2:5], atol=tol * np.abs(own[:, 2:5]).max())
        assert np.abs(own[:, 2:5]).max() > 1e-5  # (the deviations did move)
    else:
        assert not np.any(dd)
    dense_dg = dx[nc:].reshape(n, 3, k)
    np.testing.assert_allclose(dg, dense_dg, atol=1e-4 * np.abs(dense_dg).max())


def _session(manoeuvre_s: float, mode: str = "RRMA", seconds: float = 3.0):
    """A simulated session (gain + misalignment errors, no offsets, LSB or ring model, so
    only the gains are to learn) through the localizer; returns (localizer, true gains)."""
    run = simulate_run(RunSpec(mode=mode, duration_s=manoeuvre_s + seconds, seed=3,
                               start=(-0.04, -0.02, 0.08), point_dipole=True,
                               manoeuvre_s=manoeuvre_s,
                               errors=ArrayErrors(noise_T=0.6e-6, offset_max_T=0.0, lsb_T=0.0)))
    loc = Localizer(run["sensor_positions"], background=run["background"], noise_T=0.6e-6)
    for k in range(len(run["timestamps"])):
        f = MagFrame(k, run["timestamps"][k], run["readings"][k], run["valid"][k])
        loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
    return loc, run["array"]._truth.gain  # the simulator's hidden truth, read to compare


def _rms(a: np.ndarray, off_diagonal: bool = False) -> float:
    if off_diagonal:
        a = a - np.einsum("nii->ni", a)[:, :, None] * np.eye(3)
        return float(np.sqrt(np.sum(a * a) / (len(a) * 6)))
    return float(np.sqrt(np.mean(a * a)))


def test_gains_converge_to_the_true_gains_with_the_manoeuvre():
    """Two non-parallel sweep planes: every element of every sensor's 3 × 3 gain is learnt,
    from the 1 % spread (0.9 % RMS) to ≈ 0.1 %; one plane (RRMA at a fixed pose) learns
    only part of it (the misalignment out of the plane stays at the prior)."""
    loc, truth = _session(4.0)
    g = loc.self_calibration.gain
    before = np.eye(3) - truth
    assert _rms(before) > 0.008
    assert _rms(g - truth) < 0.2 * _rms(before)
    assert _rms(g - truth, off_diagonal=True) < 0.25 * _rms(before, off_diagonal=True)
    one_plane, _ = _session(0.0)
    g1 = one_plane.self_calibration.gain
    assert _rms(g1 - truth) > 2.0 * _rms(g - truth)
    assert loc.calibrated and loc.session_moment_Am2 == pytest.approx(
        loc.m0, rel=0.01)  # the point-dipole capsule's moment is the nominal one


def test_nothing_is_learnt_when_the_field_does_not_turn():
    """DMA: the actuator's field never turns, so a gain cannot be told from the capsule's
    pose; the gains stay at the prior and the moment is not fixed."""
    loc, _ = _session(0.0, mode="DMA", seconds=2.0)
    sc = loc.self_calibration
    assert sc.solves == 0
    np.testing.assert_array_equal(sc.gain, np.broadcast_to(np.eye(3), sc.gain.shape))
    assert not loc.calibrated


def test_calibration_persists_per_array(tmp_path):
    loc, truth = _session(4.0, seconds=1.0)
    sc = loc.self_calibration
    path = selfcal_path(tmp_path / "rig.toml")
    assert path.name == "rig.selfcal.npz"
    sc.save(path)
    again = SelfCalibration.load(path, sc.s)
    np.testing.assert_allclose(again.gain, sc.gain, atol=1e-12)  # the next session's prior
    assert _rms(again.gain - truth) < 0.25 * _rms(np.eye(3) - truth)
    assert again.frames == 0 and again.solves == 0  # a new session's data
    with pytest.raises(ValueError, match="another array"):
        SelfCalibration.load(path, sc.s + 0.01)


def test_input_validation():
    s = grid_positions()
    with pytest.raises(ValueError, match="sensor_positions"):
        SelfCalibration(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="prior_gain_sigma"):
        SelfCalibration(s, prior_gain_sigma=0.0)
    with pytest.raises(ValueError, match="prior_gain"):
        SelfCalibration(s, prior_gain=np.eye(3))


def _offer(jump_m: float, seconds: float = 2.0, solver=None, before_frame=None,
           wobble_m: float = 0.0, **kw):
    """Frames of a capsule 9 cm above the array under a turning actuator field, true
    gains = identity, exact readings (+0.6 µT noise) and exact fits; the capsule either
    creeps on a line (jump 0) or jumps ``jump_m`` along x halfway (a slip); ``wobble_m``:
    it also rolls sideways (y) by ± that in step with the actuator's turn. ``solver``:
    where the window solves run; ``before_frame(sc)`` is called before each frame."""
    rng = np.random.default_rng(2)
    s = grid_positions()
    sc = SelfCalibration(s, every=10, solve_every=50, window_s=1.5, solver=solver, **kw)
    sigma = np.full(len(s), 0.6e-6)
    p_act = np.array([0.0, 0.0, 0.25])
    for k in range(int(seconds * 100)):
        t = k * 0.01
        th = np.radians(360.0) * t
        m_act = 67.7 * np.array([np.cos(th), 0.0, np.sin(th)])
        p = np.array([-0.04 + 2e-3 * t + (jump_m if t >= seconds / 2 else 0.0),
                      wobble_m * np.sin(th), 0.09])
        b_act = dipole_field(s, p_act, m_act)
        m_c = 0.93 * m_act / np.linalg.norm(m_act)
        y = b_act + dipole_field(s, p, m_c) + 0.6e-6 * rng.standard_normal((len(s), 3))
        if before_frame is not None:
            before_frame(sc)
        sc.add_frame(t, y, b_act, sigma, p, m_c)
    return sc


def test_a_window_that_is_not_one_smooth_path_teaches_nothing():
    """A slip (8 mm in one frame) inside the window. With the strict line (the default,
    ``path_sigma_m=0``) the line-plus-gains model cannot explain it (χ² ≫ 1): the window
    is dropped and the gains stay where they were, instead of absorbing the motion (which
    lost the capsule on the phantom). With the path's deviations off the line (the closed
    loop's ``PATH_SIGMA_M``) the slip is explained as the capsule's own motion — the
    deviations take it — and the gains do not absorb it either. The same session without
    the slip is learnt from (its χ² ≈ 1)."""
    from core.localization.selfcal import PATH_SIGMA_M

    for sigma in (0.0, PATH_SIGMA_M):
        smooth = _offer(0.0, path_sigma_m=sigma)
        assert smooth.solves >= 2 and smooth.rejected == 0
        assert smooth.window_chi2 < 1.5
        slip = _offer(0.008, path_sigma_m=sigma)
        if sigma == 0.0:
            assert slip.rejected >= 1
        else:  # the frames after the slip sit ≈ half of it off the window's line
            assert np.abs(slip._win.d).max() > 0.003
        # the true gains are I: the slip leaves them within a quarter of the prior's 1 %
        # (RMS; measured 0.14 % strict, 0.08 % with the path, against 0.07–0.08 % without
        # the slip), not absorbing the motion
        assert _rms(slip.gain - np.eye(3)) < 0.25 * 0.01
        assert _rms(smooth.gain - np.eye(3)) < 0.1 * 0.01


def test_a_capsule_rolling_sideways_in_step_with_the_actuator_is_not_a_gain_error():
    """Under RRMA the capsule rolls sideways in its trough in step with the actuator's turn
    (±1.5 mm on colon155). Its field then changes with the actuator's phase exactly as a
    gain error's would: the strict line (the default, ``path_sigma_m=0``) teaches the
    gains that motion (measured: 0.20 % RMS off the true identity, the line 4.6 mm low),
    the path's deviations off the line (``PATH_SIGMA_M``) keep the gains as without the
    roll (0.06 %) and the line on the truth (< 0.5 mm). True gains I, exact fits, 0.6 µT
    noise, 4 s."""
    from core.localization.selfcal import PATH_SIGMA_M

    strict = _offer(0.0, seconds=4.0, wobble_m=1.5e-3)
    path = _offer(0.0, seconds=4.0, wobble_m=1.5e-3, path_sigma_m=PATH_SIGMA_M)
    still = _offer(0.0, seconds=4.0, path_sigma_m=PATH_SIGMA_M)
    for sc in (strict, path, still):
        assert sc.solves >= 6 and sc.rejected == 0

    def line_error(sc):  # the line at its newest frame against the mean path there (m)
        p0, _, t0 = sc.trajectory
        return np.abs(p0 - np.array([-0.04 + 2e-3 * t0, 0.0, 0.09]))

    assert _rms(strict.gain - np.eye(3)) > 0.15 * 0.01
    assert line_error(strict)[2] > 2e-3
    assert _rms(path.gain - np.eye(3)) < 1.5 * _rms(still.gain - np.eye(3))
    assert _rms(path.gain - np.eye(3)) < 0.1 * 0.01
    assert np.all(line_error(path) < 1e-3)


def test_window_solves_off_the_tick_are_adopted_later_and_agree_with_inline():
    """The window solve on a worker (core.localization.offload): in simulated time inline
    and delivered 25 frames later, in a live session in a process of its own. Delivered
    on the same frame, the process gives the very gains the inline worker gives; the
    delay costs little: the session still learns; a window restarted while its solve is
    pending does not take the stale step."""
    from conftest import wait_for

    from core.localization.offload import InlineWorker, ProcessWorker
    from core.localization.selfcal import window_solve

    now = _offer(0.0)
    late = _offer(0.0, solver=InlineWorker(window_solve, 25))
    assert late.solves >= 2 and late.rejected == 0 and late.window_chi2 < 1.5
    assert late.solver.stats()["waited_frames_max"] >= 25 and late.solver.stats()["late"] == 0
    # the true gains are I: both learn them from the 2 s to well within the prior's 1 %
    # (RMS; measured 0.078 % at once, 0.087 % a quarter second late: one solve fewer)
    assert _rms(late.gain - np.eye(3)) < 1.5 * _rms(now.gain - np.eye(3)) < 0.25 * 0.01

    proc = ProcessWorker(window_solve, 25, name="window solve")
    try:
        def on_time(sc):  # the worker is given the time to answer before the frame it is due
            if sc.solver.pending:
                wait_for(lambda: sc.solver.answered, 60, "the window solve")

        there = _offer(0.0, solver=proc, before_frame=on_time)
        st = proc.stats()
    finally:
        proc.close()
    assert there.solves == late.solves and st["where"] == "process" and st["late"] == 0
    np.testing.assert_array_equal(there.gain, late.gain)
    np.testing.assert_array_equal(there.offset, late.offset)

    # a restart (the capsule lost) while a solve is pending: its answer is dropped
    sc = _offer(0.0, seconds=0.6, solver=InlineWorker(window_solve, 25))
    assert sc.solver.pending
    g = sc.gain.copy()
    sc.restart()
    assert not sc.solver.pending
    assert sc.solves == 0 and np.array_equal(sc.gain, g)


def test_gain_directions_the_actuator_did_not_excite_are_held():
    """The actuator's moment sweeps one plane at a fixed centre, so at each sensor its
    field spans a plane: with ``min_excitation`` the step leaves every row of G unchanged
    along that plane's normal (the capsule's field, which the gains would absorb, cannot
    teach it) and keeps its prior variance there; without it the step moves it."""
    from core.localization.selfcal import excitation_pin

    rng = np.random.default_rng(8)
    s = grid_positions()[::4]
    n, nt = len(s), 8
    tt = np.linspace(-0.7, 0.0, nt)
    u = rng.standard_normal((nt, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    mu, p0, v = 0.93, np.array([0.2, 0.25, 0.1]), np.array([2e-3, 0.0, 0.0])
    th = np.linspace(0.0, 2.5, nt)
    ba = np.stack([dipole_field(s, [0.2, 0.25, 0.26], 60.0 * np.array([np.cos(a), 0.0, np.sin(a)]))
                   for a in th])  # the moment in the x–z plane
    k = 3
    gain = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    true_g = np.eye(3) + 0.01 * rng.standard_normal((n, 3, 3))
    b, _, _ = dipole_fields(s, p0 + tt[:, None] * v, mu * u)
    y = np.einsum("nrl,tnl->tnr", true_g, ba + b) + 1e-7 * rng.standard_normal((nt, n, 3))
    w = np.full((nt, n), 1e12)
    lam = np.broadcast_to(np.eye(k) * 1e4, (n, k, k)).copy()
    lmean = np.broadcast_to(np.eye(3), (n, 3, 3)) @ lam
    prior_cov = np.linalg.inv(lam)
    pin, proj = excitation_pin(ba, w, k, 0.01)
    normals = []
    for i in range(n):  # the held direction is the normal of the field's plane
        ev = np.linalg.eigh(proj[i])[1][:, -1]
        nrm = np.cross(ba[0, i], ba[-1, i])
        normals.append(nrm / np.linalg.norm(nrm))
        assert abs(abs(float(ev @ normals[-1])) - 1.0) < 1e-6
        assert np.trace(proj[i]) == pytest.approx(1.0)
    normals = np.array(normals)
    *_, dg_free, _, _ = window_step(s, tt, y, ba, w, u, mu, p0, v, gain, lmean, lam)
    *_, dg_held, post, _ = window_step(s, tt, y, ba, w, u, mu, p0, v, gain, lmean, lam,
                                       None, 0.01, prior_cov)
    along_free = np.abs(np.einsum("nrl,nl->nr", dg_free, normals))
    along_held = np.abs(np.einsum("nrl,nl->nr", dg_held, normals))
    assert np.max(along_held) < 1e-3 * np.max(along_free)
    assert np.max(along_free) > 1e-4
    # in the plane both learn the same
    inplane = dg_held - np.einsum("nrl,nl,nm->nrm", dg_held, normals, normals)
    inplane_f = dg_free - np.einsum("nrl,nl,nm->nrm", dg_free, normals, normals)
    assert np.max(np.abs(inplane - inplane_f)) < 0.35 * np.max(np.abs(inplane_f))
    # the posterior variance along the held normal is the prior's
    var_n = np.einsum("ni,nij,nj->n", normals, post, normals)
    np.testing.assert_allclose(var_n, 1e-4, rtol=0.01)


def test_a_persistently_poor_fit_is_learnt_from_and_a_transient_is_not():
    """The window χ² gate: one window explained worse than its neighbours (a slip) is
    dropped; a run of them (a model still being learnt: an actuator centre 0.2 mm off
    leaves χ² 2–3) is learnt from once it has lasted — rejecting it stopped the learning
    for good in a closed loop whose actuator was not the configured one. (The χ² values
    are scripted onto real window solves.)"""
    from core.localization.offload import InlineWorker
    from core.localization.selfcal import window_solve

    def scripted(values):
        it = iter(values)
        return InlineWorker(lambda *a: (*window_solve(*a)[:-1], next(it)), 0)

    n = 11  # window solves in 6 s (every 50 frames from the 4th stored)
    transient = _offer(0.0, seconds=6.0, solver=scripted([1.0] * 6 + [2.4] + [1.0] * n))
    assert transient.rejected == 1 and transient.solves >= 9
    persistent = _offer(0.0, seconds=6.0, solver=scripted([1.0] * 3 + [2.4] * n))
    # the run's first four stand out against the windows before and are dropped; from the
    # fifth on it is the norm (the median of the last ones) and is learnt from
    assert persistent.rejected == 4 and persistent.solves >= 8
    assert persistent.window_chi2 == 2.4


def test_the_settled_frames_fade_with_the_memory():
    """``memory_s``: the settled regression's weight decays as exp(−age/τ), so that what it
    was settled with (estimates since improved, gains since drifted) does not stay locked
    in; with τ = ∞ every frame counts for the session. Same frames, same solves: the
    information the regression holds (Λ − Λ₀) is in the ratio the decay predicts."""
    kept = _offer(0.0, seconds=6.0, memory_s=math.inf)
    faded = _offer(0.0, seconds=6.0, memory_s=2.0)
    assert kept.settled_frames == faded.settled_frames > 20
    info_kept = np.trace(kept._lam - kept._lam0, axis1=1, axis2=2).sum()
    info_faded = np.trace(faded._lam - faded._lam0, axis1=1, axis2=2).sum()
    # ≈ 10 frames settle per second: Σ e^(−age/2 s) over ≈ 4.5 s of settled frames against
    # their count — about 2 s / 4.5 s of the information (the fits differ a little)
    assert 0.3 < info_faded / info_kept < 0.6
    with pytest.raises(ValueError, match="memory_s"):
        SelfCalibration(grid_positions(), memory_s=0.0)


def test_the_closed_loop_takes_the_path_off_the_line_and_a_plain_localizer_does_not():
    """The system built for the simulated world (hardware.system.make_localizer) gives its
    self-calibration the path's deviations (the capsule it drives moves in step with the
    actuator); a Localizer built without saying so keeps the strict line (a recording of
    a capsule that moves smoothly loses nothing)."""
    from core.localization.selfcal import PATH_SIGMA_M, PATH_SIGMA_Z_M
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    with build_system(SystemConfig(sim=SimConfig(tube="straight", seed=0)),
                      runner="fast") as system:
        sc = system.controller._track.localizer.self_calibration
        assert sc.path_sigma_m == PATH_SIGMA_M and sc.path_sigma_z_m == PATH_SIGMA_Z_M
        prec = sc._path_prec
        np.testing.assert_allclose(np.diag(prec), [PATH_SIGMA_M**-2] * 2 + [PATH_SIGMA_Z_M**-2])
    plain = Localizer(grid_positions())
    assert plain.self_calibration.path_sigma_m == 0.0
    assert plain.self_calibration._path_prec == 0.0
    with pytest.raises(ValueError, match="path_sigma_m"):
        Localizer(grid_positions(), path_sigma_m=-1e-3)
    with pytest.raises(ValueError, match="path_sigma_z_m"):
        SelfCalibration(grid_positions(), path_sigma_z_m=math.nan)


def test_the_window_solve_is_the_same_on_one_blas_thread_and_on_many():
    """The reduced system with the path's deviations has 7 + 5·T unknowns (112 for 21
    frames), where OpenBLAS factors on its threads and rounds otherwise than on one; the
    step is solved on one thread, so a session gives the same numbers in a process whose
    BLAS has one thread (a Dask worker) and in one with several (the study's serial
    executor; tests/test_study.py compares the two on closed-loop runs)."""
    from threadpoolctl import ThreadpoolController

    from core.localization.selfcal import window_step

    rng = np.random.default_rng(9)
    s = grid_positions()
    n, nt = len(s), 21
    tt = np.linspace(-2.0, 0.0, nt)
    u = rng.standard_normal((nt, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    ba = np.stack([dipole_field(s, [0.0, 0.0, 0.25], [40.0, 30.0 * t, 50.0]) for t in tt])
    gain = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    y = ba + 1e-6 * rng.standard_normal((nt, n, 3))
    w = np.full((nt, n), 1e12)
    lam = np.broadcast_to(np.eye(3) * 1e4, (n, 3, 3)).copy()
    args = (s, tt, y, ba, w, u, 0.93, np.array([0.0, 0.0, 0.09]), np.array([2e-3, 0, 0]),
            gain, gain @ lam, lam)
    kw = {"dev": 1e-4 * rng.standard_normal((nt, 3)), "dev_prec": 1.5e-3**-2}
    ctl = ThreadpoolController()
    out = {}
    for threads in (1, max(2, os.cpu_count() or 1)):
        with ctl.limit(limits=threads, user_api="blas"):
            out[threads] = window_step(*args, **kw)
    for a, b in zip(*out.values(), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
