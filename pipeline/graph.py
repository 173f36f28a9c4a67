"""The stage graph: declared stages, cache keys, and running what is missing.

Declaring a stage
-----------------
::

    from softrom.pipeline.graph import Stage

    def run_pod(ctx):                              # ctx: StageContext
        snapshots = ctx.inputs["simulate"].zarr()["velocity_increment"][...]
        U, s = ...                                 # pure computation (softrom.stages)
        ctx.write("basis", U, units="1", description="POD basis (3N, r), orthonormal")
        ctx.attrs["snapshot"] = ctx.params["pod"]["snapshot"]

    POD = Stage("pod", inputs=("simulate",), params=("pod", "robot"), version="1",
                run=run_pod)

``params`` is a tuple of config table names (``"robot"`` contributes the robot's
``digest``, not its file paths) or a function ``Config -> dict``. ``version`` is the code
version: bump it when the stage's output for the same parameters changes.

Cache key
---------
``cache_key(name, version, parameters, inputs)`` = SHA-256 of the canonical JSON
(:func:`canonical_json`: sorted keys, no spaces, shortest float repr, paths replaced by
their file's SHA-256) of ``{"stage", "version", "parameters", "inputs": {stage: key}}``.
Changing a parameter changes that stage's key and so the keys of all its descendants;
nothing else changes.

Running
-------
``run(config, store, stages=None, *, graph=None, jobs=1, backend="loky", scheduler=None,
progress=False, on_event=None) -> list[StageResult]`` runs the requested stages (default:
all) and their ancestors, in dependency order, skipping every stage whose key already has
a complete artifact, then points ``refs/<config.name>.json`` at the current key of every
stage that has an artifact. ``rerun(...)`` recomputes existing artifacts in a scratch
directory and compares digests (``softrom verify --rerun``).

The graph
---------
``default_graph()`` is the project's graph: the stages of
``softrom.pipeline.stage_graph.STAGES``, or, when the environment variable
``SOFTROM_STAGES=module:attr[,module:attr...]`` is set, the stages found there instead
(a list of :class:`Stage` or a :class:`Graph`; used by tests and experiments to run other
stage definitions through the ``softrom`` CLI).

What a stage's run function gets (:class:`StageContext`)
--------------------------------------------------------
``ctx.params`` (``{table: values}`` or the params function's dict), ``ctx.config``,
``ctx.inputs[stage] -> Artifact`` (digests verified), writers ``ctx.write`` /
``ctx.write_zarr`` / ``ctx.create_zarr_array`` / ``ctx.h5()`` / ``ctx.zarr()`` /
``ctx.attrs`` (root attributes), ``ctx.info`` (small JSON-able facts stored in the
manifest, e.g. the basis size), ``ctx.map(func, tasks)`` (parallel, with the run's
jobs/backend/progress), ``ctx.progress(total, desc)``, ``ctx.chunks`` (a
:class:`~softrom.pipeline.store.ChunkArea`) and ``ctx.map_chunks(func, tasks, names)``
which computes only the chunks not finished by an earlier, interrupted run.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib
import json
import math
import os
import platform
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from softrom.pipeline import __version__
from softrom.pipeline.config import Config, ConfigError
from softrom.pipeline.parallel import Executor, ProgressFactory, progress_factory
from softrom.pipeline.store import (
    Artifact,
    ArtifactWriter,
    ChunkArea,
    Store,
    StoreError,
    git_commit,
    git_dirty,
    sha256_file,
)

__all__ = [
    "Stage", "Graph", "GraphError", "StageFailed", "StageContext", "StageResult",
    "RerunResult", "canonical_json", "cache_key", "default_graph", "run", "rerun",
    "STAGES_ENV",
]

#: Environment variable naming other stage definitions (``module:attr,...``).
STAGES_ENV = "SOFTROM_STAGES"


class GraphError(ValueError):
    """The stage declarations are inconsistent (unknown input, cycle, duplicate name)."""


class StageFailed(RuntimeError):
    """A stage's run function raised; ``stage``, ``key`` and the original ``cause``."""

    def __init__(self, stage: str, key: str, cause: BaseException) -> None:
        self.stage, self.key, self.cause = stage, key, cause
        super().__init__(f"stage {stage!r} failed: {type(cause).__name__}: {cause}")


