"""rrma-analyze (core.cli.analyze, core.analysis): DESIGN.md contracts 1 and 2.

The JSON is checked against independent computations (magnetics directly, the
geometry from the echoed actuator position) and the paper's statements: f_l = 0 at
0°/180° for β = 0, CRMA twists one way (net twist 1), RRMA cancels (net twist 0).
Bad input exits non-zero with one line naming the flag and the allowed range.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from core import actuation, analysis, magnetics
from core.cli import analyze

M_A = magnetics.ACTUATOR_N42_SPHERE_50MM.moment
M_C = magnetics.CAPSULE_N38SH_RING.moment


def _run(argv, capsys) -> tuple[int, str, str]:
    try:
        rc = analyze.main(argv)
    except SystemExit as e:  # argparse errors and --help
        rc = e.code if isinstance(e.code, int) else 1
    out, err = capsys.readouterr()
    return rc, out, err


def _json(argv, capsys) -> dict:
    rc, out, err = _run(argv + ["--json", "-"], capsys)
    assert rc == 0, err
    return json.loads(out)  # stdout holds the JSON and nothing else


@pytest.fixture(scope="module")
def volvulus_default():
    res = analysis.volvulus_analysis()
    return json.loads(json.dumps(res.to_dict()))


# --------------------------------------------------------------------------
# forces (contract 1)
# --------------------------------------------------------------------------


def test_forces_default_contract(capsys):
    d = _json(["forces"], capsys)
    for key in ("theta_ax_deg", "f", "f_p", "f_l", "f_r", "actuator_position", "actuator_axis"):
        assert key in d
    theta = np.array(d["theta_ax_deg"])
    assert theta[0] == 0.0 and theta[-1] == 360.0
    assert np.allclose(np.diff(theta), 1.0)
    f, fp, fl, fr = (np.array(d[k]) for k in ("f", "f_p", "f_l", "f_r"))
    assert f.shape == fp.shape == fl.shape == fr.shape == (theta.size, 3)
    assert np.allclose(fp + fl + fr, f, rtol=0, atol=1e-15)

    # geometry from the echoed actuator position, defaults α = 10°, β = 0, d = 0.15 m
    p_a = np.array(d["actuator_position"])
    assert np.linalg.norm(p_a) == pytest.approx(0.15)
    heading = np.array([1.0, 0.0, 0.0])
    r = -p_a  # capsule at the origin
    assert math.degrees(math.asin(-(r @ heading) / 0.15)) == pytest.approx(10.0)
    axis = np.array(d["actuator_axis"])
    rh = r / np.linalg.norm(r)
    expect = (3 * np.outer(rh, rh) - np.eye(3)) @ heading
    assert np.allclose(axis, expect / np.linalg.norm(expect))

    # components along the named directions
    n = np.cross(r, heading)
    n /= np.linalg.norm(n)
    scale = np.max(np.linalg.norm(f, axis=1))
    assert np.max(np.linalg.norm(np.cross(fp, heading), axis=1)) < 1e-12 * scale
    assert np.max(np.linalg.norm(np.cross(fl, n), axis=1)) < 1e-12 * scale
    assert np.max(np.abs(fr @ heading)) < 1e-12 * scale and np.max(np.abs(fr @ n)) < 1e-12 * scale


@pytest.mark.parametrize(
    ("alpha", "beta", "dist", "heading"),
    [
        ("10", "0", "0.15", "1,0,0"),
        ("-25", "30", "0.12", "0.2,-1,0.3"),
        ("60", "-120", "0.3", "0,0,1"),
    ],
)
def test_forces_match_an_independent_computation(capsys, alpha, beta, dist, heading):
    d = _json(["forces", "--alpha", alpha, "--beta", beta, "--d", dist, "--heading", heading,
               "--step", "7.5"], capsys)
    w = np.array([float(x) for x in heading.split(",")])
    w /= np.linalg.norm(w)
    p_a = np.array(d["actuator_position"])
    axis = np.array(d["actuator_axis"])
    theta = np.radians(d["theta_ax_deg"])
    assert np.allclose(np.diff(theta), math.radians(7.5))
    tz, ty = actuation.direction_angles(axis, "axis")
    m_a = M_A * actuation.actuator_moment_dir(theta, tz, ty)
    b = magnetics.dipole_field(np.zeros(3), p_a, m_a)
    # the field at the capsule turns about the heading (eq. 3)
    assert np.max(np.abs(b @ w) / np.linalg.norm(b, axis=1)) < 1e-10
    m_c = M_C * b / np.linalg.norm(b, axis=1, keepdims=True)  # b ⊥ ω_c: eq. 6 is b̂
    f = magnetics.dipole_force(p_a, m_a, np.zeros(3), m_c)
    assert np.allclose(np.array(d["f"]), f, rtol=1e-10, atol=1e-15)
    assert np.allclose(np.array(d["f_p"]), (f @ w)[:, None] * w, rtol=1e-10, atol=1e-15)


def test_forces_heading_is_normalized_and_moments_scale(capsys):
    a = _json(["forces", "--heading", "3,0,0"], capsys)
    b = _json(["forces", "--heading", "1,0,0", "--m-capsule", str(2 * M_C)], capsys)
    assert np.allclose(2 * np.array(a["f"]), np.array(b["f"]), rtol=1e-12, atol=0)
    c = _json(["forces", "--heading", "-1,0,0"], capsys)  # negative numbers parse as values
    assert np.allclose(c["heading"], [-1.0, 0.0, 0.0])


def test_forces_huge_heading_components_do_not_overflow(capsys):
    a = _json(["forces", "--heading", "1e308,1e308,0"], capsys)
    assert np.allclose(a["heading"], [2**-0.5, 2**-0.5, 0.0])


def test_forces_accepts_the_range_edges(capsys):
    for d in ("0.04", "0.5"):
        assert np.linalg.norm(_json(["forces", "--d", d, "--step", "10"], capsys)
                              ["actuator_position"]) == pytest.approx(float(d))
    assert len(_json(["forces", "--step", "0.01"], capsys)["theta_ax_deg"]) == 36001


def test_forces_paper_symmetries(capsys):
    """β = 0: f_l vanishes at θ_ax = 0° and 180°; f_p is nearly constant (< 10 % spread)."""
    d = _json(["forces", "--alpha", "10", "--beta", "0"], capsys)
    theta = np.array(d["theta_ax_deg"])
    fl = np.linalg.norm(np.array(d["f_l"]), axis=1)
    fp = np.linalg.norm(np.array(d["f_p"]), axis=1)
    f = np.linalg.norm(np.array(d["f"]), axis=1)
    for t in (0.0, 180.0, 360.0):
        assert fl[np.flatnonzero(theta == t)[0]] < 1e-12 * f.max()
    assert (fp.max() - fp.min()) / fp.mean() < 0.10
    assert fl.max() > 0.1 * f.max()


# --------------------------------------------------------------------------
# volvulus (contract 2)
# --------------------------------------------------------------------------


def test_volvulus_cli_contract(capsys):
    d = _json(["volvulus", "--theta-ar", "10,30,50,70,90", "--d", "0.15"], capsys)
    assert set(d["rrma"]) == {"10", "30", "50", "70", "90"}
    for series in [d["crma"], *d["rrma"].values()]:
        for key in ("theta_ax_deg", "normal_N", "friction_N", "normal_max_N", "normal_mean_N",
                    "net_twist"):
            assert key in series
        n = np.array(series["normal_N"])
        fr = np.array(series["friction_N"])
        assert len(series["theta_ax_deg"]) == n.size == fr.size
        assert np.all(n >= 0)
        assert series["normal_max_N"] == pytest.approx(n.max())
        assert series["normal_mean_N"] == pytest.approx(n.mean())
        assert series["net_twist"] == pytest.approx(fr.sum() / np.abs(fr).sum(), abs=1e-12)
        assert np.all(np.abs(fr) <= d["mu"] * n * (1 + 1e-12))
    crma_theta = np.array(d["crma"]["theta_ax_deg"])
    assert crma_theta[0] == 0.0 and crma_theta[-1] == 360.0 and np.all(np.diff(crma_theta) > 0)


@pytest.mark.parametrize("theta_ar", ["10", "30", "50", "70", "90"])
def test_rrma_cycle_in_time_order(volvulus_default, theta_ar):
    t = np.array(volvulus_default["rrma"][theta_ar]["theta_ax_deg"])
    a = float(theta_ar)
    i_hi, i_lo = int(np.argmax(t)), int(np.argmin(t))
    assert t[0] == 180.0 and t[-1] == 180.0
    assert t[i_hi] == pytest.approx(180 + a) and t[i_lo] == pytest.approx(180 - a)
    assert 0 < i_hi < i_lo < t.size - 1
    steps = np.diff(t)
    assert np.all(steps[:i_hi] > 0) and np.all(steps[i_hi:i_lo] < 0) and np.all(steps[i_lo:] > 0)
    assert np.max(np.abs(steps)) <= 1.0 + 1e-9


def test_crma_twists_one_way_and_rrma_cancels(volvulus_default):
    crma = volvulus_default["crma"]
    assert crma["net_twist"] == pytest.approx(1.0)
    assert np.all(np.array(crma["friction_N"]) >= 0)
    assert np.sum(crma["friction_N"]) > 0
    for key, c in volvulus_default["rrma"].items():
        fr = np.array(c["friction_N"])
        assert abs(c["net_twist"]) < 1e-9, key
        assert fr.max() > 0 and fr.min() < 0  # both senses occur within the cycle


def test_friction_sign_follows_the_spin_not_the_actuator_angle():
    """The spin is read from the capsule moment, so a reversed heading (tube axis) flips
    the raw rotation sense but the CRMA sense still counts as +."""
    a = analysis.volvulus_analysis(theta_ar=[math.radians(50)], heading=(1.0, 0.0, 0.0))
    b = analysis.volvulus_analysis(theta_ar=[math.radians(50)], heading=(-1.0, 0.0, 0.0))
    assert a.crma.net_twist == pytest.approx(1.0) and b.crma.net_twist == pytest.approx(1.0)
    assert np.allclose(a.rrma["50"].friction, b.rrma["50"].friction, atol=1e-15)


def test_volvulus_normal_force_is_the_lateral_force_of_forces(capsys, volvulus_default):
    """normal_N (volvulus, α = β = 0) equals |f_l| from `forces --alpha 0 --beta 0`."""
    f = _json(["forces", "--alpha", "0", "--beta", "0"], capsys)
    fl = np.linalg.norm(np.array(f["f_l"]), axis=1)
    assert np.allclose(volvulus_default["crma"]["normal_N"], fl, rtol=1e-10, atol=1e-16)
    # and in the paper's Sec. III-B geometry the force has no propulsive part
    assert np.max(np.linalg.norm(np.array(f["f_p"]), axis=1)) < 1e-12 * fl.max()


def test_friction_scales_with_mu(capsys):
    a = _json(["volvulus", "--theta-ar", "30", "--mu", "0.05"], capsys)
    b = _json(["volvulus", "--theta-ar", "30", "--mu", "0.2"], capsys)
    assert a["mu"] == 0.05 and b["mu"] == 0.2
    assert np.allclose(4 * np.array(a["rrma"]["30"]["friction_N"]),
                       b["rrma"]["30"]["friction_N"], rtol=1e-12, atol=0)
    assert a["rrma"]["30"]["normal_N"] == b["rrma"]["30"]["normal_N"]


def test_theta_ar_keys_follow_the_input(capsys):
    d = _json(["volvulus", "--theta-ar", "22.5,10.0,90", "--modes", "rrma"], capsys)
    assert list(d["rrma"]) == ["22.5", "10", "90"]
    assert "crma" not in d
    t = np.array(d["rrma"]["22.5"]["theta_ax_deg"])
    assert t.max() == pytest.approx(202.5) and t.min() == pytest.approx(157.5)


def test_normal_vs_theta_ar_curve(volvulus_default):
    c = volvulus_default["normal_vs_theta_ar"]
    t = np.array(c["theta_ar_deg"])
    nmax, nmean = np.array(c["normal_max_N"]), np.array(c["normal_mean_N"])
    assert t[0] == 0.0 and t[-1] == 90.0 and np.allclose(np.diff(t), 1.0)
    assert nmax[0] < 1e-12 * nmax.max()  # no reciprocation, θ_ax = 180°: no lateral force
    assert np.all(np.diff(nmax) >= -1e-15)  # a wider range can only reach larger forces
    assert np.all(nmean <= nmax + 1e-18)
    for key in ("10", "30", "50", "70", "90"):
        i = int(np.flatnonzero(t == float(key))[0])
        assert nmax[i] == pytest.approx(volvulus_default["rrma"][key]["normal_max_N"])
        assert nmean[i] == pytest.approx(volvulus_default["rrma"][key]["normal_mean_N"])
    # the max over a 90° half-range equals the CRMA maximum (the force has period 180°)
    assert nmax[-1] == pytest.approx(volvulus_default["crma"]["normal_max_N"], rel=1e-9)


# --------------------------------------------------------------------------
# outputs: CSV, plot, stdout discipline
# --------------------------------------------------------------------------


def test_csv_and_plot_outputs(tmp_path, capsys):
    fcsv, fpng = tmp_path / "forces.csv", tmp_path / "forces.png"
    rc, out, err = _run(["forces", "--step", "10", "--csv", str(fcsv), "--plot", str(fpng),
                         "--json", "-"], capsys)
    assert rc == 0
    json.loads(out)  # info messages went to stderr
    with open(fcsv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 37 * 4
    assert {r["component"] for r in rows} == {"f", "f_p", "f_l", "f_r"}
    r0 = rows[0]
    assert float(r0["norm_N"]) == pytest.approx(
        math.sqrt(sum(float(r0[k]) ** 2 for k in ("x_N", "y_N", "z_N"))))
    assert fpng.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    vcsv, vpng = tmp_path / "volv.csv", tmp_path / "volv.png"
    rc, out, err = _run(["volvulus", "--theta-ar", "30,90", "--step", "5", "--csv", str(vcsv),
                         "--plot", str(vpng)], capsys)
    assert rc == 0
    with open(vcsv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {(r["mode"], r["theta_ar_deg"]) for r in rows} == {("crma", ""), ("rrma", "30"),
                                                              ("rrma", "90")}
    with open(tmp_path / "volv_vs_theta_ar.csv", newline="") as fh:
        curve = list(csv.DictReader(fh))
    assert float(curve[-1]["theta_ar_deg"]) == 90.0
    assert vpng.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_json_to_file(tmp_path, capsys):
    path = tmp_path / "v.json"
    rc, out, _ = _run(["volvulus", "--theta-ar", "45", "--json", str(path)], capsys)
    assert rc == 0 and out == ""
    assert "45" in json.loads(path.read_text())["rrma"]


# --------------------------------------------------------------------------
# Bad input: non-zero exit, one line naming the flag and the allowed range
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "flag", "allowed"),
    [
        (["volvulus", "--theta-ar", "0"], "--theta-ar", "[0.1, 180] °"),
        (["volvulus", "--theta-ar", "10,181"], "--theta-ar", "[0.1, 180] °"),
        (["volvulus", "--theta-ar", "-5"], "--theta-ar", "[0.1, 180] °"),
        (["volvulus", "--theta-ar", "ten"], "--theta-ar", "[0.1, 180] °"),
        (["volvulus", "--theta-ar", ","], "--theta-ar", "[0.1, 180] °"),
        (["volvulus", "--d", "0"], "--d", "[0.04, 0.5] m"),
        (["forces", "--d", "-0.1"], "--d", "[0.04, 0.5] m"),
        (["forces", "--d", "nan"], "--d", "[0.04, 0.5] m"),
        (["forces", "--heading", "0,0,0"], "--heading", "not all zero"),
        (["forces", "--heading", "1,2"], "--heading", "three finite numbers"),
        (["forces", "--heading", "1,x,0"], "--heading", "three finite numbers"),
        (["forces", "--heading", "1,inf,0"], "--heading", "three finite numbers"),
        (["forces", "--alpha", "90"], "--alpha", "(-90, 90)"),
        (["forces", "--beta", "270"], "--beta", "[-180, 180]"),
        (["forces", "--step", "0"], "--step", "[0.01, 90] °"),
        (["forces", "--m-actuator", "0"], "--m-actuator", "[1, 1000] A·m²"),
        (["volvulus", "--mu", "-1"], "--mu", "[0, 1]"),
        (["volvulus", "--modes", "dma"], "--modes", "crma, rrma"),
        (["volvulus", "--modes", "spiral"], "--modes", "crma, rrma"),
        (["twist"], "SUBCOMMAND", "forces"),
        (["forces", "--csv", "-"], "--csv", "PATH"),
        # the hardening issue: each ran (NaN, memory error) or failed only after the work
        (["forces", "--d", "1e308"], "--d", "[0.04, 0.5] m"),
        (["forces", "--step", "1e-9"], "--step", "[0.01, 90] °"),
        (["volvulus", "--step", "0.01"], "--step", "[0.05, 90] °"),
        (["volvulus", "--theta-ar", "1", "--step", "1"], "--theta-ar", "--step below it"),
        (["forces", "--m-capsule", "1e300"], "--m-capsule", "[0.001, 10] A·m²"),
        (["volvulus", "--mu", "1e9"], "--mu", "[0, 1]"),
        (["volvulus", "--theta-ar", ",".join(["10"] * 51)], "--theta-ar", "51 values"),
        (["forces", "--plot", "/nonexistent-rrma/f.png"], "--plot", "does not exist"),
        (["forces", "--csv", "/nonexistent-rrma/f.csv"], "--csv", "does not exist"),
        (["volvulus", "--json", "/nonexistent-rrma/v.json"], "--json", "does not exist"),
    ],
)
def test_bad_input_exits_with_one_line(capsys, monkeypatch, argv, flag, allowed):
    def refuse(*_a, **_k):
        raise AssertionError("the analysis started before the flags were checked")

    for work in ("forces_over_revolution", "volvulus_analysis"):  # what the runs compute
        monkeypatch.setattr(analysis, work, refuse)
    rc, out, err = _run(argv + ["--json", "-"], capsys)  # checked before any work
    assert rc == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert flag in lines[0] and allowed in lines[0]


def test_analysis_functions_name_their_arguments():
    with pytest.raises(ValueError, match="alpha"):
        analysis.forces_over_revolution(alpha=math.pi / 2)
    with pytest.raises(ValueError, match="heading"):
        analysis.forces_over_revolution(heading=(0, 0, 0))
    with pytest.raises(ValueError, match="theta_ar"):
        analysis.volvulus_analysis(theta_ar=[math.radians(200)])
    with pytest.raises(ValueError, match="d must be"):
        analysis.volvulus_analysis(d=0.0)
    with pytest.raises(ValueError, match="step"):
        analysis.rrma_cycle(0.5, step=0.0)


# --------------------------------------------------------------------------
# Helpers of core.analysis
# --------------------------------------------------------------------------


def test_spin_sign():
    a = np.radians([0, 10, 20, 20, 10, 0, 355, 345])  # up, stop, down through the wrap
    assert analysis.spin_sign(a).tolist() == [1, 1, 0.5, -0.5, -1, -1, -1, -1]
    assert analysis.spin_sign(np.radians([0, 10, 0])).tolist() == [1, 0, -1]
    assert analysis.spin_sign(np.array([1.0])).tolist() == [0.0]


@pytest.mark.parametrize("deg,key", [(10, "10"), (10.0, "10"), (22.5, "22.5"),
                                     (math.degrees(math.radians(30)), "30"), (0.25, "0.25")])
def test_theta_ar_key(deg, key):
    assert analysis.theta_ar_key(deg) == key


def test_rrma_cycle_with_uneven_step():
    t = np.degrees(analysis.rrma_cycle(math.radians(22.5), math.radians(1.0)))
    assert t[0] == 180 and t[-1] == pytest.approx(180)
    assert t.max() == pytest.approx(202.5) and t.min() == pytest.approx(157.5)
    assert np.max(np.abs(np.diff(t))) <= 1.0 + 1e-9


# --------------------------------------------------------------------------
# The console entry point
# --------------------------------------------------------------------------


@pytest.mark.parametrize("sub", [[], ["forces"], ["volvulus"]])
def test_help_on_every_subcommand(sub):
    p = subprocess.run([sys.executable, "-m", "core.cli.analyze", *sub, "--help"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0
    assert "usage: rrma-analyze" in p.stdout
    if sub:
        assert "--json" in p.stdout and "--plot" in p.stdout and "--csv" in p.stdout


def test_module_json_stdout_only():
    p = subprocess.run([sys.executable, "-m", "core.cli.analyze", "forces", "--step", "45",
                        "--json", "-"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["theta_ax_deg"] == [0, 45, 90, 135, 180, 225, 270, 315, 360]


@pytest.mark.parametrize(("theta_ar", "step"), [(22.5, 1.0), (10.0, 4.0), (33.3, 0.7), (90, 7)])
def test_rrma_net_twist_cancels_for_any_sampling(theta_ar, step):
    """Legs share their offsets from 180°, so the cancellation is not a sampling accident."""
    v = analysis.volvulus_analysis(theta_ar=[math.radians(theta_ar)], step=math.radians(step))
    (cycle,) = v.rrma.values()
    assert abs(cycle.net_twist) < 1e-12
    t = np.degrees(cycle.theta_ax)
    assert np.max(np.abs(np.diff(t))) <= step + 1e-9
    assert np.allclose(np.sort(t[t > 180]) - 180, np.sort(180 - t[t < 180])[: (t > 180).sum()])
    assert v.crma.net_twist == pytest.approx(1.0)


def test_the_paper_view_plots_theta_ax_over_each_cycles_own_range(tmp_path, capsys):
    """--paper-view: each volvulus column is plotted against θ_ax over that cycle's own
    range (RRMA at θ_ar: 180° ± θ_ar, as the paper's Fig. 3(c, d)); without it, against
    the actuator's travel from 0 to the cycle's end."""
    res = analysis.volvulus_analysis((math.radians(30),), step=math.radians(5))
    rrma = res.rrma[analysis.theta_ar_key(30)]
    x, xlim, label = analyze._cycle_axis(rrma, paper_view=True)
    assert xlim == pytest.approx((150.0, 210.0)) and label == "θ_ax (°)"
    x, xlim, label = analyze._cycle_axis(rrma, paper_view=False)
    assert xlim[0] == 0.0 and xlim[1] == pytest.approx(4 * 30.0) and x[-1] == xlim[1]
    x, xlim, _ = analyze._cycle_axis(res.crma, paper_view=True)
    assert xlim[1] - xlim[0] == pytest.approx(360.0, abs=5.0)
    for sub in (["forces", "--step", "10"], ["volvulus", "--theta-ar", "30", "--step", "5"]):
        png = tmp_path / f"{sub[0]}.png"
        rc, _out, _err = _run([*sub, "--plot", str(png), "--paper-view"], capsys)
        assert rc == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
