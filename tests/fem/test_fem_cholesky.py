"""The supernodal Cholesky against SciPy's LU on matrices with the step matrix's structure
(random ones, and the step matrices of a generated Diamond), its BLAS path, and the choice
of its fill-reducing ordering."""

from __future__ import annotations

import tomllib

import numba as nb
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg
from femtest_helpers import REPO
from scipy.sparse.linalg import splu
from softrom.fem import cholesky
from softrom.fem.cholesky import METIS_SEEDS, ORDERING_MARGIN, NotPositiveDefinite, SymbolicCholesky

#: A BLAS threshold that sends every update and diagonal block to the scalar loops.
SCALAR_ONLY = 1 << 62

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
    # supernodes exist (the 3 unknowns of a node share structure)
    assert sym.n_supernodes < matrix.shape[0] / 3 + 1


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
    ((20, 8, 4), "minimum-degree"),          # it predicts fewer, but within the margin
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
    # the prediction (on the node graph) is the count of the factor actually built: Σ c_j²
    # of the columns of its fundamental supernodes
    assert sym.flops == flops[sym.ordering]
    exact = SymbolicCholesky(a.indptr, a.indices, relax=False)
    assert np.array_equal(exact.perm, sym.perm)
    heights = np.diff(exact.rowptr)
    widths = np.diff(exact.first)
    counts = np.concatenate([h - np.arange(w) for h, w in zip(heights, widths, strict=True)])
    assert sym.flops == exact.flops == float((counts.astype(np.int64) ** 2).sum())
    assert sym.nnz_l == exact.nnz_l == exact.nnz_stored == counts.sum()
    # relaxed supernodes: fewer, wider blocks holding some explicit zeros
    assert sym.n_supernodes < exact.n_supernodes
    assert sym.nnz_l < sym.nnz_stored < 1.2 * sym.nnz_l
    assert relative_solve_error(a, sym) <= 1e-12
    assert relative_solve_error(a, exact) <= 1e-12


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


# ---------------------------------------------------------------- the generated Diamond
@pytest.fixture(scope="module")
def diamond_matrices() -> list[sp.csr_matrix]:
    """Step matrices of a generated Diamond (624 nodes): at rest, and after 20 steps with
    one cable pulling (the matrix the reuse solver factorises mid-run)."""
    from softrom.core.robot_table import load_robot
    from softrom.fem import FEM

    config = REPO / "pipeline" / "configs" / "diamond.toml"
    with open(config, "rb") as fh:
        table = tomllib.load(fh)["robot"]
    table["generator_options"] = {**table.get("generator_options", {}), "resolution": 14.0}
    robot = load_robot(table, base_dir=config.parent)
    model = FEM(robot)
    q, v = model.X0.copy(), np.zeros(model.n_dof)
    u = np.zeros(len(robot.cables))
    u[0] = 0.5 * robot.cables[0].max_tension
    out = []
    for steps in (0, 20):
        for _ in range(steps):
            q, v = model.step(q, v, u)
        model._forces(q, with_tangent=True)
        a = model._kdata * model._c_stiff
        a[model._diag] += model._c_mass
        out.append(sp.csr_matrix((a, model._indices, model._indptr), shape=(model.n_dof,) * 2))
    return out


@pytest.mark.parametrize("min_work", [0, cholesky.BLAS_MIN_WORK, SCALAR_ONLY],
                         ids=["blas-everywhere", "default", "scalar-only"])
def test_fem_matrices_factor_and_solve_like_scipy(diamond_matrices, monkeypatch, min_work):
    monkeypatch.setattr(cholesky, "BLAS_MIN_WORK", min_work)
    rest = diamond_matrices[0]
    sym = SymbolicCholesky(rest.indptr, rest.indices)
    # supernodes wide enough for the dense kernels to matter (the default threshold sends
    # blocks of 16 × 16 × 16 multiply–adds and more to BLAS)
    assert sym.max_width >= 64
    rng = np.random.default_rng(3)
    for a in diamond_matrices:
        _check_factor_and_solve(sym, a, rng)


