"""Consistency checks of core.magnetics: independent computations must agree.

* field vs magpylib's Dipole and (exactly) its uniformly magnetized Sphere;
* the ring's dipole approximation error, reported and bounded honestly;
* gradient vs finite differences of the field, symmetric and traceless;
* force vs the numerical gradient of m·B, vs G·m, vs magpylib's getFT, Newton's third law;
* torque = m × B;
* broadcasting over batch shapes (hypothesis), scaling laws, input checks.
* the kernel of offsets: the field against the gradient of the scalar potential, the
  tensor against the Hessian of 1/r (symmetric, traceless, D m = B), analytic on-axis
  and equatorial values, the Jacobians against finite differences, batches over frames,
  ``out=`` buffers, |B|² and the force.
"""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from core import magnetics as mg

RNG_SEED = 20240607


def _random_dirs(n: int, seed: int = RNG_SEED) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _rel(a, b) -> np.ndarray:
    """Per-row relative difference |a − b| / |b|."""
    return np.linalg.norm(np.asarray(a) - b, axis=-1) / np.linalg.norm(b, axis=-1)


# --------------------------------------------------------------------------
# Field against magpylib
# --------------------------------------------------------------------------


def test_field_matches_magpylib_dipole():
    rng = np.random.default_rng(RNG_SEED)
    p_src = np.array([0.01, -0.02, 0.15])
    m = np.array([3.0, -40.0, 52.0])
    pts = rng.uniform(-0.3, 0.3, size=(500, 3))
    ref = magpy.misc.Dipole(position=p_src, moment=m).getB(pts)
    ours = mg.dipole_field(pts, p_src, m)
    # magpylib uses the CODATA μ0 (differs from 4π·1e-7 by ~1e-10 relative)
    assert np.max(_rel(ours, ref)) < 1e-9


def test_actuator_sphere_is_exactly_a_dipole_outside():
    """A uniformly magnetized sphere's outside field is exactly that of a dipole of
    moment B_r·V/μ0; magpylib computes the sphere in closed form, independently."""
    spec = mg.ACTUATOR_N42_SPHERE_50MM
    direction = np.array([0.36, -0.48, 0.8])
    sphere = magpy.magnet.Sphere(diameter=0.05, polarization=spec.remanence_T * direction)
    radius = 0.025
    dirs = _random_dirs(400)
    dist = np.random.default_rng(1).uniform(radius * 1.0001, 0.5, size=(400, 1))
    pts = dirs * dist
    ref = sphere.getB(pts)
    ours = mg.dipole_field(pts, np.zeros(3), spec.moment * direction)
    assert np.max(_rel(ours, ref)) < 1e-9


def test_ring_dipole_approximation_error_is_reported(record_property, capsys):
    """The capsule's diametric ring is *not* a dipole; at 5 cm the error is below 1 %.

    The numbers are printed and recorded (junit property ``ring_dipole_max_rel_error_*``),
    not hidden: run ``pytest -s -k ring_dipole`` to see them.
    """
    spec = mg.CAPSULE_N38SH_RING
    ring = magpy.magnet.CylinderSegment(
        dimension=(0.009 / 2, 0.0128 / 2, 0.015, 0.0, 360.0),  # r_in, r_out, h (m), φ (deg)
        polarization=(spec.remanence_T, 0.0, 0.0),  # diametric: ⊥ the ring axis (z)
    )
    dirs = _random_dirs(2000)
    errors = {}
    for dist in (0.03, 0.05, 0.10, 0.15):
        pts = dirs * dist
        err = _rel(mg.dipole_field(pts, np.zeros(3), [spec.moment, 0.0, 0.0]), ring.getB(pts))
        errors[dist] = float(np.max(err))
        record_property(f"ring_dipole_max_rel_error_{dist * 100:g}cm", errors[dist])
    with capsys.disabled():
        print("\nring vs dipole, max relative field error over 2000 directions: " + ", ".join(
            f"{d * 100:g} cm: {e * 100:.3f} %" for d, e in errors.items()))
    assert errors[0.05] < 0.01  # measured ≈ 0.76 %
    assert errors[0.15] < 0.0015  # operating distance: ≈ 0.1 %
    # the error is a higher multipole: it falls off roughly as 1/r² relative to the dipole
    assert errors[0.03] > errors[0.05] > errors[0.10] > errors[0.15]
    assert 0.5 < errors[0.05] / errors[0.10] / 4.0 < 1.5


