"""``rrma-bench emulated``: the real drivers against their protocol-level peers (issue 21).

Everything runs on the wall clock against ``configs/emulated.toml`` (the UR5 driver and
ur_rtde against the UR controller emulator, the RMD driver on a virtual CAN bus to a V3
drive, the simulated world following the emulated robot):

* ``tracking`` — ``rrma-hw arm exercise`` (contract 16) at 100 Hz: the tracking error of a
  5 mm circle (the magnet read back against the previous tick's target, mm, p50/p99) and
  a ``--hold-s`` pause and resume with no fault;
* ``faults`` — on the console's stack, propelling: a link drop, a protective stop and a
  program stop injected into the emulator; the wall time from the injection to the
  controller's FAULT (ms), then Reset (the driver re-uploads and re-verifies the TCP);
* ``alignment`` — ``--alignment-s`` of RRMA propelling (timed from PROPELLING: the
  acquisition before it, at most ``ACQUIRE_TIMEOUT_S``, is reported as ``acquire_s``) on
  the configured stack with the array over its link: the angle (°, p50/p90/p99) between
  the actuator moment the localizer was given for each frame and the world's own when that
  frame was sampled; beside it the same frames paired with the state of the tick that read
  them (no time alignment), and the frames' age at the read (ms);
* ``session`` — ``--session-s`` of RRMA with a 5 s pause every ``--pause-every-s``:
  script uploads, program starts and TCP read-backs, and the progress along the tube, next
  to the same pattern on the all-simulated stack (simulated time, same tube and seed).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from core.cli.args import bounded, emit_report, output_file

HELP = "real drivers vs their emulated peers: tracking, fault → FAULT, a paused session"

SESSION_S = bounded(10, 3600, "s")
PAUSE_EVERY_S = bounded(5, 3600, "s")
HOLD_S = bounded(0, 60, "s")
PARTS = ("tracking", "faults", "alignment", "session")
ALIGNMENT_S = bounded(5, 600, "s")
#: s of wall time the alignment part waits for PROPELLING (on a loaded machine the
#: acquisition's approach runs slower than its 2-4 s on an idle one)
ACQUIRE_TIMEOUT_S = 120.0
#: mm along the tube: the session's time to each (the speed, before a short tube's end)
MILESTONES_MM = (25.0, 50.0, 100.0)


def _milestones(hit: dict, progress_mm: float, t: float) -> None:
    for m in MILESTONES_MM:
        if progress_mm >= m and m not in hit:
            hit[m] = t
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "emulated.toml"


def add_arguments(p) -> None:
    p.add_argument("--parts", default=",".join(PARTS),
                   help=f"comma-separated parts among {', '.join(PARTS)}")
    p.add_argument("--session-s", type=SESSION_S, default=300.0, metavar="S",
                   help=f"the session's length, in {SESSION_S} (default 300)")
    p.add_argument("--pause-every-s", type=PAUSE_EVERY_S, default=60.0, metavar="S",
                   help=f"a 5 s pause this often, in {PAUSE_EVERY_S} (default 60)")
    p.add_argument("--alignment-s", type=ALIGNMENT_S, default=20.0, metavar="S",
                   help=f"the alignment part's run, in {ALIGNMENT_S} (default 20)")
    p.add_argument("--hold-s", type=HOLD_S, default=5.0, metavar="S",
                   help=f"the exercise's pause, in {HOLD_S} (default 5)")
    p.add_argument("--config", default=str(CONFIG), metavar="FILE",
                   help="the emulated configuration (default configs/emulated.toml)")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write results as JSON (its folder must exist; - for stdout)")


def _parts(text: str) -> list[str]:
    parts = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in parts if x not in PARTS]
    if not parts or bad:
        raise ValueError(f"--parts: unknown {', '.join(bad) or repr(text)}; allowed: "
                         f"{', '.join(PARTS)}")
    return parts


def _tracking(config, hold_s: float) -> dict:
    from hardware.exercise import run_exercise

    res = run_exercise(config, duration_s=10.0, hold_s=hold_s, radius_m=0.005)
    ph = {p["name"]: p for p in res["phases"]}
    out = {"ok": res["ok"], "error": res["error"], "hold_s": hold_s,
           "hold_without_fault": res["ok"] and "hold" in ph and ph["hold"]["ok"]}
    for name in ("circle", "circle_again"):
        if name in ph and ph[name].get("tracking_error_mm_p50") is not None:
            out[name] = {k: ph[name][k] for k in ("tracking_error_mm_p50",
                                                  "tracking_error_mm_p99",
                                                  "tracking_error_mm_max")}
    out["arm_counters"] = res.get("arm_counters")
    return out


def _submit(ctl, kind) -> None:
    from core.control_types import Command

    ctl.submit(Command(kind, client="rrma-bench"))


def _wait_state(ctl, states, timeout: float, t0: float | None = None) -> float | None:
    """Wall time (s) from ``t0`` (default now) until the controller's state is among
    ``states``, or None."""
    t0 = time.perf_counter() if t0 is None else t0
    while time.perf_counter() - t0 < timeout:
        snap = ctl.snapshot
        if snap is not None and str(snap.state) in states:
            return time.perf_counter() - t0
        time.sleep(0.0005)
    return None


def _faults(config) -> dict:
    from core.control_types import CommandKind as K
    from hardware.system import build_system

    out: dict = {}
    system = build_system(config)
    try:
        ctl, emu, arm = system.controller, system.devices.ur_emulator, system.devices.arm
        runner: Any = system.runner  # real time
        with runner:
            _submit(ctl, K.START)
            if _wait_state(ctl, ("propelling",), 60.0) is None:
                return {"error": "never reached PROPELLING"}
            for fault, clear in (("link_drop", "link_restore"), ("protective_stop", "release"),
                                 ("program_stop", None)):
                time.sleep(2.0)  # propelling
                t0 = time.perf_counter()
                emu.inject(fault)  # from before the request to the emulator's process
                dt = _wait_state(ctl, ("fault", "emergency stop"), 10.0, t0)
                snap = ctl.snapshot
                row = {"to_fault_ms": None if dt is None else 1e3 * dt,
                       "reason": snap.reason if snap else None}
                if clear is not None:
                    emu.inject(clear)
                uploads0 = arm.counters["script_uploads"]
                t1 = time.perf_counter()
                for _ in range(20):  # Reset until the driver has recovered
                    _submit(ctl, K.RESET)
                    if _wait_state(ctl, ("idle",), 2.0) is not None \
                            and arm.status().ok:
                        break
                row["reset_ok"] = bool(arm.status().ok)
                row["reset_s"] = time.perf_counter() - t1
                row["script_uploads"] = arm.counters["script_uploads"] - uploads0
                out[fault] = row
                _submit(ctl, K.START)
                _wait_state(ctl, ("propelling",), 60.0)
            out["arm_counters"] = dict(arm.counters)
            out["emulator"] = {k: v for k, v in emu.stats().items()
                               if k in ("programs_started", "uploads", "set_tcp",
                                        "get_tcp_offset", "watchdog_stops", "program_stops")}
    finally:
        system.close()
    return out


def _angle_deg(a, b) -> float:
    import numpy as np

    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _alignment(config, seconds: float) -> dict:
    """The actuator moment given to the localizer against the world's at each frame's
    sampling (module doc)."""
    import bisect
    import threading

    import numpy as np

    from core.control_types import CommandKind as K
    from core.control_types import ControllerState
    from hardware.system import build_system

    system = build_system(config)
    try:
        ctl, world = system.controller, system.world
        lock = threading.Lock()
        steps_t: list[float] = []
        steps_m: list[np.ndarray] = []
        aligned: list[float] = []
        unaligned: list[float] = []
        age_ms: list[float] = []

        def on_step(_t: float) -> None:  # the stepping thread, where the board samples
            with lock:
                steps_t.append(time.monotonic())
                steps_m.append(world.actuator_moment_vector().copy())

        def on_frame(frame, _p_a, m_a) -> None:  # the loop thread, before the fit
            if ctl.state != ControllerState.PROPELLING or frame.t_host is None:
                return
            with lock:
                i = bisect.bisect_right(steps_t, frame.t_host) - 1
                m_true = steps_m[i] if i >= 0 else None
            if m_true is None:
                return
            m_tick = ctl.moment_at_read()  # the counterfactual: this tick's own state
            aligned.append(_angle_deg(m_true, m_a))
            unaligned.append(_angle_deg(m_true, m_tick))
            age_ms.append(1e3 * ctl.frame_lag_s)

        # (before the board's sampler: a frame's host time is never earlier than the truth
        # of its own step; after it, under load 68 of 404 frames were scored against the
        # step before)
        world.add_step_listener(on_step, first=True)
        ctl.subscribe_frames(on_frame)
        runner: Any = system.runner  # real time
        with runner:
            _submit(ctl, K.START)
            acquire_s = _wait_state(ctl, ("propelling",), ACQUIRE_TIMEOUT_S)
            if acquire_s is None:
                snap = ctl.snapshot
                where = ("no snapshot" if snap is None
                         else f"{snap.state.value} ({snap.reason or 'no reason given'})")
                return {"frames": 0, "why": f"not propelling within {ACQUIRE_TIMEOUT_S:g} s "
                        f"of Start: {where}"}
            time.sleep(seconds)
        if not aligned:
            return {"frames": 0, "why": "no frame with a host time while propelling (is the "
                                      "array read over a link? sim.array_link)"}

        def pct(x):
            return {f"p{q}": float(np.percentile(x, q)) for q in (50, 90, 99)}

        # the frames read a step or more after their sampling: there the tick's own state
        # has turned on and the alignment shows (the others are read in their own tick)
        late = np.asarray(age_ms) > 0.5e3 * float(system.runner.period)
        a_, u_ = np.asarray(aligned), np.asarray(unaligned)
        return {"seconds": seconds, "acquire_s": acquire_s, "frames": len(aligned),
                "aligned_deg": pct(aligned),
                "tick_state_deg": pct(unaligned), "frame_age_ms": pct(age_ms),
                "late_frames": int(late.sum()),
                "late_aligned_deg_mean": float(a_[late].mean()) if late.any() else None,
                "late_tick_state_deg_mean": float(u_[late].mean()) if late.any() else None}
    finally:
        system.close()


def _session(config, session_s: float, pause_every_s: float) -> dict:
    from core.control_types import CommandKind as K
    from hardware.system import build_system

    system = build_system(config)
    try:
        ctl, world, arm = system.controller, system.world, system.devices.arm
        emu = system.devices.ur_emulator
        run: Any = system.runner  # real time
        s0 = world.s
        pauses = 0
        with run:
            _submit(ctl, K.START)
            t0 = time.perf_counter()
            next_pause = pause_every_s
            hit: dict = {}
            while (el := time.perf_counter() - t0) < session_s:
                _milestones(hit, 1e3 * (world.s - s0), world.t)
                if el >= next_pause:
                    _submit(ctl, K.PAUSE)
                    time.sleep(5.0)
                    _submit(ctl, K.START)
                    pauses += 1
                    next_pause += pause_every_s
                time.sleep(0.05)
            snap = ctl.snapshot
        st = emu.stats()
        return {
            "wall_s": session_s, "sim_s": world.t, "pauses": pauses,
            "progress_mm": 1e3 * (world.s - s0),
            "t_to_mm_s": {f"{m:g}": hit.get(m) for m in MILESTONES_MM},
            "final_state": str(snap.state) if snap else None,
            "final_reason": snap.reason if snap else None,
            "script_uploads": arm.counters["script_uploads"],
            "programs_started": st["programs_started"],
            "tcp_readbacks": arm.counters["tcp_readbacks"],
            "tcp_mismatches": arm.counters["tcp_mismatches"],
            "watchdog_stops": st["watchdog_stops"], "program_stops": st["program_stops"],
            "link_losses": arm.counters["link_losses"],
            "runner": run.stats.summary(),
        }
    finally:
        system.close()


def _all_sim_session(config, session_s: float, pause_every_s: float) -> dict:
    """The same pattern on the all-simulated stack, in simulated time (fast runner)."""
    from core.control_types import CommandKind as K
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    cfg = SystemConfig(sim=SimConfig(tube=config.sim.tube, seed=config.sim.seed))
    system = build_system(cfg, runner="fast")
    try:
        ctl, world = system.controller, system.world
        run: Any = system.runner  # simulated time
        s0 = world.s
        _submit(ctl, K.START)
        next_pause = pause_every_s
        hit: dict = {}
        while world.t < session_s:
            _milestones(hit, 1e3 * (world.s - s0), world.t)
            if world.t >= next_pause:
                _submit(ctl, K.PAUSE)
                run.run(duration=5.0)
                _submit(ctl, K.START)
                next_pause += pause_every_s
            run.step()
        snap = ctl.snapshot
        return {"sim_s": world.t, "progress_mm": 1e3 * (world.s - s0),
                "t_to_mm_s": {f"{m:g}": hit.get(m) for m in MILESTONES_MM},
                "final_state": str(snap.state) if snap else None,
                "final_reason": snap.reason if snap else None}
    finally:
        system.close()


def run(args) -> int:
    from hardware.config import load_config

    parts = _parts(args.parts)
    config = load_config(args.config)
    if config.sim.ur_emulator == "none":
        raise ValueError(f"--config {args.config}: sim.ur_emulator is \"none\"; this "
                         "benchmark needs the UR controller emulator")
    out: dict = {"tool": "rrma-bench emulated", "config": args.config}
    lines = [f"rrma-bench emulated ({args.config})"]
    if "tracking" in parts:
        t = out["tracking"] = _tracking(config, args.hold_s)
        c = t.get("circle", {})
        lines.append(f"  tracking at 100 Hz: p50 {c.get('tracking_error_mm_p50', math.nan):.3f} "
                     f"mm, p99 {c.get('tracking_error_mm_p99', math.nan):.3f} mm; "
                     f"{args.hold_s:g} s hold without a fault: {t['hold_without_fault']}")
    if "faults" in parts:
        f = out["faults"] = _faults(config)
        for name in ("link_drop", "protective_stop", "program_stop"):
            r = f.get(name)
            if r:
                ms = r["to_fault_ms"]
                lines.append(f"  {name:<16} → FAULT in "
                             f"{'never' if ms is None else f'{ms:.0f} ms'}; Reset "
                             f"{'ok' if r['reset_ok'] else 'FAILED'} in {r['reset_s']:.1f} s "
                             f"({r['script_uploads']} uploads)")
    if "alignment" in parts:
        al = out["alignment"] = _alignment(config, args.alignment_s)
        if al["frames"]:
            a_, u_, g_ = al["aligned_deg"], al["tick_state_deg"], al["frame_age_ms"]
            lines.append(f"  frame vs actuator over {al['frames']} frames: aligned p50 "
                         f"{a_['p50']:.2f}° p90 {a_['p90']:.2f}° p99 {a_['p99']:.2f}°; with the "
                         f"tick's state p50 {u_['p50']:.2f}° p90 {u_['p90']:.2f}° p99 "
                         f"{u_['p99']:.2f}°; frame age p50 {g_['p50']:.1f} ms p99 "
                         f"{g_['p99']:.1f} ms")
        else:
            lines.append(f"  alignment: {al['why']}")
    if "session" in parts:
        s = out["session"] = _session(config, args.session_s, args.pause_every_s)
        a = out["all_simulated"] = _all_sim_session(config, args.session_s, args.pause_every_s)
        tt = " ".join(f"{m} mm at {s['t_to_mm_s'][m] or math.nan:.0f} s "
                      f"({a['t_to_mm_s'][m] or math.nan:.0f} s)" for m in s["t_to_mm_s"])
        lines.append(f"  session {args.session_s:g} s, {s['pauses']} pauses: progress "
                     f"{s['progress_mm']:.1f} mm (all-simulated {a['progress_mm']:.1f} mm); "
                     f"{tt}; "
                     f"uploads {s['script_uploads']}, programs {s['programs_started']}, TCP "
                     f"read-backs {s['tcp_readbacks']} ({s['tcp_mismatches']} mismatched), "
                     f"watchdog stops {s['watchdog_stops']}, link losses {s['link_losses']}")
    emit_report("\n".join(lines), out, args.json, default=str)
    return 0
