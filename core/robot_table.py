"""The ``[robot]`` table declared like every config table: keys, types, defaults, units.

:data:`ROBOT_TABLE` declares every key of ``[robot]``, with the arrays of tables
``[[robot.cables]]`` (:data:`CABLE_TABLE`), ``[[robot.cavities]]`` (:data:`CAVITY_TABLE`) and
``[[robot.materials]]`` (:data:`MATERIAL_TABLE`). :func:`robot_table` checks a parsed table
against them (unknown key with a "did you mean", wrong type, out of range, the choices
between keys) and completes it; :func:`softrom.fem.load_robot` then builds the robot from the
complete table and checks what needs the mesh (node indices, points inside the body, boxes
that select nodes). :func:`load_robot` does both, for a table as written.

Keys without a default (``name``, ``mesh``, ``generator``, ``fixed_box``, ``end_effector``,
``measured_nodes``, ``cables``, ``cavities``, ``materials``) are left out of the complete
table when the config does not give them: a built-in generator may provide them, else the
FEM names the one that is missing.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from softrom.core.schema import (
    Bool,
    Float,
    FloatList,
    FreeTable,
    Int,
    IntList,
    PointList,
    SchemaError,
    Str,
    Table,
    TableList,
    validate_table,
)

if TYPE_CHECKING:
    from softrom.fem import Robot

__all__ = ["CABLE_TABLE", "CAVITY_TABLE", "MATERIAL_TABLE", "ROBOT_TABLE", "load_robot",
           "robot_table"]

#: One ``[[robot.cables]]`` entry: a tension pulling along a path through the body. Exactly
#: one of ``attachment`` and ``points``; ``pull_point`` is required with a single point.
CABLE_TABLE: Table = {
    "name": Str(help="the cable's name (unique among the robot's inputs)"),
    "attachment": FloatList(None, optional=True, length=3, unit="mm",
                            help="a single-point cable's point on the body (placed "
                                 "coordinates); or give points"),
    "points": PointList(None, optional=True, min_length=1, unit="mm",
                        help="the cable's path through the body, [x, y, z] points from the "
                             "pull end (placed coordinates); or give attachment"),
    "pull_point": FloatList(None, optional=True, length=3, unit="mm",
                            help="fixed point the cable is pulled from; required with a "
                                 "single point, optional with points (unset: the cable starts "
                                 "on the body)"),
    "max_tension": Float(gt=0, unit="mN", help="largest tension the actuator gives"),
}

#: One ``[[robot.cavities]]`` entry: a pneumatic cavity inside the body.
CAVITY_TABLE: Table = {
    "name": Str(help="the cavity's name (unique among the robot's inputs)"),
    "surface": Str(help="closed surface file of the cavity (resolved like robot.mesh; "
                        "${MESH_DIR} is the mesh file's folder), or the name of a surface "
                        "the generator makes"),
    "max_pressure": Float(gt=0, unit="kPa", help="largest pressure the actuator gives"),
}

#: One ``[[robot.materials]]`` entry: a stiffness layer on the tets a box selects.
MATERIAL_TABLE: Table = {
    "name": Str(help="the layer's name (unique among the layers)"),
    "box": FloatList(length=6, unit="mm",
                     help="[xmin, ymin, zmin, xmax, ymax, zmax] in placed coordinates, bounds "
                          "inclusive"),
    "young_modulus": Float(gt=0, unit="kPa",
                           help="the layer's own modulus, added to the base material's"),
    "poisson_ratio": Float(None, optional=True, gt=-1, lt=0.5, unit="1",
                           help="the layer's Poisson ratio; default: robot.poisson_ratio"),
    "strict": Bool(True, help="true: a tet is selected when its 4 nodes are in the box; false: "
                              "when its centroid is (SOFA's BoxROI strict)"),
}

#: The ``[robot]`` table: geometry, placement, material, mass, base, actuators, sensors.
ROBOT_TABLE: Table = {
    "name": Str(None, optional=True,
                help="the robot's name; default: the mesh file's stem or the generator's name"),
    "mesh": Str(None, optional=True,
                help="tetrahedral mesh file (any meshio format), relative to the config's "
                     "folder, may hold ${VAR} or ${VAR:-fallback}; exactly one of mesh and "
                     "generator (--mesh overrides it)"),
    "generator": Str(None, optional=True,
                     help="a built-in robot meshed at run time: 'diamond', 'pneufinger' or "
                          "'trunk'; exactly one of mesh and generator"),
    "generator_options": FreeTable(help="options of the generator (lengths in mm), checked by "
                                        "the generator; default: its own"),
    "drop_unused_nodes": Bool(False, help="drop mesh nodes no tetrahedron uses (false: such "
                                          "nodes are an error)"),
    "rotation_deg": FloatList([0.0, 0.0, 0.0], length=3, unit="deg",
                              help="placement: Euler angles about x, then y, then z (fixed "
                                   "axes), as SOFA"),
    "translation": FloatList([0.0, 0.0, 0.0], length=3, unit="mm",
                             help="placement: translation after the rotation"),
    "young_modulus": Float(gt=0, unit="kPa", help="Young's modulus of the base material"),
    "poisson_ratio": Float(gt=-1, lt=0.5, unit="1", help="Poisson ratio of the base material"),
    "total_mass": Float(gt=0, unit="kg", help="mass, lumped equally on all nodes"),
    "rayleigh_mass": Float(0.0, ge=0, unit="1/s", help="Rayleigh damping alpha (D = alpha M + "
                                                       "beta K)"),
    "rayleigh_stiffness": Float(0.0, ge=0, unit="s", help="Rayleigh damping beta"),
    "gravity": FloatList([0.0, 0.0, -9810.0], length=3, unit="mm/s^2",
                         help="gravity in placed coordinates"),
    "dt": Float(gt=0, unit="s", help="FEM time step; every rate of the config is a multiple "
                                     "of it"),
    "fixed_box": FloatList(None, optional=True, length=6, unit="mm",
                           help="[xmin, ymin, zmin, xmax, ymax, zmax]: the nodes held by the "
                                "base springs (placed coordinates); default: the generator's"),
    "fixed_stiffness": Float(1e12, gt=0, unit="mN/mm", help="stiffness of the base springs"),
    "cables": TableList(CABLE_TABLE, optional=True,
                        help="cable actuators, in input order; default: the generator's"),
    "cavities": TableList(CAVITY_TABLE, optional=True,
                          help="pneumatic cavities, inputs after the cables; default: the "
                               "generator's"),
    "cable_max_distance": Float(10.0, gt=0, unit="mm",
                                help="largest distance of a cable point from its nearest mesh "
                                     "node"),
    "end_effector": Int(None, optional=True, ge=0,
                        help="node index of the end effector; default: the generator's"),
    "measured_nodes": IntList(None, optional=True, ge=0,
                              help="nodes the estimators measure, the end effector first; "
                                   "default: the generator's, else [end_effector]"),
    "materials": TableList(MATERIAL_TABLE, optional=True,
                           help="stiffness layers added on the tets a box selects; default: "
                                "the generator's"),
}


def _without_unset(value: Any) -> Any:
    """``value`` with the unset (``None``) keys of every table left out, recursively."""
    if isinstance(value, dict):
        return {k: _without_unset(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_unset(v) for v in value]
    return value


def _entry_checks(entries: list[dict[str, Any]], path: str, what: str) -> None:
    names: dict[str, int] = {}
    for i, entry in enumerate(entries):
        key = f"{path}[{i}]"
        if not entry["name"]:
            raise SchemaError(f"{key}.name", "must be a non-empty string")
        if entry["name"] in names:
            raise SchemaError(f"{key}.name", f"duplicate {what} name {entry['name']!r} (also "
                                             f"{path}[{names[entry['name']]}])")
        names[entry["name"]] = i


def _cable_checks(cables: list[dict[str, Any]]) -> None:
    for i, c in enumerate(cables):
        key = f"robot.cables[{i}]"
        if c["attachment"] is not None and c["points"] is not None:
            raise SchemaError(f"{key}.points", "give either attachment (a single point) or "
                                               "points (the cable's path), not both")
        if c["attachment"] is None and c["points"] is None:
            raise SchemaError(f"{key}.attachment", "missing: give attachment (a single point "
                                                   "pulled towards pull_point) or points (the "
                                                   "cable's path through the body)")
        single = c["attachment"] is not None or len(c["points"]) == 1
        if single and c["pull_point"] is None:
            raise SchemaError(f"{key}.pull_point", "missing: a cable with a single point "
                                                   "needs a pull point")


def robot_table(table: Mapping[str, Any], base_dir: str | Path | None = None
                ) -> dict[str, Any]:
    """Check a ``[robot]`` table against :data:`ROBOT_TABLE` and complete it.

    Parameters
    ----------
    table : Mapping
        The ``[robot]`` table as parsed from TOML.
    base_dir : str or Path, optional
        The config's folder (the robot's paths are resolved later, by the FEM).

    Returns
    -------
    dict
        Every declared key with the given or default value, in declaration order; every
        entry of ``cables``, ``cavities`` and ``materials`` completed likewise. Unset keys
        without a default are left out, so the result is itself a valid ``[robot]`` table.

    Raises
    ------
    SchemaError
        With ``key`` the key path (``robot.cables[0].max_tension``) of the first problem.
    """
    if not isinstance(table, Mapping):
        raise SchemaError("robot", f"expected a table, got {table!r}")
    out = validate_table("robot", ROBOT_TABLE, table,
                         None if base_dir is None else Path(base_dir))
    if out["mesh"] is not None and out["generator"] is not None:
        raise SchemaError("robot.mesh", "give either mesh or generator, not both")
    for key, what in (("cables", "cable"), ("cavities", "cavity"), ("materials", "material")):
        _entry_checks(out[key] or [], f"robot.{key}", what)
    _cable_checks(out["cables"] or [])
    return _without_unset(out)


def load_robot(table: Mapping[str, Any], base_dir: str | Path = ".",
               mesh: str | Path | None = None) -> Robot:
    """The robot of a ``[robot]`` table as written: :func:`robot_table`, then the FEM's.

    Parameters
    ----------
    table : Mapping
        The ``[robot]`` table as parsed from TOML (defaults not filled in).
    base_dir : str or Path
        Folder a relative ``mesh`` or cavity ``surface`` resolves against (the config's).
    mesh : str or Path, optional
        Mesh file overriding ``robot.mesh`` (the ``--mesh`` option).

    Returns
    -------
    Robot

    Raises
    ------
    RobotConfigError
        Every problem, with ``key`` its key path (a "did you mean" for an unknown key).
    """
    # The FEM (numba kernels) is imported only to build a robot, not to check a config.
    from softrom.fem import RobotConfigError
    from softrom.fem import load_robot as build_robot

    try:
        complete = robot_table(table, base_dir)
    except SchemaError as exc:
        message = f"{exc.message}; {exc.hint}" if exc.hint else exc.message
        raise RobotConfigError(exc.key, message) from None
    return build_robot(complete, base_dir=base_dir, mesh=mesh)
