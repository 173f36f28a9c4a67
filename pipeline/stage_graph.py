"""The real offline stages, wired into the stage graph.

Each stage here only moves arrays between the store and the pure functions of
:mod:`softrom.stages`; the numerics live there. Data flow (design.md)::

    sample -> simulate -> pod -> tpwl -> discretize -> lqr
                       \\       \\-> linear, validate
                        \\-> koopman

Artifact contents are those of design.md "Artifact contents"; the ``simulate`` artifact
(not read by the runtime) is a Zarr group with, per run ``pod`` and ``tpwl``:
``q``, ``v`` (n_states, 3N), ``dv`` (n_steps, 3N), ``u`` (n_steps, m), ``step_from``
(n_steps,) (step j goes from state ``step_from[j]`` to the next one), ``state_offset``
(S + 1,) (first state of every segment), and ``q_equilibrium`` (3N,).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from softrom.pipeline.graph import Stage, StageContext
from softrom.pipeline.store import Artifact, ChunkArea
from softrom.stages import discretize as _disc
from softrom.stages import koopman as _koop
from softrom.stages import linear as _lin
from softrom.stages import lqr as _lqr
from softrom.stages import pod as _pod
from softrom.stages import sample as _sample
from softrom.stages import simulate as _sim
from softrom.stages import tpwl as _tpwl
from softrom.stages import validate as _val
from softrom.stages.errors import StageError

__all__ = ["STAGES", "RUNS", "equilibrium"]

#: The two data runs of the method (method.md §1).
RUNS = ("pod", "tpwl")

#: Relative force tolerance of the Newton polish of the static equilibrium. The base
#: springs (1e12 mN/mm) put a round-off floor of ~1e-5..1e-4 (relative to the gravity load)
#: on the residual of the fixed dofs, so the polish may not reach it.
EQUILIBRIUM_TOL = 2e-5

#: The robot counts as settled when every speed is below this (with the slowest mode at
#: ~10 1/s, the state is then within ~1e-8 mm of the equilibrium).
SETTLED_SPEED = 1e-7  # mm/s

#: ...or after this much simulated time.
SETTLE_LIMIT_S = 30.0


#: Dense SVD up to this many bytes of snapshot matrix (pod.svd = "auto").
DENSE_SVD_BYTES = 1.5e9


def _fem(robot: Any, divergence_mm: float | None = None) -> Any:
    return _sim.make_fem(robot, divergence_mm)


def equilibrium(model: Any) -> np.ndarray:
    """Unactuated static equilibrium of a FEM model (3N,), mm.

    Newton on f(q) = 0 with the corotational tangent (no geometric term) can stall far from
    the solution when started from the undeformed mesh, so the robot is first settled
    dynamically under zero input (the damped step converges to the equilibrium) until every
    speed is below :data:`SETTLED_SPEED`, and a few Newton steps polish the settled state
    where the round-off floor of the residual allows it.
    """
    from softrom.fem import SimulationDiverged

    m = model.n_inputs
    q, v = model.X0.copy(), np.zeros(model.n_dof)
    steps = int(round(0.25 / model.dt))
    t = 0.0

    def settle(speed: float) -> None:
        nonlocal q, v, t
        try:
            while t == 0.0 or (t < SETTLE_LIMIT_S and np.abs(v).max() >= speed):
                Q, V = model.simulate(np.zeros((steps, m)), q, v)
                q, v = Q[-1].copy(), V[-1].copy()
                t += steps * model.dt
        except SimulationDiverged as exc:
            raise StageError("robot", f"the robot does not settle under gravity: {exc}"
                             ) from exc

    settle(SETTLED_SPEED)
    if np.abs(v).max() >= SETTLED_SPEED:
        raise StageError("robot", f"no static equilibrium under gravity: still moving at "
                         f"{np.abs(v).max():.3g} mm/s after {t:g} s of settling")
    try:
        return model.static_equilibrium(q0=q, tol=EQUILIBRIUM_TOL, max_iter=5)
    except RuntimeError:
        return q


# ----------------------------------------------------------------------------- sample


def _run_sample(ctx: StageContext) -> None:
    p = ctx.params["sample"]
    robot = ctx.config.robot
    upper = np.array([c.max_tension for c in robot.cables], dtype=np.float64)
    for run in RUNS:
        design = _sample.design_run(
            upper, ramps=p[f"{run}_ramps"], steps=p[f"{run}_steps"],
            interpolation_points=p["interpolation_points"], hold_steps=p["hold_steps"],
            settle_steps=p["settle_steps"], seed=p[f"{run}_seed"],
            segment_steps=p["segment_steps"], key="sample")
        ctx.write(f"{run}/u", design.u, units="mN",
                  description=f"cable tensions of the {run} run, one row per step (T, m)",
                  compress=True)
        ctx.write(f"{run}/segment_bounds", design.segment_bounds, units="step",
                  description="[start, stop) steps of each independently simulated segment "
                              "(S, 2)")
        ctx.write(f"{run}/segment_start", design.segment_start, units="1",
                  description="initial state of each segment: 0 undeformed rest, "
                              "1 static equilibrium (S,)")
        ctx.info[f"{run}_steps"] = design.n_steps
        ctx.info[f"{run}_segments"] = int(design.segment_bounds.shape[0])
    ctx.attrs["upper_bounds_mN"] = upper
    ctx.attrs["dt"] = float(robot.dt)
    ctx.attrs["pod_seed"] = p["pod_seed"]
    ctx.attrs["tpwl_seed"] = p["tpwl_seed"]


def _summary_sample(art: Artifact) -> str:
    i = art.manifest.get("info", {})
    return (f"POD run {i.get('pod_steps')} steps ({i.get('pod_segments')} segments), "
            f"TPWL run {i.get('tpwl_steps')} steps ({i.get('tpwl_segments')} segments)")


# ----------------------------------------------------------------------------- simulate


def _segment_task(task: dict[str, Any]) -> str:
    """Worker: simulate one segment and publish it as a chunk (returns its name).

    A fresh FEM per segment: the step solver reuses factorisations, so a model that
    simulated other segments first would differ in round-off, breaking jobs-independence.
    """
    model = _fem(task["robot"], task["divergence_mm"])
    q0, v0 = _sim.start_state(model, task["start"], task["q_equilibrium"])
    seg = _sim.simulate_segment(model, task["u"], q0, v0, segment=task["segment"],
                                time_offset=task["t0"], run=task["run"])
    ChunkArea(task["chunk_dir"]).save(task["name"], {"q": seg.q, "v": seg.v})
    return task["name"]


def _run_simulate(ctx: StageContext) -> None:
    p = ctx.params["simulate"]
    robot = ctx.config.robot
    # The equilibrium is a property of the robot, not of the snapshot runs' bound.
    model = _fem(robot)
    started = time.perf_counter()
    q_eq = equilibrium(model)
    ctx.info["equilibrium_s"] = round(time.perf_counter() - started, 3)
    n_dof, dt = model.n_dof, float(model.dt)
    ctx.write_zarr("q_equilibrium", q_eq, units="mm",
                   description="unactuated static equilibrium positions (3N,)")
    tasks, names, places = [], [], []
    with ctx.inputs["sample"].h5() as f:
        runs = {run: (f[f"{run}/u"][()], f[f"{run}/segment_bounds"][()],
                      f[f"{run}/segment_start"][()]) for run in RUNS}
    arrays: dict[str, dict[str, Any]] = {}
    chunk = int(p["chunk_steps"])
    for run, (u, bounds, starts) in runs.items():
        lengths = bounds[:, 1] - bounds[:, 0]
        state_offset = np.concatenate([[0], np.cumsum(lengths + 1)])
        n_states, n_steps = int(state_offset[-1]), int(u.shape[0])
        seg_of_step = np.repeat(np.arange(len(lengths)), lengths)
        step_from = np.arange(n_steps) + seg_of_step
        ctx.write_zarr(f"{run}/u", u, units="mN", description="input of every step (T, m)")
        ctx.write_zarr(f"{run}/step_from", step_from, units="1",
                       description="step j goes from state step_from[j] to step_from[j]+1")
        ctx.write_zarr(f"{run}/state_offset", state_offset, units="1",
                       description="index of the first state of every segment (S + 1,)")
        ctx.write_zarr(f"{run}/segment_start", starts, units="1",
                       description="initial state per segment: 0 rest, 1 equilibrium (S,)")
        arrays[run] = {
            "q": ctx.create_zarr_array(f"{run}/q", (n_states, n_dof), "float64",
                                       chunks=(chunk, n_dof), units="mm",
                                       description="full-order positions at every state"),
            "v": ctx.create_zarr_array(f"{run}/v", (n_states, n_dof), "float64",
                                       chunks=(chunk, n_dof), units="mm/s",
                                       description="full-order velocities at every state"),
            "dv": ctx.create_zarr_array(f"{run}/dv", (n_steps, n_dof), "float64",
                                        chunks=(chunk, n_dof), units="mm/s",
                                        description="velocity increments v_{k+1} - v_k of "
                                                    "every step (the paper's 'acceleration' "
                                                    "snapshots)"),
        }
        for s, ((a, b), start) in enumerate(zip(bounds, starts, strict=True)):
            name = f"{run}-{s:05d}"
            tasks.append({"robot": robot, "divergence_mm": p["divergence_mm"],
                          "start": int(start), "q_equilibrium": q_eq, "u": u[a:b],
                          "segment": s, "t0": float(a * dt), "run": run,
                          "chunk_dir": ctx.chunks.path, "name": name})
            names.append(name)
            places.append((run, int(state_offset[s]), int(a)))

    def store_segment(i: int) -> None:
        run, s0, j0 = places[i]
        seg = ctx.chunks.load(names[i])
        q, v = seg["q"], seg["v"]
        arrays[run]["q"][s0:s0 + q.shape[0]] = q
        arrays[run]["v"][s0:s0 + v.shape[0]] = v
        arrays[run]["dv"][j0:j0 + v.shape[0] - 1] = np.diff(v, axis=0)

    done = [i for i, n in enumerate(names) if ctx.chunks.has(n)]
    if done:
        ctx.log(f"resuming: {len(done)} of {len(names)} segments already simulated")
    for i in done:
        store_segment(i)
    pending = [i for i in range(len(names)) if i not in set(done)]
    started = time.perf_counter()
    ctx.map(_segment_task, [tasks[i] for i in pending], desc="simulate",
            on_result=lambda j, _name: store_segment(pending[j]))
    ctx.info["simulated_segments"] = len(pending)
    ctx.info["simulate_s"] = round(time.perf_counter() - started, 3)
    ctx.info["n_steps"] = {run: int(runs[run][0].shape[0]) for run in RUNS}
    ctx.attrs["dt"] = dt
    ctx.attrs["robot_digest"] = robot.digest


def _summary_simulate(art: Artifact) -> str:
    i = art.manifest.get("info", {})
    steps = i.get("n_steps", {})
    return (f"{sum(steps.values()) if steps else '?'} FEM steps "
            f"(POD {steps.get('pod')}, TPWL {steps.get('tpwl')})")


# ----------------------------------------------------------------------------- pod


def _rows(array: Any, block: int) -> Iterator[np.ndarray]:
    for a in range(0, array.shape[0], block):
        yield np.asarray(array[a:a + block])


def _reference(ctx: StageContext, z: Any, robot: Any) -> np.ndarray:
    p = ctx.params["pod"]
    if p["reference"] == "equilibrium":
        return np.asarray(z["q_equilibrium"][...])
    dt = float(robot.dt)
    k = int(round(p["settled_time"] / dt))
    offsets = np.asarray(z["pod/state_offset"][...])
    u = np.asarray(z["pod/u"][:k])
    settling = (int(z["pod/segment_start"][0]) == _sample.START_REST and k < offsets[1]
                and u.shape[0] == k and not np.any(u))
    if not settling:
        raise StageError("pod.settled_time", f"{p['settled_time']} s is not inside the POD "
                         f"run's zero-input settling phase from rest; lower it or raise "
                         f"sample.settle_steps")
    return np.asarray(z["pod/q"][k])


def _run_pod(ctx: StageContext) -> None:
    p = ctx.params["pod"]
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    q_ref = _reference(ctx, z, robot)
    kind = p["snapshot"]
    name = {"velocity_increment": "pod/dv", "position": "pod/q", "velocity": "pod/v"}[kind]
    arr = z[name]
    n, n_dof = arr.shape
    shift = q_ref if kind == "position" else np.zeros(n_dof)
    method = p["svd"]
    if method == "auto":
        method = "dense" if 8.0 * n * n_dof <= DENSE_SVD_BYTES else "randomized"
    if p["rank"] > 0 and p["rank"] > n:
        raise StageError("pod.rank", f"requested r = {p['rank']} but the POD run has only "
                         f"{n} snapshots; lower pod.rank or raise sample.pod_ramps/pod_steps")
    block = int(arr.chunks[0])
    if method == "dense":
        S = (np.asarray(arr[...]) - shift).T
        res = _pod.pod_dense(S, tolerance=p["tolerance"], rank=p["rank"])
        del S
    else:
        def source() -> Iterator[np.ndarray]:
            for rows in _rows(arr, block):
                yield (rows - shift).T
        res = _pod.pod_randomized(source, n_dof, tolerance=p["tolerance"], rank=p["rank"])
    U = res.basis
    ee = np.array([robot.end_effector])
    measured = np.asarray(robot.measured_nodes, dtype=np.int64)
    C_z, z_ref = _pod.output_matrices(U, q_ref, ee)
    C_y, y_ref = _pod.output_matrices(U, q_ref, measured)
    ctx.write("basis", U, units="1", description="POD basis U (3N, r), orthonormal columns")
    ctx.write("q_ref", q_ref, units="mm", description="reference positions q_ref (3N,)")
    ctx.write("singular_values", res.singular_values, units="snapshot units",
              description="singular values of the snapshot matrix, descending (n,)")
    ctx.write("energy_discarded", res.energy_discarded, units="1",
              description="entry j: share of snapshot energy discarded keeping j modes (n,)")
    ctx.write("C_z", C_z, units="1", description="z = C_z x + z_ref: end effector [v; q] (6, 2r)")
    ctx.write("z_ref", z_ref, units="mm/s, mm", description="end-effector offset (6,)")
    ctx.write("C_y", C_y, units="1",
              description="y = C_y x + y_ref: measured nodes [v (3k); q (3k)] (6k, 2r)")
    ctx.write("y_ref", y_ref, units="mm/s, mm", description="measured-node offset (6k,)")
    ctx.attrs.update(snapshot=kind, robot_digest=robot.digest,
                     end_effector=int(robot.end_effector), measured_nodes=measured,
                     svd=res.method, reference=p["reference"], rank=res.rank)
    ctx.info.update(rank=res.rank, n_snapshots=int(n), svd=res.method,
                    energy_discarded=float(res.energy_discarded[res.rank])
                    if res.rank < res.energy_discarded.size else 0.0)


def _summary_pod(art: Artifact) -> str:
    i = art.manifest.get("info", {})
    return (f"r = {i.get('rank')} from {i.get('n_snapshots')} snapshots ({i.get('svd')} SVD), "
            f"discarded energy {i.get('energy_discarded', float('nan')):.2e}")


# ----------------------------------------------------------------------------- tpwl


class _RowReader:
    """Rows of a chunked Zarr array, keeping the last decompressed chunk (sequential use)."""

    def __init__(self, array: Any) -> None:
        self.array, self.block = array, int(array.chunks[0])
        self._start, self._rows = -1, None

    def __getitem__(self, i: int) -> np.ndarray:
        start = (i // self.block) * self.block
        if start != self._start:
            self._rows = np.asarray(self.array[start:start + self.block])
            self._start = start
        return self._rows[i - start]


def _project_run(z: Any, run: str, U: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Projected states [U^T v; U^T (q - q_ref)] of a whole run, read block by block."""
    q_arr, v_arr = z[f"{run}/q"], z[f"{run}/v"]
    block = int(q_arr.chunks[0])
    parts = [_pod.project(U, q, v, q_ref)
             for q, v in zip(_rows(q_arr, block), _rows(v_arr, block), strict=True)]
    return np.vstack(parts)


