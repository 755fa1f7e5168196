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

Structure: :func:`build_console` puts a :class:`Console` on a viser server for any
*source* with a ``snapshot`` attribute (the latest :class:`Snapshot`) and, if it
can be commanded, a thread-safe ``submit(Command)`` — the live
:class:`core.controller.Controller`, or a :class:`console.feed.SnapshotFeed`
driven by a recording. The console only displays Snapshots and static geometry;
it never computes physics.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from console import foxglove_live  # --foxglove (console/foxglove_live.py)
from console.access import AccessPolicy, GuardedServer, console_urls, guard_gui_updates
from console.indicators import (
    UNCOMMANDED_SPEED_MM_S,
    LoopHealth,
    MotionWatch,
    StateBanner,
    TwistAlarmLatch,
    direction_text,
    located,
    roll_gauge_html,
    tube_progress_text,
)
from console.minimap import minimap_svg
from console.panels import (
    CAMERA_PRESETS,
    FOCUS_DISTANCE_M,
    AlertBanner,
    AutopilotPanel,
    ControlArbiter,
    ControlPanel,
    PlotsPanel,
    StatusPanel,
    TwistPanel,
    ViewPanel,
    client_label,
    params_close,
    recording_label,
)
from console.safety import LOOP_STALE_S, TOAST_S, SafetyWatch  # noqa: F401 (re-exported)
from console.scene import SceneView, field_legend_html
from console.scene_aids import scene_legend_html
from core.control_types import Command, CommandKind, ControllerState, OperatorParams, Snapshot
from core.controller.config import NET_ROLL_ACTIONS
from core.runner import RealtimeRunner
from core.schedules import Mode
from core.session import LiveSession, RecordingStatus, SessionView, require
from hardware.base import HardwareError
from hardware.loop_process import LoopProcess
from hardware.system import FrameTap, InProcessSession, geometry, runner_stats

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
#: Scene refresh rate (Hz): the browser needs ≥ 20 Hz; the control loop runs at 100 Hz
#: on its own thread and never waits for the display.
DISPLAY_HZ = 25.0
STATUS_EVERY = 5  # display steps between status-text updates (5 Hz)
PLOTS_EVERY = 10  # display steps between plot refreshes (2.5 Hz)
MINIMAP_EVERY = 25  # display steps between minimap redraws (1 Hz)
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
#: SCHED_FIFO priority of the loop process (low among real-time priorities: above every
#: normal process, below the kernel's own real-time threads)
DEFAULT_RT_PRIORITY = 10
WARNING_REPEAT_S = 30.0  # a recurring kind of warning is notified at most this often
#: s: a toast for what the state banner or the alarm lines keep on screen anyway (E-stop,
#: fault, loop stopped, twist alarm, failed recording) closes itself after this long, so
#: that toasts do not pile up over the scene
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?")


def warning_kinds(snap: Snapshot) -> tuple[str, ...]:
    """The kind of each of ``snap.warnings``: its code (``Snapshot.warning_codes``); for a
    snapshot without codes (an old recording) its text with the numbers taken out (the
    text may carry a live number: "net roll +78.5 turns …")."""
    if len(snap.warning_codes) == len(snap.warnings):
        return tuple(snap.warning_codes)
    return tuple("text:" + _NUMBER.sub("#", w) for w in snap.warnings)


# ---------------------------------------------------------------------------
# Field magnitudes for the sensor colours (tapped from the controller's frames)
# ---------------------------------------------------------------------------
#: Keeps the latest frame for the sensor colours (hardware.system.FrameTap)
FieldTap = FrameTap


# ---------------------------------------------------------------------------
# The console on one viser server
# ---------------------------------------------------------------------------
@dataclass
class _ClientUI:
    client: viser.ClientHandle
    control: ControlPanel
    view: ViewPanel
    auto: AutopilotPanel | None = None
    access_key: tuple = ()
    followed: np.ndarray | None = None  # the capsule position the camera last followed


