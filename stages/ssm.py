"""Stage ``ssm``: the spectral-submanifold model of the end effector (SSMR).

Observable: the end effector's position minus its equilibrium with ``delays`` delays,
y_k = [p_{k−d}; …; p_k] (newest last). Chart, manifold and flow are fitted on the
``decay`` artifact's free decays, the input term on the ``simulate`` artifact's controlled
run (``ssm.controlled``: the POD or the TPWL input run), so no FEM step is simulated twice.
The numerics are :func:`softrom.core.ssm.fit_ssm`; the held-out errors are stored with the
model.

From recordings instead (the ``[log]`` table, :mod:`softrom.stages.log`; no FEM, no
``[robot]``): the decays are the log's decay episodes, each relative to its own rest position,
the controlled data its runs relative to the equilibrium (the mean rest position), the
held-out episodes (``log.holdout``) are kept out of the fit and give the reported errors,
and the model is fitted for the log's robot (the episodes' digest) and inputs (its columns).
For measured data ``ssm.flow = "steps"`` fits the linear flow step by step on the runs and
the decays (:func:`softrom.core.ssm.fit_ssm`) instead of from the decays' difference
quotients; with ``ssm.release_weight`` each decay whose row 0 holds the input it was
released from also counts as a steady state of that input.
"""

from __future__ import annotations

import time

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Float, Int, Str
from softrom.core.ssm import SSMDiverged, SSMModel, _heldout, fit_ssm
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.log import LogStage, RobotLog, log_of, training_log
from softrom.stages.snapshots import rows
from softrom.store import Artifact

__all__ = ["controlled_segments", "fit_log", "log_training", "STAGE", "LOG_STAGE"]


