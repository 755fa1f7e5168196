"""``rrma-bench autopilot``: mode Auto against each fixed mode and the best fixed mode per case.

A *case* is a simulated world: a tube (``--tubes``) with world seed S + k (sensor errors,
the wall's friction heterogeneity, the seeded intestine's path), and with ``--draws`` a
draw of the estimated tissue parameters of the prior-predictive study (contract 13,
``bench.study``, when it is on this branch). Every mode runs on every case
at the paper's operating point (α = 10°, d = 15 cm, θ_ar = 90°, 360°/s; Auto starts
there), through the whole closed loop of ``rrma-bench propulsion``
(:func:`hardware.sim.trial.trial_system`, scored by its ``TrialMonitor``
against the simulated truth).

A simulated operator answers every pause that asks for one (the stuck rule of a fixed
mode; Auto's "operator needed" after its recovery ladder) by pressing Start, up to
``--max-interventions`` times; each is an *operator intervention*. A run ends at the
tube's end (success), at the time limit, at a fault, or at a pause beyond that number.

The *oracle* is the best fixed mode per case (it knows the tissue): it succeeds where
any fixed mode succeeds, at the speed of the fastest that did (else of the fastest).

Per mode: success fraction (and without intervention), median speed (of the successful
runs, and of all runs), peak tissue twist, |net roll| (the controller's, its largest
over the run), true pole slips (the simulator's lag wraps), operator interventions; for
Auto also its decisions (changes per run) and their cost per tick. The ``targets`` block
checks issue 17's: Auto succeeds on ≥ 90 % of the cases where the oracle does, its
median speed ≥ 1.5 × fixed RRMA's over the same cases, |net roll| under the alarm in
every Auto run, no more pole slips than fixed RRMA, decisions ≤ 0.1 ms a tick.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from bench import propulsion as prop
from core.cli.args import SEED, bounded, emit_report, output_file
from core.recording.messages import autopilot_json
from hardware.sim.trial import TrialMonitor, default_time_limit, trial_system

HELP = "mode Auto vs each fixed mode and the best fixed mode per case (success, speed, twist)"

SEEDS = bounded(1, 200, "seeds", integer=True)
DRAWS = bounded(0, 10000, "draws", integer=True)
INTERVENTIONS = bounded(0, 10, "interventions", integer=True)
FIXED = ("dma", "crma", "rrma")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--modes", default="dma,crma,rrma,auto",
                   help=f"modes among {', '.join(prop.ALLOWED_MODES)} (default: all)")
    p.add_argument("--tubes", default="colon155,phantom",
                   help="comma-separated tube names or files (default colon155,phantom)")
    p.add_argument("--seeds", type=SEEDS, default=5,
                   help=f"world seeds per tube, SEED … SEED+N−1; N in {SEEDS} (default 5)")
    p.add_argument("--seed", type=SEED, default=0, help=f"first world seed, in {SEED}")
    p.add_argument("--draws", type=DRAWS, default=0,
                   help=f"draws of the study's tissue parameters (contract 13) per tube "
                        f"instead of the nominal world, in {DRAWS}; 0: nominal (default)")
    p.add_argument("--max-interventions", type=INTERVENTIONS, default=2,
                   help=f"pauses the simulated operator resumes per run, in {INTERVENTIONS} "
                        "(default 2)")
    p.add_argument("--time-limit", type=prop.TIME_LIMIT_S, default=None, metavar="S",
                   help=f"simulated seconds per run, in {prop.TIME_LIMIT_S} (default: "
                        "rrma-bench propulsion's, 3 × tube length at 1 mm/s)")
    p.add_argument("--jobs", type=prop.JOBS, default=min(2, os.cpu_count() or 1),
                   help=f"worker processes, in {prop.JOBS} (default 2)")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write the results as JSON ('-': stdout)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ------------------------------------------------------------------ one run


def run_case(spec: dict) -> dict:
    """One mode on one case with the simulated operator (module doc); the run's dict:
    propulsion's run fields plus ``interventions``, ``max_abs_net_roll_turns``,
    ``max_abs_true_roll_turns``, ``pole_slips``, and Auto's ``autopilot`` status."""
    from core.control_types import Command, CommandKind, ControllerState

    wall0 = time.perf_counter()
    pspec = {"seed": spec["seed"], "tube": spec["tube"], "world": spec.get("world") or {},
             "params": {"mode": spec["mode"].upper()}, "stuck_time": 30.0}
    with trial_system(pspec) as system:
        world, ctl = system.world, system.controller
        limit = spec.get("time_limit") or default_time_limit(world.tube.length)
        mon = TrialMonitor(world)
        ctl.submit(Command(CommandKind.START, client="rrma-bench"))
        asked = 0
        roll_max = true_max = 0.0
        slips0: int | None = None
        while True:
            snap = system.runner.step()
            reason = mon.observe(snap)
            roll_max = max(roll_max, abs(snap.net_roll_turns))
            true_max = max(true_max, abs(float(mon.truth.roll_rad) - mon.roll0)
                           / (2 * math.pi))
            if slips0 is None and mon.t_prop is not None:
                slips0 = int(mon.truth.pole_slip_count)
            if reason is None and snap.state == ControllerState.PAUSED \
                    and not snap.reason.startswith("paused by"):
                reason = "paused"  # any other pause asks the operator too (twist alarm)
            if reason in ("stuck", "paused", "tumble") and asked < spec["max_interventions"]:
                asked += 1
                ctl.submit(Command(CommandKind.START, client="simulated operator"))
                reason = None
            if reason is None and world.t - mon.t_start >= limit:
                reason = "timeout"
            if reason is not None:
                break
        if reason == "reached end" and mon.t_prop is None:
            reason = "reached end while acquiring"  # dragged through: the mode never ran
        run = {"case": spec["case"], "tube": spec["tube"], "seed": spec["seed"],
               "mode": spec["mode"], "world": pspec["world"],
               **mon.summary(snap, reason, system.runner.ticks, world.params.twist_limit_deg),
               "interventions": asked, "max_abs_net_roll_turns": roll_max,
               "max_abs_true_roll_turns": true_max,
               "net_roll_alarm_turns": float(snap.net_roll_alarm_turns),
               "pole_slips": int(mon.truth.pole_slip_count) - (slips0 or 0),
               "final_params": {"theta_ar_deg": math.degrees(snap.params.theta_ar),
                                "speed_dps": math.degrees(snap.params.speed),
                                "alpha_deg": math.degrees(snap.params.alpha),
                                "d_mm": snap.params.d * 1e3},
               "autopilot": autopilot_json(snap.autopilot),  # as recorded (mm/s, ms)
               "wall_seconds": time.perf_counter() - wall0}
    return run


