"""A measured robot log: what a real robot with a motion-capture marker records.

The log is a CSV file with a header row: a column ``t`` (s), the measured tip coordinates
``x``, ``y``, ``z`` (mm) and one column per input, named as the user likes, in the units the
model should use (mN, kPa, ...). Row k's inputs are the ones held from ``t_k`` to
``t_{k+1}`` (the last row's inputs are not used). The samples must be evenly spaced and
without gaps, so the log is one trajectory at one rate.

The SSM is fitted on free decays: the stretches of the log where every input is exactly 0
right after an input that was not (a release), e.g. "hold a random constant input, then let
go", repeated. The rest of the log (and the decays) is the controlled data of the input
term. The tip's rest position (the equilibrium) is the mean over the rows before the first
input, so a log should start with a moment at rest.
"""

from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["LogError", "RobotLog", "read_log"]

#: The columns every log has; the others are inputs.
POSITION_COLUMNS = ("x", "y", "z")

#: Relative deviation of a sample interval from the log's step beyond which the
#: sampling counts as uneven (motion-capture clocks written with a few decimals pass).
_EVEN = 1e-3


class LogError(ValueError):
    """A log that cannot be used: the file, where in it (line, column) and the problem."""

    def __init__(self, path: Path, problem: str) -> None:
        self.path, self.problem = Path(path), problem
        super().__init__(f"{self.path.name}: {problem}")


@dataclass(frozen=True)
class RobotLog:
    """One evenly sampled recording of a robot's inputs and tip position.

    Attributes
    ----------
    path : Path
    digest : str
        SHA-256 of the file's bytes (identifies the robot the model is fitted for).
    dt : float
        Sample interval, s.
    t : ndarray, shape (T,)
        s.
    u : ndarray, shape (T, m)
        Input of each row, held until the next row, in the log's units.
    p : ndarray, shape (T, 3)
        Tip position, mm.
    input_names : tuple of str
        The input columns, in the file's order.
    """

    path: Path
    digest: str
    dt: float
    t: np.ndarray
    u: np.ndarray
    p: np.ndarray
    input_names: tuple[str, ...]

    def decays(self) -> list[tuple[int, int]]:
        """``(start, stop)`` row ranges of the free decays: all inputs 0 after a release.

        ``start`` is the first row with every input 0 after a row where one was not; the
        positions up to and including the next row with an input are free motion (that
        row's position was reached under zero input), so ``stop`` is one past it, or the
        end of the log.
        """
        free = np.all(self.u[:-1] == 0.0, axis=1)     # the last row's inputs act on nothing
        starts = np.flatnonzero(free[1:] & ~free[:-1]) + 1
        out = []
        for start in starts:
            busy = np.flatnonzero(~free[start:])
            stop = start + int(busy[0]) + 1 if busy.size else self.t.size
            out.append((int(start), int(stop)))
        return out

    def equilibrium(self) -> np.ndarray:
        """Tip rest position (3,), mm.

        The mean over the log's leading rows with every input 0 (the robot at rest before
        anything is applied), or, when the log starts with an input, over the last tenth of
        every decay (which is only right if the decays have settled).

        Raises
        ------
        LogError
            The log has no decay.
        """
        ranges = self.decays()
        if not ranges:
            raise LogError(self.path, "no free decay: no stretch where every input is 0 right "
                                      "after a non-zero input; record releases (hold an "
                                      "input, then set every input to 0 until the robot "
                                      "settles)")
        busy = np.flatnonzero(np.any(self.u != 0.0, axis=1))
        if busy.size and busy[0] > 0:
            return self.p[:busy[0] + 1].mean(axis=0)
        tails = [self.p[stop - max(1, (stop - start) // 10):stop] for start, stop in ranges]
        return np.mean([tail.mean(axis=0) for tail in tails], axis=0)


def _number(text: str, path: Path, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise LogError(path, f"line {line}, column {column!r}: not a number: {text!r}") from None
    if not math.isfinite(value):
        raise LogError(path, f"line {line}, column {column!r}: {text.strip()} (every value must "
                             f"be a finite number; fill or cut the missing samples)")
    return value


def read_log(path: str | Path) -> RobotLog:
    """Read and check a robot log (see the module docstring for the format).

    Parameters
    ----------
    path : str or Path
        The CSV file.

    Returns
    -------
    RobotLog

    Raises
    ------
    LogError
        Unreadable file, missing or duplicate columns, a value that is not a finite number,
        fewer than 3 rows, times that do not increase, are unevenly spaced or have a gap.
    """
    path = Path(path)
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
        raise LogError(path, "empty file: expected a header row with t, x, y, z and the inputs")
    for i, name in enumerate(header):
        if not name:
            raise LogError(path, f"line 1: column {i + 1} has no name")
        if header.index(name) != i:
            raise LogError(path, f"line 1: column {name!r} appears twice")
    missing = [c for c in ("t", *POSITION_COLUMNS) if c not in header]
    if missing:
        raise LogError(path, f"line 1: missing column(s) {', '.join(map(repr, missing))}; a log "
                             f"has t (s), x, y, z (mm) and one column per input "
                             f"(header: {', '.join(header)})")
    inputs = tuple(h for h in header if h not in ("t", *POSITION_COLUMNS))
    if not inputs:
        raise LogError(path, "line 1: no input column (every column but t, x, y, z is an "
                             "input)")
    rows = []
    for line, row in enumerate(reader, start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise LogError(path, f"line {line}: {len(row)} values for {len(header)} columns")
        rows.append([_number(cell, path, line, header[j]) for j, cell in enumerate(row)])
    if len(rows) < 3:
        raise LogError(path, f"{len(rows)} data rows: a log needs at least 3")
    table = np.asarray(rows)
    col = {name: j for j, name in enumerate(header)}
    t = table[:, col["t"]]
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        k = int(bad[0])
        raise LogError(path, f"line {k + 3}: t = {t[k + 1]:g} s does not increase (line "
                             f"{k + 2} has t = {t[k]:g} s)")
    # A clock written with a few decimals gives steps that differ in the last bits.
    dt = float(f"{np.median(steps):.9g}")
    off = np.flatnonzero(np.abs(steps - dt) > _EVEN * dt)
    if off.size:
        k = int(off[0])
        kind = "a gap" if steps[k] > 1.5 * dt else "uneven sampling"
        raise LogError(path, f"line {k + 3}: {kind}: t jumps by {steps[k]:g} s from "
                             f"{t[k]:g} s, the log's step is {dt:g} s ({off.size} such "
                             f"interval(s)); resample the log at one rate, or cut it at the gap")
    return RobotLog(path=path, digest=hashlib.sha256(data).hexdigest(), dt=dt, t=t,
                    u=table[:, [col[n] for n in inputs]],
                    p=table[:, [col[c] for c in POSITION_COLUMNS]], input_names=inputs)
