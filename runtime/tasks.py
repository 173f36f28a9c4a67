"""Reference trajectories of the end effector's (x, y): figure-8, circle, set-point, CSV."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from softrom.core.schema import Float, PathField, Str

__all__ = ["TASK_NAMES", "TASK_TABLE", "Reference", "TaskError", "make_task"]

#: The task shapes; ``csv`` reads the reference from a file.
TASK_NAMES = ("figure8", "circle", "setpoint", "csv")

#: The ``[task]`` config table: the reference the controllers track.
TASK_TABLE = {
    "name": Str("figure8", choices=TASK_NAMES,
                help="reference of the end effector: figure8 (x = -amplitude_x sin(th) + "
                     "center_x, y = amplitude_y sin(2 th) + center_y), circle, setpoint (hold "
                     "the centre) or csv (the file task.csv)"),
    "center_x": Float(-5.5, unit="mm", help="centre of the shape, x"),
    "center_y": Float(1.5, unit="mm", help="centre of the shape, y"),
    "amplitude_x": Float(20.0, ge=0, unit="mm", help="half-width of the shape in x"),
    "amplitude_y": Float(10.0, ge=0, unit="mm", help="half-height of the shape in y"),
    "period": Float(10.0, gt=0, unit="s", help="time for one lap (figure8, circle); length of "
                                               "the setpoint reference"),
    "csv": PathField(optional=True, help="CSV file with a header and columns t (s from the "
                                         "controller's start), x, y (mm); for name = 'csv'"),
}


class TaskError(ValueError):
    """A task that cannot be run (unknown name, unreadable or malformed file)."""


@dataclass(frozen=True)
class Reference:
    """A sampled reference ``(x_d(t), y_d(t))`` in mm, linearly interpolated.

    Before its first sample it holds the first value; after its last sample, the last.

    Attributes
    ----------
    name : str
    t : ndarray, shape (K,)
        Absolute times (s), increasing.
    xy : ndarray, shape (K, 2)
        Desired positions (mm).
    """

    name: str
    t: np.ndarray
    xy: np.ndarray

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        """Desired (x, y) at times ``t`` (shape (..., 2))."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, self.xy[:, 0]),
                         np.interp(t, self.t, self.xy[:, 1])], axis=-1)

    @property
    def end(self) -> float:
        """Time of the last sample (s)."""
        return float(self.t[-1])


def _shape(name: str, start: float, period: float, centre: tuple[float, float],
           amplitude: tuple[float, float], samples: int = 2001) -> Reference:
    t = start + np.linspace(0.0, period, samples)
    th = 2.0 * np.pi * (t - start) / period
    cx, cy = centre
    ax, ay = amplitude
    if name == "figure8":
        # The paper's: x = -20 sin(th) - 5.5, y = 10 sin(2 th) + 1.5.
        xy = np.c_[-ax * np.sin(th) + cx, ay * np.sin(2 * th) + cy]
    elif name == "circle":
        # Starts at the centre's height on the left and goes round once, smoothly (no jump
        # from the figure-8's start point).
        xy = np.c_[-ax * np.sin(th) + cx, ay * (1 - np.cos(th)) + cy]
    else:  # setpoint
        xy = np.tile([cx, cy], (t.size, 1))
    return Reference(name, t, xy)


def _read_csv(path: Path, start: float) -> Reference:
    if not path.is_file():
        raise TaskError(f"task file {path}: no such file")
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise TaskError(f"task file {path}: empty")
    header = [c.strip().lower() for c in rows[0]]
    if header != ["t", "x", "y"]:
        raise TaskError(f"task file {path}, line 1: expected the header 't,x,y', got "
                        f"{','.join(rows[0])!r}")
    data = []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != 3:
            raise TaskError(f"task file {path}, line {line}: expected 3 columns (t, x, y), "
                            f"got {len(row)}")
        try:
            data.append([float(c) for c in row])
        except ValueError:
            raise TaskError(f"task file {path}, line {line}: not a number in {row!r}") from None
    arr = np.asarray(data)
    if arr.shape[0] < 2:
        raise TaskError(f"task file {path}: needs at least 2 samples, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise TaskError(f"task file {path}: non-finite value")
    bad = np.flatnonzero(np.diff(arr[:, 0]) <= 0)
    if bad.size:
        raise TaskError(f"task file {path}, line {bad[0] + 3}: t must increase "
                        f"({arr[bad[0], 0]:g} then {arr[bad[0] + 1, 0]:g})")
    # Times in the file count from the controller's start.
    return Reference(f"csv:{path.name}", arr[:, 0] + start, arr[:, 1:])


def make_task(spec: str, table: Mapping[str, Any] | None = None, *, start: float = 2.0,
              sample_dt: float | None = 0.01) -> Reference:
    """The reference of a task.

    Parameters
    ----------
    spec : str
        ``figure8``, ``circle``, ``setpoint`` or ``csv:PATH`` (columns t, x, y with a header
        line; t in s from the controller's start, x and y in mm).
    table : mapping, optional
        The config's ``[task]`` table: ``center_x``, ``center_y``, ``amplitude_x``,
        ``amplitude_y``, ``period`` (defaults: the paper's figure-8).
    start : float
        Time the controller starts (s): the reference's time origin.
    sample_dt : float or None
        The paper samples its shapes as ``theta = linspace(0, 2 pi, period / dt)`` over
        the feedback samples, so theta reaches 2 pi one sample before ``start + period``
        (an effective period of ``period - dt``); this reproduces its Table I MSEs
        (0.0661 / 5.80 / 0.17 mm² from the recorded runs). ``None``: exact period.
    """
    table = {k: f.default for k, f in TASK_TABLE.items() if not f.optional} | dict(table or {})
    centre = (float(table["center_x"]), float(table["center_y"]))
    amplitude = (float(table["amplitude_x"]), float(table["amplitude_y"]))
    period = float(table["period"])
    if spec.startswith("csv:"):
        return _read_csv(Path(spec[4:]), start)
    if spec == "csv":
        path = table.get("csv")
        if not path:
            raise TaskError("task.csv: the csv task needs a file (task.csv or --task csv:PATH)")
        return _read_csv(Path(path), start)
    if spec in ("figure8", "circle", "setpoint"):
        if sample_dt is not None:
            period = period - sample_dt
        return _shape(spec, start, period, centre, amplitude)
    raise TaskError(f"unknown task {spec!r}; known: figure8, circle, setpoint, csv:PATH")
