"""The frame fit of :func:`core.localization.model.solve`, compiled (numba).

The same Levenberg–Marquardt, term for term, as the numpy reference in
:mod:`core.localization.model` (``_start``, ``_assemble``, ``_lm_iteration``,
``_step_to``): the whitened point-dipole field and its analytic Jacobian at every sensor
(written out per sensor, :mod:`core.magnetics`' formulas), the nuisance columns (uniform
field, actuator scale), the priors as pseudo-measurements, the damping schedule, the
convergence tests. What differs is only where the floating-point sums are taken (loops
here, BLAS there): tests/test_compiled.py holds the two to rounding on random
problems of every layout.

Why compiled: the fit of 80 sensors is ≈ 40 numpy calls on (80, 3, 3) arrays per
iteration, each a few µs of call overhead around ≈ 0.1 µs of arithmetic; the loop
written out costs ≈ 2 µs per assembly instead of ≈ 34 µs, a whole fit ≈ 26 µs instead of
≈ 130 µs (``rrma-bench magnetics`` measures both; docs/simulation.md "Performance").

``RRMA_KERNEL=numpy`` in the environment selects the numpy reference everywhere (no
compilation); so does a machine where numba does not import (:mod:`core.compiled`).
The first process on a fresh checkout compiles it (≈ 5 s), every later one loads it from
``__pycache__`` (≈ 0.2 s); :func:`core.compiled.warm_up` does either outside any control
tick (the localizer's constructor and the offload workers call it; the layouts are
:func:`core.localization.model._warm_up_fit`).
"""

from __future__ import annotations

import math

import numpy as np

from core.compiled import njit
from core.magnetics import MU0_OVER_4PI


@njit
def _tangent(u, out):
    """(3, 2) orthonormal basis of the plane ⟂ unit ``u`` into ``out`` (model.tangent_basis)."""
    if abs(u[0]) < 0.9:
        a0, a1, a2 = 1.0 - u[0] * u[0], -u[0] * u[1], -u[0] * u[2]
    else:
        a0, a1, a2 = -u[1] * u[0], 1.0 - u[1] * u[1], -u[1] * u[2]
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    a0 /= n
    a1 /= n
    a2 /= n
    out[0, 0], out[1, 0], out[2, 0] = a0, a1, a2
    out[0, 1] = u[1] * a2 - u[2] * a1
    out[1, 1] = u[2] * a0 - u[0] * a2
    out[2, 1] = u[0] * a1 - u[1] * a0

