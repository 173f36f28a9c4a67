"""Experiment configs: find, parse and validate a TOML file before anything runs.

A config has one table per stage (declared by the stage module: :mod:`softrom.stages`),
``[robot]`` (:data:`softrom.core.robot_table.ROBOT_TABLE`; the robot is built from it by
:func:`softrom.fem.load_robot`), ``[control]`` (declared by
:class:`softrom.runtime.settings.ControlSettings`), ``[task]``
(:data:`softrom.runtime.tasks.TASK_TABLE`) and ``[model]`` (:data:`MODEL_TABLE`). There is
no other list of keys or defaults: :func:`schema` collects these declarations.

Public API
----------
``load_config(name_or_path, mesh=None, *, graph=None) -> Config``
    ``name_or_path`` is a built-in config name (``"diamond"`` → the package's
    ``configs/diamond.toml``) or a path to a TOML file. Every table is checked and completed
    with defaults; relative paths resolve against the config file's folder; every rate is
    checked against ``robot.dt``. ``graph`` (default: the registry
    :data:`softrom.stages.STAGES`) is anything with ``order() -> [Stage]``.
``ConfigError``
    Message ``"<key path>: <problem> (<file name>)"`` plus a hint line.
``builtin_configs() -> list[str]``, ``schema(graph=None) -> {table: Table}``,
``effective_toml(config, graph) -> str`` (the complete config as commented TOML).
"""

from __future__ import annotations

import hashlib
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from softrom.core.robot_table import ROBOT_TABLE, robot_table
from softrom.core.schema import (
    SchemaError,
    Str,
    Table,
    suggest,
    table_toml,
    validate_table,
)
from softrom.runtime.settings import CONTROL_TABLE, ControlSettings, SettingsError
from softrom.runtime.tasks import TASK_TABLE
from softrom.stages import STAGES
from softrom.stages.base import Check, Stage
from softrom.stages.log import LOG_TABLE

__all__ = ["Config", "ConfigError", "MODEL_TABLE", "builtin_configs", "effective_toml",
           "load_config", "schema"]

#: The ``[model]`` table: how the built model is named in the store.
MODEL_TABLE: Table = {
    "name": Str(None, optional=True,
                help="name of the model's ref in the store (softrom.runtime.load(store, "
                     "name)); default: <file stem>-<8 hex digits of the config's path>"),
}

#: Tables that no stage declares, with their declarations. ``[robot]`` and ``[log]`` are
#: optional: a config of recordings (``[log]``, shared by every model fitted from data) has
#: no ``[robot]`` (:meth:`Config.robot` then names it missing). So is the ``plant`` stage's
#: table: that stage is built only for a config that has it.
OTHER_TABLES: dict[str, Table] = {"robot": ROBOT_TABLE, "log": LOG_TABLE,
                                  "control": CONTROL_TABLE, "task": TASK_TABLE,
                                  "model": MODEL_TABLE}
OPTIONAL_TABLES = frozenset({"robot", "log", "plant"})


class ConfigError(ValueError):
    """A config that cannot be used, with the key path, the file and a hint.

    Parameters
    ----------
    key : str
        Key path, e.g. ``"pod.tolerance"`` (empty for file-level problems).
    problem : str
        What is wrong, e.g. ``"must be in (0, 1), got 2.0"``.
    file : str
        Name of the config file (or the name that was asked for).
    hint : str
        How to fix it; may be empty.
    """

    def __init__(self, key: str, problem: str, file: str, hint: str = "") -> None:
        self.key, self.problem, self.file, self.hint = key, problem, file, hint
        head = f"{key}: {problem} ({file})" if key else f"{file}: {problem}"
        super().__init__(head + (f"\n  hint: {hint}" if hint else ""))


