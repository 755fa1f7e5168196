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
from hardware.sim.tubes import Tube
from hardware.sim.twist import END_CONDITIONS, end_condition, side_lengths
from hardware.sim.world import OpenLoop, SimWorld

#: an actuator too weak to matter (the world always has one): the capsule feels gravity only
WEAK = dict(actuator_moment_Am2=1e-12, mu_variation=0.0)
#: Coulomb alone: no mucus film, no nose/peel term, no drape (for the textbook cases)
COULOMB = dict(film_coefficient_N_s_m=0.0, nose_resistance_N=0.0, drape_width_m=0.0)
#: a wall the bench holds whatever the capsule does (isolates the slip law)
STIFF_WALL = dict(bench_friction=1e6)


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
                 "wall_modulus_Pa", "wall_modulus_ratio", "wall_relaxation_s",
                 "segment_end_condition", "fixation_slip_torque_N_m", "bench_friction",
                 "wall_roll_damping_N_m_s", "colon_inner_diameter_m"):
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


def test_the_twist_torque_and_constriction_derive_from_one_energy():
    """T = ∂U/∂ψ and N_tw = Σ (L_c/2)/ℓ_i · ∂U_h,i/∂r_w by central differences of the one
    strain energy, for every end condition, short and long sides, small and large twist;
    the closed forms' small-twist limits (PHYSICS.md: N = π·E·h·L_c·t⁴ for two equal
    clamped sides; the torsion G·J/ℓ per held side); a free side stores nothing."""
    p = WorldParams()
    w = p.twist_wall()
    r0, h = 0.5 * p.colon_inner_diameter_m, p.wall_thickness_m
    assert p.torsion_constant_m4() == pytest.approx(2 * math.pi * r0 * h**3 / 3, rel=1e-12)
    assert w.gj == pytest.approx(p.wall_modulus_Pa / 3 * p.torsion_constant_m4(), rel=1e-12)
    assert w.r_w == p.capsule_radius_m  # the loose wall is wrung onto the capsule
    for ells in ((0.005, 0.1), (0.03, 0.07), (0.1, 0.1)):
        for conds in ((a, b) for a in END_CONDITIONS for b in END_CONDITIONS):
            for psi in (0.05, 0.7, 3.0, -2.0):
                u, t, dt, n, _ = w.response(psi, ells, conds)
                e = 1e-6 * max(1.0, abs(psi))
                fd_t = (w.energy(psi + e, ells, conds) - w.energy(psi - e, ells, conds)) / (2 * e)
                assert t == pytest.approx(fd_t, rel=1e-6, abs=1e-15), (ells, conds, psi)
                fd_k = (w.response(psi + e, ells, conds)[1]
                        - w.response(psi - e, ells, conds)[1]) / (2 * e)
                assert dt == pytest.approx(fd_k, rel=1e-5, abs=1e-12), (ells, conds, psi)
                # the constriction: the helical energy's radial derivative, per side
                n_fd = 0.0
                for ell, cond in zip(ells, conds, strict=True):
                    if cond != "clamped":
                        continue
                    er = 1e-9
                    helix = [w.energy(psi, (ell, ell), (cond, cond), r_w=w.r_w + d)
                             - w.energy(psi, (ell, ell), ("pinned", "pinned"), r_w=w.r_w + d)
                             for d in (er, -er)]
                    n_fd += w.half_contact / ell * (helix[0] - helix[1]) / (2 * er) / 2
                assert n == pytest.approx(n_fd, rel=1e-4, abs=1e-12), (ells, conds, psi)
            assert w.response(0.3, ells, ("free", "free"))[:4] == (0.0, 0.0, 0.0, 0.0)
    # small twist: two equal clamped sides press with 1.25·π·E·h·L_c·t⁴, t = R·ψ/ℓ — the
    # fibres' hoop pull (PHYSICS.md's π·E·h·L_c·t⁴) plus the energy's area term (a wider
    # wrap strains more wall: π·ℓ·E·h·ε², a quarter more), which PHYSICS.md's form omits
    ell, psi = 0.1, 0.02
    t4 = (p.capsule_radius_m * psi / ell) ** 4
    n = w.response(psi, (ell, ell), ("clamped", "clamped"))[3]
    assert n == pytest.approx(1.25 * math.pi * p.wall_modulus_Pa * h * p.contact_length_m * t4,
                              rel=1e-3)
    assert w.response(psi, (ell, ell), ("pinned", "pinned"))[2] == pytest.approx(2 * w.gj / ell)
    # the constriction the magnet's torque capacity implies: tens of mN, not newtons
    # (the contradiction of issue 23: 42 N from a wall whose spring carried 2 mN·m)
    from scipy.optimize import brentq
    for ell in (0.005, 0.05, 0.15):
        psi = brentq(lambda x, ell=ell: w.response(x, (ell, ell), ("clamped",) * 2)[1] - 3.6e-3,
                     0.0, 60.0)
        assert w.response(psi, (ell, ell), ("clamped",) * 2)[3] < 0.1


