"""The sweep-plane normal only where the window shows one plane (core.localization.axis,
issue 24): flatness, the half-windows' agreement, no observation while jerked, and a 1-σ
that carries the systematic part."""

from __future__ import annotations

import math

import numpy as np

from core.localization.axis import AxisEstimator
from core.localization.model import tangent_basis


def _angle(a, b) -> float:
    c = abs(float(a @ b)) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, c)))


def _rot(axis, ang):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * k @ k


def _window(moments, positions=None, dt=0.01):
    ax = AxisEstimator(history_s=1.0)
    for k, m in enumerate(moments):
        p = np.zeros(3) if positions is None else positions[k]
        ax.push(k * dt, p, m / np.linalg.norm(m))
    return ax, ax.estimate(moments[-1] / np.linalg.norm(moments[-1]))


def test_a_healthy_sweep_gives_the_normal_with_a_small_spread_between_halves():
    axis = np.array([1.0, 0.0, 0.0])
    e = tangent_basis(axis)
    rng = np.random.default_rng(1)
    ms = []
    for k in range(100):  # RRMA: ±90° twice a second, 0.3° noise
        th = math.radians(90.0) * math.sin(2 * math.pi * 2.0 * k * 0.01)
        ms.append(e[:, 0] * math.cos(th) + e[:, 1] * math.sin(th) + rng.normal(0, 0.005, 3))
    ax, r = _window(ms)
    assert r.source == "normal" and ax.normal_refused == ""
    assert _angle(r.axis, axis) < 1.0
    assert ax.diagnostics["flatness"] < 0.0015
    assert ax.diagnostics["half_angle_rad"] < math.radians(2.0)


def test_a_sweep_pitching_out_of_its_plane_is_refused_not_reported_90_degrees_off():
    """±25° about the axis while the axis pitches ±30° (a capsule jerked about): the
    scatter's smallest eigenvector is the in-plane one, 89.6° from the axis, and the old
    1-σ (8.9°) passed the heading's 20° gate. Now: refused as not flat."""
    axis = np.array([1.0, 0.0, 0.0])
    e = tangent_basis(axis)
    ms = []
    for k in range(100):
        th = math.radians(25.0) * math.sin(2 * math.pi * 2.0 * k * 0.01)
        pitch = math.radians(30.0) * math.sin(2 * math.pi * 1.3 * k * 0.01)
        m = e[:, 0] * math.cos(th) + e[:, 1] * math.sin(th)
        ms.append(_rot(e[:, 1], pitch) @ m)
    ax, r = _window(ms)
    assert r.source != "normal"
    assert ax.normal_refused == "flatness"


def test_two_half_windows_that_disagree_give_no_normal():
    """The plane turns 30° about the moment between the halves: each half is flat, the
    whole is not one plane."""
    a1, a2 = np.array([1.0, 0.0, 0.0]), _rot([0, 0, 1.0], math.radians(30.0)) @ [1.0, 0, 0]
    ms = []
    for k in range(100):
        ax_k = a1 if k < 50 else a2
        e = tangent_basis(ax_k)
        th = 2 * math.pi * 2.0 * k * 0.01
        ms.append(e[:, 0] * math.cos(th) + e[:, 1] * math.sin(th))
    ax = AxisEstimator(history_s=1.0, max_flatness=1.0)  # (the flatness gate alone also
    for k, m in enumerate(ms):                            # catches most such windows)
        ax.push(k * 0.01, np.zeros(3), m)
    r = ax.estimate(ms[-1])
    assert r.source != "normal" and ax.normal_refused == "halves"


def test_the_halves_disagreement_enters_the_reported_sigma():
    axis = np.array([1.0, 0.0, 0.0])
    tilted = _rot([0, 0, 1.0], math.radians(6.0)) @ axis
    ms = []
    for k in range(100):
        e = tangent_basis(axis if k < 50 else tilted)
        th = 2 * math.pi * 2.0 * k * 0.01
        ms.append(e[:, 0] * math.cos(th) + e[:, 1] * math.sin(th))
    ax = AxisEstimator(history_s=1.0, max_flatness=1.0)
    for k, m in enumerate(ms):
        ax.push(k * 0.01, np.zeros(3), m)
    r = ax.estimate(ms[-1])
    assert r.source == "normal"
    assert math.degrees(r.std_rad) >= 2.9  # ≥ half the 6° between the halves
    # (made ⟂ the moment now, it is the newest plane's normal; the old one within 2σ)
    assert _angle(r.axis, tilted) <= math.degrees(r.std_rad)
    assert _angle(r.axis, axis) <= 2.0 * math.degrees(r.std_rad)


def test_a_jerked_capsule_gives_no_normal():
    axis = np.array([1.0, 0.0, 0.0])
    e = tangent_basis(axis)
    rng = np.random.default_rng(4)
    ms, ps = [], []
    for k in range(100):
        th = 2 * math.pi * 2.0 * k * 0.01
        ms.append(e[:, 0] * math.cos(th) + e[:, 1] * math.sin(th))
        ps.append(rng.normal(0.0, 4e-3, 3))  # thrown about by 4 mm RMS
    ax, r = _window(ms, ps)
    assert r.source != "normal" and ax.normal_refused == "jerked"
