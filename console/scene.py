"""The 3-D scene of the operator console (viser), drawn from Snapshots only.

:class:`SceneView` owns every scene node. ``update(snapshot, field_T)`` moves them;
it is called by the console's display thread at ~25 Hz (never by the control
loop) inside ``server.atomic()``. Geometry only — orientations follow DESIGN.md:
m̂_a = Rz(θaz) Ry(−θay) Rx(θax) ẑ, so the actuator's local frame is
R_world_actuator = Rz(θaz) Ry(−θay) Rx(θax) (x̂ → ω̂_a, ẑ → m̂_a).

The scene is split by job: static geometry (:func:`add_bed`, :class:`SensorGrid`,
:func:`add_tube`) is built once; each moving object (:class:`CapsuleMarker` for the
estimate and the simulated truth, :class:`HeadingArrow`, :class:`ActuatorMarker`,
:class:`ArmLinks`, :class:`GeometryOverlay`, :class:`Trail`) owns its nodes and has
``update(…)`` / ``hide()``. They share one :class:`NodeWriter`, which sends a property
only when it changed.

Units: metres in the scene; labels in mm and degrees.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import trimesh
import viser
import viser.transforms as vtf

from console import meshes, scene_aids
from console.arm import UR5Model
from console.indicators import LOST_RGB, finite_axis, localization_quality, located
from core import actuation
from core.control_types import ControllerState, Snapshot
from core.layout import ARM_BASE_IN_BED_M
from core.types import CapsuleEstimate, SimTruth

# ---------------------------------------------------------------------------
# colours (RGB 0–255)
# ---------------------------------------------------------------------------
NORTH_RGB = (214, 48, 49)
SOUTH_RGB = (9, 132, 227)
#: the magnet's halves while it does not drive the capsule (any state but PROPELLING)
NORTH_GREY = (150, 128, 128)
SOUTH_GREY = (120, 128, 140)
CAPSULE_RGB = (240, 240, 235)
GHOST_RGB = (170, 90, 220)  # the simulated truth: violet, unlike any quality colour
TUBE_RGB = (232, 160, 160)
HEADING_RGB = (39, 174, 96)
AXIS_RGB = (243, 156, 18)
GEOMETRY_RGB = (155, 89, 182)
TRAIL_RGB = (52, 73, 94)
ARM_RGB = (127, 140, 141)
BED_RGB = (215, 218, 222)
NO_FIELD_RGB = (160, 160, 160)

#: Colour scale for |B| per sensor: log10 between these (T). The AK8963 saturates at
#: ±4912 µT per axis (datasheet), quiet sensors see the Earth's field (~50 µT).
FIELD_MIN_T = 10e-6
FIELD_MAX_T = 5000e-6

# viridis anchor colours (matplotlib's, sampled at 0, .25, .5, .75, 1)
_VIRIDIS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float
)

#: m, where the labels near the capsule and the magnet sit (bed frame), apart by ≥ 3 cm
#: across the bed and in height, so that they do not overlap from the operator's, the side
#: or the top view
LABEL_STATE_OFFSET_M = np.array([0.0, 0.05, 0.05])  # from the magnet
LABEL_GEOMETRY_OFFSET_M = np.array([0.0, -0.04, 0.01])  # from a third of the way up d
LABEL_ERROR_OFFSET_M = np.array([0.0, 0.03, -0.03])  # from the true capsule
LABEL_LOST_OFFSET_M = np.array([0.0, 0.0, 0.03])  # above the last located capsule

#: the slowly changing parts (the arm's pose, the ellipsoid's shape, the twist stripe) are
#: updated every this many scene updates (5 Hz at 25 Hz): each costs a few ms of the
#: display thread, which the web server shares
SLOW_EVERY_UPDATES = 5
#: °: the tube's twist label shows from this |ψ| on (the stripe itself always)
TWIST_LABEL_MIN_DEG = 10.0

TRAIL_MAX_POINTS = 2000
TRAIL_MIN_STEP_M = 0.001
#: the halo that makes the capsule findable at a glance (issue 26: a pale green capsule of
#: ≈ 20 px on green sensor squares): a translucent bright-yellow sphere of this radius (m)
#: around the estimate — the capsule is Ø 16 × 35 mm
HALO_RADIUS_M = 0.03
HALO_RGB = (255, 212, 0)
HALO_OPACITY = 0.3
#: m: a step between two trail points longer than this is not drawn (a glitch of the
#: estimate, or the capsule found again elsewhere): at the display's 25 Hz even a 20 mm/s
#: slide moves < 1 mm, so a 15 mm step is no path (issue 26: long dark spikes off the tube)
TRAIL_MAX_STEP_M = 0.015
#: the trail (up to 2000 segments) is re-sent only every this many scene updates
TRAIL_EVERY_UPDATES = 10


def field_colors(magnitude_T, lo: float = FIELD_MIN_T, hi: float = FIELD_MAX_T) -> np.ndarray:
    """Map |B| (N,) T to viridis RGB (N, 3) uint8 on a log scale from ``lo`` to ``hi``."""
    b = np.asarray(magnitude_T, dtype=float)
    s = (np.log10(np.clip(b, lo, hi)) - math.log10(lo)) / (math.log10(hi) - math.log10(lo))
    s = np.where(np.isfinite(b), s, 0.0)
    x = s * (len(_VIRIDIS) - 1)
    i = np.clip(np.floor(x).astype(int), 0, len(_VIRIDIS) - 2)
    f = (x - i)[..., None]
    rgb = _VIRIDIS[i] * (1.0 - f) + _VIRIDIS[i + 1] * f
    out = rgb.astype(np.uint8)
    out[~np.isfinite(b)] = NO_FIELD_RGB
    return out


def field_legend_html(lo: float = FIELD_MIN_T, hi: float = FIELD_MAX_T) -> str:
    """An HTML colour bar for the sensor colours (log scale, µT)."""
    stops = ", ".join(f"rgb({r:.0f},{g:.0f},{b:.0f})" for r, g, b in _VIRIDIS)
    span = math.log10(hi) - math.log10(lo)
    ticks = [lo] + [10.0**k for k in range(math.ceil(math.log10(lo) + 0.3),
                                           math.floor(math.log10(hi) - 0.2) + 1)] + [hi]

    def label(t: float) -> str:
        x = 100.0 * math.log10(t / lo) / span
        shift = "0" if x < 1 else ("-100%" if x > 99 else "-50%")
        return (f'<span style="position:absolute;left:{x:.1f}%;transform:translateX({shift});">'
                f"{t * 1e6:.0f}</span>")

    labels = "".join(label(t) for t in ticks)
    return (
        '<div style="font-size:0.8em;padding:2px 4px 14px 4px;">'
        '<div style="margin-bottom:3px;">Sensor field |B| (µT, log scale)</div>'
        f'<div style="height:10px;border-radius:3px;background:linear-gradient(to right,{stops});">'
        "</div>"
        f'<div style="position:relative;height:12px;margin-top:2px;">{labels}</div>'
        "</div>"
    )


def frame_from_axes(z_axis, x_hint) -> np.ndarray:
    """Rotation (3, 3), columns (x, y, z): z along ``z_axis``, x ⟂ z nearest ``x_hint``."""
    z = actuation.unit(z_axis, "z_axis")
    x = np.asarray(x_hint, dtype=float) - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def wxyz_from_matrix(R) -> np.ndarray:
    return vtf.SO3.from_matrix(np.asarray(R, dtype=float)).wxyz


def actuator_rotation(axis, theta_ax: float) -> np.ndarray:
    """R_world_actuator = Rz(θaz) Ry(−θay) Rx(θax) for ω̂_a = ``axis`` (DESIGN.md, eq. 2)."""
    taz, tay = actuation.direction_angles(axis, "actuator_axis")
    return actuation.rot_z(taz) @ actuation.rot_y(-tay) @ actuation.rot_x(theta_ax)


def capsule_rotation(axis, moment_dir) -> np.ndarray:
    """R_world_capsule: local ẑ → ω̂_c (long axis), local x̂ → m̂_c (⟂ part)."""
    if axis is None:
        # no axis yet: the axis is some direction ⟂ m̂_c; pick the horizontal one
        m = actuation.unit(moment_dir, "moment_dir")
        axis = np.cross(m, [0.0, 0.0, 1.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.array([1.0, 0.0, 0.0])
    return frame_from_axes(axis, moment_dir)


_UNSET = object()
_NO_R = np.full((3, 3), np.nan)  # no rotation sent yet (never equal to one)


def _finite3(v) -> np.ndarray | None:
    """``v`` as a finite (3,) float array, or None (absent, wrong shape, NaN)."""
    if v is None:
        return None
    a = np.asarray(v, dtype=float)
    return a if a.shape == (3,) and bool(np.all(np.isfinite(a))) else None


def _segments(points) -> np.ndarray:
    """Line segments (n−1, 2, 3) float32 joining consecutive ``points`` (n, 3)."""
    p = np.asarray(points, dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


class NodeWriter:
    """Assigns scene-node properties only when they change (each assignment is a message)."""

    def __init__(self) -> None:
        self._sent: dict[tuple[int, str], Any] = {}

    def set(self, handle: viser.SceneNodeHandle, name: str, value) -> None:
        key = (id(handle), name)
        old = self._sent.get(key, _UNSET)
        if old is not _UNSET:
            if isinstance(value, np.ndarray) or isinstance(old, np.ndarray):
                if np.shape(old) == np.shape(value) and np.array_equal(old, value):
                    return
            elif old == value:
                return
        setattr(handle, name, value)
        self._sent[key] = value.copy() if isinstance(value, np.ndarray) else value

    def place(self, handle: viser.SceneNodeHandle, position, R) -> None:
        """Show ``handle`` at ``position`` (3,) m with rotation ``R`` (3, 3), parent-from-local."""
        self.set(handle, "position", position)
        R = np.asarray(R, dtype=float)
        key = (id(handle), "R")
        if not np.array_equal(self._sent.get(key, _NO_R), R):  # (the conversion costs more
            self._sent[key] = R.copy()                          # than the comparison)
            self.set(handle, "wxyz", wxyz_from_matrix(R))
        self.set(handle, "visible", True)

    def show(self, visible: bool, *handles: viser.SceneNodeHandle) -> None:
        for handle in handles:
            self.set(handle, "visible", visible)


# ---------------------------------------------------------------------------
# static geometry: bed, sensor grid, tube
# ---------------------------------------------------------------------------
def add_bed(scene: viser.SceneApi, sensor_positions: np.ndarray, margin: float = 0.05) -> None:
    """The bed (a slab under the sensors, ``margin`` m beyond them) and a floor grid."""
    lo, hi = sensor_positions.min(axis=0), sensor_positions.max(axis=0)
    size = (hi - lo)[:2] + 2 * margin
    centre = (hi + lo) / 2.0
    scene.add_box(
        "/bed",
        color=BED_RGB,
        dimensions=(float(size[0]), float(size[1]), 0.012),
        position=(float(centre[0]), float(centre[1]), -0.007),
        flat_shading=False, cast_shadow=False, receive_shadow=False,
    )
    scene.add_grid(
        "/floor", width=2.0, height=2.0, cell_size=0.1, section_size=0.5,
        position=(0.0, 0.0, -0.0135), plane="xy", shadow_opacity=0.0,
    )


class SensorGrid:
    """One square per sensor at ``sensor_positions`` (N, 3) m, coloured by its |B|."""

    def __init__(self, scene: viser.SceneApi, sensor_positions: np.ndarray, writer: NodeWriter):
        self._writer = writer
        self._n = len(sensor_positions)
        self._shown: np.ndarray | None = None  # (N, 3) uint8, the colours last sent
        self.node = scene.add_point_cloud(
            "/sensors",
            points=sensor_positions.astype(np.float32),
            colors=np.tile(np.array(NO_FIELD_RGB, np.uint8), (self._n, 1)),
            point_size=0.013,
            point_shape="square",
            point_shading="flat",
            precision="float32",
        )

    #: a new set of colours is sent only when a square's colour has moved by at least this
    #: much (0–255, any channel) since the last one sent (≈ 2 % of the scale: about the
    #: smallest step of the viridis map one tells apart on a bedside screen; *estimate*)
    MIN_CHANGE = 6

    def show_field(self, field_T, *, slow: bool = True) -> None:
        """Colour the squares by ``field_T`` (N,) |B| in T; other shapes are ignored.

        Sent at the scene's slow cadence (``slow`` True: the caller's every
        SLOW_EVERY_UPDATES-th update), and only when a colour moved by ``MIN_CHANGE``: viser
        rebuilds the point cloud's material (a shader program) on every change of its
        colours, and in a browser without a GPU that cost the 3-D view most of its frame
        rate (measured: 18 frames/s with the squares alone recoloured at 25 Hz, 60 without
        the recolouring)."""
        b = np.asarray(field_T, dtype=float).reshape(-1)
        if b.shape != (self._n,) or not slow:
            return
        c = field_colors(b)
        if self._shown is not None and int(np.max(np.abs(
                c.astype(np.int16) - self._shown.astype(np.int16)))) < self.MIN_CHANGE:
            return
        self._shown = c
        self._writer.set(self.node, "colors", c)


def add_tube(scene: viser.SceneApi, centreline, radius) -> list[viser.SceneNodeHandle]:
    """The lumen wall (translucent) and its centreline; ``centreline`` (M, 3) m,
    ``radius`` (M,) m. Returns the two nodes."""
    c = np.asarray(centreline, dtype=float)
    verts, faces = meshes.tube_mesh(c, np.asarray(radius, dtype=float))
    wall = scene.add_mesh_simple(
        "/tube/wall", verts, faces, color=TUBE_RGB, opacity=0.22, side="double",
        cast_shadow=False, receive_shadow=False,
    )
    line = scene.add_line_segments(
        "/tube/centreline", _segments(c), colors=(200, 80, 80),
        thickness=1.5, thickness_units="screen",
    )
    return [wall, line]


# ---------------------------------------------------------------------------
# moving objects
# ---------------------------------------------------------------------------
def truth_pose(truth: SimTruth | None) -> tuple[np.ndarray, np.ndarray] | None:
    """(position (3,) m, R_world_capsule) of the simulated capsule, or None if not given
    (or not finite: a recording without it)."""
    if truth is None or not np.isfinite(truth.capsule_position_m).all():
        return None
    return truth.capsule_position_m, capsule_rotation(truth.capsule_axis_dir,
                                                      truth.capsule_moment_dir)


class CapsuleMarker:
    """A capsule mesh at a pose: the estimate (with its moment arrow) or the truth ghost."""

    def __init__(self, scene: viser.SceneApi, writer: NodeWriter, name: str,
                 mesh: trimesh.Trimesh, color: tuple[int, int, int], *,
                 opacity: float | None = None, moment_arrow: bool = False):
        self._writer = writer
        self.node = scene.add_mesh_simple(
            name, mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32),
            color=color, opacity=opacity, visible=False, cast_shadow=False,
            receive_shadow=False,
        )
        self.moment = None
        if moment_arrow:
            self.moment = scene.add_arrows(
                f"{name}/moment", np.array([[[0, 0, 0], [0.014, 0, 0]]], np.float32),
                colors=NORTH_RGB, shaft_radius=0.0012, head_radius=0.0025, head_length=0.004,
            )

    def update(self, position, R) -> None:
        self._writer.place(self.node, position, R)

    def arrows(self) -> tuple[viser.SceneNodeHandle, ...]:
        """The moment arrow (if any): hidden while the capsule is not located."""
        return () if self.moment is None else (self.moment,)

    def hide(self) -> None:
        self._writer.show(False, self.node)


class HeadingArrow:
    """The heading ω̂_dc in use, 5 cm long from the capsule centre."""

    LENGTH_M = 0.05

    def __init__(self, scene: viser.SceneApi, writer: NodeWriter):
        self._writer = writer
        self.node = scene.add_arrows(
            "/heading", np.array([[[0, 0, 0], [self.LENGTH_M, 0, 0]]], np.float32),
            colors=HEADING_RGB, shaft_radius=0.0015, head_radius=0.004, head_length=0.01,
            visible=False,
        )

    def update(self, p_c: np.ndarray, heading) -> None:
        h = actuation.unit(heading, "heading")
        self._writer.set(self.node, "points",
                         np.array([[p_c, p_c + self.LENGTH_M * h]], np.float32))
        self._writer.show(True, self.node)

    def hide(self) -> None:
        self._writer.show(False, self.node)


class Trail:
    """The capsule's path (≤ ``TRAIL_MAX_POINTS`` points ``TRAIL_MIN_STEP_M`` apart),
    re-sent every ``TRAIL_EVERY_UPDATES`` scene updates when it changed."""

    def __init__(self, scene: viser.SceneApi):
        self.node = scene.add_line_segments(
            "/trail", np.zeros((1, 2, 3), np.float32), colors=TRAIL_RGB,
            thickness=2.5, thickness_units="screen", visible=False,
        )
        self._points: list[np.ndarray] = []
        #: whether each point is joined to the one before it (False: a gap — the first
        #: point, one after lost frames, or a step longer than TRAIL_MAX_STEP_M)
        self._joined: list[bool] = []
        self._gap = True  # the next point starts a new piece of the line
        self._dirty = False
        self._since_flush = 0

    def add(self, p: np.ndarray) -> None:
        step = math.inf if not self._points else float(np.linalg.norm(p - self._points[-1]))
        if step < TRAIL_MIN_STEP_M:
            return
        self._points.append(p.copy())
        self._joined.append(not self._gap and step <= TRAIL_MAX_STEP_M)
        self._gap = False
        if len(self._points) > TRAIL_MAX_POINTS:
            cut = len(self._points) - TRAIL_MAX_POINTS
            del self._points[:cut]
            del self._joined[:cut]
        self._dirty = True

    def gap(self) -> None:
        """The capsule was not located (or not trusted): no line across what follows."""
        self._gap = True

    def reset(self) -> None:
        self._points.clear()
        self._joined.clear()
        self._gap = True
        self._dirty = True

    def points(self) -> np.ndarray:
        """The trail (K, 3) m, oldest first."""
        return np.array(self._points) if self._points else np.zeros((0, 3))

    def tick(self) -> None:
        """One scene update passed: flush if it is time and there is something new."""
        self._since_flush += 1
        if self._dirty and self._since_flush >= TRAIL_EVERY_UPDATES:
            self.flush()

    def pieces(self) -> list[np.ndarray]:
        """The trail split at its gaps: a list of (k, 3) m, oldest first."""
        out: list[list[np.ndarray]] = []
        for p, joined in zip(self._points, self._joined, strict=True):
            if joined and out:
                out[-1].append(p)
            else:
                out.append([p])
        return [np.array(q) for q in out]

    def segments(self) -> np.ndarray:
        """(k, 2, 3) the drawn segments: consecutive points joined, never across a gap."""
        if len(self._points) < 2:
            return np.zeros((0, 2, 3), np.float32)
        seg = _segments(np.array(self._points))
        return seg[np.asarray(self._joined[1:], dtype=bool)]

    def flush(self) -> None:
        self._since_flush = 0
        seg = self.segments()
        if len(seg):
            self.node.points = seg
            self.node.visible = True
        else:
            self.node.visible = False
        self._dirty = False


class ActuatorMarker:
    """The actuator sphere (red half = north along m̂_a) and its rotation axis ω̂_a."""

    def __init__(self, scene: viser.SceneApi, writer: NodeWriter):
        self._writer = writer
        r = meshes.ACTUATOR_RADIUS_M
        self.frame = scene.add_frame("/actuator", show_axes=False, visible=False)
        self.halves = []
        for half, north, color in (("north", True, NORTH_RGB), ("south", False, SOUTH_RGB)):
            v, f = meshes.hemisphere(r, north=north)
            self.halves.append(scene.add_mesh_simple(
                f"/actuator/{half}", v.astype(np.float32), f, color=color,
                cast_shadow=False, receive_shadow=False))
        # in the world frame (not the turning magnet's): above the magnet, over ω_a's label
        self.state_label = scene.add_label(
            "/actuator_state", "", anchor="bottom-center", font_screen_scale=0.9,
            visible=False)
        scene.add_label("/actuator/N", "N", position=(0.0, 0.0, r + 0.006),
                        anchor="center-center", font_screen_scale=0.7)
        self.axis = scene.add_arrows(
            "/actuator_axis", np.zeros((1, 2, 3), np.float32), colors=AXIS_RGB,
            shaft_radius=0.002, head_radius=0.005, head_length=0.012, visible=False,
        )
        self.axis_label = scene.add_label(
            "/actuator_axis/label", "ω_a", anchor="bottom-left", font_screen_scale=0.8,
            visible=False,
        )

    def update(self, p_a: np.ndarray, axis, theta_ax: float) -> None:
        """Place the magnet at ``p_a`` (3,) m: ω̂_a = ``axis``, turned to ``theta_ax`` rad."""
        w = self._writer
        a = np.asarray(axis, dtype=float)
        w.place(self.frame, p_a, actuator_rotation(axis, theta_ax))
        w.set(self.axis, "points", np.array([[p_a - 0.045 * a, p_a + 0.075 * a]], np.float32))
        w.show(True, self.axis)
        w.set(self.axis_label, "position", p_a + 0.08 * a)
        w.show(True, self.axis_label)
        w.set(self.state_label, "position", p_a + LABEL_STATE_OFFSET_M)

    def show_state(self, driving: bool, label: str = "") -> None:
        """Colours while the magnet drives the capsule (PROPELLING), grey otherwise, with
        ``label`` (the state) under it."""
        w = self._writer
        for h, rgb, grey in zip(self.halves, (NORTH_RGB, SOUTH_RGB), (NORTH_GREY, SOUTH_GREY),
                                strict=True):
            w.set(h, "color", rgb if driving else grey)
        w.set(self.state_label, "text", label)
        w.show(bool(label) and not driving, self.state_label)

    def hide(self) -> None:
        self._writer.show(False, self.frame, self.axis, self.axis_label, self.state_label)


class GeometryOverlay:
    """d (capsule → actuator, purple), the α = β = 0 reference (grey) and their label."""

    def __init__(self, scene: viser.SceneApi, writer: NodeWriter):
        self._writer = writer
        self.lines = scene.add_line_segments(
            "/geometry/lines", np.zeros((2, 2, 3), np.float32),
            colors=np.zeros((2, 2, 3), np.uint8), thickness=2.0, thickness_units="screen",
            visible=False,
        )
        self.label = scene.add_label(
            "/geometry/label", "", anchor="center-left", font_screen_scale=0.8, visible=False,
        )

    def update(self, snap: Snapshot, p_c: np.ndarray, p_a: np.ndarray) -> None:
        """Draw for capsule ``p_c`` and actuator ``p_a`` (m); hidden without a heading."""
        try:
            up = actuation.heading_frame(snap.heading) @ np.array([0.0, 0.0, 1.0])
        except ValueError:
            self.hide()
            return
        p = snap.params
        d = float(np.linalg.norm(p_a - p_c))
        w = self._writer
        w.set(self.lines, "points", np.array([[p_c, p_a], [p_c, p_c + d * up]], np.float32))
        w.set(self.lines, "colors",
              np.array([[GEOMETRY_RGB] * 2, [(150, 150, 150)] * 2], np.uint8))
        angles = f"α {math.degrees(p.alpha):.0f}° · β {math.degrees(p.beta):.0f}°"
        if ControllerState(snap.state) == ControllerState.PROPELLING:
            text = f"d {d * 1e3:.0f} mm · {angles}"  # the pose in use
        else:  # (issue 26: a measured d beside an α not yet applied read as one pose)
            text = (f"magnet {d * 1e3:.0f} mm away · set: d {p.d * 1e3:.0f} mm · {angles} "
                    "(applied at Start)")
        w.set(self.label, "text", text)
        # a third of the way up from the capsule, to −y: clear of the magnet's N, ω_a and
        # state (+y) and of the truth's error label (+y) in the top view as well
        w.set(self.label, "position", p_c + (p_a - p_c) / 3.0 + LABEL_GEOMETRY_OFFSET_M)
        w.show(True, self.lines, self.label)

    def hide(self) -> None:
        self._writer.show(False, self.lines, self.label)


class EstimateQuality:
    """The estimate's uncertainty ellipsoid (``ELLIPSOID_SIGMAS`` σ, from its covariance)
    in the colour of its localization quality (console.indicators thresholds); the
    capsule itself takes the same colour."""

    def __init__(self, scene: viser.SceneApi, writer: NodeWriter, capsule: CapsuleMarker):
        self._writer, self._capsule = writer, capsule
        v, f = scene_aids.ellipsoid_mesh(np.eye(3) * 1e-6)
        self.node = scene.add_mesh_simple(
            "/capsule/uncertainty", v, f, color=(39, 174, 96), opacity=0.3, visible=False,
            cast_shadow=False, receive_shadow=False)
        self._cov: np.ndarray | None = None

    def update(self, est: CapsuleEstimate, shape: bool = True) -> None:
        """Colour (every call) and, with ``shape``, the ellipsoid's shape when its size
        changed by more than 25 %."""
        q = localization_quality(est)
        if shape or self._cov is None:  # (at once for the first estimate)
            cov = scene_aids.position_cov(est)
            old = self._cov
            if cov is None:  # no finite uncertainty: no ellipsoid (not a stale one)
                self._cov = None
            elif old is None or abs(np.trace(cov) - np.trace(old)) > 0.25 * np.trace(old) \
                    or not np.allclose(cov, old, rtol=0.25, atol=0.25 * np.trace(old) / 3):
                v, _f = scene_aids.ellipsoid_mesh(cov)
                self._writer.set(self.node, "vertices", v)
                self._cov = cov
        self._writer.set(self.node, "color", q.rgb)
        self._writer.set(self._capsule.node, "color", tuple(
            int(0.55 * c + 0.45 * w) for c, w in zip(q.rgb, CAPSULE_RGB, strict=True)))
        if self._cov is None:
            self.hide()
        else:
            self._writer.place(self.node, np.asarray(est.position, float), np.eye(3))

    def hide(self) -> None:
        self._writer.show(False, self.node)


class TruthError:
    """Simulation only: a line from the estimate to the truth ghost and the error (mm)."""

    def __init__(self, scene: viser.SceneApi, writer: NodeWriter):
        self._writer = writer
        self.line = scene.add_line_segments(
            "/capsule/error", np.zeros((1, 2, 3), np.float32), colors=GHOST_RGB,
            thickness=2.0, thickness_units="screen", visible=False)
        self.label = scene.add_label("/capsule/error/label", "", anchor="top-left",
                                     font_screen_scale=0.75, visible=False)

    def update(self, p_est: np.ndarray, p_true: np.ndarray) -> None:
        err_mm = float(np.linalg.norm(p_true - p_est)) * 1e3
        w = self._writer
        w.set(self.line, "points", np.array([[p_est, p_true]], np.float32))
        w.set(self.label, "text", f"truth (sim) · error {err_mm:.1f} mm")
        w.set(self.label, "position", p_true + LABEL_ERROR_OFFSET_M)
        w.show(True, self.line, self.label)

    def hide(self) -> None:
        self._writer.show(False, self.line, self.label)


class TwistStripe:
    """Simulation only: a line along the tube wall that the simulated twist ψ turns
    around the capsule (straight when untwisted), coloured green → red at 180°."""

    def __init__(self, scene: viser.SceneApi, writer: NodeWriter, centreline, radius):
        self._writer = writer
        self.c = np.asarray(centreline, dtype=float)
        self.r = np.broadcast_to(np.asarray(radius, dtype=float), (len(self.c),))
        _t, self.n = meshes.transport_frames(self.c)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.c, axis=0),
                                                                 axis=1))])
        self.node = scene.add_line_segments(
            "/tube/twist", np.zeros((1, 2, 3), np.float32), colors=(39, 174, 96),
            thickness=4.0, thickness_units="screen", visible=False)
        # at the stripe's far end, behind the capsule (the error label sits at the capsule)
        self.label = scene.add_label("/tube/twist/label", "", anchor="bottom-right",
                                     font_screen_scale=0.75, visible=False)
        self._key: tuple | None = None

    def update(self, truth: SimTruth | None) -> None:
        if truth is None or not (math.isfinite(truth.s_m) and math.isfinite(truth.twist_rad)):
            self.hide()
            return
        s_c, psi = truth.s_m, truth.twist_rad
        key = (round(float(s_c), 3), round(math.degrees(float(psi))))
        if key == self._key:
            return
        self._key = key
        pts = scene_aids.twisted_stripe(self.c, self.r, self.n, self.s, float(s_c), float(psi))
        if len(pts) < 2:
            self.hide()
            return
        w = self._writer
        w.set(self.node, "points", _segments(pts))
        w.set(self.node, "colors", np.tile(np.array(scene_aids.twist_colour(float(psi)),
                                                    np.uint8), (len(pts) - 1, 2, 1)))
        w.set(self.label, "text", f"tube twist (sim) {math.degrees(float(psi)):+.0f}°")
        w.set(self.label, "position", pts[0])
        w.show(True, self.node)
        # the label only once there is a twist to read (near 0° it is clutter by the capsule)
        w.show(abs(math.degrees(float(psi))) >= TWIST_LABEL_MIN_DEG, self.label)

    def hide(self) -> None:
        self._writer.show(False, self.node, self.label)


# ---------------------------------------------------------------------------
# the whole scene
# ---------------------------------------------------------------------------
class SceneView:
    """All scene nodes; ``update(snapshot, field_T)`` moves them (see module doc).

    sensor_positions : (N, 3) m
    tube             : (centreline (M, 3) m, radius (M,) m) or None (real hardware)
    arm_base         : (3,) m, bed frame: where the arm drawn to the magnet stands
    """

    def __init__(
        self,
        scene: viser.SceneApi,
        sensor_positions,
        *,
        tube: tuple[np.ndarray, np.ndarray] | None = None,
        arm_base=ARM_BASE_IN_BED_M,
    ):
        sp = np.asarray(sensor_positions, dtype=float)
        if sp.ndim != 2 or sp.shape[1] != 3:
            raise ValueError(f"sensor_positions must have shape (N, 3), got {sp.shape}")
        self.sensor_positions = sp
        self.capsule_position: np.ndarray | None = None
        self.updates = 0  # number of update() calls that moved the scene
        #: whether the latest estimate had lost the capsule (NaN position): drawn grey
        #: where it was last located, with a label
        self.lost = False
        self._last_located: tuple[np.ndarray, np.ndarray] | None = None
        self._writer = writer = NodeWriter()

        scene.set_up_direction("+z")
        # no shadow maps: they cost the most on software-rendered browsers, add nothing here
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        # no environment map: viser holds the canvas at 5 % opacity until its HDR JPEG is
        # decoded (2.2 s on an idle 2-core machine, more under load: the "first ≈ 5 s
        # blank" of issue 26); the default lights light the scene from the first frame
        scene.configure_environment_map(hdri=None)
        # in its place a sky/ground light: without it the metal-free standard materials
        # read black wherever the directional lights do not face them
        scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255),
                                   ground_color=(150, 150, 160), intensity=2.2)
        add_bed(scene, sp)
        scene_aids.add_room(scene, sp)
        self.sensors = SensorGrid(scene, sp, writer)
        self.tube_nodes = add_tube(scene, *tube) if tube is not None else []
        self.twist = TwistStripe(scene, writer, *tube) if tube is not None else None

        cap = meshes.load_capsule_mesh()
        self.capsule = CapsuleMarker(scene, writer, "/capsule/estimate", cap, CAPSULE_RGB,
                                     moment_arrow=True)
        self.quality = EstimateQuality(scene, writer, self.capsule)
        self.halo = scene.add_icosphere(
            "/capsule/halo", radius=HALO_RADIUS_M, color=HALO_RGB, opacity=HALO_OPACITY,
            subdivisions=2, cast_shadow=False, receive_shadow=False, visible=False)
        self.ghost = CapsuleMarker(scene, writer, "/capsule/truth", cap, GHOST_RGB,
                                   opacity=0.35)
        self.error = TruthError(scene, writer)
        self.lost_label = scene.add_label(
            "/capsule/lost_label", "LOCALIZATION LOST · last located here",
            anchor="bottom-center", font_screen_scale=0.9, visible=False)
        self.heading_arrow = HeadingArrow(scene, writer)
        self.trail = Trail(scene)
        self.actuator = ActuatorMarker(scene, writer)
        self.arm = UR5Model(scene, writer, arm_base)
        self.geometry = GeometryOverlay(scene, writer)

    def reset_trail(self) -> None:
        self.trail.reset()

    def flush_trail_now(self) -> None:
        self.trail.flush()

    def update(self, snap: Snapshot | None, field_T=None, *, trail: bool = True) -> None:
        """Move the scene to ``snap``; ``field_T`` is (N,) |B| per sensor (T) or None."""
        if snap is None:
            if field_T is not None:
                self.sensors.show_field(field_T)
            return
        self.updates += 1
        if field_T is not None:
            self.sensors.show_field(field_T,
                                    slow=(self.updates - 1) % SLOW_EVERY_UPDATES == 0)
        p_c = self._update_capsule(snap.estimate, trail)
        p_truth = self._update_ghost(snap.truth)
        self.capsule_position = p_c if p_c is not None else p_truth
        if p_c is not None and p_truth is not None:
            self.error.update(p_c, p_truth)
        else:
            self.error.hide()
        if self.twist is not None and self.updates % SLOW_EVERY_UPDATES == 0:
            self.twist.update(snap.truth)
        heading = _finite3(snap.heading)
        if p_c is not None and heading is not None:
            self.heading_arrow.update(p_c, heading)
        else:
            self.heading_arrow.hide()
        p_a = self._update_actuator(snap)
        if p_c is not None and p_a is not None and heading is not None:
            self.geometry.update(snap, p_c, p_a)
        else:
            self.geometry.hide()
        self.trail.tick()

    def _update_capsule(self, est: CapsuleEstimate | None, trail: bool) -> np.ndarray | None:
        """Show the estimate; returns its position (m), or None (no estimate, or one that
        lost the capsule: then drawn grey where it was last located)."""
        w = self._writer
        self.lost = est is not None and not located(est)
        if est is None or not located(est) or not est.ok:
            self.trail.gap()  # no line drawn through frames not located or not trusted
        if not located(est):
            self.quality.hide()
            w.show(False, *self.capsule.arrows())
            if self.lost and self._last_located is not None:
                self.capsule.update(*self._last_located)
                w.set(self.halo, "position", self._last_located[0])
                w.show(True, self.halo)
                w.set(self.capsule.node, "color", LOST_RGB)
                w.set(self.lost_label, "position",
                      self._last_located[0] + LABEL_LOST_OFFSET_M)
                w.show(True, self.lost_label)
            else:
                self.capsule.hide()
                w.show(False, self.lost_label, self.halo)
            return None
        assert est is not None
        w.show(False, self.lost_label)
        w.show(True, *self.capsule.arrows())
        p_c = np.asarray(est.position, dtype=float)
        R = capsule_rotation(finite_axis(est), est.moment_dir)
        self._last_located = (p_c, R)
        self.capsule.update(p_c, R)
        w.set(self.halo, "position", p_c)
        w.show(True, self.halo)
        self.quality.update(est, shape=self.updates % SLOW_EVERY_UPDATES == 0)
        if trail and est.ok:  # an estimate the controller does not trust is no path
            self.trail.add(p_c)
        return p_c

    def _update_ghost(self, truth: SimTruth | None) -> np.ndarray | None:
        """Show the simulated truth; returns its position (m) or None."""
        pose = truth_pose(truth)
        if pose is None:
            self.ghost.hide()
            return None
        self.ghost.update(*pose)
        return pose[0]

    def _update_actuator(self, snap: Snapshot) -> np.ndarray | None:
        """Show the magnet and the arm at the measured (else commanded) pose; returns p_a."""
        p_a = _finite3(snap.actuator_actual)
        if p_a is None:
            p_a = _finite3(snap.actuator_target)
        if p_a is None:
            self.actuator.hide()
            self.arm.hide()
            return None
        axis = _finite3(snap.actuator_axis)
        if axis is None or float(np.linalg.norm(axis)) < 1e-9:
            axis = np.array([1.0, 0.0, 0.0])
        self.actuator.update(p_a, axis, snap.theta_ax)
        state = ControllerState(snap.state)
        self.actuator.show_state(state == ControllerState.PROPELLING,
                                 f"{state.value.upper()} · magnet "
                                 + ("moving to the capsule"
                                    if state == ControllerState.ACQUIRING else "stopped"))
        self.arm.update(p_a)  # (returns at once unless the magnet moved by > 3 mm)
        return p_a
