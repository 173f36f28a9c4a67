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

Ordering: the candidates are an approximate minimum degree of the node graph (in numba,
:func:`_amd`; always available) and METIS nested dissection of the node graph when pymetis
is installed, each expanded to the unknowns with a node's three kept consecutive. The one
with the fewest predicted multiply–adds Σ_j c_j² (column counts c_j of L, from the
elimination tree of the node graph: no trial factorisation) is used, minimum degree being
kept unless another predicts more than :data:`ORDERING_MARGIN` fewer. Every candidate is
deterministic, so the same pattern always gets the same permutation; the analysis records
what it chose and what each candidate predicted (``ordering``, ``ordering_flops``,
``ordering_unavailable``). The structure of L is computed on the node graph as well (L has
the step matrix's dense 3 × 3 node blocks), then expanded.

Numeric factorisation: supernodes are relaxed (merged with their parent while the explicit
zeros stay few, as in CHOLMOD), and every update of one supernode by another, and every
supernode's own dense Cholesky and triangular solve, that is large enough
(:data:`BLAS_MIN_WORK`) runs in BLAS / LAPACK (dsyrk, dgemm, dpotrf, dtrsm from SciPy's
``cython_blas`` / ``cython_lapack``, :mod:`softrom.fem._blas`), the rest in scalar loops.
The BLAS runs on one thread during a factorisation (threadpoolctl), so a factorisation is
bit-for-bit reproducible on a given machine and BLAS build.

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
from softrom.fem import _blas
from softrom.fem.kernels import uidx as _u

try:                                     # optional: nested dissection is a candidate with it
    import pymetis
except ImportError:                      # pragma: no cover - depends on the environment
    pymetis = None

__all__ = ["SymbolicCholesky", "CholeskyFactor", "NotPositiveDefinite", "ORDERINGS",
           "ORDERING_MARGIN", "METIS_SEEDS", "METIS_ALL_SEEDS_NODES", "BLAS_MIN_WORK",
           "FACTOR_COST_BLAS_MADD", "FACTOR_COST_BLAS_CALL"]

#: The fill-reducing orderings :class:`SymbolicCholesky` knows; ``"minimum-degree"`` (the
#: approximate minimum degree of :func:`_amd`) is the incumbent and always available.
ORDERINGS = ("minimum-degree", "nested-dissection")

#: Another ordering replaces minimum degree only when it predicts more than this fraction
#: fewer multiply–adds: the count predicts the factorisation time no better than that, and
#: the choice should not rest on a near tie. Minimum degree is kept on the small meshes
#: (the built-in Diamond, ~1,600 nodes: nested dissection predicts more), nested
#: dissection is picked on the generated Diamonds from ~7,000 nodes (27–46 % fewer).
ORDERING_MARGIN = 0.10

#: METIS random seeds of the nested-dissection candidates (one candidate per seed; METIS's
#: other options are left at its defaults). Fixed, so that the candidates — and the choice —
#: depend on the pattern only, for a given METIS (pymetis) build.
METIS_SEEDS = (1, 2, 3, 4)

#: Node graphs larger than this get the nested-dissection candidate of the first seed only:
#: METIS dominates the analysis there, and the seeds' predictions differ by a few per cent.
METIS_ALL_SEEDS_NODES = 10_000


#: Updates and diagonal blocks of at least this many multiply–adds (the product of their
#: three dimensions) are computed by BLAS / LAPACK (dsyrk, dgemm, dpotrf, dtrsm), smaller
#: ones by scalar loops. Read at each factorisation.
BLAS_MIN_WORK = 4096


#: Counted cost of a factorisation (:attr:`SymbolicCholesky.factor_cost`), in applications
#: of the factor in PCG, each costing about one unit per stored entry of L (two sweeps over
#: its single-precision copy, half the bytes of one double-precision sweep) and of A (the
#: product): scalar multiply–adds and scattered update entries cost one unit, a
#: multiply–add in BLAS this fraction of one, and each library call this many units (its
#: fixed overhead and the low efficiency of the small blocks just above the threshold).
#: Fitted once to the measured ratio of factorisation to application time on the
#: generated Diamonds (1.6k–21k nodes, both with the two-way schedule, one BLAS thread per
#: half); it only steers how often the step solver refactorises, never what a solve returns.
FACTOR_COST_BLAS_MADD = 0.08
FACTOR_COST_BLAS_CALL = 1550.0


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


@nb.njit(cache=True)
def _graph(indptr: np.ndarray, indices: np.ndarray, n: int, group: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """Adjacency (CSR, rows sorted, no self loops) of the groups of ``group`` consecutive
    unknowns: groups a ≠ b are adjacent when any unknown of a couples with any of b."""
    m = n // group
    mark = np.full(m, -1, np.int64)
    xadj = np.zeros(m + 1, np.int64)
    for a in range(m):                          # count
        mark[a] = a
        for r in range(a * group, a * group + group):
            for p in range(indptr[r], indptr[r + 1]):
                b = indices[p] // group
                if mark[b] != a:
                    mark[b] = a
                    xadj[a + 1] += 1
    for a in range(m):
        xadj[a + 1] += xadj[a]
    adjncy = np.empty(xadj[m], np.int64)
    mark[:] = -1
    for a in range(m):                          # fill
        mark[a] = a
        q = xadj[a]
        for r in range(a * group, a * group + group):
            for p in range(indptr[r], indptr[r + 1]):
                b = indices[p] // group
                if mark[b] != a:
                    mark[b] = a
                    adjncy[q] = b
                    q += 1
        adjncy[xadj[a]:q].sort()
    return xadj, adjncy


def _node_graph(indptr: np.ndarray, indices: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Adjacency (CSR, sorted, no self loops) of the nodes, unknowns 3k … 3k+2 being node k:
    nodes a ≠ b are adjacent when any unknown of a couples with any unknown of b."""
    return _graph(indptr, indices, n, 3)


@nb.njit(cache=True)
def _compact(iw: np.ndarray, pe: np.ndarray, ln: np.ndarray, live: np.ndarray,
             need: int) -> tuple[np.ndarray, int]:
    """The live lists of :func:`_amd`'s pool copied into a new pool with room for at least
    ``need`` more entries; returns it and its first free slot (``pe`` updated)."""
    total = 0
    for i in range(pe.size):
        if live[i]:
            total += ln[i]
    out = np.empty(2 * (total + need) + 16, np.int64)
    q = 0
    for i in range(pe.size):
        if live[i]:
            p0 = pe[i]
            for k in range(ln[i]):
                out[q + k] = iw[p0 + k]
            pe[i] = q
            q += ln[i]
    return out, q


@nb.njit(cache=True)
def _amd(xadj: np.ndarray, adjncy: np.ndarray) -> np.ndarray:
    """Approximate minimum degree ordering of a graph (CSR adjacency without self loops).

    The quotient-graph elimination of Amestoy, Davis and Duff (SIAM J. Matrix Anal. Appl.
    17, 1996): eliminated vertices become elements, the degree of each vertex next to the
    pivot is bounded from above by the element sizes (the approximate external degree),
    indistinguishable vertices are merged into supervariables, vertices that only touch
    the pivot are eliminated with it, and elements covered by the pivot's are absorbed.
    Ties go to the vertex inserted last into the degree bucket, so the order depends on the
    graph only. Returns ``order``: vertex ``order[k]`` is eliminated k-th.
    """
    n = xadj.size - 1
    # Every vertex's list in the pool: its elements (elen of them), then its variables;
    # an element's list: its variables. New element lists are appended at pfree.
    iw = np.empty(2 * adjncy.size + 4 * n + 16, np.int64)
    iw[:adjncy.size] = adjncy
    pfree = adjncy.size
    pe = xadj[:-1].copy()
    ln = xadj[1:] - xadj[:-1]
    elen = np.zeros(n, np.int64)
    nv = np.ones(n, np.int64)          # supervariable weight, 0 once merged or eliminated
    status = np.zeros(n, np.int64)     # 0 variable, 1 element, 2 absorbed / merged
    live = np.ones(n, np.bool_)        # has a list in the pool
    esize = np.zeros(n, np.int64)      # weight of an element's variables
    degree = ln.copy()
    merged_into = np.full(n, -1, np.int64)
    step_of = np.full(n, -1, np.int64)
    head = np.full(n + 1, -1, np.int64)           # degree buckets, doubly linked
    nxt = np.full(n, -1, np.int64)
    prv = np.full(n, -1, np.int64)
    for i in range(n - 1, -1, -1):
        d = degree[i]
        nxt[i] = head[d]
        if head[d] != -1:
            prv[head[d]] = i
        head[d] = i
    mark = np.zeros(n, np.int64)
    wstamp = np.zeros(n, np.int64)
    w = np.zeros(n, np.int64)
    hval = np.zeros(n, np.int64)
    hhead = np.full(n, -1, np.int64)
    hnext = np.full(n, -1, np.int64)
    ext = np.zeros(n, np.int64)
    lp = np.empty(n, np.int64)
    stamp = 0
    mindeg = 0
    nleft = n
    k = 0
    while nleft > 0:
        while head[mindeg] == -1:
            mindeg += 1
        p = head[mindeg]
        head[mindeg] = nxt[p]
        if nxt[p] != -1:
            prv[nxt[p]] = -1
        step_of[p] = k
        k += 1
        npiv = nv[p]
        nleft -= npiv
        stamp += 1
        mark[p] = stamp
        # Lp: the variables of p's elements (which p absorbs) and p's own variables
        nl = 0
        degme = 0
        p0 = pe[p]
        for t in range(ln[p]):
            e = iw[p0 + t]
            if t < elen[p]:
                if status[e] != 1:
                    continue
                q0 = pe[e]
                for s in range(ln[e]):
                    i = iw[q0 + s]
                    if nv[i] > 0 and status[i] == 0 and mark[i] != stamp:
                        mark[i] = stamp
                        lp[nl] = i
                        nl += 1
                        degme += nv[i]
                status[e] = 2
                live[e] = False
            elif nv[e] > 0 and status[e] == 0 and mark[e] != stamp:
                mark[e] = stamp
                lp[nl] = e
                nl += 1
                degme += nv[e]
        status[p] = 1
        live[p] = False
        for t in range(nl):                       # out of the degree buckets
            i = lp[t]
            a, b = prv[i], nxt[i]
            if a != -1:
                nxt[a] = b
            else:
                head[degree[i]] = b
            if b != -1:
                prv[b] = a
        # w(e) = |Le \ Lp| for every other element next to Lp
        for t in range(nl):
            i = lp[t]
            q0 = pe[i]
            for s in range(elen[i]):
                e = iw[q0 + s]
                if status[e] != 1:
                    continue
                if wstamp[e] != stamp:
                    wstamp[e] = stamp
                    w[e] = esize[e]
                w[e] -= nv[i]
        # prune the lists of Lp (p replaces what it covers), external degrees, hashes
        for t in range(nl):
            i = lp[t]
            q0 = pe[i]
            ne = elen[i]
            dst = q0
            de = 0
            hs = p
            for s in range(ne):
                e = iw[q0 + s]
                if status[e] != 1:
                    continue
                if w[e] == 0:                    # Le ⊆ Lp: absorbed (aggressively)
                    status[e] = 2
                    live[e] = False
                    continue
                iw[dst] = e
                dst += 1
                de += w[e]
                hs += e
            nel = dst - q0 + 1
            da = 0
            for s in range(ne, ln[i]):
                j = iw[q0 + s]
                if status[j] != 0 or nv[j] == 0 or mark[j] == stamp:
                    continue
                iw[dst] = j
                dst += 1
                da += nv[j]
                hs += j
            # p joins the elements, the first variable moving to the end: there is room,
            # as p left i's variables or one of p's elements left i's elements
            if dst > q0 + nel - 1:
                iw[dst] = iw[q0 + nel - 1]
            iw[q0 + nel - 1] = p
            dst += 1
            elen[i] = nel
            ln[i] = dst - q0
            ext[i] = de + da
            if dst - q0 == 1:                    # i touches p only: eliminated with it
                nleft -= nv[i]
                degme -= nv[i]
                nv[i] = 0
                status[i] = 2
                live[i] = False
                merged_into[i] = p
                continue
            hval[i] = hs % n
            hnext[i] = hhead[hval[i]]
            hhead[hval[i]] = i
        # supervariables: vertices of Lp with the same elements and variables
        for t in range(nl):
            i = lp[t]
            if nv[i] == 0 or hhead[hval[i]] == -1:
                continue
            ii = hhead[hval[i]]
            hhead[hval[i]] = -1
            while ii != -1:
                stamp += 1
                q0 = pe[ii]
                for s in range(ln[ii]):
                    mark[iw[q0 + s]] = stamp
                prev = ii
                jj = hnext[ii]
                while jj != -1:
                    same = ln[jj] == ln[ii] and elen[jj] == elen[ii]
                    if same:
                        r0 = pe[jj]
                        for s in range(ln[jj]):
                            if mark[iw[r0 + s]] != stamp:
                                same = False
                                break
                    if same:
                        nv[ii] += nv[jj]
                        nv[jj] = 0
                        status[jj] = 2
                        live[jj] = False
                        merged_into[jj] = ii
                        hnext[prev] = hnext[jj]
                    else:
                        prev = jj
                    jj = hnext[jj]
                ii = hnext[ii]
        stamp += 1
        # the new element's list; degrees bounded and the vertices back in the buckets
        if pfree + nl > iw.size:
            iw, pfree = _compact(iw, pe, ln, live, nl)
        pe[p] = pfree
        cnt = 0
        for t in range(nl):
            i = lp[t]
            if nv[i] == 0:
                continue
            iw[pfree + cnt] = i
            cnt += 1
            d = max(0, min(nleft - nv[i], degree[i] + degme - nv[i], ext[i] + degme - nv[i]))
            degree[i] = d
            nxt[i] = head[d]
            prv[i] = -1
            if head[d] != -1:
                prv[head[d]] = i
            head[d] = i
            mindeg = min(mindeg, d)
        ln[p] = cnt
        pfree += cnt
        esize[p] = degme
        if cnt > 0:
            live[p] = True
        else:
            status[p] = 2
    # every vertex takes the step of the pivot it was eliminated with (stable: by index)
    key = np.empty(n, np.int64)
    for i in range(n):
        r = i
        while step_of[r] == -1:
            r = merged_into[r]
        key[i] = step_of[r]
    return np.argsort(key, kind="mergesort")


def _expand(order: np.ndarray, group: int) -> np.ndarray:
    """``perm`` (new index ``perm[old]``) of the unknowns from an elimination order of their
    groups of ``group`` consecutive unknowns (kept consecutive and in order)."""
    q = np.empty(len(order), np.int64)
    q[order] = np.arange(len(order))
    return (group * q[:, None] + np.arange(group)).ravel()


def _minimum_degree(xadj: np.ndarray, adjncy: np.ndarray, group: int) -> np.ndarray:
    """Approximate minimum degree (:func:`_amd`) of the group graph, expanded to the
    unknowns. Returns ``perm``, new index ``perm[old]``."""
    return _expand(_amd(xadj, adjncy), group)


def _nested_dissection(xadj: np.ndarray, adjncy: np.ndarray, seed: int) -> np.ndarray:
    """METIS nested dissection (``METIS_NodeND``) of the node graph with the given seed,
    expanded to the unknowns: node k's new position q gives its unknowns 3q, 3q+1, 3q+2.
    Returns ``perm``, new index ``perm[old]``."""
    _, iperm = pymetis.nested_dissection(pymetis.CSRAdjacency(xadj, adjncy),
                                         options=pymetis.Options(seed=seed))
    q = np.asarray(iperm, dtype=np.int64)          # METIS's iperm: new position of node k
    return (3 * q[:, None] + np.arange(3)).ravel()


@nb.njit(cache=True)
def _permuted(indptr: np.ndarray, indices: np.ndarray, perm: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pattern of P A Pᵀ (new index perm[old]) by columns (CSC, rows unsorted; for the
    structurally symmetric A it is also the CSR pattern), and the position in A's CSR
    arrays of each of its entries."""
    n = indptr.size - 1
    nnz = indptr[n]
    pp = np.zeros(n + 1, np.int64)
    for p in range(nnz):
        pp[perm[indices[p]] + 1] += 1
    for c in range(n):
        pp[c + 1] += pp[c]
    fill = pp[:-1].copy()
    pi = np.empty(nnz, np.int64)
    src = np.empty(nnz, np.int64)
    for r in range(n):
        pr = perm[r]
        for p in range(indptr[r], indptr[r + 1]):
            c = perm[indices[p]]
            pi[fill[c]] = pr
            src[fill[c]] = p
            fill[c] += 1
    return pp, pi, src


def _group_counts(xadj: np.ndarray, adjncy: np.ndarray, q: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elimination tree and column counts (groups strictly below the diagonal) of the
    group graph in the order ``q`` (new position q[g] of group g), and its permuted
    pattern (from :func:`_permuted`)."""
    pp, pi, _ = _permuted(xadj, adjncy, q)
    m = len(xadj) - 1
    parent = _etree(pp, pi, m)
    return parent, _column_counts(pp, pi, parent, m), (pp, pi)


def _unknown_counts(counts: np.ndarray, group: int) -> np.ndarray:
    """Column counts of L (diagonal included) of the unknowns from those of the groups.

    Every coupled pair of groups couples all their unknowns (dense blocks), so L has the
    same dense blocks: the t-th unknown of a group with c groups below it has
    group · c + group − t non-zeros, t = 0 … group − 1.
    """
    return (group * counts[:, None] + np.arange(group, 0, -1)).ravel()


def _predicted_flops(xadj: np.ndarray, adjncy: np.ndarray, group: int,
                     perm: np.ndarray) -> float:
    """Σ_j c_j² over the columns of L for the ordering ``perm`` of the unknowns (each
    group's unknowns consecutive), c_j the column counts (diagonal included), from the
    elimination tree of the group graph."""
    _, counts, _ = _group_counts(xadj, adjncy, perm[::group] // group)
    return float((_unknown_counts(counts, group).astype(np.float64) ** 2).sum())


def _candidates(indptr: np.ndarray, indices: np.ndarray, n: int, orderings: tuple[str, ...]
                ) -> tuple[list[tuple[str, Callable[[], np.ndarray]]], dict[str, str],
                           tuple[np.ndarray, np.ndarray, int]]:
    """The available candidates among ``orderings`` as (name, function returning perm), the
    reason for each one that is not available, and the graph the symbolic analysis works
    on: (xadj, adjncy, group), the nodes (group 3) when every coupled pair of nodes couples
    all their unknowns, as in the step matrix, else the unknowns (group 1)."""
    group = 3 if n % 3 == 0 else 1
    xadj, adjncy = _graph(indptr, indices, n, group)
    if len(indices) == group * group * (len(adjncy) + n // group):
        analysis = (xadj, adjncy, group)
    else:
        analysis = (*_graph(indptr, indices, n, 1), 1)
    cands: list[tuple[str, Callable[[], np.ndarray]]] = []
    unavailable: dict[str, str] = {}
    for name in orderings:
        if name == "minimum-degree":
            cands.append((name, partial(_minimum_degree, xadj, adjncy, group)))
        elif name == "nested-dissection":
            if pymetis is None:
                unavailable[name] = "pymetis is not installed"
            elif group != 3:
                unavailable[name] = f"{n} unknowns are not whole nodes of 3"
            else:
                seeds = METIS_SEEDS if n // 3 <= METIS_ALL_SEEDS_NODES else METIS_SEEDS[:1]
                cands += [(f"{name}(seed={seed})", partial(_nested_dissection, xadj, adjncy, seed))
                          for seed in seeds]
        else:
            raise ValueError(f"unknown ordering {name!r}; known: {', '.join(ORDERINGS)}")
    return cands, unavailable, analysis


@nb.njit(cache=True)
def _postorder(parent: np.ndarray) -> np.ndarray:
    """Depth-first postorder of a forest (children in increasing order)."""
    n = parent.size
    head = np.full(n, -1, np.int64)               # children lists, increasing
    nxt = np.full(n, -1, np.int64)
    roots = np.empty(n, np.int64)
    nroots = 0
    for j in range(n - 1, -1, -1):
        if parent[j] >= 0:
            nxt[j] = head[parent[j]]
            head[parent[j]] = j
    for j in range(n):
        if parent[j] < 0:
            roots[nroots] = j
            nroots += 1
    order = np.empty(n, np.int64)
    stack = np.empty(n, np.int64)
    k = 0
    for r in range(nroots):
        top = 0
        stack[0] = roots[r]
        while top >= 0:
            node = stack[top]
            child = head[node]
            if child != -1:
                head[node] = nxt[child]           # next time: the following child
                top += 1
                stack[top] = child
            else:
                order[k] = node
                k += 1
                top -= 1
    return order


@nb.njit(cache=True)
def _relax(widths: np.ndarray, heights: np.ndarray, sparent: np.ndarray) -> np.ndarray:
    """Relaxed supernodes: which fundamental supernodes to merge with their parent.

    Supernode j joins the (possibly already merged) supernode after it when that is its
    parent, its block then storing explicit zeros in the rows of the parent that j's
    columns lack. CHOLMOD's rule decides (its default ``nrelax`` 4, 16, 48 and ``zrelax``
    0.8, 0.1, 0.05): a merged block of at most 4 columns always, of at most 16 / 48 / more
    columns while zeros are below 80 / 10 / 5 % of its entries. Wider blocks make the
    dense kernels efficient; the zeros cost a little more work and memory. Top-down, so each
    decision sees the parent's merged block. Returns ``start`` (bool per fundamental
    supernode): true where a relaxed supernode begins.
    """
    ns = widths.size
    start = np.ones(ns, np.bool_)
    gw = widths.copy()              # width, height and zeros of the block starting at j
    gh = heights.copy()
    gz = np.zeros(ns, np.float64)
    for j in range(ns - 2, -1, -1):
        if sparent[j] != j + 1:
            continue
        w = widths[j] + gw[j + 1]
        h = widths[j] + gh[j + 1]
        zeros = gz[j + 1] + widths[j] * (widths[j] + gh[j + 1] - heights[j])
        total = w * (w + 1) / 2.0 + w * (h - w)
        if (w <= 4 or (w <= 16 and zeros < 0.8 * total) or (w <= 48 and zeros < 0.1 * total)
                or zeros < 0.05 * total):
            start[j + 1] = False
            gw[j] = w
            gh[j] = h
            gz[j] = zeros
    return start


@nb.njit(cache=True)
def _supernode_rows(first: np.ndarray, rowptr: np.ndarray, colptr: np.ndarray,
                    rowind: np.ndarray, group: int) -> np.ndarray:
    """Row lists of the supernodes: each one's own columns, then the structure of its last
    column. ``colptr, rowind``: the structure of L by groups of ``group`` unknowns (each
    group row r standing for the rows group·r … group·r + group − 1)."""
    rows = np.empty(rowptr[-1], np.int64)
    for s in range(first.size - 1):
        c0, c1 = first[s], first[s + 1]
        q = rowptr[s]
        for c in range(c0, c1):
            rows[q] = c
            q += 1
        last = (c1 - 1) // group
        for t in range(colptr[last], colptr[last + 1]):
            for k in range(group):
                rows[q] = group * rowind[t] + k
                q += 1
    return rows


@nb.njit(cache=True)
def _value_map(pp: np.ndarray, pi: np.ndarray, src: np.ndarray, first: np.ndarray,
               rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray) -> np.ndarray:
    """Position in the supernode blocks of each CSR entry of A in the lower triangle of
    P A Pᵀ (−1 for the upper-triangle entries, which the symmetric factorisation ignores).
    ``pp, pi, src``: the columns of P A Pᵀ from :func:`_permuted`."""
    amap = np.full(pi.size, -1, np.int64)
    relmap = np.zeros(pp.size - 1, np.int64)
    for s in range(first.size - 1):
        c0, c1 = first[s], first[s + 1]
        w = c1 - c0
        for a in range(rowptr[s], rowptr[s + 1]):
            relmap[rows[a]] = a - rowptr[s]
        for c in range(c0, c1):
            for t in range(pp[c], pp[c + 1]):
                r = pi[t]
                if r >= c:
                    amap[src[t]] = valptr[s] + relmap[r] * w + (c - c0)
    return amap


# ---------------------------------------------------------------------- numeric kernels
@nb.njit(cache=True)
def _assemble(data: np.ndarray, amap: np.ndarray, values: np.ndarray) -> None:
    values[:] = 0.0
    for p in range(data.size):
        t = amap[_u(p)]
        if t >= 0:
            values[_u(t)] = data[_u(p)]


@nb.njit(cache=True, inline="always")
def _update_scalar(values: np.ndarray, rows: np.ndarray, relmap: np.ndarray, buf: np.ndarray,
                   rK: int, mK: int, wK: int, VK: int, p: int, q: int, V: int, w: int,
                   c0: int) -> None:
    """L_J −= L_K[p:mK] · L_K[p:q]ᵀ (lower part), scattered into L_J, by scalar loops."""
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


@nb.njit(cache=True, inline="always")
def _update_blas(values: np.ndarray, rows: np.ndarray, relmap: np.ndarray, cbuf: np.ndarray,
                 fns: np.ndarray, cw: np.ndarray, iw: np.ndarray, dw: np.ndarray,
                 rK: int, mK: int, wK: int, VK: int, p: int, q: int, V: int, w: int,
                 c0: int) -> None:
    """As :func:`_update_scalar`, the product by dsyrk (the square top) and dgemm (the rows
    below) into ``cbuf``, then scattered."""
    nr = mK - p
    nc = q - p
    # K's block rows are the columns of a column-major (wK × mK) matrix
    _blas.dsyrk_lt(fns, cw, iw, dw, nc, wK, 1.0, values, VK + p * wK, wK, 0.0, cbuf, 0, nr)
    if nr > nc:
        _blas.dgemm_tn(fns, cw, iw, dw, nr - nc, nc, wK, 1.0, values, VK + q * wK, wK,
                       values, VK + p * wK, wK, 0.0, cbuf, nc, nr)
    for b in range(nc):
        cb = rows[_u(rK + p + b)] - c0
        for a in range(b, nr):
            values[_u(V + relmap[_u(rows[_u(rK + p + a)])] * w + cb)] -= cbuf[_u(a + b * nr)]


@nb.njit(cache=True, inline="always")
def _diagonal_scalar(values: np.ndarray, V: int, w: int, m: int) -> int:
    """Dense Cholesky of the diagonal block (row-major, lower), then X L_diagᵀ = B for the
    rows below, by scalar loops; returns −1 or the block column of a non-positive pivot."""
    for j in range(w):
        d = values[_u(V + j * w + j)]
        for k in range(j):
            d -= values[_u(V + j * w + k)] ** 2
        if not d > 0.0:
            return j
        d = np.sqrt(d)
        values[_u(V + j * w + j)] = d
        for i in range(j + 1, w):
            s = values[_u(V + i * w + j)]
            for k in range(j):
                s -= values[_u(V + i * w + k)] * values[_u(V + j * w + k)]
            values[_u(V + i * w + j)] = s / d
    for a in range(w, m):
        base = V + a * w
        for j in range(w):
            s = values[_u(base + j)]
            for k in range(j):
                s -= values[_u(base + k)] * values[_u(V + j * w + k)]
            values[_u(base + j)] = s / values[_u(V + j * w + j)]
    return -1


@nb.njit(cache=True, nogil=True)
def _factor_supernode(J: int, first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray,
                      valptr: np.ndarray, snode_of: np.ndarray, values: np.ndarray,
                      relmap: np.ndarray, head: np.ndarray, link: np.ndarray, pos: np.ndarray,
                      buf: np.ndarray, cbuf: np.ndarray, fns: np.ndarray, cw: np.ndarray,
                      iw: np.ndarray, dw: np.ndarray, min_work: int) -> int:
    """Left-looking step of supernode J: apply the updates of the supernodes queued in
    ``head[J]``, factorise J's block, queue J (and the updaters) for the next supernode they
    update. Returns −1 or the column of a non-positive pivot.

    An update, or a supernode's own factorisation, of at least ``min_work`` multiply–adds
    (estimated as the product of its three dimensions) goes to BLAS / LAPACK (``fns``,
    from :func:`softrom.fem._blas.addresses`, with the workspace ``cw, iw, dw``); smaller
    ones run as scalar loops, which beat a library call on a few dozen numbers.
    """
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
        if (mK - p) * (q - p) * wK >= min_work:
            _update_blas(values, rows, relmap, cbuf, fns, cw, iw, dw, rK, mK, wK, VK,
                         p, q, V, w, c0)
        else:
            _update_scalar(values, rows, relmap, buf, rK, mK, wK, VK, p, q, V, w, c0)
        pos[_u(K)] = q
        if q < mK:
            J2 = snode_of[_u(rows[_u(rK + q)])]
            link[_u(K)] = head[_u(J2)]
            head[_u(J2)] = K
        K = nextK
    # the supernode's own block: L_diag, then the rows below
    if w * w * m >= min_work:
        # row-major (m × w) is column-major (w × m): L_diag is Uᵀ of dpotrf's 'U'
        info = _blas.dpotrf_u(fns, cw, iw, w, values, V, w)
        if info != 0:
            return c0 + info - 1
        if m > w:
            _blas.dtrsm_lutn(fns, cw, iw, dw, w, m - w, values, V, w, values, V + w * w, w)
    else:
        bad = _diagonal_scalar(values, V, w, m)
        if bad >= 0:
            return c0 + bad
    pos[_u(J)] = w
    if m > w:
        J2 = snode_of[_u(rows[_u(r0 + w)])]
        link[_u(J)] = head[_u(J2)]
        head[_u(J2)] = J
    return -1


@nb.njit(cache=True, nogil=True, parallel=True)
def _factor(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
            snode_of: np.ndarray, parts: np.ndarray, top: np.ndarray, values: np.ndarray,
            relmap: np.ndarray, head: np.ndarray, link: np.ndarray, pos: np.ndarray,
            buf: np.ndarray, cbuf: np.ndarray, fns: np.ndarray, cw: np.ndarray,
            iw: np.ndarray, dw: np.ndarray, min_work: int) -> int:
    """Supernodal Cholesky in place on ``values`` in the two-way schedule of
    :func:`_two_way_schedule`; returns −1 or the column of the first non-positive pivot.

    Every scratch array has a leading axis of 2, one per half. A half's subtrees are
    updated only by their own supernodes, so the halves run side by side, each queueing the
    updates it owes the top in its own lists; the top's queues are then half 0's followed by
    half 1's, so the order of the updates — and the result — does not depend on whether the
    halves ran on one thread or two.
    """
    head[:] = -1
    bad = np.full(2, -1, np.int64)
    if parts.shape[0] > 0:
        for t in nb.prange(2):
            for k in range(parts.shape[0]):
                if parts[k, 2] != t or bad[t] >= 0:
                    continue
                for J in range(parts[k, 0], parts[k, 1]):
                    b = _factor_supernode(J, first, rowptr, rows, valptr, snode_of, values,
                                          relmap[t], head[t], link, pos, buf[t], cbuf[t],
                                          fns, cw[t], iw[t], dw[t], min_work)
                    if b >= 0:
                        bad[t] = b
                        break
        if bad[0] >= 0 or bad[1] >= 0:         # a half's first failure; columns in postorder
            return bad[0] if bad[1] < 0 or 0 <= bad[0] < bad[1] else bad[1]
        for k in range(top.size):
            J = top[k]
            K = head[0, J]
            if K == -1:
                head[0, J] = head[1, J]
            else:
                while link[K] != -1:
                    K = link[K]
                link[K] = head[1, J]
    for k in range(top.size):
        b = _factor_supernode(top[k], first, rowptr, rows, valptr, snode_of, values,
                              relmap[0], head[0], link, pos, buf[0], cbuf[0], fns, cw[0],
                              iw[0], dw[0], min_work)
        if b >= 0:
            return b
    return -1


@nb.njit(cache=True)
def _work(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, snode_of: np.ndarray,
          min_work: int) -> np.ndarray:
    """What one :func:`_factor` does, counted from the structure alone (its loop without
    the numbers): multiply–adds in scalar loops, multiply–adds in BLAS / LAPACK, entries
    scattered from the update buffer, and library calls, float64 (4,)."""
    ns = first.size - 1
    head = np.full(ns, -1, np.int64)
    link = np.empty(ns, np.int64)
    pos = np.empty(ns, np.int64)
    out = np.zeros(4)
    for J in range(ns):
        c1 = first[J + 1]
        w = c1 - first[J]
        m = rowptr[J + 1] - rowptr[J]
        K = head[J]
        while K != -1:
            nextK = link[K]
            rK = rowptr[K]
            mK = rowptr[K + 1] - rK
            wK = first[K + 1] - first[K]
            p = pos[K]
            q = p
            while q < mK and rows[rK + q] < c1:
                q += 1
            nr = mK - p
            nc = q - p
            entries = nc * nr - nc * (nc - 1) / 2.0
            if nr * nc * wK >= min_work:
                out[1] += wK * entries
                out[2] += entries
                out[3] += 2.0 if nr > nc else 1.0
            else:
                out[0] += wK * entries
            pos[K] = q
            if q < mK:
                J2 = snode_of[rows[rK + q]]
                link[K] = head[J2]
                head[J2] = K
            K = nextK
        own = w * w * w / 6.0 + (m - w) * w * w / 2.0
        if w * w * m >= min_work:
            out[1] += own
            out[3] += 2.0 if m > w else 1.0
        else:
            out[0] += own
        pos[J] = w
        if m > w:
            J2 = snode_of[rows[rowptr[J] + w]]
            link[J] = head[J2]
            head[J2] = J
    return out


@nb.njit(cache=True, inline="always")
def _block(first: np.ndarray, rowptr: np.ndarray, valptr: np.ndarray,
           s: int) -> tuple[int, int, int, int, int]:
    """First column, width, first row entry, height and value offset of supernode s."""
    c0 = first[_u(s)]
    r0 = rowptr[_u(s)]
    return c0, first[_u(s + 1)] - c0, r0, rowptr[_u(s + 1)] - r0, valptr[_u(s)]


@nb.njit(cache=True, inline="always")
def _dot(values: np.ndarray, base: int, xs: np.ndarray, w: int) -> float:
    """Σ_j values[base + j] · xs[j], j < w, in four interleaved partial sums (a fixed order,
    so deterministic): one running sum would chain every addition to the previous one."""
    s0 = s1 = s2 = s3 = 0.0
    j = 0
    while j + 4 <= w:
        s0 += values[_u(base + j)] * xs[_u(j)]
        s1 += values[_u(base + j + 1)] * xs[_u(j + 1)]
        s2 += values[_u(base + j + 2)] * xs[_u(j + 2)]
        s3 += values[_u(base + j + 3)] * xs[_u(j + 3)]
        j += 4
    while j < w:
        s0 += values[_u(base + j)] * xs[_u(j)]
        j += 1
    return (s0 + s1) + (s2 + s3)


@nb.njit(cache=True, nogil=True)
def _forward(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
             values: np.ndarray, lo: int, hi: int, y: np.ndarray, xs: np.ndarray) -> None:
    """L y = y restricted to supernodes lo … hi − 1 (their updates of later rows included)."""
    for s in range(lo, hi):
        c0, w, r0, m, V = _block(first, rowptr, valptr, s)
        for j in range(w):
            t = y[_u(c0 + j)]
            for k in range(j):
                t -= values[_u(V + j * w + k)] * xs[_u(k)]
            t /= values[_u(V + j * w + j)]
            xs[_u(j)] = t
            y[_u(c0 + j)] = t
        for a in range(w, m):
            y[_u(rows[_u(r0 + a)])] -= _dot(values, V + a * w, xs, w)


@nb.njit(cache=True, nogil=True)
def _backward(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
              values: np.ndarray, lo: int, hi: int, y: np.ndarray, xs: np.ndarray) -> None:
    """Lᵀ x = y restricted to supernodes hi − 1 … lo (the later rows already solved)."""
    for s in range(hi - 1, lo - 1, -1):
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


@nb.njit(cache=True, nogil=True, parallel=True)
def _solve_into(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
                values: np.ndarray, perm: np.ndarray, parts: np.ndarray, top: np.ndarray,
                owner: np.ndarray, b: np.ndarray, out: np.ndarray, y: np.ndarray,
                xs: np.ndarray) -> None:
    """out = (L Lᵀ)⁻¹ b in the two-way schedule of :func:`_two_way_schedule`.

    ``y`` (2, n) and ``xs`` (2, max width) are the two halves' scratch. The halves' subtrees
    run side by side; half 1 gathers its updates of the top rows in its own copy, added to
    half 0's afterwards in a fixed order, so the result does not depend on whether the
    halves ran on one thread or two.
    """
    n = b.size
    y0 = y[0]
    y1 = y[1]
    for i in range(n):
        y0[_u(perm[_u(i)])] = b[_u(i)]
    if parts.shape[0] > 0:
        for c in range(n):
            y1[c] = y0[c] if owner[c] == 1 else 0.0
        for t in nb.prange(2):
            for k in range(parts.shape[0]):
                if parts[k, 2] == t:
                    _forward(first, rowptr, rows, valptr, values, parts[k, 0], parts[k, 1],
                             y[t], xs[t])
        for c in range(n):
            if owner[c] == 1:
                y0[c] = y1[c]
            elif owner[c] == 2:
                y0[c] += y1[c]
    for k in range(top.size):
        _forward(first, rowptr, rows, valptr, values, top[k], top[k] + 1, y0, xs[0])
    for k in range(top.size - 1, -1, -1):
        _backward(first, rowptr, rows, valptr, values, top[k], top[k] + 1, y0, xs[0])
    if parts.shape[0] > 0:
        for t in nb.prange(2):                        # both halves read the solved top rows
            for k in range(parts.shape[0] - 1, -1, -1):
                if parts[k, 2] == t:
                    _backward(first, rowptr, rows, valptr, values, parts[k, 0], parts[k, 1],
                              y0, xs[t])
    for i in range(n):
        out[_u(i)] = y0[_u(perm[_u(i)])]


@nb.njit(cache=True, nogil=True)
def _pcg(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, b: np.ndarray,
         first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray, valptr: np.ndarray,
         values: np.ndarray, perm: np.ndarray, parts: np.ndarray, top: np.ndarray,
         owner: np.ndarray, goal: float, max_iter: int,
         x: np.ndarray, r: np.ndarray, z: np.ndarray, p: np.ndarray, ap: np.ndarray,
         y: np.ndarray, xs: np.ndarray) -> int:
    """Conjugate gradients on A x = b preconditioned by the factor (of an earlier matrix).

    Starts from x = P b and stops when ‖P r‖ ≤ goal ‖x‖; x then receives the last
    correction P r. Returns the number of preconditioner applications, or −1 when
    ``max_iter`` is reached without convergence.
    """
    n = b.size
    _solve_into(first, rowptr, rows, valptr, values, perm, parts, top, owner, b, x, y,
                xs)
    uses = 1
    rz = 1.0
    for it in range(max_iter + 1):
        if it == 0:
            for i in range(n):
                s = 0.0
                for k in range(indptr[_u(i)], indptr[_u(i + 1)]):
                    s += data[_u(k)] * x[_u(indices[_u(k)])]
                r[_u(i)] = b[_u(i)] - s
        _solve_into(first, rowptr, rows, valptr, values, perm, parts, top, owner, r, z,
                    y, xs)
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


#: The solves split the elimination tree between two threads when L stores at least this
#: many entries; below, the sweeps take too little time for a second thread to pay.
TWO_WAY_MIN_ENTRIES = 250_000


def _two_way_schedule(first: np.ndarray, rowptr: np.ndarray, rows: np.ndarray,
                      valptr: np.ndarray, snode_of: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the supernodal elimination tree into two halves of disjoint subtrees and a top.

    A subtree's columns depend only on its own supernodes and, through their rows below,
    update only its ancestors, so the two halves can be swept side by side, the top (every
    supernode outside the halves: ancestors of the subtrees) before or after them. Starting
    from the roots, the heaviest subtree is moved into the top (its root) and replaced by its
    children while that lowers the predicted time max(half 0, half 1) + top, the weights
    being stored entries of L; the subtrees go to the lighter half, heaviest first.

    Returns
    -------
    parts : ndarray, shape (k, 3)
        Subtrees as supernode ranges ``lo, hi`` (postorder: a subtree is a range) and the
        half (0 or 1) that sweeps it, in increasing ``lo``; empty when not worth splitting.
    top : ndarray
        The other supernodes, increasing.
    owner : ndarray of int8, shape (n,)
        Each column's half, 2 for the top's columns.
    """
    ns = len(first) - 1
    n = int(first[-1])
    empty = (np.zeros((0, 3), np.int64), np.arange(ns, dtype=np.int64),
             np.full(n, 2, np.int8))
    weight = np.diff(valptr).astype(np.float64)
    total = weight.sum()
    if total < TWO_WAY_MIN_ENTRIES:
        return empty
    widths = np.diff(first)
    heights = np.diff(rowptr)
    below = heights > widths
    sparent = np.full(ns, -1, np.int64)
    sparent[below] = snode_of[rows[rowptr[:-1][below] + widths[below]]]
    subtree = weight.copy()
    size = np.ones(ns, np.int64)
    for s in range(ns):                   # postorder: children before their parent
        p = sparent[s]
        if p >= 0:
            subtree[p] += subtree[s]
            size[p] += size[s]
    children: dict[int, list[int]] = {}
    for s in np.flatnonzero(sparent >= 0):
        children.setdefault(int(sparent[s]), []).append(int(s))

    def halves(roots: list[int]) -> tuple[float, dict[int, int]]:
        load = [0.0, 0.0]
        half = {}
        for r in sorted(roots, key=lambda r: (-subtree[r], r)):
            h = 0 if load[0] <= load[1] else 1
            half[r] = h
            load[h] += subtree[r]
        return max(load), half

    roots = [int(s) for s in np.flatnonzero(sparent < 0)]
    top_weight = 0.0
    best = None
    while True:                           # each pass moves one supernode into the top
        span, half = halves(roots)
        if best is None or span + top_weight < best[0]:
            best = (span + top_weight, half)
        heavy = max(roots, key=lambda r: (subtree[r], -r))
        if heavy not in children or top_weight > total / 2:
            break
        roots.remove(heavy)
        roots.extend(children[heavy])
        top_weight += weight[heavy]
    _, half = best
    parts = np.array(sorted((r - size[r] + 1, r + 1, h) for r, h in half.items()), np.int64)
    if len(set(parts[:, 2].tolist())) < 2:
        return empty
    owner = np.full(n, 2, np.int8)
    in_top = np.ones(ns, bool)
    for lo, hi, h in parts:
        owner[first[lo]:first[hi]] = h
        in_top[lo:hi] = False
    return parts, np.flatnonzero(in_top).astype(np.int64), owner


class SymbolicCholesky:
    """The pattern-only part of the Cholesky factorisation of SPD matrices sharing one
    symmetric CSR pattern: ordering, structure of L, supernodes.

    Parameters
    ----------
    indptr, indices : ndarray
        The CSR pattern (n × n, structurally symmetric, diagonal present). When n is a
        multiple of 3, unknowns 3k, 3k+1, 3k+2 are node k's: the orderings work on the node
        graph, and so does the rest of the analysis when every coupled pair of nodes
        couples all their unknowns (as in the step matrix).
    orderings
        Names from :data:`ORDERINGS` to consider (default all). Each available one is a
        candidate (nested dissection: one per seed of :data:`METIS_SEEDS`, the first only
        above :data:`METIS_ALL_SEEDS_NODES` nodes); the candidate with the fewest predicted
        multiply–adds is used, minimum degree's count being discounted by
        :data:`ORDERING_MARGIN` (another ordering must beat it by more). Ties go to the
        earlier candidate.
    relax
        Merge fundamental supernodes into relaxed ones (CHOLMOD's rule, :func:`_relax`):
        wider dense blocks with a few explicit zeros.

    Attributes
    ----------
    n : int
    nnz_l : int
        Non-zeros of L (diagonal included).
    nnz_stored : int
        Entries of L stored (the lower trapezoids of the blocks): nnz_l plus the explicit
        zeros of relaxed supernodes.
    nnz_a : int
        Entries of the pattern of A.
    flops : float
        Σ_j c_j², c_j the column counts of L: the multiply–adds of one factorisation.
    factor_cost : float
        Counted cost of one factorisation in applications of the factor (one application:
        an L and an Lᵀ sweep and a product with A, as in an iteration of
        :meth:`CholeskyFactor.pcg`); see :data:`FACTOR_COST_BLAS_MADD`. Deterministic: a
        function of the pattern only.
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
                 orderings: tuple[str, ...] = ORDERINGS, relax: bool = True) -> None:
        n = len(indptr) - 1
        self.n = n
        indptr = np.asarray(indptr, np.int64)
        indices = np.asarray(indices, np.int64)
        cands, self.ordering_unavailable, (xg, ag, g) = _candidates(indptr, indices, n,
                                                                    tuple(orderings))
        if not cands:
            raise ValueError("no fill-reducing ordering available: " + "; ".join(
                f"{k}: {v}" for k, v in self.ordering_unavailable.items()))
        # predicted multiply–adds of each candidate from its elimination tree (postordering
        # it, below, renumbers L without changing its column counts)
        self.ordering_flops: dict[str, float] = {}
        best = None
        for name, make in cands:
            cand = make()
            flops = _predicted_flops(xg, ag, g, cand)
            self.ordering_flops[name] = flops
            score = flops * (1.0 - ORDERING_MARGIN) if name == "minimum-degree" else flops
            if best is None or score < best[0]:
                best = (score, name, cand)
        _, self.ordering, perm = best
        # The structure of L by groups (nodes of the step matrix: L has their dense blocks),
        # in the postorder of the elimination tree so that supernodes are runs of
        # consecutive columns.
        q = perm[::g] // g
        parent, _, _ = _group_counts(xg, ag, q)
        post = _postorder(parent)
        renumber = np.argsort(post)          # position in the postorder of each group
        q = renumber[q]
        parent = np.where(parent[post] >= 0, renumber[parent[post]], -1)
        _, _, (pp, pi) = _group_counts(xg, ag, q)
        m = len(q)
        colptr, rowind = _column_structure(pp, pi, parent, m)
        gcounts = np.diff(colptr)
        # fundamental supernodes: group j+1 continues j's when L_{j+1,j} ≠ 0 and
        # struct(j) = {j+1} ∪ struct(j+1); a group's own unknowns always form one
        joins = (parent[:-1] == np.arange(1, m)) & (gcounts[:-1] == gcounts[1:] + 1)
        gfirst = np.r_[np.flatnonzero(np.r_[True, ~joins]), m].astype(np.int64)
        counts = _unknown_counts(gcounts, g) - 1          # strictly below the diagonal
        if relax:
            # the parent of a fundamental supernode: the one holding its first row below
            gwidths = np.diff(gfirst)
            last = gfirst[1:] - 1
            up = parent[last]
            sparent = np.where(up >= 0, np.repeat(np.arange(len(gwidths)), gwidths)[up], -1)
            start = _relax(g * gwidths, g * (gwidths + gcounts[last]), sparent)
            gfirst = np.r_[gfirst[:-1][start], m]
        first = g * gfirst
        widths = np.diff(first)
        # a supernode's rows: its columns, then the structure of its last column (for a
        # relaxed one, the structure of every earlier column is a subset of these)
        heights = widths + counts[first[1:] - 1]
        self.first = first
        self.rowptr = np.r_[0, np.cumsum(heights)].astype(np.int64)
        self.valptr = np.r_[0, np.cumsum(heights * widths)].astype(np.int64)
        self.rows = _supernode_rows(first, self.rowptr, colptr, rowind, g)
        del colptr, rowind, pp, pi
        self.snode_of = np.repeat(np.arange(len(widths), dtype=np.int64), widths)
        self.perm = _expand(np.argsort(q), g)
        self.amap = _value_map(*_permuted(indptr, indices, self.perm), first, self.rowptr,
                               self.rows, self.valptr)
        cl = counts + 1.0
        self.nnz_l = int(cl.sum())
        self.nnz_stored = int(self.valptr[-1] - (widths * (widths - 1) // 2).sum())
        self.flops = float((cl**2).sum())
        self.n_supernodes = len(widths)
        self.max_width = int(widths.max())
        self.nnz_a = len(indices)
        work = _work(first, self.rowptr, self.rows, self.snode_of, BLAS_MIN_WORK)
        self.factor_cost = float(
            (work[0] + work[2] + FACTOR_COST_BLAS_MADD * work[1]
             + FACTOR_COST_BLAS_CALL * work[3]) / (self.nnz_stored + self.nnz_a))
        # the largest update block: (rows of K below its own columns) × (columns of J)
        below = heights - widths
        self.update_size = int((below * np.minimum(below, self.max_width)).max())
        self.parts, self.top, self.owner = _two_way_schedule(first, self.rowptr, self.rows,
                                                             self.valptr, self.snode_of)

    def factor(self, data: np.ndarray) -> CholeskyFactor:
        """Factorise the matrix with CSR values ``data`` (shape (nnz,)).

        Safe to call from a worker thread (the kernel releases the GIL and keeps its
        scratch local). The BLAS is held to one thread for the call (threadpoolctl, a
        process-wide setting, restored when the last factorisation running returns), which
        makes the result bit-for-bit reproducible on a given machine and BLAS build.

        Raises
        ------
        NotPositiveDefinite
            A pivot is not positive; names the (original) row and node.
        """
        values = np.empty(self.valptr[-1])
        _assemble(data, self.amap, values)
        ns = self.n_supernodes
        cw, iw, dw = (np.stack([a, a]) for a in _blas.workspace())
        with _blas.single_threaded():
            bad = _factor(self.first, self.rowptr, self.rows, self.valptr, self.snode_of,
                          self.parts, self.top, values, np.zeros((2, self.n), np.int64),
                          np.empty((2, ns), np.int64), np.empty(ns, np.int64),
                          np.empty(ns, np.int64), np.empty((2, self.max_width)),
                          np.empty((2, self.update_size)), _blas.addresses(), cw, iw, dw,
                          BLAS_MIN_WORK)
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
        self._values32: np.ndarray | None = None
        self._y = np.empty((2, symbolic.n))
        self._xs = np.empty((2, symbolic.max_width))
        self._work = np.empty((4, symbolic.n))

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x = A⁻¹ b; b shape (n,)."""
        s = self.symbolic
        out = np.empty(s.n)
        _solve_into(s.first, s.rowptr, s.rows, s.valptr, self.values, s.perm, s.parts, s.top,
                    s.owner, np.ascontiguousarray(b, dtype=np.float64), out, self._y, self._xs)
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
        if self._values32 is None:
            # The preconditioner of PCG only has to be close to A⁻¹, and the factor of an
            # earlier matrix already differs from the current one far more than
            # single-precision rounding does; the sweeps are memory-bound, so the copy
            # halves their cost. Made on first use: direct solves never need it.
            self._values32 = self.values.astype(np.float32)
        x = np.empty(s.n)
        w = self._work
        uses = _pcg(indptr, indices, data, np.ascontiguousarray(b, dtype=np.float64),
                    s.first, s.rowptr, s.rows, s.valptr, self._values32, s.perm, s.parts, s.top,
                    s.owner, goal, max_iter,
                    x, w[0], w[1], w[2], w[3], self._y, self._xs)
        return x, uses
