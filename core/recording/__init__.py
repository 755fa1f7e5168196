"""Session recordings as MCAP (JSON Schema + JSON messages; Foxglove and ``mcap`` open them).

Log times are Unix-epoch nanoseconds; every message carries ``t``, the controller clock
(s), and :class:`RecordingReader` speaks that clock (``t``, ``time_range``, ``start`` /
``end``, ``seek``) for files of both formats.

One job per module:

* :mod:`core.recording.schemas` — the topics, their JSON Schemas, the format name;
* :mod:`core.recording.messages` — Snapshot / frame / command / event ↔ JSON dicts;
* :mod:`core.recording.writer` — :class:`Recorder`, the crash-safe background writer;
* :mod:`core.recording.index` — the chunk index: the summary, or a header walk that
  steps over damage;
* :mod:`core.recording.reader` — :class:`RecordingReader`, index-based seeking;
* :mod:`core.recording.damage` — :class:`RecordingError` (a file that cannot be read),
  :class:`Problem` and :class:`ReadReport` (what a damaged file lost);
* :mod:`core.recording.localization_input` — a recording → the contract-3 arrays of
  ``rrma-localize``;
* :mod:`core.recording.foxglove` (and ``foxglove_schemas``) — the 3-D state in
  Foxglove's well-known types (transforms, scene, capsule pose, log), encoded by the
  writer thread;
* :mod:`core.recording.mcap_file` — the open file, a complete MCAP file after every
  flush (a footer that moves), so the official readers read a killed session too;
* :mod:`core.recording.recover` — :func:`recover`, ``mcap recover`` in Python.

Everything public is importable from ``core.recording`` itself. Core runs no
subprocess: where the software came from (git commit, …) is the caller's
``provenance`` (``hardware.provenance.source_provenance()``).
"""

from core.recording.damage import Problem, ReadReport, RecordingError
from core.recording.foxglove import FOXGLOVE_SCHEMAS, FOXGLOVE_TOPICS
from core.recording.localization_input import (
    compare_with_logged,
    load_localization_input,
    read_localization_input,
)
from core.recording.messages import (
    frame_from_message,
    frame_message,
    snapshot_from_messages,
    snapshot_messages,
    to_jsonable,
)
from core.recording.reader import RecordedMessage, RecordingReader
from core.recording.recover import recover
from core.recording.schemas import (
    FORMAT,
    PROFILE,
    PROJECT_SCHEMAS,
    PROJECT_TOPICS,
    SCHEMAS,
    SNAPSHOT_TOPICS,
    TOPICS,
)
from core.recording.writer import (
    Recorder,
    default_recording_path,
    software_version,
    world_recording_path,
)

__all__ = [
    "FORMAT",
    "FOXGLOVE_SCHEMAS",
    "FOXGLOVE_TOPICS",
    "PROFILE",
    "PROJECT_SCHEMAS",
    "PROJECT_TOPICS",
    "SCHEMAS",
    "SNAPSHOT_TOPICS",
    "TOPICS",
    "Problem",
    "ReadReport",
    "RecordedMessage",
    "Recorder",
    "RecordingError",
    "RecordingReader",
    "compare_with_logged",
    "default_recording_path",
    "world_recording_path",
    "frame_from_message",
    "frame_message",
    "load_localization_input",
    "read_localization_input",
    "recover",
    "snapshot_from_messages",
    "snapshot_messages",
    "software_version",
    "to_jsonable",
]
