"""Recordings as Foxglove opens them, and the live Foxglove view (rrma-console --foxglove).

A simulated session recorded through ``build_system(record=…)`` and read back with the
official ``mcap`` reader: every Foxglove channel decodes with its schema (a JSON Schema
validator, and the Foxglove SDK's own message classes), the transforms form one tree
rooted at the bed frame, log times are Unix-epoch and increasing; old files (log time =
controller clock) still read; the live server delivers to a plain WebSocket client
speaking the protocol's subscribe message, with the console's token off the loopback.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import time
from argparse import Namespace
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for

from core.control_types import Command, CommandKind
from core.recording import (
    FOXGLOVE_SCHEMAS,
    PROJECT_TOPICS,
    Recorder,
    RecordingReader,
    load_localization_input,
)
from core.recording.foxglove import BED, CAPSULE_TRUTH, SCENE_TOPIC, STATIC_SCENE_TOPIC, TF_TOPIC

SIM_SECONDS = 4.0


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A 4-s simulated RRMA session (fast runner) recorded as rrma-bench and the console do;
    (path, wall clock before, wall clock after) in Unix ns."""
    from hardware.config import SimConfig, SystemConfig
    from hardware.system import build_system

    path = tmp_path_factory.mktemp("fox") / "session.mcap"
    before = time.time_ns()
    with build_system(SystemConfig(sim=SimConfig(tube="phantom", seed=0)), runner="fast",
                      record=path) as system:
        system.controller.submit(Command(CommandKind.START, client="pytest"))
        system.runner.run(duration=SIM_SECONDS / 2)
        system.controller.submit(Command(CommandKind.SET_PARAMS, {"alpha": 0.15}, "pytest"))
        system.runner.run(duration=SIM_SECONDS / 2)
    return path, before, time.time_ns()


