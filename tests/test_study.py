"""rrma-bench study (contract 13): draws from (seed, k) alone, resumption from runs.jsonl,
rank sensitivities against a known answer, and the Dask study equal to a serial one."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from bench import cli as bench
from bench import study
from hardware.sim import params as world_params

#: a small table of existing WorldParams fields, until the tissue model states its ranges
RANGES = {"mu": (0.003, 0.03, "log"), "mu_variation": (0.1, 0.3, "linear")}


@pytest.fixture
def ranges(monkeypatch):
    monkeypatch.setattr(world_params, "estimated_ranges", lambda: dict(RANGES), raising=False)
    return RANGES


def _fake_trial(spec: dict) -> dict:
    """A closed-loop run's result as a known function of the draw: speed falls with μ for
    DMA and rises with it for RRMA; DMA succeeds only for μ < 0.01; nothing else counts."""
    mu = spec["world"]["mu"]
    mode = spec["params"]["mode"].lower()
    speed = 1e-4 / mu**2 if mode == "dma" else 1e3 * mu
    ok = mode == "rrma" or mu < 0.01
    return {"success": ok, "mean_speed_mm_s": speed, "peak_twist_deg": 1.0,
            "travelled_mm": 10 * speed, "reason": "reached end" if ok else "stuck",
            "twist_limit_exceeded": False, "sim_seconds": 1.0, "cpu_seconds": 0.0,
            "wall_seconds": 0.0}


def _study(tmp_path, *extra, out="out") -> tuple[int, dict | None]:
    path = tmp_path / "study.json"
    if path.exists():
        path.unlink()
    rc = bench.main(["study", "--no-progress", "--tube", "phantom", "--out",
                     str(tmp_path / out), "--json", str(path), *extra])
    return rc, json.loads(path.read_text()) if path.exists() else None


def test_draws_depend_only_on_seed_and_index(ranges):
    a = [study.draw_params(5, k, ranges) for k in range(400)]
    # the same draw k whatever else is drawn, and per parameter whatever else is in the table
    assert study.draw_params(5, 123, ranges) == a[123]
    alone = study.draw_params(5, 123, {"mu": ranges["mu"]})
    assert alone["mu"] == a[123]["mu"]
    assert study.draw_params(6, 123, ranges) != a[123]
    mu = np.array([d["mu"] for d in a])
    var = np.array([d["mu_variation"] for d in a])
    assert mu.min() >= 0.003 and mu.max() <= 0.03 and var.min() >= 0.1 and var.max() <= 0.3
    # log-uniform over the decade: about half the draws below the geometric middle; uniform:
    # about half below the arithmetic one
    assert abs(np.mean(mu < math.sqrt(0.003 * 0.03)) - 0.5) < 0.1
    assert abs(np.mean(var < 0.2) - 0.5) < 0.1


def test_parameter_ranges_are_checked(monkeypatch):
    monkeypatch.delattr(world_params, "estimated_ranges", raising=False)
    with pytest.raises(ValueError, match="estimated_ranges"):
        study.parameter_ranges()
    for bad, msg in [({"nope": (1, 2, "linear")}, "not a WorldParams field"),
                     ({"mu": (0.0, 0.1, "log")}, "lo > 0"),
                     ({"mu": (0.1, 0.01, "linear")}, "lo <= hi"),
                     ({"mu": (0.01, 0.1, "cubic")}, "log'|'linear")]:
        monkeypatch.setattr(world_params, "estimated_ranges", lambda b=bad: b, raising=False)
        with pytest.raises(ValueError, match=msg):
            study.parameter_ranges()
    # (lo, hi) alone: log where the range spans a decade
    monkeypatch.setattr(world_params, "estimated_ranges",
                        lambda: {"mu": (0.001, 0.05), "mu_variation": (0.1, 0.3)}, raising=False)
    assert study.parameter_ranges() == {"mu": (0.001, 0.05, "log"),
                                        "mu_variation": (0.1, 0.3, "linear")}


def test_sensitivities_winner_and_summary_of_a_known_answer(tmp_path, ranges, monkeypatch):
    monkeypatch.setattr(study.sim_trial, "run_trial", _fake_trial)
    rc, d = _study(tmp_path, "--draws", "40", "--modes", "dma,rrma", "--scheduler", "serial",
                   "--plot", str(tmp_path / "study.png"))
    assert rc == 0 and d["executor"] == "serial" and d["n_draws"] == 40
    mus = [x["params"]["mu"] for x in d["draws"]]
    dma_ok = sum(m < 0.01 for m in mus) / 40
    assert d["summary"]["dma"]["success_rate"] == pytest.approx(dma_ok)
    assert d["summary"]["rrma"]["success_rate"] == 1.0
    assert d["summary"]["dma"]["median_speed_mm_s"] == pytest.approx(
        float(np.median([1e-4 / m**2 for m in mus])))
    sens = d["sensitivities"]
    assert sens["speed"]["dma"]["rho"]["mu"]["rho"] == pytest.approx(-1.0)
    assert sens["speed"]["rrma"]["rho"]["mu"]["rho"] == pytest.approx(1.0)
    assert sens["speed"]["dma"]["strongest"] == "mu"
    assert sens["success"]["rrma"]["rho"]["mu"] is None  # always succeeds: undefined
    assert sens["success"]["dma"]["rho"]["mu"]["rho"] < -0.8
    # the winner: both succeed below μ = 0.01 and the faster wins (DMA below μ ≈ 0.0046);
    # above, RRMA alone succeeds
    for x in d["draws"]:
        mu = x["params"]["mu"]
        fast = "dma" if 1e-4 / mu**2 > 1e3 * mu else "rrma"
        assert x["winner"] == (fast if mu < 0.01 else "rrma")
    assert 0 < d["summary"]["dma"]["win_rate"] < d["summary"]["dma"]["success_rate"]
    assert sens["wins"]["rrma"]["strongest"] == "mu"
    assert sens["speed_difference"]["dma-rrma"]["rho"]["mu"]["rho"] == pytest.approx(-1.0)
    assert (tmp_path / "study.png").stat().st_size > 0
    # the draws the measured friction band admits (F/N of a 1.5–2 N sled at 1–5 mm/s in
    # 0.0004–0.054): recomputed here from the slip law's closed form, draw by draw
    band = d["in_cof_band"]
    inside = []
    for x in d["draws"]:
        p = world_params.WorldParams(mu=x["params"]["mu"])
        cof = [p.axial_resistance_N(v, n) / n for v in (1e-3, 3e-3, 5e-3) for n in (1.5, 2.0)]
        if 0.0004 <= min(cof) and max(cof) <= 0.054:
            inside.append(x["params"]["mu"])
    assert 0 < band["draws"] == len(inside) and band["fraction"] == len(inside) / 40
    assert band["dma"]["success_rate"] == pytest.approx(sum(m < 0.01 for m in inside)
                                                        / len(inside))
    assert band["rrma"]["median_speed_mm_s"] == pytest.approx(float(np.median(
        [1e3 * m for m in inside])))


def test_a_rerun_resumes_from_the_finished_runs(tmp_path, ranges, monkeypatch):
    calls = []
    monkeypatch.setattr(study.sim_trial, "run_trial", lambda s: calls.append(s) or _fake_trial(s))
    args = ["--modes", "dma,rrma", "--scheduler", "serial", "--seed", "3"]
    rc, first = _study(tmp_path, "--draws", "2", *args)
    assert rc == 0 and len(calls) == 4 and first["runs_resumed"] == 0
    runs_file = tmp_path / "out" / study.RUNS_FILE
    with open(runs_file, "a") as fh:  # a run cut short by a kill
        fh.write('{"draw": 2, "mode": "dm')
    calls.clear()
    rc, more = _study(tmp_path, "--draws", "3", *args)
    assert rc == 0 and more["runs_resumed"] == 4 and more["runs_computed"] == 2
    assert [c["seed"] for c in calls] == [5, 5]  # draw 2 alone, world seed 3 + 2
    assert more["draws"][:2] == first["draws"]
    calls.clear()
    rc, again = _study(tmp_path, "--draws", "3", *args)  # all finished: nothing runs
    assert rc == 0 and calls == [] and again["runs_computed"] == 0
    assert again["draws"] == more["draws"]
    # other settings are not the same runs: nothing resumed
    calls.clear()
    rc, other = _study(tmp_path, "--draws", "2", "--time-limit", "9", *args)
    assert rc == 0 and other["runs_resumed"] == 0 and len(calls) == 4


def test_a_failed_run_keeps_the_others_for_a_rerun(tmp_path, ranges, monkeypatch, capsys):
    def flaky(spec):
        if spec["seed"] == 1 and spec["params"]["mode"] == "RRMA":
            raise ArithmeticError("boom")
        return _fake_trial(spec)

    monkeypatch.setattr(study.sim_trial, "run_trial", flaky)
    rc, d = _study(tmp_path, "--draws", "2", "--modes", "dma,rrma", "--scheduler", "serial")
    assert rc == 1 and d is None
    assert "1 of 4 runs failed" in capsys.readouterr().err
    assert len((tmp_path / "out" / study.RUNS_FILE).read_text().splitlines()) == 3
    monkeypatch.setattr(study.sim_trial, "run_trial", _fake_trial)
    rc, d = _study(tmp_path, "--draws", "2", "--modes", "dma,rrma", "--scheduler", "serial")
    assert rc == 0 and d["runs_resumed"] == 3 and d["runs_computed"] == 1


@pytest.mark.parametrize("argv, flag", [
    (["--draws", "0"], "--draws"),
    (["--draws", "1e9"], "--draws"),
    (["--scheduler", "http://x:1"], "--scheduler"),
    (["--scheduler", "tcp://x:70000"], "--scheduler"),
    (["--workers", "1000"], "--workers"),
    (["--workers", "1", "--scheduler", "tcp://127.0.0.1:8786"], "--workers"),
    (["--modes", "dma,helical"], "--modes"),
    (["--plot", "/nonexistent-rrma/x.png"], "--plot"),
    (["--out", __file__], "--out"),
    (["--seed", "4294967295", "--draws", "2"], "--seed"),
])
def test_bad_flags_exit_2_naming_the_flag(argv, flag, ranges, capsys):
    assert bench.main(["study", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1


def test_the_dask_study_gives_the_serial_numbers(tmp_path):
    """Closed loop on the phantom (6 s: acquisition, then a few seconds of propulsion), two
    draws of every estimated tissue parameter × two modes, on a LocalCluster and in this
    process: the same draws, run for run."""
    common = ["--draws", "2", "--modes", "rrma,dma", "--seed", "11", "--time-limit", "6"]
    workers = str(min(2, os.cpu_count() or 1))
    rc, dask = _study(tmp_path, *common, "--workers", workers, out="dask")
    assert rc == 0
    rc, serial = _study(tmp_path, *common, "--scheduler", "serial", out="serial")
    assert rc == 0
    assert dask["executor"] == "dask" and dask["workers"] == int(workers)
    assert dask["threads"] == int(workers)  # processes, one thread each
    assert serial["executor"] == "serial"
    assert dask["draws"] == serial["draws"]
    assert dask["summary"] == serial["summary"]
    for x in dask["draws"]:
        assert set(x["params"]) == set(world_params.estimated_ranges())
        for mode in ("rrma", "dma"):
            run = x[mode]
            assert isinstance(run["success"], bool)
            assert isinstance(run["mean_speed_mm_s"], float)
            assert isinstance(run["peak_twist_deg"], float)
    # the phantom moves the capsule within the 6 s, so the numbers compared are not zeros
    assert max(x["rrma"]["travelled_mm"] for x in dask["draws"]) > 10.0
    for mode in ("rrma", "dma"):
        assert set(dask["summary"][mode]) >= {"success_rate", "median_speed_mm_s"}
    for k in ("wall_seconds", "workers", "load_average", "sensitivities"):
        assert k in dask


def test_every_estimated_parameter_is_drawn_on_its_scale():
    """The study draws every ranged tissue figure of WorldParams, log-uniformly where the
    range spans a decade (the film coefficient 0.3–10 N·s/m, the creep time 10–100 s),
    uniformly otherwise (μ 0.01–0.05), and every draw is a valid world."""
    ranges = study.parameter_ranges()
    assert ranges == world_params.estimated_ranges() and len(ranges) >= 20
    assert ranges["film_coefficient_N_s_m"] == (0.05, 50.0, "log")
    assert ranges["wall_modulus_Pa"] == (0.18e6, 2.0e6, "log")
    assert ranges["segment_end_condition"] == (0.0, 2.0, "linear")
    assert ranges["bench_friction"] == (0.1, 0.5, "linear")
    assert "twist_creep_s" not in ranges  # no Burgers creep (issue 23)
    assert ranges["mu"] == (0.01, 0.05, "linear")
    draws = [study.draw_params(0, k, ranges) for k in range(300)]
    for name, (lo, hi, scale) in ranges.items():
        v = np.array([d[name] for d in draws])
        assert lo <= v.min() and v.max() <= hi
        mid = math.sqrt(lo * hi) if scale == "log" else 0.5 * (lo + hi)
        assert abs(np.mean(v < mid) - 0.5) < 0.1, name  # half below the scale's middle
    world_params.WorldParams(**draws[0])


def test_the_open_loop_study_on_dask_equals_serial_and_moves_the_capsule(tmp_path):
    """--loop open: the world alone (no localization); on the phantom RRMA moves the capsule
    centimetres in 8 s on every draw, DMA less; Dask and serial agree run for run."""
    common = ["--draws", "3", "--modes", "rrma,dma", "--seed", "2", "--time-limit", "8",
              "--loop", "open"]
    rc, dask = _study(tmp_path, *common, "--workers", "1", out="dask")
    assert rc == 0 and dask["loop"] == "open" and dask["executor"] == "dask"
    rc, serial = _study(tmp_path, *common, "--scheduler", "serial", out="serial")
    assert rc == 0
    assert dask["draws"] == serial["draws"]
    for x in dask["draws"]:
        assert x["rrma"]["travelled_mm"] > 10.0
        assert x["rrma"]["travelled_mm"] > x["dma"]["travelled_mm"]
        assert x["rrma"]["reason"] == "timeout"  # 8 s: not through the 300 mm phantom


def test_the_open_loop_run_is_rrma_bench_sims_world(tmp_path):
    """open_loop_trial on the nominal world is the open loop of rrma-bench sim: the same
    distance in the same simulated time."""
    from bench.sim import run as sim_run

    spec = {"mode": "rrma", "seed": 0, "tube": "colon155", "world": {}, "time_limit": 3.0,
            "stuck_time": 30.0, "loop": "open",
            "params": {"mode": "RRMA", "theta_ar": math.pi / 2, "alpha": math.radians(10.0),
                       "beta": 0.0, "d": 0.15, "speed": 2 * math.pi}}
    run = study.open_loop_trial(spec)
    out = tmp_path / "sim.json"
    import argparse

    from bench.sim import add_arguments
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert sim_run(p.parse_args(["--tube", "colon155", "--duration", "3", "--no-sensors",
                                 "--no-progress", "--json", str(out)])) == 0
    ref = json.loads(out.read_text())
    assert run["sim_seconds"] == pytest.approx(ref["sim_seconds"])
    assert run["travelled_mm"] == pytest.approx(ref["travelled_mm"], rel=1e-12)
    assert run["peak_twist_deg"] == pytest.approx(ref["peak_twist_deg"], rel=1e-12)


def test_a_study_on_a_running_scheduler_by_its_tcp_address(tmp_path):
    """--scheduler tcp://HOST:PORT: the study connects to a running scheduler (here a
    LocalCluster's, one worker process) and gets the serial numbers; the cluster is left
    running (it is not the study's to close)."""
    from dask.distributed import LocalCluster

    common = ["--draws", "2", "--modes", "rrma", "--seed", "4", "--time-limit", "3",
              "--loop", "open"]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address="127.0.0.1:0") as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://")
        rc, remote = _study(tmp_path, *common, "--scheduler", address, out="remote")
        assert rc == 0 and remote["executor"] == "dask" and remote["workers"] == 1
        assert remote["scheduler"] == address
        assert cluster.scheduler_info["workers"]  # still up
    rc, serial = _study(tmp_path, *common, "--scheduler", "serial", out="serial")
    assert rc == 0 and remote["draws"] == serial["draws"]
