"""Reference trajectories of the tracked end-effector coordinates: figure-8, circle,
set-point, CSV.

A shape is drawn in a plane (``task.plane``, default ``xy``) of the end effector's
(x, y, z); the third coordinate holds its centre. The reference keeps the coordinates the
controllers track (``control.track``), in the order x, y, z.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from softrom.core.schema import Float, PathField, Str

__all__ = ["PLANES", "TASK_NAMES", "TASK_TABLE", "Reference", "TaskError", "make_task"]

#: The task shapes; ``csv`` reads the reference from a file.
TASK_NAMES = ("figure8", "circle", "setpoint", "csv")

#: The planes a shape can be drawn in: its first and second in-plane coordinate.
PLANES = ("xy", "xz", "yz")

_AXES = ("x", "y", "z")

#: The ``[task]`` config table: the reference the controllers track.
TASK_TABLE = {
    "name": Str("figure8", choices=TASK_NAMES,
                help="reference of the end effector: figure8 (in plane ab: a = -amplitude_a "
                     "sin(th) + center_a, b = amplitude_b sin(2 th) + center_b), circle, "
                     "setpoint (hold the centre) or csv (the file task.csv)"),
    "plane": Str("xy", choices=PLANES,
                 help="plane of the figure8 and circle; the third coordinate holds its centre"),
    "center_x": Float(-5.5, unit="mm", help="centre of the shape, x"),
    "center_y": Float(1.5, unit="mm", help="centre of the shape, y"),
    "center_z": Float(None, optional=True, unit="mm",
                      help="centre of the shape, z; needed when control.track includes z"),
    "amplitude_x": Float(20.0, ge=0, unit="mm", help="half-width of the shape in x"),
    "amplitude_y": Float(10.0, ge=0, unit="mm", help="half-height of the shape in y"),
    "amplitude_z": Float(10.0, ge=0, unit="mm", help="half-extent of the shape in z"),
    "radius": Float(None, optional=True, gt=0, unit="mm",
                    help="circle only: a circle of this radius about the centre, starting at "
                         "its lowest point in the plane's second coordinate; unset: the "
                         "ellipse of the plane's amplitudes that starts at the centre"),
    "period": Float(10.0, gt=0, unit="s", help="time for one lap (figure8, circle); length of "
                                               "the setpoint reference"),
    "csv": PathField(optional=True, help="CSV file with a header row: column t (s from the "
                                         "controller's start) and one column per tracked "
                                         "coordinate, named x, y, z (mm); for name = 'csv'"),
}


class TaskError(ValueError):
    """A task that cannot be run (unknown name, unreadable or malformed file)."""


@dataclass(frozen=True)
class Reference:
    """A sampled reference of the tracked coordinates in mm, linearly interpolated.

    Before its first sample it holds the first value; after its last sample, the last.

    Attributes
    ----------
    name : str
    t : ndarray, shape (K,)
        Absolute times (s), increasing.
    values : ndarray, shape (K, k)
        Desired positions (mm) of the ``k`` tracked coordinates.
    coords : tuple of str
        The tracked coordinates (``"x"``, ``"y"``, ``"z"``), one per column of ``values``.
    """

    name: str
    t: np.ndarray
    values: np.ndarray
    coords: tuple[str, ...] = ("x", "y")

    def __post_init__(self) -> None:
        if self.values.ndim != 2 or self.values.shape != (self.t.size, len(self.coords)):
            raise TaskError(f"task {self.name}: {len(self.coords)} coordinates "
                            f"{', '.join(self.coords)} need values of shape "
                            f"({self.t.size}, {len(self.coords)}), got {self.values.shape}")
        # np.interp copies a strided column at every call: the controllers call this on
        # every replan, so the columns are kept contiguous once
        object.__setattr__(self, "_columns", tuple(
            np.ascontiguousarray(self.values[:, i], dtype=float)
            for i in range(self.values.shape[1])))

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        """Desired positions at times ``t``, shape (..., k)."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, column) for column in self._columns], axis=-1)

    @property
    def dim(self) -> int:
        """Number of tracked coordinates k."""
        return len(self.coords)

    @property
    def end(self) -> float:
        """Time of the last sample (s)."""
        return float(self.t[-1])


def _centre(table: Mapping[str, Any], axis: str, track: Sequence[str]) -> float:
    value = table.get(f"center_{axis}")
    if value is None:
        raise TaskError(f"task.center_{axis}: unset, but control.track = {list(track)} "
                        f"tracks {axis}: give the shape's {axis} (mm)")
    return float(value)


def _shape(name: str, start: float, period: float, table: Mapping[str, Any],
           track: Sequence[str], samples: int = 2001) -> Reference:
    t = start + np.linspace(0.0, period, samples)
    th = 2.0 * np.pi * (t - start) / period
    plane = str(table.get("plane") or "xy")
    if plane not in PLANES:
        raise TaskError(f"task.plane: must be one of {', '.join(PLANES)}, got {plane!r}")
    a, b = plane
    radius = table.get("radius")
    curves: dict[str, np.ndarray] = {}
    if name != "setpoint":
        # Only the coordinates the reference keeps are evaluated, so an unset centre of an
        # untracked coordinate is never needed.
        ca = _centre(table, a, track) if a in track else 0.0
        cb = _centre(table, b, track) if b in track else 0.0
        aa, ab = float(table[f"amplitude_{a}"]), float(table[f"amplitude_{b}"])
        if name == "figure8":
            # The paper's: x = -20 sin(th) - 5.5, y = 10 sin(2 th) + 1.5.
            curves = {a: -aa * np.sin(th) + ca, b: ab * np.sin(2 * th) + cb}
        elif radius is not None:
            r = float(radius)
            curves = {a: -r * np.sin(th) + ca, b: -r * np.cos(th) + cb}
        else:
            # Starts at the centre and goes round once, smoothly (no jump from the
            # figure-8's start point).
            curves = {a: -aa * np.sin(th) + ca, b: ab * (1 - np.cos(th)) + cb}
    cols = [curves[c] if c in curves else np.full(t.size, _centre(table, c, track))
            for c in track]
    return Reference(name, t, np.stack(cols, axis=1), tuple(track))


