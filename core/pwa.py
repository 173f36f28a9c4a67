"""The piecewise-affine (TPWL) map: nearest linearisation point and open-loop rollout.

The model used at a state x is the one of the point x_i nearest to x in the weighted
metric ``||x - x_i||_W``, W = diag(weights). Only the weighted components enter (the
reduced positions for the paper's W = blkdiag(0, I)).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PointMetric", "pwa_rollout"]


class PointMetric:
    """Nearest-point queries over fixed linearisation points.

    Parameters
    ----------
    points : ndarray, shape (N, n)
        Linearisation points x_i.
    weights : ndarray, shape (n,)
        Diagonal of W (>= 0).
    """

    def __init__(self, points: np.ndarray, weights: np.ndarray) -> None:
        points = np.asarray(points, dtype=float)
        weights = np.asarray(weights, dtype=float)
        self.n_points = points.shape[0]
        self._mi = np.flatnonzero(weights > 0)
        self._sw = np.sqrt(weights[self._mi])
        pw = np.ascontiguousarray(points[:, self._mi] * self._sw)
        # ||a - b||^2 = |b|^2 - 2 a.b + |a|^2; |a|^2 does not change the argmin, so a query
        # is one matrix-vector product.
        self._pwT = np.ascontiguousarray(pw.T)
        self._pw2 = np.einsum("ij,ij->i", pw, pw)

    def nearest(self, x: np.ndarray) -> np.ndarray | int:
        """Index of the nearest point.

        Parameters
        ----------
        x : ndarray, shape (..., n)

        Returns
        -------
        int or ndarray of int, shape (...)
        """
        x = np.asarray(x, dtype=float)
        if self.n_points == 1:
            return 0 if x.ndim == 1 else np.zeros(x.shape[:-1], dtype=np.intp)
        score = self._pw2 - 2.0 * ((x[..., self._mi] * self._sw) @ self._pwT)
        idx = np.argmin(score, axis=-1)
        return int(idx) if x.ndim == 1 else idx


def pwa_rollout(x0: np.ndarray, u: np.ndarray, metric: PointMetric, A: np.ndarray,
                B: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop simulation of the piecewise-affine model ``x+ = A_i x + B_i u + d_i``.

    Parameters
    ----------
    x0 : ndarray, shape (n,)
        Start state.
    u : ndarray, shape (T, m)
        Inputs (mN), held over each step.
    metric : PointMetric
        Picks the point i of every step.
    A, B, d : ndarrays of shapes (N, n, n), (N, n, m), (N, n)
        Discrete models of the points at the input's step.

    Returns
    -------
    X : ndarray, shape (T + 1, n)
        States x_0 … x_T.
    regions : ndarray of int, shape (T,)
        Point used at each step.
    """
    T = u.shape[0]
    X = np.empty((T + 1, np.size(x0)))
    X[0] = x0
    regions = np.empty(T, dtype=np.intp)
    for j in range(T):
        i = metric.nearest(X[j])
        regions[j] = i
        X[j + 1] = A[i] @ X[j] + B[i] @ u[j] + d[i]
    return X, regions
