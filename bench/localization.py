"""``rrma-bench localization``: accuracy and speed of the localizer on simulated frames.

Side by side in one run (frames from :class:`hardware.sim.array.SimMagnetometerArray`),
three pipelines on the same frames:

* **plain** — the known-moment 5-D fit: nominal |m|, no nuisance terms, sensor errors
  not modelled, no tracker;
* **current** — the issue-13 pipeline: free moment (5 % prior) + actuator-moment scale,
  1 % gain error in the weights, per-frame output;
* **new** — self-calibration of the gains in the session jointly with the capsule
  (:mod:`core.localization.selfcal`), the session's |m| fixed once known (5-D), the
  constant-velocity tracker, the axis's sign from real progress (seeded with the tube's
  entry direction rounded to ±x/±y, as the operator's heading).

Sections:

* **realistic** — capsule heights (``--heights-cm``, default 5, 8, 11, 14), ring
  magnet, 1 % per-axis gains, 0.5° misalignment, offsets with a background capture,
  quantization, saturation, capsule moment ±3 % (alternating over the seeds), actuator
  moment +1 %, 1 µT noise, the capsule's moment lagging the field (20 ms), each with
  and without the calibration manoeuvre (4 s at the start, the capsule at rest), per
  mode; medians from 2 s after the start of the session; the Cramér–Rao bounds of
  each parameterization at the true poses (5-D known moment; the current model; the
  joint window of the self-calibration with the gains unknown, 1 % prior);
* **noise only** — point-dipole capsule, ideal sensors + 1 µT: the per-frame fit's RMS
  after self-calibration against the 5-D known-moment bound;
* **in-situ calibration** — the bench sweep without capsule (``rrma-hw array calibrate``);
* **speed** — per-frame time (median, mean with the self-calibration's iterations
  amortized, p99), interleaved with ``scipy.optimize.least_squares`` on the same 5-D
  problems.

The process pins itself to one CPU (Linux) unless ``--no-pin``; on a shared machine
the times are pessimistic.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
import time
from typing import Any

import numpy as np

from core.cli.args import SEED, BoundedList, bounded, emit_report, output_file

HELP = "localization: accuracy vs ground truth and Cramér–Rao at 5–14 cm, speed vs scipy"

NOISE_T = 1.0e-6  # noise RMS per axis of these cases (the 1 µT; PHYSICS.md 0.3–1 µT)
MANOEUVRE_S = 4.0  # the calibration manoeuvre at the start of a session (s)
EVAL_FROM_S = 2.0  # accuracy counted from this long after the start of the session (s)

#: simulated seconds per run after the manoeuvre: ≥ 1.5 s; ≤ 60 s (about 70 runs of it at
#: ≈ 1 ms a frame for the three pipelines ≈ 1 h at most)
SECONDS = bounded(1.5, 60, "s")
#: seeds per case (capsule moment +3 % on even seeds, −3 % on odd ones)
REALISTIC_SEEDS = bounded(1, 20, "seeds", integer=True)
#: capsule heights above the sensor plane (cm): the world's tube height 8 cm, a patient's
#: 8–15 cm; the array's own z = 0 is excluded (a sensor would sit in the magnet)
HEIGHTS_CM = BoundedList(bounded(2, 30, "cm"), 8)
PIPELINES = ("plain", "current", "new")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=SEED, default=0, help=f"simulation seed, in {SEED} (default 0)")
    # --seconds is checked in run() (ValueError naming it), not by an argparse type: callers
    # build the parser themselves and expect run() to reject it
    p.add_argument("--seconds", type=float, default=5.0,
                   help=f"simulated seconds per run after the manoeuvre, in {SECONDS} (default 5)")
    p.add_argument("--modes", default="rrma,crma,dma", help="modes of the realistic runs")
    p.add_argument("--heights-cm", type=HEIGHTS_CM, default=[5.0, 8.0, 11.0, 14.0],
                   help=f"capsule heights of the realistic runs, {HEIGHTS_CM} (default 5,8,11,14)")
    p.add_argument("--realistic-seeds", type=REALISTIC_SEEDS, default=3,
                   help=f"seeds per case for the realistic runs, in {REALISTIC_SEEDS} "
                   "(default 3)")
    p.add_argument("--json", default=None, metavar="PATH|-", type=output_file(stdout=True),
                   help="also write JSON ('-': stdout); its directory must exist")
    p.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)
    return np.degrees(np.arccos(c))


def _entry_heading(run: dict) -> np.ndarray:
    """The operator's coarse "go this way": the true entry axis rounded to ±x or ±y."""
    a = run["true_axes"][0]
    k = int(np.argmax(np.abs(a[:2])))
    h = np.zeros(3)
    h[k] = 1.0 if a[k] >= 0 else -1.0
    return h


