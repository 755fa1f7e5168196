"""Measurement model and 5/6-D dipole solver for an array of 3-axis sensors (SI units).

The capsule's ring magnet is modelled as a point dipole at ``p`` (m) with moment
``m`` (A·m²). At sensor ``i`` (position ``s_i``) the field is linear in ``m``::

    B_i = D(s_i − p) m,      D(r) = μ0/(4π r³) (3 r̂ r̂ᵀ − I)        (the dipole tensor)
    ∂B_i/∂p = −G_i,          G = ∂B/∂s_i (:func:`core.magnetics.dipole_field_gradient`)

Nuisance terms (all linear, each with its own column block in the Jacobian):

* ``uniform``  — a uniform offset field b₀ (3 unknowns; the Earth field when no
  background capture is available);
* ``actuator`` — a scale error δ of the actuator moment, model term δ·B_act,i
  (the nominal actuator field is already subtracted from the data).

Moment parameterizations:

* ``free``  — the moment vector m (3 unknowns): magnitude and direction (6-D fit);
  an optional Gaussian prior on |m| around the nominal magnitude;
* ``fixed`` — |m| = m₀ known, direction û updated in its tangent plane (5-D fit).

Residuals are whitened per sensor: e_i = (b_i − B_i(x)) / σ_i with σ_i (T) the
per-sensor standard deviation (noise plus predicted model errors). The solver is
Levenberg–Marquardt with the analytic Jacobian, 1/σ² weighted normal equations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core import compiled as kernels
from core.localization import compiled
from core.magnetics import dipole_jacobians_at, dipole_tensor_at

#: D(r) (..., 3, 3) T/(A·m²) with B = D m, for offsets r = s − p (..., 3) m (the kernel's
#: :func:`core.magnetics.dipole_tensor_at`, under the name this module always gave it)
dipole_tensor = dipole_tensor_at


# --------------------------------------------------------------------------
# Field and Jacobian blocks (the kernel, vectorized over sensors and candidates)
# --------------------------------------------------------------------------


def field_and_jacobians(s: np.ndarray, p: np.ndarray, m: np.ndarray):
    """Dipole field and its derivatives at sensors ``s`` (n, 3) m.

    Returns ``(B, Jp, D)``: B (n, 3) T; Jp = ∂B/∂p (n, 3, 3) T/m (= −G);
    D = ∂B/∂m (n, 3, 3) T/(A·m²) (:func:`core.magnetics.dipole_jacobians_at`).
    """
    return dipole_jacobians_at(s - p, m)


def tangent_basis(u: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane ⟂ unit vector ``u``."""
    if abs(u[0]) < 0.9:
        e1 = np.array([1.0 - u[0] * u[0], -u[0] * u[1], -u[0] * u[2]])
    else:
        e1 = np.array([-u[1] * u[0], 1.0 - u[1] * u[1], -u[1] * u[2]])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([u[1] * e1[2] - u[2] * e1[1], u[2] * e1[0] - u[0] * e1[2],
                   u[0] * e1[1] - u[1] * e1[0]])
    out = np.empty((3, 2))
    out[:, 0] = e1
    out[:, 1] = e2
    return out


# --------------------------------------------------------------------------
# Problem definition and solution
# --------------------------------------------------------------------------


@dataclass
class Problem:
    """One frame's fitting problem (already background/actuator/calibration corrected).

    s        : (n, 3) m, positions of the used sensors
    b        : (n, 3) T, measured field of the capsule (+ nuisance)
    sigma    : (n,) T, per-sensor 1-σ (isotropic per sensor)
    b_act    : (n, 3) T or None, nominal actuator field (column of the actuator-scale nuisance)
    uniform  : estimate a uniform offset field (3 unknowns)
    m0       : nominal moment magnitude (A·m²)
    moment   : "free" (6-D) or "fixed" (5-D, |m| = m0)
    m_prior_rel : 1-σ relative prior on |m| for "free" (None: no prior)
    act_prior_rel : 1-σ prior on the actuator-scale error δ (None: no prior)
    """

    s: np.ndarray
    b: np.ndarray
    sigma: np.ndarray
    b_act: np.ndarray | None = None
    uniform: bool = False
    m0: float = 1.0
    moment: str = "free"
    m_prior_rel: float | None = None
    act_prior_rel: float | None = None
    _w: tuple | None = field(default=None, repr=False)  # cached per-problem constants

    @property
    def n_lin(self) -> int:
        return (3 if self.uniform else 0) + (1 if self.b_act is not None else 0)

    @property
    def n_params(self) -> int:
        return 3 + (3 if self.moment == "free" else 2) + self.n_lin


