"""Physics of softrom.fem against independent statements of docs/fem.md"""

from __future__ import annotations

import meshio
import numpy as np
import pytest
import scipy.sparse as sp
from femtest_helpers import beam_mesh, beam_table
from softrom.core.robot_table import load_robot
from softrom.fem import FEM, SimulationDiverged
from softrom.fem.kernels import element_stiffness
from softrom.fem.mesh import rotation_matrix


def _frame(p):
    ex = p[:, 1] - p[:, 0]
    ex /= np.linalg.norm(ex, axis=1, keepdims=True)
    ez = np.cross(ex, p[:, 2] - p[:, 0])
    ez /= np.linalg.norm(ez, axis=1, keepdims=True)
    ey = np.cross(ez, ex)
    return np.stack([ex, ey, ez], axis=2)


def reference_force_and_tangent(model: FEM, q: np.ndarray):
    """docs/fem.md literally: f_e = −Q̂ K0_e (Q̂ᵀ x_e − X0_e), K = Σ Q̂ K0_e Q̂ᵀ (+ springs)."""
    robot = model.robot
    x0 = robot.points
    tets = robot.tets
    k0, _ = element_stiffness(x0, tets, robot.young_modulus, robot.poisson_ratio)
    x = q.reshape(-1, 3)
    Q = _frame(x[tets]) @ _frame(x0[tets]).transpose(0, 2, 1)
    e = len(tets)
    Qh = np.zeros((e, 12, 12))
    for j in range(4):
        Qh[:, 3 * j:3 * j + 3, 3 * j:3 * j + 3] = Q
    xe = x[tets].reshape(e, 12)
    x0e = x0[tets].reshape(e, 12)
    local = np.einsum("eji,ej->ei", Qh, xe) - x0e
    fe = -np.einsum("eij,ejk,ek->ei", Qh, k0, local)
    ke = np.einsum("eij,ejk,elk->eil", Qh, k0, Qh)
    dof = (3 * tets[:, :, None] + np.arange(3)).reshape(e, 12)
    f = np.zeros(model.n_dof)
    np.add.at(f, dof.ravel(), fe.ravel())
    K = sp.coo_matrix((ke.ravel(), (np.repeat(dof, 12, axis=1).ravel(),
                                    np.tile(dof, (1, 12)).ravel())),
                      shape=(model.n_dof, model.n_dof)).tocsr()
    fixed = (3 * robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    f += np.tile(model.mass * robot.gravity, model.n_nodes)
    f[fixed] -= robot.fixed_stiffness * (q[fixed] - model.X0[fixed])
    springs = np.zeros(model.n_dof)
    springs[fixed] = robot.fixed_stiffness
    return f, K + sp.diags(springs)


@pytest.fixture(scope="module")
def beam(tmp_path_factory):
    path = tmp_path_factory.mktemp("beam") / "beam.vtu"
    p, t = beam_mesh(100.0, 6.0, 5.0, 12, 2, 2)
    meshio.write(path, meshio.Mesh(p, [("tetra", t)]))
    tip = int(np.argmax(p[:, 0]))
    return FEM(load_robot(beam_table(str(path), end_effector=tip, measured_nodes=[tip])))


def _deformed(model: FEM, seed: int = 0, amplitude: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = model.X0.reshape(-1, 3)
    # a smooth bend plus noise: large rotations and real strain
    bend = np.column_stack([np.zeros(len(x)), 0.3 * x[:, 0] ** 2 / 100,
                            -0.5 * x[:, 0] ** 2 / 100])
    return (x + bend + amplitude * 0.1 * rng.standard_normal(x.shape)).ravel()


def test_forces_and_tangent_match_the_element_matrix_form(beam):
    q = _deformed(beam)
    f_ref, K_ref = reference_force_and_tangent(beam, q)
    lin = beam.linearize(q)
    assert np.abs(lin.f - f_ref).max() <= 1e-9 * np.abs(f_ref).max()
    diff = (lin.K - K_ref).tocoo()
    assert np.abs(diff.data).max() <= 1e-9 * np.abs(K_ref.data[K_ref.data < 1e9]).max()
    assert np.abs(lin.K - lin.K.T).max() <= 1e-9 * abs(lin.K).max()


def test_zero_force_at_rest_and_under_rigid_motion(beam):
    g = np.tile(beam.mass * beam.robot.gravity, beam.n_nodes)
    f = beam.forces(beam.X0) - g
    assert np.abs(f).max() == 0.0
    # rigid motion of the elastic part only (springs are excluded by comparing to their force)
    R = rotation_matrix([23.0, -41.0, 67.0])
    x = beam.X0.reshape(-1, 3) @ R.T + np.array([5.0, -3.0, 12.0])
    q = x.ravel()
    fixed = (3 * beam.robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    f = beam.forces(q) - g
    f[fixed] += beam.robot.fixed_stiffness * (q[fixed] - beam.X0[fixed])
    scale = np.abs(beam.linearize(_deformed(beam)).f - g).max()
    assert np.abs(f).max() <= 1e-8 * scale


def test_tangent_is_the_jacobian_up_to_the_rotation_term(beam):
    q = beam.static_equilibrium(u=np.array([30.0]))
    K = beam.linearize(q).K
    rng = np.random.default_rng(3)
    dq = rng.standard_normal(beam.n_dof) * 1e-4
    dq[(3 * beam.robot.fixed_nodes[:, None] + np.arange(3)).ravel()] = 0.0
    df = beam.forces(q + dq) - beam.forces(q - dq)
    rel = np.linalg.norm(df + 2 * (K @ dq)) / np.linalg.norm(2 * (K @ dq))
    # docs/fem.md: close to, but not exactly, the Jacobian (no geometric term)
    assert 1e-6 < rel < 0.05


def test_step_is_linearised_backward_euler(beam):
    rng = np.random.default_rng(1)
    q = _deformed(beam, amplitude=0.5)
    v = rng.standard_normal(beam.n_dof)
    u = np.array([40.0])
    q1, v1 = beam.step(q, v, u)
    h, a, b = beam.dt, beam.robot.rayleigh_mass, beam.robot.rayleigh_stiffness
    lin = beam.linearize(q)
    A = (1 + h * a) * lin.M + h * (h + b) * lin.K
    rhs = h * (lin.f - a * (lin.M @ v) - (h + b) * (lin.K @ v) + lin.H @ u)
    dv = sp.linalg.spsolve(A.tocsc(), rhs)
    assert np.linalg.norm(v1 - (v + dv)) <= 1e-9 * np.linalg.norm(dv)
    assert np.allclose(q1, q + h * v1, rtol=0, atol=1e-12)
    # negative tension acts as zero
    q2, v2 = FEM(beam.robot).step(q, v, np.array([-40.0]))
    q3, v3 = FEM(beam.robot).step(q, v, np.array([0.0]))
    assert np.array_equal(q2, q3) and np.array_equal(v2, v3)


def test_input_matrix_and_cable_force(beam):
    q = _deformed(beam, amplitude=0.5)
    H = beam.input_matrix(q)
    c = beam.robot.cables[0]
    p = (c.weights[:, None] * q.reshape(-1, 3)[c.nodes]).sum(axis=0)
    d = (c.pull_point - p) / np.linalg.norm(c.pull_point - p)
    col = H[:, 0].reshape(-1, 3)
    assert np.allclose(col[c.nodes], c.weights[:, None] * d, atol=1e-15)
    assert np.allclose(col.sum(axis=0), d)
    assert np.allclose(beam.cable_force(q, np.array([7.0])), 7.0 * H[:, 0])
    lin = beam.linearize(q)
    assert np.allclose(lin.D.toarray(), (0.1 * lin.M + 0.05 * lin.K).toarray())
    assert np.allclose(lin.M.diagonal(), 0.05 / beam.n_nodes)


def test_static_equilibrium_balances_the_load(beam):
    u = np.array([25.0])
    q = beam.static_equilibrium(u)
    r = beam.forces(q) + beam.cable_force(q, u)
    free = np.setdiff1d(np.arange(beam.n_dof),
                        (3 * beam.robot.fixed_nodes[:, None] + np.arange(3)).ravel())
    assert np.linalg.norm(r[free]) <= 1e-8 * (0.05 * 9810 + 25)
    # a dynamic run with damping settles on the same state
    model = FEM(beam.robot)
    Q, _ = model.simulate(np.tile(u, (600, 1)), q0=q, v0=np.zeros(beam.n_dof))
    assert np.abs(Q[-1] - q).max() < 1e-9


def test_pickled_model_rebuilds(beam):
    import pickle

    clone = pickle.loads(pickle.dumps(beam))
    q, v = beam.X0.copy(), np.zeros(beam.n_dof)
    assert np.array_equal(clone.step(q, v, np.array([10.0]))[1],
                          FEM(beam.robot).step(q, v, np.array([10.0]))[1])
    assert len(pickle.dumps(beam)) < 10 * beam.robot.points.nbytes + 200_000


def test_divergence_stops_with_step_and_time(beam):
    model = FEM(beam.robot, divergence_mm=5.0)
    u = np.zeros((50, 1))
    u[10:] = 1e6
    with pytest.raises(SimulationDiverged) as info:
        model.simulate(u)
    assert 10 <= info.value.step < 50
    assert info.value.time == pytest.approx(info.value.step * beam.dt)
    assert "divergence bound" in str(info.value)
    with pytest.raises(SimulationDiverged, match="non-finite"):
        model.step(np.full(beam.n_dof, np.nan), np.zeros(beam.n_dof), np.zeros(1))


def test_cantilever_converges_to_euler_bernoulli(tmp_path):
    """Tip deflection under its own (small) weight against beam theory for the same loads.

    Euler–Bernoulli deflection at the tip of point loads P_i at distances a_i from the clamp
    is Σ P_i a_i² (3L − a_i) / (6EI); with the lumped mass these loads are exact, so what is
    left is discretisation error (linear tets are stiff in bending: error ~ h²).
    """
    L, W, H, E = 100.0, 5.0, 5.0, 1000.0
    g = 0.1
    ratios = []
    for nx, n in [(10, 1), (20, 2), (40, 4), (80, 8)]:
        p, t = beam_mesh(L, W, H, nx, n, n)
        path = tmp_path / f"beam{nx}.vtu"
        meshio.write(path, meshio.Mesh(p, [("tetra", t)]))
        model = FEM(load_robot(beam_table(str(path), young_modulus=E, gravity=[0, 0, -g])))
        q = model.static_equilibrium()
        x = model.robot.points
        tip = np.isclose(x[:, 0], L)
        deflection = (q - model.X0).reshape(-1, 3)[tip, 2].mean()
        a = x[:, 0]
        beam_theory = -(model.mass * g * a**2 * (3 * L - a) / (6 * E * W * H**3 / 12)).sum()
        ratios.append(deflection / beam_theory)
    err = 1.0 - np.array(ratios)
    assert (err > 0).all()                                  # FEM is stiffer
    assert (np.diff(err) < 0).all()                         # and converges monotonically
    rates = err[:-1] / err[1:]
    assert (np.diff(rates) > 0).all() and rates[-1] > 2.5   # towards second order
    assert err[-1] < 0.12
    richardson = ratios[-1] + (ratios[-1] - ratios[-2]) / 3
    assert abs(richardson - 1.0) < 0.05


def _simulate_in_worker(model: FEM, u: np.ndarray) -> np.ndarray:
    return model.simulate(u)[0]


def test_model_runs_in_a_spawned_worker(beam):
    """What the simulate stage does: ship a FEM to a fresh process (numba cache, pickling)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    u = np.full((5, 1), 15.0)
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        remote = pool.submit(_simulate_in_worker, beam, u).result(timeout=120)
    assert np.array_equal(remote, FEM(beam.robot).simulate(u)[0])
