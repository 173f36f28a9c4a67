"""Cavity surfaces from files: the OBJ and STL variants users have, and why a file is refused."""

from __future__ import annotations

import struct

import meshio
import numpy as np
import pytest
from femtest_helpers import PNEUNET_CAVITY
from softrom.fem import MeshError
from softrom.fem.cavity import check_surface, surface_volume
from softrom.fem.surface import merge_vertices, read_obj, read_stl, read_surface

#: An octahedron of radius R about C, normals outwards: (4/3) R³.
R = 1.5
C = np.array([2.0, -1.0, 0.5])
OCTA_V = C + R * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
OCTA_T = np.array([(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4),
                   (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)])
OCTA_VOLUME = 4.0 / 3.0 * R**3

#: The cube [0, 2]³ (volume 8) as six quads, counter-clockwise seen from outside.
CUBE_V = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0],
                   [0, 0, 2], [2, 0, 2], [2, 2, 2], [0, 2, 2.0]])
CUBE_QUADS = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]


def _v(*xyz: float) -> str:
    """An OBJ vertex line, each coordinate as its shortest round-trip decimal."""
    return "v " + " ".join(repr(float(c)) for c in xyz)


def _assert_octahedron(vertices: np.ndarray, triangles: np.ndarray) -> None:
    """The octahedron's triangles, in file order, on its 6 vertices numbered by first use."""
    assert np.array_equal(vertices, OCTA_V[[0, 2, 4, 1, 3, 5]])
    assert np.array_equal(vertices[triangles], OCTA_V[OCTA_T])


def _volume(path) -> tuple[float, int, int]:
    """Enclosed volume (outwards), vertex and triangle counts of a surface file."""
    vertices, triangles = read_surface(path)
    triangles, flipped = check_surface(vertices, triangles, str(path))
    assert not flipped
    return surface_volume(vertices, triangles), len(vertices), len(triangles)


# ------------------------------------------------------------------ OBJ

def test_softrobots_obj_with_normals_and_texture_coordinates(tmp_path):
    """As SoftRobots' cavities come: header comments, mtllib, o, fewer vn and vt than v,
    usemtl, s, g and faces a/b/c and a//c (meshio refuses these files)."""
    lines = ["# exported by a modeller", "mtllib cavity.mtl", "o Cavity"]
    lines += [_v(x, y, z) for x, y, z in OCTA_V]
    lines += ["vn 0 0 1", "vn 0 0 -1", "vt 0.5 0.5", "vt 0.25 0.75 0.0",
              "usemtl Default", "s 1", "g upper"]
    lines += [f"f {a + 1}/1/1 {b + 1}/2/1 {c + 1}/1/1" for a, b, c in OCTA_T[:4]]
    lines += ["g lower", "s off"]
    lines += [f"f {a + 1}//2 {b + 1}//2 {c + 1}//2" for a, b, c in OCTA_T[4:]]
    path = tmp_path / "cavity.obj"
    path.write_text("\n".join(lines) + "\n")
    volume, n, t = _volume(path)
    assert (n, t) == (6, 8)
    assert volume == pytest.approx(OCTA_VOLUME, rel=1e-14)
    _assert_octahedron(*read_surface(path))


def test_obj_texture_references_and_relative_indices(tmp_path):
    """Faces a/b, and negative indices counted back from the last vertex defined so far."""
    lines = [_v(x, y, z) for x, y, z in OCTA_V[:5]]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in OCTA_T[:4]]
    lines += [_v(x, y, z) for x, y, z in OCTA_V[5:]]
    # six vertices so far: -1 is vertex 5 (index 6 in the file), -6 is vertex 0
    lines += [f"f {a - 6} {b - 6} {c - 6}" for a, b, c in OCTA_T[4:]]
    path = tmp_path / "relative.obj"
    path.write_text("\r\n".join(lines) + "\r\n")
    points, triangles = read_obj(path)
    assert np.array_equal(triangles, OCTA_T)
    assert _volume(path)[0] == pytest.approx(OCTA_VOLUME, rel=1e-14)


def test_obj_quads_and_polygons_are_split_into_fans(tmp_path):
    # the cube as quads: 12 triangles
    lines = [f"v {x} {y} {z}" for x, y, z in CUBE_V]
    lines += ["f " + " ".join(str(i + 1) for i in q) for q in CUBE_QUADS]
    (tmp_path / "cube.obj").write_text("\n".join(lines))
    assert _volume(tmp_path / "cube.obj") == (pytest.approx(8.0, rel=1e-14), 8, 12)
    # a hexagonal prism, radius 2, height 3: two hexagons (4 triangles each) and 6 quads
    angle = np.arange(6) * np.pi / 3
    ring = np.column_stack([2 * np.cos(angle), 2 * np.sin(angle)])
    pts = np.vstack([np.column_stack([ring, np.zeros(6)]),
                     np.column_stack([ring, np.full(6, 3.0)])])
    lines = [_v(x, y, z) for x, y, z in pts]
    lines += ["f 6 5 4 3 2 1", "f 7 8 9 10 11 12"]
    lines += [f"f {k + 1} {(k + 1) % 6 + 1} {(k + 1) % 6 + 7} {k + 7}" for k in range(6)]
    (tmp_path / "prism.obj").write_text("\n".join(lines))
    volume, n, t = _volume(tmp_path / "prism.obj")
    assert (n, t) == (12, 2 * 4 + 6 * 2)
    assert volume == pytest.approx(3 * np.sqrt(3) / 2 * 2**2 * 3.0, rel=1e-13)
    _, triangles = read_obj(tmp_path / "prism.obj")
    assert triangles[:4].tolist() == [[5, 4, 3], [5, 3, 2], [5, 2, 1], [5, 1, 0]]


