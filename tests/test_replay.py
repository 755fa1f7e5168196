"""Console replay (console.replay): ordering, seeking, speed, read-only feed, timeline GUI."""

from __future__ import annotations

import numpy as np
import pytest
from helpers_recording import make_frame, make_recorded_snapshot, record_session

from console.replay import ReplayFeed, ReplaySource
from core.recording import RecordingReader


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "s.mcap"
    # a short flush interval gives many chunks: seeking must cross chunk boundaries
    frames, snaps = record_session(path, n=120, flush_interval_s=0.02)
    return path, frames, snaps


def test_playback_at_real_time_shows_every_snapshot_in_order(session):
    path, _, snaps = session
    clock = FakeClock()
    with RecordingReader(path) as rd:
        src = ReplaySource(rd, clock=clock)
        assert src.snapshot is None and not src.playing
        src.play()
        shown = []
        for _ in range(200):
            clock.t += 0.01
            s = src.advance()
            if s is not None and (not shown or s.tick != shown[-1]):
                shown.append(s.tick)
        assert shown == [s.tick for s in snaps[1:]]  # snapshot 0 is at t0, before any advance
        assert src.finished and not src.playing  # paused itself at the end
        assert src.position == pytest.approx(snaps[-1].t)


def test_speed_scales_the_playhead_and_pause_freezes_it(session):
    path, _, snaps = session
    clock = FakeClock()
    with RecordingReader(path) as rd:
        src = ReplaySource(rd, speed=2.0, clock=clock)
        src.play()
        clock.t += 0.2
        s = src.advance()
        assert src.position == pytest.approx(0.4)
        assert s.t == pytest.approx(0.4)
        src.set_speed(0.5)  # the time so far was played at 2×
        clock.t += 0.2
        src.advance()
        assert src.position == pytest.approx(0.5)
        src.pause()
        clock.t += 5.0
        assert src.advance().t == pytest.approx(0.5)
        for bad in (0.0, -1.0, float("nan"), 1000.0):
            with pytest.raises(ValueError, match="playback speed"):
                src.set_speed(bad)


def test_seek_shows_the_last_snapshot_at_or_before_t(session):
    path, _, snaps = session
    times = np.array([s.t for s in snaps])
    with RecordingReader(path) as rd:
        src = ReplaySource(rd, clock=FakeClock())
        for t in (0.555, 0.9, 0.1, 1.0, 0.0):
            s = src.seek(t)
            k = int(np.searchsorted(times, t + 1e-12, side="right")) - 1
            assert s.tick == snaps[k].tick, t
            assert src.frame is not None and src.frame.t <= t + 1e-9
        assert src.seek(-10.0).tick == snaps[0].tick  # clamped to the start
        assert src.seek(1e6).tick == snaps[-1].tick  # clamped to the end
        assert src.finished
        src.play()  # play at the end starts over
        assert src.position == pytest.approx(0.0)
        with pytest.raises(ValueError, match="seek"):
            src.seek(float("nan"))


def test_fast_playback_jumps_through_the_index(session):
    path, _, snaps = session
    clock = FakeClock()
    with RecordingReader(path) as rd:
        src = ReplaySource(rd, speed=64.0, clock=clock)
        src.play()
        clock.t += 0.01  # 0.64 s of recording in one display step
        assert src.advance().t == pytest.approx(0.64)
        clock.t += 1.0
        assert src.advance().tick == snaps[-1].tick


def test_replay_feed_is_read_only_and_publishes_field(session):
    path, frames, snaps = session
    clock = FakeClock()
    feed = ReplayFeed(path, autoplay=False, clock=clock)
    try:
        assert feed.read_only and not hasattr(feed, "submit")
        assert feed.sensor_positions.shape == (80, 3)
        feed.seek(0.3)
        assert feed.snapshot.tick == 30
        mag = feed.field_magnitudes()
        expected = np.linalg.norm(frames[30].readings, axis=1)
        expected[~frames[30].valid] = np.nan
        np.testing.assert_array_equal(mag, expected)
        feed.play()
        clock.t += 0.1
        assert feed.step().tick == 40
        assert feed.snapshot.tick == 40
    finally:
        feed.close()


def test_replay_feed_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such recording"):
        ReplayFeed(tmp_path / "nope.mcap")


def test_timeline_panel_drives_the_feed(session):
    viser = pytest.importorskip("viser")
    path, _, _ = session
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    feed = ReplayFeed(path, autoplay=False, clock=FakeClock())
    try:
        panel = feed.add_timeline(server.gui)
        assert panel.gui_time.label == "Time (s)"
        assert panel.gui_speed.label == "Playback speed"
        assert "1×" in panel.gui_speed.options
        assert panel.gui_play.label == "Play"
        feed.seek(0.75)
        panel.refresh()
        assert panel.gui_time.value == pytest.approx(0.75)
        assert "paused" in panel.gui_info.content
        feed.play()
        panel.refresh()
        assert panel.gui_play.label == "Pause"
        panel.close()
    finally:
        feed.close()
        server.stop()


