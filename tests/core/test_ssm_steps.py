"""The SSM's linear flow fitted step by step (``flow="steps"``): ARX as a special case."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.core.prediction import ARX, Episode, SSMPredictor, windowed_rmse
from softrom.core.ssm import fit_ssm

DT = 0.01


def _arx_data(seed: int, T: int = 1500, noise: float = 0.05):
    """A stable second-order delay system of a 3-D tip driven by 2 ramped inputs.

    p_{k+1} = p_k + A0 p_k + A1 p_{k-1} + B u_k + c + w_k (mm), w_k white process noise: the
    equation error least squares is unbiased for.
    """
    rng = np.random.default_rng(seed)
    A0 = -0.03 * np.eye(3) + 0.01 * rng.standard_normal((3, 3))
    A1 = -0.4 * np.eye(3)
    A0 = A0 - A1                                 # the increment keeps 0.4 of the last one
    B, c = rng.standard_normal((3, 2)), np.array([0.3, -0.2, 0.1])
    knots = rng.uniform(-1, 1, (T // 100 + 2, 2))
    u = np.array([np.interp(np.arange(T), 100 * np.arange(knots.shape[0]), knots[:, j])
                  for j in range(2)]).T
    p = np.zeros((T, 3))
    for k in range(1, T - 1):
        p[k + 1] = p[k] + A0 @ p[k] + A1 @ p[k - 1] + B @ u[k] + c
        p[k + 1] += noise * rng.standard_normal(3)
    return p, u


def _decay(seed: int, T: int = 200):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.standard_normal((T, 3)), axis=0) * 0.05


def test_a_one_delay_full_chart_steps_flow_predicts_as_the_arx_model():
    p, u = _arx_data(1)
    train, test = slice(0, 1000), slice(1000, None)
    model = fit_ssm([_decay(2)], [(p[train], u[train][:-1])], dt=DT, dim=6, order=1, delays=1,
                    flow="steps", decay_weight=0.0, holdout_fraction=0.0)
    arx = ARX.fit([Episode(DT * np.arange(1000), u[train], p[train])], 1, inputs="all")
    ep = Episode(DT * np.arange(500), u[test], p[test])
    horizons = [0.01, 0.5, 1.0, "all"]
    got = windowed_rmse(SSMPredictor(model).predict, [ep], horizons, DT, 1)
    want = windowed_rmse(arx.predict, [ep], horizons, DT, 1)
    # The flow reproduces the step map exactly; what differs is RK4's error in integrating
    # it (4 substeps a step), far below the noise-driven error itself.
    for h in want:
        assert got[h] == pytest.approx(want[h], rel=1e-4), h
    assert want["1"] > 0.1


def test_the_steps_flow_rests_where_the_step_map_does():
    p, u = _arx_data(3, noise=0.0)
    model = fit_ssm([_decay(4)], [(p, u[:-1])], dt=DT, dim=6, order=1, delays=1, flow="steps",
                    decay_weight=0.0, holdout_fraction=0.0)
    # The true map's rest at u = 0: p* = -(A0 + A1)^-1 c, the same in both delay slots.
    rng = np.random.default_rng(3)
    A0_plus_A1 = -0.03 * np.eye(3) + 0.01 * rng.standard_normal((3, 3))
    c = np.array([0.3, -0.2, 0.1])
    rest = -np.linalg.solve(A0_plus_A1, c)
    np.testing.assert_allclose(model.y_eq, np.tile(rest, 2), atol=1e-6 * np.abs(rest).max())
    np.testing.assert_allclose(model.flow(np.zeros(6), np.zeros(2)), 0.0, atol=1e-12)


def test_decays_pull_the_steps_flow_toward_their_free_motion():
    p, u = _arx_data(5)
    decays = [_decay(6), _decay(7)]
    kw = dict(dt=DT, dim=6, order=1, delays=1, flow="steps", holdout_fraction=0.0)
    runs_only = fit_ssm(decays, [(p, u[:-1])], decay_weight=0.0, **kw)
    weighted = fit_ssm(decays, [(p, u[:-1])], decay_weight=10.0, **kw)
    assert not np.allclose(runs_only.R, weighted.R, rtol=1e-3)
    np.testing.assert_allclose(fit_ssm(decays, [(p, u[:-1])], decay_weight=0.0, **kw).R,
                               runs_only.R)


def test_the_steps_flow_is_refused_above_order_1_and_for_a_bad_weight():
    p, u = _arx_data(1, T=300)
    with pytest.raises(ValueError, match="order must be 1, got 2"):
        fit_ssm([_decay(2)], [(p, u[:-1])], dt=DT, dim=6, order=2, delays=1, flow="steps")
    with pytest.raises(ValueError, match="decay_weight: must be a finite number >= 0"):
        fit_ssm([_decay(2)], [(p, u[:-1])], dt=DT, dim=6, order=1, delays=1, flow="steps",
                decay_weight=-1.0)
    with pytest.raises(ValueError, match="flow: must be 'decays' or 'steps'"):
        fit_ssm([_decay(2)], [(p, u[:-1])], dt=DT, dim=6, order=1, delays=1, flow="euler")


def test_a_mode_that_flips_sign_every_sample_is_slowed_to_the_fastest_the_rollout_resolves():
    rng = np.random.default_rng(9)
    T = 800
    u = rng.uniform(-1, 1, (T, 1))
    b = np.array([1.0, 0.5, -0.3])
    p = np.zeros((T, 3))
    for k in range(T - 1):           # p_{k+1} = -0.5 p_k + 0.9 b b^T p_k / |b|^2 + b u_k
        p[k + 1] = -0.5 * p[k] + 0.9 * b * (b @ p[k]) / (b @ b) + b * u[k]
        p[k + 1] += 0.1 * rng.standard_normal(3)
    model = fit_ssm([_decay(2)], [(p, u[:-1])], dt=DT, dim=3, order=1, delays=0, flow="steps",
                    decay_weight=0.0, holdout_fraction=0.0)
    lam = np.sort(np.linalg.eigvals(model.R).real)
    # Across b the map's -0.5 (no real logarithm) becomes e^{-4} a sample: a flow eigenvalue
    # of exactly -4 / dt, twice; along b it keeps 0.4 a sample (as fitted from noisy steps).
    np.testing.assert_allclose(lam[:2], [-4 / DT, -4 / DT], rtol=1e-9)
    assert lam[2] == pytest.approx(np.log(0.4) / DT, rel=0.02)


def _static_gain(model, m: int) -> np.ndarray:
    """The newest tip sample's steady-state response to each input (3, m), mm per unit."""
    A = model.jacobian(np.zeros(model.dim))
    return model.W[-3:] @ -np.linalg.solve(A, model.B) if m else np.zeros((3, 0))


