"""Exact Jacobians of the hyper-reduced model's step (docs/method.md, nonlinear MPC on the
hyper-reduced model).

:meth:`softrom.core.hrom.HyperReducedModel.step` is one linear solve,

    A(q) Δv = h s(q, v, u),   A = (1 + h α) M + h (h + β) K(q),
    s = f(q) − α M v − (h + β) K(q) v + H(q) u⁺,
    v' = v + Δv,   q' = q + h v',

so by the implicit-function theorem on that equation

    ∂v'/∂v = A⁻¹ M,
    ∂v'/∂q = A⁻¹ (h ∂f/∂q − h (h + β) (∂K/∂q) v' + h (∂H/∂q) u⁺),
    ∂v'/∂u = h A⁻¹ H diag(u ≥ 0),   ∂q'/∂· = h ∂v'/∂·  (+ I on q).

K is the corotational tangent without the rotation's derivative (docs/fem.md §4), so
∂f/∂q = −K + G_f, and K itself varies with the element frames R(q): both G_f and (∂K/∂q) v'
come from the derivative of the frames. Per element, with W_m = ∂F/∂q_m = Σ_a U_a,·m g_aᵀ (the
basis' rest-frame gradient, 3 × 3 per mode), ê_m = Rᵀ W_m (every mode's rotated displacement
gradient), F the deformation gradient, σ the stress and dR_n = ∂R/∂q_n (the Gram–Schmidt
frame's derivative along the basis rows of its first three nodes),

    (G_f)_mn = −V [σ'(sym dR_nᵀ F) : ê_m + (dR_n σ) : W_m],
    ((∂K/∂q_n) w)_m = V [σ'(sym dR_nᵀ W w) : ê_m + (dR_n σ'(sym ê w)) : W_m],

σ' the isotropic elasticity (λ tr I + 2μ). The frame stays orthonormal, so Rᵀ dR_n = S(ω_n)
is skew, ω_n ∈ R³ linear in the basis rows of the frame's nodes (S(ω) a = ω × a). Every term
above is then linear in ω_n: with F̂ = Rᵀ F, Ê_w = Rᵀ W w, σ_w = σ'(sym Ê_w), S_c = S(e_c) and

    T_c = V [a_k (σ'(sym S_cᵀ Ê_w) + S_c σ_w) − a_f (σ'(sym S_cᵀ F̂) + S_c σ)],   c = 1, 2, 3,

an element adds Σ_c ((R T_c) : W_m) ω_c,n to the entry (m, n) of a_f G_f + a_k (∂K/∂q) w: a
rank-3 term per element, the kept elements' terms one (r × 3k)(3k × r) matrix product. The
cables' and cavities' (∂H/∂q) u⁺ are the derivatives of their unit vectors and volume
gradients.
"""

from __future__ import annotations

import weakref
from typing import Any

import numba as nb
import numpy as np
from softrom.fem.kernels import element_frame

__all__ = ["StepJacobians", "force_jacobian", "input_jacobian", "step_jacobians",
           "tangent_derivative"]


@nb.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _node_positions(q: np.ndarray, ref: np.ndarray, basis: np.ndarray, x: np.ndarray) -> None:
    """x = q_ref + U q_r at the active nodes (n, 3), mm."""
    n, r = x.shape[0], q.shape[0]
    for a in range(n):
        for i in range(3):
            s = ref[a, i]
            for m in range(r):
                s += basis[a, i, m] * q[m]
            x[a, i] = s


@nb.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _element_strain(x: np.ndarray, nodes: np.ndarray, grads: np.ndarray,
                    strain0: np.ndarray, e: int, rot: np.ndarray, F: np.ndarray,
                    eps: np.ndarray) -> None:
    """Element ``e``'s frame R into ``rot``, F = Σ_a x_a g_aᵀ into ``F`` and Rᵀ F − ε_0 (not
    yet symmetrised) into ``eps``, each (3, 3)."""
    element_frame(x, nodes[e, 0], nodes[e, 1], nodes[e, 2], rot)
    for lr in range(3):
        for k in range(3):
            s = 0.0
            for a in range(4):
                s += x[nodes[e, a], lr] * grads[e, a, k]
            F[lr, k] = s
    for i in range(3):
        for k in range(3):
            eps[i, k] = (rot[0, i] * F[0, k] + rot[1, i] * F[1, k] + rot[2, i] * F[2, k]
                         - strain0[e, i, k])