def test_each_side_runs_to_its_end_or_fixation():
    """ℓ_i from the capsule's contact edge to the tube's end where that is nearer than
    the fixation spacing (held as the segment's end condition), else the fixation spacing,
    pinned; never below the minimum; the codes 0/1/2 are free/pinned/clamped."""
    assert [end_condition(c) for c in (0, 0.4, 1, 1.6, 2)] == [
        "free", "free", "pinned", "clamped", "clamped"]
    with pytest.raises(ValueError, match="0 \\(free\\), 1 \\(pinned\\) or 2"):
        end_condition(3)
    ells, conds = side_lengths(0.0175, 0.155, 0.025, 0.1, 2.0, 0.005)
    assert ells == pytest.approx((0.005, 0.1))
    assert conds == ("clamped", "pinned")  # 125 mm to the far end: beyond the fixation
    ells, conds = side_lengths(0.0775, 0.155, 0.025, 0.1, 0.0, 0.005)
    assert ells == pytest.approx((0.065, 0.065)) and conds == ("free", "free")
    ells, conds = side_lengths(1.5, 3.0, 0.025, 0.1, 0.0, 0.005)
    assert ells == (0.1, 0.1) and conds == ("pinned", "pinned")
    w = SimWorld("colon155", params=WorldParams(segment_end_condition=2.0), sensors=False)
    assert w.twist_sides()[1] == ("clamped", "pinned")
    assert w.twist_sides(0.0775)[1] == ("clamped", "clamped")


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
    np.testing.assert_allclose(tr.magnetic_force_N, f, rtol=0.02, atol=1e-3 * np.linalg.norm(f))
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


def test_a_twisted_wall_presses_with_its_constriction_and_adds_mu_n_to_a_push():
    """The wall put at an elastic twist ψ (clamped ends, held by the rig) presses on the
    capsule with the energy's constriction (relaxed: no SLS part when it was put there,
    not loaded), the normal load grows by exactly that, and a constant-speed push meets μ·N
    more resistance."""
    p = WorldParams().replace(**WEAK, segment_end_condition=2.0)
    w = SimWorld("colon155", params=p, sensors=False)
    out = []
    for psi in (0.0, 1.0, 2.0):
        w.place_capsule(0.0775)
        w.psi = psi
        w.drive(0.0025, 0.0, hold_wall=True)  # the wall held: ψ stays where it was put
        for _ in range(5):
            w.step(0.002)
        tr = w.truth()
        assert tr.twist_rad == psi
        ells, conds = w.twist_sides()
        expect = w._twall.response(psi, ells, conds)[3]
        out.append((tr.normal_force_N, tr.twist_constriction_N, tr.friction_axial_N, expect))
        w.drive(None)
    (n0, c0, f0, _), *twisted = out
    assert c0 == 0.0
    mu = w.contact.wall_at(w.s)[0]
    for n, c, f, expect in twisted:
        # (the push moved the capsule 0.025 mm since the loads: the sides changed a hair)
        assert c == pytest.approx(expect, rel=1e-4) and c > 0
        assert n - n0 == pytest.approx(c, rel=1e-5)
        assert f - f0 == pytest.approx(mu * c, rel=1e-4)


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
    """Kinetic + elastic energy (J) of the capsule, the trough and the twisted wall (its
    strain energy at the elastic twist, relaxed, plus the SLS part's store q²/(2·k(r−1))
    with k the relaxed tangent; no magnet, level tube: gravity does no work)."""
    p = w.params
    ells, conds = w.twist_sides()
    u, _, k, _, _ = w._twall.response(w.psi - w.psi_s, ells, conds)
    visco = w.q_t**2 / (2 * k * (w._twall.ratio - 1.0)) if k > 0 else 0.0
    nb = p.capsule_mass_kg * p.gravity_m_s2 + p.drape_weight_N(w.tube.radius(w.s))
    kt = 1.0 / p.trough_radius_m
    return (0.5 * p.capsule_mass_kg * (w.v**2 + w.ydot**2) + 0.5 * w._I * w.phidot**2
            + 0.5 * w._Iy * w.chidot**2 + 0.5 * nb * kt * (w.y**2 + w._ell**2 * w.chi**2)
            + u + visco)


