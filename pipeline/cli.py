"""The ``softrom`` command line.

Pipeline commands defined here: ``run [STAGE…]``, ``status``, ``show KEY|REF``,
``verify [--rerun]``, ``gc [--dry-run]``, ``config --defaults|--reference``, and the
``bench`` group with ``bench store``.
Other rooms add their commands (and ``bench fem|pipeline|control|real|rom`` to the same
group) through ``softrom.pipeline.commands.{fem,build,control,draw,predict,real,rom,serve}
.register(main)``; they may use :func:`handle_errors` for the same error reporting.

Exit codes: 0 ok, 1 failure (a stage failed, a corrupted artifact, verify found problems,
no such ref or key), 2 usage or config error (message on stderr, no traceback), 130
interrupted (Ctrl-C: one line; finished stages and chunks are kept). Set
``SOFTROM_TRACEBACK=1`` to see the traceback of a failing stage. ``main(obj={"graph":
graph})`` runs the commands on another stage graph (tests, experiments).

Warnings are printed as one line ``warning: <message>``, each message once per process;
those of other packages (matplotlib, numba, zarr, ...) only when Python is asked for
warnings (``PYTHONWARNINGS=default`` or ``python -W default``).
"""

from __future__ import annotations

import json
import re
import sys
from typing import Any

import click
from softrom.pipeline import __version__
from softrom.pipeline.options import (
    EXIT_FAILURE,
    Options,
    UsageError,
    bench_provenance,
    common_options,
    current_graph,
    handle_errors,
    human_size,
    install_warning_format,
    print_warning,
)

__all__ = ["main", "handle_errors", "human_size"]


def _store(opts: Options) -> Any:
    """The ``--store`` of a command; a path that is not a folder is a usage error."""
    from softrom.store import Store

    if opts.store.exists() and not opts.store.is_dir():
        raise UsageError(f"--store {opts.store}: not a directory")
    return Store(opts.store)


def _setup(opts: Options) -> tuple[Any, Any, Any]:
    from softrom.pipeline.config import load_config

    graph = current_graph()
    config = load_config(opts.config, mesh=opts.mesh, graph=graph)
    return graph.for_config(config), config, _store(opts)


def repair_hint(store: Any, stage: str, key: str) -> str:
    """The command that rebuilds a damaged artifact (from its manifest's config)."""
    import shlex

    config = None
    try:
        config = store.manifest(stage, key).get("config")
    except Exception:  # an unreadable manifest is part of the damage
        config = None
    words = ["softrom", "run", stage, "--store", str(store.root)]
    if config:
        words[3:3] = ["--config", str(config)]
    return shlex.join(words)


@click.group()
@click.version_option(__version__, prog_name="softrom")
def main() -> None:
    """softrom: reduced-order FEM models and real-time MPC for soft robots."""
    install_warning_format()


@main.command("run")
@click.argument("stages", nargs=-1)
@common_options
@handle_errors
def run_cmd(stages: tuple[str, ...], opts: Options) -> None:
    """Bring STAGES (default: all) and their inputs up to date in the store."""
    from softrom.pipeline.graph import run

    graph, config, store = _setup(opts)

    def on_event(kind: str, info: dict[str, Any]) -> None:
        if kind == "done" and not opts.json:
            r = info["result"]
            click.echo(f"{r.stage:<12} {r.status:<7} {r.seconds:9.2f} s  {r.key[:12]}  "
                       f"{human_size(r.size)}")
        elif kind == "wait":
            click.echo(info["message"], err=True)
        elif kind == "log" and not opts.quiet:
            click.echo(info["message"], err=True)
        elif kind == "damaged":
            click.echo(f"{info['stage']}/{info['key'][:12]} is damaged ("
                       + "; ".join(str(p) for p in info["problems"][:3])
                       + f"); moved to {info['moved_to']} and rebuilding", err=True)

    results = run(config, store, list(stages) or None, graph=graph, jobs=opts.jobs,
                  backend=opts.backend, scheduler=opts.scheduler, progress=opts.progress,
                  on_event=on_event)
    if opts.json:
        click.echo(json.dumps([{"stage": r.stage, "key": r.key, "status": r.status,
                                "seconds": r.seconds, "size": r.size} for r in results],
                              indent=2))
    elif not opts.quiet:
        counts = {s: sum(r.status == s for r in results) for s in ("ran", "repaired", "cached")}
        done = ", ".join(f"{n} {s}" for s, n in counts.items() if n or s != "repaired")
        click.echo(f"{len(results)} stages: {done}, {sum(r.seconds for r in results):.2f} s; "
                   f"ref {config.ref_name} -> "
                   f"{store.root / 'refs' / (config.ref_name + '.json')}", err=True)


