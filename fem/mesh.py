"""Tetrahedral mesh input, validation and placement (docs/fem.md §2).

Points are read as float32 and then used as float64, as SOFA does. SOFA passes them from
the loader to the simulation through their shortest decimal text ("-4.84459"), so the
float64 value is the double nearest to that decimal, not the float32 value itself: the
recorded initial end-effector position is exactly (−4.84459, 1.63629, 125.3601). The two
differ by up to 1e-7 mm, which would show up as 1e-6 mm in a replay.
"""

from __future__ import annotations

import hashlib
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from softrom.fem.errors import MeshError, MeshWarning

if TYPE_CHECKING:
    import meshio

#: A tet whose |volume| is below this fraction of (mean edge length)³ counts as degenerate.
DEGENERATE_VOLUME_FRACTION = 1e-10


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read the tetrahedra of any meshio-readable file.

    Parameters
    ----------
    path
        Mesh file (.vtu, legacy .vtk, .msh, ...).

    Returns
    -------
    points : ndarray, shape (N, 3), float64
        Node coordinates in the file's units (mm), rounded as by :func:`float32_decimal`.
    tets : ndarray, shape (E, 4), int64
        Node indices of every tetrahedron, node order as stored in the file.

    Raises
    ------
    MeshError
        If the file is missing, unreadable (the message names the format and why, see
        :func:`read_meshio`) or holds no tetrahedra.

    Warns
    -----
    MeshWarning
        When the file holds other cells too (vertices, lines, triangles, ...), listing them:
        they are ignored. Once per file content and process.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError("mesh file does not exist", str(path))
    mesh = read_meshio(path, "mesh")
    blocks = [np.asarray(c.data) for c in mesh.cells if c.type == "tetra"]
    if not blocks:
        kinds = sorted({c.type for c in mesh.cells}) or ["none"]
        raise MeshError(f"mesh has no tetrahedra (cell types: {', '.join(kinds)})", str(path))
    tets = np.concatenate(blocks).astype(np.int64)
    ignored: dict[str, int] = {}
    for c in mesh.cells:
        if c.type != "tetra":
            ignored[c.type] = ignored.get(c.type, 0) + len(c.data)
    if ignored:
        # Gmsh writes its boundary and point entities into legacy VTK files too; only the
        # tetrahedra are the FEM. A command loads its mesh several times (the stages, the
        # plant): the user needs to hear it once.
        key = (str(path.resolve()), hashlib.sha256(path.read_bytes()).hexdigest())
        if key not in _WARNED_IGNORED:
            _WARNED_IGNORED.add(key)
            listed = ", ".join(f"{n} {kind}" for kind, n in ignored.items())
            warnings.warn(f"{path}: using the {len(tets)} tetrahedra; ignoring the other "
                          f"cells ({listed})", MeshWarning, stacklevel=2)
    points = np.asarray(mesh.points)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise MeshError(f"points must have shape (N, 3), got {points.shape}", str(path))
    if points.shape[1] == 2:
        raise MeshError("mesh is two-dimensional; a tetrahedral robot needs 3-D points", str(path))
    return float32_decimal(points), tets


#: (resolved path, SHA-256 of the content) of every mesh file whose ignored cells were reported.
_WARNED_IGNORED: set[tuple[str, str]] = set()


@dataclass(frozen=True)
class _Signature:
    """How the files of one meshio format begin (after a byte-order mark and white space)."""

    kind: str
    starts: tuple[bytes, ...]

    def expected(self) -> str:
        """``a Gmsh file (beginning with '$MeshFormat' or '$Comments')``"""
        starts = " or ".join(repr(s.decode()) for s in self.starts)
        return f"{self.kind} file (beginning with {starts})"