def test_obj_extra_coordinates_comments_and_continued_lines(tmp_path):
    """``v x y z w`` and vertex colours, trailing comments, lines, a face continued on the
    next line by a backslash."""
    lines = [_v(x, y, z) + (" 1.0" if i % 2 else " 0.2 0.4 0.6")
             for i, (x, y, z) in enumerate(OCTA_V)]
    lines += ["l 1 2", "p 3"]
    lines += [f"f {a + 1} {b + 1} {c + 1}  # triangle {k}" for k, (a, b, c) in enumerate(OCTA_T)]
    lines[-1] = f"f {OCTA_T[-1, 0] + 1} \\"
    lines.append(f"  {OCTA_T[-1, 1] + 1} {OCTA_T[-1, 2] + 1}")
    path = tmp_path / "extras.obj"
    path.write_text("\n".join(lines) + "\n")
    _assert_octahedron(*read_surface(path))


def test_obj_repeated_vertices_are_merged(tmp_path):
    """A face-by-face OBJ (three own vertices per face) is the same closed surface."""
    lines = []
    for k, tri in enumerate(OCTA_T):
        lines += [_v(x, y, z) for x, y, z in OCTA_V[tri]]
        lines.append(f"f {3 * k + 1} {3 * k + 2} {3 * k + 3}")
    path = tmp_path / "soup.obj"
    path.write_text("\n".join(lines))
    assert read_obj(path)[0].shape == (24, 3)
    assert _volume(path) == (pytest.approx(OCTA_VOLUME, rel=1e-14), 6, 8)


@pytest.mark.parametrize("text,fragment", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", "line 4: vertex index 0; OBJ indices count from 1"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n\nf 1 2 7\n",
     "line 5: a face uses vertex 7, but the file has 3 vertices"),
    ("v 0 0 0\nv 1 0 0\nf 1 2 -3\n",
     "line 3: relative vertex index -3 reaches before the first vertex (2 vertices so far)"),
    ("v 0 0\n", "line 1: a vertex needs three coordinates, got 'v 0 0'"),
    ("v 0 0 zero\n", "line 1: a vertex needs three coordinates"),
    ("v 0 0 0\nv 1 0 0\nf 1 2\n", "line 3: a face needs at least three vertices"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 two 3\n", "line 4: 'two' is not a vertex reference"),
    ("# only vertices\nv 0 0 0\n", "it has no faces ('f' lines)"),
    ("v 0 0 0\nf 1 1 \\\n", "line 2: the file ends in a continued line"),
])
def test_obj_errors_name_the_line(tmp_path, text, fragment):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    with pytest.raises(MeshError) as err:
        read_surface(path)
    assert str(err.value).startswith(f"{path}: cannot read surface as format 'obj': ")
    assert fragment in str(err.value)


def test_binary_file_named_obj(tmp_path):
    path = tmp_path / "random.obj"
    path.write_bytes(np.random.default_rng(0).bytes(500) + b"\0")
    with pytest.raises(MeshError, match=r"random.obj: cannot read surface as format 'obj': it "
                                        r"is not a text file \(it holds NUL bytes\)"):
        read_surface(path)


# ------------------------------------------------------------------ STL

def _ascii_stl(triangles, name="cavity", newline="\n") -> str:
    out = [f"solid {name}"]
    for tri in triangles:
        out += ["  facet normal 0 0 0", "    outer loop"]
        out += ["      vertex" + _v(x, y, z)[1:] for x, y, z in OCTA_V[tri]]
        out += ["    endloop", "  endfacet"]
    return newline.join([*out, f"endsolid {name}"]) + newline


def _binary_stl(header: bytes, triangles=OCTA_T, count=None) -> bytes:
    facets = b"".join(struct.pack("<12fH", 0.0, 0.0, 0.0, *OCTA_V[tri].ravel(), 0)
                      for tri in triangles)
    return (header.ljust(80, b"\0") + struct.pack("<I", len(triangles) if count is None
                                                  else count) + facets)


@pytest.mark.parametrize("variant", ["ascii", "ascii-blocks-crlf", "binary",
                                     "binary-solid-header"])
