"""A whole build from an empty store, timed stage by stage (``softrom bench pipeline``).

1. Baseline, measured in the same run: the mean wall time of one FEM step of the config's
   robot (:func:`baseline_step_ms`).
2. A complete build into an empty store, with the per-stage wall time, artifact size and
   the stage's own facts (basis size r, TPWL points N, selection and linearisation time,
   validation error, ...).
3. A rebuild with nothing changed (every stage cached).
4. Ratios: the build's FEM time per simulated step against the baseline step (how well the
   build's jobs parallelise: ~1/jobs at best), and the whole build against the serial cost
   of its FEM steps.
5. With the paper's mesh (a robot with the 1628-node Diamond) and ``../shared/data/sofa``
   beside the checkout: principal angles between the built POD basis and the paper's, and
   the equilibrium linearisation reduced with the paper's basis against SOFA's (relative
   errors, :func:`paper_check`).

The build itself is the caller's (the pipeline's engine): this room only times it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from softrom.store import Store

__all__ = ["TARGETS", "StageRun", "baseline_step_ms", "bench_pipeline", "paper_check"]

#: Targets of the build (seconds).
TARGETS = {"build_s": 15 * 60.0, "tpwl_s": 60.0, "rebuild_s": 2.0}


class StageRun(Protocol):
    """What a build reports of one stage (the engine's ``StageResult``)."""

    stage: str
    key: str
    status: str          # "ran", "cached" or "repaired"
    seconds: float       # wall time of the stage in this build
    size: int            # bytes of the artifact's data files


def _shared_sofa() -> Path:
    return Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "sofa"


def baseline_step_ms(robot: Any, steps: int) -> float:
    """Mean wall time of one FEM step of ``robot`` under 30 % of every input's bound.

    Parameters
    ----------
    robot : softrom.fem.Robot
    steps : int
        Timed steps, after an untimed warm-up of two (compiled kernels, first factorisation).

    Returns
    -------
    float
        Milliseconds per step.
    """
    from softrom.stages.simulate import make_fem

    model = make_fem(robot)
    u = np.tile(0.3 * robot.input_upper, (steps, 1))
    model.simulate(u[:2])
    start = time.perf_counter()
    model.simulate(u)
    return 1e3 * (time.perf_counter() - start) / steps


def paper_check(store: Store, keys: Mapping[str, str], robot: Any,
                sofa: Path | None = None) -> dict[str, Any] | None:
    """Compare a build with the paper's recorded POD basis and linearisation.

    Parameters
    ----------
    store : Store
        The store the build wrote.
    keys : mapping of str to str
        ``{stage: key}`` of the build (``pod`` and ``simulate`` are read).
    robot : softrom.fem.Robot
        The built robot.
    sofa : Path, optional
        Folder of the recorded SOFA data (``pod_basis.npz``,
        ``equilibrium_linearization.npz``); default ``../shared/data/sofa`` beside the
        checkout.

    Returns
    -------
    dict or None
        ``pod_rank``, ``paper_rank``, ``principal_angles_deg`` (r,), their max and median,
        ``paper_basis_in_ours`` (mean squared projection, 1 = contained),
        ``equilibrium_linearization_rel_error`` (per matrix) and
        ``equilibrium_force_norm_mN``; None when the reference data is absent or the robot
        is not the paper's mesh.
    """
    from softrom.stages.pod import principal_angles
    from softrom.stages.simulate import make_fem
    from softrom.stages.tpwl import reduce_linearization

    sofa = _shared_sofa() if sofa is None else sofa
    if not (sofa / "pod_basis.npz").is_file() or robot.points.shape[0] != 1628:
        return None
    ref = np.load(sofa / "pod_basis.npz")
    lin = np.load(sofa / "equilibrium_linearization.npz")
    with store.open("pod", keys["pod"]).h5() as f:
        U = f["basis"][()]
    angles = np.degrees(principal_angles(U, ref["U"]))
    q_eq = np.asarray(store.open("simulate", keys["simulate"]).zarr()["q_equilibrium"][...])
    model = make_fem(robot)
    point = reduce_linearization(model.linearize(q_eq), ref["U"], q_eq, np.zeros_like(q_eq),
                                 ref["q_ref"])
    r = ref["U"].shape[1]

    def rel(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.linalg.norm(a - b) / np.linalg.norm(b))

    return {
        "pod_rank": int(U.shape[1]), "paper_rank": int(r),
        "principal_angles_deg": [round(float(a), 4) for a in angles],
        "principal_angle_max_deg": float(angles.max()),
        "principal_angle_median_deg": float(np.median(angles)),
        "paper_basis_in_ours": float(np.linalg.norm(U.T @ ref["U"]) ** 2 / r),
        "equilibrium_linearization_rel_error": {
            "q": rel(point.x[r:], lin["q"]), "K": rel(point.K, lin["K"]),
            "D": rel(point.D, lin["D"]), "M": rel(point.M, lin["M"]),
            "H": rel(point.H, lin["H"]), "A_c": rel(point.A_c, lin["A_c"]),
            "B_c": rel(point.B_c, lin["B_c"]), "d_c": rel(point.d_c, lin["d_c"]),
        },
        "equilibrium_force_norm_mN": {"ours": float(np.linalg.norm(point.F)),
                                      "sofa": float(np.linalg.norm(lin["f"]))},
    }


def bench_pipeline(name: str, robot: Any, store: Store,
                   build: Callable[[bool], Sequence[StageRun]], *, baseline_steps: int = 100,
                   jobs: int = 1, backend: str = "loky") -> dict[str, Any]:
    """Time a build from an empty store and a rebuild, against a baseline FEM step.

    Parameters
    ----------
    name : str
        The config's name (reported).
    robot : softrom.fem.Robot
        The config's robot (the baseline and the paper check simulate it).
    store : Store
        The empty store ``build`` writes to.
    build : callable
        ``build(first)`` brings every stage up to date in ``store`` and returns one
        :class:`StageRun` per stage; ``first`` is True for the build, False for the
        rebuild (for example to show progress only once). It must build ``simulate``,
        ``pod`` and ``tpwl``.
    baseline_steps : int
        Steps of the baseline measurement (:func:`baseline_step_ms`).
    jobs, backend
        The build's parallelism (reported; ``build`` applies it).

    Returns
    -------
    dict
        ``config``, ``nodes``, ``jobs``, ``backend``, ``build_s``, ``rebuild_s``,
        ``rebuild_all_cached``, ``stages`` (per stage ``seconds``, ``size_bytes``, ``info``
        of its manifest), ``fem_steps``, ``baseline_step_ms``, ``simulate_ms_per_step``,
        ``ratio_simulate_step_vs_baseline``, ``ratio_build_vs_serial_fem``, ``tpwl_s``,
        ``n_points``, ``pod_rank``, ``targets`` (each of :data:`TARGETS` met) and, with the
        paper's data, ``paper_check``.
    """
    base = baseline_step_ms(robot, baseline_steps)
    start = time.perf_counter()
    results = build(True)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    again = build(False)
    rebuild_s = time.perf_counter() - start
    keys = {r.stage: r.key for r in results}
    stages = {}
    for r in results:
        info = store.open(r.stage, r.key, verify=False).manifest.get("info", {})
        stages[r.stage] = {"seconds": round(r.seconds, 3), "size_bytes": r.size, "info": info}
    sim = stages["simulate"]["info"]
    n_steps = int(sum(sim.get("n_steps", {}).values()))
    sim_ms = 1e3 * sim.get("simulate_s", stages["simulate"]["seconds"]) / max(n_steps, 1)
    report = {
        "config": name, "nodes": int(robot.points.shape[0]), "jobs": jobs,
        "backend": backend, "build_s": round(build_s, 3),
        "rebuild_s": round(rebuild_s, 3),
        "rebuild_all_cached": all(r.status == "cached" for r in again),
        "stages": stages,
        "fem_steps": n_steps,
        "baseline_step_ms": round(base, 4),
        "simulate_ms_per_step": round(sim_ms, 4),
        "ratio_simulate_step_vs_baseline": round(sim_ms / base, 4),
        "ratio_build_vs_serial_fem": round(build_s / (n_steps * base * 1e-3), 4)
        if n_steps else None,
        "tpwl_s": stages["tpwl"]["seconds"],
        "n_points": stages["tpwl"]["info"].get("n_points"),
        "pod_rank": stages["pod"]["info"].get("rank"),
        "targets": {
            "build_under_15_min": build_s <= TARGETS["build_s"],
            "tpwl_under_1_min": stages["tpwl"]["seconds"] <= TARGETS["tpwl_s"],
            "rebuild_under_2_s": rebuild_s <= TARGETS["rebuild_s"],
        },
    }
    check = paper_check(store, keys, robot)
    if check is not None:
        report["paper_check"] = check
    return report
