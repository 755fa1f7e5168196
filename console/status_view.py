"""The console's words about the session, refreshed at 5 Hz and at every change of
state: Status, the state banner and its alarm lines (localization lost, recording
failed, end of tube, twist alarm, loop degraded, motion against the heading or while not
propelled), the twist gauge, the Auto panels, and (1 Hz) the minimap."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

from console.alarm_view import AlarmPanel
from console.alarms import AlarmManager, Condition, banner_line
from console.clients import ClientRegistry
from console.indicators import (
    UNCOMMANDED_SPEED_MM_S,
    ForceWatch,
    LoopHealth,
    MotionWatch,
    PathPosition,
    TwistAlarmLatch,
    direction_text,
    located,
    roll_gauge_html,
    signed_mm,
    strip_readings_html,
    tube_progress_text,
)
from console.minimap import minimap_svg
from console.notifier import Broadcast
from console.page import Page
from console.panels import ControlArbiter, recording_label
from console.safety import TOAST_S, SafetyWatch
from core.control_types import ControllerState, Snapshot
from core.session import LiveSession, SessionView

log = logging.getLogger(__name__)

REPLAY_ACTION = "use the Replay timeline (Play, Time, speed)."


class StatusView:
    """Writes the shared page's status parts from the latest snapshot (module doc)."""

    def __init__(self, page: Page, source: SessionView, live: LiveSession | None, *,
                 safety: SafetyWatch,
                 loop_health: LoopHealth, motion: MotionWatch, twist: TwistAlarmLatch,
                 path: PathPosition | None = None, alarms: AlarmManager | None = None,
                 forces: ForceWatch | None = None,
                 clients: ClientRegistry, arbiter: ControlArbiter,
                 record: Callable[[str, dict], object], broadcast: Broadcast,
                 clock: Callable[[], float] = time.monotonic):
        self.page, self.source = page, source
        self.read_only, self.live = source.read_only, live
        self.safety, self.loop_health, self.motion, self.twist = safety, loop_health, motion, twist
        self.path = PathPosition() if path is None else path
        self.alarms = AlarmManager() if alarms is None else alarms
        self.forces = ForceWatch() if forces is None else forces
        #: console.alarm_view.AlarmPanel, set by the Console
        self.alarm_panel: AlarmPanel | None = None
        self.clients, self.arbiter = clients, arbiter
        self._record, self._broadcast, self.clock = record, broadcast, clock
        self._end_told = False
        self._lost_since: float | None = None  # clock s when the capsule was lost
        self._located_once = False  # the capsule was located in this world

    def refresh(self, snap: Snapshot | None) -> None:
        """Status text, the twist gauge, the Auto panels and the state banner."""
        status = self.source.recording()
        recording = recording_label(status)
        self.safety.check_recording(status, recording)
        loop = None if self.read_only else self.loop_health.report(self._loop_stats())
        motion = self.motion.report(snap)
        twist_deg = None
        if snap is not None and snap.truth is not None and math.isfinite(snap.truth.twist_rad):
            twist_deg = math.degrees(snap.truth.twist_rad)
        roll = None
        if snap is not None:
            self.page.twist_panel.update(
                roll_gauge_html(snap.net_roll_turns, snap.net_roll_alarm_turns,
                                snap.twist_alarm_action, snap.net_roll_unwind_to_turns,
                                twist_deg),
                self.twist.text if self.twist.raised else None)
            roll = (f"Net roll: {snap.net_roll_turns:+.2f} turns (gauge under *Twist / net "
                    "roll*)" + ("" if twist_deg is None else
                                f" · tube twist (sim) {twist_deg:+.0f}°"))
        readings = strip_readings_html(snap, self.path, motion)
        for cid, ui in self.clients.all().items():
            ui.control.show_readings(readings)
            if snap is not None:
                ui.control.show_force_limit(snap.force_limit_N)
            if ui.auto is not None:
                ui.auto.update(snap, self.arbiter.holds(cid))
        self.page.status.update(snap, recording, loop=loop, motion=motion, roll=roll,
                                tube=tube_progress_text(None if snap is None else snap.truth,
                                                        self.page.tube_length_m, motion),
                                path=self.path)
        detail, extra = self.banner_lines(snap, loop, motion)
        if self.alarm_panel is not None:
            self.alarm_panel.update()
        self.page.state_banner.update(snap, detail=detail, loop_stopped=self.safety.loop_down,
                                      extra=tuple(extra),
                                      action=REPLAY_ACTION if self.read_only else None,
                                      urgent=len(self.alarms.unacknowledged_high),
                                      replay=self.read_only)

    def _loop_stats(self) -> dict | None:
        if self.live is None:
            return None
        try:
            return self.live.loop_stats()
        except Exception:  # noqa: BLE001 - the health line says "—" instead
            log.debug("loop statistics unavailable", exc_info=True)
            return None

    def conditions(self, snap: Snapshot | None, loop, motion) -> dict[str, Condition]:
        """The alarm conditions present now (console.alarms.SPECS' codes), each with its
        live text and engineering detail."""
        out: dict[str, Condition] = {}
        lost = self.lost_text(snap)
        if lost and (self._located_once or snap is not None and ControllerState(
                snap.state) != ControllerState.IDLE):
            # (not while idle before the capsule was ever located: a start-up, no alarm)
            out["lost"] = Condition(lost, "the localizer's estimate has no finite position")
        if self.safety.recording_failed:
            out["recording"] = Condition("this session is not being recorded",
                                         str(self.source.recording().error or ""))
        end = self.end_of_tube(snap)
        if end:
            out["end_of_tube"] = Condition(end)
        if self.twist.raised or self.twist.active:
            out["twist"] = Condition(self.twist.summary, f"twist alarm phase "
                                     f"{self.twist.phase or '—'}, action "
                                     f"{self.twist.action or '—'}")
        if loop is not None and loop.degraded:
            out["loop"] = Condition("; ".join(loop.degraded), loop.text())
        if snap is not None and ControllerState(snap.state) == ControllerState.FAULT:
            out["fault"] = Condition(snap.reason or "a device stopped answering",
                                     "; ".join(snap.faults))
        over = self.forces.over_limit(snap)
        if over is not None:
            assert snap is not None
            out["force"] = Condition(
                f"{over:.0f} mN, the limit is {snap.force_limit_N * 1e3:.0f} mN",
                f"model force |F| (d {snap.params.d * 1e3:.0f} mm, "
                f"α {math.degrees(snap.params.alpha):.0f}°)")
        stuck = self.forces.obstruction(snap)
        if stuck is not None:
            out["obstruction"] = Condition(
                f"not moving, the force rose from {stuck[1]:.0f} to {stuck[0]:.0f} mN",
                "stuck (Auto recovering or asking, or paused as stuck) with the model force "
                "≥ 1.5× its median over the first 5 s of propulsion")
        propelling = snap is not None and ControllerState(snap.state) == \
            ControllerState.PROPELLING
        if propelling and not self.read_only:
            assert snap is not None
            v = snap.speed_m_s * 1e3
            if v < -UNCOMMANDED_SPEED_MM_S:
                out["backward"] = Condition(
                    f"{-v:.1f} mm/s against the heading; "
                    f"{signed_mm(self.path.since_start_mm)} mm along the path since Start",
                    "speed of the filtered path over the controller's speed window")
        elif motion.uncommanded:
            out["uncommanded"] = Condition(direction_text(motion.speed_mm_s),
                                           "speed of the estimates over the last 2 s")
        return out

    def banner_lines(self, snap: Snapshot | None, loop, motion) -> tuple[str, list[str]]:
        """The banner's detail (mode and direction of motion while propelling) and its
        alarm lines: the latched alarms, most urgent first (console.alarms; a technical
        one never before a clinical one)."""
        events = self.alarms.update(self.conditions(snap, loop, motion))
        for ev in events:
            if ev.kind == "raised" and ev.priority == "HIGH" and ev.clinical:
                self._broadcast("Alarm (recorded)" if self.read_only else "Alarm", ev.text,
                                "red", TOAST_S)
        extra = [banner_line(a) for a in self.alarms.alarms]
        detail = "REPLAY of a recording (read-only)" if self.read_only else ""
        if snap is not None and ControllerState(snap.state) == ControllerState.PROPELLING \
                and not self.read_only:
            detail = f"{snap.params.mode} · {direction_text(snap.speed_m_s * 1e3)}"
        return detail, extra

    def lost_text(self, snap: Snapshot | None) -> str | None:
        """The banner line while the localizer has lost the capsule (its estimate has no
        finite position): since when, and where the scene shows it."""
        est = None if snap is None else snap.estimate
        if est is not None and located(est):
            self._located_once = True
        if est is None or located(est):
            self._lost_since = None
            return None
        if self._lost_since is None:
            self._lost_since = self.clock()
            self._record("console", {"note": "localization lost"})
        lost_s = self.clock() - self._lost_since
        return (f"LOCALIZATION LOST for {lost_s:.0f} s: the capsule is not located "
                "(grey in the scene where it was last located)")

    def world_reset(self) -> None:
        """A new world: the capsule has not been located in it yet."""
        self._located_once = False
        self._lost_since = None

    def end_of_tube(self, snap: Snapshot | None) -> str | None:
        """Simulation only: the banner line (and one notification) once the capsule has
        reached the end of the known tube."""
        finished = bool(snap is not None and snap.truth is not None and snap.truth.finished)
        if not finished:
            self._end_told = False
            return None
        text = "END OF TUBE (sim): the capsule reached the end of the simulated tube."
        if not self._end_told:
            self._end_told = True
            self._broadcast("End of tube", text if self.read_only else
                            text + " Stop, or Reset world to start again.", "blue", TOAST_S)
        return text

    def minimap(self, snap: Snapshot | None) -> None:
        """The top view: sensors, tube, trail, the estimate and (sim) the true capsule."""
        truth = None if snap is None else snap.truth
        tp = None if truth is None else truth.capsule_position_m
        est = None if snap is None else snap.estimate
        scene = self.page.scene
        svg = minimap_svg(scene.sensor_positions, self.page.tube, scene.trail.pieces(),
                          est.position if est is not None and located(est) else None,
                          None if tp is None else tp[:2],
                          truth is not None and truth.finished)
        if svg != self.page.minimap.content:
            self.page.minimap.content = svg