@njit
def _assemble(s, bw, w, ba, use_ba, uniform, free, m0, mp_sd, ap, p, m, lin, E, e, J):
    """Whitened residual e = data − model and Jacobian J = ∂model/∂x (model._assemble),
    in place. Returns ½ eᵀe."""
    n = s.shape[0]
    k = J.shape[1]
    nm = 3 if free else 2
    c_u = 3 + nm
    c_a = c_u + (3 if uniform else 0)
    ia = 3 if uniform else 0
    k3c = MU0_OVER_4PI
    cost = 0.0
    for i in range(n):
        rx = s[i, 0] - p[0]
        ry = s[i, 1] - p[1]
        rz = s[i, 2] - p[2]
        ir = 1.0 / math.sqrt(rx * rx + ry * ry + rz * rz)
        k3 = w[i] * (k3c * ir * ir * ir)
        ux, uy, uz = rx * ir, ry * ir, rz * ir
        mu = ux * m[0] + uy * m[1] + uz * m[2]
        c = -3.0 * k3 * ir
        ax = c * (m[0] - 2.5 * mu * ux)
        ay = c * (m[1] - 2.5 * mu * uy)
        az = c * (m[2] - 2.5 * mu * uz)
        cm = c * mu
        r0, r1, r2 = 3 * i, 3 * i + 1, 3 * i + 2
        # ∂B/∂p = −G = u aᵀ + a uᵀ + c (m·u) I
        J[r0, 0] = 2.0 * ux * ax + cm
        J[r0, 1] = ux * ay + ax * uy
        J[r0, 2] = ux * az + ax * uz
        J[r1, 0] = uy * ax + ay * ux
        J[r1, 1] = 2.0 * uy * ay + cm
        J[r1, 2] = uy * az + ay * uz
        J[r2, 0] = uz * ax + az * ux
        J[r2, 1] = uz * ay + az * uy
        J[r2, 2] = 2.0 * uz * az + cm
        if free:  # D = k3 (3 u uᵀ − I)
            t = 3.0 * k3
            J[r0, 3] = t * ux * ux - k3
            J[r0, 4] = t * ux * uy
            J[r0, 5] = t * ux * uz
            J[r1, 3] = t * uy * ux
            J[r1, 4] = t * uy * uy - k3
            J[r1, 5] = t * uy * uz
            J[r2, 3] = t * uz * ux
            J[r2, 4] = t * uz * uy
            J[r2, 5] = t * uz * uz - k3
        else:  # D E m0 = k3 (3 u (uᵀ E m0) − E m0)
            for q in range(2):
                e0, e1, e2 = E[0, q] * m0, E[1, q] * m0, E[2, q] * m0
                ue = 3.0 * k3 * (ux * e0 + uy * e1 + uz * e2)
                J[r0, 3 + q] = ux * ue - k3 * e0
                J[r1, 3 + q] = uy * ue - k3 * e1
                J[r2, 3 + q] = uz * ue - k3 * e2
        bx = k3 * (3.0 * mu * ux - m[0])
        by = k3 * (3.0 * mu * uy - m[1])
        bz = k3 * (3.0 * mu * uz - m[2])
        if uniform:
            wi = w[i]
            J[r0, c_u], J[r0, c_u + 1], J[r0, c_u + 2] = wi, 0.0, 0.0
            J[r1, c_u], J[r1, c_u + 1], J[r1, c_u + 2] = 0.0, wi, 0.0
            J[r2, c_u], J[r2, c_u + 1], J[r2, c_u + 2] = 0.0, 0.0, wi
            bx += wi * lin[0]
            by += wi * lin[1]
            bz += wi * lin[2]
        if use_ba:
            J[r0, c_a] = ba[i, 0]
            J[r1, c_a] = ba[i, 1]
            J[r2, c_a] = ba[i, 2]
            bx += lin[ia] * ba[i, 0]
            by += lin[ia] * ba[i, 1]
            bz += lin[ia] * ba[i, 2]
        ex = bw[r0] - bx
        ey = bw[r1] - by
        ez = bw[r2] - bz
        e[r0], e[r1], e[r2] = ex, ey, ez
        cost += ex * ex + ey * ey + ez * ez
    row = 3 * n
    if mp_sd > 0.0:
        for j in range(k):
            J[row, j] = 0.0
        nrm = math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
        e[row] = -(nrm - m0) / mp_sd
        J[row, 3] = m[0] / (nrm * mp_sd)
        J[row, 4] = m[1] / (nrm * mp_sd)
        J[row, 5] = m[2] / (nrm * mp_sd)
        cost += e[row] * e[row]
        row += 1
    if ap > 0.0:
        for j in range(k):
            J[row, j] = 0.0
        e[row] = -lin[ia] / ap
        J[row, k - 1] = 1.0 / ap
        cost += e[row] * e[row]
    return 0.5 * cost

@njit
def _gram(J, out):
    """out = JᵀJ (symmetric)."""
    rows, k = J.shape
    for a in range(k):
        for b in range(a, k):
            acc = 0.0
            for r in range(rows):
                acc += J[r, a] * J[r, b]
            out[a, b] = acc
            out[b, a] = acc