def _run_tpwl(ctx: StageContext) -> None:
    p = ctx.params["tpwl"]
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    with ctx.inputs["pod"].h5() as f:
        U, q_ref = f["basis"][()], f["q_ref"][()]
    started = time.perf_counter()
    x = _project_run(z, "tpwl", U, q_ref)
    u = np.asarray(z["tpwl/u"][...])
    step_from = np.asarray(z["tpwl/step_from"][...])
    t_project = time.perf_counter() - started
    model = _fem(robot)
    q_rows, v_rows = _RowReader(z["tpwl/q"]), _RowReader(z["tpwl/v"])
    t_lin = [0.0]

    def model_at(state: int) -> _tpwl.ReducedPoint:
        t0 = time.perf_counter()
        qf, vf = q_rows[state], v_rows[state]
        point = _tpwl.reduce_linearization(model.linearize(qf), U, qf, vf, q_ref)
        t_lin[0] += time.perf_counter() - t0
        return point

    started = time.perf_counter()
    sel = _tpwl.select_points(x, u, step_from, model_at, dt=float(robot.dt),
                              threshold=p["threshold"], weight_q=p["weight_q"],
                              weight_v=p["weight_v"], variant=p["variant"])
    t_select = time.perf_counter() - started
    arrays = _tpwl.stack_points(sel.points)
    r = U.shape[1]
    m = u.shape[1]
    trig = sel.trigger_steps
    u_pts = np.where(trig[:, None] >= 0, u[np.maximum(trig, 0)], 0.0).reshape(-1, m)
    ctx.write("x", arrays["x"], units="mm/s, mm",
              description="linearisation points [v; q] (N, 2r), reduced")
    ctx.write("u", u_pts, units="mN", description="input of the step that added each point "
                                                  "(N, m); 0 for the first point")
    ctx.write("state_index", sel.states, units="1",
              description="index of each point's state in the simulate artifact's tpwl run")
    for name, units, desc in (
            ("A_c", "1/s", "continuous state matrices (N, 2r, 2r)"),
            ("B_c", "1/(kg s)", "continuous input matrices (N, 2r, m); u in mN"),
            ("d_c", "mm/s^2", "continuous affine terms (N, 2r)"),
            ("F", "mN", "reduced internal + gravity force U^T f(q_i) (N, r)"),
            ("K", "mN/mm", "reduced tangent stiffness U^T K U (N, r, r)"),
            ("D", "mN s/mm", "reduced damping U^T D U (N, r, r)"),
            ("H", "1", "reduced input matrix U^T H(q_i) (N, r, m)"),
            ("M", "kg", "reduced mass matrix U^T M U (r, r)")):
        ctx.write(name, arrays[name], units=units, description=desc)
    ctx.write("selection_errors", sel.errors, units="mm/s",
              description="one-step error of every tested step during selection")
    ctx.attrs["metric_weights"] = _tpwl.metric_weights(r)
    ctx.attrs["variant"] = p["variant"]
    ctx.attrs["threshold"] = p["threshold"]
    ctx.info.update(sel.stats)
    ctx.info.update(project_s=round(t_project, 3), select_s=round(t_select, 3),
                    linearize_s=round(t_lin[0], 3))


