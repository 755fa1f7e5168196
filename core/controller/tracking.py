"""What the controller knows of the capsule (bed frame, SI): the localizer fed with the
actuator's actual field, the latest estimate, the observables derived from the good
estimates, and how long good estimates have been missing.

* A frame is fitted with the actuator's state when it was sampled
  (:class:`~core.controller.actuator_history.ActuatorTrack`: this tick's state for a
  frame read at once); that pair is the frame's :class:`FieldInputs`.
* Good (``ok``) estimates update the heading, the filtered position the arm target
  follows, and (while propelling) the progress and net roll (:mod:`.observables`).
* Localization loss: ``lost_ticks`` counts the fresh frames not ``ok`` in a row (and, in
  an active state, the ticks without a fresh frame), ``ok_run`` the good ones in a row;
  :meth:`CapsuleTrack.loss` says what the state machine does about it
  (:class:`LossVerdict`: hold after ``lost_hold_ticks``, FAULT after ``lost_stop_ticks``).
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

import numpy as np

from core.actuation import magnet_frame
from core.controller.actuator_history import ActuatorTrack
from core.controller.autopilot import moment_lag
from core.controller.config import ControllerConfig
from core.controller.observables import Heading, PositionFilter, Progress
from core.devices import ArmState
from core.types import CapsuleEstimate, MagFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FieldInputs:
    """The actuator's state a frame is fitted with: its centre ``p_actuator`` (3,) m and
    moment ``m_actuator`` (3,) A·m², when the frame was sampled, and the magnet's
    mounting frame ``r_actuator`` (3, 3) (:func:`core.actuation.magnet_frame`; None:
    unknown), in which the localizer estimates the centre's offset."""

    p_actuator: np.ndarray
    m_actuator: np.ndarray
    r_actuator: np.ndarray | None = None


class LossVerdict(StrEnum):
    USABLE = "usable"  # localization is good enough to act on
    RESUMED = "resumed"  # usable again after a hold: motion restarts
    HOLD = "hold"  # not ok for ``lost_hold_ticks``: hold the devices now
    HOLDING = "holding"  # still not ok: the devices stay held
    FAULT = "fault"  # not ok for ``lost_stop_ticks``


class CapsuleLocalizer(Protocol):
    """What the controller needs of a localizer (core.localization.Localizer is one)."""

    def update(self, frame: MagFrame, actuator_position=None,
               actuator_moment=None, actuator_rotation=None) -> CapsuleEstimate:
        """The capsule in this frame, the actuator's field removed (``actuator_rotation``:
        the magnet's mounting frame, or None)."""

    def seed_heading(self, direction) -> None:
        """The operator's heading (3,) at Start: the axis's sign until real progress."""