# --------------------------------------------------------------------------
# Gradient, force, torque
# --------------------------------------------------------------------------


def _fd_jacobian(fun, x: np.ndarray, h: float) -> np.ndarray:
    """Central-difference Jacobian J[..., i, j] = ∂fun_i/∂x_j for x (n, 3)."""
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.fixture
def configs():
    rng = np.random.default_rng(7)
    n = 50
    p_src = rng.uniform(-0.1, 0.1, size=(n, 3))
    p_obs = p_src + _random_dirs(n, 3) * rng.uniform(0.05, 0.3, size=(n, 1))
    m_src = rng.normal(size=(n, 3)) * 50
    m_obs = rng.normal(size=(n, 3))
    return p_src, p_obs, m_src, m_obs


def test_gradient_matches_finite_differences(configs):
    p_src, p_obs, m_src, _ = configs
    g = mg.dipole_field_gradient(p_obs, p_src, m_src)
    fd = _fd_jacobian(lambda x: mg.dipole_field(x, p_src, m_src), p_obs, 1e-6)
    scale = np.max(np.abs(g), axis=(-1, -2), keepdims=True)
    assert np.max(np.abs(g - fd) / scale) < 1e-6


def test_gradient_symmetric_and_traceless(configs):
    p_src, p_obs, m_src, _ = configs
    g = mg.dipole_field_gradient(p_obs, p_src, m_src)
    scale = np.max(np.abs(g))
    assert np.max(np.abs(g - np.swapaxes(g, -1, -2))) < 1e-12 * scale
    assert np.max(np.abs(np.trace(g, axis1=-2, axis2=-1))) < 1e-12 * scale


def test_force_is_gradient_of_m_dot_b(configs):
    """F = ∇(m_d · B_src) at p_d with m_d held fixed (paper eq. 7)."""
    p_src, p_obs, m_src, m_obs = configs
    f = mg.dipole_force(p_src, m_src, p_obs, m_obs)

    def energy_like(x):
        return np.einsum("...i,...i->...", m_obs, mg.dipole_field(x, p_src, m_src))

    h = 1e-6
    fd = np.stack(
        [(energy_like(p_obs + h * e) - energy_like(p_obs - h * e)) / (2 * h) for e in np.eye(3)],
        axis=-1,
    )
    assert np.max(_rel(f, fd)) < 1e-6


def test_force_equals_gradient_times_moment(configs):
    p_src, p_obs, m_src, m_obs = configs
    f = mg.dipole_force(p_src, m_src, p_obs, m_obs)
    g = mg.dipole_field_gradient(p_obs, p_src, m_src)
    gm = np.einsum("...ji,...j->...i", g, m_obs)  # (∇B)ᵀ m; G is symmetric anyway
    assert np.max(_rel(f, gm)) < 1e-12


def test_force_newtons_third_law(configs):
    p_src, p_obs, m_src, m_obs = configs
    f_on_obs = mg.dipole_force(p_src, m_src, p_obs, m_obs)
    f_on_src = mg.dipole_force(p_obs, m_obs, p_src, m_src)
    assert np.max(_rel(f_on_src, -f_on_obs)) < 1e-12


def test_force_and_torque_match_magpylib_getft():
    """magpylib's getFT differentiates its own field numerically: an independent check."""
    p_a = np.array([0.02, 0.0, 0.15])
    m_a = np.array([0.0, 30.0, 60.0])
    p_c = np.array([0.0, 0.01, 0.0])
    m_c = np.array([0.9, 0.2, -0.1])
    src = magpy.misc.Dipole(position=p_a, moment=m_a)
    tgt = magpy.misc.Dipole(position=p_c, moment=m_c)
    force, torque = magpy.getFT(src, tgt)
    ours_f = mg.dipole_force(p_a, m_a, p_c, m_c)
    ours_t = mg.dipole_torque(m_c, mg.dipole_field(p_c, p_a, m_a))
    assert np.linalg.norm(ours_f - force) / np.linalg.norm(ours_f) < 1e-6
    assert np.linalg.norm(ours_t - torque) / np.linalg.norm(ours_t) < 1e-6


