"""The prediction table of a ``[log]`` config's models: how well each predicts a recording.

One definition, shared by ``softrom predict`` (and the table of ``status`` / ``show``) and
``softrom bench real``: every predictor (:class:`Scored`, a stored model or a baseline) and
the two baselines fitted on the log's training episodes — ``persistence`` (the last measured
tip position) and ``arx`` (least squares on the tip with the SSM's delays, the input and a
constant, :class:`softrom.core.prediction.ARX`) — scored by
:func:`softrom.core.prediction.windowed_rmse`: the 3-D tip RMSE (mm) over consecutive,
non-overlapping windows of each horizon, each window started from the measured samples
before it and driven by the recorded inputs; ``all`` is one window over the whole episode.

Every predictor is scored on the same windows: they start after the longest history any of
them needs. A predictor sampled at a multiple of the log's step (Koopman at ``koopman.dt``)
is scored on the episodes resampled at its step (every k-th sample, inputs averaged over
each step as its fit does, :func:`softrom.stages.koopman.resample`), on windows starting at
the same times. Loading a stored model as a predictor is the caller's (it needs the
runtime's loaders, which this room does not import).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from softrom.core.prediction import (
    ARX,
    Episode,
    Persistence,
    horizon_steps,
    windowed_rmse,
)
from softrom.stages.koopman import resample
from softrom.stages.log import RobotLog

__all__ = ["PredictionError", "Scored", "baselines", "jsonable", "loss_warnings",
           "prediction_episode", "prediction_report"]


class PredictionError(ValueError):
    """A table that cannot be computed: a horizon or a predictor that does not fit the
    episodes, or training episodes the ``arx`` baseline cannot be fitted on. The message
    names the horizon (``horizons_s[i]``) or the predictor; ``horizons`` is True when a
    horizon given is the problem itself (a caller names its option)."""

    def __init__(self, message: str, *, horizons: bool = False) -> None:
        super().__init__(message)
        self.horizons = horizons


@dataclass(frozen=True)
class Scored:
    """A predictor as it is scored.

    Attributes
    ----------
    predictor : softrom.core.prediction.Predictor
        Its ``delays`` and batched ``predict``.
    dt : float
        Its step (s): the log's, or a whole multiple of it.
    fitted_on : str or None
        ``log:<sha256>`` of the recordings it was fitted on (None: a baseline fitted here).
    columns : tuple of str, optional
        The log's position columns it observes, the tip's among them (default: the tip's).
    """

    predictor: Any
    dt: float
    fitted_on: str | None = None
    columns: tuple[str, ...] | None = None


def prediction_episode(log: RobotLog, episode: Any,
                       columns: tuple[str, ...] | None = None) -> Episode:
    """A log episode as open-loop predictions are scored on it.

    Parameters
    ----------
    log : softrom.stages.log.RobotLog
        The recordings (their step and column names).
    episode : softrom.stages.log.Episode
        One of their episodes, or one read in their format.
    columns : tuple of str, optional
        The position columns of ``y``, each one of ``log.observed_names`` or
        ``log.tip_names`` (default: the tip's).

    Returns
    -------
    softrom.core.prediction.Episode
        t = k dt (T,) s, u (T, m) in the log's units, y (T, len(columns)) mm, with the tip's
        columns among them.

    Raises
    ------
    ValueError
        A column that is not a position column of the log, or columns without the tip.
    """
    columns = log.tip_names if columns is None else tuple(columns)
    source = {**{c: episode.y[:, j] for j, c in enumerate(log.observed_names)},
              **{c: episode.tip[:, j] for j, c in enumerate(log.tip_names)}}
    unknown = [c for c in columns if c not in source]
    missing = [c for c in log.tip_names if c not in columns]
    if unknown or missing:
        raise ValueError(f"columns: {', '.join(unknown) or 'none'} not position columns of "
                         f"the log, {', '.join(missing) or 'none'} of the tip missing")
    y = np.column_stack([source[c] for c in columns])
    return Episode(log.dt * np.arange(y.shape[0]), episode.u, y,
                   tuple(columns.index(c) for c in log.tip_names), episode.kind, episode.name)


def _resampled(episode: Episode, stride: int, offset: int) -> Episode:
    """``episode`` every ``stride`` samples from sample ``offset``, each input the mean over
    its step (how the Koopman fit is given its data)."""
    y, u = resample(episode.y[offset:], episode.u[offset:-1], stride)
    step = stride * float(episode.t[1] - episode.t[0])
    return Episode(episode.t[offset] + step * np.arange(y.shape[0]), np.vstack([u, u[-1:]]),
                   y, episode.tip, episode.kind, episode.name)


def _score(scored: Scored, log: RobotLog, episodes: Sequence[Any],
           horizons: Sequence[float | str], delays: int, name: str) -> dict[str, float]:
    """:func:`~softrom.core.prediction.windowed_rmse` of one predictor on the log episodes
    ``episodes``, its windows starting ``delays`` log samples into each."""
    ratio = scored.dt / log.dt
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise PredictionError(f"{name}: its step {scored.dt:g} s is not a whole number of the "
                              f"log's steps ({log.dt:g} s)")
    try:
        episodes = [prediction_episode(log, e, scored.columns) for e in episodes]
    except ValueError as exc:
        raise PredictionError(f"{name}: {exc}") from None
    stride, own = int(round(ratio)), int(scored.predictor.delays)
    if stride > 1:
        offset = delays - own * stride
        episodes = [_resampled(e, stride, offset) for e in episodes
                    if e.n_samples - offset > (own + 1) * stride]
        delays = own
    try:
        return windowed_rmse(scored.predictor.predict,
                             [e for e in episodes if e.n_samples >= delays + 2], horizons,
                             scored.dt, delays)
    except ValueError as exc:
        raise PredictionError(f"{name}: {exc}") from None


def baselines(log: RobotLog, delays: int) -> dict[str, Scored]:
    """``persistence`` and ``arx`` fitted on the training episodes of ``log``.

    ``arx`` is :meth:`softrom.core.prediction.ARX.fit` on the tip of every decay and run
    that is not held out, with ``delays`` delays (its input term refitted on the runs).

    Raises
    ------
    PredictionError
        The training episodes are too few or too short for the fit.
    """
    try:
        arx = ARX.fit([prediction_episode(log, e) for e in log.training], delays)
    except ValueError as exc:
        raise PredictionError(f"the arx baseline cannot be fitted on the training episodes: "
                              f"{exc}") from None
    return {"persistence": Scored(Persistence(), log.dt), "arx": Scored(arx, log.dt)}


def prediction_report(models: Mapping[str, Scored], log: RobotLog, episodes: Sequence[Any],
                      horizons: Sequence[float | str], arx_delays: int, *,
                      fitting: bool = False) -> dict[str, Any]:
    """The table of ``models`` and both baselines (:func:`baselines`) on ``episodes``.

    Parameters
    ----------
    models : mapping of str to Scored
        The models, by the name the table gives them.
    log : softrom.stages.log.RobotLog
        The config's recordings (the baselines are fitted on its training episodes).
    episodes : sequence of softrom.stages.log.Episode
        What is predicted (episodes of ``log``, or read in its format).
    horizons : sequence of float or "all"
        Horizons (s), whole multiples of the log's step.
    arx_delays : int
        Delays of the ``arx`` baseline (``ssm.delays``).
    fitting : bool
        Leave out the horizons longer than every episode after the windows' history
        (default: such a horizon is an error).

    Returns
    -------
    dict
        ``{"horizons_s", "models": {name: {label: mm}}, "baselines": {"persistence": …,
        "arx": …}, "samples", "dt_s"}``; a prediction that diverges scores ``inf``.

    Raises
    ------
    PredictionError
        A horizon that does not fit the episodes or a model's step (the message names
        ``horizons_s[i]`` or the model).
    """
    for i, h in enumerate(horizons):
        try:
            horizon_steps(h, log.dt, f"horizons_s[{i}]")
        except ValueError as exc:
            raise PredictionError(str(exc), horizons=True) from None
    base = baselines(log, arx_delays)
    # One set of windows for all: after the longest history any predictor needs, in log
    # samples (a coarser model's delays count its own steps).
    delays = max(int(s.predictor.delays) * max(1, int(round(s.dt / log.dt)))
                 for s in (*models.values(), *base.values()))
    if fitting:
        longest = max(e.tip.shape[0] for e in episodes) - 1 - delays
        horizons = [h for h in horizons if h == "all" or round(float(h) / log.dt) <= longest]
    return {
        "horizons_s": list(horizons),
        "models": {name: _score(s, log, episodes, horizons, delays, name)
                   for name, s in models.items()},
        "baselines": {name: _score(s, log, episodes, horizons, delays, name)
                      for name, s in base.items()},
        "samples": int(sum(e.tip.shape[0] for e in episodes)),
        "dt_s": float(log.dt),
    }


def jsonable(report: Mapping[str, Any]) -> dict[str, Any]:
    """``report`` with every RMSE that is not finite (a diverged model) as ``None``."""
    def clean(table: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, float | None]]:
        return {name: {k: (v if math.isfinite(v) else None) for k, v in row.items()}
                for name, row in table.items()}
    return {**report, "models": clean(report["models"]), "baselines": clean(report["baselines"])}


def _horizon_text(label: str) -> str:
    return "the whole episode (all)" if label == "all" else f"{label} s"


def loss_warnings(report: Mapping[str, Any]) -> list[str]:
    """One line per model and horizon at which a baseline predicts better, with the numbers."""
    out = []
    for name, row in report["models"].items():
        for label, value in row.items():
            better = [(b, r[label]) for b, r in report["baselines"].items()
                      if r[label] < value]
            if better:
                them = " and ".join(f"the {b} baseline ({v:.2f} mm)" for b, v in better)
                out.append(f"{name} loses to {them} at {_horizon_text(label)}: {name} "
                           f"{value:.2f} mm tip RMSE")
    return out

