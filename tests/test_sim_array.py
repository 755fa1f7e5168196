"""Simulated magnetometer array: ring field vs magpylib, sensor model, interface."""

from __future__ import annotations

import numpy as np
import pytest

from core.localization.localizer import ring_model_rel_error
from core.magnetics import CAPSULE_N38SH_RING, dipole_field
from hardware.base import MagnetometerArray, StaleFrame
from hardware.sim.array import (
    ArrayErrors,
    RingGeometry,
    SimMagnetometerArray,
    ring_field,
    ring_l2_field,
    ring_quadrature,
    ring_shape_moment,
    ring_tensor,
)
from hardware.sim.sources import FieldSources

OD, ID, L = 0.0128, 0.009, 0.015
M = CAPSULE_N38SH_RING.moment


def _dirs(n, seed=0):
    d = np.random.default_rng(seed).standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1)[:, None]


@pytest.mark.parametrize("dist", [0.02, 0.03, 0.05, 0.1])
def test_ring_field_matches_magpylib(dist):
    magpy = pytest.importorskip("magpylib")
    br = CAPSULE_N38SH_RING.remanence_T
    # diametric magnetization along local x; our ring: axis z, moment along x
    ring = magpy.magnet.CylinderSegment(polarization=(br, 0, 0),
                                        dimension=(ID / 2, OD / 2, L, 0, 360))
    obs = _dirs(200) * dist
    ref = ring.getB(obs)
    b = ring_field(obs, [0, 0, 0], [0, 0, 1], [M, 0, 0], OD, ID, L)
    rel = np.linalg.norm(b - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert rel.max() < (2e-4 if dist < 0.03 else 1e-5)


def test_ring_field_is_rotation_and_translation_covariant():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [0.3, -0.7, 1.1]).as_matrix()
    c = np.array([0.01, -0.02, 0.05])
    obs = _dirs(50, 1) * 0.04
    b_local = ring_field(obs, [0, 0, 0], [0, 0, 1], [0, M, 0], OD, ID, L)
    b_world = ring_field(c + obs @ R.T, c, R @ [0, 0, 1], R @ [0, M, 0], OD, ID, L)
    # equal up to the quadrature's φ-discretization (its nodes turn with the frame)
    np.testing.assert_allclose(b_world, b_local @ R.T, rtol=0, atol=1e-6 * np.abs(b_local).max())


def test_ring_tends_to_its_dipole_and_the_error_bound_holds():
    for dist in (0.02, 0.03, 0.05, 0.08, 0.15, 0.3):
        obs = _dirs(300, 2) * dist
        b = ring_field(obs, [0, 0, 0], [0, 0, 1], [M, 0, 0], OD, ID, L)
        d = dipole_field(obs, [0, 0, 0], [M, 0, 0])
        rel = np.linalg.norm(b - d, axis=1) / np.linalg.norm(d, axis=1)
        # the localizer's ring-model error term bounds the true model error
        assert rel.max() <= ring_model_rel_error(dist, L)
    assert rel.max() < 1e-3  # at 0.3 m


def test_ring_tensor_is_the_ring_field_per_unit_moment():
    obs = _dirs(40, 3) * 0.05
    c, axis = np.array([0.002, -0.001, 0.003]), np.array([0.6, 0.8, 0.0])
    t = ring_tensor(obs, c, axis, OD, ID, L)
    for m in (np.array([0.0, 0.0, M]), np.array([0.8 * M, -0.6 * M, 0.0])):
        np.testing.assert_allclose(t @ m, ring_field(obs, c, axis, m, OD, ID, L),
                                   rtol=1e-12, atol=1e-15)


