"""The controller's net roll (core.controller.observables.Progress): counted about the
capsule's own axis where the localizer knows it, so a wrong heading cannot hide a spin."""

from __future__ import annotations

import math

import numpy as np

from core.controller.config import ControllerConfig
from core.controller.observables import Progress


def _rot(axis: np.ndarray, ang: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * k @ k


def _spin(turns: float, axis: np.ndarray, heading: np.ndarray, use_axis: bool,
          flip_axis_every: int = 0) -> float:
    """A capsule that spins ``turns`` about ``axis`` in place; the roll Progress reads."""
    cfg = ControllerConfig()
    pr = Progress(cfg)
    axis = axis / np.linalg.norm(axis)
    m0 = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    m0 /= np.linalg.norm(m0)
    n = int(abs(turns) * 100)  # 3.6° a tick
    for k in range(n + 1):
        m = _rot(axis, 2 * math.pi * turns * k / n) @ m0
        a = axis
        if flip_axis_every and (k // flip_axis_every) % 2:
            a = -axis  # an estimator whose sign convention changed: the sense must not
        pr.update(k * cfg.period, np.zeros(3), m, heading, a if use_axis else None)
    return pr.net_roll


def test_net_roll_about_the_true_axis_counts_every_turn_whatever_the_heading():
    axis = np.array([1.0, 0.0, 0.0])
    for off_deg in (0.0, 30.0, 60.0, 80.0):
        h = _rot(np.array([0.0, 0.0, 1.0]), math.radians(off_deg)) @ axis
        for turns in (5.5, -3.0):
            assert abs(_spin(turns, axis, h, True) - turns) < 0.02, (off_deg, turns)


def test_a_heading_that_swings_through_bends_does_not_change_the_count():
    """The capsule spins about its own axis while the heading in use swings ±80° about
    the vertical each second (a winding intestine, a tumbling capsule): counted about the
    capsule's axis the roll is right to 2 %, also where the heading swings past 90° from
    the axis (about the heading the count then changes sense)."""
    cfg = ControllerConfig()
    axis = np.array([1.0, 0.0, 0.0])
    m0 = np.array([0.0, 0.0, 1.0])
    for amp_deg in (80.0, 150.0):
        pr = Progress(cfg)
        n, turns = 1100, 5.5
        for k in range(n + 1):
            m = _rot(axis, 2 * math.pi * turns * k / n) @ m0
            h = _rot(np.array([0.0, 0.0, 1.0]),
                     math.radians(amp_deg) * math.sin(2 * math.pi * k * cfg.period)) @ axis
            pr.update(k * cfg.period, np.zeros(3), m, h, axis)
        assert abs(pr.net_roll - turns) < 0.02 * turns, amp_deg


def test_the_sense_of_roll_follows_the_heading_and_survives_an_axis_sign_change():
    axis = np.array([0.0, 1.0, 0.0])
    # the localizer's axis points backwards to the heading: the roll is still counted
    # in the heading's sense, and an axis that flips sign mid-spin changes nothing
    assert abs(_spin(2.0, -axis, axis, True) - (-2.0)) < 0.02
    assert abs(_spin(2.0, axis, axis, True, flip_axis_every=37) - 2.0) < 0.02
