"""Stage ``simulate``: full-order snapshots of the sampled input runs.

Every segment of the ``sample`` artifact is simulated by its own fresh FEM, in parallel and
resumably (a finished segment survives a crash); each depends only on its inputs and its
start state, so the result does not depend on how segments are spread over workers.

The artifact is a Zarr group (``data.zarr``) with ``q_equilibrium`` (3N,) and, per run
``pod`` and ``tpwl``: ``q``, ``v`` (n_states, 3N), ``u`` (n_steps, m), ``step_from``
(n_steps,) (step j goes from state ``step_from[j]`` to the next), ``state_offset`` (S + 1,)
(first state of every segment) and ``segment_start`` (S,). The velocity increments
v_{k+1} - v_k (the paper's "acceleration" snapshots) are exact differences of stored rows,
so they are not stored: :func:`softrom.stages.snapshots.velocity_increments` forms them
chunk by chunk.

Snapshots stay float64 and are stored losslessly (:func:`snapshot_codecs`): each chunk is
transposed so that every dof's history is contiguous, then byte-shuffled and zstd
compressed by Blosc. Successive states of a dof share their sign, exponent and leading
mantissa bytes, which the shuffle puts side by side for the compressor.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Float, Int
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.sample import RUNS, START_EQUILIBRIUM, START_REST
from softrom.store import Artifact

#: Relative force tolerance of the Newton polish of the static equilibrium. The base
#: springs (1e12 mN/mm) put a round-off floor of ~1e-5..1e-4 (relative to the gravity load)
#: on the residual of the fixed dofs, so the polish may not reach it.
EQUILIBRIUM_TOL = 2e-5

#: The robot counts as settled when every speed is below this (with the slowest mode at
#: ~10 1/s, the state is then within ~1e-8 mm of the equilibrium).
SETTLED_SPEED = 1e-7  # mm/s

#: ...or after this much simulated time.
SETTLE_LIMIT_S = 30.0


@dataclass(frozen=True)
class Segment:
    """Snapshots of one simulated segment.

    Attributes
    ----------
    q, v : ndarray, shape (L + 1, 3N)
        Full-order positions (mm) and velocities (mm/s) at every state, start included.
    """

    q: np.ndarray
    v: np.ndarray


def start_state(model: Any, start: int, q_equilibrium: np.ndarray) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Initial (q, v) of a segment with start code ``start`` (see :mod:`.sample`)."""
    if start == START_REST:
        q0 = np.asarray(model.X0, dtype=np.float64).copy()
    elif start == START_EQUILIBRIUM:
        q0 = np.asarray(q_equilibrium, dtype=np.float64).copy()
    else:
        raise StageError("sample.segment_start", f"unknown segment start code {start}")
    return q0, np.zeros_like(q0)


def simulate_segment(model: Any, u: np.ndarray, q0: np.ndarray, v0: np.ndarray, *,
                     segment: int = 0, time_offset: float = 0.0, run: str = "run") -> Segment:
    """Simulate one segment with the FEM.

    Parameters
    ----------
    model
        A ``softrom.fem.FEM`` whose ``divergence_mm`` is the bound of
        ``simulate.divergence_mm``; use a fresh model per segment so the result does not
        depend on which segments the same worker simulated before.
    u : ndarray, shape (L, m)
        Tensions, mN.
    q0, v0 : ndarray, shape (3N,)
        Start state, mm and mm/s.
    segment, time_offset, run
        Where the segment lies in its run, for the error message.

    Returns
    -------
    Segment

    Raises
    ------
    StageError
        ``simulate.divergence_mm`` when the run diverged (NaN/Inf or a node beyond the
        bound), naming the run, segment, step and time.
    """
    from softrom.fem import SimulationDiverged

    u = np.asarray(u, dtype=np.float64)
    try:
        q, v = model.simulate(u, q0, v0)
    except SimulationDiverged as exc:
        t = time_offset + exc.step * float(model.dt)
        raise StageError("simulate.divergence_mm",
                         f"the {run} snapshot run diverged in segment {segment} at step "
                         f"{exc.step} of the segment (run time {t:.2f} s): {exc.reason}; "
                         f"check the robot parameters and input bounds, or raise "
                         f"simulate.divergence_mm if the motion is genuine") from exc
    return Segment(q=q, v=v)