#: Beginnings of the formats softrom's meshes come in, so that a file of another kind is named
#: as such: meshio's readers mostly fail on one with an empty error (or ``sys.exit(1)``).
_SIGNATURES = {
    "vtk": _Signature("a legacy VTK", (b"# vtk DataFile Version",)),
    "vtu": _Signature("a VTK XML", (b"<?xml", b"<VTKFile")),
    "gmsh": _Signature("a Gmsh", (b"$MeshFormat", b"$Comments")),
    "ansys": _Signature("an ANSYS/Fluent", (b"(",)),
}


def read_meshio(path: Path, what: str = "mesh") -> meshio.Mesh:
    """Read a file with the meshio reader its extension names; say why when it cannot.

    Parameters
    ----------
    path
        An existing file.
    what
        What the file is (``"mesh"``, ``"surface"``), for the messages.

    Returns
    -------
    meshio.Mesh

    Raises
    ------
    MeshError
        No format is known for the extension, or every reader meshio has for it failed. The
        message names the format(s) and the reason in words: the file is empty, it does not
        begin as files of that format do (and what it begins with), it is not well-formed
        XML, or the reader's own message.
    """
    # meshio.read prints a failing reader's error and calls sys.exit(1); its readers, called
    # one by one, raise instead
    from meshio._helpers import reader_map

    formats = _meshio_formats(path)
    if not formats:
        ext = path.suffix
        unknown = (f"no mesh format is known for the extension {ext!r}" if ext else
                   "the file name has no extension to tell its format by")
        raise MeshError(f"cannot read {what}: {unknown} (meshio reads .vtu, .vtk, .msh, "
                        f".mesh, .inp, .xdmf, ...)", str(path))
    named = " or ".join(repr(f) for f in formats)
    if path.stat().st_size == 0:
        raise MeshError(f"cannot read {what} as format {named}: the file is empty",
                        str(path))
    failures = []
    for fmt in formats:
        try:
            return reader_map[fmt](str(path))
        except (Exception, SystemExit) as exc:  # meshio raises many types, even SystemExit
            failures.append((fmt, exc))
    with open(path, "rb") as fh:
        head = fh.read(256)
    # of several candidate formats, the ones the file begins like are the ones meant
    like = [(fmt, exc) for fmt, exc in failures if _begins_like(fmt, head)]
    if not like:
        kinds = [_SIGNATURES[fmt].expected() for fmt, _ in failures]
        detail = (f"it is {'not' if len(kinds) == 1 else 'neither'} {' nor '.join(kinds)}; "
                  f"it begins with {describe_beginning(head)}")
    elif len(like) == 1:
        detail = _why(path, *like[0])
        named = repr(like[0][0])
    else:
        detail = "; ".join(f"as {fmt!r}, {_why(path, fmt, exc)}" for fmt, exc in like)
    last = failures[-1][1]
    raise MeshError(f"cannot read {what} as format {named}: {detail}", str(path)) from last


def _meshio_formats(path: Path) -> list[str]:
    """meshio's formats for the file's extension (``.vtk``, also ``.vol.gz``), in its order."""
    import meshio

    formats: list[str] = []
    ext = ""
    for suffix in reversed(path.suffixes):
        ext = (suffix + ext).lower()
        formats += meshio.extension_to_filetypes.get(ext, [])
    return formats


def _begins_like(fmt: str, head: bytes) -> bool:
    """Whether ``head`` begins as files of ``fmt`` do (True when that is not known)."""
    sig = _SIGNATURES.get(fmt)
    return sig is None or head.removeprefix(b"\xef\xbb\xbf").lstrip().startswith(sig.starts)