@njit
def _inverse(A, out, work):
    """out = A⁻¹ by Gauss–Jordan with partial pivoting (numpy.linalg.inv's LU: singular
    only at an exact zero pivot). Returns False when singular. ``work`` (k, k) scratch."""
    k = A.shape[0]
    for i in range(k):
        for j in range(k):
            work[i, j] = A[i, j]
            out[i, j] = 1.0 if i == j else 0.0
    for col in range(k):
        piv = col
        big = abs(work[col, col])
        for r in range(col + 1, k):
            v = abs(work[r, col])
            if v > big:
                big, piv = v, r
        if not big > 0.0:
            return False
        if piv != col:
            for j in range(k):
                work[col, j], work[piv, j] = work[piv, j], work[col, j]
                out[col, j], out[piv, j] = out[piv, j], out[col, j]
        inv_p = 1.0 / work[col, col]
        for j in range(k):
            work[col, j] *= inv_p
            out[col, j] *= inv_p
        for r in range(k):
            if r != col:
                f = work[r, col]
                if f != 0.0:
                    for j in range(k):
                        work[r, j] -= f * work[col, j]
                        out[r, j] -= f * out[col, j]
    for i in range(k):
        for j in range(k):
            if not math.isfinite(out[i, j]):
                return False
    return True

@njit
def _step_to(free, m0, p, m, lin, E, dx, pn, mn, ln):
    """(p, m, lin) after the step dx (model._step_to), into (pn, mn, ln)."""
    for j in range(3):
        pn[j] = p[j] + dx[j]
    nl = lin.shape[0]
    if free:
        for j in range(3):
            mn[j] = m[j] + dx[3 + j]
        for j in range(nl):
            ln[j] = lin[j] + dx[6 + j]
        return
    u0 = m[0] / m0 + E[0, 0] * dx[3] + E[0, 1] * dx[4]
    u1 = m[1] / m0 + E[1, 0] * dx[3] + E[1, 1] * dx[4]
    u2 = m[2] / m0 + E[2, 0] * dx[3] + E[2, 1] * dx[4]
    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    mn[0], mn[1], mn[2] = m0 * (u0 / nu), m0 * (u1 / nu), m0 * (u2 / nu)
    for j in range(nl):
        ln[j] = lin[j] + dx[5 + j]

