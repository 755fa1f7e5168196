"""Scene aids that make the picture readable: the patient's outline, axes, a scale bar,
the estimate's uncertainty ellipsoid, the truth ghost's error and the tube's twist.

Display only (no physics): the outline and the bed are *estimates* of an adult lying
supine along the bed's x axis; the ellipsoid is the estimate's reported uncertainty; the
twist stripe draws the simulated world's ``twist_rad`` (the tube section around the
capsule turned by ψ, untwisted at ``TWIST_SPAN_M`` on either side: the simulated
bowel's free length to its fixation, ``WorldParams.twist_free_length_m``'s default).

Units: metres, radians; labels in mm and degrees.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import trimesh

from console.indicators import LOC_FAIR_MM, LOC_GOOD_MM

#: m: the patient bed under the array (display estimate: a 2.0 × 0.7 m table top)
BED_SIZE_M = (2.0, 0.70)
#: m: torso outline, an ellipse of these half-axes (x along the bed, y across) at
#: these heights above the sensor plane (supine adult: ≈ 20 cm antero-posterior depth)
TORSO_HALF_M = (0.36, 0.19)
TORSO_LEVELS_M = (0.02, 0.11, 0.20)
HEAD_OFFSET_M = 0.52  # head centre from the torso centre, towards −x (display estimate)
HEAD_RADIUS_M = 0.10
OUTLINE_RGB = (120, 110, 150)
SCALE_BAR_M = 0.10
TWIST_SPAN_M = 0.10
#: the 1-σ ellipsoid is drawn at this many σ (a 3-σ region holds the capsule ≈ 97 % of
#: the time for a Gaussian estimate in 3-D; stated in the View legend)
ELLIPSOID_SIGMAS = 3.0


def _ellipse(centre, half_x: float, half_y: float, n: int = 48) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, n + 1)
    c = np.asarray(centre, dtype=float)
    return np.column_stack([c[0] + half_x * np.cos(a), c[1] + half_y * np.sin(a),
                            np.full(n + 1, c[2])])


def segments(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def patient_outline(centre_xy) -> np.ndarray:
    """Line segments (K, 2, 3) m: torso ellipses at three heights and the head's circle."""
    cx, cy = float(centre_xy[0]), float(centre_xy[1])
    parts = [segments(_ellipse((cx, cy, z), *TORSO_HALF_M)) for z in TORSO_LEVELS_M]
    head = (cx - HEAD_OFFSET_M, cy, TORSO_LEVELS_M[1])
    parts.append(segments(_ellipse(head, HEAD_RADIUS_M, HEAD_RADIUS_M * 0.85)))
    parts.append(segments(np.array([[head[0], head[1] - HEAD_RADIUS_M * 0.85, head[2]],
                                    [head[0], head[1] + HEAD_RADIUS_M * 0.85, head[2]]])))
    return np.concatenate(parts)


def add_room(scene, sensor_positions: np.ndarray) -> None:
    """The patient bed, the patient's outline, the bed-frame axes and a 100 mm scale bar."""
    lo, hi = sensor_positions.min(axis=0), sensor_positions.max(axis=0)
    c = (lo + hi) / 2.0
    scene.add_box("/room/bed", color=(196, 200, 206),
                  dimensions=(BED_SIZE_M[0], BED_SIZE_M[1], 0.02),
                  position=(float(c[0]) - 0.35, float(c[1]), -0.024),
                  cast_shadow=False, receive_shadow=False)
    scene.add_line_segments("/room/patient", patient_outline(c[:2]), colors=OUTLINE_RGB,
                            thickness=1.5, thickness_units="screen")
    scene.add_label("/room/patient/label", "patient (outline)",
                    position=(float(c[0]) - HEAD_OFFSET_M, float(c[1]) + 0.13, 0.12),
                    font_screen_scale=0.7)
    scene.add_frame("/room/axes", axes_length=0.08, axes_radius=0.003,
                    position=(float(lo[0]) - 0.06, float(lo[1]) - 0.06, 0.0))
    for name, v in (("x", (0.095, 0, 0)), ("y", (0, 0.095, 0)), ("z", (0, 0, 0.095))):
        scene.add_label(f"/room/axes/{name}", name, position=v, font_screen_scale=0.7)
    x0, y0 = float(hi[0]) - SCALE_BAR_M, float(lo[1]) - 0.05
    ticks = [[[x0 + k * 0.01, y0, 0.001], [x0 + k * 0.01, y0 + (0.012 if k % 5 == 0
                                                              else 0.006), 0.001]]
             for k in range(11)]
    bar = np.array([[[x0, y0, 0.001], [x0 + SCALE_BAR_M, y0, 0.001]]] + ticks, np.float32)
    scene.add_line_segments("/room/scale", bar, colors=(30, 30, 30), thickness=2.0,
                            thickness_units="screen")
    scene.add_label("/room/scale/label", "100 mm", position=(x0 + 0.05, y0 - 0.018, 0.001),
                    font_screen_scale=0.7, anchor="top-center")


