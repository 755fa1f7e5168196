"""Self-calibration of the array's gains in the session, from the actuator's known field.

The actuator sphere's field at every sensor is known from the arm's pose and the motor
angle (an exact dipole) and is 10–100× the capsule's at 8–15 cm, so each sensor's
gain matrix (per-axis gain and misalignment) is observable from the session's own
frames (SI units)::

    y_i = G_i (B_actuator,i + B_capsule,i(p, m)) (+ c_i) + noise

``y_i`` the reading with the background (or the bench calibration's offset) removed,
the constant ``c_i`` only without a background capture. Each row of [G_i | c_i] has a
Gaussian prior (``prior_gain_sigma`` around the identity: the sensors' 1 % spread).

**Why jointly with the capsule.** The capsule's moment follows the actuator's field, so
at each sensor its field is nearly a linear function of the actuator's: a gain matrix
can absorb a wrong capsule position, and a regression of the readings on the per-frame
fits locks the fits' errors in (measured: a 2.5 mm bias at 11 cm stays after any number
of such passes). What separates the two is that the capsule moves *smoothly* while the
fits' gain-induced errors follow the actuator's phase. So the gains are estimated
together with the capsule over a sliding window (``window_s``, every ``every``-th frame):
a straight-line trajectory p(t) = p₀ + v t, one moment magnitude μ (the capsule's is
constant; a free magnitude per frame would leave the gain scale ↔ distance trade-off
open), a moment direction per frame, and every G_i, by Gauss–Newton. The G_i enter
linearly and independently per sensor, so they are eliminated in closed form (a Schur
complement with k × k blocks; each frame's readings are a Kronecker product of the
identity and the field, so the reduced system over the 7 + 2T capsule unknowns is built
from T × T matrices per sensor, with batched BLAS products): one iteration costs
≈ 2–6 ms for T = 15 (7–14 ms with the path's deviations below: 5 unknowns a frame, not
2) and runs every ``solve_every`` frames, consecutive windows acting as further
iterations. Frames leaving the window join a per-sensor regression with their
field fixed at the estimate (its error, ``settled_std_m``, counted as noise). A batch
check (11 cm, RRMA, 1 µT, 1 % gains, 0.5° misalignment, 2 s) brings the uncalibrated
fits' 2.5 mm bias to 0.35–0.6 mm, the joint problem's own Cramér–Rao bound
(:func:`window_bound`); a window in which the actuator's field did not turn
(``min_sweep``: DMA) is not solved, and its frames are dropped.

**The path is not a line.** Under RRMA the capsule rolls sideways in its trough in step
with the actuator (±1.5 mm on colon155), and under CRMA it slips in steps: its field then
changes with the actuator's phase just as a gain error's would, and a strict line makes the
gains learn the motion (measured on the closed loop, ideal sensors, no noise: a 1.6 mm bias,
1 mm of it vertical). So each frame's position may leave the line by d_t under a Gaussian
prior (``path_sigma_m`` horizontally, ``path_sigma_z_m`` vertically: the floor holds the
capsule), d_t three more unknowns per frame in the reduced system. What stays unobservable
then: a gain pattern that mimics a displacement linear in the actuator's phase within one
window (per sensor ΔG_i = J_i D Tᵢ⁻¹, a few directions in all) is held by the gains' prior
and by the windows at other capsule positions (J_i, T_i change along the path), not by
the window.

A sweep through two non-parallel planes (the acquisition's calibration manoeuvre)
makes the whole 3 × 3 observable; with one plane (RRMA at a fixed pose) G is right in
that plane and no worse than the prior elsewhere. Under DMA nothing rotates: the gains
stay at their prior (physics, not a limitation of the estimator).

**The actuator as an unknown** (``estimate_actuator``): its moment scale s and its
centre's offset δ (in the axes of the basis the caller gives: the magnet's mounting frame,
or world) are estimated too. The settled frames are kept as second moments over their
regressor's basis z = M·(s, δ, 1) (:meth:`_marginalize`), so the regression can be
re-evaluated at a new model; after each adopted window one Gauss–Newton step of (s, δ) on
them, every G eliminated (:func:`actuator_system`: what makes each observable is said
there). Without it, a common error of the actuator's moment is a common gain scale: G
absorbs it and the capsule's moment its inverse (:class:`Localizer` fixes the session's
moment magnitude from this window's moments once converged, and drops the frame fit's
actuator-scale nuisance).

The posterior (mean and precision) persists per array: :meth:`save` / :meth:`load`
(``.npz``, checked against the sensor positions); a loaded one is the next session's
prior, its precision capped at ``reuse_floor`` (relative std) so gains that drifted
are relearnt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import ThreadpoolController

from core.localization.offload import InlineWorker, Offload
from core.magnetics import dipole_jacobians_at

#: *estimate*: the sensors' pre-calibration spread (gain 1 % per axis, misalignment 0.5°
#: ≈ 0.9 % off the diagonal), the prior's 1-σ on every element of G
PRIOR_GAIN_SIGMA = 0.01
#: the default of SelfCalibration(min_excitation=): per sensor, field directions with less
#: than this fraction of the actuator field's energy over a window are not learnt there
#: (:func:`excitation_pin`; 0: everything is learnt, the capsule's field teaching too).
#: *estimate*: 1 % of the energy (a single sweep plane leaves its normal with ≈ 0.1 %, a
#: sweep through two planes 60° apart ≥ 10 %); measured on RRMA colon155 seeds
#: 5151–5155 (issue 24): the sweep plane's late elevation error 0.2–4.4° → 0.2–1.1°
MIN_EXCITATION = 0.01
#: *estimate*: the actuator's moment scale prior 1-σ (relative): N42–N52 grade tolerance
#: ±1–2 % in remanence (the sphere's volume is exact to ≪ 1 %); range 0.005–0.05
ACTUATOR_SCALE_SIGMA = 0.02
#: *estimate*: the prior 1-σ (m) per axis of the actuator magnet's centre against where the
#: arm's pose and the mounting's transform put it (measured by hand to 1–2 mm); range 0.5–5 mm
ACTUATOR_OFFSET_SIGMA_M = 0.003
#: the actuator model's unknowns: moment scale s and centre offset δ (world axes), and the
#: number of basis columns of a regressor (those four and the capsule's field)
N_ACT = 4
_NB = N_ACT + 1
#: *estimate*: a saved actuator model reused is widened by this 1-σ (scale, δ m per axis):
#: the magnet may have been remounted (1 mm) or aged (0.2 % remanence)
ACTUATOR_REUSE_STD = (0.002, 1e-3, 1e-3, 1e-3)
#: a change of the actuator model that moves the capsule's estimate by ≈ 1 mm: 0.5 % of
#: its moment or 0.5 mm of its centre (measured on the magpylib sessions at 9–13 cm: 1.5 %
#: and 1.5 mm cost 3.7–4.7 mm). Each such change since the last is a new model epoch
#: (:attr:`SelfCalibration.model_epoch`): positions from before it are not comparable
MODEL_EPOCH_CHANGE = (0.005, 5e-4)
#: *estimate*: 1-σ (m, per horizontal axis of the bed) of the capsule's path off the
#: window's straight line (:class:`SelfCalibration` ``path_sigma_m``): under RRMA it rolls
#: sideways in its trough in step with the actuator (colon155's world: ±1.5 mm, 1.5 mm RMS
#: off a 1.5 s line), under CRMA it slips in steps; range 0.5–3 mm (0: the strict line)
PATH_SIGMA_M = 1.5e-3
#: *estimate*: the same vertically (``path_sigma_z_m``): the capsule lies on the tube's floor,
#: pressed by its weight and the magnet's pull; rolling 1.5 mm up the side of a trough of
#: ≈ 8–10 mm radius lifts it by y²/2R ≈ 0.1–0.15 mm, the wall's give under the load varies by
#: ≈ 0.1–0.3 mm; range 0.1–1 mm
PATH_SIGMA_Z_M = 4e-4
#: the file format's version (a load refuses another; version 2 has no actuator model)
_VERSION = 3


_BLAS: ThreadpoolController | None = None  # (made on first use: it scans the libraries)


def one_blas_thread():
    """A context in which BLAS / LAPACK run on one thread. The window's reduced system has
    7 + 5·T unknowns (82 for T = 15, 112 for 21): past ≈ 64 OpenBLAS factors it on its
    threads, and rounds otherwise than on one — the same session then gave other numbers
    in a process whose BLAS has one thread (a Dask worker) than in one with two (measured:
    the gains' sum differed in the 14th digit at the first solve, a closed-loop run's
    travel by 1 µm in 6 s). On one thread the solve is the same everywhere (≈ 0.02 ms to
    switch)."""
    global _BLAS
    if _BLAS is None:
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


def selfcal_path(config_path) -> Path:
    """Where the self-calibration of the array configured in ``config_path`` lives: next
    to the configuration, ``<config stem>.selfcal.npz``."""
    p = Path(config_path)
    return p.with_name(p.stem + ".selfcal.npz")


def dipole_fields(s: np.ndarray, p: np.ndarray, m: np.ndarray):
    """Dipole field and Jacobians for T frames at once: sensors ``s`` (n, 3) m, positions
    ``p`` (T, 3) m, moments ``m`` (T, 3) A·m². Returns B (T, n, 3) T, ∂B/∂p (T, n, 3, 3)
    T/m, ∂B/∂m (T, n, 3, 3) T/(A·m²) (:func:`core.magnetics.dipole_jacobians_at`)."""
    return dipole_jacobians_at(s[None, :, :] - p[:, None, :], m[:, None, :])


@dataclass
class _Window:
    """The stored frames (T of them), newest last: times (s), readings y (T, n, 3) T,
    the actuator field's linearization (T, n, 3, 5) (its field is basis[…, :4] · (s, δ) +
    basis[…, 4]: first order in δ about the model when the frame came), weights 1/σ²
    (T, n) (0: sensor unused), moment directions (T, 3) (unit; the
    magnitude is one for the window)."""

    t: np.ndarray
    y: np.ndarray
    basis: np.ndarray  # (T, n, 3, 5): the actuator field = basis[…, :4]·(s, δ) + basis[…, 4]
    w: np.ndarray
    m: np.ndarray
    d: np.ndarray  # (T, 3) m: each frame's position off the window's line (path_sigma_m)


def _empty_window(n: int) -> _Window:
    return _Window(np.zeros(0), np.zeros((0, n, 3)), np.zeros((0, n, 3, _NB)),
                   np.zeros((0, n)), np.zeros((0, 3)), np.zeros((0, 3)))


class SelfCalibration:
    """The session's gain matrices (+ offsets), estimated jointly with the capsule.

    sensor_positions : (n, 3) m
    prior_gain       : (n, 3, 3) prior mean of G (identity if None)
    prior_gain_sigma : 1-σ prior on each element of G (dimensionless)
    offset_sigma_T   : 1-σ prior on the constant c_i (T); 0: no constant (a background
                       capture removed it)
    prior_precision  : (n, k, k) prior precision of a row [G | c] (default from the σ's)
    window_s, every  : the sliding window (s) and its subsampling (frames)
    solve_every      : frames between Gauss–Newton iterations
    moment_prior     : (nominal |m|, 1-σ) A·m² of the capsule's moment magnitude, or None
    min_sweep        : the window is solved only when the actuator's field turned this
                       much (:meth:`_sweep`); under DMA it does not, and nothing is learnt
    settled_std_m    : the trajectory's error (m) when a frame leaves the window: its field
                       error (≈ 3σ/r of the capsule's field) is noise for the regression
    reuse_floor      : a loaded posterior's relative std is at least this (drift)
    max_window_chi2  : a window whose reduced χ² after its step is above this is not one
                       smooth straight path (a slip, a jump, a wrong fit): it is dropped
                       and G kept (*estimate*: 1.5; a consistent window gives 0.9–1.0,
                       an 8 mm slip in it 1.6) — unless the windows before it were as
                       poorly explained (within ``CHI2_PERSISTENT`` of the median of the
                       last ``CHI2_HISTORY`` solved): a slip is a transient, a model still
                       being learnt (an actuator centre 0.2 mm off leaves ≈ 2 µT: χ² 2–3)
                       persists, and rejecting it would stop the learning for good
    memory_s         : the settled frames fade with this time constant (s; inf: kept for
                       the session). *estimate*: 20 s — the estimates they were settled
                       with carry errors that a regression keeping them all locks in
                       (measured, colon155 seed 5155 closed loop: the windows' χ² crept
                       from 1.2 to 2.5 over 70 s without, stayed 1.2–1.7 with 10 s), the
                       gains drift and the arm turns; over RRMA on colon155 (seeds 0–19,
                       5151–5155, and 5151–5155 with the magnet 1.5 % and 2.3 mm off) 20 s
                       gave 2.68 / 2.66 / 2.53 mm/s against 2.66 / 2.65 / 2.45 without
    path_sigma_m, path_sigma_z_m : 1-σ (m) of each frame's position off the window's line,
                       horizontally and vertically (module doc); path_sigma_m 0 (the
                       default) or path_sigma_z_m 0: the strict line; the closed loop
                       uses ``PATH_SIGMA_M``
    max_path_dev_m, max_speed_m_s : nor is one whose per-frame fits stray from their
                       straight line by more than this RMS (m), or whose joint solution
                       moves faster than this (m/s) (*estimates*: 10 mm, above the
                       uncalibrated fits' wandering up to 14 cm; 10 mm/s, twice the
                       paper's creeping speed: faster, the capsule slips or is dragged)
    """

    def __init__(self, sensor_positions, prior_gain: np.ndarray | None = None,
                 prior_gain_sigma: float = PRIOR_GAIN_SIGMA, offset_sigma_T: float = 0.0,
                 prior_precision: np.ndarray | None = None, window_s: float = 1.5,
                 every: int = 10, solve_every: int = 50, reuse_floor: float = 1e-3,
                 moment_prior: tuple[float, float] | None = None,
                 min_sweep: float = 0.02, settled_std_m: float = 3e-4,
                 max_window_chi2: float = 1.5, max_path_dev_m: float = 10e-3,
                 max_speed_m_s: float = 10e-3, solver: Offload | None = None,
                 min_excitation: float | None = None, estimate_actuator: bool = False,
                 actuator_prior: tuple[np.ndarray, np.ndarray] | None = None,
                 memory_s: float = 20.0, path_sigma_m: float = 0.0,
                 path_sigma_z_m: float = PATH_SIGMA_Z_M):
        s = np.asarray(sensor_positions, dtype=float)
        if s.ndim != 2 or s.shape[1] != 3 or len(s) < 1:
            raise ValueError(f"sensor_positions must have shape (n, 3), got {s.shape}")
        if not (prior_gain_sigma > 0 and np.isfinite(prior_gain_sigma)):
            raise ValueError(f"prior_gain_sigma must be > 0, got {prior_gain_sigma}")
        if not offset_sigma_T >= 0:
            raise ValueError(f"offset_sigma_T must be >= 0 T, got {offset_sigma_T}")
        if not window_s > 0 or int(every) < 1 or int(solve_every) < 1:
            raise ValueError(f"window_s must be > 0 s and every, solve_every >= 1 frame, got "
                             f"{window_s}, {every}, {solve_every}")
        self.s = s
        self.n = len(s)
        self.k = 4 if offset_sigma_T > 0 else 3
        self.prior_gain_sigma = float(prior_gain_sigma)
        self.offset_sigma_T = float(offset_sigma_T)
        self.window_s = float(window_s)
        self.every = int(every)
        self.solve_every = int(solve_every)
        self.reuse_floor = float(reuse_floor)
        self.moment_prior = moment_prior
        self.min_sweep = float(min_sweep)
        self.settled_std_m = float(settled_std_m)
        self.max_window_chi2 = float(max_window_chi2)
        self.max_path_dev_m = float(max_path_dev_m)
        self.max_speed_m_s = float(max_speed_m_s)
        if min_excitation is None:
            min_excitation = MIN_EXCITATION
        if not 0.0 <= min_excitation < 1.0 / 3.0:
            raise ValueError(f"min_excitation must be in [0, 1/3), got {min_excitation}")
        self.min_excitation = float(min_excitation)
        self.estimate_actuator = bool(estimate_actuator)
        if not memory_s > 0:
            raise ValueError(f"memory_s must be > 0 s (inf: no forgetting), got {memory_s}")
        self.memory_s = float(memory_s)
        if not (path_sigma_m >= 0 and math.isfinite(path_sigma_m)):
            raise ValueError(f"path_sigma_m must be finite and >= 0 m (0: a strict line), "
                             f"got {path_sigma_m}")
        self.path_sigma_m = float(path_sigma_m)
        if not (path_sigma_z_m >= 0 and math.isfinite(path_sigma_z_m)):
            raise ValueError(f"path_sigma_z_m must be finite and >= 0 m, got {path_sigma_z_m}")
        self.path_sigma_z_m = float(path_sigma_z_m)
        #: the deviations' prior precision (3, 3) 1/m² in world axes: horizontally
        #: 1/path_sigma_m², vertically 1/path_sigma_z_m²; 0.0: the strict line. (Sideways
        #: only, along the path strict, was tried: on colon155 the capsule's stick-slip along
        #: its path matters as much as its roll, 1.58 against 0.85 mm.)
        self._path_prec: float | np.ndarray = 0.0
        if path_sigma_m > 0 and path_sigma_z_m > 0:
            self._path_prec = np.diag(
                np.array([path_sigma_m, path_sigma_m, path_sigma_z_m]) ** -2.0)
        self._a0, self._alam0 = self._actuator_prior(actuator_prior)
        if not self.estimate_actuator:  # the actuator field given is taken as exact
            self._a0 = np.array([1.0, 0.0, 0.0, 0.0])
        self.path_dev_m = math.nan  # the last solved window's fits: RMS off their line (m)
        self.path_speed_m_s = math.nan  # the last window's joint speed after its step (m/s)
        #: where the window solves run (:mod:`.offload`; default: adopted at once, inline)
        self.solver: Offload = InlineWorker(window_solve, 0) if solver is None else solver
        self._solving: _Solving | None = None  # what a pending solve was asked on
        self._generation = 0  # of the window (a restart makes a pending solve stale)
        self._r0, self._lam0 = self._prior(prior_gain, prior_precision)
        self.reset()

    @staticmethod
    def _actuator_prior(prior) -> tuple[np.ndarray, np.ndarray]:
        """(prior mean (s, δx, δy, δz), its precision (4, 4)) of the actuator model."""
        if prior is None:
            a0 = np.array([1.0, 0.0, 0.0, 0.0])
            lam = np.diag([ACTUATOR_SCALE_SIGMA**-2] + [ACTUATOR_OFFSET_SIGMA_M**-2] * 3)
            return a0, lam
        a0 = np.asarray(prior[0], dtype=float).reshape(-1)
        lam = np.asarray(prior[1], dtype=float)
        if a0.shape != (N_ACT,) or lam.shape != (N_ACT, N_ACT) or not (
                np.all(np.isfinite(a0)) and np.all(np.isfinite(lam)) and a0[0] > 0):
            raise ValueError(f"actuator_prior must be (mean (4,) with scale > 0, precision "
                             f"(4, 4)), finite; got shapes {a0.shape}, {lam.shape}")
        return a0, lam

    #: the window χ² gate's memory (solved windows) and how far above their median a
    #: window's χ² is a transient (*estimates*: 8 windows = 4 s; an 8 mm slip raises it
    #: 1.7×, a model being learnt varies by ≤ 1.5× window to window)
    CHI2_HISTORY = 8
    CHI2_PERSISTENT = 1.25

    def _prior(self, prior_gain, prior_precision) -> tuple[np.ndarray, np.ndarray]:
        """(prior mean of the rows [G | c] (n, 3, k), their prior precision (n, k, k))."""
        n, k = self.n, self.k
        g0 = np.broadcast_to(np.eye(3), (n, 3, 3)) if prior_gain is None else prior_gain
        g0 = np.asarray(g0, dtype=float)
        if g0.shape != (n, 3, 3):
            raise ValueError(f"prior_gain must have shape ({n}, 3, 3), got {g0.shape}")
        r0 = np.zeros((n, 3, k))
        r0[:, :, :3] = g0
        if prior_precision is None:
            lam = np.zeros((n, k, k))
            lam[:, [0, 1, 2], [0, 1, 2]] = 1.0 / self.prior_gain_sigma**2
            if k == 4:
                lam[:, 3, 3] = 1.0 / self.offset_sigma_T**2
        else:
            lam = np.asarray(prior_precision, dtype=float)
            if lam.shape != (n, k, k):
                raise ValueError(f"prior_precision must have shape ({n}, {k}, {k}), got "
                                 f"{lam.shape}")
        return r0, lam

    def reset(self) -> None:
        """Forget the session's data (back to the prior)."""
        # the frames that left the window, as a linear regression with their field fixed
        # (Σ w z zᵀ, Σ w y zᵀ), on top of the prior: precision and "Λ·mean" of the rows
        n, kq = self.n, self.k * _NB
        # ... kept as their second moments over the regressor's basis (z = M·(s, δ, 1)), so
        # that the actuator model can change after they left: Σ w M⊗M and Σ w y⊗M
        self._Q = np.zeros((n, kq, kq))
        self._Y = np.zeros((n, 3, kq))
        self.settled_frames = 0  # frames in that regression
        self._t_settled: float | None = None  # the newest one's time (s)
        self._a = self._a0.copy()  # the actuator model (s, δ m)
        #: counts the actuator model's changes of MODEL_EPOCH_CHANGE (module constant)
        self.model_epoch = 0
        self._a_epoch = self._a.copy()  # the model at the epoch's start
        self._a_cov = np.linalg.inv(self._alam0)
        self._lam = self._lam0.copy()
        self._lmean = self._r0 @ self._lam0  # (n, 3, k); Λ symmetric
        self._G = self._r0.copy()  # the estimate
        self._P = np.linalg.inv(self._lam)  # its (block-diagonal) posterior covariance
        self.frames = 0  # frames offered
        self.solves = 0
        self.rejected = 0  # windows dropped because the model did not explain them
        self.window_chi2 = math.nan  # the last window's reduced χ² after its step
        self._chi2_recent: list[float] = []  # the last solved windows' χ² (the gate's)
        self.restart()
        self._publish()

    def restart(self) -> None:
        """Drop the window and the trajectory (the capsule was lost); the gains stay."""
        n = self.n
        self._win = _empty_window(n)
        self._traj: tuple[np.ndarray, np.ndarray, float] | None = None  # (p₀, v, t₀)
        self._mu: float | None = None  # the moment's magnitude (A·m²)
        self.moment_std = math.inf  # its 1-σ (A·m²)
        self._p_fit: list[np.ndarray] = []
        self._mu_fit: list[float] = []
        self._since = 0
        self._generation += 1
        self._solving = None
        self.solver.cancel()

    def _publish(self) -> None:
        g = self._G
        self.gain = np.ascontiguousarray(g[:, :, :3])
        self.offset = g[:, :, 3].copy() if self.k == 4 else np.zeros((self.n, 3))
        self.gain_inv = np.linalg.inv(self.gain)
        self._pg = np.ascontiguousarray(self._P[:, :3, :3])

    # ------------------------------------------------------------------ data
    def add_frame(self, t: float, y: np.ndarray, b_act: np.ndarray, sigma: np.ndarray,
                  p_fit: np.ndarray, m_fit: np.ndarray, use: np.ndarray | None = None,
                  act_basis: np.ndarray | None = None) -> bool:
        """Offer one frame with a trusted fit: time (s), readings ``y`` (m, 3) T, the
        actuator field ``b_act`` (m, 3) T, per-sensor 1-σ ``sigma`` (m,) T (noise and
        model error, not the gains), the fit's position (3,) m and moment (3,) A·m², for
        the sensors ``use`` (indices into n; all if None, then m = n). With
        ``estimate_actuator``, ``act_basis`` (m, 3, 5) is required instead of ``b_act``'s
        model: the actuator's field linearized in (s, δ) about the current model, the
        field at (s, δ) being basis[…, :4]·(s, δ) + basis[…, 4]
        (:meth:`actuator_linearization`); without it ``b_act`` is taken as exact. Every
        ``every``-th frame is stored; returns True when an iteration
        ran (the gains changed)."""
        self.frames += 1
        if not self.wants(self.frames - 1):
            return False
        n = self.n
        if act_basis is None:
            if self.estimate_actuator:
                raise ValueError("add_frame: estimate_actuator needs act_basis (m, 3, 5)")
            act_basis = np.zeros(np.shape(b_act) + (_NB,))
            act_basis[..., 0] = b_act
        if use is None:
            yy, bb, ww = y, act_basis, 1.0 / (sigma * sigma)
        else:
            yy, bb, ww = np.zeros((n, 3)), np.zeros((n, 3, _NB)), np.zeros(n)
            yy[use], bb[use], ww[use] = y, act_basis, 1.0 / (sigma * sigma)
        win = self._win
        self._win = _Window(np.append(win.t, t), np.concatenate([win.y, yy[None]]),
                            np.concatenate([win.basis, bb[None]]),
                            np.concatenate([win.w, ww[None]]),
                            np.concatenate([win.m, (m_fit / np.linalg.norm(m_fit))[None]]),
                            np.concatenate([win.d, np.zeros((1, 3))]))
        self._p_fit.append(np.asarray(p_fit, dtype=float))
        self._mu_fit.append(float(np.linalg.norm(m_fit)))
        self._since += self.every
        adopted = self._adopt_due()
        if self._since < self.solve_every or len(self._win.t) < 4 or self.solver.pending:
            return adopted
        self._since = 0
        informative = self._sweep() >= self.min_sweep
        if informative and not self._path_plausible():
            self._reject()
            return adopted
        if not informative:
            self._marginalize(False)
            self._publish()
            return adopted
        self._submit_solve()
        return self._adopt_due() or adopted

    def use_solver(self, solver: Offload) -> None:
        """Run the window solves on ``solver`` from now on (a pending one is dropped)."""
        self.solver.cancel()
        self._solving = None
        self.solver = solver

    def _reject(self) -> None:
        """The window is not one straight, smooth path (a slip, a jump, a wrong fit), or
        its step does not explain it: learning from it would let the gains absorb the
        motion — keep G, and drop the window once it is full (a short one is judged again
        with more frames)."""
        self.rejected += 1
        if self._win.t[-1] - self._win.t[0] >= self.window_s - 1e-9:
            self.restart()

    def _path_plausible(self) -> bool:
        """Whether the window's per-frame fits stray from the straight line through them
        by less than ``max_path_dev_m`` RMS (the uncalibrated fits' own error wanders by
        1.5–5 mm at 14 cm; a capsule dragged back and forth, by centimetres)."""
        tt = self._win.t - self._win.t[-1]
        x = np.column_stack([np.ones_like(tt), tt])
        pf = np.array(self._p_fit)
        beta = np.linalg.lstsq(x, pf, rcond=None)[0]
        r = pf - x @ beta
        self.path_dev_m = float(np.sqrt(np.sum(r * r) / len(r)))
        return self.path_dev_m <= self.max_path_dev_m

    def _sweep(self) -> float:
        """How much the actuator's field turned over the window: the mean over the sensors
        of the second eigenvalue of the scatter of its unit direction (0: it did not turn,
        as under DMA; ≈ 0.15 for a ±40° sweep in a plane)."""
        ba = self._win.basis[..., 0]  # (its direction: the nominal's, to first order)
        nb = np.linalg.norm(ba, axis=2, keepdims=True)
        u = ba / np.where(nb > 0, nb, 1.0)
        scatter = np.einsum("tni,tnj->nij", u, u) / len(u)
        return float(np.mean(np.linalg.eigvalsh(scatter)[:, 1]))

    def wants(self, frame: int | None = None) -> bool:
        """Whether the next offered frame (or frame number ``frame``) will be stored (every
        ``every``-th is): the caller may skip preparing the others."""
        return ((self.frames if frame is None else frame) % self.every) == 0

    def skip(self) -> None:
        """Count an offered frame that is not stored (see :meth:`wants`)."""
        self.frames += 1

    def _trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(p₀, v) at the window's newest time: the last estimate carried forward, or a
        line through the fits' positions at first."""
        tn = float(self._win.t[-1])
        if self._traj is None:
            tt = self._win.t - tn
            x = np.column_stack([np.ones_like(tt), tt])
            beta = np.linalg.lstsq(x, np.array(self._p_fit), rcond=None)[0]
            return beta[0], beta[1]
        p0, v, t0 = self._traj
        return p0 + v * (tn - t0), v

    def _submit_solve(self) -> None:
        """One Gauss–Newton iteration of the window's joint problem (module doc), on the
        solver: adopted by :meth:`_adopt_due` when it is delivered."""
        win = self._win
        tn = float(win.t[-1])
        p0, v = self._trajectory()
        mu = float(np.median(self._mu_fit)) if self._mu is None else self._mu
        args = (self.s, win.t - tn, win.y, self.actuator_field(win.basis), win.w, win.m, mu,
                p0, v, self._G,
                self._lmean, self._lam, self.moment_prior, self.min_excitation, self._P,
                win.d, self._path_prec)
        if self.solver.submit(self.frames, *args):
            self._solving = _Solving(self._generation, len(win.t), tn, p0, v, mu)

    def _adopt_due(self) -> bool:
        """A delivered window solve: its step taken, the window's old frames marginalized;
        False (nothing changed) if none is due, if it raised, if the window was restarted
        meanwhile, or when the stepped model does not explain the window: its reduced χ²
        (per reading, weights 1/σ²) above ``max_window_chi2``, or a path faster than
        ``max_speed_m_s``."""
        found = self.solver.poll(self.frames)
        if found is None:
            return False
        asked, self._solving = self._solving, None
        if found.value is None or asked is None or asked.generation != self._generation:
            return False
        dp, dv, dmu, u, dev, g_new, post, var_mu, chi2 = found.value
        self.window_chi2 = chi2
        self.path_speed_m_s = float(np.linalg.norm(asked.v + dv))
        recent = self._chi2_recent
        persistent = len(recent) >= self.CHI2_HISTORY // 2 and (
            chi2 <= self.CHI2_PERSISTENT * float(np.median(recent)))
        recent.append(chi2)
        del recent[:-self.CHI2_HISTORY]
        if not ((chi2 <= self.max_window_chi2 or persistent)
                and self.path_speed_m_s <= self.max_speed_m_s):
            self._reject()
            return False
        self.moment_std = math.sqrt(max(var_mu, 0.0))
        self._traj = (asked.p0 + dp, asked.v + dv, asked.tn)
        self._mu = asked.mu + dmu
        self._win.m[:asked.frames] = u  # (frames stored since keep their directions)
        self._win.d[:asked.frames] = dev
        self._G = g_new
        self._P = post
        self.solves += 1
        self._marginalize(True)
        self._publish()
        return True

    def _marginalize(self, informative: bool) -> None:
        """Frames older than the window leave it: their readings join the regression with
        the field at the current estimate, fixed from then on — if the window was
        informative (else they are dropped: a field that did not turn pins the capsule's
        pose to whatever it was estimated at)."""
        win = self._win
        old = win.t < win.t[-1] - self.window_s
        if not np.any(old):
            return
        if not informative or self._traj is None or self._mu is None:
            self._drop(~old)
            return
        p0, v, t0 = self._traj
        pos = p0 + v * (win.t[old] - t0)[:, None] + win.d[old]
        b, _, _ = dipole_fields(self.s, pos, self._mu * win.m[old])
        # the field is fixed at an estimate whose error (≈ settled_std_m) moves it by ≈ 3σ/r
        d = self.s[None] - pos[:, None]
        db2 = 9.0 * self.settled_std_m**2 * np.einsum("tni,tni->tn", b, b) / np.einsum(
            "tni,tni->tn", d, d)
        w = 1.0 / (1.0 / win.w[old] + db2)
        # the regressor z = M·(s, δ, 1): M's columns the actuator basis and the capsule field
        nt, n, k = int(np.sum(old)), self.n, self.k
        mm = np.zeros((nt, n, k, _NB))
        mm[:, :, :3, :] = win.basis[old]
        mm[:, :, :3, N_ACT] += b
        if k == 4:
            mm[:, :, 3, N_ACT] = 1.0
        mn = mm.reshape(nt, n, k * _NB).transpose(1, 0, 2)  # (n, T_old, k·5)
        mw = mn * w.T[:, :, None]
        t_new = float(win.t[old][-1])
        if math.isfinite(self.memory_s) and self._t_settled is not None:
            fade = math.exp(-max(t_new - self._t_settled, 0.0) / self.memory_s)
            self._Q *= fade
            self._Y *= fade
        self._t_settled = t_new
        self._Q += mw.transpose(0, 2, 1) @ mn
        self._Y += win.y[old].transpose(1, 2, 0) @ mw
        self.settled_frames += nt
        self._drop(~old)
        if self.estimate_actuator:
            self._actuator_step()
        else:
            self._regression()

    def _regression(self) -> None:
        """The settled frames' regression (Λ, Λ·mean of the rows, on top of the prior) at
        the current actuator model."""
        n, k = self.n, self.k
        aa = np.append(self._a, 1.0)
        qa = self._Q.reshape(n, k, _NB, k, _NB) @ aa
        self._lam = self._lam0 + (qa.transpose(0, 1, 3, 2) @ aa)
        self._lmean = self._r0 @ self._lam0 + self._Y.reshape(n, 3, k, _NB) @ aa

    def _actuator_step(self) -> None:
        """One Gauss–Newton step of the actuator model (s, δ) on the settled frames with
        every sensor's G at its optimum for them (:func:`actuator_system`), within a trust
        region; the gains in use shift by their optimum's change."""
        grad, h, g = actuator_system(self._Q, self._Y, self._r0, self._lam0, self._a,
                                     self._a0, self._alam0)
        try:
            cov = np.linalg.inv(h)
        except np.linalg.LinAlgError:
            return
        da = cov @ grad
        # a trust region (the model is first order in δ): ≤ 1 % of scale, ≤ 1 mm of centre
        lim = np.array([0.01, 1e-3, 1e-3, 1e-3])
        da *= min(1.0, float(np.min(lim / np.maximum(np.abs(da), 1e-300))))
        self._a = self._a + da
        self._a_cov = cov
        d = self._a - self._a_epoch
        if (abs(d[0]) / MODEL_EPOCH_CHANGE[0]
                + float(np.linalg.norm(d[1:])) / MODEL_EPOCH_CHANGE[1]) >= 1.0:
            self.model_epoch += 1
            self._a_epoch = self._a.copy()
        self._regression()
        self._G = self._G + (self._lmean @ np.linalg.inv(self._lam) - g)

    def _drop(self, keep: np.ndarray) -> None:
        """Keep only the window's frames ``keep`` (mask)."""
        win = self._win
        self._win = _Window(win.t[keep], win.y[keep], win.basis[keep], win.w[keep],
                            win.m[keep], win.d[keep])
        self._p_fit = [p for p, k in zip(self._p_fit, keep, strict=True) if k]
        self._mu_fit = [m for m, k in zip(self._mu_fit, keep, strict=True) if k]

    # ------------------------------------------------------------------ outputs
    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(p₀ (3,) m, v (3,) m/s, t₀ s) of the last window, or None."""
        return self._traj

    @property
    def actuator_scale(self) -> float:
        """The actuator's moment: the estimate of its true value over the given one."""
        return float(self._a[0])

    @property
    def actuator_offset(self) -> np.ndarray:
        """(3,) m: the estimate of the actuator magnet's centre relative to the given
        position (the axes of the rotation the frames came with; world by default)."""
        return self._a[1:].copy()

    @property
    def actuator_std(self) -> tuple[float, np.ndarray]:
        """(1-σ of the scale, 1-σ per axis of the offset (3,) m) of the actuator model."""
        sd = np.sqrt(np.maximum(np.diag(self._a_cov), 0.0))
        return float(sd[0]), sd[1:]

    def actuator_field(self, basis: np.ndarray) -> np.ndarray:
        """(…, 3) T: the actuator's field at the current model, from its linearization
        ``basis`` (…, 3, 5) (:meth:`actuator_linearization`)."""
        return basis[..., :N_ACT] @ self._a + basis[..., N_ACT]

    def actuator_linearization(self, s: np.ndarray, position, moment,
                               rotation=None) -> np.ndarray:
        """(n, 3, 5): :func:`linearize_actuator` about the current model."""
        return linearize_actuator(s, position, moment, self._a, rotation)

    @property
    def window_moment(self) -> float | None:
        """The window's moment magnitude |m| (A·m²) after the last iteration, or None."""
        return self._mu

    def prediction_var(self, b: np.ndarray, use: np.ndarray | None = None) -> np.ndarray:
        """(m,) T²: variance, per axis, of the error (G − Ĝ)·b of a computed field ``b``
        (m, 3) T at the sensors ``use`` — the self-calibration's part of the per-sensor σ."""
        pg = self._pg if use is None else self._pg[use]
        return np.einsum("ni,nij,nj->n", b, pg, b)

    def element_var(self, use: np.ndarray | None = None) -> np.ndarray:
        """(m,) mean posterior variance of an element of G (relative error², for a field
        whose direction is not known, e.g. the capsule's)."""
        pg = self._pg if use is None else self._pg[use]
        return (pg[:, 0, 0] + pg[:, 1, 1] + pg[:, 2, 2]) / 3.0

    def relative_std(self, b: np.ndarray, use: np.ndarray | None = None) -> float:
        """RMS relative std of the computed field ``b`` (m, 3) T after the correction: how
        well the gains are known along the fields the sensors actually see."""
        v = self.prediction_var(b, use)
        return float(np.sqrt(v.sum() / max(np.einsum("ij,ij->", b, b), 1e-300)))

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the posterior (mean, precision) for this array."""
        with open(Path(path), "wb") as f:
            np.savez(f, version=_VERSION, sensor_positions=self.s, rows=self._G,
                     precision=np.linalg.inv(self._P), prior_gain_sigma=self.prior_gain_sigma,
                     offset_sigma_T=self.offset_sigma_T, frames=self.frames,
                     estimate_actuator=self.estimate_actuator, actuator=self._a,
                     actuator_precision=np.linalg.inv(self._a_cov))

    @classmethod
    def load(cls, path, sensor_positions, **kw) -> SelfCalibration:
        """The next session's self-calibration, its prior the posterior saved in ``path``
        (precision capped so the relative std is ≥ ``reuse_floor``). ValueError if the
        file is for another array (sensor positions differ by > 1 mm) or another format.
        A saved actuator model (format 3) is the next session's prior too, its covariance
        widened by ``ACTUATOR_REUSE_STD`` (a remount, a new magnet) when estimated again."""
        s = np.asarray(sensor_positions, dtype=float)
        with np.load(Path(path), allow_pickle=False) as z:
            version = int(z["version"])
            if version not in (2, _VERSION):
                raise ValueError(f"{path}: self-calibration format {version}, "
                                 f"expected {_VERSION} (or 2)")
            saved_s, rows, a = z["sensor_positions"], z["rows"], z["precision"]
            sigma, off = float(z["prior_gain_sigma"]), float(z["offset_sigma_T"])
            act = None
            if version >= 3 and bool(z["estimate_actuator"]):
                act = (np.array(z["actuator"], dtype=float),
                       np.array(z["actuator_precision"], dtype=float))
        if saved_s.shape != s.shape or np.max(np.abs(saved_s - s)) > 1e-3:
            raise ValueError(f"{path}: self-calibration of another array "
                             f"({len(saved_s)} sensors, positions differ)")
        kw.setdefault("prior_gain_sigma", sigma)
        kw.setdefault("offset_sigma_T", off)
        floor = float(kw.get("reuse_floor", 1e-3))
        lam_max = np.linalg.eigvalsh(a[:, :3, :3])[:, -1]
        scale = np.minimum(1.0, 1.0 / (floor**2 * lam_max))
        if act is not None and kw.get("estimate_actuator", False) and "actuator_prior" not in kw:
            cov = np.linalg.inv(act[1]) + np.diag(np.square(ACTUATOR_REUSE_STD))
            kw["actuator_prior"] = (act[0], np.linalg.inv(cov))
        cal = cls(s, prior_gain=rows[:, :, :3], prior_precision=a * scale[:, None, None], **kw)
        if cal.k == 4:  # the offsets' prior mean as saved
            cal._r0[:, :, 3] = rows[:, :, 3]
            cal.reset()
        return cal


@dataclass(frozen=True)
class _Solving:
    """What a pending window solve was asked on: the window's generation and frame count,
    its newest time (s), the line (p₀ m, v m/s) and |m| (A·m²) it stepped from."""

    generation: int
    frames: int
    tn: float
    p0: np.ndarray
    v: np.ndarray
    mu: float


def linearize_actuator(s: np.ndarray, position, moment, a, rotation=None) -> np.ndarray:
    """(n, 3, 5): the actuator's field at the sensors ``s`` (n, 3) m linearized in (s, δ)
    about the model ``a`` = (s, δ) — the magnet of the given ``moment`` (3,) A·m² at the
    given ``position`` (3,) m plus the offset δ in the axes of ``rotation`` (3, 3) (their
    columns in world axes; None: world): columns ∂B/∂s, ∂B/∂δ (T/m) and the constant that
    makes basis[…, :4]·(s, δ) + basis[…, 4] exact at ``a``. (About the nominal model
    instead, δ = 2 mm at 23 cm leaves a second-order error of up to ≈ 1 µT, *estimate*:
    more than the noise.)"""
    pa = np.asarray(position, dtype=float).reshape(3)
    ma = np.asarray(moment, dtype=float).reshape(3)
    rot = None if rotation is None else np.asarray(rotation, dtype=float)
    scale, off = float(a[0]), np.asarray(a[1:], dtype=float)
    p_lin = pa + (off if rot is None else rot @ off)
    b, jp, _ = dipole_jacobians_at(s - p_lin, ma)
    out = np.empty((len(s), 3, _NB))
    out[:, :, 0] = b
    out[:, :, 1:N_ACT] = scale * (jp if rot is None else jp @ rot)
    out[:, :, N_ACT] = -(out[:, :, 1:N_ACT] @ off)
    return out


def actuator_system(q, y, r0, lam0, a, a0, alam0):
    """The actuator model's Gauss–Newton system on the settled frames' regression, every
    sensor's rows G eliminated at their optimum G* = (r₀Λ₀ + S_yz) (Λ₀ + S_zz)⁻¹ (their
    prior kept): (gradient −∂F/∂a (4,), Hessian (4, 4), G* (n, 3, k)), where F(a) is the
    profile cost :func:`actuator_profile_cost` and a = (s, δ). ``q`` (n, 5k, 5k) Σ w M⊗M
    and ``y`` (n, 3, 5k) Σ w y⊗M over the frames' regressor bases z = M·(s, δ, 1); r0, lam0
    the rows' prior (n, 3, k), (n, k, k); a0, alam0 the actuator's prior mean and precision.
    The gradient is exact (G* is optimal, so its change does not enter); the Hessian is
    Gauss–Newton's (the a–a block minus the G–a coupling through each sensor's G block).

    What makes each unknown observable: a common scale of every gain is the actuator's
    scale over again, so the scale is learnt only against the gains' prior — the sensors'
    independent 1 % spread, which makes a common 1 % improbable (its 1-σ ≈ 1 %/√(3n):
    0.07 % over 80 sensors); a centre offset δ at one actuator pose is a gain pattern
    (3|δ|/r ≈ 2.5 % for 2 mm at 25 cm, against 1 % of prior) and, as the actuator moves
    and turns, not one pattern: both the gains' prior and the pose's motion separate it.
    Without a turning field (DMA) no frame settles and nothing is learnt."""
    n, k = r0.shape[0], r0.shape[2]
    aa = np.append(a, 1.0)
    qr = q.reshape(n, k, _NB, k, _NB)
    ym = y.reshape(n, 3, k, _NB)
    qa = qr @ aa  # (n, j, p, l): Σ_q Q[j, p, l, q] a_q
    lam = lam0 + (qa.transpose(0, 1, 3, 2) @ aa)
    lin = r0 @ lam0 + ym @ aa
    pm = np.linalg.inv(lam)
    g = lin @ pm
    gtg = g.transpose(0, 2, 1) @ g  # (n, k, k)
    grad = (np.tensordot(g, ym[..., :N_ACT], axes=([0, 1, 2], [0, 1, 2]))
            - np.tensordot(gtg, qa[:, :, :N_ACT, :], axes=([0, 1, 2], [0, 1, 3])))
    grad = grad - alam0 @ (a - a0)
    haa = np.tensordot(gtg, qr[:, :, :N_ACT, :, :N_ACT], axes=([0, 1, 2], [0, 1, 3]))
    # the G–a block X[n, r, j, p] = Σ_l G_rl Σ_q a_q Q[j, q, l, p]
    wq = (qr[:, :, :, :, :N_ACT].transpose(0, 1, 3, 4, 2) @ aa)  # (n, j, l, p)
    x = (g @ wq.transpose(0, 2, 1, 3).reshape(n, k, k * N_ACT)).reshape(n, 3, k, N_ACT)
    px = pm[:, None] @ x
    h = haa + alam0 - np.tensordot(x, px, axes=([0, 1, 2], [0, 1, 2]))
    return grad, 0.5 * (h + h.T), g


def actuator_profile_cost(q, y, r0, lam0, a, a0, alam0) -> float:
    """F(a): half the settled frames' weighted squared residual with every sensor's rows
    at their optimum for the actuator model a = (s, δ), plus the actuator's prior, up to a
    constant (−½ Σᵢ tr(Lᵢ Hᵢ⁻¹ Lᵢᵀ) + ½ (a − a₀)ᵀ Λₐ (a − a₀)); arguments as
    :func:`actuator_system`."""
    n, k = r0.shape[0], r0.shape[2]
    aa = np.append(a, 1.0)
    lam = lam0 + np.einsum("njplq,p,q->njl", q.reshape(n, k, _NB, k, _NB), aa, aa)
    lin = r0 @ lam0 + np.einsum("nrjp,p->nrj", y.reshape(n, 3, k, _NB), aa)
    da = np.asarray(a) - a0
    return float(-0.5 * np.einsum("nrj,nrj->", lin, np.linalg.solve(lam, lin.transpose(0, 2, 1))
                                  .transpose(0, 2, 1)) + 0.5 * da @ alam0 @ da)


def window_solve(s, tt, y, ba, w, u, mu, p0, v, gain, lmean, lam, mu_prior=None,
                 min_excitation=0.0, prior_cov=None, dev=None, dev_prec=0.0):
    """One Gauss–Newton iteration of the window's joint problem and the stepped model's
    reduced χ²: (δp₀, δv, δμ, the new unit directions û (T, 3), the new deviations off the
    line (T, 3) m, the new rows G (n, 3, k), their posterior covariance, var(μ), χ²). A
    pure function of its arguments (those of :func:`window_step`): it runs where the
    solver puts it (:mod:`.offload`)."""
    dp, dv, dmu, du, dd, dg, post, var_mu = window_step(
        s, tt, y, ba, w, u, mu, p0, v, gain, lmean, lam, mu_prior, min_excitation,
        prior_cov, dev, dev_prec)
    un = u + du
    un = un / np.linalg.norm(un, axis=1)[:, None]
    g_new = gain + dg
    dev_new = dd if dev is None else np.asarray(dev, float) + dd
    chi2 = window_chi2(s, tt, y, ba, w, un, mu + dmu, p0 + dp, v + dv, g_new, dev_new)
    return dp, dv, dmu, un, dev_new, g_new, post, var_mu, chi2


def window_chi2(s, tt, y, ba, w, u, mu, p0, v, gain, dev=None) -> float:
    """Reduced χ² (per used reading) of the window under the model: a line p₀ + v·t (plus
    each frame's deviation ``dev`` (T, 3) m off it, if given), the moments μ·û_t, the rows
    [G | c] ``gain``; arguments as :func:`window_step`. ≈ 1 when the model explains the
    window to its noise (the gains' own fit takes < 25 % of the degrees of freedom for
    T ≥ 4 frames of 80 sensors), ≫ 1 when the capsule did not move on one smooth line."""
    pos = p0 + tt[:, None] * v
    if dev is not None:
        pos = pos + dev
    b, _, _ = dipole_fields(s, pos, mu * u)
    z = _regressors(ba + b, gain.shape[2])
    e = y - (gain[None] @ z[..., None])[..., 0]
    used = w > 0
    n = 3 * int(used.sum())
    if n == 0:
        return math.inf
    return float(np.sum(w * np.einsum("tni,tni->tn", e, e)) / n)


def _regressors(x: np.ndarray, k: int) -> np.ndarray:
    """(…, k): the field ``x`` (…, 3) T, and 1 for the offset when k = 4."""
    if k == 3:
        return x
    z = np.ones(x.shape[:-1] + (4,))
    z[..., :3] = x
    return z


def _tangents(u: np.ndarray) -> np.ndarray:
    """(T, 3, 2) orthonormal bases of the planes ⟂ the unit vectors ``u`` (T, 3)."""
    a = np.zeros_like(u)
    use_x = np.abs(u[:, 0]) < 0.9
    a[use_x, 0] = 1.0
    a[~use_x, 1] = 1.0
    e1 = a - np.einsum("ti,ti->t", a, u)[:, None] * u
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    return np.stack([e1, np.cross(u, e1)], axis=2)


def window_step(s, tt, y, ba, w, u, mu, p0, v, gain, lmean, lam, mu_prior=None,
                min_excitation=0.0, prior_cov=None, dev=None, dev_prec=0.0):
    """One Gauss–Newton iteration of the window's joint problem (module doc), all SI.

    s (n, 3) sensors; tt (T,) frame times relative to p₀'s; y, ba (T, n, 3) readings and
    actuator fields; w (T, n) weights 1/σ²; u (T, 3) unit moment directions and mu the
    magnitude (A·m²); p₀, v (3,) the line; gain (n, 3, k) the rows [G | c] now; what is
    known without the window about them, as a quadratic ½ gᵀΛg − gᵀ(Λ·mean) per row:
    lmean (n, 3, k), lam (n, k, k); mu_prior (mean, 1-σ) A·m² or None. Returns (δp₀, δv,
    δμ, δu (T, 3) in the tangent planes, δd (T, 3) m, δG (n, 3, k), posterior covariance
    of a row (n, k, k), var(μ) (A·m²)²). Written with batched matrix products (BLAS), not
    einsum.

    ``dev_prec`` > 0 (1/m²): each frame's position may leave the line by d_t (3,) m (now
    ``dev`` (T, 3), zeros if None), with the prior ½·dev_prec·|d_t|² (an isotropic
    Gaussian of 1-σ dev_prec^-½): the path the capsule really takes about its mean line
    (under RRMA it rolls sideways in its trough in step with the actuator, ±1–2 mm) is
    then not a field error for the gains to absorb. 0: the strict line (δd = 0).

    ``min_excitation`` > 0: per sensor, the directions of the field along which the
    actuator's field over the window has less than this fraction of its energy (the
    normal of a single sweep plane) are not learnt in this step: the rows of G are held
    there (:func:`excitation_pin`), so the capsule's estimated field — whose errors the
    gains would absorb — cannot teach them; ``prior_cov`` (n, k, k), the rows' covariance
    before the step, is kept there in the posterior returned."""
    pin = None
    if min_excitation > 0.0:
        pin = excitation_pin(ba, w, gain.shape[2], min_excitation)
    nt = len(tt)
    dev = np.zeros((nt, 3)) if dev is None else np.asarray(dev, dtype=float)
    sy = _window_system(s, tt, y, ba, w, u, mu, p0, v, gain, lmean, lam, pin, dev, dev_prec)
    hmat, rhs, al, be, tb, c, ztn, post = sy
    nc, nf = al.shape[3], be.shape[3]
    if mu_prior is not None:
        hmat[6, 6] += mu_prior[1] ** -2.0
        rhs[6] += (mu_prior[0] - mu) * mu_prior[1] ** -2.0
    hmat[np.diag_indices_from(hmat)] *= 1.0 + 1e-6
    unit = np.zeros(len(rhs))
    unit[6] = 1.0
    with one_blas_thread():
        sol = np.linalg.solve(hmat, np.column_stack([rhs, unit]))
    dx, var_mu = sol[:, 0], float(sol[6, 1])
    dc, df = dx[:nc], dx[nc:].reshape(nt, nf)
    d = al @ dc + (be @ df[:, None, :, None])[..., 0]  # (T, n, 3)
    dg = c - (d.transpose(1, 2, 0) @ ztn) @ post
    if pin is not None and prior_cov is not None:
        proj = pin[1]  # (n, k, k) projector on the held directions
        post = post + proj @ prior_cov @ proj
    dd = df[:, 2:5] if nf == 5 else np.zeros((nt, 3))
    return (dc[:3], dc[3:6], float(dc[6]), (tb @ df[:, :2, None])[..., 0], dd, dg, post,
            var_mu)


def excitation_pin(ba, w, k: int, min_excitation: float):
    """(precision (n, k, k), projector (n, k, k)) that hold each sensor's rows of G along
    the field directions the actuator did not excite over the window: the eigenvectors of
    Σ_t w_t b_a b_aᵀ (ba (T, n, 3) T, w (T, n) 1/T²) whose eigenvalue is below
    ``min_excitation`` × its trace. The precision is 10⁶ × the actuator's information
    along them (the offset column untouched)."""
    n = ba.shape[1]
    a = np.einsum("tni,tnj,tn->nij", ba, ba, w)
    lam_e, vec = np.linalg.eigh(a)  # ascending
    tr = np.maximum(lam_e.sum(axis=1), 1e-300)
    held = lam_e < min_excitation * tr[:, None]  # (n, 3)
    vh = vec * held[:, None, :]  # the held eigenvectors (others zeroed)
    proj3 = vh @ vec.transpose(0, 2, 1)  # Σ v vᵀ over the held ones
    pin = np.zeros((n, k, k))
    proj = np.zeros((n, k, k))
    pin[:, :3, :3] = 1e6 * tr[:, None, None] * proj3
    proj[:, :3, :3] = proj3
    return pin, proj


def window_bound(s, tt, ba, w, u, mu, p0, v, gain, lam, dev_prec=0.0) -> np.ndarray:
    """Cramér–Rao bound of the window's joint problem at the truth (a line, one |m|, a
    moment direction per frame, every sensor's gain with prior precision ``lam``; with
    ``dev_prec`` > 0 each frame's deviation off the line too, under its prior):
    the covariance (7, 7) of (p₀ (m), v (m/s), μ (A·m²)), p₀ at the newest frame. Same
    arguments as :func:`window_step` (the readings do not enter)."""
    nt = len(tt)
    y = np.zeros((nt, len(s), 3))
    hmat = _window_system(s, tt, y, ba, w, u, mu, p0, v, gain, gain @ lam, lam, None,
                          np.zeros((nt, 3)), dev_prec)[0]
    with one_blas_thread():
        return np.linalg.inv(hmat)[:7, :7]


def _window_system(s, tt, y, ba, w, u, mu, p0, v, gain, lmean, lam, pin=None, dev=None,
                   dev_prec=0.0):
    """The window's normal equations over (p₀, v, μ, per frame the tangents of û_t and,
    with ``dev_prec`` > 0, the deviation d_t off the line under its prior) with every G
    eliminated, and what the step needs to recover δG: (h, rhs, ∂pred/∂common,
    ∂pred/∂own, tangent bases, P b_g, Z̃ per sensor, P)."""
    k = gain.shape[2]
    pos = p0 + tt[:, None] * v
    if dev is not None:
        pos = pos + dev
    b, jp, jm = dipole_fields(s, pos, mu * u)
    z = _regressors(ba + b, k)  # (T, n, k)
    e = y - (gain[None] @ z[..., None])[..., 0]
    g3 = gain[None, :, :, :3]
    gb = g3 @ jm  # ∂pred/∂m (T, n, 3, 3)
    tb = _tangents(u)  # (T, 3, 2)
    be = (gb @ tb[:, None]) * mu  # ∂pred/∂(tangent of û_t) (T, n, 3, 2)
    gj = g3 @ jp
    if np.any(np.asarray(dev_prec) != 0.0):  # ∂pred/∂d_t = ∂pred/∂p (T, n, 3, 3)
        be = np.concatenate([be, gj], axis=3)
    gmu = (gb @ u[:, None, :, None])  # ∂pred/∂μ (T, n, 3, 1)
    al = np.concatenate([gj, gj * tt[:, None, None, None], gmu], axis=3)  # (p₀, v, μ)
    zt = z * w[..., None]
    ztn, zn = zt.transpose(1, 0, 2), z.transpose(1, 0, 2)  # (n, T, k)
    info = ztn.transpose(0, 2, 1) @ zn + lam
    if pin is not None:  # (held at the current rows: no gradient there, only precision)
        info = info + pin[0]
    post = np.linalg.inv(info)
    bg = e.transpose(1, 2, 0) @ ztn + lmean - gain @ lam  # (n, 3, k); Λ symmetric
    c = bg @ post
    sm = ztn @ post @ ztn.transpose(0, 2, 1)  # Sᵢ = Z̃ᵢ Pᵢ Z̃ᵢᵀ (n, T, T)
    q = (ztn[:, None, :, :] @ c[:, :, :, None])[..., 0]  # (n, 3, T): Z̃ᵢ Pᵢ b_g,ir
    hmat, rhs = _reduced_system(al, be, w, e, sm, q.transpose(2, 0, 1))
    if np.any(np.asarray(dev_prec) != 0.0):  # the prior ½·d_tᵀ·P·d_t per frame
        nt, nc, nf = len(tt), al.shape[3], be.shape[3]
        idx = (nc + nf * np.arange(nt)[:, None] + np.arange(2, 5)[None, :]).reshape(-1)
        prec = _precision3(dev_prec)
        d0 = np.zeros((nt, 3)) if dev is None else np.asarray(dev, float)
        blk = idx.reshape(nt, 3)
        hmat[blk[:, :, None], blk[:, None, :]] += prec  # (each frame's own 3 × 3 block)
        rhs[idx] -= (d0 @ prec).reshape(-1)  # (prec symmetric)
    return hmat, rhs, al, be, tb, c, ztn, post


def _precision3(dev_prec) -> np.ndarray:
    """(3, 3) 1/m²: a deviation prior's precision given as a scalar, per axis (3,) or whole."""
    a = np.asarray(dev_prec, dtype=float)
    if a.ndim == 2:
        return a
    return np.diag(np.broadcast_to(a, (3,)).astype(float))


