"""Magnetometer link: frame bytes, resynchronising decoder, reader, simulated board."""

from __future__ import annotations

import contextlib
import io
import re
import struct
import time
import zlib

import numpy as np
import pytest
from conftest import wait_for
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hardware import array_link as al
from hardware.base import DeviceClosed, DeviceFault, StaleFrame

N = 80


def raw_frame(seq, n=N, seed=None):
    rng = np.random.default_rng(seq if seed is None else seed)
    raw = rng.integers(-4000, 4000, (n, 3))
    status = np.zeros(n, np.uint8)
    return raw, status


def frame_bytes(seq, n=N, ts=None):
    raw, status = raw_frame(seq, n)
    return al.encode_frame(seq, seq * 10_000 if ts is None else ts, raw, status)


# -- format --------------------------------------------------------------------------------


def test_frame_layout_bytes():
    raw = np.array([[1, -2, 3], [-32768, 32767, 0]])
    status = np.array([0, al.STATUS_OVERFLOW], np.uint8)
    b = al.encode_frame(0x01020304, 0x0A0B0C0D0E0F, raw, status)
    assert len(b) == al.frame_size(2) == 17 + 14 + 4
    assert b[:2] == b"\xa5\x5a" and b[2] == 1
    assert b[3:5] == b"\x02\x00"  # N = 2
    assert b[5:9] == bytes.fromhex("04 03 02 01")  # seq u32 LE
    assert b[9:17] == bytes.fromhex("0F 0E 0D 0C 0B 0A 00 00")  # timestamp u64 LE µs
    assert b[17:29] == bytes.fromhex("0100 FEFF 0300 0080 FF7F 0000")
    assert b[29:31] == b"\x00\x01"
    assert struct.unpack("<I", b[31:])[0] == zlib.crc32(b[2:31])


def test_decode_roundtrip():
    raw, status = raw_frame(7)
    status[5] = al.STATUS_NO_DATA
    d = al.FrameDecoder(N)
    (f,) = d.feed(al.encode_frame(7, 123456, raw, status))
    assert (f.seq, f.timestamp_us) == (7, 123456)
    np.testing.assert_array_equal(f.raw, raw)
    np.testing.assert_array_equal(f.status, status)
    assert d.stats.frames == 1 and d.stats.dropped == 0


def test_byte_at_a_time_feeding():
    d = al.FrameDecoder(N)
    data = b"".join(frame_bytes(k) for k in range(3))
    out = []
    for i in range(len(data)):
        out += d.feed(data[i : i + 1])
    assert [f.seq for f in out] == [0, 1, 2]
    assert d.stats.skipped_bytes == 0


def test_counts_truncated_corrupt_out_of_order_and_missed():
    f = [frame_bytes(k) for k in range(8)]
    bad = bytearray(f[4])
    bad[100] ^= 0x40
    stream = b"junk" + f[0][:300] + f[1] + f[3] + f[2] + bytes(bad) + f[5] + f[7]
    d = al.FrameDecoder(N)
    out = d.feed(stream)
    assert [x.seq for x in out] == [1, 3, 5, 7]
    s = d.stats
    assert s.truncated == 1 and s.corrupt == 1 and s.out_of_order == 1
    assert s.missed == 1 + 1 + 1  # 2, 4, 6 never delivered in order
    assert s.skipped_bytes >= 4


def test_wrong_sensor_count_is_corrupt():
    d = al.FrameDecoder(N)
    out = d.feed(frame_bytes(0, n=N - 1) + frame_bytes(1))
    assert [x.seq for x in out] == [1]
    assert d.stats.corrupt >= 1


def test_board_restart_accepted_after_many_out_of_order_frames():
    d = al.FrameDecoder(N, restart_after=5)
    d.feed(frame_bytes(1000))
    out = d.feed(b"".join(frame_bytes(k) for k in range(8)))
    assert [x.seq for x in out] == [4, 5, 6, 7]
    assert d.stats.restarts == 1 and d.stats.out_of_order == 4


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=3000), st.integers(1, 700))
def test_random_bytes_never_raise(data, chunk):
    d = al.FrameDecoder(N)
    for i in range(0, len(data), chunk):
        assert d.feed(data[i : i + chunk]) == []  # random bytes never pass the CRC
    s = d.stats
    assert s.frames == 0
    assert s.skipped_bytes <= len(data)


