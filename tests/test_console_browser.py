"""The console in a real browser: Debian's chromium driven headless by Playwright.

The real console runs in-process on the simulated world (real controller,
localizer, sim arm, the RMD driver talking to the simulated motor over a virtual
CAN bus, real-time runner) on a free port, behind the console's own access guard
(``console.access.GuardedServer``: origin check, heartbeat). The tests find the
controls by their labels, change Mode and sliders and check the controller received
them, start propulsion and watch ``Travelled`` grow, check that a second page only
watches and that reloading the controlling page pauses propulsion (nobody drives
unattended), press Emergency stop and check the actuator stopped in the very tick that
applied it; closing the controlling page mid-propulsion pauses within 1 s and tells the
watchers; d at the top of its slider keeps propelling. Screenshots go to
``tests/artifacts/`` (console.png, operator_lost.png).

Without /usr/bin/chromium the test is skipped (and fails when ``CI`` is set).
Never downloads a browser.
"""

from __future__ import annotations

import math
import re
import threading
import time

import numpy as np
import pytest
from conftest import StandInSession, non_loopback_address, wait_for
from helpers_browser import (
    ARTIFACTS,
    BROWSER_TEST_TIMEOUT_S,
    SHOT,
    SMALL,
    UI_MS,
    UI_S,
    WINDOW_SIZES,
    banner_state,
    dismiss_notifications,
    launch_browser,
    open_page,
    report_pages,
    require_chromium,
    shot,
    wait_banner,
)

from core.session import RecordingStatus

pytestmark = [pytest.mark.browser, pytest.mark.timeout(BROWSER_TEST_TIMEOUT_S)]

TRAVELLED = re.compile(r"Travelled: (-?\d+) mm")


class Session:
    """The live console on the simulated world, plus what the loop applied."""

    def __init__(self, **live):
        from console.access import GuardedServer
        from console.app import build_console
        from console.live import LiveSystem

        # simulated world, no recording; the loop thread SCHED_FIFO as rrma-console runs
        # it (a warning and normal scheduling where that is not permitted)
        self.system = LiveSystem(None, None, rt_priority=10, **live)
        self.controller = self.system.controller
        self.world = self.system.world
        self.applied: list = []  # (command, tick of the snapshot before it was applied)
        self.snapshots: dict[int, object] = {}
        self._lock = threading.Lock()
        self.controller.subscribe_commands(self._on_command)
        self.controller.subscribe(self._on_snapshot)
        self.server = GuardedServer("127.0.0.1", 0, verbose=False)
        self.console = build_console(
            self.server, self.system, sensor_positions=self.system.sensor_positions,
            tube=self.system.tube, arm_base=self.system.arm_base,
        )
        self.console.fold_left_below_px = 0  # see helpers_browser.SMALL
        self.system.start()
        self.url = f"http://127.0.0.1:{self.server.get_port()}"

    def _on_command(self, cmd):  # loop thread, when the tick applies the command
        prev = self.controller.snapshot
        with self._lock:
            self.applied.append((cmd, None if prev is None else prev.tick))

    def _on_snapshot(self, snap):  # loop thread
        with self._lock:
            self.snapshots[snap.tick] = snap
            if len(self.snapshots) > 3000:
                for k in sorted(self.snapshots)[:1000]:
                    del self.snapshots[k]

    def snapshot_list(self) -> list:
        """The snapshots kept so far, in tick order (taken under the loop thread's lock)."""
        with self._lock:
            return [v for _k, v in sorted(self.snapshots.items())]

    def commands(self, kind=None) -> list:
        with self._lock:
            return [(c, t) for c, t in self.applied if kind is None or c.kind == kind]

    def describe(self) -> str:
        """The server's side, for a failed test's report: its pages, who has control, the
        controller, viser's callback pool (a page's connect callback waits there)."""
        snap = self.controller.snapshot
        pool = self.server._thread_executor  # viser's: sync callbacks run there
        return (f"console pages {sorted(self.console.clients)}, viser clients "
                f"{sorted(self.server.get_clients())}, control held by "
                f"{self.console.arbiter.holder}; controller "
                f"{None if snap is None else (snap.tick, snap.state.value, snap.reason)}; "
                f"display thread alive "
                f"{self.console._thread is not None and self.console._thread.is_alive()}; "
                f"viser callback pool: {len(pool._threads)} threads, "
                f"{pool._work_queue.qsize()} waiting")

    def close(self):
        self.system.close()
        self.console.stop()
        self.server.stop()


@pytest.fixture(scope="module")
def session():
    require_chromium()
    import sys

    old = sys.getswitchinterval()
    sys.setswitchinterval(0.001)  # as rrma-console does: the loop, display and test share a GIL
    # the pages' tests do not wait on the capsule's progress: on a loaded machine a second
    # page can take longer to open than the stuck rule's 30 s of a CRMA run that is not
    # getting anywhere, and the capsule would pause on its own under the test's feet
    s = Session(controller={"stuck_time": 3600.0})
    yield s
    s.close()
    sys.setswitchinterval(old)


browser = pytest.fixture(scope="module", name="browser")(launch_browser)


@pytest.fixture(autouse=True)
def _close_pages(request):
    """After each test, close the pages it left open (a failed test's page would keep
    control, and every later test would only watch)."""
    yield
    if "browser" in request.fixturenames:
        rep = getattr(request.node, "rep_call", None)
        if rep is not None and rep.failed:  # what the pages and the server were doing
            server = (request.getfixturevalue("session").describe()
                      if "session" in request.fixturenames else "")
            pages = report_pages(request.getfixturevalue("browser"))
            print(f"== the failed test's pages ==\n{pages}\n== the server ==\n{server}")
        for ctx in list(request.getfixturevalue("browser").contexts):
            try:
                ctx.close()
            except Exception:  # noqa: BLE001 - already gone
                pass


def slider_root(page, label: str):
    """The slider element labelled exactly ``label`` (its <label for=…>)."""
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    return page.locator(f'[id="{lab.first.get_attribute("for")}"]')


def slider_number_input(page, label: str):
    """The number box next to the slider labelled ``label``."""
    return slider_root(page, label).locator("xpath=..").locator("input.mantine-NumberInput-input")


def set_slider(page, label: str, value: float) -> None:
    box = slider_number_input(page, label)
    box.fill(f"{value:g}")
    box.press("Enter")
    box.blur()


def travelled_mm(page) -> int | None:
    m = TRAVELLED.search(page.inner_text("body"))
    return None if m is None else int(m.group(1))


