"""The reuse solver stays within 1e-9 of a direct solve at every step."""

from __future__ import annotations

import meshio
import numba as nb
import numpy as np
import pytest
import scipy.sparse as sp
from femtest_helpers import beam_mesh, beam_table
from scipy.sparse.linalg import splu
from softrom.bench.fem import solve_accuracy, synthetic_inputs
from softrom.core.robot_table import load_robot
from softrom.fem import FEM
from softrom.fem.solver import StepSolver


@pytest.fixture(scope="module")
def beam_robot(tmp_path_factory):
    path = tmp_path_factory.mktemp("solver") / "beam.vtu"
    p, t = beam_mesh(100.0, 6.0, 5.0, 16, 2, 2)
    meshio.write(path, meshio.Mesh(p, [("tetra", t)]))
    # soft enough to swing through large rotations under the cable
    return load_robot(beam_table(str(path), young_modulus=5000.0))


def test_reuse_matches_direct_at_every_step(beam_robot):
    u = np.zeros((300, 1))
    u[20:120] = 60.0
    u[160:] = np.linspace(0.0, 80.0, 140)[:, None]
    assert solve_accuracy(beam_robot, u) <= 1e-9
    reuse, direct = FEM(beam_robot), FEM(beam_robot, solver="direct")
    Qr, Vr = reuse.simulate(u)
    Qd, Vd = direct.simulate(u)
    assert np.abs(Qr - Qd).max() <= 1e-8 * np.abs(Qd - reuse.X0).max()
    assert reuse._solver.stats["factorizations"] < 0.5 * len(u)
    assert direct._solver.stats["factorizations"] == len(u)


def test_reuse_on_the_paper_diamond(paper_robot):
    u = synthetic_inputs(paper_robot, 60, settle=0, hold=20, fraction=0.8)
    assert solve_accuracy(paper_robot, u) <= 1e-9


def test_refactorisation_is_deterministic(beam_robot):
    u = synthetic_inputs(beam_robot, 120, settle=10, hold=15, fraction=1.0)
    a, b = FEM(beam_robot), FEM(beam_robot)
    assert np.array_equal(a.simulate(u)[0], b.simulate(u)[0])
    assert a._solver.stats == {**b._solver.stats, "factor_s": a._solver.stats["factor_s"],
                               "pcg_s": a._solver.stats["pcg_s"]}


def test_solver_falls_back_when_pcg_cannot_converge():
    rng = np.random.default_rng(0)
    n = 60
    B = sp.random(n, n, density=0.1, random_state=1) + sp.identity(n) * 5
    A = (B @ B.T).tocsr()
    A.sort_indices()
    solver = StepSolver(A.indptr, A.indices, tolerance=1e-9, max_iter=2)
    b = rng.standard_normal(n)
    solver.solve(A.data.copy(), b)                     # factorises A
    far = (A + sp.diags(rng.uniform(0, 50, n))).tocsr()
    far.sort_indices()
    assert np.array_equal(far.indices, A.indices)       # same pattern, very different values
    x = solver.solve(far.data.copy(), b)
    exact = splu(far.tocsc()).solve(b)
    assert np.linalg.norm(x - exact) <= 1e-12 * np.linalg.norm(exact)
    assert solver.stats["fallbacks"] == 1 and solver.stats["factorizations"] == 2
    with pytest.raises(ValueError, match="tolerance"):
        StepSolver(A.indptr, A.indices, tolerance=2.0)


@pytest.fixture(scope="module")
def small_diamond():
    import tomllib

    from femtest_helpers import REPO

    config = REPO / "pipeline" / "configs" / "diamond.toml"
    with open(config, "rb") as fh:
        table = tomllib.load(fh)["robot"]
    table["generator_options"] = {**table.get("generator_options", {}), "resolution": 14.0}
    return load_robot(table, base_dir=config.parent)


@pytest.mark.skipif(nb.config.NUMBA_NUM_THREADS < 2, reason="numba has one thread here")
def test_two_threads_give_the_same_trajectory_bit_for_bit(small_diamond, monkeypatch):
    """The element loop and the Cholesky run two halves side by side; the halves share no
    node, and a simulation is the same on one thread or two."""
    from softrom.fem import cholesky

    whole = FEM(small_diamond)                          # small: no split by default
    assert whole._element_bounds[2] == 0
    monkeypatch.setattr(cholesky, "TWO_WAY_MIN_ENTRIES", 0)
    model = FEM(small_diamond)
    lo0, hi0, hi1, end = model._element_bounds
    assert 0 < hi0 < hi1 < end == len(model._tets)
    first, second = model._tets[lo0:hi0], model._tets[hi0:hi1]
    assert not set(first.ravel().tolist()) & set(second.ravel().tolist())
    q = model.X0 + np.random.default_rng(0).standard_normal(model.n_dof)
    model._forces(q, with_tangent=True)
    whole._forces(q, with_tangent=True)
    scale = np.abs(whole._kdata).max()
    assert np.abs(model._kdata - whole._kdata).max() <= 1e-14 * scale
    assert np.abs(model._f - whole._f).max() <= 1e-12 * np.abs(whole._f).max()
    u = np.zeros((40, len(small_diamond.cables)))
    u[:, 0] = 0.5 * small_diamond.cables[0].max_tension
    before = nb.get_num_threads()
    runs = []
    try:
        for threads in (1, 2):
            nb.set_num_threads(threads)
            runs.append(FEM(small_diamond).simulate(u, nodes=[small_diamond.end_effector]))
    finally:
        nb.set_num_threads(before)
    for one, two in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(one, two)
