"""Plain data passed between the layers (SI units, world = bed frame).

``core`` owns these types so that ``hardware`` (which imports ``core``) and the
pure algorithms agree on them without ``core`` importing any device code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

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


#: SimTruth field → its key in a recording's ``/sim/truth`` message (and in the JSON the
#: recordings have carried since the first simulated session); fields not listed keep
#: their name. The order is the message's.
_TRUTH_RECORD_KEYS: dict[str, str] = {
    "t_s": "t",
    "capsule_position_m": "capsule_position",
    "capsule_axis_dir": "capsule_axis",
    "progress_fraction": "progress",
    "pole_slip_count": "pole_slips",
}
_TRUTH_VECTORS = ("capsule_position_m", "capsule_axis_dir", "capsule_moment_dir",
                  "magnetic_force_N")
_TRUTH_FLAGS = ("twist_limit_exceeded", "synchronous", "finished", "torn")


@dataclass(frozen=True, eq=False)
class SimTruth:
    """The simulated world's ground truth at one instant (world frame, SI; simulation only).

    What :meth:`hardware.sim.world.SimWorld.truth` returns and
    :attr:`core.control_types.Snapshot.truth` carries; the model behind each number is in
    ``docs/simulation.md``. Immutable: the vectors are read-only (3,) float arrays, checked
    here. A recording stores it as the ``/sim/truth`` message (:meth:`to_record`, read back
    by :meth:`from_record`). Two records are equal when every field holds the same value
    (NaN matching NaN, as a replay must rebuild it).
    """

    t_s: float
    """Simulated time (s)."""
    capsule_position_m: np.ndarray
    """Capsule centre (3,) m, world frame: off the lumen's centreline by the lateral
    offset."""
    capsule_axis_dir: np.ndarray
    """Capsule's long axis ω̂_c (3,) unit vector, world frame: the tube's tangent turned by
    the yaw."""
    capsule_moment_dir: np.ndarray
    """Direction m̂_c of the capsule's magnetic moment (3,) unit vector, world frame."""
    s_m: float
    """Arc length (m) of the capsule centre along the tube's centreline."""
    progress_fraction: float
    """How far the centre has come of the way it can go, dimensionless: 0 with the
    capsule's tail at the tube's start, 1 with its nose at the end."""
    speed_m_s: float
    """Axial speed (m/s) along the tube, + forward."""
    lateral_offset_m: float
    """Offset (m) of the centre from the centreline along n_l = t̂ × ẑ (to the right
    looking along the tube)."""
    lateral_speed_m_s: float
    """Rate (m/s) of the lateral offset."""
    yaw_rad: float
    """Yaw (rad) of the capsule's axis from the local tangent, towards n_l."""
    yaw_rate_rad_s: float
    """Rate (rad/s) of the yaw."""
    roll_rad: float
    """Roll φ (rad, unwrapped) of the moment about the capsule's axis, from the tube's
    parallel-transported normal u1 (turned with the yaw) towards u2."""
    roll_rate_rad_s: float
    """Roll rate (rad/s)."""
    twist_rad: float
    """Twist ψ (rad) of the tissue at the capsule about the tube's axis."""
    twist_rate_rad_s: float
    """Rate (rad/s) of the twist."""
    peak_twist_rad: float
    """Largest |twist| (rad) so far."""
    twist_limit_exceeded: bool
    """|twist| above the world's twist limit (``WorldParams.twist_limit_deg``) now."""
    normal_force_N: float
    """Total normal load (N) of the wall on the capsule (all contacts)."""
    normal_bottom_N: float
    """Normal load (N) at the bottom contact (the trough)."""
    normal_top_N: float
    """Normal load (N) at the top contact (the draped wall, or the lift against it)."""
    normal_side_N: float
    """Normal load (N) of the taut side wall on the capsule's ends."""
    twist_constriction_N: float
    """Normal load (N) of the twisted segment constricting the capsule."""
    friction_N: float
    """|Coulomb + film friction| (N) on the slip."""
    friction_axial_N: float
    """Axial friction (N), Coulomb + film + nose: the wall's axial resistance."""
    film_axial_N: float
    """The mucus film's part (N) of the axial friction."""
    nose_force_N: float
    """The nose/peel force (N, axial) opening a collapsed lumen."""
    friction_torque_N_m: float
    """Friction torque (N·m) the capsule applies to the wall about the tube's axis."""
    slip_m_s: float
    """|Slip| (m/s) of the capsule's surface relative to the wall."""
    env_resistance_N: float
    """Resistance (N) of a stricture being opened."""
    magnetic_force_N: np.ndarray
    """Magnetic force (3,) N on the capsule, world frame."""
    magnetic_force_axial_N: float
    """Magnetic force (N) along the tube's tangent."""
    magnetic_torque_axial_N_m: float
    """Magnetic torque (N·m) about the capsule's axis."""
    magnetic_torque_yaw_N_m: float
    """Magnetic torque (N·m) turning the capsule's axis towards n_l."""
    pole_slip_count: int
    """Pole slips so far (the field's lag ahead of the moment wrapping past ±180°), a
    count."""
    lag_rad: float
    """Lag (rad, wrapped to [−π, π)) of the field's in-plane direction ahead of the
    moment."""
    lumen_radius_m: float
    """The lumen's natural radius (m) at the capsule."""
    synchronous: bool
    """No pole slip in the last ``WorldParams.sync_window_s``."""
    finished: bool
    """The capsule has reached the end of the tube."""
    torn: bool = False
    """The wall tore: a helical fibre strain past the failure strain (the run ends)."""
    wall_fibre_strain: float = 0.0
    """The twisted wall's larger helical fibre strain (1) now."""
    wall_torque_N_m: float = 0.0
    """The twisted wall's torque (N·m) on the capsule's contact, elastic + viscous."""
    twist_slip_rad: float = 0.0
    """How far (rad) the wall's fixations have slipped (the elastic twist is
    ``twist_rad`` − this)."""
    bench_torque_N_m: float = 0.0
    """Friction torque (N·m) of the bench on a segment lying on it (0 elsewhere)."""
    bench_offset_m: float = 0.0
    """How far (m, along n_l) a segment lying on a bench has slid sideways under the
    capsule (0 elsewhere); ``lateral_offset_m`` is from the tube's rest centreline."""
    bench_lateral_N: float = 0.0
    """The bench's sideways friction (N, along n_l) on the section under the capsule
    (0 elsewhere); at most μ_b·(N_bottom + W_d)."""

    def __post_init__(self):
        for name in _TRUTH_VECTORS:
            v = np.array(getattr(self, name), dtype=float)
            if v.shape != (3,):
                raise ValueError(f"SimTruth.{name} must have shape (3,), got {v.shape}")
            v.flags.writeable = False
            object.__setattr__(self, name, v)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SimTruth):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if f.name in _TRUTH_VECTORS:
                if not np.array_equal(a, b, equal_nan=True):
                    return False
            elif a != b and not (a != a and b != b):  # NaN == NaN
                return False
        return True

    def to_record(self) -> dict:
        """The ``/sim/truth`` message's fields: plain Python values (vectors as lists, NaN
        kept), keyed and ordered as every recording has them (``t``, ``capsule_position``,
        ``capsule_axis``, ``capsule_moment_dir``, ``s_m``, ``progress``, …,
        ``pole_slips``, …)."""
        out: dict = {}
        for f in fields(self):
            v = getattr(self, f.name)
            key = _TRUTH_RECORD_KEYS.get(f.name, f.name)
            if f.name in _TRUTH_VECTORS:
                out[key] = v.tolist()
            elif f.name in _TRUTH_FLAGS:
                out[key] = bool(v)
            elif f.name == "pole_slip_count":
                out[key] = int(v)
            else:
                out[key] = float(v)
        return out

    @classmethod
    def from_record(cls, record: dict) -> SimTruth:
        """The record :meth:`to_record` wrote (a ``/sim/truth`` message: its ``tick`` and
        any key no field has are ignored; JSON's null reads as NaN). A key missing from an
        older recording reads as NaN (a vector of NaN), False, or 0 slips."""
        kw: dict = {}
        for f in fields(cls):
            v = record.get(_TRUTH_RECORD_KEYS.get(f.name, f.name))
            if f.name in _TRUTH_VECTORS:
                kw[f.name] = np.full(3, np.nan) if v is None else np.asarray(v, dtype=float)
            elif f.name in _TRUTH_FLAGS:
                kw[f.name] = bool(v)
            elif f.name == "pole_slip_count":
                kw[f.name] = 0 if v is None else int(v)
            else:
                kw[f.name] = math.nan if v is None else float(v)
        return cls(**kw)
