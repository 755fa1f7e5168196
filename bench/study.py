"""``rrma-bench study``: the prior-predictive study on Dask (contract 13).

Draw k of the estimated tissue parameters (``hardware.sim.params.estimated_ranges()``:
name → (lo, hi, "log"|"linear"), log-uniform or uniform on [lo, hi]) is made from
(``--seed``, k) alone — each parameter from its own stream seeded by (SEED, k, the
name's CRC-32), so adding a parameter or changing ``--draws`` leaves the other draws as
they were — and never from the scheduling. Every mode runs once on every draw: the
closed loop of ``rrma-bench propulsion`` (:func:`hardware.sim.trial.run_trial`,
same scoring) with ``spec["world"]`` = the draw and world seed SEED + k (the same sensor
errors and wall heterogeneity for every mode of a draw), at the paper's operating point
unless the flags say otherwise. One draw alone is
``rrma-bench propulsion --seed SEED+k --trials 1 --set NAME=VALUE …``.
``--loop open`` runs the world alone instead (:func:`open_loop_trial`: the actuator kept
at the operating point over the *true* capsule, as ``rrma-bench sim``; no sensors, no
localization, no controller): the tissue's part of the outcome, at a tenth of the cost;
it ends at the tube's end (success), at the time limit, or with less than 5 mm of
progress in ``--stuck-time-s`` (the controller's stuck rule).

Runs go to Dask (``dask.distributed``): a LocalCluster of ``--workers`` processes with one
thread each by default, or the scheduler at ``--scheduler tcp://HOST:PORT`` (its workers
need this project installed); ``--scheduler serial`` runs them in this process, without
Dask. Each finished run is appended as one JSON line to ``--out DIR``/runs.jsonl; a rerun
with the same settings takes every run whose line matches its spec (seed, draw, mode,
tube, operating point, limits) and the nominal WorldParams, and computes only the rest.

JSON (contract 13; SI unless the key says otherwise): ``executor``, ``draws`` (list:
``draw``, ``seed``, ``params``, per mode {``success``, ``mean_speed_mm_s``,
``peak_twist_deg``, ``travelled_mm``, ``reason``}, ``winner``), ``summary`` → mode →
{``success_rate``, ``median_speed_mm_s`` (over all draws), …}, ``in_cof_band`` (the same
over the draws whose friction per unit load lies in the measured band:
:func:`cof_band_summary`), ``sensitivities``
(Spearman rank correlations of every parameter with each mode's speed and success, with
which mode wins and with the speed difference of each pair of modes), ``wall_seconds``,
``workers``, ``load_average``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import sys
import time
import uuid
import zlib
from collections.abc import Callable, Iterator

import numpy as np

from bench import propulsion as prop
from core.cli.args import (
    SEED,
    SEED_MAX,
    bounded,
    emit_report,
    operator_range,
    output_dir,
    output_file,
)
from hardware.sim import trial as sim_trial

HELP = ("prior-predictive study on Dask: draws of the estimated tissue parameters × modes "
        "→ success, speed, rank sensitivities (contract 13)")

#: draws: 10 000 × 3 modes at ≈ 2 CPU-s a run ≈ 8 h on 2 cores; more wants a cluster anyway
DRAWS = bounded(1, 10000, "draws", integer=True)
#: LocalCluster worker processes: more than this machine's CPUs only adds contention
WORKERS = bounded(1, max(1, os.cpu_count() or 1), "processes", integer=True)
#: the file of finished runs in --out, one JSON object a line
RUNS_FILE = "runs.jsonl"
#: per-run fields a draw keeps for each mode
RUN_FIELDS = ("success", "mean_speed_mm_s", "peak_twist_deg", "travelled_mm", "reason",
              "twist_limit_exceeded", "sim_seconds")
#: the LocalCluster's scheduler HTTP endpoint (metrics; the dashboard needs bokeh): any
#: free loopback port, so that two studies (or another session's Dask) never collide on
#: the default 8787
_NO_FIXED_PORT = "127.0.0.1:0"
#: what each run simulates (see the module doc)
LOOPS = ("closed", "open")
#: the open loop's stuck rule: less than this progress (m) in --stuck-time-s (the
#: controller's ``min_progress``, core.controller.config)
OPEN_LOOP_MIN_PROGRESS_M = 0.005
_ADDRESS = re.compile(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):(\d{1,5})")


def scheduler_address(text: str) -> str:
    """argparse ``type`` of --scheduler: ``local``, ``serial`` or ``tcp://HOST:PORT``."""
    t = str(text).strip()
    if t in ("local", "serial"):
        return t
    m = _ADDRESS.fullmatch(t)
    if m is None or not 0 < int(m.group(3)) <= 65535:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not 'local', 'serial' or a scheduler address tcp://HOST:PORT "
            "(tls:// too; port 1–65535)")
    return t