def _why(path: Path, fmt: str, exc: BaseException) -> str:
    """Why meshio's ``fmt`` reader failed on a file that begins as that format's files do."""
    if fmt == "vtu":
        from xml.etree import ElementTree

        raw = path.read_bytes()
        # appended raw binary data is not XML; meshio reads it separately
        if not re.search(rb'<AppendedData[^>]*encoding="raw"', raw):
            try:
                ElementTree.fromstring(raw)
            except ElementTree.ParseError as err:
                return f"it is not well-formed XML ({err}; the file may be cut short)"
    if isinstance(exc, UnicodeDecodeError):
        return (f"it holds bytes that are not text where meshio's {fmt} reader expects text "
                f"(byte 0x{exc.object[exc.start]:02x})")
    message = "" if isinstance(exc, SystemExit) else str(exc).strip()
    if re.search(r"[A-Za-z]{3,}", message):
        return f"meshio's {fmt} reader failed: {message} (the file may be cut short or damaged)"
    # an empty or bare message (a KeyError's key) says nothing by itself
    bare = f"; {type(exc).__name__} {message}" if message else ""
    return (f"meshio's {fmt} reader found content it does not expect after the header (the "
            f"file may be cut short or damaged{bare})")


def describe_beginning(head: bytes) -> str:
    """How a file begins, for messages: its first line in quotes, else its first bytes in hex.

    Parameters
    ----------
    head
        The file's first bytes (a few hundred).
    """
    text = head.removeprefix(b"\xef\xbb\xbf").lstrip()
    line = text.split(b"\n", 1)[0].rstrip(b"\r")[:40]
    if line and all(32 <= b < 127 or b == 9 for b in line):
        return repr(line.decode("ascii"))
    return "the bytes " + " ".join(f"{b:02x}" for b in head[:8]) + " (not text)"


def float32_decimal(points: np.ndarray) -> np.ndarray:
    """Round to float32, then to float64 through the shortest decimal of each float32.

    Parameters
    ----------
    points : ndarray, any shape

    Returns
    -------
    ndarray, same shape, float64
    """
    # numpy prints float32 with the shortest string that round-trips (Dragon4), as SOFA's
    # text serialisation does
    return np.asarray(points, dtype=np.float32).astype(str).astype(np.float64)


