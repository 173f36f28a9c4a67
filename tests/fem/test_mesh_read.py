"""Reading a volume mesh: a file that cannot be read is named with its format and the reason,
and the ignored cells of a usable one are one warning per file and process."""

from __future__ import annotations

import warnings

import meshio
import numpy as np
import pytest
from femtest_helpers import beam_mesh, beam_table
from softrom.core.robot_table import load_robot
from softrom.fem import MeshError, MeshWarning, RobotConfigError
from softrom.fem.generator import boundary_faces
from softrom.fem.mesh import check_mesh, read_mesh


@pytest.fixture(scope="module")
def beam():
    return beam_mesh(100.0, 6.0, 5.0, 4, 1, 1)


def _error(path) -> str:
    with pytest.raises(MeshError) as err:
        read_mesh(path)
    assert err.value.path == str(path)
    message = str(err.value)
    assert message.startswith(f"{path}: cannot read mesh")
    # the reason is words, never meshio's bare exception (SystemExit 1, an empty ReadError)
    assert not message.endswith((": 1", ": ")) and "\n" not in message
    return message.removeprefix(f"{path}: ")


def test_garbage_files_name_the_format_and_the_reason(tmp_path, beam):
    p, t = beam
    good = tmp_path / "good.vtu"
    meshio.write(good, meshio.Mesh(p, [("tetra", t)]))
    data = good.read_bytes()
    cases = {
        "random.vtk": (np.random.default_rng(1).bytes(4000),
                       "cannot read mesh as format 'vtk': it is not a legacy VTK file (beginning "
                       "with '# vtk DataFile Version'); it begins with the bytes "),
        "cut.vtu": (data[: len(data) // 2],
                    "cannot read mesh as format 'vtu': it is not well-formed XML ("),
        "empty.msh": (b"", "cannot read mesh as format 'ansys' or 'gmsh': the file is empty"),
        "notes.vtu": (b"these are my notes\nnot a mesh\n",
                      "cannot read mesh as format 'vtu': it is not a VTK XML file (beginning "
                      "with '<?xml' or '<VTKFile'); it begins with 'these are my notes'"),
        "notes.msh": (b"these are my notes\n",
                      "cannot read mesh as format 'ansys' or 'gmsh': it is neither an "
                      "ANSYS/Fluent file (beginning with '(') nor a Gmsh file (beginning with "
                      "'$MeshFormat' or '$Comments'); it begins with 'these are my notes'"),
        "mesh.xyz": (b"1 2 3\n", "cannot read mesh: no mesh format is known for the "
                                 "extension '.xyz' (meshio reads .vtu, .vtk, .msh, "),
        "mesh": (b"1 2 3\n", "cannot read mesh: the file name has no extension to tell its "
                             "format by"),
    }
    for name, (content, expected) in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        assert _error(path).startswith(expected), name


def test_a_file_cut_short_after_its_header(tmp_path, beam):
    p, t = beam
    gmsh = tmp_path / "beam.msh"
    meshio.write(gmsh, meshio.Mesh(p, [("tetra", t)]), file_format="gmsh22", binary=False)
    text = gmsh.read_text()
    gmsh.write_text(text[: text.index("$Elements") + 40])
    # only the Gmsh reader is asked about a file that begins as Gmsh files do
    message = _error(gmsh)
    assert message.startswith("cannot read mesh as format 'gmsh': meshio's gmsh reader ")
    assert "the file may be cut short or damaged" in message
    vtk = tmp_path / "beam.vtk"
    meshio.write(vtk, meshio.Mesh(p, [("tetra", t)]), binary=True)
    vtk.write_bytes(vtk.read_bytes()[:300])
    assert _error(vtk) == ("cannot read mesh as format 'vtk': meshio's vtk reader found content "
                           "it does not expect after the header (the file may be cut short or "
                           "damaged)")


def test_robot_mesh_key_names_the_unreadable_file(tmp_path):
    path = tmp_path / "junk.vtk"
    path.write_text("hello\n")
    with pytest.raises(RobotConfigError) as err:
        load_robot(beam_table(str(path)))
    assert err.value.key == "robot.mesh"
    assert str(err.value) == (f"robot.mesh: {path}: cannot read mesh as format 'vtk': it is not a "
                              "legacy VTK file (beginning with '# vtk DataFile Version'); it "
                              "begins with 'hello'")


def _mixed_mesh(path, p, t, n_vertices: int = 3) -> int:
    """Write tets plus vertex and boundary triangle cells; return the triangle count."""
    faces = boundary_faces(t)
    meshio.write(path, meshio.Mesh(p, [("vertex", np.arange(n_vertices)[:, None]),
                                       ("triangle", faces), ("tetra", t)]), binary=False)
    return len(faces)


def _mesh_warnings(action) -> list[warnings.WarningMessage]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        action()
    return [w for w in caught if issubclass(w.category, MeshWarning)]


def test_ignored_cells_warn_once_per_mesh_file(tmp_path, beam):
    p, t = beam
    path = tmp_path / "mixed.vtk"
    n_faces = _mixed_mesh(path, p, t)
    first = _mesh_warnings(lambda: read_mesh(path))
    assert len(first) == 1 and issubclass(MeshWarning, UserWarning)
    assert str(first[0].message) == (f"{path}: using the {len(t)} tetrahedra; ignoring the "
                                     f"other cells (3 vertex, {n_faces} triangle)")
    # loading the same file again, directly or as a robot, says nothing more
    assert _mesh_warnings(lambda: read_mesh(path)) == []
    robot = []
    assert _mesh_warnings(lambda: robot.append(load_robot(beam_table(str(path))))) == []
    assert np.array_equal(robot[0].tets, t)
    # other content at the same path is another mesh: it is reported
    _mixed_mesh(path, p, t, n_vertices=4)
    (again,) = _mesh_warnings(lambda: read_mesh(path))
    assert "(4 vertex, " in str(again.message)
    # and a file with the first content elsewhere too
    other = tmp_path / "copy.vtk"
    _mixed_mesh(other, p, t)
    (copy,) = _mesh_warnings(lambda: read_mesh(other))
    assert str(copy.message).startswith(f"{other}: ")


def test_a_mesh_of_tets_only_does_not_warn(tmp_path, beam):
    p, t = beam
    path = tmp_path / "tets.vtu"
    meshio.write(path, meshio.Mesh(p, [("tetra", t)]))
    assert _mesh_warnings(lambda: read_mesh(path)) == []


def test_dropped_nodes_are_a_mesh_warning(beam):
    p, t = beam
    extra = np.vstack([p, [[500.0, 0.0, 0.0]]])
    (w,) = _mesh_warnings(lambda: check_mesh(extra, t, "beam.vtu", drop_unused=True))
    assert str(w.message) == (f"beam.vtu: dropping 1 nodes used by no tet: {len(p)}; node "
                              "indices refer to the remaining nodes")
