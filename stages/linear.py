"""Stage ``linear``: the single-point ROM of the ROMPC baseline (method.md §8).

One linearisation at the unactuated static equilibrium, in the POD basis, discretised at
every rate; at the feedback rate a single LQR gain (R = ``lqr_r_weight`` I) and a
Luenberger observer gain from the dual DARE (Q_L = C_z^T Q C_z, R_L = ``observer_r_weight``
I on the measured outputs y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from softrom.stages.discretize import zoh
from softrom.stages.lqr import dare_gain, observer_gain
from softrom.stages.tpwl import ReducedPoint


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
