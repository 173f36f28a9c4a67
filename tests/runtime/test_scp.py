"""The condensed QP on one OSQP object, and the SCP around it."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.runtime.scp import SCP, TrackingQP
from softrom.runtime.settings import ControlSettings

#: The paper's Diamond: 4 cables limited to 6000 mN each.
LIMITS = [6000.0] * 4


def _figure_targets(t0=0.0):
    t = t0 + 0.05 * np.arange(6)
    return np.c_[-5.5 - 20 * np.sin(2 * np.pi * t / 10), 1.5 + 10 * np.sin(4 * np.pi * t / 10)]


def test_unconstrained_qp_is_the_least_squares_solution():
    # A tiny double integrator with inactive bounds: the QP must return the exact
    # minimiser of the quadratic cost, computed here by dense least squares.
    n, m, T = 2, 1, 4
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    C_p = np.array([[1.0, 0.0], [0.0, 1.0]])
    qp = TrackingQP(n, m, T, C_p, np.zeros(2), q_weight=10.0, r_weight=0.1, u_min=-1e3,
                    u_max=1e3, p_lo=np.full(2, -1e6), p_hi=np.full(2, 1e6), slack_penalty=1e3,
                    eps=1e-9, max_iter=20000)
    x0 = np.array([0.3, -0.2])
    target = np.c_[np.linspace(0, 1, T + 1), np.zeros(T + 1)]
    res = qp.solve(x0, np.repeat(A[None], T, 0), np.repeat(B[None], T, 0), np.zeros((T, n)),
                   target)
    rows, rhs = [], []
    for j in range(1, T + 1):
        Gj = np.zeros((n, T * m))
        for k in range(j):
            Gj[:, k] = (np.linalg.matrix_power(A, j - 1 - k) @ B)[:, 0]
        free = np.linalg.matrix_power(A, j) @ x0
        rows.append(np.sqrt(10.0) * Gj)
        rhs.append(np.sqrt(10.0) * (target[j] - free))
    rows.append(np.sqrt(0.1) * np.eye(T))
    rhs.append(np.zeros(T))
    u_ls = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    assert res.ok
    np.testing.assert_allclose(res.u[:, 0], u_ls, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(res.X[1], A @ x0 + B[:, 0] * u_ls[0], atol=1e-8)


def test_a_frozen_model_keeps_its_condensed_matrices_and_a_writable_one_does_not():
    rng = np.random.default_rng(1)
    n, m, T = 3, 2, 5
    A = np.eye(n) + 0.05 * rng.standard_normal((n, n))
    B = 0.1 * rng.standard_normal((n, m))
    kw = dict(q_weight=10.0, r_weight=1e-3, u_min=-5.0, u_max=5.0, p_lo=np.full(2, -1e3),
              p_hi=np.full(2, 1e3), slack_penalty=1e3, eps=1e-9, max_iter=20000)
    C_p = rng.standard_normal((2, n))
    d = np.zeros((T, n))
    frozen = (np.broadcast_to(A, (T, n, n)), np.broadcast_to(B, (T, n, m)))
    qp = TrackingQP(n, m, T, C_p, np.zeros(2), **kw)
    targets = [rng.standard_normal((T + 1, 2)) for _ in range(3)]
    x0s = [rng.standard_normal(n) for _ in range(3)]
    kept = [qp.solve(x, *frozen, d, tg) for x, tg in zip(x0s, targets, strict=True)]
    assert qp._condensed is not None and qp._condensed[0] is frozen[0]
    for x, tg, res in zip(x0s, targets, kept, strict=True):
        fresh = TrackingQP(n, m, T, C_p, np.zeros(2), **kw).solve(x, *frozen, d, tg)
        np.testing.assert_allclose(res.u, fresh.u, atol=1e-7)
        np.testing.assert_allclose(res.X, fresh.X, atol=1e-9)
    # Writable arrays may change in place between calls: never reused.
    As, Bs = np.repeat(A[None], T, 0), np.repeat(B[None], T, 0)
    qp.solve(x0s[0], As, Bs, d, targets[0])
    assert qp._condensed is None
    As *= 0.5
    changed = qp.solve(x0s[0], As, Bs, d, targets[0])
    fresh = TrackingQP(n, m, T, C_p, np.zeros(2), **kw).solve(x0s[0], As, Bs, d, targets[0])
    np.testing.assert_allclose(changed.u, fresh.u, atol=1e-7)


def test_osqp_is_set_up_once_per_structure(linear_pwa):
    s = ControlSettings().for_robot(LIMITS)
    scp = SCP(linear_pwa, s)
    x0 = np.zeros(42)
    guess = np.zeros((5, 4))
    for k in range(6):
        res = scp.solve(x0, _figure_targets(0.1 * k), guess)
        x0, guess = res.X[2], np.r_[res.U[2:], res.U[-1:], res.U[-1:]]
    assert scp.qp.setups == 1
    assert scp.qp._solver is not None


def test_scp_on_a_linear_pwa_model_equals_one_qp(paper_model, linear_pwa):
    s = ControlSettings().for_robot(LIMITS)
    target = np.tile([-25.0, 4.0], (6, 1))  # x beyond the -23 mm bound: constraint active
    one = SCP(paper_model, s, trust_region=False).solve(np.zeros(42), target,
                                                        np.zeros((5, 4)))
    scp = SCP(linear_pwa, s)
    res = scp.solve(np.zeros(42), target, np.zeros((5, 4)))
    assert res.converged and not res.fallback
    assert res.scp_iterations <= 6
    xy_one = paper_model.output(one.X)[:, 3:5]
    xy = linear_pwa.output(res.X)[:, 3:5]
    np.testing.assert_allclose(xy, xy_one, atol=0.02)
    # The x bound is met to the QP's accuracy although the target lies beyond it.
    assert xy[1:, 0].min() > -23.0 - 0.02
    assert res.predicted_violation < 0.02


def _first_step(model, mode, radius):
    s = ControlSettings(trust_mode=mode).for_robot(LIMITS)
    scp = SCP(model, s)
    A, B, d, _ = model.jacobians(np.zeros((5, 42)), s.dt)
    X_bar = model.rollout(np.zeros(42), np.zeros((5, 4)), s.dt)[0]
    res = scp.qp.solve(np.zeros(42), A, B, d, np.tile([-20.0, 8.0], (6, 1)), X_bar, radius,
                       np.zeros((5, 4)))
    assert res.ok
    ts = scp.trust_states
    return res, (np.abs(res.X - X_bar)[1:, ts] / model.state_scale[ts]).max()


def test_trust_region_constraint_bounds_the_step(linear_pwa):
    _, step = _first_step(linear_pwa, "constraint", 0.01)
    assert step == pytest.approx(0.01, rel=1e-2)  # binding, and respected


def test_trust_region_penalty_shrinks_the_step(linear_pwa):
    free, free_step = _first_step(linear_pwa, "penalty", None)
    steps = [_first_step(linear_pwa, "penalty", r)[1] for r in (0.01, 0.1, 1.0, 100.0)]
    assert steps[0] < steps[1] < steps[2] < steps[3] <= free_step * (1 + 1e-3)
    assert steps[0] < 0.05 * free_step
    # A huge radius leaves the step of the free QP.
    big, _ = _first_step(linear_pwa, "penalty", 1e4)
    np.testing.assert_allclose(big.u, free.u, atol=5.0)


def test_infeasible_outputs_are_softened_and_reported(paper_model):
    # An output box the robot cannot reach in one step from rest: the QP stays feasible,
    # the slack carries the violation and the plan reports it.
    s = ControlSettings(x_bounds=(5.0, 12.0)).for_robot(LIMITS)
    res = SCP(paper_model, s, trust_region=False).solve(np.zeros(42),
                                                        np.tile([8.0, 1.5], (6, 1)),
                                                        np.zeros((5, 4)))
    assert not res.fallback
    x = paper_model.output(res.X)[1:, 3]
    assert res.predicted_violation == pytest.approx(max(5.0 - x.min(), 0.0), abs=1e-6)
    assert res.predicted_violation > 1.0


def test_failed_qp_falls_back_to_the_shifted_plan(linear_pwa):
    s = ControlSettings(qp_max_iter=1).for_robot(LIMITS)
    guess = np.full((5, 4), 1234.0)
    res = SCP(linear_pwa, s).solve(np.zeros(42), _figure_targets(), guess)
    assert res.fallback and res.qp_failures == 1
    np.testing.assert_array_equal(res.U, guess)
    np.testing.assert_allclose(res.X, linear_pwa.rollout(np.zeros(42), guess, s.dt)[0])
