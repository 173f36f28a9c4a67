"""Recordings of a real robot as episodes: the ``[log]`` table, shared by every model
fitted from data.

A log is a set of CSV files with a header row, each file one *episode*: a free decay
(``log.decays``), a controlled run (``log.runs``) or a recording at rest (``log.rest``).
Every column is a declared input (``log.inputs``, in the lab's units, kept as given), a
position coordinate (``log.tip``, ``log.observed``, in ``log.length_unit``; softrom works in
mm) or the time column (``log.time``, s). A file without the time column is sampled at
``log.rate_hz``. Row k's inputs are the ones held from sample k to k + 1.

- A decay's row 0 may hold the input just released; every later input is zero (below
  ``log.input_zero`` of the input's range over the log). A decay pushed by hand has no input
  column at all. Each decay's settled tail (its last tenth) is its own rest position: the
  robot is hysteretic, so decays are fitted relative to their own rest and the spread of the
  rests is reported; a decay that never moves is dropped with a warning.
- Timestamps within ±25 % of the nominal step ``1 / rate_hz`` are resampled to it (positions
  linearly, inputs held); a larger gap splits the episode in two with a warning, never
  bridged.
- Held-out episodes (``log.holdout``; default: the last run) are whole files, kept out of
  every fit.

Everything that makes a recording unusable is a :class:`LogError` naming the file, the line
and the column, raised when the config is loaded (the stages' checks call :func:`read_log`).
"""

from __future__ import annotations

import csv
import glob
import hashlib
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from softrom.core.schema import Field, Float, SchemaError, Str
from softrom.stages.base import Stage
from softrom.stages.errors import StageError

__all__ = ["LOG_TABLE", "Episode", "LogError", "LogStage", "RobotLog", "log_of", "read_episodes",
           "training_log",
           "read_log"]

#: Relative deviation of a sample interval from the nominal step that is resampled; a longer
#: interval is a gap (the episode is split), a shorter one an error.
STEP_TOLERANCE = 0.25

#: Share of a decay, at its end, whose mean is the decay's rest position.
TAIL = 0.1

#: A decay whose tip moves less than this share of the largest decay's amplitude never moved.
STILL = 0.01

#: Position span (mm, over a file's position columns) below which ``length_unit = "mm"``
#: looks like metres, and above which ``length_unit = "m"`` looks like millimetres.
SPAN_MM = (5.0, 5000.0)

_TO_MM = {"m": 1000.0, "mm": 1.0}


class LogError(ValueError):
    """A recording that cannot be used: the file, where in it (line, column) and the problem."""

    def __init__(self, path: Path, problem: str) -> None:
        self.path, self.problem = Path(path), problem
        super().__init__(f"{self.path.name}: {problem}")


@dataclass(frozen=True)
class _Paths(Field):
    """A list of file paths or glob patterns, each resolved against the config's folder."""

    def check(self, value: Any, key: str, base_dir: Path | None = None) -> Any:
        items = super().check(value, key, base_dir)
        out = []
        for item in items:
            path = Path(item).expanduser()
            if not path.is_absolute() and base_dir is not None:
                path = base_dir / path
            out.append(Path(path.absolute()))
        return out


def _paths(default: Any, help: str, optional: bool = False) -> Field:  # noqa: A002
    return _Paths("list", default, item="path", optional=optional, help=help)


def _names(default: Any, help: str, length: int | None = None,  # noqa: A002
           optional: bool = False) -> Field:
    return Field("list", default, item="str", length=length, optional=optional,
                 min_length=None if length else 1, help=help)


#: The ``[log]`` table: the recordings the data-driven models (``ssm``, ``koopman``) are
#: fitted on instead of FEM data; a config with it needs no ``[robot]``.
LOG_TABLE = {
    "decays": _paths(["decays/*.csv"],
                     "free decays, one per file (globs, sorted): row 0 may hold the released "
                     "input, then every input 0; a decay pushed by hand has no input column. "
                     "[] builds no SSMR (koopman is fitted on the runs alone)"),
    "runs": _paths(["runs/*.csv"], "controlled runs, one per file (globs, sorted)"),
    "rest": _paths([], "recordings at rest, one per file; when given, their mean is the "
                       "equilibrium (else the mean of the decays' rest positions)"),
    "rate_hz": Float(100.0, gt=0, unit="Hz",
                     help="nominal sample rate: of the rows of a file without a time column; "
                          "a time column's timestamps are resampled to it"),
    "length_unit": Str("m", choices=("m", "mm"), help="unit of the position columns"),
    "inputs": _names(["u1", "u2", "u3", "u4", "u5", "u6"],
                     "the input columns (in the lab's units, kept as given)"),
    "tip": _names(["x3", "y3", "z3"], "the columns of the point the controllers track",
                  length=3),
    "observed": _names(None, "the measured position columns (default: tip)", optional=True),
    "holdout": _paths(None, "episodes held out of every fit (paths as in decays/runs); "
                            "default: the last run", optional=True),
    "input_zero": Float(1e-6, ge=0, lt=1, unit="1",
                        help="an input counts as zero below this fraction of its range"),
    "time": Str("t", help="name of the time column (s), if a file has one"),
}


