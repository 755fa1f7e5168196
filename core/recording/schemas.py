"""The recording's channels: one topic each, its JSON Schema, and the file format name.

The project's own topics (log time = Unix-epoch ns, see ``rrma.clock`` in
docs/recordings.md; ``t`` in every message = the controller/array clock, s)::

    /array/layout      sensor positions (m), background (T), calibration, moments (A·m²)
    /array/frame       seq, t, readings_T (N,3) raw in world axes, valid (N,)
                       [+ actuator_position (m), actuator_moment (A·m²) at the frame]
    /localization      the controller's CapsuleEstimate (position m, moment_dir, axis, …)
    /controller/state  state, reason, operator params (SI), heading, progress, forces (N), …
    /arm/command       actuator_target (m), actuator_axis (unit)
    /arm/feedback      actuator_actual (m)
    /motor/command     theta_ax (rad, unwrapped)
    /motor/feedback    motor_angle_deg (deg)
    /sim/truth         simulation ground truth (simulated sessions only): core.types.SimTruth
                       under its recorded keys (SimTruth.to_record)
    /operator          operator actions and parameter changes, with the client
    /events            faults, state changes, recorder notices
    /scene/geometry    what the 3-D view draws that is not in a snapshot: the arm base (m)
                       and, in simulation, the tube (centreline m, radius m)

plus the Foxglove views of the same data in Foxglove's well-known types
(:data:`~core.recording.foxglove.FOXGLOVE_SCHEMAS`: transforms, scene, capsule pose,
log). :data:`SCHEMAS` holds every channel a recording declares.

A controller :class:`~core.control_types.Snapshot` is spread over
:data:`SNAPSHOT_TOPICS`; :data:`SNAPSHOT_SPLIT` names the Snapshot fields that have a
topic of their own.
"""

from __future__ import annotations

from collections.abc import Iterable

from core.control_types import CommandKind, ControllerState
from core.recording.foxglove import FOXGLOVE_SCHEMAS

#: /1: log time = the controller clock; /2: log time = Unix-epoch ns (``rrma.clock``
#: metadata gives the offset), Foxglove channels and /scene/geometry added
FORMAT = "rrma-recording/2"
PROFILE = ""  # no ROS profile: plain JSON messages

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_VEC3_OR_NULL = {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3}
_T = {"type": "number", "description": "time (s), the controller / array clock"}
_TICK = {"type": "integer", "description": "controller tick"}


def _schema(title: str, props: dict, required: Iterable[str], extra: bool = True) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(required),
        "additionalProperties": extra,
    }


