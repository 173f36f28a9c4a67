"""softrom.core.arx: the linear delay model, its fit and its state-space form."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.core.arx import ARX
from softrom.core.prediction import Episode

DT = 0.01


def _system(n: int = 3, m: int = 2, d: int = 3, seed: int = 0):
    """A stable ARX system: y_{k+1} = Σ_i M_i y_{k-i} + G u_k + e, spectral radius < 0.97."""
    rng = np.random.default_rng(seed)
    M = np.hstack([1.3 * np.eye(n), -0.4 * np.eye(n)] + [np.zeros((n, n))] * (d - 1))
    M += 0.2 * rng.standard_normal(M.shape)
    companion = np.eye(n * (d + 1), k=-n)
    while True:
        companion[:n] = M
        if max(abs(np.linalg.eigvals(companion))) < 0.97:
            break
        M *= 0.95
    return M, rng.standard_normal((n, m)), rng.standard_normal(n), d


def _episode(M, G, e, d, T, seed, kind="run"):
    rng = np.random.default_rng(seed)
    n, m = G.shape
    u = rng.uniform(-1, 1, (T, m)) if kind == "run" else np.zeros((T, m))
    y = np.zeros((T, n))
    y[:d + 1] = 5 * rng.standard_normal((d + 1, n))
    for k in range(d, T - 1):
        y[k + 1] = M @ y[k - np.arange(d + 1)].ravel() + G @ u[k] + e
    return Episode(DT * np.arange(T), u, y, tip=(0, 1, 2), kind=kind, name=f"e{seed}")


def test_the_fit_recovers_a_known_arx_system_exactly():
    M, G, e, d = _system()
    model = ARX.fit([_episode(M, G, e, d, 300, s) for s in (1, 2)], d)
    A_true = M.copy()
    A_true[:, :3] -= np.eye(3)                  # the model is of the increment
    np.testing.assert_allclose(model.A, A_true, atol=1e-9)
    np.testing.assert_allclose(model.B, G, atol=1e-9)
    np.testing.assert_allclose(model.c, e, atol=1e-9)
    assert (model.n_obs, model.n_inputs, model.delays) == (3, 2, 3)


def test_the_state_space_form_is_the_arx_rollout():
    M, G, e, d = _system()
    model = ARX.fit([_episode(M, G, e, d, 300, s) for s in (1, 2)], d)
    ss = model.state_space()
    assert ss.F.shape == (12, 12) and ss.G.shape == (12, 2) and ss.C.shape == (3, 12)
    test = _episode(M, G, e, d, 200, 7)
    starts = np.array([d, 40, 90])
    H = 100
    y_hist = np.stack([test.y[k - d:k + 1] for k in starts])
    u_win = np.stack([test.u[k:k + H] for k in starts])
    expected = model.predict(y_hist, u_win, np.zeros((3, d, 2)))
    x = ss.state(y_hist)
    np.testing.assert_array_equal(x[:, :3], y_hist[:, -1])           # newest first
    np.testing.assert_array_equal(x[:, -3:], y_hist[:, 0])
    out = np.empty_like(expected)
    for j in range(H):
        x = x @ ss.F.T + u_win[:, j] @ ss.G.T + ss.h
        out[:, j] = x @ ss.C.T
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-10)
    # ... and both are the true system's trajectory.
    truth = np.stack([test.y[k + 1:k + 1 + H] for k in starts])
    np.testing.assert_allclose(out, truth, rtol=0, atol=1e-7)


def test_zero_delays_is_a_state_of_one_observation():
    model = ARX(A=-0.1 * np.eye(2), B=np.ones((2, 1)), c=np.zeros(2), delays=0)
    ss = model.state_space()
    np.testing.assert_allclose(ss.F, 0.9 * np.eye(2))
    np.testing.assert_array_equal(ss.C, np.eye(2))
    np.testing.assert_array_equal(ss.state(np.array([[[1.0, 2.0], [3.0, 4.0]]])), [[3.0, 4.0]])


def test_ridge_shrinks_the_scaled_coefficients_and_zero_is_least_squares():
    M, G, e, d = _system()
    rng = np.random.default_rng(3)
    eps = [_episode(M, G, e, d, 300, s) for s in (1, 2)]
    noisy = [Episode(ep.t, ep.u, ep.y + 0.05 * rng.standard_normal(ep.y.shape), ep.tip, "run")
             for ep in eps]
    plain = ARX.fit(noisy, d)
    np.testing.assert_array_equal(ARX.fit(noisy, d, ridge=0.0).A, plain.A)
    shrunk = ARX.fit(noisy, d, ridge=10.0)
    assert np.linalg.norm(shrunk.B) < 0.5 * np.linalg.norm(plain.B)
    # The ridge solution solves the normal equations of the penalised problem.
    X = np.concatenate([np.hstack([ep.y[d - i:ep.n_samples - 1 - i] for i in range(d + 1)]
                                  + [ep.u[d:-1]]) for ep in noisy])
    Y = np.concatenate([np.diff(ep.y, axis=0)[d:] for ep in noisy])
    mean, std = X.mean(axis=0), X.std(axis=0)
    Xs = (X - mean) / std
    theta = np.linalg.solve(Xs.T @ Xs + 10.0 * X.shape[0] * np.eye(X.shape[1]),
                            Xs.T @ (Y - Y.mean(axis=0)))
    coef = theta / std[:, None]
    np.testing.assert_allclose(np.hstack([shrunk.A, shrunk.B]), coef.T, atol=1e-10)
    np.testing.assert_allclose(shrunk.c, Y.mean(axis=0) - mean @ coef, atol=1e-10)
    with pytest.raises(ValueError, match="ridge: must be >= 0"):
        ARX.fit(noisy, d, ridge=-1.0)
