"""``rrma-hw motor direction``: does the motor turn the magnet the way eq. (2) says?

With the arm still, the motor is put at φ = 0°, 90°, 180°, 270° (relative to where it
is); at each angle the array's frames are averaged, the background taken off, and the
actuator's moment fitted by linear least squares at the magnet's known centre (the
dipole field is linear in m). Eq. (2) predicts m̂ = Rz(θaz) Ry(−θay) Rx(θ_ax) ẑ with
θ_ax = φ + roll (the arm's roll about the axis, hardware/ur5.py). Per angle, the signed
angle about the axis from the prediction to the fit; their circular mean is the **zero
offset** (the magnet's north is that far from the motor's zero), and the way the fitted
moment turns between angles gives the **sign** (+1: as eq. 2; −1: the motor, or the
magnet in its holder, is reversed). Best done with the capsule away from the array (its
field biases the fit; in the simulated world it lies in the tube, ≈ 6× weaker than the
actuator's at the sensors nearest it).
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.actuation import actuator_moment_dir, direction_angles
from core.magnetics import dipole_field

#: |zero offset| and the spread of the per-angle offsets that pass (deg, *estimate*: a
#: holder fitted by hand within a few degrees; the fit's own error ≈ 1–3° with the capsule
#: present)
MAX_OFFSET_DEG = 10.0
MAX_SPREAD_DEG = 10.0


def fit_moment(sensors: np.ndarray, field: np.ndarray, p_source: np.ndarray,
               use: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Least-squares dipole moment (A·m²) at ``p_source`` for ``field`` (N, 3) T at
    ``sensors`` (N, 3) m; and the rms residual (T)."""
    use = np.ones(len(sensors), bool) if use is None else np.asarray(use, bool)
    s = np.asarray(sensors, float)[use]
    b = np.asarray(field, float)[use]
    D = np.stack([dipole_field(s, p_source, e) for e in np.eye(3)], axis=-1)  # (n, 3, 3)
    A, y = D.reshape(-1, 3), b.reshape(-1)
    m, *_ = np.linalg.lstsq(A, y, rcond=None)
    res = float(np.sqrt(np.mean((A @ m - y) ** 2)))
    return m, res


def _signed_angle(a: np.ndarray, b: np.ndarray, axis: np.ndarray) -> float:
    """Signed angle (rad) from a to b about ``axis`` (both projected on its normal plane)."""
    w = axis / np.linalg.norm(axis)
    a = a - (a @ w) * w
    b = b - (b @ w) * w
    return math.atan2(float(w @ np.cross(a, b)), float(a @ b))


def direction_check(devs, angles_deg=(0.0, 90.0, 180.0, 270.0), frames: int = 20,
                    speed_dps: float = 90.0, settle_s: float = 30.0, wait=None) -> dict:
    """Run the check on opened devices (arm, motor, array); the JSON-able result."""
    arm, motor, array = devs.arm, devs.motor, devs.array
    st = arm.state()
    p_a, axis, roll = np.asarray(st.p_actuator, float), np.asarray(st.axis, float), st.roll
    taz, tay = direction_angles(axis, "arm axis")
    bg = getattr(array, "background", None)
    bg = bg() if callable(bg) else bg
    if bg is None:
        raise ValueError("the array has no background (rrma-hw array background, with no "
                         "magnet near the array, then [array] background_file)")
    bg = np.asarray(bg, float)
    sensors = np.asarray(array.sensor_positions, float)
    phi0 = float(motor.read_multi_turn_angle())
    rows: list[dict] = []
    moments: list[np.ndarray] = []
    for phi in angles_deg:
        target = phi0 + float(phi)
        motor.set_position(target, speed_dps)
        t_end = time.monotonic() + settle_s
        while abs(float(motor.read_multi_turn_angle()) - target) > 0.5:
            if time.monotonic() > t_end:
                raise TimeoutError(f"the motor did not reach {target:.1f}° within {settle_s} s")
            wait(0.05)
        wait(0.2)
        fr = [array.read_frame(timeout=1.0) for _ in range(frames)]
        b = np.mean([f.readings for f in fr], axis=0) - bg
        use = np.all([f.valid for f in fr], axis=0)
        m_fit, res = fit_moment(sensors, b, p_a, use)
        angle = float(motor.read_multi_turn_angle())
        theta = math.radians(angle) + roll
        m_pred = actuator_moment_dir(theta, taz, tay)
        rows.append({"phi_deg": float(phi), "motor_deg": angle,
                     "moment_Am2": float(np.linalg.norm(m_fit)), "residual_uT": res * 1e6,
                     "offset_deg": math.degrees(_signed_angle(m_pred, m_fit, axis))})
        moments.append(m_fit)
    # the way the fitted moment turns between angles, against the commanded turn
    turns = [_signed_angle(a, b, axis) for a, b in zip(moments, moments[1:], strict=False)]
    steps = [float(x) for x in angles_deg]
    commanded = [math.radians(b - a) for a, b in zip(steps, steps[1:], strict=False)]
    sign = 1 if sum(t * c for t, c in zip(turns, commanded, strict=True)) > 0 else -1
    off = np.radians([r["offset_deg"] for r in rows])
    mean = math.atan2(float(np.mean(np.sin(off))), float(np.mean(np.cos(off))))
    spread = max(abs(math.degrees(math.atan2(math.sin(o - mean), math.cos(o - mean))))
                 for o in off)
    motor.set_position(phi0, speed_dps)
    ok = sign == 1 and abs(math.degrees(mean)) <= MAX_OFFSET_DEG and spread <= MAX_SPREAD_DEG
    return {"ok": bool(ok), "sign": sign, "zero_offset_deg": math.degrees(mean),
            "offset_spread_deg": spread, "roll_deg": math.degrees(roll),
            "limits": {"max_offset_deg": MAX_OFFSET_DEG, "max_spread_deg": MAX_SPREAD_DEG},
            "angles": rows}
