"""Recover a recording whose writer did not finish, as ``mcap recover`` does.

:func:`recover` reads a file with the official ``mcap`` library's stream reader (the
records in file order, chunks decoded) as far as it is readable and writes every schema,
channel, message and metadata record it got into a new, finished MCAP file (summary,
chunk and message indexes, statistics). A file the recorder left after ``kill -9`` is
already complete up to its last flush (:mod:`core.recording.mcap_file`); one cut by
other means (a copy cut short) loses the record where it was cut and what follows.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from core.recording.schemas import PROFILE


def recover(src: str | os.PathLike, dst: str | os.PathLike) -> dict[str, Any]:
    """Copy what ``src`` holds into a finished MCAP file ``dst``; what was copied:
    ``messages``, ``channels``, ``metadata`` and ``stopped`` (why the read ended early,
    or None when the file ended cleanly)."""
    out: dict[str, Any] = {"messages": 0, "channels": 0, "metadata": 0, "stopped": None}
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        w.start(profile=PROFILE, library="rrma-console recover")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for r in StreamReader(f, record_size_limit=1 << 31).records:
                if isinstance(r, Schema) and r.id not in schemas:
                    schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel) and r.id not in channels:
                    channels[r.id] = w.register_channel(
                        r.topic, r.message_encoding, schemas.get(r.schema_id, 0), r.metadata)
                elif isinstance(r, Message) and r.channel_id in channels:
                    w.add_message(channels[r.channel_id], r.log_time, r.data, r.publish_time,
                                  r.sequence)
                    out["messages"] += 1
                elif isinstance(r, Metadata):
                    w.add_metadata(r.name, r.metadata)
                    out["metadata"] += 1
        except Exception as e:  # noqa: BLE001 (damaged or cut bytes raise anything)
            out["stopped"] = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        out["channels"] = len(channels)
        w.finish()
    out["file"] = str(Path(dst))
    return out
