"""CLI: ``softrom replay`` (open-loop simulation of recorded tensions), ``softrom bench fem``
and ``softrom bench scale``.

``softrom replay --config C --inputs U.npz --out OUT.npz [--vtu-every n --vtu-dir DIR]``
    Simulates the robot of config C from its undeformed mesh at rest with the per-step
    tensions ``U.npz["u"]`` (shape (T, m), mN) and writes OUT.npz with ``t`` (T+1,) s,
    ``ee_q``, ``ee_v`` (T+1, 3) mm, mm/s, ``measured_q``, ``measured_v`` (T+1, k, 3),
    ``measured_nodes`` (k,) and ``u``, the inputs applied. The columns of u are the robot's
    inputs, its cables (tension, mN) then its cavities (pressure, kPa); every value is
    clipped to its input's [0, max_tension] or [0, max_pressure] (a cable cannot push, an
    actuator gives no more than its bound); each clipped input gets a warning on stderr with
    the count and the worst value, and ``--json`` reports the counts per input under
    ``clipped``. With
    ``--vtu-every n`` every n-th state of the whole mesh, with the cable paths and cavity
    surfaces where the deformed body carries them (``softrom draw``'s layout, cell data
    ``part``), goes to DIR as ``mesh_<step>.vtu`` (point data ``displacement``,
    ``velocity``) plus ``mesh.pvd``, a time series ParaView opens.
``softrom bench fem [--steps N] [--memory-steps N]``
    One step of the FEM against one ``scipy.sparse.linalg.splu`` factorisation of the same
    step matrix, measured in the same run. Without an explicit ``--config`` it benchmarks
    ``diamond-paper`` when its mesh is found (the paper's 1628-node Diamond), else the
    built-in ``diamond``.
``softrom bench scale [--resolutions 9.1,4.45,3.45,2.8] [--steps N]``
    The FEM at several sizes of a generated robot (default the built-in ``diamond``: about
    1.6k, 7k, 12k and 21k nodes), each in a fresh process: analysis, factorisation, median
    step and peak memory, every time next to one ``splu`` of the same step matrix, and the
    growth exponents of the times with the node count.

Exit codes: 0 ok, 1 the simulation diverged or a file cannot be written, 2 bad config or
bad inputs (the message names the file, key and index).
"""

from __future__ import annotations

import json
import os
import sys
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


def _fail(message: str, code: int) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(code)


def _robot(opts: Options) -> Any:
    from softrom.pipeline.config import ConfigError, load_config

    try:
        return load_config(opts.config, mesh=opts.mesh).robot
    except ConfigError as exc:
        _fail(str(exc), EXIT_USAGE)


