r"""Built-in robots meshed at run time, so that ``softrom`` works without any mesh file.

A ``[robot]`` table with ``generator = "diamond"`` instead of ``mesh = ...`` asks
:func:`generate` for the mesh; :func:`softrom.fem.load_robot` does that lazily and fills the
robot keys the table leaves out from :attr:`GeneratedMesh.defaults`.

The Diamond
-----------
A parametric version of the cable-driven silicone "Diamond" robot of the paper (its mesh
``diamond.vtu``, not part of this repository, placed as in its scene; docs/fem.md §2).
Seen from above it is a plus sign of four arms of constant width; each arm is a plate
whose section in its own radial-vertical plane (radial coordinate s from the vertical axis,
height z) is this polygon::

    z ^
      |_______ hub
      |___    \_
          \_    \_             upper arm
            \_    \_
              \     |  elbow face (cable attachment at its centre, s = radius)
         hole /     |
            _/    _/
      _____/    _/             lower arm
      |       _/
      |______/  base
      +-----------------------> s

The base plate (fixed), four lower arms going out and up to the elbows, four upper arms
going in and up to the top hub, whose centre is the end effector. The four plates overlap
in the central square ``|x|, |y| <= arm_width / 2``, which is solid in the base and the
hub and hollow in between, as in the paper's robot.

All lengths are mm, in the placed frame (z up). The defaults reproduce the paper's robot's
proportions: base bottom at z = -37, end effector at (0, 0, 125), elbows at radius 97 and
z = 45, cables pulled towards (±10, 0, 30) / (0, ±10, 30); volume ≈ 3.9e5 mm³ (paper:
3.92e5 mm³). With the paper's material (E = 450 kPa, ν = 0.45, 0.5 kg) and resolution 8.5
(1,734 nodes) the end effector settles 5.8 mm below its rest position under gravity
(paper's mesh: 10.4 mm) and one cable at 1,000 mN moves it 7.1–7.4 mm sideways, away
from that cable's arm (paper's mesh, linear estimate: ~4.5 mm). The default resolution is
9.1 (1,592 nodes): its step matrix factorises with much less fill than at 8.5, so a FEM step
is markedly cheaper.

The mesh is deterministic: the same options give identical arrays, in this process or
another one, for a given gmsh version (gmsh runs single-threaded with every option that
affects the mesh set explicitly). Meshing is cheap next to a simulation, which is why the
mesh is made at run time instead of being stored.

The pneumatic finger
--------------------
``generator = "pneufinger"``: a PneuNet-like finger along −x from its fixed base block at
x = 0 (height along +y, width along z), after SoftRobots' PneuNet finger. A bottom slab
(its lowest ``layer_thickness`` a stiffer layer) carries a row of ``chambers`` blocks
separated by gaps; each block holds a box chamber, and a channel in the slab joins the
chambers into one closed cavity. The cavity's surface is the mesh's own inner boundary (its
vertices are mesh nodes), given to the robot as the generated surface ``"cavity"``.
Pressurised, the chamber walls push the blocks apart along the top while the stiff bottom
layer resists, so the finger curls towards −y::

    y ^   ____   ____   ____   ____
      |  | __ | | __ | | __ | | __ |  base
      |  ||  || ||  || ||  || ||  ||______
      |  ||__||_||__||_||__||_||__||      |
      |  |  ==========channel=====        |
      |  |________stiff layer_____________|
      +--------------------------------------> x (tip at x = -length, base at 0)
"""

from __future__ import annotations

import math
import numbers
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from softrom.fem.cavity import unique_rows
from softrom.fem.errors import RobotConfigError

__all__ = [
    "GeneratedMesh",
    "DIAMOND_DEFAULTS",
    "DIAMOND_OPTION_HELP",
    "diamond",
    "diamond_outline",
    "PNEUFINGER_DEFAULTS",
    "PNEUFINGER_OPTION_HELP",
    "pneufinger",
    "TRUNK_DEFAULTS",
    "TRUNK_OPTION_HELP",
    "trunk",
    "trunk_cable_points",
    "boundary_faces",
    "mean_ratio",
    "generate",
    "GENERATORS",
]

_OPTIONS_KEY = "robot.generator_options"

#: Default options of the ``diamond`` generator (lengths mm, tension mN).
DIAMOND_DEFAULTS: dict[str, float] = {
    "resolution": 9.1,
    "radius": 97.0,
    "height": 162.0,
    "elbow_height": 82.0,
    "elbow_face": 10.0,
    "arm_width": 24.0,
    "lower_arm_thickness": 20.0,
    "upper_arm_thickness": 13.0,
    "base_radius": 40.0,
    "base_thickness": 27.0,
    "hub_radius": 15.0,
    "hub_thickness": 12.0,
    "base_z": -37.0,
    "fixed_half_width": 15.0,
    "pull_radius": 10.0,
    "pull_height": 67.0,
    "max_tension": 6000.0,
}

