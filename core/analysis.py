"""Analyses of the RRMA model behind ``rrma-analyze`` (paper Sec. III, Figs. 2(e), 3(c, d), 6(b)).

Pure functions over :mod:`core.actuation`; SI units inside (rad, m, A·m², N).
Results are small frozen dataclasses with a ``to_dict()`` that produces the JSON
of DESIGN.md contracts 1 (``forces``) and 2 (``volvulus``) — degrees appear only
in keys ending ``_deg``.

Forces over one revolution (Fig. 2(e))
    Capsule at the origin, ω_c = ω_dc = heading; the actuator sits where eq. (4)
    puts it for (α, β, d) and turns about ω̂_a (eq. 3). For each θ_ax the force of
    eq. (7) on the capsule (moment from eq. 6) is split into f_p (along ω̂_dc), f_l
    (along the normal of plane U) and f_r (the rest).

Volvulus (Sec. III-B, Fig. 3(c)(d))
    α = β = 0. The capsule presses on the wall with the lateral force:
    normal = |f · n̂_U|. The capsule spins about ω̂_dc following its moment; the
    friction on the wall is μ·normal along the capsule's surface velocity at the
    contact, and its torque about the tube axis has the sign of the spin whichever
    side the capsule touches (contact c = ±R n̂, v ∝ ω̂ × c ⇒ ω̂·(c × v̂) = R·sign(spin)).
    So ``friction = μ · normal · sign(spin)``, with the spin read numerically from
    consecutive samples of the moment's angle about ω̂_dc and normalized so that +
    is the sense CRMA (θ_ax increasing) gives. ``net_twist`` = Σ friction / Σ |friction|
    over the listed samples of one cycle: +1 means every sample twists one way, 0
    means the twists cancel.

    Cycles (time order, endpoints included, in equal increments of ``step`` — or
    slightly less where ``step`` does not divide a leg, see ``_segment``):
    CRMA 0 → 360°; RRMA for θ_ar: 180° → 180° + θ_ar → 180° − θ_ar → 180°.

μ is a model input: the Coulomb coefficient of the capsule's shell on the wall, the
same quantity as the simulated world's ``WorldParams.mu``. ``DEFAULT_MU`` is
:data:`core.tissue_figures.WALL_FRICTION_MU` (0.03, an *estimate*: the middle of the
0.01–0.05 of PHYSICS.md's slip law, inside the 0.0004–0.054 measured on intestine against
polymers and steel); every friction value is proportional to it, so normalized plots do
not depend on it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core import actuation, magnetics, tissue_figures

#: Paper's operating point (Sec. IV): α = 10°, β = 0°, d = 15 cm, θ_ar = 90°.
DEFAULT_ALPHA = math.radians(10.0)  # rad
DEFAULT_BETA = 0.0  # rad
DEFAULT_D = 0.15  # m
DEFAULT_HEADING = (1.0, 0.0, 0.0)  # world frame, normalized before use
DEFAULT_STEP = math.radians(1.0)  # rad, largest θ_ax increment between samples
DEFAULT_THETA_AR = tuple(math.radians(v) for v in (10.0, 30.0, 50.0, 70.0, 90.0))  # rad
#: Wall friction coefficient (1), capsule shell on the wall: its one home, with source and
#: range, is :data:`core.tissue_figures.WALL_FRICTION_MU` (an *estimate*).
DEFAULT_MU = tissue_figures.WALL_FRICTION_MU
#: Magnet moments (A·m²): the paper's actuator sphere and capsule ring (core.magnetics).
DEFAULT_M_ACTUATOR = magnetics.ACTUATOR_N42_SPHERE_50MM.moment
DEFAULT_M_CAPSULE = magnetics.CAPSULE_N38SH_RING.moment
#: θ_ar range of the Fig. 6(b) theory curve (rad).
CURVE_THETA_AR_MAX = math.radians(90.0)

MAX_STEP = math.pi / 2  # rad; coarser sampling cannot resolve a cycle


# --------------------------------------------------------------------------
# Input checks (one place; messages name the argument and the allowed range)
# --------------------------------------------------------------------------


def _check_finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value}")
    return v


def check_alpha(alpha: float) -> float:
    """α (rad) must lie in (−90°, 90°): at ±90° r ∥ ω_dc and plane U is undefined."""
    a = _check_finite("alpha", alpha)
    if not -math.pi / 2 < a < math.pi / 2:
        raise ValueError(
            f"alpha must be in (-90°, 90°) (at ±90° r is parallel to the heading and "
            f"plane U is undefined), got {math.degrees(a):.6g}°"
        )
    return a


def check_beta(beta: float) -> float:
    """β (rad) must lie in [−180°, 180°]."""
    b = _check_finite("beta", beta)
    if not -math.pi <= b <= math.pi:
        raise ValueError(f"beta must be in [-180°, 180°], got {math.degrees(b):.6g}°")
    return b


def check_positive(name: str, value: float, unit: str) -> float:
    v = _check_finite(name, value)
    if not v > 0:
        raise ValueError(f"{name} must be > 0 {unit}, got {value}")
    return v


def check_step(step: float) -> float:
    """Sampling step (rad) in (0°, 90°]."""
    s = _check_finite("step", step)
    if not 0 < s <= MAX_STEP:
        raise ValueError(
            f"step must be in (0°, {math.degrees(MAX_STEP):g}°], got {math.degrees(s):.6g}°"
        )
    return s


def check_theta_ar(theta_ar: float) -> float:
    """RRMA half-range θ_ar (rad) in (0°, 180°]."""
    t = _check_finite("theta_ar", theta_ar)
    if not 0 < t <= math.pi + 1e-12:
        raise ValueError(f"theta_ar must be in (0°, 180°], got {math.degrees(t):.6g}°")
    return min(t, math.pi)


def _check_common(d: float, heading, m_actuator: float, m_capsule: float, step: float):
    """The inputs both analyses take, checked: (d (m), m_actuator, m_capsule (A·m²),
    step (rad), unit heading)."""
    d = check_positive("d", d, "m")
    m_actuator = check_positive("m_actuator", m_actuator, "A·m²")
    m_capsule = check_positive("m_capsule", m_capsule, "A·m²")
    return d, m_actuator, m_capsule, check_step(step), check_heading(heading)


def check_heading(heading) -> np.ndarray:
    """Heading → unit vector; must be three finite numbers, not all zero."""
    h = np.asarray(heading, dtype=float)
    if h.shape != (3,):
        raise ValueError(f"heading must be three numbers X,Y,Z, got shape {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError(f"heading must be finite, got {h.tolist()}")
    if np.linalg.norm(h) < 1e-12:
        raise ValueError(f"heading must be non-zero, got {h.tolist()}")
    return h / np.linalg.norm(h)


# --------------------------------------------------------------------------
# Angle sequences
# --------------------------------------------------------------------------


def _deg_list(theta) -> list[float]:
    """rad → deg for JSON, rounded to 1e-9° so 30° prints as 30.0, not 29.999999999999996."""
    return np.round(np.degrees(np.asarray(theta, dtype=float)), 9).tolist()


def _segment(a: float, b: float, step: float) -> np.ndarray:
    """a → b inclusive in equal increments of at most ``step`` (rad).

    Exactly ``step`` when it divides |b − a|; otherwise ⌈|b − a| / step⌉ equal parts,
    so the segment ends exactly on ``b``.
    """
    n = max(1, math.ceil(abs(b - a) / step - 1e-9))
    return np.linspace(a, b, n + 1)


def revolution_angles(step: float = DEFAULT_STEP) -> np.ndarray:
    """θ_ax over one revolution, 0 → 2π inclusive (rad)."""
    return _segment(0.0, 2.0 * math.pi, check_step(step))


def crma_cycle(step: float = DEFAULT_STEP) -> np.ndarray:
    """One CRMA actuator cycle in time order: θ_ax 0 → 2π (rad), endpoints included."""
    return revolution_angles(step)


def rrma_cycle(theta_ar: float, step: float = DEFAULT_STEP) -> np.ndarray:
    """One RRMA cycle in time order: π → π + θ_ar → π − θ_ar → π (rad).

    All legs use the same offsets from 180° (equal increments θ_ar / ⌈θ_ar / step⌉),
    so the cycle is sampled symmetrically and hits its turning points exactly.
    θ_ar = 0 gives the single sample [π] (the actuator at rest, used as the start of
    the Fig. 6(b) curve).
    """
    step = check_step(step)
    if theta_ar == 0:
        return np.array([math.pi])
    t = check_theta_ar(theta_ar)
    u = _segment(0.0, t, step)  # offsets from 180°, shared by all legs
    up = math.pi + u
    down = np.concatenate([math.pi + u[-2::-1], math.pi - u[1:]])
    back = math.pi - u[-2::-1]
    return np.concatenate([up, down, back])


# --------------------------------------------------------------------------
# Forces over one revolution (Fig. 2(e); contract 1)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ForcesResult:
    """The force split over θ_ax for one actuator pose (all SI, world frame)."""

    alpha: float  # rad
    beta: float  # rad
    d: float  # m
    heading: np.ndarray  # (3,) unit ω̂_dc = ω̂_c
    m_actuator: float  # A·m²
    m_capsule: float  # A·m²
    step: float  # rad
    pose: actuation.ActuatorPose
    split: actuation.ForceSplit
    field: np.ndarray  # (n, 3) T, actuator field at the capsule

    @property
    def theta_ax(self) -> np.ndarray:
        return self.split.theta_ax

    @property
    def plane_normal(self) -> np.ndarray:
        return self.pose.plane_normal()

    def means(self) -> dict[str, float]:
        """Mean magnitudes (N) over one revolution (last sample = first, excluded)."""
        s = self.split
        out = {}
        for key, arr in (("f", s.f), ("f_p", s.f_p), ("f_l", s.f_l), ("f_r", s.f_r)):
            out[key] = float(np.mean(np.linalg.norm(arr[:-1], axis=1)))
        return out

    def to_dict(self) -> dict:
        s = self.split
        n = self.plane_normal
        means = self.means()
        return {
            "theta_ax_deg": _deg_list(s.theta_ax),
            "f": s.f.tolist(),
            "f_p": s.f_p.tolist(),
            "f_l": s.f_l.tolist(),
            "f_r": s.f_r.tolist(),
            "actuator_position": self.pose.p_actuator.tolist(),
            "actuator_axis": self.pose.axis.tolist(),
            # extras (inputs echoed and derived quantities)
            "capsule_position": self.pose.p_capsule.tolist(),
            "heading": self.heading.tolist(),
            "plane_normal": n.tolist(),
            "alpha_deg": math.degrees(self.alpha),
            "beta_deg": math.degrees(self.beta),
            "d": self.d,
            "m_actuator": self.m_actuator,
            "m_capsule": self.m_capsule,
            "step_deg": math.degrees(self.step),
            "theta_az_deg": math.degrees(self.pose.theta_az),
            "theta_ay_deg": math.degrees(self.pose.theta_ay),
            "f_p_signed_N": (s.f @ self.heading).tolist(),
            "f_l_signed_N": (s.f @ n).tolist(),
            "field_at_capsule_T": self.field.tolist(),
            "capsule_moment_dir": s.m_capsule_dir.tolist(),
            "mean_norm_N": means,
        }

    def csv_rows(self) -> tuple[list[str], list[list]]:
        """Tidy table: one row per (θ_ax, component)."""
        header = ["theta_ax_deg", "component", "x_N", "y_N", "z_N", "norm_N"]
        rows = []
        s = self.split
        deg = _deg_list(s.theta_ax)
        for i, t in enumerate(deg):
            for key, arr in (("f", s.f), ("f_p", s.f_p), ("f_l", s.f_l), ("f_r", s.f_r)):
                v = arr[i]
                rows.append([float(t), key, *map(float, v), float(np.linalg.norm(v))])
        return header, rows


def forces_over_revolution(
    alpha: float = DEFAULT_ALPHA,
    beta: float = DEFAULT_BETA,
    d: float = DEFAULT_D,
    heading=DEFAULT_HEADING,
    m_actuator: float = DEFAULT_M_ACTUATOR,
    m_capsule: float = DEFAULT_M_CAPSULE,
    step: float = DEFAULT_STEP,
    theta_ax=None,
) -> ForcesResult:
    """f, f_p, f_l, f_r over one actuator revolution (Fig. 2(e)); capsule at the origin.

    Angles in rad, d in m, moments in A·m². ``theta_ax`` (rad) overrides the default
    0 → 2π sampling at ``step``.
    """
    alpha, beta = check_alpha(alpha), check_beta(beta)
    d, m_actuator, m_capsule, step, w = _check_common(d, heading, m_actuator, m_capsule, step)
    pose = actuation.actuator_pose(np.zeros(3), w, d, alpha, beta)
    t = revolution_angles(step) if theta_ax is None else np.atleast_1d(np.asarray(theta_ax, float))
    split = actuation.force_split(pose, t, m_actuator, m_capsule)
    field = magnetics.dipole_field(pose.p_capsule, pose.p_actuator, m_actuator * pose.moment_dir(t))
    return ForcesResult(alpha, beta, d, w, m_actuator, m_capsule, step, pose, split, field)


# --------------------------------------------------------------------------
# Volvulus (Sec. III-B, Fig. 3(c)(d), Fig. 6(b); contract 2)
# --------------------------------------------------------------------------


def moment_angle(m_dir: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle (rad, wrapped) of vectors (n, 3) about the unit ``axis``, right-handed."""
    frame = actuation.heading_frame(axis)  # columns: axis, e1, e2 with axis × e1 = e2
    e1, e2 = frame[:, 1], frame[:, 2]
    return np.arctan2(m_dir @ e2, m_dir @ e1)


