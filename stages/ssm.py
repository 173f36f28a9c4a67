"""Stage ``ssm``: the spectral-submanifold model of the end effector (SSMR).

Observable: the end effector's position minus its equilibrium with ``delays`` delays,
y_k = [p_{k−d}; …; p_k] (newest last). Chart, manifold and flow are fitted on the
``decay`` artifact's free decays, the input term on the ``simulate`` artifact's controlled
run (``ssm.controlled``: the POD or the TPWL input run), so no FEM step is simulated twice.
The numerics are :func:`softrom.core.ssm.fit_ssm`; the held-out errors are stored with the
model.

From a measured log instead (``ssm.log``, :mod:`softrom.stages.log`; no FEM, no
``[robot]``): the decays are the log's releases, the controlled data the whole log, the
equilibrium the log's rest position, and the model is fitted for the log's robot (its
digest) and inputs (its column names).
"""

from __future__ import annotations

import time

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Float, Int, PathField, Str
from softrom.core.ssm import SSMDiverged, fit_ssm
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.log import LogError, read_log
from softrom.stages.snapshots import rows
from softrom.store import Artifact

__all__ = ["controlled_segments", "STAGE", "LOG_STAGE"]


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
    "delays": Int(4, ge=0, help="delays of the end-effector observable (newest last)"),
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
    "log": PathField(optional=True,
                     help="a measured robot log (CSV: t in s, x, y, z in mm, one column per "
                          "input) to fit the model on instead of FEM data; needs no [robot]"),
}
OUTPUTS = CONTRACTS["ssm"]


def _even_fd(tables: dict) -> str | None:
    if tables["ssm"]["fd_order"] % 2:
        return f"ssm.fd_order: must be 4 or 6, got {tables['ssm']['fd_order']}"
    return None


def _log_fits(tables: dict) -> str | None:
    """A log that cannot give the model is a config error, before anything runs."""
    t = tables["ssm"]
    if t["log"] is None:
        return None
    try:
        log = read_log(t["log"])
        ranges = log.decays()
        log.equilibrium()
    except LogError as exc:
        return f"ssm.log: {exc}"
    cut = int(round(t["cut_start"] / log.dt))
    longest = max(stop - start for start, stop in ranges) - cut
    need = t["delays"] + t["fd_order"] + 1
    if longest < need:
        return (f"ssm.log: {log.path.name}: the longest release has {max(longest, 0)} samples "
                f"after ssm.cut_start = {t['cut_start']:g} s; the fit needs at least "
                f"ssm.delays + ssm.fd_order + 1 = {need}: record longer releases")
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
    _fit_and_write(ctx, decays, controlled, float(robot.dt), ee_eq,
                   robot_digest=robot.digest, end_effector=int(robot.end_effector),
                   inputs=[i.name for i in robot.inputs])


def run_from_log(ctx: StageContext) -> None:
    """Fit the SSM on a measured log's releases and its whole trajectory, and store it."""
    try:
        log = read_log(ctx.config.tables["ssm"]["log"])
        ee_eq = log.equilibrium()
    except LogError as exc:
        raise StageError("ssm.log", str(exc)) from exc
    p = log.p - ee_eq
    decays = [p[start:stop] for start, stop in log.decays()]
    controlled = [(p, log.u[:-1])]
    ctx.info["log_rows"] = int(log.t.size)
    ctx.info["log_decays"] = len(decays)
    _fit_and_write(ctx, decays, controlled, log.dt, ee_eq, robot_digest=f"log:{log.digest}",
                   end_effector=-1, inputs=list(log.input_names),
                   input_unit="the log's input unit")


def _fit_and_write(ctx: StageContext, decays: list[np.ndarray],
                   controlled: list[tuple[np.ndarray, np.ndarray]], dt: float,
                   ee_eq: np.ndarray, *, robot_digest: str, end_effector: int,
                   inputs: list[str], input_unit: str = "mN") -> None:
    p = ctx.params["ssm"]
    started = time.perf_counter()
    try:
        model = fit_ssm(decays, controlled, dt=dt, dim=p["dim"], order=p["order"],
                        delays=p["delays"], ridge_manifold=p["ridge_manifold"],
                        ridge_flow=p["ridge_flow"], ridge_input=p["ridge_input"],
                        fd_order=p["fd_order"], cut_start=p["cut_start"],
                        cut_end=p["cut_end"], holdout_fraction=p["holdout_fraction"])
    except SSMDiverged as exc:
        raise StageError("ssm.ridge_flow", f"the fitted model diverges on held-out data: "
                         f"{exc}; raise ssm.ridge_flow or lower ssm.order") from exc
    except ValueError as exc:
        raise StageError("ssm", str(exc)) from exc
    ctx.info["fit_s"] = round(time.perf_counter() - started, 3)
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
    ctx.info.update(scalars)


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"held-out one-step RMS {i.get('one_step_rms_mm', float('nan')):.3g} mm, "
            f"1 s open-loop RMS {i.get('open_loop_1s_rms_mm', float('nan')):.3g} mm")


STAGE = Stage("ssm", run, inputs=("decay", "simulate"), table=TABLE, outputs=OUTPUTS,
              uses=("robot",), checks=(_even_fd, _log_fits), summary=summary,
              description="spectral-submanifold model of the end effector (SSMR)")

LOG_STAGE = Stage("ssm", run_from_log, table=TABLE, outputs=OUTPUTS, checks=(_even_fd, _log_fits),
                  summary=summary,
                  description="spectral-submanifold model of the tip, from a measured log")