def _localizer(run: dict, pipeline: str):
    """The pipeline under test for a simulated run (its background, nominal moment)."""
    from core.localization import Localizer

    kws: dict[str, dict[str, Any]] = {
        "plain": dict(estimate_moment=False, estimate_actuator_scale=False,
                      gain_rel_sigma=0.0, ring_length_m=0.0, self_calibrate=False, track=False),
        "current": dict(self_calibrate=False, track=False),
        "new": {},
        "known_5d": dict(estimate_moment=False, estimate_actuator_scale=False,
                         gain_rel_sigma=0.0, ring_length_m=0.0, track=False),
    }
    kw = kws[pipeline]
    loc = Localizer(run["sensor_positions"], background=run["background"],
                    capsule_moment=float(run["capsule_moment"]), noise_T=NOISE_T, **kw)
    loc.seed_heading(_entry_heading(run))
    return loc


def _run_localizer(run: dict, loc, label: str, t_eval: float) -> dict:
    """Localize every frame; errors from ``t_eval`` (s) on: position (the output and the
    per-frame fit), moment direction, axis (signed), and the per-frame times."""
    from tqdm import tqdm

    from core.types import MagFrame

    T = len(run["timestamps"])
    pos, fit, mdir, axis = (np.full((T, 3), np.nan) for _ in range(4))
    ok, cal = np.zeros(T, bool), np.zeros(T, bool)
    times = np.empty(T)
    for k in tqdm(range(T), desc=label, unit="frame", file=sys.stderr, leave=False):
        f = MagFrame(k, float(run["timestamps"][k]), run["readings"][k], run["valid"][k])
        t0 = time.perf_counter()
        est = loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
        times[k] = time.perf_counter() - t0
        pos[k], mdir[k], ok[k] = est.position, est.moment_dir, est.ok
        fit[k] = est.info.get("fit_position", est.position)
        cal[k] = bool(est.info.get("calibrated", False))
        if est.axis is not None:
            axis[k] = est.axis
    late = run["timestamps"] >= t_eval
    pe = np.linalg.norm(pos - run["true_positions"], axis=1)[late]
    fe = np.linalg.norm(fit - run["true_positions"], axis=1)[late]
    me = _angle_deg(mdir, run["true_moment_dirs"])[late]
    have = late & np.all(np.isfinite(axis), axis=1)
    ae = _angle_deg(axis[have], run["true_axes"][have])
    ms = times[1:] * 1e3
    return {
        "position_error_median_mm": float(np.nanmedian(pe) * 1e3),
        "position_error_p95_mm": float(np.nanpercentile(pe, 95) * 1e3),
        "fit_position_error_median_mm": float(np.nanmedian(fe) * 1e3),
        "moment_dir_error_median_deg": float(np.nanmedian(me)),
        "axis_error_median_deg": float(np.median(ae)) if len(ae) else None,
        "axis_available_fraction": float(have.sum() / max(late.sum(), 1)),
        "ok_fraction": float(ok.mean()),
        "calibrated_from_s": (float(run["timestamps"][np.argmax(cal)]) if cal.any() else None),
        "per_frame_ms_median": float(np.median(ms)),
        "per_frame_ms_mean": float(np.mean(ms)),
        "per_frame_ms_p99": float(np.percentile(ms, 99)),
        "_fit": fit, "_cal": cal,
    }