class Console:
    """Shared scene, status and plots; per-client control panels arbitrated by
    :class:`ControlArbiter`; a display thread at ``rate_hz`` (see module doc).

    source        : a :class:`core.session.LiveSession` (``read_only`` False: commands,
                    the direct emergency stop, the loop's health, the recording, the
                    event record, a world reset) or a :class:`core.session.SessionView`
                    (a replay, a feed: read-only controls); checked at construction
                    (:func:`core.session.require`: a TypeError names what it lacks)
    sensor_positions : (N, 3) m
    tube          : (centreline (M, 3) m, radius (M,) m) in simulation, else None

    Safety behaviour (docs/console.md): the operator in control disconnecting (or its
    heartbeat, console.access) submits OPERATOR_LOST; a value outside the
    operator-limits table is refused (kept in ``refusals``, recorded through
    ``source.record_event``); a stopped control loop or a failed recording raises a persistent
    red banner (``alerts``), and while the loop is stopped Emergency stop calls
    ``source.emergency_stop_now``.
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
    ):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0 Hz, got {rate_hz}")
        self.server = server
        self.source: SessionView = require(source)
        self.read_only = self.source.read_only
        #: the live session (None for a read-only view)
        self.live: LiveSession | None = None if self.read_only else source
        self._resetting = threading.Lock()
        self.loop_health = LoopHealth()
        self.motion = MotionWatch()
        self.period = 1.0 / rate_hz
        self.arbiter = ControlArbiter()
        self._lock = threading.RLock()
        self._clients: dict[int, _ClientUI] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._steps = 0
        self._last_state: ControllerState | None = None
        self._last_faults: tuple[str, ...] = ()
        self._last_warnings: frozenset[str] = frozenset()
        self._warned_at: dict[str, float] = {}
        self._last_params: OperatorParams | None = None
        self.refusals: deque[dict] = deque(maxlen=1000)  # refused inputs (see _refused)
        self.step_ms: list[float] = []  # display step durations (for benchmarks)

        self._end_told = False
        self._lost_since: float | None = None  # monotonic s when the capsule was lost
        self._scene_failed_at = -math.inf
        self._build_page(server, sensor_positions, tube, arm_base)
        #: loop stopped, direct E-stop, operator lost, recording failed (console.safety)
        self.safety = SafetyWatch(
            self.live, record=self._record, alert=self.alerts.set,
            announce=lambda title, body, color, close_s: self._broadcast(
                title, body, color, close_s=close_s))
        self.arbiter.on_change(self._refresh_access)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    def _build_page(self, server: viser.ViserServer, sensor_positions, tube, arm_base) -> None:
        """The shared page: theme and layout, banners, twist gauge, status, plots and
        minimap (left), the scene and the initial camera."""
        server.gui.configure_theme(
            control_width="large", show_logo=False, show_share_button=False,
            brand_color=(41, 128, 185),
        )
        # layout: controls + status docked right, live plots docked left
        server.gui.main_panel.dock_right()
        server.gui.main_panel.set_width(380)
        guard_gui_updates(server.gui)
        self.state_banner = StateBanner(server.gui, order=0)
        # below the Control folder (order 10): a line appearing must not move the buttons
        self.alerts = AlertBanner(server.gui, order=12)
        self.twist = TwistAlarmLatch()
        self.twist_panel = TwistPanel(server.gui, self._acknowledge_twist, order=15)
        self.status = StatusPanel(server.gui, order=20)
        self._plots_panel = server.gui.add_panel()
        plots_title = "Recorded plots (60 s)" if self.read_only else "Live plots (last 60 s)"
        with self._plots_panel.add_tab(plots_title, viser.Icon.CHART_LINE):
            self.plots = PlotsPanel(server.gui, folder=False)
            self.gui_minimap = server.gui.add_html("")
        self._tube = None if tube is None else np.asarray(tube[0], dtype=float)
        self._tube_length = None if self._tube is None else float(
            np.sum(np.linalg.norm(np.diff(self._tube, axis=0), axis=1)))
        self._plots_panel.dock_left()
        self._plots_panel.set_width(340)
        scene_kw = {} if arm_base is None else {"arm_base": arm_base}
        self.scene = SceneView(server.scene, sensor_positions, tube=tube, **scene_kw)
        self._legend = field_legend_html() + scene_legend_html()
        sp = np.asarray(sensor_positions, dtype=float)
        cx, cy = float(sp[:, 0].mean()), float(sp[:, 1].mean())
        server.initial_camera.fov = math.radians(45.0)
        # the operator's view of the array, close enough to see the capsule and the tube
        server.initial_camera.position = (cx + 0.25, cy - 0.75, 0.58)
        server.initial_camera.look_at = (cx, cy + 0.02, 0.06)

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

    # -- clients ------------------------------------------------------------------
    @property
    def clients(self) -> dict[int, _ClientUI]:
        with self._lock:
            return dict(self._clients)

    def control_panel(self, client_id: int) -> ControlPanel | None:
        ui = self.clients.get(client_id)
        return None if ui is None else ui.control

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
            if cmd.kind == CommandKind.ESTOP and self._estop_direct(cmd.client):
                return
            try:
                submit(cmd)
            except ValueError as e:  # rejected parameters: tell the operator, keep going
                _notify(client, "Not applied", str(e), color="yellow")
                raise

        return send

    # -- the control loop's liveness (console.safety) ------------------------------
    def loop_age(self) -> float | None:
        """s since the controller published its latest snapshot (None: unknown)."""
        return self.safety.loop_age()

    def loop_stopped(self) -> bool:
        return self.safety.loop_stopped()

    def _estop_direct(self, client_name: str) -> bool:
        return self.safety.emergency_stop_direct(client_name)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        guard_gui_updates(client.gui)  # before the panel exists: no input slips past
        send = self._make_send(client)
        panel = ControlPanel(
            client.gui, send,
            may_control=lambda: self.arbiter.holds(cid),
            client_name=client_label(cid),
            initial=self._current_params(),
            on_request_control=lambda: self._request(cid),
            on_release_control=lambda: self.arbiter.release(cid),
            on_refused=lambda field, value, why: self._refused(cid, field, value, why),
            on_reset_world=(lambda: self._reset_world(cid))
            if self.live is not None and self.live.can_reset_world else None,
            order=10,
        )
        auto = AutopilotPanel(client.gui, send, may_control=lambda: self.arbiter.holds(cid),
                              client_name=client_label(cid), order=16)
        view = ViewPanel(client.gui, order=40, legend_html=self._legend,
                         on_camera=lambda name: self._camera(client, name))
        with self._lock:
            self._clients[cid] = _ClientUI(client, panel, view, auto=auto)
        if not self.read_only:
            self.arbiter.connect(cid)
        self._refresh_access()

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)
        if self.arbiter.disconnect(client.client_id) and not self.read_only:
            self._operator_lost(client.client_id)

    def _operator_lost(self, cid: int) -> None:
        self.safety.operator_lost(client_label(cid))

    def _record(self, kind: str, details: dict) -> None:
        if self.live is None:
            return
        try:
            self.live.record_event(kind, details)
        except Exception:  # noqa: BLE001 - what happened stands; its record is lost
            log.exception("rrma-console: recording the %s event failed", kind)

    def _refused(self, cid: int, field: str, value: object, why: str) -> None:
        """A shown value outside the operator-limits table (ControlPanel refused it):
        kept in ``refusals``, recorded through ``source.record_event``, logged, and the client
        told."""
        name = client_label(cid)
        shown = repr(value)
        shown = shown if len(shown) <= 40 else shown[:37] + "..."
        event = {"client": name, "field": field, "value": shown, "reason": why,
                 "t_monotonic": time.monotonic()}
        self.refusals.append(event)
        log.warning("rrma-console: refused %s = %s from %s: %s", field, shown, name, why)
        self._record("refused_input", event)
        ui = self.clients.get(cid)
        if ui is not None:
            _notify(ui.client, "Refused", f"{why} (got {shown}); the control shows the last "
                    "accepted value.", color="yellow", close_s=8)

    def _request(self, cid: int) -> None:
        granted = self.arbiter.request(cid)
        ui = self.clients.get(cid)
        if ui is None:
            return
        if granted:
            _notify(ui.client, "Control", "You have control.", color="green", close_s=4)
        else:
            _notify(ui.client, "Control requested",
                    "Waiting for the operator in control to hand over.", close_s=6)
            holder_id = self.arbiter.holder
            holder = None if holder_id is None else self.clients.get(holder_id)
            if holder is not None:
                _notify(holder.client, "Control requested",
                        f"{client_label(cid)} asks for control: press “Hand over control”.",
                        color="yellow", close_s=10)

    def _refresh_access(self) -> None:
        snap = self.source.snapshot
        state = None if snap is None else ControllerState(snap.state)
        holder = self.arbiter.holder
        n_req = len(self.arbiter.requests)
        for cid, ui in self.clients.items():
            holds = self.arbiter.holds(cid)
            key = (holds, state, holder, n_req, self.read_only)
            if key == ui.access_key:
                continue
            became_holder = holds and not ui.control.controlling
            if self.read_only:
                banner = "**Replay** — read-only: this console shows a recording."
            elif holds:
                banner = "**You have control.**"
                if n_req:
                    banner += f" {n_req} console(s) ask for control."
            elif holder is None:
                banner = "**Control is free** — press *Take control*."
            else:
                banner = ("**Watching** — another console has control; controls are locked. "
                          "Emergency stop stays available.")
            ui.control.gui_request.label = "Take control" if holder is None else "Request control"
            if became_holder and snap is not None:
                ui.control.set_params(snap.params)
            ui.control.set_access(holds, state, banner=banner, requesters=n_req)
            ui.access_key = key

    # -- display loop --------------------------------------------------------------
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period
            try:
                self.step()
            except Exception:  # the display must never take the console down
                log.exception("console display step failed")
            delay = next_t - time.monotonic()
            if delay < -self.period:  # fell behind (e.g. GC pause): do not burst
                next_t = time.monotonic()
                delay = 0.0
            if delay > 0:
                self._stop.wait(delay)

    def step(self) -> None:
        """One display update: scene, then (less often) status text, plots, notifications."""
        t0 = time.perf_counter()
        snap: Snapshot | None = self.source.snapshot
        field = self.source.field_magnitudes()
        state = None if snap is None else ControllerState(snap.state)
        if state == ControllerState.ACQUIRING and self._last_state in (
            None, ControllerState.IDLE
        ):
            self.scene.reset_trail()
        with self.server.atomic():
            try:
                self.scene.update(snap, field)
            except Exception:  # noqa: BLE001 - the banner and status must still update
                self._scene_failed()
            self._follow_cameras()
        self.plots.add(snap)
        self.loop_health.observe(snap)
        self.motion.observe(snap)
        if self.twist.observe(snap):
            self._twist_raised()
        self._steps += 1
        if state != self._last_state:
            self._on_state_change(snap)
        if snap is not None:
            self._notify_new(snap)
            if self._last_params is None or not params_close(snap.params, self._last_params):
                self._sync_watchers(snap.params)
                self._last_params = snap.params
        self.safety.check_loop()
        if self._steps % STATUS_EVERY == 0 or state != self._last_state:
            self._refresh_status(snap)
        if self._steps % PLOTS_EVERY == 0:
            self.plots.refresh()
        if self._steps % MINIMAP_EVERY == 1:
            self._refresh_minimap(snap)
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

    def _refresh_status(self, snap: Snapshot | None) -> None:
        """Status text and the state banner (5 Hz, and at every change of state)."""
        status = self.source.recording()
        recording = recording_label(status)
        self.safety.check_recording(status, recording)
        stats = None
        if self.live is not None:
            try:
                stats = self.live.loop_stats()
            except Exception:  # noqa: BLE001 - the health line says "—" instead
                log.debug("loop statistics unavailable", exc_info=True)
        loop = None if self.read_only else self.loop_health.report(stats)
        motion = self.motion.report(snap)
        twist_deg = None
        if snap is not None and snap.truth is not None and math.isfinite(snap.truth.twist_rad):
            twist_deg = math.degrees(snap.truth.twist_rad)
        roll = None
        if snap is not None:
            self.twist_panel.update(
                roll_gauge_html(snap.net_roll_turns, snap.net_roll_alarm_turns,
                                snap.twist_alarm_action, snap.net_roll_unwind_to_turns,
                                twist_deg),
                self.twist.text if self.twist.raised else None)
            roll = (f"Net roll: {snap.net_roll_turns:+.2f} turns (gauge under *Twist / net "
                    "roll*)" + ("" if twist_deg is None else
                                f" · tube twist (sim) {twist_deg:+.0f}°"))
        for cid, ui in self.clients.items():
            if ui.auto is not None:
                ui.auto.update(snap, self.arbiter.holds(cid))
        self.status.update(snap, recording, loop=loop, motion=motion, roll=roll,
                           tube=tube_progress_text(None if snap is None else snap.truth,
                                                   self._tube_length, motion))
        detail, extra = self._banner_lines(snap, loop, motion)
        self.state_banner.update(snap, detail=detail, loop_stopped=self.safety.loop_down,
                                 extra=tuple(extra),
                                 action="use the Replay timeline (Play, Time, speed)."
                                 if self.read_only else None)

    def _banner_lines(self, snap: Snapshot | None, loop, motion) -> tuple[str, list[str]]:
        """The banner's detail (mode and direction of motion while propelling) and its
        alarm lines: localization lost, end of tube, twist alarm, loop degraded, motion
        against the heading or while not propelled."""
        extra: list[str] = []
        lost = self._lost_text(snap)
        if lost:
            extra.append(lost)
        if self.safety.recording_failed:
            extra.append("RECORDING FAILED: this session is not being recorded")
        end = self._check_end_of_tube(snap)
        if end:
            extra.append(end)
        if self.twist.raised:
            extra.append(self.twist.text)
        if loop is not None and loop.degraded:
            extra.append("Loop degraded: " + "; ".join(loop.degraded))
        detail = "REPLAY of a recording (read-only)" if self.read_only else ""
        propelling = snap is not None and ControllerState(snap.state) == \
            ControllerState.PROPELLING
        if propelling and not self.read_only:
            assert snap is not None
            v = snap.speed_m_s * 1e3
            detail = f"{snap.params.mode} · {direction_text(v)}"
            if v < -UNCOMMANDED_SPEED_MM_S:
                extra.append(f"Capsule moving BACKWARD {-v:.1f} mm/s, against the heading: "
                             "Stop if this is not intended")
        elif motion.uncommanded:
            extra.append("Capsule moving while not propelled: "
                         + direction_text(motion.speed_mm_s))
        return detail, extra

    def _lost_text(self, snap: Snapshot | None) -> str | None:
        """The banner line while the localizer has lost the capsule (its estimate has no
        finite position): since when, and where the scene shows it."""
        est = None if snap is None else snap.estimate
        if est is None or located(est):
            self._lost_since = None
            return None
        if self._lost_since is None:
            self._lost_since = time.monotonic()
            self._record("console", {"note": "localization lost"})
        lost_s = time.monotonic() - self._lost_since
        return (f"LOCALIZATION LOST for {lost_s:.0f} s: the capsule is not located "
                "(grey in the scene where it was last located)")

    def _refresh_minimap(self, snap: Snapshot | None) -> None:
        truth = None if snap is None else snap.truth
        tp = None if truth is None else truth.capsule_position_m
        est = None if snap is None else snap.estimate
        svg = minimap_svg(self.scene.sensor_positions, self._tube, self.scene.trail.points(),
                          est.position if est is not None and located(est) else None,
                          None if tp is None else tp[:2],
                          truth is not None and truth.finished)
        if svg != self.gui_minimap.content:
            self.gui_minimap.content = svg

    def _check_end_of_tube(self, snap: Snapshot | None) -> str | None:
        """Simulation only: the banner line (and one notification) once the capsule has
        reached the end of the known tube."""
        finished = bool(snap is not None and snap.truth is not None and snap.truth.finished)
        if not finished:
            self._end_told = False
            return None
        text = "END OF TUBE (sim): the capsule reached the end of the simulated tube."
        if not self._end_told:
            self._end_told = True
            self._broadcast("End of tube", text + " Stop, or Reset world to start again.",
                            "blue", close_s=TOAST_S)
        return text

    def _reset_world(self, cid: int) -> None:
        """Reset world (the holder, while nothing moves): the source rebuilds the system
        (``reset_world()``) in a thread of its own; the display starts afresh."""
        snap = self.source.snapshot
        state = None if snap is None else ControllerState(snap.state)
        ui = self.clients.get(cid)
        if not self.arbiter.holds(cid) or state not in (ControllerState.IDLE,
                                                        ControllerState.FAULT,
                                                        ControllerState.ESTOP):
            if ui is not None:
                _notify(ui.client, "Not reset", "Reset world needs control and an idle, "
                        "faulted or emergency-stopped system (press Stop first).",
                        color="yellow", close_s=6)
            return
        if not self._resetting.acquire(blocking=False):
            return
        name = client_label(cid)
        self._record("console", {"note": "reset world", "client": name})
        self._broadcast("Reset world", f"By {name}: rebuilding the system…", "blue", close_s=5)

        def run() -> None:
            try:
                assert self.live is not None
                self.live.reset_world()
                self.scene.reset_trail()
                self.motion.reset()
                self.twist.acknowledge()
                self.plots.history.clear()
                self._broadcast("Reset world", "A fresh world: the capsule is back at the "
                                "start.", "green", close_s=6)
            except Exception as e:  # noqa: BLE001 - told to every page, logged
                log.exception("rrma-console: reset world failed")
                self._broadcast("Reset world failed", f"{type(e).__name__}: {e}", "red")
            finally:
                self._resetting.release()

        threading.Thread(target=run, name="console-reset-world", daemon=True).start()

    def _twist_raised(self) -> None:
        text = self.twist.text
        log.warning("rrma-console: %s", text)
        self._broadcast("Twist alarm", text, "red", close_s=TOAST_S)
        self._record("console", {"note": "twist alarm raised", "text": text})

    def _acknowledge_twist(self, client_id: int | None) -> None:
        """The twist alarm's message is cleared by the operator in control only."""
        ui = None if client_id is None else self.clients.get(client_id)
        if not self.read_only and not self.arbiter.holds(client_id):
            if ui is not None:
                _notify(ui.client, "Not acknowledged", "Only the operator in control can "
                        "acknowledge the twist alarm.", color="yellow", close_s=6)
            return
        name = "local" if client_id is None else client_label(client_id)
        self._record("console", {"note": "twist alarm acknowledged", "client": name,
                                 "text": self.twist.text})
        self.twist.acknowledge()
        self._refresh_status(self.source.snapshot)

    def _on_state_change(self, snap: Snapshot | None) -> None:
        self._refresh_access()
        if snap is None:
            return
        state = ControllerState(snap.state)
        if state == ControllerState.ESTOP:
            self._broadcast("Emergency stop", snap.reason or "Motor and arm stopped.", "red",
                            close_s=TOAST_S)
        elif state == ControllerState.FAULT:
            self._broadcast("Fault", snap.reason or "Propulsion stopped.", "red",
                            close_s=TOAST_S)

    def _notify_new(self, snap: Snapshot) -> None:
        faults = tuple(snap.faults)
        for f in faults:
            if f not in self._last_faults and ControllerState(snap.state) not in (
                ControllerState.ESTOP, ControllerState.FAULT
            ):
                self._broadcast("Fault", f, "red", close_s=TOAST_S)
        self._last_faults = faults
        # notify per kind of warning (its code), once while it persists and at most every
        # WARNING_REPEAT_S
        now = time.monotonic()
        kinds: dict[str, str] = {}
        for code, w in zip(warning_kinds(snap), snap.warnings, strict=True):
            kinds.setdefault(code, w)
        for kind, text in kinds.items():
            if kind in self._last_warnings:
                continue
            if now - self._warned_at.get(kind, -math.inf) >= WARNING_REPEAT_S:
                self._broadcast("Warning", text, "yellow", close_s=8)
                self._warned_at[kind] = now
        self._last_warnings = frozenset(kinds)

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

    def _look_point(self) -> np.ndarray:
        """What the camera presets look at: the capsule, else the array's centre at the
        tube's height."""
        p = self.scene.capsule_position
        if p is not None:
            return np.asarray(p, dtype=float)
        return np.array([*self.scene.sensor_positions.mean(axis=0)[:2], 0.06])

    def _camera(self, client: viser.ClientHandle, name: str) -> None:
        """A camera preset (CAMERA_PRESETS) or "Focus capsule" (same view direction, from
        FOCUS_DISTANCE_M) for one client."""
        target = self._look_point()
        cam = client.camera
        if name == "Focus capsule":
            try:
                d = np.asarray(cam.position) - np.asarray(cam.look_at)
            except AssertionError:  # camera not reported yet
                d = np.array(CAMERA_PRESETS["Operator"])
            offset = d / max(float(np.linalg.norm(d)), 1e-9) * FOCUS_DISTANCE_M
        elif name in CAMERA_PRESETS:
            offset = np.array(CAMERA_PRESETS[name])
        else:
            return
        with client.atomic():
            # position first: viser's client keeps the camera's offset to its old target
            # when the position comes second (the look-at would be lost)
            cam.position = target + offset
            cam.look_at = target
        ui = self.clients.get(client.client_id)
        if ui is not None:
            ui.followed = target

    def _follow_cameras(self) -> None:
        """Move each following camera with the capsule (translate look-at and position by
        the capsule's displacement): the operator's zoom and orbit are kept."""
        p = self.scene.capsule_position
        if p is None:
            return
        p = np.asarray(p, dtype=float)
        for ui in self.clients.values():
            if not ui.view.follow:
                ui.followed = None
                continue
            cam = ui.client.camera
            try:
                if ui.followed is None:  # just switched on: centre on the capsule
                    delta = p - np.asarray(cam.look_at)
                else:
                    delta = p - ui.followed
                if np.linalg.norm(delta) < 1e-3:  # < 1 mm: leave the camera (and the
                    continue                      # wheel) alone
                look_at, position = np.asarray(cam.look_at), np.asarray(cam.position)
                with ui.client.atomic():  # (position first: see _camera)
                    cam.position = position + delta
                    cam.look_at = look_at + delta
                ui.followed = p
            except (AssertionError, ValueError):  # camera not reported yet
                continue

    def _broadcast(self, title: str, body: str, color: str, close_s: float | None = None):
        for ui in self.clients.values():
            _notify(ui.client, title, body, color=color, close_s=close_s)


