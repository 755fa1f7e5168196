"""rrma-bench propulsion (contract 4/8), sweep and realtime: small, fast runs, and what the
closed loop achieves: the phantom (a bore held open: no drape, nothing to open ahead, a
closed section in torsion) is easy for every mode, a magnet too weak to beat static
friction moves nothing, CRMA twists the tissue more than RRMA (on the phantom and on the
loose colon)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench import cli as bench

pytest.importorskip("hardware.sim.world")

RUN_KEYS = {
    "seed": int, "success": bool, "time_s": float, "travelled_mm": float,
    "mean_speed_mm_s": float, "peak_twist_deg": float, "net_roll_turns": float,
    "reason": str,
}


def _run(tmp_path, *extra):
    out = tmp_path / "r.json"
    rc = bench.main(["propulsion", "--trials", "1", "--time-limit", "1.5", "--jobs", "1",
                     "--no-progress", "--json", str(out), *extra])
    assert rc == 0
    return json.loads(out.read_text())


def test_contract_keys_and_types(tmp_path, capsys):
    d = _run(tmp_path, "--modes", "DMA,rrma", "--seed", "7")
    for k in ("sim_seconds", "wall_seconds", "realtime_factor"):
        assert isinstance(d[k], float) and d[k] > 0
    assert set(d["results"]) == {"dma", "rrma"}
    for mode, r in d["results"].items():
        assert r["trials"] == 1 and len(r["runs"]) == 1
        # 1.5 s cannot cover colon155's 155 mm: no success, so no mean over successes
        assert r["success_rate"] == 0.0 and r["mean_speed_mm_s"] is None
        assert isinstance(r["peak_twist_deg"], float)
        run = r["runs"][0]
        for k, typ in RUN_KEYS.items():
            assert isinstance(run[k], typ), (k, run[k])
        assert run["seed"] == 7 and run["mode"] == mode.upper()
        assert run["reason"] == "timeout"  # not stuck (30 s), no fault
        assert run["time_s"] == pytest.approx(1.5, abs=0.011)
        assert "mean_loc_error_mm" in run and "mean_heading_error_deg" in run
        # the localizer, not the truth, drives the loop: its error is finite but not zero
        assert run["mean_loc_error_mm"] is None or run["mean_loc_error_mm"] > 0
    table = capsys.readouterr().out
    assert "DMA" in table and "RRMA" in table and "success" in table


def test_json_to_stdout_keeps_stdout_parseable(capsys):
    rc = bench.main(["propulsion", "--modes", "crma", "--trials", "1", "--time-limit", "0.5",
                     "--jobs", "1", "--no-progress", "--json", "-"])
    assert rc == 0
    out = capsys.readouterr()
    d = json.loads(out.out)
    assert d["results"]["crma"]["trials"] == 1
    assert "CRMA" in out.err


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--modes", "dma,helical"], "--modes"),
        (["--trials", "0"], "--trials"),
        (["--jobs", "0"], "--jobs"),
        (["--time-limit", "-1"], "--time-limit"),
        (["--theta-ar-deg", "200"], "--theta-ar-deg"),
        (["--tube", "nowhere"], "--tube"),
        # the hardening issue: these ran (for hours) or failed only after the run
        (["--trials", "1000000000"], "--trials"),
        (["--time-limit", "1e9"], "--time-limit"),
        (["--stuck-time-s", "0"], "--stuck-time-s"),
        (["--jobs", "1000"], "--jobs"),
        (["--json", "/nonexistent-rrma/x.json"], "--json"),
        (["--record", __file__], "--record"),
    ],
)
def test_bad_flags_exit_2_naming_the_flag(argv, flag, capsys, monkeypatch):
    from bench import propulsion

    def refuse(*_a, **_k):
        raise AssertionError("a run started before the flags were checked")

    monkeypatch.setattr(propulsion, "run_specs", refuse)  # where the trials run
    rc = bench.main(["propulsion", "--no-progress", *argv])  # refused: no run started
    assert rc == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1


def test_set_reaches_every_run_and_unknown_names_list_the_valid_ones(tmp_path, capsys):
    d = _run(tmp_path, "--modes", "rrma", "--set", "twist_free_length_m=0.15",
             "--set", "mu=0.02")
    assert d["world_overrides"] == {"twist_free_length_m": 0.15, "mu": 0.02}
    run = d["results"]["rrma"]["runs"][0]
    for k in ("mean_lateral_offset_mm", "max_abs_lateral_offset_mm", "mean_yaw_deg",
              "max_abs_yaw_deg", "mean_normal_load_N"):
        assert k in run
    for argv in (["--set", "tube_stiffness=3"], ["--set", "mu"], ["--set", "mu=-1"]):
        rc = bench.main(["propulsion", *argv, "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and "--set" in err and len(err.strip().splitlines()) == 1, err
    rc = bench.main(["propulsion", "--set", "tube_stiffness=3", "--no-progress"])
    assert "twist_free_length_m" in capsys.readouterr().err  # the valid names are listed


def test_record_writes_one_mcap_per_run(tmp_path):
    pytest.importorskip("core.recording")
    rec = tmp_path / "rec"
    _run(tmp_path, "--modes", "rrma,dma", "--record", str(rec))
    files = sorted(p.name for p in rec.glob("*.mcap"))
    assert files == ["dma_seed0.mcap", "rrma_seed0.mcap"]
    from core.recording import RecordingReader

    with RecordingReader(rec / "rrma_seed0.mcap") as r:
        counts = r.message_counts()
        snaps = list(r.snapshots())
    assert counts.get("/array/frame", 0) >= 100  # 1.5 s at 100 Hz
    assert len(snaps) >= 100
    truth = snaps[-1].truth
    assert truth is not None and all(map(math.isfinite, truth.capsule_position_m))


#: what a recording may change: how long the run took on this machine
_TIMING_KEYS = {"wall_seconds", "cpu_seconds", "realtime_factor", "realtime_factor_cpu",
                "realtime_factor_per_process", "realtime_factor_per_cpu_second"}


def _without_timing(d):
    if isinstance(d, dict):
        return {k: _without_timing(v) for k, v in d.items() if k not in _TIMING_KEYS}
    if isinstance(d, list):
        return [_without_timing(v) for v in d]
    return d


def test_a_recorded_run_is_the_same_run(tmp_path):
    """--record changes nothing but the time taken: the same JSON to every digit (the
    recorder's layout asks the simulated array for its background again; that capture
    has its own noise stream and leaves the frames' noise alone)."""
    pytest.importorskip("core.recording")
    argv = ["propulsion", "--modes", "rrma", "--trials", "1", "--tube", "colon155",
            "--seed", "5152", "--time-limit", "6", "--jobs", "1", "--no-progress"]
    out = {}
    for name, extra in (("plain", []), ("recorded", ["--record", str(tmp_path / "rec")])):
        path = tmp_path / f"{name}.json"
        assert bench.main([*argv, *extra, "--json", str(path)]) == 0
        out[name] = json.loads(path.read_text())
    plain, recorded = (_without_timing(out[k]) for k in ("plain", "recorded"))
    recorded.pop("record", None), plain.pop("record", None)
    assert recorded == plain
    assert plain["results"]["rrma"]["runs"][0]["travelled_mm"] > 0.5  # it did move


def test_sweep_writes_csv_and_plots(tmp_path):
    out = tmp_path / "sw"
    rc = bench.main(["sweep", "--modes", "rrma,dma", "--trials", "1", "--time-limit", "0.3",
                     "--jobs", "1", "--no-progress", "--only", "theta_ar,mu,map",
                     "--theta-ar-list", "45,90", "--mu-list", "0.005,0.02",
                     "--resistance-list", "1", "--out", str(out)])
    assert rc == 0
    import csv

    with open(out / "sweep.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    # θ_ar: rrma only (2 rows); μ: 2 values × 2 modes; map: 2 × 1 × 2 modes
    assert len(rows) == 2 + 4 + 4
    assert {r["sweep"] for r in rows} == {"theta_ar", "mu", "map"}
    assert (out / "sweep_theta_ar.png").stat().st_size > 0
    assert (out / "regime_map.png").stat().st_size > 0


def test_sweep_resistance_knob_scales_the_loose_colons_resistance():
    """The sweep's resistance axis acts on colon155 (no stricture): the wall's resistance
    beyond Coulomb (film + nose) scales with it, the Coulomb part does not."""
    from bench.sweep import _cell_changes
    from bench.tissue import measure
    from hardware.sim.params import WorldParams

    base = WorldParams()
    res = []
    for scale in (0.0, 1.0, 2.0):
        _op, world = _cell_changes("resistance", scale, base)
        r = measure("colon155", 0, base.replace(**world), [2.0], 0.0, 1.0)
        res.append(r["resistance_N"][0])
    assert res[0] < res[1] < res[2]
    assert res[2] - res[0] == pytest.approx(2 * (res[1] - res[0]), rel=0.05)
    # what is left at scale 0 is Coulomb: μ times the normal load of the push
    n = measure("colon155", 0, base, [2.0], 0.0, 1.0)["normal_load_N"][0]
    assert res[0] == pytest.approx(base.mu * n, rel=0.25)  # μ varies ± 20 % along the wall


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--mu-list", "a,b"], "--mu-list"),
        (["--theta-ar-list", "5,90"], "--theta-ar-list"),
        (["--trials", "1000"], "--trials"),
        (["--out", __file__], "--out"),
    ],
)
def test_sweep_bad_flags_name_the_flag(argv, flag, capsys):
    rc = bench.main(["sweep", "--no-progress", *argv])
    assert rc == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1


