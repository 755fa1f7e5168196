"""What the operator must not miss: the state banner, the loop's health and motion
that nobody commanded. Display logic only (no viser types outside :class:`StateBanner`).

* :func:`state_banner_html` — one full-width, colour-coded strip per controller state
  (IDLE grey, ACQUIRING blue, PROPELLING green, PAUSED amber, FAULT red, EMERGENCY STOP
  dark red) with the reason and the next action ("Reset to clear").
* :class:`LoopHealth` — the true tick rate (ticks counted over the snapshots' publish
  times, not a smoothed 1/Δt), missed ticks and tick p99 from the runner's statistics,
  and the reasons the loop counts as degraded (thresholds below).
* :class:`MotionWatch` — the capsule's displacement since Start and its speed from the
  estimate track, so motion while not propelling (dragged during an acquisition,
  pulled back) is shown, signed along the heading.

Units: SI in, mm / mm/s / ms / Hz in the texts.
"""

from __future__ import annotations

import html
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from core.control_types import ControllerState, Snapshot
from core.types import SimTruth

S = ControllerState

#: state → (background, title, next action). Colours chosen for white text (WCAG ≥ 4.5:1).
STATE_LOOK: dict[ControllerState, tuple[str, str, str]] = {
    S.IDLE: ("#4d5656", "IDLE", "Set Mode and parameters, then press Start."),
    S.ACQUIRING: ("#1f618d", "ACQUIRING",
                  "Locating the capsule, bringing the magnet to the operating pose · "
                  "Stop to abort."),
    S.PROPELLING: ("#1d7a46", "PROPELLING", "Stop to halt · Emergency stop if in doubt."),
    S.PAUSED: ("#9a5b00", "PAUSED", "Start to resume · Stop to end."),
    S.FAULT: ("#b03a2e", "FAULT", "Motor and arm stopped. Remove the cause, then Reset to "
                                  "clear."),
    S.ESTOP: ("#6e1a12", "EMERGENCY STOP", "Motor and arm stopped (latched). Reset to clear."),
}
WAITING_LOOK = ("#4d5656", "WAITING", "Waiting for the controller's first snapshot.")
STOPPED_LOOK = ("#6e1a12", "CONTROL LOOP STOPPED",
                "No new state from the controller. Emergency stop goes to the devices "
                "directly.")
#: the banner's lines (px): the reason, the next action and ALARM_LINES alarm lines, one
#: line each (cut with "…" when narrow). Its height never changes — the page's panels
#: start below it, and a strip that grew or shrank with each alarm would move the buttons
#: under the operator's pointer (a click meant for Start landing on another control)
TEXT_LINE_PX = 19
EXTRA_LINE_PX = 18
ALARM_LINES = 2
BANNER_PX = 12 + 2 * TEXT_LINE_PX + ALARM_LINES * EXTRA_LINE_PX


def alarm_lines(extra: tuple[str, ...], n: int = ALARM_LINES) -> list[str]:
    """The banner's ``n`` alarm lines ("" where none): the first n − 1 alarms, then the
    next one, or with more "(+k more, see Alarms)" and the rest after it."""
    out = list(extra[:n])
    if len(extra) > n:
        out[-1] = f"(+{len(extra) - n + 1} more, see Alarms) " + " · ".join(extra[n - 1:])
    return out + [""] * (n - len(out))

#: loop health thresholds: degraded when the true rate is below this fraction of the
#: nominal rate, when a tick was missed in the last ``RECENT_S``, or the tick p99 exceeds
#: ``TICK_P99_MAX_MS`` (the loop's budget: half the 10 ms period, docs/console.md)
RATE_MIN_FRACTION = 0.95
TICK_P99_MAX_MS = 5.0
RECENT_S = 10.0
RATE_WINDOW_S = 2.0
#: mm/s: capsule speed from the estimate above which motion while not propelling is shown
#: as a warning (the estimate's noise is ≈ 1 mm, so 2 mm/s over 2 s is real motion)
UNCOMMANDED_SPEED_MM_S = 2.0
#: s: the estimate track's speed is shown only while its latest located estimate is at
#: most this old (a capsule that is not located has no speed to show)
MOTION_FRESH_S = 0.5


def state_look(snap: Snapshot | None, loop_stopped: bool = False) -> tuple[str, str, str]:
    """(background colour, title, next action) for the banner."""
    if loop_stopped:
        return STOPPED_LOOK
    if snap is None:
        return WAITING_LOOK
    return STATE_LOOK[ControllerState(snap.state)]


#: the replay banner's colour (violet: never one of the live states' colours)
REPLAY_BG = "#5f3dc4"


