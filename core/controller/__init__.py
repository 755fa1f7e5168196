"""The SMAL control loop: frame → localization → heading → RRMA pose → arm + motor.

One :meth:`Controller.tick` per magnetometer frame (100 Hz). A tick

1. drains the thread-safe command channel (Start, Stop, Pause, Resume, E-stop,
   Reset, parameter changes — they all take effect at this tick);
2. takes the frame (or reads it from the array, catching :class:`StaleFrame`),
   reads the arm pose and the motor angle (feedback), and localizes the capsule
   with the actuator's *actual* field removed;
3. runs the state machine and the safety checks;
4. commands the arm (a pose rate-limited in speed and acceleration) and the
   motor (the active mode's θ_ax schedule, as a position command);
5. publishes a :class:`~core.control_types.Snapshot`.

States (``ControllerState``)::

    IDLE ──Start──▶ ACQUIRING ──at operating pose──▶ PROPELLING ◀──Resume── PAUSED
      ▲                 │                                │ ──Pause / stuck──▶ │
      └──────Stop───────┴────────────────────────────────┴────────Stop────────┘
    any ──fault──▶ FAULT      any ──E-stop──▶ EMERGENCY STOP   (both latched until Reset → IDLE)

Acquiring: wait for ``acquire_ok_ticks`` consecutive good estimates, then move
the magnet up to the safe approach height, across to above the operating pose
and down onto it (all rate-limited); the motor holds its angle meanwhile.

Heading ω̂_dc: the estimated capsule axis ω̂_c (only estimates whose reported
1-σ ``info["axis_std_rad"]`` is below ``heading_max_axis_std``), its sign chosen continuous with
the heading in use (which starts at ``ControllerConfig.initial_heading``, the
direction the operator wants to go: the tube's direction is not known in real
life), low-pass filtered (``heading_tau``) and rate-limited
(``heading_max_rate``). Before the localizer knows the axis (it needs the
capsule to rotate or move), the initial heading is used; the first seconds of
propulsion are the warm-up that reveals the axis.

Safety (each leads to the safe state — motor stopped, arm stopped — in the
tick where it is detected, with the reason in ``Snapshot.reason``):

* sensor watchdog: no fresh frame for ``watchdog_timeout`` (counted in ticks);
* localization not ``ok``: after ``lost_hold_ticks`` the arm and motor hold;
  after ``lost_stop_ticks`` → FAULT;
* any arm or motor error (CAN timeout, protective stop, drive error flags);
* magnet–capsule distance above ``max_distance`` while propelling;
* magnet height above the bed (z of the magnet centre, the bed is z = 0) is
  clamped to ``min_height`` (a warning, not a fault).

Observables: travelled distance = signed progress along the heading of the
low-pass filtered estimate, accumulated in steps of ``progress_step`` (so
localization noise does not add up); speed = travelled over the last
``speed_window`` s; net roll = the unwrapped angle of the estimated moment
about the heading (turns), the observable proxy for twist risk.

Structure: :mod:`.config` (settings and the operator parameters' checks),
:mod:`.limiter` (the arm target's rate limiter), :mod:`.observables` (heading,
position filter, progress, net roll), :mod:`.tracking` (the localizer fed with the
actuator's field, the estimate, the observables, localization loss),
:mod:`.actuator_history` (the actuator's state when a frame was sampled),
:mod:`.device_link` (the arm and motor calls, feedback, the latch),
:mod:`.motor_drive` (schedule and shaft angle), :mod:`.pose` (the operating pose, the
envelope check, the model forces), :mod:`.acquisition` (ACQUIRING's phases) and
:mod:`.manoeuvre` (its calibration manoeuvre), :mod:`.alarms` (the twist alarm),
:mod:`.autopilot` (mode Auto), :mod:`.controller` (command channel, state machine,
safety, the tick).
"""

from core.controller.config import ControllerConfig, apply_changes, validate_params
from core.controller.controller import Controller

__all__ = ["Controller", "ControllerConfig", "apply_changes", "validate_params"]
