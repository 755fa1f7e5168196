"""The magnetometer array's serial/USB link: frame format, decoder, reader, simulated board.

The paper's array is 80 MPU9250 (AK8963 magnetometer) on USB–I²C adaptors; ours
is read by an acquisition board that streams one binary frame per sample period
(100 Hz) over a serial/USB-CDC byte stream. Frame layout (little-endian)::

    offset  size     field
    0       2        sync  0xA5 0x5A
    2       1        version (1)
    3       2        N, sensor count (u16; 80 for the paper's array)
    5       4        seq, frame sequence number (u32, +1 per frame)
    9       8        timestamp, µs on the board's clock (u64)
    17      6·N      raw field, N × (x, y, z) int16, AK8963 LSB, *sensor* axes
    17+6N   N        status per sensor (bit 0 HOFL overflow, bit 1 no data /
                     sensor not answering, bit 2 I²C error, bits 3–7 reserved)
    17+7N   4        CRC-32 (zlib/IEEE 802.3) over bytes 2 … 17+7N−1 (all but sync)

581 bytes per frame for N = 80, i.e. 58 kB/s at 100 Hz: USB-CDC (baud rate
irrelevant) or a UART at ≥ 921 600 baud.

Scale: AK8963 at 16-bit output, 0.15 µT/LSB (range ±4912 µT ↔ ±32760 LSB,
AK8963 datasheet). Axis mapping: ``B_world = axis_map[i] · B_sensor`` with a
3×3 signed permutation per sensor (default :data:`AK8963_IN_MPU9250`: the
AK8963 die inside an MPU9250 has x and y swapped and z reversed with respect to
the package's accelerometer axes, which we mount along the bed axes).

The decoder resynchronises on the sync bytes; frames with a bad header or CRC
(corrupt or truncated) and frames whose seq does not increase (out of order)
are counted and dropped, never raised.

The reader (:class:`SerialMagnetometerArray`) survives what USB bridges do: when the
port fails (a read raises, or the device node disappears or is replaced) every
``read_frame`` raises :class:`DeviceFault` naming the port and the error while it is
gone, and the reader thread reopens it every ``reopen_interval_s`` until it is back
(``stats.link_drops``, ``stats.reopens``). Staleness allows for a bridge that holds
bytes back (an FTDI's latency timer, 16 ms by default): the next frame is due one
period (plus margin) after the last one *by the board's clock*, plus ``latency_s``.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import socket
import struct
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.layout import grid_positions
from core.types import MagFrame, SensorCalibration
from hardware.base import (
    DeviceClosed,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
    MagnetometerArray,
    StaleFrame,
)

log = logging.getLogger(__name__)

SYNC = b"\xa5\x5a"
VERSION = 1
_HEADER = struct.Struct("<2sBHIQ")
HEADER_SIZE = _HEADER.size  # 17
CRC_SIZE = 4
MAX_SENSORS = 1024

LSB_T = 0.15e-6  # T per LSB, AK8963 16-bit output
RAW_LIMIT = 32760  # |raw| of the AK8963's ±4912 µT range

STATUS_OVERFLOW = 0x01  # HOFL: magnetic sensor overflow
STATUS_NO_DATA = 0x02  # data not ready / sensor not answering
STATUS_I2C_ERROR = 0x04

#: sensor → world for an MPU9250's AK8963 when the package's accel axes are the bed axes
AK8963_IN_MPU9250 = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def frame_size(n_sensors: int) -> int:
    return HEADER_SIZE + 7 * n_sensors + CRC_SIZE


def encode_frame(seq: int, timestamp_us: int, raw, status=None) -> bytes:
    """One frame: raw (N, 3) int16 AK8963 LSB in sensor axes, status (N,) uint8."""
    r = np.asarray(raw)
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"raw must have shape (N, 3), got {r.shape}")
    n = r.shape[0]
    if not 1 <= n <= MAX_SENSORS:
        raise ValueError(f"sensor count must be in [1, {MAX_SENSORS}], got {n}")
    if np.any(r < -32768) or np.any(r > 32767):
        raise ValueError("raw values must fit int16 [-32768, 32767]")
    s = np.zeros(n, np.uint8) if status is None else np.asarray(status)
    if s.shape != (n,):
        raise ValueError(f"status must have shape ({n},), got {s.shape}")
    if not 0 <= seq < 2**32:
        raise ValueError(f"seq must be in [0, 2**32), got {seq}")
    if not 0 <= timestamp_us < 2**64:
        raise ValueError(f"timestamp_us must be in [0, 2**64), got {timestamp_us}")
    body = (
        _HEADER.pack(SYNC, VERSION, n, int(seq), int(timestamp_us))[2:]
        + r.astype("<i2").tobytes()
        + s.astype(np.uint8).tobytes()
    )
    return SYNC + body + struct.pack("<I", zlib.crc32(body))


@dataclass(frozen=True)
class RawFrame:
    """A decoded frame before scaling: raw (N, 3) int16 in sensor axes, status (N,) uint8."""

    seq: int
    timestamp_us: int
    raw: np.ndarray
    status: np.ndarray


@dataclass
class LinkStats:
    """Counters of the decoder (all since construction)."""

    frames: int = 0  # delivered
    corrupt: int = 0  # bad header or CRC (no frame start inside)
    truncated: int = 0  # CRC failed and another frame starts inside: a cut-off frame
    out_of_order: int = 0  # seq not increasing
    missed: int = 0  # gaps in seq between delivered frames
    restarts: int = 0  # seq restarted (board reset) after many out-of-order frames
    skipped_bytes: int = 0  # bytes discarded while searching for sync
    link_drops: int = 0  # the port failed (read error, device node gone or replaced)
    reopens: int = 0  # the port was opened again after a drop

    @property
    def dropped(self) -> int:
        return self.corrupt + self.truncated + self.out_of_order

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__} | {
            "dropped": self.dropped
        }


class FrameDecoder:
    """Incremental decoder: :meth:`feed` bytes, get the complete valid frames.

    n_sensors     : expected N (frames announcing another N are corrupt)
    restart_after : after this many consecutive out-of-order frames, accept the new
                    sequence (the board was reset); None never
    """

    def __init__(self, n_sensors: int, restart_after: int | None = 100):
        if not 1 <= n_sensors <= MAX_SENSORS:
            raise ValueError(f"n_sensors must be in [1, {MAX_SENSORS}], got {n_sensors}")
        self.n = n_sensors
        self.size = frame_size(n_sensors)
        self.restart_after = restart_after
        self.stats = LinkStats()
        self.last_seq: int | None = None
        self._ooo_run = 0
        self._buf = bytearray()

    def resync(self) -> None:
        """Forget the partial frame and the last seq (the link was reopened: the bytes
        before are gone, and the board may have restarted its sequence)."""
        self.stats.skipped_bytes += len(self._buf)
        self._buf.clear()
        self.last_seq = None
        self._ooo_run = 0

    def _header_ok(self, buf, i: int) -> bool:
        return buf[i + 2] == VERSION and int.from_bytes(buf[i + 3 : i + 5], "little") == self.n

    def feed(self, data: bytes) -> list[RawFrame]:
        buf = self._buf
        buf += data
        out: list[RawFrame] = []
        st = self.stats
        while True:
            i = buf.find(SYNC)
            if i < 0:
                # keep a trailing first sync byte, it may be completed by the next chunk
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                st.skipped_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i > 0:
                st.skipped_bytes += i
                del buf[:i]
            if len(buf) < 5:
                break
            if not self._header_ok(buf, 0):
                st.corrupt += 1
                del buf[:1]
                continue
            if len(buf) < self.size:
                break
            body = bytes(buf[2 : self.size - CRC_SIZE])
            (crc,) = struct.unpack_from("<I", buf, self.size - CRC_SIZE)
            if zlib.crc32(body) != crc:
                if self._frame_start_inside(buf):
                    st.truncated += 1
                else:
                    st.corrupt += 1
                del buf[:1]
                continue
            del buf[: self.size]
            f = self._parse(body)
            if self._accept(f.seq):
                out.append(f)
        return out

    def _frame_start_inside(self, buf) -> bool:
        j = buf.find(SYNC, 1, self.size)
        while 0 < j <= self.size - 5:
            if self._header_ok(buf, j):
                return True
            j = buf.find(SYNC, j + 1, self.size)
        return False

    def _parse(self, body: bytes) -> RawFrame:
        _, n, seq, ts = struct.unpack_from("<BHIQ", body, 0)
        o = HEADER_SIZE - 2
        raw = np.frombuffer(body, "<i2", 3 * n, o).reshape(n, 3).astype(np.int16)
        status = np.frombuffer(body, np.uint8, n, o + 6 * n).copy()
        return RawFrame(seq, ts, raw, status)

    def _accept(self, seq: int) -> bool:
        st = self.stats
        if self.last_seq is not None and seq <= self.last_seq:
            self._ooo_run += 1
            if self.restart_after is None or self._ooo_run < self.restart_after:
                st.out_of_order += 1
                return False
            st.restarts += 1
        elif self.last_seq is not None:
            st.missed += seq - self.last_seq - 1
        self._ooo_run = 0
        self.last_seq = seq
        st.frames += 1
        return True


# --------------------------------------------------------------------------
# Scaling, layout and calibration files
# --------------------------------------------------------------------------


def check_axis_map(axis_map, n: int) -> np.ndarray:
    """(N, 3, 3) signed permutations sensor → world (a single (3, 3) is broadcast)."""
    a = np.asarray(axis_map, dtype=float)
    if a.shape == (3, 3):
        a = np.broadcast_to(a, (n, 3, 3)).copy()
    if a.shape != (n, 3, 3):
        raise ValueError(f"axis_map must have shape (3, 3) or ({n}, 3, 3), got {a.shape}")
    ok = (
        np.all(np.isin(a, (-1.0, 0.0, 1.0)), axis=(1, 2))
        & np.all(np.abs(a).sum(axis=1) == 1, axis=1)
        & np.all(np.abs(a).sum(axis=2) == 1, axis=1)
    )
    if not np.all(ok):
        bad = np.flatnonzero(~ok)[:5].tolist()
        raise ValueError(f"axis_map of sensors {bad} is not a signed permutation matrix")
    return a


def raw_to_world(raw, axis_map: np.ndarray) -> np.ndarray:
    """(N, 3) T in world axes from raw (N, 3) LSB in sensor axes."""
    return np.einsum("nij,nj->ni", axis_map, np.asarray(raw, dtype=float)) * LSB_T


def world_to_raw(b_world, axis_map: np.ndarray) -> np.ndarray:
    """Inverse of :func:`raw_to_world`, rounded and clipped to int16 (what a board sends)."""
    r = np.einsum("nji,nj->ni", axis_map, np.asarray(b_world, dtype=float)) / LSB_T
    return np.clip(np.rint(r), -32768, 32767).astype(np.int16)


def status_valid(raw: np.ndarray, status: np.ndarray) -> np.ndarray:
    """(N,) bool: no status bit set and no axis at the AK8963's range limit."""
    return (status == 0) & np.all(np.abs(raw.astype(np.int32)) < RAW_LIMIT, axis=1)