def state_banner_html(snap: Snapshot | None, *, detail: str = "",
                      loop_stopped: bool = False, extra: tuple[str, ...] = (),
                      action: str | None = None, urgent: int = 0, replay: bool = False) -> str:
    """The banner: a strip fixed across the top of the page (id ``rrma-state``, with
    ``data-state`` = the title), the state in large letters, then the reason, ``detail``
    (e.g. the direction of motion), the next action and ``extra`` lines (alarms)."""
    bg, title, next_action = state_look(snap, loop_stopped)
    action = next_action if action is None else action
    reason = "" if snap is None or loop_stopped else snap.reason
    recorded = ""
    if replay:  # a recording played back: REPLAY first, the recorded state after it
        recorded = f"recorded state: {title}"
        bg, title = REPLAY_BG, "REPLAY"
    parts = [p for p in (recorded, reason, detail) if p]
    sub = " · ".join(parts)
    # one line each, cut with "…" when the window is narrow (the full text is in the status
    # panel and the line's tooltip): the strip's height is then exactly known
    one = "white-space:nowrap;overflow:hidden;text-overflow:ellipsis;"
    # the first ``urgent`` lines (unacknowledged high-priority clinical alarms) flash red
    flash = ("background:#c92a2a;animation:rrma-flash 1s steps(1) infinite;padding:0 6px;"
             "border-radius:3px;")
    extra_html = "".join(
        f'<div title="{html.escape(e)}" style="{one}font-size:13px;font-weight:700;'
        f'line-height:{EXTRA_LINE_PX}px;{flash if i < urgent and e else ""}">'
        f'{"⚠ " if e else ""}{html.escape(e)}&nbsp;</div>'
        for i, e in enumerate(alarm_lines(extra)))
    height = BANNER_PX
    stripes = ("background-image:repeating-linear-gradient(45deg,transparent 0 14px,"
               "rgba(255,255,255,0.10) 14px 28px);" if title in ("EMERGENCY STOP", "FAULT",
                                                                  "CONTROL LOOP STOPPED")
               else "")
    return (
        f'<div id="rrma-state" data-state="{html.escape(title)}" role="status" '
        f'style="position:fixed;top:0;left:0;right:0;z-index:400;height:{height}px;'
        f"box-sizing:border-box;padding:6px 16px;background:{bg};{stripes}color:#fff;"
        'display:flex;align-items:center;gap:18px;font-family:system-ui,sans-serif;'
        'box-shadow:0 2px 6px rgba(0,0,0,0.35);overflow:hidden;">'
        f'<div style="font-size:26px;font-weight:800;letter-spacing:1px;white-space:nowrap;">'
        f"{html.escape(title)}</div>"
        f'<div style="font-size:14px;line-height:{TEXT_LINE_PX}px;min-width:0;flex:1;">'
        f'<div title="{html.escape(sub)}" style="{one}font-weight:600;">{html.escape(sub)}'
        f'</div><div style="{one}">Next: {html.escape(action)}</div>{extra_html}</div></div>'
        # the docked panels start below the strip
        f"<style>#root > div {{ padding-top:{height}px; box-sizing:border-box; }}"
        f"{SAFETY_STRIP_CSS}"
        "@keyframes rrma-flash{0%{filter:none;}50%{filter:brightness(1.5);}}"
        # viser leaves the number box beside a disabled slider editable: make it look and
        # act disabled (the server refuses a watcher's value anyway)
        "div:has(> .mantine-Slider-root[data-disabled]) input.mantine-NumberInput-input"
        "{pointer-events:none;background:#f1f3f5;color:#868e96;}"
        # toasts at the bottom of the scene, not over the capsule and the magnet
        ".mantine-Notifications-root{top:auto !important;bottom:12px !important;}</style>"
    )


class StateBanner:
    """The state strip across the top of every page (one shared GUI element)."""

    def __init__(self, gui, order: float = 0.0):
        self._content = ""
        self.gui_html = gui.add_html(state_banner_html(None), order=order)

    def update(self, snap: Snapshot | None, *, detail: str = "", loop_stopped: bool = False,
               extra: tuple[str, ...] = (), action: str | None = None, urgent: int = 0,
               replay: bool = False) -> str:
        text = state_banner_html(snap, detail=detail, loop_stopped=loop_stopped, extra=extra,
                                 action=action, urgent=urgent, replay=replay)
        if text != self._content:
            self._content = text
            self.gui_html.content = text
        return text


