"""Stage ``lqr``: the LQR gain schedule.

For every linearisation point i the discrete model (A_d, B_d) at the feedback rate gets the
infinite-horizon gain ``G_i = -(B_d^T P B_d + R)^{-1} B_d^T P A_d`` with P the stabilising
solution of the discrete algebraic Riccati equation (DARE) for ``Q_G = C_z^T Q C_z`` (Q on
the tracked coordinates, ``control.track``) and ``R_G = R``. Online the feedback is
``u = u* + G_i (x_hat - x*)``.
"""

from __future__ import annotations

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.riccati import RiccatiError, lqr_gain
from softrom.core.riccati import observer_gain as _observer_gain
from softrom.core.schema import Float
from softrom.core.weights import output_weight
from softrom.core.zoh import rate_group
from softrom.stages.base import Stage, StageContext
from softrom.stages.discretize import rate_check
from softrom.stages.errors import StageError

# The Riccati solvers are softrom.core.riccati's (one implementation for the offline stages
# and the online code); this stage adds the config keys to its errors.
__all__ = ["dare_gain", "gain_schedule", "observer_gain", "output_weight", "STAGE"]


def dare_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
              key: str = "lqr") -> tuple[np.ndarray, np.ndarray]:
    """Stabilising DARE solution and LQR gain of one discrete model.

    :func:`softrom.core.riccati.lqr_gain` (Schur method) with its error named by the
    config key ``key``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    Q : ndarray, shape (n, n)
        State weight (positive semidefinite).
    R : ndarray, shape (m, m)
        Input weight (positive definite).
    key
        Config key the error names.

    Returns
    -------
    G : ndarray, shape (m, n)
        Gain (sign included: ``u = G x``).
    P : ndarray, shape (n, n)
    """
    try:
        return lqr_gain(A, B, Q, R)
    except RiccatiError as exc:
        raise StageError(key, str(exc)) from exc


def gain_schedule(A: np.ndarray, B: np.ndarray, C_z: np.ndarray, Q: np.ndarray,
                  R: np.ndarray) -> np.ndarray:
    """LQR gain at every point.

    Parameters
    ----------
    A : ndarray, shape (N, 2r, 2r)
    B : ndarray, shape (N, 2r, m)
        Discrete models at the feedback rate.
    C_z : ndarray, shape (6, 2r)
        Reduced end-effector output matrix.
    Q : ndarray, shape (6, 6)
    R : ndarray, shape (m, m)

    Returns
    -------
    ndarray, shape (N, m, 2r)
    """
    # All points at once by doubling; a point it does not settle falls back to the
    # Schur method.
    try:
        return lqr_gain(A, B, C_z.T @ Q @ C_z, R, method="doubling")[0]
    except RiccatiError as exc:
        raise StageError("lqr", str(exc)) from exc


def observer_gain(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                  key: str = "linear.observer_r_weight") -> np.ndarray:
    """Steady-state observer gain L (filter form) from the dual DARE.

    :func:`softrom.core.riccati.observer_gain` (``x = x- + L (y - C x- - y_ref)``) with
    its error named by the config key ``key``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    C : ndarray, shape (p, n)
    Q : ndarray, shape (n, n)
    R : ndarray, shape (p, p)

    Returns
    -------
    ndarray, shape (n, p)
    """
    try:
        return _observer_gain(A, C, Q, R)
    except RiccatiError as exc:
        raise StageError(key, str(exc)) from exc


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "rate": Float(0.01, gt=0, unit="s",
                  help="sampling time of the gain schedule; one of discretize.rates"),
    "q_weight": Float(100.0, ge=0, unit="1/mm^2", help="weight on end-effector x and y"),
    "r_weight": Float(1e-5, gt=0, unit="1/mN^2", help="input weight"),
}
OUTPUTS = CONTRACTS["lqr"]


def run(ctx: StageContext) -> None:
    """The DARE gain of every point at ``lqr.rate``."""
    p = ctx.params["lqr"]
    g = rate_group(p["rate"])
    with ctx.inputs["discretize"].h5() as f:
        if g not in f:
            raise StageError("lqr.rate", f"{p['rate']} s is not one of discretize.rates")
        A, B = f[f"{g}/A"][()], f[f"{g}/B"][()]
    with ctx.inputs["pod"].h5() as f:
        C_z = f["C_z"][()]
    Q = output_weight(p["q_weight"], tuple(ctx.params["control"]["track"]))
    R = p["r_weight"] * np.eye(B.shape[2])
    gains = gain_schedule(A, B, C_z, Q, R)
    ctx.write("gain", gains, units="mN per state unit")
    ctx.write("Q", Q, units="1/mm^2")
    ctx.write("R", R, units="1/mN^2")
    ctx.attrs["dt"] = float(p["rate"])


STAGE = Stage("lqr", run, inputs=("discretize", "pod"), table=TABLE, outputs=OUTPUTS,
              uses=("control.track",), checks=(rate_check("lqr", "rate"),),
              description="DARE gain schedule")
