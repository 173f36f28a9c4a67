"""Linear solves of the step matrix A = (1 + hα) M + h(h + β) K_n (fem.md §6).

A changes little from one step to the next, so a sparse LU factorisation of an earlier step
matrix is an excellent preconditioner for conjugate gradients on the current one (A is
symmetric positive definite). Convergence is checked on the preconditioned residual, which
approximates the error itself because the preconditioner is close to A⁻¹.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu


def factorize(a: sp.csc_matrix):
    """Sparse LU of a symmetric positive definite matrix (symmetric ordering, no pivoting).

    SuperLU's symmetric mode with the minimum-degree ordering of A + Aᵀ and a zero pivot
    threshold keeps the diagonal pivots, which is stable for SPD matrices and about half
    the fill of the default column ordering.
    """
    return splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True})


#: Factorisation time over its flop count relative to a triangular solve's, measured on the
#: paper's Diamond (SuperLU: 24 ms factorisation ≈ 26 solves of 0.93 ms, flop ratio 34.9).
FACTOR_EFFICIENCY = 0.75


class StepSolver:
    """Solves A x = b for a sequence of SPD matrices on one fixed CSR pattern.

    Parameters
    ----------
    indptr, indices : ndarray
        The CSR pattern shared by every matrix (sorted column indices).
    mode
        ``"direct"``: factorise every matrix. ``"reuse"``: conjugate gradients preconditioned
        by the LU of an earlier matrix.
    tolerance
        Bound on the relative error ‖x − A⁻¹b‖ / ‖A⁻¹b‖ of every solve (reuse mode).
    max_iter
        PCG iterations after which a solve falls back to a fresh factorisation.

    Notes
    -----
    When to refactorise is decided by cost: the factorisation is shared by the solves that
    reuse it, and PCG gets dearer as A drifts away from the factorised matrix. The solver
    refactorises as soon as the last solve cost more than the average cost per solve since
    the last factorisation (factorisation included), which is where the average stops
    decreasing. Costs are counted, not timed, so that results do not depend on the machine's
    load: one unit is one application of the factorisation (two triangular solves), and a
    factorisation costs :data:`FACTOR_EFFICIENCY` · Σ_j c_j² / (2 nnz(L)) units, c_j the
    column counts of L (its flops over a solve's, discounted because the supernodal
    factorisation runs at a higher flop rate than the triangular solves). A solve right after
    a factorisation is the direct solve itself.

    Attributes
    ----------
    stats : dict
        ``solves``, ``factorizations``, ``iterations`` (preconditioner applications in PCG),
        ``fallbacks``, ``factor_s``, ``pcg_s`` (seconds).
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, *, mode: str = "reuse",
                 tolerance: float = 1e-9, max_iter: int = 30) -> None:
        if mode not in ("reuse", "direct"):
            raise ValueError(f"solver mode must be 'reuse' or 'direct', got {mode!r}")
        if not 0 < tolerance < 1:
            raise ValueError(f"solver tolerance must be in (0, 1), got {tolerance}")
        self.indptr = indptr
        self.indices = indices
        self.n = len(indptr) - 1
        self.mode = mode
        self.tolerance = tolerance
        self.max_iter = max_iter
        self._lu = None
        self._refactor = True
        self._since_cost = 0.0     # factorisation + solves since the last factorisation, units
        self._since_solves = 0
        self.factor_units: float | None = None
        self.stats = {"solves": 0, "factorizations": 0, "iterations": 0, "fallbacks": 0,
                      "factor_s": 0.0, "pcg_s": 0.0}

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """The CSR matrix with this pattern and the given data (no copy)."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def _factor(self, data: np.ndarray) -> None:
        t0 = time.perf_counter()
        # A is symmetric, so its CSR arrays are also the CSC arrays of the same matrix.
        csc = sp.csc_matrix((data.copy(), self.indices, self.indptr), shape=(self.n, self.n))
        self._lu = factorize(csc)
        self.stats["factorizations"] += 1
        self.stats["factor_s"] += time.perf_counter() - t0
        if self.factor_units is None:
            # the ordering depends on the pattern only, so L's structure is the same for
            # every matrix of this solver
            counts = np.diff(self._lu.L.indptr).astype(np.float64)
            self.factor_units = FACTOR_EFFICIENCY * float((counts**2).sum()
                                                          / (2.0 * counts.sum()))
        self._refactor = False
        self._since_cost = self.factor_units + 1.0
        self._since_solves = 1

    def solve(self, data: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Solve A x = b for the matrix with CSR ``data``.

        Parameters
        ----------
        data : ndarray, shape (nnz,)
            Values of A on the pattern; A must be symmetric positive definite.
        b : ndarray, shape (n,)

        Returns
        -------
        x : ndarray, shape (n,)

        Raises
        ------
        RuntimeError
            PCG fails even with a fresh factorisation (A not SPD or singular).
        """
        self.stats["solves"] += 1
        if self.mode == "direct" or self._refactor or self._lu is None:
            self._factor(data)
            return self._lu.solve(b)
        t0 = time.perf_counter()
        x, iters, ok = self._pcg(self.matrix(data), b)
        self.stats["iterations"] += iters
        self.stats["pcg_s"] += time.perf_counter() - t0
        if not ok:
            self.stats["fallbacks"] += 1
            self._factor(data)
            return self._lu.solve(b)
        self._since_cost += iters
        self._since_solves += 1
        if iters * self._since_solves > self._since_cost:
            self._refactor = True
        return x

    def _pcg(self, a: sp.csr_matrix, b: np.ndarray) -> tuple[np.ndarray, int, bool]:
        """PCG from x0 = P b; stops when the preconditioned residual z = P r is small.

        z = P r ≈ A⁻¹ r is the error of the iterate itself when P ≈ A⁻¹ (it tracks the true
        error to a few per cent here), so ‖z‖ ≤ tol/4 · ‖x‖ leaves a factor 4 of margin; the
        returned x + z is one more refinement step on top.
        """
        lu = self._lu
        x = lu.solve(b)
        r = b - a @ x
        z = lu.solve(r)
        goal = 0.25 * self.tolerance
        if np.linalg.norm(z) <= goal * np.linalg.norm(x):
            return x + z, 2, True
        p = z.copy()
        rz = r @ z
        for it in range(1, self.max_iter + 1):
            ap = a @ p
            alpha = rz / (p @ ap)
            x += alpha * p
            r -= alpha * ap
            z = lu.solve(r)
            if np.linalg.norm(z) <= goal * np.linalg.norm(x):
                return x + z, it + 2, True
            rz_new = r @ z
            p *= rz_new / rz
            p += z
            rz = rz_new
        return x, self.max_iter + 2, False
