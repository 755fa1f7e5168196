"""Who may open the console (console/access.py), tested the way a hostile client would.

A real viser server (``GuardedServer``) runs in-process with the console over a
controller stand-in; raw websocket clients (the ``websockets`` package viser is built
on) open it with a foreign or its own ``Origin``, with and without the token, forge
GUI updates in viser's wire format, or vanish without closing (a raw TCP client that
never answers a ping). The CLI's bad-host check runs as a subprocess.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time

import msgspec
import pytest
import viser
import websockets.sync.client as ws_client
from conftest import (  # (tests/ is on sys.path under pytest)
    StandInSession,
    non_loopback_address,
    wait_for,
)
from websockets.exceptions import ConnectionClosed, InvalidStatus

from bench.console_rate import decode_window
from console import access
from console.access import AccessPolicy, GuardedServer
from console.app import build_console
from core.control_types import CommandKind, ControllerState, OperatorParams, Snapshot
from core.layout import grid_positions

PROTOCOL = f"viser-v{viser.__version__}"
#: s: the bound on a hang of any awaited event here (a connect, a refusal, a command): 20 s
#: was exceeded once with a core kept busy beside the suite's two workers and a browser
HANG_S = 90.0
#: viser counts a client as connected at its first camera report (as a browser sends)
CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
          "position": [0.0, -1.0, 0.5], "fov": 0.8, "near": 0.01, "far": 100.0,
          "image_height": 600, "image_width": 800, "look_at": [0.0, 0.0, 0.0],
          "up_direction": [0.0, 0.0, 1.0]}


def snapshot(state=ControllerState.PROPELLING) -> Snapshot:
    return Snapshot(t=1.0, tick=100, state=state, reason="", params=OperatorParams(),
                    estimate=None, heading=None, actuator_target=None, actuator_axis=None,
                    theta_ax=0.0, actuator_actual=None, motor_angle_deg=None,
                    travelled_m=0.0, speed_m_s=0.0, net_roll_turns=0.0, forces=None,
                    published_monotonic=time.monotonic())


class Controller(StandInSession):
    """Records submitted commands with their arrival time (``arrivals``); its snapshot is
    always fresh (a running loop)."""

    def __init__(self):
        super().__init__(snapshot(), alive=True)
        self.arrivals: list = []  # (monotonic time, Command)

    def submit(self, cmd) -> None:
        super().submit(cmd)
        self.arrivals.append((time.monotonic(), cmd))


class RawClient:
    """A viser websocket client without a browser: reads and decodes every frame on a
    thread (answering pings, as a browser does), sends msgpack messages as the viser
    client does."""

    def __init__(self, url: str, **kw):
        self.ws = ws_client.connect(url, subprotocols=[PROTOCOL], **kw)
        self.messages: list[dict] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self.send(CAMERA)

    def _read(self) -> None:
        try:
            for frame in self.ws:
                if isinstance(frame, bytes):
                    self.messages.extend(decode_window(frame))
        except ConnectionClosed:
            pass

    def send(self, message: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def of_type(self, kind: str) -> list[dict]:
        return [m for m in list(self.messages) if m.get("type") == kind]

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=5)


@pytest.fixture
def console():
    server = GuardedServer("127.0.0.1", 0, AccessPolicy(), verbose=False)
    ctl = Controller()
    con = build_console(server, ctl, sensor_positions=grid_positions(), start=False)
    yield server, con, ctl
    server.stop()


def _url(server, path: str = "") -> str:
    return f"ws://127.0.0.1:{server.get_port()}{path}"


def test_a_foreign_origin_is_refused_the_consoles_own_is_accepted(console):
    server, con, ctl = console
    port = server.get_port()
    for origin in ("http://evil.example.com", f"http://evil.example.com:{port}",
                   f"http://localhost:{port + 1}", "null"):
        with pytest.raises(InvalidStatus) as e:
            ws_client.connect(_url(server), subprotocols=[PROTOCOL], origin=origin)
        assert e.value.response.status_code == 403
        assert b"foreign origin" in e.value.response.body
    time.sleep(0.2)  # a window in which nothing may happen: no refused client turns up
    assert con.clients == {} and con.arbiter.holder is None  # nobody got in, nor control
    own = RawClient(_url(server), origin=f"http://127.0.0.1:{port}")
    try:
        wait_for(lambda: con.clients, HANG_S, "the console's own page to connect")
        assert con.arbiter.holder is not None  # it got control
    finally:
        own.close()
    scripted = RawClient(_url(server))  # no Origin at all: a local program, not a page
    try:
        wait_for(lambda: con.clients, HANG_S, "a client without Origin to connect")
    finally:
        scripted.close()


def test_a_dns_rebinding_page_is_refused_on_a_loopback_console():
    policy = AccessPolicy(loopback=True)
    # evil.example.com resolved to 127.0.0.1: same-origin, but not a loopback name
    headers = {"Upgrade": "websocket", "Origin": "http://evil.example.com:8080",
               "Host": "evil.example.com:8080"}
    assert "loopback" in policy.refusal("/", headers, 8080)
    ok = {"Upgrade": "websocket", "Origin": "http://localhost:9000", "Host": "localhost:9000"}
    assert policy.refusal("/", ok, 8080) is None  # e.g. through `ssh -L 9000:…:8080`
    assert policy.refusal("/", {"Host": "evil.example.com"}, 8080) is None  # plain HTTP


def test_forged_gui_updates_are_refused_and_snap_back(console):
    server, con, ctl = console
    client = RawClient(_url(server))
    try:
        (cid,) = wait_for(lambda: list(con.clients), HANG_S, "the client")
        panel = con.control_panel(cid)
        d = panel.gui_sliders["d"]._impl.uuid
        forged = [(d, {"value": 60.0}), (d, {"value": "abc"}), (d, {"value": None}),
                  (panel.gui_sliders["alpha"]._impl.uuid, {"value": 80.0}),
                  (panel.gui_mode._impl.uuid, {"value": "BOGUS"}),
                  (d, {"min": 0.0, "max": 1000.0, "value": 1000.0})]
        for k, (uuid, updates) in enumerate(forged, start=1):
            client.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})
            wait_for(lambda k=k: len(con.refusals) >= k, HANG_S, f"refusal {k}")
        assert ctl.commands == []  # nothing reached the controller
        assert [r["field"] for r in con.refusals] == ["d", "d", "d", "alpha", "mode", "d"]
        assert all(r["client"] == f"Console {cid + 1}" for r in con.refusals)
        assert panel.get_params() == OperatorParams()
        assert panel.gui_sliders["d"].max == 250.0 and panel.gui_sliders["d"].min == 100.0
        # the client got its value put back, and was told
        wait_for(lambda: len(client.of_type("NotificationShowMessage")) >= 6, HANG_S, "toasts")
        titles = {m["props"]["title"] for m in client.of_type("NotificationShowMessage")}
        assert "Refused" in titles
        back = [m["updates"]["value"] for m in client.of_type("GuiUpdateMessage")
                if m["uuid"] == d and "value" in m["updates"]]
        assert back and back[-1] == 150.0
        # a value inside the range goes through
        client.send({"type": "GuiUpdateMessage", "uuid": d, "updates": {"value": 250.0}})
        wait_for(lambda: ctl.commands, HANG_S, "d = 250 mm at the controller")
        ((_t, cmd),) = ctl.arrivals
        assert cmd.kind == CommandKind.SET_PARAMS and cmd.params == {"d": pytest.approx(0.25)}
    finally:
        client.close()


def test_closing_the_controlling_client_submits_operator_lost_at_once(console, monkeypatch):
    """"At once": by the close itself. Nothing else could submit it here: the console is
    not stepping (built with start=False) and the heartbeat's silence check is off for
    this test (a client that answers pings would not trip it anyway)."""
    server, con, ctl = console
    monkeypatch.setattr(access, "HEARTBEAT_TIMEOUT_S", 1e6)  # read at every check
    holder = RawClient(_url(server))
    (cid,) = wait_for(lambda: list(con.clients), HANG_S, "the holder")
    watcher = RawClient(_url(server))
    wait_for(lambda: len(con.clients) == 2, HANG_S, "the watcher")
    assert con.arbiter.holds(cid)
    t0 = time.monotonic()
    holder.close()
    wait_for(lambda: ctl.commands, HANG_S, "OPERATOR_LOST")
    t, cmd = ctl.arrivals[0]
    assert cmd.kind == CommandKind.OPERATOR_LOST and cmd.client == f"Console {cid + 1}"
    print(f"OPERATOR_LOST {t - t0:.3f} s after the close")
    wait_for(lambda: watcher.of_type("NotificationShowMessage"), HANG_S, "the watcher told")
    titles = [m["props"]["title"] for m in watcher.of_type("NotificationShowMessage")]
    assert f"Operator Console {cid + 1} disconnected: propulsion paused" in titles
    watcher.close()


def _silent_client(port: int) -> socket.socket:
    """A websocket handshake over a raw socket, then silence: never reads, never pongs
    (a browser whose network vanished)."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                  "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                  f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {PROTOCOL}\r\n\r\n"
                  ).encode())
    assert b"101" in sock.recv(12)
    from websockets.frames import OP_BINARY, Frame

    sock.sendall(Frame(OP_BINARY, msgspec.msgpack.encode(CAMERA)).serialize(mask=True))
    return sock


