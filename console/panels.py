"""GUI panels of the operator console: small classes over viser GUI handles.

Callers never touch GUI types: :class:`ControlPanel` turns operator input into
:class:`~core.control_types.Command` objects handed to one ``send`` callable (the
controller's thread-safe ``submit``) and exposes ``get_params()`` (SI units);
:class:`StatusPanel` and :class:`PlotsPanel` display Snapshots;
:class:`ControlArbiter` decides which browser may send commands.

Units: GUI labels carry degrees, mm, mm/s, mN; everything passed out is SI.
"""

from __future__ import annotations

import contextlib
import html
import math
import threading
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import numpy as np
import viser
import viser.uplot as uplot

from console.indicators import (
    LoopReport,
    MotionReport,
    PathPosition,
    direction_text,
    force_magnitude_mN,
    localization_quality,
    shown_speed_mm_s,
    signed_mm,
)
from console.warning_text import warning_texts
from core.control_types import (
    OPERATOR_LIMITS,
    AutopilotStatus,
    Command,
    CommandKind,
    ControllerState,
    OperatorLimit,
    OperatorParams,
    Snapshot,
)
from core.controller.autopilot import SYMBOL, show
from core.controller.config import FORCE_LIMIT_RANGE_N, ControllerConfig
from core.schedules import Mode

# ---------------------------------------------------------------------------
# Control ranges (degrees / mm / deg/s at the GUI edge)
# ---------------------------------------------------------------------------
#: One operator slider is one row of the operator-limits table in core (range, unit,
#: step, SI scale and the reason for the range): the sliders show, the console checks and
#: the controller validates the same numbers.
SliderSpec = OperatorLimit
DEG = math.pi / 180.0
SLIDERS: tuple[SliderSpec, ...] = OPERATOR_LIMITS
SLIDER_BY_FIELD = {s.field: s for s in SLIDERS}
MODES: tuple[str, ...] = tuple(m.value for m in Mode)


#: the names operators typed, by client id (console.app: a page's *Your name* box)
OPERATOR_NAMES: dict[int, str] = {}
#: characters kept of a typed name
NAME_MAX = 40


def console_label(client_id: int) -> str:
    """A browser's console number: "Console 1", "Console 2", … (viser numbers its
    connections from 0)."""
    return f"Console {int(client_id) + 1}"


def client_label(client_id: int) -> str:
    """The one name of a browser in every message and record: "Console 1", or with the
    name its operator typed "Anna Berg (Console 1)"."""
    name = OPERATOR_NAMES.get(int(client_id))
    return f"{name} (Console {int(client_id) + 1})" if name else console_label(client_id)


def set_operator_name(client_id: int, text: object) -> str:
    """Keep the name typed on page ``client_id`` (no password: who is at the controls);
    printable characters, spaces folded, at most NAME_MAX; "" forgets it. Returns it."""
    name = " ".join("".join(ch for ch in str(text) if ch.isprintable()).split())[:NAME_MAX]
    if name:
        OPERATOR_NAMES[int(client_id)] = name
    else:
        OPERATOR_NAMES.pop(int(client_id), None)
    return name


def refusal(mode: object, values: dict[str, object]) -> tuple[str, object, str] | None:
    """Why the shown Mode / slider ``values`` (GUI units, by field) may not be sent:
    (field, value, reason) for the first one outside the operator-limits table (an
    unknown mode, a non-number, a number outside its slider's range), or None."""
    if not isinstance(mode, str) or mode not in MODES:
        return "mode", mode, f"Mode must be one of {', '.join(MODES)}"
    for s in SLIDERS:
        v = values[s.field]
        number = isinstance(v, int | float) and not isinstance(v, bool)
        if not (number and s.contains_si(s.to_si(v))):  # type: ignore[arg-type]
            return s.field, v, f"{s.label} must be a number in [{s.lo:g}, {s.hi:g}]"
    return None

_RUNNING = (ControllerState.ACQUIRING, ControllerState.PROPELLING)  # Start not offered
_STOPPABLE = (ControllerState.ACQUIRING, ControllerState.PROPELLING, ControllerState.PAUSED)
_LATCHED = (ControllerState.ESTOP, ControllerState.FAULT)
_WORLD_RESETTABLE = (ControllerState.IDLE, *_LATCHED)  # nothing moves: rebuild allowed
#: the safety strip's folder title (console.indicators.SAFETY_STRIP_CSS keeps it in view)
STRIP_TITLE = "Safety"


def _show_value(handle: viser.GuiInputHandle, value) -> None:
    """Assign a GUI input's value (runs its update callbacks with ``event.client`` None)."""
    # viser 1.1.1 defines a method between ``value``'s getter and setter, so mypy sees a
    # read-only property; the setter exists and is viser's documented way to set it.
    handle.value = value  # type: ignore[misc]


def _on_click(button: viser.GuiButtonHandle, action: Callable[[], object]) -> None:
    """Call ``action()`` on every click of ``button`` (its return value is dropped)."""

    def cb(_event: viser.GuiEvent) -> None:
        action()

    button.on_click(cb)


def params_close(a: OperatorParams, b: OperatorParams) -> bool:
    """Equal as shown in the GUI (to the sliders' steps)."""
    if Mode.parse(a.mode) != Mode.parse(b.mode):
        return False
    for s in SLIDERS:
        if abs(s.from_si(getattr(a, s.field)) - s.from_si(getattr(b, s.field))) > 1e-9:
            return False
    return True


