"""Lumens for the simulated world: a 3-D centreline with a (varying) inner radius.

A :class:`Tube` is built from centreline points (M, 3) m and natural inner radii
(M,) m. The points are interpolated by a cubic spline in chord length and
resampled densely (≤ 1 mm), so ``point``/``tangent`` are smooth and the arc
length ``s`` (m) is the true length along the curve. A rotation-minimizing
(parallel-transport) frame ``(t, u1, u2)`` is carried along, so that a roll angle
measured in it does not change when the capsule moves through a bend.

Named tubes (:func:`make_tube`, :data:`TUBE_NAMES`) are placed above the sensor
array (bed frame, sensors in z = 0, z up) at ``WorldParams.tube_height_m``:

* ``straight`` — 0.30 m along +x, a loose pig colon (natural Ø 32 mm, flattened);
* ``phantom`` — the same 0.30 m straight path, a bore of tissue *held open* slightly
  wider than the capsule (the paper's Sec. III-B idealization, "a fixed tubular
  intestine"): no drape, no lumen to open ahead (no nose/peel term), a closed section in
  torsion (≈ 45× stiffer than the flattened colon); the same Coulomb + mucus-film slip;
* ``colon155`` — 155 mm planar curve, a loose pig colon (like the paper's ex-vivo
  colon): the console's default world;
* ``intestine`` — a seeded, winding small-intestine path of
  ``WorldParams.intestine_length_m`` within the array area, bends ≥ 3.5 cm radius, a
  loose lumen of natural Ø 25 mm with seeded strictures (natural Ø below the capsule's:
  the only places the wall is distended).

A tube's ``wall`` is ``"loose"`` (soft tissue: a flattened tube that keeps its natural
perimeter 2π·r; the capsule lies in its trough under the draped wall, has room to move
sideways, passes torque to a wall that twists as an open section) or ``"open"`` (a
bore of tissue held open at radius r: the capsule lies at its bottom, the wall twists as
a closed ring).

Files (:func:`load_tube`): ``.json`` ``{"name"?, "centreline": [[x, y, z], ...],
"radius": r | [r, ...]}`` (m; ``"centreline_mm"``/``"radius_mm"`` in mm also
accepted), ``.csv`` with header ``x,y,z,radius`` (m; or ``x_mm,y_mm,z_mm,radius_mm``),
``.npz`` with arrays ``centreline`` (M, 3) and ``radius`` (M,) or scalar.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from hardware.sim.params import WorldParams

TUBE_NAMES = ("straight", "colon155", "intestine", "phantom")
#: a tube's wall: soft flattened tissue, or a bore of tissue held open (see the module doc)
WALL_KINDS = ("loose", "open")

_RESAMPLE_M = 0.001  # dense resampling step (m)


class TubeError(ValueError):
    """A tube definition is invalid; the message names the source, the field and the fault."""


class Tube:
    """A lumen: smooth centreline (m) with natural inner radius (m) along arc length s (m)."""

    def __init__(self, centreline, radius, name: str = "tube", source: str | None = None,
                 wall: str = "loose", on_bench: bool = False):
        src = source or f"tube {name!r}"
        if wall not in WALL_KINDS:
            raise TubeError(f"{src}: wall must be one of {', '.join(WALL_KINDS)}, got {wall!r}")
        self.wall = wall
        #: an ex-vivo segment lying on a bench (its platform resists the wall's turning:
        #: WorldParams.bench_friction), not a bowel in the abdomen
        if not isinstance(on_bench, bool):
            raise TubeError(f"{src}: on_bench must be true or false, got {on_bench!r}")
        self.on_bench = on_bench
        p = np.asarray(centreline, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise TubeError(f"{src}: centreline must have shape (M, 3), got {p.shape}")
        if len(p) < 2:
            raise TubeError(f"{src}: centreline needs at least 2 points, got {len(p)}")
        if not np.all(np.isfinite(p)):
            bad = int(np.argwhere(~np.isfinite(p))[0, 0])
            raise TubeError(f"{src}: centreline point {bad} is not finite: {p[bad].tolist()}")
        r = np.asarray(radius, dtype=float)
        if r.ndim == 0:
            r = np.full(len(p), float(r))
        if r.shape != (len(p),):
            raise TubeError(
                f"{src}: radius must be a number or have shape ({len(p)},), got {r.shape}"
            )
        if not np.all(np.isfinite(r)):
            bad = int(np.argwhere(~np.isfinite(r))[0, 0])
            raise TubeError(f"{src}: radius {bad} is not finite: {r[bad]}")
        if np.any(r <= 0):
            bad = int(np.argwhere(r <= 0)[0, 0])
            raise TubeError(f"{src}: radius must be > 0 m, radius[{bad}] = {r[bad]}")
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        if np.any(seg < 1e-6):
            bad = int(np.argwhere(seg < 1e-6)[0, 0])
            raise TubeError(
                f"{src}: centreline points {bad} and {bad + 1} coincide (duplicated point "
                f"{p[bad].tolist()}); consecutive points must be ≥ 1 µm apart"
            )
        self.name = str(name)
        self.control_points = p
        self.control_radius = r
        # cubic spline in chord length, then dense resampling
        u = np.concatenate([[0.0], np.cumsum(seg)])
        if len(p) >= 3:
            spl = CubicSpline(u, p, bc_type="natural")
            n = max(2, int(math.ceil(u[-1] / (0.25 * _RESAMPLE_M))) + 1)
            uu = np.linspace(0.0, u[-1], n)
            pts = spl(uu)
        else:
            n = max(2, int(math.ceil(u[-1] / _RESAMPLE_M)) + 1)
            uu = np.linspace(0.0, u[-1], n)
            pts = p[0] + (uu / u[-1])[:, None] * (p[1] - p[0])
        s_fine = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        self._length = float(s_fine[-1])
        m = max(2, int(math.ceil(self._length / _RESAMPLE_M)) + 1)
        self._ds = self._length / (m - 1)
        s = np.linspace(0.0, self._length, m)
        u_of_s = np.interp(s, s_fine, uu)
        if len(p) >= 3:
            self._p = spl(u_of_s)
            d = spl(u_of_s, 1)
        else:
            self._p = p[0] + (u_of_s / u[-1])[:, None] * (p[1] - p[0])
            d = np.broadcast_to(p[1] - p[0], (m, 3)).copy()
        self._t = d / np.linalg.norm(d, axis=1, keepdims=True)
        self._s = s
        self._r = np.interp(u_of_s, u, r)
        self._u1 = _parallel_transport(self._t, self._p)
        # curvature radius from the spline's tangent turn per step
        cosang = np.clip(np.einsum("ij,ij->i", self._t[1:], self._t[:-1]), -1.0, 1.0)
        ang = np.arccos(cosang)
        with np.errstate(divide="ignore"):
            rc = np.where(ang > 1e-12, self._ds / np.maximum(ang, 1e-300), np.inf)
        self._min_curvature_radius = float(np.min(rc)) if len(rc) else math.inf
        self._lateral = _lateral_frame(self._t, self._u1, self._ds)
        # python lists for the world's per-step scalar look-ups
        self._pl = self._p.tolist()
        self._tl = self._t.tolist()
        self._ul = self._u1.tolist()
        self._rl = self._r.tolist()
        self._latl = np.column_stack(self._lateral).tolist()

    def set_radius_profile(self, s, radius) -> None:
        """Replace the natural radius (m) along the dense samples by the profile
        ``radius`` (m) at arc lengths ``s`` (m), linearly interpolated (a profile finer than
        the control points: the seeded intestine's strictures)."""
        r = np.interp(self._s, np.asarray(s, float), np.asarray(radius, float))
        if not np.all(r > 0):
            raise TubeError(f"tube {self.name!r}: radius profile must be > 0 m")
        self._r = r
        self._rl = r.tolist()
        self.control_radius = np.interp(self._control_s(), self._s, r)

    def _control_s(self) -> np.ndarray:
        """Arc length (m) of the nearest dense sample to each control point."""
        d = self.control_points[:, None, :] - self._p[None, :, :]
        return self._s[np.argmin(np.einsum("ijk,ijk->ij", d, d), axis=1)]

    # -- geometry -------------------------------------------------------------------------
    @property
    def length(self) -> float:
        """Arc length (m)."""
        return self._length

    @property
    def min_curvature_radius(self) -> float:
        """Smallest bend radius along the centreline (m); inf for a straight tube."""
        return self._min_curvature_radius

    @property
    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s (K,), points (K, 3), radius (K,)) of the dense resampling (≈ 1 mm)."""
        return self._s, self._p, self._r

    def _interp(self, arr: np.ndarray, s) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=float), 0.0, self._length)
        x = s / self._ds
        i = np.clip(np.floor(x).astype(int), 0, len(self._s) - 2)
        w = (x - i)[..., None] if arr.ndim == 2 else (x - i)
        return arr[i] * (1 - w) + arr[i + 1] * w

    def point(self, s) -> np.ndarray:
        """Centreline point(s) (…, 3) m at arc length(s) s (m), clipped to [0, length]."""
        return self._interp(self._p, s)

    def tangent(self, s) -> np.ndarray:
        """Unit tangent(s) (…, 3) at s (m), pointing towards increasing s."""
        t = self._interp(self._t, s)
        return t / np.linalg.norm(t, axis=-1, keepdims=True)

    def radius(self, s) -> np.ndarray | float:
        """Natural inner radius (m) at s (m)."""
        r = self._interp(self._r, s)
        return float(r) if np.ndim(r) == 0 else r

    def frame(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, u1, u2) at s: tangent and the parallel-transported normals, u2 = t × u1."""
        t = self.tangent(s)
        u1 = self._interp(self._u1, s)
        u1 = u1 - np.dot(u1, t) * t
        u1 /= np.linalg.norm(u1)
        return t, u1, np.cross(t, u1)

    def frame_fast(self, s: float):
        """Plain-float version of (point, t, u1, u2, radius) for the integrator (tuples)."""
        x = min(max(s, 0.0), self._length) / self._ds
        i = min(int(x), len(self._pl) - 2)
        w = x - i
        a, b = self._pl[i], self._pl[i + 1]
        p = (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))
        a, b = self._tl[i], self._tl[i + 1]
        t = (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))
        n = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
        t = (t[0] / n, t[1] / n, t[2] / n)
        a, b = self._ul[i], self._ul[i + 1]
        u = (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))
        d = u[0] * t[0] + u[1] * t[1] + u[2] * t[2]
        u = (u[0] - d * t[0], u[1] - d * t[1], u[2] - d * t[2])
        n = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        u = (u[0] / n, u[1] / n, u[2] / n)
        v = (t[1] * u[2] - t[2] * u[1], t[2] * u[0] - t[0] * u[2], t[0] * u[1] - t[1] * u[0])
        r = self._rl[i] + w * (self._rl[i + 1] - self._rl[i])
        return p, t, u, v, r

    def lateral_fast(self, s: float) -> tuple[tuple[float, float, float], float, float]:
        """(n_l, γ, κ_l) at s (plain floats): the horizontal lateral unit n_l = t × ẑ
        (normalized; to the right looking along the tube), the angle γ (rad) of the
        in-section vertical n_v = n_l × t from u1 towards u2, and the signed curvature
        κ_l = (dt/ds)·n_l (1/m) of the centreline towards n_l."""
        x = min(max(s, 0.0), self._length) / self._ds
        i = min(int(x), len(self._latl) - 2)
        w = x - i
        a, b = self._latl[i], self._latl[i + 1]
        q = [a[k] + w * (b[k] - a[k]) for k in range(6)]
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
        return (q[0] / n, q[1] / n, q[2] / n), math.atan2(q[4], q[3]), q[5]

    def project(self, p) -> tuple[float, np.ndarray]:
        """Nearest centreline point to ``p`` (3,) m: (s (m), lateral offset p − point(s) (3,))."""
        q = np.asarray(p, dtype=float).reshape(3)
        i = int(np.argmin(np.einsum("ij,ij->i", self._p - q, self._p - q)))
        best = (math.inf, 0.0)
        for j in (i - 1, i):
            if 0 <= j < len(self._p) - 1:
                a, b = self._p[j], self._p[j + 1]
                ab = b - a
                w = float(np.clip(np.dot(q - a, ab) / np.dot(ab, ab), 0.0, 1.0))
                dist = float(np.linalg.norm(q - (a + w * ab)))
                if dist < best[0]:
                    best = (dist, self._s[j] + w * self._ds)
        s = float(best[1])
        return s, q - self.point(s)

    def to_json(self) -> dict:
        """The file form (m) of this tube's control points: see :func:`load_tube`."""
        return {
            "name": self.name,
            "centreline": self.control_points.tolist(),
            "radius": self.control_radius.tolist(),
            "wall": self.wall,
            "on_bench": self.on_bench,
        }

    def __repr__(self) -> str:
        return (
            f"Tube({self.name!r}, length={self._length:.4f} m, radius "
            f"{self._r.min() * 1e3:.1f}–{self._r.max() * 1e3:.1f} mm, {self.wall} wall)"
        )


