"""SoftRobots' Trunk and Finger scenes as SoftRobots defines them; skip without the meshes.

The mirrored quantity of the Trunk: the trajectory of the tip node 51 over 1 s, as its
displacement from the gravity-only run, under 300 mN in cableL0 (at +y) and in cableL2
(at −y), mirrored about the plane y = 0 (y → −y).
"""

from __future__ import annotations

import math

import meshio
import numpy as np
import pytest
from femtest_helpers import trunk_cable_points
from softrom.core.robot_table import load_robot
from softrom.fem import FEM

TIP = 51
MIRROR = np.diag([1.0, -1.0, 1.0])
STEPS = 100                         # 1 s
TENSION = 300.0                     # mN

#: cableL2 is the mirror image of cableL0 rotated about z by 2 · 1.57 − π rad (all points
#: but the first, which the scene gives unrotated).
DELTA = 2 * 1.57 - math.pi


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_trunk_scene(trunk_table):
    robot = load_robot(trunk_table)
    assert robot.n_nodes == 709 and len(robot.tets) == 1972
    assert len(robot.fixed_nodes) == 86
    assert robot.points[robot.fixed_nodes][:, 2].max() <= 20.0
    assert np.abs(robot.points[TIP] - [5.0, 0.0, 195.0]).max() < 1e-12
    assert (robot.young_modulus, robot.poisson_ratio, robot.total_mass) == (450.0, 0.45, 0.042)
    assert (robot.rayleigh_mass, robot.rayleigh_stiffness, robot.dt) == (0.1, 0.1, 0.01)
    assert robot.gravity.tolist() == [0.0, 0.0, 9810.0]
    # the config holds the scene's construction, bit for bit, in the scene's order
    expected = trunk_cable_points()
    assert [c.name for c in robot.cables] == list(expected)
    for cable in robot.cables:
        assert np.array_equal(cable.points, expected[cable.name])
        assert cable.pull_point is None and cable.max_tension == 800.0
    assert [c.n_points for c in robot.cables] == [21] * 4 + [10] * 4
    # several points lie just outside every tet (docs: tied to the nearest centroid)
    outside = sum(int((c.point_weights.min(axis=1) < -1e-12).sum()) for c in robot.cables)
    assert outside > 0
    lengths = FEM(robot).cable_lengths(robot.points.ravel())
    assert lengths[:4] == pytest.approx(184.569, abs=1e-3)
    assert lengths[4:] == pytest.approx(91.031, abs=1e-3)


@pytest.fixture(scope="module")
def trunk_runs(trunk_table, tmp_path_factory):
    """Tip trajectories (STEPS + 1, 3) of the runs the symmetry tests compare."""
    cables = trunk_table["cables"]
    l0 = cables[0]
    # cableL0 mirrored about y = 0: the cable at exactly π rad (its first point is L2's)
    mirrored_l0 = {**l0, "name": "mirrorL0", "points": (np.array(l0["points"]) @ MIRROR).tolist()}
    robot = load_robot({**trunk_table, "cables": [*cables, mirrored_l0]})
    # The Trunk mirrored as a whole: points y → −y, and nodes a, b of every tet swapped so that
    # it stays positively oriented (the corotational frame of (b, a, c, d) gives the same
    # rotation as that of (a, b, c, d)).
    path = tmp_path_factory.mktemp("trunk") / "mirrored.vtu"
    meshio.write(path, meshio.Mesh(robot.points @ MIRROR, [("tetra", robot.tets[:, [1, 0, 2, 3]])]))
    twin = load_robot({**trunk_table, "mesh": str(path), "cables": [mirrored_l0]})
    assert np.array_equal(twin.points, robot.points @ MIRROR)

    def run(model: FEM, column: int | None) -> np.ndarray:
        u = np.zeros((STEPS, model.n_inputs))
        if column is not None:
            u[:, column] = TENSION
        return model.simulate(u, nodes=[TIP])[0][:, 0]

    model = FEM(robot)
    gravity, l0 = run(model, None), run(model, 0)
    return {"L0": l0 - gravity, "L2": run(model, 2) - gravity, "pi": run(model, 8) - gravity,
            "L0 total": l0, "twin total": run(FEM(twin), 0), "rest": robot.points[TIP]}


def test_trunk_mirrored_twin_is_exactly_mirrored(trunk_runs):
    """Mesh and cable mirrored together: the tip moves mirrored to round-off."""
    a, b = trunk_runs["L0 total"], trunk_runs["twin total"]
    motion = np.abs(a - trunk_runs["rest"]).max()
    assert motion > 30.0                           # the tip swings ~50 mm
    assert np.abs(a - b @ MIRROR).max() <= 1e-6 * motion      # measured: 4e-12


def test_trunk_l0_and_l2_are_mirrored_up_to_the_scene(trunk_runs):
    """cableL0 and cableL2 on the scene's own mesh.

    Two things keep them from mirroring exactly: cableL2 sits at 3.14 rad, not π, and the
    Gmsh mesh is not mirror-symmetric. Against the cable at exactly π on the same mesh,
    cableL2 differs by ~1.5e-3 of the motion, and the prediction that rotates that response
    by 3.14 − π leaves ~1e-4; the mirror image of the cableL0 response differs from the π
    cable's by ~1.5e-2 of the motion, the mesh's asymmetry.
    """
    w0, w2, wpi = trunk_runs["L0"], trunk_runs["L2"], trunk_runs["pi"]
    motion = np.abs(w0).max()
    assert w0[-1, 1] > 30.0 and w2[-1, 1] < -30.0       # towards the pulled side
    rotated = wpi @ _rz(DELTA).T
    angle_effect = np.abs(w2 - wpi).max() / motion
    predicted = np.abs(w2 - rotated).max() / motion
    assert 5e-4 < angle_effect < 5e-3                 # measured: 1.5e-3
    assert predicted < 0.1 * angle_effect             # measured: 9.1e-5
    mesh_effect = np.abs(wpi - w0 @ MIRROR).max() / motion
    assert mesh_effect < 3e-2                         # measured: 1.5e-2
    raw = np.abs(w2 - w0 @ MIRROR).max() / motion
    corrected = np.abs(w2 - w0 @ MIRROR @ _rz(DELTA).T).max() / motion
    assert corrected < raw < 3e-2                     # measured: 1.5e-2 < 1.6e-2


def test_finger_scene(finger_table):
    robot = load_robot(finger_table)
    assert robot.n_nodes == 158 and len(robot.fixed_nodes) == 22
    (cable,) = robot.cables
    assert cable.n_points == 14 and cable.pull_point.tolist() == [0.0, 12.5, 2.5]
    assert cable.point_weights.min() >= -1e-12          # all 14 points are inside the mesh
    # the end effector: of the tip face's nodes (smallest x), the one nearest the scene's
    # fingertip effector point (−103, 7, 7)
    x = robot.points
    face = np.flatnonzero(x[:, 0] == x[:, 0].min())
    assert robot.end_effector == face[np.argmin(np.linalg.norm(x[face] - [-103, 7, 7], axis=1))]
    assert robot.end_effector == 72
    # pulling lifts the sagging tip (a 1-D motion in the x–y plane)
    model = FEM(robot)
    tips = [model.simulate(np.full((150, 1), t), nodes=[72])[0][-1, 0] for t in (0.0, 1500.0)]
    assert tips[0][1] < -20.0 and tips[1][1] > 25.0
    assert abs(tips[1][2] - tips[0][2]) < 1.0
