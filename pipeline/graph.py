"""The engine: the stage graph, cache keys, and running what is missing or damaged.

Stages are declared in their own modules (:mod:`softrom.stages`, one ``STAGE`` each);
:func:`default_graph` is the graph of the registry :data:`softrom.stages.STAGES`.

Cache key
---------
A stage's key is :func:`softrom.pipeline.keys.cache_key` of its name, its parameters (its
config table and what it ``uses`` of others, defaults filled in, files by content), its
input artifacts' keys, and the code digest of its module (with every softrom module it
imports). Changing a parameter or a line of code a stage runs changes that stage's key and
so its descendants'; nothing else changes.

Running
-------
``run(config, store, stages=None, *, graph=None, jobs=1, ...) -> list[StageResult]`` runs
the requested stages (default: all) and their ancestors in dependency order, skipping every
stage whose key has an intact artifact. A cached artifact whose files changed size or
modification time is re-hashed; if damaged it is moved to ``<store>/.damaged/`` and rebuilt
(status ``"repaired"``). The config's ref (:attr:`Config.ref_name`) then names the current
key of every stage that has an artifact. ``rerun(...)`` recomputes existing artifacts in a
scratch directory and compares digests (``softrom verify --rerun``).

Stale
-----
A stage is *stale* when its current key has no artifact but an older one of the same config
exists (the key the config's ref names, else the newest artifact built from the same config
file); without either it is *missing*. :meth:`Graph.explain` says what changed against that
older artifact's manifest: a parameter (``pod.tolerance: 0.001 → 0.01``), an input file
(path and digests), a code module (``softrom.stages.pod``, from the per-module digests
every manifest records under ``code_modules``), an input stage's key.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from softrom.pipeline import __version__
from softrom.pipeline.config import OPTIONAL_TABLES, Config, ConfigError
from softrom.pipeline.keys import (
    CODE,
    CodeIndex,
    ParameterError,
    cache_key,
    canonical_json,
    closure_digest,
)
from softrom.pipeline.parallel import Executor, ProgressFactory, progress_factory
from softrom.stages import FROM_LOG, STAGES
from softrom.stages.base import Stage, StageContext
from softrom.store import (
    ArtifactWriter,
    ChunkArea,
    Store,
    StoreError,
    git_commit,
    git_dirty,
    sha256_file,
)

__all__ = [
    "Graph", "GraphError", "ReadOnlyStore", "StageFailed", "StageResult", "RerunResult",
    "StageKey", "default_graph", "manifest_fields", "run", "rerun",
]


class GraphError(ValueError):
    """The stage declarations are inconsistent (unknown input, cycle, duplicate name)."""


class ReadOnlyStore(StoreError):
    """A run must build stages but the store cannot be written (a usage error: another
    ``--store`` is needed)."""


class StageFailed(RuntimeError):
    """A stage's run function raised; ``stage``, ``key`` and the original ``cause``."""

    def __init__(self, stage: str, key: str, cause: BaseException) -> None:
        self.stage, self.key, self.cause = stage, key, cause
        super().__init__(f"stage {stage!r} failed: {type(cause).__name__}: {cause}")


@dataclass(frozen=True)
class StageKey:
    """A stage's cache key and what it was computed from.

    Attributes
    ----------
    key : str
    parameters : dict
        ``{table: {key: value}}`` as hashed (files as name + digest).
    inputs : dict
        ``{stage: key}`` of the inputs.
    code : str
        Digest of the stage's code.
    modules : dict
        ``{module: digest}`` of every module the code digest covers (empty for keys made
        elsewhere); lets :meth:`Graph.explain` name the module that changed.
    """

    key: str
    parameters: dict[str, Any]
    inputs: dict[str, str]
    code: str
    modules: dict[str, str] = field(default_factory=dict)


