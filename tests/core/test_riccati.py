"""The Riccati solvers: batched LQR gains (Schur and doubling) and the observer gain."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from softrom.core.riccati import (
    RiccatiError,
    dare_doubling,
    dlqr,
    lqr_gain,
    observer_gain,
    solve_dare,
)
from softrom.runtime.model import zoh


def _batch(N=4, n=6, m=2, dt=0.01, seed=0):
    """Stiff stable models (eigenvalues -1 to -1e4 1/s), ZOH at ``dt``."""
    rng = np.random.default_rng(seed)
    A, B = [], []
    for _ in range(N):
        V = rng.standard_normal((n, n)) + 3 * np.eye(n)
        A.append(V @ np.diag(-np.logspace(0, 4, n)) @ np.linalg.inv(V))
        B.append(rng.standard_normal((n, m)))
    Ad, Bd, _ = zoh(np.stack(A), np.stack(B), np.zeros((N, n)), dt)
    C = rng.standard_normal((2, n))
    return Ad, Bd, C.T @ C, 1e-3 * np.eye(m)


def _value_iteration(A, B, Q, R):
    """Riccati value iteration to its fixed point: an independent reference."""
    P = Q.copy()
    for _ in range(50000):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P_next = Q + A.T @ P @ (A - B @ K)
        if np.linalg.norm(P_next - P) <= 1e-15 * np.linalg.norm(P_next):
            break
        P = P_next
    else:
        raise AssertionError("value iteration did not converge")
    return -K, P_next


def test_gain_is_the_riccati_optimum_for_both_methods():
    A, B, Q, R = _batch()
    refs = {i: _value_iteration(A[i], B[i], Q, R) for i in (0, 3)}
    for method in ("schur", "doubling"):
        G, P = lqr_gain(A, B, Q, R, method=method)
        assert G.shape == (4, 2, 6) and P.shape == (4, 6, 6)
        np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
        for i, (G_ref, P_ref) in refs.items():
            np.testing.assert_allclose(P[i], P_ref, rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(G[i], G_ref, rtol=1e-7, atol=1e-10)
        assert np.abs(np.linalg.eigvals(A + B @ G)).max() < 1.0


def test_batch_equals_one_model_at_a_time():
    A, B, Q, R = _batch()
    G = dlqr(A, B, Q, R)
    for i in range(A.shape[0]):
        np.testing.assert_allclose(G[i], dlqr(A[i], B[i], Q, R), rtol=1e-13, atol=1e-15)
    # Leading axes other than one are kept.
    G2 = dlqr(A.reshape(2, 2, 6, 6), B.reshape(2, 2, 6, 2), Q, R)
    np.testing.assert_allclose(G2.reshape(G.shape), G, rtol=1e-13, atol=1e-15)


def test_doubling_converges_to_the_schur_solution():
    A, B, Q, R = _batch(seed=3)
    P, ok = dare_doubling(A, B, Q, R)
    assert ok.all()
    for i in range(A.shape[0]):
        np.testing.assert_allclose(P[i], scipy.linalg.solve_discrete_are(A[i], B[i], Q, R),
                                   rtol=1e-8, atol=1e-10)


def test_doubling_falls_back_to_schur_where_it_does_not_settle():
    A, B, Q, R = _batch(seed=5)
    P_iter, ok = dare_doubling(A, B, Q, R, max_iter=1)
    assert not ok.any()
    # With no doubling step allowed to settle, every model takes the Schur path.
    P = solve_dare(A, B, Q, R, method="doubling")
    np.testing.assert_allclose(P, solve_dare(A, B, Q, R, method="schur"), rtol=1e-8,
                               atol=1e-10)
    assert not np.allclose(P_iter, P, rtol=1e-3)


def test_observer_gain_is_the_dual_kalman_gain():
    A, _, _, _ = _batch(N=2, seed=1)
    C = np.eye(6)[:3]
    Q = np.eye(6)
    R = 1e-2 * np.eye(3)
    L = observer_gain(A, C, Q, R)
    assert L.shape == (2, 6, 3)
    for i in range(2):
        # Kalman a-priori covariance by iterating the filter's Riccati recursion.
        _, P = _value_iteration(A[i].T, C.T, Q, R)
        np.testing.assert_allclose(L[i], P @ C.T @ np.linalg.inv(C @ P @ C.T + R),
                                   rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(observer_gain(A[i], C, Q, R), L[i], rtol=1e-13)
        # Filter-form error dynamics e+ = (I - L C) A e decay.
        assert np.abs(np.linalg.eigvals((np.eye(6) - L[i] @ C) @ A[i])).max() < 1.0


def test_round_off_asymmetric_weight_is_accepted():
    A, B, Q, R = _batch(N=1)
    Q_skew = Q + 1e-14 * np.triu(np.ones_like(Q), 1)
    np.testing.assert_allclose(dlqr(A, B, Q_skew, R), dlqr(A, B, Q, R), rtol=1e-9)


@pytest.mark.parametrize("method", ["schur", "doubling"])
def test_failing_point_is_named(method):
    A, B, Q, R = _batch(N=3, n=2, m=1)
    A = A.copy()
    B = B.copy()
    # Point 1: an unstable mode the input cannot reach.
    A[1] = np.diag([1.5, 0.5])
    B[1] = np.array([[0.0], [1.0]])
    with pytest.raises(RiccatiError, match="at point 1") as err:
        lqr_gain(A, B, np.eye(2), np.eye(1), method=method)
    assert err.value.index == (1,)
    with pytest.raises(RiccatiError) as err:
        dlqr(A[1], B[1], np.eye(2), np.eye(1))
    assert err.value.index is None and "point" not in str(err.value)


def test_bad_shapes_and_method_are_clear():
    A, B, Q, R = _batch(N=2)
    with pytest.raises(ValueError, match=r"Q has shape \(5, 5\)"):
        dlqr(A, B, np.eye(5), R)
    with pytest.raises(ValueError, match="same leading axes"):
        dlqr(A, B[:1], Q, R)
    with pytest.raises(ValueError, match="method: expected 'schur' or 'doubling'"):
        dlqr(A, B, Q, R, method="newton")
