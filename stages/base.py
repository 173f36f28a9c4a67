"""What a stage is: its declaration (:class:`Stage`) and what its run function gets
(:class:`StageContext`).

A stage module declares, next to its pure functions, one ``STAGE = Stage(...)``::

    TABLE = {"tolerance": Float(5e-5, gt=0, lt=1, unit="1", help="discarded energy")}
    OUTPUTS = CONTRACTS["pod"]          # what the artifact holds: softrom.core.artifacts

    def run(ctx: StageContext) -> None:
        z = ctx.inputs["simulate"].zarr()
        U = pod(velocity_increments(z, "pod"), ctx.params["pod"]["tolerance"])  # streamed
        ctx.write("basis", U, units="1")   # checked against OUTPUTS; description from it

    STAGE = Stage("pod", run, inputs=("simulate",), table=TABLE, outputs=OUTPUTS,
                  uses=("robot",))

The stage's parameters are its own table ``[pod]`` plus what ``uses`` names from other
tables (``"robot"`` is the robot's digest: geometry, material and actuators, not file
paths); they, the input artifacts' keys and the digest of the stage module's code (and of
every softrom module it imports) make its cache key. What it writes is its ``outputs``
contract: writing an undeclared dataset, or one of the wrong rank or units, fails at once,
and :meth:`StageContext.check_outputs` (run before the artifact is published) fails if a
declared dataset or attribute was not written.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from softrom.core.artifacts import ArtifactContract, ContractError
from softrom.core.schema import Table
from softrom.store import Artifact, ArtifactWriter, ChunkArea, StoreError

__all__ = ["Stage", "StageContext", "Check"]

#: A check across keys: ``check(tables) -> None | "key.path: problem"``.
Check = Callable[[Mapping[str, Mapping[str, Any]]], "str | None"]


@dataclass(frozen=True)
class Stage:
    """One step of the offline pipeline.

    Attributes
    ----------
    name : str
        Stage name: its folder in the store and its config table ``[name]``.
    run : callable
        ``run(ctx: StageContext) -> None``; writes the artifact through ``ctx``.
    inputs : tuple of str
        Names of the stages whose artifacts it reads.
    table : Table
        The stage's config table ``{key: Field}`` (may be empty).
    uses : tuple of str
        Other config values that are parameters of the stage: ``"robot"`` (the robot's
        digest), a table name (``"discretize"``) or one key (``"control.feedback_dt"``).
    checks : tuple of Check
        Checks across keys, run when a config is loaded.
    summary : callable, optional
        ``summary(artifact) -> str``: a one-line description for ``softrom status``.
    description : str
        What the stage computes (for listings).
    outputs : ArtifactContract, optional
        What its artifact holds; a stage without one cannot write.
    """

    name: str
    run: Callable[[StageContext], None]
    inputs: tuple[str, ...] = ()
    table: Table = field(default_factory=dict)
    uses: tuple[str, ...] = ()
    checks: tuple[Check, ...] = ()
    summary: Callable[[Artifact], str] | None = None
    description: str = ""
    outputs: ArtifactContract | None = None

    def __post_init__(self) -> None:
        if self.outputs is not None and self.outputs.stage != self.name:
            raise ValueError(f"stage {self.name!r}: its outputs are the contract of "
                             f"{self.outputs.stage!r}")

    def parameters(self, config: Any) -> dict[str, Any]:
        """This stage's parameters under ``config`` (``{table: {key: value}}``).

        Parameters
        ----------
        config
            A validated config (``.tables``, ``.robot``).
        """
        values: dict[str, Any] = {}
        if self.table:
            values[self.name] = dict(config.tables[self.name])
        for use in self.uses:
            if use == "robot":
                values["robot"] = {"digest": config.robot.digest}
                continue
            table, _, key = use.partition(".")
            if key:
                values.setdefault(table, {})[key] = config.tables[table][key]
            else:
                values[table] = dict(config.tables[table])
        return values

    def input_files(self, config: Any) -> dict[str, str]:
        """Files the stage reads besides its input artifacts, ``{name: sha256}``, for its
        manifest (``input_files``); none unless a stage reads files itself."""
        return {}


class StageContext:
    """Everything a stage's run function may use.

    Attributes
    ----------
    stage : Stage
    key : str
        The cache key of the artifact being built.
    config
        The validated config (``ctx.config.robot`` is the robot).
    params : dict
        The stage's parameters (as hashed into the key): ``{table: {key: value}}``.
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
    """

    def __init__(self, stage: Stage, key: str, config: Any, params: dict[str, Any],
                 inputs: dict[str, Artifact], output: ArtifactWriter, chunks: ChunkArea,
                 executor: Any, progress: Callable[..., Any],
                 log: Callable[[str], None]) -> None:
        self.stage, self.key, self.config, self.params = stage, key, config, params
        self.inputs, self.output, self.chunks = inputs, output, chunks
        self.attrs = output.attrs
        self.info: dict[str, Any] = {}
        self._executor, self._progress, self._log = executor, progress, log

    @property
    def jobs(self) -> int:
        """Worker processes offered to the stage."""
        return int(self._executor.jobs)

    def log(self, message: str) -> None:
        """Report progress text (shown by the CLI unless quiet)."""
        self._log(f"{self.stage.name}: {message}")

    def h5(self) -> Any:
        """The output ``data.h5`` as an open, writable :class:`h5py.File`."""
        return self.output.h5()

    @property
    def contract(self) -> ArtifactContract:
        """The stage's artifact contract (raises :class:`ContractError` if it has none)."""
        if self.stage.outputs is None:
            raise ContractError(f"stage {self.stage.name!r} declares no outputs: pass "
                                f"outputs=ArtifactContract(...) to its Stage")
        return self.stage.outputs

    def write(self, name: str, data: Any, *, units: str,
              attrs: Mapping[str, Any] | None = None, compress: bool = False) -> Any:
        """Write the declared HDF5 dataset ``name`` (its description is the declared one).

        Raises
        ------
        ContractError
            If ``name`` is not declared, or ``data`` or ``units`` disagree with the
            declaration.
        """
        array = np.asarray(data)
        ds = self.contract.check(name, array.shape, units, "data.h5")
        return self.output.write(name, array, units=units,
                                 description=ds.description_for(name, units), attrs=attrs,
                                 compress=compress)

    def write_zarr(self, name: str, data: Any, *, units: str,
                   attrs: Mapping[str, Any] | None = None) -> Any:
        """Write the declared Zarr v3 array ``name`` (see :meth:`write`)."""
        array = np.asarray(data)
        ds = self.contract.check(name, array.shape, units, "data.zarr")
        return self.output.write_zarr(name, array, units=units,
                                      description=ds.description_for(name, units), attrs=attrs)

    def create_zarr_array(self, name: str, shape: tuple[int, ...], dtype: Any, *,
                          chunks: tuple[int, ...], units: str,
                          attrs: Mapping[str, Any] | None = None, filters: Any = None,
                          compressors: Any = None) -> Any:
        """Create the declared Zarr v3 array ``name``, empty and chunked, to fill piece by
        piece.

        ``filters`` and ``compressors`` are lossless Zarr v3 codecs (default: zstd level 3).
        """
        ds = self.contract.check(name, tuple(shape), units, "data.zarr")
        return self.output.create_zarr_array(name, shape, dtype, chunks=chunks, units=units,
                                             description=ds.description_for(name, units),
                                             attrs=attrs, filters=filters,
                                             compressors=compressors)

    def check_outputs(self) -> None:
        """Check that the artifact holds every dataset and attribute its contract declares.

        Raises
        ------
        ContractError
            Naming the stage and everything missing.
        """
        contract = self.contract
        datasets: list[str] = []
        attrs: dict[str, set[str]] = {"": set(self.attrs)}
        if contract.file == "data.h5":
            root = self.h5()
            attrs[""] |= set(root.attrs)

            def visit(path: str, node: Any) -> None:
                if hasattr(node, "keys"):
                    attrs[path] = set(node.attrs)
                else:
                    datasets.append(path)
            root.visititems(visit)
        else:
            for path, node in self.output.zarr().members(max_depth=None):
                if hasattr(node, "shape"):
                    datasets.append(path)
                else:
                    attrs[path] = set(node.attrs)
        missing = contract.missing(datasets, attrs)
        if missing:
            raise ContractError(f"{self.stage.name}: the artifact lacks what its contract "
                                f"declares: {', '.join(missing)}")

    def progress(self, total: int | None = None, desc: str = "") -> Any:
        """A progress bar (``update(n)``, ``close()``); silent unless the run shows progress."""
        return self._progress(total=total, desc=desc or self.stage.name)

    def map(self, func: Callable[[Any], Any], tasks: Iterable[Any], *, desc: str = "",
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        """Run independent tasks with the run's jobs and backend; results in input order."""
        return self._executor.map(func, tasks, progress=self._progress,
                                  desc=desc or self.stage.name, on_result=on_result)

    def map_chunks(self, func: Callable[[Any], Mapping[str, Any]], tasks: Sequence[Any],
                   names: Sequence[str], on_chunk: Callable[[int, dict[str, np.ndarray]], None],
                   *, desc: str = "") -> int:
        """Like :meth:`map` for chunked work that survives a crash.

        Chunks finished by an earlier, interrupted run are read back instead of recomputed;
        every new chunk is saved in :attr:`chunks` as soon as it is done.

        Parameters
        ----------
        func : callable
            ``func(task) -> {name: array}``, module-level (runs in a worker).
        tasks : sequence
            One task per chunk.
        names : sequence of str
            A stable name per chunk (e.g. ``"pod-00003"``).
        on_chunk : callable
            ``on_chunk(i, arrays)`` for every chunk, in the parent process: the finished
            ones first, then each new one as it arrives.
        desc : str
            Progress bar label.

        Returns
        -------
        int
            The number of chunks computed in this run.
        """
        if len(tasks) != len(names) or len(set(names)) != len(names):
            raise ValueError("map_chunks needs one distinct name per task")
        done = []
        for i, name in enumerate(names):
            if self.chunks.has(name):
                try:
                    arrays = self.chunks.load(name)
                except StoreError as exc:
                    self.log(f"{exc}; recomputing it")
                    self.chunks.discard(name)
                    continue
                on_chunk(i, arrays)
                done.append(i)
        if done:
            self.log(f"resuming: {len(done)} of {len(tasks)} chunks already done")
        finished = set(done)
        pending = [i for i in range(len(tasks)) if i not in finished]

        def collect(j: int, name: str) -> None:
            on_chunk(pending[j], self.chunks.load(name))

        # The worker saves its chunk itself: only names travel back, and no result is held
        # in memory longer than ``on_chunk`` needs it.
        self.map(_chunk_worker, [(func, self.chunks.path, names[i], tasks[i]) for i in pending],
                 desc=desc, on_result=collect)
        return len(pending)


def _chunk_worker(job: tuple[Callable[[Any], Mapping[str, Any]], Any, str, Any]) -> str:
    func, path, name, task = job
    ChunkArea(path).save(name, func(task))
    return name
