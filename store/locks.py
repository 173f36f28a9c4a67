"""Advisory ``flock`` locks of a store, released by the kernel when a process dies.

The store lock ``<store>/.lock`` is held shared by runs and readers and exclusively by
``gc``; a key lock ``<store>/.locks/<stage>/<key>.lock`` serialises the computation of one
artifact, so two concurrent runs compute it once and the second finds it cached.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["Lock", "exclusive_lock", "key_lock", "reading", "shared_lock"]

#: errno values of an ``open``/``mkdir`` refused because the store is not writable.
_NOT_WRITABLE = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


class Lock:
    """An ``flock`` lock on a file (created, with its folder, if needed).

    Parameters
    ----------
    path : Path
        The lock file.
    mode : int
        ``fcntl.LOCK_SH`` or ``fcntl.LOCK_EX``.
    on_wait : callable, optional
        Called with a message before blocking on a lock another process holds.
    what : str
        What the lock protects (for that message).
    optional : bool
        For locks of readers: when the lock file cannot be created or opened for writing
        because the store is not writable (EROFS, EACCES, EPERM), open an existing lock
        file read-only (``flock`` needs no write access), and if there is none take no
        lock at all (``fd`` stays None): a store nobody can write here cannot be
        collected by this process either. Creates nothing in that case.
    """

    def __init__(self, path: Path, mode: int, on_wait: Callable[[str], None] | None,
                 what: str, optional: bool = False) -> None:
        self.path, self.mode, self.on_wait, self.what = path, mode, on_wait, what
        self.optional = optional
        self.fd: int | None = None

    def _open(self) -> int | None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if not self.optional or exc.errno not in _NOT_WRITABLE:
                raise
        try:
            return os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return None

    def __enter__(self) -> Lock:
        self.fd = self._open()
        if self.fd is None:
            return self
        try:
            fcntl.flock(self.fd, self.mode | fcntl.LOCK_NB)
        except BlockingIOError:
            if self.on_wait is not None:
                self.on_wait(f"waiting for {self.what} ({self.path})")
            fcntl.flock(self.fd, self.mode)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


def shared_lock(root: Path, on_wait: Callable[[str], None] | None = None) -> Lock:
    """Lock held while running or reading; excludes only :func:`exclusive_lock`.

    On a store this process cannot write to, an existing lock file is locked through a
    read-only descriptor, and without one no lock is taken (nor anything created): nobody
    who could collect the store meanwhile could then be running here.
    """
    return Lock(root / ".lock", fcntl.LOCK_SH, on_wait, "the store lock", optional=True)


def reading(root: Path) -> contextlib.AbstractContextManager[Any]:
    """The shared lock for a reader outside a run, so that ``gc`` waits for it.

    A store that does not exist cannot be collected: there this takes no lock and creates
    nothing; on a read-only store it behaves as :func:`shared_lock`.
    """
    if not root.is_dir():
        return contextlib.nullcontext()
    return shared_lock(root)


def exclusive_lock(root: Path, on_wait: Callable[[str], None] | None = None) -> Lock:
    """Lock held by ``gc``: no run or reader is active meanwhile."""
    return Lock(root / ".lock", fcntl.LOCK_EX, on_wait, "exclusive store lock")


def key_lock(root: Path, stage: str, key: str,
             on_wait: Callable[[str], None] | None = None) -> Lock:
    """Lock serialising the computation of one artifact across processes."""
    return Lock(root / ".locks" / stage / f"{key}.lock", fcntl.LOCK_EX, on_wait,
                f"another process computing {stage}/{key[:12]}")
