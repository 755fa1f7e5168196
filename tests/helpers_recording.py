"""A recorded session to test against (shared by the recording, replay, export and
autopilot tests): frames and snapshots indexed by k (every optional part absent at some
k, non-finite values at others), a whole session written by
:class:`core.recording.Recorder`, and the equality of what is read back with what was
written.

Import as ``from helpers_recording import record_session, ...`` (tests/ is on sys.path
under pytest; conftest registers this module for pytest's assertion rewriting).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import make_truth

from core.control_types import (
    AutoPhase,
    AutopilotLogEntry,
    AutopilotStatus,
    Command,
    CommandKind,
    ControllerState,
    ForceSplit,
    OperatorParams,
    Snapshot,
)
from core.layout import grid_positions
from core.recording import Recorder
from core.schedules import Mode
from core.types import CapsuleEstimate, MagFrame, SensorCalibration


def make_frame(k: int, rng: np.random.Generator, n: int = 80) -> MagFrame:
    """Frame ``k`` of ``n`` sensors at t = 0.01 k s: readings N(0, 40 µT) per axis (T)
    from ``rng``, sensor k mod n invalid."""
    valid = np.ones(n, bool)
    valid[k % n] = False
    return MagFrame(seq=k, t=k * 0.01, readings=rng.normal(0.0, 4e-5, (n, 3)), valid=valid)


def make_forces(k: int) -> ForceSplit | None:
    """None before the first pose (k = 0); every third without its θ_ax (as written by
    tools that did not record it)."""
    if k == 0:
        return None
    return ForceSplit(np.array([0.1, 0.001 * k, 0]), np.array([0.0, 0.01, 1e-23]),
                      np.array([0, 0, -1.0 - 0.01 * k]),
                      math.nan if k % 3 == 1 else 0.1 * k + 0.3)


def make_autopilot(k: int) -> AutopilotStatus | None:
    """Mode Auto's status from k = 20 on (none before), its speed unknown at first."""
    if k < 20:
        return None
    return AutopilotStatus(
        log=tuple(AutopilotLogEntry(0.01 * j + 0.005, f"event {j}: θ_ar 90° → 105°")
                  for j in range(min(8, k - 20))),
        events=k - 20, phase=(AutoPhase.CLIMB, AutoPhase.PROBE, AutoPhase.ONE_WAY_TURN)[k % 3],
        frozen=("d",) if k % 2 else (), ranges={"speed": (0.5, 10.0)} if k > 30 else {},
        speed_m_s=None if k == 20 else 1.0e-4 * k + 1.0e-6 / 3,
        probe="theta_ar" if k % 3 == 1 else None, recovery_step=k % 5, pole_slips=k // 7,
        relaxed=k // 11, operator_requests=k // 13, changes=k - 19,
        decision_s_mean=3.0e-5 + 1e-7 / 7 * k, decision_s_max=2.5e-4 + 1e-8 * k,
        decision_ticks=100 * k, decision_ticks_over_0_1ms=k // 4)


def make_recorded_snapshot(k: int) -> Snapshot:
    """Snapshot ``k`` of a recorded session at t = 0.01 k s (SI): propelling until k = 40,
    a fault after; no estimate at every fifth, no axis before k = 3, a NaN lag at k = 5,
    forces from :func:`make_forces`, Auto's status from :func:`make_autopilot`."""
    t = k * 0.01
    est = CapsuleEstimate(
        t=t,
        position=np.array([0.001 * k, -0.02, 0.1]),
        moment_dir=np.array([0.0, math.cos(k), math.sin(k)]),
        axis=None if k < 3 else np.array([1.0, 0.0, 0.0]),
        moment=0.93,
        residual_rms_T=1e-7 * (1 + k % 3),
        position_std_m=1e-3,
        ok=k % 7 != 0,
        info={"iterations": k % 4},
    )
    return Snapshot(
        t=t,
        tick=k,
        state=ControllerState.PROPELLING if k < 40 else ControllerState.FAULT,
        reason="" if k < 40 else "arm: protective stop",
        params=OperatorParams(mode=Mode.CRMA if k > 20 else Mode.RRMA, alpha=0.1 + 0.001 * k),
        estimate=None if k % 5 == 4 else est,
        heading=np.array([1.0, 0.0, 0.0]),
        actuator_target=np.array([0.001 * k, 0.0, 0.25]),
        actuator_axis=np.array([1.0, 0.0, 0.0]),
        theta_ax=0.1 * k,
        actuator_actual=None if k == 0 else np.array([0.001 * k, 0.0, 0.2499]),
        motor_angle_deg=None if k == 0 else 5.0 * k,
        travelled_m=0.0005 * k,
        speed_m_s=0.0025,
        net_roll_turns=0.01 * k,
        forces=make_forces(k),
        faults=() if k < 40 else ("arm: protective stop",),
        warnings=("slow",) if k == 3 else (),
        tick_ms=0.8,
        loop_hz=100.0,
        truth=make_truth(t_s=t, capsule_position_m=[0.001 * k, -0.02, 0.1],
                         capsule_moment_dir=[0.0, math.cos(k), math.sin(k)],
                         twist_rad=math.radians(0.5 * k), lag_rad=math.nan if k == 5 else 0.1,
                         pole_slip_count=k // 20, finished=k == 59),
        autopilot=make_autopilot(k),
        autopilot_events=("event",) if k == 25 else (),
    )


def record_session(path: Path, n: int = 60, **kw) -> tuple[list[MagFrame], list[Snapshot]]:
    """Record ``n`` frames and snapshots (and the layout, config, geometry, a command at
    k = 10 and an event at k = 30) at ``path`` with ``Recorder(path, **kw)``; the frames
    and snapshots written. Fails if the recorder reports an error or a drop."""
    rng = np.random.default_rng(1)
    frames, snaps = [], []
    rec = Recorder(path, metadata={"operator": "test"}, **kw)
    rec.write_layout(
        grid_positions(),
        background=np.full((80, 3), 2e-5),
        calibration=SensorCalibration.identity(80),
        capsule_moment=0.93,
        actuator_moment=67.7,
        period=0.01,
    )
    rec.write_config({"world": {"tube": "colon155", "seed": 3}, "alpha_deg": 10.0})
    line = np.linspace(0.0, 0.15, 31)
    rec.write_geometry(arm_base=[0.45, 0.35, 0.0],
                       tube=(np.stack([line - 0.05, 0 * line - 0.02, 0 * line + 0.1], 1),
                             np.full(31, 0.012)))
    for k in range(n):
        f = make_frame(k, rng)
        s = make_recorded_snapshot(k)
        rec.write_frame(f, actuator_position=[0.001 * k, 0, 0.25], actuator_moment=[0, 0, 67.7])
        rec.write_snapshot(s)
        if k == 10:
            rec.write_command(
                Command(CommandKind.SET_PARAMS, {"alpha": 0.2, "mode": Mode.CRMA}, "ws:client-7")
            )
        if k == 30:
            rec.write_event("note", {"text": "operator pressed pause"})
        frames.append(f)
        snaps.append(s)
    st = rec.close()
    assert st["error"] is None and st["dropped"] == 0
    return frames, snaps


def _vec_equal(a, b) -> bool:
    """Both None, or equal arrays element for element."""
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(np.asarray(a, float), np.asarray(b, float))


def assert_forces_equal(a: ForceSplit | None, b: ForceSplit | None) -> None:
    """The same force split (or both None); a NaN θ_ax equals a NaN."""
    if a is None or b is None:
        assert a is None and b is None
        return
    for name in ("f_p", "f_l", "f_r"):
        assert _vec_equal(getattr(a, name), getattr(b, name)), name
    assert a.theta_ax == b.theta_ax or (math.isnan(a.theta_ax) and math.isnan(b.theta_ax))


#: AutopilotStatus fields recorded in other units (mm/s, ms): back in SI within an ulp
_CONVERTED = ("speed_m_s", "decision_s_mean", "decision_s_max")


def assert_autopilot_equal(a: AutopilotStatus | None, b: AutopilotStatus | None) -> None:
    """The same Auto status (or both None), the fields converted for the recording within
    1e-15 relative, ``b`` of the typed records."""
    if a is None or b is None:
        assert a is None and b is None
        return
    for name in _CONVERTED:
        va, vb = getattr(a, name), getattr(b, name)
        assert (va is None and vb is None) or vb == pytest.approx(va, rel=1e-15, abs=0), name
    assert replace(a, **{n: None for n in _CONVERTED}) == replace(b, **{n: None
                                                                       for n in _CONVERTED})
    assert isinstance(b.phase, AutoPhase) and all(isinstance(e, AutopilotLogEntry)
                                                  for e in b.log)


def assert_snapshot_equal(a: Snapshot, b: Snapshot) -> None:
    """Snapshot ``b`` (read back) is ``a`` (written), field by field."""
    assert a.t == b.t and a.tick == b.tick and a.state == b.state and a.reason == b.reason
    assert a.params == b.params
    for name in ("heading", "actuator_target", "actuator_axis", "actuator_actual"):
        assert _vec_equal(getattr(a, name), getattr(b, name)), name
    assert a.theta_ax == b.theta_ax and a.motor_angle_deg == b.motor_angle_deg
    assert (a.travelled_m, a.speed_m_s, a.net_roll_turns) == (
        b.travelled_m, b.speed_m_s, b.net_roll_turns)
    assert_forces_equal(a.forces, b.forces)
    assert_autopilot_equal(a.autopilot, b.autopilot)
    assert a.autopilot_events == b.autopilot_events
    assert a.faults == b.faults and a.warnings == b.warnings
    assert a.truth == b.truth
    if a.estimate is None:
        assert b.estimate is None
    else:
        ea, eb = a.estimate, b.estimate
        assert ea.t == eb.t and ea.ok == eb.ok and ea.moment == eb.moment
        for name in ("position", "moment_dir", "axis"):
            assert _vec_equal(getattr(ea, name), getattr(eb, name)), name
        assert ea.residual_rms_T == eb.residual_rms_T and ea.info == eb.info