def spin_sign(angles: np.ndarray) -> np.ndarray:
    """Sign of d(angle)/dt at each sample of a time-ordered sequence (−1, −½, 0, ½, 1).

    The mean of the signs of the backward and forward wrapped differences: ±1 while
    turning, 0 at an instantaneous reversal, ±½ where the motion starts/stops; the
    first/last sample use their one available side.
    """
    a = np.asarray(angles, dtype=float)
    if a.size < 2:
        return np.zeros_like(a)
    diff = np.angle(np.exp(1j * np.diff(a)))  # wrapped to (−π, π]
    s = np.sign(diff)
    bwd = np.concatenate([s[:1], s])
    fwd = np.concatenate([s, s[-1:]])
    return 0.5 * (bwd + fwd)


@dataclass(frozen=True)
class CycleResult:
    """Normal force and signed friction over one actuator cycle (SI)."""

    theta_ax: np.ndarray  # (n,) rad, time order
    lateral: np.ndarray  # (n,) N, f · n̂_U (signed)
    normal: np.ndarray  # (n,) N, |f · n̂_U|
    spin: np.ndarray  # (n,) sign of the capsule spin, + = CRMA's sense
    friction: np.ndarray  # (n,) N, μ · normal · spin

    @property
    def normal_max(self) -> float:
        return float(np.max(self.normal))

    @property
    def normal_mean(self) -> float:
        return float(np.mean(self.normal))

    @property
    def net_twist(self) -> float:
        """Σ friction / Σ |friction| over the cycle; 0 when no friction at all."""
        total = float(np.sum(np.abs(self.friction)))
        return float(np.sum(self.friction)) / total if total > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "theta_ax_deg": _deg_list(self.theta_ax),
            "normal_N": self.normal.tolist(),
            "friction_N": self.friction.tolist(),
            "normal_max_N": self.normal_max,
            "normal_mean_N": self.normal_mean,
            "net_twist": self.net_twist,
            "lateral_N": self.lateral.tolist(),
            "spin": self.spin.tolist(),
            "friction_abs_mean_N": float(np.mean(np.abs(self.friction))),
        }