# ---------------------------------------------------------------------------
# loop health
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopReport:
    """The loop as it is: true rate (Hz), missed ticks (total, in the last RECENT_S),
    tick p99 (ms, recent ticks) and why it counts as degraded (empty: healthy)."""

    rate_hz: float = math.nan
    nominal_hz: float = 100.0
    missed: int | None = None
    missed_recent: int | None = None
    tick_ms_p99: float | None = None
    degraded: tuple[str, ...] = ()
    #: the capsule search off the tick (core.localization.search): its longest compute
    #: time (ms), how many were adopted later than their latency, where it runs
    search_ms_max: float | None = None
    search_late: int | None = None
    search_where: str | None = None
    #: the longest tick of the recent ones (ms)
    tick_ms_max: float | None = None

    def text(self) -> str:
        rate = "—" if not math.isfinite(self.rate_hz) else f"{self.rate_hz:.1f} Hz"
        parts = [f"Loop: {rate} (nominal {self.nominal_hz:.0f} Hz)"]
        if self.missed is not None:
            parts.append(f"missed ticks {self.missed} ({self.missed_recent or 0} in the last "
                         f"{RECENT_S:.0f} s)")
        if self.tick_ms_p99 is not None and math.isfinite(self.tick_ms_p99):
            worst = (f" (max {self.tick_ms_max:.1f} ms)" if self.tick_ms_max is not None
                     and math.isfinite(self.tick_ms_max) else "")
            parts.append(f"tick p99 {self.tick_ms_p99:.2f} ms{worst}")
        if self.search_ms_max is not None and self.search_ms_max > 0:
            where = "off the tick" if self.search_where == "process" else "in the tick"
            parts.append(f"capsule search ≤ {self.search_ms_max:.0f} ms ({where}, "
                         f"{self.search_late or 0} late)")
        return " · ".join(parts)


class LoopHealth:
    """Counts ticks against the snapshots' publish times (``published_monotonic``): the
    rate the loop really runs at, over the last ``RATE_WINDOW_S``; ``stats`` (from the
    runner: ``ticks``, ``missed_ticks``, ``tick_ms_p99``, ``period_s``) adds the rest."""

    def __init__(self, nominal_hz: float = 100.0, clock=time.monotonic):
        self.nominal_hz = float(nominal_hz)
        self._clock = clock
        self._seen: deque[tuple[float, int]] = deque()
        self._missed: deque[tuple[float, int]] = deque()

    def observe(self, snap: Snapshot | None) -> None:
        if snap is None or not snap.published_monotonic > 0:
            return
        seen = self._seen
        if seen and snap.tick < seen[-1][1]:
            seen.clear()  # a new controller
        if not seen or snap.tick != seen[-1][1]:
            seen.append((snap.published_monotonic, snap.tick))
        while len(seen) > 2 and seen[-1][0] - seen[0][0] > RATE_WINDOW_S:
            seen.popleft()

    def rate_hz(self) -> float:
        seen = self._seen
        if len(seen) < 2 or seen[-1][0] - seen[0][0] < 0.5:
            return math.nan
        (t0, k0), (t1, k1) = seen[0], seen[-1]
        return (k1 - k0) / (t1 - t0)

    def report(self, stats: dict | None = None) -> LoopReport:
        stats = stats or {}
        nominal = 1.0 / stats["period_s"] if stats.get("period_s") else self.nominal_hz
        rate = self.rate_hz()
        missed = stats.get("missed_ticks")
        recent = None
        if missed is not None:
            now = self._clock()
            self._missed.append((now, int(missed)))
            while self._missed and now - self._missed[0][0] > RECENT_S:
                self._missed.popleft()
            recent = int(missed) - self._missed[0][1]
        p99 = stats.get("tick_ms_p99")
        why = []
        if math.isfinite(rate) and rate < RATE_MIN_FRACTION * nominal:
            why.append(f"loop at {rate:.1f} Hz < {RATE_MIN_FRACTION * nominal:.0f} Hz")
        if recent:
            why.append(f"{recent} missed tick{'' if recent == 1 else 's'} in the last "
                       f"{RECENT_S:.0f} s")
        if p99 is not None and math.isfinite(p99) and p99 > TICK_P99_MAX_MS:
            why.append(f"tick p99 {p99:.1f} ms > {TICK_P99_MAX_MS:.0f} ms")
        search = stats.get("search") or {}
        if search.get("error"):
            why.append(str(search["error"]))
        return LoopReport(rate, nominal, None if missed is None else int(missed), recent,
                          p99, tuple(why), search.get("compute_ms_max"), search.get("late"),
                          search.get("where"), stats.get("tick_ms_max"))


