"""The simulated world against analytic cases and independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import actuation, analysis, magnetics, tissue_figures
from core.layout import ARM_BASE_IN_BED_M
from core.schedules import Mode, ScheduleParams
from hardware.sim.params import WorldParams
from hardware.sim.tissue import TissueTwist, TwistCoefficients, twist_step
from hardware.sim.tubes import Tube
from hardware.sim.world import OpenLoop, SimWorld

#: an actuator too weak to matter (the world always has one): the capsule feels gravity only
WEAK = dict(actuator_moment_Am2=1e-12, mu_variation=0.0)


def _inclined_tube(angle_rad: float, length: float = 0.3, height: float = 0.08) -> Tube:
    """Straight tube rising at ``angle_rad`` along +s (in the x–z plane)."""
    d = np.array([math.cos(angle_rad), 0.0, math.sin(angle_rad)])
    p0 = np.array([-0.1, 0.0, height])
    return Tube(np.stack([p0, p0 + length * d]), 0.0065, name="inclined")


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
    """μ of the world and of rrma-analyze is one figure; the arm base is the layout's."""
    p = WorldParams()
    assert p.mu == analysis.DEFAULT_MU == tissue_figures.WALL_FRICTION_MU
    lo, hi = tissue_figures.WALL_FRICTION_MU_RANGE
    assert lo <= p.mu <= hi
    assert p.arm_base_position_m == ARM_BASE_IN_BED_M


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
    assert tr["s_m"] == s0 and tr["speed_m_s"] == 0.0
    assert tr["roll_rad"] == pytest.approx(phi0, abs=1e-12)
    assert abs(tr["twist_rad"]) < 1e-12
    # the wall carries the weight and the distension load
    p = w.params
    expect = p.distension_load_N(0.0065) + p.capsule_mass_kg * p.gravity_m_s2
    assert tr["normal_force_N"] == pytest.approx(expect, rel=1e-6)


def _slide_threshold(p: WorldParams) -> float:
    return math.atan(p.mu)  # m g sin θ = μ m g cos θ without distension


@pytest.mark.parametrize("factor, slides", [(0.8, False), (0.97, False), (1.05, True), (2.0, True)])
def test_without_rotation_it_slides_only_when_the_axial_force_exceeds_mu_n(factor, slides):
    # a lumen wider than the capsule: no distension, no lumen to open; N = m g cos θ
    p = WorldParams().replace(colon_inner_diameter_m=0.02, **WEAK)
    theta = factor * _slide_threshold(p)
    tube = Tube(_inclined_tube(theta).control_points, 0.01, name="wide")
    w = SimWorld(tube, params=p, sensors=False)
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
    assert tr["friction_N"] == pytest.approx(p.mu * tr["normal_force_N"], rel=1e-9)


def test_distension_holds_the_capsule_against_a_pull_below_mu_n_and_not_above():
    """A magnetic pull along the tube against μN of the distended lumen (no rotation)."""
    p = WorldParams().replace(mu_variation=0.0)
    n_expect = p.distension_load_N(0.0065) + p.capsule_mass_kg * p.gravity_m_s2
    for scale, moves in ((0.5, False), (0.95, False), (1.1, True), (3.0, True)):
        w = SimWorld("straight", params=p, sensors=False)
        pc = w.capsule_pose()[0]
        # actuator ahead on the tube's axis, moment ⟂ axis: F = 3μ0 m_a m_c / (4π d⁴) along x
        f_target = scale * p.mu * n_expect
        d = (3e-7 * p.actuator_moment_Am2 * p.capsule_moment_Am2 / f_target) ** 0.25
        w.arm.reset_pose(pc + [d, 0.0, 0.0], [1.0, 0.0, 0.0], check=False)
        w.place_capsule(w.s, roll_rad=None)  # the ring aligned with the field
        s0 = w.s
        w.step(0.001)
        tr = w.truth()
        assert tr["magnetic_force_axial_N"] == pytest.approx(f_target, rel=0.02)
        assert tr["normal_force_N"] == pytest.approx(n_expect, rel=1e-6)
        for _ in range(20):
            w.step(0.01)
        assert (w.s > s0 + 1e-9) == moves
        if not moves:
            assert w.s == s0


