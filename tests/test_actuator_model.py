"""The actuator's model estimated in the session (issue 24): its moment scale and its
centre's offset, jointly with the sensors' gains (core.localization.selfcal). The
Gauss–Newton gradient against a finite difference of the profile cost it descends; the
estimate against the simulated truth of a session whose actuator is 1.5 % stronger and
1.8 mm off where its pose says, through ``rrma-localize``'s contract-19 keys; persistence;
nothing learnt (null in the output) when the field does not turn."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from core.actuation import actuator_pose
from core.cli.localize import localize, validate_input
from core.layout import grid_positions
from core.localization import Localizer
from core.localization.model import tangent_basis
from core.localization.selfcal import (
    SelfCalibration,
    actuator_profile_cost,
    actuator_system,
)
from core.types import MagFrame
from hardware.sim.array import ArrayErrors
from hardware.sim.recording_npz import RunSpec, simulate_run

KEYS = ("sensor_positions", "readings", "timestamps", "background", "actuator_positions",
        "actuator_moments", "capsule_moment", "valid")
SCALE_ERR = 0.015
CENTRE_ERR = (0.0015, 0.0, -0.001)  # m, in the actuator's frame (axis, tangents)


def _spec(seed: int, **kw) -> RunSpec:
    base = dict(mode="rrma", duration_s=8.0, seed=seed, start=(-0.04, -0.02, 0.11),
                errors=ArrayErrors(noise_T=0.6e-6), actuator_moment_error=SCALE_ERR,
                actuator_center_error_m=CENTRE_ERR)
    base.update(kw)
    return RunSpec(**base)


def _true_offset(spec: RunSpec) -> np.ndarray:
    """The world offset of the simulated actuator's centre (recording_npz's frame: the
    rotation axis and its tangent basis; constant on a straight run)."""
    w = np.array([math.cos(spec.heading_rad), math.sin(spec.heading_rad), 0.0])
    pose = actuator_pose(np.array(spec.start), w, spec.d_m, spec.alpha_rad, spec.beta_rad)
    ax = np.asarray(pose.axis, float) / np.linalg.norm(pose.axis)
    return np.column_stack([ax, tangent_basis(ax)]) @ np.asarray(spec.actuator_center_error_m)


def _localize(spec: RunSpec):
    run = simulate_run(spec)
    return run, localize(validate_input({k: run[k] for k in KEYS}), progress=False)


@pytest.mark.parametrize("seed", [3, 4])
def test_the_session_learns_the_actuators_moment_and_centre(seed):
    """8 s of RRMA at 11 cm over uncalibrated sensors (1 % gains, 0.5° misalignment): the
    scale within 0.5 % of the truth (and 4 of its reported 1-σ), the centre within 1 mm
    per axis (measured 0.1–0.8 mm; its reported 1-σ of 0.1–0.15 mm is overconfident: the
    capsule's field in the settled frames is taken as known); the capsule closer to the
    truth than with the actuator taken as given (median after 5 s, ≥ 10 % less: measured
    0.76 vs 1.00, 1.65 vs 1.90 mm)."""
    spec = _spec(seed, climb_rad=0.0, turn_rate_rad_s=0.0)
    run, out = _localize(spec)
    assert out["actuator_moment_scale"] == pytest.approx(1.0 + SCALE_ERR, abs=0.005)
    off = np.array(out["actuator_offset_m"])
    truth = _true_offset(spec)
    assert np.all(np.abs(off - truth) < 1e-3), (off, truth)  # (1.8 mm off before)
    assert abs(out["actuator_moment_scale"] - 1 - SCALE_ERR) < 4 * out["actuator_moment_scale_std"]
    assert np.all(np.array(out["actuator_offset_std_m"]) > 0)
    # the capsule: closer to the truth than with the actuator taken as given
    late = run["timestamps"] >= 5.0
    known = Localizer(run["sensor_positions"], background=run["background"],
                      capsule_moment=float(run["capsule_moment"]), estimate_actuator=False)
    err, err_given = [], []
    for k in range(len(run["timestamps"])):
        f = MagFrame(k, float(run["timestamps"][k]), run["readings"][k], run["valid"][k])
        e = known.update(f, run["actuator_positions"][k], run["actuator_moments"][k])
        err_given.append(np.linalg.norm(e.position - run["true_positions"][k]))
        err.append(np.linalg.norm(np.array(out["frames"][k]["position"], float)
                                  - run["true_positions"][k]))
    assert known.actuator_model() is None
    assert np.nanmedian(np.array(err)[late]) < 0.9 * np.nanmedian(np.array(err_given)[late])


def test_the_gradient_is_the_profile_costs_and_the_step_descends_it():
    """On a session's settled regression: −∂F/∂a by central differences of the profile
    cost F (every G at its optimum) equals actuator_system's gradient; its Gauss–Newton
    step lowers F; the Hessian is symmetric positive definite."""
    run = simulate_run(_spec(3, duration_s=4.0))
    loc = Localizer(run["sensor_positions"], background=run["background"],
                    capsule_moment=float(run["capsule_moment"]))
    for k in range(len(run["timestamps"])):
        loc.update(MagFrame(k, float(run["timestamps"][k]), run["readings"][k],
                            run["valid"][k]), run["actuator_positions"][k],
                   run["actuator_moments"][k])
    sc = loc.self_calibration
    assert sc.settled_frames > 10
    args = (sc._Q, sc._Y, sc._r0, sc._lam0)
    prior = (sc._a0, sc._alam0)
    a = sc._a + np.array([-0.004, 3e-4, -2e-4, 2e-4])  # off its optimum
    grad, h, _ = actuator_system(*args, a, *prior)
    steps = np.array([1e-5, 1e-7, 1e-7, 1e-7])
    num = np.empty(4)
    for i in range(4):
        e = np.zeros(4)
        e[i] = steps[i]
        num[i] = -(actuator_profile_cost(*args, a + e, *prior)
                   - actuator_profile_cost(*args, a - e, *prior)) / (2 * steps[i])
    np.testing.assert_allclose(grad, num, rtol=2e-3, atol=1e-3 * np.max(np.abs(num)))
    np.testing.assert_allclose(h, h.T, rtol=1e-12)
    assert np.linalg.eigvalsh(h)[0] > 0
    f0 = actuator_profile_cost(*args, a, *prior)
    assert actuator_profile_cost(*args, a + np.linalg.solve(h, grad), *prior) < f0


def test_the_actuator_model_persists_as_the_next_sessions_prior(tmp_path):
    s = grid_positions()
    sc = SelfCalibration(s, estimate_actuator=True)
    sc._a = np.array([1.012, 1e-3, -5e-4, 2e-4])
    sc._a_cov = np.diag([1e-3, 1e-4, 1e-4, 1e-4]) ** 2
    path = tmp_path / "rig.selfcal.npz"
    sc.save(path)
    again = SelfCalibration.load(path, s, estimate_actuator=True)
    assert again.actuator_scale == pytest.approx(1.012)
    np.testing.assert_allclose(again.actuator_offset, [1e-3, -5e-4, 2e-4])
    s_std, off_std = again.actuator_std  # widened for a remount: ≥ ACTUATOR_REUSE_STD
    assert s_std > 2e-3 and np.all(off_std > 1e-3)
    ignored = SelfCalibration.load(path, s)  # without estimating it, the given one is used
    assert ignored.actuator_scale == 1.0
    # a format-2 file (no actuator model) still loads, the actuator at its default prior
    with np.load(path) as z:
        old = {k: z[k] for k in ("sensor_positions", "rows", "precision", "prior_gain_sigma",
                                 "offset_sigma_T", "frames")}
    np.savez(tmp_path / "v2.npz", version=2, **old)
    v2 = SelfCalibration.load(tmp_path / "v2.npz", s, estimate_actuator=True)
    assert v2.actuator_scale == 1.0 and np.all(v2.actuator_offset == 0.0)


def test_estimating_the_actuator_needs_its_basis():
    s = grid_positions()
    sc = SelfCalibration(s, estimate_actuator=True, every=1)
    y = np.zeros((len(s), 3))
    with pytest.raises(ValueError, match="act_basis"):
        sc.add_frame(0.0, y, y, np.full(len(s), 1e-6), np.array([0, 0, 0.1]),
                     np.array([1.0, 0, 0]))
    with pytest.raises(ValueError, match="actuator_prior"):
        SelfCalibration(s, estimate_actuator=True, actuator_prior=(np.ones(3), np.eye(4)))


def test_nothing_is_learnt_without_a_turning_field():
    """DMA: the actuator's field never turns, no frame settles, so ``rrma-localize`` says
    null (not the prior as if it were an estimate); without actuator poses, null too."""
    _, out = _localize(_spec(3, mode="dma", duration_s=3.0))
    assert out["actuator_moment_scale"] is None and out["actuator_offset_m"] is None
    run = simulate_run(_spec(3, duration_s=2.0))
    d = validate_input({k: run[k] for k in KEYS if not k.startswith("actuator")})
    out = localize(d, progress=False)
    assert out["actuator_moment_scale"] is None


def test_a_simulated_actuator_can_differ_from_its_configuration():
    """WorldParams' actuator errors: the world's field and forces come from the true magnet
    (moment × (1 + e), centre off by the mounting error in the magnet frame), while the
    system is told the configured moment and the arm's pose."""
    import dataclasses

    from core.actuation import magnet_frame
    from hardware.sim.params import WorldParams
    from hardware.sim.world import SimWorld
    from hardware.system import magnet_moments

    err = (0.0015, -0.001, 0.0005)
    wp = dataclasses.replace(WorldParams(), actuator_moment_error=0.015,
                             actuator_mount_error_x_m=err[0], actuator_mount_error_y_m=err[1],
                             actuator_mount_error_z_m=err[2])
    w = SimWorld(tube="colon155", seed=0, params=wp)
    nominal = SimWorld(tube="colon155", seed=0)
    src = w.sources()
    expect = w.arm.position + magnet_frame(w.arm.axis, w.arm.roll) @ np.array(err)
    np.testing.assert_allclose(src.actuator_position, expect, atol=1e-12)
    assert np.linalg.norm(src.actuator_moment) == pytest.approx(
        1.015 * np.linalg.norm(nominal.sources().actuator_moment), rel=1e-12)
    assert magnet_moments(w)[1] == magnet_moments(nominal)[1] == wp.actuator_moment_Am2
    with pytest.raises(ValueError, match="actuator_moment_error"):
        SimWorld(tube="colon155", seed=0,
                 params=dataclasses.replace(WorldParams(), actuator_moment_error=-1.0))


def test_the_calibration_sweep_measures_the_actuator(capsys, tmp_path):
    """``rrma-hw array calibrate`` on a simulated rig whose magnet is 1.5 % stronger and
    sits (1.5, −1.0, 0.5) mm off its configured mounting: the actuator step reports both
    (to 0.1 % and 0.1 mm) and leaves them as the sessions' prior next to the config."""
    from hardware.cli import main

    cfg = tmp_path / "rig.toml"
    cfg.write_text("[sim]\nactuator_moment_error = 0.015\n"
                   "actuator_mount_error_mm = [1.5, -1.0, 0.5]\n")
    rc = main(["array", "calibrate", "--config", str(cfg), "--out", str(tmp_path / "cal.npz"),
               "--max-poses", "36", "--frames-per-pose", "2", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    line = next(t for t in out.splitlines() if t.startswith("actuator magnet:"))
    scale = float(line.split("moment ")[1].split(" ")[0])
    assert scale == pytest.approx(1.015, abs=1e-3)
    xyz = [float(re.search(rf"\b{a} ([+-][0-9.]+),? ", line).group(1)) for a in "xyz"]
    np.testing.assert_allclose(xyz, [1.5, -1.0, 0.5], atol=0.1)
    sc = SelfCalibration.load(tmp_path / "rig.selfcal.npz", grid_positions(),
                              estimate_actuator=True)
    assert sc.actuator_scale == pytest.approx(scale, abs=1e-4)
    np.testing.assert_allclose(sc.actuator_offset * 1e3, [1.5, -1.0, 0.5], atol=0.1)


def test_the_exact_field_bench_learns_the_actuator_from_magpylibs_field(tmp_path, capsys):
    """``rrma-bench exact-field``: sessions whose field is magpylib's (not our dipole
    model); the actuator's estimate is closer to its truth than to what the localizer was
    told, in both off cases; a bad flag is one line naming it."""
    import json

    from bench.cli import main

    path = tmp_path / "ef.json"
    assert main(["exact-field", "--seconds", "6", "--heights-cm", "9", "--seeds", "1",
                 "--json", str(path)]) == 0
    d = json.loads(path.read_text())
    assert [c["actuator_moment_error"] for c in d["cases"]] == [0.0, 0.015, -0.02]
    for c in d["cases"]:
        (r,) = c["runs"]
        assert 0 < r["position_error_median_mm"] < 3.0
        truth_s, truth_o = 1.0 + c["actuator_moment_error"], np.array(c["actuator_offset_m"])
        if c["actuator_moment_error"]:
            assert abs(r["actuator_moment_scale"] - truth_s) < 0.5 * abs(truth_s - 1.0)
            assert np.linalg.norm(np.array(r["actuator_offset_m"]) - truth_o) < \
                0.5 * np.linalg.norm(truth_o)
    capsys.readouterr()
    assert main(["exact-field", "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--seconds" in err
