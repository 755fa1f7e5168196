"""Localization: model/Jacobian identities, solver recovery, re-initialization, sensor
exclusion, nuisance estimation, axis estimate under CRMA/RRMA/DMA, calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.layout import grid_positions
from core.localization import Localizer, calibration_sweep, fit_calibration
from core.localization.axis import AxisEstimator, slerp
from core.localization.model import (
    Problem,
    _assemble,
    field_and_jacobians,
    fisher_information,
    solve,
    tangent_basis,
)
from core.magnetics import CAPSULE_N38SH_RING, dipole_field, dipole_field_gradient
from core.types import MagFrame
from hardware.sim.array import ArrayErrors
from hardware.sim.recording_npz import RunSpec, simulate_run
from hardware.sim.sources import FieldSources

M0 = CAPSULE_N38SH_RING.moment
S = grid_positions()


def _angle_deg(a, b):
    return math.degrees(math.acos(max(-1.0, min(1.0, float(np.dot(a, b))))))


def _frame(b, valid=None, t=0.0, seq=0):
    v = np.ones(len(b), bool) if valid is None else valid
    return MagFrame(seq=seq, t=t, readings=b, valid=v)


# --------------------------------------------------------------------------
# model
# --------------------------------------------------------------------------


def test_field_and_jacobians_match_core_magnetics():
    rng = np.random.default_rng(1)
    for _ in range(5):
        p = rng.uniform([-0.2, -0.15, 0.02], [0.2, 0.15, 0.15])
        m = rng.standard_normal(3)
        B, Jp, D = field_and_jacobians(S, p, m)
        np.testing.assert_allclose(B, dipole_field(S, p, m), rtol=1e-12, atol=1e-20)
        # moving the source by +dp is moving the observers by −dp
        np.testing.assert_allclose(Jp, -dipole_field_gradient(S, p, m), rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(D @ m, B, rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("moment", ["free", "fixed"])
@pytest.mark.parametrize("uniform", [False, True])
def test_jacobian_matches_finite_differences(moment, uniform):
    rng = np.random.default_rng(2)
    p = np.array([0.02, -0.03, 0.06])
    m = M0 * np.array([0.6, 0.0, 0.8])
    b_act = dipole_field(S, [0.0, 0.0, 0.2], [0.0, 0.0, 67.7])
    pr = Problem(s=S, b=rng.normal(0, 1e-5, S.shape), sigma=rng.uniform(0.5e-6, 2e-6, len(S)),
                 b_act=b_act, uniform=uniform, m0=M0, moment=moment, m_prior_rel=0.05,
                 act_prior_rel=0.02)
    lin = rng.normal(0, 1e-5, pr.n_lin)
    lin[-1] = 0.004
    E = tangent_basis(m / M0) if moment == "fixed" else None
    e0, J, _ = _assemble(pr, p, m, lin, E)
    k = J.shape[1]
    assert k == pr.n_params
    hs = [1e-7] * 3 + ([1e-6] * 3 if moment == "free" else [1e-6] * 2) + [1e-9] * pr.n_lin
    for j in range(k):
        h = hs[j]

        def ev(sign, j=j, h=h):
            dx = np.zeros(k)
            dx[j] = sign * h
            pp = p + dx[:3]
            if moment == "free":
                mm, ll = m + dx[3:6], lin + dx[6:]
            else:
                u = m / M0 + E @ dx[3:5]
                mm, ll = M0 * u / np.linalg.norm(u), lin + dx[5:]
            return _assemble(pr, pp, mm, ll, E)[0]

        fd = -(ev(1) - ev(-1)) / (2 * h)  # e = data − model → J = −∂e/∂x
        scale = np.abs(J[:, j]).max()
        np.testing.assert_allclose(J[:, j], fd, atol=2e-6 * scale, err_msg=f"column {j}")


def test_fisher_information_is_symmetric_positive_definite():
    p = np.array([0.0, 0.0, 0.05])
    m = M0 * np.array([1.0, 0.0, 0.0])
    pr = Problem(s=S, b=np.zeros_like(S), sigma=np.full(len(S), 1e-6), m0=M0, moment="free")
    H = fisher_information(pr, p, m)
    np.testing.assert_allclose(H, H.T, rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(H) > 0)


@pytest.mark.parametrize("moment", ["free", "fixed"])
def test_noiseless_recovery_below_one_micrometre(moment):
    p = np.array([0.031, -0.017, 0.048])
    m = M0 * np.array([0.3, -0.4, 0.866])
    m = m * (M0 / np.linalg.norm(m))
    b = dipole_field(S, p, m) + np.array([2e-5, -1e-5, -4.4e-5])
    pr = Problem(s=S, b=b, sigma=np.full(len(S), 1e-6), uniform=True, m0=M0, moment=moment,
                 m_prior_rel=0.05)
    sol = solve(pr, p + [0.008, -0.006, 0.01], m + 0.2 * M0 * np.array([1.0, 0.3, 0.0]))
    assert sol.converged
    assert np.linalg.norm(sol.p - p) < 1e-6
    assert _angle_deg(sol.m / np.linalg.norm(sol.m), m / M0) < 1e-4
    np.testing.assert_allclose(sol.lin, [2e-5, -1e-5, -4.4e-5], atol=1e-10)


def test_localizer_global_search_recovers_noiseless_pose():
    p = np.array([-0.07, 0.05, 0.09])
    m = M0 * np.array([0.0, 0.6, -0.8])
    loc = Localizer(S, background=np.zeros_like(S), noise_T=1e-6)
    est = loc.update(_frame(dipole_field(S, p, m)))
    assert est.ok and est.info["reinit"]
    assert np.linalg.norm(est.position - p) < 1e-6
    assert abs(est.moment - M0) < 1e-6 * M0
    assert est.axis is None  # no history yet


def test_reinitializes_from_a_far_start():
    rng = np.random.default_rng(3)
    p = np.array([0.1, -0.08, 0.06])
    m = M0 * np.array([1.0, 0.0, 0.0])
    b = dipole_field(S, p, m) + rng.normal(0, 0.6e-6, S.shape)
    reinit = []
    # far starts: across the array, beyond its edge, on the wrong side of the sensor plane
    for start in ([-0.25, 0.2, 0.25], [0.3, 0.3, 0.01], [-0.2, -0.1, -0.1]):
        loc = Localizer(S, background=np.zeros_like(S))
        loc.seed(start)
        est = loc.update(_frame(b))
        assert est.ok
        assert np.linalg.norm(est.position - p) < 3e-4
        reinit.append(est.info["reinit"])
        est2 = loc.update(_frame(b, t=0.01, seq=1))  # next frame: warm start, no search
        assert est2.ok and not est2.info["reinit"]
    assert any(reinit), "at least one far start must fail locally and trigger the search"


def test_lost_fit_is_not_ok():
    rng = np.random.default_rng(4)
    loc = Localizer(S, background=np.zeros_like(S))
    est = loc.update(_frame(rng.normal(0, 20e-6, S.shape)))  # no magnet, just noise
    assert not est.ok


def test_invalid_sensors_are_ignored():
    rng = np.random.default_rng(5)
    p = np.array([0.0, 0.02, 0.05])
    m = M0 * np.array([0.0, 1.0, 0.0])
    b = dipole_field(S, p, m) + rng.normal(0, 0.6e-6, S.shape)
    valid = np.ones(len(S), bool)
    near = np.argsort(np.linalg.norm(S - p, axis=1))[:6]  # the strongest sensors
    valid[near] = False
    corrupted = b.copy()
    corrupted[near] = 4912e-6  # clipped at the AK8963 range
    e1 = Localizer(S, background=np.zeros_like(S)).update(_frame(b, valid))
    e2 = Localizer(S, background=np.zeros_like(S)).update(_frame(corrupted, valid))
    np.testing.assert_allclose(e1.position, e2.position, atol=1e-12)
    assert e2.ok and e2.info["n_used"] == len(S) - 6
    assert np.linalg.norm(e2.position - p) < 5e-4


def test_saturation_near_a_low_actuator():
    # actuator lowered to 0.1 m above the capsule: sensors under it saturate (offsets,
    # noise, quantization as in reality; gains ideal so that saturation is the test)
    spec = RunSpec(mode="RRMA", duration_s=0.5, d_m=0.10, seed=2,
                   errors=ArrayErrors(gain_sigma=0.0, misalignment_sigma_rad=0.0))
    run = simulate_run(spec)
    assert (~run["valid"]).any(), "expected saturated sensors"
    loc = Localizer(run["sensor_positions"], background=run["background"])
    errs = []
    for k in range(len(run["timestamps"])):
        f = MagFrame(k, run["timestamps"][k], run["readings"][k], run["valid"][k])
        est = loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
        assert est.info["n_used"] == run["valid"][k].sum()
        errs.append(np.linalg.norm(est.position - run["true_positions"][k]))
    assert np.median(errs) < 0.5e-3


def test_estimates_moment_uniform_field_and_actuator_scale():
    spec = RunSpec(mode="CRMA", duration_s=0.3, seed=6, errors=ArrayErrors.ideal(0.6e-6),
                   point_dipole=True, capsule_moment_error=0.05, actuator_moment_error=0.01)
    run = simulate_run(spec)
    loc = Localizer(run["sensor_positions"], background=None)  # Earth field → uniform term
    for k in range(len(run["timestamps"])):
        f = MagFrame(k, run["timestamps"][k], run["readings"][k], run["valid"][k])
        est = loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
    assert est.ok
    # |m| is pulled towards the nominal by its 5 % prior, but moves most of the way
    assert abs(est.moment / M0 - 1.05) < 0.02
    np.testing.assert_allclose(est.info["uniform_field_T"], run["array"].earth_field_T,
                               atol=1e-6)
    assert abs(est.info["actuator_scale_error"] - 0.01) < 0.003
    assert np.linalg.norm(est.position - run["true_positions"][-1]) < 5e-4


def test_reported_position_std_matches_the_scatter():
    """Noise only, point dipole: the RMS error is consistent with the reported σ (the
    Jacobian's Cramér–Rao estimate), within sampling error of ~100 frames."""
    spec = RunSpec(mode="RRMA", duration_s=1.0, seed=7, errors=ArrayErrors.ideal(0.6e-6),
                   point_dipole=True)
    run = simulate_run(spec)
    loc = Localizer(run["sensor_positions"], background=run["background"], gain_rel_sigma=0.0,
                    ring_length_m=0.0)
    err2, std2 = [], []
    for k in range(len(run["timestamps"])):
        f = MagFrame(k, run["timestamps"][k], run["readings"][k], run["valid"][k])
        est = loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
        err2.append(np.sum((est.position - run["true_positions"][k]) ** 2) / 3.0)
        std2.append(est.position_std_m**2)
    ratio = math.sqrt(np.mean(err2) / np.mean(std2))
    assert 0.75 < ratio < 1.3


# --------------------------------------------------------------------------
# axis
# --------------------------------------------------------------------------


def _track(mode, seconds=2.0, **kw):
    run = simulate_run(RunSpec(mode=mode, duration_s=seconds, seed=11, **kw))
    loc = Localizer(run["sensor_positions"], background=run["background"])
    out = []
    for k in range(len(run["timestamps"])):
        f = MagFrame(k, run["timestamps"][k], run["readings"][k], run["valid"][k])
        out.append(loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k]))
    return run, out


