"""Stage ``lqr``: the LQR gain schedule (method.md §6).

For every linearisation point i the discrete model (A_d, B_d) at the feedback rate gets the
infinite-horizon gain ``G_i = -(B_d^T P B_d + R)^{-1} B_d^T P A_d`` with P the stabilising
solution of the discrete algebraic Riccati equation (DARE) for ``Q_G = C_z^T Q C_z`` and
``R_G = R``. Online the feedback is ``u = u* + G_i (x_hat - x*)``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from softrom.stages.errors import StageError


def output_weight(q_weight: float, axes: tuple[int, ...] = (3, 4)) -> np.ndarray:
    """Weight Q (6, 6) on the end-effector [v; q]: ``q_weight`` on positions x, y."""
    Q = np.zeros((6, 6))
    Q[list(axes), list(axes)] = q_weight
    return Q


def dare_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
              point: int | None = None, key: str = "lqr") -> tuple[np.ndarray, np.ndarray]:
    """Stabilising DARE solution and LQR gain of one discrete model.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    Q : ndarray, shape (n, n)
        State weight (positive semidefinite).
    R : ndarray, shape (m, m)
        Input weight (positive definite).
    point, key
        For the error message.

    Returns
    -------
    G : ndarray, shape (m, n)
        Gain (sign included: ``u = G x``).
    P : ndarray, shape (n, n)
    """
    where = f" at point {point}" if point is not None else ""
    # Symmetrise: the product C^T Q C is symmetric only up to round-off, which the
    # Riccati solver's checks reject.
    Q = 0.5 * (Q + Q.T)
    try:
        P = sla.solve_discrete_are(A, B, Q, R, balanced=True)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise StageError(key, f"the Riccati equation has no stabilising solution{where}: "
                         f"{exc}") from exc
    P = 0.5 * (P + P.T)
    BtP = B.T @ P
    G = -np.linalg.solve(BtP @ B + R, BtP @ A)
    rho = np.max(np.abs(np.linalg.eigvals(A + B @ G)))
    if not np.isfinite(rho) or rho >= 1.0:
        raise StageError(key, f"closed loop not stable{where} (spectral radius {rho:.6g})")
    return G, P


def dare_doubling(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                  max_iter: int = 64, rtol: float = 1e-13) -> tuple[np.ndarray, np.ndarray]:
    """Stabilising DARE solutions of a batch of models by the structure-preserving doubling
    algorithm (SDA; Chu, Fan & Lin 2005), vectorised over the batch.

    With A_0 = A, G_0 = B R^{-1} B^T, H_0 = Q and W = I + G_k H_k:
    ``A_{k+1} = A_k W^{-1} A_k``, ``G_{k+1} = G_k + A_k W^{-1} G_k A_k^T``,
    ``H_{k+1} = H_k + A_k^T H_k W^{-1} A_k``; H_k converges quadratically to P for
    stabilisable, detectable problems.

    Parameters
    ----------
    A : ndarray, shape (N, n, n)
    B : ndarray, shape (N, n, m)
    Q : ndarray, shape (n, n)
    R : ndarray, shape (m, m)

    Returns
    -------
    P : ndarray, shape (N, n, n)
    converged : ndarray of bool, shape (N,)
    """
    Ak = np.array(A, dtype=np.float64)
    G = B @ np.linalg.solve(R, np.swapaxes(B, 1, 2))
    H = np.broadcast_to(0.5 * (Q + Q.T), Ak.shape).copy()
    eye = np.eye(Ak.shape[1])
    done = np.zeros(Ak.shape[0], dtype=bool)
    for _ in range(max_iter):
        W = eye + G @ H
        WA = np.linalg.solve(W, Ak)                       # W^{-1} A_k
        WG = np.linalg.solve(W, G)                        # W^{-1} G_k
        At = np.swapaxes(Ak, 1, 2)
        H_new = H + At @ H @ WA
        G = G + Ak @ WG @ At
        Ak = Ak @ WA
        H_new = 0.5 * (H_new + np.swapaxes(H_new, 1, 2))
        G = 0.5 * (G + np.swapaxes(G, 1, 2))
        change = np.linalg.norm(H_new - H, axis=(1, 2))
        H = H_new
        done = change <= rtol * np.maximum(np.linalg.norm(H, axis=(1, 2)), 1e-300)
        if np.all(done):
            break
    ok = done & np.all(np.isfinite(H), axis=(1, 2))
    return H, ok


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
    QG = C_z.T @ Q @ C_z
    QG = 0.5 * (QG + QG.T)
    # All points at once by doubling; any point it does not settle falls back to the
    # Schur-method solver of scipy.
    P, ok = dare_doubling(A, B, QG, R)
    BtP = np.swapaxes(B, 1, 2) @ P
    gains = -np.linalg.solve(BtP @ B + R, BtP @ A)
    for i in np.flatnonzero(~ok):
        gains[i] = dare_gain(A[i], B[i], QG, R, point=i)[0]
    rho = np.max(np.abs(np.linalg.eigvals(A + B @ gains)), axis=1)
    bad = np.flatnonzero(~(rho < 1.0))
    if bad.size:
        i = int(bad[0])
        raise StageError("lqr", f"closed loop not stable at point {i} (spectral radius "
                         f"{rho[i]:.6g})")
    return gains


def observer_gain(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                  key: str = "linear.observer_r_weight") -> np.ndarray:
    """Steady-state observer gain L (filter form) from the dual DARE.

    The observer predicts ``x- = A x + B u + d`` and corrects
    ``x = x- + L (y - C x- - y_ref)`` with ``L = P C^T (C P C^T + R)^{-1}``, P the
    stabilising solution of the DARE of (A^T, C^T, Q, R) (the a-priori error covariance of
    the matching Kalman filter).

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
    _, P = dare_gain(A.T, C.T, Q, R, key=key)
    PCt = P @ C.T
    return np.linalg.solve(C @ PCt + R, PCt.T).T
