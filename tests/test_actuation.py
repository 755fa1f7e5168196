"""The RRMA model (core.actuation, paper eqs. 1–8): identities and the paper's symmetries.

The central one: the actuator turning about ω̂_a (eq. 3) makes the field at the
capsule rotate about ω̂_dc — checked numerically over θ_ax for random headings,
α, β and d, not assumed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import actuation as act
from core import magnetics as mg

M_A = mg.ACTUATOR_N42_SPHERE_50MM.moment
M_C = mg.CAPSULE_N38SH_RING.moment
THETA = np.radians(np.arange(0.0, 360.0, 1.0))

finite_angle = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False)
unit_vectors = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(
    lambda v: np.linalg.norm(v) > 0.1
).map(lambda v: np.asarray(v) / np.linalg.norm(v))
alphas = st.floats(math.radians(-80), math.radians(80))
betas = st.floats(-math.pi, math.pi)
distances = st.floats(0.05, 0.5)


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


# --------------------------------------------------------------------------
# Rotations and angles (eqs. 1, 2, 5′)
# --------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(theta=finite_angle)
def test_rotations_are_proper_orthonormal(theta):
    for rot in (act.rot_x, act.rot_y, act.rot_z):
        r = rot(theta)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-14)
        assert np.allclose(rot(theta) @ rot(0.3), rot(theta + 0.3), atol=1e-13)


def test_rotations_turn_right_handed_about_their_axis():
    q = math.pi / 2
    x, y, z = np.eye(3)
    assert np.allclose(act.rot_x(q) @ y, z, atol=1e-15)
    assert np.allclose(act.rot_y(q) @ z, x, atol=1e-15)
    assert np.allclose(act.rot_z(q) @ x, y, atol=1e-15)
    for rot, axis in ((act.rot_x, x), (act.rot_y, y), (act.rot_z, z)):
        assert np.allclose(rot(1.234) @ axis, axis)


def test_rotations_vectorize_over_the_angle():
    t = np.linspace(0, 2 * np.pi, 12).reshape(3, 4)
    r = act.rot_z(t)
    assert r.shape == (3, 4, 3, 3)
    assert np.allclose(r[1, 2], act.rot_z(t[1, 2]))


@settings(max_examples=60, deadline=None)
@given(w=unit_vectors)
def test_direction_angles_round_trip(w):
    tz, ty = act.direction_angles(w)
    assert 0.0 <= tz < 2 * math.pi
    assert -math.pi / 2 <= ty <= math.pi / 2
    assert np.allclose(act.direction_from_angles(tz, ty), w, atol=1e-12)
    assert np.allclose(act.rot_z(tz) @ act.rot_y(-ty) @ [1.0, 0.0, 0.0], w, atol=1e-12)
    assert np.allclose(act.heading_frame(w)[:, 0], w, atol=1e-12)


def test_direction_angles_known_values():
    tz, ty = act.direction_angles([0.0, 1.0, 0.0])
    assert (tz, ty) == pytest.approx((math.pi / 2, 0.0))
    tz, ty = act.direction_angles([-1.0, 0.0, 1.0])
    assert (tz, ty) == pytest.approx((math.pi, math.pi / 4))


@settings(max_examples=30, deadline=None)
@given(w=unit_vectors, alpha=alphas, beta=betas, d=distances)
def test_moment_turns_about_the_actuator_axis(w, alpha, beta, d):
    pose = act.actuator_pose(np.zeros(3), w, d, alpha, beta)
    m = pose.moment_dir(THETA)
    assert m.shape == (THETA.size, 3)
    assert np.allclose(np.linalg.norm(m, axis=1), 1.0)
    assert np.max(np.abs(m @ pose.axis)) < 1e-12
    # eq. (5′): the stored angles reproduce the axis
    assert np.allclose(act.direction_from_angles(pose.theta_az, pose.theta_ay), pose.axis)
    # θ_ax = 0 is the image of ẑ (eq. 2)
    frame = act.rot_z(pose.theta_az) @ act.rot_y(-pose.theta_ay)
    assert np.allclose(m[0], frame @ [0.0, 0.0, 1.0])


# --------------------------------------------------------------------------
# Eq. (4): the actuator offset; eq. (3): the axis
# --------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(w=unit_vectors, alpha=alphas, beta=betas, d=distances)
def test_offset_geometry_alpha_beta_d(w, alpha, beta, d):
    r = act.actuator_offset(d, alpha, beta, w)
    assert np.linalg.norm(r) == pytest.approx(d, rel=1e-12)
    # α is the angle between r and p_a H (⊥ ω̂_dc): r̂ · ω̂_dc = −sin α
    assert r @ w / d == pytest.approx(-math.sin(alpha), abs=1e-12)
    # β turns r about ω̂_dc: the part of r ⊥ ω̂_dc (length d·cos α) makes the angle β
    # with the heading frame's "down" (−ẑ'), measured towards +ŷ'
    frame = act.heading_frame(w)
    perp = r - (r @ w) * w
    assert np.linalg.norm(perp) == pytest.approx(d * math.cos(alpha), rel=1e-9)
    down, side = -frame[:, 2], frame[:, 1]
    assert abs(_wrap(math.atan2(perp @ side, perp @ down) - beta)) < 1e-9


@settings(max_examples=60, deadline=None)
@given(w=unit_vectors, alpha=alphas, beta=betas, d=distances)
def test_actuator_pose_is_the_composition_of_eqs_3_to_5(w, alpha, beta, d):
    """actuator_pose (written out in floats) = actuator_offset, actuator_axis and
    direction_angles composed, including a vertical heading."""
    p_c = np.array([0.01, -0.02, 0.03])
    for heading in (w, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])):
        pose = act.actuator_pose(p_c, heading, d, alpha, beta)
        r = act.actuator_offset(d, alpha, beta, heading)
        axis = act.actuator_axis(r, heading)
        np.testing.assert_allclose(pose.r, r, rtol=0, atol=1e-15)
        np.testing.assert_allclose(pose.p_actuator, p_c - r, rtol=0, atol=1e-15)
        np.testing.assert_allclose(pose.axis, axis, rtol=0, atol=1e-13)
        taz, tay = act.direction_angles(axis, "omega_a")
        # θ_az = atan2 of the axis's horizontal part ρ: a 1e-15 difference in the two
        # computations' components turns it by ≈ 1e-15/ρ (an axis within 6e-9 of the
        # vertical: ≈ 1e-11 rad, found by hypothesis)
        rho = math.hypot(axis[0], axis[1])
        assert abs(_wrap(pose.theta_az - taz)) < 1e-12 + 1e-15 / max(rho, 1e-300)
        assert pose.theta_ay == pytest.approx(tay, abs=1e-12)


def test_actuator_pose_rejects_bad_inputs_by_name():
    for args, name in [((0.0, 0.1, 0.0), "d"), ((0.15, math.nan, 0.0), "alpha"),
                       ((0.15, 0.1, math.inf), "beta")]:
        with pytest.raises(ValueError, match=name):
            act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], *args)
    with pytest.raises(ValueError, match="omega_dc"):
        act.actuator_pose(np.zeros(3), [0.0, 0.0, 0.0], 0.15, 0.1, 0.0)


def test_offset_at_the_operating_point_puts_the_actuator_above_and_ahead():
    pose = act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], 0.15, math.radians(10), 0.0)
    assert np.allclose(
        pose.p_actuator, [0.15 * math.sin(math.radians(10)), 0.0, 0.15 * math.cos(math.radians(10))]
    )
    assert np.allclose(pose.p_capsule - pose.p_actuator, pose.r)


@settings(max_examples=40, deadline=None)
@given(w=unit_vectors, alpha=alphas, beta=betas, d=distances)
def test_field_at_capsule_rotates_about_the_desired_axis(w, alpha, beta, d):
    """Eq. (3): with the actuator turning about ω̂_a, b_c stays ⊥ ω̂_dc and turns once
    about it per actuator revolution, in one sense (monotonic angle)."""
    p_c = np.array([0.01, -0.02, 0.03])
    pose = act.actuator_pose(p_c, w, d, alpha, beta)
    b = mg.dipole_field(p_c, pose.p_actuator, M_A * pose.moment_dir(THETA))
    bn = np.linalg.norm(b, axis=1)
    assert np.max(np.abs(b @ w) / bn) < 1e-10
    frame = act.heading_frame(w)
    angle = np.arctan2(b @ frame[:, 2], b @ frame[:, 1])
    steps = _wrap(np.diff(np.append(angle, angle[0])))
    assert abs(abs(np.sum(steps)) - 2 * math.pi) < 1e-9
    assert np.all(np.sign(steps) == np.sign(steps[0]))


def test_axis_formula_is_mahoney_abbott():
    """ω̂_a ∝ (3 r̂ r̂ᵀ − I) ω̂_dc; for r ⊥ ω̂_dc it is −ω̂_dc (the actuator counter-rotates)."""
    w = np.array([1.0, 0.0, 0.0])
    assert np.allclose(act.actuator_axis([0.0, 0.0, -0.15], w), -w)
    r = np.array([0.3, -0.1, -0.9])
    rh = r / np.linalg.norm(r)
    expect = (3 * np.outer(rh, rh) - np.eye(3)) @ w
    assert np.allclose(act.actuator_axis(r, w), expect / np.linalg.norm(expect))


# --------------------------------------------------------------------------
# Eq. (6): the capsule moment; eq. (7): the force and its split
# --------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(b=unit_vectors, w=unit_vectors)
def test_capsule_moment_is_the_projection_of_b(b, w):
    if abs(b @ w) > 0.99:
        return
    m = act.capsule_moment_dir(1e-3 * b, w)
    assert np.linalg.norm(m) == pytest.approx(1.0)
    assert abs(m @ w) < 1e-12
    assert m @ b > 0
    # in the plane of b and ω̂_c
    assert abs(np.cross(b, w) @ m) < 1e-12


@settings(max_examples=30, deadline=None)
@given(w=unit_vectors, alpha=alphas, beta=betas, d=distances)
def test_force_split_is_an_orthogonal_decomposition(w, alpha, beta, d):
    pose = act.actuator_pose(np.zeros(3), w, d, alpha, beta)
    s = act.force_split(pose, THETA[::10], M_A, M_C)
    n = pose.plane_normal()
    assert np.allclose(s.f_p + s.f_l + s.f_r, s.f, rtol=0, atol=1e-15)
    scale = np.max(np.linalg.norm(s.f, axis=1))
    assert np.max(np.linalg.norm(np.cross(s.f_p, w), axis=1)) < 1e-12 * scale
    assert np.max(np.linalg.norm(np.cross(s.f_l, n), axis=1)) < 1e-12 * scale
    assert np.max(np.abs(s.f_r @ w)) < 1e-12 * scale
    assert np.max(np.abs(s.f_r @ n)) < 1e-12 * scale
    # plane U contains r and ω̂_dc
    assert abs(n @ pose.r) < 1e-12 and abs(n @ w) < 1e-12


def test_force_split_force_is_the_numerical_gradient_of_mc_dot_b():
    pose = act.actuator_pose([0.02, 0.01, 0.0], [0.6, 0.8, 0.0], 0.13, math.radians(10), 0.3)
    t = np.radians([0.0, 37.0, 181.0, 250.0])
    s = act.force_split(pose, t, M_A, M_C)
    ma = M_A * pose.moment_dir(t)
    mc = M_C * s.m_capsule_dir
    h = 1e-6
    def mc_dot_b(x):
        return np.einsum("ij,ij->i", mc, mg.dipole_field(x, pose.p_actuator, ma))

    for j, e in enumerate(np.eye(3)):
        plus, minus = mc_dot_b(pose.p_capsule + h * e), mc_dot_b(pose.p_capsule - h * e)
        assert np.allclose((plus - minus) / (2 * h), s.f[:, j], rtol=1e-6, atol=1e-9)


def test_force_has_period_180_degrees_when_the_capsule_follows_the_field():
    """f is bilinear in (m_a, m_c) and m_c flips with m_a (eq. 6): f(θ + π) = f(θ)."""
    pose = act.actuator_pose(np.zeros(3), [0.3, -0.5, 0.2], 0.15, math.radians(25), 0.4)
    a = act.force_split(pose, THETA, M_A, M_C).f
    b = act.force_split(pose, THETA + math.pi, M_A, M_C).f
    assert np.allclose(a, b, rtol=1e-12, atol=1e-16)


@pytest.mark.parametrize("heading_deg", [0.0, 37.0, 145.0, 270.0])
@pytest.mark.parametrize("alpha_deg", [-30.0, 0.0, 10.0, 45.0])
@pytest.mark.parametrize("d", [0.1, 0.15, 0.25])
def test_lateral_force_vanishes_at_0_and_180_when_beta_is_zero(heading_deg, alpha_deg, d):
    """Paper, Fig. 2(e): with β = 0, f_l ≈ 0 at θ_ax = 0° and 180° (here: exactly)."""
    h = math.radians(heading_deg)
    pose = act.actuator_pose(np.zeros(3), [math.cos(h), math.sin(h), 0.0], d,
                             math.radians(alpha_deg), 0.0)
    s = act.force_split(pose, np.radians([0.0, 180.0, 45.0]), M_A, M_C)
    fl = np.linalg.norm(s.f_l, axis=1)
    scale = np.max(np.linalg.norm(s.f, axis=1))
    assert fl[0] < 1e-12 * scale and fl[1] < 1e-12 * scale
    assert fl[2] > 1e-3 * scale  # but not everywhere


def test_propulsive_force_nearly_constant_over_a_revolution():
    """Paper: ‖f_p‖ changes little with θ_ax (α = 10°, β = 0): under 10 % spread here,
    against ~100 % for f_l and ~50 % for f_r."""
    pose = act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], 0.15, math.radians(10), 0.0)
    s = act.force_split(pose, THETA, M_A, M_C)
    fp, fl, fr = (np.linalg.norm(v, axis=1) for v in (s.f_p, s.f_l, s.f_r))
    spread = [(np.max(v) - np.min(v)) / np.mean(v) for v in (fp, fl, fr)]
    assert spread[0] < 0.10
    assert spread[1] > 1.0 and spread[2] > 0.4
    # and it always pushes the capsule forward along the heading
    assert np.all(s.f @ pose.omega_dc > 0)


def test_force_split_omega_c_override():
    pose = act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], 0.15, math.radians(10), 0.0)
    wc = np.array([1.0, 0.2, 0.0])
    s = act.force_split(pose, THETA[:5], M_A, M_C, omega_c=wc)
    assert np.max(np.abs(s.m_capsule_dir @ (wc / np.linalg.norm(wc)))) < 1e-12


# --------------------------------------------------------------------------
# Degenerate inputs name the argument
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: act.actuator_pose(np.zeros(3), [0.0, 0.0, 0.0], 0.15, 0.1, 0.0), "omega_dc"),
        (lambda: act.actuator_pose(np.zeros(3), [np.nan, 0.0, 0.0], 0.15, 0.1, 0.0), "omega_dc"),
        (lambda: act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], 0.0, 0.1, 0.0), "d"),
        (lambda: act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], -0.1, 0.1, 0.0), "d"),
        (lambda: act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], np.inf, 0.1, 0.0), "d"),
        (lambda: act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], 0.1, np.nan, 0.0), "alpha"),
        (lambda: act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], 0.1, 0.0, np.inf), "beta"),
        (lambda: act.direction_angles([0.0, 0.0, 0.0], "heading"), "heading"),
        (lambda: act.capsule_moment_dir([0.0, 0.0, 1e-3], [0.0, 0.0, 2.0]), "omega_c"),
        (lambda: act.unit([1.0, 2.0], "thing"), "thing"),
    ],
)
def test_degenerate_inputs_raise_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


@pytest.mark.parametrize("alpha_deg", [90.0, -90.0])
def test_heading_parallel_to_r_leaves_plane_u_undefined(alpha_deg):
    pose = act.actuator_pose(np.zeros(3), [0.0, 1.0, 0.0], 0.15, math.radians(alpha_deg), 0.0)
    assert np.linalg.norm(np.cross(pose.r, pose.omega_dc)) < 1e-12 * 0.15
    with pytest.raises(ValueError, match="parallel"):
        pose.plane_normal()
    with pytest.raises(ValueError, match="parallel"):
        act.force_split(pose, [0.0], M_A, M_C)


@pytest.mark.parametrize(("kw", "name"), [({"m_actuator": 0.0}, "m_actuator"),
                                          ({"m_capsule": -1.0}, "m_capsule")])
def test_force_split_rejects_bad_moments(kw, name):
    pose = act.actuator_pose(np.zeros(3), [1.0, 0.0, 0.0], 0.15, 0.1, 0.0)
    args = {"m_actuator": M_A, "m_capsule": M_C} | kw
    with pytest.raises(ValueError, match=name):
        act.force_split(pose, [0.0], **args)