def test_torque_is_cross_product(configs):
    p_src, p_obs, m_src, m_obs = configs
    b = mg.dipole_field(p_obs, p_src, m_src)
    t = mg.dipole_torque(m_obs, b)
    assert np.allclose(t, np.cross(m_obs, b), rtol=0, atol=1e-15)
    scale = np.linalg.norm(m_obs, axis=1) * np.linalg.norm(b, axis=1)
    assert np.max(np.abs(np.einsum("ij,ij->i", t, m_obs)) / scale) < 1e-12
    assert np.max(np.abs(np.einsum("ij,ij->i", t, b)) / scale) < 1e-12
    # a moment aligned with the field feels no torque
    assert np.max(np.abs(mg.dipole_torque(b, b))) == 0.0


def test_torque_is_minus_derivative_of_energy_wrt_rotation():
    """τ · n̂ = −dU/dφ for a rotation of m by φ about n̂, U = −m·B."""
    b = mg.dipole_field([0.0, 0.0, 0.0], [0.03, 0.01, 0.14], [10.0, -5.0, 60.0])
    m = np.array([0.5, 0.6, -0.2])
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    h = 1e-6

    def energy(phi):
        # Rodrigues rotation of m about n by phi
        mr = m * math.cos(phi) + np.cross(n, m) * math.sin(phi) + n * (n @ m) * (1 - math.cos(phi))
        return -mr @ b

    d_energy = (energy(h) - energy(-h)) / (2 * h)
    assert mg.dipole_torque(m, b) @ n == pytest.approx(-d_energy, rel=1e-6)


# --------------------------------------------------------------------------
# Analytic values and scaling
# --------------------------------------------------------------------------


def test_on_axis_and_equatorial_values():
    m, r = 2.5, 0.1
    axial = mg.dipole_field([0.0, 0.0, r], [0.0, 0.0, 0.0], [0.0, 0.0, m])
    equatorial = mg.dipole_field([r, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, m])
    k = mg.MU0 / (4 * math.pi)
    assert np.allclose(axial, [0.0, 0.0, 2 * k * m / r**3], rtol=1e-14, atol=0)
    assert np.allclose(equatorial, [0.0, 0.0, -k * m / r**3], rtol=1e-14, atol=0)


def test_scaling_laws(configs):
    p_src, p_obs, m_src, m_obs = configs
    lam = 1.7
    b = mg.dipole_field(p_obs, p_src, m_src)
    r = p_obs - p_src
    assert np.allclose(mg.dipole_field(p_src + lam * r, p_src, m_src), b / lam**3, rtol=1e-12)
    assert np.allclose(mg.dipole_field(p_obs, p_src, lam * m_src), lam * b, rtol=1e-12)
    f = mg.dipole_force(p_src, m_src, p_obs, m_obs)
    f_far = mg.dipole_force(p_src, m_src, p_src + lam * r, m_obs)
    assert np.allclose(f_far, f / lam**4, rtol=1e-12)


def test_preset_moments():
    a = mg.ACTUATOR_N42_SPHERE_50MM
    c = mg.CAPSULE_N38SH_RING
    assert a.moment == pytest.approx(a.remanence_T * math.pi * 0.05**3 / 6 / mg.MU0, rel=1e-12)
    assert a.moment == pytest.approx(67.7, abs=0.05)  # DESIGN.md
    ring_v = math.pi / 4 * (0.0128**2 - 0.009**2) * 0.015
    assert c.moment == pytest.approx(c.remanence_T * ring_v / mg.MU0, rel=1e-12)
    assert c.moment == pytest.approx(0.93, abs=0.005)  # DESIGN.md


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: mg.sphere_volume(0.0), "diameter_m"),
        (lambda: mg.ring_volume(0.01, 0.02, 0.01), "inner_diameter_m"),
        (lambda: mg.ring_volume(0.02, 0.01, -1.0), "length_m"),
        (lambda: mg.dipole_field([0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]), "p_obs"),
        (lambda: mg.dipole_force([0.0, 0.0, 0.0], [1.0, 0.0], [0.0, 0.0, 1.0], [0, 0, 1]), "m_src"),
        (lambda: mg.dipole_torque([1.0, 0.0, 0.0], 3.0), "b"),
    ],
)
def test_bad_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


# --------------------------------------------------------------------------
# Broadcasting (hypothesis over batch shapes)
# --------------------------------------------------------------------------

batch_shapes = hnp.array_shapes(min_dims=0, max_dims=3, min_side=1, max_side=4)


