"""Build the whole system once: devices → localizer → controller → runner (→ recorder).

:func:`build_system` is the one place where the stack is wired; the console, every
benchmark, the examples and the tests use it::

    from hardware.config import SystemConfig, SimConfig
    from hardware.system import build_system
    from core.control_types import Command, CommandKind

    with build_system(SystemConfig(sim=SimConfig(tube="phantom")), runner="fast") as system:
        system.controller.submit(Command(CommandKind.START, client="example"))
        snap = system.runner.run(duration=20.0)      # simulated seconds

``runner="realtime"`` gives a :class:`core.runner.RealtimeRunner` (a thread at wall-
clock pace: console, hardware); ``"fast"`` a :class:`core.runner.FastRunner` (simulated
time as fast as the CPU allows: benchmarks, studies, tests; needs a simulated world).
:meth:`System.close` stops the loop, leaves every device safe and closes the recording,
once, whatever failed before.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core import magnetics
from core.control_types import Command, CommandKind, ControllerState, OperatorParams, Snapshot
from core.controller import Controller, ControllerConfig
from core.devices import DeviceUnavailable, UnsupportedCommand
from core.localization import Localizer
from core.localization.offload import OFFLOAD_LATENCY_S, InlineWorker, Offload, ProcessWorker
from core.localization.search import InlineSearch, ProcessSearch
from core.localization.selfcal import (
    PATH_SIGMA_M,
    SelfCalibration,
    selfcal_path,
    window_solve,
)
from core.recording import Recorder, to_jsonable
from core.runner import FastRunner, RealtimeRunner
from core.session import RecordingStatus, SessionGeometry
from core.types import SimTruth, field_magnitudes
from hardware.config import SystemConfig, load_config
from hardware.opening import Devices, open_devices
from hardware.provenance import source_provenance

log = logging.getLogger(__name__)

RUNNERS = ("realtime", "fast")


def controller_config(config: SystemConfig, **overrides: Any) -> ControllerConfig:
    """The controller's settings from the configuration's ``[limits]`` (SI), then
    ``overrides`` (ControllerConfig fields)."""
    lim = config.limits
    base = ControllerConfig(
        min_height=lim.min_height_m,
        max_distance=lim.max_capsule_distance_m,
        arm_max_speed=lim.arm_max_speed_m_s,
        arm_max_accel=lim.arm_max_accel_m_s2,
        arm_max_rot_speed=math.radians(lim.arm_max_angular_speed_deg_s),
        motor_max_speed=math.radians(lim.motor_max_speed_dps),
    )
    return dataclasses.replace(base, **overrides)


def array_background(array) -> np.ndarray | None:
    """The array's no-magnet background (N, 3) T, or None (the simulated array computes it)."""
    bg = getattr(array, "background", None)
    if callable(bg):
        bg = bg()
    return None if bg is None else np.asarray(bg, dtype=float)


def magnet_moments(world) -> tuple[float, float]:
    """(capsule, actuator) moment magnitudes (A·m²): the simulated world's, else the
    reference hardware's (core.magnetics presets)."""
    wp = getattr(world, "params", None)
    return (float(getattr(wp, "capsule_moment_Am2", magnetics.CAPSULE_N38SH_RING.moment)),
            float(getattr(wp, "actuator_moment_Am2", magnetics.ACTUATOR_N42_SPHERE_50MM.moment)))


