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
"""

from __future__ import annotations

import numpy as np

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