def volvulus_cycle(
    pose: actuation.ActuatorPose,
    theta_ax: np.ndarray,
    m_actuator: float,
    m_capsule: float,
    mu: float,
    sense: float = 1.0,
) -> CycleResult:
    """Normal/friction over the time-ordered θ_ax samples of one cycle (rad).

    ``sense`` (±1) multiplies the raw spin sign so that + is CRMA's sense; see
    :func:`crma_sense`.
    """
    t = np.atleast_1d(np.asarray(theta_ax, dtype=float))
    split = actuation.force_split(pose, t, m_actuator, m_capsule)
    lateral = split.f @ pose.plane_normal()
    normal = np.abs(lateral)
    spin = sense * spin_sign(moment_angle(split.m_capsule_dir, pose.omega_dc))
    return CycleResult(t, lateral, normal, spin, mu * normal * spin)


def crma_sense(pose: actuation.ActuatorPose, m_actuator: float, m_capsule: float) -> float:
    """±1: the sign of the capsule's net turn about ω̂_dc while θ_ax increases (CRMA)."""
    t = revolution_angles(DEFAULT_STEP)
    split = actuation.force_split(pose, t, m_actuator, m_capsule)
    turn = np.sum(np.angle(np.exp(1j * np.diff(moment_angle(split.m_capsule_dir, pose.omega_dc)))))
    return 1.0 if turn >= 0 else -1.0


