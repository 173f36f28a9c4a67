"""Reduced states and output maps of a POD basis.

The reduced state is x = [v; q] (velocity first) with q = Uᵀ(q_full − q_ref) and
v = Uᵀ v_full. The measured outputs of nodes are y = [v_nodes (3k); q_nodes (3k)] =
C x + y_ref with C = blkdiag(P U, P U) and y_ref = [0; P q_ref], P the row selection of the
nodes' dofs (node-major: node i holds dofs 3i, 3i+1, 3i+2).
"""

from __future__ import annotations

import numpy as np

__all__ = ["output_matrices", "project"]


def output_matrices(basis: np.ndarray, q_ref: np.ndarray, nodes: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Reduced output map of the nodes' [v; q].

    Parameters
    ----------
    basis : ndarray, shape (3N, r)
    q_ref : ndarray, shape (3N,)
        mm.
    nodes : ndarray of int, shape (k,)

    Returns
    -------
    C : ndarray, shape (6k, 2r)
    y_ref : ndarray, shape (6k,)
        mm/s (zeros) then mm.
    """
    nodes = np.atleast_1d(np.asarray(nodes, dtype=np.int64))
    rows = (3 * nodes[:, None] + np.arange(3)[None, :]).ravel()
    k3, r = rows.size, basis.shape[1]
    C = np.zeros((2 * k3, 2 * r))
    C[:k3, :r] = basis[rows]
    C[k3:, r:] = basis[rows]
    y_ref = np.concatenate([np.zeros(k3), q_ref[rows]])
    return C, y_ref


def project(basis: np.ndarray, q: np.ndarray, v: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Reduced states x = [Uᵀ v; Uᵀ (q − q_ref)] of full states.

    Parameters
    ----------
    basis : ndarray, shape (3N, r)
    q, v : ndarray, shape (T, 3N) or (3N,)
        mm and mm/s.
    q_ref : ndarray, shape (3N,)

    Returns
    -------
    ndarray, shape (T, 2r) or (2r,)
    """
    q = np.asarray(q)
    v = np.asarray(v)
    return np.concatenate([v @ basis, (q - q_ref) @ basis], axis=-1)
