"""Run Python code against a store mounted read-only (for tests of read-only stores).

Permission bits do not restrict root, so a store is made read-only for real: a subprocess
enters a private mount namespace (``unshare -m``) and bind-mounts the store directory
read-only onto itself (``mount --bind -o ro``), then runs the code. The mount exists only
inside that subprocess; the test process and the rest of the machine keep a writable store.
Where this is not possible (no ``unshare``/``mount``, or not allowed to create a mount
namespace) the calling test is skipped.

Usage (from ``tests/store`` the module is importable as ``readonly``; another test folder
adds this folder to ``sys.path`` first, e.g. in its ``conftest.py``)::

    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "store"))
    from readonly import run_read_only

    def test_loader_reads_a_read_only_store(tmp_path):
        ...  # build a store in tmp_path / "store"
        result = run_read_only(tmp_path / "store", "from softrom.store import Store; ...")
        assert result.returncode == 0, result.stderr

The code runs with the test's Python interpreter (``sys.executable``), so the installed
``softrom`` package is importable; its stdout and stderr are captured as text.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path

import pytest

__all__ = ["run_read_only", "read_only_mount_problem"]

#: Shell script run by ``unshare -m sh -c``: $1 = directory, $2 = python, $3 = code.
_SCRIPT = ('mount --bind -o ro "$1" "$1" || { echo "$0: mount failed" >&2; exit 97; }\n'
           'shift\nexec "$1" -c "$2"')
#: ``$0`` of that script, so that its own failure is told from the code's.
_ARGV0 = "readonly-mount"
#: Exit status of the script when the bind mount failed.
_MOUNT_FAILED = 97


@functools.lru_cache(maxsize=1)
def read_only_mount_problem() -> str | None:
    """Why read-only bind mounts in a private mount namespace do not work here, or None.

    Tried once per process on a scratch directory: the mount must succeed and creating a
    file under it must then fail.
    """
    for tool in ("unshare", "mount"):
        if shutil.which(tool) is None:
            return f"{tool} not found on PATH"
    with tempfile.TemporaryDirectory() as scratch:
        probe = os.path.join(scratch, "probe")
        try:
            out = subprocess.run(
                ["unshare", "-m", "sh", "-c",
                 'mount --bind -o ro "$1" "$1" || exit 97; touch "$1/probe" 2>/dev/null '
                 '&& exit 98; exit 0', "sh", scratch],
                capture_output=True, text=True, timeout=30, check=False)
        except (OSError, subprocess.SubprocessError) as exc:
            return f"unshare failed: {exc}"
        if out.returncode == 98 or os.path.exists(probe):
            return "the bind mount was not read-only"
        if out.returncode != 0:
            return f"unshare -m + mount --bind -o ro failed: {out.stderr.strip()}"
    return None


def run_read_only(store: Path, code: str, *, env: Mapping[str, str] | None = None,
                  timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run ``python -c code`` in a subprocess that sees ``store`` mounted read-only.

    Parameters
    ----------
    store : Path
        An existing directory (usually the store root); it and everything under it are
        read-only for the subprocess (writes fail with EROFS).
    code : str
        Python source to run; e.g. print JSON on stdout for the test to check.
    env : Mapping, optional
        Environment of the subprocess (default: this process's).
    timeout : float
        Seconds before the subprocess is killed (raises ``subprocess.TimeoutExpired``).

    Returns
    -------
    subprocess.CompletedProcess
        With text ``stdout``/``stderr`` and the code's exit status.

    Notes
    -----
    Skips the calling test (``pytest.skip``) when a read-only mount cannot be made here
    (see :func:`read_only_mount_problem`).
    """
    problem = read_only_mount_problem()
    if problem is not None:
        pytest.skip(f"needs unshare -m and mount (root in a private mount namespace): "
                    f"{problem}")
    store = Path(store).resolve()
    if not store.is_dir():
        raise FileNotFoundError(f"{store}: not a directory")
    result = subprocess.run(
        ["unshare", "-m", "sh", "-c", _SCRIPT, _ARGV0, str(store), sys.executable, code],
        capture_output=True, text=True, timeout=timeout, check=False,
        env=dict(env) if env is not None else None)
    if result.returncode == _MOUNT_FAILED and f"{_ARGV0}: mount failed" in result.stderr:
        pytest.skip(f"needs unshare -m and mount (root in a private mount namespace): "
                    f"mounting {store} read-only failed: {result.stderr.strip()}")
    return result
