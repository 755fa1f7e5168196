"""``rrma-bench autopilot``: the oracle and the targets on runs whose answer is known, the
simulated operator's interventions, and one short run through the CLI."""

from __future__ import annotations

import json

import pytest

from bench.autopilot import oracle, summarize, targets
from bench.cli import main as bench_main


def _run(mode, success, speed, slips=0, roll=0.2, interventions=0, case="c"):
    return {"case": case, "mode": mode, "success": success, "mean_speed_mm_s": speed,
            "pole_slips": slips, "max_abs_net_roll_turns": roll, "net_roll_alarm_turns": 3.0,
            "interventions": interventions, "peak_twist_deg": 20.0, "net_roll_turns": roll,
            "reason": "reached end" if success else "stuck",
            "autopilot": ({"changes": 4, "decision_ms_mean": 0.01, "decision_ms_max": 0.05,
                           "decision_ticks": 100, "decision_ticks_over_0_1ms": 0}
                          if mode == "auto" else None)}


def _cases():
    return {
        # the oracle takes the fastest fixed mode that succeeded (CRMA here, not RRMA)
        "a": {"dma": _run("dma", False, 0.0), "crma": _run("crma", True, 2.0),
              "rrma": _run("rrma", True, 1.0), "auto": _run("auto", True, 3.0, slips=1)},
        # no fixed mode succeeds: the oracle fails, at the fastest one's speed
        "b": {"dma": _run("dma", False, 0.0), "crma": _run("crma", False, 0.3),
              "rrma": _run("rrma", False, 0.1, slips=2), "auto": _run("auto", True, 0.9)},
        # Auto fails where the oracle succeeds, and its net roll passed the alarm
        "c": {"dma": _run("dma", True, 0.5), "crma": _run("crma", False, 0.2),
              "rrma": _run("rrma", False, 0.1), "auto": _run("auto", False, 0.2, roll=3.5)},
    }


def test_oracle_is_the_best_fixed_mode_per_case():
    best = oracle(_cases())
    assert best["a"] == {"mode": "crma", "success": True, "mean_speed_mm_s": 2.0}
    assert best["b"] == {"mode": "crma", "success": False, "mean_speed_mm_s": 0.3}
    assert best["c"] == {"mode": "dma", "success": True, "mean_speed_mm_s": 0.5}


def test_targets_from_known_runs():
    cases = _cases()
    t = targets(cases, oracle(cases))
    assert t["oracle_success_cases"] == 2
    assert t["auto_success_where_oracle_succeeds"]["value"] == pytest.approx(0.5)
    assert not t["auto_success_where_oracle_succeeds"]["met"]
    speed = t["median_speed_auto_over_rrma"]  # medians over all three cases: 0.9 / 0.1
    assert (speed["auto_mm_s"], speed["rrma_mm_s"]) == (0.9, 0.1)
    assert speed["value"] == pytest.approx(9.0) and speed["met"]
    assert t["pole_slips_auto_vs_rrma"] == {"auto": 1, "rrma": 2, "met": True}
    assert t["auto_net_roll_under_alarm"]["runs_over"] == 1
    assert not t["auto_net_roll_under_alarm"]["met"]
    assert t["decision_ms_per_tick"]["met"]


def test_summary_counts_interventions_and_successes_without_help():
    runs = [_run("auto", True, 1.0), _run("auto", True, 3.0, interventions=2),
            _run("auto", False, 0.1, interventions=1)]
    s = summarize(runs)
    assert s["success_rate"] == pytest.approx(2 / 3)
    assert s["success_without_intervention_rate"] == pytest.approx(1 / 3)
    assert s["median_speed_mm_s"] == pytest.approx(2.0)  # of the successful runs
    assert s["interventions"] == 3 and s["reasons"] == {"reached end": 2, "stuck": 1}


def test_cli_short_run_scores_rrma_and_auto(tmp_path, capsys):
    out = tmp_path / "ap.json"
    rc = bench_main(["autopilot", "--tubes", "colon155", "--seeds", "1", "--modes",
                     "rrma,auto", "--time-limit", "12", "--jobs", "1", "--no-progress",
                     "--json", str(out)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert [r["mode"] for r in d["runs"]] == ["rrma", "auto"]
    assert all(r["reason"] == "timeout" and not r["success"] for r in d["runs"])
    auto = d["runs"][1]
    assert auto["autopilot"]["decision_ticks"] > 0
    ratio = d["targets"]["median_speed_auto_over_rrma"]
    assert ratio["auto_mm_s"] == pytest.approx(auto["mean_speed_mm_s"])
    assert d["oracle"]["cases"]["colon155/seed0"]["mode"] == "rrma"
    assert "AUTO" in capsys.readouterr().out


def test_cli_rejects_an_unknown_tube(capsys):
    assert bench_main(["autopilot", "--tubes", "nowhere", "--seeds", "1"]) == 2
    assert "--tubes" in capsys.readouterr().err
