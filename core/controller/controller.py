"""The :class:`Controller`: command channel, state machine and the tick (see the
package doc); its parts live beside it (config, limiter, observables, motor_drive,
acquisition, tracking, device_link, pose)."""

from __future__ import annotations

import logging
import math
import queue
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from core.control_types import (
    WARNING_CODES,
    Command,
    CommandKind,
    ControllerState,
    OperatorParams,
    Snapshot,
)
from core.controller.acquisition import Acquisition
from core.controller.alarms import TwistAlarm
from core.controller.autopilot import Autopilot, Observation, operator_ranges
from core.controller.config import (
    FORCE_LIMIT_RANGE_N,
    ControllerConfig,
    apply_changes,
    validate_params,
)
from core.controller.device_link import DeviceLink
from core.controller.limiter import PoseLimiter
from core.controller.pose import (
    ModelForces,
    OperatingPose,
    PoseTarget,
    force_beyond_limit,
    pose_infeasible,
)
from core.controller.tracking import CapsuleLocalizer, CapsuleTrack, LossVerdict
from core.devices import Arm, DeviceTimeout, EmergencyStop, MagnetometerArray, Motor
from core.schedules import Mode, ScheduleParams
from core.types import MagFrame

log = logging.getLogger(__name__)

S = ControllerState
_ACTIVE = (S.ACQUIRING, S.PROPELLING, S.PAUSED)
#: the start of the reason of a pause for a capsule seen turned across its path
TUMBLE = "tumble"
_LATCHED = (S.FAULT, S.ESTOP)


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


class TickWarnings:
    """This tick's warnings, in order: what the operator reads (``texts``) and the kind of
    each (``codes``, one of WARNING_CODES: a front end dedupes and ranks by it)."""

    def __init__(self) -> None:
        self.texts: list[str] = []
        self.codes: list[str] = []
        self.fields: list[dict] = []

    def clear(self) -> None:
        self.texts, self.codes, self.fields = [], [], []

    def add(self, code: str, text: str, **fields) -> None:
        """One warning: its ``code``, the log's ``text`` and what it is about (``fields``:
        SI numbers, names; JSON-able)."""
        assert code in WARNING_CODES, code
        self.texts.append(text)
        self.codes.append(code)
        self.fields.append(fields)


class FrameIntake:
    """The magnetometer frames as the loop takes them: read (a ``StaleFrame`` is a missing
    frame, any other read error a warning: the watchdog acts on the gap), fresh or not,
    and the sensor watchdog (``watchdog``), counting the frames a linked array passed
    over for a newer one (its ``superseded``) as intervals, not a gap."""

    def __init__(self, array: MagnetometerArray, config: ControllerConfig):
        self.array = array
        self.watchdog = FrameWatchdog(config)
        self._superseded = 0  # the array's count of frames passed over, as last seen

    def read(self) -> tuple[MagFrame | None, str | None]:
        """(the array's frame or None, the warning text of a failed read or None)."""
        try:
            return self.array.read_frame(), None
        except DeviceTimeout:  # StaleFrame: the watchdog counts the missing frames
            return None, None
        except Exception as e:  # the link died: a warning now, the watchdog acts
            return None, f"array: {type(e).__name__}: {e}"

    def take(self, frame: MagFrame | None) -> tuple[bool, str | None]:
        """(whether ``frame`` is fresh, the watchdog's fault text on a gap or a stall)."""
        if not self.watchdog.fresh(frame):
            return False, self.watchdog.missed()
        assert frame is not None
        superseded = int(getattr(self.array, "superseded", 0) or 0)
        passed_over, self._superseded = superseded - self._superseded, superseded
        return True, self.watchdog.accept(frame, passed_over)


class RateMeter:
    """The loop's tick rate (Hz), low-pass filtered, from a clock (s)."""

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.hz = 0.0
        self._last: float | None = None

    def tick(self) -> None:
        now = self.clock()
        if self._last is not None and now > self._last:
            hz = 1.0 / (now - self._last)
            self.hz = hz if self.hz == 0 else 0.9 * self.hz + 0.1 * hz
        self._last = now


