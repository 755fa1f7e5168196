"""``rrma-bench sweep``: success and speed against operating and tissue parameters.

Every cell runs the closed loop of ``rrma-bench propulsion`` (same code, same
seeding: trial k uses world seed SEED+k) with one parameter changed:

* operating point: θ_ar (RRMA only — DMA and CRMA do not use it), α, d;
* tissue parameters the literature leaves uncertain (``shared/PHYSICS.md``):
  friction coefficient μ (``WorldParams.mu``), environmental resistance (one scale on
  every resistance of the wall besides Coulomb: the mucus film's coefficient
  ``film_coefficient_N_s_m``, the nose/peel force ``nose_resistance_N`` and, where a
  stricture is opened, the viscoelastic loss part ``wall_modulus_ratio − 1`` of the
  Zhang-form resistance; on a loose colon the first two are the whole of it) and wall
  stiffness (a scale on ``wall_modulus_Pa``: the twist's torsion and helical fibres);
* a 2-D regime map μ × resistance per mode: where DMA stalls and rotation helps.

Outputs in ``--out DIR``: ``sweep.csv`` (one row per cell and mode),
``sweep.json`` (with every run) and PNG plots (``sweep_<name>.png``,
``regime_map.png``), axes labelled with units.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from typing import Any

import numpy as np

from bench import propulsion as prop
from core.cli.args import BoundedList, bounded, operator_range, output_dir

HELP = "parameter sweeps (θ_ar, α, d, μ, resistance, torsional stiffness) → CSV + regime maps"

SWEEPS = ("theta_ar", "alpha", "d", "mu", "resistance", "stiffness", "map")

#: values per sweep axis: the μ × resistance map is the product of two (≤ 400 cells/mode)
MAX_VALUES = 20
#: trials per cell: every trial multiplies every cell (the default sweep has 110 cells ×
#: 2 trials ≈ 1 h on 2 cores at colon155's default time limit); 10 is ≈ 5 h
TRIALS = bounded(1, 10, "runs", integer=True)


def _op_values(field: str) -> BoundedList:
    """A list of the console's range of one operator parameter (the controller checks it)."""
    return BoundedList(operator_range(field), MAX_VALUES)


# name → (flag, unit label, default values, the allowed values)
_AXES = {
    "theta_ar": ("--theta-ar-list", "θ_ar (°)", "15,45,90,135,180", _op_values("theta_ar")),
    "alpha": ("--alpha-list", "α (°)", "0,10,20,30", _op_values("alpha")),
    "d": ("--d-list", "d (mm)", "110,130,150,170", _op_values("d")),
    "mu": ("--mu-list", "friction coefficient μ (1)", "0.003,0.01,0.02,0.04",
           BoundedList(bounded(0, 1), MAX_VALUES)),
    "resistance": ("--resistance-list",
                   "environmental resistance scale: film, nose, stricture loss (× nominal)",
                   "0.25,1,2,4", BoundedList(bounded(0, 100, "× nominal"), MAX_VALUES)),
    "stiffness": ("--stiffness-list", "wall torsional stiffness scale (× nominal)",
                  "0.25,1,4", BoundedList(bounded(0, 100, "× nominal", lo_open=True),
                                          MAX_VALUES)),
}


def add_arguments(p) -> None:
    prop.add_common_arguments(p, trials_default=2, trials=TRIALS)
    p.add_argument("--out", default="sweep_out", metavar="DIR", type=output_dir(),
                   help="folder for sweep.csv, sweep.json and the PNG plots (created if "
                   "missing)")
    p.add_argument("--only", default="theta_ar,alpha,d,mu,resistance,stiffness,map",
                   help=f"comma-separated sweeps among {', '.join(SWEEPS)}")
    for flag, unit, default, values in _AXES.values():
        p.add_argument(flag, default=default, type=values,
                       help=f"values of {unit}: {values} (default {default})")


def _cell_changes(name: str, value: float, base_world) -> tuple[dict, dict]:
    """(operator-param overrides (SI), world-param overrides) for one cell (``value`` in
    the axis's range, checked by the parser)."""
    if name == "theta_ar":
        return {"theta_ar": math.radians(value)}, {}
    if name == "alpha":
        return {"alpha": math.radians(value)}, {}
    if name == "d":
        return {"d": value * 1e-3}, {}
    if name == "mu":
        return {}, {"mu": value}
    if name == "resistance":
        return {}, resistance_changes(value, base_world)
    if name == "stiffness":
        return {}, {"wall_modulus_Pa": base_world.wall_modulus_Pa * value}
    raise ValueError(f"unknown sweep {name!r}")


