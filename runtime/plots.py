"""Pictures of closed-loop runs (matplotlib, Agg backend: no display needed).

Each controller's colour and label are its registry entry's
(:data:`softrom.runtime.controllers.CONTROLLERS`); the constraint box is drawn dashed in
:data:`~softrom.runtime.controllers.BOX_COLOUR`, which no controller has.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from softrom.runtime.closed_loop import Run
from softrom.runtime.controllers import BOX_COLOUR, CONTROLLERS

__all__ = ["plot_comparison", "plot_run", "style"]

_BOX = {"color": BOX_COLOUR, "ls": "--", "lw": 1.2}


def style(kind: str) -> tuple[str, str]:
    """The colour and the label of controller ``kind`` (a kind not registered: the default
    colour and its own name)."""
    spec = CONTROLLERS.get(kind)
    return (spec.colour, spec.label) if spec is not None else ("tab:blue", kind)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _coords(run: Run) -> tuple[str, ...]:
    return tuple(run.settings.track)


def _measured(run: Run) -> np.ndarray:
    """The true tracked coordinates of the run, shape (K, k) (mm)."""
    return run.z[:, 3 + run.settings.axes]


def _box(ax, run: Run) -> None:
    """The constraint box of the tracked coordinates in a 2-D path plot (finite bounds)."""
    lo, hi = run.settings.box
    if not np.all(np.isfinite(np.r_[lo, hi])):
        return
    (x0, y0), (x1, y1) = lo, hi
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], label="constraint box", **_BOX)


def _path_axes(plt, run: Run, size: tuple[float, float]):
    """A figure and axes for the path of 2 (plane) or 3 (3-D) tracked coordinates."""
    coords = _coords(run)
    if len(coords) == 3:
        fig = plt.figure(figsize=size)
        ax = fig.add_subplot(projection="3d")
        ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)")
        return fig, ax
    fig, ax = plt.subplots(figsize=size)
    ax.set(xlabel=f"{coords[0]} (mm)", ylabel=f"{coords[1]} (mm)", aspect="equal")
    return fig, ax


def _path(ax, values: np.ndarray, *args, **kwargs) -> None:
    ax.plot(*(values[:, i] for i in range(values.shape[1])), *args, **kwargs)


def _window(run: Run) -> np.ndarray:
    return run.t >= run.settings.settle_time - 1e-9


def plot_run(run: Run, folder: Path) -> list[Path]:
    """Write the path, the tracked coordinates over time, the tensions and the controller time.

    The files are named after the tracked coordinates (``control.track``): ``xy.png`` (the
    path; ``xyz.png`` a 3-D path; none for one coordinate), ``xy_time.png`` (each tracked
    coordinate against time), ``tensions.png``, ``controller_time.png``.

    Parameters
    ----------
    run : Run
    folder : Path
        Created if missing.

    Returns
    -------
    list of Path
    """
    plt = _plt()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    w = _window(run)
    colour, label = style(run.controller)
    paths = []

    coords = _coords(run)
    stem = "".join(coords)
    measured = _measured(run)
    if len(coords) >= 2:
        fig, ax = _path_axes(plt, run, (6, 5))
        _path(ax, run.target[w], "k--", lw=1, label="target")
        _path(ax, measured[w], color=colour, lw=1.5, label=label)
        if len(coords) == 2:
            _box(ax, run)
        ax.set_title("end-effector path")
        ax.legend(loc="best", fontsize=8)
        paths.append(folder / f"{stem}.png")
        fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
        plt.close(fig)

    s = run.settings
    lo, hi = s.box
    fig, axes = plt.subplots(len(coords), 1, figsize=(8, 2.5 * len(coords)), sharex=True,
                             squeeze=False)
    axes = axes[:, 0]
    for i, (ax, name) in enumerate(zip(axes, coords, strict=True)):
        ax.plot(run.t, run.target[:, i], "k--", lw=1, label="target")
        ax.plot(run.t, measured[:, i], color=colour, lw=1.2, label=label)
        for j, b in enumerate(b for b in (lo[i], hi[i]) if np.isfinite(b)):
            ax.axhline(b, label="constraint box" if i == 0 and j == 0 else None, **_BOX)
        ax.set_ylabel(f"{name} (mm)")
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    paths.append(folder / f"{stem}_time.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(run.u.shape[1], 1, figsize=(8, 1.6 * run.u.shape[1]), sharex=True)
    for j, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(run.t, run.u[:, j], color=colour, lw=0.8)
        ax.set_ylabel(f"cable {'ABCDEFGH'[j] if j < 8 else j} (mN)")
        ax.set_ylim(float(np.min(s.u_min)) - 200, float(np.max(s.u_upper)) + 200)
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    paths.append(folder / "tensions.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    ms = np.array([c.wall_seconds for c in run.calls]) * 1e3
    # The budget of a call is the time to the next one: the controller's own OCP period.
    starts = np.array([c.t for c in run.calls])
    budget = float(np.median(np.diff(starts))) * 1e3 if starts.size > 1 else s.dt * 1e3
    ax.hist(ms, bins=30, color=colour)
    ax.axvline(budget, color=BOX_COLOUR, lw=1.5, label=f"real-time budget {budget:.3g} ms")
    ax.set(xlabel="controller time per call (ms)", ylabel="calls", xscale="linear",
           title=f"{label}: {len(ms)} calls, mean {ms.mean():.2f} ms" if ms.size else label)
    ax.legend(fontsize=8)
    paths.append(folder / "controller_time.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths


def plot_comparison(runs: Mapping[str, Run], path: Path, task: str = "figure8") -> Path:
    """Paths of several controllers with the target and constraint box (the paper's Fig. 3).

    Two tracked coordinates: their plane; three: a 3-D path; one: the coordinate against
    time.

    Parameters
    ----------
    runs : mapping of controller name to Run
        Runs of the same task and tracked coordinates.
    path : Path
    task : str
        Names the task in the title.
    """
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    first = next(iter(runs.values()))
    coords = _coords(first)
    w = _window(first)
    if len(coords) == 1:
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(first.t[w], first.target[w, 0], "k--", lw=1, label="target")
        for name, run in runs.items():
            w = _window(run)
            colour, label = style(name)
            ax.plot(run.t[w], _measured(run)[w, 0], color=colour, lw=1.4, label=label)
        lo, hi = first.settings.box
        for j, b in enumerate(b for b in (lo[0], hi[0]) if np.isfinite(b)):
            ax.axhline(b, label="constraint box" if j == 0 else None, **_BOX)
        ax.set(xlabel="t (s)", ylabel=f"{coords[0]} (mm)")
    else:
        fig, ax = _path_axes(plt, first, (7, 6))
        _path(ax, first.target[w], "k--", lw=1, label="target")
        for name, run in runs.items():
            w = _window(run)
            colour, label = style(name)
            _path(ax, _measured(run)[w], color=colour, lw=1.4, label=label)
        if len(coords) == 2:
            _box(ax, first)
    ax.set_title(f"end-effector {', '.join(coords)}, {task} tracking")
    ax.legend(loc="best", fontsize=8)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path