def test_magnetic_force_and_torque_match_core_magnetics():
    w = SimWorld("colon155", sensors=False)
    _run(w, "RRMA", 0.37)
    src = w.sources()
    tr = w.truth()
    f = magnetics.dipole_force(src.actuator_position, src.actuator_moment,
                               src.capsule_position, src.capsule_moment)
    np.testing.assert_allclose(tr["magnetic_force_N"], f, rtol=1e-9, atol=1e-12)
    b = magnetics.dipole_field(src.capsule_position, src.actuator_position, src.actuator_moment)
    tau = magnetics.dipole_torque(src.capsule_moment, b)
    assert tr["magnetic_torque_axial_N_m"] == pytest.approx(float(tau @ src.capsule_axis),
                                                            rel=1e-9, abs=1e-15)
    # the fast moment equals eq. (2) from core.actuation
    np.testing.assert_allclose(src.actuator_moment, w.actuator_moment_vector(), rtol=1e-12)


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
    slow = SimWorld("straight", sensors=False)
    _run(slow, "CRMA", 1.0, speed_dps=360.0)
    phi0, t0 = slow.phi, slow.t
    _run(slow, "CRMA", 2.0, speed_dps=360.0)
    rate_slow = math.degrees((slow.phi - phi0) / (slow.t - t0))
    assert rate_slow == pytest.approx(360.0, rel=0.01)
    assert slow.synchronous and slow.pole_slips == 0

    fast = SimWorld("straight", sensors=False)
    _run(fast, "CRMA", 1.0, speed_dps=1500.0)
    phi0, t0 = fast.phi, fast.t
    _run(fast, "CRMA", 2.0, speed_dps=1500.0)
    rate_fast = math.degrees((fast.phi - phi0) / (fast.t - t0))
    assert rate_fast < 0.5 * 1500.0  # the capsule cannot follow
    assert not fast.synchronous and fast.pole_slips > 5
    # the capacity it lost to: peak magnetic torque below friction + viscous drag at 1500°/s
    p = fast.params
    tq_needed = p.mu * p.distension_load_N(0.0065) * p.capsule_radius_m
    tq_needed += p.roll_viscous_N_m_s * math.radians(1500.0)
    src = fast.sources()
    b = magnetics.dipole_field(src.capsule_position, src.actuator_position, src.actuator_moment)
    b_perp = b - (b @ src.capsule_axis) * src.capsule_axis
    assert p.capsule_moment_Am2 * 2.0 * np.linalg.norm(b_perp) < 2 * tq_needed


def test_rotation_relieves_axial_friction():
    """With the capsule rolling the axial friction is μN·v/|slip| ≪ μN (isotropic Coulomb)."""
    w = SimWorld("straight", sensors=False)
    _run(w, "CRMA", 2.0)
    tr = w.truth()
    fmax = w._mu_grid[0] * tr["normal_force_N"]
    assert abs(tr["friction_axial_N"]) < 0.2 * fmax
    assert tr["speed_m_s"] > 0  # it advances
    dma = SimWorld("straight", sensors=False)
    _run(dma, "DMA", 2.0)
    assert dma.s == pytest.approx(0.0175, abs=1e-12)  # 6 mN cannot beat μN ≈ 0.1 N


def test_friction_dissipates():
    w = SimWorld("colon155", sensors=False)
    loop = OpenLoop(w, ScheduleParams(mode=Mode.CRMA))
    for _ in range(150):
        loop.tick()
        tr = w.truth()
        assert tr["friction_axial_N"] * tr["speed_m_s"] >= -1e-15
        slip = tr["roll_rate_rad_s"] - tr["twist_rate_rad_s"]
        assert tr["friction_torque_N_m"] * slip >= -1e-15
        assert tr["friction_N"] <= w.params.mu * (1 + 3 * w.params.mu_variation) * tr[
            "normal_force_N"] + 1e-12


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
        torque = w.truth()["friction_torque_N_m"]
        expect = twist_step(*before, torque, 0.01, c.k1, c.k2, c.c0, c.c2, c.c3)
        assert (w.psi, w.psidot, w.psi_k, w.psi_f) == pytest.approx(expect, rel=1e-12, abs=1e-18)
        tw = TissueTwist(c)
        tw.psi, tw.psi_k, tw.psi_f = before
        assert tw.advance(torque, 0.01) == pytest.approx(w.psi, rel=1e-12, abs=1e-18)
    assert abs(w.psi) > 0.01  # CRMA has twisted the wall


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
    assert not rrma.truth()["twist_limit_exceeded"]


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
    _run(a, "CRMA", 3.0)
    _run(b, "CRMA", 3.0)
    assert a.psi == pytest.approx(b.psi, rel=0.03)
    assert a.s - 0.0175 == pytest.approx(b.s - 0.0175, rel=0.05)


def test_finishes_at_the_end_of_the_tube():
    p = WorldParams().replace(colon_inner_diameter_m=0.02, **WEAK)
    w = SimWorld(Tube(_inclined_tube(-0.3).control_points, 0.01), params=p, sensors=False)
    for _ in range(300):
        w.step(0.01)
    tr = w.truth()
    assert tr["finished"] and tr["progress"] == pytest.approx(1.0)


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
    """Quasi-static balance along the tube: F_axial = F_env(v) + μN·v/√(v² + (R·ω_rel)²)."""
    p = WorldParams().replace(mu_variation=0.0)
    w = SimWorld("straight", params=p, sensors=False)
    _run(w, "CRMA", 3.0)
    tr = w.truth()
    v = tr["speed_m_s"]
    w_rel = tr["roll_rate_rad_s"] - tr["twist_rate_rad_s"]
    r = p.capsule_radius_m
    coulomb = p.mu * tr["normal_force_N"] * v / math.hypot(v, r * w_rel)
    resist = p.env_resistance_N(v, 0.0065) + coulomb
    assert v > 0
    assert tr["magnetic_force_axial_N"] == pytest.approx(resist, rel=0.03)
    assert tr["friction_axial_N"] == pytest.approx(coulomb, rel=0.03)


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