scheduler_address.__name__ = "scheduler address"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--draws", type=DRAWS, default=300,
                   help=f"parameter draws, in {DRAWS} (default 300)")
    p.add_argument("--modes", default="dma,crma,rrma",
                   help=f"comma-separated modes among {', '.join(prop.ALLOWED_MODES)}, each "
                        "run on every draw (any case; default dma,crma,rrma)")
    p.add_argument("--seed", type=SEED, default=0,
                   help=f"draw k: parameters from (SEED, k), world seed SEED+k; in {SEED}")
    p.add_argument("--scheduler", type=scheduler_address, default="local", metavar="ADDRESS",
                   help="local (a LocalCluster on this machine, default), tcp://HOST:PORT "
                        "(a running `dask scheduler`) or serial (this process, no Dask)")
    p.add_argument("--workers", type=WORKERS, default=None,
                   help=f"LocalCluster worker processes (one thread each), in {WORKERS} "
                        "(default: every core)")
    p.add_argument("--tube", default="colon155",
                   help="tube name of hardware.sim.tubes or a tube file (default colon155)")
    p.add_argument("--loop", choices=LOOPS, default="closed", type=str.lower,
                   help="closed: rrma-bench propulsion's closed loop (array → localization → "
                        "controller; default); open: the world alone, the actuator over the "
                        "true capsule (rrma-bench sim), ~10x cheaper")
    p.add_argument("--time-limit", type=prop.TIME_LIMIT_S, default=None, metavar="S",
                   help=f"simulated seconds per run, in {prop.TIME_LIMIT_S} (default: "
                        "rrma-bench propulsion's, 3 × tube length at 1 mm/s)")
    p.add_argument("--stuck-time-s", type=prop.STUCK_TIME_S, default=30.0,
                   help=f"no 5 mm of progress for this long ends a run, in "
                        f"{prop.STUCK_TIME_S} (default 30)")
    for flag, field, default, what in prop._OPERATOR_FLAG_HELP:
        rng = operator_range(field)
        p.add_argument(flag, type=rng, default=default,
                       help=f"operating point: {what} in {rng} (default {default:g})")
    p.add_argument("--out", default="study_out", metavar="DIR", type=output_dir(),
                   help=f"folder of {RUNS_FILE} (one line per finished run; a rerun resumes "
                        "from it); created if missing (default study_out)")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write the study as JSON ('-': stdout); its directory must exist")
    p.add_argument("--plot", metavar="PNG", default=None, type=output_file(),
                   help="figure: success per mode, speed distributions, sensitivities")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ------------------------------------------------------------------ the draws


