"""Declarative schema of the experiment config (every table except ``[robot]``).

A config is a TOML file with one table per stage. Each table is described here by one
plain dict ``{key: Field}`` in :data:`SCHEMA`; :func:`validate_table` checks a parsed table
against it (unknown key, wrong type, out-of-range value, wrong choice, wrong list length)
and returns a new dict with every default filled in. Defaults are the paper's settings
(``../shared/docs/method.md``).

Extending: an owner adds a key to their own table by adding one line to that table's dict,
e.g. ``"warm_start": Bool(True, help="...")``. Checks that involve several keys go in
:data:`CROSS_CHECKS`.

The ``[robot]`` table is not described here: :func:`softrom.fem.load_robot` validates it.

Field constructors
------------------
``Float(default, gt=, ge=, lt=, le=)``, ``Int(...)`` with the same bounds,
``Str(default, choices=)``, ``Bool(default)``, ``FloatList(default, length=, gt=, ...)``,
``IntList(...)``, ``PathField()`` (a file path, resolved against the config's folder).
``default=REQUIRED`` makes a key mandatory; ``optional=True`` lets it be absent (value
``None``; TOML has no null).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "REQUIRED", "Field", "SchemaError", "Float", "Int", "Str", "Bool", "FloatList", "IntList",
    "PathField", "SCHEMA", "CROSS_CHECKS", "validate_table", "check_cross", "suggest",
]


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: Marks a field without a default: the key must be given in the config.
REQUIRED: Any = _Required()

_KIND_NAMES = {"float": "a number", "int": "an integer", "str": "a string",
               "bool": "true or false", "path": "a file path (string)", "list": "a list"}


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
        ``"float"``, ``"int"``, ``"str"``, ``"bool"``, ``"path"`` or ``"list"``.
    default : Any
        Value used when the key is absent; :data:`REQUIRED` if it must be given.
    gt, ge, lt, le : float or None
        Open (``gt``/``lt``) and closed (``ge``/``le``) bounds for numbers (for lists: for
        every item).
    choices : tuple or None
        Admissible values of a string.
    item : str or None
        Kind of the items of a list (``"float"`` or ``"int"``).
    length : int or None
        Exact length of a list. ``min_length`` bounds it from below instead.
    optional : bool
        The key may be absent; its value is then ``None``.
    help : str
        Meaning and units; shown as the hint when the value is rejected.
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
    help: str = ""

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
            of the item kind, paths become absolute :class:`~pathlib.Path`.

        Raises
        ------
        SchemaError
            If the value does not fit.
        """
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
            return [self._scalar(self.item or "float", v, f"{key}[{i}]")
                    for i, v in enumerate(value)]
        value = self._scalar(self.kind, value, key)
        if self.kind == "path":
            path = Path(value).expanduser()
            if not path.is_absolute() and base_dir is not None:
                path = base_dir / path
            return path.resolve()
        return value


def Float(default: Any = REQUIRED, *, gt: float | None = None, ge: float | None = None,  # noqa: N802
          lt: float | None = None, le: float | None = None, optional: bool = False,
          help: str = "") -> Field:
    """A real number (ints are accepted and converted), with optional bounds."""
    return Field("float", default, gt=gt, ge=ge, lt=lt, le=le, optional=optional, help=help)


def Int(default: Any = REQUIRED, *, gt: float | None = None, ge: float | None = None,  # noqa: N802
        lt: float | None = None, le: float | None = None, optional: bool = False,
        help: str = "") -> Field:
    """An integer, with optional bounds."""
    return Field("int", default, gt=gt, ge=ge, lt=lt, le=le, optional=optional, help=help)


def Str(default: Any = REQUIRED, *, choices: tuple[str, ...] | None = None,  # noqa: N802
        optional: bool = False, help: str = "") -> Field:
    """A string, optionally one of ``choices``."""
    return Field("str", default, choices=choices, optional=optional, help=help)


def Bool(default: Any = REQUIRED, *, help: str = "") -> Field:  # noqa: N802
    """true or false."""
    return Field("bool", default, help=help)


