"""CLI: ``softrom predict`` — how well each model of a ``[log]`` config predicts a recording.

``softrom predict --config C --log FILE.csv [--horizons 0.1,0.5,1,all] [--json]``
    FILE is read in the config's ``[log]`` format, as a run, with the checks of every
    episode (a bad recording is exit 2 naming the file, line and column). Every model the
    config builds from its recordings (:data:`LOG_MODELS`, loaded from the store: it must be
    built) and the two baselines are scored by
    :func:`softrom.stages.prediction.prediction_report`, the one definition of the table
    (``softrom bench real`` prints the same): the 3-D tip RMSE (mm) over consecutive,
    non-overlapping windows of each horizon, each window started from the measured samples
    before it and driven by the recorded inputs; ``all`` is one window over the whole file.
    ``--json`` prints ``{"horizons_s", "models": {name: {horizon: mm}}, "baselines":
    {"persistence": …, "arx": …}, "samples", "dt_s"}`` (a model whose prediction diverges:
    ``null``); the text is a table with the best of each column marked. A model that loses
    to a baseline at a horizon is a warning naming both numbers.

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
from softrom.pipeline.options import (
    Options,
    UsageError,
    common_options,
    current_graph,
    handle_errors,
    print_warning,
)

__all__ = ["HORIZONS_S", "LOG_MODELS", "LogModel", "held_out_report", "parse_horizons",
           "register", "report", "stored_models", "table_lines"]

#: Horizons (s) of the table unless ``--horizons`` names others.
HORIZONS_S: tuple[float | str, ...] = (0.1, 0.5, 1.0, "all")


@dataclass(frozen=True)
class LogModel:
    """A model stage of a ``[log]`` config as ``predict`` reports it.

    Attributes
    ----------
    name : str
        Its name in the table (the controller's: ``ssmr`` for stage ``ssm``).
    load : callable
        ``load(store, key) -> Scored`` (:class:`softrom.stages.prediction.Scored`): the
        stored artifact as a predictor of the tip.
    """

    name: str
    load: Callable[[Any, str], Any]


def _ssm(store: Any, key: str) -> Any:
    from softrom.core.prediction import SSMPredictor
    from softrom.runtime.loader import load_ssm
    from softrom.stages.prediction import Scored

    model, meta = load_ssm(store, {"ssm": key})
    return Scored(SSMPredictor(model, origin=meta["ee_equilibrium"]), float(model.dt),
                  meta["robot_digest"])


def _koopman(store: Any, key: str) -> Any:
    from softrom.core.prediction import KoopmanPredictor
    from softrom.runtime.loader import load_koopman
    from softrom.stages.prediction import Scored

    model = load_koopman(store, {"koopman": key})
    return Scored(KoopmanPredictor(model), float(model.dt), model.metadata["robot_digest"])


def _arx(store: Any, key: str) -> Any:
    from softrom.runtime.arx import load_arx
    from softrom.stages.prediction import Scored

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


def report(models: Mapping[str, Any], log: Any, episodes: Sequence[Any],
           horizons: Sequence[float | str], arx_delays: int, *,
           fitting: bool = False) -> dict[str, Any]:
    """:func:`softrom.stages.prediction.prediction_report`, its problems as a
    :class:`UsageError` (a horizon's naming ``--horizons``)."""
    from softrom.stages.prediction import PredictionError, prediction_report

    try:
        return prediction_report(models, log, episodes, horizons, arx_delays, fitting=fitting)
    except PredictionError as exc:
        raise UsageError(f"--horizons: {exc}" if exc.horizons else str(exc)) from None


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
                  keys: Mapping[str, str] | None = None) -> tuple[dict[str, Any], list[str]]:
    """The built models of a ``[log]`` config, and the model stages not built.

    Parameters
    ----------
    config, graph, store
        The config, the stage graph it builds (``Graph.for_config``) and the store.
    keys : mapping, optional
        ``{stage: key}`` to load (a ref's); default: the config's current keys.

    Returns
    -------
    models : dict of str to softrom.stages.prediction.Scored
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
        :func:`report` at :data:`HORIZONS_S` (the horizons no held-out episode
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
    return report(models, log, held, HORIZONS_S, config.tables["ssm"]["delays"],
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
    from softrom.stages.prediction import jsonable, loss_warnings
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
    result = report(models, log, pieces, wanted, config.tables["ssm"]["delays"])
    for line in loss_warnings(result):
        print_warning(line)
    if opts.json:
        click.echo(json.dumps(jsonable(result), indent=2))
        return
    click.echo("\n".join(table_lines(result, str(log_file))))


def register(main: click.Group) -> None:
    """Add ``predict`` to the softrom group."""
    main.add_command(predict_cmd)
