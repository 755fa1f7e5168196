"""The index of a recording: its chunks, channels, schemas and metadata.

:func:`build_index` uses the MCAP summary when it is intact — its CRC is checked, so a
damaged summary is never trusted — and otherwise (no summary: the writer was killed; or
a damaged one) walks the record headers. The walk checks every header against the
record's own structure and steps over damaged records by resynchronising on the next
valid chunk, message index, metadata, data-end or footer record; what it stepped over
becomes a :class:`~core.recording.damage.Problem`, with the number of messages lost when
the message indexes that followed the lost chunk say so. A record cut by the end of the
file is the truncation point (``truncated``), not damage.

Nothing here decodes a chunk: :mod:`core.recording.reader` does, on demand.
"""

from __future__ import annotations

import dataclasses
import io
import re
import struct
import zlib
from typing import IO, Any, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader

from core.recording.damage import Problem, describe
from core.recording.mcap_file import MAGIC, PAD, PAD_OPCODE

#: the MCAP record types, and the padding the writer leaves where a trailer was
_OPCODES = frozenset(int(o) for o in Opcode) | {PAD_OPCODE}
_FOOTER = 9 + 20  # footer record: header, summary start, summary offset start, CRC
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4  # start, end, uncompressed size, CRC, compression length
_PEEK = _CHUNK_FIXED + 4 + 8  # enough of a record body to check a chunk's or an index's header
#: an uncompressed chunk larger than this (bytes) is a damaged header, not data (the
#: writer closes a chunk every flush interval; 64 MiB at the most)
MAX_CHUNK_BYTES = 1 << 30
_CANDIDATES = re.compile(rb"[\x02\x06\x07\x0c\x0f]")  # footer, chunk, index, metadata, end


class ChunkRef(NamedTuple):
    number: int  # 1-based, in file order
    start_ns: int
    end_ns: int
    offset: int  # of the chunk record's opcode byte
    length: int  # the whole record, header included (bytes)
    uncompressed_size: int
    channels: frozenset[int] | None  # channel ids in it, trusted for filtering (None: unknown)
    counts: tuple[tuple[int, int], ...] | None  # (channel id, messages); None: see offsets
    counts_complete: bool  # False: a message index of it was damaged or cut (walk)
    index_offsets: tuple[tuple[int, int], ...]  # (channel id, offset of its message index)

    def label(self, total: int, offset_ns: int = 0) -> str:
        """``chunk 3/9 (t 2.00–3.00 s)``: times on the controller clock (log time minus
        ``offset_ns``)."""
        return (f"chunk {self.number}/{total} (t {(self.start_ns - offset_ns) / 1e9:.2f}–"
                f"{(self.end_ns - offset_ns) / 1e9:.2f} s)")


@dataclasses.dataclass
class Index:
    channels: dict[int, Channel] = dataclasses.field(default_factory=dict)
    schemas: dict[int, Schema] = dataclasses.field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    chunks: list[ChunkRef] = dataclasses.field(default_factory=list)
    message_counts: dict[int, int] | None = None  # channel id → messages (summary statistics)
    indexed: bool = False  # True: from the summary; False: from the header walk
    truncated: bool = False
    truncated_at: int | None = None
    problems: list[Problem] = dataclasses.field(default_factory=list)
    needed: set[int] = dataclasses.field(default_factory=set)  # channel ids the indexes name


def build_index(f: IO[bytes], size: int) -> Index:
    """The index of an open MCAP file of ``size`` bytes (magic already checked)."""
    index = _from_summary(f, size)
    if index is None:
        index = _Walk(f, size).run()
    index.chunks.sort(key=lambda c: (c.start_ns, c.offset))
    return index


def _read_at(f: IO[bytes], pos: int, n: int) -> bytes:
    f.seek(pos)
    return f.read(n)


# ------------------------------------------------------------------ the summary