def _crb(run: dict, sigma_T: float, every: int = 10, window_every: int = 50) -> dict:
    """RMS 3-D position Cramér–Rao bounds (mm) at the true poses: 5-D known moment; the
    current model (free moment with 5 % prior, actuator-scale nuisance, 2 % prior); the
    self-calibration's joint window (1.5 s, every 10th frame, the gains unknown with a
    1 % prior; position at the window's newest frame)."""
    from core.localization.model import Problem, fisher_information
    from core.localization.selfcal import PRIOR_GAIN_SIGMA, window_bound
    from core.magnetics import dipole_field

    s = run["sensor_positions"]
    m0 = float(run["capsule_moment"])
    tr5, tr6, trw = [], [], []
    for k in range(0, len(run["timestamps"]), every):
        v = run["valid"][k]
        sig = np.full(int(v.sum()), sigma_T)
        m, p = run["true_moment_dirs"][k] * m0, run["true_positions"][k]
        b_act = dipole_field(s[v], run["actuator_positions"][k], run["actuator_moments"][k])
        pr5 = Problem(s=s[v], b=np.zeros((v.sum(), 3)), sigma=sig, m0=m0, moment="fixed")
        pr6 = Problem(s=s[v], b=np.zeros((v.sum(), 3)), sigma=sig, m0=m0, moment="free",
                      b_act=b_act, m_prior_rel=0.05, act_prior_rel=0.02)
        tr5.append(np.trace(np.linalg.inv(fisher_information(pr5, p, m))[0:3, 0:3]))
        tr6.append(np.trace(np.linalg.inv(fisher_information(pr6, p, m, np.zeros(1)))[0:3, 0:3]))
    n = len(s)
    lam = np.broadcast_to(np.eye(3) / PRIOR_GAIN_SIGMA**2, (n, 3, 3))
    for end in range(150, len(run["timestamps"]), window_every):
        fr = np.arange(end - 150 + 10, end + 1, 10)
        ba = np.array([dipole_field(s, run["actuator_positions"][k], run["actuator_moments"][k])
                       for k in fr])
        tt = run["timestamps"][fr] - run["timestamps"][end]
        vel = (run["true_positions"][fr[-1]] - run["true_positions"][fr[0]]) / max(-tt[0], 1e-9)
        cov = window_bound(s, tt, ba, run["valid"][fr] / sigma_T**2, run["true_moment_dirs"][fr],
                           m0, run["true_positions"][end], vel,
                           np.broadcast_to(np.eye(3), (n, 3, 3)), lam)
        trw.append(np.trace(cov[:3, :3]))
    out: dict[str, float | None] = {"crb_5d_rms_mm": float(np.sqrt(np.mean(tr5)) * 1e3),
           "crb_current_rms_mm": float(np.sqrt(np.mean(tr6)) * 1e3)}
    out["crb_joint_window_rms_mm"] = float(np.sqrt(np.mean(trw)) * 1e3) if trw else None
    return out


def _speed(run: dict, loc, max_frames: int = 500) -> dict:
    """Interleaved per-frame timing (so that all three see the same machine load):
    the full pipeline ``update()``, then on that frame's data, weights and warm start
    the 5-D known-magnitude problem solved by scipy ``least_squares`` (2-point
    finite-difference Jacobian, method 'lm', default tolerances) and by our LM."""
    from scipy.optimize import least_squares
    from tqdm import tqdm

    from core.localization.model import Problem, solve
    from core.magnetics import dipole_field_at
    from core.types import MagFrame

    def sph(u):
        return math.acos(max(-1.0, min(1.0, u[2]))), math.atan2(u[1], u[0])

    t_full, t_sp, t_us, dp, nfev = [], [], [], [], []
    T = min(len(run["timestamps"]), max_frames)
    for k in tqdm(range(T), desc="speed", unit="frame", file=sys.stderr, leave=False):
        f = MagFrame(k, float(run["timestamps"][k]), run["readings"][k], run["valid"][k])
        t0 = time.perf_counter()
        loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
        dt_full = time.perf_counter() - t0
        if k == 0 or loc.last_problem is None or loc.last_start is None:
            continue  # the first frame is the global search
        pr_full, (p0, m0v) = loc.last_problem, loc.last_start
        pr = Problem(s=pr_full.s, b=pr_full.b, sigma=pr_full.sigma, m0=pr_full.m0,
                     moment="fixed")
        s, b, w, m0 = pr.s, pr.b, 1.0 / pr.sigma, pr.m0

        def resid(x, s=s, b=b, w=w, m0=m0):
            st, ct = math.sin(x[3]), math.cos(x[3])
            m = m0 * np.array([st * math.cos(x[4]), st * math.sin(x[4]), ct])
            return ((b - dipole_field_at(s - x[0:3], m)) * w[:, None]).ravel()

        x0 = np.r_[p0, sph(m0v / np.linalg.norm(m0v))]
        t0 = time.perf_counter()
        r_sp = least_squares(resid, x0, jac="2-point", method="lm")
        dt_sp = time.perf_counter() - t0
        t0 = time.perf_counter()
        r_us = solve(pr, p0, m0v, want_cov=False)
        dt_us = time.perf_counter() - t0
        t_full.append(dt_full)
        t_sp.append(dt_sp)
        t_us.append(dt_us)
        nfev.append(r_sp.nfev)
        dp.append(np.linalg.norm(r_sp.x[0:3] - r_us.p))
    ms_f, ms_sp, ms_us = (np.asarray(x) * 1e3 for x in (t_full, t_sp, t_us))
    return {
        "frames": len(t_full),
        "full_pipeline_ms_median": float(np.median(ms_f)),
        "full_pipeline_ms_mean": float(np.mean(ms_f)),
        "full_pipeline_ms_p99": float(np.percentile(ms_f, 99)),
        "scipy_fd_ms_median": float(np.median(ms_sp)),
        "scipy_fd_ms_p99": float(np.percentile(ms_sp, 99)),
        "scipy_fd_nfev_median": float(np.median(nfev)),
        "ours_5d_ms_median": float(np.median(ms_us)),
        "ours_5d_ms_p99": float(np.percentile(ms_us, 99)),
        "solutions_max_difference_mm": float(np.max(dp) * 1e3),
        "speedup_full_vs_scipy": float(np.median(ms_sp) / np.median(ms_f)),
        "speedup_5d_vs_scipy": float(np.median(ms_sp) / np.median(ms_us)),
    }