def FloatList(default: Any = REQUIRED, *, length: int | None = None,  # noqa: N802
              min_length: int | None = None, gt: float | None = None, ge: float | None = None,
              lt: float | None = None, le: float | None = None, optional: bool = False,
              help: str = "") -> Field:
    """A list of real numbers; bounds apply to every item."""
    return Field("list", default, gt=gt, ge=ge, lt=lt, le=le, item="float", length=length,
                 min_length=min_length, optional=optional, help=help)


def IntList(default: Any = REQUIRED, *, length: int | None = None,  # noqa: N802
            min_length: int | None = None, gt: float | None = None, ge: float | None = None,
            lt: float | None = None, le: float | None = None, optional: bool = False,
            help: str = "") -> Field:
    """A list of integers; bounds apply to every item."""
    return Field("list", default, gt=gt, ge=ge, lt=lt, le=le, item="int", length=length,
                 min_length=min_length, optional=optional, help=help)


def PathField(default: Any = REQUIRED, *, optional: bool = False,  # noqa: N802
              help: str = "") -> Field:
    """A file path; relative paths resolve against the config file's folder."""
    return Field("path", default, optional=optional, help=help)


# --- the tables ------------------------------------------------------------------------

#: Schema of every non-robot table: ``{table: {key: Field}}``.
SCHEMA: dict[str, dict[str, Field]] = {
    "sample": {
        "pod_ramps": Int(50, ge=1, help="ramp samples of the POD input design (LHS)"),
        "pod_steps": Int(50, ge=0, help="held-step samples of the POD input design (LHS)"),
        "tpwl_ramps": Int(500, ge=1, help="ramp samples of the TPWL input design (LHS)"),
        "tpwl_steps": Int(500, ge=0, help="held-step samples of the TPWL input design (LHS)"),
        "interpolation_points": Int(10, ge=1, help="time steps of linear interpolation "
                                                   "between two ramp samples, minus one"),
        "hold_steps": Int(50, ge=1, help="time steps each step sample is held (0.5 s)"),
        "settle_steps": Int(50, ge=0, help="zero-input settling steps before each design"),
        "pod_seed": Int(1234, ge=0, help="seed of the POD input design"),
        "tpwl_seed": Int(4321, ge=0, help="seed of the TPWL input design"),
        "segment_steps": Int(0, ge=0, help="cut the input sequences into independent "
                                           "segments of this many steps for parallel "
                                           "simulation (0: no cut)"),
    },
    "simulate": {
        "chunk_steps": Int(500, ge=1, help="time steps per Zarr chunk of the stored snapshots "
                                           "(the resumable unit is a segment, see "
                                           "sample.segment_steps)"),
        "divergence_mm": Float(1000.0, gt=0, help="stop with an error when any node moves "
                                                  "farther than this from rest (mm)"),
    },
    "pod": {
        "snapshot": Str("velocity_increment",
                        choices=("velocity_increment", "position", "velocity"),
                        help="snapshot type; the paper uses velocity increments "
                             "v_{k+1} - v_k"),
        "tolerance": Float(5e-5, gt=0, lt=1, help="largest discarded fraction of snapshot "
                                                  "energy; the paper uses 5e-5 (r = 21)"),
        "rank": Int(0, ge=0, help="basis size r; 0 chooses it from pod.tolerance"),
        "reference": Str("equilibrium", choices=("equilibrium", "settled"),
                         help="q_ref: the static equilibrium, or the state after "
                              "pod.settled_time of settling (the paper's code)"),
        "settled_time": Float(0.45, gt=0, help="settling time for reference = 'settled' (s)"),
        "svd": Str("auto", choices=("auto", "dense", "randomized"),
                   help="SVD algorithm of the snapshot matrix"),
    },
    "tpwl": {
        "threshold": Float(200.0, gt=0, help="one-step prediction error above which a "
                                             "linearisation point is added (paper: 200)"),
        "weight_q": Float(0.0, ge=0, help="weight of the reduced-position error"),
        "weight_v": Float(1.0, ge=0, help="weight of the reduced-velocity error"),
        "variant": Str("code", choices=("code", "text"),
                       help="'code': add the state where the prediction ended (paper's "
                            "code); 'text': where it started (paper's Algorithm 1)"),
    },
    "discretize": {
        "rates": FloatList([0.05, 0.01], min_length=1, gt=0,
                           help="zero-order-hold sampling times (s)"),
    },
    "lqr": {
        "rate": Float(0.01, gt=0, help="sampling time of the gain schedule (s); must be one "
                                       "of discretize.rates"),
        "q_weight": Float(100.0, ge=0, help="weight on end-effector x and y"),
        "r_weight": Float(1e-5, gt=0, help="input weight (per mN^2)"),
    },
    "linear": {
        "lqr_r_weight": Float(1e-4, gt=0, help="input weight of the single LQR gain (ROMPC)"),
        "observer_r_weight": Float(1e-3, gt=0, help="measurement weight of the Luenberger "
                                                    "observer (dual DARE)"),
    },
    "koopman": {
        "degree": Int(2, ge=1, le=4, help="largest monomial degree of the lifted state"),
        "dt": Float(0.05, gt=0, help="sampling time of the lifted linear model (s)"),
        "regularization": Float(1e-6, ge=0, help="ridge weight of the least-squares fit"),
        "holdout_fraction": Float(0.2, ge=0, lt=1, help="share of the data kept out of the "
                                                        "fit to report its error"),
    },
    "validate": {
        "duration": Float(10.0, gt=0, help="length of the open-loop validation run (s)"),
        "seed": Int(0, ge=0, help="seed of the random validation input"),
    },
    "control": {
        "horizon": Int(5, ge=1, help="OCP horizon T (steps of control.dt)"),
        "dt": Float(0.05, gt=0, help="OCP step (s); must be one of discretize.rates"),
        "feedback_dt": Float(0.01, gt=0, help="feedback and estimator step (s)"),
        "replan_steps": Int(2, ge=1, help="OCP steps between two solves"),
        "q_weight": Float(100.0, ge=0, help="weight on end-effector x and y"),
        "r_weight": Float(1e-5, gt=0, help="input weight (per mN^2)"),
        "u_min": Float(0.0, help="lowest cable tension (mN)"),
        "u_max": Float(6000.0, gt=0, help="highest cable tension (mN)"),
        "x_bounds": FloatList([-23.0, 12.0], length=2, help="end-effector x range (mm)"),
        "y_bounds": FloatList([-18.5, 21.5], length=2, help="end-effector y range (mm)"),
        "settle_time": Float(2.0, ge=0, help="time before the controller starts (s)"),
        "duration": Float(12.0, gt=0, help="length of the closed-loop run (s)"),
        # The paper's y + N(0, 0.1 I) is a covariance: std sqrt(0.1), as its recorded runs show.
        "noise_std": Float(0.31622776601683794, ge=0,
                           help="measurement noise standard deviation (mm, mm/s)"),
        "seed": Int(0, ge=0, help="seed of the measurement noise"),
        "scp_max_iterations": Int(20, ge=1, help="SCP iterations per solve, at most"),
        "scp_tolerance": Float(1e-3, gt=0, help="SCP stops when the mean scaled state "
                                                "change is below this"),
        "trust_mode": Str("penalty", choices=("penalty", "constraint"),
                          help="SCP trust region: GuSTO penalty in the cost, or hard rows"),
        "trust_region": Float(0.5, gt=0, help="initial SCP trust-region radius (units of the "
                                              "largest |x| over the points)"),
        "trust_weight": Float(100.0, gt=0, help="weight of the penalised trust region"),
        "slack_penalty": Float(1e4, gt=0, help="exact penalty per mm of output-constraint "
                                               "violation per OCP knot"),
        "scp_time_limit": Float(0.08, gt=0, help="wall-time cap of one SCP call (s); the "
                                               "next plan is due after replan_steps × dt"),
    },
    "task": {
        "name": Str("figure8", choices=("figure8", "circle", "csv"),
                    help="reference trajectory of the end effector"),
        "center_x": Float(-5.5, help="centre of the shape, x (mm)"),
        "center_y": Float(1.5, help="centre of the shape, y (mm)"),
        "amplitude_x": Float(20.0, ge=0, help="half-width of the shape in x (mm)"),
        "amplitude_y": Float(10.0, ge=0, help="half-height of the shape in y (mm)"),
        "period": Float(10.0, gt=0, help="time for one lap (s)"),
        "csv": PathField(optional=True, help="CSV file with columns t, x, y "
                                             "(for name = 'csv')"),
    },
}


