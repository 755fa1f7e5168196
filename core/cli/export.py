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

A damaged recording is exported as far as it can be read, with one warning line on
stderr saying what was lost (``--strict``: an error instead, before anything is
written); a file that cannot be read at all is a one-line error (status 2). Outputs are
checked before any work: the folder they go into must exist.

Argument types come from :mod:`core.cli.args`; :func:`parse_args` and
:func:`report_damage` at the end are shared with ``rrma-localize``.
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

from core.cli.args import OneLineParser, bounded, output_dir, output_file
from core.recording import (
    SCHEMAS,
    ReadReport,
    RecordingError,
    RecordingReader,
    read_localization_input,
)

PROG = "rrma-export"
#: --start / --end (s, recording clock): log times are unsigned 64-bit ns, so every
#: recorded time lies in [0, 1e10] s (Unix-epoch clocks included)
TIME_S = bounded(0, 1e10, "s")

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
    """One CSV per topic (rows in the window start ≤ t < end, s) and metadata.json in
    ``out_dir`` (created if missing); topic → {file, rows, columns}."""
    out_dir.mkdir(parents=True, exist_ok=True)
    counts = rec.message_counts()
    written = {}
    for topic in rec.topics:
        n_total = counts.get(topic, 0)
        if n_total == 0:
            continue
        vec = _vector_fields(topic)
        cols = _columns(rec, topic, vec, start, end)
        if not cols:
            continue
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
            "truncated": rec.truncated, "indexed": rec.indexed,
            "unreadable": rec.unreadable, "problems": [str(p) for p in rec.problems]}
    (out_dir / "metadata.json").write_text(json.dumps(meta, indent=2, default=str))
    return written


def _columns(rec: RecordingReader, topic: str, vec: set[str], start, end) -> list[tuple]:
    """The union of a topic's columns, in order of first appearance (pass 1)."""
    columns: dict[tuple, None] = {}
    if topic == "/array/frame":  # fixed layout: the first frame has every column
        first = next(rec.iter(topic, start, end), None)
        if first is not None:
            columns.update(dict.fromkeys(_flat(topic, first.data, vec)))
    else:
        for m in rec.iter(topic, start, end):
            columns.update(dict.fromkeys(_flat(topic, m.data, vec)))
    return list(columns)


def export_npz(path_in: Path, path_out: Path, strict: bool = False) -> tuple[dict, ReadReport]:
    """The contract-3 arrays of a recording into ``path_out`` (its folder must exist);
    (key → shape, what the read lost). ``strict``: a lossy read raises RecordingError
    before anything is written."""
    arrays, report = read_localization_input(path_in)
    if strict:
        report_damage(PROG, report, strict=True)
    with open(path_out, "wb") as f:  # exactly this name (savez would append .npz)
        np.savez_compressed(f, **arrays)  # type: ignore[arg-type]  # numpy stub: **kwds
    return {k: list(v.shape) for k, v in arrays.items()}, report


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description="Export an MCAP recording to CSV files (one per topic) and/or a contract-3 "
        "npz that rrma-localize re-localizes.",
    )
    p.add_argument("file", metavar="FILE", help="recording (.mcap)")
    p.add_argument("--csv", metavar="DIR", type=output_dir(),
                   help="write one CSV per topic into DIR (created if missing)")
    p.add_argument("--npz", metavar="FILE", type=output_file(),
                   help="write the raw frames as contract-3 npz (FILE ends in .npz; its "
                   "directory must exist)")
    p.add_argument("--start", type=TIME_S, metavar="S",
                   help=f"CSV window start (s, recording clock), in {TIME_S}")
    p.add_argument("--end", type=TIME_S, metavar="S",
                   help=f"CSV window end (s, recording clock), in {TIME_S}, after --start")
    p.add_argument("--strict", action="store_true",
                   help="a damaged or cut recording is an error (default: export what can be "
                   "read and say on stderr what was lost)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    return p


def _check_arguments(args) -> None:
    """What the argument types cannot check alone (ValueError naming the flag)."""
    if not args.csv and not args.npz:
        raise ValueError("give --csv DIR and/or --npz FILE")
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise ValueError(f"--end ({args.end} s) must be after --start ({args.start} s)")
    if args.npz and Path(args.npz).suffix.lower() != ".npz":
        raise ValueError(f"argument --npz: {args.npz!r} must end in .npz (rrma-localize "
                         "reads an input by its suffix)")


def _export_csv(args, src: Path) -> tuple[dict, ReadReport]:
    with RecordingReader(src) as rec:
        if args.strict:  # read it all first: fail before writing anything
            report_damage(PROG, rec.report(rec.check().get("/array/frame", 0)), strict=True)
        written = export_csv(rec, Path(args.csv), args.start, args.end, progress=not args.quiet)
        report = rec.report(written.get("/array/frame", {}).get("rows", 0))
        if not written and report.lossy:
            raise RecordingError(src, f"nothing could be read ({report.summary()})")
        return {"file": str(src), "time_range_s": list(rec.time_range),
                "truncated": rec.truncated, "csv": written,
                "unreadable": rec.unreadable}, report


def _export(args) -> dict:
    src = Path(args.file)
    summary: dict = {"file": str(src)}
    reports = []
    if args.csv:
        part, report = _export_csv(args, src)
        summary.update(part)
        reports.append(report)
    if args.npz:
        arrays, report = export_npz(src, Path(args.npz), strict=args.strict)
        summary["npz"] = {"file": args.npz, "arrays": arrays}
        reports.append(report)
    for report in {r.text(): r for r in reports}.values():  # the same loss once
        report_damage(PROG, report, strict=False)
    return summary


def main(argv: list[str] | None = None) -> int:
    args = parse_args(_parser(), argv)
    if isinstance(args, int):
        return args
    try:
        _check_arguments(args)
        summary = _export(args)
    except ValueError as e:  # RecordingError, bad arguments
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{PROG}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(json.dumps(summary, indent=2))
    return 0


# --------------------------------------------------------------------------
# Shared with rrma-localize (argument types: core.cli.args)
# --------------------------------------------------------------------------


def parse_args(parser: argparse.ArgumentParser,
               argv: list[str] | None) -> argparse.Namespace | int:
    """The parsed arguments, or the exit status (bad arguments: 2, already printed on one
    line by :class:`~core.cli.args.OneLineParser`; ``--help``: 0)."""
    try:
        return parser.parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 2


def report_damage(prog: str, report: ReadReport | None, strict: bool,
                  noun: str = "frames") -> None:
    """A lossy read: one warning line on stderr, or (``strict``) a RecordingError."""
    if report is None or not report.lossy:
        return
    if strict:
        raise RecordingError(report.path, f"{report.summary(noun)} (--strict)")
    print(f"{prog}: warning: {report.text(noun)}", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