def make_fem(robot: Any, divergence_mm: float | None = None) -> Any:
    """The ``softrom.fem.FEM`` every stage simulates with (one fresh model per segment).

    Its reusing step solver decides when to refactorise from counted (not timed) costs, so
    a segment's trajectory depends only on its inputs and start state: results are
    bit-identical for any number of jobs and across reruns.
    """
    from softrom.fem import FEM

    return FEM(robot, divergence_mm=divergence_mm)


def equilibrium(model: Any) -> np.ndarray:
    """Unactuated static equilibrium of a FEM model (3N,), mm.

    Newton on f(q) = 0 with the corotational tangent (no geometric term) can stall far from
    the solution when started from the undeformed mesh, so the robot is first settled
    dynamically under zero input (the damped step converges to the equilibrium) until every
    speed is below :data:`SETTLED_SPEED`; a few Newton steps then polish the settled state
    where the round-off floor of the residual allows it.
    """
    from softrom.fem import EquilibriumNotReached, SimulationDiverged

    m = model.n_inputs
    q, v = model.X0.copy(), np.zeros(model.n_dof)
    steps = int(round(0.25 / model.dt))
    t = 0.0
    try:
        while t == 0.0 or (t < SETTLE_LIMIT_S and np.abs(v).max() >= SETTLED_SPEED):
            Q, V = model.simulate(np.zeros((steps, m)), q, v)
            q, v = Q[-1].copy(), V[-1].copy()
            t += steps * model.dt
    except SimulationDiverged as exc:
        raise StageError("robot", f"the robot does not settle under gravity: {exc}") from exc
    if np.abs(v).max() >= SETTLED_SPEED:
        raise StageError("robot", f"no static equilibrium under gravity: still moving at "
                         f"{np.abs(v).max():.3g} mm/s after {t:g} s of settling")
    try:
        return model.static_equilibrium(q0=q, tol=EQUILIBRIUM_TOL, max_iter=5)
    except EquilibriumNotReached:
        # The settled state is within the speed bound of the equilibrium; the polish only
        # stops at the residual's round-off floor.
        return q


def snapshot_codecs() -> dict[str, Any]:
    """Lossless Zarr v3 codecs of the (states, 3N) float64 snapshot arrays.

    Returns
    -------
    dict
        ``filters`` and ``compressors`` for :meth:`StageContext.create_zarr_array`: a
        transpose of every (chunk_steps, 3N) chunk to dof-major order, then Blosc with
        byte shuffle and zstd. Every codec is exact, and for a given zarr/numcodecs
        version the compressed bytes depend on the values only.
    """
    import zarr  # not at import time: stating a stage's key never needs zarr

    return {"filters": [zarr.codecs.TransposeCodec(order=(1, 0))],
            "compressors": zarr.codecs.BloscCodec(cname="zstd", clevel=5, shuffle="shuffle",
                                                  typesize=8)}


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "chunk_steps": Int(500, ge=1, unit="steps",
                       help="time steps per Zarr chunk of the stored snapshots (the "
                            "resumable unit is a segment, see sample.segment_steps)"),
    "divergence_mm": Float(1000.0, gt=0, unit="mm",
                           help="stop with an error when any node moves farther than this "
                                "from rest"),
}
OUTPUTS = CONTRACTS["simulate"]


def _segment(task: dict[str, Any]) -> dict[str, np.ndarray]:
    """Worker: simulate one segment with a fresh FEM (reused factorisations would make the
    round-off depend on which segments the worker simulated before)."""
    model = make_fem(task["robot"], task["divergence_mm"])
    q0, v0 = start_state(model, task["start"], task["q_equilibrium"])
    seg = simulate_segment(model, task["u"], q0, v0, segment=task["segment"],
                           time_offset=task["t0"], run=task["run"])
    return {"q": seg.q, "v": seg.v}


