"""The SSM reduced model: polynomial features, delays, derivatives, the fit and its guards."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import scipy.linalg
from softrom.core import ssm
from softrom.core.monomials import monomial_exponents, monomial_jacobian, monomials
from softrom.core.ssm import SSMDiverged, SSMModel, delay_embed, derivative, fit_ssm
from softrom.core.zoh import zoh

EIGS = np.array([-0.5 + 10j, -0.8 + 15j])


# ------------------------------------------------------------------------------- truths

def _mechanical(seed: int, eigs: np.ndarray = EIGS):
    """Two damped modes driven by one force: x = [q1, q2, q̇1, q̇2], tip p = C x.

    The force enters the accelerations (C B = 0: a position does not jump under a force);
    C has rank 3, its velocity part orthogonal to the force direction.
    """
    rng = np.random.default_rng(seed)
    w, z = np.abs(eigs), -eigs.real
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.diag(w**2), -np.diag(2 * z)]])
    F = rng.standard_normal(2)
    B = np.concatenate([np.zeros(2), 100.0 * F])[:, None]
    Cv = np.outer(rng.standard_normal(3), [-F[1], F[0]]) / 10.0
    C = np.hstack([10.0 * rng.standard_normal((3, 2)), Cv])
    assert np.linalg.matrix_rank(C) == 3 and np.allclose(C @ B, 0.0)
    return A, B, C


def _simulate(Ad, Bd, C, x0, u):
    """Exact sampled response, x0 (N, n), u (T - 1, N, m) -> tip (T, N, 3)."""
    X = [x0]
    for k in range(u.shape[0]):
        X.append(X[-1] @ Ad.T + u[k] @ Bd.T)
    return np.stack(X) @ C.T


def _steps(rng, T, N, m, dt, hold, level):
    """Random piecewise-constant inputs (T - 1, N, m), each held for ``hold`` s (a range)."""
    u = np.empty((T - 1, N, m))
    for i in range(N):
        k = 0
        while k < T - 1:
            n = max(1, int(rng.uniform(*hold) / dt))
            u[k:k + n, i] = rng.uniform(-level, level, m)
            k += n
    return u


def _linear_data(dt, seed=1, decay_s=1.5, control_s=6.0, n_decays=12):
    A, B, C = _mechanical(seed)
    rng = np.random.default_rng(seed + 100)
    Ad, Bd, _ = zoh(A, B, np.zeros(4), dt)
    x0 = rng.standard_normal((n_decays, 4))
    x0 *= 15.0 / np.linalg.norm(x0 @ C.T, axis=1, keepdims=True)     # tip 15 mm away
    T = int(round(decay_s / dt))
    P = _simulate(Ad, Bd, C, x0, np.zeros((T - 1, n_decays, 1)))
    decays = [P[:, i] for i in range(n_decays)]
    T = int(round(control_s / dt))
    u = _steps(rng, T, 2, 1, dt, (0.5, 1.5), 5.0)
    P = _simulate(Ad, Bd, C, np.zeros((2, 4)), u)
    controlled = [(P[:, i], u[:, i]) for i in range(2)]
    return decays, controlled


def _relative_eig_error(model, truth):
    lam = np.array([complex(*z) for z in model.errors["eigenvalues"]])
    return max(np.min(np.abs(lam - t)) / abs(t) for t in np.concatenate([truth, truth.conj()]))


# ---------------------------------------------------------------------- polynomial features

def test_exponents_are_graded_with_the_coordinates_first():
    E = monomial_exponents(6, 3)
    assert E.shape == (83, 6) and E.dtype == np.int64
    np.testing.assert_array_equal(E[:6], np.eye(6, dtype=np.int64))
    degree = E.sum(axis=1)
    assert np.all(np.diff(degree) >= 0) and degree.min() == 1 and degree.max() == 3
    assert len({tuple(r) for r in E}) == 83
    assert monomial_exponents(4, 3).shape == (34, 4)
    assert monomial_exponents(3, 2, min_degree=0).shape == (10, 3)
    np.testing.assert_array_equal(monomials(np.array([2.0, 3.0]), monomial_exponents(2, 2)),
                                  [2.0, 3.0, 4.0, 6.0, 9.0])


def test_monomial_jacobian_matches_central_differences():
    E = monomial_exponents(6, 3)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3, 6))
    x[1, 2] = 0.0                                   # exact at a zero coordinate too
    J = monomial_jacobian(x, E)
    assert J.shape == (3, 83, 6)
    h = 1e-5
    fd = np.stack([(monomials(x + h * e, E) - monomials(x - h * e, E)) / (2 * h)
                   for e in np.eye(6)], axis=-1)
    assert np.max(np.abs(J - fd)) <= 1e-7 * np.max(np.abs(J))


# ----------------------------------------------------------------- delays and derivatives

def test_delay_embedding_is_oldest_first_newest_last():
    T, d = 12, 4
    k = np.arange(T, dtype=float)
    p = np.stack([k, -10.0 * k], axis=1)             # p_k = (k, -10 k)
    Y = delay_embed(p, d)
    assert Y.shape == (T - d, 2 * (d + 1))
    for j in range(T - d):
        np.testing.assert_array_equal(Y[j, -2:], p[j + d])       # newest: time j + d
        np.testing.assert_array_equal(Y[j, :2], p[j])            # oldest: time j
        np.testing.assert_array_equal(Y[j], p[j:j + d + 1].ravel())
    with pytest.raises(ValueError, match="4 samples are too few for 4 delays"):
        delay_embed(p[:4], 4)


@pytest.mark.parametrize("order", [4, 6])
def test_derivative_error_scales_with_the_order(order):
    errors = []
    for dt in (0.1, 0.05):
        t = np.arange(0.0, 6.0, dt)
        xdot, index = derivative(np.sin(t)[:, None], dt, order)
        assert xdot.shape == (t.size - order, 1)
        np.testing.assert_array_equal(index, np.arange(order // 2, t.size - order // 2))
        errors.append(np.max(np.abs(xdot[:, 0] - np.cos(t[index]))))
    ratio = errors[0] / errors[1]
    assert 0.85 * 2**order < ratio < 1.15 * 2**order
    assert errors[1] < {4: 1e-6, 6: 1e-8}[order]


# ------------------------------------------------------------------- the model's methods

def _toy_model(R, B=None, n_out=1, delays=1, dt=0.1, **kw):
    r = R.shape[0]
    E = monomial_exponents(r, 3)
    n_y = n_out * (delays + 1)
    V = np.linalg.qr(np.random.default_rng(5).standard_normal((n_y, r)))[0]
    W = np.hstack([V, 0.1 * np.random.default_rng(6).standard_normal((n_y, E.shape[0] - r))])
    Rfull = np.zeros((r, E.shape[0]))
    Rfull[:, :R.shape[1]] = R
    B = np.ones((r, 1)) if B is None else B
    return SSMModel(V=V, W=W, R=Rfull, B=B, exponents=E, y_eq=np.zeros(n_y), delays=delays,
                    n_out=n_out, dt=dt, **kw)


def test_jacobians_and_linearization_are_consistent():
    rng = np.random.default_rng(2)
    R = rng.standard_normal((3, 19))
    model = _toy_model(R, B=rng.standard_normal((3, 2)), n_out=2, delays=2)
    x, u, h = rng.standard_normal((4, 3)), rng.standard_normal((4, 2)), 1e-6
    fd = np.stack([(model.flow(x + h * e, u) - model.flow(x - h * e, u)) / (2 * h)
                   for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(model.jacobian(x), fd, rtol=0, atol=1e-7 * np.abs(fd).max())
    fd = np.stack([(model.output(x + h * e) - model.output(x - h * e)) / (2 * h)
                   for e in np.eye(3)], axis=-1)
    J = model.output_jacobian(x)
    assert J.shape == (4, 2, 3)
    np.testing.assert_allclose(J, fd, rtol=0, atol=1e-7 * np.abs(fd).max())
    np.testing.assert_array_equal(model.output(x), model.manifold(x)[:, -2:])
    A_c, B_c, d_c = model.linearize(x, u)
    assert A_c.shape == (4, 3, 3) and B_c.shape == (4, 3, 2) and d_c.shape == (4, 3)
    np.testing.assert_allclose(np.einsum("kij,kj->ki", A_c, x) + np.einsum("kij,kj->ki", B_c, u)
                               + d_c, model.flow(x, u), rtol=1e-12, atol=1e-12)


def test_rollout_of_a_linear_flow_matches_the_exact_solution():
    A = np.array([[-0.5, 10.0], [-10.0, -0.5]])
    B = np.array([[0.0], [2.0]])
    model = _toy_model(A, B=B, dt=0.01)
    u = np.repeat([[1.0], [-2.0], [0.5]], 20, axis=0)                  # (60, 1)
    X = model.rollout(np.array([1.0, 0.0]), u)
    Ad, Bd, _ = zoh(A, B, np.zeros(2), 0.01)
    x, ref = np.array([1.0, 0.0]), [np.array([1.0, 0.0])]
    for k in range(60):
        x = Ad @ x + Bd @ u[k]
        ref.append(x)
    assert X.shape == (61, 2)
    # RK4 at h = dt / 4 = 2.5 ms, |λ| h = 0.025: a global error of order 1e-8 over 0.6 s.
    assert np.max(np.abs(X - np.array(ref))) < 1e-7


def test_an_unstable_model_raises_ssmdiverged_with_its_numbers():
    model = _toy_model(np.array([[5.0, 0.0], [0.0, -1.0]]), state_bound=100.0)
    with pytest.raises(SSMDiverged) as info:
        model.rollout(np.array([1.0, 0.0]), np.zeros((100, 1)))
    exc = info.value
    # |x| = e^{5t} passes 100 at t = ln(100) / 5 = 0.921 s: in step 9 of 0.1 s.
    assert exc.step == 9 and 0.92 <= exc.time <= 0.95
    assert 100.0 < exc.norm < 100.0 * np.exp(5 * 0.025)
    assert isinstance(exc, ValueError)
    assert "step 9" in str(exc) and f"{exc.norm:.6g}" in str(exc) and "100" in str(exc)
    assert pickle.loads(pickle.dumps(exc)).step == 9
    # A finite-time blow-up (ẋ = x³ from 1, at t = 0.5 s) with no bound: never NaN.
    R = np.zeros((1, 3))
    R[0, 2] = 1.0
    blow = SSMModel(V=np.ones((1, 1)), W=np.eye(1, 3), R=R, B=np.zeros((1, 1)),
                    exponents=monomial_exponents(1, 3), y_eq=np.zeros(1), delays=0, n_out=1,
                    dt=0.1)
    with pytest.raises(SSMDiverged, match="not finite") as info:
        blow.rollout(np.ones(1), np.zeros((20, 1)))
    assert info.value.step in (4, 5)


# ------------------------------------------------------------------------------- the fit

@pytest.fixture(scope="module")
def linear_fit():
    dt = 0.002
    decays, controlled = _linear_data(dt)
    return fit_ssm(decays, controlled, dt=dt, dim=4, order=1, delays=4), controlled


def test_the_fit_is_its_named_steps_and_the_chart_has_its_sign_convention():
    """Chart, manifold, flow and input term one by one give fit_ssm's arrays exactly."""
    dt = 0.01
    decays, controlled = _linear_data(dt)
    model = fit_ssm(decays, controlled, dt=dt, dim=4, order=2, delays=2, holdout_fraction=0.0,
                    ridge_flow=1e-6)
    Y_dec = [delay_embed(p, 2) for p in decays]
    V = ssm._fit_chart(np.vstack(Y_dec), 4)
    np.testing.assert_allclose(V.T @ V, np.eye(4), atol=1e-12)
    assert np.all(V[np.argmax(np.abs(V), axis=0), np.arange(4)] > 0)
    X_dec = [Y @ V for Y in Y_dec]
    E = monomial_exponents(4, 2)
    W = ssm._fit_manifold(np.vstack(X_dec), np.vstack(Y_dec), E, 0.0)
    R = ssm._fit_flow(X_dec, E, dt, 4, 1e-6)
    X_ctrl = [delay_embed(p, 2) @ V for p, _ in controlled]
    B = ssm._fit_input(X_ctrl, [u for _, u in controlled], R, E, 2, dt, 4, 0.0)
    for name, ours in (("V", V), ("W", W), ("R", R), ("B", B)):
        assert np.array_equal(getattr(model, name), ours), name
    # A linear truth has a linear manifold: W is V on the linear terms, ~0 on the quadratic.
    np.testing.assert_allclose(W[:, :4], V, atol=1e-6)
    assert np.abs(W[:, 4:]).max() < 1e-6 * np.abs(W[:, :4]).max()


