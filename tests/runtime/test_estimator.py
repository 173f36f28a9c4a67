"""EKF and Luenberger observer converge on the linear model."""

from __future__ import annotations

import numpy as np
from softrom.core.riccati import observer_gain
from softrom.runtime.estimator import EKF, Luenberger
from softrom.runtime.plant import ModelPlant


def _run(est, model, steps, u, noise, seed=1):
    # The plant starts 2 mm-ish away from the estimator's prior (x = 0).
    rng = np.random.default_rng(seed)
    x0 = model.points[0] + 0.3 * rng.standard_normal(model.n_state) * model.state_scale
    plant = ModelPlant(model, 0.01, noise, seed, x0=x0)
    errs, u_prev = [], None
    for _ in range(steps):
        xh = est.update(plant.measure(), u_prev)
        errs.append(np.linalg.norm(model.output(xh)[3:] - plant.end_effector()[3:]))
        plant.step(u)
        u_prev = u
    return np.array(errs)


def test_ekf_estimate_converges_on_the_linear_model(linear_pwa):
    u = np.array([500.0, 0.0, 1500.0, 800.0])
    ekf = EKF(linear_pwa, 0.01, 0.1)
    noiseless = _run(ekf, linear_pwa, 150, u, noise=0.0)
    assert noiseless[0] > 0.5              # starts far off (mm)
    assert noiseless[-20:].max() < 1e-3 * noiseless[0]
    ekf.reset()
    noisy = _run(ekf, linear_pwa, 300, u, noise=0.1 ** 0.5)
    # With N(0, 0.1) noise on 30 outputs the end-effector error settles well below the
    # per-output noise level (0.32 mm): the filter averages over the measured nodes.
    assert np.sqrt(np.mean(noisy[-100:] ** 2)) < 0.25
    # Covariance stays symmetric positive definite.
    np.testing.assert_allclose(ekf.P, ekf.P.T, atol=1e-12 * np.abs(ekf.P).max())
    assert np.linalg.eigvalsh(ekf.P).min() > 0


def test_luenberger_with_the_dual_dare_gain_converges(rompc_model):
    m = rompc_model
    Qz = np.zeros((6, 6))
    Qz[3, 3] = Qz[4, 4] = 100.0
    L = observer_gain(m.rate(0.01).A[0], m.C_y, m.C_z.T @ Qz @ m.C_z, 1e-3 * np.eye(30))
    A = m.rate(0.01).A[0]
    assert np.abs(np.linalg.eigvals(A - L @ m.C_y @ A)).max() < 1.0
    errs = _run(Luenberger(m, 0.01, L), m, 200, np.array([1000.0, 0, 0, 1000.0]), noise=0.0)
    assert errs[-1] < 1e-3 * max(errs[0], 1e-3) + 1e-6
