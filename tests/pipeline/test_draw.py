"""``softrom draw``: the picture and the VTU file of a config's robot."""

from __future__ import annotations

import io
import json
import warnings
from types import SimpleNamespace

import meshio
import numpy as np
import pytest
from click.testing import CliRunner
from matplotlib.colors import to_rgb
from matplotlib.lines import Line2D
from softrom.pipeline.cli import main
from softrom.pipeline.commands.draw import (
    BODY_COLOUR,
    FIXED_COLOUR,
    TIP_COLOUR,
    _tint,
    actuator_geometry,
    boundary_faces,
    legend_entries,
    part_colours,
    robot_figure,
    robot_vtu,
    view_grid,
)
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


#: A generated pneumatic finger with a cable, its cavity and a stiff layer of its own.
THREE_PARTS = """
[robot]
name = "finger3"
generator = "pneufinger"
young_modulus = 500.0
poisson_ratio = 0.3
total_mass = 0.03
dt = 0.01

[robot.generator_options]
resolution = 4.5

[[robot.cables]]
name = "tendon"
attachment = [-78.0, 2.0, 0.0]
pull_point = [0.0, 2.0, 0.0]
max_tension = 500.0

[[robot.materials]]
name = "tip_pad"
box = [-81.0, -1.0, -9.0, -70.0, 21.0, 9.0]
young_modulus = 2000.0
"""


@pytest.fixture(scope="module")
def three_parts(tmp_path_factory):
    path = tmp_path_factory.mktemp("draw") / "finger3.toml"
    path.write_text(THREE_PARTS)
    return path


@pytest.fixture(scope="module")
def robot3(three_parts):
    return load_config(three_parts).robot


def _handle_colour(handle):
    # Lines carry their colour; patches their edge (a layer's face is a lighter tint).
    colour = handle.get_color() if isinstance(handle, Line2D) else handle.get_edgecolor()
    return to_rgb(colour)


def test_legend_names_every_part_once_in_distinct_colours(robot3):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = robot_figure(robot3, "finger3")
        fig.savefig(io.BytesIO(), format="png")
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels == ["body", f"{len(robot3.fixed_nodes)} fixed nodes",
                      f"end effector (node {robot3.end_effector})", "cable tendon", "cavity",
                      "stiff layer tip_pad"]
    colours = [_handle_colour(h) for h in legend.legend_handles]
    assert len(set(colours)) == 6
    assert colours == [c for _, c in legend_entries(robot3)]
    # The top view draws each part in its legend colour.
    top = fig.axes[1]
    body, tendon, cavity, layer = colours[0], colours[3], colours[4], colours[5]
    assert tendon in {to_rgb(line.get_color()) for line in top.lines}
    edge_colours = {to_rgb(c.get_edgecolor()[0]) for c in top.collections
                    if len(c.get_edgecolor())}
    assert {body, cavity} <= edge_colours
    assert any(np.allclose(c.get_facecolor()[0][:3], _tint(layer)) for c in top.collections
               if len(c.get_facecolor()))
    assert fig.get_suptitle() == (f"finger3: {robot3.points.shape[0]} nodes, "
                                  f"{len(robot3.tets)} tets, 1 cable, 1 cavity, 1 stiff layer")


def test_every_view_is_fitted_to_the_robot_with_equal_scales(robot3):
    fig = robot_figure(robot3, "finger3")
    lo, hi = robot3.points.min(axis=0), robot3.points.max(axis=0)
    pad = 0.04 * (hi - lo).max()
    ax3, *flat = fig.axes[:4]
    for ax, (a, b) in zip(flat, [(0, 1), (0, 2), (1, 2)], strict=True):
        np.testing.assert_allclose(ax.get_xlim(), (lo[a] - pad, hi[a] + pad))
        np.testing.assert_allclose(ax.get_ylim(), (lo[b] - pad, hi[b] + pad))
        assert ax.get_aspect() == 1.0
    np.testing.assert_allclose([ax3.get_xlim(), ax3.get_ylim(), ax3.get_zlim()],
                               np.c_[lo - pad, hi + pad])
    box = ax3.get_box_aspect()
    np.testing.assert_allclose(box / box.max(), (hi - lo + 2 * pad) / (hi - lo + 2 * pad).max())


def test_the_views_are_laid_out_to_draw_the_robot_largest():
    assert view_grid(np.array([26.0, 26.0, 200.0]), (11.0, 9.0)) == (1, 4)    # the Trunk
    assert view_grid(np.array([115.0, 30.0, 20.0]), (11.0, 9.0)) == (4, 1)    # the PneuNet
    assert view_grid(np.array([195.0, 195.0, 162.0]), (11.0, 9.0)) == (2, 2)  # the Diamond


def test_labels_say_each_name_once_and_count_in_words():
    robot = SimpleNamespace(
        cables=[SimpleNamespace(name="cable"), SimpleNamespace(name="A")],
        cavities=[SimpleNamespace(name="chamber")],
        materials=[SimpleNamespace(name="stiff_layer")], fixed_nodes=[3], end_effector=7)
    assert [label for label, _ in legend_entries(robot)] == [
        "body", "1 fixed node", "end effector (node 7)", "cable", "cable A",
        "cavity chamber", "stiff_layer"]
    fig = robot_figure(load_config("tiny").robot, "tiny")
    assert fig.get_suptitle().endswith(" tets, 4 cables")


def test_part_colours_stay_distinct_beyond_the_palette():
    colours = part_colours(40)
    assert len(set(colours)) == 40
    assert not {to_rgb(c) for c in (BODY_COLOUR, FIXED_COLOUR, TIP_COLOUR)} & set(colours)


def test_draw_prints_no_warnings(tmp_path, three_parts):
    result = CliRunner().invoke(main, ["draw", "--config", str(three_parts), "--png",
                                       str(tmp_path / "f.png"), "--json"])
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    assert json.loads(result.stdout)["parts"] == ["body", "cable tendon", "cavity cavity"]
