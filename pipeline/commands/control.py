"""CLI: ``softrom control``, ``softrom compare``, ``softrom bench control``.

Each runs closed loops of the online controllers (``softrom.runtime``) against the FEM
plant of the config's robot, with the model of the config's ref in the store.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import click
import numpy as np
from softrom.pipeline.options import (
    EXIT_FAILURE,
    EXIT_USAGE,
    Options,
    bench_provenance,
    common_options,
)

_KINDS = ("tpwl", "rompc", "koopman")


class _Fail(Exception):
    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def _setup(opts: Options, task: str | None, duration: float | None, seed: int | None,
           noise_std: float | None = None) -> dict[str, Any]:
    """Config, settings, reference and FEM of a command; errors become exit codes."""
    from softrom.pipeline.config import ConfigError, load_config
    from softrom.runtime.settings import ControlSettings, SettingsError
    from softrom.runtime.tasks import TaskError, make_task

    try:
        cfg = load_config(opts.config, mesh=opts.mesh)
        overrides: dict[str, Any] = {}
        if duration is not None:
            overrides["duration"] = duration
        if seed is not None:
            overrides["seed"] = seed
        if noise_std is not None:
            overrides["noise_std"] = noise_std
        settings = ControlSettings.from_table(cfg["control"], **overrides)
        spec = task or cfg["task"].get("name", "figure8")
        reference = make_task(spec, cfg["task"], start=settings.settle_time,
                              sample_dt=settings.feedback_dt)
        robot = cfg.robot
    except (ConfigError, SettingsError, TaskError) as exc:
        raise _Fail(str(exc), EXIT_USAGE) from None
    from softrom.fem import FEM

    if abs(robot.dt - settings.feedback_dt) > 1e-12:
        raise _Fail(f"control.feedback_dt = {settings.feedback_dt:g} s differs from the "
                    f"robot's step robot.dt = {robot.dt:g} s", EXIT_USAGE)
    return {"config": cfg, "settings": settings, "reference": reference, "robot": robot,
            "fem": FEM(robot), "task": spec}


def _plant(ctx: dict[str, Any]) -> Any:
    from softrom.runtime.plant import FEMPlant

    robot, s = ctx["robot"], ctx["settings"]
    return FEMPlant(ctx["fem"], robot.measured_nodes, robot.end_effector, s.noise_std, s.seed,
                    robot_digest=robot.digest)


def _run_one(opts: Options, ctx: dict[str, Any], kind: str, *, reuse: bool = False) -> Any:
    """Run controller ``kind`` in closed loop; with ``reuse``, a stored identical run instead.

    The loop is deterministic (seeded noise, deterministic FEM), so a run stored under the
    same key has the same trajectory; only its timings are from the earlier run.
    """
    from softrom.runtime.closed_loop import run_closed_loop
    from softrom.runtime.experiment import ModelMismatch, build_controller
    from softrom.runtime.loader import LoadError
    from softrom.runtime.tasks import TaskError

    name = ctx["config"].name
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            controller = build_controller(kind, opts.store, name, ctx["settings"],
                                          ctx["reference"], ctx["robot"].digest)
        for w in caught:
            click.echo(f"warning: {w.message}", err=True)
    except LoadError as exc:
        raise _Fail(f"{exc}\nbuild the model first: softrom run --config {opts.config} "
                    f"--store {opts.store}", EXIT_FAILURE) from None
    except (ModelMismatch, TaskError) as exc:
        raise _Fail(str(exc), EXIT_USAGE) from None
    if reuse:
        stored = _stored_run(opts, ctx, kind, controller.settings)
        if stored is not None:
            return stored
    bar = None
    if opts.progress:
        from tqdm import tqdm

        bar = tqdm(total=int(round(ctx["settings"].duration / ctx["settings"].feedback_dt)) + 1,
                   desc=f"{kind} closed loop", unit="step", leave=False)
    progress = (lambda k, n: bar.update(1)) if bar is not None else None
    try:
        run = run_closed_loop(_plant(ctx), controller, controller.settings, ctx["reference"],
                              progress)
    finally:
        if bar is not None:
            bar.close()
    model = controller.model
    run.info["model"] = getattr(model, "provenance", None) or dict(model.metadata)
    return run


def _ref_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_.-") or "run"


def _run_key(opts: Options, ctx: dict[str, Any], kind: str, settings: Any
             ) -> tuple[str, str, dict[str, str], dict[str, Any]]:
    """(key, ref name, input keys, parameters) of the stored run of controller ``kind``."""
    from softrom.pipeline.store import Store

    keys = Store(opts.store).resolve(ctx["config"].name)
    inputs = {k: v for k, v in keys.items()
              if k in ({"pod", "tpwl", "discretize", "lqr"} if kind == "tpwl" else
                       {"pod", "linear"} if kind == "rompc" else {"koopman", "pod"})}
    params = {"controller": kind, "task": ctx["task"],
              "settings": dataclasses.asdict(settings), "robot": ctx["robot"].digest}
    blob = json.dumps({"stage": "control", "params": params, "inputs": inputs},
                      sort_keys=True, default=list)
    key = hashlib.sha256(blob.encode()).hexdigest()
    ref = _ref_name(f"run-{ctx['config'].name}-{ctx['task']}-{kind}")
    return key, ref, inputs, params


def _stored_run(opts: Options, ctx: dict[str, Any], kind: str, settings: Any) -> Any:
    """The stored run of ``kind`` with these settings (digests checked), or None."""
    from types import SimpleNamespace

    from softrom.pipeline.store import Store
    from softrom.runtime.closed_loop import load_run

    store = Store(opts.store)
    key, ref, _, _ = _run_key(opts, ctx, kind, settings)
    if not store.exists("control", key):
        return None
    data = load_run(store.open("control", key).path / "data.h5")
    store.write_ref(ref, {"control": key}, config=ctx["config"].name)
    return SimpleNamespace(controller=kind, t=data["t"], z=data["z"], target=data["target"],
                           settings=settings, summary=data["summary"], stored_key=key)


def _store_run(opts: Options, ctx: dict[str, Any], run: Any) -> Path:
    """Publish the run as artifact ``control/<key>`` and point ref ``run-<cfg>-<task>-<kind>``."""
    from softrom.pipeline.store import Store, StoreError
    from softrom.runtime.closed_loop import save_run

    store = Store(opts.store)
    key, ref, inputs, params = _run_key(opts, ctx, run.controller, run.settings)
    if store.exists("control", key):
        # Same model, settings, task and seed: the stored run has the same trajectory (the
        # loop is deterministic); only its timings differ, so it is kept.
        store.write_ref(ref, {"control": key}, config=ctx["config"].name)
        return store.artifact_dir("control", key) / "data.h5"
    writer = store.begin("control", key)
    try:
        save_run(run, writer.dir / "data.h5", attrs={"task": ctx["task"],
                                                     "config": ctx["config"].name})
        from softrom.pipeline import __version__

        art = writer.publish({"code_version": 1, "parameters": params, "inputs": inputs,
                              "package_version": __version__,
                              "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                              "wall_time": run.wall_seconds})
    except StoreError:
        writer.abort()
        raise
    store.write_ref(ref, {"control": key}, config=ctx["config"].name)
    return art.path / "data.h5"


def _fmt_summary(name: str, out: dict[str, Any]) -> str:
    return (f"{name:8s} MSE {out['mse_mm2']:.4f} mm²  max violation "
            f"{out['max_violation_mm']:.2f} mm ({100 * out['violation_fraction']:.1f} % of "
            f"the time)  QP {out['qp_ms']['mean']:.2f} / {out['qp_ms']['min']:.2f} / "
            f"{out['qp_ms']['max']:.2f} ms  controller {out['controller_ms']['mean']:.2f} ms "
            f"(max {out['controller_ms']['max']:.2f})  calls {out['calls']}  SCP it. "
            f"{out['scp_iterations_mean']:.2f}  fallbacks {out['fallbacks']}  real time × "
            f"{out['realtime_factor']:.2f}")


def _guard(func):
    def inner(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except _Fail as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.code)
    inner.__name__ = func.__name__
    inner.__doc__ = func.__doc__
    return inner


_task_opt = click.option("--task", default=None,
                         help="figure8, circle, setpoint or csv:PATH (columns t, x, y); "
                              "default: task.name of the config.")
_duration_opt = click.option("--duration", type=click.FloatRange(min=0, min_open=True),
                             default=None, help="Run length in s (default control.duration).")
_seed_opt = click.option("--seed", type=int, default=None,
                         help="Measurement-noise seed (default control.seed).")
_noise_opt = click.option("--noise-std", "noise_std", type=click.FloatRange(min=0), default=None,
                          help="Measurement-noise standard deviation (default "
                               "control.noise_std = sqrt(0.1), the paper's).")


@click.command("control")
@common_options
@_task_opt
@click.option("--controller", "kind", type=click.Choice(_KINDS), default="tpwl",
              show_default=True, help="Which controller to run.")
@_duration_opt
@_seed_opt
@_noise_opt
@click.option("--plot", "plot_dir", type=click.Path(path_type=Path), default=None,
              help="Write PNGs (x-y path, x(t)/y(t), tensions, controller time) here.")
@_guard
def control_cmd(opts: Options, task: str | None, kind: str, duration: float | None,
                seed: int | None, noise_std: float | None, plot_dir: Path | None) -> None:
    """Run a controller in closed loop on the config's FEM robot and store the run."""
    from softrom.runtime.closed_loop import summarize

    ctx = _setup(opts, task, duration, seed, noise_std)
    run = _run_one(opts, ctx, kind)
    out = summarize(run)
    path = _store_run(opts, ctx, run)
    if plot_dir is not None:
        from softrom.runtime.plots import plot_run

        plot_run(run, plot_dir)
    if opts.json:
        click.echo(json.dumps(out, indent=2))
    else:
        click.echo(_fmt_summary(kind, out))
        click.echo(f"run stored in {path}" + (f"; pictures in {plot_dir}" if plot_dir else ""))


