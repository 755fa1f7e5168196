"""Conversion between the control loop's objects and the JSON messages of a recording.

:class:`~core.control_types.Snapshot`, :class:`~core.types.MagFrame`, operator
:class:`~core.control_types.Command` and events ↔ plain JSON dicts (SI units; non-finite
floats become ``null`` and come back as NaN), plus the small encodings the writer and
the reader share (log time in ns, MCAP metadata strings).

The snapshot's typed records keep the JSON form recordings have always had:
:class:`~core.control_types.ForceSplit` is ``forces`` ``{"f_p", "f_l", "f_r": [x, y, z]
N, "theta_ax": rad}`` (``{}``: none); :class:`~core.control_types.AutopilotStatus` is
``autopilot`` with ``speed_mm_s`` (mm/s), ``decision_ms_mean`` / ``decision_ms_max``
(ms) and ``log`` as ``[[t, text], …]`` (:func:`forces_json`, :func:`autopilot_json` and
their inverses).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core.control_types import (
    AutoPhase,
    AutopilotLogEntry,
    AutopilotStatus,
    Command,
    ControllerState,
    ForceSplit,
    OperatorParams,
    Snapshot,
)
from core.recording.schemas import SNAPSHOT_SPLIT
from core.schedules import Mode
from core.types import CapsuleEstimate, MagFrame, SimTruth

# --------------------------------------------------------------------------
# Plain JSON
# --------------------------------------------------------------------------


def to_jsonable(obj: Any) -> Any:
    """Plain JSON data from dataclasses, enums, numpy arrays/scalars, tuples and dicts.

    Non-finite floats become ``null`` (JSON has no NaN/Inf).
    """
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f" and not np.isfinite(obj).all():
            return to_jsonable(obj.astype(object))
        if obj.dtype == object:
            return [to_jsonable(v) for v in obj.tolist()]
        return obj.tolist()
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)



def dumps_json(obj: Any) -> bytes:
    """Compact JSON bytes of plain JSON data (NaN/Inf are an error: convert first)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def to_ns(t: float | None) -> int:
    """Log time (ns, unsigned) from a time in seconds; times before 0 are clamped to 0."""
    if t is None or not math.isfinite(t):
        return 0
    return max(0, int(round(t * 1e9)))


def metadata_strings(d: dict) -> dict[str, str]:
    """MCAP metadata values are strings: keep strings, JSON-encode the rest."""
    out = {}
    for k, v in d.items():
        v = to_jsonable(v)
        out[str(k)] = v if isinstance(v, str) else json.dumps(v)
    return out


# --------------------------------------------------------------------------
# Snapshots
# --------------------------------------------------------------------------


def forces_json(f: ForceSplit | None) -> dict:
    """The recorded ``forces`` of a snapshot: ``{}`` for none; ``theta_ax`` is left out
    when it is not known (NaN)."""
    if f is None:
        return {}
    d = {"f_p": to_jsonable(f.f_p), "f_l": to_jsonable(f.f_l), "f_r": to_jsonable(f.f_r)}
    if math.isfinite(f.theta_ax):
        d["theta_ax"] = float(f.theta_ax)
    return d


def forces_from_json(d: dict | None) -> ForceSplit | None:
    """The :class:`ForceSplit` of a recorded ``forces`` (None for ``{}``)."""
    if not d:
        return None
    th = d.get("theta_ax")
    vec = {k: np.asarray(d[k], dtype=float) for k in ("f_p", "f_l", "f_r")}  # null → NaN
    return ForceSplit(vec["f_p"], vec["f_l"], vec["f_r"], math.nan if th is None else float(th))


def autopilot_json(a: AutopilotStatus | None) -> dict | None:
    """The recorded ``autopilot`` of a snapshot (None outside mode Auto): plain JSON, the
    speed in mm/s, the decision times in ms, the log as [t, text] pairs."""
    if a is None:
        return None
    return to_jsonable({
        "log": [[e.t, e.text] for e in a.log],
        "events": a.events,
        "phase": a.phase,
        "frozen": list(a.frozen),
        "ranges": {k: [lo, hi] for k, (lo, hi) in a.ranges.items()},
        "speed_mm_s": None if a.speed_m_s is None else a.speed_m_s * 1e3,
        "probe": a.probe,
        "recovery_step": a.recovery_step,
        "pole_slips": a.pole_slips,
        "relaxed": a.relaxed,
        "operator_requests": a.operator_requests,
        "changes": a.changes,
        "decision_ms_mean": a.decision_s_mean * 1e3,
        "decision_ms_max": a.decision_s_max * 1e3,
        "decision_ticks": a.decision_ticks,
        "decision_ticks_over_0_1ms": a.decision_ticks_over_0_1ms,
    })


