"""Point-dipole magnetics: field, field gradient, force and torque (SI units).

Two tiers, as in magpylib: the functions here take plain arrays of shape
``(..., 3)`` that broadcast against each other and loop nowhere; the
:class:`MagnetSpec` presets are a thin layer on top.

The point-dipole kernel is defined here once, for the whole project (the localizer's
model, its self-calibration, the simulated array, the benchmarks): μ0/4π
(:data:`MU0_OVER_4PI`) and the functions of the offsets r = p_obs − p_src —
:func:`dipole_field_at`, :func:`dipole_tensor_at` (B = D m), :func:`dipole_gradient_at`,
:func:`dipole_jacobians_at` (field, ∂B/∂p_src and ∂B/∂m in one pass, optionally
whitened), :func:`dipole_field_sq_at` (|B|²) and :func:`dipole_force_at` — vectorized over
any leading shape (sensors, candidates, frames, sub-steps), with ``out=`` buffers for the
hot paths. The positional functions (:func:`dipole_field`, …) check their inputs and call
them.

Conventions
-----------
* positions in m, moments in A·m², fields in T, gradients in T/m, forces in N,
  torques in N·m;
* ``r = p_observer - p_source``;
* a uniformly magnetized sphere is *exactly* a dipole outside itself, so the
  actuator sphere is modelled without approximation; the capsule's ring is a
  dipole to within ~1 % beyond 5 cm (see ``tests/test_magnetics.py``).

Paper: Xu et al., RRMA, eqs. (5) (field) and (7) (force).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MU0 = 4e-7 * np.pi  # vacuum permeability (T·m/A); SI 2019 value differs by < 1e-9 relative
#: μ0/4π (T·m/A): the point dipole's constant, defined here once for the whole project
MU0_OVER_4PI = MU0 / (4.0 * np.pi)


def _as3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape == () or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {a.shape}")
    return a


# --------------------------------------------------------------------------
# The kernel: functions of the offsets r = p_obs − p_src (..., 3) m
#
# Plain float arrays that broadcast against each other, no input checks (check at the
# boundary: the positional functions below, a Problem, a sensor array), no loops. Each
# accepts ``out=`` buffers (writeable arrays of the result's shape) so that a hot path
# can reuse its memory. Non-finite at r = 0, with numpy's warning (the callers that can
# meet r = 0 keep an ``np.errstate``).
# --------------------------------------------------------------------------


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a·b over the last axis (...,), broadcast."""
    return np.einsum("...i,...i->...", a, b)


def _unit_offsets(r: np.ndarray, scale):
    """(r̂ (..., 3), 1/r (...,) 1/m, k3 = μ0/(4π r³) (× scale) (...,)) of offsets r (..., 3) m."""
    inv_r = 1.0 / np.sqrt(_dot(r, r))
    k3 = MU0_OVER_4PI * inv_r * inv_r * inv_r
    if scale is not None:
        k3 = scale * k3
    return r * inv_r[..., None], inv_r, k3


def _add_to_diagonals(a: np.ndarray, x: np.ndarray) -> None:
    """a[..., i, i] += x (...,) for i = 0, 1, 2, in place (three strided columns: faster
    than one broadcast over a (..., 3) diagonal view)."""
    a[..., 0, 0] += x
    a[..., 1, 1] += x
    a[..., 2, 2] += x


def _outer(u: np.ndarray, v: np.ndarray, out=None) -> np.ndarray:
    """u vᵀ (..., 3, q) of u (..., 3) and v (..., q) (a matrix product of (3, 1) by (1, q):
    the same products as broadcasting, in fewer numpy loop iterations)."""
    return np.matmul(u[..., :, None], v[..., None, :], out=out)


def _tensor(u: np.ndarray, k3: np.ndarray, out) -> np.ndarray:
    """D = k3 (3 r̂ r̂ᵀ − I) (..., 3, 3)."""
    d = _outer(u, (3.0 * k3)[..., None] * u, out)
    _add_to_diagonals(d, -k3)
    return d


