"""POD-Galerkin reduced FEM with ECSW hyper-reduction: the model the ``ecsw`` stage fits and
the runtime steps (docs/method.md, hyper-reduction).

The reduced state is (q_r, v_r) with q = q_ref + U q_r, v = U v_r. One step is the FEM's
linearised backward Euler (docs/fem.md §6) projected on U:

    A_r  = (1 + h α) M_r + h (h + β) K_r(q),
    b_r  = h (f_r(q) − α M_r v_r − (h + β) K_r(q) v_r + H_r(q) max(u, 0)),
    v_r' = v_r + A_r⁻¹ b_r,   q_r' = q_r + h v_r',

with M_r = Uᵀ M U, f_r = f_0 − S_r q_r + Σ_e ξ_e U_eᵀ f_e(q) and
K_r = S_r + Σ_e ξ_e U_eᵀ K_e(q) U_e: the elastic force and tangent of the kept elements e
(weights ξ_e) from the FEM's own kernel (:func:`softrom.fem.kernels.corotational_add`),
gravity and the fixed-node springs projected exactly (f_0, S_r), the cables and cavities
evaluated at the nodes they are tied to. With all elements and ξ = 1 this is the Galerkin
projection of the FEM step.

Every element is evaluated on its own four copies of its nodes ("virtual nodes"), so the
kernel's CSR scatter becomes one dense 12 × 12 block per element and the forces one
12-vector: ``f_e`` and ``K_e`` come out per element, which is what the ECSW fit needs
(:meth:`ElementSet.reduced_forces`).

The step itself does not form the 12 × 12 blocks: an element's reduced tangent U_eᵀ R̂ K_e R̂ᵀ U_e
is V eᵀ C e with e the (6, r) strains of the basis rotated into the element's current frame, so
the kept elements' tangents are P Pᵀ for six columns of P per element; what of e does not
change with q_r (the basis' rest-frame gradient, the factor of C) is computed once. The
elements are taken in blocks of :data:`BLOCK`, every per-element quantity laid out
element-fastest within its block, so that the loops over a block's elements (strains,
stresses, and per mode the strains of the basis, the force and the columns of P) vectorise
over the elements; only the frames (:func:`softrom.fem.kernels.element_frame`) are computed
element by element. One compiled call (:func:`_step`) does the whole step into preallocated
buffers: forces, tangent, input matrix and the Cholesky solve of the symmetric positive
definite A_r.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numba as nb
import numpy as np
from softrom.fem.kernels import (
    corotational_add,
    element_frame,
    lame,
    local_rest,
    rest_frames,
    shape_gradients,
)

__all__ = ["ElementSet", "HyperReducedModel", "element_set", "reduced_model", "MODEL_ARRAYS"]


@dataclass(frozen=True)
class ElementSet:
    """Rest geometry of a set of corotational tets, each on its own copies of its nodes.

    Attributes
    ----------
    nodes : ndarray, shape (k, 4), int64
        Node of each element corner (indices into the positions passed to the methods).
    grads : ndarray, shape (k, 4, 3)
        Shape-function gradients in the rest element frame, 1/mm.
    volume : ndarray, shape (k,)
        Rest volume times the element's weight, mm³ (force and tangent are linear in it).
    p_local : ndarray, shape (k, 4, 3)
        Rest positions in the rest element frame, mm.
    lame : ndarray, shape (k, 2)
        Lamé constants (λ, μ) of each element's material, kPa.
    """

    nodes: np.ndarray
    grads: np.ndarray
    volume: np.ndarray
    p_local: np.ndarray
    lame: np.ndarray
    _groups: list = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = len(self.nodes)
        virtual = np.arange(4 * k, dtype=np.int64).reshape(k, 4)
        e = np.arange(k, dtype=np.int32)[:, None]
        ab = np.arange(16, dtype=np.int32)
        # entry (3a, 3b) of element e's dense block, rows of 12 (see corotational's `base`)
        base = (144 * e + 36 * (ab // 4) + 3 * (ab % 4)).astype(np.int32)
        groups = []
        values, which = np.unique(self.lame, axis=0, return_inverse=True)
        for g, (lam, mu) in enumerate(values):
            sel = np.flatnonzero(which.ravel() == g)
            groups.append(tuple(np.ascontiguousarray(a[sel]) for a in (
                virtual, self.grads, self.volume, self.p_local, base)) + (float(lam), float(mu)))
        object.__setattr__(self, "_groups", groups)
        object.__setattr__(self, "_row_len", np.full(4 * k, 12, dtype=np.int32))

    def __len__(self) -> int:
        return len(self.nodes)

    def forces(self, x: np.ndarray, with_tangent: bool = True
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """Elastic force and tangent of every element at node positions x.

        Parameters
        ----------
        x : ndarray, shape (n, 3)
            Node positions, mm (``nodes`` index its rows).
        with_tangent
            Also the tangents.

        Returns
        -------
        f : ndarray, shape (k, 12)
            Each element's nodal forces, mN, (corner, xyz) order.
        K : ndarray, shape (k, 12, 12) or None
            Each element's corotational tangent R̂ K_e R̂ᵀ, mN/mm.
        """
        return self.corner_forces(np.ascontiguousarray(x[self.nodes.ravel()]), with_tangent)

    def corner_forces(self, xv: np.ndarray, with_tangent: bool = True
                      ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`forces` from the positions of every element's corners, shape (4k, 3), mm
        (element e's corners in rows 4e … 4e + 3)."""
        k = len(self.nodes)
        f = np.zeros(12 * k)
        kdata = np.zeros(144 * k if with_tangent else 0)
        for virtual, grads, volume, p_local, base, lam, mu in self._groups:
            corotational_add(xv, virtual, grads, volume, p_local, lam, mu, base, self._row_len,
                             f, kdata, with_tangent)
        return f.reshape(k, 12), (kdata.reshape(k, 12, 12) if with_tangent else None)

    def reduced_forces(self, x: np.ndarray, basis: np.ndarray) -> np.ndarray:
        """g_e = U_eᵀ f_e(x) of every element, shape (r, k), mN.

        Parameters
        ----------
        x : ndarray, shape (n, 3)
            Node positions, mm.
        basis : ndarray, shape (n, 3, r)
            The basis rows of the nodes.
        """
        f, _ = self.forces(x, with_tangent=False)
        Ue = basis[self.nodes].reshape(len(self.nodes), 12, -1)
        return np.einsum("ekr,ek->re", Ue, f)

    def subset(self, index: np.ndarray, weights: np.ndarray | None = None) -> ElementSet:
        """The elements ``index`` (their volumes times ``weights``)."""
        index = np.asarray(index, dtype=np.int64)
        w = np.ones(len(index)) if weights is None else np.asarray(weights, dtype=np.float64)
        return ElementSet(self.nodes[index], self.grads[index], self.volume[index] * w,
                          self.p_local[index], self.lame[index])