def _check_factor_and_solve(sym: SymbolicCholesky, a: sp.csr_matrix,
                            rng: np.random.Generator) -> tuple:
    """L Lᵀ is P A Pᵀ entry by entry, and a solve matches SciPy's LU; returns the factor,
    a right-hand side and SciPy's solution."""
    f = sym.factor(a.data)
    lower = _dense_l(sym, f)
    pa = a.toarray()[np.argsort(sym.perm)][:, np.argsort(sym.perm)]
    assert np.abs(lower @ lower.T - pa).max() <= 1e-13 * np.abs(pa).max()
    b = rng.standard_normal(a.shape[0])
    ref = splu(a.tocsc()).solve(b)
    assert np.linalg.norm(f.solve(b) - ref) <= 1e-11 * np.linalg.norm(ref)
    return f, b, ref


def _dense_l(sym: SymbolicCholesky, f) -> np.ndarray:  # noqa: ANN001
    """L as a dense array from the supernode blocks."""
    lower = np.zeros((sym.n, sym.n))
    for s in range(sym.n_supernodes):
        c0, c1 = sym.first[s], sym.first[s + 1]
        rows = sym.rows[sym.rowptr[s]:sym.rowptr[s + 1]]
        block = f.values[sym.valptr[s]:sym.valptr[s + 1]].reshape(len(rows), c1 - c0)
        lower[rows, c0:c1] = block
    return np.tril(lower)


def test_blas_and_scalar_kernels_agree_to_round_off(diamond_matrices, monkeypatch):
    a = diamond_matrices[1]
    sym = SymbolicCholesky(a.indptr, a.indices)
    monkeypatch.setattr(cholesky, "BLAS_MIN_WORK", SCALAR_ONLY)
    scalar = sym.factor(a.data).values
    monkeypatch.setattr(cholesky, "BLAS_MIN_WORK", 0)
    blas = sym.factor(a.data).values
    # different summation orders (so the BLAS path did run), same factor to round-off
    assert not np.array_equal(blas, scalar)
    assert np.abs(blas - scalar).max() <= 1e-12 * np.abs(scalar).max()


def test_factorisations_are_bit_identical(diamond_matrices, monkeypatch):
    a = diamond_matrices[1]
    one = SymbolicCholesky(a.indptr, a.indices)
    two = SymbolicCholesky(a.indptr.copy(), a.indices.copy())
    assert one.ordering == two.ordering and np.array_equal(one.perm, two.perm)
    assert np.array_equal(one.first, two.first) and np.array_equal(one.rows, two.rows)
    for min_work in (0, cholesky.BLAS_MIN_WORK):
        monkeypatch.setattr(cholesky, "BLAS_MIN_WORK", min_work)
        x = one.factor(a.data).values
        assert np.array_equal(x, one.factor(a.data).values)
        assert np.array_equal(x, two.factor(a.data.copy()).values)


def test_not_positive_definite_on_the_blas_path(diamond_matrices, monkeypatch):
    monkeypatch.setattr(cholesky, "BLAS_MIN_WORK", 0)
    a = diamond_matrices[0].copy()
    sym = SymbolicCholesky(a.indptr, a.indices)
    # the unknown eliminated last sits in the widest (root) block, factorised by dpotrf
    row = int(np.flatnonzero(sym.perm == sym.n - 1)[0])
    diag = np.flatnonzero(np.repeat(np.arange(a.shape[0]), np.diff(a.indptr)) == a.indices)
    a.data[diag[row]] = -a.data[diag[row]]
    with pytest.raises(NotPositiveDefinite, match=f"pivot of row {row} "):
        sym.factor(a.data)


@pytest.fixture(scope="module")
def diamond_pattern() -> tuple[np.ndarray, np.ndarray]:
    """CSR pattern of the step matrix of the built-in Diamond (~1,600 nodes)."""
    from softrom.core.robot_table import load_robot
    from softrom.fem.model import _csr_pattern

    config = REPO / "pipeline" / "configs" / "diamond.toml"
    with open(config, "rb") as fh:
        table = tomllib.load(fh)["robot"]
    robot = load_robot(table, base_dir=config.parent)
    indptr, indices, _, _ = _csr_pattern(np.asarray(robot.tets, np.int64), len(robot.points))
    return indptr.astype(np.int64), indices.astype(np.int64)


