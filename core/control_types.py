"""Commands to, and state snapshots from, the SMAL controller (SI units inside).

Every operator action and parameter change is a :class:`Command` put on the
controller's one thread-safe channel; every tick the controller publishes a
:class:`Snapshot` (console, recordings and benchmarks read only these).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from core.schedules import Mode
from core.types import CapsuleEstimate, SimTruth


class ControllerState(StrEnum):
    IDLE = "idle"
    ACQUIRING = "acquiring"
    PROPELLING = "propelling"
    PAUSED = "paused"
    FAULT = "fault"  # latched until Reset
    ESTOP = "emergency stop"  # latched until Reset


class AutoPhase(StrEnum):
    """What mode Auto (core.controller.autopilot) is doing, as its status reports it."""

    CLIMB = "climb"  # between probes of the perturb-and-observe climb
    PROBE = "probe"  # a probe's window runs (one parameter one step off)
    SETTLED = "settled"  # no probe may run now (frozen, backed off or guarded)
    RECOVER = "recover"  # a step of the recovery ladder acts (stuck)
    ONE_WAY_TURN = "one-way turn"  # the ladder's one-way turn
    TURNING_BACK = "turning back"  # the turn's way back, or the net-roll guard's
    TWIST_ALARM = "twist alarm"  # the twist alarm acts: nothing changes
    ASKED = "asked"  # paused to ask the operator
    OFF = "off"  # the mode changed away from Auto


@dataclass(frozen=True)
class OperatorParams:
    """The operator's settings. Defaults: the paper's operating point (Sec. IV)."""

    mode: Mode = Mode.RRMA
    theta_ar: float = math.radians(90.0)  # rad, RRMA half-range, (0, π]
    alpha: float = math.radians(10.0)  # rad
    beta: float = 0.0  # rad
    d: float = 0.15  # m, capsule–actuator distance
    speed: float = math.radians(360.0)  # rad/s, actuator speed


@dataclass(frozen=True)
class OperatorLimit:
    """The allowed range of one operator parameter: the one table that the console's
    sliders show, the console's server-side checks enforce and the controller validates.

    ``lo``/``hi``/``step`` are in the GUI's unit (``label`` names it); ``si_per_unit``
    converts to SI. ``reason`` says why the range is what it is.
    """

    field: str  # OperatorParams field
    label: str
    lo: float
    hi: float
    step: float
    si_per_unit: float  # multiply the GUI value by this to get SI
    reason: str

    @property
    def hint(self) -> str:
        return self.reason

    @property
    def lo_si(self) -> float:
        return self.lo * self.si_per_unit

    @property
    def hi_si(self) -> float:
        return self.hi * self.si_per_unit

    def to_si(self, value: float) -> float:
        return float(value) * self.si_per_unit

    def from_si(self, value: float) -> float:
        v = float(value) / self.si_per_unit
        return min(self.hi, max(self.lo, round(v / self.step) * self.step))

    def contains_si(self, value) -> bool:
        """Whether an SI value lies in the range (with a relative rounding margin)."""
        if not (isinstance(value, int | float) and not isinstance(value, bool)
                and math.isfinite(value)):
            return False
        tol = 1e-9 * max(abs(self.lo_si), abs(self.hi_si), 1e-12)
        return self.lo_si - tol <= value <= self.hi_si + tol


_DEG = math.pi / 180.0

#: The operator's parameters and their ranges (why): θ_ar 10–180° — the schedule needs
#: (0°, 180°], below 10° the reciprocation barely turns the capsule (the paper sweeps
#: 10–90°, Sec. III-B); α ±30° and β ±45° keep the actuator well above the capsule
#: (large tilts move it over the patient's side, toward the arm's reach limit) — the
#: paper uses α = 10°, β = 0°; d 100–250 mm — the force scales as d⁻⁴, so below 100 mm
#: the attraction of the 50 mm N42 sphere grows > 5× the operating point's and can press
#: the capsule into the wall, above 250 mm it drops below ~13 % of it; actuator speed
#: 30–720 °/s — the paper runs 360 °/s; 720 °/s stays far below the RMD-L-90's no-load
#: speed while keeping the capsule able to follow the field.
OPERATOR_LIMITS: tuple[OperatorLimit, ...] = (
    OperatorLimit("theta_ar", "θ_ar (°)", 10.0, 180.0, 5.0, _DEG,
                  "RRMA half-range: the actuator reciprocates over 180° ± θ_ar"),
    OperatorLimit("alpha", "α (°)", -30.0, 30.0, 1.0, _DEG,
                  "Tilt of the actuator offset about the plane normal (Fig. 2a)"),
    OperatorLimit("beta", "β (°)", -45.0, 45.0, 1.0, _DEG,
                  "Tilt of the actuator offset about the heading (Fig. 2b)"),
    OperatorLimit("d", "d (mm)", 100.0, 250.0, 5.0, 1e-3,
                  "Capsule–actuator centre distance"),
    OperatorLimit("speed", "Actuator speed (°/s)", 30.0, 720.0, 10.0, _DEG,
                  "Rotation speed of the actuator magnet"),
)
OPERATOR_LIMIT_BY_FIELD = {s.field: s for s in OPERATOR_LIMITS}


class CommandKind(StrEnum):
    START = "start"
    STOP = "stop"
    PAUSE = "pause"
    RESUME = "resume"
    ESTOP = "estop"
    RESET = "reset"
    SET_PARAMS = "set_params"
    #: the operator in control vanished (browser closed, heartbeat lost): propulsion
    #: pauses (acquisition stops); resuming needs an explicit Start
    OPERATOR_LOST = "operator_lost"
    #: the autopilot's operator settings (mode Auto, core.controller.autopilot): ``params``
    #: ``{"freeze": [names], "unfreeze": [names], "ranges": {name: [lo, hi] (SI)}}``; a
    #: frozen parameter stays as set, a range narrows the operator limits Auto may use
    AUTOPILOT = "autopilot"
    #: the operator asks the twist alarm to unwind now (PROPELLING or PAUSED; whatever
    #: its configured action): the actuator turns back until |net roll| ≤ the unwind
    #: level, then the mode's schedule goes on (core.controller.alarms)
    UNWIND = "unwind"


@dataclass(frozen=True)
class Command:
    """One operator action. ``params`` holds the changed OperatorParams fields (SI)."""

    kind: CommandKind
    params: dict = field(default_factory=dict)
    client: str = "local"  # who sent it (recorded)


#: Snapshot.warning_codes: the kinds of warning the controller publishes (code → what it
#: means). A front end keys its notifications and priorities on these.
WARNING_CODES: dict[str, str] = {
    "array_read": "the array's read failed this tick (the sensor watchdog acts on a gap)",
    "autopilot_rejected": "a command to mode Auto was refused",
    "command_ignored": "a motion command while a fault or E-stop is latched",
    "params_rejected": "operator parameters outside the limits were refused",
    "height_limited": "the magnet's target was raised to the minimum height",
    "holding_lost": "holding the devices: localization not ok for several ticks",
    "net_roll": "the capsule's net roll passed the twist alarm level",
    "auto": "mode Auto's decision or note",
    "heading_assumed": "the heading is the operator's: the capsule's axis is not known",
}


@dataclass(frozen=True)
class ForceSplit:
    """The model force on the capsule at one actuator angle, split as in the paper's
    Fig. 2(d) (world frame, N): ``f_p`` along the heading ω̂_dc (propulsive), ``f_l`` along
    the normal of plane U (lateral), ``f_r`` the rest (f = f_p + f_l + f_r). The sweep over
    many angles is :class:`core.actuation.ForceSplit`; this is one of its rows."""

    f_p: np.ndarray  # (3,) N
    f_l: np.ndarray  # (3,) N
    f_r: np.ndarray  # (3,) N
    #: rad, the commanded actuator angle θ_ax they are for (NaN: not known, as in a
    #: recording written without it)
    theta_ax: float = math.nan


@dataclass(frozen=True)
class AutopilotLogEntry:
    """One of mode Auto's events (a decision with its reason, an operator's setting)."""

    t: float  # s, controller time it was noted
    text: str


@dataclass(frozen=True)
class AutopilotStatus:
    """Mode Auto's state in a snapshot (core.controller.autopilot; SI units).

    A recording keeps its JSON form (``core.recording.messages``: speeds there in mm/s,
    decision times in ms, the log as [t, text] pairs)."""

    log: tuple[AutopilotLogEntry, ...]  # the latest events (at most LOG_LENGTH), oldest first
    events: int  # events noted since the autopilot was made (the log keeps the latest)
    phase: AutoPhase
    frozen: tuple[str, ...]  # the parameters the operator froze, sorted
    ranges: dict[str, tuple[float, float]]  # the operator's Auto ranges (lo, hi), SI
    speed_m_s: float | None  # m/s, progress over the last window (None before one ended)
    probe: str | None  # the parameter being probed, if any
    recovery_step: int  # the recovery ladder's steps taken (0: none)
    pole_slips: int  # pole slips counted since Start
    relaxed: int  # recovery steps undone since Start
    operator_requests: int  # pauses that asked the operator since Start
    changes: int  # parameter changes since Start
    decision_s_mean: float  # s, mean compute (CPU) time of a tick of Auto
    decision_s_max: float  # s, the largest
    decision_ticks: int  # ticks of Auto measured
    decision_ticks_over_0_1ms: int  # of them, the ones over 0.1 ms


@dataclass(frozen=True)
class Snapshot:
    """Controller state after one tick (world frame, SI)."""

    t: float  # s, controller time (frame timestamp)
    tick: int
    state: ControllerState
    reason: str  # why we are in this state (fault text, "stuck", …), "" if none
    params: OperatorParams
    estimate: CapsuleEstimate | None
    heading: np.ndarray | None  # (3,) unit ω̂_dc in use
    actuator_target: np.ndarray | None  # (3,) m, commanded p_a
    actuator_axis: np.ndarray | None  # (3,) unit, commanded ω̂_a
    theta_ax: float  # rad, commanded actuator angle (unwrapped)
    actuator_actual: np.ndarray | None  # (3,) m, arm feedback
    motor_angle_deg: float | None  # motor feedback
    travelled_m: float  # distance travelled along the path since Start
    speed_m_s: float  # capsule speed (smoothed)
    net_roll_turns: float  # capsule net roll about its axis since Start (turns)
    forces: ForceSplit | None  # model forces at the capsule (None before the first pose)
    faults: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()  # what the operator reads, one line each
    #: the kind of each warning (WARNING_CODES), same order: a front end dedupes and ranks
    #: by it, never by the text (which may carry a live number); empty in old recordings
    warning_codes: tuple[str, ...] = ()
    #: what each warning is about, same order: its numbers in SI and names (e.g.
    #: height_limited: {"min_height_m": 0.08}); the console words a warning from its code
    #: and these (console.warning_text), ``warnings`` is the log's plain line. Empty dicts
    #: for warnings without fields; empty in old recordings
    warning_fields: tuple[dict, ...] = ()
    tick_ms: float = 0.0  # compute time of this tick
    loop_hz: float = 0.0  # measured tick rate
    #: simulation only (None on hardware): the world's ground truth after the tick,
    #: hardware.sim.world.SimWorld.truth() — capsule_position_m, s_m, twist_rad, loads in
    #: N, … (SI, the unit in each field's name; recorded as /sim/truth)
    truth: SimTruth | None = None
    #: s, time.monotonic() when the snapshot was published: a display compares it with
    #: its own clock to tell a live loop from a stopped one
    published_monotonic: float = 0.0
    #: the net-roll (twist) alarm (core.controller.alarms): its phase now ("" none, "warn",
    #: "pause", "unwinding", "braking"), the configured action ("warn", "pause", "unwind"),
    #: the alarm level and the level unwinding returns to (turns; NaN if not unwinding)
    twist_alarm: str = ""
    twist_alarm_action: str = ""
    net_roll_alarm_turns: float = math.nan
    net_roll_unwind_to_turns: float = math.nan
    #: mode Auto only (core.controller.autopilot): its state now, None in the other modes
    autopilot: AutopilotStatus | None = None
    #: N, the operator's force limit on the model force (Auto stays within it; NaN: a
    #: recording from before it)
    force_limit_N: float = math.nan
    #: the autopilot's decisions in this tick, each with its reason ("θ_ar 90° → 135°: …")
    autopilot_events: tuple[str, ...] = ()