_damage = st.sampled_from(["ok", "ok", "ok", "corrupt", "truncate", "drop_sync"])


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(st.integers(0, 40), _damage, st.integers(0, 10_000)), min_size=1,
             max_size=12),
    st.binary(max_size=20),
    st.integers(1, 1000),
)
def test_damaged_streams_deliver_exactly_the_intact_in_order_frames(items, junk, chunk):
    n = 8  # small frames keep the property test fast
    stream = bytearray(junk)
    intact = []
    for seq, damage, pos in items:
        raw, status = raw_frame(seq, n)
        b = bytearray(al.encode_frame(seq, seq * 10, raw, status))
        if damage == "corrupt":
            i = 2 + pos % (len(b) - 2)
            b[i] ^= 1 << (pos % 8)
        elif damage == "truncate":
            b = b[: 1 + pos % (len(b) - 1)]
        elif damage == "drop_sync":
            # the sync bytes are garbled (not removed: junk or a truncated frame ending
            # in SYNC followed by a sync-less frame would rightly decode as intact)
            b[0:2] = b"\x00\x00"
        else:
            intact.append(seq)
        stream += b
    expected, last = [], None
    for seq in intact:
        if last is None or seq > last:
            expected.append(seq)
            last = seq
    d = al.FrameDecoder(n, restart_after=None)
    out = []
    for i in range(0, len(stream), chunk):
        out += d.feed(bytes(stream[i : i + chunk]))
    assert [f.seq for f in out] == expected
    for f in out:
        raw, _ = raw_frame(f.seq, n)
        np.testing.assert_array_equal(f.raw, raw)
    assert d.stats.frames == len(expected)
    assert d.stats.out_of_order == len(intact) - len(expected)
    damaged = len(items) - len(intact)
    if damaged == 0 and not junk:
        assert d.stats.corrupt == d.stats.truncated == d.stats.skipped_bytes == 0


# -- scaling and files -----------------------------------------------------------------------


def test_ak8963_axis_map_and_scale():
    amap = al.check_axis_map(al.AK8963_IN_MPU9250, 1)
    raw = np.array([[100, -200, 300]])
    b = al.raw_to_world(raw, amap)
    # world x = sensor y, world y = sensor x, world z = -sensor z; 0.15 µT/LSB
    np.testing.assert_allclose(b, [[-200 * 0.15e-6, 100 * 0.15e-6, -300 * 0.15e-6]])
    np.testing.assert_array_equal(al.world_to_raw(b, amap), raw)


@given(st.lists(st.floats(-4.9e-3, 4.9e-3), min_size=3, max_size=3),
       st.permutations([0, 1, 2]), st.lists(st.sampled_from([-1.0, 1.0]), min_size=3,
                                            max_size=3))
def test_world_raw_roundtrip_within_one_lsb(b, perm, signs):
    amap = np.zeros((3, 3))
    amap[np.arange(3), perm] = signs
    amap = al.check_axis_map(amap, 1)
    back = al.raw_to_world(al.world_to_raw([b], amap), amap)
    assert np.all(np.abs(back - b) <= 0.5 * al.LSB_T + 1e-15)


def test_axis_map_must_be_signed_permutation():
    with pytest.raises(ValueError, match="signed permutation"):
        al.check_axis_map(np.diag([1.0, 2.0, 1.0]), 2)
    with pytest.raises(ValueError, match="shape"):
        al.check_axis_map(np.eye(2), 2)


def test_saturated_or_flagged_sensors_invalid():
    raw = np.array([[0, 0, 0], [32760, 0, 0], [0, 0, 5], [0, -32767, 0]])
    status = np.array([0, 0, al.STATUS_NO_DATA, 0], np.uint8)
    np.testing.assert_array_equal(al.status_valid(raw, status), [True, False, False, False])


