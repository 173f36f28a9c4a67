"""Products with a tall matrix kept in single precision, accumulated in double.

The ECSW weight fit (:mod:`softrom.stages.ecsw`) holds one row per training state and mode
and one column per element: on a fine mesh that matrix is the largest thing any stage holds.
Kept as float32 it takes half the memory; every product with it is formed here in float64,
one pass over its rows, so no float64 copy of it is ever made and the sums keep the digits
a float64 matrix would give them.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["transposed_product"]


@nb.njit(cache=True, nogil=True)
def _transposed_product(G: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    out[:] = 0.0
    for i in range(G.shape[0]):
        vi = v[i]
        if vi != 0.0:
            row = G[i]
            for j in range(row.shape[0]):
                out[j] += row[j] * vi


def transposed_product(G: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Gᵀ v in float64.

    Parameters
    ----------
    G : ndarray, shape (n, E), float32 or float64, C-contiguous
    v : ndarray, shape (n,)

    Returns
    -------
    ndarray, shape (E,), float64
    """
    if G.ndim != 2 or not G.flags.c_contiguous or G.dtype not in (np.float32, np.float64):
        raise ValueError(f"transposed_product needs a C-contiguous float32/float64 matrix, "
                         f"not {G.dtype} of shape {G.shape}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    if v.shape != (G.shape[0],):
        raise ValueError(f"transposed_product: v has shape {v.shape}, G {G.shape}")
    out = np.empty(G.shape[1])
    _transposed_product(G, v, out)
    return out
