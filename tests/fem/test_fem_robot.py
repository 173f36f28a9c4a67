"""Robot loading and bad input."""

from __future__ import annotations

import warnings

import meshio
import numpy as np
import pytest
from femtest_helpers import DIAMOND_MESH, PAPER_CONFIG, beam_mesh, beam_table
from softrom.core.robot_table import load_robot
from softrom.fem import FEM, RobotConfigError
from softrom.fem.mesh import float32_decimal, rotation_matrix


@pytest.fixture(scope="module")
def beam_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mesh")
    p, t = beam_mesh(100.0, 6.0, 5.0, 8, 2, 2)
    path = folder / "beam.vtu"
    meshio.write(path, meshio.Mesh(p, [("tetra", t)]))
    return path, p, t


def _write(tmp_path, name, points, cells):
    path = tmp_path / name
    meshio.write(path, meshio.Mesh(points, cells))
    return str(path)


def _error(table, **kw) -> RobotConfigError:
    with pytest.raises(RobotConfigError) as info:
        load_robot(table, **kw)
    return info.value


def test_beam_robot_loads(beam_file):
    path, p, t = beam_file
    robot = load_robot(beam_table(str(path)))
    assert robot.n_nodes == len(p) and np.array_equal(robot.tets, t)
    assert np.array_equal(robot.points, float32_decimal(p))
    assert np.array_equal(robot.fixed_nodes, np.flatnonzero(p[:, 0] == 0.0))
    cable = robot.cables[0]
    assert np.allclose(cable.weights @ robot.points[cable.nodes], [100.0, 0.0, 0.0])
    assert robot.name == "beam" and len(robot.digest) == 64
    # same table → same digest; a changed parameter → another digest
    assert load_robot(beam_table(str(path))).digest == robot.digest
    assert load_robot(beam_table(str(path), young_modulus=51_000.0)).digest != robot.digest


@pytest.mark.parametrize("fmt", ["vtk", "msh", "vtu"])
def test_any_meshio_format(tmp_path, beam_file, fmt):
    _, p, t = beam_file
    path = tmp_path / f"beam.{fmt}"
    kw = {"file_format": "gmsh22", "binary": False} if fmt == "msh" else {}
    # a surface block too: only the tetrahedra count
    tri = t[:, :3]
    meshio.write(path, meshio.Mesh(p, [("triangle", tri), ("tetra", t)]), **kw)
    robot = load_robot(beam_table(str(path)))
    assert np.array_equal(robot.tets, t)
    assert np.array_equal(robot.points, float32_decimal(p))


def test_placement_rotates_then_translates(beam_file):
    path, p, _ = beam_file
    table = beam_table(str(path), rotation_deg=[0.0, 0.0, 90.0], translation=[1.0, 2.0, 3.0],
                       fixed_box=[-100.0, 2 - 1e-6, -100.0, 100.0, 2 + 1e-6, 100.0],
                       cables=[{"name": "tip", "attachment": [1.0, 102.0, 3.0],
                                "pull_point": [1.0, 102.0, -1e6], "max_tension": 10.0}])
    robot = load_robot(table)
    expected = float32_decimal(p) @ rotation_matrix([0, 0, 90]).T + [1.0, 2.0, 3.0]
    assert np.abs(robot.points - expected).max() < 1e-13
    tip = int(np.argmin(np.linalg.norm(p - [100.0, 0.0, 0.0], axis=1)))
    assert np.abs(robot.points[tip] - [1.0, 102.0, 3.0]).max() < 1e-12


def test_relative_mesh_path_and_mesh_override(tmp_path, beam_file):
    path, _, _ = beam_file
    table = beam_table("beam.vtu")
    robot = load_robot(table, base_dir=path.parent)
    assert robot.source == str(path.parent / "beam.vtu")
    other = load_robot(beam_table("missing.vtu"), base_dir=tmp_path, mesh=path)
    assert other.digest == robot.digest


def test_mesh_from_environment(monkeypatch, tmp_path, beam_file):
    path, _, _ = beam_file
    table = beam_table("${SOFTROM_TEST_MESH}")
    monkeypatch.setenv("SOFTROM_TEST_MESH", str(path))
    assert load_robot(table).n_nodes > 0
    monkeypatch.delenv("SOFTROM_TEST_MESH")
    err = _error(table)
    assert err.key == "robot.mesh" and "SOFTROM_TEST_MESH" in str(err) and "--mesh" in str(err)
    fallback = beam_table("${SOFTROM_TEST_MESH:-" + path.name + "}")
    assert load_robot(fallback, base_dir=path.parent).n_nodes > 0
    err = _error(beam_table("${SOFTROM_TEST_MESH:-nowhere.vtu}"), base_dir=tmp_path)
    assert "nowhere.vtu" in str(err)


