"""The primal active-set solver of the tracking QP: the QP's exact solution, from any start."""

from __future__ import annotations

import daqp
import numpy as np
import pytest
from softrom.runtime.activeset import solve_penalty_box_qp
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controller import tpwl_controller
from softrom.runtime.plant import ModelPlant
from softrom.runtime.scp import SCP, TrackingQP
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task

LIMITS = [6000.0] * 4


def _random_penalty_qp(rng, n=12, r=6):
    """A random positive definite P, rows E and a box around half the rows' free values."""
    M = rng.standard_normal((n, n))
    P = M @ M.T + 0.5 * np.eye(n)
    g = 3.0 * rng.standard_normal(n)
    E = rng.standard_normal((r, n))
    z = E @ np.linalg.solve(P, -g)
    lo, hi = z - rng.uniform(-1.0, 1.0, r), z + rng.uniform(-1.0, 1.0, r)
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    lo[0], hi[1] = -np.inf, np.inf          # one-sided rows
    w_lo, w_hi = -rng.uniform(0.0, 1.0, n), rng.uniform(0.0, 1.0, n)
    w_lo[2] = w_hi[2] = 0.25                # a variable fixed by its bounds
    return P, g, E, lo, hi, float(rng.uniform(0.5, 20.0)), w_lo, w_hi


def _daqp(P, g, E, lo, hi, rho, w_lo, w_hi):
    """The same QP with its slacks, s_i >= 0, lo - s <= E w <= hi + s, solved by DAQP."""
    n, r = P.shape[0], E.shape[0]
    H = np.zeros((n + r, n + r))
    H[:n, :n] = P
    f = np.r_[g, np.full(r, rho)]
    A = np.block([[E, np.eye(r)], [E, -np.eye(r)]])
    big = 1e30
    bu = np.r_[w_hi, np.full(r, big), np.full(r, big), np.minimum(hi, big)]
    bl = np.r_[w_lo, np.zeros(r), np.maximum(lo, -big), np.full(r, -big)]
    x, _, flag, _ = daqp.solve(H, f, A, bu, bl)
    assert flag == 1
    return x[:n]


def _objective(P, g, E, lo, hi, rho, w_lo, w_hi, w):
    z = E @ w
    return 0.5 * w @ P @ w + g @ w + rho * np.sum(np.maximum(np.maximum(lo - z, z - hi), 0.0))


def test_random_qps_give_daqps_solution_from_any_start():
    rng = np.random.default_rng(11)
    kinks = bounds = 0
    for _ in range(60):
        prob = _random_penalty_qp(rng)
        P, g, E, lo, hi, rho, w_lo, w_hi = prob
        ref = _daqp(*prob)
        for start in (np.zeros(12), rng.standard_normal(12) * 3.0, ref.copy()):
            w = start.copy()
            flag, iterations = solve_penalty_box_qp(P, g, E, lo, hi, rho, w_lo, w_hi, w, 200)
            assert flag == 1 and iterations < 200
            np.testing.assert_allclose(w, ref, atol=1e-7)
            assert np.all(w >= w_lo) and np.all(w <= w_hi)
            assert _objective(*prob, w) <= _objective(*prob, ref) + 1e-9
        z = E @ w
        kinks += int(np.sum(np.isclose(z, lo) | np.isclose(z, hi)))
        bounds += int(np.sum(np.isclose(w, w_lo) | np.isclose(w, w_hi)))
    # The problems exercise the kinks of the penalty and the bounds, not only the interior.
    assert kinks > 30 and bounds > 120


def test_ill_conditioned_qps_of_a_larger_robot_end_on_their_optimum():
    """At the scale of the Trunk's QPs (40 inputs, 15 rows, P's condition 1e5, a penalty
    1e4): after a full step the next one is round-off, which must count as stationary (it
    stays above any fixed threshold there, and the method would take it forever)."""
    n, r = 40, 15
    for seed in range(5):
        rng = np.random.default_rng(seed)
        Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
        P = (Q * (0.05 * np.logspace(0, 5, n))) @ Q.T
        P = 0.5 * (P + P.T)
        g = 3e3 * rng.standard_normal(n)
        E = 20.0 * rng.standard_normal((r, n))
        lo, hi = -50.0 * np.abs(rng.standard_normal(r)), 50.0 * np.abs(rng.standard_normal(r))
        prob = (P, g, E, lo, hi, 1e4, np.zeros(n), np.ones(n))
        w = np.full(n, 0.5)
        flag, iterations = solve_penalty_box_qp(*prob, w, 2000)
        assert flag == 1 and iterations < 400
        ref = _daqp(*prob)
        best = _objective(*prob, ref)
        assert _objective(*prob, w) <= best + 1e-9 * abs(best)


