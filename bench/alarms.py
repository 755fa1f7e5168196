"""``rrma-bench alarms``: the time from each clinical condition to its alarm on the page
(issue 26), in Debian's chromium (headless, Playwright), and that every alarm is still
shown 60 s after its condition ended, until acknowledged.

The console runs on a scripted live session: a snapshot the bench sets, fresh at every
read as a running loop's (the console's own path from a snapshot to the page is what is
measured: the controller's from a fault to the snapshot is ``rrma-bench safety``'s). For
each condition — a backward slide, motion while not propelled, the twist alarm, a force
beyond the limit, localization lost, a device fault — the bench sets it and waits in the
page for ``.rrma-alarm[data-code=…]`` (the Alarms panel) and for the banner's line; the
time is from the set to the element seen (wall clock, ms; the page polls with
``requestAnimationFrame``, so a frame's drawing is in it). Motion while not propelled is
judged from the estimates of the last 1.5–2 s (console.indicators.MotionWatch): its time
includes that window by design. Each condition ``--repeats`` times (acknowledged between).
JSON: ``conditions`` [{``code``, ``alarm_ms``, ``alarm_ms_max``, ``banner_ms``,
``banner_ms_max`` (medians and maxima over ``n``)}], ``held_s``, ``still_shown`` (every
alarm present after ``held_s`` with its condition ended), ``acknowledged_cleared``,
``window``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from pathlib import Path

import numpy as np

from core.cli.args import bounded, emit_report, output_file

HELP = "time from each clinical condition to its alarm on the page (chromium), and latching"

CHROMIUM = Path("/usr/bin/chromium")
HOLD_S = bounded(0.0, 600.0, "s")
REPEATS = bounded(1, 50, "repeats", integer=True)
#: the conditions measured, in order (console.alarms codes)
CODES = ("backward", "uncommanded", "twist", "force", "lost", "fault")


def add_arguments(p) -> None:
    p.add_argument("--hold-s", type=HOLD_S, default=60.0,
                   help=f"how long every alarm must stay after its condition ended, {HOLD_S} "
                        "(default 60)")
    p.add_argument("--repeats", type=REPEATS, default=5,
                   help=f"measurements per condition, {REPEATS} (default 5; acknowledged "
                        "between them)")
    p.add_argument("--shots", metavar="DIR", default=None,
                   help="save a screenshot of each alarm at 1024×768, 1400×900 and "
                        "1920×1080 into DIR (alarm_<code>_<width>.png; the folder must exist)")
    p.add_argument("--json", metavar="PATH|-", default=None, type=output_file(stdout=True),
                   help="write results as JSON (its folder must exist; - for stdout)")


class ScriptedSession:
    """A :class:`core.session.LiveSession` whose snapshot the bench sets; fresh at every
    read (``published_monotonic`` now), as a running loop's."""

    read_only = False
    can_reset_world = False

    def __init__(self, snapshot):
        from core.session import RecordingStatus

        self._snap = snapshot
        self._lock = threading.Lock()
        self.events: list[tuple[str, dict]] = []
        self._rec = RecordingStatus()

    def set(self, **kw) -> None:
        with self._lock:
            self._snap = dataclasses.replace(self._snap, **kw)

    @property
    def snapshot(self):
        with self._lock:
            self._snap = dataclasses.replace(self._snap, published_monotonic=time.monotonic())
            return self._snap

    @property
    def params(self):
        return self._snap.params

    def field_magnitudes(self):
        return None

    def recording(self):
        return self._rec

    def submit(self, cmd) -> None:
        self.events.append(("command", {"kind": str(cmd.kind)}))

    def emergency_stop_now(self, client: str = "local") -> None:
        self.events.append(("estop_now", {"client": client}))

    def loop_stats(self):
        return None

    def record_event(self, kind: str, details: dict) -> None:
        self.events.append((kind, details))

    def reset_world(self) -> None:
        raise NotImplementedError("a scripted session has no world")


def _base_snapshot():
    """A propelling snapshot at the paper's operating point (SI)."""
    from core import actuation
    from core.control_types import ControllerState, ForceSplit, OperatorParams, Snapshot
    from core.types import CapsuleEstimate

    p_c, h = np.array([0.01, 0.02, 0.08]), np.array([1.0, 0.0, 0.0])
    par = OperatorParams()
    pose = actuation.actuator_pose(p_c, h, par.d, par.alpha, par.beta)
    fs = actuation.force_split(pose, 2.0, 67.7, 0.93)
    est = CapsuleEstimate(1.0, p_c, np.array([0.0, 1.0, 0.0]), h, 0.93, 4e-7, 1.2e-3, True)
    return Snapshot(
        t=1.0, tick=100, state=ControllerState.PROPELLING, reason="", params=par,
        estimate=est, heading=h, actuator_target=pose.p_actuator, actuator_axis=pose.axis,
        theta_ax=2.0, actuator_actual=pose.p_actuator, motor_angle_deg=math.degrees(2.0),
        travelled_m=0.01, speed_m_s=0.0025, net_roll_turns=0.2,
        forces=ForceSplit(fs.f_p[0], fs.f_l[0], fs.f_r[0], 2.0), tick_ms=1.5, loop_hz=100.0,
        net_roll_alarm_turns=3.0, twist_alarm_action="warn", force_limit_N=0.15,
        published_monotonic=time.monotonic())


