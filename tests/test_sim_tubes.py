"""Tubes: geometry identities, named tubes, files and their errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hardware.sim.params import WorldParams
from hardware.sim.tubes import TUBE_NAMES, Tube, TubeError, load_tube, make_tube

STATIC = Path(__file__).resolve().parents[1] / "static" / "tubes"


def test_straight_tube_is_exact():
    t = make_tube("straight")
    assert t.length == pytest.approx(0.30, abs=1e-9)
    np.testing.assert_allclose(t.point(0.1), [-0.05, 0.0, WorldParams().tube_height_m], atol=1e-12)
    np.testing.assert_allclose(t.tangent(0.2), [1.0, 0.0, 0.0], atol=1e-12)
    assert math.isinf(t.min_curvature_radius)


def test_colon155_is_a_loose_pig_colon():
    t = make_tube("colon155")
    assert t.length == pytest.approx(0.155, rel=1e-3)
    s, p, r = t.samples
    np.testing.assert_allclose(p[:, 2], WorldParams().tube_height_m)  # lies on the table
    # a loose lumen that keeps its natural perimeter, twice the capsule's circumference:
    # nothing is stretched
    assert t.wall == "loose"
    assert np.all(2 * np.pi * r > 1.9 * np.pi * WorldParams().capsule_diameter_m)
    assert make_tube("phantom").wall == "open"


@pytest.mark.parametrize("seed", [0, 3])
def test_the_seeded_intestine_has_strictures_and_is_loose_elsewhere(seed):
    p = WorldParams()
    t = make_tube("intestine", seed=seed)
    s, _, r = t.samples
    tight = r < p.capsule_radius_m
    assert 0 < np.mean(tight) < 0.05  # a few short tight segments
    assert np.all(r >= 0.5 * p.intestine_stricture_diameter_m - 1e-9)
    # each tight run is shorter than a stricture
    edges = np.flatnonzero(np.diff(tight.astype(int)))
    runs = np.diff(edges)[::2] * (s[1] - s[0]) if len(edges) > 1 else np.array([])
    assert np.all(runs <= p.intestine_stricture_length_m + 0.002)
    assert np.median(r) > 0.9 * 0.5 * p.intestine_inner_diameter_m * (
        1 - p.intestine_diameter_variation)


def test_lateral_frame_is_horizontal_and_right_handed():
    for name in ("colon155", "intestine"):
        t = make_tube(name, seed=1)
        for si in np.linspace(0.01, t.length - 0.01, 40):
            nl, gamma, kappa = t.lateral_fast(float(si))
            tt, u1, u2 = t.frame(float(si))
            nl = np.array(nl)
            assert nl @ tt == pytest.approx(0.0, abs=1e-3)
            assert abs(nl[2]) < 1e-9 and np.linalg.norm(nl) == pytest.approx(1.0)
            nv = np.cross(nl, tt)
            assert nv[2] > 0.9  # the in-section vertical points up
            assert np.cos(gamma) * u1 + np.sin(gamma) * u2 == pytest.approx(nv, abs=2e-3)
    c = make_tube("colon155")
    # the C-curve of radius 0.12 m bends towards +y, i.e. to the left: κ_l = −1/0.12
    assert c.lateral_fast(0.07)[2] == pytest.approx(-1 / 0.12, rel=0.02)


def test_wall_kind_in_files(tmp_path):
    f = tmp_path / "open.json"
    f.write_text(json.dumps({"centreline": _GOOD, "radius": 0.009, "wall": "open"}))
    assert load_tube(f).wall == "open"
    assert load_tube(f).to_json()["wall"] == "open"
    f.write_text(json.dumps({"centreline": _GOOD, "radius": 0.009, "wall": "soft"}))
    with pytest.raises(TubeError, match="wall"):
        load_tube(f)


def test_arc_length_equals_chord_sum_and_tangent_is_derivative():
    t = make_tube("intestine", seed=2)
    s = np.linspace(0.1, t.length - 0.1, 50)
    h = 2e-3
    deriv = (t.point(s + h) - t.point(s - h)) / (2 * h)
    # |dp/ds| = 1 for an arc-length parametrization, and it equals the tangent
    np.testing.assert_allclose(np.linalg.norm(deriv, axis=1), 1.0, atol=2e-3)
    np.testing.assert_allclose(deriv, t.tangent(s), atol=2e-3)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_intestine_is_long_winding_and_inside_the_array(seed):
    p = WorldParams()
    t = make_tube("intestine", seed=seed)
    assert t.length == pytest.approx(p.intestine_length_m, rel=0.01)
    _, pts, r = t.samples
    assert np.all(np.abs(pts[:, 0]) < 0.27) and np.all(np.abs(pts[:, 1]) < 0.21)
    assert np.all(np.abs(pts[:, 2] - p.tube_height_m) <= 1.1 * p.intestine_height_amplitude_m)
    assert t.min_curvature_radius >= 0.03
    # winding: the heading turns through several full loops over the length
    tan = t.tangent(np.linspace(0, t.length, 3000))
    turn = np.sum(np.abs(np.diff(np.unwrap(np.arctan2(tan[:, 1], tan[:, 0])))))
    assert turn > 4 * np.pi
    assert np.all(r > 0)


def test_intestine_depends_on_seed_and_is_reproducible():
    a, b, c = (make_tube("intestine", seed=s) for s in (3, 3, 4))
    np.testing.assert_array_equal(a.samples[1], b.samples[1])
    assert not np.allclose(a.samples[1][-1], c.samples[1][-1])


def test_unknown_name_lists_the_names():
    with pytest.raises(ValueError) as e:
        make_tube("duodenum")
    for n in TUBE_NAMES:
        assert n in str(e.value)


def test_project_recovers_arc_length_and_offset():
    t = make_tube("colon155")
    for s in (0.02, 0.07, 0.13):
        _, t_hat, u1, _ = (None, *t.frame(s))
        q = t.point(s) + 0.002 * u1
        s_hat, off = t.project(q)
        assert s_hat == pytest.approx(s, abs=2e-5)
        np.testing.assert_allclose(off, 0.002 * u1, atol=2e-6)
        assert abs(off @ t_hat) < 1e-6


def test_parallel_transport_frame_is_orthonormal_and_twist_free():
    t = make_tube("intestine", seed=1)
    s = np.arange(0.0, 0.8, 0.001)
    prev = None
    for si in s:
        tt, u1, u2 = t.frame(si)
        m = np.column_stack([tt, u1, u2])
        np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-9)
        assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-9)
        if prev is not None:
            # rotation-minimizing: u1 has no component of rotation about t
            du = u1 - prev
            assert abs(du @ u2) < 1e-4  # ≪ the tangent turn per mm (≤ 0.03 rad)
        prev = u1
    p, tf, uf, vf, r = t.frame_fast(1.0)
    tt, u1, u2 = t.frame(1.0)
    np.testing.assert_allclose(tf, tt, atol=1e-12)
    np.testing.assert_allclose(uf, u1, atol=1e-12)
    np.testing.assert_allclose(vf, u2, atol=1e-12)


def test_example_files_load(tmp_path):
    a = load_tube(STATIC / "colon155_example.json")
    b = make_tube("colon155")
    assert a.length == pytest.approx(b.length, rel=1e-5)
    c = load_tube(STATIC / "s_bend_example.csv")
    assert c.name == "s_bend_example" and c.length > 0.2
    np.savez(tmp_path / "t.npz", centreline=b.control_points, radius=b.control_radius)
    d = load_tube(tmp_path / "t.npz")
    np.testing.assert_allclose(d.samples[1], b.samples[1])
    (tmp_path / "mm.json").write_text(json.dumps(
        {"centreline_mm": (b.control_points * 1e3).tolist(), "radius_mm": 6.5}))
    e = load_tube(tmp_path / "mm.json")
    assert e.length == pytest.approx(b.length, rel=1e-9)
    assert e.radius(0.05) == pytest.approx(0.0065)


_GOOD = [[0, 0, 0.08], [0.05, 0, 0.08], [0.1, 0.01, 0.08]]


@pytest.mark.parametrize(
    "content, words",
    [
        ({"centreline": [[0, 0, 0]], "radius": 0.006}, ["at least 2 points"]),
        ({"centreline": [[0, 0, 0], [0.1, "nan", 0]], "radius": 0.006}, ["not finite"]),
        ({"centreline": [[0, 0, 0], [float("inf"), 0, 0]], "radius": 0.006}, ["not finite"]),
        ({"centreline": _GOOD, "radius": [0.006, 0.0, 0.006]}, ["radius", "> 0", "radius[1]"]),
        ({"centreline": _GOOD, "radius": [0.006, 0.006]}, ["radius", "shape (3,)"]),
        ({"centreline": [_GOOD[0], _GOOD[0], _GOOD[1]], "radius": 0.006}, ["coincide", "0 and 1"]),
        ({"radius": 0.006}, ["missing field 'centreline'"]),
        ({"centreline": _GOOD}, ["missing field 'radius'"]),
        ({"centreline": [[0, 0], [1, 1]], "radius": 0.006}, ["shape (M, 3)"]),
        ([1, 2, 3], ["top level"]),
    ],
)
def test_bad_json_files_name_the_file_and_the_fault(tmp_path, content, words):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(content).replace("NaN", '"nan"'))
    with pytest.raises(TubeError) as e:
        load_tube(f)
    msg = str(e.value)
    assert "bad.json" in msg
    for w in words:
        assert w in msg


def test_other_bad_files(tmp_path):
    cases = {
        "a.csv": ("x,y,radius\n0,0,1\n", "header"),
        "b.csv": ("x,y,z,radius\n0,0,0,0.006\n0.1,zero,0,0.006\n", "line 3"),
        "c.json": ("{not json", "not valid JSON"),
        "d.txt": ("", "unknown extension"),
    }
    for name, (text, word) in cases.items():
        f = tmp_path / name
        f.write_text(text)
        with pytest.raises(TubeError, match=word) as e:
            load_tube(f)
        assert name in str(e.value)
    with pytest.raises(TubeError, match="no such file"):
        load_tube(tmp_path / "missing.json")
    np.savez(tmp_path / "e.npz", points=np.zeros((3, 3)))
    with pytest.raises(TubeError, match="centreline"):
        load_tube(tmp_path / "e.npz")


def test_tube_error_is_a_value_error():
    with pytest.raises(ValueError):
        Tube(np.zeros((1, 3)), 0.006)
