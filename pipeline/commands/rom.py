"""CLI: ``softrom bench rom``, the hyper-reduced model against the FEM and TPWL.

``softrom bench rom --config C [--json]``
    Reads the config's ``simulate``, ``pod``, ``validate`` and ``ecsw`` artifacts at their
    current keys (``softrom run --config C validate ecsw`` builds them; the model's basis is
    the pod stage's, or with ``ecsw.modes`` the stage's own POD, recomputed) and reports
    :data:`softrom.bench.rom.REPORT_KEYS` (``--json``: exactly those); the text form adds the
    Galerkin model with every element beside it.

Exit codes: 0 ok, 1 an artifact is damaged, 2 bad config or a stage not built.
"""

from __future__ import annotations

import json
import sys
from typing import Any

import click
import numpy as np
from softrom.pipeline.options import EXIT_FAILURE, EXIT_USAGE, Options, common_options

STAGES = ("simulate", "pod", "validate", "ecsw")


def _fail(message: str, code: int) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(code)


def _inputs(opts: Options) -> tuple[Any, dict[str, Any]]:
    """The config's robot and the arrays of its built stages (exit 2 if one is missing)."""
    from softrom.pipeline.config import ConfigError, load_config
    from softrom.pipeline.options import current_graph
    from softrom.runtime.hrom import load_hrom
    from softrom.runtime.loader import LoadError
    from softrom.stages.ecsw import own_basis
    from softrom.store import Store, StoreError

    graph = current_graph()
    try:
        cfg = load_config(opts.config, mesh=opts.mesh, graph=graph)
        graph = graph.for_config(cfg)
    except ConfigError as exc:
        _fail(str(exc), EXIT_USAGE)
    if cfg.robot_table is None:
        _fail(f"{opts.config}: bench rom needs a [robot] (a FEM to compare with)", EXIT_USAGE)
    keys = graph.keys(cfg)
    store = Store(opts.store)
    missing = [s for s in STAGES if not store.exists(s, keys[s].key)]
    if missing:
        _fail(f"{', '.join(missing)} of config {opts.config} not built in {store.root}; "
              f"build them: softrom run --config {opts.config} --store {opts.store} "
              f"{' '.join(STAGES[1:])}", EXIT_USAGE)
    try:
        with store.reading():
            sim = store.open("simulate", keys["simulate"].key)
            q_eq = np.asarray(sim.zarr()["q_equilibrium"][...])
            with store.open("pod", keys["pod"].key).h5() as f:
                basis, q_ref, kind = f["basis"][()], f["q_ref"][()], str(f.attrs["snapshot"])
            modes = int(cfg.tables["ecsw"]["modes"])
            if modes:
                # the stage's own POD, recomputed: deterministic, from the same snapshots
                basis = own_basis(sim.zarr(), kind, q_ref, modes)
            with store.open("validate", keys["validate"].key).h5() as f:
                validation = {"u": f["u"][()], "ee_fem": f["ee_fem"][()],
                              "rms_mm": float(f.attrs["rms_mm"])}
            ecsw = store.open("ecsw", keys["ecsw"].key)
            model, meta = load_hrom(store, {"ecsw": keys["ecsw"].key})
    except (StoreError, LoadError, KeyError) as exc:
        _fail(str(exc), EXIT_FAILURE)
    if basis.shape[1] != model.n_modes:
        _fail(f"ecsw/{keys['ecsw'].key[:12]} has {model.n_modes} modes, its basis "
              f"{basis.shape[1]}: rebuild it with `softrom run ecsw`", EXIT_FAILURE)
    fit = {"tolerance": meta["tolerance"], "n_elements": meta["n_elements"],
           "fit_s": ecsw.manifest.get("info", {}).get("fit_s", float("nan"))}
    return cfg.robot, {"model": model, "validation": validation, "q_equilibrium": q_eq,
                       "basis": basis, "q_ref": q_ref, "fit": fit}


@click.command("rom")
@common_options
def bench_rom_cmd(opts: Options) -> None:
    """The hyper-reduced model (ECSW) against the FEM and TPWL on the unseen input."""
    from softrom.bench.rom import bench_rom, galerkin_limit
    from softrom.fem import FEM

    robot, data = _inputs(opts)
    report = bench_rom(data["model"], FEM(robot), data["validation"], data["q_equilibrium"],
                       data["basis"], data["q_ref"], data["fit"])
    if opts.json:
        click.echo(json.dumps(report, indent=2))
        return
    g = galerkin_limit(robot, data["validation"], data["q_equilibrium"], data["basis"],
                       data["q_ref"])
    click.echo(f"{opts.config}: r = {report['modes']} modes, tolerance "
               f"{report['tolerance']:g}, weight fit {report['fit_s']:.2f} s")
    click.echo("| model | elements | step (ms) | speed-up vs FEM | tip RMSE (mm) |")
    click.echo("|---|---|---|---|---|")
    click.echo(f"| FEM | {report['elements']} | {report['fem_step_ms']:.3f} | 1 | 0 |")
    click.echo(f"| hyper-reduced (ECSW) | {report['elements_kept']} | {report['step_ms']:.3f} "
               f"| {report['speedup']:.1f} | {report['tip_rmse_mm']:.3f} |")
    click.echo(f"| Galerkin (all elements) | {g['elements']} | {g['step_ms']:.3f} | "
               f"{report['fem_step_ms'] / g['step_ms']:.1f} | {g['tip_rmse_mm']:.3f} |")
    click.echo(f"| TPWL | - | - | - | {report['tip_rmse_tpwl_mm']:.3f} |")


def register(main: click.Group) -> None:
    """Add ``bench rom`` to the softrom group."""
    main.commands["bench"].add_command(bench_rom_cmd, "rom")