@dataclass
class Solution:
    """Result of :func:`solve`. ``cov`` is the inverse information matrix of (p, m, nuisance)
    with the moment block expressed for the 3-vector m (free) or the 2-D tangent (fixed)."""

    p: np.ndarray  # (3,) m
    m: np.ndarray  # (3,) A·m²
    lin: np.ndarray  # nuisance values: [b0 (3) T][δ_act]
    cost: float  # ½ Σ e² (whitened, incl. priors)
    chi2: float  # Σ e² over the sensors only
    dof: int
    iterations: int
    converged: bool
    cov: np.ndarray | None
    residual_rms_T: float  # RMS over the used sensor components (T), unweighted
    residual_T: np.ndarray | None = None  # (n, 3) data − model at the used sensors (T)


def _template(pr: Problem):
    """Per-problem constants: 1/σ, whitened data and actuator column, layout."""
    w = 1.0 / pr.sigma
    free = pr.moment == "free"
    nm = 3 if free else 2
    k = 3 + nm + pr.n_lin
    has_mp = free and bool(pr.m_prior_rel)
    has_ap = pr.b_act is not None and bool(pr.act_prior_rel)
    ba = None if pr.b_act is None else pr.b_act * w[:, None]
    bw = (pr.b * w[:, None]).reshape(-1)
    wI = w[:, None, None] * np.eye(3) if pr.uniform else None
    return w, bw, ba, wI, k, nm, has_mp, has_ap, int(has_mp) + int(has_ap)


def _assemble(pr: Problem, p, m, lin, E=None):
    """Whitened residual e (3n + priors) and Jacobian J = ∂model/∂x (3n + priors, k),
    with e = data − model (priors: pseudo-measurements 0 of (value − nominal)/sd)."""
    if pr._w is None:
        pr._w = _template(pr)
    w, bw, ba, wI, k, nm, has_mp, has_ap, n_pri = pr._w
    n = len(pr.s)
    J = np.empty((3 * n + n_pri, k))
    Jv = J[: 3 * n].reshape(n, 3, k)
    # the whitened dipole field w·B and w·∂B/∂p, w·∂B/∂(moment coordinates): m (free) or
    # the tangent step m0 E dx (fixed), copied into J (faster than a strided write)
    model_w, jp, jm = dipole_jacobians_at(pr.s - p, m, w, None if E is None else E * pr.m0)
    Jv[:, :, 0:3] = jp
    Jv[:, :, 3 : 3 + nm] = jm
    c = 3 + nm
    if wI is not None:
        Jv[:, :, c : c + 3] = wI
        model_w += w[:, None] * lin[0:3]
        c += 3
    if ba is not None:
        Jv[:, :, c] = ba
        model_w += lin[c - 3 - nm] * ba
    e = np.empty(3 * n + n_pri)
    e[: 3 * n] = bw - model_w.reshape(-1)
    if n_pri:
        J[3 * n :] = 0.0
    if has_mp and pr.m_prior_rel:
        norm_m = math.sqrt(m @ m)
        sd = pr.m_prior_rel * pr.m0
        e[3 * n] = -(norm_m - pr.m0) / sd
        J[3 * n, 3:6] = m / (norm_m * sd)
    if has_ap and pr.act_prior_rel:
        e[-1] = -lin[-1] / pr.act_prior_rel
        J[-1, k - 1] = 1.0 / pr.act_prior_rel
    return e, J, None


@dataclass(slots=True)
class _Iterate:
    """The current point of :func:`solve`: parameters, whitened residual and Jacobian there,
    the Gauss–Newton matrix H = JᵀJ, the damping λ, and H⁻¹ if the last step gave it."""

    p: np.ndarray  # (3,) m
    m: np.ndarray  # (3,) A·m²
    lin: np.ndarray  # nuisance values
    E: np.ndarray | None  # (3, 2) tangent basis of m̂ ("fixed" moment), else None
    e: np.ndarray
    J: np.ndarray
    H: np.ndarray
    cost: float
    lam: float = 1e-4
    cov: np.ndarray | None = None


def _start(pr: Problem, p0, m0_vec, lin0) -> _Iterate:
    """The first iterate at (p0, m0_vec) (|m| = m0 for a "fixed" moment)."""
    p = np.asarray(p0, dtype=float)  # never modified in place
    m = np.asarray(m0_vec, dtype=float)
    if pr.moment != "free":
        m = m * (pr.m0 / np.sqrt(m @ m))
    lin = np.zeros(pr.n_lin) if lin0 is None else np.asarray(lin0, dtype=float)
    E = None if pr.moment == "free" else tangent_basis(m / np.sqrt(m @ m))
    e, J, _ = _assemble(pr, p, m, lin, E)
    return _Iterate(p, m, lin, E, e, J, J.T @ J, 0.5 * (e @ e))