def _open_loop_rms(model, p, u, steps):
    """Held-out open-loop tip error recomputed from the public API: consecutive windows."""
    X = model.reduce(delay_embed(p, model.delays))
    d, errs = model.delays, []
    for j in range(0, X.shape[0] - steps, steps):
        Xw = model.rollout(X[j], u[j + d:j + d + steps])
        errs.append(np.linalg.norm(model.output(Xw[1:]) - p[j + d + 1:j + d + steps + 1], axis=1))
    return float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))


def test_linear_truth_eigenvalues_and_input(linear_fit):
    """Delays 4 at dt 2 ms: eigenvalues to 1 %, the input response to a few %.

    With delays the chart blends the whole window, and an input that changes inside it is
    where a constant-B model errs; that error grows with frequency x delays x dt (about
    2 % here, 10 % at dt 10 ms), so the bound is 5 %. The exact input test is below.
    """
    model, controlled = linear_fit
    assert _relative_eig_error(model, EIGS) < 0.01
    e = model.errors
    # Held out: the last 20 % of the 2 x 3000 controlled samples = trajectory 1's last 1200.
    p_test, u_test = controlled[1][0][-1200:], controlled[1][1][-1199:]
    motion = np.sqrt(np.mean(np.sum(p_test**2, axis=1)))
    assert motion > 5.0
    assert e["open_loop_1s_rms_mm"] < 0.05 * motion
    assert e["open_loop_1s_rms_mm"] == pytest.approx(_open_loop_rms(model, p_test, u_test, 500),
                                                     rel=1e-9)
    no_input = dataclasses.replace(model, B=np.zeros_like(model.B))
    assert _open_loop_rms(no_input, p_test, u_test, 500) > 10 * e["open_loop_1s_rms_mm"]
    assert e["one_step_rms_mm"] < e["open_loop_1s_rms_mm"]
    assert e["open_loop_1s_horizon_s"] == 1.0
    assert e["open_loop_long_horizon_s"] == pytest.approx((1200 - 4 - 1) * 0.002)
    assert e["n_train_decays"] == 10 and e["n_test_decays"] == 2
    assert e["n_test"] == 2 * 750 + 1200 and e["n_train"] == 10 * 750 + 4800
    numbers = [v for k, v in e.items() if k != "eigenvalues"]
    assert all(np.isfinite(v) for v in numbers) and len(e["eigenvalues"]) == 4
    assert e["decay_open_loop_1s_rms_mm"] < 1e-3 * 15.0
    assert model.state_bound > 1e3 * 10.0


