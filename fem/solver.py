"""Linear solves of the step matrix A = (1 + hα) M + h(h + β) K_n (fem.md §6).

A changes little from one step to the next, so a sparse LU factorisation of an earlier step
matrix is an excellent preconditioner for conjugate gradients on the current one (A is
symmetric positive definite). Convergence is checked on the preconditioned residual, which
approximates the error itself because the preconditioner is close to A⁻¹.
"""

from __future__ import annotations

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


class StepSolver:
    """Solves A x = b for a sequence of matrices on one fixed CSR pattern.

    Parameters
    ----------
    indptr, indices : ndarray
        The CSR pattern shared by every matrix (sorted column indices).
    mode
        ``"direct"``: factorise every matrix. ``"reuse"``: PCG preconditioned by the LU of
        an earlier matrix, refactorising when PCG needs more than ``refactor_after``
        iterations.
    tolerance
        Target relative error ‖x − A⁻¹b‖ / ‖A⁻¹b‖ of every solve (reuse mode).
    max_iter
        PCG iterations after which a solve falls back to a fresh factorisation.
    refactor_after
        Refactorise for the next solve when a solve needed more iterations than this.

    Attributes
    ----------
    stats : dict
        ``solves``, ``factorizations``, ``iterations`` (PCG, total), ``fallbacks``.
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, *, mode: str = "reuse",
                 tolerance: float = 1e-10, max_iter: int = 8, refactor_after: int = 3) -> None:
        self.indptr = indptr
        self.indices = indices
        self.n = len(indptr) - 1
        self.mode = mode
        self.tolerance = tolerance
        self.max_iter = max_iter
        self.refactor_after = refactor_after
        self._lu = None
        self._refactor = True
        # the matrix handed out by csc(): CSR of a symmetric matrix is its CSC transpose
        self.stats = {"solves": 0, "factorizations": 0, "iterations": 0, "fallbacks": 0}

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """The CSR matrix with this pattern and the given data (no copy)."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def _factor(self, data: np.ndarray) -> None:
        # A is symmetric, so its CSR arrays are also the CSC arrays of the same matrix.
        csc = sp.csc_matrix((data.copy(), self.indices, self.indptr), shape=(self.n, self.n))
        self._lu = factorize(csc)
        self.stats["factorizations"] += 1
        self._refactor = False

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
        """
        self.stats["solves"] += 1
        if self.mode == "direct" or self._refactor or self._lu is None:
            self._factor(data)
            if self.mode == "direct":
                return self._lu.solve(b)
            # a fresh factorisation is exact up to round-off; one PCG pass still checks it
        a = self.matrix(data)
        x, iters, ok = self._pcg(a, b)
        self.stats["iterations"] += iters
        if not ok:
            self.stats["fallbacks"] += 1
            self._factor(data)
            x, iters, ok = self._pcg(a, b)
            self.stats["iterations"] += iters
            if not ok:
                raise RuntimeError("step solve: preconditioned CG did not reach the tolerance "
                                   "even with a fresh factorisation")
        if iters > self.refactor_after:
            self._refactor = True
        return x

    def _pcg(self, a: sp.csr_matrix, b: np.ndarray) -> tuple[np.ndarray, int, bool]:
        lu = self._lu
        x = lu.solve(b)
        r = b - a @ x
        z = lu.solve(r)
        # ‖z‖ ≈ ‖A⁻¹ r‖ = error of x; the factor 0.1 covers the preconditioner being off
        # by up to 90 % in the error estimate.
        goal = 0.1 * self.tolerance
        xn = np.linalg.norm(x)
        if np.linalg.norm(z) <= goal * xn:
            return x + z, 1, True
        p = z.copy()
        rz = r @ z
        for it in range(1, self.max_iter + 1):
            ap = a @ p
            alpha = rz / (p @ ap)
            x += alpha * p
            r -= alpha * ap
            z = lu.solve(r)
            if np.linalg.norm(z) <= goal * np.linalg.norm(x):
                return x + z, it + 1, True
            rz_new = r @ z
            p *= rz_new / rz
            p += z
            rz = rz_new
        return x, self.max_iter + 1, False
