"""``rrma-console --foxglove [PORT]``: the recording's channels live, over the Foxglove
WebSocket protocol (the Foxglove SDK's server), beside the viser console.

Off by default. The live view carries exactly what the session's recording carries — the
project's channels and the Foxglove views (transforms, scene, capsule pose, log), the
same JSON bytes with the same schemas (``core.recording.SCHEMAS``): the recorder's writer
thread hands every message it writes to :meth:`FoxgloveLive.publish` (a recorder tap),
so the view costs the control loop nothing. A session run with ``--no-record`` is
served through a recorder without a file.

Read-only: the server advertises no capability (no client publishing, parameters or
services), so nothing sent to it reaches the controller. Who may connect follows the
console's access rules (console/access.py):

* console on the loopback (the default): the Foxglove server binds 127.0.0.1 only;
* console on another address (it then has a random token): the SDK server still binds
  127.0.0.1 (an ephemeral port) and a small proxy on ``HOST:PORT`` lets through only a
  WebSocket whose URL carries the console's token, ``ws://HOST:PORT/?token=…`` (printed
  at start). The Origin check of the console is not applied: a Foxglove app page is
  always a foreign origin, and the view cannot command anything.

A client that connects mid-session gets the latest layout, scene geometry and static
scene (tube) when it subscribes to them.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http
import logging
import sys
import threading
from typing import TYPE_CHECKING, Any

import foxglove
from websockets.asyncio.client import connect as ws_connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from console.foxglove_client import SUBPROTOCOLS
from console.live import LiveSystem
from core.cli.args import bounded
from core.recording import SCHEMAS, Recorder
from core.recording.messages import dumps_json
from core.recording.writer import LATCHED_TOPICS
from hardware.system import attach_recorder

if TYPE_CHECKING:  # console.access imports viser: not needed where the loop runs
    from console.access import AccessPolicy

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765


#: the --foxglove port (0: any free port)
PORT = bounded(0, 65535, integer=True)


def add_argument(parser: argparse.ArgumentParser) -> None:
    """``--foxglove [PORT]`` (default port 8765; 0: any free port)."""
    parser.add_argument(
        "--foxglove", nargs="?", const=DEFAULT_PORT, default=None, type=PORT, metavar="PORT",
        help=f"also serve the session live to the Foxglove app (WebSocket on PORT, in {PORT}; "
        f"default {DEFAULT_PORT}, 0: any free port; read-only; loopback only unless --host "
        "is another address, then the console's token is required)")


class _Listener(foxglove.ServerListener):
    """Re-sends the latched messages of a channel a client subscribes to."""

    def __init__(self, live: FoxgloveLive) -> None:
        self.live = live

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.live.resend(channel.topic)


class FoxgloveLive:
    """The Foxglove WebSocket server of one console (module doc).

    host, port : where clients connect (port 0: any free port; see :attr:`port`)
    policy     : the console's :class:`~console.access.AccessPolicy`, or anything with its
                 ``token`` and ``query_has_token(path)`` (None: loopback, no token)
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 policy: AccessPolicy | None = None, name: str = "rrma-console") -> None:
        self.policy = policy
        self.context = foxglove.Context()
        self.channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(
                name=schema["title"], encoding="jsonschema", data=dumps_json(schema)),
                message_encoding="json", context=self.context)
            for topic, schema in SCHEMAS.items()
        }
        self._latched: dict[str, tuple[int, bytes]] = {}
        self._lock = threading.Lock()
        loopback = policy is None or policy.token is None
        self.server = foxglove.start_server(
            name=name, host="127.0.0.1", port=port if loopback else 0, context=self.context,
            server_listener=_Listener(self))
        try:
            self.proxy = None if policy is None or loopback else _TokenProxy(
                host, port, policy, self.server.port)
        except BaseException:
            self.server.stop()
            raise
        self.host = "127.0.0.1" if loopback else host
        self.closed = False

    @property
    def port(self) -> int:
        return self.server.port if self.proxy is None else self.proxy.port

    @property
    def url(self) -> str:
        """The WebSocket URL to open in Foxglove (with the token off the loopback)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        query = "" if self.proxy is None or self.policy is None else \
            f"/?token={self.policy.token}"
        return f"ws://{host}:{self.port}{query}"

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """A recorder tap: log one message (JSON bytes) on its channel."""
        channel = self.channels.get(topic)
        if channel is None or self.closed:
            return
        if topic in LATCHED_TOPICS:
            with self._lock:
                self._latched[topic] = (log_time_ns, data)
        channel.log(data, log_time=log_time_ns)

    def resend(self, topic: str) -> None:
        """Log the latest latched message of ``topic`` again (a client just subscribed)."""
        with self._lock:
            latest = self._latched.get(topic)
        if latest is not None and not self.closed:
            self.channels[topic].log(latest[1], log_time=latest[0])

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.proxy is not None:
            self.proxy.close()
        self.server.stop()


class _TokenProxy:
    """A WebSocket proxy on ``host:port`` to the SDK server on 127.0.0.1:``upstream``,
    refusing (403) every handshake without the console's token (module doc)."""

    def __init__(self, host: str, port: int, policy: AccessPolicy, upstream: int) -> None:
        self.policy, self.upstream = policy, upstream
        self.refused: list[str] = []
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self.port = 0
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self.loop.run_until_complete,
                                        args=(self._main(host, port),),
                                        name="rrma-foxglove-proxy", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            self._thread.join(5)
            self.loop.close()
            raise OSError(f"cannot serve Foxglove on {host}:{port}: {self._error}")

    async def _main(self, host: str, port: int) -> None:
        self._stop = asyncio.Event()
        try:
            server = await serve(self._relay, host, port, process_request=self._check,
                                 subprotocols=list(SUBPROTOCOLS))  # type: ignore[arg-type]
        except OSError as e:
            self._error = e
            self._ready.set()
            return
        self.port = int(next(iter(server.sockets)).getsockname()[1])
        self._ready.set()
        async with server:
            await self._stop.wait()

    def _check(self, connection: ServerConnection, request):
        if self.policy.query_has_token(request.path):
            return None
        why = "this Foxglove view needs the console's token: ws://HOST:PORT/?token=…"
        self.refused.append(why)
        log.warning("rrma-console: refused a Foxglove connection from %s: no token",
                    connection.remote_address)
        return connection.respond(http.HTTPStatus.FORBIDDEN, f"rrma-console: {why}\n")

    async def _relay(self, client: ServerConnection) -> None:
        protocols = [client.subprotocol] if client.subprotocol else list(SUBPROTOCOLS)
        async with ws_connect(f"ws://127.0.0.1:{self.upstream}",
                              subprotocols=protocols,  # type: ignore[arg-type]
                              max_size=None) as upstream:
            pumps = [asyncio.create_task(_pump(client, upstream)),
                     asyncio.create_task(_pump(upstream, client))]
            _done, pending = await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()

    def close(self) -> None:
        if self._stop is not None and self.loop.is_running():
            self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)
        if not self._thread.is_alive():
            self.loop.close()


