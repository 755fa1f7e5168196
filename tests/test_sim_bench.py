"""``rrma-bench sim`` (contracts 7, 11): keys, units, flag errors, and what the physics gives:
the phantom is easy for every mode, a vertical tube impossible for all, and CRMA winds the
tissue up where RRMA keeps the twist bounded."""

from __future__ import annotations

import json
import math

import pytest

from bench import cli as bench


def sim(capsys, *argv) -> dict:
    """``rrma-bench sim … --json -`` → its JSON."""
    assert bench.main(["sim", *argv, "--json", "-", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


def test_sim_bench_writes_contract_keys(tmp_path, capsys):
    out = tmp_path / "sim.json"
    rc = bench.main(["sim", "--tube", "straight", "--seed", "1", "--duration", "0.3",
                     "--json", str(out), "--no-progress"])
    assert rc == 0
    d = json.loads(out.read_text())
    for k in ("sim_seconds", "wall_seconds", "realtime_factor"):
        assert isinstance(d[k], float) and d[k] > 0
    assert d["sim_seconds"] == pytest.approx(0.3)
    assert d["realtime_factor"] == pytest.approx(d["sim_seconds"] / d["wall_seconds"])
    assert d["tube"] == "straight" and d["mode"] == "RRMA" and d["ticks"] == 30
    assert d["frames"] == (30 if d["sensors"] else 0)
    assert d["peak_twist_deg"] >= 0
    # contract 18: the wall's torque against what can hold it (never more), its fibres, its
    # squeeze
    assert 0.0 <= d["max_wall_torque_ratio"] <= 1.0 + 1e-9
    assert 0.0 <= d["max_fibre_strain"] < 1.13 and d["peak_constriction_N"] >= 0.0
    assert d["torn"] is False


def test_sim_bench_reports_the_lateral_freedom_keys_of_contract_11(capsys):
    d = sim(capsys, "--tube", "colon155", "--mode", "rrma", "--duration", "2", "--no-sensors")
    for k in ("lateral_offset_mm", "max_abs_lateral_offset_mm", "max_yaw_deg",
              "mean_normal_load_N"):
        assert isinstance(d[k], float), k
    assert d["max_abs_lateral_offset_mm"] >= abs(d["lateral_offset_mm"])
    assert 0.0 < d["max_abs_lateral_offset_mm"] < 12.7  # inside the lumen's lateral room
    assert 0.0 < d["max_yaw_deg"] < 45.0
    # the paper's point on a loose colon: ≈ 85–130 mN of wall load (PHYSICS.md), not N
    assert 0.07 < d["mean_normal_load_N"] < 0.2
    assert d["world_overrides"] == {}


def test_sim_bench_set_changes_the_world_and_rejects_unknown_names(capsys):
    base = sim(capsys, "--tube", "colon155", "--duration", "1", "--no-sensors")
    wet = sim(capsys, "--tube", "colon155", "--duration", "1", "--no-sensors",
              "--set", "film_coefficient_N_s_m=10", "--set", "mu=0.05")
    assert wet["world_overrides"] == {"film_coefficient_N_s_m": 10.0, "mu": 0.05}
    assert wet["travelled_mm"] < base["travelled_mm"]
    rc = bench.main(["sim", "--set", "wall_stiffness=1", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "wall_stiffness" in err and "twist_free_length_m" in err


def test_sim_bench_json_to_stdout_and_modes(capsys):
    rc = bench.main(["sim", "--tube", "colon155", "--mode", "crma", "--no-sensors",
                     "--duration", "0.2", "--json", "-", "--no-progress"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["mode"] == "CRMA" and d["frames"] == 0 and d["sensors"] is False


def test_sim_bench_loads_a_tube_file(tmp_path, capsys):
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"centreline": [[-0.1, 0, 0.08], [0.1, 0, 0.08]], "radius": 0.0065}))
    assert bench.main(["sim", "--tube", str(f), "--no-sensors", "--duration", "0.1",
                       "--json", "-", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["tube"] == "t"


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--tube", "duodenum"], "--tube"),
        (["--duration", "0"], "--duration"),
        (["--speed-dps", "5000"], "--speed-dps"),
        (["--duration", "1e9"], "--duration"),  # ran for 1e9 simulated seconds
        (["--theta-ar-deg", "1"], "--theta-ar-deg"),
        (["--seed", "-1"], "--seed"),
        (["--json", "/nonexistent-rrma/x.json"], "--json"),  # failed after the run
    ],
)
def test_sim_bench_bad_flags_exit_2_naming_the_flag(argv, word, capsys):
    rc = bench.main(["sim", *argv, "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert word in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("mode", ["dma", "crma", "rrma"])
def test_the_phantom_is_easy_for_every_mode(mode, capsys):
    # a straight bore held open slightly wider than the capsule (README, docs/simulation.md):
    # nothing to distend or to open ahead, no drape; ≈ 1 mN of Coulomb and the mucus film
    # against ≈ 6 mN of drive
    d = sim(capsys, "--tube", "phantom", "--mode", mode, "--duration", "2", "--no-sensors")
    assert d["mean_speed_mm_s"] > 2.0, d  # mm/s (DMA ≈ 3, CRMA/RRMA ≈ 9 open loop)
    assert d["travelled_mm"] == pytest.approx(d["mean_speed_mm_s"] * d["sim_seconds"])
    assert d["synchronous_fraction"] == 1.0  # the moment follows the field: no pole slip
    if mode == "dma":
        assert d["peak_twist_deg"] < 1.0  # dragged, not rotated: nothing twists the wall


def test_a_vertical_tube_cannot_be_climbed(tmp_path, capsys):
    """Physically impossible, whatever the mode, the friction or the controller: the largest
    force two dipoles of these moments exert on each other at d (coaxial, 3μ0 m_a m_c /
    (2π d⁴)) is smaller than the capsule's weight."""
    from hardware.sim.params import WorldParams

    p = WorldParams()
    f_max = 3 * 4e-7 * math.pi * p.actuator_moment_Am2 * p.capsule_moment_Am2 / (
        2 * math.pi * p.distance_m**4)
    weight = p.capsule_mass_kg * p.gravity_m_s2
    assert f_max < 0.9 * weight  # the premise: 75 mN < 91 mN at d = 15 cm
    tube = tmp_path / "vertical.json"  # straight up from 8 cm above the sensors
    tube.write_text(json.dumps({"name": "vertical", "centreline": [[0, 0, 0.08], [0, 0, 0.38]],
                                "radius": 0.5 * p.phantom_inner_diameter_m}))
    for mode in ("dma", "crma", "rrma"):
        d = sim(capsys, "--tube", str(tube), "--mode", mode, "--duration", "2", "--no-sensors")
        assert d["tube"] == "vertical" and d["sim_seconds"] == pytest.approx(2.0)
        assert abs(d["travelled_mm"]) < 1e-6 and d["progress"] < 1e-6 and not d["finished"]


def test_off_the_bench_crma_turns_the_wall_one_way_and_rrma_back_and_forth(capsys):
    """colon155 lifted off its bench (bench_friction 0), clamped ends: CRMA's friction
    torque turns the wall one way to the bound of its standard linear solid (no creep
    without end: PHYSICS.md), RRMA's reverses every half cycle; neither tears nor squeezes
    past tens of mN, and the wall never holds more torque than can hold it."""
    out = {}
    for mode in ("crma", "rrma"):
        out[mode] = sim(capsys, "--tube", "colon155", "--mode", mode, "--duration", "4",
                        "--no-sensors", "--set", "bench_friction=0",
                        "--set", "segment_end_condition=2")
    crma, rrma = out["crma"], out["rrma"]
    assert crma["final_twist_deg"] > 0.5 * crma["peak_twist_deg"] > 0  # one way
    assert abs(rrma["final_twist_deg"]) < crma["final_twist_deg"]
    for d in (crma, rrma):
        assert d["peak_twist_deg"] < 90.0 and not d["torn"]
        assert d["peak_constriction_N"] < 0.1
        assert 0.0 < d["max_wall_torque_ratio"] <= 1.0 + 1e-9