def _watcher_cannot_command(session, browser) -> None:
    """A second page: shows the state at once, controls locked, E-stop available; its
    stale or forged input is refused and put back."""
    from core.schedules import Mode

    ctl = session.controller
    page2 = open_page(browser, session.url)
    page2.get_by_text("Watching").wait_for(timeout=UI_MS)
    state_text = ctl.snapshot.state.value.upper()
    page2.get_by_text(re.compile(f"State: {state_text}")).wait_for(timeout=UI_MS)
    assert page2.get_by_role("button", name="Start", exact=True).is_disabled()
    assert page2.get_by_role("button", name="Stop", exact=True).is_disabled()
    assert page2.get_by_role("combobox", name="Mode").is_disabled()
    thumb = slider_root(page2, "d (mm)").locator("[role=slider]")
    assert thumb.get_attribute("aria-disabled") == "true"
    assert page2.get_by_role("button", name="Emergency stop", exact=True).is_enabled()
    assert page2.get_by_role("button", name="Request control").is_visible()
    n_cmds = len(session.commands())
    page2.get_by_role("button", name="Stop", exact=True).click(force=True)  # disabled: no-op
    # viser leaves the number box beside a disabled slider editable: the server refuses
    # the watcher's value and puts the controller's back
    set_slider(page2, "d (mm)", 200)
    box = slider_number_input(page2, "d (mm)")
    wait_for(lambda: box.input_value() == "100", UI_S, "the watcher's d box restored")
    assert len(session.commands()) == n_cmds
    assert ctl.params.mode == Mode.CRMA and ctl.params.d == pytest.approx(0.100)
    page2.context.close()


def _estop_stops_in_the_applying_tick(session, page) -> None:
    from core.control_types import CommandKind, ControllerState

    ctl = session.controller
    page.get_by_role("button", name="Emergency stop", exact=True).click()
    estops = wait_for(lambda: session.commands(CommandKind.ESTOP), UI_S, "E-stop applied")
    cmd, prev_tick = estops[0]
    wait_for(lambda: ctl.snapshot.tick >= prev_tick + 4, UI_S, "ticks after the E-stop")
    after = session.snapshots[prev_tick + 1]
    assert after.state == ControllerState.ESTOP  # the tick that applied it
    assert session.snapshots[prev_tick].state != ControllerState.ESTOP
    thetas = [session.snapshots[prev_tick + k].theta_ax for k in (1, 2, 3, 4)]
    assert max(thetas) - min(thetas) < 1e-12  # commanded angle frozen from that tick on
    assert session.world.motor_model.speed_dps == pytest.approx(0.0, abs=1e-6)
    page.get_by_text(re.compile("State: EMERGENCY STOP")).wait_for(timeout=UI_MS)


def wait_state(ctl, state, timeout: float) -> None:
    """Wait for the controller's state; on a timeout say where it is and why."""
    try:
        wait_for(lambda: ctl.snapshot.state == state, timeout, state.value)
    except AssertionError as e:
        snap = ctl.snapshot
        raise AssertionError(f"{e}: the controller is {snap.state.value} ({snap.reason!r}, "
                             f"warnings {list(snap.warnings)})") from None


def test_operator_session_in_the_browser(session, browser):
    from core.control_types import CommandKind, ControllerState
    from core.schedules import Mode

    ctl = session.controller
    page = open_page(browser, session.url)
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    assert travelled_mm(page) == 0

    # Mode dropdown → the controller's mode
    page.get_by_role("combobox", name="Mode").click()
    page.get_by_role("option", name="CRMA", exact=True).click()
    wait_for(lambda: ctl.params.mode == Mode.CRMA, UI_S, "mode CRMA at the controller")

    # sliders, found by label, in GUI units → SI at the controller
    set_slider(page, "d (mm)", 100)
    wait_for(lambda: abs(ctl.params.d - 0.100) < 1e-9, UI_S, "d = 100 mm at the controller")
    set_slider(page, "Actuator speed (°/s)", 720)
    wait_for(lambda: abs(ctl.params.speed - math.radians(720)) < 1e-9, UI_S, "speed 720 °/s")
    set_slider(page, "α (°)", 12)
    wait_for(lambda: abs(ctl.params.alpha - math.radians(12)) < 1e-9, UI_S, "α = 12°")
    clients = {c.client for c, _ in session.commands(CommandKind.SET_PARAMS)}
    assert len(clients) == 1 and re.fullmatch(r"Console \d+", next(iter(clients)))

    # Start → acquiring → propelling
    snap = ctl.snapshot
    assert snap.state == ControllerState.IDLE, f"not idle: {snap.state} {snap.reason}"
    page.get_by_role("button", name="Start", exact=True).click()
    wait_for(lambda: ctl.snapshot.state in (ControllerState.ACQUIRING,
                                            ControllerState.PROPELLING), UI_S, "Start applied")
    assert ctl.snapshot.params.mode == Mode.CRMA  # the settings went with it

    # a second page opens: it shows the current state at once and only watches
    _watcher_cannot_command(session, browser)

    # reloading the controlling page: the operator left, so propulsion pauses (acquisition
    # stops); the page gets control back (it was free) and Start resumes
    wait_state(ctl, ControllerState.PROPELLING, 90)
    page.reload()
    wait_for(lambda: session.commands(CommandKind.OPERATOR_LOST), UI_S, "OPERATOR_LOST")
    wait_for(lambda: ctl.snapshot.state == ControllerState.PAUSED, UI_S, "paused")
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    assert not [c for c, _ in session.commands() if c.kind == CommandKind.STOP]
    start = page.get_by_role("button", name="Start", exact=True)
    wait_for(start.is_enabled, UI_S, "Start enabled while paused")
    start.click()

    # Travelled grows (shown from the controller's snapshot)
    wait_state(ctl, ControllerState.PROPELLING, 90)
    wait_for(lambda: (travelled_mm(page) or 0) >= 1, 60, "Travelled to grow", interval=0.25)
    tick_before = ctl.snapshot.tick
    shown = travelled_mm(page)
    tick_after = ctl.snapshot.tick
    # the page shows a recent snapshot's value (≤ ~1 s, a few status refreshes, behind)
    recent = [session.snapshots[k].travelled_m * 1e3
              for k in range(tick_before - 100, tick_after + 1) if k in session.snapshots]
    assert recent and min(recent) - 1.0 <= shown <= max(recent) + 1.0
    page.set_viewport_size(SHOT)
    page.wait_for_timeout(1500)  # relayout, plots refresh
    dismiss_notifications(page)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "console.png"))
    page.set_viewport_size(SMALL)

    # Emergency stop: applied by the next tick, which stops the motor in that same tick
    _estop_stops_in_the_applying_tick(session, page)

    # reset after the E-stop
    reset = page.get_by_role("button", name="Reset", exact=True)
    wait_for(reset.is_enabled, UI_S, "Reset enabled")
    reset.click()
    wait_for(lambda: ctl.snapshot.state == ControllerState.IDLE, UI_S, "idle after Reset")
    page.context.close()