def make_localizer(devices: Devices, selfcal_file: Path | None = None,
                   offload: Offloads | None = None) -> Localizer:
    """The localizer for the opened array; ``selfcal_file``: the array's persisted
    self-calibration to continue from (core.localization.selfcal), if it exists;
    ``offload``: where its global searches and window solves run (default: in the
    tick)."""
    array = devices.array
    m_capsule, m_actuator = magnet_moments(devices.world)
    positions = np.asarray(array.sensor_positions, dtype=float)
    kw: dict[str, Any] = {}
    source = None
    if selfcal_file is not None and selfcal_file.exists():

        try:
            # (the actuator's model learnt with it is this session's prior too)
            kw["self_calibration"] = SelfCalibration.load(selfcal_file, positions,
                                                          estimate_actuator=True,
                                                          path_sigma_m=PATH_SIGMA_M)
            log.info("self-calibration continued from %s", selfcal_file)
            source = selfcal_file
        except (OSError, ValueError, KeyError) as e:  # another array, a damaged file
            log.warning("self-calibration %s not used (%s): starting afresh", selfcal_file, e)
    loc = Localizer(
        positions,
        calibration=getattr(array, "calibration", None),
        background=array_background(array),
        capsule_moment=m_capsule,
        actuator_moment=m_actuator,
        search=None if offload is None else offload.search,
        selfcal_solver=None if offload is None else offload.selfcal,
        # the capsule this system drives moves in step with the actuator's turn (it rolls
        # sideways, it slips in steps): the self-calibration must not take that as a gain
        # error (core.localization.selfcal, "The path is not a line")
        path_sigma_m=PATH_SIGMA_M,
        **kw,
    )
    #: the file this session's self-calibration continued from (None: afresh)
    loc.self_calibration_source = source
    return loc


@dataclasses.dataclass
class Offloads:
    """The localizer's work off the tick (core.localization.offload): the global search
    and the self-calibration's window solves."""

    search: Offload
    selfcal: Offload

    def close(self) -> None:
        self.search.close()
        self.selfcal.close()


def offloads(runner: str, period: float, latency_s: float = OFFLOAD_LATENCY_S) -> Offloads:
    """The global search and the window solves off the tick, adopted ``latency_s`` after
    they were asked for: each in a process of its own for the wall-clock runner; computed
    inline and delivered as late in simulated time (the same frames as a worker on time: a
    simulated run sees the live session's delay)."""
    if not (isinstance(latency_s, (int, float)) and math.isfinite(latency_s)
            and 0 < latency_s <= 10):
        raise ValueError(f"offload_latency_s must be in (0, 10] s, got {latency_s!r}")
    frames = max(1, int(round(latency_s / period)))
    if runner != "realtime":
        return Offloads(InlineSearch(frames), InlineWorker(window_solve, frames))
    search = ProcessSearch(frames)
    try:
        return Offloads(search, ProcessWorker(window_solve, frames, name="window solve"))
    except BaseException:
        search.close()
        raise


def selfcal_file(config: SystemConfig) -> Path | None:
    """Where this configuration's array keeps its self-calibration (next to the config
    file); None for the built-in all-simulated configuration (nothing to persist)."""
    if config.source is None:
        return None

    return selfcal_path(config.source)


class FrameTap:
    """Keeps the latest frame (called from the control loop: O(1)); ``magnitudes()``
    returns |B| per sensor (N,) T, calibrated, NaN for invalid sensors, or None."""

    def __init__(self, calibration=None):
        self._calibration = calibration
        self._frame = None

    def set_calibration(self, calibration) -> None:
        """A new array's calibration (the last frame is forgotten)."""
        self._calibration, self._frame = calibration, None

    def __call__(self, frame, *_args, **_kwargs) -> None:
        self._frame = frame

    def magnitudes(self) -> np.ndarray | None:
        frame = self._frame
        if frame is None:
            return None
        return field_magnitudes(frame, self._calibration)


def runner_stats(runner, localizer: Localizer | None = None, recent: int = 500) -> dict:
    """``ticks``, ``missed_ticks``, ``tick_ms_p99`` and ``tick_ms_max`` (the last
    ``recent`` ticks, the start-up tick left out) and ``period_s`` of a
    :class:`core.runner.RealtimeRunner`; with the ``localizer``, its work off the tick
    (``search``, ``selfcal``: core.localization.offload stats)."""
    st = runner.stats
    # (a slice of the last ``recent`` only: the list grows all session long, and this runs
    # in the loop thread every STATS_EVERY ticks)
    tail = st.tick_ms[max(1, len(st.tick_ms) - recent):]
    out = {"ticks": st.ticks, "missed_ticks": st.missed, "period_s": runner.period,
           "tick_ms_p99": float(np.percentile(tail, 99)) if tail else None,
           "tick_ms_max": float(max(tail)) if tail else None}
    if localizer is not None:
        out.update(localizer.offload_stats())
    return out


