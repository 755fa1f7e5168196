"""``rrma-bench localization``: speed and accuracy of the localizer on simulated frames.

Side by side in one run (frames from :class:`hardware.sim.array.SimMagnetometerArray`):

* **speed** — per-frame time (median, p99) of the full 6-D pipeline
  (:meth:`core.localization.Localizer.update`) vs. ``scipy.optimize.least_squares``
  with a finite-difference Jacobian solving the same 5-D problems (known |m|, the
  same data, weights and warm starts), and our own 5-D solver on them;
* **noise only** (point-dipole capsule, ideal sensors + noise): position RMS error
  vs. the Cramér–Rao bound from the Jacobian at the true pose, for the 5-D
  known-moment problem and for the estimator's own parameterization;
* **realistic** (ring magnet, 1 % gains, 0.5° misalignment, offsets + background,
  quantization, saturation, capsule moment +3 %, actuator moment +1 %): median
  position / moment-direction errors, axis error after 1 s, for DMA, CRMA, RRMA;
* **error budget** — one error source at a time;
* **plain known-moment fit** under a 0.5 % actuator-moment error;
* **in-situ calibration** — sweep, fit, and the accuracy with vs. without it.

The process pins itself to one CPU (Linux) unless ``--no-pin``; on a shared machine
the times are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

import numpy as np

from core.cli.args import SEED, bounded, output_file

HELP = "localization: speed vs scipy least_squares, accuracy vs ground truth and Cramér–Rao"

NOISE_T = 0.6e-6  # AK8963 noise RMS per axis, estimate (PHYSICS.md 0.3–1 µT)


#: simulated seconds per run: ≥ 1.5 s (the axis needs 1 s of history, then frames to score);
#: ≤ 60 s: about 25 runs of it at ≈ 1–2 ms a frame (simulation + fit) ≈ 1 h at most
SECONDS = bounded(1.5, 60, "s")
#: seeds per mode of the realistic runs (3 modes × 20 × SECONDS)
REALISTIC_SEEDS = bounded(1, 20, "seeds", integer=True)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=SEED, default=0, help=f"simulation seed, in {SEED} (default 0)")
    # --seconds is checked in run() (ValueError naming it), not by an argparse type: callers
    # build the parser themselves and expect run() to reject it
    p.add_argument("--seconds", type=float, default=3.0,
                   help=f"simulated seconds per run, in {SECONDS} (default 3)")
    p.add_argument("--modes", default="dma,crma,rrma", help="modes of the realistic runs")
    p.add_argument("--realistic-seeds", type=REALISTIC_SEEDS, default=5,
                   help=f"seeds per mode for the realistic runs, in {REALISTIC_SEEDS} "
                   "(default 5)")
    p.add_argument("--json", default=None, metavar="PATH|-", type=output_file(stdout=True),
                   help="also write JSON ('-': stdout); its directory must exist")
    p.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)
    return np.degrees(np.arccos(c))


def _run_localizer(run: dict, loc, label: str, calibration=None) -> dict:
    from tqdm import tqdm

    from core.types import MagFrame

    T = len(run["timestamps"])
    pos = np.full((T, 3), np.nan)
    mdir = np.full((T, 3), np.nan)
    axis = np.full((T, 3), np.nan)
    ok = np.zeros(T, bool)
    times = np.empty(T)
    for k in tqdm(range(T), desc=label, unit="frame", file=sys.stderr, leave=False):
        f = MagFrame(k, float(run["timestamps"][k]), run["readings"][k], run["valid"][k])
        t0 = time.perf_counter()
        est = loc.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
        times[k] = time.perf_counter() - t0
        pos[k], mdir[k], ok[k] = est.position, est.moment_dir, est.ok
        if est.axis is not None:
            axis[k] = est.axis
    t = run["timestamps"]
    pe = np.linalg.norm(pos - run["true_positions"], axis=1)
    me = _angle_deg(mdir, run["true_moment_dirs"])
    late = t >= t[0] + 1.0
    have_axis = late & np.all(np.isfinite(axis), axis=1)
    ae = _angle_deg(axis[have_axis], run["true_axes"][have_axis])
    ms = times[1:] * 1e3
    return {
        "position_error_median_mm": float(np.nanmedian(pe) * 1e3),
        "position_error_p95_mm": float(np.nanpercentile(pe, 95) * 1e3),
        "position_error_rms_mm": float(np.sqrt(np.nanmean(pe**2)) * 1e3),
        "moment_dir_error_median_deg": float(np.nanmedian(me)),
        "axis_error_median_deg": float(np.median(ae)) if len(ae) else None,
        "axis_error_p95_deg": float(np.percentile(ae, 95)) if len(ae) else None,
        "axis_available_fraction_after_1s": float(have_axis.sum() / max(late.sum(), 1)),
        "ok_fraction": float(ok.mean()),
        "per_frame_ms_median": float(np.median(ms)),
        "per_frame_ms_p99": float(np.percentile(ms, 99)),
        "first_frame_ms": float(times[0] * 1e3),
        "_pe": pe,
    }


def _crb(run: dict, sigma_T: float, every: int = 5) -> dict:
    """RMS 3-D position Cramér–Rao bounds (m) at the true poses: 5-D known moment, and
    the estimator's model (free moment with 5 % prior, actuator-scale nuisance, 2 % prior)."""
    from core.localization.model import Problem, fisher_information
    from core.magnetics import dipole_field

    s = run["sensor_positions"]
    m0 = float(run["capsule_moment"])
    tr5, tr6 = [], []
    for k in range(0, len(run["timestamps"]), every):
        v = run["valid"][k]
        sig = np.full(int(v.sum()), sigma_T)
        m = run["true_moment_dirs"][k] * m0
        p = run["true_positions"][k]
        b_act = dipole_field(s[v], run["actuator_positions"][k], run["actuator_moments"][k])
        pr5 = Problem(s=s[v], b=np.zeros((v.sum(), 3)), sigma=sig, m0=m0, moment="fixed")
        pr6 = Problem(s=s[v], b=np.zeros((v.sum(), 3)), sigma=sig, m0=m0, moment="free",
                      b_act=b_act, m_prior_rel=0.05, act_prior_rel=0.02)
        tr5.append(np.trace(np.linalg.inv(fisher_information(pr5, p, m))[0:3, 0:3]))
        tr6.append(np.trace(np.linalg.inv(fisher_information(pr6, p, m, np.zeros(1)))[0:3, 0:3]))
    return {"crb_5d_rms_mm": float(np.sqrt(np.mean(tr5)) * 1e3),
            "crb_model_rms_mm": float(np.sqrt(np.mean(tr6)) * 1e3)}