# ---------------------------------------------------------------------------
# Control arbitration (pure Python; no viser types)
# ---------------------------------------------------------------------------
class ControlArbiter:
    """Which client holds control. Thread-safe.

    * the first client to connect while control is free gets it;
    * a watcher's request takes free control at once, otherwise it is queued and
      shown to the holder, who may hand over (``release``);
    * a disconnecting holder frees control (``disconnect`` says it held it: the console
      then pauses propulsion); the next connecting client, or the first watcher to ask,
      takes it.
    """

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._holder: int | None = None
        self._requests: list[int] = []
        self._listeners: list[Callable[[], None]] = []

    @property
    def holder(self) -> int | None:
        return self._holder

    @property
    def requests(self) -> tuple[int, ...]:
        return tuple(self._requests)

    def holds(self, client_id: int | None) -> bool:
        return client_id is not None and client_id == self._holder

    def on_change(self, cb: Callable[[], None]) -> None:
        self._listeners.append(cb)

    def _changed(self) -> None:
        for cb in list(self._listeners):
            cb()

    def connect(self, client_id: int) -> bool:
        """Register a new client; it gets control if control is free. Returns holds."""
        with self._lock:
            granted = self._holder is None
            if granted:
                self._holder = client_id
        if granted:
            self._changed()
        return granted

    def disconnect(self, client_id: int) -> bool:
        """Forget a client; returns whether it held control (control is then free)."""
        with self._lock:
            held = self._holder == client_id
            changed = client_id in self._requests or held
            self._requests = [c for c in self._requests if c != client_id]
            if held:
                self._holder = None
        if changed:
            self._changed()
        return held

    def request(self, client_id: int) -> bool:
        """Ask for control: granted at once if free (True), else queued (False)."""
        with self._lock:
            if self._holder is None or self._holder == client_id:
                self._holder = client_id
                self._requests = [c for c in self._requests if c != client_id]
                granted = True
            else:
                granted = False
                if client_id not in self._requests:
                    self._requests.append(client_id)
        self._changed()
        return granted

    def release(self, client_id: int) -> int | None:
        """The holder gives control up, to the first requester if any. Returns the new holder."""
        with self._lock:
            if self._holder != client_id:
                return self._holder
            self._holder = self._requests.pop(0) if self._requests else None
            new = self._holder
        self._changed()
        return new