_PAPER = {"rompc": (5.80, 10, 9, 18, 2.44, 0.42), "koopman": (0.17, 21, 17, 38, 0.53, 0.34),
          "tpwl": (0.07, 17, 10, 34, 0.18, 0.058)}
_LABEL = {"rompc": "ROMPC", "koopman": "Koopman", "tpwl": "TPWL + SCP"}


def comparison_markdown(results: dict[str, dict[str, Any]], config: str, task: str) -> str:
    """Table I of the paper with our numbers beside the paper's."""
    lines = [f"# Controller comparison: config `{config}`, task `{task}`", "",
             "| method | MSE (mm²) | QP time mean / min / max (ms) | max violation (mm) "
             "| time outside (%) | controller mean (ms) | calls | fallbacks |",
             "|---|---|---|---|---|---|---|---|"]
    for kind in ("rompc", "koopman", "tpwl"):
        if kind not in results:
            continue
        r = results[kind]
        q = r["qp_ms"]
        lines.append(f"| {_LABEL[kind]} | {r['mse_mm2']:.3f} | {q['mean']:.2f} / {q['min']:.2f}"
                     f" / {q['max']:.2f} | {r['max_violation_mm']:.2f} | "
                     f"{100 * r['violation_fraction']:.1f} | {r['controller_ms']['mean']:.2f} | "
                     f"{r['calls']} | {r['fallbacks']} |")
    lines += ["", "The paper (SOFA + Gurobi on a 2.5 GHz Core i5; recomputed from its recorded "
              "runs):", "",
              "| method | MSE (mm²) | QP time mean / min / max (ms) | max violation (mm) "
              "| time outside (%) |", "|---|---|---|---|---|"]
    for kind in ("rompc", "koopman", "tpwl"):
        p = _PAPER[kind]
        lines.append(f"| {_LABEL[kind]} | {p[0]:.2f} | {p[1]} / {p[2]} / {p[3]} | {p[4]:.2f} | "
                     f"{100 * p[5]:.1f} |")
    if all(k in results for k in _KINDS):
        order = sorted(_KINDS, key=lambda k: results[k]["mse_mm2"])
        lines += ["", f"Ordering by MSE (best first): {', '.join(_LABEL[k] for k in order)} "
                      f"(the paper: TPWL + SCP, Koopman, ROMPC)."]
    return "\n".join(lines) + "\n"


