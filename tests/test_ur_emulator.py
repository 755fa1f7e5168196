"""The UR5 driver and the installed ur_rtde client against the UR controller emulator.

The emulator (hardware/sim/ur_controller.py) runs in its own process on a loopback address
of its own (127.0.0.N); ur_rtde 1.6.5 talks RTDE, the dashboard and the script port to it as
to a controller. These tests reproduce the first-day faults of issue 21 and check that the
driver (hardware/ur5.py) holds: a pause does not stop the program, a re-upload never leaves
the TCP unset, a dropped link is a fault, every fault is seen and Reset recovers what may be
recovered. Every wait is for an event (a state, a counter), never for a time.

The core's own behaviour (no sockets) is checked first: the trapezoid, the inverse
kinematics, the watchdog, a new program's TCP, the protective-stop unlock rule.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from helpers_ur import ARM_TOML, wait_for_arm

from hardware.base import DeviceFault, DeviceUnavailable, EmergencyStop, ProtectiveStop
from hardware.sim import ur_kinematics as kin
from hardware.sim.ur_controller import (
    EmulatorConfig,
    URControllerCore,
    UREmulator,
    _Trapezoid,
    free_loopback_host,
)

# =========================================================================================
# The core, stepped by hand (no sockets, no processes)
# =========================================================================================


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


@pytest.mark.parametrize("L, v, a", [(0.1, 0.05, 0.5), (0.002, 0.25, 1.2), (1.0, 0.3, 0.1)])
def test_trapezoid_respects_speed_and_acceleration_and_ends_at_the_length(L, v, a):
    p = _Trapezoid(L, v, a)
    t = np.linspace(0.0, p.T * 1.2, 4001)
    s = np.array([p.s(x) for x in t]) * L
    dt = t[1] - t[0]
    vel = np.diff(s) / dt
    assert s[0] == 0.0 and s[-1] == pytest.approx(L)
    assert np.all(np.diff(s) >= -1e-12)  # never backwards
    assert vel.max() <= v * (1 + 1e-3)
    assert np.abs(np.diff(vel) / dt).max() <= a * 1.05
    # the duration: triangular or trapezoidal, as the kinematics demand
    t_expected = 2 * math.sqrt(L / a) if L < v * v / a else L / v + v / a
    assert p.T == pytest.approx(t_expected, rel=1e-9)


def test_inverse_kinematics_round_trip_over_the_workspace():
    rng = np.random.default_rng(3)
    q_seed = np.array(kin.HOME_Q)
    n_ok = 0
    for _ in range(40):
        q = q_seed + rng.uniform(-0.6, 0.6, 6)
        T = kin.fk(q)
        q_ik = kin.ik(T, q + rng.uniform(-0.05, 0.05, 6))
        assert q_ik is not None
        err = kin.pose_error(T, kin.fk(q_ik))
        assert np.linalg.norm(err[:3]) < 1e-6 and np.linalg.norm(err[3:]) < 1e-6
        n_ok += 1
    assert n_ok == 40
    # a pose beyond the UR5's 850 mm reach has no solution
    T = np.eye(4)
    T[:3, 3] = [1.2, 0.0, 0.3]
    assert kin.ik(T, q_seed) is None


def _core(**kw) -> tuple[URControllerCore, FakeClock]:
    clock = FakeClock()
    core = URControllerCore(EmulatorConfig(**kw), clock=clock)
    return core, clock


def _run(core, clock, seconds):
    for _ in range(int(round(seconds / core.period))):
        clock.t += core.period
        core.tick()


SCRIPT = "# rtde_control\nreg_offset_int = 0\nreg_offset_float = 0\nsignal_ready\nrtde_cmd\n"


def test_core_program_starts_after_its_delay_with_the_installation_tcp():
    core, clock = _core(installation_tcp=(0.0, 0.0, 0.05, 0.0, 0.0, 0.0), start_delay_s=0.1)
    core.upload(SCRIPT)
    assert not core.program_running
    _run(core, clock, 0.2)
    assert core.program_running
    core.tcp = kin.pose_to_T([0.0, 0.0, 0.085, 0.0, 0.0, 0.0])  # a set_tcp
    core.upload(SCRIPT)  # a re-upload: the new program forgets it
    assert not core.program_running
    _run(core, clock, 0.2)
    assert core.program_running
    np.testing.assert_allclose(core.tcp[:3, 3], [0.0, 0.0, 0.05])


@pytest.mark.parametrize("profile", ["cb3", "e-series"])
def test_core_watchdog_stops_the_program_when_its_register_is_not_updated(profile):
    core, clock = _core(profile=profile, start_delay_s=0.0)
    core.upload(SCRIPT)
    _run(core, clock, 0.02)
    core.watchdogs["input_int_register_0"] = 10.0  # setWatchdog(10 Hz)
    for _ in range(50):  # updated every 50 ms: alive
        core.apply_inputs(["input_int_register_0"], [0])
        _run(core, clock, 0.05)
    assert core.program_running and core.stats["watchdog_stops"] == 0
    _run(core, clock, 0.2)  # not updated for 200 ms
    assert not core.program_running and core.stats["watchdog_stops"] == 1
    assert "RTDE watchdog" in core.stats["last_stop_reason"]


def test_core_protective_stop_unlock_waits_five_seconds_and_blocks_uploads():
    core, clock = _core(start_delay_s=0.0)
    core.upload(SCRIPT)
    _run(core, clock, 0.02)
    core.inject("protective_stop")
    assert not core.program_running
    _run(core, clock, 1.0)
    assert "until 5s" in core.unlock_protective_stop()
    core.upload(SCRIPT)
    _run(core, clock, 0.1)
    assert not core.program_running  # not started in a protective stop
    _run(core, clock, 4.5)
    assert core.unlock_protective_stop() == "Protective stop releasing"
    core.upload(SCRIPT)
    _run(core, clock, 0.1)
    assert core.program_running


# =========================================================================================
# The real ur_rtde client and the driver against the emulator process
# =========================================================================================

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")


def _cfg(host, **arm):
    from hardware.config import parse_config

    # a link timeout that a loaded 2-core test machine does not trip by scheduling alone
    toml = {"arm": dict(ARM_TOML["arm"], host=host, link_timeout_s=0.5, **arm)}
    return parse_config(toml).arm


def _flange_pose_for(cfg, p=(0.0, 0.0, 0.25)):
    from core.frames import transform_to_pose

    T_bed_mag = np.eye(4)
    T_bed_mag[:3, 3] = p
    T = np.linalg.inv(cfg.T_bed_base) @ T_bed_mag @ np.linalg.inv(cfg.T_flange_magnet)
    return tuple(transform_to_pose(T))


@pytest.fixture
def emulated():
    """``make(profile=..., **emulator)`` → (emulator, arm config); everything stopped after."""
    started: list[UREmulator] = []
    closers: list = []

    def make(profile="cb3", arm_cfg=None, **emu_kw):
        host = free_loopback_host()
        cfg = _cfg(host, **(arm_cfg or {}))
        emu = UREmulator(EmulatorConfig(host=host, profile=profile,
                                        initial_flange_pose=_flange_pose_for(cfg), **emu_kw))
        started.append(emu)
        emu.start()
        return emu, cfg

    make.closers = closers
    yield make
    for c in reversed(closers):
        c()
    for emu in started:
        emu.stop()


def _arm(emulated, **kw):
    from hardware.ur5 import UR5Arm

    emu, cfg = emulated(**kw)
    arm = UR5Arm(cfg)
    emulated.closers.append(arm.close)
    return emu, arm


def test_connect_sets_and_reads_back_the_tcp(emulated):
    from core.frames import pose_to_transform

    emu, arm = _arm(emulated)
    st = emu.stats()
    assert st["set_tcp"] >= 1 and st["get_tcp_offset"] >= 1 and st["programs_started"] == 1
    assert arm.counters["tcp_readbacks"] >= 1 and arm.counters["tcp_mismatches"] == 0
    assert arm.status().ok and arm.generation == "cb3"
    # the controller's TCP is the magnet: flange × T_flange_magnet, as the driver reports
    sh = emu.shared()
    T_flange = pose_to_transform(sh["flange_pose"])
    T_tcp = pose_to_transform(sh["tcp_pose"])
    np.testing.assert_allclose(T_flange @ arm.mount.T_flange_magnet, T_tcp, atol=1e-6)
    s = arm.state()
    np.testing.assert_allclose(s.p_actuator, [0.0, 0.0, 0.25], atol=1e-4)


def test_a_reupload_leaves_the_tcp_unset_until_the_driver_sets_it(emulated):
    """What the real client does (ur_rtde's reuploadScript) and what the driver adds."""
    emu, arm = _arm(emulated)
    ctrl = arm.control
    sets = emu.stats()["set_tcp"]
    assert ctrl.reuploadScript()
    wait_for_arm(lambda: emu.stats()["programs_started"] == 2, "the new program to start")
    wait_for_arm(ctrl.isProgramRunning, "the client to see the new program")
    # the new program runs with the installation's TCP (the flange), not the magnet
    assert np.allclose(ctrl.getTCPOffset(), [0.0] * 6, atol=1e-9)
    assert emu.stats()["set_tcp"] == sets
    # the driver recovers: re-upload, wait, set, read back
    arm.recover()
    from core.frames import poses_equal

    assert poses_equal(ctrl.getTCPOffset(), arm.mount.tcp_offset)
    assert emu.stats()["set_tcp"] > sets and arm.status().ok


def test_a_hold_between_servo_streams_does_not_stop_the_program(emulated):
    emu, arm = _arm(emulated)
    s = arm.state()
    p, x = np.asarray(s.p_actuator), np.asarray(s.axis)
    for k in range(20):  # a short stream, then servoStop (a pause)
        arm.servo(p + [0.0002 * k, 0.0, 0.0], x)
        time.sleep(0.01)
    arm.stop()
    # a hold of 15 watchdog periods (10 Hz), the operator looking at the screen; the
    # controller loop reads the state each tick, which feeds the watchdog
    n_ticks = 0
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end:
        assert arm.state().status.ok
        n_ticks += 1
        time.sleep(0.01)
    assert emu.stats()["watchdog_stops"] == 0 and emu.stats()["programs_started"] == 1
    arm.servo(p, x)  # Start again: the same program
    assert arm.status().ok and arm.counters["script_uploads"] == 0


def test_the_client_alone_starves_the_watchdog(emulated):
    """The first-day fault, with the plain client: a watchdog nobody feeds stops the script."""
    emu, cfg = emulated()
    ctrl = rtde_control.RTDEControlInterface(cfg.host, -1.0)
    try:
        assert ctrl.setWatchdog(10.0)
        wait_for_arm(lambda: emu.stats()["watchdog_stops"] == 1, "the watchdog to stop it")
        wait_for_arm(lambda: not ctrl.isProgramRunning(), "the client to see the stop")
        assert "RTDE watchdog" in emu.stats()["last_stop_reason"]
    finally:
        ctrl.disconnect()


def test_a_program_stop_is_a_fault_and_recover_restores_the_tcp(emulated):
    emu, arm = _arm(emulated)
    x = arm.state().axis
    emu.inject("program_stop")
    wait_for_arm(lambda: not arm.status().ok, "the driver to see the program stop")
    assert "program_stopped" in arm.status().faults
    with pytest.raises(DeviceFault, match="program_stopped"):
        arm.servo(arm.state().p_actuator, x)
    uploads, sets = emu.stats()["uploads"], emu.stats()["set_tcp"]
    arm.recover()
    assert arm.status().ok
    assert emu.stats()["uploads"] == uploads + 1 and emu.stats()["set_tcp"] > sets
    arm.servo(arm.state().p_actuator, x)


def test_a_protective_stop_stays_until_released(emulated):
    emu, arm = _arm(emulated)
    emu.inject("protective_stop")
    # the control and receive interfaces are two RTDE streams: "program not running" may
    # be seen a frame before the safety mode; wait for the safety mode itself
    wait_for_arm(lambda: arm.status().protective_stop, "the driver to see the protective stop")
    with pytest.raises(ProtectiveStop):
        arm.servo(arm.state().p_actuator, arm.state().axis)
    with pytest.raises(ProtectiveStop):
        arm.recover()  # Reset does not clear what the operator must clear
    emu.inject("release")
    wait_for_arm(lambda: not arm.status().protective_stop, "the release to be seen")
    arm.recover()
    assert arm.status().ok


def test_an_emergency_stop_is_seen(emulated):
    emu, arm = _arm(emulated)
    emu.inject("emergency_stop")
    wait_for_arm(lambda: arm.status().emergency_stop, "the driver to see the e-stop")
    with pytest.raises(EmergencyStop):
        arm.move_to([0.02, 0.0, 0.25], arm.state().axis)


def _dropped_link(emu, arm) -> None:
    """The link drops (the controller goes silent, sockets open): a fault, not a healthy
    reading; restored, the driver reconnects."""
    assert arm.status().ok
    emu.inject("link_drop")

    def lost():
        try:
            arm.status()
        except DeviceUnavailable:
            return True
        return False

    wait_for_arm(lost, "the driver to see the frozen link")
    assert arm.counters["link_losses"] >= 1
    with pytest.raises(DeviceUnavailable, match="link lost"):
        arm.servo([0.0, 0.0, 0.25], [1.0, 0.0, 0.0])
    emu.inject("link_restore")
    wait_for_arm(lambda: _recovered(arm), "the driver to recover the link")
    assert arm.status().ok


def _dropped_link_in_a_process(conn) -> None:
    """:func:`_dropped_link` in a process of its own (spawned): "ok" or the failure."""
    import traceback

    from hardware.ur5 import UR5Arm

    host = free_loopback_host()
    cfg = _cfg(host)
    emu = UREmulator(EmulatorConfig(host=host, profile="cb3",
                                    initial_flange_pose=_flange_pose_for(cfg))).start()
    arm = None
    try:
        arm = UR5Arm(cfg)
        _dropped_link(emu, arm)
        conn.send("ok")
    except BaseException:  # noqa: BLE001 - handed to the test
        conn.send(traceback.format_exc())
    finally:
        if arm is not None:
            arm.close()
        emu.stop()


#: attempts of the dropped-link scenario when ur_rtde itself crashes
LINK_ATTEMPTS = 3


def test_a_dropped_link_is_a_fault_not_a_healthy_reading():
    """In a process of its own: ur_rtde 1.6.5 itself sometimes crashes (SIGSEGV, or abort)
    in ``reconnect()`` or a new interface's constructor while the controller's server
    restarts — about 1 attempt in 15 on a loaded 2-core machine, with the driver's
    reconnection in place and at most one per ``arm.retry_delay_s``. A crash is printed
    and the scenario run again; any failure of the driver's own logic fails the test."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    crashes = []
    for _ in range(LINK_ATTEMPTS):
        mine, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_dropped_link_in_a_process, args=(child,))
        proc.start()
        child.close()
        try:
            answer = mine.recv() if mine.poll(180) else None
        except EOFError:  # it died without a word
            answer = None
        proc.join(60)
        if proc.is_alive():
            proc.kill()  # its own PID
            proc.join(10)
        if answer == "ok":
            print(f"dropped link recovered; ur_rtde crashes before: {crashes}")
            return
        if answer is not None:
            pytest.fail(f"the dropped-link scenario failed:\n{answer}")
        crashes.append(proc.exitcode)
        print(f"ur_rtde crashed in the dropped-link scenario (exit code {proc.exitcode})")
    pytest.fail(f"ur_rtde crashed in all {LINK_ATTEMPTS} attempts (exit codes {crashes})")


def _recovered(arm) -> bool:
    try:
        arm.recover()
    except (DeviceUnavailable, DeviceFault):
        return False
    return arm.status().ok


def test_taken_input_registers_are_refused_with_a_clear_error(emulated):
    from hardware.ur5 import UR5Arm

    emu, cfg = emulated(taken_registers=("input_int_register_0",))
    with pytest.raises(DeviceUnavailable, match="arm.host"):
        UR5Arm(cfg)


@pytest.mark.parametrize("arm_cfg, key", [({"frequency_hz": 500.0}, "arm.frequency_hz"),
                                          ({"servo_time_s": 0.01}, "arm.servo_time_s")])
def test_a_cb3_refuses_e_series_timing(emulated, arm_cfg, key):
    from hardware.ur5 import UR5Arm

    emu, cfg = emulated(profile="cb3", arm_cfg=arm_cfg)
    with pytest.raises(DeviceUnavailable, match=key):
        UR5Arm(cfg)
    assert emu.stats()["uploads"] == 0  # refused before anything was sent


def test_an_e_series_accepts_its_own_rate(emulated):
    emu, arm = _arm(emulated, profile="e-series",
                    arm_cfg={"frequency_hz": 500.0, "servo_time_s": 0.01})
    assert arm.generation == "e-series" and arm.status().ok


def test_move_to_arrives_with_the_magnet_not_the_flange(emulated):
    from core.frames import pose_to_transform

    emu, arm = _arm(emulated)
    target = np.array([0.03, -0.02, 0.27])
    axis = np.array([0.0, 1.0, 0.0])
    arm.move_to(target, axis)
    T_tcp = arm.mount.T_bed_base @ pose_to_transform(emu.shared()["tcp_pose"])
    np.testing.assert_allclose(T_tcp[:3, 3], target, atol=1e-3)
    T_flange = arm.mount.T_bed_base @ pose_to_transform(emu.shared()["flange_pose"])
    assert np.linalg.norm(T_flange[:3, 3] - target) > 0.05  # the flange is elsewhere


# =========================================================================================
# rrma-hw arm exercise (contract 16) against the emulator, faults injected mid-phase
# =========================================================================================


def _exercise_proc(tmp_path, host, *extra):
    import subprocess
    import sys

    cfg = tmp_path / "arm.toml"
    # link_timeout_s: a loaded 2-core test machine may hold either process up for 20 ms;
    # watchdog_hz 4 (250 ms, default 10): beside a browser test on the other worker a
    # process stalled > 100 ms once and the watchdog stopped the program mid-circle — the
    # hold of 1–1.5 s still shows that holding feeds it
    cfg.write_text(f'[arm]\nbackend = "ur5"\nhost = "{host}"\nconnect_retries = 1\n'
                   'link_timeout_s = 0.5\nwatchdog_hz = 4.0\n'
                   'base_in_bed = { position_m = [-0.5, 0.1, 0.02], rpy_deg = [0.0, 0.0, 90.0] }\n'
                   'magnet_in_flange = { position_m = [0.0, 0.0, 0.085], '
                   'motor_axis = [0.0, 0.0, 1.0], zero_dir = [1.0, 0.0, 0.0] }\n')
    out = tmp_path / "exercise.json"
    cmd = [sys.executable, "-m", "hardware.cli", "arm", "exercise", "--config", str(cfg),
           "--json", str(out), *extra]
    return subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True), out


def test_exercise_completes_against_the_emulator(emulated, tmp_path):
    import json

    emu, cfg = emulated()
    proc, out = _exercise_proc(tmp_path, cfg.host, "--hold-s", "1.5", "--duration-s", "1")
    with proc:
        _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    res = json.loads(out.read_text())
    assert res["ok"] is True and res["error"] is None
    assert [p["name"] for p in res["phases"]] == [
        "connect", "circle", "hold", "circle_again", "approach", "stop", "disconnect"]
    # the hold did not stop the program: one upload, one program, no watchdog stop
    st = emu.stats()
    assert st["watchdog_stops"] == 0 and st["programs_started"] == 1
    assert res["phases"][1]["ticks"] == 100 and res["phases"][4]["error_mm"] < 1.0


@pytest.mark.parametrize("fault, phase, words", [
    ("protective_stop", "circle", ("protective",)),
    ("link_drop", "hold", ("link lost",)),
    ("program_stop", "circle_again", ("program_stopped",)),
])
def test_exercise_reports_a_fault_in_one_line_and_exits_1(emulated, tmp_path, fault, phase,
                                                           words):
    import json

    emu, cfg = emulated()
    proc, out = _exercise_proc(tmp_path, cfg.host, "--hold-s", "1.0", "--duration-s", "1")
    with proc:  # the pipes closed, the process reaped, whatever happens
        try:
            # the phase has begun: servo commands counted by the controller (a circle
            # is 100 of them)
            begun = {"circle": 10, "hold": 100, "circle_again": 110}[phase]
            wait_for_arm(lambda: emu.stats()["servo_commands"] >= begun, f"phase {phase}", 120)
            emu.inject(fault)
            line = proc.stderr.readline()
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 1
    assert line.startswith("rrma-hw") and "arm" in line
    for w in words:
        assert w in line.lower() or w in line
    res = json.loads(out.read_text())
    assert res["ok"] is False and res["error"]
    assert res["failed_phase"] in ("circle", "hold", "circle_again")


def test_readbacks_report_what_the_controller_is_set_to(emulated):
    emu, arm = _arm(emulated, profile="e-series", arm_cfg={"servo_time_s": 0.01})
    rb = arm.readbacks()
    assert rb["generation"] == "e-series" and rb["polyscope"].startswith("5.")
    assert rb["tcp_is_magnet"] and rb["payload_kg"] == pytest.approx(1.6)
    assert rb["safety_mode"] == "normal" and rb["remote_control"] is True
    emu.set_speed_scaling(0.5)
    wait_for_arm(lambda: arm.readbacks()["speed_scaling"] == pytest.approx(0.5),
                "the speed scaling to be read back")


def test_an_e_series_in_local_control_is_refused_at_once_with_the_fix(emulated):
    from hardware.ur5 import UR5Arm

    emu, cfg = emulated(profile="e-series", remote_control=False,
                        arm_cfg={"servo_time_s": 0.01, "connect_retries": 3})
    with pytest.raises(DeviceUnavailable, match="Remote Control"):
        UR5Arm(cfg)
    # one try: the receive and the control interface; not retried (retrying cannot help)
    assert emu.stats()["rtde_connections"] <= 2
