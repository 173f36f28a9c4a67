"""Stage-level guards and held-out figures of the models fitted from recordings."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.core.koopman import KoopmanModel
from softrom.core.monomials import monomial_exponents
from softrom.core.prediction import Episode, KoopmanPredictor, windowed_rmse
from softrom.stages.koopman import heldout_errors
from softrom.stages.ssm import _linear_steps


def test_a_steps_flow_above_order_1_is_a_config_error_naming_the_key():
    assert _linear_steps({"ssm": {"flow": "steps", "order": 1}}) is None
    assert _linear_steps({"ssm": {"flow": "decays", "order": 3}}) is None
    assert _linear_steps({"ssm": {"flow": "steps", "order": 2}}) == (
        "ssm.order: flow = 'steps' fits a linear flow, so order must be 1, got 2")


def _koopman(dt: float) -> KoopmanModel:
    """A degree-1 lift psi = [1, p_k, p_{k-1}, u_{k-1}] (scaled) with a stable linear map."""
    rng = np.random.default_rng(2)
    m = 2
    exps = monomial_exponents(6 + m, 1, min_degree=0)
    p = exps.shape[0]
    A = np.eye(p) * 0.9 + 0.01 * rng.standard_normal((p, p))
    A[0] = 0.0
    A[0, 0] = 1.0                                      # the constant stays 1
    B = 0.1 * rng.standard_normal((p, m))
    B[0] = 0.0
    return KoopmanModel(A=A, B=B, exponents=exps, scale_center=np.zeros(6 + m),
                        scale_half_range=np.full(6 + m, 10.0), position_index=np.arange(1, 4),
                        dt=dt)


def test_koopman_held_out_errors_are_windowed_rmse_on_predicts_windows():
    dt = 0.05
    model = _koopman(dt)
    rng = np.random.default_rng(3)
    runs = [(np.cumsum(rng.standard_normal((n + 1, 3)), axis=0), rng.uniform(-1, 1, (n, 2)))
            for n in (40, 25)]
    got = heldout_errors(model, runs, horizon=1.0)
    episodes = [Episode(dt * np.arange(z.shape[0]), np.vstack([u, np.zeros((1, 2))]), z)
                for z, u in runs]
    want = windowed_rmse(KoopmanPredictor(model).predict, episodes, [dt, 1.0], dt, 1)
    assert got["one_step_rms_mm"] == want[f"{dt:g}"]
    assert got["open_loop_rms_mm"] == want["1"]
    assert got["open_loop_horizon_s"] == 1.0
    assert got["one_step_max_mm"] >= got["one_step_rms_mm"] > 0.5
    assert got["open_loop_max_mm"] >= got["open_loop_rms_mm"]
    assert got["n_test"] == 39 + 24


def test_koopman_held_out_errors_shorten_the_horizon_to_the_longest_run():
    dt = 0.05
    rng = np.random.default_rng(4)
    runs = [(rng.standard_normal((9, 3)), rng.uniform(-1, 1, (8, 2)))]
    got = heldout_errors(_koopman(dt), runs, horizon=1.0)
    assert got["open_loop_horizon_s"] == pytest.approx(7 * dt)


def test_a_release_weight_without_a_log_or_the_steps_flow_is_a_config_error():
    from softrom.stages.ssm import _releases_apply
    log = {"decays": [], "runs": []}
    assert _releases_apply({"ssm": {"flow": "steps", "release_weight": 10.0}, "log": log}) is None
    assert _releases_apply({"ssm": {"flow": "decays", "release_weight": 0.0}}) is None
    msg = _releases_apply({"ssm": {"flow": "steps", "release_weight": 10.0}})
    assert msg.startswith("ssm.release_weight: ") and "no [log]" in msg
    msg = _releases_apply({"ssm": {"flow": "decays", "release_weight": 1.0}, "log": log})
    assert "flow = 'decays'" in msg
