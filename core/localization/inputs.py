"""A frame's readings → the field the localizer fits (steps 1–2 of
:meth:`core.localization.Localizer.update`; SI units).

``y = G_bench⁻¹ (raw − background)`` (or ``raw − offset`` without a background capture),
then ``B = Ĝ⁻¹ (y − ĉ)`` with the session's self-calibrated gains Ĝ (and constants ĉ)
(:mod:`core.localization.selfcal`), the actuator's field subtracted, over the sensors
that are valid and finite.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from core.localization.selfcal import SelfCalibration
from core.types import MagFrame, SensorCalibration


class FrameData(NamedTuple):
    """One frame over its usable sensors (n of the array's N)."""

    s: np.ndarray  # (n, 3) m, their positions
    b: np.ndarray  # (n, 3) T, the calibrated field minus the actuator's (when given)
    b_act: np.ndarray | None  # (n, 3) T, the actuator's field, or None
    n_used: int
    use: np.ndarray | None  # their indices into the array (None: all N)
    y: np.ndarray  # (n, 3) T, the reading before the session's gains


class SensorInputs:
    """The array's bench calibration and background capture, applied to raw readings.

    sensor_positions : (N, 3) m (checked by the caller)
    calibration      : per-sensor offset (N, 3) T and gain (N, 3, 3) (a bench
                       calibration); identity if None
    background       : (N, 3) T raw readings with no magnet present, or None
    """

    def __init__(self, sensor_positions: np.ndarray, calibration: SensorCalibration | None,
                 background):
        self.s = sensor_positions
        n = len(self.s)
        self._offset = np.zeros((n, 3))
        self._ginv: np.ndarray | None = None
        if calibration is not None:
            if calibration.offset.shape != (n, 3) or calibration.gain.shape != (n, 3, 3):
                raise ValueError(
                    f"calibration must have offset ({n}, 3) and gain ({n}, 3, 3), got "
                    f"{calibration.offset.shape} and {calibration.gain.shape}"
                )
            self._offset = np.asarray(calibration.offset, dtype=float)
            gain = np.asarray(calibration.gain, dtype=float)
            if not np.allclose(gain, np.eye(3)):
                self._ginv = np.linalg.inv(gain)
        #: (N, 3) T, the background capture, or None
        self.background: np.ndarray | None = None
        if background is not None:
            bg = np.asarray(background, dtype=float)
            if bg.shape != (n, 3):
                raise ValueError(f"background must have shape ({n}, 3), got {bg.shape}")
            self.background = bg

    def reading(self, readings: np.ndarray) -> np.ndarray:
        """(N, 3) T: the reading with the background (or the offsets) removed and the
        bench calibration's gains undone — what the self-calibration regresses."""
        d = readings - (self.background if self.background is not None else self._offset)
        if self._ginv is not None:
            d = np.einsum("nij,nj->ni", self._ginv, d)
        return d

    @staticmethod
    def corrected(y: np.ndarray, sc: SelfCalibration | None) -> np.ndarray:
        """(N, 3) T: ``y`` (see :meth:`reading`) with the session's gains ``sc`` undone."""
        if sc is None or sc.frames == 0:
            return y
        if sc.k == 4:
            y = y - sc.offset
        return np.einsum("nij,nj->ni", sc.gain_inv, y)

    def frame_data(self, frame: MagFrame, b_act: np.ndarray | None,
                   sc: SelfCalibration | None) -> FrameData:
        """The frame over its usable sensors (valid, finite field), with the actuator's
        field ``b_act`` (N, 3) T (or None) subtracted."""
        raw = frame.readings
        if raw.shape != self.s.shape:
            raise ValueError(
                f"frame.readings must have shape {self.s.shape}, got {raw.shape}"
            )
        y_all = self.reading(raw)
        b_all = self.corrected(y_all, sc)
        use = frame.valid & np.isfinite(b_all).all(axis=1)
        if b_act is not None:
            b_all = b_all - b_act
        n_used = int(use.sum())
        if n_used == len(use):
            return FrameData(self.s, b_all, b_act, n_used, None, y_all)
        idx = np.flatnonzero(use)
        return FrameData(self.s[idx], b_all[idx], b_act[idx] if b_act is not None else None,
                         n_used, idx, y_all[idx])
