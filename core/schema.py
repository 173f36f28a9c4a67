"""Declared config tables: typed keys with defaults, units, bounds and help.

Every config table is a plain dict ``{key: Field}`` declared next to the code that reads it
(a stage module declares its own table; the controller settings declare ``[control]``).
:func:`validate_table` checks a parsed TOML table against its declaration (unknown key,
wrong type, out-of-range value, wrong choice, wrong list length) and returns a new dict with
every default filled in; :func:`table_toml` prints a table as commented TOML.

Field constructors
------------------
``Float(default, unit=, help=, gt=, ge=, lt=, le=)``, ``Int(...)`` with the same bounds,
``Str(default, choices=)``, ``Bool(default)``, ``FloatList(default, length=, gt=, ...)``,
``IntList(...)``, ``PointList(...)`` (a list of [x, y, z] points), ``PathField()`` (a file
path, resolved against the config's folder), ``TableList(table)`` (an array of tables such as
``[[robot.cables]]``, each entry checked against its own declaration ``table``) and
``FreeTable()`` (a sub-table of any keys, passed on as given).
``default=REQUIRED`` makes a key mandatory; ``optional=True`` lets it be absent (value
``None``; TOML has no null).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "REQUIRED", "Field", "SchemaError", "Float", "Int", "Str", "Bool", "FloatList", "IntList",
    "PathField", "PointList", "TableList", "FreeTable", "Table", "validate_table", "suggest",
    "setting", "settings_table", "table_toml", "toml_value",
]


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: Marks a field without a default: the key must be given in the config.
REQUIRED: Any = _Required()

_KIND_NAMES = {"float": "a number", "int": "an integer", "str": "a string",
               "bool": "true or false", "path": "a file path (string)", "list": "a list",
               "tables": "an array of tables", "table": "a table"}


class SchemaError(ValueError):
    """A value that does not fit its :class:`Field`.

    Parameters
    ----------
    key : str
        Key path inside the table, e.g. ``"tolerance"`` or ``"rates[1]"``.
    message : str
        What is wrong, e.g. ``"must be in (0, 1), got 2.0"``.
    hint : str
        How to fix it (may be empty).
    """

    def __init__(self, key: str, message: str, hint: str = "") -> None:
        super().__init__(f"{key}: {message}")
        self.key, self.message, self.hint = key, message, hint


def _fmt(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


def _type_name(value: Any) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string", list: "list",
            dict: "table"}.get(type(value), type(value).__name__)


@dataclass(frozen=True)
class Field:
    """One config key: its type, default, admissible values and help text.

    Attributes
    ----------
    kind : str
        ``"float"``, ``"int"``, ``"str"``, ``"bool"``, ``"path"``, ``"list"``, ``"tables"``
        (an array of tables, each checked against ``table``) or ``"table"`` (a sub-table of
        any keys).
    default : Any
        Value used when the key is absent; :data:`REQUIRED` if it must be given.
    gt, ge, lt, le : float or None
        Open (``gt``/``lt``) and closed (``ge``/``le``) bounds for numbers (for lists: for
        every item).
    choices : tuple or None
        Admissible values of a string.
    item : str or None
        Kind of the items of a list (``"float"``, ``"int"``, ``"str"`` or ``"point"``: a list
        of ``width`` numbers).
    length : int or None
        Exact length of a list. ``min_length`` bounds it from below instead.
    width : int or None
        Length of every item of a list of points.
    table : Table or None
        Declaration of every entry of an array of tables.
    optional : bool
        The key may be absent; its value is then ``None``.
    unit : str
        Physical unit of the value (``"mm"``, ``"mN"``, ``"s"``, ``"1"``); empty for text.
    help : str
        Meaning, in one line; shown as the hint when the value is rejected.
    """

    kind: str
    default: Any = REQUIRED
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple[Any, ...] | None = None
    item: str | None = None
    length: int | None = None
    min_length: int | None = None
    optional: bool = False
    unit: str = ""
    help: str = ""
    width: int | None = None
    table: Mapping[str, Field] | None = None

    def range_text(self) -> str | None:
        """The admissible range as text, e.g. ``"in (0, 1)"`` or ``">= 0"``; None if unbounded."""
        lo = (self.gt, "(") if self.gt is not None else (self.ge, "[")
        hi = (self.lt, ")") if self.lt is not None else (self.le, "]")
        if lo[0] is not None and hi[0] is not None:
            return f"in {lo[1]}{lo[0]:g}, {hi[0]:g}{hi[1]}"
        if lo[0] is not None:
            return f"{'>' if self.gt is not None else '>='} {lo[0]:g}"
        if hi[0] is not None:
            return f"{'<' if self.lt is not None else '<='} {hi[0]:g}"
        return None

    def _in_range(self, x: float) -> bool:
        return not ((self.gt is not None and not x > self.gt)
                    or (self.ge is not None and not x >= self.ge)
                    or (self.lt is not None and not x < self.lt)
                    or (self.le is not None and not x <= self.le))

    def _scalar(self, kind: str, value: Any, key: str) -> Any:
        if kind in ("float", "int"):
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if kind == "int":
                ok = ok and isinstance(value, int)
            if not ok:
                raise SchemaError(key, f"expected {_KIND_NAMES[kind]}, got {_fmt(value)} "
                                       f"({_type_name(value)})", self.help)
            if kind == "float":
                value = float(value)
                if not math.isfinite(value):
                    raise SchemaError(key, f"must be finite, got {value!r}", self.help)
            if not self._in_range(value):
                raise SchemaError(key, f"must be {self.range_text()}, got {_fmt(value)}",
                                  self.help)
            return value
        if kind == "bool":
            if not isinstance(value, bool):
                raise SchemaError(key, f"expected true or false, got {_fmt(value)} "
                                       f"({_type_name(value)})", self.help)
            return value
        if kind in ("str", "path"):
            if not isinstance(value, str):
                raise SchemaError(key, f"expected {_KIND_NAMES[kind]}, got {_fmt(value)} "
                                       f"({_type_name(value)})", self.help)
            if kind == "path" and not value:
                raise SchemaError(key, "expected a file path, got an empty string", self.help)
            if self.choices is not None and value not in self.choices:
                options = ", ".join(repr(c) for c in self.choices)
                close = difflib.get_close_matches(value, [str(c) for c in self.choices], 1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise SchemaError(key, f"must be one of {options}, got {value!r}",
                                  (hint + self.help).strip())
            return value
        raise TypeError(f"unknown field kind {kind!r}")  # a bug in the schema itself

    def _point(self, value: Any, key: str) -> list[float]:
        if not isinstance(value, list) or len(value) != self.width:
            raise SchemaError(key, f"expected a list of {self.width} numbers, got "
                                   f"{_fmt(value)}", self.help)
        return [self._scalar("float", v, f"{key}[{j}]") for j, v in enumerate(value)]

    def check(self, value: Any, key: str, base_dir: Path | None = None) -> Any:
        """Validate and normalise one value.

        Parameters
        ----------
        value : Any
            The value as parsed from TOML.
        key : str
            Key path used in error messages.
        base_dir : Path, optional
            Folder relative paths are resolved against (``path`` fields).

        Returns
        -------
        Any
            The normalised value: ints given for floats become floats, lists become lists
            of the item kind, paths become absolute :class:`~pathlib.Path`, every entry of
            an array of tables is completed by :func:`validate_table`.

        Raises
        ------
        SchemaError
            If the value does not fit.
        """
        if self.kind == "tables":
            if not isinstance(value, list):
                raise SchemaError(key, f"expected an array of tables ([[{key}]] entries), got "
                                       f"{_fmt(value)}", self.help)
            for i, entry in enumerate(value):
                if not isinstance(entry, dict):
                    raise SchemaError(f"{key}[{i}]", f"expected a table, got {_fmt(entry)}",
                                      self.help)
            return [validate_table(f"{key}[{i}]", self.table or {}, entry, base_dir)
                    for i, entry in enumerate(value)]
        if self.kind == "table":
            if not isinstance(value, dict):
                raise SchemaError(key, f"expected a table, got {_fmt(value)} "
                                       f"({_type_name(value)})", self.help)
            return dict(value)
        if self.kind == "list":
            if not isinstance(value, list):
                raise SchemaError(key, f"expected a list, got {_fmt(value)} "
                                       f"({_type_name(value)})", self.help)
            if self.length is not None and len(value) != self.length:
                raise SchemaError(key, f"expected a list of {self.length} items, "
                                       f"got {len(value)}", self.help)
            if self.min_length is not None and len(value) < self.min_length:
                raise SchemaError(key, f"expected at least {self.min_length} items, "
                                       f"got {len(value)}", self.help)
            if self.item == "point":
                return [self._point(v, f"{key}[{i}]") for i, v in enumerate(value)]
            return [self._scalar(self.item or "float", v, f"{key}[{i}]")
                    for i, v in enumerate(value)]
        value = self._scalar(self.kind, value, key)
        if self.kind == "path":
            path = Path(value).expanduser()
            if not path.is_absolute() and base_dir is not None:
                path = base_dir / path
            return path.resolve()
        return value


def Float(default: Any = REQUIRED, *, unit: str = "", help: str = "",  # noqa: N802
          gt: float | None = None, ge: float | None = None, lt: float | None = None,
          le: float | None = None, optional: bool = False) -> Field:
    """A real number (ints are accepted and converted), with optional bounds."""
    return Field("float", default, gt=gt, ge=ge, lt=lt, le=le, optional=optional, unit=unit,
                 help=help)


def Int(default: Any = REQUIRED, *, unit: str = "", help: str = "",  # noqa: N802
        gt: float | None = None, ge: float | None = None, lt: float | None = None,
        le: float | None = None, optional: bool = False) -> Field:
    """An integer, with optional bounds."""
    return Field("int", default, gt=gt, ge=ge, lt=lt, le=le, optional=optional, unit=unit,
                 help=help)


def Str(default: Any = REQUIRED, *, help: str = "",  # noqa: N802
        choices: tuple[str, ...] | None = None, optional: bool = False) -> Field:
    """A string, optionally one of ``choices``."""
    return Field("str", default, choices=choices, optional=optional, help=help)


def Bool(default: Any = REQUIRED, *, help: str = "") -> Field:  # noqa: N802
    """true or false."""
    return Field("bool", default, help=help)


def FloatList(default: Any = REQUIRED, *, unit: str = "", help: str = "",  # noqa: N802
              length: int | None = None, min_length: int | None = None,
              gt: float | None = None, ge: float | None = None, lt: float | None = None,
              le: float | None = None, optional: bool = False) -> Field:
    """A list of real numbers; bounds apply to every item."""
    return Field("list", default, gt=gt, ge=ge, lt=lt, le=le, item="float", length=length,
                 min_length=min_length, optional=optional, unit=unit, help=help)


def IntList(default: Any = REQUIRED, *, unit: str = "", help: str = "",  # noqa: N802
            length: int | None = None, min_length: int | None = None,
            gt: float | None = None, ge: float | None = None, lt: float | None = None,
            le: float | None = None, optional: bool = False) -> Field:
    """A list of integers; bounds apply to every item."""
    return Field("list", default, gt=gt, ge=ge, lt=lt, le=le, item="int", length=length,
                 min_length=min_length, optional=optional, unit=unit, help=help)


def PointList(default: Any = REQUIRED, *, unit: str = "", help: str = "",  # noqa: N802
              width: int = 3, min_length: int | None = None, optional: bool = False) -> Field:
    """A list of points, each a list of ``width`` finite numbers (e.g. ``[[x, y, z], ...]``)."""
    return Field("list", default, item="point", width=width, min_length=min_length,
                 optional=optional, unit=unit, help=help)


def TableList(table: Mapping[str, Field], *, help: str = "",  # noqa: N802
              optional: bool = False) -> Field:
    """An array of tables (``[[name.key]]`` entries), each checked against ``table``.

    Each entry is completed with its own defaults; without entries the value is ``[]``, or
    ``None`` when ``optional`` (so that something else, e.g. a mesh generator, may give it).
    """
    return Field("tables", None if optional else [], optional=optional, table=table,
                 help=help)


def FreeTable(*, help: str = "") -> Field:  # noqa: N802
    """A sub-table of any keys (default ``{}``), passed on as given: its reader checks it."""
    return Field("table", {}, help=help)


def PathField(default: Any = REQUIRED, *, help: str = "",  # noqa: N802
              optional: bool = False) -> Field:
    """A file path; relative paths resolve against the config file's folder."""
    return Field("path", default, optional=optional, help=help)


