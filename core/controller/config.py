"""Controller settings (SI) and the operator parameters' checks."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from core import actuation, magnetics
from core.control_types import OPERATOR_LIMITS, OperatorParams
from core.schedules import Mode

#: N, the force limit the operator may set (20 mN: below the operating point's force
#: nothing propels; 1 N: far beyond anything the magnet makes at the allowed d)
FORCE_LIMIT_RANGE_N = (0.02, 1.0)
#: what the net-roll (twist) alarm may do (core.controller.alarms)
NET_ROLL_ACTIONS = ("warn", "pause", "unwind")


@dataclass(frozen=True)
class ControllerConfig:
    """Loop, safety and acquisition settings (SI). Values marked *estimate* are choices."""

    period: float = 0.01  # s, one tick per 100 Hz frame (paper Sec. IV-A)
    # heading ω̂_dc
    heading_tau: float = 0.5  # s, low-pass time constant (*estimate*)
    heading_max_rate: float = math.radians(20.0)  # rad/s (*estimate*)
    #: m, the tightest bend the heading must follow at speed: its rate limit is at least
    #: speed / this and its low-pass at most ``heading_tau_length`` / speed, so that a
    #: capsule running fast through a bend does not leave the heading behind (*estimate*:
    #: the long intestine's bends ≥ 35 mm radius, hardware.sim.tubes; range 20–100 mm)
    heading_min_bend_radius: float = 0.03
    #: m of travel, the heading's and the explored path's low-pass at speed (*estimate*:
    #: 3 mm = heading_tau × 6 mm/s, the paper's creeping speed ×2; range 1–10 mm)
    heading_tau_length: float = 0.003
    heading_max_axis_std: float = math.radians(20.0)  # rad; axis estimates less sure: unused
    initial_heading: tuple[float, float, float] = (1.0, 0.0, 0.0)  # bed's long axis (+x)
    # the heading against the explored path (observables.Heading, PathMemory): its
    # elevation fused with the path's slope, axis estimates far from the path refused
    path_step: float = 0.002  # m, spacing of the explored path's points
    path_tau: float = 0.5  # s, low-pass of the track for the path (*estimate*)
    path_memory: float = 0.08  # m of explored path kept (the newest)
    #: m, the chord of explored path the slope and direction come from (issue 24: the
    #: last 20–30 mm); shorter than ``heading_path_min`` explored: not yet used
    heading_path_window: float = 0.025
    heading_path_min: float = 0.015  # m
    #: rad, the axis's elevation 1-σ is at least this (*estimate*: the moment's sweep
    #: plane was measured tilted 4.4–4.8° in elevation with a reported 1-σ of 0.5–0.6°)
    heading_axis_elevation_floor: float = math.radians(3.0)
    #: rad, the lumen's change of slope over the chord (*estimate*; range 0.5–3°)
    heading_path_slope_std: float = math.radians(1.0)
    #: rad, 1-σ of the initial heading's elevation until the path is known (*estimate*:
    #: the bowel lies on the bed; range 2–10°)
    heading_initial_elevation_std: float = math.radians(3.0)
    #: rad, the axis's azimuth 1-σ as a guide to the lumen's direction is at least this
    #: (*estimate*: the capsule's yaw against the tube in a loose lumen, 5–9° on average
    #: and up to 25–35° in `rrma-bench propulsion`'s yaw column; range 3–20°)
    heading_axis_azimuth_floor: float = math.radians(8.0)
    #: rad, the explored path's azimuth 1-σ: its chord's lag on a bend (*estimate*: a 25 mm
    #: chord on a 90 mm bend radius ≈ 8°; range 2–25°)
    heading_path_azimuth_std: float = math.radians(8.0)
    #: rad, an axis estimate further than this from the explored path's direction is
    #: refused (*estimate*: a 25 mm chord on a 30 mm bend radius lags the axis by ≈ 24°)
    heading_max_path_angle: float = math.radians(60.0)
    #: s of refused axis estimates in a row (the capsule seen turned across its path)
    #: before propulsion pauses with "tumble" (*estimate*)
    tumble_pause_s: float = 2.0
    position_tau: float = 0.1  # s, low-pass of the estimate used for the arm target
    # localization loss
    lost_hold_ticks: int = 5  # ticks not ok → hold arm and motor
    lost_stop_ticks: int = 100  # ticks not ok → FAULT
    watchdog_timeout: float = 0.05  # s without a fresh frame → FAULT (5 frames)
    # limits
    min_height: float = 0.08  # m, magnet centre above the bed (z = 0) (*estimate*)
    max_distance: float = 0.25  # m, magnet–capsule distance limit (*estimate*)
    min_distance: float = 0.06  # m, smallest allowed d (sphere radius + capsule + tissue)
    #: m, the distance fault sits this far above the largest d, so that d at the top of
    #: its range never faults on the arm's tracking lag and the localization noise
    #: (*estimate*: a few mm of each; range 0.01–0.05 m)
    distance_fault_margin: float = 0.03
    arm_max_speed: float = 0.05  # m/s, magnet centre (*estimate*, UR5 allows ~1 m/s)
    arm_max_accel: float = 0.25  # m/s² (*estimate*)
    arm_max_rot_speed: float = math.radians(45.0)  # rad/s, turn rate of ω̂_a
    motor_max_speed: float = math.radians(1500.0)  # rad/s (MotorModel estimate)
    motor_speed_margin: float = 1.5  # position commands allow this × the schedule speed
    motor_accel: float = math.radians(3600.0)  # rad/s², schedule limit (schedules.py)
    #: ticks between motor status (error flag) reads: 50 ms, so a drive fault (e.g.
    #: over-temperature) latches within 100 ms (one CAN exchange more every 5 ticks)
    motor_status_every: int = 5
    motor_resync_ticks: int = 100  # ticks between multi-turn angle reads while propelling
    motor_encoder_counts: int = 16384  # single-turn encoder counts (RMD-L-90: 14 bit)
    failed_device_retry_ticks: int = 50  # latched after a motor error: retry reads this often
    forces_every: int = 5  # ticks between model-force updates in the snapshot (display)
    # progress
    progress_step: float = 0.002  # m, displacement quantum of the travelled distance
    progress_tau: float = 0.5  # s, low-pass of the estimate for progress
    speed_window: float = 2.0  # s
    stuck_time: float = 30.0  # s without min_progress → PAUSED ("stuck")
    min_progress: float = 0.005  # m
    net_roll_alarm: float = 3.0  # turns; |net roll| above → the alarm (*estimate*)
    #: what the alarm does: "warn", "pause" or "unwind" (core.controller.alarms)
    net_roll_action: str = "warn"
    net_roll_unwind_to: float = 0.5  # turns; "unwind" turns back until |net roll| ≤ this
    #: N, the model force on the capsule (its peak over an actuator turn) that mode Auto
    #: never raises past and the console alarms beyond (*estimate*: ≈ 2× the paper's
    #: operating point's 72 mN at d 150 mm, α 10°; d 100 mm makes 290–330 mN); the operator
    #: sets it (an AUTOPILOT command's ``force_limit``), within FORCE_LIMIT_RANGE_N
    force_limit: float = 0.15
    # acquisition
    acquire_ok_ticks: int = 10  # consecutive ok estimates to accept the capsule
    acquire_timeout: float = 20.0  # s to find the capsule → FAULT
    approach_height: float = 0.30  # m, safe travel height of the magnet above the bed
    approach_speed: float = 0.05  # m/s during the approach
    pose_tolerance: float = 0.003  # m, "at the operating pose"
    axis_tolerance: float = math.radians(3.0)  # rad
    # the acquisition's calibration manoeuvre (at the safe height above the operating pose,
    # before the descent): the
    # motor sweeps θ_ax through ±calibration_theta_ar and back, the arm turns ω̂_a by
    # calibration_turn about the vertical, the motor sweeps again, the arm turns back. The
    # actuator's field then sweeps two non-parallel planes at every sensor, so the
    # localizer's self-calibration learns each sensor's full 3 × 3 gain (misalignment
    # too); the capsule rolls back and forth with it (no net twist) and shows its axis.
    #: off by default for now: on the low-friction phantom the turned sweep dragged the
    #: capsule 51 mm and the localization was lost (examples/03 at seed 0); enable it per
    #: bench (ControllerConfig(calibration_manoeuvre=True)) where the capsule is held
    calibration_manoeuvre: bool = False
    calibration_sweep_s: float = 0.8  # s per sweep: a ±45° cycle at 360°/s and the reversal
    #                                     ramps (*estimate*)
    #: rad, half-range of a sweep: ±45° keeps the tissue's twist below RRMA's own (*estimate*)
    calibration_theta_ar: float = math.radians(45.0)
    calibration_speed: float = math.radians(360.0)  # rad/s, the paper's actuator speed
    calibration_turn: float = math.radians(60.0)  # rad: the planes' angle (*estimate*)
    # magnets (moment magnitudes, A·m²)
    m_actuator: float = magnetics.ACTUATOR_N42_SPHERE_50MM.moment
    m_capsule: float = magnetics.CAPSULE_N38SH_RING.moment

    def validated(self) -> ControllerConfig:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if f.name == "initial_heading":
                actuation.unit(v, "initial_heading")
                continue
            if f.name == "net_roll_action":
                if v not in NET_ROLL_ACTIONS:
                    raise ValueError(f"ControllerConfig.net_roll_action must be one of "
                                     f"{', '.join(NET_ROLL_ACTIONS)}, got {v!r}")
                continue
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"ControllerConfig.{f.name} must be > 0, got {v!r}")
        if self.lost_stop_ticks < self.lost_hold_ticks:
            raise ValueError(
                f"lost_stop_ticks ({self.lost_stop_ticks}) must be >= lost_hold_ticks "
                f"({self.lost_hold_ticks})"
            )
        if self.min_distance >= self.max_distance:
            raise ValueError(
                f"min_distance {self.min_distance} m must be < max_distance {self.max_distance} m"
            )
        return self


_PARAM_NAMES = tuple(f.name for f in fields(OperatorParams))


def validate_params(p: OperatorParams, config: ControllerConfig = ControllerConfig()):
    """Check operator parameters against the one table of operator limits
    (``core.control_types.OPERATOR_LIMITS``) and this controller's own limits (d within
    [min_distance, max_distance], speed ≤ motor_max_speed); ValueError names the
    parameter, the value and the allowed range (in the GUI's units)."""
    mode = Mode.parse(p.mode)
    for lim in OPERATOR_LIMITS:
        v = getattr(p, lim.field)
        lo, hi = lim.lo_si, lim.hi_si
        if lim.field == "d":
            lo, hi = max(lo, config.min_distance), min(hi, config.max_distance)
        elif lim.field == "speed":
            hi = min(hi, config.motor_max_speed)
        unit = lim.label[lim.label.rfind("(") + 1:-1]
        tol = 1e-9 * max(abs(lo), abs(hi))  # rounding of the GUI ↔ SI conversion
        ok = (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
              and lo - tol <= v <= hi + tol)
        if not ok:
            shown = v / lim.si_per_unit if isinstance(v, int | float) else v
            raise ValueError(
                f"{lim.field} must be in [{lo / lim.si_per_unit:.4g}, "
                f"{hi / lim.si_per_unit:.4g}] {unit}, got {shown!r} {unit}")
    return replace(p, mode=mode)


def apply_changes(p: OperatorParams, changes: dict, config: ControllerConfig):
    """``p`` with ``changes`` (OperatorParams fields, SI) applied and checked."""
    unknown = sorted(set(changes) - set(_PARAM_NAMES))
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; allowed: {', '.join(_PARAM_NAMES)}")
    vals: dict[str, Any] = {k: (v if k == "mode" else float(v)) for k, v in changes.items()}
    return validate_params(replace(p, **vals), config)
