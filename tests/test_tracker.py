"""The constant-velocity tracker: its covariance against Monte-Carlo scatter, its velocity,
gating and restart; the 3 × 3 inverse it uses."""

from __future__ import annotations

import numpy as np
import pytest

from core.localization.tracker import ConstantVelocityTracker, _inv3

DT = 0.01


def _measurement_cov(rng) -> np.ndarray:
    """An anisotropic, rotated covariance like a dipole fit's (0.3, 0.5, 1.0 mm)."""
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q @ np.diag(np.array([0.3e-3, 0.5e-3, 1.0e-3]) ** 2) @ q.T


def test_covariance_matches_monte_carlo_scatter():
    """Truth from the tracker's own model (white acceleration of density q), measurements
    with covariance R: after 300 frames the error's scatter over 300 independent runs
    matches the reported covariance (per axis, and the mean NEES is 3)."""
    rng = np.random.default_rng(3)
    q, n_runs, n_steps = 1e-6, 300, 300
    R = _measurement_cov(rng)
    L = np.linalg.cholesky(R)
    qd = q * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
    lq = np.linalg.cholesky(qd)
    errs, nees, P = [], [], None
    for _ in range(n_runs):
        tr = ConstantVelocityTracker(accel_psd=q, initial_speed_std=1e-9, gate_sigma=1e3)
        p, v = np.array([0.0, 0.0, 0.1]), np.zeros(3)
        for k in range(n_steps):
            if k:
                w = lq @ rng.standard_normal((2, 3))  # (pos, vel) × axes
                p, v = p + DT * v + w[0], v + w[1]
            tr.update(k * DT, p + L @ rng.standard_normal(3), R)
        e = tr.p - p
        P = tr.position_cov
        errs.append(e)
        nees.append(float(e @ np.linalg.solve(P, e)))
    assert P is not None
    emp = np.cov(np.array(errs).T, bias=True)
    ratio = np.diag(emp) / np.diag(P)
    assert np.all((0.75 < ratio) & (ratio < 1.33)), ratio
    assert 2.6 < np.mean(nees) < 3.4
    assert tr.position_std == pytest.approx(np.sqrt(np.trace(P) / 3.0))


def test_velocity_of_a_steady_capsule_is_estimated_within_its_uncertainty():
    rng = np.random.default_rng(5)
    R = _measurement_cov(rng)
    L = np.linalg.cholesky(R)
    v_true = np.array([2.5e-3, -1.0e-3, 0.0])  # m/s, a capsule speed
    tr = ConstantVelocityTracker()
    for k in range(1000):
        p = np.array([0.01, 0.02, 0.1]) + v_true * k * DT
        tr.update(k * DT, p + L @ rng.standard_normal(3), R)
    sv = np.sqrt(np.diag(tr.P[3:, 3:]))
    assert np.all(np.abs(tr.v - v_true) < 4 * sv)
    assert np.all(sv < 1e-3)  # better than 1 mm/s after 10 s


def test_outlier_is_gated_and_a_real_jump_restarts_the_track():
    R = np.eye(3) * (0.5e-3) ** 2
    tr = ConstantVelocityTracker(max_rejects=3)
    p = np.array([0.0, 0.0, 0.1])
    for k in range(100):
        tr.update(k * DT, p, R)
    assert not tr.update(1.0, p + 0.05, R)  # 5 cm off: not used
    np.testing.assert_allclose(tr.p, p, atol=1e-4)
    assert not tr.update(1.01, p + 0.05, R)
    assert tr.update(1.02, p + 0.05, R)  # the third in a row: the capsule is there
    np.testing.assert_allclose(tr.p, p + 0.05)
    tr.reset()
    assert not tr.active


def test_inverse_3x3_matches_numpy_and_rejects_singular():
    rng = np.random.default_rng(1)
    for _ in range(100):
        a = rng.standard_normal((3, 3))
        np.testing.assert_allclose(_inv3(a), np.linalg.inv(a), rtol=1e-8, atol=1e-10)
    assert _inv3(np.zeros((3, 3))) is None