def test_layout_calibration_background_files(tmp_path):
    import json

    pos = np.random.default_rng(0).normal(size=(4, 3))
    amap = np.broadcast_to(np.eye(3), (4, 3, 3)).tolist()
    (tmp_path / "layout.json").write_text(json.dumps({"sensor_positions": pos.tolist(),
                                                      "axis_map": amap}))
    p2, a2 = al.load_layout(tmp_path / "layout.json")
    np.testing.assert_allclose(p2, pos)
    np.testing.assert_array_equal(a2, np.broadcast_to(np.eye(3), (4, 3, 3)))
    from core.types import SensorCalibration

    cal = SensorCalibration(np.ones((4, 3)) * 1e-6, np.broadcast_to(np.eye(3) * 1.1, (4, 3, 3)))
    al.save_calibration(tmp_path / "cal.npz", cal)
    c2 = al.load_calibration(tmp_path / "cal.npz", 4)
    np.testing.assert_allclose(c2.gain, cal.gain)
    with pytest.raises(ValueError, match="offset must have shape"):
        al.load_calibration(tmp_path / "cal.npz", 5)
    al.save_background(tmp_path / "bg.npz", np.zeros((4, 3)))
    assert al.load_background(tmp_path / "bg.npz", 4).shape == (4, 3)
    with pytest.raises(ValueError, match="sensor_positions"):
        (tmp_path / "bad.json").write_text("{}")
        al.load_layout(tmp_path / "bad.json")


# -- reader and simulated board ------------------------------------------------------------------


class ChunkStream:
    """read(n) over fixed bytes, then nothing (like a stalled port with a timeout)."""

    def __init__(self, data: bytes, chunk: int = 97):
        self.buf = io.BytesIO(data)
        self.chunk = chunk

    def read(self, n):
        b = self.buf.read(min(n, self.chunk))
        if not b:
            time.sleep(0.002)
        return b


def test_reader_delivers_scaled_frames_and_counts_drops():
    frames = [frame_bytes(k) for k in range(5)]
    stream = ChunkStream(frames[0] + b"\x00garbage" + frames[2] + frames[1] + frames[3])
    arr = al.SerialMagnetometerArray(stream, period=0.01)
    got = [arr.read_frame(timeout=1.0) for _ in range(3)]
    assert [f.seq for f in got] == [0, 2, 3]
    raw, _ = raw_frame(2)
    np.testing.assert_allclose(got[1].readings, al.raw_to_world(raw, arr.axis_map))
    assert got[1].t == pytest.approx(0.02)
    assert got[1].valid.all()
    with pytest.raises(StaleFrame, match="no new frame"):
        arr.read_frame()
    assert arr.stats.out_of_order == 1 and arr.stats.skipped_bytes > 0
    arr.close()
    arr.close()


def test_stalled_stream_raises_within_one_period():
    reader, writer = al.loopback_pair()
    b = np.full((N, 3), 20e-6)
    board = al.SimulatedBoard(lambda: (b, np.ones(N, bool)), writer, n_sensors=N,
                              period=0.01).start()
    arr = al.SerialMagnetometerArray(reader, period=0.01, stale_margin=0.5)
    try:
        f = arr.read_frame(timeout=1.0)
        np.testing.assert_allclose(f.readings, b, atol=0.5 * al.LSB_T)
        board.paused.set()
        while True:  # drain what was already in flight: until 0.2 s pass without a frame
            try:
                arr.read_frame(timeout=0.2)
            except StaleFrame:
                break
        t0 = time.monotonic()
        # what a read with the default timeout waits: one period + margin after the call
        # (the last frame's due time is long past), not a hang
        waits_s = arr.stale_rule.deadline(t0) - t0
        assert waits_s == pytest.approx(0.01 * (1 + 0.5))
        with pytest.raises(StaleFrame, match="no new frame within"):
            arr.read_frame()
        print(f"stalled read raised after {time.monotonic() - t0:.3f} s (waits {waits_s} s)")
        board.paused.clear()
        assert arr.read_frame(timeout=1.0).seq > f.seq
    finally:
        board.stop()
        board.stop()
        arr.close()
        writer.close()


