"""CLI: ``softrom bench real --data DIR``: the log models of the ASL Trunk example, measured.

The lab's raw files (``DIR``) are converted by the example's ``convert.py``
(``examples/asl_trunk`` of the repository) into a scratch folder; its ``softrom.toml`` is
built twice there: once with the plant's decays held out besides its held-out run (the
models), once on the held-out episodes alone (the ``ssm`` stage: the plant). The
measurements are :mod:`softrom.bench.real`'s; the models are loaded as ``softrom predict``
loads them (:func:`softrom.pipeline.commands.predict.stored_models`) and the prediction
table is printed as ``predict`` prints it, with its warnings where a model loses. Nothing
is kept: the scratch folder goes.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import click
from softrom.pipeline.options import UsageError, bench_provenance, handle_errors, print_warning

#: The example's converter, in the repository beside the package's rooms.
CONVERT = Path(__file__).resolve().parents[2] / "examples" / "asl_trunk" / "convert.py"


def _converter() -> Any:
    if not CONVERT.is_file():
        raise UsageError(f"bench real converts the recordings with the repository's "
                         f"{CONVERT.relative_to(CONVERT.parents[2])}, which is not at "
                         f"{CONVERT} (run it from a clone of softrom)")
    spec = importlib.util.spec_from_file_location("softrom_asl_trunk_convert", CONVERT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _with_log(text: str, **values: list[str]) -> str:
    """The config ``text`` with the ``[log]`` keys of ``values`` (one-line arrays) set."""
    head, sep, rest = text.partition("[log]\n")
    if not sep:
        raise UsageError("the example's softrom.toml has no [log] table")
    body, nxt, tail = rest.partition("\n[")
    for key, items in values.items():
        line = f"{key} = {json.dumps(items)}"
        body, n = re.subn(rf"(?m)^{key}\s*=.*$", lambda _, line=line: line, body)
        if not n:
            body = f"{line}\n{body}"
    return head + sep + body + nxt + tail


def measure(data_dir: Path, work: Path) -> dict[str, Any]:
    """Convert, build the models and the plant in ``work``, and measure them."""
    from softrom.bench.real import MODELS, bench_real, plant_holdout
    from softrom.pipeline.commands.control import _logged_robot
    from softrom.pipeline.commands.predict import stored_models
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph, run
    from softrom.runtime.tasks import make_task
    from softrom.stages.log import read_log
    from softrom.store import Store

    convert = _converter()
    try:
        convert.convert(data_dir, work / "episodes")
    except convert.RawDataError as exc:
        raise UsageError(str(exc)) from None
    example = work / "episodes" / "softrom.toml"
    text = example.read_text()
    log = read_log(load_config(example).tables["log"], example.parent)
    held = plant_holdout(log)
    config = work / "episodes" / "bench.toml"
    config.write_text(_with_log(text, holdout=held))
    plant_config = work / "episodes" / "plant.toml"
    plant_config.write_text(_with_log(
        text, decays=[n for n in held if n.startswith("decays/")],
        runs=[n for n in held if n.startswith("runs/")], holdout=[]))
    store = Store(work / "store")
    graph = default_graph()
    cfg = load_config(config, graph=graph)
    started = time.perf_counter()
    results = run(cfg, store, list(MODELS), graph=graph, jobs=1, write_ref=False)
    build_s = time.perf_counter() - started
    keys = {r.stage: r.key for r in results}
    seconds = {r.stage: r.seconds for r in results}
    plant_cfg = load_config(plant_config, graph=graph)
    plant = {r.stage: r.key for r in run(plant_cfg, store, ["ssm"], graph=graph, jobs=1,
                                         write_ref=False)}["ssm"]
    cfg = load_config(config, graph=graph)
    _, settings = _logged_robot(cfg, {})
    reference = make_task(cfg["task"]["name"], cfg["task"], start=settings.settle_time,
                          sample_dt=settings.feedback_dt, track=settings.track)
    log = read_log(cfg.tables["log"], cfg.base_dir)
    models, _ = stored_models(cfg, graph.for_config(cfg), store, keys)
    report = bench_real(log, models, cfg.tables["ssm"]["delays"], store, keys, seconds, plant,
                        settings, reference)
    report["identification_s"]["build_wall_s"] = build_s
    return report


def _scored(table: dict[str, Any]) -> dict[str, Any]:
    """The JSON prediction table with a diverged model's ``None`` back as ``inf``."""
    def back(rows: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
        return {n: {k: math.inf if v is None else v for k, v in r.items()}
                for n, r in rows.items()}
    return {**table, "models": back(table["models"]), "baselines": back(table["baselines"])}


def _table(report: dict[str, Any]) -> list[str]:
    from softrom.bench.real import PLANT_SHARE
    from softrom.pipeline.commands.predict import table_lines

    runs = ", ".join(n for n in report["holdout"] if not n.startswith("decays/"))
    decays = sum(n.startswith("decays/") for n in report["holdout"])
    lines = [f"held out: {runs}, and for the plant {decays} decays (every "
             f"{PLANT_SHARE}th)", *table_lines(_scored(report["predict"]), f"held-out {runs}")]
    ident = report["identification_s"]
    lines.append("identification: " + ", ".join(f"{k} {ident[k]:.2f} s" for k in
                                                ("ssm", "koopman", "arx") if k in ident)
                 + f"; total {ident['total']:.2f} s (target {ident['target']:g} s: "
                 + ("met" if ident["meets"] else "MISSED") + ")")
    lines.append(f"closed loop on the SSM of the held-out episodes, task {report['task']}:")
    for kind, r in report["closed_loop"].items():
        lines.append(f"  {kind:<8} MSE {r['mse_mm2']:10.3f} mm²  RMSE {r['rmse_mm']:8.3f} mm  "
                     f"controller {r['controller_ms']:.2f} ms  fallbacks {r['fallbacks']}")
    return lines


@click.command("real")
@click.option("--data", "data_dir", required=True,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Folder of the ASL Trunk's recordings as the lab publishes them "
                   "(observations_*.csv, control_inputs_*.csv).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@handle_errors
def bench_real_cmd(data_dir: Path, as_json: bool) -> None:
    """The ASL Trunk's log models: prediction (tip RMSE, mm), identification times and
    closed loops on the SSM of the held-out data."""
    with tempfile.TemporaryDirectory(prefix="softrom-bench-real-") as tmp:
        report = {**bench_provenance(), **measure(data_dir.resolve(), Path(tmp))}
    from softrom.stages.prediction import loss_warnings

    for line in loss_warnings(_scored(report["predict"])):
        print_warning(line)
    if as_json:
        click.echo(json.dumps(report, indent=2))
        return
    click.echo("\n".join(_table(report)))


def register(main: click.Group) -> None:
    """Add ``bench real`` to the softrom group."""
    main.commands["bench"].add_command(bench_real_cmd, "real")