def test_realtime_bad_flags_name_the_flag(capsys):
    assert bench.main(["realtime", "--duration", "1e9", "--no-progress"]) == 2
    assert "--duration: 1e9 is outside the allowed range [0.1, 3600] s" in capsys.readouterr().err


def test_realtime_bench_reports_tick_stats(tmp_path):
    out = tmp_path / "rt.json"
    rc = bench.main(["realtime", "--duration", "0.5", "--tube", "colon155", "--no-progress",
                     "--json", str(out)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["ticks"] >= 10
    for k in ("tick_ms_p50", "tick_ms_p99", "missed_ticks", "capsule_lost", "loop_ms_max"):
        assert k in d
    assert d["search"]["where"] == d["selfcal"]["where"] == "process"


def test_the_realtime_bench_counts_a_capsule_lost_and_found_again():
    """From the snapshots: lost only after having been found, once per loss."""
    from bench.realtime_loop import FoundCount
    from core.types import CapsuleEstimate

    def snap(ok):
        class S:
            estimate = CapsuleEstimate(0.0, np.zeros(3), np.zeros(3), None, 1.0, 0.0, 0.0, ok)
        return S

    c = FoundCount()
    for ok in [False, False, True, True, False, False, False, True, False, True]:
        c(snap(ok))
    assert (c.lost, c.found_again) == (2, 2)


def _modes(tmp_path, *extra) -> dict:
    """The study's per-mode results for one seed-0 trial per mode."""
    out = tmp_path / "r.json"
    rc = bench.main(["propulsion", "--trials", "1", "--jobs", "1", "--seed", "0",
                     "--no-progress", "--json", str(out), *extra])
    assert rc == 0
    return json.loads(out.read_text())["results"]


def test_rrma_propels_along_the_phantom_within_seconds(tmp_path):
    # acquisition (≈ 4 s: find the capsule, bring the magnet over it), then propulsion
    # (the acquisition takes ≈ 6 s since the controller's calibration manoeuvre; 10 s leaves
    # ≥ 3 s of propulsion)
    r = _modes(tmp_path, "--tube", "phantom", "--modes", "rrma", "--time-limit", "10")["rrma"]
    run = r["runs"][0]
    assert run["reason"] == "timeout" and run["propel_time_s"] > 1.0
    assert run["travelled_mm"] > 15.0 and run["mean_speed_mm_s"] > 5.0  # ≈ 9 mm/s
    assert run["mean_loc_error_mm"] < 3.0 and run["mean_heading_error_deg"] < 10.0


@pytest.mark.slow
def test_the_phantom_is_easy(tmp_path):
    # README: on the phantom every mode moves at mm/s (DMA ≈ 1, CRMA and RRMA ≈ 7-8 mm/s:
    # μ 0.03 and the mucus film against the 6 mN drive); CRMA and RRMA always finish
    res = _modes(tmp_path, "--tube", "phantom", "--modes", "dma,crma,rrma", "--time-limit", "60")
    for mode in ("crma", "rrma"):
        assert res[mode]["success_rate"] == 1.0, res[mode]["runs"][0]
        assert res[mode]["runs"][0]["reason"] == "reached end"
    crma, rrma, dma = (res[m]["runs"][0] for m in ("crma", "rrma", "dma"))
    for run in (crma, rrma):
        assert run["travelled_mm"] > 100.0 and run["mean_speed_mm_s"] > 2.0, run
    assert dma["travelled_mm"] > 30.0 and dma["mean_speed_mm_s"] > 0.5, dma  # slides
    # the bore held open twists as a closed ring: a few degrees at most in any mode
    assert max(res[m]["peak_twist_deg"] for m in ("dma", "crma", "rrma")) < 5.0
    # CRMA rolls the capsule on and on; RRMA's reciprocation cancels (net roll ≈ 0)
    assert abs(crma["net_roll_turns"]) > 3.0 and abs(rrma["net_roll_turns"]) < 0.5
    # the controller's roll estimate agrees with the simulator's true roll
    for run in (crma, rrma):
        assert run["net_roll_turns"] == pytest.approx(run["true_net_roll_turns"], abs=0.1)


@pytest.mark.slow
def test_on_its_bench_the_colon_turns_at_most_tens_of_degrees(tmp_path):
    # the colon on its bench (free, pinned or clamped ends: the nominal is pinned): the
    # bottom wall, pinned between capsule and bench, holds it; the paper sees no visible
    # twist under RRMA and only occasional turning under CRMA (PHYSICS.md)
    res = _modes(tmp_path, "--tube", "colon155", "--modes", "dma,crma,rrma",
                 "--time-limit", "30")
    crma, rrma, dma = (res[m]["runs"][0] for m in ("crma", "rrma", "dma"))
    for run in (crma, rrma, dma):
        assert run["peak_twist_deg"] < 90.0, run
    assert abs(crma["net_roll_turns"]) > abs(rrma["net_roll_turns"])
    for run in (crma, rrma, dma):
        assert run["max_abs_lateral_offset_mm"] is not None
        assert 0.05 < run["mean_normal_load_N"] < 1e3


def test_a_magnet_too_weak_to_beat_static_friction_moves_nothing():
    """Physically impossible, not tuned: with a Ø 2 mm NdFeB ball (0.005 A·m²) as the
    actuator, the largest force two dipoles exert at d = 15 cm (coaxial, 3μ0 m_a m_c /
    (2π d⁴)) and the largest torque (m_c · 2(μ0/4π) m_a / d³, over the capsule's radius)
    together stay below the static friction of the capsule's weight on the wall even with
    a tenth of the nominal μ. The capsule can neither slide nor roll, in any mode."""
    from hardware.sim.params import WorldParams
    from hardware.sim.trial import run_trial

    m_a = 0.005  # A·m²
    p = WorldParams()
    d, m_c = p.distance_m, p.capsule_moment_Am2
    f_max = 3 * 4e-7 * math.pi * m_a * m_c / (2 * math.pi * d**4)  # N
    torque_max = m_c * 2 * 1e-7 * m_a / d**3  # N·m
    resultant = math.hypot(f_max, torque_max / p.capsule_radius_m)
    assert resultant < 0.1 * p.mu * p.capsule_mass_kg * p.gravity_m_s2  # the premise
    for mode in ("dma", "crma", "rrma"):
        params = {"mode": mode.upper(), "theta_ar": math.radians(90.0),
                  "alpha": math.radians(10.0), "beta": 0.0, "d": d,
                  "speed": math.radians(360.0)}
        run = run_trial({"mode": mode, "seed": 0, "tube": "phantom", "params": params,
                         "world": {"actuator_moment_Am2": m_a}, "time_limit": 10.0,
                         "stuck_time": 30.0, "record": None})
        # the loop worked (capsule found and tracked, magnet over it, turning) ...
        assert run["reason"] == "timeout" and run["propel_time_s"] > 3.0, run
        assert run["mean_loc_error_mm"] < 2.0
        # ... and the capsule neither slid nor rolled
        assert not run["success"] and abs(run["travelled_mm"]) < 0.01, run
        assert abs(run["true_net_roll_turns"]) < 0.001 and run["peak_twist_deg"] < 0.1


def test_the_table_headers_sit_over_their_numbers():
    """Every header ends where its column's cells end (right-aligned to one width), with
    "—" for a value there is none of."""
    from bench.propulsion import _TABLE_COLUMNS, format_table

    r = {"trials": 5, "success_rate": 0.4, "mean_speed_mm_s": 2.58, "mean_speed_all_mm_s": 1.2,
         "peak_twist_deg": 1234.5, "twist_limit_exceeded_rate": 0.2,
         "mean_abs_net_roll_turns": 29.9, "mean_loc_error_mm": None,
         "mean_heading_error_deg": 3.1, "mean_travelled_mm": 155.0,
         "reasons": {"reached end": 2, "stuck": 3}}
    head, rule, crma, dma = format_table({"crma": r, "dma": {**r, "mean_speed_mm_s": None}}
                                         ).splitlines()
    assert len(rule) == len(head) and set(rule) == {"-"}
    for header, _cell in _TABLE_COLUMNS:
        end = head.index(header) + len(header)
        for row in (crma, dma):
            assert row[end - 1] != " " and row[end] == " ", (header, row)
    assert "—" in dma and "—" in crma and crma.endswith("reached end 2, stuck 3")


def test_max_heading_error_is_against_the_tube_after_5_s_of_propulsion():
    """Contract 19: ``max_heading_error_deg`` is the largest angle between the heading in
    use and the tube's forward tangent at the true capsule position, after the first 5 s
    of propulsion — a reversed heading reads near 180°, one within the first 5 s does not
    count, and the capsule's own axis (turned in a loose lumen) is not the reference."""
    from types import SimpleNamespace

    from core.control_types import ControllerState
    from hardware.sim.trial import HEADING_SETTLE_S, TrialMonitor
    from hardware.sim.world import SimWorld

    def run(headings):
        world = SimWorld(tube="colon155", seed=0)
        mon = TrialMonitor(world)
        for k, h in enumerate(headings):
            world.t = 0.01 * k  # (time only: the monitor reads the world's truth as is)
            snap = SimpleNamespace(estimate=None, state=ControllerState.PROPELLING,
                                   heading=h(world), reason="", travelled_m=0.0,
                                   net_roll_turns=0.0)
            mon.observe(snap)
        return mon.summary(snap, "timeout", len(headings), 400.0)

    tangent = lambda w: w.tube.tangent(float(w.truth().s_m))  # noqa: E731
    n_settle = int(HEADING_SETTLE_S / 0.01)
    along = run([tangent] * (n_settle + 200))
    assert along["max_heading_error_deg"] == pytest.approx(0.0, abs=1e-6)
    reversed_late = run([tangent] * (n_settle + 100) + [lambda w: -tangent(w)] * 5)
    assert reversed_late["max_heading_error_deg"] == pytest.approx(180.0, abs=1e-6)
    reversed_early = run([lambda w: -tangent(w)] * 100 + [tangent] * (n_settle + 100))
    assert reversed_early["max_heading_error_deg"] == pytest.approx(0.0, abs=1e-6)
    # against the capsule's axis it would count (kept as max_heading_axis_error_deg)
    assert reversed_early["max_heading_axis_error_deg"] > 170.0
    tilted = np.array([math.cos(0.3), math.sin(0.3), 0.0])
    expect = math.degrees(math.acos(float(tilted @ tangent(SimWorld(tube="colon155", seed=0)))))
    got = run([lambda w: tilted] * (n_settle + 10))["max_heading_error_deg"]
    assert got == pytest.approx(expect, abs=1e-6)