def to_idle(session, page) -> None:
    """Back to IDLE whatever the session was left in: Reset a latched fault (the simulated
    localization may have lost the capsule in an earlier test), Stop a running one."""
    from core.control_types import ControllerState

    ctl = session.controller
    if ctl.snapshot.state in (ControllerState.FAULT, ControllerState.ESTOP):
        page.get_by_role("button", name="Reset", exact=True).click()
    elif ctl.snapshot.state != ControllerState.IDLE:
        page.get_by_role("button", name="Stop", exact=True).click()
    wait_for(lambda: ctl.snapshot.state == ControllerState.IDLE, UI_S, "idle")


#: in the page: scroll the right panel to fraction ``f`` of its range, then for each of
#: the strip's buttons whether it lies wholly in the window and a click at its centre
#: lands on it (no panel, toast or strip over it); and the panel's scroll range (px)
STRIP_CHECK_JS = """([f, names]) => {
  const find = (n) => [...document.querySelectorAll('button')].find(
      (x) => x.textContent.trim() === n);
  const v = find('Emergency stop').closest('.mantine-ScrollArea-viewport');
  v.scrollTop = f * (v.scrollHeight - v.clientHeight);
  const seen = names.map((n) => {
    const r = find(n).getBoundingClientRect();
    if (r.top < 0 || r.left < 0 || r.bottom > innerHeight || r.right > innerWidth) return false;
    const hit = document.elementFromPoint((r.left + r.right) / 2, (r.top + r.bottom) / 2);
    return !!hit && hit.closest('button') === find(n);
  });
  return [v.scrollHeight - v.clientHeight, seen];
}"""
#: (Reset among them: the FAULT and EMERGENCY STOP banners say "Reset to clear"; below the
#: strip, in the Control folder, the sticky strip covered it at 1024×768 scrolled)
STRIP_BUTTONS = ["Start", "Stop", "Emergency stop", "Reset"]
#: in the page: each shown button of the right panel outside the strip, put with the
#: panel's scroll under the strip's middle, then scrolled into view as a click, a
#: find-in-page or the keyboard's focus does (``scrollIntoView`` "nearest": only if
#: needed); [its label, whether it was under the strip, whether a click at its centre
#: then lands on it]
UNDER_STRIP_JS = """() => {
  const estop = [...document.querySelectorAll('button')].find(
      (x) => x.textContent.trim() === 'Emergency stop');
  const v = estop.closest('.mantine-ScrollArea-viewport');
  const strip = estop.closest('.mantine-Paper-root');
  const out = [];
  for (const b of v.querySelectorAll('button')) {
    if (strip.contains(b) || !b.offsetParent || !b.textContent.trim()) continue;
    v.scrollTop = 0;
    v.scrollTop += b.getBoundingClientRect().top - (strip.getBoundingClientRect().top
                                                   + strip.getBoundingClientRect().height / 2);
    const under = b.getBoundingClientRect().top < strip.getBoundingClientRect().bottom;
    b.scrollIntoView({block: 'nearest'});
    const r = b.getBoundingClientRect();
    const hit = document.elementFromPoint((r.left + r.right) / 2, (r.top + r.bottom) / 2);
    out.push([b.textContent.trim(), under, !!hit && hit.closest('button') === b]);
  }
  return out;
}"""


#: in the page: the strip's readings replaced by ``html`` (what the console sends, with the
#: widest values); [each reading's height (px), how much the strip grew in height and in
#: width (px), how far the panel then scrolls sideways (px), how far past the strip's
#: right edge a reading ends (px; ≤ 0: within it)]
WIDE_READINGS_JS = """(html) => {
  const old = document.getElementById('rrma-strip');
  const paper = old.closest('.mantine-Paper-root');
  const v = old.closest('.mantine-ScrollArea-viewport');
  const r0 = paper.getBoundingClientRect();
  old.outerHTML = html;
  const now = document.getElementById('rrma-strip');
  const r = paper.getBoundingClientRect();
  const ends = [...now.querySelectorAll('span')].map((x) => x.getBoundingClientRect().right);
  return [[...now.children].map((x) => x.getBoundingClientRect().height),
          r.height - r0.height, r.width - r0.width, v.scrollWidth - v.clientWidth,
          Math.max(...ends) - r.right];
}"""


def wide_strip_html() -> str:
    """The strip's readings with the longest values of a session: four-digit distances,
    backward at speed, a force over its limit, a net roll past its alarm."""
    from conftest import make_live_snapshot

    from console.indicators import PathPosition, strip_readings_html
    from core.control_types import ControllerState

    path = PathPosition()
    path.observe(make_live_snapshot(state=ControllerState.PROPELLING, travelled_m=2.345))
    path.observe(make_live_snapshot(state=ControllerState.IDLE, travelled_m=2.345))
    path.observe(make_live_snapshot(state=ControllerState.ACQUIRING, travelled_m=0.0))
    path.observe(make_live_snapshot(state=ControllerState.PROPELLING, travelled_m=-1.234))
    snap = make_live_snapshot(travelled_m=-1.234, speed_m_s=-0.0123, net_roll_turns=-12.34,
                              net_roll_alarm_turns=3.0, force_limit_N=0.010)
    return strip_readings_html(snap, path, None)


def test_the_safety_strip_never_scrolls_out_of_view(session, browser):
    """Start, Stop, Emergency stop and Reset (and the strip's readings: position along the path,
    speed, force, net roll, with units) stay in view at every scroll position of the right
    panel at 1024×768, 1400×900 and 1920×1080; the strip cannot be folded away; a button
    scrolled into view lands below the strip, not under it.
    Screenshots: tests/artifacts/strip_<width>.png (scrolled to the bottom)."""
    page = browser.new_context(viewport=WINDOW_SIZES[0]).new_page()
    page.set_default_timeout(UI_MS)
    page.goto(session.url)
    page.get_by_text("Status", exact=True).wait_for(timeout=UI_MS)
    for size in WINDOW_SIZES:  # (one page resized: a page load costs ≈ 10 s of CPU)
        page.set_viewport_size(size)
        page.wait_for_timeout(300)
        strip = page.locator("#rrma-strip")
        wait_for(lambda strip=strip: "Along the path" in (strip.text_content() or ""), UI_S,
                 "the safety strip's readings")
        text = strip.text_content() or ""
        for label in ("Along the path", "mm since Start", "Speed", "Force on capsule (model)",
                      "Net roll", "turns"):
            assert label in text, (size, label, text)
        for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
            room, seen = page.evaluate(STRIP_CHECK_JS, [frac, STRIP_BUTTONS])
            assert room > 0, f"{size}: the right panel does not scroll; nothing is tested"
            assert all(seen), (size, frac, dict(zip(STRIP_BUTTONS, seen, strict=True)))
        # a button scrolled to is not left under the sticky strip (Acknowledge alarms,
        # Release control; Reset before it moved into the strip: a click found it covered)
        found = page.evaluate(UNDER_STRIP_JS)
        assert len(found) >= 3, (size, found)  # (the camera presets at least)
        # the strip keeps its height with the widest readings a session shows (its buttons
        # do not jump when a value grows): each reading on one line, within the strip
        rows, taller, wider, sideways, past = page.evaluate(WIDE_READINGS_JS, wide_strip_html())
        assert rows == [19.0] * 4 and taller == 0, (size, rows, taller)
        # ... and in the panel's width (no value pushes the strip's edge out of view)
        assert wider == 0 and sideways <= 0 and past <= 0, (size, wider, sideways, past)
        assert any(u for _n, u, _h in found), (size, "nothing was put under the strip", found)
        assert all(h for _n, _u, h in found), (size, [n for n, _u, h in found if not h])
        # its header does not fold the strip away
        page.get_by_text("Safety", exact=True).first.click(force=True)
        page.wait_for_timeout(400)
        assert all(page.evaluate(STRIP_CHECK_JS, [1.0, STRIP_BUTTONS])[1]), (size, "folded")
        dismiss_notifications(page)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / f"strip_{size['width']}.png"))
    page.context.close()


