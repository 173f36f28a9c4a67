"""CLI: ``softrom control``, ``softrom compare``, ``softrom bench control``, ``softrom bench
ssmr``.

Every list of controllers here (``--controller``'s choices, the stages of each one's model,
the comparison's order, labels and table) is the runtime's registry,
:data:`softrom.runtime.controllers.CONTROLLERS`; the benchmarks' measurements are
:mod:`softrom.bench.control`'s.

Each runs closed loops of the online controllers (``softrom.runtime``) against the FEM
plant of the config's robot; a config without ``[robot]`` (models fitted on a measured
log) runs them on the SSM fitted on its log instead, and says so; ``--plant rom`` runs them
on the config's hyper-reduced model (the ``ecsw`` stage, :mod:`softrom.runtime.hrom`) and
says so (its runs, refs and reports are kept apart from the FEM plant's). The model is the one the
config's *current* keys name (as ``softrom status`` computes them), never a ref written
earlier: a missing, stale or damaged stage is reported and the command stops (exit 2) unless
``--build`` brings it up to date.

A closed-loop run is stored like a stage artifact (``control/<key>``, the same manifest):
its key covers the controller, the task (shape keys, or the CSV file's content), every
controller setting, the robot, the model's artifact keys and the code that runs the loop.
The loop is deterministic, so ``control`` and ``compare`` report a stored run of the same
key instead of running it again. With a read-only store the results go to ``--out`` only.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import click
from softrom.pipeline.options import (
    EXIT_FAILURE,
    EXIT_USAGE,
    Options,
    bench_provenance,
    common_options,
    current_graph,
    human_size,
)


def _registry() -> Any:
    """The runtime's controllers (imported on use: ``softrom --help`` loads no runtime)."""
    from softrom.runtime.controllers import CONTROLLERS

    return CONTROLLERS


class _ControllerChoice(click.Choice):
    """``--controller``: the registered controllers, read when the option is parsed (so a
    controller registered after this module was imported is a choice too)."""

    def __init__(self) -> None:
        super().__init__(())

    @property
    def choices(self) -> tuple[str, ...]:
        return tuple(_registry())

    @choices.setter
    def choices(self, value: Any) -> None:
        pass

class _QPChoice(click.Choice):
    """``--qp``: the solvers of ``control.qp_solver``, read when the option is parsed."""

    def __init__(self) -> None:
        super().__init__(())

    @property
    def choices(self) -> tuple[str, ...]:
        from softrom.runtime.settings import QP_SOLVERS

        return QP_SOLVERS

    @choices.setter
    def choices(self, value: Any) -> None:
        pass

#: The code that runs a closed loop (its digest is part of a run's key).
LOOP_CODE = ("softrom.runtime.experiment", "softrom.runtime.closed_loop",
             "softrom.runtime.plant", "softrom.runtime.tasks", "softrom.fem")

#: The plants ``--plant`` offers: the FEM, or the hyper-reduced model of the ``ecsw`` stage.
PLANTS = ("fem", "rom")


class _Fail(Exception):
    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def _writable_dir(path: Path) -> bool:
    """Create ``path`` if needed and prove a file can be written in it."""
    import tempfile

    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
        return True
    except OSError:
        return False


def _setup(opts: Options, task: str | None, duration: float | None, seed: int | None,
           noise_std: float | None = None) -> dict[str, Any]:
    """Config, settings, reference, model keys and FEM of a command; errors become exit codes."""
    from softrom.pipeline.config import ConfigError, load_config
    from softrom.runtime.tasks import TaskError, make_task
    from softrom.store import Store

    graph = current_graph()
    try:
        cfg = load_config(opts.config, mesh=opts.mesh, graph=graph)
        graph = graph.for_config(cfg)
        overrides: dict[str, Any] = {}
        if duration is not None:
            overrides["duration"] = duration
        if seed is not None:
            overrides["seed"] = seed
        if noise_std is not None:
            overrides["noise_std"] = noise_std
        if cfg.robot_table is None:
            robot, settings = _logged_robot(cfg, overrides)
        else:
            robot, settings = cfg.robot, cfg.control_settings(**overrides)
        spec = task or cfg["task"]["name"]
        reference = make_task(spec, cfg["task"], start=settings.settle_time,
                              sample_dt=settings.feedback_dt, track=settings.track)
        keys = graph.keys(cfg)
    except (ConfigError, TaskError) as exc:
        raise _Fail(str(exc), EXIT_USAGE) from None
    if abs(robot.dt - settings.feedback_dt) > 1e-12:
        what = ("the log's sample interval" if isinstance(robot, _LoggedRobot)
                else "the robot's step robot.dt")
        raise _Fail(f"control.feedback_dt = {settings.feedback_dt:g} s differs from {what} = "
                    f"{robot.dt:g} s", EXIT_USAGE)
    _check_inputs(robot, reference, settings)
    return {"config": cfg, "graph": graph, "keys": keys, "settings": settings,
            "reference": reference, "robot": robot, "task": spec, "store": Store(opts.store)}