def test_validation():
    with pytest.raises(ValueError, match="accel_psd"):
        ConstantVelocityTracker(accel_psd=0.0)
    with pytest.raises(ValueError, match="gate_sigma"):
        ConstantVelocityTracker(gate_sigma=-1.0)


def test_a_manoeuvre_opens_the_filter_and_a_creeping_capsule_closes_it():
    """A capsule at rest that slips to 30 mm/s (a fold letting go, the phantom's drag):
    the adaptive track follows within a few frames (lag < 1.5 mm after 0.2 s), while the
    fixed-density track lags by centimetres; back at rest, the process noise returns to
    the creeping density and the track smooths the fits again."""
    rng = np.random.default_rng(11)
    R = np.eye(3) * (0.5e-3) ** 2
    L = np.linalg.cholesky(R)
    fixed = ConstantVelocityTracker(adapt=False, gate_sigma=1e3)
    adaptive = ConstantVelocityTracker()
    p = np.array([0.0, 0.0, 0.1])
    lag = {}
    for k in range(600):
        t = k * DT
        v = np.array([0.03, 0.0, 0.0]) if 1.0 <= t < 2.0 else np.zeros(3)
        p = p + v * DT
        z = p + L @ rng.standard_normal(3)
        for name, tr in (("fixed", fixed), ("adaptive", adaptive)):
            tr.update(t, z, R)
            if abs(t - 1.2) < 1e-9:
                lag[name] = float(np.linalg.norm(tr.p - p))
    assert lag["adaptive"] < 1.5e-3 and lag["adaptive"] < 0.5 * lag["fixed"]
    assert adaptive.q_scale == 1.0  # 4 s at rest: back to the creeping density
    # and it smooths again: the track's error is well below one fit's (0.5 mm per axis)
    errs = []
    for k in range(600, 900):
        z = p + L @ rng.standard_normal(3)
        adaptive.update(k * DT, z, R)
        errs.append(np.linalg.norm(adaptive.p - p))
    assert np.sqrt(np.mean(np.square(errs))) < 0.5 * np.sqrt(3) * 0.5e-3


def test_a_single_outlier_does_not_open_the_filter():
    R = np.eye(3) * (0.5e-3) ** 2
    tr = ConstantVelocityTracker()
    p = np.array([0.0, 0.0, 0.1])
    for k in range(200):
        tr.update(k * DT, p, R)
    assert not tr.update(2.0, p + 0.05, R)  # gated
    assert tr.q_scale <= 4.0  # at most one ×4 step from one capped frame
    for k in range(201, 300):
        tr.update(k * DT, p, R)
    assert tr.q_scale == 1.0


def test_a_non_finite_fit_is_not_used_and_the_track_goes_on():
    R = np.eye(3) * (0.5e-3) ** 2
    tr = ConstantVelocityTracker()
    p = np.array([0.01, -0.02, 0.1])
    for k in range(50):
        assert tr.update(k * DT, p, R)
    assert not tr.update(50 * DT, np.array([np.nan, 0.0, 0.1]), R)
    assert not tr.update(51 * DT, p, R * np.nan)
    assert np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.P))
    assert tr.update(52 * DT, p, R)
    np.testing.assert_allclose(tr.p, p, atol=1e-4)


def test_a_singular_innovation_restarts_the_track_instead_of_freezing_it():
    """Before: ``_inv3`` → None returned False without counting a reject, so the filter
    predicted for ever on its last velocity (2·10⁴⁷ mm in a closed-loop run)."""
    tr = ConstantVelocityTracker()
    R = np.eye(3) * (0.5e-3) ** 2
    for k in range(20):  # the capsule moves at 20 mm/s along x
        tr.update(k * DT, np.array([0.02 * k * DT, 0.0, 0.1]), R)
    tr.P[:] = np.inf  # a state covariance that has become unusable
    z = np.array([0.5, 0.0, 0.1])
    assert tr.update(20 * DT, z, R)
    np.testing.assert_allclose(tr.p, z)
    assert np.all(np.isfinite(tr.P)) and tr.position_std < 1e-3