def _summary_tpwl(art: Artifact) -> str:
    i = art.manifest.get("info", {})
    return (f"N = {i.get('n_points')} points (threshold {i.get('threshold')}, one-step error "
            f"mean {i.get('error_mean', float('nan')):.3g}, max "
            f"{i.get('error_max', float('nan')):.3g})")


# ----------------------------------------------------------------------------- discretize


def _run_discretize(ctx: StageContext) -> None:
    rates = ctx.params["discretize"]["rates"]
    with ctx.inputs["tpwl"].h5() as f:
        A, B, d = f["A_c"][()], f["B_c"][()], f["d_c"][()]
    for h in rates:
        Ad, Bd, dd = _disc.zoh(A, B, d, h)
        g = _disc.rate_group(h)
        ctx.write(f"{g}/A", Ad, units="1", description=f"ZOH state matrices at {h:g} s")
        ctx.write(f"{g}/B", Bd, units="1/kg s", description=f"ZOH input matrices at {h:g} s")
        ctx.write(f"{g}/d", dd, units="mm/s, mm", description=f"ZOH affine terms at {h:g} s")
        ctx.h5()[g].attrs["dt"] = float(h)
    ctx.info["rates"] = list(rates)
    ctx.info["n_points"] = int(A.shape[0])


# ----------------------------------------------------------------------------- lqr


