"""Routed (sliding) cables: force, input matrix, length and its rate (docs/fem.md §7)."""

from __future__ import annotations

import tomllib

import meshio
import numpy as np
import pytest
from femtest_helpers import REPO, beam_mesh, beam_table
from softrom.bench.fem import solve_accuracy
from softrom.core.robot_table import load_robot
from softrom.fem import FEM, RobotConfigError

#: A zig-zag path along the 100 × 6 × 5 beam: points off the centre line so that no two
#: segments are collinear, the last one 0.4 mm outside the tip face (extrapolated weights).
ROUTE = [[4.0, 1.5, 1.0], [18.0, 1.2, -1.1], [33.0, 1.7, 1.4], [51.0, 0.9, -0.8],
         [67.0, 1.4, 1.6], [84.0, 1.1, -1.2], [100.4, 1.3, 0.9]]
PULL = [-20.0, 1.5, 1.0]


@pytest.fixture(scope="module")
def beam_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("cables") / "beam.vtu"
    p, t = beam_mesh(100.0, 6.0, 5.0, 12, 2, 2)
    meshio.write(path, meshio.Mesh(p, [("tetra", t)]))
    return str(path)


def _robot(path: str, cables: list[dict], **overrides):
    return load_robot(beam_table(path, cables=cables, **overrides))


@pytest.fixture(scope="module")
def routed(beam_path):
    """Three cables: routed with a pull point, routed without, and a single-point one."""
    cables = [
        {"name": "pulled", "points": ROUTE, "pull_point": PULL, "max_tension": 100.0},
        {"name": "free", "points": ROUTE[::-1][:5], "max_tension": 100.0},
        {"name": "tip", "attachment": [100.0, 0.0, 0.0], "pull_point": [100.0, 0.0, -1e3],
         "max_tension": 100.0},
    ]
    return FEM(_robot(beam_path, cables))


def _deformed(model: FEM, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = model.X0.reshape(-1, 3)
    # a bend (large rotations) plus random strain
    bend = np.column_stack([-0.2 * x[:, 0] ** 2 / 100, 0.3 * x[:, 0] ** 2 / 100,
                            -0.5 * x[:, 0] ** 2 / 100])
    return (x + bend + 0.3 * rng.standard_normal(x.shape)).ravel()


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a)


def reference_rows(cable, x: np.ndarray) -> np.ndarray:
    """The row J of SoftRobots' sliding cable (docs/fem.md), point by point, (n, 3)."""
    p = [w @ x[nodes] for w, nodes in zip(cable.point_weights, cable.point_nodes, strict=True)]
    n = len(p)
    J = np.zeros((n, 3))
    for i in range(n):
        if i > 0:
            J[i] += _unit(p[i - 1] - p[i])
        elif cable.pull_point is not None:
            J[i] += _unit(cable.pull_point - p[i])
        if i < n - 1:
            J[i] += _unit(p[i + 1] - p[i])
    return J


def reference_input_matrix(model: FEM, q: np.ndarray) -> np.ndarray:
    x = q.reshape(-1, 3)
    H = np.zeros((model.n_nodes, 3, model.n_inputs))
    for k, cable in enumerate(model.robot.cables):
        for J, w, nodes in zip(reference_rows(cable, x), cable.point_weights,
                               cable.point_nodes, strict=True):
            for j in range(4):
                H[nodes[j], :, k] += w[j] * J
    return H.reshape(model.n_dof, model.n_inputs)


def test_robot_ties_every_point_to_the_mesh(routed):
    c = routed.robot.cables[0]
    assert c.n_points == 7 and c.points.shape == (7, 3)
    assert c.point_nodes.shape == (7, 4) and c.point_weights.shape == (7, 4)
    assert np.allclose(c.point_weights.sum(axis=1), 1.0, atol=1e-14)
    # every point is reproduced by its weights; the outside one has a negative weight
    x = routed.robot.points
    assert np.abs(np.einsum("kj,kjd->kd", c.point_weights, x[c.point_nodes]) - ROUTE
                  ).max() < 1e-12
    assert c.point_weights[-1].min() < 0 and c.point_weights[:-1].min() >= -1e-12
    # the single-point attributes describe the first point
    assert np.array_equal(c.attachment, ROUTE[0]) and c.tet == c.point_tets[0]
    assert np.array_equal(c.nodes, c.point_nodes[0]) and np.array_equal(c.weights,
                                                                         c.point_weights[0])
    assert routed.robot.cables[1].pull_point is None


