"""Compiled per-element kernels of the corotational tetrahedron (docs/fem.md §4).

The element loop runs in numba (``cache=True`` so worker processes load the compiled code
from ``__pycache__`` instead of re-compiling). Element blocks are added straight into the
data array of a fixed CSR pattern through a precomputed scatter map, so no COO → CSR
conversion happens per step.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def uidx(i: int) -> int:
    """``i`` as an unsigned index: spares numba's negative-index wraparound test on each
    access through an index loaded from an array, which is a large share of the work in
    the memory-bound loops of the element kernel and the sparse solver."""
    return np.uint64(i)


@nb.njit(cache=True, inline="always")
def _frame(x: np.ndarray, a: int, b: int, c: int, r: np.ndarray) -> None:
    """Gram–Schmidt frame of nodes a, b, c into r (columns e_x, e_y, e_z)."""
    ex0 = x[uidx(b), 0] - x[uidx(a), 0]
    ex1 = x[uidx(b), 1] - x[uidx(a), 1]
    ex2 = x[uidx(b), 2] - x[uidx(a), 2]
    n = np.sqrt(ex0 * ex0 + ex1 * ex1 + ex2 * ex2)
    ex0 /= n
    ex1 /= n
    ex2 /= n
    c0 = x[uidx(c), 0] - x[uidx(a), 0]
    c1 = x[uidx(c), 1] - x[uidx(a), 1]
    c2 = x[uidx(c), 2] - x[uidx(a), 2]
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
def local_rest(x: np.ndarray, tets: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """Rest positions in each element's rest frame, R0ᵀ X0_j, shape (E, 4, 3).

    Computed with the very expression :func:`corotational` applies to the current
    positions, so that at rest the local displacement is exactly zero.
    """
    out = np.empty((tets.shape[0], 4, 3))
    for e in range(tets.shape[0]):
        for j in range(4):
            n = tets[e, j]
            for i in range(3):
                out[e, j, i] = r0[e, 0, i] * x[n, 0] + r0[e, 1, i] * x[n, 1] + r0[e, 2, i] * x[n, 2]
    return out


@nb.njit(cache=True, parallel=True)
def corotational(x: np.ndarray, tets: np.ndarray, grads: np.ndarray, volume: np.ndarray,
                 p_local: np.ndarray, lam: float, mu: float, base: np.ndarray,
                 row_len: np.ndarray, bounds: np.ndarray, f: np.ndarray, kdata: np.ndarray,
                 with_tangent: bool) -> None:
    """Elastic forces and (optionally) the R K Rᵀ tangent at positions x (docs/fem.md §4).

    Everything is written in the element's frame: with R the current Gram–Schmidt frame and
    the local displacement u_b = Rᵀ x_b − R0ᵀ X0_b, K_e u is V σ(ε) g_a per node a (ε the
    symmetric part of Σ_b u_b g_bᵀ, σ = λ tr ε I + 2 μ ε, g the rest-frame shape-function
    gradients), and block (a, b) of R̂ K_e R̂ᵀ is V (λ ĝ_a ĝ_bᵀ + μ ĝ_b ĝ_aᵀ + μ (g_a · g_b) I)
    with ĝ = R g. Because C is isotropic this equals f = −Q̂ K0_e (Q̂ᵀ x − X0) and
    Q̂ K0_e Q̂ᵀ (docs/fem.md §4), but it reads 25 numbers per element instead of 144+,
    which is what bounds this loop.

    Parameters
    ----------
    x : ndarray, shape (N, 3)
        Current positions, mm.
    tets : ndarray, shape (E, 4), int64
    grads : ndarray, shape (E, 4, 3)
        Shape-function gradients at rest in the rest element frame, R0ᵀ ∇N_a, 1/mm.
    volume : ndarray, shape (E,)
        Rest volumes, mm³.
    p_local : ndarray, shape (E, 4, 3)
        Rest positions in the rest element frame (:func:`local_rest`), mm.
    lam, mu : float
        Lamé constants, kPa.
    base : ndarray, shape (E, 16), int32
        CSR position of entry (3a, 3b) for node pair (a, b) = (j // 4, j % 4) of the element.
    row_len : ndarray, shape (N,), int32
        Length of the CSR rows of each node (its three rows are equally long).
    bounds : ndarray, shape (4,), int64
        The tets are in three groups, ``bounds[g]:bounds[g + 1]``: groups 0 and 1 share no
        node, so they are summed side by side on two threads, group 2 afterwards. Each entry
        of ``f`` and ``kdata`` then receives its terms in one fixed order, on one thread or
        two.
    f : ndarray, shape (3N,)
        Output: elastic force, mN (overwritten).
    kdata : ndarray, shape (nnz,)
        Output: CSR data of Σ_e R̂ K_e R̂ᵀ (overwritten when ``with_tangent``).
    with_tangent
        Also assemble the tangent.
    """
    f[:] = 0.0
    if with_tangent:
        kdata[:] = 0.0
    for t in nb.prange(2):
        _add_elements(x, tets, grads, volume, p_local, lam, mu, base, row_len, bounds[t],
                      bounds[t + 1], f, kdata, with_tangent)
    _add_elements(x, tets, grads, volume, p_local, lam, mu, base, row_len, bounds[2],
                  bounds[3], f, kdata, with_tangent)


@nb.njit(cache=True)
def corotational_add(x: np.ndarray, tets: np.ndarray, grads: np.ndarray, volume: np.ndarray,
                     p_local: np.ndarray, lam: float, mu: float, base: np.ndarray,
                     row_len: np.ndarray, f: np.ndarray, kdata: np.ndarray,
                     with_tangent: bool) -> None:
    """:func:`corotational` for a subset of the tets, *added* to ``f`` and ``kdata``.

    A material layer (docs/fem.md §4, material layers) is a second force field on the tets
    its box selects: the arguments are the per-element arrays of those tets only (``tets``,
    ``grads``, ``volume``, ``p_local``, ``base`` indexed by the selection) and the layer's
    Lamé constants; ``x``, ``row_len``, ``f`` and ``kdata`` are the model's own.
    """
    _add_elements(x, tets, grads, volume, p_local, lam, mu, base, row_len, 0, tets.shape[0],
                  f, kdata, with_tangent)


@nb.njit(cache=True, nogil=True)
def _add_elements(x: np.ndarray, tets: np.ndarray, grads: np.ndarray, volume: np.ndarray,
                  p_local: np.ndarray, lam: float, mu: float, base: np.ndarray,
                  row_len: np.ndarray, lo: int, hi: int, f: np.ndarray, kdata: np.ndarray,
                  with_tangent: bool) -> None:
    """The element loop of :func:`corotational` over tets lo … hi − 1, adding into ``f`` and
    ``kdata`` (its scratch is its own, so two calls can run side by side)."""
    r = np.empty((3, 3))
    u = np.empty((4, 3))
    gh = np.empty((4, 3))
    eps = np.empty((3, 3))
    nodes = np.empty(4, dtype=np.int64)
    for e in range(lo, hi):
        for j in range(4):
            nodes[j] = tets[e, j]
        _frame(x, nodes[0], nodes[1], nodes[2], r)
        for j in range(4):
            n = uidx(nodes[j])
            for i in range(3):
                u[j, i] = (r[0, i] * x[n, 0] + r[1, i] * x[n, 1] + r[2, i] * x[n, 2]
                           - p_local[e, j, i])
        for i in range(3):
            for k in range(3):
                s = 0.0
                for j in range(4):
                    s += u[j, i] * grads[e, j, k]
                eps[i, k] = s
        for i in range(3):
            for k in range(i + 1, 3):
                s = 0.5 * (eps[i, k] + eps[k, i])
                eps[i, k] = s
                eps[k, i] = s
        vol = volume[e]
        tr = lam * (eps[0, 0] + eps[1, 1] + eps[2, 2])
        for j in range(4):
            g0 = grads[e, j, 0]
            g1 = grads[e, j, 1]
            g2 = grads[e, j, 2]
            # V σ g_j in the element frame, rotated to the world by R
            s0 = vol * (tr * g0 + 2 * mu * (eps[0, 0] * g0 + eps[0, 1] * g1 + eps[0, 2] * g2))
            s1 = vol * (tr * g1 + 2 * mu * (eps[1, 0] * g0 + eps[1, 1] * g1 + eps[1, 2] * g2))
            s2 = vol * (tr * g2 + 2 * mu * (eps[2, 0] * g0 + eps[2, 1] * g1 + eps[2, 2] * g2))
            n = nodes[j]
            for i in range(3):
                f[uidx(3 * n + i)] -= r[i, 0] * s0 + r[i, 1] * s1 + r[i, 2] * s2
                gh[j, i] = r[i, 0] * g0 + r[i, 1] * g1 + r[i, 2] * g2
        if not with_tangent:
            continue
        for ja in range(4):
            stride = row_len[uidx(nodes[ja])]
            for lb in range(4):
                diag = mu * vol * (grads[e, ja, 0] * grads[e, lb, 0]
                                   + grads[e, ja, 1] * grads[e, lb, 1]
                                   + grads[e, ja, 2] * grads[e, lb, 2])
                p = base[e, 4 * ja + lb]
                for i in range(3):
                    la = lam * vol * gh[ja, i]
                    ma = mu * vol * gh[lb, i]
                    for k in range(3):
                        kdata[uidx(p + k)] += la * gh[lb, k] + ma * gh[ja, k]
                    kdata[uidx(p + i)] += diag
                    p += stride


def lame(young_modulus: float, poisson_ratio: float) -> tuple[float, float]:
    """Lamé constants λ = Eν/((1+ν)(1−2ν)), μ = E/(2(1+ν)), same units as E (kPa)."""
    nu = poisson_ratio
    return young_modulus * nu / ((1 + nu) * (1 - 2 * nu)), young_modulus / (2 * (1 + nu))


def shape_gradients(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of the four linear shape functions of every tet, and its volume.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Rest positions, mm.
    tets : ndarray, shape (E, 4)

    Returns
    -------
    grads : ndarray, shape (E, 4, 3)
        ∇N_a in 1/mm; they sum to zero over a.
    volume : ndarray, shape (E,)
        Unsigned rest volumes |V|, mm³.
    """
    p = points[tets]
    d = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=1)  # rows
    volume = np.abs(np.linalg.det(d)) / 6.0
    # x − p0 = dᵀ λ, so ∇λ_i is row i of d⁻ᵀ
    g3 = np.linalg.inv(d).transpose(0, 2, 1)
    grads = np.concatenate([-g3.sum(axis=1, keepdims=True), g3], axis=1)
    return np.ascontiguousarray(grads), volume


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
    lam, mu = lame(young_modulus, poisson_ratio)
    grads, volume = shape_gradients(points, tets)
    # K_ab[i,k] = V (λ a_i b_k + μ a_k b_i + μ (a·b) δ_ik)
    dot = np.einsum("eai,ebi->eab", grads, grads)
    k = (lam * np.einsum("eai,ebk->eaibk", grads, grads)
         + mu * np.einsum("eak,ebi->eaibk", grads, grads)
         + mu * np.einsum("eab,ik->eaibk", dot, np.eye(3)))
    k *= volume[:, None, None, None, None]
    return k.reshape(len(tets), 12, 12), volume


#: :func:`_frame` for numba code outside this module (the reduced models' element loops).
element_frame = _frame
