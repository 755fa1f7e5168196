"""``core.cli.args.emit_report``: the one writer of every benchmark's report (text, and
JSON to ``--json PATH`` or ``-``)."""

from __future__ import annotations

import json
import math

import pytest

from core.cli.args import emit_report

OUT = {"speed_mm_s": 2.5, "runs": [{"ok": True}]}


def test_json_to_stdout_text_to_stderr(capsys):
    emit_report("a table\nof two lines", OUT, "-")
    out, err = capsys.readouterr()
    assert json.loads(out) == OUT and out.endswith("}\n")
    assert err == "a table\nof two lines\n"


def test_json_to_a_file_text_to_stdout(capsys, tmp_path):
    path = tmp_path / "r.json"
    emit_report("a table", OUT, str(path))
    assert json.loads(path.read_text()) == OUT
    assert capsys.readouterr() == ("a table\n", "")


def test_no_dest_prints_the_text_only_and_empty_text_prints_nothing(capsys, tmp_path):
    emit_report("a table", {"not": object()}, None)  # never serialized
    assert capsys.readouterr() == ("a table\n", "")
    emit_report("", OUT, "-")
    out, err = capsys.readouterr()
    assert json.loads(out) == OUT and err == ""


def test_default_and_allow_nan(capsys, tmp_path):
    emit_report("", {"s": {1}, "t": (1, 2)}, "-", default=str)  # json cannot write a set
    assert json.loads(capsys.readouterr().out) == {"s": "{1}", "t": [1, 2]}
    path = tmp_path / "nan.json"
    with pytest.raises(ValueError):
        emit_report("a table", {"v": math.nan}, str(path), allow_nan=False)
    assert not path.exists() and capsys.readouterr() == ("", "")  # nothing half-written
