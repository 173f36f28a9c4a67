"""Stage ``koopman``: the EDMD baseline model.

Lifted state psi(zeta) = every monomial of degree <= ``degree`` of the scaled variables
zeta = [z_k (3), z_{k-1} (3), u_{k-1} (m)], z the end-effector position (mm), each variable
scaled to [-1, 1] over the training data: ``(zeta - scale_center) / scale_half_range``.
With degree 2 and m = 4 that is 66 observables, the first being the constant 1.

The model ``psi_{k+1} = A psi_k + B u_k`` (u in mN, step ``dt``) is fitted by ridge
regression on the snapshots of the simulated runs named by ``runs`` (the paper's: the POD
run), resampled at ``dt`` (the input of a resampled step is the mean of the fine inputs it
spans). The fit is done with scaled inputs and converted to
raw mN, the input offset going into the column of the constant observable, so A and B act
on unscaled u.

From recordings instead (the ``[log]`` table, :mod:`softrom.stages.log`; no FEM, no
``[robot]``): the same fit on the tip trajectories and inputs of the log's training runs,
resampled at ``dt``, with one difference: the lift holds no past input (its exponents of
u_{k-1} are 0, the monomials of [z_k, z_{k-1}] alone). A recorded run's inputs change little
from one model step to the next, so u_k and u_{k-1} are nearly collinear in the data and the
least squares splits their effect arbitrarily: large, opposite one-step gains whose sum is
the true one. An open-loop rollout driven by the recorded (smooth) inputs hides that; an MPC,
whose inputs may jump, acts on the one-step gain, which has the wrong sign on some inputs,
and drives the robot away from its target. The FEM runs' steps and ramps identify the
split, so the paper's lift is kept there. The errors are those on the held-out runs
(``log.holdout``), scored on the windows of ``softrom predict`` (:func:`heldout_errors`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.koopman import KoopmanModel
from softrom.core.monomials import monomial_exponents
from softrom.core.prediction import Episode, KoopmanPredictor, window_starts, windowed_rmse
from softrom.core.schema import Field, Float, Int
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.log import LogStage, log_of, training_log
from softrom.stages.snapshots import rows
from softrom.store import Artifact


def resample(z: np.ndarray, u: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Resample one segment at ``stride`` fine steps.

    Parameters
    ----------
    z : ndarray, shape (L + 1, 3)
        Positions at every fine state.
    u : ndarray, shape (L, m)
        Fine inputs.

    Returns
    -------
    z_c : (n + 1, 3) positions every ``stride`` states;  u_c : (n, m) mean inputs.
    """
    n = u.shape[0] // stride
    return z[: n * stride + 1: stride], u[: n * stride].reshape(n, stride, -1).mean(axis=1)