@click.command("compare")
@common_options
@_task_opt
@_duration_opt
@_seed_opt
@_noise_opt
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Folder for comparison.md/.json/.png (default: reports/<config>-<task>).")
@_guard
def compare_cmd(opts: Options, task: str | None, duration: float | None, seed: int | None,
                noise_std: float | None, out_dir: Path | None) -> None:
    """Run ROMPC, Koopman and TPWL + SCP on the same plant, noise and task (Table I)."""
    from softrom.runtime.closed_loop import summarize
    from softrom.runtime.plots import plot_comparison

    ctx = _setup(opts, task, duration, seed, noise_std)
    runs, results = {}, {}
    for kind in ("rompc", "koopman", "tpwl"):
        run = _run_one(opts, ctx, kind, reuse=True)
        runs[kind] = run
        stored = getattr(run, "stored_key", None)
        if stored is None:
            results[kind] = summarize(run)
            _store_run(opts, ctx, run)
        else:
            results[kind] = run.summary
        if not opts.json and not opts.quiet:
            note = f"  (stored run control/{stored[:12]})" if stored else ""
            click.echo(_fmt_summary(kind, results[kind]) + note, err=True)
    out_dir = out_dir or Path("reports") / _ref_name(f"{ctx['config'].name}-{ctx['task']}")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "comparison.json").write_text(json.dumps(
        {"tpwl": results["tpwl"], "rompc": results["rompc"], "koopman": results["koopman"]},
        indent=2) + "\n")
    md = comparison_markdown(results, ctx["config"].name, ctx["task"])
    (out_dir / "comparison.md").write_text(md)
    plot_comparison(runs, out_dir / "comparison.png")
    if opts.json:
        click.echo(json.dumps({k: results[k] for k in ("tpwl", "rompc", "koopman")}, indent=2))
    else:
        click.echo(md)
        click.echo(f"report: {out_dir / 'comparison.md'}, {out_dir / 'comparison.json'}; "
                   f"picture: {out_dir / 'comparison.png'}")