def test_the_rings_l2_term_is_the_hessian_of_its_shape_potential_and_most_of_the_rest():
    """B₂ = K (q₂/V) ∇∇f·m, f = (3u² − r²)/(2r⁵): the closed-form Hessian against finite
    differences of f, and against the quadrature ring: what is left of ring − dipole
    after B₂ is a small part of it (the l = 4 term, falling faster with distance)."""
    q2 = ring_shape_moment(OD, ID, L)
    assert q2 == pytest.approx(L**2 / 12 - ((OD / 2) ** 2 + (ID / 2) ** 2) / 4)
    a = np.array([0.36, 0.48, 0.8])
    c = np.array([0.001, -0.002, 0.0])

    def f(x):
        d = x - c
        r2 = d @ d
        return (3 * (a @ d) ** 2 - r2) / (2 * r2**2.5)

    x0, h = np.array([0.03, -0.02, 0.05]), 1e-4
    hess = np.empty((3, 3))
    for i, ei in enumerate(np.eye(3) * h):
        for j, ej in enumerate(np.eye(3) * h):
            hess[i, j] = (f(x0 + ei + ej) - f(x0 + ei - ej) - f(x0 - ei + ej)
                          + f(x0 - ei - ej)) / (4 * h * h)
    for m in np.eye(3) * M:
        b = ring_l2_field(x0[None, :], c, a, m, q2)[0]
        np.testing.assert_allclose(b, 1e-7 * q2 * hess @ m, rtol=2e-4)  # FD: O((h/r)²)
    for dist in (0.06, 0.08, 0.12, 0.2):  # the rest falls as 1/r² relative: ≈ 5e-4 m²/r²
        part = 6e-4 / dist**2
        obs = _dirs(300, 4) * dist
        for m in ([M, 0, 0], [0, 0, M]):
            ring = ring_field(obs, [0, 0, 0], [0, 0, 1], m, OD, ID, L)
            corr = ring - dipole_field(obs, [0, 0, 0], m)
            rest = corr - ring_l2_field(obs, [0, 0, 0], [0, 0, 1], m, q2)
            assert np.abs(rest).max() < part * np.abs(corr).max(), (dist, m)
            both = ring_l2_field(obs, [0, 0, 0], [0, 0, 1], m, q2, with_dipole=True)
            np.testing.assert_allclose(both, ring - rest, rtol=1e-10, atol=1e-18)


@pytest.mark.parametrize("height, bound", [(0.06, 0.1e-6), (0.08, 0.015e-6)])
def test_the_cached_ring_correction_is_off_by_less_than_an_lsb(height, bound):
    """Within the cache's tolerances (2 mm and 25 mrad together) of the pose it was
    computed at, the array's field differs from a fresh ring evaluation by < 0.1 µT with
    the capsule 6 cm above the sensors (the lowest tube height; the LSB is 0.15 µT, the
    noise 0.6 µT) and < 0.015 µT at the nominal 8 cm."""
    rng = np.random.default_rng(5)
    state = {}

    def src():
        return FieldSources(t=0.0, capsule_position=state["c"], capsule_axis=state["a"],
                            capsule_moment=state["m"], actuator_position=np.zeros(3),
                            actuator_moment=np.zeros(3), capsule_present=True)

    def unit():
        return _dirs(1, int(rng.integers(1_000_000)))[0]

    arr = SimMagnetometerArray(src, errors=ArrayErrors.ideal())
    tol_p, tol_a = arr.RING_CACHE_POS_M, arr.RING_CACHE_AXIS_RAD
    for _ in range(30):
        c0 = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), height])
        a0 = unit()
        state.update(c=c0, a=a0, m=M * unit())
        arr._ring_cache = None
        arr.true_field(src())  # fills the cache at (c0, a0)
        da = np.cross(a0, unit())
        state["c"] = c0 + 0.999 * tol_p * unit()
        state["a"] = a0 + 0.99 * tol_a * da / np.linalg.norm(da)
        b = arr.true_field(src())
        assert np.allclose(arr._ring_cache[0], c0)  # served from the cache
        fresh = (ring_field(arr.sensor_positions, state["c"], state["a"], state["m"], OD, ID,
                            L) + arr.earth_field_T)
        assert np.abs(b - fresh).max() < bound


def test_quadrature_weights_and_geometry_checks():
    nodes, w = ring_quadrature(OD, ID, L)
    assert np.isclose(w.sum(), 1.0)
    r = np.hypot(nodes[:, 0], nodes[:, 1])
    assert np.all((r > ID / 2) & (r < OD / 2)) and np.all(np.abs(nodes[:, 2]) < L / 2)
    with pytest.raises(ValueError, match="id"):
        RingGeometry(od=0.01, id=0.02)


def _src(t=0.0, present=True, pa=(0.0, 0.0, 0.2), ma=(0.0, 0.0, 0.0)):
    return FieldSources(t, np.array([0.01, 0.0, 0.05]), np.array([1.0, 0, 0]),
                        np.array([0.0, M, 0.0]), np.array(pa, float), np.array(ma, float),
                        present)


