"""The supernodal Cholesky against SciPy's LU on matrices with the step matrix's structure."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from softrom.fem.cholesky import NotPositiveDefinite, SymbolicCholesky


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
