"""The operator's words for the controller's warnings: each warning kind
(:data:`core.control_types.WARNING_CODES`) worded from its fields (``Snapshot.warning_fields``:
SI numbers and names) in the units the console shows — mm, °, s, turns. A warning without
fields (an old recording) or of a kind this table does not know is shown as the
controller's own line (``Snapshot.warnings``)."""

from __future__ import annotations

import logging
from collections.abc import Callable

from core.control_types import Snapshot

log = logging.getLogger(__name__)


def _height_limited(f: dict) -> str:
    return f"Magnet height limited to {f['min_height_m'] * 1e3:.0f} mm above the bed"


def _holding_lost(f: dict) -> str:
    return (f"Holding the magnet: localization not ok for {f['lost_s']:.1f} s "
            f"({f['lost_ticks']} ticks)")


def _net_roll(f: dict) -> str:
    if f["unwinding"]:
        return (f"Unwinding: net roll {f['net_roll_turns']:+.1f} turns, back to "
                f"±{f['unwind_to_turns']:.1f} turns")
    return (f"Net roll {f['net_roll_turns']:+.1f} turns is beyond the twist alarm "
            f"(±{f['alarm_turns']:.1f} turns)")


def _command_ignored(f: dict) -> str:
    return f"{f['command']} ignored: {f['state']} is latched until Reset"


#: warning code → its wording from the fields
WORDING: dict[str, Callable[[dict], str]] = {
    "height_limited": _height_limited,
    "holding_lost": _holding_lost,
    "net_roll": _net_roll,
    "command_ignored": _command_ignored,
    "params_rejected": lambda f: f"Parameters not applied: {f['error']}",
    "autopilot_rejected": lambda f: f"Auto command not applied: {f['error']}",
    "array_read": lambda f: f"Sensor array read failed: {f['error']}",
    "auto": lambda f: f"Auto: {f['decision']}",
    "heading_assumed": lambda f: ("Heading assumed (the operator's): the capsule's axis is "
                                  "not observed until it rotates or moves"),
}


def warning_text(code: str | None, fields: dict | None, text: str) -> str:
    """One warning in the operator's words (module doc); ``text``: the controller's line,
    shown when the warning cannot be worded from its fields."""
    wording = None if code is None else WORDING.get(code)
    if wording is None or fields is None or (not fields and code != "heading_assumed"):
        return text
    try:
        return wording(fields)
    except (KeyError, TypeError, ValueError) as e:  # a field missing or of another type
        log.debug("warning %s worded as recorded (%s: %s)", code, type(e).__name__, e)
        return text


def warning_texts(snap: Snapshot) -> tuple[str, ...]:
    """Every warning of ``snap`` in the operator's words, in order."""
    n = len(snap.warnings)
    codes = snap.warning_codes if len(snap.warning_codes) == n else (None,) * n
    fields = snap.warning_fields if len(snap.warning_fields) == n else (None,) * n
    return tuple(warning_text(c, f, w)
                 for c, f, w in zip(codes, fields, snap.warnings, strict=True))