@dataclasses.dataclass(frozen=True)
class _LoggedRobot:
    """A robot known only from its recordings (a config with ``[log]`` and no ``[robot]``)."""

    name: str
    digest: str
    dt: float
    inputs: tuple[str, ...]
    log: Path


def _logged_robot(cfg: Any, overrides: dict[str, Any]) -> tuple[_LoggedRobot, Any]:
    """The recorded robot and the settings; ``u_min`` and ``u_max`` default to each input's
    lowest and largest logged value (the range the model has seen; a log's inputs may be
    signed)."""
    import numpy as np
    from softrom.core.schema import SchemaError
    from softrom.pipeline.config import ConfigError
    from softrom.runtime.settings import ControlSettings, SettingsError
    from softrom.stages.log import LogError, read_log

    table = cfg.tables.get("log")
    if table is None or not table["decays"]:
        raise ConfigError("log.decays" if table else "log", "a config without [robot] runs its "
                          "controllers on the SSM fitted on its recordings, and it has none",
                          cfg.path.name, "add a [log] table with decays and runs (or a [robot] "
                          "table for a FEM plant)")
    try:
        log = read_log(table, cfg.base_dir)
        settings = ControlSettings.from_table(cfg["control"], **overrides)
        u = np.vstack([e.u for e in (*log.runs, *log.decays)])
        names = [f"the largest logged log.inputs[{i}] ({n!r})"
                 for i, n in enumerate(log.input_names)]
        settings = settings.for_robot(list(log.input_max), names, lower=list(u.min(axis=0)),
                                      lower_keys=[n.replace("largest", "lowest") for n in names])
    except LogError as exc:
        raise ConfigError("log", str(exc), cfg.path.name) from None
    except SchemaError as exc:
        raise ConfigError(exc.key, exc.message, cfg.path.name) from None
    except SettingsError as exc:
        key, _, problem = str(exc).partition(": ")
        raise ConfigError(key, problem, cfg.path.name) from None
    return _LoggedRobot(name=cfg.path.stem, digest=f"log:{log.digest}", dt=log.dt,
                        inputs=log.input_names, log=cfg.path), settings


def _check_inputs(robot: Any, reference: Any, settings: Any) -> None:
    """Before any model is built or run: a moving reference in more tracked coordinates than
    the robot has inputs cannot be followed (exit 2). The set-point warning comes later,
    once, from the controller's own check."""
    from softrom.runtime.experiment import check_reachable
    from softrom.runtime.tasks import TaskError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_reachable(reference, settings, len(robot.inputs), f"robot {robot.name!r}")
    except TaskError as exc:
        raise _Fail(str(exc), EXIT_USAGE) from None


def _kinds(ctx: dict[str, Any], kinds: tuple[str, ...]) -> tuple[str, ...]:
    """The controllers of ``kinds`` whose models the config builds (a log config: those
    fitted on its log)."""
    return tuple(k for k in kinds if all(s in ctx["graph"] for s in _stages(ctx, k)))


def _stages(ctx: dict[str, Any], kind: str) -> tuple[str, ...]:
    """The stages controller ``kind``'s model is made of; a model fitted on a log has no
    basis."""
    stages = _registry()[kind].model_stages
    return stages if "pod" in ctx["graph"] else tuple(s for s in stages if s != "pod")


def _task_parameters(ctx: dict[str, Any]) -> dict[str, Any]:
    """What of the task the run depends on: the shape's keys, or the CSV file (by content)."""
    spec, table = ctx["task"], ctx["config"]["task"]
    if spec.startswith("csv:"):
        return {"spec": "csv", "file": Path(spec[4:]).expanduser().resolve()}
    if spec == "csv":
        return {"spec": "csv", "file": table["csv"]}
    return {"spec": spec, **{k: v for k, v in table.items() if k not in ("name", "csv")}}


