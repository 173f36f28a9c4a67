"""The hyper-reduced step's exact Jacobians against central differences of the step itself:
the frames' derivative, the tangent's derivative, the cables' and the cavity's input terms."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
import softrom.pipeline
from softrom.core.hrom import element_set, reduced_model
from softrom.core.hrom_linear import (
    force_jacobian,
    input_jacobian,
    step_jacobians,
    tangent_derivative,
)
from softrom.core.robot_table import load_robot
from softrom.fem import FEM
from softrom.pipeline.config import load_config

CONFIGS = Path(softrom.pipeline.__file__).parent / "configs"


def _model(robot, r, seed, n_kept=None):
    """A reduced model on a random orthonormal basis that leaves the fixed nodes still (their
    1e12 mN/mm springs would swamp every other term), about the static equilibrium."""
    fem = FEM(robot, solver="direct")
    rng = np.random.default_rng(seed)
    fd = (3 * robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    S = rng.standard_normal((fem.n_dof, r))
    S[fd] = 0.0
    U, _ = np.linalg.qr(S)
    elements, _ = element_set(robot)
    if n_kept is not None:
        kept = rng.choice(len(elements), size=n_kept, replace=False)
        elements = elements.subset(kept, rng.uniform(0.2, 3.0, size=n_kept))
    return reduced_model(robot, U, fem.static_equilibrium(), elements), rng


@pytest.fixture(scope="module")
def tiny():
    return _model(load_config(CONFIGS / "tiny.toml").robot, 10, 0, n_kept=80)


@pytest.fixture(scope="module")
def finger():
    """A coarse pneumatic finger: one cavity and a stiffer material layer, every element."""
    with open(CONFIGS / "pneufinger.toml", "rb") as fh:
        table = tomllib.load(fh)["robot"]
    table["generator_options"]["resolution"] = 5.0
    return _model(load_robot(table), 8, 1)


def _central(fun, x, eps):
    """Central differences of ``fun`` at ``x``, one column per entry of x."""
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((fun(x + d) - fun(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("which", ["tiny", "finger"])
def test_force_jacobian_and_tangent_derivative_are_the_differences(which, request):
    model, rng = request.getfixturevalue(which)
    r = model.n_modes
    q = rng.normal(scale=4.0, size=r)           # rotated elements: the frames' term matters
    J = force_jacobian(model, q)
    fd = _central(lambda x: model.force_tangent(x)[0], q, 1e-4)
    assert _rel(J, fd) < 1e-6
    _, K, _ = model.force_tangent(q)
    # the corotational tangent alone is not the Jacobian: the frames' term is what closes it
    assert _rel(-K, fd) > 1e3 * _rel(J, fd)
    w = rng.normal(scale=30.0, size=r)
    dK = tangent_derivative(model, q, w)
    fdK = _central(lambda x: model.force_tangent(x)[1] @ w, q, 1e-4)
    assert np.abs(fdK).max() > 1e-3
    assert _rel(dK, fdK) < 1e-6


@pytest.mark.parametrize("which", ["tiny", "finger"])
def test_input_jacobian_is_the_difference(which, request):
    model, rng = request.getfixturevalue(which)
    r, m = model.n_modes, model.n_inputs
    q = rng.normal(scale=4.0, size=r)
    u = rng.uniform(50.0, 400.0, size=m) if model.n_cables else rng.uniform(5.0, 20.0, size=m)
    if m > 1:
        u[0] = -10.0                              # a negative input acts as 0
    J = input_jacobian(model, q, u)
    fd = _central(lambda x: model.input_matrix(x) @ np.maximum(u, 0.0), q, 1e-4)
    assert np.abs(fd).max() > 0
    assert _rel(J, fd) < 1e-6


@pytest.mark.parametrize("which", ["tiny", "finger"])
def test_step_jacobians_are_the_differences_of_the_step(which, request):
    model, rng = request.getfixturevalue(which)
    r, m = model.n_modes, model.n_inputs
    q, v = rng.normal(scale=4.0, size=r), rng.normal(scale=50.0, size=r)
    u = rng.uniform(50.0, 400.0, size=m) if model.n_cables else rng.uniform(5.0, 20.0, size=m)
    lin = step_jacobians(model, q, v, u)
    q1, v1 = model.step(q, v, u)
    np.testing.assert_allclose(lin.q_next, q1, rtol=0, atol=1e-12 * np.abs(q1).max())
    np.testing.assert_allclose(lin.v_next, v1, rtol=0, atol=1e-12 * np.abs(v1).max())

    def state(x):
        qn, vn = model.step(x[r:], x[:r], u)
        return np.r_[vn, qn]

    x = np.r_[v, q]
    A = _central(state, x, 1e-4)
    assert _rel(lin.A, A) < 1e-6
    # ∂v'/∂q on its own (the frames' terms live there; the other blocks are larger)
    dvdq = lin.A[:r, r:]
    assert _rel(dvdq, A[:r, r:]) < 1e-6
    B = _central(lambda w: np.r_[model.step(q, v, w)[::-1]], u, 1e-2)
    assert _rel(lin.B, B) < 1e-6


def test_step_jacobian_of_an_input_at_zero_is_the_right_derivative(tiny):
    model, rng = tiny
    r, m = model.n_modes, model.n_inputs
    q, v = rng.normal(scale=2.0, size=r), rng.normal(scale=10.0, size=r)
    u = np.zeros(m)
    lin = step_jacobians(model, q, v, u)
    up = np.r_[model.step(q, v, u + 1e-3 * np.eye(m)[0])[::-1]]
    x0 = np.r_[model.step(q, v, u)[::-1]]
    np.testing.assert_allclose(lin.B[:, 0], (up - x0) / 1e-3, rtol=1e-5,
                               atol=1e-5 * np.abs(lin.B[:, 0]).max())
    down = np.r_[model.step(q, v, u - 1e-3 * np.eye(m)[0])[::-1]]
    np.testing.assert_array_equal(down, x0)       # a slack cable: no force at all
