"""Supernodal sparse Cholesky factorisation A = L Lᵀ of the step matrix, in numba.

The step matrix keeps one sparsity pattern for a whole simulation, so everything that
depends on the pattern only — the fill-reducing ordering, the elimination tree, the
structure of L and its partition into supernodes (runs of columns with the same structure
below the diagonal) — is computed once. Each factorisation is then a purely numerical
left-looking sweep over the supernodes, and each solve two sweeps over dense blocks.
Compared with SuperLU (a general LU that repeats its symbolic work on every call and
stores both L and U) this does half the flops on half the memory, and none of the
symbolic work is repeated. docs/fem.md §9 describes its use; ``softrom bench fem`` measures
it, and ``fem/README.md`` lists the measured times.

Ordering: the candidates are SuperLU's minimum degree on A + Aᵀ (always available) and METIS
nested dissection of the node graph (each node's three unknowns kept consecutive, also after
the postorder when the pattern couples whole nodes, as the step matrix does), when pymetis
is installed; the one with the fewest predicted multiply–adds Σ_j c_j² (column
counts c_j of L, from the elimination tree: no trial factorisation) is used, minimum degree
being kept unless another predicts more than :data:`ORDERING_MARGIN` fewer. Every candidate
is deterministic, so the same pattern always gets the same permutation; the analysis
records what it chose and what each candidate predicted (``ordering``, ``ordering_flops``,
``ordering_unavailable``).

Storage: supernode s owns columns ``c0 = first[s]`` … ``first[s+1] − 1`` (width w) and the
sorted row list ``rows[rowptr[s]:rowptr[s+1]]`` (length m ≥ w, its first w entries are its
own columns). Its block of L is a dense row-major (m, w) array at ``values[valptr[s]:]``;
the upper triangle of the leading w × w block is unused.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from softrom.fem.kernels import uidx as _u

try:                                     # optional: nested dissection is a candidate with it
    import pymetis
except ImportError:                      # pragma: no cover - depends on the environment
    pymetis = None

__all__ = ["SymbolicCholesky", "CholeskyFactor", "NotPositiveDefinite", "ORDERINGS",
           "ORDERING_MARGIN", "METIS_SEEDS"]

#: The fill-reducing orderings :class:`SymbolicCholesky` knows; ``"minimum-degree"`` is the
#: incumbent (the only one before nested dissection was added) and always available.
ORDERINGS = ("minimum-degree", "nested-dissection")

#: Another ordering replaces minimum degree only when it predicts more than this fraction
#: fewer multiply–adds: the count predicts the factorisation time no better than that, and a
#: switch changes the trajectories (to round-off) of meshes that had minimum degree so far,
#: such as the paper's and the built-in Diamond (~1,600 nodes), where nested dissection
#: predicts 2 % more and 7 % fewer; it picks nested dissection on the generated Diamonds
#: of 4,467, 6,948 and 12,459 nodes (17–30 % fewer).
ORDERING_MARGIN = 0.10

#: METIS random seeds of the nested-dissection candidates (one candidate per seed; METIS's
#: other options are left at its defaults). Fixed, so that the candidates — and the choice —
#: depend on the pattern only, for a given METIS (pymetis) build.
METIS_SEEDS = (1, 2, 3, 4)


class NotPositiveDefinite(RuntimeError):
    """A pivot of the factorisation is not positive: the matrix is not SPD."""


# ---------------------------------------------------------------------- symbolic analysis
@nb.njit(cache=True)
def _etree(indptr: np.ndarray, indices: np.ndarray, n: int) -> np.ndarray:
    """Elimination tree of a symmetric pattern (full CSR, any order of indices)."""
    parent = np.full(n, -1, np.int64)
    ancestor = np.full(n, -1, np.int64)
    for j in range(n):
        for p in range(indptr[j], indptr[j + 1]):
            i = indices[p]
            # walk from i (< j) up to the root of its current subtree, compressing the path
            while i != -1 and i < j:
                nxt = ancestor[i]
                ancestor[i] = j
                if nxt == -1:
                    parent[i] = j
                i = nxt
    return parent


def _postorder(parent: np.ndarray) -> np.ndarray:
    """Depth-first postorder of a forest (children in increasing order)."""
    n = len(parent)
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for j in range(n):
        (children[parent[j]] if parent[j] >= 0 else roots).append(j)
    order = np.empty(n, np.int64)
    k = 0
    stack = [(r, 0) for r in reversed(roots)]
    while stack:
        node, child = stack.pop()
        if child < len(children[node]):
            stack.append((node, child + 1))
            stack.append((children[node][child], 0))
        else:
            order[k] = node
            k += 1
    return order


@nb.njit(cache=True)
def _column_counts(indptr: np.ndarray, indices: np.ndarray, parent: np.ndarray,
                   n: int) -> np.ndarray:
    """Non-zeros of every column of L strictly below the diagonal, by the row subtrees:
    row i of L has a non-zero in column k for every k on the tree path from each k0
    (A_ik0 ≠ 0, k0 < i) up to i. O(nnz(L)) time, O(n) memory."""
    mark = np.full(n, -1, np.int64)
    counts = np.zeros(n, np.int64)
    for i in range(n):
        mark[i] = i
        for p in range(indptr[i], indptr[i + 1]):
            k = indices[p]
            while k < i and mark[k] != i:
                counts[k] += 1
                mark[k] = i
                k = parent[k]
    return counts


@nb.njit(cache=True)
def _column_structure(indptr: np.ndarray, indices: np.ndarray, parent: np.ndarray,
                      n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row structure of every column of L (strictly below the diagonal), CSC-like.

    struct(j) = {i > j : A_ij ≠ 0} ∪ ⋃_{children c} struct(c) ∖ {j}; computed from the row
    subtrees (see :func:`_column_counts`).
    """
    counts = _column_counts(indptr, indices, parent, n)
    mark = np.full(n, -1, np.int64)
    colptr = np.zeros(n + 1, np.int64)
    for j in range(n):
        colptr[j + 1] = colptr[j] + counts[j]
    rowind = np.empty(colptr[n], np.int64)
    fill = colptr[:-1].copy()
    mark[:] = -1
    for i in range(n):          # rows in increasing order, so each column's list is sorted
        mark[i] = i
        for p in range(indptr[i], indptr[i + 1]):
            k = indices[p]
            while k < i and mark[k] != i:
                rowind[fill[k]] = i
                fill[k] += 1
                mark[k] = i
                k = parent[k]
    return colptr, rowind