def _run_lqr(ctx: StageContext) -> None:
    p = ctx.params["lqr"]
    g = _disc.rate_group(p["rate"])
    with ctx.inputs["discretize"].h5() as f:
        if g not in f:
            raise StageError("lqr.rate", f"{p['rate']} s is not one of discretize.rates")
        A, B = f[f"{g}/A"][()], f[f"{g}/B"][()]
    with ctx.inputs["pod"].h5() as f:
        C_z = f["C_z"][()]
    Q = _lqr.output_weight(p["q_weight"])
    R = p["r_weight"] * np.eye(B.shape[2])
    gains = _lqr.gain_schedule(A, B, C_z, Q, R)
    ctx.write("gain", gains, units="mN per state unit",
              description="LQR gain per point (N, m, 2r): u = u* + G_i (x - x*)")
    ctx.write("Q", Q, units="1/mm^2", description="end-effector weight Q (6, 6)")
    ctx.write("R", R, units="1/mN^2", description="input weight R (m, m)")
    ctx.attrs["dt"] = float(p["rate"])


# ----------------------------------------------------------------------------- linear


def _linear_params(config: Any) -> dict[str, Any]:
    c = config.tables["control"]
    return {"linear": config.tables["linear"], "rates": config.tables["discretize"]["rates"],
            "feedback_dt": c["feedback_dt"], "q_weight": c["q_weight"],
            "robot": {"digest": config.robot.digest}}


