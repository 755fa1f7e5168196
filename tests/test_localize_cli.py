"""``rrma-localize`` contract 3: keys, shapes, null axis before enough history, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.cli.localize import load_input, main
from core.layout import grid_positions
from hardware.sim.array import ArrayErrors
from hardware.sim.recording_npz import RunSpec, simulate_run, write_npz


@pytest.fixture(scope="module")
def run_rrma():
    return simulate_run(RunSpec(mode="RRMA", duration_s=1.2, seed=21))


def _localize(tmp_path, path, capsys=None, extra=()):
    out = tmp_path / "out.json"
    rc = main([str(path), "--json", str(out), "--no-progress", *extra])
    assert rc == 0
    return json.loads(out.read_text())


def _pos_err(res, run):
    P = np.array([f["position"] for f in res["frames"]], dtype=float)
    return np.linalg.norm(P - run["true_positions"], axis=1)


def test_contract_keys_shapes_and_null_axis(tmp_path, run_rrma):
    path = tmp_path / "in.npz"
    write_npz(path, run_rrma)
    res = _localize(tmp_path, path)
    T = len(run_rrma["timestamps"])
    assert isinstance(res["per_frame_ms_median"], float)
    assert len(res["frames"]) == T
    for f in res["frames"]:
        assert {"t", "position", "moment_dir", "axis", "residual_rms_T", "ok"} <= set(f)
        assert len(f["position"]) == 3 and len(f["moment_dir"]) == 3
        assert f["axis"] is None or len(f["axis"]) == 3
        assert isinstance(f["ok"], bool)
    np.testing.assert_allclose([f["t"] for f in res["frames"]], run_rrma["timestamps"])
    assert res["frames"][0]["axis"] is None  # one frame: no history
    assert res["frames"][-1]["axis"] is not None
    assert all(f["ok"] for f in res["frames"])
    assert np.median(_pos_err(res, run_rrma)) < 1.5e-3
    u = np.array([f["moment_dir"] for f in res["frames"]])
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-9)
    # the axis is known by 1 s, correct, and ⟂ the moment
    late = [k for k, t in enumerate(run_rrma["timestamps"]) if t >= 1.0]
    for k in late:
        a = np.array(res["frames"][k]["axis"])
        assert np.degrees(np.arccos(np.clip(a @ run_rrma["true_axes"][k], -1, 1))) < 5.0
        assert abs(a @ u[k]) < 1e-9


def test_json_to_stdout_and_initial_position(tmp_path, capsys, run_rrma):
    path = tmp_path / "in.npz"
    write_npz(path, run_rrma, initial_position=True)
    assert main([str(path), "--json", "-", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"][0]["reinit"] is False  # started at the given position
    assert res["frames"][0]["ok"]


def test_without_background_estimates_the_uniform_field(tmp_path):
    # no per-sensor offsets (else a background capture is needed), Earth field present
    run = simulate_run(RunSpec(mode="CRMA", duration_s=0.6, seed=22,
                               errors=ArrayErrors(offset_max_T=0.0)))
    path = tmp_path / "nobg.npz"
    write_npz(path, run, background=False)
    res = _localize(tmp_path, path)
    assert np.median(_pos_err(res, run)) < 1.5e-3


def test_other_array_without_actuator_and_unknown_height(tmp_path):
    # a 6 × 7 array with 5 cm pitch, capsule 9 cm above it, no actuator
    g = grid_positions(6, 7, 0.05)
    spec = RunSpec(mode="DMA", duration_s=0.4, seed=23, sensor_positions=g,
                   start=(0.02, -0.01, 0.09), with_actuator=False,
                   errors=ArrayErrors.ideal(0.6e-6))
    run = simulate_run(spec)
    path = tmp_path / "other.npz"
    write_npz(path, run, actuator=False)
    res = _localize(tmp_path, path)
    assert len(res["frames"]) == len(run["timestamps"])
    assert np.median(_pos_err(res, run)) < 1e-3


def _write(tmp_path, **keys):
    p = tmp_path / "bad.npz"
    np.savez(p, **keys)
    return p


def _base(T=4, N=9):
    return {
        "sensor_positions": grid_positions(3, 3),
        "readings": np.zeros((T, N, 3)),
        "timestamps": np.arange(T) * 0.01,
    }


@pytest.mark.parametrize(
    "change, words",
    [
        ({"readings": None}, ["'readings'", "missing", "(T, N, 3)"]),
        ({"readings": np.zeros((4, 8, 3))}, ["'readings'", "(T, 9, 3)", "(4, 8, 3)"]),
        ({"timestamps": np.zeros(5)}, ["'timestamps'", "(4,)", "(5,)"]),
        ({"sensor_positions": np.zeros((9, 2))}, ["'sensor_positions'", "(N, 3)", "(9, 2)"]),
        ({"background": np.zeros((8, 3))}, ["'background'", "(9, 3)", "(8, 3)"]),
        ({"actuator_positions": np.zeros((4, 3))}, ["actuator_moments"]),
        ({"actuator_positions": np.zeros((4, 3)), "actuator_moments": np.zeros((3, 3))},
         ["'actuator_moments'", "(4, 3)", "(3, 3)"]),
        ({"initial_position": np.zeros(2)}, ["'initial_position'", "(3,)", "(2,)"]),
        ({"capsule_moment": np.float64(-1.0)}, ["'capsule_moment'", "> 0"]),
    ],
)
def test_missing_or_misshaped_keys_are_named(tmp_path, capsys, change, words):
    keys = _base()
    for k, v in change.items():
        if v is None:
            keys.pop(k)
        else:
            keys[k] = v
    rc = main([str(_write(tmp_path, **keys)), "--json", "-"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("rrma-localize: error:") and err.count("\n") == 1
    for w in words:
        assert w in err, (w, err)


def test_bad_flags_and_files(tmp_path, capsys):
    assert main([str(tmp_path / "missing.npz")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main([str(tmp_path / "x.csv")]) == 2
    assert "unsupported" in capsys.readouterr().err
    p = _write(tmp_path, **_base())
    assert main([str(p), "--noise-uT", "0"]) == 2
    assert "--noise-uT" in capsys.readouterr().err


def test_load_input_returns_float_arrays(tmp_path):
    d = load_input(_write(tmp_path, **_base()))
    assert d["readings"].dtype == float and d["background"] is None
    assert d["capsule_moment"] is None and d["initial_position"] is None


@pytest.mark.parametrize("damage", ["empty", "truncated", "flipped", "npy", "directory"])
def test_an_unreadable_npz_is_one_line_naming_the_file(tmp_path, capsys, damage):
    good = _write(tmp_path, **_base())
    data = good.read_bytes()
    bad = tmp_path / "in.npz"
    if damage == "empty":
        bad.write_bytes(b"")
    elif damage == "truncated":
        bad.write_bytes(data[: len(data) // 2])
    elif damage == "flipped":
        bad.write_bytes(data[:200] + bytes([data[200] ^ 0x08]) + data[201:])
    elif damage == "npy":
        np.save(tmp_path / "one.npy", np.zeros(3))
        (tmp_path / "one.npy").rename(bad)
    else:
        bad.mkdir()
    assert main([str(bad), "--json", "-"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"rrma-localize: error: {bad}: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    if damage == "empty":
        assert "empty file" in err


def test_numeric_flags_have_stated_ranges_and_the_output_is_checked_first(tmp_path, capsys):
    p = _write(tmp_path, **_base())
    for flag, value in (("--noise-uT", "1e300"), ("--noise-uT", "nan"),
                        ("--saturation-uT", "inf"), ("--saturation-uT", "10")):
        assert main([str(p), flag, value]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"rrma-localize: error: argument {flag}: ") and "µT" in err
        assert err.count("\n") == 1
    for out, words in (("/nonexistent/o.json", "does not exist"),
                       (str(tmp_path), "is a directory")):
        assert main([str(p), "--json", out]) == 2
        err = capsys.readouterr().err
        assert "--json" in err and words in err and err.count("\n") == 1
    assert main(["--help"]) == 0
    helptext = capsys.readouterr().out
    assert "[0.01, 100] µT" in helptext and "[100, 100000] µT" in helptext