def check_mesh(points: np.ndarray, tets: np.ndarray, source: str | None = None,
               drop_unused: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Validate a tetrahedral mesh and return it as contiguous float64/int64 arrays.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Node coordinates, mm.
    tets : ndarray, shape (E, 4)
        Node indices of every tetrahedron.
    source
        Where the mesh came from (file name), used in error messages.
    drop_unused
        Nodes used by no tet are an error unless this is set; then they are dropped with a
        warning and the remaining nodes renumbered in their original order.

    Returns
    -------
    points : ndarray, shape (N', 3), float64
    tets : ndarray, shape (E, 4), int64

    Raises
    ------
    MeshError
        No tetrahedra, NaN/Inf coordinates, node index out of range, repeated node in a tet,
        inverted or zero-volume tet, unused nodes (unless ``drop_unused``).
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    tets = np.asarray(tets)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshError(f"points must have shape (N, 3), got {points.shape}", source)
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise MeshError(f"tets must have shape (E, 4), got {tets.shape}", source)
    if len(tets) == 0:
        raise MeshError("mesh has no tetrahedra", source)
    if not np.issubdtype(tets.dtype, np.integer):
        raise MeshError(f"tet node indices must be integers, got {tets.dtype}", source)
    tets = np.ascontiguousarray(tets, dtype=np.int64)
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if bad.size:
        raise MeshError(f"node {bad[0]} has non-finite coordinates {points[bad[0]].tolist()}"
                        f" ({bad.size} such nodes)", source)
    n = len(points)
    out = np.flatnonzero(((tets < 0) | (tets >= n)).any(axis=1))
    if out.size:
        raise MeshError(f"tet {out[0]} uses node indices {tets[out[0]].tolist()} outside "
                        f"0..{n - 1} ({out.size} such tets)", source)
    srt = np.sort(tets, axis=1)
    rep = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
    if rep.size:
        raise MeshError(f"tet {rep[0]} repeats a node: {tets[rep[0]].tolist()}", source)
    volume = signed_volumes(points, tets)
    edges = points[tets[:, [1, 2, 3, 2, 3, 3]]] - points[tets[:, [0, 0, 0, 1, 1, 2]]]
    scale = np.linalg.norm(edges, axis=2).mean()
    tiny = np.flatnonzero(np.abs(volume) <= DEGENERATE_VOLUME_FRACTION * scale**3)
    if tiny.size:
        raise MeshError(f"tet {tiny[0]} (nodes {tets[tiny[0]].tolist()}) has zero volume "
                        f"{volume[tiny[0]]:.3e} mm^3 ({tiny.size} such tets)", source)
    neg = np.flatnonzero(volume < 0)
    if neg.size:
        raise MeshError(f"tet {neg[0]} (nodes {tets[neg[0]].tolist()}) is inverted: signed "
                        f"volume {volume[neg[0]]:.3e} mm^3 ({neg.size} such tets)", source)
    used = np.zeros(n, dtype=bool)
    used[tets.ravel()] = True
    unused = np.flatnonzero(~used)
    if unused.size:
        listed = ", ".join(map(str, unused[:10])) + (", ..." if unused.size > 10 else "")
        if not drop_unused:
            raise MeshError(f"{unused.size} nodes are used by no tet: {listed} "
                            "(set robot.drop_unused_nodes = true to drop them)", source)
        warnings.warn(f"{source or 'mesh'}: dropping {unused.size} nodes used by no tet: "
                      f"{listed}; node indices refer to the remaining nodes", MeshWarning,
                      stacklevel=2)
        new_index = np.cumsum(used) - 1
        points = points[used]
        tets = new_index[tets]
    return points, tets


def signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of every tet, (x_b − x_a)·((x_c − x_a) × (x_d − x_a)) / 6.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
    tets : ndarray, shape (E, 4)

    Returns
    -------
    ndarray, shape (E,)
        Volumes in mm³, positive for the right-handed node order.
    """
    p = points[tets]
    e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    return np.einsum("ij,ij->i", e1, np.cross(e2, e3)) / 6.0


def rotation_matrix(rotation_deg: np.ndarray) -> np.ndarray:
    """Rotation from Euler angles about x, then y, then z (fixed axes): R = Rz Ry Rx.

    Built as SOFA builds it: the angles make a unit quaternion, and the quaternion the
    matrix. A quarter turn is then not an exact permutation (1 − 2 sin²45° = 2.2e-16); SOFA's
    recorded initial positions carry exactly that rounding.

    Parameters
    ----------
    rotation_deg : array_like, shape (3,)
        Angles about x, y, z in degrees.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    half = np.asarray(rotation_deg, dtype=np.float64) * (np.pi / 180.0) / 2.0
    c1, c2, c3 = np.cos(half)
    s1, s2, s3 = np.sin(half)
    x = s1 * c2 * c3 - c1 * s2 * s3
    y = c1 * s2 * c3 + s1 * c2 * s3
    z = c1 * c2 * s3 - s1 * s2 * c3
    w = c1 * c2 * c3 + s1 * s2 * s3
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (z * x + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (z * z + x * x), 2.0 * (y * z - x * w)],
        [2.0 * (z * x - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (y * y + x * x)],
    ])


def place(points: np.ndarray, rotation_deg: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Place raw mesh points in the scene: rotate (see :func:`rotation_matrix`), then translate.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
    rotation_deg : array_like, shape (3,)
    translation : array_like, shape (3,), mm

    Returns
    -------
    ndarray, shape (N, 3), float64
    """
    r = rotation_matrix(rotation_deg)
    # elementwise in SOFA's order of operations (a BLAS product may round differently)
    rotated = (r[None, :, 0] * points[:, :1] + r[None, :, 1] * points[:, 1:2]
               + r[None, :, 2] * points[:, 2:3])
    return rotated + np.asarray(translation, dtype=np.float64)
