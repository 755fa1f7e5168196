"""The one configuration object of the simulated world (SI units, every field sourced).

Each field of :class:`WorldParams` carries its unit in its name or comment and a
source: a row of ``shared/PHYSICS.md``, the paper (Xu et al., RRMA), a datasheet,
or the word *estimate* with the reasoning. Nothing here is tuned to reproduce the
paper's results table; change a value with ``params.replace(name=value)``.

:meth:`WorldParams.describe` returns the table (name, value, unit, source) that
``docs/simulation.md`` shows.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from core import magnetics, tissue_figures
from core.layout import ARM_BASE_IN_BED_M

#: metadata keys used on every field
_UNIT, _SRC, _LO, _HI, _DRAW = "unit", "source", "lo", "hi", "draw"


def _p(default, unit: str, source: str, lo: float | None = None, hi: float | None = None,
       draw: bool = True):
    """A field with its unit and source and, for an uncertain value, its range [lo, hi].

    ``draw``: the field is one a prior-predictive study draws (a tissue or contact figure,
    see :func:`estimated_ranges`); scenario and geometry estimates carry a range with
    ``draw=False``. The nominal value of a ranged field is the middle of its range (the
    geometric middle where the range spans a decade or more): chosen before any outcome.
    """
    meta: dict = {_UNIT: unit, _SRC: source}
    if lo is not None or hi is not None:
        if lo is None or hi is None or not lo <= hi:
            raise ValueError(f"a range needs lo <= hi, got {lo!r}, {hi!r}")
        meta.update({_LO: float(lo), _HI: float(hi), _DRAW: bool(draw)})
    return field(default=default, metadata=meta)


def range_scale(lo: float, hi: float) -> str:
    """``"log"`` if [lo, hi] spans a decade or more (lo > 0), else ``"linear"``."""
    return "log" if lo > 0 and hi / lo >= 10.0 * (1.0 - 1e-9) else "linear"


def range_middle(lo: float, hi: float) -> float:
    """The middle of a range on its own scale (geometric mean for a log range)."""
    return math.sqrt(lo * hi) if range_scale(lo, hi) == "log" else 0.5 * (lo + hi)


@dataclass(frozen=True)
class WorldParams:
    """Parameters of the simulated capsule, lumen, tissue, magnets and integration."""

    # -- capsule geometry and mass ---------------------------------------------------
    capsule_diameter_m: float = _p(0.016, "m", "paper Sec. IV-A: 16 mm shell")
    capsule_length_m: float = _p(0.035, "m", "paper Sec. IV-A: 35 mm shell")
    shell_thickness_m: float = _p(
        0.001, "m", "estimate: 1 mm FDM-printed PLA wall (typical minimum for a sealed shell)",
        lo=0.0008, hi=0.0012, draw=False,
    )
    pla_density_kg_m3: float = _p(1240.0, "kg/m³", "PLA 1.24 g/cm³ (NatureWorks Ingeo datasheet)")
    ring_outer_diameter_m: float = _p(0.0128, "m", "paper Sec. IV-A: ring OD 12.8 mm")
    ring_inner_diameter_m: float = _p(0.009, "m", "paper Sec. IV-A: ring ID 9 mm")
    ring_length_m: float = _p(0.015, "m", "paper Sec. IV-A: ring length 15 mm")
    ndfeb_density_kg_m3: float = _p(7500.0, "kg/m³", "sintered NdFeB 7.4–7.6 g/cm³ (MMPA 0100-00)")

    # -- magnets --------------------------------------------------------------------
    actuator_moment_Am2: float = _p(
        magnetics.ACTUATOR_N42_SPHERE_50MM.moment,
        "A·m²",
        "N42 sphere Ø50 mm, B_r 1.30 T: B_r·V/μ0 (core.magnetics preset)",
    )
    #: the actuator as it truly is against what the configuration says (the localizer is
    #: told ``actuator_moment_Am2`` and the arm's pose; the world's field and forces come
    #: from the true magnet): a scenario, 0 by default
    actuator_moment_error: float = _p(
        0.0, "1", "estimate: true moment = configured × (1 + e); NdFeB grade tolerance "
        "±1–2 % in remanence (e.g. MMPA 0100-00 N42: B_r 1.28–1.32 T)", lo=-0.02, hi=0.02,
        draw=False)
    actuator_mount_error_x_m: float = _p(
        0.0, "m", "estimate: the magnet's centre off its configured mounting, along the "
        "magnet frame's x (core.actuation.magnet_frame); a hand-measured transform, 1–2 mm",
        lo=-0.002, hi=0.002, draw=False)
    actuator_mount_error_y_m: float = _p(
        0.0, "m", "estimate: as actuator_mount_error_x_m, along the magnet frame's y",
        lo=-0.002, hi=0.002, draw=False)
    actuator_mount_error_z_m: float = _p(
        0.0, "m", "estimate: as actuator_mount_error_x_m, along the rotation axis",
        lo=-0.002, hi=0.002, draw=False)
    capsule_moment_Am2: float = _p(
        magnetics.CAPSULE_N38SH_RING.moment,
        "A·m²",
        "N38SH ring, B_r 1.20 T: B_r·V/μ0 (core.magnetics preset)",
    )

    # -- the slip law: Coulomb + shear-thinning mucus film + nose/peel -----------------
    mu: float = _p(
        tissue_figures.WALL_FRICTION_MU,
        "1",
        "estimate (core.tissue_figures.WALL_FRICTION_MU, shared with rrma-analyze): "
        "PHYSICS.md model forms, μ 0.01–0.05 for the shell on mucus-covered lumen (Lyle et "
        "al. 2013: 0.0004–0.018 polymers/steel; Lyle et al. 2013b: 0.007–0.054 steel sled, "
        "rising with speed); the middle of 0.01–0.05",
        lo=tissue_figures.WALL_FRICTION_MU_RANGE[0], hi=tissue_figures.WALL_FRICTION_MU_RANGE[1],
    )
    mu_variation: float = _p(
        0.2,
        "1",
        "estimate: relative spread of μ along the wall (mucus, folds), smooth seeded "
        "noise; Lyle 2013b report ~±30 % between sites",
        lo=0.1, hi=0.3,
    )
    mu_variation_wavelength_m: float = _p(
        0.035, "m", "estimate: shortest wavelength of the μ heterogeneity (about a fold "
        "spacing, 2–5 cm)", lo=0.02, hi=0.05,
    )
    film_coefficient_N_s_m: float = _p(
        math.sqrt(0.05 * 50.0),
        "N·s/m",
        "estimate (PHYSICS.md: c_f ≈ η·A/δ, apparent viscosity η 0.1–10 Pa·s, wetted area A "
        "3–6 cm², film δ 0.1–0.8 mm: Lai 2009, Atuma 2001 → 0.05–50 N·s/m): mucus-film drag "
        "F = c_f·(|u|/u_ref)^(n−1)·u on the slip u relative to the wall at the reference slip "
        "u_ref; geometric middle",
        lo=0.05, hi=50.0,
    )
    film_exponent: float = _p(
        0.65,
        "1",
        "estimate (PHYSICS.md: n 0.3–1): shear-thinning power-law index of porcine mucus "
        "(its friction falls with speed); n = 1 is Newtonian",
        lo=0.3, hi=1.0,
    )
    film_ref_speed_m_s: float = _p(
        0.0025, "m/s", "PHYSICS.md: u_ref = 2.5 mm/s, the slip at which c_f is stated "
        "(a definition, not a figure to vary)",
    )
    film_plateau_speed_m_s: float = _p(
        math.sqrt(3e-5 * 3e-4),
        "m/s",
        "estimate: below this slip the film is Newtonian (mucus has a zero-shear "
        "viscosity plateau; Carreau-like), 0.03–0.3 mm/s; geometric middle",
        lo=3e-5, hi=3e-4,
    )
    nose_resistance_N: float = _p(
        0.0025,
        "N",
        "estimate (PHYSICS.md: F_h 0–5 mN): rate-independent nose/peel resistance to axial "
        "motion (mucosal peel energy ≈ 0.55 J/m², tack ≈ 2 J/m², Terry et al. 2012); not "
        "relieved by rotation",
        lo=0.0, hi=0.005,
    )

    # -- lumen: a loose (flattened) tube keeps its perimeter -------------------------------
    colon_inner_diameter_m: float = _p(
        0.0321,
        "m",
        "pig colon, insufflated Ø 32.1 ± 3.9 mm (PHYSICS.md, PMC7047728): the natural "
        "(open) diameter; at rest the colon lies flattened and keeps its perimeter π·D ≈ "
        "101 mm, twice the capsule's 50 mm: nothing is stretched",
        lo=0.0282, hi=0.0360,
    )
    phantom_inner_diameter_m: float = _p(
        0.018,
        "m",
        "estimate: the paper's Sec. III-B idealization, 'a fixed tubular intestine with an "
        "inner diameter slightly larger than the capsule's diameter' (16 mm): a bore held "
        "open (no drape, no distension); the bench phantom, one flag from the default world",
        lo=0.017, hi=0.019, draw=False,
    )
    intestine_inner_diameter_m: float = _p(
        0.025,
        "m",
        "human small intestine ≈ 2.5 cm (Helander & Fändriks 2014; the paper says ≈ 2 cm): "
        "natural diameter of the seeded intestine between strictures",
        lo=0.020, hi=0.030, draw=False,
    )
    intestine_diameter_variation: float = _p(
        0.15, "1", "estimate: relative spread of the natural diameter along the seeded "
        "intestine", lo=0.05, hi=0.25, draw=False,
    )
    intestine_stricture_spacing_m: float = _p(
        0.75, "m", "estimate: mean spacing of tight segments (strictures, contracted "
        "segments) along the seeded intestine, where the natural perimeter is below the "
        "capsule's", lo=0.5, hi=1.0, draw=False,
    )
    intestine_stricture_diameter_m: float = _p(
        0.014, "m", "estimate: natural diameter at a stricture's narrowest (< the 16 mm "
        "capsule: it distends there)", lo=0.012, hi=0.016, draw=False,
    )
    intestine_stricture_length_m: float = _p(
        0.02, "m", "estimate: length of a stricture segment", lo=0.01, hi=0.03, draw=False,
    )

    # -- wall: loads on a loose lumen ----------------------------------------------------
    wall_density_kg_m3: float = _p(
        1050.0, "kg/m³", "PHYSICS.md: ρ ≈ 1050 kg/m³ (soft tissue)",
    )
    wall_thickness_m: float = _p(
        0.00175, "m", "estimate (PHYSICS.md: h 1.5–2 mm): pig colon / small-intestine wall",
        lo=0.0015, hi=0.002,
    )
    drape_width_m: float = _p(
        0.040, "m", "estimate (PHYSICS.md: w_d ≤ half the perimeter): width of the wall "
        "draped over the capsule; 30–50 mm gives PHYSICS.md's 16–62 mN drape weight",
        lo=0.030, hi=0.050,
    )
    drape_length_m: float = _p(
        0.0475, "m", "estimate (PHYSICS.md: L_d 35–60 mm): length of the draped wall resting "
        "on the capsule", lo=0.035, hi=0.060,
    )
    trough_radius_m: float = _p(
        0.0205, "m", "estimate (PHYSICS.md: 16–25 mm): radius of the trough the loose tube "
        "lies in; the lateral restoring stiffness is k_y = N_bottom / radius",
        lo=0.016, hi=0.025,
    )
    contact_length_m: float = _p(
        0.025,
        "m",
        "estimate: length of the shell in contact with the wall (cylindrical 19 mm part "
        "plus part of the domed ends of the 35 mm shell): the squeezed length of the "
        "stricture and twist loads, the lever of the pitch and yaw moments",
        lo=0.019, hi=0.031,
    )
    wall_modulus_Pa: float = _p(
        math.sqrt(0.18e6 * 2.0e6),
        "Pa",
        "relaxed modulus of the bowel wall, 0.18–2 MPa (PHYSICS.md: Terry et al. 2014 low to "
        "high strain, Christensen et al. 2015 colon; geometric middle): the hoop of a "
        "stricture, the helical fibres and (G = E/3) the torsion of a twisted segment, the "
        "taut side of the flattened tube",
        lo=0.18e6, hi=2.0e6,
    )
    wall_modulus_ratio: float = _p(
        1.6,
        "1",
        "estimate (PHYSICS.md: 1.2–2): instantaneous/relaxed modulus of the wall's standard "
        "linear solid (Smith et al. 2005 fit an SLS to intestinal creep; constants not "
        "reported): the stricture's opening loss, the twist's and the constriction's "
        "relaxation",
        lo=1.2, hi=2.0,
    )
    wall_relaxation_s: float = _p(
        math.sqrt(10.0), "s", "estimate (PHYSICS.md: 1–10 s): SLS relaxation time of the "
        "wall (Smith et al. 2005: order seconds); geometric middle", lo=1.0, hi=10.0,
    )

    # -- tissue twist: one strain energy per side (hardware/sim/twist.py) -----------------
    twist_free_length_m: float = _p(
        0.10,
        "m",
        "estimate (PHYSICS.md: the decisive unmeasured quantity): spacing of the fixations "
        "(mesentery) along a long bowel: a side of the capsule whose tube end is farther "
        "than this twists over this length, pinned; 5–15 cm",
        lo=0.05, hi=0.15,
    )
    segment_end_condition: float = _p(
        1.0,
        "1",
        "estimate: how a segment's ends are held where a tube end is nearer than the "
        "fixation spacing (an ex-vivo colon's ends): 0 free, 1 pinned (torsion held, "
        "axially free), 2 clamped (both held); a draw from [0, 2] is rounded (PHYSICS.md: "
        "per scenario, colon155 unknown)",
        lo=0.0, hi=2.0,
    )
    twist_min_length_m: float = _p(
        0.005, "m", "estimate: shortest twisting wall between the contact's edge and a held "
        "end (a clamp's jaw, the tissue's own bending)", lo=0.004, hi=0.006, draw=False,
    )
    wall_failure_strain: float = _p(
        1.13, "1", "porcine colon failure strain 113 % (Christensen et al. 2015, PHYSICS.md): "
        "a helical fibre strain past it tears the wall and ends the run (range: estimate)",
        lo=0.76, hi=1.5,
        draw=False,
    )
    fixation_slip_torque_N_m: float = _p(
        math.sqrt(0.5e-3 * 20e-3),
        "N·m",
        "estimate (PHYSICS.md: a torque-threshold slip of tissue or mesentery at a fixation, "
        "relieving the elastic twist; no measurement found): 0.5–20 mN·m, geometric middle",
        lo=0.5e-3, hi=20e-3,
    )
    wall_roll_damping_N_m_s: float = _p(
        math.sqrt(1e-6 * 5e-5),
        "N·m·s/rad",
        "estimate: damping of the wall section at the capsule turning in what surrounds it "
        "(outer film, mesentery, the bench's wet surface); 0.04 mN·m at 1 rev/s at the "
        "geometric middle",
        lo=1e-6, hi=5e-5,
    )
    bench_friction: float = _p(
        0.3,
        "1",
        "estimate (PHYSICS.md: μ_b 0.1–0.5): friction of a segment lying on a bench "
        "(colon155, straight) on its platform: the bottom wall, pinned between capsule and "
        "bench, resists turning with T_g = μ_b·(N_bottom + wall weight)·R_o",
        lo=0.1, hi=0.5,
    )
    twist_limit_deg: float = _p(
        180.0, "deg", "PHYSICS.md: obstruction follows a twist beyond ≈ 180° (clinical)"
    )

    # -- placement and gravity ----------------------------------------------------------
    gravity_m_s2: float = _p(9.81, "m/s²", "standard gravity, along −z (bed frame)")
    tube_height_m: float = _p(
        0.08,
        "m",
        "estimate: height of the bowel above the sensor plane for a supine patient: ≈ 1 cm "
        "board/mattress plus ≈ 7 cm from the back skin to the mid small bowel (abdominal "
        "antero-posterior depth ≈ 20 cm, bowel in its middle third)",
        lo=0.06, hi=0.10, draw=False,
    )
    intestine_length_m: float = _p(
        3.0,
        "m",
        "a 3 m stretch of the pig's 13.4 ± 1.8 m small intestine (Dig Dis Sci 2009) — "
        "what one session would explore",
    )
    intestine_min_curvature_radius_m: float = _p(
        0.035, "m", "estimate: ≥ the 35 mm capsule length so it fits the bends",
        lo=0.035, hi=0.035, draw=False,
    )
    intestine_region_m: tuple[float, float] = _p(
        (0.48, 0.36),
        "m",
        "x/y extent of the winding path: inside the 0.54 × 0.42 m array (paper Sec. IV-A) "
        "with a 3 cm margin",
    )
    intestine_height_amplitude_m: float = _p(
        0.01, "m", "estimate: vertical undulation of the bowel loops (± 1 cm)",
        lo=0.0, hi=0.02, draw=False,
    )

    # -- operating point (paper Sec. IV) ------------------------------------------------
    alpha_rad: float = _p(math.radians(10.0), "rad", "paper Sec. IV: α = 10°")
    beta_rad: float = _p(0.0, "rad", "paper Sec. IV: β = 0°")
    distance_m: float = _p(0.15, "m", "paper Sec. IV: d = 15 cm")

    # -- arm (UR5) -------------------------------------------------------------------
    arm_base_position_m: tuple[float, float, float] = _p(
        ARM_BASE_IN_BED_M,
        "m",
        "core.layout.ARM_BASE_IN_BED_M (estimate: UR5 on a pedestal beside the bed, 0.45 m "
        "from the array centre)",
    )
    arm_reach_m: float = _p(0.85, "m", "UR5 spec: 850 mm reach")
    arm_min_height_m: float = _p(
        0.10, "m", "estimate: lowest allowed actuator centre above the sensor plane",
        lo=0.10, hi=0.10, draw=False,
    )
    arm_speed_m_s: float = _p(1.0, "m/s", "UR5 spec: TCP speed ≤ 1 m/s")
    arm_accel_m_s2: float = _p(
        1.2, "m/s²", "UR default linear (moveL) acceleration 1.2 m/s² (PolyScope manual)"
    )
    arm_slew_rad_s: float = _p(
        math.pi, "rad/s", "UR5 spec: wrist joint speed ≤ 180°/s"
    )

    # -- integration -------------------------------------------------------------------
    substep_s: float = _p(
        0.002,
        "s",
        "largest physics sub-step: the implicit friction solve is stable at any step; "
        "2 ms keeps the capsule's magnetic roll oscillation (≈ 80 rad/s) resolved",
    )
    field_update_s: float = _p(
        0.01, "s", "field/gradient at the capsule recomputed at least this often (100 Hz)"
    )
    sync_window_s: float = _p(
        0.5, "s", "a pole slip within this window marks the capsule as not synchronous"
    )

    def __post_init__(self) -> None:
        positive = [
            "capsule_diameter_m", "capsule_length_m", "shell_thickness_m", "pla_density_kg_m3",
            "ring_outer_diameter_m", "ring_inner_diameter_m", "ring_length_m",
            "ndfeb_density_kg_m3", "actuator_moment_Am2", "capsule_moment_Am2",
            "film_exponent", "film_ref_speed_m_s", "film_plateau_speed_m_s",
            "colon_inner_diameter_m", "intestine_inner_diameter_m", "phantom_inner_diameter_m",
            "intestine_stricture_spacing_m", "intestine_stricture_diameter_m",
            "intestine_stricture_length_m", "wall_density_kg_m3", "drape_length_m",
            "trough_radius_m", "wall_modulus_Pa",
            "wall_modulus_ratio", "wall_relaxation_s", "wall_thickness_m",
            "contact_length_m", "twist_free_length_m", "twist_min_length_m",
            "wall_failure_strain", "fixation_slip_torque_N_m", "wall_roll_damping_N_m_s",
            "twist_limit_deg", "tube_height_m", "intestine_length_m",
            "intestine_min_curvature_radius_m", "distance_m", "arm_reach_m", "arm_speed_m_s",
            "arm_accel_m_s2", "arm_slew_rad_s", "substep_s", "field_update_s", "sync_window_s",
        ]
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"WorldParams.{name} must be a finite number > 0, got {v!r}")
        nonneg = ["mu", "mu_variation", "film_coefficient_N_s_m", "nose_resistance_N",
                  "bench_friction",
                  "drape_width_m", "gravity_m_s2",
                  "intestine_diameter_variation", "intestine_height_amplitude_m",
                  "arm_min_height_m"]
        for name in nonneg:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"WorldParams.{name} must be a finite number >= 0, got {v!r}")
        if not self.wall_modulus_ratio >= 1.0:
            raise ValueError(f"WorldParams.wall_modulus_ratio must be >= 1 (instantaneous over "
                             f"relaxed modulus), got {self.wall_modulus_ratio}")
        if not 0.0 <= self.segment_end_condition <= 2.0:
            raise ValueError("WorldParams.segment_end_condition must be in [0, 2] (0 free, "
                             f"1 pinned, 2 clamped), got {self.segment_end_condition}")
        if not self.film_exponent <= 1.0:
            raise ValueError(f"WorldParams.film_exponent must be in (0, 1] (shear-thinning or "
                             f"Newtonian), got {self.film_exponent}")
        if not self.ring_inner_diameter_m < self.ring_outer_diameter_m < self.capsule_diameter_m:
            raise ValueError(
                "WorldParams needs ring_inner_diameter_m < ring_outer_diameter_m < "
                f"capsule_diameter_m, got {self.ring_inner_diameter_m}, "
                f"{self.ring_outer_diameter_m}, {self.capsule_diameter_m}"
            )
        if not 2 * self.shell_thickness_m < self.capsule_diameter_m:
            raise ValueError(
                f"WorldParams.shell_thickness_m must be < capsule_diameter_m/2, got "
                f"{self.shell_thickness_m}"
            )
        if self.contact_length_m > self.capsule_length_m:
            raise ValueError(
                f"WorldParams.contact_length_m must be <= capsule_length_m "
                f"({self.capsule_length_m}), got {self.contact_length_m}"
            )
        if self.field_update_s < self.substep_s:
            raise ValueError(
                f"WorldParams.field_update_s ({self.field_update_s}) must be >= substep_s "
                f"({self.substep_s})"
            )

    # -- helpers ------------------------------------------------------------------------
    def replace(self, **changes) -> WorldParams:
        """A copy with some fields changed (validated); unknown names raise ValueError."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(changes) - names)
        if bad:
            raise ValueError(f"unknown WorldParams field(s) {bad}; allowed: {sorted(names)}")
        return dataclasses.replace(self, **changes)

    @staticmethod
    def field_range(name: str) -> tuple[float, float] | None:
        """(lo, hi) of a field's stated range, or None for a field without one."""
        f = _FIELDS[name]
        return (f.metadata[_LO], f.metadata[_HI]) if _LO in f.metadata else None

    def describe(self) -> list[tuple[str, object, str, str]]:
        """(name, value, unit, source) of every field (a ranged field's source ends with
        its range), then the derived quantities."""
        rows = []
        for f in dataclasses.fields(self):
            src = f.metadata[_SRC]
            if _LO in f.metadata:
                src += f" [range {f.metadata[_LO]:.4g}–{f.metadata[_HI]:.4g}]"
            rows.append((f.name, getattr(self, f.name), f.metadata[_UNIT], src))
        d = self.derived()
        rows += [(k, v[0], v[1], "derived") for k, v in d.items()]
        return rows

    def describe_markdown(self) -> str:
        """:meth:`describe` as a Markdown table."""
        lines = ["| name | value | unit | source |", "|---|---|---|---|"]
        for name, value, unit, src in self.describe():
            if isinstance(value, float):
                value = f"{value:.4g}"
            lines.append(f"| `{name}` | {value} | {unit} | {src} |")
        return "\n".join(lines)

    # -- derived quantities ----------------------------------------------------------------
    @property
    def capsule_radius_m(self) -> float:
        return 0.5 * self.capsule_diameter_m

    @property
    def ring_mass_kg(self) -> float:
        return self.ndfeb_density_kg_m3 * magnetics.ring_volume(
            self.ring_outer_diameter_m, self.ring_inner_diameter_m, self.ring_length_m
        )

    @property
    def shell_volume_m3(self) -> float:
        """PLA volume of a cylinder with hemispherical ends (outer Ø D, length L), wall h."""
        def solid(r: float, cyl: float) -> float:
            return math.pi * r * r * cyl + 4.0 / 3.0 * math.pi * r**3

        r_o = self.capsule_radius_m
        cyl = self.capsule_length_m - self.capsule_diameter_m
        return solid(r_o, cyl) - solid(r_o - self.shell_thickness_m, cyl)

    @property
    def shell_mass_kg(self) -> float:
        return self.pla_density_kg_m3 * self.shell_volume_m3

    @property
    def capsule_mass_kg(self) -> float:
        """Shell + ring (the paper's capsule carries nothing else)."""
        return self.shell_mass_kg + self.ring_mass_kg

    @property
    def roll_inertia_kg_m2(self) -> float:
        """About the long axis: ring m(R_o²+R_i²)/2 plus a thin shell m·r_mid²."""
        ro, ri = 0.5 * self.ring_outer_diameter_m, 0.5 * self.ring_inner_diameter_m
        r_mid = self.capsule_radius_m - 0.5 * self.shell_thickness_m
        return self.ring_mass_kg * (ro * ro + ri * ri) / 2.0 + self.shell_mass_kg * r_mid**2

    @property
    def yaw_inertia_kg_m2(self) -> float:
        """About a transverse axis through the centre: ring m((R_o²+R_i²)/4 + L_r²/12) plus
        the shell as a thin-walled cylinder of the capsule's length m(r_mid²/2 + L²/12)."""
        ro, ri = 0.5 * self.ring_outer_diameter_m, 0.5 * self.ring_inner_diameter_m
        r_mid = self.capsule_radius_m - 0.5 * self.shell_thickness_m
        ring = self.ring_mass_kg * ((ro * ro + ri * ri) / 4.0 + self.ring_length_m**2 / 12.0)
        shell = self.shell_mass_kg * (r_mid**2 / 2.0 + self.capsule_length_m**2 / 12.0)
        return ring + shell

    # -- loads on a loose lumen -----------------------------------------------------------
    def drape_weight_N(self, inner_radius_m: float | None = None) -> float:
        """W_d = ρ·g·h·w_d·L_d (N): the draped wall resting on the capsule; the draped
        width is at most half the natural perimeter π·r0 (default: the colon's)."""
        r0 = 0.5 * self.colon_inner_diameter_m if inner_radius_m is None else inner_radius_m
        w = min(self.drape_width_m, math.pi * r0)
        return (self.wall_density_kg_m3 * self.gravity_m_s2 * self.wall_thickness_m * w
                * self.drape_length_m)

    def lateral_room_m(self, inner_radius_m: float, held_open: bool = False) -> float:
        """How far (m) the capsule centre moves sideways before the side wall is taut: a
        flattened tube of perimeter 2π·r0 around a capsule of circumference 2π·R leaves two
        side flaps of (2π·r0 − 2π·R)/4 each; a bore held open leaves r0 − R."""
        r, r0 = self.capsule_radius_m, float(inner_radius_m)
        return max(0.0, r0 - r) if held_open else max(0.0, 0.5 * math.pi * (r0 - r))

    def side_wall_stiffness_N_m(self, inner_radius_m: float) -> float:
        """k_w = E·h·L_c/(π·r0) (N/m): the taut side of the tube stretched by the capsule
        (half the perimeter strained over the contact length)."""
        return (self.wall_modulus_Pa * self.wall_thickness_m * self.contact_length_m
                / (math.pi * float(inner_radius_m)))

    def film_force_N(self, slip_m_s: float) -> float:
        """|F_film| (N) at slip speed |u| (m/s): c_f·(max(|u|, u_0)/u_ref)^(n−1)·|u|
        (Newtonian below the plateau speed u_0)."""
        u = abs(float(slip_m_s))
        return self.film_drag_N_s_m(u) * u

    def film_drag_N_s_m(self, slip_m_s: float) -> float:
        """The film's secant drag coefficient c_f·(max(|u|, u_0)/u_ref)^(n−1) (N·s/m)."""
        u = max(abs(float(slip_m_s)), self.film_plateau_speed_m_s)
        return self.film_coefficient_N_s_m * (u / self.film_ref_speed_m_s) ** (
            self.film_exponent - 1.0)

    def axial_resistance_N(self, speed_m_s: float, normal_N: float,
                           roll_slip_m_s: float = 0.0) -> float:
        """The slip law's axial resistance (N) at axial speed v and roll slip R·(φ̇ − ψ̇):
        (μN/|u| + c_film(|u|))·|v| + F_h, u = (v, roll slip): the closed form of a
        constant-speed push."""
        v = abs(float(speed_m_s))
        u = math.hypot(v, float(roll_slip_m_s))
        if u == 0.0:
            return 0.0
        return (self.mu * normal_N / u + self.film_drag_N_s_m(u)) * v + self.nose_resistance_N

    def effective_cof(self, speed_m_s: float, normal_N: float) -> float:
        """The slip law's effective coefficient F/N (1) of a push at ``speed_m_s`` (m/s)
        without rotation under the normal load ``normal_N`` (N, > 0)."""
        n = float(normal_N)
        if not (math.isfinite(n) and n > 0.0):
            raise ValueError(f"normal_N must be a finite load > 0 N, got {normal_N}")
        return self.axial_resistance_N(speed_m_s, n) / n

    def sled_cof_span(self) -> tuple[float, float]:
        """(min, max) of :meth:`effective_cof` over the measured band's conditions: a sled
        of 1.5–2 N pushed at 1–5 mm/s (``core.tissue_figures.SLED_LOAD_N``,
        ``SLED_SPEEDS_M_S``): the figure "calibrate per unit load" compares with
        ``WALL_FRICTION_MU_MEASURED``."""
        cof = [self.effective_cof(v, n) for v in tissue_figures.SLED_SPEEDS_M_S
               for n in tissue_figures.SLED_LOAD_N]
        return min(cof), max(cof)

    def in_cof_band(self) -> bool:
        """Whether :meth:`sled_cof_span` lies within the measured band
        (``core.tissue_figures.WALL_FRICTION_MU_MEASURED``)."""
        lo, hi = self.sled_cof_span()
        b_lo, b_hi = tissue_figures.WALL_FRICTION_MU_MEASURED
        return b_lo <= lo and hi <= b_hi

    def roll_drag_torque_N_m(self, roll_slip_m_s: float, normal_N: float,
                             speed_m_s: float = 0.0) -> float:
        """Torque (N·m) the slip law needs to roll at roll slip R·(φ̇ − ψ̇) while moving at
        v: R·(μN/|u| + c_film(|u|))·|roll slip|."""
        w = abs(float(roll_slip_m_s))
        u = math.hypot(w, float(speed_m_s))
        if u == 0.0:
            return 0.0
        return self.capsule_radius_m * (self.mu * normal_N / u + self.film_drag_N_s_m(u)) * w

    def loose_lumen_loads_N(self, lift_N: float,
                            inner_radius_m: float | None = None) -> tuple[float, float]:
        """(bottom, top) normal loads (N) on a capsule in a loose lumen with net upward pull
        ``lift_N`` = F_z − m·g: the draped wall W_d rests on top; the bottom carries
        W_d − lift while it is positive, else the capsule lifts the drape and presses the
        top wall with the lift."""
        wd = self.drape_weight_N(inner_radius_m)
        return max(0.0, wd - lift_N), max(wd, lift_N)

    # -- distension (a stricture, a narrow bore) -------------------------------------------
    def distension_strain(self, inner_radius_m: float) -> float:
        """Hoop strain ε = (R − r0)/r0 of a lumen of natural radius r0 opened to R (≥ 0):
        nonzero only where the natural perimeter is below the capsule's."""
        r0 = float(inner_radius_m)
        return max(0.0, (self.capsule_radius_m - r0) / r0)

    def distension_load_N(self, inner_radius_m: float, modulus_Pa: float | None = None) -> float:
        """Total normal load of the distended wall: p·πD·L_c with p = E·ε·h/(D/2)."""
        e = self.wall_modulus_Pa if modulus_Pa is None else modulus_Pa
        p = e * self.distension_strain(inner_radius_m) * self.wall_thickness_m
        p /= self.capsule_radius_m
        return p * math.pi * self.capsule_diameter_m * self.contact_length_m

    def env_resistance_N(self, speed_m_s: float, inner_radius_m: float) -> float:
        """Environmental resistance F_env(v) ≥ 0 (N) of opening a stricture ahead (Zhang
        2012 form).

        The domed nose opens the lumen from r0 to R over the axial length
        ℓ = √(R² − r0²); the wall ahead is loaded, the wall behind unloaded, and a
        standard-linear-solid wall (relaxed modulus E_r, instantaneous E_i, time τ)
        returns less force than it took: the net axial resistance is the loss part
        F = ΔF·x/(1 + x²), x = v·τ/ℓ, with ΔF = π·(E_i − E_r)·h·(R − r0)²/r0 (the nose
        pressure p(r) = ΔE·h·(r − r0)/(r0·r) integrated over its projection).
        """
        r0 = float(inner_radius_m)
        if r0 >= self.capsule_radius_m:
            return 0.0
        df, ell = self.env_loss(r0)
        x = abs(speed_m_s) * self.wall_relaxation_s / ell
        return df * x / (1.0 + x * x)

    def env_resistance_slope_N_s_m(self, inner_radius_m: float) -> float:
        """dF_env/dv at v = 0 (N·s/m)."""
        r0 = float(inner_radius_m)
        if r0 >= self.capsule_radius_m:
            return 0.0
        df, ell = self.env_loss(r0)
        return df * self.wall_relaxation_s / ell

    def env_loss(self, inner_radius_m: float) -> tuple[float, float]:
        """(ΔF (N), ℓ (m)) of :meth:`env_resistance_N` for a lumen of natural radius r0 < R:
        ΔF = π·(E_i − E_r)·h·(R − r0)²/r0, ℓ = √(R² − r0²) (the one home of this model;
        the world evaluates it once per field chunk)."""
        r, r0 = self.capsule_radius_m, float(inner_radius_m)
        df = math.pi * self.wall_modulus_Pa * (self.wall_modulus_ratio - 1.0)
        df *= self.wall_thickness_m * (r - r0) ** 2 / r0
        return df, math.sqrt(r * r - r0 * r0)

    # -- twist -----------------------------------------------------------------------------
    def torsion_constant_m4(self, inner_radius_m: float | None = None,
                            held_open: bool = False) -> float:
        """J (m⁴): a flattened tube is an open section, J = P·h³/3 (P = 2π·r0 its
        perimeter); a bore held open is a closed thin ring, J = 2π·r0³·h."""
        r0 = 0.5 * self.colon_inner_diameter_m if inner_radius_m is None else inner_radius_m
        h = self.wall_thickness_m
        if held_open:
            return 2.0 * math.pi * r0**3 * h
        return 2.0 * math.pi * r0 * h**3 / 3.0

    def twist_wall(self, inner_radius_m: float | None = None, held_open: bool = False):
        """The twisted wall's constants (:class:`hardware.sim.twist.TwistWall`): G = E/3,
        the open section's (or the held bore's) J, the wrap radius R (loose: the wall is
        wrung onto the capsule) or r0 (a bore held open), L_c/2, E₀/E∞, τ, failure strain."""
        from hardware.sim.twist import TwistWall

        r0 = 0.5 * self.colon_inner_diameter_m if inner_radius_m is None else inner_radius_m
        e = self.wall_modulus_Pa
        return TwistWall(
            gj=e / 3.0 * self.torsion_constant_m4(r0, held_open), eh=e * self.wall_thickness_m,
            r_w=r0 if held_open else self.capsule_radius_m,
            half_contact=0.5 * self.contact_length_m, ratio=self.wall_modulus_ratio,
            tau=self.wall_relaxation_s, failure_strain=self.wall_failure_strain)

    def twist_torque_N_m(self, twist_rad: float, inner_radius_m: float | None = None,
                         condition: str = "clamped") -> float:
        """Relaxed torque (N·m) of a wall twisted by ``twist_rad`` with both sides the
        fixation spacing long and held as ``condition``."""
        ell = (self.twist_free_length_m, self.twist_free_length_m)
        return self.twist_wall(inner_radius_m).response(float(twist_rad), ell,
                                                        (condition, condition))[1]

    def twist_constriction_N(self, twist_rad: float, inner_radius_m: float | None = None,
                             condition: str = "clamped") -> float:
        """Relaxed constriction (N) of the same wall (:meth:`twist_torque_N_m`)."""
        ell = (self.twist_free_length_m, self.twist_free_length_m)
        return self.twist_wall(inner_radius_m).response(float(twist_rad), ell,
                                                        (condition, condition))[3]

    def bench_torque_N_m(self, bottom_load_N: float, inner_radius_m: float | None = None
                         ) -> float:
        """T_g = μ_b·(N_bottom + the draped wall's weight)·R_o (N·m): the torque the bench
        resists the bottom wall's turning with (R_o = R + h)."""
        r0 = 0.5 * self.colon_inner_diameter_m if inner_radius_m is None else inner_radius_m
        load = max(0.0, float(bottom_load_N)) + self.drape_weight_N(r0)
        return self.bench_friction * load * (self.capsule_radius_m + self.wall_thickness_m)

    def derived(self) -> dict[str, tuple[float, str]]:
        r_colon = 0.5 * self.colon_inner_diameter_m
        weight = self.capsule_mass_kg * self.gravity_m_s2
        wd = self.drape_weight_N(r_colon)
        n_rest = sum(self.loose_lumen_loads_N(-weight, r_colon))
        return {
            "capsule_mass_kg": (self.capsule_mass_kg, "kg"),
            "shell_mass_kg": (self.shell_mass_kg, "kg"),
            "ring_mass_kg": (self.ring_mass_kg, "kg"),
            "capsule_weight_N": (weight, "N"),
            "roll_inertia_kg_m2": (self.roll_inertia_kg_m2, "kg·m²"),
            "yaw_inertia_kg_m2": (self.yaw_inertia_kg_m2, "kg·m²"),
            "colon_drape_weight_N": (wd, "N"),
            "colon_normal_load_no_magnet_N": (n_rest, "N"),
            "colon_lateral_room_m": (self.lateral_room_m(r_colon), "m"),
            "colon_distension_load_N": (self.distension_load_N(r_colon), "N"),
            "colon_resistance_at_2.5mm_s_no_magnet_N": (
                self.axial_resistance_N(0.0025, n_rest), "N"),
            "film_force_at_2.5mm_s_N": (self.film_force_N(0.0025), "N"),
            "twist_torsion_constant_m4": (self.torsion_constant_m4(r_colon), "m⁴"),
            "twist_torque_at_180deg_clamped_N_m": (self.twist_torque_N_m(math.pi), "N·m"),
            "twist_torque_at_180deg_pinned_N_m": (
                self.twist_torque_N_m(math.pi, condition="pinned"), "N·m"),
            "bench_torque_at_rest_N_m": (self.bench_torque_N_m(
                self.loose_lumen_loads_N(-weight, r_colon)[0]), "N·m"),
            "twist_constriction_at_180deg_N": (self.twist_constriction_N(math.pi), "N"),
            "twist_constriction_at_360deg_N": (self.twist_constriction_N(2 * math.pi), "N"),
        }


