"""The ECSW stage: the greedy NNLS, the per-element reduced forces against the FEM's, and the
stage on a small build of the tiny robot."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import softrom.pipeline
from scipy.optimize import nnls
from softrom.core.hrom import element_set, reduced_model
from softrom.fem import FEM
from softrom.pipeline import graph as G
from softrom.pipeline.config import load_config
from softrom.runtime.hrom import load_hrom
from softrom.stages.ecsw import (
    greedy_nnls,
    increment_rows,
    own_basis,
    reduced_element_forces,
    relative_residual,
)
from softrom.stages.errors import StageError
from softrom.store import Store

TINY = Path(softrom.pipeline.__file__).parent / "configs" / "tiny.toml"


@pytest.mark.parametrize("tolerance", [0.1, 0.01, 1e-4])
def test_greedy_nnls_is_nonnegative_and_meets_the_tolerance(tolerance):
    rng = np.random.default_rng(1)
    G_ = np.abs(rng.standard_normal((120, 300))) + rng.standard_normal((120, 300))
    b = G_.sum(axis=1)
    fit = greedy_nnls(G_, b, tolerance)
    assert np.all(fit.weights >= 0)
    assert fit.residual <= tolerance
    # the residual it reports is the one of its weights, computed directly
    assert relative_residual(G_, b, fit.weights) == pytest.approx(fit.residual, rel=1e-6,
                                                                  abs=1e-12)
    # a looser tolerance keeps fewer elements than there are
    assert fit.support.size < 300


def test_greedy_nnls_recovers_a_sparse_nonnegative_solution():
    rng = np.random.default_rng(2)
    G_ = rng.standard_normal((60, 200))
    xi = np.zeros(200)
    xi[[3, 50, 77, 150, 199]] = [1.0, 2.5, 0.3, 4.0, 1.7]
    fit = greedy_nnls(G_, G_ @ xi, 1e-12)
    # the true elements, and at most round-off on any other one it tried
    np.testing.assert_array_equal(np.flatnonzero(fit.weights > 1e-9), [3, 50, 77, 150, 199])
    np.testing.assert_allclose(fit.weights, xi, atol=1e-10)
    # scipy's active set reaches the same optimum
    ref, _ = nnls(G_, G_ @ xi)
    np.testing.assert_allclose(ref, xi, atol=1e-8)


def test_greedy_nnls_fits_a_float32_matrix_without_copying_it():
    rng = np.random.default_rng(7)
    G32 = (np.abs(rng.standard_normal((600, 3000)))
           + rng.standard_normal((600, 3000))).astype(np.float32)
    b = G32.sum(axis=1, dtype=np.float64)
    greedy_nnls(G32[:10].copy(), b[:10], 0.5)            # compiled before it is measured
    tracemalloc.start()
    fit = greedy_nnls(G32, b, 0.1)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # the Gram columns and vectors only: a float64 copy of G alone would be 2 G32.nbytes
    assert peak < 0.5 * G32.nbytes
    # the products are accumulated in float64: the fit is the one of the same numbers in
    # float64, element for element
    ref = greedy_nnls(G32.astype(np.float64), b, 0.1)
    np.testing.assert_array_equal(fit.support, ref.support)
    np.testing.assert_allclose(fit.weights, ref.weights, rtol=1e-12, atol=0)
    assert fit.residual <= 0.1


def test_greedy_nnls_reproduces_the_rows_fitted_as_equalities():
    rng = np.random.default_rng(5)
    G_ = np.abs(rng.standard_normal((200, 400))) + 0.5 * rng.standard_normal((200, 400))
    b = G_.sum(axis=1)
    C = np.abs(rng.standard_normal((6, 400))) * rng.uniform(0.5, 2.0, size=400)
    d = C.sum(axis=1)
    free = greedy_nnls(G_, b, 0.02)
    fit = greedy_nnls(G_, b, 0.02, exact=(C, d))
    # the plain fit misses the extra rows by about its tolerance, the constrained one matches
    # them to far below it, and still meets the tolerance on G (the rows it is stopped by)
    assert relative_residual(C, d, free.weights) > 1e-3
    assert fit.exact_residual == pytest.approx(relative_residual(C, d, fit.weights), rel=1e-9)
    assert fit.exact_residual < 1e-5
    assert fit.residual <= 0.02
    assert relative_residual(G_, b, fit.weights) == pytest.approx(fit.residual, rel=1e-6)
    assert np.all(fit.weights >= 0)


def test_increment_rows_weigh_every_state_alike():
    rng = np.random.default_rng(6)
    r, E = 3, 50
    g_eq = rng.standard_normal((r, E))
    steps = np.array([1e-9, 0.1, 1.0, 30.0])            # distance of each state from g_eq
    G_ = np.concatenate([g_eq + s * rng.standard_normal((r, E)) for s in steps])
    want = G_.reshape(-1, r, E) - g_eq
    norms = np.linalg.norm(want.sum(axis=2), axis=1)
    rows, b = increment_rows(G_.copy(), g_eq, floor=1e-3)
    # each state's target has norm 1, but the one at the equilibrium, which the floor holds
    np.testing.assert_allclose(np.linalg.norm(b.reshape(-1, r), axis=1)[1:], 1.0, rtol=1e-12)
    np.testing.assert_allclose(b.reshape(-1, r)[0], want[0].sum(axis=1) / 1e-3, rtol=1e-12)
    # rows and target scaled alike: b is still the row sums
    np.testing.assert_allclose(rows.sum(axis=1), b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.reshape(-1, r, E)[2], want[2] / norms[2], rtol=1e-12)


@pytest.fixture(scope="module")
def tiny_robot():
    return load_config(TINY).robot


def test_reduced_element_forces_sum_to_the_projected_fem_elastic_force(tiny_robot):
    fem = FEM(tiny_robot)
    rng = np.random.default_rng(3)
    U, _ = np.linalg.qr(rng.standard_normal((fem.n_dof, 6)))
    q_ref = fem.X0.copy()
    q = q_ref + U @ rng.normal(scale=2.0, size=6)          # in the span: projection is exact
    elements, _ = element_set(tiny_robot)
    Gq = reduced_element_forces(elements, U, q_ref, q[None])
    assert Gq.shape == (6, len(tiny_robot.tets))
    # f(q) minus gravity and the springs of the fixed nodes is the elastic force
    f = fem.forces(q) - np.tile(fem.mass * tiny_robot.gravity, fem.n_nodes)
    fd = (3 * tiny_robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    f[fd] += tiny_robot.fixed_stiffness * (q[fd] - fem.X0[fd])
    np.testing.assert_allclose(Gq.sum(axis=1), U.T @ f, rtol=1e-10,
                               atol=1e-10 * np.abs(U.T @ f).max())


# ------------------------------------------------------------------ the stage, small build

SMALL = """
[sample]
pod_ramps = 6
pod_steps = 20
tpwl_ramps = 4
tpwl_steps = 20
interpolation_points = 4
hold_steps = 10
settle_steps = 20
segment_steps = 400

