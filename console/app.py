"""``rrma-console``: the operator console (viser) over the live controller or a replay.

Usage::

    rrma-console [--host 127.0.0.1] [--port 8080] [--config FILE] [--replay FILE]
                 [--record DIR | --no-record] [--stop-on-recording-failure]
                 [--foxglove [PORT]]

With no ``--config`` the simulated world runs in real time. The console binds to
127.0.0.1 unless told otherwise; any other address prints a warning and requires a
random token, printed in the URL to open (``http://HOST:PORT/?token=…``); an address
that cannot be bound is a one-line error (exit 2) before anything starts. Websockets
from other web pages (a foreign ``Origin``) are refused (console.access). Ctrl-C /
SIGTERM stops propulsion, leaves the devices safe and closes the recording.

Structure: :func:`build_console` puts a :class:`Console` on a viser server for a
session (:mod:`core.session`): the live system (:class:`console.live.LiveSystem` in
this process, :class:`hardware.loop_process.LoopProcess` in a process of its own) or a
read-only view (a replay, :class:`console.feed.SnapshotFeed`). The Console composes
small parts, each with one job (the page, the pages' registry, access, safety,
notifications, status, camera, operator actions; see its docstring); this module also
holds the command line. The console only displays Snapshots and static geometry; it
never computes physics.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from console import foxglove_live  # --foxglove (console/foxglove_live.py)
from console.access import AccessPolicy, GuardedServer, console_urls, guard_gui_updates
from console.alarm_view import AlarmPanel
from console.alarms import AlarmManager
from console.camera import CameraDirector
from console.clients import ClientRegistry, ClientUI, notify
from console.indicators import (
    ForceWatch,
    LoopHealth,
    MotionWatch,
    PathPosition,
    TwistAlarmLatch,
)
from console.live import LiveSystem, controller_overrides
from console.notifier import WARNING_REPEAT_S, Notifier
from console.operator_actions import OperatorActions
from console.operators import OperatorAccess
from console.page import MIN_SCENE_PX, build_page, fold_left_column_if_narrow
from console.panels import (
    AutopilotPanel,
    ControlArbiter,
    ControlPanel,
    ViewPanel,
    client_label,
    confirm,
    console_label,
    params_close,
    set_operator_name,
)
from console.recordings import RecordingsPanel
from console.replay import ReplayFeed
from console.safety import SafetyWatch
from console.status_view import StatusView
from core.control_types import Command, CommandKind, ControllerState, OperatorParams, Snapshot
from core.controller.config import NET_ROLL_ACTIONS
from core.recording import default_recording_path
from core.schedules import Mode
from core.session import LiveSession, SessionView, require
from hardware.base import HardwareError
from hardware.loop_process import LoopProcess

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
#: Scene refresh rate (Hz): the browser needs ≥ 20 Hz; the control loop runs at 100 Hz
#: on its own thread and never waits for the display.
DISPLAY_HZ = 25.0
STATUS_EVERY = 5  # display steps between status-text updates (5 Hz)
#: the display loop pauses at least this fraction of its period after every step, even
#: when it is behind (Console._run): the time viser's event loop needs to send what the
#: step queued (*estimate*: a third of the 40 ms period; range 0.2-0.5)
MIN_PAUSE_FRACTION = 0.33
PLOTS_EVERY = 10  # display steps between plot refreshes (2.5 Hz)
MINIMAP_EVERY = 25  # display steps between minimap redraws (1 Hz)
RECORDINGS_EVERY = 125  # display steps between re-listings of the recordings (5 s)
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
#: what the Reset world confirmation says (Markdown)
RESET_WORLD_QUESTION = (
    "A fresh simulated world: the capsule goes back to the start of the tube and the "
    "trail, plots and alarms start afresh.\n\nThis world's recording is closed and kept; "
    "the new world records to a file of its own.")
#: SCHED_FIFO priority of the loop process (low among real-time priorities: above every
#: normal process, below the kernel's own real-time threads)
DEFAULT_RT_PRIORITY = 10


# ---------------------------------------------------------------------------
# The console on one viser server
# ---------------------------------------------------------------------------
class Console:
    """The operator console on one viser server for one session (see module doc): the
    shared page (console.page), per-page controls arbitrated by :class:`ControlArbiter`,
    and a display thread at ``rate_hz`` that draws the latest snapshot.

    source        : a :class:`core.session.LiveSession` (``read_only`` False: commands,
                    the direct emergency stop, the loop's health, the recording, the
                    event record, a world reset) or a :class:`core.session.SessionView`
                    (a replay, a feed: read-only controls); checked at construction
                    (:func:`core.session.require`: a TypeError names what it lacks)
    sensor_positions : (N, 3) m
    tube          : (centreline (M, 3) m, radius (M,) m) in simulation, else None

    Its parts, each with one job: ``clients`` (console.clients), ``access``
    (console.operators: who may command, refused inputs), ``safety`` (console.safety:
    loop stopped, direct E-stop, operator lost, recording failed), ``notifier``
    (console.notifier: toasts by warning code), ``status_view`` (console.status_view),
    ``camera`` (console.camera), ``actions`` (console.operator_actions: Reset world, the
    twist alarm's acknowledgement). Safety behaviour: docs/console.md.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        source,
        *,
        sensor_positions,
        tube=None,
        rate_hz: float = DISPLAY_HZ,
        title: str = "RRMA capsule console",
        arm_base=None,
        recordings_dir=None,
    ):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0 Hz, got {rate_hz}")
        self.server = server
        self.source: SessionView = require(source)
        self.read_only = self.source.read_only
        #: the live session (None for a read-only view)
        self.live: LiveSession | None = None if self.read_only else source
        self.period = 1.0 / rate_hz
        self.loop_health = LoopHealth()
        self.motion = MotionWatch()
        self.path = PathPosition()  # the page's one position figure (console.indicators)
        self.forces = ForceWatch()  # the model force against the limit and its start
        self.twist = TwistAlarmLatch()
        self.arbiter = ControlArbiter()
        self._clients = ClientRegistry()
        self.access = OperatorAccess(self.source, self._clients, self.arbiter, self._record)
        #: the latched alarms (console.alarms), each event logged and recorded
        self.alarms = AlarmManager(on_event=self._alarm_event)
        self.actions = OperatorActions(
            self.source, self.live, self._clients, self.arbiter, self.twist,
            record=self._record, on_reset=self._display_reset,
            on_acknowledged=lambda: self.status_view.refresh(self.source.snapshot),
            alarms=self.alarms)
        self.page = build_page(server, sensor_positions, tube, arm_base,
                               read_only=self.read_only,
                               on_acknowledge_twist=self.actions.acknowledge_twist)
        self.alarm_panel = AlarmPanel(server.gui, self.alarms, self.actions.acknowledge_alarms,
                                      order=7.0, on_unwind=self.actions.unwind,
                                      on_rrma=self.actions.switch_to_rrma)
        self.scene, self.plots, self.status = self.page.scene, self.page.plots, self.page.status
        self.alerts, self.state_banner = self.page.alerts, self.page.state_banner
        self.camera = CameraDirector(self.scene, self._clients)
        self.notifier = Notifier(self._clients.broadcast, replay=self.read_only)
        self.safety = SafetyWatch(self.live, record=self._record, alert=self.alerts.set,
                                  announce=self._clients.broadcast)
        self.status_view = StatusView(
            self.page, self.source, self.live, safety=self.safety,
            loop_health=self.loop_health, motion=self.motion, twist=self.twist,
            path=self.path, alarms=self.alarms, forces=self.forces, clients=self._clients,
            arbiter=self.arbiter,
            record=self._record, broadcast=self._clients.broadcast)
        self.status_view.alarm_panel = self.alarm_panel
        #: the recording folder's sessions, each openable as a replay (console.recordings)
        self.recordings: RecordingsPanel | None = None
        if recordings_dir is not None and not self.read_only:
            self.recordings = RecordingsPanel(
                server.gui, recordings_dir, lambda: self.source.recording().path,
                notify=self._clients.broadcast)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._steps = 0
        self._last_state: ControllerState | None = None
        self._last_params: OperatorParams | None = None
        self._scene_failed_at = -math.inf
        self.step_ms: list[float] = []  # display step durations (for benchmarks)
        #: a page whose 3-D view is narrower than this (px) folds its left column
        #: (console.page.fold_left_column_if_narrow); read at each page's connect
        self.fold_left_below_px = MIN_SCENE_PX
        self.arbiter.on_change(self.access.refresh)
        server.on_client_connect(self.connect)
        server.on_client_disconnect(self.disconnect)

    # -- lifecycle --------------------------------------------------------------
    def start(self) -> Console:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="console-display",
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.recordings is not None:
            self.recordings.stop()  # the replays it started, each by its PID

    # -- pages ------------------------------------------------------------------------
    @property
    def clients(self) -> dict[int, ClientUI]:
        """The connected pages by client id (a copy)."""
        return self._clients.all()

    @property
    def refusals(self):
        """Refused inputs, newest last (console.operators.OperatorAccess.refusals)."""
        return self.access.refusals

    def control_panel(self, client_id: int) -> ControlPanel | None:
        ui = self._clients.get(client_id)
        return None if ui is None else ui.control

    def connect(self, client: viser.ClientHandle) -> None:
        """A page connected (viser's callback): its own controls, Auto and View panels."""
        cid = client.client_id
        guard_gui_updates(client.gui)  # before the panel exists: no input slips past
        send = self._make_send(client)
        holds = lambda: self.arbiter.holds(cid)  # noqa: E731
        reset = None
        if self.live is not None and self.live.can_reset_world:
            reset = lambda: confirm(  # noqa: E731
                client.gui, "Reset world?", RESET_WORLD_QUESTION, "Reset world",
                lambda: self.actions.reset_world(cid))
        panel = ControlPanel(
            client.gui, send, may_control=holds, client_name=client_label(cid),
            initial=self._current_params(),
            on_request_control=lambda: self.access.request(cid),
            on_release_control=lambda: self.arbiter.release(cid),
            on_refused=lambda field, value, why: self.access.refused(cid, field, value, why),
            on_reset_world=reset, order=10,
            on_name=None if self.read_only else (lambda text: self._named(cid, text)),
        )
        auto = AutopilotPanel(client.gui, send, may_control=holds,
                              client_name=client_label(cid), order=16)
        view = ViewPanel(client.gui, order=40, legend_html=self.page.legend_html,
                         on_camera=lambda name: self.camera.preset(client, name))
        self._clients.add(ClientUI(client, panel, view, auto=auto))
        if self.fold_left_below_px > 0:
            fold_left_column_if_narrow(client, self.page, self.fold_left_below_px)
        if not self.read_only:
            self.arbiter.connect(cid)
        self.access.refresh()

    def _named(self, cid: int, text: str) -> None:
        """Page ``cid``'s operator typed a name: kept for its messages and records, an
        ``operator`` event in the recording, every page's access line refreshed."""
        before = client_label(cid)
        name = set_operator_name(cid, text)
        ui = self._clients.get(cid)
        if ui is not None:  # its commands carry the name from now on
            ui.control.client_name = client_label(cid)
            if ui.auto is not None:
                ui.auto.client_name = client_label(cid)
        self._record("operator", {"console": console_label(cid), "name": name,
                                  "before": before})
        log.info("rrma-console: %s is now %s", before, client_label(cid))
        self.access.refresh()

    def disconnect(self, client: viser.ClientHandle) -> None:
        """A page went away (viser's callback): the operator in control leaving pauses."""
        self._clients.remove(client.client_id)
        set_operator_name(client.client_id, "")  # (its records keep the name it had)
        if self.arbiter.disconnect(client.client_id) and not self.read_only:
            self.safety.operator_lost(client_label(client.client_id))

    def _current_params(self) -> OperatorParams:
        snap = self.source.snapshot
        if snap is not None:
            return snap.params
        return OperatorParams() if self.live is None else self.live.params

    def _make_send(self, client: viser.ClientHandle) -> Callable[[Command], None] | None:
        if self.live is None:
            return None
        submit = self.live.submit

        def send(cmd: Command) -> None:
            if cmd.kind == CommandKind.ESTOP and self.safety.emergency_stop_direct(cmd.client):
                return
            try:
                submit(cmd)
            except ValueError as e:  # rejected parameters: tell the operator, keep going
                notify(client, "Not applied", str(e), color="yellow")
                raise

        return send

    def _record(self, kind: str, details: dict) -> None:
        if self.live is None:
            return
        try:
            self.live.record_event(kind, details)
        except Exception:  # noqa: BLE001 - what happened stands; its record is lost
            log.exception("rrma-console: recording the %s event failed", kind)

    # -- the control loop's liveness (console.safety) ------------------------------
    def loop_age(self) -> float | None:
        """s since the controller published its latest snapshot (None: unknown)."""
        return self.safety.loop_age()

    def loop_stopped(self) -> bool:
        return self.safety.loop_stopped()

    # -- display loop --------------------------------------------------------------
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period
            try:
                self.step()
            except Exception:  # the display must never take the console down
                log.exception("console display step failed")
            now = time.monotonic()
            delay = next_t - now
            pause = MIN_PAUSE_FRACTION * self.period
            if delay < pause:
                # behind (a slow step on a loaded machine): pause anyway and let the rate
                # drop. viser sends nothing shared (the banner, the status) while the
                # scene's atomic block is open: steps back to back left it open nearly
                # all the time, and on a loaded 2-core machine a page showed PROPELLING
                # for over 120 s after an emergency stop (a CI run). The control loop
                # and the pages' callbacks get the interpreter in the pause too.
                delay = pause
                next_t = now + pause
            self._stop.wait(delay)

    def step(self) -> None:
        """One display update: scene, then (less often) status text, plots, notifications."""
        t0 = time.perf_counter()
        snap: Snapshot | None = self.source.snapshot
        field = self.source.field_magnitudes()
        state = None if snap is None else ControllerState(snap.state)
        changed = state != self._last_state
        if state == ControllerState.ACQUIRING and self._last_state in (
            None, ControllerState.IDLE
        ):
            self.scene.reset_trail()
        with self.server.atomic():
            try:
                self.scene.update(snap, field)
            except Exception:  # noqa: BLE001 - the banner and status must still update
                self._scene_failed()
            self.camera.follow()
        self.plots.add(snap)
        self.loop_health.observe(snap)
        self.motion.observe(snap)
        self.path.observe(snap)
        self.forces.observe(snap)
        if self.twist.observe(snap):
            self._twist_raised()
        self._steps += 1
        if changed:
            self.access.refresh()
            self.notifier.state_changed(snap)
        if snap is not None:
            self.notifier.new(snap)
            if self._last_params is None or not params_close(snap.params, self._last_params):
                self._sync_watchers(snap.params)
                self._last_params = snap.params
        self.safety.check_loop()
        if self._steps % STATUS_EVERY == 0 or changed:
            self.status_view.refresh(snap)
        if self._steps % PLOTS_EVERY == 0:
            self.plots.refresh()
        if self._steps % MINIMAP_EVERY == 1:
            self.status_view.minimap(snap)
        if self.recordings is not None and self._steps % RECORDINGS_EVERY == 2:
            self.recordings.refresh()
        self._last_state = state
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        if len(self.step_ms) > 10000:
            del self.step_ms[:5000]

    def _scene_failed(self) -> None:
        """A scene update raised (a snapshot the scene cannot draw): logged at most every
        WARNING_REPEAT_S; the rest of the display step (banner, status) goes on."""
        now = time.monotonic()
        if now - self._scene_failed_at >= WARNING_REPEAT_S:
            self._scene_failed_at = now
            log.exception("rrma-console: scene update failed (the status and banner go on)")

    def _display_reset(self) -> None:
        """After Reset world: the trail, the motion watch and the plots start afresh."""
        self.scene.reset_trail()
        self.motion.reset()
        self.path.reset()
        self.forces.reset()
        self.status_view.world_reset()
        self.plots.history.clear()

    def _alarm_event(self, ev) -> None:
        """An alarm raised, ended or acknowledged (console.alarms): a log line and an
        ``alarm`` event in the recording."""
        (log.warning if ev.kind == "raised" and ev.priority == "HIGH" else log.info)(
            "rrma-console: alarm %s: %s %s (%s)", ev.kind, ev.priority, ev.text, ev.who or "-")
        self._record("alarm", ev.as_dict())

    def _twist_raised(self) -> None:
        text = self.twist.text
        log.warning("rrma-console: %s", text)  # (its toast: the alarm's, console.alarms)
        self._record("console", {"note": "twist alarm raised", "text": text})

    def _sync_watchers(self, params: OperatorParams) -> None:
        """The controller's settings changed: every watcher's controls show them, and in
        mode Auto the holder's too (Auto changed them: the sliders show what is in use) —
        unless the holder has just chosen another mode (not applied yet: kept as chosen)."""
        auto = Mode.parse(params.mode) == Mode.AUTO
        for cid, ui in self.clients.items():
            shown = ui.control.get_params()
            holder_auto = auto and Mode.parse(shown.mode) == Mode.AUTO
            if (holder_auto or not self.arbiter.holds(cid)) and not params_close(shown, params):
                ui.control.set_params(params)