# ---------------------------------------------------------------------------
# motion of the capsule (from the estimate track)
# ---------------------------------------------------------------------------
@dataclass
class MotionReport:
    """Displacement since Start (mm, signed along the heading, and straight-line), the
    estimate's speed along the heading (mm/s) over the last ``RATE_WINDOW_S``, and whether
    the capsule moves while not propelled."""

    since_start_mm: float | None = None
    straight_mm: float | None = None
    speed_mm_s: float | None = None
    uncommanded: bool = False
    #: simulation only: arc length along the known tube since Start (mm, signed)
    tube_since_start_mm: float | None = None


class MotionWatch:
    """Capsule positions from the estimates since Start (the ACQUIRING that follows
    IDLE): where it is relative to where it started, and how fast it moves now."""

    def __init__(self) -> None:
        self._start: np.ndarray | None = None
        self._recent: deque[tuple[float, np.ndarray]] = deque()
        self._last_state: ControllerState | None = None
        self._s_start: float | None = None
        self._s_now: float | None = None
        self._propelled_t: float | None = None  # controller s of the last PROPELLING seen

    def reset(self) -> None:
        self._start = self._s_start = self._s_now = None
        self._propelled_t = None
        self._recent.clear()

    def observe(self, snap: Snapshot | None) -> None:
        if snap is None:
            return
        state = ControllerState(snap.state)
        if state == S.ACQUIRING and self._last_state in (None, S.IDLE):
            self.reset()
        self._last_state = state
        if state == S.PROPELLING:
            self._propelled_t = snap.t
        est = snap.estimate
        if est is None or not located(est) or not est.ok:
            return
        p = np.asarray(est.position, dtype=float)
        if self._start is None and state != S.IDLE:
            self._start = p.copy()
        s_true = math.nan if snap.truth is None else snap.truth.s_m
        if math.isfinite(s_true) and state != S.IDLE:
            self._s_now = s_true
            if self._s_start is None:
                self._s_start = self._s_now
        rec = self._recent
        if rec and snap.t < rec[-1][0]:
            rec.clear()
        if not rec or snap.t > rec[-1][0]:
            rec.append((snap.t, p))
        while len(rec) > 2 and rec[-1][0] - rec[0][0] > RATE_WINDOW_S:
            rec.popleft()

    def report(self, snap: Snapshot | None) -> MotionReport:
        out = MotionReport()
        if self._s_start is not None and self._s_now is not None:
            out.tube_since_start_mm = (self._s_now - self._s_start) * 1e3
        if snap is None or not self._recent:
            return out
        h = None if snap.heading is None else np.asarray(snap.heading, dtype=float)
        p_now = self._recent[-1][1]
        if self._start is not None:
            d = p_now - self._start
            out.straight_mm = float(np.linalg.norm(d)) * 1e3
            out.since_start_mm = None if h is None else float(d @ h) * 1e3
        (t0, p0), (t1, p1) = self._recent[0], self._recent[-1]
        fresh = snap.t - t1 <= MOTION_FRESH_S  # (not while the capsule is not located)
        if fresh and t1 - t0 >= 0.75 * RATE_WINDOW_S:
            v = (p1 - p0) / (t1 - t0)
            out.speed_mm_s = float(v @ h) * 1e3 if h is not None else float(
                np.linalg.norm(v)) * 1e3
            moving = float(np.linalg.norm(v)) * 1e3 > UNCOMMANDED_SPEED_MM_S
            # judged on estimates from after propulsion ended only: the window still holds
            # the propelled motion for RATE_WINDOW_S after a Pause or Stop (a false HIGH
            # alarm at every pause, seen in the screenshots)
            after = self._propelled_t is None or t0 >= self._propelled_t
            out.uncommanded = moving and after and ControllerState(snap.state) != S.PROPELLING
        return out


def signed_mm(v: float) -> str:
    """A signed whole number of mm: "+12", "-3", "0" (never "-0")."""
    return "0" if abs(v) < 0.5 else f"{v:+.0f}"


def direction_text(speed_mm_s: float | None, still_mm_s: float = 0.3) -> str:
    """"forward 2.4 mm/s", "BACKWARD 62.5 mm/s" or "not moving" (signed along the heading)."""
    if speed_mm_s is None or not math.isfinite(speed_mm_s):
        return ""
    if abs(speed_mm_s) < still_mm_s:
        return "not moving"
    word = "forward" if speed_mm_s > 0 else "BACKWARD"
    return f"{word} {abs(speed_mm_s):.1f} mm/s"