def recording_status(recorder) -> RecordingStatus:
    """A :class:`core.recording.Recorder`'s state (or no recording for None)."""
    if recorder is None:
        return RecordingStatus()
    error = getattr(recorder, "error", None)
    path = getattr(recorder, "path", None)
    return RecordingStatus(path=None if path is None else str(path), failed=bool(error),
                           error=str(error or ""),
                           size_bytes=int(getattr(recorder, "bytes_written", 0) or 0))


class InProcessSession:
    """The controller in this process as a :class:`core.session.LiveSession`.

    ``world`` (simulation): snapshots carry ``truth``, captured in the loop thread right
    after each tick (consistent with the snapshot) and merged only when asked
    (``snapshot``). ``runner``: the loop's health; ``recorder``: the recording and the
    front end's events; ``tap``: the sensor colours (it is subscribed to the frames);
    ``rebuild``: what :meth:`reset_world` calls (None: this session cannot reset, and
    says so). Commands go straight to the controller.
    """

    read_only = False

    def __init__(self, controller: Controller, world=None, *, runner=None, recorder=None,
                 tap: FrameTap | None = None, rebuild: Callable[[], None] | None = None,
                 localizer: Localizer | None = None):
        self.controller = controller
        self._localizer = localizer  # its work off the tick goes into loop_stats
        self._world = world
        self._runner, self._rebuild = runner, rebuild
        self.recorder = recorder  # the session's core.recording.Recorder (None: none)
        self._truth: SimTruth | None = None
        self.tap = tap
        if world is not None:
            controller.subscribe(self._on_snapshot)
        if tap is not None:
            controller.subscribe_frames(tap)

    def _on_snapshot(self, snap: Snapshot) -> None:  # loop thread: ≈ 10 µs
        self._truth = self._world.truth()

    # -- SessionView
    @property
    def snapshot(self) -> Snapshot | None:
        snap = self.controller.snapshot
        if snap is None or snap.truth is not None or self._truth is None:
            return snap
        return dataclasses.replace(snap, truth=self._truth)

    def field_magnitudes(self) -> np.ndarray | None:
        return None if self.tap is None else self.tap.magnitudes()

    # -- LiveSession
    @property
    def params(self) -> OperatorParams:
        return self.controller.params

    @property
    def truth(self) -> SimTruth | None:
        """The simulated world's truth after the latest tick (None on hardware)."""
        return self._truth

    def submit(self, cmd: Command) -> None:
        self.controller.submit(cmd)

    def emergency_stop_now(self, client: str = "local") -> None:
        self.controller.emergency_stop_now(client)

    def loop_stats(self) -> dict | None:
        if self._runner is None:
            return None
        return runner_stats(self._runner, self._localizer)

    def recording(self) -> RecordingStatus:
        return recording_status(self.recorder)

    def record_event(self, kind: str, details: dict) -> None:
        if self.recorder is not None:
            self.recorder.write_event(kind, details)

    @property
    def can_reset_world(self) -> bool:
        return self._rebuild is not None

    def reset_world(self) -> None:
        if self._rebuild is None:
            raise UnsupportedCommand("this session cannot reset its world (it was not "
                                     "built from a configuration)")
        self._rebuild()


