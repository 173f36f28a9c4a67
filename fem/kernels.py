"""Compiled per-element kernels of the corotational tetrahedron (fem.md §2).

The element loop runs in numba (``cache=True`` so worker processes load the compiled code
from ``__pycache__`` instead of re-compiling). Element blocks are added straight into the
data array of a fixed CSR pattern through a precomputed scatter map, so no COO → CSR
conversion happens per step.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _frame(x: np.ndarray, a: int, b: int, c: int, r: np.ndarray) -> None:
    """Gram–Schmidt frame of nodes a, b, c into r (columns e_x, e_y, e_z)."""
    ex0 = x[b, 0] - x[a, 0]
    ex1 = x[b, 1] - x[a, 1]
    ex2 = x[b, 2] - x[a, 2]
    n = np.sqrt(ex0 * ex0 + ex1 * ex1 + ex2 * ex2)
    ex0 /= n
    ex1 /= n
    ex2 /= n
    c0 = x[c, 0] - x[a, 0]
    c1 = x[c, 1] - x[a, 1]
    c2 = x[c, 2] - x[a, 2]
    ez0 = ex1 * c2 - ex2 * c1
    ez1 = ex2 * c0 - ex0 * c2
    ez2 = ex0 * c1 - ex1 * c0
    n = np.sqrt(ez0 * ez0 + ez1 * ez1 + ez2 * ez2)
    ez0 /= n
    ez1 /= n
    ez2 /= n
    r[0, 0] = ex0
    r[1, 0] = ex1
    r[2, 0] = ex2
    r[0, 1] = ez1 * ex2 - ez2 * ex1
    r[1, 1] = ez2 * ex0 - ez0 * ex2
    r[2, 1] = ez0 * ex1 - ez1 * ex0
    r[0, 2] = ez0
    r[1, 2] = ez1
    r[2, 2] = ez2


@nb.njit(cache=True)
def rest_frames(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Gram–Schmidt frames of every tet, shape (E, 3, 3), columns e_x, e_y, e_z."""
    out = np.empty((tets.shape[0], 3, 3))
    for e in range(tets.shape[0]):
        _frame(x, tets[e, 0], tets[e, 1], tets[e, 2], out[e])
    return out


@nb.njit(cache=True)
def corotational(x: np.ndarray, tets: np.ndarray, k_local: np.ndarray, p_local: np.ndarray,
                 scatter: np.ndarray, f: np.ndarray, kdata: np.ndarray,
                 with_tangent: bool) -> None:
    """Elastic forces and (optionally) the R K Rᵀ tangent at positions x.

    Parameters
    ----------
    x : ndarray, shape (N, 3)
        Current positions, mm.
    tets : ndarray, shape (E, 4), int64
    k_local : ndarray, shape (E, 12, 12)
        Element stiffness in the rest element frame, R̂0ᵀ K0_e R̂0, mN/mm.
    p_local : ndarray, shape (E, 4, 3)
        Rest positions in the rest element frame, R0ᵀ X0_e, mm.
    scatter : ndarray, shape (E, 144), int64
        Position in ``kdata`` of entry (r, c) of the element's 12×12 block (row-major).
    f : ndarray, shape (3N,)
        Output: elastic force, mN (overwritten).
    kdata : ndarray, shape (nnz,)
        Output: CSR data of K = Σ_e R̂ K_e R̂ᵀ (overwritten when ``with_tangent``).
    with_tangent
        Also assemble the tangent.
    """
    f[:] = 0.0
    if with_tangent:
        kdata[:] = 0.0
    r = np.empty((3, 3))
    u = np.empty(12)
    g = np.empty(12)
    w = np.empty((12, 12))
    nodes = np.empty(4, dtype=np.int64)
    for e in range(tets.shape[0]):
        for j in range(4):
            nodes[j] = tets[e, j]
        _frame(x, nodes[0], nodes[1], nodes[2], r)
        # local displacement u = R̂ᵀ x_e − R0ᵀ X0_e
        for j in range(4):
            n = nodes[j]
            for i in range(3):
                u[3 * j + i] = (r[0, i] * x[n, 0] + r[1, i] * x[n, 1] + r[2, i] * x[n, 2]
                                - p_local[e, j, i])
        ke = k_local[e]
        for a in range(12):
            s = 0.0
            for b in range(12):
                s += ke[a, b] * u[b]
            g[a] = s
        for j in range(4):
            n = nodes[j]
            for i in range(3):
                f[3 * n + i] -= (r[i, 0] * g[3 * j] + r[i, 1] * g[3 * j + 1]
                                 + r[i, 2] * g[3 * j + 2])
        if not with_tangent:
            continue
        # w = K_loc R̂ᵀ, then R̂ w, scattered entry by entry
        for a in range(12):
            for lb in range(4):
                k0 = ke[a, 3 * lb]
                k1 = ke[a, 3 * lb + 1]
                k2 = ke[a, 3 * lb + 2]
                for k in range(3):
                    w[a, 3 * lb + k] = k0 * r[k, 0] + k1 * r[k, 1] + k2 * r[k, 2]
        sc = scatter[e]
        for ja in range(4):
            for i in range(3):
                row = 3 * ja + i
                r0 = r[i, 0]
                r1 = r[i, 1]
                r2 = r[i, 2]
                for col in range(12):
                    kdata[sc[row * 12 + col]] += (r0 * w[3 * ja, col] + r1 * w[3 * ja + 1, col]
                                                  + r2 * w[3 * ja + 2, col])


def element_stiffness(points: np.ndarray, tets: np.ndarray, young_modulus: float,
                      poisson_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear-tetrahedron stiffness K0_e = |V| Bᵀ C B in world rest coordinates.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Rest positions, mm.
    tets : ndarray, shape (E, 4)
    young_modulus : float
        kPa (= mN/mm²).
    poisson_ratio : float

    Returns
    -------
    k0 : ndarray, shape (E, 12, 12)
        mN/mm, dof order (node, xyz).
    volume : ndarray, shape (E,)
        Unsigned rest volumes, mm³.
    """
    lam = young_modulus * poisson_ratio / ((1 + poisson_ratio) * (1 - 2 * poisson_ratio))
    mu = young_modulus / (2 * (1 + poisson_ratio))
    p = points[tets]
    d = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=1)  # rows
    volume = np.abs(np.linalg.det(d)) / 6.0
    # gradients of the shape functions: rows of inv(d)ᵀ... solve d G = I for G (3×3)
    g3 = np.linalg.inv(d).transpose(0, 2, 1)            # grad N_1..3 as rows
    grads = np.concatenate([-g3.sum(axis=1, keepdims=True), g3], axis=1)  # (E, 4, 3)
    # K_ab[i,k] = V (λ a_i b_k + μ a_k b_i + μ (a·b) δ_ik)
    dot = np.einsum("eai,ebi->eab", grads, grads)
    k = (lam * np.einsum("eai,ebk->eaibk", grads, grads)
         + mu * np.einsum("eak,ebi->eaibk", grads, grads)
         + mu * np.einsum("eab,ik->eaibk", dot, np.eye(3)))
    k *= volume[:, None, None, None, None]
    return k.reshape(len(tets), 12, 12), volume