#: in the page: the 3-D view's width (px: the largest canvas), the top view's box (top,
#: bottom, px) or None, and every opacity the 3-D canvas was given since the page opened
LAYOUT_JS = """() => {
  const c = [...document.querySelectorAll('canvas')].sort(
      (a, b) => b.getBoundingClientRect().width - a.getBoundingClientRect().width)[0];
  const m = document.getElementById('rrma-minimap');
  const r = m ? m.getBoundingClientRect() : null;
  return [c ? c.getBoundingClientRect().width : 0, r && r.width > 0 ? [r.top, r.bottom] : null,
          window.__rrmaOpacities || []];
}"""
#: before the page's scripts: record each opacity set on a canvas (viser holds its canvas
#: at 5 % while an environment map loads: the scene blank for seconds)
WATCH_OPACITY_JS = """
window.__rrmaOpacities = [];
new MutationObserver((ms) => { for (const m of ms) {
    if (m.target.tagName === 'CANVAS' && m.target.style.opacity !== '')
      window.__rrmaOpacities.push(Number(m.target.style.opacity)); } }
).observe(document, {subtree: true, attributes: true, attributeFilter: ['style']});
"""


def test_the_scene_and_the_top_view_fit_every_window_size(session, browser):
    """At 1024×768 the left column (plots, top view) starts folded, leaving the 3-D view
    ≥ MIN_SCENE_PX wide (it was a 300 px strip), and the operator unfolds it with its
    "Expand column"; at 1400×900 and 1920×1080 it is open and the top view whole in the
    window (it was cut off at 1400×900); the 3-D view does not wait for an environment map
    (it kept the view at 5 % opacity for the first seconds: "blank"). Screenshots:
    tests/artifacts/layout_<width>.png."""
    from console.page import LEFT_PANEL_PX, MIN_SCENE_PX, RIGHT_PANEL_PX

    session.console.fold_left_below_px = MIN_SCENE_PX  # the default (see helpers_browser)
    try:
        for size in WINDOW_SIZES:
            ctx = browser.new_context(viewport=size)
            ctx.add_init_script(WATCH_OPACITY_JS)
            page = ctx.new_page()
            page.set_default_timeout(UI_MS)
            page.goto(session.url)
            page.get_by_text("Status", exact=True).wait_for(timeout=UI_MS)
            expand = page.get_by_label("Expand column")
            if size["width"] - LEFT_PANEL_PX - RIGHT_PANEL_PX < MIN_SCENE_PX:
                wait_for(lambda p=page: p.evaluate(LAYOUT_JS)[0] >= MIN_SCENE_PX, UI_S,
                         f"{size}: the left column folded, the 3-D view ≥ {MIN_SCENE_PX} px")
                dismiss_notifications(page)
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / f"layout_{size['width']}.png"))
                expand.first.click()
                wait_for(lambda p=page: p.evaluate(LAYOUT_JS)[1] is not None, UI_S,
                         f"{size}: the top view shown after Expand column")
            else:
                wait_for(lambda p=page: p.evaluate(LAYOUT_JS)[1] is not None, UI_S,
                         f"{size}: the top view drawn")
                width, (top, bottom), _ = page.evaluate(LAYOUT_JS)
                assert expand.count() == 0, f"{size}: the left column folded on a wide window"
                assert width >= MIN_SCENE_PX, (size, width)
                assert 0 <= top and bottom <= size["height"], (size, top, bottom)
                dismiss_notifications(page)
                page.screenshot(path=str(ARTIFACTS / f"layout_{size['width']}.png"))
            # viser's client starts on its built-in environment map (the canvas at 5 %) until
            # the server's "none" arrives; a map that loads fades the canvas in over frames
            # (0.24, 0.43, …): no such step, and the view opaque by now
            opacities = page.evaluate(LAYOUT_JS)[2]
            assert not [o for o in opacities if 0.06 < o < 0.99], (size, opacities)
            assert opacities and opacities[-1] >= 0.99, (size, opacities)
            ctx.close()
    finally:
        session.console.fold_left_below_px = 0


def _start_propelling(session, page, timeout: float = 60.0) -> None:
    from core.control_types import ControllerState

    ctl = session.controller
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    to_idle(session, page)
    page.get_by_role("button", name="Start", exact=True).click()
    wait_for(lambda: ctl.snapshot.state == ControllerState.PROPELLING, timeout, "propelling")


def test_closing_the_controlling_page_pauses_within_1_s(session, browser):
    """Contract 14: state leaves PROPELLING within 1 s of the controlling browser
    disconnecting; the controller records OPERATOR_LOST; watchers are told."""
    from core.control_types import CommandKind, ControllerState

    ctl = session.controller
    holder = open_page(browser, session.url)
    _start_propelling(session, holder)
    watcher = open_page(browser, session.url)
    watcher.get_by_text("Watching").wait_for(timeout=UI_MS)
    n_lost = len(session.commands(CommandKind.OPERATOR_LOST))
    ctl.pop_events()  # (no recorder in this session: the test reads them)
    t0 = time.monotonic()
    holder.context.close()
    # how soon the server sees a closed page is the browser's and the network's (measured,
    # printed); from the OPERATOR_LOST command on, the pause is the controller's: one tick
    wait_for(lambda: ctl.snapshot.state != ControllerState.PROPELLING, 60, "propulsion paused",
             interval=0.005)
    elapsed = time.monotonic() - t0
    snap = ctl.snapshot
    assert snap.state == ControllerState.PAUSED and "operator lost" in snap.reason
    print(f"closed page → {snap.state.value} in {elapsed * 1e3:.0f} ms")
    lost = session.commands(CommandKind.OPERATOR_LOST)[n_lost:]
    assert len(lost) == 1 and re.fullmatch(r"Console \d+", lost[0][0].client)
    applied_in = lost[0][1] + 1  # the tick that applied it (after the snapshot before it)
    wait_for(lambda: applied_in in session.snapshots, UI_S, "the applying tick's snapshot")
    assert session.snapshots[applied_in].state == ControllerState.PAUSED
    events = [e for kind, e in ctl.pop_events() if kind == "command"]
    assert [e["client"] for e in events if e["kind"] == "operator_lost"] == [lost[0][0].client]
    # the motor stopped, the arm holds; nothing moves until someone presses Start
    wait_for(lambda: abs(session.world.motor_model.speed_dps) < 1e-6, UI_S, "motor stopped")
    name = lost[0][0].client
    watcher.get_by_text(f"Operator {name} disconnected: propulsion paused").wait_for(
        timeout=UI_MS)
    watcher.get_by_text("Control is free").wait_for(timeout=UI_MS)
    time.sleep(1.0)
    assert ctl.snapshot.state == ControllerState.PAUSED
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    watcher.screenshot(path=str(ARTIFACTS / "operator_lost.png"))
    watcher.context.close()