@njit
def _lm_solve(s, bw, w, ba, use_ba, uniform, free, m0, mp_sd, ap, p0, mv0, lin0,
              n_pri, max_iter, tol_step_m, tol_m2, tol_sigma):
    """model.solve's iterations. Returns (p, m, lin, e, H, cov, has_cov, cost,
    iterations, converged)."""
    n = s.shape[0]
    nm = 3 if free else 2
    nl = lin0.shape[0]
    k = 3 + nm + nl
    rows = 3 * n + n_pri
    p = p0.copy()
    m = mv0.copy()
    if not free:
        nrm = math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
        for j in range(3):
            m[j] = m[j] * (m0 / nrm)
    lin = lin0.copy()
    E = np.zeros((3, 2))
    u = np.empty(3)
    if not free:
        nrm = math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
        for j in range(3):
            u[j] = m[j] / nrm
        _tangent(u, E)
    e = np.empty(rows)
    J = np.empty((rows, k))
    cost = _assemble(s, bw, w, ba, use_ba, uniform, free, m0, mp_sd, ap, p, m, lin, E,
                     e, J)
    H = np.empty((k, k))
    _gram(J, H)
    # scratch of the trial points
    en = np.empty(rows)
    Jn = np.empty((rows, k))
    En = np.zeros((3, 2))
    pn = np.empty(3)
    mn = np.empty(3)
    ln = np.empty(nl)
    A = np.empty((k, k))
    Ainv = np.empty((k, k))
    work = np.empty((k, k))
    cov = np.empty((k, k))
    has_cov = False
    g = np.empty(k)
    dH = np.empty(k)
    dx = np.empty(k)
    lam = 1e-4
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007
        # --- one LM iteration (model._lm_iteration) ---
        for a in range(k):
            acc = 0.0
            for r in range(rows):
                acc += J[r, a] * e[r]
            g[a] = acc
            dH[a] = max(H[a, a], 1e-30)
        accepted = False
        done = False
        for _ in range(8):
            for a in range(k):
                for b in range(k):
                    A[a, b] = H[a, b]
                A[a, a] += lam * dH[a]
            if not _inverse(A, Ainv, work):
                lam *= 10.0
                continue
            for a in range(k):
                acc = 0.0
                for b in range(k):
                    acc += Ainv[a, b] * g[b]
                dx[a] = acc
            dp2 = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2]
            if free:
                dm2 = dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5]
            else:
                dm2 = (dx[3] * dx[3] + dx[4] * dx[4]) * (m0 * m0)
            small = dp2 < tol_step_m * tol_step_m and dm2 < tol_m2
            if not small:
                small = True
                for a in range(k):
                    if not dx[a] * dx[a] * dH[a] < tol_sigma * tol_sigma:
                        small = False
                        break
            if small:  # converged: the last (tiny) step on the linearization
                _step_to(free, m0, p, m, lin, E, dx, pn, mn, ln)
                p[:] = pn
                m[:] = mn
                lin[:] = ln
                cost = 0.0
                for r in range(rows):
                    acc = 0.0
                    for a in range(k):
                        acc += J[r, a] * dx[a]
                    e[r] -= acc
                    cost += e[r] * e[r]
                cost *= 0.5
                has_cov = lam <= 1e-3
                if has_cov:
                    cov[:, :] = Ainv
                accepted = True
                done = True
                break
            _step_to(free, m0, p, m, lin, E, dx, pn, mn, ln)
            if not free:
                for j in range(3):
                    u[j] = mn[j] / m0
                _tangent(u, En)
            cn = _assemble(s, bw, w, ba, use_ba, uniform, free, m0, mp_sd, ap, pn, mn,
                           ln, En, en, Jn)
            if math.isfinite(cn) and cn <= cost:
                rel = (cost - cn) / max(cost, 1e-300)
                p[:] = pn
                m[:] = mn
                lin[:] = ln
                E[:, :] = En
                e, en = en, e
                J, Jn = Jn, J
                cost = cn
                _gram(J, H)
                lam = max(lam / 5.0, 1e-9)
                has_cov = False
                accepted = True
                done = rel < 1e-14
                break
            lam *= 6.0
        # --- the solve's loop (model.solve) ---
        if done:
            converged = True
            break
        if not accepted:  # no descent direction left: a minimum to working precision
            converged = True
            break
    return p, m, lin, e, H, cov, has_cov, cost, n_iter, converged


def lm_solve(pr, template, p0, m0_vec, lin0, max_iter, tol_step_m, tol_m2, tol_sigma):
    """The compiled iterations for the :class:`~core.localization.model.Problem` ``pr``
    and its per-problem constants ``template`` (``model._template``: 1/σ, whitened data
    and actuator column, the priors' layout): (p, m, lin, e, H, cov or None, cost,
    iterations, converged)."""
    w, bw, ba, _wI, _k, _nm, has_mp, has_ap, n_pri = template
    use_ba = ba is not None
    free = pr.moment == "free"
    mp_sd = float(pr.m_prior_rel * pr.m0) if has_mp else 0.0
    ap = float(pr.act_prior_rel) if has_ap else 0.0
    lin = np.zeros(pr.n_lin) if lin0 is None else np.asarray(lin0, dtype=float)
    p, m, ln, e, H, cov, has_cov, cost, it, conv = _lm_solve(
        np.ascontiguousarray(pr.s, dtype=float), bw, w,
        np.ascontiguousarray(ba) if use_ba else _NO_BA, use_ba,
        bool(pr.uniform), free, float(pr.m0), mp_sd, ap,
        np.asarray(p0, dtype=float).reshape(3).copy(),
        np.asarray(m0_vec, dtype=float).reshape(3).copy(), lin.reshape(-1).copy(),
        n_pri, int(max_iter), float(tol_step_m), float(tol_m2), float(tol_sigma))
    return p, m, ln, e, H, (cov if has_cov else None), float(cost), int(it), bool(conv)


_NO_BA = np.zeros((1, 3))
