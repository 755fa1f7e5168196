"""Simulated magnetometer array: the fields the sensors see, with their errors.

A peer of the real array driver behind :class:`hardware.base.MagnetometerArray`.
Each :meth:`SimMagnetometerArray.read_frame` evaluates the world's
:class:`~hardware.sim.sources.FieldSources` at that instant:

    true  = B_ring(capsule) + B_dipole(actuator sphere, exact) + B_earth
    raw   = gain_i · true + offset_i + noise,  quantized to 1 LSB, clipped at ±range

A sensor whose reading clips on any axis is flagged ``valid = False`` (the AK8963's
HOFL overflow bit); dead sensors read 0 and are flagged too.

Error figures (:class:`ArrayErrors`; SI):

* gain error 1 % (1-σ per axis) — the issue's "sensor gains to about 1 %" (*estimate*);
* misalignment 0.5° (1-σ per axis of a small rotation) — *estimate* (board assembly);
* offset uniform in ±300 µT per axis — InvenSense PS-MPU-9250A-01 §3.3 (±500 LSB at 14 bit);
* noise 0.6 µT RMS per axis at 100 Hz — *estimate*: no datasheet figure, PHYSICS.md
  gives 0.3–1 µT; we take 0.6 µT (≈ 4 LSB);
* quantization 0.15 µT/LSB (16-bit mode), range ±4912 µT — AKM AK8963 datasheet MS1356-E-02.

The capsule's field is that of the *ring* (uniformly, diametrically magnetized
hollow cylinder), by volume quadrature of point dipoles (:func:`ring_field`), not a
single point dipole: the localizer's dipole model therefore has a real model error.
Per frame it is evaluated as the dipole plus the ring's closed-form l = 2 shape term
(:func:`ring_l2_field`), both at the exact pose, plus the small rest of the quadrature,
cached over 2 mm (< 0.1 µT off; :attr:`SimMagnetometerArray.RING_CACHE_POS_M`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core import compiled
from core.layout import grid_positions
from core.magnetics import MU0_OVER_4PI, dipole_field_at, dipole_tensor_at
from core.types import MagFrame, SensorCalibration
from hardware.base import MagnetometerArray, StaleFrame
from hardware.sim.sources import FieldSources

#: Earth field in the bed frame (T). *Estimate*: a mid-latitude field of ≈ 48 µT with
#: 65° inclination (World Magnetic Model range 25–65 µT), bed axis x towards north.
EARTH_FIELD_T = (2.0e-5, 0.0, -4.4e-5)


# --------------------------------------------------------------------------
# Ring magnet field by quadrature
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class RingGeometry:
    """Hollow-cylinder magnet (m). Default: the capsule's ring OD 12.8 / ID 9 / L 15 mm."""

    od: float = 0.0128
    id: float = 0.009
    length: float = 0.015

    def __post_init__(self):
        if not (0 <= self.id < self.od and self.length > 0):
            raise ValueError(
                f"ring needs 0 <= id < od and length > 0 (m), got od={self.od}, "
                f"id={self.id}, length={self.length}"
            )


def ring_quadrature(od: float, id: float, length: float, n_r: int = 2, n_z: int = 4,
                    n_phi: int = 12):
    """Nodes (Q, 3) in the ring's local frame (axis = z, m) and volume weights (Q,) summing
    to 1: Gauss–Legendre in r (with the r dr measure) and z, uniform in φ.

    The default 2 × 4 × 12 = 96 nodes agree with magpylib's CylinderSegment to
    < 2e-4 (relative) at 2 cm from the centre and < 1e-5 beyond 3 cm (tests).
    """
    xr, wr = np.polynomial.legendre.leggauss(n_r)
    xz, wz = np.polynomial.legendre.leggauss(n_z)
    r1, r2 = id / 2.0, od / 2.0
    r = 0.5 * (r2 - r1) * xr + 0.5 * (r2 + r1)
    wr = wr * r  # r dr
    z = 0.5 * length * xz
    phi = (np.arange(n_phi) + 0.5) * (2.0 * np.pi / n_phi)
    R, Z, P = np.meshgrid(r, z, phi, indexing="ij")
    W = (wr[:, None, None] * wz[None, :, None]) * np.ones_like(P)
    nodes = np.stack([R * np.cos(P), R * np.sin(P), Z], axis=-1).reshape(-1, 3)
    w = W.reshape(-1)
    return nodes, w / w.sum()


