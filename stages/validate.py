"""Stage ``validate``: open-loop prediction of the PWA ROM against the FEM.

Both start from the unactuated static equilibrium at rest and receive the same seeded
random smooth input sequence (not used for building). The ROM steps
``x_{k+1} = A_i x_k + B_i u_k + d_i`` with i the nearest point in the W-norm, at the FEM's
time step; the end-effector position is read back through C_z, z_ref.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def pwa_rollout(x0: np.ndarray, u: np.ndarray, points: np.ndarray, weights: np.ndarray,
                A: np.ndarray, B: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop simulation of a piecewise-affine model.

    Parameters
    ----------
    x0 : (2r,) start.  u : (T, m) inputs, mN.  points : (N, 2r) linearisation points.
    weights : (2r,) diagonal of the nearest-point metric W.
    A : (N, 2r, 2r).  B : (N, 2r, m).  d : (N, 2r) discrete models at the input's step.

    Returns
    -------
    x : (T + 1, 2r) states.  active : (T,) int index of the point used at each step.
    """
    sw = np.sqrt(weights)
    pw = points * sw
    x = np.empty((u.shape[0] + 1, x0.size))
    x[0] = x0
    active = np.empty(u.shape[0], dtype=np.int64)
    for k in range(u.shape[0]):
        i = int(np.argmin(np.sum((pw - x[k] * sw) ** 2, axis=1)))
        active[k] = i
        x[k + 1] = A[i] @ x[k] + B[i] @ u[k] + d[i]
    return x, active


def compare(t: np.ndarray, ee_fem: np.ndarray, ee_rom: np.ndarray) -> Validation:
    """Error statistics of two end-effector trajectories (T + 1, 3), mm."""
    err = np.linalg.norm(ee_fem - ee_rom, axis=1)
    return Validation(t=t, ee_fem=ee_fem, ee_rom=ee_rom, rms_mm=float(np.sqrt(np.mean(err**2))),
                      max_mm=float(err.max()))
