"""A primal active-set method for the condensed tracking QP with exact-penalty outputs.

The QP of :class:`~softrom.runtime.scp.TrackingQP` with its slacks eliminated::

    min  0.5 w' P w + g' w + rho * sum_i dist(E_i w, [lo_i, hi_i])
    s.t. w_lo <= w <= w_hi

with P (n, n) positive definite (the input weight makes it so), E (r, n) the tracked outputs'
rows and the l1 distance the exact penalty of the softened output box (the slack of row i
is that distance). The objective is piecewise quadratic: each row is below its box, inside
it, or above it, and on each piece the penalty is linear. The method keeps a working set of
variables fixed at a bound and of rows pinned at a kink of the penalty (``E_i w = lo_i`` or
``hi_i``); each iteration solves the equality-constrained QP of the current piece on it,
steps until a bound or a kink blocks (which joins the working set), and at a stationary
point releases the constraint whose multiplier has the wrong sign (a bound) or lies outside
the penalty's subdifferential at its kink (a row: [-rho, 0] at lo, [0, rho] at hi). Every
iterate is feasible (only the bounds are hard), so any start works; a start at the last
solution with its bounds fixed takes a few iterations.

At these sizes (tens of variables, a few rows) the whole solve is one compiled call: no
set-up, no factorisation kept between calls, so a new Hessian costs nothing extra.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["ACTIVE_SET_STATUS", "solve_penalty_box_qp", "solve_with_slacks"]

#: The exit flags of :func:`solve_penalty_box_qp`.
ACTIVE_SET_STATUS = {1: "optimal", -1: "iteration limit", -2: "singular working set",
                     -3: "not finite"}


@nb.njit(cache=True, nogil=True)
def _cholesky(K: np.ndarray, size: int) -> bool:  # pragma: no cover - compiled
    """The lower Cholesky factor of ``K[:size, :size]`` in place (its lower triangle);
    ``False`` when it is not numerically positive definite."""
    for j in range(size):
        d = K[j, j]
        for k in range(j):
            d -= K[j, k] * K[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        K[j, j] = d
        for i in range(j + 1, size):
            v = K[i, j]
            for k in range(j):
                v -= K[i, k] * K[j, k]
            K[i, j] = v / d
    return True


@nb.njit(cache=True, nogil=True)
def _cho_solve(L: np.ndarray, size: int, b: np.ndarray) -> None:  # pragma: no cover
    """``b[:size]`` overwritten by the solution of L L' x = b, L from :func:`_cholesky`."""
    for i in range(size):
        v = b[i]
        for k in range(i):
            v -= L[i, k] * b[k]
        b[i] = v / L[i, i]
    for i in range(size - 1, -1, -1):
        v = b[i]
        for k in range(i + 1, size):
            v -= L[k, i] * b[k]
        b[i] = v / L[i, i]