def _frame_from_axis(axis: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) whose third column is the unit ``axis``."""
    a = axis / np.sqrt(axis @ axis)
    t = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = t - (t @ a) * a
    e1 /= np.sqrt(e1 @ e1)
    return np.column_stack([e1, np.cross(a, e1), a])


def ring_field(p_obs, center, axis, moment_vec, od: float, id: float, length: float,
               quadrature=None) -> np.ndarray:
    """Flux density (N, 3) T of a uniformly magnetized ring at observers ``p_obs`` (N, 3) m.

    center (3,) m; axis (3,) the ring's symmetry axis; moment_vec (3,) A·m² the total
    moment (any direction; diametric magnetization is ⟂ axis); od, id, length (m).
    Valid outside the magnet. ``quadrature`` = ``ring_quadrature(...)`` to reuse nodes.
    """
    p_obs = np.asarray(p_obs, dtype=float).reshape(-1, 3)
    c = np.asarray(center, dtype=float).reshape(3)
    m = np.asarray(moment_vec, dtype=float).reshape(3)
    nodes, w = quadrature if quadrature is not None else ring_quadrature(od, id, length)
    R = _frame_from_axis(np.asarray(axis, dtype=float).reshape(3))
    r = p_obs[:, None, :] - (c + nodes @ R.T)[None, :, :]  # (N, Q, 3)
    return w @ dipole_field_at(r, m)  # Σ_q w_q B_dipole(r_nq)


def ring_tensor(p_obs, center, axis, od: float, id: float, length: float,
                quadrature=None) -> np.ndarray:
    """(N, 3, 3) T per A·m²: the ring's field is linear in its moment, B = T·m at the
    observers ``p_obs`` (N, 3) m (same arguments and validity as :func:`ring_field`; one
    pass over the quadrature nodes for all three moment directions).
    T = Σ_q w_q D(r_q), D the dipole tensor (:func:`core.magnetics.dipole_tensor_at`)."""
    p_obs = np.asarray(p_obs, dtype=float).reshape(-1, 3)
    c = np.asarray(center, dtype=float).reshape(3)
    nodes, w = quadrature if quadrature is not None else ring_quadrature(od, id, length)
    R = _frame_from_axis(np.asarray(axis, dtype=float).reshape(3))
    r = p_obs[:, None, :] - (c + nodes @ R.T)[None, :, :]  # (N, Q, 3)
    return (w @ dipole_tensor_at(r).reshape(len(r), len(w), 9)).reshape(-1, 3, 3)


def ring_shape_moment(od: float, id: float, length: float) -> float:
    """q₂/V (m²) of the ring's volume: ∫(z² − ρ²/2) dV / V = L²/12 − (R_o² + R_i²)/4, the
    l = 2 coefficient of its uniform-density potential Φ = ∫ dV'/|x − x'| (axisymmetric
    and symmetric about its mid-plane, so l = 1, 3 vanish)."""
    return length**2 / 12.0 - ((0.5 * od) ** 2 + (0.5 * id) ** 2) / 4.0


def ring_l2_field(p_obs, center, axis, moment_vec, q2_m2: float,
                  with_dipole: bool = False) -> np.ndarray:
    """(N, 3) T: the first correction of a uniformly magnetized axisymmetric body beyond
    its dipole, B₂ = K·(q₂/V)·∇∇f·m with f = P₂(â·r̂)/r³ = (3u² − r²)/(2r⁵), u = â·x,
    x = p_obs − center (the body's field is K·∇∇Φ·M with Φ its uniform-density
    potential; Φ's l = 0 term gives the dipole). ``q2_m2``: :func:`ring_shape_moment`;
    ``with_dipole`` adds the point dipole's field (:func:`core.magnetics.dipole_field_at`).
    Closed form of the Hessian (traceless: f is harmonic):
    ∇∇f = 3r⁻⁵ ââᵀ − 15u r⁻⁷(â xᵀ + x âᵀ) + (1.5r⁻⁵ − 7.5u² r⁻⁷) I + (52.5u² r⁻⁹ − 7.5r⁻⁷) x xᵀ.
    """
    x = np.asarray(p_obs, dtype=float).reshape(-1, 3) - np.asarray(center, float).reshape(3)
    a = np.asarray(axis, dtype=float).reshape(3)
    a = a / math.sqrt(a @ a)
    m = np.asarray(moment_vec, dtype=float).reshape(3)
    inv_r2 = 1.0 / np.einsum("ij,ij->i", x, x)
    i3 = inv_r2 * np.sqrt(inv_r2)
    i5 = i3 * inv_r2
    i7 = i5 * inv_r2
    u, xm, am, q = x @ a, x @ m, float(a @ m), float(q2_m2)
    uu, i7xm = u * u, i7 * xm
    # b = A·â + B·x + C·m per observer (N,): the Hessian above applied to m
    coef_a = q * (3.0 * am * i5 - 15.0 * u * i7xm)
    coef_x = q * (-15.0 * am * u * i7 + (52.5 * uu * inv_r2 - 7.5) * i7xm)
    coef_m = q * (1.5 * i5 - 7.5 * uu * i7)
    b = np.array([coef_a, coef_m]).T @ np.array([a, m])
    b += coef_x[:, None] * x
    b *= MU0_OVER_4PI
    if with_dipole:
        b += dipole_field_at(x, m)
    return b


# --------------------------------------------------------------------------
# Sensor errors
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ArrayErrors:
    """Sensor error figures (SI; see the module docstring for sources)."""

    gain_sigma: float = 0.01  # relative, 1-σ per axis (estimate)
    misalignment_sigma_rad: float = float(np.radians(0.5))  # 1-σ per axis (estimate)
    offset_max_T: float = 300e-6  # uniform in ±, per axis (PS-MPU-9250A-01 §3.3)
    noise_T: float = 0.6e-6  # RMS per axis (estimate, PHYSICS.md 0.3–1 µT)
    lsb_T: float = 0.15e-6  # AK8963 16-bit resolution
    saturation_T: float = 4912e-6  # AK8963 range
    dead: tuple[int, ...] = ()  # indices of dead sensors

    @classmethod
    def ideal(cls, noise_T: float = 0.0) -> ArrayErrors:
        """No gain/misalignment/offset errors, no quantization; optional noise."""
        return cls(0.0, 0.0, 0.0, noise_T, 0.0, 4912e-6, ())

    def __post_init__(self):
        for name in ("gain_sigma", "misalignment_sigma_rad", "offset_max_T", "noise_T",
                     "lsb_T"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"ArrayErrors.{name} must be finite and >= 0, got {v}")
        if not self.saturation_T > 0:
            raise ValueError(f"ArrayErrors.saturation_T must be > 0 T, got {self.saturation_T}")


def _small_rotation(v: np.ndarray) -> np.ndarray:
    """Rodrigues rotations (n, 3, 3) for rotation vectors v (n, 3) rad."""
    th = np.linalg.norm(v, axis=1)
    k = np.where(th[:, None] > 0, v / np.where(th > 0, th, 1.0)[:, None], 0.0)
    Kx = np.zeros((len(v), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx -= np.swapaxes(Kx, 1, 2)
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * Kx + (1.0 - c) * (Kx @ Kx)


# --------------------------------------------------------------------------
# The array
# --------------------------------------------------------------------------


@dataclass
class _Truth:
    gain: np.ndarray  # (N, 3, 3)
    offset: np.ndarray  # (N, 3)
    dead: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


class SimMagnetometerArray(MagnetometerArray):
    """Simulated array reading the world's field sources at each ``read_frame``.

    sources        : callable returning the :class:`FieldSources` at the current instant
    sensor_positions : (N, 3) m (default: the paper's 8 × 10 grid)
    errors         : :class:`ArrayErrors` (default: the realistic figures)
    seed           : the hidden per-sensor errors and the noise stream derive from it
    period         : nominal frame period (s)
    capsule_geometry : :class:`RingGeometry` of the capsule magnet
    earth_field_T  : uniform background field (3,) T in the bed frame
    capsule_point_dipole : model the capsule as a point dipole instead of the ring
                     (for checks against the estimator's own model only)

    ``calibration`` is what the software knows (identity until :meth:`set_calibration`);
    the true errors stay hidden. There is no wall clock here: pacing is the caller's
    job, and a stalled stream (:meth:`stall`) raises :class:`StaleFrame` immediately.
    """

    name = "array (sim)"

    def __init__(
        self,
        sources: Callable[[], FieldSources],
        sensor_positions=None,
        errors: ArrayErrors | None = None,
        seed: int = 0,
        period: float = 0.01,
        capsule_geometry: RingGeometry | None = None,
        earth_field_T=EARTH_FIELD_T,
        capsule_point_dipole: bool = False,
    ):
        super().__init__()
        s = grid_positions() if sensor_positions is None else np.asarray(sensor_positions, float)
        if s.ndim != 2 or s.shape[1] != 3 or len(s) < 1:
            raise ValueError(f"sensor_positions must have shape (N, 3), got {s.shape}")
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        self._s = s
        self._period = float(period)
        self._sources = sources
        self.errors = errors if errors is not None else ArrayErrors()
        self.geometry = capsule_geometry if capsule_geometry is not None else RingGeometry()
        self._quad = ring_quadrature(self.geometry.od, self.geometry.id, self.geometry.length)
        self.earth_field_T = np.asarray(earth_field_T, dtype=float).reshape(3)
        self.capsule_point_dipole = bool(capsule_point_dipole)
        rng = np.random.default_rng(seed)
        n = len(s)
        e = self.errors
        gains = 1.0 + e.gain_sigma * rng.standard_normal((n, 3))
        rot = _small_rotation(e.misalignment_sigma_rad * rng.standard_normal((n, 3)))
        gain = gains[:, :, None] * rot  # raw = diag(g) R true
        offset = rng.uniform(-e.offset_max_T, e.offset_max_T, (n, 3))
        dead = np.zeros(n, bool)
        for i in e.dead:
            if not 0 <= i < n:
                raise ValueError(f"ArrayErrors.dead index {i} outside 0..{n - 1}")
            dead[i] = True
        self._truth = _Truth(gain, offset, dead)
        self._any_dead = bool(dead.any())
        self._no_sensor = np.zeros(n, bool)
        self._earth_rows = np.broadcast_to(self.earth_field_T, s.shape).copy()
        self._ring_cache: tuple | None = None
        self._q2 = ring_shape_moment(self.geometry.od, self.geometry.id, self.geometry.length)
        self._act_cache: tuple | None = None
        self._rng = np.random.default_rng([seed, 1])  # the frames' noise
        self._seed = int(seed)
        self._seq = 0
        self._stalled = False
        self._blind = False
        self._cal = SensorCalibration.identity(n)
        compiled.warm_up()  # the frame's kernels compiled or loaded now, not in a tick

    # -- interface ----------------------------------------------------------
    @property
    def sensor_positions(self) -> np.ndarray:
        return self._s.copy()

    @property
    def period(self) -> float:
        return self._period

    @property
    def calibration(self) -> SensorCalibration:
        return self._cal

    def set_calibration(self, calibration: SensorCalibration) -> None:
        """Install a calibration the software has fitted (e.g. by the in-situ sweep)."""
        n = len(self._s)
        if calibration.offset.shape != (n, 3) or calibration.gain.shape != (n, 3, 3):
            raise ValueError(f"calibration must be for {n} sensors")
        self._cal = calibration

    def blind(self, blinded: bool = True) -> None:
        """Fault injection: while blinded, the frames come on time but every sensor reads
        invalid (as saturated), so the capsule cannot be located: the localization is lost
        and, once the array sees again, found by its global search."""
        self._blind = bool(blinded)

    def stall(self, stalled: bool = True) -> None:
        """Fault injection: while stalled, :meth:`read_frame` raises StaleFrame."""
        self._stalled = bool(stalled)

    def true_field(self, src: FieldSources) -> np.ndarray:
        """(N, 3) T: the field at the sensors, before any sensor error.

        Earth field + the capsule's point-dipole field and, for the ring, its first shape
        correction (:func:`ring_l2_field`), both every frame at the exact pose, plus the
        cached rest of the quadrature ring (see :meth:`_ring_correction`) + the actuator
        sphere's field (exactly a dipole; from its tensor while the arm stands still: the
        field is linear in the moment, which turns every frame). The frame's point
        dipoles are evaluated in one call of the kernel.
        """
        if compiled.KERNEL == "numba":
            return self._true_field_compiled(src)
        b = self._earth_rows.copy()
        offsets, moments = [], []  # the point dipoles evaluated directly
        if src.capsule_present:
            m = np.asarray(src.capsule_moment, dtype=float).reshape(3)
            c = np.asarray(src.capsule_position, dtype=float).reshape(3)
            offsets.append(self._s - c)
            moments.append(m)
            if not self.capsule_point_dipole:
                b += ring_l2_field(self._s, c, src.capsule_axis, m, self._q2)
                b += (self._ring_correction(src) @ m).reshape(-1, 3)
        ma = np.asarray(src.actuator_moment, dtype=float).reshape(3)
        if ma[0] != 0.0 or ma[1] != 0.0 or ma[2] != 0.0:
            pa = np.asarray(src.actuator_position, dtype=float).reshape(3)
            tensor = self._actuator_tensor(pa)
            if tensor is None:
                offsets.append(self._s - pa)
                moments.append(ma)
            else:
                b += (tensor @ ma).reshape(-1, 3)
        if len(offsets) == 1:
            b += dipole_field_at(offsets[0], moments[0])
        elif offsets:
            b += dipole_field_at(np.array(offsets), np.array(moments)[:, None, :]).sum(axis=0)
        return b

    def _true_field_compiled(self, src: FieldSources) -> np.ndarray:
        """:meth:`true_field` by the compiled kernels of :mod:`core.compiled` (the same
        terms, written out per sensor; tests/test_compiled.py holds the two together)."""
        b = self._earth_rows.copy()
        if src.capsule_present:
            m = np.asarray(src.capsule_moment, dtype=float).reshape(3)
            c = np.asarray(src.capsule_position, dtype=float).reshape(3)
            compiled.add_dipole_field(self._s, c, m, b)
            if not self.capsule_point_dipole:
                a = np.asarray(src.capsule_axis, dtype=float).reshape(3)
                compiled.add_ring_l2_field(self._s, c, a / math.sqrt(a @ a), m, self._q2, b)
                compiled.add_tensor_field(self._ring_correction(src), m, b)
        ma = np.asarray(src.actuator_moment, dtype=float).reshape(3)
        if ma[0] != 0.0 or ma[1] != 0.0 or ma[2] != 0.0:
            pa = np.asarray(src.actuator_position, dtype=float).reshape(3)
            tensor = self._actuator_tensor(pa)
            if tensor is None:
                compiled.add_dipole_field(self._s, pa, ma, b)
            else:
                compiled.add_tensor_field(tensor, ma, b)
        return b

    def _actuator_tensor(self, p: np.ndarray) -> np.ndarray | None:
        """(3N, 3) T/(A·m²): the actuator's dipole tensor K/r³ (3 r̂ r̂ᵀ − I) at the sensors
        once its position ``p`` (3,) m repeats (built then, exact: the arm stands still and
        only the moment turns); None while it moves (its field is then evaluated
        directly)."""
        cache = self._act_cache
        if cache is not None and np.array_equal(p, cache[0]):
            if cache[1] is None:
                cache = self._act_cache = (cache[0], dipole_tensor_at(self._s - p).reshape(-1, 3))
            return cache[1]
        self._act_cache = (p.copy(), None)
        return None

    #: the rest of the ring's field (quadrature ring − dipole − l = 2 term) is recomputed
    #: when the capsule has moved more than this (m) or its axis turned more than this
    #: (rad). That rest is ≤ 0.28 µT at 6 cm above the array (the dipole 860 µT, the l = 2
    #: term 2.1 µT) and ≤ 0.03 µT at 8 cm; moved and turned by both tolerances, the stale
    #: rest is off by ≤ 0.09 µT at 6 cm (the lowest tube height) and ≤ 0.011 µT at the
    #: nominal 8 cm (measured over random poses; tests/test_sim_array.py checks it): below
    #: the 0.15 µT LSB and a sixth of the 0.6 µT noise at worst. The capsule wobbles by
    #: ~0.1 mm and ~0.5 mrad per 10 ms frame.
    RING_CACHE_POS_M = 2e-3
    RING_CACHE_AXIS_RAD = 0.025

    def _ring_correction(self, src: FieldSources) -> np.ndarray:
        """(3N, 3) tensor C (rows: sensor, axis) with B_ring = B_dipole + B₂ + C·m for the
        capsule's pose (B₂: :func:`ring_l2_field`).

        The ring's field is linear in its moment, B = T(c, axis)·m, so T depends only on
        the centre and the axis, which move slowly compared with the moment (the capsule
        rolls at up to hundreds of °/s). The dipole and l = 2 parts are evaluated every
        frame in :meth:`true_field`; the rest C = T − T_dipole − T₂ of the quadrature
        (:func:`ring_tensor`) is recomputed only when the pose has changed by the cache
        tolerances.
        """
        cl = np.asarray(src.capsule_position, dtype=float).reshape(3).tolist()
        al = np.asarray(src.capsule_axis, dtype=float).reshape(3).tolist()
        n = math.sqrt(al[0] * al[0] + al[1] * al[1] + al[2] * al[2])
        al = [al[0] / n, al[1] / n, al[2] / n]
        cache = self._ring_cache
        if cache is not None:
            c0, a0 = cache[0], cache[1]
            dc = (cl[0] - c0[0]) ** 2 + (cl[1] - c0[1]) ** 2 + (cl[2] - c0[2]) ** 2
            da = (al[0] - a0[0]) ** 2 + (al[1] - a0[1]) ** 2 + (al[2] - a0[2]) ** 2
            if dc <= self.RING_CACHE_POS_M**2 and da <= self.RING_CACHE_AXIS_RAD**2:
                return cache[2]
        c, a = np.array(cl), np.array(al)
        g = self.geometry
        rest = ring_tensor(self._s, c, a, g.od, g.id, g.length, self._quad)
        rest -= dipole_tensor_at(self._s - c)  # minus the dipole part
        for k, e in enumerate(np.eye(3)):  # and the l = 2 part, column k
            rest[:, :, k] -= ring_l2_field(self._s, c, a, e, self._q2)
        cache = self._ring_cache = (cl, al, rest.reshape(-1, 3))
        return cache[2]

    def sense(self, true_field: np.ndarray, noise: bool = True):
        """Apply the sensor model to a true field (N, 3) T → (raw (N, 3) T, valid (N,))."""
        t = self._truth
        e = self.errors
        if compiled.KERNEL == "numba":
            raw = np.empty_like(t.offset)
            compiled.apply_gain(t.gain, np.ascontiguousarray(true_field, dtype=float),
                                t.offset, raw)
        else:
            raw = np.einsum("nij,nj->ni", t.gain, true_field)
            raw += t.offset
        if noise and e.noise_T > 0:
            raw += e.noise_T * self._rng.standard_normal(raw.shape)
        if e.lsb_T > 0:
            raw = np.rint(raw * (1.0 / e.lsb_T)) * e.lsb_T
        lim = e.saturation_T
        if raw.max() >= lim or raw.min() <= -lim:  # rare: clip and flag (HOFL)
            sat = np.any(np.abs(raw) >= lim, axis=1)
            raw = np.clip(raw, -lim, lim)
        else:
            sat = self._no_sensor
        if self._any_dead:
            raw[t.dead] = 0.0
            return raw, ~(sat | t.dead)
        return raw, ~sat

    def read_frame(self, timeout: float | None = None) -> MagFrame:
        if self.closed:
            raise StaleFrame("array (sim) is closed")
        if self._stalled:
            raise StaleFrame(
                f"array (sim): stream stalled, no frame within {timeout or self._period:.3g} s"
            )
        src = self._sources()
        raw, valid = self.sense(self.true_field(src))
        if self._blind:
            valid = np.zeros_like(valid)
        self._seq += 1
        return MagFrame(seq=self._seq, t=float(src.t), readings=raw, valid=valid)

    def background(self, n_avg: int = 100) -> np.ndarray:
        """(N, 3) T: a no-magnet capture (Earth field + offsets), averaged over ``n_avg``
        noisy frames (computed in closed form: noise σ/√n_avg).

        The session's one capture: its noise comes from its own stream (seed, n_avg), so
        asking again (a recorder writing the layout) gives the same capture and leaves the
        frames' noise — and so the run — as it was."""
        t = self._truth
        e = self.errors
        bg = np.einsum("nij,j->ni", t.gain, self.earth_field_T) + t.offset
        if e.noise_T > 0:
            rng = np.random.default_rng([self._seed, 2, int(n_avg)])
            bg = bg + e.noise_T / np.sqrt(n_avg) * rng.standard_normal(bg.shape)
        return bg

    def _shutdown(self) -> None:
        pass