def test_paper_config_finds_the_shared_mesh():
    import tomllib

    if not DIAMOND_MESH.is_file():
        pytest.skip(f"paper data absent: {DIAMOND_MESH} not found")
    with open(PAPER_CONFIG, "rb") as fh:
        table = tomllib.load(fh)["robot"]
    robot = load_robot(table, base_dir=PAPER_CONFIG.parent)
    assert robot.n_nodes == 1628 and robot.end_effector == 1354
    assert robot.measured_nodes.tolist() == [1354, 726, 139, 1445, 729]
    assert [c.max_tension for c in robot.cables] == [6000.0] * 4


# ------------------------------------------------------------------ bad meshes

def test_mesh_without_tetrahedra(tmp_path, beam_file):
    _, p, t = beam_file
    path = _write(tmp_path, "surface.vtu", p, [("triangle", t[:, :3])])
    err = _error(beam_table(path))
    assert err.key == "robot.mesh" and "no tetrahedra" in str(err) and "surface.vtu" in str(err)


def test_missing_and_unreadable_mesh(tmp_path):
    err = _error(beam_table(str(tmp_path / "none.vtu")))
    assert err.key == "robot.mesh" and "does not exist" in str(err)
    junk = tmp_path / "junk.vtu"
    junk.write_text("not a mesh")
    err = _error(beam_table(str(junk)))
    assert "cannot read mesh" in str(err) and "junk.vtu" in str(err)


def test_inverted_tet(tmp_path, beam_file):
    _, p, t = beam_file
    t = t.copy()
    t[5] = t[5][[1, 0, 2, 3]]
    err = _error(beam_table(_write(tmp_path, "inv.vtu", p, [("tetra", t)])))
    assert "tet 5" in str(err) and "inverted" in str(err) and "inv.vtu" in str(err)


def test_zero_volume_tet(tmp_path, beam_file):
    _, p, t = beam_file
    face = np.flatnonzero(np.isclose(p[:, 2], p[:, 2].min()))[:4]     # 4 coplanar nodes
    t = np.vstack([t, face])
    err = _error(beam_table(_write(tmp_path, "flat.vtu", p, [("tetra", t)])))
    assert f"tet {len(t) - 1}" in str(err) and "zero volume" in str(err)


def test_nan_coordinates(tmp_path, beam_file):
    _, p, t = beam_file
    p = p.copy()
    p[7, 1] = np.nan
    err = _error(beam_table(_write(tmp_path, "nan.vtu", p, [("tetra", t)])))
    assert "node 7" in str(err) and "non-finite" in str(err)


def test_unused_nodes_error_or_drop(tmp_path, beam_file):
    _, p, t = beam_file
    p2 = np.vstack([p[:10], [[500.0, 500.0, 500.0]], p[10:]])
    t2 = np.where(t >= 10, t + 1, t)
    path = _write(tmp_path, "extra.vtu", p2, [("tetra", t2)])
    err = _error(beam_table(path))
    assert "used by no tet: 10" in str(err) and "drop_unused_nodes" in str(err)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        robot = load_robot(beam_table(path, drop_unused_nodes=True))
    assert any("dropping 1 nodes" in str(w.message) for w in caught)
    assert np.array_equal(robot.tets, t) and robot.n_nodes == len(p)


# ------------------------------------------------------------------ bad keys

@pytest.mark.parametrize("key,value,fragment", [
    ("young_modulus", 0.0, "must be > 0"),
    ("young_modulus", -5.0, "must be > 0"),
    ("total_mass", 0.0, "must be > 0"),
    ("dt", -0.01, "must be > 0"),
    ("poisson_ratio", 0.5, "must be in (-1, 0.5)"),
    ("poisson_ratio", -1.0, "must be in (-1, 0.5)"),
    ("poisson_ratio", "0.3", "expected a number"),
    ("rayleigh_mass", -0.1, "must be >= 0"),
    ("gravity", [0.0, -9810.0], "list of 3 items"),
    ("fixed_box", [0.0, 0.0, 0.0, -1.0, 1.0, 1.0], "exceeds max corner"),
    ("fixed_box", [500.0, 500.0, 500.0, 600.0, 600.0, 600.0], "contains no node"),
    ("end_effector", 10_000, "out of range"),
    ("end_effector", 1.5, "expected an integer"),
    ("measured_nodes", "all", "expected a list"),
])
def test_bad_values_name_their_key(beam_file, key, value, fragment):
    path, _, _ = beam_file
    err = _error(beam_table(str(path), **{key: value}))
    assert err.key == f"robot.{key}"
    assert fragment in str(err)


def test_measured_node_index_is_named(beam_file):
    path, p, _ = beam_file
    err = _error(beam_table(str(path), measured_nodes=[0, len(p)]))
    assert err.key == "robot.measured_nodes[1]" and f"0..{len(p) - 1}" in str(err)


