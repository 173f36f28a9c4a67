"""CLI: ``softrom predict`` — how well each model of a ``[log]`` config predicts a recording.

``softrom predict --config C --log FILE.csv [--horizons 0.1,0.5,1,all] [--json]``
    FILE is read in the config's ``[log]`` format, as a run, with the checks of every
    episode (a bad recording is exit 2 naming the file, line and column). Every model the
    config builds from its recordings (:data:`LOG_MODELS`, loaded from the store: it must be
    built) and two baselines fitted here on the config's training episodes — ``persistence``
    (the last measured tip position) and ``arx`` (least squares on the tip with ``ssm.delays``
    delays, the input and a constant, :class:`softrom.core.prediction.ARX`) — are scored by
    :func:`softrom.core.prediction.windowed_rmse`: the 3-D tip RMSE (mm) over consecutive,
    non-overlapping windows of each horizon, each window started from the measured samples
    before it and driven by the recorded inputs; ``all`` is one window over the whole file.
    ``--json`` prints ``{"horizons_s", "models": {name: {horizon: mm}}, "baselines":
    {"persistence": …, "arx": …}, "samples", "dt_s"}`` (a model whose prediction diverges:
    ``null``); the text is a table with the best of each column marked. A model that loses
    to a baseline at a horizon is a warning naming both numbers.

Every model is scored on the same windows: they start after the longest history any of
them needs. A model sampled at a multiple of the log's step (Koopman at ``koopman.dt``) is
scored on the episodes resampled at its step (every k-th sample, inputs averaged over each
step as its fit does), on windows starting at the same times.

``softrom status`` and ``softrom show`` of a log config print the same table for the
config's held-out episodes (:func:`held_out_report`), recomputed each time from the stored
models (nothing is written to the store, which may be read-only) and skipped while no model
is built.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np
from softrom.pipeline.options import (
    Options,
    UsageError,
    common_options,
    current_graph,
    handle_errors,
    print_warning,
)

__all__ = ["HORIZONS_S", "LOG_MODELS", "LogModel", "Scored", "baselines", "held_out_report",
           "jsonable", "loss_warnings", "parse_horizons", "prediction_episode",
           "prediction_report", "register",
           "stored_models", "table_lines"]

#: Horizons (s) of the table unless ``--horizons`` names others.
HORIZONS_S: tuple[float | str, ...] = (0.1, 0.5, 1.0, "all")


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


@dataclass(frozen=True)
class LogModel:
    """A model stage of a ``[log]`` config as ``predict`` reports it.

    Attributes
    ----------
    name : str
        Its name in the table (the controller's: ``ssmr`` for stage ``ssm``).
    load : callable
        ``load(store, key) -> Scored``: the stored artifact as a predictor of the tip.
    """

    name: str
    load: Callable[[Any, str], Scored]


def _ssm(store: Any, key: str) -> Scored:
    from softrom.core.prediction import SSMPredictor
    from softrom.runtime.loader import load_ssm

    model, meta = load_ssm(store, {"ssm": key})
    return Scored(SSMPredictor(model, origin=meta["ee_equilibrium"]), float(model.dt),
                  meta["robot_digest"])


def _koopman(store: Any, key: str) -> Scored:
    from softrom.core.prediction import KoopmanPredictor
    from softrom.runtime.loader import load_koopman

    model = load_koopman(store, {"koopman": key})
    return Scored(KoopmanPredictor(model), float(model.dt), model.metadata["robot_digest"])


def _arx(store: Any, key: str) -> Scored:
    from softrom.runtime.arx import load_arx

    model, meta = load_arx(store, {"arx": key})
    return Scored(model, float(meta["dt"]), meta["robot_digest"], tuple(meta["observed"]))


#: The models a ``[log]`` config can build, by stage name; a new model fitted from
#: recordings is one line here (and the loader of its artifact as a predictor).
LOG_MODELS: dict[str, LogModel] = {
    "ssm": LogModel("ssmr", _ssm),
    "koopman": LogModel("koopman", _koopman),
    "arx": LogModel("arx", _arx),
}


def parse_horizons(text: str) -> list[float | str]:
    """``"0.1,0.5,1,all"`` as ``[0.1, 0.5, 1.0, "all"]``.

    Raises
    ------
    UsageError
        Naming ``--horizons`` and the item that is neither a positive number nor ``all``.
    """
    out: list[float | str] = []
    for item in (part.strip() for part in text.split(",")):
        if item == "all":
            out.append("all")
            continue
        try:
            value = float(item)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value <= 0:
            raise UsageError(f"--horizons: {item!r} is not a positive number of seconds or "
                             f"'all' (e.g. --horizons 0.1,0.5,1,all)")
        out.append(value)
    labels = [_label(h) for h in out]
    if len(set(labels)) != len(labels):
        raise UsageError(f"--horizons: a horizon is given twice ({', '.join(labels)})")
    return out


def _label(horizon: float | str) -> str:
    from softrom.core.prediction import horizon_label

    return horizon_label(horizon)


def prediction_episode(log: Any, episode: Any, columns: tuple[str, ...] | None = None) -> Any:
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
    from softrom.core.prediction import Episode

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


def _resampled(episode: Any, stride: int, offset: int) -> Any:
    """``episode`` every ``stride`` samples from sample ``offset``, each input the mean over
    its step (how :func:`softrom.stages.koopman.resample` gives the Koopman fit its data)."""
    from softrom.core.prediction import Episode
    from softrom.stages.koopman import resample

    y, u = resample(episode.y[offset:], episode.u[offset:-1], stride)
    step = stride * float(episode.t[1] - episode.t[0])
    return Episode(episode.t[offset] + step * np.arange(y.shape[0]), np.vstack([u, u[-1:]]),
                   y, episode.tip, episode.kind, episode.name)


def _score(scored: Scored, log: Any, episodes: Sequence[Any], horizons: Sequence[float | str],
           delays: int, name: str) -> dict[str, float]:
    """:func:`~softrom.core.prediction.windowed_rmse` of one predictor on the log episodes
    ``episodes``, its windows starting ``delays`` log samples into each."""
    from softrom.core.prediction import windowed_rmse

    ratio = scored.dt / log.dt
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise UsageError(f"{name}: its step {scored.dt:g} s is not a whole number of the "
                         f"log's steps ({log.dt:g} s)")
    try:
        episodes = [prediction_episode(log, e, scored.columns) for e in episodes]
    except ValueError as exc:
        raise UsageError(f"{name}: {exc}") from None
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
        raise UsageError(f"{name}: {exc}") from None


def baselines(log: Any, delays: int) -> dict[str, Scored]:
    """``persistence`` and ``arx`` fitted on the training episodes of ``log``.

    ``arx`` is :meth:`softrom.core.prediction.ARX.fit` on the tip of every decay and run
    that is not held out, with ``delays`` delays (its input term refitted on the runs).

    Raises
    ------
    UsageError
        The training episodes are too few or too short for the fit.
    """
    from softrom.core.prediction import ARX, Persistence

    try:
        arx = ARX.fit([prediction_episode(log, e) for e in log.training], delays)
    except ValueError as exc:
        raise UsageError(f"the arx baseline cannot be fitted on the training episodes: "
                         f"{exc}") from None
    return {"persistence": Scored(Persistence(), log.dt), "arx": Scored(arx, log.dt)}


def prediction_report(models: Mapping[str, Scored], log: Any, episodes: Sequence[Any],
                      horizons: Sequence[float | str], arx_delays: int, *,
                      fitting: bool = False) -> dict[str, Any]:
    """The table of ``models`` and both baselines (:func:`baselines`) on ``episodes``.

    Parameters
    ----------
    models : mapping of str to Scored
        The stored models, by the name the table gives them.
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
    UsageError
        A horizon that does not fit the episodes or a model's step.
    """
    from softrom.core.prediction import horizon_steps

    for i, h in enumerate(horizons):
        try:
            horizon_steps(h, log.dt, f"horizons_s[{i}]")
        except ValueError as exc:
            raise UsageError(f"--horizons: {exc}") from None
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


def table_lines(report: Mapping[str, Any], what: str) -> list[str]:
    """The report as a text table: one row per model and baseline, the best of each column
    marked ``*``."""
    labels = [_label(h) for h in report["horizons_s"]]
    rows = [*report["models"].items(),
            *((f"{name} (baseline)", r) for name, r in report["baselines"].items())]
    best = {k: min(r[k] for _, r in rows) for k in labels}
    width = max(24, *(len(n) + 2 for n, _ in rows))
    lines = [f"{what}: {report['samples']} samples every {1000 * report['dt_s']:g} ms",
             f"{'tip RMSE (mm)':<{width}}"
             + "".join(f"{k + ' s' if k != 'all' else 'all':>11}" for k in labels)]
    for name, r in rows:
        cells = "".join(f"{r[k]:10.2f}" + ("*" if r[k] == best[k] else " ") for k in labels)
        lines.append(f"{name:<{width}}{cells}".rstrip())
    lines += ["open loop over consecutive windows of each horizon, each started from the "
              "measured", "samples before it and driven by the recorded inputs; * best of the "
              "column"]
    return lines


def stored_models(config: Any, graph: Any, store: Any,
                  keys: Mapping[str, str] | None = None) -> tuple[dict[str, Scored], list[str]]:
    """The built models of a ``[log]`` config, and the model stages not built.

    Parameters
    ----------
    config, graph, store
        The config, the stage graph it builds (``Graph.for_config``) and the store.
    keys : mapping, optional
        ``{stage: key}`` to load (a ref's); default: the config's current keys.

    Returns
    -------
    models : dict of str to Scored
        By the name the table gives them, in the order of :data:`LOG_MODELS`.
    missing : list of str
        Model stages of the config without an artifact.
    """
    stages = [name for name in LOG_MODELS if name in graph]
    if keys is None:
        current = graph.keys(config, stages) if stages else {}
        keys = {name: current[name].key for name in stages}
    models, missing = {}, []
    for name in stages:
        key = keys.get(name)
        if key is None or not store.exists(name, key):
            missing.append(name)
            continue
        models[LOG_MODELS[name].name] = LOG_MODELS[name].load(store, key)
    return models, missing


def held_out_report(config: Any, graph: Any, store: Any,
                    keys: Mapping[str, str] | None = None
                    ) -> tuple[dict[str, Any] | None, str]:
    """The prediction table of a ``[log]`` config's built models on its held-out episodes.

    Returns
    -------
    report : dict or None
        :func:`prediction_report` at :data:`HORIZONS_S` (the horizons no held-out episode
        can hold left out); None when the config has no ``[log]``, no model is built or
        nothing is held out.
    what : str
        The episodes predicted (for the table's title), or why there is no table.
    """
    from softrom.stages.log import read_log

    if "log" not in config.tables:
        return None, "not a config of recordings"
    models, _ = stored_models(config, graph, store, keys)
    log = read_log(config.tables["log"], config.base_dir) if models else None
    models = {n: s for n, s in models.items()
              if log is not None and s.fitted_on in (None, f"log:{log.digest}")}
    if not models:
        return None, "no model built from the config's current recordings"
    held = log.held_out_episodes
    if not held:
        return None, "no episode is held out (log.holdout = [])"
    what = "held-out " + ", ".join(sorted(log.held_out))
    return prediction_report(models, log, held, HORIZONS_S, config.tables["ssm"]["delays"],
                             fitting=True), what


@click.command("predict")
@click.option("--log", "log_file", required=True,
              type=click.Path(dir_okay=False, path_type=Path),
              help="A recording in the config's [log] format (a controlled run).")
@click.option("--horizons", default="0.1,0.5,1,all", show_default=True,
              help="Prediction horizons (s), comma-separated; 'all' is the whole file.")
@common_options
@handle_errors
def predict_cmd(log_file: Path, horizons: str, opts: Options) -> None:
    """Tip RMSE (mm) of every model built from the config's recordings, and of two baselines,
    predicting a recording open loop."""
    from softrom.pipeline.config import load_config
    from softrom.stages.log import LogError, read_episodes, read_log
    from softrom.store import Store

    wanted = parse_horizons(horizons)
    graph = current_graph()
    config = load_config(opts.config, mesh=opts.mesh, graph=graph)
    if "log" not in config.tables:
        raise UsageError(f"--config {config.path.name}: has no [log] table; softrom predict "
                         f"scores the models fitted from recordings")
    graph = graph.for_config(config)
    log = read_log(config.tables["log"], config.base_dir)
    try:
        pieces = read_episodes(config.tables["log"], log_file, config.base_dir)
    except LogError as exc:
        raise UsageError(f"--log {log_file}: {exc}") from None
    seen = {e.digest for e in (*log.decays, *log.runs) if not log.held(e)}
    if pieces[0].digest in seen:
        print_warning(f"{log_file.name} is a training episode of {config.path.name}: the "
                      f"models were fitted on it")
    store = Store(opts.store)
    with store.reading():
        models, missing = stored_models(config, graph, store)
    if missing:
        raise UsageError(f"{', '.join(missing)} not built for {config.path.name} in "
                         f"{opts.store}: run softrom run {' '.join(missing)} --config "
                         f"{config.path} --store {opts.store}")
    result = prediction_report(models, log, pieces, wanted, config.tables["ssm"]["delays"])
    for line in loss_warnings(result):
        print_warning(line)
    if opts.json:
        click.echo(json.dumps(jsonable(result), indent=2))
        return
    click.echo("\n".join(table_lines(result, str(log_file))))


def register(main: click.Group) -> None:
    """Add ``predict`` to the softrom group."""
    main.add_command(predict_cmd)
