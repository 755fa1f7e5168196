"""The simulated world: a magnetic capsule in a lumen, the arm, the motor, the sensors.

Ground truth for the simulated devices (DESIGN.md: ``hardware/sim`` owns it).
Equations and parameter choices are written down in ``docs/simulation.md``;
every parameter lives in :class:`hardware.sim.params.WorldParams`.

State of the capsule, relative to the tube's centreline at arc length ``s``:

* ``s`` (m) arc length of the capsule centre along the tube, ``v`` (m/s) axial speed;
* ``y`` (m) lateral offset of the centre along n_l = t × ẑ (to the right looking along
  the tube), ``ydot``; ``chi`` (rad) yaw of the capsule's axis from the local tangent
  towards n_l (about t × n_l), ``chidot``: the capsule lies in the lumen's trough, free
  to move sideways and to turn, restored by the trough and the side wall;
* ``phi`` (rad) roll of the ring's moment about the capsule's axis, measured from the
  tube's parallel-transported normal ``u1`` (turned with the yaw) towards ``u2``;
  ``phidot`` (rad/s);
* ``psi`` (rad) turn of the wall at the capsule about the tube's axis; ``psi_s`` (rad) the
  fixations' slip (the elastic twist is ψ − ψ_s); ``q_t`` (N·m), ``q_n`` (N) the standard
  linear solid's internal torque and constriction (hardware/sim/twist.py: one strain
  energy per side of the capsule);
* for a segment lying on a bench, ``bench_offset`` (m) the tube's own sideways
  displacement at the capsule along n_l: the section under the capsule slides when the
  lateral load it carries passes the bench's friction μ_b·(N_bottom + W_d (+ the rest of
  the segment's weight if an end is free)), restored by the segment's bending between
  held ends (:meth:`SimWorld.bench_hold`); massless, so quasi-static. ``y`` is measured
  from the tube's rest centreline: the trough and the side wall act on y − bench_offset.

One :meth:`SimWorld.step` advances in chunks of ≤ ``field_update_s`` (the actuator's
field and force at the capsule are evaluated once per chunk in a bilinear form
in (cos θ_ax, sin θ_ax) × (cos φ, sin φ), exact for the dipole model since field
and force are linear in each moment: :mod:`hardware.sim.field_model`), each split into
sub-steps of ≤ ``substep_s`` solved semi-implicitly: inertia, the trough and side-wall
springs, the wall's twist spring, the lumen-opening drag, the mucus film (its
shear-thinning coefficient taken at the previous sub-step's slip) and the isotropic
Coulomb friction on the slip (v, ẏ, R(φ̇ − ψ̇), ℓ·χ̇) relative to the wall are implicit
(an exact projection onto the friction disc), the rate-independent nose term an exact
axial projection before it (the wall and its slip law:
:class:`hardware.sim.contact.WallContact`); the step is stable at any size and stick/slip
emerges without regularization. :meth:`SimWorld.truth` reports the state as a
:class:`core.types.SimTruth`.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from core import actuation
from core.geometry import rotate_towards
from core.schedules import AngleSchedule, ScheduleParams
from core.types import SimTruth
from hardware.sim.arm import SimArm
from hardware.sim.contact import ContactLoads, WallContact, side_wall
from hardware.sim.field_model import (
    actuator_basis,
    field_coefficients,
    field_roll,
    magnetic_load,
)
from hardware.sim.motor_model import MotorModel
from hardware.sim.params import WorldParams
from hardware.sim.sources import FieldSources
from hardware.sim.tubes import Tube, load_tube, make_tube
from hardware.sim.twist import side_lengths

_HELD = 1e12  # kg (kg·m²): the inertia of a degree of freedom held by a kinematic push

Vec3 = tuple[float, float, float]


def _wrap_pi(angle: float) -> float:
    """An angle (rad) wrapped to [−π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _yawed(t: Vec3, u1: Vec3, u2: Vec3, nl: Vec3, chi: float) -> tuple[Vec3, Vec3, Vec3]:
    """(c, u1', u2'): the tube frame (t, u1, u2) turned by the yaw χ (rad) about
    a = t × n_l (Rodrigues), so that c = cos χ·t + sin χ·n_l."""
    if chi == 0.0:
        return t, u1, u2
    ax = (t[1] * nl[2] - t[2] * nl[1], t[2] * nl[0] - t[0] * nl[2], t[0] * nl[1] - t[1] * nl[0])
    cs, sn = math.cos(chi), math.sin(chi)

    def rot(u: Vec3) -> Vec3:
        x = (ax[1] * u[2] - ax[2] * u[1], ax[2] * u[0] - ax[0] * u[2], ax[0] * u[1] - ax[1] * u[0])
        k = _dot(ax, u) * (1.0 - cs)
        return (u[0] * cs + x[0] * sn + ax[0] * k, u[1] * cs + x[1] * sn + ax[1] * k,
                u[2] * cs + x[2] * sn + ax[2] * k)

    return rot(t), rot(u1), rot(u2)


class SimWorld:
    """Capsule + tube + tissue twist + arm + motor (+ sensors), advanced by :meth:`step`.

    ``tube``: a :class:`Tube`, a name from :data:`hardware.sim.tubes.TUBE_NAMES`, or a
    tube file (.json/.csv/.npz, :func:`hardware.sim.tubes.load_tube`).
    ``seed`` shapes the seeded tube, the wall's friction heterogeneity and the sensors.
    """

    def __init__(
        self,
        tube: Tube | str = "colon155",
        params: WorldParams | None = None,
        seed: int = 0,
        sensors: bool = True,
    ):
        self.params = p = params or WorldParams()
        self.seed = int(seed)
        if isinstance(tube, str | Path) and Path(tube).suffix.lower() in (".json", ".csv", ".npz"):
            tube = load_tube(tube)
        self.tube = make_tube(tube, seed=seed, params=p) if isinstance(tube, str) else tube
        if not isinstance(self.tube, Tube):
            raise TypeError(f"tube must be a Tube or a tube name, got {type(tube).__name__}")
        self.t = 0.0
        #: the true magnet (the configured one is params.actuator_moment_Am2) and its
        #: centre off the configured mounting, in the magnet frame (m)
        self.actuator_moment = float(p.actuator_moment_Am2) * (1.0 + p.actuator_moment_error)
        self._mount_error = np.array([p.actuator_mount_error_x_m, p.actuator_mount_error_y_m,
                                      p.actuator_mount_error_z_m])
        if not (self.actuator_moment > 0 and np.all(np.abs(self._mount_error) < 0.05)):
            raise ValueError(f"WorldParams.actuator_moment_error must be > -1 and the mount "
                             f"errors within ±50 mm; got {p.actuator_moment_error}, "
                             f"{self._mount_error} m")
        self.capsule_moment = float(p.capsule_moment_Am2)
        half = 0.5 * p.capsule_length_m
        if self.tube.length <= 2 * half:
            raise ValueError(
                f"tube {self.tube.name!r} is {self.tube.length:.4f} m long; it must be longer "
                f"than the capsule ({p.capsule_length_m} m)"
            )
        self._s_min, self._s_max = half, self.tube.length - half
        self._init_constants(p)
        # devices
        self._step_listeners: list = []
        #: on the wall clock (run_on_wall_clock): (world t, time.monotonic()) at the last
        #: step's end, and how far past it device_time may run (s); None: simulated time
        self._wall_anchor: tuple[float, float] | None = None
        self._wall_max_ahead_s: float | None = None
        self.motor_model = MotorModel(clock=lambda: self.t)
        self.motor_model.set_angle_origin(180.0)
        s0 = self._s_min
        pose = self.operating_pose(s0)
        self.arm = SimArm(
            pose.p_actuator, pose.axis, params=p, step=self.step, clock=lambda: self.t
        )
        # capsule state
        self.s, self.v = s0, 0.0
        self.y = self.ydot = self.chi = self.chidot = 0.0
        self.phi, self.phidot = 0.0, 0.0
        self._reset_twist()
        self._reset_bench()
        self._slip_prev, self._froll_prev = 0.0, 0.0
        self.peak_twist = 0.0
        self.finished = False
        self._last_slip_t = -math.inf
        self.pole_slips = 0
        self._out = ContactLoads()
        self._theta = self._theta_now()
        self.place_capsule(s0, roll_rad=None)
        # sensors (the localization helper's module; optional)
        #: False removes the capsule from what the sensors see (calibration, background)
        self.capsule_present = True
        self.array = None
        if sensors:
            try:
                from hardware.sim.array import SimMagnetometerArray
            except ModuleNotFoundError as e:
                if e.name != "hardware.sim.array":
                    raise
            else:
                self.array = SimMagnetometerArray(self.sources, seed=self.seed)

    def _init_constants(self, p: WorldParams) -> None:
        """Plain-float constants of the integrator, the twist body of this tube (open section
        for a loose wall, a closed ring for a bore held open) and its wall contact."""
        self._m = p.capsule_mass_kg
        self._I = p.roll_inertia_kg_m2
        self._Iy = p.yaw_inertia_kg_m2
        self._R = p.capsule_radius_m
        self._ell = p.contact_length_m / math.sqrt(12.0)  # RMS lever of the yaw slip
        r_mean = float(np.mean(self.tube.samples[2]))
        #: the twisted wall (one strain energy per side: hardware/sim/twist.py)
        self._twall = p.twist_wall(r_mean, held_open=self.tube.wall == "open")
        self._bench = self.tube.on_bench and p.bench_friction > 0.0
        self._bench_lever = p.bench_friction * (p.capsule_radius_m + p.wall_thickness_m)
        self._g = p.gravity_m_s2
        self._lever = 2.0 / p.contact_length_m
        #: the wall under the capsule: friction along the tube, loads, the slip law
        self.contact = WallContact(self.tube, p, self.seed)
        self._pose_cache: tuple | None = None
        self._frame_cache: tuple | None = None
        self._driven: tuple[float, float] | None = None
        self._hold_wall = False
        self._truth_cache: tuple | None = None

    # ------------------------------------------------------------------------------
    # set-up helpers
    # ------------------------------------------------------------------------------
    def operating_pose(self, s_m: float | None = None) -> actuation.ActuatorPose:
        """Actuator pose at the operating point (α, β, d of the params) over arc length s."""
        p = self.params
        s = self.s if s_m is None else s_m
        return actuation.actuator_pose(
            self.tube.point(s), self.tube.tangent(s), p.distance_m, p.alpha_rad, p.beta_rad
        )

    def place_capsule(self, s_m: float, roll_rad: float | None = 0.0) -> None:
        """Put the capsule at rest at arc length s (m) on the centreline, along the
        tangent, tissue untwisted.

        ``roll_rad`` is φ (rad, from the tube frame's u1); ``None`` aligns the moment with
        the actuator's field at the capsule (the magnetic rest position).
        """
        if not math.isfinite(s_m) or not (self._s_min <= s_m <= self._s_max):
            raise ValueError(
                f"s_m must be in [{self._s_min:.4f}, {self._s_max:.4f}] m (capsule inside "
                f"tube {self.tube.name!r}), got {s_m}"
            )
        self.s, self.v, self.phidot = float(s_m), 0.0, 0.0
        self.y = self.ydot = self.chi = self.chidot = 0.0
        self._reset_twist()
        self._reset_bench()
        self._slip_prev, self._froll_prev = 0.0, 0.0
        self.finished = False
        self._last_slip_t = -math.inf
        self._update_field()
        self.phi = self._field_roll() if roll_rad is None else float(roll_rad)
        self._out.lag = self._lag_now()

    def _reset_bench(self) -> None:
        """The segment back at rest on its bench: not slid sideways."""
        self.bench_offset = 0.0  # m, the tube's sideways displacement at the capsule (n_l)
        self.bench_lateral = 0.0  # N, the bench's sideways friction on the tube (last sub-step)
        self.bench_slides = 0  # sub-steps in which the tube slid on its bench

    def bench_hold(self, s_m: float | None = None) -> tuple[float, float]:
        """(k_b (N/m), W_b (N)) of a segment on its bench for the capsule at ``s_m`` (m,
        default: where it is): the lateral stiffness of the segment at the capsule, held
        at both ends (pinned, clamped), from the in-plane bending of its flattened wall
        (two layers 2h thick, π·r0 wide: EI = E·2h·(π r0)³/12; a beam of length L loaded
        at a, b from its ends: pinned 3EI·L/(a²b²), clamped 3EI·L³/(a³b³)); with a free
        end the section can only slide with the whole segment, so the segment's weight
        outside the capsule, W_b, adds to what the bench's friction holds (else 0)."""
        p, tube = self.params, self.tube
        s = self.s if s_m is None else float(s_m)
        r0 = tube.radius(s)
        a, b, length = max(s, 1e-3), max(tube.length - s, 1e-3), tube.length
        cond = int(round(p.segment_end_condition))
        if cond == 0:
            w = (p.wall_density_kg_m3 * p.gravity_m_s2 * p.wall_thickness_m * 2.0 * math.pi
                 * r0 * max(length - p.contact_length_m, 0.0))
            return 0.0, w
        ei = p.wall_modulus_Pa * 2.0 * p.wall_thickness_m * (math.pi * r0) ** 3 / 12.0
        if cond == 1:
            return 3.0 * ei * length / (a * a * b * b), 0.0
        return 3.0 * ei * length ** 3 / (a ** 3 * b ** 3), 0.0

    def _reset_twist(self) -> None:
        self.psi = self.psidot = self.psi_s = self.q_t = self.q_n = 0.0
        #: the wall tore (a helical fibre strain past WorldParams.wall_failure_strain): the
        #: run ends as "torn", never as a number
        self.torn = False
        self.fibre_strain = 0.0  # 1, the larger side's helical fibre strain now
        self.wall_torque = 0.0  # N·m, the wall's (elastic + viscous) torque now
        self.bench_torque = 0.0  # N·m, the bench's friction on the wall in the last sub-step
        #: contract 18, over the run: the largest ratio of the wall's torque to what could
        #: hold it at that instant (the capsule: R·(μN + F_film) sliding, its magnetic
        #: torque capacity m_c·|B⊥| sticking; plus a bench's T_g), the largest fibre strain,
        #: the largest constriction (N)
        self.max_wall_torque_ratio = 0.0
        self.max_fibre_strain = 0.0
        self.peak_constriction = 0.0

    def twist_sides(self, s_m: float | None = None
                    ) -> tuple[tuple[float, float], tuple[str, str]]:
        """((ℓ_1, ℓ_2) (m), (condition_1, condition_2)) of the wall's two sides for the
        capsule at ``s_m`` (default: where it is): hardware.sim.twist.side_lengths."""
        p = self.params
        return side_lengths(self.s if s_m is None else s_m, self.tube.length,
                            p.contact_length_m, p.twist_free_length_m,
                            p.segment_end_condition, p.twist_min_length_m)

    def drive(self, speed_m_s: float | None, roll_rate_rad_s: float = 0.0,
              hold_wall: bool = False) -> None:
        """Hold the capsule's axial speed (m/s) and roll rate (rad/s) from the next step on
        (a kinematic push, as a tissue test rig does; its lateral offset and yaw are held
        too), or release it with ``None``. The wall twists under the torque the slip passes
        to it unless ``hold_wall`` (then the roll slip is R·φ̇ exactly);
        ``truth().friction_axial_N`` is the wall's resistance (Coulomb + film + nose)."""
        self._hold_wall = bool(hold_wall) and speed_m_s is not None
        if speed_m_s is None:
            self._driven = None
            return
        v, w = float(speed_m_s), float(roll_rate_rad_s)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"drive speed and roll rate must be finite, got {v}, {w}")
        self._driven = (v, w)

    def _field_roll(self) -> float:
        """Roll angle (rad, from u1') of the actuator's in-plane field at the capsule now."""
        return field_roll(self._coef, self._theta)

    def _lag_now(self) -> float:
        """Lag (rad, wrapped) of the in-plane field direction ahead of the moment."""
        return _wrap_pi(self._field_roll() - self.phi)

    # ------------------------------------------------------------------------------
    # the actuator
    # ------------------------------------------------------------------------------
    def _theta_now(self) -> float:
        """θ_ax (rad) = radians(motor angle) + arm roll (the simulated arm never rolls; an
        emulated UR5 does, as its driver keeps the roll closest to the last pose)."""
        return math.radians(self.motor_model.angle_deg) + self.arm.roll

    def actuator_moment_vector(self) -> np.ndarray:
        """m_a (A·m²) from the arm's actual axis and the motor angle (eq. 2)."""
        st = self.arm.state()
        taz, tay = actuation.direction_angles(st.axis, "arm axis")
        th = math.radians(self.motor_model.angle_deg) + st.roll
        return self.actuator_moment * actuation.actuator_moment_dir(th, taz, tay)

    def magnet_position(self) -> np.ndarray:
        """(3,) m: where the magnet's centre truly is — the arm's pose, plus the mounting
        error in the magnet frame (WorldParams.actuator_mount_error_*_m; 0 by default)."""
        if not self._mount_error.any():
            return self.arm.position
        return self.arm.position + actuation.magnet_frame(
            self.arm.axis, self.arm.roll) @ self._mount_error

    def _actuator_moment_fast(self) -> np.ndarray:
        e_c, e_s = actuator_basis(self.arm.axis, self.actuator_moment)
        th = self._theta_now()
        c, s = math.cos(th), math.sin(th)
        return np.array([c * e_c[0] + s * e_s[0], c * e_c[1] + s * e_s[1], c * e_c[2] + s * e_s[2]])

    def _capsule_frame(self):
        """((p, c, u1', u2', r0), (n_l, n_v, γ, κ_l), t): the capsule's frame now — centre
        with the lateral offset, axis with the yaw — and the tube's lateral frame (kept for
        the state it was computed at: the sensors' frame after a step and the next step's
        field ask for the same one)."""
        key = (self.s, self.y, self.chi)
        cache = self._frame_cache
        if cache is not None and cache[0] == key:
            return cache[1]
        out = self._capsule_frame_now()
        self._frame_cache = (key, out)
        return out

    def _capsule_frame_now(self):
        p_c, t, u1, u2, r0 = self.tube.frame_fast(self.s)
        nl, gamma, kappa = self.tube.lateral_fast(self.s)
        nv = (nl[1] * t[2] - nl[2] * t[1], nl[2] * t[0] - nl[0] * t[2], nl[0] * t[1] - nl[1] * t[0])
        y = self.y
        pos = (p_c[0] + y * nl[0], p_c[1] + y * nl[1], p_c[2] + y * nl[2])
        c, v1, v2 = _yawed(t, u1, u2, nl, self.chi)
        return (pos, c, v1, v2, r0), (nl, nv, gamma, kappa), t

    def _update_field(self) -> None:
        """Bilinear field/force coefficients at the capsule for the arm's current pose."""
        frame, lateral, t = self._capsule_frame()
        self._coef = field_coefficients(frame, lateral, t, self.magnet_position(),
                                        actuator_basis(self.arm.axis, self.actuator_moment),
                                        self._m * self._g)

    # ------------------------------------------------------------------------------
    # stepping
    # ------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance the world by ``dt`` seconds (arm, motor, capsule, tissue)."""
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a finite number > 0 s, got {dt}")
        p = self.params
        n_chunks = max(1, int(math.ceil(dt / p.field_update_s - 1e-9)))
        h_chunk = dt / n_chunks
        for _ in range(n_chunks):
            t1 = self.t + h_chunk
            self.arm.advance(h_chunk)
            self.motor_model.advance_to(t1)
            self.t = t1
            th0, th1 = self._theta, self._theta_now()
            self._theta = th1
            self._update_field()
            self._integrate(h_chunk, th0, th1)
        if self._wall_max_ahead_s is not None:
            self._wall_anchor = (self.t, time.monotonic())
        for listener in self._step_listeners:
            listener(self.t)

    def run_on_wall_clock(self, max_ahead_s: float) -> None:
        """The world is stepped on the wall clock (core.runner.RealtimeRunner's
        ``world_clock = "wall"``: each step as long as the time since the last): from now
        on :meth:`device_time` runs on between steps, as a real motor turns between the
        loop's reads. ``max_ahead_s`` (s, > 0): at most this far past the last step (a
        stalled world does not run away; below the next step's length, so the devices'
        clock never passes the world's)."""
        if not (max_ahead_s > 0 and math.isfinite(max_ahead_s)):
            raise ValueError(f"max_ahead_s must be a finite number > 0 s, got {max_ahead_s}")
        self._wall_max_ahead_s = float(max_ahead_s)

    def device_time(self) -> float:
        """The world time (s) a simulated device answering now describes: the world's
        ``t`` in simulated time; on the wall clock (:meth:`run_on_wall_clock`) ``t`` plus
        the wall time since the last step ended (at most ``max_ahead_s``), because the
        board sampled that step at its end and a real drive reports its shaft where it is
        when asked: a drive that answered with the last step's angle, stamped by the host
        when it asked, put the actuator up to a period late in the states a frame is
        paired with (core.controller.actuator_history; ``rrma-bench emulated --parts
        alignment``)."""
        anchor = self._wall_anchor
        if anchor is None or self._wall_max_ahead_s is None:
            return self.t
        t, wall = anchor
        ahead = min(max(time.monotonic() - wall, 0.0), self._wall_max_ahead_s)
        return max(self.t, t + ahead)

    def add_step_listener(self, listener, first: bool = False) -> None:
        """Call ``listener(t)`` after every :meth:`step` (a simulated board sampling the
        world as its time advances: hardware.sim.board.StepSampler), in the order added;
        ``first``: before those added so far (a benchmark's truth, to be taken before the
        board's sample of the same step is stamped)."""
        if first:
            self._step_listeners.insert(0, listener)
        else:
            self._step_listeners.append(listener)

    def _integrate(self, h_chunk: float, th0: float, th1: float) -> None:
        """Advance capsule and tissue over one chunk of ``h_chunk`` s while θ_ax goes from
        ``th0`` to ``th1`` (rad): equal sub-steps of ≤ ``substep_s``, then the loads."""
        n = max(1, int(math.ceil(h_chunk / self.params.substep_s - 1e-9)))
        h = h_chunk / n
        self._substeps(h, n, th0, (th1 - th0) / n, self.t - h_chunk)
        o = self._out
        tau_m, fa, fv, fl, bt, _, _ = magnetic_load(
            self._coef, self.capsule_moment, math.cos(th1), math.sin(th1),
            math.cos(self.phi), math.sin(self.phi),
        )
        k = self.contact.chunk(self._coef.frame[4], self._coef.lateral)
        o.fmag, o.tau_m = (fa, fv, fl), tau_m
        o.tau_yaw = -self.capsule_moment * bt * (math.sin(self.phi) * k.cg
                                                 - math.cos(self.phi) * k.sg)

    def _substeps(self, h: float, n: int, th0: float, dth: float, t0: float) -> None:
        """``n`` semi-implicit sub-steps of ``h`` s, θ_ax = th0 + dth·(j + 1) (rad) in
        sub-step j; the chunk began at ``t0`` s. Updates the capsule and the wall's twist,
        the end stop, pole slips, the peak twist and ``self._out``'s loads and lag.

        The wall at the capsule turns under the torque R·f_roll the slip passes to it
        against its torque T_w (relaxed response of the elastic twist + the SLS part, the
        tangent implicit), its damping c0 and — for a segment on a bench — the bench's
        Coulomb torque T_g: the slip is solved with the wall held first; only if the torque
        it would need exceeds T_g is it solved again with the wall free to turn. The same
        bench holds the section under the capsule sideways with μ_b·(N_bottom + W_d + W_b)
        (:meth:`bench_hold`): where the lateral load the capsule puts on the wall (trough,
        side wall, friction) less the segment's bending passes it, the section slides by
        exactly as much as brings that load back to the friction (the trough's, side
        wall's and bending's stiffness; a massless tube)."""
        c, k = self._coef, self.contact.chunk(self._coef.frame[4], self._coef.lateral)
        gt, gv, _ = c.g
        mc, m, inertia, R, iy, ell = (self.capsule_moment, self._m, self._I, self._R,
                                      self._Iy, self._ell)
        if self._driven is not None:  # kinematic push: v and φ̇ held, the rest free
            self.v, self.phidot = self._driven
            m = inertia = iy = _HELD
        p = self.params
        wall_model = self._twall
        ells, conds = self.twist_sides()
        held_sides = conds != ("free", "free")
        ratio, decay = wall_model.ratio, math.exp(-h / wall_model.tau)
        c0, t_fix, bench, lever_b = (p.wall_roll_damping_N_m_s, p.fixation_slip_torque_N_m,
                                     self._bench, self._bench_lever)
        rigid = self._hold_wall  # the wall held by a test rig does not turn
        mu, n_fix = self.contact.wall_at(self.s)
        smin, smax, half = self._s_min, self._s_max, 0.5 * p.capsule_length_m
        lc2, lever, wd, kt, cg, sg = ell * ell, self._lever, k.wd, k.kt, k.cg, k.sg
        s, v, phi, phidot = self.s, self.v, self.phi, self.phidot
        y, ydot, chi, chidot = self.y, self.ydot, self.chi, self.chidot
        psi, psidot, psi_s, q_t, q_n = self.psi, self.psidot, self.psi_s, self.q_t, self.q_n
        slip, froll = self._slip_prev, self._froll_prev
        lag_prev, side, ce = self._out.lag, (0.0, 0.0, 0.0, 0.0), 0.0
        slip_law, film = self.contact.slip_law, self.contact.film_force_N
        ratio_max = self.max_wall_torque_ratio
        a_roll = R * R * h / inertia  # the roll slip's compliance with the wall held
        _, t_inf, dt_inf, n_inf, eps = wall_model.response(psi - psi_s, ells, conds)
        tb = 0.0
        slide = bench and not rigid and self._driven is None
        mu_b = p.bench_friction
        yb, fbench, slides = self.bench_offset, 0.0, 0
        k_b, w_b = self.bench_hold(s) if slide else (0.0, 0.0)
        for j in range(n):
            th = th0 + dth * (j + 1)
            cp, sp = math.cos(phi), math.sin(phi)
            tau_m, fa, fv, fl, bt, b1, b2 = magnetic_load(c, mc, math.cos(th), math.sin(th),
                                                          cp, sp)
            # loads: drape on top, weight minus lift at the bottom, pitch couple, twist
            lift = fv + gv
            nb = wd - lift if wd > lift else 0.0
            nt = wd if wd > lift else (lift if lift > 0.0 else 0.0)
            t_w = t_inf + q_t  # the wall's torque (elastic twist: relaxed + SLS)
            n_tw = n_inf + q_n
            if n_tw < 0.0:
                n_tw = 0.0
            dy = y - yb  # from the trough's bottom (the tube's own centreline)
            if abs(dy) + half * abs(chi) > k.room:  # an end against the taut side wall
                side = side_wall(k, dy, chi, half)
            elif side[0]:
                side = (0.0, 0.0, 0.0, 0.0)
            ntot = nb + nt + lever * abs(mc * bt * (cp * cg + sp * sg)) + n_tw + n_fix + side[0]
            # free slips (no friction) with inertia and the implicit springs
            x = abs(v) * k.tau_e
            ce = k.dfe * k.tau_e / (1.0 + x * x)  # stricture-opening drag, secant-linear
            den = 1.0 + h * ce / m
            vs, a1 = (v + h * (fa + gt) / m) / den, (h / m) / den
            kty = nb * kt + side[3]
            den = 1.0 + h * h * kty / m
            f_roll_y = (nb - nt) / ntot * froll if ntot > 0 else 0.0
            fy = fl + side[1] - nb * kt * dy + f_roll_y
            ys, a3 = (ydot + h * fy / m) / den, (h / m) / den
            den = 1.0 + h * h * (nb * kt * lc2 + side[3] * half * half) / iy
            tyaw = side[2] - mc * bt * (sp * cg - cp * sg) - nb * kt * lc2 * chi
            cs, a4 = ell * (chidot + h * tyaw / iy) / den, lc2 * (h / iy) / den
            u_cap = R * (phidot + h * tau_m / inertia)  # the capsule's free roll slip speed
            fmax = mu * ntot
            psidot, tb = 0.0, 0.0
            if rigid:
                forces = slip_law(vs, u_cap, ys, cs, a1, a_roll, a3, a4, fmax, slip)
            else:
                c0p = c0 + ratio * dt_inf * h  # the wall's damping, its spring implicit
                tg = lever_b * (nb + wd) if bench else 0.0
                forces = None
                if tg > 0.0:  # the bench holds the wall unless the torque needed passes T_g
                    held = slip_law(vs, u_cap, ys, cs, a1, a_roll, a3, a4, fmax, slip)
                    excess = R * held[1] - t_w
                    if abs(excess) <= tg:
                        forces, tb = held, excess
                    else:
                        tb = tg if excess > 0.0 else -tg
                if forces is None:
                    forces = slip_law(vs, u_cap + R * (t_w + tb) / c0p, ys, cs, a1,
                                      a_roll + R * R / c0p, a3, a4, fmax, slip)
                    psidot = (R * forces[1] - t_w - tb) / c0p
                    if tg > 0.0 and psidot * tb < 0.0:  # would turn against the bench: held
                        forces, tb, psidot = held, R * held[1] - t_w, 0.0
            slip_in = slip  # the film's coefficient is the previous slip's (slip_law)
            fr1, fr2, fr3, fr4, froll, slip = forces
            if t_w != 0.0 and not rigid:
                # contract 18: what can hold the wall's torque now — the most the capsule can
                # pass on (sliding: R·(μN + F_film); sticking: its magnetic torque capacity),
                # the bench's torque and the wall's own damping while it turns (c0'·|ψ̇|:
                # c0'·ψ̇ = R·f_roll − T_w − T_bench in this step): > 1 only if the slip
                # passed on more torque than its contact can
                hold = (mc * math.sqrt(b1 * b1 + b2 * b2) if slip < 1e-6
                        else R * (fmax + film(slip, slip_in))) + abs(tb) + c0p * abs(psidot)
                if hold > 0.0 and abs(t_w) > ratio_max * hold:
                    ratio_max = abs(t_w) / hold
            v, ydot, chidot = vs - a1 * fr1, ys - a3 * fr3, (cs - a4 * fr4) / ell
            phidot = phidot + h / inertia * (tau_m - R * fr2)  # R·f_roll: torque on the wall
            if psidot != 0.0:
                psi += h * psidot
                _, t_new, dt_new, n_new, eps = wall_model.response(psi - psi_s, ells, conds)
                q_t = q_t * decay + (ratio - 1.0) * (t_new - t_inf)
                q_n = q_n * decay + (ratio - 1.0) * (n_new - n_inf)
                t_inf, dt_inf, n_inf = t_new, dt_new, n_new
                t_now = t_inf + q_t
                if held_sides and abs(t_now) > t_fix and dt_inf > 0.0:
                    # the fixations slip: the elastic twist relieved to the threshold torque
                    d = (abs(t_now) - t_fix) / (ratio * dt_inf)
                    psi_s += d if t_now > 0.0 else -d
                    _, t_new, dt_new, n_new, eps = wall_model.response(psi - psi_s, ells,
                                                                       conds)
                    q_t += (ratio - 1.0) * (t_new - t_inf)
                    q_n += (ratio - 1.0) * (n_new - n_inf)
                    t_inf, dt_inf, n_inf = t_new, dt_new, n_new
                if eps > wall_model.failure_strain:
                    self.torn = True
            else:
                q_t *= decay
                q_n *= decay
            s += h * v
            y += h * ydot
            if slide:
                # the lateral load on the tube's section: the reaction to the trough, the side
                # wall and the friction (the roll's sideways part and the lateral slip's),
                # less the segment's bending; the bench holds it up to μ_b·(N_b + W_d + W_b),
                # past that the section slides by as much as brings it back to that (the
                # trough's, side wall's and bending's stiffness: a massless tube; its slide
                # is not fed back into the lateral slip, which stays relative to the bench)
                f_t = nb * kt * (y - yb) - side[1] - f_roll_y + fr3 - k_b * yb
                f_hold = mu_b * (nb + wd + w_b)
                if abs(f_t) > f_hold:
                    stiff = nb * kt + side[3] + k_b
                    if stiff > 0.0:
                        d = (abs(f_t) - f_hold) / stiff
                        d = d if f_t > 0.0 else -d
                    else:  # lifted off the trough, free ends: dragged along with the capsule
                        d = h * ydot
                    yb += d
                    slides += 1
                    f_t = f_t - stiff * d if stiff > 0.0 else (f_hold if f_t > 0 else -f_hold)
                fbench = -f_t
            chi += h * (chidot - k.kappa * v)  # the tangent turns under a moving capsule
            phi += h * phidot
            if s <= smin:
                s, v = smin, max(v, 0.0)
            elif s >= smax:
                s, v = smax, min(v, 0.0)
                self.finished = True
            if b1 * b1 + b2 * b2 > 1e-18:  # pole slip: the lag wraps past ±180°
                lag = (math.atan2(b2, b1) - phi + math.pi) % (2.0 * math.pi) - math.pi
                if abs(lag - lag_prev) > math.pi:
                    self._last_slip_t = t0 + h * (j + 1)
                    self.pole_slips += 1
                lag_prev = lag
        self.peak_twist = max(self.peak_twist, abs(psi))
        self.s, self.v, self.phi, self.phidot = s, v, phi, phidot
        self.y, self.ydot, self.chi, self.chidot = y, ydot, chi, chidot
        self.psi, self.psidot, self.psi_s, self.q_t, self.q_n = psi, psidot, psi_s, q_t, q_n
        self.fibre_strain, self.wall_torque, self.bench_torque = eps, t_inf + q_t, tb
        self.max_wall_torque_ratio = ratio_max
        if slide:
            self.bench_offset, self.bench_lateral = yb, fbench
            self.bench_slides += slides
        self.max_fibre_strain = max(self.max_fibre_strain, eps)
        self.peak_constriction = max(self.peak_constriction, n_tw)
        self._slip_prev, self._froll_prev = slip, froll
        self.contact.report(self._out, (nb, nt, ntot, side[0], n_tw), forces, lag_prev, ce * v)

    # ------------------------------------------------------------------------------
    # lifecycle
    # ------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the arm and the motor, close the array. Safe to call more than once."""
        self.arm.close()
        self.motor_model.stop()
        if self.array is not None:
            self.array.close()

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------
    # outputs
    # ------------------------------------------------------------------------------
    @property
    def synchronous(self) -> bool:
        """No pole slip (the moment's lag behind the field wrapping past ±180°: a pole
        passed) in the last ``sync_window_s``."""
        return (self.t - self._last_slip_t) > self.params.sync_window_s

    def capsule_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,) m, axis (3,) unit, moment direction (3,) unit), world frame: the
        centre off the centreline by the lateral offset, the axis turned by the yaw (fresh
        arrays; computed once per state)."""
        key = (self.s, self.y, self.chi, self.phi)
        if self._pose_cache is None or self._pose_cache[0] != key:
            (pos, c, v1, v2, _), _, _ = self._capsule_frame()
            cp, sp = math.cos(self.phi), math.sin(self.phi)
            mdir = (cp * v1[0] + sp * v2[0], cp * v1[1] + sp * v2[1], cp * v1[2] + sp * v2[2])
            self._pose_cache = (key, pos, c, mdir)
        _, pos, c, mdir = self._pose_cache
        return np.array(pos), np.array(c), np.array(mdir)

    def sources(self) -> FieldSources:
        """What the simulated sensors see now (world frame, SI)."""
        pos, axis, mdir = self.capsule_pose()
        return FieldSources(
            t=self.t,
            capsule_position=pos,
            capsule_axis=axis,
            capsule_moment=self.capsule_moment * mdir,
            actuator_position=self.magnet_position().copy(),
            actuator_moment=self._actuator_moment_fast(),
            capsule_present=self.capsule_present,
        )

    def truth(self) -> SimTruth:
        """Ground truth now (:class:`core.types.SimTruth`, SI), computed once per state (the
        system and the benchmarks both ask every tick); immutable, so callers share it."""
        key = (self.t, self.s, self.phi, self.psi, self.y)
        if self._truth_cache is None or self._truth_cache[0] != key:
            self._truth_cache = (key, self._truth_now())
        return self._truth_cache[1]

    def _truth_now(self) -> SimTruth:
        pos, axis, mdir = self.capsule_pose()
        o = self._out
        fa, fv, fl = o.fmag
        _, t, _, _, r0 = self.tube.frame_fast(self.s)
        nl, _, _ = self.tube.lateral_fast(self.s)
        nv = (nl[1] * t[2] - nl[2] * t[1], nl[2] * t[0] - nl[0] * t[2], nl[0] * t[1] - nl[1] * t[0])
        fvec = np.array([fa * t[i] + fv * nv[i] + fl * nl[i] for i in range(3)])
        span = self._s_max - self._s_min
        return SimTruth(
            t_s=self.t, capsule_position_m=pos, capsule_axis_dir=axis, capsule_moment_dir=mdir,
            s_m=self.s, progress_fraction=(self.s - self._s_min) / span, speed_m_s=self.v,
            lateral_offset_m=self.y, lateral_speed_m_s=self.ydot,
            yaw_rad=self.chi, yaw_rate_rad_s=self.chidot,
            roll_rad=self.phi, roll_rate_rad_s=self.phidot,
            twist_rad=self.psi, twist_rate_rad_s=self.psidot, peak_twist_rad=self.peak_twist,
            twist_limit_exceeded=abs(self.psi) > math.radians(self.params.twist_limit_deg),
            normal_force_N=o.normal, normal_bottom_N=o.bottom, normal_top_N=o.top,
            normal_side_N=o.side, twist_constriction_N=o.constriction,
            friction_N=o.friction, friction_axial_N=o.friction_axial,
            film_axial_N=o.film_axial, nose_force_N=o.nose,
            friction_torque_N_m=o.friction_torque, slip_m_s=o.slip, env_resistance_N=o.env,
            magnetic_force_N=fvec, magnetic_force_axial_N=fa,
            magnetic_torque_axial_N_m=o.tau_m, magnetic_torque_yaw_N_m=o.tau_yaw,
            pole_slip_count=self.pole_slips, lag_rad=o.lag, lumen_radius_m=r0,
            synchronous=self.synchronous, finished=self.finished, torn=self.torn,
            wall_fibre_strain=self.fibre_strain, wall_torque_N_m=self.wall_torque,
            twist_slip_rad=self.psi_s, bench_torque_N_m=self.bench_torque,
            bench_offset_m=self.bench_offset, bench_lateral_N=self.bench_lateral,
        )


class OpenLoop:
    """Contract 7's open loop: the actuator kept at the operating point over the true capsule.

    Each :meth:`tick` (``dt`` s, 10 ms by default): actuator pose from
    :func:`core.actuation.actuator_pose` for the true capsule position and axis (the
    tube tangent, forward) at the params' (d, α, β); ``arm.servo``; the mode's
    :class:`core.schedules.AngleSchedule` drives the motor model (``set_position``
    each tick); ``world.step(dt)``; one sensor frame if the world has an array.
    """

    def __init__(
        self,
        world: SimWorld,
        schedule_params=None,
        dt: float = 0.01,
        retarget_m: float = 5e-4,
        retarget_rad: float = 5e-3,
    ):

        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.world = world
        self.dt = float(dt)
        self.schedule = AngleSchedule(
            schedule_params or ScheduleParams(), theta0=math.radians(world.motor_model.angle_deg)
        )
        # the pose is recomputed when the capsule has moved retarget_m (m) or turned
        # retarget_rad (rad) since the last target: 0.5 mm and 0.3° at d = 15 cm point the
        # field 0.2° off, far below the localization's error the closed loop lives with
        self.retarget_m = float(retarget_m)
        self.retarget_rad = float(retarget_rad)
        self._last = None
        self.frames = 0

    def _servo_within_limits(self, p_target: np.ndarray, axis: np.ndarray) -> bool:
        """Servo towards the pose, at most the arm's speed and turn rate from where it is
        (a fast capsule in a tight bend would otherwise ask for more than a UR5 can do);
        True once the full target was sent."""

        arm = self.world.arm
        lim = arm.limits
        step = p_target - arm.position
        n = math.sqrt(float(step @ step))
        max_step = lim.max_speed * self.dt * 0.999
        full = n <= max_step
        if not full:
            p_target = arm.position + step * (max_step / n)
        limited = rotate_towards(arm.axis, axis, lim.max_angular_speed * self.dt * 0.999)
        # rotate_towards returns the target itself when the whole turn fits in the step
        full = full and bool(np.array_equal(limited, axis))
        arm.servo(p_target, limited)
        return full

    def tick(self):
        """One control period; returns the sensor frame (or None without sensors)."""
        w, p = self.world, self.world.params
        pos, axis, _ = w.capsule_pose()
        last = self._last
        if (
            last is None
            or float(np.linalg.norm(pos - last[0])) > self.retarget_m
            or float(axis @ last[1]) < math.cos(self.retarget_rad)
        ):
            pose = actuation.actuator_pose(pos, axis, p.distance_m, p.alpha_rad, p.beta_rad)
            if self._servo_within_limits(pose.p_actuator, pose.axis):
                self._last = (pos, axis)
        theta = self.schedule.step(self.dt)
        w.motor_model.set_position(math.degrees(theta), w.motor_model.max_speed_dps)
        w.step(self.dt)
        if w.array is not None:
            self.frames += 1
            return w.array.read_frame()
        return None


class RealtimePacer:
    """Keep a world in step with the wall clock (for the console): ``tick(dt)`` steps the
    world by ``dt`` simulated seconds and then sleeps until the wall clock has caught up
    (``speed`` × real time; ``speed=math.inf`` never sleeps). ``lag_s`` says how far the
    simulation is behind the wall clock when it cannot keep up.
    """

    def __init__(self, world: SimWorld, speed: float = 1.0, clock=None, sleep=None):
        import time

        if not speed > 0:
            raise ValueError(f"speed must be > 0 (× real time), got {speed}")
        self.world = world
        self.speed = float(speed)
        self._clock = clock or time.monotonic
        self._sleep = sleep or time.sleep
        self._wall0 = self._clock()
        self._sim0 = world.t
        self.lag_s = 0.0

    def tick(self, dt: float) -> None:
        self.world.step(dt)
        if math.isinf(self.speed):
            return
        due = self._wall0 + (self.world.t - self._sim0) / self.speed
        now = self._clock()
        if due > now:
            self._sleep(due - now)
            self.lag_s = 0.0
        else:
            self.lag_s = now - due
