"""The reader: :class:`RecordingReader` — topics, time range, time-ordered iteration, seeking.

:class:`RecordingReader` uses the MCAP summary's chunk index (one chunk per
second), so opening a 30-minute file and seeking to any time touches only the
summary and one chunk. A file without a summary (the writer was killed) or with a
damaged one is indexed by a walk over the record headers (:mod:`core.recording.index`)
that stops cleanly at the truncation point and steps over damaged records.

Damaged files are read as far as possible: a chunk that does not decompress or fails
its CRC, a message that does not parse, is counted, never raised and never dropped in
silence — ``unreadable`` (topic → messages), ``problems`` and :meth:`RecordingReader.report`
say what was lost, in the parts of the file read so far. A file that is not a recording
at all raises :class:`~core.recording.damage.RecordingError`.
"""

from __future__ import annotations

import heapq
import io
import json
import os
import struct
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import CRCValidationError

from core.control_types import Snapshot
from core.recording.damage import Problem, ReadReport, RecordingError, describe
from core.recording.index import MAGIC, MAX_CHUNK_BYTES, ChunkRef, build_index, message_counts
from core.recording.messages import frame_from_message, snapshot_from_messages, to_ns
from core.recording.schemas import SNAPSHOT_TOPICS
from core.types import MagFrame


class RecordedMessage(NamedTuple):
    topic: str
    t: float  # s, controller clock: (log time − the file's log_time_offset_ns) / 1e9
    data: dict
    log_time_ns: int  # as in the file (Unix-epoch ns; the controller clock in old files)


