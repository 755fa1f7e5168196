"""``rrma-bench drivers``: driver-side costs, no hardware needed (was ``rrma-hw bench``).

Times the RMD request/reply round trip (driver ↔ simulated motor on a python-can virtual
bus) and a control tick's two RMD commands, the magnetometer link's frame decoding and its
reader pipeline through a socket pair, and one UR5 servo call (pose conversion, roll
choice, limit and fault checks against an RTDE stand-in). Times in µs (``_us``), per
repetition: median, p99 and the count.
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.cli.args import bounded, emit_report, output_file

HELP = "driver-side costs, no hardware: RMD round trip, array link decoding, UR5 servo call"

#: driver-side repetitions: ≈ 1 ms each (CAN round trips, link, UR5 call): 100 000 ≈ 2 min
BENCH_N = bounded(1, 100_000, "repetitions", integer=True)


def add_arguments(p) -> None:
    p.add_argument("--n", type=BENCH_N, default=2000, metavar="N",
                   help=f"repetitions, in {BENCH_N} (default 2000)")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write the numbers as JSON ('-': stdout); its directory must exist")


class _EchoRTDE:
    """Benchmark stand-in for both ur_rtde interfaces: tracks the last target instantly."""

    def __init__(self, pose):
        self.pose = list(pose)
        self.tcp = [0.0] * 6
        self.t = 0.0

    def __call__(self, host, frequency=None):
        return self

    def polyscopeVersion(self):
        return "3.15.7.106331"

    def setTcp(self, pose):
        self.tcp = list(pose)
        return True

    def getTCPOffset(self):
        return self.tcp

    def getTimestamp(self):
        self.t += 0.008
        return self.t

    def isConnected(self):
        return True

    def getActualTCPPose(self):
        return self.pose

    def servoL(self, pose, *args):
        self.pose = list(pose)
        return True

    def moveL(self, pose, *args):
        self.pose = list(pose)
        return True

    def isProtectiveStopped(self):
        return False

    isEmergencyStopped = isProtectiveStopped

    def getRobotMode(self):
        return 7

    def getSafetyMode(self):
        return 1

    def isProgramRunning(self):
        return True

    def _noop(self, *args):
        return True

    setWatchdog = kickWatchdog = servoStop = stopL = stopScript = disconnect = _noop


def _stats_us(samples) -> dict:
    a = np.asarray(samples) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
            "n": int(a.size)}


def _bench_rmd(n: int) -> dict:
    """RMD request/reply round trip, driver ↔ simulated motor on a virtual bus."""
    import uuid

    import can

    from hardware.rmd import RmdMotor
    from hardware.sim.motor_model import MotorModel
    from hardware.sim.rmd import SimRmdMotor

    ch = f"rrma-bench-{uuid.uuid4().hex[:8]}"
    bus_a, bus_b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual",
                                                                        channel=ch)
    sim = SimRmdMotor(bus_b, model=MotorModel())
    motor = RmdMotor(bus_a, timeout=0.5)
    try:
        rt, tick = [], []
        for _ in range(n):
            t0 = time.perf_counter()
            motor.read_multi_turn_angle()
            t1 = time.perf_counter()
            motor.set_position(10.0, 360.0)
            motor.read_multi_turn_angle()
            tick.append(time.perf_counter() - t1)
            rt.append(t1 - t0)
        return {"rmd_round_trip": _stats_us(rt),
                "rmd_control_tick_0xA4_plus_0x92": _stats_us(tick)}
    finally:
        motor.close()
        sim.shutdown()
        bus_a.shutdown()
        bus_b.shutdown()


def _bench_array_link(n: int) -> dict:
    """Frame decoding (80 sensors) and the reader pipeline through a socket pair."""
    from hardware import array_link as al

    rng = np.random.default_rng(0)
    raw = rng.integers(-3000, 3000, (80, 3))
    frames = b"".join(al.encode_frame(k, 10_000 * k, raw) for k in range(n))
    dec = al.FrameDecoder(80)
    t0 = time.perf_counter()
    for i in range(0, len(frames), 4096):
        dec.feed(frames[i : i + 4096])
    dt = time.perf_counter() - t0
    results: dict = {"frame_decode": {"us_per_frame": 1e6 * dt / n, "frames": dec.stats.frames,
                                      "frame_bytes": al.frame_size(80)}}
    reader, writer = al.loopback_pair()
    b = rng.normal(0, 50e-6, (80, 3))
    board = al.SimulatedBoard(lambda: (b, np.ones(80, bool)), writer, n_sensors=80, period=None)
    arr = al.SerialMagnetometerArray(reader, queue_frames=n + 10)
    board.start()
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            arr.read_frame(timeout=2.0)
        dt = time.perf_counter() - t0
    finally:
        board.stop()
        arr.close()
        writer.close()
    results["link_pipeline"] = {"frames_per_s": n / dt,
                                "encode_send_decode_scale_us_per_frame": 1e6 * dt / n}
    return results


def _bench_ur5_servo(n: int) -> dict:
    """One UR5 servo call: pose conversion, roll choice, limit and fault checks."""
    from core.frames import axis_frame, make_transform, transform_to_pose
    from hardware.config import SystemConfig
    from hardware.ur5 import UR5Arm

    cfg = SystemConfig().arm
    p0 = np.array([0.0, 0.0, 0.3])
    T0 = np.linalg.inv(cfg.T_bed_base) @ make_transform(axis_frame([1.0, 0.0, 0.2]), p0)
    rtde = _EchoRTDE(transform_to_pose(T0))
    ticks = [0.0]
    arm = UR5Arm(cfg, rtde, rtde, dashboard_factory=rtde, clock=lambda: ticks[0])
    samples = []
    for k in range(n):
        ticks[0] = 0.01 * (k + 1)
        a = 0.002 * k
        target = p0 + [0.0003 * math.sin(a), 0.0003 * math.cos(a), 0.0]
        axis = [math.cos(a), math.sin(a), 0.2]
        t0 = time.perf_counter()
        arm.servo(target, axis)
        samples.append(time.perf_counter() - t0)
        p0 = target
    arm.close()
    return {"ur5_servo_call": _stats_us(samples)}


def measure(n: int) -> dict:
    """Every measurement, ``n`` repetitions each: name → its statistics."""
    results: dict = {}
    results.update(_bench_rmd(n))
    results.update(_bench_array_link(n))
    results.update(_bench_ur5_servo(n))
    return results


def format_report(results: dict) -> str:
    """One line per measurement: ``name: key=value, …``."""
    return "\n".join(f"{k}: " + ", ".join(f"{kk}={vv:.4g}" if isinstance(vv, float) else
                                          f"{kk}={vv}" for kk, vv in v.items())
                     for k, v in results.items())


def run(args) -> int:
    BENCH_N.check("--n", args.n)
    results = measure(args.n)
    emit_report(format_report(results), results, args.json)
    return 0
