"""One closed-loop trial on the simulated world: the engine of ``rrma-bench propulsion``,
``sweep``, ``study`` and ``autopilot`` (library code; the reports are in ``bench/``).

Each trial: a seeded :class:`hardware.sim.world.SimWorld` (tube, tissue, sensor
noise) → its simulated array → our :class:`core.localization.Localizer` (never
the simulator's truth) → :class:`core.controller.Controller` → the simulated
arm and the motor *through the CAN protocol* (:class:`hardware.rmd.RmdMotor`
against :class:`hardware.sim.rmd.SimRmdMotor` on a private python-can virtual
channel), in simulated time (:class:`core.runner.FastRunner`), built by
:func:`hardware.system.build_system` (:func:`trial_system`).

A trial ends when the capsule's TRUE position reaches the tube's end (success),
at the time limit, when the controller reports the capsule stuck (it pauses),
or on a fault (:class:`TrialMonitor`, which scores it against the simulated truth).
Mean speed of a trial = true path length travelled from the start of propulsion / time
from the start of propulsion (m/s, reported in mm/s).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import numpy as np

from core.control_types import Command, CommandKind, ControllerState, OperatorParams
from core.controller.controller import TUMBLE
from hardware.config import SimConfig, SystemConfig
from hardware.sim.params import WorldParams
from hardware.sim.world import SimWorld
from hardware.system import build_system

#: s of propulsion before contract 19's heading error counts (the operator's heading at
#: Start is replaced by the observed axis within them)
HEADING_SETTLE_S = 5.0


def default_time_limit(length_m: float) -> float:
    """3 × the tube length at 1 mm/s, bounded to [60, 3600] s."""
    return float(min(3600.0, max(60.0, 3.0 * length_m / 1e-3)))


def _angle_deg(a, b) -> float:
    """Angle (°) between two directions, signed ones: a heading pointing backwards is 180°."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c = float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _elevation_deg(v) -> float:
    """Elevation (°) of the direction ``v`` above the bed's plane."""
    v = np.asarray(v, float)
    return math.degrees(math.asin(max(-1.0, min(1.0, float(v[2]) / float(np.linalg.norm(v))))))


def operator_heading(tangent) -> tuple[float, float, float]:
    """The operator's coarse "go this way" for a run: the tube's entry direction rounded to
    the nearest of ±x, ±y of the bed (the true direction is not known in real life)."""
    t = np.asarray(tangent, float)
    k = int(np.argmax(np.abs(t[:2])))
    h = [0.0, 0.0, 0.0]
    h[k] = 1.0 if t[k] >= 0 else -1.0
    return (h[0], h[1], h[2])


def trial_system(spec: dict, recording: str | None = None):
    """The system of one run (hardware.system.build_system on a seeded simulated world,
    fast runner, the motor over the inline CAN link unless ``spec["can"]`` says)."""

    seed = int(spec["seed"])
    world = SimWorld(tube=spec["tube"], seed=seed,
                     params=dataclasses.replace(WorldParams(), **(spec.get("world") or {})))
    heading = operator_heading(world.truth().capsule_axis_dir)
    config = SystemConfig(sim=SimConfig(tube=spec["tube"], seed=seed,
                                        motor_link=spec.get("can", "inline")))
    meta = {"tool": "rrma-bench propulsion", "tube": spec["tube"], "seed": str(seed),
            "mode": spec["params"]["mode"], "spec": json.dumps(spec)}
    return build_system(
        config, runner="fast", world=world,
        controller={"stuck_time": float(spec.get("stuck_time", 30.0)),
                    "initial_heading": heading, **(spec.get("controller") or {})},
        params=OperatorParams(**spec["params"]), record=recording, record_metadata=meta,
    )


