"""Who may command, as each page shows it: the access banner and the controls' lock per
page (from :class:`console.panels.ControlArbiter`), a request for control (the holder is
asked to hand over), and a refused input (a value outside the operator-limits table:
kept, recorded, logged, the page told)."""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable

from console.clients import ClientRegistry
from console.panels import OPERATOR_NAMES, ControlArbiter, client_label, console_label
from core.control_types import ControllerState
from core.session import SessionView

log = logging.getLogger(__name__)

REFUSALS_KEPT = 1000  # refused inputs kept in memory (all of them are recorded)


def _md(text: str) -> str:
    """``text`` safe inside Markdown (a typed name: no emphasis, links or HTML)."""
    return "".join("\\" + ch if ch in "\\`*_{}[]#!|<>~" else ch for ch in text)


class OperatorAccess:
    """The access side of the console for the pages in ``clients`` (module doc).

    source : the session (its snapshot gives the state the controls depend on)
    record : ``(kind, details)`` → the session's event record (the console's own wrapper)
    """

    def __init__(self, source: SessionView, clients: ClientRegistry, arbiter: ControlArbiter,
                 record: Callable[[str, dict], object]):
        self.source, self.clients, self.arbiter = source, clients, arbiter
        self.read_only = source.read_only
        self._record = record
        self.refusals: deque[dict] = deque(maxlen=REFUSALS_KEPT)

    def refresh(self) -> None:
        """Every page's access banner and controls, where what they depend on changed."""
        snap = self.source.snapshot
        state = None if snap is None else ControllerState(snap.state)
        holder = self.arbiter.holder
        n_req = len(self.arbiter.requests)
        for cid, ui in self.clients.all().items():
            holds = self.arbiter.holds(cid)
            key = (holds, state, holder, n_req, self.read_only,
                   None if holder is None else client_label(holder), client_label(cid))
            if key == ui.access_key:
                continue
            became_holder = holds and not ui.control.controlling
            ui.control.gui_request.label = "Take control" if holder is None else "Request control"
            if became_holder and snap is not None:
                ui.control.set_params(snap.params)
            ui.control.set_access(holds, state, banner=self._banner(holds, holder, n_req,
                                                                    cid),
                                  requesters=n_req)
            ui.access_key = key

    def _banner(self, holds: bool, holder: int | None, n_req: int, cid: int = 0) -> str:
        """The access line of page ``cid``: who has control, and which console this is."""
        me = f" · this page: {console_label(cid)}."
        if self.read_only:
            return "**Replay** — read-only: this console shows a recording."
        if holds:
            named = OPERATOR_NAMES.get(cid)
            who = f"**You have control** as **{_md(named)}**." if named else (
                "**You have control.**")
            return (who + me + (f" {n_req} console(s) ask for control." if n_req else "")
                    + ("" if named else " Type your name below."))
        if holder is None:
            return f"**Control is free** — press *Take control*.{me}"
        named = OPERATOR_NAMES.get(holder)
        label = f"{_md(named)} ({console_label(holder)})" if named else console_label(holder)
        return (f"**Watching** — {label} has control; controls are locked. "
                f"Emergency stop stays available.{me}")

    def request(self, cid: int) -> None:
        """A page asks for control: granted when free, else the holder is asked."""
        granted = self.arbiter.request(cid)
        if self.clients.get(cid) is None:
            return
        if granted:
            self.clients.tell(cid, "Control", "You have control.", color="green", close_s=4)
            return
        self.clients.tell(cid, "Control requested",
                          "Waiting for the operator in control to hand over.", close_s=6)
        self.clients.tell(self.arbiter.holder, "Control requested",
                          f"{client_label(cid)} asks for control: press “Hand over control”.",
                          color="yellow", close_s=10)

    def refused(self, cid: int, field: str, value: object, why: str) -> None:
        """A shown value outside the operator-limits table (ControlPanel refused it): kept
        in ``refusals``, recorded, logged, and the page told."""
        name = client_label(cid)
        shown = repr(value)
        shown = shown if len(shown) <= 40 else shown[:37] + "..."
        event = {"client": name, "field": field, "value": shown, "reason": why,
                 "t_monotonic": time.monotonic()}
        self.refusals.append(event)
        log.warning("rrma-console: refused %s = %s from %s: %s", field, shown, name, why)
        self._record("refused_input", event)
        self.clients.tell(cid, "Refused", f"{why} (got {shown}); the control shows the last "
                          "accepted value.", color="yellow", close_s=8)