#: A declared config table: ``{key: Field}`` in the order the keys are documented.
Table = Mapping[str, Field]


def suggest(word: str, options: list[str]) -> str:
    """A hint naming the closest of ``options`` and listing all of them."""
    close = difflib.get_close_matches(word, options, 1)
    known = ", ".join(sorted(options))
    return (f"did you mean {close[0]!r}? " if close else "") + f"known: {known}"


def validate_table(name: str, fields: Table, values: Mapping[str, Any],
                   base_dir: Path | None = None) -> dict[str, Any]:
    """Check one config table against its declaration and fill its defaults.

    Parameters
    ----------
    name : str
        Table name, e.g. ``"pod"`` (for the key paths of error messages).
    fields : Table
        The table's declaration.
    values : Mapping
        The parsed TOML table.
    base_dir : Path, optional
        Folder that relative paths resolve against.

    Returns
    -------
    dict
        Every declared key, in declaration order, with the given or default value.

    Raises
    ------
    SchemaError
        With ``key`` = ``"<table>.<key>"`` for the first problem found.
    """
    for key in values:
        if key not in fields:
            raise SchemaError(f"{name}.{key}", "unknown key", suggest(key, list(fields)))
    out: dict[str, Any] = {}
    for key, field in fields.items():
        path = f"{name}.{key}"
        if key in values:
            if isinstance(values[key], dict) and field.kind != "table":
                raise SchemaError(path, "expected a value, got a table", field.help)
            out[key] = field.check(values[key], path, base_dir)
        elif field.optional or field.default is None:
            out[key] = None
        elif field.default is REQUIRED:
            raise SchemaError(path, "missing required key", field.help)
        else:
            out[key] = field.check(field.default, path, base_dir)
    return out


