"""examples/: every script runs headless with fast arguments and prints what it promises."""

from __future__ import annotations

import importlib.util
import inspect
import re
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SCRIPTS = sorted(EXAMPLES.glob("[0-9][0-9]_*.py"))


def load(name: str):
    """Import an example (file names start with a digit, so by path)."""
    path = EXAMPLES / name
    spec = importlib.util.spec_from_file_location(f"example_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # typing.get_type_hints resolves names through it
    spec.loader.exec_module(mod)
    return mod


def number(pattern: str, text: str) -> list[float]:
    """The numbers captured by ``pattern`` in ``text`` (which must match)."""
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in output:\n{text}"
    return [float(g) for g in m.groups()]


_cli = load("_cli.py")


def test_there_are_four_or_five_numbered_examples_listed_in_the_readme():
    assert 4 <= len(SCRIPTS) <= 5
    readme = (EXAMPLES / "README.md").read_text()
    for path in SCRIPTS:
        assert f"]({path.name})" in readme, path.name


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.stem)
def test_each_example_has_a_header_and_flags_from_its_keyword_arguments(path):
    mod = load(path.name)
    doc = inspect.getdoc(mod)
    assert doc and "Run it:" in doc and "prints" in doc, "header: what, how to run, output"
    assert f"examples/{path.name}" in doc
    params = inspect.signature(mod.main).parameters
    assert params and all(p.default is not inspect.Parameter.empty for p in params.values())
    text = _cli.parser_for(mod.main).format_help()
    for name in params:
        flag = "--" + name.replace("_", "-")
        assert flag in text
        # each flag documented in main's Args: section (its help is more than the default)
        line = text[text.index(flag):].split("(default:")[0]
        assert len(line.split()) > 2, f"{flag} has no help text"


def test_force_model_prints_the_papers_operating_point(capsys, tmp_path):
    ex = load("01_force_model.py")
    res = ex.main(step_deg=1.0)
    out = capsys.readouterr().out
    fp = number(r"f_p \(along heading\)\s+([\d.]+)\s*…\s*([\d.]+) mN", out)
    fl = number(r"\|f_l\|\s+([\d.]+)\s*…\s*([\d.]+) mN", out)
    fr = number(r"\|f_r\|\s+([\d.]+)\s*…\s*([\d.]+) mN", out)
    # docs/analysis.md at α = 10°, β = 0, d = 15 cm: f_p 6.12–6.49, f_l 0–12.1, f_r 36.8–71.6
    assert fp == pytest.approx([6.12, 6.49], abs=0.006)
    assert fl == pytest.approx([0.0, 12.1], abs=0.006)
    assert fr == pytest.approx([36.82, 71.59], abs=0.006)
    assert np.allclose(np.array(res["f_p_N"]) * 1e3, fp, atol=0.006)
    # the force agrees with the numerical gradient of m_c·B (≈ 70 mN to 1e-9 relative)
    assert res["max_deviation_N"] < 1e-9
    assert "actuator at [26.0, 0.0, 147.7] mm" in out


def test_force_model_flags_scale_as_d_to_the_minus_4_and_plot(capsys, tmp_path):
    ex = load("01_force_model.py")
    near = _cli.run(ex.main, ["--d-m", "0.11", "--step-deg", "5",
                              "--plot", str(tmp_path / "f.png")])
    far = ex.main(d_m=0.15, step_deg=5.0)
    # same geometry, scaled: every force ∝ d⁻⁴ (dipole field ∝ d⁻³, its gradient one more)
    ratio = (0.15 / 0.11) ** 4
    for key in ("f_p_N", "f_r_N"):
        assert np.allclose(np.array(near[key]) / np.array(far[key]), ratio, rtol=1e-9)
    png = tmp_path / "f.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert f"wrote {png}" in capsys.readouterr().out


def test_localize_recording_prints_a_millimetre_median_error(capsys, tmp_path):
    ex = load("02_localize_recording.py")
    npz = tmp_path / "run.npz"
    res = ex.main(mode="RRMA", seconds=1.2, seed=3, out=npz)
    out = capsys.readouterr().out
    assert "recorded 120 frames of 80 sensors (RRMA, 1.2 s)" in out
    median, p95 = number(r"position error: median ([\d.]+) mm, 95th percentile ([\d.]+) mm", out)
    assert median == pytest.approx(res["median_error_mm"], abs=0.005)
    assert 0.05 < median < 1.5 and median <= p95 < 3.0  # sensor errors: not 0, not cm
    assert res["ok_fraction"] == 1.0 and "ok: 100 % of frames" in out
    # RRMA turns the moment, so the axis becomes known within the 1 s history, correctly
    axis = number(r"axis error: median ([\d.]+)°", out)[0]
    assert axis < 5.0 and 0 < res["axis_known_frames"] < 120
    # the file it wrote is a contract-3 input rrma-localize reads
    from core.cli.localize import load_input

    data = load_input(npz)
    assert data["readings"].shape == (120, 80, 3)


