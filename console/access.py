"""Who may open the console, and how fast a vanished browser is noticed.

Four guards, all at the edge between the network and the console:

* **Bind address** (:func:`check_bind_host`): an address this machine cannot bind is a
  one-line error before anything starts (viser would otherwise retry forever).
* **Origin** (:meth:`AccessPolicy.refusal`): a websocket handshake whose ``Origin`` is
  not the page's own (``Origin`` host:port ≠ ``Host``), or — on a loopback bind — not a
  loopback name, is refused with 403. This stops any other web page the operator has
  open (``http://evil.example.com``, a local dev server on another port, a DNS-rebinding
  page) from driving the magnet. A handshake *without* ``Origin`` is accepted: browsers
  always send one on websockets, so it comes from a local program (a test, a bench
  tool), which could do as much through the loopback anyway; off the loopback the token
  still applies to it.
* **Token** (non-loopback bind only): every request needs the random token — as
  ``?token=…`` in the URL printed at start (like Jupyter), or as the cookie the page
  gets when opened with it (the viser client opens its websocket without the page's
  query string; the browser sends the cookie with it).
* **Heartbeat** (:class:`HeartbeatConnection`): the server pings every
  ``PING_INTERVAL_S`` and closes a connection it has heard nothing from (no pong, no
  message) for ``HEARTBEAT_TIMEOUT_S``, so a browser that vanished without closing (a
  network drop, a suspended laptop) disconnects within ~0.9 s and the console pauses
  propulsion (``Console._on_disconnect``). Why not websockets' own ping timeout alone:
  its keepalive awaits the send buffer's drain before it starts timing the pong, and
  towards a peer that no longer reads, the 25 Hz scene stream fills that buffer, so the
  timeout never starts. Why not an application heartbeat from the page: the page's
  timers are throttled in background tabs, while pongs are answered by the browser's
  network stack whatever the tab does.

viser builds its websocket server with ``websockets.asyncio.server.serve(...,
process_request=…)`` inside ``viser.infra._infra`` and exposes no hook for either;
:func:`guarded_viser_server` therefore wraps that one call while the server is built
(``serve`` is looked up at call time) and raises if viser did not go through it, and
``tests/test_console_access.py`` fails loudly if that changes. pyproject pins viser to
the tested minor version.

:func:`guard_gui_updates` is the same kind of edge for GUI input: viser casts an
incoming value with the handle's type (``float("abc")`` raises in its handler) and
sets any property a client names; the guard keeps only ``value`` and turns a
non-number for a number input into NaN, which the panels then refuse like any value
outside their range.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import http.cookies
import ipaddress
import logging
import math
import re
import secrets
import socket
import threading
import urllib.parse
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import viser
import websockets.asyncio.server as ws_server
from websockets.asyncio.server import ServerConnection

log = logging.getLogger(__name__)

LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})
#: s between keepalive pings (a live browser answers each within milliseconds)
PING_INTERVAL_S = 0.2
#: s of silence (no pong, no message) after which a connection is closed as dead: 4
#: missed pings; with the 0.1 s check a vanished browser is gone within 0.9 s (the
#: operator-lost pause follows within a tick). Live browsers on a loaded 2-core machine
#: went up to 0.45 s without a word (a busy event loop, a page loading its scene).
HEARTBEAT_TIMEOUT_S = 0.8
HEARTBEAT_CHECK_S = 0.1
TOKEN_QUERY = "token"
TOKEN_COOKIE = "rrma_console_token"
_NUMERIC_HOST = re.compile(r"^[0-9.]+$")


# ---------------------------------------------------------------------------
# Bind address
# ---------------------------------------------------------------------------
def check_bind_host(host: str) -> bool:
    """Whether ``host`` is a loopback address (only this machine can connect).

    ValueError (one line) when the address cannot be used: not an address or a
    resolvable name, or not an address of this machine. Checked by binding a throwaway
    socket (port 0) to every address ``host`` resolves to.
    """
    if not host or host != host.strip():
        raise ValueError("not an address or host name")
    if _NUMERIC_HOST.match(host):  # "999.1.1.1" would otherwise go to DNS
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise ValueError("not a valid IPv4 address") from None
    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"cannot resolve it ({getattr(e, 'strerror', None) or e})") from None
    for family, kind, proto, _name, addr in infos:
        with socket.socket(family, kind, proto) as s:
            try:
                s.bind(addr)
            except OSError as e:
                raise ValueError(f"cannot bind {addr[0]} ({e.strerror or e})") from None
    return all(ipaddress.ip_address(str(a[4][0]).split("%")[0]).is_loopback for a in infos)


# ---------------------------------------------------------------------------
# Origin and token
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class AccessPolicy:
    """What a request needs: a same-origin websocket handshake (loopback names only on
    a loopback bind) and, when ``token`` is set, the token (query or cookie)."""

    loopback: bool = True
    token: str | None = None

    @classmethod
    def for_host(cls, host: str) -> AccessPolicy:
        """The policy for binding ``host``: a fresh random token off the loopback.
        ValueError from :func:`check_bind_host`."""
        loopback = check_bind_host(host)
        return cls(loopback=loopback, token=None if loopback else secrets.token_urlsafe(24))

    def cookie_name(self, port: int) -> str:
        return f"{TOKEN_COOKIE}_{port}"  # cookies ignore ports: one name per console

    def _query_token(self, path: str) -> str | None:
        query = urllib.parse.urlsplit(path).query
        values = urllib.parse.parse_qs(query).get(TOKEN_QUERY)
        return values[0] if values else None

    def _cookie_token(self, cookie_header: str | None, port: int) -> str | None:
        if not cookie_header:
            return None
        jar = http.cookies.SimpleCookie()
        try:
            jar.load(cookie_header)
        except http.cookies.CookieError:
            return None
        morsel = jar.get(self.cookie_name(port))
        return None if morsel is None else morsel.value

    def _token_ok(self, given: str | None) -> bool:
        assert self.token is not None
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())

    def query_has_token(self, path: str) -> bool:
        return self.token is not None and self._token_ok(self._query_token(path))

    def refusal(self, path: str, headers: Any, port: int) -> str | None:
        """Why a request (``path`` with query, ``headers``: a mapping with ``get``) to
        the console on ``port`` is refused, or None to let it through."""
        if self.token is not None and not (
            self.query_has_token(path)
            or self._token_ok(self._cookie_token(headers.get("Cookie"), port))
        ):
            return ("this console needs its access token: open the URL it printed at "
                    "start (…/?token=…)")
        if str(headers.get("Upgrade", "")).lower() != "websocket":
            return None
        return self._origin_refusal(headers.get("Origin"), headers.get("Host"))

    def _origin_refusal(self, origin: str | None, host: str | None) -> str | None:
        if origin is None:
            return None  # not a browser (see module doc)
        parts = urllib.parse.urlsplit(origin)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            return f"websocket from a foreign origin {origin!r}"
        if host is None or parts.netloc.lower() != host.strip().lower():
            return f"websocket from a foreign origin {origin!r} (the console is {host})"
        if self.loopback and (parts.hostname or "") not in LOOPBACK_NAMES:
            return f"websocket from {origin!r}: a loopback console accepts loopback pages only"
        return None

    def cookie(self, port: int) -> str:
        """The Set-Cookie value handed to a page opened with the token."""
        assert self.token is not None
        return f"{self.cookie_name(port)}={self.token}; Path=/; HttpOnly; SameSite=Strict"


def console_urls(host: str, port: int, token: str | None) -> list[str]:
    """The URLs to print: ``http://HOST:PORT`` (+ ``/?token=…``); for a wildcard bind,
    this machine's name and the loopback."""
    hosts = [host]
    if host in ("0.0.0.0", "::"):
        hosts = [socket.gethostname(), "127.0.0.1"]
    suffix = "" if token is None else f"/?{TOKEN_QUERY}={token}"
    return [f"http://{f'[{h}]' if ':' in h else h}:{port}{suffix}" for h in hosts]