# ---------------------------------------------------------------------------
# Control panel
# ---------------------------------------------------------------------------
class ControlPanel:
    """Mode dropdown, parameter sliders and the Start / Stop / Emergency stop / Reset buttons.

    gui         : a viser GuiApi (``server.gui`` or one client's ``client.gui``)
    send        : thread-safe command sink (``controller.submit``), or None (read-only)
    may_control : returns True while this panel's client holds control
    client_name : recorded as ``Command.client``
    on_refused  : called as ``on_refused(field, value, reason)`` when a shown value lies
                  outside the operator-limits table (a forged or broken client); the
                  value is not sent and the control snaps back to the last accepted one
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        send: Callable[[Command], None] | None,
        *,
        may_control: Callable[[], bool] = lambda: True,
        client_name: str = "local",
        initial: OperatorParams | None = None,
        on_request_control: Callable[[], object] | None = None,
        on_release_control: Callable[[], object] | None = None,
        on_refused: Callable[[str, object, str], object] | None = None,
        on_reset_world: Callable[[], object] | None = None,
        on_name: Callable[[str], object] | None = None,
        order: float = 10.0,
    ):
        self._send = send
        self._on_refused = on_refused
        self._may_control = may_control
        self.client_name = client_name
        self._lock = threading.RLock()  # read-then-submit atomically, in order
        self._syncing = 0
        self._controlling = False
        self._state: ControllerState | None = None
        p = initial or OperatorParams()
        self._params = p

        # the safety strip: who has control, the key readings, Start / Stop / Emergency
        # stop; kept at the top of the panel while the rest scrolls (its CSS:
        # console.indicators.SAFETY_STRIP_CSS, keyed on the Emergency stop's icon)
        self.strip = gui.add_folder(STRIP_TITLE, order=order - 5.0)
        with self.strip:
            self._add_strip(gui)
        self.folder = gui.add_folder("Control", order=order)
        with self.folder:
            self._add_controls(gui, p)
        # Reset world set apart from Reset (issue 26: side by side they looked alike), below
        # the View folder; it asks for confirmation (console.app.Console.connect)
        self.sim_folder = gui.add_folder("Simulated world", order=order + 34.0)
        with self.sim_folder:
            self.gui_reset_world = gui.add_button(
                "Reset world", icon=viser.Icon.WORLD, order=0, visible=False, disabled=True,
                color="orange",
                hint="Rebuild the system: a fresh simulated world, the capsule back at the "
                     "start (only while idle, faulted or stopped; asks first). The session's "
                     "recording is kept; the new world records to a file of its own.")
        self.gui_mode.on_update(self._on_input)
        for h in self.gui_sliders.values():
            h.on_update(self._on_input)
        self.gui_force_limit.on_update(self._on_force_limit)
        _on_click(self.gui_start, self.start)
        _on_click(self.gui_stop, self.stop)
        _on_click(self.gui_estop, self.emergency_stop)
        self.gui_name.visible = on_name is not None
        if on_name is not None:
            def named(_e: viser.GuiEvent) -> None:
                on_name(self.gui_name.value)
            self.gui_name.on_update(named)
        _on_click(self.gui_reset, self.reset)
        if on_request_control is not None:
            _on_click(self.gui_request, on_request_control)
        if on_release_control is not None:
            _on_click(self.gui_release, on_release_control)
        self.sim_folder.visible = self.gui_reset_world.visible = on_reset_world is not None
        if on_reset_world is not None:
            _on_click(self.gui_reset_world, on_reset_world)
        self.set_access(may_control(), None)

    def _add_strip(self, gui: viser.GuiApi) -> None:
        """The strip's handles, top to bottom: who has control, Request control, the key
        readings (:meth:`show_readings`), Start, Stop, Emergency stop, Reset."""
        self.gui_banner = gui.add_markdown("", order=0)
        self.gui_name = gui.add_text(
            "Your name", initial_value="", order=0.5,
            hint="Who is at the controls (no password): shown on every page and kept in "
                 "the recording's event log. Never a patient's name.")
        self.gui_request = gui.add_button(
            "Request control", icon=viser.Icon.HAND_STOP, visible=False, order=1,
            hint="Ask the operator who holds control to hand it over",
        )
        self.gui_readings = gui.add_html("", order=2)
        self.gui_start = gui.add_button("Start", color="green", icon=viser.Icon.PLAYER_PLAY,
                                        order=4, hint="Locate the capsule and propel it")
        self.gui_stop = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP, order=5,
                                       hint="Stop propulsion (actuator stops, arm holds)")
        self.gui_estop = gui.add_button(
            "Emergency stop", color="red", icon=viser.Icon.ALERT_OCTAGON, order=6,
            hint="Stop motor and arm at once; latched until Reset. Always available.",
        )
        # in the strip, not the Control folder: the FAULT and EMERGENCY STOP banners say
        # "Reset to clear", and at 1024×768 with the panel scrolled the sticky strip
        # covered a Reset below it
        self.gui_reset = gui.add_button(
            "Reset", icon=viser.Icon.REFRESH, order=7, disabled=True,
            hint="Clear an emergency stop or fault (back to idle)",
        )

    def show_readings(self, html_text: str) -> None:
        """The strip's key readings (console.indicators.strip_readings_html)."""
        if self.gui_readings.content != html_text:
            self.gui_readings.content = html_text

    def _add_controls(self, gui: viser.GuiApi, p: OperatorParams) -> None:
        """The Control folder's handles, top to bottom: Mode, sliders, the force limit,
        Release control."""
        self.gui_mode = gui.add_dropdown(
            "Mode", MODES, initial_value=Mode.parse(p.mode).value, order=2,
            hint="DMA: drag · CRMA: continuous rotation · RRMA: reciprocating rotation",
        )
        self.gui_sliders: dict[str, viser.GuiSliderHandle] = {}
        for i, s in enumerate(SLIDERS):
            self.gui_sliders[s.field] = gui.add_slider(
                s.label, min=s.lo, max=s.hi, step=s.step,
                initial_value=s.from_si(getattr(p, s.field)), hint=s.hint, order=3 + i / 10,
            )
        lo, hi = FORCE_LIMIT_RANGE_N
        self.gui_force_limit = gui.add_slider(
            "Force limit (mN)", min=lo * 1e3, max=hi * 1e3, step=10.0,
            initial_value=ControllerConfig().force_limit * 1e3, order=3.95,
            hint="The model force on the capsule that Auto never raises past and that "
                 "raises an alarm when exceeded")
        self.gui_release = gui.add_button(
            "Release control", icon=viser.Icon.HAND_OFF, order=8, visible=False,
            color="gray",
            hint="Give control to the console that asked for it (or free it)",
        )

    # -- values ---------------------------------------------------------------
    def _refusal(self) -> tuple[str, object, str] | None:
        return refusal(self.gui_mode.value, {f: h.value for f, h in self.gui_sliders.items()})

    def get_params(self) -> OperatorParams:
        """The operator's settings as shown, in SI units (while a shown value is outside
        the limits, i.e. about to be refused, the last accepted settings)."""
        if self._refusal() is not None:
            return self._params
        kw = {s.field: s.to_si(self.gui_sliders[s.field].value) for s in SLIDERS}
        return OperatorParams(mode=Mode.parse(self.gui_mode.value), **kw)

    def set_params(self, params: OperatorParams) -> None:
        """Show ``params`` (e.g. the controller's) without sending anything."""
        with self._lock:
            self._show(params)
            self._params = self.get_params()

    def _show(self, params: OperatorParams) -> None:
        """Put ``params`` on the controls; the callbacks this runs send nothing."""
        with self._lock:
            self._syncing += 1
            try:
                _show_value(self.gui_mode, Mode.parse(params.mode).value)
                for s in SLIDERS:
                    _show_value(self.gui_sliders[s.field], s.from_si(getattr(params, s.field)))
            finally:
                self._syncing -= 1

    # -- access ---------------------------------------------------------------
    @property
    def controlling(self) -> bool:
        return self._controlling

    def set_access(self, controlling: bool, state: ControllerState | None,
                   banner: str | None = None, requesters: int = 0) -> None:
        """Enable the controls for the holder (per controller state), disable for watchers."""
        controlling = bool(controlling) and self._send is not None
        self._controlling, self._state = controlling, state
        watch = not controlling
        latched = state in _LATCHED
        self.gui_mode.disabled = watch
        self.gui_force_limit.disabled = watch
        for h in self.gui_sliders.values():
            h.disabled = watch
        self._theta_ar_access()
        self.gui_start.disabled = watch or latched or state in _RUNNING
        self.gui_stop.disabled = watch or state not in _STOPPABLE
        self.gui_reset.disabled = watch or not latched
        self.gui_reset_world.disabled = watch or state not in _WORLD_RESETTABLE
        # Emergency stop is never disabled while a controller is attached (safety).
        self.gui_estop.disabled = self._send is None
        self.gui_request.visible = watch and self._send is not None
        self.gui_release.visible = controlling
        self.gui_release.label = (
            f"Hand over control ({requesters} waiting)" if requesters else "Release control"
        )
        if banner is None:
            banner = "**You have control.**" if controlling else "**Watching** — controls locked."
        self.gui_banner.content = banner

    # -- actions --------------------------------------------------------------
    def _submit(self, kind: CommandKind, params: dict | None = None) -> bool:
        if self._send is None or not self._may_control():
            return False
        try:
            self._send(Command(kind, dict(params or {}), client=self.client_name))
        except ValueError:  # rejected (e.g. a parameter out of range); the sender reports it
            return False
        return True

    def start(self) -> bool:
        """Send the current settings, then Start. Returns False if not allowed."""
        with self._lock:
            if self._send is None or not self._may_control():
                return False
            p = self.get_params()
            self._submit(CommandKind.SET_PARAMS, _as_dict(p))
            self._params = p
            return self._submit(CommandKind.START)

    def stop(self) -> bool:
        with self._lock:
            return self._submit(CommandKind.STOP)

    def reset(self) -> bool:
        with self._lock:
            return self._submit(CommandKind.RESET)

    def emergency_stop(self) -> bool:
        """Any client may stop: this does not require holding control."""
        if self._send is None:
            return False
        self._send(Command(CommandKind.ESTOP, {}, client=self.client_name))
        return True

    def _send_changed(self) -> None:
        with self._lock:
            if self._syncing:
                return
            bad = self._refusal()
            if bad is not None:  # outside the table: never sent; snap back, report
                self._show(self._params)
                if self._on_refused is not None:
                    self._on_refused(*bad)
                return
            p = self.get_params()
            changed = {
                f.name: getattr(p, f.name)
                for f in fields(OperatorParams)
                if getattr(p, f.name) != getattr(self._params, f.name)
            }
            if not changed:
                return
            if self._submit(CommandKind.SET_PARAMS, changed):
                self._params = p
            else:  # not allowed: snap the control back to the last accepted value
                self._show(self._params)

    def show_force_limit(self, limit_N: float) -> None:
        """Show the controller's force limit (N) without sending anything."""
        if not math.isfinite(limit_N):
            return
        with self._lock:
            self._syncing += 1
            try:
                _show_value(self.gui_force_limit, round(limit_N * 1e3, 3))
            finally:
                self._syncing -= 1
            self._force_limit_N = limit_N

    def _on_force_limit(self, _event: viser.GuiEvent) -> None:
        """The force limit slider moved: the holder's value goes to the controller (an
        AUTOPILOT command's ``force_limit``, N); outside its range it is refused."""
        with self._lock:
            if self._syncing:
                return
            v = self.gui_force_limit.value
            lo, hi = FORCE_LIMIT_RANGE_N
            ok = isinstance(v, int | float) and math.isfinite(v) and lo <= v / 1e3 <= hi
            back = getattr(self, "_force_limit_N", ControllerConfig().force_limit)
            if not ok:
                self.show_force_limit(back)
                if self._on_refused is not None:
                    self._on_refused("force_limit", v, f"allowed {lo * 1e3:.0f}–"
                                     f"{hi * 1e3:.0f} mN")
                return
            if not self._submit(CommandKind.AUTOPILOT, {"force_limit": float(v) / 1e3}):
                self.show_force_limit(back)

    def _theta_ar_access(self) -> None:
        """θ_ar acts only in RRMA: its slider is disabled in DMA and CRMA (hint says why)."""
        rrma = self.gui_mode.value in (Mode.RRMA.value, Mode.AUTO.value)
        h = self.gui_sliders["theta_ar"]
        h.disabled = not (self._controlling and rrma)
        h.hint = (SLIDER_BY_FIELD["theta_ar"].hint if rrma
                  else "θ_ar acts in RRMA and Auto only (disabled in DMA and CRMA)")

    def _on_input(self, _event: viser.GuiEvent) -> None:
        """Mode or a slider changed (a browser, or a value assigned on the server)."""
        self._send_changed()
        self._theta_ar_access()

    def remove(self) -> None:
        self.strip.remove()
        self.folder.remove()
        self.sim_folder.remove()


