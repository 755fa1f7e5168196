"""Display geometry for the console scene (meshes in metres, local frames documented).

Nothing here is physics: these are shapes to draw. Frames:

* capsule mesh: centred on the ring magnet, long axis along local +z, local +x is
  the magnet's moment direction (so the pose ``R = [m̂_c, ẑ × …, ω̂_c]`` places it).
* actuator halves: unit sphere split at z = 0 scaled to the magnet radius; the
  north half (z > 0) points along local +z, which the scene aligns with m̂_a.
* tube: a swept circle along a centreline, in world coordinates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

#: Capsule shell from the paper (Sec. IV-A): Ø 16 mm × 35 mm.
CAPSULE_DIAMETER_M = 0.016
CAPSULE_LENGTH_M = 0.035
#: Actuator magnet: N42 sphere Ø 50 mm (paper Sec. IV-A).
ACTUATOR_RADIUS_M = 0.025

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
CAPSULE_STL = STATIC_DIR / "capsule.stl"


def build_capsule_mesh(
    length: float = CAPSULE_LENGTH_M, diameter: float = CAPSULE_DIAMETER_M
) -> trimesh.Trimesh:
    """A cylinder with hemispherical caps, ``length`` overall (m), centred, axis +z."""
    if not (length > diameter > 0):
        raise ValueError(
            f"capsule length must exceed its diameter (> 0 m), got {length} m, {diameter} m"
        )
    r = diameter / 2.0
    mesh = trimesh.creation.capsule(height=length - diameter, radius=r, count=[24, 24])
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2.0)
    return mesh


def load_capsule_mesh(path: Path = CAPSULE_STL) -> trimesh.Trimesh:
    """The capsule asset from ``static/`` if present, else a freshly built one."""
    if path.is_file():
        mesh = trimesh.load_mesh(path)
        if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces):
            return mesh
    return build_capsule_mesh()


def hemisphere(
    radius: float, north: bool, n_lat: int = 12, n_lon: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """Closed hemisphere (vertices (V, 3) m, faces (F, 3)): z ≥ 0 if ``north``, with a flat cap."""
    sign = 1.0 if north else -1.0
    lat = np.linspace(0.0, np.pi / 2.0, n_lat + 1)[1:]  # polar angle from the pole
    lon = np.linspace(0.0, 2.0 * np.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(lat, lon, indexing="ij")  # (n_lat, n_lon)
    ring = np.stack(
        [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), sign * np.cos(th)], axis=-1
    ).reshape(-1, 3)
    pole = np.array([[0.0, 0.0, sign]])
    centre = np.zeros((1, 3))
    verts = np.concatenate([pole, ring, centre]) * radius
    parts: list[np.ndarray] = []
    j = np.arange(n_lon)
    jn = (j + 1) % n_lon
    # pole fan
    parts.append(np.stack([np.zeros(n_lon, int), 1 + j, 1 + jn], axis=-1))
    # quads between latitude rings
    for i in range(n_lat - 1):
        a, b = 1 + i * n_lon, 1 + (i + 1) * n_lon
        parts.append(np.stack([a + j, b + j, b + jn], axis=-1))
        parts.append(np.stack([a + j, b + jn, a + jn], axis=-1))
    # equator cap fan
    last = 1 + (n_lat - 1) * n_lon
    c = len(verts) - 1
    parts.append(np.stack([np.full(n_lon, c), last + jn, last + j], axis=-1))
    faces = np.concatenate(parts)
    if not north:  # keep outward winding after the mirror
        faces = faces[:, ::-1]
    return verts, faces.astype(np.int32)


def transport_frames(centreline) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangents and parallel-transported unit normals (M, 3) along ``centreline``
    (M, 3) m: the normals never flip or twist (the untwisted tube's wall lines)."""
    c = np.asarray(centreline, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2:
        raise ValueError(f"centreline must have shape (M>=2, 3), got {c.shape}")
    t = np.gradient(c, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    # initial normal: any vector not parallel to the first tangent
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.empty_like(c)
    n[0] = np.cross(t[0], ref)
    n[0] /= np.linalg.norm(n[0])
    for i in range(1, len(c)):
        v = n[i - 1] - np.dot(n[i - 1], t[i]) * t[i]
        nv = np.linalg.norm(v)
        n[i] = v / nv if nv > 1e-12 else n[i - 1]
    return t, n


def tube_mesh(centreline, radius, n_sides: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Swept-circle surface along ``centreline`` (M, 3) m with ``radius`` (M,) or scalar m.

    Uses parallel-transport frames (no twist flips). Returns (vertices (M·n, 3), faces).
    """
    c = np.asarray(centreline, dtype=float)
    r = np.broadcast_to(np.asarray(radius, dtype=float), (len(c),))
    t, n = transport_frames(c)
    b = np.cross(t, n)
    ang = np.linspace(0.0, 2.0 * np.pi, n_sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * n[:, None, :] + np.sin(ang)[None, :, None] * b[:, None, :]
    verts = (c[:, None, :] + r[:, None, None] * ring).reshape(-1, 3)
    k = np.arange(len(c) - 1)[:, None]  # ring index
    j = np.arange(n_sides)[None, :]
    jn = (j + 1) % n_sides
    a0, a1 = k * n_sides + j, k * n_sides + jn
    b0, b1 = (k + 1) * n_sides + j, (k + 1) * n_sides + jn
    faces = np.concatenate(
        [np.stack([a0, b0, b1], -1).reshape(-1, 3), np.stack([a0, b1, a1], -1).reshape(-1, 3)]
    )
    return verts.astype(np.float32), faces.astype(np.int32)


def main() -> int:
    """Write ``static/capsule.stl`` (python -m console.meshes)."""
    STATIC_DIR.mkdir(parents=True, exist_ok=True)
    build_capsule_mesh().export(CAPSULE_STL)
    print(f"wrote {CAPSULE_STL}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
