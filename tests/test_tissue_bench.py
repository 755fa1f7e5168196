"""``rrma-bench tissue`` (contract 10): the wall's resistance against speed, without and
with rotation, against the slip law's closed form and PHYSICS.md's measured band."""

from __future__ import annotations

import json
import math

import pytest

from bench import cli as bench
from hardware.sim.params import WorldParams


def tissue(capsys, *argv) -> dict:
    assert bench.main(["tissue", *argv, "--json", "-"]) == 0
    return json.loads(capsys.readouterr().out)


def test_contract_keys_and_the_closed_form(capsys):
    d = tissue(capsys, "--tube", "straight", "--speeds-mm-s", "1,2.5,5", "--push-s", "0.6",
               "--set", "mu_variation=0")
    for k in ("speeds_mm_s", "resistance_N", "resistance_rotating_N", "normal_load_N",
              "resistance_rotating_free_wall_N", "twist_free_wall_deg"):
        assert isinstance(d[k], list) and len(d[k]) == 3, k
    assert d["speeds_mm_s"] == [1.0, 2.5, 5.0] and d["tube"] == "straight"
    p = WorldParams().replace(mu_variation=0.0)
    assert d["params"]["mu_variation"] == 0.0 and d["params"]["mu"] == p.mu
    r = p.capsule_radius_m
    for v_mm, res, rot, n in zip(d["speeds_mm_s"], d["resistance_N"],
                                 d["resistance_rotating_N"], d["normal_load_N"], strict=True):
        v = 1e-3 * v_mm
        # no magnet: the trough carries weight + drape, the drape lies on top
        assert n == pytest.approx(p.capsule_mass_kg * p.gravity_m_s2 + 2 * p.drape_weight_N(),
                                  rel=1e-6)
        assert res == pytest.approx(p.axial_resistance_N(v, n), rel=1e-6)
        assert rot == pytest.approx(p.axial_resistance_N(v, n, r * math.radians(360.0)),
                                    rel=1e-6)
        assert rot < res  # rotation relieves the Coulomb and the film part
    # resistance grows with speed (the film), the nose term is its floor
    assert d["resistance_N"][0] < d["resistance_N"][1] < d["resistance_N"][2]
    assert min(d["resistance_rotating_N"]) > p.nose_resistance_N


def test_nominal_colon_at_1_to_5_mm_s_is_mN_to_tens_of_mN(capsys):
    """Calibration, not tuning: the nominal (mid-range) wall at 1–5 mm/s without rotation
    lies at the lower edge of PHYSICS.md's measured band (tens of mN; the sled's 13–80 mN),
    and the top of the film's range reaches into it."""
    d = tissue(capsys, "--speeds-mm-s", "1,5", "--push-s", "0.4")
    assert 0.005 < d["resistance_N"][0] < d["resistance_N"][1] < 0.05
    wet = tissue(capsys, "--speeds-mm-s", "1,5", "--push-s", "0.4",
                 "--set", "film_coefficient_N_s_m=10")
    assert 0.013 < wet["resistance_N"][0] and wet["resistance_N"][1] < 0.08


def test_the_effective_coefficient_per_unit_load_is_reported_against_the_cof_band(capsys):
    """PHYSICS.md "calibrate per unit load": F/N (no rotation) per speed, its range over
    1–5 mm/s, and whether it lies in the measured COF band (Lyle 2013a/b, 0.0004–0.054):
    the number is the model's, whatever it is; a Coulomb-only wall reads μ exactly."""
    d = tissue(capsys, "--speeds-mm-s", "0.5,1,5,10", "--push-s", "0.4")
    for f, n, c in zip(d["resistance_N"], d["normal_load_N"], d["effective_cof"], strict=True):
        assert c == pytest.approx(f / n, rel=1e-12)
    assert d["effective_cof_1_5_mm_s"] == [pytest.approx(min(d["effective_cof"][1:3])),
                                           pytest.approx(max(d["effective_cof"][1:3]))]
    lo, hi = d["effective_cof_1_5_mm_s"]
    assert d["cof_in_band"] == (0.0004 <= lo and hi <= 0.054)
    dry = tissue(capsys, "--tube", "straight", "--speeds-mm-s", "1,5", "--push-s", "0.4",
                 "--set", "mu_variation=0", "--set", "film_coefficient_N_s_m=0",
                 "--set", "nose_resistance_N=0", "--set", "mu=0.02")
    assert dry["effective_cof"] == [pytest.approx(0.02, rel=1e-6)] * 2
    assert dry["cof_in_band"] is True
    # under the band's own 1.5–2 N sled load a pure Coulomb wall reads μ again, and the
    # film's load-independent drag weighs less than at the capsule's ≈ 0.16 N
    assert dry["sled_load_N"] == [1.5, 2.0]
    assert dry["effective_cof_sled_load"] == [pytest.approx(0.02, rel=1e-9)] * 2
    assert d["effective_cof_sled_load"][1] < d["effective_cof_1_5_mm_s"][1]
    assert d["effective_cof_sled_load"][0] >= WorldParams().mu
    assert d["cof_in_band_at_sled_load"] == (0.0004 <= d["effective_cof_sled_load"][0]
                                             and d["effective_cof_sled_load"][1] <= 0.054)