def confirm(gui: viser.GuiApi, title: str, body: str, yes: str,
            on_yes: Callable[[], object]):
    """A modal on one page asking ``title`` (``body``: Markdown); ``yes`` (red) runs
    ``on_yes`` and closes it, Cancel only closes it."""
    with gui.add_modal(title) as modal:
        gui.add_markdown(body)
        b_yes = gui.add_button(yes, color="red")
        b_no = gui.add_button("Cancel")

    def yes_cb(_e: viser.GuiEvent) -> None:
        modal.close()
        on_yes()

    b_yes.on_click(yes_cb)
    b_no.on_click(lambda _e: modal.close())
    return modal


def _as_dict(p: OperatorParams) -> dict:
    return {f.name: getattr(p, f.name) for f in fields(OperatorParams)}


# ---------------------------------------------------------------------------
# Status
# ---------------------------------------------------------------------------
def _fmt_vec_mN(f, along=None) -> float:
    v = np.asarray(f, dtype=float).reshape(-1)
    if along is not None:
        return float(np.dot(v, along)) * 1e3
    return float(np.linalg.norm(v)) * 1e3


def force_components_mN(snap: Snapshot) -> tuple[float, float, float]:
    """(f_p along the heading, |f_l|, |f_r|) in mN from the snapshot's model forces."""
    f = snap.forces
    if f is None:
        return math.nan, math.nan, math.nan
    h = None
    if snap.heading is not None:
        h = np.asarray(snap.heading, dtype=float)
        h = h / max(np.linalg.norm(h), 1e-12)
    return _fmt_vec_mN(f.f_p, h), _fmt_vec_mN(f.f_l), _fmt_vec_mN(f.f_r)


def roll_indicator(turns: float, width: int = 11, full_scale: float = 2.0) -> str:
    """A text gauge of net roll: centre = none, ends = ±``full_scale`` turns."""
    if not math.isfinite(turns):
        return ""
    half = width // 2
    k = int(round(max(-1.0, min(1.0, turns / full_scale)) * half))
    cells = ["─"] * width
    cells[half] = "┼"
    cells[half + k] = "●"
    return "".join(cells)


def recording_label(status) -> str | None:
    """The status line's text for a :class:`core.session.RecordingStatus`: "FAILED (…)"
    after a failure, "replay NAME" for a replay, the file's name while recording, None
    when not recording."""
    if status.failed:
        return f"FAILED ({status.error})"
    if status.path is None:
        return None
    name = Path(status.path).name
    return f"replay {name}" if status.replay else name


def recording_failed(recording: str | None) -> bool:
    """Whether the recording text (:func:`recording_label`) reports a failed recording."""
    return bool(recording) and str(recording).startswith("FAILED")


def _recording_text(recording: str | None) -> str:
    if recording_failed(recording):
        return f"**{recording}** — not recording"
    if recording and str(recording).startswith("replay"):
        return str(recording)  # a replay records nothing: no "● REC"
    return f"● REC {recording}" if recording else "off"


def _localization_line(snap: Snapshot) -> str:
    est = snap.estimate
    if est is None:
        return "Localization: no estimate"
    q = localization_quality(est)
    if q.word == "LOST":
        return ("Localization: **LOST** — the capsule is not located (shown grey where it "
                "was last located)")
    return (f"Localization: **{q.word}** ({q.rule}) · residual {est.residual_rms_T * 1e6:.2f} µT"
            f" · σ {est.position_std_m * 1e3:.1f} mm")