def _calibrate(run: dict, actuator_moment_error: float):
    """Simulated in-situ sweep (capsule absent) on the run's array; returns (cal, K)."""
    from core.localization import calibration_sweep, fit_calibration
    from hardware.sim.sources import FieldSources

    arr = run["array"]
    P, M = calibration_sweep(arr.sensor_positions)
    n = len(arr.sensor_positions)
    raws = np.empty((len(P), n, 3))
    valid = np.empty((len(P), n), bool)
    for k in range(len(P)):  # the actuator's moment is off by the same error as in use
        src = FieldSources(0.0, np.zeros(3), np.array([1.0, 0, 0]), np.zeros(3), P[k],
                           M[k] * (1.0 + actuator_moment_error), capsule_present=False)
        raws[k], valid[k] = arr.sense(arr.true_field(src))
    cal = fit_calibration(P, M, raws, arr.sensor_positions, background=run["background"],
                          valid=valid)
    return cal, len(P)


def _strip(d: dict) -> dict:
    return {k: v for k, v in d.items() if not k.startswith("_")}


def _check_args(args) -> list[str]:
    """Validate the flags; returns the modes of the realistic runs (upper case)."""
    SECONDS.check("--seconds", args.seconds)
    REALISTIC_SEEDS.check("--realistic-seeds", args.realistic_seeds)
    modes = [m.strip().upper() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in ("DMA", "CRMA", "RRMA"):
            raise ValueError(f"--modes: each must be one of dma, crma, rrma, got {m.lower()!r}")
    return modes


def _pin_to_one_cpu(no_pin: bool) -> int | None:
    """Pin this process to the last allowed CPU (Linux); returns it, or None."""
    if no_pin or not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[-1]})
    return cpus[-1]


def _realistic_spec(mode: str, height_m: float, manoeuvre: bool, seed: int, secs: float):
    from hardware.sim.array import ArrayErrors
    from hardware.sim.recording_npz import RunSpec

    man = MANOEUVRE_S if manoeuvre else 0.0
    # both last as long: the accuracy is counted over the same span of the session
    return RunSpec(mode=mode, duration_s=secs + MANOEUVRE_S, seed=seed,
                   start=(-0.04, -0.02, height_m), errors=ArrayErrors(noise_T=NOISE_T),
                   capsule_moment_error=0.03 if seed % 2 == 0 else -0.03,
                   actuator_moment_error=0.01, moment_lag_s=0.02, manoeuvre_s=man)


#: the accuracy figures reported per realistic run and pipeline
_KEYS = ("position_error_median_mm", "fit_position_error_median_mm",
         "moment_dir_error_median_deg", "axis_error_median_deg")


