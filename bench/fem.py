"""Performance and memory measurements of :class:`~softrom.fem.FEM` (``softrom bench fem``
and ``softrom bench scale``).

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

__all__ = ["SCALE_RESOLUTIONS", "ScaleError", "bench_fem", "bench_scale", "bench_scale_size",
           "default_scale_steps", "growth_exponents", "measure_memory", "solve_accuracy",
           "synthetic_inputs"]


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


# ---------------------------------------------------------------------- bench scale
#: Resolutions (mm) of the generated Diamonds of ``softrom bench scale``: about 1.6k, 7k,
#: 12k and 21k nodes (1,587, 6,948, 12,459 and 20,929 with the built-in ``diamond``).
SCALE_RESOLUTIONS = (9.1, 4.45, 3.45, 2.8)

#: Timed quantities whose growth with the node count ``bench_scale`` fits.
SCALE_EXPONENT_KEYS = ("analysis_s", "factor_ms", "step_ms_median", "splu_factor_ms")

#: Steps simulated (untimed) before the step matrix is taken and the steps are timed.
SCALE_WARMUP = 10

#: Rows of q, v and dv written to the Zarr probe of the stored snapshot size.
_SNAPSHOT_ROWS = 8


def default_scale_steps(nodes: int) -> int:
    """Timed steps of one size when none are asked for: fewer on the larger meshes, so that
    the default sizes take a few minutes on 2 cores."""
    if nodes <= 3000:
        return 600
    if nodes <= 9000:
        return 200
    if nodes <= 15000:
        return 120
    return 80


def _peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (ru_maxrss is KiB on Linux)."""
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


def _zstd_bytes_per_row(arrays: list[np.ndarray]) -> float | None:
    """Bytes per row of the chunks of ``arrays`` (each (rows, n) float64) written as Zarr v3
    arrays with the simulate stage's compressor (zstd level 3, one chunk of all rows)."""
    try:
        import zarr
    except ImportError:                  # pragma: no cover - zarr is a pipeline dependency
        return None
    import tempfile
    from pathlib import Path

    rows = len(arrays[0])
    with tempfile.TemporaryDirectory() as tmp:
        group = zarr.open_group(tmp, mode="w", zarr_format=3)
        for i, a in enumerate(arrays):
            group.create_array(f"a{i}", shape=a.shape, dtype=a.dtype, chunks=a.shape,
                               compressors=zarr.codecs.ZstdCodec(level=3))[...] = a
        size = sum(f.stat().st_size for f in Path(tmp).rglob("*")
                   if f.is_file() and f.name != "zarr.json")
    return size / rows


