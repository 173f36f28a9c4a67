"""Exact zero-order-hold discretisation of affine models.

For x' = A x + B u + d with u held over [0, h]::

    expm([[A, B, d], [0, 0, 0]] h) = [[A_d, B_d, d_d], [0, I, 0], [0, 0, 1]]

Reduced soft-robot models are very stiff (eigenvalues far below -1e5 1/s), which the
scaling and squaring of :func:`scipy.linalg.expm` handles; no explicit scheme would do.
"""

from __future__ import annotations

import numpy as np

__all__ = ["zoh", "rate_group"]


def zoh(A_c: np.ndarray, B_c: np.ndarray, d_c: np.ndarray, dt: float
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``x' = A x + B u + d``.

    Parameters
    ----------
    A_c : ndarray, shape (..., n, n)
        Continuous state matrices, 1/s.
    B_c : ndarray, shape (..., n, m)
    d_c : ndarray, shape (..., n)
    dt : float
        Sampling time (s).

    Returns
    -------
    A_d, B_d, d_d : ndarrays of shapes (..., n, n), (..., n, m), (..., n)
        ``x_{k+1} = A_d x_k + B_d u_k + d_d``.
    """
    import scipy.linalg  # on first use: stating keys never needs it
    A_c = np.asarray(A_c, dtype=float)
    B_c = np.asarray(B_c, dtype=float)
    d_c = np.asarray(d_c, dtype=float)
    n, m = B_c.shape[-2], B_c.shape[-1]
    lead = A_c.shape[:-2]
    big = np.zeros(lead + (n + m + 1, n + m + 1))
    big[..., :n, :n] = A_c
    big[..., :n, n:n + m] = B_c
    big[..., :n, n + m] = d_c
    E = scipy.linalg.expm(big * dt)
    return E[..., :n, :n], E[..., :n, n:n + m], E[..., :n, n + m]


def rate_group(h: float) -> str:
    """Name of the HDF5 group holding the models discretised at ``h`` s: ``f"dt_{h:g}"``."""
    return f"dt_{h:g}"