def read_inputs(path: Path, n_inputs: int) -> np.ndarray:
    """Read and check ``u`` (T, m) from an .npz file; ValueError names file and index."""
    name = str(path)
    if not path.is_file():
        raise ValueError(f"{name}: inputs file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            files = list(data.files)
            u = data["u"] if "u" in files else None
    except Exception as exc:  # zip/npy/pickle errors of a damaged or foreign file
        raise ValueError(f"{name}: not a readable .npz file ({exc})") from None
    if u is None:
        raise ValueError(f"{name}: no array 'u' (arrays: {', '.join(files) or 'none'})")
    if u.ndim != 2 or u.shape[1] != n_inputs:
        raise ValueError(f"{name}: u must have shape (T, {n_inputs}) for this robot's "
                         f"{n_inputs} inputs (cables, then cavities), got {u.shape}")
    if len(u) == 0:
        raise ValueError(f"{name}: u has no steps")
    if not np.issubdtype(u.dtype, np.number) or np.iscomplexobj(u):
        raise ValueError(f"{name}: u must be real numbers, got dtype {u.dtype}")
    u = u.astype(np.float64)
    bad = np.argwhere(~np.isfinite(u))
    if bad.size:
        k, c = bad[0]
        raise ValueError(f"{name}: u[{k}, {c}] is {u[k, c]} (step {k}, input {c}); "
                         f"{len(bad)} non-finite entries")
    return u


def clip_inputs(u: np.ndarray, inputs: Any) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Clip every input to its bounds [lower, upper].

    Parameters
    ----------
    u : ndarray, shape (T, m)
        Cable tensions (mN), then cavity pressures (kPa).
    inputs : sequence of Input
        The robot's inputs (:attr:`softrom.fem.Robot.inputs`: ``name``, ``unit``,
        ``lower``, ``upper``, ``kind``), in the order of u's columns.

    Returns
    -------
    u : ndarray, shape (T, m)
        The clipped inputs (a new array).
    clipped : list of dict
        One entry per input: ``index``, ``name``, ``kind``, ``key`` (its config entry, e.g.
        ``robot.cavities[0]``), ``unit``, ``limit`` (its upper bound), ``count`` (clipped
        steps) and, when ``count > 0``, ``worst`` (the value farthest outside its bounds)
        and ``step`` (its index).
    """
    lower = np.array([float(i.lower) for i in inputs])
    limits = np.array([float(i.upper) for i in inputs])
    clipped = np.clip(u, lower, limits)
    report = []
    seen: dict[str, int] = {}
    for i, item in enumerate(inputs):
        j = seen[item.kind] = seen.get(item.kind, -1) + 1
        kind = "cavities" if item.kind == "cavity" else "cables"
        excess = np.abs(u[:, i] - clipped[:, i])
        entry: dict[str, Any] = {"index": i, "name": item.name, "kind": item.kind,
                                 "key": f"robot.{kind}[{j}]",
                                 "unit": item.unit, "limit": float(limits[i]),
                                 "count": int(np.count_nonzero(excess))}
        if entry["count"]:
            k = int(np.argmax(excess))
            entry.update(worst=float(u[k, i]), step=k)
        report.append(entry)
    return clipped, report


def clip_warnings(report: list[dict[str, Any]], steps: int) -> list[str]:
    """One line per clipped input of a :func:`clip_inputs` report."""
    what = {"cable": "tensions of cable", "cavity": "pressures of cavity"}
    return [f"clipped {c['count']} of {steps} {what[c['kind']]} {c['name']!r} "
            f"({c['key']}) to [0, {c['limit']:g}] {c['unit']}; worst {c['worst']:g} "
            f"{c['unit']} at step {c['step']}" for c in report if c["count"]]


def _write_pvd(folder: Path, entries: list[tuple[float, str]]) -> None:
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    lines += [f'    <DataSet timestep="{t:.6g}" group="" part="0" file="{f}"/>'
              for t, f in entries]
    lines += ["  </Collection>", "</VTKFile>", ""]
    (folder / "mesh.pvd").write_text("\n".join(lines), encoding="utf-8")


@click.command("replay")
@common_options
@click.option("--inputs", "inputs", required=True, type=click.Path(path_type=Path),
              help="NPZ file with u (T, m): each input during each step, cable tensions (mN) "
                   "then cavity pressures (kPa); clipped to [0, max] with a warning.")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Output NPZ: t, ee_q, ee_v, measured_q, measured_v, u (as applied).")
@click.option("--vtu-every", type=click.IntRange(min=1), default=None,
              help="Write the deformed mesh every n steps (VTU files + a .pvd series).")
@click.option("--vtu-dir", type=click.Path(path_type=Path), default=None,
              help="Folder of the VTU series (default: OUT without suffix + '_vtu').")
def replay_cmd(opts: Options, inputs: Path, out: Path, vtu_every: int | None,
               vtu_dir: Path | None) -> None:
    """Simulate recorded inputs (cable tensions, cavity pressures) open loop from rest."""
    from softrom.fem import FEM, SimulationDiverged

    robot = _robot(opts)
    try:
        u = read_inputs(inputs, len(robot.inputs))
    except ValueError as exc:
        _fail(str(exc), EXIT_USAGE)
    T = len(u)
    u, clipped = clip_inputs(u, robot.inputs)
    for line in clip_warnings(clipped, T):
        click.echo(f"warning: {line}", err=True)
    model = FEM(robot)
    bar = None
    if not opts.quiet and not opts.json:
        from tqdm import tqdm

        bar = tqdm(total=T, unit="step", desc="replay", file=sys.stderr,
                   disable=not sys.stderr.isatty() and not os.environ.get("SOFTROM_PROGRESS"))
    entries: list[tuple[float, str]] = []
    if vtu_every is not None:
        import meshio

        vtu_dir = vtu_dir or out.with_name(out.stem + "_vtu")
        try:
            vtu_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            _fail(f"{vtu_dir}: cannot create folder ({exc.strerror})", EXIT_FAILURE)
        from softrom.pipeline.commands.draw import robot_vtu

    def callback(k: int, q: np.ndarray, v: np.ndarray) -> None:
        if bar is not None and k:
            bar.update(1)
        if vtu_every is not None and (k % vtu_every == 0 or k == T):
            name = f"mesh_{k:06d}.vtu"
            meshio.write(vtu_dir / name, robot_vtu(robot, q, v))
            entries.append((k * model.dt, name))

    nodes = np.concatenate([[robot.end_effector], robot.measured_nodes]).astype(int)
    try:
        Q, V = model.simulate(u, nodes=nodes, callback=callback)
    except SimulationDiverged as exc:
        _fail(f"{inputs}: {exc}", EXIT_FAILURE)
    finally:
        if bar is not None:
            bar.close()
    if entries:
        _write_pvd(vtu_dir, entries)
    result = {
        "t": np.arange(T + 1) * model.dt, "ee_q": Q[:, 0], "ee_v": V[:, 0],
        "measured_q": Q[:, 1:], "measured_v": V[:, 1:],
        "measured_nodes": np.asarray(robot.measured_nodes), "u": u,
    }
    tmp = out.with_name(out.name + ".tmp.npz")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        np.savez(tmp, **result)
        os.replace(tmp, out)
    except OSError as exc:
        _fail(f"{out}: cannot write ({exc.strerror or exc})", EXIT_FAILURE)
    summary = {"out": str(out), "steps": T, "ee_final": Q[-1, 0].tolist(),
               "vtu_files": len(entries),
               "clipped": {c["name"]: c["count"] for c in clipped}}
    if opts.json:
        click.echo(json.dumps(summary))
    elif not opts.quiet:
        click.echo(f"wrote {out} ({T} steps; end effector at "
                   f"{np.array2string(Q[-1, 0], precision=3)} mm)"
                   + (f"; {len(entries)} VTU files in {vtu_dir}" if entries else ""))


@click.command("fem")
@common_options
@click.option("--steps", type=click.IntRange(min=10), default=1200, show_default=True,
              help="Steps of the timed replay.")
@click.option("--memory-steps", type=click.IntRange(min=0), default=0, show_default=True,
              help="Also run this many steps (e.g. 30000) and report resident memory.")
def bench_fem_cmd(opts: Options, steps: int, memory_steps: int) -> None:
    """Time one FEM step against one splu factorisation of the same step matrix."""
    from softrom.bench.fem import bench_fem, measure_memory, synthetic_inputs

    ctx = click.get_current_context()
    if ctx.get_parameter_source("config") == click.core.ParameterSource.DEFAULT:
        try:
            robot = _quiet_robot("diamond-paper", opts.mesh)
            config = "diamond-paper"
        except Exception:                 # mesh not found: fall back to the built-in robot
            robot, config = _robot(opts), opts.config
    else:
        robot, config = _robot(opts), opts.config
    u = synthetic_inputs(robot, steps)
    report = bench_fem(robot, u)
    report = {**bench_provenance(), "config": config, **report}
    if memory_steps:
        report["memory"] = measure_memory(robot, memory_steps)
    if opts.json:
        click.echo(json.dumps(report, indent=2))
        return
    b = report["breakdown_ms"]
    click.echo(f"{config}: {report['nodes']} nodes, {steps} steps")
    click.echo(f"  step            {report['step_ms_median']:8.2f} ms median "
               f"({report['step_ms_mean']:.2f} mean)")
    click.echo(f"  splu factor     {report['splu_factor_ms_median']:8.2f} ms median")
    click.echo(f"  ratio           {report['ratio']:8.3f}  (mean step: "
               f"{report['ratio_mean']:.3f})")
    click.echo(f"  real time       {report['realtime_factor']:8.2f} x")
    click.echo(f"  breakdown       forces {b['forces']:.2f}, assembly {b['assembly']:.2f}, "
               f"solve {b['solve']:.2f} ms/step")
    click.echo(f"  solver          {report['factorizations']} factorisations, "
               f"{report['pcg_iterations_per_step']:.2f} preconditioner solves/step, "
               f"max deviation from direct {report['max_solve_rel_error']:.1e}")
    if memory_steps:
        mem = report["memory"]
        click.echo(f"  memory          {mem['steps']} steps: RSS growth "
                   f"{mem['rss_growth_mb']:.1f} MiB (samples {mem['rss_mb'][:1]}...)")


def parse_resolutions(text: str) -> tuple[float, ...]:
    """``"9.1,4.45"`` → (9.1, 4.45); ValueError says which entry is wrong and why."""
    from softrom.fem.generator import _MIN_RESOLUTION

    values = []
    for i, word in enumerate(text.split(",")):
        word = word.strip()
        try:
            value = float(word)
        except ValueError:
            raise ValueError(f"entry {i + 1} {word!r} is not a number (give mm, comma "
                             f"separated, e.g. 9.1,4.45,3.45,2.8)") from None
        if not np.isfinite(value) or value < _MIN_RESOLUTION:
            raise ValueError(f"entry {i + 1} {word!r} must be a resolution >= "
                             f"{_MIN_RESOLUTION:g} mm")
        if value in values:
            raise ValueError(f"entry {i + 1} {word!r} is given twice")
        values.append(value)
    if len(values) < 2:
        raise ValueError(f"give at least two resolutions to fit a growth exponent, got {text!r}")
    return tuple(values)


def _scale_table(report: dict[str, Any]) -> list[str]:
    """The markdown table of a ``bench scale`` report."""
    lines = ["| resolution (mm) | nodes | steps | analysis (s) | factor (ms) | step median (ms) "
             "| splu (ms) | step / splu | factor / splu | ordering | predicted flops "
             "| peak RSS (MiB) | snapshot (B/step) |",
             "|" + "---|" * 13]
    for s in report["sizes"]:
        lines.append(
            f"| {s['resolution']:g} | {s['nodes']:,} | {s['steps']} | {s['analysis_s']:.2f} "
            f"| {s['factor_ms']:.1f} | {s['step_ms_median']:.2f} | {s['splu_factor_ms']:.1f} "
            f"| {s['step_over_splu']:.3f} | {s['factor_over_splu']:.3f} | {s['ordering']} "
            f"| {s['ordering_flops']:.3g} | {s['peak_rss_mib']:.0f} "
            f"| {s['snapshot_bytes_per_step']:,} |")
    e = report["exponents"]
    lines += ["", "growth exponents (least squares, log value on log nodes): "
              + ", ".join(f"{k} {v:.2f}" for k, v in e.items() if v is not None),
              "snapshot: q, v and dv rows in raw float64 (3 × 3N × 8 bytes); zstd-3 in Zarr: "
              + ", ".join(f"{s['snapshot_zstd_bytes_per_step']:,.0f}" for s in report["sizes"]
                          if s.get("snapshot_zstd_bytes_per_step") is not None)]
    return lines


@click.command("scale")
@common_options
@click.option("--resolutions", default="9.1,4.45,3.45,2.8",   # bench.fem.SCALE_RESOLUTIONS
              show_default=True,
              help="Generator resolutions (mm), comma separated: one mesh size each "
                   "(default: about 1.6k, 7k, 12k and 21k nodes).")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Timed steps at every size [default by node count: 600 up to 3k, 200 up "
                   "to 9k, 120 up to 15k, else 80].")
def bench_scale_cmd(opts: Options, resolutions: str, steps: int | None) -> None:
    """Scaling of the FEM with the mesh size on generated robots, each size in a fresh process."""
    from softrom.bench.fem import ScaleError, bench_scale
    from softrom.pipeline.config import ConfigError, load_config

    try:
        values = parse_resolutions(resolutions)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="'--resolutions'") from None
    try:
        config = load_config(opts.config, mesh=opts.mesh, validate_robot=False)
    except ConfigError as exc:
        _fail(str(exc), EXIT_USAGE)
    table = config.robot_table
    if not table or "generator" not in table or opts.mesh is not None:
        _fail(f"{opts.config}: bench scale needs a robot with robot.generator (it sets "
              f"generator_options.resolution), e.g. --config diamond", EXIT_USAGE)

    def say(line: str) -> None:
        if not opts.quiet and not opts.json:
            click.echo(line, err=True)

    try:
        report = bench_scale(table, values, steps, base_dir=str(config.base_dir), progress=say)
    except ScaleError as exc:
        if exc.usage:
            _fail(f"--resolutions: {exc}", EXIT_USAGE)
        _fail(str(exc), EXIT_FAILURE)
    report = {**bench_provenance(), "config": opts.config, **report}
    if opts.json:
        click.echo(json.dumps(report, indent=2))
        return
    click.echo("\n".join(_scale_table(report)))


def _quiet_robot(name: str, mesh: Path | None) -> Any:
    from softrom.pipeline.config import load_config

    return load_config(name, mesh=mesh).robot


def register(main: click.Group) -> None:
    """Add ``replay``, ``bench fem`` and ``bench scale`` to the softrom group."""
    main.add_command(replay_cmd, "replay")
    main.commands["bench"].add_command(bench_fem_cmd, "fem")
    main.commands["bench"].add_command(bench_scale_cmd, "scale")