def test_board_flags_saturation_and_invalid_sensors():
    reader, writer = al.loopback_pair()
    b = np.zeros((N, 3))
    b[3, 0] = 6e-3  # beyond the AK8963's ±4.912 mT
    valid = np.ones(N, bool)
    valid[7] = False
    board = al.SimulatedBoard(lambda: (b, valid), writer, n_sensors=N, period=None)
    writer.write(board.encode_next())
    arr = al.SerialMagnetometerArray(reader)
    try:
        f = arr.read_frame(timeout=1.0)
        assert not f.valid[3] and not f.valid[7] and f.valid.sum() == N - 2
    finally:
        arr.close()
        writer.close()


def test_capture_background_averages_valid_samples():
    reader, writer = al.loopback_pair()
    rng = np.random.default_rng(1)
    base = rng.normal(0, 40e-6, (N, 3))
    noise = 1.5e-6

    def src():
        return base + noise * rng.standard_normal((N, 3)), np.ones(N, bool)

    board = al.SimulatedBoard(src, writer, n_sensors=N, period=None).start()
    arr = al.SerialMagnetometerArray(reader, queue_frames=1000)
    try:
        mean, std, cnt = al.capture_background(arr, 100, progress=False)
    finally:
        board.stop()
        arr.close()
        writer.close()
    assert np.all(cnt == 100)
    assert np.abs(mean - base).max() < 6 * noise / np.sqrt(100) + al.LSB_T
    assert 0.5 * noise < np.median(std) < 2 * noise


def test_given_stream_that_fails_is_a_fault_on_every_read():
    """A stream the reader cannot reopen (the peer closed it): a fault, never a stall."""
    reader, writer = al.loopback_pair()
    writer.write(frame_bytes(0))
    arr = al.SerialMagnetometerArray(reader)
    try:
        assert arr.read_frame(timeout=2.0).seq == 0
        writer.close()
        with pytest.raises(DeviceFault, match="peer closed"):
            _until_raises(arr)
        with pytest.raises(DeviceFault, match="ConnectionResetError"):
            arr.read_frame(timeout=0.0)  # and on every read after
    finally:
        arr.close()


def test_reader_thread_that_dies_is_a_fault_on_the_next_read():
    class Broken:
        def read(self, n):
            raise RuntimeError("decoder bug")

    arr = al.SerialMagnetometerArray(Broken())
    try:
        with pytest.raises(DeviceFault, match="stopped: RuntimeError: decoder bug"):
            _until_raises(arr)
        assert not arr.link_up
    finally:
        arr.close()
    with pytest.raises(DeviceClosed):
        arr.read_frame()


def _until_raises(arr, cap_s=10.0):
    """read_frame until it raises something other than StaleFrame (a generous cap)."""
    end = time.monotonic() + cap_s
    while time.monotonic() < end:
        try:
            arr.read_frame(timeout=0.5)
        except StaleFrame:
            continue
    raise AssertionError(f"no fault within {cap_s} s")


# -- staleness with a bridge that holds bytes (FTDI latency timer) ----------------------------


def _ftdi_arrivals(gen, hold):
    """Host arrival time of each frame generated at ``gen`` (s) through a bridge that holds
    bytes until the oldest is ``hold`` s old and then hands them all over."""
    out, first = [], None
    for g in gen:
        if first is not None and g >= first + hold:
            first = None
        if first is None:
            first = g
        out.append(first + hold)
    return np.array(out)


def _false_stales(rule_factory, gen, arrival):
    """Reads by a consumer that asks again as soon as it has a frame: how many would give
    up (StaleFrame) before the next frame arrived."""
    rule = rule_factory()
    stale = 0
    for k in range(len(gen) - 1):
        rule.note(arrival[k], gen[k])
        call = arrival[k]  # the consumer takes frame k the moment it arrives, asks again
        if k + 1 < len(gen) and arrival[k + 1] <= call:
            continue  # frame k+1 came in the same burst: in the queue already
        if arrival[k + 1] > rule.deadline(call):
            stale += 1
    return stale


