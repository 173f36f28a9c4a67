"""Stage ``validate``: open-loop prediction of the PWA ROM against the FEM.

Both start from the unactuated static equilibrium at rest and receive the same seeded
random smooth input sequence (not used for building). The ROM steps
``x_{k+1} = A_i x_k + B_i u_k + d_i`` with i the nearest point in the W-norm, at the FEM's
time step; the end-effector position is read back through C_z, z_ref.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.outputs import project
from softrom.core.pwa import PointMetric, pwa_rollout
from softrom.core.schema import Float, Int
from softrom.core.zoh import zoh
from softrom.stages.base import Stage, StageContext
from softrom.stages.sample import smooth_random_inputs
from softrom.stages.simulate import make_fem
from softrom.store import Artifact


@dataclass(frozen=True)
class Validation:
    """Open-loop comparison.

    Attributes
    ----------
    t : (T + 1,) s.  ee_fem, ee_rom : (T + 1, 3) end-effector positions, mm.
    rms_mm, max_mm : position error norm over the run, mm.
    """

    t: np.ndarray
    ee_fem: np.ndarray
    ee_rom: np.ndarray
    rms_mm: float
    max_mm: float


def compare(t: np.ndarray, ee_fem: np.ndarray, ee_rom: np.ndarray) -> Validation:
    """Error statistics of two end-effector trajectories (T + 1, 3), mm."""
    err = np.linalg.norm(ee_fem - ee_rom, axis=1)
    return Validation(t=t, ee_fem=ee_fem, ee_rom=ee_rom, rms_mm=float(np.sqrt(np.mean(err**2))),
                      max_mm=float(err.max()))


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "duration": Float(10.0, gt=0, unit="s", help="length of the open-loop validation run"),
    "seed": Int(0, ge=0, help="seed of the random validation input"),
}
OUTPUTS = CONTRACTS["validate"]


def run(ctx: StageContext) -> None:
    """Simulate FEM and PWA ROM open loop from the equilibrium under an unseen input."""
    p = ctx.params["validate"]
    robot = ctx.config.robot
    dt = float(robot.dt)
    n = int(math.ceil(p["duration"] / dt - 1e-9))
    upper = robot.input_upper
    u = smooth_random_inputs(upper, n, dt, p["seed"])
    z = ctx.inputs["simulate"].zarr()
    q_eq = np.asarray(z["q_equilibrium"][...])
    with ctx.inputs["pod"].h5() as f:
        U, q_ref, C_z, z_ref = f["basis"][()], f["q_ref"][()], f["C_z"][()], f["z_ref"][()]
    with ctx.inputs["tpwl"].h5() as f:
        pts, A, B, d = f["x"][()], f["A_c"][()], f["B_c"][()], f["d_c"][()]
        weights = f.attrs["metric_weights"]
    model = make_fem(robot, ctx.params["simulate"]["divergence_mm"])
    ee = int(robot.end_effector)
    bar = ctx.progress(total=n, desc="validate (FEM)")

    def advance(k: int, q: np.ndarray, v: np.ndarray) -> None:
        if k:
            bar.update(1)

    try:
        Q, _ = model.simulate(u, q_eq, None, nodes=np.array([ee]), callback=advance)
    finally:
        bar.close()
    ee_fem = Q[:, 0, :]
    Ad, Bd, dd = zoh(A, B, d, dt)
    x0 = project(U, q_eq, np.zeros_like(q_eq), q_ref)
    x, active = pwa_rollout(x0, u, PointMetric(pts, weights), Ad, Bd, dd)
    ee_rom = (x @ C_z.T + z_ref)[:, 3:6]
    res = compare(np.arange(n + 1) * dt, ee_fem, ee_rom)
    ctx.write("t", res.t, units="s")
    ctx.write("u", u, units="/".join(dict.fromkeys(i.unit for i in robot.inputs)))
    ctx.write("ee_fem", res.ee_fem, units="mm")
    ctx.write("ee_rom", res.ee_rom, units="mm")
    ctx.write("active_point", active, units="1")
    ctx.attrs.update(rms_mm=res.rms_mm, max_mm=res.max_mm, duration=n * dt)
    ctx.info.update(rms_mm=res.rms_mm, max_mm=res.max_mm, duration_s=n * dt,
                    points_used=int(np.unique(active).size))


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"open-loop end-effector error over {i.get('duration_s', 0):g} s: RMS "
            f"{i.get('rms_mm', float('nan')):.3g} mm, max {i.get('max_mm', float('nan')):.3g} mm")


STAGE = Stage("validate", run, inputs=("simulate", "pod", "tpwl"), table=TABLE, outputs=OUTPUTS,
              uses=("simulate.divergence_mm", "robot"), summary=summary,
              description="open-loop ROM vs FEM on an unseen input")
