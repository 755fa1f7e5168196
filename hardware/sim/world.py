"""The simulated world: a magnetic capsule in a lumen, the arm, the motor, the sensors.

Ground truth for the simulated devices (DESIGN.md: ``hardware/sim`` owns it).
Equations and parameter choices are written down in ``docs/simulation.md``;
every parameter lives in :class:`hardware.sim.params.WorldParams`.

State of the capsule (its axis is kept on the local tube tangent; 35 mm in a
lumen narrower than 16 mm leaves no room to tilt):

* ``s`` (m) arc length of the capsule centre along the tube, ``v`` (m/s) axial speed,
* ``phi`` (rad) roll of the ring's moment about the axis, measured from the
  tube's parallel-transported normal ``u1`` towards ``u2 = t × u1``; ``phidot`` (rad/s),
* ``psi`` (rad) twist of the tissue at the capsule about the same axis, with the
  Burgers body's internal states ``psi_k`` (delayed elastic) and ``psi_f`` (creep).

One :meth:`SimWorld.step` advances in chunks of ≤ ``field_update_s`` (the actuator's
field and gradient at the capsule are evaluated once per chunk in a bilinear form
in (cos θ_ax, sin θ_ax) × (cos φ, sin φ), exact for the dipole model since field
and force are linear in each moment), each split into sub-steps of ≤ ``substep_s``
solved semi-implicitly: inertia, viscous drags, the wall's spring and the isotropic
Coulomb friction are implicit (an exact projection onto the friction disc), so
the step is stable at any size and stick/slip emerges without regularization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from core import actuation
from hardware.sim.arm import SimArm
from hardware.sim.motor_model import MotorModel
from hardware.sim.params import WorldParams
from hardware.sim.sources import FieldSources
from hardware.sim.tissue import TwistCoefficients, twist_step
from hardware.sim.tubes import Tube, _smooth_noise, load_tube, make_tube

_K = 1e-7  # μ0/4π (T·m/A)

Vec3 = tuple[float, float, float]


class FieldCoefficients(NamedTuple):
    """The actuator's field and force at the capsule for one chunk, bilinear in
    (cos θ_ax, sin θ_ax) × (cos φ, sin φ), components in the tube frame (t, u1, u2).

    ``Bt``, ``B1``, ``B2`` (T per unit of (cos θ_ax, sin θ_ax)); ``Ft``, ``F1``, ``F2``
    (N per A·m² of the capsule, flattened (cc, cs, sc, ss)); ``g`` the weight (N) along
    (t, u1, u2); ``frame`` the tube frame ``(p_c, t, u1, u2, r0)`` at the capsule.
    """

    Bt: list[float]
    B1: list[float]
    B2: list[float]
    Ft: list[float]
    F1: list[float]
    F2: list[float]
    g: Vec3
    frame: tuple


@dataclass(slots=True)
class ContactLoads:
    """Loads at the end of the last chunk (SI; the tube frame (t, u1, u2) for vectors)."""

    normal: float = 0.0  # N, wall normal load
    friction: float = 0.0  # N, |Coulomb friction|
    friction_axial: float = 0.0  # N, its axial part
    friction_torque: float = 0.0  # N·m, torque on the wall (friction + viscous drag)
    fmag: Vec3 = (0.0, 0.0, 0.0)  # N, magnetic force (t, u1, u2)
    env: float = 0.0  # N, environmental (lumen-opening) resistance
    lag: float = 0.0  # rad, in-plane field direction ahead of the moment (wrapped)
    tau_m: float = 0.0  # N·m, magnetic torque about the axis


def coulomb_disc_force(vs: float, us: float, a1: float, a2: float,
                       fmax: float) -> tuple[float, float]:
    """Isotropic Coulomb friction, implicit: (f1, f2) (N) on the two slip directions.

    ``vs``, ``us`` (m/s): the free slip (axial, roll) the step would reach without
    friction; ``a1``, ``a2`` (m/s per N): how much a friction force reduces each;
    ``fmax`` (N): the disc |f| ≤ μN. Sticks when the force that stops both slips lies in
    the disc; otherwise slips along u_i = u*_i λ/(λ + a_i fmax), λ ≥ 0 the root of the
    convex decreasing Σ(u*_i/(λ + a_i fmax))² = 1 (Newton from 0).
    """
    if fmax <= 0.0:
        return 0.0, 0.0
    q1, q2 = vs / (a1 * fmax), us / (a2 * fmax)
    if q1 * q1 + q2 * q2 <= 1.0:  # stick
        return vs / a1, us / a2
    b1f, b2f = a1 * fmax, a2 * fmax
    lam = 0.0
    for _ in range(30):
        d1, d2 = lam + b1f, lam + b2f
        e1, e2 = vs / d1, us / d2
        gval = e1 * e1 + e2 * e2 - 1.0
        if gval < 1e-12:
            break
        lam += gval / (2.0 * (e1 * e1 / d1 + e2 * e2 / d2))
    return fmax * vs / (lam + b1f), fmax * us / (lam + b2f)


def magnetic_load(
    c: FieldCoefficients, m_capsule: float, ct: float, st: float, cp: float, sp: float
) -> tuple[float, float, float, float, float, float, float]:
    """(τ_m (N·m), f_t, f_1, f_2 (N), b_t, b_1, b_2 (T)) for cos/sin θ_ax = ct, st and
    cos/sin φ = cp, sp: the bilinear forms of ``c`` evaluated (``m_capsule`` in A·m²)."""
    Bt, B1, B2, Ft, F1, F2, _, _ = c
    b1 = ct * B1[0] + st * B1[1]
    b2 = ct * B2[0] + st * B2[1]
    bt = ct * Bt[0] + st * Bt[1]
    w_cc, w_cs, w_sc, w_ss = ct * cp, ct * sp, st * cp, st * sp
    return (
        m_capsule * (cp * b2 - sp * b1),
        m_capsule * (w_cc * Ft[0] + w_cs * Ft[1] + w_sc * Ft[2] + w_ss * Ft[3]),
        m_capsule * (w_cc * F1[0] + w_cs * F1[1] + w_sc * F1[2] + w_ss * F1[3]),
        m_capsule * (w_cc * F2[0] + w_cs * F2[1] + w_sc * F2[2] + w_ss * F2[3]),
        bt, b1, b2,
    )


def _wrap_pi(angle: float) -> float:
    """An angle (rad) wrapped to [−π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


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
        self.actuator_moment = float(p.actuator_moment_Am2)
        self.capsule_moment = float(p.capsule_moment_Am2)
        half = 0.5 * p.capsule_length_m
        if self.tube.length <= 2 * half:
            raise ValueError(
                f"tube {self.tube.name!r} is {self.tube.length:.4f} m long; it must be longer "
                f"than the capsule ({p.capsule_length_m} m)"
            )
        self._s_min, self._s_max = half, self.tube.length - half
        # constants of the integrator (plain floats)
        self._m = p.capsule_mass_kg
        self._I = p.roll_inertia_kg_m2
        self._R = p.capsule_radius_m
        self._cr = p.roll_viscous_N_m_s
        tw = TwistCoefficients.from_params(p)
        self._twist = (tw.k1, tw.k2, tw.c0, tw.c2, tw.c3)
        self._g = p.gravity_m_s2
        self._lever = 2.0 / p.contact_length_m
        self._env_r0, self._env = math.nan, (0.0, 0.0)  # see _env_loss
        # the wall's friction coefficient along the tube (seeded smooth heterogeneity)
        rng = np.random.default_rng([0x5EED, self.seed])
        s_grid, _, r_grid = self.tube.samples
        noise = _smooth_noise(rng, s_grid, p.mu_variation_wavelength_m)
        self._mu_grid = (p.mu * np.maximum(0.2, 1.0 + p.mu_variation * noise)).tolist()
        self._ndist_grid = [p.distension_load_N(r) for r in r_grid.tolist()]
        self._ds = self.tube.length / (len(s_grid) - 1)
        # devices
        self.motor_model = MotorModel(clock=lambda: self.t)
        self.motor_model.set_angle_origin(180.0)
        s0 = self._s_min
        pose = self.operating_pose(s0)
        self.arm = SimArm(
            pose.p_actuator, pose.axis, params=p, step=self.step, clock=lambda: self.t
        )
        # capsule state
        self.s, self.v = s0, 0.0
        self.phi, self.phidot = 0.0, 0.0
        self.psi, self.psidot, self.psi_k, self.psi_f = 0.0, 0.0, 0.0, 0.0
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
        """Put the capsule at rest at arc length s (m), tissue untwisted.

        ``roll_rad`` is φ (rad, from the tube frame's u1); ``None`` aligns the moment with
        the actuator's field at the capsule (the magnetic rest position).
        """
        if not math.isfinite(s_m) or not (self._s_min <= s_m <= self._s_max):
            raise ValueError(
                f"s_m must be in [{self._s_min:.4f}, {self._s_max:.4f}] m (capsule inside "
                f"tube {self.tube.name!r}), got {s_m}"
            )
        self.s, self.v, self.phidot = float(s_m), 0.0, 0.0
        self.psi = self.psidot = self.psi_k = self.psi_f = 0.0
        self.finished = False
        self._last_slip_t = -math.inf
        self._update_field()
        self.phi = self._field_roll() if roll_rad is None else float(roll_rad)
        self._out.lag = self._lag_now()

    def _field_roll(self) -> float:
        """Roll angle (rad, from u1) of the actuator's in-plane field at the capsule now."""
        c, th = self._coef, self._theta
        b1 = math.cos(th) * c.B1[0] + math.sin(th) * c.B1[1]
        b2 = math.cos(th) * c.B2[0] + math.sin(th) * c.B2[1]
        return math.atan2(b2, b1)

    def _lag_now(self) -> float:
        """Lag (rad, wrapped) of the in-plane field direction ahead of the moment."""
        return _wrap_pi(self._field_roll() - self.phi)

    # ------------------------------------------------------------------------------
    # the actuator
    # ------------------------------------------------------------------------------
    def _theta_now(self) -> float:
        """θ_ax (rad) = radians(motor angle) + arm roll."""
        return math.radians(self.motor_model.angle_deg) + 0.0

    def actuator_moment_vector(self) -> np.ndarray:
        """m_a (A·m²) from the arm's actual axis and the motor angle (eq. 2)."""
        st = self.arm.state()
        taz, tay = actuation.direction_angles(st.axis, "arm axis")
        th = math.radians(self.motor_model.angle_deg) + st.roll
        return self.actuator_moment * actuation.actuator_moment_dir(th, taz, tay)

    def _actuator_basis(self):
        """(e_c, e_s) (A·m², tuples): m_a(θ_ax) = cos θ_ax·e_c + sin θ_ax·e_s for the arm axis.

        e_c = M·Rz(θaz)Ry(−θay)ẑ, e_s = −M·Rz(θaz)Ry(−θay)ŷ (eq. 2, with the angles of the
        axis as in :func:`core.actuation.direction_angles`, written out in floats).
        """
        ax = self.arm.axis
        ax0, ax1, ax2 = float(ax[0]), float(ax[1]), float(ax[2])
        cb = math.hypot(ax0, ax1)
        sb = ax2
        if cb > 1e-12:
            ca, sa = ax0 / cb, ax1 / cb
        else:
            ca, sa = 1.0, 0.0
        ma = self.actuator_moment
        return (-sb * ca * ma, -sb * sa * ma, cb * ma), (sa * ma, -ca * ma, 0.0)

    def _actuator_moment_fast(self) -> np.ndarray:
        e_c, e_s = self._actuator_basis()
        th = self._theta_now()
        c, s = math.cos(th), math.sin(th)
        return np.array([c * e_c[0] + s * e_s[0], c * e_c[1] + s * e_s[1], c * e_c[2] + s * e_s[2]])

    def _update_field(self) -> None:
        """Bilinear field/force coefficients at the capsule for the arm's current pose."""
        p_c, t, u1, u2, r0 = self.tube.frame_fast(self.s)
        pa = self.arm.position
        e_c, e_s = self._actuator_basis()
        r = (p_c[0] - float(pa[0]), p_c[1] - float(pa[1]), p_c[2] - float(pa[2]))
        r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        inv_r2 = 1.0 / r2
        inv_r3 = inv_r2 / math.sqrt(r2)
        kf = 3.0 * _K * inv_r3 * inv_r2

        def dot(a, b):
            return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

        basis = (t, u1, u2)
        rq = [dot(r, q) for q in basis]  # r·t, r·u1, r·u2
        bt, b1, b2 = [], [], []
        fq: list[list[float]] = [[], [], []]  # q index → [k][l] flattened as (c1, c2, s1, s2)
        for e in (e_c, e_s):
            a_k = dot(e, r)
            eq = [dot(e, q) for q in basis]
            bq = [_K * inv_r3 * (3.0 * a_k * rq[i] * inv_r2 - eq[i]) for i in range(3)]
            bt.append(bq[0])
            b1.append(bq[1])
            b2.append(bq[2])
            for lidx in (1, 2):  # capsule moment basis u1, u2 (unit; scaled by m_c later)
                c_l = rq[lidx]
                d_kl = eq[lidx]
                for qi in range(3):
                    delta = 1.0 if qi == lidx else 0.0
                    fq[qi].append(
                        kf * (a_k * delta + c_l * eq[qi] + d_kl * rq[qi]
                              - 5.0 * a_k * c_l * rq[qi] * inv_r2)
                    )
        mg = self._m * self._g
        self._coef = FieldCoefficients(
            bt, b1, b2, fq[0], fq[1], fq[2], (-mg * t[2], -mg * u1[2], -mg * u2[2]),
            (p_c, t, u1, u2, r0),
        )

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

    def _integrate(self, h_chunk: float, th0: float, th1: float) -> None:
        """Advance capsule and tissue over one chunk of ``h_chunk`` s while θ_ax goes from
        ``th0`` to ``th1`` (rad): equal sub-steps of ≤ ``substep_s``, then the loads."""
        n = max(1, int(math.ceil(h_chunk / self.params.substep_s - 1e-9)))
        h = h_chunk / n
        fr1, fr2, tq_wall, ce = self._substeps(h, n, th0, (th1 - th0) / n, self.t - h_chunk)
        # report the loads at the end state (θ1, the updated φ)
        o = self._out
        o.friction, o.friction_axial = math.hypot(fr1, fr2), fr1
        o.friction_torque, o.env = tq_wall, ce * self.v
        tau_m, fa, f1, f2, _, _, _ = magnetic_load(
            self._coef, self.capsule_moment, math.cos(th1), math.sin(th1),
            math.cos(self.phi), math.sin(self.phi),
        )
        o.fmag, o.tau_m = (fa, f1, f2), tau_m

    def _env_loss(self, r0: float) -> tuple[float, float]:
        """(ΔF (N), τ/ℓ (s/m)) of the lumen-opening resistance F_env = ΔF·x/(1 + x²),
        x = |v|·τ/ℓ, at natural radius r0 (m); (0, 0) where nothing is distended.
        Kept for the last r0 (most chunks see the same lumen radius)."""
        if r0 != self._env_r0:
            self._env_r0 = r0
            if r0 >= self._R:
                self._env = (0.0, 0.0)
            else:
                df, ell = self.params.env_loss(r0)
                self._env = (df, self.params.wall_relaxation_s / ell)
        return self._env

    def _substeps(
        self, h: float, n: int, th0: float, dth: float, t0: float
    ) -> tuple[float, float, float, float]:
        """``n`` semi-implicit sub-steps of ``h`` s, θ_ax = th0 + dth·(j + 1) (rad) in
        sub-step j; the chunk began at ``t0`` s. Updates the capsule and twist state, the
        end stop, pole slips and the peak twist; ``self._out`` gets the normal load and
        lag. Returns the last sub-step's (f1, f2) (N), wall torque (N·m) and ce (N·s/m)."""
        c = self._coef
        _, _, _, _, _, _, (gt, g1, g2), frame = c
        mc, m, inertia, R, cr = self.capsule_moment, self._m, self._I, self._R, self._cr
        k1, k2, c0, c2, c3 = self._twist
        c0p = c0 + k1 * h  # the twist's damping with its spring implicit, as in twist_step
        A = h / inertia + 1.0 / c0p
        den2 = 1.0 + cr * A
        a2 = R * R * A / den2
        dfe, tau_e = self._env_loss(frame[4])
        lever, ds, mu_grid, nd_grid = self._lever, self._ds, self._mu_grid, self._ndist_grid
        last, smin, smax = len(mu_grid) - 1, self._s_min, self._s_max
        s, v, phi, phidot = self.s, self.v, self.phi, self.phidot
        psi, psidot, psi_k, psi_f = self.psi, self.psidot, self.psi_k, self.psi_f
        lag_prev = self._out.lag
        normal = fr1 = fr2 = tq_wall = ce = 0.0
        for j in range(n):
            th = th0 + dth * (j + 1)
            tau_m, fa, f1, f2, bt, b1, b2 = magnetic_load(
                c, mc, math.cos(th), math.sin(th), math.cos(phi), math.sin(phi)
            )
            lat1, lat2 = f1 + g1, f2 + g2
            i = int(s / ds)
            i = last if i > last else i
            normal = nd_grid[i] + math.sqrt(lat1 * lat1 + lat2 * lat2) + lever * mc * abs(bt)
            # environmental resistance, secant-linearized: F_env = ce·v
            x = abs(v) * tau_e
            ce = dfe * tau_e / (1.0 + x * x)
            den1 = 1.0 + h * ce / m
            vs = (v + h * (fa + gt) / m) / den1
            a1 = (h / m) / den1
            us = R * (phidot + h * tau_m / inertia + k1 * (psi - psi_k - psi_f) / c0p) / den2
            fr1, fr2 = coulomb_disc_force(vs, us, a1, a2, mu_grid[i] * normal)
            v = vs - a1 * fr1
            w = (us - a2 * fr2) / R
            tq_wall = R * fr2 + cr * w  # torque the capsule applies to the wall
            phidot = phidot + h / inertia * (tau_m - tq_wall)
            psi, psidot, psi_k, psi_f = twist_step(psi, psi_k, psi_f, tq_wall, h, k1, k2, c0,
                                                   c2, c3)
            s += h * v
            phi += h * phidot
            if s <= smin:
                s = smin
                v = max(v, 0.0)
            elif s >= smax:
                s = smax
                v = min(v, 0.0)
                self.finished = True
            # pole slip: the lag of the moment behind the in-plane field wraps past ±180°
            if b1 * b1 + b2 * b2 > 1e-18:
                lag = (math.atan2(b2, b1) - phi + math.pi) % (2.0 * math.pi) - math.pi  # wrapped
                if abs(lag - lag_prev) > math.pi:
                    self._last_slip_t = t0 + h * (j + 1)
                    self.pole_slips += 1
                lag_prev = lag
            if abs(psi) > self.peak_twist:
                self.peak_twist = abs(psi)
        self.s, self.v, self.phi, self.phidot = s, v, phi, phidot
        self.psi, self.psidot, self.psi_k, self.psi_f = psi, psidot, psi_k, psi_f
        self._out.normal, self._out.lag = normal, lag_prev
        return fr1, fr2, tq_wall, ce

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
        """No pole slip (moment lagging the field by > 90°) in the last ``sync_window_s``."""
        return (self.t - self._last_slip_t) > self.params.sync_window_s

    def capsule_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,) m, axis (3,) unit, moment direction (3,) unit), world frame."""
        p_c, t, u1, u2, _ = self.tube.frame_fast(self.s)
        cp, sp = math.cos(self.phi), math.sin(self.phi)
        mdir = np.array([cp * u1[i] + sp * u2[i] for i in range(3)])
        return np.array(p_c), np.array(t), mdir

    def sources(self) -> FieldSources:
        """What the simulated sensors see now (world frame, SI)."""
        pos, axis, mdir = self.capsule_pose()
        return FieldSources(
            t=self.t,
            capsule_position=pos,
            capsule_axis=axis,
            capsule_moment=self.capsule_moment * mdir,
            actuator_position=self.arm.position.copy(),
            actuator_moment=self._actuator_moment_fast(),
            capsule_present=self.capsule_present,
        )

    def truth(self) -> dict:
        """Ground truth now (SI units; see the keys)."""
        pos, axis, mdir = self.capsule_pose()
        o = self._out
        fa, f1, f2 = o.fmag
        _, t, u1, u2, r0 = self.tube.frame_fast(self.s)
        fvec = np.array([fa * t[i] + f1 * u1[i] + f2 * u2[i] for i in range(3)])
        span = self._s_max - self._s_min
        return {
            "t": self.t,
            "capsule_position": pos,
            "capsule_axis": axis,
            "capsule_moment_dir": mdir,
            "s_m": self.s,
            "progress": (self.s - self._s_min) / span,
            "speed_m_s": self.v,
            "roll_rad": self.phi,
            "roll_rate_rad_s": self.phidot,
            "twist_rad": self.psi,
            "twist_rate_rad_s": self.psidot,
            "peak_twist_rad": self.peak_twist,
            "twist_limit_exceeded": abs(self.psi) > math.radians(self.params.twist_limit_deg),
            "normal_force_N": o.normal,
            "friction_N": o.friction,
            "friction_axial_N": o.friction_axial,
            "friction_torque_N_m": o.friction_torque,
            "env_resistance_N": o.env,
            "magnetic_force_N": fvec,
            "magnetic_force_axial_N": fa,
            "magnetic_torque_axial_N_m": o.tau_m,
            "pole_slips": self.pole_slips,
            "lag_rad": o.lag,
            "lumen_radius_m": r0,
            "synchronous": self.synchronous,
            "finished": self.finished,
        }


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
        retarget_m: float = 1e-4,
        retarget_rad: float = 1e-3,
    ):
        from core.schedules import AngleSchedule, ScheduleParams

        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.world = world
        self.dt = float(dt)
        self.schedule = AngleSchedule(
            schedule_params or ScheduleParams(), theta0=math.radians(world.motor_model.angle_deg)
        )
        # the pose is recomputed when the capsule has moved retarget_m (m) or turned
        # retarget_rad (rad) since the last target: far below the arm's tracking error
        self.retarget_m = float(retarget_m)
        self.retarget_rad = float(retarget_rad)
        self._last = None
        self.frames = 0

    def _servo_within_limits(self, p_target: np.ndarray, axis: np.ndarray) -> bool:
        """Servo towards the pose, at most the arm's speed and turn rate from where it is
        (a fast capsule in a tight bend would otherwise ask for more than a UR5 can do);
        True once the full target was sent."""
        from core.geometry import rotate_towards

        arm = self.world.arm
        lim = arm.limits
        step = p_target - arm.position
        n = float(np.linalg.norm(step))
        max_step = lim.max_speed * self.dt * 0.999
        full = n <= max_step
        if not full:
            p_target = arm.position + step * (max_step / n)
        limited = rotate_towards(arm.axis, axis, lim.max_angular_speed * self.dt * 0.999)
        full = full and bool(np.allclose(limited, axis, atol=1e-12))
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
