"""Models of a real robot's recordings: prediction, identification time, closed loop
(``softrom bench real``).

The measurement of the ASL Trunk example (``examples/asl_trunk``): its config's models
(``ssm``, ``koopman``, ``arx``) built from the lab's recordings with a second held-out set
besides the config's held-out run, every fourth decay (:func:`plant_holdout`), so that the
plant of the closed loops is a model of data no controller's model saw:

- **prediction**: the tip RMSE (mm) of every model and of the two baselines (``persistence``
  and ``arx``: least squares with the SSM's delays + input + constant, fitted by softrom on
  the same training episodes) on the held-out runs, over consecutive non-overlapping
  windows of 0.1, 0.5, 1 s and the whole run, each window started from the measured
  history and driven by the recorded inputs (:func:`softrom.core.prediction.windowed_rmse`,
  the models at the log's step on the same windows, those of the largest delays; Koopman
  on the runs resampled at its step ``koopman.dt``, the input of a step the mean of the
  samples it spans);
- **identification**: the wall time of each model's stage (the recordings are read and
  checked once before, when the config is loaded), their total against the target of 60 s;
- **closed loop**: SSMR, Koopman and ARX on the config's task with the SSM fitted on the
  held-out episodes (the ``ssm`` stage with the config's settings, on the held-out decays
  and runs alone) as the plant: tracking MSE and RMSE (mm), mean controller call (ms).

The build is passed in (:func:`bench_real` takes the built keys and their times), so this
module does not import the pipeline.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from softrom.core.arx import ARX
from softrom.core.prediction import (
    Episode,
    KoopmanPredictor,
    Persistence,
    SSMPredictor,
    windowed_rmse,
)
from softrom.runtime.arx import load_arx
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controllers import CONTROLLERS
from softrom.runtime.experiment import build_controller
from softrom.runtime.loader import load_koopman, load_ssm
from softrom.runtime.plant import SSMPlant
from softrom.stages import arx as arx_stage
from softrom.stages.log import RobotLog

__all__ = ["CLOSED_LOOP", "HORIZONS_S", "IDENTIFICATION_TARGET_S", "MODELS", "bench_real",
           "plant_holdout", "predict_table"]

HORIZONS_S: tuple[float | str, ...] = (0.1, 0.5, 1.0, "all")

#: The log models (their stages), in the table's order.
MODELS = ("ssm", "koopman", "arx")

#: The controllers of the closed loops (registry kinds).
CLOSED_LOOP = ("ssmr", "koopman", "arx")

#: Identification of every log model together, at most (s).
IDENTIFICATION_TARGET_S = 60.0

#: Every this-many-th decay (in the log's order) is held out for the plant.
PLANT_SHARE = 4


def plant_holdout(log: RobotLog) -> list[str]:
    """The episodes the plant is fitted on and no model sees: the log's held-out runs and
    every :data:`PLANT_SHARE`-th decay (relative names, as ``log.holdout`` takes them)."""
    decays = [e.name for i, e in enumerate(log.decays) if i % PLANT_SHARE == PLANT_SHARE - 1]
    runs = [e.name for e in log.runs if log.held(e)]
    return sorted({n.split("[")[0] for n in runs}) + decays


def _tip_episodes(log: RobotLog, held: bool) -> list[Episode]:
    return arx_stage.episodes(log, [e for e in log.runs if log.held(e) == held], "tip")


def _resampled(ep: Episode, stride: int) -> Episode:
    """``ep`` every ``stride`` samples; a step's input the mean of the samples it spans."""
    n = (ep.n_samples - 1) // stride
    u = ep.u[:n * stride].reshape(n, stride, -1).mean(axis=1)
    u = np.vstack([u, u[-1:]])                       # the last row drives nothing
    return Episode(ep.t[:n * stride + 1:stride], u, ep.y[:n * stride + 1:stride], ep.tip,
                   ep.kind, ep.name)


