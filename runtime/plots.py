"""Pictures of closed-loop runs (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from softrom.runtime.closed_loop import Run

__all__ = ["plot_comparison", "plot_run"]

_COLOURS = {"tpwl": "tab:blue", "rompc": "tab:green", "koopman": "tab:orange", "ssmr": "tab:red"}
_LABELS = {"tpwl": "TPWL + SCP", "rompc": "ROMPC", "koopman": "Koopman", "ssmr": "SSMR"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _box(ax, run: Run) -> None:
    s = run.settings
    (x0, x1), (y0, y1) = s.x_bounds, s.y_bounds
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="tab:red", lw=1.2,
            label="constraints")


def _window(run: Run) -> np.ndarray:
    return run.t >= run.settings.settle_time - 1e-9


def plot_run(run: Run, folder: Path) -> list[Path]:
    """Write ``xy.png``, ``xy_time.png``, ``tensions.png``, ``controller_time.png``.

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
    colour = _COLOURS.get(run.controller, "tab:blue")
    label = _LABELS.get(run.controller, run.controller)
    paths = []

    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(run.target[w, 0], run.target[w, 1], "k--", lw=1, label="target")
    ax.plot(run.z[w, 3], run.z[w, 4], color=colour, lw=1.5, label=label)
    _box(ax, run)
    ax.set(xlabel="x (mm)", ylabel="y (mm)", title="end-effector path", aspect="equal")
    ax.legend(loc="best", fontsize=8)
    paths.append(folder / "xy.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    s = run.settings
    for ax, i, name, bounds in ((axes[0], 0, "x", s.x_bounds), (axes[1], 1, "y", s.y_bounds)):
        ax.plot(run.t, run.target[:, i], "k--", lw=1, label="target")
        ax.plot(run.t, run.z[:, 3 + i], color=colour, lw=1.2, label=label)
        for b in bounds:
            ax.axhline(b, color="tab:red", lw=1)
        ax.set_ylabel(f"{name} (mm)")
    axes[0].legend(loc="best", fontsize=8)
    axes[1].set_xlabel("t (s)")
    paths.append(folder / "xy_time.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(run.u.shape[1], 1, figsize=(8, 1.6 * run.u.shape[1]), sharex=True)
    for j, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(run.t, run.u[:, j], color=colour, lw=0.8)
        ax.set_ylabel(f"cable {'ABCDEFGH'[j] if j < 8 else j} (mN)")
        ax.set_ylim(s.u_min - 200, float(np.max(s.u_upper)) + 200)
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    paths.append(folder / "tensions.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    ms = np.array([c.wall_seconds for c in run.calls]) * 1e3
    budget = s.replan_steps * s.dt * 1e3 if run.controller != "koopman" else s.dt * 1e3
    ax.hist(ms, bins=30, color=colour)
    ax.axvline(budget, color="tab:red", lw=1.5, label=f"real-time budget {budget:g} ms")
    ax.set(xlabel="controller time per call (ms)", ylabel="calls", xscale="linear",
           title=f"{label}: {len(ms)} calls, mean {ms.mean():.2f} ms" if ms.size else label)
    ax.legend(fontsize=8)
    paths.append(folder / "controller_time.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths


def plot_comparison(runs: Mapping[str, Run], path: Path) -> Path:
    """x–y paths of several controllers with the target and constraint box (the paper's Fig. 3).
    """
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 6))
    first = next(iter(runs.values()))
    w = _window(first)
    ax.plot(first.target[w, 0], first.target[w, 1], "k--", lw=1, label="target")
    for name, run in runs.items():
        w = _window(run)
        ax.plot(run.z[w, 3], run.z[w, 4], color=_COLOURS.get(name), lw=1.4,
                label=_LABELS.get(name, name))
    _box(ax, first)
    ax.set(xlabel="x (mm)", ylabel="y (mm)", aspect="equal",
           title="end-effector paths, figure-8 tracking")
    ax.legend(loc="best", fontsize=8)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path
