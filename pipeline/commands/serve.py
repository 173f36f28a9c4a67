"""CLI: ``softrom serve`` (a controller as a process at the robot's rate) and ``softrom hil``
(that process against a simulated robot in another process, measured).

``serve`` builds the controller of the config's current model (as ``softrom control`` finds
it: a missing or stale stage stops the command unless ``--build``) in real-time mode and
answers the robot over ZeroMQ (``--zmq``) or a serial port (``--serial``), the protocols of
docs/serve.md. Every run is recorded as ``[log]`` episodes (:mod:`softrom.runtime.recording`)
in ``<store>/recordings/<model>-<controller>-<UTC time>/`` or ``--record DIR``. Exit 0 after
a ``stop`` request, 130 after SIGINT / SIGTERM (the robot was sent the safe inputs), 2 when
the config, the model or the endpoint cannot be used, 1 when the port fails while serving.

``hil`` starts ``softrom serve`` on a free local port and drives it with the plant
``control`` would use (the FEM, or the SSM of a robot known from its log), paced by the wall
clock at the feedback rate, then reports the tracking MSE, the feedback latency (request to
reply), deadline misses (replies later than a feedback period), replans per second and plan
age.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import click
from softrom.pipeline.commands.control import (
    _build_opt,
    _ControllerChoice,
    _Fail,
    _guard,
    _LoggedRobot,
    _model_keys,
    _ref_name,
    _setup,
    _ssm_plant,
    _task_opt,
    _writable_dir,
    require_model,
)
from softrom.pipeline.options import (
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    Options,
    common_options,
)

#: Where ``serve`` binds without ``--zmq`` or ``--serial``.
DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"

#: How long ``hil`` waits for ``serve`` to load its model and bind (s).
SERVE_START_S = 600.0

#: The keys of ``hil --json``, in order.
HIL_KEYS = ("mse_mm2", "deadline_misses", "steps", "latency_ms", "replans_per_s",
            "plan_age_ms", "rate_hz")


def _tip_point(ctx: dict[str, Any], n_measured: int) -> int:
    """Which measured point is the tip: the end effector among the robot's measured nodes,
    or a log's tip columns among its observed ones (the SSM of a log measures the tip
    alone)."""
    robot = ctx["robot"]
    if isinstance(robot, _LoggedRobot):
        table = ctx["config"].tables["log"]
        observed = list(table["observed"] or table["tip"])
        triples = [observed[i:i + 3] for i in range(0, len(observed), 3)]
        tip = list(table["tip"])
        return triples.index(tip) if n_measured == len(triples) and tip in triples else 0
    nodes = [int(n) for n in robot.measured_nodes]
    return nodes.index(int(robot.end_effector)) if int(robot.end_effector) in nodes else 0


def _record_dir(ctx: dict[str, Any], kind: str, record: Path | None) -> Path:
    """The run's recording folder; a read-only store needs ``--record``."""
    store = ctx["store"]
    if record is None:
        if not store.writable():
            raise _Fail(f"the store {store.root} is read-only: give the recording a folder "
                        f"with --record DIR", EXIT_USAGE)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        record = store.root / "recordings" / _ref_name(
            f"{ctx['config'].ref_name}-{kind}-{stamp}")
    record = Path(record)
    if (record / "softrom.toml").exists():
        raise _Fail(f"--record {record}: holds a recording already", EXIT_USAGE)
    if not _writable_dir(record):
        raise _Fail(f"--record {record}: cannot write there", EXIT_USAGE)
    return record


def _served_task(ctx: dict[str, Any]) -> Any:
    """The task the served controller follows from its own ``t = 0``: the config's
    ``[task]`` shape (a model's keys name no config to take it from)."""
    from softrom.runtime.tasks import make_task

    s = ctx["settings"]
    return make_task(ctx["task"], ctx["config"]["task"], start=0.0, sample_dt=s.feedback_dt,
                     track=s.track)