def test_an_unconstrained_problem_is_solved_in_one_step():
    rng = np.random.default_rng(2)
    M = rng.standard_normal((5, 5))
    P, g = M @ M.T + np.eye(5), rng.standard_normal(5)
    E = np.zeros((1, 5))
    w = np.zeros(5)
    flag, iterations = solve_penalty_box_qp(P, g, E, np.array([-1.0]), np.array([1.0]), 1.0,
                                            np.full(5, -np.inf), np.full(5, np.inf), w, 10)
    assert (flag, iterations) == (1, 1)
    np.testing.assert_allclose(w, np.linalg.solve(P, -g), rtol=1e-12)


def test_the_iteration_limit_is_a_failure_flag():
    prob = _random_penalty_qp(np.random.default_rng(5))
    w = np.zeros(12)
    flag, iterations = solve_penalty_box_qp(*prob, w, 1)
    assert (flag, iterations) == (-1, 1)


def test_the_tracking_qp_backend_agrees_with_daqp_and_osqp_with_a_trust_region():
    rng = np.random.default_rng(3)
    n, m, T, k = 6, 2, 5, 2
    A = np.linalg.qr(rng.standard_normal((n, n)))[0] * 0.95
    As = np.repeat(A[None], T, 0)
    Bs = np.repeat(rng.standard_normal((n, m))[None], T, 0)
    d = 0.1 * rng.standard_normal((T, n))
    args = (n, m, T, rng.standard_normal((k, n)), np.zeros(k))
    kw = dict(q_weight=5.0, r_weight=0.3, u_min=-1.0, u_max=np.array([0.7, 1.5]),
              p_lo=np.full(k, -1.5), p_hi=np.full(k, 1.5), slack_penalty=1e3,
              state_scale=np.full(n, 2.0), trust_weight=10.0)
    qps = {s: TrackingQP(*args, **kw, solver=s, **({"eps": 1e-10, "max_iter": 200000}
                                                   if s == "osqp" else {}))
           for s in ("osqp", "daqp", "activeset")}
    active = 0
    for _ in range(20):
        x0 = rng.standard_normal(n)
        target = 3.0 * rng.standard_normal((T + 1, k))
        x_bar = np.repeat(x0[None], T + 1, 0)
        res = {s: qp.solve(x0, As, Bs, d, target, x_bar, 0.5, np.zeros((T, m)))
               for s, qp in qps.items()}
        assert all(r.ok for r in res.values())
        assert res["activeset"].status == "optimal" and res["activeset"].iterations >= 1
        for other in ("osqp", "daqp"):
            np.testing.assert_allclose(res["activeset"].u, res[other].u, atol=1e-6)
            np.testing.assert_allclose(res["activeset"].slack, res[other].slack, atol=1e-6)
            np.testing.assert_allclose(res["activeset"].X, res[other].X, atol=1e-5)
        active += int(np.any(res["activeset"].slack > 1e-6))
    assert active >= 5       # the softened box is active in a quarter of them


def test_the_constraint_mode_trust_region_is_refused_naming_the_key():
    kw = dict(q_weight=1.0, r_weight=1.0, u_min=0.0, u_max=1.0, p_lo=np.full(2, -1.0),
              p_hi=np.full(2, 1.0), slack_penalty=10.0, state_scale=np.ones(3))
    with pytest.raises(ValueError, match="trust_mode = 'penalty'"):
        TrackingQP(3, 2, 4, np.ones((2, 3)), np.zeros(2), solver="activeset",
                   trust_mode="constraint", **kw)


def test_an_unreachable_box_is_softened_as_daqp_softens_it(paper_model):
    plans = {}
    for solver in ("daqp", "activeset"):
        s = ControlSettings(x_bounds=(5.0, 12.0), qp_solver=solver).for_robot(LIMITS)
        scp = SCP(paper_model, s, trust_region=False)
        plans[solver] = scp.solve(np.zeros(42), np.tile([8.0, 1.5], (6, 1)), np.zeros((5, 4)))
    a, b = plans["daqp"], plans["activeset"]
    assert not b.fallback
    np.testing.assert_allclose(b.U / 6000.0, a.U / 6000.0, atol=1e-7)
    assert b.predicted_violation == pytest.approx(a.predicted_violation, abs=1e-6)
    assert b.predicted_violation > 1.0


def test_a_closed_loop_on_a_toy_pwa_plant_is_daqps(linear_pwa):
    out, inputs = {}, {}
    for solver in ("daqp", "activeset"):
        s = ControlSettings(settle_time=0.5, duration=1.0, qp_solver=solver).for_robot(LIMITS)
        ref = make_task("figure8", start=0.5)
        ctrl = tpwl_controller(linear_pwa, s, ref)
        run = run_closed_loop(ModelPlant(linear_pwa, 0.01, s.noise_std, 3), ctrl, s, ref)
        out[solver], inputs[solver] = summarize(run), run.u
    assert out["activeset"]["calls"] == 6 and out["activeset"]["fallbacks"] == 0
    np.testing.assert_allclose(inputs["activeset"] / 6000.0, inputs["daqp"] / 6000.0,
                               atol=1e-7)
    assert out["activeset"]["mse_mm2"] == pytest.approx(out["daqp"]["mse_mm2"], abs=1e-9)