def status_rows(graph: Any, config: Any, store: Any) -> list[dict[str, Any]]:
    """Each stage of ``config``: ``state`` (up to date, damaged, stale or missing), key, size.

    Reads only: works on a read-only store. ``damaged`` means the stored artifact's files
    changed size or time and no longer match their digests (``softrom run`` rebuilds it);
    ``stale`` that an older artifact of this config exists (``previous``, its key) and
    ``why`` says what changed since (:meth:`Graph.explain`); ``missing`` that this config
    never built the stage.
    """
    keys = graph.keys(config)
    stale = graph.explain(config, store, keys)
    previous = graph.previous(config, store) if stale else {}
    rows = []
    for stage in graph.order():
        key = keys[stage.name].key
        row: dict[str, Any] = {"stage": stage.name, "key": key, "size": None, "summary": ""}
        if store.exists(stage.name, key):
            art = store.open(stage.name, key, verify=False)
            problems = store.check(stage.name, key)
            row.update(state="damaged" if problems else "up to date", size=art.size)
            if problems:
                row["summary"] = "; ".join(str(p) for p in problems[:2])
            elif stage.summary is not None:
                try:
                    row["summary"] = stage.summary(art)
                except Exception as exc:  # a summary must never break status
                    row["summary"] = f"(summary failed: {exc})"
        elif stage.name in stale:
            old = previous[stage.name]
            row.update(state="stale", previous=old, why=stale[stage.name])
            if store.exists(stage.name, old):
                row["size"] = store.open(stage.name, old, verify=False).size
        else:
            row["state"] = "missing"
        rows.append(row)
    return rows


@main.command("status")
@click.option("--why", is_flag=True, help="Say for each stale stage what changed since its "
                                          "artifact: parameters, files, code, inputs.")
@common_options
@handle_errors
def status_cmd(why: bool, opts: Options) -> None:
    """Each stage of the config: up to date, stale or missing, with key and size."""
    graph, config, store = _setup(opts)
    with store.reading():
        rows = status_rows(graph, config, store)
        table, what = prediction_table(config, graph, store)
    if opts.json:
        extra = {"prediction": _jsonable(table) if table else None} if "log" in config.tables \
            else {}
        click.echo(json.dumps({"config": str(config.path), "config_digest": config.digest,
                               "ref": config.ref_name, "store": str(store.root),
                               "stages": rows, **extra}, indent=2))
        return
    click.echo(f"config {config.path} (ref {config.ref_name})  store {store.root}")
    for row in rows:
        size = human_size(row["size"]) if row["size"] is not None else "-"
        note = row["summary"]
        if row["state"] == "stale":
            count = len(row["why"])
            note = f"was {row['previous'][:12]}" + ("" if why else
                                                    f"; {count} change{'s' * (count != 1)} "
                                                    f"(--why)")
        click.echo(f"{row['stage']:<12} {row['state']:<11} {row['key'][:12]}  {size:>10}  "
                   f"{note}".rstrip())
        if why and row["state"] == "stale":
            for reason in row["why"]:
                click.echo(f"    {reason}")
    _echo_prediction(config, table, what)


