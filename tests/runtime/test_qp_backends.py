"""The tracking QP's backends, OSQP, DAQP and the active set: the same QP, the same solution."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controller import tpwl_controller
from softrom.runtime.plant import ModelPlant
from softrom.runtime.scp import SCP, TrackingQP
from softrom.runtime.settings import ControlSettings, SettingsError
from softrom.runtime.tasks import make_task

LIMITS = [6000.0] * 4  # the paper's Diamond: 4 cables limited to 6000 mN each
#: OSQP tightened far below its default so its solution is the QP's to ~1e-9.
TIGHT = dict(eps=1e-10, max_iter=200000)


def _random_problem(rng, n=6, m=2, k=2, T=5):
    """A stable random system, a tracked output and a box half the free response's range."""
    A = np.linalg.qr(rng.standard_normal((n, n)))[0] * 0.95
    B = rng.standard_normal((n, m))
    C_p = rng.standard_normal((k, n))
    kw = dict(q_weight=rng.uniform(1, 10), r_weight=rng.uniform(0.1, 1.0), u_min=-1.0,
              u_max=rng.uniform(0.5, 2.0, m), p_lo=np.full(k, -1.5), p_hi=np.full(k, 1.5),
              slack_penalty=1e3)
    qp_args = (n, m, T, C_p, rng.standard_normal(k) * 0.1)
    As, Bs = np.repeat(A[None], T, 0), np.repeat(B[None], T, 0)
    d = 0.1 * rng.standard_normal((T, n))
    return qp_args, kw, As, Bs, d


def _scaled(qp, u):
    """Inputs in the QP's own O(1) variables (u / u_scale)."""
    return u / qp.u_scale


def test_both_backends_solve_random_qps_to_the_same_inputs():
    rng = np.random.default_rng(7)
    active = 0
    for _ in range(30):
        qp_args, kw, As, Bs, d = _random_problem(rng)
        n, T, k = qp_args[0], qp_args[2], qp_args[3].shape[0]
        osqp_qp = TrackingQP(*qp_args, **kw, solver="osqp", **TIGHT)
        daqp_qp = TrackingQP(*qp_args, **kw, solver="daqp")
        # One object for a sequence of problems: the DAQP one warm-starts each from the
        # previous working set and must still find each problem's own solution.
        for _ in range(3):
            x0 = rng.standard_normal(n)
            target = 3.0 * rng.standard_normal((T + 1, k))
            a = osqp_qp.solve(x0, As, Bs, d, target)
            b = daqp_qp.solve(x0, As, Bs, d, target)
            assert a.ok and b.ok, (a.status, b.status)
            assert b.status == "optimal"
            np.testing.assert_allclose(_scaled(daqp_qp, b.u), _scaled(osqp_qp, a.u), atol=1e-6)
            np.testing.assert_allclose(b.slack, a.slack, atol=1e-6)
            np.testing.assert_allclose(b.X, a.X, atol=1e-5)
            u_top = np.broadcast_to(kw["u_max"], b.u.shape)
            active += int(np.any(np.isclose(b.u, u_top)) or np.any(np.isclose(b.u, -1.0)))
            active += int(np.any(b.slack > 1e-6))
    # The problems exercise the input box and the softened output box, not only the interior.
    assert active > 20


