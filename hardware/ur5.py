"""UR5 arm over RTDE (the ``ur_rtde`` package): carries the actuator magnet and its motor.

Frames (4×4 homogeneous, parent-from-child, as ``T_parent_child``):

* ``T_bed_base``      the robot base in the bed (world) frame, from the config
* ``T_flange_magnet`` the magnet frame in the flange frame: origin at the magnet
  centre, x̂ = the motor's rotation axis, ẑ = the magnet moment's direction at
  motor angle 0 (the motor turns the moment about +x̂: m̂ = Rx(φ) ẑ)

At connect the driver sets the robot's TCP to ``T_flange_magnet``, so every TCP
pose it sends or reads is the magnet frame in the robot base frame
(``[x, y, z, rx, ry, rz]``: m and an axis-angle rotation vector, rad).

An actuator pose the controller wants (magnet centre p_a, rotation axis ω̂_a,
bed frame) fixes the magnet frame up to a roll about ω̂_a. With
F = Rz(θaz) Ry(−θay) (eq. 5′: F x̂ = ω̂_a) the magnet frame is R = F Rx(roll), so
the moment at motor angle φ is F Rx(roll + φ) ẑ = m̂_a(θ_ax = φ + roll) of eq. (2):
θ_ax = motor_angle + roll. The roll is chosen to keep R closest (smallest
rotation) to the previous commanded frame, and reported in :class:`ArmState`.

Limits (workspace box in the bed frame, minimum magnet height above the bed,
reach of the flange from the base, linear and angular speed) are enforced by the
:class:`core.devices.Arm` base *before* anything is sent, as for every arm backend; a
violation raises :class:`LimitViolation` naming the value and the limit. Faults read
from the receive interface (protective stop, emergency stop, robot not running, program
stopped) raise on the next command.
"""

from __future__ import annotations

import importlib
import logging
import math
import re
import threading
import time

import numpy as np

from core.devices import (
    Arm,
    ArmState,
    ArmStatus,
    DeviceClosed,
    DeviceFault,
    DeviceUnavailable,
    EmergencyStop,
    ProtectiveStop,
)
from core.frames import poses_equal, roll_of, rotation_angle
from hardware.config import arm_limits
from hardware.ur5_mount import MagnetMount

log = logging.getLogger(__name__)

ROBOT_MODE_RUNNING = 7  # UR robot mode (RTDE robot_mode)
SAFETY_MODES = {
    1: "normal",
    2: "reduced",
    3: "protective_stop",
    4: "recovery",
    5: "safeguard_stop",
    6: "system_emergency_stop",
    7: "robot_emergency_stop",
    8: "violation",
    9: "fault",
    10: "validate_joint_id",
    11: "undefined_safety_mode",
    12: "automatic_mode_safeguard_stop",
    13: "system_three_position_enabling_stop",
}
_SAFETY_OK = {1, 2}


# --------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------


def _rtde_interface(module: str, cls: str, *args):
    """ur_rtde's ``module.cls(*args)``, imported only when a UR5 is configured."""
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise DeviceUnavailable(
            f"arm (ur5): the ur_rtde package ({module}) is not installed: {e}"
        ) from e
    return getattr(mod, cls)(*args)


def _default_control(host: str, frequency: float):
    return _rtde_interface("rtde_control", "RTDEControlInterface", host, frequency)


def _default_receive(host: str, frequency: float):
    return _rtde_interface("rtde_receive", "RTDEReceiveInterface", host, frequency)


def _default_dashboard(host: str):
    db = _rtde_interface("dashboard_client", "DashboardClient", host)
    db.connect()
    return db


#: controller generation → its control period (s): CB3 125 Hz, e-Series 500 Hz
CONTROLLER_PERIOD_S = {"cb3": 0.008, "e-series": 0.002}
#: reads of an unchanged RTDE timestamp (besides the first) before a link counts as lost
LINK_STALE_READS = 2
#: controller periods a program stop waits for the safety mode that may explain it
CAUSE_WAIT_FRAMES = 3
#: s, how often a call that waits for the script's acknowledgement checks the link
ACK_POLL_S = 0.005
#: s, the longest a disconnect may take (then the client is left to its own timeouts)
DISCONNECT_BUDGET_S = 2.0