@nb.njit(cache=True, nogil=True, fastmath=True)
def _sigma(e: np.ndarray, lam: float, mu: float, out: np.ndarray) -> None:
    """σ'(sym e) = λ tr(e) I + 2μ sym(e) into ``out`` (3, 3)."""
    tr = lam * (e[0, 0] + e[1, 1] + e[2, 2])
    for i in range(3):
        for k in range(3):
            out[i, k] = mu * (e[i, k] + e[k, i])
        out[i, i] += tr


@nb.njit(cache=True, nogil=True, fastmath=True)
def _frame_rows(q: np.ndarray, w: np.ndarray, x: np.ndarray, ref: np.ndarray,
                basis: np.ndarray, nodes: np.ndarray, grads: np.ndarray, W: np.ndarray,
                strain0: np.ndarray, volume: np.ndarray, lame: np.ndarray, a_f: float,
                a_k: float, a: np.ndarray, omega: np.ndarray) -> None:
    """The rotation-derivative factors of every kept element.

    Fills ``a`` (3k, r) and ``omega`` (3k, r) such that aᵀ omega = a_f G_f + a_k Σ_n
    ((∂K/∂q_n) w) e_nᵀ (module docstring): rows 3e + c of ``omega`` are the components
    ω_c of the frame's rate Rᵀ dR_n = S(ω) of every mode n, rows 3e + c of ``a`` the
    contractions (R T_c) : W_m of every mode m, W given as (k, 3, 3, r) [e, l, k, m] =
    Σ_a U_a,l,m g_a,k.
    """
    r = q.shape[0]
    _node_positions(q, ref, basis, x)
    rot = np.empty((3, 3))
    F = np.empty((3, 3))
    eps = np.empty((3, 3))
    sig = np.empty((3, 3))
    Fh = np.empty((3, 3))
    Ew = np.empty((3, 3))
    sig_w = np.empty((3, 3))
    Ww = np.empty((3, 3))
    Z = np.empty((3, 3))
    s1 = np.empty((3, 3))
    s2 = np.empty((3, 3))
    T = np.empty((3, 3))
    M = np.empty((3, 3, 3))
    u = np.empty((3, 3))
    t = np.empty((3, 3))
    for e in range(nodes.shape[0]):
        n0, n1, n2 = nodes[e, 0], nodes[e, 1], nodes[e, 2]
        _element_strain(x, nodes, grads, strain0, e, rot, F, eps)
        lam, mu, vol = lame[e, 0], lame[e, 1], volume[e]
        # σ'(sym eps) of the non-symmetric eps is the stress of its symmetric part
        _sigma(eps, lam, mu, sig)
        for lr in range(3):
            for k in range(3):
                Fh[lr, k] = eps[lr, k] + strain0[e, lr, k]
                s = 0.0
                for m in range(r):
                    s += W[e, lr, k, m] * w[m]
                Ww[lr, k] = s
        for i in range(3):
            for k in range(3):
                Ew[i, k] = rot[0, i] * Ww[0, k] + rot[1, i] * Ww[1, k] + rot[2, i] * Ww[2, k]
        _sigma(Ew, lam, mu, sig_w)
        # T_c = V [a_k (σ'(sym S_cᵀ Ê_w) + S_c σ_w) − a_f (σ'(sym S_cᵀ F̂) + S_c σ)], S_c the
        # cross product with the unit vector c (S_cᵀ = −S_c), and M_c = R T_c
        for c in range(3):
            c1, c2 = (c + 1) % 3, (c + 2) % 3
            # (S_c X)[i] = e_c × X[:, ·]: rows c1 ← −X[c2], c2 ← X[c1], c ← 0
            for k in range(3):
                Z[c, k] = 0.0
                Z[c1, k] = Fh[c2, k]
                Z[c2, k] = -Fh[c1, k]
            _sigma(Z, lam, mu, s1)
            for k in range(3):
                Z[c, k] = 0.0
                Z[c1, k] = Ew[c2, k]
                Z[c2, k] = -Ew[c1, k]
            _sigma(Z, lam, mu, s2)
            for k in range(3):
                T[c, k] = vol * (a_k * s2[c, k] - a_f * s1[c, k])
                T[c1, k] = vol * (a_k * (s2[c1, k] - sig_w[c2, k])
                                  - a_f * (s1[c1, k] - sig[c2, k]))
                T[c2, k] = vol * (a_k * (s2[c2, k] + sig_w[c1, k])
                                  - a_f * (s1[c2, k] + sig[c1, k]))
            for lr in range(3):
                for k in range(3):
                    M[c, lr, k] = rot[lr, 0] * T[0, k] + rot[lr, 1] * T[1, k] + rot[lr, 2] * T[2, k]
        row = 3 * e
        for c in range(3):
            for m in range(r):
                s = 0.0
                for lr in range(3):
                    for k in range(3):
                        s += M[c, lr, k] * W[e, lr, k, m]
                a[row + c, m] = s
        # the frame's rate, e_x = b/|b|, e_z ∥ e_x × c, e_y = e_z × e_x: ω_z = e_y·db/|b|,
        # ω_y = −e_z·db/|b|, ω_x = (e_z·dc − (c·e_x) e_z·db/|b|)/(c·e_y); as
        # ω_c = u_c · db + t_c · dc
        b0, b1, b2 = x[n1, 0] - x[n0, 0], x[n1, 1] - x[n0, 1], x[n1, 2] - x[n0, 2]
        cc0, cc1, cc2 = x[n2, 0] - x[n0, 0], x[n2, 1] - x[n0, 1], x[n2, 2] - x[n0, 2]
        nb_ = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
        cx = cc0 * rot[0, 0] + cc1 * rot[1, 0] + cc2 * rot[2, 0]
        cy = cc0 * rot[0, 1] + cc1 * rot[1, 1] + cc2 * rot[2, 1]
        for d in range(3):
            u[0, d] = -cx / (nb_ * cy) * rot[d, 2]
            t[0, d] = rot[d, 2] / cy
            u[1, d] = -rot[d, 2] / nb_
            t[1, d] = 0.0
            u[2, d] = rot[d, 1] / nb_
            t[2, d] = 0.0
        for c in range(3):
            for m in range(r):
                s = 0.0
                for d in range(3):
                    s += (u[c, d] * (basis[n1, d, m] - basis[n0, d, m])
                          + t[c, d] * (basis[n2, d, m] - basis[n0, d, m]))
                omega[row + c, m] = s


