"""Recordings (core.recording): round trip, schemas, crash safety, write failures, seeking."""

from __future__ import annotations

import ast
import dataclasses
import errno
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for
from helpers_recording import (
    assert_autopilot_equal,
    assert_forces_equal,
    assert_snapshot_equal,
    make_autopilot,
    make_forces,
    make_frame,
    make_recorded_snapshot,
    record_session,
)

from core.control_types import Command, CommandKind, ForceSplit
from core.layout import grid_positions
from core.recording import (
    FORMAT,
    PROJECT_TOPICS,
    SCHEMAS,
    SNAPSHOT_TOPICS,
    TOPICS,
    Recorder,
    RecordingReader,
    default_recording_path,
    load_localization_input,
    snapshot_from_messages,
    snapshot_messages,
)
from core.schedules import Mode, ScheduleParams
from core.types import MagFrame, SimTruth

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------- tests


def test_round_trip_every_topic(tmp_path):
    path = tmp_path / "s.mcap"
    frames, snaps = record_session(path)
    with RecordingReader(path) as rd:
        assert rd.indexed and not rd.truncated
        assert set(rd.topics) == set(TOPICS)
        assert rd.time_range == (0.0, pytest.approx(0.59))
        counts = rd.message_counts()
        for topic in ("/array/frame", *SNAPSHOT_TOPICS):
            assert counts[topic] == len(frames), topic
        # raw frames: bit-exact (JSON float repr round-trips float64)
        got = list(rd.frames())
        assert [f.seq for f in got] == [f.seq for f in frames]
        for a, b in zip(frames, got, strict=True):
            assert a.t == b.t
            assert np.array_equal(a.readings, b.readings)
            assert np.array_equal(a.valid, b.valid)
        got_s = list(rd.snapshots())
        assert len(got_s) == len(snaps)
        for a, b in zip(snaps, got_s, strict=True):
            assert_snapshot_equal(a, b)
        ops = [m.data for m in rd.iter("/operator")]
        assert ops == [{"t": 0.1, "kind": "set_params",
                        "params": {"alpha": 0.2, "mode": "CRMA"}, "client": "ws:client-7"}]
        events = [m.data for m in rd.iter("/events")]
        kinds = [e["kind"] for e in events]
        # state changes and new faults are derived from the snapshots
        assert kinds.count("state") == 2 and kinds.count("fault") == 1 and "note" in kinds
        fault = next(e for e in events if e["kind"] == "fault")
        assert fault["t"] == pytest.approx(0.40) and fault["data"]["faults"] == [
            "arm: protective stop"]
        layout = rd.layout()
        assert np.array_equal(layout["sensor_positions"], grid_positions())
        assert layout["capsule_moment"] == 0.93
        md = rd.metadata
        assert md["rrma.session"]["format"] == FORMAT == "rrma-recording/2"
        assert md["rrma.session"]["software_version"] not in ("", "unknown")
        assert md["rrma.session"]["operator"] == "test"
        assert rd.config == {"world": {"tube": "colon155", "seed": 3}, "alpha_deg": 10.0}
        assert int(md["rrma.session_end"]["frames"]) == len(frames)


def test_readable_by_the_mcap_library(tmp_path):
    """Foxglove/mcap tooling view: JSON encoding, jsonschema schemas, decodable messages."""
    from mcap.reader import make_reader

    path = tmp_path / "s.mcap"
    record_session(path, n=20)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count > 0
        n = 0
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            json.loads(message.data)
            n += 1
        assert n == summary.statistics.message_count