@dataclass(frozen=True)
class Episode:
    """One evenly sampled piece of one recording.

    Attributes
    ----------
    path : Path
        The file.
    name : str
        The file's path relative to the config's folder (as ``log.holdout`` names it), with
        ``[i]`` appended for the i-th piece of a file split at a gap.
    kind : str
        ``"decay"``, ``"run"`` or ``"rest"``.
    digest : str
        SHA-256 of the file's bytes.
    lines : tuple of int
        Lines of the file of the piece's first and last row.
    u : ndarray, shape (T, m)
        Input of each row, held until the next row, in the log's units (zeros for a decay
        pushed by hand).
    y : ndarray, shape (T, n_obs)
        The observed coordinates, mm.
    tip : ndarray, shape (T, 3)
        The tip, mm.
    input_lines : ndarray of int, shape (T,)
        The file line each sample's input was read from (messages name it).
    """

    path: Path
    name: str
    kind: str
    digest: str
    lines: tuple[int, int]
    u: np.ndarray
    y: np.ndarray
    tip: np.ndarray
    input_lines: np.ndarray

    @property
    def rest(self) -> np.ndarray:
        """The tip's rest position (3,), mm: the mean of the episode's last tenth."""
        return self.tip[-max(1, int(round(TAIL * self.tip.shape[0]))):].mean(axis=0)

    @property
    def amplitude(self) -> float:
        """Largest distance of the tip from its rest position, mm."""
        return float(np.max(np.linalg.norm(self.tip - self.rest, axis=1)))


@dataclass(frozen=True)
class RobotLog:
    """The episodes of a ``[log]`` table, read and checked.

    Attributes
    ----------
    dt : float
        Sample interval, s (``1 / log.rate_hz``).
    input_names, tip_names, observed_names : tuple of str
    decays, runs, rest : tuple of Episode
        In sorted file order; pieces of a split file in time order; decays that never move
        are left out.
    held_out : frozenset of str
        Names of the held-out files (relative paths).
    """

    dt: float
    input_names: tuple[str, ...]
    tip_names: tuple[str, ...]
    observed_names: tuple[str, ...]
    decays: tuple[Episode, ...]
    runs: tuple[Episode, ...]
    rest: tuple[Episode, ...]
    held_out: frozenset[str]

    def held(self, episode: Episode) -> bool:
        """Whether ``episode`` (or the file it is a piece of) is held out."""
        return episode.name.split("[")[0] in self.held_out

    def split(self, kind: str) -> tuple[list[Episode], list[Episode]]:
        """(training, held-out) episodes of ``kind`` (``"decays"`` or ``"runs"``)."""
        episodes = getattr(self, kind)
        return ([e for e in episodes if not self.held(e)], [e for e in episodes if self.held(e)])

    @property
    def equilibrium(self) -> np.ndarray:
        """The tip's rest position (3,), mm: the mean of the rest recordings, else of the
        decays' own rest positions."""
        source = self.rest or self.decays
        return np.mean([e.tip.mean(axis=0) if e.kind == "rest" else e.rest for e in source],
                       axis=0)

    @property
    def rest_spread(self) -> float:
        """Largest distance of a decay's rest position from their mean, mm (hysteresis)."""
        if not self.decays:
            return 0.0
        rests = np.array([e.rest for e in self.decays])
        return float(np.max(np.linalg.norm(rests - rests.mean(axis=0), axis=1)))

    @property
    def digest(self) -> str:
        """SHA-256 over the episodes' file names and digests: identifies the robot's data."""
        h = hashlib.sha256()
        for e in (*self.decays, *self.runs, *self.rest):
            h.update(f"{e.kind}:{e.name}:{e.digest}\n".encode())
        return h.hexdigest()

    @property
    def input_max(self) -> np.ndarray:
        """Largest logged value of each input (m,), in the log's units."""
        return np.max(np.vstack([e.u for e in (*self.runs, *self.decays)]), axis=0)

    def manifest(self) -> dict[str, Any]:
        """The episodes, their digests and what is held out, for a model's manifest."""
        return {kind: {e.name: e.digest for e in getattr(self, kind)}
                for kind in ("decays", "runs", "rest")} | {"holdout": sorted(self.held_out)}

    @property
    def training(self) -> list[Episode]:
        """Every decay and run that is not held out, decays first."""
        return [*self.split("decays")[0], *self.split("runs")[0]]

    @property
    def held_out_episodes(self) -> list[Episode]:
        """Every held-out decay and run, decays first."""
        return [*self.split("decays")[1], *self.split("runs")[1]]


