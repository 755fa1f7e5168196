"""The :class:`Controller`: command channel, state machine and the tick (see the
package doc); its parts live beside it (config, limiter, observables, motor_drive)."""

from __future__ import annotations

import logging
import math
import queue
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from core import actuation
from core.control_types import (
    WARNING_CODES,
    Command,
    CommandKind,
    ControllerState,
    OperatorParams,
    Snapshot,
)
from core.controller.actuator_history import ActuatorHistory
from core.controller.alarms import TwistAlarm
from core.controller.autopilot import Autopilot, Observation, moment_lag, operator_ranges
from core.controller.config import ControllerConfig, apply_changes, validate_params
from core.controller.limiter import PoseLimiter
from core.controller.manoeuvre import CalibrationManoeuvre
from core.controller.motor_drive import MotorDrive
from core.controller.observables import Heading, PositionFilter, Progress
from core.devices import (
    Arm,
    ArmState,
    DeviceTimeout,
    EmergencyStop,
    LimitViolation,
    MagnetometerArray,
    Motor,
)
from core.geometry import angle_between, unit
from core.schedules import Mode, ScheduleParams
from core.types import CapsuleEstimate, MagFrame

log = logging.getLogger(__name__)

S = ControllerState
_ACTIVE = (S.ACQUIRING, S.PROPELLING, S.PAUSED)
_LATCHED = (S.FAULT, S.ESTOP)
_COS_POSE_CACHE = math.cos(1e-3)
#: device methods that make something move: never sent while FAULT or ESTOP is latched
_MOTION_COMMANDS = frozenset({"servo", "move_to", "run", "set_position", "set_speed"})


class Subscribers:
    """Callbacks called from the loop thread; one failing never breaks the loop."""

    def __init__(self) -> None:
        self._callbacks: list[Callable[..., object]] = []

    def add(self, callback: Callable[..., object]) -> Callable[[], None]:
        self._callbacks.append(callback)

        def unsubscribe() -> None:
            if callback in self._callbacks:
                self._callbacks.remove(callback)

        return unsubscribe

    def __bool__(self) -> bool:
        return bool(self._callbacks)

    def notify(self, *args) -> None:
        for cb in list(self._callbacks):
            try:
                cb(*args)
            except Exception:  # a subscriber must not break the loop (it is logged)
                log.exception("controller subscriber failed")


class FrameWatchdog:
    """Fresh-frame detection and the sensor watchdog (``watchdog_timeout``, in ticks)."""

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.last_seq: int | None = None
        self.last_t: float | None = None
        self._gap_from: float | None = None  # the frame time the next gap counts from
        self.stale_ticks = 0

    def rearm(self) -> None:
        """After Reset: the gap since the last frame before the fault does not count."""
        self.stale_ticks = 0
        self._gap_from = None

    def fresh(self, frame: MagFrame | None) -> bool:
        return (frame is not None
                and (self.last_seq is None or frame.seq != self.last_seq)
                and (self.last_t is None or frame.t > self.last_t))

    def accept(self, frame: MagFrame, passed_over: int = 0) -> str | None:
        """Take a fresh frame; the fault text if it came after a gap over the watchdog.

        ``passed_over``: frames the array received since the last one taken but passed
        over for this newer one (the loop was late: a long tick) — the stream had no gap,
        its frames are ``passed_over + 1`` intervals over the time since the last."""
        cfg = self.config
        gap = frame.t - self._gap_from if self._gap_from is not None else 0.0
        gap /= 1 + max(int(passed_over), 0)
        self.last_seq, self.last_t = frame.seq, frame.t
        self._gap_from = frame.t
        self.stale_ticks = 0
        if gap > cfg.watchdog_timeout + 1e-9:
            return (f"sensor stream gap {gap * 1e3:.0f} ms > watchdog "
                    f"{cfg.watchdog_timeout * 1e3:.0f} ms")
        return None

    def missed(self) -> str | None:
        """No fresh frame this tick; the fault text once the watchdog has run out."""
        cfg = self.config
        self.stale_ticks += 1
        if self.stale_ticks * cfg.period >= cfg.watchdog_timeout - 1e-9:
            return (f"sensor stream stalled: no fresh frame for {self.stale_ticks} ticks "
                    f"(watchdog {cfg.watchdog_timeout * 1e3:.0f} ms)")
        return None


