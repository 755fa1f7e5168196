"""The UR5 as the console draws it: its links from the published kinematic dimensions,
posed to hold the magnet (display only: the arm's own controller decides its joints).

Dimensions (m): Universal Robots' published DH parameters of the UR5 — d1 = 89.159 mm
(base → shoulder), a2 = 425 mm (upper arm), a3 = 392.25 mm (forearm), d4 = 109.15 mm
(wrist 1, the lateral offset of the wrist from the arm plane), d5 = 94.65 mm (wrist 2),
d6 = 82.3 mm (wrist 3 → tool flange). Link radii and the tool (the actuator motor with
its bracket, flange → magnet centre) are display *estimates* from the UR5's drawings and
the RMD-L-90's size.

Pose: the tool points down (the flange's z axis along −z, the magnet under it), which is
how the actuator is carried over the bed. From the magnet centre up: flange, wrist 3,
wrist 2 (vertical d6 and d5), wrist 1 offset sideways by d4 from the plane of the
shoulder, elbow and wrist 1 (which contains the base axis), then a planar two-link
solution (a2, a3) from the shoulder, elbow up. Out of reach, the arm stretches towards
the target.

:func:`ur5_joints` is pure numpy (tested); :class:`UR5Model` builds trimesh cylinders
once and places them on viser scene nodes at every update.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import trimesh

#: UR5 DH parameters (m), Universal Robots' published values
UR5_D1 = 0.089159
UR5_A2 = 0.425
UR5_A3 = 0.39225
UR5_D4 = 0.10915
UR5_D5 = 0.09465
UR5_D6 = 0.0823
#: m, flange → magnet centre: the motor (RMD-L-90, Ø 90 × 35 mm), its bracket and the
#: sphere's radius (display *estimate*)
TOOL_M = 0.10

#: (name, from joint, to joint, radius m) of each drawn link; joints as ur5_joints names
LINKS: tuple[tuple[str, str, str, float], ...] = (
    ("base", "base", "shoulder", 0.046),
    ("upper_arm", "shoulder", "elbow", 0.043),
    ("forearm", "elbow", "wrist1", 0.034),
    ("wrist1", "wrist1", "wrist2", 0.032),
    ("wrist2", "wrist2", "wrist3", 0.032),
    ("wrist3", "wrist3", "flange", 0.031),
    ("tool", "flange", "magnet", 0.012),
)
#: joint housings (cylinders across the joint axis): (joint, radius m, length m)
HOUSINGS: tuple[tuple[str, float, float], ...] = (
    ("shoulder", 0.058, 0.14), ("elbow", 0.048, 0.12), ("wrist1", 0.038, 0.10),
)
#: the arm is context, not the subject: translucent, so that the magnet, the capsule and
#: the tube under the wrist stay visible (from the top view above all)
ARM_OPACITY = 0.35
#: m: the arm is posed again when the magnet moved by more than this (the arm is context:
#: posing its 10 links costs ≈ 1.5 ms of the display thread; a 3 mm lag of the drawn
#: flange behind the Ø 50 mm magnet does not show)
MOVE_MIN_M = 3e-3
JOINTS = ("base", "shoulder", "elbow", "wrist1", "wrist2", "wrist3", "flange", "magnet")


def _plane_direction(r_xy: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The arm plane for a wrist at horizontal offset ``r_xy`` (2,) m from the base axis
    that must sit ``offset`` m beside the plane: (u in-plane unit, n normal unit, ρ m)."""
    dist = float(np.linalg.norm(r_xy))
    if dist <= offset + 1e-6:  # the wrist over the base: any plane, pick +x
        return np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), 0.0
    rho = math.sqrt(dist * dist - offset * offset)
    phi = math.atan2(r_xy[1], r_xy[0]) - math.asin(offset / dist)
    u = np.array([math.cos(phi), math.sin(phi), 0.0])
    n = np.array([-math.sin(phi), math.cos(phi), 0.0])
    return u, n, rho


def ur5_joints(base, magnet) -> dict[str, np.ndarray]:
    """Joint positions (3,) m, bed frame, of a UR5 standing at ``base`` and holding the
    magnet at ``magnet`` with the tool pointing down (module doc); keys :data:`JOINTS`,
    plus ``axis`` (the shoulder/elbow/wrist-1 axis, unit)."""
    b = np.asarray(base, dtype=float)
    up = np.array([0.0, 0.0, 1.0])
    flange = np.asarray(magnet, dtype=float) + TOOL_M * up
    wrist3 = flange + UR5_D6 * up
    wrist2 = wrist3 + UR5_D5 * up
    u, n, rho = _plane_direction((wrist2 - b)[:2], UR5_D4)
    wrist1 = np.array([b[0] + rho * u[0], b[1] + rho * u[1], wrist2[2]])  # + d4·n = wrist2
    shoulder = b + UR5_D1 * up
    elbow = _elbow(shoulder, wrist1, u)
    return {"base": b, "shoulder": shoulder, "elbow": elbow, "wrist1": wrist1,
            "wrist2": wrist2, "wrist3": wrist3, "flange": flange,
            "magnet": np.asarray(magnet, dtype=float), "axis": n}