def _step_to(pr: Problem, it: _Iterate, dx: np.ndarray):
    """(p, m, lin) after the step dx from ``it`` (a "fixed" moment stays on its sphere)."""
    pn = it.p + dx[0:3]
    if it.E is None:
        return pn, it.m + dx[3:6], it.lin + dx[6:]
    u = it.m / pr.m0 + it.E @ dx[3:5]
    u /= np.sqrt(u @ u)
    return pn, pr.m0 * u, it.lin + dx[5:]


def _lm_iteration(
    pr: Problem, it: _Iterate, tol_step_m: float, tol_m2: float, tol_sigma: float
) -> tuple[bool, bool]:
    """One Levenberg–Marquardt iteration on ``it`` (updated in place): raise λ until a
    step lowers the cost (at most 8 tries). Returns (accepted, converged)."""
    free = it.E is None
    k = it.J.shape[1]
    g = it.J.T @ it.e  # e = data − model, J = ∂model/∂x → the step solves H dx = g
    dH = np.maximum(it.H.flat[:: k + 1], 1e-30)
    for _ in range(8):
        A = it.H.copy()
        A.flat[:: k + 1] += it.lam * dH
        try:
            Ainv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            it.lam *= 10.0
            continue
        dx = Ainv @ g
        dm = dx[3:6] if free else dx[3:5] * pr.m0
        if (dx[0:3] @ dx[0:3] < tol_step_m**2 and dm @ dm < tol_m2) or np.all(
            dx * dx * dH < tol_sigma**2
        ):
            # converged: take the last (tiny) step on the linearization
            it.p, it.m, it.lin = _step_to(pr, it, dx)
            it.e = it.e - it.J @ dx
            it.cost = 0.5 * (it.e @ it.e)
            it.cov = Ainv if it.lam <= 1e-3 else None  # ≈ H⁻¹ to ~λ (relative)
            return True, True
        pn, mn, ln = _step_to(pr, it, dx)
        En = None if free else tangent_basis(mn / pr.m0)
        en, Jn, _ = _assemble(pr, pn, mn, ln, En)
        cn = 0.5 * (en @ en)
        if math.isfinite(cn) and cn <= it.cost:
            rel = (it.cost - cn) / max(it.cost, 1e-300)
            it.p, it.m, it.lin, it.E, it.e, it.J, it.cost = pn, mn, ln, En, en, Jn, cn
            it.H = Jn.T @ Jn
            it.lam = max(it.lam / 5.0, 1e-9)
            return True, bool(rel < 1e-14)
        it.lam *= 6.0
    return False, False


def _solution(pr: Problem, p, m, lin, e, H, cov, cost: float, iterations: int,
              converged: bool, want_cov: bool) -> Solution:
    """The :class:`Solution` at the final point (χ², covariance, unweighted residual):
    whitened residual ``e``, Gauss–Newton matrix ``H`` there, ``cov`` ≈ H⁻¹ if the last
    step gave it (else None: inverted here if wanted)."""
    n3 = 3 * len(pr.s)
    es = e[:n3]
    if not want_cov:
        cov = None
    elif cov is None:
        try:
            cov = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            cov = None
    resid = es.reshape(-1, 3) * pr.sigma[:, None]
    return Solution(
        p=p,
        m=m,
        lin=lin,
        cost=float(cost),
        chi2=float(es @ es),
        dof=max(n3 - H.shape[0], 1),
        iterations=iterations,
        converged=bool(converged),
        cov=cov,
        residual_rms_T=math.sqrt(np.einsum("ij,ij->", resid, resid) / n3),
        residual_T=resid,
    )


