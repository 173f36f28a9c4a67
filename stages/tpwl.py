"""Stage ``tpwl``: piecewise-affine reduced model by TPWL point selection.

Reduced model at linearisation point i (docs/fem.md), state x = [v; q]:

    A_i = [[-M^{-1} D_i, -M^{-1} K_i], [I, 0]],   B_i = [[M^{-1} H_i], [0]],
    d_i = [M^{-1} (F_i + K_i q_i); 0]

with F_i = U^T f(q_i^f), K_i = U^T K(q_i^f) U, D_i = U^T D U, H_i = U^T H(q_i^f),
M = U^T M U, evaluated at the stored full-order state of the point: the FEM trajectory is
deterministic, so nothing is re-simulated and no dense full-order matrix is formed.

Selection walks the TPWL run once. At each step k it predicts the projected state x_k from
x_{k-1} with the current PWA model (nearest point in the W-norm, ZOH at the run's time
step) and adds a point when ``W_q |q_k - q_hat_k| + W_v |v_k - v_hat_k| > threshold``.
Variant ``"code"`` (the paper's code) adds the state where the prediction ended (k) and
skips steps whose previous input is exactly zero; ``"text"`` (the paper's Algorithm 1)
adds the state where it started (k - 1). The first state of the run is always a point.

Memory: the run's snapshots are read one Zarr chunk at a time, to project them (the
(n_states, 2r) reduced states are kept) and to fetch the full-order state of each new
point (one decompressed chunk of ``q`` and of ``v`` is kept); nothing of size
n_states x 3N is formed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Float, Str
from softrom.core.zoh import zoh
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.simulate import make_fem
from softrom.stages.snapshots import RowReader, project_run
from softrom.store import Artifact


@dataclass(frozen=True)
class ReducedPoint:
    """The reduced model at one linearisation point (shapes for basis size r, m cables).

    Attributes
    ----------
    x : (2r,) point [v; q].  F : (r,) mN.  K, D, M : (r, r).  H : (r, m).
    A_c : (2r, 2r) 1/s.  B_c : (2r, m).  d_c : (2r,).
    """

    x: np.ndarray
    F: np.ndarray
    K: np.ndarray
    D: np.ndarray
    M: np.ndarray
    H: np.ndarray
    A_c: np.ndarray
    B_c: np.ndarray
    d_c: np.ndarray


def reduce_linearization(lin: Any, basis: np.ndarray, q_full: np.ndarray, v_full: np.ndarray,
                         q_ref: np.ndarray) -> ReducedPoint:
    """Project one FEM linearisation onto the basis.

    Parameters
    ----------
    lin
        ``softrom.fem.Linearization`` at ``q_full``: f (3N,), K, D, M sparse (3N, 3N),
        H (3N, m).
    basis : ndarray, shape (3N, r)
    q_full, v_full : ndarray, shape (3N,)
        The full-order state of the point, mm and mm/s.
    q_ref : ndarray, shape (3N,)

    Returns
    -------
    ReducedPoint
    """
    U = basis
    r = U.shape[1]
    m = np.asarray(lin.H).shape[1]
    # One projection of every column, U^T [K U, D U, M U, H, f, q - q_ref, v], by einsum:
    # threaded BLAS on this transposed tall-skinny product was measured 5-50x slower on a
    # busy 2-core machine (thread synchronisation), einsum's cost does not depend on load.
    X = np.column_stack([lin.K @ U, lin.D @ U, lin.M @ U, np.asarray(lin.H),
                         np.asarray(lin.f), q_full - q_ref, v_full])
    P = np.einsum("ij,ik->jk", U, X)
    K, D, M = P[:, :r], P[:, r:2 * r], P[:, 2 * r:3 * r]
    H = P[:, 3 * r:3 * r + m]
    F, q, v = P[:, 3 * r + m], P[:, 3 * r + m + 1], P[:, 3 * r + m + 2]
    A, B, d = continuous_model(F, K, D, M, H, q)
    return ReducedPoint(x=np.concatenate([v, q]), F=F, K=K, D=D, M=M, H=H, A_c=A, B_c=B,
                        d_c=d)


def continuous_model(F: np.ndarray, K: np.ndarray, D: np.ndarray, M: np.ndarray,
                     H: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                            np.ndarray]:
    """Affine model x' = A x + B u + d from reduced F, K, D, M, H at reduced position q.

    Returns
    -------
    A : (2r, 2r), B : (2r, m), d : (2r,)
    """
    r = K.shape[0]
    m = H.shape[1]
    Minv_D, Minv_K, Minv_H, Minv_F = np.split(
        np.linalg.solve(M, np.column_stack([D, K, H, F + K @ q])), [r, 2 * r, 2 * r + m], axis=1)
    A = np.zeros((2 * r, 2 * r))
    A[:r, :r] = -Minv_D
    A[:r, r:] = -Minv_K
    A[r:, :r] = np.eye(r)
    B = np.zeros((2 * r, m))
    B[:r] = Minv_H
    d = np.zeros(2 * r)
    d[:r] = Minv_F[:, 0]
    return A, B, d


@dataclass
class Selection:
    """Result of the point selection.

    Attributes
    ----------
    states : ndarray of int64, shape (N,)
        Index (into the run's stored states) of every point, in the order added.
    points : list of ReducedPoint
    errors : ndarray, shape (n_tested,)
        One-step error of every tested step, at the time it was tested.
    n_skipped : int
        Steps not tested (zero previous input with ``variant="code"``).
    trigger_steps : ndarray of int64, shape (N,)
        The step whose failed prediction added each point (-1 for the first point).
    """

    states: np.ndarray
    points: list[ReducedPoint]
    errors: np.ndarray
    n_skipped: int
    trigger_steps: np.ndarray
    stats: dict[str, float] = field(default_factory=dict)


def metric_weights(r: int) -> np.ndarray:
    """Diagonal of W = blkdiag(0, I): nearest point by reduced position only, shape (2r,)."""
    return np.concatenate([np.zeros(r), np.ones(r)])


def select_points(x: np.ndarray, u: np.ndarray, step_from: np.ndarray,
                  model_at: Callable[[int], ReducedPoint], *, dt: float, threshold: float,
                  weight_q: float = 0.0, weight_v: float = 1.0, variant: str = "code",
                  window: int = 256, progress: Callable[[int], Any] | None = None
                  ) -> Selection:
    """Select TPWL points along a stored trajectory.

    Parameters
    ----------
    x : ndarray, shape (S, 2r)
        Projected states [v; q] of the run, in stored order.
    u : ndarray, shape (T, m)
        Input of every step, mN.
    step_from : ndarray of int, shape (T,)
        Step j goes from state ``step_from[j]`` to ``step_from[j] + 1`` with input ``u[j]``
        (steps never cross segment boundaries).
    model_at
        Returns the reduced model at a stored state index (the FEM linearisation there).
    dt
        Time step of the run, s.
    threshold
        η (``tpwl.threshold``).
    weight_q, weight_v
        W_q, W_v of the one-step error.
    variant
        ``"code"`` or ``"text"``.
    window
        Steps predicted per vectorised batch (performance only).
    progress
        Called with the number of steps tested since the last call.

    Returns
    -------
    Selection
    """
    if variant not in ("code", "text"):
        raise StageError("tpwl.variant", f"must be 'code' or 'text', got {variant!r}")
    if not threshold > 0:
        raise StageError("tpwl.threshold", f"must be > 0, got {threshold!r}")
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    step_from = np.asarray(step_from, dtype=np.int64)
    r = x.shape[1] // 2
    w = metric_weights(r)
    xw = x * np.sqrt(w)                         # weighted coordinates for the nearest search
    if variant == "code":
        tested = np.flatnonzero(np.any(u != 0.0, axis=1))
    else:
        tested = np.arange(u.shape[0])
    n_skipped = u.shape[0] - tested.size

    states: list[int] = []
    triggers: list[int] = []
    points: list[ReducedPoint] = []
    m = u.shape[1]
    # Discrete models of the points so far, grown by doubling (gathered every window).
    Ad = np.empty((16, 2 * r, 2 * r))
    Bd = np.empty((16, 2 * r, m))
    dd = np.empty((16, 2 * r))
    best = np.full(x.shape[0], np.inf)          # squared W-distance to the nearest point
    nearest = np.zeros(x.shape[0], dtype=np.int64)

    def add(state: int, trigger: int) -> None:
        nonlocal Ad, Bd, dd
        p = model_at(state)
        a, b, d = zoh(p.A_c, p.B_c, p.d_c, dt)
        # Distances use the stored trajectory state, which is what the point is.
        dist = np.sum((xw - xw[state]) ** 2, axis=1)
        closer = dist < best                    # strict: ties keep the earlier point
        best[closer] = dist[closer]
        nearest[closer] = len(points)
        n = len(points)
        if n == Ad.shape[0]:
            Ad, Bd, dd = (np.concatenate([z, np.empty_like(z)]) for z in (Ad, Bd, dd))
        Ad[n], Bd[n], dd[n] = a, b, d
        states.append(state)
        triggers.append(trigger)
        points.append(p)

    add(int(step_from[0]) if u.shape[0] else 0, -1)
    errors = np.empty(tested.size)
    pos = 0
    while pos < tested.size:
        js = tested[pos:pos + window]
        src = step_from[js]
        idx = nearest[src]
        A_s, B_s, d_s = Ad[idx], Bd[idx], dd[idx]
        pred = (np.einsum("kij,kj->ki", A_s, x[src]) + np.einsum("kij,kj->ki", B_s, u[js])
                + d_s)
        diff = x[src + 1] - pred
        e = (weight_v * np.linalg.norm(diff[:, :r], axis=1)
             + weight_q * np.linalg.norm(diff[:, r:], axis=1))
        over = np.flatnonzero(e > threshold)
        if over.size == 0:
            errors[pos:pos + js.size] = e
            pos += js.size
            if progress is not None:
                progress(js.size)
            continue
        first = int(over[0])
        errors[pos:pos + first + 1] = e[:first + 1]
        state = int(src[first] + 1) if variant == "code" else int(src[first])
        if state not in states:
            add(state, int(js[first]))
        pos += first + 1
        if progress is not None:
            progress(first + 1)

    if len(points) == 1 and u.shape[0] > 0:
        raise StageError("tpwl.threshold",
                         f"threshold {threshold:g} selects no point beyond the first (largest "
                         f"one-step error {errors.max() if errors.size else 0:.4g}); lower "
                         f"tpwl.threshold")
    sel = Selection(states=np.asarray(states, dtype=np.int64), points=points, errors=errors,
                    n_skipped=int(n_skipped),
                    trigger_steps=np.asarray(triggers, dtype=np.int64))
    sel.stats = selection_stats(sel, threshold)
    return sel


def selection_stats(sel: Selection, threshold: float) -> dict[str, float]:
    """Summary of a selection: N and the one-step error distribution."""
    e = sel.errors
    has = e.size > 0
    return {
        "n_points": int(sel.states.size),
        "n_tested": int(e.size),
        "n_skipped": int(sel.n_skipped),
        "threshold": float(threshold),
        "error_mean": float(e.mean()) if has else 0.0,
        "error_median": float(np.median(e)) if has else 0.0,
        "error_p95": float(np.percentile(e, 95)) if has else 0.0,
        "error_max": float(e.max()) if has else 0.0,
        "share_over_threshold": float(np.mean(e > threshold)) if has else 0.0,
    }


def stack_points(points: list[ReducedPoint]) -> dict[str, np.ndarray]:
    """Artifact arrays (design.md "tpwl") from the points: x, A_c, B_c, d_c, F, K, D, H, M."""
    out = {name: np.stack([getattr(p, name) for p in points])
           for name in ("x", "A_c", "B_c", "d_c", "F", "K", "D", "H")}
    out["M"] = points[0].M
    return out


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "threshold": Float(200.0, gt=0, unit="mm/s",
                       help="one-step prediction error above which a linearisation point is "
                            "added (paper: 200)"),
    "weight_q": Float(0.0, ge=0, help="weight W_q of the reduced-position error"),
    "weight_v": Float(1.0, ge=0, help="weight W_v of the reduced-velocity error"),
    "variant": Str("code", choices=("code", "text"),
                   help="'code': add the state where the prediction ended (paper's code); "
                        "'text': where it started (paper's Algorithm 1)"),
}
OUTPUTS = CONTRACTS["tpwl"]


def run(ctx: StageContext) -> None:
    """Select the points along the TPWL run and store their reduced affine models."""
    p = ctx.params["tpwl"]
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    with ctx.inputs["pod"].h5() as f:
        U, q_ref = f["basis"][()], f["q_ref"][()]
    started = time.perf_counter()
    x = project_run(z, "tpwl", U, q_ref)
    u = np.asarray(z["tpwl/u"][...])
    step_from = np.asarray(z["tpwl/step_from"][...])
    t_project = time.perf_counter() - started
    model = make_fem(robot)
    q_rows, v_rows = RowReader(z["tpwl/q"]), RowReader(z["tpwl/v"])
    t_lin = [0.0]

    def model_at(state: int) -> ReducedPoint:
        t0 = time.perf_counter()
        qf, vf = q_rows[state], v_rows[state]
        point = reduce_linearization(model.linearize(qf), U, qf, vf, q_ref)
        t_lin[0] += time.perf_counter() - t0
        return point

    started = time.perf_counter()
    bar = ctx.progress(total=int(u.shape[0]), desc="tpwl selection")
    try:
        sel = select_points(x, u, step_from, model_at, dt=float(robot.dt),
                            threshold=p["threshold"], weight_q=p["weight_q"],
                            weight_v=p["weight_v"], variant=p["variant"], progress=bar.update)
    finally:
        bar.close()
    t_select = time.perf_counter() - started
    arrays = stack_points(sel.points)
    r, m = U.shape[1], u.shape[1]
    trig = sel.trigger_steps
    u_pts = np.where(trig[:, None] >= 0, u[np.maximum(trig, 0)], 0.0).reshape(-1, m)
    ctx.write("x", arrays["x"], units="mm/s, mm")
    ctx.write("u", u_pts, units="/".join(dict.fromkeys(i.unit for i in robot.inputs)))
    ctx.write("state_index", sel.states, units="1")
    for name, units in (("A_c", "1/s"), ("B_c", "1/(kg s)"), ("d_c", "mm/s^2"), ("F", "mN"),
                        ("K", "mN/mm"), ("D", "mN s/mm"), ("H", "1"), ("M", "kg")):
        ctx.write(name, arrays[name], units=units)
    ctx.write("selection_errors", sel.errors, units="mm/s")
    ctx.attrs["metric_weights"] = metric_weights(r)
    ctx.attrs["variant"] = p["variant"]
    ctx.attrs["threshold"] = p["threshold"]
    ctx.info.update(sel.stats)
    ctx.info.update(project_s=round(t_project, 3), select_s=round(t_select, 3),
                    linearize_s=round(t_lin[0], 3))


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"N = {i.get('n_points')} points (threshold {i.get('threshold')}, one-step error "
            f"mean {i.get('error_mean', float('nan')):.3g}, max "
            f"{i.get('error_max', float('nan')):.3g})")


STAGE = Stage("tpwl", run, inputs=("simulate", "pod"), table=TABLE, outputs=OUTPUTS,
              uses=("robot",), summary=summary,
              description="TPWL point selection and reduced affine models")