@nb.njit(cache=True, nogil=True)
def _cable_jacobian(q: np.ndarray, up: np.ndarray, cable_ref: np.ndarray,
                    cable_map: np.ndarray, cable_index: np.ndarray, link_point: np.ndarray,
                    link_other: np.ndarray, pulls: np.ndarray, p: np.ndarray,
                    J: np.ndarray) -> None:
    """Add the cables' ∂(H_r u⁺)/∂q_r to ``J`` (r, r): over every link (point k, neighbour o)
    of the paths, u_c P_kᵀ (I − ĝĝᵀ)/|g| (P_o − P_k), g = p_o − p_k (P_o = 0 for a pull
    point). ``p`` (P, 3) is scratch."""
    n_points, r = cable_map.shape[0], q.shape[0]
    for k in range(n_points):
        for d in range(3):
            s = cable_ref[k, d]
            for m in range(r):
                s += cable_map[k, d, m] * q[m]
            p[k, d] = s
    g = np.empty(3)
    proj = np.empty((3, 3))
    D = np.zeros((n_points, 3, r))          # Σ over the point's links, times its tension
    for link in range(link_point.shape[0]):
        k, o = link_point[link], link_other[link]
        w = up[cable_index[k]]
        if w == 0.0:
            continue
        pull = o >= n_points
        for d in range(3):
            g[d] = (pulls[o - n_points, d] if pull else p[o, d]) - p[k, d]
        norm = np.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
        for a in range(3):
            for b in range(3):
                proj[a, b] = w * ((1.0 if a == b else 0.0) - g[a] * g[b] / (norm * norm)) / norm
        for a in range(3):
            for m in range(r):
                s = 0.0
                for b in range(3):
                    dm = -cable_map[k, b, m] if pull else cable_map[o, b, m] - cable_map[k, b, m]
                    s += proj[a, b] * dm
                D[k, a, m] += s
    for k in range(n_points):
        if up[cable_index[k]] == 0.0:
            continue
        for i in range(r):
            for m in range(r):
                J[i, m] += (cable_map[k, 0, i] * D[k, 0, m] + cable_map[k, 1, i] * D[k, 1, m]
                            + cable_map[k, 2, i] * D[k, 2, m])