def prediction_table(config: Any, graph: Any, store: Any,
                     keys: dict[str, str] | None = None) -> tuple[dict[str, Any] | None, str]:
    """The prediction table of a ``[log]`` config's built models on its held-out episodes
    (:func:`softrom.pipeline.commands.predict.held_out_report`), and what it is of; a
    problem computing it is reported in place of the table, never raised."""
    from softrom.pipeline.commands.predict import held_out_report

    if "log" not in config.tables:
        return None, ""
    try:
        return held_out_report(config, graph, store, keys)
    except Exception as exc:  # like a stage's summary, the table must never break a listing
        return None, f"no prediction table: {exc}"


def _jsonable(table: dict[str, Any]) -> dict[str, Any]:
    from softrom.stages.prediction import jsonable

    return jsonable(table)


def _echo_prediction(config: Any, table: dict[str, Any] | None, what: str) -> None:
    from softrom.pipeline.commands.predict import table_lines
    from softrom.stages.prediction import loss_warnings

    if "log" not in config.tables:
        return
    if table is None:
        click.echo(f"prediction: {what}")
        return
    for line in loss_warnings(table):
        print_warning(line)
    click.echo("\n".join(table_lines(table, what)))


@main.command("show")
@click.argument("what")
@common_options
@handle_errors
def show_cmd(what: str, opts: Options) -> None:
    """Manifest and dataset summary of an artifact (KEY, key prefix, stage/KEY) or a REF."""
    store = _store(opts)
    with store.reading():
        _show(store, what, opts)


#: What ``show`` takes for an artifact: a key or key prefix, optionally after ``stage/``.
_KEY_ARGUMENT = re.compile(r"(?:[A-Za-z0-9_.-]+/)?([0-9a-f]+)")


def _show(store: Any, what: str, opts: Options) -> None:
    is_ref = what in store.refs()
    hexa = _KEY_ARGUMENT.fullmatch(what)
    if not is_ref and hexa and len(hexa.group(1)) < 6:
        raise UsageError(f"{what!r}: a key prefix needs at least 6 hex characters "
                         f"(or give a ref: {', '.join(store.refs()) or 'none'})")
    keys = store.resolve(what)
    if is_ref:
        ref = store.read_ref(what)
        entries = []
        for stage, key in keys.items():
            art = store.open(stage, key, verify=False)
            entries.append({"stage": stage, "key": key, "size": art.size,
                            "created_at": art.manifest.get("created_at")})
        config, table, note = _log_prediction(store, ref.get("config"), keys)
        if opts.json:
            extra = {"prediction": _jsonable(table) if table else None} if config else {}
            click.echo(json.dumps({"ref": what, **ref, "artifacts": entries, **extra},
                                  indent=2))
            return
        click.echo(f"ref {what}  (config {ref.get('config', '?')}, updated "
                   f"{ref.get('updated_at', '?')})")
        for e in entries:
            click.echo(f"  {e['stage']:<12} {e['key'][:12]}  {human_size(e['size']):>10}  "
                       f"{e['created_at']}")
        if config:
            _echo_prediction(config, table, note)
        return
    stage, key = store.find(what)
    art = store.open(stage, key)
    datasets = art.datasets()
    config, table, note = _log_prediction(store, art.manifest.get("config"), {stage: key})
    if opts.json:
        extra = {"prediction": _jsonable(table) if table else None} if config else {}
        click.echo(json.dumps({"manifest": art.manifest, "datasets": datasets, **extra},
                              indent=2))
        return
    m = art.manifest
    click.echo(f"{stage}/{key}")
    for field in ("code_digest", "package_version", "git_commit", "git_dirty", "created_at",
                  "wall_time_s", "config", "config_digest"):
        click.echo(f"  {field}: {m.get(field)}")
    files = m.get("input_files") or {}
    click.echo(f"  inputs: {', '.join(f'{s}/{k[:12]}' for s, k in art.inputs.items()) or '-'}"
               + (f"; {len(files)} files (sha256):" if files else ""))
    for name, digest in files.items():
        click.echo(f"    {name}  {digest}")
    click.echo(f"  parameters: {json.dumps(m.get('parameters', {}), sort_keys=True)}")
    if m.get("info"):
        click.echo(f"  info: {json.dumps(m['info'], sort_keys=True)}")
    click.echo(f"  files: {len(art.files)}, {human_size(art.size)}")
    for d in datasets:
        shape = "×".join(str(s) for s in d["shape"]) or "scalar"
        click.echo(f"  {d['file']}:{d['name']:<20} {shape:<14} {d['dtype']:<8} "
                   f"[{d['units']}] {d['description']}")
    if config:
        _echo_prediction(config, table, note)