class _Clock:
    """The scripted controller's clock: t advances with the wall clock (the estimates'
    motion, the speed windows)."""

    def __init__(self):
        self.t0 = time.monotonic()

    def t(self) -> float:
        return 1.0 + time.monotonic() - self.t0


def _moving_estimates(src: ScriptedSession, clock: _Clock, stop: threading.Event,
                      speed_m_s: float) -> None:
    """Move the estimate at ``speed_m_s`` along x from now until ``stop`` (100 Hz)."""
    from core.types import CapsuleEstimate

    p0, t0 = np.array([0.01, 0.02, 0.08]), clock.t()
    while not stop.wait(0.01):
        t = clock.t()
        p = p0 + np.array([speed_m_s * (t - t0), 0.0, 0.0])
        src.set(t=t, estimate=CapsuleEstimate(t, p, np.array([0.0, 1.0, 0.0]),
                                              np.array([1.0, 0.0, 0.0]), 0.93, 4e-7,
                                              1.2e-3, True))


def _ticking(src: ScriptedSession, clock: _Clock, stop: threading.Event) -> None:
    """Advance the snapshot's controller time (and its estimate's) at 100 Hz."""
    while not stop.wait(0.01):
        t = clock.t()
        est = src._snap.estimate
        kw: dict = {"t": t}
        if est is not None:
            kw["estimate"] = dataclasses.replace(est, t=t)
        src.set(**kw)


def _conditions():
    """code → (the snapshot's fields that make it, those that end it)."""
    from core.control_types import ControllerState, ForceSplit
    from core.types import CapsuleEstimate

    nan3 = np.full(3, np.nan)
    big = ForceSplit(np.array([0.0, 0.0, -0.2]), np.zeros(3), np.zeros(3), 2.0)
    S = ControllerState
    return {
        "backward": ({"speed_m_s": -0.005}, {"speed_m_s": 0.0025}),
        "uncommanded": ({"state": S.IDLE}, {"state": S.PROPELLING}),
        "twist": ({"net_roll_turns": 3.4, "twist_alarm": "warn"},
                  {"net_roll_turns": 0.2, "twist_alarm": ""}),
        "force": ({"forces": big}, {}),
        "lost": ({"estimate": CapsuleEstimate(1.0, nan3, nan3, None, 0.93, math.nan,
                                              math.nan, False)}, {}),
        "fault": ({"state": S.FAULT, "reason": "motor: no reply on CAN within 50 ms",
                   "faults": ("motor: no reply on CAN within 50 ms",)},
                  {"state": S.PROPELLING, "reason": "", "faults": ()}),
    }


WAIT_JS = """([sel, text]) => new Promise((resolve) => {
  const t0 = performance.now();
  let a = null, b = null;
  const look = () => {
    const now = performance.now() - t0;
    if (a === null && document.querySelector(sel) !== null) a = now;
    if (b === null && (document.querySelector('#rrma-state')?.innerText || '').includes(text))
      b = now;
    if (a !== null && b !== null) resolve([a, b]); else requestAnimationFrame(look);
  };
  look();
})"""