class Controller:
    """The SMAL loop over one arm, one motor and one magnetometer array (package doc).

    ``localizer`` needs ``update(frame, actuator_position=..., actuator_moment=...)``
    → :class:`CapsuleEstimate` (``core.localization.Localizer``). ``clock`` (s) is
    used only to measure the loop rate; control depends on frame times only, so a
    simulated run is deterministic.

    A frame that carries ``t_host`` (a linked array: sampled before this tick reads it)
    is fitted with the actuator's state at that moment, interpolated between the states
    the ticks read (``core.controller.actuator_history``); a frame without it, with this
    tick's state.
    """

    def __init__(self, arm: Arm, motor: Motor, array: MagnetometerArray, localizer,
                 config: ControllerConfig | None = None, params: OperatorParams | None = None,
                 clock: Callable[[], float] | None = None):
        self.arm, self.motor, self.array, self.localizer = arm, motor, array, localizer
        self._superseded = 0  # the array's count of frames passed over, as last seen
        self.config = (config or ControllerConfig()).validated()
        self.params = validate_params(params or OperatorParams(), self.config)
        self.clock = clock or time.perf_counter
        self._commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._subscribers, self._frame_subscribers = Subscribers(), Subscribers()
        self._command_subscribers = Subscribers()
        self.state, self.reason = S.IDLE, ""
        self._tick, self._t = 0, 0.0
        self._watchdog = FrameWatchdog(self.config)
        self._lost_ticks = self._ok_run = 0
        self._holding = False
        self._estimate: CapsuleEstimate | None = None
        self._heading = Heading(self.config)
        self._position = PositionFilter(self.config)
        self._progress = Progress(self.config)
        self._twist = TwistAlarm(self.config)  # the net-roll alarm's action (alarms.py)
        cfg = self.config  # mode Auto's decisions (autopilot.py), within validate_params' ranges
        self._auto = Autopilot(operator_ranges(cfg.min_distance, cfg.max_distance,
                                               cfg.motor_max_speed))
        self._auto_events: list[str] = []
        self._field_inputs: tuple[np.ndarray, np.ndarray] | None = None  # p_a, m_a of the frame
        self._drive = MotorDrive(self.config, lambda m, *a: self._call(self.motor, m, *a))
        self._history = ActuatorHistory()  # for frames sampled before the tick reads them
        #: the clock of MagFrame.t_host (time.monotonic; a test may replace it)
        self.host_clock: Callable[[], float] = time.monotonic
        self.frame_lag_s = 0.0  # s, the last localized frame's age at this tick's read
        self._manoeuvre = CalibrationManoeuvre(self.config)
        self._manoeuvre_done = False
        self._limiter: PoseLimiter | None = None
        self._forces: dict = {}
        self._pose_cache: tuple | None = None
        self._arm_state: ArmState | None = None
        self._pose: actuation.ActuatorPose | None = None
        self._phase, self._phase_t0 = "", 0.0
        self._warnings: list[str] = []
        self._warning_codes: list[str] = []  # WARNING_CODES, one per warning
        self._events: deque[tuple[str, dict]] = deque(maxlen=10000)
        self._last_clock: float | None = None
        self._loop_hz = 0.0
        self._snapshot: Snapshot | None = None
        self.last_frame_fresh = False  # whether the last tick had a fresh frame

    # ------------------------------------------------------------------ API
    def submit(self, cmd: Command) -> None:
        """Queue a command (thread-safe); it takes effect at the next tick.

        SET_PARAMS is checked here against the current parameters so a GUI gets
        the ValueError at once; it is applied (and re-checked) in the loop.
        """
        if not isinstance(cmd, Command):
            raise TypeError(f"cmd must be a Command, got {type(cmd).__name__}")
        if cmd.kind == CommandKind.SET_PARAMS:
            apply_changes(self.params, cmd.params, self.config)
        elif cmd.kind == CommandKind.AUTOPILOT:
            self._auto.check_command(cmd.params)
        self._commands.put(cmd)

    def subscribe(self, callback: Callable[[Snapshot], object]) -> Callable[[], None]:
        """Call ``callback(snapshot)`` after every tick, from the loop thread (keep it cheap).

        Returns a function that unsubscribes.
        """
        return self._subscribers.add(callback)

    def subscribe_frames(self, callback: Callable[..., object]) -> Callable[[], None]:
        """Call ``callback(frame, actuator_position, actuator_moment)`` for every fresh frame."""
        return self._frame_subscribers.add(callback)

    def subscribe_commands(self, callback: Callable[[Command], object]) -> Callable[[], None]:
        """Call ``callback(command)`` for every command, when the loop applies it."""
        return self._command_subscribers.add(callback)

    @property
    def snapshot(self) -> Snapshot | None:
        """The latest published snapshot (None before the first tick)."""
        return self._snapshot

    @property
    def heading(self) -> np.ndarray:
        """ω̂_dc in use (3,) unit."""
        return self._heading.value

    @property
    def heading_status(self) -> str:
        """``"assumed"`` (the operator's initial heading: the axis not observed yet),
        ``"observed"`` or ``"held"`` (see :class:`~core.controller.observables.Heading`)."""
        return self._heading.status

    def pop_events(self) -> list[tuple[str, dict]]:
        """State changes and commands since the last call: [(kind, details)] (for recording)."""
        ev = list(self._events)
        self._events.clear()
        return ev

    def device_fault(self, source: str, error: BaseException) -> None:
        """A device failed outside the tick (e.g. the simulated world's step in a runner):
        a latched FAULT (an EmergencyStop: ESTOP) naming ``source`` and the error, the
        devices stopped. Call from the loop thread; Reset clears it once the device is back."""
        text = f"{source}: {type(error).__name__}: {error}"
        if isinstance(error, EmergencyStop):
            self.safe_stop(text, S.ESTOP)
        else:
            self._fault(text)

    def emergency_stop_now(self, client: str = "local") -> None:
        """Emergency stop from the caller's thread, straight to the devices: for when the
        loop thread is not running (a display that sees no fresh snapshot). The ESTOP
        command is queued too, so a loop that is alive records it at its next tick."""
        self._commands.put(Command(CommandKind.ESTOP, client=client))
        self.safe_stop(f"emergency stop by {client} (sent to the devices directly)", S.ESTOP)

    def safe_stop(self, reason: str, state: ControllerState = S.FAULT) -> None:
        """Arm stopped, motor stopped (each whatever the other does; the arm first),
        state FAULT (or ESTOP), latched until Reset."""
        for dev in (self.arm, self.motor):
            try:
                dev.stop()
            except Exception as e:  # the device may be the one that failed
                log.warning("safe_stop: %s.stop() failed: %s", dev.name, e)
        self._drive.hold()
        if self.state not in _LATCHED or state == S.ESTOP:
            self._set_state(state, reason)

    # --------------------------------------------------------------- the tick
    def tick(self, frame: MagFrame | None = None) -> Snapshot:
        """One control tick (see package doc); returns the published snapshot."""
        self._warnings = []
        self._warning_codes = []
        self._auto_events = []
        self._measure_rate()
        if frame is None:
            frame = self._read_frame()
        t0 = time.perf_counter()
        self._tick += 1
        was_latched = self.state in _LATCHED
        self._drain_commands()
        fresh = self.last_frame_fresh = self._take_frame(frame)
        self._read_feedback()
        m0 = self.host_clock()
        self._motor_step()
        self._record_actuator(m0, self.host_clock())
        # a tick that has just latched a fault publishes it at once: localization (a global
        # search after a lost track costs tens of ms) waits for the next tick
        just_latched = self.state in _LATCHED and not was_latched
        if (fresh and not just_latched and self._arm_state is not None
                and self._drive.deg is not None):
            self._localize(frame)  # type: ignore[arg-type]
        est = self._estimate if fresh else None
        ok = est is not None and bool(est.ok)
        self._count_localization(fresh, ok)
        if fresh and self._auto_active():
            std = float(est.position_std_m) if ok and est is not None else math.nan
            self._auto.note_frame(self._t, ok, std)
        if ok:
            self._update_observables(est)  # type: ignore[arg-type]
        self._run_state_machine()
        return self._publish(t0)

    def _warn(self, code: str, text: str) -> None:
        """A warning for this tick's snapshot: ``code`` (one of WARNING_CODES) names its
        kind, ``text`` says it to the operator."""
        assert code in WARNING_CODES, code
        self._warnings.append(text)
        self._warning_codes.append(code)

    def _measure_rate(self) -> None:
        now = self.clock()
        if self._last_clock is not None and now > self._last_clock:
            hz = 1.0 / (now - self._last_clock)
            self._loop_hz = hz if self._loop_hz == 0 else 0.9 * self._loop_hz + 0.1 * hz
        self._last_clock = now

    def _read_frame(self) -> MagFrame | None:
        try:
            return self.array.read_frame()
        except DeviceTimeout:  # StaleFrame: the watchdog counts the missing frames
            return None
        except Exception as e:  # the link died: a warning now, the watchdog acts
            self._warn("array_read", f"array: {type(e).__name__}: {e}")
            return None

    def _take_frame(self, frame: MagFrame | None) -> bool:
        """Whether ``frame`` is fresh; the watchdog faults on a gap or a stall."""
        fresh = self._watchdog.fresh(frame)
        if fresh:
            assert frame is not None
            self._t = frame.t
            # a linked array that hands over its newest frame counts the ones it passed
            superseded = int(getattr(self.array, "superseded", 0) or 0)
            passed_over, self._superseded = superseded - self._superseded, superseded
            fault = self._watchdog.accept(frame, passed_over)
        else:
            self._t += self.config.period
            fault = self._watchdog.missed()
        if fault:
            self._fault(fault)
        return fresh

    def _count_localization(self, fresh: bool, ok: bool) -> None:
        if fresh:
            self._lost_ticks = 0 if ok else self._lost_ticks + 1
            self._ok_run = self._ok_run + 1 if ok else 0
        elif self.state in _ACTIVE:
            self._lost_ticks += 1
            self._ok_run = 0

    # ------------------------------------------------------------ state changes
    def _set_state(self, state: ControllerState, reason: str = "") -> None:
        if state != self.state or reason != self.reason:
            self._events.append(("state", {"from": str(self.state), "to": str(state),
                                           "reason": reason, "t": self._t}))
        self.state, self.reason = state, reason

    def _fault(self, reason: str) -> None:
        if self.state in _LATCHED:
            return
        self.safe_stop(reason)

    def _drain_commands(self) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            self._events.append(("command", {"kind": str(cmd.kind), "params": dict(cmd.params),
                                             "client": cmd.client, "t": self._t}))
            self._command_subscribers.notify(cmd)
            self._handle(cmd)

    def _handle(self, cmd: Command) -> None:
        k, s = cmd.kind, self.state
        if k == CommandKind.ESTOP:
            self.safe_stop(f"emergency stop by {cmd.client}", S.ESTOP)
        elif k == CommandKind.RESET:
            if s in _LATCHED:
                self._set_state(S.IDLE, "")
                # the arm back to a state it can move from (a UR5 restarts its script and
                # re-verifies its TCP); a fault that still holds latches again, named
                self._call(self.arm, "recover")
                self._lost_ticks = 0
                self._watchdog.rearm()
                self._drive.failed_tick = None
        elif k == CommandKind.SET_PARAMS:
            self._set_params(cmd.params)
        elif k == CommandKind.AUTOPILOT:
            try:
                self._auto_note(self._auto.command(cmd.params, cmd.client, self.params))
            except ValueError as e:
                self._warn("autopilot_rejected", f"autopilot command rejected: {e}")
        elif s in _LATCHED:
            self._warn("command_ignored", f"{k} ignored: {s} is latched until Reset")
        else:
            self._handle_motion(k, s, cmd.client)

    def _handle_motion(self, k: CommandKind, s: ControllerState, client: str) -> None:
        if k == CommandKind.START and s == S.IDLE:
            self._manoeuvre.phase, self._manoeuvre_done = None, False
            seed = getattr(self.localizer, "seed_heading", None)
            if callable(seed):  # the axis's sign: the operator's heading until real progress
                seed(self._heading.value)
            self._progress.reset(self._t)
            self._progress.stuck_ref = (0.0, 0.0)
            self._auto.reset(self._t)
            self._phase, self._phase_t0 = "find", self._t
            self._set_state(S.ACQUIRING, "")
        elif k in (CommandKind.START, CommandKind.RESUME) and s == S.PAUSED:
            self._progress.mark(self._t)
            self._enter_propelling()
        elif k == CommandKind.STOP and s in _ACTIVE:
            self._hold_devices()
            self._set_state(S.IDLE, f"stopped by {client}")
        elif k == CommandKind.PAUSE and s == S.PROPELLING:
            self._hold_devices()
            self._set_state(S.PAUSED, f"paused by {client}")
        elif k == CommandKind.OPERATOR_LOST and s in _ACTIVE:
            self._hold_devices()
            if s == S.ACQUIRING:
                self._set_state(S.IDLE, f"operator lost ({client}) during acquisition: "
                                        "stopped; take control and press Start")
            else:
                self._set_state(S.PAUSED, f"operator lost ({client}): paused; take control "
                                          "and press Start to resume")

    def _set_params(self, changes: dict) -> None:
        try:
            new = apply_changes(self.params, changes, self.config)
        except ValueError as e:
            self._warn("params_rejected", f"parameters rejected: {e}")
            return
        old, self.params = self.params, new
        if old.mode == Mode.AUTO and new.mode != Mode.AUTO:
            self._auto.leave(self._drive, new)
            self._progress.mark(self._t)
        elif new.mode == Mode.AUTO and old.mode != Mode.AUTO:
            self._auto.begin(self._t)
        self._drive.set_params(self._schedule_params())

    def _schedule_params(self) -> ScheduleParams:
        p = self.params  # Auto runs the RRMA schedule with the θ_ar and speed it sets
        mode = Mode.RRMA if p.mode == Mode.AUTO else p.mode
        return ScheduleParams(mode, p.theta_ar, p.speed, self.config.motor_accel)

    def _hold_devices(self) -> None:
        """Stop arm and motor motion (not a fault; the arm first, as in safe_stop); motion
        restarts from the actual pose."""
        self._call(self.arm, "stop")
        self._call(self.motor, "stop")
        self._drive.hold()
        self._limiter = None
        self._manoeuvre.phase = None  # an interrupted manoeuvre runs again from its start
        self._manoeuvre_done = False

    # ------------------------------------------------------------ devices
    def _call(self, dev, method: str, *args):
        if method in _MOTION_COMMANDS and self.state in _LATCHED:
            # latched (possibly by emergency_stop_now from another thread while this tick
            # was in flight): no device is commanded to move again until Reset
            return None
        if dev is self.motor and self._motor_resting():
            return None  # a failed motor is not waited for again (see _motor_resting)
        try:
            return getattr(dev, method)(*args)
        except Exception as e:  # every device error acts (fault or e-stop), none is lost
            self._device_error(dev, e)
            return None

    def _device_error(self, dev, e: Exception) -> None:
        if dev is self.motor:
            self._drive.failed_tick = self._tick
        name = getattr(dev, "name", type(dev).__name__)
        text = f"{name}: {type(e).__name__}: {e}"
        if isinstance(e, EmergencyStop):
            self.safe_stop(text, S.ESTOP)
        else:
            self._fault(text)

    def _read_feedback(self) -> None:
        """Arm pose and status, motor error flags (every ``motor_status_every`` ticks)."""
        st = self._call(self.arm, "state")
        if st is not None:
            self._arm_state = st
            s = st.status
            if s.emergency_stop:
                self.safe_stop("arm: emergency stop", S.ESTOP)
            elif s.protective_stop:
                self._fault("arm: protective stop")
            elif not s.ok:
                self._fault("arm: " + (", ".join(s.faults) or "not ok"))
        if self._tick % self.config.motor_status_every == 0:
            ms = self._call(self.motor, "read_status")
            if ms is not None and ms.errors:
                self._fault("motor: " + ", ".join(ms.errors))

    def _motor_resting(self) -> bool:
        """A motor that failed is not called again in the same tick, nor while latched
        until ``failed_device_retry_ticks`` have passed (a silent CAN motor would cost its
        timeout each call and stall the loop)."""
        failed = self._drive.failed_tick
        if failed is None:
            return False
        return failed == self._tick or (self.state in _LATCHED
                                        and not self._drive.retry_due(self._tick))

    def _motor_step(self) -> None:
        """The motor's command for this tick and its angle at this tick (one CAN exchange)."""
        if self._motor_resting():
            return
        roll = None if self._arm_state is None else float(self._arm_state.roll)
        if self.state == S.ACQUIRING and self._manoeuvre.sweeping:  # calibration manoeuvre
            self._drive.step(self._tick, True, roll, self._manoeuvre.schedule(),
                             self.config.calibration_speed)
            return
        self._drive.step(self._tick, self.state == S.PROPELLING, roll,
                         self._schedule_params(), self.params.speed)

    def _record_actuator(self, m0: float, m1: float) -> None:
        """The state this tick read, stamped at the middle of the motor's exchange
        (``time.monotonic()`` s), for frames that arrive later (``MagFrame.t_host``)."""
        if (self._drive.deg is None or self._arm_state is None
                or self._drive.failed_tick == self._tick):
            return
        st = self._arm_state
        self._history.record(0.5 * (m0 + m1), self._theta_actual(),
                             np.asarray(st.p_actuator, float), np.asarray(st.axis, float))

    def _actuator_at(self, frame: MagFrame) -> tuple[np.ndarray, np.ndarray]:
        """(p_a m, m_a A·m²) when ``frame`` was sampled: this tick's state for a frame
        read at once (``t_host`` None), else the recorded states interpolated at its
        ``t_host`` (``frame_lag_s``: how long before this tick's read it was sampled)."""
        st = self._arm_state
        assert st is not None
        if frame.t_host is None or not len(self._history):
            self.frame_lag_s = 0.0
            return np.asarray(st.p_actuator, float), self._actuator_moment(
                self._theta_actual(), st.axis)
        self.frame_lag_s = self.host_clock() - float(frame.t_host)
        theta, p, axis = self._history.at(float(frame.t_host))
        return p, self._actuator_moment(theta, axis)

    def moment_at_read(self) -> np.ndarray:
        """m_a (A·m²) of this tick's own state: what a frame read at once is fitted with
        (benchmarks compare it with the time-aligned one)."""
        theta, _p, axis = self._history.newest()
        return self._actuator_moment(theta, axis)

    def _theta_actual(self) -> float:
        assert self._drive.deg is not None and self._arm_state is not None
        return math.radians(self._drive.deg) + float(self._arm_state.roll)

    def _actuator_moment(self, th: float, axis) -> np.ndarray:
        """m_a (A·m²) = m · Rz(θaz) Ry(−θay) Rx(θax) ẑ (eq. 2) for the arm's actual axis.

        Scalar form of ``actuation.actuator_moment_dir`` (checked against it in the
        tests): with the axis' angles, Rz Ry(−θay) ŷ = (−sin θaz, cos θaz, 0) and
        Rz Ry(−θay) ẑ = (−sin θay cos θaz, −sin θay sin θaz, cos θay), and
        Rx(θ) ẑ = −sin θ ŷ + cos θ ẑ.
        """
        ax, ay, az = (float(v) for v in axis)
        n = math.sqrt(ax * ax + ay * ay + az * az)
        taz = math.atan2(ay, ax)
        tay = math.asin(max(-1.0, min(1.0, az / n)))
        st, ct = math.sin(th), math.cos(th)
        sz, cz, sy, cy = math.sin(taz), math.cos(taz), math.sin(tay), math.cos(tay)
        m = self.config.m_actuator
        return np.array([m * (st * sz - ct * sy * cz), m * (-st * cz - ct * sy * sz), m * ct * cy])

    def _localize(self, frame: MagFrame) -> None:
        p_a, m_a = self._actuator_at(frame)
        self._field_inputs = (p_a, m_a)
        if self._frame_subscribers:
            self._frame_subscribers.notify(frame, p_a, m_a)
        try:
            self._estimate = self.localizer.update(frame, actuator_position=p_a,
                                                   actuator_moment=m_a)
        except Exception as e:  # a localizer bug must not leave the devices running
            log.exception("localization failed at t = %.3f s (frame %d)", frame.t, frame.seq)
            self._estimate = None
            self._fault(f"localization: {type(e).__name__}: {e}")

    def _update_observables(self, est: CapsuleEstimate) -> None:
        p = np.asarray(est.position, float)
        self._heading.update(est)
        # the arm target follows the frame's own fit (low-passed by position_tau): the
        # track lags a capsule that slips or is dragged, and a magnet placed behind the
        # capsule pulls it back (measured on the phantom: 5 mm in 8 s instead of 265 mm);
        # heading, progress, speed and the display use the track
        fit_p = est.info.get("fit_position")
        self._position.update(np.asarray(fit_p, float) if fit_p is not None else p)
        if self.state == S.PROPELLING:
            axis = None
            if est.info.get("axis_source") == "normal" and est.axis is not None \
                    and np.all(np.isfinite(est.axis)):
                axis = np.asarray(est.axis, float)  # the moment's sweep-plane normal
            self._progress.update(self._t, p, est.moment_dir, self._heading.value, axis)

    # ------------------------------------------------------------ the state machine
    def _operating_pose(self) -> tuple[actuation.ActuatorPose, np.ndarray]:
        p, h, pc = self.params, self._heading.value, self._position.value
        assert pc is not None
        c = self._pose_cache
        # r and ω̂_a depend only on the heading and (α, β, d): recompute them when the
        # heading has turned by more than 1e-3 rad (d·1e-3 ≤ 0.25 mm at the actuator,
        # below the arm's and the localization's resolution)
        if c is None or c[0] is not p or float(c[1] @ h) < _COS_POSE_CACHE:
            pose = actuation.actuator_pose(pc, h, p.d, p.alpha, p.beta)
            self._pose_cache = (p, h.copy(), pose)
        else:
            q = c[2]
            pc = pc.copy()
            pose = actuation.ActuatorPose(pc, q.omega_dc, q.r, pc - q.r, q.axis, q.theta_az,
                                          q.theta_ay)
        target = pose.p_actuator.copy()
        if target[2] < self.config.min_height:
            target[2] = self.config.min_height
            self._warn("height_limited", f"magnet height limited to "
                       f"{self.config.min_height * 1e3:.0f} mm above the bed")
        return pose, target

    def _run_state_machine(self) -> None:
        cfg, s = self.config, self.state
        if s not in _ACTIVE or self._arm_state is None or self._drive.deg is None:
            return
        if s == S.ACQUIRING and self._phase == "find":
            self._find_step()
            return
        if not self._localization_usable() or s == S.PAUSED:
            return
        pose, target = self._operating_pose()
        self._pose = pose
        if self._limiter is None:
            self._limiter = PoseLimiter(self._arm_state.p_actuator, self._arm_state.axis)
        if s == S.ACQUIRING:
            self._acquire_step(pose, target, self._limiter)
            return
        assert self._position.value is not None
        dist = float(np.linalg.norm(np.asarray(self._arm_state.p_actuator)
                                    - self._position.value))
        limit = cfg.max_distance + cfg.distance_fault_margin
        if dist > limit:
            self._fault(f"magnet–capsule distance {dist * 1e3:.0f} mm > limit "
                        f"{limit * 1e3:.0f} mm (largest d {cfg.max_distance * 1e3:.0f} mm "
                        f"+ {cfg.distance_fault_margin * 1e3:.0f} mm tracking margin)")
            return
        self._propel_step(pose, target, self._limiter)

    def _find_step(self) -> None:
        cfg = self.config
        if self._ok_run >= cfg.acquire_ok_ticks and self._position.value is not None:
            self._phase, self._phase_t0 = "rise", self._t
            self._holding = False
        elif self._t - self._phase_t0 > cfg.acquire_timeout:
            self._fault(f"capsule not found within {cfg.acquire_timeout:.0f} s")

    def _localization_usable(self) -> bool:
        """Localization loss: hold after ``lost_hold_ticks``, FAULT after ``lost_stop_ticks``."""
        cfg = self.config
        if self._lost_ticks >= cfg.lost_stop_ticks:
            self._fault(f"localization lost for {self._lost_ticks} ticks")
            return False
        if self._lost_ticks >= cfg.lost_hold_ticks:
            if not self._holding:
                self._hold_devices()
                self._holding = True
            self._warn("holding_lost", f"holding: localization not ok for {self._lost_ticks} ticks")
            return False
        if self._holding:
            self._holding = False
            if self.state == S.PROPELLING:
                self._enter_propelling()
        return True

    def _propel_step(self, pose, target, lim: PoseLimiter) -> None:
        cfg = self.config
        lim.step(target, pose.axis, cfg.period, cfg.arm_max_speed, cfg.arm_max_accel,
                 cfg.arm_max_rot_speed)
        self._call(self.arm, "servo", lim.p.copy(), lim.axis.copy())
        self._drive.active = True
        if self.params.mode == Mode.AUTO:  # Auto's recovery ladder replaces the stuck rule
            self._auto_step(bool(target[2] > pose.p_actuator[2] + 1e-9))
        elif self._progress.stuck(self._t):
            self._hold_devices()
            self._set_state(S.PAUSED, f"stuck: less than {cfg.min_progress * 1e3:.0f} mm in "
                                      f"{cfg.stuck_time:.0f} s")
        alarm = self._twist.step(self._t, self._progress.net_roll, self._drive,
                                 self._schedule_params())
        for w in alarm.warnings:
            self._warn("net_roll", w)
        if alarm.pause and self.state == S.PROPELLING:
            self._hold_devices()
            self._set_state(S.PAUSED, alarm.pause)

    def _enter_propelling(self) -> None:
        self._limiter = None
        self._drive.restart()
        if self.state != S.PROPELLING:
            self._progress.mark(self._t)
            self._auto.begin(self._t)
        else:  # back from a hold on lost localization
            self._auto.held(self._t)
        self._set_state(S.PROPELLING, "")

    # ------------------------------------------------------------ mode Auto
    def _auto_active(self) -> bool:
        return self.params.mode == Mode.AUTO and self.state == S.PROPELLING

    def _auto_step(self, height_limited: bool) -> None:
        """One tick of the autopilot (autopilot.py): its changes applied (checked), its
        events recorded, its request to pause and ask the operator carried out."""
        t0 = time.thread_time()  # CPU time: what the decisions cost, not the machine's load
        prog, est = self._progress, self._estimate
        lag = None  # only from a sure estimate: a poor one would count slips that are not
        if (self.last_frame_fresh and est is not None and est.ok and self._field_inputs
                and est.position_std_m <= self._auto.config.loc_std_bad):
            fit_p = est.info.get("fit_position") if est.info else None  # this frame's fit
            lag = moment_lag(est.position if fit_p is None else fit_p, est.moment_dir,
                             self._heading.value, *self._field_inputs)
        obs = Observation(self._t, prog.path, prog.net_roll, float(self._drive.theta_cmd),
                          self._twist.threshold, self._twist.status, lag, height_limited)
        dec = self._auto.step(obs, self.params, self._drive, self._auto_feasible)
        if dec.changes:
            self.params = validate_params(replace(self.params, **dec.changes), self.config)
            self._drive.set_params(self._schedule_params())
        self._auto_note(dec.events)
        if dec.pause and self.state == S.PROPELLING:
            self._hold_devices()
            self._set_state(S.PAUSED, dec.pause)
        self._auto.account(time.thread_time() - t0)

    def _auto_note(self, texts: list[str]) -> None:
        self._auto.note(self._t, texts)
        for text in texts:
            self._events.append(("autopilot", {"text": text, "t": self._t}))
            self._auto_events.append(text)
            self._warn("auto", "Auto: " + text)

    def _auto_feasible(self, changes: dict) -> str | None:
        """None if the pose for ``changes`` (α, d) keeps the magnet above its minimum
        height (with the autopilot's margin) and inside the arm's limits, else why not."""
        pc = self._position.value
        if pc is None:
            return "no capsule position"
        p = replace(self.params, **changes)
        pose = actuation.actuator_pose(pc, self._heading.value, p.d, p.alpha, p.beta)
        z, z_min = float(pose.p_actuator[2]), self.config.min_height + \
            self._auto.config.height_margin
        if z < z_min:
            return f"magnet {z * 1e3:.0f} mm above the bed, below {z_min * 1e3:.0f} mm"
        check = getattr(self.arm, "check_pose", None)
        if callable(check):
            try:
                check(pose.p_actuator, pose.axis)
            except LimitViolation as e:
                return str(e)
        return None

    def _acquire_step(self, pose, target, lim: PoseLimiter) -> None:
        """Rise to the safe height, traverse above the operating pose, there the calibration
        manoeuvre (:mod:`.manoeuvre`), descend onto the pose, then propulsion."""
        cfg, man = self.config, self._manoeuvre
        goal = self._acquire_goal(target, lim)
        goal_axis = pose.axis if man.phase is None else man.goal_axis(pose.axis)
        lim.step(goal, goal_axis, cfg.period, cfg.approach_speed, cfg.arm_max_accel,
                 cfg.arm_max_rot_speed)
        self._call(self.arm, "servo", lim.p.copy(), lim.axis.copy())
        if self.state != S.ACQUIRING:
            return
        near = lim.at_rest_near(goal, cfg.pose_tolerance)
        if man.phase is not None:
            was_sweeping = man.sweeping
            if man.advance(self._t, lim.axis, goal_axis, near):
                if man.sweeping:
                    self._drive.restart()
                elif was_sweeping:
                    self._drive.hold()
        elif self._phase == "rise" and near:
            self._phase = "traverse"
        elif self._phase == "traverse" and near:
            if not (cfg.calibration_manoeuvre and not self._manoeuvre_done):
                self._phase = "descend"
            elif angle_between(lim.axis, unit(pose.axis)) < cfg.axis_tolerance:
                # at the safe height above the operating pose, about its axis: the magnet's
                # forces on the capsule are ≈ 5× weaker than at d (∝ 1/d⁴), so the sweeps
                # do not propel it
                self._manoeuvre_done = True
                man.start(self._t)
                self._drive.restart()
        elif self._phase == "descend" and self._at_operating_pose(pose, target, lim):
            self._enter_propelling()
        if self._t - self._phase_t0 > 10 * cfg.acquire_timeout:
            self._fault("acquisition did not reach the operating pose")

    def _acquire_goal(self, target: np.ndarray, lim: PoseLimiter) -> np.ndarray:
        z_safe = max(self.config.approach_height, float(target[2]))
        cur = lim.p
        if self._phase == "rise":
            return np.array([cur[0], cur[1], max(z_safe, float(cur[2]))])
        if self._phase == "traverse":
            return np.array([target[0], target[1], cur[2]])
        return target

    def _at_operating_pose(self, pose, target: np.ndarray, lim: PoseLimiter) -> bool:
        cfg, st = self.config, self._arm_state
        assert st is not None
        actual = np.asarray(st.p_actuator, float)
        return bool(np.linalg.norm(actual - target) < cfg.pose_tolerance
                    and np.linalg.norm(lim.p - target) < cfg.pose_tolerance
                    and angle_between(unit(st.axis), pose.axis) < cfg.axis_tolerance)

    # ------------------------------------------------------------ publishing
    def _model_forces(self) -> dict:
        """The model forces at the capsule for the display (every ``forces_every`` ticks)."""
        pose = self._pose
        if pose is None:
            return {}
        if self._tick % self.config.forces_every != 0:
            return self._forces
        th = self._drive.theta_cmd
        try:
            fs = actuation.force_split(pose, th, self.config.m_actuator, self.config.m_capsule)
            forces = {"f_p": fs.f_p[0], "f_l": fs.f_l[0], "f_r": fs.f_r[0], "theta_ax": float(th)}
        except ValueError:
            forces = {}
        self._forces = forces
        return forces

    def _publish(self, t0: float) -> Snapshot:
        lim, st, prog = self._limiter, self._arm_state, self._progress
        if self.state in _ACTIVE and self._heading.status == "assumed":
            self._warn("heading_assumed", "heading: assumed (the operator's; the capsule's axis is "
                                  "not observed until it rotates or moves)")
        snap = Snapshot(
            t=self._t,
            tick=self._tick,
            state=self.state,
            reason=self.reason,
            params=self.params,
            estimate=self._estimate,
            heading=self._heading.value.copy(),
            actuator_target=None if lim is None else lim.p.copy(),
            actuator_axis=None if lim is None else lim.axis.copy(),
            theta_ax=float(self._drive.theta_cmd),
            actuator_actual=None if st is None else np.asarray(st.p_actuator, float).copy(),
            motor_angle_deg=self._drive.deg,
            travelled_m=prog.travelled,
            speed_m_s=prog.speed,
            net_roll_turns=prog.net_roll,
            forces=self._model_forces(),
            faults=(self.reason,) if self.state in _LATCHED else (),
            warnings=tuple(self._warnings),
            warning_codes=tuple(self._warning_codes),
            tick_ms=(time.perf_counter() - t0) * 1e3,
            loop_hz=self._loop_hz,
            published_monotonic=time.monotonic(),
            **self._twist.snapshot_fields(),
            autopilot=self._auto.status() if self.params.mode == Mode.AUTO else None,
            autopilot_events=tuple(self._auto_events),
        )
        self._snapshot = snap
        self._subscribers.notify(snap)
        return snap