def _load_mapping(path: Path) -> dict:
    if path.suffix.lower() == ".json":
        with path.open() as f:
            return json.load(f)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def load_layout(path, default_axis_map=AK8963_IN_MPU9250) -> tuple[np.ndarray, np.ndarray]:
    """Sensor layout file (JSON or NPZ): ``sensor_positions`` (N, 3) m, optional ``axis_map``."""
    path = Path(path)
    d = _load_mapping(path)
    if "sensor_positions" not in d:
        raise ValueError(f"{path}: missing key 'sensor_positions' ((N, 3) m)")
    pos = np.asarray(d["sensor_positions"], dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) < 1:
        raise ValueError(f"{path}: sensor_positions must have shape (N, 3), got {pos.shape}")
    amap = check_axis_map(d.get("axis_map", default_axis_map), len(pos))
    return pos, amap


def save_calibration(path, cal: SensorCalibration) -> None:
    np.savez(Path(path), offset=np.asarray(cal.offset), gain=np.asarray(cal.gain))


def load_calibration(path, n: int) -> SensorCalibration:
    """Calibration file (NPZ or JSON): ``offset`` (N, 3) T, ``gain`` (N, 3, 3)."""
    path = Path(path)
    d = _load_mapping(path)
    for k in ("offset", "gain"):
        if k not in d:
            raise ValueError(f"{path}: missing key {k!r}")
    off = np.asarray(d["offset"], dtype=float)
    gain = np.asarray(d["gain"], dtype=float)
    if off.shape != (n, 3):
        raise ValueError(f"{path}: offset must have shape ({n}, 3), got {off.shape}")
    if gain.shape != (n, 3, 3):
        raise ValueError(f"{path}: gain must have shape ({n}, 3, 3), got {gain.shape}")
    if np.any(np.abs(np.linalg.det(gain)) < 1e-6):
        raise ValueError(f"{path}: a gain matrix is singular")
    return SensorCalibration(off, gain)


