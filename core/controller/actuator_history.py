"""The actuator's recent states on the host clock, so that a frame is paired with the
actuator as it was when the field was sampled.

A magnetometer frame reaches the loop a few ms after it was sampled (the board's
transfer, a USB bridge's latency timer, the reader thread, a tick that reads it later),
while the motor angle and the arm pose are read in the tick itself. In RRMA the magnet
turns at up to 360 °/s: a frame 10 ms old paired with this tick's angle is 3.6° off,
≈ 55 µT of actuator field at the sensors (its field there is ≈ 870 µT), fifty times
the sensor noise, and the fit loses the capsule. Each tick records the state it read
(stamped at the middle of the exchange); :meth:`ActuatorHistory.at` interpolates it
at the frame's ``t_host`` (linear in θ, the arm position and the axis, which then is
normalized). All times are ``time.monotonic()`` s, angles rad, positions m.

:class:`ActuatorTrack` is the controller's side of it: it records each tick's state and
gives the fit of a frame the actuator's position and moment (:func:`actuator_moment`)
at the frame's sampling.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from core.types import MagFrame

#: states kept: 0.64 s at 100 Hz, far more than any frame's delay that a fit can use
HISTORY_LEN = 64


class ActuatorHistory:
    """A ring of (t, θ, p, axis); :meth:`at` interpolates between the two around ``t``."""

    def __init__(self, size: int = HISTORY_LEN):
        if size < 2:
            raise ValueError(f"size must be >= 2 states, got {size}")
        self._t = np.full(size, -np.inf)
        self._theta = np.zeros(size)
        self._p = np.zeros((size, 3))
        self._axis = np.zeros((size, 3))
        self._n = 0  # states recorded in all
        self._size = size
        self.outside = 0  # frames older than the oldest state (paired with the oldest)
        self.ahead = 0  # frames newer than the newest state (paired with the newest)

    def __len__(self) -> int:
        return min(self._n, self._size)

    def clear(self) -> None:
        self._n = 0
        self._t.fill(-np.inf)

    def record(self, t: float, theta: float, p, axis) -> None:
        """The state read at host time ``t`` (s); times must not go back."""
        if self._n and t < self._t[(self._n - 1) % self._size]:
            raise ValueError(f"actuator state at t = {t} s is older than the last one "
                             f"({self._t[(self._n - 1) % self._size]} s)")
        k = self._n % self._size
        self._t[k] = t
        self._theta[k] = theta
        self._p[k] = p
        self._axis[k] = axis
        self._n += 1

    def newest(self) -> tuple[float, np.ndarray, np.ndarray]:
        """(θ rad, p (3,) m, unit axis (3,)) of the state recorded last."""
        if not len(self):
            raise LookupError("no actuator state recorded yet")
        return self._state((self._n - 1) % self._size)

    def at(self, t: float) -> tuple[float, np.ndarray, np.ndarray]:
        """(θ rad, p (3,) m, unit axis (3,)) at host time ``t``; clamped to the oldest or
        newest state outside the recorded span (counted in ``outside`` / ``ahead``)."""
        n = len(self)
        if n == 0:
            raise LookupError("no actuator state recorded yet")
        newest = (self._n - 1) % self._size
        if t >= self._t[newest]:
            if t > self._t[newest]:
                self.ahead += 1
            return self._state(newest)
        # walk back from the newest: a frame is a tick or two old, never many
        j = newest
        for _ in range(n - 1):
            i = (j - 1) % self._size
            if self._t[i] <= t:
                t0, t1 = self._t[i], self._t[j]
                w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
                theta = self._theta[i] + w * (self._theta[j] - self._theta[i])
                p = self._p[i] + w * (self._p[j] - self._p[i])
                a = self._axis[i] + w * (self._axis[j] - self._axis[i])
                return float(theta), p, a / np.linalg.norm(a)
            j = i
        self.outside += 1
        return self._state(j)

    def _state(self, k: int) -> tuple[float, np.ndarray, np.ndarray]:
        a = self._axis[k]
        return float(self._theta[k]), self._p[k].copy(), a / np.linalg.norm(a)


def actuator_moment(m: float, theta: float, axis) -> np.ndarray:
    """m_a (A·m²) = m · Rz(θaz) Ry(−θay) Rx(θax) ẑ (eq. 2) for the motor's axis ``axis``
    (3,) and θ_ax = ``theta`` (rad); ``m`` the moment's magnitude (A·m²).

    Scalar form of ``actuation.actuator_moment_dir`` (checked against it in the
    tests): with the axis' angles, Rz Ry(−θay) ŷ = (−sin θaz, cos θaz, 0) and
    Rz Ry(−θay) ẑ = (−sin θay cos θaz, −sin θay sin θaz, cos θay), and
    Rx(θ) ẑ = −sin θ ŷ + cos θ ẑ.
    """
    ax, ay, az = (float(v) for v in axis)
    n = math.sqrt(ax * ax + ay * ay + az * az)
    taz = math.atan2(ay, ax)
    tay = math.asin(max(-1.0, min(1.0, az / n)))
    st, ct = math.sin(theta), math.cos(theta)
    sz, cz, sy, cy = math.sin(taz), math.cos(taz), math.sin(tay), math.cos(tay)
    return np.array([m * (st * sz - ct * sy * cz), m * (-st * cz - ct * sy * sz), m * ct * cy])


class ActuatorTrack:
    """The actuator states the ticks read (``history``) and what a frame is fitted with.

    ``m_actuator`` (A·m²): the magnet's moment; ``frame_lag_s``: how long before the last
    fit's tick read its state that its frame was sampled (s; 0 for a frame read at
    once)."""

    def __init__(self, m_actuator: float):
        self.m_actuator = m_actuator
        self.history = ActuatorHistory()
        self.frame_lag_s = 0.0

    def record(self, t: float, theta: float, p, axis) -> None:
        """The state (θ_ax rad, p_a (3,) m, ω̂_a (3,)) a tick read at host time ``t`` (s)."""
        self.history.record(t, theta, np.asarray(p, float), np.asarray(axis, float))

    def for_frame(self, frame: MagFrame, theta: float, p, axis,
                  host_clock: Callable[[], float]) -> tuple[np.ndarray, np.ndarray]:
        """(p_a m, m_a A·m²) when ``frame`` was sampled: this tick's state (``theta`` rad,
        ``p`` m, ``axis``) for a frame read at once (``t_host`` None, or nothing recorded
        yet), else the recorded states interpolated at its ``t_host`` (``host_clock``:
        the clock of ``MagFrame.t_host``, read once, for ``frame_lag_s``)."""
        if frame.t_host is None or not len(self.history):
            self.frame_lag_s = 0.0
            return np.asarray(p, float), actuator_moment(self.m_actuator, theta, axis)
        self.frame_lag_s = host_clock() - float(frame.t_host)
        theta_s, p_s, axis_s = self.history.at(float(frame.t_host))
        return p_s, actuator_moment(self.m_actuator, theta_s, axis_s)

    def newest_moment(self) -> np.ndarray:
        """m_a (A·m²) of the state recorded last."""
        theta, _p, axis = self.history.newest()
        return actuator_moment(self.m_actuator, theta, axis)
