"""Every run of a robot controller as a recording in the ``[log]`` format.

A recording is a folder holding one CSV file per *episode* (a ``reset`` starts the next
one), a ``softrom.toml`` with the ``[log]`` table that reads them (``softrom run`` fits or
refines a model from it when it is put in a config with the recordings' folder as
``log.runs``), and ``run.json``: what ran (controller, config, model, transport) and, once
the run ends, its statistics.

Each row is one answered measurement: its time, the input the robot was sent for it (held
until the next row, as ``[log]`` reads it) and the measured points. The columns are ``t``
(s), the inputs by their names (in their units), then ``x1, y1, z1, x2, ...`` (mm) for the
measured points in the config's order; the ``[log]`` table names the tip's three columns
(``log.tip``) and all of them (``log.observed``). Numbers are written in Python's shortest
round-trip form, so reading a recording back gives the very values that were sent.

Rows whose measurement is not a finite number are left out (the ``[log]`` reader refuses
them, and they carry nothing to fit): the episode then has a gap in its clock, which the
reader splits the episode at, never bridges.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from softrom.core.schema import toml_value

__all__ = ["LOG_SNIPPET", "Recorder", "point_columns"]

#: Name of the ``[log]`` snippet written beside the episodes.
LOG_SNIPPET = "softrom.toml"


def point_columns(n_points: int) -> list[str]:
    """Column names of ``n_points`` measured points: ``x1, y1, z1, x2, ...``."""
    return [f"{axis}{i + 1}" for i in range(n_points) for axis in "xyz"]


class Recorder:
    """Writes the episodes of one run into a folder, a row per answered measurement.

    Parameters
    ----------
    folder : Path
        Created if needed; it must not hold a recording already.
    inputs : sequence of str, length m
        The inputs' names (column names), in the order of ``u``.
    n_points : int
        Measured points k (rows of ``y``).
    tip : int
        Which measured point (0-based) is the tip the controllers track.
    rate_hz : float
        Nominal feedback rate (``log.rate_hz``), Hz.
    info : dict, optional
        What ran, for ``run.json`` (JSON-serialisable).

    Raises
    ------
    FileExistsError
        ``folder`` holds a recording already.
    ValueError
        A column name clash (an input named like a position column or ``t``), or ``tip``
        out of range.
    """

    def __init__(self, folder: Path, inputs: Sequence[str], n_points: int, tip: int,
                 rate_hz: float, info: dict[str, Any] | None = None) -> None:
        self.folder = Path(folder)
        self.inputs = [str(name) for name in inputs]
        self.points = point_columns(n_points)
        if not 0 <= tip < n_points:
            raise ValueError(f"recording: tip point {tip} out of range 0..{n_points - 1}")
        columns = ["t", *self.inputs, *self.points]
        clash = sorted({c for c in columns if columns.count(c) > 1})
        if clash:
            raise ValueError(f"recording: column name(s) {', '.join(clash)} used twice (an "
                             f"input may not be called t, x1, y1, ...)")
        self.columns = columns
        self.tip = tip
        self.rate_hz = float(rate_hz)
        if (self.folder / LOG_SNIPPET).exists():
            raise FileExistsError(f"{self.folder} holds a recording already")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.info = {"started": _utc(), **(info or {})}
        self.episodes: list[Path] = []
        self.rows = 0
        self._file: IO[str] | None = None
        self._write_snippet()
        self._write_info()

    @property
    def episode(self) -> Path | None:
        """The file of the episode being written, if one is open."""
        return self.episodes[-1] if self._file is not None else None

    def new_episode(self) -> Path:
        """Close the current episode (if any) and open the next, ``episode-NNN.csv``."""
        self._close_file()
        path = self.folder / f"episode-{len(self.episodes):03d}.csv"
        self._file = path.open("w", newline="")
        self._file.write(",".join(self.columns) + "\n")
        self.episodes.append(path)
        return path

    def row(self, t: float, u: np.ndarray, y: np.ndarray) -> bool:
        """Append one answered measurement; returns whether it was written.

        Parameters
        ----------
        t : float
            The measurement's time, s.
        u : ndarray, shape (m,)
            The input sent for it, in the inputs' units.
        y : ndarray, shape (k, 3) or (3k,)
            The measured points, mm. Not written when any value is not finite.
        """
        values = np.asarray(y, dtype=float).ravel()
        u = np.asarray(u, dtype=float).ravel()
        if (values.size != len(self.points) or u.size != len(self.inputs)
                or not (math.isfinite(t) and np.isfinite(values).all()
                        and np.isfinite(u).all())):
            return False
        if self._file is None:
            self.new_episode()
        assert self._file is not None
        self._file.write(",".join(map(repr, [float(t), *u.tolist(), *values.tolist()]))
                         + "\n")
        self.rows += 1
        return True

    def flush(self) -> None:
        """Hand the rows written so far to the operating system (a crash keeps them)."""
        if self._file is not None:
            self._file.flush()

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Close the episode and write ``run.json`` with ``summary`` and the episode list."""
        self._close_file()
        self.info.update(stopped=_utc(), rows=self.rows,
                         episodes=[p.name for p in self.episodes], **(summary or {}))
        self._write_info()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._file is not None:
            self.close()

    def _close_file(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def _write_snippet(self) -> None:
        tip = self.points[3 * self.tip: 3 * self.tip + 3]
        table = {"runs": ["episode-*.csv"], "decays": [], "rate_hz": self.rate_hz,
                 "length_unit": "mm", "inputs": self.inputs, "tip": tip,
                 "observed": self.points, "time": "t"}
        lines = ["# The episodes of this folder as a [log] table: put it in a config (with",
                 "# log.runs pointing here) and `softrom run` fits a model on them.",
                 "[log]"]
        lines += [f"{key} = {toml_value(value)}" for key, value in table.items()]
        _atomic_write(self.folder / LOG_SNIPPET, "\n".join(lines) + "\n")

    def _write_info(self) -> None:
        _atomic_write(self.folder / "run.json", json.dumps(self.info, indent=2) + "\n")


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