def test_a_vanished_controlling_client_is_dropped_within_the_heartbeat(console):
    """A client silent since its handshake (a connection nobody closes) is dropped by the
    server's heartbeat and OPERATOR_LOST submitted; how long it took is printed, not
    asserted (a loaded machine delays the server's loop)."""
    server, con, ctl = console
    sock = _silent_client(server.get_port())
    t0 = time.monotonic()
    try:
        (cid,) = wait_for(lambda: list(con.clients), HANG_S, "the silent client")
        assert con.arbiter.holds(cid)
        wait_for(lambda: ctl.commands, HANG_S, "OPERATOR_LOST after the heartbeat")
        t, cmd = ctl.arrivals[0]
        assert cmd.kind == CommandKind.OPERATOR_LOST and cmd.client == f"Console {cid + 1}"
        print(f"dropped {t - t0:.3f} s after the handshake "
              f"(heartbeat {access.HEARTBEAT_TIMEOUT_S} s + a {access.HEARTBEAT_CHECK_S} s "
              "check)")
    finally:
        sock.close()


def test_a_live_client_keeps_its_connection(console):
    server, con, ctl = console
    client = RawClient(_url(server))  # answers pings (its reader thread)
    try:
        wait_for(lambda: con.clients, HANG_S, "the client")
        time.sleep(3 * access.HEARTBEAT_TIMEOUT_S)  # a window in which nothing may happen
        assert con.clients and ctl.commands == []
    finally:
        client.close()


