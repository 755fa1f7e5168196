"""Plain data passed between the layers (SI units, world = bed frame).

``core`` owns these types so that ``hardware`` (which imports ``core``) and the
pure algorithms agree on them without ``core`` importing any device code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MagFrame:
    """One synchronous frame of the magnetometer array.

    seq       : sequence number from the acquisition board (monotonic, per frame)
    t         : timestamp (s), the array's clock
    readings  : (N, 3) flux density (T), *raw* (uncalibrated) but in world axes
    valid     : (N,) bool; False for saturated (AK8963 HOFL), dead or flagged sensors
    t_host    : ``time.monotonic()`` (s) at which the field was sampled, when the link can
                tell (the serial reader maps the board's clock onto the host's); None: the
                field is the one at the moment it is read (a simulated array read directly).
                The controller pairs the frame with the actuator's state at that time.
    """

    seq: int
    t: float
    readings: np.ndarray
    valid: np.ndarray
    t_host: float | None = None

    def __post_init__(self):
        r = np.asarray(self.readings, dtype=float)
        if r.ndim != 2 or r.shape[1] != 3:
            raise ValueError(f"readings must have shape (N, 3), got {r.shape}")
        v = np.asarray(self.valid, dtype=bool)
        if v.shape != (r.shape[0],):
            raise ValueError(f"valid must have shape ({r.shape[0]},), got {v.shape}")
        object.__setattr__(self, "readings", r)
        object.__setattr__(self, "valid", v)


@dataclass(frozen=True)
class SensorCalibration:
    """Per-sensor affine calibration: true = gain⁻¹ · (raw − offset).

    offset : (N, 3) T   (Earth field is *not* part of it: that is the background)
    gain   : (N, 3, 3)  dimensionless gain/misalignment, raw = gain · true + offset
    """

    offset: np.ndarray
    gain: np.ndarray

    @classmethod
    def identity(cls, n: int) -> SensorCalibration:
        return cls(np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy())

    def apply(self, raw: np.ndarray) -> np.ndarray:
        """Calibrated field (N, 3) T from raw readings (N, 3) T."""
        return np.linalg.solve(self.gain, (np.asarray(raw) - self.offset)[..., None])[..., 0]

    @classmethod
    def from_parts(cls, n: int, offset=None, gain=None) -> SensorCalibration:
        """The calibration of ``n`` sensors from a recording's layout: ``offset`` (N, 3) T
        and ``gain`` (N, 3, 3), each None for none (zeros, identity). A part of another
        shape is a ValueError naming it and the shape expected."""
        cal = cls.identity(n)
        off = cal.offset if offset is None else np.asarray(offset, dtype=float)
        g = cal.gain if gain is None else np.asarray(gain, dtype=float)
        if off.shape != (n, 3):
            raise ValueError(f"calibration offset must have shape ({n}, 3), got {off.shape}")
        if g.shape != (n, 3, 3):
            raise ValueError(f"calibration gain must have shape ({n}, 3, 3), got {g.shape}")
        return cls(off, g)


def field_magnitudes(frame: MagFrame, calibration: SensorCalibration | None = None
                     ) -> np.ndarray:
    """|B| per sensor (N,) T of ``frame``, calibrated when ``calibration`` is given
    (:meth:`SensorCalibration.apply`), NaN where the frame marks the sensor invalid."""
    b = np.asarray(frame.readings, dtype=float)
    if calibration is not None:
        b = calibration.apply(b)
    m = np.linalg.norm(b, axis=1)
    m[~np.asarray(frame.valid, dtype=bool)] = np.nan
    return m


@dataclass(frozen=True)
class CapsuleEstimate:
    """Localization output for one frame (world frame, SI).

    position      : (3,) m
    moment_dir    : (3,) unit m̂_c
    axis          : (3,) unit ω̂_c (the moving direction), or None until known
    moment        : estimated moment magnitude (A·m²)
    residual_rms_T: RMS of the fit residual over the used sensors (T)
    position_std_m: 1-σ position uncertainty from the Jacobian (m, RMS over axes)
    ok            : the controller may trust this estimate
    """

    t: float
    position: np.ndarray
    moment_dir: np.ndarray
    axis: np.ndarray | None
    moment: float
    residual_rms_T: float
    position_std_m: float
    ok: bool
    info: dict = field(default_factory=dict)