class _Parts:
    """What of a model's derivative does not change with its state (one per model)."""

    def __init__(self, model: Any) -> None:
        el = model.elements
        basis = np.ascontiguousarray(model.node_basis, dtype=np.float64)
        self.basis = basis
        self.ref = np.ascontiguousarray(model.node_ref, dtype=np.float64)
        self.nodes = np.ascontiguousarray(el.nodes, dtype=np.int64)
        self.grads = np.ascontiguousarray(el.grads, dtype=np.float64)
        self.volume = np.ascontiguousarray(el.volume, dtype=np.float64)
        self.lame = np.ascontiguousarray(el.lame, dtype=np.float64)
        k, r = len(self.nodes), model.n_modes
        # W[e, l, k, m] = Σ_a U_a,l,m g_a,k and its rows (e, l, k) for the W-side product
        self.W = np.ascontiguousarray(np.einsum("eak,ealm->elkm", self.grads,
                                                basis[self.nodes]))
        self.strain0 = np.ascontiguousarray(np.einsum("eai,eak->eik", el.p_local, el.grads))
        self.x = np.empty((len(self.ref), 3))
        self.a = np.empty((3 * k, r))
        self.omega = np.empty((3 * k, r))
        # cables: every (point, neighbour) link of the paths; a point is affine in q
        cn = np.asarray(model.cable_nodes, dtype=np.int64)
        self.cable_map = np.einsum("kj,kjdr->kdr", model.cable_weights, basis[cn])
        self.cable_ref = np.einsum("kj,kjd->kd", model.cable_weights, self.ref[cn])
        n_points = len(cn)
        links = [(p, int(o)) for p in range(n_points)
                 for o in (model.cable_prev[p], model.cable_next[p]) if o >= 0]
        self.link_point = np.array([p for p, _ in links], dtype=np.int64)
        self.link_other = np.array([o for _, o in links], dtype=np.int64)
        self.n_points = n_points
        self.cable_points = np.empty((n_points, 3))
        self.cable_index = np.asarray(model.cable_index, dtype=np.int64)
        self.pulls = np.asarray(model.pull_points, dtype=np.float64)
        vn = np.asarray(model.cavity_nodes, dtype=np.int64)
        self.cavity_map = np.einsum("kj,kjdr->kdr", model.cavity_weights, basis[vn])
        self.cavity_ref = np.einsum("kj,kjd->kd", model.cavity_weights, self.ref[vn])


_PARTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _parts(model: Any) -> _Parts:
    parts = _PARTS.get(model)
    if parts is None:
        parts = _PARTS[model] = _Parts(model)
    return parts


def _frame_terms(model: Any, q: np.ndarray, w: np.ndarray, a_f: float, a_k: float
                 ) -> np.ndarray:
    """a_f G_f + a_k Σ_n ((∂K/∂q_n) w) e_nᵀ, shape (r, r)."""
    p = _parts(model)
    _frame_rows(np.ascontiguousarray(q, dtype=np.float64),
                np.ascontiguousarray(w, dtype=np.float64), p.x, p.ref, p.basis, p.nodes,
                p.grads, p.W, p.strain0, p.volume, p.lame, float(a_f), float(a_k), p.a,
                p.omega)
    return p.a.T @ p.omega


def force_jacobian(model: Any, q: np.ndarray) -> np.ndarray:
    """∂f_r/∂q_r, the exact Jacobian of the reduced force at q_r, shape (r, r), mN/mm.

    It is −K_r (:meth:`~softrom.core.hrom.HyperReducedModel.force_tangent`) plus the
    derivative of the element frames the corotational tangent leaves out.
    """
    _, K, _ = model.force_tangent(q)
    return _frame_terms(model, q, np.zeros(model.n_modes), 1.0, 0.0) - K