#: One line per option of the ``diamond`` generator.
DIAMOND_OPTION_HELP: dict[str, str] = {
    "resolution": "target edge length of the tetrahedra (gmsh characteristic length), mm",
    "radius": "distance of the outer elbow face from the vertical axis, mm",
    "height": "from the bottom of the base to the top of the hub, mm",
    "elbow_height": "height of the elbow centre (cable attachment) above the base bottom, mm",
    "elbow_face": "height of the flat outer elbow face, mm",
    "arm_width": "width of every arm plate (tangential), mm",
    "lower_arm_thickness": "thickness of the lower arms (base to elbow), normal to their axis, mm",
    "upper_arm_thickness": "thickness of the upper arms (elbow to hub), normal to their axis, mm",
    "base_radius": "radial extent of the bottom face of every arm's base, mm",
    "base_thickness": "height of the solid base plate, mm",
    "hub_radius": "radial extent of the top face of every arm's hub, mm",
    "hub_thickness": "height of the solid top hub, mm",
    "base_z": "z of the bottom of the base in the placed frame, mm",
    "fixed_half_width": "half width of the fixed box around the vertical axis, mm",
    "pull_radius": "distance of the cable pull points from the vertical axis, mm",
    "pull_height": "height of the cable pull points above the base bottom, mm",
    "max_tension": "max_tension of every cable, mN",
}

#: Default options of the ``pneufinger`` generator (lengths mm, moduli kPa, pressure kPa).
PNEUFINGER_DEFAULTS: dict[str, float] = {
    "resolution": 3.5,
    "length": 80.0,
    "height": 20.0,
    "width": 16.0,
    "wall": 3.0,
    "layer_thickness": 2.0,
    "channel_height": 3.0,
    "base_length": 8.0,
    "chambers": 5.0,
    "gap": 2.0,
    "layer_young_modulus": 1500.0,
    "max_pressure": 10.0,
}

#: One line per option of the ``pneufinger`` generator.
PNEUFINGER_OPTION_HELP: dict[str, str] = {
    "resolution": "target edge length of the tetrahedra (gmsh characteristic length), mm",
    "length": "finger length along -x from the base face at x = 0, mm",
    "height": "finger height along +y (bottom face at y = 0), mm",
    "width": "finger width along z (centred on z = 0), mm",
    "wall": "wall thickness around every chamber and around the channel, mm",
    "layer_thickness": "thickness of the stiff bottom layer, below the slab's floor wall, mm",
    "channel_height": "height of the channel joining the chambers, mm",
    "base_length": "length of the fixed base block at the root (x in [-base_length, 0]), mm",
    "chambers": "number of chamber blocks (an integer)",
    "gap": "gap between two chamber blocks (and between the first and the base), mm",
    "layer_young_modulus": "Young's modulus of the stiff bottom layer, added to the base "
                           "material's, kPa",
    "max_pressure": "max_pressure of the cavity, kPa",
}

# Options that may be zero or negative (a position, not a length).
_SIGNED_OPTIONS = frozenset({"base_z"})

# Below this resolution the default Diamond has ~1e5 nodes: far beyond what the pipeline
# is meant for, and gmsh takes minutes; it is almost certainly a unit mistake (m vs mm).
_MIN_RESOLUTION = 2.0

# A mean ratio below this is a sliver: the defaults give >= 0.2 at every resolution (>= 0.3
# up to resolution 20), a near-coincidence of two outline features gives < 0.08.
_MIN_QUALITY = 0.1

# Cable names and the direction of their arm, as in the paper: A on +y, B on -x, C on -y,
# D on +x.
_CABLE_DIRECTIONS: tuple[tuple[str, tuple[int, int]], ...] = (
    ("A", (0, 1)),
    ("B", (-1, 0)),
    ("C", (0, -1)),
    ("D", (1, 0)),
)

# gmsh keeps global state: one meshing at a time per process.
_GMSH_LOCK = threading.Lock()


@dataclass(frozen=True)
class GeneratedMesh:
    """A robot mesh made by a generator, already placed (z up, mm).

    Attributes
    ----------
    points : ndarray, shape (N, 3), float64
        Rest positions of the nodes, mm.
    tets : ndarray, shape (E, 4), int64
        Node indices of every tetrahedron, positively oriented
        (det[p1 - p0, p2 - p0, p3 - p0] > 0). Every node is used by some tet.
    defaults : dict
        ``[robot]`` keys that apply when the table does not give them, e.g. ``cables`` (list
        of ``{name, attachment [x, y, z], pull_point [x, y, z], max_tension}``), ``cavities``,
        ``materials``, ``fixed_box`` ``[xmin, ymin, zmin, xmax, ymax, zmax]``,
        ``end_effector`` (node index) and ``measured_nodes`` (end effector first; the Diamond
        then lists the elbow of every cable in cable order).
    name : str
        Generator name.
    options : dict
        The options actually used (the given ones with every default filled in).
    surfaces : dict
        Named surfaces a ``[[robot.cavities]]`` entry may give as its ``surface``: name ->
        ``(vertices (n, 3) mm, triangles (t, 3))``, normals out of the cavity.
    """

    points: np.ndarray
    tets: np.ndarray
    defaults: dict[str, Any]
    name: str = ""
    options: dict[str, Any] = field(default_factory=dict)
    surfaces: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


# --------------------------------------------------------------------------- options