def test_stl_variants_read_the_same_surface(tmp_path, variant):
    path = tmp_path / f"{variant}.STL"                 # the extension in any case
    if variant == "ascii":
        path.write_text(_ascii_stl(OCTA_T))
    elif variant == "ascii-blocks-crlf":
        path.write_bytes((_ascii_stl(OCTA_T[:3], "top", "\r\n")
                          + _ascii_stl(OCTA_T[3:], "rest", "\r\n")).encode())
    elif variant == "binary":
        path.write_bytes(_binary_stl(b"exported binary STL"))
    else:
        # written so by several exporters; the size tells it is binary
        path.write_bytes(_binary_stl(b"solid exported-from-cad"))
    points, triangles = read_stl(path)
    assert points.shape == (24, 3) and np.array_equal(triangles.ravel(), np.arange(24))
    # the 24 facet corners merged into the 6 vertices
    _assert_octahedron(*read_surface(path))
    assert _volume(path) == (pytest.approx(OCTA_VOLUME, rel=1e-14), 6, 8)


def test_pneunet_cavity_stl_reads_as_meshio_reads_it():
    """The real binary STL of the PneuNet scene: bit for bit what meshio's reader gave."""
    if not PNEUNET_CAVITY.is_file():
        pytest.skip(f"reference mesh absent: {PNEUNET_CAVITY} not found")
    mesh = meshio.read(PNEUNET_CAVITY)
    ref = merge_vertices(np.asarray(mesh.points, dtype=np.float64), mesh.cells[0].data)
    vertices, triangles = read_surface(PNEUNET_CAVITY)
    assert vertices.shape == (458, 3) and triangles.shape == (912, 3)
    assert vertices.tobytes() == ref[0].tobytes() and np.array_equal(triangles, ref[1])


def _stl_error(tmp_path, data: bytes) -> str:
    path = tmp_path / "bad.stl"
    path.write_bytes(data)
    with pytest.raises(MeshError) as err:
        read_surface(path)
    assert str(err.value).startswith(f"{path}: cannot read surface as format 'stl'")
    return str(err.value)


def test_stl_errors_say_why(tmp_path):
    good = _binary_stl(b"binary")
    msg = _stl_error(tmp_path, good[:-20])
    assert ("(binary): its header announces 8 triangles, 84 + 50 x 8 = 484 bytes, but it has "
            "464 bytes; the file may be cut short") in msg
    # trailing bytes are refused too: the header and the size disagree
    assert "but it has 486 bytes" in _stl_error(tmp_path, good + b"\0\0")
    assert "fewer than the 84 of a binary STL header" in _stl_error(tmp_path, b"\0" * 40)
    assert "the file is empty" in _stl_error(tmp_path, b"")
    text = _ascii_stl(OCTA_T)
    assert ("(ASCII): line 2: expected 'facet normal' or 'endsolid', got 'this is not an stl "
            "file'") in _stl_error(tmp_path, b"solid nothing\n this is not an stl file\n")
    four = text.replace("      vertex", "      vertex 0 0 0\n      vertex", 1)
    assert "line 8: a facet has 4 vertices; STL facets are triangles" in _stl_error(
        tmp_path, four.encode())
    assert "line 4: a vertex needs three coordinates, got 'vertex 3.5 x 0.5'" in _stl_error(
        tmp_path, text.replace("vertex 3.5 -1.0", "vertex 3.5 x", 1).encode())
    assert "it ends after 'endfacet', without 'endsolid'; the file may be cut short" in (
        _stl_error(tmp_path, text[:text.rindex("endsolid")].encode()))
    assert "it has no facets" in _stl_error(tmp_path, b"solid empty\nendsolid empty\n")
    assert ("it is neither an ASCII STL file (beginning with 'solid') nor a binary one; it "
            "begins with 'hello'") in _stl_error(tmp_path, b"hello\n" * 20)


# ------------------------------------------------------------------ other formats (meshio)

def test_other_formats_through_meshio(tmp_path):
    """A legacy VTK surface of quads: split along the 0-2 diagonal; garbage is named."""
    path = tmp_path / "cube.vtk"
    meshio.write(path, meshio.Mesh(CUBE_V, [("quad", np.array(CUBE_QUADS))]), binary=False)
    assert _volume(path) == (pytest.approx(8.0, rel=1e-14), 8, 12)
    vertices, triangles = read_surface(path)
    quads = np.array(CUBE_QUADS)
    split = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    assert np.array_equal(vertices[triangles], CUBE_V[split])
    junk = tmp_path / "junk.ply"
    junk.write_text("hello\n")
    with pytest.raises(MeshError, match=r"junk.ply: cannot read surface as format 'ply': "):
        read_surface(junk)
    unknown = tmp_path / "cavity.surf"
    unknown.write_text("hello\n")
    with pytest.raises(MeshError, match=r"no mesh format is known for the extension '.surf'"):
        read_surface(unknown)
