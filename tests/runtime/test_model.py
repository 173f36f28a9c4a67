"""The PWA model: discretisation, nearest point, steps, Jacobians, bad arrays."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
from softrom.runtime.model import ModelError, ReducedModel, dlqr, zoh


def _toy(N=5, n=4, m=2, seed=0):
    rng = np.random.default_rng(seed)
    A_c = -np.eye(n)[None] * rng.uniform(1, 3, (N, 1, 1)) + 0.1 * rng.standard_normal((N, n, n))
    B_c = rng.standard_normal((N, n, m))
    d_c = rng.standard_normal((N, n))
    pts = rng.standard_normal((N, n))
    C_z = rng.standard_normal((6, n))
    return ReducedModel.from_continuous(pts, np.zeros((N, m)), A_c, B_c, d_c, C_z, np.zeros(6),
                                        C_z, np.zeros(6), rates=(0.05, 0.01), r_weight=1e-2)


def test_zoh_matches_ode_solution():
    rng = np.random.default_rng(1)
    A = -2 * np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    d = rng.standard_normal(3)
    x0, u = rng.standard_normal(3), rng.standard_normal(2)
    Ad, Bd, dd = zoh(A, B, d, 0.05)
    sol = scipy.integrate.solve_ivp(lambda t, x: A @ x + B @ u + d, (0, 0.05), x0,
                                    rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(Ad @ x0 + Bd @ u + dd, sol.y[:, -1], rtol=1e-8, atol=1e-10)


def test_paper_zoh_is_stable_and_exact_over_two_steps(paper_model, data_dir):
    # Two steps at 0.01 of the exact ZOH equal one step of 0.02 (semigroup property).
    lin = np.load(data_dir / "sofa" / "equilibrium_linearization.npz")
    dm = paper_model.rate(0.01)
    A2, B2, d2 = zoh(lin["A_c"], lin["B_c"], lin["d_c"], 0.02)
    np.testing.assert_allclose(dm.A[0] @ dm.A[0], A2, atol=1e-10)
    np.testing.assert_allclose(dm.A[0] @ dm.B[0] + dm.B[0], B2, rtol=1e-8, atol=1e-12)
    rho = np.abs(np.linalg.eigvals(paper_model.rate(0.05).A[0])).max()
    assert 0.5 < rho < 1.0  # slowest mode ~ e^{-10 * 0.05}


def test_nearest_uses_the_weighted_metric_only():
    model = _toy(N=3, n=4)
    # W = blkdiag(0, I): the velocity half (first n/2) must not matter.
    x = model.points[2].copy()
    x[:2] += 1e6
    assert model.nearest(x) == 2
    batch = model.points[[1, 0, 2]] + np.r_[1e3, -1e3, 0, 0]
    np.testing.assert_array_equal(model.nearest(batch), [1, 0, 2])


def test_step_is_vectorised_and_matches_the_point_model():
    model = _toy()
    rng = np.random.default_rng(3)
    X, U = rng.standard_normal((7, 4)), rng.standard_normal((7, 2))
    out = model.step(X, U, 0.05)
    dm = model.rate(0.05)
    for k in range(7):
        i = model.nearest(X[k])
        np.testing.assert_allclose(out[k], dm.A[i] @ X[k] + dm.B[i] @ U[k] + dm.d[i])
    A, B, d, reg = model.jacobians(X, 0.05)
    np.testing.assert_allclose(np.einsum("kij,kj->ki", A, X) + np.einsum("kij,kj->ki", B, U)
                               + d, out)
    Xr, regions = model.rollout(X[0], U, 0.05)
    np.testing.assert_allclose(Xr[1], out[0])
    assert regions.shape == (7,)


def test_gains_are_lqr_gains():
    model = _toy(N=2)
    dm = model.rate(0.01)
    Qz = np.zeros((6, 6))
    Qz[3, 3] = Qz[4, 4] = 100.0
    Q = model.C_z.T @ Qz @ model.C_z
    R = 1e-2 * np.eye(2)
    G = dlqr(dm.A[1], dm.B[1], Q, R)
    np.testing.assert_allclose(model.gains[1], G)
    # Independent check: the gain of Riccati value iteration run to its fixed point.
    A, B, P = dm.A[1], dm.B[1], Q.copy()
    for _ in range(5000):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    np.testing.assert_allclose(G, -K, rtol=1e-8, atol=1e-10)
    # Closed loop A + B G is stable.
    assert np.abs(np.linalg.eigvals(dm.A[1] + dm.B[1] @ G)).max() < 1.0


def test_missing_rate_and_bad_arrays_are_named():
    model = _toy()
    with pytest.raises(ModelError, match=r"dt = 0.02 s .*0.01, 0.05"):
        model.rate(0.02)
    with pytest.raises(ModelError, match=r"C_z: expected shape \(6, 4\)"):
        ReducedModel.from_arrays(model.points, model.point_inputs,
                                 {0.05: (model.rate(0.05).A, model.rate(0.05).B,
                                         model.rate(0.05).d)},
                                 model.gains, 0.01, np.zeros((5, 4)), np.zeros(6),
                                 model.C_y, model.y_ref)
    A = model.rate(0.05).A.copy()
    A[3, 1, 2] = np.nan
    with pytest.raises(ModelError, match=r"rates\[dt=0.05\].A: non-finite value at index "
                                         r"\(3, 1, 2\)"):
        ReducedModel.from_arrays(model.points, model.point_inputs,
                                 {0.05: (A, model.rate(0.05).B, model.rate(0.05).d)},
                                 model.gains, 0.01, model.C_z, model.z_ref, model.C_y,
                                 model.y_ref)


def test_process_noise_is_the_largest_one_step_change(paper_model, linear_pwa):
    W = linear_pwa.process_noise(0.01)
    dm = linear_pwa.rate(0.01)
    change = np.abs(np.einsum("nij,nj->ni", dm.A, linear_pwa.points) + dm.d[0]
                    - linear_pwa.points).max(axis=0)
    np.testing.assert_allclose(np.diag(W), np.maximum(change, change.max() * 1e-9))
    # The paper's equilibrium is (nearly) a fixed point of its own model.
    assert np.diag(paper_model.process_noise(0.01)).max() < 1e-3 * np.diag(W).max()