def _resolve_options(options: Mapping[str, Any] | None, defaults: Mapping[str, float],
                     signed: frozenset[str]) -> dict[str, float]:
    """Check option names and values and fill in the defaults."""
    if options is None:
        options = {}
    if not isinstance(options, Mapping):
        raise RobotConfigError(_OPTIONS_KEY,
                               f"must be a table of options, got {type(options).__name__}")
    resolved = dict(defaults)
    for key, value in options.items():
        path = f"{_OPTIONS_KEY}.{key}"
        if key not in defaults:
            known = ", ".join(sorted(defaults))
            raise RobotConfigError(path, f"unknown option (known: {known})")
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise RobotConfigError(path, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise RobotConfigError(path, f"must be finite, got {value}")
        if key not in signed and value <= 0:
            raise RobotConfigError(path, f"must be > 0, got {value:g}")
        resolved[key] = value
    return resolved


def _describe(o: Mapping[str, float]) -> str:
    return ", ".join(f"{k} = {o[k]:g}" for k in DIAMOND_DEFAULTS if k != "max_tension")


def _bad(key: str, message: str) -> RobotConfigError:
    return RobotConfigError(f"{_OPTIONS_KEY}.{key}", message)


# --------------------------------------------------------------------------- geometry


def _intersect(p: np.ndarray, u: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Intersection of the lines p + a u and q + b v (2-D)."""
    a, _ = np.linalg.solve(np.column_stack([u, -v]), q - p)
    return p + a * u


def _left_normal(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def _segments_cross(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> bool:
    """Whether two closed 2-D segments share a point."""
    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 * d2 != 0 and d3 * d4 != 0:
        return True
    # Touching or collinear overlap counts as crossing: the outline would be degenerate.
    def on(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: float) -> bool:
        return d == 0 and min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and \
            min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    return on(q1, q2, p1, d1) or on(q1, q2, p2, d2) or on(p1, p2, q1, d3) or on(p1, p2, q2, d4)


def diamond_outline(options: Mapping[str, Any] | None = None) -> np.ndarray:
    """Section of one Diamond arm in its radial-vertical plane.

    Parameters
    ----------
    options
        Generator options (see :data:`DIAMOND_DEFAULTS`); missing ones take their default.

    Returns
    -------
    ndarray, shape (11, 2)
        Vertices (s, z) of the outline, mm, counter-clockwise: s is the distance along the
        arm's direction from the vertical axis (negative inside the central square), z the
        placed height. Order: base bottom inner/outer, outer elbow bottom/top, hub top
        outer/inner, hub bottom inner, upper-arm inner end, inner elbow, lower-arm inner
        end, base top inner.

    Raises
    ------
    RobotConfigError
        If an option is unknown or invalid, or the options describe no valid robot (the
        message names the options involved).
    """
    o = _resolve_options(options, DIAMOND_DEFAULTS, _SIGNED_OPTIONS)
    return _outline(o)


def _outline(o: Mapping[str, float]) -> np.ndarray:
    half = o["arm_width"] / 2
    zb = o["base_z"]
    zt = zb + o["height"]
    ze = zb + o["elbow_height"]
    e = o["elbow_face"] / 2
    radius = o["radius"]
    t_low, t_up = o["lower_arm_thickness"], o["upper_arm_thickness"]
    z_base_top = zb + o["base_thickness"]
    z_hub_bottom = zt - o["hub_thickness"]

    # Checks in order of "most likely the option the user just changed".
    for key in ("base_radius", "hub_radius", "fixed_half_width", "pull_radius"):
        if o[key] >= radius:
            raise _bad(key, f"must be < radius ({radius:g}), got {o[key]:g}")
    if o["elbow_height"] - e <= o["base_thickness"]:
        raise _bad("elbow_height", "the elbow face must lie above the base plate: need "
                   f"elbow_height - elbow_face/2 > base_thickness, got {o['elbow_height']:g} - "
                   f"{e:g} <= {o['base_thickness']:g}")
    if o["elbow_height"] + e >= o["height"] - o["hub_thickness"]:
        raise _bad("elbow_height", "the elbow face must lie below the hub: need "
                   "elbow_height + elbow_face/2 < height - hub_thickness, got "
                   f"{o['elbow_height']:g} + {e:g} >= {o['height']:g} - {o['hub_thickness']:g}")
    if o["pull_height"] >= o["height"]:
        raise _bad("pull_height", f"must be < height ({o['height']:g}), got {o['pull_height']:g}")

    base_outer = np.array([o["base_radius"], zb])
    elbow_low = np.array([radius, ze - e])
    elbow_high = np.array([radius, ze + e])
    hub_outer = np.array([o["hub_radius"], zt])
    # Lower arm goes up and out: its inside is on the left of base_outer -> elbow_low.
    u_low = (elbow_low - base_outer) / np.linalg.norm(elbow_low - base_outer)
    p_low = base_outer + t_low * _left_normal(u_low)
    # Upper arm goes up and in: its inside is on the left of elbow_high -> hub_outer.
    u_up = (hub_outer - elbow_high) / np.linalg.norm(hub_outer - elbow_high)
    p_up = elbow_high + t_up * _left_normal(u_up)
    horizontal = np.array([1.0, 0.0])
    inner_elbow = _intersect(p_low, u_low, p_up, u_up)
    low_end = _intersect(p_low, u_low, np.array([0.0, z_base_top]), horizontal)
    up_end = _intersect(p_up, u_up, np.array([0.0, z_hub_bottom]), horizontal)

    if not (z_base_top < inner_elbow[1] < z_hub_bottom) or inner_elbow[0] >= radius:
        raise _bad("lower_arm_thickness",
                   f"the arms are too thick: their inner edges meet at (s, z) = "
                   f"({inner_elbow[0]:.1f}, {inner_elbow[1]:.1f}), outside the hole between "
                   f"base and hub (lower_arm_thickness = {t_low:g}, upper_arm_thickness = "
                   f"{t_up:g}; reduce them or increase radius/height)")
    if not -half < low_end[0] < inner_elbow[0]:
        raise _bad("lower_arm_thickness",
                   f"the lower arms' inner edge meets the base top at s = {low_end[0]:.1f}, "
                   f"outside (-arm_width/2, inner elbow) = ({-half:g}, {inner_elbow[0]:.1f}) "
                   f"(lower_arm_thickness = {t_low:g}, base_radius = {o['base_radius']:g}, "
                   f"base_thickness = {o['base_thickness']:g})")
    if not -half < up_end[0] < inner_elbow[0]:
        raise _bad("upper_arm_thickness",
                   f"the upper arms' inner edge meets the hub bottom at s = {up_end[0]:.1f}, "
                   f"outside (-arm_width/2, inner elbow) = ({-half:g}, {inner_elbow[0]:.1f}) "
                   f"(upper_arm_thickness = {t_up:g}, hub_radius = {o['hub_radius']:g}, "
                   f"hub_thickness = {o['hub_thickness']:g})")

    outline = np.array([
        [-half, zb], base_outer, elbow_low, elbow_high, hub_outer, [-half, zt],
        [-half, z_hub_bottom], up_end, inner_elbow, low_end, [-half, z_base_top],
    ])
    n = len(outline)
    for i in range(n):
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue  # adjacent through the closing edge
            if _segments_cross(outline[i], outline[(i + 1) % n], outline[j], outline[(j + 1) % n]):
                raise RobotConfigError(
                    _OPTIONS_KEY, f"the arm outline intersects itself (edges {i} and {j}); "
                    "the geometry options are inconsistent: " + _describe(o))
    return outline


def _to_world(s: np.ndarray, tau: np.ndarray, z: np.ndarray,
              direction: tuple[int, int]) -> np.ndarray:
    """Arm-local (s along the arm, tau across it, z) to world (x, y, z).

    The directions are axis-aligned unit vectors, so the map is exact in floating point
    (no sin/cos round-off: the four arms are exact mirror images).
    """
    cx, cy = direction
    return np.column_stack([s * cx - tau * cy, s * cy + tau * cx, z])


# --------------------------------------------------------------------------- gmsh


# Every gmsh option that changes the mesh, set explicitly so that the result does not
# depend on a user's gmshrc or on an already running gmsh session.
def _gmsh_options(resolution: float) -> dict[str, float]:
    return {
        "General.Terminal": 0,
        "General.Verbosity": 0,
        "General.NumThreads": 1,
        "Geometry.OCCUnionUnify": 1,
        "Geometry.Tolerance": 1e-8,
        "Geometry.ToleranceBoolean": 0,
        "Mesh.MaxNumThreads1D": 1,
        "Mesh.MaxNumThreads2D": 1,
        "Mesh.MaxNumThreads3D": 1,
        "Mesh.Algorithm": 6,
        "Mesh.Algorithm3D": 1,
        "Mesh.ElementOrder": 1,
        "Mesh.MeshSizeMax": resolution,
        "Mesh.MeshSizeMin": 0,
        "Mesh.MeshSizeFactor": 1,
        "Mesh.MeshSizeFromPoints": 1,
        "Mesh.MeshSizeFromCurvature": 0,
        "Mesh.MeshSizeExtendFromBoundary": 1,
        "Mesh.Optimize": 1,
        "Mesh.OptimizeNetgen": 0,
        "Mesh.OptimizeThreshold": 0.3,
        "Mesh.Smoothing": 1,
        "Mesh.RandomFactor": 1e-9,
        "Mesh.RandomFactor3D": 1e-12,
        "Mesh.RandomSeed": 1,
        "Mesh.SaveAll": 0,
    }


@contextmanager
def _gmsh_session(resolution: float) -> Iterator[Any]:
    """A private gmsh model with our options; restores any session the caller had."""
    import gmsh

    with _GMSH_LOCK:
        owner = not gmsh.isInitialized()
        if owner:
            # interruptible=False: no SIGINT handler, so this also works outside the main
            # thread (joblib/dask workers).
            gmsh.initialize(argv=[], readConfigFiles=False, run=False, interruptible=False)
        options = _gmsh_options(resolution)
        previous_model = None if owner else gmsh.model.getCurrent()
        saved = {} if owner else {k: gmsh.option.getNumber(k) for k in options}
        try:
            for key, value in options.items():
                gmsh.option.setNumber(key, value)
            gmsh.model.add("softrom_generator")
            try:
                yield gmsh
            finally:
                gmsh.model.remove()
        finally:
            if owner:
                gmsh.finalize()
            else:
                for key, value in saved.items():
                    gmsh.option.setNumber(key, value)
                if previous_model:
                    gmsh.model.setCurrent(previous_model)


def _mesh_diamond(o: Mapping[str, float], outline: np.ndarray,
                  embedded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Build the four arms with OpenCASCADE, fuse them and mesh the solid.

    ``embedded`` (k, 3) are points that must be mesh nodes (end effector, attachments).
    """
    half = o["arm_width"] / 2
    with _gmsh_session(o["resolution"]) as gmsh:
        occ = gmsh.model.occ
        try:
            arms = []
            for _, direction in _CABLE_DIRECTIONS:
                corners = _to_world(outline[:, 0], np.full(len(outline), -half), outline[:, 1],
                                    direction)
                tags = [occ.addPoint(*c) for c in corners]
                lines = [occ.addLine(tags[i], tags[(i + 1) % len(tags)])
                         for i in range(len(tags))]
                surface = occ.addPlaneSurface([occ.addCurveLoop(lines)])
                cx, cy = direction
                extruded = occ.extrude([(2, surface)], -cy * 2 * half, cx * 2 * half, 0)
                arms += [d for d in extruded if d[0] == 3]
            solid, _ = occ.fuse(arms[:1], arms[1:])
            # Fragmenting with points makes them mesh nodes (embedded in their face).
            points = [(0, occ.addPoint(*p)) for p in embedded]
            occ.fragment(solid, points)
            occ.synchronize()
            n_volumes = len(gmsh.model.getEntities(3))
            if n_volumes == 1:
                gmsh.model.mesh.generate(3)
                node_tags, coords, _ = gmsh.model.mesh.getNodes()
                tet_tags = gmsh.model.mesh.getElementsByType(4)[1]
        except Exception as exc:  # gmsh raises bare Exception with its log message
            raise RobotConfigError(_OPTIONS_KEY, f"gmsh could not mesh the Diamond: {exc} ("
                                   + _describe(o) + ")") from exc
    if n_volumes != 1:
        raise RobotConfigError(_OPTIONS_KEY, f"the four arms do not fuse into one solid "
                               f"({n_volumes} pieces): " + _describe(o))
    if len(tet_tags) == 0:
        raise RobotConfigError(_OPTIONS_KEY, "gmsh made no tetrahedra: " + _describe(o))
    node_tags = np.asarray(node_tags, dtype=np.int64)
    coords = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    tets = np.asarray(tet_tags, dtype=np.int64).reshape(-1, 4)
    return _compact(node_tags, coords, tets)


def _compact(node_tags: np.ndarray, coords: np.ndarray,
             tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the nodes used by tets (in gmsh tag order), index from 0, orient positively."""
    order = np.argsort(node_tags, kind="stable")
    node_tags, coords = node_tags[order], coords[order]
    used = np.unique(tets)
    points = coords[np.searchsorted(node_tags, used)]
    tets = np.searchsorted(used, tets)
    p = points[tets]
    det = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    flip = det < 0
    tets[flip] = tets[flip][:, [0, 1, 3, 2]]
    return np.ascontiguousarray(points), np.ascontiguousarray(tets)


def mean_ratio(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Mean-ratio shape quality of every tetrahedron.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Node coordinates, mm.
    tets : ndarray, shape (E, 4)
        Node indices.

    Returns
    -------
    ndarray, shape (E,)
        12 (3|V|)^(2/3) / (sum of squared edge lengths): 1 for a regular tet, 0 for a flat one.
    """
    p = np.asarray(points, dtype=np.float64)[np.asarray(tets)]
    volume = np.abs(np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]),
                              p[:, 3] - p[:, 0])) / 6
    pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    squared = sum(np.einsum("ij,ij->i", p[:, a] - p[:, b], p[:, a] - p[:, b]) for a, b in pairs)
    return 12 * (3 * volume) ** (2 / 3) / squared


