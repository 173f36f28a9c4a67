"""Models of a real robot's recordings: prediction, identification time, closed loop
(``softrom bench real``).

The measurement of the ASL Trunk example (``examples/asl_trunk``): its config's models
(``ssm``, ``koopman``, ``arx``) built from the lab's recordings with a second held-out set
besides the config's held-out run, every fourth decay (:func:`plant_holdout`), so that the
plant of the closed loops is a model of data no controller's model saw:

- **prediction**: the table of ``softrom predict`` on the held-out run, computed by the
  same function (:func:`softrom.stages.prediction.prediction_report`): the tip RMSE (mm) of
  every model and of the two baselines (``persistence``; ``arx``: least squares with the
  SSM's delays + input + constant, fitted on the same training episodes) over consecutive
  non-overlapping windows of 0.1, 0.5, 1 s and the whole run, each window started from the
  measured history and driven by the recorded inputs;
- **identification**: the wall time of each model's stage (the recordings are read and
  checked once before, when the config is loaded), their total against the target of 60 s;
- **closed loop**: SSMR, Koopman and ARX on the config's task with the SSM fitted on the
  held-out episodes (the ``ssm`` stage with the config's settings, on the held-out decays
  and runs alone) as the plant: tracking MSE and RMSE (mm), mean controller call (ms).

The build is passed in (:func:`bench_real` takes the built keys, their times and the models
loaded as predictors), so this module does not import the pipeline.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controllers import CONTROLLERS
from softrom.runtime.experiment import build_controller
from softrom.runtime.loader import load_ssm
from softrom.runtime.plant import SSMPlant
from softrom.stages.log import RobotLog
from softrom.stages.prediction import Scored, jsonable, prediction_report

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


def predict_table(log: RobotLog, models: Mapping[str, Scored], arx_delays: int,
                  horizons_s: tuple[float | str, ...] = HORIZONS_S) -> dict[str, Any]:
    """Tip RMSE (mm) of ``models`` and both baselines on the log's held-out runs.

    Parameters
    ----------
    log : RobotLog
        The recordings the models were fitted on (their held-out runs are scored; the
        held-out decays are the plant's and are not predicted).
    models : mapping of str to Scored
        The built models as predictors, by the name the table gives them (``softrom
        predict``'s loaders).
    arx_delays : int
        Delays of the ``arx`` baseline (``ssm.delays``).
    horizons_s : tuple
        Horizons (s) and ``"all"``.

    Returns
    -------
    dict
        :func:`softrom.stages.prediction.prediction_report`: what ``softrom predict``
        prints for the held-out run, number for number.
    """
    held = [e for e in log.runs if log.held(e)]
    if not held:
        raise ValueError("log.holdout: no held-out run to predict")
    return prediction_report(models, log, held, horizons_s, arx_delays)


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


def bench_real(log: RobotLog, models: Mapping[str, Scored], arx_delays: int, store: Any,
               keys: Mapping[str, str], seconds: Mapping[str, float], plant_key: str,
               settings: Any, reference: Any) -> dict[str, Any]:
    """The report of ``softrom bench real`` (module docstring).

    Parameters
    ----------
    log : RobotLog
        The recordings of the build (held out: the config's runs and the plant's decays).
    models : mapping of str to Scored
        The built models as predictors (:func:`predict_table`).
    arx_delays : int
        Delays of the ``arx`` baseline (``ssm.delays``).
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
        ``predict`` (:func:`predict_table`, a diverged model's RMSE ``None``),
        ``identification_s`` ({stage: s, "total": s,
        "target": s, "meets": bool}), ``closed_loop`` ({kind: ...}, :func:`closed_loops`),
        ``holdout`` (the held-out episodes' names).
    """
    ident = {k: float(seconds[k]) for k in MODELS if k in seconds}
    total = float(sum(ident.values()))
    return {
        "holdout": sorted(log.held_out),
        "predict": jsonable(predict_table(log, models, arx_delays)),
        "identification_s": {**ident, "total": total, "target": IDENTIFICATION_TARGET_S,
                             "meets": total <= IDENTIFICATION_TARGET_S},
        "closed_loop": closed_loops(store, keys, plant_key, settings, reference),
        "task": reference.name,
    }