def run(ctx: StageContext) -> None:
    """Simulate every segment of both runs and store the snapshots."""
    p = ctx.params["simulate"]
    robot = ctx.config.robot
    # The equilibrium is a property of the robot, not of the snapshot runs' bound.
    started = time.perf_counter()
    q_eq = equilibrium(make_fem(robot))
    ctx.info["equilibrium_s"] = round(time.perf_counter() - started, 3)
    n_dof, dt = 3 * int(robot.points.shape[0]), float(robot.dt)
    ctx.write_zarr("q_equilibrium", q_eq, units="mm")
    with ctx.inputs["sample"].h5() as f:
        runs = {name: (f[f"{name}/u"][()], f[f"{name}/segment_bounds"][()],
                       f[f"{name}/segment_start"][()]) for name in RUNS}
    tasks, names, places = [], [], []
    arrays: dict[str, dict[str, Any]] = {}
    chunk = int(p["chunk_steps"])
    for name, (u, bounds, starts) in runs.items():
        lengths = bounds[:, 1] - bounds[:, 0]
        state_offset = np.concatenate([[0], np.cumsum(lengths + 1)])
        n_states, n_steps = int(state_offset[-1]), int(u.shape[0])
        step_from = np.arange(n_steps) + np.repeat(np.arange(len(lengths)), lengths)
        ctx.write_zarr(f"{name}/u", u, units="/".join(dict.fromkeys(i.unit for i in robot.inputs)))
        ctx.write_zarr(f"{name}/step_from", step_from, units="1")
        ctx.write_zarr(f"{name}/state_offset", state_offset, units="1")
        ctx.write_zarr(f"{name}/segment_start", starts, units="1")
        arrays[name] = {
            "q": ctx.create_zarr_array(f"{name}/q", (n_states, n_dof), "float64",
                                       chunks=(chunk, n_dof), units="mm",
                                       **snapshot_codecs()),
            "v": ctx.create_zarr_array(f"{name}/v", (n_states, n_dof), "float64",
                                       chunks=(chunk, n_dof), units="mm/s",
                                       **snapshot_codecs()),
        }
        for s, ((a, b), start) in enumerate(zip(bounds, starts, strict=True)):
            tasks.append({"robot": robot, "divergence_mm": p["divergence_mm"],
                          "start": int(start), "q_equilibrium": q_eq, "u": u[a:b],
                          "segment": s, "t0": float(a * dt), "run": name})
            names.append(f"{name}-{s:05d}")
            places.append((name, int(state_offset[s])))

    def store_segment(i: int, seg: dict[str, np.ndarray]) -> None:
        name, s0 = places[i]
        q, v = seg["q"], seg["v"]
        arrays[name]["q"][s0:s0 + q.shape[0]] = q
        arrays[name]["v"][s0:s0 + v.shape[0]] = v

    started = time.perf_counter()
    ctx.info["simulated_segments"] = ctx.map_chunks(_segment, tasks, names, store_segment,
                                                    desc="simulate")
    ctx.info["simulate_s"] = round(time.perf_counter() - started, 3)
    ctx.info["n_steps"] = {name: int(runs[name][0].shape[0]) for name in RUNS}
    ctx.attrs["dt"] = dt
    ctx.attrs["robot_digest"] = robot.digest


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    steps = art.manifest.get("info", {}).get("n_steps", {})
    return (f"{sum(steps.values()) if steps else '?'} FEM steps "
            f"(POD {steps.get('pod')}, TPWL {steps.get('tpwl')})")


STAGE = Stage("simulate", run, inputs=("sample",), table=TABLE, outputs=OUTPUTS, uses=("robot",),
              summary=summary, description="FEM snapshots of the input runs (Zarr)")