@pytest.mark.parametrize("mode", ["CRMA", "RRMA", "DMA"])
def test_axis_estimate_under_each_mode(mode):
    run, est = _track(mode)
    t = run["timestamps"]
    assert all(e.axis is None for e, tk in zip(est, t, strict=True) if tk < 0.45)
    late = [(e, k) for k, e in enumerate(est) if t[k] >= 1.0]
    assert all(e.axis is not None for e, _ in late)
    errs = [_angle_deg(e.axis, run["true_axes"][k]) for e, k in late]
    assert np.median(errs) < 3.0
    for e, _ in late:  # the axis is ⟂ the moment (diametric magnetization)
        assert abs(float(e.axis @ e.moment_dir)) < 1e-9
    want = {"DMA": "trajectory", "CRMA": "normal", "RRMA": "normal"}[mode]
    assert late[-1][0].info["axis_source"] == want


def test_axis_sign_follows_travel_when_rotating_in_either_direction():
    run, est = _track("CRMA", reverse_rotation=True)
    errs = [_angle_deg(e.axis, run["true_axes"][k]) for k, e in enumerate(est)
            if e.axis is not None and run["timestamps"][k] >= 1.0]
    assert np.median(errs) < 3.0


def test_normal_fit_without_travel_and_slerp():
    ax = AxisEstimator(history_s=1.0)
    true = np.array([0.0, 0.6, 0.8])
    e = tangent_basis(true)
    for k in range(100):
        th = 2 * math.pi * k / 100
        ax.push(k * 0.01, np.zeros(3), e[:, 0] * math.cos(th) + e[:, 1] * math.sin(th))
    r = ax.estimate(e[:, 0])
    assert r.source == "normal"
    assert min(_angle_deg(r.axis, true), _angle_deg(-r.axis, true)) < 1e-6
    a, b = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    np.testing.assert_allclose(slerp(a, b, 0.5), [math.sqrt(0.5), math.sqrt(0.5), 0], atol=1e-12)