_TARGETS = {"mse_mm2": 0.10, "max_violation_mm": 0.5, "qp_mean_ms": 2.0, "qp_max_ms": 8.0,
            "controller_mean_ms": 5.0, "fallbacks": 0, "realtime_factor": 1.0}


def _baseline_qp_ms(repeats: int = 200) -> float:
    """Median time of one fixed small OSQP solve (the machine-speed baseline of this run)."""
    import osqp
    import scipy.sparse as sp

    rng = np.random.default_rng(0)
    n, m = 30, 60
    M = rng.standard_normal((n, n))
    P = sp.triu(sp.csc_matrix(M @ M.T + n * np.eye(n)), format="csc")
    A = sp.csc_matrix(rng.standard_normal((m, n)))
    q, lo, hi = rng.standard_normal(n), -np.ones(m), np.ones(m)
    prob = osqp.OSQP()
    prob.setup(P=P, q=q, A=A, l=lo, u=hi, verbose=False, warm_starting=False, polishing=False)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        prob.update(q=q)
        prob.solve()
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


@click.command("control")
@common_options
@click.option("--configs", default=None,
              help="Comma-separated configs to measure (default: diamond-paper,diamond).")
@_task_opt
@_duration_opt
@_noise_opt
@_guard
def bench_control_cmd(opts: Options, configs: str | None, task: str | None,
                      duration: float | None, noise_std: float | None) -> None:
    """Measure the TPWL + SCP closed loop against issue 5's targets on each config."""
    from softrom.runtime.closed_loop import summarize
    from softrom.runtime.threads import single_threaded_blas

    names = (configs.split(",") if configs else ["diamond-paper", "diamond"])
    report: dict[str, Any] = {}
    with single_threaded_blas():
        baseline = _baseline_qp_ms()
    report["baseline_qp_ms"] = baseline
    failed = False
    for name in names:
        o = dataclasses.replace(opts, config=name)
        try:
            ctx = _setup(o, task, duration, None, noise_std)
            run = _run_one(o, ctx, "tpwl")
        except _Fail as exc:
            report[name] = {"error": str(exc)}
            failed = True
            continue
        out = summarize(run)
        steps = run.info.get("steps", len(run.t))
        fem_step_ms = 1e3 * run.info.get("plant_seconds", 0.0) / max(steps - 1, 1)
        ctrl_step_ms = 1e3 * run.info.get("controller_seconds", 0.0) / steps
        checks = {
            "mse_mm2": out["mse_mm2"] <= _TARGETS["mse_mm2"],
            "max_violation_mm": out["max_violation_mm"] <= _TARGETS["max_violation_mm"],
            "qp_mean_ms": out["qp_ms"]["mean"] <= _TARGETS["qp_mean_ms"],
            "qp_max_ms": out["qp_ms"]["max"] <= _TARGETS["qp_max_ms"],
            "controller_mean_ms": out["controller_ms"]["mean"] <= _TARGETS["controller_mean_ms"],
            "fallbacks": out["fallbacks"] == 0,
            "realtime_factor": out["realtime_factor"] >= _TARGETS["realtime_factor"],
        }
        report[name] = {**out, "plant_step_ms": fem_step_ms,
                        "controller_step_ms": ctrl_step_ms,
                        "controller_realtime_factor":
                            1e3 * run.settings.feedback_dt / max(ctrl_step_ms, 1e-9),
                        "qp_mean_per_baseline_qp": out["qp_ms"]["mean"] / baseline,
                        "controller_mean_per_baseline_qp":
                            out["controller_ms"]["mean"] / baseline,
                        "targets": _TARGETS, "meets": checks}
        if not opts.json:
            click.echo(_fmt_summary(name, out))
            click.echo("  targets: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}"
                                                 for k, v in checks.items()))
    if opts.json:
        click.echo(json.dumps({**bench_provenance(), **report}, indent=2))
    else:
        click.echo(f"baseline: one fixed 30-variable OSQP solve takes {baseline:.3f} ms here")
    if failed:
        sys.exit(EXIT_FAILURE)


def register(main: click.Group) -> None:
    """Add ``control``, ``compare`` and ``bench control`` to the softrom group."""
    main.add_command(control_cmd, "control")
    main.add_command(compare_cmd, "compare")
    main.commands["bench"].add_command(bench_control_cmd, "control")