def test_frames_follow_the_sources_and_the_sensor_model():
    state = {"t": 0.0}
    arr = SimMagnetometerArray(lambda: _src(state["t"]), errors=ArrayErrors.ideal(), seed=1)
    assert isinstance(arr, MagnetometerArray)
    f1 = arr.read_frame()
    state["t"] = 0.01
    f2 = arr.read_frame()
    assert (f1.seq, f2.seq) == (1, 2) and f2.t == 0.01
    assert f1.readings.shape == (80, 3) and f1.valid.all()
    expect = arr.true_field(_src())
    np.testing.assert_allclose(f1.readings, expect, rtol=0, atol=1e-15)
    # ideal sensors: earth field + the capsule's ring, nothing else
    ring = ring_field(arr.sensor_positions, [0.01, 0, 0.05], [1, 0, 0], [0, M, 0], OD, ID, L)
    np.testing.assert_allclose(expect - arr.earth_field_T, ring, atol=1e-15)
    assert arr.period == 0.01
    np.testing.assert_array_equal(arr.calibration.gain, np.broadcast_to(np.eye(3), (80, 3, 3)))


def test_gain_offset_quantization_and_background():
    e = ArrayErrors(noise_T=0.0)
    arr = SimMagnetometerArray(lambda: _src(present=False), errors=e, seed=4)
    f = arr.read_frame()  # no magnet at all: the background
    np.testing.assert_allclose(f.readings, arr.background(), atol=e.lsb_T / 2 + 1e-15)
    q = f.readings / e.lsb_T
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    assert np.abs(f.readings).max() < e.offset_max_T + 1e-4
    g = arr._truth.gain
    assert 0.002 < np.std(np.diagonal(g, axis1=1, axis2=2)) < 0.02


def test_saturation_clips_and_flags_sensors():
    # actuator 5 cm above sensor 0: far beyond the ±4912 µT range there
    from core.layout import grid_positions

    s0 = grid_positions()[0]
    arr = SimMagnetometerArray(lambda: _src(pa=s0 + [0, 0, 0.05], ma=(0, 0, 67.7)),
                               errors=ArrayErrors(noise_T=0.0), seed=0)
    f = arr.read_frame()
    assert not f.valid[0]
    assert np.abs(f.readings).max() <= 4912e-6
    assert f.valid.sum() > 60


def test_dead_sensors_and_determinism():
    e = ArrayErrors(dead=(3, 7))
    a1 = SimMagnetometerArray(lambda: _src(), errors=e, seed=9)
    a2 = SimMagnetometerArray(lambda: _src(), errors=e, seed=9)
    a3 = SimMagnetometerArray(lambda: _src(), errors=e, seed=10)
    f1, f2, f3 = a1.read_frame(), a2.read_frame(), a3.read_frame()
    np.testing.assert_array_equal(f1.readings, f2.readings)
    assert not np.array_equal(f1.readings, f3.readings)
    assert not f1.valid[3] and not f1.valid[7] and f1.valid.sum() == 78
    np.testing.assert_array_equal(f1.readings[[3, 7]], 0.0)
    with pytest.raises(ValueError, match="dead"):
        SimMagnetometerArray(lambda: _src(), errors=ArrayErrors(dead=(80,)))


def test_a_blinded_array_sends_frames_on_time_with_every_sensor_invalid():
    """The realtime bench's lost capsule: the frames keep coming (seq, time), none
    usable; seeing again, the readings are what they would have been (same noise stream)."""
    a, b = SimMagnetometerArray(lambda: _src(), seed=4), SimMagnetometerArray(lambda: _src(),
                                                                              seed=4)
    a.blind(True)
    fa, fb = a.read_frame(), b.read_frame()
    assert fa.seq == fb.seq == 1 and not fa.valid.any() and fb.valid.all()
    np.testing.assert_array_equal(fa.readings, fb.readings)
    a.blind(False)
    assert a.read_frame().valid.all()


def test_stall_raises_stale_frame_and_close():
    arr = SimMagnetometerArray(lambda: _src())
    arr.read_frame()
    arr.stall(True)
    with pytest.raises(StaleFrame):
        arr.read_frame(timeout=0.02)
    arr.stall(False)
    assert arr.read_frame().seq == 2
    with arr:
        pass
    arr.close()  # idempotent
    assert arr.closed
    with pytest.raises(StaleFrame):
        arr.read_frame()


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="noise_T"):
        ArrayErrors(noise_T=-1.0)
    with pytest.raises(ValueError, match="sensor_positions"):
        SimMagnetometerArray(lambda: _src(), sensor_positions=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="period"):
        SimMagnetometerArray(lambda: _src(), period=0.0)