def _run_linear(ctx: StageContext) -> None:
    p = ctx.params
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    q_eq = np.asarray(z["q_equilibrium"][...])
    with ctx.inputs["pod"].h5() as f:
        U, q_ref, C_z, C_y = f["basis"][()], f["q_ref"][()], f["C_z"][()], f["C_y"][()]
    model = _fem(robot)
    point = _tpwl.reduce_linearization(model.linearize(q_eq), U, q_eq, np.zeros_like(q_eq),
                                       q_ref)
    lm = _lin.linear_model(point, p["rates"], p["feedback_dt"], C_z, C_y,
                           _lqr.output_weight(p["q_weight"]), p["linear"]["lqr_r_weight"],
                           p["linear"]["observer_r_weight"])
    ctx.write("x", point.x, units="mm/s, mm", description="equilibrium point [v; q] (2r,)")
    ctx.write("u", np.zeros(len(robot.cables)), units="mN",
              description="input at the equilibrium (m,)")
    ctx.write("A_c", point.A_c, units="1/s", description="continuous state matrix (2r, 2r)")
    ctx.write("B_c", point.B_c, units="1/(kg s)", description="continuous input matrix (2r, m)")
    ctx.write("d_c", point.d_c, units="mm/s^2", description="continuous affine term (2r,)")
    for h, (A, B, d) in lm.discrete.items():
        g = _disc.rate_group(h)
        ctx.write(f"{g}/A", A, units="1", description=f"ZOH state matrix at {h:g} s")
        ctx.write(f"{g}/B", B, units="1/kg s", description=f"ZOH input matrix at {h:g} s")
        ctx.write(f"{g}/d", d, units="mm/s, mm", description=f"ZOH affine term at {h:g} s")
        ctx.h5()[g].attrs["dt"] = float(h)
    g = _disc.rate_group(lm.feedback_dt)
    ctx.write(f"{g}/gain", lm.gain, units="mN per state unit",
              description="single LQR gain (m, 2r): u = u* + G (x - x*)")
    ctx.write(f"{g}/observer_gain", lm.observer_gain, units="1",
              description="Luenberger gain, filter form (2r, 6k): x = x- + "
                          "L (y - C_y x- - y_ref)")
    ctx.attrs["feedback_dt"] = lm.feedback_dt