def _calibration_line(snap: Snapshot) -> str | None:
    """What the session has learnt of the sensors' gains and of the actuator magnet (its
    moment and where its centre sits against the arm's pose); None without an estimate."""
    est = snap.estimate
    info = (est.info or {}) if est is not None else {}
    if est is None or "calibrated" not in info:
        return None
    rel = info.get("selfcal_rel_std")
    gains = "sensor gains " + ("learnt" if info.get("calibrated") else "being learnt")
    if rel is not None and math.isfinite(float(rel)):
        pct = float(rel) * 100
        gains += f" (±{pct:.2f} %)" if pct < 0.1 else f" (±{pct:.1f} %)"
    scale, off = info.get("actuator_moment_scale"), info.get("actuator_offset_m")
    if scale is None or off is None:
        return f"Calibration: {gains} · actuator magnet: as configured"
    o = np.asarray(off, dtype=float) * 1e3
    dm = round((float(scale) - 1) * 100, 1) + 0.0  # (+ 0.0: never "-0.0 %")
    return (f"Calibration: {gains} · actuator magnet: moment {dm:+.1f} % "
            f"of configured, centre {float(np.linalg.norm(o)):.1f} mm from the arm's pose "
            f"(x {o[0]:+.1f}, y {o[1]:+.1f}, z {o[2]:+.1f} mm)")


def _motion_lines(snap: Snapshot, motion: MotionReport | None,
                  path: PathPosition | None = None) -> list[str]:
    """Speed (the page's one figure: console.indicators.shown_speed_mm_s) and Travelled
    (the one position figure: along the path, signed, since Start and in all)."""
    v = shown_speed_mm_s(snap, motion)
    if v is None or not math.isfinite(v):
        lines = ["Capsule speed: — (not propelling, not moving)"]
    else:
        src = "" if ControllerState(snap.state) == ControllerState.PROPELLING else (
            " (not propelled: from the estimates)")
        shown = round(v, 1) + 0.0  # (never "-0.0")
        lines = [f"Capsule speed: {shown:+.1f} mm/s · {direction_text(v) or '—'}{src}"]
    travelled = snap.travelled_m * 1e3
    trend = " (backward)" if travelled <= -0.5 else ""
    total = "" if path is None else f" · {signed_mm(path.since_session_mm)} mm in all"
    lines.append(f"Travelled: {round(travelled)} mm{trend} since Start (along the path; + "
                 f"forward, − back){total}")
    if motion is not None and motion.uncommanded:
        lines.append(f"**⚠ Capsule moving while not propelled: "
                     f"{direction_text(motion.speed_mm_s)}**")
    return lines


def _force_line(snap: Snapshot) -> str:
    fp, fl, fr = force_components_mN(snap)
    if ControllerState(snap.state) != ControllerState.PROPELLING:
        return "Force at capsule (model, mN): — (not propelling)"
    if not math.isfinite(fp):
        return "Force at capsule (model, mN): —"
    return f"Force at capsule (model, mN): f_p {fp:+.1f} · |f_l| {fl:.1f} · |f_r| {fr:.1f}"


def status_lines(snap: Snapshot | None, recording: str | None = None, *,
                 loop: LoopReport | None = None, motion: MotionReport | None = None,
                 roll: str | None = None, tube: str | None = None,
                 path: PathPosition | None = None) -> tuple[list[str], list[str]]:
    """(the operator's lines, the engineering detail's lines) of the status (Markdown;
    :func:`status_markdown`'s arguments). The operator's are in words and units; the
    loop's timing, the fit's residual and σ, the calibration and the force's components
    (f_p, f_l, f_r) are engineering detail (issue 26: jargon on the operator's surface)."""
    rec = _recording_text(recording)
    if snap is None:
        return (["**State:** waiting for the controller…", "Travelled: 0 mm",
                 f"Recording: {rec}"], [])
    state = ControllerState(snap.state)
    head = f"**State:** {state.value.upper()}"
    if snap.reason:
        head += f" — {snap.reason}"
    p = snap.params
    ops = [head,
           f"In use: {Mode.parse(p.mode).value} · θ_ar {math.degrees(p.theta_ar):.0f}° · "
           f"α {math.degrees(p.alpha):.0f}° · β {math.degrees(p.beta):.0f}° · "
           f"d {p.d * 1e3:.0f} mm · {math.degrees(p.speed):.0f} °/s · t = {snap.t:.1f} s"]
    eng = []
    if loop is None:
        eng.append(f"Loop: tick {snap.tick_ms:.2f} ms")
    else:
        eng.append(loop.text() + (f" · **⚠ {'; '.join(loop.degraded)}**"
                                  if loop.degraded else ""))
    loc = _localization_line(snap)
    if " · residual" in loc:  # the word for the operator, the fit's figures for detail
        word, fit = loc.split(" · ", 1)
        ops.append(word)
        eng.append(f"Localization fit: {fit}")
    else:
        ops.append(loc)
    cal = _calibration_line(snap)
    if cal is not None:
        eng.append(cal)
    ops += _motion_lines(snap, motion, path)
    if tube:
        ops.append(tube)
    ops.append(roll if roll is not None else
               f"Net roll: {snap.net_roll_turns:+.2f} turns "
               f"`{roll_indicator(snap.net_roll_turns)}`")
    f = force_magnitude_mN(snap)
    lim = snap.force_limit_N
    if f is not None:
        ops.append(f"Force on the capsule (model): {f:.0f} mN"
                   + (f" (limit {lim * 1e3:.0f} mN)" if math.isfinite(lim) else ""))
    eng.append(_force_line(snap))
    ops.append(f"Recording: {rec}")
    if snap.faults:
        ops.append("**Faults:** " + "; ".join(snap.faults))
    if snap.warnings:
        ops.append("**Warnings:** " + "; ".join(warning_texts(snap)))
    return ops, eng


def status_markdown(snap: Snapshot | None, recording: str | None = None, **kw) -> str:
    """The status's whole text (Markdown): the operator's lines, then the engineering
    detail's (:func:`status_lines`). Contains ``Travelled: <n> mm`` (signed) and
    ``State: <STATE>``. ``loop``: the loop's health; ``motion``: the estimate's motion;
    ``roll``: the net-roll line (with its alarm gauge); ``tube``: progress along the
    simulated tube; ``path``: the position along the path."""
    ops, eng = status_lines(snap, recording, **kw)
    return "\n\n".join(ops + eng)


