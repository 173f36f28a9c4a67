"""Dense BLAS and LAPACK kernels callable from numba-compiled code.

The routines are SciPy's (``scipy.linalg.cython_blas`` / ``cython_lapack``: the BLAS that
SciPy itself links). Their addresses are looked up once, in Python, and passed to the
compiled functions as an array of integers (:func:`addresses`); :func:`call` then calls an
address through a plain C function pointer. Nothing machine-specific is compiled into the
functions that use them, so numba's on-disk cache stays valid.

All arguments are passed by reference, Fortran style: every wrapper below takes its scalar
arguments through a small workspace (:func:`workspace`), and matrices as (array, offset)
pairs, column-major with a leading dimension.

The BLAS's own threads are the caller's to fix (see :func:`single_threaded`): a
factorisation is bit-for-bit reproducible for a given machine, BLAS build and thread count.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numba as nb
import numpy as np
import scipy.linalg.cython_blas as _cython_blas
import scipy.linalg.cython_lapack as _cython_lapack
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["DGEMM", "DPOTRF", "DSYRK", "DTRSM", "addresses", "call", "dgemm_tn", "dpotrf_u",
           "dsyrk_lt", "dtrsm_lutn", "single_threaded", "workspace"]

#: Positions in the array of :func:`addresses`.
DGEMM, DSYRK, DTRSM, DPOTRF = range(4)

_ROUTINES = ((_cython_blas, "dgemm"), (_cython_blas, "dsyrk"), (_cython_blas, "dtrsm"),
             (_cython_lapack, "dpotrf"))

# The character arguments, at these positions of the workspace's char array.
_N, _T, _L, _U = range(4)


def _capsule_address(module: object, name: str) -> int:
    """The C function pointer exported by a Cython module under ``name``."""
    capsule = module.__pyx_capi__[name]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype = ctypes.c_char_p
    get_name.argtypes = [ctypes.py_object]
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype = ctypes.c_void_p
    get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    return int(get_pointer(capsule, get_name(capsule)))


_ADDRESSES: np.ndarray | None = None


def addresses() -> np.ndarray:
    """Addresses of dgemm, dsyrk, dtrsm and dpotrf (indices :data:`DGEMM` …), int64."""
    global _ADDRESSES
    if _ADDRESSES is None:
        _ADDRESSES = np.array([_capsule_address(m, name) for m, name in _ROUTINES], np.int64)
    return _ADDRESSES


def workspace() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scalar argument storage of the wrappers: (chars uint8 (4,), ints int32 (8,),
    doubles float64 (2,))."""
    return (np.frombuffer(b"NTLU", np.uint8).copy(), np.zeros(8, np.int32),
            np.zeros(2, np.float64))


_lock = threading.Lock()
_state: dict[str, Any] = {"controller": None, "limit": None, "users": 0}


@contextmanager
def single_threaded() -> Iterator[None]:
    """Context in which every BLAS of the process runs on one thread (threadpoolctl).

    The one guard of the package: the supernodal factorisation holds it so that a factor is
    bit-for-bit reproducible, and the online control loop (and tests of its kernels) so that
    products of small matrices do not wait for waking BLAS threads.

    The setting is process-wide: overlapping contexts (in several threads) share one limit,
    set by the first to enter and restored by the last to leave.
    """
    from threadpoolctl import ThreadpoolController

    with _lock:
        if _state["users"] == 0:
            if _state["controller"] is None:
                _state["controller"] = ThreadpoolController()
            _state["limit"] = _state["controller"].limit(limits=1, user_api="blas")
        _state["users"] += 1
    try:
        yield
    finally:
        with _lock:
            _state["users"] -= 1
            if _state["users"] == 0:
                _state["limit"].restore_original_limits()
                _state["limit"] = None