def test_closed_form_3x3_eigen_matches_lapack():
    from core.localization.axis import sym3_smallest_eig

    rng = np.random.default_rng(12)
    for _ in range(300):
        A = rng.standard_normal((3, 3))
        S = A @ A.T * rng.uniform(1e-3, 10.0)
        lam, v = sym3_smallest_eig(S)
        w, V = np.linalg.eigh(S)
        np.testing.assert_allclose(lam, w, atol=1e-9 * w.max())
        if w[1] - w[0] > 1e-3 * w[2]:
            assert abs(abs(float(v @ V[:, 0])) - 1.0) < 1e-8


def test_history_window_validation():
    with pytest.raises(ValueError, match="history_s"):
        AxisEstimator(history_s=0.0)


# --------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------


def test_in_situ_calibration_recovers_gain_and_offset():
    from hardware.sim.array import SimMagnetometerArray

    arr = SimMagnetometerArray(lambda: None, errors=ArrayErrors(noise_T=0.6e-6), seed=3)
    P, M = calibration_sweep(arr.sensor_positions)
    raws = np.empty((len(P), len(S), 3))
    valid = np.empty((len(P), len(S)), bool)
    for k in range(len(P)):
        src = FieldSources(0.0, np.zeros(3), np.array([1.0, 0, 0]), np.zeros(3), P[k], M[k],
                           capsule_present=False)
        raws[k], valid[k] = arr.sense(arr.true_field(src))
    cal = fit_calibration(P, M, raws, arr.sensor_positions, valid=valid,
                          earth_field_T=arr.earth_field_T)
    truth = arr._truth
    assert np.abs(cal.gain - truth.gain).max() < 2e-3
    assert np.abs(cal.offset - truth.offset).max() < 0.5e-6
    # with a background capture only the gain is fitted
    cal2 = fit_calibration(P, M, raws, arr.sensor_positions, background=arr.background(),
                           valid=valid)
    assert np.abs(cal2.gain - truth.gain).max() < 2e-3


