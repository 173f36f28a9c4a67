"""softrom.fem against SOFA's recorded output of the paper (../shared/data/sofa)."""

from __future__ import annotations

import numpy as np
import pytest
from femtest_helpers import sofa_file
from softrom.fem import FEM

# docs/fem.md: SOFA's choice of tet and barycentric weights for the Diamond's four cables
SOFA_CABLES = {
    "A": (3826, [1237, 1445, 483, 444], [0.4102983, -0.1703199, 0.7072538, 0.0527679]),
    "B": (1775, [527, 729, 386, 189], [0.0345978, 0.6807292, -0.0458234, 0.3304964]),
    "C": (2736, [339, 726, 1380, 338], [0.0960971, 0.6353913, 0.2912497, -0.0227381]),
    "D": (232, [603, 671, 430, 139], [0.1542209, -0.0369431, 0.3101114, 0.5726108]),
}


def test_scene_matches_sofa(paper_robot):
    r = paper_robot
    assert r.n_nodes == 1628 and len(r.tets) == 4147
    assert len(r.fixed_nodes) == 58
    assert r.total_mass / r.n_nodes == 3.0712530712530713e-4
    # SOFA's recorded initial end-effector position, bit for bit (decimal float32 reading)
    z0 = np.load(sofa_file("rompc_sim.npz"))["z"][0, 3:]
    assert np.array_equal(r.points[1354], z0)
    for cable in r.cables:
        tet, nodes, weights = SOFA_CABLES[cable.name]
        assert cable.tet == tet
        assert cable.nodes.tolist() == nodes
        assert np.abs(cable.weights - weights).max() < 6e-8       # table printed to 7 digits
        assert cable.weights.sum() == pytest.approx(1.0, abs=1e-14)


#: All three recorded runs apply no tension before step 200 (the controllers start at
#: t = 2 s) and record identical states up to there, so that prefix is simulated once.
PREFIX = 200


@pytest.fixture(scope="module")
def gravity_prefix(paper_robot):
    """Node 1354 over the first 200 gravity-only steps, and the full state at step 200."""
    model = FEM(paper_robot)
    last = {}

    def keep(k, q, v):
        if k == PREFIX:
            last["q"], last["v"] = q.copy(), v.copy()

    Q, V = model.simulate(np.zeros((PREFIX, 4)), nodes=[1354], callback=keep)
    return Q[:, 0], V[:, 0], last["q"], last["v"]


def test_gravity_only_end_effector_at_two_seconds(gravity_prefix):
    """docs/fem.md: node 1354 at t = 2.00 s is (−5.61416614, 1.48867085, 114.99146841)."""
    Q, _, _, _ = gravity_prefix
    assert np.abs(Q[PREFIX] - [-5.61416614, 1.48867085, 114.99146841]).max() < 1e-8


@pytest.mark.parametrize("name", ["rompc_sim", "scp_sim", "koopman_sim"])
def test_replay_reproduces_sofa(paper_robot, gravity_prefix, name):
    data = np.load(sofa_file(f"{name}.npz"))
    u, z = data["u"], data["z"]
    assert not u[:PREFIX].any()
    Q0, V0, q, v = gravity_prefix
    model = FEM(paper_robot)
    Q, V = model.simulate(u[PREFIX:-1], q0=q, v0=v, nodes=[1354])
    pos = np.concatenate([Q0, Q[1:, 0]])
    vel = np.concatenate([V0, V[1:, 0]])
    assert pos.shape == (len(z), 3)
    pos_err = np.abs(pos - z[:, 3:]).max()
    vel_err = np.abs(vel - z[:, :3]).max()
    # docs/fem.md: 1e-5 mm / 1e-4 mm/s are generous; this implementation reaches ~1e-11 / 1e-9
    assert pos_err < 1e-5, pos_err
    assert vel_err < 1e-4, vel_err
    assert pos_err < 1e-9 and vel_err < 1e-7
    # the reuse solver factorised far fewer matrices than it solved
    assert model._solver.stats["factorizations"] < 0.3 * (len(u) - PREFIX)


def test_reduced_linearisation_matches_sofa(paper_fem):
    """Uᵀ K U, Uᵀ D U, Uᵀ M U, Uᵀ H at the gravity equilibrium vs SOFA's, paper basis."""
    ref = np.load(sofa_file("equilibrium_linearization.npz"))
    basis = np.load(sofa_file("pod_basis.npz"))
    U, q_ref = basis["U"], basis["q_ref"]
    q = paper_fem.static_equilibrium()
    # SOFA's point is this equilibrium: its reduced coordinates agree to 1e-6 mm
    assert np.abs(U.T @ (q - q_ref) - ref["q"]).max() < 1e-5
    lin = paper_fem.linearize(q)

    def rel(a, b):
        return np.linalg.norm(a - b) / np.linalg.norm(b)

    assert rel(U.T @ (lin.K @ U), ref["K"]) < 1e-8          # reached: 6.9e-10
    assert rel(U.T @ (lin.D @ U), ref["D"]) < 1e-8
    assert rel(U.T @ (lin.M @ U), ref["M"]) < 1e-12
    assert rel(U.T @ lin.H, ref["H"]) < 1e-5                 # reached: 6.1e-7
    # equilibrium: reduced force is ~0 in both (SOFA's |f| is 8e-6 mN)
    assert np.linalg.norm(U.T @ lin.f) < 1e-4
    # SOFA's projected state q_ref + U q is *not* its linearisation point: K there is off
    # by ~7e-5
    off = paper_fem.linearize(q_ref + U @ ref["q"])
    assert rel(U.T @ (off.K @ U), ref["K"]) > 1e-6


def test_diamond_force_vanishes_at_rest_and_under_rigid_motion(paper_fem):
    from softrom.fem.mesh import rotation_matrix

    model = paper_fem
    gravity = np.tile(model.mass * model.robot.gravity, model.n_nodes)
    assert np.abs(model.forces(model.X0) - gravity).max() == 0.0
    x = model.X0.reshape(-1, 3) @ rotation_matrix([31.0, 12.0, -75.0]).T + [3.0, -8.0, 20.0]
    q = x.ravel()
    fixed = (3 * model.robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    elastic = model.forces(q) - gravity
    elastic[fixed] += model.robot.fixed_stiffness * (q[fixed] - model.X0[fixed])
    # against the elastic force of the sagged robot (~gravity-sized)
    sag = model.static_equilibrium()
    scale = np.abs(model.forces(sag) - gravity).max()
    assert np.abs(elastic).max() <= 1e-8 * scale