def bench_scale_size(table: dict[str, Any], base_dir: str = ".", steps: int | None = None, *,
                     warmup: int = SCALE_WARMUP, fraction: float = 0.3) -> dict[str, Any]:
    """Measure one size of ``softrom bench scale`` in this process.

    Run it in a fresh process (as :func:`bench_scale` does) for ``peak_rss_mib`` to be this
    size's: the peak resident memory of the process since it started.

    Parameters
    ----------
    table
        The ``[robot]`` table (with its generator options, e.g. the resolution).
    base_dir
        Folder the table's relative paths resolve against.
    steps
        Timed steps (default :func:`default_scale_steps` of the node count).
    warmup
        Untimed steps before the step matrix is taken and the steps are timed.
    fraction
        The first cable pulls with this fraction of its maximum tension, constantly, from
        the rest state; the other cables are slack.

    Returns
    -------
    dict
        ``nodes``, ``tets``, ``dofs``, ``mesh_s`` (generation and loading), ``analysis_s``
        (the :class:`~softrom.fem.cholesky.SymbolicCholesky` of the step pattern that the
        model's step solver builds, its compiled kernels loaded beforehand), ``ordering``,
        ``ordering_flops`` (that ordering's predicted multiply–adds), ``ordering_candidates``
        (every candidate's),
        ``nnz_l``, ``nnz_stored`` (with the explicit zeros of relaxed supernodes),
        ``factor_cost`` (the analysis's counted cost of a factorisation, in applications of
        the factor), ``factor_ms`` (best of 3 numeric factorisations of the step matrix
        after the warm-up), ``splu_factor_ms`` (one default ``splu`` of the same matrix,
        between them), ``factor_over_splu``, ``steps``, ``step_ms_median``,
        ``step_ms_mean``, ``step_ms_min``, ``step_over_splu`` (median step / splu), the
        same in CPU time of the process (``factor_cpu_ms``, ``splu_cpu_ms``,
        ``factor_cpu_over_splu``, ``step_cpu_ms_median``, ``step_cpu_over_splu``: less
        sensitive to other processes on a shared machine), ``factorizations`` and
        ``pcg_iterations_per_step`` (by the step solver during the timed steps: applications
        of the factor in PCG), ``breakdown_ms`` (mean per timed step: forces, assembly,
        solve), ``peak_rss_mib``, ``model_rss_mib`` (peak
        after building the model), ``snapshot_bytes_per_step`` (q, v and dv rows in raw
        float64: 3 × 3N × 8), ``snapshot_zstd_bytes_per_step`` (the same rows written to
        Zarr with the simulate stage's zstd level 3, measured on the last timed steps).
    """
    import softrom.fem.solver as solver_module
    from softrom.fem.cholesky import SymbolicCholesky
    from softrom.fem.model import _csr_pattern
    from softrom.fem.robot import load_robot

    t0 = time.perf_counter()
    robot = load_robot(table, base_dir=base_dir)
    mesh_s = time.perf_counter() - t0
    # Load the compiled analysis kernels on a small piece of the mesh, then time the
    # analysis the model's step solver does itself.
    piece = np.asarray(robot.tets[:64], dtype=np.int64)
    used, local = np.unique(piece, return_inverse=True)
    SymbolicCholesky(*_csr_pattern(local.reshape(piece.shape), len(used))[:2])
    analysis: list[float] = []

    def timed_analysis(*args: Any, **kwargs: Any) -> SymbolicCholesky:
        t = time.perf_counter()
        out = SymbolicCholesky(*args, **kwargs)
        analysis.append(time.perf_counter() - t)
        return out

    gc.collect()
    solver_module.SymbolicCholesky = timed_analysis
    try:
        model = FEM(robot)
    finally:
        solver_module.SymbolicCholesky = SymbolicCholesky
    analysis_s = analysis[0]
    model_rss = _peak_rss_mib()
    symbolic = model._solver.symbolic
    n = model.n_dof
    u = np.zeros(len(robot.cables))
    u[0] = fraction * robot.cables[0].max_tension
    q, v = model.X0.copy(), np.zeros(n)
    for _ in range(warmup):
        q, v = model.step(q, v, u)
    # the step matrix at the current state, as the step builds it
    model._forces(q, with_tangent=True)
    a = model._kdata * model._c_stiff
    a[model._diag] += model._c_mass
    A = sp.csc_matrix((a, model._indices, model._indptr), shape=(n, n))  # symmetric: Aᵀ = A
    factor_times = []
    factor_cpu = []
    splu_s = splu_cpu = 0.0
    for k in range(3):
        gc.collect()
        t0, c0 = time.perf_counter(), time.process_time()
        factor = symbolic.factor(a)
        factor_times.append(time.perf_counter() - t0)
        factor_cpu.append(time.process_time() - c0)
        del factor
        if k == 0:                       # the baseline between the factorisations
            gc.collect()
            t0, c0 = time.perf_counter(), time.process_time()
            lu = splu(A)
            splu_s = time.perf_counter() - t0
            splu_cpu = time.process_time() - c0
            del lu
    del A
    if steps is None:
        steps = default_scale_steps(model.n_nodes)
    stats = model._solver.stats
    before = stats["factorizations"], stats["iterations"]
    timings_before = dict(model.timings)
    times = np.empty(steps)
    cpu = np.empty(steps)
    keep = min(_SNAPSHOT_ROWS, steps)
    rows_q, rows_v, rows_dv = (np.empty((keep, n)) for _ in range(3))
    gc.collect()
    for k in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        q1, v1 = model.step(q, v, u)
        times[k] = time.perf_counter() - t0
        cpu[k] = time.process_time() - c0
        j = k - (steps - keep)
        if j >= 0:
            rows_q[j], rows_v[j], rows_dv[j] = q1, v1, v1 - v
        q, v = q1, v1
    peak = _peak_rss_mib()
    factor_ms = 1e3 * min(factor_times)
    step_med = 1e3 * float(np.median(times))
    step_cpu_med = 1e3 * float(np.median(cpu))
    chosen = symbolic.ordering
    return {
        "nodes": model.n_nodes,
        "tets": len(robot.tets),
        "dofs": n,
        "mesh_s": mesh_s,
        "analysis_s": analysis_s,
        "ordering": chosen,
        "ordering_flops": symbolic.ordering_flops[chosen],
        "ordering_candidates": dict(symbolic.ordering_flops),
        "nnz_l": symbolic.nnz_l,
        "nnz_stored": symbolic.nnz_stored,
        "factor_cost": symbolic.factor_cost,
        "factor_ms": factor_ms,
        "splu_factor_ms": 1e3 * splu_s,
        "factor_over_splu": factor_ms / (1e3 * splu_s),
        "factor_cpu_ms": 1e3 * min(factor_cpu),
        "splu_cpu_ms": 1e3 * splu_cpu,
        "factor_cpu_over_splu": min(factor_cpu) / splu_cpu,
        "steps": steps,
        "warmup_steps": warmup,
        "tension_mn": u.tolist(),
        "step_ms_median": step_med,
        "step_ms_mean": 1e3 * float(times.mean()),
        "step_ms_min": 1e3 * float(times.min()),
        "step_over_splu": step_med / (1e3 * splu_s),
        "step_cpu_ms_median": step_cpu_med,
        "step_cpu_over_splu": step_cpu_med / (1e3 * splu_cpu),
        "factorizations": stats["factorizations"] - before[0],
        "pcg_iterations_per_step": (stats["iterations"] - before[1]) / steps,
        "breakdown_ms": {key: 1e3 * (val - timings_before[key]) / steps
                         for key, val in model.timings.items()},
        "peak_rss_mib": peak,
        "model_rss_mib": model_rss,
        "snapshot_bytes_per_step": 3 * n * 8,
        "snapshot_zstd_bytes_per_step": _zstd_bytes_per_row([rows_q, rows_v, rows_dv]),
    }