def _official(path: Path):
    """(schema, channel, message) of every message, read by the mcap library."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return list(make_reader(f).iter_messages(log_time_order=False))


# ------------------------------------------------------------ the SDK's message classes


def _sdk(value, schema: dict):
    """The Foxglove SDK message object a JSON value describes (built from the schema's
    titles: raises when a field name or type is not the SDK's)."""
    import foxglove.messages as fm

    title = schema.get("title", "")
    if "oneOf" in schema:
        enum = {"foxglove.LineType": fm.LinePrimitiveLineType, "foxglove.LogLevel": fm.LogLevel,
                "foxglove.SceneEntityDeletionType": fm.SceneEntityDeletionType}[title]
        (member,) = [m for m in _members(enum) if int(m) == value]
        return member
    if schema.get("type") == "array":
        return [_sdk(v, schema["items"]) for v in value]
    if title in ("time", "duration"):
        return (fm.Timestamp if title == "time" else fm.Duration)(value["sec"], value["nsec"])
    if title.startswith("foxglove."):
        cls = getattr(fm, title.split(".", 1)[1])
        return cls(**{k: _sdk(v, schema["properties"][k]) for k, v in value.items()})
    return value


def _members(enum) -> list:
    return [getattr(enum, n) for n in dir(enum) if n[:1].isupper()]


# ------------------------------------------------------------------ the recording


#: Foxglove's own JSON Schemas of the four types (npm @foxglove/schemas 2.1.0, verbatim)
PUBLISHED = json.loads((Path(__file__).parent / "data" / "foxglove_jsonschema.json").read_text())


def _without_docs(schema):
    """A schema without its descriptions and comments (what a validator ignores)."""
    if isinstance(schema, dict):
        return {k: _without_docs(v) for k, v in schema.items()
                if k not in ("description", "$comment", "$schema")}
    if isinstance(schema, list):
        return [_without_docs(v) for v in schema]
    return schema


def _published_validator(name: str):
    import jsonschema

    schema = PUBLISHED[name]
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_the_declared_schemas_are_foxgloves_published_ones():
    """What a recording declares for its Foxglove channels is Foxglove's published JSON
    Schema of that type (titles, properties, types, required fields, enums), less the
    descriptions."""
    for topic, schema in FOXGLOVE_SCHEMAS.items():
        assert _without_docs(schema) == _without_docs(PUBLISHED[schema["title"]]), topic


def test_every_foxglove_channel_decodes_with_its_schema(session):
    path, _, _ = session
    validators: dict[str, object] = {}
    seen: dict[str, int] = defaultdict(int)
    for schema, channel, message in _official(path):
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        if channel.topic not in FOXGLOVE_SCHEMAS:
            continue
        declared = json.loads(schema.data)
        assert declared == FOXGLOVE_SCHEMAS[channel.topic]
        assert schema.name == declared["title"] and schema.name.startswith("foxglove.")
        if schema.name not in validators:
            validators[schema.name] = _published_validator(schema.name)
        msg = json.loads(message.data)
        validators[schema.name].validate(msg)  # type: ignore[attr-defined]
        if seen[channel.topic] < 25:  # the SDK's classes take exactly these fields
            assert _sdk(msg, declared).encode()
        seen[channel.topic] += 1
    assert set(seen) == set(FOXGLOVE_SCHEMAS), seen
    # rates: transforms 50 Hz, scene 10 Hz, a pose per estimate (≤ 100 Hz)
    assert seen[TF_TOPIC] == pytest.approx(50 * SIM_SECONDS, abs=3)
    assert seen[SCENE_TOPIC] == pytest.approx(10 * SIM_SECONDS, abs=2)
    assert seen[STATIC_SCENE_TOPIC] == 2  # the bed plate, the tube


def test_the_scene_draws_every_part_and_colours_the_grid_by_the_field(session):
    """One scene update: 80 sensor cubes whose colours follow |B| (the capsule's field
    varies over the grid), the capsule (estimate and truth), the magnet, the arm's links;
    the static scene: the tube's wall and centreline, the bed plate."""
    path, _, _ = session
    scenes = [json.loads(m.data) for _s, c, m in _official(path) if c.topic == SCENE_TOPIC]
    ents = {e["id"]: e for e in scenes[-1]["entities"]}
    assert {"sensors", "capsule_estimate", "capsule_truth", "magnet", "arm"} <= set(ents)
    cubes = ents["sensors"]["cubes"]
    assert len(cubes) == 80
    assert len({json.dumps(c["color"], sort_keys=True) for c in cubes}) > 5
    assert ents["capsule_estimate"]["cylinders"] and ents["magnet"]["spheres"]
    (arm,) = ents["arm"]["lines"]
    assert len(arm["points"]) == 5  # base, shoulder, elbow, wrist, magnet
    static = {e["id"]: e for _s, c, m in _official(path) if c.topic == STATIC_SCENE_TOPIC
              for e in json.loads(m.data)["entities"]}
    assert static["tube"]["triangles"][0]["indices"] and static["tube"]["lines"]
    assert static["bed_plate"]["cubes"]


def test_nan_estimates_and_readings_give_valid_messages_without_the_lost_parts():
    """A NaN estimate (a localizer that lost the capsule), NaN truth and NaN readings:
    every message is still valid against Foxglove's schemas; the capsule pose and its
    frame are left out (the scene entity expires), sensors with NaN are grey."""
    import dataclasses

    from bench.recording import SyntheticSession
    from core.recording.foxglove import CAPSULE_ESTIMATE, POSE_TOPIC, FoxgloveEncoder

    sess, enc = SyntheticSession(), FoxgloveEncoder()
    enc.layout({"sensor_positions": sess.pos.tolist()}, 1)
    frame, snap = sess.tick(0)
    nan3 = np.full(3, np.nan)
    readings = frame.readings.copy()
    readings[:10] = np.nan
    enc.frame(dataclasses.replace(frame, readings=readings))
    snap = dataclasses.replace(
        snap, estimate=dataclasses.replace(snap.estimate, position=nan3, moment_dir=nan3),
        truth=dataclasses.replace(snap.truth, capsule_position_m=nan3), theta_ax=math.nan)
    out = enc.snapshot(snap, 1_800_000_000_000_000_000)
    topics = [topic for topic, _m in out]
    assert POSE_TOPIC not in topics and TF_TOPIC in topics and SCENE_TOPIC in topics
    for topic, msg in out:
        data = json.loads(msg) if isinstance(msg, bytes) else msg
        _published_validator(FOXGLOVE_SCHEMAS[topic]["title"]).validate(data)
        if topic == TF_TOPIC:
            assert {t["child_frame_id"] for t in data["transforms"]} == {"sensor_array"}
        if topic == SCENE_TOPIC:
            ents = {e["id"]: e for e in data["entities"]}
            assert CAPSULE_ESTIMATE not in ents and "magnet" not in ents
            grey = ents["sensors"]["cubes"][0]["color"]
            assert [c["color"] for c in ents["sensors"]["cubes"][:10]] == [grey] * 10
            assert ents["sensors"]["cubes"][40]["color"] != grey


def _scene_entities(path: Path) -> dict[str, set[str]]:
    """Entity id → the frames it was drawn in."""
    out: dict[str, set[str]] = defaultdict(set)
    for _s, channel, message in _official(path):
        if channel.topic in (SCENE_TOPIC, STATIC_SCENE_TOPIC):
            for e in json.loads(message.data)["entities"]:
                out[e["id"]].add(e["frame_id"])
    return out


def test_transforms_form_one_tree_rooted_at_the_bed_frame(session):
    path, _, _ = session
    parent: dict[str, str] = {}
    for _s, channel, message in _official(path):
        if channel.topic != TF_TOPIC:
            continue
        tfs = json.loads(message.data)["transforms"]
        children = [tf["child_frame_id"] for tf in tfs]
        assert len(children) == len(set(children))
        for tf in tfs:
            # one parent per frame, for the whole session; no frame is its own ancestor
            assert parent.setdefault(tf["child_frame_id"], tf["parent_frame_id"]) == \
                tf["parent_frame_id"]
            q = tf["rotation"]
            assert np.linalg.norm([q["x"], q["y"], q["z"], q["w"]]) == pytest.approx(1, abs=1e-6)
    for frame in parent:
        seen, f = set(), frame
        while f != BED:
            assert f not in seen and f in parent, f"{frame} does not reach {BED}"
            seen.add(f)
            f = parent[f]
    assert BED not in parent
    assert set(parent) == {"sensor_array", "actuator", "capsule_estimate", CAPSULE_TRUTH}
    # everything the scene draws hangs in that tree
    entities = _scene_entities(path)
    assert {"sensors", "capsule_estimate", "capsule_truth", "magnet", "arm", "tube",
            "bed_plate"} <= set(entities)
    for frames in entities.values():
        assert frames <= set(parent) | {BED}


def test_log_times_are_unix_epoch_and_increasing(session):
    path, before, after = session
    last: dict[str, int] = {}
    with RecordingReader(path) as rd:
        offset = rd.log_time_offset_ns
    assert before - 10**9 <= offset <= after
    for _s, channel, message in _official(path):
        ns = message.log_time
        # the wall clock when the session started, plus the (simulated) controller time
        assert before <= ns <= after + int((SIM_SECONDS + 1) * 1e9)
        assert ns >= last.get(channel.topic, 0), channel.topic
        last[channel.topic] = ns
        data = json.loads(message.data)
        if "t" in data and channel.topic in PROJECT_TOPICS:  # the controller clock stays
            assert data["t"] == pytest.approx((ns - offset) / 1e9, abs=1e-9)
        stamp = data.get("timestamp") or (data.get("transforms") or [{}])[0].get("timestamp")
        if stamp is not None:
            assert stamp["sec"] * 10**9 + stamp["nsec"] == ns
    lines = [json.loads(m.data)["message"] for _s, c, m in _official(path)
             if c.topic == "/foxglove/log"]
    assert lines[0].startswith("recording started (rrma-console ")
    assert lines[-1].startswith(f"recording ended ({int(100 * SIM_SECONDS)} frames, ")
    assert any("operator start (pytest)" in x for x in lines)
    assert any(x.startswith("operator set_params (pytest): alpha=8.594°") for x in lines)
    assert any(x.startswith("state acquiring") for x in lines)


def test_the_project_reader_speaks_the_controller_clock(session):
    path, _, _ = session
    with RecordingReader(path) as rd:
        t0, t1 = rd.time_range
        assert t0 == pytest.approx(0.01) and t1 == pytest.approx(SIM_SECONDS)
        snap = rd.seek(1.0)
        assert snap.t == pytest.approx(1.0)
        assert snap.truth is not None and np.isfinite(snap.truth.capsule_position_m).all()
        assert [m.t for m in rd.iter("/array/frame", start=2.0, end=2.03)] == \
            pytest.approx([2.0, 2.01, 2.02])
        counts = rd.message_counts()
    assert counts["/sim/truth"] == counts["/controller/state"] == counts["/array/frame"]
    assert counts["/scene/geometry"] == 1


# ------------------------------------------------------------------ old files


def _as_old_file(src: Path, dst: Path) -> None:
    """``src`` rewritten as the recorder wrote it before (format rrma-recording/1): log
    time = the controller clock, no rrma.clock record, only the project's channels."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with RecordingReader(src) as rd:
        offset = rd.log_time_offset_ns
    with open(src, "rb") as f:
        reader = make_reader(f)
        messages = list(reader.iter_messages())
        f.seek(0)
        metadata = [(m.name, m.metadata) for m in make_reader(f).iter_metadata()]
    with open(dst, "wb") as g:
        w = Writer(g)
        w.start()
        ids: dict[str, int] = {}
        for schema, channel, message in messages:
            if channel.topic not in PROJECT_TOPICS or channel.topic == "/scene/geometry":
                continue
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, "json", sid)
            w.add_message(ids[channel.topic], message.log_time - offset, message.data,
                          message.publish_time)
        for name, data in metadata:
            if name != "rrma.clock":
                w.add_metadata(name, data)
        w.finish()


def test_old_files_read_as_before_and_new_files_the_same(session, tmp_path):
    from console.replay import ReplaySource

    path, _, _ = session
    old = tmp_path / "old.mcap"
    _as_old_file(path, old)
    with RecordingReader(old) as a, RecordingReader(path) as b:
        assert a.log_time_offset_ns == 0 and b.log_time_offset_ns > 1.7e18
        assert a.time_range == pytest.approx(b.time_range)
        fa, fb = list(a.frames(start=1.0, end=1.5)), list(b.frames(start=1.0, end=1.5))
        assert [f.seq for f in fa] == [f.seq for f in fb] and len(fa) == 50
        assert a.seek(2.5).t == b.seek(2.5).t == pytest.approx(2.5)
        ra, rb = ReplaySource(a, clock=lambda: 0.0), ReplaySource(b, clock=lambda: 0.0)
        assert ra.t_start == rb.t_start and ra.duration == pytest.approx(rb.duration)
        assert ra.seek(3.0).tick == rb.seek(3.0).tick
    la, lb = load_localization_input(old), load_localization_input(path)
    assert set(la) == set(lb)
    for k in la:
        assert np.array_equal(la[k], lb[k], equal_nan=la[k].dtype.kind == "f"), k


def test_rrma_localize_and_rrma_export_on_a_new_file(session, tmp_path, capsys):
    from core.cli import export, localize

    path, _, _ = session
    old = tmp_path / "old.mcap"
    _as_old_file(path, old)
    outs = []
    for src in (path, old):
        out = tmp_path / f"{src.stem}.json"
        assert localize.main([str(src), "--json", str(out)]) == 0
        outs.append(json.loads(out.read_text()))
    new, before = outs
    assert new["frames"] == before["frames"] and len(new["frames"]) == 100 * SIM_SECONDS
    assert new["logged_comparison"]["position_diff_median_mm"] < 0.1
    assert export.main([str(path), "--csv", str(tmp_path / "csv"), "--npz",
                        str(tmp_path / "f.npz"), "--quiet"]) == 0
    assert (tmp_path / "csv" / "foxglove_tf.csv").exists()
    assert np.load(tmp_path / "f.npz")["readings"].shape == (100 * SIM_SECONDS, 80, 3)
    capsys.readouterr()


# ------------------------------------------------------------------ the live view


def _subscribe(ws, topics: list[str]) -> dict[int, str]:
    """Read serverInfo and the advertisement, subscribe to ``topics``; sub id → topic."""
    info = json.loads(ws.recv(timeout=10))
    assert info["op"] == "serverInfo" and info["capabilities"] == []  # read-only
    channels: dict[str, int] = {}
    while not set(topics) <= set(channels):
        msg = json.loads(ws.recv(timeout=10))
        if msg["op"] == "advertise":
            channels.update({c["topic"]: c["id"] for c in msg["channels"]})
    subs = {k + 1: topic for k, topic in enumerate(topics)}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": k, "channelId": channels[topic]} for k, topic in subs.items()]}))
    return subs


def _receive(ws, subs: dict[int, str], feed, want: set[str]) -> dict[str, list]:
    """Messages per topic (JSON), ``feed()`` between reads, until every ``want`` came."""
    got: dict[str, list] = defaultdict(list)
    deadline = time.monotonic() + 20
    while not want <= set(got) and time.monotonic() < deadline:
        feed()
        try:
            m = ws.recv(timeout=0.05)
        except TimeoutError:
            continue
        if isinstance(m, bytes) and m[0] == 1:  # message data: op, sub id, log time, payload
            sub, ns = struct.unpack_from("<IQ", m, 1)
            got[subs[sub]].append((ns, json.loads(m[13:])))
    return got


class _Feed:
    """A synthetic 100 Hz session fed to a recorder, a few ticks per call."""

    def __init__(self, rec: Recorder) -> None:
        from bench.recording import SyntheticSession

        self.rec, self.sess, self.k = rec, SyntheticSession(), 0

    def __call__(self, n: int = 3) -> None:
        for _ in range(n):
            frame, snap = self.sess.tick(self.k)
            self.rec.write_frame(frame)
            self.rec.write_snapshot(snap)
            self.k += 1


def test_the_live_server_delivers_to_a_plain_websocket_client():
    from websockets.sync.client import connect

    from console.foxglove_live import SUBPROTOCOLS, FoxgloveLive

    live = FoxgloveLive(port=0)
    rec = Recorder(None)  # no file: a live view of a session that is not recorded
    try:
        feed = _Feed(rec)
        rec.write_layout(feed.sess.pos, capsule_moment=0.93)
        rec.add_tap(live.publish)
        feed(20)  # the layout was latched before anyone connected
        assert live.url == f"ws://127.0.0.1:{live.port}"
        with connect(live.url, subprotocols=list(SUBPROTOCOLS), open_timeout=10) as ws:
            topics = [TF_TOPIC, SCENE_TOPIC, "/foxglove/capsule_pose", "/array/layout"]
            subs = _subscribe(ws, topics)
            got = _receive(ws, subs, feed, set(topics))
    finally:
        rec.close()
        live.close()
    assert set(got) == set(topics)
    assert got["/array/layout"][0][1]["capsule_moment"] == 0.93
    ns, tf = got[TF_TOPIC][-1]
    assert ns > 1.7e18 and {t["child_frame_id"] for t in tf["transforms"]} >= {"actuator",
                                                                             "capsule_estimate"}


def test_off_the_loopback_the_live_view_needs_the_console_token():
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from console.access import AccessPolicy
    from console.foxglove_live import SUBPROTOCOLS, FoxgloveLive

    policy = AccessPolicy(loopback=False, token="s3cret-token")
    live = FoxgloveLive("127.0.0.1", 0, policy)  # the proxy, on a loopback test address
    rec = Recorder(None)
    try:
        rec.add_tap(live.publish)
        feed = _Feed(rec)
        for url in (f"ws://127.0.0.1:{live.port}/", f"ws://127.0.0.1:{live.port}/?token=x"):
            with pytest.raises(InvalidStatus, match="403"):
                connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=10)
        assert live.url.endswith("/?token=s3cret-token")
        with connect(live.url, subprotocols=list(SUBPROTOCOLS), open_timeout=10) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            subs = _subscribe(ws, [TF_TOPIC])
            got = _receive(ws, subs, feed, {TF_TOPIC})
    finally:
        rec.close()
        live.close()
    assert got[TF_TOPIC] and len(live.proxy.refused) == 2


def test_the_console_session_records_and_serves_the_ground_truth(tmp_path):
    """rrma-console's LiveSystem: its recording has /sim/truth at every tick, and
    ``--foxglove`` with ``--no-record`` serves it live through a file-less recorder."""
    from websockets.sync.client import connect

    from console import foxglove_live
    from console.access import AccessPolicy
    from console.app import make_parser
    from console.live import LiveSystem

    assert make_parser().parse_args(["--foxglove"]).foxglove == foxglove_live.DEFAULT_PORT
    assert make_parser().parse_args([]).foxglove is None
    recorded = LiveSystem(None, str(tmp_path))
    recorded.start()
    try:  # a loaded machine runs fewer ticks per second
        wait_for(lambda: recorded.recorder.stats()["snapshots"] >= 20, 60, "20 snapshots",
                 interval=0.1)
    finally:
        recorded.close()
    (path,) = tmp_path.glob("console-*.mcap")
    with RecordingReader(path) as rd:
        counts = rd.message_counts()
        assert counts["/sim/truth"] == counts["/controller/state"] >= 20
        assert "capsule_position" in next(rd.iter("/sim/truth")).data
    unrecorded = LiveSystem(None, None)
    args = Namespace(foxglove=0, host="127.0.0.1")
    live = foxglove_live.start(args, unrecorded, AccessPolicy())
    assert isinstance(live, foxglove_live.FoxgloveLive)
    try:
        unrecorded.start()
        with connect(live.url, subprotocols=list(foxglove_live.SUBPROTOCOLS),
                     open_timeout=10) as ws:
            subs = _subscribe(ws, ["/sim/truth", STATIC_SCENE_TOPIC])
            got = _receive(ws, subs, lambda: None, {"/sim/truth", STATIC_SCENE_TOPIC})
    finally:
        unrecorded.close()
    assert live.closed  # closed with the system
    assert "capsule_position" in got["/sim/truth"][0][1]
    ids = {e["id"] for _ns, m in got[STATIC_SCENE_TOPIC] for e in m["entities"]}
    assert "tube" in ids


def test_the_frames_rotate_as_the_design_says():
    """Actuator: local x̂ = ω̂_a, local ẑ = m̂_a (eq. 2, core.actuation); capsule: local
    ẑ = ω̂_c, local x̂ = the part of m̂_c ⟂ ω̂_c."""
    from scipy.spatial.transform import Rotation

    from core import actuation
    from core.recording.foxglove import actuator_quaternion, capsule_quaternion

    def matrix(q: dict) -> np.ndarray:
        return Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()

    rng = np.random.default_rng(5)
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        theta = rng.uniform(-20, 20)
        R = matrix(actuator_quaternion(axis, theta))
        taz, tay = actuation.direction_angles(axis)
        assert R[:, 0] == pytest.approx(axis, abs=1e-6)
        assert R[:, 2] == pytest.approx(actuation.actuator_moment_dir(theta, taz, tay),
                                        abs=1e-6)
        m = rng.normal(size=3)
        Rc = matrix(capsule_quaternion(axis, m))
        perp = m - np.dot(m, axis) * axis
        assert Rc[:, 2] == pytest.approx(axis, abs=1e-6)
        assert Rc[:, 0] == pytest.approx(perp / np.linalg.norm(perp), abs=1e-6)
    assert capsule_quaternion(None, [0.0, 0.0, 1.0]) is not None  # no axis yet
    assert capsule_quaternion([1.0, 0, 0], [np.nan, 0, 0]) is None
    assert actuator_quaternion([0.0, 0.0, 0.0], 0.0) is None


def _leaves(node) -> list[str]:
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def _value(data, path: str):
    """A Foxglove message path (``.forces.f_p[0]``) evaluated on a JSON message."""
    for part in path.split("."):
        name, _, index = part.partition("[")
        data = data[name]
        if index:
            data = data[int(index.rstrip("]"))]
    return data


def test_the_layout_shows_what_the_recording_holds(session):
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json")
                        .read_text())
    panels = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(panels)
    kinds = {pid.split("!")[0] for pid in panels}
    assert {"3D", "Plot", "RosOut"} <= kinds
    path, _, _ = session
    with RecordingReader(path) as rd:
        latest = {m.topic: m.data for m in rd.iter()}  # the last message of each topic
    for pid, config in panels.items():
        for series in config.get("paths", []):
            topic, field = series["value"].split(".", 1)
            assert isinstance(_value(latest[topic], field), float), (pid, series["value"])
        for topic in config.get("topics", {}):
            assert topic in FOXGLOVE_SCHEMAS and topic in latest, (pid, topic)
    assert panels["RosOut!rrma-log"]["topicToRender"] == "/foxglove/log"
    plotted = {s["value"] for c in panels.values() for s in c.get("paths", [])}
    assert {"/controller/state.speed_m_s", "/controller/state.net_roll_turns",
            "/localization.residual_rms_T"} <= plotted


def test_alarms_faults_and_parameter_changes_are_log_lines():
    """The Log channel: the twist alarm's phases (WARNING, then INFO when it clears), a
    snapshot warning once per kind and 5 s, faults and latched states as ERROR, parameter
    changes with their values in the GUI's units."""
    import dataclasses

    from bench.recording import SyntheticSession
    from core.recording.foxglove import LOG_TOPIC, FoxgloveEncoder
    from core.recording.foxglove_schemas import LOG_ERROR, LOG_INFO, LOG_WARNING

    sess, enc = SyntheticSession(), FoxgloveEncoder()
    check = _published_validator("foxglove.Log")

    def logs(out) -> list[tuple[int, str]]:
        lines = [m for topic, m in out if topic == LOG_TOPIC]
        for m in lines:
            check.validate(m)
        return [(m["level"], m["message"]) for m in lines]

    _f, snap = sess.tick(0)
    alarm = dataclasses.replace(snap, twist_alarm="pause", twist_alarm_action="pause",
                                net_roll_turns=2.5, net_roll_alarm_turns=2.0,
                                warnings=("net roll 2.5 turns for 3 ticks",))
    (wl, wtext), (lvl, text) = logs(enc.snapshot(alarm, 10))
    assert lvl == LOG_WARNING and text.startswith("twist alarm: pause (net roll 2.50 turns")
    assert wl == LOG_WARNING and "net roll 2.5 turns" in wtext
    again = dataclasses.replace(alarm, t=alarm.t + 1.0, warnings=("net roll 2.6 turns for 4 "
                                                                   "ticks",))
    assert logs(enc.snapshot(again, 11)) == []  # same alarm, same kind of warning
    cleared = dataclasses.replace(snap, t=snap.t + 2.0, twist_alarm="")
    assert logs(enc.snapshot(cleared, 12)) == [(LOG_INFO, "twist alarm cleared (net roll "
                                                          "0.01 turns)")]
    assert logs(enc.event("fault", {"faults": ["arm: timeout"]}, 13)) == [
        (LOG_ERROR, "fault: arm: timeout")]
    assert logs(enc.event("state", {"from": "propelling", "to": "fault", "reason": "arm"},
                          14))[0][0] == LOG_ERROR
    ((lvl, text),) = logs(enc.command({"kind": "set_params", "client": "web-1", "params": {
        "theta_ar": math.radians(30), "d": 0.15}}, 15))
    assert lvl == LOG_INFO and text == "operator set_params (web-1): theta_ar=30°, d=150 mm"
    assert logs(enc.command({"kind": "estop", "client": "web-1"}, 16))[0][0] == LOG_WARNING


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _read_while_written(path: Path) -> list:
    """The file as the official non-seeking reader reads it now (it may be mid-flush)."""
    from mcap.reader import NonSeekingReader

    def read() -> tuple[list] | None:
        try:
            with open(path, "rb") as f:
                return (list(NonSeekingReader(f).iter_messages()),)
        except Exception:  # noqa: BLE001 (caught between the two writes of a flush)
            return None

    (messages,) = wait_for(read, 20, f"{path} to be readable (between two flushes)")
    return messages


def test_kill_9_of_the_console_leaves_a_file_the_official_reader_reads_to_the_end(tmp_path):
    """``rrma-console --foxglove``, a simulated session: the live view delivers to a
    Foxglove client; ``kill -9`` of the console; the official reader (non-seeking, and
    the seeking one) and ``recover`` read the file, ground truth at every tick, and what
    it holds is what the live view sent, byte for byte, up to its last flush."""
    import signal
    import subprocess
    import sys

    from mcap.reader import make_reader
    from websockets.exceptions import ConnectionClosed

    from console.foxglove_client import FoxgloveClient
    from core.recording import recover

    proc = subprocess.Popen(
        [sys.executable, "-m", "console.app", "--port", str(_free_port()), "--record",
         str(tmp_path), "--foxglove", str(_free_port())],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    live: dict[str, list] = defaultdict(list)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        while line and "Foxglove live view: open ws://" not in line:
            line = proc.stdout.readline()
        url = line.split("open ", 1)[1].split()[0]
        with FoxgloveClient(url, ["/sim/truth", TF_TOPIC]) as client:
            (path,) = tmp_path.glob("console-*.mcap")
            deadline = time.monotonic() + 120  # a loaded machine is slow, never this slow
            on_disk = 0
            while on_disk < 150 and time.monotonic() < deadline:
                got = client.receive(0.5)
                if got is not None:
                    live[got[0]].append(got)
                if len(live["/sim/truth"]) % 50 == 1:
                    on_disk = sum(c.topic == "/sim/truth" for _s, c, _m in
                                  _read_while_written(path))
            assert on_disk >= 150, "the console recorded too little"
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)
            with contextlib.suppress(ConnectionClosed):  # what was on its way
                while (got := client.receive(0.5)) is not None:
                    live[got[0]].append(got)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        if proc.stdout is not None:
            proc.stdout.close()
    official = _read_while_written(path)  # nothing writes it any more
    with open(path, "rb") as f:
        assert len(list(make_reader(f).iter_messages(log_time_order=False))) == len(official)
    info = recover(path, tmp_path / "recovered.mcap")
    assert info["stopped"] is None and info["messages"] == len(official)
    truth = [(m.log_time, m.data) for _s, c, m in official if c.topic == "/sim/truth"]
    states = [m for _s, c, m in official if c.topic == "/controller/state"]
    assert len(truth) == len(states) >= 150
    assert all(json.loads(d)["capsule_position"] is not None for _ns, d in truth)
    # the client subscribes after the console has started recording (on a loaded
    # machine a few ticks later): from its first message on, the file holds exactly what
    # the live view sent, byte for byte, to the file's last flush
    sent = [(ns, data) for _t, ns, data in live["/sim/truth"]]
    assert sent, "the live view sent nothing"
    first = [k for k, msg in enumerate(truth) if msg[0] == sent[0][0]]
    assert first, "the live view's first message is not in the file"
    k0 = first[0]
    assert k0 < len(truth) - 100  # it saw most of the session
    got = sent[:len(truth) - k0]
    bad = next((k for k, (a, b) in enumerate(zip(truth[k0:], got, strict=False)) if a != b),
               None)
    assert bad is None and len(got) == len(truth) - k0, (
        f"file vs live view from the live view's first message (file index {k0}): "
        f"first difference at {bad}, {len(got)} sent vs {len(truth) - k0} on file")
    assert truth[0][0] > 1.7e18  # Unix-epoch log times
    tfs = [json.loads(m.data) for _s, c, m in official if c.topic == TF_TOPIC]
    assert {CAPSULE_TRUTH, "actuator", "sensor_array"} <= {
        t["child_frame_id"] for tf in tfs for t in tf["transforms"]}


# ------------------------------------------------------------------ the loop-impact bench


def test_rrma_bench_realtime_records_and_serves_live(tmp_path):
    """``rrma-bench realtime --record DIR --foxglove``: the real-time loop recorded (every
    frame it localized) and served live to a subscriber of every channel in a process of
    its own, which gets what the file holds (but what closing the system adds)."""
    from bench import cli as bench

    out = tmp_path / "rt.json"
    assert bench.main(["realtime", "--duration", "2", "--tube", "colon155", "--no-progress",
                       "--record", str(tmp_path), "--foxglove", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    rec, live = d["recording"], d["foxglove_live"]
    assert rec["frames"] == rec["ticks"] == d["ticks"] > 10
    assert d["switch_interval_ms"] == pytest.approx(1.0)
    # the loop had stopped when the client was told to: it got every frame; only what the
    # system's closing writes (state, end of recording) reaches the file alone
    assert live["per_topic"]["/array/frame"] == rec["frames"]
    assert {TF_TOPIC, SCENE_TOPIC, "/sim/truth", "/foxglove/capsule_pose"} <= set(
        live["per_topic"])
    assert rec["messages"] - 50 <= live["messages"] <= rec["messages"]


def test_the_alternate_blocks_summary_finds_a_shift_of_the_on_blocks():
    """--alternate-recording's statistics: ticks of the even blocks (recorder fed) against
    the odd ones, start-up blocks and each block's settling ticks dropped."""
    from bench.recording_impact import SEGMENT_BLOCKS, Gate, alternate_summary

    block, settle = 200, 20
    n = block * SEGMENT_BLOCKS * 4
    rng = np.random.default_rng(0)
    tick = rng.gamma(4.0, 0.3, n)  # ms
    on = (np.arange(n) // block) % 2 == 0
    tick[on] += 0.5
    tick[(np.arange(n) % block) < settle] += 100.0  # settling ticks: ignored
    tick[: 2 * block] += 100.0  # start-up: ignored
    res = alternate_summary(tick, tick.copy(), block, settle)
    assert res["ticks_compared"] == (n - 2 * block) * (block - settle) // block
    assert res["tick_ms_p50_on"] - res["tick_ms_p50_off"] == pytest.approx(0.5, abs=0.05)
    assert len(res["tick_ms_p99_diff_segments"]) == 4
    assert res["tick_ms_p99_diff_median"] == pytest.approx(0.5, abs=0.5)

    class Stats:
        ticks = 0

    class Rec:
        def write_frame(self, *a):
            return True

        def write_snapshot(self, s):
            return True

        def close(self):
            return "closed"

    stats = Stats()
    gate = Gate(Rec(), stats, block)
    fed = []
    for k in range(4 * block):
        stats.ticks = k
        fed.append(gate.write_frame(None) and gate.write_snapshot(None))
    assert fed == [k // block % 2 == 0 for k in range(4 * block)]
    assert gate.close() == "closed"


def test_a_busy_foxglove_port_is_a_one_line_error(capsys):
    import socket

    from console import foxglove_live
    from console.access import AccessPolicy

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]

        from console.live import LiveSystem

        class Live(LiveSystem):  # an in-process session (none built: the server fails first)
            def __init__(self):
                self.system = object()

        args = Namespace(foxglove=port, host="127.0.0.1")
        assert foxglove_live.start(args, Live(), AccessPolicy()) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"rrma-console: error: --foxglove {port}: ")
    assert "in use" in err[0]
    assert foxglove_live.start(Namespace(foxglove=None, host="127.0.0.1"), Live(),
                               AccessPolicy()) is None  # off by default
    # the loop in a process of its own (not an in-process session): refused in one line
    assert foxglove_live.start(args, object(), AccessPolicy()) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["rrma-console: error: --foxglove needs the control loop in this process "
                   "(the live view taps its recorder)"]
