"""Foxglove's well-known message types as JSON Schemas (JSON encoding, ``jsonschema``).

Foxglove recognises a channel by its schema *name* (``foxglove.FrameTransforms``, …) and,
for JSON messages, reads the fields by the names of its published schemas: times are
``{"sec", "nsec"}`` objects, vectors ``{"x", "y", "z"}``, quaternions ``{"x", "y", "z",
"w"}``, colours ``{"r", "g", "b", "a"}`` in 0–1, enums their integer values. The schemas
below are built from those field lists (same titles, properties and required fields as
the published ones), so any JSON Schema validator checks a message against them and the
test suite checks the field names against the Foxglove SDK's own message classes.

Only the four types the recordings use are here: :data:`FRAME_TRANSFORMS`,
:data:`SCENE_UPDATE`, :data:`POSE_IN_FRAME` and :data:`LOG`.
"""

from __future__ import annotations

from typing import Any

_NUM: dict[str, Any] = {"type": "number"}
_STR: dict[str, Any] = {"type": "string"}
_BOOL: dict[str, Any] = {"type": "boolean"}
_UINT: dict[str, Any] = {"type": "integer", "minimum": 0}

#: foxglove.Log levels
LOG_UNKNOWN, LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = range(6)
#: foxglove.LinePrimitive types
LINE_STRIP, LINE_LOOP, LINE_LIST = range(3)


def _obj(title: str, props: dict[str, Any], description: str = "") -> dict[str, Any]:
    """An object type with every property required (as Foxglove's schemas have them)."""
    out: dict[str, Any] = {"title": title, "type": "object", "properties": props,
                           "required": list(props)}
    if description:
        out["description"] = description
    return out


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(title: str, names: tuple[str, ...]) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": n, "const": k} for k, n in enumerate(names)]}


def _xyz(title: str) -> dict[str, Any]:
    return _obj(title, {"x": _NUM, "y": _NUM, "z": _NUM})


TIME: dict[str, Any] = {
    "type": "object", "title": "time",
    "properties": {"sec": _UINT, "nsec": {"type": "integer", "minimum": 0,
                                          "maximum": 999_999_999}},
}
DURATION: dict[str, Any] = {
    "type": "object", "title": "duration",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0,
                                                        "maximum": 999_999_999}},
}
VECTOR3 = _xyz("foxglove.Vector3")
POINT3 = _xyz("foxglove.Point3")
QUATERNION = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
COLOR = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
POSE = _obj("foxglove.Pose", {"position": VECTOR3, "orientation": QUATERNION})

_PRIMITIVES: dict[str, dict[str, Any]] = {
    "arrows": _obj("foxglove.ArrowPrimitive", {
        "pose": POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM,
        "head_diameter": _NUM, "color": COLOR}),
    "cubes": _obj("foxglove.CubePrimitive", {"pose": POSE, "size": VECTOR3, "color": COLOR}),
    "spheres": _obj("foxglove.SpherePrimitive", {"pose": POSE, "size": VECTOR3,
                                                 "color": COLOR}),
    "cylinders": _obj("foxglove.CylinderPrimitive", {
        "pose": POSE, "size": VECTOR3, "bottom_scale": _NUM, "top_scale": _NUM,
        "color": COLOR}),
    "lines": _obj("foxglove.LinePrimitive", {
        "type": _enum("foxglove.LineType", ("LINE_STRIP", "LINE_LOOP", "LINE_LIST")),
        "pose": POSE, "thickness": _NUM, "scale_invariant": _BOOL, "points": _array(POINT3),
        "color": COLOR, "colors": _array(COLOR), "indices": _array(_UINT)}),
    "triangles": _obj("foxglove.TriangleListPrimitive", {
        "pose": POSE, "points": _array(POINT3), "color": COLOR, "colors": _array(COLOR),
        "indices": _array(_UINT)}),
    "texts": _obj("foxglove.TextPrimitive", {
        "pose": POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL,
        "color": COLOR, "text": _STR}),
    "models": _obj("foxglove.ModelPrimitive", {
        "pose": POSE, "scale": VECTOR3, "color": COLOR, "override_color": _BOOL, "url": _STR,
        "media_type": _STR, "data": {"type": "string", "contentEncoding": "base64"}}),
}
#: the primitive lists of a SceneEntity, in the schema's order
PRIMITIVE_KINDS: tuple[str, ...] = tuple(_PRIMITIVES)

SCENE_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": TIME, "frame_id": _STR, "id": _STR, "lifetime": DURATION,
    "frame_locked": _BOOL,
    "metadata": _array(_obj("foxglove.KeyValuePair", {"key": _STR, "value": _STR})),
    **{kind: _array(schema) for kind, schema in _PRIMITIVES.items()},
}, "A visual element in a 3D scene")

FRAME_TRANSFORM = _obj("foxglove.FrameTransform", {
    "timestamp": TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
    "translation": VECTOR3, "rotation": QUATERNION,
}, "A transform between two reference frames in 3D space")


def _top(schema: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


FRAME_TRANSFORMS = _top(_obj("foxglove.FrameTransforms", {
    "transforms": _array(FRAME_TRANSFORM)}, "An array of FrameTransform messages"))
SCENE_UPDATE = _top(_obj("foxglove.SceneUpdate", {
    "deletions": _array(_obj("foxglove.SceneEntityDeletion", {
        "timestamp": TIME,
        "type": _enum("foxglove.SceneEntityDeletionType", ("MATCHING_ID", "ALL")),
        "id": _STR})),
    "entities": _array(SCENE_ENTITY),
}, "An update to the entities displayed in a 3D scene"))
POSE_IN_FRAME = _top(_obj("foxglove.PoseInFrame", {
    "timestamp": TIME, "frame_id": _STR, "pose": POSE,
}, "A timestamped pose for an object or reference frame in 3D space"))
LOG = _top(_obj("foxglove.Log", {
    "timestamp": TIME,
    "level": _enum("foxglove.LogLevel", ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR",
                                         "FATAL")),
    "message": _STR, "name": _STR, "file": _STR, "line": _UINT,
}, "A log message"))