class Graph:
    """A validated, acyclic set of stages.

    Parameters
    ----------
    stages : iterable of Stage
        Every input must name a stage of the set.
    from_log : mapping of str to Stage, optional
        Declarations that replace a stage of the set when the config's table of that
        stage names a ``log`` (a model fitted on a measured log instead of FEM data); see
        :meth:`for_config`.

    Raises
    ------
    GraphError
        Duplicate names, unknown inputs or a cycle.
    """

    def __init__(self, stages: Iterable[Stage],
                 from_log: Mapping[str, Stage] | None = None) -> None:
        self.from_log = dict(from_log or {})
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

    def for_config(self, config: Config) -> Graph:
        """The stages ``config`` builds.

        A config with a ``[log]`` table (recordings of a real robot) builds the stages of
        ``from_log`` from it instead of FEM data, except ``ssm`` when ``log.decays`` is
        empty (SSMR needs decays); a config without ``[log]`` leaves out the stages that use
        that table (``arx``); the stage of an optional table (``plant``) is left out of a
        config without that table. If then the config has no ``[robot]`` table, the stages
        that need the robot (``uses`` it, or read a stage that does) are left out, so a
        config holding only recordings builds its models and nothing else.
        """
        absent = OPTIONAL_TABLES.difference(config.tables)
        if absent.intersection(self.stages):
            # a stage of an optional table is built only for a config that has the table
            return Graph([s for n, s in self.stages.items() if n not in absent],
                         self.from_log).for_config(config)
        log = config.tables.get("log")
        if log is None:
            # A stage that uses the [log] table itself has no FEM variant.
            fem = [s for s in self.stages.values() if "log" not in s.uses]
            return self if len(fem) == len(self.stages) else Graph(fem, self.from_log)
        logged = set(self.from_log) - ({"ssm"} if not log["decays"] else set())
        stages = {n: self.from_log[n] if n in logged else s for n, s in self.stages.items()
                  if n in logged or n not in self.from_log}
        left_out: set[str] = set()
        for name in self._order:
            stage = stages.get(name)
            if stage is None or left_out.intersection(stage.inputs) \
                    or (config.robot_table is None and "robot" in stage.uses):
                left_out.add(name)
        return Graph([s for n, s in stages.items() if n not in left_out], self.from_log)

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

    def keys(self, config: Config, targets: Sequence[str] | None = None, *,
             code: CodeIndex = CODE) -> dict[str, StageKey]:
        """:class:`StageKey` of ``targets`` and their ancestors, in dependency order.

        Raises
        ------
        ConfigError
            A parameter cannot be formed (missing ``[robot]``, a file that does not exist).
        """
        out: dict[str, StageKey] = {}
        for stage in self.order(targets):
            try:
                params = json.loads(canonical_json(stage.parameters(config)))
            except ParameterError as exc:
                raise ConfigError(stage.name, f"parameters of stage {stage.name!r}: {exc}",
                                  config.path.name) from None
            inputs = {dep: out[dep].key for dep in stage.inputs}
            modules = code.closure([stage.run.__module__])
            digest = closure_digest(modules)
            out[stage.name] = StageKey(cache_key(stage.name, params, inputs, digest), params,
                                       inputs, digest, modules)
        return out

    def previous(self, config: Config, store: Store) -> dict[str, str]:
        """``{stage: key}`` each stage of ``config`` had before its current key.

        The key the config's ref names, else the newest artifact whose manifest names the
        same config file; stages built from neither are left out (they are missing, not
        stale). Reads only.
        """
        out: dict[str, str] = {}
        if config.ref_name in store.refs():
            ref = store.read_ref(config.ref_name)
            if ref.get("config") in (None, str(config.path)):  # not another config's ref
                out.update((s, k) for s, k in ref["stages"].items() if s in self.stages)
        for name in self._order:
            if name in out:
                continue
            built = []
            for _, key in store.artifacts(name):
                try:
                    manifest = store.manifest(name, key)
                except StoreError:
                    continue  # a damaged manifest tells nothing of what changed
                if manifest.get("config") == str(config.path):
                    built.append((str(manifest.get("created_at", "")), key))
            if built:
                out[name] = max(built)[1]
        return out

    def explain(self, config: Config, store: Store,
                keys: Mapping[str, StageKey] | None = None) -> dict[str, list[str]]:
        """What changed for each stale stage of ``config``, as ``{stage: [reason, ...]}``.

        A stage is stale when its current key has no artifact but :meth:`previous` names an
        older one; up-to-date and missing stages are left out. Reasons compare the current
        :class:`StageKey` with that artifact's manifest, one line per fact, e.g.
        ``pod.tolerance: 0.001 → 0.01``, ``input file log.runs[0] (<path of the CSV>): sha256
        <old prefix> → <new prefix>``, ``code of softrom.stages.pod changed``, ``input
        simulate changed: key <old prefix> → <new prefix>``.

        Returns
        -------
        dict
            ``{stage: [reason, ...]}`` in dependency order, stale stages only.

        Parameters
        ----------
        config, store
            The config and the store to compare.
        keys : mapping, optional
            :meth:`keys` of ``config`` if already computed.
        """
        keys = keys if keys is not None else self.keys(config)
        out: dict[str, list[str]] = {}
        previous = self.previous(config, store)
        for name in self._order:
            old, current = previous.get(name), keys.get(name)
            if old is None or current is None or old == current.key \
                    or store.exists(name, current.key):
                continue
            try:
                manifest = store.manifest(name, old)
            except StoreError:
                out[name] = [f"the key changed from {old[:12]}, whose artifact is gone or "
                             f"unreadable"]
                continue
            try:
                raw = self.stages[name].parameters(config)
            except Exception:  # only for naming files; keys() has checked the parameters
                raw = {}
            reasons = _parameter_changes(manifest.get("parameters", {}), current.parameters,
                                         raw)
            reasons += _code_changes(manifest, current)
            old_inputs = manifest.get("inputs", {})
            for dep in sorted(set(old_inputs) | set(current.inputs)):
                before, after = old_inputs.get(dep), current.inputs.get(dep)
                if before != after:
                    reasons.append(f"input {dep} changed: key {_short(before)} → "
                                   f"{_short(after)}")
            out[name] = reasons or [f"the key changed from {old[:12]}"]
        return out