def test_measured_nodes_start_with_the_end_effector(beam_file):
    path, p, _ = beam_file
    table = beam_table(str(path))
    ee = table["end_effector"]
    other = (ee + 1) % len(p)
    err = _error(beam_table(str(path), measured_nodes=[other, ee]))
    assert err.key == "robot.measured_nodes"
    assert f"must start with the end effector (robot.end_effector = {ee})" in str(err)
    robot = load_robot(beam_table(str(path), measured_nodes=[]), base_dir=path.parent)
    assert robot.measured_nodes.tolist() == [ee]
    robot = load_robot(beam_table(str(path), measured_nodes=[ee, other]), base_dir=path.parent)
    assert robot.measured_nodes.tolist() == [ee, other]


def test_unknown_and_missing_keys(beam_file):
    path, _, _ = beam_file
    err = _error({**beam_table(str(path)), "young_modulos": 3.0})
    assert err.key == "robot.young_modulos" and "unknown key" in str(err)
    assert "did you mean 'young_modulus'?" in str(err)
    cable = {**beam_table(str(path))["cables"][0], "max_tensoin": 5.0}
    err = _error(beam_table(str(path), cables=[cable]))
    assert err.key == "robot.cables[0].max_tensoin" and "did you mean 'max_tension'?" in str(err)
    table = beam_table(str(path))
    del table["dt"]
    assert _error(table).key == "robot.dt"
    table = beam_table(str(path))
    del table["mesh"]
    assert "robot.generator" in str(_error(table))


def test_bad_cables(beam_file):
    path, _, _ = beam_file
    far = beam_table(str(path), cables=[{"name": "A", "attachment": [400.0, 0.0, 0.0],
                                         "pull_point": [0.0, 0.0, 0.0], "max_tension": 1.0}])
    err = _error(far)
    assert err.key == "robot.cables[0].attachment" and "cable_max_distance" in str(err)
    cable = {"name": "A", "attachment": [100.0, 0.0, 0.0], "pull_point": [0.0, 0.0, 0.0],
             "max_tension": 1.0}
    err = _error(beam_table(str(path), cables=[cable, {**cable, "name": "B", "max_tension": -1.0}]))
    assert err.key == "robot.cables[1].max_tension"
    err = _error(beam_table(str(path), cables=[cable, dict(cable)]))
    assert err.key == "robot.cables[1].name" and "duplicate" in str(err)
    err = _error(beam_table(str(path), cables=[{k: v for k, v in cable.items()
                                                if k != "pull_point"}]))
    assert err.key == "robot.cables[0].pull_point" and "missing" in str(err)
    err = _error(beam_table(str(path), cables=[{**cable, "attachment": [1.0, 2.0]}]))
    assert err.key == "robot.cables[0].attachment"
    err = _error(beam_table(str(path), cables=[{**cable, "pull_point": cable["attachment"]}]))
    assert "coincides" in str(err)


def test_attachment_outside_uses_nearest_centroid(beam_file):
    path, p, t = beam_file
    outside = [103.0, 0.2, 0.1]                 # 3 mm beyond the tip, as the Diamond's
    robot = load_robot(beam_table(str(path), cables=[
        {"name": "A", "attachment": outside, "pull_point": [0.0, 0.0, 0.0],
         "max_tension": 1.0}]))
    c = robot.cables[0]
    centroids = robot.points[robot.tets].mean(axis=1)
    assert c.tet == int(np.argmin(np.linalg.norm(centroids - outside, axis=1)))
    assert c.weights.min() < 0 and np.allclose(c.weights @ robot.points[c.nodes], outside)


def test_model_rejects_bad_shapes(beam_file):
    path, _, _ = beam_file
    model = FEM(load_robot(beam_table(str(path))))
    with pytest.raises(ValueError, match="u must have shape"):
        model.simulate(np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"u\[3, 0\] is not finite"):
        model.simulate(np.vstack([np.zeros((3, 1)), [[np.inf]]]))
    with pytest.raises(ValueError, match="q must have shape"):
        model.step(np.zeros(5), np.zeros(model.n_dof), np.zeros(1))
    with pytest.raises(ValueError, match="nodes: index"):
        model.simulate(np.zeros((2, 1)), nodes=[model.n_nodes])


def test_the_fem_builds_a_complete_table(beam_file):
    """softrom.fem.load_robot fills no defaults: it takes the table robot_table completes."""
    from softrom.core.robot_table import robot_table
    from softrom.fem import load_robot as build_robot

    path, _, _ = beam_file
    raw = beam_table(str(path))
    complete = robot_table(raw)
    assert complete["rotation_deg"] == [0.0, 0.0, 0.0] and complete["fixed_stiffness"] == 1e12
    assert complete["cable_max_distance"] == 10.0 and "name" not in complete
    assert complete["cables"][0] == {**raw["cables"][0]}      # no unset keys in an entry
    assert build_robot(complete).digest == load_robot(raw).digest
    del complete["fixed_stiffness"]
    with pytest.raises(RobotConfigError) as info:
        build_robot(complete)
    assert info.value.key == "robot.fixed_stiffness" and "robot_table" in str(info.value)
    # a robot's own values of the keys with defaults change its digest
    assert load_robot({**raw, "fixed_stiffness": 1e11}).digest != load_robot(raw).digest