def _log_prediction(store: Any, config_path: str | None, keys: dict[str, str]
                    ) -> tuple[Any, dict[str, Any] | None, str]:
    """(config, table, what) for ``show`` of a model fitted on recordings: the config that
    built it (when it is a ``[log]`` config that still loads) and the prediction table of
    the shown models on its held-out episodes; ``(None, None, "")`` otherwise."""
    import tomllib
    from pathlib import Path

    from softrom.pipeline.commands.predict import LOG_MODELS
    from softrom.pipeline.config import ConfigError, load_config

    if not config_path or not any(s in LOG_MODELS for s in keys) \
            or not Path(config_path).is_file():
        return None, None, ""
    try:                  # only a config of recordings is loaded (a FEM one may load a mesh)
        if "log" not in tomllib.loads(Path(config_path).read_text(encoding="utf-8")):
            return None, None, ""
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None, None, ""
    graph = current_graph()
    try:
        config = load_config(config_path, graph=graph)
    except ConfigError as exc:
        return None, None, f"no prediction table: {exc}"
    if "log" not in config.tables:
        return None, None, ""
    table, what = prediction_table(config, graph.for_config(config), store, keys)
    return config, table, what


@main.command("verify")
@click.option("--rerun", is_flag=True, help="Also recompute the config's stages and compare "
                                            "digests (reproducibility check).")
@common_options
@handle_errors
def verify_cmd(rerun: bool, opts: Options) -> None:
    """Re-hash every data file against its manifest; report corrupted or missing files."""
    from softrom.pipeline.graph import rerun as rerun_stages

    store = _store(opts)
    with store.reading():
        artifacts = list(store.artifacts())
        problems = store.verify(artifacts)
        damaged = store.damaged(problems)
        repairs = {f"{s}/{k}": repair_hint(store, s, k) for s, k in damaged}
    report: dict[str, Any] = {"artifacts": len(artifacts),
                              "problems": [{"path": str(p.path), "kind": p.kind,
                                            "detail": p.detail, "stage": p.stage,
                                            "key": p.key} for p in problems],
                              "damaged": [{"artifact": a, "repair": cmd}
                                          for a, cmd in repairs.items()]}
    if not opts.json:
        for p in problems:
            click.echo(str(p))
        for artifact, cmd in repairs.items():
            click.echo(f"damaged artifact {artifact}; repair: {cmd}")
        click.echo(f"verified {len(artifacts)} artifacts: "
                   f"{len(problems) or 'no'} problem{'s' if len(problems) != 1 else ''}")
    failed = bool(problems)
    if rerun:
        graph, config, _ = _setup(opts)
        results = rerun_stages(config, store, graph=graph, jobs=opts.jobs,
                               backend=opts.backend, scheduler=opts.scheduler,
                               progress=opts.progress)
        report["rerun"] = [{"stage": r.stage, "key": r.key, "status": r.status,
                            "differences": r.differences} for r in results]
        if not opts.json:
            for r in results:
                shown = r.differences[:5]
                more = len(r.differences) - len(shown)
                extra = (f"  differs: {', '.join(shown)}" + (f" and {more} more files"
                                                             if more else "")
                         ) if r.differences else ""
                click.echo(f"{r.stage:<12} {r.status:<8} {r.key[:12]}{extra}")
        failed = failed or any(r.status == "differs" for r in results)
    if opts.json:
        click.echo(json.dumps(report, indent=2))
    if failed:
        raise SystemExit(EXIT_FAILURE)


