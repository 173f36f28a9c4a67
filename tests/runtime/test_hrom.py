"""The hyper-reduced model's step against the FEM's: the Galerkin projection with every
element, the FEM itself with a full basis, weights of 0, cables, cavities and layers."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
import softrom.pipeline
from softrom.core.hrom import BLOCK, element_set, reduced_model
from softrom.core.robot_table import load_robot
from softrom.fem import FEM
from softrom.pipeline.config import load_config
from softrom.runtime.hrom import HROMPlant
from softrom.runtime.plant import FEMPlant

CONFIGS = Path(softrom.pipeline.__file__).parent / "configs"


@pytest.fixture(scope="module")
def tiny():
    robot = load_config(CONFIGS / "tiny.toml").robot
    return robot, FEM(robot, solver="direct")


@pytest.fixture(scope="module")
def finger():
    """A coarse pneumatic finger: one cavity and a stiffer material layer."""
    with open(CONFIGS / "pneufinger.toml", "rb") as fh:
        table = tomllib.load(fh)["robot"]
    table["generator_options"]["resolution"] = 5.0
    robot = load_robot(table)
    assert robot.cavities and robot.materials
    return robot, FEM(robot, solver="direct")


def _galerkin_step(fem, U, q_ref, q_r, v_r, u):
    """The FEM's step matrix and right-hand side at q_ref + U q_r, projected on U."""
    robot = fem.robot
    q, v = q_ref + U @ q_r, U @ v_r
    lin = fem.linearize(q)
    h, a, b = fem.dt, robot.rayleigh_mass, robot.rayleigh_stiffness
    A = (1 + h * a) * lin.M + h * (h + b) * lin.K
    rhs = h * (lin.f - a * (lin.M @ v) - (h + b) * (lin.K @ v) + lin.H @ np.maximum(u, 0))
    v1 = v_r + np.linalg.solve(U.T @ (A @ U), U.T @ rhs)
    return q_r + h * v1, v1


@pytest.mark.parametrize("which", ["tiny", "finger"])
def test_all_elements_step_is_the_galerkin_projected_fem_step(which, request):
    robot, fem = request.getfixturevalue(which)
    rng = np.random.default_rng(0)
    r = 10
    U, _ = np.linalg.qr(rng.standard_normal((fem.n_dof, r)))
    q_ref = fem.static_equilibrium()
    elements, _ = element_set(robot)
    model = reduced_model(robot, U, q_ref, elements)
    q_r, v_r = rng.normal(scale=3.0, size=r), rng.normal(scale=20.0, size=r)
    u = 0.5 * robot.input_upper * np.array([1.0, 0.0, 0.7, 0.3])[:fem.n_inputs]
    got = model.step(q_r, v_r, u)
    want = _galerkin_step(fem, U, q_ref, q_r, v_r, u)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-10 * np.abs(w).max())
    # the reduced input matrix is Uᵀ H(q) (cables, or the cavity's volume gradient)
    _, _, H = model.force_tangent(q_r)
    np.testing.assert_allclose(H, U.T @ fem.input_matrix(q_ref + U @ q_r), rtol=1e-12,
                               atol=1e-12 * np.abs(H).max())


def test_full_basis_reduced_step_is_the_fem_step(tiny):
    robot, fem = tiny
    rng = np.random.default_rng(1)
    # r = 3N: a signed permutation (a dense rotation would mix the 1e12 mN/mm springs of
    # the fixed nodes into every reduced coordinate, and their round-off with it)
    U = np.eye(fem.n_dof)[:, rng.permutation(fem.n_dof)] * rng.choice([-1.0, 1.0], fem.n_dof)
    elements, _ = element_set(robot)
    model = reduced_model(robot, U, fem.X0.copy(), elements)
    q = fem.X0 + rng.normal(scale=0.5, size=fem.n_dof)
    v = rng.normal(scale=10.0, size=fem.n_dof)
    u = np.array([300.0, 0.0, 100.0, -50.0])
    q1, v1 = fem.step(q, v, u)
    qr1, vr1 = model.step(U.T @ (q - fem.X0), U.T @ v, u)
    np.testing.assert_allclose(fem.X0 + U @ qr1, q1, rtol=0, atol=1e-10)
    np.testing.assert_allclose(U @ vr1, v1, rtol=0, atol=1e-10 * np.abs(v1).max())


def test_full_basis_plant_follows_the_fem_plant(tiny):
    robot, fem = tiny
    U = np.eye(fem.n_dof)
    q_ref = fem.static_equilibrium()
    elements, _ = element_set(robot)
    model = reduced_model(robot, U, q_ref, elements)
    fp = FEMPlant(fem, robot.measured_nodes, robot.end_effector, 0.0, 0)
    rp = HROMPlant(model, U.T @ (fem.X0 - q_ref), 0.0, 0)
    rng = np.random.default_rng(2)
    for _ in range(20):
        u = rng.uniform(0, 500, size=4)
        fp.step(u)
        rp.step(u)
    np.testing.assert_allclose(rp.end_effector(), fp.end_effector(), atol=1e-8)
    np.testing.assert_allclose(rp.measure(), fp.measure(), atol=1e-8)
    assert rp.measure().shape == (6 * len(robot.measured_nodes),)