_FIELDS = {f.name: f for f in dataclasses.fields(WorldParams)}


def estimated_ranges() -> dict[str, tuple[float, float, str]]:
    """The parameters a prior-predictive study draws: name → (lo, hi, scale), scale
    ``"log"`` where the range spans a decade or more (draw log-uniformly), else
    ``"linear"``. Every tissue and contact figure of :class:`WorldParams` with a stated
    range; scenario and geometry estimates (tube height, the seeded intestine's shape,
    the phantom's bore) have ranges too but are not drawn. The nominal value of every
    entry is the middle of its range (:func:`range_middle`). Any draw is a valid
    ``WorldParams(**draw)``."""
    out: dict[str, tuple[float, float, str]] = {}
    for name, f in _FIELDS.items():
        if _LO in f.metadata and f.metadata[_DRAW]:
            lo, hi = f.metadata[_LO], f.metadata[_HI]
            out[name] = (lo, hi, range_scale(lo, hi))
    return out


def settable_fields() -> list[str]:
    """The WorldParams fields a ``--set NAME=VALUE`` may change (the numeric ones)."""
    return sorted(n for n, f in _FIELDS.items() if f.type in ("float", float))


def parse_overrides(items: list[str] | None) -> dict[str, float]:
    """``["NAME=VALUE", ...]`` → {name: float} for :meth:`WorldParams.replace`; ValueError
    naming the item for a malformed one, an unknown or non-numeric field (listing the valid
    names) or a value the params reject (the whole set is validated together)."""
    out: dict[str, float] = {}
    valid = settable_fields()
    for item in items or []:
        name, sep, text = str(item).partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        if name not in valid:
            raise ValueError(f"--set {item!r}: unknown WorldParams field {name!r}; valid "
                             f"names: {', '.join(valid)}")
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--set {item!r}: {text.strip()!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"--set {item!r}: the value must be finite")
        out[name] = value
    try:
        WorldParams().replace(**out)
    except ValueError as e:
        raise ValueError(f"--set: {e}") from None
    return out