@pytest.mark.parametrize("drift_ppm", [0.0, 100.0, -100.0])
def test_stale_rule_allows_16_ms_bursts_but_not_a_stall(drift_ppm):
    period, hold = 0.01, 0.016
    rng = np.random.default_rng(3)
    board = np.arange(2000) * period  # the board's timestamps
    host_gen = board * (1 + drift_ppm * 1e-6) + 5.0  # the same instants, host clock
    arrival = _ftdi_arrivals(host_gen, hold) + rng.uniform(0, 0.004, len(board))
    arrival = np.maximum.accumulate(arrival)  # a byte stream keeps its order
    assert (np.diff(arrival) > 1.5 * period).sum() > 500  # bursts: gaps of 20 ms
    old = _false_stales(lambda: al.StaleRule(period, 0.5, 0.0), board, arrival)
    new = _false_stales(lambda: al.StaleRule(period, 0.5, hold), board, arrival)
    assert old > 500  # the 15 ms rule trips on every burst
    assert new == 0
    # a stall: no frame after the last one; the deadline is bounded by board time
    rule = al.StaleRule(period, 0.5, hold)
    for g, a in zip(board, arrival, strict=True):
        rule.note(a, g)
    due = rule.due()
    assert due is not None
    assert due <= arrival[-1] + period * 1.5 + hold + 1e-9
    assert rule.deadline(due + 1.0) == pytest.approx(due + 1.0 + period * 1.5)


# -- a real serial line: the simulated board behind a pty ---------------------------------------

NP = 16  # sensors on the pty board (small frames: 133 bytes)
B_PTY = np.linspace(-40e-6, 40e-6, NP * 3).reshape(NP, 3)


@pytest.fixture
def pty_board():
    from hardware.sim.board import PtyBoard

    boards = []

    def make(**kw):
        kw.setdefault("period", 0.01)
        b = PtyBoard(lambda: (B_PTY, np.ones(NP, bool)), n_sensors=NP, **kw)
        boards.append(b)
        return b.start()

    yield make
    for b in boards:
        b.stop()
        b.stop()  # twice-safe


def _pty_reader(board, **kw):
    kw.setdefault("reopen_interval_s", 0.1)
    return al.SerialMagnetometerArray(port=board.port, sensor_positions=np.zeros((NP, 3)),
                                      **kw)


def _frames_until(arr, pred, cap_s=10.0):
    """Frames read (timeout 1 s each) until ``pred(frame)``; faults and stalls are retried
    until the generous cap."""
    got = []
    end = time.monotonic() + cap_s
    while time.monotonic() < end:
        try:
            f = arr.read_frame(timeout=1.0)
        except (StaleFrame, DeviceFault):
            continue
        got.append(f)
        if pred(f):
            return got
    raise AssertionError(f"condition not met within {cap_s} s; stats {arr.stats.as_dict()}")


def test_pty_board_streams_through_pyserial(pty_board):
    import os

    board = pty_board()
    assert os.path.islink(board.port) and os.readlink(board.port) == board.slave_path
    arr = _pty_reader(board)
    try:
        got = [arr.read_frame(timeout=2.0) for _ in range(20)]
        seqs = [f.seq for f in got]
        assert seqs == list(range(seqs[0], seqs[0] + 20))
        np.testing.assert_allclose(got[-1].readings, B_PTY, atol=0.5 * al.LSB_T)
        assert got[-1].valid.all()
        assert arr.stats.dropped == 0 and arr.stats.link_drops == 0
    finally:
        arr.close()