def test_cubic_model_of_a_linear_truth_keeps_its_eigenvalues():
    decays, controlled = _linear_data(0.01, seed=3, decay_s=1.5, control_s=2.0)
    model = fit_ssm(decays, controlled, dt=0.01, dim=4, order=3, delays=4)
    assert model.exponents.shape == (34, 4)
    assert _relative_eig_error(model, EIGS) < 0.01
    assert all(np.isfinite(v) for k, v in model.errors.items() if k != "eigenvalues")


def test_input_pairing_is_exact_without_delays():
    """Fully observed 3-state truth, no delays: the model form is exact, so B must be too.

    The held-out response to piecewise-constant inputs is then reproduced to far below 1 %
    of the motion; shifting the inputs by one sample (a misalignment) spoils B.
    """
    rng = np.random.default_rng(3)
    dt = 0.01
    A = scipy.linalg.block_diag([[-0.5, 10.0], [-10.0, -0.5]], [[-2.0]])
    B, C = rng.standard_normal((3, 2)), rng.standard_normal((3, 3))
    Ad, Bd, _ = zoh(A, B, np.zeros(3), dt)
    P = _simulate(Ad, Bd, C, 10.0 * rng.standard_normal((6, 3)), np.zeros((299, 6, 2)))
    decays = [P[:, i] for i in range(6)]
    u = _steps(rng, 1000, 2, 2, dt, (0.1, 0.4), 5.0)
    P = _simulate(Ad, Bd, C, np.zeros((2, 3)), u)
    rel = []
    for shift in (0, 1):
        ctrl = [(P[:, i], np.roll(u[:, i], shift, axis=0)) for i in range(2)]
        model = fit_ssm(decays, ctrl, dt=dt, dim=3, order=1, delays=0)
        B_true = model.V.T @ C @ B                      # the input matrix in the chart
        rel.append(np.linalg.norm(model.B - B_true) / np.linalg.norm(B_true))
        if shift == 0:
            motion = np.sqrt(np.mean(np.sum(P[-400:, 1] ** 2, axis=1)))
            assert model.errors["open_loop_1s_rms_mm"] < 1e-3 * motion
            assert _relative_eig_error(model, np.array([-0.5 + 10j])) < 1e-4
    assert rel[0] < 1e-4
    assert rel[1] > 100 * rel[0]


