"""Stage ``lqr``: the LQR gain schedule (method.md §6).

For every linearisation point i the discrete model (A_d, B_d) at the feedback rate gets the
infinite-horizon gain ``G_i = -(B_d^T P B_d + R)^{-1} B_d^T P A_d`` with P the stabilising
solution of the discrete algebraic Riccati equation (DARE) for ``Q_G = C_z^T Q C_z`` and
``R_G = R``. Online the feedback is ``u = u* + G_i (x_hat - x*)``.
"""

from __future__ import annotations

import numpy as np
from softrom.runtime.riccati import RiccatiError, lqr_gain
from softrom.runtime.riccati import observer_gain as _observer_gain
from softrom.stages.errors import StageError

# The Riccati solvers are the runtime's (softrom.runtime.riccati, one implementation for
# the offline stages and the online code); this stage adds the config keys to its errors.
__all__ = ["dare_gain", "gain_schedule", "observer_gain", "output_weight"]


def output_weight(q_weight: float, axes: tuple[int, ...] = (3, 4)) -> np.ndarray:
    """Weight Q (6, 6) on the end-effector [v; q]: ``q_weight`` on positions x, y."""
    Q = np.zeros((6, 6))
    Q[list(axes), list(axes)] = q_weight
    return Q


def dare_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
              key: str = "lqr") -> tuple[np.ndarray, np.ndarray]:
    """Stabilising DARE solution and LQR gain of one discrete model.

    :func:`softrom.runtime.riccati.lqr_gain` (Schur method) with its error named by the
    config key ``key``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    Q : ndarray, shape (n, n)
        State weight (positive semidefinite).
    R : ndarray, shape (m, m)
        Input weight (positive definite).
    key
        Config key the error names.

    Returns
    -------
    G : ndarray, shape (m, n)
        Gain (sign included: ``u = G x``).
    P : ndarray, shape (n, n)
    """
    try:
        return lqr_gain(A, B, Q, R)
    except RiccatiError as exc:
        raise StageError(key, str(exc)) from exc


def gain_schedule(A: np.ndarray, B: np.ndarray, C_z: np.ndarray, Q: np.ndarray,
                  R: np.ndarray) -> np.ndarray:
    """LQR gain at every point.

    Parameters
    ----------
    A : ndarray, shape (N, 2r, 2r)
    B : ndarray, shape (N, 2r, m)
        Discrete models at the feedback rate.
    C_z : ndarray, shape (6, 2r)
        Reduced end-effector output matrix.
    Q : ndarray, shape (6, 6)
    R : ndarray, shape (m, m)

    Returns
    -------
    ndarray, shape (N, m, 2r)
    """
    # All points at once by doubling; a point it does not settle falls back to the
    # Schur method.
    try:
        return lqr_gain(A, B, C_z.T @ Q @ C_z, R, method="doubling")[0]
    except RiccatiError as exc:
        raise StageError("lqr", str(exc)) from exc


def observer_gain(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                  key: str = "linear.observer_r_weight") -> np.ndarray:
    """Steady-state observer gain L (filter form) from the dual DARE.

    :func:`softrom.runtime.riccati.observer_gain` (``x = x- + L (y - C x- - y_ref)``) with
    its error named by the config key ``key``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    C : ndarray, shape (p, n)
    Q : ndarray, shape (n, n)
    R : ndarray, shape (p, p)

    Returns
    -------
    ndarray, shape (n, p)
    """
    try:
        return _observer_gain(A, C, Q, R)
    except RiccatiError as exc:
        raise StageError(key, str(exc)) from exc