def save_background(path, background, std=None, count=None, sensor_positions=None) -> None:
    extra = {}
    if std is not None:
        extra["background_std"] = np.asarray(std)
    if count is not None:
        extra["count"] = np.asarray(count)
    if sensor_positions is not None:
        extra["sensor_positions"] = np.asarray(sensor_positions)
    extra["background"] = np.asarray(background)
    np.savez(Path(path), **extra)  # type: ignore[arg-type]  # numpy stub: **kwds


def load_background(path, n: int) -> np.ndarray:
    """Background file (NPZ/JSON): ``background`` (N, 3) T, raw readings with no magnet."""
    path = Path(path)
    d = _load_mapping(path)
    if "background" not in d:
        raise ValueError(f"{path}: missing key 'background'")
    b = np.asarray(d["background"], dtype=float)
    if b.shape != (n, 3):
        raise ValueError(f"{path}: background must have shape ({n}, 3), got {b.shape}")
    return b


def capture_background(array: MagnetometerArray, n_frames: int = 200, progress: bool = True):
    """Mean (N, 3) T, std (N, 3) T and valid-sample count (N,) over ``n_frames`` frames."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    n = len(array.sensor_positions)
    s = np.zeros((n, 3))
    s2 = np.zeros((n, 3))
    cnt = np.zeros(n, dtype=int)
    it = range(n_frames)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="background", unit="frame")
    for _ in it:
        f = array.read_frame(timeout=max(1.0, 5 * array.period))
        v = f.valid
        s[v] += f.readings[v]
        s2[v] += f.readings[v] ** 2
        cnt += v
    c = np.maximum(cnt, 1)[:, None]
    mean = s / c
    std = np.sqrt(np.maximum(s2 / c - mean**2, 0.0))
    mean[cnt == 0] = np.nan
    return mean, std, cnt


# --------------------------------------------------------------------------
# Byte streams
# --------------------------------------------------------------------------


class SocketStream:
    """``read(n)`` over one end of a socket pair (returns b"" after ``timeout`` s).

    The peer closing its end raises :class:`ConnectionResetError` (an ``OSError``, as a
    serial port's failure is): an empty read means "no data yet", never "gone".
    """

    def __init__(self, sock: socket.socket, timeout: float | None = 0.02):
        self.sock = sock
        sock.settimeout(timeout)

    def read(self, n: int) -> bytes:
        try:
            data = self.sock.recv(n)
        except (TimeoutError, BlockingIOError):
            return b""
        if not data:
            raise ConnectionResetError("socket stream: the peer closed the link")
        return data

    def write(self, data: bytes) -> int:
        self.sock.sendall(data)
        return len(data)

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:  # not connected any more: nothing to shut down
            pass
        self.sock.close()


def loopback_pair(timeout: float = 0.02) -> tuple[SocketStream, SocketStream]:
    """(reader, writer): a byte pipe standing in for the board's USB link.

    The reader's ``read`` returns b"" after ``timeout`` s without data; the writer blocks
    while the pipe is full (as a USB-CDC device is flow-controlled by its host).
    """
    a, b = socket.socketpair()
    return SocketStream(a, timeout), SocketStream(b, None)


def open_serial(port: str, baudrate: int, timeout: float = 0.02):
    """Open ``port`` with pyserial (imported lazily); :class:`DeviceUnavailable` if not."""
    try:
        import serial  # type: ignore[import-not-found]
    except ImportError as e:
        raise DeviceUnavailable(
            f"array (serial): setting array.port={port!r} needs pyserial, which is not "
            f"installed (pip install pyserial): {e}"
        ) from e
    try:
        return serial.Serial(port, baudrate=baudrate, timeout=timeout)
    except Exception as e:  # noqa: BLE001 - pyserial raises SerialException/OSError/ValueError
        raise DeviceUnavailable(
            f"array (serial): cannot open array.port={port!r} at array.baud={baudrate}: {e}"
        ) from e


def _node_id(path: str) -> tuple[int, int] | None:
    """(st_rdev, st_ino) of the device node ``path`` now (symlinks followed), None if gone."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_rdev, st.st_ino


# --------------------------------------------------------------------------
# The reader
# --------------------------------------------------------------------------

#: default allowance for a USB–serial bridge that holds bytes back (s): an FTDI's
#: latency timer is 16 ms by default (/sys/bus/usb-serial/devices/ttyUSB*/latency_timer)
DEFAULT_LATENCY_S = 0.016
#: default time between attempts to reopen a failed port (s)
DEFAULT_REOPEN_INTERVAL_S = 0.5
#: frames over which the board-clock → host-clock offset is estimated (minimum delay)
_OFFSET_WINDOW = 128


class StaleRule:
    """When the next frame is overdue, judged by the board's own timestamps (pure).

    A USB bridge may hold bytes for up to ``latency_s`` (an FTDI's latency timer) and
    then hand over several frames at once, so the time between *arrivals* is no measure
    of a stall. The board stamps each frame: the frame after the last one (seq + 1) is
    made ``period`` later on the board's clock. Mapped onto the host's clock with the
    smallest arrival delay seen over the last ``window`` frames (the least-held frame:
    an estimate of the clock offset, as NTP's minimum filter; it follows drift), it is
    due by::

        due = t_last + min(arrival − t) + period·(1 + stale_margin) + latency_s

    and a consumer that asks at ``call`` waits until ``max(call + period·(1 +
    stale_margin), due)``: never shorter than the plain per-call rule. All times s.
    """

    def __init__(self, period: float, stale_margin: float, latency_s: float,
                 window: int = _OFFSET_WINDOW):
        self.period = float(period)
        self.stale_margin = float(stale_margin)
        self.latency_s = float(latency_s)
        self._delays: deque[float] = deque(maxlen=window)
        self.last_t: float | None = None

    def note(self, arrival: float, t: float) -> None:
        """A frame stamped ``t`` (board clock, s) arrived at ``arrival`` (host clock, s)."""
        self._delays.append(arrival - t)
        self.last_t = t

    def reset(self) -> None:
        """The board's clock was rebased: forget the offset estimate."""
        self._delays.clear()

    def host_time(self, t: float) -> float | None:
        """Host time (s) at which the frame stamped ``t`` was sampled: ``t`` plus the
        smallest arrival delay (the clock offset, late by the least-held frame's transfer
        time); None before any frame."""
        if not self._delays:
            return None
        return t + min(self._delays)

    def due(self) -> float | None:
        """Host time by which the next frame should have arrived (None: no frame yet)."""
        if self.last_t is None or not self._delays:
            return None
        return (self.last_t + min(self._delays)
                + self.period * (1.0 + self.stale_margin) + self.latency_s)

    def deadline(self, call: float) -> float:
        """Host time until which a read that starts at ``call`` waits for a frame."""
        wait = call + self.period * (1.0 + self.stale_margin)
        due = self.due()
        return wait if due is None else max(wait, due)


class SerialMagnetometerArray(MagnetometerArray):
    """Magnetometer array read from the acquisition board's byte stream.

    stream           : any object with ``read(n) -> bytes`` that returns (possibly
                       fewer or zero bytes) within a short time, and raises ``OSError``
                       when the link fails; or None with ``port``
    port, baudrate   : open a serial port through pyserial instead; the reader reopens
                       it after a failure (a given ``stream`` cannot be reopened: its
                       failure is a fault on every later read)
    sensor_positions : (N, 3) m, bed frame
    axis_map         : (N, 3, 3) or (3, 3) sensor → world signed permutations
    calibration      : per-sensor calibration (raw world-axis T → true), identity if None
    period           : s, nominal frame period (0.01 at 100 Hz)
    stale_margin     : fraction of a period a frame may be late
    latency_s        : s, how long the USB bridge may hold bytes back (FTDI latency
                       timer: 16 ms by default; 0 for a USB-CDC board)
    reopen_interval_s: s between attempts to reopen a failed port
    queue_frames     : decoded frames kept for the consumer (oldest dropped beyond)
    latest           : :meth:`read_frame` returns the newest decoded frame and counts the
                       older ones it passes over (``superseded``): a control loop that fell
                       behind (one long tick) acts on the present, not on a backlog that
                       would keep it a tick late for ever; False (default): every frame in
                       order (captures, tests of the link)

    Readings are raw (uncalibrated) in world axes, T; ``valid`` is False for flagged or
    saturated sensors. A background thread reads and decodes; :meth:`read_frame`
    returns frames in order. With the default timeout it raises :class:`StaleFrame`
    when no frame has come by :meth:`StaleRule.deadline` (the next frame is due by
    the board's timestamps plus ``latency_s``: a burst held back by the bridge is not
    a stall); with a ``timeout`` (s) after that. While the port is gone it raises
    :class:`DeviceFault`
    (frames already decoded are delivered first); a dead reader thread is a
    :class:`DeviceFault` on every read.

    ``MagFrame.t_host`` is when the board sampled the frame on this host's
    ``time.monotonic()`` (:meth:`StaleRule.host_time`), so that the control loop pairs
    the field with the actuator's state of that moment, not of the tick that reads it.
    ``MagFrame.t`` is the board's timestamp; if the board's clock goes back, or after a
    reopen advanced by less than half the host's time (the board was reset, e.g.
    re-powered with its USB link), ``t`` continues from the last frame's plus the host
    time since, so it never decreases and the gap shows.
    """

    def __init__(
        self,
        stream=None,
        *,
        port: str | None = None,
        baudrate: int = 921600,
        sensor_positions=None,
        axis_map=AK8963_IN_MPU9250,
        calibration: SensorCalibration | None = None,
        background: np.ndarray | None = None,
        period: float = 0.01,
        stale_margin: float = 0.5,
        latency_s: float = DEFAULT_LATENCY_S,
        reopen_interval_s: float = DEFAULT_REOPEN_INTERVAL_S,
        queue_frames: int = 64,
        restart_after: int | None = 100,
        read_chunk: int = 4096,
        latest: bool = False,
    ):
        super().__init__()
        self.latest = bool(latest)
        self.superseded = 0  # older frames passed over by read_frame (latest=True)
        if sensor_positions is None:

            sensor_positions = grid_positions()
        pos = np.asarray(sensor_positions, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ValueError(f"sensor_positions must have shape (N, 3), got {pos.shape}")
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        if not stale_margin >= 0:
            raise ValueError(f"stale_margin must be >= 0, got {stale_margin}")
        if not 0 <= latency_s <= 1.0:
            raise ValueError(f"latency_s must be in [0, 1] s, got {latency_s}")
        if not 0 < reopen_interval_s <= 60.0:
            raise ValueError(f"reopen_interval_s must be in (0, 60] s, got {reopen_interval_s}")
        n = len(pos)
        self._positions = pos
        self.axis_map = check_axis_map(axis_map, n)
        self._calibration = calibration or SensorCalibration.identity(n)
        if np.shape(self._calibration.offset) != (n, 3):
            raise ValueError(
                f"calibration is for {len(self._calibration.offset)} sensors, layout has {n}"
            )
        self.background = None if background is None else np.asarray(background, float)
        self._period = float(period)
        self.stale_margin = float(stale_margin)
        self.latency_s = float(latency_s)
        self.reopen_interval_s = float(reopen_interval_s)
        self.read_chunk = int(read_chunk)
        self.decoder = FrameDecoder(n, restart_after=restart_after)
        self.overruns = 0  # frames dropped because the consumer fell behind
        if stream is None and port is None:
            raise ValueError("give the board's serial port (port=...) or a stream")
        self.port = None if port is None else str(port)
        self.baudrate = int(baudrate)
        self.link = f"port {self.port!r}" if stream is None else "stream"
        self._owns_stream = stream is None
        self.stream = stream if stream is not None else open_serial(str(port), baudrate)
        self._node = self._stream_node()
        self._frames: queue.Queue[MagFrame] = queue.Queue(maxsize=queue_frames)
        self._error: BaseException | None = None  # the reader thread died of it
        self._link_error: str | None = None  # why the port is gone (None: it is up)
        self._reopen_error: str | None = None  # why the last reopening failed
        self._down_since: float | None = None  # time.monotonic() of the drop
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.last_frame_time: float | None = None  # time.monotonic() of the last frame
        self._last_t: float | None = None  # MagFrame.t of the last frame (s)
        self._last_board_t: float | None = None  # the board's timestamp of it (s)
        self._t_offset = 0.0  # MagFrame.t − board time (s), changed when the board resets
        self._resynced = False  # the port was reopened since the last frame
        self.stale_rule = StaleRule(self._period, self.stale_margin, self.latency_s)
        self._thread = threading.Thread(target=self._reader, name="array-reader", daemon=True)
        self._thread.start()

    # -- interface -------------------------------------------------------------
    @property
    def sensor_positions(self) -> np.ndarray:
        return self._positions

    @property
    def period(self) -> float:
        return self._period

    @property
    def calibration(self) -> SensorCalibration:
        return self._calibration

    @property
    def stats(self) -> LinkStats:
        return self.decoder.stats

    @property
    def link_up(self) -> bool:
        """False while the port is gone (between a drop and its reopening)."""
        return self._down_since is None and self._error is None

    def next_frame_due(self) -> float | None:
        """time.monotonic() by which the next frame should have arrived (None before the
        first frame): :class:`StaleRule`."""
        with self._lock:
            return self.stale_rule.due()

    def _newest(self, frame: MagFrame) -> MagFrame:
        """``frame``, or with ``latest`` the newest one queued behind it (counted)."""
        if not self.latest:
            return frame
        while True:
            try:
                nxt = self._frames.get_nowait()
            except queue.Empty:
                return frame
            self.superseded += 1
            frame = nxt

    def read_frame(self, timeout: float | None = None) -> MagFrame:
        if self.closed:
            raise DeviceClosed("array (serial): reader is closed")
        self._raise_if_dead()
        start = time.monotonic()
        if timeout is None:
            with self._lock:
                deadline = self.stale_rule.deadline(start)
        else:
            deadline = start + max(float(timeout), 0.0)
        # while the port is gone, wait at most one period (the loop keeps its pace and the
        # port may come back), then fault
        fault_after = start + min(self._period, deadline - start)
        while True:
            try:
                return self._newest(self._frames.get_nowait())
            except queue.Empty:
                pass
            now = time.monotonic()
            if self._error is not None or (self._down_since is not None
                                           and now >= fault_after):
                break
            if now >= deadline:
                break
            try:
                return self._newest(self._frames.get(timeout=min(deadline - now, 0.005)))
            except queue.Empty:
                continue
        self._raise_if_dead()
        down_since, why, again = self._down_since, self._link_error, self._reopen_error
        if down_since is not None:
            if again:
                why = f"{why}; last reopen attempt: {again}"
            raise DeviceFault(
                f"array (serial): {self.link} is gone ({why}) since "
                f"{time.monotonic() - down_since:.3f} s; reopening every "
                f"{self.reopen_interval_s} s (link_drops {self.stats.link_drops}, "
                f"reopens {self.stats.reopens})"
            )
        since = (
            "no frame yet"
            if self.last_frame_time is None
            else f"last frame {time.monotonic() - self.last_frame_time:.3f} s ago"
        )
        raise StaleFrame(
            f"array (serial): no new frame within {time.monotonic() - start:.3f} s (period "
            f"{self._period} s, latency allowance {self.latency_s} s, {since}; link stats "
            f"{self.stats.as_dict()})"
        )

    def _raise_if_dead(self) -> None:
        e = self._error
        if e is not None:
            raise DeviceFault(
                f"array (serial): the reader of {self.link} stopped: {type(e).__name__}: {e}"
            ) from e

    # -- background reader -----------------------------------------------------
    def _reader(self) -> None:
        try:
            self._read_loop()
        except BaseException as e:  # noqa: BLE001 - the thread's death is a fault on read
            if not self._stop.is_set():
                self._error = e
                log.error("array (serial): the reader of %s stopped: %r", self.link, e)

    def _read_loop(self) -> None:
        last_check = time.monotonic()
        while not self._stop.is_set():
            stream = self.stream
            if stream is None:
                if not self._reopen():
                    self._stop.wait(self.reopen_interval_s)
                continue
            try:
                # pyserial: ask only for what is waiting (at least 1 byte) to keep latency low
                waiting = getattr(stream, "in_waiting", None)
                n = self.read_chunk if waiting is None else max(1, min(self.read_chunk, waiting))
                data = stream.read(n)
            except OSError as e:  # pyserial's SerialException is an OSError
                if self._stop.is_set():
                    return
                if not self._owns_stream:
                    raise  # a given stream cannot be reopened: a fault on every read
                self._lost(f"{type(e).__name__}: {e}")
                continue
            if data:
                for rf in self.decoder.feed(data):
                    self._deliver(rf)
                continue
            if data is None:
                time.sleep(0.001)
            now = time.monotonic()
            if self._owns_stream and now - last_check >= self.reopen_interval_s:
                # a node that vanished or now names another device: the board is gone
                last_check = now
                node = _node_id(str(self.port))
                if node is None or (self._node is not None and node != self._node):
                    what = "disappeared" if node is None else "now names another device"
                    self._lost(f"the device node {self.port} {what}")

    def _stream_node(self) -> tuple[int, int] | None:
        """(st_rdev, st_ino) of the opened port's device (None for a given stream)."""
        if not self._owns_stream:
            return None
        try:
            st = os.fstat(self.stream.fileno())
        except (AttributeError, OSError, ValueError):
            return None
        return st.st_rdev, st.st_ino

    def _lost(self, why: str) -> None:
        with self._lock:
            old, self.stream = self.stream, None
            self._link_error = why
            self._down_since = time.monotonic()
            self._resynced = True  # the board may restart while it is gone
            self.stats.link_drops += 1
        log.warning("array (serial): %s lost (%s); reopening every %s s", self.link, why,
                    self.reopen_interval_s)
        try:
            old.close()
        except Exception as e:  # noqa: BLE001 - the port is gone; closing it may fail too
            log.info("array (serial): closing the failed %s: %r", self.link, e)
        self.decoder.resync()

    def _reopen(self) -> bool:
        try:
            s = open_serial(str(self.port), self.baudrate)
        except DeviceUnavailable as e:
            self._reopen_error = str(e)
            return False
        with self._lock:
            if self._stop.is_set():  # closed meanwhile: do not keep the port open
                s.close()
                return False
            self.stream = s
            self._node = self._stream_node()
            self._down_since = None
            self._link_error = self._reopen_error = None
            self.stats.reopens += 1
        log.warning("array (serial): %s reopened", self.link)
        return True

    def _deliver(self, rf: RawFrame) -> None:
        now = time.monotonic()
        board_t = rf.timestamp_us * 1e-6
        with self._lock:
            if self._last_board_t is not None:
                assert self._last_t is not None and self.last_frame_time is not None
                since = now - self.last_frame_time
                # the board's clock went back, or (after a reopen) it advanced by less than
                # half the host's time: the board restarted; keep t increasing
                if board_t <= self._last_board_t or (
                        self._resynced and board_t - self._last_board_t < 0.5 * since):
                    self._t_offset = self._last_t + max(since, self._period) - board_t
                    self.stale_rule.reset()
            self._resynced = False
            t = board_t + self._t_offset
            self.stale_rule.note(now, t)
            t_host = self.stale_rule.host_time(t)
            self._last_board_t, self._last_t = board_t, t
            self.last_frame_time = now
        f = MagFrame(
            seq=rf.seq,
            t=t,
            readings=raw_to_world(rf.raw, self.axis_map),
            valid=status_valid(rf.raw, rf.status),
            t_host=t_host,
        )
        while True:
            try:
                self._frames.put_nowait(f)
                return
            except queue.Full:
                try:
                    self._frames.get_nowait()
                    self.overruns += 1
                except queue.Empty:
                    pass

    def _shutdown(self) -> None:
        self._stop.set()
        with self._lock:
            stream = self.stream
        if stream is not None and (self._owns_stream or hasattr(stream, "close")):
            try:
                stream.close()
            except Exception as e:  # noqa: BLE001 - closing must not raise
                log.warning("array (serial): closing %s: %r", self.link, e)
        self._thread.join(timeout=2.0)
        if self._thread.is_alive():
            log.error("array (serial): the reader of %s did not stop within 2 s", self.link)


# --------------------------------------------------------------------------
# Simulated acquisition board
# --------------------------------------------------------------------------


class SimulatedBoard:
    """Streams encoded frames into a byte stream, as the acquisition board does.

    source   : a :class:`MagnetometerArray` (frames are read from it), or a callable
               ``() -> (readings (N, 3) T world axes, valid (N,) bool)``
    writer   : object with ``write(bytes)``
    axis_map : the reader's axis map (the board sends sensor axes)
    period   : s between frames (wall clock); None sends as fast as the source allows
    hold_s   : s, emulate a USB bridge's latency timer: bytes are held until the oldest
               is ``hold_s`` old, then written at once (frames arrive in bursts); 0: none

    Fault injection: :attr:`paused` (set → no frames), :meth:`corrupt_next` (one byte of
    the payload flipped), :meth:`truncate_next` (the frame cut short), :meth:`reset` (a
    board restart: seq and clock from 0). ``sent``, ``corrupted``, ``truncated`` count
    the frames written; a source that is stale for a period (:class:`DeviceTimeout`)
    gives no frame that period (``skipped``). A failing ``writer`` ends the board:
    ``error`` holds it and it is logged.
    """

    def __init__(
        self,
        source,
        writer,
        axis_map=AK8963_IN_MPU9250,
        period: float | None = 0.01,
        n_sensors: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        hold_s: float = 0.0,
    ):
        if isinstance(source, MagnetometerArray):
            n_sensors = len(source.sensor_positions)
            arr = source

            def source():
                f = arr.read_frame(timeout=1.0)
                return f.readings, f.valid

        if n_sensors is None:
            raise ValueError("n_sensors is required when source is a callable")
        if not 0 <= hold_s <= 1.0:
            raise ValueError(f"hold_s must be in [0, 1] s, got {hold_s}")
        self.n = n_sensors
        self.source = source
        self.writer = writer
        self.axis_map = check_axis_map(axis_map, n_sensors)
        self.period = period
        self.hold_s = float(hold_s)
        self.clock = clock
        self.seq = 0
        self.t0 = clock()
        self.paused = threading.Event()  # set → stall the stream (no frames)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._faults: deque[tuple[str, int | None]] = deque()
        self._fault_lock = threading.Lock()
        self.sent = self.corrupted = self.truncated = self.skipped = 0
        self.damaged: list[tuple[int, str]] = []  # (seq, "corrupt" | "truncate") as sent
        self.error: BaseException | None = None

    # -- fault injection -----------------------------------------------------------
    def corrupt_next(self, frames: int = 1, offset: int | None = None) -> None:
        """Flip every bit of one byte (default: the middle one, in the payload) in each
        of the next ``frames`` frames: the CRC rejects them."""
        with self._fault_lock:
            self._faults.extend([("corrupt", offset)] * frames)

    def truncate_next(self, frames: int = 1, keep_bytes: int | None = None) -> None:
        """Send only the first ``keep_bytes`` (default: half) of each of the next
        ``frames`` frames."""
        with self._fault_lock:
            self._faults.extend([("truncate", keep_bytes)] * frames)

    def reset(self) -> None:
        """A board restart: seq from 0, the board clock from 0."""
        self.seq = 0
        self.t0 = self.clock()

    # -- frames --------------------------------------------------------------------
    def encode_next(self, t: float | None = None) -> bytes:
        """The next frame's bytes; ``t``: its sample time on the board clock (default now;
        a source may give it as a third item: ``(readings, valid, t)``)."""
        out = self.source()
        readings, valid = out[0], out[1]
        if len(out) > 2 and out[2] is not None:
            t = float(out[2])
        raw = world_to_raw(readings, self.axis_map)
        big = np.any(np.abs(np.asarray(readings) / LSB_T) >= RAW_LIMIT, axis=1)
        raw[big] = np.clip(raw[big], -RAW_LIMIT, RAW_LIMIT)
        status = np.where(big, STATUS_OVERFLOW, 0) | np.where(np.asarray(valid), 0, STATUS_NO_DATA)
        ts = int(round(((self.clock() if t is None else t) - self.t0) * 1e6))
        if t is not None:  # a source's sample time: never before the board started
            ts = max(ts, 0)
        data = encode_frame(self.seq, ts, raw, status.astype(np.uint8))
        self.seq += 1
        return data

    def _next_bytes(self, t: float | None = None) -> bytes | None:
        """The next frame as sent, faults applied; None if the source is stale."""
        try:
            data = self.encode_next(t)
        except DeviceTimeout:
            self.skipped += 1
            return None
        with self._fault_lock:
            fault = self._faults.popleft() if self._faults else None
        if fault is not None:
            kind, arg = fault
            self.damaged.append((self.seq - 1, kind))
            if kind == "corrupt":
                b = bytearray(data)
                i = len(b) // 2 if arg is None else int(arg) % len(b)
                b[i] ^= 0xFF
                data = bytes(b)
                self.corrupted += 1
            else:
                data = data[: len(data) // 2 if arg is None else int(arg)]
                self.truncated += 1
        self.sent += 1
        return data

    #: s, the longest hold-up whose missed frames are sent afterwards (a board's FIFO)
    CATCH_UP_S = 0.5

    def start(self) -> SimulatedBoard:
        self._thread = threading.Thread(target=self._loop, name="sim-board", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        try:
            self._run()
        except Exception as e:  # noqa: BLE001 - the board stops; the reader goes stale
            self.error = e
            log.error("simulated board: stopped: %r", e)

    def _run(self) -> None:
        next_t = time.monotonic()
        held = bytearray()
        held_since = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if held and now >= held_since + self.hold_s:
                self.writer.write(bytes(held))
                held.clear()
            if self.period is None or now >= next_t:
                t_sample = None
                if self.period is not None:
                    # a board samples on its own clock: a frame per period, stamped with
                    # its sample time; when this thread was held up (the GIL, a loaded
                    # machine) the missed periods go out back to back, as a board's FIFO
                    # would send them — up to CATCH_UP_S, beyond which the gap is real
                    if now - next_t > self.CATCH_UP_S:
                        next_t = now
                    t_sample = self.clock() - (now - next_t)
                    next_t += self.period
                data = None if self.paused.is_set() else self._next_bytes(t_sample)
                if data is not None and self.hold_s > 0:
                    if not held:
                        held_since = now
                    held += data
                elif data is not None:
                    self.writer.write(data)
                if self.period is None and data is None:
                    self._stop.wait(0.001)
                continue
            wake = next_t if not held else min(next_t, held_since + self.hold_s)
            self._stop.wait(max(0.0, wake - time.monotonic()))

    def stop(self) -> None:
        """Stop streaming; safe to call twice."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