async def _pump(src, dst) -> None:
    with contextlib.suppress(ConnectionClosed):
        async for message in src:
            await dst.send(message)


def serve_system(system, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 policy: AccessPolicy | None = None) -> FoxgloveLive:
    """Serve a ``hardware.system.System`` live: its recorder tapped (a recorder without a
    file when it records nothing); closed with the system. Call it where the system
    lives (this process, or the loop's own process). Raises what the server raises (a
    port in use)."""
    live = FoxgloveLive(host, port, policy)
    recorder = system.recorder
    if recorder is None:  # --no-record: a recorder without a file feeds the view

        recorder = attach_recorder(system, Recorder(None, metadata={"tool": "rrma-console"}))
        system._on_close.append(recorder.close)
    recorder.add_tap(live.publish)
    system._on_close.append(live.close)
    return live


def start(args, live_system, policy: AccessPolicy) -> FoxgloveLive | int | None:
    """``--foxglove``: serve ``live_system`` live — a console.live.LiveSystem (its
    ``system`` is in this process); a hardware.loop_process.LoopProcess cannot be (its
    recorder is in the loop's process); None in a replay. None when not asked for; 2 after
    a one-line error."""
    port = getattr(args, "foxglove", None)
    if port is None:
        return None
    if live_system is None:
        print("rrma-console: --foxglove serves live sessions; open the recording itself in "
              "Foxglove to view a replay", file=sys.stderr)
        return None
    system = live_system.system if isinstance(live_system, LiveSystem) else None
    if system is None:
        print("rrma-console: error: --foxglove needs the control loop in this process "
              "(the live view taps its recorder)", file=sys.stderr)
        return 2
    try:
        live = serve_system(system, args.host, port, policy)
    except Exception as e:  # noqa: BLE001 (the SDK raises its own errors for a busy port)
        print(f"rrma-console: error: --foxglove {port}: {e}", file=sys.stderr)
        return 2
    print(f"Foxglove live view: open {live.url} in Foxglove (Open connection → Foxglove "
          "WebSocket; layout: docs/foxglove-layout.json)", flush=True)
    return live
