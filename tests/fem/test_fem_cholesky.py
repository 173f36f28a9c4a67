"""The supernodal Cholesky against SciPy's LU on matrices with the step matrix's structure,
and the choice of its fill-reducing ordering."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from softrom.fem import cholesky
from softrom.fem.cholesky import METIS_SEEDS, ORDERING_MARGIN, NotPositiveDefinite, SymbolicCholesky

needs_pymetis = pytest.mark.skipif(
    cholesky.pymetis is None,
    reason="pymetis is not installed: the nested-dissection ordering is not available")


def grid_spd(nx: int, ny: int, nz: int, block: int = 3, seed: int = 0) -> sp.csr_matrix:
    """SPD matrix on a 3-D grid graph with 27-point stencil and `block` unknowns per node
    (the step matrix's shape: 3 × 3 blocks between mesh neighbours), random values."""
    rng = np.random.default_rng(seed)
    idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                a = idx[max(dx, 0):nx + min(dx, 0), max(dy, 0):ny + min(dy, 0),
                        max(dz, 0):nz + min(dz, 0)]
                b = idx[max(-dx, 0):nx + min(-dx, 0), max(-dy, 0):ny + min(-dy, 0),
                        max(-dz, 0):nz + min(-dz, 0)]
                rows.append(a.ravel())
                cols.append(b.ravel())
    g = sp.csr_matrix((np.ones(sum(len(r) for r in rows)),
                       (np.concatenate(rows), np.concatenate(cols))))
    g = sp.kron(g, np.ones((block, block))).tocsr()
    x = sp.random(g.shape[0], g.shape[0], density=1.0, random_state=seed, format="csr")
    a = g.multiply(x)
    a = a + a.T                                          # symmetric, values in (0, 2)
    a = a + sp.diags(np.asarray(abs(a).sum(axis=1)).ravel() + rng.uniform(0.1, 1, a.shape[0]))
    a = a.tocsr()
    a.sort_indices()
    return a


@pytest.fixture(scope="module")
def matrix() -> sp.csr_matrix:
    return grid_spd(7, 6, 5)


def test_solve_matches_lu(matrix):
    sym = SymbolicCholesky(matrix.indptr, matrix.indices)
    f = sym.factor(matrix.data)
    b = np.random.default_rng(1).standard_normal(matrix.shape[0])
    x = f.solve(b)
    ref = splu(matrix.tocsc()).solve(b)
    assert np.linalg.norm(x - ref) <= 1e-12 * np.linalg.norm(ref)
    assert np.linalg.norm(matrix @ x - b) <= 1e-12 * np.linalg.norm(b)
    # supernodes exist (the 3 unknowns of a node share structure) and the ordering's fill
    # is SuperLU's own: L has the non-zeros of SuperLU's symmetric-mode L
    assert sym.n_supernodes < matrix.shape[0] / 3 + 1
    lu = splu(matrix.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    assert sym.nnz_l <= lu.L.nnz


def test_same_pattern_new_values_and_forests():
    a = grid_spd(5, 4, 4, seed=3)
    # two disconnected copies: the elimination tree is a forest
    two = sp.block_diag([a, grid_spd(5, 4, 4, seed=4)]).tocsr()
    two.sort_indices()
    sym = SymbolicCholesky(two.indptr, two.indices)
    rng = np.random.default_rng(2)
    for _ in range(3):
        data = two.data * rng.uniform(0.9, 1.1, two.nnz)
        m = sp.csr_matrix((data, two.indices, two.indptr), shape=two.shape)
        m = (m + m.T) * 0.5                          # keep it symmetric on the same pattern
        m = m.tocsr()
        m.sort_indices()
        assert np.array_equal(m.indices, two.indices)
        b = rng.standard_normal(two.shape[0])
        x = sym.factor(m.data).solve(b)
        assert np.linalg.norm(m @ x - b) <= 1e-12 * np.linalg.norm(b)


def test_not_positive_definite_names_the_row(matrix):
    sym = SymbolicCholesky(matrix.indptr, matrix.indices)
    bad = matrix.copy()
    row = 40
    diag = np.flatnonzero(np.repeat(np.arange(bad.shape[0]), np.diff(bad.indptr))
                          == bad.indices)
    bad.data[diag[row]] = -1.0
    with pytest.raises(NotPositiveDefinite, match="not positive definite: pivot of row"):
        sym.factor(bad.data)


def test_pcg_with_an_older_factor(matrix):
    sym = SymbolicCholesky(matrix.indptr, matrix.indices)
    rng = np.random.default_rng(5)
    older = sym.factor(matrix.data)
    drift = sp.diags(rng.uniform(0.0, 0.3, matrix.shape[0]) * matrix.diagonal())
    a = (matrix + drift).tocsr()
    a.sort_indices()
    b = rng.standard_normal(a.shape[0])
    exact = splu(a.tocsc()).solve(b)
    x, uses = older.pcg(a.indptr, a.indices, a.data, b, 1e-11, 50)
    assert 2 < uses < 50
    assert np.linalg.norm(x - exact) <= 1e-9 * np.linalg.norm(exact)
    # the plain solve with the older factor is far off: PCG did the work
    assert np.linalg.norm(older.solve(b) - exact) > 1e-3 * np.linalg.norm(exact)
    _, uses = older.pcg(a.indptr, a.indices, a.data, b, 1e-11, 2)
    assert uses == -1


def relative_solve_error(a: sp.csr_matrix, sym: SymbolicCholesky, seed: int = 1) -> float:
    b = np.random.default_rng(seed).standard_normal(a.shape[0])
    ref = splu(a.tocsc()).solve(b)
    return float(np.linalg.norm(sym.factor(a.data).solve(b) - ref) / np.linalg.norm(ref))


@needs_pymetis
def test_nested_dissection_keeps_node_triples_and_solves():
    a = grid_spd(10, 10, 10)
    sym = SymbolicCholesky(a.indptr, a.indices, orderings=("nested-dissection",))
    assert sym.ordering.startswith("nested-dissection(seed=")
    assert list(sym.ordering_flops) == [f"nested-dissection(seed={s})" for s in METIS_SEEDS]
    perm = sym.perm
    assert np.array_equal(np.sort(perm), np.arange(a.shape[0]))      # a permutation
    # node k's unknowns 3k, 3k+1, 3k+2 stay consecutive and in order, also after the
    # postorder of the elimination tree
    triples = perm.reshape(-1, 3)
    assert np.all(triples[:, 0] % 3 == 0)
    assert np.array_equal(triples - triples[:, :1], np.tile(np.arange(3), (len(triples), 1)))
    assert relative_solve_error(a, sym) <= 1e-12


@needs_pymetis
@pytest.mark.parametrize("dims, expected", [
    ((10, 10, 10), "nested-dissection"),     # nested dissection predicts > 10 % fewer flops
    ((16, 16, 4), "minimum-degree"),         # it predicts fewer, but within the margin
    ((7, 6, 5), "minimum-degree"),           # minimum degree predicts fewer flops outright
])
def test_the_ordering_with_the_fewest_predicted_flops_is_chosen(dims, expected):
    a = grid_spd(*dims)
    sym = SymbolicCholesky(a.indptr, a.indices)
    flops = sym.ordering_flops
    assert list(flops) == ["minimum-degree"] + [f"nested-dissection(seed={s})"
                                                for s in METIS_SEEDS]
    assert sym.ordering_unavailable == {}
    score = {k: v * (1 - ORDERING_MARGIN) if k == "minimum-degree" else v
             for k, v in flops.items()}
    assert sym.ordering == min(score, key=score.get)
    assert sym.ordering.startswith(expected)
    # the prediction is the count of the factor actually built: Σ c_j² of its columns
    assert sym.flops == flops[sym.ordering]
    heights = np.diff(sym.rowptr)
    widths = np.diff(sym.first)
    counts = np.concatenate([h - np.arange(w) for h, w in zip(heights, widths, strict=True)])
    assert sym.flops == float((counts.astype(np.int64) ** 2).sum())
    assert sym.nnz_l == counts.sum()
    assert relative_solve_error(a, sym) <= 1e-12


@needs_pymetis
def test_same_pattern_same_permutation():
    a = grid_spd(10, 10, 10)
    one = SymbolicCholesky(a.indptr, a.indices)
    two = SymbolicCholesky(a.indptr.astype(np.int64), a.indices.astype(np.int64))
    assert one.ordering == two.ordering
    assert one.ordering_flops == two.ordering_flops
    assert np.array_equal(one.perm, two.perm)
    for seed in METIS_SEEDS:                 # each candidate by itself, too
        xadj, adjncy = cholesky._node_graph(a.indptr.astype(np.int64),
                                            a.indices.astype(np.int64), a.shape[0])
        assert np.array_equal(cholesky._nested_dissection(xadj, adjncy, seed),
                              cholesky._nested_dissection(xadj, adjncy, seed))


def test_without_pymetis_minimum_degree_is_used_and_reported(matrix, monkeypatch):
    reference = SymbolicCholesky(matrix.indptr, matrix.indices, orderings=("minimum-degree",))
    monkeypatch.setattr(cholesky, "pymetis", None)
    sym = SymbolicCholesky(matrix.indptr, matrix.indices)
    assert sym.ordering == "minimum-degree"
    assert list(sym.ordering_flops) == ["minimum-degree"]
    assert sym.ordering_unavailable == {"nested-dissection": "pymetis is not installed"}
    assert np.array_equal(sym.perm, reference.perm)
    with pytest.raises(ValueError, match="nested-dissection: pymetis is not installed"):
        SymbolicCholesky(matrix.indptr, matrix.indices, orderings=("nested-dissection",))


def test_ordering_names_and_patterns_not_made_of_nodes():
    with pytest.raises(ValueError, match="unknown ordering 'amd'"):
        SymbolicCholesky(np.array([0, 1]), np.array([0]), orderings=("amd",))
    a = grid_spd(5, 4, 4, block=1)           # 80 unknowns: not nodes of 3
    sym = SymbolicCholesky(a.indptr, a.indices)
    assert sym.ordering == "minimum-degree"
    if cholesky.pymetis is not None:
        assert sym.ordering_unavailable == {
            "nested-dissection": "80 unknowns are not whole nodes of 3"}
    assert relative_solve_error(a, sym) <= 1e-12