def element_set(robot: Any) -> tuple[ElementSet, np.ndarray]:
    """Every element force field of a robot: its tets, then the tets of each material layer.

    A material layer is a second force field on the tets its box selects (docs/fem.md §4,
    material layers): its tets appear a second time, with the layer's Lamé constants.

    Parameters
    ----------
    robot : softrom.fem.Robot

    Returns
    -------
    elements : ElementSet
        ``nodes`` are global node indices; weights 1.
    tet : ndarray, shape (k,), int64
        The mesh tet of each element.
    """
    pts = np.ascontiguousarray(robot.points, dtype=np.float64)
    tets = np.ascontiguousarray(robot.tets, dtype=np.int64)
    grads, volume = shape_gradients(pts, tets)
    r0 = rest_frames(pts, tets)
    grads = np.ascontiguousarray(np.einsum("eki,eak->eai", r0, grads))
    p_local = local_rest(pts, tets, r0)
    tet = [np.arange(len(tets))]
    lames = [np.tile(lame(robot.young_modulus, robot.poisson_ratio), (len(tets), 1))]
    for m in robot.materials:
        sel = np.asarray(m.tets, dtype=np.int64)
        tet.append(sel)
        lames.append(np.tile(lame(m.young_modulus, m.poisson_ratio), (len(sel), 1)))
    tet = np.concatenate(tet)
    return ElementSet(tets[tet], grads[tet], volume[tet], p_local[tet],
                      np.concatenate(lames)), tet


@nb.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _positions_by_mode(q: np.ndarray, ref: np.ndarray, basis_t: np.ndarray,
                       x: np.ndarray) -> None:
    """x = q_ref + U q_r at the active nodes (n, 3), mm, from the basis by mode, ``basis_t``
    (r, ≥ 3n): contiguous
    multiply-adds over all nodes, four modes per pass (one load and store of x per four
    products), where the node-major order needs a short dot product per coordinate."""
    flat, ref_flat = x.reshape(-1), ref.reshape(-1)
    n, r = flat.shape[0], q.shape[0]
    flat[:] = ref_flat
    for m in range(0, r - 3, 4):
        q0, q1, q2, q3 = q[m], q[m + 1], q[m + 2], q[m + 3]
        b0, b1, b2, b3 = basis_t[m], basis_t[m + 1], basis_t[m + 2], basis_t[m + 3]
        for j in range(n):
            flat[j] += b0[j] * q0 + b1[j] * q1 + b2[j] * q2 + b3[j] * q3
    for m in range(r - r % 4, r):
        qm = q[m]
        row = basis_t[m]
        for j in range(n):
            flat[j] += row[j] * qm


#: Elements per block of the element-fastest layouts (:func:`_elastic`). A loop over a block's
#: elements vectorises only if its length is a compile-time constant (its accesses then lie
#: at fixed distances from each other, one run-time alias check per array) of at least 16
#: (below that, LLVM does not emit the checks).
BLOCK = 16

#: Rows of an element's constants in ``coef`` (:func:`_elastic`): the lower triangle of
#: √V L, √(μV), λV, μV, the rest-frame gradients g_a,k (row 9 + 3a + k) and the rest
#: strain offset ε_0 (row 21 + 3i + k).
N_COEF = 30

#: Rows of an element's scratch in ``rs``: R[l, j] (row 3l + j), the stresses s (9 … 14)
#: and the corner positions x_a (row 15 + 3a + d).
N_SCRATCH = 27