def require_model(opts: Options, ctx: dict[str, Any], kinds: tuple[str, ...],
                  build: bool) -> None:
    """Make sure the stages of ``kinds``' models are built and intact at the current keys.

    Without ``build`` a missing, stale or damaged stage stops the command (exit 2), naming
    it and the command that builds it; with ``build`` they are brought up to date first.
    """
    from softrom.pipeline.graph import run

    store, keys, cfg = ctx["store"], ctx["keys"], ctx["config"]
    missing = [k for k in kinds if k not in _kinds(ctx, kinds)]
    if missing:
        raise _Fail(f"config {cfg.path.name} builds no model for {', '.join(missing)}: "
                    f"without [robot] only the models fitted on a log exist "
                    f"({', '.join(_kinds(ctx, tuple(_registry()))) or 'none'})", EXIT_USAGE)
    needed = {s for k in kinds for s in _stages(ctx, k)}
    if isinstance(ctx["robot"], _LoggedRobot):
        needed.add("ssm")                     # the plant: the SSM fitted on the log
    if ctx.get("plant") == "rom":
        needed.add(_plant_stage(ctx))         # the plant: the hyper-reduced model
    needed = sorted(needed)
    problems = []
    with store.reading():
        stale = ctx["graph"].explain(cfg, store, keys)
        for stage in needed:
            key = keys[stage].key
            if store.exists(stage, key):
                damage = store.check(stage, key)
                if damage:
                    problems.append(f"{stage} is damaged ({damage[0]})")
            elif stage in stale:
                problems.append(f"{stage} is stale ({'; '.join(stale[stage])})")
            else:
                problems.append(f"{stage} is missing")
    if not problems:
        return
    if not build:
        raise _Fail(f"the model of config {cfg.path} is not up to date in {store.root}: "
                    + "; ".join(problems) + f"\nbuild it: softrom run --config {opts.config} "
                    f"--store {opts.store} (or pass --build)", EXIT_USAGE)
    def on_event(kind: str, info: dict[str, Any]) -> None:
        if kind == "done" and not opts.quiet and not opts.json:
            r = info["result"]
            click.echo(f"{r.stage:<12} {r.status:<8} {r.seconds:9.2f} s  {r.key[:12]}  "
                       f"{human_size(r.size)}", err=True)

    run(cfg, store, needed, graph=ctx["graph"], jobs=opts.jobs, backend=opts.backend,
        scheduler=opts.scheduler, progress=opts.progress, on_event=on_event)


def _model_keys(ctx: dict[str, Any], kind: str) -> dict[str, str]:
    return {s: ctx["keys"][s].key for s in _stages(ctx, kind)}


def _run_key(ctx: dict[str, Any], kind: str, settings: Any) -> Any:
    """The :class:`StageKey` of the stored run of controller ``kind``."""
    from softrom.pipeline.graph import StageKey
    from softrom.pipeline.keys import CODE, cache_key, canonical_json

    plant = {"plant": "rom"} if ctx.get("plant") == "rom" else {}
    params = json.loads(canonical_json({
        "controller": kind, "task": _task_parameters(ctx),
        "settings": dataclasses.asdict(settings), "robot": ctx["robot"].digest, **plant}))
    inputs = _model_keys(ctx, kind)
    modules = LOOP_CODE
    if plant:
        stage = _plant_stage(ctx)
        inputs[stage] = ctx["keys"][stage].key
        modules = (*LOOP_CODE, "softrom.runtime.hrom")
    code = CODE.digest(*modules)
    return StageKey(cache_key("control", params, inputs, code), params, inputs, code)


def _ref_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_.-") or "run"


def _run_ref(ctx: dict[str, Any], kind: str) -> str:
    plant = "-rom-plant" if ctx.get("plant") == "rom" else ""
    return _ref_name(f"run-{ctx['config'].ref_name}-{ctx['task']}-{kind}{plant}")