def test_calibration_input_shapes_are_checked():
    P, M = calibration_sweep(S)
    with pytest.raises(ValueError, match=r"readings must have shape"):
        fit_calibration(P, M, np.zeros((len(P), 3, 3)), S)
    with pytest.raises(ValueError, match="actuator_moments"):
        fit_calibration(P, M[:-1], np.zeros((len(P), len(S), 3)), S)


def test_localizer_input_validation():
    with pytest.raises(ValueError, match="sensor_positions"):
        Localizer(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="background"):
        Localizer(S, background=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="capsule_moment"):
        Localizer(S, capsule_moment=-1.0)
    loc = Localizer(S)
    with pytest.raises(ValueError, match="readings"):
        loc.update(_frame(np.zeros((10, 3))))
    with pytest.raises(ValueError, match="position"):
        loc.seed([0.0, 1.0])


@pytest.mark.slow
def test_benchmark_runs_and_reports(tmp_path, capsys):
    import argparse
    import json

    from bench import localization as bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    out = tmp_path / "b.json"
    args = p.parse_args(["--seconds", "1.5", "--modes", "rrma", "--realistic-seeds", "1",
                         "--heights-cm", "8", "--json", str(out), "--no-pin"])
    assert bench.run(args) == 0
    d = json.loads(out.read_text())
    assert d["speed"]["frames"] > 100
    assert d["noise_only"]["8cm"]["new"]["ratio_to_crb_5d"] < 1.5
    no_man, man = d["realistic"]["RRMA"]
    assert not no_man["manoeuvre"] and man["manoeuvre"]
    for case in (no_man, man):  # the new pipeline beats the plain and current ones at 8 cm
        new = case["new"]["position_error_median_mm"]
        assert new < 0.6 and new < case["current"]["position_error_median_mm"]
        assert new < case["plain"]["position_error_median_mm"]
        assert case["crb_5d_rms_mm"] < case["crb_current_rms_mm"]
    assert "realistic" in capsys.readouterr().out
    with pytest.raises(ValueError, match="--seconds"):
        bench.run(p.parse_args(["--seconds", "0.5"]))


