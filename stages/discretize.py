"""Stage ``discretize``: exact zero-order hold of the affine models (method.md §5).

For x' = A x + B u + d with u held over [0, h]:

    expm([[A, B, d], [0, 0, 0]] h) = [[A_d, B_d, d_d], [0, I, 0], [0, 0, 1]]

The reduced Diamond is very stiff (eigenvalues down to about -7e5 1/s), which the scaling
and squaring of ``scipy.linalg.expm`` handles; no explicit integration is involved.
"""

from __future__ import annotations

import numpy as np
from softrom.runtime.model import zoh as runtime_zoh
from softrom.stages.errors import StageError


def zoh(A: np.ndarray, B: np.ndarray, d: np.ndarray, h: float
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of a batch of affine models.

    Parameters
    ----------
    A : ndarray, shape (N, n, n) or (n, n)
        Continuous state matrices, 1/s.
    B : ndarray, shape (N, n, m) or (n, m)
    d : ndarray, shape (N, n) or (n,)
    h : float
        Hold time, s (> 0).

    Returns
    -------
    A_d : ndarray, shape like A
    B_d : ndarray, shape like B
    d_d : ndarray, shape like d
        ``x_{k+1} = A_d x_k + B_d u_k + d_d``.
    """
    if not (np.isfinite(h) and h > 0):
        raise StageError("discretize.rates", f"a rate must be a positive time step, got {h!r}")
    single = np.ndim(A) == 2
    A = np.asarray(A)[None] if single else np.asarray(A)
    B = np.asarray(B)[None] if single else np.asarray(B)
    d = np.asarray(d)[None] if single else np.asarray(d)
    N, n, _ = A.shape
    if B.ndim != 3 or B.shape[:2] != (N, n) or d.shape != (N, n):
        raise StageError("discretize", f"inconsistent shapes A {A.shape}, B {B.shape}, "
                         f"d {d.shape}")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B)) and np.all(np.isfinite(d))):
        bad = int(np.flatnonzero(~(np.isfinite(A).all(axis=(1, 2))
                                   & np.isfinite(B).all(axis=(1, 2))
                                   & np.isfinite(d).all(axis=1)))[0])
        raise StageError("discretize", f"point {bad} has non-finite model matrices")
    # The runtime's ZOH, so the controller's models are discretised by the very same code.
    Ad, Bd, dd = runtime_zoh(A, B, d, h)
    if single:
        return Ad[0].copy(), Bd[0].copy(), dd[0].copy()
    return np.ascontiguousarray(Ad), np.ascontiguousarray(Bd), np.ascontiguousarray(dd)


def rate_group(h: float) -> str:
    """HDF5 group name of a rate (design.md): ``f"dt_{h:g}"``."""
    return f"dt_{h:g}"