def _run_one(opts: Options, ctx: dict[str, Any], kind: str, *, reuse: bool = False) -> Any:
    """Run controller ``kind`` in closed loop; with ``reuse``, a stored identical run instead.

    The loop is deterministic (seeded noise, deterministic FEM), so a run stored under the
    same key has the same trajectory; only its timings are from the earlier run. A stored
    run says so: ``run.info["stored_key"]``, and ``run.info["summary"]`` is its summary.
    The warnings of building the controller are said once per command.
    """
    from softrom.fem import FEM
    from softrom.pipeline.options import print_warning
    from softrom.runtime.closed_loop import run_closed_loop
    from softrom.runtime.experiment import ModelMismatch, build_controller
    from softrom.runtime.loader import LoadError
    from softrom.runtime.plant import FEMPlant
    from softrom.runtime.tasks import TaskError

    store = ctx["store"]
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            controller = build_controller(kind, store, _model_keys(ctx, kind), ctx["settings"],
                                          ctx["reference"], ctx["robot"].digest)
        for w in caught:
            print_warning(str(w.message))
    except LoadError as exc:
        raise _Fail(f"{exc}\nrepair it: softrom run --config {opts.config} "
                    f"--store {opts.store}", EXIT_FAILURE) from None
    except (ModelMismatch, TaskError) as exc:
        raise _Fail(str(exc), EXIT_USAGE) from None
    key = _run_key(ctx, kind, controller.settings)
    if reuse:
        stored = _stored_run(ctx, kind, controller.settings, key)
        if stored is not None:
            return stored
    bar = None
    if opts.progress:
        from tqdm import tqdm

        bar = tqdm(total=int(round(ctx["settings"].duration / ctx["settings"].feedback_dt)) + 1,
                   desc=f"{kind} closed loop", unit="step", leave=False)
    progress = (lambda k, n: bar.update(1)) if bar is not None else None
    robot, s = ctx["robot"], controller.settings
    if isinstance(robot, _LoggedRobot):
        plant = _ssm_plant(ctx, s)
    elif ctx.get("plant") == "rom":
        plant = _rom_plant(ctx, s)
    else:
        plant = FEMPlant(FEM(robot), robot.measured_nodes, robot.end_effector, s.noise_std,
                         s.seed, robot_digest=robot.digest)
    try:
        run = run_closed_loop(plant, controller, controller.settings, ctx["reference"],
                              progress)
    finally:
        if bar is not None:
            bar.close()
    run.info["model"] = _model_keys(ctx, kind)
    run.info["run_key"] = key.key
    run.stage_key = key
    return run


def _ssm_plant(ctx: dict[str, Any], settings: Any) -> Any:
    """The plant of a robot known from its log: the SSM fitted on it (said on stderr)."""
    from softrom.runtime.loader import load_ssm
    from softrom.runtime.plant import SSMPlant

    model, meta = load_ssm(ctx["store"], {"ssm": ctx["keys"]["ssm"].key})
    if not ctx.get("plant_said"):
        click.echo(f"plant: the SSM fitted on {ctx['robot'].log.name} (the log's robot is not "
                   f"simulated: a config without [robot] has no FEM), so the results measure "
                   f"the controllers on that model, not on the robot", err=True)
        ctx["plant_said"] = True
    return SSMPlant(model, meta["ee_equilibrium"], settings.feedback_dt, settings.noise_std,
                    settings.seed, robot_digest=meta["robot_digest"], u_min=settings.u_min)


def _rom_plant(ctx: dict[str, Any], settings: Any) -> Any:
    """The config's hyper-reduced plant (said on stderr once per command)."""
    from softrom.runtime.hrom import HROMPlant, load_hrom
    from softrom.runtime.loader import LoadError

    stage = _plant_stage(ctx)
    key = ctx["keys"][stage].key
    try:
        model, meta = load_hrom(ctx["store"], {stage: key}, stage=stage)
    except LoadError as exc:
        raise _Fail(str(exc), EXIT_FAILURE) from None
    if not ctx.get("plant_said"):
        click.echo(f"plant: the hyper-reduced model {stage}/{key[:12]} ({model.n_modes} modes, "
                   f"{model.n_elements} of {meta['n_elements']} elements), not the FEM: the "
                   f"results measure the controllers on that model", err=True)
        ctx["plant_said"] = True
    return HROMPlant(model, meta["rest_state"], settings.noise_std, settings.seed,
                     robot_digest=meta["robot_digest"])


def _stored_run(ctx: dict[str, Any], kind: str, settings: Any, key: Any) -> Any:
    """The stored run of ``kind`` under ``key`` (digests checked) as a :class:`Run`, or None.

    Its trajectory, calls and summary are the stored ones (its plans stay in the store);
    ``info`` holds ``stored_key`` and ``summary``.
    """
    import h5py
    from softrom.runtime.closed_loop import Run, load_run
    from softrom.runtime.controller import CallRecord

    store = ctx["store"]
    with store.reading():
        if not store.exists("control", key.key) or store.check("control", key.key):
            return None
        path = store.open("control", key.key).path / "data.h5"
        data = load_run(path)
        with h5py.File(path, "r") as f:
            wall = float(f.attrs.get("wall_seconds", 0.0))
    if store.writable():
        store.write_ref(_run_ref(ctx, kind), {"control": key.key},
                        config=str(ctx["config"].path))
    columns = data["calls"]
    n = len(columns["t"]) if "t" in columns else 0
    calls = [CallRecord(**{name: columns[name][i].item()
                           for name in CallRecord.__dataclass_fields__}) for i in range(n)]
    run = Run(kind, data["t"], data["z"], data["z_hat"], data["u"], data["target"], calls, [],
              wall, settings, {"model": _model_keys(ctx, kind), "run_key": key.key,
                               "stored_key": key.key, "summary": data["summary"],
                               "stored_path": path})
    run.stage_key = key
    return run