def parameter_ranges() -> dict[str, tuple[float, float, str]]:
    """The estimated parameters' ranges from the tissue model, checked: name (a WorldParams
    field) → (lo, hi, "log"|"linear"); a range given as (lo, hi) alone is log where it
    spans a decade (hi ≥ 10·lo > 0), else linear. ValueError names a bad entry."""
    from hardware.sim import params as world_params

    source = getattr(world_params, "estimated_ranges", None)
    if source is None:
        raise ValueError("hardware.sim.params.estimated_ranges() is missing: the tissue model "
                         "states no parameter ranges to draw from")
    fields = {f.name for f in dataclasses.fields(world_params.WorldParams)}
    out = {}
    for name, rng in sorted(source().items()):
        lo, hi = float(rng[0]), float(rng[1])
        scale = rng[2] if len(rng) > 2 else ("log" if 0 < lo and hi >= 10 * lo else "linear")
        where = f"estimated_ranges()[{name!r}] = {rng!r}"
        if name not in fields:
            raise ValueError(f"{where}: not a WorldParams field")
        if scale not in ("log", "linear") or not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{where}: expected (lo, hi, 'log'|'linear'), finite")
        if not lo <= hi or (scale == "log" and lo <= 0):
            raise ValueError(f"{where}: needs lo <= hi (and lo > 0 when log)")
        out[name] = (lo, hi, scale)
    if not out:
        raise ValueError("estimated_ranges() is empty: nothing to draw")
    return out


def draw_params(seed: int, k: int, ranges: dict[str, tuple[float, float, str]]) -> dict:
    """Draw k: every parameter from its own stream seeded by (seed, k, CRC-32 of its name)."""
    out = {}
    for name, (lo, hi, scale) in ranges.items():
        u = float(np.random.default_rng([seed, k, zlib.crc32(name.encode())]).random())
        if scale == "log":
            out[name] = float(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))))
        else:
            out[name] = float(lo + u * (hi - lo))
    return out