def suggest(word: str, options: list[str]) -> str:
    """A hint naming the closest of ``options`` and listing all of them."""
    close = difflib.get_close_matches(word, options, 1)
    known = ", ".join(sorted(options))
    return (f"did you mean {close[0]!r}? " if close else "") + f"known: {known}"


def validate_table(table: str, values: Mapping[str, Any],
                   base_dir: Path | None = None) -> dict[str, Any]:
    """Check one config table against :data:`SCHEMA` and fill its defaults.

    Parameters
    ----------
    table : str
        Table name, e.g. ``"pod"``.
    values : Mapping
        The parsed TOML table.
    base_dir : Path, optional
        Folder that relative paths resolve against.

    Returns
    -------
    dict
        Every key of the table's schema, in schema order, with the given or default value.

    Raises
    ------
    SchemaError
        With ``key`` = ``"<table>.<key>"`` for the first problem found.
    """
    fields = SCHEMA[table]
    for key in values:
        if key not in fields:
            raise SchemaError(f"{table}.{key}", "unknown key", suggest(key, list(fields)))
    out: dict[str, Any] = {}
    for key, field in fields.items():
        path = f"{table}.{key}"
        if key in values:
            if isinstance(values[key], dict):
                raise SchemaError(path, "expected a value, got a table", field.help)
            out[key] = field.check(values[key], path, base_dir)
        elif field.optional:
            out[key] = None
        elif field.default is REQUIRED:
            raise SchemaError(path, "missing required key", field.help)
        else:
            out[key] = field.check(field.default, path, base_dir)
    return out