def _gradient(u: np.ndarray, m: np.ndarray, mu: np.ndarray, c: np.ndarray, out) -> np.ndarray:
    """c [r̂ mᵀ + m r̂ᵀ + (m·r̂) (I − 5 r̂ r̂ᵀ)] (..., 3, 3), written r̂ aᵀ + a r̂ᵀ + c (m·r̂) I
    with a = c (m − 2.5 (m·r̂) r̂); c = 3k3/r gives G = ∂B/∂r."""
    a = m - (2.5 * mu)[..., None] * u
    a *= c[..., None]
    ua = _outer(u, a)
    g = np.add(ua, np.swapaxes(ua, -1, -2), out=out)
    _add_to_diagonals(g, c * mu)
    return g


def _tensor_times(d: np.ndarray, m: np.ndarray, out) -> np.ndarray:
    """D m (..., 3) for tensors (..., 3, 3) and moments (3,) or (..., 3)."""
    if m.ndim == 1:
        return np.matmul(d, m, out=out)
    return np.einsum("...ij,...j->...i", d, m, out=out)


def _tensor_basis(u: np.ndarray, k3: np.ndarray, basis: np.ndarray, out) -> np.ndarray:
    """D E = k3 (3 r̂ (r̂ᵀ E) − E) (..., 3, q) for a basis E (3, q), without D itself."""
    ue = u @ basis
    ue *= (3.0 * k3)[..., None]
    de = _outer(u, ue, out)
    de -= k3[..., None, None] * basis
    return de


