"""The reader: :class:`RecordingReader` — topics, time range, time-ordered iteration, seeking.

:class:`RecordingReader` uses the MCAP summary's chunk index (one chunk per
second), so opening a 30-minute file and seeking to any time touches only the
summary and one chunk. A file without a summary (the writer was killed) is
indexed by a linear walk over the chunk headers that stops cleanly at the
truncation point.
"""

from __future__ import annotations

import heapq
import io
import json
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk, get_chunk_data_stream

from core.control_types import Snapshot
from core.recording.messages import frame_from_message, snapshot_from_messages, to_ns
from core.recording.schemas import SNAPSHOT_TOPICS
from core.types import MagFrame

_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_OPCODES = frozenset(int(o) for o in Opcode)


class RecordedMessage(NamedTuple):
    topic: str
    t: float  # log time (s)
    data: dict
    log_time_ns: int


class _ChunkRef(NamedTuple):
    start_ns: int
    end_ns: int
    offset: int  # of the chunk record's opcode byte
    channels: frozenset | None  # channel ids with messages in it (None: unknown)


class RecordingReader:
    """Read a recording: topics, time range, time-ordered iteration and indexed seeking.

    Uses the MCAP summary (chunk index) when present; a truncated file (writer
    killed) is indexed by walking its chunk headers up to the truncation point
    (``truncated`` is then True and ``truncated_at`` the byte offset).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        try:
            self._f = open(self.path, "rb")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise ValueError(f"cannot open recording {self.path}: {e.strerror or e}") from None
        head = self._f.read(8)
        if head != _MAGIC:
            self._f.close()
            raise ValueError(f"{self.path} is not an MCAP file (bad magic {head!r})")
        self._size = os.fstat(self._f.fileno()).st_size
        self.truncated = False
        self.truncated_at: int | None = None
        self._channels: dict[int, Channel] = {}
        self._schemas: dict[int, Schema] = {}
        self._metadata: dict[str, dict[str, str]] = {}
        self._chunks: list[_ChunkRef] = []
        self._message_counts: dict[int, int] | None = None
        #: True when the MCAP summary (chunk index) was used; False after a linear scan
        self.indexed = self._load_summary()
        if not self.indexed:
            self._scan()
        self._chunks.sort(key=lambda c: (c.start_ns, c.offset))
        self._chunk_cache: tuple[int, list] | None = None

    # ---------------------------------------------------------------- index

    def _load_summary(self) -> bool:
        try:
            self._f.seek(0)
            reader = SeekingReader(self._f)
            summary = reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                return False
            self._channels = dict(summary.channels)
            self._schemas = dict(summary.schemas)
            self._chunks = [
                _ChunkRef(c.message_start_time, c.message_end_time, c.chunk_start_offset,
                          frozenset(c.message_index_offsets) or None)
                for c in summary.chunk_indexes
            ]
            if summary.statistics is not None:
                self._message_counts = dict(summary.statistics.channel_message_counts)
            for mi in summary.metadata_indexes:
                self._f.seek(mi.offset + 9)
                md = Metadata.read(ReadDataStream(self._f))
                self._metadata[md.name] = dict(md.metadata)
            return True
        except (McapError, struct.error, OSError, ValueError, KeyError, EOFError):
            self._channels, self._schemas, self._chunks, self._metadata = {}, {}, [], {}
            return False

    def _scan(self) -> None:
        """Index a file without a usable summary by walking record headers."""
        self._scan_records()
        self._find_chunk_channels()

    def _scan_records(self) -> None:
        """Walk the top-level records up to the summary or the truncation point."""
        f = self._f
        pos = 8
        size = self._size
        chunk_channels: set[int] = set()
        while True:
            if pos + 9 > size:
                self.truncated = pos != size
                break
            f.seek(pos)
            op, length = struct.unpack("<BQ", f.read(9))
            end = pos + 9 + length
            if end > size:  # record cut by the crash
                self.truncated = True
                break
            if not self._scan_record(op, length, pos, chunk_channels):
                break
            pos = end
        self.truncated_at = pos if self.truncated else None
        if self.truncated and self._chunks:  # its message indexes may be cut: unknown
            self._chunks[-1] = self._chunks[-1]._replace(channels=None)

    def _scan_record(self, op: int, length: int, pos: int, chunk_channels: set[int]) -> bool:
        """Index one record at ``pos`` (the file is just past its header); False: stop
        here (end of data, or unreadable: then ``truncated`` is set)."""
        f = self._f
        if op == Opcode.CHUNK:
            start_ns, end_ns = struct.unpack("<QQ", f.read(16))
            self._chunks.append(_ChunkRef(start_ns, end_ns, pos, None))
            chunk_channels.clear()
        elif op == Opcode.MESSAGE_INDEX and self._chunks:
            # the writer follows each chunk with one message index per channel in it
            chunk_channels.add(struct.unpack("<H", f.read(2))[0])
            self._chunks[-1] = self._chunks[-1]._replace(channels=frozenset(chunk_channels))
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
            try:
                self._read_definition(op, f.read(length))
            except (McapError, struct.error, UnicodeDecodeError):
                self.truncated = True
                return False
        elif op in (Opcode.DATA_END, Opcode.FOOTER):
            return False
        elif op not in _OPCODES:
            self.truncated = True  # garbage: treat as the end of readable data
            return False
        return True

    def _read_definition(self, op: int, data: bytes) -> None:
        """Keep a schema, channel or metadata record, given its body."""
        body = ReadDataStream(io.BytesIO(data))
        if op == Opcode.SCHEMA:
            s = Schema.read(body)
            self._schemas[s.id] = s
        elif op == Opcode.CHANNEL:
            c = Channel.read(body)
            self._channels[c.id] = c
        elif op == Opcode.METADATA:
            md = Metadata.read(body)
            self._metadata[md.name] = dict(md.metadata)

    def _find_chunk_channels(self) -> None:
        """Channels live inside chunks: walk the chunks' records (headers only), in file
        order, until every channel the message indexes name is known (with this writer:
        the first chunk). A chunk whose index was cut (channels None) brings its own
        channel records when it is decoded (_decode_chunk)."""
        needed: set[int] = set()
        for ref in self._chunks:
            if ref.channels is not None:
                needed |= ref.channels
        for ref in self._chunks:
            if needed and needed <= self._channels.keys():
                break
            records = self._chunk_bytes(ref)
            if records is None:
                continue
            i, n = 0, len(records)
            while i + 9 <= n:
                op, length = struct.unpack_from("<BQ", records, i)
                if op in (Opcode.SCHEMA, Opcode.CHANNEL):
                    self._read_definition(op, records[i + 9 : i + 9 + length])
                i += 9 + length

    def _read_chunk(self, ref: _ChunkRef) -> Chunk:
        self._f.seek(ref.offset + 9)
        return Chunk.read(ReadDataStream(self._f))

    def _chunk_bytes(self, ref: _ChunkRef) -> bytes | None:
        try:
            stream, n = get_chunk_data_stream(self._read_chunk(ref))
            return stream.read(n)
        except (McapError, struct.error, RuntimeError, ValueError):
            return None

    def _decode_chunk(self, ref: _ChunkRef) -> list[Message]:
        if self._chunk_cache is not None and self._chunk_cache[0] == ref.offset:
            return self._chunk_cache[1]
        try:
            records = breakup_chunk(self._read_chunk(ref))
        except (McapError, struct.error, RuntimeError, ValueError):
            return []
        msgs = []
        for r in records:
            if isinstance(r, Message):
                msgs.append(r)
            elif isinstance(r, Channel):
                self._channels[r.id] = r
            elif isinstance(r, Schema):
                self._schemas[r.id] = r
        self._chunk_cache = (ref.offset, msgs)
        return msgs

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
        return json.loads(md["json"]) if md and "json" in md else None

    def schema(self, topic: str) -> dict | None:
        for c in self._channels.values():
            if c.topic == topic and c.schema_id in self._schemas:
                return json.loads(self._schemas[c.schema_id].data)
        return None

    @property
    def time_range(self) -> tuple[float, float]:
        """(first, last) log time of any message (s); (0, 0) for an empty recording."""
        if not self._chunks:
            return (0.0, 0.0)
        return (min(c.start_ns for c in self._chunks) / 1e9,
                max(c.end_ns for c in self._chunks) / 1e9)

    def message_counts(self) -> dict[str, int]:
        """Messages per topic (from the summary statistics; counted on truncated files)."""
        if self._message_counts is not None:
            return {self._channels[cid].topic: n for cid, n in self._message_counts.items()
                    if cid in self._channels}
        counts: dict[str, int] = {}
        for m in self.iter():
            counts[m.topic] = counts.get(m.topic, 0) + 1
        return counts

    def iter(
        self,
        topics: Iterable[str] | str | None = None,
        start: float | None = None,
        end: float | None = None,
    ) -> Iterator[RecordedMessage]:
        """Messages in log-time order with start ≤ t < end (s); only the chunks that
        overlap the range are read."""
        if isinstance(topics, str):
            topics = [topics]
        want = None if topics is None else set(topics)
        want_ids = (
            None if want is None
            else {cid for cid, c in self._channels.items() if c.topic in want}
        )
        start_ns = None if start is None else to_ns(start)
        end_ns = None if end is None else to_ns(end) if end > 0 else 0
        chunks = [
            c for c in self._chunks
            if (start_ns is None or c.end_ns >= start_ns)
            and (end_ns is None or c.start_ns < end_ns)
            and (want_ids is None or c.channels is None or not c.channels.isdisjoint(want_ids))
        ]
        heap: list = []
        i = 0
        counter = 0
        while i < len(chunks) or heap:
            if i < len(chunks) and (not heap or chunks[i].start_ns <= heap[0][0]):
                for m in self._decode_chunk(chunks[i]):
                    ch = self._channels.get(m.channel_id)
                    if ch is None or (want is not None and ch.topic not in want):
                        continue
                    if start_ns is not None and m.log_time < start_ns:
                        continue
                    if end_ns is not None and m.log_time >= end_ns:
                        continue
                    heapq.heappush(heap, (m.log_time, counter, ch.topic, m))
                    counter += 1
                i += 1
                continue
            log_time, _, topic, m = heapq.heappop(heap)
            try:
                data = json.loads(m.data)
            except (ValueError, UnicodeDecodeError):
                continue
            yield RecordedMessage(topic, log_time / 1e9, data, log_time)

    def frames(self, start: float | None = None, end: float | None = None) -> Iterator[MagFrame]:
        for m in self.iter("/array/frame", start, end):
            yield frame_from_message(m.data)

    def snapshots(
        self, start: float | None = None, end: float | None = None
    ) -> Iterator[Snapshot]:
        """Controller snapshots rebuilt from their topics, in time order."""
        group: dict[str, dict] = {}
        key = None
        for m in self.iter(SNAPSHOT_TOPICS, start, end):
            k = (m.log_time_ns, m.data.get("tick"))
            if k != key and group:
                if "/controller/state" in group:
                    yield snapshot_from_messages(group)
                group = {}
            key = k
            group[m.topic] = m.data
        if "/controller/state" in group:
            yield snapshot_from_messages(group)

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