@dataclass(frozen=True)
class Stage:
    """One step of the offline pipeline.

    Attributes
    ----------
    name : str
        Stage name, also its folder in the store.
    run : callable
        ``run(ctx: StageContext) -> None``; writes the artifact through ``ctx``.
    inputs : tuple of str
        Names of the stages whose artifacts it reads.
    params : tuple of str or callable
        Config tables that are its parameters (``"robot"`` stands for the robot's digest),
        or a function ``Config -> dict`` returning them.
    version : str
        Code version; part of the cache key.
    summary : callable, optional
        ``summary(artifact) -> str``: a one-line description for ``softrom status``.
    description : str
        What the stage computes (for ``--help`` and listings).
    """

    name: str
    run: Callable[[StageContext], None]
    inputs: tuple[str, ...] = ()
    params: tuple[str, ...] | Callable[[Config], Mapping[str, Any]] = ()
    version: str = "1"
    summary: Callable[[Artifact], str] | None = None
    description: str = ""

    def parameters(self, config: Config) -> dict[str, Any]:
        """This stage's parameters under ``config``, as plain JSON-able values.

        Raises
        ------
        ConfigError
            If a needed table (e.g. ``[robot]``) is missing or invalid.
        """
        if callable(self.params):
            values = dict(self.params(config))
        else:
            values = {}
            for table in self.params:
                if table == "robot":
                    values["robot"] = {"digest": config.robot.digest}
                elif table in config.tables:
                    values[table] = config.tables[table]
                else:
                    raise ConfigError(table, f"stage {self.name!r} needs this table, which "
                                             f"the schema does not define", config.path.name)
        try:
            return json.loads(canonical_json(values))
        except (TypeError, ValueError) as exc:
            where = self.name if callable(self.params) else ", ".join(self.params)
            raise ConfigError(where, f"parameters of stage {self.name!r}: {exc}",
                              config.path.name) from None


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return _plain(obj.item())
    if isinstance(obj, Path):
        # Content, not location: the same file elsewhere gives the same key.
        if not obj.is_file():
            raise ValueError(f"parameter file not found: {obj}")
        return {"file": obj.name, "sha256": sha256_file(obj)}
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"parameters must be finite numbers, got {obj!r}")
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"cannot use {type(obj).__name__} {obj!r} as a parameter")


def canonical_json(obj: Any) -> str:
    """Deterministic JSON of parameters: sorted keys, no spaces, paths as file digests."""
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)


def cache_key(name: str, version: str, parameters: Mapping[str, Any],
              inputs: Mapping[str, str]) -> str:
    """SHA-256 hex of the canonical JSON of (stage name, code version, parameters, input keys)."""
    payload = canonical_json({"stage": name, "version": version, "parameters": parameters,
                              "inputs": dict(inputs)})
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