def dipole_field_at(r: np.ndarray, m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """B (..., 3) T at offsets ``r`` (..., 3) m from point dipoles ``m`` (..., 3) A·m²:
    μ0/(4π) (3 (m·r̂) r̂ − m) / r³ (paper eq. 5)."""
    inv_r = 1.0 / np.sqrt(_dot(r, r))
    inv_r3 = inv_r * inv_r * inv_r
    t = _dot(m, r) * (inv_r3 * inv_r * inv_r)
    t *= 3.0
    b = np.multiply(t[..., None], r, out=out)
    b -= inv_r3[..., None] * m
    b *= MU0_OVER_4PI
    return b


def dipole_tensor_at(r: np.ndarray, scale=None, out: np.ndarray | None = None) -> np.ndarray:
    """D(r) = μ0/(4π r³) (3 r̂ r̂ᵀ − I) (..., 3, 3) T/(A·m²), B = D m, at offsets ``r``
    (..., 3) m; symmetric and traceless. ``scale`` (...,) multiplies each D (e.g. 1/σ)."""
    u, _, k3 = _unit_offsets(r, scale)
    return _tensor(u, k3, out)


def dipole_gradient_at(r: np.ndarray, m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """G[..., i, j] = ∂B_i/∂r_j (..., 3, 3) T/m at offsets ``r`` (..., 3) m from dipoles
    ``m`` (..., 3) A·m²: 3μ0/(4π r⁴) [r̂ mᵀ + m r̂ᵀ + (m·r̂) (I − 5 r̂ r̂ᵀ)], symmetric and
    traceless. Moving the source by dp changes B by −G dp."""
    u, inv_r, k3 = _unit_offsets(r, None)
    return _gradient(u, m, _dot(u, m), 3.0 * k3 * inv_r, out)


def dipole_jacobians_at(r: np.ndarray, m: np.ndarray, scale=None, basis=None, out=None):
    """The field and its derivatives with respect to the source, in one pass.

    r     : (..., 3) m, offsets p_obs − p_src
    m     : (..., 3) A·m², the moments (broadcast against ``r``)
    scale : (...,) or None, a factor of every result (e.g. the whitening 1/σ)
    basis : (3, q) or None: the moment's coordinates, m = E x (e.g. the tangent plane
            of a moment of known magnitude); None: x = m
    out   : (B, Jp, Jm) buffers (any of them None)

    Returns ``(B, Jp, Jm)``: B (..., 3) T, the field (:func:`dipole_field_at` to rounding);
    Jp = ∂B/∂p_src = −G (..., 3, 3) T/m (:func:`dipole_gradient_at`); Jm = ∂B/∂x = D E
    (..., 3, q), or D (..., 3, 3) T/(A·m²) (:func:`dipole_tensor_at`), each times
    ``scale``. (Contiguous buffers are the fast ones: numpy's small-array loops write a
    strided view of a larger matrix slower than they copy into it.)
    """
    ob, op, om = (None, None, None) if out is None else out
    u, inv_r, k3 = _unit_offsets(r, scale)
    mu = u @ m if m.ndim == 1 else _dot(u, m)
    if basis is None:
        jm = _tensor(u, k3, om)
        b = _tensor_times(jm, m, ob)  # B = D m
    else:  # D E without D (fewer operations), and B from r̂ directly
        jm = _tensor_basis(u, k3, basis, om)
        b = np.multiply(u, (3.0 * mu)[..., None], out=ob)  # k3 (3 (m·r̂) r̂ − m)
        b -= m
        b *= k3[..., None]
    return b, _gradient(u, m, mu, -3.0 * k3 * inv_r, op), jm


def dipole_field_sq_at(r: np.ndarray, m: np.ndarray) -> np.ndarray:
    """|B|² (...,) T² at offsets ``r`` (..., 3) m from dipoles ``m`` (3,) or (..., 3) A·m²:
    (μ0/4π)² (|m|² + 3 (m·r)² / r²) / r⁶ (no field vector, no square root)."""
    inv_r2 = 1.0 / _dot(r, r)
    if m.ndim == 1:
        mr, mm = r @ m, m @ m
    else:
        mr, mm = _dot(r, m), _dot(m, m)
    k2 = MU0_OVER_4PI * MU0_OVER_4PI
    return k2 * inv_r2 * inv_r2 * inv_r2 * (mm + 3.0 * mr * mr * inv_r2)


def dipole_force_at(r: np.ndarray, m_src: np.ndarray, m_dst: np.ndarray) -> np.ndarray:
    """Force (..., 3) N on dipoles ``m_dst`` at offsets ``r`` = p_dst − p_src (..., 3) m
    from dipoles ``m_src`` (A·m²) (paper eq. 7): G(r, m_src) m_dst, written symmetric in
    the two moments so that Newton's third law holds to rounding."""
    r2 = np.einsum("...i,...i->...", r, r)
    inv_r2 = 1.0 / r2
    inv_r5 = inv_r2 * inv_r2 / np.sqrt(r2)
    msr = np.einsum("...i,...i->...", m_src, r)
    mdr = np.einsum("...i,...i->...", m_dst, r)
    msmd = np.einsum("...i,...i->...", m_src, m_dst)
    f = msr[..., None] * m_dst + mdr[..., None] * m_src + (msmd - 5.0 * msr * mdr * inv_r2)[
        ..., None] * r
    return (3.0 * MU0_OVER_4PI * inv_r5)[..., None] * f


# --------------------------------------------------------------------------
# Positions in, checked (the boundary)
# --------------------------------------------------------------------------


def dipole_field(p_obs, p_src, m) -> np.ndarray:
    """Magnetic flux density of point dipoles (paper eq. 5).

    Parameters
    ----------
    p_obs : array (..., 3)   observer positions (m)
    p_src : array (..., 3)   dipole positions (m)
    m     : array (..., 3)   dipole moments (A·m²)

    Returns
    -------
    B : array (..., 3)   flux density (T), broadcast shape of the inputs.
        At r = 0 the result is non-finite (the dipole field is singular there).
    """
    r = _as3(p_obs, "p_obs") - _as3(p_src, "p_src")
    m = _as3(m, "m")
    with np.errstate(divide="ignore", invalid="ignore"):
        return dipole_field_at(r, m)


def dipole_field_gradient(p_obs, p_src, m) -> np.ndarray:
    """Spatial gradient G[..., i, j] = ∂B_i/∂x_j of point dipoles (T/m).

    G is symmetric and traceless outside the source:
    G_ij = 3μ0/(4π r⁵) [m_i r_j + m_j r_i + (m·r) δ_ij − 5 (m·r) r_i r_j / r²].

    Shapes as :func:`dipole_field`; returns (..., 3, 3).
    """
    r = _as3(p_obs, "p_obs") - _as3(p_src, "p_src")
    m = _as3(m, "m")
    with np.errstate(divide="ignore", invalid="ignore"):
        return dipole_gradient_at(r, m)


def dipole_force(p_src, m_src, p_dst, m_dst) -> np.ndarray:
    """Force (N) on dipole ``m_dst`` at ``p_dst`` in the field of ``m_src`` at ``p_src``.

    Paper eq. (7) with r = p_dst − p_src:
    F = 3μ0/(4π r⁵) [(m_s·r) m_d + (m_d·r) m_s + (m_s·m_d) r − 5 (m_s·r)(m_d·r) r / r²],
    which equals ∇(m_d · B_src) evaluated at p_dst. Shapes (..., 3), broadcast.
    """
    r = _as3(p_dst, "p_dst") - _as3(p_src, "p_src")
    ms = _as3(m_src, "m_src")
    md = _as3(m_dst, "m_dst")
    with np.errstate(divide="ignore", invalid="ignore"):
        return dipole_force_at(r, ms, md)


def dipole_torque(m, b) -> np.ndarray:
    """Torque τ = m × B (N·m) on a moment ``m`` (A·m²) in a field ``b`` (T)."""
    return np.cross(_as3(m, "m"), _as3(b, "b"))


# --------------------------------------------------------------------------
# Magnet presets
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class MagnetSpec:
    """A permanent magnet reduced to its dipole moment.

    moment = B_r · V / μ0 (A·m²): the moment of a uniformly magnetized body of
    remanence ``remanence_T`` and volume ``volume_m3``.
    """

    name: str
    remanence_T: float  # B_r (T)
    volume_m3: float  # V (m³)
    source: str  # where B_r and the geometry come from

    @property
    def moment(self) -> float:
        """Dipole moment magnitude (A·m²)."""
        return self.remanence_T * self.volume_m3 / MU0


def sphere_volume(diameter_m: float) -> float:
    """Volume (m³) of a sphere of the given diameter (m)."""
    if diameter_m <= 0:
        raise ValueError(f"diameter_m must be > 0 m, got {diameter_m}")
    return np.pi * diameter_m**3 / 6.0


def ring_volume(outer_diameter_m: float, inner_diameter_m: float, length_m: float) -> float:
    """Volume (m³) of a ring (hollow cylinder)."""
    if not 0 <= inner_diameter_m < outer_diameter_m:
        raise ValueError(
            f"ring needs 0 <= inner_diameter_m < outer_diameter_m, got "
            f"{inner_diameter_m} and {outer_diameter_m}"
        )
    if length_m <= 0:
        raise ValueError(f"length_m must be > 0 m, got {length_m}")
    return np.pi / 4.0 * (outer_diameter_m**2 - inner_diameter_m**2) * length_m


#: Actuator: NdFeB N42 sphere, Ø 50 mm (paper Sec. IV-A). N42 remanence
#: B_r = 1.28–1.32 T (MMPA 0100-00 standard grade table; typical 1.30 T).
ACTUATOR_N42_SPHERE_50MM = MagnetSpec(
    name="actuator: NdFeB N42 sphere, diameter 50 mm",
    remanence_T=1.30,
    volume_m3=sphere_volume(0.050),
    source="paper Sec. IV-A (geometry, grade); B_r 1.30 T: N42 typical, MMPA 0100-00",
)

#: Capsule: NdFeB N38SH ring, OD 12.8 / ID 9 / L 15 mm, diametrically magnetized
#: (paper Sec. IV-A). N38SH remanence B_r = 1.22–1.25 T (MMPA 0100-00); we take
#: 1.20 T as DESIGN.md does, allowing for the grade's lower bound at body temperature.
CAPSULE_N38SH_RING = MagnetSpec(
    name="capsule: NdFeB N38SH ring OD 12.8 / ID 9 / L 15 mm, diametric",
    remanence_T=1.20,
    volume_m3=ring_volume(0.0128, 0.009, 0.015),
    source="paper Sec. IV-A (geometry, grade); B_r 1.20 T per shared/DESIGN.md",
)
