"""The robot description: placed mesh, materials, mass, fixed base, actuators, sensors.

:func:`load_robot` turns a complete ``[robot]`` table into a validated, immutable
:class:`Robot`. The table's keys, types, defaults and ranges are declared and checked by
:mod:`softrom.core.robot_table` (``robot_table(raw)`` completes a table as written); this
module checks what needs the mesh: node indices, points inside the body, boxes that select
nodes or tets, the generator's own defaults. Every problem raises
:class:`~softrom.fem.errors.RobotConfigError` naming its key path.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from softrom.fem.cavity import (
    INSIDE_TOLERANCE,
    Cavity,
    check_surface,
    read_surface,
    surface_volume,
    tie_points,
)
from softrom.fem.errors import MeshError, RobotConfigError
from softrom.fem.mesh import check_mesh, place, read_mesh

_ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


@dataclass(frozen=True, eq=False)
class Cable:
    """One cable: a tension u (mN) along a path through the body (docs/fem.md §7).

    The cable runs from its pull point P (fixed in space; optional) through the points
    p_0 … p_{n−1}, each tied to the mesh by fixed barycentric weights, and slides freely
    through them. A single-point cable (``attachment`` in the config) has n = 1 and a pull
    point.

    Attributes
    ----------
    name : str
    attachment : ndarray, shape (3,)
        First cable point p_0 at rest, mm (scene coordinates): the attachment of a
        single-point cable.
    pull_point : ndarray, shape (3,), or None
        Fixed point the cable is pulled from, mm; None when the cable starts on the body.
    max_tension : float
        Largest tension the actuator gives, mN (a bound for planners; the plant does not clip).
    tet : int
        Tet the first point is tied to.
    nodes : ndarray, shape (4,), int64
        Nodes of that tet.
    weights : ndarray, shape (4,)
        Barycentric weights of the first point in that tet at rest (may be negative when the
        point lies outside the mesh); they sum to 1.
    points : ndarray, shape (n, 3)
        All cable points at rest, mm, in order from the pull end; default ``attachment``.
    point_tets : ndarray, shape (n,), int64
        Tet each point is tied to.
    point_nodes : ndarray, shape (n, 4), int64
        Nodes of those tets.
    point_weights : ndarray, shape (n, 4)
        Barycentric weights of each point in its tet at rest (rows sum to 1).
    """

    name: str
    attachment: np.ndarray
    pull_point: np.ndarray | None
    max_tension: float
    tet: int
    nodes: np.ndarray
    weights: np.ndarray
    points: np.ndarray = None          # type: ignore[assignment]
    point_tets: np.ndarray = None      # type: ignore[assignment]
    point_nodes: np.ndarray = None     # type: ignore[assignment]
    point_weights: np.ndarray = None   # type: ignore[assignment]

    def __post_init__(self) -> None:
        # A cable built from the single-point attributes alone is the one-point cable.
        defaults = {"points": np.asarray(self.attachment, dtype=np.float64).reshape(1, 3),
                    "point_tets": np.array([self.tet], dtype=np.int64),
                    "point_nodes": np.asarray(self.nodes, dtype=np.int64).reshape(1, 4),
                    "point_weights": np.asarray(self.weights, dtype=np.float64).reshape(1, 4)}
        for key, value in defaults.items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)

    @property
    def n_points(self) -> int:
        """Number n of cable points on the body."""
        return len(self.points)


@dataclass(frozen=True, eq=False)
class Material:
    """A stiffness layer: a second corotational force field on the tets a box selects.

    The selected tets carry both the base material and this one: their element stiffness
    (and force) is the sum of the two (docs/fem.md §4, material layers).

    Attributes
    ----------
    name : str
    box : ndarray, shape (6,)
        ``[xmin, ymin, zmin, xmax, ymax, zmax]``, mm, placed coordinates, bounds inclusive.
    young_modulus : float
        The layer's own modulus, kPa (added to the base material's).
    poisson_ratio : float
    strict : bool
        True: a tet is selected when all four of its nodes are in the box; False: when its
        centroid is (SOFA's ``BoxROI`` ``strict``).
    tets : ndarray, shape (k,), int64
        Indices into :attr:`Robot.tets` of the selected tets, ascending (k ≥ 1).
    """

    name: str
    box: np.ndarray
    young_modulus: float
    poisson_ratio: float
    strict: bool
    tets: np.ndarray

    def __post_init__(self) -> None:
        for arr in (self.box, self.tets):
            arr.setflags(write=False)


@dataclass(frozen=True)
class Input:
    """One input of a robot: a cable tension or a cavity pressure.

    Attributes
    ----------
    name : str
        The cable's or cavity's name.
    unit : str
        ``"mN"`` (cable tension) or ``"kPa"`` (cavity pressure).
    lower, upper : float
        Admissible range [lower, upper] in ``unit``: [0, max_tension] or [0, max_pressure].
    kind : str
        ``"cable"`` or ``"cavity"``.
    """

    name: str
    unit: str
    lower: float
    upper: float
    kind: str


@dataclass(frozen=True, eq=False)
class Robot:
    """A validated robot, everything in scene coordinates and SI-mm units.

    Attributes
    ----------
    name : str
    points : ndarray, shape (N, 3)
        Placed rest positions, mm.
    tets : ndarray, shape (E, 4), int64
    young_modulus : float
        kPa.
    poisson_ratio : float
    total_mass : float
        kg, lumped equally on all N nodes.
    rayleigh_mass, rayleigh_stiffness : float
        Rayleigh damping D = α M + β K (α in 1/s, β in s).
    dt : float
        Time step, s.
    gravity : ndarray, shape (3,)
        mm/s².
    fixed_nodes : ndarray, shape (k,), int64
        Nodes held by the base springs.
    fixed_stiffness : float
        Base spring stiffness, mN/mm.
    end_effector : int
    measured_nodes : ndarray, shape (k,), int64
        Nodes whose [v; q] the estimators measure, the end effector first.
    cables : tuple of Cable
    source : str
        Mesh file or generator the geometry came from.
    materials : tuple of Material
        Stiffness layers added on subsets of the tets, in config order (empty: one material).
    cavities : tuple of Cavity
        Pneumatic cavities, in config order.

    Notes
    -----
    The inputs u of the robot (:attr:`inputs`) are its cables, then its cavities, each
    group in config order: u = [tension of every cable (mN); pressure of every cavity (kPa)].
    """

    name: str
    points: np.ndarray
    tets: np.ndarray
    young_modulus: float
    poisson_ratio: float
    total_mass: float
    rayleigh_mass: float
    rayleigh_stiffness: float
    dt: float
    gravity: np.ndarray
    fixed_nodes: np.ndarray
    fixed_stiffness: float
    end_effector: int
    measured_nodes: np.ndarray
    cables: tuple[Cable, ...]
    source: str = ""
    materials: tuple[Material, ...] = ()
    cavities: tuple[Cavity, ...] = ()
    digest: str = field(init=False)

    def __post_init__(self) -> None:
        for arr in (self.points, self.tets, self.gravity, self.fixed_nodes, self.measured_nodes):
            arr.setflags(write=False)
        object.__setattr__(self, "digest", self._compute_digest())

    @property
    def n_nodes(self) -> int:
        """Number of nodes N."""
        return len(self.points)

    @property
    def inputs(self) -> tuple[Input, ...]:
        """The m inputs: every cable (mN), then every cavity (kPa), each in config order."""
        return (tuple(Input(c.name, "mN", 0.0, c.max_tension, "cable") for c in self.cables)
                + tuple(Input(c.name, "kPa", 0.0, c.max_pressure, "cavity")
                        for c in self.cavities))

    @property
    def input_upper(self) -> np.ndarray:
        """Upper bound of every input, shape (m,): max_tension (mN) or max_pressure (kPa)."""
        return np.array([i.upper for i in self.inputs], dtype=np.float64)

    @property
    def n_inputs(self) -> int:
        """Number m of inputs (cables + cavities)."""
        return len(self.cables) + len(self.cavities)

    def _compute_digest(self) -> str:
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.points, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.tets, dtype="<i8").tobytes())
        h.update(np.ascontiguousarray(self.fixed_nodes, dtype="<i8").tobytes())
        params = {
            "young_modulus": self.young_modulus, "poisson_ratio": self.poisson_ratio,
            "total_mass": self.total_mass, "rayleigh_mass": self.rayleigh_mass,
            "rayleigh_stiffness": self.rayleigh_stiffness, "dt": self.dt,
            "gravity": self.gravity.tolist(), "fixed_stiffness": self.fixed_stiffness,
            "end_effector": self.end_effector, "measured_nodes": self.measured_nodes.tolist(),
            "cables": [_cable_digest(c) for c in self.cables],
        }
        if self.materials:      # absent without layers: those digests stay what they were
            params["materials"] = [
                {"name": m.name, "box": m.box.tolist(), "young_modulus": m.young_modulus,
                 "poisson_ratio": m.poisson_ratio, "strict": m.strict, "tets": m.tets.tolist()}
                for m in self.materials]
        if self.cavities:       # likewise absent without cavities
            params["cavities"] = [
                {"name": c.name, "max_pressure": c.max_pressure, "flipped": c.flipped,
                 "tets": c.tets.tolist()} for c in self.cavities]
            for c in self.cavities:
                h.update(np.ascontiguousarray(c.vertices, dtype="<f8").tobytes())
                h.update(np.ascontiguousarray(c.triangles, dtype="<i8").tobytes())
                h.update(np.ascontiguousarray(c.weights, dtype="<f8").tobytes())
        h.update(json.dumps(params, sort_keys=True, separators=(",", ":")).encode())
        return h.hexdigest()


def _cable_digest(c: Cable) -> dict[str, Any]:
    """What of a cable the robot digest covers."""
    # A single-point cable with a pull point keeps the entry it always had, so that the
    # digest of a robot with only such cables does not change; every other cable adds its
    # whole path.
    entry: dict[str, Any] = {
        "name": c.name, "attachment": c.attachment.tolist(),
        "pull_point": None if c.pull_point is None else c.pull_point.tolist(),
        "max_tension": c.max_tension, "tet": c.tet, "weights": c.weights.tolist()}
    if c.n_points > 1 or c.pull_point is None:
        entry.update(points=c.points.tolist(), point_tets=c.point_tets.tolist(),
                     point_weights=c.point_weights.tolist())
    return entry


# ----------------------------------------------------------------------------- parsing

_COMPLETE = ("load_robot takes a complete [robot] table: softrom.core.robot_table.robot_table "
             "fills in the defaults")


def _get(table: Mapping[str, Any], key: str, path: str) -> Any:
    """``table[key]``; a key the complete table lacks is named with its path."""
    try:
        return table[key]
    except KeyError:
        raise RobotConfigError(f"{path}.{key}", f"missing ({_COMPLETE})") from None


def _array(value: Any, key: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise RobotConfigError(key, f"expected shape {shape}, got {arr.shape}")
    return arr


def _index(value: Any, key: str, n: int) -> int:
    if not 0 <= value < n:
        raise RobotConfigError(key, f"node index {value} out of range 0..{n - 1}")
    return int(value)


def _box(value: Any, key: str) -> np.ndarray:
    box = _array(value, key, (6,))
    if (box[:3] > box[3:]).any():
        raise RobotConfigError(key, f"min corner {box[:3].tolist()} exceeds max corner "
                               f"{box[3:].tolist()}")
    return box


def _expand_mesh_path(value: str, base_dir: Path) -> Path:
    """Expand ``${VAR}`` / ``${VAR:-fallback}`` and resolve against ``base_dir``."""

    def sub(match: re.Match[str]) -> str:
        var, fallback = match.group(1), match.group(2)
        env = os.environ.get(var)
        if env:
            return env
        if fallback is not None and (base_dir / fallback).exists():
            return str((base_dir / fallback).resolve())
        hint = f" and the fallback {fallback!r} does not exist" if fallback is not None else ""
        raise RobotConfigError("robot.mesh", f"environment variable {var} is not set{hint}; "
                               f"pass --mesh PATH or set {var} to the mesh file")

    expanded = _ENV.sub(sub, value)
    path = Path(expanded).expanduser()
    return path if path.is_absolute() else base_dir / path


def _attacher(points: np.ndarray, tets: np.ndarray
              ) -> Callable[[np.ndarray], tuple[int, np.ndarray]]:
    """A function tying a point p (3,) to the mesh as SOFA does: (tet, barycentric weights).

    The first tet containing p (all weights >= −1e-12), else the tet whose centroid is nearest
    (SOFA's BarycentricMapping rule for a mesh topology), with its extrapolated weights.
    """
    x = points[tets]                                     # (E, 4, 3)
    d = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    centroids = x.mean(axis=1)

    def attach(p: np.ndarray) -> tuple[int, np.ndarray]:
        lam = np.linalg.solve(d, (p - x[:, 0])[:, :, None])[:, :, 0]   # (E, 3)
        w = np.column_stack([1.0 - lam.sum(axis=1), lam])
        inside = np.flatnonzero((w >= -1e-12).all(axis=1))
        if inside.size:
            e = int(inside[0])
        else:
            e = int(np.argmin(np.linalg.norm(centroids - p, axis=1)))
        return e, w[e]

    return attach


def _cable_points(entry: Mapping[str, Any], key: str) -> tuple[np.ndarray, list[str]]:
    """The cable's points (n, 3) and the key path of each, from ``attachment`` or ``points``."""
    if entry.get("points") is None:
        return _array(_get(entry, "attachment", key), f"{key}.attachment", (3,))[None, :], \
            [f"{key}.attachment"]
    raw = entry["points"]
    keys = [f"{key}.points[{j}]" for j in range(len(raw))]
    return np.array([_array(v, k, (3,)) for v, k in zip(raw, keys, strict=True)]), keys


def _cables(raw: list[Mapping[str, Any]], points: np.ndarray, tets: np.ndarray,
            max_distance: float) -> tuple[Cable, ...]:
    cables: list[Cable] = []
    attach = _attacher(points, tets)
    for i, entry in enumerate(raw):
        key = f"robot.cables[{i}]"
        name = _get(entry, "name", key)
        pts, keys = _cable_points(entry, key)
        pull = entry.get("pull_point")
        pull = None if pull is None else _array(pull, f"{key}.pull_point", (3,))
        tension = float(_get(entry, "max_tension", key))
        # A zero-length segment has no direction: its force would be 0/0.
        if pull is not None and np.linalg.norm(pull - pts[0]) < 1e-9:
            what = "attachment" if entry.get("points") is None else "first point (points[0])"
            raise RobotConfigError(f"{key}.pull_point", f"coincides with the {what}")
        for j in range(1, len(pts)):
            if np.linalg.norm(pts[j] - pts[j - 1]) < 1e-9:
                raise RobotConfigError(keys[j], f"{pts[j].tolist()} coincides with the "
                                       f"previous point")
        tied = []
        for p, k in zip(pts, keys, strict=True):
            nearest = int(np.argmin(np.linalg.norm(points - p, axis=1)))
            dist = float(np.linalg.norm(points[nearest] - p))
            if dist > max_distance:
                which = k.rsplit(".", 1)[1]
                raise RobotConfigError(k, f"cable {name!r} {which} {p.tolist()} lies in no "
                                       f"tetrahedron and is {dist:.3g} mm from the nearest "
                                       f"mesh node ({nearest}), more than "
                                       f"robot.cable_max_distance = {max_distance:g} mm")
            tied.append(attach(p))
        point_tets = np.array([e for e, _ in tied], dtype=np.int64)
        point_weights = np.array([w for _, w in tied])
        e, w = tied[0]
        cables.append(Cable(name=name, attachment=pts[0], pull_point=pull, max_tension=tension,
                            tet=e, nodes=tets[e].copy(), weights=w, points=pts,
                            point_tets=point_tets, point_nodes=tets[point_tets],
                            point_weights=point_weights))
    return tuple(cables)


def _surface_path(value: str, key: str, base_dir: Path, mesh_path: Path | None) -> Path:
    """The file of a cavity's ``surface``: ``${MESH_DIR}`` expanded, then as ``robot.mesh``."""
    if "${MESH_DIR}" in value:
        if mesh_path is None:
            raise RobotConfigError(key, "uses ${MESH_DIR}, but the robot has no mesh file "
                                   "(it is generated)")
        value = value.replace("${MESH_DIR}", str(mesh_path.resolve().parent))
    try:
        return _expand_mesh_path(value, base_dir)
    except RobotConfigError as exc:
        raise RobotConfigError(key, exc.message.replace("--mesh PATH", "an absolute path")
                               .replace("mesh file", "surface file")) from None


def _cavities(raw: list[Mapping[str, Any]], points: np.ndarray, tets: np.ndarray,
              base_dir: Path, mesh_path: Path | None, generated: Mapping[str, Any],
              generator: str | None) -> tuple[Cavity, ...]:
    out: list[Cavity] = []
    for i, entry in enumerate(raw):
        key = f"robot.cavities[{i}]"
        name = _get(entry, "name", key)
        pressure = float(_get(entry, "max_pressure", key))
        value = _get(entry, "surface", key)
        if value in generated:
            vertices, triangles = (np.asarray(a) for a in generated[value])
            source = f"generator:{generator}/{value}"
        else:
            path = _surface_path(value, f"{key}.surface", base_dir, mesh_path)
            try:
                vertices, triangles = read_surface(path)
            except MeshError as exc:
                raise RobotConfigError(f"{key}.surface", str(exc)) from exc
            source = str(path)
        vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        if not np.isfinite(vertices).all():
            bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
            raise RobotConfigError(f"{key}.surface", f"{source}: vertex {bad} has non-finite "
                                   f"coordinates {vertices[bad].tolist()}")
        where = f"cavity {name!r} ({source})"
        try:
            triangles, flipped = check_surface(vertices, triangles, where)
        except ValueError as exc:
            raise RobotConfigError(f"{key}.surface", str(exc)) from None
        if flipped:
            warnings.warn(f"{key}.surface: {where} is oriented inwards (its volume is "
                          f"negative); its triangles have been reversed so that the normals "
                          f"point out of the cavity", stacklevel=3)
        tet, weights, inside = tie_points(points, tets, vertices)
        outside = np.flatnonzero(inside < -INSIDE_TOLERANCE)
        if outside.size:
            j = int(outside[0])
            dist = float(np.linalg.norm(points - vertices[j], axis=1).min())
            raise RobotConfigError(f"{key}.surface", f"{where}: vertex {j} "
                                   f"{vertices[j].round(6).tolist()} lies in no tetrahedron "
                                   f"of the mesh ({dist:.3g} mm from the nearest node; "
                                   f"{outside.size} such vertices): a cavity must lie inside "
                                   f"the body, in the mesh's placed coordinates")
        x = vertices[triangles]
        area = 0.5 * float(np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]),
                                          axis=1).sum())
        out.append(Cavity(name=name, surface=source, max_pressure=pressure, vertices=vertices,
                          triangles=triangles, flipped=flipped, tets=tet,
                          nodes=np.ascontiguousarray(tets[tet]), weights=weights,
                          rest_volume=surface_volume(vertices, triangles), rest_area=area))
    return tuple(out)