def controlled_segments(z: object, run: str, end_effector: int, ee_eq: np.ndarray
                        ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(positions (T_s, 3) minus the equilibrium, inputs (T_s − 1, m)) of every segment of a
    simulated run, read chunk by chunk (only the end effector's columns are kept)."""
    cols = slice(3 * end_effector, 3 * end_effector + 3)
    pos = np.vstack([block[:, cols] for block in rows(z[f"{run}/q"])]) - ee_eq
    u = np.asarray(z[f"{run}/u"][...])
    offsets = np.asarray(z[f"{run}/state_offset"][...])
    out, step0 = [], 0
    for s in range(offsets.size - 1):
        p = pos[offsets[s]:offsets[s + 1]]
        out.append((p, u[step0:step0 + p.shape[0] - 1]))
        step0 += p.shape[0] - 1
    return out


TABLE = {
    "dim": Int(6, ge=2, help="SSM dimension (2 per oscillatory mode)"),
    "order": Int(1, ge=1, le=5,
                 help="polynomial order of the manifold and of the flow; higher orders need "
                      "decays that cover the whole operating range, or the fit diverges on "
                      "the held-out controlled data (reported as an error)"),
    "delays": Int(4, ge=0, help="past samples d of the end effector in the observable, which "
                                "stacks d + 1 samples, newest last (0: the position alone)"),
    "ridge_manifold": Float(0.0, ge=0, unit="1", help="ridge weight of the manifold fit"),
    "ridge_flow": Float(0.0, ge=0, unit="1", help="ridge weight of the reduced-flow fit"),
    "ridge_input": Float(0.0, ge=0, unit="1", help="ridge weight of the input-matrix fit"),
    "fd_order": Int(4, ge=4, le=6, help="order of the central differences of the flow fit "
                                        "(4 or 6)"),
    "cut_start": Float(0.1, ge=0, unit="s",
                       help="time dropped at the start of each decay (fast modes)"),
    "cut_end": Float(None, optional=True, gt=0, unit="s",
                     help="time after the release beyond which decays are not used"),
    "holdout_fraction": Float(0.2, gt=0, lt=1, unit="1",
                              help="share of the decays and of the controlled data held out "
                                   "to report the model's errors"),
    "controlled": Str("pod", choices=("pod", "tpwl"),
                      help="simulated input run the input term is fitted on"),
    "flow": Str("decays", choices=("decays", "steps"),
                help="how the reduced dynamics are fitted: 'decays' (the flow from the decays' "
                     "difference quotients, the input term on the controlled data) or 'steps' "
                     "(order 1: flow, input term and rest together from one-step least squares "
                     "on the controlled data and the weighted decays; for measured data)"),
    "decay_weight": Float(1.0, ge=0, unit="1",
                          help="with flow = 'steps': weight of a decay step against a "
                               "controlled one"),
    "release_weight": Float(0.0, ge=0, unit="1",
                            help="with flow = 'steps', for a [log]'s decays released from a "
                                 "recorded input (row 0): weight of each decay's first sample "
                                 "as a steady state of that input, against a controlled step "
                                 "(0: not used)"),
}
OUTPUTS = CONTRACTS["ssm"]


def _even_fd(tables: dict) -> str | None:
    if tables["ssm"]["fd_order"] % 2:
        return f"ssm.fd_order: must be 4 or 6, got {tables['ssm']['fd_order']}"
    return None


def _linear_steps(tables: dict) -> str | None:
    t = tables["ssm"]
    if t["flow"] == "steps" and t["order"] != 1:
        return f"ssm.order: flow = 'steps' fits a linear flow, so order must be 1, got {t['order']}"
    return None


def _releases_apply(tables: dict) -> str | None:
    t = tables["ssm"]
    if t["release_weight"] > 0 and (t["flow"] != "steps" or "log" not in tables):
        return (f"ssm.release_weight: the releases are the recorded inputs of a [log]'s decays, "
                f"fitted as steps: set it with a [log] table and flow = 'steps', or to 0 "
                f"(got {t['release_weight']:g} with flow = '{t['flow']}'"
                f"{'' if 'log' in tables else ' and no [log]'})")
    return None


def _log_fits(tables: dict) -> str | None:
    """Recordings that cannot give the model are a config error, before anything runs."""
    if "log" not in tables or not tables["log"]["decays"]:
        return None                # no [log], or decays = []: no SSMR is built from the log
    log, problem = training_log(tables, "the SSM's input term")
    if problem:
        return problem
    if not log.decays:
        return ("log.decays: no decay (the patterns match no file, or every decay was dropped): "
                "SSMR (stage ssm) is fitted on free decays; record some, or set log.decays = "
                "[] to build koopman and arx from the runs alone")
    t = tables["ssm"]
    cut = int(round(t["cut_start"] * tables["log"]["rate_hz"]))
    need = t["delays"] + t["fd_order"] + 1
    for e in log.decays:
        if e.tip.shape[0] - cut < need:
            return (f"log.decays: {e.name}: lines {e.lines[0]}–{e.lines[1]}: the release has "
                    f"{max(e.tip.shape[0] - cut, 0)} samples after ssm.cut_start = "
                    f"{t['cut_start']:g} s; the fit needs at least ssm.delays + ssm.fd_order + "
                    f"1 = {need}: record longer releases or lower ssm.delays")
    return None


def run(ctx: StageContext) -> None:
    """Fit the SSM on the FEM's decays and controlled run, and store it."""
    robot = ctx.config.robot
    with ctx.inputs["decay"].h5() as f:
        decays = list(f["ee"][()])
        ee_eq = f["ee_equilibrium"][()]
    controlled = controlled_segments(ctx.inputs["simulate"].zarr(),
                                     ctx.params["ssm"]["controlled"],
                                     int(robot.end_effector), ee_eq)
    model = _fit(ctx, decays, controlled, float(robot.dt),
                 ctx.params["ssm"]["holdout_fraction"])
    _write(ctx, model, decays, controlled, float(robot.dt), ee_eq, robot_digest=robot.digest,
           end_effector=int(robot.end_effector), inputs=[i.name for i in robot.inputs])


def log_training(log: RobotLog) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]],
                                          list[np.ndarray | None]]:
    """What the SSM is fitted on of a log's training episodes.

    Returns
    -------
    decays : list of ndarray, shape (T_i, 3)
        Each training decay's tip relative to its own rest (mm).
    controlled : list of (ndarray (T_i, 3), ndarray (T_i - 1, m))
        Each training run's tip relative to the equilibrium (mm) and its inputs.
    releases : list of (ndarray, shape (m,)) or None
        Per decay, the input it was released from (its row 0), None for one pushed by hand.
    """
    train_dec, train_runs = log.split("decays")[0], log.split("runs")[0]
    decays = [e.tip - e.rest for e in train_dec]
    controlled = [(e.tip - log.equilibrium, e.u[:-1]) for e in train_runs]
    releases = [e.u[0] if np.any(e.u[0] != 0) else None for e in train_dec]
    return decays, controlled, releases


def fit_log(log: RobotLog, table: dict) -> SSMModel:
    """The stage's SSM of a log's training episodes (:func:`log_training`), ``table`` a
    complete ``[ssm]`` table; nothing is held out inside the fit."""
    decays, controlled, releases = log_training(log)
    return _fit_table(table, decays, controlled, log.dt, 0.0, releases)


def run_from_log(ctx: StageContext) -> None:
    """Fit the SSM on the log's decays and runs, report it on the held-out episodes."""
    log = log_of(ctx.config)
    ee_eq = log.equilibrium
    held_dec, held_runs = log.split("decays")[1], log.split("runs")[1]
    decays, controlled, releases = log_training(log)
    model = _fit(ctx, decays, controlled, log.dt, holdout_fraction=0.0, releases=releases)
    m = len(log.input_names)
    try:
        model.errors.update(_heldout(model, [(e.tip - ee_eq, e.u[:-1]) for e in held_runs],
                                     "controlled", ""))
        model.errors.update(_heldout(model, [(e.tip - e.rest, np.zeros((e.tip.shape[0] - 1, m)))
                                             for e in held_dec], "decays", "decay_"))
    except SSMDiverged as exc:
        raise StageError("ssm.ridge_flow", f"the fitted model diverges on the held-out episodes "
                         f"({', '.join(sorted(log.held_out))}): {exc}; raise ssm.ridge_flow or "
                         f"lower ssm.order") from exc
    model.errors["n_test"] = int(sum(e.tip.shape[0] for e in (*held_dec, *held_runs)))
    model.errors["n_test_decays"] = len(held_dec)
    ctx.info["episodes"] = log.manifest()
    ctx.info["rest_spread_mm"] = round(log.rest_spread, 6)
    _write(ctx, model, decays, controlled, log.dt, ee_eq, robot_digest=f"log:{log.digest}",
           end_effector=-1, inputs=list(log.input_names), input_unit="the log's input unit")