# ---------------------------------------------------------------------------
# Heartbeat
# ---------------------------------------------------------------------------
class HeartbeatConnection(ServerConnection):
    """A websockets server connection closed after ``HEARTBEAT_TIMEOUT_S`` without any
    data from the client (module doc). ``max_silence_s``: the longest gap seen."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.last_heard = self.loop.time()
        self.max_silence_s = 0.0
        self._heartbeat: asyncio.Task | None = None

    def data_received(self, data: bytes) -> None:
        now = self.loop.time()
        self.max_silence_s = max(self.max_silence_s, now - self.last_heard)
        self.last_heard = now
        super().data_received(data)

    def start_keepalive(self) -> None:
        super().start_keepalive()
        self.last_heard = self.loop.time()
        self._heartbeat = self.loop.create_task(self._watch())

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        if self._heartbeat is not None:
            self._heartbeat.cancel()

    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(HEARTBEAT_CHECK_S)
            silent = self.loop.time() - self.last_heard
            if silent > HEARTBEAT_TIMEOUT_S:
                log.warning("rrma-console: no heartbeat from %s for %.2f s: closing it",
                            self.remote_address, silent)
                self.transport.abort()
                return


# ---------------------------------------------------------------------------
# The viser server with these guards
# ---------------------------------------------------------------------------
_SERVE_LOCK = threading.Lock()


def _guarded_process_request(policy: AccessPolicy, inner, refused: list):
    """``process_request`` for websockets' ``serve``: the policy first, then viser's."""

    def process_request(connection: ServerConnection, request):
        port = int(connection.local_address[1])
        why = policy.refusal(request.path, request.headers, port)
        if why is not None:
            log.warning("rrma-console: refused a request from %s: %s",
                        connection.remote_address, why)
            refused.append(why)
            return connection.respond(http.HTTPStatus.FORBIDDEN, f"rrma-console: {why}\n")
        response = inner(connection, request) if inner is not None else None
        if response is not None and policy.query_has_token(request.path):
            response.headers["Set-Cookie"] = policy.cookie(port)
        return response

    return process_request


@contextlib.contextmanager
def _serve_with(policy: AccessPolicy, calls: list, refused: list) -> Iterator[None]:
    """While viser builds its server: its ``serve`` call gets the policy and heartbeat."""
    original = ws_server.serve

    def serve(handler, *args, process_request=None, **kwargs):
        calls.append(process_request)
        kwargs.update(ping_interval=PING_INTERVAL_S, ping_timeout=HEARTBEAT_TIMEOUT_S,
                      create_connection=HeartbeatConnection)
        return original(handler, *args,
                        process_request=_guarded_process_request(policy, process_request,
                                                                 refused), **kwargs)

    with _SERVE_LOCK:
        ws_server.serve = serve  # type: ignore[misc, assignment]
        try:
            yield
        finally:
            ws_server.serve = original  # type: ignore[misc]


class GuardedServer(viser.ViserServer):
    """A :class:`viser.ViserServer` whose websocket server applies ``policy`` and the
    heartbeat (module doc). ``refused``: why each refused request was refused."""

    def __init__(self, host: str, port: int, policy: AccessPolicy | None = None,
                 **kwargs: Any) -> None:
        self.policy = policy or AccessPolicy()
        self.refused: list[str] = []
        calls: list = []
        with _serve_with(self.policy, calls, self.refused):
            super().__init__(host=host, port=port, **kwargs)
        if not calls or calls[-1] is None:
            self.stop()
            raise RuntimeError(
                "viser no longer builds its websocket server with "
                "websockets.asyncio.server.serve(..., process_request=...): the console's "
                "origin/token checks and heartbeat (console/access.py) are not installed")


# ---------------------------------------------------------------------------
# Incoming GUI values
# ---------------------------------------------------------------------------
_GUARDED: weakref.WeakSet = weakref.WeakSet()


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def sanitize_updates(current: object, updates: object) -> dict:
    """The part of a client's GUI update viser may apply to an input whose value is
    ``current``: only ``value``, of ``current``'s type; a non-number for a number input
    becomes NaN (refused by the panel, which puts its value back); else dropped."""
    if not isinstance(updates, dict) or "value" not in updates:
        return {}
    v = updates["value"]
    if isinstance(current, bool):
        ok = isinstance(v, bool)
    elif isinstance(current, float):
        try:
            return {"value": float(v) if _is_number(v) else math.nan}
        except OverflowError:  # an int beyond float range
            return {"value": math.nan}
    elif isinstance(current, int):
        ok = _is_number(v) and float(v).is_integer()
    elif isinstance(current, str):
        ok = isinstance(v, str)
    elif isinstance(current, tuple):
        ok = (isinstance(v, list | tuple) and len(v) == len(current)
              and all(type(a) is type(b) or (_is_number(a) and _is_number(b))
                      for a, b in zip(v, current, strict=True)))
    else:
        ok = False
    return {"value": v} if ok else {}


def guard_gui_updates(gui: viser.GuiApi) -> None:
    """Sanitize (:func:`sanitize_updates`) every GUI update a client sends to ``gui``
    before viser applies it. Idempotent. RuntimeError if viser's handler moved."""
    if gui in _GUARDED:
        return
    from viser import _messages

    conn = gui._websock_interface
    original = gui._handle_gui_updates
    try:
        conn.unregister_handler(_messages.GuiUpdateMessage, original)
    except (AssertionError, ValueError) as e:
        raise RuntimeError("viser no longer applies GUI updates in GuiApi._handle_gui_updates: "
                           "console/access.py's input guard is not installed") from e

    async def guarded(client_id, message) -> None:
        handle = gui._gui_input_handle_from_uuid.get(message.uuid)
        if handle is not None:
            clean = sanitize_updates(handle._impl.value, message.updates)
            if clean != message.updates:
                log.warning("rrma-console: client %s sent GUI update %r for %r; applying %r",
                            client_id, message.updates, handle.label, clean)
            message.updates = clean
        await original(client_id, message)

    conn.register_handler(_messages.GuiUpdateMessage, guarded)
    _GUARDED.add(gui)