def _samples(segments: list[tuple[np.ndarray, np.ndarray]]
             ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per segment: zeta_j (n-1, 10) for j >= 1, the input u_j (n-1, m), and zeta_{j+1}."""
    out = []
    for z, u in segments:
        if u.shape[0] < 2:
            continue
        # Row j - 1 is zeta_j = [z_j, z_{j-1}, u_{j-1}] for j = 1..n.
        zeta = np.hstack([z[1:], z[:-1], u])
        out.append((zeta[:-1], u[1:], zeta[1:]))
    return out


def fit_koopman(segments: list[tuple[np.ndarray, np.ndarray]], *, dt: float, degree: int = 2,
                regularization: float = 1e-6, holdout_fraction: float = 0.2,
                horizon: float = 1.0, past_input: bool = True) -> KoopmanModel:
    """Fit the EDMD model and measure its held-out prediction errors.

    Parameters
    ----------
    segments
        Resampled data, per segment ``(z (n + 1, 3) mm, u (n, m) mN)`` at step ``dt``.
    dt
        Model time step, s.
    degree
        Largest monomial degree.
    regularization
        Ridge weight λ on the coefficients (scaled variables), ``koopman.regularization``.
    holdout_fraction
        Share of the samples (the last ones in time) kept out of the fit for the errors.
    horizon
        Open-loop prediction length for the error, s.
    past_input
        The lift's monomials include u_{k-1} (the paper's); ``False``: only those of
        [z_k, z_{k-1}] (module docstring: recordings).

    Returns
    -------
    softrom.runtime.KoopmanModel
        The runtime's model (B on raw tensions, mN); ``errors``: ``one_step_rms_mm``,
        ``one_step_max_mm``, ``open_loop_rms_mm``, ``open_loop_max_mm``,
        ``open_loop_horizon_s`` (``horizon``, or less when no held-out segment is that
        long), ``n_train``, ``n_test``.
    """
    if not 0.0 <= holdout_fraction < 1.0:
        raise StageError("koopman.holdout_fraction", f"must be in [0, 1), got "
                         f"{holdout_fraction!r}")
    if regularization < 0:
        raise StageError("koopman.regularization", f"must be >= 0, got {regularization!r}")
    data = _samples(segments)
    if not data:
        raise StageError("koopman.dt", "no segment has 2 or more resampled steps; lower "
                         "koopman.dt or simulate longer runs")
    X = np.vstack([d[0] for d in data])
    Uin = np.vstack([d[1] for d in data])
    Y = np.vstack([d[2] for d in data])
    n_total = X.shape[0]
    n_test = int(round(holdout_fraction * n_total))
    n_train = n_total - n_test
    m = Uin.shape[1]
    n_vars = X.shape[1]
    lo = np.minimum(X[:n_train].min(axis=0), Y[:n_train].min(axis=0))
    hi = np.maximum(X[:n_train].max(axis=0), Y[:n_train].max(axis=0))
    center = 0.5 * (hi + lo)
    half = 0.5 * (hi - lo)
    const = np.flatnonzero(half <= 1e-12 * np.maximum(1.0, np.abs(center)))
    if const.size:
        raise StageError("koopman", f"variable {int(const[0])} of zeta is constant over the "
                         "training data; the POD run does not excite it (check sample.pod_*)")
    if past_input:
        exps = monomial_exponents(n_vars, degree, min_degree=0)   # row 0: the constant
    else:
        # u_{k-1} stays in zeta (and its scaling in the model) with exponent 0 everywhere.
        exps = monomial_exponents(6, degree, min_degree=0)
        exps = np.hstack([exps, np.zeros((exps.shape[0], m), dtype=exps.dtype)])
    p = exps.shape[0]
    # The lift needs only the observables and the scaling; A and B come from the fit.
    scaling = KoopmanModel(A=np.zeros((p, p)), B=np.zeros((p, m)), exponents=exps,
                           scale_center=center, scale_half_range=half,
                           position_index=np.arange(1, 4), dt=float(dt))
    Psi_x = _lift(scaling, X[:n_train])
    Psi_y = _lift(scaling, Y[:n_train])
    u_center, u_half = center[6:6 + m], half[6:6 + m]
    Us = (Uin[:n_train] - u_center) / u_half
    Phi = np.hstack([Psi_x, Us])                              # (n, p + m)
    if Phi.shape[0] < Phi.shape[1]:
        raise StageError("koopman", f"{Phi.shape[0]} training samples for {Phi.shape[1]} "
                         "unknowns per row; simulate more POD-run samples or lower "
                         "koopman.holdout_fraction")
    sv = np.linalg.svd(Phi, compute_uv=False)
    cond = (sv[0] ** 2 + regularization) / (sv[-1] ** 2 + regularization)
    if not np.isfinite(cond) or cond > 1e12:
        rank = int(np.sum(sv > sv[0] * 1e-10))
        raise StageError("koopman.regularization",
                         f"the EDMD least-squares problem is rank-deficient (numerical rank "
                         f"{rank} of {Phi.shape[1]}, condition {cond:.3g}) with "
                         f"regularization {regularization:g}; raise koopman.regularization "
                         f"or excite the robot more (sample.pod_ramps/pod_steps)")
    G = Phi.T @ Phi + regularization * np.eye(Phi.shape[1])
    AB = np.linalg.solve(G, Phi.T @ Psi_y).T                  # (p, p + m)
    A = AB[:, :p].copy()
    Bs = AB[:, p:]
    B = Bs / u_half
    A[:, 0] -= Bs @ (u_center / u_half)                      # psi[0] == 1
    model = dataclasses.replace(scaling, A=A, B=B)
    model.errors = _errors(model, data, n_train, horizon)
    return model


def _lift(model: KoopmanModel, zeta: np.ndarray) -> np.ndarray:
    """The runtime's lift of stacked zeta = [z_k, z_{k-1}, u_{k-1}], (..., 6 + m) -> (..., p)."""
    return model.lift(zeta[..., :3], zeta[..., 3:6], zeta[..., 6:])