def test_replay_feed_refuses_a_file_that_is_not_a_recording(tmp_path):
    from core.recording import RecordingError

    for name, content in (("empty.mcap", b""), ("junk.mcap", b"not a recording at all")):
        bad = tmp_path / name
        bad.write_bytes(content)
        with pytest.raises(RecordingError) as info:  # a ValueError: one line in the console
            ReplayFeed(bad)
        assert str(info.value).startswith(f"{bad}: ")


def test_replay_feed_plays_a_damaged_recording_and_warns_once(session, tmp_path, caplog):
    path, _, snaps = session
    with RecordingReader(path) as rd:
        bad = sorted(rd._chunks, key=lambda c: c.offset)[len(rd._chunks) // 2]
    data = bytearray(path.read_bytes())
    data[bad.offset + bad.length // 2] ^= 0x04
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    clock = FakeClock()
    feed = ReplayFeed(damaged, autoplay=False, clock=clock)
    try:
        shown = set()
        feed.play()
        for _ in range(300):
            clock.t += 0.01
            s = feed.step()
            shown.add(s.tick)
        assert feed.damaged and feed.unreadable > 0
        assert 0 < len(shown) < len(snaps) and snaps[-1].tick in shown  # past the damage
        warnings = [r for r in caplog.records if r.levelname == "WARNING"]
        assert len(warnings) == 1 and "damaged.mcap: chunk " in warnings[0].getMessage()
    finally:
        feed.close()


def test_the_console_opens_a_replay_paused_and_never_says_it_records(session):
    """rrma-console --replay: the timeline starts paused (Play starts it), the status's
    recording line names the replay without "● REC", the plots are "recorded plots"."""
    import viser

    from console.app import Console, _open_source, _Session, make_parser
    from console.panels import recording_label, status_markdown

    path, _, snaps = session
    parser = make_parser()
    sess = _Session()
    try:
        opened = _open_source(parser.parse_args(["--replay", str(path)]), parser, sess)
        assert isinstance(opened, dict) and sess.feed is not None
        assert sess.feed.autoplay is False
        status = opened["source"].recording()
        assert status.replay and not status.recording and status.path == str(path)
        rec = recording_label(status)
        assert rec == f"replay {path.name}"
        text = status_markdown(snaps[-1], rec)
        assert f"Recording: {rec}" in text and "REC" not in text
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        try:
            con = Console(server, sess.feed, sensor_positions=opened["sensor_positions"])
            assert con.read_only
            assert "recorded (60 s)" in con.page.plots_panel._impl.props._tab_labels[0]
        finally:
            server.stop()
    finally:
        sess.close()


def _record_with_calibration(path, calibration, n_frames: int = 3):
    from core.layout import grid_positions
    from core.recording import Recorder

    rng = np.random.default_rng(7)
    frames = []
    rec = Recorder(path)
    rec.write_layout(grid_positions(), calibration=calibration, period=0.01)
    for k in range(n_frames):
        f = make_frame(k, rng)
        rec.write_frame(f, actuator_position=[0, 0, 0.25], actuator_moment=[0, 0, 67.7])
        rec.write_snapshot(make_recorded_snapshot(k))
        frames.append(f)
    rec.close()
    return frames


def test_replay_colours_the_sensors_with_the_recorded_calibration(tmp_path):
    """The sensor colours of a replay use the recorded calibration: |G⁻¹(raw − c)| per
    sensor (computed here by explicit inverses), NaN where invalid."""
    from core.types import SensorCalibration

    rng = np.random.default_rng(3)
    n = 80
    gain = np.eye(3) + 0.05 * rng.standard_normal((n, 3, 3))
    offset = 3e-6 * rng.standard_normal((n, 3))
    path = tmp_path / "cal.mcap"
    frames = _record_with_calibration(path, SensorCalibration(offset, gain))
    feed = ReplayFeed(path, autoplay=False, clock=FakeClock())
    try:
        feed.seek(0.02)
        f = frames[feed.snapshot.tick]
        mag = feed.field_magnitudes()
        true = np.einsum("nij,nj->ni", np.linalg.inv(gain), f.readings - offset)
        expected = np.linalg.norm(true, axis=1)
        expected[~f.valid] = np.nan
        np.testing.assert_allclose(mag, expected, rtol=1e-12)
        raw = np.linalg.norm(f.readings, axis=1)
        assert np.nanmax(np.abs(mag - raw) / raw) > 1e-3  # the calibration made a difference
    finally:
        feed.close()


def test_replay_refuses_a_calibration_that_does_not_fit_its_sensors(tmp_path, caplog):
    """A calibration for another number of sensors is reported and not used (raw |B|)."""
    import logging

    from core.types import SensorCalibration

    path = tmp_path / "bad.mcap"
    frames = _record_with_calibration(path, SensorCalibration.identity(79))
    with caplog.at_level(logging.WARNING):
        feed = ReplayFeed(path, autoplay=False, clock=FakeClock())
    try:
        assert any("calibration" in r.getMessage() and "(80, 3)" in r.getMessage()
                   for r in caplog.records)
        feed.seek(0.0)
        f = frames[feed.snapshot.tick]
        expected = np.linalg.norm(f.readings, axis=1)
        expected[~f.valid] = np.nan
        np.testing.assert_array_equal(feed.field_magnitudes(), expected)
    finally:
        feed.close()
