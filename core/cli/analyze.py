"""rrma-analyze: the RRMA model's forces and the volvulus analysis (paper Sec. III).

Subcommands
  forces    f, f_p, f_l, f_r over one actuator revolution (Fig. 2(e)), any α, β, d, heading.
  volvulus  normal force and signed wall friction over one CRMA / RRMA cycle (Fig. 3(c)(d)),
            net twist per cycle, and max/mean normal force against θ_ar (Fig. 6(b) theory).

Angles on the command line in degrees, lengths in m, moments in A·m². ``--json -``
prints JSON only on stdout; ``--csv PATH`` writes a tidy CSV; ``--plot PNG`` a figure.
See docs/analysis.md and DESIGN.md contracts 1 and 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

from core import analysis, tissue_figures
from core.cli.args import BadArguments, Bounded, BoundedList, OneLineParser, bounded, output_file

PROG = "rrma-analyze"


# --------------------------------------------------------------------------
# Argument ranges (core.cli.args): each message names the value and the range
# --------------------------------------------------------------------------

#: α: ±90° puts r along the heading (no propulsion, the model's frame degenerates)
ALPHA_DEG = bounded(-90, 90, "°", lo_open=True, hi_open=True)
BETA_DEG = bounded(-180, 180, "°")
#: d: 4 cm ≈ the 50 mm sphere's radius + the capsule's (8 mm) + a few mm of wall, closer
#: the dipole model is meaningless; 0.5 m: the force is then < 1 % of d = 0.15 m's
D_M = bounded(0.04, 0.5, "m")
#: moments: a 10 mm cube of NdFeB (≈ 1 A·m²) … a 110 mm sphere (≈ 1000 A·m²) as the
#: actuator; a 1 mm cube (0.001 A·m²) … a 25 mm cube (≈ 10 A·m²) in the capsule
M_ACTUATOR = bounded(1.0, 1000.0, "A·m²")
M_CAPSULE = bounded(0.001, 10.0, "A·m²")
#: θ_ax sampling: 0.01° is 36 000 samples per revolution (0.5 s); volvulus keeps a cycle
#: per θ_ar step for the Fig. 6(b) curve, memory ∝ 1/step² (0.05°: ≈ 0.4 GB, 3 s)
STEP_FORCES_DEG = bounded(0.01, 90, "°")
STEP_VOLVULUS_DEG = bounded(0.05, 90, "°")
#: μ of the shell on tissue: 0.003–0.04 measured on intestine; 1 is already rubber on wood
MU = bounded(0.0, 1.0)
#: θ_ar list: each RRMA half-range, at most 50 (a cycle each, a plot column each)
THETA_AR_DEG = BoundedList(bounded(0.1, 180, "°"), 50)


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError("not a finite number")
    return v


def heading_vec(text: str) -> np.ndarray:
    """``X,Y,Z`` → unit vector; three finite numbers, not all zero."""
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    msg = f"must be three finite numbers X,Y,Z, not all zero, got {text!r}"
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(msg)
    try:
        v = np.array([_number(p) for p in parts])
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(msg) from None
    scale = float(np.max(np.abs(v)))  # 1e308,1e308,0 must not overflow the norm
    if scale < 1e-12:
        raise argparse.ArgumentTypeError(msg)
    v = v / scale
    return v / np.linalg.norm(v)


def theta_ar_list(text: str) -> list[tuple[str, float]]:
    """``10,30,22.5`` → [(key, degrees)], every angle in THETA_AR_DEG's range."""
    return [(analysis.theta_ar_key(v), v) for v in THETA_AR_DEG(text)]


MODES = ("crma", "rrma")


def mode_list(text: str) -> list[str]:
    """``crma,rrma`` → list of modes for the volvulus analysis."""
    parts = [p.strip().lower() for p in text.split(",") if p.strip()]
    bad = [p for p in parts if p not in MODES]
    if bad or not parts:
        extra = " (DMA holds θ_ax = 180°: no spin, no friction)" if "dma" in bad else ""
        raise argparse.ArgumentTypeError(
            f"must be a comma-separated subset of {', '.join(MODES)}, got {text!r}{extra}"
        )
    return list(dict.fromkeys(parts))