def run(args) -> int:
    if args.shots is not None and not Path(args.shots).is_dir():
        raise ValueError(f"--shots {args.shots}: no such folder")
    if not CHROMIUM.is_file():
        print(f"rrma-bench alarms: needs {CHROMIUM} (apt-get install -y chromium)")
        return 1
    from playwright.sync_api import sync_playwright

    from console.alarms import SPECS
    from console.app import build_console
    from core.layout import grid_positions

    base = _base_snapshot()
    good_force, good_est = base.forces, base.estimate
    src = ScriptedSession(base)
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    con = build_console(server, src, sensor_positions=grid_positions())
    clock, results = _Clock(), []
    samples: dict[str, list[tuple[float, float]]] = {}
    window = {"width": 1400, "height": 900}
    stop_tick = threading.Event()
    ticker = threading.Thread(target=_ticking, args=(src, clock, stop_tick), daemon=True)
    ticker.start()
    try:
        with sync_playwright() as pw:
            b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                   args=["--no-sandbox", "--disable-gpu"])
            page = b.new_page(viewport=window)  # type: ignore[arg-type]
            page.set_default_timeout(120_000)
            page.goto(f"http://127.0.0.1:{server.get_port()}")
            page.get_by_text("You have control.").wait_for()
            page.wait_for_timeout(3000)  # the scene and panels settled
            conds = _conditions()
            for rep, code in [(r, c) for r in range(args.repeats) for c in CODES]:
                last = rep == args.repeats - 1
                on, off = conds[code]
                mover = None
                if code == "uncommanded":  # the estimates move 5 mm/s while idle
                    stop_tick.set()
                    ticker.join()
                    stop_mov = threading.Event()
                    mover = threading.Thread(target=_moving_estimates,
                                             args=(src, clock, stop_mov, 0.005), daemon=True)
                t0 = time.monotonic()
                src.set(**on)
                if mover is not None:
                    mover.start()
                t_js = time.monotonic()  # (≈ ms after the set: added to the page's times)
                a_ms, b_ms = page.evaluate(WAIT_JS, [f'.rrma-alarm[data-code="{code}"]',
                                                     SPECS[code].title])
                lead = (t_js - t0) * 1e3
                samples.setdefault(code, []).append((lead + a_ms, lead + b_ms))
                if last and args.shots is not None:
                    _shots(page, Path(args.shots), code, window)
                if mover is not None:
                    stop_mov.set()
                    mover.join()
                    stop_tick.clear()
                    ticker = threading.Thread(target=_ticking, args=(src, clock, stop_tick),
                                              daemon=True)
                    ticker.start()
                src.set(**off)
                if code == "force":
                    src.set(forces=good_force)
                if code == "lost":
                    src.set(estimate=good_est)
                if not last:  # ended and acknowledged: gone, ready to be raised again
                    page.wait_for_timeout(400)
                    con.actions.acknowledge_alarms(None)
                    if not _wait_cleared(page, (code,), 30.0):
                        raise RuntimeError(f"the {code} alarm did not clear when acknowledged")
            for code in CODES:
                a = np.array(samples[code])
                results.append({"code": code, "alarm_ms": float(np.median(a[:, 0])),
                                "alarm_ms_max": float(a[:, 0].max()),
                                "banner_ms": float(np.median(a[:, 1])),
                                "banner_ms_max": float(a[:, 1].max()), "n": len(a)})
            page.wait_for_timeout(1000)
            t_end = time.monotonic()
            while time.monotonic() - t_end < args.hold_s:
                time.sleep(0.5)
            shown = {c: page.locator(f'.rrma-alarm[data-code="{c}"]').count() == 1
                     for c in CODES}
            page.screenshot(path="/tmp/rrma-bench-alarms.png")
            con.actions.acknowledge_alarms(None)
            cleared = all(page.locator(f'.rrma-alarm[data-code="{c}"]').count() == 0
                          for c in CODES) or _wait_cleared(page, CODES)
            b.close()
    finally:
        stop_tick.set()
        con.stop()
        server.stop()
    out = {"tool": "rrma-bench alarms", "window": window, "conditions": results,
           "held_s": args.hold_s, "still_shown": shown, "acknowledged_cleared": cleared}
    lines = ["rrma-bench alarms — condition → alarm on the page (chromium, "
             f"{window['width']}×{window['height']})",
             f"condition      Alarms panel ms (median, max)   banner ms (median, max)   "
             f"n = {args.repeats}"]
    lines += [f"{r['code']:<14} {r['alarm_ms']:10.0f} {r['alarm_ms_max']:8.0f}"
              f"        {r['banner_ms']:10.0f} {r['banner_ms_max']:8.0f}" for r in results]
    lines.append(f"after {args.hold_s:g} s with every condition ended, still shown: "
                 + ", ".join(f"{c} {'yes' if v else 'NO'}" for c, v in shown.items()))
    lines.append(f"acknowledged: {'all cleared' if cleared else 'NOT cleared'}")
    emit_report("\n".join(lines), out, args.json)
    return 0 if all(shown.values()) and cleared else 1


SIZES = ({"width": 1024, "height": 768}, {"width": 1400, "height": 900},
         {"width": 1920, "height": 1080})


def _shots(page, folder: Path, code: str, window: dict) -> None:
    """The page with alarm ``code`` raised at each of SIZES (toasts closed first)."""
    page.evaluate("() => document.querySelectorAll('button.mantine-Notification-closeButton')"
                  ".forEach(b => b.click())")
    for size in SIZES:
        page.set_viewport_size(size)  # type: ignore[arg-type]
        page.wait_for_timeout(600)
        page.screenshot(path=str(folder / f"alarm_{code}_{size['width']}.png"))
    page.set_viewport_size(window)  # type: ignore[arg-type]
    page.wait_for_timeout(300)


def _wait_cleared(page, codes, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if all(page.locator(f'.rrma-alarm[data-code="{c}"]').count() == 0 for c in codes):
            return True
        time.sleep(0.1)
    return False