def _realistic_case(mode: str, height_m: float, manoeuvre: bool, seeds, secs: float) -> dict:
    """One case over the seeds: each pipeline's medians (median over seeds [worst]), the
    bounds, and the new pipeline's times."""
    from hardware.sim.recording_npz import simulate_run

    runs: dict[str, list[dict]] = {p: [] for p in PIPELINES}
    bounds = []
    for sd in seeds:
        r = simulate_run(_realistic_spec(mode, height_m, manoeuvre, sd, secs))
        for p in PIPELINES:
            res = _run_localizer(r, _localizer(r, p), f"{mode} {height_m * 100:.0f} cm {p} "
                                 f"seed {sd}", EVAL_FROM_S)
            runs[p].append(_strip(res))
        bounds.append(_crb(r, NOISE_T))
    out: dict[str, Any] = {"height_cm": height_m * 100, "manoeuvre": manoeuvre}
    for p, rs in runs.items():
        out[p] = _summary(rs)
    for k in bounds[0]:
        vals = [b[k] for b in bounds if b[k] is not None]
        out[k] = float(np.median(vals)) if vals else None
    return out


def _summary(runs: list[dict]) -> dict:
    """Median over the runs of each figure and the worst run (``…_worst``); the runs."""
    summ: dict[str, Any] = {}
    for k in _KEYS + ("per_frame_ms_median", "per_frame_ms_mean", "ok_fraction"):
        vals = [x[k] for x in runs if x[k] is not None]
        summ[k] = float(np.median(vals)) if vals else None
        if k in _KEYS:
            summ[k.replace("median", "worst")] = float(max(vals)) if vals else None
    summ["runs"] = runs
    return summ


def _noise_only(seed: int, heights=(0.08, 0.11), secs: float = 10.0) -> dict:
    """Point-dipole capsule, ideal sensors + noise: each pipeline's per-frame fit RMS (the
    new one's once calibrated) against the 5-D known-moment bound, and its output RMS."""
    from hardware.sim.array import ArrayErrors
    from hardware.sim.recording_npz import RunSpec, simulate_run

    out = {}
    for h in heights:
        r = simulate_run(RunSpec(mode="RRMA", duration_s=secs, seed=seed, start=(-0.04, -0.02, h),
                                 point_dipole=True, errors=ArrayErrors.ideal(NOISE_T)))
        crb = _crb(r, NOISE_T)
        case: dict[str, Any] = {"crb_5d_rms_mm": crb["crb_5d_rms_mm"]}
        for p in ("known_5d", "current", "new"):
            res = _run_localizer(r, _localizer(r, p), f"noise only {h * 100:.0f} cm {p}", 0.0)
            use = res["_cal"] if p == "new" and res["_cal"].any() else (
                r["timestamps"] >= EVAL_FROM_S)
            e = res["_fit"][use] - r["true_positions"][use]
            rms = float(np.sqrt(np.mean(np.sum(e * e, axis=1))) * 1e3)
            case[p] = {"fit_rms_mm": rms, "ratio_to_crb_5d": rms / crb["crb_5d_rms_mm"],
                       "calibrated_from_s": res["calibrated_from_s"]}
        out[f"{h * 100:.0f}cm"] = case
    return out


def _calibration_recovery(seed: int) -> dict:
    """5. In-situ calibration: gain-matrix error before and after the fit, on one array."""
    from hardware.sim.recording_npz import RunSpec, simulate_run

    r = simulate_run(RunSpec(mode="RRMA", duration_s=1.0, seed=seed))
    cal, K = _calibrate(r, 0.01)
    true_g = r["array"]._truth.gain  # the simulator's hidden truth, read only to report
    return {
        "sweep_poses": K,
        "gain_matrix_rms_error_before": float(np.sqrt(np.mean((true_g - np.eye(3)) ** 2))),
        # the fit absorbs the actuator's +1 % moment error as a common gain scale
        "gain_matrix_rms_error_after": float(np.sqrt(np.mean((cal.gain / 1.01 - true_g) ** 2))),
    }


def run(args) -> int:
    from hardware.sim.recording_npz import simulate_run

    modes = _check_args(args)
    pinned = _pin_to_one_cpu(args.no_pin)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    seed, secs = args.seed, args.seconds
    seeds = range(seed, seed + args.realistic_seeds)
    out: dict = {"seed": seed, "seconds": secs, "pinned_cpu": pinned, "noise_uT": NOISE_T * 1e6,
                 "loadavg_at_start": list(load) if load else None,
                 "manoeuvre_s": MANOEUVRE_S, "evaluated_from_s": EVAL_FROM_S}
    out["realistic"] = {
        mode: [_realistic_case(mode, h / 100.0, man, seeds, secs)
               for h in args.heights_cm for man in (False, True)]
        for mode in modes
    }
    out["noise_only"] = _noise_only(seed)
    out["calibration"] = _calibration_recovery(seed)
    r = simulate_run(_realistic_spec("RRMA", 0.11, False, seed, secs))
    out["speed"] = _speed(r, _localizer(r, "new"))
    text = io.StringIO()
    _print(out, text)
    emit_report(text.getvalue().rstrip("\n"), out, args.json, default=float)
    return 0


