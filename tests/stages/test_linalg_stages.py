"""Stage functions that need no FEM: sample, pod, discretize, lqr, koopman, validate."""

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_ivp
from softrom.core.koopman import KoopmanModel
from softrom.core.pwa import PointMetric, pwa_rollout
from softrom.core.riccati import dare_doubling
from softrom.stages import discretize, koopman, lqr, pod, sample, validate
from softrom.stages.errors import StageError

# ---------------------------------------------------------------- sample


def test_lhs_is_latin_and_seeded():
    upper = np.array([6000.0, 6000.0, 3000.0, 6000.0])
    s = sample.latin_hypercube(50, upper, 1234)
    assert s.shape == (50, 4)
    # Latin: every one of the n equal bins of every input holds exactly one sample.
    bins = np.floor(s / upper * 50).astype(int)
    for j in range(4):
        assert sorted(bins[:, j]) == list(range(50))
    np.testing.assert_array_equal(s, sample.latin_hypercube(50, upper, 1234))
    assert not np.allclose(s, sample.latin_hypercube(50, upper, 4321))


def test_paper_run_lengths_and_segments():
    upper = np.full(4, 6000.0)
    kw = dict(interpolation_points=10, hold_steps=50, settle_steps=50)
    pod_run = sample.design_run(upper, ramps=50, steps=50, seed=1234, optimize=False, **kw)
    # docs/method.md: 3,152 and 30,602 states.
    assert pod_run.n_steps + 1 == 3152
    assert pod_run.segment_start.tolist() == [sample.START_REST] * 2
    cut_pod = sample.design_run(upper, ramps=50, steps=50, seed=1234, segment_steps=500,
                                optimize=False, **kw)
    np.testing.assert_array_equal(cut_pod.u, pod_run.u)       # cutting changes no input
    # (Lengths and cuts do not depend on the space-filling optimisation; skip its cost.)
    cut = sample.design_run(upper, ramps=500, steps=500, seed=4321, segment_steps=2500,
                            optimize=False, **kw)
    assert cut.n_steps + 1 == 30602
    b = cut.segment_bounds
    assert b[0, 0] == 0 and b[-1, 1] == cut.n_steps
    np.testing.assert_array_equal(b[1:, 0], b[:-1, 1])
    assert np.all(b[:, 1] - b[:, 0] <= 2500)
    # Step design cuts at hold boundaries: step-design segments hold whole samples.
    steps_part = b[b[:, 0] >= 50 + 5501]
    assert np.all((steps_part[1:, 1] - steps_part[1:, 0]) % 50 == 0)
    # Ramps start at 0 after the settle and the first design segment starts at rest.
    np.testing.assert_array_equal(cut.u[:51], 0.0)
    assert cut.u[51].max() > 0
    assert cut.segment_start[0] == sample.START_REST
    assert cut.segment_start[1] == sample.START_EQUILIBRIUM
    assert np.all(cut.u >= 0) and np.all(cut.u <= 6000)


def test_ramp_interpolates_linearly():
    s = np.array([[10.0, 0.0], [0.0, 20.0]])
    u = sample.ramp_inputs(s, 1)
    np.testing.assert_allclose(u, [[0, 0], [5, 0], [10, 0], [5, 10], [0, 20]])


def test_sample_bad_counts():
    with pytest.raises(StageError, match="sample.hold_steps"):
        sample.design_run(np.ones(2), ramps=1, steps=1, interpolation_points=1, hold_steps=0,
                          settle_steps=1, seed=0)
    with pytest.raises(StageError, match="input upper bounds"):
        sample.latin_hypercube(3, np.array([1.0, 0.0]), 0)


# ---------------------------------------------------------------- pod


def _low_rank(n_dof=300, n=200, rank=8, seed=0, noise=1e-6):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n_dof, rank)))
    s = 10.0 ** -np.arange(rank) * 0 + np.geomspace(100, 0.1, rank)
    W, _ = np.linalg.qr(rng.standard_normal((n, rank)))
    return (Q * s) @ W.T + noise * rng.standard_normal((n_dof, n)), Q, s


def test_pod_energy_and_rank():
    S, Q, s = _low_rank()
    res = pod.pod_dense(S, tolerance=1e-4)
    total = np.sum(np.linalg.svd(S, compute_uv=False) ** 2)
    r = res.rank
    # Smallest r meeting the tolerance: r modes do, r - 1 do not.
    kept = np.sum(res.singular_values[:r] ** 2)
    assert (total - kept) / total <= 1e-4
    assert (total - kept + res.singular_values[r - 1] ** 2) / total > 1e-4
    assert r == int(np.flatnonzero(res.energy_discarded <= 1e-4)[0])
    np.testing.assert_allclose(res.basis.T @ res.basis, np.eye(r), atol=1e-12)
    assert res.energy_discarded[0] == pytest.approx(1.0)
    assert pod.pod_dense(S, rank=5).rank == 5


