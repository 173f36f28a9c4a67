"""Stage ``decay``: free decays of the robot, the data an SSM's chart and flow are fitted on.

Each trajectory starts at rest in a deformed state and is let go with no input; the end
effector's position (minus its unactuated equilibrium) is recorded every FEM step.

Recipes (``decay.recipe``):

* ``"release"`` — any robot: hold a seeded random constant input (each actuator uniform in
  ``[0, input_fraction · limit]``) for ``hold_s`` from the static equilibrium, then release.
* ``"modes"`` — start from ``q_eq + s Σ_i d_i φ_i`` over the first ``modes`` linear
  vibration modes φ_i of the equilibrium (K φ = ω² M φ), every sign pattern
  d ∈ {−1, 0, 1}^modes except 0, one trajectory per pattern and per entry of
  ``amplitudes_mm`` (s scales the pattern so the end effector moves that far).

The segments are simulated in parallel and resumably (one chunk per trajectory), each by its
own fresh FEM, so the result does not depend on the number of jobs. The equilibrium is the
``simulate`` artifact's, so nothing already simulated is simulated again.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Float, FloatList, Int, Str
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.simulate import make_fem
from softrom.store import Artifact

__all__ = ["linear_modes", "mode_starts", "STAGE"]


def linear_modes(model: Any, q_eq: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` lowest vibration modes at ``q_eq``: K φ = ω² M φ.

    Returns
    -------
    omega : ndarray, shape (n,)
        Angular frequencies, rad/s, ascending.
    phi : ndarray, shape (3N, n)
        Mass-normalised mode shapes.
    """
    import scipy.sparse.linalg as spla

    lin = model.linearize(q_eq)
    # Shift-invert about 0: the lowest modes of a stiff, well-supported structure.
    w2, phi = spla.eigsh(lin.K.tocsc(), k=n, M=lin.M.tocsc(), sigma=0.0, which="LM")
    order = np.argsort(w2)
    phi = phi[:, order]
    # A deterministic sign: the largest entry of every mode is positive.
    phi *= np.sign(phi[np.argmax(np.abs(phi), axis=0), np.arange(n)])
    return np.sqrt(np.maximum(w2[order], 0.0)), phi


def mode_starts(phi: np.ndarray, end_effector: int, amplitudes_mm: list[float]
                ) -> list[np.ndarray]:
    """Displacements ``s · Σ d_i φ_i`` of every sign pattern and amplitude (3N,) each.

    ``s`` is chosen per pattern so that the end effector moves ``amplitude`` mm.
    """
    n = phi.shape[1]
    rows = slice(3 * end_effector, 3 * end_effector + 3)
    out = []
    for d in itertools.product((-1.0, 0.0, 1.0), repeat=n):
        if not any(d):
            continue
        shape = phi @ np.asarray(d)
        tip = float(np.linalg.norm(shape[rows]))
        if tip < 1e-12:
            continue
        out.extend(a / tip * shape for a in amplitudes_mm)
    return out


TABLE = {
    "recipe": Str("release", choices=("release", "modes"),
                  help="how each decay starts: release a held random input (any robot) or a "
                       "static deformation along the lowest linear modes"),
    "trajectories": Int(40, ge=2, help="release recipe: number of decays"),
    "input_fraction": Float(1.0, gt=0, le=1, unit="1",
                            help="release recipe: each held input is uniform in [0, this x "
                                 "its limit]"),
    "hold_s": Float(1.0, gt=0, unit="s",
                    help="release recipe: time the input is held before the release"),
    "modes": Int(3, ge=1, le=4, help="modes recipe: number of linear modes combined"),
    "amplitudes_mm": FloatList([10.0, 20.0], min_length=1, gt=0, unit="mm",
                               help="modes recipe: end-effector displacement of each start"),
    "duration_s": Float(3.0, gt=0, unit="s", help="recorded time after the release"),
    "seed": Int(0, ge=0, help="seed of the release recipe's inputs"),
}
OUTPUTS = CONTRACTS["decay"]


