"""Shared by the browser test modules (tests/test_console_browser*.py): Debian's chromium
(never a downloaded browser), the window sizes, opening a page, screenshots, the state
banner."""

from __future__ import annotations

import os
import time
import weakref
from pathlib import Path

import pytest
from conftest import wait_for

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
#: how long a test waits for the page or the loop to show what it expects (s, and ms for
#: Playwright): the page applies viser's messages once per drawn frame and software
#: WebGL draws a frame on the CPU, so on a loaded 2-core machine a page can lag seconds
#: behind. A passing wait returns as soon as the thing is seen; only a failure waits this
#: long. (60 s was too short once: a fresh-clone CI's second page needed over 60 s to find
#: a slider's number box, load average ≈ 8 on 2 cores.)
UI_S = 120.0
UI_MS = int(UI_S * 1000)
#: a browser test's own time limit (s; pytest-timeout's 300 s for the rest): it waits on
#: events only, but every Playwright step is a round trip through the page's main thread,
#: and software WebGL draws the 3-D view there (≈ 80 ms a frame on an idle 2-core machine,
#: whatever the canvas size; ≈ 150 ms when the following was measured, before the sensor
#: colours went to 5 Hz). In a CI-like run (-n 2, load average 8) single locator lookups
#: took 10-19 s and the operator session test 268 s of 300; the CI runs that failed with
#: it "hanging" in a click were that test reaching 300 s
BROWSER_TEST_TIMEOUT_S = 900
#: interactions run in a small window (software WebGL renders every frame on the CPU);
#: the screenshot is taken at SHOT size. The tests' consoles keep the left column open at
#: this width (``Console.fold_left_below_px = 0``): folded, the 3-D view would be twice as
#: wide and cost twice the CPU, and the screenshots at 1400 px would show it folded;
#: tests/test_console_browser.py's layout test checks the fold itself
SMALL = {"width": 1000, "height": 760}
SHOT = {"width": 1400, "height": 900}
def require_chromium() -> None:
    if not CHROMIUM.is_file():
        msg = f"{CHROMIUM} not found (install Debian's chromium: apt-get install -y chromium)"
        if os.environ.get("CI"):
            pytest.fail(msg + " — required when CI is set")
        pytest.skip(msg)
    pytest.importorskip("playwright.sync_api")



def launch_browser():
    """One headless chromium (Playwright, /usr/bin/chromium), yielded; each browser module
    makes it its module fixture: ``browser = pytest.fixture(scope="module")(launch_browser)``."""
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


#: what each page opened by :func:`open_page` went through (its script errors, console
#: errors and warnings, its websockets opening and closing, a crash), newest last, each
#: with the s since that page was opened: :func:`report_pages` prints them when a test fails
PAGE_EVENTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _watch_page(page) -> None:
    t0 = time.monotonic()
    events: list[str] = []
    PAGE_EVENTS[page] = events

    def note(text: str) -> None:
        events.append(f"{time.monotonic() - t0:7.1f} s {text}")
        del events[:-60]

    page.on("pageerror", lambda e: note(f"script error: {e}"))
    page.on("console", lambda m: m.type in ("error", "warning")
            and "GL Driver Message" not in m.text and note(f"console {m.type}: {m.text[:300]}"))
    page.on("crash", lambda _p: note("the page crashed"))

    def websocket(ws) -> None:
        note(f"websocket open {ws.url}")
        ws.on("close", lambda _w: note(f"websocket closed {ws.url}"))
        ws.on("socketerror", lambda err: note(f"websocket error {err}"))

    page.on("websocket", websocket)


def report_pages(browser) -> str:
    """Every open page of ``browser`` as the failed test left it: its events
    (:data:`PAGE_EVENTS`), the start of its text, a screenshot in tests/artifacts/
    (failed_<n>.png). For a failure's report: what the page showed, not only what was not
    found."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    out = []
    pages = [pg for ctx in browser.contexts for pg in ctx.pages]
    for n, page in enumerate(pages):
        out.append(f"-- page {n}: {page.url}")
        out.extend(PAGE_EVENTS.get(page, ["(not opened by open_page: no events)"]))
        try:
            text = page.inner_text("body", timeout=30_000)
            out.append("text: " + " | ".join(t.strip() for t in text.splitlines()
                                            if t.strip())[:1500])
        except Exception as e:  # noqa: BLE001 - a report of a page that may be gone
            out.append(f"text: not read ({type(e).__name__}: {str(e)[:200]})")
        try:
            path = ARTIFACTS / f"failed_{n}.png"
            page.screenshot(path=str(path), timeout=60_000)
            out.append(f"screenshot: {path}")
        except Exception as e:  # noqa: BLE001
            out.append(f"screenshot: not taken ({type(e).__name__}: {str(e)[:200]})")
    return "\n".join(out) if out else "(no pages open)"


def open_page(browser, url):
    page = browser.new_context(viewport=SMALL).new_page()
    page.set_default_timeout(UI_MS)  # every click and fill: see UI_S
    _watch_page(page)
    page.goto(url)
    page.get_by_text("Status", exact=True).wait_for(timeout=UI_MS)
    return page


def dismiss_notifications(page) -> None:
    """Close the toasts (e.g. the browser's software-WebGL notice) before a screenshot."""
    from playwright.sync_api import Error

    close = page.locator("button.mantine-Notification-closeButton")
    for _ in range(10):
        if close.count() == 0:
            return
        try:  # (a click in the page: no waiting for the toast to be "stable")
            page.evaluate("() => document.querySelectorAll("
                          "'button.mantine-Notification-closeButton').forEach(b => b.click())")
        except Error:
            pass
        page.wait_for_timeout(400)


#: the window sizes the console is used at (issue 26): a bedside laptop to a wall screen
WINDOW_SIZES = ({"width": 1024, "height": 768}, {"width": 1400, "height": 900},
                {"width": 1920, "height": 1080})


def shot(page, name: str, sizes: bool = False) -> None:
    """A full-size screenshot for review: tests/artifacts/<name>.png (1400×900); with
    ``sizes`` also <name>_1024.png and <name>_1920.png (issue 26: every state at the three
    window sizes)."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    dismissed = False
    for size, suffix in ((SHOT, ""), *(((WINDOW_SIZES[0], "_1024"), (WINDOW_SIZES[2], "_1920"))
                                       if sizes else ())):
        page.set_viewport_size(size)
        page.wait_for_timeout(1200 if not dismissed else 700)  # relayout, a status refresh
        if not dismissed:
            dismiss_notifications(page)
            dismissed = True
        page.screenshot(path=str(ARTIFACTS / f"{name}{suffix}.png"))
    page.set_viewport_size(SMALL)


def banner_state(page) -> str | None:
    return page.locator("#rrma-state").get_attribute("data-state")


def wait_banner(page, state: str, timeout: float = 20.0, controller=None) -> None:
    try:
        wait_for(lambda: banner_state(page) == state, timeout, f"the banner to say {state}",
                 interval=0.1)
    except AssertionError as e:
        seen = f"banner: {banner_state(page)!r}, {page.locator('#rrma-state').inner_text()!r}"
        if controller is not None:
            snap = controller.snapshot
            seen += f"; controller: {snap.state} {snap.reason!r}, warnings {snap.warnings}"
        raise AssertionError(f"{e} ({seen})") from None