def test_randomized_matches_dense():
    S, _, _ = _low_rank(n_dof=300, n=240, rank=20, seed=3)
    dense = pod.pod_dense(S, tolerance=1e-6)
    rnd = pod.pod_randomized(pod.snapshot_blocks(S, 64), S.shape[0], tolerance=1e-6,
                             initial_rank=8, seed=1)
    assert rnd.method == "randomized"
    assert rnd.rank == dense.rank
    angles = pod.principal_angles(dense.basis, rnd.basis)
    assert angles.max() < 1e-6
    r = dense.rank
    np.testing.assert_allclose(rnd.singular_values[:r], dense.singular_values[:r], rtol=1e-8)
    # The energy curve is exact where the sketch resolves the spectrum (beyond the signal
    # rank only noise directions are left, which a sketch does not resolve).
    np.testing.assert_allclose(rnd.energy_discarded[:r + 1], dense.energy_discarded[:r + 1],
                               rtol=1e-6)


def test_pod_bad_input():
    S, _, _ = _low_rank(n=20)
    with pytest.raises(StageError, match="pod.rank"):
        pod.pod_dense(S, rank=21)
    with pytest.raises(StageError, match="pod.tolerance.*r = 0"):
        pod.pod_dense(S, tolerance=1.0)
    assert pod.pod_dense(S, tolerance=0.999).rank == 1
    bad = S.copy()
    bad[3, 4] = np.nan
    with pytest.raises(StageError, match="non-finite"):
        pod.pod_dense(bad)


def test_output_matrices_pick_nodes():
    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.standard_normal((30, 4)))
    q_ref = rng.standard_normal(30)
    C, y_ref = pod.output_matrices(U, q_ref, np.array([7, 2]))
    qf = q_ref + U @ rng.standard_normal(4)
    vf = U @ rng.standard_normal(4)
    x = pod.project(U, qf, vf, q_ref)
    y = C @ x + y_ref
    rows = [21, 22, 23, 6, 7, 8]
    np.testing.assert_allclose(y, np.concatenate([vf[rows], qf[rows]]), atol=1e-12)


# ---------------------------------------------------------------- discretize


def _stiff_system(seed=0, n=6, m=2):
    rng = np.random.default_rng(seed)
    V = rng.standard_normal((n, n))
    lam = -np.geomspace(1.0, 2e3, n)
    A = V @ np.diag(lam) @ np.linalg.inv(V)
    return A, rng.standard_normal((n, m)), rng.standard_normal(n)


def test_zoh_matches_fine_integration():
    A, B, d = _stiff_system()
    u = np.array([0.7, -1.3])
    x0 = np.random.default_rng(1).standard_normal(A.shape[0])
    h = 0.05
    Ad, Bd, dd = discretize.zoh(A, B, d, h)
    sol = solve_ivp(lambda t, x: A @ x + B @ u + d, (0, h), x0, method="Radau",
                    rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Ad @ x0 + Bd @ u + dd, sol.y[:, -1], rtol=1e-8, atol=1e-9)
    # Batched equals one by one.
    A2, B2, d2 = _stiff_system(seed=5)
    Ab, Bb, db = discretize.zoh(np.stack([A, A2]), np.stack([B, B2]), np.stack([d, d2]), h)
    np.testing.assert_allclose(Ab[1], discretize.zoh(A2, B2, d2, h)[0], rtol=1e-13)
    np.testing.assert_allclose(db[0], dd, rtol=1e-13)
    assert discretize.rate_group(0.05) == "dt_0.05"
    assert discretize.rate_group(0.01) == "dt_0.01"
    with pytest.raises(StageError, match="discretize.rates"):
        discretize.zoh(A, B, d, 0.0)


# ---------------------------------------------------------------- lqr


