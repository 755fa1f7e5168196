"""The 3-D state in Foxglove's well-known types: transforms, scene, capsule pose, log.

:class:`FoxgloveEncoder` turns what the recorder writes (layout, scene geometry, frames,
snapshots, events, operator commands) into the messages of :data:`FOXGLOVE_SCHEMAS`,
plain JSON dicts (``core.recording.foxglove_schemas``). It runs in the recorder's writer
thread, never in the control loop, and encodes at the rate a viewer needs:

==========================  ===========================  ==================================
topic                       type                         rate
==========================  ===========================  ==================================
``/foxglove/tf``            ``foxglove.FrameTransforms`` 50 Hz (every 2nd 100 Hz snapshot)
``/foxglove/capsule_pose``  ``foxglove.PoseInFrame``     every estimate (100 Hz)
``/foxglove/scene``         ``foxglove.SceneUpdate``     10 Hz: sensors coloured by |B|,
                                                         capsule, truth ghost, magnet, arm
``/foxglove/scene/static``  ``foxglove.SceneUpdate``     once: the tube (lumen wall and
                                                         centreline), the bed plate
``/foxglove/log``           ``foxglove.Log``             each event: start, stop, faults,
                                                         alarms, parameter changes
==========================  ===========================  ==================================

Frames (DESIGN.md, "Frames and units"): ``bed`` is the root (the world frame: origin at
the centre of the sensor plane, z up); its children ``sensor_array`` (the array, which
lies in the bed frame: identity), ``actuator`` (magnet centre, rotation
Rz(θaz)·Ry(−θay)·Rx(θax): local x̂ = ω̂_a, local ẑ = m̂_a), ``capsule_estimate`` and, in
simulation, ``capsule_truth`` (local ẑ = the capsule's long axis ω̂_c, local x̂ = m̂_c).
Quaternions are Foxglove's (x, y, z, w) fields of the parent-from-child rotation (viser's
wxyz is the same rotation). Dynamic scene entities are ``frame_locked`` to their frame,
so they move with the 50 Hz transforms between 10 Hz scene updates, and expire after
:data:`ENTITY_LIFETIME_S` when no longer sent (an estimate that was lost).
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np

from core.recording.foxglove_schemas import (
    FRAME_TRANSFORMS,
    LINE_STRIP,
    LOG,
    LOG_ERROR,
    LOG_INFO,
    LOG_WARNING,
    POSE_IN_FRAME,
    PRIMITIVE_KINDS,
    SCENE_UPDATE,
)
from core.types import SimTruth

TF_TOPIC = "/foxglove/tf"
POSE_TOPIC = "/foxglove/capsule_pose"
SCENE_TOPIC = "/foxglove/scene"
STATIC_SCENE_TOPIC = "/foxglove/scene/static"
LOG_TOPIC = "/foxglove/log"
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    TF_TOPIC: FRAME_TRANSFORMS,
    POSE_TOPIC: POSE_IN_FRAME,
    SCENE_TOPIC: SCENE_UPDATE,
    STATIC_SCENE_TOPIC: SCENE_UPDATE,
    LOG_TOPIC: LOG,
}
FOXGLOVE_TOPICS: tuple[str, ...] = tuple(FOXGLOVE_SCHEMAS)

BED, SENSOR_ARRAY, ACTUATOR = "bed", "sensor_array", "actuator"
CAPSULE_ESTIMATE, CAPSULE_TRUTH = "capsule_estimate", "capsule_truth"

TF_HZ = 50.0
SCENE_HZ = 10.0
#: s: a dynamic entity not sent again within this time disappears
ENTITY_LIFETIME_S = 0.5
#: s: a warning (alarm) with the same text is logged again at most this often
WARNING_REPEAT_S = 5.0

# display geometry (m): the paper's parts (DESIGN.md, reference hardware)
CAPSULE_LENGTH_M, CAPSULE_DIAMETER_M = 0.035, 0.016
ACTUATOR_DIAMETER_M = 0.050
SENSOR_SIZE_M = (0.012, 0.012, 0.002)
#: arm display: UR5 shoulder height, upper arm, forearm (datasheet) and the wrist offset
#: above the magnet (an estimate, as the console draws it)
ARM_LINKS_M = (0.0892, 0.425, 0.392, 0.12)
TUBE_SIDES = 12
TUBE_MAX_RINGS = 150
TUBE_RING_STEP_M = 0.005
#: |B| colour scale (T, log): 10 µT → dark blue … 5 mT → red; invalid sensors grey
FIELD_RANGE_T = (10e-6, 5000e-6)
_FIELD_ANCHORS = np.array([[0.10, 0.10, 0.45], [0.00, 0.55, 0.80], [0.35, 0.80, 0.35],
                           [0.98, 0.85, 0.10], [0.85, 0.15, 0.10]])

_IDENTITY_Q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
#: an arrow (which points along +x) turned to point along +z: −90° about y
_ALONG_Z = {"x": 0.0, "y": -math.sqrt(0.5), "z": 0.0, "w": math.sqrt(0.5)}
_NS = 1_000_000_000

_COLORS = {
    "capsule": (1.0, 0.55, 0.1, 1.0), "truth": (0.2, 0.8, 0.3, 0.35),
    "magnet": (0.55, 0.55, 0.6, 0.9), "north": (0.85, 0.1, 0.1, 1.0),
    "axis": (0.2, 0.4, 0.95, 1.0), "arm": (0.45, 0.5, 0.55, 1.0),
    "tube": (0.9, 0.55, 0.6, 0.18), "centreline": (0.7, 0.3, 0.35, 0.8),
    "bed": (0.8, 0.8, 0.8, 0.25), "invalid": (0.63, 0.63, 0.63, 1.0),
}


# --------------------------------------------------------------------------
# Small builders
# --------------------------------------------------------------------------


def _rgba(name: str) -> dict[str, float]:
    """The Foxglove colour of one of :data:`_COLORS` (built once)."""
    return _COLOR_FIELDS[name]


def stamp(ns: int) -> dict[str, int]:
    """A Foxglove time from Unix-epoch nanoseconds."""
    return {"sec": ns // _NS, "nsec": ns % _NS}


def _duration(s: float) -> dict[str, int]:
    return stamp(int(round(s * 1e9)))


def _xyz(p, digits: int = 6) -> dict[str, float]:
    return {"x": round(float(p[0]), digits), "y": round(float(p[1]), digits),
            "z": round(float(p[2]), digits)}


def _color(rgba) -> dict[str, float]:
    return {"r": round(float(rgba[0]), 3), "g": round(float(rgba[1]), 3),
            "b": round(float(rgba[2]), 3), "a": round(float(rgba[3]), 3)}


def quaternion(R) -> dict[str, float]:
    """Foxglove quaternion fields (w ≥ 0) of a rotation matrix (3, 3), parent-from-child
    (Shepperd's method; plain floats: this runs at 100 Hz in the writer thread)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = (
        [float(v) for v in row] for row in R)
    tr = m00 + m11 + m22
    if tr > 0.0:
        k = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * k, (m21 - m12) / k, (m02 - m20) / k, (m10 - m01) / k
    elif m00 > m11 and m00 > m22:
        k = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / k, 0.25 * k, (m01 + m10) / k, (m02 + m20) / k
    elif m11 > m22:
        k = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / k, (m01 + m10) / k, 0.25 * k, (m12 + m21) / k
    else:
        k = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / k, (m02 + m20) / k, (m12 + m21) / k, 0.25 * k
    return _quat((w, x, y, z))