def test_input_matrix_is_the_table_row_and_minus_the_length_gradient(routed):
    q = _deformed(routed)
    H = routed.input_matrix(q)
    assert np.abs(H - reference_input_matrix(routed, q)).max() <= 1e-14
    # −∂L/∂q by central differences, on every dof the cables touch
    dofs = np.unique((3 * np.concatenate([c.point_nodes.ravel() for c in routed.robot.cables]
                                         )[:, None] + np.arange(3)).ravel())
    h = 1e-4
    grad = np.zeros((routed.n_dof, routed.n_inputs))
    for i in dofs:
        e = np.zeros(routed.n_dof)
        e[i] = h
        grad[i] = (routed.cable_lengths(q + e) - routed.cable_lengths(q - e)) / (2 * h)
    for k in range(routed.n_inputs):
        err = np.linalg.norm(H[:, k] + grad[:, k]) / np.linalg.norm(H[:, k])
        assert err <= 1e-6, (routed.robot.cables[k].name, err)
    # the routed cable's row carries no net force without a pull point (internal tension)
    assert np.abs(H[:, 1].reshape(-1, 3).sum(axis=0)).max() < 1e-13
    # u ≥ 0: the force is H u, for any mix of cables; negative tensions act as zero
    u = np.array([30.0, 12.0, 7.0])
    assert np.allclose(routed.cable_force(q, u), H @ u, rtol=0, atol=1e-12)
    assert np.array_equal(routed.cable_force(q, [30.0, -5.0, 7.0]),
                          routed.cable_force(q, [30.0, 0.0, 7.0]))


def test_cable_lengths_and_their_rates(routed):
    x0 = routed.robot.points
    L = routed.cable_lengths(routed.X0)
    route = np.array(ROUTE)
    legs = np.linalg.norm(np.diff(route, axis=0), axis=1)
    assert L[0] == pytest.approx(np.linalg.norm(route[0] - PULL) + legs.sum(), rel=1e-13)
    assert L[1] == pytest.approx(legs[::-1][:4].sum(), rel=1e-13)
    tip = routed.robot.cables[2]
    assert L[2] == pytest.approx(np.linalg.norm(tip.weights @ x0[tip.nodes] - tip.pull_point))
    q = _deformed(routed, seed=4)
    v = np.random.default_rng(5).standard_normal(routed.n_dof) * 50.0
    rate = routed.cable_length_rates(q, v)
    assert np.allclose(rate, -routed.input_matrix(q).T @ v, rtol=1e-13, atol=1e-12)
    eps = 1e-6
    fd = (routed.cable_lengths(q + eps * v) - routed.cable_lengths(q - eps * v)) / (2 * eps)
    assert np.abs(rate - fd).max() <= 1e-6 * np.abs(rate).max()


def test_one_routed_point_is_the_single_point_cable_bit_for_bit(beam_path):
    single = {"name": "tip", "attachment": [100.0, 0.3, 0.2], "pull_point": [100.0, 0.0, -1e6],
              "max_tension": 100.0}
    one = {"name": "tip", "points": [single["attachment"]], "pull_point": single["pull_point"],
           "max_tension": 100.0}
    a = FEM(_robot(beam_path, [single], young_modulus=5000.0))
    b = FEM(_robot(beam_path, [one], young_modulus=5000.0))
    assert a.robot.digest == b.robot.digest      # the same robot, however it is written
    q = _deformed(a)
    assert np.array_equal(a.cable_force(q, [40.0]), b.cable_force(q, [40.0]))
    assert np.array_equal(a.input_matrix(q), b.input_matrix(q))
    u = np.zeros((80, 1))
    u[10:] = np.linspace(0.0, 60.0, 70)[:, None]
    Qa, Va = a.simulate(u)
    Qb, Vb = b.simulate(u)
    assert np.array_equal(Qa, Qb) and np.array_equal(Va, Vb)
    assert np.abs(Qa[-1] - a.X0).max() > 5.0          # it did move


