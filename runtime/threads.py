"""Keep BLAS single-threaded in the control loop.

The online kernels are products of small matrices (the reduced state's size); on such
sizes a multi-threaded BLAS spends more time waking threads than computing.
:func:`single_threaded_blas` limits the BLAS pools for a block of code, with
``threadpoolctl`` when it is installed (otherwise it is a no-op and the caller can set
``OPENBLAS_NUM_THREADS=1`` before starting Python).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

__all__ = ["single_threaded_blas"]


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[bool]:
    """Context in which BLAS uses one thread; yields whether the limit could be applied."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional dependency
        yield False
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield True