@settings(max_examples=40, deadline=None)
@given(
    shapes=hnp.mutually_broadcastable_shapes(num_shapes=4, min_dims=0, max_dims=3, max_side=3),
    seed=st.integers(0, 2**32 - 1),
)
def test_broadcasting_matches_elementwise(shapes, seed):
    """Every function broadcasts its (..., 3) inputs and equals the per-element result."""
    rng = np.random.default_rng(seed)
    s_obs, s_src, s_m, s_md = (tuple(s) + (3,) for s in shapes.input_shapes)
    p_src = rng.uniform(-0.05, 0.05, size=s_src)
    p_obs = rng.uniform(0.1, 0.2, size=s_obs)  # always ≥ 5 cm away from every source
    m = rng.normal(size=s_m)
    md = rng.normal(size=s_md)
    out_shape = tuple(shapes.result_shape) + (3,)

    b = mg.dipole_field(p_obs, p_src, m)
    g = mg.dipole_field_gradient(p_obs, p_src, m)
    f = mg.dipole_force(p_src, m, p_obs, md)
    t = mg.dipole_torque(md, b)
    field_shape = np.broadcast_shapes(s_obs, s_src, s_m)  # md does not enter the field
    assert b.shape == field_shape
    assert g.shape == field_shape + (3,)
    assert f.shape == out_shape
    assert t.shape == out_shape

    po, ps, mm, mmd = (np.broadcast_to(a, out_shape) for a in (p_obs, p_src, m, md))
    bb = np.broadcast_to(b, out_shape)
    gg = np.broadcast_to(g, out_shape + (3,))
    for idx in np.ndindex(*shapes.result_shape):
        b1 = mg.dipole_field(po[idx], ps[idx], mm[idx])
        assert b1.shape == (3,)
        assert np.allclose(bb[idx], b1, rtol=1e-12, atol=0)
        assert np.allclose(gg[idx], mg.dipole_field_gradient(po[idx], ps[idx], mm[idx]),
                           rtol=1e-12, atol=1e-300)
        assert np.allclose(t[idx], np.cross(mmd[idx], b1), rtol=1e-12, atol=1e-300)
        assert np.allclose(f[idx], mg.dipole_force(ps[idx], mm[idx], po[idx], mmd[idx]),
                           rtol=1e-12, atol=1e-300)


@settings(max_examples=20, deadline=None)
@given(shape=batch_shapes)
def test_field_of_n_points_shape(shape):
    pts = np.full(shape + (3,), 0.1)
    assert mg.dipole_field(pts, np.zeros(3), [0.0, 0.0, 1.0]).shape == shape + (3,)


# --------------------------------------------------------------------------
# The kernel (functions of the offsets r = p_obs − p_src) against independent
# computations: the scalar potential, the Hessian of 1/r, analytic values
# --------------------------------------------------------------------------


@pytest.fixture
def offsets():
    """Offsets (60, 3) m, 3–30 cm long, and moments (60, 3) A·m²."""
    rng = np.random.default_rng(11)
    r = _random_dirs(60, 5) * rng.uniform(0.03, 0.3, size=(60, 1))
    return r, rng.normal(size=(60, 3))


def _close(a, b, rel: float) -> None:
    """|a − b| ≤ rel · max|b| everywhere (relative to the array's scale: components that
    cancel to near zero carry the absolute rounding of the large ones)."""
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * np.max(np.abs(b)))


