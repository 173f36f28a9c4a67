"""Prediction baselines on a real robot's recordings: the ASL Trunk (``softrom bench real``).

The lab's files as they are (the folder ``softrom bench real --data DIR`` names): one
controlled run (observations and inputs in two files, one row per sample, 100 Hz), 40 circle
decays in one file grouped by ``ID`` and 21 hand-pushed decays in two more, all in metres
with marker 3 the tip. The controlled run's first 70 % trains, its last 30 % is the unseen
episode; every model is scored on the same windows (:func:`softrom.core.prediction
.windowed_rmse` with the largest delays of the table).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from softrom.core.prediction import ARX, Episode, Persistence, windowed_rmse

__all__ = ["HORIZONS_S", "bench_real_baselines", "load_asl_trunk"]

HORIZONS_S: tuple[float | str, ...] = (0.1, 0.5, 1.0, "all")

#: Sample step of the Trunk's recordings (s): the files have no clock, one row per
#: motion-capture message at 100 Hz.
DT = 0.01
_MM_PER_M = 1000.0
_TIP = (6, 7, 8)                         # x3, y3, z3 among the nine marker coordinates
_RUN = ("observations_beta_controlled_200g.csv", "control_inputs_beta_controlled.csv")
_DECAYS = ("observations_circle_decay_200g.csv", "observations_manual_decay_200g.csv",
           "observations_manual_decay_200g_2.csv")


def _read(path: Path, columns: int) -> np.ndarray:
    """The numeric table of a lab file (header ``ID,…``), checked for its column count."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.shape[1] != columns:
        raise ValueError(f"{path}: {data.shape[1]} columns, expected {columns} (ID and "
                         f"{columns - 1} values)")
    return data


def load_asl_trunk(data_dir: str | Path) -> tuple[Episode, list[Episode]]:
    """The controlled run and the free decays of the ASL Trunk as episodes (mm, s).

    Parameters
    ----------
    data_dir : path
        The folder of the lab's files (``…/real/asl-trunk``).

    Returns
    -------
    run : Episode
        The controlled run, 8,801 samples of the nine marker coordinates (tip = marker 3)
        and the six motor commands (the last sample has no command: it repeats the one
        before, which drives nothing).
    decays : list of Episode
        The 40 circle decays, then the hand-pushed ones, each with zero input: the
        logger recorded only the free part after the release.
    """
    data_dir = Path(data_dir)
    obs = _read(data_dir / _RUN[0], 10)
    cmd = _read(data_dir / _RUN[1], 7)
    if not np.array_equal(cmd[:, 0], obs[:cmd.shape[0], 0]) or obs.shape[0] - cmd.shape[0] > 1:
        raise ValueError(f"{data_dir / _RUN[1]}: its IDs do not match the samples of "
                         f"{_RUN[0]}")
    u = np.vstack([cmd[:, 1:], cmd[-1:, 1:]])[:obs.shape[0]]
    run = Episode(DT * np.arange(obs.shape[0]), u, _MM_PER_M * obs[:, 1:], _TIP, "run",
                  _RUN[0])
    decays = []
    for name in _DECAYS:
        table = _read(data_dir / name, 10)
        for i in np.unique(table[:, 0]):
            y = _MM_PER_M * table[table[:, 0] == i, 1:]
            decays.append(Episode(DT * np.arange(y.shape[0]), np.zeros((y.shape[0], 6)), y,
                                  _TIP, "decay", f"{name}:ID={int(i)}"))
    return run, decays


def _observed(ep: Episode, columns: tuple[int, ...]) -> Episode:
    """The episode with only ``columns`` of y observed (the tip re-indexed)."""
    tip = tuple(columns.index(c) for c in ep.tip)
    return Episode(ep.t, ep.u, ep.y[:, list(columns)], tip, ep.kind, ep.name)


def bench_real_baselines(data_dir: str | Path, *, train_fraction: float = 0.7,
                         delays: tuple[int, ...] = (0, 1, 2, 3, 4)) -> dict[str, Any]:
    """Persistence and ARX on the ASL Trunk's controlled run, trained on its first part.

    Rows of ARX: observed coordinates (the tip's 3 or all 9 of the three markers) × delays ×
    training data (the run's training part alone; decays and run in one joint fit; decays
    and run with the input term refitted on the run, ``ARX.fit(inputs="runs")``).

    Parameters
    ----------
    data_dir : path
        The folder of the lab's files (``…/real/asl-trunk``).
    train_fraction : float
        Share of the controlled run's samples that trains; the rest is the unseen episode.
    delays : tuple of int
        ARX delays d (the model uses d + 1 samples).

    Returns
    -------
    dict
        ``horizons_s``, ``dt_s``, ``samples`` (train, test, decays), ``window_delays`` (d
        of the common windows), ``persistence`` ({horizon: mm}) and ``arx`` (a list of
        ``{"observed", "delays", "training", "rmse_mm": {horizon: mm}}``), tip RMSE in mm.
    """
    if not 0 < train_fraction < 1:
        raise ValueError(f"train_fraction: must be in (0, 1), got {train_fraction}")
    run, decays = load_asl_trunk(data_dir)
    cut = int(train_fraction * run.n_samples)
    train, test = run.window(0, cut, "train"), run.window(cut, run.n_samples, "test")
    d_max = max(delays)
    report: dict[str, Any] = {
        "horizons_s": list(HORIZONS_S),
        "dt_s": DT,
        "samples": {"train": train.n_samples, "test": test.n_samples,
                    "decays": sum(ep.n_samples for ep in decays), "n_decays": len(decays)},
        "window_delays": d_max,
        "persistence": windowed_rmse(Persistence().predict, [test], HORIZONS_S, DT, d_max),
        "arx": [],
    }
    for observed, columns in (("tip", _TIP), ("markers", tuple(range(9)))):
        tr, te = _observed(train, columns), _observed(test, columns)
        dec = [_observed(ep, columns) for ep in decays]
        for d in delays:
            for training, episodes, inputs in (("run", [tr], "all"),
                                               ("decays+run", [*dec, tr], "all"),
                                               ("decays+run, input on run", [*dec, tr],
                                                "runs")):
                model = ARX.fit(episodes, d, inputs=inputs)
                report["arx"].append({
                    "observed": observed, "delays": d, "training": training,
                    "rmse_mm": windowed_rmse(model.predict, [te], HORIZONS_S, DT, d_max)})
    return report
