"""The simulated world against analytic cases and independent computations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from core import actuation, analysis, magnetics, tissue_figures
from core.layout import ARM_BASE_IN_BED_M
from core.schedules import Mode, ScheduleParams
from core.types import SimTruth
from hardware.sim.params import WorldParams
from hardware.sim.tissue import TissueTwist, TwistCoefficients, twist_step
from hardware.sim.tubes import Tube
from hardware.sim.world import OpenLoop, SimWorld

#: an actuator too weak to matter (the world always has one): the capsule feels gravity only
WEAK = dict(actuator_moment_Am2=1e-12, mu_variation=0.0)
#: Coulomb alone: no mucus film, no nose/peel term, no drape (for the textbook cases)
COULOMB = dict(film_coefficient_N_s_m=0.0, nose_resistance_N=0.0, drape_width_m=0.0)
#: a wall too stiff in torsion to turn with the capsule (isolates the slip law)
STIFF_WALL = dict(twist_shear_modulus_Pa=1e12)


def _inclined_tube(angle_rad: float, length: float = 0.3, height: float = 0.08) -> Tube:
    """Straight tube rising at ``angle_rad`` along +s (in the x–z plane)."""
    d = np.array([math.cos(angle_rad), 0.0, math.sin(angle_rad)])
    p0 = np.array([-0.1, 0.0, height])
    return Tube(np.stack([p0, p0 + length * d]), 0.016, name="inclined")  # a loose colon


def _run(world: SimWorld, mode: str, seconds: float, speed_dps: float = 360.0) -> OpenLoop:
    loop = OpenLoop(world, ScheduleParams(mode=Mode(mode), speed=math.radians(speed_dps),
                                          accel=math.radians(36000.0)))
    for _ in range(int(round(seconds / loop.dt))):
        loop.tick()
    return loop


# ------------------------------------------------------------------------------
# parameters
# ------------------------------------------------------------------------------


def test_mass_from_parts():
    p = WorldParams()
    ring = 7500.0 * math.pi / 4 * (0.0128**2 - 0.009**2) * 0.015
    assert p.ring_mass_kg == pytest.approx(ring, rel=1e-12)
    assert 7.0e-3 < ring < 7.6e-3  # ≈ 7.3 g of NdFeB
    # shell: capsule of Ø16 × 35 mm minus the same shape 1 mm smaller in radius
    assert p.shell_mass_kg == pytest.approx(1240 * 1.603e-6, rel=0.01)
    assert p.capsule_mass_kg * p.gravity_m_s2 == pytest.approx(0.091, abs=0.003)
    assert 2e-7 < p.roll_inertia_kg_m2 < 5e-7


def test_params_replace_validates_and_describe_has_every_field():
    p = WorldParams()
    assert p.replace(mu=0.02).mu == 0.02
    with pytest.raises(ValueError, match="wall_modulus_Pa"):
        p.replace(wall_modulus_Pa=-1.0)
    with pytest.raises(ValueError, match="unknown WorldParams field"):
        p.replace(mu_typo=0.1)
    rows = p.describe()
    names = [r[0] for r in rows]
    import dataclasses

    for f in dataclasses.fields(p):
        assert f.name in names
    for name, _value, unit, source in rows:
        assert unit and source, name
    assert "| `mu` |" in p.describe_markdown()


def test_shared_figures_have_one_home():
    """The world's μ is the one core.tissue_figures records (shared with rrma-analyze),
    the middle of its range, inside the measured span; the arm base is the layout's."""
    p = WorldParams()
    assert p.mu == analysis.DEFAULT_MU == tissue_figures.WALL_FRICTION_MU
    lo, hi = tissue_figures.WALL_FRICTION_MU_RANGE
    assert WorldParams.field_range("mu") == (lo, hi)
    assert p.mu == pytest.approx(0.5 * (lo + hi))  # the middle of PHYSICS.md's 0.01–0.05
    mlo, mhi = tissue_figures.WALL_FRICTION_MU_MEASURED
    assert mlo <= lo < hi <= mhi
    assert p.arm_base_position_m == ARM_BASE_IN_BED_M


def test_every_range_has_its_nominal_in_the_middle_and_any_draw_is_a_world():
    """Calibration, not tuning: each nominal is the middle of its stated range (geometric
    middle for a range of a decade or more), and the corners of the study's ranges are
    valid worlds."""
    import dataclasses

    from hardware.sim.params import estimated_ranges, range_middle, range_scale

    p = WorldParams()
    ranged = [f.name for f in dataclasses.fields(p) if WorldParams.field_range(f.name)]
    assert len(ranged) >= 25
    for name in ranged:
        lo, hi = WorldParams.field_range(name)
        assert getattr(p, name) == pytest.approx(range_middle(lo, hi), rel=1e-9, abs=1e-15), name
        assert "estimate" in dict((r[0], r[3]) for r in p.describe())[name] or lo < hi
    ranges = estimated_ranges()
    for name in ("mu", "film_coefficient_N_s_m", "film_exponent", "nose_resistance_N",
                 "drape_width_m", "drape_length_m", "trough_radius_m", "twist_free_length_m",
                 "twist_shear_modulus_Pa", "twist_creep_s", "colon_inner_diameter_m"):
        assert name in ranges
    for lo, hi, scale in ranges.values():
        assert scale == range_scale(lo, hi)
        assert scale == ("log" if lo > 0 and hi / lo >= 10 * (1 - 1e-9) else "linear")
    assert ranges["film_coefficient_N_s_m"][2] == "log" and ranges["mu"][2] == "linear"
    for corner in (0, 1):
        draw = {k: v[corner] for k, v in ranges.items()}
        SimWorld("colon155", params=WorldParams(**draw), sensors=False).step(0.01)