def model_fingerprint() -> str:
    """A hash of the nominal WorldParams: resumed runs must come from the same nominal model."""
    from hardware.sim.params import WorldParams

    text = json.dumps(dataclasses.asdict(WorldParams()), sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def build_tasks(args, modes: list[str], ranges) -> list[dict]:
    """One task per draw and mode, draw-major: {draw, mode, model, spec (run_trial's)}."""
    from hardware.sim.params import WorldParams

    model, nominal = model_fingerprint(), WorldParams()
    tasks = []
    for k in range(args.draws):
        params = draw_params(args.seed, k, ranges)
        try:
            nominal.replace(**params)
        except ValueError as e:
            raise ValueError(f"draw {k} ({params}) is not a valid world: {e}") from None
        for mode in modes:
            spec = {"mode": mode, "seed": args.seed + k, "tube": args.tube,
                    "params": prop.operator_params(args, mode), "world": params,
                    "time_limit": args.time_limit, "stuck_time": args.stuck_time_s,
                    "record": None, "can": "inline", "loop": getattr(args, "loop", "closed")}
            tasks.append({"draw": k, "mode": mode, "model": model, "spec": spec})
    return tasks


def task_id(task: dict) -> str:
    """The identity of a task (what a resumed line must match): its spec and the model."""
    return json.dumps({"model": task["model"], "spec": task["spec"]}, sort_keys=True)


def run_task(task: dict) -> dict:
    """One task's line of runs.jsonl: the task and its run (executes on a Dask worker)."""
    spec = task["spec"]
    trial = open_loop_trial if spec.get("loop") == "open" else sim_trial.run_trial
    return {**task, "run": trial(spec)}


def open_loop_trial(spec: dict) -> dict:
    """One open-loop run of ``spec`` (run_trial's keys; the operating point from
    ``params``): the world alone, no sensors, the actuator kept at (α, β, d) over the true
    capsule and the motor on the mode's schedule (:class:`hardware.sim.world.OpenLoop`),
    from the tube's start; the result has run_trial's scoring keys."""
    from core.schedules import Mode, ScheduleParams
    from hardware.sim.params import WorldParams
    from hardware.sim.world import OpenLoop, SimWorld

    wall0, cpu0 = time.perf_counter(), time.process_time()
    op = spec["params"]
    p = WorldParams().replace(**(spec.get("world") or {}), alpha_rad=op["alpha"],
                              beta_rad=op["beta"], distance_m=op["d"])
    with SimWorld(spec["tube"], params=p, seed=int(spec["seed"]), sensors=False) as world:
        sched = ScheduleParams(mode=Mode.parse(op["mode"]), theta_ar=op["theta_ar"],
                               speed=op["speed"])
        loop = OpenLoop(world, sched, dt=0.01)
        limit = spec.get("time_limit") or sim_trial.default_time_limit(world.tube.length)
        reason, peak, s0 = _run_open_loop(loop, limit, float(spec.get("stuck_time", 30.0)))
        tr = world.truth()
        travelled, t = world.s - s0, world.t
    peak_deg = math.degrees(peak)
    return {"seed": int(spec["seed"]), "mode": str(sched.mode), "loop": "open",
            "success": reason == "reached end", "reason": reason, "time_s": t,
            "propel_time_s": t, "travelled_mm": 1e3 * travelled,
            "mean_speed_mm_s": 1e3 * travelled / t if t > 0 else 0.0,
            "peak_twist_deg": peak_deg, "twist_limit_deg": p.twist_limit_deg,
            "twist_limit_exceeded": bool(peak_deg > p.twist_limit_deg),
            "true_net_roll_turns": tr.roll_rad / (2 * math.pi), "sim_seconds": t,
            "wall_seconds": time.perf_counter() - wall0,
            "cpu_seconds": time.process_time() - cpu0}


def _run_open_loop(loop, limit_s: float, stuck_s: float) -> tuple[str, float, float]:
    """Tick until the end of the tube, the time limit or the stuck rule; (reason, peak
    |twist| (rad), start arc length (m))."""
    world = loop.world
    s0, peak = world.s, 0.0
    ref_t, ref_s = world.t, world.s
    n = int(math.ceil(limit_s / loop.dt - 1e-9))
    for _ in range(n):
        loop.tick()
        peak = max(peak, abs(world.psi))
        if world.torn:
            return "torn", peak, s0
        if world.finished:
            return "reached end", peak, s0
        if world.s - ref_s >= OPEN_LOOP_MIN_PROGRESS_M:
            ref_t, ref_s = world.t, world.s
        elif world.t - ref_t > stuck_s:
            return "stuck", peak, s0
    return "timeout", peak, s0


# ------------------------------------------------------------------ resumption


def load_finished(path: str, tasks: list[dict]) -> tuple[dict[str, dict], int]:
    """The lines of ``path`` that match one of ``tasks`` (task id → line) and the number of
    lines that match none (other settings, another model, or cut short by a kill)."""
    wanted = {task_id(t) for t in tasks}
    done: dict[str, dict] = {}
    other = 0
    if not os.path.exists(path):
        return done, other
    with open(path) as fh:
        for text in fh:
            try:
                line = json.loads(text)
                key = task_id(line)
                ok = key in wanted and isinstance(line.get("run"), dict)
            except (ValueError, KeyError, TypeError, AttributeError):
                ok = False
            if ok:
                done[key] = line
            elif text.strip():
                other += 1
    return done, other


class RunLog:
    """Appends finished runs to runs.jsonl, one flushed and synced line each; a last line
    cut short by a kill is ended first, so the next line stands on its own."""

    def __init__(self, path: str):
        cut = False
        if os.path.exists(path) and os.path.getsize(path) > 0:
            with open(path, "rb") as fh:
                fh.seek(-1, os.SEEK_END)
                cut = fh.read(1) != b"\n"
        self.fh = open(path, "a")  # noqa: SIM115 (closed by close())
        if cut:
            self.fh.write("\n")

    def append(self, line: dict) -> None:
        self.fh.write(json.dumps(line) + "\n")
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()


# ------------------------------------------------------------------ executors


@contextlib.contextmanager
def dask_client(scheduler: str, workers: int) -> Iterator:
    """A dask.distributed Client: on a LocalCluster of ``workers`` processes with one
    thread each (``scheduler == "local"``), or on the scheduler at that address. The
    cluster and the client are closed on the way out, whatever happens."""
    from dask.distributed import Client, LocalCluster

    if scheduler == "local":
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          dashboard_address=_NO_FIXED_PORT) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout="10s")
    except OSError as e:
        raise ValueError(f"--scheduler: cannot reach {scheduler}: {e}") from None
    with client:
        yield client