def resistance_changes(scale: float, base_world) -> dict:
    """WorldParams overrides scaling every non-Coulomb resistance of the wall by ``scale``
    (≥ 0): the mucus film's coefficient, the nose/peel force, and the viscoelastic loss
    part of the stricture-opening resistance (kept a hair above zero: the wall's
    instantaneous modulus must exceed its relaxed one)."""
    de = base_world.wall_modulus_ratio - 1.0
    return {"film_coefficient_N_s_m": base_world.film_coefficient_N_s_m * scale,
            "nose_resistance_N": base_world.nose_resistance_N * scale,
            "wall_modulus_ratio": 1.0 + max(scale, 1e-6) * de}


def _parse_only(text: str) -> list[str]:
    only = [s.strip().lower() for s in text.split(",") if s.strip()]
    bad = [s for s in only if s not in SWEEPS]
    if bad or not only:
        raise ValueError(f"--only: unknown sweep(s) {bad or text!r}; allowed: "
                         f"{', '.join(SWEEPS)}")
    return only


def _cells(only: list[str], values: dict[str, list[float]], modes) -> list[tuple]:
    """(sweep, {axis: value}, mode) for every cell; θ_ar cells for RRMA only."""
    cells: list[tuple] = []
    for sw in only:
        if sw == "map":
            for mu in values["mu"]:
                for res in values["resistance"]:
                    for mode in modes:
                        cells.append(("map", {"mu": mu, "resistance": res}, mode))
            continue
        for v in values[sw]:
            for mode in modes:
                if sw == "theta_ar" and mode != "rrma":
                    continue
                cells.append((sw, {sw: v}, mode))
    return cells


def _run_specs(cells: list[tuple], args, base_world) -> tuple[list[dict], list[int]]:
    """One propulsion-run spec per cell and trial (trial k: seed SEED + k), and the index
    of the cell each belongs to."""
    specs, owners = [], []
    for ci, (_sw, axes, mode) in enumerate(cells):
        params = prop.operator_params(args, mode)
        world = {}
        for name, v in axes.items():
            op, wo = _cell_changes(name, v, base_world)
            params.update(op)
            world.update(wo)
        for k in range(args.trials):
            specs.append({"mode": mode, "seed": args.seed + k, "tube": args.tube,
                          "params": params, "world": world, "time_limit": args.time_limit,
                          "stuck_time": args.stuck_time_s, "record": None,
                          "can": args.can})
            owners.append(ci)
    return specs, owners


def _rows(cells: list[tuple], runs: list[dict], owners: list[int]) -> list[tuple[dict, list]]:
    """(CSV row, its runs) per cell: the axes, then the summary of its trials."""
    rows = []
    for ci, (sw, axes, mode) in enumerate(cells):
        cell_runs = [r for r, o in zip(runs, owners, strict=True) if o == ci]
        s = prop.summarize(cell_runs)
        row: dict[str, Any] = {"sweep": sw, "mode": mode.upper()}
        for name in ("theta_ar", "alpha", "d", "mu", "resistance", "stiffness"):
            row[name] = axes.get(name, "")
        row.update({k: s[k] for k in ("trials", "success_rate", "mean_speed_mm_s",
                                      "mean_speed_all_mm_s", "peak_twist_deg",
                                      "mean_abs_net_roll_turns", "mean_travelled_mm",
                                      "mean_loc_error_mm")})
        row["reasons"] = ";".join(f"{k}={n}" for k, n in s["reasons"].items())
        rows.append((row, cell_runs))
    return rows


def _write_tables(rows: list[tuple[dict, list]], runs: list[dict], args, wall: float) -> str:
    """``sweep.csv`` and ``sweep.json`` in ``args.out``; returns the CSV's path."""
    csv_path = os.path.join(args.out, "sweep.csv")
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0][0].keys()))
        w.writeheader()
        for row, _ in rows:
            w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    with open(os.path.join(args.out, "sweep.json"), "w") as fh:
        json.dump({"tool": "rrma-bench sweep", "tube": args.tube, "seed": args.seed,
                   "trials": args.trials, "wall_seconds": wall,
                   "sim_seconds": float(sum(r["sim_seconds"] for r in runs)),
                   "units": {n: _AXES[n][1] for n in _AXES},
                   "cells": [dict(row, runs=rs) for row, rs in rows]}, fh, indent=1)
    return csv_path