def _print(o: dict, stream) -> None:
    """The side-by-side tables, written to ``stream``."""

    def p(*a):
        print(*a, file=stream)

    p(f"rrma-bench localization  seed={o['seed']}  {o['seconds']} s/run (+{o['manoeuvre_s']:g} s "
      f"manoeuvre)  cpu={o['pinned_cpu']}  loadavg={o['loadavg_at_start']}")
    p(f"\n== realistic (ring, gains 1 %, misalign 0.5°, offsets, LSB, saturation, capsule m ±3 %, "
      f"actuator m +1 %, {o['noise_uT']:g} µT, moment lag 20 ms) ==")
    p(f"   medians from {o['evaluated_from_s']:g} s after the start over the seeds [worst seed]; "
      "position = the output (tracker for 'new'); CRB mm: 5-D | current | joint window")
    for mode, cases in o["realistic"].items():
        p(f"  {mode}")
        p(f"  {'cm':>3s} {'man':>3s} {'pipeline':8s} {'position mm':>15s} {'fit mm':>7s} "
          f"{'moment °':>14s} {'axis °':>14s} {'ms med/mean':>12s}  CRB")
        for c in cases:
            _print_case(p, c)
    _print_tail(p, o)


def _cell(r: dict, k: str) -> str:
    v, w = r[k], r[k.replace("median", "worst")]
    return "n/a" if v is None else f"{v:.2f} [{w:.2f}]"


def _print_case(p, c: dict) -> None:
    crb = " | ".join("n/a" if c[k] is None else f"{c[k]:.3f}" for k in
                     ("crb_5d_rms_mm", "crb_current_rms_mm", "crb_joint_window_rms_mm"))
    for i, name in enumerate(PIPELINES):
        r = c[name]
        man = "yes" if c["manoeuvre"] else "no"
        head = f"  {c['height_cm']:3.0f} {man:>3s}" if i == 0 else " " * 9
        p(f"{head} {name:8s} {_cell(r, 'position_error_median_mm'):>15s} "
          f"{r['fit_position_error_median_mm']:7.2f} "
          f"{_cell(r, 'moment_dir_error_median_deg'):>14s} "
          f"{_cell(r, 'axis_error_median_deg'):>14s} {r['per_frame_ms_median']:5.3f}/"
          f"{r['per_frame_ms_mean']:5.3f}" + (f"  {crb}" if i == 0 else ""))


def _print_tail(p, o: dict) -> None:
    p("\n== noise only (point dipole, ideal sensors + noise): per-frame fit RMS / CRB 5-D ==")
    for h, c in o["noise_only"].items():
        p(f"  {h}: CRB 5-D {c['crb_5d_rms_mm']:.4f} mm;  " + ";  ".join(
            f"{k} {c[k]['fit_rms_mm']:.4f} mm ({c[k]['ratio_to_crb_5d']:.3f}×)"
            for k in ("known_5d", "current", "new"))
          + f"  [new calibrated from {c['new']['calibrated_from_s']} s]")
    c = o["calibration"]
    p(f"\n== in-situ calibration, bench sweep without capsule ({c['sweep_poses']} poses) ==")
    p(f"  gain-matrix RMS error {c['gain_matrix_rms_error_before']:.4f} -> "
      f"{c['gain_matrix_rms_error_after']:.5f}")
    sp = o["speed"]
    p("\n== speed (per frame, ms; new pipeline, interleaved with scipy) ==")
    p(f"  full pipeline: median {sp['full_pipeline_ms_median']:.3f}, mean (self-calibration "
      f"amortized) {sp['full_pipeline_ms_mean']:.3f}, p99 {sp['full_pipeline_ms_p99']:.3f}")
    p(f"  5-D LM {sp['ours_5d_ms_median']:.3f};  scipy least_squares 2-point "
      f"{sp['scipy_fd_ms_median']:.3f}  ({sp['frames']} frames; solutions agree within "
      f"{sp['solutions_max_difference_mm']:.2e} mm)")