PROJECT_SCHEMAS: dict[str, dict] = {
    "/array/layout": _schema(
        "rrma.ArrayLayout",
        {
            "t": _T,
            "sensor_positions": {
                "type": "array",
                "items": _VEC3,
                "description": "(N, 3) sensor positions, bed frame (m)",
            },
            "background": {
                "type": ["array", "null"],
                "items": _VEC3,
                "description": "(N, 3) readings with no magnet present (T)",
            },
            "calibration_offset": {"type": ["array", "null"], "items": _VEC3,
                                   "description": "(N, 3) offset (T)"},
            "calibration_gain": {"type": ["array", "null"],
                                 "description": "(N, 3, 3) gain, dimensionless"},
            "capsule_moment": {**_NUM_OR_NULL, "description": "nominal capsule moment (A·m²)"},
            "actuator_moment": {**_NUM_OR_NULL, "description": "actuator moment (A·m²)"},
            "period": {**_NUM_OR_NULL, "description": "nominal frame period (s)"},
        },
        ["t", "sensor_positions"],
    ),
    "/array/frame": _schema(
        "rrma.MagFrame",
        {
            "seq": {"type": "integer", "description": "acquisition sequence number"},
            "t": _T,
            "readings_T": {
                "type": "array",
                "items": {"type": "array", "items": _NUM_OR_NULL, "minItems": 3, "maxItems": 3},
                "description": "(N, 3) raw flux density in world axes (T)",
            },
            "valid": {"type": "array", "items": {"type": "boolean"}},
            "actuator_position": {**_VEC3_OR_NULL, "description": "actuator centre (m)"},
            "actuator_moment": {**_VEC3_OR_NULL, "description": "actuator moment (A·m²)"},
        },
        ["seq", "t", "readings_T", "valid"],
    ),
    "/localization": _schema(
        "rrma.CapsuleEstimate",
        {
            "t": _T,
            "tick": _TICK,
            "present": {"type": "boolean", "description": "false: no estimate this tick"},
            "position": {**_VEC3_OR_NULL, "description": "capsule position (m)"},
            "moment_dir": {**_VEC3_OR_NULL, "description": "unit capsule moment"},
            "axis": {**_VEC3_OR_NULL, "description": "unit capsule axis ω_c, null until known"},
            "moment": {**_NUM_OR_NULL, "description": "estimated moment (A·m²)"},
            "residual_rms_T": {**_NUM_OR_NULL, "description": "fit residual RMS (T)"},
            "position_std_m": {**_NUM_OR_NULL, "description": "1-σ position (m)"},
            "ok": {"type": ["boolean", "null"]},
            "info": {"type": ["object", "null"]},
        },
        ["t", "tick", "present"],
    ),
    "/controller/state": _schema(
        "rrma.ControllerState",
        {
            "t": _T,
            "tick": _TICK,
            "state": {"type": "string", "enum": [s.value for s in ControllerState]},
            "reason": {"type": "string"},
            "params": {
                "type": "object",
                "description": "operator params, SI: theta_ar/alpha/beta (rad), d (m), "
                "speed (rad/s)",
            },
            "heading": {**_VEC3_OR_NULL, "description": "unit ω_dc in use"},
            "travelled_m": {**_NUM_OR_NULL, "description": "distance travelled (m)"},
            "speed_m_s": {**_NUM_OR_NULL, "description": "capsule speed (m/s)"},
            "net_roll_turns": {**_NUM_OR_NULL, "description": "net capsule roll (turns)"},
            "forces": {"type": "object", "description": "f_p, f_l, f_r at the capsule (N)"},
            "faults": {"type": "array", "items": {"type": "string"}},
            "warnings": {"type": "array", "items": {"type": "string"}},
            "warning_codes": {"type": "array", "items": {"type": "string"},
                              "description": "the kind of each warning (same order)"},
            "warning_fields": {"type": "array", "items": {"type": "object"},
                               "description": "what each warning is about (SI, same order)"},
            "tick_ms": {**_NUM_OR_NULL, "description": "compute time of the tick (ms)"},
            "loop_hz": {**_NUM_OR_NULL, "description": "measured tick rate (Hz)"},
        },
        ["t", "tick", "state"],
    ),
    "/arm/command": _schema(
        "rrma.ArmCommand",
        {
            "t": _T,
            "tick": _TICK,
            "actuator_target": {**_VEC3_OR_NULL, "description": "commanded p_a (m)"},
            "actuator_axis": {**_VEC3_OR_NULL, "description": "commanded unit ω_a"},
        },
        ["t", "tick"],
    ),
    "/arm/feedback": _schema(
        "rrma.ArmFeedback",
        {
            "t": _T,
            "tick": _TICK,
            "actuator_actual": {**_VEC3_OR_NULL, "description": "measured p_a (m)"},
        },
        ["t", "tick"],
    ),
    "/motor/command": _schema(
        "rrma.MotorCommand",
        {
            "t": _T,
            "tick": _TICK,
            "theta_ax": {**_NUM_OR_NULL, "description": "commanded θ_ax (rad, unwrapped)"},
        },
        ["t", "tick"],
    ),
    "/motor/feedback": _schema(
        "rrma.MotorFeedback",
        {
            "t": _T,
            "tick": _TICK,
            "motor_angle_deg": {**_NUM_OR_NULL, "description": "motor shaft angle (deg)"},
        },
        ["t", "tick"],
    ),
    "/sim/truth": _schema(
        "rrma.SimTruth",
        {"t": _T, "tick": _TICK},
        ["t", "tick"],
    ),
    "/operator": _schema(
        "rrma.OperatorAction",
        {
            "t": _T,
            "kind": {"type": "string", "enum": [k.value for k in CommandKind]},
            "params": {"type": "object", "description": "changed OperatorParams fields (SI)"},
            "client": {"type": "string", "description": "who sent it"},
        },
        ["t", "kind", "params", "client"],
    ),
    "/events": _schema(
        "rrma.Event",
        {
            "t": _T,
            "kind": {"type": "string", "description": "fault, state, recorder, …"},
            "data": {"type": "object"},
        },
        ["t", "kind", "data"],
    ),
    "/scene/geometry": _schema(
        "rrma.SceneGeometry",
        {
            "t": _T,
            "arm_base": {**_VEC3_OR_NULL, "description": "arm base, bed frame (m)"},
            "tube_centreline": {"type": ["array", "null"], "items": _VEC3,
                                "description": "(M, 3) simulated lumen centreline (m)"},
            "tube_radius": {"type": ["array", "null"], "items": _NUM,
                            "description": "(M,) lumen radius (m)"},
        },
        ["t"],
    ),
}
#: every channel of a recording: the project's and the Foxglove views
SCHEMAS: dict[str, dict] = {**PROJECT_SCHEMAS, **FOXGLOVE_SCHEMAS}

TOPICS: tuple[str, ...] = tuple(SCHEMAS)
PROJECT_TOPICS: tuple[str, ...] = tuple(PROJECT_SCHEMAS)

#: Snapshot fields recorded on a topic of their own; every other field goes to
#: /controller/state (fields added to Snapshot later are recorded there too).
SNAPSHOT_SPLIT: dict[str, tuple[str, ...]] = {
    "/arm/command": ("actuator_target", "actuator_axis"),
    "/arm/feedback": ("actuator_actual",),
    "/motor/command": ("theta_ax",),
    "/motor/feedback": ("motor_angle_deg",),
}
SNAPSHOT_TOPICS: tuple[str, ...] = (
    "/controller/state",
    "/localization",
    *SNAPSHOT_SPLIT,
    "/sim/truth",
)