@dataclasses.dataclass
class System:
    """The wired stack. ``world`` is the simulated world (None on real hardware);
    ``source`` what a display reads (the controller, with truth in simulation)."""

    config: SystemConfig
    devices: Devices
    localizer: Localizer
    controller: Controller
    runner: FastRunner | RealtimeRunner
    recorder: Any = None
    source: InProcessSession | None = None  # the session a front end drives
    offloads: Offloads | None = None  # the localizer's work off the tick (closed with it)
    _closed: bool = False
    _on_close: list[Callable[[], None]] = dataclasses.field(default_factory=list)
    #: after close(): device name → "stopped" or "FAILED to stop: <error>" (the true state)
    close_report: dict[str, str] = dataclasses.field(default_factory=dict)

    @property
    def world(self):
        return self.devices.world

    @property
    def arm(self):
        return self.devices.arm

    @property
    def motor(self):
        return self.devices.motor

    @property
    def array(self):
        return self.devices.array

    def truth(self) -> SimTruth | None:
        """The simulated world's ground truth now, or None on hardware."""
        return None if self.world is None else self.world.truth()

    def start(self) -> System:
        """Start the real-time loop thread (a fast runner is stepped by its caller)."""
        if isinstance(self.runner, RealtimeRunner):
            self.runner.start()
        return self

    def close(self) -> None:
        """Stop propulsion and the loop, leave the devices safe, close the recording.
        Safe to call twice; never raises (each failure is logged)."""
        if self._closed:
            return
        self._closed = True
        ctl = self.controller
        if isinstance(self.runner, RealtimeRunner):
            with _logged("stop the runner"):
                if self.runner.running:
                    ctl.submit(Command(CommandKind.STOP, {}, client="shutdown"))
                    time.sleep(3 * self.runner.period)  # a few ticks to apply the stop
                self.runner.stop()
        with _logged("safe stop"):
            ctl.safe_stop("system closed", ControllerState.IDLE)
        self.close_report = self._stop_each_device()
        for f in self._on_close:
            with _logged("close hook"):
                f()
        if self.recorder is not None:
            with _logged("close the recording"):
                self.recorder.close()
        self.devices.close()  # each device left safe; never raises

    def _stop_each_device(self) -> dict[str, str]:
        """Stop the arm, then the motor, each whatever the other does; what happened."""
        report = {}
        for name in ("arm", "motor"):
            dev = getattr(self.devices, name)
            try:
                dev.stop()
                report[name] = "stopped"
            except Exception as e:  # noqa: BLE001 - reported, and logged
                report[name] = f"FAILED to stop: {type(e).__name__}: {e}"
                log.error("system close: %s did not stop: %s", name, e)
        return report

    def describe_close(self) -> str:
        """One line for the operator: which devices were left stopped, which not."""
        if not self.close_report:
            return "devices: not closed yet"
        parts = [f"{k} {v}" for k, v in self.close_report.items()]
        ok = all(v == "stopped" for v in self.close_report.values())
        return ("devices safe: " if ok else "WARNING: not every device stopped: ") + \
            "; ".join(parts)

    def check_devices(self) -> None:
        """Talk to every device once (arm pose, motor status, one sensor frame); a device
        that does not answer is a :class:`core.devices.DeviceUnavailable` naming it."""
        checks = (("arm", lambda: self.arm.state()),
                  ("motor", lambda: self.motor.read_status()),
                  ("array", lambda: self.array.read_frame()))
        for name, probe in checks:
            try:
                probe()
            except Exception as e:
                raise DeviceUnavailable(
                    f"{name} did not answer at start ({type(e).__name__}: {e}); check its "
                    f"connection and the [{name}] section of the configuration") from e

    def __enter__(self) -> System:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def _logged(what: str):
    try:
        yield
    except Exception:  # noqa: BLE001 - shutdown goes on; the failure is logged
        log.exception("system close: could not %s", what)


