"""``softrom draw``: the picture and the VTU file of a config's robot."""

from __future__ import annotations

import json

import meshio
import numpy as np
from click.testing import CliRunner
from softrom.pipeline.cli import main
from softrom.pipeline.commands.draw import actuator_geometry, boundary_faces, robot_vtu
from softrom.pipeline.config import load_config


def test_boundary_faces_of_a_cube_of_six_tets():
    # The Kuhn split of the unit cube: 6 tets around the diagonal 0-7, 12 outer triangles.
    corners = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float)
    tets = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7],
                     [0, 4, 6, 7]])
    faces = boundary_faces(tets)
    assert faces.shape == (12, 3)
    # Every outer triangle lies in a face of the cube: one coordinate constant at 0 or 1.
    tri = corners[faces]
    assert all(np.any(np.ptp(t, axis=0) == 0) for t in tri)
    # ... and their areas add up to the cube's surface.
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert np.isclose(area.sum(), 6.0)


def test_cable_paths_at_rest_are_the_configured_points():
    robot = load_config("tiny").robot
    cables, _ = actuator_geometry(robot)
    for cable, (name, path) in zip(robot.cables, cables, strict=True):
        assert name == cable.name
        np.testing.assert_allclose(path[-len(cable.points):], cable.points, atol=1e-9)
        if cable.pull_point is not None:
            np.testing.assert_array_equal(path[0], cable.pull_point)
    # A rigid shift of the body moves the points tied to it by the same shift.
    moved, _ = actuator_geometry(robot, (robot.points + [1.0, -2.0, 3.0]).ravel())
    for cable, (_, path) in zip(robot.cables, moved, strict=True):
        np.testing.assert_allclose(path[-len(cable.points):], cable.points + [1.0, -2.0, 3.0],
                                   atol=1e-9)


def test_draw_writes_a_png_and_a_vtu_with_every_part(tmp_path):
    png, vtu = tmp_path / "tiny.png", tmp_path / "tiny.vtu"
    result = CliRunner().invoke(main, ["draw", "--config", "tiny", "--png", str(png),
                                       "--vtu", str(vtu), "--json"])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    robot = load_config("tiny").robot
    mesh = meshio.read(vtu)
    # VTU keeps one block per cell type; the part numbers tell the cables apart.
    assert [block.type for block in mesh.cells] == ["tetra", "line"]
    assert mesh.cells[0].data.shape == robot.tets.shape
    lines = np.asarray(mesh.cell_data["part"][1])
    assert np.bincount(lines).tolist()[1:] == [len(c.points) - (c.pull_point is None)
                                               for c in robot.cables]
    assert json.loads(result.stdout)["parts"] == ["body"] + [f"cable {c.name}"
                                                             for c in robot.cables]
    assert not list(tmp_path.glob("*.tmp*"))


def test_vtu_of_a_deformed_state_carries_the_cables_along():
    robot = load_config("tiny").robot
    q = robot.points * [1.0, 1.0, 1.1]
    mesh = robot_vtu(robot, q.ravel())
    n = robot.points.shape[0]
    np.testing.assert_allclose(mesh.points[:n], q)
    first = robot.cables[0]
    start = n + (first.pull_point is not None)
    np.testing.assert_allclose(mesh.points[start:start + len(first.points)],
                               first.points * [1.0, 1.0, 1.1], atol=1e-9)