def test_energy_is_only_dissipated():
    """No magnet, a level loose tube, the capsule thrown sideways, rolling, yawing and
    moving along, the wall twisted: the mechanical energy never grows."""
    # a pinned segment off the bench (a linear torsion spring: its SLS store is exact)
    p = WorldParams().replace(**WEAK, bench_friction=0.0, segment_end_condition=1.0)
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


def _crma(world: SimWorld, seconds: float) -> list:
    loop = OpenLoop(world, ScheduleParams(mode=Mode.CRMA))
    out = []
    for _ in range(int(round(seconds / loop.dt))):
        loop.tick()
        out.append(world.truth())
    return out


def test_the_wall_never_holds_more_torque_than_can_hold_it():
    """Contract 18's invariant over CRMA runs that wind the wall up (clamped, off the
    bench) and on the bench: the wall's torque never exceeds what the capsule can pass on
    at that instant (R·(μN + F_film) sliding, m_c·|B⊥| sticking) plus the bench and the
    wall's own damping — and the torque the capsule passes on stays within its contact."""
    for changes in (dict(bench_friction=0.0, segment_end_condition=2.0),
                    dict(segment_end_condition=2.0), dict(bench_friction=0.0,
                                                          segment_end_condition=1.0)):
        w = SimWorld("colon155", params=WorldParams().replace(**changes), sensors=False)
        truths = _crma(w, 4.0)
        assert 0.0 < w.max_wall_torque_ratio <= 1.0 + 1e-9, (changes, w.max_wall_torque_ratio)
        cap = w.capsule_moment * 0.004  # the field at the capsule is ≤ 4 mT here
        assert max(abs(t.wall_torque_N_m) for t in truths) <= cap + abs(w.bench_torque) + 1e-4


def _roll_in_place(world: SimWorld, seconds: float, rate_rad_s: float = 2 * math.pi) -> list:
    """The capsule held in place and rolled at ``rate_rad_s`` (a rig's push at 0 mm/s):
    the slip passes a steady one-way torque to the wall; the truth after every 10 ms."""
    world.drive(0.0, rate_rad_s)
    out = []
    for _ in range(int(round(seconds / 0.01))):
        world.step(0.01)
        out.append(world.truth())
    world.drive(None)
    return out


