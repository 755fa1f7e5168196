"""``rrma-bench safety``: fault → safe state, measured on the live stack in real time.

For each fault the console's stack (``hardware.system.build_system``, real-time runner,
the motor over CAN on the threaded virtual bus) propels the capsule on the simulated
phantom; the fault is injected from another thread, as it would happen, and the run
measures the wall time from the injection to

* ``state_ms``: the controller leaving PROPELLING (FAULT, EMERGENCY STOP or PAUSED),
* ``arm_stop_ms``: the arm commanded to stop, ``motor_stop_ms``: the motor's stop sent,

and the control ticks in between. Faults: ``arm_protective_stop``, ``arm_estop``,
``can_timeout`` (the drive goes silent), ``array_stall`` (no frames: the watchdog),
``world_exception`` (the simulated devices raise), ``motor_over_temperature`` (the
drive's error flag, polled), ``estop_command`` (the operator's button),
``operator_lost`` (the controlling browser vanished).
"""

from __future__ import annotations

import math
import threading
import time

from core.cli.args import SEED, emit_report, output_file

HELP = "fault → safe state on the real-time stack: ms and ticks per fault"

FAULTS = ("arm_protective_stop", "arm_estop", "can_timeout", "array_stall",
          "world_exception", "motor_over_temperature", "estop_command", "operator_lost")


def add_arguments(p) -> None:
    p.add_argument("--faults", default=",".join(FAULTS),
                   help=f"comma-separated faults among {', '.join(FAULTS)}")
    p.add_argument("--seed", type=SEED, default=0, help=f"world seed, {SEED}")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write results as JSON (its folder must exist; - for stdout)")


def parse_faults(text: str) -> list[str]:
    faults = [f.strip().lower() for f in str(text).split(",") if f.strip()]
    bad = [f for f in faults if f not in FAULTS]
    if not faults or bad:
        raise ValueError(f"--faults: unknown fault(s) {', '.join(bad) or repr(text)}; "
                         f"allowed: {', '.join(FAULTS)}")
    return faults


class _StopClock:
    """Timestamps of the first stop command each device gets after ``arm()``."""

    def __init__(self, system):
        self.t_arm: float | None = None
        self.t_motor: float | None = None
        self._armed = False
        arm, motor = system.arm, system.motor
        arm_stop, motor_stop = arm._stop, motor.stop

        def arm_stop_timed():
            if self._armed and self.t_arm is None:
                self.t_arm = time.perf_counter()
            arm_stop()

        def motor_stop_timed():
            if self._armed and self.t_motor is None:
                self.t_motor = time.perf_counter()
            motor_stop()

        arm._stop, motor.stop = arm_stop_timed, motor_stop_timed

    def arm(self) -> None:
        self._armed = True


def _inject(fault: str, system) -> None:
    from core.control_types import Command, CommandKind

    world, ctl = system.world, system.controller
    if fault == "arm_protective_stop":
        world.arm.inject_protective_stop()
    elif fault == "arm_estop":
        world.arm.inject_estop()
    elif fault == "can_timeout":
        system.devices.motor_link.sim.respond = False
    elif fault == "array_stall":
        world.array.stall(True)
    elif fault == "world_exception":
        def broken(dt):
            raise RuntimeError("simulated device failure")
        world.step = broken
    elif fault == "motor_over_temperature":
        world.motor_model.errors.add("over_temperature")
    elif fault == "estop_command":
        ctl.submit(Command(CommandKind.ESTOP, client="rrma-bench"))
    else:  # operator_lost
        ctl.submit(Command(CommandKind.OPERATOR_LOST, client="rrma-bench"))


def measure(fault: str, seed: int = 0, timeout_s: float = 30.0,
            motor_timeout_s: float = 0.05) -> dict:
    """One fault on a fresh system; the times (ms) and ticks to the safe state.
    ``motor_timeout_s``: the RMD driver's reply timeout (0.05 s: a real bus's, as on the
    bench; the tests give the simulated motor, a thread sharing a loaded machine, more)."""
    from core.control_types import Command, CommandKind, ControllerState
    from core.runner import RealtimeRunner
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    S = ControllerState
    cfg = SystemConfig(sim=SimConfig(tube="phantom", seed=seed, motor_link="virtual"))
    with build_system(cfg, runner="realtime", controller={"stuck_time": 1e6}) as system:
        ctl, runner = system.controller, system.runner
        assert isinstance(runner, RealtimeRunner)
        system.motor.timeout = float(motor_timeout_s)
        clock = _StopClock(system)
        left = threading.Event()
        t_left: list[float] = []

        def on_snapshot(snap):
            if clock._armed and not t_left and snap.state != S.PROPELLING:
                t_left.append(time.perf_counter())
                left.set()

        ctl.subscribe(on_snapshot)
        ctl.submit(Command(CommandKind.START, client="rrma-bench"))
        system.start()
        deadline = time.monotonic() + timeout_s
        while ctl.state != S.PROPELLING:
            if time.monotonic() > deadline or not runner.running:
                raise RuntimeError(f"{fault}: never reached propelling ({ctl.reason})")
            time.sleep(0.01)
        time.sleep(0.5)
        tick0 = runner.stats.ticks
        clock.arm()
        t0 = time.perf_counter()
        _inject(fault, system)
        left.wait(5.0)
        time.sleep(max(0.3, 3.0 * motor_timeout_s))  # a slow stop (a silent motor's timeout)
        ticks = runner.stats.ticks - tick0

        def ms(t):
            return None if t is None else (t - t0) * 1e3

        return {"fault": fault, "state": str(ctl.state), "reason": ctl.reason,
                "state_ms": ms(t_left[0] if t_left else None),
                "arm_stop_ms": ms(clock.t_arm), "motor_stop_ms": ms(clock.t_motor),
                "ticks_observed": ticks, "period_ms": runner.period * 1e3}


def run(args) -> int:
    faults = parse_faults(args.faults)
    results = [measure(f, args.seed) for f in faults]
    out = {"tool": "rrma-bench safety", "tube": "phantom", "seed": args.seed,
           "results": results}
    lines = [f"{'fault':<24} {'state':<16} {'→ state ms':>10} {'arm stop ms':>11} "
             f"{'motor stop ms':>13}  reason"]
    for r in results:
        lines.append(f"{r['fault']:<24} {r['state']:<16} {_f(r['state_ms']):>10} "
                     f"{_f(r['arm_stop_ms']):>11} {_f(r['motor_stop_ms']):>13}  "
                     f"{r['reason'][:60]}")
    text = "\n".join(lines)
    emit_report(text, out, args.json)
    return 0


def _f(v) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.1f}"