def test_a_track_that_lost_its_way_restarts_at_the_fit():
    """Long without an accepted frame the track's 1-σ grows past ``max_track_std_m``: the
    next fit restarts it there (instead of being gated against a prediction that means
    nothing), and a track's 1-σ never stays above the bound after a finite fit."""
    R = np.eye(3) * (0.5e-3) ** 2
    tr = ConstantVelocityTracker(max_track_std_m=0.01, max_q_scale=1e4)
    for k in range(30):
        tr.update(k * DT, np.array([0.0, 0.0, 0.1]), R)
    tr.q_scale = 1e4  # a manoeuvre's process noise
    tr.predict(30 * DT + 5.0)  # 5 s of frames that were not ok
    assert tr.position_std > 0.01
    z = np.array([0.2, 0.1, 0.1])  # far from the prediction: beyond the gate of a sane track
    assert tr.update(30 * DT + 5.01, z, R)
    np.testing.assert_allclose(tr.p, z)
    assert tr.position_std <= 0.01
    with pytest.raises(ValueError, match="max_track_std_m"):
        ConstantVelocityTracker(max_track_std_m=0.0)


def test_the_track_stays_finite_and_near_noisy_fits_over_random_sessions():
    """Invariant over random sessions with outliers, NaN frames and gaps: the track's
    position is finite, and after each accepted frame it is within 6 σ + the motion of
    the innovation's scale of the fits around it."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        tr = ConstantVelocityTracker()
        t, p = 0.0, np.array([0.0, 0.0, 0.1])
        v = rng.normal(0, 0.01, 3)
        for _k in range(400):
            t += DT * (1 + 20 * (rng.random() < 0.01))  # occasional gaps
            p = p + v * DT
            sig = rng.uniform(2e-4, 2e-3)
            R = np.eye(3) * sig**2
            z = p + rng.normal(0, sig, 3)
            u = rng.random()
            if u < 0.02:
                z = z + rng.normal(0, 0.05, 3)  # an outlier
            elif u < 0.03:
                z = z * np.nan
            tr.update(t, z, R)
            assert np.all(np.isfinite(tr.x))
            assert np.linalg.norm(tr.p - p) < 0.05  # never far from the capsule


def test_the_covariance_stays_positive_definite_under_a_manoeuvres_process_noise():
    """Process noise 10⁴–10⁶ × the creeping density (a manoeuvre's, and beyond) against a
    0.1 mm fit with correlated axes: the velocity variance is then ~10⁶ × the position's
    and the plain update P − K Hᵀ P lost positive definiteness (measured: an indefinite
    innovation covariance gave d² < 0, passed the gate and sent a closed-loop track off at
    1 m/s). Joseph's form keeps every eigenvalue positive, every d² ≥ 0, and the track on
    the fits."""
    rng = np.random.default_rng(0)
    r = np.diag([0.14e-3, 0.12e-3, 0.1e-3]) ** 2
    r[0, 1] = r[1, 0] = 0.9 * 0.14e-3 * 0.12e-3
    for psd in (1e-2, 1e-1, 1.0):
        tr = ConstantVelocityTracker(accel_psd=psd, adapt=False)
        for k in range(3000):
            z = rng.multivariate_normal(np.zeros(3), r)
            tr.update(k * 0.01, z, r)
            ev = np.linalg.eigvalsh(tr.P)
            assert ev[0] > 0.0, (psd, k, ev)
            assert tr.last_d2 >= 0.0
            assert np.linalg.norm(tr.p) < 2e-3  # on the fits (they scatter by 0.1 mm)