def _speed(run: dict, loc, max_frames: int = 300) -> dict:
    """Interleaved per-frame timing (so that all three see the same machine load):
    the full pipeline ``update()``, then on that frame's data, weights and warm start
    the 5-D known-magnitude problem solved by scipy ``least_squares`` (2-point
    finite-difference Jacobian, method 'lm', default tolerances) and by our LM."""
    from scipy.optimize import least_squares
    from tqdm import tqdm

    from core.localization.model import Problem, solve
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
            r = s - x[0:3]
            r2 = np.einsum("ij,ij->i", r, r)
            ir = 1.0 / np.sqrt(r2)
            bm = (1e-7 * ir**3)[:, None] * (3.0 * ((r @ m) * ir * ir)[:, None] * r - m)
            return ((b - bm) * w[:, None]).ravel()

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


def _localizer_for(run: dict, **kw):
    """The localizer under test for a simulated run (its background, nominal moment, noise)."""
    from core.localization import Localizer

    return Localizer(run["sensor_positions"], background=run["background"],
                     capsule_moment=float(run["capsule_moment"]), noise_T=NOISE_T, **kw)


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


def _noise_only(seed: int, secs: float) -> dict:
    """1. Point-dipole capsule, ideal sensors + noise: RMS errors vs the Cramér–Rao bounds."""
    from hardware.sim.array import ArrayErrors
    from hardware.sim.recording_npz import RunSpec, simulate_run

    spec = RunSpec(mode="RRMA", duration_s=secs, seed=seed, point_dipole=True,
                   errors=ArrayErrors.ideal(NOISE_T))
    r_n = simulate_run(spec)
    matched = _run_localizer(r_n, _localizer_for(r_n, gain_rel_sigma=0.0, ring_length_m=0.0),
                             "noise-only (matched weights)")
    default = _run_localizer(r_n, _localizer_for(r_n), "noise-only (default weights)")
    known = _run_localizer(r_n, _localizer_for(r_n, gain_rel_sigma=0.0, ring_length_m=0.0,
                                               estimate_moment=False,
                                               estimate_actuator_scale=False),
                           "noise-only (known moment)")
    crb = _crb(r_n, NOISE_T)
    return {
        **crb,
        "ours_position_rms_mm": matched["position_error_rms_mm"],
        "ours_ratio_to_crb_model": matched["position_error_rms_mm"] / crb["crb_model_rms_mm"],
        "ours_default_weights_position_rms_mm": default["position_error_rms_mm"],
        "known_moment_fit_position_rms_mm": known["position_error_rms_mm"],
        "known_moment_ratio_to_crb_5d": known["position_error_rms_mm"] / crb["crb_5d_rms_mm"],
    }