def _summary_bytes(f: IO[bytes], size: int) -> bytes | None:
    """Summary section + footer + magic, if the footer is sound and the CRC matches."""
    if size < 8 + _FOOTER + 8:
        return None
    tail = _read_at(f, size - _FOOTER - 8, _FOOTER + 8)
    op, length, start, _offsets, crc = struct.unpack_from("<BQQQI", tail)
    if tail[_FOOTER:] != MAGIC or op != Opcode.FOOTER or length != 20:
        return None
    if not 8 < start <= size - _FOOTER - 8:
        return None
    data = _read_at(f, start, size - start)
    if crc != 0 and zlib.crc32(data[: -8 - 4]) != crc:
        return None  # damaged: walk the data section instead
    return data


def _from_summary(f: IO[bytes], size: int) -> Index | None:
    data = _summary_bytes(f, size)
    if data is None:
        return None
    index = Index(indexed=True)
    chunk_indexes: list[ChunkIndex] = []
    metadata: list[MetadataIndex] = []
    try:
        reader = StreamReader(io.BytesIO(data), skip_magic=True, record_size_limit=len(data))
        for r in reader.records:
            if isinstance(r, Schema):
                index.schemas[r.id] = r
            elif isinstance(r, Channel):
                index.channels[r.id] = r
            elif isinstance(r, Statistics):
                index.message_counts = dict(r.channel_message_counts)
            elif isinstance(r, ChunkIndex):
                chunk_indexes.append(r)
            elif isinstance(r, MetadataIndex):
                metadata.append(r)
    except Exception:  # noqa: BLE001 (a summary written by another tool we cannot parse)
        return None
    if not chunk_indexes:
        return None
    chunk_indexes.sort(key=lambda c: c.chunk_start_offset)
    index.chunks = [
        ChunkRef(k + 1, c.message_start_time, c.message_end_time, c.chunk_start_offset,
                 c.chunk_length, c.uncompressed_size, frozenset(c.message_index_offsets) or None,
                 None, True, tuple(sorted(c.message_index_offsets.items())))
        for k, c in enumerate(chunk_indexes)
    ]
    for mi in metadata:
        _read_metadata(f, size, mi, index)
    return index


def _read_metadata(f: IO[bytes], size: int, mi: MetadataIndex, index: Index) -> None:
    """The metadata record ``mi`` points to (a damaged one is a Problem, not an error)."""
    try:
        head = _read_at(f, mi.offset, 9)
        op, length = struct.unpack("<BQ", head)
        if op != Opcode.METADATA or 9 + length != mi.length or mi.offset + mi.length > size:
            raise ValueError("damaged record header")
        md = Metadata.read(ReadDataStream(io.BytesIO(f.read(length))))
        index.metadata[md.name] = dict(md.metadata)
    except Exception as e:  # noqa: BLE001 (damaged bytes raise anything)
        index.problems.append(Problem(f"metadata {mi.name!r}", describe(e)))


def message_counts(f: IO[bytes], size: int,
                   ref: ChunkRef) -> tuple[dict[int, int], frozenset[int] | None]:
    """Messages per channel in chunk ``ref`` from its message index records (written after
    it), and the channels whose index is damaged (None: which ones is unknown)."""
    if ref.counts is not None:
        return dict(ref.counts), frozenset() if ref.counts_complete else None
    if not ref.index_offsets:
        return {}, None
    out, unknown = {}, set()
    for cid, off in ref.index_offsets:
        parsed = _index_header(_read_at(f, off, 9 + 6) if 0 < off < size else b"")
        if parsed is None or parsed[0] != cid or off + 15 + 16 * parsed[1] > size:
            unknown.add(cid)
        else:
            out[cid] = parsed[1]
    return out, frozenset(unknown)


# ------------------------------------------------------------------ record headers


def _index_header(head: bytes) -> tuple[int, int] | None:
    """(channel id, number of entries) of a message index record (header included)."""
    if len(head) < 15 or head[0] != Opcode.MESSAGE_INDEX:
        return None
    length, cid, nbytes = struct.unpack_from("<QHI", head, 1)
    if length != 6 + nbytes or nbytes % 16:
        return None
    return cid, nbytes // 16


