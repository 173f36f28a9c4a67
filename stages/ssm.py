"""Stage ``ssm``: the spectral-submanifold model of the end effector (SSMR).

Observable: the end effector's position minus its equilibrium with ``delays`` delays,
y_k = [p_{k−d}; …; p_k] (newest last). Chart, manifold and flow are fitted on the
``decay`` artifact's free decays, the input term on the ``simulate`` artifact's controlled
run (``ssm.controlled``: the POD or the TPWL input run), so no FEM step is simulated twice.
The numerics are :func:`softrom.core.ssm.fit_ssm`; the held-out errors are stored with the
model.
"""

from __future__ import annotations

import time

import numpy as np
from softrom.core.schema import Float, Int, Str
from softrom.core.ssm import SSMDiverged, fit_ssm
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.snapshots import rows
from softrom.store import Artifact

__all__ = ["controlled_segments", "STAGE"]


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
}


def _even_fd(tables: dict) -> str | None:
    if tables["ssm"]["fd_order"] % 2:
        return f"ssm.fd_order: must be 4 or 6, got {tables['ssm']['fd_order']}"
    return None


def run(ctx: StageContext) -> None:
    """Fit the SSM and store it with its held-out errors."""
    p = ctx.params["ssm"]
    robot = ctx.config.robot
    dt = float(robot.dt)
    with ctx.inputs["decay"].h5() as f:
        decays = list(f["ee"][()])
        ee_eq = f["ee_equilibrium"][()]
    controlled = controlled_segments(ctx.inputs["simulate"].zarr(), p["controlled"],
                                     int(robot.end_effector), ee_eq)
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
    n_y = model.V.shape[0]
    ctx.write("V", model.V, units="1", description="chart: x = V^T (y - y_eq) (n_y, r)")
    ctx.write("W", model.W, units="mm", description="manifold: y = y_eq + W phi(x) (n_y, p)")
    ctx.write("R", model.R, units="1/s", description="reduced flow: x' = R phi(x) + B u (r, p)")
    ctx.write("B", model.B, units="1/(s mN)", description="input matrix (r, m), u in mN")
    ctx.write("exponents", model.exponents, units="1",
              description="monomial exponents of phi over the r coordinates (p, r)")
    ctx.write("y_eq", model.y_eq, units="mm",
              description=f"observable at the equilibrium ({n_y},): zeros, positions are "
                          f"relative to ee_equilibrium")
    ctx.write("ee_equilibrium", ee_eq, units="mm",
              description="end-effector position at the unactuated equilibrium (3,)")
    seen = np.vstack([*decays, *(p for p, _ in controlled)]) + ee_eq
    ctx.write("ee_range", np.stack([seen.min(axis=0), seen.max(axis=0)]), units="mm",
              description="lowest and highest end-effector position in the data (2, 3): "
                          "the polynomial model extrapolates badly beyond it")
    eig = np.asarray(model.errors.get("eigenvalues", []), dtype=float).reshape(-1, 2)
    ctx.write("eigenvalues", eig, units="1/s",
              description="eigenvalues [re, im] of the linear part of the flow (r, 2)")
    ctx.attrs.update(dt=dt, delays=int(model.delays), n_out=int(model.n_out),
                     state_bound=float(model.state_bound), robot_digest=robot.digest,
                     end_effector=int(robot.end_effector),
                     inputs=[c.name for c in robot.cables])
    scalars = {k: v for k, v in model.errors.items() if isinstance(v, int | float)}
    ctx.attrs.update(scalars)
    ctx.info.update(scalars)


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"held-out one-step RMS {i.get('one_step_rms_mm', float('nan')):.3g} mm, "
            f"1 s open-loop RMS {i.get('open_loop_1s_rms_mm', float('nan')):.3g} mm")


STAGE = Stage("ssm", run, inputs=("decay", "simulate"), table=TABLE, uses=("robot",),
              checks=(_even_fd,), summary=summary,
              description="spectral-submanifold model of the end effector (SSMR)")