# --------------------------------------------------------------------------- generators


def diamond(options: Mapping[str, Any] | None = None) -> GeneratedMesh:
    """Mesh the parametric Diamond robot.

    Parameters
    ----------
    options
        ``[robot.generator_options]``; every key of :data:`DIAMOND_DEFAULTS` may be given
        (lengths in mm, ``max_tension`` in mN), the others take their default.

    Returns
    -------
    GeneratedMesh
        ``points`` (N, 3) mm, placed (z up, base at the bottom); ``tets`` (E, 4); defaults:
        cables A (+y), B (-x), C (-y), D (+x), each attached at the centre of its arm's outer
        elbow face (a mesh node) and pulled towards a point at ``pull_radius`` from the axis,
        ``pull_height`` above the base bottom; ``fixed_box`` the central part of the base;
        ``end_effector`` the node at the centre of the hub's top face; ``measured_nodes``
        the end effector and the four elbow (attachment) nodes.

    Raises
    ------
    RobotConfigError
        (a ``ValueError``) for an unknown option, a non-numeric, non-finite or non-positive
        value, or options that describe no valid robot; the message names the key, e.g.
        ``robot.generator_options.resolution: must be > 0, got -1``.
    """
    o = _resolve_options(options, DIAMOND_DEFAULTS, _SIGNED_OPTIONS)
    if o["resolution"] < _MIN_RESOLUTION:
        raise _bad("resolution", f"must be >= {_MIN_RESOLUTION:g} mm (finer meshes have more "
                   f"than ~1e5 nodes; lengths are in mm), got {o['resolution']:g}")
    outline = _outline(o)
    zb = o["base_z"]
    top = np.array([0.0, 0.0, zb + o["height"]])
    elbow_z = zb + o["elbow_height"]
    attachments = np.array([[o["radius"] * cx, o["radius"] * cy, elbow_z]
                            for _, (cx, cy) in _CABLE_DIRECTIONS])
    pulls = np.array([[o["pull_radius"] * cx, o["pull_radius"] * cy, zb + o["pull_height"]]
                      for _, (cx, cy) in _CABLE_DIRECTIONS])
    embedded = np.vstack([top, attachments])

    points, tets = _mesh_diamond(o, outline, embedded)
    quality = float(mean_ratio(points, tets).min())
    if quality < _MIN_QUALITY:
        warnings.warn(f"diamond mesh has poor tetrahedra (smallest mean ratio {quality:.3f} < "
                      f"{_MIN_QUALITY:g}): the options make a feature much smaller than "
                      f"resolution = {o['resolution']:g} mm (e.g. an inner arm edge meeting the "
                      "base or hub next to a neighbouring arm's side)", stacklevel=3)

    # The embedded points are nodes; find them (exactly, up to gmsh's round-off).
    dist = np.linalg.norm(points[None, :, :] - embedded[:, None, :], axis=2)
    nodes = np.argmin(dist, axis=1)
    worst = float(dist[np.arange(len(embedded)), nodes].max())
    if worst > 1e-6 * max(1.0, o["radius"]):
        raise RuntimeError(f"gmsh did not keep the embedded points as nodes (off by {worst} mm)")
    end_effector, elbows = int(nodes[0]), [int(n) for n in nodes[1:]]

    f = o["fixed_half_width"]
    # 1 mm margins: the box is inclusive and must hold the bottom and top faces of the base
    # plate, but nothing of the lower arms (which start at s > base top's inner end).
    fixed_box = [-f, -f, zb - 1.0, f, f, zb + o["base_thickness"] + 1.0]
    cables = [
        {"name": name, "attachment": attachments[k].tolist(), "pull_point": pulls[k].tolist(),
         "max_tension": o["max_tension"]}
        for k, (name, _) in enumerate(_CABLE_DIRECTIONS)
    ]
    defaults = {
        "cables": cables,
        "fixed_box": fixed_box,
        "end_effector": end_effector,
        "measured_nodes": [end_effector, *elbows],
    }
    return GeneratedMesh(points=points, tets=tets, defaults=defaults, name="diamond", options=o)


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """The faces of a tet mesh used by one tet only, oriented out of the mesh.

    Parameters
    ----------
    tets : ndarray, shape (E, 4)
        Positively oriented tets.

    Returns
    -------
    ndarray, shape (F, 3), int64
        Node indices of every boundary triangle; its normal (p1 − p0) × (p2 − p0) points
        out of the tet it belongs to.
    """
    tets = np.asarray(tets, dtype=np.int64)
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]],
                            tets[:, [0, 2, 1]]])
    _, inverse, counts = unique_rows(np.sort(faces, axis=1))
    return np.ascontiguousarray(faces[counts[inverse] == 1])


