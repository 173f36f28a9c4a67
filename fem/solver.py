"""Linear solves of the step matrix A = (1 + hα) M + h(h + β) K_n (docs/fem.md §8–§9).

A is symmetric positive definite and keeps one sparsity pattern, so it is factorised by the
supernodal Cholesky of :mod:`softrom.fem.cholesky` (symbolic analysis once). A also changes
little from one step to the next, so the factor of an earlier step matrix is an excellent
preconditioner for conjugate gradients on the current one. Convergence is checked on the
preconditioned residual, which approximates the error itself because the preconditioner is
close to A⁻¹.
"""

from __future__ import annotations

import time

import numpy as np
from softrom.fem.cholesky import CholeskyFactor, SymbolicCholesky

__all__ = ["StepSolver", "MODES"]

#: ``"reuse"``: PCG with the factor of an earlier matrix, refactorised when that pays off.
#: ``"direct"``: a fresh factorisation of every matrix.
MODES = ("reuse", "direct")


class StepSolver:
    """Solves A x = b for a sequence of SPD matrices on one fixed CSR pattern.

    Parameters
    ----------
    indptr, indices : ndarray
        The CSR pattern shared by every matrix (structurally symmetric, sorted indices).
    mode
        One of :data:`MODES`.
    tolerance
        Bound on the relative error ‖x − A⁻¹b‖ / ‖A⁻¹b‖ of every solve (PCG modes).
    max_iter
        PCG iterations after which a solve falls back to a fresh factorisation.

    Notes
    -----
    ``"reuse"`` decides when to refactorise by cost: the factorisation is shared by the
    solves that reuse it, and PCG gets dearer as A drifts away from the factorised matrix.
    The solver refactorises as soon as the last solve cost more than the average cost per
    solve since the last factorisation (factorisation included), which is where the average
    stops decreasing. Costs are counted, not timed, so that results do not depend on the
    machine's load: one unit is one application of the factor, and a factorisation costs
    ``symbolic.factor_cost`` units (:attr:`softrom.fem.cholesky.SymbolicCholesky.factor_cost`,
    counted from the structure of L).
    A solve right after a factorisation is the direct solve itself.

    The next factor is not computed ahead on a second core: adopting it a fixed number of
    steps later would keep results deterministic, but it saves little of the mean step for
    twice the CPU. See docs/fem.md §9.

    Attributes
    ----------
    symbolic : SymbolicCholesky
    stats : dict
        ``solves``, ``factorizations``, ``iterations`` (applications of the factor in PCG),
        ``fallbacks``, ``factor_s``, ``pcg_s`` (seconds).
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, *, mode: str = "reuse",
                 tolerance: float = 1e-9, max_iter: int = 30) -> None:
        if mode not in MODES:
            raise ValueError(f"solver mode must be one of {', '.join(MODES)}; got {mode!r}")
        if not 0 < tolerance < 1:
            raise ValueError(f"solver tolerance must be in (0, 1), got {tolerance}")
        self.indptr = np.asarray(indptr, np.int64)
        self.indices = np.asarray(indices, np.int64)
        self.n = len(indptr) - 1
        self.mode = mode
        self.tolerance = tolerance
        self.max_iter = max_iter
        self.symbolic = SymbolicCholesky(self.indptr, self.indices)
        self.factor_units = self.symbolic.factor_cost
        self._factor: CholeskyFactor | None = None
        self._refactor = True
        self._since_cost = 0.0     # factorisation + solves since the last factorisation, units
        self._since_solves = 0
        self.stats = {"solves": 0, "factorizations": 0, "iterations": 0, "fallbacks": 0,
                      "factor_s": 0.0, "pcg_s": 0.0}

    def factorize(self, data: np.ndarray) -> CholeskyFactor:
        """The Cholesky factor of the matrix with CSR ``data`` (not kept by the solver)."""
        return self.symbolic.factor(data)

    def _refactorize(self, data: np.ndarray) -> None:
        t0 = time.perf_counter()
        self._factor = self.symbolic.factor(data)
        self.stats["factorizations"] += 1
        self.stats["factor_s"] += time.perf_counter() - t0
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
            A is not positive definite (:class:`~softrom.fem.cholesky.NotPositiveDefinite`,
            naming the row), or PCG fails even with a fresh factorisation.
        """
        self.stats["solves"] += 1
        if self.mode == "direct" or self._factor is None or self._refactor:
            self._refactorize(data)
            return self._factor.solve(b)
        t0 = time.perf_counter()
        x, uses = self._factor.pcg(self.indptr, self.indices, data, b,
                                   0.25 * self.tolerance, self.max_iter)
        self.stats["pcg_s"] += time.perf_counter() - t0
        if uses < 0:
            self.stats["iterations"] += self.max_iter + 2
            self.stats["fallbacks"] += 1
            self._refactorize(data)
            return self._factor.solve(b)
        # z = P r ≈ A⁻¹ r is the error of the iterate itself when P ≈ A⁻¹ (it tracks the true
        # error to a few per cent here), so the goal tol/4 leaves a factor 4 of margin.
        self.stats["iterations"] += uses
        self._since_cost += uses
        self._since_solves += 1
        if uses * self._since_solves > self._since_cost:
            self._refactor = True
        return x