def _errors(model: KoopmanModel, data: list, n_train: int, horizon: float) -> dict[str, float]:
    """One-step and open-loop position errors (mm) on the samples after ``n_train``."""
    steps = max(1, int(round(horizon / model.dt)))
    # Held-out segments shorter than the horizon (short parallel-simulation cuts) give a
    # shorter horizon rather than no number; the horizon used is reported.
    offset, longest = 0, 0
    for X, _, _ in data:
        longest = max(longest, X.shape[0] - max(0, n_train - offset))
        offset += X.shape[0]
    steps = max(1, min(steps, longest))
    C, c = model.position_map()
    one, loop = [], []
    offset = 0
    for X, U, Y in data:
        n = X.shape[0]
        start = max(0, n_train - offset)
        offset += n
        if start >= n:
            continue
        Xs, Us, Ys = X[start:], U[start:], Y[start:]
        psi = _lift(model, Xs)
        pred = psi @ model.A.T + Us @ model.B.T
        one.append(np.linalg.norm(pred @ C.T + c - Ys[:, :3], axis=1))
        for j in range(0, Xs.shape[0] - steps + 1, steps):
            s = _lift(model, Xs[j])
            for i in range(steps):
                s = model.A @ s + model.B @ Us[j + i]
            loop.append(np.linalg.norm(C @ s + c - Ys[j + steps - 1, :3]))
    e1 = np.concatenate(one) if one else np.zeros(0)
    el = np.asarray(loop)
    return {
        "one_step_rms_mm": float(np.sqrt(np.mean(e1**2))) if e1.size else float("nan"),
        "one_step_max_mm": float(e1.max()) if e1.size else float("nan"),
        "open_loop_rms_mm": float(np.sqrt(np.mean(el**2))) if el.size else float("nan"),
        "open_loop_max_mm": float(el.max()) if el.size else float("nan"),
        "open_loop_horizon_s": float(steps * model.dt),
        "n_train": int(n_train),
        "n_test": int(sum(d[0].shape[0] for d in data) - n_train),
    }


