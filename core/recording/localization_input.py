"""Contract 3 from a recording: its raw frames as the arrays ``rrma-localize`` takes.

:func:`load_localization_input` gives the npz-style arrays of contract 3 (plus the
localization the controller logged for each frame), :func:`read_localization_input`
the same and what a damaged recording lost; :func:`compare_with_logged` compares an
offline re-localization with that logged one.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from core.layout import grid_positions
from core.recording.damage import ReadReport, RecordingError
from core.recording.messages import to_ns
from core.recording.reader import RecordingReader


def load_localization_input(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of contract 3 (``rrma-localize`` input) from a recording's raw frames.

    Keys: sensor_positions (N,3) m, readings (T,N,3) T, timestamps (T,) s, seq (T,),
    valid (T,N); background (N,3) T, actuator_positions (T,3) m, actuator_moments
    (T,3) A·m², capsule_moment (A·m²) when recorded; ``logged_*`` arrays with the
    localization the controller logged for each frame (NaN where none).

    A damaged recording gives the frames that could be read (``seq`` shows the gaps);
    :func:`read_localization_input` also says what was lost. Raises
    :class:`~core.recording.damage.RecordingError` when no frame can be read.
    """
    return read_localization_input(path)[0]


def read_localization_input(
    path: str | os.PathLike,
) -> tuple[dict[str, np.ndarray], ReadReport]:
    """:func:`load_localization_input` and the :class:`ReadReport` of its frames."""
    with RecordingReader(path) as rec:
        layout = rec.layout()
        frames = [m.data for m in rec.iter("/array/frame")]
        logged = {
            to_ns(m.data["t"]): m.data for m in rec.iter("/localization")
            if m.data.get("present") and isinstance(m.data.get("t"), int | float)
        }
        try:
            out = _frame_arrays(frames)
        except (KeyError, TypeError, ValueError) as e:
            raise RecordingError(path, f"/array/frame messages of different shapes ({e})") from None
        report = rec.report(len(frames))
        if not frames:
            what = "no /array/frame messages: nothing to localize"
            if report.lossy:
                what = f"no readable /array/frame messages ({report.summary()})"
            raise RecordingError(path, what)
        lost_layout = layout is None and bool(rec.unreadable.get("/array/layout")
                                              or rec.unreadable_unknown)
    if lost_layout:
        raise RecordingError(path, "the /array/layout message is unreadable: the sensor "
                             f"positions are unknown ({report.summary()})")
    out.update(_layout_arrays(path, layout, out["readings"].shape[1]))
    p_a = [d.get("actuator_position") for d in frames]
    m_a = [d.get("actuator_moment") for d in frames]
    if all(p is not None for p in p_a) and all(m is not None for m in m_a):
        out["actuator_positions"] = np.asarray(p_a, dtype=float)
        out["actuator_moments"] = np.asarray(m_a, dtype=float)
    if logged:
        out.update(_logged_arrays(logged, out["timestamps"]))
    return out, report


def _frame_arrays(frames: list[dict]) -> dict[str, np.ndarray]:
    """readings (T,N,3) T, timestamps (T,) s, seq (T,), valid (T,N) of /array/frame data."""
    return {
        "readings": np.asarray([d["readings_T"] for d in frames], dtype=float),
        "timestamps": np.asarray([d["t"] for d in frames], dtype=float),
        "seq": np.asarray([d["seq"] for d in frames], dtype=np.int64),
        "valid": np.asarray([d["valid"] for d in frames], dtype=bool),
    }


def _layout_arrays(
    path: str | os.PathLike, layout: dict | None, n: int
) -> dict[str, np.ndarray]:
    """sensor_positions (n,3) m and, when recorded, background (n,3) T and capsule_moment
    (A·m²) from the /array/layout message; without one, the default grid if it has n
    sensors."""
    out: dict[str, np.ndarray] = {}
    if layout is not None:
        out["sensor_positions"] = np.asarray(layout["sensor_positions"], dtype=float)
        if layout.get("background") is not None:
            out["background"] = np.asarray(layout["background"], dtype=float)
        if layout.get("capsule_moment") is not None:
            out["capsule_moment"] = np.asarray(float(layout["capsule_moment"]))
    else:

        grid = grid_positions()
        if len(grid) != n:
            raise RecordingError(
                path, f"no /array/layout message and {n} sensors per frame "
                f"(the default grid has {len(grid)}): cannot know the sensor positions"
            )
        out["sensor_positions"] = grid
    if out["sensor_positions"].shape != (n, 3):
        raise RecordingError(
            path, f"/array/layout has {out['sensor_positions'].shape} sensor positions, "
            f"frames have {n} sensors"
        )
    return out


def _logged_arrays(logged: dict[int, dict], timestamps: np.ndarray) -> dict[str, np.ndarray]:
    """logged_position (T,3) m, logged_moment_dir (T,3), logged_ok (T,): the /localization
    message logged at each frame's time (log time, ns), NaN / False where none."""
    lp = np.full((len(timestamps), 3), np.nan)
    ld = np.full((len(timestamps), 3), np.nan)
    lok = np.zeros(len(timestamps), dtype=bool)
    for k, t in enumerate(timestamps.tolist()):
        est = logged.get(to_ns(t))
        if est is not None:
            if est.get("position") is not None:
                lp[k] = est["position"]
            if est.get("moment_dir") is not None:
                ld[k] = est["moment_dir"]
            lok[k] = bool(est.get("ok"))
    return {"logged_position": lp, "logged_moment_dir": ld, "logged_ok": lok}


def compare_with_logged(inp: dict, frames: list[dict]) -> dict[str, Any]:
    """Median/95th-percentile difference between an offline re-localization (contract-3
    ``frames``) and the localization logged in the recording (``logged_*`` of
    :func:`load_localization_input`). Distances in mm, angles in degrees."""
    if "logged_position" not in inp:
        return {"frames_compared": 0, "note": "the recording has no logged localization"}
    lp = inp["logged_position"]
    ld = inp["logged_moment_dir"]
    dp, da = [], []
    for k, fr in enumerate(frames[: len(lp)]):
        if fr.get("position") is None or not np.isfinite(lp[k]).all():
            continue
        dp.append(float(np.linalg.norm(np.asarray(fr["position"]) - lp[k])))
        if fr.get("moment_dir") is not None and np.isfinite(ld[k]).all():
            c = float(np.clip(np.dot(fr["moment_dir"], ld[k]), -1.0, 1.0))
            da.append(math.degrees(math.acos(c)))
    if not dp:
        return {"frames_compared": 0, "note": "no frame has both estimates"}
    return {
        "frames_compared": len(dp),
        "position_diff_median_mm": float(np.median(dp) * 1e3),
        "position_diff_p95_mm": float(np.percentile(dp, 95) * 1e3),
        "moment_dir_diff_median_deg": float(np.median(da)) if da else None,
        "moment_dir_diff_p95_deg": float(np.percentile(da, 95)) if da else None,
    }