def _print_rows(rows: list[tuple[dict, list]]) -> None:
    for row, _ in rows:
        axes_txt = ", ".join(f"{k}={row[k]}" for k in _AXES if row[k] != "")
        sp = row["mean_speed_all_mm_s"]
        print(f"  {row['sweep']:<10} {row['mode']:<4} {axes_txt:<28} success "
              f"{row['success_rate'] * 100:5.0f}%  speed(all) "
              f"{'—' if sp is None else f'{sp:.2f}'} mm/s  twist {row['peak_twist_deg']:.0f}°",
              file=sys.stdout)


def run(args) -> int:
    modes = prop.parse_modes(args.modes)
    prop.check_common(args, trials=TRIALS)
    only = _parse_only(args.only)
    from hardware.sim.params import WorldParams

    base_world = WorldParams()
    # lists of numbers in each axis's range (the parser's types)
    values = {n: getattr(args, _AXES[n][0].lstrip("-").replace("-", "_")) for n in _AXES}
    cells = _cells(only, values, modes)
    specs, owners = _run_specs(cells, args, base_world)
    if not specs:
        raise ValueError("--only/--modes: nothing to run (θ_ar applies to rrma only)")
    os.makedirs(args.out, exist_ok=True)
    wall0 = time.perf_counter()
    runs = prop.run_specs(specs, args.jobs, not args.no_progress, "sweep")
    wall = time.perf_counter() - wall0
    rows = _rows(cells, runs, owners)
    csv_path = _write_tables(rows, runs, args, wall)
    pngs = _plots(rows, only, modes, args.out)
    print(f"rrma-bench sweep: {len(specs)} runs in {wall:.0f} s → {csv_path}, "
          f"{', '.join(pngs)}")
    _print_rows(rows)
    return 0


def _plots(rows, only, modes, out) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for sw in only:
        if sw == "map":
            continue
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
        for mode in modes:
            rs = [r for r, _ in rows if r["sweep"] == sw and r["mode"] == mode.upper()]
            if not rs:
                continue
            x = [r[sw] for r in rs]
            a1.plot(x, [r["success_rate"] * 100 for r in rs], "o-", label=mode.upper())
            a2.plot(x, [np.nan if r["mean_speed_all_mm_s"] is None else r["mean_speed_all_mm_s"]
                        for r in rs], "o-", label=mode.upper())
        a1.set_xlabel(_AXES[sw][1])
        a2.set_xlabel(_AXES[sw][1])
        a1.set_ylabel("success rate (%)")
        a2.set_ylabel("mean speed, all runs (mm/s)")
        a1.set_ylim(-5, 105)
        a1.legend()
        a1.grid(alpha=0.3)
        a2.grid(alpha=0.3)
        f = os.path.join(out, f"sweep_{sw}.png")
        fig.savefig(f, dpi=110)
        plt.close(fig)
        files.append(f)
    if "map" in only:
        maprows = [r for r, _ in rows if r["sweep"] == "map"]
        mus = sorted({r["mu"] for r in maprows})
        res = sorted({r["resistance"] for r in maprows})
        fig, axs = plt.subplots(1, len(modes), figsize=(4.6 * len(modes), 4.2), squeeze=False,
                                constrained_layout=True)
        fig.suptitle("mean speed of all runs (colour) and success rate (text) per cell")
        vmax = max([r["mean_speed_all_mm_s"] or 0.0 for r in maprows] + [1e-3])
        for ax, mode in zip(axs[0], modes, strict=True):
            grid = np.full((len(res), len(mus)), np.nan)
            succ = np.zeros_like(grid)
            for r in maprows:
                if r["mode"] == mode.upper():
                    i, j = res.index(r["resistance"]), mus.index(r["mu"])
                    grid[i, j] = r["mean_speed_all_mm_s"] or 0.0
                    succ[i, j] = r["success_rate"]
            im = ax.imshow(grid, origin="lower", aspect="auto", vmin=0, vmax=vmax, cmap="viridis")
            for i in range(len(res)):
                for j in range(len(mus)):
                    ax.text(j, i, f"{succ[i, j] * 100:.0f}%", ha="center", va="center",
                            color="w" if grid[i, j] < 0.6 * vmax else "k", fontsize=8)
            ax.set_xticks(range(len(mus)), [f"{m:g}" for m in mus])
            ax.set_yticks(range(len(res)), [f"{r:g}" for r in res])
            ax.set_xlabel(_AXES["mu"][1])
            if ax is axs[0][0]:
                ax.set_ylabel(_AXES["resistance"][1])
            ax.set_title(mode.upper())
        fig.colorbar(im, ax=axs[0].tolist(), label="mean speed, all runs (mm/s)")
        f = os.path.join(out, "regime_map.png")
        fig.savefig(f, dpi=110)
        plt.close(fig)
        files.append(f)
    return files
