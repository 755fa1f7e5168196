"""A plain WebSocket client of the Foxglove WebSocket protocol (the live view's other end).

What the Foxglove app does when it opens ``ws://HOST:PORT``, in ~100 lines of
``websockets``: read ``serverInfo`` and the ``advertise`` messages (one per channel),
send a ``subscribe`` for the topics wanted, then read the binary *message data* frames
(opcode 1, subscription id u32, log time u64 ns, payload: here JSON). The tests use it to
check that ``rrma-console --foxglove`` delivers; ``rrma-bench realtime --foxglove`` runs
it in a process of its own (``python -m console.foxglove_client URL``) as a subscriber
of every channel, so the loop is measured with the server actually sending.

``python -m console.foxglove_client URL [--topics T,…]`` counts what arrives until its
standard input closes (then what was on its way: until nothing came for 1 s) or
``--seconds`` pass, then prints one JSON line: ``messages``, ``bytes``, ``per_topic``,
``last_log_time_ns``.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import threading
import time
from collections import Counter

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

#: what the SDK's server speaks (the newer name first)
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 1  # opcode of a binary message-data frame


class FoxgloveClient:
    """Connect to ``url`` and subscribe to ``topics`` (None: every advertised channel).

    :attr:`info` is the server's ``serverInfo``; :attr:`channels` topic → the advertised
    channel (id, encoding, schemaName, schema …). Raises TimeoutError when a wanted topic
    is not advertised within ``timeout`` s, ``websockets`` errors when the handshake is
    refused (``InvalidStatus``: 403 without the console's token)."""

    def __init__(self, url: str, topics: list[str] | None = None, timeout: float = 10.0):
        self.ws: ClientConnection = connect(url, subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
                                            open_timeout=timeout, max_size=None)
        try:
            self.info = self._next_json(timeout, "serverInfo")
            self.channels: dict[str, dict] = {}
            self._advertised(topics, timeout)
            want = list(self.channels) if topics is None else topics
            self.subscriptions = {k + 1: topic for k, topic in enumerate(want)}
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": k, "channelId": self.channels[t]["id"]}
                for k, t in self.subscriptions.items()]}))
        except BaseException:
            self.ws.close()
            raise

    def _next_json(self, timeout: float, op: str | None = None) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            m = self.ws.recv(timeout=max(0.0, deadline - time.monotonic()))
            if isinstance(m, str):
                msg = json.loads(m)
                if op is None or msg.get("op") == op:
                    return msg

    def _advertised(self, topics: list[str] | None, timeout: float) -> None:
        """Read advertisements until every wanted topic is known (None: the first batch)."""
        deadline = time.monotonic() + timeout
        while True:
            msg = self._next_json(max(0.0, deadline - time.monotonic()), "advertise")
            self.channels.update({c["topic"]: c for c in msg["channels"]})
            if topics is None or set(topics) <= set(self.channels):
                return

    def receive(self, timeout: float = 1.0) -> tuple[str, int, bytes] | None:
        """The next message (topic, log time ns, payload), None if none within ``timeout``
        s; status and other text messages are skipped."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                m = self.ws.recv(timeout=max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                return None
            if isinstance(m, bytes) and m and m[0] == MESSAGE_DATA:
                sub, ns = struct.unpack_from("<IQ", m, 1)
                return self.subscriptions[sub], ns, m[13:]

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: s: once told to stop, the client still reads until nothing came for this long (what
#: was on its way), at most :data:`DRAIN_MAX_S`
DRAIN_QUIET_S = 1.0
DRAIN_MAX_S = 15.0


def _count(client: FoxgloveClient, stop: threading.Event, seconds: float | None) -> dict:
    counts: Counter[str] = Counter()
    size, last = 0, 0
    deadline = None if seconds is None else time.monotonic() + seconds
    drain_until = None
    while deadline is None or time.monotonic() < deadline:
        if stop.is_set() and drain_until is None:
            drain_until = time.monotonic() + DRAIN_MAX_S
        try:
            got = client.receive(DRAIN_QUIET_S if drain_until is not None else 0.2)
        except ConnectionClosed:
            break
        if got is not None:
            counts[got[0]] += 1
            size += len(got[2])
            last = max(last, got[1])
        elif drain_until is not None:  # nothing more on its way
            break
        if drain_until is not None and time.monotonic() > drain_until:
            break
    return {"messages": sum(counts.values()), "bytes": size, "per_topic": dict(counts),
            "last_log_time_ns": last}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m console.foxglove_client",
                                description="Subscribe to a Foxglove WebSocket server and "
                                "count what arrives (until stdin closes or --seconds pass).")
    p.add_argument("url")
    p.add_argument("--topics", default=None, help="comma-separated (default: every channel)")
    p.add_argument("--seconds", type=float, default=None)
    args = p.parse_args(argv)
    stop = threading.Event()

    def watch_stdin() -> None:
        sys.stdin.read()
        stop.set()

    if args.seconds is None:
        threading.Thread(target=watch_stdin, daemon=True).start()
    topics = None if args.topics is None else args.topics.split(",")
    with FoxgloveClient(args.url, topics) as client:
        print(json.dumps({"ready": True}), flush=True)
        out = _count(client, stop, args.seconds)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