# --------------------------------------------------------------------------
# issue 14: a heading that never flips, the known-moment fit's efficiency, self-calibration
# --------------------------------------------------------------------------


def _reciprocating(axis_est: AxisEstimator, axis, seconds: float, velocity, error_m: float,
                   t0: float = 0.0):
    """Feed ``axis_est`` an RRMA-like history: the actuator's moment reciprocates ±90° at
    ≈ 1 Hz, the capsule's moment sweeps the plane ⟂ ``axis`` with it, the capsule moves at
    ``velocity`` (m/s) and its fitted position has an error of ``error_m`` that is periodic
    with the actuator (what uncalibrated gains do; with a second harmonic that the
    regression does not model). Returns every 4th frame's estimate."""
    e = tangent_basis(axis)
    out = []
    for k in range(int(seconds * 100)):
        t = t0 + k * 0.01
        th = math.pi + 0.5 * math.pi * math.sin(2 * math.pi * t)
        ma = np.array([0.0, -math.sin(th), math.cos(th)])
        m = e[:, 0] * math.cos(th) + e[:, 1] * math.sin(th)
        p = np.array([0.0, 0.0, 0.1]) + np.asarray(velocity) * t + error_m * np.array(
            [ma[1] + 0.3 * math.cos(2 * th), ma[2] + 1.0, 0.5 * ma[1]])  # + a 2nd harmonic
        axis_est.push(t, p, m, ma)
        if k % 4 == 0:
            out.append(axis_est.estimate(m, track_std_m=1e-4))
    return out


def test_heading_never_flips_under_a_periodic_position_error_of_the_magnet():
    """The capsule at rest while its fitted position swings by ±3 mm with the reciprocating
    magnet (apparent speeds of several mm/s): that motion is never taken as progress, so the
    sign stays the seed's for 20 s and the axis never points backwards."""
    axis = np.array([0.6, 0.8, 0.0])
    est = AxisEstimator(history_s=1.0)
    est.seed([1.0, 0.0, 0.0])  # the operator's coarse heading, 53° off
    res = [r for r in _reciprocating(est, axis, 20.0, np.zeros(3), 3e-3) if r.axis is not None]
    assert len(res) > 400
    assert all(r.sign == "seed" and r.progress_m == 0.0 for r in res)
    assert all(r.axis @ axis > 0.99 for r in res)  # never reversed, and the normal's own


def test_real_progress_sets_the_sign_and_then_it_is_continuous():
    """Real progress (2.5 mm/s backwards with respect to the seed) decides the sign despite a
    periodic error; afterwards the sign is continuous even when the capsule stops."""
    axis = np.array([0.6, 0.8, 0.0])
    est = AxisEstimator(history_s=1.0)
    est.seed(axis)
    res = _reciprocating(est, axis, 4.0, -2.5e-3 * axis, 1e-3)
    assert res[-1].sign == "progress" and res[-1].axis @ axis < -0.99
    res = _reciprocating(est, axis, 4.0, np.zeros(3), 1e-3, t0=4.0)
    assert all(r.axis @ axis < -0.99 for r in res if r.axis is not None)