def solve(
    pr: Problem,
    p0,
    m0_vec,
    lin0=None,
    max_iter: int = 20,
    tol_step_m: float = 1e-6,
    tol_moment_rel: float = 1e-5,
    tol_sigma: float = 0.1,
    want_cov: bool = True,
    kernel: str = "default",
) -> Solution:
    """Levenberg–Marquardt from (p0, m0_vec) with the analytic Jacobian.

    ``m0_vec`` is the starting moment vector (A·m²); for ``moment="fixed"`` only its
    direction is used and |m| = ``pr.m0``. Converged when a Gauss–Newton step moves
    the position by less than ``tol_step_m`` and the moment by less than
    ``tol_moment_rel``·m0, or every parameter by less than ``tol_sigma`` times its
    (conditional) standard deviation 1/√H_jj — far below the statistical error; that
    last step is taken on the linearization. At most ``max_iter`` iterations.

    ``kernel``: "default" runs the compiled iterations (:mod:`.compiled`) where numba is
    available and ``RRMA_KERNEL`` is not "numpy", else this module's numpy reference;
    "numpy" always the reference.
    """
    if kernel not in ("default", "numpy"):
        raise ValueError(f"kernel must be 'default' or 'numpy', got {kernel!r}")
    tol_m2 = (tol_moment_rel * pr.m0) ** 2
    if kernels.KERNEL == "numba" and kernel != "numpy":
        if pr._w is None:
            pr._w = _template(pr)
        p, m, lin, e, H, cov, cost, n_iter, converged = compiled.lm_solve(
            pr, pr._w, p0, m0_vec, lin0, max_iter, tol_step_m, tol_m2, tol_sigma)
        return _solution(pr, p, m, lin, e, H, cov, cost, n_iter, converged, want_cov)
    it = _start(pr, p0, m0_vec, lin0)
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007
        accepted, converged = _lm_iteration(pr, it, tol_step_m, tol_m2, tol_sigma)
        if converged:
            break
        if not accepted:  # no descent direction left: a minimum to working precision
            converged = True
            break
    return _solution(pr, it.p, it.m, it.lin, it.e, it.H, it.cov, it.cost, n_iter, converged,
                     want_cov)


@kernels.on_warm_up
def _warm_up_fit() -> None:
    """Compile (or load from the cache) the compiled fit for every layout the localizer
    uses (:func:`core.compiled.warm_up` calls it, outside any control tick)."""
    g = np.linspace(0.0, 0.42, 8)
    s = np.array([[x, y, 0.0] for x in g for y in g[:3]])
    b = np.full((len(s), 3), 1e-6)
    for free, uniform, act in ((False, True, True), (True, True, True), (False, False, False),
                               (True, False, False)):
        pr = Problem(s=s, b=b, sigma=np.full(len(s), 1e-6), b_act=b if act else None,
                     uniform=uniform, m0=0.9, moment="free" if free else "fixed",
                     m_prior_rel=0.05 if free else None,
                     act_prior_rel=0.02 if act else None)
        solve(pr, np.array([0.2, 0.1, 0.1]), np.array([0.9, 0.0, 0.0]), max_iter=2)


def fisher_information(pr: Problem, p, m, lin=None) -> np.ndarray:
    """Information matrix JᵀJ of the whitened problem at (p, m) (Cramér–Rao: its inverse)."""
    m = np.asarray(m, dtype=float)
    lin = np.zeros(pr.n_lin) if lin is None else np.asarray(lin, dtype=float)
    E = tangent_basis(m / np.sqrt(m @ m)) if pr.moment == "fixed" else None
    _, J, _ = _assemble(pr, np.asarray(p, dtype=float), m, lin, E)
    return J.T @ J


def linear_moment_scan(pr: Problem, candidates: np.ndarray, chunk: int = 512):
    """For each candidate position (C, 3): best linear (m, nuisance) and the whitened cost.

    The field is linear in m and in the nuisance terms at fixed position, so each
    candidate costs one small weighted least-squares solve (vectorized over candidates).
    Returns (cost (C,), m (C, 3)).
    """
    w = 1.0 / pr.sigma
    bw = (pr.b * w[:, None]).reshape(-1)
    n = len(pr.s)
    nl = 3 + pr.n_lin
    costs = np.empty(len(candidates))
    moms = np.empty((len(candidates), 3))
    extra = []
    if pr.uniform:
        extra.append(np.broadcast_to(np.eye(3), (n, 3, 3)))
    if pr.b_act is not None:
        extra.append(pr.b_act[:, :, None])
    for a in range(0, len(candidates), chunk):
        c = candidates[a : a + chunk]
        r = pr.s[None, :, :] - c[:, None, :]
        D = dipole_tensor(r)  # (C, n, 3, 3)
        cols = [D] + [np.broadcast_to(x, (len(c),) + x.shape) for x in extra]
        A = np.concatenate(cols, axis=-1) * w[None, :, None, None]
        A = A.reshape(len(c), 3 * n, nl)
        H = np.einsum("cki,ckj->cij", A, A)
        g = np.einsum("cki,k->ci", A, bw)
        H += np.eye(nl) * (1e-12 * np.trace(H, axis1=1, axis2=2)[:, None, None] + 1e-300)
        x = np.linalg.solve(H, g[..., None])[..., 0]
        costs[a : a + chunk] = 0.5 * (bw @ bw - np.einsum("ci,ci->c", g, x))
        moms[a : a + chunk] = x[:, 0:3]
    return costs, moms