def heldout_errors(model: KoopmanModel, runs: list[tuple[np.ndarray, np.ndarray]],
                   horizon: float = 1.0) -> dict[str, float]:
    """Tip errors (mm) of the model on held-out runs, on the windows ``softrom predict`` scores.

    Each run, resampled at the model's step, is an episode; the one-step and the
    ``horizon`` open-loop RMSE are :func:`softrom.core.prediction.windowed_rmse` of
    :class:`softrom.core.prediction.KoopmanPredictor` (consecutive windows from sample 1,
    each started from the measured p_k, p_{k-1}, u_{k-1} and driven by the recorded inputs,
    every predicted sample pooled); the maxima are the largest tip error of a predicted
    sample over the same windows.

    Parameters
    ----------
    model : KoopmanModel
        The fitted model.
    runs : list of (z (n + 1, 3) mm, u (n, m))
        Held-out runs at the model's step (:func:`resample`).
    horizon : float
        Open-loop horizon (s), shortened to the longest run when none is that long.

    Returns
    -------
    dict
        ``one_step_rms_mm``, ``one_step_max_mm``, ``open_loop_rms_mm``, ``open_loop_max_mm``,
        ``open_loop_horizon_s``, ``n_test`` (held-out steps, as ``n_train``); NaN errors
        when no run has the 3 samples a window needs.
    """
    dt = float(model.dt)
    episodes = [Episode(dt * np.arange(z.shape[0]), np.vstack([u, np.zeros((1, u.shape[1]))]),
                        z, kind="run") for z, u in runs if z.shape[0] >= 3]
    # Samples as fit_koopman counts them: steps with a zeta before and after.
    out = {"n_test": int(sum(max(z.shape[0] - 2, 0) for z, _ in runs))}
    nan = float("nan")
    if not episodes:
        return out | {"one_step_rms_mm": nan, "one_step_max_mm": nan, "open_loop_rms_mm": nan,
                      "open_loop_max_mm": nan, "open_loop_horizon_s": float(horizon)}
    predictor = KoopmanPredictor(model)
    steps = min(max(1, int(round(horizon / dt))), max(ep.n_samples - 2 for ep in episodes))
    for name, H in (("one_step", 1), ("open_loop", steps)):
        out[f"{name}_rms_mm"] = next(iter(windowed_rmse(predictor.predict, episodes, [H * dt],
                                                        dt, predictor.delays).values()))
        worst = 0.0
        for ep in episodes:
            k = window_starts(ep.n_samples, predictor.delays, H)
            if k.size:
                history = k[:, None] + np.arange(-predictor.delays, 1)
                ahead = k[:, None] + np.arange(H)
                pred = predictor.predict(ep.y[history], ep.u[ahead], ep.u[history[:, :-1]])
                worst = max(worst, float(np.max(np.linalg.norm(pred - ep.y[ahead + 1],
                                                               axis=-1))))
        out[f"{name}_max_mm"] = worst
    out["open_loop_horizon_s"] = float(steps * dt)
    return out


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "degree": Int(2, ge=1, le=4, help="largest monomial degree of the lifted state"),
    "dt": Float(0.05, gt=0, unit="s", help="sampling time of the lifted linear model"),
    "regularization": Float(1e-6, ge=0, unit="1", help="ridge weight of the least-squares fit"),
    "holdout_fraction": Float(0.2, ge=0, lt=1, unit="1",
                              help="share of the data kept out of the fit to report its error"),
    "runs": Field("list", ["pod"], item="str", choices=("pod", "tpwl"), min_length=1,
                  help="simulated runs fitted on, in this order (the held-out share is the "
                       "end of the last); the paper's: the POD run. A robot with many inputs "
                       "has many observables and needs the TPWL run's samples too"),
}
OUTPUTS = CONTRACTS["koopman"]


def _stride(model_dt: float, data_dt: float, source: str) -> int:
    stride = model_dt / data_dt
    if abs(stride - round(stride)) > 1e-6 or round(stride) < 1:
        raise StageError("koopman.dt", f"must be a whole multiple of the {source} "
                         f"{data_dt:g} s, got {model_dt:g}")
    return int(round(stride))


def _log_reads(tables: dict) -> str | None:
    """Recordings that cannot give the model are a config error, before anything runs."""
    if "log" not in tables:
        return None
    log, problem = training_log(tables, "koopman")
    if problem:
        return problem
    try:
        _stride(tables["koopman"]["dt"], log.dt, "log's sample interval (1 / log.rate_hz)")
    except StageError as exc:
        return str(exc)
    return None