def _n_blocks(k: int) -> int:
    """Blocks of :data:`BLOCK` elements for k elements (the last one zero-padded)."""
    return -(-k // BLOCK)


@nb.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _element_stresses(x: np.ndarray, nodes: np.ndarray, coef: np.ndarray, rot: np.ndarray,
                      rs: np.ndarray) -> None:
    """Every element's frame R and stress into ``rs`` (module constants for the rows).

    The frames, element by element (:func:`softrom.fem.kernels.element_frame`), with the
    corner positions gathered beside them; then, block by block in a loop that vectorises
    over the elements, F = Σ_a x_a g_aᵀ, the strain ε = sym(Rᵀ F) − ε_0 and
    s = −V (σ₁₁, σ₂₂, σ₃₃, σ₁₂, σ₁₃, σ₂₃), mN/mm (paired with the strain rows E of
    :func:`_elastic`). ``rot`` (3, 3) is scratch; the padding of the last block is only read.

    Parameters
    ----------
    x : ndarray, shape (n, 3)
        Active-node positions, mm.
    nodes : ndarray, shape (k, 4), int64
    coef : ndarray, shape (⌈k/B⌉, N_COEF B)
        Element e = B b + i's constant c in ``coef[b, B c + i]`` (:data:`N_COEF`).
    rot : ndarray, shape (3, 3)
    rs : ndarray, shape (⌈k/B⌉, N_SCRATCH B)
        Output, element e's row c in ``rs[b, B c + i]`` (:data:`N_SCRATCH`).
    """
    B = BLOCK
    for e in range(nodes.shape[0]):
        b, i = e // B, e % B
        element_frame(x, nodes[e, 0], nodes[e, 1], nodes[e, 2], rot)
        for l in range(3):
            for j in range(3):
                rs[b, (3 * l + j) * B + i] = rot[l, j]
        for a in range(4):
            n = nodes[e, a]
            for d in range(3):
                rs[b, (15 + 3 * a + d) * B + i] = x[n, d]
    for b in range(rs.shape[0]):
        for i in range(B):
            R00, R01, R02 = rs[b, i], rs[b, B + i], rs[b, 2 * B + i]
            R10, R11, R12 = rs[b, 3 * B + i], rs[b, 4 * B + i], rs[b, 5 * B + i]
            R20, R21, R22 = rs[b, 6 * B + i], rs[b, 7 * B + i], rs[b, 8 * B + i]
            # F[l, k] = Σ_a x_a,l g_a,k
            F00 = F01 = F02 = F10 = F11 = F12 = F20 = F21 = F22 = 0.0
            for a in range(4):
                x0 = rs[b, (15 + 3 * a) * B + i]
                x1 = rs[b, (16 + 3 * a) * B + i]
                x2 = rs[b, (17 + 3 * a) * B + i]
                g0 = coef[b, (9 + 3 * a) * B + i]
                g1 = coef[b, (10 + 3 * a) * B + i]
                g2 = coef[b, (11 + 3 * a) * B + i]
                F00 += x0 * g0
                F01 += x0 * g1
                F02 += x0 * g2
                F10 += x1 * g0
                F11 += x1 * g1
                F12 += x1 * g2
                F20 += x2 * g0
                F21 += x2 * g1
                F22 += x2 * g2
            # (Rᵀ F − ε_0)[i', k]: its diagonal and the symmetric sums of its off-diagonals
            e00 = R00 * F00 + R10 * F10 + R20 * F20 - coef[b, 21 * B + i]
            e11 = R01 * F01 + R11 * F11 + R21 * F21 - coef[b, 25 * B + i]
            e22 = R02 * F02 + R12 * F12 + R22 * F22 - coef[b, 29 * B + i]
            e01 = (R00 * F01 + R10 * F11 + R20 * F21 + R01 * F00 + R11 * F10 + R21 * F20
                   - coef[b, 22 * B + i] - coef[b, 24 * B + i])
            e02 = (R00 * F02 + R10 * F12 + R20 * F22 + R02 * F00 + R12 * F10 + R22 * F20
                   - coef[b, 23 * B + i] - coef[b, 27 * B + i])
            e12 = (R01 * F02 + R11 * F12 + R21 * F22 + R02 * F01 + R12 * F11 + R22 * F21
                   - coef[b, 26 * B + i] - coef[b, 28 * B + i])
            lv, mv = coef[b, 7 * B + i], coef[b, 8 * B + i]
            tr = lv * (e00 + e11 + e22)
            rs[b, 9 * B + i] = -(tr + 2.0 * mv * e00)
            rs[b, 10 * B + i] = -(tr + 2.0 * mv * e11)
            rs[b, 11 * B + i] = -(tr + 2.0 * mv * e22)
            rs[b, 12 * B + i] = -mv * e01
            rs[b, 13 * B + i] = -mv * e02
            rs[b, 14 * B + i] = -mv * e12


@nb.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _elastic(q: np.ndarray, x: np.ndarray, ref: np.ndarray, basis_t: np.ndarray,
             nodes: np.ndarray, W: np.ndarray, coef: np.ndarray, f: np.ndarray, K: np.ndarray,
             P: np.ndarray, rs: np.ndarray, rot: np.ndarray) -> None:
    """Reduced elastic force Σ_e U_eᵀ f_e into ``f`` and tangent Σ_e U_eᵀ K_e U_e into ``K``.

    With W_e[k, l] = Σ_a g_a,k U_a,l (the rest-frame gradient of the basis, (3, 3, r)) and
    R the element's current frame, ê_ik = Σ_l R_li W_e[k, l] is the local displacement
    gradient of every mode; its strain rows E = (ê_11, ê_22, ê_33, ê_12 + ê_21, ê_13 + ê_31,
    ê_23 + ê_32) (6, r). The element's strain is ε = sym(Rᵀ F) − ε_0 with
    F = Σ_a x_a g_aᵀ, its reduced force −V Σ_ik σ_ik e_ik = Σ_j s_j E_j, and its reduced
    tangent U_eᵀ R̂ K_e R̂ᵀ U_e = V eᵀ C e = p_eᵀ p_e with the six rows p_e = T_e E (T_e:
    √V Lᵀ on the normal strains, L Lᵀ the normal-strain block [[λ + 2μ, λ, λ], …], and
    √(μV) on the shears). The rows of all elements, stacked as the columns of ``P``, give
    the tangent as one symmetric product P Pᵀ.

    R and s come first (:func:`_element_stresses`); then, for every mode and block of
    B = :data:`BLOCK` elements, one loop over the block computes E, the force's sum and the
    six columns of P of each element. Everything these loops read or write is laid out
    element-fastest within its block, so they vectorise over the elements. The last block
    is padded with elements of zero W and ``coef``: their columns of P and their force are
    zero.

    Parameters
    ----------
    q : ndarray, shape (r,)
    x : ndarray, shape (n, 3)
        Scratch: the active nodes' positions, mm (overwritten).
    ref, basis_t : ndarray, shapes (n, 3), (r, ≥ 3n)
        q_ref and the basis rows of the active nodes, by mode (columns past 3n unused).
    nodes : ndarray, shape (k, 4), int64
    W : ndarray, shape (⌈k/B⌉, r, 9 B)
        W_e[k, l] of mode m in ``W[b, m, B (3k + l) + i]``, e = B b + i (a block's modes
        contiguous), 1/mm · (basis units).
    coef : ndarray, shape (⌈k/B⌉, N_COEF B)
        Each element's constants (:data:`N_COEF`; V its weighted rest volume, mm³, λ, μ kPa,
        g 1/mm).
    f : ndarray, shape (r,)
        Output, mN (overwritten).
    K : ndarray, shape (r, r)
        Output, mN/mm (overwritten, both triangles).
    P : ndarray, shape (r, 6 B ⌈k/B⌉)
        Output: the tangent's factor, K = P Pᵀ, element e's row j in column B (6 b + j) + i
        (overwritten).
    rs, rot : ndarray, shapes (⌈k/B⌉, N_SCRATCH B), (3, 3)
        Scratch: every element's R, s and corner positions (:func:`_element_stresses`; the
        padding zero), and one frame.
    """
    B = BLOCK
    n_blocks, r = W.shape[0], W.shape[1]
    _positions_by_mode(q, ref, basis_t, x)
    _element_stresses(x, nodes, coef, rot, rs)
    f[:] = 0.0
    # blocks outermost: a block's frames, stresses and constants stay in cache for all modes
    for b in range(n_blocks):
        p = 6 * B * b
        for m in range(r):
            acc = 0.0
            for i in range(B):
                R00, R01, R02 = rs[b, i], rs[b, B + i], rs[b, 2 * B + i]
                R10, R11, R12 = rs[b, 3 * B + i], rs[b, 4 * B + i], rs[b, 5 * B + i]
                R20, R21, R22 = rs[b, 6 * B + i], rs[b, 7 * B + i], rs[b, 8 * B + i]
                W00, W01, W02 = W[b, m, i], W[b, m, B + i], W[b, m, 2 * B + i]
                W10, W11, W12 = W[b, m, 3 * B + i], W[b, m, 4 * B + i], W[b, m, 5 * B + i]
                W20, W21, W22 = W[b, m, 6 * B + i], W[b, m, 7 * B + i], W[b, m, 8 * B + i]
                E0 = R00 * W00 + R10 * W01 + R20 * W02
                E1 = R01 * W10 + R11 * W11 + R21 * W12
                E2 = R02 * W20 + R12 * W21 + R22 * W22
                E3 = R00 * W10 + R10 * W11 + R20 * W12 + R01 * W00 + R11 * W01 + R21 * W02
                E4 = R00 * W20 + R10 * W21 + R20 * W22 + R02 * W00 + R12 * W01 + R22 * W02
                E5 = R01 * W20 + R11 * W21 + R21 * W22 + R02 * W10 + R12 * W11 + R22 * W12
                acc += (rs[b, 9 * B + i] * E0 + rs[b, 10 * B + i] * E1
                        + rs[b, 11 * B + i] * E2 + rs[b, 12 * B + i] * E3
                        + rs[b, 13 * B + i] * E4 + rs[b, 14 * B + i] * E5)
                sh = coef[b, 6 * B + i]
                P[m, p + i] = coef[b, i] * E0 + coef[b, B + i] * E1 + coef[b, 3 * B + i] * E2
                P[m, p + B + i] = coef[b, 2 * B + i] * E1 + coef[b, 4 * B + i] * E2
                P[m, p + 2 * B + i] = coef[b, 5 * B + i] * E2
                P[m, p + 3 * B + i] = sh * E3
                P[m, p + 4 * B + i] = sh * E4
                P[m, p + 5 * B + i] = sh * E5
            f[m] += acc
    _gram(P, K)


@nb.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _gram(P: np.ndarray, K: np.ndarray) -> None:
    """K = P[:r] P[:r]ᵀ for P (≥ r, n) and K (r, r), in 3 × 3 tiles of the upper triangle
    (nine dot products sharing their loads), then mirrored."""
    r, n = K.shape[0], P.shape[1]
    for i in range(0, r, 3):
        i1, i2 = min(i + 1, r - 1), min(i + 2, r - 1)
        for j in range(i, r, 3):
            j1, j2 = min(j + 1, r - 1), min(j + 2, r - 1)
            a00 = a01 = a02 = a10 = a11 = a12 = a20 = a21 = a22 = 0.0
            for p in range(n):
                x0, x1, x2 = P[i, p], P[i1, p], P[i2, p]
                y0, y1, y2 = P[j, p], P[j1, p], P[j2, p]
                a00 += x0 * y0
                a01 += x0 * y1
                a02 += x0 * y2
                a10 += x1 * y0
                a11 += x1 * y1
                a12 += x1 * y2
                a20 += x2 * y0
                a21 += x2 * y1
                a22 += x2 * y2
            K[i, j], K[i, j1], K[i, j2] = a00, a01, a02
            K[i1, j], K[i1, j1], K[i1, j2] = a10, a11, a12
            K[i2, j], K[i2, j1], K[i2, j2] = a20, a21, a22
    for i in range(r):
        for j in range(i):
            K[i, j] = K[j, i]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _input_matrix(q: np.ndarray, cable_ref: np.ndarray, cable_map: np.ndarray,
                  cable_links: np.ndarray, pulls: np.ndarray, cavity_ref: np.ndarray,
                  cavity_map: np.ndarray, cavity_index: np.ndarray, triangles: np.ndarray,
                  p: np.ndarray, g: np.ndarray, H: np.ndarray) -> None:
    """H_r = Uᵀ H(q) into ``H`` (r, m), overwritten (docs/fem.md §7).

    A cable's column is Σ_points Pᵀ (unit(prev − p) + unit(next − p)), a cavity's
    Σ_vertices Pᵀ ∇V, P a point's affine map (3, r) (``*_map``, ``*_ref``: p = ref + P q) and
    ∇V the volume gradient, Σ over the vertex's triangles of (x₁ − x₀) × (x₂ − x₀)/6.
    ``cable_links`` (P, 3) holds each cable point's cable, previous and next path vertex (a
    point < P, a pull point P + cable, or −1); ``p`` (P + V, 3) and ``g`` (V, 3) are scratch.
    """
    n_points, n_vertices, r = cable_map.shape[0], cavity_map.shape[0], q.shape[0]
    n_cables = pulls.shape[0]
    H[:, :] = 0.0
    for k in range(n_points):
        for d in range(3):
            s = cable_ref[k, d]
            for m in range(r):
                s += cable_map[k, d, m] * q[m]
            p[k, d] = s
    for k in range(n_points):
        J0 = J1 = J2 = 0.0
        for other in (cable_links[k, 1], cable_links[k, 2]):
            if other < 0:
                continue
            if other >= n_points:
                o = pulls[other - n_points]
            else:
                o = p[other]
            g0, g1, g2 = o[0] - p[k, 0], o[1] - p[k, 1], o[2] - p[k, 2]
            norm = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
            J0 += g0 / norm
            J1 += g1 / norm
            J2 += g2 / norm
        c = cable_links[k, 0]
        for m in range(r):
            H[m, c] += cable_map[k, 0, m] * J0 + cable_map[k, 1, m] * J1 + cable_map[k, 2, m] * J2
    if n_vertices == 0:
        return
    xv = p[n_points:]
    for k in range(n_vertices):
        for d in range(3):
            s = cavity_ref[k, d]
            for m in range(r):
                s += cavity_map[k, d, m] * q[m]
            xv[k, d] = s
    g[:, :] = 0.0
    for t in range(triangles.shape[0]):
        a, b, c = triangles[t, 0], triangles[t, 1], triangles[t, 2]
        u0, u1, u2 = xv[b, 0] - xv[a, 0], xv[b, 1] - xv[a, 1], xv[b, 2] - xv[a, 2]
        w0, w1, w2 = xv[c, 0] - xv[a, 0], xv[c, 1] - xv[a, 1], xv[c, 2] - xv[a, 2]
        n0 = (u1 * w2 - u2 * w1) / 6.0
        n1 = (u2 * w0 - u0 * w2) / 6.0
        n2 = (u0 * w1 - u1 * w0) / 6.0
        for vtx in (a, b, c):
            g[vtx, 0] += n0
            g[vtx, 1] += n1
            g[vtx, 2] += n2
    for k in range(n_vertices):
        col = n_cables + cavity_index[k]
        for m in range(r):
            H[m, col] += (cavity_map[k, 0, m] * g[k, 0] + cavity_map[k, 1, m] * g[k, 1]
                          + cavity_map[k, 2, m] * g[k, 2])


# no fastmath: it would assume the pivots finite and drop the test of them
@nb.njit(cache=True, nogil=True, error_model="numpy")
def _cholesky_solve(A: np.ndarray, b: np.ndarray) -> bool:
    """b ← A⁻¹ b for A symmetric positive definite (its upper triangle is read; A is
    overwritten by its Cholesky factor Lᵀ, in the upper triangle). False if a pivot is not
    positive (b is then not a solution)."""
    r = b.shape[0]
    for j in range(r):
        s = A[j, j]
        for k in range(j):
            s -= A[k, j] * A[k, j]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, r):
            s = A[j, i]
            for k in range(j):
                s -= A[k, j] * A[k, i]
            A[j, i] = s / d
    for i in range(r):              # L y = b, L the transpose of the stored factor
        s = b[i]
        for k in range(i):
            s -= A[k, i] * b[k]
        b[i] = s / A[i, i]
    for i in range(r - 1, -1, -1):  # Lᵀ x = y
        s = b[i]
        for k in range(i + 1, r):
            s -= A[i, k] * b[k]
        b[i] = s / A[i, i]
    return True