def _quat(q) -> dict[str, float]:
    """Normalised Foxglove quaternion fields of (w, x, y, z), w ≥ 0."""
    n = math.sqrt(sum(v * v for v in q)) * (1.0 if q[0] >= 0.0 else -1.0)
    w, x, y, z = (v / n for v in q)
    return {"x": round(x, 7), "y": round(y, 7), "z": round(z, 7), "w": round(w, 7)}


def _qmul(a, b) -> tuple[float, float, float, float]:
    """Hamilton product of (w, x, y, z) quaternions: the rotation a·b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _pose(position=(0.0, 0.0, 0.0), orientation: dict | None = None) -> dict:
    return {"position": _xyz(position), "orientation": orientation or dict(_IDENTITY_Q)}


Vec = tuple[float, float, float]


def _finite(v) -> Vec | None:
    """A finite 3-vector as floats, or None (missing, wrong shape or NaN)."""
    if v is None:
        return None
    try:
        a = [float(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    except (TypeError, ValueError):
        return None
    if len(a) != 3 or not all(math.isfinite(x) for x in a):
        return None
    return a[0], a[1], a[2]


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a: Vec | None) -> Vec | None:
    if a is None:
        return None
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return None if n < 1e-9 else (a[0] / n, a[1] / n, a[2] / n)


def entity(ns: int, frame_id: str, ident: str, lifetime_s: float = 0.0,
           **primitives: list) -> dict:
    """A SceneEntity with every primitive list present (empty unless given)."""
    out: dict[str, Any] = {
        "timestamp": stamp(ns), "frame_id": frame_id, "id": ident,
        "lifetime": _duration(lifetime_s), "frame_locked": True, "metadata": [],
    }
    for kind in PRIMITIVE_KINDS:
        out[kind] = primitives.get(kind, [])
    return out


def _line(points, color: dict, thickness: float, kind: int = LINE_STRIP) -> dict:
    return {"type": kind, "pose": _pose(), "thickness": thickness, "scale_invariant": False,
            "points": [_xyz(p) for p in points], "color": color, "colors": [],
            "indices": []}


def _arrow(length: float, color: dict, orientation: dict | None = None) -> dict:
    return {"pose": _pose(orientation=orientation), "shaft_length": 0.75 * length,
            "shaft_diameter": 0.004, "head_length": 0.25 * length, "head_diameter": 0.010,
            "color": color}


def _sphere(position, diameter: float, color: dict) -> dict:
    return {"pose": _pose(position), "size": _xyz((diameter,) * 3), "color": color}


def log_message(ns: int, level: int, message: str, name: str) -> dict:
    """A foxglove.Log message at ``ns`` (Unix ns)."""
    return {"timestamp": stamp(ns), "level": level, "message": message, "name": name,
            "file": "", "line": 0}


# --------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------


def capsule_rotation(axis, moment_dir) -> list[Vec] | None:
    """R_bed_capsule (rows; columns x̂, ŷ, ẑ): ẑ = ω̂_c, x̂ = the part of m̂_c ⟂ ω̂_c.
    Without an axis (not known yet) ẑ is the horizontal direction ⟂ m̂_c. None if
    degenerate."""
    m = _unit(_finite(moment_dir))
    if m is None:
        return None
    z = _unit(_finite(axis)) or _unit(_cross(m, (0.0, 0.0, 1.0))) or (1.0, 0.0, 0.0)
    x = _unit(_cross(_cross(z, m), z))  # m without its component along z
    if x is None:
        x = _unit(_cross((0.0, 1.0, 0.0) if abs(z[1]) < 0.9 else (1.0, 0.0, 0.0), z))
    assert x is not None
    y = _cross(z, x)
    return [(x[i], y[i], z[i]) for i in range(3)]


def capsule_quaternion(axis, moment_dir) -> dict[str, float] | None:
    R = capsule_rotation(axis, moment_dir)
    return None if R is None else quaternion(R)


def actuator_quaternion(axis, theta_ax: float) -> dict[str, float] | None:
    """The rotation Rz(θaz)·Ry(−θay)·Rx(θax) for ω̂_a = ``axis`` = Rz(θaz)Ry(−θay)x̂
    (DESIGN.md, eq. 2: local x̂ = ω̂_a, local ẑ = m̂_a); None if unknown."""
    a = _unit(_finite(axis))
    if a is None or not math.isfinite(theta_ax):
        return None
    taz, tay = math.atan2(a[1], a[0]), math.atan2(a[2], math.hypot(a[0], a[1]))
    qz = (math.cos(taz / 2), 0.0, 0.0, math.sin(taz / 2))
    qy = (math.cos(tay / 2), 0.0, -math.sin(tay / 2), 0.0)
    qx = (math.cos(theta_ax / 2), math.sin(theta_ax / 2), 0.0, 0.0)
    return _quat(_qmul(_qmul(qz, qy), qx))


def arm_joints(base, magnet) -> list[Vec]:
    """Display joints (5 points, m) of a UR5-like arm from ``base`` to the ``magnet``:
    base, shoulder, elbow (two links in the vertical plane through shoulder and wrist,
    elbow up; stretched straight when out of reach), wrist above the magnet, magnet."""
    shoulder_h, upper, fore, wrist_h = ARM_LINKS_M
    bx, by, bz = (float(v) for v in base)
    mx, my, mz = (float(v) for v in magnet)
    shoulder = (bx, by, bz + shoulder_h)
    wrist = (mx, my, mz + wrist_h)
    reach = (wrist[0] - shoulder[0], wrist[1] - shoulder[1], wrist[2] - shoulder[2])
    dist = math.sqrt(sum(v * v for v in reach))
    u = _unit(reach) or (0.0, 0.0, 1.0)
    # angle between the upper arm and the shoulder→wrist line (law of cosines)
    c = (upper**2 + dist**2 - fore**2) / (2.0 * upper * max(dist, 1e-9))
    ang = math.acos(min(1.0, max(-1.0, c)))
    side = _unit(_cross(u, (0.0, 0.0, 1.0))) or (0.0, 1.0, 0.0)
    up = _cross(side, u)  # ⟂ u, in the vertical plane, upwards
    ca, sa = upper * math.cos(ang), upper * math.sin(ang)
    elbow = (shoulder[0] + ca * u[0] + sa * up[0], shoulder[1] + ca * u[1] + sa * up[1],
             shoulder[2] + ca * u[2] + sa * up[2])
    return [(bx, by, bz), shoulder, elbow, wrist, (mx, my, mz)]


#: colours of the |B| scale: PALETTE_SIZE steps, then grey (unknown / invalid)
PALETTE_SIZE = 128


def field_index(magnitude_T) -> np.ndarray:
    """Palette index (N,) of |B| (N,) T on the log scale :data:`FIELD_RANGE_T`; non-finite
    values get the last index (grey)."""
    b = np.asarray(magnitude_T, dtype=float)
    lo, hi = (math.log10(v) for v in FIELD_RANGE_T)
    ok = np.isfinite(b)
    s = (np.log10(np.clip(np.where(ok, b, FIELD_RANGE_T[0]), *FIELD_RANGE_T)) - lo) / (hi - lo)
    return np.where(ok, np.rint(s * (PALETTE_SIZE - 1)).astype(int), PALETTE_SIZE)


def field_rgba(magnitude_T) -> np.ndarray:
    """(N, 4) colours in 0–1 of |B| (N,) T (the scene's palette)."""
    return _PALETTE[field_index(magnitude_T)]


def _palette() -> np.ndarray:
    s = np.linspace(0.0, 1.0, PALETTE_SIZE)
    grid = np.linspace(0.0, 1.0, len(_FIELD_ANCHORS))
    rgb = np.stack([np.interp(s, grid, _FIELD_ANCHORS[:, k]) for k in range(3)], axis=-1)
    rgba = np.concatenate([rgb, np.ones((PALETTE_SIZE, 1))], axis=1)
    return np.round(np.vstack([rgba, _COLORS["invalid"]]), 3)


_PALETTE = _palette()
_COLOR_FIELDS = {name: _color(rgba) for name, rgba in _COLORS.items()}
_PALETTE_JSON = [json.dumps(_color(c), separators=(",", ":")) for c in _PALETTE]


def _json(obj) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def tube_mesh(centreline, radius, sides: int = TUBE_SIDES) -> tuple[np.ndarray, list[int]]:
    """The lumen wall as a triangle mesh: points (K·sides, 3) m on rings around the
    centreline (resampled to at most :data:`TUBE_MAX_RINGS` rings) and triangle indices."""
    c = np.asarray(centreline, dtype=float)
    r = np.asarray(radius, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    n = int(min(TUBE_MAX_RINGS, max(2, math.ceil(s[-1] / TUBE_RING_STEP_M) + 1)))
    at = np.linspace(0.0, s[-1], n)
    ring_c = np.stack([np.interp(at, s, c[:, k]) for k in range(3)], axis=1)
    ring_r = np.interp(at, s, r)
    tangent = np.gradient(ring_c, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    e1 = np.cross(tangent, (0.0, 0.0, 1.0))
    flat = np.linalg.norm(e1, axis=1) < 1e-6
    e1[flat] = np.cross(tangent[flat], (1.0, 0.0, 0.0))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(tangent, e1)
    phi = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    pts = (ring_c[:, None, :] + ring_r[:, None, None]
           * (np.cos(phi)[None, :, None] * e1[:, None, :]
              + np.sin(phi)[None, :, None] * e2[:, None, :]))
    idx: list[int] = []
    for i in range(n - 1):
        for j in range(sides):
            a, b = i * sides + j, i * sides + (j + 1) % sides
            idx += [a, b, a + sides, b, b + sides, a + sides]
    return pts.reshape(-1, 3), idx


def _transform(ns: int, child: str, position, q: dict | None = None) -> dict:
    return {"timestamp": stamp(ns), "parent_frame_id": BED, "child_frame_id": child,
            "translation": _xyz(position), "rotation": q or dict(_IDENTITY_Q)}


# --------------------------------------------------------------------------
# The encoder
# --------------------------------------------------------------------------

#: (topic, message): a JSON dict, or JSON bytes already encoded (the scene)
Out = list[tuple[str, dict | bytes]]


class FoxgloveEncoder:
    """Recorder items → Foxglove messages (module doc). One per recording; not
    thread-safe (the writer thread owns it). Every method returns ``[(topic, msg)]``
    (possibly empty) stamped with ``ns``, the message's Unix-epoch log time."""

    def __init__(self) -> None:
        self._sensors: np.ndarray | None = None  # (N, 3) m
        self._calibration: tuple[np.ndarray, np.ndarray] | None = None  # offset, gain
        self._arm_base: Vec | None = None
        self._cubes_json: list[str] = []  # each sensor's cube, up to its colour (static)
        self._frame = None  # the latest MagFrame
        self._next_tf = -math.inf  # controller clock (s)
        self._next_scene = -math.inf
        self._warned: dict[str, float] = {}
        self._alarm = ""

    # ---------------------------------------------------------------- static

    def layout(self, msg: dict, ns: int) -> Out:
        """The /array/layout message: remembers the sensor positions and calibration;
        the bed plate under them (static scene)."""
        pos = np.asarray(msg["sensor_positions"], dtype=float)
        self._sensors = pos
        size = _xyz(SENSOR_SIZE_M)
        self._cubes_json = [_json({"pose": _pose(p), "size": size})[:-1] + ',"color":'
                            for p in pos]
        off, gain = msg.get("calibration_offset"), msg.get("calibration_gain")
        if off is not None and gain is not None:
            g = np.asarray(gain, dtype=float)
            if not np.allclose(g, np.eye(3)) or np.any(np.asarray(off, dtype=float)):
                self._calibration = (np.asarray(off, dtype=float), g)
        lo, hi = pos.min(axis=0) - 0.03, pos.max(axis=0) + 0.03
        plate = {"pose": _pose(((lo + hi) / 2.0) - (0.0, 0.0, 0.004)),
                 "size": _xyz((hi[0] - lo[0], hi[1] - lo[1], 0.004)), "color": _rgba("bed")}
        return [(STATIC_SCENE_TOPIC, {"deletions": [], "entities": [
            entity(ns, SENSOR_ARRAY, "bed_plate", cubes=[plate])]})]

    def geometry(self, msg: dict, ns: int) -> Out:
        """The /scene/geometry message: the arm base (m) and, in simulation, the tube
        (static scene: lumen wall and centreline)."""
        self._arm_base = _finite(msg.get("arm_base"))
        centre, radius = msg.get("tube_centreline"), msg.get("tube_radius")
        if centre is None or radius is None or len(centre) < 2:
            return []
        pts, idx = tube_mesh(centre, radius)
        wall = {"pose": _pose(), "points": [_xyz(p, 5) for p in pts],
                "color": _rgba("tube"), "colors": [], "indices": idx}
        step = max(1, len(centre) // 400)
        line = _line(np.asarray(centre, dtype=float)[::step], _rgba("centreline"), 0.001)
        return [(STATIC_SCENE_TOPIC, {"deletions": [], "entities": [
            entity(ns, BED, "tube", triangles=[wall], lines=[line])]})]

    # ---------------------------------------------------------------- per tick

    def frame(self, frame) -> Out:
        """A raw frame: kept for the next scene update's sensor colours."""
        self._frame = frame
        return []

    def snapshot(self, s, ns: int) -> Out:
        """A controller snapshot: the capsule pose (every estimate), the transforms (at
        :data:`TF_HZ`), the scene (at :data:`SCENE_HZ`) and new warnings (alarms)."""
        t = float(s.t)
        out: Out = []
        est = s.estimate
        q_c = None if est is None else capsule_quaternion(est.axis, est.moment_dir)
        p_c = None if est is None or q_c is None else _finite(est.position)
        if p_c is not None:
            out.append((POSE_TOPIC, {"timestamp": stamp(ns), "frame_id": BED,
                                     "pose": _pose(p_c, q_c)}))
        if t >= self._next_tf:
            self._next_tf = max(self._next_tf + 1.0 / TF_HZ, t + 0.5 / TF_HZ)
            out.append((TF_TOPIC, {"transforms": self._transforms(s, ns, p_c, q_c)}))
        if t >= self._next_scene:
            self._next_scene = max(self._next_scene + 1.0 / SCENE_HZ, t + 0.5 / SCENE_HZ)
            out.append((SCENE_TOPIC, self._scene_json(s, ns, p_c)))
        out += self._warnings(s.warnings, t, ns, getattr(s, "warning_codes", ()))
        out += self._twist_alarm(s, ns)
        return out

    def _twist_alarm(self, s, ns: int) -> Out:
        """A log line when the net-roll (twist) alarm's phase changes."""
        phase = str(getattr(s, "twist_alarm", "") or "")
        if phase == self._alarm:
            return []
        self._alarm = phase
        roll = f"net roll {float(s.net_roll_turns):.2f} turns"
        if not phase:
            return [(LOG_TOPIC, log_message(ns, LOG_INFO, f"twist alarm cleared ({roll})",
                                            "rrma.controller"))]
        level = getattr(s, "net_roll_alarm_turns", math.nan)
        action = getattr(s, "twist_alarm_action", "")
        text = f"twist alarm: {phase} ({roll}; alarm at {level:g} turns, action {action})"
        return [(LOG_TOPIC, log_message(ns, LOG_WARNING, text, "rrma.controller"))]

    def _transforms(self, s, ns: int, p_c, q_c) -> list[dict]:
        tfs = [_transform(ns, SENSOR_ARRAY, (0.0, 0.0, 0.0))]
        p_a, q_a = _actuator_pose(s)
        if p_a is not None and q_a is not None:
            tfs.append(_transform(ns, ACTUATOR, p_a, q_a))
        if p_c is not None:
            tfs.append(_transform(ns, CAPSULE_ESTIMATE, p_c, q_c))
        truth = _truth_pose(s.truth)
        if truth is not None:
            tfs.append(_transform(ns, CAPSULE_TRUTH, *truth))
        return tfs

    def _scene_json(self, s, ns: int, p_c) -> bytes:
        """The SceneUpdate as JSON bytes. Its floats are the bulk of its encoding time
        (which holds the interpreter lock the control loop shares), so the entities that
        do not change in their own frame (capsule, ghost, magnet) are encoded once, the
        sensor cubes are spliced from their static JSON and a palette, and only the arm
        is encoded each time; all stamped at the end."""
        parts = []
        if self._sensors is not None:
            cubes = ",".join(c + _PALETTE_JSON[k] + "}"
                             for c, k in zip(self._cubes_json, self._field_colors(),
                                             strict=True))
            parts.append(_FIXED_ENTITIES["sensors"].replace('"cubes":[]',
                                                            f'"cubes":[{cubes}]', 1))
        if p_c is not None:
            parts.append(_FIXED_ENTITIES["capsule_estimate"])
        if _truth_pose(s.truth) is not None:
            parts.append(_FIXED_ENTITIES["capsule_truth"])
        p_a, q_a = _actuator_pose(s)
        if p_a is not None and q_a is not None:
            parts.append(_FIXED_ENTITIES["magnet"])
            if self._arm_base is not None:
                parts.append(_json(entity(0, BED, "arm", ENTITY_LIFETIME_S, lines=[
                    _line(arm_joints(self._arm_base, p_a), _rgba("arm"), 0.018)])))
        body = ",".join(parts).replace(_UNSTAMPED, f'"timestamp":{_json(stamp(ns))}')
        return ('{"deletions":[],"entities":[' + body + "]}").encode()

    def _field_colors(self) -> list[int]:
        """The palette index of each sensor's |B| (grey when unknown or invalid)."""
        assert self._sensors is not None
        mags = self._field()
        if mags is None:
            return [len(_PALETTE_JSON) - 1] * len(self._sensors)
        return field_index(mags).tolist()

    def _field(self) -> np.ndarray | None:
        """|B| per sensor (T) of the latest frame, calibrated; NaN for invalid sensors."""
        fr = self._frame
        if fr is None or self._sensors is None or len(fr.readings) != len(self._sensors):
            return None
        b = np.asarray(fr.readings, dtype=float)
        if self._calibration is not None:
            off, gain = self._calibration
            b = np.linalg.solve(gain, (b - off)[..., None])[..., 0]
        mag = np.linalg.norm(b, axis=1)
        mag[~np.asarray(fr.valid, dtype=bool)] = np.nan
        return mag

    def _warnings(self, warnings, t: float, ns: int, codes=()) -> Out:
        """The snapshot's warnings, each kind (its code; without codes, an old recording,
        its text without the numbers: "… for 5 ticks", "… for 6 ticks" are one kind) at
        most once per :data:`WARNING_REPEAT_S`."""
        out: Out = []
        warnings = tuple(warnings or ())
        codes = tuple(codes or ())
        if len(codes) != len(warnings):
            codes = tuple(_DIGITS.sub("#", str(w)) for w in warnings)
        for w, kind in zip(warnings, codes, strict=True):
            if t - self._warned.get(kind, -math.inf) >= WARNING_REPEAT_S:
                self._warned[kind] = t
                out.append((LOG_TOPIC, log_message(ns, LOG_WARNING, f"warning: {w}",
                                                   "rrma.controller")))
        return out

    # ---------------------------------------------------------------- events

    def event(self, kind: str, data: dict, ns: int) -> Out:
        """An /events message as a log line."""
        level, text, name = event_log(kind, data)
        return [(LOG_TOPIC, log_message(ns, level, text, name))]

    def command(self, msg: dict, ns: int) -> Out:
        """An /operator message (kind, params SI, client) as a log line."""
        kind, client = str(msg.get("kind")), str(msg.get("client", "?"))
        level = LOG_WARNING if kind in ("estop", "operator_lost") else LOG_INFO
        params = msg.get("params") or {}
        text = f"operator {kind} ({client})"
        if params:
            text += ": " + ", ".join(_param_text(k, v) for k, v in params.items())
        return [(LOG_TOPIC, log_message(ns, level, text, "rrma.operator"))]

    def note(self, level: int, text: str, ns: int) -> Out:
        """A log line of the recorder itself (session start and end)."""
        return [(LOG_TOPIC, log_message(ns, level, text, "rrma.recorder"))]


def _fixed_entities() -> dict[str, str]:
    """The scene's entities that do not change in their own frame, as JSON (stamped 0)."""
    life = ENTITY_LIFETIME_S
    shell = {"pose": _pose(), "size": _xyz((CAPSULE_DIAMETER_M, CAPSULE_DIAMETER_M,
                                            CAPSULE_LENGTH_M)),
             "bottom_scale": 1.0, "top_scale": 1.0}
    ents = [
        entity(0, SENSOR_ARRAY, "sensors", life),
        entity(0, CAPSULE_ESTIMATE, "capsule_estimate", life, cylinders=[
            {**shell, "color": _rgba("capsule")}], arrows=[_arrow(0.03, _rgba("north"))]),
        entity(0, CAPSULE_TRUTH, "capsule_truth", life, cylinders=[
            {**shell, "color": _rgba("truth")}]),
        entity(0, ACTUATOR, "magnet", life, spheres=[
            _sphere((0.0, 0.0, 0.0), ACTUATOR_DIAMETER_M, _rgba("magnet"))], arrows=[
            _arrow(0.045, _rgba("north"), _ALONG_Z), _arrow(0.06, _rgba("axis"))]),
    ]
    return {e["id"]: _json(e) for e in ents}


_FIXED_ENTITIES = _fixed_entities()
_UNSTAMPED = '"timestamp":' + _json(stamp(0))


def _actuator_pose(s) -> tuple[Vec | None, dict | None]:
    """The magnet's measured (else commanded) centre and its rotation (None: unknown)."""
    p_a = _finite(s.actuator_actual)
    if p_a is None:
        p_a = _finite(s.actuator_target)
    axis = s.actuator_axis if s.actuator_axis is not None else (1.0, 0.0, 0.0)
    return p_a, actuator_quaternion(axis, float(s.theta_ax))


def _truth_pose(truth: SimTruth | None) -> tuple[Vec, dict] | None:
    """(position, rotation) of the simulated capsule, or None (no truth, or not finite)."""
    if truth is None:
        return None
    p = _finite(truth.capsule_position_m)
    q = capsule_quaternion(truth.capsule_axis_dir, truth.capsule_moment_dir)
    return None if p is None or q is None else (p, q)


_PARAM_UNITS = {"theta_ar": ("°", 180 / math.pi), "alpha": ("°", 180 / math.pi),
                "beta": ("°", 180 / math.pi), "d": (" mm", 1e3), "speed": ("°/s", 180 / math.pi)}


def _param_text(name: str, value) -> str:
    unit = _PARAM_UNITS.get(name)
    if unit is None or not isinstance(value, int | float) or isinstance(value, bool):
        return f"{name}={value}"
    return f"{name}={value * unit[1]:.4g}{unit[0]}"


_LATCHED_STATES = ("fault", "emergency stop")
_DIGITS = re.compile(r"[-+]?\d+(?:\.\d+)?")


def event_log(kind: str, data: dict) -> tuple[int, str, str]:
    """(level, text, logger name) of an /events message."""
    if kind == "state":
        reason = f" ({data['reason']})" if data.get("reason") else ""
        level = LOG_ERROR if data.get("to") in _LATCHED_STATES else LOG_INFO
        came = f"{data['from']} → " if data.get("from") else ""
        return level, f"state {came}{data.get('to')}{reason}", "rrma.controller"
    if kind == "fault":
        return LOG_ERROR, "fault: " + "; ".join(map(str, data.get("faults", []))), \
            "rrma.controller"
    details = ", ".join(f"{k}={v}" for k, v in data.items())
    level = LOG_WARNING if kind in ("recorder", "refused_input", "console") else LOG_INFO
    return level, f"{kind}: {details}" if details else kind, f"rrma.{kind}"