def run_segments(z: Any, runs: list[str], end_effector: int, stride: int
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The end effector's trajectory and inputs of every segment of ``runs``, resampled.

    Parameters
    ----------
    z : zarr.Group
        The ``simulate`` artifact's group (``<run>/q``, ``<run>/u``, ``<run>/state_offset``).
    runs : list of str
        ``"pod"`` and/or ``"tpwl"``, in the order their segments are returned.
    end_effector : int
        Node index.
    stride : int
        FEM steps per model step.

    Returns
    -------
    list of (ndarray (n + 1, 3) mm, ndarray (n, m) mN)
        Per segment, as :func:`resample` returns it.
    """
    segments = []
    ee = int(end_effector)
    for name in runs:
        pos = np.vstack([block[:, 3 * ee:3 * ee + 3] for block in rows(z[f"{name}/q"])])
        u = np.asarray(z[f"{name}/u"][...])
        offsets = np.asarray(z[f"{name}/state_offset"][...])
        step0 = 0
        for s in range(offsets.size - 1):
            zs = pos[offsets[s]:offsets[s + 1]]
            us = u[step0:step0 + zs.shape[0] - 1]
            step0 += zs.shape[0] - 1
            segments.append(resample(zs, us, stride))
    return segments


def run(ctx: StageContext) -> None:
    """Fit the lifted model on the end-effector trajectories of ``koopman.runs``."""
    p = ctx.params["koopman"]
    robot = ctx.config.robot
    stride = _stride(p["dt"], float(robot.dt), "FEM step")
    segments = run_segments(ctx.inputs["simulate"].zarr(), list(p["runs"]),
                            int(robot.end_effector), stride)
    _fit_and_write(ctx, segments, p["holdout_fraction"])
    ctx.attrs["robot_digest"] = robot.digest


def run_from_log(ctx: StageContext) -> None:
    """Fit the lifted model on the log's training runs; its errors on the held-out runs."""
    p = ctx.params["koopman"]
    log = log_of(ctx.config)
    stride = _stride(p["dt"], log.dt, "log's sample interval (1 / log.rate_hz)")
    train, held = log.split("runs")
    segments = [resample(e.tip, e.u[:-1], stride) for e in train]
    model = _fit_and_write(ctx, segments, holdout_fraction=0.0,
                           input_unit="the log's input unit", past_input=False)
    model.errors = heldout_errors(model, [resample(e.tip, e.u[:-1], stride) for e in held])
    model.errors["n_train"] = int(sum(d[0].shape[0] for d in _samples(segments)))
    _record_errors(ctx, model)
    ctx.info["episodes"] = log.manifest()
    ctx.attrs.update(robot_digest=f"log:{log.digest}", inputs=list(log.input_names))


def _fit_and_write(ctx: StageContext, segments: list[tuple[np.ndarray, np.ndarray]],
                   holdout_fraction: float, input_unit: str = "mN",
                   past_input: bool = True) -> KoopmanModel:
    p = ctx.params["koopman"]
    model = fit_koopman(segments, dt=p["dt"], degree=p["degree"],
                        regularization=p["regularization"], holdout_fraction=holdout_fraction,
                        past_input=past_input)
    ctx.write("A", model.A, units="1")
    ctx.write("B", model.B, units=f"1/{input_unit}")
    ctx.write("exponents", model.exponents, units="1")
    ctx.write("scale_center", model.scale_center, units=f"mm, {input_unit}")
    ctx.write("scale_half_range", model.scale_half_range, units=f"mm, {input_unit}")
    ctx.write("position_index", model.position_index, units="1")
    ctx.attrs["dt"] = ctx.info["dt"] = float(p["dt"])
    _record_errors(ctx, model)
    return model


def _record_errors(ctx: StageContext, model: KoopmanModel) -> None:
    for k, v in model.errors.items():
        ctx.attrs[k] = v
    ctx.info.update(model.errors)


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    step_ms = 1000 * float(art.manifest["parameters"]["koopman"]["dt"])
    return (f"held-out one-step ({step_ms:g} ms) RMS "
            f"{i.get('one_step_rms_mm', float('nan')):.3g} mm, "
            f"{i.get('open_loop_horizon_s', 1.0):g} s open-loop RMS "
            f"{i.get('open_loop_rms_mm', float('nan')):.3g} mm")


STAGE = Stage("koopman", run, inputs=("simulate",), table=TABLE, outputs=OUTPUTS, uses=("robot",),
              checks=(_log_reads,), summary=summary, description="EDMD baseline model")

LOG_STAGE = LogStage("koopman", run_from_log, table=TABLE, outputs=OUTPUTS, fem_only=("runs",),
                     checks=(_log_reads,), summary=summary,
                     description="EDMD baseline model, from the [log] recordings")