def _store_run(ctx: dict[str, Any], run: Any, out_dir: Path | None) -> Path:
    """Publish the run as artifact ``control/<key>`` (or, read-only, write it to ``out_dir``).

    Returns the path of the run's ``data.h5``.
    """
    from softrom.pipeline.graph import manifest_fields
    from softrom.runtime.closed_loop import save_run, summarize

    store, key = ctx["store"], run.stage_key
    attrs = {"task": ctx["task"], "config": str(ctx["config"].path)}
    if not store.writable():
        path = Path(out_dir) / f"run-{run.controller}.h5"
        if "stored_path" in run.info:
            import shutil

            shutil.copyfile(run.info["stored_path"], path)
            return path
        return save_run(run, path, attrs=attrs)
    ref = _run_ref(ctx, run.controller)
    if store.exists("control", key.key) and not store.check("control", key.key):
        # Same model, settings, task and seed: the stored run has the same trajectory (the
        # loop is deterministic); only its timings differ, so it is kept.
        store.write_ref(ref, {"control": key.key}, config=str(ctx["config"].path))
        return store.artifact_dir("control", key.key) / "data.h5"
    with store.key_lock("control", key.key):
        if store.exists("control", key.key):
            store.quarantine("control", key.key)
        writer = store.begin("control", key.key)
        try:
            save_run(run, writer.dir / "data.h5", attrs=attrs)
            art = writer.publish(manifest_fields(key, run.wall_seconds, ctx["config"],
                                                 summarize(run)))
        except BaseException:
            writer.abort()
            raise
    store.write_ref(ref, {"control": key.key}, config=str(ctx["config"].path))
    return art.path / "data.h5"


def _describe(ctx: dict[str, Any]) -> dict[str, Any]:
    """What every result says about where it comes from."""
    from softrom.pipeline import __version__

    cfg = ctx["config"]
    plant = {"plant": "rom"} if ctx.get("plant") == "rom" else {}
    return {"config": str(cfg.path), "config_digest": cfg.digest, "task": ctx["task"],
            "track": list(ctx["settings"].track), "seed": ctx["settings"].seed,
            "package_version": __version__, **plant}


def _fmt_summary(name: str, out: dict[str, Any]) -> str:
    return (f"{name:8s} MSE {out['mse_mm2']:.4f} mm²  max violation "
            f"{out['max_violation_mm']:.2f} mm ({100 * out['violation_fraction']:.1f} % of "
            f"the time)  QP {out['qp_ms']['mean']:.2f} / {out['qp_ms']['min']:.2f} / "
            f"{out['qp_ms']['max']:.2f} ms  controller {out['controller_ms']['mean']:.2f} ms "
            f"(max {out['controller_ms']['max']:.2f})  calls {out['calls']}  SCP it. "
            f"{out['scp_iterations_mean']:.2f}  fallbacks {out['fallbacks']}  real time × "
            f"{out['realtime_factor']:.2f}")


def _guard(func):  # noqa: ANN001, ANN202 - a click callback wrapper
    from softrom.pipeline.options import handle_errors

    @handle_errors
    def inner(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except _Fail as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.code)
    inner.__name__ = func.__name__
    inner.__doc__ = func.__doc__
    return inner


_task_opt = click.option("--task", default=None,
                         help="figure8, circle, setpoint or csv:PATH (columns t and each "
                              "tracked coordinate of control.track, e.g. x, y); default: "
                              "task.name of the config.")
_duration_opt = click.option("--duration", type=click.FloatRange(min=0, min_open=True),
                             default=None, help="Run length in s (default control.duration).")
_seed_opt = click.option("--seed", type=int, default=None,
                         help="Measurement-noise seed (default control.seed).")
_noise_opt = click.option("--noise-std", "noise_std", type=click.FloatRange(min=0), default=None,
                          help="Measurement-noise standard deviation (default "
                               "control.noise_std = sqrt(0.1), the paper's).")
_plant_opt = click.option("--plant", type=click.Choice(PLANTS), default="fem", show_default=True,
                          help="What the controllers act on: the FEM, or the hyper-reduced "
                               "model of the ecsw stage (POD-Galerkin + ECSW, faster).")
_build_opt = click.option("--build", is_flag=True,
                          help="Build (or repair) the model's stages first if they are "
                               "missing, stale or damaged.")


def _out_dir(ctx: dict[str, Any], out: Path | None) -> Path:
    plant = "-rom-plant" if ctx.get("plant") == "rom" else ""
    return out or Path("reports") / _ref_name(f"{ctx['config'].ref_name}-{ctx['task']}{plant}")