# --------------------------------------------------------------------------
# Parser
# --------------------------------------------------------------------------

_NUMERIC_VALUE = re.compile(r"^-[\d.]")


def _join_negative_values(argv: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """Let ``--heading -1,0,0`` work: argparse would read ``-1,0,0`` as an option."""
    takes_value = set()
    for action in parser._actions:  # top level + subparsers
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                for a in sub._actions:
                    if a.option_strings and a.nargs is None:
                        takes_value.update(a.option_strings)
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in takes_value and i + 1 < len(argv) and _NUMERIC_VALUE.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
        else:
            out.append(a)
            i += 1
    return out


def _add_outputs(p: argparse.ArgumentParser) -> None:
    """--json/--csv/--plot: checked at start (the directory exists, not a directory)."""
    p.add_argument("--json", metavar="PATH|-", type=output_file(stdout=True),
                   help="write JSON to PATH ('-' = stdout only); its directory must exist")
    p.add_argument("--csv", metavar="PATH", type=output_file(),
                   help="write a tidy CSV table to PATH; its directory must exist")
    p.add_argument("--plot", metavar="PNG", type=output_file(),
                   help="write a figure (PNG) to this path; its directory must exist")
    p.add_argument("--paper-view", action="store_true",
                   help="plot as the paper does: forces normalized to their largest value "
                   "(Fig. 2(e)); cycles against θ_ax itself (Fig. 3(c, d)) instead of the "
                   "actuator's travel")


def _add_common(p: argparse.ArgumentParser, step: Bounded) -> None:
    """--d, --m-actuator, --m-capsule and --step (its range per subcommand)."""
    p.add_argument("--d", type=D_M, default=analysis.DEFAULT_D, metavar="M",
                   help=f"capsule–actuator distance, in {D_M} (default 0.15)")
    ma, mc = analysis.DEFAULT_M_ACTUATOR, analysis.DEFAULT_M_CAPSULE
    p.add_argument("--m-actuator", type=M_ACTUATOR, default=ma, metavar="AM2",
                   help=f"actuator moment, in {M_ACTUATOR} (default {ma:.4g}: N42 sphere Ø 50 mm)")
    p.add_argument("--m-capsule", type=M_CAPSULE, default=mc, metavar="AM2",
                   help=f"capsule moment, in {M_CAPSULE} (default {mc:.4g}: N38SH ring "
                   "12.8/9/15 mm)")
    p.add_argument("--step", type=step, default=1.0, metavar="DEG",
                   help=f"θ_ax sampling step, in {step} (default 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True, metavar="SUBCOMMAND",
                                parser_class=OneLineParser)

    f = sub.add_parser(
        "forces", help="f, f_p, f_l, f_r over one actuator revolution (Fig. 2(e))",
        description="Magnetic force on the capsule (eq. 7) over one actuator revolution and its "
        "split into f_p (along the heading), f_l (normal of plane U) and f_r (the rest). "
        "Capsule at the origin, ω_c = ω_dc = heading (DESIGN.md contract 1).",
    )
    f.add_argument("--alpha", type=ALPHA_DEG, default=10.0, metavar="DEG",
                   help=f"α, in {ALPHA_DEG} (default 10)")
    f.add_argument("--beta", type=BETA_DEG, default=0.0, metavar="DEG",
                   help=f"β, in {BETA_DEG} (default 0)")
    f.add_argument("--heading", type=heading_vec, default=np.array(analysis.DEFAULT_HEADING),
                   metavar="X,Y,Z", help="desired heading ω_dc (world frame, normalized; "
                   "default 1,0,0)")
    _add_common(f, STEP_FORCES_DEG)
    _add_outputs(f)

    v = sub.add_parser(
        "volvulus",
        help="normal force and wall friction over CRMA/RRMA cycles (Fig. 3(c, d), 6(b))",
        description="Normal force (= |lateral magnetic force|) and signed friction on the wall "
        "over one actuator cycle, for CRMA and for RRMA at each θ_ar, with the net twist per "
        "cycle; and the max/mean normal force against θ_ar from 0 to 90 degrees. α = β = 0 "
        "as in Sec. III-B (DESIGN.md contract 2).",
    )
    v.add_argument("--theta-ar", type=theta_ar_list, default=theta_ar_list("10,30,50,70,90"),
                   metavar="LIST", help=f"RRMA half-ranges θ_ar: {THETA_AR_DEG}, each larger "
                   "than --step (default 10,30,50,70,90)")
    mu_lo, mu_hi = tissue_figures.WALL_FRICTION_MU_MEASURED
    v.add_argument("--mu", type=MU, default=analysis.DEFAULT_MU, metavar="MU",
                   help=f"wall friction coefficient of the capsule's shell, in {MU} (default "
                   f"{analysis.DEFAULT_MU:g}, an estimate: {mu_lo:g}-{mu_hi:g} measured on "
                   "intestine)")
    v.add_argument("--heading", type=heading_vec, default=np.array(analysis.DEFAULT_HEADING),
                   metavar="X,Y,Z", help="tube axis = heading (normalized; default 1,0,0)")
    v.add_argument("--modes", type=mode_list, default=list(MODES), metavar="LIST",
                   help="which cycles to compute: subset of crma,rrma (default both)")
    _add_common(v, STEP_VOLVULUS_DEG)
    _add_outputs(v)
    return parser


# --------------------------------------------------------------------------
# Output helpers
# --------------------------------------------------------------------------


def _write_json(data: dict, dest: str) -> None:
    text = json.dumps(data, allow_nan=False)
    if dest == "-":
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    else:
        Path(dest).write_text(text + "\n", encoding="utf-8")


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _info(msg: str) -> None:
    print(msg, file=sys.stderr)


def _curve_csv_path(path: Path) -> Path:
    return path.with_name(path.stem + "_vs_theta_ar" + (path.suffix or ".csv"))


# --------------------------------------------------------------------------
# Plots (matplotlib imported lazily, Agg backend)
# --------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_forces(res: analysis.ForcesResult, path: str, theta_ar_deg: float = 90.0,
                paper_view: bool = False) -> None:
    """Fig. 2(e)-like: |f_p|, |f_l|, |f_r| over one revolution (mN, or with ``paper_view``
    normalized to the largest of them as in the paper), dashed means, the RRMA range at
    θ_ar shaded and its centre (180°) dashed."""
    plt = _pyplot()
    s = res.split
    t = np.degrees(s.theta_ax)
    peak = max(float(np.max(np.linalg.norm(a, axis=1))) for a in (s.f_p, s.f_l, s.f_r))
    scale = 1.0 / peak if paper_view and peak > 0 else 1e3
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    ax.axvspan(180 - theta_ar_deg, 180 + theta_ar_deg, color="tab:red", alpha=0.12,
               label=f"RRMA range, θ_ar = {theta_ar_deg:g}°")
    ax.axvline(180, color="tab:red", ls="--", lw=1)
    means = res.means()
    for key, arr, color, label in (
        ("f_p", s.f_p, "tab:blue", "propulsive |f_p|"),
        ("f_l", s.f_l, "tab:orange", "lateral |f_l|"),
        ("f_r", s.f_r, "tab:green", "remainder |f_r|"),
    ):
        ax.plot(t, scale * np.linalg.norm(arr, axis=1), color=color, label=label)
        ax.axhline(scale * means[key], color=color, ls="--", lw=1)
    ax.set_xlim(0, 360)
    ax.set_xticks(range(0, 361, 45))
    ax.set_xlabel("θ_ax (°)")
    ax.set_ylabel(f"force (normalized, 1 = {peak * 1e3:.3g} mN)" if paper_view
                  else "force (mN)")
    h = res.heading
    ax.set_title(
        f"Force on the capsule over one actuator revolution: α = {math.degrees(res.alpha):g}°, "
        f"β = {math.degrees(res.beta):g}°, d = {res.d * 1e3:g} mm, heading "
        f"({h[0]:.3g}, {h[1]:.3g}, {h[2]:.3g})\n"
        f"m_a = {res.m_actuator:.4g} A·m², m_c = {res.m_capsule:.4g} A·m²; dashed: means "
        "(cf. the paper's Fig. 2(e))",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _travel_deg(theta_ax: np.ndarray) -> np.ndarray:
    """Actuator travel since the cycle start (°): a time axis at constant speed."""
    return np.concatenate([[0.0], np.cumsum(np.abs(np.diff(np.degrees(theta_ax))))])


def _cycle_axis(c, paper_view: bool) -> tuple[np.ndarray, tuple[float, float], str]:
    """x values, x-range and label of one cycle's column: the actuator's travel in the
    cycle (0 to its end), or with ``paper_view`` θ_ax itself over the cycle's range."""
    if paper_view:
        x = np.degrees(c.theta_ax)
        return x, (float(x.min()), float(x.max())), "θ_ax (°)"
    x = _travel_deg(c.theta_ax)
    return x, (0.0, float(x[-1])), "actuator travel in the cycle (°)"


def plot_volvulus(res: analysis.VolvulusResult, path: str, modes: list[str],
                  paper_view: bool = False) -> None:
    """Fig. 3(c)(d)-like cycles (normalized to the largest normal force; one x-range per
    column, shared by its normal-force and friction rows) and the Fig. 6(b)-like max/mean
    normal force against θ_ar (mN)."""
    plt = _pyplot()
    series = []
    if "crma" in modes:
        series.append(("CRMA", res.crma))
    if "rrma" in modes:
        series += [(f"RRMA θ_ar = {k}°", c) for k, c in res.rrma.items()]
    ncol = len(series)
    fig = plt.figure(figsize=(max(8, 2.3 * ncol), 8), constrained_layout=True)
    grid = fig.add_gridspec(3, ncol)
    peak = max(c.normal_max for _, c in series)
    peak = peak if peak > 0 else 1.0
    fpeak = res.mu * peak if res.mu > 0 else 1.0
    for j, (name, c) in enumerate(series):
        x, xlim, xlabel = _cycle_axis(c, paper_view)
        a1 = fig.add_subplot(grid[0, j])
        a1.plot(x, c.normal / peak, color="tab:blue")
        a1.set_ylim(-0.05, 1.05)
        a1.set_title(name, fontsize=9)
        a2 = fig.add_subplot(grid[1, j], sharex=a1)
        a2.plot(x, c.friction / fpeak, color="tab:orange")
        a2.axhline(0, color="k", lw=0.5)
        a2.set_ylim(-1.05, 1.05)
        a2.set_title(f"net twist {round(c.net_twist, 2) + 0.0:+.2f}", fontsize=9)
        a2.set_xlabel(xlabel, fontsize=8)
        a1.set_xlim(*xlim)  # the column's one x-range (a2 shares it)
        if j == 0:
            a1.set_ylabel(f"normal force\n(normalized, 1 = {peak * 1e3:.3g} mN)", fontsize=8)
            a2.set_ylabel(f"friction (normalized,\n+ = CRMA twist, μ = {res.mu:g})", fontsize=8)
        for a in (a1, a2):
            a.tick_params(labelsize=7)
            a.grid(alpha=0.3)
    a3 = fig.add_subplot(grid[2, :])
    ct = np.degrees(res.curve_theta_ar)
    a3.plot(ct, 1e3 * res.curve_normal_max, color="tab:blue", label="max normal force")
    a3.plot(ct, 1e3 * res.curve_normal_mean, color="tab:blue", ls="--",
            label="mean normal force")
    a3.set_xlabel("θ_ar (°)")
    a3.set_ylabel("normal force (mN)")
    a3.set_xlim(0, 90)
    a3.set_title(f"Normal force against θ_ar over one RRMA cycle (theory, cf. Fig. 6(b)); "
                 f"d = {res.d * 1e3:g} mm, α = β = 0", fontsize=9)
    a3.grid(alpha=0.3)
    a3.legend(fontsize=8)
    fig.suptitle("Normal force and wall friction over one actuator cycle (cf. the paper's "
                 "Fig. 3(c, d))", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------
# Subcommands
# --------------------------------------------------------------------------


def _check_sampling(args) -> None:
    """Each RRMA leg needs two samples at least: θ_ar > step (else the cycle is
    [π, π+θ_ar, π, π−θ_ar, π] and its net twist is meaningless, 1/3 instead of 0)."""
    for key, v in getattr(args, "theta_ar", []):
        if not v > args.step:
            raise ValueError(f"argument --theta-ar: {key} needs a --step below it (two samples "
                             f"per leg of the RRMA cycle at least); --step is {args.step:g}")


def run_forces(args) -> int:
    res = analysis.forces_over_revolution(
        alpha=math.radians(args.alpha), beta=math.radians(args.beta), d=args.d,
        heading=args.heading, m_actuator=args.m_actuator, m_capsule=args.m_capsule,
        step=math.radians(args.step),
    )
    data = res.to_dict()
    if args.json:
        _write_json(data, args.json)
    if args.csv:
        _write_csv(Path(args.csv), *res.csv_rows())
        _info(f"wrote {args.csv}")
    if args.plot:
        plot_forces(res, args.plot, paper_view=args.paper_view)
        _info(f"wrote {args.plot}")
    if not (args.json or args.csv or args.plot):
        m = res.means()
        print(f"actuator position (m): {np.round(res.pose.p_actuator, 6).tolist()}")
        print(f"actuator axis ω_a:     {np.round(res.pose.axis, 6).tolist()}")
        print("mean over one revolution (mN): " + ", ".join(
            f"|{k}| {1e3 * v:.3f}" for k, v in m.items()))
    return 0


def run_volvulus(args) -> int:
    keys = [k for k, _ in args.theta_ar]
    res = analysis.volvulus_analysis(
        theta_ar=[math.radians(v) for _, v in args.theta_ar], d=args.d, mu=args.mu,
        step=math.radians(args.step), heading=args.heading, m_actuator=args.m_actuator,
        m_capsule=args.m_capsule,
    )
    data = res.to_dict()
    # keys formatted from the user's text (e.g. "22.5"), in the order given
    data["rrma"] = {k: data["rrma"][analysis.theta_ar_key(v)] for k, v in args.theta_ar}
    for m in MODES:
        if m not in args.modes:
            data.pop(m, None)
    data["modes"] = args.modes
    if args.json:
        _write_json(data, args.json)
    if args.csv:
        header, rows = res.csv_rows()
        rows = [r for r in rows if r[0] in args.modes]
        _write_csv(Path(args.csv), header, rows)
        curve = _curve_csv_path(Path(args.csv))
        _write_csv(curve, *res.curve_csv_rows())
        _info(f"wrote {args.csv} and {curve}")
    if args.plot:
        plot_volvulus(res, args.plot, args.modes, paper_view=args.paper_view)
        _info(f"wrote {args.plot}")
    if not (args.json or args.csv or args.plot):
        print(f"{'cycle':>14} {'normal max (mN)':>16} {'normal mean (mN)':>17} {'net twist':>10}")
        table = []
        if "crma" in args.modes:
            table.append(("CRMA", res.crma))
        if "rrma" in args.modes:
            table += [(f"RRMA {k}°", res.rrma[k]) for k in dict.fromkeys(keys)]
        for name, c in table:
            print(f"{name:>14} {1e3 * c.normal_max:16.3f} {1e3 * c.normal_mean:17.3f} "
                  f"{round(c.net_twist, 3) + 0.0:10.3f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(_join_negative_values(argv, parser))
    except BadArguments as e:  # already printed on one line
        return int(e.code or 2)
    try:
        _check_sampling(args)
        if args.cmd == "forces":
            return run_forces(args)
        return run_volvulus(args)
    except ValueError as e:
        print(f"{PROG} {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{PROG} {args.cmd}: error: cannot write output: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