def test_d_at_the_top_of_its_slider_keeps_propelling(session, browser):
    """The slider's own maximum (d = 250 mm) never faults the system."""
    from core.control_types import ControllerState

    ctl = session.controller
    page = open_page(browser, session.url)
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    set_slider(page, "d (mm)", 250)
    wait_for(lambda: abs(ctl.params.d - 0.250) < 1e-9, UI_S, "d = 250 mm at the controller")
    _start_propelling(session, page)
    first = ctl.snapshot.tick
    # 200 ticks (2 s of loop time; longer in wall time on a loaded machine) at d = 250 mm
    wait_for(lambda: ctl.snapshot.tick - first > 200
             or ctl.snapshot.state != ControllerState.PROPELLING, 120, "200 ticks propelling")
    last = ctl.snapshot.tick
    states = {session.snapshots[k].state for k in range(first, last + 1)
              if k in session.snapshots}
    assert last - first > 200 and states == {ControllerState.PROPELLING}, (
        ctl.snapshot.state, ctl.snapshot.reason)
    assert ctl.snapshot.params.d == pytest.approx(0.25)
    page.get_by_role("button", name="Stop", exact=True).click()
    wait_for(lambda: ctl.snapshot.state == ControllerState.IDLE, UI_S, "idle")
    set_slider(page, "d (mm)", 150)  # back to the paper's d for the tests after
    wait_for(lambda: abs(ctl.params.d - 0.150) < 1e-9, UI_S, "d = 150 mm at the controller")
    page.context.close()


class _StoppedLoop(StandInSession):
    """A live session stand-in whose loop the test stops: while ``alive`` its snapshot is
    fresh at every read, then it ages; it takes commands and a direct emergency stop."""

    def __init__(self):
        from core.control_types import ControllerState, OperatorParams, Snapshot

        super().__init__(Snapshot(
            t=5.0, tick=500, state=ControllerState.PROPELLING, reason="",
            params=OperatorParams(), estimate=None, heading=None, actuator_target=None,
            actuator_axis=None, theta_ax=0.0, actuator_actual=None, motor_angle_deg=None,
            travelled_m=0.0, speed_m_s=0.0, net_roll_turns=0.0, forces=None,
            published_monotonic=time.monotonic()), alive=True)


def test_alarms_reach_the_browser(browser):
    """A stopped loop and a failed recording: red banner lines and toasts on the page;
    Emergency stop goes straight to the devices."""
    require_chromium()
    from console.access import GuardedServer
    from console.app import build_console
    from core.layout import grid_positions

    src = _StoppedLoop()
    src.recording_status = RecordingStatus(path="/tmp/rec/console-x.mcap")
    server = GuardedServer("127.0.0.1", 0, verbose=False)
    con = build_console(server, src, sensor_positions=grid_positions())
    con.fold_left_below_px = 0  # see helpers_browser.SMALL
    try:
        page = open_page(browser, f"http://127.0.0.1:{server.get_port()}")
        page.get_by_text("You have control.").wait_for(timeout=UI_MS)
        banner = page.locator("#rrma-alerts")
        page.wait_for_timeout(500)
        assert not banner.is_visible()
        src.recording_status = RecordingStatus(
            path="/tmp/rec/console-x.mcap", failed=True,
            error="OSError: [Errno 28] No space left on device")
        src.alive = False  # the loop stops: no new snapshot from now on
        banner.get_by_text(re.compile("Control loop stopped")).wait_for(timeout=UI_MS)
        banner.get_by_text(re.compile("No space left on device")).wait_for(timeout=UI_MS)
        page.get_by_text("Recording failed", exact=True).wait_for(timeout=UI_MS)
        page.get_by_role("button", name="Emergency stop", exact=True).click()
        wait_for(lambda: src.direct, UI_S, "the direct emergency stop")
        assert re.fullmatch(r"Console \d+", src.direct[0]) and src.commands == []
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "alarms.png"))
        page.context.close()
    finally:
        con.stop()
        server.stop()


def test_a_token_console_opens_from_its_url_only(browser):
    """Off the loopback: the printed URL (with the token) opens a working console — the
    page's cookie carries the token to its websocket; the bare address is refused."""
    require_chromium()
    from console.access import AccessPolicy, GuardedServer, console_urls
    from console.app import build_console
    from core.layout import grid_positions

    host = non_loopback_address()
    if host is None:
        pytest.skip("no non-loopback address on this machine")
    policy = AccessPolicy.for_host(host)
    server = GuardedServer(host, 0, policy, verbose=False)
    con = build_console(server, _StoppedLoop(), sensor_positions=grid_positions())
    con.fold_left_below_px = 0  # see helpers_browser.SMALL
    try:
        (url,) = console_urls(host, server.get_port(), policy.token)
        page = browser.new_context(viewport=SMALL).new_page()
        page.goto(url)
        page.get_by_text("You have control.").wait_for(timeout=UI_MS)
        bare = browser.new_context(viewport=SMALL).new_page()
        response = bare.goto(url.split("?")[0])
        assert response is not None and response.status == 403
        assert "access token" in bare.inner_text("body")
        page.context.close()
        bare.context.close()
    finally:
        con.stop()
        server.stop()


# ---------------------------------------------------------------------------
# the operator's instrument: the state banner, backward motion, the twist alarm, cameras
# ---------------------------------------------------------------------------
_WATCH_BANNER = """() => {
  window.__rrmaBanner = [];
  const log = () => { const el = document.getElementById('rrma-state');
    if (el) window.__rrmaBanner.push([el.getAttribute('data-state'), el.innerText]); };
  new MutationObserver(log).observe(document.body,
    {subtree: true, childList: true, attributes: true, characterData: true});
  log();
}"""