def builtin_configs() -> list[str]:
    """Names of the configs shipped in ``softrom.pipeline.configs``."""
    folder = resources.files("softrom.pipeline.configs")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def _locate(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    as_path = Path(text).expanduser()
    looks_like_path = text.endswith(".toml") or os.sep in text or "/" in text \
        or as_path.is_file()
    if looks_like_path:
        if not as_path.is_file():
            raise ConfigError("", "no such config file", text,
                              f"built-in configs: {', '.join(builtin_configs()) or 'none'}")
        return as_path.resolve()
    candidate = resources.files("softrom.pipeline.configs").joinpath(f"{text}.toml")
    if not candidate.is_file():
        raise ConfigError("", "no built-in config of this name and no such file", text,
                          suggest(text, builtin_configs()))
    # Built-in configs ship as plain files of an installed (or editable) package.
    return Path(str(candidate)).resolve()


def _stages(graph: Any) -> list[Stage]:
    """The stages of ``graph`` in dependency order; without one, the registry's."""
    return list(STAGES) if graph is None else list(graph.order())


def schema(graph: Any = None) -> dict[str, Table]:
    """Every config table: ``[robot]``, the stages' own tables, then the others.

    ``graph`` is anything with ``order() -> [Stage]`` (a :class:`~softrom.pipeline.graph.Graph`);
    without one, the stages of the registry :data:`softrom.stages.STAGES`.
    """
    tables = {"robot": ROBOT_TABLE}
    tables.update((s.name, s.table) for s in _stages(graph) if s.table)
    for name, table in OTHER_TABLES.items():
        tables.setdefault(name, table)
    return tables


def _ordered(key: str) -> Check:
    def check(tables: dict[str, dict[str, Any]]) -> str | None:
        table, _, name = key.partition(".")
        lo, hi = tables[table][name]
        if not lo < hi:
            return f"{key}: lower bound must be below upper bound, got [{lo}, {hi}]"
        return None
    return check


def _control_rate(tables: dict[str, dict[str, Any]]) -> str | None:
    if "discretize" not in tables:
        return None
    from softrom.stages.discretize import rate_check

    return rate_check("control", "dt")(tables)


def _task_csv(tables: dict[str, dict[str, Any]]) -> str | None:
    task = tables["task"]
    if task["name"] == "csv" and task["csv"] is None:
        return ("task.csv: missing; task.name = 'csv' needs a CSV file with a header row: t "
                "and one column per tracked coordinate (control.track)")
    if task["csv"] is not None and not task["csv"].is_file():
        return f"task.csv: file not found: {task['csv']}"
    return None


def _steps_of_robot_dt(tables: dict[str, dict[str, Any]]) -> str | None:
    """Every rate the FEM data or the FEM plant is used at fits ``robot.dt``.

    The closed loop steps the plant once per ``control.feedback_dt``; a plan step, a ZOH
    model or a gain at a rate that is no whole number of FEM steps cannot run against it, and
    the Koopman stage resamples the simulated runs every ``koopman.dt``.
    """
    if "robot" not in tables:
        return None
    dt = tables["robot"]["dt"]
    control = tables["control"]
    if abs(control["feedback_dt"] - dt) > 1e-12:
        return (f"control.feedback_dt: must equal robot.dt = {dt:g} s (the FEM plant steps "
                f"once per feedback step), got {control['feedback_dt']:g} s")
    rates = [("control.dt", control["dt"], "the OCP step"),
             ("control.ssmr_dt", control["ssmr_dt"], "the SSMR plan step")]
    if "discretize" in tables:
        rates += [(f"discretize.rates[{i}]", h, "a ZOH rate the plant is controlled at")
                  for i, h in enumerate(tables["discretize"]["rates"])]
    if "lqr" in tables:
        rates.append(("lqr.rate", tables["lqr"]["rate"], "the gain schedule's rate"))
    if "koopman" in tables and "log" not in tables:
        rates.append(("koopman.dt", tables["koopman"]["dt"],
                      "the simulated runs are resampled at it"))
    for key, value, why in rates:
        ratio = value / dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            return (f"{key}: must be a whole multiple of robot.dt = {dt:g} s ({why}), got "
                    f"{value:g} s")
    return None


#: Checks across keys of tables that no single stage owns.
OTHER_CHECKS = [_ordered("control.x_bounds"), _ordered("control.y_bounds"), _control_rate,
                _task_csv, _steps_of_robot_dt]


@dataclass
class Config:
    """A validated experiment config.

    Attributes
    ----------
    name : str
        The config file's stem.
    path : Path
        The TOML file (resolved).
    digest : str
        SHA-256 of the file's bytes.
    tables : dict[str, dict]
        Validated table values with defaults filled in, one entry per declared table
        (``"robot"`` only when the config has a ``[robot]`` table).
    robot_table : dict or None
        The complete ``[robot]`` table (:func:`softrom.core.robot_table.robot_table`), what
        :func:`softrom.fem.load_robot` builds the robot from; None without ``[robot]``.
    mesh : Path or None
        Mesh override (``--mesh``), passed to :func:`softrom.fem.load_robot`.
    """

    name: str
    path: Path
    digest: str
    tables: dict[str, dict[str, Any]]
    robot_table: dict[str, Any] | None
    mesh: Path | None = None
    _robot: Any = field(default=None, repr=False, compare=False)

    @property
    def base_dir(self) -> Path:
        """The config file's folder; relative paths resolve against it."""
        return self.path.parent

    @property
    def ref_name(self) -> str:
        """The model's ref: ``[model] name``, else the stem and a digest of the path.

        Two configs of the same file name in different folders never share a ref.
        """
        name = self.tables.get("model", {}).get("name")
        if name:
            return str(name)
        return f"{self.name}-{hashlib.sha256(str(self.path).encode()).hexdigest()[:8]}"

    def __getitem__(self, table: str) -> dict[str, Any]:
        return self.tables[table]

    @property
    def robot(self) -> Any:
        """The robot of ``[robot]`` loaded by :func:`softrom.fem.load_robot` (cached).

        Raises
        ------
        ConfigError
            If the config has no ``[robot]`` table or the table is invalid.
        """
        if self._robot is None:
            if self.robot_table is None:
                raise ConfigError("robot", "missing table", self.path.name,
                                  "add a [robot] table describing the mesh, material and cables")
            self._robot = _load_robot(self.robot_table, self.base_dir, self.mesh, self.path.name)
        return self._robot

    def control_settings(self, **overrides: Any) -> ControlSettings:
        """The ``[control]`` settings with ``u_max`` resolved against the robot's inputs.

        Raises
        ------
        ConfigError
            Inconsistent settings, or ``control.u_max`` above an input's upper bound (a
            cable's ``max_tension``, a cavity's ``max_pressure``).
        """
        try:
            settings = ControlSettings.from_table(self.tables["control"], **overrides)
            if self.robot_table is None and "log" in self.tables:
                return settings.for_robot(list(_log_input_max(self)))
            count = {"cable": 0, "cavity": 0}
            keys = []
            for i in self.robot.inputs:
                table, limit = ("cables", "max_tension") if i.kind == "cable" else \
                    ("cavities", "max_pressure")
                keys.append(f"robot.{table}[{count[i.kind]}].{limit} ({i.unit})")
                count[i.kind] += 1
            return settings.for_robot(list(self.robot.input_upper), keys)
        except SettingsError as exc:
            key, _, problem = str(exc).partition(": ")
            raise ConfigError(key, problem, self.path.name) from None


def _log_input_max(config: Config) -> Any:
    """A robot known from its log: each input's largest logged value (the range its models
    have seen)."""
    from softrom.stages.log import LogError, read_log

    try:
        return read_log(config.tables["log"], config.base_dir).input_max
    except LogError as exc:
        raise ConfigError("log", str(exc), config.path.name) from None


def _load_robot(table: dict[str, Any], base_dir: Path, mesh: Path | None, file: str) -> Any:
    from softrom.fem import MeshError, RobotConfigError, load_robot

    try:
        return load_robot(table, base_dir=base_dir, mesh=mesh)
    except (RobotConfigError, MeshError) as exc:
        key = getattr(exc, "key", None) or ("robot.mesh" if isinstance(exc, MeshError)
                                            else "robot")
        message = getattr(exc, "message", None) or str(exc)
        raise ConfigError(key, message, file) from None
    except FileNotFoundError as exc:
        raise ConfigError("robot.mesh", f"file not found: {exc.filename}", file) from None


def load_config(name_or_path: str | Path, mesh: Path | None = None, *, graph: Any = None,
                validate_robot: bool = True) -> Config:
    """Find, parse and validate a config.

    Parameters
    ----------
    name_or_path : str or Path
        Built-in config name (``"diamond"``) or a path to a TOML file.
    mesh : Path, optional
        Mesh file overriding ``robot.mesh`` (the ``--mesh`` option).
    graph : Graph, optional
        The stages whose tables the config may hold (default: the registry
        :data:`softrom.stages.STAGES`).
    validate_robot : bool
        Load the ``[robot]`` table now, so that its errors (and ``control.u_max`` above a
        cable's limit) are reported before anything runs.

    Returns
    -------
    Config

    Raises
    ------
    ConfigError
        Unknown file or name, invalid TOML, unknown table or key, wrong type, value out of
        range, inconsistent settings, or an invalid ``[robot]`` table; nothing is computed.
    """
    path = _locate(name_or_path)
    file = path.name
    try:
        data = path.read_bytes()
        raw = tomllib.loads(data.decode("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"invalid TOML: {exc}", file) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"cannot read: {exc}", file) from None
    declared = schema(graph)
    known = list(declared)
    for table, values in raw.items():
        if table not in known:
            raise ConfigError(table, "unknown table", file, suggest(table, known))
        if not isinstance(values, dict):
            raise ConfigError(table, f"expected a table, got {values!r}", file,
                              f"write it as [{table}] followed by its keys")
    tables: dict[str, dict[str, Any]] = {}
    checks = [c for stage in _stages(graph) for c in stage.checks] + OTHER_CHECKS
    try:
        for table, fields in declared.items():
            if table == "robot":
                if "robot" in raw:
                    tables[table] = robot_table(raw[table], path.parent)
            elif table not in OPTIONAL_TABLES or table in raw:
                tables[table] = validate_table(table, fields, raw.get(table, {}), path.parent)
        for check in checks:
            problem = check(tables)
            if problem:
                key, _, message = problem.partition(": ")
                raise SchemaError(key, message)
        ControlSettings.from_table(tables["control"])
    except SchemaError as exc:
        raise ConfigError(exc.key, exc.message, file, exc.hint) from None
    except SettingsError as exc:
        key, _, problem = str(exc).partition(": ")
        raise ConfigError(key, problem, file) from None
    if mesh is not None:
        mesh = Path(mesh).expanduser().resolve()
        if not mesh.is_file():
            raise ConfigError("robot.mesh", f"mesh file given by --mesh not found: {mesh}", file)
    config = Config(name=path.stem, path=path, digest=hashlib.sha256(data).hexdigest(),
                    tables=tables, robot_table=tables.get("robot"), mesh=mesh)
    if validate_robot and config.robot_table is not None:
        config.control_settings()
    return config


def effective_toml(config: Config, graph: Any) -> str:
    """The complete effective config as commented TOML (every key, its unit and help).

    Only the tables that apply: those of the stages ``config`` builds (``graph.for_config``
    when the graph has it: a config of recordings builds its models, not the FEM stages),
    what those stages use, and the tables no stage owns. A config without ``[robot]`` gets
    none (a table of its defaults alone is incomplete). Loading the output again gives the
    same tables.
    """
    built = _stages(graph.for_config(config) if hasattr(graph, "for_config") else graph)
    applies = {*OTHER_TABLES, *(s.name for s in built),
               *(use.partition(".")[0] for s in built for use in s.uses)}
    parts = [f"# effective config of {config.path} (sha256 {config.digest[:12]}…)\n"
             f"# every key with its value; defaults filled in\n"]
    tables = {name: fields for name, fields in schema(graph).items() if name in applies}
    for name, fields in tables.items():
        if name in config.tables:
            parts.append(table_toml(name, fields, config.tables[name]))
    return "\n".join(parts)