def test_the_band_admits_a_world_by_its_friction_per_unit_load_under_a_sled():
    """WorldParams.sled_cof_span: F/N of the slip law for a 1.5–2 N sled at 1–5 mm/s —
    its extremes at (1 mm/s, 2 N) and (5 mm/s, 1.5 N), the film rising with speed and
    weighing less under more load; in_cof_band: within 0.0004–0.054. The nominal world is
    in; a film at the top of its range (50 N·s/m) or a Coulomb μ above the band is not."""
    p = WorldParams()
    lo, hi = p.sled_cof_span()
    assert lo == pytest.approx(p.axial_resistance_N(1e-3, 2.0) / 2.0, rel=1e-12)
    assert hi == pytest.approx(p.axial_resistance_N(5e-3, 1.5) / 1.5, rel=1e-12)
    assert p.mu < lo < hi and p.in_cof_band()
    assert not p.replace(film_coefficient_N_s_m=50.0).in_cof_band()
    assert not p.replace(mu=0.06, film_coefficient_N_s_m=0.0, nose_resistance_N=0.0
                         ).in_cof_band()
    assert p.replace(mu=0.05, film_coefficient_N_s_m=0.0, nose_resistance_N=0.0
                     ).sled_cof_span() == (pytest.approx(0.05), pytest.approx(0.05))
    with pytest.raises(ValueError, match="normal_N"):
        p.effective_cof(1e-3, 0.0)


def test_plot_and_bad_flags(tmp_path, capsys):
    png = tmp_path / "t.png"
    assert bench.main(["tissue", "--speeds-mm-s", "1,2", "--push-s", "0.2", "--plot",
                       str(png)]) == 0
    assert png.stat().st_size > 10_000
    capsys.readouterr()
    for argv, word in ((["--speeds-mm-s", "0"], "--speeds-mm-s"),
                       (["--push-s", "1000"], "--push-s"),
                       (["--set", "nope=1"], "nope"),
                       (["--tube", "duodenum"], "--tube")):
        assert bench.main(["tissue", *argv]) == 2
        assert word in capsys.readouterr().err


def test_rrma_bench_observations_reports_the_papers_observations(capsys):
    """``rrma-bench observations``: per mode and seed the lag (|lag| median ≤ p90), the
    wall's turning (a fraction and its episodes: no episode without turning), the twist,
    the lateral offset; bad modes are named."""
    assert bench.main(["observations", "--modes", "crma,rrma", "--seeds", "1",
                       "--seconds", "1.5", "--json", "-"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert [r["mode"] for r in d["runs"]] == ["CRMA", "RRMA"]
    for r in d["runs"]:
        assert 0 <= r["lag_median_deg"] <= r["lag_p90_deg"] <= 180
        assert 0 <= r["wall_turning_fraction"] <= 1
        assert (r["wall_turning_episodes"] == 0) == (r["wall_turning_fraction"] == 0)
        assert r["peak_twist_deg"] >= abs(r["final_twist_deg"]) - 1e-9
        assert r["mean_speed_mm_s"] > 0 and not r["torn"]
        # the segment slides sideways on its bench far less than the capsule moves in it
        assert 0 <= r["bench_slide_max_mm"] < max(0.05, abs(r["lateral_offset_mean_mm"]))
    assert bench.main(["observations", "--modes", "crma,spin"]) == 2
    assert "spin" in capsys.readouterr().err