# ----------------------------------------------------------------------------- koopman


def _run_koopman(ctx: StageContext) -> None:
    p = ctx.params["koopman"]
    robot = ctx.config.robot
    dt = float(robot.dt)
    stride = p["dt"] / dt
    if abs(stride - round(stride)) > 1e-9 or round(stride) < 1:
        raise StageError("koopman.dt", f"must be a whole multiple of the FEM step {dt:g} s, "
                         f"got {p['dt']:g}")
    stride = int(round(stride))
    z = ctx.inputs["simulate"].zarr()
    ee = int(robot.end_effector)
    q_arr = z["pod/q"]
    block = int(q_arr.chunks[0])
    pos = np.vstack([rows[:, 3 * ee:3 * ee + 3] for rows in _rows(q_arr, block)])
    u = np.asarray(z["pod/u"][...])
    offsets = np.asarray(z["pod/state_offset"][...])
    segments = []
    step0 = 0
    for s in range(offsets.size - 1):
        zs = pos[offsets[s]:offsets[s + 1]]
        us = u[step0:step0 + zs.shape[0] - 1]
        step0 += zs.shape[0] - 1
        segments.append(_koop.resample(zs, us, stride))
    model = _koop.fit_koopman(segments, dt=p["dt"], degree=p["degree"],
                              regularization=p["regularization"],
                              holdout_fraction=p["holdout_fraction"])
    ctx.write("A", model.A, units="1", description="lifted state matrix (p, p)")
    ctx.write("B", model.B, units="1/mN", description="lifted input matrix (p, m), u in mN")
    ctx.write("exponents", model.exponents, units="1",
              description="monomial exponents of the observables over "
                          "zeta = [z_k, z_{k-1}, u_{k-1}] (p, 10)")
    ctx.write("scale_center", model.scale_center, units="mm, mN",
              description="zeta scaling: (zeta - center) / half_range in [-1, 1]")
    ctx.write("scale_half_range", model.scale_half_range, units="mm, mN",
              description="zeta scaling half ranges (10,)")
    ctx.write("position_index", model.position_index, units="1",
              description="rows of the lifted state holding the scaled position (3,)")
    ctx.attrs["dt"] = float(p["dt"])
    for k, v in model.errors.items():
        ctx.attrs[k] = v
    ctx.info.update(model.errors)