def _duffing_data(kappa, dt=0.01, seed=0):
    """The mechanical truth with a cubic spring on mode 1, integrated by fine RK4."""
    rng = np.random.default_rng(seed)
    w, z = np.abs(EIGS), -EIGS.real
    F = rng.standard_normal(2)
    C = np.hstack([10.0 * rng.standard_normal((3, 2)),
                   np.outer(rng.standard_normal(3), [-F[1], F[0]]) / 10.0])

    def f(x, u):
        q, v = x[:, :2], x[:, 2:]
        acc = -w**2 * q - 2 * z * v + F * u
        acc[:, 0] -= kappa * w[0] ** 2 * q[:, 0] ** 3
        return np.hstack([v, acc])

    def sim(x, u):                                  # x (N, 4), u (T - 1, N, 1)
        out, h = [x], dt / 5
        for k in range(u.shape[0]):
            for _ in range(5):
                k1 = f(x, u[k])
                k2 = f(x + h / 2 * k1, u[k])
                k3 = f(x + h / 2 * k2, u[k])
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + f(x + h * k3, u[k]))
            out.append(x)
        return np.stack(out) @ C.T

    x0 = rng.standard_normal((12, 4)) * [1, 1, 10, 10]
    x0 /= np.linalg.norm(x0[:, :2], axis=1, keepdims=True)             # |q| = 1
    P = sim(x0, np.zeros((199, 12, 1)))
    u = _steps(rng, 400, 2, 1, dt, (0.3, 0.6), 0.5)
    Pc = sim(np.zeros((2, 4)), u)
    return [P[:, i] for i in range(12)], [(Pc[:, i], u[:, i]) for i in range(2)]