def _check(value, schema: dict, where: str) -> None:
    """A small JSON Schema subset validator (type, properties, required, items, enum, sizes)."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        py = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
        ok = False
        for t in types:
            if t == "number":
                ok |= isinstance(value, int | float) and not isinstance(value, bool)
            elif t == "integer":
                ok |= isinstance(value, int) and not isinstance(value, bool)
            else:
                ok |= isinstance(value, py[t])
        assert ok, f"{where}: {value!r} is not {types}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        for k in schema.get("required", ()):
            assert k in value, f"{where}: required {k!r} missing"
        for k, sub in schema.get("properties", {}).items():
            if k in value:
                _check(value[k], sub, f"{where}.{k}")
        if schema.get("additionalProperties") is False:
            extra = set(value) - set(schema.get("properties", {}))
            assert not extra, f"{where}: unexpected {extra}"
    if isinstance(value, list):
        if "minItems" in schema:
            assert len(value) >= schema["minItems"], where
        if "maxItems" in schema:
            assert len(value) <= schema["maxItems"], where
        if "items" in schema:
            for i, v in enumerate(value):
                _check(v, schema["items"], f"{where}[{i}]")


def test_schemas_are_json_schema_and_messages_conform(tmp_path):
    path = tmp_path / "s.mcap"
    record_session(path, n=50)
    with RecordingReader(path) as rd:
        seen = set()
        for topic in rd.topics:
            schema = rd.schema(topic)
            assert schema == SCHEMAS[topic]
            assert schema["$schema"].startswith("https://json-schema.org/")
            assert schema["type"] == "object" and isinstance(schema["properties"], dict)
            assert set(schema["required"]) <= set(schema["properties"])
        for m in rd.iter():
            _check(m.data, SCHEMAS[m.topic], m.topic)
            # log time agrees with the t the message carries
            if "t" in m.data:
                assert m.data["t"] == pytest.approx(m.t, abs=1e-9)
            seen.add(m.topic)
        assert seen == set(TOPICS)


def test_snapshot_split_is_invertible():
    for k in (0, 3, 4, 41):
        s = make_recorded_snapshot(k)
        msgs = dict(snapshot_messages(s))
        json.dumps(msgs, allow_nan=False)
        assert_snapshot_equal(s, snapshot_from_messages(msgs))


#: the /sim/truth message's keys (and order) since the first simulated session
TRUTH_KEYS = [
    "t", "capsule_position", "capsule_axis", "capsule_moment_dir", "s_m", "progress",
    "speed_m_s", "lateral_offset_m", "lateral_speed_m_s", "yaw_rad", "yaw_rate_rad_s",
    "roll_rad", "roll_rate_rad_s", "twist_rad", "twist_rate_rad_s", "peak_twist_rad",
    "twist_limit_exceeded", "normal_force_N", "normal_bottom_N", "normal_top_N",
    "normal_side_N", "twist_constriction_N", "friction_N", "friction_axial_N", "film_axial_N",
    "nose_force_N", "friction_torque_N_m", "slip_m_s", "env_resistance_N", "magnetic_force_N",
    "magnetic_force_axial_N", "magnetic_torque_axial_N_m", "magnetic_torque_yaw_N_m",
    "pole_slips", "lag_rad", "lumen_radius_m", "synchronous", "finished",
    # issue 23: the twisted wall (added: an older recording reads False / NaN)
    "torn", "wall_fibre_strain", "wall_torque_N_m", "twist_slip_rad", "bench_torque_N_m",
    # the tube sliding sideways on its bench
    "bench_offset_m", "bench_lateral_N",
]


def test_a_recording_gives_back_the_worlds_truth(tmp_path):
    """The simulated world's SimTruth, recorded with its snapshot, reads back as an equal
    SimTruth (NaN as null and back); the /sim/truth message keeps the recorded keys, in
    their order, with the world's time as its t."""
    from hardware.sim.world import OpenLoop, SimWorld

    world = SimWorld("colon155", seed=1, sensors=False)
    loop = OpenLoop(world, ScheduleParams(mode=Mode.RRMA))
    path, truths = tmp_path / "truth.mcap", []
    with Recorder(path) as rec:
        for k in range(30):
            loop.tick()
            tr = world.truth()
            if k == 7:  # a quantity the world could not compute reads back as NaN
                tr = dataclasses.replace(tr, lag_rad=math.nan,
                                         magnetic_force_N=[0.0, math.nan, 0.0])
            truths.append(tr)
            rec.write_snapshot(dataclasses.replace(make_recorded_snapshot(k), truth=tr))
    with RecordingReader(path) as rd:
        got = [s.truth for s in rd.snapshots()]
        msgs = [m.data for m in rd.iter("/sim/truth")]
    assert got == truths and all(isinstance(t, SimTruth) for t in got)
    assert np.isnan(got[7].lag_rad) and np.isnan(got[7].magnetic_force_N[1])
    assert [list(m) for m in msgs] == [["t", "tick", *TRUTH_KEYS[1:]]] * 30
    assert [m["t"] for m in msgs] == [t.t_s for t in truths]
    assert msgs[7]["lag_rad"] is None and msgs[3]["pole_slips"] == truths[3].pole_slip_count
    assert msgs[3]["capsule_position"] == truths[3].capsule_position_m.tolist()


def test_a_truth_from_an_older_recording_fills_what_it_lacks():
    """A /sim/truth message from before a field existed: the missing numbers read as NaN,
    flags as False, the slips as 0; keys no field has are ignored."""
    tr = SimTruth.from_record({"t": 1.5, "tick": 150, "capsule_position": [0.0, 0.01, 0.08],
                               "s_m": 0.05, "twist_deg": 3.0, "finished": True})
    assert tr.t_s == 1.5 and tr.s_m == 0.05 and tr.finished and not tr.synchronous
    np.testing.assert_array_equal(tr.capsule_position_m, [0.0, 0.01, 0.08])
    assert np.isnan(tr.normal_side_N) and np.isnan(tr.capsule_axis_dir).all()
    assert tr.pole_slip_count == 0
    assert list(tr.to_record()) == TRUTH_KEYS