def execute(tasks: list[dict], scheduler: str, workers: int,
            done: Callable[[dict], None]) -> tuple[dict, list[str]]:
    """Run ``tasks``, calling ``done(line)`` as each finishes (in completion order); a run
    that raises is reported, the others go on. Returns the executor's description
    (executor, scheduler, workers, threads) and the failures' messages."""
    errors: list[str] = []

    def finish(task: dict, result: Callable[[], dict]) -> None:
        try:
            done(result())
        except Exception as e:  # a run that raised: keep the others going
            errors.append(f"draw {task['draw']} {task['mode']}: {type(e).__name__}: {e}")

    if not tasks:  # everything resumed: no cluster to start
        return {"executor": "serial" if scheduler == "serial" else "dask",
                "scheduler": scheduler, "workers": 0, "threads": 0}, errors
    if scheduler == "serial":
        for t in tasks:
            finish(t, functools.partial(run_task, t))
        return {"executor": "serial", "scheduler": "serial", "workers": 1, "threads": 1}, errors
    from dask.distributed import as_completed

    with dask_client(scheduler, workers) as client:
        nthreads = client.nthreads()
        info = {"executor": "dask", "scheduler": scheduler if scheduler != "local"
                else "local (LocalCluster)", "workers": len(nthreads),
                "threads": int(sum(nthreads.values()))}
        token = uuid.uuid4().hex[:8]  # unique on a shared scheduler, readable on its dashboard
        futures = {client.submit(run_task, t, key=f"study-{t['draw']}-{t['mode']}-{token}"): t
                   for t in tasks}
        for fut in as_completed(futures):
            finish(futures[fut], fut.result)
            fut.release()
    return info, errors


# ------------------------------------------------------------------ the results


def _winner(entry: dict, modes: list[str]) -> str | None:
    """The mode that did best on one draw: success first, then the faster (successful) or
    the further (failed); None on a tie at the top."""
    def score(m):
        r = entry[m]
        return (bool(r["success"]), r["mean_speed_mm_s"] if r["success"] else r["travelled_mm"])

    ranked = sorted(modes, key=score, reverse=True)
    if len(ranked) > 1 and score(ranked[0]) == score(ranked[1]):
        return None
    return ranked[0]


def assemble_draws(tasks: list[dict], lines: dict[str, dict], modes: list[str]) -> list[dict]:
    """Contract 13's ``draws``: per draw its seed, params, each mode's run, the winner."""
    by_draw: dict[int, dict] = {}
    for t in tasks:
        run = lines[task_id(t)]["run"]
        entry = by_draw.setdefault(t["draw"], {"draw": t["draw"], "seed": t["spec"]["seed"],
                                               "params": t["spec"]["world"]})
        entry[t["mode"]] = {k: run.get(k) for k in RUN_FIELDS}
    draws = [by_draw[k] for k in sorted(by_draw)]
    for entry in draws:
        entry["winner"] = _winner(entry, modes)
    return draws


def _quantiles(values: list[float]) -> list[float] | None:
    return [float(q) for q in np.quantile(values, [0.25, 0.5, 0.75])] if values else None


def summarize(draws: list[dict], modes: list[str]) -> dict:
    """mode → success_rate, median_speed_mm_s (all draws), quartiles, win rate, reasons."""
    out = {}
    n = len(draws)
    for m in modes:
        runs = [d[m] for d in draws]
        speeds = [float(r["mean_speed_mm_s"]) for r in runs]
        ok = [float(r["mean_speed_mm_s"]) for r in runs if r["success"]]
        reasons = [str(r["reason"]).split(":")[0] for r in runs]
        out[m] = {
            "draws": n,
            "success_rate": sum(bool(r["success"]) for r in runs) / n,
            "median_speed_mm_s": float(np.median(speeds)),
            "speed_quartiles_mm_s": _quantiles(speeds),
            "median_speed_success_mm_s": float(np.median(ok)) if ok else None,
            "median_peak_twist_deg": float(np.median([r["peak_twist_deg"] for r in runs])),
            "twist_limit_exceeded_rate": sum(bool(r["twist_limit_exceeded"])
                                             for r in runs) / n,
            "win_rate": sum(d["winner"] == m for d in draws) / n,
            "reasons": {k: reasons.count(k) for k in sorted(set(reasons))},
        }
    return out


