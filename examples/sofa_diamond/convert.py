"""Write the paper's recorded SOFA closed loops as episodes of softrom's ``[log]`` format.

Run as ``python examples/sofa_diamond/convert.py OUT_DIR [--data SOFA_DIR]`` or call
:func:`convert`. ``SOFA_DIR`` (default ``../shared/data/sofa`` from the repository root)
holds the paper's ``scp_sim.npz``, ``koopman_sim.npz`` and ``rompc_sim.npz``: closed loops
of the Diamond robot in SOFA, 0.01 s a step, each starting at the undeformed mesh with zero
velocity and zero input; the controller starts at t = 2 s. Each run gives two episodes::

    decays/<run>.csv    t, uA..uD, x, y, z    the first 2 s: zero input, the robot settles
    runs/<run>.csv      t, uA..uD, x, y, z    the rest: the controller's cable tensions

``t`` is the recorded time (s), ``uA..uD`` the tension applied during each step (mN), ``x, y,
z`` the end effector's position (mm, node 1354). The config ``softrom.toml`` is copied beside
them (its globs resolve against ``OUT_DIR``). Numbers are written as the shortest text that
reads back as the same float, so the same recordings give byte-identical output. Only numpy.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

#: The recorded closed loops, by episode name.
RUNS = {"koopman": "koopman_sim.npz", "rompc": "rompc_sim.npz", "scp": "scp_sim.npz"}
#: The controllers start here (s): before it every input is zero.
RELEASE_S = 2.0
INPUTS = ("uA", "uB", "uC", "uD")
POSITIONS = ("x", "y", "z")
HERE = Path(__file__).resolve().parent
CONFIG = HERE / "softrom.toml"
DEFAULT_DATA = HERE.parents[1] / ".." / "shared" / "data" / "sofa"


class RecordingError(ValueError):
    """A recording that is missing or not what the paper's code wrote: the file and why."""


def _load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (T,), u (T, 4) mN, p (T, 3) mm) of one recorded run, checked."""
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        with np.load(path) as data:
            missing = [k for k in ("t", "u", "z") if k not in data.files]
            if missing:
                raise RecordingError(f"{path}: missing field(s) {', '.join(missing)} (has "
                                     f"{', '.join(data.files)})")
            t, u, z = (np.asarray(data[k], dtype=float) for k in ("t", "u", "z"))
    except (OSError, ValueError) as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{path}: not a readable .npz file ({exc})") from None
    T = t.shape[0]
    if t.ndim != 1 or u.shape != (T, len(INPUTS)) or z.shape != (T, 6):
        raise RecordingError(f"{path}: expected t (T,), u (T, 4), z (T, 6); got t {t.shape}, "
                             f"u {u.shape}, z {z.shape}")
    for name, a in (("t", t), ("u", u), ("z", z)):
        bad = np.argwhere(~np.isfinite(a.reshape(T, -1)))
        if bad.size:
            raise RecordingError(f"{path}: {name}[{bad[0, 0]}] is not finite")
    if not np.all(np.diff(t) > 0):
        raise RecordingError(f"{path}: t does not increase at index "
                             f"{int(np.argmax(np.diff(t) <= 0)) + 1}")
    return t, u, z[:, 3:]


def _split(path: Path, t: np.ndarray, u: np.ndarray) -> int:
    """Samples before the release; every one of their inputs must be zero."""
    k = int(np.searchsorted(t, RELEASE_S - 1e-9))
    if not 2 <= k <= t.shape[0] - 2:
        raise RecordingError(f"{path}: t spans {t[0]:g}..{t[-1]:g} s; the first {RELEASE_S:g} s "
                             f"and the rest must each hold 2 samples or more")
    nonzero = np.argwhere(u[:k] != 0.0)
    if nonzero.size:
        i, j = nonzero[0]
        raise RecordingError(f"{path}: u[{i}, {j}] = {u[i, j]:g} mN at t = {t[i]:g} s; the "
                             f"first {RELEASE_S:g} s must have zero input")
    return k


def _write_csv(path: Path, t: np.ndarray, u: np.ndarray, p: np.ndarray) -> None:
    lines = [",".join(("t", *INPUTS, *POSITIONS))]
    for row in np.hstack([t[:, None], u, p]):
        lines.append(",".join(repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n")


def convert(out_dir: str | Path, data_dir: str | Path = DEFAULT_DATA) -> dict[str, int]:
    """Write the episodes and the config into ``out_dir`` (created; files replaced).

    Parameters
    ----------
    out_dir : path
        Where ``decays/``, ``runs/`` and ``softrom.toml`` are written.
    data_dir : path
        The folder of the three ``*_sim.npz`` recordings.

    Returns
    -------
    dict of str to int
        Rows written per episode file (``"decays/scp.csv"``: 200, …).

    Raises
    ------
    RecordingError
        Naming the file: missing, malformed, or an input before the release.
    """
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    loaded = {name: _load(data_dir / file) for name, file in RUNS.items()}
    rows = {}
    for sub in ("decays", "runs"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    for name, (t, u, p) in loaded.items():
        k = _split(data_dir / RUNS[name], t, u)
        # The input of the last decay row acts until the release: zero, like the rest.
        _write_csv(out_dir / "decays" / f"{name}.csv", t[:k], u[:k], p[:k])
        _write_csv(out_dir / "runs" / f"{name}.csv", t[k:], u[k:], p[k:])
        rows[f"decays/{name}.csv"], rows[f"runs/{name}.csv"] = k, t.shape[0] - k
    shutil.copyfile(CONFIG, out_dir / "softrom.toml")
    return rows


def main(argv: list[str] | None = None) -> int:
    """Command line: exit 0 on success, 2 on a missing or malformed recording."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", help="folder to write the episodes and softrom.toml into")
    parser.add_argument("--data", default=str(DEFAULT_DATA),
                        help="folder of scp_sim.npz, koopman_sim.npz, rompc_sim.npz")
    args = parser.parse_args(argv)
    try:
        rows = convert(args.out_dir, args.data)
    except RecordingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name, n in rows.items():
        print(f"{name}: {n} rows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