def test_loose_lumen_loads_closed_forms():
    """PHYSICS.md's loose lumen: W_d = ρ g h w_d L_d on top; weight + W_d − lift at the
    bottom; nothing stretched (the natural perimeter is twice the capsule's)."""
    p = WorldParams()
    wd = 1050 * 9.81 * p.wall_thickness_m * p.drape_width_m * p.drape_length_m
    assert p.drape_weight_N() == pytest.approx(wd, rel=1e-12)
    assert 0.016 <= wd <= 0.062  # PHYSICS.md's 16–62 mN
    weight = p.capsule_mass_kg * p.gravity_m_s2
    assert p.loose_lumen_loads_N(-weight) == pytest.approx((weight + wd, wd))
    # the actuator's pull (37–72 mN at the paper's point) lifts part of the weight off
    bottom, top = p.loose_lumen_loads_N(0.055 - weight)
    assert bottom == pytest.approx(weight + wd - 0.055) and top == pytest.approx(wd)
    assert 0.085 <= bottom + top <= 0.135  # PHYSICS.md: ≈ 85–126 mN
    # a pull above weight + drape lifts the capsule against the top wall
    assert p.loose_lumen_loads_N(0.2) == pytest.approx((0.0, 0.2))
    r0 = 0.5 * p.colon_inner_diameter_m
    assert p.distension_load_N(r0) == 0.0 and 2 * math.pi * r0 > 1.9 * math.pi * 0.016
    assert p.lateral_room_m(r0) == pytest.approx(0.5 * math.pi * (r0 - 0.008))


def test_open_section_twist_and_its_constriction_closed_forms():
    """J = P h³/3 of a flattened tube (≈ 40× softer than a closed ring of the capsule's
    radius); the fixed-end constriction N = E h ε sin²γ / r0 · π D L_c with tan γ = r0 ψ/L:
    negligible at 90° over 10 cm, ≈ 0.5 N at 180°, several N at 360°, ∝ ψ⁴ when small."""
    p = WorldParams()
    r0, h = 0.5 * p.colon_inner_diameter_m, p.wall_thickness_m
    assert p.torsion_constant_m4() == pytest.approx(2 * math.pi * r0 * h**3 / 3, rel=1e-12)
    ring = 2 * math.pi * 0.008**3 * h
    assert 20 < ring / p.torsion_constant_m4() < 60
    assert p.twist_stiffness_N_m_rad == pytest.approx(
        p.twist_shear_modulus_Pa * p.torsion_constant_m4() / p.twist_free_length_m)
    for psi in (math.pi / 2, math.pi, 2 * math.pi):
        tg = r0 * psi / p.twist_free_length_m
        eps = math.sqrt(1 + tg * tg) - 1
        sin2 = tg * tg / (1 + tg * tg)
        n = p.wall_modulus_Pa * h * eps * sin2 / r0 * math.pi * 0.016 * p.contact_length_m
        assert p.twist_constriction_N(psi) == pytest.approx(n, rel=1e-9)
    assert p.twist_constriction_N(math.pi / 2) < 0.05
    assert 0.3 < p.twist_constriction_N(math.pi) < 1.0
    assert p.twist_constriction_N(2 * math.pi) > 3.0
    small = p.twist_constriction_N(0.02)
    assert p.twist_constriction_N(0.04) / small == pytest.approx(16.0, rel=1e-3)


def test_distension_load_identity():
    p = WorldParams()
    r0 = 0.0065
    eps = (0.008 - r0) / r0
    n = p.wall_modulus_Pa * eps * p.wall_thickness_m / 0.008 * math.pi * 0.016 * p.contact_length_m
    assert p.distension_load_N(r0) == pytest.approx(n, rel=1e-12)
    assert p.distension_load_N(0.009) == 0.0  # a lumen wider than the capsule is not distended
    # the Zhang-type resistance is the loss part of the SLS: zero at rest, peak at x = 1
    assert p.env_resistance_N(0.0, r0) == 0.0
    ell = math.sqrt(0.008**2 - r0**2)
    v_peak = ell / p.wall_relaxation_s
    assert p.env_resistance_N(v_peak, r0) > p.env_resistance_N(0.5 * v_peak, r0)
    assert p.env_resistance_N(v_peak, r0) > p.env_resistance_N(2.0 * v_peak, r0)
    h = 1e-7
    slope = p.env_resistance_slope_N_s_m(r0)
    assert p.env_resistance_N(h, r0) / h == pytest.approx(slope, rel=1e-4)


# ------------------------------------------------------------------------------
# analytic cases
# ------------------------------------------------------------------------------


def test_capsule_at_rest_under_gravity_stays_put():
    w = SimWorld("straight", params=WorldParams().replace(**WEAK), sensors=False)
    s0, phi0 = w.s, w.phi
    for _ in range(200):
        w.step(0.01)
    tr = w.truth()
    assert tr.s_m == s0 and tr.speed_m_s == 0.0
    assert tr.roll_rad == pytest.approx(phi0, abs=1e-12)
    assert abs(tr.twist_rad) < 1e-12
    assert abs(tr.lateral_offset_m) < 1e-15 and abs(tr.yaw_rad) < 1e-12
    # the trough carries weight and drape, the drape lies on top: nothing is distended
    p = w.params
    wd, weight = p.drape_weight_N(), p.capsule_mass_kg * p.gravity_m_s2
    assert tr.normal_bottom_N == pytest.approx(weight + wd, rel=1e-9)
    assert tr.normal_top_N == pytest.approx(wd, rel=1e-9)
    assert tr.normal_force_N == pytest.approx(weight + 2 * wd, rel=1e-9)