def test_the_elastic_twist_creeps_to_a_bound_and_the_fixation_slip_relieves_it():
    """A standard linear solid, not a Burgers body: under a steady one-way torque (the
    capsule rolled in place, clamped ends, off the bench, fixations that never slip) the
    elastic twist creeps from its instantaneous value to a bound — up by at most the
    modulus ratio — and stays there; with fixations that slip at a low threshold the wall's
    torque stays at the threshold, the elastic twist relieved while the turn goes on."""
    held = WorldParams(bench_friction=0.0, segment_end_condition=2.0,
                       fixation_slip_torque_N_m=1.0, **WEAK)
    w = SimWorld("colon155", params=held, sensors=False)
    w.place_capsule(0.0775)
    psi = np.array([t.twist_rad for t in _roll_in_place(w, 40.0)])
    assert w.psi_s == 0.0 and psi[-1] > 0
    tau = held.wall_relaxation_s
    early = psi[int(0.2 / 0.01)]  # long after the wall's damping, long before relaxation
    assert abs(psi[-1] - psi[-500]) < 0.01 * psi[-1]  # the last 5 s: no creep left
    assert early < psi[-1] <= held.wall_modulus_ratio * early * 1.05
    assert psi[int(10 * tau / 0.01)] > 0.95 * psi[-1]  # done within a few relaxation times
    slips = held.replace(fixation_slip_torque_N_m=1e-5)
    w = SimWorld("colon155", params=slips, sensors=False)
    w.place_capsule(0.0775)
    truths = _roll_in_place(w, 10.0)
    assert w.psi_s > 0.5  # the fixations slid on
    assert max(abs(t.wall_torque_N_m) for t in truths[100:]) <= 1e-5 * 1.05
    assert w.psi - w.psi_s < 0.1 * w.psi


def test_a_fibre_strained_past_failure_tears_the_wall_and_ends_the_trial():
    """A helical fibre strain past WorldParams.wall_failure_strain marks the world torn
    (truth().torn) and a trial's monitor ends the run as "torn", never with a number."""
    from types import SimpleNamespace

    from core.control_types import ControllerState
    from hardware.sim.trial import TrialMonitor

    p = WorldParams(bench_friction=0.0, segment_end_condition=2.0, wall_failure_strain=1e-6,
                    fixation_slip_torque_N_m=1.0, **WEAK)
    w = SimWorld("colon155", params=p, sensors=False)
    w.place_capsule(0.0775)
    monitor = TrialMonitor(w)
    snap = SimpleNamespace(estimate=None, state=ControllerState.IDLE, reason="", heading=None)
    assert monitor.observe(snap) is None
    _roll_in_place(w, 2.0)
    tr = w.truth()
    assert tr.torn and tr.wall_fibre_strain > 1e-6
    assert monitor.observe(snap) == "torn"


def test_on_the_bench_the_wall_turns_only_when_the_torque_passes_its_friction():
    """The segment on its bench: the bottom wall is pinned between capsule and bench, so
    the wall turns only when the torque on it passes T_g = μ_b·(N_bottom + wall weight)·R_o;
    below that it holds (ψ̇ = 0) and the bench carries the torque (|T_bench| ≤ T_g)."""
    p = WorldParams(segment_end_condition=0.0)  # free ends: only the bench holds the wall
    w = SimWorld("colon155", params=p, sensors=False)
    truths = _crma(w, 3.0)
    lever = p.bench_friction * (p.capsule_radius_m + p.wall_thickness_m)
    for t in truths:
        tg = lever * (t.normal_bottom_N + p.drape_weight_N(t.lumen_radius_m))
        assert abs(t.bench_torque_N_m) <= tg * (1 + 1e-9) + 1e-12
        if abs(t.bench_torque_N_m) < 0.999 * tg:
            assert t.twist_rate_rad_s == 0.0
    # a slippery bench lets the free segment turn with the capsule
    w2 = SimWorld("colon155", params=p.replace(bench_friction=1e-3), sensors=False)
    _crma(w2, 3.0)
    assert abs(w2.psi) > 5 * abs(w.psi) and abs(w2.psi) > 0.2


