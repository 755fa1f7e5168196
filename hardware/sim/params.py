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
_UNIT, _SRC = "unit", "source"


def _p(default, unit: str, source: str):
    return field(default=default, metadata={_UNIT: unit, _SRC: source})


@dataclass(frozen=True)
class WorldParams:
    """Parameters of the simulated capsule, lumen, tissue, magnets and integration."""

    # -- capsule geometry and mass ---------------------------------------------------
    capsule_diameter_m: float = _p(0.016, "m", "paper Sec. IV-A: 16 mm shell")
    capsule_length_m: float = _p(0.035, "m", "paper Sec. IV-A: 35 mm shell")
    shell_thickness_m: float = _p(
        0.001, "m", "estimate: 1 mm FDM-printed PLA wall (typical minimum for a sealed shell)"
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
    capsule_moment_Am2: float = _p(
        magnetics.CAPSULE_N38SH_RING.moment,
        "A·m²",
        "N38SH ring, B_r 1.20 T: B_r·V/μ0 (core.magnetics preset)",
    )

    # -- friction ---------------------------------------------------------------------
    mu: float = _p(
        tissue_figures.WALL_FRICTION_MU,
        "1",
        "estimate (core.tissue_figures.WALL_FRICTION_MU, shared with rrma-analyze): PLA is a "
        "hard polymer like polycarbonate; PHYSICS.md gives 0.0004–0.018 for polymers/steel on "
        "porcine small-intestine lumen (Lyle et al. 2013) and 0.007–0.054 for a steel sled "
        "(Lyle et al. 2013b); 0.01 lies inside both",
    )
    mu_variation: float = _p(
        0.2,
        "1",
        "estimate: relative spread of μ along the wall (mucus, folds), smooth seeded "
        "noise; Lyle 2013b report ~±30 % between sites",
    )
    mu_variation_wavelength_m: float = _p(
        0.03, "m", "estimate: shortest wavelength of the μ heterogeneity (about a fold spacing)"
    )
    roll_viscous_N_m_s: float = _p(
        1.1e-4,
        "N·m·s",
        "estimate: Couette drag of a mucus film, η·2πR³L/h with η ≈ 0.1 Pa·s (shear-thinned "
        "mucus), film h ≈ 0.1 mm, R = 8 mm, L = 35 mm",
    )

    # -- lumen and wall (distension contact load) ------------------------------------
    colon_inner_diameter_m: float = _p(
        0.013,
        "m",
        "estimate: ex-vivo pig colon, not insufflated (flattened, collapsed); insufflated it "
        "is 32.1 mm (PHYSICS.md, PMC7047728); must be < 16 mm so the capsule distends it",
    )
    phantom_inner_diameter_m: float = _p(
        0.018,
        "m",
        "estimate: the paper's Sec. III-B idealization, 'a fixed tubular intestine with an "
        "inner diameter slightly larger than the capsule's diameter' (16 mm): no distension, "
        "so no lumen-opening resistance; the bench phantom of the default console world",
    )
    intestine_inner_diameter_m: float = _p(
        0.013,
        "m",
        "estimate: collapsed small intestine at rest; open it is ≈ 25 mm in humans "
        "(Helander & Fändriks 2014), the paper says ≈ 2 cm",
    )
    intestine_diameter_variation: float = _p(
        0.15, "1", "estimate: relative spread of the natural diameter along the seeded intestine"
    )
    wall_modulus_Pa: float = _p(
        180e3,
        "Pa",
        "porcine small intestine, circumferential low-strain modulus 180 ± 17 kPa "
        "(Terry et al. 2014, PHYSICS.md)",
    )
    wall_modulus_instant_Pa: float = _p(
        270e3,
        "Pa",
        "estimate: instantaneous (unrelaxed) modulus of the standard linear solid, 1.5× the "
        "relaxed one: peak loss tangent ΔE/(2√(E_r·E_i)) ≈ 0.2, typical of soft tissue "
        "(Smith et al. 2005 fit an SLS; constants not reported)",
    )
    wall_relaxation_s: float = _p(
        1.0, "s", "estimate: SLS relaxation time of the wall (Smith et al. 2005: order seconds)"
    )
    wall_thickness_m: float = _p(
        0.0015, "m", "estimate: pig colon / small-intestine wall 1–2 mm (histology, typical)"
    )
    contact_length_m: float = _p(
        0.025,
        "m",
        "estimate: length of the shell in contact with the distended wall (cylindrical "
        "19 mm part plus part of the domed ends of the 35 mm shell)",
    )

    # -- tissue twist (Burgers body driven by the friction torque) --------------------
    twist_free_length_m: float = _p(
        0.10,
        "m",
        "estimate: length of bowel between the capsule and the nearest fixation "
        "(mesentery / the phantom's clamps) that twists",
    )
    twist_shear_modulus_Pa: float = _p(
        60e3, "Pa", "E/3 of the 180 kPa wall (incompressible isotropic estimate)"
    )
    twist_delayed_ratio: float = _p(
        1.0,
        "1",
        "estimate: Kelvin (delayed-elastic) stiffness relative to the instantaneous one",
    )
    twist_delay_s: float = _p(2.0, "s", "estimate: Kelvin retardation time of the twist")
    twist_creep_s: float = _p(
        30.0,
        "s",
        "estimate: Maxwell flow time constant c/k of the twist: sustained torque creeps "
        "(tissue and mesentery slide), order tens of seconds",
    )
    twist_damping_ratio_s: float = _p(
        0.05,
        "s",
        "estimate: local wall damping c0 as a time constant c0/k of the tube's instantaneous "
        "twist response",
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
    )
    intestine_length_m: float = _p(
        3.0,
        "m",
        "a 3 m stretch of the pig's 13.4 ± 1.8 m small intestine (Dig Dis Sci 2009) — "
        "what one session would explore",
    )
    intestine_min_curvature_radius_m: float = _p(
        0.035, "m", "estimate: ≥ the 35 mm capsule length so it fits the bends"
    )
    intestine_region_m: tuple[float, float] = _p(
        (0.48, 0.36),
        "m",
        "x/y extent of the winding path: inside the 0.54 × 0.42 m array (paper Sec. IV-A) "
        "with a 3 cm margin",
    )
    intestine_height_amplitude_m: float = _p(
        0.01, "m", "estimate: vertical undulation of the bowel loops (± 1 cm)"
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
        0.10, "m", "estimate: lowest allowed actuator centre above the sensor plane"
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
            "colon_inner_diameter_m", "intestine_inner_diameter_m", "phantom_inner_diameter_m",
            "wall_modulus_Pa",
            "wall_modulus_instant_Pa", "wall_relaxation_s", "wall_thickness_m",
            "contact_length_m", "twist_free_length_m",
            "twist_shear_modulus_Pa", "twist_delayed_ratio", "twist_delay_s", "twist_creep_s",
            "twist_damping_ratio_s", "twist_limit_deg", "tube_height_m", "intestine_length_m",
            "intestine_min_curvature_radius_m", "distance_m", "arm_reach_m", "arm_speed_m_s",
            "arm_accel_m_s2", "arm_slew_rad_s", "substep_s", "field_update_s", "sync_window_s",
        ]
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"WorldParams.{name} must be a finite number > 0, got {v!r}")
        nonneg = ["mu", "mu_variation", "roll_viscous_N_m_s", "gravity_m_s2",
                  "intestine_diameter_variation", "intestine_height_amplitude_m",
                  "arm_min_height_m"]
        for name in nonneg:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"WorldParams.{name} must be a finite number >= 0, got {v!r}")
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

    def describe(self) -> list[tuple[str, object, str, str]]:
        """(name, value, unit, source) of every field, then the derived quantities."""
        rows = [
            (f.name, getattr(self, f.name), f.metadata[_UNIT], f.metadata[_SRC])
            for f in dataclasses.fields(self)
        ]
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

    def distension_strain(self, inner_radius_m: float) -> float:
        """Hoop strain ε = (R − r0)/r0 of a lumen of natural radius r0 opened to R (≥ 0)."""
        r0 = float(inner_radius_m)
        return max(0.0, (self.capsule_radius_m - r0) / r0)

    def distension_load_N(self, inner_radius_m: float, modulus_Pa: float | None = None) -> float:
        """Total normal load of the distended wall: p·πD·L_c with p = E·ε·h/(D/2)."""
        e = self.wall_modulus_Pa if modulus_Pa is None else modulus_Pa
        p = e * self.distension_strain(inner_radius_m) * self.wall_thickness_m
        p /= self.capsule_radius_m
        return p * math.pi * self.capsule_diameter_m * self.contact_length_m

    def env_resistance_N(self, speed_m_s: float, inner_radius_m: float) -> float:
        """Environmental resistance F_env(v) ≥ 0 (N) of opening the lumen ahead (Zhang 2012 form).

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
        df = math.pi * (self.wall_modulus_instant_Pa - self.wall_modulus_Pa)
        df *= self.wall_thickness_m * (r - r0) ** 2 / r0
        return df, math.sqrt(r * r - r0 * r0)

    @property
    def twist_stiffness_N_m_rad(self) -> float:
        """k1 = G·J/L, J = 2π r³ h (thin tube of radius R, wall h, free length L)."""
        r = self.capsule_radius_m
        j = 2.0 * math.pi * r**3 * self.wall_thickness_m
        return self.twist_shear_modulus_Pa * j / self.twist_free_length_m

    def derived(self) -> dict[str, tuple[float, str]]:
        r_colon = 0.5 * self.colon_inner_diameter_m
        k1 = self.twist_stiffness_N_m_rad
        return {
            "capsule_mass_kg": (self.capsule_mass_kg, "kg"),
            "shell_mass_kg": (self.shell_mass_kg, "kg"),
            "ring_mass_kg": (self.ring_mass_kg, "kg"),
            "capsule_weight_N": (self.capsule_mass_kg * self.gravity_m_s2, "N"),
            "roll_inertia_kg_m2": (self.roll_inertia_kg_m2, "kg·m²"),
            "colon_distension_strain": (self.distension_strain(r_colon), "1"),
            "colon_distension_load_N": (self.distension_load_N(r_colon), "N"),
            "colon_friction_N": (self.mu * self.distension_load_N(r_colon), "N"),
            "colon_friction_torque_N_m": (
                self.mu * self.distension_load_N(r_colon) * self.capsule_radius_m, "N·m"),
            "colon_env_resistance_at_2.5mm_s_N": (self.env_resistance_N(0.0025, r_colon), "N"),
            "colon_env_resistance_slope_N_s_m": (self.env_resistance_slope_N_s_m(r_colon),
                                                 "N·s/m"),
            "twist_stiffness_N_m_rad": (k1, "N·m/rad"),
        }