def test_held_releases_give_the_input_term_the_static_gain_a_short_noisy_run_misses():
    rng = np.random.default_rng(11)
    A0 = -0.05 * np.eye(3) + 0.01 * rng.standard_normal((3, 3))
    A1 = -0.3 * np.eye(3)
    A0 = A0 - A1
    B = rng.standard_normal((3, 2))
    true_gain = -np.linalg.solve(A0 + A1, B)           # p* = gain u at u held, c = 0

    def simulate(p0, u, noise):
        p = np.zeros((u.shape[0] + 1, 3))
        p[0] = p[1] = p0
        for k in range(1, u.shape[0]):
            p[k + 1] = p[k] + A0 @ p[k] + A1 @ p[k - 1] + B @ u[k] + noise * rng.standard_normal(3)
        return p

    # The run: 120 samples of two slowly varying inputs and strong process noise.
    t = np.linspace(0, 1, 120)
    u_run = np.column_stack([0.6 * t, -0.4 * np.sin(3 * t)])
    run = simulate(np.zeros(3), u_run, 0.3)
    # Releases from six held inputs, each decay starting at that input's steady state.
    held = rng.uniform(-1, 1, (6, 2))
    decays = [simulate(true_gain @ uh, np.zeros((300, 2)), 0.0) for uh in held]
    kw = dict(dt=DT, dim=6, order=1, delays=1, flow="steps", decay_weight=1.0,
              holdout_fraction=0.0)
    without = fit_ssm(decays, [(run, u_run)], **kw)
    with_holds = fit_ssm(decays, [(run, u_run)], releases=list(held), release_weight=100.0,
                         **kw)
    err_without = np.abs(_static_gain(without, 2) - true_gain).max()
    err_with = np.abs(_static_gain(with_holds, 2) - true_gain).max()
    assert err_with < 0.02 * np.abs(true_gain).max()
    assert err_with < 0.1 * err_without
    # A zero weight, or no decay with a release, is the fit without them, bit for bit.
    np.testing.assert_array_equal(
        fit_ssm(decays, [(run, u_run)], releases=list(held), release_weight=0.0, **kw).B,
        without.B)
    np.testing.assert_array_equal(
        fit_ssm(decays, [(run, u_run)], releases=[None] * 6, release_weight=100.0, **kw).B,
        without.B)


def test_releases_are_checked_against_the_decays_and_the_flow():
    p, u = _arx_data(1, T=300)
    kw = dict(dt=DT, dim=6, order=1, delays=1, holdout_fraction=0.0)
    with pytest.raises(ValueError, match="releases: 1 entries for 2 decays"):
        fit_ssm([_decay(2), _decay(3)], [(p, u[:-1])], flow="steps", releases=[None],
                release_weight=1.0, **kw)
    with pytest.raises(ValueError, match=r"releases\[0\]: 3 inputs, the controlled data have 2"):
        fit_ssm([_decay(2)], [(p, u[:-1])], flow="steps", releases=[np.zeros(3)],
                release_weight=1.0, **kw)
    with pytest.raises(ValueError, match="release_weight: .* need flow = 'steps'"):
        fit_ssm([_decay(2)], [(p, u[:-1])], flow="decays", releases=[np.zeros(2)],
                release_weight=1.0, **{**kw, "order": 1})
    with pytest.raises(ValueError, match="release_weight: must be a finite number >= 0"):
        fit_ssm([_decay(2)], [(p, u[:-1])], flow="steps", release_weight=-1.0, **kw)
