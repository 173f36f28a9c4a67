"""Open-loop prediction on recordings: the windows, the pooled tip RMSE and the baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest
from softrom.core import ssm
from softrom.core.koopman import KoopmanModel
from softrom.core.monomials import monomial_exponents
from softrom.core.prediction import (
    ARX,
    Episode,
    KoopmanPredictor,
    Persistence,
    SSMPredictor,
    horizon_steps,
    window_starts,
    windowed_rmse,
)

DT = 0.01


# ------------------------------------------------------------------------------- truths

def _true_arx(seed: int = 0):
    """A stable ARX system with d = 2 on four observed coordinates, the tip in columns 1..3.

    y_{k+1} = Σ_i M_i y_{k-i} + G u_k + e, the lags shrunk until the companion matrix's
    spectral radius is below 0.97 (slow, oscillating, decaying).
    """
    rng = np.random.default_rng(seed)
    n, m, d = 4, 2, 2
    M = np.hstack([1.2 * np.eye(n), -0.3 * np.eye(n), np.zeros((n, n))])
    M += 0.3 * rng.standard_normal(M.shape)
    companion = np.eye(n * (d + 1), k=-n)
    while True:
        companion[:n] = M
        if max(abs(np.linalg.eigvals(companion))) < 0.97:
            break
        M *= 0.95
    return M, rng.standard_normal((n, m)), rng.standard_normal(n), d


def _simulate(M, G, e, d, T, seed, *, kind="run", inputs=True):
    """An episode of the true system from a random start, driven by random inputs."""
    rng = np.random.default_rng(seed)
    n, m = G.shape
    u = rng.uniform(-1, 1, (T, m)) if inputs else np.zeros((T, m))
    y = np.zeros((T, n))
    y[:d + 1] = 5 * rng.standard_normal((d + 1, n))
    for k in range(d, T - 1):
        y[k + 1] = M @ y[k - np.arange(d + 1)].ravel() + G @ u[k] + e
    return Episode(DT * np.arange(T), u, y, tip=(1, 2, 3), kind=kind, name=f"sim{seed}")


def _ramp(T: int, v: float, direction=(3.0, 4.0, 0.0)) -> Episode:
    """A tip moving at constant speed v (mm/s) along a direction, no input."""
    unit = np.asarray(direction) / np.linalg.norm(direction)
    t = DT * np.arange(T)
    return Episode(t, np.zeros((T, 1)), 7.0 + v * t[:, None] * unit, kind="run")


def _persistence_ramp_rmse(v: float, H: int) -> float:
    """v dt sqrt(mean(k²), k = 1..H): holding p_k while the tip moves v dt per step."""
    return v * DT * math.sqrt(np.mean(np.arange(1, H + 1) ** 2))


# ------------------------------------------------------------------------------- windows

def test_windows_are_consecutive_non_overlapping_and_start_after_the_delays():
    T, d, H = 101, 2, 10
    k = window_starts(T, d, H)
    assert list(k) == [2, 12, 22, 32, 42, 52, 62, 72, 82]      # floor(98 / 10) = 9 windows
    assert list(window_starts(T, d, None)) == [2]
    assert list(window_starts(T, d, 98)) == [2] and window_starts(T, d, 99).size == 0


def test_each_window_gets_its_measured_history_and_recorded_inputs():
    rng = np.random.default_rng(3)
    T, d = 101, 2
    ep = Episode(DT * np.arange(T), rng.standard_normal((T, 2)), rng.standard_normal((T, 3)))
    calls = []

    def spy(y_history, u_window, u_history):
        calls.append((y_history, u_window, u_history))
        return np.zeros((*u_window.shape[:2], 3))

    windowed_rmse(spy, [ep], [0.1, "all"], DT, d)
    (yh, uw, uh), (yh_all, uw_all, _) = calls
    assert yh.shape == (9, 3, 3) and uw.shape == (9, 10, 2) and uh.shape == (9, 2, 2)
    for w, k in enumerate(range(2, 92, 10)):
        np.testing.assert_array_equal(yh[w], ep.y[k - 2:k + 1])
        np.testing.assert_array_equal(uw[w], ep.u[k:k + 10])
        np.testing.assert_array_equal(uh[w], ep.u[k - 2:k])
    assert yh_all.shape == (1, 3, 3) and uw_all.shape == (1, 98, 2)   # one window: T - 1 - d
    np.testing.assert_array_equal(uw_all[0], ep.u[2:100])


def test_the_rmse_compares_only_the_tip_from_one_step_after_the_start():
    T = 31
    y = np.zeros((T, 5))
    y[:, 0] = 1e6                      # not a tip column: never compared
    y[1:, 2] = 2.0                     # the tip jumps right after sample 0
    ep = Episode(DT * np.arange(T), np.zeros((T, 1)), y, tip=(2, 3, 4))
    # From k = 0 every predicted sample 1..H is 2 mm off; from k = 1 nothing moves.
    assert windowed_rmse(Persistence().predict, [ep], ["all"], DT, 0)["all"] == 2.0
    assert windowed_rmse(Persistence().predict, [ep], ["all"], DT, 1)["all"] == 0.0


# ------------------------------------------------------------------------------- persistence

@pytest.mark.parametrize("delays", [0, 3])
def test_persistence_on_a_ramp_has_the_analytic_error(delays):
    v, T = 40.0, 203
    ep = _ramp(T, v)
    got = windowed_rmse(Persistence().predict, [ep], [0.01, 0.1, 0.5, "all"], DT, delays)
    assert got["0.01"] == pytest.approx(v * DT, rel=1e-12)
    assert got["0.1"] == pytest.approx(_persistence_ramp_rmse(v, 10), rel=1e-12)
    assert got["0.5"] == pytest.approx(_persistence_ramp_rmse(v, 50), rel=1e-12)
    assert got["all"] == pytest.approx(_persistence_ramp_rmse(v, T - 1 - delays), rel=1e-12)
    assert list(got) == ["0.01", "0.1", "0.5", "all"]


def test_windows_and_episodes_pool_by_predicted_samples():
    slow, fast = _ramp(41, 10.0), _ramp(101, 30.0)
    got = windowed_rmse(Persistence().predict, [slow, fast], [0.1], DT, 0)["0.1"]
    # 4 windows of 10 samples at 10 mm/s and 10 windows at 30 mm/s, all with mean k² = 38.5
    expected = DT * math.sqrt((4 * 10**2 + 10 * 30**2) / 14 * 38.5)
    assert got == pytest.approx(expected, rel=1e-12)


def test_a_diverged_prediction_scores_infinity():
    ep = _ramp(21, 1.0)
    got = windowed_rmse(lambda yh, uw, uh: np.full((*uw.shape[:2], 3), np.nan), [ep],
                        [0.1], DT, 0)
    assert got == {"0.1": math.inf}


# ------------------------------------------------------------------------------- ARX

def test_arx_recovers_a_noise_free_arx_system_at_every_horizon():
    M, G, e, d = _true_arx()
    train = [_simulate(M, G, e, d, 400, seed) for seed in (1, 2)]
    test = _simulate(M, G, e, d, 500, 9)
    model = ARX.fit(train, d)
    A_true = M.copy()
    A_true[:, :4] -= np.eye(4)                  # the model is of the increment
    np.testing.assert_allclose(model.A, A_true, atol=1e-9)
    np.testing.assert_allclose(model.B, G, atol=1e-9)
    np.testing.assert_allclose(model.c, e, atol=1e-9)
    errors = windowed_rmse(model.predict, [test], [0.01, 0.1, 1, "all"], DT, d)
    assert max(errors.values()) < 1e-8
    persistence = windowed_rmse(Persistence().predict, [test], [0.1], DT, d)["0.1"]
    assert persistence > 1.0                    # the data move: the test means something


def test_arx_with_fewer_delays_than_the_windows_uses_the_newest_history():
    M, G, e, d = _true_arx()
    model = ARX.fit([_simulate(M, G, e, d, 400, 1)], d)
    test = _simulate(M, G, e, d, 300, 5)
    assert windowed_rmse(model.predict, [test], [0.5], DT, d + 3)["0.5"] < 1e-8


def test_arx_inputs_on_the_runs_keeps_the_joint_dynamics_and_refits_the_input_term():
    M, G, e, d = _true_arx()
    runs = [_simulate(M, G, e, d, 300, 1), _simulate(M, G, e, d, 300, 2)]
    decays = [_simulate(M, G, e, d, 200, s, kind="decay", inputs=False) for s in (3, 4)]
    joint = ARX.fit(decays + runs, d, inputs="all")
    on_runs = ARX.fit(decays + runs, d, inputs="runs")
    for model in (joint, on_runs):              # consistent data: both exact
        np.testing.assert_allclose(model.B, G, atol=1e-9)
        np.testing.assert_allclose(model.c, e, atol=1e-9)
    # Decays with another constant (another rest): the joint fit's constant is a compromise,
    # the refit on the runs is the runs' own.
    shifted = [Episode(ep.t, ep.u, ep.y + 3.0, ep.tip, "decay") for ep in decays]
    joint = ARX.fit(shifted + runs, d, inputs="all")
    on_runs = ARX.fit(shifted + runs, d, inputs="runs")
    X = np.concatenate([np.hstack([ep.u[d:-1], np.ones((ep.n_samples - d - 1, 1))])
                        for ep in runs])
    R = np.concatenate([np.diff(ep.y, axis=0)[d:] - np.hstack(
        [ep.y[d - i:ep.n_samples - 1 - i] for i in range(d + 1)]) @ on_runs.A.T
        for ep in runs])
    theta = np.linalg.lstsq(X, R, rcond=None)[0]
    np.testing.assert_allclose(on_runs.A, joint.A)
    np.testing.assert_allclose(on_runs.B, theta[:-1].T, atol=1e-10)
    np.testing.assert_allclose(on_runs.c, theta[-1], atol=1e-10)
    assert np.abs(joint.c - on_runs.c).max() > 1e-3
    # Runs only: the two modes are one fit.
    a, b = ARX.fit(runs, d, inputs="all"), ARX.fit(runs, d, inputs="runs")
    np.testing.assert_allclose(a.B, b.B, atol=1e-12)


def test_arx_on_decays_alone_has_no_input_response():
    M, G, e, d = _true_arx()
    decays = [_simulate(M, G, e, d, 200, s, kind="decay", inputs=False) for s in (3, 4)]
    np.testing.assert_array_equal(ARX.fit(decays, d).B, 0.0)


# ------------------------------------------------------------------------------- models

def _linear_ssm(delays: int = 1) -> ssm.SSMModel:
    """A quadratic SSM of a 3-D tip on a 2-D chart: a damped oscillation driven by one input."""
    rng = np.random.default_rng(4)
    n_y = 3 * (delays + 1)
    V = np.linalg.qr(rng.standard_normal((n_y, 2)))[0]
    exponents = monomial_exponents(2, 2)
    W = np.hstack([V, 0.01 * rng.standard_normal((n_y, 3))])
    R = np.hstack([[[-0.5, 6.0], [-6.0, -0.5]], 0.02 * rng.standard_normal((2, 3))])
    return ssm.SSMModel(V=V, W=W, R=R, B=np.array([[3.0], [-2.0]]), exponents=exponents,
                        y_eq=np.zeros(n_y), delays=delays, n_out=3, dt=DT)


def test_an_ssm_scores_the_same_1s_error_as_its_own_held_out_check():
    model = _linear_ssm()
    rng = np.random.default_rng(8)
    T = 350
    u = np.repeat(rng.uniform(-1, 1, (T // 25 + 1, 1)), 25, axis=0)[:T]
    p = np.cumsum(rng.standard_normal((T, 3)), axis=0) * 0.3
    rest = np.array([10.0, -300.0, 50.0])
    own = ssm._heldout(model, [(p, u[:-1])], "test", "")["open_loop_1s_rms_mm"]
    ep = Episode(DT * np.arange(T), u, p + rest)
    got = windowed_rmse(SSMPredictor(model, origin=rest).predict, [ep], [1.0], DT, 1)["1"]
    assert got == pytest.approx(own, rel=1e-12) and got > 1.0


def test_a_diverging_ssm_scores_infinity():
    model = _linear_ssm()
    model.state_bound = 1e-3
    ep = Episode(DT * np.arange(50), np.ones((50, 1)), np.ones((50, 3)))
    assert windowed_rmse(SSMPredictor(model).predict, [ep], [0.1], DT, 1) == {"0.1": math.inf}


def test_a_koopman_model_with_a_linear_lift_predicts_as_the_same_arx():
    rng = np.random.default_rng(6)
    m = 2
    A0, A1 = -0.1 * np.eye(3) + 0.02 * rng.standard_normal((3, 3)), 0.05 * np.eye(3)
    B, c = rng.standard_normal((3, m)), rng.standard_normal(3)
    arx = ARX(A=np.hstack([A0, A1]), B=B, c=c, delays=1)
    # psi = [1, p_k, p_{k-1}, u_{k-1}]: constant first, then the unit monomials
    exponents = monomial_exponents(6 + m, 1, 0)
    K = np.zeros((7 + m, 7 + m))
    K[0, 0] = 1.0
    K[1:4, 0], K[1:4, 1:4], K[1:4, 4:7] = c, np.eye(3) + A0, A1
    K[4:7, 1:4] = np.eye(3)
    Bk = np.zeros((7 + m, m))
    Bk[1:4], Bk[7:] = B, np.eye(m)
    center, half = rng.standard_normal(6 + m), np.ones(6 + m)
    # Scaled coordinates s = zeta - center: the constant observable carries the offsets.
    T_s = np.eye(7 + m)
    T_s[1:, 0] = -center
    koopman = KoopmanModel(A=T_s @ K @ np.linalg.inv(T_s), B=T_s @ Bk, exponents=exponents,
                           scale_center=center, scale_half_range=half,
                           position_index=np.arange(1, 4), dt=DT)
    ep = Episode(DT * np.arange(120), rng.uniform(-1, 1, (120, m)),
                 np.cumsum(rng.standard_normal((120, 3)), axis=0))
    for horizon in (0.1, "all"):
        a = windowed_rmse(arx.predict, [ep], [horizon], DT, 1)
        k = windowed_rmse(KoopmanPredictor(koopman).predict, [ep], [horizon], DT, 1)
        assert k == pytest.approx(a, rel=1e-9)
    with pytest.raises(ValueError, match=r"a Koopman model of the tip needs shape \(W, >= 2, 3\)"):
        KoopmanPredictor(koopman).predict(np.zeros((1, 2, 9)), np.zeros((1, 3, m)),
                                          np.zeros((1, 1, m)))


# ------------------------------------------------------------------------------- bad input

def test_bad_arguments_name_the_argument():
    ep = _ramp(30, 1.0)
    predict = Persistence().predict
    with pytest.raises(ValueError, match=r"horizons_s\[1\] = 0.005 s is shorter than one"):
        windowed_rmse(predict, [ep], [0.1, 0.005], DT, 0)
    with pytest.raises(ValueError, match=r"horizons_s\[0\] = 0.015 s is not a whole number"):
        windowed_rmse(predict, [ep], [0.015], DT, 0)
    with pytest.raises(ValueError, match=r"horizons_s\[0\] = 1 s \(100 steps\) is longer"):
        windowed_rmse(predict, [ep], [1.0], DT, 0)
    with pytest.raises(ValueError, match=r"horizons_s\[0\]: must be a number of seconds"):
        windowed_rmse(predict, [ep], ["1s"], DT, 0)
    with pytest.raises(ValueError, match=r"episodes\[1\]: 4 samples are too few for delays = 3"):
        windowed_rmse(predict, [ep, _ramp(4, 1.0)], [0.01], DT, 3)
    with pytest.raises(ValueError, match=r"episodes\[0\].*not the sample step dt = 0.02 s"):
        windowed_rmse(predict, [ep], [0.04], 0.02, 0)
    with pytest.raises(ValueError, match="delays: must be a whole number"):
        windowed_rmse(predict, [ep], [0.1], DT, -1)
    with pytest.raises(ValueError, match="dt: must be a positive"):
        windowed_rmse(predict, [ep], [0.1], 0.0, 0)
    with pytest.raises(ValueError, match=r"predict: returned shape \(3, 10, 3\).*expected \(2, "):
        windowed_rmse(lambda yh, uw, uh: np.zeros((3, 10, 3)), [ep], [0.1], DT, 0)
    with pytest.raises(ValueError, match="horizons_s: a horizon is given twice"):
        windowed_rmse(predict, [ep], [0.1, 0.10], DT, 0)
    with pytest.raises(ValueError, match="delays: must be a whole number"):
        ARX.fit([ep], 1.5)
    with pytest.raises(ValueError, match=r"episodes: 6 steps are too few for the 8 unknowns"):
        ARX.fit([_ramp(8, 1.0)], 1)
    with pytest.raises(ValueError, match=r"this ARX model needs shape \(W, >= 3, 3\)"):
        windowed_rmse(ARX(np.zeros((3, 9)), np.zeros((3, 1)), np.zeros(3), 2).predict, [ep],
                      [0.1], DT, 1)
    assert horizon_steps(0.1, DT) == 10 and horizon_steps("all", DT) is None


def test_a_bad_episode_names_the_field_and_the_index():
    t = DT * np.arange(5)
    with pytest.raises(ValueError, match=r"episode 'a.csv': u must have shape \(T, ·\)"):
        Episode(t, np.zeros((4, 1)), np.zeros((5, 3)), name="a.csv")
    y = np.zeros((5, 3))
    y[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"y\[3, 1\] is not finite"):
        Episode(t, np.zeros((5, 1)), y)
    with pytest.raises(ValueError, match=r"t must increase, but t\[2\]"):
        Episode(np.array([0, 0.01, 0.01, 0.03, 0.04]), np.zeros((5, 1)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"tip must be 3 column indices of y \(0..2\)"):
        Episode(t, np.zeros((5, 1)), np.zeros((5, 3)), tip=(1, 2, 3))
    with pytest.raises(ValueError, match="kind must be one of decay, run, rest"):
        Episode(t, np.zeros((5, 1)), np.zeros((5, 3)), kind="free")