def _summary_koopman(art: Artifact) -> str:
    i = art.manifest.get("info", {})
    return (f"held-out one-step RMS {i.get('one_step_rms_mm', float('nan')):.3g} mm, "
            f"{i.get('open_loop_horizon_s', 1.0):g} s open-loop RMS "
            f"{i.get('open_loop_rms_mm', float('nan')):.3g} mm")


# ----------------------------------------------------------------------------- validate


def _run_validate(ctx: StageContext) -> None:
    p = ctx.params["validate"]
    robot = ctx.config.robot
    dt = float(robot.dt)
    n = int(math.ceil(p["duration"] / dt - 1e-9))
    upper = np.array([c.max_tension for c in robot.cables])
    u = _sample.smooth_random_inputs(upper, n, dt, p["seed"])
    z = ctx.inputs["simulate"].zarr()
    q_eq = np.asarray(z["q_equilibrium"][...])
    with ctx.inputs["pod"].h5() as f:
        U, q_ref, C_z, z_ref = f["basis"][()], f["q_ref"][()], f["C_z"][()], f["z_ref"][()]
    with ctx.inputs["tpwl"].h5() as f:
        pts, A, B, d = f["x"][()], f["A_c"][()], f["B_c"][()], f["d_c"][()]
        weights = f.attrs["metric_weights"]
    model = _fem(robot, ctx.config.tables["simulate"]["divergence_mm"])
    ee = int(robot.end_effector)
    Q, _ = model.simulate(u, q_eq, None, nodes=np.array([ee]))
    ee_fem = Q[:, 0, :]
    Ad, Bd, dd = _disc.zoh(A, B, d, dt)
    x0 = _pod.project(U, q_eq, np.zeros_like(q_eq), q_ref)
    x, active = _val.pwa_rollout(x0, u, pts, weights, Ad, Bd, dd)
    ee_rom = (x @ C_z.T + z_ref)[:, 3:6]
    res = _val.compare(np.arange(n + 1) * dt, ee_fem, ee_rom)
    ctx.write("t", res.t, units="s", description="time of every state (T + 1,)")
    ctx.write("u", u, units="mN", description="validation input (T, m), seeded random smooth")
    ctx.write("ee_fem", res.ee_fem, units="mm", description="FEM end-effector position (T+1, 3)")
    ctx.write("ee_rom", res.ee_rom, units="mm",
              description="PWA ROM open-loop end-effector position (T+1, 3)")
    ctx.write("active_point", active, units="1", description="point used at each ROM step")
    ctx.attrs.update(rms_mm=res.rms_mm, max_mm=res.max_mm, duration=n * dt)
    ctx.info.update(rms_mm=res.rms_mm, max_mm=res.max_mm, duration_s=n * dt,
                    points_used=int(np.unique(active).size))


