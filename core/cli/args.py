"""Command-line values checked before any work starts: bounded numbers and output paths.

One helper for every CLI (rrma-analyze, rrma-bench, rrma-hw; core may not import
hardware, hardware may import core):

* :func:`bounded` ``(lo, hi, unit)`` → a :class:`Bounded` range. It is an argparse
  ``type`` (``type=bounded(0.04, 0.5, "m")``), its ``str()`` is the range with its unit
  for the ``--help`` text (``[0.04, 0.5] m``), and :meth:`Bounded.check` checks a value
  that is only known after parsing (e.g. against a configured limit).
* :class:`BoundedList` — ``a,b,c`` with every item in a :class:`Bounded` range and at most
  ``max_len`` items.
* :func:`output_file`, :func:`output_dir`, :func:`input_file` — argparse types for paths:
  a file flag whose parent directory does not exist or that names an existing directory,
  a directory flag that names an existing file (or that cannot be created) is an error at
  parse time, not after a long run. ``-`` (stdout) only where ``stdout=True``.
* :class:`OneLineParser` — argparse with one-line errors (``PROG: error: argument --d: …``,
  exit status 2) instead of the usage block.

Every message names the value and the allowed range; argparse adds ``argument --flag:``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

SEED_MAX = 2**32 - 1


class BadArguments(SystemExit):
    """A usage error, already printed on one line; exit status 2 (a SystemExit, so a
    caller that does not catch it exits as argparse would). ``main(argv)`` functions catch
    it and return 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors: ``rrma-bench sim: error: argument --duration: …``,
    raised as :class:`BadArguments` (status 2)."""

    def error(self, message: str):  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise BadArguments(2)


def _fmt(v: float) -> str:
    """A bound as a user writes it: 4294967295, 0.04, 1e-06, -180."""
    if float(v).is_integer() and abs(v) < 1e16:
        return str(int(v))
    return f"{v:g}"


@dataclass(frozen=True)
class Bounded:
    """A closed (or half-open) numeric range with a unit; an argparse ``type``."""

    lo: float
    hi: float
    unit: str = ""
    integer: bool = False
    lo_open: bool = False
    hi_open: bool = False

    def __post_init__(self):
        if not self.lo <= self.hi:
            raise ValueError(f"empty range [{self.lo}, {self.hi}]")

    def __str__(self) -> str:
        lb, rb = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        unit = f" {self.unit}" if self.unit else ""
        return f"{lb}{_fmt(self.lo)}, {_fmt(self.hi)}{rb}{unit}"

    @property
    def __name__(self) -> str:  # argparse names a type by it in some messages
        return "integer" if self.integer else "number"

    def contains(self, v) -> bool:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            return False
        if self.integer and not float(v).is_integer():
            return False
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below

    def _outside(self, shown: str) -> str:
        return f"{shown} is outside the allowed range {self}"

    def __call__(self, text: str) -> float | int:
        """argparse ``type``: the number in ``text``, or an error naming value and range."""
        s = str(text).strip()
        try:
            v: float | int = int(s) if self.integer else float(s)
        except ValueError:
            kind = "an integer" if self.integer else "a number"
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {kind}; allowed range {self}") from None
        if not self.contains(v):
            raise argparse.ArgumentTypeError(self._outside(s))
        return v

    def check(self, flag: str, value, why: str = ""):
        """``value`` if it lies in the range, else ValueError ``argument FLAG: …`` (and
        ``(why)``: where the range comes from, e.g. a configured limit)."""
        if not self.contains(value):
            extra = f" ({why})" if why else ""
            raise ValueError(f"argument {flag}: {self._outside(str(value))}{extra}")
        return value


def bounded(lo: float, hi: float, unit: str = "", *, integer: bool = False,
            lo_open: bool = False, hi_open: bool = False) -> Bounded:
    """The range [lo, hi] (``lo_open``/``hi_open``: exclusive) in ``unit``; an argparse type."""
    return Bounded(lo, hi, unit, integer, lo_open, hi_open)


@dataclass(frozen=True)
class BoundedList:
    """argparse ``type`` for ``a,b,c``: 1 … ``max_len`` numbers, each in ``item``."""

    item: Bounded
    max_len: int

    def __str__(self) -> str:
        return f"1 to {self.max_len} comma-separated values, each in {self.item}"

    @property
    def __name__(self) -> str:
        return "list"

    def __call__(self, text: str) -> list:
        parts = [p.strip() for p in str(text).replace(" ", ",").split(",") if p.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"{text!r} is empty; expected {self}")
        if len(parts) > self.max_len:
            raise argparse.ArgumentTypeError(
                f"{len(parts)} values in {text!r}; expected {self}")
        out = []
        for p in parts:
            try:
                out.append(self.item(p))
            except argparse.ArgumentTypeError as e:
                raise argparse.ArgumentTypeError(f"in {text!r}: {e}") from None
        return out


# --------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------


def _writable_dir_error(d: Path) -> str | None:
    if not d.exists():
        return f"directory {str(d)!r} does not exist"
    if not d.is_dir():
        return f"{str(d)!r} is not a directory"
    if not os.access(d, os.W_OK | os.X_OK):
        return f"directory {str(d)!r} is not writable"
    return None


def emit_report(text: str, out: dict, dest: str | None, default=None, *,
                allow_nan: bool = True) -> None:
    """A benchmark's human-readable ``text`` and its JSON ``out``: with ``dest`` ``-`` the
    JSON goes to stdout and the text to stderr; else the text to stdout and, with a
    ``dest``, the JSON to that file. ``default``: ``json.dump``'s, for values it cannot
    write; ``allow_nan=False``: a NaN or infinity is a ValueError, not invalid JSON. An
    empty ``text`` prints nothing."""
    import json
    import sys

    if not dest:
        if text:
            print(text)
        return
    # serialized before anything is written: a value json refuses leaves no half a report
    doc = json.dumps(out, indent=1, default=default, allow_nan=allow_nan)
    if text:
        print(text, file=sys.stderr if dest == "-" else sys.stdout)
    if dest == "-":
        sys.stdout.write(doc + "\n")
        return
    with open(dest, "w") as fh:
        fh.write(doc)


def output_file(*, stdout: bool = False) -> Callable[[str], str]:
    """argparse ``type`` for a file to write: its directory exists and is writable, the path
    is not an existing directory; ``-`` (stdout) only if ``stdout``. Returns the text."""

    def check(text: str) -> str:
        if text == "-":
            if stdout:
                return text
            raise argparse.ArgumentTypeError("'-' (stdout) is not allowed here: give a file PATH")
        if not text:
            raise argparse.ArgumentTypeError("an empty path: give a file PATH")
        p = Path(text)
        if p.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} is a directory; expected a file PATH")
        err = _writable_dir_error(p.parent)
        if err is not None:
            raise argparse.ArgumentTypeError(f"cannot write {text!r}: {err}")
        return text

    check.__name__ = "output file"
    return check


def output_dir() -> Callable[[str], str]:
    """argparse ``type`` for a directory to write into: an existing directory, or a path
    that can be created (its nearest existing ancestor is a writable directory; the
    command creates it, with any missing parents). Returns the text."""

    def check(text: str) -> str:
        if not text:
            raise argparse.ArgumentTypeError("an empty path: give a DIR")
        p = Path(text)
        if p.exists():
            if not p.is_dir():
                raise argparse.ArgumentTypeError(
                    f"{text!r} exists and is not a directory; expected a DIR")
            err = _writable_dir_error(p)
        else:
            anc = p.parent
            while not anc.exists() and anc != anc.parent:
                anc = anc.parent
            err = _writable_dir_error(anc)
            err = None if err is None else f"cannot create {text!r}: {err}"
        if err is not None:
            raise argparse.ArgumentTypeError(err)
        return text

    check.__name__ = "output directory"
    return check


def input_file() -> Callable[[str], str]:
    """argparse ``type`` for a file to read: it exists and is not a directory."""

    def check(text: str) -> str:
        p = Path(text)
        if not p.exists():
            raise argparse.ArgumentTypeError(f"{text!r} does not exist")
        if p.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} is a directory; expected a file")
        return text

    check.__name__ = "input file"
    return check


#: a seed flag: numpy's and the configuration's ([sim] seed) 32-bit unsigned range
SEED = bounded(0, SEED_MAX, integer=True)


def operator_range(field: str) -> Bounded:
    """The console's range of one operator parameter (``core.control_types.OPERATOR_LIMITS``,
    the table the sliders show and the controller validates), in the GUI's unit."""
    from core.control_types import OPERATOR_LIMIT_BY_FIELD

    lim = OPERATOR_LIMIT_BY_FIELD[field]
    return bounded(lim.lo, lim.hi, lim.label[lim.label.rfind("(") + 1:-1])