def _fit(ctx: StageContext, decays: list[np.ndarray],
         controlled: list[tuple[np.ndarray, np.ndarray]], dt: float,
         holdout_fraction: float, releases: list[np.ndarray | None] | None = None
         ) -> SSMModel:
    started = time.perf_counter()
    try:
        model = _fit_table(ctx.params["ssm"], decays, controlled, dt, holdout_fraction,
                           releases)
    except SSMDiverged as exc:
        raise StageError("ssm.ridge_flow", f"the fitted model diverges on held-out data: "
                         f"{exc}; raise ssm.ridge_flow or lower ssm.order") from exc
    except ValueError as exc:
        raise StageError("ssm", str(exc)) from exc
    ctx.info["fit_s"] = round(time.perf_counter() - started, 3)
    return model


def _fit_table(p: dict, decays: list[np.ndarray],
               controlled: list[tuple[np.ndarray, np.ndarray]], dt: float,
               holdout_fraction: float, releases: list[np.ndarray | None] | None
               ) -> SSMModel:
    """:func:`softrom.core.ssm.fit_ssm` with the keys of an ``[ssm]`` table."""
    return fit_ssm(decays, controlled, dt=dt, dim=p["dim"], order=p["order"],
                   delays=p["delays"], ridge_manifold=p["ridge_manifold"],
                   ridge_flow=p["ridge_flow"], ridge_input=p["ridge_input"],
                   fd_order=p["fd_order"], cut_start=p["cut_start"], cut_end=p["cut_end"],
                   holdout_fraction=holdout_fraction, flow=p["flow"],
                   decay_weight=p["decay_weight"], releases=releases,
                   release_weight=p["release_weight"])


def _write(ctx: StageContext, model: SSMModel, decays: list[np.ndarray],
           controlled: list[tuple[np.ndarray, np.ndarray]], dt: float, ee_eq: np.ndarray, *,
           robot_digest: str, end_effector: int, inputs: list[str],
           input_unit: str = "mN") -> None:
    ctx.write("V", model.V, units="1")
    ctx.write("W", model.W, units="mm")
    ctx.write("R", model.R, units="1/s")
    ctx.write("B", model.B, units=f"1/(s {input_unit})")
    ctx.write("exponents", model.exponents, units="1")
    ctx.write("y_eq", model.y_eq, units="mm")
    ctx.write("ee_equilibrium", ee_eq, units="mm")
    seen = np.vstack([*decays, *(p for p, _ in controlled)]) + ee_eq
    ctx.write("ee_range", np.stack([seen.min(axis=0), seen.max(axis=0)]), units="mm")
    eig = np.asarray(model.errors.get("eigenvalues", []), dtype=float).reshape(-1, 2)
    ctx.write("eigenvalues", eig, units="1/s")
    ctx.attrs.update(dt=dt, delays=int(model.delays), n_out=int(model.n_out),
                     state_bound=float(model.state_bound), robot_digest=robot_digest,
                     end_effector=end_effector, inputs=inputs)
    scalars = {k: v for k, v in model.errors.items() if isinstance(v, int | float)}
    ctx.attrs.update(scalars)
    ctx.info.update(scalars, dt=dt)


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    with art.h5() as f:
        step_ms = 1000 * float(f.attrs["dt"])
    line = (f"held-out one-step ({step_ms:g} ms) RMS {i.get('one_step_rms_mm', float('nan')):.3g}"
            f" mm, "
            f"1 s open-loop RMS {i.get('open_loop_1s_rms_mm', float('nan')):.3g} mm")
    if "rest_spread_mm" in i:       # fitted on recordings: the hysteresis the model ignores
        line += (f"; the rests of its {i.get('n_train_decays', 0) + i.get('n_test_decays', 0)} "
                 f"decays spread {i['rest_spread_mm']:.3g} mm")
    return line


STAGE = Stage("ssm", run, inputs=("decay", "simulate"), table=TABLE, outputs=OUTPUTS,
              uses=("robot",), checks=(_even_fd, _linear_steps, _releases_apply, _log_fits),
              summary=summary,
              description="spectral-submanifold model of the end effector (SSMR)")

LOG_STAGE = LogStage("ssm", run_from_log, table=TABLE, outputs=OUTPUTS, fem_only=("controlled",),
                     checks=(_even_fd, _linear_steps, _releases_apply, _log_fits), summary=summary,
                     description="spectral-submanifold model of the tip, from the [log] "
                                 "recordings")