def test_a_non_loopback_console_requires_its_token():
    host = non_loopback_address()
    policy = AccessPolicy.for_host(host or "0.0.0.0")
    assert not policy.loopback and policy.token and len(policy.token) >= 32
    assert AccessPolicy.for_host(host or "0.0.0.0").token != policy.token  # random
    # the check itself (always runs)
    ws = {"Upgrade": "websocket", "Host": "h:1"}
    assert "token" in policy.refusal("/", ws, 1)
    assert policy.refusal(f"/?token={policy.token}", ws, 1) is None
    assert "token" in policy.refusal("/?token=wrong", ws, 1)
    cookie = {**ws, "Cookie": f"a=b; {policy.cookie_name(1)}={policy.token}"}
    assert policy.refusal("/", cookie, 1) is None
    assert "token" in policy.refusal("/", {**ws, "Cookie": f"{policy.cookie_name(2)}=x"}, 1)
    if host is None:
        pytest.skip("no non-loopback address on this machine: the check was tested directly")
    server = GuardedServer(host, 0, policy, verbose=False)
    try:
        port = server.get_port()
        base = f"ws://{host}:{port}"
        with pytest.raises(InvalidStatus) as e:
            ws_client.connect(base, subprotocols=[PROTOCOL], origin=f"http://{host}:{port}")
        assert e.value.response.status_code == 403 and b"token" in e.value.response.body
        ok = RawClient(f"{base}/?token={policy.token}", origin=f"http://{host}:{port}")
        ok.close()
        # the page opened with the token gets it as a cookie (the viser client opens its
        # websocket without the page's query string)
        import urllib.error
        import urllib.request

        with pytest.raises(urllib.error.HTTPError) as he:
            urllib.request.urlopen(f"http://{host}:{port}/", timeout=5)
        assert he.value.code == 403
        with urllib.request.urlopen(f"http://{host}:{port}/?token={policy.token}",
                                    timeout=5) as r:
            assert r.status == 200
            set_cookie = r.headers["Set-Cookie"]
        assert policy.token in set_cookie and "HttpOnly" in set_cookie
        cookie_client = RawClient(base, additional_headers={"Cookie": set_cookie.split(";")[0]},
                                  origin=f"http://{host}:{port}")
        cookie_client.close()
    finally:
        server.stop()


