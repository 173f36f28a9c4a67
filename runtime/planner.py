"""The planner process: plans made beside the feedback, in a process of their own.

A :class:`Planner` starts ``python -m softrom.runtime.planner`` and talks to it over a
socket pair (length-prefixed pickled messages, sent so that a peer gone raises
``BrokenPipeError`` rather than a ``SIGPIPE`` some library may have left fatal). The worker
builds its own copy of the controller from a *recipe* (a picklable callable, e.g.
:func:`functools.partial` of a function that loads the model from the store): a live
controller, its solver's state included, is never pickled. From then on the worker answers
each :class:`~softrom.runtime.controller.PlanRequest` with the plan its copy's
``make_plan`` makes, or with what it raised.

The worker runs below the feedback process (nicer, never with a real-time policy it was
given): the feedback path and a simulated robot on the same cores never wait for a core a
plan holds. It runs in a session of its own, so a Ctrl-C at the terminal reaches only the
feedback process, which shuts the worker down after sending the safe inputs; a worker whose
feedback process is gone (killed) sees its end of the socket closed and exits.

Messages, feedback process to worker: the interpreter's ``sys.path`` (so the recipe's
module imports as in the feedback process), the recipe, then ``(generation, request)``
per plan and ``None`` to stop. Worker to feedback process: ``("ready", "")`` or
``("failed", message)`` once the controller is built, then ``(generation, result,
seconds)`` per plan, ``result`` the ``(plan, record)`` pair or the message of the exception
raised.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import signal
import socket
import struct
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["Planner", "PlannerError", "core_split", "on_cores", "single_core", "timed_plan"]

#: How long (s) a new worker may take to import softrom and build its controller.
START_S = 300.0
#: How long (s) a worker asked to stop may take before it is killed.
STOP_S = 5.0
#: The worker's niceness above the feedback process's: when both want a core, the
#: feedback (and a simulated robot on the same machine) gets it first; a plan may be late.
NICENESS = 10


class PlannerError(RuntimeError):
    """The planner process cannot be started or its controller not built."""


class _Channel:
    """Pickled messages over a stream socket, each prefixed by its length (8 bytes)."""

    _LENGTH = struct.Struct("!Q")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._poller = select.poll()
        self._poller.register(sock, select.POLLIN)

    @property
    def closed(self) -> bool:
        return self.sock.fileno() < 0

    def send(self, obj: Any) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self.sock.sendall(self._LENGTH.pack(len(data)) + data, socket.MSG_NOSIGNAL)

    def _exactly(self, n: int) -> bytearray:
        buf = bytearray(n)
        view, got = memoryview(buf), 0
        while got < n:
            k = self.sock.recv_into(view[got:])
            if k == 0:
                raise EOFError("the other end closed the socket")
            got += k
        return buf

    def recv(self) -> Any:
        (n,) = self._LENGTH.unpack(self._exactly(self._LENGTH.size))
        return pickle.loads(self._exactly(n))

    def poll(self, timeout: float) -> bool:
        """Whether a message (or the end of the stream) can be read within ``timeout`` s."""
        return bool(self._poller.poll(int(timeout * 1000)))

    def close(self) -> None:
        self.sock.close()


@contextlib.contextmanager
def single_core() -> Iterator[None]:
    """Context in which the process computes on one thread: every BLAS (threadpoolctl) and
    numba's parallel loops (the FEM's kernels, whose results do not depend on it).

    The feedback process, the planner and a simulated robot share the machine's cores:
    a second thread of one of them waits at its loops' barriers for a core another holds
    (numba's OpenMP workers spin there), and on a loaded machine makes that process several
    times slower instead of faster. The thread count is the calling thread's; it is restored
    after.
    """
    import numba
    from softrom.fem._blas import single_threaded

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with single_threaded():
            yield
    finally:
        numba.set_num_threads(before)


def core_split() -> tuple[frozenset[int], frozenset[int]]:
    """The core the feedback path keeps to itself and the cores left to the rest (the
    planner, the robot's own program): the last of the cores the calling thread may run on,
    and the others; with one core (or where the platform cannot tell), the same cores twice.

    A feedback thread that shares its core with a plan or a simulated robot answers after
    whatever holds the core, from caches the other evicted; on a core of its own (its
    ZeroMQ I/O thread beside it, which runs only while the feedback thread waits) it
    answers at once.
    """
    if not hasattr(os, "sched_getaffinity"):
        return frozenset(), frozenset()
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        return frozenset(cores), frozenset(cores)
    return frozenset(cores[-1:]), frozenset(cores[:-1])


@contextlib.contextmanager
def on_cores(cores: frozenset[int]) -> Iterator[None]:
    """Context in which the calling thread, and the threads it starts, run on ``cores``
    only (:func:`core_split`); restored after. Nothing changes for an empty set."""
    if not cores or not hasattr(os, "sched_setaffinity"):
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cores)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def timed_plan(controller: Any, req: Any) -> tuple[Any, float]:
    """``controller.make_plan(req)`` (or the exception it raised) and its wall time (s)."""
    start = time.perf_counter()
    try:
        result: Any = controller.make_plan(req)
    except Exception as exc:   # the feedback goes on with the previous plan
        result = exc
    return result, time.perf_counter() - start


class Planner:
    """A worker process making the plans of a controller, the newest request only.

    A request made while the worker is busy waits, and is replaced by a newer one; a result
    comes back with the generation it was asked in, so a plan asked for before
    :meth:`forget` (a reset) is dropped.

    Parameters
    ----------
    recipe : callable() -> controller
        Picklable; builds, in the worker, the controller whose ``make_plan`` is called (a
        copy of the one the feedback runs).

    Raises
    ------
    PlannerError
        The recipe does not pickle, or the worker failed to build the controller (the
        message says why) or did not answer within :data:`START_S`.
    """

    def __init__(self, recipe: Callable[[], Any]) -> None:
        try:
            pickle.dumps(recipe)
        except Exception as exc:
            raise PlannerError(f"the planner's recipe does not pickle, so no worker process "
                               f"can build the controller: {exc}") from None
        mine, theirs = socket.socketpair()
        self._conn = _Channel(mine)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "softrom.runtime.planner", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, start_new_session=True)
        finally:
            theirs.close()
        # The worker starts single-threaded: the threads its libraries start later inherit.
        rest = core_split()[1]
        if rest:            # empty where the platform cannot tell
            with contextlib.suppress(OSError):
                os.sched_setaffinity(self._proc.pid, rest)
        self.busy = False
        self.generation = 0
        self._pending: Any = None
        self._dead = ""
        try:
            self._conn.send(list(sys.path))
            self._conn.send(recipe)
            if not self._conn.poll(START_S):
                raise PlannerError(f"the planner process did not start within {START_S:g} s")
            status, message = self._conn.recv()
        except (EOFError, OSError) as exc:
            self.close()
            raise PlannerError(f"the planner process ended while starting (exit code "
                               f"{self._proc.poll()}): {exc}") from None
        except PlannerError:
            self.close()
            raise
        if status != "ready":
            self.close()
            raise PlannerError(f"the planner process could not build the controller: "
                               f"{message}")

    @property
    def pid(self) -> int:
        """The worker's process id."""
        return self._proc.pid

    def fileno(self) -> int:
        """The socket's file descriptor: readable when a result (or the worker's end) is
        there."""
        return self._conn.sock.fileno()

    @property
    def alive(self) -> bool:
        """Whether the worker still answers (it has not exited nor closed its end)."""
        return not self._dead and self._proc.poll() is None

    def _send(self, generation: int, req: Any) -> None:
        try:
            self._conn.send((generation, req))
            self.busy = True
        except OSError as exc:
            self._dead = f"the planner process is gone ({exc})"

    def submit(self, req: Any) -> None:
        """Ask for the plan of ``req``: now if the worker is idle, else once it is."""
        if self._dead:
            return
        if self.busy:
            self._pending = req
        else:
            self._send(self.generation, req)

    def take(self) -> list[tuple[Any, float]]:
        """The results finished since the last call, oldest first: ((plan, record) or the
        message of the exception raised, seconds). Never waits."""
        out = []
        try:
            while not self._dead and self._conn.poll(0):
                generation, result, seconds = self._conn.recv()
                self.busy = False
                if generation == self.generation:
                    out.append((result, seconds))
        except (EOFError, OSError):
            self._dead = "the planner process stopped"
        if not self.busy and self._pending is not None:
            req, self._pending = self._pending, None
            self._send(self.generation, req)
        return out

    def forget(self) -> None:
        """Drop the waiting request and every result still to come."""
        self.generation += 1
        self._pending = None

    def close(self) -> None:
        """Stop the worker and wait for it to end (killed if it does not within
        :data:`STOP_S`)."""
        if self._conn.closed:
            return
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._conn.close()
        try:
            self._proc.wait(STOP_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _serve(conn: _Channel) -> None:
    """The worker's loop: build the controller, then answer plan requests until told to
    stop or the feedback process is gone."""
    sys.path[:] = conn.recv()
    try:
        with warnings.catch_warnings():
            # The feedback process built the same controller and reported its warnings.
            warnings.simplefilter("ignore")
            controller = conn.recv()()
    except Exception as exc:
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", ""))
    # The feedback process has the other core: a plan never takes a second thread.
    with single_core():
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            if msg is None:
                return
            generation, req = msg
            result, seconds = timed_plan(controller, req)
            if isinstance(result, Exception):
                result = f"{type(result).__name__}: {result}"
            try:
                conn.send((generation, result, seconds))
            except OSError:
                return


def _yield_the_cpu() -> None:
    """Run below the feedback process: a real-time policy it was given is not passed on,
    and the worker is :data:`NICENESS` nicer."""
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) in (os.SCHED_FIFO,
                                                                        os.SCHED_RR):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.nice(NICENESS)


def main(argv: list[str]) -> None:
    """``python -m softrom.runtime.planner FD``: the worker on the socket ``FD``."""
    # The feedback process decides when the worker ends (it sends the safe inputs first).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _yield_the_cpu()
    conn = _Channel(socket.socket(fileno=int(argv[0])))
    try:
        _serve(conn)
    finally:
        conn.close()


if __name__ == "__main__":
    main(sys.argv[1:])
