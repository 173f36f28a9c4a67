"""Triangulated surfaces from files: Wavefront OBJ and STL read here, other formats by meshio.

A cavity surface comes as the modeller exported it. SoftRobots' OBJ surfaces carry texture
coordinates and normals (``vt``, ``vn``, faces ``f a/b/c``, ``f a//c``), relative (negative)
indices, polygons, objects, groups and materials; STL files are ASCII (one or several
``solid`` blocks) or binary (whose 80-byte header may itself begin with ``solid``) and repeat
every vertex in every facet. meshio's OBJ reader refuses a file whose normals or texture
coordinates are not one per vertex (SoftRobots' are not) and misreads negative indices, and
its STL reader takes a binary file with a few trailing bytes for an empty ASCII one, so both
formats are read here, with messages that name the line or the byte count at fault.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from softrom.fem.errors import MeshError
from softrom.fem.mesh import describe_beginning, read_meshio

__all__ = ["read_surface", "read_obj", "read_stl", "merge_vertices"]

#: One facet of a binary STL file: normal, three vertices (float32), attribute byte count.
_STL_FACET = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)),
                       ("attributes", "<u2")])


def read_surface(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangulated surface: .obj, .stl, or any other format meshio reads (.vtk, .ply, ...).

    Exactly equal vertices are merged (an STL file repeats every vertex per triangle, an OBJ
    file may repeat some) and unused ones dropped, numbered in the order of their first use;
    polygons are split into a fan of triangles from their first vertex.

    Parameters
    ----------
    path
        Surface file.

    Returns
    -------
    vertices : ndarray, shape (n, 3), float64
        mm, as stored in the file.
    triangles : ndarray, shape (t, 3), int64

    Raises
    ------
    MeshError
        The file is missing, cannot be read (the message names the format and why: the line
        of an OBJ or ASCII STL file, the sizes of a binary STL file, meshio's reason) or
        holds no triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError("surface file does not exist", str(path))
    suffix = path.suffix.lower()
    if suffix == ".obj":
        points, triangles = read_obj(path)
    elif suffix == ".stl":
        points, triangles = read_stl(path)
    else:
        points, triangles = _read_meshio_surface(path)
    return merge_vertices(points, triangles)


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read the faces of a Wavefront OBJ file as triangles.

    Reads ``v x y z`` (a fourth coordinate or vertex colours after the third are ignored)
    and ``f`` faces of three or more vertex references ``a``, ``a/b``, ``a//c`` or
    ``a/b/c``; an index counts from 1, a negative one back from the last vertex defined so
    far. Faces of more than three vertices become a fan of triangles from their first vertex.
    Texture coordinates, normals, lines, points, objects, groups, smoothing groups,
    materials and comments are skipped; a line ending in a backslash continues on the next.

    Parameters
    ----------
    path
        OBJ file.

    Returns
    -------
    points : ndarray, shape (n, 3), float64
        Every ``v`` of the file, in file order.
    triangles : ndarray, shape (t, 3), int64
        Indices into ``points``, the faces' triangles in file order.

    Raises
    ------
    MeshError
        Not a text file, a vertex or face that cannot be read (naming its line), an index
        outside the vertices, or no faces.
    """
    path = Path(path)
    data = path.read_bytes()

    def fail(message: str) -> MeshError:
        return MeshError(f"cannot read surface as format 'obj': {message}", str(path))

    if b"\0" in data:
        raise fail("it is not a text file (it holds NUL bytes); an OBJ file is text")
    points: list[tuple[float, float, float]] = []
    triangles: list[tuple[int, int, int]] = []
    lines: list[int] = []                       # the file line of every triangle
    pending, first = "", 0
    for number, raw in enumerate(data.decode("utf-8", errors="replace").splitlines(), 1):
        text = raw.split("#", 1)[0]
        if text.rstrip().endswith("\\"):
            pending, first = pending + text.rstrip()[:-1] + " ", first or number
            continue
        text, at, pending, first = pending + text, first or number, "", 0
        words = text.split()
        if not words:
            continue
        if words[0] == "v":
            try:
                x, y, z = (float(w) for w in words[1:4])
            except ValueError:
                raise fail(f"line {at}: a vertex needs three coordinates, got "
                           f"{text.strip()!r}") from None
            points.append((x, y, z))
        elif words[0] in ("f", "fo"):
            refs = words[1:]
            if len(refs) < 3:
                raise fail(f"line {at}: a face needs at least three vertices, got "
                           f"{text.strip()!r}")
            face = []
            for ref in refs:
                try:
                    index = int(ref.split("/", 1)[0])
                except ValueError:
                    raise fail(f"line {at}: {ref!r} is not a vertex reference (a, a/b, a//c "
                               f"or a/b/c with a vertex index a)") from None
                if index == 0:
                    raise fail(f"line {at}: vertex index 0; OBJ indices count from 1 (or "
                               "back from the last vertex when negative)")
                if index < 0:
                    if len(points) + index < 0:
                        raise fail(f"line {at}: relative vertex index {index} reaches before "
                                   f"the first vertex ({len(points)} vertices so far)")
                    index += len(points) + 1
                face.append(index - 1)
            triangles += [(face[0], face[k], face[k + 1]) for k in range(1, len(face) - 1)]
            lines += [at] * (len(face) - 2)
        # vt, vn, vp, l, p, o, g, s, usemtl, mtllib, ...: not part of the closed surface
    if pending:
        raise fail(f"line {first}: the file ends in a continued line (a final backslash)")
    if not triangles:
        raise fail("it has no faces ('f' lines)")
    tri = np.array(triangles, dtype=np.int64)
    bad = np.flatnonzero((tri >= len(points)).any(axis=1))
    if bad.size:
        raise fail(f"line {lines[bad[0]]}: a face uses vertex {tri[bad[0]].max() + 1}, but "
                   f"the file has {len(points)} vertices")
    return np.array(points, dtype=np.float64).reshape(-1, 3), tri