class ScaleError(RuntimeError):
    """One size of ``bench_scale`` failed; ``usage`` when its robot table was rejected."""

    def __init__(self, message: str, usage: bool = False) -> None:
        super().__init__(message)
        self.usage = usage


def growth_exponents(sizes: list[dict[str, Any]],
                     keys: tuple[str, ...] = SCALE_EXPONENT_KEYS) -> dict[str, float | None]:
    """Slope of the least-squares line of log(value) on log(nodes) for every key (None with
    fewer than two distinct node counts)."""
    x = np.log([s["nodes"] for s in sizes])
    out: dict[str, float | None] = {}
    for key in keys:
        y = np.log([s[key] for s in sizes])
        out[key] = float(np.polyfit(x, y, 1)[0]) if len(set(x)) > 1 else None
    return out


def bench_scale(table: dict[str, Any], resolutions: tuple[float, ...] = SCALE_RESOLUTIONS,
                steps: int | None = None, *, base_dir: str = ".",
                progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """:func:`bench_scale_size` at each resolution of a generated robot, each in a fresh
    Python process (so that every ``peak_rss_mib`` is that size's), and the growth
    exponents of the times with the node count.

    Parameters
    ----------
    table
        A ``[robot]`` table with a ``generator``; ``generator_options.resolution`` is set to
        each of ``resolutions`` in turn.
    steps
        Timed steps of every size (default: :func:`default_scale_steps`).
    progress
        Called with a line after each size.

    Returns
    -------
    dict
        ``sizes`` (one :func:`bench_scale_size` dict per resolution, plus ``resolution``),
        ``exponents`` (:func:`growth_exponents`).

    Raises
    ------
    ScaleError
        A size failed (``usage`` set when the generator rejected its resolution).
    """
    import json
    import subprocess
    import sys

    sizes = []
    for res in resolutions:
        t = dict(table)
        t["generator_options"] = {**dict(table.get("generator_options", {})), "resolution": res}
        job = json.dumps({"table": t, "base_dir": str(base_dir), "steps": steps})
        proc = subprocess.run([sys.executable, "-m", "softrom.bench.fem"], input=job,
                              capture_output=True, text=True, check=False)
        try:
            answer = json.loads(proc.stdout.strip().splitlines()[-1])
        except (IndexError, ValueError):
            tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise ScaleError(f"resolution {res:g}: the measuring process failed "
                             f"(exit {proc.returncode}): {tail}") from None
        if "error" in answer:
            raise ScaleError(f"resolution {res:g}: {answer['error']}", answer.get("usage", False))
        sizes.append({"resolution": res, **answer})
        if progress is not None:
            progress(f"resolution {res:g}: {answer['nodes']} nodes, step "
                     f"{answer['step_ms_median']:.2f} ms median")
    return {"sizes": sizes, "exponents": growth_exponents(sizes)}


def _scale_child() -> int:
    """``python -m softrom.bench.fem``: one :func:`bench_scale_size` of the JSON job on stdin
    (``table``, ``base_dir``, ``steps``), its result as one JSON line on stdout."""
    import json
    import sys

    from softrom.fem.errors import RobotConfigError

    job = json.loads(sys.stdin.read())
    try:
        result = bench_scale_size(job["table"], job.get("base_dir", "."), job.get("steps"))
    except RobotConfigError as exc:
        print(json.dumps({"error": str(exc), "usage": True}))
        return 2
    except Exception as exc:  # reported by the parent with the resolution
        print(json.dumps({"error": f"{type(exc).__name__}: {exc}", "usage": False}))
        return 1
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(_scale_child())
