"""The open recording file: an MCAP file that is a complete MCAP file after every flush.

The ``mcap`` writer closes a chunk at every flush, but a killed process leaves no summary
and no footer, and the official readers stop at the missing end: ``make_reader`` reads
garbage as the footer (``RecordLengthLimitExceeded``) and ``NonSeekingReader`` raises at
the end of the stream before it yields anything in log-time order. So
:class:`RollingStream` (the stream the ``mcap`` writer writes to) keeps a small
*trailer* at the end of the file after every flush — a Data End record, a Footer without
a summary, the closing magic — and moves it at the next flush, in two writes:

1. the new records and a new trailer are written *after* the old trailer: a process
   killed during this write leaves the old trailer in place, and every reader stops
   there (what follows it is not reached);
2. the old trailer is overwritten by a padding record of the same size (opcode
   :data:`PAD_OPCODE`, an application record every MCAP reader skips, as the format
   says unknown records must be).

So at any moment the file on disk ends in a footer: ``mcap``'s ``make_reader`` and
``NonSeekingReader`` (and the ``mcap`` CLI, Foxglove) read every message flushed so far,
i.e. all but at most the last ``flush_interval_s``. :meth:`McapFile.finish` writes the
real summary (chunk index, statistics) at the end as usual. The data-section CRC is
not written (0 = "not available": the paddings are not the writer's bytes); every chunk
keeps its CRC.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import CompressionType, IndexType, Writer

from core.recording.messages import dumps_json, metadata_strings

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
#: opcode of the padding records left where a trailer was (0x80–0xFF: application records)
PAD_OPCODE = 0x80
COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


def _trailer() -> bytes:
    b = RecordBuilder()
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    return bytes(b.end()) + MAGIC


TRAILER = _trailer()
#: a padding record exactly as long as the trailer it replaces
PAD = bytes([PAD_OPCODE]) + (len(TRAILER) - 9).to_bytes(8, "little") + bytes(len(TRAILER) - 9)


def _write_at(f: IO[bytes], pos: int, data: bytes) -> None:
    f.seek(pos)
    view = memoryview(data)
    while view:
        n = f.write(view)
        if not n:
            raise OSError("write returned 0 bytes")
        view = view[n:]


class RollingStream:
    """The file-like stream the ``mcap`` writer writes to (module doc): buffers what it
    is given; :meth:`publish` puts it on disk followed by a trailer."""

    def __init__(self, f: IO[bytes]) -> None:
        self.f = f
        self.pos = 0  # where the buffered bytes go
        self.trailer_at: int | None = None
        self.pending = bytearray()

    def write(self, data) -> int:
        self.pending += data
        return len(data)

    def tell(self) -> int:
        return self.pos + len(self.pending)

    def flush(self) -> None:
        """The writer's own flush: nothing (:meth:`publish` writes)."""

    def publish(self, trailer: bool = True) -> int:
        """Write what is buffered (and a trailer) after the current end, then pad the old
        trailer; the file size (bytes)."""
        if not self.pending and trailer and self.trailer_at is not None:
            return self.pos
        data = bytes(self.pending) + (TRAILER if trailer else b"")
        _write_at(self.f, self.pos, data)
        if self.trailer_at is not None:
            _write_at(self.f, self.trailer_at, PAD)
        end = self.pos + len(self.pending)
        self.pending.clear()
        self.trailer_at = end if trailer else None
        self.pos = end + (len(TRAILER) if trailer else 0)
        return self.pos


class McapFile:
    """An open MCAP file: one JSON channel per topic of ``schemas``, the session record
    written and on disk (with a trailer: a complete file). Raises OSError when it cannot
    be written. ``path=None``: no file (:class:`NullFile` is used instead)."""

    def __init__(self, path: Path, compression: str, session: dict, fsync: bool,
                 schemas: dict[str, dict], profile: str = "") -> None:
        self.fsync = fsync
        self.channel_ids: dict[str, int] = {}
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path, "wb", buffering=0)  # noqa: SIM115 (closed by finish or close_quietly)
        self.file: IO[bytes] | None = f
        self.stream = RollingStream(f)
        try:
            self.writer = self._start(compression, session, schemas, profile)
        except BaseException:
            self.close_quietly()
            raise

    def _start(self, compression: str, session: dict, schemas: dict[str, dict],
               profile: str) -> Writer:
        """Header, schemas, channels and the session record, on disk."""
        w = Writer(
            self.stream,  # type: ignore[arg-type]  # a file-like stream
            chunk_size=64 * 1024 * 1024,  # chunks are closed by the flush timer
            compression=COMPRESSION[compression],
            index_types=IndexType.ALL,
            enable_data_crcs=False,
        )
        w.start(profile=profile, library=f"rrma-console/{session['software_version']}")
        for topic, schema in schemas.items():
            sid = w.register_schema(
                name=schema["title"], encoding="jsonschema", data=dumps_json(schema)
            )
            self.channel_ids[topic] = w.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        w.add_metadata("rrma.session", metadata_strings(session))
        self.stream.publish()
        return w

    def _open_file(self) -> IO[bytes]:
        if self.file is None:
            raise OSError("recording file already closed")
        return self.file

    def add(self, topic: str, log_time_ns: int, data: bytes, sequence: int,
            publish_time_ns: int) -> None:
        self.writer.add_message(
            channel_id=self.channel_ids[topic], log_time=log_time_ns, data=data,
            publish_time=publish_time_ns, sequence=sequence & 0xFFFFFFFF,
        )

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def flush(self) -> int:
        """Close the chunk in progress and put it on disk with a trailer (``fsync``: to
        the disk itself); the file size (bytes)."""
        f = self._open_file()
        self.writer.flush()
        size = self.stream.publish()
        if self.fsync:
            os.fsync(f.fileno())
        return size

    def finish(self) -> int:
        """Write the summary and index and close the file; the file size (bytes)."""
        f = self._open_file()
        self.writer.finish()
        size = self.stream.publish(trailer=False)
        if self.fsync:
            os.fsync(f.fileno())
        f.close()
        self.file = None
        return size

    def close_quietly(self) -> None:
        if self.file is not None:
            try:
                self.file.close()
            except OSError:
                pass
            self.file = None


class NullFile:
    """No file: a recorder that only feeds its taps (e.g. the live Foxglove view of a
    session that is not recorded)."""

    def add(self, topic: str, log_time_ns: int, data: bytes, sequence: int,
            publish_time_ns: int) -> None:
        pass

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        pass

    def flush(self) -> int:
        return 0

    def finish(self) -> int:
        return 0

    def close_quietly(self) -> None:
        pass