def test_a_fit_that_drifts_while_the_actuator_moves_relative_to_the_capsule_is_not_progress():
    """Under DMA nothing sweeps, so the axis is the direction of real progress. A fit
    drifting by 2.5 mm/s (what an actuator model a little off does while the magnet descends
    and steps over the capsule) is not progress while the actuator's pose relative to the
    capsule moves more than 1/``actuator_bias_ratio`` times as far in the window; the same
    drift with the actuator following at a fixed relative pose (SMAL), or lagging by as
    much as the capsule moves, is, and sets the axis."""
    drift = np.array([2.0e-3, 1.5e-3, 0.0])  # m/s
    m = np.array([0.0, 0.0, 1.0])  # DMA: the moment held, no sweep
    ma = np.array([0.0, 0.0, 1.0])

    def run(actuator_of):
        est = AxisEstimator(history_s=1.0)
        est.seed([1.0, 0.0, 0.0])
        out = []
        for k in range(300):
            t = 0.01 * k
            p = np.array([0.0, 0.0, 0.08]) + drift * t
            est.push(t, p, m, ma, actuator_of(t, p))
            if k % 4 == 0:
                out.append(est.estimate(m, track_std_m=1e-4))
        return est, out

    # the magnet coming down at 100 mm/s: the relative pose moves ≈ 100 mm in a window
    est, out = run(lambda t, p: np.array([0.0, 0.0, 0.40 - 0.1 * t]))
    assert est.actuator_shift_m > 0.09
    assert all(r.source != "trajectory" and r.progress_m == 0.0 for r in out)
    # the magnet following 150 mm above: a fixed relative pose, the drift is progress
    est, out = run(lambda t, p: p + np.array([0.0, 0.0, 0.15]))
    assert est.actuator_shift_m < 1e-12
    moving = [r for r in out if r.source == "trajectory"]
    assert moving and moving[-1].axis @ (drift / np.linalg.norm(drift)) > 0.99
    # the magnet standing still while the capsule moves under it: the relative pose moves
    # as far as the capsule, which is real progress
    est, out = run(lambda t, p: np.array([0.0, 0.0, 0.23]))
    assert 0.0 < est.actuator_shift_m < 0.01
    assert any(r.source == "trajectory" for r in out)
    # without an actuator position the gate is not applied (offline fits of old sessions)
    est, out = run(lambda t, p: None)
    assert est.actuator_shift_m == 0.0 and any(r.source == "trajectory" for r in out)
    with pytest.raises(ValueError, match="actuator_bias_ratio"):
        AxisEstimator(actuator_bias_ratio=1.0)


def _independent_crb_5d(s, p, m, sigma, h=1e-7):
    """RMS 3-D position bound of the known-|m| 5-D problem from a central-difference
    Jacobian of core.magnetics.dipole_field in (p, polar angles of m) — not the solver's."""
    th, ph = math.acos(m[2] / np.linalg.norm(m)), math.atan2(m[1], m[0])
    m0 = float(np.linalg.norm(m))

    def f(x):
        mm = m0 * np.array([math.sin(x[3]) * math.cos(x[4]), math.sin(x[3]) * math.sin(x[4]),
                            math.cos(x[3])])
        return dipole_field(s, x[:3], mm).reshape(-1) / sigma

    x0 = np.r_[p, th, ph]
    jac = np.column_stack([(f(x0 + h * np.eye(5)[j]) - f(x0 - h * np.eye(5)[j])) / (2 * h)
                           for j in range(5)])
    return np.trace(np.linalg.inv(jac.T @ jac)[:3, :3])