def _reduced_system(al, be, w, e, sm, q):
    """The normal equations over the common unknowns (``al``'s last axis, c of them) and
    each frame's own (``be``'s, f per frame) with every G eliminated: the direct terms
    minus Σ_i Aᵢᵀ Sᵢ Aᵢ (Sᵢ = Z̃ᵢ Pᵢ Z̃ᵢᵀ); ``q`` (T, n, 3) = Z̃ᵢ Pᵢ b_g per frame."""
    nt, n, _, nc = al.shape
    nf = be.shape[3]
    u = nc + nf * nt
    sw = np.sqrt(w)[:, :, None, None]
    alw = (al * sw).reshape(nt, 3 * n, nc)
    bew = (be * sw).reshape(nt, 3 * n, nf)
    h = np.zeros((u, u))
    # Yᵢ = Sᵢᵀ Aᵢ (common columns), per sensor
    aln = al.transpose(1, 0, 2, 3).reshape(n, nt, 3 * nc)
    yt = (sm.transpose(0, 2, 1) @ aln).reshape(n, nt, 3, nc).transpose(1, 0, 2, 3)
    h[:nc, :nc] = alw.reshape(-1, nc).T @ alw.reshape(-1, nc) - (
        yt.reshape(-1, nc).T @ al.reshape(-1, nc))
    tm = alw.transpose(0, 2, 1) @ bew - yt.reshape(nt, 3 * n, nc).transpose(0, 2, 1) @ (
        be.reshape(nt, 3 * n, nf))
    h[:nc, nc:] = np.transpose(tm, (1, 0, 2)).reshape(nc, nf * nt)
    h[nc:, :nc] = h[:nc, nc:].T
    bt = be.transpose(1, 0, 3, 2).reshape(n, nf * nt, 3)  # [(t, a), r]
    mmr = -np.einsum("ntasb,nts->tasb",
                     (bt @ bt.transpose(0, 2, 1)).reshape(n, nt, nf, nt, nf), sm, optimize=True)
    idx = np.arange(nt)
    mmr[idx, :, idx, :] += bew.transpose(0, 2, 1) @ bew
    h[nc:, nc:] = mmr.reshape(nf * nt, nf * nt)
    ew = (e * np.sqrt(w)[:, :, None]).reshape(nt, 3 * n)
    qf = q.reshape(nt, 3 * n)
    rhs = np.concatenate([
        alw.reshape(-1, nc).T @ ew.reshape(-1) - al.reshape(-1, nc).T @ qf.reshape(-1),
        ((bew.transpose(0, 2, 1) @ ew[:, :, None])[..., 0]
         - (be.reshape(nt, 3 * n, nf).transpose(0, 2, 1) @ qf[:, :, None])[..., 0]).reshape(-1),
    ])
    return h, rhs