def _fd_gradient(fun, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Central differences ∂fun/∂x_j (..., 3) of a scalar fun of x (..., 3), step h (...,)."""
    out = np.empty(x.shape)
    for j in range(3):
        e = np.zeros(x.shape)
        e[..., j] = h
        out[..., j] = (fun(x + e) - fun(x - e)) / (2 * h)
    return out


def test_mu0_over_4pi_is_the_one_constant():
    assert mg.MU0_OVER_4PI == mg.MU0 / (4 * math.pi)
    assert mg.MU0_OVER_4PI == pytest.approx(1e-7, rel=1e-15)


def test_kernel_field_is_minus_the_gradient_of_the_scalar_potential(offsets):
    """B = −μ0 ∇ψ with ψ = m·r / (4π r³) outside the source (not the field formula)."""
    r, m = offsets
    k = mg.MU0_OVER_4PI

    def potential(x):
        return k * np.einsum("ni,ni->n", m, x) / np.linalg.norm(x, axis=1) ** 3

    h = 1e-5 * np.linalg.norm(r, axis=1)
    fd = -_fd_gradient(potential, r, h)
    b = mg.dipole_field_at(r, m)
    assert np.max(_rel(b, fd)) < 1e-8
    np.testing.assert_array_equal(b, mg.dipole_field(r, np.zeros(3), m))


def test_kernel_tensor_is_the_hessian_of_one_over_r(offsets):
    """D = μ0/4π ∇∇(1/r), by second differences of 1/r; symmetric, traceless, D m = B."""
    r, m = offsets
    d = mg.dipole_tensor_at(r)
    h = (1e-4 * np.linalg.norm(r, axis=1))[:, None]
    hess = np.empty((len(r), 3, 3))
    for i in range(3):
        for j in range(3):
            ei = np.zeros(3)
            ej = np.zeros(3)
            ei[i], ej[j] = 1.0, 1.0

            def f(x):
                return 1.0 / np.linalg.norm(x, axis=1)

            hess[:, i, j] = (f(r + h * (ei + ej)) - f(r + h * (ei - ej)) - f(r - h * (ei - ej))
                             + f(r - h * (ei + ej))) / (4 * h[:, 0] ** 2)
    scale = np.max(np.abs(d), axis=(1, 2))
    assert np.max(np.abs(d - mg.MU0_OVER_4PI * hess).max(axis=(1, 2)) / scale) < 1e-6
    _close(d, np.swapaxes(d, 1, 2), 1e-15)
    assert np.max(np.abs(np.trace(d, axis1=1, axis2=2)) / scale) < 1e-14
    assert np.max(_rel(np.einsum("nij,nj->ni", d, m), mg.dipole_field_at(r, m))) < 1e-14


def test_kernel_on_axis_and_equatorial_values():
    """At r = d ẑ: D = μ0/(4π d³) diag(−1, −1, 2); for m = m ẑ, B = 2 μ0 m/(4π d³) ẑ and
    G = 3 μ0 m/(4π d⁴) diag(1, 1, −2) (∂B_z/∂z = −6 μ0 m/(4π d⁴)); at r = d x̂ the field
    is −μ0 m/(4π d³) ẑ."""
    k, d, m = mg.MU0_OVER_4PI, 0.08, 0.93
    axial = np.array([0.0, 0.0, d])
    mz = np.array([0.0, 0.0, m])
    np.testing.assert_allclose(mg.dipole_tensor_at(axial), k / d**3 * np.diag([-1.0, -1.0, 2.0]),
                               rtol=1e-15, atol=1e-22)
    np.testing.assert_allclose(mg.dipole_field_at(axial, mz), [0.0, 0.0, 2 * k * m / d**3],
                               rtol=1e-15, atol=0)
    np.testing.assert_allclose(mg.dipole_gradient_at(axial, mz),
                               3 * k * m / d**4 * np.diag([1.0, 1.0, -2.0]), rtol=1e-15, atol=1e-20)
    np.testing.assert_allclose(mg.dipole_field_at(np.array([d, 0.0, 0.0]), mz),
                               [0.0, 0.0, -k * m / d**3], rtol=1e-15, atol=1e-22)
    b, jp, jm = mg.dipole_jacobians_at(axial, mz)
    np.testing.assert_allclose(b, [0.0, 0.0, 2 * k * m / d**3], rtol=1e-15, atol=0)
    np.testing.assert_allclose(jp, -3 * k * m / d**4 * np.diag([1.0, 1.0, -2.0]), rtol=1e-15,
                               atol=1e-20)


def test_kernel_jacobians_match_finite_differences(offsets):
    """∂B/∂p_src and ∂B/∂m of dipole_jacobians_at against central differences of the
    field; the moment block in a basis E is D E; ``scale`` scales all three."""
    r, m = offsets
    b, jp, jm = mg.dipole_jacobians_at(r, m)
    _close(b, mg.dipole_field_at(r, m), 1e-14)
    h = 1e-6 * np.linalg.norm(r, axis=1, keepdims=True)
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1.0
        # moving the source by +h e_j is the offset moving by −h e_j
        fd_p = (mg.dipole_field_at(r - h * e, m) - mg.dipole_field_at(r + h * e, m)) / (2 * h)
        scale = np.abs(jp).max(axis=(1, 2))[:, None]
        assert np.max(np.abs(jp[:, :, j] - fd_p) / scale) < 1e-7
        fd_m = (mg.dipole_field_at(r, m + e) - mg.dipole_field_at(r, m - e)) / 2.0
        _close(jm[:, :, j], fd_m, 1e-9)
    _close(jp, -mg.dipole_gradient_at(r, m), 1e-14)
    basis = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 2)))[0]
    _, _, jme = mg.dipole_jacobians_at(r, m, basis=basis)
    _close(jme, jm @ basis, 1e-14)
    w = np.random.default_rng(4).uniform(0.5, 2.0, len(r))
    for scaled, plain in zip(mg.dipole_jacobians_at(r, m, w), (b, jp, jm), strict=True):
        extra = (slice(None),) + (None,) * (plain.ndim - 1)
        _close(scaled, w[extra] * plain, 1e-14)
    _close(mg.dipole_tensor_at(r, w), w[:, None, None] * jm, 1e-14)


def test_kernel_batches_over_frames_as_the_self_calibration_does():
    """Sensors (n, 3) against T frames of source position and moment, in one call
    (r (T, n, 3), m (T, 1, 3)), equals the frames one at a time."""
    rng = np.random.default_rng(5)
    s = rng.uniform(-0.2, 0.2, (12, 3)) * [1, 1, 0]
    p = rng.uniform(-0.1, 0.1, (4, 3)) + [0, 0, 0.1]
    m = rng.normal(size=(4, 3))
    batch = mg.dipole_jacobians_at(s[None] - p[:, None], m[:, None])
    assert [a.shape for a in batch] == [(4, 12, 3), (4, 12, 3, 3), (4, 12, 3, 3)]
    for t in range(4):
        for got, one in zip(batch, mg.dipole_jacobians_at(s - p[t], m[t]), strict=True):
            _close(got[t], one, 1e-14)
    b2 = mg.dipole_field_sq_at(s[None] - p[:, None], m[:, None])
    np.testing.assert_allclose(b2, np.sum(batch[0] ** 2, axis=-1), rtol=1e-13)


def test_kernel_writes_into_the_given_buffers(offsets):
    """``out=`` returns the given arrays, filled with what an allocating call returns;
    a strided view of a larger matrix is a valid buffer."""
    r, m = offsets
    n = len(r)
    ref_b, ref_jp, ref_d = mg.dipole_jacobians_at(r, m)
    big = np.full((n, 3, 7), np.nan)
    ob = np.empty((n, 3))
    got = mg.dipole_jacobians_at(r, m, out=(ob, big[:, :, 0:3], big[:, :, 3:6]))
    assert got[0] is ob and np.shares_memory(got[1], big) and np.shares_memory(got[2], big)
    np.testing.assert_array_equal(ob, ref_b)
    np.testing.assert_array_equal(big[:, :, 0:3], ref_jp)
    np.testing.assert_array_equal(big[:, :, 3:6], ref_d)
    assert np.isnan(big[:, :, 6]).all()  # nothing written beyond the views
    for fn, args, ref in ((mg.dipole_field_at, (r, m), ref_b),
                          (mg.dipole_gradient_at, (r, m), -ref_jp),
                          (mg.dipole_tensor_at, (r,), ref_d)):
        buf = np.empty(ref.shape)
        assert fn(*args, out=buf) is buf
        _close(buf, ref, 1e-14)


def test_kernel_field_sq_and_force(offsets):
    """|B|² without the field vector; the force on m_dst is G(r, m_src) m_dst."""
    r, m = offsets
    md = np.random.default_rng(6).normal(size=m.shape)
    b = mg.dipole_field_at(r, m)
    np.testing.assert_allclose(mg.dipole_field_sq_at(r, m), np.sum(b * b, axis=1), rtol=1e-13)
    one = mg.dipole_field_sq_at(r, m[0])
    np.testing.assert_allclose(one, np.sum(mg.dipole_field_at(r, m[0]) ** 2, axis=1), rtol=1e-13)
    f = mg.dipole_force_at(r, m, md)
    _close(f, np.einsum("nij,nj->ni", mg.dipole_gradient_at(r, m), md), 1e-14)
    np.testing.assert_array_equal(f, mg.dipole_force(np.zeros(3), m, r, md))
    # Newton's third law, to rounding: the force on the source is the opposite one
    _close(mg.dipole_force_at(-r, md, m), -f, 1e-15)
