"""The compiled per-frame kernels (core.compiled, core.localization.compiled) against their
numpy references: the same numbers to rounding, the same iterations, every layout."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from core import compiled
from core.layout import grid_positions
from core.localization.model import Problem, solve
from core.magnetics import dipole_field_at, dipole_tensor_at
from hardware.sim.array import ArrayErrors, SimMagnetometerArray, ring_l2_field
from hardware.sim.sources import FieldSources

pytestmark = pytest.mark.skipif(compiled.KERNEL != "numba",
                                reason="numba not available (RRMA_KERNEL=numpy?)")

S = grid_positions()


def _problem(rng, layout: tuple[bool, bool, bool, bool]):
    free, uniform, act, prior = layout
    p = np.array([0.21, 0.27, 0.0]) + rng.uniform([-0.12, -0.15, 0.05], [0.12, 0.15, 0.15])
    m = rng.normal(size=3)
    m *= 0.93 / np.linalg.norm(m)
    ba = rng.normal(0.0, 2e-5, S.shape)
    b = dipole_field_at(S - p, m) + rng.normal(0.0, 1e-6, S.shape)
    if act:
        b += 0.015 * ba
    if uniform:
        b += rng.normal(0.0, 3e-6, 3)
    pr = Problem(s=S, b=b, sigma=rng.uniform(0.8e-6, 3e-6, len(S)),
                 b_act=ba if act else None, uniform=uniform, m0=0.93,
                 moment="free" if free else "fixed",
                 m_prior_rel=0.05 if (free and prior) else None,
                 act_prior_rel=0.02 if (act and prior) else None)
    return pr, p, m


LAYOUTS = [(f, u, a, q) for f in (False, True) for u in (False, True) for a in (False, True)
           for q in (False, True)]


@pytest.mark.parametrize("layout", LAYOUTS,
                         ids=lambda x: "free{}-uni{}-act{}-prior{}".format(*map(int, x)))
def test_the_compiled_fit_is_the_numpy_fit_to_rounding(layout):
    rng = np.random.default_rng(sum(k << i for i, k in enumerate(layout)))
    for _ in range(25):
        pr, p, m = _problem(rng, layout)
        # warm starts as in tracking, and far ones as after a search (more iterations,
        # rejected steps, λ raised and lowered)
        p0 = p + rng.normal(0.0, 0.02 if rng.random() < 0.3 else 0.002, 3)
        m0 = m + rng.normal(0.0, 0.3, 3)
        lin0 = None if rng.random() < 0.5 else rng.normal(0.0, 1e-7, pr.n_lin)
        a = solve(pr, p0, m0, lin0, max_iter=15)
        b = solve(pr, p0, m0, lin0, max_iter=15, kernel="numpy")
        assert a.iterations == b.iterations and a.converged == b.converged
        scale_p = 1e-9 if a.converged else 1e-6  # (unconverged: rounding grows per step)
        np.testing.assert_allclose(a.p, b.p, rtol=0, atol=scale_p)
        np.testing.assert_allclose(a.m, b.m, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(a.lin, b.lin, rtol=1e-6, atol=1e-12)
        assert a.chi2 == pytest.approx(b.chi2, rel=1e-7)
        assert a.cost == pytest.approx(b.cost, rel=1e-7)
        assert a.dof == b.dof
        assert (a.cov is None) == (b.cov is None)
        if a.cov is not None:
            np.testing.assert_allclose(a.cov, b.cov, rtol=1e-5,
                                       atol=1e-9 * np.max(np.abs(b.cov)))
        np.testing.assert_allclose(a.residual_T, b.residual_T, rtol=0, atol=1e-12)


def test_a_fixed_moment_stays_on_its_sphere_and_the_tangent_basis_is_orthonormal():
    from core.localization.compiled import _tangent
    from core.localization.model import tangent_basis

    rng = np.random.default_rng(7)
    out = np.empty((3, 2))
    for u in [np.array([1.0, 0, 0]), np.array([0, 0, -1.0])] + list(rng.normal(size=(50, 3))):
        u = u / np.linalg.norm(u)
        _tangent(u, out)
        np.testing.assert_allclose(out, tangent_basis(u), atol=1e-15)
        np.testing.assert_allclose(out.T @ out, np.eye(2), atol=1e-14)
        np.testing.assert_allclose(u @ out, 0.0, atol=1e-15)
    pr, p, m = _problem(rng, (False, True, True, True))
    sol = solve(pr, p + 0.01, m[::-1], None)
    assert np.linalg.norm(sol.m) == pytest.approx(pr.m0, rel=1e-14)


def test_the_compiled_inverse_refuses_a_singular_matrix_as_numpy_does():
    from core.localization.compiled import _inverse

    a = np.diag([1.0, 2.0, 0.0])
    out, work = np.empty((3, 3)), np.empty((3, 3))
    assert not _inverse(a, out, work)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.inv(a)
    b = np.random.default_rng(1).normal(size=(9, 9))
    b = b @ b.T + np.eye(9)
    assert _inverse(b, out := np.empty((9, 9)), np.empty((9, 9)))
    np.testing.assert_allclose(out @ b, np.eye(9), atol=1e-10)


def test_the_frame_kernels_are_the_numpy_kernels():
    rng = np.random.default_rng(3)
    for _ in range(20):
        c = rng.uniform([0, 0, 0.05], [0.42, 0.54, 0.2])
        m = rng.normal(size=3)
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        out = np.zeros_like(S)
        compiled.add_dipole_field(S, c, m, out)
        np.testing.assert_allclose(out, dipole_field_at(S - c, m), rtol=1e-12, atol=1e-18)
        out[:] = 0.0
        compiled.add_ring_l2_field(S, c, a, m, -2.3e-5, out)
        np.testing.assert_allclose(out, ring_l2_field(S, c, a, m, -2.3e-5), rtol=1e-11,
                                   atol=1e-20)
        t = dipole_tensor_at(S - c).reshape(-1, 3)
        out[:] = 1.0
        compiled.add_tensor_field(t, m, out)
        np.testing.assert_allclose(out, 1.0 + (t @ m).reshape(-1, 3), rtol=0, atol=1e-15)
        g = rng.normal(size=(len(S), 3, 3))
        off = rng.normal(size=S.shape)
        compiled.apply_gain(g, out, off, res := np.empty_like(out))
        np.testing.assert_allclose(res, np.einsum("nij,nj->ni", g, out) + off, rtol=0,
                                   atol=1e-13 * np.max(np.abs(res)))


def test_the_simulated_frame_is_the_same_with_either_kernel(monkeypatch):
    """The array's compiled frame against its numpy frame: the same sources (moving
    actuator, then standing: its tensor), the same sensor errors and noise."""
    rng = np.random.default_rng(5)
    state: dict = {}

    def sources():
        return state["src"]

    def frames(kernel: str) -> list[np.ndarray]:
        monkeypatch.setattr(compiled, "KERNEL", kernel)
        arr = SimMagnetometerArray(sources, errors=ArrayErrors(), seed=11)
        out = []
        for k in range(12):
            state["src"] = srcs[k]
            out.append(arr.read_frame().readings)
        return out

    srcs = []
    pa = np.array([0.2, 0.25, 0.3])
    for k in range(12):
        if k < 6:
            pa = pa + rng.normal(0.0, 1e-3, 3)  # moving, then standing: the tensor path
        ax = rng.normal(size=3)
        srcs.append(FieldSources(t=0.01 * k, capsule_position=np.array([0.2, 0.27, 0.09])
                                 + rng.normal(0, 5e-4, 3), capsule_moment=0.93 * ax
                                 / np.linalg.norm(ax), capsule_axis=np.cross(ax, [0, 0, 1.0]),
                                 actuator_position=pa.copy(),
                                 actuator_moment=rng.normal(size=3) * 40.0))
    a, b = frames("numba"), frames("numpy")
    for x, y in zip(a, b, strict=True):
        # rounding differences (≤ 1e-17 T) may flip a quantization step (0.15 µT) at most
        d = np.abs(x - y)
        assert np.all((d < 1e-15) | (np.abs(d - 0.15e-6) < 1e-12))
        assert np.mean(d > 1e-15) < 0.01


def test_rrma_kernel_numpy_selects_the_reference_without_numba():
    code = ("import sys; from core import compiled; from core.localization.model import solve;"
            "print(compiled.KERNEL, 'numba' in sys.modules)")
    env = dict(os.environ, RRMA_KERNEL="numpy")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True, timeout=120).stdout.split()
    assert out == ["numpy", "False"]