def _notify(client, title: str, body: str, color: str | None = None,
            close_s: float | None = None) -> None:
    try:
        client.add_notification(title, body, color=color, auto_close_seconds=close_s)
    except Exception:  # noqa: BLE001 (a vanished client must not break the caller)
        log.debug("notification to client failed", exc_info=True)


def controller_overrides(twist_action: str | None) -> dict | None:
    """ControllerConfig overrides for the console's options (None: the configuration's)."""
    return None if twist_action is None else {"net_roll_action": twist_action}


def build_console(
    server: viser.ViserServer,
    source,
    *,
    sensor_positions,
    tube=None,
    rate_hz: float = DISPLAY_HZ,
    start: bool = True,
    arm_base=None,
) -> Console:
    """Put the console on ``server`` for ``source`` (a controller, or a SnapshotFeed);
    ``arm_base`` (3,) m: where the configured arm stands (default: core.layout's)."""
    console = Console(server, source, sensor_positions=sensor_positions, tube=tube,
                      rate_hz=rate_hz, arm_base=arm_base)
    return console.start() if start else console


# ---------------------------------------------------------------------------
# The live system (hardware.system.build_system) as the console shows it
# ---------------------------------------------------------------------------
class LiveSystem:
    """The one system (``hardware.system.build_system``, real-time runner) in this
    process as the console's :class:`core.session.LiveSession`: what to draw (sensors,
    tube, arm base) and the session itself, delegated to the system's
    :class:`hardware.system.InProcessSession` — which Reset world replaces with a new
    one while the console stays."""

    read_only = False
    can_reset_world = True

    def __init__(self, config_path: str | None = None, record_dir: str | None = None,
                 stop_on_recording_failure: bool = False, twist_action: str | None = None,
                 controller: dict | None = None, rt_priority: int | None = None):
        try:
            from core.recording import default_recording_path
            from hardware.system import build_system
        except ImportError as e:  # a part of the stack is missing from this install
            raise RuntimeError(f"the live console needs {e.name}, which is not available") from e
        self._build_system, self._recording_path = build_system, default_recording_path
        overrides = {**(controller or {}), **(controller_overrides(twist_action) or {})}
        self._args = (config_path, record_dir, stop_on_recording_failure, overrides or None)
        self._rt_priority = rt_priority  # the loop thread's SCHED_FIFO priority, or None
        self._lock = threading.RLock()
        self.field = FieldTap()
        self._build()

    def _build(self) -> None:
        config_path, record_dir, stop_on_failure, overrides = self._args
        record = None if record_dir is None else self._recording_path(record_dir,
                                                                      prefix="console")
        self.system = self._build_system(config_path, runner="realtime", record=record,
                                         record_metadata={"tool": "rrma-console"},
                                         stop_on_recording_failure=stop_on_failure,
                                         controller=overrides, rt_priority=self._rt_priority)
        sys_ = self.system
        self.config, self.devices, self.world = sys_.config, sys_.devices, sys_.world
        self.controller, self.runner, self.recorder = sys_.controller, sys_.runner, sys_.recorder
        assert sys_.source is not None
        self.source: InProcessSession = sys_.source
        array = sys_.array
        self.sensor_positions = np.asarray(array.sensor_positions, dtype=float)
        self.field.set_calibration(getattr(array, "calibration", None))
        self.controller.subscribe_frames(self.field)

    # -- the console's source ---------------------------------------------------
    @property
    def snapshot(self) -> Snapshot | None:
        return self.source.snapshot

    @property
    def params(self) -> OperatorParams:
        return self.controller.params

    def submit(self, cmd: Command) -> None:
        self.source.submit(cmd)

    def emergency_stop_now(self, client: str = "local") -> None:
        self.source.emergency_stop_now(client)

    def reset_world(self) -> None:
        """Close the system (propulsion stopped, devices safe, recording closed) and build
        it again from the same configuration: a fresh simulated world (on hardware: the
        devices reopened). Blocks until the new loop runs."""
        with self._lock:
            self.system.close()
            self._build()
            self.start()

    @property
    def arm_base(self) -> np.ndarray:
        """Where the configured arm's base stands (bed frame, m)."""
        return geometry(self.system).arm_base

    @property
    def tube(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(centreline (M, 3) m, radius (M,) m) of the simulated lumen, None on hardware."""
        return geometry(self.system).tube

    def loop_stats(self) -> dict:
        """The real-time runner's statistics: ``ticks``, ``missed_ticks``, ``tick_ms_p99``
        (over the last 500 ticks, ms), ``period_s``."""
        return runner_stats(self.runner)

    def recording(self) -> RecordingStatus:
        return self.source.recording()

    def field_magnitudes(self) -> np.ndarray | None:
        """|B| per sensor (N,) T of the latest frame (the sensor colours)."""
        return self.field.magnitudes()

    def loop_summary(self) -> dict:
        """The runner's summary (ticks, tick p50/p99, missed ticks, …)."""
        runner = self.runner
        assert isinstance(runner, RealtimeRunner)  # the console runs in real time
        return dict(runner.stats.summary())

    def describe_close(self) -> str:
        return self.system.describe_close()

    def record_event(self, kind: str, details: dict) -> None:
        """Record a console event (kind, details) on the session's /events channel."""
        self.source.record_event(kind, details)

    def start(self) -> None:
        self.system.start()

    def close(self) -> None:
        """Stop propulsion, stop the loop, leave the devices safe, close the recording."""
        self.system.close()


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
        from console.replay import ReplayFeed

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
            "tube": system.tube, "arm_base": system.arm_base}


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
    from core.recording import default_recording_path

    return LoopProcess(
        config=args.config, record_metadata={"tool": "rrma-console"},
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