@intrinsic
def call(typingctx, fn, args):  # noqa: ANN001, ANN201, ARG001 - numba's intrinsic protocol
    """``fn(*args)``: call the C function at address ``fn`` (an integer) with the
    pointer arguments ``args`` (a tuple of integer addresses); returns nothing."""
    if not isinstance(fn, types.Integer) or not isinstance(args, types.BaseTuple):
        return None
    if not all(isinstance(t, types.Integer) for t in args):
        return None
    count = len(args)

    def codegen(context, builder, signature, llargs):  # noqa: ANN001, ANN202, ARG001
        addr, tup = llargs
        ptr = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [ptr] * count)
        target = builder.inttoptr(context.cast(builder, addr, fn, types.int64),
                                  fnty.as_pointer())
        values = []
        for j in range(count):
            v = context.cast(builder, builder.extract_value(tup, j), args[j], types.int64)
            values.append(builder.inttoptr(v, ptr))
        builder.call(target, values)
        return context.get_dummy_value()

    return types.void(fn, args), codegen


@nb.njit(cache=True, inline="always")
def _at(a: np.ndarray, offset: int) -> int:
    """Address of ``a[offset]`` (a one-dimensional contiguous array)."""
    return np.int64(a.ctypes.data) + np.int64(offset) * np.int64(a.itemsize)


@nb.njit(cache=True, inline="always")
def dgemm_tn(fns: np.ndarray, cw: np.ndarray, iw: np.ndarray, dw: np.ndarray,
             m: int, n: int, k: int, alpha: float, a: np.ndarray, ia: int, lda: int,
             b: np.ndarray, ib: int, ldb: int, beta: float, c: np.ndarray, ic: int,
             ldc: int) -> None:
    """C ← α Aᵀ B + β C; A (k × m), B (k × n), C (m × n), column-major at the offsets."""
    iw[0] = m
    iw[1] = n
    iw[2] = k
    iw[3] = lda
    iw[4] = ldb
    iw[5] = ldc
    dw[0] = alpha
    dw[1] = beta
    call(fns[DGEMM], (_at(cw, _T), _at(cw, _N), _at(iw, 0), _at(iw, 1), _at(iw, 2),
                      _at(dw, 0), _at(a, ia), _at(iw, 3), _at(b, ib), _at(iw, 4),
                      _at(dw, 1), _at(c, ic), _at(iw, 5)))


@nb.njit(cache=True, inline="always")
def dsyrk_lt(fns: np.ndarray, cw: np.ndarray, iw: np.ndarray, dw: np.ndarray,
             n: int, k: int, alpha: float, a: np.ndarray, ia: int, lda: int, beta: float,
             c: np.ndarray, ic: int, ldc: int) -> None:
    """Lower triangle of C ← α Aᵀ A + β C; A (k × n), C (n × n), column-major."""
    iw[0] = n
    iw[1] = k
    iw[2] = lda
    iw[3] = ldc
    dw[0] = alpha
    dw[1] = beta
    call(fns[DSYRK], (_at(cw, _L), _at(cw, _T), _at(iw, 0), _at(iw, 1), _at(dw, 0),
                      _at(a, ia), _at(iw, 2), _at(dw, 1), _at(c, ic), _at(iw, 3)))


@nb.njit(cache=True, inline="always")
def dtrsm_lutn(fns: np.ndarray, cw: np.ndarray, iw: np.ndarray, dw: np.ndarray,
               m: int, n: int, a: np.ndarray, ia: int, lda: int, b: np.ndarray, ib: int,
               ldb: int) -> None:
    """B ← U⁻ᵀ B; U (m × m) upper triangular, B (m × n), column-major."""
    iw[0] = m
    iw[1] = n
    iw[2] = lda
    iw[3] = ldb
    dw[0] = 1.0
    call(fns[DTRSM], (_at(cw, _L), _at(cw, _U), _at(cw, _T), _at(cw, _N), _at(iw, 0),
                      _at(iw, 1), _at(dw, 0), _at(a, ia), _at(iw, 2), _at(b, ib),
                      _at(iw, 3)))


@nb.njit(cache=True, inline="always")
def dpotrf_u(fns: np.ndarray, cw: np.ndarray, iw: np.ndarray, n: int, a: np.ndarray,
             ia: int, lda: int) -> int:
    """A = Uᵀ U in place (upper triangle, column-major, n × n); returns LAPACK's info
    (0, or the 1-based column of the first non-positive pivot)."""
    iw[0] = n
    iw[1] = lda
    iw[2] = 0
    call(fns[DPOTRF], (_at(cw, _U), _at(iw, 0), _at(a, ia), _at(iw, 1), _at(iw, 2)))
    return iw[2]