def _controller(opts: Options, ctx: dict[str, Any], kind: str) -> Any:
    """The real-time controller of ``kind`` on the config's current model."""
    from softrom.pipeline.options import print_warning
    from softrom.runtime import controller_for
    from softrom.runtime.loader import LoadError
    from softrom.runtime.planner import PlannerError

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            controller = controller_for(ctx["store"], _model_keys(ctx, kind), kind,
                                        ctx["settings"], _served_task(ctx), realtime=True)
        for w in caught:
            print_warning(str(w.message))
    except LoadError as exc:
        raise _Fail(f"{exc}\nrepair it: softrom run --config {opts.config} "
                    f"--store {opts.store}", EXIT_FAILURE) from None
    except ValueError as exc:      # a model of another robot, a task it cannot follow
        raise _Fail(str(exc), EXIT_USAGE) from None
    except PlannerError as exc:
        raise _Fail(str(exc), EXIT_FAILURE) from None
    return controller


@click.command("serve")
@common_options
@_task_opt
@click.option("--controller", "kind", type=_ControllerChoice(), default="tpwl",
              show_default=True, help="Which controller to serve.")
@click.option("--zmq", "endpoint", default=None,
              help=f"ZeroMQ endpoint to bind a REP socket on (default {DEFAULT_ENDPOINT}; "
                   f"tcp://127.0.0.1:* picks a free port).")
@click.option("--serial", "serial_port", default=None,
              help="Serial port of the robot (e.g. /dev/ttyACM0), SoftRobots' framing.")
@click.option("--baud", type=click.IntRange(min=1), default=115200, show_default=True,
              help="Serial baud rate.")
@click.option("--record", "record", type=click.Path(path_type=Path), default=None,
              help="Folder for the run's recording (default: <store>/recordings/...).")
@_build_opt
@_guard
def serve_cmd(opts: Options, task: str | None, kind: str, endpoint: str | None,
              serial_port: str | None, baud: int, record: Path | None, build: bool) -> None:
    """Serve a controller to a robot: measurements in, inputs out, every run recorded."""
    from softrom.runtime.recording import Recorder
    from softrom.runtime.serve import ServeError, Server, on_signals, serve_serial, serve_zmq

    if endpoint is not None and serial_port is not None:
        raise _Fail("give --zmq or --serial, not both", EXIT_USAGE)
    ctx = _setup(opts, task, None, None)
    require_model(opts, ctx, (kind,), build)
    folder = _record_dir(ctx, kind, record)
    controller = _controller(opts, ctx, kind)
    where = f"serial {serial_port} at {baud} Bd" if serial_port else (endpoint or
                                                                        DEFAULT_ENDPOINT)
    info = {"controller": kind, "config": str(ctx["config"].path),
            "config_digest": ctx["config"].digest, "task": ctx["task"],
            "model": _model_keys(ctx, kind), "transport": where,
            "inputs": list(controller.inputs), "u_min": list(map(float, controller.u_min)),
            "u_max": list(map(float, controller.u_max))}
    started = threading.Event()

    def ready(name: str) -> None:
        started.set()
        if opts.json:
            click.echo(json.dumps({"ready": name, "recording": str(folder)}))
        else:
            click.echo(f"serving {kind} on {name}; recording to {folder}")
        sys.stdout.flush()

    try:
        with Recorder(folder, controller.inputs, controller.n_measured,
                      _tip_point(ctx, controller.n_measured), 1.0 / controller.dt,
                      info) as recorder:
            server = Server(controller, recorder)
            try:
                with on_signals(server):
                    if serial_port is not None:
                        why = serve_serial(server, serial_port, baud, ready=ready)
                    else:
                        why = serve_zmq(server, endpoint or DEFAULT_ENDPOINT, ready=ready)
            finally:
                stats = server.statistics()
                recorder.close({"ended": "stop" if server.stopped and server.interrupted is
                                None else "interrupt", "stats": stats})
    except ServeError as exc:
        raise _Fail(str(exc), EXIT_FAILURE if started.is_set() else EXIT_USAGE) from None
    finally:
        controller.close()
    if opts.json:
        click.echo(json.dumps({"ended": why, "recording": str(folder), "stats": stats}))
    elif not opts.quiet:
        click.echo(f"{why}: {stats['requests']} requests ({stats['errors']} malformed, "
                   f"{stats['exceptions']} failed in the controller); the robot was sent the "
                   f"safe inputs last; recording in {folder}")
    if why == "interrupt":
        sys.exit(EXIT_INTERRUPTED)