def test_on_the_bench_the_tube_slides_sideways_only_past_its_friction():
    """The section under the capsule is held sideways by the bench's friction
    μ_b·(N_bottom + W_d + W_b) and, between held ends, by the segment's bending k_b; it
    slides only past that friction (|F_bench| never above it), and a free-ended segment
    (W_b: its whole weight must slide) stays put under CRMA's sideways traction."""
    for cond, mu_b in ((1.0, 0.1), (2.0, 0.1), (0.0, 0.3)):
        p = WorldParams(segment_end_condition=cond, bench_friction=mu_b)
        w = SimWorld("colon155", params=p, sensors=False)
        truths = _crma(w, 3.0)
        k_b, w_b = w.bench_hold()
        for t in truths:
            hold = mu_b * (t.normal_bottom_N + p.drape_weight_N(t.lumen_radius_m) + w_b)
            assert abs(t.bench_lateral_N) <= hold * (1 + 1e-9) + 1e-12
        if cond == 0.0:
            assert w_b > 0.0 and k_b == 0.0
            assert w.bench_slides == 0 and all(t.bench_offset_m == 0.0 for t in truths)
        else:  # held ends: it slides, a few µm, far less than the capsule moves sideways
            assert w_b == 0.0 and k_b > 0.0 and w.bench_slides > 0
            offsets = [abs(t.bench_offset_m) for t in truths]
            assert 0.0 < max(offsets) < 0.1 * max(abs(t.lateral_offset_m) for t in truths)
    # off the bench nothing slides
    w = SimWorld("straight", sensors=False)
    _crma(w, 1.0)
    assert w.bench_slides == 0 and w.truth().bench_offset_m == 0.0


def test_the_bench_and_the_bending_carry_the_magnets_sideways_pull_at_rest():
    """Action and reaction through the wall: the capsule put 4 mm off its trough's bottom
    with the magnet held still settles; then the magnet's lateral pull on it is what the
    section carries, k_b·y_b − F_bench (pinned ends), or −F_bench alone (free ends on a
    slippery bench, which the tube slid sideways on, towards the capsule)."""
    for cond, mu_b in ((1.0, 0.1), (0.0, 0.01)):
        p = WorldParams(segment_end_condition=cond, bench_friction=mu_b)
        w = SimWorld("colon155", params=p, sensors=False)
        w.place_capsule(0.07, roll_rad=None)
        w.y = 0.004
        for _ in range(2000):
            w.step(0.01)
        assert abs(w.ydot) < 2e-5 and abs(w.v) < 1e-4  # settled
        t = w.truth()
        k_b, _ = w.bench_hold()
        pull = float(np.dot(t.magnetic_force_N, w.tube.lateral_fast(w.s)[0]))
        assert abs(pull) > 2e-4
        assert k_b * t.bench_offset_m - t.bench_lateral_N == pytest.approx(pull, rel=0.01)
        assert t.bench_offset_m > 0.0


def test_the_segments_bending_stiffness_closed_forms():
    """k_b of a beam loaded at a, b from its ends: clamped = pinned·L²/(a·b) (4× at the
    middle); symmetric in a ↔ b; pinned at the middle 48·EI/L³; stiffer with E."""
    p = WorldParams(segment_end_condition=1.0)
    w = SimWorld("colon155", params=p, sensors=False)
    length, r0 = w.tube.length, w.tube.radius(0.5 * w.tube.length)
    ei = p.wall_modulus_Pa * 2 * p.wall_thickness_m * (math.pi * r0) ** 3 / 12
    k_mid, w_b = w.bench_hold(0.5 * length)
    assert w_b == 0.0 and k_mid == pytest.approx(48 * ei / length**3, rel=1e-9)
    assert w.bench_hold(0.04)[0] == pytest.approx(w.bench_hold(length - 0.04)[0], rel=1e-6)
    wc = SimWorld("colon155", params=p.replace(segment_end_condition=2.0), sensors=False)
    a = 0.04
    assert wc.bench_hold(a)[0] == pytest.approx(
        w.bench_hold(a)[0] * length**2 / (a * (length - a)), rel=1e-9)
    assert wc.bench_hold(0.5 * length)[0] == pytest.approx(4 * k_mid, rel=1e-9)
    stiff = SimWorld("colon155", params=p.replace(wall_modulus_Pa=2e6), sensors=False)
    assert stiff.bench_hold(a)[0] > w.bench_hold(a)[0]


