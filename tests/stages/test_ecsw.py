"""The ECSW stage: the greedy NNLS, the per-element reduced forces against the FEM's, and the
stage on a small build of the tiny robot."""

from __future__ import annotations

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
from softrom.stages.ecsw import greedy_nnls, reduced_element_forces, relative_residual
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
"""


def _config(tmp: Path, tolerance: float) -> Path:
    text = TINY.read_text()
    for table in ("[sample]",):
        head, _, rest = text.partition(table)
        # drop the built-in table: the small one replaces it
        rest = rest.split("\n[", 1)[1]
        text = head + "[" + rest
    path = tmp / "tiny.toml"
    path.write_text(text + SMALL.format(tolerance=tolerance))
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
    return store, out


def test_ecsw_stage_meets_its_tolerance_and_keeps_fewer_elements_when_looser(built):
    store, out = built
    kept = {}
    for tol, (cfg, keys) in out.items():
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