def predict_table(log: RobotLog, store: Any, keys: Mapping[str, str],
                  horizons_s: tuple[float | str, ...] = HORIZONS_S) -> dict[str, Any]:
    """Tip RMSE (mm) of every model of ``keys`` and both baselines on the held-out runs.

    Parameters
    ----------
    log : RobotLog
        The recordings the models were fitted on (their held-out runs are scored).
    store : Store or path
    keys : mapping
        ``{stage: key}`` of the built models (``ssm``, ``koopman``, ``arx``; those present).
    horizons_s : tuple
        Horizons (s) and ``"all"``.

    Returns
    -------
    dict
        ``{"horizons_s", "models": {stage: {label: mm}}, "baselines": {"persistence",
        "arx"}, "samples", "dt_s", "window_delays"}`` (the ``softrom predict`` layout).
    """
    held, train = _tip_episodes(log, True), _tip_episodes(log, False)
    if not held:
        raise ValueError("log.holdout: no held-out run to predict")
    models: dict[str, Any] = {}
    if "ssm" in keys:
        ssm, meta = load_ssm(store, {"ssm": keys["ssm"]})
        models["ssm"] = SSMPredictor(ssm, meta["ee_equilibrium"])
    observed: dict[str, list[Episode]] = {}
    if "arx" in keys:
        models["arx"], meta = load_arx(store, {"arx": keys["arx"]})
        if meta["observed"] != list(log.tip_names):          # arx.observed = "observed"
            observed["arx"] = arx_stage.episodes(
                log, [e for e in log.runs if log.held(e)], "observed")
    d_ssm = models["ssm"].delays if "ssm" in models else 4
    baseline = ARX.fit(arx_stage.episodes(log, [*log.split("decays")[0],
                                                *log.split("runs")[0]], "tip"), d_ssm)
    d = max([baseline.delays, *(m.delays for m in models.values())])
    out: dict[str, Any] = {"horizons_s": list(horizons_s), "models": {}, "baselines": {},
                           "samples": int(sum(e.n_samples for e in held)), "dt_s": log.dt,
                           "window_delays": d, "train_runs": len(train)}
    for name, model in models.items():
        out["models"][name] = windowed_rmse(model.predict, observed.get(name, held),
                                            horizons_s, log.dt, d)
    if "koopman" in keys:
        koop = load_koopman(store, {"koopman": keys["koopman"]})
        stride = int(round(koop.dt / log.dt))
        coarse = [_resampled(e, stride) for e in held]
        out["models"]["koopman"] = windowed_rmse(KoopmanPredictor(koop).predict, coarse,
                                                 horizons_s, koop.dt, 1)
    out["models"] = {k: out["models"][k] for k in MODELS if k in out["models"]}
    out["baselines"]["persistence"] = windowed_rmse(Persistence().predict, held, horizons_s,
                                                    log.dt, d)
    out["baselines"]["arx"] = windowed_rmse(baseline.predict, held, horizons_s, log.dt, d)
    return out


def closed_loops(store: Any, keys: Mapping[str, str], plant_key: str, settings: Any,
                 reference: Any, kinds: tuple[str, ...] = CLOSED_LOOP) -> dict[str, Any]:
    """Each controller of ``kinds`` in closed loop on the SSM ``plant_key`` (noise as
    ``settings``): ``mse_mm2``, ``rmse_mm``, ``max_violation_mm``, ``controller_ms`` (mean),
    ``qp_ms`` (mean), ``calls``, ``fallbacks`` and the warnings of building it."""
    plant_model, meta = load_ssm(store, {"ssm": plant_key})
    out: dict[str, Any] = {}
    for kind in kinds:
        stages = [s for s in CONTROLLERS[kind].model_stages if s != "pod"]
        if not all(s in keys for s in stages):
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            controller = build_controller(kind, store, {s: keys[s] for s in stages}, settings,
                                          reference)
        s = controller.settings
        plant = SSMPlant(plant_model, meta["ee_equilibrium"], s.feedback_dt, s.noise_std,
                         s.seed, robot_digest=meta["robot_digest"], u_min=s.u_min)
        summary = summarize(run_closed_loop(plant, controller, s, reference))
        out[kind] = {"mse_mm2": summary["mse_mm2"], "rmse_mm": math.sqrt(summary["mse_mm2"]),
                     "max_violation_mm": summary["max_violation_mm"],
                     "controller_ms": summary["controller_ms"]["mean"],
                     "qp_ms": summary["qp_ms"]["mean"], "calls": summary["calls"],
                     "fallbacks": summary["fallbacks"],
                     "warnings": sorted({str(w.message) for w in caught})}
    return out


def bench_real(log: RobotLog, store: Any, keys: Mapping[str, str],
               seconds: Mapping[str, float], plant_key: str, settings: Any,
               reference: Any) -> dict[str, Any]:
    """The report of ``softrom bench real`` (module docstring).

    Parameters
    ----------
    log : RobotLog
        The recordings of the build (held out: the config's runs and the plant's decays).
    store : Store or path
        Where the models and the plant are.
    keys : mapping
        ``{stage: key}`` of the built log models.
    seconds : mapping
        ``{stage: s}``: the wall time of each model's stage.
    plant_key : str
        The ``ssm`` artifact fitted on the held-out episodes.
    settings : ControlSettings
        Resolved for the log's robot (input range).
    reference : Reference
        The config's task.

    Returns
    -------
    dict
        ``predict`` (:func:`predict_table`), ``identification_s`` ({stage: s, "total": s,
        "target": s, "meets": bool}), ``closed_loop`` ({kind: ...}, :func:`closed_loops`),
        ``holdout`` (the held-out episodes' names).
    """
    ident = {k: float(seconds[k]) for k in MODELS if k in seconds}
    total = float(sum(ident.values()))
    return {
        "holdout": sorted(log.held_out),
        "predict": predict_table(log, store, keys),
        "identification_s": {**ident, "total": total, "target": IDENTIFICATION_TARGET_S,
                             "meets": total <= IDENTIFICATION_TARGET_S},
        "closed_loop": closed_loops(store, keys, plant_key, settings, reference),
        "task": reference.name,
    }