class AlertBanner:
    """Persistent red lines at the top of the panel, one per kind of alarm ("loop",
    "recording", …), shown until cleared; hidden when there is none. Thread-safe."""

    STYLE = ("background:#c0392b;color:#fff;padding:8px 10px;border-radius:6px;"
             "font-weight:600;line-height:1.35")

    def __init__(self, gui: viser.GuiApi, order: float = 0.0):
        self._lock = threading.Lock()
        self._lines: dict[str, str] = {}
        self.gui_html = gui.add_html("", order=order, visible=False)

    @property
    def lines(self) -> tuple[str, ...]:
        with self._lock:
            return tuple(self._lines.values())

    def set(self, key: str, text: str | None) -> bool:
        """Show ``text`` as the ``key`` line (None clears it); returns whether it changed."""
        with self._lock:
            if self._lines.get(key) == text:
                return False
            if text is None:
                self._lines.pop(key, None)
            else:
                self._lines[key] = text
            lines = list(self._lines.values())
            body = "<br>".join(html.escape(t) for t in lines)
            self.gui_html.content = (f'<div id="rrma-alerts" role="alert" '
                                     f'style="{self.STYLE}">{body}</div>')
            self.gui_html.visible = bool(lines)
        return True


class TwistPanel:
    """The net-roll gauge (scaled to the alarm) and, once the twist alarm is raised, a red
    box and an **Acknowledge twist alarm** button that clears it (``on_ack(client_id)``
    decides whether that page may)."""

    BOX = ("background:#c0392b;color:#fff;padding:8px 10px;border-radius:6px;"
           "font-weight:700;line-height:1.35;margin-bottom:4px;")

    def __init__(self, gui: viser.GuiApi, on_ack: Callable[[int | None], object],
                 order: float = 15.0):
        self.folder = gui.add_folder("Twist / net roll", order=order)
        with self.folder:
            self.gui_box = gui.add_html("", visible=False)
            self.gui_ack = gui.add_button("Acknowledge twist alarm", color="red",
                                          icon=viser.Icon.CHECK, visible=False,
                                          hint="Clear the twist alarm message (the operator "
                                               "in control)")
            self.gui_gauge = gui.add_html("")

        def cb(event: viser.GuiEvent) -> None:
            on_ack(event.client_id)

        self.gui_ack.on_click(cb)

    def update(self, gauge_html: str, alarm_text: str | None) -> None:
        if self.gui_gauge.content != gauge_html:
            self.gui_gauge.content = gauge_html
        raised = alarm_text is not None
        if alarm_text is not None:
            box = (f'<div id="rrma-twist-alarm" role="alert" style="{self.BOX}">'
                   f"{html.escape(alarm_text)}</div>")
            if self.gui_box.content != box:
                self.gui_box.content = box
        if self.gui_box.visible != raised:
            self.gui_box.visible = raised
            self.gui_ack.visible = raised


#: Auto's tuned parameters (core.controller.autopilot.TUNED) in the sliders' order, with
#: the names its events use
AUTO_TUNED: tuple[tuple[str, str], ...] = tuple(
    (name, SYMBOL[name]) for name in ("theta_ar", "speed", "alpha", "d"))


def _count(n, word: str) -> str:
    n = int(n)
    return f"{n} {word}" + ("" if n == 1 else "s")


def autopilot_html(status: AutopilotStatus | None, params: OperatorParams | None,
                   now_t: float | None = None,
                   state: ControllerState | None = ControllerState.PROPELLING) -> str:
    """Mode Auto's state for the operator: phase (and the controller's state when not
    propelling), measured progress, the settings in use (frozen ones marked) and the
    latest decisions with their reasons, newest first (``status``: the snapshot's
    ``autopilot``; None outside Auto)."""
    if status is None:
        return ("<p style='margin:0;color:#666'>Auto is not active. Choose <b>Mode: "
                "Auto</b> and press Start: it tunes θ_ar, speed, α and d from the measured "
                "progress and net roll.</p>")
    speed = None if status.speed_m_s is None else status.speed_m_s * 1e3  # mm/s
    frozen = set(status.frozen)
    phase = html.escape(str(status.phase))
    if state == ControllerState.IDLE:
        phase = "ready (IDLE): press Start"
    elif state is not None and state != ControllerState.PROPELLING:
        phase = f"{phase} ({ControllerState(state).value.upper()})"
    head = (f"<b>Auto: {phase}</b>"
            + ("" if status.probe is None
               else f" ({html.escape(dict(AUTO_TUNED).get(status.probe, ''))})")
            + " · progress " + ("—" if speed is None else f"{speed:+.2f} mm/s")
            + f" · {_count(status.changes, 'change')}")
    counts = (f"{_count(status.pole_slips, 'pole slip')} · "
              f"{_count(status.relaxed, 'recovery step')} undone · "
              f"{_count(status.operator_requests, 'operator request')}")
    now = ""
    if params is not None:
        now = " · ".join(f"{label} {show(name, getattr(params, name))}"
                         + (" <b>(frozen)</b>" if name in frozen else "")
                         for name, label in AUTO_TUNED)
    rows = []
    for entry in reversed(status.log[-6:]):
        ago = "" if now_t is None else f" ({max(0.0, now_t - entry.t):.0f} s ago)"
        rows.append(f"<li><span style='color:#555'>t {entry.t:.1f} s{ago}</span> — "
                    f"{html.escape(entry.text)}</li>")
    log = ("<ul style='margin:2px 0 0 0;padding-left:16px'>" + "".join(rows) + "</ul>"
           if rows else "<p style='margin:2px 0 0 0;color:#666'>No decision yet.</p>")
    return (f"<div style='line-height:1.35'>{head}<br><span style='color:#555'>{counts}"
            f"</span><br>In use: {now}<br><b>Latest decisions</b> (controller time)"
            f"{log}</div>")


#: s a Freeze tick keeps its shown value before the controller's state is shown again
PENDING_S = 2.0