def _indexed(item):
    i, spec = item
    return i, run_case(spec)


def run_all(specs: list[dict], jobs: int, progress: bool) -> list[dict]:
    from tqdm import tqdm

    out: list[dict | None] = [None] * len(specs)
    with tqdm(total=len(specs), desc="autopilot", unit="run", file=sys.stderr,
              disable=not progress) as bar:
        if jobs <= 1 or len(specs) == 1:
            for i, s in enumerate(specs):
                out[i] = run_case(s)
                bar.update(1)
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(min(jobs, len(specs))) as pool:
                for i, r in pool.imap_unordered(_indexed, list(enumerate(specs))):
                    out[i] = r
                    bar.update(1)
    return out  # type: ignore[return-value]


# ------------------------------------------------------------------ cases and scores


def study_draws(seed: int, n: int) -> list[dict]:
    """``n`` draws of the study's estimated tissue parameters (contract 13)."""
    try:
        from bench import study  # type: ignore[attr-defined]
    except ImportError:
        raise ValueError("--draws: the prior-predictive study (bench.study, "
                         "issue 13) is not on this branch; use --draws 0") from None
    ranges = study.parameter_ranges()
    return [study.draw_params(seed, k, ranges) for k in range(n)]


def build_specs(args, modes: list[str]) -> list[dict]:
    from hardware.sim.tubes import make_tube

    tubes = [t.strip() for t in args.tubes.split(",") if t.strip()]
    if not tubes:
        raise ValueError("--tubes: give at least one tube name")
    for t in tubes:
        if not os.path.splitext(t)[1]:
            try:
                make_tube(t, args.seed)
            except (KeyError, ValueError) as e:
                raise ValueError(f"--tubes: {e}") from None
    draws = study_draws(args.seed, args.draws) if args.draws else None
    specs = []
    for tube in tubes:
        n = args.draws if draws else args.seeds
        for k in range(n):
            case = f"{tube}/{'draw' if draws else 'seed'}{k if draws else args.seed + k}"
            for mode in modes:
                specs.append({"case": case, "tube": tube, "seed": args.seed + k, "mode": mode,
                              "world": draws[k] if draws else {},
                              "time_limit": args.time_limit,
                              "max_interventions": args.max_interventions})
    return specs


def _median(v: list[float]) -> float | None:
    return float(np.median(v)) if v else None


