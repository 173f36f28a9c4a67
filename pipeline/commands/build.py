"""CLI: ``softrom bench pipeline`` — build a model from an empty store and time every stage.

``softrom bench pipeline [--config C] [--jobs J] [--store DIR] [--json]``
    1. Baseline, measured in the same run: the mean wall time of one FEM step of the
       config's robot (``--baseline-steps`` steps in this process).
    2. A complete build (``softrom run``) into an empty store (a temporary one unless
       ``--store`` is given; an existing store must be empty), with the per-stage wall
       time, artifact size and the stage's own facts (basis size r, TPWL points N,
       selection and linearisation time, validation error, ...).
    3. A rebuild with nothing changed (every stage cached).
    4. Ratios: the build's FEM time per simulated step against the baseline step (how well
       ``--jobs`` parallelises: ~1/jobs at best), and the whole build against the serial
       cost of its FEM steps.
    5. With the paper's mesh (a config whose robot has the 1628-node Diamond) and
       ``../shared/data/sofa`` beside the checkout: principal angles between the built POD
       basis and the paper's, and the equilibrium linearisation reduced with the paper's
       basis against SOFA's (relative errors).
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import click
import numpy as np
from softrom.pipeline.options import EXIT_USAGE, Options, bench_provenance, common_options

#: Targets of the build (seconds).
TARGETS = {"build_s": 15 * 60.0, "tpwl_s": 60.0, "rebuild_s": 2.0}


def _shared_sofa() -> Path:
    return Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "sofa"


def baseline_step_ms(robot: Any, steps: int) -> float:
    """Mean wall time (ms) of one FEM step of ``robot`` under 30 % of every input's bound."""
    from softrom.stages.simulate import make_fem

    model = make_fem(robot)
    u = np.tile(0.3 * robot.input_upper, (steps, 1))
    model.simulate(u[:2])                                  # warm-up (JIT, first factorisation)
    start = time.perf_counter()
    model.simulate(u)
    return 1e3 * (time.perf_counter() - start) / steps


def paper_check(store: Any, keys: dict[str, str], robot: Any) -> dict[str, Any] | None:
    """Compare the build with the paper's recorded POD basis and linearisation.

    Returns None when the reference data is absent or the robot is not the paper's mesh.
    """
    from softrom.stages.pod import principal_angles
    from softrom.stages.simulate import make_fem
    from softrom.stages.tpwl import reduce_linearization

    sofa = _shared_sofa()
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


def bench_pipeline(opts: Options, baseline_steps: int) -> dict[str, Any]:
    """Run the benchmark (see the module docstring) and return its report."""
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph, run
    from softrom.store import Store

    config = load_config(opts.config, mesh=opts.mesh)
    graph = default_graph()
    robot = config.robot
    base = baseline_step_ms(robot, baseline_steps)
    own_tmp = None
    ctx = click.get_current_context(silent=True)
    given = ctx is not None and ctx.get_parameter_source("store") not in (
        None, click.core.ParameterSource.DEFAULT)
    if not given:
        own_tmp = Path(tempfile.mkdtemp(prefix="softrom-bench-"))
        root = own_tmp / "store"
    else:
        root = opts.store
        if root.exists() and any(root.iterdir()):
            raise click.UsageError(f"--store {root}: must be empty (the benchmark builds from "
                                   f"an empty store)")
    try:
        store = Store(root)
        start = time.perf_counter()
        results = run(config, store, graph=graph, jobs=opts.jobs, backend=opts.backend,
                      scheduler=opts.scheduler, progress=opts.progress)
        build_s = time.perf_counter() - start
        start = time.perf_counter()
        again = run(config, store, graph=graph, jobs=opts.jobs, backend=opts.backend,
                    scheduler=opts.scheduler)
        rebuild_s = time.perf_counter() - start
        keys = {r.stage: r.key for r in results}
        stages = {}
        for r in results:
            info = store.open(r.stage, r.key, verify=False).manifest.get("info", {})
            stages[r.stage] = {"seconds": round(r.seconds, 3), "size_bytes": r.size,
                               "info": info}
        sim = stages["simulate"]["info"]
        n_steps = int(sum(sim.get("n_steps", {}).values()))
        sim_ms = 1e3 * sim.get("simulate_s", stages["simulate"]["seconds"]) / max(n_steps, 1)
        report = {
            "config": config.name, "nodes": int(robot.points.shape[0]), "jobs": opts.jobs,
            "backend": opts.backend, "build_s": round(build_s, 3),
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
    finally:
        if own_tmp is not None:
            shutil.rmtree(own_tmp, ignore_errors=True)


@click.command("pipeline")
@common_options
@click.option("--baseline-steps", type=click.IntRange(min=10), default=100, show_default=True,
              help="FEM steps of the in-run baseline measurement.")
def bench_pipeline_cmd(opts: Options, baseline_steps: int) -> None:
    """Build a model from an empty store; time every stage and a no-change rebuild."""
    from softrom.pipeline.options import handle_errors

    try:
        report = handle_errors(bench_pipeline)(opts, baseline_steps)
    except click.UsageError as exc:
        click.echo(f"error: {exc.message}", err=True)
        raise SystemExit(EXIT_USAGE) from None
    if opts.json:
        click.echo(json.dumps({**bench_provenance(), **report}, indent=2))
        return
    click.echo(f"{report['config']}: {report['nodes']} nodes, --jobs {report['jobs']}, "
               f"{report['fem_steps']} FEM steps")
    for name, s in report["stages"].items():
        click.echo(f"  {name:<11} {s['seconds']:9.2f} s")
    click.echo(f"  build       {report['build_s']:9.2f} s   rebuild (nothing changed) "
               f"{report['rebuild_s']:.2f} s")
    click.echo(f"  baseline    {report['baseline_step_ms']:9.3f} ms per FEM step; build "
               f"{report['simulate_ms_per_step']:.3f} ms per step (ratio "
               f"{report['ratio_simulate_step_vs_baseline']:.3f})")
    click.echo(f"  model       r = {report['pod_rank']}, N = {report['n_points']}")
    check = report.get("paper_check")
    if check:
        click.echo(f"  vs paper    principal angles max {check['principal_angle_max_deg']:.3g} "
                   f"deg, median {check['principal_angle_median_deg']:.3g} deg; "
                   f"A_c rel. error "
                   f"{check['equilibrium_linearization_rel_error']['A_c']:.2e}")
    click.echo("  targets     " + ", ".join(f"{k}: {'yes' if v else 'NO'}"
                                          for k, v in report["targets"].items()))


def register(main: click.Group) -> None:
    """Add ``bench pipeline`` to the softrom group."""
    main.commands["bench"].add_command(bench_pipeline_cmd, "pipeline")