def _plant_stage(ctx: dict[str, Any]) -> str:
    """The stage of the hyper-reduced plant: ``plant`` when the config has a ``[plant]``
    table (a more faithful model than the ``hrom`` controller's), else ``ecsw``."""
    return "plant" if "plant" in ctx["graph"] else "ecsw"


def _set_plant(ctx: dict[str, Any], plant: str) -> None:
    """Record ``--plant``; the hyper-reduced plant needs a robot (the ecsw stage)."""
    if plant == "rom" and "ecsw" not in ctx["graph"]:
        raise _Fail(f"--plant rom: config {ctx['config'].path.name} builds no hyper-reduced "
                    f"model (the ecsw stage needs a [robot])", EXIT_USAGE)
    ctx["plant"] = plant


def _check_outputs(ctx: dict[str, Any], out_dir: Path, needed: bool) -> None:
    """Before any loop runs: every place results go must be writable."""
    if (needed or not ctx["store"].writable()) and not _writable_dir(out_dir):
        raise _Fail(f"cannot write to {out_dir}: give a writable folder with --out", EXIT_USAGE)


@click.command("control")
@common_options
@_task_opt
@click.option("--controller", "kind", type=_ControllerChoice(), default="tpwl",
              show_default=True, help="Which controller to run.")
@_duration_opt
@_seed_opt
@_noise_opt
@_plant_opt
@_build_opt
@click.option("--plot", "plot_dir", type=click.Path(path_type=Path), default=None,
              help="Write PNGs (path and time course of the tracked coordinates, tensions, "
                   "controller time) here.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Folder for the run when the store is read-only (default: "
                   "reports/<model>-<task>).")
@_guard
def control_cmd(opts: Options, task: str | None, kind: str, duration: float | None,
                seed: int | None, noise_std: float | None, plant: str, build: bool,
                plot_dir: Path | None, out_dir: Path | None) -> None:
    """Run a controller in closed loop on the config's FEM robot (or its hyper-reduced model)
    and store the run."""
    from softrom.runtime.closed_loop import summarize

    ctx = _setup(opts, task, duration, seed, noise_std)
    _set_plant(ctx, plant)
    out_dir = _out_dir(ctx, out_dir)
    _check_outputs(ctx, out_dir, needed=False)
    if plot_dir is not None and not _writable_dir(plot_dir):
        raise _Fail(f"cannot write to {plot_dir} (--plot)", EXIT_USAGE)
    require_model(opts, ctx, (kind,), build)
    run = _run_one(opts, ctx, kind, reuse=True)
    stored = run.info.get("stored_key")
    out = run.info["summary"] if stored else summarize(run)
    path = _store_run(ctx, run, out_dir)
    if plot_dir is not None:
        from softrom.runtime.plots import plot_run

        plot_run(run, plot_dir)
    if opts.json:
        click.echo(json.dumps({**_describe(ctx), "controller": kind, "model": run.info["model"],
                               "run_key": run.info["run_key"], "run": str(path),
                               "stored": bool(stored), **out}, indent=2))
    else:
        click.echo(_fmt_summary(kind, out))
        if stored:
            click.echo(f"stored run control/{stored[:12]} (the same controller, model, "
                       f"settings, task and seed: not run again; its timings are from its run)")
        where = ("in" if stored else "stored in") if ctx["store"].writable() else \
            f"written to (the store {ctx['store'].root} is read-only)"
        click.echo(f"run {where} {path}" + (f"; pictures in {plot_dir}" if plot_dir else ""))


