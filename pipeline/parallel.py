"""Run independent tasks in parallel: local processes (joblib/loky) or a Dask cluster.

Public API
----------
``map_tasks(func, tasks, jobs=1, backend="loky", scheduler=None, progress=None,
on_result=None) -> list``
    ``[func(t) for t in tasks]``, computed in parallel, returned in input order.
``Executor(jobs, backend, scheduler)``
    The same as a context manager that keeps its workers (and Dask cluster) between
    calls: ``with Executor(2, "dask") as ex: ex.map(func, tasks)``.
``progress_factory(enabled) -> ProgressFactory``
    ``factory(total=, desc=)`` gives a tqdm bar (or a silent stand-in) with ``update(n)``
    and ``close()``.

Results are identical whichever backend and however many jobs: each task runs once,
independently, and results are put back in input order. Tasks must therefore be pure
functions of their argument (seed random generators from the task, never from global
state). ``func`` must be importable by the workers (a module-level function).

With ``backend="dask"`` and no ``scheduler`` address, a ``distributed.LocalCluster`` of
``jobs`` single-threaded worker processes listening on 127.0.0.1 only is started for the
lifetime of the :class:`Executor`; with an address (``tcp://host:8786``) the tasks go to
that cluster's workers. Either way joblib talks to it through
``joblib.parallel_config(backend="dask")``.

More jobs than the cores this process may use (:func:`available_cores`) only makes the
workers compete for them: :class:`Executor` warns (:class:`JobsWarning`) and runs as asked.
Loky workers are started with SIGINT blocked, so a Ctrl-C reaches the parent alone (which
stops them) instead of interrupting a worker in its start-up and printing its traceback.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, Protocol

__all__ = ["BACKENDS", "BackendError", "Executor", "JobsWarning", "available_cores", "map_tasks",
           "progress_factory", "ProgressBar", "ProgressFactory"]

#: Names accepted for ``backend``.
BACKENDS = ("loky", "dask")

#: The scheduler's HTTP endpoint (health, metrics; no dashboard) on a free loopback port:
#: without it the scheduler takes port 8787 and warns when another cluster has it.
LOOPBACK_HTTP = {"dashboard": False, "dashboard_address": "127.0.0.1:0"}


class BackendError(ValueError):
    """The parallel backend cannot be used as asked (bad arguments, dask not installed)."""


class JobsWarning(UserWarning):
    """More parallel jobs were asked for than there are cores to run them."""


def available_cores() -> int:
    """Cores this process may run on: its affinity mask where the OS has one, else
    :func:`os.cpu_count`."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """Block SIGINT in this thread meanwhile; processes and threads started here inherit
    the mask (a Ctrl-C arriving meanwhile is delivered when the block ends)."""
    if not hasattr(signal, "pthread_sigmask") or \
            threading.current_thread() is not threading.main_thread():
        yield
        return
    from multiprocessing import resource_tracker

    # Started on the first spawn, the standard library's tracker unblocks SIGINT after
    # starting itself (instead of restoring the mask): it must be running before the block.
    resource_tracker.ensure_running()
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class ProgressBar(Protocol):
    """What a progress bar must offer."""

    def update(self, n: int = 1) -> Any: ...

    def close(self) -> Any: ...


class ProgressFactory(Protocol):
    """Makes a progress bar for ``total`` steps labelled ``desc``."""

    def __call__(self, total: int | None = None, desc: str = "") -> ProgressBar: ...


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def progress_factory(enabled: bool) -> ProgressFactory:
    """A factory of tqdm bars on stderr when ``enabled``, of silent stand-ins otherwise."""
    if not enabled:
        return lambda total=None, desc="": _Silent()

    from tqdm.auto import tqdm

    def make(total: int | None = None, desc: str = "") -> ProgressBar:
        return tqdm(total=total, desc=desc, leave=False, file=sys.stderr, dynamic_ncols=True)

    return make


class Executor:
    """Parallel map over independent tasks, keeping its workers between calls.

    Parameters
    ----------
    jobs : int
        Worker processes (loky), or workers of the local Dask cluster.
    backend : {"loky", "dask"}
    scheduler : str, optional
        Address of an existing Dask scheduler (``backend="dask"`` only).
    """

    def __init__(self, jobs: int = 1, backend: str = "loky",
                 scheduler: str | None = None) -> None:
        if backend not in BACKENDS:
            raise BackendError(f"backend must be one of {', '.join(BACKENDS)}, "
                               f"got {backend!r}")
        if not isinstance(jobs, int) or jobs < 1:
            raise BackendError(f"jobs must be a positive integer, got {jobs!r}")
        if scheduler is not None and backend != "dask":
            raise BackendError("a scheduler address (--scheduler) needs backend 'dask' "
                               "(--backend dask)")
        cores = available_cores()
        if scheduler is None and jobs > cores:
            warnings.warn(f"--jobs {jobs} is more than the {cores} cores this process may "
                          f"use: the extra workers only compete for them", JobsWarning,
                          stacklevel=2)
        self.jobs, self.backend, self.scheduler = jobs, backend, scheduler
        self._client: Any = None
        self._cluster: Any = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def client(self) -> Any:
        """The ``distributed.Client`` (dask backend; started on first use)."""
        if self._client is None:
            try:
                from distributed import Client, LocalCluster
            except ImportError:
                raise BackendError("backend 'dask' needs the optional dependency: "
                                   "pip install 'softrom[dask]'") from None
            if self.scheduler:
                self._client = Client(self.scheduler, set_as_default=False)
            else:
                # as loky does for its workers: the compiled kernels' threads share the
                # cores with the other workers (the results do not depend on their number)
                threads = str(max(1, (os.cpu_count() or 1) // self.jobs))
                self._cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1,
                                             processes=True, host="127.0.0.1",
                                             env={"NUMBA_NUM_THREADS": threads},
                                             dashboard_address=None,
                                             scheduler_kwargs=LOOPBACK_HTTP,
                                             silence_logs=logging.ERROR)
                self._client = Client(self._cluster, set_as_default=False)
        return self._client

    def close(self) -> None:
        """Shut the Dask client and local cluster down (no-op for loky)."""
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def map(self, func: Callable[[Any], Any], tasks: Iterable[Any], *,
            progress: ProgressFactory | None = None, desc: str = "",
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        """``[func(t) for t in tasks]`` in parallel, in input order.

        Parameters
        ----------
        func : callable
            Module-level function of one task.
        tasks : iterable
            The task arguments.
        progress : ProgressFactory, optional
            Shows one step per finished task.
        desc : str
            Label of the progress bar.
        on_result : callable, optional
            ``on_result(index, result)`` called in the parent process, in input order, as
            soon as each result (and all before it) is available, e.g. to publish a finished
            chunk before the others are done.

        Returns
        -------
        list
            One result per task, in input order.
        """
        import joblib  # not at import time: a run with nothing to build never needs it

        items: Sequence[Any] = list(tasks)
        bar = (progress or progress_factory(False))(total=len(items), desc=desc)
        results: list[Any] = []
        try:
            if self.backend == "dask":
                with self.client.as_current(), joblib.parallel_config(backend="dask"):
                    gen = joblib.Parallel(n_jobs=-1, return_as="generator")(
                        joblib.delayed(func)(t) for t in items)
                    results = self._collect(gen, bar, on_result)
            else:
                n_jobs = min(self.jobs, max(len(items), 1))
                # The call starts the workers (and loky's manager thread) and dispatches the
                # first tasks; the workers keep the blocked mask for good.
                with _sigint_blocked():
                    gen = joblib.Parallel(n_jobs=n_jobs, backend="loky",
                                          return_as="generator")(
                        joblib.delayed(func)(t) for t in items)
                results = self._collect(gen, bar, on_result)
        finally:
            bar.close()
        return results

    @staticmethod
    def _collect(gen: Iterable[Any], bar: ProgressBar,
                 on_result: Callable[[int, Any], None] | None) -> list[Any]:
        out = []
        for i, result in enumerate(gen):
            if on_result is not None:
                on_result(i, result)
            out.append(result)
            bar.update(1)
        return out


def map_tasks(func: Callable[[Any], Any], tasks: Iterable[Any], jobs: int = 1,
              backend: str = "loky", scheduler: str | None = None,
              progress: ProgressFactory | None = None, desc: str = "",
              on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
    """Run ``func`` over independent ``tasks`` in parallel; results in input order.

    See :meth:`Executor.map`; this starts and stops the workers around one call.
    """
    with Executor(jobs, backend, scheduler) as ex:
        return ex.map(func, tasks, progress=progress, desc=desc, on_result=on_result)