def _number(path: Path, line: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise TaskError(f"task file {path}, line {line}, column {column}: not a number: "
                        f"{text.strip()!r}") from None
    if not np.isfinite(value):
        raise TaskError(f"task file {path}, line {line}, column {column}: not a finite "
                        f"number: {text.strip()!r}")
    return value


def _header(path: Path, line: int, row: list[str], track: Sequence[str]) -> dict[str, int]:
    """Column index of ``t`` and of every tracked coordinate in the header row."""
    names = [c.strip().lower() for c in row]
    shown = ",".join(c.strip() for c in row)
    for i, name in enumerate(names):
        if name not in ("t", *_AXES):
            raise TaskError(f"task file {path}, line {line}: column {i + 1} is {row[i]!r}; "
                            f"columns are t, x, y, z (header {shown!r})")
        if names.index(name) != i:
            raise TaskError(f"task file {path}, line {line}: column {name!r} appears twice "
                            f"(header {shown!r})")
    needed = ["t", *track]
    missing = [c for c in needed if c not in names]
    if missing:
        raise TaskError(f"task file {path}, line {line}: no column {', '.join(missing)}; "
                        f"tracking {', '.join(track)} (control.track) needs the header "
                        f"{','.join(needed)!r}, got {shown!r}")
    return {c: names.index(c) for c in needed}


def _read_csv(path: Path, start: float, track: Sequence[str]) -> Reference:
    if not path.is_file():
        raise TaskError(f"task file {path}: no such file")
    header: dict[str, int] | None = None
    width = 0
    data: list[list[float]] = []
    lines: list[int] = []
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        for row in reader:
            line = reader.line_num
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            if header is None:
                header, width = _header(path, line, row, track), len(row)
                continue
            if len(row) != width:
                raise TaskError(f"task file {path}, line {line}: {len(row)} values, the "
                                f"header has {width} columns")
            data.append([_number(path, line, c, row[i]) for c, i in header.items()])
            lines.append(line)
    if header is None:
        raise TaskError(f"task file {path}: empty")
    arr = np.asarray(data, dtype=float).reshape(-1, 1 + len(track))
    if arr.shape[0] < 2:
        raise TaskError(f"task file {path}: needs at least 2 samples, got {arr.shape[0]}")
    bad = np.flatnonzero(np.diff(arr[:, 0]) <= 0)
    if bad.size:
        i = int(bad[0])
        raise TaskError(f"task file {path}, line {lines[i + 1]}, column t: t must increase "
                        f"({arr[i, 0]:g} then {arr[i + 1, 0]:g})")
    # Times in the file count from the controller's start.
    return Reference(f"csv:{path.name}", arr[:, 0] + start, arr[:, 1:], tuple(track))


def make_task(spec: str, table: Mapping[str, Any] | None = None, *, start: float = 2.0,
              sample_dt: float | None = 0.01, track: Sequence[str] = ("x", "y")
              ) -> Reference:
    """The reference of a task.

    Parameters
    ----------
    spec : str
        ``figure8``, ``circle``, ``setpoint`` or ``csv:PATH`` (a header row, column t in s
        from the controller's start and one column per tracked coordinate, x, y or z, in mm).
    table : mapping, optional
        The config's ``[task]`` table: ``plane``, ``center_x`` / ``_y`` / ``_z``,
        ``amplitude_x`` / ``_y`` / ``_z``, ``radius``, ``period`` (defaults: the paper's
        figure-8 in x-y).
    start : float
        Time the controller starts (s): the reference's time origin.
    sample_dt : float or None
        The paper samples its shapes as ``theta = linspace(0, 2 pi, period / dt)`` over
        the feedback samples, so theta reaches 2 pi one sample before ``start + period``
        (an effective period of ``period - dt``); this reproduces its Table I MSEs
        (0.0661 / 5.80 / 0.17 mm² from the recorded runs). ``None``: exact period.
    track : sequence of str
        The tracked coordinates (``control.track``): the reference's columns.

    Returns
    -------
    Reference
        Values of shape (K, len(track)).

    Raises
    ------
    TaskError
        Unknown task, a malformed CSV file (naming its line and column), or a shape that
        needs the unset centre of a tracked coordinate.
    """
    track = tuple(track)
    if not track or any(a not in _AXES for a in track):
        raise TaskError(f"control.track: expected some of x, y, z, got {list(track)}")
    table = {k: f.default for k, f in TASK_TABLE.items() if not f.optional} | dict(table or {})
    period = float(table["period"])
    if spec.startswith("csv:"):
        return _read_csv(Path(spec[4:]), start, track)
    if spec == "csv":
        path = table.get("csv")
        if not path:
            raise TaskError("task.csv: the csv task needs a file (task.csv or --task csv:PATH)")
        return _read_csv(Path(path), start, track)
    if spec in ("figure8", "circle", "setpoint"):
        if sample_dt is not None:
            period = period - sample_dt
        return _shape(spec, start, period, table, track)
    raise TaskError(f"unknown task {spec!r}; known: figure8, circle, setpoint, csv:PATH")