def test_typed_forces_and_autopilot_are_recorded_in_their_json_form_as_before():
    """Snapshot.forces (ForceSplit) and .autopilot (AutopilotStatus) are recorded exactly
    as the dicts they replaced were: the same keys in the same order, the autopilot's
    speed in mm/s, its decision times in ms, its log as [t, text] pairs."""
    k = 41
    s = make_recorded_snapshot(k)
    state = dict(snapshot_messages(s))["/controller/state"]
    f = make_forces(k)
    assert list(state["forces"]) == ["f_p", "f_l", "f_r", "theta_ax"]
    assert state["forces"] == {"f_p": f.f_p.tolist(), "f_l": f.f_l.tolist(),
                               "f_r": f.f_r.tolist(), "theta_ax": f.theta_ax}
    a = make_autopilot(k)
    legacy = {  # Autopilot.status() as it was: the dict the snapshot carried
        "log": [[e.t, e.text] for e in a.log], "events": a.events, "phase": a.phase.value,
        "frozen": list(a.frozen), "ranges": {n: list(r) for n, r in a.ranges.items()},
        "speed_mm_s": a.speed_m_s * 1e3, "probe": a.probe, "recovery_step": a.recovery_step,
        "pole_slips": a.pole_slips, "relaxed": a.relaxed,
        "operator_requests": a.operator_requests, "changes": a.changes,
        "decision_ms_mean": a.decision_s_mean * 1e3, "decision_ms_max": a.decision_s_max * 1e3,
        "decision_ticks": a.decision_ticks,
        "decision_ticks_over_0_1ms": a.decision_ticks_over_0_1ms}
    assert list(state["autopilot"]) == list(legacy) and state["autopilot"] == legacy
    # none: {} and null as before; a θ_ax not known is left out, not null
    early = dict(snapshot_messages(make_recorded_snapshot(0)))["/controller/state"]
    assert early["forces"] == {} and early["autopilot"] is None
    fourth = dict(snapshot_messages(make_recorded_snapshot(4)))["/controller/state"]
    assert "theta_ax" not in fourth["forces"]
    json.dumps(state, allow_nan=False)


def test_a_recording_read_back_builds_the_same_typed_records_and_rewrites_the_same(
        tmp_path):
    path = tmp_path / "typed.mcap"
    _frames, snaps = record_session(path)
    with RecordingReader(path) as rd:
        back = list(rd.snapshots())
    assert len(back) == len(snaps)
    assert any(b.forces is None for b in back) and any(b.autopilot for b in back)
    for a, b in zip(snaps, back, strict=True):
        assert b.forces is None or isinstance(b.forces, ForceSplit)
        assert_forces_equal(a.forces, b.forces)
        assert_autopilot_equal(a.autopilot, b.autopilot)
        # written again, a read-back snapshot is the same JSON, to the last digit
        assert (dict(snapshot_messages(b))["/controller/state"]
                == dict(snapshot_messages(a))["/controller/state"])
    # an older recording's autopilot without the keys added since reads as none
    state = dict(snapshot_messages(snaps[30]))
    del state["/controller/state"]["autopilot"]["relaxed"]
    del state["/controller/state"]["autopilot"]["decision_ms_max"]
    st = snapshot_from_messages(state).autopilot
    assert st is not None and st.relaxed == 0 and math.isnan(st.decision_s_max)


def test_non_finite_values_become_null_and_come_back_as_nan(tmp_path):
    path = tmp_path / "nan.mcap"
    r = np.zeros((80, 3))
    r[5, 1] = np.nan
    with Recorder(path) as rec:
        rec.write_frame(MagFrame(seq=0, t=0.0, readings=r, valid=np.ones(80, bool)))
    with RecordingReader(path) as rd:
        (f,) = list(rd.frames())
    assert np.isnan(f.readings[5, 1]) and np.count_nonzero(np.isnan(f.readings)) == 1


def test_seek_matches_a_linear_scan(tmp_path):
    path = tmp_path / "long.mcap"
    # a short flush interval gives many chunks, so seeking has to pick the right one
    _, snaps = record_session(path, n=120, flush_interval_s=0.02)
    with RecordingReader(path) as rd:
        for t in (0.0, 0.005, 0.25, 0.3333, 1.19, 5.0):
            s = rd.seek(t)
            expected = next((x for x in snaps if x.t >= t - 1e-12), None)
            if expected is None:
                assert s is None
            else:
                assert s is not None and s.tick == expected.tick
        window = list(rd.iter("/array/frame", start=0.2, end=0.5))
        assert [m.data["seq"] for m in window] == list(range(20, 50))


def test_truncated_file_reads_up_to_the_cut(tmp_path):
    path = tmp_path / "full.mcap"
    frames, _ = record_session(path, n=100, flush_interval_s=0.05)
    size = path.stat().st_size
    # the number of frames readable must never decrease as the cut moves later
    last = 0
    for cut in np.linspace(200, size - 1, 25).astype(int):
        cut_path = tmp_path / f"cut{cut}.mcap"
        with open(path, "rb") as src, open(cut_path, "wb") as dst:
            dst.write(src.read(int(cut)))
        with RecordingReader(cut_path) as rd:
            assert not rd.indexed
            seqs = [f.seq for f in rd.frames()]
        assert seqs == list(range(len(seqs)))  # in order, from the start, no gaps
        assert len(seqs) >= last
        last = len(seqs)
    assert last == len(frames)