def tangent_derivative(model: Any, q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Σ_n (∂K_r/∂q_n) w e_nᵀ: column n is the derivative of K_r(q_r) w along q_n, shape
    (r, r), mN/mm² (times the unit of ``w``)."""
    return _frame_terms(model, q, w, 0.0, 1.0)


def input_jacobian(model: Any, q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """∂(H_r(q_r) u⁺)/∂q_r, shape (r, r), mN/mm (u⁺ = max(u, 0)).

    Parameters
    ----------
    model : HyperReducedModel
    q : ndarray, shape (r,)
    u : ndarray, shape (m,)
        Cable tensions (mN), then cavity pressures (kPa).
    """
    p = _parts(model)
    r, nc = model.n_modes, model.n_cables
    q = np.asarray(q, dtype=np.float64)
    up = np.maximum(np.asarray(u, dtype=np.float64), 0.0)
    J = np.zeros((r, r))
    if nc and np.any(up[:nc] > 0) and len(p.link_point):
        _cable_jacobian(q, up, p.cable_ref, p.cable_map, p.cable_index, p.link_point,
                        p.link_other, p.pulls, p.cable_points, J)
    if model.n_cavities and np.any(up[nc:] > 0):
        xv = p.cavity_ref + p.cavity_map @ q                     # (V, 3)
        tri = np.asarray(model.cavity_triangles, dtype=np.int64)
        a, c = xv[tri[:, 1]] - xv[tri[:, 0]], xv[tri[:, 2]] - xv[tri[:, 0]]
        n = np.cross(a, c) / 6.0
        da = p.cavity_map[tri[:, 1]] - p.cavity_map[tri[:, 0]]
        dc = p.cavity_map[tri[:, 2]] - p.cavity_map[tri[:, 0]]
        # d(a × c) = da × c + a × dc, column by column of the (3, r) maps
        dn = (np.cross(da, c[:, :, None], axisa=1, axisb=1, axisc=1)
              + np.cross(a[:, :, None], dc, axisa=1, axisb=1, axisc=1)) / 6.0
        weight = up[nc + np.asarray(model.cavity_index, dtype=np.int64)]     # per vertex
        g = np.zeros_like(xv)
        dg = np.zeros((len(xv), 3, r))
        for col in range(3):
            np.add.at(g, tri[:, col], n)
            np.add.at(dg, tri[:, col], dn)
        # H column: Σ_v X_vᵀ g_v; its derivative Σ_v (dX_v/dq)ᵀ g_v is zero (X_v is constant)
        J += (p.cavity_map * weight[:, None, None]).reshape(-1, r).T @ dg.reshape(-1, r)
    return J


class StepJacobians:
    """The step's Jacobians at one state, in the state order x = [v; q].

    Attributes
    ----------
    A : ndarray, shape (2r, 2r)
        ∂x'/∂x.
    B : ndarray, shape (2r, m)
        ∂x'/∂u (the right derivative at u = 0: a tension at 0 may only grow).
    q_next, v_next : ndarray, shape (r,)
        The step's result from the same force and tangent (equal to
        :meth:`~softrom.core.hrom.HyperReducedModel.step` to round-off).
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, q_next: np.ndarray,
                 v_next: np.ndarray) -> None:
        self.A, self.B, self.q_next, self.v_next = A, B, q_next, v_next


def step_jacobians(model: Any, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> StepJacobians:
    """Exact Jacobians of ``model.step(q, v, u)`` (module docstring): one force and
    tangent assembly, the frames' derivative and one LU of the step matrix.

    Parameters
    ----------
    model : HyperReducedModel
    q, v : ndarray, shape (r,)
        Reduced positions (mm) and velocities (mm/s).
    u : ndarray, shape (m,)
        Inputs (mN, kPa).

    Returns
    -------
    StepJacobians
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    r = model.n_modes
    h, alpha, beta = model.dt, model.alpha, model.beta
    c1, c2 = 1.0 + h * alpha, h * (h + beta)
    f, K, H = model.force_tangent(q)
    M = model.mass
    up = np.maximum(u, 0.0)
    A = c1 * M + c2 * K
    lu = _lu(A)
    dv = _lu_solve(lu, h * (f - alpha * (M @ v) - (h + beta) * (K @ v) + H @ up))
    v1 = v + dv
    # h ∂f/∂q − c2 (∂K/∂q) v' + h ∂(H u⁺)/∂q, with ∂f/∂q = −K + G_f
    Nq = -h * K + _frame_terms(model, q, v1, h, -c2) + h * input_jacobian(model, q, u)
    Hu = H * (u >= 0.0)
    sol = _lu_solve(lu, np.hstack([M, Nq, h * Hu]))
    Dv, Dq, Du = sol[:, :r], sol[:, r:2 * r], sol[:, 2 * r:]
    Ax = np.empty((2 * r, 2 * r))
    Ax[:r, :r], Ax[:r, r:] = Dv, Dq
    Ax[r:, :r], Ax[r:, r:] = h * Dv, np.eye(r) + h * Dq
    Bx = np.vstack([Du, h * Du])
    return StepJacobians(Ax, Bx, q + h * v1, v1)


def _lu(A: np.ndarray) -> tuple:
    from scipy.linalg import lu_factor

    return lu_factor(A, check_finite=False)


def _lu_solve(lu: tuple, b: np.ndarray) -> np.ndarray:
    from scipy.linalg import lu_solve

    return lu_solve(lu, b, check_finite=False)