def test_cubic_truth_is_fitted_better_by_order_three():
    decays, controlled = _duffing_data(kappa=0.1)
    e1 = fit_ssm(decays, controlled, dt=0.01, dim=4, order=1, delays=4).errors
    e3 = fit_ssm(decays, controlled, dt=0.01, dim=4, order=3, delays=4).errors
    assert e1["decay_open_loop_1s_rms_mm"] > 0.1                      # the cubic term shows
    assert e3["decay_open_loop_1s_rms_mm"] < 0.1 * e1["decay_open_loop_1s_rms_mm"]
    assert e3["decay_open_loop_long_rms_mm"] < 0.1 * e1["decay_open_loop_long_rms_mm"]
    assert e3["open_loop_1s_rms_mm"] < e1["open_loop_1s_rms_mm"]


def test_test_decays_do_not_enter_the_chart_or_the_fit():
    decays, controlled = _linear_data(0.01, seed=4, decay_s=1.0, control_s=3.0, n_decays=10)
    kw = dict(dt=0.01, dim=4, order=1, delays=4)
    base = fit_ssm(decays, controlled, **kw)
    assert base.errors["n_test_decays"] == 2
    changed = decays[:8] + [3.0 * decays[8][::-1], np.cos(np.arange(100))[:, None] * [1, 2, 3]]
    other = fit_ssm(changed, controlled, **kw)
    for name in ("V", "W", "R", "B"):
        np.testing.assert_array_equal(getattr(other, name), getattr(base, name))
    assert other.errors["decay_one_step_rms_mm"] != base.errors["decay_one_step_rms_mm"]
    # The comparison can fail: a changed training decay does move the chart.
    train_changed = [decays[1][::-1]] + decays[1:]
    assert not np.allclose(fit_ssm(train_changed, controlled, **kw).V, base.V)


