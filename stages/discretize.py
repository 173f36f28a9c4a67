"""Stage ``discretize``: exact zero-order hold of every point's affine model at every rate.

The exponentiation is :func:`softrom.core.zoh.zoh`, the very code the online controller
uses; this stage checks its inputs and names the offending point.
"""

from __future__ import annotations

import math

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import FloatList
from softrom.core.zoh import rate_group
from softrom.core.zoh import zoh as exact_zoh
from softrom.stages.base import Check, Stage, StageContext
from softrom.stages.errors import StageError

__all__ = ["zoh", "rate_group", "STAGE"]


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
    Ad, Bd, dd = exact_zoh(A, B, d, h)
    if single:
        return Ad[0].copy(), Bd[0].copy(), dd[0].copy()
    return np.ascontiguousarray(Ad), np.ascontiguousarray(Bd), np.ascontiguousarray(dd)


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "rates": FloatList([0.05, 0.01], min_length=1, gt=0, unit="s",
                       help="zero-order-hold sampling times"),
}
OUTPUTS = CONTRACTS["discretize"]


def _distinct_rates(tables: dict) -> str | None:
    rates = tables["discretize"]["rates"]
    if len({rate_group(r) for r in rates}) != len(rates):
        return f"discretize.rates: rates must be distinct, got {rates}"
    return None


def rate_check(table: str, key: str) -> Check:
    """A check that ``[table] key`` is one of ``discretize.rates``."""
    def check(tables: dict) -> str | None:
        rates = tables["discretize"]["rates"]
        value = tables[table][key]
        if not any(math.isclose(value, r, rel_tol=1e-12) for r in rates):
            return f"{table}.{key}: must be one of discretize.rates {rates}, got {value}"
        return None
    return check


def run(ctx: StageContext) -> None:
    """ZOH of every TPWL point at every rate."""
    rates = ctx.params["discretize"]["rates"]
    with ctx.inputs["tpwl"].h5() as f:
        A, B, d = f["A_c"][()], f["B_c"][()], f["d_c"][()]
    for h in rates:
        Ad, Bd, dd = zoh(A, B, d, h)
        g = rate_group(h)
        ctx.write(f"{g}/A", Ad, units="1")
        ctx.write(f"{g}/B", Bd, units="1/kg s")
        ctx.write(f"{g}/d", dd, units="mm/s, mm")
        ctx.h5()[g].attrs["dt"] = float(h)
    ctx.info["rates"] = list(rates)
    ctx.info["n_points"] = int(A.shape[0])


STAGE = Stage("discretize", run, inputs=("tpwl",), table=TABLE, outputs=OUTPUTS,
              checks=(_distinct_rates,), description="exact ZOH of every point at every rate")
