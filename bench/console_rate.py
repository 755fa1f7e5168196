"""Scene-update rate reaching a browser, and the control loop's timing meanwhile.

``rrma-bench console-rate [--seconds 30] [--mode RRMA] [--tube intestine] [--in-process]
[--viewport 1400x900] [--json PATH|-]`` (also ``python -m bench.console_rate …``)

Starts the real console (``python -m console.app``, its loop in a process of its own,
simulated world on ``--tube`` — the 3 m intestine by default, so that a long run keeps
propelling —, no recording) in a subprocess on a free port, opens it in Debian's
headless chromium through Playwright, presses Start, and for ``--seconds`` decodes every
websocket frame the *browser* receives (viser's wire format: 16-byte header,
zstd-compressed msgpack) to count the frames that move the magnet or the capsule's
estimate (``/actuator``, ``/capsule/estimate``: position or orientation): that is the
scene update rate seen by the client. Every 5 s it reads the page's state banner
(``states_seen``); a pause (the simulated capsule stuck, or the console taking the page
for gone on a starved machine) is resumed as an operator would (take control, Start;
``pauses_resumed``), so that the window is a propelling run. It then stops the console
with SIGINT and reads its loop summary (tick p50/p99, missed ticks, display step p99).
``--in-process`` runs the console with its loop in the console's own process (the
display then shares the interpreter with the loop), for the comparison. Targets: ≥ 20 Hz
scene updates; 100 Hz loop with p99 tick ≤ 5 ms and no missed ticks. Numbers on a shared
2-core machine are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from core.cli.args import BadArguments, OneLineParser, bounded, emit_report, output_file

HELP = ("scene updates reaching a browser (the real console, headless chromium) and the "
        "loop's timing meanwhile")

#: the measurement window: s
SECONDS = bounded(1.0, 3600.0, "s")
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]
SCENE_NODE = "/actuator"
#: the nodes whose moves count as scene updates: the magnet (it moves while propelling)
#: and the capsule's estimate (it moves with every new estimate, in any state)
SCENE_NODES = (SCENE_NODE, "/capsule/estimate")
#: the simulated tube of the run: long (3 m), so that a 5-minute run keeps propelling
DEFAULT_TUBE = "intestine"
STATE_EVERY_S = 5.0  # s between readings of the page's state banner during the window


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def decode_window(payload: bytes) -> list[dict]:
    """Messages of one viser websocket frame (server → client)."""
    import msgspec
    import zstandard

    n_inner = int.from_bytes(payload[0:8], "little")
    n_comp = int.from_bytes(payload[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(payload[16:16 + n_comp],
                                                    max_output_size=n_inner)
    return list(msgspec.msgpack.decode(inner).get("messages", ()))


def moves_node(messages: list[dict], name: str | tuple[str, ...] = SCENE_NODES) -> bool:
    """Whether one of the messages moves the node ``name`` (or one of the names)."""
    names = (name,) if isinstance(name, str) else name
    return any(m.get("type") in ("SetPositionMessage", "SetOrientationMessage")
               and m.get("name") in names for m in messages)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--seconds", type=SECONDS, default=30.0,
                    help=f"measurement window, in {SECONDS} (default 30)")
    ap.add_argument("--mode", default="RRMA", choices=("DMA", "CRMA", "RRMA"))
    ap.add_argument("--tube", default=DEFAULT_TUBE,
                    help=f"simulated tube (default {DEFAULT_TUBE}: 3 m, propelling all along "
                    "a long run; phantom, straight, colon155 are shorter)")
    ap.add_argument("--viewport", default="1400x900", metavar="WxH",
                    help="browser window size in px (software WebGL cost scales with it)")
    ap.add_argument("--in-process", action="store_true",
                    help="the loop in the console's process (rrma-console --in-process: "
                    "the display shares the interpreter with the loop), for comparison")
    ap.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                    help="write the result as JSON ('-': stdout); its directory must exist")


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = OneLineParser(prog="rrma-bench console-rate", description=HELP)
    add_arguments(ap)
    return ap.parse_args(argv)


def parse_viewport(text: str) -> tuple[int, int]:
    """``"WxH"`` → (W, H) px, each in 200–4000; ValueError otherwise."""
    try:
        vw, vh = (int(v) for v in text.lower().split("x"))
    except ValueError:
        vw = vh = 0
    if not (200 <= vw <= 4000 and 200 <= vh <= 4000):
        raise ValueError(f"--viewport must be WxH with 200–4000 px each, got {text!r}")
    return vw, vh


def _check_args(args: argparse.Namespace) -> str | None:
    """Why the run cannot start (a message for stderr), or None."""
    try:
        parse_viewport(args.viewport)
    except ValueError as e:
        return str(e)
    if not SECONDS.contains(args.seconds):
        return f"--seconds must be in {SECONDS}, got {args.seconds}"
    if not Path(CHROMIUM).is_file():
        return f"{CHROMIUM} not found (apt-get install -y chromium)"
    return None


def sim_config(tube: str, directory: str) -> str:
    """A copy of ``configs/sim.toml`` with ``[sim] tube`` set to ``tube``; its path."""
    import tomllib

    src = Path(__file__).resolve().parents[1] / "configs" / "sim.toml"
    tomllib.loads(src.read_text())  # (it parses)
    text = re.sub(r'(?m)^tube\s*=\s*"[^"]*"', f'tube = "{tube}"', src.read_text(), count=1)
    path = Path(directory) / f"bench_rate_{tube}.toml"
    path.write_text(text)
    return str(path)


def _start_console(port: int, config: str | None = None,
                   in_process: bool = False) -> subprocess.Popen[str]:
    """``python -m console.app`` (simulated world, no recording) on ``port``; with
    ``in_process`` its loop in the console's process (``--in-process``)."""
    extra = [] if config is None else ["--config", config]
    extra += ["--in-process"] if in_process else []
    return subprocess.Popen(
        [sys.executable, "-m", "console.app", "--port", str(port), "--no-record", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def _wait_until_serving(proc: subprocess.Popen[str]) -> bool:
    """Read the console's stdout up to its ``Open http…`` line; False if it exited first."""
    assert proc.stdout is not None  # started with stdout=PIPE
    line = proc.stdout.readline()
    while line and "Open http" not in line:
        line = proc.stdout.readline()
    return bool(line)


def _stop_console(proc: subprocess.Popen[str]) -> str:
    """SIGINT (the console's clean shutdown), then its stderr (killed after 30 s)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        _out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _out, err = proc.communicate()
    return err or ""


class FrameCounter:
    """Counts the websocket frames the browser receives while ``counting``, and stamps
    (``time.perf_counter``, s) those that move a node of :data:`SCENE_NODES`."""

    def __init__(self) -> None:
        self.counting = False
        self.frames = 0
        self.undecodable = 0  # frames that did not decode (reported, not counted)
        self.first_error: str | None = None
        self.stamps: list[float] = []
        #: the state banner's state, read every STATE_EVERY_S of the window
        self.states: list[str | None] = []
        #: pauses resumed during the window, by reason ("stuck", "operator lost": the
        #: console took the page for gone, its heartbeat missed; "other")
        self.resumed: dict[str, int] = {}

    def on_frame(self, payload) -> None:
        if not self.counting or not isinstance(payload, bytes | bytearray):
            return
        self.frames += 1
        try:
            if moves_node(decode_window(bytes(payload))):
                self.stamps.append(time.perf_counter())
        except Exception as e:  # noqa: BLE001 - not counted as a scene update; reported
            self.undecodable += 1
            if self.first_error is None:
                self.first_error = f"{type(e).__name__}: {e}"

    @property
    def rate_hz(self) -> float:
        s = self.stamps
        return (len(s) - 1) / (s[-1] - s[0]) if len(s) > 1 else 0.0

    @property
    def max_gap_ms(self) -> float | None:
        gaps = [b - a for a, b in zip(self.stamps, self.stamps[1:], strict=False)]
        return 1e3 * max(gaps) if gaps else None


def _banner(page) -> str | None:
    return page.evaluate("() => document.getElementById('rrma-state')?.dataset.state ?? null")


def _press_start(page, tries: int = 6) -> None:
    """Press Start until the banner leaves IDLE (a click on a page still busy building
    itself can be lost), then give the acquisition 2 s."""
    for _ in range(tries):
        page.get_by_role("button", name="Start", exact=True).click(no_wait_after=True)
        for _ in range(20):
            page.wait_for_timeout(500)
            if _banner(page) not in (None, "IDLE", "WAITING"):
                page.wait_for_timeout(2000)
                return
    raise RuntimeError("the console did not leave IDLE after Start")


def _resume_if_paused(page) -> str | None:
    """A 5-minute run is a propelling run: when the console pauses — the simulated
    capsule stuck, or the console took this page for gone (its heartbeat missed on a
    starved machine) — take control again if needed and press Start, as an operator
    would. Returns the pause's reason when it did, else None."""
    if _banner(page) != "PAUSED":
        return None
    text = page.locator("#rrma-state").inner_text()
    take = page.get_by_role("button", name="Take control")
    if take.is_visible():
        take.click(no_wait_after=True)
        page.get_by_text("You have control.").wait_for()
    page.get_by_role("button", name="Start", exact=True).click(no_wait_after=True)
    return "operator lost" if "operator lost" in text else (
        "stuck" if "stuck" in text else "other")


def _measure_in_browser(sync_playwright, port: int, args: argparse.Namespace,
                        counter: FrameCounter) -> tuple[float, str]:
    """Open the console, pick the mode, press Start, count for ``args.seconds``.
    Returns (the window measured (s), the page's text at its end)."""
    vw, vh = parse_viewport(args.viewport)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                    args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": vw, "height": vh})
        # a software-rendered page on a loaded machine is slow to answer: wait long, and do
        # not wait for "navigations" after a click (there are none)
        page.set_default_timeout(120_000)
        page.on("websocket", lambda ws: ws.on("framereceived", counter.on_frame))
        page.goto(f"http://127.0.0.1:{port}")
        page.get_by_text("You have control.").wait_for()
        if args.mode != "RRMA":
            page.get_by_role("combobox", name="Mode").click(no_wait_after=True)
            page.get_by_role("option", name=args.mode, exact=True).click(no_wait_after=True)
        _press_start(page)
        counter.counting = True
        t0 = time.perf_counter()
        while (left := args.seconds - (time.perf_counter() - t0)) > 0:
            page.wait_for_timeout(min(STATE_EVERY_S, left) * 1000)
            counter.states.append(_banner(page))
            why = _resume_if_paused(page)
            if why is not None:
                counter.resumed[why] = counter.resumed.get(why, 0) + 1
        counter.counting = False
        window = time.perf_counter() - t0
        status = page.inner_text("body")
        browser.close()
    return window, status


def _result(args: argparse.Namespace, counter: FrameCounter, window: float, status: str,
            console_stderr: str, exit_code: int | None) -> dict:
    """The JSON record of one run."""
    m = re.search(r"loop summary (\{.*\})", console_stderr)
    state = re.search(r"State: ([A-Z]+(?: [A-Z]+)*)(?: — ([^\n]*))?", status)
    return {
        "tool": "rrma-bench console-rate",
        "mode": args.mode,
        "loop_in": "console process" if args.in_process else "loop process",
        "tube": args.tube,
        "window_s": window,
        "viewport": args.viewport,
        "ws_frames": counter.frames,
        "ws_frames_undecodable": counter.undecodable,
        "ws_first_decode_error": counter.first_error,
        "scene_updates": len(counter.stamps),
        "scene_update_hz": counter.rate_hz,
        "scene_gap_ms_max": counter.max_gap_ms,
        "final_state": state.group(1).strip() if state else None,
        "final_reason": (state.group(2) or "").strip() if state else None,
        # the banner's state every STATE_EVERY_S: the loop's numbers are for this mix
        "states_seen": {k: counter.states.count(k) for k in dict.fromkeys(counter.states)},
        "pauses_resumed": dict(counter.resumed),
        "propelling_fraction": (counter.states.count("PROPELLING") / len(counter.states)
                                if counter.states else None),
        "loop": json.loads(m.group(1)) if m else {},
        "targets": {"scene_update_hz_min": 20.0, "tick_ms_p99_max": 5.0, "missed_ticks": 0},
        "exit_code": exit_code,
    }


def _summary_line(out: dict) -> str:
    loop = out["loop"]
    nan = float("nan")
    return (f"rrma-bench console-rate — scene updates at the browser: "
            f"{out['scene_update_hz']:.1f} Hz "
            f"({out['scene_updates']} in {out['window_s']:.1f} s, max gap "
            f"{out['scene_gap_ms_max'] or 0:.0f} ms); "
            f"loop: {loop.get('ticks')} ticks, tick p50 {loop.get('tick_ms_p50', nan):.2f}"
            f" ms, p99 {loop.get('tick_ms_p99', nan):.2f} ms, missed "
            f"{loop.get('missed_ticks')}, display step p99 "
            f"{loop.get('display_step_ms_p99', nan):.2f} ms; states seen "
            f"{out.get('states_seen')}, pauses resumed {out.get('pauses_resumed')}")


def run(args: argparse.Namespace) -> int:
    problem = _check_args(args)
    if problem is not None:
        print(problem, file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright  # before the console starts

    port = _free_port()
    tmp = tempfile.mkdtemp(prefix="rrma-bench-rate-")
    proc = _start_console(port, sim_config(args.tube, tmp), args.in_process)
    counter = FrameCounter()
    try:
        if not _wait_until_serving(proc):
            assert proc.stderr is not None  # started with stderr=PIPE
            print("console did not start: " + proc.stderr.read()[-2000:], file=sys.stderr)
            return 1
        window, status = _measure_in_browser(sync_playwright, port, args, counter)
    finally:
        err = _stop_console(proc)
    out = _result(args, counter, window, status, err, proc.returncode)
    emit_report(_summary_line(out), out, args.json)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.console_rate …``: as ``rrma-bench console-rate …``."""
    try:
        args = _parse_args(argv)
    except BadArguments as e:  # already printed on one line
        return int(e.code or 2)
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
