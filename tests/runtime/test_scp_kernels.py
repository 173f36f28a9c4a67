"""The SCP's compiled kernels: the same numbers, bit for bit, as the numpy they replace."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.runtime import scp as scp_module
from softrom.runtime.model import DiscreteModel, ReducedModel
from softrom.runtime.scp import SCP, TrackingQP
from softrom.runtime.settings import ControlSettings

LIMITS = [6000.0] * 4


@pytest.fixture(scope="module")
def pwa(linear_pwa):
    """The PWA fixture with a different affine model at every point (so rollouts switch
    between genuinely different regions)."""
    rng = np.random.default_rng(11)
    rates = {}
    for dt, dm in linear_pwa.rates.items():
        N, n, _ = dm.A.shape
        A = dm.A * (1.0 + 0.02 * rng.standard_normal((N, 1, 1)))
        B = dm.B * (1.0 + 0.05 * rng.standard_normal((N, 1, 1)))
        d = dm.d + 1e-3 * rng.standard_normal((N, n))
        rates[dt] = DiscreteModel(dt, A, B, d)
    m = linear_pwa
    return ReducedModel(m.points, m.point_inputs, rates, m.gains, m.gain_dt, m.C_z, m.z_ref,
                        m.C_y, m.y_ref, m.metric_weights)


def test_the_compiled_rollout_is_the_models_rollout_bit_for_bit(pwa):
    dt = 0.05
    rollout = scp_module._Rollout(pwa, dt)
    rng = np.random.default_rng(2)
    switched = 0
    for _ in range(40):
        x0 = pwa.points[rng.integers(len(pwa.points))] + rng.standard_normal(42) * 0.1
        u = rng.uniform(0.0, 6000.0, (7, 4))
        X, regions = rollout(x0, u)
        X_ref, regions_ref = pwa.rollout(x0, u, dt)
        np.testing.assert_array_equal(regions, regions_ref)
        np.testing.assert_array_equal(X, X_ref)
        switched += len(np.unique(regions)) > 1
    assert switched > 10
    # Non-contiguous, integer inputs are taken as the model takes them.
    u = np.arange(40).reshape(10, 4)[::2] * 100
    np.testing.assert_array_equal(rollout(np.zeros(42), u)[0],
                                  pwa.rollout(np.zeros(42), u, dt)[0])


def test_the_compiled_nearest_point_is_the_models_and_the_ekf_predicts_with_it(pwa):
    from softrom.runtime.estimator import EKF

    nearest = scp_module._Rollout(pwa, 0.01).nearest
    rng = np.random.default_rng(4)
    X = pwa.points[rng.integers(len(pwa.points), size=200)] + rng.standard_normal((200, 42))
    found = [nearest(x) for x in X]
    assert found == [pwa.nearest(x) for x in X]
    assert len(set(found)) > 5
    # The EKF's time update: the nearest point's model, as the numpy expression gives it.
    ekf = EKF(pwa, 0.01, 0.1)
    dm = pwa.rate(0.01)
    for x in X[:20]:
        u = rng.uniform(0.0, 6000.0, 4)
        i = pwa.nearest(x)
        x_next, F = ekf.system.predict(x, u)
        np.testing.assert_array_equal(x_next, dm.A[i] @ x + dm.B[i] @ u + dm.d[i])
        assert F is dm.A[i] or np.array_equal(F, dm.A[i])


def test_the_compiled_rollout_of_a_one_point_model_stays_at_the_point(paper_model):
    rollout = scp_module._Rollout(paper_model, 0.05)
    u = np.full((5, 4), 300.0)
    X, regions = rollout(np.zeros(42), u)
    np.testing.assert_array_equal(regions, 0)
    np.testing.assert_array_equal(X, paper_model.rollout(np.zeros(42), u, 0.05)[0])


def test_condensing_is_the_numpy_recurrence_bit_for_bit():
    rng = np.random.default_rng(5)
    for n, m, k, T in ((42, 4, 2, 5), (7, 2, 3, 9), (1, 1, 1, 1)):
        A = rng.standard_normal((T, n, n)) / np.sqrt(n)
        Bs = rng.standard_normal((T, n, m))
        d = rng.standard_normal((T, n))
        C = rng.standard_normal((k, n))
        x0 = rng.standard_normal(n)
        f, G = np.empty((T + 1, n)), np.full((T + 1, n, T * m), np.nan)
        scp_module._condense(x0, A, Bs, d, f, G, True)
        f_ref, G_ref = np.empty_like(f), np.zeros_like(G)
        f_ref[0] = x0
        for j in range(T):
            f_ref[j + 1] = A[j] @ f_ref[j] + d[j]
            G_ref[j + 1] = A[j] @ G_ref[j]
            G_ref[j + 1][:, j * m:(j + 1) * m] = Bs[j]
        np.testing.assert_array_equal(f, f_ref)
        np.testing.assert_array_equal(G, G_ref)
        np.testing.assert_array_equal(scp_module._output_rows(C, G),
                                      np.einsum("pi,jiu->jpu", C, G_ref[1:]))
        # Without the gain only the free response is new: G is left as it was.
        G_before = G.copy()
        scp_module._condense(x0 * 2.0, A, Bs, d, f, G, False)
        np.testing.assert_array_equal(G, G_before)
        assert not np.array_equal(f, f_ref)


def test_the_pairwise_sum_is_numpys_sum_bit_for_bit():
    rng = np.random.default_rng(9)
    for n in [*range(300), 1000, 4099, 70001]:
        a = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n)
        assert scp_module._pairwise_sum(a) == np.sum(a), n


def test_the_step_sizes_and_the_cost_are_the_numpy_expressions_bit_for_bit(pwa):
    rng = np.random.default_rng(4)
    s = ControlSettings(y_bounds=(-1.0, 1.0)).for_robot(LIMITS)
    scp = SCP(pwa, s)
    scale = pwa.state_scale
    outside = 0
    for T in (1, 5, 13):
        X_new, X_qp, X_bar = (rng.standard_normal((T + 1, 42)) * 3.0 for _ in range(3))
        U, target = rng.uniform(0, 6000, (T, 4)), rng.standard_normal((T + 1, 2)) * 5.0
        err, pred, change = scp_module._step_sizes(X_new, X_qp, X_bar, scale)
        assert err == np.max(np.abs(X_new - X_qp) / scale)
        assert pred == np.max(np.abs(X_qp - X_bar) / scale)
        assert change == np.mean(np.abs(X_new - X_bar) / scale)
        p = X_new[1:] @ scp.C_p.T + scp.p_ref
        excess = np.maximum(np.maximum(scp.lo - p, p - scp.hi), 0.0)
        outside += int(np.any(excess > 0))
        assert scp.cost(X_new, U, target) == float(
            s.q_weight * np.sum((p - target[1:]) ** 2) + s.r_weight * np.sum(U ** 2)
            + s.slack_penalty * np.sum(excess))
    assert outside == 3    # the exact penalty is part of every cost compared
    X_new[2, 7] = np.nan
    err, pred, change = scp_module._step_sizes(X_new, X_qp, X_bar, scale)
    assert np.isnan(err) and not np.isnan(pred) and np.isnan(change)


@pytest.mark.parametrize("solver", ["daqp", "osqp", "activeset"])
def test_models_recognised_by_identity_give_the_plans_of_models_compared_by_value(pwa, solver):
    # The SCP hands TrackingQP the very (read-only) arrays again when the regions repeat;
    # the plans must be those of comparing fresh copies by value, bit for bit.
    s = ControlSettings(qp_solver=solver).for_robot(LIMITS)
    by_identity, by_value = SCP(pwa, s), SCP(pwa, s)

    def copies(regions):
        dm = pwa.rate(s.dt)
        return dm.A[regions], dm.B[regions], dm.d[regions]

    by_value._models = copies
    t = 0.05 * np.arange(6)
    x0, guess = np.zeros(42), np.zeros((5, 4))
    iterations = 0
    for k in range(8):
        target = np.c_[-10 * np.sin(t + 0.1 * k), 5 * np.cos(2 * t + 0.1 * k)]
        a = by_identity.solve(x0, target, guess)
        b = by_value.solve(x0, target, guess)
        np.testing.assert_array_equal(a.U, b.U)
        np.testing.assert_array_equal(a.X, b.X)
        assert (a.scp_iterations, a.rejected) == (b.scp_iterations, b.rejected)
        iterations += a.scp_iterations
        x0, guess = a.X[2], np.r_[a.U[2:], a.U[-1:], a.U[-1:]]
    assert iterations > 8    # several QPs per call: the same regions were met again


def test_a_read_only_model_is_kept_by_identity_and_a_writable_one_as_a_copy():
    rng = np.random.default_rng(1)
    n, m, T = 3, 2, 4
    args = (n, m, T, rng.standard_normal((2, n)), np.zeros(2))
    kw = dict(q_weight=1.0, r_weight=1e-3, u_min=-5.0, u_max=5.0, p_lo=np.full(2, -1e3),
              p_hi=np.full(2, 1e3), slack_penalty=1e3, state_scale=np.ones(n))
    A = np.repeat((np.eye(n) + 0.05 * rng.standard_normal((n, n)))[None], T, 0)
    B = 0.1 * rng.standard_normal((T, n, m))
    target = rng.standard_normal((T + 1, 2))
    writable = TrackingQP(*args, **kw)
    writable.solve(np.ones(n), A, B, np.zeros((T, n)), target)
    assert writable._model[0] is not A and np.array_equal(writable._model[0], A)
    A.setflags(write=False)
    B.setflags(write=False)
    read_only = TrackingQP(*args, **kw)
    first = read_only.solve(np.ones(n), A, B, np.zeros((T, n)), target)
    assert read_only._model[0] is A and read_only._model[1] is B
    again = read_only.solve(np.ones(n), A, B, np.zeros((T, n)), target)
    np.testing.assert_allclose(again.X, first.X, rtol=0, atol=1e-9)


def test_no_solve_compiles_a_kernel(pwa, paper_model):
    # Every argument type the kernels meet is compiled (or loaded) when the objects are
    # made, never inside a controller call: a compilation there would take the call past
    # scp_time_limit and change its plan.
    s = ControlSettings().for_robot(LIMITS)
    scps = [SCP(pwa, s), SCP(paper_model, s, trust_region=False)]
    n, T = 42, s.horizon
    dm = paper_model.rate(s.dt)
    frozen = TrackingQP(n, 4, T, paper_model.C_z[3:5], paper_model.z_ref[3:5], q_weight=1.0,
                        r_weight=1e-3, u_min=0.0, u_max=6000.0, p_lo=np.full(2, -30.0),
                        p_hi=np.full(2, 30.0), slack_penalty=1e3)
    kernels = (scp_module._condense, scp_module._output_rows, scp_module._pwa_rollout,
               scp_module._cost, scp_module._step_sizes)
    compiled = [len(kernel.signatures) for kernel in kernels]
    target = np.tile([-10.0, 3.0], (T + 1, 1))
    x0 = np.zeros(n)
    x0.setflags(write=False)
    for scp in scps:
        scp.solve(x0, target, np.zeros((T, 4)))
    frozen.solve(x0, *(np.broadcast_to(a[0], (T,) + a.shape[1:]) for a in (dm.A, dm.B, dm.d)),
                 target)
    assert [len(kernel.signatures) for kernel in kernels] == compiled


def test_the_feedback_input_is_the_numpy_expression_bit_for_bit(pwa):
    """The compiled input of a plan's step, its gain the model's scheduled one."""
    from softrom.runtime.controller import tpwl_controller
    from softrom.runtime.settings import ControlSettings
    from softrom.runtime.tasks import make_task

    s = ControlSettings().for_robot([6000.0] * 4)
    ctrl = tpwl_controller(pwa, s, make_task("figure8"))
    assert ctrl._feedback is not None
    rng = np.random.default_rng(8)
    T, n = s.horizon, pwa.n_state
    seen, clipped = set(), 0
    for trial in range(200):
        X = pwa.points[rng.integers(len(pwa.points), size=T + 1)] + rng.standard_normal((T + 1, n))
        U = rng.uniform(-2000.0, 8000.0, size=(T, 4))
        x_hat = X[0] + rng.standard_normal(n)
        j = int(rng.integers(T))
        a = (0.0, 1.0, float(rng.uniform()))[trial % 3]
        x_star = (1 - a) * X[j] + a * X[j + 1]
        u_star = (1 - a) * U[j] + a * U[min(j + 1, T - 1)]
        want = np.clip(u_star + pwa.gain(x_star) @ (x_hat - x_star), s.u_min, s.u_upper)
        got = ctrl._feedback(X, U, j, a, x_hat, ctrl._gains, ctrl._lo, ctrl._hi)
        assert np.array_equal(got, want), (trial, got, want)
        seen.add(pwa.nearest(x_star))
        clipped += int(np.any((want == 0.0) | (want == 6000.0)))
    assert len(seen) > 5 and clipped > 20      # several points' gains, and the limits hit
