"""The Alarms panel (shared by every page, console.alarms' :class:`AlarmManager` drawn):
the latched alarms most urgent first — priority, category, what, since when, what to do,
the engineering detail one click away —, an **Acknowledge alarms** button (the operator
in control), the alarm log, and the high-priority sound (IEC 60601-1-8's pattern: three
then two pulses; a browser plays it once the page has been clicked, as browsers allow)."""

from __future__ import annotations

import base64
import html
import io
import math
import time
import wave
from collections.abc import Callable

import numpy as np
import viser

from console.alarms import Alarm, AlarmEvent, AlarmManager, Priority

#: the colours of the priorities (background, text): red, yellow, cyan as IEC 60601-1-8
PRIORITY_LOOK = {Priority.HIGH: ("#c92a2a", "#fff"), Priority.MEDIUM: ("#f59f00", "#212529"),
                 Priority.LOW: ("#15aabf", "#fff")}
#: the alarm log lines shown on the page (all are in the recording)
LOG_SHOWN = 12


def _clock_text(t: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t)) if math.isfinite(t) else "—"


def high_priority_wav(rate: int = 8000) -> bytes:
    """A WAV of IEC 60601-1-8's high-priority burst: 3 + 2 pulses of a 660 Hz tone with
    harmonics (150 ms pulses, 100 ms apart, 400 ms between the groups)."""
    t = np.arange(int(0.15 * rate)) / rate
    env = np.minimum(1.0, np.minimum(t, t[-1] - t) / 0.02)
    pulse = env * sum(np.sin(2 * np.pi * 660.0 * k * t) / k for k in (1, 2, 3, 4)) * 0.35
    gap, pause = np.zeros(int(0.1 * rate)), np.zeros(int(0.4 * rate))
    sig = np.concatenate([pulse, gap, pulse, gap, pulse, pause, pulse, gap, pulse])
    buf = io.BytesIO()
    with wave.open(buf, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes((np.clip(sig, -1, 1) * 32000).astype("<i2").tobytes())
    return buf.getvalue()


_SOUND_URI = "data:audio/wav;base64," + base64.b64encode(high_priority_wav()).decode()


def alarm_html(a: Alarm, now: float) -> str:
    """One latched alarm as a box in its priority's colour (flashing while a high-priority
    one is unacknowledged)."""
    bg, fg = PRIORITY_LOOK[a.spec.priority]
    flash = (a.spec.priority == Priority.HIGH and not a.acknowledged and a.spec.clinical)
    anim = "animation:rrma-flash 1s steps(1) infinite;" if flash else ""
    cat = "clinical" if a.spec.clinical else "technical"
    since = max(0.0, now - a.raised_at)
    state = "ongoing" if a.active else f"ended {_clock_text(a.ended_at)}"
    ack = ("" if not a.acknowledged else
           f" · acknowledged by {html.escape(str(a.acknowledged_by))} "
           f"{_clock_text(a.acknowledged_at)}")
    detail = (f'<details style="margin-top:2px;"><summary style="cursor:pointer;">Details'
              f"</summary>{html.escape(a.detail)}</details>" if a.detail else "")
    return (f'<div class="rrma-alarm" data-code="{a.code}" data-priority="{a.spec.priority.word}"'
            f' data-acknowledged="{str(a.acknowledged).lower()}" style="background:{bg};'
            f'color:{fg};{anim}padding:6px 8px;border-radius:6px;margin-bottom:6px;'
            'font-size:13px;line-height:1.35;">'
            f"<b>{a.spec.priority.word} · {html.escape(a.spec.title)}</b> ({cat})<br>"
            + (f"{html.escape(a.text)}<br>" if a.text else "")
            + f"<b>What to do:</b> {html.escape(a.spec.advice)}<br>"
            f'<span style="opacity:0.9;">since {_clock_text(a.raised_at)} ({since:.0f} s) · '
            f"{state}{ack}</span>{detail}</div>")


def log_html(events: list[AlarmEvent]) -> str:
    """The alarm log's newest lines (time, event, priority, what, who)."""
    rows = "".join(
        f"<div>{_clock_text(e.t)} {html.escape(e.kind)} · {e.priority} · "
        f"{html.escape(e.text)}{' · ' + html.escape(e.who) if e.who else ''}</div>"
        for e in reversed(events[-LOG_SHOWN:]))
    return (f'<details id="rrma-alarm-log" style="font-size:12px;color:#495057;">'
            f"<summary style=\"cursor:pointer;\">Alarm log ({len(events)} "
            f"event{'' if len(events) == 1 else 's'}; all in "
            f"the recording)</summary>{rows or '<div>none yet</div>'}</details>")


FLASH_CSS = ("<style>@keyframes rrma-flash{0%{filter:none;}50%{filter:brightness(1.45);}}"
             "</style>")


class AlarmPanel:
    """The Alarms folder on the shared page (module doc). ``on_acknowledge(client_id)``:
    the button's action (console.operator_actions decides who may)."""

    def __init__(self, gui: viser.GuiApi, manager: AlarmManager,
                 on_acknowledge: Callable[[int | None], object], order: float = 7.0, *,
                 on_unwind: Callable[[int | None], object] | None = None,
                 on_rrma: Callable[[int | None], object] | None = None):
        self.manager = manager
        self.folder = gui.add_folder("Alarms", order=order)
        with self.folder:
            self.gui_list = gui.add_html("", order=0)
            # the twist alarm's ways forward (shown while it is ongoing)
            self.gui_unwind = gui.add_button(
                "Unwind now", icon=viser.Icon.ARROW_BACK_UP, order=0.5, visible=False,
                color="orange",
                hint="Turn the magnet back until the capsule's net roll is near zero, then "
                     "go on in the mode (resumes a paused propulsion)")
            self.gui_rrma = gui.add_button(
                "Switch to RRMA", icon=viser.Icon.REPEAT, order=0.6, visible=False,
                hint="Reciprocating rotation: propels without winding the bowel up")
            self.gui_ack = gui.add_button(
                "Acknowledge alarms", icon=viser.Icon.BELL_OFF, order=1, visible=False,
                hint="Acknowledge every alarm shown: ended ones go, ongoing ones stay "
                     "marked acknowledged (no flashing, no sound) until they end")
            self.gui_log = gui.add_html(log_html([]), order=2)
            self.gui_sound = gui.add_html("", order=3)

        def bind(button, action) -> None:
            def cb(event: viser.GuiEvent) -> None:
                action(None if event.client is None else event.client.client_id)
            button.on_click(cb)

        bind(self.gui_ack, on_acknowledge)
        self._twist_actions = on_unwind is not None and on_rrma is not None
        if on_unwind is not None:
            bind(self.gui_unwind, on_unwind)
        if on_rrma is not None:
            bind(self.gui_rrma, on_rrma)
        self._sounded: set[int] = set()

    def update(self, now: float | None = None) -> None:
        """Redraw from the manager (the display's 5 Hz step)."""
        now = time.time() if now is None else now
        alarms = self.manager.alarms
        body = FLASH_CSS + ("".join(alarm_html(a, now) for a in alarms) if alarms else
                            '<div style="font-size:13px;color:#2b8a3e;">No alarms.</div>')
        if body != self.gui_list.content:
            self.gui_list.content = body
        self.gui_ack.visible = any(not a.acknowledged for a in alarms)
        twist = self.manager.get("twist")
        ongoing = self._twist_actions and twist is not None and twist.active
        self.gui_unwind.visible = self.gui_rrma.visible = ongoing
        log = log_html(list(self.manager.log))
        if log != self.gui_log.content:
            self.gui_log.content = log
        # a new unacknowledged high-priority alarm sounds once (a new element: it plays)
        new = [a.number for a in self.manager.unacknowledged_high if a.number not in
               self._sounded]
        if new:
            self._sounded.update(new)
            self.gui_sound.content = (f'<audio autoplay data-alarm="{max(new)}" '
                                      f'src="{_SOUND_URI}"></audio>')
