"""Point-dipole magnetics: field, field gradient, force and torque (SI units).

Two tiers, as in magpylib: the functions here take plain arrays of shape
``(..., 3)`` that broadcast against each other and loop nowhere; the
:class:`MagnetSpec` presets are a thin layer on top.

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
_K = MU0 / (4.0 * np.pi)  # μ0 / 4π (T·m/A)


def _as3(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape == () or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {a.shape}")
    return a


def _offset_inverse_powers(p_to, p_from, to_name: str, from_name: str):
    """(r, 1/r², 1/r⁵) for r = p_to − p_from (..., 3) m: the factors of the dipole's
    gradient and force. Non-finite at r = 0 (no warning: callers keep the errstate)."""
    r = _as3(p_to, to_name) - _as3(p_from, from_name)
    r2 = np.einsum("...i,...i->...", r, r)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r2 = 1.0 / r2
        return r, inv_r2, inv_r2 * inv_r2 / np.sqrt(r2)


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
    r2 = np.einsum("...i,...i->...", r, r)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r = 1.0 / np.sqrt(r2)
        inv_r3 = inv_r * inv_r * inv_r
        inv_r5 = inv_r3 * inv_r * inv_r
        mr = np.einsum("...i,...i->...", m, r)
        return _K * (3.0 * (mr * inv_r5)[..., None] * r - inv_r3[..., None] * m)


def dipole_field_gradient(p_obs, p_src, m) -> np.ndarray:
    """Spatial gradient G[..., i, j] = ∂B_i/∂x_j of point dipoles (T/m).

    G is symmetric and traceless outside the source:
    G_ij = 3μ0/(4π r⁵) [m_i r_j + m_j r_i + (m·r) δ_ij − 5 (m·r) r_i r_j / r²].

    Shapes as :func:`dipole_field`; returns (..., 3, 3).
    """
    r, inv_r2, inv_r5 = _offset_inverse_powers(p_obs, p_src, "p_obs", "p_src")
    m = _as3(m, "m")
    with np.errstate(divide="ignore", invalid="ignore"):
        mr = np.einsum("...i,...i->...", m, r)
        outer_mr = m[..., :, None] * r[..., None, :]
        g = outer_mr + np.swapaxes(outer_mr, -1, -2)
        g = g + mr[..., None, None] * np.eye(3)
        g = g - (5.0 * mr * inv_r2)[..., None, None] * (r[..., :, None] * r[..., None, :])
        return (3.0 * _K * inv_r5)[..., None, None] * g


def dipole_force(p_src, m_src, p_dst, m_dst) -> np.ndarray:
    """Force (N) on dipole ``m_dst`` at ``p_dst`` in the field of ``m_src`` at ``p_src``.

    Paper eq. (7) with r = p_dst − p_src:
    F = 3μ0/(4π r⁵) [(m_s·r) m_d + (m_d·r) m_s + (m_s·m_d) r − 5 (m_s·r)(m_d·r) r / r²],
    which equals ∇(m_d · B_src) evaluated at p_dst. Shapes (..., 3), broadcast.
    """
    r, inv_r2, inv_r5 = _offset_inverse_powers(p_dst, p_src, "p_dst", "p_src")
    ms = _as3(m_src, "m_src")
    md = _as3(m_dst, "m_dst")
    with np.errstate(divide="ignore", invalid="ignore"):
        msr = np.einsum("...i,...i->...", ms, r)
        mdr = np.einsum("...i,...i->...", md, r)
        msmd = np.einsum("...i,...i->...", ms, md)
        f = (
            msr[..., None] * md
            + mdr[..., None] * ms
            + (msmd - 5.0 * msr * mdr * inv_r2)[..., None] * r
        )
        return (3.0 * _K * inv_r5)[..., None] * f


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