def _elbow(shoulder: np.ndarray, wrist1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The elbow of the planar two-link arm (a2, a3) from ``shoulder`` to ``wrist1`` in
    the vertical plane along ``u``, elbow up; stretched towards an unreachable wrist."""
    v = wrist1 - shoulder
    dist = float(np.linalg.norm(v))
    l1, l2 = UR5_A2, UR5_A3
    if dist < 1e-9:
        return shoulder + l1 * np.array([0.0, 0.0, 1.0])
    e = v / dist
    if dist >= l1 + l2 or dist <= abs(l1 - l2):
        return shoulder + e * l1
    a = (l1 * l1 - l2 * l2 + dist * dist) / (2.0 * dist)
    h = math.sqrt(max(l1 * l1 - a * a, 0.0))
    side = np.cross(u, [0.0, 0.0, 1.0])  # normal of the arm plane
    perp = np.cross(side, e)
    if perp[2] < 0:
        perp = -perp  # elbow up
    return shoulder + a * e + h * perp


def _rotation_z_to(d: np.ndarray, x_hint) -> np.ndarray:
    z = d / max(float(np.linalg.norm(d)), 1e-12)
    x = np.asarray(x_hint, dtype=float) - float(np.dot(x_hint, z)) * z
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def link_poses(joints: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """name → (start (3,) m, R (3, 3) with local z along the link, length m) for every
    link and housing (housings centred on their joint, along the joint axis)."""
    out = {}
    for name, a, b, _r in LINKS:
        d = joints[b] - joints[a]
        out[name] = (joints[a], _rotation_z_to(d, joints["axis"]), float(np.linalg.norm(d)))
    for joint, _r, length in HOUSINGS:
        R = _rotation_z_to(joints["axis"], [0.0, 0.0, 1.0])
        out[f"{joint}_housing"] = (joints[joint] - 0.5 * length * R[:, 2], R, length)
    return out


def cylinder_mesh(radius: float, length: float = 1.0, sections: int = 24) -> trimesh.Trimesh:
    """A cylinder from z = 0 to z = ``length`` (m) of ``radius`` (m)."""
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    m.apply_translation([0.0, 0.0, length / 2.0])
    return m


class UR5Model:
    """The arm's link meshes on viser scene nodes (``/arm/...``); ``update(magnet)``
    poses them. Every link has its DH length; only a forearm stretched towards an
    unreachable target changes length, and its mesh is then rebuilt (when the length
    changed by more than 1 mm)."""

    def __init__(self, scene, writer, base, color=(150, 160, 165)):
        self._scene, self._writer, self._color = scene, writer, color
        self.base = np.asarray(base, dtype=float)
        if self.base.shape != (3,):
            raise ValueError(f"arm_base must have shape (3,) m, got {self.base.shape}")
        self.nodes: dict[str, Any] = {}
        self._lengths: dict[str, float] = {}
        self.joints: dict[str, np.ndarray] | None = None
        self._shown = False  # posed and visible (update() since the last hide())
        self._radius = {n: r for n, _a, _b, r in LINKS}
        self._radius.update({f"{j}_housing": r for j, r, _l in HOUSINGS})
        # every node at its DH length now (the first update only places them)
        lengths = dict(zip((n for n, *_ in LINKS), (UR5_D1, UR5_A2, UR5_A3, UR5_D4, UR5_D5,
                                                    UR5_D6, TOOL_M), strict=True))
        lengths.update({f"{j}_housing": length for j, _r, length in HOUSINGS})
        for name, length in lengths.items():
            self._node(name, length)

    def _node(self, name: str, length: float):
        old = self._lengths.get(name)
        if name in self.nodes and old is not None and abs(old - length) < 1e-3:
            return self.nodes[name]
        mesh = cylinder_mesh(self._radius[name], max(length, 1e-4))
        dark = name.endswith("_housing") or name == "tool"
        color = tuple(int(c * 0.75) for c in self._color) if dark else self._color
        self.nodes[name] = self._scene.add_mesh_simple(
            f"/arm/{name}", mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32),
            color=color, opacity=ARM_OPACITY, cast_shadow=False, receive_shadow=False,
            visible=False)
        self._lengths[name] = length
        return self.nodes[name]

    def update(self, magnet) -> None:
        """Pose the arm for the magnet at ``magnet`` (3,) m (nothing to do when it moved by
        less than ``MOVE_MIN_M`` since the last pose)."""
        m = np.asarray(magnet, dtype=float)
        j = self.joints
        if self._shown and j is not None and float(np.linalg.norm(m - j["magnet"])) < \
                MOVE_MIN_M:
            return
        self.joints = ur5_joints(self.base, m)
        for name, (start, R, length) in link_poses(self.joints).items():
            self._writer.place(self._node(name, length), start, R)
        self._shown = True

    def hide(self) -> None:
        for node in self.nodes.values():
            self._writer.show(False, node)
        self._shown = False