def _decompress(chunk: Chunk, expected: int) -> bytes:
    """A chunk's records, checked: sizes agree with the index, and the CRC matches."""
    if chunk.uncompressed_size != expected or expected > MAX_CHUNK_BYTES:
        raise ValueError("damaged chunk header (its sizes disagree)")
    if chunk.compression == "zstd":
        import zstandard

        n = zstandard.frame_content_size(chunk.data)
        if n not in (-1, expected):
            raise ValueError(f"zstd: frame of {n} bytes, the chunk says {expected}")
        data = zstandard.decompress(chunk.data, max_output_size=expected)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise UnsupportedCompressionError(chunk.compression)
    if len(data) != expected:
        raise ValueError(f"{len(data)} bytes uncompressed, the chunk says {expected}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CRCValidationError(chunk.uncompressed_crc, zlib.crc32(data), chunk)
    return data


def _chunk_records(data: bytes) -> list[Message | Channel | Schema]:
    """The messages, channels and schemas in a chunk's (checked) records."""
    stream = ReadDataStream(io.BytesIO(data))
    out: list[Message | Channel | Schema] = []
    while stream.count < len(data):
        op = stream.read1()
        length = stream.read8()
        begin = stream.count
        if op == Opcode.MESSAGE:
            out.append(Message.read(stream, length))
        elif op == Opcode.CHANNEL:
            out.append(Channel.read(stream))
        elif op == Opcode.SCHEMA:
            out.append(Schema.read(stream))
        rest = length - (stream.count - begin)
        if rest > 0:
            stream.read(rest)
    return out


class RecordingReader:
    """Read a recording: topics, time range, time-ordered iteration and indexed seeking.

    Uses the MCAP summary (chunk index) when it is present and intact; otherwise the
    file is indexed by walking its record headers, up to the truncation point when the
    writer was killed (``truncated`` is then True and ``truncated_at`` the byte offset).

    Raises :class:`RecordingError` (a ValueError naming the file) when the file cannot
    be opened or is not an MCAP file. Damaged parts are counted, not raised:
    ``unreadable`` (topic → messages the file held that could not be read),
    ``unreadable_unknown`` (damage of unknown size), ``problems`` and :meth:`report`
    cover the parts of the file read so far (:meth:`check` reads it all).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        try:
            self._f = open(self.path, "rb")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise RecordingError(self.path, f"cannot open: {e.strerror or e}") from None
        try:
            self._size = os.fstat(self._f.fileno()).st_size
            head = self._f.read(8)
            if head != MAGIC:
                raise RecordingError(self.path, "empty file: not a recording" if not head else
                                     f"not an MCAP file (it starts {head!r})")
            index = build_index(self._f, self._size)
        except OSError as e:
            self._f.close()
            raise RecordingError(self.path, f"cannot read: {e.strerror or e}") from None
        except BaseException:
            self._f.close()
            raise
        #: True when the MCAP summary (chunk index) was used; False after a header walk
        self.indexed = index.indexed
        self.truncated = index.truncated
        self.truncated_at = index.truncated_at
        self._channels = index.channels
        self._schemas = index.schemas
        self._metadata = index.metadata
        self._chunks = index.chunks
        self._message_counts = index.message_counts
        self._damage: dict[tuple, Problem] = {("index", k): p for k, p in
                                              enumerate(index.problems)}
        self._chunk_cache: tuple[int, list[Message]] | None = None
        if not self.indexed:
            self._find_chunk_channels(index.needed)
        #: Unix-epoch ns at controller clock 0: log time = offset + t (0 in files of format
        #: rrma-recording/1, whose log time is the controller clock itself)
        self.log_time_offset_ns = self._clock_offset()

    def _clock_offset(self) -> int:
        """The ``rrma.clock`` offset; without that record, what the first message says
        (its log time minus its ``t``: 0 for a file whose log time is the controller
        clock)."""
        text = self._metadata.get("rrma.clock", {}).get("log_time_offset_ns")
        if text is not None:
            try:
                return max(0, int(text))
            except ValueError:
                self._damage[("clock",)] = Problem("metadata 'rrma.clock'",
                                                   f"bad offset {text!r}")
        for ref in self._chunks[:1]:
            for m in self._decode_chunk(ref):
                try:
                    t = json.loads(m.data).get("t")
                except (ValueError, AttributeError):
                    continue
                if isinstance(t, int | float) and not isinstance(t, bool) and t >= 0:
                    return max(0, m.log_time - to_ns(t))
        return 0

    # ---------------------------------------------------------------- chunks

    def _find_chunk_channels(self, needed: set[int]) -> None:
        """Channels live inside chunks: decode chunks in file order until every channel
        the message indexes name is known (with this writer: the first chunk)."""
        for ref in sorted(self._chunks, key=lambda c: c.offset):
            if needed and needed <= self._channels.keys():
                break
            self._decode_chunk(ref)

    def _load_chunk(self, ref: ChunkRef) -> list[Message]:
        """The messages of chunk ``ref`` (keeps its channels and schemas); raises on damage."""
        self._f.seek(ref.offset)
        op, length = struct.unpack("<BQ", self._f.read(9))
        if op != Opcode.CHUNK or 9 + length != ref.length or ref.offset + ref.length > self._size:
            raise ValueError("damaged record header")
        chunk = Chunk.read(ReadDataStream(io.BytesIO(self._f.read(length))))
        msgs = []
        for r in _chunk_records(_decompress(chunk, ref.uncompressed_size)):
            if isinstance(r, Message):
                msgs.append(r)
            elif isinstance(r, Channel):
                self._channels.setdefault(r.id, r)
            else:
                self._schemas.setdefault(r.id, r)
        return msgs

    def _decode_chunk(self, ref: ChunkRef) -> list[Message]:
        """The messages of chunk ``ref``; a damaged chunk is counted and gives none."""
        if self._chunk_cache is not None and self._chunk_cache[0] == ref.offset:
            return self._chunk_cache[1]
        try:
            msgs = self._load_chunk(ref)
        except Exception as e:  # noqa: BLE001 (damaged bytes raise anything: zstd, struct, …)
            key = ("chunk", ref.offset)
            if key not in self._damage:
                self._damage[key] = Problem(self._label(ref), describe(e),
                                            *message_counts(self._f, self._size, ref))
            msgs = []
        self._chunk_cache = (ref.offset, msgs)
        return msgs

    def _bad_message(self, key: tuple, ref: ChunkRef, cid: int, what: str) -> None:
        if key not in self._damage:
            self._damage[key] = Problem(self._label(ref), what, {cid: 1})

    def _label(self, ref: ChunkRef) -> str:
        return ref.label(len(self._chunks), getattr(self, "log_time_offset_ns", 0))

    # ---------------------------------------------------------------- damage

    def _tally(self) -> tuple[Counter, set[str], bool]:
        """(topic → messages lost, topics that lost an unknown number, any topic may have)."""
        lost: Counter = Counter()
        unknown: set[str] = set()
        anything = False
        for p in self._damage.values():
            anything = anything or p.unknown is None
            for cid in p.unknown or ():
                ch = self._channels.get(cid)
                anything = anything or ch is None
                unknown.update([ch.topic] if ch is not None else [])
            for cid, n in p.lost.items():
                ch = self._channels.get(cid)
                if ch is None:  # a channel the file does not define: which topic?
                    anything = anything or n > 0
                else:
                    lost[ch.topic] += n
        return lost, unknown, anything

    @property
    def unreadable(self) -> dict[str, int]:
        """Topic → messages the file held that could not be read (parts read so far)."""
        return {k: v for k, v in self._tally()[0].items() if v}

    @property
    def unreadable_unknown(self) -> bool:
        """True when damage of unknown size was found (``unreadable`` is a lower bound)."""
        _, unknown, anything = self._tally()
        return anything or bool(unknown)

    @property
    def problems(self) -> list[Problem]:
        """Every damaged place found so far (one entry per place and kind of damage)."""
        seen: dict[str, Problem] = {}
        for p in self._damage.values():
            seen.setdefault(str(p), p)
        return list(seen.values())

    def report(self, read: int, topic: str = "/array/frame") -> ReadReport:
        """What a read of ``topic`` that delivered ``read`` messages lost (see ReadReport)."""
        lost, unknown, anything = self._tally()
        mine = lost.pop(topic, 0)
        return ReadReport(self.path, topic, read, mine, anything or topic in unknown,
                          sum(lost.values()), tuple(self.problems), self.truncated_at)

    def check(self) -> dict[str, int]:
        """Read every message once (finds all damage); topic → messages read."""
        counts: Counter = Counter(m.topic for m in self.iter())
        return dict(counts)

    # ---------------------------------------------------------------- queries

    @property
    def topics(self) -> list[str]:
        return sorted({c.topic for c in self._channels.values()})

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return dict(self._metadata)

    @property
    def config(self) -> dict | None:
        md = self._metadata.get("rrma.config")
        if not md or "json" not in md:
            return None
        try:
            return json.loads(md["json"])
        except ValueError as e:
            self._damage[("config",)] = Problem("metadata 'rrma.config'", f"bad JSON ({e})")
            return None

    def schema(self, topic: str) -> dict | None:
        for c in self._channels.values():
            if c.topic == topic and c.schema_id in self._schemas:
                try:
                    return json.loads(self._schemas[c.schema_id].data)
                except ValueError:
                    return None
        return None

    @property
    def time_range(self) -> tuple[float, float]:
        """(first, last) time of any message (s, controller clock); (0, 0) for an empty
        recording."""
        if not self._chunks:
            return (0.0, 0.0)
        off = self.log_time_offset_ns
        return ((min(c.start_ns for c in self._chunks) - off) / 1e9,
                (max(c.end_ns for c in self._chunks) - off) / 1e9)

    def message_counts(self) -> dict[str, int]:
        """Messages per topic the file holds (from the summary statistics; on a file without
        one, the messages that could be read)."""
        if self._message_counts is not None:
            return {self._channels[cid].topic: n for cid, n in self._message_counts.items()
                    if cid in self._channels}
        return self.check()

    def _chunks_for(self, want_ids: set[int] | None, start_ns: int | None,
                    end_ns: int | None) -> list[ChunkRef]:
        return [
            c for c in self._chunks
            if (start_ns is None or c.end_ns >= start_ns)
            and (end_ns is None or c.start_ns < end_ns)
            and (want_ids is None or c.channels is None or not c.channels.isdisjoint(want_ids))
        ]

    def _iter(
        self, topics: Iterable[str] | str | None, start: float | None, end: float | None
    ) -> Iterator[tuple[tuple, ChunkRef, int, RecordedMessage]]:
        """(key, chunk, channel id, message) in log-time order, start ≤ t < end (s,
        controller clock)."""
        if isinstance(topics, str):
            topics = [topics]
        want = None if topics is None else set(topics)
        want_ids = (None if want is None
                    else {cid for cid, c in self._channels.items() if c.topic in want})
        off = self.log_time_offset_ns
        start_ns = None if start is None else off + to_ns(start)
        end_ns = None if end is None else off + (to_ns(end) if end > 0 else 0)
        chunks = self._chunks_for(want_ids, start_ns, end_ns)
        heap: list = []
        i = 0
        while i < len(chunks) or heap:
            if i < len(chunks) and (not heap or chunks[i].start_ns <= heap[0][0]):
                ref = chunks[i]
                for k, m in enumerate(self._decode_chunk(ref)):
                    if (start_ns is not None and m.log_time < start_ns) or (
                            end_ns is not None and m.log_time >= end_ns):
                        continue
                    ch = self._channels.get(m.channel_id)
                    if ch is None:
                        self._bad_message(("msg", ref.offset, k), ref, m.channel_id,
                                          "messages on channels the file does not define")
                    elif want is None or ch.topic in want:
                        heapq.heappush(heap, (m.log_time, ref.offset, k, ref, ch.topic, m))
                i += 1
                continue
            log_time, _, k, ref, topic, m = heapq.heappop(heap)
            try:
                data = json.loads(m.data)
            except ValueError:  # bad JSON or not UTF-8
                self._bad_message(("msg", ref.offset, k), ref, m.channel_id,
                                  f"{topic} message that is not JSON")
                continue
            yield ("msg", ref.offset, k), ref, m.channel_id, RecordedMessage(
                topic, (log_time - off) / 1e9, data, log_time)

    def iter(
        self,
        topics: Iterable[str] | str | None = None,
        start: float | None = None,
        end: float | None = None,
    ) -> Iterator[RecordedMessage]:
        """Messages in log-time order with start ≤ t < end (s); only the chunks that
        overlap the range are read. Unreadable messages are counted (``unreadable``)."""
        for _key, _ref, _cid, m in self._iter(topics, start, end):
            yield m

    def frames(self, start: float | None = None, end: float | None = None) -> Iterator[MagFrame]:
        for key, ref, cid, m in self._iter("/array/frame", start, end):
            try:
                yield frame_from_message(m.data)
            except (KeyError, TypeError, ValueError) as e:
                self._bad_message(key, ref, cid, f"/array/frame message without its fields "
                                                 f"({type(e).__name__}: {e})")

    def snapshots(
        self, start: float | None = None, end: float | None = None
    ) -> Iterator[Snapshot]:
        """Controller snapshots rebuilt from their topics, in time order."""
        group: dict[str, dict] = {}
        where = None
        key = None
        for k, ref, cid, m in self._iter(SNAPSHOT_TOPICS, start, end):
            tick = (m.log_time_ns, m.data.get("tick") if isinstance(m.data, dict) else None)
            if tick != key and group:
                snap = self._snapshot(group, where)
                if snap is not None:
                    yield snap
                group = {}
            key = tick
            group[m.topic] = m.data
            if m.topic == "/controller/state":
                where = (k, ref, cid)
        snap = self._snapshot(group, where)
        if snap is not None:
            yield snap

    def _snapshot(self, group: dict[str, dict], where) -> Snapshot | None:
        if "/controller/state" not in group:
            return None
        try:
            return snapshot_from_messages(group)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            self._bad_message(where[0], where[1], where[2],
                              f"snapshot that does not rebuild ({type(e).__name__}: {e})")
            return None

    def seek(self, t: float) -> Snapshot | None:
        """The first snapshot at or after ``t`` (s), or None past the end."""
        return next(self.snapshots(start=t), None)

    def layout(self) -> dict | None:
        """The first /array/layout message (sensor positions etc.), or None."""
        m = next(self.iter("/array/layout"), None)
        return None if m is None else m.data

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