def cof_band_summary(draws: list[dict], modes: list[str]) -> dict:
    """The study on the draws the measured friction band admits ("calibrate per unit
    load", PHYSICS.md): a draw is in the band when its slip law's F/N for a 1.5–2 N sled
    at 1–5 mm/s (``WorldParams.sled_cof_span``) lies within 0.0004–0.054; per mode the
    success rate and median speed over those draws (None where none is)."""
    from hardware.sim.params import WorldParams

    base = WorldParams()
    inside = [d for d in draws if base.replace(**d["params"]).in_cof_band()]
    out: dict = {"rule": "F/N of a 1.5-2 N sled at 1-5 mm/s within 0.0004-0.054 "
                         "(core.tissue_figures)",
                 "draws": len(inside), "fraction": len(inside) / max(1, len(draws))}
    for m in modes:
        runs = [d[m] for d in inside]
        out[m] = None if not runs else {
            "success_rate": sum(bool(r["success"]) for r in runs) / len(runs),
            "median_speed_mm_s": float(np.median([float(r["mean_speed_mm_s"])
                                                  for r in runs])),
        }
    return out


def spearman(x, y) -> dict | None:
    """Spearman's ρ and its p-value (scipy.stats.spearmanr); None where it is undefined
    (fewer than 3 draws, or either side constant: no ranking to correlate)."""
    from scipy.stats import spearmanr

    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    res = spearmanr(x, y)
    return {"rho": float(res.statistic), "p": float(res.pvalue)}


def _targets(draws: list[dict], modes: list[str]) -> dict[str, dict[str, list[float]]]:
    """What the parameters are correlated with: kind → mode (or pair) → value per draw."""
    speed = {m: [float(d[m]["mean_speed_mm_s"]) for d in draws] for m in modes}
    return {
        "speed": speed,
        "success": {m: [float(bool(d[m]["success"])) for d in draws] for m in modes},
        "wins": {m: [float(d["winner"] == m) for d in draws] for m in modes},
        "speed_difference": {f"{a}-{b}": list(np.subtract(speed[a], speed[b]))
                             for i, a in enumerate(modes) for b in modes[i + 1:]},
    }


def sensitivities(draws: list[dict], modes: list[str], names: list[str]) -> dict:
    """kind → mode/pair → parameter → {rho, p} (or None), and per mode/pair the parameter of
    largest |ρ| (``strongest``): which parameter decides speed, success and the winner."""
    out: dict = {"method": "Spearman rank correlation (scipy.stats.spearmanr) over the "
                           "draws; null where undefined (a constant side)"}
    for kind, per in _targets(draws, modes).items():
        out[kind] = {}
        for key, y in per.items():
            rhos = {n: spearman([d["params"][n] for d in draws], y) for n in names}
            defined = {n: r["rho"] for n, r in rhos.items() if r is not None}
            top = max(defined, key=lambda n: abs(defined[n])) if defined else None
            out[kind][key] = {"rho": rhos, "strongest": top}
    return out


# ------------------------------------------------------------------ the command


