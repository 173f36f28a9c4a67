"""Performance and memory measurements of :class:`~softrom.fem.FEM` (``softrom bench fem``).

Every time is reported next to a baseline measured in the same run on the same matrices
(the machine is shared and noisy, so only ratios mean something): one
``scipy.sparse.linalg.splu`` factorisation of the step matrix with scipy's defaults.
"""

from __future__ import annotations

import gc
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from softrom.fem.model import FEM
from softrom.fem.robot import Robot

__all__ = ["bench_fem", "measure_memory", "synthetic_inputs"]


def synthetic_inputs(robot: Robot, steps: int, seed: int = 0, settle: int = 200,
                     hold: int = 50, fraction: float = 0.5) -> np.ndarray:
    """Piecewise-linear random tensions: rest for ``settle`` steps, then a new random level
    every ``hold`` steps, ramped to linearly, up to ``fraction`` of each cable's maximum.

    Returns
    -------
    ndarray, shape (steps, m), mN
    """
    rng = np.random.default_rng(seed)
    m = len(robot.cables)
    top = fraction * np.array([c.max_tension for c in robot.cables])
    u = np.zeros((steps, m))
    level = np.zeros(m)
    for start in range(settle, steps, hold):
        target = rng.uniform(0, 1, m) * top
        n = min(hold, steps - start)
        u[start:start + n] = level + (target - level) * (np.arange(1, n + 1) / hold)[:, None]
        level = target
    return u


def _rss_mb() -> float:
    """Resident set size of this process, MiB (Linux /proc; 0 where unavailable)."""
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return 0.0


def bench_fem(robot: Robot, u: np.ndarray, *, splu_repeats: int = 7,
              accuracy_steps: int = 300,
              progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Time the step on a replay of ``u`` against a plain ``splu`` of the same step matrix.

    The replay is cut into ``splu_repeats`` rounds; each round first times one default
    ``splu`` factorisation of the current step matrix, then its share of the steps, so that
    both sides see the same machine load.

    Parameters
    ----------
    robot
        The robot.
    u : ndarray, shape (T, m)
        Tensions, mN.
    splu_repeats
        Number of baseline factorisations (one per round).
    accuracy_steps
        Steps (from the start of ``u``) re-run with a direct solve of every step to report
        the largest relative deviation of the reused-factorisation solves.
    progress
        Called with the number of steps done.

    Returns
    -------
    dict
        ``nodes``, ``steps``, ``step_ms_median``, ``step_ms_mean``, ``splu_factor_ms_median``,
        ``ratio`` (median step / median splu), ``ratio_mean``, ``realtime_factor``
        (dt / mean step), ``breakdown_ms`` (per step: forces, assembly, solve),
        ``factorizations``, ``pcg_iterations_per_step``, ``cholesky_factor_ms_median``
        (the factorisation the solver itself uses), ``max_solve_rel_error``.
    """
    model = FEM(robot)
    T = len(u)
    q, v = model.X0.copy(), np.zeros(model.n_dof)
    model.step(q, v, u[0])                      # compile / load the kernels
    model = FEM(robot)
    step_times = np.empty(T)
    splu_times: list[float] = []
    sym_times: list[float] = []
    bounds = np.linspace(0, T, splu_repeats + 1).astype(int)
    gc.collect()
    k = 0
    for r in range(splu_repeats):
        # the step matrix at the current state, as the step builds it
        model._forces(q, with_tangent=True)
        a = model._kdata * model._c_stiff
        a[model._diag] += model._c_mass
        A = sp.csc_matrix((a, model._indices, model._indptr), shape=(model.n_dof,) * 2)
        t0 = time.perf_counter()
        splu(A)
        splu_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        model._solver.factorize(a)
        sym_times.append(time.perf_counter() - t0)
        for k in range(bounds[r], bounds[r + 1]):
            t0 = time.perf_counter()
            q, v = model.step(q, v, u[k])
            step_times[k] = time.perf_counter() - t0
            if progress is not None:
                progress(k + 1)
    breakdown = {key: 1e3 * val / T for key, val in model.timings.items()}
    stats = model._solver.stats
    step_med = float(np.median(step_times))
    step_mean = float(step_times.mean())
    splu_med = float(np.median(splu_times))
    return {
        "nodes": model.n_nodes,
        "steps": T,
        "step_ms_median": 1e3 * step_med,
        "step_ms_mean": 1e3 * step_mean,
        "splu_factor_ms_median": 1e3 * splu_med,
        "ratio": step_med / splu_med,
        "ratio_mean": step_mean / splu_med,
        "realtime_factor": robot.dt / step_mean,
        "breakdown_ms": breakdown,
        "factorizations": stats["factorizations"],
        "pcg_iterations_per_step": stats["iterations"] / T,
        "cholesky_factor_ms_median": 1e3 * float(np.median(sym_times)),
        "max_solve_rel_error": solve_accuracy(robot, u[:accuracy_steps]),
    }


def solve_accuracy(robot: Robot, u: np.ndarray) -> float:
    """Largest ‖Δv − Δv_direct‖ / ‖Δv_direct‖ over the steps of a replay of u.

    Runs the FEM's reuse solver and, on the same matrices and right-hand sides, an
    independent direct solve (SuperLU) of every step.
    """
    model = FEM(robot)
    step_solver = model._solver
    worst = 0.0
    inner = step_solver.solve

    def checked(data: np.ndarray, b: np.ndarray) -> np.ndarray:
        nonlocal worst
        x = inner(data, b)
        csc = sp.csc_matrix((data, step_solver.indices, step_solver.indptr),
                            shape=(step_solver.n,) * 2)
        xd = splu(csc).solve(b)
        worst = max(worst, float(np.linalg.norm(x - xd) / np.linalg.norm(xd)))
        return x

    step_solver.solve = checked
    model.simulate(u, nodes=[robot.end_effector])
    return worst


def measure_memory(robot: Robot, steps: int, every: int = 1000,
                   progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Resident memory over a long run that records only the end effector.

    Returns
    -------
    dict
        ``steps``, ``rss_mb`` (samples every ``every`` steps), ``rss_growth_mb`` (last sample
        minus the sample after the first ``every`` steps: warm-up excluded).
    """
    model = FEM(robot)
    u = synthetic_inputs(robot, steps, seed=1)
    samples: list[float] = []

    def callback(k: int, q: np.ndarray, v: np.ndarray) -> None:
        if k % every == 0:
            samples.append(_rss_mb())
        if progress is not None and k % 100 == 0:
            progress(k)

    model.simulate(u, nodes=[robot.end_effector], callback=callback)
    growth = samples[-1] - samples[1] if len(samples) > 2 else 0.0
    return {"steps": steps, "rss_mb": samples, "rss_growth_mb": growth}