def test_localize_recording_under_dma_says_the_axis_is_unknown(capsys):
    ex = load("02_localize_recording.py")
    res = ex.main(mode="DMA", seconds=0.4)
    out = capsys.readouterr().out
    assert res["median_axis_error_deg"] is None and "axis: not known" in out
    assert res["median_error_mm"] < 1.5


def test_closed_loop_moves_the_capsule_along_the_phantom(capsys):
    ex = load("03_closed_loop_sim.py")
    res = ex.main(tube="phantom", mode="RRMA", seconds=8.0, seed=0)
    out = capsys.readouterr().out
    assert res["states"][:2] == ["acquiring", "propelling"]
    assert re.search(r"^\s+[\d.]+ s  PROPELLING$", out, flags=re.MULTILINE)
    true_mm = number(r"true progress: ([\d.]+) mm", out)[0]
    est_mm = number(r"travelled \(controller's estimate\): ([\d.]+) mm", out)[0]
    # acquisition takes ~4 s; then the capsule moves along the phantom (μ 0.03 + the
    # mucus film: several mm/s, ≈ 36 mm in the remaining 4 s at seed 0)
    assert true_mm > 25.0 and res["speed_mm_s"] > 2.0
    # the controller's own odometry (2 mm steps of the filtered estimate) matches the truth
    assert est_mm == pytest.approx(true_mm, rel=0.2, abs=4.0)
    assert res["sim_seconds"] == pytest.approx(8.0, abs=0.02)


def test_custom_world_prints_what_changed_and_the_closer_magnet_wins(capsys):
    ex = load("04_custom_world.py")
    res = ex.main(mode="RRMA", seconds=3.0)
    out = capsys.readouterr().out
    assert "changed: distance_m 0.15 → 0.11" in out
    assert res["changed"] == {"distance_m": (0.15, 0.11)}
    assert re.search(r"tube 's-bend': 9 points, \d+ mm long, lumen Ø 32.1 mm", out)
    nominal, custom = res["nominal"], res["custom"]
    # the loose lumen loads the capsule the same in both (the tissue's: drape + weight,
    # a tenth of a newton, nothing stretched)
    p = ex.WorldParams()
    weight = p.capsule_mass_kg * p.gravity_m_s2
    assert nominal["rest_load_N"] == custom["rest_load_N"] == pytest.approx(
        2 * p.drape_weight_N(0.01605) + weight)
    assert 0.05 < nominal["rest_load_N"] < 0.2
    # 3.5× the drive at 11 cm: the capsule gets further
    assert custom["travelled_m"] > 3 * nominal["travelled_m"] > 0
    load_n, friction_n, travelled_mm = number(
        r"(?m)^custom\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)", out)
    assert travelled_mm == pytest.approx(custom["travelled_m"] * 1e3, abs=0.05)
    assert friction_n == pytest.approx(0.03 * load_n, abs=0.001)


def test_custom_world_a_stricture_loads_the_wall_as_a_hoop(capsys):
    ex = load("04_custom_world.py")
    res = ex.main(mode="DMA", seconds=0.5, radius_mm=7.0)
    p = ex.WorldParams()
    assert res["nominal"]["rest_load_N"] > p.distension_load_N(0.007) > 1.0  # newtons
    assert "lumen Ø 14 mm" in capsys.readouterr().out


def test_custom_world_flags_change_friction(capsys):
    ex = load("04_custom_world.py")
    res = _cli.run(ex.main, ["--mu", "0.003", "--d-m", "0.15", "--seconds", "2"])
    assert res["changed"] == {"mu": (0.03, 0.003)}
    assert res["custom"]["friction_N"] == pytest.approx(0.1 * res["nominal"]["friction_N"])
    # less friction: less of the rotation is taken up by twisting the wall
    assert res["custom"]["peak_twist_rad"] < res["nominal"]["peak_twist_rad"]
    assert "changed: mu 0.03 → 0.003" in capsys.readouterr().out


def test_rmd_motor_reaches_the_target_over_the_virtual_bus(capsys):
    ex = load("05_rmd_motor_over_can.py")
    res = ex.main(target_deg=180.0, speed_dps=1500.0, channel=f"test-{uuid.uuid4().hex}")
    out = capsys.readouterr().out
    assert res["start_deg"] == 0.0 and res["final_deg"] == pytest.approx(180.0, abs=0.01)
    assert 0.0 < res["midway_deg"] <= 180.0  # read while turning (wall clock)
    assert "status: 30 °C, iq 0, 0 °/s, encoder 0, errors none" in out
    assert "180.00° once settled (target 180°)" in out
    # the protocol probe at connect (protocol "auto"), status (0x9C + 0x9A), angle,
    # position, angle, angle, stop: one reply each
    assert res["frames_answered"] == 8 and "answered 8 frames" in out


def test_a_script_runs_from_the_command_line():
    r = subprocess.run([sys.executable, str(EXAMPLES / "01_force_model.py"), "--step-deg", "10"],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert "f_p (along heading)" in r.stdout
    bad = subprocess.run([sys.executable, str(EXAMPLES / "01_force_model.py"), "--d-m", "x"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 2 and "--d-m" in bad.stderr