def setting(field: Field) -> Any:
    """A dataclass field whose default and documentation come from a config :class:`Field`.

    Lets a settings class be the one declaration of its config table (see
    :func:`settings_table`)::

        @dataclass(frozen=True)
        class Settings:
            horizon: int = setting(Int(5, ge=1, unit="steps", help="OCP horizon"))
    """
    default = field.default
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: tuple(default),
                                 metadata={"field": field})
    return dataclasses.field(default=None if field.optional else default,
                             metadata={"field": field})


def settings_table(cls: type) -> dict[str, Field]:
    """The config table declared by a settings dataclass built with :func:`setting`."""
    return {f.name: f.metadata["field"] for f in dataclasses.fields(cls)
            if "field" in f.metadata}


def toml_value(value: Any) -> str:
    """A value as TOML text (paths as strings)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Path):
        value = str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else '"nan"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return str(value)


def _note(field: Field) -> str:
    note = field.help
    if field.unit and field.unit != "1":
        note = f"({field.unit}) {note}"
    rng = field.range_text()
    if rng:
        note += f"; {rng}"
    if field.choices:
        note += "; one of " + ", ".join(repr(c) for c in field.choices)
    return note


def table_toml(name: str, fields: Table, values: Mapping[str, Any] | None = None,
               header: str | None = None) -> str:
    """A table as commented TOML: one ``key = value`` line per key with its unit and help.

    Keys whose value is ``None`` (optional, unset) are printed commented out. Sub-tables
    (``[name.key]``) and arrays of tables (``[[name.key]]``, one block per entry; a
    commented-out template of the entry's keys when there is none) follow the table's keys.
    ``header`` replaces the ``[name]`` line (``"[[robot.cables]]"`` for an entry).
    """
    lines, subs = [header or f"[{name}]"], []
    for key, field in fields.items():
        value = (values or {}).get(key, field.default)
        if field.kind == "tables":
            entries = value or []
            if entries:
                subs += [table_toml(f"{name}.{key}", field.table or {}, entry,
                                    header=f"[[{name}.{key}]]    # {field.help}")
                         for entry in entries]
            else:
                template = table_toml(f"{name}.{key}", field.table or {}, {},
                                      header=f"[[{name}.{key}]]    # {field.help}")
                subs.append("\n".join(line if line.startswith("#") else "# " + line
                                      for line in template.splitlines() if line) + "\n")
            continue
        if field.kind == "table":
            block = [f"[{name}.{key}]    # {field.help}"]
            block += [f"{k} = {toml_value(v)}" for k, v in (value or {}).items()]
            subs.append("\n".join(block) + "\n")
            continue
        note = _note(field)
        if value is None or value is REQUIRED:
            lines.append(f"# {key} =            # {note}")
        else:
            lines.append(f"{key} = {toml_value(value)}    # {note}")
    return "\n".join(lines) + "\n" + "".join("\n" + sub for sub in subs)