def _slide_threshold(p: WorldParams) -> float:
    return math.atan(p.mu)  # m g sin θ = μ m g cos θ (Coulomb alone, no drape)


@pytest.mark.parametrize("factor, slides", [(0.8, False), (0.97, False), (1.05, True), (2.0, True)])
def test_without_rotation_it_slides_only_when_the_axial_force_exceeds_mu_n(factor, slides):
    # a loose lumen, Coulomb alone (no film, nose or drape): N = m g cos θ
    p = WorldParams().replace(**WEAK, **COULOMB)
    theta = factor * _slide_threshold(p)
    w = SimWorld(_inclined_tube(theta), params=p, sensors=False)
    w.place_capsule(0.2)
    s0 = w.s
    t_run = 1.0
    for _ in range(100):
        w.step(0.01)
    if not slides:
        assert w.s == pytest.approx(s0, abs=1e-12)
        return
    # Coulomb sliding down the slope: a = g (sin θ − μ cos θ), exactly
    a = p.gravity_m_s2 * (math.sin(theta) - p.mu * math.cos(theta))
    assert w.v == pytest.approx(-a * t_run, rel=1e-6)
    assert w.s - s0 == pytest.approx(-0.5 * a * t_run**2, rel=2e-3)
    tr = w.truth()
    assert tr.friction_N == pytest.approx(p.mu * tr.normal_force_N, rel=1e-9)


def test_the_nose_term_holds_until_the_pull_exceeds_mu_n_plus_f_h():
    """The rate-independent nose/peel term is a second static threshold, axial only:
    m g sin θ must exceed μ N + F_h (no film, no drape)."""
    p = WorldParams().replace(**WEAK, **{**COULOMB, "nose_resistance_N": 0.004})
    weight = p.capsule_mass_kg * p.gravity_m_s2
    for excess, slides in ((-0.0005, False), (0.0005, True)):
        # solve m g sin θ − μ m g cos θ = F_h + excess for θ
        theta, target = 0.0, p.nose_resistance_N + excess
        for _ in range(50):
            f = weight * (math.sin(theta) - p.mu * math.cos(theta)) - target
            theta -= f / (weight * (math.cos(theta) + p.mu * math.sin(theta)))
        w = SimWorld(_inclined_tube(theta), params=p, sensors=False)
        w.place_capsule(0.2)
        for _ in range(50):
            w.step(0.01)
        assert (w.s < 0.2 - 1e-9) == slides
        if slides:  # a = excess / m
            assert w.v == pytest.approx(-excess / p.capsule_mass_kg * 0.5, rel=1e-4)


def test_distension_holds_the_capsule_only_in_a_stricture():
    """Hoop distension only where the natural perimeter is below the capsule's: a 13 mm
    stricture squeezes the capsule with N = E ε h / R · π D L_c (9.8 N); a magnetic pull
    of a few mN cannot move it there."""
    p = WorldParams().replace(mu_variation=0.0)
    tube = Tube([[-0.15, 0, 0.08], [0.15, 0, 0.08]], 0.0065, name="stricture")
    w = SimWorld(tube, params=p, sensors=False)
    w.place_capsule(w.s, roll_rad=None)
    for _ in range(20):
        w.step(0.01)
    tr = w.truth()
    assert tr.normal_force_N > p.distension_load_N(0.0065) > 9.0
    assert abs(w.s - 0.0175) < 1e-6
    loose = SimWorld("straight", params=p, sensors=False)
    loose.step(0.01)
    assert loose.truth().normal_force_N < 0.2  # the loose colon: two orders below


def test_magnetic_force_and_torque_match_core_magnetics():
    """The bilinear coefficients in the capsule's frame (off the centreline, yawed) give
    core.magnetics' dipole force and torque exactly."""
    from hardware.sim.world import magnetic_load

    w = SimWorld("colon155", sensors=False)
    _run(w, "RRMA", 0.37)
    assert abs(w.y) > 1e-5 and abs(w.chi) > 1e-4  # off the centreline and turned
    w._update_field()  # the coefficients at the state now (a step freezes them per 10 ms)
    src = w.sources()
    f = magnetics.dipole_force(src.actuator_position, src.actuator_moment,
                               src.capsule_position, src.capsule_moment)
    tau_m, fa, fv, fl, bt, _, _ = magnetic_load(w._coef, w.capsule_moment, math.cos(w._theta),
                                                math.sin(w._theta), math.cos(w.phi),
                                                math.sin(w.phi))
    t = w.tube.tangent(w.s)
    nl = np.array(w.tube.lateral_fast(w.s)[0])
    fvec = fa * t + fv * np.cross(nl, t) + fl * nl
    np.testing.assert_allclose(fvec, f, rtol=1e-9, atol=1e-12)
    b = magnetics.dipole_field(src.capsule_position, src.actuator_position, src.actuator_moment)
    tau = magnetics.dipole_torque(src.capsule_moment, b)
    assert tau_m == pytest.approx(float(tau @ src.capsule_axis), rel=1e-9, abs=1e-15)
    assert bt == pytest.approx(float(b @ src.capsule_axis), rel=1e-9, abs=1e-15)
    # the yaw torque (about t × n_l) the integrator uses: −M_c b_t sin(φ − γ)
    k = w.contact.chunk(w._coef.frame[4], w._coef.lateral)
    yaw = -w.capsule_moment * bt * (math.sin(w.phi) * k.cg - math.cos(w.phi) * k.sg)
    assert yaw == pytest.approx(float(tau @ np.cross(t, nl)), rel=1e-6, abs=1e-15)
    # over one chunk the frozen coefficients stay within 2 % of the exact force
    tr = w.truth()
    np.testing.assert_allclose(tr.magnetic_force_N, f, rtol=0.02, atol=2e-4 * np.linalg.norm(f))
    # the fast moment equals eq. (2) from core.actuation
    np.testing.assert_allclose(src.actuator_moment, w.actuator_moment_vector(), rtol=1e-12)


