"""Experiment configs: find, parse and validate a TOML file before anything runs.

Public API
----------
``load_config(name_or_path, mesh=None) -> Config``
    ``name_or_path`` is a built-in config name (``"diamond"`` → the package's
    ``configs/diamond.toml``, found through :mod:`importlib.resources`) or a path to a TOML
    file. Every table except ``[robot]`` is checked against :mod:`softrom.pipeline.schema`
    and completed with defaults; ``[robot]`` is checked by :func:`softrom.fem.load_robot`
    (when that function exists). Relative paths resolve against the config file's folder.
``Config``
    ``.name`` (file stem, also the name of the ref a run writes), ``.path``,
    ``.tables[name]`` (validated dicts; every schema table is present), ``.robot_table``
    (raw ``[robot]`` dict or None), ``.robot`` (the loaded :class:`softrom.fem` robot,
    built once on first use), ``.base_dir``, ``.mesh``.
``ConfigError``
    Message ``"<key path>: <problem> (<file name>)"`` plus a hint line; attributes ``key``,
    ``problem``, ``file``, ``hint``.
``builtin_configs() -> list[str]``
    Names of the built-in configs.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from softrom.pipeline.schema import SCHEMA, SchemaError, check_cross, suggest, validate_table

__all__ = ["Config", "ConfigError", "load_config", "builtin_configs"]

#: Tables that are not described by the schema but by another room.
EXTERNAL_TABLES = ("robot",)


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


@dataclass
class Config:
    """A validated experiment config.

    Attributes
    ----------
    name : str
        The config's name (file stem); runs write the ref ``refs/<name>.json``.
    path : Path
        The TOML file.
    tables : dict[str, dict]
        Validated table values with defaults filled in, one entry per schema table.
    robot_table : dict or None
        The raw ``[robot]`` table (validated by :mod:`softrom.fem` when available).
    mesh : Path or None
        Mesh override (``--mesh``), passed to :func:`softrom.fem.load_robot`.
    """

    name: str
    path: Path
    tables: dict[str, dict[str, Any]]
    robot_table: dict[str, Any] | None
    mesh: Path | None = None
    _robot: Any = field(default=None, repr=False, compare=False)

    @property
    def base_dir(self) -> Path:
        """The config file's folder; relative paths resolve against it."""
        return self.path.parent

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


def _load_robot(table: dict[str, Any], base_dir: Path, mesh: Path | None, file: str) -> Any:
    from softrom import fem

    load_robot = getattr(fem, "load_robot", None)
    if load_robot is None:
        raise ConfigError("robot", "softrom.fem.load_robot is not available in this version",
                          file, "the full-order model is not installed")
    errors = tuple(getattr(fem, n) for n in ("RobotConfigError", "MeshError") if hasattr(fem, n))
    try:
        return load_robot(table, base_dir=base_dir, mesh=mesh)
    except errors as exc:
        key = getattr(exc, "key", None) or ("robot.mesh" if type(exc).__name__ == "MeshError"
                                            else "robot")
        message = getattr(exc, "message", None) or str(exc)
        raise ConfigError(key, message, file) from None
    except FileNotFoundError as exc:
        raise ConfigError("robot.mesh", f"file not found: {exc.filename}", file) from None


def load_config(name_or_path: str | Path, mesh: Path | None = None, *,
                validate_robot: bool = True) -> Config:
    """Find, parse and validate a config.

    Parameters
    ----------
    name_or_path : str or Path
        Built-in config name (``"diamond"``) or a path to a TOML file.
    mesh : Path, optional
        Mesh file overriding ``robot.mesh`` (the ``--mesh`` option).
    validate_robot : bool
        Load the ``[robot]`` table now (with :func:`softrom.fem.load_robot`, if the FEM
        package provides it) so that its errors are reported before anything runs.

    Returns
    -------
    Config

    Raises
    ------
    ConfigError
        Unknown file or name, invalid TOML, unknown table or key, wrong type, value out of
        range, or an invalid ``[robot]`` table; nothing is computed.
    """
    path = _locate(name_or_path)
    file = path.name
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"invalid TOML: {exc}", file) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"cannot read: {exc}", file) from None
    known = list(SCHEMA) + list(EXTERNAL_TABLES)
    for table, values in raw.items():
        if table not in known:
            raise ConfigError(table, "unknown table", file, suggest(table, known))
        if not isinstance(values, dict):
            raise ConfigError(table, f"expected a table, got {values!r}", file,
                              f"write it as [{table}] followed by its keys")
    tables: dict[str, dict[str, Any]] = {}
    try:
        for table in SCHEMA:
            tables[table] = validate_table(table, raw.get(table, {}), path.parent)
        check_cross(tables)
    except SchemaError as exc:
        raise ConfigError(exc.key, exc.message, file, exc.hint) from None
    if mesh is not None:
        mesh = Path(mesh).expanduser().resolve()
        if not mesh.is_file():
            raise ConfigError("robot.mesh", f"mesh file given by --mesh not found: {mesh}", file)
    config = Config(name=path.stem, path=path, tables=tables, robot_table=raw.get("robot"),
                    mesh=mesh)
    if validate_robot and config.robot_table is not None:
        from softrom import fem

        if hasattr(fem, "load_robot"):
            _ = config.robot
    return config