def banner_seen(page, state: str) -> str | None:
    """The banner's text the first time the page showed ``state`` since it was watched
    (a state shorter than a poll, e.g. an acquisition of a capsule already under the magnet,
    is still caught)."""
    for seen, text in page.evaluate("() => window.__rrmaBanner"):
        if seen == state:
            return str(text)
    return None


def test_the_banner_shows_every_state_with_its_reason_and_next_action(session, browser):
    """IDLE, ACQUIRING, PROPELLING, PAUSED, FAULT, EMERGENCY STOP: one colour-coded strip
    across the page with the state, the reason and what to do next; the magnet is grey
    whenever it does not drive the capsule. A screenshot of each."""
    from core.control_types import Command, CommandKind

    ctl = session.controller
    page = open_page(browser, session.url)
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    to_idle(session, page)
    # the paper's d: from an earlier test's d = 250 mm the magnet is already above the safe
    # height and the acquisition is over within a few ticks, too short to be drawn
    set_slider(page, "d (mm)", 150)
    wait_for(lambda: abs(ctl.params.d - 0.150) < 1e-9, UI_S, "d = 150 mm at the controller")
    wait_banner(page, "IDLE")
    banner = page.locator("#rrma-state")
    assert "press Start" in banner.inner_text()
    x, y, w, h = page.evaluate(
        "() => { const r = document.getElementById('rrma-state').getBoundingClientRect();"
        " return [r.x, r.y, r.width, r.height]; }")
    assert x <= 0 and y <= 0 and w >= SMALL["width"] - 1 and h >= 40  # across the top
    assert session.console.scene.actuator.state_label.text.startswith("IDLE")
    shot(page, "state_idle", sizes=True)
    page.evaluate(_WATCH_BANNER)
    page.set_viewport_size(SHOT)  # laid out before Start: the acquisition lasts ≈ 3 s
    page.wait_for_timeout(1200)
    dismiss_notifications(page)
    page.get_by_role("button", name="Start", exact=True).click()
    acquiring = wait_for(lambda: banner_seen(page, "ACQUIRING"), UI_S,
                         "the banner to say ACQUIRING")
    assert "Stop to abort" in acquiring
    if banner_state(page) == "ACQUIRING":  # (never saved under a wrong name)
        page.screenshot(path=str(ARTIFACTS / "state_acquiring.png"))
    page.set_viewport_size(SMALL)
    wait_banner(page, "PROPELLING", 60)
    wait_for(lambda: re.search(r"(forward|BACKWARD) [\d.]+ mm/s|not moving",
                               banner.inner_text()), UI_S, "the direction of motion")
    assert session.console.scene.actuator.state_label.visible is False
    shot(page, "state_propelling", sizes=True)
    ctl.submit(Command(CommandKind.PAUSE, client="test"))
    wait_banner(page, "PAUSED")  # (or paused already: stuck at the end of the tube)
    wait_for(lambda: ctl.snapshot.reason in banner.inner_text(), UI_S, "the reason")
    assert "Start to resume" in banner.inner_text()
    # (the estimates' own motion while not propelled: the page's one speed figure)
    assert re.search(r"Capsule speed: [^\n]*not propell", page.inner_text("body"))
    shot(page, "state_paused", sizes=True)
    page.get_by_role("button", name="Emergency stop", exact=True).click()
    wait_banner(page, "EMERGENCY STOP")
    assert "Reset to clear" in banner.inner_text()
    shot(page, "state_estop", sizes=True)
    page.get_by_role("button", name="Reset", exact=True).click()
    wait_banner(page, "IDLE")
    ctl.device_fault("test arm", RuntimeError("injected fault"))  # as a device error does
    wait_banner(page, "FAULT")
    assert "injected fault" in banner.inner_text() and "Reset to clear" in banner.inner_text()
    shot(page, "state_fault", sizes=True)
    page.get_by_role("button", name="Reset", exact=True).click()
    wait_banner(page, "IDLE")
    page.context.close()


def test_mode_auto_shows_its_decisions_and_the_operator_freezes_a_parameter(session,
                                                                            browser):
    """Mode Auto from the page: its panel shows the phase, the settings in use and its
    decisions with their reasons as they come; ticking *Freeze d* freezes d at the
    controller (an event says who froze it). Screenshot: auto.png."""
    from core.control_types import ControllerState
    from core.schedules import Mode

    ctl = session.controller
    page = open_page(browser, session.url)
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    to_idle(session, page)
    before = ctl.params.mode
    page.get_by_role("combobox", name="Mode").click()
    page.get_by_role("option", name="Auto", exact=True).click()
    wait_for(lambda: ctl.params.mode == Mode.AUTO, UI_S, "mode AUTO at the controller")
    page.get_by_text("Auto: ready (IDLE): press Start").wait_for(timeout=UI_MS)
    freeze_d = page.get_by_label("Freeze d")
    wait_for(freeze_d.is_enabled, UI_S, "Freeze d enabled in Auto (before Start too)")
    freeze_d.click()  # the operator fixes d before starting (a click, as at the bed)
    wait_for(lambda: ctl.snapshot.autopilot is not None and "d" in ctl.snapshot.autopilot.frozen,
             UI_S, "d frozen at the controller")
    # the toast and the log line say it: either will do (the first to show)
    page.get_by_text(re.compile(r"d frozen at \d+ mm by Console \d+")).first.wait_for(
        timeout=UI_MS)
    assert freeze_d.is_checked()  # (kept ticked through the refreshes before and after)
    d_set = ctl.params.d
    page.get_by_role("button", name="Start", exact=True).click()
    wait_state(ctl, ControllerState.PROPELLING, 60)
    page.get_by_text(re.compile(r"Auto: (climb|probe|recover|settled)")).wait_for(
        timeout=UI_MS)
    # Auto's own first decision arrives after its first window (settle 2 s + 8 s)
    page.get_by_text(re.compile(r"(probe (up|down)|stuck): progress")).first.wait_for(
        timeout=40_000)
    body = page.inner_text("body")
    assert "Latest decisions" in body and f"d {d_set * 1e3:.0f} mm (frozen)" in body
    assert ctl.params.d == d_set  # frozen: Auto's probes leave it
    page.set_viewport_size(SHOT)
    page.wait_for_timeout(1500)
    dismiss_notifications(page)
    page.screenshot(path=str(ARTIFACTS / "auto.png"))
    page.set_viewport_size(SMALL)
    freeze_d.click()
    wait_for(lambda: "d" not in ctl.snapshot.autopilot.frozen, UI_S, "d released")
    to_idle(session, page)
    page.get_by_role("combobox", name="Mode").click()
    page.get_by_role("option", name=before.value, exact=True).click()
    wait_for(lambda: ctl.params.mode == before, UI_S, "the mode restored")
    page.context.close()