def _chunk_header(body: bytes, length: int) -> tuple[int, int, int] | None:
    """(start ns, end ns, uncompressed size) of a chunk record, if its fields agree with
    each other and with the record length."""
    if len(body) < _CHUNK_FIXED:
        return None
    start, end, usize, _crc, clen = struct.unpack_from("<QQQII", body)
    if clen not in (0, 3, 4) or len(body) < _CHUNK_FIXED + clen + 8:
        return None
    if body[_CHUNK_FIXED : _CHUNK_FIXED + clen] not in (b"", b"lz4", b"zstd"):
        return None
    (nbytes,) = struct.unpack_from("<Q", body, _CHUNK_FIXED + clen)
    if _CHUNK_FIXED + clen + 8 + nbytes != length or start > end or usize > MAX_CHUNK_BYTES:
        return None
    return start, end, usize


def _plausible(op: int, length: int, body: bytes, pos: int, size: int) -> bool:
    """Whether a record header at ``pos`` agrees with what such a record looks like."""
    if pos + 9 + length > size or op not in _OPCODES:
        return False
    if op == Opcode.CHUNK:
        return _chunk_header(body, length) is not None
    if op == Opcode.MESSAGE_INDEX:
        return _index_header(struct.pack("<BQ", op, length) + body[:6]) is not None
    if op == PAD_OPCODE:
        return length == len(PAD) - 9
    if op == Opcode.DATA_END:
        return length == 4
    if op == Opcode.FOOTER:
        return length == 20 and pos + 9 + length + 8 == size
    if op == Opcode.HEADER:
        return pos == 8
    return True


# ------------------------------------------------------------------ the header walk

_DEFINITIONS: dict[int, Any] = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
                                 Opcode.METADATA: Metadata, Opcode.HEADER: Header}


def _definition(op: int, data: bytes):
    """A schema, channel, metadata or header record from its body, only if the body parses
    to its exact length (else an exception: the record is damaged)."""
    stream = ReadDataStream(io.BytesIO(data))
    record = _DEFINITIONS[op].read(stream)
    if stream.count != len(data):
        raise ValueError("record longer than its fields")
    return record