def build_system(
    config: SystemConfig | str | Path | None = None,
    *,
    runner: str = "realtime",
    world=None,
    controller: ControllerConfig | dict | None = None,
    params: OperatorParams | None = None,
    record: str | Path | None = None,
    record_metadata: dict | None = None,
    provenance: dict[str, str] | None = None,
    rt_priority: int | None = None,
    check: bool = True,
    stop_on_recording_failure: bool = False,
    offload_latency_s: float = OFFLOAD_LATENCY_S,
) -> System:
    """Open the configured devices and wire localizer, controller, runner and recorder.

    config     : a SystemConfig, a config file path, or None (all simulated)
    runner     : "realtime" (wall clock, a thread) or "fast" (simulated time)
    world      : an existing simulated world for the sim backends (else one is made)
    controller : a ControllerConfig, or a dict of ControllerConfig overrides applied to
                 the one derived from the configuration's limits
    params     : the operator's initial parameters (default: the paper's point)
    record     : an .mcap path: record the session (frames, snapshots with the ground
                 truth in simulation, commands, layout, configuration)
    check      : talk to every device once before returning (a silent device is an error
                 naming it, instead of a system that starts and then cannot stop it)
    stop_on_recording_failure : when the recording fails (disk full, …), stop propulsion
                 (the failure is always logged and shown; this also stops)
    offload_latency_s : s from a global search for the capsule, or a self-calibration
                 window solve, to its adoption (core.localization.offload; the same in
                 simulated time)
    """
    if runner not in RUNNERS:
        raise ValueError(f"runner must be one of {', '.join(RUNNERS)}, got {runner!r}")
    cfg = config if isinstance(config, SystemConfig) else load_config(config)
    devices = open_devices(cfg, world=world)
    system = None
    try:
        system = _wire(cfg, devices, runner, controller, params, record, record_metadata,
                       provenance, rt_priority, stop_on_recording_failure, offload_latency_s)
        if check:
            system.check_devices()
        return system
    except BaseException:
        if system is not None and system.offloads is not None:
            system.offloads.close()
        devices.close()
        raise


def _wire(cfg, devices, runner, controller, params, record, record_metadata, provenance,
          rt_priority, stop_on_recording_failure, offload_latency_s) -> System:
    if runner == "fast" and devices.world is None:
        raise ValueError("runner='fast' needs a simulated world (simulated time); "
                         "real devices run with runner='realtime'")
    if runner == "fast" and cfg.sim.ur_emulator != "none":
        raise ValueError(f"runner='fast' runs in simulated time; sim.ur_emulator = "
                         f"{cfg.sim.ur_emulator!r} runs on the wall clock: use "
                         "runner='realtime'")
    ctl_cfg = (controller if isinstance(controller, ControllerConfig)
               else controller_config(cfg, **(controller or {})))
    cal_file = selfcal_file(cfg)
    period = float(getattr(devices.array, "period", ctl_cfg.period))
    work = offloads(runner, period, offload_latency_s)
    try:
        localizer = make_localizer(devices, cal_file, work)
        ctl = Controller(devices.arm, devices.motor, devices.array, localizer, ctl_cfg, params)
        # peers on the wall clock (the UR emulator, a board behind a pty): so is the world
        wall = cfg.sim.ur_emulator != "none" or cfg.sim.array_link == "pty"
        run = (FastRunner(devices.world, ctl, period) if runner == "fast"
               else RealtimeRunner(ctl, world=devices.world, period=period,
                                   rt_priority=rt_priority,
                                   world_clock="wall" if wall else "sim"))
    except BaseException:
        work.close()
        raise
    source = getattr(localizer, "self_calibration_source", None)
    if source is not None:
        # a saved model the data disagree with (the magnet remounted, the array moved) is
        # not relearnt if the capsule is never found with it (the fit's weights do not
        # carry the actuator model's uncertainty): say so where the fault is read
        ctl.find_hint = (f" (this session started from the self-calibration in {source}: "
                         "if the magnet was remounted or the array moved, delete that file "
                         "and Start again)")
    system = System(cfg, devices, localizer, ctl, run, offloads=work)
    system._on_close.append(work.close)
    if cal_file is not None:
        system._on_close.append(lambda: _save_selfcal(localizer, cal_file))
    system.source = InProcessSession(
        ctl, devices.world, runner=run if isinstance(run, RealtimeRunner) else None,
        localizer=localizer)
    if record is not None:
        system.recorder = _open_recorder(system, Path(record), record_metadata, provenance,
                                         block_s=60.0 if runner == "fast" else 0.0,
                                         on_error=_recording_failed(ctl,
                                                                    stop_on_recording_failure))
        system.source.recorder = system.recorder
    return system