def test_truth_is_one_immutable_record_of_the_state():
    """truth() is a core.types.SimTruth of the state now, computed once per state (every
    caller shares it: it cannot be changed), a new one once the world moves."""
    w = SimWorld("colon155", sensors=False)
    _run(w, "RRMA", 0.2)
    tr = w.truth()
    assert isinstance(tr, SimTruth) and w.truth() is tr
    with pytest.raises(dataclasses.FrozenInstanceError):
        tr.s_m = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        tr.capsule_position_m[0] = 0.0
    pos, axis, mdir = w.capsule_pose()
    np.testing.assert_array_equal(tr.capsule_position_m, pos)
    np.testing.assert_array_equal(tr.capsule_axis_dir, axis)
    np.testing.assert_array_equal(tr.capsule_moment_dir, mdir)
    assert (tr.t_s, tr.s_m, tr.roll_rad, tr.twist_rad, tr.lateral_offset_m, tr.yaw_rad) == (
        w.t, w.s, w.phi, w.psi, w.y, w.chi)
    assert tr.pole_slip_count == w.pole_slips and tr.synchronous == w.synchronous
    w.step(0.01)
    assert w.truth() is not tr and w.truth().t_s == pytest.approx(tr.t_s + 0.01)


def test_the_field_coefficients_are_core_magnetics_dipole():
    """Each bilinear coefficient is core.magnetics' dipole: the field of each actuator
    basis moment along the capsule's frame, the force of each pair (actuator basis moment,
    capsule unit moment) along the tube's frame (off the centreline, yawed)."""
    w = SimWorld("colon155", sensors=False)
    _run(w, "RRMA", 0.37)
    assert abs(w.y) > 1e-5 and abs(w.chi) > 1e-4
    w._update_field()
    c = w._coef
    p_c, axis, u1, u2 = (np.array(v) for v in c.frame[:4])
    nl, nv = np.array(c.lateral[0]), np.array(c.lateral[1])
    t = np.array(w.tube.frame_fast(w.s)[1])
    p_a = w.arm.position
    th = math.radians(w.motor_model.angle_deg)
    m_a = w.actuator_moment_vector()
    # eq. 2's basis: m_a(θ_ax) = cos θ_ax·e_c + sin θ_ax·e_s with e_s = ω̂_a × e_c
    a_x_m = np.cross(w.arm.axis, m_a)
    basis = np.array([m_a * math.cos(th) - a_x_m * math.sin(th),
                      a_x_m * math.cos(th) + m_a * math.sin(th)])
    b = magnetics.dipole_field(p_c, p_a, basis) @ np.array([axis, u1, u2]).T  # (e, axes)
    np.testing.assert_allclose(np.array([c.Bt, c.B1, c.B2]), b.T, rtol=1e-12,
                               atol=1e-12 * np.abs(b).max())
    f = magnetics.dipole_force(p_a, basis[:, None, :], p_c, np.array([u1, u2]))
    fq = f.reshape(4, 3) @ np.array([t, nv, nl]).T  # ((cc, cs, sc, ss), axes)
    np.testing.assert_allclose(np.array([c.Ft, c.Fv, c.Fl]), fq.T, rtol=1e-12,
                               atol=1e-12 * np.abs(fq).max())


def test_start_state_is_the_operating_point():
    w = SimWorld("colon155", sensors=False)
    p = w.params
    pos, axis, mdir = w.capsule_pose()
    pose = actuation.actuator_pose(pos, axis, p.distance_m, p.alpha_rad, p.beta_rad)
    np.testing.assert_allclose(w.arm.position, pose.p_actuator, atol=1e-12)
    np.testing.assert_allclose(w.arm.axis, pose.axis, atol=1e-12)
    assert w.motor_model.angle_deg == pytest.approx(180.0)
    np.testing.assert_allclose(w.actuator_moment_vector(),
                               p.actuator_moment_Am2 * pose.moment_dir(math.pi), atol=1e-9)
    # the capsule starts aligned with the field: eq. (6)
    b = magnetics.dipole_field(pos, w.arm.position, w.actuator_moment_vector())
    np.testing.assert_allclose(mdir, actuation.capsule_moment_dir(b, axis), atol=1e-9)
    assert w.s == pytest.approx(0.5 * p.capsule_length_m)
    # force split at the operating point: ~6 mN propulsive, ~70 mN attractive (the brief)
    fs = actuation.force_split(pose, math.pi, p.actuator_moment_Am2, p.capsule_moment_Am2)
    assert 0.004 < float(fs.f_p[0] @ pose.omega_dc) < 0.009


