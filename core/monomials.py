"""Monomial features: exponent tables, their evaluation and their Jacobian.

A monomial of n variables is ``prod_i x_i ** e_i``; a set of p of them is a table of
exponents (p, n). :func:`monomial_exponents` builds the table of every monomial in a degree
range in graded order (degree by degree, lexicographic within a degree); the SSM's φ
(degrees 1 to ``order``) and the Koopman lift (degrees 0 to ``degree``, the constant first)
are both such tables, so the order fixes what the stored ``exponents`` rows mean.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

__all__ = ["monomial_exponents", "monomial_jacobian", "monomials"]


def monomial_exponents(n_vars: int, max_degree: int = 3, min_degree: int = 1) -> np.ndarray:
    """Exponents of all monomials of ``n_vars`` variables with degree in a range.

    Graded order: all monomials of degree ``min_degree`` first, then the next degree; within
    a degree, lexicographic in the variable indices. With ``min_degree=1`` the first
    ``n_vars`` rows are the unit vectors (the coordinates themselves, in order).

    Parameters
    ----------
    n_vars : int
        Number of variables n (>= 1).
    max_degree, min_degree : int
        Degree range, ``0 <= min_degree <= max_degree``; degree 0 is the constant.

    Returns
    -------
    ndarray of int64, shape (p, n)
        p = sum over the degrees g of C(n + g - 1, g); 83 for n = 6, degrees 1 to 3.
    """
    n_vars, max_degree, min_degree = int(n_vars), int(max_degree), int(min_degree)
    if n_vars < 1:
        raise ValueError(f"n_vars: must be >= 1, got {n_vars}")
    if not 0 <= min_degree <= max_degree:
        raise ValueError(f"degrees: need 0 <= min_degree <= max_degree, got min_degree "
                         f"{min_degree}, max_degree {max_degree}")
    rows = []
    for degree in range(min_degree, max_degree + 1):
        for combo in itertools.combinations_with_replacement(range(n_vars), degree):
            rows.append(np.bincount(np.asarray(combo, dtype=np.int64), minlength=n_vars))
    return np.asarray(rows, dtype=np.int64).reshape(len(rows), n_vars)


def _powers(x: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """``x_i ** exponents[k, i]``, shape (..., p, n), from a table of integer powers."""
    top = int(exponents.max(initial=0))
    table = np.ones(x.shape + (top + 1,))                       # (..., n, top + 1)
    for e in range(1, top + 1):
        table[..., e] = table[..., e - 1] * x
    return table[..., np.arange(x.shape[-1]), exponents]        # (..., p, n)


@functools.lru_cache(maxsize=64)
def _plan(key: bytes, p: int, n: int) -> tuple[int, list, np.ndarray]:
    """Evaluation plan of the monomials with exponents ``key`` (int64 bytes of (p, n)).

    Every monomial of degree g >= 2 of the full graded set is a monomial of degree g - 1
    times one variable, so the full set costs one product per degree; the requested rows
    are then picked from it.
    """
    exps = np.frombuffer(key, dtype=np.int64).reshape(p, n)
    if np.any(exps < 0):
        raise ValueError("exponents: must be >= 0")
    top = int(exps.sum(axis=1).max(initial=0))
    full = monomial_exponents(n, top, 0)
    index = {tuple(row): i for i, row in enumerate(full.tolist())}
    degree = full.sum(axis=1)
    unit = np.eye(n, dtype=np.int64)
    steps = []
    for g in range(2, top + 1):
        rows = np.flatnonzero(degree == g)
        var = np.array([np.flatnonzero(full[i])[-1] for i in rows])
        parent = np.array([index[tuple(full[i] - unit[j])] for i, j in zip(rows, var,
                                                                          strict=True)])
        steps.append((int(rows[0]), int(rows[-1]) + 1, parent, var))
    select = np.array([index[tuple(row)] for row in exps.tolist()], dtype=np.intp)
    return full.shape[0], steps, select


def _monomials(x: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """:func:`monomials` without the argument checks (x float, exponents int64 (p, n))."""
    n_full, steps, select = _plan(exponents.tobytes(), *exponents.shape)
    n = x.shape[-1]
    F = np.empty(x.shape[:-1] + (n_full,))
    F[..., 0] = 1.0
    F[..., 1:n + 1] = x
    for a, b, parent, var in steps:
        F[..., a:b] = F[..., parent] * x[..., var]
    return F[..., select]


def _check_features(x: np.ndarray, exponents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=float)
    exponents = np.ascontiguousarray(exponents, dtype=np.int64)
    if exponents.ndim != 2 or x.ndim < 1 or x.shape[-1] != exponents.shape[1]:
        raise ValueError(f"x: last axis must match exponents (p, n) = {exponents.shape}, got "
                         f"x of shape {x.shape}")
    if np.any(exponents < 0):
        raise ValueError("exponents: must be >= 0")
    return x, exponents


def monomials(x: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Evaluate φ_k(x) = prod_i x_i ** exponents[k, i].

    Parameters
    ----------
    x : ndarray, shape (..., n)
    exponents : ndarray of int, shape (p, n)

    Returns
    -------
    ndarray, shape (..., p)
    """
    x, exponents = _check_features(x, exponents)
    return _monomials(x, exponents)


def monomial_jacobian(x: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Analytic Jacobian ∂φ_k/∂x_j of :func:`monomials`.

    ∂φ_k/∂x_j = e_kj x_j^(e_kj - 1) prod_{i != j} x_i^e_ki, the product over i != j taken
    from prefix and suffix products (no division, so exact at x_j = 0).

    Parameters
    ----------
    x : ndarray, shape (..., n)
    exponents : ndarray of int, shape (p, n)

    Returns
    -------
    ndarray, shape (..., p, n)
    """
    x, exponents = _check_features(x, exponents)
    G = _powers(x, exponents)                                    # x_i^e_ki
    Gd = _powers(x, np.maximum(exponents - 1, 0))                # x_j^(e_kj - 1)
    ones = np.ones(G.shape[:-1] + (1,))
    left = np.concatenate([ones, np.cumprod(G[..., :-1], axis=-1)], axis=-1)
    right = np.concatenate([np.cumprod(G[..., :0:-1], axis=-1)[..., ::-1], ones], axis=-1)
    return exponents * Gd * left * right