# ---------------------------------------------------------------------------
# localization quality (the colour of the estimate in the scene and the status word)
# ---------------------------------------------------------------------------
#: mm, 1-σ position uncertainty of the estimate: ≤ GOOD is "good" (green), ≤ FAIR "fair"
#: (amber), above or not ``ok`` "poor" (red). The paper's localization error is
#: 4.3 ± 1.9 mm (Sec. IV): a σ of 2 mm is well inside it, 5 mm is at its edge.
LOC_GOOD_MM = 2.0
LOC_FAIR_MM = 5.0


LOST_RGB = (150, 150, 150)  # the capsule drawn where it was last located


def located(est) -> bool:
    """Whether the estimate places the capsule: a finite (3,) position and a finite,
    non-zero moment direction (a localizer that lost the capsule reports NaN there)."""
    if est is None:
        return False
    try:
        p = np.asarray(est.position, dtype=float)
        m = np.asarray(est.moment_dir, dtype=float)
    except (TypeError, ValueError):
        return False
    return (p.shape == (3,) and m.shape == (3,) and bool(np.all(np.isfinite(p)))
            and bool(np.all(np.isfinite(m))) and float(np.linalg.norm(m)) > 1e-9)


def finite_axis(est) -> np.ndarray | None:
    """The estimate's axis ω̂_c (3,) if it has a finite, non-zero one, else None."""
    a = getattr(est, "axis", None)
    if a is None:
        return None
    a = np.asarray(a, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or float(np.linalg.norm(a)) < 1e-9:
        return None
    return a


@dataclass(frozen=True)
class Quality:
    word: str
    rgb: tuple[int, int, int]
    rule: str


def localization_quality(est) -> Quality:
    """LOST (no located estimate: NaN position) or good / fair / poor from ``est.ok``
    and ``est.position_std_m`` (thresholds above)."""
    if est is not None and not located(est):
        return Quality("LOST", LOST_RGB, "the capsule is not located")
    sigma = float(est.position_std_m) * 1e3 if est is not None else math.inf
    if est is None or not est.ok or not math.isfinite(sigma) or sigma > LOC_FAIR_MM:
        return Quality("poor", (192, 57, 43), f"σ > {LOC_FAIR_MM:.0f} mm or not ok")
    if sigma > LOC_GOOD_MM:
        return Quality("fair", (230, 126, 34), f"σ {LOC_GOOD_MM:.0f}–{LOC_FAIR_MM:.0f} mm")
    return Quality("good", (39, 174, 96), f"σ ≤ {LOC_GOOD_MM:.0f} mm")


# ---------------------------------------------------------------------------
# the twist (net-roll) alarm: gauge, latch, acknowledgement
# ---------------------------------------------------------------------------
ACTION_TEXT = {"warn": "warn only", "pause": "pause propulsion",
               "unwind": "unwind (turn back)"}
PHASE_TEXT = {"warn": "propulsion goes on (warn only)", "pause": "propulsion PAUSED",
              "unwinding": "UNWINDING: the actuator turns back",
              "braking": "unwound: back to the mode"}


def _num(v) -> float:
    """A number from a snapshot field; NaN for None (a recording stores NaN as null)."""
    return math.nan if v is None else float(v)


def roll_gauge_html(turns: float, alarm: float, action: str = "",
                    unwind_to: float = math.nan, twist_deg: float | None = None) -> str:
    """A bar gauge of net roll scaled to the alarm: full scale ±1.5 × the alarm, red zones
    beyond ±alarm, dashed marks at ±``unwind_to``, the marker at ``turns``."""
    turns, alarm, unwind_to = _num(turns), _num(alarm), _num(unwind_to)
    if not (math.isfinite(alarm) and alarm > 0):
        alarm = 3.0
    full = 1.5 * alarm

    def x(v: float) -> float:
        return 50.0 + 50.0 * max(-1.0, min(1.0, v / full))

    marks = "".join(
        f'<div style="position:absolute;left:{x(s * unwind_to):.1f}%;top:0;bottom:0;'
        'border-left:2px dashed #2471a3;"></div>'
        for s in (-1, 1) if math.isfinite(unwind_to))
    over = math.isfinite(turns) and abs(turns) > alarm
    colour = "#c0392b" if over else "#1d7a46"
    marker = ("" if not math.isfinite(turns) else
              f'<div style="position:absolute;left:calc({x(turns):.1f}% - 5px);top:-3px;'
              f'width:10px;height:20px;border-radius:3px;background:{colour};"></div>')
    zone = 100.0 * (full - alarm) / (2 * full)
    value = "—" if not math.isfinite(turns) else f"{turns:+.2f}"
    twist = "" if twist_deg is None else f" · tube twist (sim) {twist_deg:+.0f}°"
    act = ACTION_TEXT.get(action, action or "—")
    return (
        '<div style="font-size:13px;margin:2px 0 6px 0;">'
        f'<div><b>Net roll: {value} turns</b>{twist}</div>'
        '<div style="position:relative;height:14px;margin:6px 4px 2px 4px;border-radius:3px;'
        'background:#e8f6ee;">'
        f'<div style="position:absolute;left:0;width:{zone:.1f}%;top:0;bottom:0;'
        'background:#f5b7b1;border-radius:3px 0 0 3px;"></div>'
        f'<div style="position:absolute;right:0;width:{zone:.1f}%;top:0;bottom:0;'
        'background:#f5b7b1;border-radius:0 3px 3px 0;"></div>'
        '<div style="position:absolute;left:50%;top:0;bottom:0;border-left:1px solid #555;">'
        f"</div>{marks}{marker}</div>"
        '<div style="display:flex;justify-content:space-between;font-size:11px;color:#555;">'
        f"<span>−{full:g} turns</span><span>alarm ±{alarm:g} turns → {html.escape(act)}"
        f"</span><span>+{full:g} turns</span></div></div>"
    )


class TwistAlarmLatch:
    """Keeps the twist alarm on screen from the moment it is raised until it is
    acknowledged (even when the net roll is back): ``observe(snap)`` returns True when it
    is newly raised; ``text`` describes it (largest |net roll| seen, what was done)."""

    def __init__(self) -> None:
        self.raised = False
        self.active = False  # the alarm's condition at the last observed snapshot
        self.peak = 0.0
        self.phase = ""
        self.action = ""
        self.alarm = math.nan
        self._acked_while_active = False

    def observe(self, snap: Snapshot | None) -> bool:
        if snap is None:
            return False
        alarm = _num(snap.net_roll_alarm_turns)
        over = math.isfinite(alarm) and abs(snap.net_roll_turns) > alarm
        active = over or snap.twist_alarm in ("pause", "unwinding", "braking")
        self.active = active
        if not active:
            self._acked_while_active = False
            return False
        if self._acked_while_active:  # acknowledged: not raised again until it has ended
            if abs(snap.net_roll_turns) > abs(self.peak):
                self.peak = snap.net_roll_turns
            if snap.twist_alarm:
                self.phase = snap.twist_alarm
            return False
        new = not self.raised
        self.raised, self.alarm, self.action = True, alarm, snap.twist_alarm_action or ""
        if abs(snap.net_roll_turns) > abs(self.peak) or new:
            self.peak = snap.net_roll_turns
        if snap.twist_alarm:
            self.phase = snap.twist_alarm
        return new

    def acknowledge(self) -> None:
        """The operator has seen it: its box goes; while its condition lasts it is not
        raised (nor toasted) again — console.alarms keeps it listed as acknowledged."""
        self.raised = False
        self._acked_while_active = self.active
        if not self.active:
            self.peak = 0.0
            self.phase = ""

    @property
    def summary(self) -> str:
        """The alarm in one line, for console.alarms: the largest net roll, what is done."""
        what = PHASE_TEXT.get(self.phase, ACTION_TEXT.get(self.action, ""))
        return f"net roll reached {self.peak:+.1f} turns (alarm ±{self.alarm:g}) — {what}"

    @property
    def text(self) -> str:
        what = PHASE_TEXT.get(self.phase, ACTION_TEXT.get(self.action, ""))
        return (f"TWIST ALARM: net roll reached {self.peak:+.1f} turns (alarm ±{self.alarm:g}) "
                f"— {what}. Acknowledge to clear this message.")


class PathPosition:
    """The one position figure: the capsule's progress along the path (the controller's
    ``travelled``, signed, + along the heading) since Start and since the session began
    (the sum over the Starts: the controller counts from zero at each Start from IDLE);
    :meth:`reset` at a new world."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._base_m = 0.0  # m, what the earlier Starts travelled
        self._last_m = 0.0  # m, the current Start's travelled
        self._state: ControllerState | None = None

    def observe(self, snap: Snapshot | None) -> None:
        if snap is None:
            return
        state = ControllerState(snap.state)
        if state == S.ACQUIRING and self._state in (None, S.IDLE):
            self._base_m += self._last_m
            self._last_m = 0.0
        self._state = state
        if state != S.IDLE and math.isfinite(snap.travelled_m):
            self._last_m = float(snap.travelled_m)

    @property
    def since_start_mm(self) -> float:
        return self._last_m * 1e3

    @property
    def since_session_mm(self) -> float:
        return (self._base_m + self._last_m) * 1e3


def shown_speed_mm_s(snap: Snapshot | None, motion: MotionReport | None) -> float | None:
    """The one speed figure (mm/s, + along the heading) every part of the page shows:
    while propelling the controller's (the filtered path over its window), otherwise the
    estimates' own motion (a capsule moving unpropelled), None when neither is known."""
    if snap is None:
        return None
    if ControllerState(snap.state) == S.PROPELLING:
        return snap.speed_m_s * 1e3
    return None if motion is None else motion.speed_mm_s


def force_magnitude_mN(snap: Snapshot | None) -> float | None:
    """|F| (mN) of the model's magnetic force on the capsule while propelling, else None."""
    if snap is None or snap.forces is None or ControllerState(snap.state) != S.PROPELLING:
        return None
    fs = snap.forces
    f = np.asarray(fs.f_p, float) + np.asarray(fs.f_l, float) + np.asarray(fs.f_r, float)
    return float(np.linalg.norm(f)) * 1e3 if np.all(np.isfinite(f)) else None


#: an obstruction: stuck (Auto recovering or asking, or paused as stuck) with the model
#: force at least this many times what it was when propulsion began (*estimate*)
OBSTRUCTION_FORCE_RATIO = 1.5
#: s of propulsion after each Start over which the force's baseline is taken
FORCE_BASELINE_S = 5.0


class ForceWatch:
    """The model force on the capsule against the operator's limit and against what it
    was when propulsion began (its median over the first FORCE_BASELINE_S s after each
    Start): ``over_limit`` and ``obstruction`` (stuck with a rising force)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._state: ControllerState | None = None
        self._t0: float | None = None
        self._early: list[float] = []
        self.baseline_mN: float | None = None
        self.last_mN: float | None = None  # the latest while propelling

    def observe(self, snap: Snapshot | None) -> None:
        if snap is None:
            return
        state = ControllerState(snap.state)
        if state == S.ACQUIRING and self._state in (None, S.IDLE):
            self._t0, self._early, self.baseline_mN, self.last_mN = None, [], None, None
        self._state = state
        f = force_magnitude_mN(snap)
        if f is None:
            return
        self.last_mN = f
        if self._t0 is None:
            self._t0 = snap.t
        if snap.t - self._t0 <= FORCE_BASELINE_S:
            self._early.append(f)
            self.baseline_mN = float(np.median(self._early))

    def over_limit(self, snap: Snapshot | None) -> float | None:
        """The force (mN) while it is above the snapshot's limit, else None."""
        f, lim = force_magnitude_mN(snap), None if snap is None else snap.force_limit_N
        if f is None or lim is None or not math.isfinite(lim) or f <= lim * 1e3:
            return None
        return f

    def obstruction(self, snap: Snapshot | None) -> tuple[float, float] | None:
        """(force now, at the start) in mN while the capsule is stuck with the force
        risen OBSTRUCTION_FORCE_RATIO× since propulsion began, else None."""
        if snap is None or self.baseline_mN is None or self.last_mN is None:
            return None
        state = ControllerState(snap.state)
        auto = snap.autopilot
        stuck = (state == S.PAUSED and snap.reason.startswith("stuck")) or (
            state in (S.PROPELLING, S.PAUSED) and auto is not None
            and str(auto.phase) in ("recover", "asked"))
        if stuck and self.last_mN >= OBSTRUCTION_FORCE_RATIO * max(self.baseline_mN, 1e-6):
            return self.last_mN, self.baseline_mN
        return None


def strip_readings_html(snap: Snapshot | None, path: PathPosition,
                        motion: MotionReport | None) -> str:
    """The safety strip's key readings (id ``rrma-strip``), each with its unit and, where
    there is one, its limit: position along the path (since Start, since the session
    began), speed (:func:`shown_speed_mm_s`), the model's force on the capsule, net roll
    against the twist alarm's level."""
    # one line each, whatever the values (a value that wrapped to a second line moved
    # every button below it, and the strip's height is what the panel's scroll padding
    # keeps clear: SAFETY_STRIP_CSS): the label never wraps, a value too long for the
    # panel ends in "…" with the whole of it in its tooltip
    row = ('<div style="display:flex;justify-content:space-between;gap:8px;'
           'white-space:nowrap;">'
           '<span style="color:#495057;flex:none;">{}</span>'
           '<span title="{}" style="font-weight:700;min-width:0;overflow:hidden;'
           'text-overflow:ellipsis;{}">{}</span></div>')
    if snap is None:
        return '<div id="rrma-strip" style="font-size:13px;">Waiting for the controller…</div>'
    v = shown_speed_mm_s(snap, motion)
    speed = "—" if v is None or not math.isfinite(v) else (
        f"{round(v, 1) + 0.0:+.1f} mm/s · {direction_text(v)}")  # (+ 0.0: never "-0.0")
    back = v is not None and math.isfinite(v) and v < -UNCOMMANDED_SPEED_MM_S
    f = force_magnitude_mN(snap)
    lim = snap.force_limit_N
    lim_mN = lim * 1e3 if lim is not None and math.isfinite(lim) else None
    force = "—" if f is None else f"{f:.0f} mN"
    if lim_mN is not None:
        force += f" (limit {lim_mN:.0f} mN)"
    force_over = f is not None and lim_mN is not None and f > lim_mN
    level = snap.net_roll_alarm_turns
    roll = f"{snap.net_roll_turns:+.2f} turns" + (
        f" (alarm ±{level:g})" if level is not None and math.isfinite(level) else "")
    over = (level is not None and math.isfinite(level)
            and abs(snap.net_roll_turns) >= level)
    red = "color:#c92a2a;"
    along = (f"{signed_mm(path.since_start_mm)} mm since Start · "
             f"{signed_mm(path.since_session_mm)} mm in all")
    rows = [row.format(label, html.escape(value, quote=True), style, html.escape(value))
            for label, style, value in (
                ("Along the path", "", along), ("Speed", red if back else "", speed),
                ("Force on capsule (model)", red if force_over else "", force),
                ("Net roll", red if over else "", roll))]
    # (width 0, at least the panel's: the lines' own width never widens the panel — in a
    # shrink-to-fit panel the unwrapped values pushed its right edge 53 px out of view)
    return ('<div id="rrma-strip" style="font-size:13px;line-height:19px;padding:0 8px;'
            'font-family:system-ui,sans-serif;width:0;min-width:100%;box-sizing:border-box;">'
            + "".join(rows) + "</div>")


#: CSS (in the state banner's style block) that keeps the safety strip's folder — the one
#: holding the Emergency stop (its icon is unique on the page) — at the top of the right
#: panel while the panel scrolls, on every window size: sticky needs every ancestor up to
#: the scrolling viewport to leave overflow visible; its header cannot collapse it
SAFETY_STRIP_CSS = (
    ".mantine-ScrollArea-content div:has(.icon-tabler-alert-octagon)"
    "{overflow:visible !important;}"
    ".mantine-ScrollArea-content .mantine-Paper-root:has(.icon-tabler-alert-octagon)"
    "{position:sticky;top:10px;z-index:30;background:#fff;"
    "box-shadow:0 -12px 0 2px #fff,0 3px 6px rgba(0,0,0,0.25);border:2px solid #c92a2a;}"
    ".mantine-ScrollArea-content .mantine-Paper-root:has(.icon-tabler-alert-octagon)"
    " > :first-child{pointer-events:none;}"
    # what is scrolled to (a click's or find-in-page's scroll into view, the keyboard's
    # focus) lands below the strip, not under it: the strip ends 324 px below the panel's
    # top (10 px + its 314 px at every window size, Reset included); at 1024x768
    # Acknowledge alarms and Release control were otherwise brought to just under it,
    # hidden (tests/test_console_browser.py's strip test puts every button there)
    ".mantine-ScrollArea-viewport:has(.icon-tabler-alert-octagon)"
    "{scroll-padding-top:340px;}"
    # the Emergency stop: the strongest red on the page, larger and bold
    "button:has(.icon-tabler-alert-octagon):not([data-disabled]){background:#c92a2a "
    "!important;font-weight:800;font-size:15px;min-height:34px;}"
)


def tube_progress_text(truth: SimTruth | None, tube_length_m: float | None,
                       motion: MotionReport) -> str | None:
    """Simulation only: where the capsule is along the known tube, the fraction of it
    behind, the distance along it since Start, and the end when reached."""
    if truth is None or not math.isfinite(truth.s_m):
        return None
    s_mm = truth.s_m * 1e3
    length = f" of {tube_length_m * 1e3:.0f} mm" if tube_length_m else ""
    # (no percentage: of the way the centre can go, half a capsule short of each end, it
    # read "99 mm of 155 mm (68 %)" — a figure that contradicted the two beside it)
    frac_text = ""
    since = ""  # (the one distance figure is the path's: PathPosition, Travelled)
    end = " · **END OF TUBE reached**" if truth.finished else ""
    return f"Along the tube (sim): centre at {s_mm:.0f} mm{length}{frac_text}{since}{end}"