class AutopilotPanel:
    """Mode Auto for one page: its state and latest decisions (``autopilot_html``) and a
    **Freeze** checkbox per tuned parameter. A frozen parameter stays as the operator set
    it; a change of a checkbox sends an AUTOPILOT command through ``send`` (only while
    ``may_control()``; otherwise, or when refused, it snaps back to the controller's)."""

    def __init__(self, gui: viser.GuiApi, send: Callable[[Command], None] | None, *,
                 may_control: Callable[[], bool] = lambda: True, client_name: str = "local",
                 order: float = 16.0):
        self._send, self._may_control, self.client_name = send, may_control, client_name
        self._syncing = 0
        self._frozen: frozenset[str] = frozenset()
        #: name → (wanted, time.monotonic() sent): a tick sent and not yet seen applied;
        #: the box keeps it meanwhile (it would flick back at the next refresh otherwise)
        self._pending: dict[str, tuple[bool, float]] = {}
        self.folder = gui.add_folder("Autopilot (mode Auto)", order=order)
        with self.folder:
            self.gui_text = gui.add_html(autopilot_html(None, None))
            self.gui_freeze: dict[str, viser.GuiCheckboxHandle] = {}
            for name, label in AUTO_TUNED:
                unit = SLIDER_BY_FIELD[name].label
                h = gui.add_checkbox(f"Freeze {label}", False, disabled=True,
                                     hint=f"Auto keeps {unit} as set while checked")
                h.on_update(self._toggle_cb(name))
                self.gui_freeze[name] = h

    def _toggle_cb(self, name: str) -> Callable[[viser.GuiEvent], None]:
        def cb(_event: viser.GuiEvent) -> None:
            self._on_toggle(name)

        return cb

    def _on_toggle(self, name: str) -> None:
        if self._syncing:
            return
        want = bool(self.gui_freeze[name].value)
        send = self._send
        ok = send is not None and self._may_control()
        if ok and send is not None:
            try:
                send(Command(CommandKind.AUTOPILOT,
                                   {"freeze" if want else "unfreeze": [name]},
                                   client=self.client_name))
            except ValueError:
                ok = False
        if ok:
            self._pending[name] = (want, time.monotonic())
        else:
            self._show_frozen(self._frozen)

    def _show_frozen(self, frozen) -> None:
        self._syncing += 1
        try:
            for name, h in self.gui_freeze.items():
                _show_value(h, name in frozen)
        finally:
            self._syncing -= 1

    def update(self, snap: Snapshot | None, controlling: bool) -> str:
        """Show ``snap``'s Auto state; the checkboxes follow the controller's frozen set
        and are enabled for the page in control while the mode is Auto."""
        status = None if snap is None else snap.autopilot
        params = None if snap is None else snap.params
        text = autopilot_html(status, params, None if snap is None else snap.t,
                              None if snap is None else ControllerState(snap.state))
        if self.gui_text.content != text:
            self.gui_text.content = text
        frozen = frozenset(() if status is None else status.frozen)
        self._frozen = frozen
        now = time.monotonic()
        shown = set(frozen)
        for name, (want, sent) in list(self._pending.items()):
            if (name in frozen) == want or now - sent > PENDING_S:
                del self._pending[name]  # applied, or not applied in time: the controller's
            elif want:
                shown.add(name)
            else:
                shown.discard(name)
        if any(h.value != (n in shown) for n, h in self.gui_freeze.items()):
            self._show_frozen(shown)
        auto = params is not None and Mode.parse(params.mode) == Mode.AUTO
        disabled = not (controlling and auto and self._send is not None)
        for h in self.gui_freeze.values():
            if h.disabled != disabled:
                h.disabled = disabled
            if h.visible != auto:  # outside Auto they only push Status down the panel
                h.visible = auto
        return text

    def remove(self) -> None:
        self.folder.remove()


class StatusPanel:
    """Controller state, loop rate, localization quality, speed, travelled, roll, forces."""

    def __init__(self, gui: viser.GuiApi, order: float = 20.0):
        self.folder = gui.add_folder("Status", order=order)
        with self.folder:
            self.gui_text = gui.add_markdown(status_markdown(None))
        # the engineering detail, folded away (the operator's surface in words and units)
        self.detail_folder = gui.add_folder("Engineering detail", order=order + 0.5,
                                            expand_by_default=False)
        with self.detail_folder:
            self.gui_detail = gui.add_markdown("")

    def update(self, snap: Snapshot | None, recording: str | None = None, **kw) -> str:
        """Show :func:`status_lines`' operator part in *Status* and the engineering part
        in *Engineering detail*; returns the whole text (:func:`status_markdown`)."""
        ops, eng = status_lines(snap, recording, **kw)
        text, detail = "\n\n".join(ops), "\n\n".join(eng)
        if text != self.gui_text.content:
            self.gui_text.content = text
        if detail != self.gui_detail.content:
            self.gui_detail.content = detail
        return "\n\n".join(ops + eng)