def test_an_element_of_weight_zero_changes_nothing(tiny):
    robot, fem = tiny
    rng = np.random.default_rng(3)
    # no motion of the fixed nodes (as a POD basis): the springs drop out exactly
    fd = (3 * robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    S = rng.standard_normal((fem.n_dof, 8))
    S[fd] = 0.0
    U, _ = np.linalg.qr(S)
    q_ref = fem.X0.copy()
    elements, _ = element_set(robot)
    kept = np.array([3, 40, 41, 100, 333])
    w = np.array([2.0, 0.5, 1.5, 3.0, 0.7])
    with_zero = reduced_model(robot, U, q_ref, elements.subset(np.r_[kept, 7], np.r_[w, 0.0]))
    without = reduced_model(robot, U, q_ref, elements.subset(kept, w))
    q, v = rng.normal(size=8), rng.normal(size=8)
    u = np.array([200.0, 100.0, 0.0, 0.0])
    for a, b in zip(with_zero.step(q, v, u), without.step(q, v, u), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    # a weight scales its element's force exactly: twice the weight, twice the force
    one = reduced_model(robot, U, q_ref, elements.subset([40], [1.0]))
    two = reduced_model(robot, U, q_ref, elements.subset([40], [2.0]))
    f1, K1, _ = one.force_tangent(q)
    f2, K2, _ = two.force_tangent(q)
    assert not one.spring.any()
    np.testing.assert_allclose(f2 - two.force0, 2 * (f1 - one.force0), rtol=1e-12)
    np.testing.assert_allclose(K2, 2 * K1, rtol=1e-12)


def test_plant_rejects_a_start_of_the_wrong_size(tiny):
    robot, fem = tiny
    U = np.linalg.qr(np.random.default_rng(4).standard_normal((fem.n_dof, 5)))[0]
    elements, _ = element_set(robot)
    model = reduced_model(robot, U, fem.X0.copy(), elements.subset([0, 1]))
    with pytest.raises(ValueError, match=r"q0 must have shape \(5,\)"):
        HROMPlant(model, np.zeros(4), 0.0, 0)


def _element_by_element(model, q):
    """The elastic parts of f_r and K_r summed element by element from the FEM kernel's
    12-vectors and 12 × 12 blocks (:meth:`ElementSet.corner_forces`)."""
    el = model.elements
    Ue = model.node_basis[el.nodes].reshape(len(el), 12, model.n_modes)
    xv = (model.node_ref[el.nodes].ravel() + Ue.reshape(-1, model.n_modes) @ q).reshape(-1, 3)
    fe, Ke = el.corner_forces(xv)
    return np.einsum("ekr,ek->r", Ue, fe), np.einsum("ekr,ekl,els->rs", Ue, Ke, Ue)


@pytest.mark.parametrize("which", ["tiny", "finger"])
def test_reduced_force_and_tangent_are_the_element_sums(which, request):
    robot, fem = request.getfixturevalue(which)
    rng = np.random.default_rng(5)
    r = 12
    # no motion of the fixed nodes, so that their springs do not swamp the elastic terms
    fd = (3 * robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    S = rng.standard_normal((fem.n_dof, r))
    S[fd] = 0.0
    U, _ = np.linalg.qr(S)
    q_ref = fem.static_equilibrium()
    elements, _ = element_set(robot)
    kept = rng.choice(len(elements), size=60, replace=False)
    for els in (elements, elements.subset(kept, rng.uniform(0.1, 3.0, size=len(kept)))):
        model = reduced_model(robot, U, q_ref, els)
        for scale in (0.0, 3.0, 30.0):      # at rest, moderate and large rotations
            q = rng.normal(scale=scale, size=r)
            f, K, _ = model.force_tangent(q)
            f_el, K_el = f - model.force0 + model.spring @ q, K - model.spring
            f_ref, K_ref = _element_by_element(model, q)
            assert np.abs(f_ref).max() > 1e-2 and np.abs(K_ref).max() > 1.0
            assert np.abs(f_el - f_ref).max() <= 1e-10 * np.abs(f_ref).max()
            assert np.abs(K_el - K_ref).max() <= 1e-10 * np.abs(K_ref).max()
            np.testing.assert_allclose(K, K.T, rtol=0, atol=1e-12 * np.abs(K).max())


@pytest.mark.parametrize("n_kept", [0, 1, BLOCK - 1, BLOCK, BLOCK + 1, 3 * BLOCK + 5])
def test_force_and_tangent_do_not_depend_on_the_blocks(tiny, n_kept):
    """Any number of elements, a partial last block or none: the element sums, and the
    step of the same elements in another order (other blocks, other padding) is the same."""
    robot, fem = tiny
    rng = np.random.default_rng(8)
    r = 7
    fd = (3 * robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    S = rng.standard_normal((fem.n_dof, r))
    S[fd] = 0.0
    U, _ = np.linalg.qr(S)
    q_ref = fem.X0.copy()
    elements, _ = element_set(robot)
    kept = rng.choice(len(elements), size=n_kept, replace=False)
    w = rng.uniform(0.5, 2.0, size=n_kept)
    model = reduced_model(robot, U, q_ref, elements.subset(kept, w))
    flip = reduced_model(robot, U, q_ref, elements.subset(kept[::-1], w[::-1]))
    q, v = rng.normal(scale=5.0, size=r), rng.normal(scale=20.0, size=r)
    u = np.array([200.0, 0.0, 100.0, 50.0])
    f, K, _ = model.force_tangent(q)
    f_ref, K_ref = _element_by_element(model, q)
    scale_f, scale_K = max(np.abs(f_ref).max(), 1.0), max(np.abs(K_ref).max(), 1.0)
    assert np.abs(f - model.force0 + model.spring @ q - f_ref).max() <= 1e-10 * scale_f
    assert np.abs(K - model.spring - K_ref).max() <= 1e-10 * scale_K
    if n_kept == 0:
        np.testing.assert_array_equal(K, model.spring)
        np.testing.assert_array_equal(f, model.force0 - model.spring @ q)
    for a, b in zip(model.step(q, v, u), flip.step(q, v, u), strict=True):
        assert np.abs(a - b).max() <= 1e-12 * np.abs(a).max()


MESH = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "meshes" / "diamond.vtu"


@pytest.fixture(scope="module")
def diamond():
    """The paper's Diamond (4,147 tets, four cables), from ../shared/data."""
    if not MESH.is_file():
        pytest.skip(f"reference mesh absent: {MESH} not found")
    robot = load_config(CONFIGS / "diamond-paper.toml", mesh=str(MESH)).robot
    return robot, FEM(robot)


def _reference_step(model, fem, U, q_ref, q, v, u):
    """The reduced step from the FEM kernel's element blocks, the FEM's input matrix and a
    general dense solve."""
    h, a, b = model.dt, model.alpha, model.beta
    f_el, K_el = _element_by_element(model, q)
    f = model.force0 - model.spring @ q + f_el
    K = model.spring + K_el
    H = U.T @ fem.input_matrix(q_ref + U @ q)
    A = (1 + h * a) * model.mass + h * (h + b) * K
    rhs = h * (f - a * model.mass @ v - (h + b) * K @ v + H @ np.maximum(u, 0.0))
    v1 = v + np.linalg.solve(A, rhs)
    return q + h * v1, v1


@pytest.mark.parametrize("which", ["diamond", "finger"])
def test_compiled_step_is_the_step_of_the_element_blocks(which, request):
    """The one compiled step (forces, tangent P Pᵀ, input matrix, Cholesky solve) against
    the same step assembled from the FEM kernel's 12 × 12 blocks, on a model of the size
    the ecsw stage keeps (r = 23, ~180 weighted elements)."""
    robot, fem = request.getfixturevalue(which)
    rng = np.random.default_rng(6)
    r = 23
    fd = (3 * robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    S = rng.standard_normal((fem.n_dof, r))
    S[fd] = 0.0
    U, _ = np.linalg.qr(S)
    q_ref = fem.static_equilibrium() if which == "finger" else fem.X0.copy()
    elements, _ = element_set(robot)
    kept = rng.choice(len(elements), size=min(179, len(elements) // 2), replace=False)
    model = reduced_model(robot, U, q_ref, elements.subset(kept, rng.uniform(0.5, 20.0,
                                                                             len(kept))))
    m = model.n_inputs
    for scale in (0.0, 2.0, 20.0):
        q, v = rng.normal(scale=scale, size=r), rng.normal(scale=50.0, size=r)
        u = rng.uniform(-0.2, 1.0, size=m) * robot.input_upper[:m]
        got = model.step(q, v, u)
        want = _reference_step(model, fem, U, q_ref, q, v, u)
        for g, w in zip(got, want, strict=True):
            assert np.abs(g - w).max() <= 1e-10 * np.abs(w).max()
        # the step leaves nothing behind: the same call, the same result
        again = model.step(q, v, u)
        for g, w in zip(got, again, strict=True):
            np.testing.assert_array_equal(g, w)


def test_step_at_a_non_finite_state_is_an_error(tiny):
    robot, fem = tiny
    U = np.linalg.qr(np.random.default_rng(7).standard_normal((fem.n_dof, 5)))[0]
    elements, _ = element_set(robot)
    model = reduced_model(robot, U, fem.X0.copy(), elements)
    q = np.zeros(5)
    q[2] = np.nan
    with pytest.raises(FloatingPointError, match="not positive definite"):
        model.step(q, np.zeros(5), np.zeros(4))