class TrialMonitor:
    """Scores a run against the simulated truth, tick by tick (see the module doc)."""

    def __init__(self, world):
        self.world = world
        truth0 = world.truth()
        self.t_start = world.t
        self.s0 = float(truth0.s_m)
        self.roll0 = float(truth0.roll_rad)
        self.t_prop: float | None = None
        self.s_prop = self.s0
        self.loc_err: list[float] = []
        self.head_err: list[float] = []  # °, the heading in use against the capsule's axis
        #: °, the heading in use against the tube's forward tangent at the capsule, after
        #: the first HEADING_SETTLE_S of propulsion (contract 19's max_heading_error_deg)
        self.head_tangent_err: list[float] = []
        self.elev_err: list[float] = []  # °, the heading's elevation − the true axis's
        #: ° of the localizer's sweep-plane normals from the true axis, and how many of them
        #: lay within their reported 1-σ
        self.axis_err: list[float] = []
        self.axis_cover = 0
        self.axis_elev_err: list[float] = []  # °, their elevation − the true axis's
        self.peak_twist = 0.0
        self.truth = truth0
        #: during propulsion: Σ and extremes of the lateral offset (m), the yaw (rad) of the
        #: capsule's axis from the local tangent (its heading drift) and the normal load (N)
        self.lat = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # Σy, max|y|, Σχ, max|χ|, ΣN, ticks

    def observe(self, snap) -> str | None:
        """Record one tick; the reason the run ends, or None."""

        world = self.world
        truth = self.truth = world.truth()
        self.peak_twist = max(self.peak_twist, abs(float(truth.twist_rad)))
        est = snap.estimate
        if est is not None and est.ok:
            self.loc_err.append(float(np.linalg.norm(est.position - truth.capsule_position_m)))
            info = est.info or {}
            if est.axis is not None and info.get("axis_source") == "normal":
                err = _angle_deg(est.axis, truth.capsule_axis_dir)
                err = min(err, 180.0 - err)  # (the normal is unsigned)
                self.axis_err.append(err)
                a = np.asarray(est.axis, float)
                ta = np.asarray(truth.capsule_axis_dir, float)
                if float(a @ ta) < 0:
                    a = -a
                self.axis_elev_err.append(_elevation_deg(a) - _elevation_deg(ta))
                self.axis_cover += err <= math.degrees(float(info.get("axis_std_rad", 0.0)))
        if snap.state == ControllerState.PROPELLING:
            if self.t_prop is None:
                self.t_prop, self.s_prop = world.t, float(truth.s_m)
            self.head_err.append(_angle_deg(snap.heading, truth.capsule_axis_dir))
            if world.t - self.t_prop >= HEADING_SETTLE_S:  # contract 19's measure
                self.head_tangent_err.append(
                    _angle_deg(snap.heading, world.tube.tangent(float(truth.s_m))))
            self.elev_err.append(_elevation_deg(snap.heading)
                                 - _elevation_deg(truth.capsule_axis_dir))
            y, chi = float(truth.lateral_offset_m), float(truth.yaw_rad)
            lat = self.lat
            lat[0] += y
            lat[1] = max(lat[1], abs(y))
            lat[2] += chi
            lat[3] = max(lat[3], abs(chi))
            lat[4] += float(truth.normal_force_N)
            lat[5] += 1
        if truth.torn:  # a helical fibre past its failure strain: no number from this run
            return "torn"
        if truth.finished:
            # dragged through by the magnet while the controller was still acquiring: the
            # mode never ran, so the run does not score as the mode's success
            return "reached end" if self.t_prop is not None else "reached end while acquiring"
        if snap.state in (ControllerState.FAULT, ControllerState.ESTOP):
            return f"fault: {snap.reason}"
        if snap.state == ControllerState.PAUSED and snap.reason.startswith("stuck"):
            return "stuck"
        if snap.state == ControllerState.PAUSED and snap.reason.startswith(TUMBLE):
            return "tumble"
        return None

    def summary(self, snap, reason: str, ticks: int, twist_limit_deg: float) -> dict:
        t_end, truth = self.world.t, self.truth
        t0p = self.t_prop if self.t_prop is not None else t_end
        dur = t_end - t0p
        travelled = float(truth.s_m) - (self.s_prop if self.t_prop is not None else self.s0)
        peak = math.degrees(self.peak_twist)
        return {
            "success": reason == "reached end",
            "reason": reason,
            "time_s": float(t_end - self.t_start),
            "propel_time_s": float(dur),
            "acquire_time_s": float(t0p - self.t_start),
            "travelled_mm": float(travelled * 1e3),
            "est_travelled_mm": float(snap.travelled_m * 1e3),
            "mean_speed_mm_s": float(travelled / dur * 1e3) if dur > 0 else 0.0,
            "peak_twist_deg": float(peak),
            "twist_limit_deg": float(twist_limit_deg),
            "twist_limit_exceeded": bool(peak > twist_limit_deg),
            "net_roll_turns": float(snap.net_roll_turns),
            "true_net_roll_turns": float(
                (float(truth.roll_rad) - self.roll0) / (2 * math.pi)),
            "mean_loc_error_mm": float(np.mean(self.loc_err) * 1e3) if self.loc_err else None,
            "loc_ok_fraction": float(len(self.loc_err) / max(1, ticks)),
            "mean_heading_error_deg": float(np.mean(self.head_err)) if self.head_err else None,
            # (signed: a heading reversed against the capsule's forward axis is 180°)
            "max_heading_error_deg": (float(np.max(self.head_tangent_err))
                                      if self.head_tangent_err else None),
            "max_heading_axis_error_deg": float(np.max(self.head_err)) if self.head_err else None,
            "max_abs_heading_elevation_error_deg": (
                float(np.max(np.abs(self.elev_err))) if self.elev_err else None),
            "axis_normal_estimates": len(self.axis_err),
            "median_axis_error_deg": (float(np.median(self.axis_err)) if self.axis_err
                                      else None),
            "max_axis_error_deg": float(np.max(self.axis_err)) if self.axis_err else None,
            "p68_axis_error_deg": (float(np.percentile(self.axis_err, 68.0)) if self.axis_err
                                   else None),
            # the fraction of sweep-plane normals within their reported 1-σ (a 1-σ that
            # covers the error: ≥ 0.68)
            "max_abs_axis_elevation_error_deg": (
                float(np.max(np.abs(self.axis_elev_err))) if self.axis_elev_err else None),
            # over the last quarter of the normals: the tilt the session has grown into
            "late_axis_elevation_error_deg": (
                float(np.median(self.axis_elev_err[-max(1, len(self.axis_elev_err) // 4):]))
                if self.axis_elev_err else None),
            "axis_std_coverage": (self.axis_cover / len(self.axis_err) if self.axis_err
                                  else None),
            **self._lateral_summary(),
            "sim_seconds": float(t_end - self.t_start),
        }

    def _lateral_summary(self) -> dict:
        """Lateral offset (signed mean, to the right looking along the tube; largest |·|),
        heading drift (the capsule axis' yaw from the tangent: signed mean, largest |·|) and
        mean normal load over the propulsion ticks (None before propulsion)."""
        sy, my, sc, mc, sn, n = self.lat
        if n == 0:
            return dict.fromkeys(("mean_lateral_offset_mm", "max_abs_lateral_offset_mm",
                                  "mean_yaw_deg", "max_abs_yaw_deg", "mean_normal_load_N"))
        return {"mean_lateral_offset_mm": 1e3 * sy / n, "max_abs_lateral_offset_mm": 1e3 * my,
                "mean_yaw_deg": math.degrees(sc / n), "max_abs_yaw_deg": math.degrees(mc),
                "mean_normal_load_N": sn / n}


def run_trial(spec: dict) -> dict:
    """One closed-loop run; ``spec``: mode, seed, tube, params (OperatorParams fields, SI),
    world (WorldParams overrides), controller (ControllerConfig overrides, optional),
    time_limit (s or None), stuck_time (s), record (folder or None), can. Returns the
    run's dict (see module doc)."""

    wall0, cpu0 = time.perf_counter(), time.process_time()
    recording = None
    if spec.get("record"):
        recording = os.path.join(spec["record"],
                                 f"{spec['params']['mode'].lower()}_seed{spec['seed']}.mcap")
    with trial_system(spec, recording) as system:
        world, ctl = system.world, system.controller
        time_limit = spec.get("time_limit") or default_time_limit(world.tube.length)
        monitor = TrialMonitor(world)
        ctl.submit(Command(CommandKind.START, client="rrma-bench"))
        while True:
            snap = system.runner.step()
            reason = monitor.observe(snap)
            if reason is None and world.t - monitor.t_start >= time_limit:
                reason = "timeout"
            if reason is not None:
                break
        run = {"seed": int(spec["seed"]), "mode": str(ctl.params.mode),
               **monitor.summary(snap, reason, system.runner.ticks,
                                 world.params.twist_limit_deg)}
        run["wall_seconds"] = float(time.perf_counter() - wall0)
        run["cpu_seconds"] = float(time.process_time() - cpu0)
        run["realtime_factor"] = run["sim_seconds"] / run["wall_seconds"]
        run["realtime_factor_cpu"] = run["sim_seconds"] / max(run["cpu_seconds"], 1e-9)
        if system.recorder is not None:
            system.recorder.write_event("run_end", run, t=world.t)
    return run
