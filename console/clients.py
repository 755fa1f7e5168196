"""The pages connected to the console: one :class:`ClientUI` per browser tab, kept by a
thread-safe :class:`ClientRegistry` that also speaks to them (a toast to one page or to
every page). A page that vanished while being spoken to is not an error of the caller."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import viser

from console.panels import AutopilotPanel, ControlPanel, ViewPanel

log = logging.getLogger(__name__)


@dataclass
class ClientUI:
    """One connected page: its handle and its own panels."""

    client: viser.ClientHandle
    control: ControlPanel
    view: ViewPanel
    auto: AutopilotPanel | None = None
    access_key: tuple = ()  # what its access banner last showed (console.operators)
    followed: np.ndarray | None = None  # the capsule position its camera last followed (m)


def notify(client, title: str, body: str, color: str | None = None,
           close_s: float | None = None) -> None:
    """A toast on one page (``close_s`` s: closes itself; None: stays until closed)."""
    try:
        client.add_notification(title, body, color=color, auto_close_seconds=close_s)
    except Exception:  # noqa: BLE001 (a vanished client must not break the caller)
        log.debug("notification to client failed", exc_info=True)


def connected(client) -> bool:
    """False once the page's connection has closed, before viser's disconnect callback has
    removed it (two pages closing at once: the first one's callback refreshed the second's
    controls, and viser warned of writes to a closed connection, which under the tests'
    warnings-as-errors ended that callback before it paused propulsion). Unknown: True."""
    try:
        return not client._websock_connection.get_message_buffer().done
    except AttributeError:
        return True


class ClientRegistry:
    """The connected pages by client id (viser's), safe to use from any thread."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._clients: dict[int, ClientUI] = {}

    def add(self, ui: ClientUI) -> None:
        with self._lock:
            self._clients[ui.client.client_id] = ui

    def remove(self, client_id: int) -> ClientUI | None:
        with self._lock:
            return self._clients.pop(client_id, None)

    def get(self, client_id: int | None) -> ClientUI | None:
        if client_id is None:
            return None
        with self._lock:
            return self._clients.get(client_id)

    def all(self) -> dict[int, ClientUI]:
        """A copy of the pages still connected (:func:`connected`): iterate it while pages
        come and go."""
        with self._lock:
            return {k: ui for k, ui in self._clients.items() if connected(ui.client)}

    def tell(self, client_id: int | None, title: str, body: str, color: str | None = None,
             close_s: float | None = None) -> None:
        """A toast on one page, if it is still connected."""
        ui = self.get(client_id)
        if ui is not None:
            notify(ui.client, title, body, color=color, close_s=close_s)

    def broadcast(self, title: str, body: str, color: str,
                  close_s: float | None = None) -> None:
        """A toast on every page."""
        for ui in self.all().values():
            notify(ui.client, title, body, color=color, close_s=close_s)