def _check(args) -> tuple[list[str], dict]:
    """The flags' ranges again (for args not made by the parser), the modes and ranges."""
    modes = prop.parse_modes(args.modes)
    prop.check_common(argparse.Namespace(**{**vars(args), "trials": 1, "jobs": 1}))
    DRAWS.check("--draws", args.draws)
    if args.seed + args.draws - 1 > SEED_MAX:
        raise ValueError(f"--seed: world seeds SEED..SEED+{args.draws - 1} must stay ≤ "
                         f"{SEED_MAX}, got --seed {args.seed}")
    if args.workers is not None:
        if args.scheduler != "local":
            raise ValueError("--workers: applies to the LocalCluster only (--scheduler local); "
                             "a cluster has the workers it was started with")
        WORKERS.check("--workers", args.workers)
    from hardware.sim.tubes import make_tube

    try:
        make_tube(args.tube, args.seed)
    except (KeyError, ValueError) as e:
        raise ValueError(f"--tube: {e}") from None
    return modes, parameter_ranges()


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def _run_study(args, tasks: list[dict]) -> tuple[dict[str, dict], dict, int]:
    """Resume from --out, run the rest with a progress bar; (lines, executor info, resumed)."""
    from tqdm import tqdm

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, RUNS_FILE)
    lines, other = load_finished(path, tasks)
    if other:
        print(f"rrma-bench study: {other} line(s) of {path} belong to other settings, another "
              "nominal model or a cut-short write; not used", file=sys.stderr)
    todo = [t for t in tasks if task_id(t) not in lines]
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc="study", unit="run",
               file=sys.stderr, disable=args.no_progress)
    log = RunLog(path)

    def done(line: dict) -> None:
        log.append(line)
        lines[task_id(line)] = line
        bar.update(1)

    try:
        info, errors = execute(todo, args.scheduler, args.workers or int(WORKERS.hi), done)
    finally:
        log.close()
        bar.close()
    if errors:
        raise RuntimeError(f"{len(errors)} of {len(todo)} runs failed (the {len(lines)} "
                           f"finished are kept in {path}; a rerun resumes): "
                           + "; ".join(errors[:3]))
    return lines, info, len(tasks) - len(todo)


def build_report(args, modes, ranges, tasks, lines, info) -> dict:
    """Contract 13's JSON (without the timing and load the caller adds)."""
    draws = assemble_draws(tasks, lines, modes)
    runs = [lines[task_id(t)]["run"] for t in tasks]
    return {
        "tool": "rrma-bench study",
        **info,
        "tube": args.tube,
        "loop": getattr(args, "loop", "closed"),
        "seed": args.seed,
        "modes": modes,
        "n_draws": len(draws),
        "seeding": "draw k: each parameter from numpy default_rng([SEED, k, crc32(name)]); "
                   "world seed SEED+k for every mode of the draw",
        "parameters": {n: {"lo": lo, "hi": hi, "scale": s} for n, (lo, hi, s) in ranges.items()},
        "operating_point": {"theta_ar_deg": args.theta_ar_deg, "alpha_deg": args.alpha_deg,
                            "beta_deg": args.beta_deg, "d_mm": args.d_mm,
                            "speed_dps": args.speed_dps},
        "time_limit_s": args.time_limit,
        "stuck_time_s": args.stuck_time_s,
        "draws": draws,
        "summary": summarize(draws, modes),
        "in_cof_band": cof_band_summary(draws, modes),
        "tie_rate": sum(d["winner"] is None for d in draws) / max(1, len(draws)),
        "sensitivities": sensitivities(draws, modes, list(ranges)),
        "sim_seconds": float(sum(r["sim_seconds"] for r in runs)),
        "run_cpu_seconds": float(sum(r["cpu_seconds"] for r in runs)),
        "runs": len(runs),
        "out": args.out,
    }


def format_summary(report: dict) -> str:
    """The per-mode table and the strongest sensitivities, for the terminal."""
    s, sens = report["summary"], report["sensitivities"]
    lines = [f"rrma-bench study — {report['n_draws']} draws × {len(report['modes'])} modes on "
             f"{report['tube']} ({report['loop']} loop), {report['executor']} "
             f"({report['workers']} workers), "
             f"{report['wall_seconds']:.0f} s wall, {report['runs_resumed']} runs resumed",
             f"{'mode':<5} {'success':>8} {'median speed mm/s':>17} {'wins':>6}  "
             "strongest parameter: speed | success | wins"]
    for m in report["modes"]:
        r = s[m]
        tops = []
        for kind in ("speed", "success", "wins"):
            e = sens[kind][m]
            top = e["strongest"]
            tops.append("—" if top is None else f"{top} ({e['rho'][top]['rho']:+.2f})")
        lines.append(f"{m.upper():<5} {r['success_rate'] * 100:>7.0f}% "
                     f"{r['median_speed_mm_s']:>17.3f} {r['win_rate'] * 100:>5.0f}%  "
                     + " | ".join(tops))
    band = report.get("in_cof_band")
    if band:
        cells = ", ".join(f"{m.upper()} {band[m]['success_rate'] * 100:.0f}%"
                          for m in report["modes"] if band.get(m))
        lines.append(f"in the measured friction band (F/N of a 1.5-2 N sled at 1-5 mm/s "
                     f"within 0.0004-0.054): {band['draws']} of {report['n_draws']} draws"
                     + (f": {cells}" if cells else ""))
    return "\n".join(lines)