@nb.njit(cache=True, nogil=True)
def _rows_dot(E: np.ndarray, x: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """E x, in plain loops (no BLAS call at this size)."""
    out = np.zeros(E.shape[0])
    for i in range(E.shape[0]):
        v = 0.0
        for j in range(E.shape[1]):
            v += E[i, j] * x[j]
        out[i] = v
    return out


@nb.njit(cache=True, nogil=True)
def solve_penalty_box_qp(P: np.ndarray, g: np.ndarray, E: np.ndarray, lo: np.ndarray,
                         hi: np.ndarray, rho: float, w_lo: np.ndarray, w_hi: np.ndarray,
                         w: np.ndarray, max_iter: int) -> tuple[int, int]:  # pragma: no cover
    """Solve the QP above from the start ``w`` (n,), in place.

    Parameters
    ----------
    P : ndarray, shape (n, n)
        Hessian, symmetric positive definite.
    g : ndarray, shape (n,)
    E : ndarray, shape (r, n)
        Penalised rows.
    lo, hi : ndarray, shape (r,)
        Their box; ``-inf`` / ``inf``: no penalty on that side.
    rho : float
        Penalty per unit of a row's distance to its box (> 0).
    w_lo, w_hi : ndarray, shape (n,)
        Bounds of the variables, ``w_lo <= w_hi``.
    w : ndarray, shape (n,)
        The start (clipped to the bounds first); on return the solution.
    max_iter : int
        Working-set changes at most.

    Returns
    -------
    (int, int)
        Exit flag (:data:`ACTIVE_SET_STATUS`: 1 optimal) and iterations.
    """
    n, r = P.shape[0], E.shape[0]
    fixed = np.zeros(n, np.int64)       # -1 at w_lo, +1 at w_hi, 0 free
    piece = np.zeros(r, np.int64)       # -1 below lo, +1 above hi, 0 inside
    pinned = np.zeros(r, np.int64)      # -1 at lo, +1 at hi, 0 not pinned
    for j in range(n):
        if w[j] <= w_lo[j]:
            w[j] = w_lo[j]
            fixed[j] = -1
        elif w[j] >= w_hi[j]:
            w[j] = w_hi[j]
            fixed[j] = 1
    z = _rows_dot(E, w)
    for i in range(r):
        piece[i] = -1 if z[i] < lo[i] else (1 if z[i] > hi[i] else 0)
    free = np.empty(n, np.int64)
    rows = np.empty(r, np.int64)
    p = np.zeros(n)
    L, S = np.zeros((n, n)), np.zeros((r, r))
    Y = np.zeros((r, n))
    y0, mu, sol = np.zeros(n), np.zeros(r), np.zeros(n + r)
    scale = 1.0
    for j in range(n):
        scale = max(scale, abs(g[j]))
    scale = max(scale, rho)
    # After a full step the iterate is the working set's minimiser: the next step is only
    # round-off, which near an ill-conditioned P can stay above any fixed threshold
    at_minimum = False
    for it in range(max_iter):
        # The smooth model of the current piece: gradient P w + g + rho * (sum of the rows
        # above minus the rows below), the pinned rows' penalty left to their multipliers.
        grad = g.copy()
        for a in range(n):
            v = 0.0
            for b in range(n):
                v += P[a, b] * w[b]
            grad[a] += v
        for i in range(r):
            if pinned[i] == 0 and piece[i] != 0:
                for j in range(n):
                    grad[j] += (rho * piece[i]) * E[i, j]
        nf = 0
        for j in range(n):
            if fixed[j] == 0:
                free[nf] = j
                nf += 1
        nr = 0
        for i in range(r):
            if pinned[i] != 0:
                rows[nr] = i
                nr += 1
        # The step on the working set: p = y0 - Y mu with L L' = P_FF, y0 = -P_FF^-1 grad_F,
        # Y = P_FF^-1 E_RF', and the pinned rows' multipliers mu from the Schur complement
        # S = E_RF Y (positive definite while the working set is independent).
        for a in range(nf):
            for b in range(a + 1):
                L[a, b] = P[free[a], free[b]]
            y0[a] = -grad[free[a]]
        if not _cholesky(L, nf):
            return -2, it
        _cho_solve(L, nf, y0)
        for c in range(nr):
            for a in range(nf):
                Y[c, a] = E[rows[c], free[a]]
            _cho_solve(L, nf, Y[c])
        for c in range(nr):
            for d in range(c + 1):
                v = 0.0
                for a in range(nf):
                    v += E[rows[c], free[a]] * Y[d, a]
                S[c, d] = v
            v = 0.0
            for a in range(nf):
                v += E[rows[c], free[a]] * y0[a]
            mu[c] = v
        if not _cholesky(S, nr):
            return -2, it
        _cho_solve(S, nr, mu)
        for a in range(nf):
            v = y0[a]
            for c in range(nr):
                v -= Y[c, a] * mu[c]
            sol[a] = v
        for c in range(nr):
            sol[nf + c] = mu[c]
        for a in range(nf + nr):
            if not np.isfinite(sol[a]):
                return -3, it
        p[:] = 0.0
        step_norm, w_norm = 0.0, 1.0
        for a in range(nf):
            p[free[a]] = sol[a]
            step_norm = max(step_norm, abs(sol[a]))
        for j in range(n):
            w_norm = max(w_norm, abs(w[j]))
        if at_minimum or step_norm <= 1e-13 * w_norm:
            at_minimum = False
            # Stationary on the working set: is every multiplier where it must be?
            total = grad.copy()
            for c in range(nr):
                for j in range(n):
                    total[j] += sol[nf + c] * E[rows[c], j]
            worst, kind, index = 1e-10 * scale, 0, -1
            for j in range(n):
                # A fixed variable's gradient must point out of the box (its bound's
                # multiplier >= 0): >= 0 at w_lo, <= 0 at w_hi.
                v = total[j] * fixed[j]
                if fixed[j] != 0 and v > worst:
                    worst, kind, index = v, 0, j
            for c in range(nr):
                i, m_i = rows[c], sol[nf + c]
                # The subdifferential of the penalty at the kink: [-rho, 0] at lo, [0, rho]
                # at hi.
                if pinned[i] < 0:
                    low, high = -rho, 0.0
                else:
                    low, high = 0.0, rho
                if m_i - high > worst:
                    worst, kind, index = m_i - high, 1, i
                if low - m_i > worst:
                    worst, kind, index = low - m_i, 2, i
            if index < 0:
                return 1, it
            if kind == 0:
                fixed[index] = 0
            else:
                i = index
                # Released to the side its multiplier asks for: past the kink (the
                # penalised side) or back inside the box.
                if pinned[i] < 0:
                    piece[i] = 0 if kind == 1 else -1
                else:
                    piece[i] = 1 if kind == 1 else 0
                pinned[i] = 0
            continue
        # A step along p, as far as 1 or the first bound or kink in the way.
        alpha, kind, index, side = 1.0, -1, -1, 0
        for a in range(nf):
            j = free[a]
            if p[j] < 0.0:
                t = (w_lo[j] - w[j]) / p[j]
                if t < alpha:
                    alpha, kind, index, side = t, 0, j, -1
            elif p[j] > 0.0:
                t = (w_hi[j] - w[j]) / p[j]
                if t < alpha:
                    alpha, kind, index, side = t, 0, j, 1
        dz = _rows_dot(E, p)
        z = _rows_dot(E, w)
        for i in range(r):
            if pinned[i] != 0 or dz[i] == 0.0:
                continue
            # The kinks ahead of the row on its way.
            if dz[i] < 0.0:
                if piece[i] == 1:
                    t, k = (hi[i] - z[i]) / dz[i], 1
                elif piece[i] == 0:
                    t, k = (lo[i] - z[i]) / dz[i], -1
                else:
                    continue
            else:
                if piece[i] == -1:
                    t, k = (lo[i] - z[i]) / dz[i], -1
                elif piece[i] == 0:
                    t, k = (hi[i] - z[i]) / dz[i], 1
                else:
                    continue
            if t < alpha:
                alpha, kind, index, side = max(t, 0.0), 1, i, k
        for j in range(n):
            w[j] += alpha * p[j]
        at_minimum = kind < 0
        if kind == 0:
            fixed[index] = side
            w[index] = w_lo[index] if side < 0 else w_hi[index]
        elif kind == 1:
            pinned[index] = side
    return -1, max_iter


@nb.njit(cache=True, nogil=True)
def solve_with_slacks(P: np.ndarray, g: np.ndarray, E: np.ndarray, lo: np.ndarray,
                      hi: np.ndarray, rho: float, w_lo: np.ndarray, w_hi: np.ndarray,
                      x: np.ndarray, max_iter: int) -> tuple[int, int]:  # pragma: no cover
    """:func:`solve_penalty_box_qp` on ``x[:nu]`` (the start, then the solution), the slacks
    ``x[nu:]`` (each row's distance to its box) filled in. (Here, beside its callee: numba's
    on-disk cache of a compiled function is renewed when its own file changes, not when a
    function it calls from another file does.)"""
    nu = P.shape[0]
    w = x[:nu]
    flag, iterations = solve_penalty_box_qp(P, g, E, lo, hi, rho, w_lo, w_hi, w, max_iter)
    for i in range(E.shape[0]):
        z = 0.0
        for j in range(nu):
            z += E[i, j] * w[j]
        x[nu + i] = max(lo[i] - z, z - hi[i], 0.0)
    return flag, iterations