def test_rotating_field_is_followed_when_slow_and_lost_when_too_fast():
    # a wall stiff in torsion: the capsule rolls against its slip law, not a wound-up wall
    slow = SimWorld("straight", params=WorldParams().replace(**STIFF_WALL), sensors=False)
    _run(slow, "CRMA", 1.0, speed_dps=360.0)
    phi0, t0 = slow.phi, slow.t
    _run(slow, "CRMA", 1.0, speed_dps=360.0)
    rate_slow = math.degrees((slow.phi - phi0) / (slow.t - t0))
    assert rate_slow == pytest.approx(360.0, rel=0.01)
    assert slow.synchronous and slow.pole_slips == 0

    # at nominal the film lets it follow the motor's 1500°/s; a Newtonian film at the top
    # of its range (c_f = 10 N·s/m) does not
    thick = WorldParams().replace(film_coefficient_N_s_m=10.0, film_exponent=1.0, **STIFF_WALL)
    fast = SimWorld("straight", params=thick, sensors=False)
    _run(fast, "CRMA", 1.0, speed_dps=1500.0)
    phi0, t0 = fast.phi, fast.t
    _run(fast, "CRMA", 1.0, speed_dps=1500.0)
    rate_fast = math.degrees((fast.phi - phi0) / (fast.t - t0))
    assert rate_fast < 0.5 * 1500.0  # the capsule cannot follow
    assert not fast.synchronous and fast.pole_slips > 5
    # the capacity it lost to: peak magnetic torque below the slip law's roll drag at
    # 1500°/s on a wall that does not turn
    p = fast.params
    tq_needed = p.roll_drag_torque_N_m(p.capsule_radius_m * math.radians(1500.0),
                                       fast.truth().normal_force_N)
    src = fast.sources()
    b = magnetics.dipole_field(src.capsule_position, src.actuator_position, src.actuator_moment)
    b_perp = b - (b @ src.capsule_axis) * src.capsule_axis
    assert p.capsule_moment_Am2 * 2.0 * np.linalg.norm(b_perp) < 2 * tq_needed


def test_roll_drag_stays_below_the_torque_capacity_at_the_papers_point():
    """PHYSICS.md's consistency check: rolling at 360°/s on a wall that does not turn
    (the worst case: all of ωR is slip) needs less torque than the magnet can give over a
    turn at α = 10°, d = 15 cm (M_c |B_⊥| ≥ 1.9 mN·m)."""
    w = SimWorld("colon155", sensors=False)
    _run(w, "RRMA", 1.0)
    p = w.params
    cap, n_max = math.inf, 0.0
    c = w._coef
    for th in np.linspace(0.0, 2 * math.pi, 73):
        b1 = math.cos(th) * c.B1[0] + math.sin(th) * c.B1[1]
        b2 = math.cos(th) * c.B2[0] + math.sin(th) * c.B2[1]
        cap = min(cap, p.capsule_moment_Am2 * math.hypot(b1, b2))
    for _ in range(100):
        w.step(0.01)
        n_max = max(n_max, w.truth().normal_force_N)
    drag = p.roll_drag_torque_N_m(p.capsule_radius_m * math.radians(360.0), n_max, 0.0025)
    assert 1.7e-3 < cap < 2.2e-3
    assert drag < 0.5 * cap, (drag, cap)


def test_a_constant_speed_push_gives_mu_n_plus_film_plus_nose():
    """Pushed at constant v without rotation the wall resists with μN + c_f (v/u_ref)^(n−1) v
    + F_h, and holds nothing sideways."""
    p = WorldParams().replace(**WEAK)
    w = SimWorld("straight", params=p, sensors=False)
    for v in (0.001, 0.0025, 0.005):
        w.place_capsule(0.1)
        w.drive(v)
        for _ in range(30):
            w.step(0.01)
        tr = w.truth()
        n = tr.normal_force_N
        film = p.film_coefficient_N_s_m * (v / p.film_ref_speed_m_s) ** (p.film_exponent - 1) * v
        expect = p.mu * n + film + p.nose_resistance_N
        assert tr.friction_axial_N == pytest.approx(expect, rel=1e-6)
        assert tr.film_axial_N == pytest.approx(film, rel=1e-6)
        assert tr.nose_force_N == pytest.approx(p.nose_resistance_N, rel=1e-9)
        assert tr.friction_axial_N == pytest.approx(p.axial_resistance_N(v, n), rel=1e-6)
    w.drive(None)


def test_rotation_divides_the_axial_coulomb_part_by_omega_r_over_v():
    """Rolling at ωR ≫ v on a wall that does not turn: the axial Coulomb part is
    μN·v/√(v² + ω²R²) ≈ μN·v/(ωR); the film's axial part is relieved the same way
    (it acts on the same slip) and the nose term not at all."""
    p = WorldParams().replace(**WEAK)
    w = SimWorld("straight", params=p, sensors=False)
    v, omega, r = 0.0025, math.radians(360.0), p.capsule_radius_m
    u = math.hypot(v, omega * r)
    w.place_capsule(0.1)
    w.drive(v, omega, hold_wall=True)
    for _ in range(30):
        w.step(0.01)
    tr = w.truth()
    n = tr.normal_force_N
    coulomb = p.mu * n * v / u
    film = p.film_coefficient_N_s_m * (u / p.film_ref_speed_m_s) ** (p.film_exponent - 1) * v
    assert tr.friction_axial_N == pytest.approx(coulomb + film + p.nose_resistance_N, rel=1e-6)
    assert coulomb == pytest.approx(p.mu * n / (omega * r / v), rel=2e-3)
    still = p.axial_resistance_N(v, n)
    assert tr.friction_axial_N < 0.6 * still
    assert tr.friction_axial_N - p.nose_resistance_N < 0.25 * (still - p.nose_resistance_N)
    w.drive(None)