def test_both_backends_agree_with_a_trust_region_and_a_per_knot_output():
    rng = np.random.default_rng(3)
    qp_args, kw, As, Bs, d = _random_problem(rng)
    n, m, T, C_p, p_ref = qp_args
    x0 = rng.standard_normal(n)
    target = 3.0 * rng.standard_normal((T + 1, 2))
    # The trust region's centre is a rollout of admissible inputs, as in the SCP.
    x_bar = np.empty((T + 1, n))
    x_bar[0] = x0
    for j, u in enumerate(rng.uniform(-0.5, 0.5, (T, m))):
        x_bar[j + 1] = As[j] @ x_bar[j] + Bs[j] @ u + d[j]
    C = np.repeat(C_p[None], T, 0) + 0.1 * rng.standard_normal((T, 2, n))
    c = 0.1 * rng.standard_normal((T, 2))
    for mode in ("penalty", "constraint"):
        extra = dict(state_scale=np.full(n, 2.0), trust_mode=mode, trust_weight=10.0)
        res = [TrackingQP(*qp_args, **kw, **extra, solver=solver, **opts).solve(
            x0, As, Bs, d, target, x_bar, 0.3, output=(C, c))
            for solver, opts in (("osqp", TIGHT), ("daqp", {}))]
        assert res[0].ok and res[1].ok
        np.testing.assert_allclose(res[1].u, res[0].u, atol=1e-6 * 2.0)
        np.testing.assert_allclose(res[1].slack, res[0].slack, atol=1e-6)


def test_an_unreachable_box_is_softened_by_the_slack_identically(paper_model):
    # The x range [5, 12] mm cannot be reached in one OCP step from rest: both backends carry
    # the same violation in the same slacks (the exact l1 penalty, not a smoothed one).
    plans = {}
    for solver, extra in (("osqp", dict(qp_eps=1e-10, qp_max_iter=200000)), ("daqp", {})):
        s = ControlSettings(x_bounds=(5.0, 12.0), qp_solver=solver, **extra).for_robot(LIMITS)
        scp = SCP(paper_model, s, trust_region=False)
        assert scp.qp.solver == solver
        plans[solver] = scp.solve(np.zeros(42), np.tile([8.0, 1.5], (6, 1)), np.zeros((5, 4)))
    a, b = plans["osqp"], plans["daqp"]
    assert not a.fallback and not b.fallback
    np.testing.assert_allclose(b.U / 6000.0, a.U / 6000.0, atol=1e-6)
    x = paper_model.output(b.X)[1:, 3]
    assert b.predicted_violation == pytest.approx(max(5.0 - x.min(), 0.0), abs=1e-9)
    assert b.predicted_violation == pytest.approx(a.predicted_violation, abs=1e-6)
    assert b.predicted_violation > 1.0


def test_daqp_is_set_up_once_and_warm_starts_from_the_last_working_set(paper_model):
    s = ControlSettings(qp_solver="daqp").for_robot(LIMITS)
    qp = SCP(paper_model, s, trust_region=False).qp
    dm = paper_model.rate(s.dt)
    frozen = [np.broadcast_to(a[0], (s.horizon,) + a[0].shape) for a in (dm.A, dm.B, dm.d)]
    target = np.tile([-25.0, 4.0], (6, 1))  # beyond the x bound: output rows active
    first = qp.solve(np.zeros(42), *frozen, target)
    again = qp.solve(np.zeros(42), *frozen, target)
    assert first.ok and again.ok and qp.setups == 1
    # The same problem again: its working set is already the optimal one.
    assert first.iterations > 5 and again.iterations <= 1
    np.testing.assert_allclose(again.u, first.u, atol=1e-9)


def test_a_failed_daqp_solve_falls_back_to_the_shifted_plan(linear_pwa):
    s = ControlSettings(qp_solver="daqp", qp_max_iter=1).for_robot(LIMITS)
    guess = np.full((5, 4), 1234.0)
    target = np.tile([-25.0, 4.0], (6, 1))
    res = SCP(linear_pwa, s).solve(np.zeros(42), target, guess)
    assert res.fallback and res.qp_failures == 1
    np.testing.assert_array_equal(res.U, guess)