def comparison_markdown(results: dict[str, dict[str, Any]], config: str, task: str,
                        paper: bool = False, track: tuple[str, ...] = ("x", "y")) -> str:
    """The comparison table; with ``paper``, the paper's Table I beside it.

    ``track`` names the tracked coordinates the MSE and violations are over. The rows are
    the registered controllers', in the registry's order, named by their labels.
    """
    registry = _registry()
    lines = [f"# Controller comparison: config `{config}`, task `{task}`, tracking "
             f"{', '.join(track)}", "",
             "| method | MSE (mm²) | QP time mean / min / max (ms) | max violation (mm) "
             "| time outside (%) | controller mean (ms) | calls | fallbacks |",
             "|---|---|---|---|---|---|---|---|"]
    for kind, spec in registry.items():
        if kind not in results:
            continue
        r = results[kind]
        q = r["qp_ms"]
        lines.append(f"| {spec.label} | {r['mse_mm2']:.3f} | {q['mean']:.2f} / {q['min']:.2f}"
                     f" / {q['max']:.2f} | {r['max_violation_mm']:.2f} | "
                     f"{100 * r['violation_fraction']:.1f} | {r['controller_ms']['mean']:.2f} | "
                     f"{r['calls']} | {r['fallbacks']} |")
    ran = [k for k in registry if k in results]
    if len(ran) > 1:
        order = sorted(ran, key=lambda k: results[k]["mse_mm2"])
        lines += ["", "Ordering by MSE (best first): "
                  f"{', '.join(registry[k].label for k in order)}."]
    if paper:
        from softrom.bench.control import paper_table1

        table = paper_table1()
        lines += ["", f"The paper's Table I ({table['description']}), same robot and task:",
                  "", "| method | MSE (mm²) | QP time mean / min / max (ms) | max violation (mm) "
                  "| time outside (%) |", "|---|---|---|---|---|"]
        for kind, p in table["methods"].items():
            lines.append(f"| {registry[kind].label} | {p['mse']:.2f} | {p['qp_mean']} / "
                         f"{p['qp_min']} / {p['qp_max']} | {p['max_violation']:.2f} | "
                         f"{100 * p['time_outside']:.1f} |")
        lines += ["", "The paper's ordering by MSE: "
                  f"{', '.join(registry[k].label for k in table['ordering_by_mse'])}."]
    return "\n".join(lines) + "\n"


def _is_paper_setup(ctx: dict[str, Any]) -> bool:
    """The paper's robot and task: the built-in ``diamond-paper`` config on the figure-8."""
    from softrom.pipeline.config import _locate

    return (ctx["task"] == "figure8" and tuple(ctx["settings"].track) == ("x", "y")
            and ctx["config"].path == _locate("diamond-paper"))


@click.command("compare")
@common_options
@_task_opt
@_duration_opt
@_seed_opt
@_noise_opt
@_plant_opt
@_build_opt
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Folder for comparison.md/.json/.png (default: reports/<model>-<task>).")
@_guard
def compare_cmd(opts: Options, task: str | None, duration: float | None, seed: int | None,
                noise_std: float | None, plant: str, build: bool, out_dir: Path | None) -> None:
    """Run every controller (ROMPC, Koopman, TPWL + SCP, SSMR) on the same plant, noise and
    task."""
    from softrom.runtime.closed_loop import summarize
    from softrom.runtime.plots import plot_comparison

    ctx = _setup(opts, task, duration, seed, noise_std)
    _set_plant(ctx, plant)
    out_dir = _out_dir(ctx, out_dir)
    _check_outputs(ctx, out_dir, needed=True)
    kinds = _kinds(ctx, tuple(_registry()))
    require_model(opts, ctx, kinds, build)
    runs, results = {}, {}
    for kind in kinds:
        run = _run_one(opts, ctx, kind, reuse=True)
        runs[kind] = run
        stored = run.info.get("stored_key")
        if stored is None:
            results[kind] = summarize(run)
            _store_run(ctx, run, out_dir)
        else:
            results[kind] = run.info["summary"]
        results[kind] = {**results[kind], "model": run.info["model"],
                         "run_key": run.info["run_key"]}
        if not opts.json and not opts.quiet:
            note = f"  (stored run control/{stored[:12]})" if stored else ""
            click.echo(_fmt_summary(kind, results[kind]) + note, err=True)
    report = {**_describe(ctx), **{k: results[k] for k in kinds}}
    (out_dir / "comparison.json").write_text(json.dumps(report, indent=2) + "\n")
    md = comparison_markdown(results, ctx["config"].ref_name, ctx["task"],
                             paper=_is_paper_setup(ctx), track=tuple(ctx["settings"].track))
    (out_dir / "comparison.md").write_text(md)
    plot_comparison(runs, out_dir / "comparison.png", task=ctx["task"])
    if opts.json:
        click.echo(json.dumps(report, indent=2))
    else:
        click.echo(md)
        click.echo(f"report: {out_dir / 'comparison.md'}, {out_dir / 'comparison.json'}; "
                   f"picture: {out_dir / 'comparison.png'}")


@click.command("control")
@common_options
@click.option("--configs", default=None,
              help="Comma-separated configs to measure (default: diamond-paper,diamond).")
@click.option("--qp", "qp_solver", type=_QPChoice(), default=None,
              help="QP solver of the runs (control.qp_solver); default: each of them, side "
                   "by side in one run, with their MSE difference and time ratios.")