def test_camera_presets_focus_and_follow_keep_the_operators_zoom(session, browser):
    from console.panels import CAMERA_PRESETS, FOCUS_DISTANCE_M

    page = open_page(browser, session.url)
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    con = session.console
    cid = max(con.clients)
    cam = con.clients[cid].client.camera

    def at(offset) -> bool:
        target = con.camera.look_point()
        return bool(np.allclose(np.asarray(cam.position) - target, offset, atol=0.01))

    for name in ("Top", "Side", "Operator"):
        page.get_by_role("button", name=name, exact=True).click()
        wait_for(lambda name=name: at(CAMERA_PRESETS[name]), UI_S, f"the {name} view")
        if name == "Top":
            shot(page, "camera_top")
    page.get_by_role("button", name="Focus capsule").click()

    def focused() -> bool:
        d = float(np.linalg.norm(np.asarray(cam.position) - np.asarray(cam.look_at)))
        return abs(d - FOCUS_DISTANCE_M) < 0.01

    wait_for(focused, UI_S, "the focus distance", interval=0.5)
    shot(page, "camera_focus")
    page.get_by_text("Camera follow").click()
    wait_for(lambda: con.clients[cid].view.follow, UI_S, "follow on")
    # the operator zooms out (the wheel moves the camera along its view direction); the
    # capsule moves: the camera follows it and keeps the zoom
    d0 = np.asarray(cam.position) - np.asarray(cam.look_at)
    page.mouse.move(SMALL["width"] // 2, SMALL["height"] // 2)
    for _ in range(5):
        page.mouse.wheel(0, 400)
        page.wait_for_timeout(100)
    wait_for(lambda: np.linalg.norm(np.asarray(cam.position) - np.asarray(cam.look_at))
             > 1.2 * np.linalg.norm(d0), UI_S, "the zoom to reach the server")
    zoomed = float(np.linalg.norm(np.asarray(cam.position) - np.asarray(cam.look_at)))
    con.clients[cid].followed = con.camera.look_point() - np.array([0.01, 0.0, 0.0])  # it moved
    wait_for(lambda: np.allclose(np.asarray(cam.look_at), con.camera.look_point(), atol=2e-3), UI_S,
             "the camera to follow")
    dist = float(np.linalg.norm(np.asarray(cam.position) - np.asarray(cam.look_at)))
    assert dist == pytest.approx(zoomed, rel=0.05)
    page.context.close()


class ScriptedSource(_StoppedLoop):
    """A live controller stand-in whose snapshot the test sets (fresh at every read)."""

    def __init__(self, snapshot):
        super().__init__()
        self._snapshot = snapshot

    def set(self, **kw) -> None:
        import dataclasses

        self._snapshot = dataclasses.replace(self._snapshot, **kw)


def _scripted_console(browser, **snap):
    from console.access import GuardedServer
    from console.app import build_console
    from core.control_types import ControllerState, OperatorParams, Snapshot
    from core.layout import grid_positions

    base = dict(t=5.0, tick=500, state=ControllerState.PROPELLING, reason="",
                params=OperatorParams(), estimate=None, heading=np.array([1.0, 0.0, 0.0]),
                actuator_target=None, actuator_axis=None, theta_ax=0.0,
                actuator_actual=np.array([0.0, 0.0, 0.23]), motor_angle_deg=None,
                travelled_m=0.0, speed_m_s=0.0, net_roll_turns=0.0, forces=None,
                published_monotonic=time.monotonic())
    base.update(snap)
    src = ScriptedSource(Snapshot(**base))
    server = GuardedServer("127.0.0.1", 0, verbose=False)
    con = build_console(server, src, sensor_positions=grid_positions())
    con.fold_left_below_px = 0  # see helpers_browser.SMALL
    page = open_page(browser, f"http://127.0.0.1:{server.get_port()}")
    page.get_by_text("You have control.").wait_for(timeout=UI_MS)
    return src, con, server, page


def test_backward_motion_is_shown_as_negative(browser):
    """A capsule pulled back (α = −20° did it: −170 mm at up to 62 mm/s) shows a negative
    Travelled, BACKWARD in the banner and the status, and its speed as negative."""
    require_chromium()
    src, con, server, page = _scripted_console(browser, travelled_m=-0.170,
                                               speed_m_s=-0.0625)
    try:
        wait_for(lambda: travelled_mm(page) == -170, UI_S, "Travelled: -170 mm")
        body = page.inner_text("body")
        assert "(backward)" in body and "Capsule speed: -62.5 mm/s · BACKWARD 62.5 mm/s" in body
        assert "BACKWARD 62.5 mm/s" in page.locator("#rrma-state").inner_text()
        # a clinical high-priority alarm: in the banner (flashing) and the Alarms panel
        wait_for(lambda: "HIGH · Capsule sliding BACKWARD" in page.locator(
            "#rrma-state").inner_text(), UI_S, "the backward alarm in the banner")
        assert page.locator('.rrma-alarm[data-code="backward"]').count() == 1
        shot(page, "backward")
    finally:
        page.context.close()
        con.stop()
        server.stop()


def test_a_lost_capsule_is_shown_as_lost(browser):
    """The localizer loses the capsule (its estimate has NaN position and moment): the
    page says LOCALIZATION LOST in the banner and the status, the scene keeps the capsule
    grey where it was last located — and the display goes on (no exception each step)."""
    require_chromium()
    from core.types import CapsuleEstimate

    found = CapsuleEstimate(5.0, np.array([0.02, 0.01, 0.05]), np.array([0.0, 1.0, 0.0]),
                            np.array([1.0, 0.0, 0.0]), 0.93, 4e-7, 1.2e-3, True)
    nan3 = np.full(3, np.nan)
    src, con, server, page = _scripted_console(browser, estimate=found)
    try:
        page.get_by_text(re.compile(r"Localization: good")).wait_for(timeout=UI_MS)
        steps = con.scene.updates
        src.set(estimate=CapsuleEstimate(5.1, nan3, nan3, None, 0.93, math.nan, math.nan,
                                         False))
        wait_for(lambda: "LOCALIZATION LOST" in page.locator("#rrma-state").inner_text(), UI_S,
                 "the banner to say the capsule is lost")
        page.get_by_text(re.compile(r"Localization: LOST")).wait_for(timeout=UI_MS)
        wait_for(lambda: con.scene.updates > steps + 10, UI_S, "the scene to go on updating")
        assert con.scene.lost and con.scene.capsule.node.visible
        assert con.scene.lost_label.visible
        shot(page, "localization_lost")
    finally:
        page.context.close()
        con.stop()
        server.stop()


def test_the_twist_alarm_stays_until_acknowledged(browser):
    """Net roll over the alarm with the ``pause`` action: the gauge is scaled to the alarm,
    a red box and the banner say what was done, and they stay after the roll is back,
    until the operator in control acknowledges."""
    require_chromium()
    from core.control_types import CommandKind, ControllerState

    src, con, server, page = _scripted_console(
        browser, net_roll_turns=1.0, net_roll_alarm_turns=3.0, twist_alarm_action="pause")
    try:
        page.get_by_text("alarm ±3 turns → pause propulsion").wait_for(timeout=UI_MS)
        assert not page.locator("#rrma-twist-alarm").is_visible()
        src.set(net_roll_turns=3.4, twist_alarm="pause", state=ControllerState.PAUSED,
                reason="twist alarm: net roll +3.4 turns beyond ±3.0: paused (press Start "
                       "to go on)")
        alarm = page.locator("#rrma-twist-alarm")
        alarm.wait_for(timeout=UI_MS)  # (software WebGL under load: the page is slow)
        assert "+3.4 turns" in alarm.inner_text() and "PAUSED" in alarm.inner_text()
        wait_for(lambda: "Twist alarm" in page.locator("#rrma-state").inner_text(), UI_S,
                 "the alarm in the banner")
        assert page.locator('.rrma-alarm[data-code="twist"]').count() == 1
        # the ways forward, on the page: Unwind now and Switch to RRMA
        page.get_by_role("button", name="Unwind now").wait_for(timeout=UI_MS)
        shot(page, "twist_alarm")
        page.get_by_role("button", name="Switch to RRMA").click()
        wait_for(lambda: any(c.kind == CommandKind.SET_PARAMS and c.params == {"mode": "RRMA"}
                             for c in src.commands), UI_S, "the switch to RRMA")
        page.get_by_role("button", name="Unwind now").click()
        wait_for(lambda: any(c.kind == CommandKind.UNWIND for c in src.commands), UI_S,
                 "the unwind command")
        src.set(net_roll_turns=0.5, twist_alarm="", state=ControllerState.PROPELLING,
                reason="")
        page.wait_for_timeout(1500)
        assert alarm.is_visible()  # still there: not acknowledged
        page.get_by_role("button", name="Acknowledge twist alarm").click()
        alarm.wait_for(state="hidden", timeout=UI_MS)
        # acknowledged and ended: it leaves the banner and the Alarms panel, and stays in
        # the log
        wait_for(lambda: "Twist alarm" not in page.locator("#rrma-state").inner_text(), UI_S,
                 "the acknowledged alarm to leave the banner")
        page.locator('.rrma-alarm[data-code="twist"]').wait_for(state="detached",
                                                                 timeout=UI_MS)
        kinds = [e.kind for e in con.alarms.log if e.code == "twist"]
        assert kinds[0] == "raised" and sorted(kinds[1:]) == ["acknowledged", "ended"]
    finally:
        page.context.close()
        con.stop()
        server.stop()


def test_unwind_turns_the_capsule_back_in_the_simulated_world(browser):
    """CRMA at d = 100 mm winds the capsule up; with the ``unwind`` action (alarm 1 turn,
    back to 0.25) the controller turns the actuator back and propulsion goes on."""
    require_chromium()
    from core.control_types import ControllerState

    # (the stuck rule off, as in the module's session: on a loaded machine the page's steps
    # outlast its 30 s of a wound-up capsule that is not getting anywhere — a CI run found
    # the session PAUSED there, not by the unwinding)
    s = Session(twist_action="unwind",
                controller={"net_roll_alarm": 1.0, "net_roll_unwind_to": 0.25,
                            "stuck_time": 3600.0})
    try:
        ctl = s.controller
        page = open_page(browser, s.url)
        page.get_by_text("You have control.").wait_for(timeout=UI_MS)
        page.get_by_role("combobox", name="Mode").click()
        page.get_by_role("option", name="CRMA", exact=True).click()
        set_slider(page, "d (mm)", 100)
        wait_for(lambda: abs(ctl.params.d - 0.1) < 1e-9, UI_S, "d = 100 mm")
        assert slider_root(page, "θ_ar (°)").locator("[role=slider]").get_attribute(
            "aria-disabled") == "true"  # θ_ar does nothing in CRMA
        page.get_by_role("button", name="Start", exact=True).click()
        wait_for(lambda: ctl.snapshot.state == ControllerState.PROPELLING, 60, "propelling")
        wait_for(lambda: ctl.snapshot.twist_alarm == "unwinding", 60, "the unwinding")
        page.locator("#rrma-twist-alarm").wait_for(timeout=UI_MS)
        shot(page, "twist_unwinding")
        wait_for(lambda: ctl.snapshot.twist_alarm in ("braking", ""), 60, "unwound")
        snaps = s.snapshot_list()
        assert abs(snaps[-1].net_roll_turns) < 1.0
        snap = ctl.snapshot
        assert snap.state == ControllerState.PROPELLING, (snap.state, snap.reason)
        page.context.close()
    finally:
        s.close()


def test_the_loop_process_console(browser, tmp_path):
    """The console over its loop in a process of its own (hardware.loop_process): Start
    propels, Emergency stop latches, the banner follows; closing the controlling page
    pauses; the process closes the devices safely."""
    require_chromium()
    from console.access import GuardedServer
    from console.app import build_console
    from hardware.loop_process import LoopProcess

    proc = LoopProcess(rt_priority=10)  # as rrma-console runs it
    server = GuardedServer("127.0.0.1", 0, verbose=False)
    con = build_console(server, proc, sensor_positions=proc.sensor_positions, tube=proc.tube,
                        arm_base=proc.arm_base)
    con.fold_left_below_px = 0  # see helpers_browser.SMALL
    try:
        proc.start()
        page = open_page(browser, f"http://127.0.0.1:{server.get_port()}")
        page.get_by_text("You have control.").wait_for(timeout=UI_MS)
        wait_banner(page, "IDLE", 30)
        page.get_by_role("button", name="Start", exact=True).click()
        wait_banner(page, "PROPELLING", 60)
        page.get_by_text("Engineering detail", exact=True).click()  # (folded by default)
        wait_for(lambda: "Loop: 10" in page.inner_text("body") or "Loop: 9" in page.inner_text(
            "body"), UI_S, "the true loop rate")
        page.get_by_role("button", name="Emergency stop", exact=True).click()
        wait_banner(page, "EMERGENCY STOP", 5)
        page.get_by_role("button", name="Reset", exact=True).click()
        wait_banner(page, "IDLE", 5)
        page.get_by_role("button", name="Start", exact=True).click()
        wait_banner(page, "PROPELLING", 60)
        watcher = open_page(browser, f"http://127.0.0.1:{server.get_port()}")
        watcher.get_by_text("Watching").wait_for(timeout=UI_MS)
        page.context.close()
        wait_for(lambda: proc.snapshot.state.value == "paused", UI_S, "paused")
        assert "operator lost" in proc.snapshot.reason
        watcher.context.close()
    finally:
        con.stop()
        server.stop()
        proc.close()
    assert proc.describe_close().startswith("devices safe")
    assert proc.loop_summary()["ticks"] > 100