def select_tets(points: np.ndarray, tets: np.ndarray, box: np.ndarray, strict: bool = True
                ) -> np.ndarray:
    """Indices of the tets a box selects, as SOFA's ``BoxROI`` does (bounds inclusive).

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Node positions, mm.
    tets : ndarray, shape (E, 4)
    box : array_like, shape (6,)
        ``[xmin, ymin, zmin, xmax, ymax, zmax]``.
    strict
        True: all four nodes of the tet inside; False: its centroid inside.

    Returns
    -------
    ndarray, shape (k,), int64, ascending
    """
    box = np.asarray(box, dtype=np.float64)
    lo, hi = box[:3], box[3:]
    if strict:
        inside = ((points >= lo) & (points <= hi)).all(axis=1)
        return np.flatnonzero(inside[tets].all(axis=1)).astype(np.int64)
    p = points[tets]
    centroid = (p[:, 0] + p[:, 1] + p[:, 2] + p[:, 3]) * 0.25
    return np.flatnonzero(((centroid >= lo) & (centroid <= hi)).all(axis=1)).astype(np.int64)


def _materials(raw: list[Mapping[str, Any]], points: np.ndarray, tets: np.ndarray,
               base_nu: float) -> tuple[Material, ...]:
    out: list[Material] = []
    for i, entry in enumerate(raw):
        key = f"robot.materials[{i}]"
        name = _get(entry, "name", key)
        young = float(_get(entry, "young_modulus", key))
        nu = entry.get("poisson_ratio")
        nu = base_nu if nu is None else float(nu)
        strict = bool(_get(entry, "strict", key))
        box = _box(_get(entry, "box", key), f"{key}.box")
        selected = select_tets(points, tets, box, strict)
        if selected.size == 0:
            in_box = ((points >= box[:3]) & (points <= box[3:])).all(axis=1)
            most = int(in_box[tets].sum(axis=1).max())
            centroids = select_tets(points, tets, box, strict=False).size
            lo, hi = points.min(axis=0), points.max(axis=0)
            if strict:
                need = (f"strict = true needs all 4 nodes of a tet inside; the box holds "
                        f"{int(in_box.sum())} nodes, at most {most} of any one tet, and "
                        f"{centroids} tet centroids (strict = false would select "
                        f"{centroids})")
            else:
                need = (f"strict = false needs a tet centroid inside; the box holds none "
                        f"(and {int(in_box.sum())} nodes)")
            raise RobotConfigError(f"{key}.box", f"{box.tolist()} selects no tetrahedron: "
                                   f"{need}; the placed mesh spans {lo.round(3).tolist()} to "
                                   f"{hi.round(3).tolist()}")
        # Layers may overlap: a tet in two boxes carries three force fields, as the same
        # SOFA scene would (docs/fem.md §4).
        out.append(Material(name=name, box=box, young_modulus=young, poisson_ratio=nu,
                            strict=strict, tets=selected))
    return tuple(out)