def _plant(ctx: dict[str, Any]) -> Any:
    """The plant ``control`` runs: the FEM of the config's robot, or the SSM of its log."""
    settings = ctx["settings"]
    robot = ctx["robot"]
    if isinstance(robot, _LoggedRobot):
        return _ssm_plant(ctx, settings)
    from softrom.fem import FEM
    from softrom.runtime.plant import FEMPlant

    return FEMPlant(FEM(robot), robot.measured_nodes, robot.end_effector, settings.noise_std,
                    settings.seed, robot_digest=robot.digest)


def _start_serve(opts: Options, ctx: dict[str, Any], kind: str, record: Path | None
                 ) -> tuple[subprocess.Popen, str, str]:
    """``softrom serve`` on a free local port; returns the process, its endpoint and its
    recording folder once it answers."""
    words = [sys.executable, "-m", "softrom.pipeline.cli", "serve", "--config", opts.config,
             "--store", str(opts.store), "--controller", kind, "--task", ctx["task"],
             "--zmq", "tcp://127.0.0.1:*", "--json", "--quiet"]
    if opts.mesh is not None:
        words += ["--mesh", str(opts.mesh)]
    if record is not None:
        words += ["--record", str(record)]
    proc = subprocess.Popen(words, stdout=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()),
                              daemon=True)
    reader.start()
    reader.join(SERVE_START_S)
    first = lines[0] if lines else ""
    try:
        ready = json.loads(first)["ready"]
        return proc, ready, json.loads(first)["recording"]
    except (ValueError, KeyError, TypeError):
        _stop(proc)
        code = proc.returncode
        raise _Fail(f"softrom serve did not start (exit {code}; its error is above)"
                    if code else f"softrom serve did not answer within {SERVE_START_S:g} s",
                    EXIT_FAILURE) from None


def _stop(proc: subprocess.Popen, wait_s: float = 10.0) -> int:
    """Wait for ``proc`` to end (it was sent stop); terminate it if it does not."""
    try:
        return proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            return proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()
    finally:
        if proc.stdout is not None:
            proc.stdout.close()


def hil_report(run: Any, settings: Any, reference: Any) -> dict[str, Any]:
    """The ``hil --json`` figures of a :class:`~softrom.runtime.serve.HILRun`.

    MSE as ``control`` computes it (the tracked coordinates over ``settings``' window
    ``[settle_time + startup_time, duration)`` against ``reference``, target clipped to the
    constraint box); latency request to reply; a deadline miss is a reply later than
    ``feedback_dt`` after its request; replans per second of wall time; rate over the
    requests' send times.
    """
    import numpy as np
    from softrom.runtime.closed_loop import Run, tracking_error

    mse = tracking_error(Run("hil", run.t, run.z, np.zeros((run.t.size, 6)), run.u,
                             reference(run.t), [], [], run.wall_s, settings))["mse_mm2"]
    ms = run.latency_s * 1e3
    ages = run.plan_age_s[np.isfinite(run.plan_age_s)] * 1e3
    span = run.sent_s[-1] - run.sent_s[0] if run.t.size > 1 else 0.0
    out = {"mse_mm2": float(mse),
           "deadline_misses": int(np.sum(run.latency_s > settings.feedback_dt)),
           "steps": int(run.t.size),
           "latency_ms": {"p50": float(np.percentile(ms, 50)),
                          "p99": float(np.percentile(ms, 99)), "max": float(ms.max())},
           "replans_per_s": float(run.stats.get("replans", 0) / run.wall_s)
           if run.wall_s > 0 else 0.0,
           "plan_age_ms": {"mean": float(ages.mean()) if ages.size else None,
                           "max": float(ages.max()) if ages.size else None},
           "rate_hz": float((run.t.size - 1) / span) if span > 0 else 0.0}
    assert tuple(out) == HIL_KEYS
    return out


@click.command("hil")
@common_options
@_task_opt
@click.option("--controller", "kind", type=_ControllerChoice(), default="tpwl",
              show_default=True, help="Which controller to serve.")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=60.0,
              show_default=True, help="Run length in s (wall clock).")
@click.option("--record", "record", type=click.Path(path_type=Path), default=None,
              help="Folder for the run's recording (default: <store>/recordings/...).")