class _Walk:
    """Index a file without a usable summary by walking its record headers.

    The writer follows every chunk by one message index per channel in it. Message
    indexes that follow a damaged (skipped) record and do not fit the chunk before it
    (first entry outside its time span or size) belong to the chunk that was lost: they
    count its messages.
    """

    def __init__(self, f: IO[bytes], size: int) -> None:
        self.f, self.size = f, size
        self.index = Index(indexed=False)
        self.chunks: list[dict] = []  # mutable ChunkRef fields while walking
        self.last: dict | None = None  # the latest chunk
        self.adjacent = False  # only message indexes since the latest chunk
        self.skip: tuple[int, int, int] | None = None  # (from, to, opcode) skipped last
        self.lost: dict[int, int] = {}  # messages of the lost chunk (from orphan indexes)

    def run(self) -> Index:
        pos: int | None = 8
        while pos is not None:
            pos = self._step(pos)
        self._end_skip()
        self.index.chunks = [
            ChunkRef(k + 1, c["start"], c["end"], c["offset"], c["length"], c["usize"], None,
                     tuple(sorted(c["counts"].items())), c["complete"], ())
            for k, c in enumerate(self.chunks)
        ]
        return self.index

    def _step(self, pos: int) -> int | None:
        """Index the record at ``pos``; the next record's offset, or None: stop."""
        head = _read_at(self.f, pos, 9 + _PEEK)
        if len(head) < 9:
            if pos != self.size:
                self._cut(pos)
            return None
        op, length = struct.unpack_from("<BQ", head)
        if op == Opcode.CHUNK and pos + 9 + length > self.size and _chunk_header(head[9:], length):
            self.adjacent = False  # the chunk before it was complete
            self._cut(pos)  # a sound chunk header, cut by the end of the file: a crash
            return None
        if not self._sound(op, length, head[9:], pos):
            return self._skip(pos, op)
        if op in (Opcode.DATA_END, Opcode.FOOTER):
            return None
        if op == Opcode.CHUNK:
            self._chunk(pos, length, head[9:])
        elif op == Opcode.MESSAGE_INDEX:
            self._message_index(pos, head[9:])
        else:
            self.adjacent = False
        return pos + 9 + length

    def _sound(self, op: int, length: int, body: bytes, pos: int) -> bool:
        """The header checks out (definitions: the record parses, and is kept)."""
        if not _plausible(op, length, body, pos, self.size):
            return False
        if op not in _DEFINITIONS:
            return True
        if length > MAX_CHUNK_BYTES:
            return False
        try:
            record = _definition(op, _read_at(self.f, pos + 9, length))
        except Exception:  # noqa: BLE001 (damaged bytes raise anything)
            return False
        if isinstance(record, Schema):
            self.index.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.index.channels[record.id] = record
        elif isinstance(record, Metadata):
            self.index.metadata[record.name] = dict(record.metadata)
        return True

    def _cut(self, pos: int) -> None:
        self.index.truncated, self.index.truncated_at = True, pos
        if self.last is not None and self.adjacent:  # its indexes may be cut
            self.last["complete"] = False

    def _skip(self, pos: int, op: int) -> int | None:
        """Step over damaged bytes at ``pos``: the next sound record, or None (the file was
        cut here: nothing sound follows)."""
        nxt = self._resync(pos + 1)
        if nxt is None:
            self._cut(pos)
            return None
        self._end_skip()
        if self.last is not None and self.adjacent:  # one of its indexes may be the damage
            self.last["complete"] = False
        self.adjacent = False
        self.skip = (pos, nxt, op)
        if nxt + _FOOTER + 8 == self.size:  # the summary alone was damaged: no data lost
            self.skip = None
            return None
        return nxt

    def _end_skip(self) -> None:
        """Report the byte range skipped last with the messages its chunk held: counted by
        the orphan indexes, none if it was not a chunk, unknown if a chunk left none."""
        if self.skip is None:
            return
        a, b, op = self.skip
        unknown: frozenset[int] | None = (None if not self.lost and op == Opcode.CHUNK
                                          else frozenset())
        where = f"bytes {a}–{b}" if b > a else f"message index at byte {a}"
        what = "damaged record (skipped)" if b > a else "its chunk is missing"
        self.index.problems.append(Problem(where, what, dict(self.lost), unknown))
        self.skip, self.lost = None, {}

    def _resync(self, start: int) -> int | None:
        """The offset of the next record header that checks out, at or after ``start``."""
        block = 1 << 20
        pos = start
        while pos < self.size:
            data = _read_at(self.f, pos, block + 9 + _PEEK)
            for m in _CANDIDATES.finditer(data, 0, block):
                p = pos + m.start()
                head = data[m.start() : m.start() + 9 + _PEEK]
                if len(head) < 9 + _PEEK:
                    head = _read_at(self.f, p, 9 + _PEEK)
                if len(head) < 9:
                    continue
                op, length = struct.unpack_from("<BQ", head)
                if self._sound(op, length, head[9:], p):
                    return p
            pos += block
        return None

    def _chunk(self, pos: int, length: int, body: bytes) -> None:
        self._end_skip()
        start, end, usize = _chunk_header(body, length) or (0, 0, 0)
        self.last = {"start": start, "end": end, "offset": pos, "length": 9 + length,
                     "usize": usize, "counts": {}, "complete": True}
        self.chunks.append(self.last)
        self.adjacent = True

    def _message_index(self, pos: int, body: bytes) -> None:
        cid, nbytes = struct.unpack_from("<HI", body)
        n = nbytes // 16
        self.index.needed.add(cid)
        if n == 0:
            return
        c = self.last
        if c is not None and (self.adjacent or self._fits(c, body)):
            c["counts"][cid] = c["counts"].get(cid, 0) + n
            return
        if self.skip is None:  # an index whose chunk is gone, and no damage seen before it
            self.skip = (pos, pos, Opcode.CHUNK)
        self.lost[cid] = self.lost.get(cid, 0) + n

    @staticmethod
    def _fits(chunk: dict, body: bytes) -> bool:
        """The index's first entry (log time, offset) lies inside ``chunk``."""
        if len(body) < 22:
            return False
        t, off = struct.unpack_from("<QQ", body, 6)
        return bool(chunk["start"] <= t <= chunk["end"] and off < chunk["usize"])