def expand(table: dict[str, Any], key: str) -> list[Path]:
    """The files of ``log.<key>``: every pattern expanded, sorted, without duplicates.

    Raises
    ------
    SchemaError
        A path without a wildcard that names no file.
    """
    files: set[Path] = set()
    for i, pattern in enumerate(table[key] or []):
        if glob.has_magic(str(pattern)):
            files.update(Path(p) for p in glob.glob(str(pattern)) if Path(p).is_file())
        elif Path(pattern).is_file():
            files.add(Path(pattern))
        else:
            raise SchemaError(f"log.{key}[{i}]", f"file not found: {pattern}")
    return sorted(files)


def _number(text: str, path: Path, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise LogError(path, f"line {line}, column {column!r}: not a number: {text!r}") from None
    if not math.isfinite(value):
        raise LogError(path, f"line {line}, column {column!r}: {text.strip()} (every value must "
                             f"be a finite number; fill or cut the missing samples)")
    return value


def _table(path: Path) -> tuple[list[str], np.ndarray, list[int], bytes]:
    """Header, values (rows, columns), the file line of each row, and the file's bytes."""
    try:
        data = path.read_bytes()
        text = data.decode("utf-8-sig")
    except OSError as exc:
        raise LogError(path, f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise LogError(path, f"not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    reader = csv.reader(text.splitlines())
    header = [h.strip() for h in next(reader, [])]
    if not header or header == [""]:
        raise LogError(path, "empty file: expected a header row naming the columns")
    for i, name in enumerate(header):
        if not name:
            raise LogError(path, f"line 1: column {i + 1} has no name")
        if header.index(name) != i:
            raise LogError(path, f"line 1: column {name!r} appears twice")
    rows, lines = [], []
    for line, row in enumerate(reader, start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise LogError(path, f"line {line}: {len(row)} values for {len(header)} columns")
        rows.append([_number(cell, path, line, header[j]) for j, cell in enumerate(row)])
        lines.append(line)
    if len(rows) < 2:
        raise LogError(path, f"{len(rows)} data rows: an episode needs at least 2")
    return header, np.asarray(rows), lines, data


def _columns(path: Path, header: list[str], kind: str, table: dict[str, Any]
             ) -> tuple[list[str], list[str]]:
    """(input columns present, position columns) of a file; every column must be declared."""
    inputs, positions = list(table["inputs"]), _position_names(table)
    declared = {*inputs, *positions, table["time"]}
    undeclared = [h for h in header if h not in declared]
    if undeclared:
        raise LogError(path, f"line 1: undeclared column(s) {', '.join(map(repr, undeclared))}; "
                             f"every column is one of log.inputs, log.tip, log.observed or "
                             f"log.time = {table['time']!r} (declared: {', '.join(declared)})")
    present = [c for c in inputs if c in header]
    # A decay pushed by hand, or a recording at rest, may have no input column at all.
    unforced = kind != "run" and not present
    missing = [c for c in positions if c not in header]
    missing += [] if unforced else [c for c in inputs if c not in header]
    if missing:
        why = (" (a decay pushed by hand may lack every input column, not some)"
               if kind != "run" and present else "")
        raise LogError(path, f"line 1: missing column(s) {', '.join(map(repr, missing))}{why}")
    return present, positions


def _position_names(table: dict[str, Any]) -> list[str]:
    observed = list(table["observed"] or table["tip"])
    return observed + [c for c in table["tip"] if c not in observed]


def _pieces(path: Path, t: np.ndarray, lines: list[int], dt: float) -> list[slice]:
    """Row ranges between the gaps of a file's clock (each piece evenly sampled up to ±25 %)."""
    steps = np.diff(t)
    back = np.flatnonzero(steps <= 0)
    if back.size:
        k = int(back[0])
        raise LogError(path, f"line {lines[k + 1]}, column 't': t = {t[k + 1]:g} s is not "
                             f"after line {lines[k]}'s t = {t[k]:g} s: the clock restarts "
                             f"inside the file; write one file per episode")
    short = np.flatnonzero(steps < (1 - STEP_TOLERANCE) * dt)
    if short.size:
        k = int(short[0])
        raise LogError(path, f"line {lines[k + 1]}, column 't': t steps by {steps[k]:g} s, "
                             f"less than {1 - STEP_TOLERANCE:g} of the nominal step {dt:g} s "
                             f"(log.rate_hz); is log.rate_hz right?")
    gaps = np.flatnonzero(steps > (1 + STEP_TOLERANCE) * dt)
    cuts = [0, *(int(k) + 1 for k in gaps), t.size]
    for k in gaps:
        warnings.warn(f"{path.name}: line {lines[k + 1]}: a gap of {steps[k]:g} s after "
                      f"t = {t[k]:g} s (nominal step {dt:g} s): the episode is split there, "
                      f"not bridged", stacklevel=4)
    return [slice(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


def _resample(t: np.ndarray, u: np.ndarray, y: np.ndarray, dt: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs (held) and positions (linear) at ``t[0] + k dt``, and the row each input is
    held from; unchanged on an even clock."""
    n = int(math.floor((t[-1] - t[0]) / dt * (1 + 1e-9))) + 1
    grid = t[0] + dt * np.arange(n)
    if n == t.size and np.allclose(t, grid, rtol=0, atol=1e-6 * dt):
        return u, y, np.arange(t.size)
    held = np.clip(np.searchsorted(t, grid + 1e-9 * dt, side="right") - 1, 0, t.size - 1)
    return (u[held], np.column_stack([np.interp(grid, t, y[:, j]) for j in range(y.shape[1])]),
            held)


def _read(path: Path, name: str, kind: str, table: dict[str, Any]) -> list[Episode]:
    header, values, lines, data = _table(path)
    inputs, positions = _columns(path, header, kind, table)
    col = {h: j for j, h in enumerate(header)}
    dt = 1.0 / table["rate_hz"]
    if table["time"] in col:
        t = values[:, col[table["time"]]]
    else:
        t = dt * np.arange(values.shape[0])
    scale = _TO_MM[table["length_unit"]]
    y_all = values[:, [col[c] for c in positions]] * scale
    span = y_all.max(axis=0) - y_all.min(axis=0)
    total = float(y_all.max() - y_all.min())
    j = int(np.argmax(span))
    lo, hi = lines[int(np.argmin(y_all[:, j]))], lines[int(np.argmax(y_all[:, j]))]
    where = f"lines {min(lo, hi)}–{max(lo, hi)}, column {positions[j]!r}"
    if table["length_unit"] == "mm" and total < SPAN_MM[0] and kind != "rest":
        raise LogError(path, f"{where}: the positions span {total:.4g} mm with log.length_unit "
                             f"= 'mm': they look like metres; set log.length_unit = 'm'")
    if table["length_unit"] == "m" and total > SPAN_MM[1]:
        raise LogError(path, f"{where}: the positions span {total:.4g} mm with log.length_unit "
                             f"= 'm': they look like millimetres; set log.length_unit = 'mm'")
    m = len(table["inputs"])
    u_all = values[:, [col[c] for c in inputs]] if inputs else np.zeros((values.shape[0], m))
    tip_index = [positions.index(c) for c in table["tip"]]
    n_obs = len(table["observed"] or table["tip"])
    digest = hashlib.sha256(data).hexdigest()
    pieces = _pieces(path, t, lines, dt)
    out = []
    for i, rows in enumerate(pieces):
        if rows.stop - rows.start < 2:
            warnings.warn(f"{path.name}: line {lines[rows.start]}: a piece of one row between "
                          f"gaps is dropped", stacklevel=3)
            continue
        u, y, held = _resample(t[rows], u_all[rows], y_all[rows], dt)
        out.append(Episode(path=path, name=name if len(pieces) == 1 else f"{name}[{i}]",
                           kind=kind, digest=digest, lines=(lines[rows.start],
                                                            lines[rows.stop - 1]),
                           u=u, y=y[:, :n_obs], tip=y[:, tip_index],
                           input_lines=np.asarray(lines)[rows][held]))
    return out


def _check_decay_inputs(decays: list[Episode], ranges: np.ndarray, table: dict[str, Any]
                        ) -> None:
    zero = table["input_zero"] * ranges
    for e in decays:
        first = 0 if e.name.endswith("]") and not e.name.endswith("[0]") else 1
        busy = np.argwhere(np.abs(e.u[first:]) > zero)
        if busy.size:
            k, j = int(busy[0][0]) + first, int(busy[0][1])
            raise LogError(e.path, f"line {e.input_lines[k]}, column "
                                   f"{table['inputs'][j]!r}: input {e.u[k, j]:g} after the "
                                   f"decay's first row; a decay's inputs are 0 after row 0 (the "
                                   f"released input); record it as a run (log.runs) instead")


def read_log(table: dict[str, Any], base_dir: Path | None = None) -> RobotLog:
    """Read and check every episode of a validated ``[log]`` table.

    Parameters
    ----------
    table : dict
        The ``[log]`` table as :func:`softrom.core.schema.validate_table` returns it (paths
        absolute).
    base_dir : Path, optional
        The config's folder; episode names are relative to it (default: the common folder
        of the files).

    Returns
    -------
    RobotLog

    Raises
    ------
    LogError
        A file that cannot be used (see the module docstring), naming file, line, column.
    SchemaError
        A key that does not fit the files: a path that names no file, a holdout that is no
        episode, a column named twice in the declarations.
    """
    every = [p for key in ("decays", "runs", "rest") for p in expand(table, key)]
    stats = tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in every)
    key = (repr(sorted(table.items())), str(base_dir), stats)
    if key not in _READ:
        # One config at a time, read by its checks (names relative to the files' common
        # folder) and by its stages and commands (relative to the config's folder).
        while len(_READ) >= 2:
            _READ.pop(next(iter(_READ)))
        _READ[key] = _read_all(table, base_dir)
    return _READ[key]


_READ: dict[tuple, RobotLog] = {}


def read_episodes(table: dict[str, Any], path: Path, base_dir: Path | None = None,
                  kind: str = "run") -> list[Episode]:
    """One file in the ``[log]`` format, read and checked as an episode of ``kind``.

    The checks are those of :func:`read_log` on a file of the log: declared and present
    columns, finite numbers, a clock that never restarts, positions whose span fits
    ``log.length_unit``; a gap in the clock splits the file (with a warning).

    Parameters
    ----------
    table : dict
        The validated ``[log]`` table.
    path : Path
        The file (need not be one of the log's).
    base_dir : Path, optional
        The episode's name is relative to it (default: the file's name).
    kind : {"run", "decay", "rest"}
        What the file is; a ``"decay"`` is also checked for inputs after its first row.

    Returns
    -------
    list of Episode
        The file's pieces in time order (one unless the clock has a gap).

    Raises
    ------
    LogError
        A file that cannot be used, naming the file, the line and the column.
    """
    if kind not in ("run", "decay", "rest"):
        raise ValueError(f"kind: must be 'run', 'decay' or 'rest', got {kind!r}")
    path = Path(path).absolute()
    if not path.is_file():
        raise LogError(path, "no such file")
    episodes = _read(path, _relative(path, base_dir), kind, table)
    if kind == "decay":
        u = np.vstack([e.u for e in episodes])
        ranges = u.max(axis=0) - u.min(axis=0)
        _check_decay_inputs(episodes, np.where(ranges > 0, ranges, 1.0), table)
    return episodes


def _read_all(table: dict[str, Any], base_dir: Path | None) -> RobotLog:
    positions = _position_names(table)
    clash = sorted(set(table["inputs"]) & {*positions, table["time"]})
    if clash or len(set(table["inputs"])) != len(table["inputs"]):
        raise SchemaError("log.inputs", f"a column is declared twice: "
                                        f"{', '.join(clash) or 'inputs repeat'}")
    files = {kind: expand(table, key) for kind, key in
             (("decay", "decays"), ("run", "runs"), ("rest", "rest"))}
    every = [p for paths in files.values() for p in paths]
    if base_dir is None and every:
        base_dir = Path(os.path.commonpath([p.parent for p in every]))
    names = {p: _relative(p, base_dir) for p in every}
    episodes = {kind: [e for p in paths for e in _read(p, names[p], kind, table)]
                for kind, paths in files.items()}
    driven = episodes["run"] + episodes["decay"]
    if driven:
        u = np.vstack([e.u for e in driven])
        ranges = u.max(axis=0) - u.min(axis=0)
        _check_decay_inputs(episodes["decay"], np.where(ranges > 0, ranges, 1.0), table)
    decays = episodes["decay"]
    if decays:
        largest = max(e.amplitude for e in decays)
        still = [e for e in decays if e.amplitude <= STILL * largest]
        for e in still:
            warnings.warn(f"{e.name}: the tip moves at most {e.amplitude:.3g} mm from its rest "
                          f"(the largest decay: {largest:.3g} mm): this decay never moves and "
                          f"is dropped", stacklevel=2)
        decays = [e for e in decays if e not in still]
    if table["holdout"] is None:
        held = {names[files["run"][-1]]} if files["run"] else set()
    else:
        held = set()
        for i, path in enumerate(table["holdout"]):
            if Path(path) not in names or Path(path) in files["rest"]:
                raise SchemaError(f"log.holdout[{i}]", f"not a decay or run of the log: "
                                                       f"{path}")
            held.add(names[Path(path)])
    return RobotLog(dt=1.0 / table["rate_hz"], input_names=tuple(table["inputs"]),
                    tip_names=tuple(table["tip"]),
                    observed_names=tuple(table["observed"] or table["tip"]),
                    decays=tuple(decays), runs=tuple(episodes["run"]),
                    rest=tuple(episodes["rest"]), held_out=frozenset(held))


def _relative(path: Path, base: Path | None) -> str:
    try:
        return Path(path).relative_to(base).as_posix() if base else Path(path).name
    except ValueError:
        return Path(path).as_posix()


def training_log(tables: dict[str, Any], fits: str) -> tuple[RobotLog | None, str | None]:
    """The config's recordings for a model's config-time check, or the config error.

    Parameters
    ----------
    tables
        The validated config tables (with ``log``).
    fits
        What the training runs fit, for the message (e.g. ``"koopman"``).

    Returns
    -------
    (log, None), or (None, message) when the recordings cannot be read or no controlled run
    is left for training (every run held out).
    """
    try:
        log = read_log(tables["log"])
    except LogError as exc:
        return None, f"log: {exc}"
    except SchemaError as exc:
        return None, f"{exc.key}: {exc.message}"
    if not log.split("runs")[0]:
        return None, (f"log.runs: no controlled run to fit {fits} on"
                      + (" (every run is held out: log.holdout)" if log.runs else ""))
    return log, None


def log_of(config: Any) -> RobotLog:
    """The ``[log]`` episodes of a validated config, for a stage's run function.

    Raises
    ------
    StageError
        A recording that cannot be used (the config check reports it first).
    """
    try:
        return read_log(config.tables["log"], config.base_dir)
    except (LogError, SchemaError) as exc:
        raise StageError("log", str(exc)) from exc


@dataclass(frozen=True)
class LogStage(Stage):
    """A stage fitted on the ``[log]`` episodes: its parameters hold every episode file (as
    its content digest) instead of the patterns, so a changed, added or removed file re-keys
    it, and its manifest lists them under ``input_files``.

    Attributes
    ----------
    fem_only : tuple of str
        Keys of the stage's table that only apply to FEM data (``ssm.controlled`` names a
        simulated run); they are left out of its parameters, so its key and manifest hold
        nothing the recordings do not use.
    """

    fem_only: tuple[str, ...] = ()

    def parameters(self, config: Any) -> dict[str, Any]:
        values = super().parameters(config)
        for key in self.fem_only:
            values.get(self.name, {}).pop(key, None)
        table = dict(config.tables["log"])
        for key in ("decays", "runs", "rest"):
            table[key] = expand(table, key)
        values["log"] = table
        return values

    def input_files(self, config: Any) -> dict[str, str]:
        """Every episode file of the log (relative to the config's folder) and its SHA-256."""
        table = config.tables["log"]
        files = sorted({p for key in ("decays", "runs", "rest") for p in expand(table, key)})
        return {_relative(p, config.base_dir): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in files}
