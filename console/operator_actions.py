"""Two operator actions on the session that are more than a command: Reset world (the
session rebuilds the system in a thread of its own while the display starts afresh) and
acknowledging the twist alarm (its message cleared by the operator in control only)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from console.alarms import AlarmManager
from console.clients import ClientRegistry
from console.indicators import TwistAlarmLatch
from console.panels import ControlArbiter, client_label
from core.control_types import Command, CommandKind, ControllerState
from core.schedules import Mode
from core.session import LiveSession, SessionView

log = logging.getLogger(__name__)

#: the states in which Reset world is allowed (nothing moves)
RESETTABLE = (ControllerState.IDLE, ControllerState.FAULT, ControllerState.ESTOP)


class OperatorActions:
    """Reset world and the twist alarm's acknowledgement (module doc).

    on_reset    : called in the reset thread once the session was rebuilt (the display's
                  own state: trail, motion, plots)
    on_acknowledged : called after an acknowledgement (refresh the status at once)
    """

    def __init__(self, source: SessionView, live: LiveSession | None, clients: ClientRegistry,
                 arbiter: ControlArbiter, twist: TwistAlarmLatch, *,
                 record: Callable[[str, dict], object],
                 on_reset: Callable[[], object], on_acknowledged: Callable[[], object],
                 alarms: AlarmManager | None = None):
        self.source, self.live, self.clients, self.arbiter = source, live, clients, arbiter
        self.twist = twist
        self.alarms = AlarmManager() if alarms is None else alarms
        self._record, self._on_reset, self._on_acknowledged = record, on_reset, on_acknowledged
        self._resetting = threading.Lock()

    def reset_world(self, cid: int) -> threading.Thread | None:
        """Reset world for the page ``cid`` (the holder, while nothing moves): the
        session's ``reset_world()`` in a thread (returned; None: refused or already
        resetting)."""
        snap = self.source.snapshot
        state = None if snap is None else ControllerState(snap.state)
        if self.live is None or not self.arbiter.holds(cid) or state not in RESETTABLE:
            self.clients.tell(cid, "Not reset", "Reset world needs control and an idle, "
                              "faulted or emergency-stopped system (press Stop first).",
                              color="yellow", close_s=6)
            return None
        if not self._resetting.acquire(blocking=False):
            return None
        live = self.live
        name = client_label(cid)
        self._record("console", {"note": "reset world", "client": name})
        self.clients.broadcast("Reset world", f"By {name}: rebuilding the system…", "blue",
                               close_s=5)

        def run() -> None:
            try:
                live.reset_world()
                self.twist.acknowledge()
                self.alarms.reset()
                self._on_reset()
                self.clients.broadcast("Reset world", "A fresh world: the capsule is back at "
                                       "the start.", "green", close_s=6)
            except Exception as e:  # noqa: BLE001 - told to every page, logged
                log.exception("rrma-console: reset world failed")
                self.clients.broadcast("Reset world failed", f"{type(e).__name__}: {e}", "red")
            finally:
                self._resetting.release()

        thread = threading.Thread(target=run, name="console-reset-world", daemon=True)
        thread.start()
        return thread

    def acknowledge_twist(self, client_id: int | None) -> None:
        """Clear the twist alarm's message: the operator in control only (``client_id``
        None: the local operator, e.g. a test or the CLI)."""
        if not self.source.read_only and not self.arbiter.holds(client_id):
            self.clients.tell(client_id, "Not acknowledged", "Only the operator in control "
                              "can acknowledge the twist alarm.", color="yellow", close_s=6)
            return
        name = "local" if client_id is None else client_label(client_id)
        self._record("console", {"note": "twist alarm acknowledged", "client": name,
                                 "text": self.twist.text})
        self.twist.acknowledge()
        self.alarms.acknowledge(name, ["twist"])
        self._on_acknowledged()

    def _holder_command(self, client_id: int | None, what: str, cmd: Command) -> bool:
        """Submit ``cmd`` for the operator in control (``client_id`` None: local); a page
        that does not hold control (or a replay) is told why not."""
        if self.live is None or client_id is not None and not self.arbiter.holds(client_id):
            self.clients.tell(client_id, f"Not {what}", "Only the operator in control can "
                              f"{what} (a replay: nothing to command).", color="yellow",
                              close_s=6)
            return False
        try:
            self.live.submit(cmd)
        except ValueError as e:
            self.clients.tell(client_id, f"Not {what}", str(e), color="yellow", close_s=6)
            return False
        return True

    def unwind(self, client_id: int | None) -> bool:
        """The twist alarm's Unwind now (core.control_types.CommandKind.UNWIND)."""
        name = "local" if client_id is None else client_label(client_id)
        return self._holder_command(client_id, "unwound",
                                    Command(CommandKind.UNWIND, {}, client=name))

    def switch_to_rrma(self, client_id: int | None) -> bool:
        """The twist alarm's Switch to RRMA (the mode that does not wind the bowel up)."""
        name = "local" if client_id is None else client_label(client_id)
        return self._holder_command(client_id, "switched", Command(
            CommandKind.SET_PARAMS, {"mode": Mode.RRMA}, client=name))

    def acknowledge_alarms(self, client_id: int | None) -> None:
        """Acknowledge every alarm shown (console.alarms): the operator in control only
        (``client_id`` None: the local operator). Ended alarms go; ongoing ones stay,
        marked acknowledged, until they end."""
        if self.source.read_only or not self.arbiter.holds(client_id) and client_id is not None:
            why = ("A replay's alarms are the recording's: nothing to acknowledge."
                   if self.source.read_only else
                   "Only the operator in control can acknowledge alarms.")
            self.clients.tell(client_id, "Not acknowledged", why, color="yellow", close_s=6)
            return
        name = "local" if client_id is None else client_label(client_id)
        if self.alarms.get("twist") is not None:
            self.twist.acknowledge()
        self.alarms.acknowledge(name)
        self._on_acknowledged()
