"""``rrma-hw``: hardware bring-up — probe the configured devices, drive the motor, read the array.

    rrma-hw check [--config FILE]                 probe each device: connect, read, safe stop
    rrma-hw motor {status,angle,speed,position,stop,off,direction} [--config FILE]
    rrma-hw array {stream,background,calibrate} [--config FILE]
    rrma-hw arm exercise [--config FILE] [--duration-s S] [--hold-s S] [--radius-mm R]
                         [--json PATH|-]          circle, hold as PAUSED, circle, approach

Without ``--config`` every device is simulated (the RMD driver then talks to the
simulated motor over a python-can virtual bus, so the real protocol is exercised).
rrma-hw keeps the device commands: the driver-side timings are ``rrma-bench drivers``
(``rrma-hw bench`` says so).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from core.cli.args import (
    BadArguments,
    BoundedList,
    OneLineParser,
    bounded,
    output_file,
)
from hardware.base import HardwareError


class UsageError(Exception):
    """A bad command-line value (message names the flag and the allowed range)."""


# --------------------------------------------------------------------------
# ranges of the numeric flags (core.cli.args: checked while parsing)
# --------------------------------------------------------------------------

#: the motor's speed: the configuration's limits.motor_max_speed_dps (≤ 1500 dps, its own
#: range; 720 by default) is checked once the configuration is loaded
MOTOR_DPS = bounded(-1500, 1500, "dps")
MAX_SPEED_DPS = bounded(0, 1500, "dps", lo_open=True)
#: multi-turn target: ±100 turns (50 s at 720 dps)
POSITION_DEG = bounded(-36_000, 36_000, "°")
#: how long a motor command prints (and, for speed, runs)
DURATION_S = bounded(0, 3600, "s")
#: frames to read: 10 min at 100 Hz
FRAMES = bounded(1, 60_000, "frames", integer=True)
#: calibration heights above the sensors: below 0.10 m the sensors under the 50 mm N42
#: sphere saturate (±4.9 mT) and the arm's default limits.min_height_m stops it; above
#: 0.40 m its field (< 0.2 µT) is below the sensor noise
HEIGHTS_M = BoundedList(bounded(0.10, 0.40, "m"), 10)
#: grid spacing: 5 cm (≈ the 6 cm sensor pitch) gives 2772 poses at 3 heights (≈ 1.5 h
#: on a real arm at 2 s a pose); finer adds hours and no information
SPACING_M = bounded(0.05, 0.30, "m")
FRAMES_PER_POSE = bounded(1, 100, "frames", integer=True)
MAX_POSES = bounded(0, 100_000, "poses", integer=True)
#: arm exercise: a circle of 0.5–50 mm streamed for 0.1–600 s, a hold of 0–600 s
EXERCISE_DURATION_S = bounded(0.1, 600, "s")
EXERCISE_HOLD_S = bounded(0, 600, "s")
EXERCISE_RADIUS_MM = bounded(0.5, 50, "mm")


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------


def _load(args):
    from hardware.config import load_config

    return load_config(args.config)


def _wait(devs, seconds: float, tick: float = 0.01) -> None:
    """Let ``seconds`` pass: step the simulated world if there is one, else sleep."""
    world = devs.world
    if world is not None and hasattr(world, "step"):
        for _ in range(max(1, int(round(seconds / tick)))):
            world.step(tick)
    else:
        time.sleep(seconds)


def _fmt_vec_mm(p) -> str:
    return "(" + ", ".join(f"{1e3 * v:.1f}" for v in np.asarray(p, float)) + ") mm"


def _table(rows: list[list[str]], header: list[str]) -> str:
    w = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w[i]) for i, c in enumerate(r)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * x for x in w]), *map(line, rows)])


# --------------------------------------------------------------------------
# check
# --------------------------------------------------------------------------


def _probe(device: str, config, world) -> list[str]:
    """One row: device, backend, connect, read, safe stop, detail."""
    from hardware.opening import open_devices

    backend = getattr(config, device).backend
    row = [device, backend, "-", "-", "-", ""]
    try:
        devs = open_devices(config, devices=[device], world=world)
    except Exception as e:  # noqa: BLE001 - report every failure in the table
        row[2], row[5] = "FAIL", _err(e)
        return row
    row[2] = "ok"
    with devs:
        dev = getattr(devs, device)
        try:
            if device == "arm":
                s = dev.state()
                row[5] = (f"p_actuator={_fmt_vec_mm(s.p_actuator)} axis="
                          f"({', '.join(f'{v:.3f}' for v in s.axis)}) roll="
                          f"{math.degrees(s.roll):.1f} deg status="
                          f"{'ok' if s.status.ok else ','.join(s.status.faults)}")
                if hasattr(dev, "readbacks"):  # the UR5: what the controller is set to
                    rb = dev.readbacks()
                    rc = rb["remote_control"]
                    row[5] += (
                        f" | PolyScope {rb['polyscope']} ({rb['generation']}) TCP offset="
                        f"[{', '.join(f'{v:.4f}' for v in rb['tcp_offset'])}] "
                        f"({'= T_flange_magnet' if rb['tcp_is_magnet'] else 'NOT the magnet'})"
                        f" payload={rb['payload_kg']:.2f} kg speed scaling="
                        f"{100 * rb['speed_scaling']:.0f} % safety={rb['safety_mode']} "
                        f"remote control={'n/a (CB3)' if rc is None else rc}")
                    if not rb["tcp_is_magnet"]:
                        raise HardwareError("the controller's TCP is not T_flange_magnet")
            elif device == "motor":
                st = dev.read_status()
                ang = dev.read_multi_turn_angle()
                row[5] = (f"temperature={st.temperature} C speed={st.speed:.0f} dps "
                          f"angle={ang:.2f} deg encoder={st.encoder} errors="
                          f"{','.join(st.errors) or 'none'}")
                if hasattr(dev, "protocol"):  # the RMD driver: firmware and CAN bus
                    row[5] += (f" protocol={dev.protocol} CAN bus state={dev.bus_state} "
                               f"bitrate {dev.bitrate_check}")
            else:
                f = dev.read_frame(timeout=max(0.5, 5 * dev.period))
                b_med = 1e6 * float(np.median(np.linalg.norm(f.readings, axis=1)))
                row[5] = (f"{len(f.valid)} sensors, {int(f.valid.sum())} valid, seq={f.seq}, "
                          f"median |B|={b_med:.1f} uT")
            row[3] = "ok"
        except Exception as e:  # noqa: BLE001
            row[3], row[5] = "FAIL", _err(e)
        try:
            if device in ("arm", "motor"):
                dev.stop()
            dev.close()
            row[4] = "ok"
        except Exception as e:  # noqa: BLE001
            row[4] = "FAIL"
            row[5] = (row[5] + "; " if row[5] else "") + _err(e)
    return row


def _err(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def cmd_check(args) -> int:
    from hardware.opening import _make_world

    config = _load(args)
    header = ["device", "backend", "connect", "read", "safe stop", "detail"]
    world, world_error = None, None
    if config.needs_world:
        try:
            world = _make_world(config)
        except Exception as e:  # noqa: BLE001 - reported per simulated device
            world_error = e
    rows = []
    for d in ("arm", "motor", "array"):
        if world_error is not None and getattr(config, d).backend == "sim":
            rows.append([d, "sim", "FAIL", "-", "-", f"simulated world: {_err(world_error)}"])
        else:
            rows.append(_probe(d, config, world))
    print(f"rrma-hw check: {config.source or 'all-simulated defaults (no --config)'}")
    print(_table(rows, header))
    return 0 if all(r[2] == r[3] == r[4] == "ok" for r in rows) else 1


# --------------------------------------------------------------------------
# arm
# --------------------------------------------------------------------------


def cmd_arm(args) -> int:
    from core.cli.args import emit_report
    from hardware.exercise import run_exercise

    config = _load(args)
    res = run_exercise(config, duration_s=args.duration_s, hold_s=args.hold_s,
                       radius_m=args.radius_mm * 1e-3)
    res["config"] = str(config.source) if config.source else None
    if not res["ok"]:  # the fault's one stderr line is out already: only the JSON now
        emit_report("", res, args.json)
        return 1
    lines = [f"rrma-hw arm exercise: ok ({config.source or 'all-simulated defaults'})"]
    for ph in res["phases"]:
        extra = ""
        if ph.get("tracking_error_mm_p99") is not None:
            extra = (f"  tracking error p50 {ph['tracking_error_mm_p50']:.3f} mm, p99 "
                     f"{ph['tracking_error_mm_p99']:.3f} mm")
        lines.append(f"  {ph['name']:<13} {ph['seconds']:7.2f} s{extra}")
    emit_report("\n".join(lines), res, args.json)
    return 0


#: ``--json PATH|-`` of the bring-up commands that report a result
JSON_ARG = (["--json"], dict(metavar="PATH|-", default=None, type=output_file(stdout=True),
                             help="write the result as JSON ('-': stdout); its directory "
                             "must exist"))


def _add_arm_parser(sub) -> None:
    """``rrma-hw arm ACTION``."""
    p = sub.add_parser("arm", help="arm bring-up (exercise: circle, hold, circle, approach)",
                       description="Exercise the configured arm as the console drives it.")
    asub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    _action(asub, "exercise", "circle, hold as PAUSED, circle, approach back, stop",
            "Connect the arm as the console does; stream servo targets at the control rate "
            "on a horizontal circle about the magnet pose read at connect; hold as the "
            "controller does when PAUSED; stream the circle again; approach the start pose "
            "(blocking move); stop; disconnect. Exit 0 and JSON ok true when all "
            "succeeded; on a fault one stderr line naming device, phase and fault, exit 1.", [
                (["--duration-s"], dict(type=EXERCISE_DURATION_S, default=2.0, metavar="S",
                                        help=f"each circle's duration, in "
                                        f"{EXERCISE_DURATION_S} (default 2)")),
                (["--hold-s"], dict(type=EXERCISE_HOLD_S, default=5.0, metavar="S",
                                    help=f"the hold, in {EXERCISE_HOLD_S} (default 5)")),
                (["--radius-mm"], dict(type=EXERCISE_RADIUS_MM, default=5.0, metavar="R",
                                       help=f"circle radius, in {EXERCISE_RADIUS_MM} "
                                       "(default 5)")),
                JSON_ARG,
            ])
    p.set_defaults(func=cmd_arm)


# --------------------------------------------------------------------------
# motor
# --------------------------------------------------------------------------


def cmd_motor(args) -> int:
    from hardware.opening import open_devices

    config = _load(args)
    lim = config.limits.motor_max_speed_dps
    why = "limits.motor_max_speed_dps of the configuration"
    if args.action == "speed":
        bounded(-lim, lim, "dps").check("DPS", args.dps, why)
    if args.action == "position":
        bounded(0, lim, "dps", lo_open=True).check("--max-speed", args.max_speed, why)
    if args.action == "direction":
        return _motor_direction(config, args)
    with open_devices(config, devices=["motor"]) as devs:
        m = devs.motor
        if args.action == "status":
            s = m.read_status()
            s1 = m.read_status1() if hasattr(m, "read_status1") else None
            volt = f" voltage={s1.voltage:.1f} V" if s1 is not None else ""
            print(f"temperature={s.temperature} C iq={s.iq} speed={s.speed:.0f} dps "
                  f"encoder={s.encoder}{volt} errors={','.join(s.errors) or 'none'}")
        elif args.action == "angle":
            print(f"angle={m.read_multi_turn_angle():.2f} deg")
        elif args.action == "speed":
            m.run()
            m.set_speed(args.dps)
            _report_for(devs, m, args.duration)
            if args.duration > 0:
                m.stop()
                print("stopped")
        elif args.action == "position":
            m.run()
            m.set_position(args.deg, args.max_speed)
            _report_for(devs, m, args.duration)
        elif args.action == "stop":
            m.stop()
            print("stopped")
        elif args.action == "off":
            m.off()
            print("off")
    return 0


def _motor_direction(config, args) -> int:
    from core.cli.args import emit_report
    from hardware.motor_check import direction_check
    from hardware.opening import open_devices

    with open_devices(config) as devs:
        devs.motor.run()
        res = direction_check(devs, frames=args.frames, wait=lambda s: _wait(devs, s))
        devs.motor.stop()
    lines = [f"rrma-hw motor direction: {'ok' if res['ok'] else 'CHECK FAILED'} — sign "
             f"{res['sign']:+d} ({'as eq. 2' if res['sign'] > 0 else 'REVERSED'}), zero "
             f"offset {res['zero_offset_deg']:+.1f}° (spread {res['offset_spread_deg']:.1f}°; "
             f"allowed ±{res['limits']['max_offset_deg']:g}°)"]
    for r in res["angles"]:
        lines.append(f"  φ {r['phi_deg']:5.0f}°: offset {r['offset_deg']:+6.1f}°, |m| "
                     f"{r['moment_Am2']:.2f} A·m², residual {r['residual_uT']:.1f} µT")
    emit_report("\n".join(lines), res, args.json)
    return 0 if res["ok"] else 1


def _report_for(devs, m, duration: float) -> None:
    """Print angle and speed every 0.1 s for ``duration`` s (once if 0). The drive hears
    from us every 0.05 s, within a V3 drive's communication-interruption timeout (0xB3,
    100 ms by default), which would otherwise cut its output between two reports."""
    for _ in range(max(1, int(round(duration / 0.1)))):
        if duration > 0:
            _wait(devs, 0.05)
            m.read_multi_turn_angle()
            _wait(devs, 0.05)
        s = m.read_status()
        print(f"angle={m.read_multi_turn_angle():.2f} deg speed={s.speed:.0f} dps "
              f"iq={s.iq} temperature={s.temperature} C")


# --------------------------------------------------------------------------
# array
# --------------------------------------------------------------------------


def cmd_array(args) -> int:
    if args.action == "stream":
        return _array_stream(args)
    if args.action == "background":
        return _array_background(args)
    return _array_calibrate(args)


def _array_stream(args) -> int:
    from hardware.opening import open_devices

    n = args.frames
    config = _load(args)
    with open_devices(config, devices=["array"]) as devs:
        arr = devs.array
        for _ in range(n):
            if devs.world is not None and hasattr(devs.world, "step"):
                devs.world.step(arr.period)
            f = arr.read_frame(timeout=max(0.5, 5 * arr.period))
            b = np.linalg.norm(f.readings, axis=1) * 1e6
            print(f"seq={f.seq} t={f.t:.3f} s valid={int(f.valid.sum())}/{len(f.valid)} "
                  f"|B| min/median/max = {b.min():.1f}/{np.median(b):.1f}/{b.max():.1f} uT")
        stats = getattr(arr, "stats", None)
        if stats is not None:
            print(f"link: {stats.as_dict()}", file=sys.stderr)
    return 0


def _array_background(args) -> int:
    from hardware.array_link import capture_background, save_background
    from hardware.opening import open_devices

    n = args.frames
    config = _load(args)
    with open_devices(config, devices=["array"]) as devs:
        arr = devs.array
        if devs.world is not None and hasattr(devs.world, "step"):
            arr = _SteppedArray(arr, devs.world)
        mean, std, cnt = capture_background(arr, n, progress=not args.quiet)
        save_background(args.out, mean, std, cnt, np.asarray(devs.array.sensor_positions))
    bad = int((cnt == 0).sum())
    print(f"background of {len(cnt)} sensors over {n} frames → {args.out} "
          f"(median std {1e6 * float(np.nanmedian(std)):.2f} uT; {bad} sensors never valid)")
    return 0


class _SteppedArray:
    """Steps the simulated world one period before each read (sim pacing)."""

    def __init__(self, array, world):
        self.array, self.world = array, world
        self.period = array.period
        self.sensor_positions = array.sensor_positions

    def read_frame(self, timeout=None):
        self.world.step(self.period)
        return self.array.read_frame(timeout)


def _axis_and_angle_for(m_dir: np.ndarray, roll: float):
    """A rotation axis ⟂ m̂ and the motor angle (deg) that points the moment along m̂."""
    from core.frames import axis_frame

    axis = np.array([0.0, 1.0, 0.0]) if abs(m_dir[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    F = axis_frame(axis)
    z0 = F[:, 2]
    theta = math.atan2(float(np.cross(z0, m_dir) @ axis), float(z0 @ m_dir))
    return axis, math.degrees(theta - roll)


def _array_calibrate(args) -> int:
    try:
        from core.localization.calibration import (
            calibration_sweep,
            fit_actuator,
            fit_calibration,
        )
    except ImportError:
        print("rrma-hw array calibrate: core.localization.calibration.fit_calibration is "
              "unavailable in this install", file=sys.stderr)
        return 1
    from core.actuation import actuator_moment_dir, direction_angles, magnet_frame
    from core.localization.localizer import DEFAULT_NOISE_T
    from core.magnetics import ACTUATOR_N42_SPHERE_50MM
    from hardware.array_link import load_background, save_calibration
    from hardware.opening import open_devices

    heights, spacing, per_pose = tuple(args.heights_m), args.spacing_m, args.frames_per_pose
    config = _load(args)
    with open_devices(config) as devs:
        arr, arm, motor = devs.array, devs.arm, devs.motor
        if devs.world is not None:
            devs.world.capsule_present = False  # the procedure: capsule absent (its field
            # would bias the sensors under it, and a free capsule is dragged by the sweep)
        sensors = np.asarray(arr.sensor_positions, float)
        P, M = calibration_sweep(sensors, heights=heights, spacing=spacing)
        if args.max_poses:
            P, M = P[: args.max_poses], M[: args.max_poses]
        moment = float(np.linalg.norm(M[0])) if len(M) else ACTUATOR_N42_SPHERE_50MM.moment
        pos_out, mom_out, read_out, valid_out, rot_out = [], [], [], [], []
        from tqdm import tqdm

        motor.run()
        for p, m in tqdm(list(zip(P, M, strict=True)), desc="calibration sweep", unit="pose",
                         disable=args.quiet):
            m_dir = m / np.linalg.norm(m)
            axis, _ = _axis_and_angle_for(m_dir, 0.0)
            arm.move_to(p, axis)
            st = arm.state()
            _, motor_deg = _axis_and_angle_for(m_dir, st.roll)
            motor.set_position(motor_deg, config.limits.motor_max_speed_dps)
            for _ in range(200):
                if abs(motor.read_multi_turn_angle() - motor_deg) < 0.2:
                    break
                _wait(devs, 0.01)
            st = arm.state()
            theta_ax = math.radians(motor.read_multi_turn_angle()) + st.roll
            taz, tay = direction_angles(st.axis, "arm axis")
            m_actual = moment * actuator_moment_dir(theta_ax, taz, tay)
            acc = np.zeros((len(sensors), 3))
            ok = np.ones(len(sensors), bool)
            for _ in range(per_pose):
                if devs.world is not None and hasattr(devs.world, "step"):
                    devs.world.step(arr.period)
                f = arr.read_frame(timeout=max(0.5, 5 * arr.period))
                acc += f.readings
                ok &= f.valid
            pos_out.append(st.p_actuator)
            rot_out.append(magnet_frame(st.axis, st.roll))
            mom_out.append(m_actual)
            read_out.append(acc / per_pose)
            valid_out.append(ok)
        motor.stop()
        bg = None
        if config.array.background_file is not None:
            bg = load_background(config.array.background_file, len(sensors))
        # the actuator step: its moment scale and its centre in the mounting frame, with
        # every sensor's gain and constant eliminated (core.localization.calibration)
        P_, M_, R_ = np.array(pos_out), np.array(mom_out), np.array(read_out)
        rots = np.array(rot_out)
        act = fit_actuator(P_, M_, R_, sensors, background=bg, valid=np.array(valid_out),
                           rotations=rots, noise_T=DEFAULT_NOISE_T / math.sqrt(per_pose))
        P_ = P_ + rots @ act.offset_m
        M_ = M_ * act.moment_scale
        cal = fit_calibration(P_, M_, R_, sensors, background=bg, valid=np.array(valid_out))
    save_calibration(args.out, cal)
    print(f"calibration of {len(sensors)} sensors from {len(pos_out)} poses → {args.out}")
    o = act.offset_m * 1e3
    print(f"actuator magnet: moment {act.moment_scale:.4f} × configured "
          f"(±{act.moment_scale_std * 100:.2f} %), centre off the configured mounting by "
          f"x {o[0]:+.2f}, y {o[1]:+.2f}, z {o[2]:+.2f} mm in the magnet frame "
          f"(x the motor's zero direction, z its axis; ±{act.offset_std_m.max() * 1e3:.2f} mm)")
    if config.source is not None:
        path = _save_actuator_prior(config.source, sensors, act)
        print(f"actuator model → {path} (the sessions' starting point)")
    return 0


def _save_actuator_prior(config_source, sensors, act) -> Path:
    """Write the sweep's actuator model as the array's self-calibration prior
    (core.localization.selfcal; the gains relative to the new bench calibration start at
    the identity), replacing what the sessions had learnt against the old one."""
    from core.localization.selfcal import SelfCalibration, selfcal_path

    cov = np.diag(np.concatenate([[act.moment_scale_std], act.offset_std_m]) ** 2)
    cov = cov + np.diag([1e-8, 1e-14, 1e-14, 1e-14])  # (never a singular precision)
    prior = (np.concatenate([[act.moment_scale], act.offset_m]), np.linalg.inv(cov))
    sc = SelfCalibration(sensors, estimate_actuator=True, actuator_prior=prior)
    path = selfcal_path(config_source)
    sc.save(path)
    return path


# --------------------------------------------------------------------------
# parser
# --------------------------------------------------------------------------


def _add_config(p) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="system configuration (TOML); default: all devices simulated")


def _action(sub, name: str, summary: str, description: str | None = None,
            arguments: Sequence[tuple[list[str], dict]] = ()) -> None:
    """One ACTION of ``motor``/``array`` (``summary``: its one-line help): its arguments
    ((flags, keywords) of ``add_argument``, in help order), then ``--config``."""
    q = sub.add_parser(name, help=summary, description=description or summary)
    for flags, keywords in arguments:
        q.add_argument(*flags, **keywords)
    _add_config(q)


def _add_motor_parser(sub) -> None:
    """``rrma-hw motor ACTION``."""
    p = sub.add_parser("motor", help="RMD motor bring-up (status, angle, speed, position, ...)",
                       description="Drive the configured motor. Angles in deg, speeds in dps.")
    msub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    for name, hlp in (("status", "temperature, iq, speed, encoder, voltage and error flags"),
                      ("angle", "multi-turn shaft angle (deg)"),
                      ("stop", "stop and hold (0x81)"), ("off", "motor off (0x80)")):
        _action(msub, name, hlp)
    _action(msub, "speed", "run at DPS (0xA2)",
            "Run at a constant speed (dps) for --duration s, then stop (every rrma-hw "
            "command leaves the motor stopped on exit).", [
                (["dps"], dict(type=MOTOR_DPS, metavar="DPS",
                               help=f"speed, in {MOTOR_DPS} and within ± the configuration's "
                               "limits.motor_max_speed_dps (720 by default)")),
                (["--duration"], dict(type=DURATION_S, default=0.0, metavar="S",
                                      help=f"run this long, in {DURATION_S}, printing the "
                                      "angle every 0.1 s (default 0: one reading); the motor "
                                      "is stopped when the command exits")),
            ])
    _action(msub, "position", "go to DEG (0xA4) at most --max-speed",
            "Multi-turn position move (deg) with a speed limit (dps).", [
                (["deg"], dict(type=POSITION_DEG, metavar="DEG",
                               help=f"target multi-turn angle, in {POSITION_DEG} (±100 turns)")),
                (["--max-speed"], dict(type=MAX_SPEED_DPS, default=90.0, metavar="DPS",
                                       help=f"speed limit, in {MAX_SPEED_DPS} and at most the "
                                       "configuration's limits.motor_max_speed_dps (default "
                                       "90)")),
                (["--duration"], dict(type=DURATION_S, default=0.0, metavar="S",
                                      help=f"print the angle for this long, in {DURATION_S}")),
            ])
    _action(msub, "direction", "does the motor turn the magnet as eq. 2 says? (uses the array)",
            "With the arm still and the capsule away: put the motor at 0, 90, 180, 270° "
            "from where it is, fit the magnet's moment from the array at each, and compare "
            "with eq. (2): the sign of the rotation and the zero offset (deg). Exit 1 if the "
            "motor is reversed or the offset exceeds 10°.", [
                (["--frames"], dict(type=FRAMES_PER_POSE, default=20, metavar="N",
                                    help=f"frames averaged per angle, in {FRAMES_PER_POSE} "
                                    "(default 20)")),
                JSON_ARG,
            ])
    p.set_defaults(func=cmd_motor)


def _add_array_parser(sub) -> None:
    """``rrma-hw array ACTION``."""
    p = sub.add_parser("array", help="magnetometer array bring-up (stream, background, calibrate)",
                       description="Read the configured magnetometer array.")
    asub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    quiet = (["--quiet"], dict(action="store_true", help="no progress bar"))
    _action(asub, "stream", "print a summary line per frame",
            "Print one summary line per frame (and link counters).", [
                (["--frames"], dict(type=FRAMES, default=10, metavar="N",
                                    help=f"frames to read, in {FRAMES} (default 10)")),
            ])
    _action(asub, "background", "capture the background (no magnet present)",
            "Average N frames with no magnet near the array and save background (N, 3) T, "
            "its std and valid counts to an NPZ file.", [
                (["--out"], dict(required=True, metavar="FILE", type=output_file(),
                                 help="output NPZ (its directory must exist)")),
                (["--frames"], dict(type=FRAMES, default=200, metavar="N",
                                    help=f"frames to average, in {FRAMES} (default 200 = 2 s "
                                    "at 100 Hz)")),
                quiet,
            ])
    _action(asub, "calibrate", "in-situ calibration sweep with the actuator magnet",
            "Capsule absent: sweep the actuator magnet over the array with the arm and motor, "
            "fit each sensor's offset and 3x3 gain, save NPZ.", [
                (["--out"], dict(required=True, metavar="FILE", type=output_file(),
                                 help="output calibration NPZ (its directory must exist)")),
                (["--heights-m"], dict(default="0.15,0.2,0.25", metavar="H,H,...",
                                       type=HEIGHTS_M,
                                       help=f"sweep heights above the sensors: {HEIGHTS_M} "
                                       "(default 0.15,0.2,0.25)")),
                (["--spacing-m"], dict(type=SPACING_M, default=0.09, metavar="M",
                                       help=f"grid spacing, in {SPACING_M} (default 0.09: "
                                       "1008 poses at 3 heights)")),
                (["--frames-per-pose"], dict(type=FRAMES_PER_POSE, default=5, metavar="N",
                                             help=f"frames averaged per pose, in "
                                             f"{FRAMES_PER_POSE} (default 5)")),
                (["--max-poses"], dict(type=MAX_POSES, default=0, metavar="N",
                                       help=f"use only the first N poses, in {MAX_POSES} "
                                       "(0: all)")),
                quiet,
            ])
    p.set_defaults(func=cmd_array)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="rrma-hw", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True, metavar="COMMAND",
                                parser_class=OneLineParser)

    p = sub.add_parser("check", help="probe every configured device (connect, read, safe stop)",
                       description="Probe each configured device: connect, read once, stop "
                       "safely; print a table. Exit 1 if anything fails.")
    _add_config(p)
    p.set_defaults(func=cmd_check)

    _add_arm_parser(sub)
    _add_motor_parser(sub)
    _add_array_parser(sub)

    return parser


#: commands that left rrma-hw (it keeps the device commands) → where they are now
MOVED = {"bench": "rrma-bench drivers"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] and argv[0] in MOVED:
        print(f"rrma-hw {argv[0]}: error: moved to `{MOVED[argv[0]]}` (the same flags); "
              "rrma-hw keeps the device commands", file=sys.stderr)
        return 2
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except BadArguments as e:  # already printed on one line
        return int(e.code or 2)
    where = " ".join(x for x in (args.cmd, getattr(args, "action", None)) if x)
    try:
        return int(args.func(args) or 0)
    except UsageError as e:
        print(f"rrma-hw {where}: error: {e}", file=sys.stderr)
        return 2
    except HardwareError as e:
        print(f"rrma-hw {where}: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as e:
        print(f"rrma-hw {where}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