def test_a_fixed_end_twist_presses_with_the_stated_constriction_load():
    """A segment twisted by ψ with its ends held presses on the capsule with PHYSICS.md's
    N_tw (tan γ = r0 ψ/L): the world's normal load grows by exactly that, and a
    constant-speed push meets μ·N_tw more resistance."""
    p = WorldParams().replace(**WEAK)
    w = SimWorld("straight", params=p, sensors=False)
    r0 = w.tube.radius(0.1)
    out = []
    for psi in (0.0, math.pi, 1.5 * math.pi):
        w.place_capsule(0.1)
        w.psi = psi
        w.drive(0.0025, 0.0, hold_wall=True)  # the wall held: ψ stays where it was put
        for _ in range(30):
            w.step(0.01)
        tr = w.truth()
        assert tr.twist_rad == psi
        out.append((tr.normal_force_N, tr.twist_constriction_N, tr.friction_axial_N))
        w.drive(None)
    (n0, c0, f0), *twisted = out
    assert c0 == 0.0
    mu = w.contact.wall_at(w.s)[0]  # the same stretch of wall in every push
    for psi, (n, c, f) in zip((math.pi, 1.5 * math.pi), twisted, strict=True):
        assert c == pytest.approx(p.twist_constriction_N(psi, r0), rel=1e-9)
        assert n - n0 == pytest.approx(c, rel=1e-9)
        assert f - f0 == pytest.approx(mu * c, rel=1e-6)
    assert 0.3 < twisted[0][1] < 1.0  # ≈ 0.5 N at 180° over 10 cm


def test_friction_only_dissipates_and_stays_within_the_slip_law():
    w = SimWorld("colon155", sensors=False)
    loop = OpenLoop(w, ScheduleParams(mode=Mode.CRMA))
    p = w.params
    for _ in range(150):
        loop.tick()
        tr = w.truth()
        assert tr.friction_axial_N * tr.speed_m_s >= -1e-15
        slip = tr.roll_rate_rad_s - tr.twist_rate_rad_s
        assert tr.friction_torque_N_m * slip >= -1e-15
        bound = p.mu * (1 + 3 * p.mu_variation) * tr.normal_force_N
        bound += p.film_force_N(max(tr.slip_m_s, 1e-3)) * 3 + p.nose_resistance_N
        assert tr.friction_N <= bound + 1e-12


def _energy(w: SimWorld) -> float:
    """Kinetic + elastic energy (J) of the capsule, the trough and the twist body (no
    magnet, level tube: gravity does no work)."""
    p = w.params
    k1, k2 = w._twist[0], w._twist[1]
    nb = p.capsule_mass_kg * p.gravity_m_s2 + p.drape_weight_N(w.tube.radius(w.s))
    kt = 1.0 / p.trough_radius_m
    return (0.5 * p.capsule_mass_kg * (w.v**2 + w.ydot**2) + 0.5 * w._I * w.phidot**2
            + 0.5 * w._Iy * w.chidot**2 + 0.5 * nb * kt * (w.y**2 + w._ell**2 * w.chi**2)
            + 0.5 * k1 * (w.psi - w.psi_k - w.psi_f) ** 2 + 0.5 * k2 * w.psi_k**2)


def test_energy_is_only_dissipated():
    """No magnet, a level loose tube, the capsule thrown sideways, rolling, yawing and
    moving along, the wall twisted: the mechanical energy never grows."""
    p = WorldParams().replace(**WEAK)
    w = SimWorld("straight", params=p, sensors=False)
    w.place_capsule(0.15)
    w.v, w.ydot, w.phidot, w.chidot = 0.02, 0.01, 20.0, 0.5
    w.y, w.chi, w.psi = 0.003, 0.1, 0.3
    e = [_energy(w)]
    for _ in range(300):
        w.step(0.002)
        e.append(_energy(w))
    de = np.diff(e)
    assert np.all(de <= 1e-12 * e[0]), de.max()
    assert e[-1] < 0.5 * e[0]


def _run_direction(world: SimWorld, seconds: float, sign: float) -> list[float]:
    """CRMA at 360°/s in the direction ``sign`` (±1) with the actuator kept over the true
    capsule; the lateral offset (m) after every tick."""
    loop = OpenLoop(world, ScheduleParams(mode=Mode.CRMA))

    class _OneWay:
        theta = math.radians(world.motor_model.angle_deg)

        def step(self, dt):
            self.theta += sign * math.radians(360.0) * dt
            return self.theta

    loop.schedule = _OneWay()  # type: ignore[assignment]
    out = []
    for _ in range(int(round(seconds / loop.dt))):
        loop.tick()
        out.append(world.y)
    return out


def test_rolling_drifts_sideways_one_way_under_crma_and_cancels_under_rrma():
    """Top and bottom contacts slip in opposite directions under roll: the bottom carries
    more load, so the capsule is pushed sideways, the way depending on the sense of
    rotation; RRMA alternates and its drift averages out."""
    p = WorldParams().replace(mu_variation=0.0, **STIFF_WALL)
    drift = {}
    for sign in (1.0, -1.0):
        w = SimWorld("straight", params=p, sensors=False)
        y = _run_direction(w, 3.0, sign)
        drift[sign] = float(np.mean(y[100:]))
    assert drift[1.0] * drift[-1.0] < 0  # opposite sides
    assert abs(drift[1.0]) > 1e-4 and abs(drift[-1.0]) > 1e-4  # 0.1 mm at least
    assert drift[1.0] == pytest.approx(-drift[-1.0], rel=0.25)  # mirror images
    rrma = SimWorld("straight", params=p, sensors=False)
    loop = OpenLoop(rrma, ScheduleParams(mode=Mode.RRMA))
    ys = []
    for _ in range(800):
        loop.tick()
        ys.append(rrma.y)
    # the lateral magnetic force swings it by ± a few mm each stroke, but on average (2–8 s)
    # the offset cancels
    assert max(map(abs, ys)) > abs(drift[1.0])
    assert abs(float(np.mean(ys[200:]))) < 0.1 * min(abs(drift[1.0]), abs(drift[-1.0]))