[ecsw]
tolerance = {tolerance}
snapshots = 40
modes = {modes}
"""


def _config(tmp: Path, tolerance: float, modes: int = 0) -> Path:
    text = TINY.read_text()
    for table in ("[sample]",):
        head, _, rest = text.partition(table)
        # drop the built-in table: the small one replaces it
        rest = rest.split("\n[", 1)[1]
        text = head + "[" + rest
    path = tmp / "tiny.toml"
    path.write_text(text + SMALL.format(tolerance=tolerance, modes=modes))
    return path


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """ecsw artifacts of a small tiny build at two tolerances (same simulate and pod)."""
    store = Store(tmp_path_factory.mktemp("ecsw") / "store")
    out = {}
    for tol in (0.05, 0.002):
        cfg = load_config(_config(tmp_path_factory.mktemp(f"t{tol}"), tol))
        keys = {r.stage: r.key for r in G.run(cfg, store, ["ecsw"], write_ref=False)}
        out[tol] = (cfg, keys)
    cfg = load_config(_config(tmp_path_factory.mktemp("modes"), 0.01, MODES))
    out["modes"] = (cfg, {r.stage: r.key for r in G.run(cfg, store, ["ecsw"],
                                                         write_ref=False)})
    return store, out


#: The own basis of the ``modes`` build (the pod stage's has fewer).
MODES = 9


def test_ecsw_stage_meets_its_tolerance_and_keeps_fewer_elements_when_looser(built):
    store, out = built
    kept = {}
    for tol, (cfg, keys) in out.items():
        if tol == "modes":
            continue
        model, meta = load_hrom(store, {"ecsw": keys["ecsw"]})
        assert meta["residual"] <= tol
        assert np.all(meta["weights"] > 0)
        assert meta["heldout_residual"] < 10 * tol      # the fit generalises to unseen states
        assert meta["n_elements"] == len(cfg.robot.tets)
        kept[tol] = model.n_elements
        assert meta["robot_digest"] == cfg.robot.digest
    assert kept[0.05] < kept[0.002] < len(out[0.05][0].robot.tets)


def test_stored_model_steps_as_the_model_built_from_the_mesh(built):
    store, out = built
    cfg, keys = out[0.002]
    model, meta = load_hrom(store, {"ecsw": keys["ecsw"]})
    with store.open("pod", keys["pod"]).h5() as f:
        U, q_ref = f["basis"][()], f["q_ref"][()]
    elements, _ = element_set(cfg.robot)
    direct = reduced_model(cfg.robot, U, q_ref, elements.subset(meta["elements"],
                                                               meta["weights"]))
    rng = np.random.default_rng(4)
    q, v = rng.normal(scale=1.0, size=model.n_modes), rng.normal(size=model.n_modes)
    u = np.array([400.0, 0.0, 150.0, 0.0])
    for a, b in zip(model.step(q, v, u), direct.step(q, v, u), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(meta["rest_state"], U.T @ (cfg.robot.points.ravel() - q_ref))


def _projected_equilibrium(store, cfg, keys, U, q_ref):
    q_eq = np.asarray(store.open("simulate", keys["simulate"]).zarr()["q_equilibrium"][...])
    return U.T @ (q_eq - q_ref)


@pytest.mark.parametrize("which", [0.05, "modes"])
def test_weights_reproduce_the_reduced_force_at_the_equilibrium(built, which):
    store, out = built
    cfg, keys = out[which]
    model, meta = load_hrom(store, {"ecsw": keys["ecsw"]})
    with store.open("pod", keys["pod"]).h5() as f:
        U, q_ref, kind = f["basis"][()], f["q_ref"][()], str(f.attrs["snapshot"])
    if which == "modes":
        U = own_basis(store.open("simulate", keys["simulate"]).zarr(), kind, q_ref, MODES)
    assert model.n_modes == U.shape[1]
    galerkin = reduced_model(cfg.robot, U, q_ref, element_set(cfg.robot)[0])
    q0 = _projected_equilibrium(store, cfg, keys, U, q_ref)
    f, _, _ = model.force_tangent(q0)
    f_all, _, _ = galerkin.force_tangent(q0)
    elastic = f_all - galerkin.force0 + galerkin.spring @ q0
    # even the loose fit (a few elements, 5 % on the training states) is exact there
    assert model.n_elements < len(cfg.robot.tets) / 4
    assert np.abs(f - f_all).max() <= 1e-6 * np.abs(elastic).max()


def test_own_basis_has_the_modes_asked_for_and_contains_the_pod_basis(built):
    store, out = built
    cfg, keys = out["modes"]
    model, _ = load_hrom(store, {"ecsw": keys["ecsw"]})
    with store.open("pod", keys["pod"]).h5() as f:
        U, q_ref, kind = f["basis"][()], f["q_ref"][()], str(f.attrs["snapshot"])
    V = own_basis(store.open("simulate", keys["simulate"]).zarr(), kind, q_ref, MODES)
    assert U.shape[1] < MODES == model.n_modes
    np.testing.assert_allclose(V.T @ V, np.eye(MODES), atol=1e-12)
    # the pod stage's modes are the leading ones of the same snapshots
    cosines = np.linalg.svd(V.T @ U, compute_uv=False)
    assert cosines.min() > 1 - 1e-6
    # the stored model's rows are the own basis' at its active nodes
    np.testing.assert_array_equal(model.node_basis,
                                  V.reshape(-1, 3, MODES)[model.active_nodes])
    # more modes than snapshots is a config error naming the key
    with pytest.raises(StageError, match="ecsw.modes"):
        own_basis(store.open("simulate", keys["simulate"]).zarr(), kind, q_ref, 10**6)