def _minimum_degree(indptr: np.ndarray, indices: np.ndarray, n: int) -> np.ndarray:
    """SuperLU's minimum degree on A + Aᵀ (its perm_c). Returns ``perm``, new index
    ``perm[old]``."""
    # the ordering depends on the pattern only, so any SPD matrix with it will do
    a = sp.csc_matrix((np.ones(len(indices)), indices, indptr), shape=(n, n))
    a = a + sp.diags(np.full(n, float(np.diff(indptr).max() + 1)))
    lu = splu(a.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    return np.asarray(lu.perm_c, dtype=np.int64)


def _node_graph(indptr: np.ndarray, indices: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Adjacency (CSR, sorted, no self loops) of the nodes, unknowns 3k … 3k+2 being node k:
    nodes a ≠ b are adjacent when any unknown of a couples with any unknown of b."""
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr)) // 3
    cols = indices // 3
    keep = rows != cols
    nodes = n // 3
    keys = np.unique(rows[keep] * nodes + cols[keep])
    xadj = np.searchsorted(keys // nodes, np.arange(nodes + 1)).astype(np.int64)
    return xadj, keys % nodes


def _nested_dissection(xadj: np.ndarray, adjncy: np.ndarray, seed: int) -> np.ndarray:
    """METIS nested dissection (``METIS_NodeND``) of the node graph with the given seed,
    expanded to the unknowns: node k's new position q gives its unknowns 3q, 3q+1, 3q+2.
    Returns ``perm``, new index ``perm[old]``."""
    _, iperm = pymetis.nested_dissection(pymetis.CSRAdjacency(xadj, adjncy),
                                         options=pymetis.Options(seed=seed))
    q = np.asarray(iperm, dtype=np.int64)          # METIS's iperm: new position of node k
    return (3 * q[:, None] + np.arange(3)).ravel()


def _candidates(indptr: np.ndarray, indices: np.ndarray, n: int, orderings: tuple[str, ...]
                ) -> tuple[list[tuple[str, Callable[[], np.ndarray]]], dict[str, str]]:
    """The available candidates among ``orderings`` as (name, function returning perm), and
    the reason for each one that is not available."""
    cands: list[tuple[str, Callable[[], np.ndarray]]] = []
    unavailable: dict[str, str] = {}
    for name in orderings:
        if name == "minimum-degree":
            cands.append((name, partial(_minimum_degree, indptr, indices, n)))
        elif name == "nested-dissection":
            if pymetis is None:
                unavailable[name] = "pymetis is not installed"
            elif n % 3:
                unavailable[name] = f"{n} unknowns are not whole nodes of 3"
            else:
                xadj, adjncy = _node_graph(indptr, indices, n)
                cands += [(f"{name}(seed={seed})", partial(_nested_dissection, xadj, adjncy, seed))
                          for seed in METIS_SEEDS]
        else:
            raise ValueError(f"unknown ordering {name!r}; known: {', '.join(ORDERINGS)}")
    return cands, unavailable


# ---------------------------------------------------------------------- numeric kernels
@nb.njit(cache=True)
def _assemble(data: np.ndarray, amap: np.ndarray, values: np.ndarray) -> None:
    values[:] = 0.0
    for p in range(data.size):
        t = amap[_u(p)]
        if t >= 0:
            values[_u(t)] = data[_u(p)]


@nb.njit(cache=True, nogil=True)
def _factor(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
            snode_of: np.ndarray, values: np.ndarray, relmap: np.ndarray,
            head: np.ndarray, link: np.ndarray, pos: np.ndarray, buf: np.ndarray) -> int:
    """Left-looking supernodal Cholesky in place on ``values``; returns −1 or the column of
    the first non-positive pivot."""
    ns = first.size - 1
    head[:] = -1
    for J in range(ns):
        c0 = first[_u(J)]
        c1 = first[_u(J + 1)]
        w = c1 - c0
        r0 = rowptr[_u(J)]
        m = rowptr[_u(J + 1)] - r0
        V = valptr[_u(J)]
        for a in range(m):
            relmap[_u(rows[_u(r0 + a)])] = a
        # updates from every earlier supernode K with a row in columns c0..c1-1
        K = head[_u(J)]
        while K != -1:
            nextK = link[_u(K)]
            rK = rowptr[_u(K)]
            mK = rowptr[_u(K + 1)] - rK
            wK = first[_u(K + 1)] - first[_u(K)]
            VK = valptr[_u(K)]
            p = pos[_u(K)]
            q = p
            while q < mK and rows[_u(rK + q)] < c1:
                q += 1
            # C = L_K[p:mK] · L_K[p:q]ᵀ, lower part, scattered into L_J
            for b in range(p, q):
                cb = rows[_u(rK + b)] - c0
                for j in range(wK):
                    buf[_u(j)] = values[_u(VK + b * wK + j)]
                for a in range(b, mK):
                    s = 0.0
                    base = VK + a * wK
                    for j in range(wK):
                        s += values[_u(base + j)] * buf[_u(j)]
                    values[_u(V + relmap[_u(rows[_u(rK + a)])] * w + cb)] -= s
            pos[_u(K)] = q
            if q < mK:
                J2 = snode_of[_u(rows[_u(rK + q)])]
                link[_u(K)] = head[_u(J2)]
                head[_u(J2)] = K
            K = nextK
        # dense Cholesky of the diagonal block (row-major, lower)
        for j in range(w):
            d = values[_u(V + j * w + j)]
            for k in range(j):
                d -= values[_u(V + j * w + k)] ** 2
            if not d > 0.0:
                return c0 + j
            d = np.sqrt(d)
            values[_u(V + j * w + j)] = d
            for i in range(j + 1, w):
                s = values[_u(V + i * w + j)]
                for k in range(j):
                    s -= values[_u(V + i * w + k)] * values[_u(V + j * w + k)]
                values[_u(V + i * w + j)] = s / d
        # rows below: X L_diagᵀ = B, one row at a time
        for a in range(w, m):
            base = V + a * w
            for j in range(w):
                s = values[_u(base + j)]
                for k in range(j):
                    s -= values[_u(base + k)] * values[_u(V + j * w + k)]
                values[_u(base + j)] = s / values[_u(V + j * w + j)]
        pos[_u(J)] = w
        if m > w:
            J2 = snode_of[_u(rows[_u(r0 + w)])]
            link[_u(J)] = head[_u(J2)]
            head[_u(J2)] = J
    return -1


@nb.njit(cache=True, inline="always")
def _block(first: np.ndarray, rowptr: np.ndarray, valptr: np.ndarray,
           s: int) -> tuple[int, int, int, int, int]:
    """First column, width, first row entry, height and value offset of supernode s."""
    c0 = first[_u(s)]
    r0 = rowptr[_u(s)]
    return c0, first[_u(s + 1)] - c0, r0, rowptr[_u(s + 1)] - r0, valptr[_u(s)]


@nb.njit(cache=True, nogil=True)
def _solve_into(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
                values: np.ndarray, perm: np.ndarray, b: np.ndarray, out: np.ndarray,
                y: np.ndarray, xs: np.ndarray) -> None:
    n = b.size
    ns = first.size - 1
    for i in range(n):
        y[_u(perm[_u(i)])] = b[_u(i)]
    for s in range(ns):                               # L y = P b
        c0, w, r0, m, V = _block(first, rowptr, valptr, s)
        for j in range(w):
            t = y[_u(c0 + j)]
            for k in range(j):
                t -= values[_u(V + j * w + k)] * xs[_u(k)]
            t /= values[_u(V + j * w + j)]
            xs[_u(j)] = t
            y[_u(c0 + j)] = t
        for a in range(w, m):
            base = V + a * w
            t = 0.0
            for j in range(w):
                t += values[_u(base + j)] * xs[_u(j)]
            y[_u(rows[_u(r0 + a)])] -= t
    for s in range(ns - 1, -1, -1):                   # Lᵀ x = y
        c0, w, r0, m, V = _block(first, rowptr, valptr, s)
        for j in range(w):
            xs[_u(j)] = 0.0
        for a in range(w, m):
            xa = y[_u(rows[_u(r0 + a)])]
            base = V + a * w
            for j in range(w):
                xs[_u(j)] += values[_u(base + j)] * xa
        for j in range(w - 1, -1, -1):
            t = y[_u(c0 + j)] - xs[_u(j)]
            for i in range(j + 1, w):
                t -= values[_u(V + i * w + j)] * y[_u(c0 + i)]
            y[_u(c0 + j)] = t / values[_u(V + j * w + j)]
    for i in range(n):
        out[_u(i)] = y[_u(perm[_u(i)])]


@nb.njit(cache=True, nogil=True)
def _solve(first, rowptr, rows, valptr, values, perm, b, out, y, xs) -> None:  # noqa: ANN001
    _solve_into(first, rowptr, rows, valptr, values, perm, b, out, y, xs)


@nb.njit(cache=True, nogil=True)
def _pcg(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, b: np.ndarray,
         first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
         values: np.ndarray, perm: np.ndarray, goal: float, max_iter: int,
         x: np.ndarray, r: np.ndarray, z: np.ndarray, p: np.ndarray, ap: np.ndarray,
         y: np.ndarray, xs: np.ndarray) -> int:
    """Conjugate gradients on A x = b preconditioned by the factor (of an earlier matrix).

    Starts from x = P b and stops when ‖P r‖ ≤ goal ‖x‖; x then receives the last
    correction P r. Returns the number of preconditioner applications, or −1 when
    ``max_iter`` is reached without convergence.
    """
    n = b.size
    _solve_into(first, rowptr, rows, valptr, values, perm, b, x, y, xs)
    uses = 1
    rz = 1.0
    for it in range(max_iter + 1):
        if it == 0:
            for i in range(n):
                s = 0.0
                for k in range(indptr[_u(i)], indptr[_u(i + 1)]):
                    s += data[_u(k)] * x[_u(indices[_u(k)])]
                r[_u(i)] = b[_u(i)] - s
        _solve_into(first, rowptr, rows, valptr, values, perm, r, z, y, xs)
        uses += 1
        zz = 0.0
        xx = 0.0
        rz_new = 0.0
        for i in range(n):
            zz += z[_u(i)] * z[_u(i)]
            xx += x[_u(i)] * x[_u(i)]
            rz_new += r[_u(i)] * z[_u(i)]
        if zz <= goal * goal * xx:
            for i in range(n):
                x[_u(i)] += z[_u(i)]
            return uses
        if it == max_iter:
            break
        if it == 0:
            for i in range(n):
                p[_u(i)] = z[_u(i)]
        else:
            beta = rz_new / rz
            for i in range(n):
                p[_u(i)] = z[_u(i)] + beta * p[_u(i)]
        rz = rz_new
        pap = 0.0
        for i in range(n):
            s = 0.0
            for k in range(indptr[_u(i)], indptr[_u(i + 1)]):
                s += data[_u(k)] * p[_u(indices[_u(k)])]
            ap[_u(i)] = s
            pap += p[_u(i)] * s
        alpha = rz / pap
        for i in range(n):
            x[_u(i)] += alpha * p[_u(i)]
            r[_u(i)] -= alpha * ap[_u(i)]
    return -1


class SymbolicCholesky:
    """The pattern-only part of the Cholesky factorisation of SPD matrices sharing one
    symmetric CSR pattern: ordering, structure of L, supernodes.

    Parameters
    ----------
    indptr, indices : ndarray
        The CSR pattern (n × n, structurally symmetric, diagonal present). For the
        nested-dissection candidate unknowns 3k, 3k+1, 3k+2 are node k's.
    orderings
        Names from :data:`ORDERINGS` to consider (default all). Each available one is a
        candidate (nested dissection: one per seed of :data:`METIS_SEEDS`); the candidate
        with the fewest predicted multiply–adds is used, minimum degree's count being
        discounted by :data:`ORDERING_MARGIN` (another ordering must beat it by more).
        Ties go to the earlier candidate.

    Attributes
    ----------
    n : int
    nnz_l : int
        Non-zeros of L (diagonal included).
    flops : float
        Σ_j c_j², c_j the column counts of L: the multiply–adds of one factorisation.
    n_supernodes : int
    ordering : str
        The candidate used, e.g. ``"minimum-degree"`` or ``"nested-dissection(seed=2)"``.
    ordering_flops : dict[str, float]
        Σ_j c_j² predicted for every candidate evaluated (in evaluation order).
    ordering_unavailable : dict[str, str]
        Orderings asked for that were not candidates, with the reason (e.g. pymetis is not
        installed).

    Raises
    ------
    ValueError
        An unknown ordering name, or none of those asked for is available.
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray,
                 orderings: tuple[str, ...] = ORDERINGS) -> None:
        n = len(indptr) - 1
        self.n = n
        indptr = np.asarray(indptr, np.int64)
        indices = np.asarray(indices, np.int64)
        cands, self.ordering_unavailable = _candidates(indptr, indices, n, tuple(orderings))
        if not cands:
            raise ValueError("no fill-reducing ordering available: " + "; ".join(
                f"{k}: {v}" for k, v in self.ordering_unavailable.items()))
        # predicted multiply–adds of each candidate from its elimination tree (postordering
        # it, below, renumbers L without changing its column counts)
        self.ordering_flops: dict[str, float] = {}
        best = None
        for name, make in cands:
            cand = make()
            pp, pi = _permuted(indptr, indices, cand)
            tree = _etree(pp, pi, n)
            flops = int(((_column_counts(pp, pi, tree, n) + 1) ** 2).sum())
            self.ordering_flops[name] = float(flops)
            score = flops * (1.0 - ORDERING_MARGIN) if name == "minimum-degree" else flops
            if best is None or score < best[0]:
                best = (score, name, cand, tree)
        _, self.ordering, perm, parent = best
        # postorder the elimination tree so that supernodes are runs of consecutive columns
        post = _postorder(parent)
        renumber = np.argsort(post)          # position in the postorder of each column
        perm = renumber[perm]
        parent = np.where(parent[post] >= 0, renumber[parent[post]], -1)
        pp, pi = _permuted(indptr, indices, perm)
        colptr, rowind = _column_structure(pp, pi, parent, n)
        counts = np.diff(colptr)
        # fundamental supernodes: column j+1 continues j's when L_{j+1,j} ≠ 0 and
        # struct(j) = {j+1} ∪ struct(j+1). (Relaxed supernodes, wider blocks with explicit
        # zeros as in CHOLMOD, are not used: on these meshes the extra zeros cost more than
        # the wider blocks save.)
        joins = (parent[:-1] == np.arange(1, n)) & (counts[:-1] == counts[1:] + 1)
        first = np.r_[np.flatnonzero(np.r_[True, ~joins]), n].astype(np.int64)
        widths = np.diff(first)
        # a supernode's rows: its columns, then the structure of its last column
        heights = widths + counts[first[1:] - 1]
        self.first = first
        self.rowptr = np.r_[0, np.cumsum(heights)].astype(np.int64)
        self.valptr = np.r_[0, np.cumsum(heights * widths)].astype(np.int64)
        rows = np.empty(self.rowptr[-1], np.int64)
        for s in range(len(widths)):
            c0, c1 = first[s], first[s + 1]
            rows[self.rowptr[s]:self.rowptr[s] + c1 - c0] = np.arange(c0, c1)
            rows[self.rowptr[s] + c1 - c0:self.rowptr[s + 1]] = rowind[colptr[c1 - 1]:colptr[c1]]
        self.rows = rows
        self.snode_of = np.repeat(np.arange(len(widths), dtype=np.int64), widths)
        self.perm = perm
        self.amap = _value_map(indptr, indices, perm, first, self.rowptr, rows, self.valptr,
                               self.snode_of)
        cl = counts + 1.0
        self.nnz_l = int(cl.sum())
        self.flops = float((cl**2).sum())
        self.n_supernodes = len(widths)
        self.max_width = int(widths.max())

    def factor(self, data: np.ndarray) -> CholeskyFactor:
        """Factorise the matrix with CSR values ``data`` (shape (nnz,)).

        Safe to call from a worker thread (the kernel releases the GIL and keeps its
        scratch local).

        Raises
        ------
        NotPositiveDefinite
            A pivot is not positive; names the (original) row and node.
        """
        values = np.empty(self.valptr[-1])
        _assemble(data, self.amap, values)
        ns = self.n_supernodes
        bad = _factor(self.first, self.rowptr, self.rows, self.valptr, self.snode_of, values,
                      np.zeros(self.n, np.int64), np.empty(ns, np.int64),
                      np.empty(ns, np.int64), np.empty(ns, np.int64),
                      np.empty(self.max_width))
        if bad >= 0:
            row = int(np.flatnonzero(self.perm == bad)[0])
            raise NotPositiveDefinite(f"matrix not positive definite: pivot of row {row} "
                                      f"(node {row // 3}, component {row % 3}) is not positive")
        return CholeskyFactor(self, values)


class CholeskyFactor:
    """A = L Lᵀ for one matrix; solves and preconditioned CG with it (one thread at a time).

    Parameters
    ----------
    symbolic : SymbolicCholesky
    values : ndarray
        The supernode blocks of L (see the module docstring).
    """

    def __init__(self, symbolic: SymbolicCholesky, values: np.ndarray) -> None:
        self.symbolic = symbolic
        self.values = values
        self._y = np.empty(symbolic.n)
        self._xs = np.empty(symbolic.max_width)
        self._work = np.empty((4, symbolic.n))

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x = A⁻¹ b; b shape (n,)."""
        s = self.symbolic
        out = np.empty(s.n)
        _solve(s.first, s.rowptr, s.rows, s.valptr, self.values, s.perm,
               np.ascontiguousarray(b, dtype=np.float64), out, self._y, self._xs)
        return out

    def pcg(self, indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, b: np.ndarray,
            goal: float, max_iter: int) -> tuple[np.ndarray, int]:
        """Solve A x = b (A given by CSR arrays) by CG preconditioned with this factor.

        Starts from the factor's own solution and stops when the preconditioned residual
        satisfies ‖P r‖ ≤ goal ‖x‖.

        Returns
        -------
        x : ndarray, shape (n,)
        uses : int
            Applications of the factor, −1 when ``max_iter`` iterations did not converge.
        """
        s = self.symbolic
        x = np.empty(s.n)
        w = self._work
        uses = _pcg(indptr, indices, data, np.ascontiguousarray(b, dtype=np.float64),
                    s.first, s.rowptr, s.rows, s.valptr, self.values, s.perm, goal, max_iter,
                    x, w[0], w[1], w[2], w[3], self._y, self._xs)
        return x, uses


def _permuted(indptr: np.ndarray, indices: np.ndarray, perm: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """CSR pattern of P A Pᵀ (new index perm[old])."""
    n = len(indptr) - 1
    rows = np.repeat(np.arange(n), np.diff(indptr))
    a = sp.csr_matrix((np.ones(len(indices)), (perm[rows], perm[indices])), shape=(n, n))
    a.sort_indices()
    return a.indptr.astype(np.int64), a.indices.astype(np.int64)


def _value_map(indptr: np.ndarray, indices: np.ndarray, perm: np.ndarray, first: np.ndarray,
               rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
               snode_of: np.ndarray) -> np.ndarray:
    """Position in the supernode blocks of each CSR entry of A in the lower triangle of
    P A Pᵀ (−1 for the upper-triangle entries, which the symmetric factorisation ignores)."""
    n = len(indptr) - 1
    r = perm[np.repeat(np.arange(n), np.diff(indptr))]
    c = perm[indices]
    amap = np.full(len(indices), -1, np.int64)
    low = r >= c
    r, c = r[low], c[low]
    s = snode_of[c]
    # the row's position within supernode s's sorted row list: (supernode, row) keys are
    # sorted over the concatenated lists
    keys = np.repeat(np.arange(len(first) - 1), np.diff(rowptr)) * n + rows
    a = np.searchsorted(keys, s * n + r) - rowptr[s]
    w = first[s + 1] - first[s]
    amap[np.flatnonzero(low)] = valptr[s] + a * w + (c - first[s])
    return amap