#: the accuracy figures reported per realistic run, without and with in-situ calibration
_REALISTIC_KEYS = ("position_error_median_mm", "moment_dir_error_median_deg",
                   "axis_error_median_deg")


def _realistic_run(mode: str, seed: int, secs: float) -> dict:
    """One realistic run (ring, sensor errors, moments off by +3 % / +1 %), localized
    without and (under ``calibrated``) with an in-situ calibration."""
    from core.localization import Localizer
    from hardware.sim.recording_npz import RunSpec, simulate_run

    spec = RunSpec(mode=mode, duration_s=secs, seed=seed, capsule_moment_error=0.03,
                   actuator_moment_error=0.01)
    r = simulate_run(spec)
    res = _strip(_run_localizer(r, _localizer_for(r), f"realistic {mode} seed {seed}"))
    cal, _ = _calibrate(r, 0.01)
    rc = _run_localizer(r, Localizer(r["sensor_positions"], calibration=cal,
                                     background=r["background"],
                                     capsule_moment=float(r["capsule_moment"]),
                                     noise_T=NOISE_T, gain_rel_sigma=0.002),
                        f"calibrated {mode} seed {seed}")
    res["calibrated"] = {k: rc[k] for k in _REALISTIC_KEYS}
    res["seed"] = seed
    return res


def _summarize_realistic(runs: list[dict]) -> dict:
    """Median over the runs of each figure, and the worst run (``…_worst``)."""
    summ: dict[str, object] = {}
    for k in _REALISTIC_KEYS + ("position_error_p95_mm", "ok_fraction", "per_frame_ms_median",
                                "per_frame_ms_p99"):
        vals = [x[k] for x in runs if x[k] is not None]
        summ[k] = float(np.median(vals)) if vals else None
        summ[k.replace("median", "worst") if "median" in k else k + "_worst"] = (
            (float(max(vals)) if "ok" not in k else float(min(vals))) if vals else None)
    for k in _REALISTIC_KEYS:
        vals = [x["calibrated"][k] for x in runs if x["calibrated"][k] is not None]
        summ["calibrated_" + k] = float(np.median(vals)) if vals else None
        summ["calibrated_" + k.replace("median", "worst")] = float(max(vals)) if vals else None
    summ["runs"] = runs
    return summ


