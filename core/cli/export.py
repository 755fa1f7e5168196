"""``rrma-export FILE.mcap --csv DIR | --npz FILE``: a recording for analysis elsewhere.

* ``--csv DIR``: one CSV per topic (``DIR/array_frame.csv``, ``DIR/localization.csv``, …),
  nested fields flattened (``position.x (m)``, ``readings_T[12].z (T)``), the unit of every
  column in its header; plus ``DIR/metadata.json`` (session metadata and configuration).
* ``--npz FILE``: the raw frames as contract 3's input (``sensor_positions``, ``readings``,
  ``timestamps`` and, when recorded, ``background``, ``actuator_positions``,
  ``actuator_moments``, ``capsule_moment``), so ``rrma-localize FILE.npz`` re-localizes
  them; plus ``seq``, ``valid`` and ``logged_position`` / ``logged_moment_dir`` /
  ``logged_ok`` (the localization logged during the session, NaN where none).

``--start S`` / ``--end S`` (s, recording clock) export a time window of the CSVs.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.recording import SCHEMAS, RecordingReader, load_localization_input

_AXES = ("x", "y", "z")

#: unit of a field by name (SI); other names get theirs from the suffix (see _unit)
_UNITS = {
    "t": "s", "estimate_t": "s", "period": "s",
    "seq": "1", "tick": "1",
    "position": "m", "actuator_target": "m", "actuator_actual": "m",
    "actuator_position": "m", "sensor_positions": "m", "capsule_position": "m", "d": "m",
    "heading": "1", "axis": "1", "moment_dir": "1", "actuator_axis": "1", "capsule_axis": "1",
    "moment": "A·m²", "capsule_moment": "A·m²", "actuator_moment": "A·m²",
    "theta_ax": "rad", "theta_ar": "rad", "alpha": "rad", "beta": "rad",
    "speed": "rad/s",
    "f_p": "N", "f_l": "N", "f_r": "N",
    "background": "T", "calibration_offset": "T", "calibration_gain": "1",
    "valid": "bool", "ok": "bool", "present": "bool",
}
_SUFFIX_UNITS = (
    ("_m_s", "m/s"), ("_mm_s", "mm/s"), ("_deg", "deg"), ("_mm", "mm"), ("_ms", "ms"),
    ("_rad", "rad"), ("_T", "T"), ("_m", "m"), ("_s", "s"), ("_hz", "Hz"), ("_N", "N"),
    ("_turns", "turns"),
)


def _unit(path: tuple) -> str:
    for name in reversed(path):
        if isinstance(name, str) and name not in _AXES:
            if name in _UNITS:
                return _UNITS[name]
            for suf, u in _SUFFIX_UNITS:
                if name.endswith(suf):
                    return u
            return ""
    return ""


def _flatten(value, path: tuple, out: dict) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, (*path, k), out)
    elif isinstance(value, list):
        if len(value) == 3 and all(
            v is None or (isinstance(v, int | float) and not isinstance(v, bool)) for v in value
        ):
            for ax, v in zip(_AXES, value, strict=True):
                _flatten(v, (*path, ax), out)
        else:
            for i, v in enumerate(value):
                _flatten(v, (*path, i), out)
    else:
        out[path] = value


def _column(path: tuple) -> str:
    name = ""
    for p in path:
        if isinstance(p, int):
            name += f"[{p}]"
        else:
            name += ("." if name else "") + p
    u = _unit(path)
    return f"{name} ({u})" if u else name


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def _vector_fields(topic: str) -> set[str]:
    """Top-level properties that are 3-vectors or null (always three columns)."""
    props = SCHEMAS.get(topic, {}).get("properties", {})
    return {k for k, s in props.items() if s.get("maxItems") == 3 and s.get("minItems") == 3}


def _flat(topic: str, data: dict, vec_fields: set[str]) -> dict:
    d = {k: ([None, None, None] if v is None and k in vec_fields else v) for k, v in data.items()}
    out: dict = {}
    _flatten(d, (), out)
    return out


def export_csv(rec: RecordingReader, out_dir: Path, start=None, end=None, progress=True) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    counts = rec.message_counts()
    written = {}
    for topic in rec.topics:
        n_total = counts.get(topic, 0)
        if n_total == 0:
            continue
        vec = _vector_fields(topic)
        # pass 1: the union of columns, in order of first appearance
        columns: dict[tuple, None] = {}
        if topic == "/array/frame":  # fixed layout: the first frame has every column
            first = next(rec.iter(topic, start, end), None)
            if first is None:
                continue
            columns.update(dict.fromkeys(_flat(topic, first.data, vec)))
        else:
            for m in rec.iter(topic, start, end):
                columns.update(dict.fromkeys(_flat(topic, m.data, vec)))
        if not columns:
            continue
        cols = list(columns)
        path = out_dir / (topic.strip("/").replace("/", "_") + ".csv")
        n = 0
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow([_column(c) for c in cols])
            it = rec.iter(topic, start, end)
            if progress and n_total > 1000:
                it = tqdm(it, total=n_total, desc=topic, unit="msg", file=sys.stderr,
                          leave=False)
            for m in it:
                row = _flat(topic, m.data, vec)
                w.writerow([_cell(row.get(c)) for c in cols])
                n += 1
        written[topic] = {"file": str(path), "rows": n, "columns": len(cols)}
    meta = {"metadata": rec.metadata, "config": rec.config, "time_range_s": rec.time_range,
            "truncated": rec.truncated, "indexed": rec.indexed}
    (out_dir / "metadata.json").write_text(json.dumps(meta, indent=2, default=str))
    return written


def export_npz(path_in: Path, path_out: Path) -> dict:
    arrays = load_localization_input(path_in)
    path_out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path_out, **arrays)  # type: ignore[arg-type]  # numpy stub: **kwds
    return {k: list(v.shape) for k, v in arrays.items()}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rrma-export",
        description="Export an MCAP recording to CSV files (one per topic) and/or a contract-3 "
        "npz that rrma-localize re-localizes.",
    )
    p.add_argument("file", metavar="FILE", help="recording (.mcap)")
    p.add_argument("--csv", metavar="DIR", help="write one CSV per topic into DIR")
    p.add_argument("--npz", metavar="FILE", help="write the raw frames as contract-3 npz")
    p.add_argument("--start", type=float, metavar="S", help="CSV window start (s)")
    p.add_argument("--end", type=float, metavar="S", help="CSV window end (s)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    prog = "rrma-export"
    if not args.csv and not args.npz:
        print(f"{prog}: error: give --csv DIR and/or --npz FILE", file=sys.stderr)
        return 2
    if args.start is not None and args.end is not None and args.end <= args.start:
        print(f"{prog}: error: --end ({args.end} s) must be after --start ({args.start} s)",
              file=sys.stderr)
        return 2
    src = Path(args.file)
    try:
        with RecordingReader(src) as rec:
            summary = {"file": str(src), "time_range_s": list(rec.time_range),
                       "truncated": rec.truncated}
            if args.csv:
                summary["csv"] = export_csv(rec, Path(args.csv), args.start, args.end,
                                            progress=not args.quiet)
        if args.npz:
            summary["npz"] = {"file": args.npz, "arrays": export_npz(src, Path(args.npz))}
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{prog}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