@_task_opt
@_duration_opt
@_noise_opt
@_guard
def bench_control_cmd(opts: Options, configs: str | None, qp_solver: str | None,
                      task: str | None, duration: float | None, noise_std: float | None
                      ) -> None:
    """Measure the TPWL + SCP closed loop against its targets on each config."""
    from softrom.bench.control import (
        baseline_qp_ms,
        control_report,
        solver_comparison,
        solver_table,
    )
    from softrom.fem._blas import single_threaded
    from softrom.runtime.closed_loop import summarize
    from softrom.runtime.settings import QP_SOLVERS

    solvers = (qp_solver,) if qp_solver else QP_SOLVERS
    names = (configs.split(",") if configs else ["diamond-paper", "diamond"])
    report: dict[str, Any] = {}
    with single_threaded():
        baseline = baseline_qp_ms()
    report["baseline_qp_ms"] = baseline
    failed = False
    for name in names:
        o = dataclasses.replace(opts, config=name)
        try:
            ctx = _setup(o, task, duration, None, noise_std)
            require_model(o, ctx, ("tpwl",), build=False)
            runs = {solver: _run_one(o, {**ctx, "settings": dataclasses.replace(
                ctx["settings"], qp_solver=solver)}, "tpwl") for solver in solvers}
        except _Fail as exc:
            report[name] = {"error": str(exc)}
            failed = True
            continue
        entry: dict[str, Any] = {}
        for solver, run in runs.items():
            out = summarize(run)
            entry[solver] = control_report(run, out, baseline)
            if not opts.json:
                click.echo(_fmt_summary(f"{name} ({solver})", out))
                click.echo("  targets: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}"
                                                     for k, v in entry[solver]["meets"].items()))
        if len(runs) > 1:
            entry.update(solver_comparison(entry))
            if not opts.json:
                click.echo(solver_table(entry))
                if not entry["same_mse"]:
                    click.echo("  (OSQP stops within control.qp_eps of the QP's solution, "
                               "DAQP ends on it: a config with qp_eps = 1e-9 compares "
                               "them on the converged QP)")
        report[name] = entry
    if opts.json:
        click.echo(json.dumps({**bench_provenance(), **report}, indent=2))
    else:
        click.echo(f"baseline: one fixed 30-variable OSQP solve takes {baseline:.3f} ms here")
    if failed:
        sys.exit(EXIT_FAILURE)


@click.command("ssmr")
@common_options
@_task_opt
@_duration_opt
@_guard
def bench_ssmr_cmd(opts: Options, task: str | None, duration: float | None) -> None:
    """SSMR against TPWL + SCP on one plant: open- and closed-loop tip errors and times.

    The TPWL + SCP closed loop on the FEM gives the inputs of the open-loop test: both
    models, started at the equilibrium, are driven by them and their tips compared with the
    FEM's over the tracking window. Then the SSMR closed loop on the same plant, noise and
    task. The model must be built (``softrom run``).
    """
    from softrom.bench.control import ssmr_markdown, ssmr_report
    from softrom.runtime.closed_loop import summarize
    from softrom.runtime.loader import load, load_ssm

    ctx = _setup(opts, task, duration, None)
    require_model(opts, ctx, ("tpwl", "ssmr"), build=False)
    started = time.perf_counter()
    runs = {kind: _run_one(opts, ctx, kind) for kind in ("tpwl", "ssmr")}
    loops_s = time.perf_counter() - started
    pwa = load(ctx["store"], _model_keys(ctx, "tpwl"))
    ssm, meta = load_ssm(ctx["store"], _model_keys(ctx, "ssmr"))
    with ctx["store"].reading():
        ssm_info = ctx["store"].manifest("ssm", ctx["keys"]["ssm"].key).get("info", {})
        tpwl_info = ctx["store"].manifest("tpwl", ctx["keys"]["tpwl"].key).get("info", {})
    measured = ssmr_report(ctx["settings"], runs["tpwl"],
                           {kind: summarize(run) for kind, run in runs.items()}, pwa, ssm,
                           meta["ee_equilibrium"])
    report = {
        **bench_provenance(), **_describe(ctx), **measured,
        "identification_s": {"ssm_fit": ssm_info.get("fit_s"),
                             "tpwl_select": tpwl_info.get("select_s"),
                             "tpwl_linearize": tpwl_info.get("linearize_s")},
        "loops_s": loops_s,
    }
    if opts.json:
        click.echo(json.dumps(report, indent=2))
        return
    labels = {kind: spec.label for kind, spec in _registry().items()}
    click.echo(ssmr_markdown(report, ctx["config"].ref_name, ctx["task"], labels))


def register(main: click.Group) -> None:
    """Add ``control``, ``compare``, ``bench control`` and ``bench ssmr`` to the softrom
    group."""
    main.add_command(control_cmd, "control")
    main.add_command(compare_cmd, "compare")
    main.commands["bench"].add_command(bench_ssmr_cmd, "ssmr")
    main.commands["bench"].add_command(bench_control_cmd, "control")