def load_robot(table: Mapping[str, Any], base_dir: str | Path = ".",
               mesh: str | Path | None = None) -> Robot:
    """Build a :class:`Robot` from a complete ``[robot]`` table.

    Parameters
    ----------
    table
        A ``[robot]`` table with every key that has a default, as
        :func:`softrom.core.robot_table.robot_table` completes it (the config loader passes
        that; :func:`softrom.core.robot_table.load_robot` takes a table as written). Keys
        without a default (``name``, ``fixed_box``, ``end_effector``, ``measured_nodes``,
        ``cables``, ``cavities``, ``materials``) may be absent or None: a generator's
        defaults fill them, else the missing one is named. At least one cable or cavity is
        needed.
    base_dir
        Folder that a relative ``mesh`` or cavity ``surface`` path is resolved against (the
        config's folder).
    mesh
        Mesh file overriding ``robot.mesh`` (the ``--mesh`` option).

    Returns
    -------
    Robot

    Raises
    ------
    RobotConfigError
        A key with a default is missing; a required key is missing and no generator gives
        it; an index, point or box does not fit the mesh; the mesh has a problem (the key is
        then ``robot.mesh``, the message names the file and element/node).
    """
    base_dir = Path(base_dir)
    t = {k: v for k, v in table.items() if v is not None}

    # -- geometry: a file or a built-in generator
    defaults: dict[str, Any] = {}
    mesh_path: Path | None = None
    surfaces: Mapping[str, Any] = {}
    gen: str | None = None
    if mesh is not None or "mesh" in t:
        path = Path(mesh) if mesh is not None else _expand_mesh_path(t["mesh"], base_dir)
        try:
            raw_points, tets = read_mesh(path)
        except MeshError as exc:
            raise RobotConfigError("robot.mesh", str(exc)) from exc
        source = str(path)
        default_name = path.stem
        mesh_path = path
    elif "generator" in t:
        gen = t["generator"]
        try:
            from softrom.fem.generator import generate
        except ImportError as exc:
            raise RobotConfigError("robot.generator", f"built-in generators are not available "
                                   f"({exc}); give robot.mesh instead") from exc
        try:
            generated = generate(gen, dict(_get(t, "generator_options", "robot")))
        except (ValueError, KeyError) as exc:
            if isinstance(exc, RobotConfigError):
                raise
            raise RobotConfigError("robot.generator_options", str(exc)) from exc
        raw_points = np.asarray(generated.points, dtype=np.float64)
        tets = np.asarray(generated.tets)
        defaults = dict(getattr(generated, "defaults", {}) or {})
        surfaces = dict(getattr(generated, "surfaces", {}) or {})
        source = f"generator:{gen}"
        default_name = gen
    else:
        raise RobotConfigError("robot.mesh", "missing: give robot.mesh (a file) or "
                               "robot.generator (a built-in robot)")
    for k, v in defaults.items():
        t.setdefault(k, v)

    rotation = _array(_get(t, "rotation_deg", "robot"), "robot.rotation_deg", (3,))
    translation = _array(_get(t, "translation", "robot"), "robot.translation", (3,))
    try:
        raw_points, tets = check_mesh(raw_points, tets, source,
                                      drop_unused=bool(_get(t, "drop_unused_nodes", "robot")))
    except MeshError as exc:
        raise RobotConfigError("robot.mesh", str(exc)) from exc
    points = place(raw_points, rotation, translation)
    n = len(points)

    # -- scalars
    young, nu, mass, dt, alpha, beta, ks, max_dist = (
        float(_get(t, k, "robot")) for k in (
            "young_modulus", "poisson_ratio", "total_mass", "dt", "rayleigh_mass",
            "rayleigh_stiffness", "fixed_stiffness", "cable_max_distance"))
    gravity = _array(_get(t, "gravity", "robot"), "robot.gravity", (3,))

    # -- fixed base
    if "fixed_box" not in t:
        raise RobotConfigError("robot.fixed_box", "missing: the robot needs a fixed base")
    box = _box(t["fixed_box"], "robot.fixed_box")
    fixed = np.flatnonzero(((points >= box[:3]) & (points <= box[3:])).all(axis=1))
    if fixed.size == 0:
        lo, hi = points.min(axis=0), points.max(axis=0)
        raise RobotConfigError("robot.fixed_box", f"{box.tolist()} contains no node (the placed "
                               f"mesh spans {lo.round(3).tolist()} to {hi.round(3).tolist()})")

    # -- stiffness layers
    materials = _materials(t.get("materials", []), points, tets, nu)

    # -- actuators and sensors
    cables = _cables(t.get("cables", []), points, tets, max_dist)
    cavities = _cavities(t.get("cavities", []), points, tets, base_dir, mesh_path, surfaces,
                         gen)
    cable_names = {c.name: i for i, c in enumerate(cables)}
    for i, c in enumerate(cavities):
        if c.name in cable_names:
            raise RobotConfigError(f"robot.cavities[{i}].name", f"{c.name!r} is also the name "
                                   f"of robot.cables[{cable_names[c.name]}]: input names must "
                                   f"be unique")
    if not cables and not cavities:
        raise RobotConfigError("robot.cables", "missing: at least one actuator is needed "
                               "(a [[robot.cables]] or a [[robot.cavities]] entry)")
    if "end_effector" not in t:
        raise RobotConfigError("robot.end_effector", "missing")
    ee = _index(t["end_effector"], "robot.end_effector", n)
    measured = np.array([_index(v, f"robot.measured_nodes[{i}]", n)
                         for i, v in enumerate(t.get("measured_nodes", []))], dtype=np.int64)
    # The estimators and the Koopman model read the end effector as the first measured node.
    if measured.size == 0:
        measured = np.array([ee], dtype=np.int64)
    elif measured[0] != ee:
        raise RobotConfigError("robot.measured_nodes", f"must start with the end effector "
                               f"(robot.end_effector = {ee}), got {measured.tolist()}")
    return Robot(name=t.get("name", default_name), points=points, tets=tets,
                 young_modulus=young, poisson_ratio=nu, total_mass=mass, rayleigh_mass=alpha,
                 rayleigh_stiffness=beta, dt=dt, gravity=gravity,
                 fixed_nodes=fixed.astype(np.int64), fixed_stiffness=ks, end_effector=ee,
                 measured_nodes=measured, cables=cables, source=source, materials=materials,
                 cavities=cavities)