def autopilot_from_json(d: dict | None) -> AutopilotStatus | None:
    """The :class:`AutopilotStatus` of a recorded ``autopilot`` (a key an older recording
    lacks reads as none: 0, empty, or None; a speed or time null as NaN)."""
    if d is None:
        return None

    def si(key: str) -> float:  # ms → s
        v = d.get(key)
        return math.nan if v is None else float(v) / 1e3

    speed = d.get("speed_mm_s")
    return AutopilotStatus(
        log=tuple(AutopilotLogEntry(float(t), str(text)) for t, text in d.get("log") or ()),
        events=int(d.get("events") or 0),
        phase=AutoPhase(d["phase"]),
        frozen=tuple(d.get("frozen") or ()),
        ranges={k: (float(v[0]), float(v[1])) for k, v in (d.get("ranges") or {}).items()},
        speed_m_s=None if speed is None else float(speed) / 1e3,
        probe=d.get("probe"),
        recovery_step=int(d.get("recovery_step") or 0),
        pole_slips=int(d.get("pole_slips") or 0),
        relaxed=int(d.get("relaxed") or 0),
        operator_requests=int(d.get("operator_requests") or 0),
        changes=int(d.get("changes") or 0),
        decision_s_mean=si("decision_ms_mean"),
        decision_s_max=si("decision_ms_max"),
        decision_ticks=int(d.get("decision_ticks") or 0),
        decision_ticks_over_0_1ms=int(d.get("decision_ticks_over_0_1ms") or 0),
    )


#: Snapshot fields whose JSON form is their own (recorded exactly as before they were typed)
_SNAPSHOT_JSON: dict[str, Callable[[Any], Any]] = {
    "forces": forces_json,
    "autopilot": autopilot_json,
}


def snapshot_messages(s: Snapshot) -> list[tuple[str, dict]]:
    """Split a Snapshot into (topic, JSON dict) messages; inverse: snapshot_from_messages."""
    # the truth under its recorded keys (SimTruth.to_record), the typed records by their
    # own JSON form, every other field by name
    d = {f.name: (_SNAPSHOT_JSON[f.name] if f.name in _SNAPSHOT_JSON else to_jsonable)(
        getattr(s, f.name)) for f in dataclasses.fields(s) if f.name != "truth"}
    head = {"t": d.pop("t"), "tick": d.pop("tick")}
    out: list[tuple[str, dict]] = []
    est = d.pop("estimate")
    truth = None if s.truth is None else to_jsonable(s.truth.to_record())
    split = {topic: {k: d.pop(k, None) for k in keys} for topic, keys in SNAPSHOT_SPLIT.items()}
    out.append(("/controller/state", {**head, **d}))
    if est is None:
        out.append(("/localization", {**head, "present": False}))
    else:
        est_t = est.pop("t", head["t"])
        out.append(("/localization", {**head, "present": True, "estimate_t": est_t, **est}))
    for topic, fields in split.items():
        out.append((topic, {**head, **fields}))
    if truth is not None:
        out.append(("/sim/truth", {**head, **truth}))
    return out


def _arr(v) -> np.ndarray | None:
    """Array from JSON lists (null → NaN: numpy converts None to NaN for float dtype)."""
    return None if v is None else np.asarray(v, dtype=float)


def _build_dataclass(cls, d: dict, convert: dict[str, Callable] | None = None):
    convert = convert or {}
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v = d[f.name]
            kwargs[f.name] = convert[f.name](v) if f.name in convert and v is not None else v
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kwargs[f.name] = None
    return cls(**kwargs)


def _estimate_from(d: dict) -> CapsuleEstimate | None:
    if not d.get("present", False):
        return None
    d = dict(d)
    d["t"] = d.get("estimate_t", d.get("t"))
    return _build_dataclass(
        CapsuleEstimate,
        d,
        {"position": _arr, "moment_dir": _arr, "axis": _arr, "info": dict},
    )


def _params_from(d: dict) -> OperatorParams:
    return _build_dataclass(OperatorParams, d, {"mode": Mode.parse})