def controller_generation(polyscope_version: str) -> str:
    """"cb3" or "e-series" from the dashboard's PolyScope version ("3.15.7.106331")."""
    m = re.search(r"(\d+)\.(\d+)", polyscope_version or "")
    if m is None:
        raise DeviceFault(f"arm (ur5): cannot read the PolyScope version from "
                          f"{polyscope_version!r}")
    return "cb3" if int(m.group(1)) < 5 else "e-series"


def check_timing(cfg, generation: str) -> None:
    """The configured RTDE rate and servo time against the controller's period."""
    period = CONTROLLER_PERIOD_S[generation]
    rate = 1.0 / period
    if cfg.frequency_hz > rate + 1e-9:
        raise DeviceUnavailable(
            f"arm.frequency_hz = {cfg.frequency_hz:g} exceeds the {generation} controller's "
            f"{rate:g} Hz: set it to {rate:g} or -1 (the controller's own rate)")
    n = cfg.servo_time_s / period
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        lo = max(1, math.floor(n)) * period
        raise DeviceUnavailable(
            f"arm.servo_time_s = {cfg.servo_time_s:g} s is not a multiple of the "
            f"{generation} controller's {period * 1e3:g} ms period: use {lo:g} s or "
            f"{lo + period:g} s")


class UR5Arm(Arm):
    """UR5 through ur_rtde.

    config            : :class:`hardware.config.ArmConfig` with the limits attached
                        (``config.limits``: :class:`hardware.config.LimitsConfig`)
    control_factory   : ``(host, frequency) -> RTDEControlInterface``-like (default: ur_rtde)
    receive_factory   : ``(host, frequency) -> RTDEReceiveInterface``-like (default: ur_rtde)
    dashboard_factory : ``host -> DashboardClient``-like, connected (default: ur_rtde's)
    clock, sleep      : time source and sleep (s) for the speed check, the retries and the
                        waits (program start, asynchronous moves)

    The driver keeps the control script alive and its TCP right:

    * the RTDE watchdog (``arm.watchdog_hz``) is fed on every call while connected —
      every ``servo`` (its data package updates the watched register), every
      :meth:`state` / :meth:`status` between them (the controller reads the state each
      tick, holds included), every poll of an approach move (asynchronous ``moveL``);
    * after any (re)upload: wait until the program runs, ``setTcp``, read it back with
      ``getTCPOffset`` and refuse to move until it equals ``T_flange_magnet``;
    * a link loss (``isConnected()`` false, or the RTDE timestamp not advancing for
      ``arm.link_timeout_s``) is a :class:`DeviceUnavailable` fault; after any fault the
      arm moves again only after :meth:`recover` (the controller's Reset) or an
      approach ``move_to``, both of which re-upload and re-verify.
    """

    def __init__(self, config, control_factory=None, receive_factory=None, *,
                 dashboard_factory=None, limits=None, clock=time.monotonic, sleep=time.sleep):

        lim_cfg = limits if limits is not None else config.limits
        super().__init__(arm_limits(lim_cfg, config))
        #: m/s², deceleration of stops and the moveL acceleration cap (limits.arm_max_accel)
        self.accel_limit_m_s2 = float(lim_cfg.arm_max_accel_m_s2)
        self.config = config
        self._clock = clock
        self._sleep = sleep
        #: bed → base → flange → magnet, and the roll kept from pose to pose
        self.mount = MagnetMount(config.T_bed_base, config.T_flange_magnet)
        self._control_factory = control_factory or _default_control
        self._receive_factory = receive_factory or _default_receive
        self._dashboard_factory = dashboard_factory or _default_dashboard
        self.control = None
        self.receive = None
        self.dashboard = None
        self.generation = ""  # "cb3" / "e-series", from the dashboard at connect
        self.polyscope_version = ""
        self._streaming = False
        self._watchdog_set = False
        self._servoed = False  # a servo fed the watchdog since the last state read
        self._ready = False  # program running with the TCP verified since the last fault
        self._last_ts: float | None = None
        self._last_ts_clock = 0.0
        self._same_ts_reads = 0
        self._stuck: str | None = None  # a client call left blocked on a lost link
        #: what happened on this connection (the emulated session's measurements)
        self.counters = {"script_uploads": 0, "tcp_readbacks": 0, "tcp_mismatches": 0,
                         "watchdog_kicks": 0, "link_losses": 0, "recoveries": 0,
                         "reconnects_in_place": 0}
        self._next_reconnect = -math.inf  # (the arm's clock) no reconnection before this
        self._connect()

    # -- connection ------------------------------------------------------------
    def _connect(self) -> None:
        cfg = self.config
        tries = max(1, int(cfg.connect_retries))
        last: BaseException | None = None
        for attempt in range(1, tries + 1):
            try:
                self.dashboard = self._dashboard_factory(cfg.host)
                self.polyscope_version = str(self.dashboard.polyscopeVersion())
                self.generation = controller_generation(self.polyscope_version)
                check_timing(cfg, self.generation)
                self.receive = self._receive_factory(cfg.host, cfg.frequency_hz)
                self.control = self._control_factory(cfg.host, cfg.frequency_hz)
                break
            except DeviceUnavailable:
                self._disconnect_quietly()
                raise
            except Exception as e:  # noqa: BLE001 - ur_rtde raises RuntimeError
                last = e
                self._disconnect_quietly()
                if "remote control" in str(e).lower():  # retrying cannot help
                    raise DeviceUnavailable(
                        f"arm (ur5 at {cfg.host}): the robot is in Local Control: switch the "
                        "teach pendant to Remote Control (e-Series: the icon at the top "
                        f"right), then connect again ({e})") from e
                if attempt < tries:
                    self._sleep(cfg.retry_delay_s)
        else:
            raise DeviceUnavailable(
                f"arm (ur5): cannot connect to arm.host={cfg.host!r} (RTDE at "
                f"{cfg.frequency_hz} Hz) after {tries} tries "
                f"(arm.connect_retries={cfg.connect_retries}): {last}"
            )
        try:
            self._start_program(reupload=False)
        except BaseException:
            self._disconnect_quietly()
            raise
        self.mount.adopt(self._actual_T_bed_magnet())

    def _start_program(self, reupload: bool) -> None:
        """(Re)upload the control script if asked or not running, wait until it runs, set
        the TCP and verify it by reading it back; raise :class:`DeviceFault` otherwise."""
        cfg, c = self.config, self.control
        self._ready = False
        self._streaming = False
        self._watchdog_set = False
        if reupload or not c.isProgramRunning():
            self.counters["script_uploads"] += 1
            if self._ack("reuploadScript") is False:
                raise DeviceFault(f"arm (ur5 at {cfg.host}): the control script upload failed")
        deadline = self._clock() + cfg.program_start_timeout_s
        while not c.isProgramRunning():
            self._raise_on_fault(self._read_status(), "program start")
            if self._clock() > deadline:
                raise DeviceFault(
                    f"arm (ur5 at {cfg.host}): the control script is not running "
                    f"{cfg.program_start_timeout_s:g} s after the upload "
                    f"(arm.program_start_timeout_s)")
            self._sleep(0.01)
        want = self.mount.tcp_offset
        got: list[float] | None = None
        for _ in range(3):
            if self._ack("setTcp", want) is not False:
                got = [float(v) for v in self._ack("getTCPOffset")]
                self.counters["tcp_readbacks"] += 1
                if poses_equal(got, want):
                    self._ready = True
                    self._last_ts = None
                    return
                self.counters["tcp_mismatches"] += 1
            self._sleep(0.02)
        raise DeviceFault(
            f"arm (ur5 at {cfg.host}): the TCP could not be set — wanted {want} "
            f"(T_flange_magnet), the controller reports {got}: refusing to move")

    def readbacks(self) -> dict:
        """What the controller says it is set to (``rrma-hw check``): the TCP offset (and
        whether it equals T_flange_magnet), payload (kg), speed scaling (the pendant's
        slider, 0–1), safety mode, remote control (e-Series; a CB3 has none), versions."""
        self._ensure_open()
        r = self.receive
        tcp = [float(v) for v in self._ack("getTCPOffset")]
        safety = int(r.getSafetyMode())
        out = {
            "polyscope": self.polyscope_version, "generation": self.generation,
            "tcp_offset": tcp, "tcp_is_magnet": poses_equal(tcp, self.mount.tcp_offset),
            "payload_kg": float(r.getPayload()), "speed_scaling": float(r.getSpeedScaling()),
            "safety_mode": SAFETY_MODES.get(safety, f"safety_mode_{safety}"),
            "remote_control": None,
        }
        if self.generation == "e-series" and self.dashboard is not None:
            try:
                out["remote_control"] = bool(self.dashboard.isInRemoteControl())
            except Exception as e:  # noqa: BLE001 - reported, not fatal
                out["remote_control"] = f"unreadable: {e}"
        return out

    def recover(self) -> None:
        """After a fault (the controller's Reset): reconnect a lost link, clear nothing the
        operator must clear (a protective or emergency stop stays a fault), re-upload the
        script and verify the TCP."""
        self._ensure_open()
        self.counters["recoveries"] += 1
        if self._stuck is not None or not self._link_up():
            # one reconnection per arm.retry_delay_s, however often Reset is pressed: a
            # client library torn down and rebuilt while the controller's server restarts
            # can crash (ur_rtde 1.6, seen against the emulator on a loaded machine)
            now = self._clock()
            if now < self._next_reconnect:
                raise DeviceUnavailable(
                    f"arm (ur5 at {self.config.host}): reconnecting: the next attempt in "
                    f"{self._next_reconnect - now:.1f} s (arm.retry_delay_s)")
            self._next_reconnect = now + self.config.retry_delay_s
            if self._stuck is None and self._reconnect_in_place():
                return
            self._disconnect_quietly()
            self._connect()
            return
        self._raise_on_fault(self._status_only(), "recover")
        self._start_program(reupload=not self.control.isProgramRunning())

    def _reconnect_in_place(self) -> bool:
        """A lost link, the interfaces intact (no call blocked in them): reconnect them with
        ur_rtde's own ``reconnect()`` (its control interface may have done so by itself),
        then restart the script and verify the TCP. New interfaces beside the old ones
        would find the controller's input registers taken by the old one's own
        reconnection (ur_rtde 1.6 reconnects a dropped control interface in its receive
        thread). False if that did not work (the caller rebuilds the interfaces)."""
        r, c = self.receive, self.control
        if r is None or c is None:
            return False
        try:
            for itf in (r, c):
                if not itf.isConnected() and itf.reconnect() is False:
                    return False
            if not self._link_up():
                return False
            self._last_ts = None  # the controller's clock starts afresh
            self._start_program(reupload=not c.isProgramRunning())
        except (DeviceUnavailable, DeviceFault):
            raise
        except Exception as e:  # noqa: BLE001 - ur_rtde raises RuntimeError: rebuild
            log.info("arm (ur5 at %s): reconnecting in place failed (%s): new interfaces",
                     self.config.host, e)
            return False
        self.counters["reconnects_in_place"] += 1
        return True

    def _disconnect_quietly(self) -> None:
        """Disconnect every interface, at most DISCONNECT_BUDGET_S in all (a client
        blocked on a lost link may not let go: it is left to ur_rtde's own timeout)."""
        itfs = [i for i in (self.control, self.receive, self.dashboard) if i is not None]

        def run():
            for itf in itfs:
                try:
                    itf.disconnect()
                except Exception:  # noqa: BLE001 - best effort
                    pass

        if itfs:
            t = threading.Thread(target=run, daemon=True, name="ur5-disconnect")
            t.start()
            t.join(DISCONNECT_BUDGET_S)
        self.control = self.receive = self.dashboard = None
        self._ready = False
        self._stuck = None

    # -- conversion --------------------------------------------------------------
    def _actual_T_bed_magnet(self) -> np.ndarray:
        return self.mount.magnet_in_bed(self.receive.getActualTCPPose())

    # -- limits (checked by the Arm base; here only what the UR5 adds) -------------
    def _reach_point(self, p_actuator: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """The flange (bed frame, m): the UR5's reach limits the flange, not the magnet."""
        return self.mount.flange_point(p_actuator, axis)

    # -- faults -------------------------------------------------------------------
    def _link_up(self) -> bool:
        r, c = self.receive, self.control
        if r is None or c is None:
            return False
        try:
            return bool(r.isConnected()) and bool(c.isConnected())
        except Exception:  # noqa: BLE001 - a client in a broken state is a lost link
            return False

    def _check_link(self) -> None:
        """Raise :class:`DeviceUnavailable` when the link is gone: the client says so, or the
        controller's timestamp has not advanced for ``arm.link_timeout_s``."""
        cfg = self.config
        if not self._link_up():
            self._lost("the RTDE client reports the connection closed")
        ts = float(self.receive.getTimestamp())
        now = self._clock()
        if self._last_ts is None or ts != self._last_ts:
            self._last_ts, self._last_ts_clock = ts, now
            self._same_ts_reads = 0
            return
        self._same_ts_reads += 1
        # frozen for link_timeout_s, seen so by at least LINK_STALE_READS reads (one late
        # read of ours after a pause of our own thread is not a frozen controller)
        if now - self._last_ts_clock > cfg.link_timeout_s and \
                self._same_ts_reads >= LINK_STALE_READS:
            self._lost(f"the controller's RTDE timestamp has not advanced for "
                       f"{(now - self._last_ts_clock) * 1e3:.0f} ms "
                       f"(arm.link_timeout_s = {cfg.link_timeout_s:g})")

    def _lost(self, why: str):
        self._ready = False
        self._streaming = False
        self.counters["link_losses"] += 1
        raise DeviceUnavailable(f"arm (ur5 at {self.config.host}): link lost: {why}")

    def _status_only(self) -> ArmStatus:
        r = self.receive
        prot = bool(r.isProtectiveStopped())
        estop = bool(r.isEmergencyStopped())
        mode = int(r.getRobotMode())
        safety = int(r.getSafetyMode())
        running = bool(self.control.isProgramRunning())
        faults = []
        if prot:
            faults.append("protective_stop")
        if estop:
            faults.append("emergency_stop")
        if safety not in _SAFETY_OK:
            name = SAFETY_MODES.get(safety, f"safety_mode_{safety}")
            if name not in faults:
                faults.append(name)
        if mode != ROBOT_MODE_RUNNING:
            faults.append(f"robot_mode_{mode}")
        if not running:
            faults.append("program_stopped")
        elif not self._ready:
            faults.append("tcp_not_verified")
        return ArmStatus(
            ok=not faults,
            protective_stop=prot or safety == 3,
            emergency_stop=estop or safety in (6, 7),
            program_running=running,
            faults=tuple(faults),
        )

    def _read_status(self) -> ArmStatus:
        self._check_link()
        st = self._status_only()
        if st.faults == ("program_stopped",) and self._ready:
            # the program just stopped: the control interface's RTDE stream may show it a
            # frame before the receive interface's shows the safety stop that caused it
            for _ in range(CAUSE_WAIT_FRAMES):
                self._sleep(CONTROLLER_PERIOD_S.get(self.generation, 0.008))
                st = self._status_only()
                if st.protective_stop or st.emergency_stop or st.ok:
                    break
        if not st.ok:
            self._ready = self._ready and st.faults == ("tcp_not_verified",)
            self._streaming = False
        return st

    def _raise_on_fault(self, status: ArmStatus, phase: str = "") -> None:
        where = f"arm (ur5 at {self.config.host})" + (f", {phase}" if phase else "")
        if status.emergency_stop:
            raise EmergencyStop(f"{where}: emergency stop ({', '.join(status.faults)})")
        if status.protective_stop:
            raise ProtectiveStop(f"{where}: protective stop ({', '.join(status.faults)})")
        if status.ok:
            return
        if phase in ("program start", "recover") and set(status.faults) <= {
                "program_stopped", "tcp_not_verified"}:
            return  # what waiting for (or recovering to) a program start looks like
        raise DeviceFault(f"{where}: {', '.join(status.faults)}")

    def _ensure_open(self) -> None:
        if self.closed or self.control is None:
            raise DeviceClosed("arm (ur5): driver is closed")

    def _ack(self, name: str, *args):
        """A control-interface call that waits for the script's acknowledgement (ur_rtde
        waits up to 300 s for it: a silent controller would hang us). Run in a thread
        (ur_rtde releases the GIL) while the link is watched; a link that freezes meanwhile
        is a :class:`DeviceUnavailable` now, the call left behind (the interface is not
        used again: :meth:`recover` reconnects)."""
        if self._stuck is not None:
            raise DeviceUnavailable(
                f"arm (ur5 at {self.config.host}): {self._stuck} is still blocked on the lost "
                "link; Reset reconnects")
        fn = getattr(self.control, name)
        box: list = []

        def call():
            try:
                box.append((True, fn(*args)))
            except BaseException as e:  # noqa: BLE001 - handed to the caller
                box.append((False, e))

        t = threading.Thread(target=call, daemon=True, name=f"ur5-{name}")
        t.start()
        while True:
            t.join(ACK_POLL_S)
            if box:
                ok, val = box[0]
                if ok:
                    return val
                raise val
            try:
                self._check_link()
            except DeviceUnavailable as e:
                self._stuck = name
                raise DeviceUnavailable(f"{e} (during {name}; the call is abandoned)") from e

    def _check_ready(self) -> None:
        self._raise_on_fault(self._read_status())

    def _kick(self) -> None:
        """Feed the RTDE watchdog (a data package on the watched register)."""
        if self._watchdog_set and self.control is not None:
            if self.control.kickWatchdog() is False:
                self._raise_on_fault(self._read_status(), "watchdog")
                raise DeviceFault(f"arm (ur5 at {self.config.host}): kickWatchdog failed")
            self.counters["watchdog_kicks"] += 1

    def move_to(self, p_actuator, axis, speed: float | None = None) -> None:
        """As :meth:`Arm.move_to`; a control script that is not running (ended by a stop, a
        watchdog, a reconnect) is restarted and its TCP verified first; a protective or
        emergency stop stays a fault."""
        self._ensure_open()
        st = self._read_status()
        if not self._ready and not (st.protective_stop or st.emergency_stop):
            self._start_program(reupload=not st.program_running)
        super().move_to(p_actuator, axis, speed)

    def _now(self) -> float:
        return self._clock()

    def default_move_speed(self) -> float:
        return self.config.move_speed_m_s

    # -- interface -----------------------------------------------------------------
    def _move_to(self, p_actuator: np.ndarray, axis: np.ndarray, speed: float) -> None:
        """An asynchronous ``moveL`` to the actuator pose (bed frame) at ``speed`` m/s,
        polled each controller period (watchdog fed, faults and the link checked) until the
        TCP is on the target."""
        cfg = self.config
        acc = min(cfg.move_accel_m_s2, self.accel_limit_m_s2)
        T, roll = self.mount.target(p_actuator, axis)
        if self._streaming:
            if self._ack("servoStop", self.accel_limit_m_s2 * 4) is False:
                self._raise_on_fault(self._read_status(), "servoStop")
            self._streaming = False
        self._ensure_watchdog()
        pose = self.mount.tcp_target(T)
        T_now = self._actual_T_bed_magnet()
        dist = float(np.linalg.norm(T[:3, 3] - T_now[:3, 3]))
        budget = 2.0 * (dist / speed + speed / acc) + cfg.program_start_timeout_s
        if self._ack("moveL", pose, speed, acc, True) is False:
            self._raise_on_fault(self._read_status(), "moveL")
            raise DeviceFault(f"arm (ur5 at {cfg.host}): moveL was not executed")
        t0 = self._clock()
        period = cfg.servo_time_s
        while True:
            self._sleep(period)
            self._raise_on_fault(self._read_status(), "moveL")
            self._kick()
            running = self.control.getAsyncOperationProgress() >= 0
            T_now = self._actual_T_bed_magnet()
            err = float(np.linalg.norm(T_now[:3, 3] - T[:3, 3]))
            ang = rotation_angle(T_now[:3, :3], T[:3, :3])
            if not running and err < 1e-3 and ang < 1e-2:
                break
            if self._clock() - t0 > budget:
                self._ack("stopL", self.accel_limit_m_s2 * 4)
                raise DeviceFault(
                    f"arm (ur5 at {cfg.host}): moveL did not reach its target in "
                    f"{budget:.1f} s ({err * 1e3:.1f} mm, {math.degrees(ang):.1f}° away)")
        self.mount.remember(T, roll)

    def _ensure_watchdog(self) -> None:
        cfg = self.config
        if cfg.watchdog_hz > 0 and not self._watchdog_set:
            if self._ack("setWatchdog", cfg.watchdog_hz) is False:
                self._raise_on_fault(self._read_status(), "setWatchdog")
                raise DeviceFault(f"arm (ur5 at {cfg.host}): setWatchdog failed")
            self._watchdog_set = True

    def _servo(self, p_actuator: np.ndarray, axis: np.ndarray) -> None:
        """Stream one ``servoL`` target (call at the controller rate)."""
        cfg = self.config
        T, roll = self.mount.target(p_actuator, axis)
        self._ensure_watchdog()
        ok = self.control.servoL(
            self.mount.tcp_target(T),
            0.0,
            0.0,
            cfg.servo_time_s,
            cfg.lookahead_time_s,
            cfg.gain,
        )
        if ok is False:
            self._streaming = False
            self._raise_on_fault(self._read_status(), "servoL")
            raise DeviceFault(f"arm (ur5 at {cfg.host}): servoL was not accepted")
        self._streaming = True
        self._servoed = True
        self.mount.remember(T, roll)

    def _feed(self) -> None:
        """Between servos (holds, idle): keep the watchdog fed."""
        if self._servoed:
            self._servoed = False
            return
        if self._ready:
            self._kick()

    def state(self) -> ArmState:
        self._ensure_open()
        st = self._read_status()
        self._feed()
        T = self._actual_T_bed_magnet()
        axis, roll = roll_of(T[:3, :3])
        return ArmState(self._clock(), T[:3, 3].copy(), axis, roll, st)

    def status(self) -> ArmStatus:
        self._ensure_open()
        st = self._read_status()
        self._feed()
        return st

    def _stop(self) -> None:
        """Decelerate now (``servoStop`` while streaming, else ``stopL``); the watchdog
        stays set and is fed by the state reads that follow."""
        if self.control is None:
            return
        dec = self.accel_limit_m_s2 * 4
        if self._streaming:
            self._streaming = False
            ok = self._ack("servoStop", dec)
        else:
            ok = self._ack("stopL", dec)
        if ok is False and self._link_up() and self.control.isProgramRunning():
            raise DeviceFault(f"arm (ur5 at {self.config.host}): the stop was not accepted")

    @property
    def roll(self) -> float:
        """Roll (rad) of the last commanded pose: θ_ax = motor_angle + roll."""
        return self.mount.roll

    def _shutdown(self) -> None:
        try:
            self._stop()
        except Exception:  # noqa: BLE001 - close() must never raise
            pass
        try:
            if self.control is not None:
                self.control.stopScript()
        except Exception:  # noqa: BLE001
            pass
        self._disconnect_quietly()