def test_known_moment_fit_is_efficient_against_an_independent_cramer_rao_bound():
    """Noise only (point dipole, ideal sensors, 1 µT), 8 cm above the array: the 5-D fit's
    RMS error matches the bound computed here by finite differences, within sampling."""
    run = simulate_run(RunSpec(mode="RRMA", duration_s=2.0, seed=9, start=(-0.04, -0.02, 0.08),
                               errors=ArrayErrors.ideal(1e-6), point_dipole=True))
    loc = Localizer(run["sensor_positions"], background=run["background"], noise_T=1e-6,
                    estimate_moment=False, estimate_actuator_scale=False, gain_rel_sigma=0.0,
                    ring_length_m=0.0, track=False)
    err2, crb = [], []
    for k in range(len(run["timestamps"])):
        f = MagFrame(k, run["timestamps"][k], run["readings"][k], run["valid"][k])
        est = loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
        err2.append(np.sum((est.position - run["true_positions"][k]) ** 2))
        if k % 10 == 0:
            crb.append(_independent_crb_5d(run["sensor_positions"], run["true_positions"][k],
                                           run["true_moment_dirs"][k] * M0, 1e-6))
    ratio = math.sqrt(np.mean(err2) / np.mean(crb))
    assert 0.88 < ratio < 1.12


def test_self_calibration_and_tracking_beat_the_current_pipeline_at_11_cm():
    """11 cm, all realistic errors (ring, 1 % gains, 0.5° misalignment, offsets, LSB,
    capsule ±3 %, actuator +1 %, 1 µT, moment lag): from 2 s on, the new pipeline's median
    error is well below the current pipeline's, and within 1 mm."""
    run = simulate_run(RunSpec(mode="RRMA", duration_s=4.0, seed=1, start=(-0.04, -0.02, 0.11),
                               errors=ArrayErrors(noise_T=1e-6), capsule_moment_error=0.03,
                               actuator_moment_error=0.01, moment_lag_s=0.02))
    med = {}
    for name, kw in (("current", dict(self_calibrate=False, track=False)), ("new", {})):
        loc = Localizer(run["sensor_positions"], background=run["background"], noise_T=1e-6,
                        **kw)
        e = []
        for k in range(len(run["timestamps"])):
            f = MagFrame(k, run["timestamps"][k], run["readings"][k], run["valid"][k])
            est = loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
            if run["timestamps"][k] >= 2.0:
                e.append(np.linalg.norm(est.position - run["true_positions"][k]))
        med[name] = float(np.median(e))
    assert med["new"] < 1e-3
    assert med["new"] < 0.4 * med["current"]


@pytest.mark.parametrize("std", [2e-3, math.inf])
def test_a_fit_without_a_covariance_reports_its_sigma_on_the_diagonal(std):
    """A fit whose covariance is unknown (singular, or not computed) reports σ² on the
    diagonal and 0 off it — also for an unbounded σ (0 × ∞ would be NaN: seen on a loaded
    machine as 'invalid value encountered in multiply', which faulted the controller)."""
    import warnings

    from core.localization.model import Problem, Solution
    from core.localization.quality import Fit

    sol = Solution(p=np.zeros(3), m=np.ones(3), lin=np.zeros(0), cost=1.0, chi2=1.0, dof=1,
                   iterations=1, converged=False, cov=None, residual_rms_T=1e-6)
    fit = Fit(sol, Problem(s=np.zeros((4, 3)), b=np.zeros((4, 3)), sigma=np.ones(4)), False,
              std, math.inf, 1.0, "test")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cov = fit.position_cov()
    np.testing.assert_array_equal(np.diag(cov), [std**2] * 3)
    assert np.all(cov[~np.eye(3, dtype=bool)] == 0.0)


def test_a_run_with_the_actuator_off_its_recorded_centre_records_the_nominal_centre():
    """RunSpec.actuator_center_error_m: the frames see the magnet where it truly is
    (offset in the actuator's frame), the recording says where the arm puts it — the
    error a localizer must live with (issue 24). The readings differ by the dipole's
    gradient times the offset (≈ 3B/r · 2 mm, tens of µT near the magnet)."""
    from hardware.sim.recording_npz import RunSpec, simulate_run

    base = dict(mode="rrma", duration_s=0.2, seed=3, errors=ArrayErrors.ideal())
    a = simulate_run(RunSpec(**base))
    b = simulate_run(RunSpec(**base, actuator_center_error_m=(0.0, 0.0, 0.002)))
    np.testing.assert_array_equal(a["actuator_positions"], b["actuator_positions"])
    np.testing.assert_array_equal(a["true_positions"], b["true_positions"])
    d = np.abs(a["readings"] - b["readings"]).max()
    assert 5e-6 < d < 5e-4