class _PreviousCableForce(FEM):
    """The single-point cable force as written before routed cables, operation for operation."""

    def cable_force(self, q, u):
        nodes = np.array([c.nodes for c in self.robot.cables], dtype=np.int64)
        weights = np.array([c.weights for c in self.robot.cables])
        pull = np.array([c.pull_point for c in self.robot.cables]).reshape(-1, 3)
        x = q.reshape(-1, 3)
        p = np.einsum("kj,kjd->kd", weights, x[nodes])
        d = pull - p
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        up = np.maximum(np.asarray(u, dtype=np.float64), 0.0)
        out = np.zeros((self.n_nodes, 3))
        np.add.at(out, nodes.ravel(),
                  ((weights * up[:, None])[:, :, None] * d[:, None, :]).reshape(-1, 3))
        return out.ravel()


def test_diamond_like_robot_is_bit_identical_in_both_forms():
    table = tomllib.loads((REPO / "pipeline" / "configs" / "tiny.toml").read_text())["robot"]
    robot = load_robot(table)
    routed_cables = [{"name": c.name, "points": [c.attachment.tolist()],
                      "pull_point": c.pull_point.tolist(), "max_tension": c.max_tension}
                     for c in robot.cables]
    as_points = load_robot({**table, "cables": routed_cables})
    u = np.zeros((60, 4))
    u[5:] = np.linspace(0.0, 1.0, 55)[:, None] * [3000.0, 0.0, 1500.0, 600.0]
    Q, V = FEM(robot).simulate(u)
    Qp, Vp = FEM(as_points).simulate(u)
    Qr, Vr = _PreviousCableForce(robot).simulate(u)
    assert np.array_equal(Q, Qp) and np.array_equal(V, Vp)
    assert np.array_equal(Q, Qr) and np.array_equal(V, Vr)
    assert np.abs(Q[-1] - Q[5]).max() > 0.5


def test_routed_steps_solve_to_the_direct_solution(beam_path):
    robot = _robot(beam_path, [
        {"name": "pulled", "points": ROUTE, "pull_point": PULL, "max_tension": 100.0},
        {"name": "free", "points": ROUTE[::-1][:5], "max_tension": 100.0}],
        young_modulus=5000.0)
    u = np.zeros((200, 2))
    u[10:110, 0] = 60.0
    u[60:, 1] = np.linspace(0.0, 80.0, 140)
    assert solve_accuracy(robot, u) <= 1e-9
    Q, _ = FEM(robot).simulate(u)
    assert np.abs(Q[-1] - robot.points.ravel()).max() > 1.0


def _error(path: str, cable: dict) -> RobotConfigError:
    good = {"name": "A", "attachment": [100.0, 0.0, 0.0], "pull_point": [0.0, 0.0, 0.0],
            "max_tension": 1.0}
    with pytest.raises(RobotConfigError) as info:
        _robot(path, [good, good | {"name": "B"}, cable])
    return info.value


def test_bad_routed_cables_name_the_key(beam_path):
    base = {"name": "C", "points": ROUTE, "max_tension": 1.0}
    err = _error(beam_path, base | {"attachment": [1.0, 0.0, 0.0]})
    assert err.key == "robot.cables[2].points" and "not both" in str(err)
    err = _error(beam_path, {"name": "C", "max_tension": 1.0})
    assert err.key == "robot.cables[2].attachment" and "points" in str(err)
    err = _error(beam_path, base | {"points": []})
    assert err.key == "robot.cables[2].points" and "at least 1 items, got 0" in str(err)
    far = [*ROUTE[:5], [50.0, 0.0, 40.0], *ROUTE[5:]]
    err = _error(beam_path, base | {"points": far})
    assert err.key == "robot.cables[2].points[5]" and "cable_max_distance" in str(err)
    err = _error(beam_path, base | {"points": [ROUTE[0], [1.0, 2.0]]})
    assert err.key == "robot.cables[2].points[1]"
    err = _error(beam_path, base | {"points": [ROUTE[0], ROUTE[1], ROUTE[1]]})
    assert err.key == "robot.cables[2].points[2]" and "coincides" in str(err)
    err = _error(beam_path, base | {"points": [ROUTE[0]]})
    assert err.key == "robot.cables[2].pull_point" and "single point" in str(err)
    err = _error(beam_path, base | {"pull_point": ROUTE[0]})
    assert err.key == "robot.cables[2].pull_point" and "coincides" in str(err)
    err = _error(beam_path, base | {"points": "along the top"})
    assert err.key == "robot.cables[2].points"