# ----------------------------------------------------------------- damaged files


def _chunks_in_file_order(path: Path) -> list:
    with RecordingReader(path) as rd:
        return sorted(rd._chunks, key=lambda c: c.offset)


def _flipped(src: Path, dst: Path, *offsets: int) -> Path:
    data = bytearray(src.read_bytes())
    for off in offsets:
        data[off] ^= 0x20
    dst.write_bytes(bytes(data))
    return dst


def _read_all(path: Path):
    with RecordingReader(path) as rd:
        frames = list(rd.frames())
        return frames, rd.report(len(frames)), rd.indexed


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    """100 frames and snapshots in 10 chunks (a flush every 10 ticks)."""
    path = tmp_path_factory.mktemp("damage") / "s.mcap"
    rng = np.random.default_rng(2)
    frames = [make_frame(k, rng) for k in range(100)]
    with Recorder(path) as rec:
        rec.write_layout(grid_positions(), capsule_moment=0.93)
        for k, f in enumerate(frames):
            rec.write_frame(f)
            rec.write_snapshot(make_recorded_snapshot(k))
            if k % 10 == 9 and k < 99:  # the last chunk: closing flushes it (with the
                rec.flush()                 # log line that the recording ended)
    chunks = _chunks_in_file_order(path)
    assert len(chunks) == 10
    return path, frames, chunks