def test_cut_drops_the_start_and_the_end_of_every_decay():
    decays, controlled = _linear_data(0.01, seed=4, decay_s=1.0, control_s=3.0, n_decays=10)
    model = fit_ssm(decays, controlled, dt=0.01, dim=4, order=1, cut_start=0.1, cut_end=0.8)
    # Samples at 0.10 .. 0.80 s: 71 of the 100 of each decay.
    assert model.errors["n_train"] == 8 * 71 + 480
    assert model.errors["n_test"] == 2 * 71 + 120


# --------------------------------------------------------------------------- bad inputs

def _bad(decays=None, controlled=None, **kw):
    d, c = _linear_data(0.01, seed=5, decay_s=0.5, control_s=2.0, n_decays=4)
    args = dict(dt=0.01, dim=4, order=1, delays=4)
    args.update(kw)
    return fit_ssm(d if decays is None else decays(d), c if controlled is None else
                   controlled(c), **args)


def _with_nan(d):
    d = [x.copy() for x in d]
    d[1][7, 2] = np.nan
    return d


@pytest.mark.parametrize("case, match", [
    (dict(decays=_with_nan), r"decays\[1\]: 1 non-finite"),
    (dict(decays=lambda d: [d[0][:8]] + d[1:]), r"decays\[0\]: 8 samples .* need >= 9"),
    (dict(decays=lambda d: [d[0][:, :2]] + d[1:]), r"decays\[1\]: 3 components"),
    (dict(controlled=lambda c: [(c[0][0], c[0][1][:-3])]),
     r"controlled\[0\] inputs: 196 steps for 200 samples"),
    (dict(dim=16), r"dim: 16 exceeds the embedding dimension .* = 15"),
    (dict(controlled=lambda c: [(p, np.hstack([u, 0 * u])) for p, u in c]),
     r"fit of B .* rank-deficient .* ridge_input = 0; set ridge_input > 0"),
    (dict(fd_order=5), r"order: central differences of order \[2, 4, 6, 8\]"),
    (dict(holdout_fraction=1.0), r"holdout_fraction: must be in \[0, 1\), got 1.0"),
    (dict(controlled=lambda c: []), r"controlled: need at least one"),
])
def test_bad_inputs_name_the_argument_and_the_numbers(case, match):
    with pytest.raises(ValueError, match=match):
        _bad(**case)


def test_a_ridge_resolves_the_rank_deficient_input_fit():
    model = _bad(controlled=lambda c: [(p, np.hstack([u, 0 * u])) for p, u in c],
                 ridge_input=1e-6)
    assert model.B.shape == (4, 2) and np.all(model.B[:, 1] == 0.0)