def theta_ar_key(theta_ar_deg: float) -> str:
    """JSON key for θ_ar (deg): '10', '22.5' — no trailing '.0' when integral."""
    v = round(float(theta_ar_deg), 9)  # absorb deg → rad → deg round-off
    if v.is_integer():
        return str(int(v))
    return repr(v)


@dataclass(frozen=True)
class VolvulusResult:
    """CRMA and RRMA cycles for the listed θ_ar, plus the Fig. 6(b) curve."""

    d: float  # m
    heading: np.ndarray  # (3,)
    m_actuator: float  # A·m²
    m_capsule: float  # A·m²
    mu: float
    step: float  # rad
    pose: actuation.ActuatorPose
    crma: CycleResult
    rrma: dict[str, CycleResult]  # keyed by theta_ar_key(deg)
    theta_ar: tuple[float, ...]  # rad, in the order given
    curve_theta_ar: np.ndarray  # (k,) rad, 0 → 90°
    curve_normal_max: np.ndarray  # (k,) N
    curve_normal_mean: np.ndarray  # (k,) N
    curve_friction_abs_mean: np.ndarray  # (k,) N

    def to_dict(self) -> dict:
        return {
            "crma": self.crma.to_dict(),
            "rrma": {k: c.to_dict() for k, c in self.rrma.items()},
            "normal_vs_theta_ar": {
                "theta_ar_deg": _deg_list(self.curve_theta_ar),
                "normal_max_N": self.curve_normal_max.tolist(),
                "normal_mean_N": self.curve_normal_mean.tolist(),
                "friction_abs_mean_N": self.curve_friction_abs_mean.tolist(),
            },
            "theta_ar_deg": _deg_list(self.theta_ar),
            "alpha_deg": 0.0,
            "beta_deg": 0.0,
            "d": self.d,
            "heading": self.heading.tolist(),
            "m_actuator": self.m_actuator,
            "m_capsule": self.m_capsule,
            "mu": self.mu,
            "mu_note": "estimate; every friction value is proportional to mu",
            "step_deg": math.degrees(self.step),
            "actuator_position": self.pose.p_actuator.tolist(),
            "actuator_axis": self.pose.axis.tolist(),
            "plane_normal": self.pose.plane_normal().tolist(),
        }

    def csv_rows(self) -> tuple[list[str], list[list]]:
        """Tidy table of the cycles: one row per (mode, θ_ar, sample)."""
        header = [
            "mode", "theta_ar_deg", "sample", "theta_ax_deg", "normal_N", "lateral_N",
            "friction_N",
        ]
        rows = []
        series = [("crma", "", self.crma)]
        series += [("rrma", k, c) for k, c in self.rrma.items()]
        for mode, key, c in series:
            for i in range(c.theta_ax.size):
                rows.append([
                    mode, key, i, _deg_list(c.theta_ax[i]), float(c.normal[i]),
                    float(c.lateral[i]), float(c.friction[i]),
                ])
        return header, rows

    def curve_csv_rows(self) -> tuple[list[str], list[list]]:
        """Tidy table of the Fig. 6(b) curve: one row per θ_ar."""
        header = ["theta_ar_deg", "normal_max_N", "normal_mean_N", "friction_abs_mean_N"]
        rows = [
            [_deg_list(t), float(a), float(b), float(c)]
            for t, a, b, c in zip(
                self.curve_theta_ar, self.curve_normal_max, self.curve_normal_mean,
                self.curve_friction_abs_mean, strict=True,
            )
        ]
        return header, rows