def test_dare_gain_is_riccati_optimum():
    rng = np.random.default_rng(2)
    A, B, _ = _stiff_system(seed=2, n=6, m=2)
    Ad, Bd, _ = discretize.zoh(A, B, np.zeros(6), 0.01)
    C = rng.standard_normal((2, 6))
    Q = C.T @ C
    R = 1e-2 * np.eye(2)
    G, P = lqr.dare_gain(Ad, Bd, Q, R)
    # Independent check: Riccati value iteration to its fixed point.
    Pk = Q.copy()
    for _ in range(20000):
        K = np.linalg.solve(R + Bd.T @ Pk @ Bd, Bd.T @ Pk @ Ad)
        Pk = Q + Ad.T @ Pk @ (Ad - Bd @ K)
    np.testing.assert_allclose(P, Pk, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(G, -K, rtol=1e-7, atol=1e-10)
    assert np.max(np.abs(np.linalg.eigvals(Ad + Bd @ G))) < 1


def test_gain_schedule_and_observer():
    A, B, _ = _stiff_system(seed=4, n=4, m=1)
    Ad, Bd, _ = discretize.zoh(A, B, np.zeros(4), 0.01)
    Cz = np.zeros((6, 4))
    Cz[3, 0] = Cz[4, 1] = 1.0
    Q = lqr.output_weight(100.0)
    assert Q[3, 3] == Q[4, 4] == 100 and np.count_nonzero(Q) == 2
    Gs = lqr.gain_schedule(np.stack([Ad, Ad]), np.stack([Bd, Bd]), Cz, Q, np.eye(1))
    assert Gs.shape == (2, 1, 4)
    np.testing.assert_allclose(Gs[0], lqr.dare_gain(Ad, Bd, Cz.T @ Q @ Cz, np.eye(1))[0])
    Cy = np.eye(4)[:2]
    L = lqr.observer_gain(Ad, Cy, Cz.T @ Q @ Cz + 1e-3 * np.eye(4), 1e-3 * np.eye(2))
    assert L.shape == (4, 2)
    # Filter form: the error e+ = (I - L C) A e decays, and L = P C^T (C P C^T + R)^-1.
    assert np.max(np.abs(np.linalg.eigvals((np.eye(4) - L @ Cy) @ Ad))) < 1
    P = sla.solve_discrete_are(Ad.T, Cy.T, Cz.T @ Q @ Cz + 1e-3 * np.eye(4), 1e-3 * np.eye(2))
    np.testing.assert_allclose(L, P @ Cy.T @ np.linalg.inv(Cy @ P @ Cy.T + 1e-3 * np.eye(2)),
                               rtol=1e-6, atol=1e-10)


def test_dare_unstabilisable_is_clear():
    A = np.diag([1.5, 0.5])
    B = np.array([[0.0], [1.0]])          # unstable mode not controllable
    with pytest.raises(StageError, match="lqr"):
        lqr.dare_gain(A, B, np.eye(2), np.eye(1))


# ---------------------------------------------------------------- koopman


def _linear_plant_data(n_seg=6, n=300, seed=0):
    """A second-order linear plant: zeta = [z_k, z_{k-1}, u_{k-1}] is an exact state."""
    rng = np.random.default_rng(seed)
    A1 = np.array([[1.2, 0.1, 0.0], [-0.1, 1.1, 0.05], [0.0, 0.0, 1.0]])
    A2 = -0.3 * np.eye(3)
    B = rng.standard_normal((3, 4)) * 1e-3
    segs = []
    for _ in range(n_seg):
        u = rng.uniform(0, 1000, size=(n, 4))
        z = np.zeros((n + 1, 3))
        for k in range(n):
            z[k + 1] = A1 @ z[k] + (A2 @ z[k - 1] if k else 0) + B @ u[k]
        segs.append((z, u))
    return segs, (A1, A2), B


def test_koopman_recovers_a_linear_system():
    segs, (A1, A2), B = _linear_plant_data()
    model = koopman.fit_koopman(segs, dt=0.05, regularization=1e-10, holdout_fraction=0.25)
    # The stage fits the runtime's model itself (one lift, one position map).
    assert type(model) is KoopmanModel and not model.input_scaled
    assert model.A.shape == (66, 66) and model.B.shape == (66, 4)
    assert model.exponents.shape == (66, 10)
    assert model.exponents[0].sum() == 0
    np.testing.assert_array_equal(model.exponents[1:11], np.eye(10, dtype=int))
    # A linear plant is exactly representable: held-out errors at round-off level.
    assert model.errors["one_step_rms_mm"] < 1e-6
    assert model.errors["open_loop_rms_mm"] < 1e-5
    assert model.errors["n_test"] > 0
    # Predict one step by hand from a new state.
    z1, z0, u0, u1 = np.array([1.0, -2, 0.5]), np.array([0.9, -1.8, 0.4]), np.full(4, 300.0), \
        np.full(4, 500.0)
    psi = model.lift(z1, z0, u0)
    C, c = model.position_map()
    nxt = C @ (model.A @ psi + model.B @ u1) + c
    np.testing.assert_allclose(nxt, A1 @ z1 + A2 @ z0 + B @ u1, atol=1e-5)


def test_koopman_rank_deficient_names_regularization():
    segs, _, _ = _linear_plant_data()
    # Inputs identical on all cables: the u-monomials are collinear.
    segs = [(z, np.repeat(u[:, :1], 4, axis=1)) for z, u in segs]
    with pytest.raises(StageError, match="koopman.regularization"):
        koopman.fit_koopman(segs, dt=0.05, regularization=0.0)


def test_resample_means_inputs():
    z = np.arange(11.0)[:, None] * np.ones(3)
    u = np.arange(10.0)[:, None] * np.ones(2)
    zc, uc = koopman.resample(z, u, 5)
    np.testing.assert_array_equal(zc[:, 0], [0, 5, 10])
    np.testing.assert_array_equal(uc[:, 0], [2, 7])


def test_koopman_data_are_the_segments_of_the_named_runs_in_order():
    import zarr
    g = zarr.group()
    n_nodes, ee = 4, 2
    for name, sizes, base in (("pod", (11, 6), 0.0), ("tpwl", (21,), 1000.0)):
        n_states = sum(sizes)
        q = base + np.arange(n_states * 3 * n_nodes, dtype=float).reshape(n_states, -1)
        g.create_array(f"{name}/q", data=q, chunks=(4, 3 * n_nodes))
        g.create_array(f"{name}/u", data=base + np.arange(n_states - len(sizes))[:, None]
                       * np.ones(2))
        g.create_array(f"{name}/state_offset", data=np.cumsum((0,) + sizes))
    pod_only = koopman.run_segments(g, ["pod"], ee, 5)
    both = koopman.run_segments(g, ["pod", "tpwl"], ee, 5)
    assert [s[0].shape[0] for s in pod_only] == [3, 2]       # 10 and 5 steps, stride 5
    assert [s[0].shape[0] for s in both] == [3, 2, 5]
    # The end effector's row of the first state of each segment; inputs stay in step.
    np.testing.assert_array_equal(both[1][0][0], np.arange(3) + 11 * 12 + 3 * ee)
    np.testing.assert_array_equal(both[2][0][0], 1000.0 + np.arange(3) + 3 * ee)
    np.testing.assert_array_equal(both[1][1][0], [12.0, 12.0])  # mean of steps 10..14
    np.testing.assert_array_equal(both[2][1][0], [1002.0, 1002.0])


# ---------------------------------------------------------------- validate


def test_pwa_rollout_uses_nearest_point():
    pts = np.array([[0.0, 0.0], [0.0, 10.0]])
    w = np.array([0.0, 1.0])
    A = np.stack([np.eye(2), np.eye(2)])
    B = np.zeros((2, 2, 1))
    d = np.array([[0.0, 1.0], [0.0, 0.0]])        # point 0 drifts up, point 1 stops
    x, active = pwa_rollout(np.zeros(2), np.zeros((10, 1)), PointMetric(pts, w), A, B, d)
    # Moves while nearer point 0 (q < 5), then point 1 (nearest from q = 6) holds it.
    assert x[-1, 1] == 6.0
    assert active.tolist() == [0] * 6 + [1] * 4
    v = validate.compare(np.arange(3.0), np.zeros((3, 3)), np.array([[0, 0, 0], [3, 4, 0],
                                                                    [0, 0, 0]]))
    assert v.max_mm == 5.0 and v.rms_mm == pytest.approx(np.sqrt(25 / 3))


def test_doubling_matches_schur_dare_on_stiff_batch():
    rng = np.random.default_rng(7)
    systems = [_stiff_system(seed=s, n=6, m=2) for s in range(5)]
    Ad, Bd, _ = discretize.zoh(np.stack([s[0] for s in systems]),
                               np.stack([s[1] for s in systems]), np.zeros((5, 6)), 0.01)
    C = rng.standard_normal((2, 6))
    Q = C.T @ C
    R = 1e-3 * np.eye(2)
    P, ok = dare_doubling(Ad, Bd, Q, R)
    assert ok.all()
    for i in range(5):
        np.testing.assert_allclose(P[i], sla.solve_discrete_are(Ad[i], Bd[i], Q, R),
                                   rtol=1e-8, atol=1e-10)
    Cz = np.zeros((6, 6))
    Cz[3:5] = C
    G = lqr.gain_schedule(Ad, Bd, Cz, lqr.output_weight(1.0), R)
    for i in range(5):
        np.testing.assert_allclose(G[i], lqr.dare_gain(Ad[i], Bd[i], Q, R)[0], rtol=1e-7,
                                   atol=1e-9)
