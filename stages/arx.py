"""Stage ``arx``: the linear delay model of a real robot's recordings.

A least-squares ARX model (:class:`softrom.core.arx.ARX`) of the observed positions,
y_{k+1} = y_k + A [y_k; …; y_{k-d}] + B u_k + c, fitted on the ``[log]`` table's training
episodes (:mod:`softrom.stages.log`) at the log's sample interval: its runs, and with
``arx.decays`` its decays too (the decays of a hysteretic robot each settle to a rest of
their own, which can spoil the runs' dynamics), the input term then from the runs alone
(``arx.inputs_from = "runs"``) or from everything. It is a prediction baseline every model
must beat and the model of a controller of its own (``softrom control --controller arx``,
:mod:`softrom.runtime.arx`).

It needs no decays: runs alone build it, so it is the model of a log with ``log.decays =
[]``. It is a log stage only: a config without ``[log]`` does not build it (a FEM robot has
its reduced-order models). The held-out runs (``log.holdout``) give its reported errors,
the windowed tip RMSE of :func:`softrom.core.prediction.windowed_rmse` over one step, 1 s
and the whole run.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.arx import ARX
from softrom.core.prediction import Episode as PredictionEpisode
from softrom.core.prediction import windowed_rmse
from softrom.core.schema import Bool, Float, Int, Str
from softrom.stages.base import StageContext
from softrom.stages.errors import StageError
from softrom.stages.log import Episode, LogStage, RobotLog, log_of, training_log
from softrom.store import Artifact

__all__ = ["LOG_STAGE", "STAGE", "episodes", "fit_arx", "heldout_errors"]

TABLE = {
    "delays": Int(4, ge=0, help="delays d: the model uses the last d + 1 observations"),
    "ridge": Float(0.0, ge=0, unit="1",
                   help="ridge weight on the standardised coefficients, per equation (a share "
                        "of each regressor's variance); 0: plain least squares"),
    "decays": Bool(False, help="fit the dynamics on the log's decays too, not on its runs "
                               "alone: a hysteretic robot's decays, each settling to a rest of "
                               "its own, can spoil the runs' dynamics"),
    "inputs_from": Str("runs", choices=("runs", "all"),
                       help="with arx.decays: the episodes the input term B and the constant "
                            "c are fitted on, the controlled runs alone (A from every episode, "
                            "held) or one joint fit on every episode"),
    "observed": Str("tip", choices=("tip", "observed"),
                    help="the columns the model is of: the tip's three (what a controller "
                         "measures) or every column of log.observed (the tip included)"),
}
OUTPUTS = CONTRACTS["arx"]

#: The horizons of the stored held-out errors: one sample step, 1 s, the whole run.
ERRORS = (("one_step_rms_mm", "step"), ("open_loop_1s_rms_mm", 1.0),
          ("whole_run_rms_mm", "all"))


def columns(log: RobotLog, observed: str) -> tuple[tuple[str, ...], tuple[int, int, int]]:
    """The model's observed column names and the tip's indices among them."""
    if observed == "tip":
        return log.tip_names, (0, 1, 2)
    names = log.observed_names + tuple(c for c in log.tip_names if c not in log.observed_names)
    return names, tuple(names.index(c) for c in log.tip_names)


def episodes(log: RobotLog, items: list[Episode], observed: str) -> list[PredictionEpisode]:
    """Log episodes as prediction episodes (time from 0 at the log's step) of the model's
    columns."""
    names, tip = columns(log, observed)
    out = []
    for e in items:
        if observed == "tip":
            y = e.tip
        else:
            extra = [log.tip_names.index(c) for c in names[len(log.observed_names):]]
            y = np.hstack([e.y, e.tip[:, extra]])
        out.append(PredictionEpisode(log.dt * np.arange(e.tip.shape[0]), e.u, y, tip, e.kind,
                                     e.name))
    return out


def fit_arx(train: list[PredictionEpisode], *, delays: int, ridge: float,
            inputs_from: str) -> ARX:
    """:meth:`ARX.fit`, its problems as a :class:`StageError` naming the key."""
    try:
        return ARX.fit(train, delays, inputs=inputs_from, ridge=ridge)
    except ValueError as exc:
        raise StageError("arx.delays", f"{exc}; lower arx.delays or record longer "
                         f"episodes") from exc


def heldout_errors(model: ARX, held: list[PredictionEpisode], dt: float) -> dict[str, float]:
    """The windowed tip RMSE (mm) of ``model`` on the held-out runs, NaN without one."""
    runs = [e for e in held if e.kind == "run" and e.n_samples >= model.delays + 2]
    if not runs:
        return {name: math.nan for name, _ in ERRORS}
    horizons = [dt if h == "step" else h for _, h in ERRORS]
    longest = max(e.n_samples for e in runs) - 1 - model.delays
    # A horizon longer than every held-out run has no window: not a number, not an error.
    fits = [h == "all" or round(h / dt) <= longest for h in horizons]
    rmse = windowed_rmse(model.predict, runs, [h for h, ok in zip(horizons, fits, strict=True)
                                               if ok], dt, model.delays)
    values = iter(rmse.values())
    return {name: next(values) if ok else math.nan
            for (name, _), ok in zip(ERRORS, fits, strict=True)}


def _log_fits(tables: dict) -> str | None:
    """Recordings that cannot give the model are a config error, before anything runs."""
    if "log" not in tables:
        return None
    return training_log(tables, "arx's input term")[1]


def run(ctx: StageContext) -> None:
    """Fit the ARX model on the log's training episodes; its errors on the held-out runs."""
    p = ctx.params["arx"]
    log = log_of(ctx.config)
    train_dec, (train_runs, held_runs) = log.split("decays")[0], log.split("runs")
    train = episodes(log, [*(train_dec if p["decays"] else []), *train_runs], p["observed"])
    model = fit_arx(train, delays=p["delays"], ridge=p["ridge"], inputs_from=p["inputs_from"])
    held = episodes(log, held_runs, p["observed"])
    errors = heldout_errors(model, held, log.dt)
    names, tip = columns(log, p["observed"])
    seen = np.vstack([e.y[:, list(tip)] for e in train])
    ctx.write("A", model.A, units="1")
    ctx.write("B", model.B, units="mm/(the log's input unit)")
    ctx.write("c", model.c, units="mm")
    ctx.write("tip_index", np.asarray(tip, dtype=np.int64), units="1")
    ctx.write("tip_range", np.stack([seen.min(axis=0), seen.max(axis=0)]), units="mm")
    facts: dict[str, Any] = {
        **errors, "n_train": int(sum(max(e.n_samples - 1 - model.delays, 0) for e in train)),
        "n_test": int(sum(e.n_samples for e in held))}
    ctx.attrs.update(dt=float(log.dt), delays=int(model.delays), observed=list(names),
                     robot_digest=f"log:{log.digest}", inputs=list(log.input_names), **facts)
    ctx.info.update(facts)
    ctx.info["episodes"] = log.manifest()


def summary(art: Artifact) -> str:
    """One line for ``softrom status``: the held-out errors, the one-step one naming its
    step (the log's sample interval)."""
    i = art.manifest.get("info", {})
    with art.h5() as f:
        step_ms = 1000 * float(f.attrs["dt"])
    return (f"held-out tip RMSE one-step ({step_ms:g} ms) "
            f"{i.get('one_step_rms_mm', math.nan):.3g} mm, "
            f"1 s open loop {i.get('open_loop_1s_rms_mm', math.nan):.3g} mm, whole run "
            f"{i.get('whole_run_rms_mm', math.nan):.3g} mm")


LOG_STAGE = LogStage("arx", run, table=TABLE, outputs=OUTPUTS, uses=("log",),
                     checks=(_log_fits,), summary=summary,
                     description="linear delay model (ARX) of the tip, from the [log] "
                                 "recordings")

#: The registered declaration: the same, since only a log builds it.
STAGE = LOG_STAGE