def _lateral_frame(t: np.ndarray, u1: np.ndarray, ds: float):
    """Per sample: n_l = t × ẑ normalized (K, 3) (u2 = t × u1 where the tube is vertical),
    cos γ, sin γ (K,) of n_v = n_l × t in the (u1, u2) frame, κ_l = (dt/ds)·n_l (K,)."""
    z = np.array([0.0, 0.0, 1.0])
    u2 = np.cross(t, u1)
    nl = np.cross(t, z)
    norm = np.linalg.norm(nl, axis=1, keepdims=True)
    nl = np.where(norm > 1e-6, nl / np.maximum(norm, 1e-300), u2)
    nv = np.cross(nl, t)
    cg = np.einsum("ij,ij->i", nv, u1)
    sg = np.einsum("ij,ij->i", nv, u2)
    dt = np.gradient(t, ds, axis=0) if len(t) > 2 else np.zeros_like(t)
    kl = np.einsum("ij,ij->i", dt, nl)
    return nl[:, 0], nl[:, 1], nl[:, 2], cg, sg, kl


def _parallel_transport(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Rotation-minimizing normals u1 (K, 3) along unit tangents t at points p (K, 3).

    The double-reflection method (Wang, Jüttler, Zheng, Liu 2008, ACM TOG 27(1)): reflect
    the frame in the plane bisecting the chord, then in the plane mapping the reflected
    tangent onto the next tangent; two reflections make a rotation.
    """
    k = len(t)
    u = np.empty_like(t)
    t0 = t[0]
    ref = np.array([0.0, 0.0, 1.0]) if abs(t0[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u0 = ref - np.dot(ref, t0) * t0
    u[0] = u0 / np.linalg.norm(u0)
    for i in range(k - 1):
        v1 = p[i + 1] - p[i]
        c1 = float(v1 @ v1)
        ui, ti = u[i], t[i]
        if c1 > 0:
            ul = ui - (2.0 / c1) * float(v1 @ ui) * v1
            tl = ti - (2.0 / c1) * float(v1 @ ti) * v1
        else:
            ul, tl = ui, ti
        v2 = t[i + 1] - tl
        c2 = float(v2 @ v2)
        un = ul - (2.0 / c2) * float(v2 @ ul) * v2 if c2 > 1e-30 else ul
        un = un - float(un @ t[i + 1]) * t[i + 1]
        u[i + 1] = un / np.linalg.norm(un)
    return u


# --------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------


def load_tube(path) -> Tube:
    """Read a tube from .json / .csv / .npz (formats in the module doc); clear errors."""
    path = Path(path)
    src = f"tube file {str(path)!r}"
    if not path.is_file():
        raise TubeError(f"{src}: no such file")
    readers = {".json": _read_json, ".csv": _read_csv, ".npz": _read_npz}
    ext = path.suffix.lower()
    if ext not in readers:
        raise TubeError(f"{src}: unknown extension {ext!r}; allowed: .json, .csv, .npz")
    try:
        pts, rad, name, *extra = readers[ext](path, src)
    except OSError as e:
        raise TubeError(f"{src}: cannot read ({e})") from None
    wall = extra[0] if extra else "loose"
    on_bench = extra[1] if len(extra) > 1 else False
    return Tube(pts, rad, name=name, source=src, wall=wall, on_bench=on_bench)


def _length_field(data: dict, key: str, src: str, what: str):
    """``data[key]`` (m) or ``data[key + '_mm']`` (mm) → (value, its scale to m)."""
    if key in data:
        return data[key], 1.0
    if key + "_mm" in data:
        return data[key + "_mm"], 1e-3
    raise TubeError(f"{src}: missing field {key!r} ({what})")


def _read_json(path: Path, src: str):
    """(centreline (M, 3) m, radius m, name) of a .json tube file."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise TubeError(f"{src}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise TubeError(f"{src}: top level must be an object with 'centreline', 'radius'")
    name = str(data.get("name", path.stem))
    pts, scale = _length_field(data, "centreline", src, "list of [x, y, z] in m")
    rad, rscale = _length_field(data, "radius", src, "m, a number or one per point")
    wall = data.get("wall", "loose")
    if wall not in WALL_KINDS:
        raise TubeError(f"{src}: 'wall' must be one of {', '.join(WALL_KINDS)}, got {wall!r}")
    on_bench = data.get("on_bench", False)
    if not isinstance(on_bench, bool):
        raise TubeError(f"{src}: 'on_bench' must be true or false, got {on_bench!r}")
    try:
        return (np.asarray(pts, dtype=float) * scale, np.asarray(rad, dtype=float) * rscale,
                name, wall, on_bench)
    except (TypeError, ValueError):
        raise TubeError(f"{src}: 'centreline' and 'radius' must be numbers") from None


def _read_csv(path: Path, src: str):
    """(centreline (M, 3) m, radius (M,) m, name) of a .csv tube file."""
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        raise TubeError(f"{src}: empty file")
    header = [h.strip().lower() for h in lines[0].split(",")]
    for cols, sc in ((["x", "y", "z", "radius"], 1.0),
                     (["x_mm", "y_mm", "z_mm", "radius_mm"], 1e-3)):
        if all(c in header for c in cols):
            idx, scale = [header.index(c) for c in cols], sc
            break
    else:
        raise TubeError(
            f"{src}: header must contain x,y,z,radius (m) or x_mm,y_mm,z_mm,radius_mm, "
            f"got {lines[0]!r}"
        )
    rows = []
    for k, ln in enumerate(lines[1:], start=2):
        parts = ln.split(",")
        try:
            rows.append([float(parts[i]) for i in idx])
        except (ValueError, IndexError):
            raise TubeError(f"{src}: line {k} is not {len(header)} numbers: {ln!r}") from None
    arr = np.asarray(rows, dtype=float).reshape(-1, 4) * scale
    return arr[:, :3], arr[:, 3], path.stem


def _read_npz(path: Path, src: str):
    """(centreline (M, 3) m, radius m, name) of a .npz tube file."""
    with np.load(path) as z:
        if "centreline" not in z or "radius" not in z:
            raise TubeError(f"{src}: needs arrays 'centreline' (M, 3) and 'radius'")
        return np.asarray(z["centreline"], float), np.asarray(z["radius"], float), path.stem


# --------------------------------------------------------------------------
# Named tubes
# --------------------------------------------------------------------------


def make_tube(name: str, seed: int = 0, params: WorldParams | None = None) -> Tube:
    """A named tube (see :data:`TUBE_NAMES`); ``seed`` shapes the ``intestine``."""
    p = params or WorldParams()
    key = str(name).strip().lower()
    h = p.tube_height_m
    if key == "straight":
        x = np.linspace(-0.15, 0.15, 2)
        pts = np.column_stack([x, np.zeros(2), np.full(2, h)])
        return Tube(pts, 0.5 * p.colon_inner_diameter_m, name="straight", on_bench=True)
    if key == "phantom":
        x = np.linspace(-0.15, 0.15, 2)
        pts = np.column_stack([x, np.zeros(2), np.full(2, h)])
        return Tube(pts, 0.5 * p.phantom_inner_diameter_m, name="phantom", wall="open")
    if key == "colon155":
        # a planar C-curve of 155 mm: arc of radius 0.12 m (74°), chord along +x, centred
        length, rc = 0.155, 0.12
        phi = np.linspace(-0.5 * length / rc, 0.5 * length / rc, 32)
        pts = np.column_stack([rc * np.sin(phi), rc * (1 - np.cos(phi)) - 0.01, np.full(32, h)])
        return Tube(pts, 0.5 * p.colon_inner_diameter_m, name="colon155", on_bench=True)
    if key == "intestine":
        return _make_intestine(seed, p)
    raise ValueError(f"unknown tube name {name!r}; allowed: {', '.join(TUBE_NAMES)}")


def _smooth_noise(rng: np.random.Generator, s: np.ndarray, wavelength: float, n: int = 6):
    """Zero-mean smooth noise of unit RMS along s: a few random sinusoids ≥ ``wavelength``."""
    out = np.zeros_like(s)
    for _ in range(n):
        lam = wavelength * (1.0 + 4.0 * rng.random())
        out += np.sin(2 * np.pi * s / lam + 2 * np.pi * rng.random())
    return out * math.sqrt(2.0 / n)


def _make_intestine(seed: int, p: WorldParams) -> Tube:
    """Seeded winding path: heading integrates a bounded random curvature; walls steer back."""
    rng = np.random.default_rng([0x1e57, int(seed)])
    ds = 0.005
    n = int(math.ceil(p.intestine_length_m / ds)) + 1
    kmax = 0.7 / p.intestine_min_curvature_radius_m  # margin for the spline
    hx, hy = 0.5 * p.intestine_region_m[0], 0.5 * p.intestine_region_m[1]
    margin = 2.0 * p.intestine_min_curvature_radius_m
    x, y = -hx + margin, -hy + margin
    th = rng.uniform(0, 2 * np.pi)
    kappa = 0.0
    xs, ys = [x], [y]
    for _ in range(n - 1):
        # Ornstein–Uhlenbeck curvature (correlation length ≈ 5 cm), clipped to the bend limit
        kappa += -kappa * ds / 0.05 + 0.6 * kmax * math.sqrt(2 * ds / 0.05) * rng.standard_normal()
        # steer towards the centre near the edges of the region
        ex = max(0.0, abs(x) - (hx - margin)) / margin
        ey = max(0.0, abs(y) - (hy - margin)) / margin
        if ex > 0 or ey > 0:
            want = math.atan2(-y, -x)
            err = (want - th + math.pi) % (2 * math.pi) - math.pi
            kappa = math.copysign(kmax, err) if abs(err) > 0.2 else kappa
        kappa = max(-kmax, min(kmax, kappa))
        th += kappa * ds
        x += ds * math.cos(th)
        y += ds * math.sin(th)
        xs.append(x)
        ys.append(y)
    s = np.arange(n) * ds
    z = p.tube_height_m + p.intestine_height_amplitude_m * np.clip(
        _smooth_noise(rng, s, 0.6) / math.sqrt(2.0), -1.0, 1.0
    )
    r0 = 0.5 * p.intestine_inner_diameter_m
    rad = r0 * (1.0 + p.intestine_diameter_variation * np.clip(
        _smooth_noise(rng, s, 0.05), -2.0, 2.0) / 2.0)
    pts = np.column_stack([xs, ys, z])[::4]  # control points every 2 cm; spline smooths
    tube = Tube(pts, rad[::4], name="intestine")
    s_fine = np.linspace(0.0, tube.length, int(math.ceil(tube.length / 0.001)) + 1)
    r_fine = np.interp(s_fine, s * (tube.length / s[-1]), rad)
    tube.set_radius_profile(s_fine, _strictures(rng, s_fine, r_fine, p))
    return tube


def _strictures(rng: np.random.Generator, s: np.ndarray, r: np.ndarray, p: WorldParams):
    """The radius profile ``r`` (m) along ``s`` (m) with seeded strictures: a Poisson
    number (mean length / spacing) of raised-cosine dips to the stricture radius over
    the stricture length, placed clear of the ends by a capsule length."""
    n = int(rng.poisson(s[-1] / p.intestine_stricture_spacing_m))
    lo, hi = p.capsule_length_m, s[-1] - p.capsule_length_m
    if n == 0 or hi <= lo:
        return r
    r = r.copy()
    r_s, half = 0.5 * p.intestine_stricture_diameter_m, 0.5 * p.intestine_stricture_length_m
    for c in np.sort(rng.uniform(lo, hi, n)):
        w = np.clip(np.abs(s - c) / half, 0.0, 1.0)
        dip = 0.5 * (1.0 + np.cos(np.pi * w))  # 1 at the centre, 0 beyond ± half
        r = np.minimum(r, r - dip * (r - r_s))
    return r