def test_the_trough_and_the_side_wall_restore_the_capsule():
    """Put off the centreline and turned, the capsule slides back towards the trough's
    bottom (k_y = N_bottom / trough radius) until friction holds it; beyond the lateral
    room the taut side wall pushes it back."""
    p = WorldParams().replace(**WEAK)
    w = SimWorld("straight", params=p, sensors=False)
    w.place_capsule(0.15)
    w.y, w.chi = 0.006, 0.3
    for _ in range(300):
        w.step(0.01)
    assert 0.0 <= w.y < 0.006 and 0.0 <= w.chi < 0.3
    # the remaining offset is held by static friction: k_y·y ≤ μN
    n = w.truth().normal_force_N
    kb = w.truth().normal_bottom_N / p.trough_radius_m
    assert kb * w.y <= p.mu * n * 1.01
    room = p.lateral_room_m(w.tube.radius(w.s))
    w.place_capsule(0.15)
    w.y = room + 0.002
    w.step(0.002)
    tr = w.truth()
    assert tr.normal_side_N > 0 and w.ydot < 0


# ------------------------------------------------------------------------------
# tissue twist
# ------------------------------------------------------------------------------


def test_constant_torque_creeps_as_the_burgers_compliance():
    tw = TissueTwist(WorldParams())
    torque = 1e-3
    psi = [tw.advance(torque, 0.01) for _ in range(6000)]  # 60 s
    for t_s in (5.0, 20.0, 60.0):
        assert psi[int(t_s / 0.01) - 1] == pytest.approx(tw.static_twist(torque, t_s), rel=0.03)
    # unbounded growth: the last 20 s add ≈ T·20/c3
    c = TwistCoefficients.from_params(WorldParams())
    assert psi[-1] - psi[-2001] == pytest.approx(torque * 20 / c.c3, rel=0.05)


def test_world_twist_is_the_tissue_kernel_under_the_wall_torque():
    """One sub-step per tick: the world's twist moves exactly as twist_step (and so as
    TissueTwist) under the torque the world reports passing to the wall."""
    p = WorldParams(substep_s=0.01, field_update_s=0.01)
    w = SimWorld("straight", params=p, sensors=False)
    loop = _run(w, "CRMA", 0.5)
    c = TwistCoefficients.from_params(p)
    for _ in range(20):
        before = (w.psi, w.psi_k, w.psi_f)
        loop.tick()
        torque = w.truth().friction_torque_N_m
        expect = twist_step(*before, torque, 0.01, c.k1, c.k2, c.c0, c.c2, c.c3)
        assert (w.psi, w.psidot, w.psi_k, w.psi_f) == pytest.approx(expect, rel=1e-12, abs=1e-18)
        tw = TissueTwist(c)
        tw.psi, tw.psi_k, tw.psi_f = before
        assert tw.advance(torque, 0.01) == pytest.approx(w.psi, rel=1e-12, abs=1e-18)
    assert abs(w.psi) > 0.01  # CRMA has twisted the wall


def test_a_stick_passes_the_full_magnetic_torque_to_the_wall():
    """CRMA on the loose colon: the open-section wall is soft, the capsule sticks to it at
    times (once the twist has squeezed it, always); while stuck, the torque on the wall is
    the magnetic torque (less the tiny roll inertia), not the μNR of a sliding contact."""
    w = SimWorld("straight", sensors=False)
    loop = OpenLoop(w, ScheduleParams(mode=Mode.CRMA))
    stuck = []
    for _ in range(300):
        loop.tick()
        tr = w.truth()
        if tr.slip_m_s < 1e-12:
            stuck.append((tr.friction_torque_N_m, tr.magnetic_torque_axial_N_m))
    assert len(stuck) > 50
    for wall, magnet in stuck:
        assert wall == pytest.approx(magnet, rel=0.15)
    assert max(abs(m) for _, m in stuck) > 10 * w.params.mu * 0.16 * w.params.capsule_radius_m


def test_alternating_torque_keeps_the_twist_bounded():
    tw = TissueTwist(WorldParams())
    torque, half = 1e-3, 0.5
    psi = []
    for i in range(20000):  # 200 s of a ±T square wave, 1 s period
        t = i * 0.01
        psi.append(tw.advance(torque if (t % (2 * half)) < half else -torque, 0.01))
    psi = np.abs(np.array(psi))
    early, late = psi[5000:10000].max(), psi[15000:].max()
    assert late <= early * 1.05
    c = tw.c
    assert late < torque * (1 / c.k1 + 1 / c.k2 + half / c.c3)  # elastic + one half-cycle
    assert late < 0.25 * TissueTwist(WorldParams()).static_twist(torque, 200.0)


def test_crma_accumulates_twist_and_rrma_does_not():
    crma = SimWorld("straight", sensors=False)
    _run(crma, "CRMA", 5.0)
    a = crma.psi
    _run(crma, "CRMA", 5.0)
    b = crma.psi
    assert b > a > 0.2  # grows in the direction of rotation

    rrma = SimWorld("straight", sensors=False)
    _run(rrma, "RRMA", 5.0)
    first = rrma.peak_twist
    _run(rrma, "RRMA", 5.0)
    assert rrma.peak_twist <= 1.2 * first
    assert rrma.peak_twist < 0.5 * b
    assert not rrma.truth().twist_limit_exceeded