def snapshot_from_messages(msgs: dict[str, dict]) -> Snapshot:
    """Rebuild a :class:`Snapshot` from its messages ``{topic: dict}`` (one tick)."""
    state = msgs.get("/controller/state")
    if state is None:
        raise ValueError("a snapshot needs its /controller/state message")
    d: dict[str, Any] = dict(state)
    for topic in SNAPSHOT_SPLIT:
        part = msgs.get(topic)
        if part is not None:
            d.update({k: v for k, v in part.items() if k not in ("t", "tick")})
    loc = msgs.get("/localization")
    d["estimate"] = _estimate_from(loc) if loc is not None else None
    truth = msgs.get("/sim/truth")  # its t is the world's (the truth's overrides the head)
    d["truth"] = None if truth is None else SimTruth.from_record(truth)
    vec = _arr
    return _build_dataclass(
        Snapshot,
        d,
        {
            "state": ControllerState,
            "params": _params_from,
            "heading": vec,
            "actuator_target": vec,
            "actuator_axis": vec,
            "actuator_actual": vec,
            "forces": forces_from_json,
            "autopilot": autopilot_from_json,
            "faults": tuple,
            "warnings": tuple,
            "warning_codes": tuple,
            "warning_fields": lambda x: tuple(dict(d) for d in x),
            "autopilot_events": tuple,
            "theta_ax": lambda x: float("nan") if x is None else float(x),
        },
    )


# --------------------------------------------------------------------------
# Frames, layout, operator commands, events
# --------------------------------------------------------------------------


def frame_message(
    frame: MagFrame, actuator_position=None, actuator_moment=None
) -> dict[str, Any]:
    """The /array/frame message: readings (T), optionally the actuator position (m) and
    moment (A·m²) at the frame."""
    d = {
        "seq": int(frame.seq),
        "t": float(frame.t),
        "readings_T": to_jsonable(frame.readings),
        "valid": frame.valid.tolist(),
    }
    if actuator_position is not None:
        d["actuator_position"] = to_jsonable(np.asarray(actuator_position, dtype=float))
    if actuator_moment is not None:
        d["actuator_moment"] = to_jsonable(np.asarray(actuator_moment, dtype=float))
    return d


def frame_from_message(d: dict) -> MagFrame:
    """The :class:`MagFrame` of an /array/frame message (null readings → NaN)."""
    r = np.asarray(d["readings_T"], dtype=float).reshape(-1, 3)
    return MagFrame(seq=int(d["seq"]), t=float(d["t"]), readings=r, valid=np.asarray(d["valid"]))


def layout_message(
    sensor_positions, *, background, calibration, capsule_moment: float | None,
    actuator_moment: float | None, period: float | None, t: float | None,
) -> dict[str, Any]:
    """The /array/layout message (arrays as given: :func:`to_jsonable` converts them).

    sensor_positions (N, 3) m, checked here; background (N, 3) T; calibration: a
    :class:`~core.types.SensorCalibration` (offset T, gain); moments A·m²; period s.
    """
    pos = np.asarray(sensor_positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"sensor_positions must have shape (N, 3), got {pos.shape}")
    return {
        "t": t,
        "sensor_positions": pos,
        "background": None if background is None else np.asarray(background, float),
        "calibration_offset": None if calibration is None else calibration.offset,
        "calibration_gain": None if calibration is None else calibration.gain,
        "capsule_moment": capsule_moment,
        "actuator_moment": actuator_moment,
        "period": period,
    }


def command_message(cmd: Command, t: float) -> dict[str, Any]:
    """The /operator message of an operator command at ``t`` (s)."""
    return {
        "t": t, "kind": to_jsonable(cmd.kind), "params": to_jsonable(cmd.params),
        "client": str(cmd.client),
    }


def event_message(kind: str, data: dict, t: float) -> dict[str, Any]:
    """The /events message: ``kind`` (fault, state, recorder, …) and its data at ``t`` (s)."""
    return {"t": t, "kind": kind, "data": data}


def geometry_message(arm_base=None, tube=None, t: float | None = None) -> dict[str, Any]:
    """The /scene/geometry message: the arm base (3,) m and the simulated tube
    (``(centreline (M, 3) m, radius (M,) m)``), checked here."""
    base = None if arm_base is None else np.asarray(arm_base, dtype=float).reshape(-1)
    if base is not None and base.shape != (3,):
        raise ValueError(f"arm_base must have shape (3,) m, got {base.shape}")
    centre = radius = None
    if tube is not None:
        centre = np.asarray(tube[0], dtype=float)
        radius = np.asarray(tube[1], dtype=float).reshape(-1)
        if centre.ndim != 2 or centre.shape[1] != 3 or len(radius) != len(centre):
            raise ValueError(f"tube needs a centreline (M, 3) m and radius (M,) m, got "
                             f"{centre.shape} and {radius.shape}")
    return {"t": t, "arm_base": base, "tube_centreline": centre, "tube_radius": radius}
