"""Convert the ASL Trunk's raw recordings into episodes of softrom's ``[log]`` format.

Run as ``python examples/asl_trunk/convert.py RAW_DIR OUT_DIR`` or call :func:`convert`.
``RAW_DIR`` holds the lab's files exactly as its logger wrote them (see ``README.md`` beside
this file); ``OUT_DIR`` receives one CSV per episode, the config ``softrom.toml`` (its
globs resolve against ``OUT_DIR``), the data's ``LICENSE`` and ``conversion.json`` (the
summary :func:`convert` returns)::

    decays/circle_00.csv .. circle_39.csv   u1..u6, x1,y1,z1, x2,y2,z2, x3,y3,z3
    decays/manual_00.csv .. manual_12.csv   x1..z3 (pushed by hand: no input)
    decays/manual2_00.csv .. manual2_07.csv x1..z3
    runs/beta_1.csv .. beta_4.csv           u1..u6, x1..z3

Positions stay in the raw metres and inputs in the lab's normalised motor commands; there
is no time column (one row per motion-capture message at 100 Hz). The same raw files give
byte-identical output: every number is written as the shortest text that reads back as the
same float (``repr``). The output is written to a temporary folder beside ``OUT_DIR`` and
renamed into place, so ``OUT_DIR`` never holds part of a conversion.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

#: The three markers' coordinates (m), base to tip, in the motion-capture frame (y up).
POSITIONS = ("x1", "y1", "z1", "x2", "y2", "z2", "x3", "y3", "z3")
#: The six motor commands (the lab's normalised units, about ±0.45).
INPUTS = ("u1", "u2", "u3", "u4", "u5", "u6")

CIRCLE = "observations_circle_decay_200g.csv"
CIRCLE_INPUTS = "control_inputs_circle_decay.csv"
#: Hand-pushed decays: (episode name prefix, raw file).
MANUAL = (("manual", "observations_manual_decay_200g.csv"),
          ("manual2", "observations_manual_decay_200g_2.csv"))
RUN = "observations_beta_controlled_200g.csv"
RUN_INPUTS = "control_inputs_beta_controlled.csv"
RAW_FILES = (CIRCLE, CIRCLE_INPUTS, *(name for _, name in MANUAL), RUN, RUN_INPUTS)

#: The controlled run is cut into this many episodes so that one can be held out whole while
#: the others fit the input term (``[log] holdout`` chooses by episode, never inside one).
RUN_PARTS = 4

HERE = Path(__file__).resolve().parent
CONFIG = HERE / "softrom.toml"
#: Written last into every conversion: marks ``OUT_DIR`` as one this script may replace.
SUMMARY = "conversion.json"


class RawDataError(ValueError):
    """A raw file that cannot be converted; the message names the file and the line."""


@dataclass(frozen=True)
class Table:
    """The rows of one raw CSV file.

    Attributes
    ----------
    name : str
        The file's name, for messages.
    ids : tuple of int
        The ``ID`` column, shape (n,).
    lines : tuple of int
        The file's line number of each row (the header is line 1), shape (n,).
    rows : tuple of tuple of float
        The value columns in the order they were asked for, shape (n, c).
    """

    name: str
    ids: tuple[int, ...]
    lines: tuple[int, ...]
    rows: tuple[tuple[float, ...], ...]


def read_table(path: Path, columns: Sequence[str]) -> Table:
    """Read a raw file with the columns ``ID`` and ``columns`` (in any order, nothing else).

    Parameters
    ----------
    path : Path
        The CSV file, header row first.
    columns : sequence of str
        The value columns, in the order the returned rows hold them.

    Returns
    -------
    Table
        Its rows; blank lines are skipped.

    Raises
    ------
    RawDataError
        The file cannot be read, a column is missing, unknown or repeated, a row has the wrong
        number of cells, a value is not a finite number or an ``ID`` is not a whole number.
    """
    name = path.name
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RawDataError(f"{name}: missing from {path.parent}") from None
    except OSError as exc:
        raise RawDataError(f"{name}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise RawDataError(f"{name}: not a UTF-8 text file ({exc.reason} at byte "
                           f"{exc.start})") from None
    reader = csv.reader(text.splitlines())
    header = [h.strip() for h in next(reader, [])]
    if not any(header):
        raise RawDataError(f"{name}: empty file: expected the header ID,{','.join(columns)}")
    expected = ("ID", *columns)
    repeated = sorted({h for h in header if header.count(h) > 1})
    missing = [c for c in expected if c not in header]
    unknown = [h for h in header if h not in expected]
    for problem, names in (("repeated", repeated), ("missing", missing),
                           ("unknown", unknown)):
        if names:
            raise RawDataError(f"{name}, line 1: {problem} column(s) {', '.join(names)} "
                               f"(expected {','.join(expected)})")
    index = [header.index(c) for c in expected]
    ids, lines, rows = [], [], []
    for line, cells in enumerate(reader, start=2):
        if not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            raise RawDataError(f"{name}, line {line}: {len(cells)} values for "
                               f"{len(header)} columns")
        values = [_number(cells[j], name, line, header[j]) for j in index]
        if not values[0].is_integer():
            raise RawDataError(f"{name}, line {line}, column ID: {cells[index[0]].strip()!r} "
                               f"is not a whole number")
        ids.append(int(values[0]))
        lines.append(line)
        rows.append(tuple(values[1:]))
    if not rows:
        raise RawDataError(f"{name}: no data rows after the header")
    return Table(name, tuple(ids), tuple(lines), tuple(rows))


def _number(cell: str, name: str, line: int, column: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise RawDataError(f"{name}, line {line}, column {column}: {cell.strip()!r} is not a "
                           f"number") from None
    if not math.isfinite(value):
        raise RawDataError(f"{name}, line {line}, column {column}: {cell.strip()!r} is not a "
                           f"finite number")
    return value


def group_by_id(table: Table) -> dict[int, range]:
    """The rows of each ``ID``, which must be consecutive rows of the file.

    Returns
    -------
    dict of int to range
        ``ID`` → its row indices, in the file's order.

    Raises
    ------
    RawDataError
        An ``ID`` that comes back after another one (naming the line).
    """
    groups: dict[int, range] = {}
    start = 0
    for k in range(1, len(table.ids) + 1):
        if k < len(table.ids) and table.ids[k] == table.ids[start]:
            continue
        ident = table.ids[start]
        if ident in groups:
            first = table.lines[groups[ident].start]
            raise RawDataError(f"{table.name}, line {table.lines[start]}: ID {ident} again, "
                               f"after other IDs (first on line {first}); the rows of one ID "
                               f"must be consecutive")
        groups[ident] = range(start, k)
        start = k
    return groups


def _inputs_by_id(table: Table) -> dict[int, tuple[float, ...]]:
    seen: dict[int, int] = {}
    for ident, line in zip(table.ids, table.lines, strict=True):
        if ident in seen:
            raise RawDataError(f"{table.name}, line {line}: ID {ident} appears again (first "
                               f"on line {seen[ident]})")
        seen[ident] = line
    return dict(zip(table.ids, table.rows, strict=True))


def _csv(columns: Sequence[str], rows: Sequence[Sequence[float]]) -> str:
    lines = [",".join(columns)]
    lines += [",".join(repr(float(v)) for v in row) for row in rows]
    return "\n".join(lines) + "\n"


def _circle_decays(raw: Path) -> dict[str, str]:
    """Each release as a decay: row 0 the input held before it, then every input 0."""
    obs = read_table(raw / CIRCLE, POSITIONS)
    held = read_table(raw / CIRCLE_INPUTS, INPUTS)
    inputs = _inputs_by_id(held)
    groups = group_by_id(obs)
    for ident, rows in groups.items():
        if ident not in inputs:
            raise RawDataError(f"{obs.name}, line {obs.lines[rows.start]}: decay ID {ident} "
                               f"has no released input in {held.name}")
    for ident, line in zip(held.ids, held.lines, strict=True):
        if ident not in groups:
            raise RawDataError(f"{held.name}, line {line}: ID {ident} has no observations in "
                               f"{obs.name}")
    width = max(2, len(str(max(groups))))
    zero = (0.0,) * len(INPUTS)
    files = {}
    for ident in sorted(groups):
        rows = [(inputs[ident] if k == 0 else zero) + obs.rows[i]
                for k, i in enumerate(groups[ident])]
        files[f"decays/circle_{ident:0{width}d}.csv"] = _csv(INPUTS + POSITIONS, rows)
    return files


def _manual_decays(raw: Path) -> dict[str, str]:
    """Each hand-pushed decay, positions only: nothing was commanded."""
    files = {}
    for prefix, name in MANUAL:
        obs = read_table(raw / name, POSITIONS)
        groups = group_by_id(obs)
        width = max(2, len(str(max(groups))))
        for ident in sorted(groups):
            files[f"decays/{prefix}_{ident:0{width}d}.csv"] = _csv(
                POSITIONS, [obs.rows[i] for i in groups[ident]])
    return files


def _runs(raw: Path) -> dict[str, str]:
    """The controlled run, inputs joined on ``ID``, cut into :data:`RUN_PARTS` episodes.

    The observations may hold one row more than the inputs: the position the last input led
    to. That row repeats the last input, which acts on nothing (a row's input acts until the
    next row), so every measured position is kept.
    """
    obs = read_table(raw / RUN, POSITIONS)
    applied = read_table(raw / RUN_INPUTS, INPUTS)
    n, m = len(obs.ids), len(applied.ids)
    for k in range(min(n, m)):
        if obs.ids[k] != applied.ids[k]:
            raise RawDataError(f"{applied.name}, line {applied.lines[k]}: ID {applied.ids[k]} "
                               f"where {obs.name} has ID {obs.ids[k]} (line {obs.lines[k]}); "
                               f"the two files must list the same IDs row for row")
    if m > n:
        raise RawDataError(f"{applied.name}, line {applied.lines[n]}: ID {applied.ids[n]} has "
                           f"no observations in {obs.name} (it ends at ID {obs.ids[-1]})")
    if n > m + 1:
        raise RawDataError(f"{obs.name}, line {obs.lines[m]}: IDs {obs.ids[m]} to "
                           f"{obs.ids[-1]} have no input in {applied.name} (only the last "
                           f"observation may lack one)")
    if n < RUN_PARTS:
        raise RawDataError(f"{obs.name}: {n} rows cannot be cut into {RUN_PARTS} runs")
    rows = [applied.rows[min(k, m - 1)] + obs.rows[k] for k in range(n)]
    part = n // RUN_PARTS
    bounds = [j * part for j in range(RUN_PARTS)] + [n]
    return {f"runs/beta_{j + 1}.csv": _csv(INPUTS + POSITIONS, rows[bounds[j]:bounds[j + 1]])
            for j in range(RUN_PARTS)}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def convert(raw_dir: str | os.PathLike, out_dir: str | os.PathLike) -> dict:
    """Convert the raw recordings in ``raw_dir`` into episodes in ``out_dir``.

    Parameters
    ----------
    raw_dir : path
        The folder with the lab's six CSV files (:data:`RAW_FILES`) and its ``LICENSE``.
    out_dir : path
        The folder to write; it must not exist, be empty, or hold an earlier conversion
        (which is replaced).

    Returns
    -------
    dict
        ``{"decays": {"circle": n, "manual": n, "manual2": n}, "runs": n, "rows": {file:
        rows}, "sources": {raw file: sha256}}``, also written as ``conversion.json``.

    Raises
    ------
    RawDataError
        A raw file is missing or malformed (naming the file and the line), or ``out_dir``
        holds something else.
    """
    raw, out = Path(raw_dir), Path(out_dir)
    if not raw.is_dir():
        raise RawDataError(f"{raw}: no such folder (expected the lab's raw files: "
                           f"{', '.join(RAW_FILES)})")
    missing = [name for name in (*RAW_FILES, "LICENSE") if not (raw / name).is_file()]
    if missing:
        raise RawDataError(f"{raw}: missing {', '.join(missing)}")
    if out.exists() and (not out.is_dir()
                         or (any(out.iterdir()) and not (out / SUMMARY).is_file())):
        raise RawDataError(f"{out}: exists and is not an earlier conversion (no {SUMMARY}); "
                           f"choose a new folder")
    files = {**_circle_decays(raw), **_manual_decays(raw), **_runs(raw)}
    decays = [f for f in files if f.startswith("decays/")]
    summary = {
        "decays": {prefix: sum(1 for f in decays if f.startswith(f"decays/{prefix}_"))
                   for prefix in ("circle", *(p for p, _ in MANUAL))},
        "runs": sum(1 for f in files if f.startswith("runs/")),
        "rows": {f: text.count("\n") - 1 for f, text in files.items()},
        "sources": {name: _sha256(raw / name) for name in (*RAW_FILES, "LICENSE")},
    }
    _publish(out, files, raw / "LICENSE", summary)
    return summary


def _publish(out: Path, files: dict[str, str], license_file: Path, summary: dict) -> None:
    """Write everything into a temporary folder beside ``out``, then rename it into place."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    old = None
    try:
        for rel, text in files.items():
            path = tmp / rel
            path.parent.mkdir(exist_ok=True)
            path.write_bytes(text.encode())
        shutil.copyfile(CONFIG, tmp / "softrom.toml")
        shutil.copyfile(license_file, tmp / "LICENSE")
        (tmp / SUMMARY).write_bytes((json.dumps(summary, indent=2) + "\n").encode())
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.rename(out, old / out.name)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            os.rename(old / out.name, out)
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: exit 0 when converted, 2 on bad raw input, 1 when writing fails."""
    parser = argparse.ArgumentParser(
        description="Convert the ASL Trunk's raw recordings into episodes of softrom's [log] "
                    "format, with the config to build its models from.")
    parser.add_argument("raw_dir", help="folder with the lab's raw CSV files and LICENSE")
    parser.add_argument("out_dir", help="folder to write (replaced if an earlier conversion)")
    args = parser.parse_args(argv)
    try:
        summary = convert(args.raw_dir, args.out_dir)
    except RawDataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: cannot write {args.out_dir}: {exc}", file=sys.stderr)
        return 1
    d = summary["decays"]
    rows = sum(n for f, n in summary["rows"].items() if f.startswith("runs/"))
    print(f"wrote {sum(d.values())} decays ({d['circle']} circle, {d['manual']} + "
          f"{d['manual2']} by hand) and {summary['runs']} runs ({rows} rows) to "
          f"{args.out_dir}")
    print(f"build: softrom run --config {Path(args.out_dir) / 'softrom.toml'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