def _accepts(fn, name: str) -> bool:
    """Whether the callable ``fn`` takes a keyword argument ``name``."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


class CapsuleTrack:
    """The capsule as the controller tracks it (module doc), from a
    :class:`CapsuleLocalizer`."""

    def __init__(self, config: ControllerConfig, localizer: CapsuleLocalizer):
        self.config = config
        self.localizer = localizer
        # (a localizer written to the older protocol takes no mounting frame)
        self._rotation_kw = _accepts(localizer.update, "actuator_rotation")
        self.actuator = ActuatorTrack(config.m_actuator)
        self.estimate: CapsuleEstimate | None = None  # the last fit's
        self.field_inputs: FieldInputs | None = None  # the last fitted frame's
        self.heading = Heading(config)
        self.position = PositionFilter(config)
        self.progress = Progress(config)
        self.lost_ticks = 0
        self.ok_run = 0
        self.holding = False  # the devices are held for the loss

    def pair(self, frame: MagFrame, theta: float, arm: ArmState,
             host_clock: Callable[[], float]) -> FieldInputs:
        """The actuator's state at ``frame``'s sampling (``theta``: this tick's θ_ax rad,
        ``arm`` its arm state, for a frame read at once; ``host_clock``: the clock of
        ``MagFrame.t_host``)."""
        p, m = self.actuator.for_frame(frame, theta, arm.p_actuator, arm.axis, host_clock)
        # (the mounting frame only for a localizer that takes it: a tick's work)
        rot = magnet_frame(arm.axis, arm.roll) if self._rotation_kw else None
        self.field_inputs = FieldInputs(p, m, rot)
        return self.field_inputs

    def localize(self, frame: MagFrame, inputs: FieldInputs) -> str | None:
        """Fit ``frame`` with the actuator's field ``inputs`` removed; the fault text if
        the localizer raised (a localizer bug must not leave the devices running: the
        estimate is then None and the error logged)."""
        try:
            kw = {"actuator_rotation": inputs.r_actuator} if self._rotation_kw else {}
            self.estimate = self.localizer.update(frame, actuator_position=inputs.p_actuator,
                                                  actuator_moment=inputs.m_actuator, **kw)
        except Exception as e:  # handed to the caller as a fault, logged with its trace
            log.exception("localization failed at t = %.3f s (frame %d)", frame.t, frame.seq)
            self.estimate = None
            return f"localization: {type(e).__name__}: {e}"
        return None

    def count(self, fresh: bool, ok: bool, active: bool) -> None:
        """This tick: a ``fresh`` frame whose estimate is ``ok``; ``active``: the state is
        ACQUIRING, PROPELLING or PAUSED (a missing frame counts as lost then)."""
        if fresh:
            self.lost_ticks = 0 if ok else self.lost_ticks + 1
            self.ok_run = self.ok_run + 1 if ok else 0
        elif active:
            self.lost_ticks += 1
            self.ok_run = 0

    def loss(self) -> LossVerdict:
        """What localization loss asks of the state machine now (module doc)."""
        cfg = self.config
        if self.lost_ticks >= cfg.lost_stop_ticks:
            return LossVerdict.FAULT
        if self.lost_ticks >= cfg.lost_hold_ticks:
            if self.holding:
                return LossVerdict.HOLDING
            self.holding = True
            return LossVerdict.HOLD
        if self.holding:
            self.holding = False
            return LossVerdict.RESUMED
        return LossVerdict.USABLE

    def observe(self, est: CapsuleEstimate, t: float, propelling: bool) -> None:
        """A good estimate at controller time ``t`` (s): heading, filtered position and,
        while ``propelling``, progress and net roll."""
        p = np.asarray(est.position, float)
        self.heading.update(est)
        # the arm target follows the frame's own fit (low-passed by position_tau): the
        # track lags a capsule that slips or is dragged, and a magnet placed behind the
        # capsule pulls it back (measured on the phantom: 5 mm in 8 s instead of 265 mm);
        # heading, progress, speed and the display use the track
        fit_p = est.info.get("fit_position")
        self.position.update(np.asarray(fit_p, float) if fit_p is not None else p)
        if propelling:
            axis = None
            if est.info.get("axis_source") == "normal" and est.axis is not None \
                    and np.all(np.isfinite(est.axis)):
                axis = np.asarray(est.axis, float)  # the moment's sweep-plane normal
            self.progress.update(t, p, est.moment_dir, self.heading.value, axis)

    def lag(self, fresh: bool, std_max: float) -> float | None:
        """The angle (rad) of the actuator's field ahead of the measured moment about the
        heading (``autopilot.moment_lag``) at this ``fresh`` frame's fit, only from a sure
        estimate (``ok``, 1-σ position at most ``std_max`` m: a poor one would count pole
        slips that are not); else None."""
        est, inputs = self.estimate, self.field_inputs
        if not (fresh and est is not None and est.ok and inputs is not None
                and est.position_std_m <= std_max):
            return None
        fit_p = est.info.get("fit_position") if est.info else None  # this frame's fit
        return moment_lag(est.position if fit_p is None else fit_p, est.moment_dir,
                          self.heading.value, inputs.p_actuator, inputs.m_actuator)