def _aligned(a: np.ndarray) -> np.ndarray:
    """A C-contiguous float64 copy of ``a`` starting on a 64-byte boundary (a cache line).

    numpy aligns to 16 bytes only; the kernels' 256-bit loads and stores from rows of a
    multiple of 4 doubles then straddle two cache lines in every other access."""
    buf = np.empty(a.size + 8)
    start = (-buf.ctypes.data % 64) // 8
    out = buf[start:start + a.size].reshape(a.shape)
    out[...] = a
    return out


def _blocked(a: np.ndarray) -> np.ndarray:
    """(r, B n, C) → (r, C B n): entry c of element e = B b + i moves to column
    B (C b + c) + i (n blocks of B = :data:`BLOCK` elements, each element-fastest)."""
    r, k, c = a.shape
    return np.ascontiguousarray(
        a.reshape(r, k // BLOCK, BLOCK, c).transpose(0, 1, 3, 2).reshape(r, c * k))


def _work_size(r: int, n_inputs: int, n_blocks: int) -> int:
    """Length of :func:`_step`'s scratch for r modes, m inputs and blocks of elements."""
    return 2 * r * r + r * n_inputs + 2 * r + N_SCRATCH * BLOCK * n_blocks + 9


@nb.njit(cache=True, nogil=True, inline="always")
def _work_views(work: np.ndarray, r: int, n_inputs: int, n_blocks: int) -> tuple:
    """K (r, r), A (r, r), H (r, m), rhs (r,), f (r,), the elements' scratch
    (n_blocks, N_SCRATCH B) and one frame (3, 3), views of ``work``."""
    # the elements' scratch first: on the (aligned) start of ``work`` for any r and m
    s = N_SCRATCH * BLOCK * n_blocks
    a, b = s + r * r, s + 2 * r * r
    c = b + r * n_inputs
    d = c + 2 * r
    return (work[s:a].reshape(r, r), work[a:b].reshape(r, r),
            work[b:c].reshape(r, n_inputs), work[c:c + r], work[c + r:d],
            work[:s].reshape(n_blocks, N_SCRATCH * BLOCK), work[d:d + 9].reshape(3, 3))


@nb.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _step(q: np.ndarray, v: np.ndarray, u: np.ndarray, x: np.ndarray, ref: np.ndarray,
          basis_t: np.ndarray, nodes: np.ndarray, W: np.ndarray, coef: np.ndarray,
          reduced: np.ndarray, cable_ref: np.ndarray,
          cable_map: np.ndarray, cable_links: np.ndarray, pulls: np.ndarray,
          cavity_ref: np.ndarray, cavity_map: np.ndarray, cavity_index: np.ndarray,
          triangles: np.ndarray, work: np.ndarray, P: np.ndarray, p: np.ndarray,
          g: np.ndarray, h: float, alpha: float, beta: float, out: np.ndarray) -> bool:
    """One reduced linearised backward-Euler step (q, v) → ``out`` = [q'; v'] (2r,).

    ``reduced`` (2r + 1, r) stacks M_r, S_r and f_0ᵀ; ``work`` (:func:`_work_size`) is
    scratch for K, A, H, f, the right-hand side, the elements' and one frame, ``P``
    (r, 6 B ⌈k/B⌉) for the tangent's factor; h (s), α (1/s), β (s). The other arrays are
    :func:`_elastic`'s and :func:`_input_matrix`'s. False if A is not positive definite
    (``out`` then undefined).
    """
    r, n_in = q.shape[0], u.shape[0]
    K, A, H, rhs, f, rs, rot = _work_views(work, r, n_in, coef.shape[0])
    _elastic(q, x, ref, basis_t, nodes, W, coef, f, K, P, rs, rot)
    _input_matrix(q, cable_ref, cable_map, cable_links, pulls, cavity_ref, cavity_map,
                  cavity_index, triangles, p, g, H)
    c1, c2, hb = 1.0 + h * alpha, h * (h + beta), h + beta
    for i in range(r):
        s = reduced[2 * r, i] + f[i]
        for j in range(r):
            M, S = reduced[i, j], reduced[r + i, j]
            k = S + K[i, j]
            A[i, j] = c1 * M + c2 * k
            s -= S * q[j] + alpha * M * v[j] + hb * k * v[j]
        for j in range(n_in):
            s += H[i, j] * max(u[j], 0.0)
        rhs[i] = h * s
    if not _cholesky_solve(A, rhs):
        return False
    for i in range(r):
        out[r + i] = v[i] + rhs[i]
        out[i] = q[i] + h * out[r + i]
    return True


#: The arrays a :class:`HyperReducedModel` is made of, as the ``ecsw`` artifact stores them.
MODEL_ARRAYS = ("node_basis", "node_ref", "active_nodes", "element_nodes", "element_grads",
                "element_volume", "element_p_local", "element_lame", "mass", "force0", "spring",
                "cable_nodes", "cable_weights", "cable_index", "cable_prev", "cable_next",
                "pull_points", "cavity_nodes", "cavity_weights", "cavity_index",
                "cavity_triangles", "output_nodes")


class HyperReducedModel:
    """The reduced implicit-Euler step on a weighted subset of the elements.

    Parameters
    ----------
    node_basis : ndarray, shape (n, 3, r)
        Rows of the basis U at the model's active nodes (those of the kept elements, the
        cable points, the cavity vertices and the outputs).
    node_ref : ndarray, shape (n, 3)
        q_ref at those nodes, mm.
    active_nodes : ndarray, shape (n,)
        The mesh node of each active node.
    element_nodes, element_grads, element_volume, element_p_local, element_lame
        The kept elements (:class:`ElementSet`; volumes already times the weights), nodes as
        active-node indices.
    mass : ndarray, shape (r, r)
        M_r = Uᵀ M U, kg.
    force0 : ndarray, shape (r,)
        Uᵀ (gravity + spring force at q_ref), mN.
    spring : ndarray, shape (r, r)
        S_r = k_s U_fᵀ U_f of the fixed-node springs, mN/mm.
    cable_nodes, cable_weights : ndarray, shape (P, 4)
        Active nodes and barycentric weights of every cable point.
    cable_index : ndarray, shape (P,)
        Cable of each point.
    cable_prev, cable_next : ndarray, shape (P,)
        The path's vertex before and after each point: a point (< P), a pull point
        (P + cable), or −1 (none).
    pull_points : ndarray, shape (c, 3)
        The cables' fixed pull points, mm (NaN for a cable without one).
    cavity_nodes, cavity_weights : ndarray, shape (V, 4)
        Active nodes and weights of every cavity vertex.
    cavity_index : ndarray, shape (V,)
    cavity_triangles : ndarray, shape (T, 3)
        Vertex indices, normals out of the cavity.
    output_nodes : ndarray, shape (1 + k,)
        Active-node index of the end effector, then of the measured nodes.
    dt, rayleigh_mass, rayleigh_stiffness : float
        h (s), α (1/s), β (s).
    """

    def __init__(self, *, dt: float, rayleigh_mass: float, rayleigh_stiffness: float,
                 **arrays: np.ndarray) -> None:
        missing = [n for n in MODEL_ARRAYS if n not in arrays]
        if missing:
            raise ValueError(f"HyperReducedModel: missing {', '.join(missing)}")
        for name in MODEL_ARRAYS:
            setattr(self, name, np.asarray(arrays[name]))
        self.dt, self.alpha, self.beta = float(dt), float(rayleigh_mass), float(rayleigh_stiffness)
        self.n_modes = int(self.node_basis.shape[2])
        self.n_cables = int(len(self.pull_points))
        self.n_cavities = int(self.cavity_index.max() + 1) if len(self.cavity_index) else 0
        self.n_inputs = self.n_cables + self.n_cavities
        self.elements = ElementSet(self.element_nodes.astype(np.int64), self.element_grads,
                                   self.element_volume, self.element_p_local, self.element_lame)
        r = self.n_modes
        self._flat_basis = np.ascontiguousarray(self.node_basis.reshape(-1, r))
        self._flat_ref = self.node_ref.ravel()
        self._basis = np.ascontiguousarray(self.node_basis, dtype=np.float64)
        self._ref = np.ascontiguousarray(self.node_ref, dtype=np.float64)
        # rows padded to whole cache lines, so that every row starts on one
        n3 = 3 * self.n_nodes
        self._basis_t = _aligned(np.zeros((r, -(-n3 // 8) * 8)))
        self._basis_t[:, :n3] = self._basis.reshape(-1, r).T
        el = self.elements
        # what of an element's force and tangent does not change with q_r (see _elastic): the
        # basis' rest-frame gradient, the rest strain offset, the factor of the normal-strain
        # stiffness and the weighted Lamé constants; what the loop over the elements reads,
        # element-fastest
        k, n_blocks = len(el), _n_blocks(len(el))
        W = np.zeros((r, n_blocks * BLOCK, 9))
        W[:, :k] = np.einsum("eak,ealm->mekl", el.grads, self._basis[el.nodes]).reshape(r, k, 9)
        self._W = _aligned(_blocked(W).reshape(r, n_blocks, 9 * BLOCK).transpose(1, 0, 2))
        lam, mu, vol = el.lame[:, 0], el.lame[:, 1], el.volume
        normal = lam[:, None, None] * np.ones((3, 3)) + 2.0 * mu[:, None, None] * np.eye(3)
        chol = np.sqrt(vol)[:, None, None] * np.linalg.cholesky(normal)
        strain0 = np.einsum("eai,eak->eik", el.p_local, el.grads)
        coef = np.zeros((n_blocks * BLOCK, N_COEF))
        coef[:k] = np.column_stack([chol[:, [0, 1, 1, 2, 2, 2], [0, 0, 1, 0, 1, 2]],
                                    np.sqrt(mu * vol), lam * vol, mu * vol,
                                    el.grads.reshape(k, 12), strain0.reshape(k, 9)])
        self._coef = _aligned(_blocked(coef[None])[0].reshape(n_blocks, N_COEF * BLOCK))
        self._nodes = np.ascontiguousarray(el.nodes, dtype=np.int64)
        self._reduced = np.ascontiguousarray(np.vstack([self.mass, self.spring,
                                                        self.force0[None]]), dtype=np.float64)
        # a cable point or cavity vertex is affine in q_r: p = Σ_j w_j (q_ref,j + U_j q_r)
        cn = self.cable_nodes.astype(np.int64)
        self._cable_map = np.ascontiguousarray(
            np.einsum("kj,kjdr->kdr", self.cable_weights, self._basis[cn]))
        self._cable_ref = np.ascontiguousarray(
            np.einsum("kj,kjd->kd", self.cable_weights, self._ref[cn]))
        self._cable_links = np.ascontiguousarray(np.column_stack(
            [self.cable_index, self.cable_prev, self.cable_next]).astype(np.int64))
        self._pulls = np.ascontiguousarray(self.pull_points, dtype=np.float64).reshape(-1, 3)
        vn = self.cavity_nodes.astype(np.int64)
        self._cavity_map = np.ascontiguousarray(
            np.einsum("kj,kjdr->kdr", self.cavity_weights, self._basis[vn]))
        self._cavity_ref = np.ascontiguousarray(
            np.einsum("kj,kjd->kd", self.cavity_weights, self._ref[vn]))
        self._cavity_index = np.ascontiguousarray(self.cavity_index, dtype=np.int64)
        self._triangles = np.ascontiguousarray(self.cavity_triangles,
                                               dtype=np.int64).reshape(-1, 3)
        self._x = _aligned(np.zeros((self.n_nodes, 3)))
        self._points = np.empty((len(cn) + len(vn), 3))
        self._grad_v = np.empty((len(vn), 3))
        # zeros: the padding of the last block must be finite (it multiplies zeros)
        self._work = _aligned(np.zeros(_work_size(r, self.n_inputs, n_blocks)))
        self._P = _aligned(np.zeros((r, 6 * BLOCK * n_blocks)))
        self._out_rows = self.node_basis[self.output_nodes.astype(np.int64)]       # (o, 3, r)
        self._out_ref = self.node_ref[self.output_nodes.astype(np.int64)]
        # the model's side of every step call, gathered once
        self._step_args = (self._x, self._ref, self._basis_t, self._nodes, self._W, self._coef,
                           self._reduced, self._cable_ref, self._cable_map, self._cable_links,
                           self._pulls, self._cavity_ref, self._cavity_map, self._cavity_index,
                           self._triangles, self._work, self._P, self._points, self._grad_v,
                           self.dt, self.alpha, self.beta)

    # --------------------------------------------------------------- construction / storage
    def arrays(self) -> dict[str, np.ndarray]:
        """The model's arrays by their :data:`MODEL_ARRAYS` names."""
        return {n: getattr(self, n) for n in MODEL_ARRAYS}

    @property
    def n_elements(self) -> int:
        """Number of kept elements."""
        return len(self.elements)

    @property
    def n_nodes(self) -> int:
        """Number of active nodes."""
        return int(len(self.node_ref))

    # --------------------------------------------------------------- physics
    def positions(self, q: np.ndarray) -> np.ndarray:
        """Active-node positions q_ref + U q_r, shape (n, 3), mm."""
        return (self._flat_ref + self._flat_basis @ q).reshape(-1, 3)

    def force_tangent(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """f_r(q_r) (r,) mN, K_r(q_r) (r, r) mN/mm and H_r(q_r) (r, m) at reduced positions."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        K, _, _, _, f, rs, rot = self._views()
        _elastic(q, self._x, self._ref, self._basis_t, self._nodes, self._W, self._coef, f, K,
                 self._P, rs, rot)
        return (self.force0 - self.spring @ q + f, self.spring + K,
                self.input_matrix(q))

    def _views(self) -> tuple[np.ndarray, ...]:
        """The scratch of :func:`_step`: K, A, H, rhs, f, the elements', one frame."""
        return _work_views(self._work, self.n_modes, self.n_inputs, self._coef.shape[0])

    def input_matrix(self, q: np.ndarray) -> np.ndarray:
        """H_r = Uᵀ H(q), shape (r, m), at reduced positions q_r (docs/fem.md §7)."""
        H = np.empty((self.n_modes, self.n_inputs))
        _input_matrix(np.ascontiguousarray(q, dtype=np.float64), self._cable_ref,
                      self._cable_map, self._cable_links, self._pulls, self._cavity_ref,
                      self._cavity_map, self._cavity_index, self._triangles, self._points,
                      self._grad_v, H)
        return H

    def step(self, q: np.ndarray, v: np.ndarray, u: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """One reduced linearised backward-Euler step.

        Parameters
        ----------
        q, v : ndarray, shape (r,)
            Reduced positions (mm) and velocities (mm/s).
        u : ndarray, shape (m,)
            Cable tensions (mN), then cavity pressures (kPa); negative values act as 0.

        Returns
        -------
        q_next, v_next : ndarray, shape (r,)

        Raises
        ------
        FloatingPointError
            The step matrix A_r is not positive definite (a state far outside the basis'
            range, or non-finite).
        """
        out = np.empty(2 * self.n_modes)
        if not _step(np.ascontiguousarray(q, dtype=np.float64),
                     np.ascontiguousarray(v, dtype=np.float64),
                     np.ascontiguousarray(u, dtype=np.float64), *self._step_args, out):
            raise FloatingPointError("HyperReducedModel.step: the step matrix A_r is not "
                                     "positive definite at this q_r (non-finite or far "
                                     "outside the basis' range)")
        return out[:self.n_modes], out[self.n_modes:]

    def simulate(self, u: np.ndarray, q0: np.ndarray | None = None,
                 v0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Reduced states under inputs u (T, m): Q, V of shape (T + 1, r)."""
        u = np.asarray(u, dtype=np.float64)
        r = self.n_modes
        Q, V = np.empty((len(u) + 1, r)), np.empty((len(u) + 1, r))
        Q[0] = np.zeros(r) if q0 is None else q0
        V[0] = np.zeros(r) if v0 is None else v0
        for k in range(len(u)):
            Q[k + 1], V[k + 1] = self.step(Q[k], V[k], u[k])
        return Q, V

    def outputs(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (mm) and velocities (mm/s) of the output nodes, each (1 + k, 3): the end
        effector first, then the measured nodes."""
        rows = self._out_rows
        return self._out_ref + rows @ q, rows @ v


def _path_links(robot: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                     np.ndarray, np.ndarray]:
    """Cable points stacked: nodes, weights, cable, previous and next path vertex, pulls."""
    cables = robot.cables
    counts = [c.n_points for c in cables]
    first = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n_points = int(first[-1])
    prev = np.full(n_points, -1, dtype=np.int64)
    nxt = np.full(n_points, -1, dtype=np.int64)
    pulls = np.full((len(cables), 3), np.nan)
    for k, c in enumerate(cables):
        lo, hi = first[k], first[k + 1]
        if c.pull_point is not None:
            pulls[k] = c.pull_point
            prev[lo] = n_points + k
        prev[lo + 1:hi] = np.arange(lo, hi - 1)
        nxt[lo:hi - 1] = np.arange(lo + 1, hi)
    nodes = np.concatenate([c.point_nodes for c in cables] or [np.zeros((0, 4), np.int64)])
    weights = np.concatenate([c.point_weights for c in cables] or [np.zeros((0, 4))])
    index = np.repeat(np.arange(len(cables)), counts).astype(np.int64)
    return nodes.astype(np.int64), weights, index, prev, nxt, pulls


def reduced_model(robot: Any, basis: np.ndarray, q_ref: np.ndarray,
                  elements: ElementSet) -> HyperReducedModel:
    """The hyper-reduced model of a robot on a basis and a (weighted) element set.

    Parameters
    ----------
    robot : softrom.fem.Robot
    basis : ndarray, shape (3N, r)
        The POD basis U, orthonormal or not.
    q_ref : ndarray, shape (3N,)
        Reference positions, mm.
    elements : ElementSet
        The kept elements with global node indices and their weights folded into
        ``volume`` (:meth:`ElementSet.subset`); all of :func:`element_set` for the Galerkin
        model.

    Returns
    -------
    HyperReducedModel
    """
    n_nodes = len(robot.points)
    r = basis.shape[1]
    U = np.asarray(basis, dtype=np.float64).reshape(n_nodes, 3, r)
    c_nodes, c_weights, c_index, c_prev, c_next, pulls = _path_links(robot)
    cavities = robot.cavities
    v_nodes = np.concatenate([c.nodes for c in cavities] or [np.zeros((0, 4))]).astype(np.int64)
    v_weights = np.concatenate([c.weights for c in cavities] or [np.zeros((0, 4))])
    v_index = np.repeat(np.arange(len(cavities)),
                        [c.n_vertices for c in cavities]).astype(np.int64)
    counts = np.concatenate([[0], np.cumsum([c.n_vertices for c in cavities])]).astype(np.int64)
    v_tri = np.concatenate([c.triangles + counts[k] for k, c in enumerate(cavities)]
                           or [np.zeros((0, 3))]).astype(np.int64)
    outputs = np.concatenate([[robot.end_effector], robot.measured_nodes]).astype(np.int64)
    active, inverse = np.unique(np.concatenate([elements.nodes.ravel(), c_nodes.ravel(),
                                                v_nodes.ravel(), outputs]), return_inverse=True)
    e_n, c_n, v_n = elements.nodes.size, c_nodes.size, v_nodes.size
    local = np.split(inverse, np.cumsum([e_n, c_n, v_n]))
    fixed = np.asarray(robot.fixed_nodes, dtype=np.int64)
    ks = float(robot.fixed_stiffness)
    Uf = U[fixed].reshape(-1, r)
    X0 = np.asarray(robot.points, dtype=np.float64)
    mass = robot.total_mass / n_nodes
    flat = U.reshape(-1, r)
    gravity = np.tile(mass * np.asarray(robot.gravity, dtype=np.float64), n_nodes)
    spring0 = -ks * (q_ref.reshape(-1, 3)[fixed] - X0[fixed]).ravel()
    return HyperReducedModel(
        dt=robot.dt, rayleigh_mass=robot.rayleigh_mass,
        rayleigh_stiffness=robot.rayleigh_stiffness,
        node_basis=U[active], node_ref=q_ref.reshape(-1, 3)[active], active_nodes=active,
        element_nodes=local[0].reshape(-1, 4), element_grads=elements.grads,
        element_volume=elements.volume, element_p_local=elements.p_local,
        element_lame=elements.lame, mass=mass * (flat.T @ flat),
        force0=flat.T @ gravity + Uf.T @ spring0, spring=ks * (Uf.T @ Uf),
        cable_nodes=local[1].reshape(-1, 4), cable_weights=c_weights, cable_index=c_index,
        cable_prev=c_prev, cable_next=c_next, pull_points=pulls,
        cavity_nodes=local[2].reshape(-1, 4), cavity_weights=v_weights, cavity_index=v_index,
        cavity_triangles=v_tri, output_nodes=local[3])