def run(args) -> int:
    modes, ranges = _check(args)
    tasks = build_tasks(args, modes, ranges)
    load0, wall0 = _load(), time.perf_counter()
    try:
        lines, info, resumed = _run_study(args, tasks)
    except RuntimeError as e:
        print(f"rrma-bench study: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"rrma-bench study: interrupted; the finished runs are kept in {args.out}/"
              f"{RUNS_FILE}: the same command resumes", file=sys.stderr)
        return 130
    report = build_report(args, modes, ranges, tasks, lines, info)
    report.update({"wall_seconds": float(time.perf_counter() - wall0), "runs_resumed": resumed,
                   "runs_computed": len(tasks) - resumed, "cpu_count": os.cpu_count(),
                   "load_average": {"start": load0, "end": _load(),
                                    "note": "os.getloadavg() 1/5/15 min, whole machine"}})
    if args.plot:
        plot(report, args.plot)
    emit_report(format_summary(report), report, args.json)
    return 0


# ------------------------------------------------------------------ the figure


def plot(report: dict, path: str) -> None:
    """Success (and wins) per mode, speed distributions, and the Spearman ρ of every
    parameter with each mode's speed, success and winning, as a heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes, names = report["modes"], list(report["parameters"])
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 2.6 + 0.3 * max(len(names), 6)),
                                     constrained_layout=True)
    x = np.arange(len(modes))
    summ = report["summary"]
    a1.bar(x - 0.2, [summ[m]["success_rate"] * 100 for m in modes], 0.4, label="success")
    a1.bar(x + 0.2, [summ[m]["win_rate"] * 100 for m in modes], 0.4, label="wins the draw")
    a1.set_xticks(x, [m.upper() for m in modes])
    a1.set_ylabel("draws (%)")
    a1.set_ylim(0, 105)
    a1.legend()
    a1.set_title(f"{report['n_draws']} draws on {report['tube']} "
                 f"({report.get('loop', 'closed')} loop)")
    speeds = [[d[m]["mean_speed_mm_s"] for d in report["draws"]] for m in modes]
    a2.boxplot(speeds, showfliers=True)
    a2.set_xticks(x + 1, [m.upper() for m in modes])
    a2.set_ylabel("mean speed of the run (mm/s)")
    a2.set_title("speed over the draws")
    _sensitivity_map(a3, fig, report["sensitivities"], modes, names)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sensitivity_map(ax, fig, sens: dict, modes: list[str], names: list[str]) -> None:
    cols = [(kind, m) for kind in ("speed", "success", "wins") for m in modes]
    grid = np.full((len(names), len(cols)), np.nan)
    for j, (kind, m) in enumerate(cols):
        for i, n in enumerate(names):
            r = sens[kind][m]["rho"][n]
            grid[i, j] = np.nan if r is None else r["rho"]
    im = ax.imshow(grid, cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
    for i in range(len(names)):
        for j in range(len(cols)):
            text = f"{grid[i, j]:+.2f}" if np.isfinite(grid[i, j]) else "n/a"
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(cols)), [f"{k} {m.upper()}" for k, m in cols], rotation=60,
                  ha="right")
    ax.set_yticks(range(len(names)), names)
    ax.set_title("Spearman ρ: parameter vs outcome")
    fig.colorbar(im, ax=ax, label="ρ")