def test_a_closed_loop_on_a_toy_pwa_plant_is_the_same_with_either_backend(linear_pwa):
    # TPWL + SCP (EKF, scheduled gains, trust region) on a PWA plant, 0.5 s of tracking.
    out, inputs = {}, {}
    for solver, extra in (("osqp", dict(qp_eps=1e-10, qp_max_iter=200000)), ("daqp", {})):
        s = ControlSettings(settle_time=0.5, duration=1.0, qp_solver=solver,
                            **extra).for_robot(LIMITS)
        ref = make_task("figure8", start=0.5)
        ctrl = tpwl_controller(linear_pwa, s, ref)
        run = run_closed_loop(ModelPlant(linear_pwa, 0.01, s.noise_std, 3), ctrl, s, ref)
        out[solver], inputs[solver] = summarize(run), run.u
        assert ctrl.scp.qp.setups == 1
    assert out["daqp"]["calls"] == out["osqp"]["calls"] == 6
    assert out["daqp"]["fallbacks"] == out["osqp"]["fallbacks"] == 0
    np.testing.assert_allclose(inputs["daqp"] / 6000.0, inputs["osqp"] / 6000.0, atol=1e-6)
    assert out["daqp"]["mse_mm2"] == pytest.approx(out["osqp"]["mse_mm2"], abs=1e-6)


def test_an_unknown_solver_is_a_settings_error_naming_the_key_and_the_choices():
    with pytest.raises(SettingsError) as info:
        ControlSettings(qp_solver="nope")
    assert info.value.key == "control.qp_solver"
    assert "'osqp', 'daqp', 'activeset'" in str(info.value) and "'nope'" in str(info.value)
    with pytest.raises(SettingsError, match="trust_mode = 'constraint'") as info:
        ControlSettings(qp_solver="activeset", trust_mode="constraint")
    assert info.value.key == "control.qp_solver"


def test_an_unknown_solver_in_a_config_is_a_config_error(tmp_path):
    from softrom.pipeline.config import ConfigError, load_config

    path = tmp_path / "diamond.toml"
    path.write_text('[control]\nqp_solver = "nope"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == "control.qp_solver"
    assert "osqp" in str(info.value) and "daqp" in str(info.value)
    path.write_text('[control]\nqp_solver = "daqp"\n')
    assert load_config(path)["control"]["qp_solver"] == "daqp"


def test_auto_is_the_default_and_picks_the_active_set_for_the_trust_region_qps_only(
        paper_model, linear_pwa):
    from softrom.runtime.controller import rompc_controller

    s = ControlSettings().for_robot(LIMITS)
    assert s.qp_solver == "auto"
    assert SCP(linear_pwa, s).qp.solver == "activeset"                 # TPWL + SCP
    # The trust region as rows, which the active set does not take: DAQP.
    rows = ControlSettings(trust_mode="constraint").for_robot(LIMITS)
    assert SCP(linear_pwa, rows).qp.solver == "daqp"
    assert SCP(paper_model, s, trust_region=False).qp.solver == "osqp"  # ROMPC
    rompc = rompc_controller(paper_model, s, make_task("figure8"),
                             np.zeros((42, paper_model.C_y.shape[0])))
    assert rompc.scp.qp.solver == "osqp"
    n, m, T = 3, 2, 4
    kw = dict(q_weight=1.0, r_weight=1.0, u_min=0.0, u_max=1.0, p_lo=np.full(2, -1.0),
              p_hi=np.full(2, 1.0), slack_penalty=10.0)
    plain = TrackingQP(n, m, T, np.ones((2, n)), np.zeros(2), solver="auto", **kw)
    trust = TrackingQP(n, m, T, np.ones((2, n)), np.zeros(2), solver="auto",
                       state_scale=np.ones(n), **kw)
    assert (plain.solver, trust.solver) == ("osqp", "activeset")
    # An explicit choice is kept.
    assert SCP(linear_pwa, ControlSettings(qp_solver="osqp").for_robot(LIMITS)
               ).qp.solver == "osqp"
    with pytest.raises(ValueError, match="'osqp', 'daqp', 'activeset' or 'auto'"):
        TrackingQP(n, m, T, np.ones((2, n)), np.zeros(2), solver="gurobi", **kw)
