"""CLI: ``softrom bench pipeline`` — build a model from an empty store and time every stage.

``softrom bench pipeline [--config C] [--jobs J] [--store DIR] [--json]``
    Builds the config's model (``softrom run``) into an empty store (a temporary one unless
    ``--store`` is given; an existing store must be empty), rebuilds it with nothing
    changed, and reports every stage's time and size against a baseline FEM step measured
    in the same run (:func:`softrom.bench.pipeline.bench_pipeline` describes the report).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import click
from softrom.pipeline.options import EXIT_USAGE, Options, bench_provenance, common_options


def bench_build(opts: Options, baseline_steps: int) -> dict[str, Any]:
    """:func:`softrom.bench.pipeline.bench_pipeline` of ``opts``' config, its builds run by
    the engine into an empty store."""
    from softrom.bench.pipeline import bench_pipeline
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph, run
    from softrom.store import Store

    config = load_config(opts.config, mesh=opts.mesh)
    graph = default_graph()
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

        def build(first: bool) -> list[Any]:
            return run(config, store, graph=graph, jobs=opts.jobs, backend=opts.backend,
                       scheduler=opts.scheduler, progress=opts.progress if first else False)

        return bench_pipeline(config.name, config.robot, store, build,
                              baseline_steps=baseline_steps, jobs=opts.jobs,
                              backend=opts.backend)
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
        report = handle_errors(bench_build)(opts, baseline_steps)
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