class Graph:
    """A validated, acyclic set of stages.

    Parameters
    ----------
    stages : iterable of Stage
        Every input must name a stage of the set.

    Raises
    ------
    GraphError
        Duplicate names, unknown inputs or a cycle.
    """

    def __init__(self, stages: Iterable[Stage]) -> None:
        self.stages: dict[str, Stage] = {}
        for stage in stages:
            if not isinstance(stage, Stage):
                raise GraphError(f"not a Stage: {stage!r}")
            if stage.name in self.stages:
                raise GraphError(f"stage {stage.name!r} is declared twice")
            if not stage.name or "/" in stage.name or stage.name.startswith(".") \
                    or stage.name == "refs":
                raise GraphError(f"invalid stage name {stage.name!r}")
            self.stages[stage.name] = stage
        for stage in self.stages.values():
            for dep in stage.inputs:
                if dep not in self.stages:
                    raise GraphError(f"stage {stage.name!r}: unknown input stage {dep!r}")
        self._order = self._toposort()

    def _toposort(self) -> list[str]:
        # Kahn's algorithm, always taking the ready stage declared first, so the order
        # follows the declarations wherever the dependencies allow.
        indegree = {n: len(s.inputs) for n, s in self.stages.items()}
        rank = {n: i for i, n in enumerate(self.stages)}
        order: list[str] = []
        ready = [n for n in self.stages if indegree[n] == 0]
        while ready:
            name = min(ready, key=rank.__getitem__)
            ready.remove(name)
            order.append(name)
            for other, s in self.stages.items():
                if name in s.inputs:
                    indegree[other] -= 1
                    if indegree[other] == 0:
                        ready.append(other)
        if len(order) != len(self.stages):
            cyclic = sorted(set(self.stages) - set(order))
            raise GraphError(f"stage inputs form a cycle among: {', '.join(cyclic)}")
        return order

    def __contains__(self, name: str) -> bool:
        return name in self.stages

    def __len__(self) -> int:
        return len(self.stages)

    def __getitem__(self, name: str) -> Stage:
        try:
            return self.stages[name]
        except KeyError:
            raise GraphError(f"unknown stage {name!r}; stages: "
                             f"{', '.join(self._order) or 'none'}") from None

    def order(self, targets: Sequence[str] | None = None) -> list[Stage]:
        """Stages in dependency order: ``targets`` and their ancestors (default: all)."""
        if targets is None:
            return [self.stages[n] for n in self._order]
        needed: set[str] = set()
        todo = list(targets)
        while todo:
            name = todo.pop()
            if name not in needed:
                needed.add(name)
                todo.extend(self[name].inputs)
        return [self.stages[n] for n in self._order if n in needed]

    def descendants(self, name: str) -> set[str]:
        """Stages that read ``name``'s artifact, directly or not."""
        out: set[str] = set()
        todo = [name]
        while todo:
            current = todo.pop()
            for other, s in self.stages.items():
                if current in s.inputs and other not in out:
                    out.add(other)
                    todo.append(other)
        return out

    def keys(self, config: Config, targets: Sequence[str] | None = None
             ) -> dict[str, tuple[str, dict[str, Any]]]:
        """``{stage: (cache key, parameters)}`` for ``targets`` and ancestors, in order."""
        out: dict[str, tuple[str, dict[str, Any]]] = {}
        for stage in self.order(targets):
            params = stage.parameters(config)
            inputs = {dep: out[dep][0] for dep in stage.inputs}
            out[stage.name] = (cache_key(stage.name, stage.version, params, inputs), params)
        return out


def _load_stage_list(spec: str) -> list[Stage]:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise GraphError(f"{STAGES_ENV}: expected module:attr, got {spec!r}")
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise GraphError(f"{STAGES_ENV}: cannot load {spec!r}: {exc}") from None
    if isinstance(obj, Graph):
        return list(obj.stages.values())
    return list(obj)


def default_graph() -> Graph:
    """The project's stage graph (see the module docstring for ``SOFTROM_STAGES``).

    Raises
    ------
    GraphError
        If no stage definitions can be found or they are inconsistent.
    """
    spec = os.environ.get(STAGES_ENV, "").strip()
    if spec:
        return Graph(s for part in spec.split(",") if part.strip()
                     for s in _load_stage_list(part.strip()))
    try:
        module = importlib.import_module("softrom.pipeline.stage_graph")
    except ModuleNotFoundError as exc:
        if exc.name != "softrom.pipeline.stage_graph":
            raise
        raise GraphError("no stages defined yet: softrom.pipeline.stage_graph is missing "
                         f"(set {STAGES_ENV}=module:attr to use other stage definitions)"
                         ) from None
    stages = getattr(module, "STAGES", None)
    if stages is None:
        raise GraphError("softrom.pipeline.stage_graph defines no STAGES list")
    return Graph(stages)