def _save_selfcal(localizer: Localizer, path: Path) -> None:
    """Persist what the session learnt of the array's gains (if it learnt anything)."""
    sc = getattr(localizer, "self_calibration", None)
    if sc is None or not getattr(sc, "frames", 0):
        return
    sc.save(path)
    log.info("self-calibration saved to %s", path)


def _recording_failed(controller: Controller, stop: bool) -> Callable[[str], None]:
    """The recorder's on_error: logged (stderr) at once; with ``stop``, propulsion stops."""

    def on_error(text: str) -> None:
        log.error("recording failed: %s%s", text,
                  " — stopping propulsion (stop_on_recording_failure)" if stop else "")
        if stop:
            controller.submit(Command(CommandKind.STOP, client=f"recorder ({text})"))

    return on_error


def _open_recorder(system: System, path: Path, metadata: dict | None,
                   provenance: dict[str, str] | None, block_s: float,
                   on_error: Callable[[str], None] | None = None):

    rec = Recorder(path, metadata=metadata,
                   provenance=provenance if provenance is not None else source_provenance(),
                   block_s=block_s, on_error=on_error)
    rec.write_config({"system": _config_json(system.config),
                      "controller": dataclasses.asdict(system.controller.config)})
    return attach_recorder(system, rec)


def attach_recorder(system: System, rec):
    """Feed a :class:`core.recording.Recorder` from ``system`` — the one wiring, for the
    console, the benchmarks and the tests alike: the controller's configuration
    (``rrma.controller_config``), the array layout, the scene
    geometry (arm base; the tube in simulation), every frame the controller localizes, its
    commands and its snapshots — with the ground truth in every simulated session. What
    ``build_system(record=PATH)`` does; also for a recorder without a file (a live view).
    The subscriptions end when the system closes. Returns ``rec``."""
    ctl, array = system.controller, system.array
    m_capsule, m_actuator = magnet_moments(system.world)

    rec.write_metadata("rrma.controller_config",
                       {"json": json.dumps(to_jsonable(ctl.config))})
    rec.write_layout(array.sensor_positions, background=array_background(array),
                     calibration=getattr(array, "calibration", None),
                     capsule_moment=m_capsule, actuator_moment=m_actuator,
                     period=float(getattr(array, "period", ctl.config.period)))
    geo = geometry(system)
    rec.write_geometry(arm_base=geo.arm_base, tube=geo.tube)
    world, source = system.world, system.source
    if world is None:
        on_snapshot = rec.write_snapshot
    elif source is not None:
        # the ground truth rides in every simulated session's snapshots: the one the
        # session captured after this tick (subscribed before us), not a second world.truth()
        def on_snapshot(s: Snapshot) -> None:
            truth = source.truth
            if truth is None:  # (only if the session subscribed after us)
                truth = world.truth()
            rec.write_snapshot(dataclasses.replace(s, truth=truth))
    else:
        def on_snapshot(s: Snapshot) -> None:
            rec.write_snapshot(dataclasses.replace(s, truth=world.truth()))
    unsubscribe = [ctl.subscribe_frames(rec.write_frame), ctl.subscribe_commands(
        rec.write_command), ctl.subscribe(on_snapshot)]

    def detach() -> None:
        for u in unsubscribe:
            if callable(u):
                u()

    system._on_close.append(detach)
    return rec


def geometry(system: System) -> SessionGeometry:
    """The sensors, the simulated lumen and the arm's base of ``system`` (bed frame, m):
    the one derivation the console, the loop process and the recorder share."""
    tube = getattr(system.world, "tube", None)
    samples = None
    if tube is not None:
        _s, centreline, radius = tube.samples
        samples = (np.asarray(centreline, dtype=float), np.asarray(radius, dtype=float))
    return SessionGeometry(
        sensor_positions=np.asarray(system.array.sensor_positions, dtype=float).copy(),
        tube=samples,
        arm_base=np.asarray(system.config.arm.T_bed_base, dtype=float)[:3, 3].copy())


def _config_json(config: SystemConfig) -> dict:

    return to_jsonable(config)