def test_pty_corrupt_frames_are_rejected_and_counted(pty_board):
    board = pty_board()
    arr = _pty_reader(board)
    try:
        first = arr.read_frame(timeout=2.0).seq
        board.corrupt_next(3)
        got = _frames_until(arr, lambda f: len(board.board.damaged) == 3
                            and f.seq > board.board.damaged[-1][0] + 2)
        bad = [s for s, kind in board.board.damaged]
        assert [k for _, k in board.board.damaged] == ["corrupt"] * 3
        seqs = [first] + [f.seq for f in got]
        assert not set(bad) & set(seqs)  # the CRC rejected every damaged frame
        assert sorted(set(range(first, seqs[-1] + 1)) - set(seqs)) == bad  # and only those
        assert arr.stats.corrupt == 3 and arr.stats.truncated == 0
        assert arr.stats.missed == 3
    finally:
        arr.close()


def test_pty_truncated_frames_are_rejected_and_counted(pty_board):
    board = pty_board()
    arr = _pty_reader(board)
    try:
        first = arr.read_frame(timeout=2.0).seq
        board.truncate_next(2)
        got = _frames_until(arr, lambda f: len(board.board.damaged) == 2
                            and f.seq > board.board.damaged[-1][0] + 2)
        bad = [s for s, _ in board.board.damaged]
        seqs = [first] + [f.seq for f in got]
        assert sorted(set(range(first, seqs[-1] + 1)) - set(seqs)) == bad
        assert arr.stats.truncated == 2 and arr.stats.corrupt == 0
        np.testing.assert_allclose(got[-1].readings, B_PTY, atol=0.5 * al.LSB_T)
    finally:
        arr.close()


def test_pty_drop_is_a_fault_while_gone_then_frames_again(pty_board):
    board = pty_board()
    arr = _pty_reader(board)
    try:
        before = _frames_until(arr, lambda f: f.seq >= 10)[-1]
        board.drop()
        # the fault comes (an event, awaited with a generous cap), naming the port
        with pytest.raises(DeviceFault, match=re.escape(repr(board.port)) + " is gone") as e:
            end = time.monotonic() + 10.0
            while time.monotonic() < end:
                try:
                    arr.read_frame(timeout=1.0)  # frames decoded before the drop come first
                except StaleFrame:
                    pass
        assert "reopening every 0.1 s" in str(e.value)
        assert not arr.link_up and arr.stats.link_drops == 1
        # while gone: a fault on every read (not a stall, not a hang), naming the error
        for _ in range(3):
            with pytest.raises(DeviceFault, match="No such file or directory"):
                arr.read_frame(timeout=1.0)
        board.paused.set()  # (so that its first frame after the restart is seen)
        board.reconnect()  # the same name, a new pty, the board restarted (seq from 0)
        end = time.monotonic() + 10.0
        while not arr.link_up and time.monotonic() < end:
            with contextlib.suppress(DeviceFault, StaleFrame):
                arr.read_frame(timeout=0.2)
        assert arr.link_up and arr.stats.reopens == 1 and arr.stats.link_drops == 1
        board.paused.clear()
        after = _frames_until(arr, lambda f: True)
        assert after[0].seq == 0  # the restarted board's sequence, accepted at once
        assert after[0].t > before.t  # t keeps increasing across the board's restart
        assert arr.stats.out_of_order == 0
    finally:
        arr.close()


def test_replaced_device_node_is_a_drop(tmp_path):
    """The name now points at another device while the old one just went silent (no read
    error): the reader notices the node changed and reopens it."""
    import os
    import tty

    fds = []
    try:
        m1, s1 = os.openpty()
        fds += [m1, s1]
        tty.setraw(s1)
        link = tmp_path / "ttyACM0"
        os.symlink(os.ttyname(s1), link)
        os.write(m1, frame_bytes(0, n=NP) + frame_bytes(1, n=NP))
        arr = al.SerialMagnetometerArray(port=str(link), sensor_positions=np.zeros((NP, 3)),
                                         reopen_interval_s=0.1)
        try:
            m2, s2 = os.openpty()
            fds += [m2, s2]
            tty.setraw(s2)
            os.unlink(link)
            os.symlink(os.ttyname(s2), link)
            end = time.monotonic() + 10.0
            while arr.stats.reopens == 0 and time.monotonic() < end:
                with contextlib.suppress(StaleFrame, DeviceFault):
                    arr.read_frame(timeout=0.5)
            assert arr.stats.link_drops == 1 and arr.stats.reopens == 1
            os.write(m2, frame_bytes(50, n=NP))
            f = _frames_until(arr, lambda f: f.seq == 50)[-1]
            assert f.seq == 50
        finally:
            arr.close()
    finally:
        for fd in fds:
            os.close(fd)