def test_the_bottom_and_top_loads_balance_weight_and_lift_in_every_tick():
    """N_bottom − N_top = m·g − F_z (F_z the magnetic force's vertical part) while both
    contacts carry the drape — in every tick of a CRMA run (the loads of its last
    sub-step against the field of that sub-step)."""
    w = SimWorld("colon155", sensors=False)
    loop = OpenLoop(w, ScheduleParams(mode=Mode.CRMA))
    p = w.params
    mg = p.capsule_mass_kg * p.gravity_m_s2
    for _ in range(200):
        loop.tick()
        t = w.truth()
        fz = float(t.magnetic_force_N[2])
        if t.normal_bottom_N > 0:
            assert t.normal_bottom_N - t.normal_top_N == pytest.approx(mg - fz, rel=0.02,
                                                                       abs=2e-4)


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
    assert a.peak_twist == pytest.approx(b.peak_twist, rel=0.15, abs=math.radians(0.2))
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


def test_step_listeners_run_in_order_and_a_first_one_before_those_added():
    """A benchmark's truth (``first``) is taken before the board's sample of the same step
    (added earlier, when the array was opened), each once per step, after the step."""
    w = SimWorld("colon155", sensors=False)
    calls: list[tuple[str, float]] = []
    w.add_step_listener(lambda t: calls.append(("board", t)))
    w.add_step_listener(lambda t: calls.append(("later", t)))
    w.add_step_listener(lambda t: calls.append(("truth", t)), first=True)
    w.step(0.01)
    w.step(0.01)
    assert [n for n, _ in calls] == ["truth", "board", "later"] * 2
    assert [t for _, t in calls] == pytest.approx([0.01] * 3 + [0.02] * 3)


def _let_wall_time_pass(s: float) -> None:
    """Until the wall clock has moved on by at least ``s`` (an event, not a timing claim)."""
    import time

    end = time.monotonic() + s
    while time.monotonic() < end:
        time.sleep(s / 4)


def test_on_the_wall_clock_the_drive_answers_where_its_shaft_is_when_asked():
    """A world stepped on the wall clock (core.runner's world_clock "wall"): the simulated
    drive answers with the shaft's angle at the wall time it is asked (the last step's
    angle plus speed × the time since that step ended, as a real shaft turns between the
    host's requests), never past the next step; in simulated time it answers the step's
    angle however long the wall clock ran. Over python-can's virtual bus, to the real
    driver."""
    import time

    from hardware.sim.can_link import MotorLink

    world = SimWorld(tube="colon155", seed=0)
    link = MotorLink(world.motor_model, "virtual", protocol="v1",
                     answer_clock=world.device_time)
    try:
        world.motor_model.set_speed(360.0)
        for _ in range(5):  # up to speed (36000 °/s²: 10 ms)
            world.step(0.01)
        assert world.motor_model.speed_dps == pytest.approx(360.0)
        at_step = world.motor_model.angle_deg
        _let_wall_time_pass(0.02)
        assert link.motor.read_multi_turn_angle() == pytest.approx(at_step, abs=0.011)

        world.run_on_wall_clock(0.25)
        before = time.monotonic()
        world.step(0.01)
        after_step = time.monotonic()
        at_step = world.motor_model.angle_deg
        _let_wall_time_pass(0.02)
        asked = time.monotonic()
        read = link.motor.read_multi_turn_angle()
        answered = time.monotonic()
        lo = at_step + 360.0 * min(asked - after_step, 0.25)
        hi = at_step + 360.0 * min(answered - before, 0.25)
        assert lo - 0.011 <= read <= hi + 0.011, (lo, read, hi)
        assert read > at_step + 360.0 * 0.02 - 0.011  # it ran on: ≥ 20 ms of turning
        # the next step (as long as the cap) starts where the world is: never behind it
        world.step(0.25)
        assert world.motor_model.angle_deg == pytest.approx(at_step + 360.0 * 0.25, abs=1e-6)
    finally:
        link.close()
    with pytest.raises(ValueError, match="max_ahead_s"):
        world.run_on_wall_clock(0.0)