def volvulus_analysis(
    theta_ar: Sequence[float] = DEFAULT_THETA_AR,
    d: float = DEFAULT_D,
    mu: float = DEFAULT_MU,
    step: float = DEFAULT_STEP,
    heading=DEFAULT_HEADING,
    m_actuator: float = DEFAULT_M_ACTUATOR,
    m_capsule: float = DEFAULT_M_CAPSULE,
    curve_step: float | None = None,
) -> VolvulusResult:
    """CRMA and RRMA (each θ_ar, rad) cycles at α = β = 0 (Sec. III-B), and the max/mean
    normal force against θ_ar from 0° to 90° (Fig. 6(b) theory curve, sampled every
    ``curve_step`` rad, default ``step``)."""
    ars = tuple(check_theta_ar(t) for t in theta_ar)
    if not ars:
        raise ValueError("theta_ar must list at least one angle in (0°, 180°]")
    d, m_actuator, m_capsule, step, w = _check_common(d, heading, m_actuator, m_capsule, step)
    mu = _check_finite("mu", mu)
    if mu < 0:
        raise ValueError(f"mu must be >= 0, got {mu}")
    curve_step = step if curve_step is None else check_step(curve_step)
    pose = actuation.actuator_pose(np.zeros(3), w, d, 0.0, 0.0)
    sense = crma_sense(pose, m_actuator, m_capsule)

    def cycle(t):
        return volvulus_cycle(pose, t, m_actuator, m_capsule, mu, sense)

    crma = cycle(crma_cycle(step))
    rrma: dict[str, CycleResult] = {}
    for t in ars:
        rrma[theta_ar_key(math.degrees(t))] = cycle(rrma_cycle(t, step))
    curve_t = _segment(0.0, CURVE_THETA_AR_MAX, curve_step)
    curve = [cycle(rrma_cycle(t, step)) for t in curve_t]
    return VolvulusResult(
        d, w, m_actuator, m_capsule, mu, step, pose, crma, rrma, ars, curve_t,
        np.array([c.normal_max for c in curve]),
        np.array([c.normal_mean for c in curve]),
        np.array([float(np.mean(np.abs(c.friction))) for c in curve]),
    )