def summarize(runs: list[dict]) -> dict:
    ok = [r for r in runs if r["success"]]
    costs = [r["autopilot"] for r in runs if r.get("autopilot")]
    out = {
        "runs": len(runs),
        "success_rate": len(ok) / len(runs) if runs else 0.0,
        "success_without_intervention_rate":
            sum(r["success"] and r["interventions"] == 0 for r in runs) / max(1, len(runs)),
        "median_speed_mm_s": _median([r["mean_speed_mm_s"] for r in ok]),
        "median_speed_all_mm_s": _median([r["mean_speed_mm_s"] for r in runs]),
        "peak_twist_deg": max((r["peak_twist_deg"] for r in runs), default=0.0),
        "median_peak_twist_deg": _median([r["peak_twist_deg"] for r in runs]),
        "max_abs_net_roll_turns": max((r["max_abs_net_roll_turns"] for r in runs), default=0.0),
        "mean_abs_net_roll_turns": float(np.mean([abs(r["net_roll_turns"]) for r in runs])),
        "pole_slips": int(sum(r["pole_slips"] for r in runs)),
        "interventions": int(sum(r["interventions"] for r in runs)),
        "mean_interventions": float(np.mean([r["interventions"] for r in runs])),
        "reasons": {k: sum(r["reason"].split(":")[0] == k for r in runs)
                    for k in sorted({r["reason"].split(":")[0] for r in runs})},
    }
    if costs:
        out["mean_changes_per_run"] = float(np.mean([c["changes"] for c in costs]))
        out["decision_ms_mean"] = float(np.mean([c["decision_ms_mean"] for c in costs]))
        out["decision_ms_max"] = float(max(c["decision_ms_max"] for c in costs))
        out["decision_ticks_over_0_1ms_fraction"] = float(
            sum(c["decision_ticks_over_0_1ms"] for c in costs)
            / max(1, sum(c["decision_ticks"] for c in costs)))
    return out


def oracle(by_case: dict[str, dict[str, dict]]) -> dict[str, dict]:
    """Per case the best fixed mode (module doc): {case: {mode, success, speed}}."""
    best = {}
    for case, runs in by_case.items():
        fixed = [runs[m] for m in FIXED if m in runs]
        if not fixed:
            continue
        won = [r for r in fixed if r["success"]]
        pick = max(won or fixed, key=lambda r: r["mean_speed_mm_s"])
        best[case] = {"mode": pick["mode"], "success": bool(won),
                      "mean_speed_mm_s": pick["mean_speed_mm_s"]}
    return best


def targets(by_case: dict[str, dict[str, dict]], best: dict[str, dict]) -> dict:
    """Issue 17's targets (module doc), each with its numbers and whether it is met."""
    auto = {c: r["auto"] for c, r in by_case.items() if "auto" in r}
    if not auto:
        return {}
    won = [c for c in best if best[c]["success"] and c in auto]
    both = [c for c in auto if "rrma" in by_case[c]]
    out: dict = {"oracle_success_cases": len(won)}
    if won:
        frac = sum(auto[c]["success"] for c in won) / len(won)
        out["auto_success_where_oracle_succeeds"] = {"value": frac, "target": 0.9,
                                                     "met": frac >= 0.9}
    if both:
        a = _median([auto[c]["mean_speed_mm_s"] for c in both]) or 0.0
        r = _median([by_case[c]["rrma"]["mean_speed_mm_s"] for c in both]) or 0.0
        ratio = a / r if r > 0 else math.inf
        out["median_speed_auto_over_rrma"] = {"auto_mm_s": a, "rrma_mm_s": r, "value": ratio,
                                              "target": 1.5, "met": ratio >= 1.5}
        sa = sum(auto[c]["pole_slips"] for c in both)
        sr = sum(by_case[c]["rrma"]["pole_slips"] for c in both)
        out["pole_slips_auto_vs_rrma"] = {"auto": sa, "rrma": sr, "met": sa <= sr}
    over = [c for c in auto if auto[c]["max_abs_net_roll_turns"]
            > auto[c]["net_roll_alarm_turns"]]
    out["auto_net_roll_under_alarm"] = {"runs_over": len(over), "met": not over,
                                        "max_turns": max(a["max_abs_net_roll_turns"]
                                                         for a in auto.values())}
    costs = [a["autopilot"] for a in auto.values() if a.get("autopilot")]
    if costs:
        mean = float(np.mean([c["decision_ms_mean"] for c in costs]))
        out["decision_ms_per_tick"] = {"mean": mean, "target": 0.1, "met": mean <= 0.1}
    return out