def _error_budget(seed: int, secs: float) -> dict:
    """3. RRMA with one error source at a time (ours)."""
    from hardware.sim.array import ArrayErrors
    from hardware.sim.recording_npz import RunSpec, simulate_run

    ideal = ArrayErrors.ideal(NOISE_T)
    cases: dict[str, dict[str, Any]] = {
        "noise": dict(errors=ideal, point_dipole=True),
        "ring_model": dict(errors=ideal),
        "gains_1pct_misalign_0.5deg": dict(
            errors=ArrayErrors(offset_max_T=0.0, lsb_T=0.0), point_dipole=True),
        "offsets_quantization": dict(
            errors=ArrayErrors(gain_sigma=0.0, misalignment_sigma_rad=0.0), point_dipole=True),
        "capsule_moment_+3pct": dict(errors=ideal, point_dipole=True, capsule_moment_error=0.03),
        "actuator_moment_+1pct": dict(errors=ideal, point_dipole=True,
                                      actuator_moment_error=0.01),
    }
    budget = {}
    for name, kw in cases.items():
        r = simulate_run(RunSpec(mode="RRMA", duration_s=min(secs, 2.0), seed=seed, **kw))
        res = _run_localizer(r, _localizer_for(r), f"budget {name}")
        budget[name] = {k: res[k] for k in _REALISTIC_KEYS}
    return budget