class StageContext:
    """Everything a stage's run function may use (see the module docstring).

    Attributes
    ----------
    stage : Stage
    key : str
        The cache key of the artifact being built.
    config : Config
    params : dict
        The stage's parameters (as hashed into the key).
    inputs : dict[str, Artifact]
        Input artifacts by stage name, verified.
    output : ArtifactWriter
        Where the artifact is written (a temporary directory until published).
    chunks : ChunkArea
        Resumable area for finished pieces of this artifact.
    attrs : dict
        Root attributes of ``data.h5`` (or ``data.zarr``), written at publish.
    info : dict
        Small JSON-able facts recorded in the manifest under ``"info"``.
    jobs : int
    backend : str
    """

    def __init__(self, stage: Stage, key: str, config: Config, params: dict[str, Any],
                 inputs: dict[str, Artifact], output: ArtifactWriter, chunks: ChunkArea,
                 executor: Executor, progress: ProgressFactory,
                 log: Callable[[str], None]) -> None:
        self.stage, self.key, self.config, self.params = stage, key, config, params
        self.inputs, self.output, self.chunks = inputs, output, chunks
        self.attrs = output.attrs
        self.info: dict[str, Any] = {}
        self._executor, self._progress, self._log = executor, progress, log

    @property
    def jobs(self) -> int:
        return self._executor.jobs

    @property
    def backend(self) -> str:
        return self._executor.backend

    def log(self, message: str) -> None:
        """Report progress text (shown by the CLI unless quiet)."""
        self._log(f"{self.stage.name}: {message}")

    def h5(self) -> Any:
        """The output ``data.h5`` as an open, writable :class:`h5py.File`."""
        return self.output.h5()

    def zarr(self) -> Any:
        """The output ``data.zarr`` as an open, writable Zarr v3 group."""
        return self.output.zarr()

    def write(self, name: str, data: Any, *, units: str, description: str,
              attrs: Mapping[str, Any] | None = None, compress: bool = False) -> Any:
        """Write an HDF5 dataset with ``units`` and ``description`` attributes."""
        return self.output.write(name, data, units=units, description=description,
                                 attrs=attrs, compress=compress)

    def write_zarr(self, name: str, data: Any, *, units: str, description: str,
                   attrs: Mapping[str, Any] | None = None) -> Any:
        """Write a Zarr v3 array with ``units`` and ``description`` attributes."""
        return self.output.write_zarr(name, data, units=units, description=description,
                                      attrs=attrs)

    def create_zarr_array(self, name: str, shape: tuple[int, ...], dtype: Any, *,
                          chunks: tuple[int, ...], units: str, description: str,
                          attrs: Mapping[str, Any] | None = None) -> Any:
        """Create an empty chunked Zarr v3 array to fill piece by piece."""
        return self.output.create_zarr_array(name, shape, dtype, chunks=chunks, units=units,
                                             description=description, attrs=attrs)

    def progress(self, total: int | None = None, desc: str = "") -> Any:
        """A progress bar (tqdm when the run shows progress, silent otherwise)."""
        return self._progress(total=total, desc=desc or self.stage.name)

    def map(self, func: Callable[[Any], Any], tasks: Iterable[Any], *, desc: str = "",
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        """Run independent tasks with the run's jobs and backend; results in input order."""
        return self._executor.map(func, tasks, progress=self._progress,
                                  desc=desc or self.stage.name, on_result=on_result)

    def map_chunks(self, func: Callable[[Any], Mapping[str, Any]], tasks: Sequence[Any],
                   names: Sequence[str], *, desc: str = "") -> list[dict[str, np.ndarray]]:
        """Like :meth:`map` for chunked work that survives a crash.

        Parameters
        ----------
        func : callable
            ``func(task) -> {name: array}``, module-level (runs in a worker).
        tasks : sequence
            One task per chunk.
        names : sequence of str
            A stable name per chunk (e.g. ``"segment-0003"``).
        desc : str
            Progress bar label.

        Returns
        -------
        list of dict
            The arrays of every chunk, in task order; chunks finished by an earlier run
            are read back instead of recomputed, each new chunk is published as soon as it
            (and every chunk before it) is done.
        """
        if len(tasks) != len(names) or len(set(names)) != len(names):
            raise ValueError("map_chunks needs one distinct name per task")
        results: dict[int, dict[str, np.ndarray]] = {}
        for i, name in enumerate(names):
            if self.chunks.has(name):
                try:
                    results[i] = self.chunks.load(name)
                except StoreError as exc:
                    self.log(f"{exc}; recomputing it")
                    self.chunks.discard(name)
        pending = [i for i in range(len(tasks)) if i not in results]
        if len(results):
            self.log(f"resuming: {len(results)} of {len(tasks)} chunks already done")

        def publish(j: int, arrays: Mapping[str, Any]) -> None:
            i = pending[j]
            self.chunks.save(names[i], arrays)
            results[i] = {k: np.asarray(v) for k, v in arrays.items()}

        self.map(func, [tasks[i] for i in pending], desc=desc, on_result=publish)
        return [results[i] for i in range(len(tasks))]


@dataclass(frozen=True)
class StageResult:
    """What happened to one stage in a run.

    Attributes
    ----------
    stage, key : str
    status : str
        ``"cached"`` (artifact already complete) or ``"ran"``.
    seconds : float
        Wall time spent on the stage in this run.
    size : int
        Bytes of the artifact's data files.
    """

    stage: str
    key: str
    status: str
    seconds: float
    size: int


@dataclass(frozen=True)
class RerunResult:
    """Outcome of recomputing one artifact (``verify --rerun``).

    Attributes
    ----------
    stage, key : str
    status : str
        ``"same"``, ``"differs"`` or ``"missing"`` (no artifact to compare with).
    differences : list of str
        Relative paths of data files whose digest (or presence) differs.
    """

    stage: str
    key: str
    status: str
    differences: list[str] = field(default_factory=list)


def _execute(stage: Stage, key: str, params: dict[str, Any], config: Config, store: Store,
             input_keys: Mapping[str, str], writer: ArtifactWriter, chunks: ChunkArea,
             executor: Executor, progress: ProgressFactory,
             log: Callable[[str], None]) -> tuple[StageContext, float]:
    inputs = {dep: store.open(dep, k) for dep, k in input_keys.items()}
    ctx = StageContext(stage, key, config, params, inputs, writer, chunks, executor,
                       progress, log)
    start = time.perf_counter()
    try:
        stage.run(ctx)
    except (KeyboardInterrupt, SystemExit):
        raise
    except ConfigError:
        raise
    except Exception as exc:
        raise StageFailed(stage.name, key, exc) from exc
    return ctx, time.perf_counter() - start


def _manifest_fields(stage: Stage, params: dict[str, Any], input_keys: Mapping[str, str],
                     seconds: float, config: Config, info: dict[str, Any]) -> dict[str, Any]:
    return {
        "code_version": stage.version,
        "parameters": params,
        "inputs": dict(input_keys),
        "package_version": __version__,
        "git_commit": git_commit(),
        "git_dirty": git_dirty(),
        "created_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "wall_time_s": round(seconds, 6),
        "config": config.name,
        "python": platform.python_version(),
        "info": json.loads(canonical_json(info)),
    }


def _noop(_: str) -> None:
    pass


def run(config: Config, store: Store, stages: Sequence[str] | None = None, *,
        graph: Graph | None = None, jobs: int = 1, backend: str = "loky",
        scheduler: str | None = None, progress: bool | ProgressFactory = False,
        on_event: Callable[[str, dict[str, Any]], None] | None = None,
        write_ref: bool = True) -> list[StageResult]:
    """Bring the requested stages up to date.

    Parameters
    ----------
    config : Config
        The validated experiment config.
    store : Store
        The artifact store.
    stages : sequence of str, optional
        Stages to bring up to date (with their ancestors); default: every stage.
    graph : Graph, optional
        Stage definitions; default :func:`default_graph`.
    jobs, backend, scheduler
        Parallelism offered to the stages (see :mod:`softrom.pipeline.parallel`).
    progress : bool or ProgressFactory
        Show progress bars (tqdm) while stages work.
    on_event : callable, optional
        ``on_event(kind, info)`` with kind ``"start"`` (stage, key), ``"done"``
        (a :class:`StageResult` under ``"result"``), ``"log"`` or ``"wait"`` (message).
    write_ref : bool
        Point ``refs/<config.name>.json`` at the current key of every stage that has an
        artifact; updated after each stage, so a failure or crash keeps what was done.

    Returns
    -------
    list of StageResult
        One per stage in dependency order.

    Raises
    ------
    ConfigError
        Before anything runs, if a stage's parameters cannot be formed.
    GraphError
        Unknown stage names.
    StageFailed
        A stage raised; its partial output is discarded (finished chunks are kept).
    """
    graph = graph if graph is not None else default_graph()
    for name in stages or ():
        graph[name]  # noqa: B018 - raises GraphError naming the unknown stage
    emit = on_event or (lambda kind, info: None)
    factory = progress if callable(progress) else progress_factory(bool(progress))
    # Every key first: a config problem in any stage is reported before anything runs.
    all_keys = graph.keys(config)
    todo = graph.order(stages)

    def log(message: str) -> None:
        emit("log", {"message": message})

    def wait(message: str) -> None:
        emit("wait", {"message": message})

    def update_ref() -> None:
        if write_ref:
            current = {name: k for name, (k, _) in all_keys.items() if store.exists(name, k)}
            if current:
                store.write_ref(config.name, current, config=str(config.path))

    results: list[StageResult] = []
    executor = Executor(jobs, backend, scheduler)  # checks its arguments: before any write
    store.root.mkdir(parents=True, exist_ok=True)
    with store.shared_lock(wait), executor:
        try:
            for stage in todo:
                key, params = all_keys[stage.name]
                input_keys = {dep: all_keys[dep][0] for dep in stage.inputs}
                start = time.perf_counter()
                if store.exists(stage.name, key):
                    results.append(StageResult(stage.name, key, "cached",
                                               time.perf_counter() - start,
                                               store.size(stage.name, key)))
                    emit("done", {"result": results[-1]})
                    continue
                with store.key_lock(stage.name, key, wait):
                    if store.exists(stage.name, key):  # another process just made it
                        status = "cached"
                    else:
                        emit("start", {"stage": stage.name, "key": key})
                        store.clean_tmp(stage.name, key)
                        writer = store.begin(stage.name, key)
                        chunks = store.chunk_area(stage.name, key)
                        try:
                            ctx, seconds = _execute(stage, key, params, config, store,
                                                    input_keys, writer, chunks, executor,
                                                    factory, log)
                            writer.publish(_manifest_fields(stage, params, input_keys,
                                                            seconds, config, ctx.info))
                        except BaseException:
                            writer.abort()
                            raise
                        chunks.clear()
                        status = "ran"
                results.append(StageResult(stage.name, key, status,
                                           time.perf_counter() - start,
                                           store.size(stage.name, key)))
                # The ref follows every finished stage, so a crash later keeps what is done.
                update_ref()
                emit("done", {"result": results[-1]})
        finally:
            update_ref()
    return results


def rerun(config: Config, store: Store, stages: Sequence[str] | None = None, *,
          graph: Graph | None = None, jobs: int = 1, backend: str = "loky",
          scheduler: str | None = None, progress: bool | ProgressFactory = False,
          on_event: Callable[[str, dict[str, Any]], None] | None = None
          ) -> list[RerunResult]:
    """Recompute stored artifacts from their stored inputs and compare digests.

    Nothing in the store changes: each stage is rebuilt in a temporary directory (with a
    scratch chunk area, so no earlier chunk is reused) that is deleted afterwards.

    Parameters
    ----------
    config, store, stages, graph, jobs, backend, scheduler, progress, on_event
        As for :func:`run`.

    Returns
    -------
    list of RerunResult
        One per stage in dependency order; ``"missing"`` for stages without an artifact
        at their current key (run them first).
    """
    graph = graph if graph is not None else default_graph()
    emit = on_event or (lambda kind, info: None)
    factory = progress if callable(progress) else progress_factory(bool(progress))
    all_keys = graph.keys(config)
    out: list[RerunResult] = []

    def log(message: str) -> None:
        emit("log", {"message": message})

    executor = Executor(jobs, backend, scheduler)
    with store.shared_lock(lambda m: emit("wait", {"message": m})), executor:
        for stage in graph.order(stages):
            key, params = all_keys[stage.name]
            if not store.exists(stage.name, key):
                out.append(RerunResult(stage.name, key, "missing"))
                continue
            stored = store.open(stage.name, key).files
            emit("start", {"stage": stage.name, "key": key})
            writer = store.begin(stage.name, key)
            scratch = ChunkArea(store.root / ".chunks" / f".rerun-{os.getpid()}" / stage.name)
            try:
                input_keys = {dep: all_keys[dep][0] for dep in stage.inputs}
                ctx, _ = _execute(stage, key, params, config, store, input_keys, writer,
                                  scratch, executor, factory, log)
                writer.close()
                fresh = {p.relative_to(writer.dir).as_posix(): sha256_file(p)
                         for p in writer.dir.rglob("*") if p.is_file()}
            finally:
                writer.abort()
                scratch.clear()
            diff = sorted(rel for rel in set(stored) | set(fresh)
                          if stored.get(rel, {}).get("sha256") != fresh.get(rel))
            out.append(RerunResult(stage.name, key, "differs" if diff else "same", diff))
            emit("rerun", {"result": out[-1]})
    return out