def format_table(results: dict, best_summary: dict, title: str) -> str:
    def f(v, fmt="6.2f"):
        return "—" if v is None else format(v, fmt)

    head = (f"{'mode':<7}{'runs':>5}{'success':>9}{'no help':>9}{'speed mm/s':>11}"
            f"{'(all)':>7}{'twist° max':>11}{'|roll| max':>11}{'slips':>7}{'asks':>6}  reasons")
    lines = [title, head, "-" * len(head)]
    for mode, r in results.items():
        lines.append(
            f"{mode.upper():<7}{r['runs']:>5}{r['success_rate'] * 100:>8.0f}%"
            f"{r['success_without_intervention_rate'] * 100:>8.0f}%"
            f"{f(r['median_speed_mm_s'], '11.2f'):>11}{f(r['median_speed_all_mm_s'], '7.2f'):>7}"
            f"{r['peak_twist_deg']:>11.0f}{r['max_abs_net_roll_turns']:>11.2f}"
            f"{r['pole_slips']:>7d}{r['interventions']:>6d}  "
            + ", ".join(f"{k} {n}" for k, n in r["reasons"].items()))
    b = best_summary
    lines.append(f"{'ORACLE':<7}{b['cases']:>5}{b['success_rate'] * 100:>8.0f}%"
                 f"{'':>9}{f(b['median_speed_mm_s'], '11.2f'):>11}  (best fixed mode per case:"
                 f" {', '.join(f'{k} {n}' for k, n in b['picked'].items())})")
    return "\n".join(lines)


def run(args) -> int:
    modes = prop.parse_modes(args.modes)
    specs = build_specs(args, modes)
    wall0 = time.perf_counter()
    runs = run_all(specs, args.jobs, not args.no_progress)
    wall = time.perf_counter() - wall0
    results = {m: summarize([r for r in runs if r["mode"] == m]) for m in modes}
    tubes = sorted({r["tube"] for r in runs})
    per_tube = {t: {m: summarize([r for r in runs if r["mode"] == m and r["tube"] == t])
                    for m in modes} for t in tubes}
    by_case: dict[str, dict[str, dict]] = {}
    for r in runs:
        by_case.setdefault(r["case"], {})[r["mode"]] = r
    best = oracle(by_case)
    won = [b for b in best.values() if b["success"]]
    best_summary = {"cases": len(best),
                    "success_rate": len(won) / len(best) if best else 0.0,
                    "median_speed_mm_s": _median([b["mean_speed_mm_s"] for b in won]),
                    "picked": {m: sum(b["mode"] == m for b in best.values())
                               for m in FIXED if any(b["mode"] == m for b in best.values())}}
    out = {"tool": "rrma-bench autopilot", "tubes": args.tubes, "seed": args.seed,
           "seeds": args.seeds, "draws": args.draws,
           "max_interventions": args.max_interventions,
           "operating_point": {"theta_ar_deg": 90.0, "alpha_deg": 10.0, "d_mm": 150.0,
                               "speed_dps": 360.0},
           "results": results, "results_by_tube": per_tube,
           "oracle": {"summary": best_summary, "cases": best},
           "targets": targets(by_case, best),
           "targets_by_tube": {t: targets({c: v for c, v in by_case.items()
                                           if c.startswith(t + "/")}, best) for t in tubes},
           "runs": runs,
           "sim_seconds": float(sum(r["sim_seconds"] for r in runs)),
           "wall_seconds": wall}
    table = format_table(results, best_summary,
                         f"rrma-bench autopilot — {args.tubes}, "
                         + (f"{args.draws} draws" if args.draws else
                            f"seeds {args.seed}..{args.seed + args.seeds - 1}")
                         + f", ≤ {args.max_interventions} operator interventions a run")
    if len(tubes) > 1:
        for t in tubes:
            sub = {c: b for c, b in best.items() if c.startswith(t + "/")}
            won_t = [b for b in sub.values() if b["success"]]
            table += "\n\n" + format_table(per_tube[t], {
                "cases": len(sub), "success_rate": len(won_t) / max(1, len(sub)),
                "median_speed_mm_s": _median([b["mean_speed_mm_s"] for b in won_t]),
                "picked": {m: sum(b["mode"] == m for b in sub.values()) for m in FIXED
                           if any(b["mode"] == m for b in sub.values())}}, f"tube {t}")
    table += "\ntargets: " + json.dumps({k: v.get("met", v) if isinstance(v, dict) else v
                                         for k, v in out["targets"].items()})
    table += f"\nsimulated {out['sim_seconds']:.0f} s in {wall:.0f} s wall"
    emit_report(table, out, args.json)
    return 0