def _actuator_moment_error(seed: int, secs: float) -> dict:
    """4. A plain known-moment fit and ours under a 0.5 % actuator-moment error."""
    from hardware.sim.array import ArrayErrors
    from hardware.sim.recording_npz import RunSpec, simulate_run

    r = simulate_run(RunSpec(mode="RRMA", duration_s=min(secs, 2.0), seed=seed,
                             errors=ArrayErrors.ideal(NOISE_T), actuator_moment_error=0.005))
    plain = _run_localizer(r, _localizer_for(r, estimate_moment=False,
                                             estimate_actuator_scale=False,
                                             gain_rel_sigma=0.0, ring_length_m=0.0), "plain 5-D")
    ours = _run_localizer(r, _localizer_for(r), "ours")
    return {
        "plain_known_moment_position_error_median_mm": plain["position_error_median_mm"],
        "plain_known_moment_ok_fraction": plain["ok_fraction"],
        "ours_position_error_median_mm": ours["position_error_median_mm"],
    }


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
    from hardware.sim.recording_npz import RunSpec, simulate_run

    modes = _check_args(args)
    pinned = _pin_to_one_cpu(args.no_pin)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    seed, secs = args.seed, args.seconds
    out: dict = {"seed": seed, "seconds": secs, "pinned_cpu": pinned,
                 "loadavg_at_start": list(load) if load else None, "noise_uT": NOISE_T * 1e6}
    out["noise_only"] = _noise_only(seed, secs)
    # 2. realistic, per mode, over several seeds; without and with in-situ calibration
    out["realistic"] = {
        mode: _summarize_realistic([_realistic_run(mode, sd, secs)
                                    for sd in range(seed, seed + args.realistic_seeds)])
        for mode in modes
    }
    out["error_budget_rrma"] = _error_budget(seed, secs)
    out["actuator_moment_0.5pct"] = _actuator_moment_error(seed, secs)
    out["calibration"] = _calibration_recovery(seed)
    # 6. speed (interleaved, realistic RRMA frames)
    r = simulate_run(RunSpec(mode="RRMA", duration_s=secs, seed=seed,
                             capsule_moment_error=0.03, actuator_moment_error=0.01))
    out["speed"] = _speed(r, _localizer_for(r))
    _print(out, sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        text = json.dumps(out, indent=1, default=float)
        if args.json == "-":
            sys.stdout.write(text + "\n")
        else:
            with open(args.json, "w") as f:
                f.write(text + "\n")
    return 0


def _print(o: dict, stream) -> None:
    """The side-by-side table (to stderr when the JSON goes to stdout)."""

    def p(*a):
        print(*a, file=stream)

    sp = o["speed"]
    p(f"rrma-bench localization  seed={o['seed']}  {o['seconds']} s/run  "
      f"cpu={o['pinned_cpu']}  loadavg={o['loadavg_at_start']}")
    p("\n== speed (per frame, ms) ==")
    p(f"  {'':32s} {'median':>8s} {'p99':>8s}")
    p(f"  {'full 6-D pipeline (update)':32s} {sp['full_pipeline_ms_median']:8.3f} "
      f"{sp['full_pipeline_ms_p99']:8.3f}")
    p(f"  {'ours, 5-D LM analytic J':32s} {sp['ours_5d_ms_median']:8.3f} "
      f"{sp['ours_5d_ms_p99']:8.3f}")
    p(f"  {'scipy least_squares 2-point J':32s} {sp['scipy_fd_ms_median']:8.3f} "
      f"{sp['scipy_fd_ms_p99']:8.3f}")
    p(f"  speed-up vs scipy: full pipeline {sp['speedup_full_vs_scipy']:.1f}x, 5-D solver "
      f"{sp['speedup_5d_vs_scipy']:.1f}x  ({sp['frames']} frames, interleaved; scipy "
      f"median {sp['scipy_fd_nfev_median']:.0f} evaluations; 5-D solutions agree within "
      f"{sp['solutions_max_difference_mm']:.2e} mm)")
    n = o["noise_only"]
    p("\n== noise only (point dipole, ideal sensors + noise) ==")
    p(f"  ours (6-D + nuisance):  RMS {n['ours_position_rms_mm']:.4f} mm   CRB(model) "
      f"{n['crb_model_rms_mm']:.4f} mm   ratio {n['ours_ratio_to_crb_model']:.3f}")
    p(f"  known-moment 5-D fit:   RMS {n['known_moment_fit_position_rms_mm']:.4f} mm   "
      f"CRB(5-D) {n['crb_5d_rms_mm']:.4f} mm   ratio {n['known_moment_ratio_to_crb_5d']:.3f}")
    p(f"  ours with default (robust) weights: RMS "
      f"{n['ours_default_weights_position_rms_mm']:.4f} mm")
    p("\n== realistic errors (ring, gains 1 %, misalign 0.5°, offsets, LSB, saturation, "
      "capsule m +3 %, actuator m +1 %) ==")
    p("   median over seeds of the per-run medians [worst seed]; axis after 1 s of motion")
    p(f"  {'mode':5s} {'position mm':>16s} {'moment dir °':>16s} {'axis °':>16s} {'ok':>5s} "
      f"{'ms med':>7s} {'ms p99':>7s}")

    def cell(r, k, pre=""):
        v, w = r[pre + k], r[pre + k.replace("median", "worst")]
        return "n/a" if v is None else f"{v:.3f} [{w:.3f}]"

    for mode, r in o["realistic"].items():
        p(f"  {mode:5s} {cell(r, 'position_error_median_mm'):>16s} "
          f"{cell(r, 'moment_dir_error_median_deg'):>16s} "
          f"{cell(r, 'axis_error_median_deg'):>16s} {r['ok_fraction']:5.2f} "
          f"{r['per_frame_ms_median']:7.3f} {r['per_frame_ms_p99']:7.3f}")
    p("  after in-situ calibration (same runs):")
    for mode, r in o["realistic"].items():
        p(f"  {mode:5s} {cell(r, 'position_error_median_mm', 'calibrated_'):>16s} "
          f"{cell(r, 'moment_dir_error_median_deg', 'calibrated_'):>16s} "
          f"{cell(r, 'axis_error_median_deg', 'calibrated_'):>16s}")
    p("\n== error budget (RRMA, one source at a time; ours) ==")
    for name, r in o["error_budget_rrma"].items():
        ax = r["axis_error_median_deg"]
        p(f"  {name:30s} pos {r['position_error_median_mm']:.3f} mm  m̂ "
          f"{r['moment_dir_error_median_deg']:.3f}°  axis "
          f"{'n/a' if ax is None else f'{ax:.2f}°'}")
    a = o["actuator_moment_0.5pct"]
    p("\n== actuator moment 0.5 % off ==")
    p(f"  plain known-moment fit: {a['plain_known_moment_position_error_median_mm']:.3f} mm "
      f"(ok {a['plain_known_moment_ok_fraction']:.2f});  ours: "
      f"{a['ours_position_error_median_mm']:.3f} mm")
    c = o["calibration"]
    p(f"\n== in-situ calibration ({c['sweep_poses']} sweep poses) ==")
    p(f"  gain-matrix RMS error {c['gain_matrix_rms_error_before']:.4f} -> "
      f"{c['gain_matrix_rms_error_after']:.5f}")
