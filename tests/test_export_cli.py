"""rrma-export: CSV and contract-3 npz round trips; rrma-localize on the exported npz."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from helpers_recording import make_recorded_snapshot, record_session

from core.cli import export
from core.layout import grid_positions
from core.recording import Recorder, RecordingReader


def _read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def test_csv_round_trip_with_units(tmp_path):
    src = tmp_path / "s.mcap"
    frames, snaps = record_session(src, n=25)
    out = tmp_path / "csv"
    assert export.main([str(src), "--csv", str(out), "--quiet"]) == 0
    names = sorted(p.name for p in out.glob("*.csv"))
    assert "array_frame.csv" in names and "localization.csv" in names
    assert "controller_state.csv" in names and "operator.csv" in names

    header, rows = _read_csv(out / "array_frame.csv")
    assert len(rows) == len(frames)
    assert header[:2] == ["seq (1)", "t (s)"]
    col = header.index("readings_T[12].z (T)")
    vcol = header.index("valid[0] (bool)")
    for f, row in zip(frames, rows, strict=True):
        assert float(row[col]) == f.readings[12, 2]  # repr() round-trips float64
        assert int(row[vcol]) == int(f.valid[0])
    assert len(header) == 2 + 80 * 3 + 80 + 6  # seq, t, readings, valid, actuator p and m

    header, rows = _read_csv(out / "localization.csv")
    assert "position.x (m)" in header and "residual_rms_T (T)" in header
    px = header.index("position.x (m)")
    present = header.index("present (bool)")
    for s, row in zip(snaps, rows, strict=True):
        assert int(row[present]) == (s.estimate is not None)
        if s.estimate is None:
            assert row[px] == ""
        else:
            assert float(row[px]) == s.estimate.position[0]

    header, rows = _read_csv(out / "controller_state.csv")
    assert "params.alpha (rad)" in header and "forces.f_p.x (N)" in header
    assert "travelled_m (m)" in header and "speed_m_s (m/s)" in header
    a = header.index("params.alpha (rad)")
    assert [float(r[a]) for r in rows] == [s.params.alpha for s in snaps]

    meta = json.loads((out / "metadata.json").read_text())
    assert meta["config"]["world"]["tube"] == "colon155"
    assert meta["metadata"]["rrma.session"]["format"] == "rrma-recording/2"


def test_csv_window(tmp_path):
    src = tmp_path / "s.mcap"
    record_session(src, n=40)
    out = tmp_path / "w"
    assert export.main([str(src), "--csv", str(out), "--start", "0.1", "--end", "0.2",
                        "--quiet"]) == 0
    _, rows = _read_csv(out / "array_frame.csv")
    assert [int(r[0]) for r in rows] == list(range(10, 20))


def test_npz_has_contract_3_keys(tmp_path):
    src = tmp_path / "s.mcap"
    frames, _ = record_session(src, n=30)
    npz = tmp_path / "out.npz"
    assert export.main([str(src), "--npz", str(npz), "--quiet"]) == 0
    d = np.load(npz)
    assert d["sensor_positions"].shape == (80, 3)
    assert np.array_equal(d["sensor_positions"], grid_positions())
    assert d["readings"].shape == (30, 80, 3) and d["timestamps"].shape == (30,)
    assert np.array_equal(d["readings"], np.stack([f.readings for f in frames]))
    assert d["background"].shape == (80, 3)
    assert d["actuator_positions"].shape == (30, 3) and d["actuator_moments"].shape == (30, 3)
    assert float(d["capsule_moment"]) == 0.93


def test_errors_exit_nonzero_with_one_line(tmp_path, capsys):
    src = tmp_path / "s.mcap"
    record_session(src, n=5)
    assert export.main([str(src)]) == 2
    assert "--csv" in capsys.readouterr().err
    assert export.main([str(tmp_path / "missing.mcap"), "--npz", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.mcap" in err and len(err.splitlines()) == 1
    assert export.main([str(src), "--csv", str(tmp_path / "o"), "--start", "1",
                        "--end", "0.5"]) == 2
    assert "--end" in capsys.readouterr().err
    # a recording without frames cannot become a localization input
    empty = tmp_path / "e.mcap"
    with Recorder(empty) as rec:
        rec.write_snapshot(make_recorded_snapshot(0))
    assert export.main([str(empty), "--npz", str(tmp_path / "e.npz")]) == 2
    assert "/array/frame" in capsys.readouterr().err


def test_rrma_localize_reads_the_exported_npz_and_the_mcap(tmp_path):
    localize = pytest.importorskip("core.cli.localize")
    from core.magnetics import dipole_field
    from core.types import MagFrame

    # a static capsule 10 cm above the array: the offline fit must find it
    pos = grid_positions()
    p_c = np.array([0.03, -0.02, 0.10])
    m_c = 0.93 * np.array([0.0, 1.0, 0.0])
    field = dipole_field(pos, p_c, m_c)
    src = tmp_path / "static.mcap"
    with Recorder(src) as rec:
        rec.write_layout(pos, capsule_moment=0.93)
        for k in range(5):
            rec.write_frame(MagFrame(seq=k, t=0.01 * k, readings=field, valid=np.ones(80, bool)))
    npz = tmp_path / "static.npz"
    assert export.main([str(src), "--npz", str(npz), "--quiet"]) == 0
    for inp in (npz, src):
        out = tmp_path / f"{inp.suffix[1:]}.json"
        assert localize.main([str(inp), "--json", str(out)]) == 0
        res = json.loads(out.read_text())
        assert len(res["frames"]) == 5
        last = res["frames"][-1]
        assert np.linalg.norm(np.asarray(last["position"]) - p_c) < 1e-3
    with RecordingReader(src) as rd:
        assert rd.time_range == (0.0, 0.04)


def test_outputs_and_numbers_are_checked_before_any_work(tmp_path, capsys):
    src = tmp_path / "s.mcap"
    record_session(src, n=5)
    (tmp_path / "a-file").write_text("x")
    cases = [
        (["--npz", "/nonexistent/x.npz"], ["--npz", "/nonexistent", "does not exist"]),
        (["--npz", str(tmp_path)], ["--npz", "is a directory"]),
        (["--npz", str(tmp_path / "x.np")], ["--npz", "must end in .npz"]),
        (["--csv", str(tmp_path / "a-file")], ["--csv", "not a directory"]),
        (["--csv", str(tmp_path / "o"), "--start", "nan"], ["--start", "[0, 10000000000] s"]),
        (["--csv", str(tmp_path / "o"), "--end", "1e11"], ["--end", "outside"]),
        (["--csv", str(tmp_path / "o"), "--start", "-1"], ["--start", "outside"]),
    ]
    for extra, words in cases:
        assert export.main([str(src), *extra, "--quiet"]) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith("rrma-export: error: ") and err.count("\n") == 1, err
        for w in words:
            assert w in err, (w, err)
    assert not Path("/nonexistent").exists() and not (tmp_path / "o").exists()
    assert export.main(["--help"]) == 0
    assert "[0, 10000000000] s" in capsys.readouterr().out


def test_a_damaged_recording_is_exported_as_far_as_it_can_be_read(tmp_path, capsys):
    src = tmp_path / "s.mcap"
    with Recorder(src) as rec:
        for k in range(30):
            rec.write_snapshot(make_recorded_snapshot(k))
            if k % 10 == 9 and k < 29:  # closing flushes the last (with the end's log line)
                rec.flush()
    with RecordingReader(src) as rd:
        bad = sorted(rd._chunks, key=lambda c: c.offset)[1]
    data = bytearray(src.read_bytes())
    data[bad.offset + bad.length // 2] ^= 1
    src.write_bytes(bytes(data))
    strict = tmp_path / "strict"
    assert export.main([str(src), "--csv", str(strict), "--strict", "--quiet"]) == 2
    assert "(--strict)" in capsys.readouterr().err and not strict.exists()  # before writing
    out = tmp_path / "csv"
    assert export.main([str(src), "--csv", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.startswith(f"rrma-export: warning: {src}: ") and err.count("\n") == 1
    assert "of other topics unreadable" in err and "chunk 2/3" in err
    _, rows = _read_csv(out / "controller_state.csv")
    assert [int(r[1]) for r in rows] == [*range(10), *range(20, 30)]  # tick column, a gap
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["unreadable"]["/controller/state"] == 10 and meta["problems"]