def ellipsoid_mesh(cov: np.ndarray, sigmas: float = ELLIPSOID_SIGMAS,
                   subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) m (centred) and faces of the ``sigmas``-σ ellipsoid of the
    position covariance ``cov`` (3, 3) m²."""
    unit_v, faces = _unit_sphere(subdivisions)
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    axes = v * (sigmas * np.sqrt(np.clip(w, 0.0, None)))
    return (unit_v @ axes.T).astype(np.float32), faces


@functools.lru_cache(maxsize=4)
def _unit_sphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices, dtype=float), np.asarray(sphere.faces, dtype=np.int32)


def position_cov(est) -> np.ndarray | None:
    """The estimate's position covariance (3, 3) m²: ``info["position_cov_m2"]`` (the
    tracker's) if the localizer gives a finite one, else isotropic from a finite
    ``position_std_m``, else None (nothing to draw)."""
    cov = (est.info or {}).get("position_cov_m2")
    if cov is not None:
        c = np.asarray(cov, dtype=float)
        if c.shape == (3, 3) and np.all(np.isfinite(c)):
            return c
    std = float(est.position_std_m)
    return np.eye(3) * std ** 2 if math.isfinite(std) else None


def twisted_stripe(centreline: np.ndarray, radius: np.ndarray, normals: np.ndarray,
                   s: np.ndarray, s_capsule: float, twist_rad: float,
                   span: float = TWIST_SPAN_M) -> np.ndarray:
    """Points (M', 3) m of a line on the tube wall, straight when untwisted: turned by
    ``twist_rad`` at the capsule (arc length ``s_capsule``), linearly less to 0 at ``span``
    either side; only the stretch within ``span`` (plus a little) is returned."""
    lo, hi = max(float(s[0]), s_capsule - 1.2 * span), min(float(s[-1]), s_capsule + 1.2 * span)
    if hi - lo < 1e-3:
        return np.zeros((0, 3))
    # resampled finely enough for a many-turn helix (≥ 12 points a turn, 400 at least)
    n_pts = int(min(4000, max(400, 12 * abs(twist_rad) / (2 * math.pi) * 2.4)))
    sq = np.linspace(lo, hi, n_pts)
    c = np.column_stack([np.interp(sq, s, centreline[:, k]) for k in range(3)])
    n = np.column_stack([np.interp(sq, s, normals[:, k]) for k in range(3)])
    r = np.interp(sq, s, radius)
    t = np.gradient(c, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    n -= np.sum(n * t, axis=1, keepdims=True) * t
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    b = np.cross(t, n)
    ang = twist_rad * np.clip(1.0 - np.abs(sq - s_capsule) / span, 0.0, 1.0)
    ring = np.cos(ang)[:, None] * n + np.sin(ang)[:, None] * b
    return c + 1.02 * r[:, None] * ring


def twist_colour(twist_rad: float, limit_rad: float = math.pi) -> tuple[int, int, int]:
    """Green (untwisted) → amber → red at the clinical limit (≈ 180°, PHYSICS.md)."""
    f = min(1.0, abs(twist_rad) / limit_rad)
    if f < 0.5:
        g = f / 0.5
        return (int(39 + g * (230 - 39)), int(174 - g * (174 - 126)), int(96 - g * 62))
    g = (f - 0.5) / 0.5
    return (int(230 - g * 38), int(126 - g * 69), int(34 + g * 9))


def scene_legend_html() -> str:
    """What the colours and shapes in the scene mean (under *View*)."""

    def dot(rgb: str) -> str:
        return (f'<span style="display:inline-block;width:10px;height:10px;border-radius:5px;'
                f'background:{rgb};margin:0 3px 0 6px;"></span>')

    return (
        '<div style="font-size:0.8em;line-height:1.45;padding:2px 4px;">'
        "<b>Capsule colour = localization quality</b>:"
        f"{dot('#27ae60')}good σ ≤ {LOC_GOOD_MM:g} mm{dot('#e67e22')}fair "
        f"{LOC_GOOD_MM:g}–{LOC_FAIR_MM:g} mm{dot('#c0392b')}poor (> {LOC_FAIR_MM:g} mm or "
        f"not ok); the translucent ellipsoid is its {ELLIPSOID_SIGMAS:g}-σ region.<br>"
        f"{dot('#aa5adc')}violet ghost: the true pose (simulation), with the error in mm."
        "<br>Tube stripe: its twist (simulation), green → red at 180°. Magnet grey: not "
        "rotating. Patient and bed outlines are display estimates; scale bar 100 mm."
        "</div>"
    )