def _short(value: Any) -> str:
    if value is None:
        return "(none)"
    if isinstance(value, str) and len(value) == 64:
        return value[:12]  # a key or digest: its prefix names it
    return json.dumps(value, ensure_ascii=False, separators=(", ", ": "))


def _is_file(value: Any) -> bool:
    return isinstance(value, dict) and set(value) == {"file", "sha256"}


def _leaves(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        path = f"{prefix}{k}"
        if isinstance(v, Mapping) and v and not _is_file(v):
            out.update(_leaves(v, path + "."))
        else:
            out[path] = v
    return out


def _parameter_changes(old: Mapping[str, Any], new: Mapping[str, Any],
                       raw: Mapping[str, Any]) -> list[str]:
    before, after, given = _leaves(old), _leaves(new), _leaves(raw)
    missing = object()
    out = []
    for path in sorted(set(before) | set(after)):
        a, b = before.get(path, missing), after.get(path, missing)
        if a == b:
            continue
        if _is_file(a) or _is_file(b):
            where = given.get(path)
            name = str(where) if where is not None else (b if _is_file(b) else a)["file"]
            digest = [v["sha256"][:8] if _is_file(v) else "(none)" for v in (a, b)]
            out.append(f"input file {path} ({name}): sha256 {digest[0]} → {digest[1]}")
        else:
            out.append(f"{path}: {'(unset)' if a is missing else _short(a)} → "
                       f"{'(unset)' if b is missing else _short(b)}")
    return out


def _code_changes(manifest: Mapping[str, Any], current: StageKey) -> list[str]:
    if manifest.get("code_digest") == current.code:
        return []
    old = manifest.get("code_modules")
    if not isinstance(old, Mapping) or not current.modules:
        return [f"the code changed (digest {_short(manifest.get('code_digest'))} → "
                f"{_short(current.code)})"]
    out = []
    for module in sorted(set(old) | set(current.modules)):
        if module not in old:
            out.append(f"code: {module} is now imported")
        elif module not in current.modules:
            out.append(f"code: {module} is no longer imported")
        elif old[module] != current.modules[module]:
            out.append(f"code of {module} changed")
    return out


def default_graph() -> Graph:
    """The project's stage graph: the registry :data:`softrom.stages.STAGES`."""
    return Graph(STAGES, FROM_LOG)


@dataclass(frozen=True)
class StageResult:
    """What happened to one stage in a run.

    Attributes
    ----------
    stage, key : str
    status : str
        ``"cached"`` (artifact already complete and intact), ``"ran"``, or ``"repaired"``
        (the stored artifact was damaged, moved to ``.damaged/`` and rebuilt).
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
        ctx.check_outputs()
    except (KeyboardInterrupt, SystemExit):
        raise
    except ConfigError:
        raise
    except Exception as exc:
        raise StageFailed(stage.name, key, exc) from exc
    return ctx, time.perf_counter() - start


def manifest_fields(key: StageKey, seconds: float, config: Config,
                    info: Mapping[str, Any],
                    input_files: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The manifest of every artifact (stage results and stored runs alike).

    Besides what :meth:`ArtifactWriter.publish` adds (schema version, stage, key, files):
    code digest (and the digest of each module it covers), parameters, input keys, package
    version, git commit, creation time, wall time, the config's path and digest, Python
    version and the run's small facts; ``input_files`` (``{name: sha256}``, the files a
    stage reads besides its input artifacts, :meth:`Stage.input_files`) when there are any.
    """
    return ({"input_files": dict(input_files)} if input_files else {}) | {
        "code_digest": key.code,
        "code_modules": dict(key.modules),
        "parameters": key.parameters,
        "inputs": dict(key.inputs),
        "package_version": __version__,
        "git_commit": git_commit(),
        "git_dirty": git_dirty(),
        "created_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "wall_time_s": round(seconds, 6),
        "config": str(config.path),
        "config_digest": config.digest,
        "python": platform.python_version(),
        "info": json.loads(canonical_json(info)),
    }


def check_ref_owner(config: Config, store: Store) -> None:
    """Refuse to take over a ref that another config wrote.

    Raises
    ------
    ConfigError
        ``model.name``: the config's ref exists and names another config file.
    """
    name = config.ref_name
    if name not in store.refs():
        return
    owner = store.read_ref(name).get("config")
    if owner and owner != str(config.path):
        raise ConfigError("model.name", f"the ref {name!r} in {store.root} belongs to another "
                          f"config ({owner})", config.path.name,
                          "give this config its own name: [model] name = \"...\"")


def _update_ref(config: Config, store: Store, keys: Mapping[str, StageKey],
                emit: Callable[[str, dict[str, Any]], None]) -> None:
    current = {name: k.key for name, k in keys.items() if store.exists(name, k.key)}
    if not current:
        return
    name = config.ref_name
    if name in store.refs():
        ref = store.read_ref(name)
        if ref.get("stages") == current and ref.get("config") == str(config.path) \
                and ref.get("config_digest") == config.digest:
            return
    if not store.writable():
        emit("log", {"message": f"store {store.root} is read-only: ref {name} not updated"})
        return
    store.write_ref(name, current, config=str(config.path), config_digest=config.digest)


def run(config: Config, store: Store, stages: Sequence[str] | None = None, *,
        graph: Graph | None = None, jobs: int = 1, backend: str = "loky",
        scheduler: str | None = None, progress: bool | ProgressFactory = False,
        on_event: Callable[[str, dict[str, Any]], None] | None = None,
        write_ref: bool = True, code: CodeIndex = CODE) -> list[StageResult]:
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
        (a :class:`StageResult` under ``"result"``), ``"damaged"`` (stage, key, problems,
        moved_to), ``"log"`` or ``"wait"`` (message).
    write_ref : bool
        Point the config's ref at the current key of every stage that has an artifact;
        updated after each stage, so a failure or crash keeps what was done.
    code : CodeIndex
        Where the code digests come from (default: the code on disk).

    Returns
    -------
    list of StageResult
        One per stage in dependency order.

    Raises
    ------
    ConfigError
        Before anything runs, if a stage's parameters cannot be formed or the config's ref
        belongs to another config.
    GraphError
        Unknown stage names.
    ReadOnlyStore
        The store is read-only and a stage must be built.
    StageFailed
        A stage raised; its partial output is discarded (finished chunks are kept).
    """
    graph = (graph if graph is not None else default_graph()).for_config(config)
    for name in stages or ():
        graph[name]  # noqa: B018 - raises GraphError naming the unknown stage
    emit = on_event or (lambda kind, info: None)
    factory = progress if callable(progress) else progress_factory(bool(progress))
    # Every key first: a config problem in any stage is reported before anything runs.
    all_keys = graph.keys(config, code=code)
    todo = graph.order(stages)
    if write_ref:
        check_ref_owner(config, store)
    missing = [s.name for s in todo if not store.exists(s.name, all_keys[s.name].key)]
    if missing and not store.writable():
        raise ReadOnlyStore(f"{store.root} is read-only: cannot build {', '.join(missing)}; "
                         f"use a writable --store")

    def log(message: str) -> None:
        emit("log", {"message": message})

    def wait(message: str) -> None:
        emit("wait", {"message": message})

    def update_ref() -> None:
        if write_ref:
            _update_ref(config, store, all_keys, emit)

    results: list[StageResult] = []
    executor = Executor(jobs, backend, scheduler)  # checks its arguments: before any write
    with store.shared_lock(wait), executor:
        try:
            for stage in todo:
                sk = all_keys[stage.name]
                key = sk.key
                start = time.perf_counter()
                status = "ran"
                if store.exists(stage.name, key):
                    if not store.check(stage.name, key):
                        results.append(StageResult(stage.name, key, "cached",
                                                   time.perf_counter() - start,
                                                   store.size(stage.name, key)))
                        emit("done", {"result": results[-1]})
                        continue
                    status = "repaired"
                with store.key_lock(stage.name, key, wait):
                    if store.exists(stage.name, key):
                        problems = store.check(stage.name, key)
                        if problems:
                            moved = store.quarantine(stage.name, key)
                            emit("damaged", {"stage": stage.name, "key": key,
                                             "problems": problems, "moved_to": moved})
                        else:  # another process just made (or repaired) it
                            status = "cached"
                    if status != "cached":
                        emit("start", {"stage": stage.name, "key": key})
                        store.clean_tmp(stage.name, key)
                        writer = store.begin(stage.name, key)
                        chunks = store.chunk_area(stage.name, key)
                        try:
                            ctx, seconds = _execute(stage, key, sk.parameters, config, store,
                                                    sk.inputs, writer, chunks, executor,
                                                    factory, log)
                            writer.publish(manifest_fields(sk, seconds, config, ctx.info,
                                                           stage.input_files(config)))
                        except BaseException:
                            writer.abort()
                            raise
                        chunks.clear()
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
    graph = (graph if graph is not None else default_graph()).for_config(config)
    emit = on_event or (lambda kind, info: None)
    factory = progress if callable(progress) else progress_factory(bool(progress))
    all_keys = graph.keys(config)
    out: list[RerunResult] = []

    def log(message: str) -> None:
        emit("log", {"message": message})

    executor = Executor(jobs, backend, scheduler)
    with store.shared_lock(lambda m: emit("wait", {"message": m})), executor:
        for stage in graph.order(stages):
            sk = all_keys[stage.name]
            if not store.exists(stage.name, sk.key):
                out.append(RerunResult(stage.name, sk.key, "missing"))
                continue
            stored = store.open(stage.name, sk.key).files
            emit("start", {"stage": stage.name, "key": sk.key})
            writer = store.begin(stage.name, sk.key)
            scratch = ChunkArea(store.root / ".chunks" / f".rerun-{os.getpid()}" / stage.name)
            try:
                _execute(stage, sk.key, sk.parameters, config, store, sk.inputs, writer,
                         scratch, executor, factory, log)
                writer.close()
                fresh = {p.relative_to(writer.dir).as_posix(): sha256_file(p)
                         for p in writer.dir.rglob("*") if p.is_file()}
            finally:
                writer.abort()
                scratch.clear()
            diff = sorted(rel for rel in set(stored) | set(fresh)
                          if stored.get(rel, {}).get("sha256") != fresh.get(rel))
            out.append(RerunResult(stage.name, sk.key, "differs" if diff else "same", diff))
            emit("rerun", {"result": out[-1]})
    return out