# ------------------------------------------------------------------------------
# determinism, errors
# ------------------------------------------------------------------------------


def test_deterministic_by_seed_with_sensors():
    def run(seed):
        w = SimWorld("intestine", seed=seed, sensors=True)
        loop = OpenLoop(w, ScheduleParams(mode=Mode.RRMA))
        frames = [loop.tick() for _ in range(60)]
        return w, frames

    w1, f1 = run(5)
    w2, f2 = run(5)
    w3, _ = run(6)
    assert w1.s == w2.s and w1.phi == w2.phi and w1.psi == w2.psi
    if f1[0] is not None:
        for a, b in zip(f1, f2, strict=True):
            np.testing.assert_array_equal(a.readings, b.readings)
    assert not np.allclose(w1.capsule_pose()[0], w3.capsule_pose()[0])


def test_step_and_place_validate():
    w = SimWorld("straight", sensors=False)
    with pytest.raises(ValueError, match="dt"):
        w.step(0.0)
    with pytest.raises(ValueError, match="s_m must be in"):
        w.place_capsule(1.0)
    with pytest.raises(ValueError, match="longer"):
        SimWorld(Tube([[0, 0, 0.08], [0.02, 0, 0.08]], 0.006), sensors=False)


def test_step_size_does_not_change_the_physics_much():
    a = SimWorld("straight", sensors=False)
    b = SimWorld("straight", params=WorldParams().replace(substep_s=0.0005), sensors=False)
    _run(a, "RRMA", 3.0)
    _run(b, "RRMA", 3.0)
    assert a.peak_twist == pytest.approx(b.peak_twist, rel=0.03)
    assert a.s - 0.0175 == pytest.approx(b.s - 0.0175, rel=0.05)
    assert a.s - 0.0175 > 0.003  # it moved


def test_finishes_at_the_end_of_the_tube():
    p = WorldParams().replace(**WEAK, **COULOMB)
    w = SimWorld(_inclined_tube(-0.3), params=p, sensors=False)
    for _ in range(300):
        w.step(0.01)
    tr = w.truth()
    assert tr.finished and tr.progress_fraction == pytest.approx(1.0)


def test_close_is_idempotent_and_realtime_pacer_sleeps_to_the_wall_clock():
    from hardware.sim.world import RealtimePacer

    now = [100.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    with SimWorld("straight", sensors=False) as w:
        pacer = RealtimePacer(w, speed=2.0, clock=lambda: now[0], sleep=sleep)
        for _ in range(10):
            pacer.tick(0.01)
        assert now[0] == pytest.approx(100.0 + 0.1 / 2.0)
        assert pacer.lag_s == 0.0
    w.close()
    assert w.arm.closed


def test_steady_rolling_speed_balances_the_resistances():
    """Quasi-static balance along the tube under CRMA (a wall stiff in torsion, so the
    slip is R·φ̇): F_axial = F_h + (μN/|u| + c_film(|u|))·v, u = (v, R·ω_rel)."""
    p = WorldParams().replace(mu_variation=0.0, **STIFF_WALL)
    w = SimWorld("straight", params=p, sensors=False)
    _run(w, "CRMA", 3.0)
    tr = w.truth()
    v = tr.speed_m_s
    w_rel = tr.roll_rate_rad_s - tr.twist_rate_rad_s
    r = p.capsule_radius_m
    resist = p.axial_resistance_N(v, tr.normal_force_N, r * w_rel)
    assert v > 0.001  # mm/s under rotation
    assert tr.magnetic_force_axial_N == pytest.approx(resist, rel=0.03)
    assert tr.friction_axial_N == pytest.approx(resist, rel=0.03)


@pytest.mark.parametrize("name, seed", [("straight", 0), ("colon155", 0), ("intestine", 0),
                                        ("intestine", 1), ("intestine", 2)])
def test_operating_pose_is_reachable_along_every_named_tube(name, seed):
    w = SimWorld(name, seed=seed, sensors=False)
    s = np.arange(w._s_min, w._s_max, 0.02)
    for si in s:
        w.arm.check_workspace(w.operating_pose(float(si)).p_actuator)


def test_world_accepts_a_tube_file():
    from pathlib import Path

    f = Path(__file__).resolve().parents[1] / "static" / "tubes" / "s_bend_example.csv"
    w = SimWorld(str(f), sensors=False)
    assert w.tube.name == "s_bend_example"
    with pytest.raises(ValueError, match="unknown tube name"):
        SimWorld("nowhere", sensors=False)


def test_the_real_rmd_driver_turns_the_world_motor_over_a_virtual_can_bus():
    can = pytest.importorskip("can")
    from hardware.rmd import RmdMotor
    from hardware.sim.rmd import SimRmdMotor

    w = SimWorld("straight", sensors=False)
    chan = f"rrma-sim-world-{id(w)}"
    with can.Bus(interface="virtual", channel=chan) as bus_a, \
            can.Bus(interface="virtual", channel=chan) as bus_b:
        peer = SimRmdMotor(bus_b, motor_id=1, model=w.motor_model)
        try:
            drv = RmdMotor(bus_a, motor_id=1, timeout=1.0)
            drv.run()
            drv.set_position(270.0, 360.0)
            for _ in range(50):  # 0.5 s of simulated time: 90° at ≤ 360°/s
                w.step(0.01)
            assert drv.read_multi_turn_angle() == pytest.approx(270.0, abs=0.5)
            assert math.degrees(w._theta) == pytest.approx(270.0, abs=0.5)
        finally:
            peer.shutdown()