def test_analysis_needs_no_trial_factorisation(diamond_pattern, monkeypatch):
    """No LU (SuperLU) runs in the analysis, and on the built-in Diamond its approximate
    minimum degree predicts fewer flops than SuperLU's minimum degree (the candidate it
    replaces, which took a trial factorisation) and than nested dissection."""
    indptr, indices = diamond_pattern
    n = len(indptr) - 1
    a = sp.csc_matrix((np.ones(len(indices)), indices, indptr), shape=(n, n))
    a = a + sp.diags(np.full(n, 100.0))
    lu = splu(a.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    superlu = cholesky._predicted_flops(*cholesky._graph(indptr, indices, n, 1), 1,
                                        np.asarray(lu.perm_c, np.int64))

    def refuse(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError("the analysis called splu")

    monkeypatch.setattr(scipy.sparse.linalg, "splu", refuse)
    monkeypatch.setattr(scipy.sparse.linalg._dsolve.linsolve, "splu", refuse)
    sym = SymbolicCholesky(indptr, indices)
    assert sym.ordering == "minimum-degree"
    assert sym.flops < 0.97 * superlu
    assert sym.flops < min(v for k, v in sym.ordering_flops.items() if k != "minimum-degree")


# ---------------------------------------------------------------- minimum degree
def test_minimum_degree_of_a_tree_has_no_fill():
    """Eliminating leaves first never fills a tree: L has the pattern of A's lower part."""
    rng = np.random.default_rng(7)
    m = 300
    parent = np.array([rng.integers(0, k) for k in range(1, m)])      # vertex k+1's parent
    child = np.arange(1, m)
    g = sp.coo_matrix((np.ones(m - 1), (child, parent)), shape=(m, m))
    g = (g + g.T).tocsr()
    xadj, adjncy = g.indptr.astype(np.int64), g.indices.astype(np.int64)
    order = cholesky._amd(xadj, adjncy)
    assert np.array_equal(np.sort(order), np.arange(m))
    perm = np.empty(m, np.int64)
    perm[order] = np.arange(m)
    # columns: the diagonal and the parent, the root's the diagonal only
    assert cholesky._predicted_flops(xadj, adjncy, 1, perm) == 4 * (m - 1) + 1
    assert np.array_equal(cholesky._amd(xadj, adjncy), order)


def test_minimum_degree_on_a_grid_beats_a_random_order():
    a = grid_spd(12, 12, 12, block=1)
    xadj, adjncy = cholesky._graph(a.indptr.astype(np.int64), a.indices.astype(np.int64),
                                   a.shape[0], 1)
    shuffled = np.random.default_rng(0).permutation(a.shape[0])
    random = cholesky._predicted_flops(xadj, adjncy, 1, shuffled)
    amd = cholesky._predicted_flops(xadj, adjncy, 1, cholesky._minimum_degree(xadj, adjncy, 1))
    assert amd < 0.2 * random


# ---------------------------------------------------------------- counted cost
def test_counted_work_is_the_multiply_adds_of_the_factorisation(diamond_matrices):
    """The structural traversal behind ``factor_cost`` counts the factorisation's
    multiply–adds: Σ_j b_j (b_j + 1) / 2 over the columns, b_j the non-zeros below the
    diagonal (the own blocks' share is counted by a formula exact to O(w²) per block)."""
    a = diamond_matrices[0]
    sym = SymbolicCholesky(a.indptr, a.indices, relax=False)
    below = np.concatenate([h - 1 - np.arange(w) for h, w in
                            zip(np.diff(sym.rowptr), np.diff(sym.first), strict=True)])
    exact = float((below * (below + 1) / 2).sum())
    scalar = cholesky._work(sym.first, sym.rowptr, sym.rows, sym.snode_of, SCALAR_ONLY)
    blas = cholesky._work(sym.first, sym.rowptr, sym.rows, sym.snode_of, 0)
    assert scalar[0] == pytest.approx(exact, rel=0.02)
    assert scalar[1] == scalar[3] == 0.0
    assert blas[0] == 0.0 and blas[1] == pytest.approx(scalar[0])
    assert blas[3] >= sym.n_supernodes             # at least one call per supernode
    # the cost counts a BLAS multiply–add as a fraction of a scalar one
    default = SymbolicCholesky(a.indptr, a.indices)
    work = cholesky._work(default.first, default.rowptr, default.rows, default.snode_of,
                          cholesky.BLAS_MIN_WORK)
    units = (work[0] + work[2] + cholesky.FACTOR_COST_BLAS_MADD * work[1]
             + cholesky.FACTOR_COST_BLAS_CALL * work[3]) / (default.nnz_stored + a.nnz)
    assert default.factor_cost == pytest.approx(units)
    assert 1.0 < default.factor_cost < default.flops / default.nnz_l


def test_blas_is_held_to_one_thread_and_restored(matrix):
    from softrom.fem import _blas
    from threadpoolctl import threadpool_info

    def threads() -> list[int]:
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    before = threads()
    with _blas.single_threaded():
        with _blas.single_threaded():              # nested (as from two threads)
            assert set(threads()) == {1}
        assert set(threads()) == {1}               # the outer context still holds it
    assert threads() == before
    SymbolicCholesky(matrix.indptr, matrix.indices).factor(matrix.data)
    assert threads() == before


# ---------------------------------------------------------------- two-way schedule
@pytest.fixture()
def split_always(monkeypatch):
    """Every analysis splits the tree in two, however small the matrix."""
    monkeypatch.setattr(cholesky, "TWO_WAY_MIN_ENTRIES", 0)


def test_two_way_schedule_covers_the_tree_with_independent_halves(diamond_matrices,
                                                                  split_always):
    a = diamond_matrices[0]
    sym = SymbolicCholesky(a.indptr, a.indices)
    parts, top = sym.parts, sym.top
    assert set(parts[:, 2].tolist()) == {0, 1}
    covered = np.zeros(sym.n_supernodes, int)
    for lo, hi, _ in parts:
        covered[lo:hi] += 1
    covered[top] += 1
    assert (covered == 1).all()                    # halves and top partition the tree
    part_of = np.full(sym.n_supernodes, -1)
    for k, (lo, hi, _) in enumerate(parts):
        part_of[lo:hi] = k
    widths, heights = np.diff(sym.first), np.diff(sym.rowptr)
    for s in range(sym.n_supernodes):              # a subtree updates itself and the top only
        rows = sym.rows[sym.rowptr[s] + widths[s]:sym.rowptr[s] + heights[s]]
        targets = part_of[sym.snode_of[rows]]
        assert ((targets == part_of[s]) | (targets == -1)).all()
    load = [sum(sym.valptr[hi] - sym.valptr[lo] for lo, hi, h in parts if h == t)
            for t in (0, 1)]
    assert max(load) <= 0.6 * sum(load)
    assert np.array_equal(sym.owner, np.repeat(
        np.where(part_of >= 0, parts[np.maximum(part_of, 0), 2], 2), widths))


def test_two_way_factor_solves_like_scipy(diamond_matrices, split_always):
    rng = np.random.default_rng(5)
    for a in diamond_matrices:
        sym = SymbolicCholesky(a.indptr, a.indices)
        f, b, ref = _check_factor_and_solve(sym, a, rng)
        x, uses = f.pcg(a.indptr, a.indices, a.data, b, 1e-10, 30)
        assert uses >= 2 and np.linalg.norm(x - ref) <= 1e-9 * np.linalg.norm(ref)


@pytest.mark.skipif(nb.config.NUMBA_NUM_THREADS < 2, reason="numba has one thread here")
def test_two_way_results_do_not_depend_on_the_thread_count(diamond_matrices, split_always):
    a, later = diamond_matrices
    sym = SymbolicCholesky(a.indptr, a.indices)
    b = np.random.default_rng(2).standard_normal(a.shape[0])
    runs = []
    before = nb.get_num_threads()
    try:
        for threads in (1, 2):
            nb.set_num_threads(threads)
            f = sym.factor(a.data)
            runs.append((f.values, f.solve(b),
                         f.pcg(later.indptr, later.indices, later.data, b, 1e-10, 30)[0]))
    finally:
        nb.set_num_threads(before)
    for one, two in zip(*runs, strict=True):
        assert np.array_equal(one, two)


def test_two_way_reports_the_first_failing_pivot(diamond_matrices, split_always):
    a = diamond_matrices[0].copy()
    sym = SymbolicCholesky(a.indptr, a.indices)
    diag = np.flatnonzero(np.repeat(np.arange(a.shape[0]), np.diff(a.indptr)) == a.indices)
    inv = np.argsort(sym.perm)                     # the original row of each column of L
    col0 = int(np.flatnonzero(sym.owner == 0)[-1])
    col1 = int(np.flatnonzero(sym.owner == 1)[-1])
    for cols in ((col0,), (col1,), (col0, col1)):
        bad = a.copy()
        for c in cols:
            bad.data[diag[inv[c]]] = -bad.data[diag[inv[c]]]
        with pytest.raises(NotPositiveDefinite, match=f"pivot of row {inv[min(cols)]} "):
            sym.factor(bad.data)