class Controller:
    """The SMAL loop over one arm, one motor and one magnetometer array (package doc).

    ``localizer`` is a :class:`~core.controller.tracking.CapsuleLocalizer`: ``update(frame,
    actuator_position=..., actuator_moment=...)`` → :class:`CapsuleEstimate` and
    ``seed_heading(direction)`` (``core.localization.Localizer``). ``clock`` (s) is
    used only to measure the loop rate; control depends on frame times only, so a
    simulated run is deterministic.

    A frame that carries ``t_host`` (a linked array: sampled before this tick reads it)
    is fitted with the actuator's state at that moment, interpolated between the states
    the ticks read (``core.controller.actuator_history``); a frame without it, with this
    tick's state.
    """

    def __init__(self, arm: Arm, motor: Motor, array: MagnetometerArray,
                 localizer: CapsuleLocalizer, config: ControllerConfig | None = None,
                 params: OperatorParams | None = None,
                 clock: Callable[[], float] | None = None):
        self.arm, self.motor, self.array, self.localizer = arm, motor, array, localizer
        cfg = self.config = (config or ControllerConfig()).validated()
        self.params = validate_params(params or OperatorParams(), cfg)
        self._rate = RateMeter(clock or time.perf_counter)
        self._commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._subscribers, self._frame_subscribers = Subscribers(), Subscribers()
        self._command_subscribers = Subscribers()
        self.state, self.reason = S.IDLE, ""
        self._tick, self._t = 0, 0.0
        self._frames = FrameIntake(array, cfg)
        self._devices = DeviceLink(arm, motor, cfg, lambda: self.state in _LATCHED,
                                   self._device_fault)
        self._drive = self._devices.drive  # the motor's schedule and angle (motor_drive.py)
        self._track = CapsuleTrack(cfg, localizer)  # estimate, heading, position, progress
        self._twist = TwistAlarm(cfg)  # the net-roll alarm's action (alarms.py)
        #: N, the operator's force limit (ControllerConfig.force_limit until set)
        self.force_limit = float(cfg.force_limit)
        # mode Auto's decisions (autopilot.py), within validate_params' ranges
        self._auto = Autopilot(operator_ranges(cfg.min_distance, cfg.max_distance,
                                               cfg.motor_max_speed))
        self._auto_events: list[str] = []
        #: the clock of MagFrame.t_host (time.monotonic; a test may replace it)
        self.host_clock: Callable[[], float] = time.monotonic
        self._acquisition = Acquisition(cfg)  # ACQUIRING's phases (acquisition.py)
        #: said after "capsule not found" (the system sets it: e.g. that the session started
        #: from a saved self-calibration, which a remounted magnet or a moved array makes wrong)
        self.find_hint = ""
        self._pose = OperatingPose(cfg)
        self._forces = ModelForces(cfg)
        self._limiter: PoseLimiter | None = None
        self._warnings = TickWarnings()
        self._events: deque[tuple[str, dict]] = deque(maxlen=10000)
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
        return self._track.heading.value

    @property
    def heading_status(self) -> str:
        """``"assumed"`` (the operator's initial heading: the axis not observed yet),
        ``"observed"``, ``"path"`` (the explored path's direction, the axis not observed)
        or ``"held"`` (see :class:`~core.controller.observables.Heading`)."""
        return self._track.heading.status

    @property
    def frame_lag_s(self) -> float:
        """s, the last localized frame's age at this tick's read (0: read at once)."""
        return self._track.actuator.frame_lag_s

    def moment_at_read(self) -> np.ndarray:
        """m_a (A·m²) of this tick's own state: what a frame read at once is fitted with
        (benchmarks compare it with the time-aligned one)."""
        return self._track.actuator.newest_moment()

    def pop_events(self) -> list[tuple[str, dict]]:
        """State changes and commands since the last call: [(kind, details)] (for recording)."""
        ev = list(self._events)
        self._events.clear()
        return ev

    def device_fault(self, source: str, error: BaseException) -> None:
        """A device failed outside the tick (e.g. the simulated world's step in a runner):
        a latched FAULT (an EmergencyStop: ESTOP) naming ``source`` and the error, the
        devices stopped. Call from the loop thread; Reset clears it once the device is back."""
        self._device_fault(f"{source}: {type(error).__name__}: {error}",
                           isinstance(error, EmergencyStop))

    def emergency_stop_now(self, client: str = "local") -> None:
        """Emergency stop from the caller's thread, straight to the devices: for when the
        loop thread is not running (a display that sees no fresh snapshot). The ESTOP
        command is queued too, so a loop that is alive records it at its next tick."""
        self._commands.put(Command(CommandKind.ESTOP, client=client))
        self.safe_stop(f"emergency stop by {client} (sent to the devices directly)", S.ESTOP)

    def safe_stop(self, reason: str, state: ControllerState = S.FAULT) -> None:
        """Arm stopped, motor stopped (each whatever the other does; the arm first),
        state FAULT (or ESTOP), latched until Reset."""
        self._devices.stop_all()
        if self.state not in _LATCHED or state == S.ESTOP:
            self._set_state(state, reason)

    # --------------------------------------------------------------- the tick
    def tick(self, frame: MagFrame | None = None) -> Snapshot:
        """One control tick (see package doc); returns the published snapshot."""
        self._warnings.clear()
        self._auto_events = []
        self._rate.tick()
        if frame is None:
            frame, failed = self._frames.read()
            if failed:
                self._warnings.add("array_read", failed, error=failed)
        t0 = time.perf_counter()
        self._tick += 1
        self._devices.tick = self._tick
        was_latched = self.state in _LATCHED
        self._drain_commands()
        fresh = self.last_frame_fresh = self._take_frame(frame)
        self._devices.read_feedback()
        m0 = self.host_clock()
        self._motor_step()
        # the state this tick read, stamped at the middle of the motor's exchange, for the
        # frames that arrive later (MagFrame.t_host)
        self._devices.record_state(self._track.actuator, m0, self.host_clock())
        # a tick that has just latched a fault publishes it at once: localization (a global
        # search after a lost track costs tens of ms) waits for the next tick
        just_latched = self.state in _LATCHED and not was_latched
        if fresh and not just_latched and self._devices.ready:
            self._localize(frame)  # type: ignore[arg-type]
        est = self._track.estimate if fresh else None
        ok = est is not None and bool(est.ok)
        self._track.count(fresh, ok, self.state in _ACTIVE)
        if fresh and self._auto_active():
            std = float(est.position_std_m) if ok and est is not None else math.nan
            self._auto.note_frame(self._t, ok, std)
        if ok:
            self._track.observe(est, self._t, self.state == S.PROPELLING)  # type: ignore[arg-type]
        self._run_state_machine()
        return self._publish(t0)

    def _take_frame(self, frame: MagFrame | None) -> bool:
        """Whether ``frame`` is fresh (it sets the controller time); the watchdog faults on
        a gap or a stall."""
        fresh, fault = self._frames.take(frame)
        self._t = frame.t if fresh and frame is not None else self._t + self.config.period
        if fault:
            self._fault(fault)
        return fresh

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

    def _device_fault(self, text: str, estop: bool) -> None:
        """A device's fault (``estop``: an emergency stop) latches FAULT (ESTOP)."""
        if estop:
            self.safe_stop(text, S.ESTOP)
        else:
            self._fault(text)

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
                self._devices.call(self.arm, "recover")
                self._track.lost_ticks = 0
                self._frames.watchdog.rearm()
                self._drive.failed_tick = None
        elif k == CommandKind.SET_PARAMS:
            self._set_params(cmd.params)
        elif k == CommandKind.AUTOPILOT:
            params = dict(cmd.params)
            if "force_limit" in params:
                self._set_force_limit(params.pop("force_limit"), cmd.client)
                if not params:
                    return
            try:
                self._auto_note(self._auto.command(params, cmd.client, self.params))
            except ValueError as e:
                self._warnings.add("autopilot_rejected", f"autopilot command rejected: {e}",
                                   error=str(e))
        elif s in _LATCHED:
            self._warnings.add("command_ignored", f"{k} ignored: {s} is latched until Reset",
                               command=str(k), state=str(s))
        else:
            self._handle_motion(k, s, cmd.client)

    def _handle_motion(self, k: CommandKind, s: ControllerState, client: str) -> None:
        if k == CommandKind.START and s == S.IDLE:
            # the axis's sign: the operator's heading until real progress
            self.localizer.seed_heading(self._track.heading.value)
            self._track.heading.restart()  # (a new explored path from here)
            self._track.progress.reset(self._t)  # (the stuck rule counts from here)
            self._auto.reset(self._t)
            self._acquisition.start(self._t)
            self._set_state(S.ACQUIRING, "")
        elif k in (CommandKind.START, CommandKind.RESUME) and s == S.PAUSED:
            if self.reason.startswith(TUMBLE):  # the operator has looked: a new path
                self._track.heading.restart(gate=False)
            self._track.progress.mark(self._t)
            self._enter_propelling()
        elif k == CommandKind.UNWIND and s in (S.PROPELLING, S.PAUSED):
            self._twist.request_unwind()
            if s == S.PAUSED:
                self._track.progress.mark(self._t)
                self._enter_propelling()
        elif k == CommandKind.UNWIND:
            self._warnings.add("command_ignored", f"{k} ignored: nothing turns in {s}",
                               command=str(k), state=str(s))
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

    def _set_force_limit(self, value, client: str) -> None:
        """The operator's force limit (N; FORCE_LIMIT_RANGE_N), which Auto never raises
        the model force past; a bad value is refused with a warning naming the range."""
        lo, hi = FORCE_LIMIT_RANGE_N
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not lo <= v <= hi:
            self._warnings.add("autopilot_rejected", f"force limit {value!r} refused: "
                               f"allowed {lo * 1e3:.0f}–{hi * 1e3:.0f} mN",
                               error="force_limit out of range")
            return
        self.force_limit = v
        self._auto_note([f"force limit {v * 1e3:.0f} mN (set by {client})"])

    def _set_params(self, changes: dict) -> None:
        try:
            new = apply_changes(self.params, changes, self.config)
        except ValueError as e:
            self._warnings.add("params_rejected", f"parameters rejected: {e}", error=str(e))
            return
        old, self.params = self.params, new
        if old.mode == Mode.AUTO and new.mode != Mode.AUTO:
            self._auto.leave(self._drive, new)
            self._track.progress.mark(self._t)
        elif new.mode == Mode.AUTO and old.mode != Mode.AUTO:
            self._auto.begin(self._t)
        self._drive.set_params(self._schedule_params())

    def _schedule_params(self) -> ScheduleParams:
        p = self.params  # Auto runs the RRMA schedule with the θ_ar and speed it sets
        mode = Mode.RRMA if p.mode == Mode.AUTO else p.mode
        return ScheduleParams(mode, p.theta_ar, p.speed, self.config.motor_accel)

    def _hold_devices(self) -> None:
        """Stop arm and motor motion (not a fault; the arm first, as in safe_stop); motion
        restarts from the actual pose, an interrupted manoeuvre from its start."""
        self._devices.hold()
        self._limiter = None
        self._acquisition.interrupt()

    # ------------------------------------------------------------ devices, the fit
    def _motor_step(self) -> None:
        """The motor's command for this tick and its angle at this tick (one CAN exchange)."""
        if self.state == S.ACQUIRING and self._acquisition.sweeping:  # calibration manoeuvre
            self._devices.motor_step(True, self._acquisition.manoeuvre.schedule(),
                                     self.config.calibration_speed)
            return
        self._devices.motor_step(self.state == S.PROPELLING, self._schedule_params(),
                                 self.params.speed)

    def _localize(self, frame: MagFrame) -> None:
        st = self._devices.arm_state
        assert st is not None
        inputs = self._track.pair(frame, self._devices.theta_actual(), st, self.host_clock)
        if self._frame_subscribers:
            self._frame_subscribers.notify(frame, inputs.p_actuator, inputs.m_actuator)
        fault = self._track.localize(frame, inputs)
        if fault:
            self._fault(fault)

    # ------------------------------------------------------------ the state machine
    def _operating_pose(self) -> PoseTarget:
        pc = self._track.position.value
        assert pc is not None
        pt = self._pose.at(pc, self._track.heading.value, self.params)
        if pt.height_limited:
            self._warnings.add("height_limited", f"magnet height limited to "
                               f"{self.config.min_height:.3f} m above the bed",
                               min_height_m=float(self.config.min_height))
        return pt

    def _run_state_machine(self) -> None:
        cfg, s, st = self.config, self.state, self._devices.arm_state
        if s not in _ACTIVE or st is None or self._drive.deg is None:
            return
        if s == S.ACQUIRING and self._acquisition.finding:
            fault = self._acquisition.find(self._t, self._track.ok_run >= cfg.acquire_ok_ticks
                                           and self._track.position.value is not None)
            if fault:
                self._fault(fault + self.find_hint)
            elif not self._acquisition.finding:
                self._track.holding = False
            return
        if not self._localization_usable() or s == S.PAUSED:
            return
        pt = self._operating_pose()
        if self._limiter is None:
            self._limiter = PoseLimiter(st.p_actuator, st.axis)
        if s == S.ACQUIRING:
            self._acquire_step(pt, self._limiter)
            return
        pc = self._track.position.value
        assert pc is not None
        dist = float(np.linalg.norm(np.asarray(st.p_actuator) - pc))
        limit = cfg.max_distance + cfg.distance_fault_margin
        if dist > limit:
            self._fault(f"magnet–capsule distance {dist * 1e3:.0f} mm > limit "
                        f"{limit * 1e3:.0f} mm (largest d {cfg.max_distance * 1e3:.0f} mm "
                        f"+ {cfg.distance_fault_margin * 1e3:.0f} mm tracking margin)")
            return
        self._propel_step(pt, self._limiter)

    def _localization_usable(self) -> bool:
        """Localization loss: hold after ``lost_hold_ticks``, FAULT after ``lost_stop_ticks``."""
        tr = self._track
        verdict = tr.loss()
        if verdict == LossVerdict.FAULT:
            self._fault(f"localization lost for {tr.lost_ticks} ticks")
            return False
        if verdict in (LossVerdict.HOLD, LossVerdict.HOLDING):
            if verdict == LossVerdict.HOLD:
                self._hold_devices()
            self._warnings.add("holding_lost",
                               f"holding: localization not ok for {tr.lost_ticks} ticks",
                               lost_ticks=int(tr.lost_ticks),
                               lost_s=float(tr.lost_ticks * self.config.period))
            return False
        if verdict == LossVerdict.RESUMED and self.state == S.PROPELLING:
            self._enter_propelling()
        return True

    def _acquire_step(self, pt: PoseTarget, lim: PoseLimiter) -> None:
        """The approach's tick (:mod:`.acquisition`): the arm towards this phase's goal,
        the next phase when it is over, propulsion at the operating pose."""
        cfg, acq = self.config, self._acquisition
        goal, goal_axis = acq.goal(pt.target, lim.p, pt.pose.axis)
        lim.step(goal, goal_axis, cfg.period, cfg.approach_speed, cfg.arm_max_accel,
                 cfg.arm_max_rot_speed)
        self._devices.servo(lim.p.copy(), lim.axis.copy())
        if self.state != S.ACQUIRING:
            return
        st = self._devices.arm_state
        assert st is not None
        if acq.advance(self._t, pt.pose, pt.target, goal, goal_axis, lim, st, self._drive):
            self._enter_propelling()
        if acq.timed_out(self._t):
            self._fault("acquisition did not reach the operating pose")

    def _propel_step(self, pt: PoseTarget, lim: PoseLimiter) -> None:
        cfg, prog = self.config, self._track.progress
        lim.step(pt.target, pt.pose.axis, cfg.period, cfg.arm_max_speed, cfg.arm_max_accel,
                 cfg.arm_max_rot_speed)
        self._devices.servo(lim.p.copy(), lim.axis.copy())
        self._drive.active = True
        if self.params.mode == Mode.AUTO:  # Auto's recovery ladder replaces the stuck rule
            self._auto_step(bool(pt.target[2] > pt.pose.p_actuator[2] + 1e-9))
        elif prog.stuck(self._t):
            self._hold_devices()
            self._set_state(S.PAUSED, f"stuck: less than {cfg.min_progress * 1e3:.0f} mm in "
                                      f"{cfg.stuck_time:.0f} s")
        heading = self._track.heading
        if heading.tumble and self.state == S.PROPELLING:
            self._hold_devices()
            # (short: the banner shows one line; Start then restarts the heading there)
            self._set_state(S.PAUSED, f"{TUMBLE}: the capsule seen turned "
                            f"{math.degrees(heading.refused_angle):.0f}° across its path "
                            f"for {cfg.tumble_pause_s:.0f} s: check it on the camera, then "
                            "press Start")
        alarm = self._twist.step(self._t, prog.net_roll, self._drive, self._schedule_params())
        for w, fields in zip(alarm.warnings, alarm.fields, strict=True):
            self._warnings.add("net_roll", w, **fields)
        if alarm.pause and self.state == S.PROPELLING:
            self._hold_devices()
            self._set_state(S.PAUSED, alarm.pause)

    def _enter_propelling(self) -> None:
        self._limiter = None
        self._drive.restart()
        if self.state != S.PROPELLING:
            self._track.progress.mark(self._t)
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
        prog = self._track.progress
        lag = self._track.lag(self.last_frame_fresh, self._auto.config.loc_std_bad)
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
            self._warnings.add("auto", "Auto: " + text, decision=text)

    def _auto_feasible(self, changes: dict) -> str | None:
        """None if the pose for ``changes`` (α, d) keeps the magnet above its minimum
        height (with the autopilot's margin) and inside the arm's limits, else why not."""
        why = pose_infeasible(self._track.position.value, self._track.heading.value,
                              self.params, changes,
                              self.config.min_height + self._auto.config.height_margin,
                              self.arm)
        if why is None:
            why = force_beyond_limit(self._track.position.value, self._track.heading.value,
                                     self.params, changes, self.force_limit,
                                     self.config.m_actuator, self.config.m_capsule)
        return why

    # ------------------------------------------------------------ publishing
    def _publish(self, t0: float) -> Snapshot:
        lim, st, prog = self._limiter, self._devices.arm_state, self._track.progress
        if self.state in _ACTIVE and self._track.heading.status == "assumed":
            self._warnings.add("heading_assumed", "heading: assumed (the operator's; the "
                               "capsule's axis is not observed until it rotates or moves)")
        snap = Snapshot(
            t=self._t,
            tick=self._tick,
            state=self.state,
            reason=self.reason,
            params=self.params,
            estimate=self._track.estimate,
            heading=self._track.heading.value.copy(),
            actuator_target=None if lim is None else lim.p.copy(),
            actuator_axis=None if lim is None else lim.axis.copy(),
            theta_ax=float(self._drive.theta_cmd),
            actuator_actual=None if st is None else np.asarray(st.p_actuator, float).copy(),
            motor_angle_deg=self._drive.deg,
            travelled_m=prog.travelled,
            speed_m_s=prog.speed,
            net_roll_turns=prog.net_roll,
            force_limit_N=self.force_limit,
            forces=self._forces.at(self._tick, self._pose.last, self._drive.theta_cmd),
            faults=(self.reason,) if self.state in _LATCHED else (),
            warnings=tuple(self._warnings.texts),
            warning_codes=tuple(self._warnings.codes),
            warning_fields=tuple(self._warnings.fields),
            tick_ms=(time.perf_counter() - t0) * 1e3,
            loop_hz=self._rate.hz,
            published_monotonic=time.monotonic(),
            **self._twist.snapshot_fields(),
            autopilot=self._auto.status() if self.params.mode == Mode.AUTO else None,
            autopilot_events=tuple(self._auto_events),
        )
        self._snapshot = snap
        self._subscribers.notify(snap)
        return snap