# ---------------------------------------------------------------------------
# Live plots
# ---------------------------------------------------------------------------
class History:
    """Last ``window_s`` seconds of plotted quantities, sampled every ``dt_s`` (controller time)."""

    KEYS = ("speed_mm_s", "f_p_mN", "f_l_mN", "f_r_mN", "net_roll_turns")

    def __init__(self, window_s: float = 60.0, dt_s: float = 0.1):
        self.window_s, self.dt_s = float(window_s), float(dt_s)
        n = int(round(window_s / dt_s)) + 1
        self._t = np.full(n, np.nan)
        self._v = np.full((n, len(self.KEYS)), np.nan)
        self._i = 0
        self._count = 0
        self._last_t = -math.inf

    def __len__(self) -> int:
        return self._count

    def add(self, snap: Snapshot) -> bool:
        if snap.t < self._last_t:  # controller restarted: start afresh
            self.clear()
        if snap.t - self._last_t < self.dt_s * 0.999:
            return False
        fp, fl, fr = force_components_mN(snap)
        v = snap.speed_m_s * 1e3
        if ControllerState(snap.state) != ControllerState.PROPELLING:
            # not updated by the controller then: a gap, not a flat stale line
            v = fp = fl = fr = math.nan
        self._t[self._i] = snap.t
        self._v[self._i] = (v, fp, fl, fr, snap.net_roll_turns)
        self._i = (self._i + 1) % len(self._t)
        self._count = min(self._count + 1, len(self._t))
        self._last_t = snap.t
        return True

    def clear(self) -> None:
        self._t[:] = np.nan
        self._v[:] = np.nan
        self._i = self._count = 0
        self._last_t = -math.inf

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (n,) s relative to the latest sample, values (n, 5)) in time order."""
        n = len(self._t)
        idx = (np.arange(self._count) + (self._i - self._count)) % n
        t = self._t[idx]
        if len(t):
            t = t - t[-1]
        return t, self._v[idx]


def _series(label: str, color: str) -> uplot.Series:
    return uplot.Series(label=label, stroke=color, width=2)


def _gappy(values: np.ndarray) -> list:
    """A column for uPlot with None where not finite: uPlot breaks its line at null (a NaN
    would be drawn through: the canvas skips the point and joins its neighbours)."""
    return [None if not math.isfinite(v) else float(v) for v in values.tolist()]


def send_plot_data(handle: viser.GuiUplotHandle, t: np.ndarray, cols: list[np.ndarray]) -> None:
    """Put (t, *cols) on a uPlot chart with its gaps as gaps. viser's ``data`` setter casts
    to float64 (no null), so the gapped columns go in a GUI update message of their own;
    the handle keeps the float64 copy (what a page that connects later gets first)."""
    arrays = (np.asarray(t, dtype=float), *(np.asarray(c, dtype=float) for c in cols))
    handle._impl.props.data = arrays  # type: ignore[attr-defined]
    handle._queue_update("data", (arrays[0].tolist(), *(_gappy(c) for c in arrays[1:])))


#: uPlot layout: room above the top tick and left of "-60" (padding: top, right, bottom,
#: left in px; a chart with no data in its window — all gaps — has no y axis), an
#: aspect that suits the 340 px panel; the units are in the titles, the x axis is seconds
#: before now (the tab says so): no axis labels, so the three charts and the top view fit
_PLOT_KW: dict = {"aspect": 2.7, "padding": (14, 12, 0, 10)}
#: a static legend (no "t (s): --" hover readout), only where there are several series
_LEGEND = uplot.Legend(show=True, live=False)
_NO_LEGEND = uplot.Legend(show=False)


class PlotsPanel:
    """uPlot charts of speed (mm/s), forces (mN) and net roll (turns) over the last minute.
    Speed and forces are gaps while not propelling (the controller does not update them)."""

    def __init__(self, gui: viser.GuiApi, order: float = 30.0, window_s: float = 60.0,
                 folder: bool = True):
        self.history = History(window_s)
        empty = (np.zeros(1), np.zeros(1))
        x_scale = {"x": uplot.Scale(time=False, range=(-window_s, 0.0))}

        def axes(unit: str) -> tuple[uplot.Axis, uplot.Axis]:
            del unit  # (in the title)
            # the time axis says its unit (issue 26: numbers without units)
            return (uplot.Axis(size=40, label="s before now", labelSize=14),
                    uplot.Axis(size=44))

        self.folder = gui.add_folder("Plots (last 60 s)", order=order) if folder else None
        with self.folder if self.folder is not None else contextlib.nullcontext():
            self.gui_speed = gui.add_uplot(
                empty, (uplot.Series(label="t (s)"), _series("speed (mm/s)", "#2980b9")),
                title="Capsule speed along the heading (mm/s)", scales=x_scale,
                axes=axes("mm/s"), legend=_NO_LEGEND, **_PLOT_KW,
            )
            self.gui_forces = gui.add_uplot(
                (np.zeros(1),) * 4,
                (uplot.Series(label="t (s)"), _series("f_p", "#27ae60"),
                 _series("|f_l|", "#e67e22"), _series("|f_r|", "#8e44ad")),
                title="Model force at capsule (mN)", scales=x_scale, axes=axes("mN"),
                legend=_LEGEND, **_PLOT_KW,
            )
            self.gui_roll = gui.add_uplot(
                empty, (uplot.Series(label="t (s)"), _series("net roll", "#c0392b")),
                title="Net roll (turns)", scales=x_scale, axes=axes("turns"),
                legend=_NO_LEGEND, **_PLOT_KW,
            )

    def add(self, snap: Snapshot | None) -> bool:
        return snap is not None and self.history.add(snap)

    def refresh(self) -> None:
        """Send the history to every chart (gaps where a series is not finite: not
        propelling, forces before the first pose) — an all-gap window too: an empty chart,
        never the last data sent standing as if it were recent."""
        t, v = self.history.arrays()
        if len(t) < 2:
            return
        for handle, cols in ((self.gui_speed, [0]), (self.gui_forces, [1, 2, 3]),
                             (self.gui_roll, [4])):
            send_plot_data(handle, t, [v[:, c] for c in cols])


# ---------------------------------------------------------------------------
# View options (per client)
# ---------------------------------------------------------------------------
#: camera presets: (offset of the camera from the point it looks at (m), name); the point
#: is the capsule (else the array centre)
CAMERA_PRESETS: dict[str, tuple[float, float, float]] = {
    "Top": (0.0, -0.02, 0.70),
    "Side": (0.0, -0.70, 0.10),
    "Operator": (0.40, -0.45, 0.35),
}
FOCUS_DISTANCE_M = 0.25  # "Focus capsule": this far from the capsule, same direction


class ViewPanel:
    """Per-client view options: camera presets (``on_camera(name)``: "Top", "Side",
    "Operator", "Focus capsule"), camera follow, the legends."""

    def __init__(self, gui: viser.GuiApi, order: float = 40.0, legend_html: str | None = None,
                 on_camera: Callable[[str], object] | None = None):
        self.folder = gui.add_folder("View", order=order)
        with self.folder:
            self.gui_presets = gui.add_button_group("Camera", tuple(CAMERA_PRESETS),
                                                    hint="Top, side or operator's view")
            self.gui_focus = gui.add_button("Focus capsule", icon=viser.Icon.FOCUS_2,
                                            hint="Look at the capsule from close by")
            self.gui_follow = gui.add_checkbox(
                "Camera follow", initial_value=False,
                hint="Keep the capsule in the view centre (zoom with the wheel as usual)"
            )
            if legend_html:
                self.gui_legend = gui.add_html(legend_html)
        if on_camera is not None:
            def preset(event: viser.GuiEvent) -> None:
                on_camera(str(event.target.value))

            self.gui_presets.on_click(preset)
            _on_click(self.gui_focus, lambda: on_camera("Focus capsule"))

    @property
    def follow(self) -> bool:
        return bool(self.gui_follow.value)