@_build_opt
@_guard
def hil_cmd(opts: Options, task: str | None, kind: str, duration: float,
            record: Path | None, build: bool) -> None:
    """Rehearse the robot: serve the controller in one process, drive it from a simulated
    robot in another, paced by the wall clock, and measure."""
    import numpy as np
    from softrom.runtime.planner import core_split, on_cores, single_core
    from softrom.runtime.serve import ServeError, drive_plant

    ctx = _setup(opts, task, duration, None)
    require_model(opts, ctx, (kind,), build)
    settings = ctx["settings"]
    plant = _plant(ctx)
    steps = int(round(duration / settings.feedback_dt)) + 1
    proc, endpoint, folder = _start_serve(opts, ctx, kind, record)
    try:
        if not opts.json and not opts.quiet:
            click.echo(f"serve {kind} on {endpoint}; the plant runs {duration:g} s at "
                       f"{1 / settings.feedback_dt:g} Hz", err=True)
        # The plant is the robot: one thread, off the core the server keeps to itself
        # (serve, started from this process, splits the same cores the same way).
        with single_core(), on_cores(core_split()[1]):
            run = drive_plant(plant, endpoint, steps)
    except ServeError as exc:
        ended = proc.poll()
        raise _Fail(str(exc) + (f" (softrom serve ended with exit code {ended})"
                                if ended is not None else ""), EXIT_FAILURE) from None
    except KeyboardInterrupt:
        # Ctrl-C reached serve too (one process group): it ends on its own, recording kept.
        raise _Fail(f"interrupted; the recording so far is in {folder}",
                    EXIT_INTERRUPTED) from None
    finally:
        code = _stop(proc)
    if code != 0:
        raise _Fail(f"softrom serve ended with exit code {code}", EXIT_FAILURE)
    # The controller follows the task from t = 0 on its own clock; the window leaves out the
    # plant's first settle_time + startup_time seconds, as control's.
    out = hil_report(run, settings, _served_task(ctx))
    lo = np.broadcast_to(np.asarray(settings.u_min, dtype=float), run.u.shape[1:])
    hi = np.broadcast_to(np.asarray(settings.u_max, dtype=float), run.u.shape[1:])
    outside = np.flatnonzero(np.any((run.u < lo - 1e-9) | (run.u > hi + 1e-9), axis=1))
    if outside.size:
        k = int(outside[0])
        raise _Fail(f"the server sent inputs outside their limits [{lo.tolist()}, "
                    f"{hi.tolist()}] at {outside.size} steps, first t = {run.t[k]:g} s: "
                    f"{run.u[k].tolist()}", EXIT_FAILURE)
    if opts.json:
        click.echo(json.dumps(out, indent=2))
        return
    lat, age = out["latency_ms"], out["plan_age_ms"]
    click.echo(f"{kind} served, {out['steps']} steps at {out['rate_hz']:.1f} Hz: MSE "
               f"{out['mse_mm2']:.4f} mm²  latency p50 / p99 / max {lat['p50']:.3f} / "
               f"{lat['p99']:.3f} / {lat['max']:.3f} ms  deadline misses "
               f"{out['deadline_misses']}  replans {out['replans_per_s']:.1f}/s  plan age "
               f"mean / max {age['mean'] or 0:.1f} / {age['max'] or 0:.1f} ms")
    stats = run.stats
    solve = stats.get("solve_s") if isinstance(stats.get("solve_s"), dict) else {}
    if solve.get("n"):
        click.echo(f"plans: {solve['n']}, solved in {1e3 * solve['mean']:.2f} ms mean, "
                   f"{1e3 * solve['max']:.2f} ms max (beside the feedback)")
    click.echo(f"controller: {stats.get('calls', 0)} calls, {stats.get('fallbacks', 0)} "
               f"fallbacks, {stats.get('deadline_misses', 0)} deadline misses of its own, "
               f"{stats.get('rejected', 0)} rejected measurements; plant behind the wall "
               f"clock at {run.behind} steps")
    click.echo(f"recording in {folder}")


def register(main: click.Group) -> None:
    """Add ``serve`` and ``hil`` to the softrom group."""
    main.add_command(serve_cmd, "serve")
    main.add_command(hil_cmd, "hil")
