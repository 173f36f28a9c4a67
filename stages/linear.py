"""Stage ``linear``: the single-point ROM of the ROMPC baseline.

One linearisation at the unactuated static equilibrium, in the POD basis, discretised at
every rate; at the feedback rate a single LQR gain (R = ``lqr_r_weight`` I) and a
Luenberger observer gain from the dual DARE (Q_L = C_z^T Q C_z, R_L = ``observer_r_weight``
I on the measured outputs y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Float
from softrom.core.zoh import rate_group
from softrom.stages.base import Stage, StageContext
from softrom.stages.discretize import rate_check, zoh
from softrom.stages.lqr import dare_gain, observer_gain, output_weight
from softrom.stages.simulate import make_fem
from softrom.stages.tpwl import ReducedPoint, reduce_linearization


@dataclass(frozen=True)
class LinearModel:
    """The ROMPC model.

    Attributes
    ----------
    point : ReducedPoint
        Continuous model at the equilibrium (x is the equilibrium [v; q]).
    discrete : dict[float, tuple[ndarray, ndarray, ndarray]]
        Rate h (s) -> (A (2r, 2r), B (2r, m), d (2r,)).
    gain : ndarray, shape (m, 2r)
        LQR gain at ``feedback_dt``.
    observer_gain : ndarray, shape (2r, 6k)
        Filter-form observer gain at ``feedback_dt`` (``x = x- + L (y - C_y x- - y_ref)``).
    feedback_dt : float
    """

    point: ReducedPoint
    discrete: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]]
    gain: np.ndarray
    observer_gain: np.ndarray
    feedback_dt: float


def linear_model(point: ReducedPoint, rates: list[float], feedback_dt: float,
                 C_z: np.ndarray, C_y: np.ndarray, Q: np.ndarray, lqr_r_weight: float,
                 observer_r_weight: float) -> LinearModel:
    """Discretise the equilibrium model and design its gains.

    Parameters
    ----------
    point
        Reduced model at the equilibrium.
    rates
        Discretisation steps, s; ``feedback_dt`` is added if missing.
    feedback_dt
        Rate of the feedback law and the observer, s.
    C_z : ndarray, shape (6, 2r)
    C_y : ndarray, shape (6k, 2r)
    Q : ndarray, shape (6, 6)
        End-effector weight.
    lqr_r_weight, observer_r_weight
        Scalar input and measurement weights.
    """
    rates = sorted(set(float(h) for h in rates) | {float(feedback_dt)}, reverse=True)
    discrete = {h: zoh(point.A_c, point.B_c, point.d_c, h) for h in rates}
    A, B, _ = discrete[float(feedback_dt)]
    m = B.shape[1]
    QG = C_z.T @ Q @ C_z
    G, _ = dare_gain(A, B, QG, lqr_r_weight * np.eye(m), key="linear.lqr_r_weight")
    L = observer_gain(A, C_y, QG, observer_r_weight * np.eye(C_y.shape[0]))
    return LinearModel(point=point, discrete=discrete, gain=G, observer_gain=L,
                       feedback_dt=float(feedback_dt))


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "lqr_r_weight": Float(1e-4, gt=0, unit="1/mN^2",
                          help="input weight of the single LQR gain (ROMPC)"),
    "observer_r_weight": Float(1e-3, gt=0, unit="1",
                               help="measurement weight of the Luenberger observer "
                                    "(dual DARE)"),
}
OUTPUTS = CONTRACTS["linear"]


def run(ctx: StageContext) -> None:
    """Linearise at the static equilibrium; discretise, LQR gain and observer gain."""
    p = ctx.params
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    q_eq = np.asarray(z["q_equilibrium"][...])
    with ctx.inputs["pod"].h5() as f:
        U, q_ref, C_z, C_y = f["basis"][()], f["q_ref"][()], f["C_z"][()], f["C_y"][()]
    model = make_fem(robot)
    point = reduce_linearization(model.linearize(q_eq), U, q_eq, np.zeros_like(q_eq), q_ref)
    Q = output_weight(p["control"]["q_weight"], tuple(p["control"]["track"]))
    lm = linear_model(point, p["discretize"]["rates"], p["control"]["feedback_dt"], C_z, C_y,
                      Q, p["linear"]["lqr_r_weight"], p["linear"]["observer_r_weight"])
    ctx.write("x", point.x, units="mm/s, mm")
    ctx.write("u", np.zeros(len(robot.inputs)),
              units="/".join(dict.fromkeys(i.unit for i in robot.inputs)))
    ctx.write("A_c", point.A_c, units="1/s")
    ctx.write("B_c", point.B_c, units="1/(kg s)")
    ctx.write("d_c", point.d_c, units="mm/s^2")
    for h, (A, B, d) in lm.discrete.items():
        g = rate_group(h)
        ctx.write(f"{g}/A", A, units="1")
        ctx.write(f"{g}/B", B, units="1/kg s")
        ctx.write(f"{g}/d", d, units="mm/s, mm")
        ctx.h5()[g].attrs["dt"] = float(h)
    g = rate_group(lm.feedback_dt)
    ctx.write(f"{g}/gain", lm.gain, units="mN per state unit")
    ctx.write(f"{g}/observer_gain", lm.observer_gain, units="1")
    ctx.attrs["feedback_dt"] = lm.feedback_dt


STAGE = Stage("linear", run, inputs=("simulate", "pod"), table=TABLE, outputs=OUTPUTS,
              uses=("discretize.rates", "control.feedback_dt", "control.q_weight", "control.track",
                    "robot"),
              checks=(rate_check("control", "feedback_dt"),),
              description="single equilibrium ROM of the ROMPC baseline")