def test_pty_bursts_deliver_every_frame_and_a_real_stall_is_stale(pty_board):
    """A bridge holding bytes 16 ms (frames in bursts): every frame arrives, in order; a
    stall of the board is a StaleFrame; frames again after it."""
    board = pty_board(hold_s=0.016)
    arr = _pty_reader(board, latency_s=0.016)
    try:
        got = [arr.read_frame(timeout=2.0) for _ in range(40)]
        seqs = [f.seq for f in got]
        assert seqs == list(range(seqs[0], seqs[0] + 40))
        assert arr.stats.missed == 0 and arr.stats.dropped == 0
        board.paused.set()
        with pytest.raises(StaleFrame, match="latency allowance 0.016 s"):
            for _ in range(1000):  # drain what was in flight; the default timeout bounds each
                arr.read_frame()
        board.paused.clear()
        assert _frames_until(arr, lambda f: True)[-1].seq > seqs[-1]
    finally:
        arr.close()


def test_documented_example_frame_matches_the_encoder():
    """docs/hardware.md's byte-level example frame is what encode_frame sends."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "hardware.md").read_text()
    section = doc.split("### Example frame", 1)[1].split("\n### ", 1)[0]
    rows = re.findall(r"^\| (\d+) \| `([0-9A-F ]+)` \|", section, re.M)
    assert len(rows) >= 10
    documented = b""
    for offset, hexbytes in rows:
        assert int(offset) == len(documented)  # offsets are contiguous
        documented += bytes.fromhex(hexbytes)
    raw = np.array([[100, -200, 300], [0, 0, 0]])
    status = np.array([0, al.STATUS_NO_DATA], np.uint8)
    assert documented == al.encode_frame(7, 70_000, raw, status)
    (f,) = al.FrameDecoder(2).feed(documented)
    amap = al.check_axis_map(al.AK8963_IN_MPU9250, 2)
    np.testing.assert_allclose(al.raw_to_world(f.raw, amap)[0], [-30e-6, 15e-6, -45e-6])
    np.testing.assert_array_equal(al.status_valid(f.raw, f.status), [True, False])
    assert "0xD8FF893C" in section and f"{zlib.crc32(documented[2:31]):08X}" == "D8FF893C"


def test_board_skips_periods_while_its_source_is_stale():
    """A stalled simulated array gives no frame that period; the board keeps running."""
    calls = {"n": 0}
    b = np.zeros((N, 3))

    def src():  # frames at calls 1–2 and 6–8; stale at 3–5 and from 9 on
        calls["n"] += 1
        if 3 <= calls["n"] < 6 or calls["n"] > 8:
            raise StaleFrame("sim array stalled")
        return b, np.ones(N, bool)

    reader, writer = al.loopback_pair()
    board = al.SimulatedBoard(src, writer, n_sensors=N, period=None)
    arr = al.SerialMagnetometerArray(reader)
    board.start()
    try:
        # the reader keeps the newest frame: on a loaded machine it may not see each one
        got = [arr.read_frame(timeout=30.0).seq]
        while got[-1] < 4:
            got.append(arr.read_frame(timeout=30.0).seq)
        wait_for(lambda: board.skipped >= 4, 30, "the stale periods after the last frame")
    finally:
        board.stop()
        arr.close()
        writer.close()
    # seq counts frames sent, not periods: five frames, 0…4, whatever the reader kept
    assert got == sorted(set(got)) and got[-1] == 4 and board.sent == 5
    assert board.error is None