def test_a_damaged_chunk_is_counted_and_the_rest_is_read(chunked, tmp_path):
    path, frames, chunks = chunked
    bad = chunks[2]
    summary_at = path.stat().st_size - 200  # inside the summary: its CRC fails too
    for offsets, indexed in (((bad.offset + bad.length // 2,), True),
                             ((bad.offset + bad.length // 2, summary_at), False)):
        got, report, was_indexed = _read_all(_flipped(path, tmp_path / "x.mcap", *offsets))
        assert was_indexed is indexed
        seqs = [f.seq for f in got]
        assert 0 < report.unreadable < len(frames) and not report.unknown
        assert len(got) + report.unreadable == len(frames)
        for f in got:  # what is read is what was written
            assert np.array_equal(f.readings, frames[f.seq].readings)
        assert seqs == sorted(seqs) and seqs[0] == 0 and seqs[-1] == len(frames) - 1
        (problem,) = report.problems
        assert problem.where.startswith(f"chunk 3/{len(chunks)} (t ")
        assert str(tmp_path / "x.mcap") in (report.text() or "")


def test_a_damaged_summary_is_not_trusted_and_nothing_is_lost(chunked, tmp_path):
    path, frames, _ = chunked
    size = path.stat().st_size
    for off in (size - 40, size - 300, size - 2000):  # footer, chunk index, statistics…
        got, report, indexed = _read_all(_flipped(path, tmp_path / "s.mcap", off))
        assert not indexed and not report.lossy
        assert [f.seq for f in got] == list(range(len(frames)))


def test_the_header_walk_steps_over_a_damaged_record(chunked, tmp_path):
    """No summary (writer killed) and a chunk whose header is damaged: the walk resyncs on
    the next record, and the damaged chunk's message indexes count what it held."""
    path, frames, chunks = chunked
    cut = chunks[-1].offset  # a crashed writer: no summary
    bad = chunks[1]
    # its record length, start time (after its end), compression name, data length
    for field in (1, 9 + 7, 9 + 36, 9 + 40):
        data = bytearray(path.read_bytes()[:cut])
        data[bad.offset + field] ^= 0x40
        (tmp_path / "w.mcap").write_bytes(bytes(data))
        got, report, indexed = _read_all(tmp_path / "w.mcap")
        assert not indexed
        assert not report.unknown and report.unreadable > 0
        with RecordingReader(path) as rd:
            before_cut = sum(1 for f in rd.frames()
                             if rd.log_time_offset_ns + round(f.t * 1e9) < chunks[-1].start_ns)
        assert len(got) + report.unreadable == before_cut
        assert any(p.where.startswith("bytes ") for p in report.problems), report.problems


@pytest.mark.parametrize("content, words", [
    (b"", "empty file"),
    (b"PK\x03\x04 a zip file", "not an MCAP file"),
])
def test_a_file_that_is_not_a_recording_is_a_recording_error(tmp_path, content, words):
    from core.recording import RecordingError

    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    with pytest.raises(RecordingError, match=words) as info:
        RecordingReader(bad)
    assert isinstance(info.value, ValueError) and info.value.path == bad
    assert str(info.value).startswith(f"{bad}: ")
    with pytest.raises(RecordingError, match="cannot open"):
        RecordingReader(tmp_path)  # a folder


def test_the_localization_input_of_a_damaged_recording_has_gaps_not_garbage(chunked,
                                                                           tmp_path):
    from core.recording import RecordingError, read_localization_input

    path, frames, chunks = chunked
    bad = chunks[2]
    x = _flipped(path, tmp_path / "x.mcap", bad.offset + bad.length // 2)
    arrays, report = read_localization_input(x)
    assert report.unreadable > 0 and len(arrays["seq"]) + report.unreadable == len(frames)
    for k, seq in enumerate(arrays["seq"]):
        assert np.array_equal(arrays["readings"][k], frames[seq].readings)
    # the first chunk holds the layout: without it the sensor positions are unknown
    first = chunks[0]
    y = _flipped(path, tmp_path / "y.mcap", first.offset + first.length // 2)
    with pytest.raises(RecordingError, match="/array/layout message is unreadable"):
        load_localization_input(y)


_CHILD = r"""
import sys, time
import numpy as np
from core.recording import Recorder
from core.types import MagFrame
from bench.recording import SyntheticSession
rec = Recorder(sys.argv[1])
session = SyntheticSession()
rng = np.random.default_rng(0)
period = 0.01
t0 = time.monotonic()
k = 0
print("ready", t0, flush=True)
while True:
    deadline = t0 + k * period
    now = time.monotonic()
    if deadline > now:
        time.sleep(deadline - now)
    rec.write_frame(MagFrame(seq=k, t=k * period, readings=rng.normal(0, 4e-5, (80, 3)),
                             valid=np.ones(80, bool)))
    rec.write_snapshot(session.tick(k)[1])  # snapshots: the Foxglove views are written too
    st = rec.stats()  # frames put in a chunk by the writer, then flushes done (in order)
    print(k, time.monotonic(), st["frames"], st["flushes"], flush=True)
    k += 1
"""


def _on_disk_by_then(lines: list[tuple[int, float, int, int]]) -> int:
    """How many frames (the first ones) a flush has put on disk by the last of the child's
    lines ``(k, time, frames written, flushes)``: a line's frames, read before its flush
    count F, were written before flush F + 1 began (one writer thread), so a later line
    that counts F + 1 flushes has them on disk."""
    last = lines[-1][3] if lines else 0
    return max((w for _k, _t, w, f in lines if f < last), default=0)


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkill_mid_session_loses_at_most_the_last_second(tmp_path):
    """What the periodic flushes (every second) put on disk survives a SIGKILL: the
    child reports its writer's frames and flushes, the kill comes once flushes have put a
    second of frames on disk, and every frame flushed by then is read back; how long
    before the kill the oldest lost frame was handed over is printed."""
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
    )
    lines: list[str] = []
    ready = threading.Event()

    def reported() -> list[tuple[int, float, int, int]]:
        """The child's complete frame lines (the kill may cut the last one)."""
        done = [ln.split() for ln in list(lines[1:]) if ln.endswith("\n")]
        return [(int(k), float(t), int(w), int(f)) for k, t, w, f in
                (x for x in done if len(x) == 4)]

    def pump():
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("ready"):
                ready.set()

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    try:
        assert ready.wait(60), proc.stderr.read() if proc.poll() is not None else "no start"
        t_ready = float(lines[0].split()[1])
        # until flushes have put a second of frames on disk (1 to 2 s at full speed)
        wait_for(lambda: _on_disk_by_then(reported()) >= 100 or proc.poll() is not None, 60,
                 "a second flush of the session's frames")
        assert proc.poll() is None, proc.stderr.read()
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        th.join(5)
        proc.stdout.close()
        proc.stderr.close()
    submitted = reported()
    flushed = _on_disk_by_then(submitted)
    with RecordingReader(path) as rd:
        assert not rd.indexed  # no summary: the writer never finished
        seqs = [f.seq for f in rd.frames()]
        assert not rd.report(len(seqs)).lossy  # it ends in a footer: nothing is cut
    assert seqs == list(range(len(seqs))), "frames out of order or missing"
    # every frame a flush put on disk before the kill is there …
    assert len(seqs) >= flushed >= 100
    # … and nothing the child had not handed over (it may have handed over one more than
    # it reported: the kill can fall between a write and its line)
    assert len(seqs) <= len(submitted) + 1
    lost = [t for k, t, _w, _f in submitted if k >= len(seqs)]
    print(f"killed {t_kill - t_ready:.2f} s into the session: {len(seqs)} of "
          f"{len(submitted)} frames on disk, the oldest lost one handed over "
          f"{t_kill - min(lost, default=t_kill):.2f} s before the kill")
    _official_readers_read_the_killed_file(path, seqs, tmp_path / "recovered.mcap")


def _official_readers_read_the_killed_file(path: Path, seqs: list[int], out: Path) -> None:
    """The mcap library's readers (seeking and not, in log-time order, CRCs checked) read
    the same frames as ours, the Foxglove views among the rest, and ``recover`` (what
    ``mcap recover`` does) makes a finished, indexed file of it."""
    from mcap.reader import NonSeekingReader, make_reader

    from core.recording import recover

    for make in (lambda f: NonSeekingReader(f, validate_crcs=True), make_reader):
        with open(path, "rb") as f:
            got = [(c.topic, json.loads(m.data)) for _s, c, m in make(f).iter_messages()]
        assert [d["seq"] for topic, d in got if topic == "/array/frame"] == seqs
        topics = {topic for topic, _d in got}
        assert {"/foxglove/tf", "/foxglove/scene", "/foxglove/log"} <= topics
    info = recover(path, out)
    assert info["stopped"] is None and info["messages"] == len(got)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary.statistics.message_count == len(got) and summary.chunk_indexes
    with RecordingReader(out) as rd:
        assert rd.indexed and [f.seq for f in rd.frames()] == seqs


def test_unwritable_folder_sets_error_and_never_raises(tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the recordings folder should be")
    errors: list[str] = []
    rec = Recorder(blocker / "sub" / "s.mcap", on_error=errors.append)
    assert rec.error is not None and str(blocker) in rec.error
    assert errors == [rec.error]
    rng = np.random.default_rng(0)
    # the control loop keeps calling; nothing raises, nothing is queued
    for k in range(50):
        assert rec.write_frame(make_frame(k, rng)) is False
        assert rec.write_snapshot(make_recorded_snapshot(k)) is False
    assert rec.write_event("x", {}) is False
    st = rec.close()
    assert rec.close() == st  # idempotent
    assert st["messages"] == 0 and st["error"] == rec.error


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_disk_full_stops_recording_without_raising():
    errors: list[str] = []
    rec = Recorder("/dev/full", on_error=errors.append, flush_interval_s=0.05)
    rng = np.random.default_rng(0)
    deadline = time.monotonic() + 20
    k = 0
    while rec.error is None and time.monotonic() < deadline:
        rec.write_frame(make_frame(k, rng))
        rec.write_snapshot(make_recorded_snapshot(k))
        k += 1
        time.sleep(0.001)
    assert rec.error is not None and "No space left" in rec.error
    assert len(errors) == 1
    assert rec.write_frame(make_frame(k, rng)) is False
    rec.close()
    rec.close()


class _DiskThatFills:
    """A recording file whose writes fail with ENOSPC once ``full`` is set (what a disk that
    fills up mid-session does); everything else is the real file."""

    def __init__(self, f) -> None:
        self._f = f
        self.full = threading.Event()
        self.refused = 0  # writes failed since ``full``

    def write(self, data) -> int:
        if self.full.is_set():
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_disk_full_mid_session_is_reported_within_one_flush_interval(tmp_path, monkeypatch):
    import core.recording.mcap_file as writer

    disks: list[_DiskThatFills] = []

    def open_filling(*args, **kwargs):
        disks.append(_DiskThatFills(open(*args, **kwargs)))  # noqa: SIM115 (the recorder closes)
        return disks[-1]

    monkeypatch.setattr(writer, "open", open_filling, raising=False)
    called: list[tuple[float, str, str | None, str, int]] = []
    rec: Recorder | None = None

    def on_error(text: str) -> None:
        called.append((time.monotonic(), text, rec.error if rec else None,
                       threading.current_thread().name, disks[0].refused))

    rec = Recorder(tmp_path / "full.mcap", on_error=on_error)  # default: flush every 1 s
    assert rec.flush_interval_s == 1.0 and rec.error is None
    rng = np.random.default_rng(0)
    t_full = None
    t0 = time.monotonic()
    k = 0
    while not called and time.monotonic() < t0 + 60:  # a 100 Hz loop (the cap: a hang)
        if t_full is None and time.monotonic() > t0 + 0.7:  # the disk fills up mid-chunk
            disks[0].full.set()
            t_full = time.monotonic()
        rec.write_frame(make_frame(k, rng))
        rec.write_snapshot(make_recorded_snapshot(k))
        k += 1
        time.sleep(0.01)
    assert called and t_full is not None, "on_error never called"
    (t_called, text, error_then, thread, refused), = called
    # the file is written at the flushes only (every flush_interval_s): the first write
    # refused, at the first flush after the disk filled, is the one reported
    assert refused == 1
    print(f"on_error {t_called - t_full:.2f} s after the disk filled")
    assert "No space left" in text and error_then == text == rec.error  # set at the same time
    assert thread == "rrma-recorder"  # from the writer thread, not the caller's next write
    assert rec.write_frame(make_frame(k, rng)) is False
    assert rec.close()["error"] == text and len(called) == 1


def test_queue_full_counts_every_dropped_message(tmp_path):
    path = tmp_path / "q.mcap"
    rec = Recorder(path, queue_size=4)
    rng = np.random.default_rng(0)
    frames = [make_frame(k, rng) for k in range(300)]
    accepted = [rec.write_frame(f) for f in frames]
    st = rec.close()
    with RecordingReader(path) as rd:
        seqs = [f.seq for f in rd.frames()]
    assert st["dropped"] == accepted.count(False)
    assert len(seqs) == accepted.count(True) == st["frames"]
    assert seqs == [f.seq for f, ok in zip(frames, accepted, strict=True) if ok]
    assert st["queue_high_water"] <= 4


def test_stats_report_size_and_rate(tmp_path):
    path = tmp_path / "s.mcap"
    rec = Recorder(path)
    rng = np.random.default_rng(0)
    for k in range(200):
        rec.write_frame(make_frame(k, rng))
    st = rec.close()
    assert st["bytes"] == path.stat().st_size
    assert st["duration_s"] == pytest.approx(1.99)
    assert st["mb_per_min"] == pytest.approx(st["bytes"] / 1e6 / (1.99 / 60))
    assert st["frames"] == 200 and st["dropped"] == 0


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(ValueError, match="flush_interval_s"):
        Recorder(tmp_path / "a.mcap", flush_interval_s=0)
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path / "a.mcap", compression="gzip")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        RecordingReader(bad)
    with pytest.raises(ValueError, match="cannot open"):
        RecordingReader(tmp_path / "missing.mcap")


def test_default_recording_path_is_unique(tmp_path):
    a = default_recording_path(tmp_path, prefix="run")
    a.write_bytes(b"")
    b = default_recording_path(tmp_path, prefix="run")
    assert a != b and a.parent == tmp_path and a.name.startswith("run-") and a.suffix == ".mcap"


def test_a_simulated_session_records_and_relocalizes_identically(tmp_path):
    """Controller + simulated world + attach_recorder (the production wiring); offline
    re-localization of the
    recorded raw frames (rrma-localize on the .mcap) reproduces the logged estimates."""
    config_mod = pytest.importorskip("hardware.config")
    localize = pytest.importorskip("core.cli.localize")
    from hardware.system import attach_recorder, build_system

    path = tmp_path / "sim.mcap"
    cfg = config_mod.load_config(None)
    with build_system(cfg, runner="fast") as system:
        ctl = system.controller
        rec = attach_recorder(system, Recorder(path))
        rec.write_config(cfg)
        ctl.submit(Command(CommandKind.START, client="pytest"))
        snaps = [system.runner.step() for _ in range(150)]
        st = rec.close()
    assert st["dropped"] == 0 and st["error"] is None
    with RecordingReader(path) as rd:
        assert [s.tick for s in rd.snapshots()] == [s.tick for s in snaps]
        assert [m.data["client"] for m in rd.iter("/operator")] == ["pytest"]
        layout = rd.layout()
        assert layout["background"] is not None and layout["capsule_moment"] > 0
        assert "rrma.controller_config" in rd.metadata and rd.config is not None
        n_frames = len(list(rd.frames()))
    assert n_frames > 100  # every localized frame (frames before the first feedback are not)
    out = tmp_path / "reloc.json"
    assert localize.main([str(path), "--json", str(out), "--no-progress"]) == 0
    cmp = json.loads(out.read_text())["logged_comparison"]
    assert cmp["frames_compared"] > 100
    # same raw frames, same algorithm: agreement far below the localization error (mm);
    # not bit-exact because the CLI builds its Localizer from contract-3 keys only
    assert cmp["position_diff_median_mm"] < 0.5
    assert cmp["moment_dir_diff_median_deg"] < 1.0


def test_recording_benchmark_reports_its_numbers(tmp_path, capsys):
    from bench.cli import main as bench

    out = tmp_path / "bench.json"
    assert bench(["recording", "--minutes", "0.02", "--paced-seconds", "0.3",
                  "--replay-minutes", "0.02", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    th = res["throughput"]
    assert th["ticks"] == 120 and th["dropped"] == 0 and th["messages"] >= 120 * 8
    assert th["mb_per_session_minute"] == pytest.approx(th["file_mb"] / 0.02)
    paced = res["paced_100hz"]
    assert paced["frames_missing"] == 0 and paced["in_order_no_gaps"]
    assert res["replay"]["finished"]["indexed"] is True
    assert res["replay"]["crashed_90pct"]["indexed"] is False
    assert res["replay"]["finished"]["snapshot_t"] >= res["replay"]["finished"]["duration_s"] / 2
    assert bench(["recording", "--minutes", "-1"]) == 2
    assert "--minutes" in capsys.readouterr().err


def test_messages_before_any_data_take_the_first_data_time(tmp_path):
    """A real array's clock does not start at 0: layout/config/commands written before the
    first frame must not stretch the recording back to t = 0."""
    path = tmp_path / "clock.mcap"
    rng = np.random.default_rng(0)
    with Recorder(path) as rec:
        rec.write_layout(grid_positions())
        rec.write_command(Command(CommandKind.START, client="early"))
        rec.write_event("note", {"x": 1})
        for k in range(5):
            f = make_frame(k, rng)
            rec.write_frame(MagFrame(seq=k, t=1000.0 + f.t, readings=f.readings, valid=f.valid))
    with RecordingReader(path) as rd:
        assert rd.time_range == (1000.0, pytest.approx(1000.04))
        first = list(rd.iter(PROJECT_TOPICS, end=1000.001))
        assert [m.topic for m in first] == ["/array/layout", "/operator", "/events",
                                            "/array/frame"]
        assert all(m.data["t"] == 1000.0 for m in first)
    # no data at all: they are kept, at t = 0
    empty = tmp_path / "empty.mcap"
    with Recorder(empty) as rec:
        rec.write_event("note", {})
    with RecordingReader(empty) as rd:
        assert [m.data["t"] for m in rd.iter("/events")] == [0.0]


def test_a_message_that_cannot_be_encoded_is_skipped_not_fatal(tmp_path):
    path = tmp_path / "bad.mcap"
    rng = np.random.default_rng(0)
    with Recorder(path) as rec:
        rec.write_frame(make_frame(0, rng))
        rec.write_snapshot("not a snapshot")  # a caller bug: must not end the recording
        rec.write_frame(make_frame(1, rng))
        rec.flush()
    st = rec.stats()
    assert st["error"] is None and st["skipped_bad"] == 1 and st["frames"] == 2
    with RecordingReader(path) as rd:
        assert [f.seq for f in rd.frames()] == [0, 1]
        (ev,) = [m.data for m in rd.iter("/events")]
        assert ev["kind"] == "recorder" and "skipped" in ev["data"]["error"]


def test_provenance_is_recorded_in_the_session_metadata(tmp_path):
    path = tmp_path / "prov.mcap"
    with Recorder(path, metadata={"tool": "pytest"}, provenance={"git_commit": "abc"}) as rec:
        rec.write_event("note", {})
    with RecordingReader(path) as rd:
        session = rd.metadata["rrma.session"]
    assert session["git_commit"] == "abc"
    assert session["tool"] == "pytest" and session["format"] == FORMAT
    assert session["software_version"] not in ("", "unknown") and session["started_utc"]


def test_without_provenance_only_what_core_knows_is_recorded(tmp_path):
    path = tmp_path / "noprov.mcap"
    with Recorder(path) as rec:
        rec.write_event("note", {})
    with RecordingReader(path) as rd:
        session = rd.metadata["rrma.session"]
    assert "git_commit" not in session
    assert session["software_version"] not in ("", "unknown") and session["started_utc"]


def test_core_recording_runs_no_subprocess():
    """Core starts no process: the git look-up lives in hardware.provenance."""
    package = ROOT / "core" / "recording"
    sources = sorted(package.glob("*.py"))
    assert sources and not (ROOT / "core" / "recording.py").exists()
    for path in sources:
        text = path.read_text(encoding="utf-8")
        imported = set()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                imported.add(node.module.split(".")[0])
        assert "subprocess" not in imported, f"{path.name} imports subprocess"
        assert not re.search(r"^\s*(import|from)\s+subprocess\b|subprocess\.\w+\(", text, re.M), (
            f"{path.name} uses subprocess")


def test_a_writer_stopped_between_the_two_writes_of_a_flush_leaves_a_readable_file(
        tmp_path, monkeypatch):
    """A flush writes its records and a new footer after the old footer, then pads the old
    one: stopped in between, the file still ends (for every reader) at the old footer."""
    from mcap.reader import NonSeekingReader

    import core.recording.mcap_file as mcap_file

    real, pads = mcap_file._write_at, []

    def write_at(f, pos, data):
        if data == mcap_file.PAD:
            pads.append(pos)
            if len(pads) == 3:  # the third flush's padding: the process "dies" here
                raise OSError(errno.EIO, "stopped between the two writes")
        real(f, pos, data)

    monkeypatch.setattr(mcap_file, "_write_at", write_at)
    path = tmp_path / "half.mcap"
    rng = np.random.default_rng(0)
    rec = Recorder(path, flush_interval_s=60.0, foxglove=False)
    for k in range(40):
        rec.write_frame(make_frame(k, rng))
        if k % 10 == 9:
            rec.flush()
    rec.close()
    assert rec.error is not None and "stopped between" in rec.error
    with open(path, "rb") as f:  # official reader, log-time order: no exception at the end
        seqs = [json.loads(m.data)["seq"] for _s, c, m in NonSeekingReader(f).iter_messages()
                if c.topic == "/array/frame"]
    assert seqs == list(range(20))  # the first two flushes; the third is past the footer
    with RecordingReader(path) as rd:
        assert [fr.seq for fr in rd.frames()] == seqs