def read_stl(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read the facets of an STL file, binary or ASCII.

    A file is binary when its size is that of the triangle count in bytes 80..84 (84 + 50
    bytes per facet), even if its header begins with ``solid``; otherwise a text file
    beginning with ``solid`` is ASCII, read block by block (``solid`` .. ``endsolid``, one
    or several), with any line ends.

    Parameters
    ----------
    path
        STL file.

    Returns
    -------
    points : ndarray, shape (3 t, 3), float64
        The three vertices of every facet, facet after facet (binary files: float32 values).
    triangles : ndarray, shape (t, 3), int64
        ``[[0, 1, 2], [3, 4, 5], ...]``; :func:`merge_vertices` joins the shared vertices.

    Raises
    ------
    MeshError
        The file is empty, a binary file's size does not match its triangle count, an ASCII
        line is not what the format has there (naming the line), or it has no facets.
    """
    path = Path(path)
    data = path.read_bytes()

    def fail(message: str, kind: str = "") -> MeshError:
        return MeshError(f"cannot read surface as format 'stl'{kind}: {message}", str(path))

    if not data:
        raise fail("the file is empty")
    count = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
    if len(data) == 84 + 50 * count:
        facets = np.frombuffer(data, dtype=_STL_FACET, count=count, offset=84)
        points = facets["vertices"].reshape(-1, 3).astype(np.float64)
    elif data.lstrip()[:5].lower() == b"solid" and b"\0" not in data:
        points = _ascii_stl(data, lambda message: fail(message, " (ASCII)"))
    elif b"\0" not in data:
        raise fail(f"it is neither an ASCII STL file (beginning with 'solid') nor a binary "
                   f"one; it begins with {describe_beginning(data[:256])}")
    elif count < 0:
        raise fail(f"it has {len(data)} bytes, fewer than the 84 of a binary STL header",
                   " (binary)")
    else:
        expected = 84 + 50 * count
        short = "; the file may be cut short" if len(data) < expected else ""
        raise fail(f"its header announces {count} triangles, 84 + 50 x {count} = {expected} "
                   f"bytes, but it has {len(data)} bytes{short}", " (binary)")
    if not len(points):
        raise fail("it has no facets")
    return points, np.arange(len(points), dtype=np.int64).reshape(-1, 3)


#: What an ASCII STL file may hold next, after each kind of line.
_STL_NEXT = {None: ("solid",), "solid": ("facet", "endsolid"), "endsolid": ("solid",),
             "facet": ("outer",), "outer": ("vertex",), "vertex": ("vertex", "endloop"),
             "endloop": ("endfacet",), "endfacet": ("facet", "endsolid")}
_STL_SAY = {"solid": "'solid'", "endsolid": "'endsolid'", "facet": "'facet normal'",
            "outer": "'outer loop'", "vertex": "'vertex x y z'", "endloop": "'endloop'",
            "endfacet": "'endfacet'"}


def _ascii_stl(data: bytes, fail: Callable[[str], MeshError]) -> np.ndarray:
    """The facet vertices of an ASCII STL file, (3 t, 3) float64."""
    points: list[tuple[float, float, float]] = []
    last, in_loop = None, 0
    for number, line in enumerate(data.decode("latin-1").splitlines(), 1):
        words = line.split()
        if not words:
            continue
        word = words[0].lower()
        if word not in _STL_NEXT[last]:
            expected = " or ".join(_STL_SAY[w] for w in _STL_NEXT[last])
            raise fail(f"line {number}: expected {expected}, got {line.strip()[:60]!r}")
        if word == "vertex":
            try:
                x, y, z = (float(w) for w in words[1:])
            except ValueError:
                raise fail(f"line {number}: a vertex needs three coordinates, got "
                           f"{line.strip()[:60]!r}") from None
            points.append((x, y, z))
            in_loop += 1
        elif word == "endloop":
            if in_loop != 3:
                raise fail(f"line {number}: a facet has {in_loop} vertices; STL facets are "
                           "triangles")
            in_loop = 0
        last = word
    if last not in ("endsolid", None):
        raise fail(f"it ends after {_STL_SAY[last]}, without 'endsolid'; the file may be "
                   "cut short")
    return np.array(points, dtype=np.float64).reshape(-1, 3)


def _read_meshio_surface(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The triangles, quads and polygons of a file meshio reads, as triangles."""
    mesh = read_meshio(path, "surface")
    faces = []
    for block in mesh.cells:
        data = np.asarray(block.data, dtype=np.int64)
        if block.type in ("triangle", "quad", "polygon") and data.ndim == 2:
            # a fan from the first vertex, block by block: a quad along its 0-2 diagonal
            faces += [data[:, [0, k, k + 1]] for k in range(1, data.shape[1] - 1)]
    if not faces:
        kinds = sorted({c.type for c in mesh.cells}) or ["none"]
        raise MeshError(f"surface has no triangles (cell types: {', '.join(kinds)})", str(path))
    points = np.asarray(mesh.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshError(f"surface points must have shape (n, 3), got {points.shape}", str(path))
    triangles = np.concatenate(faces)
    if triangles.min() < 0 or triangles.max() >= len(points):
        raise MeshError(f"surface triangles use vertex indices outside 0..{len(points) - 1}",
                        str(path))
    return points, triangles


def merge_vertices(points: np.ndarray, triangles: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly equal vertices and drop unused ones, numbering by first use.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
    triangles : ndarray, shape (t, 3), int

    Returns
    -------
    vertices : ndarray, shape (n', 3)
        The distinct used points, in the order the triangles first use them.
    triangles : ndarray, shape (t, 3), int64
        The same triangles, indexing ``vertices``.
    """
    used = triangles.ravel()
    _, first, inverse = np.unique(points[used], axis=0, return_index=True,
                                  return_inverse=True)    # floats: few, np.unique is fine
    # renumber the unique vertices in the order of their first use
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vertices = points[used[first[order]]]
    return np.ascontiguousarray(vertices), rank[inverse.ravel()].reshape(-1, 3)