def _summary_validate(art: Artifact) -> str:
    i = art.manifest.get("info", {})
    return (f"open-loop end-effector error over {i.get('duration_s', 0):g} s: RMS "
            f"{i.get('rms_mm', float('nan')):.3g} mm, max {i.get('max_mm', float('nan')):.3g} mm")


# ----------------------------------------------------------------------------- the graph

STAGES: list[Stage] = [
    Stage("sample", _run_sample, params=("sample", "robot"), version="1",
          summary=_summary_sample, description="seeded LHS input designs and segments"),
    Stage("simulate", _run_simulate, inputs=("sample",), params=("simulate", "robot"),
          version="4", summary=_summary_simulate,
          description="FEM snapshots of the input runs (Zarr)"),
    Stage("pod", _run_pod, inputs=("simulate",), params=("pod", "robot"), version="1",
          summary=_summary_pod, description="POD basis and output matrices"),
    Stage("tpwl", _run_tpwl, inputs=("simulate", "pod"), params=("tpwl", "robot"),
          version="2", summary=_summary_tpwl,
          description="TPWL point selection and reduced affine models"),
    Stage("discretize", _run_discretize, inputs=("tpwl",), params=("discretize",),
          version="1", description="exact ZOH of every point at every rate"),
    Stage("lqr", _run_lqr, inputs=("discretize", "pod"), params=("lqr",), version="2",
          description="DARE gain schedule"),
    Stage("linear", _run_linear, inputs=("simulate", "pod"), params=_linear_params,
          version="2", description="single equilibrium ROM of the ROMPC baseline"),
    Stage("koopman", _run_koopman, inputs=("simulate",), params=("koopman", "robot"),
          version="1", summary=_summary_koopman, description="EDMD baseline model"),
    Stage("validate", _run_validate, inputs=("simulate", "pod", "tpwl"),
          params=("validate", "simulate", "robot"), version="1", summary=_summary_validate,
          description="open-loop ROM vs FEM on an unseen input"),
]