def _decay(task: dict[str, Any]) -> dict[str, np.ndarray]:
    """Worker: one decay; returns the end effector's positions after the release (T+1, 3)."""
    model = make_fem(task["robot"], task["divergence_mm"])
    ee = np.array([task["end_effector"]])
    m, steps = model.n_inputs, task["steps"]
    q, v = task["q0"], None
    if task["hold"]:
        Q, V = model.simulate(np.tile(task["u"], (task["hold"], 1)), q)
        q, v = Q[-1], V[-1]
    Q, _ = model.simulate(np.zeros((steps, m)), q, v, nodes=ee)
    return {"ee": Q[:, 0, :]}


def run(ctx: StageContext) -> None:
    """Simulate every decay and store the end-effector trajectories."""
    p = ctx.params["decay"]
    robot = ctx.config.robot
    dt = float(robot.dt)
    z = ctx.inputs["simulate"].zarr()
    q_eq = np.asarray(z["q_equilibrium"][...])
    ee = int(robot.end_effector)
    limits = robot.input_upper
    steps = int(math.ceil(p["duration_s"] / dt - 1e-9))
    hold = int(math.ceil(p["hold_s"] / dt - 1e-9))
    base = {"robot": robot, "divergence_mm": ctx.params["simulate"]["divergence_mm"],
            "end_effector": ee, "steps": steps}
    if p["recipe"] == "release":
        rng = np.random.default_rng(p["seed"])
        inputs = rng.uniform(0.0, 1.0, (p["trajectories"], limits.size)) * limits \
            * p["input_fraction"]
        tasks = [{**base, "q0": q_eq, "u": u, "hold": hold} for u in inputs]
    else:
        started = time.perf_counter()
        omega, phi = linear_modes(make_fem(robot), q_eq, p["modes"])
        ctx.info["modes_s"] = round(time.perf_counter() - started, 3)
        ctx.write("omega", omega, units="rad/s")
        starts = mode_starts(phi, ee, p["amplitudes_mm"])
        if not starts:
            raise StageError("decay.modes", "no mode moves the end effector")
        inputs = np.zeros((len(starts), limits.size))
        tasks = [{**base, "q0": q_eq + s, "u": None, "hold": 0} for s in starts]
    n = len(tasks)
    traj = np.empty((n, steps + 1, 3))

    def keep(i: int, arrays: dict[str, np.ndarray]) -> None:
        traj[i] = arrays["ee"]

    started = time.perf_counter()
    ctx.info["simulated"] = ctx.map_chunks(_decay, tasks, [f"decay-{i:05d}" for i in range(n)],
                                           keep, desc="decay")
    ctx.info["simulate_s"] = round(time.perf_counter() - started, 3)
    ee_eq = q_eq[3 * ee:3 * ee + 3]
    ctx.write("ee", traj - ee_eq, units="mm")
    ctx.write("ee_equilibrium", ee_eq, units="mm")
    ctx.write("u_hold", inputs, units="/".join(dict.fromkeys(i.unit for i in robot.inputs)))
    ctx.attrs.update(dt=dt, recipe=p["recipe"], end_effector=ee)
    travel = np.linalg.norm(traj[:, 0] - ee_eq, axis=1)
    ctx.info.update(trajectories=n, steps=steps, recipe=p["recipe"],
                    start_mm_max=float(travel.max()), start_mm_min=float(travel.min()))


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"{i.get('trajectories')} decays ({i.get('recipe')}) of {i.get('steps')} steps, "
            f"start {i.get('start_mm_min', float('nan')):.3g}–"
            f"{i.get('start_mm_max', float('nan')):.3g} mm from the equilibrium")


STAGE = Stage("decay", run, inputs=("simulate",), table=TABLE, outputs=OUTPUTS,
              uses=("simulate.divergence_mm", "robot"), summary=summary,
              description="free decays of the end effector (SSM data)")
