"""Damaged recordings: the one error type, what was found, and the one-line report.

* :class:`RecordingError` (a ``ValueError``) — a recording that cannot be read at all, or
  not the part asked for; its text is ``"PATH: what is wrong"``.
* :class:`Problem` — one damaged place (a chunk, a byte range, a message, a metadata
  record): where, what, and how many messages of each channel it held (when known).
* :class:`ReadReport` — what a read delivered against what the file held:
  ``"x.mcap: 95 of 1200 frames unreadable (chunk 3/9, t 2.00–3.00 s: zstd: …)"``.
* :func:`describe` — a short text for a decoding exception (``"zstd: …"``,
  ``"checksum mismatch"``, ``"record cut short"``).

A damaged file is read as far as possible: nothing here raises for a damaged part; the
reader counts what it could not read (see :class:`~core.recording.RecordingReader`).
"""

from __future__ import annotations

import dataclasses
import os
import struct
import zlib
from collections.abc import Mapping
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.stream_reader import CRCValidationError


class RecordingError(ValueError):
    """A recording that cannot be read: ``path`` and ``problem`` (text ``"PATH: problem"``)."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


@dataclasses.dataclass(frozen=True)
class Problem:
    """One damaged place.

    lost    : channel id → messages it held that could not be read
    unknown : channels that lost messages on top of ``lost``, how many unknown; None: any
              channel may have (e.g. a skipped byte range whose message indexes are gone)
    """

    where: str
    what: str
    lost: Mapping[int, int] = dataclasses.field(default_factory=dict)
    unknown: frozenset[int] | None = frozenset()

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


def describe(e: BaseException) -> str:
    """A short, user-facing text for an exception raised while decoding a record."""
    if isinstance(e, CRCValidationError):
        return "checksum mismatch (the data changed after it was written)"
    if isinstance(e, EndOfFile | struct.error | EOFError):
        return "record cut short"
    name = type(e).__module__.split(".")[0]
    if name == "zstandard":
        return f"zstd: {e}"
    if isinstance(e, zlib.error):
        return f"zlib: {e}"
    if "LZ4" in str(e):
        return f"lz4: {e}"
    if isinstance(e, McapError):
        return str(e) or type(e).__name__
    if isinstance(e, UnicodeDecodeError):
        return "text that is not UTF-8"
    if type(e) is ValueError and str(e):  # the reader's own checks say what they found
        return str(e)
    return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n != 1 or not noun.endswith("s") else f"1 {noun[:-1]}"


@dataclasses.dataclass(frozen=True)
class ReadReport:
    """What a read of one topic delivered (``read``) against what the file held.

    unreadable : messages of the topic the file held that could not be read
    unknown    : damage of unknown size was found (``unreadable`` is then a lower bound)
    other      : unreadable messages of other topics
    problems   : every damaged place found so far (in the parts of the file read)
    truncated_at : byte offset where the file ends mid-record (writer stopped), else None
    """

    path: Path
    topic: str
    read: int
    unreadable: int
    unknown: bool
    other: int
    problems: tuple[Problem, ...]
    truncated_at: int | None

    @property
    def lossy(self) -> bool:
        """True when anything in the file could not be read."""
        return bool(self.unreadable or self.unknown or self.other or self.problems
                    or self.truncated_at is not None)

    def text(self, noun: str = "frames") -> str | None:
        """The one-line warning (``"PATH: 95 of 1200 frames unreadable (…)"``), None if
        nothing was lost."""
        what = self.summary(noun)
        return None if what is None else f"{self.path}: {what}"

    def summary(self, noun: str = "frames") -> str | None:
        """:meth:`text` without the path."""
        if not self.lossy:
            return None
        parts = []
        if self.unknown:
            count = f"at least {self.unreadable}" if self.unreadable else "an unknown number of"
            parts.append(f"{count} {noun} unreadable, {self.read} read")
        elif self.unreadable:
            parts.append(f"{self.unreadable} of {self.read + self.unreadable} {noun} unreadable")
        elif self.other:
            parts.append(f"{_plural(self.other, 'messages')} of other topics unreadable, "
                         f"{'all ' if self.read else ''}{self.read} {noun} read")
        if self.problems:
            more = len(self.problems) - 1
            where = f"{self.problems[0]}{f'; +{more} more' if more else ''}"
            parts.append(f"({where})" if parts else where)
        if self.truncated_at is not None:
            parts.append(f"{';' if parts else ''} file cut at byte {self.truncated_at} (the "
                         f"writer stopped early: what followed is lost; {self.read} {noun} "
                         "read before it)")
        return " ".join(parts).replace(" ; ", "; ").strip()
