"""Discrete algebraic Riccati equations: LQR gains and steady-state observer gains.

The one implementation the whole project uses: the runtime (``ReducedModel.from_continuous``,
the ROMPC observer) and the offline ``lqr`` and ``linear`` stages, which translate a
:class:`RiccatiError` into their own error naming the config key.

Every function is vectorised over leading axes of ``A`` and ``B`` (a gain schedule is a
batch of models sharing Q and R). Two solvers give the stabilising solution P:

- ``"schur"``: SciPy's ordered-Schur method (``scipy.linalg.solve_discrete_are``), one
  model at a time;
- ``"doubling"``: the structure-preserving doubling algorithm on the whole batch at once
  (a few batched LU solves per iteration instead of one QZ decomposition per model, which
  is what keeps the ``lqr`` stage fast on hundreds of linearisation points); a model it
  does not settle falls back to ``"schur"``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

__all__ = ["RiccatiError", "dare_doubling", "dlqr", "lqr_gain", "observer_gain", "solve_dare"]

Method = Literal["schur", "doubling"]


class RiccatiError(ValueError):
    """A Riccati equation has no stabilising solution, or its gain does not stabilise.

    Attributes
    ----------
    index : tuple of int or None
        Position of the failing model in the batch (``None`` for a single model).
    """

    def __init__(self, what: str, index: tuple[int, ...] | None = None,
                 detail: str = "") -> None:
        where = ""
        if index is not None:
            where = f" at point {index[0]}" if len(index) == 1 else f" at batch index {index}"
        super().__init__(f"{what}{where}{detail}")
        self.index = index


def _symmetric(M: np.ndarray) -> np.ndarray:
    # Products such as C^T Q C are symmetric only up to round-off, which SciPy's checks
    # reject; for an exactly symmetric M this is the identity, bit for bit.
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def _index(flat: int, lead: tuple[int, ...]) -> tuple[int, ...] | None:
    return tuple(int(i) for i in np.unravel_index(flat, lead)) if lead else None


def _check(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> None:
    n, m = B.shape[-2], B.shape[-1]
    if A.shape[-2:] != (n, n) or A.shape[:-2] != B.shape[:-2]:
        raise ValueError(f"A has shape {A.shape}, B has shape {B.shape}: expected A (..., n, n)"
                         f" and B (..., n, m) with the same leading axes")
    if Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(f"Q has shape {Q.shape}, R has shape {R.shape}: expected ({n}, {n}) "
                         f"and ({m}, {m})")


def dare_doubling(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                  max_iter: int = 64, rtol: float = 1e-13) -> tuple[np.ndarray, np.ndarray]:
    """Stabilising DARE solutions of a batch of models by structure-preserving doubling.

    The SDA (Chu, Fan & Lin 2005): with A_0 = A, G_0 = B R^{-1} B^T, H_0 = Q and
    W = I + G_k H_k, ``A_{k+1} = A_k W^{-1} A_k``, ``G_{k+1} = G_k + A_k W^{-1} G_k A_k^T``,
    ``H_{k+1} = H_k + A_k^T H_k W^{-1} A_k``; H_k converges quadratically to P for
    stabilisable, detectable problems.

    Parameters
    ----------
    A : ndarray, shape (N, n, n)
    B : ndarray, shape (N, n, m)
    Q : ndarray, shape (n, n)
        Symmetric positive semidefinite state weight.
    R : ndarray, shape (m, m)
        Symmetric positive definite input weight.
    max_iter : int
        Doubling steps at most (each doubles the horizon the iterate covers).
    rtol : float
        Convergence: ``||H_{k+1} - H_k||_F <= rtol ||H_{k+1}||_F``.

    Returns
    -------
    P : ndarray, shape (N, n, n)
        Solutions (meaningful where ``converged``).
    converged : ndarray of bool, shape (N,)
    """
    Ak = np.array(A, dtype=np.float64)
    G = B @ np.linalg.solve(R, np.swapaxes(B, 1, 2))
    H = np.broadcast_to(_symmetric(Q), Ak.shape).copy()
    eye = np.eye(Ak.shape[1])
    done = np.zeros(Ak.shape[0], dtype=bool)
    # A model without a stabilising solution makes its iterates overflow; that is what
    # ``converged`` reports, so the floating-point warnings are noise.
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(max_iter):
            W = eye + G @ H
            WA = np.linalg.solve(W, Ak)                       # W^{-1} A_k
            WG = np.linalg.solve(W, G)                        # W^{-1} G_k
            At = np.swapaxes(Ak, 1, 2)
            H_new = H + At @ H @ WA
            G = G + Ak @ WG @ At
            Ak = Ak @ WA
            H_new = _symmetric(H_new)
            G = _symmetric(G)
            change = np.linalg.norm(H_new - H, axis=(1, 2))
            H = H_new
            done = change <= rtol * np.maximum(np.linalg.norm(H, axis=(1, 2)), 1e-300)
            if np.all(done):
                break
    ok = done & np.all(np.isfinite(H), axis=(1, 2))
    return H, ok


def _schur(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
           index: tuple[int, ...] | None) -> np.ndarray:
    import scipy.linalg
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R, balanced=True)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise RiccatiError("the Riccati equation has no stabilising solution", index,
                           f": {exc}") from exc
    return _symmetric(P)


def solve_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
               method: Method = "schur") -> np.ndarray:
    """Stabilising solution P of ``P = A'PA - A'PB (B'PB + R)^-1 B'PA + Q``.

    Parameters
    ----------
    A : ndarray, shape (..., n, n)
    B : ndarray, shape (..., n, m)
    Q : ndarray, shape (n, n)
        State weight (positive semidefinite; symmetrised).
    R : ndarray, shape (m, m)
        Input weight (positive definite).
    method : {"schur", "doubling"}
        Solver (module docstring); both give the same P to about 1e-8 relative on stiff
        models, each exactly reproducible.

    Returns
    -------
    ndarray, shape (..., n, n)
        Symmetric P.

    Raises
    ------
    RiccatiError
        No stabilising solution (``index`` names the model).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    Q = _symmetric(np.asarray(Q, dtype=float))
    R = np.asarray(R, dtype=float)
    _check(A, B, Q, R)
    lead = A.shape[:-2]
    n = A.shape[-1]
    A_f = A.reshape((-1, n, n))
    B_f = B.reshape((-1,) + B.shape[-2:])
    if method == "doubling":
        P, ok = dare_doubling(A_f, B_f, Q, R)
    elif method == "schur":
        P, ok = np.empty_like(A_f), np.zeros(A_f.shape[0], dtype=bool)
    else:
        raise ValueError(f"method: expected 'schur' or 'doubling', got {method!r}")
    for i in np.flatnonzero(~ok):
        P[i] = _schur(A_f[i], B_f[i], Q, R, _index(i, lead))
    return P.reshape(A.shape)


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
             method: Method = "schur") -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR gain and its Riccati solution.

    ``G = -(B'PB + R)^-1 B'PA`` with P from :func:`solve_dare`, so that ``u = G x``
    minimises ``sum x'Qx + u'Ru`` for ``x+ = A x + B u``.

    Parameters
    ----------
    A : ndarray, shape (..., n, n)
    B : ndarray, shape (..., n, m)
    Q : ndarray, shape (n, n)
    R : ndarray, shape (m, m)
    method : {"schur", "doubling"}

    Returns
    -------
    G : ndarray, shape (..., m, n)
        Gain, sign included.
    P : ndarray, shape (..., n, n)

    Raises
    ------
    RiccatiError
        No stabilising solution, or a closed loop ``A + B G`` with spectral radius >= 1
        (``index`` names the first such model).
    """
    P = solve_dare(A, B, Q, R, method=method)
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    R = np.asarray(R, dtype=float)
    BtP = np.swapaxes(B, -1, -2) @ P
    G = -np.linalg.solve(BtP @ B + R, BtP @ A)
    rho = np.max(np.abs(np.linalg.eigvals(A + B @ G)), axis=-1)
    bad = np.flatnonzero(~(np.ravel(rho) < 1.0))
    if bad.size:
        i = int(bad[0])
        raise RiccatiError("closed loop not stable", _index(i, A.shape[:-2]),
                           f" (spectral radius {np.ravel(rho)[i]:.6g})")
    return G, P


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
         method: Method = "schur") -> np.ndarray:
    """The gain of :func:`lqr_gain` alone: shape (..., m, n), ``u = G x``."""
    return lqr_gain(A, B, Q, R, method=method)[0]


def observer_gain(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Steady-state observer (Kalman) gain in filter form, from the dual DARE.

    The observer predicts ``x- = A x + B u + d`` and corrects ``x = x- + L (y - C x-)``
    with ``L = P C' (C P C' + R)^-1``, P the stabilising solution of the DARE of
    (A', C', Q, R): the a-priori error covariance of the Kalman filter with process noise
    covariance Q and measurement noise covariance R.

    Parameters
    ----------
    A : ndarray, shape (..., n, n)
    C : ndarray, shape (p, n)
    Q : ndarray, shape (n, n)
        State weight (the paper: ``C_z' Q C_z``).
    R : ndarray, shape (p, p)
        Measurement weight (the paper: 1e-3 I).

    Returns
    -------
    ndarray, shape (..., n, p)

    Raises
    ------
    RiccatiError
        The pair (A, C) is not detectable, or the error dynamics ``(I - L C) A`` (the
        dual closed loop, same spectrum) are not stable.
    """
    A = np.asarray(A, dtype=float)
    C = np.asarray(C, dtype=float)
    R = np.asarray(R, dtype=float)
    Ct = np.broadcast_to(C.T, A.shape[:-2] + C.T.shape)
    _, P = lqr_gain(np.swapaxes(A, -1, -2), Ct, Q, R)
    PCt = P @ C.T
    return np.swapaxes(np.linalg.solve(C @ PCt + R, np.swapaxes(PCt, -1, -2)), -1, -2)