def _pneufinger_boxes(o: Mapping[str, float]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Boxes of the body and of the cavity, each ``[xmin, ymin, zmin, xmax, ymax, zmax]``.

    Body: the base block, the slab and every chamber block; cavity: every chamber and the
    channel.
    """
    length, height, half, wall = o["length"], o["height"], o["width"] / 2, o["wall"]
    n, gap, base = int(o["chambers"]), o["gap"], o["base_length"]
    floor = o["layer_thickness"] + wall                     # bottom of channel and chambers
    slab = floor + o["channel_height"] + wall
    block = (length - base - n * gap) / n
    body = [np.array([-base, 0.0, -half, 0.0, height, half]),
            np.array([-length, 0.0, -half, -base, slab, half])]
    cavity = []
    for i in range(n):
        right = -base - gap - i * (block + gap)
        body.append(np.array([right - block, 0.0, -half, right, height, half]))
        cavity.append(np.array([right - block + wall, floor, -half + wall, right - wall,
                                height - wall, half - wall]))
    cavity.append(np.array([cavity[-1][0], floor, -half + wall, cavity[0][3],
                            floor + o["channel_height"], half - wall]))
    return body, cavity


def _mesh_solid(build: Callable[[Any], None], resolution: float, what: str
                ) -> tuple[np.ndarray, np.ndarray]:
    """Tet mesh of the solid ``build(occ)`` makes with gmsh's OpenCASCADE kernel.

    Returns ``points`` (N, 3) and positively oriented ``tets`` (E, 4) of the used nodes;
    a gmsh failure is a :class:`RobotConfigError` naming ``what``.
    """
    with _gmsh_session(resolution) as gmsh:
        try:
            build(gmsh.model.occ)
            gmsh.model.occ.synchronize()
            gmsh.model.mesh.generate(3)
            node_tags, coords, _ = gmsh.model.mesh.getNodes()
            tet_tags = gmsh.model.mesh.getElementsByType(4)[1]
        except Exception as exc:  # gmsh raises bare Exception with its log message
            raise RobotConfigError(_OPTIONS_KEY, f"gmsh could not mesh {what}: {exc}") from exc
    return _compact(np.asarray(node_tags, dtype=np.int64),
                    np.asarray(coords, dtype=np.float64).reshape(-1, 3),
                    np.asarray(tet_tags, dtype=np.int64).reshape(-1, 4))


def pneufinger(options: Mapping[str, Any] | None = None) -> GeneratedMesh:
    """Mesh the built-in pneumatic finger: a box with an internal box cavity.

    Parameters
    ----------
    options
        ``[robot.generator_options]``; every key of :data:`PNEUFINGER_DEFAULTS` may be given,
        the others take their default.

    Returns
    -------
    GeneratedMesh
        ``points`` (N, 3) mm and ``tets`` (E, 4); ``surfaces`` ``{"cavity": (vertices (n, 3),
        triangles (t, 3))}``, the cavity's boundary with its normals into the material;
        defaults: ``cavities`` (one, ``"cavity"``, on that surface), ``materials`` (the
        stiff bottom layer, ``y <= layer_thickness``, selected by centroid), ``fixed_box``
        (the base block), ``end_effector`` (the node at the centre of the tip face) and
        ``measured_nodes`` (the end effector).

    Raises
    ------
    RobotConfigError
        For an unknown or non-positive option, or walls that leave no cavity.
    """
    o = _resolve_options(options, PNEUFINGER_DEFAULTS, frozenset())
    if o["chambers"] != int(o["chambers"]):
        raise _bad("chambers", f"must be an integer, got {o['chambers']:g}")
    body, cavity = _pneufinger_boxes(o)
    for box in [*body, *cavity]:
        if (box[3:] - box[:3] <= o["resolution"] / 2).any():
            raise _bad("length", "the walls, gaps and chambers leave a part thinner than half "
                       f"a resolution ({box.round(3).tolist()}): make the finger longer or "
                       "higher, or the walls thinner")
    if o["height"] - o["wall"] <= body[1][4]:
        raise _bad("height", f"{o['height']:g} mm leaves no chamber above the slab "
                   f"({body[1][4]:g} mm high)")
    tip = np.array([-o["length"], o["height"] / 2, 0.0])
    def build(occ: Any) -> None:
        boxes = [occ.addBox(*b[:3], *(b[3:] - b[:3])) for b in body]
        outer, _ = occ.fuse([(3, boxes[0])], [(3, t) for t in boxes[1:]])
        holes = [occ.addBox(*b[:3], *(b[3:] - b[:3])) for b in cavity]
        inner, _ = occ.fuse([(3, holes[0])], [(3, t) for t in holes[1:]])
        solid, _ = occ.cut(outer, inner)
        occ.fragment(solid, [(0, occ.addPoint(*tip))])

    points, tets = _mesh_solid(build, o["resolution"], "the pneumatic finger")
    faces = boundary_faces(tets)
    centroid = points[faces].mean(axis=1)
    tol = 1e-6 * o["length"]
    on_cavity = np.zeros(len(faces), dtype=bool)
    for box in cavity:
        on_cavity |= ((centroid >= box[:3] - tol) & (centroid <= box[3:] + tol)).all(axis=1)
    # out of the mesh is into the cavity: reversed, the normals point into the material
    cavity_faces = faces[on_cavity][:, [0, 2, 1]]
    used, triangles = np.unique(cavity_faces, return_inverse=True)
    surface = (points[used], triangles.reshape(-1, 3).astype(np.int64))
    end_effector = int(np.argmin(np.linalg.norm(points - tip, axis=1)))
    if np.linalg.norm(points[end_effector] - tip) > 1e-6 * o["length"]:
        raise RuntimeError("gmsh did not keep the tip point as a node")
    half = o["width"] / 2
    defaults = {
        "cavities": [{"name": "cavity", "surface": "cavity", "max_pressure": o["max_pressure"]}],
        "materials": [{"name": "layer", "young_modulus": o["layer_young_modulus"],
                       "strict": False,
                       "box": [-o["length"] - 1.0, -1.0, -half - 1.0, 1.0,
                               o["layer_thickness"], half + 1.0]}],
        "fixed_box": [-o["base_length"], -1.0, -half - 1.0, 1.0, o["height"] + 1.0, half + 1.0],
        "end_effector": end_effector,
        "measured_nodes": [end_effector],
    }
    return GeneratedMesh(points=points, tets=tets, defaults=defaults, name="pneufinger",
                         options=o, surfaces={"cavity": surface})


# ----------------------------------------------------------------------------- the Trunk

#: Options of the built-in Trunk (``[robot.generator_options]``), mm unless noted. The
#: defaults are SoftRobots' Trunk: a cone frustum 195 mm long from radius 13 to 5, eight
#: cables in the scene's construction.
TRUNK_DEFAULTS: dict[str, float] = {
    "resolution": 4.5,
    "length": 195.0,
    "base_radius": 13.0,
    "tip_radius": 5.0,
    "cable_base_radius": 10.0,
    "cable_tip_radius": 2.0,
    "fixed_length": 20.0,
    "max_tension": 800.0,
}

#: What every Trunk option means (for the config reference).
TRUNK_OPTION_HELP: dict[str, str] = {
    "resolution": "target edge length of the tetrahedra (gmsh characteristic length), mm",
    "length": "from the fixed base (z = 0) to the tip face, along +z, mm",
    "base_radius": "radius of the base face, mm",
    "tip_radius": "radius of the tip face, mm",
    "cable_base_radius": "distance of the cables from the axis at the base (the scene's a), mm",
    "cable_tip_radius": "distance of the cables' line from the axis at full length (b), mm",
    "fixed_length": "the base's first millimetres held by the base springs, mm",
    "max_tension": "largest tension of every cable, mN",
}


def trunk_cable_points(length: float = 195.0, a: float = 10.0, b: float = 2.0
                       ) -> list[tuple[str, np.ndarray]]:
    """The Trunk's eight cables as SoftRobots' scene builds them, in its order.

    Cable i of each group (θ = 1.57 i rad about z) starts at the base on the axis' side
    ((0, a, 0), (−a, 0, 0), (0, −a, 0), (a, 0, 0), not rotated again) and runs through pairs
    of points 6 mm apart along the line from radius a at the base towards radius b at full
    length, one pair every 17.5 mm (scaled with ``length``) from z = 21: the long cables
    (cableL0–3) through all ten pairs, the short ones (cableS0–3) through the first
    four pairs and one more point.

    Returns
    -------
    list of (name, points (n, 3) mm)
    """
    scale = length / 195.0
    d = np.array([0.0, b - a, length]) / np.linalg.norm([0.0, b - a, length])
    firsts = [(0.0, a, 0.0), (-a, 0.0, 0.0), (0.0, -a, 0.0), (a, 0.0, 0.0)]
    out: dict[str, list[tuple[str, np.ndarray]]] = {"L": [], "S": []}
    for i in range(4):
        th = 1.57 * i
        rot = np.array([[np.cos(th), -np.sin(th), 0.0], [np.sin(th), np.cos(th), 0.0],
                        [0.0, 0.0, 1.0]])
        path = [np.array(firsts[i])]
        for k in range(0, 20, 2):
            s = 17.5 * scale * k / 2
            for z0 in (21.0, 27.0):
                path.append(rot @ np.array([d[0], d[1] * s + a, d[2] * s + z0 * scale]))
        out["L"].append((f"cableL{i}", np.array(path)))
        out["S"].append((f"cableS{i}", np.array(path[:10])))
    return out["L"] + out["S"]


def trunk(options: Mapping[str, Any] | None = None) -> GeneratedMesh:
    """Mesh the built-in Trunk: a cone frustum along +z with eight routed cables.

    Parameters
    ----------
    options
        ``[robot.generator_options]``; every key of :data:`TRUNK_DEFAULTS` may be given, the
        others take their default.

    Returns
    -------
    GeneratedMesh
        ``points`` (N, 3) mm and ``tets`` (E, 4); defaults: ``cables`` (the scene's eight,
        :func:`trunk_cable_points`), ``fixed_box`` (the first ``fixed_length`` mm),
        ``end_effector`` (the node at the centre of the tip face) and ``measured_nodes``
        (the end effector).

    Raises
    ------
    RobotConfigError
        For an unknown or non-positive option, or cables that leave the body.
    """
    o = _resolve_options(options, TRUNK_DEFAULTS, frozenset())
    if o["tip_radius"] > o["base_radius"]:
        raise _bad("tip_radius", f"{o['tip_radius']:g} mm exceeds base_radius "
                   f"{o['base_radius']:g} mm: the Trunk tapers towards its tip")
    cables = trunk_cable_points(o["length"], o["cable_base_radius"], o["cable_tip_radius"])
    for name, pts in cables:
        z = pts[:, 2]
        body = o["base_radius"] + (o["tip_radius"] - o["base_radius"]) * z / o["length"]
        if (np.hypot(pts[:, 0], pts[:, 1]) >= body - o["resolution"] / 4).any():
            raise _bad("cable_base_radius", f"cable {name} leaves the body (or runs within a "
                       f"quarter resolution of its surface): lower cable_base_radius / "
                       f"cable_tip_radius or widen the Trunk")
    tip = np.array([0.0, 0.0, o["length"]])
    def build(occ: Any) -> None:
        cone = occ.addCone(0.0, 0.0, 0.0, 0.0, 0.0, o["length"], o["base_radius"],
                           o["tip_radius"])
        occ.fragment([(3, cone)], [(0, occ.addPoint(*tip))])

    points, tets = _mesh_solid(build, o["resolution"], "the Trunk")
    end_effector = int(np.argmin(np.linalg.norm(points - tip, axis=1)))
    if np.linalg.norm(points[end_effector] - tip) > 1e-6 * o["length"]:
        raise RuntimeError("gmsh did not keep the tip point as a node")
    r = o["base_radius"] + 1.0
    defaults = {
        "cables": [{"name": name, "points": pts.tolist(), "max_tension": o["max_tension"]}
                   for name, pts in cables],
        "fixed_box": [-r, -r, -1.0, r, r, o["fixed_length"]],
        "end_effector": end_effector,
        "measured_nodes": [end_effector],
    }
    return GeneratedMesh(points=points, tets=tets, defaults=defaults, name="trunk", options=o)


#: Generator name -> function(options) -> GeneratedMesh.
GENERATORS: dict[str, Callable[[Mapping[str, Any] | None], GeneratedMesh]] = {
    "diamond": diamond,
    "pneufinger": pneufinger,
    "trunk": trunk,
}


def generate(name: str, options: Mapping[str, Any] | None = None) -> GeneratedMesh:
    """Mesh a built-in robot.

    Parameters
    ----------
    name
        Generator name, a key of :data:`GENERATORS` (the ``robot.generator`` config value).
    options
        Its options (the ``[robot.generator_options]`` table); None or {} for the defaults.

    Returns
    -------
    GeneratedMesh
        Placed mesh (``points`` (N, 3) mm, ``tets`` (E, 4) positively oriented) and the
        robot keys it implies (``defaults``).

    Raises
    ------
    RobotConfigError
        (a ``ValueError``) naming ``robot.generator`` for an unknown name, or
        ``robot.generator_options.<key>`` for a bad option.
    """
    if not isinstance(name, str) or name not in GENERATORS:
        known = ", ".join(sorted(GENERATORS))
        raise RobotConfigError("robot.generator", f"unknown generator {name!r} (known: {known})")
    return GENERATORS[name](options)