def test_urls_printed_carry_the_token():
    assert access.console_urls("127.0.0.1", 8080, None) == ["http://127.0.0.1:8080"]
    assert access.console_urls("192.0.2.2", 81, "abc") == ["http://192.0.2.2:81/?token=abc"]
    assert access.console_urls("::1", 81, None) == ["http://[::1]:81"]
    urls = access.console_urls("0.0.0.0", 81, "t")
    assert urls[-1] == "http://127.0.0.1:81/?token=t" and len(urls) == 2


def test_an_unusable_host_is_one_line_and_exit_2_at_once():
    for host in ("999.1.1.1", "10.255.255.254"):
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "console.app", "--host", host, "--no-record"],
                           capture_output=True, text=True, timeout=60)
        elapsed = time.monotonic() - t0
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"rrma-console: error: --host {host}")
        # "at once": no retrying (viser would retry an unusable address forever; the
        # subprocess timeout is the hang guard) — the time is printed, not asserted
        assert r.stdout == "", r.stdout
        print(f"--host {host}: exit 2 after {elapsed:.1f} s")
    for bad in ("", " 127.0.0.1", "nonexistent.invalid"):
        with pytest.raises(ValueError):
            access.check_bind_host(bad)
    assert access.check_bind_host("127.0.0.1") and access.check_bind_host("localhost")
    assert not access.check_bind_host("0.0.0.0")


def test_the_viser_hooks_are_where_the_console_expects_them(monkeypatch):
    """Fails loudly when a viser upgrade moves what console/access.py wraps."""
    import contextlib

    server = GuardedServer("127.0.0.1", 0, verbose=False)
    try:
        assert server.policy == AccessPolicy()
        gui = viser.GuiApi  # the input guard wraps GuiApi._handle_gui_updates
        assert callable(getattr(gui, "_handle_gui_updates", None))
        access.guard_gui_updates(server.gui)
        access.guard_gui_updates(server.gui)  # idempotent
    finally:
        server.stop()
    # if viser stopped building its server through websockets' serve, construction fails
    monkeypatch.setattr(access, "_serve_with", lambda *a: contextlib.nullcontext())
    with pytest.raises(RuntimeError, match="websockets.asyncio.server.serve"):
        GuardedServer("127.0.0.1", 0, verbose=False)


def test_nan_never_reaches_the_controller_through_the_table():
    from console.panels import refusal

    values = {"theta_ar": 90.0, "alpha": 10.0, "beta": 0.0, "d": 150.0, "speed": 360.0}
    assert refusal("RRMA", values) is None
    assert refusal("RRMA", {**values, "d": math.nan})[0] == "d"
    assert refusal("RRMA", {**values, "d": True})[0] == "d"
    assert refusal("rrma", values)[0] == "mode"  # exactly one of the dropdown's options
    assert refusal("RRMA", {**values, "d": 250.0}) is None
    assert refusal("RRMA", {**values, "d": 250.0001})[0] == "d"


def test_cli_off_the_loopback_prints_a_token_url_and_enforces_it():
    import re
    import signal
    import urllib.error
    import urllib.request

    host = non_loopback_address()
    if host is None:
        pytest.skip("no non-loopback address on this machine")
    with socket.socket() as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "console.app", "--host", host, "--port",
                             str(port), "--no-record"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        while line and "Open http" not in line:
            line = proc.stdout.readline()
        m = re.search(rf"http://{re.escape(host)}:{port}/\?token=([\w-]+)", line)
        assert m, line
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"http://{host}:{port}/", timeout=10)
        e.value.close()  # the error holds the response's socket
        assert e.value.code == 403
        with urllib.request.urlopen(m.group(0), timeout=10) as r:
            assert r.status == 200 and m.group(1) in r.headers["Set-Cookie"]
    finally:
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "requires the access token" in err