def build_console(
    server: viser.ViserServer,
    source,
    *,
    sensor_positions,
    tube=None,
    rate_hz: float = DISPLAY_HZ,
    start: bool = True,
    arm_base=None,
    recordings_dir=None,
) -> Console:
    """Put the console on ``server`` for ``source`` (a controller, or a SnapshotFeed);
    ``arm_base`` (3,) m: where the configured arm stands (default: core.layout's);
    ``recordings_dir``: the folder the session records into (a Recordings panel)."""
    console = Console(server, source, sensor_positions=sensor_positions, tube=tube,
                      rate_hz=rate_hz, arm_base=arm_base, recordings_dir=recordings_dir)
    return console.start() if start else console


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------
def _int_in(lo: int, hi: int):
    """An argparse type: an integer in [lo, hi], else a one-line error."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be an integer {lo}–{hi}, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}–{hi}, got {v}")
        return v

    return parse


_port = _int_in(1, 65535)
_rt_priority = _int_in(0, 99)


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rrma-console",
        description="Operator console (viser) for RRMA capsule propulsion. "
        "Simulated world unless --config names real hardware.",
    )
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="address to bind (default 127.0.0.1; any other address exposes the "
                   "console on the network and requires the random token printed in the URL)")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help="TCP port (default 8080)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="hardware configuration (TOML/JSON); default: simulated world")
    p.add_argument("--replay", metavar="FILE", default=None,
                   help="show a recorded session (.mcap) instead of the live system")
    p.add_argument("--record", metavar="DIR", default="recordings",
                   help="record the session (MCAP) into DIR (default: recordings)")
    p.add_argument("--no-record", action="store_true", help="do not record the session")
    p.add_argument("--twist-action", choices=NET_ROLL_ACTIONS, default="pause",
                   help="what the twist (net-roll) alarm does: warn, pause propulsion "
                   "(default), or unwind (turn the actuator back until the net roll is under "
                   "the unwind threshold)")
    p.add_argument("--in-process", action="store_true",
                   help="run the control loop in this process (default: a process of its "
                   "own, which the display cannot slow)")
    p.add_argument("--rt-priority", type=_rt_priority, default=DEFAULT_RT_PRIORITY,
                   metavar="0-99",
                   help="SCHED_FIFO priority of the loop process's threads (with "
                   "--in-process: of the loop thread) (default "
                   f"{DEFAULT_RT_PRIORITY}; 0: normal scheduling; refused without the "
                   "privilege: normal scheduling, with a warning)")
    p.add_argument("--stop-on-recording-failure", action="store_true",
                   help="stop propulsion when the recording fails (disk full, …); without "
                   "it a failure is shown and notified, and propulsion goes on")
    foxglove_live.add_argument(p)  # --foxglove [PORT]: the live Foxglove view
    return p


def network_warning(host: str) -> str | None:
    """The warning printed when the console binds to anything but the loopback."""
    if host in LOCAL_HOSTS:
        return None
    return (f"WARNING: binding to {host}: the console is exposed on the network; it requires "
            "the access token in the printed URL — anyone who has that URL and can reach "
            "this port can move the magnet.")


def _fail(parser: argparse.ArgumentParser, msg: str) -> int:
    print(f"{parser.prog}: error: {msg}", file=sys.stderr)
    return 2


@dataclass
class _Session:
    """What ``main`` opened, closed in reverse order whatever happened."""

    system: LiveSystem | LoopProcess | None = None
    feed: Any = None  # console.replay.ReplayFeed
    server: viser.ViserServer | None = None
    console: Console | None = None

    def close(self) -> None:
        for part in (self.system, self.feed, self.console, self.server):
            if part is None:
                continue
            try:
                (part.stop if isinstance(part, Console | viser.ViserServer) else part.close)()
            except Exception:  # noqa: BLE001 - close the rest; the failure is logged
                log.exception("rrma-console: closing %s failed", type(part).__name__)


def _open_source(args, parser, session: _Session) -> dict | int:
    """The console's source (the live system or a replay) as build_console keywords, or
    the exit code of a one-line error."""
    if args.replay:

        try:
            feed = session.feed = ReplayFeed(args.replay, autoplay=False)  # Play starts it
        except (OSError, ValueError) as e:
            return _fail(parser, f"--replay {args.replay}: {e}")
        return {"source": feed, "sensor_positions": feed.sensor_positions, "tube": None}
    try:
        system = session.system = _live_system(args)
    except (OSError, ValueError, RuntimeError, HardwareError) as e:
        flag = f"--config {args.config}" if args.config else "simulated world"
        return _fail(parser, f"{flag}: {e}")
    return {"source": system, "sensor_positions": system.sensor_positions,
            "tube": system.tube, "arm_base": system.arm_base,
            "recordings_dir": None if args.no_record else args.record}


def _live_system(args) -> LiveSystem | LoopProcess:
    """The live system: its control loop in a process of its own (hardware.loop_process),
    or in this one with ``--in-process``."""
    record_dir = None if args.no_record else args.record
    if getattr(args, "foxglove", None) is not None and not args.in_process:
        # the live Foxglove view taps the recorder of the loop: it runs in this process
        print("rrma-console: --foxglove: the control loop runs in this process "
              "(as with --in-process)", flush=True)
        args.in_process = True
    if args.in_process:
        return LiveSystem(args.config, record_dir,
                          stop_on_recording_failure=args.stop_on_recording_failure,
                          twist_action=args.twist_action, rt_priority=args.rt_priority or None)

    return LoopProcess(
        config=args.config, record_metadata={"tool": "rrma-console",
                                             "session_id": uuid.uuid4().hex},
        record=None if record_dir is None else default_recording_path(record_dir,
                                                                      prefix="console"),
        stop_on_recording_failure=args.stop_on_recording_failure,
        controller=controller_overrides(args.twist_action),
        rt_priority=args.rt_priority or None)


def _serve(args, session: _Session, stop: threading.Event) -> None:
    """Run until ``stop``; print the URL, then the loop summary."""
    system, feed, console, server = session.system, session.feed, session.console, \
        session.server
    assert console is not None and server is not None
    if feed is not None:  # replay: timeline slider, play/pause, speed (console.replay)
        feed.add_timeline(server.gui, on_seek=console.scene.reset_trail)
        feed.start()
    if system is not None:
        system.start()
    token = server.policy.token if isinstance(server, GuardedServer) else None
    urls = console_urls(args.host, server.get_port(), token)
    print(f"Open {' or '.join(urls)} in a browser (Ctrl-C to quit)", flush=True)
    while not stop.wait(0.5):
        pass
    print("rrma-console: shutting down (stopping propulsion)", file=sys.stderr)
    if system is not None:
        system.close()  # (again in _Session.close: safe twice) the summary is complete now
        summary = system.loop_summary()
        if console.step_ms:
            summary["display_step_ms_p99"] = float(np.percentile(console.step_ms, 99))
        print("rrma-console: loop summary " + json.dumps(summary), file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.replay and args.config:
        return _fail(parser, "--replay and --config are mutually exclusive")
    try:  # before anything starts: viser would retry an unusable address forever
        policy = AccessPolicy.for_host(args.host)
    except ValueError as e:
        return _fail(parser, f"--host {args.host}: {e}")
    if not policy.loopback:
        print(network_warning(args.host) or "", file=sys.stderr)
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    old_switch = sys.getswitchinterval()
    session = _Session()
    try:
        opened = _open_source(args, parser, session)
        if isinstance(opened, int):
            return opened
        session.server = GuardedServer(args.host, args.port, policy, label="rrma-console",
                                       verbose=False)
        session.console = build_console(session.server, **opened)
        if foxglove_live.start(args, session.system, policy) == 2:  # --foxglove [PORT]
            return 2
        # the 100 Hz loop shares the interpreter with the display and the web server:
        # switch threads every 1 ms (default 5 ms) so a tick never waits long for the GIL
        sys.setswitchinterval(0.001)
        _serve(args, session, stop)
        return 0
    finally:
        session.close()
        if session.system is not None:  # the devices' true state, not a promise
            print(f"rrma-console: {session.system.describe_close()}", file=sys.stderr)
        for s, h in old.items():
            signal.signal(s, h)
        sys.setswitchinterval(old_switch)


if __name__ == "__main__":
    raise SystemExit(main())