@main.command("gc")
@click.option("--dry-run", is_flag=True, help="Only list what would be removed.")
@common_options
@handle_errors
def gc_cmd(dry_run: bool, opts: Options) -> None:
    """Remove artifacts no ref reaches (and leftovers of crashed runs)."""
    store = _store(opts)
    if not dry_run and store.root.is_dir() and not store.writable():
        raise UsageError(f"store {store.root} is read-only: gc needs to write to it "
                         f"(softrom gc --dry-run lists what it would remove)")
    removed = store.gc(dry_run=dry_run,
                       on_wait=lambda m: click.echo(m, err=True))
    total = sum(size for _, size in removed)
    if opts.json:
        click.echo(json.dumps({"dry_run": dry_run, "bytes": total,
                               "removed": [{"path": str(p), "size": s} for p, s in removed]},
                              indent=2))
        return
    verb = "would remove" if dry_run else "removed"
    for path, size in removed:
        click.echo(f"{verb} {path} ({human_size(size)})")
    click.echo(f"{verb} {len(removed)} entries, {human_size(total)}")


@main.command("config")
@click.option("--defaults", "mode", flag_value="defaults", default=True,
              help="Print the complete effective config (defaults filled in) as TOML.")
@click.option("--reference", "mode", flag_value="reference",
              help="Print the reference of every config key (Markdown).")
@common_options
@handle_errors
def config_cmd(mode: str, opts: Options) -> None:
    """The effective config as commented TOML, or the reference of every key."""
    from softrom.pipeline.config import effective_toml, load_config
    from softrom.pipeline.reference import config_reference

    graph = current_graph()
    if mode == "reference":
        click.echo(config_reference(graph), nl=False)
        return
    click.echo(effective_toml(load_config(opts.config, mesh=opts.mesh, graph=graph), graph),
               nl=False)


@main.group("bench")
def bench() -> None:
    """Benchmarks; every result is a ratio against a baseline measured in the same run."""


@bench.command("store")
@click.option("--mb", "megabytes", type=click.FloatRange(min=0, min_open=True), default=64.0,
              show_default=True, help="Size of the test array (MiB).")
@click.option("--repeat", type=click.IntRange(min=1), default=3, show_default=True,
              help="Repetitions; the fastest of each is kept.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@handle_errors
def bench_store_cmd(megabytes: float, repeat: int, as_json: bool) -> None:
    """Store overhead (hash, fsync, manifest, rename; verify on open) vs plain h5py/zarr."""
    from softrom.bench.store import bench_store

    result = {**bench_provenance(), **bench_store(megabytes, repeat)}
    if as_json:
        click.echo(json.dumps(result, indent=2))
        return
    click.echo(f"array {human_size(result['bytes'])}, best of {repeat}")
    for name in ("publish_h5", "publish_h5_vs_fsync", "publish_zarr", "open_verified"):
        r = result[name]
        click.echo(f"{name:<20} softrom {r['softrom_s']:.3f} s  baseline {r['baseline_s']:.3f} s"
                   f"  ratio {r['ratio']:.2f}")
    click.echo(f"sha256 {result['hash_mib_per_s']:.0f} MiB/s")


def _register_commands() -> None:
    from softrom.pipeline.commands import build, control, draw, fem, predict, real, rom, serve

    for module in (fem, build, control, draw, predict, real, rom, serve):
        module.register(main)


_register_commands()

if __name__ == "__main__":
    sys.exit(main())
