"""Compiled (numba) point-dipole kernels for the per-frame hot paths, and the switch.

The numpy kernel of :mod:`core.magnetics` is the reference and stays the one every
other caller uses; the functions here compute the same formulas written out per sensor,
for the two places that run them every 10 ms on 80 sensors: the localizer's frame fit
(:mod:`core.localization.compiled`) and the simulated array's frame
(:class:`hardware.sim.array.SimMagnetometerArray`). On (80, 3) arrays numpy spends a
few µs of call overhead around ≈ 0.1 µs of arithmetic per call, and these paths are
tens of calls: compiled, the frame fit costs ≈ 26 µs instead of ≈ 130 µs and the sensor
frame's field ≈ 3 µs instead of ≈ 60 µs (``rrma-bench magnetics`` measures both;
docs/simulation.md "Performance" says why numba and not plain numpy).

:data:`KERNEL` is "numba" unless ``RRMA_KERNEL=numpy`` is set or numba does not import
(logged once); then every caller falls back to the numpy reference. tests/test_compiled.py
holds each compiled function to its numpy reference to rounding.

``cache=True``: the machine code is kept beside the module (``__pycache__``); the first
process on a fresh checkout compiles (a few s), later ones load it (≈ 0.1–0.2 s).
:func:`warm_up` does it outside any control tick.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from core.magnetics import MU0_OVER_4PI

log = logging.getLogger(__name__)

#: "numba" (compiled kernels) or "numpy" (the reference), from RRMA_KERNEL and numba
KERNEL = "numpy"
_numba: Any = None
if os.environ.get("RRMA_KERNEL", "numba").strip().lower() != "numpy":
    try:
        import numba as _numba
    except Exception as exc:  # pragma: no cover - a platform without numba's wheels
        log.warning("numba unavailable (%s): the per-frame kernels run on numpy", exc)
        _numba = None
    if _numba is not None:
        KERNEL = "numba"


def njit(fn: Callable) -> Callable:
    """numba.njit(cache=True, nogil=True) when :data:`KERNEL` is "numba", else ``fn``
    unchanged (plain Python: correct, slow, never called on the hot paths)."""
    if KERNEL != "numba":
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)


@njit
def add_dipole_field(s, p, m, out):
    """out (n, 3) += B of the point dipole ``m`` (3,) A·m² at ``p`` (3,) m, at ``s`` (n, 3)
    m (:func:`core.magnetics.dipole_field_at`)."""
    for i in range(s.shape[0]):
        rx = s[i, 0] - p[0]
        ry = s[i, 1] - p[1]
        rz = s[i, 2] - p[2]
        ir2 = 1.0 / (rx * rx + ry * ry + rz * rz)
        ir3 = ir2 * math.sqrt(ir2)
        t = 3.0 * (m[0] * rx + m[1] * ry + m[2] * rz) * ir3 * ir2
        out[i, 0] += MU0_OVER_4PI * (t * rx - ir3 * m[0])
        out[i, 1] += MU0_OVER_4PI * (t * ry - ir3 * m[1])
        out[i, 2] += MU0_OVER_4PI * (t * rz - ir3 * m[2])


@njit
def add_ring_l2_field(s, c, a, m, q2, out):
    """out (n, 3) += B₂, the l = 2 shape term of an axisymmetric body with unit axis ``a``
    at ``c`` (:func:`hardware.sim.array.ring_l2_field`'s closed form, q₂/V = ``q2`` m²)."""
    am = a[0] * m[0] + a[1] * m[1] + a[2] * m[2]
    for i in range(s.shape[0]):
        x0 = s[i, 0] - c[0]
        x1 = s[i, 1] - c[1]
        x2 = s[i, 2] - c[2]
        inv_r2 = 1.0 / (x0 * x0 + x1 * x1 + x2 * x2)
        i5 = inv_r2 * math.sqrt(inv_r2) * inv_r2
        i7 = i5 * inv_r2
        u = x0 * a[0] + x1 * a[1] + x2 * a[2]
        xm = x0 * m[0] + x1 * m[1] + x2 * m[2]
        uu = u * u
        i7xm = i7 * xm
        ca = q2 * (3.0 * am * i5 - 15.0 * u * i7xm)
        cx = q2 * (-15.0 * am * u * i7 + (52.5 * uu * inv_r2 - 7.5) * i7xm)
        cm = q2 * (1.5 * i5 - 7.5 * uu * i7)
        out[i, 0] += MU0_OVER_4PI * (ca * a[0] + cm * m[0] + cx * x0)
        out[i, 1] += MU0_OVER_4PI * (ca * a[1] + cm * m[1] + cx * x1)
        out[i, 2] += MU0_OVER_4PI * (ca * a[2] + cm * m[2] + cx * x2)


@njit
def add_tensor_field(t, m, out):
    """out (n, 3) += T m for tensors ``t`` (3n, 3) (rows: sensor, axis) and ``m`` (3,)."""
    for i in range(out.shape[0]):
        for j in range(3):
            r = 3 * i + j
            out[i, j] += t[r, 0] * m[0] + t[r, 1] * m[1] + t[r, 2] * m[2]


@njit
def apply_gain(gain, f, offset, out):
    """out (n, 3) = gain (n, 3, 3) · f (n, 3) + offset (n, 3) (the sensor model's linear
    part, ``einsum("nij,nj->ni") + offset``)."""
    for i in range(f.shape[0]):
        f0, f1, f2 = f[i, 0], f[i, 1], f[i, 2]
        for j in range(3):
            out[i, j] = gain[i, j, 0] * f0 + gain[i, j, 1] * f1 + gain[i, j, 2] * f2 + offset[i, j]


_warm_ups: list[Callable[[], None]] = []
_warm = False


def on_warm_up(fn: Callable[[], None]) -> Callable[[], None]:
    """Register ``fn`` (compile or load a module's kernels) with :func:`warm_up` (the
    localizer's fit registers itself when :mod:`core.localization.compiled` is imported);
    returned unchanged."""
    _warm_ups.append(fn)
    return fn


def warm_up() -> str:
    """Compile (or load from the cache) the kernels here and every registered module's,
    outside any control tick (once per process: the simulated array's and the localizer's
    constructors and the offload workers call it). Returns :data:`KERNEL`."""
    global _warm
    if KERNEL != "numba" or _warm:
        return KERNEL
    s = np.array([[0.0, 0.0, 0.0], [0.06, 0.0, 0.0]])
    v = np.array([0.0, 0.0, 0.1])
    out = np.zeros((2, 3))
    add_dipole_field(s, v, v, out)
    add_ring_l2_field(s, v, np.array([1.0, 0.0, 0.0]), v, 1e-6, out)
    add_tensor_field(np.zeros((6, 3)), v, out)
    apply_gain(np.zeros((2, 3, 3)), out, out.copy(), out)
    for fn in _warm_ups:
        fn()
    _warm = True
    return KERNEL