def _ordered(table: str, key: str) -> Callable[[dict[str, dict[str, Any]]], str | None]:
    def check(tables: dict[str, dict[str, Any]]) -> str | None:
        lo, hi = tables[table][key]
        if not lo < hi:
            return f"{table}.{key}: lower bound must be below upper bound, got [{lo}, {hi}]"
        return None
    return check


def _u_range(tables: dict[str, dict[str, Any]]) -> str | None:
    c = tables["control"]
    if not c["u_min"] < c["u_max"]:
        return f"control.u_min: must be below control.u_max ({c['u_max']}), got {c['u_min']}"
    return None


def _rate_in(table: str, key: str) -> Callable[[dict[str, dict[str, Any]]], str | None]:
    def check(tables: dict[str, dict[str, Any]]) -> str | None:
        rates = tables["discretize"]["rates"]
        value = tables[table][key]
        if not any(math.isclose(value, r, rel_tol=1e-12) for r in rates):
            return f"{table}.{key}: must be one of discretize.rates {rates}, got {value}"
        return None
    return check


def _unique_rates(tables: dict[str, dict[str, Any]]) -> str | None:
    rates = tables["discretize"]["rates"]
    names = [f"dt_{r:g}" for r in rates]
    if len(set(names)) != len(names):
        return f"discretize.rates: rates must be distinct, got {rates}"
    return None


def _task_csv(tables: dict[str, dict[str, Any]]) -> str | None:
    task = tables["task"]
    if task["name"] == "csv" and task["csv"] is None:
        return "task.csv: missing; task.name = 'csv' needs a CSV file with columns t, x, y"
    if task["csv"] is not None and not task["csv"].is_file():
        return f"task.csv: file not found: {task['csv']}"
    return None


#: Checks across keys: functions of all validated tables returning an error text
#: (starting with the key path) or None.
CROSS_CHECKS: list[Callable[[dict[str, dict[str, Any]]], str | None]] = [
    _ordered("control", "x_bounds"),
    _ordered("control", "y_bounds"),
    _u_range,
    _unique_rates,
    _rate_in("lqr", "rate"),
    _rate_in("control", "dt"),
    _rate_in("control", "feedback_dt"),
    _task_csv,
]


def check_cross(tables: dict[str, dict[str, Any]]) -> None:
    """Run :data:`CROSS_CHECKS`; raise :class:`SchemaError` for the first failure."""
    for check in CROSS_CHECKS:
        problem = check(tables)
        if problem:
            key, _, message = problem.partition(": ")
            raise SchemaError(key, message)
