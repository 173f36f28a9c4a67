"""Options shared by every ``softrom`` command that works on a config and a store, and the
way every command reports: errors (:func:`handle_errors`), warnings
(:func:`install_warning_format`), sizes (:func:`human_size`).

Exit codes: :data:`EXIT_OK` 0, :data:`EXIT_FAILURE` 1 (something failed: a stage, a damaged
artifact, a missing ref), :data:`EXIT_USAGE` 2 (the command was asked something it cannot
do as given: a bad option or config, a key prefix too short, a read-only store that must be
written), :data:`EXIT_INTERRUPTED` 130 (Ctrl-C; like a shell's 128 + SIGINT).
"""

from __future__ import annotations

import functools
import os
import platform
import shlex
import sys
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

#: Exit codes of every softrom command.
EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """A command cannot do what it was asked as given (exit 2); the message says why."""


def human_size(n: int) -> str:
    """Bytes as text with a binary unit, e.g. ``"1.5 MiB"``."""
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} GiB"


def _warned_from_softrom() -> bool:
    """Whether the code that issued the warning being shown is softrom's (the first frame
    outside :mod:`warnings` and this module; for a warning raised in C, such as numpy's,
    the Python code that called it)."""
    frame = sys._getframe(1)
    while frame is not None and frame.f_globals.get("__name__") in ("warnings", __name__):
        frame = frame.f_back
    name = frame.f_globals.get("__name__", "") if frame is not None else ""
    return name == "softrom" or name.startswith("softrom.")


#: Warning lines printed by this process (each is printed once).
_PRINTED: set[str] = set()


def print_warning(message: str) -> None:
    """Print ``warning: <message>`` on stderr as one line, unless this process printed the
    same line before (for warnings a command caught and reports itself)."""
    text = " ".join(str(message).split())
    if text not in _PRINTED:
        _PRINTED.add(text)
        click.echo(f"warning: {text}", err=True)


def install_warning_format(show_foreign: bool | None = None) -> None:
    """Print every warning as one line ``warning: <message>`` on stderr, each distinct
    message once per process.

    Parameters
    ----------
    show_foreign : bool, optional
        Also show warnings that other packages (matplotlib, numba, zarr, ...) issue, with
        their category and source location. Default: only when Python was asked for
        warnings (``PYTHONWARNINGS`` or ``-W``), whose filters then apply as given.
    """
    if show_foreign is None:
        show_foreign = bool(sys.warnoptions)
    if not sys.warnoptions:
        # Every softrom warning reaches the printer (which keeps one of each message),
        # whatever the module it is attributed to.
        warnings.simplefilter("default")

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: Any = None, line: str | None = None) -> None:
        if _warned_from_softrom():
            print_warning(str(message))
        elif show_foreign:
            print_warning(f"{message} ({category.__name__}, {filename}:{lineno})")

    warnings.showwarning = show


@dataclass(frozen=True)
class Options:
    """What the common options of a command resolved to."""

    config: str
    mesh: Path | None
    store: Path
    jobs: int
    backend: str
    scheduler: str | None
    json: bool
    quiet: bool

    @property
    def progress(self) -> bool:
        """Show progress bars: not asked to be quiet and writing to a terminal."""
        return not self.quiet and not self.json and sys.stderr.isatty()


def common_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Add ``--config --mesh --store --jobs --backend --scheduler --json --quiet``.

    The wrapped command receives one keyword argument ``opts`` (:class:`Options`).
    """

    @click.option("--config", "config", default="diamond", show_default=True,
                  help="Built-in config name (e.g. diamond, diamond-paper) or a TOML path.")
    @click.option("--mesh", type=click.Path(path_type=Path), default=None,
                  help="Mesh file for configs that need one (overrides robot.mesh).")
    @click.option("--store", type=click.Path(path_type=Path), default=Path("artifacts"),
                  show_default=True, help="Artifact store directory.")
    @click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
                  help="Parallel worker processes.")
    @click.option("--backend", type=click.Choice(["loky", "dask"]), default="loky",
                  show_default=True, help="Parallel backend for independent tasks.")
    @click.option("--scheduler", default=None,
                  help="Dask scheduler address (with --backend dask); default: a local cluster.")
    @click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
    @click.option("--quiet", is_flag=True, help="No progress bars.")
    @functools.wraps(func)
    def wrapper(*args: Any, config: str, mesh: Path | None, store: Path, jobs: int,
                backend: str, scheduler: str | None, as_json: bool, quiet: bool,
                **kwargs: Any) -> Any:
        opts = Options(config=config, mesh=mesh, store=store, jobs=jobs, backend=backend,
                       scheduler=scheduler, json=as_json, quiet=quiet)
        return func(*args, opts=opts, **kwargs)

    return wrapper


def current_graph() -> Any:
    """The stage graph of the running command: ``main(obj={"graph": graph})`` if given
    (tests and experiments run other stage definitions that way), else the registry's."""
    ctx = click.get_current_context(silent=True)
    obj = ctx.find_object(dict) if ctx is not None else None
    if obj and obj.get("graph") is not None:
        return obj["graph"]
    from softrom.pipeline.graph import default_graph

    return default_graph()


def _command_line() -> str:
    """The running command as a shell line: the command path plus every option the user
    set (defaults omitted, so it re-runs the same measurement)."""
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return shlex.join(["softrom", *sys.argv[1:]])
    names, c = [], ctx
    while c.parent is not None:          # the root's name depends on how it was started
        names.append(c.info_name)
        c = c.parent
    words = ["softrom", *reversed(names)]
    for param in ctx.command.params:
        source = ctx.get_parameter_source(param.name)
        if source in (None, click.core.ParameterSource.DEFAULT) or not param.opts:
            continue
        value = ctx.params.get(param.name)
        if getattr(param, "is_flag", False):
            if value:
                words.append(param.opts[-1])
            continue
        words += [param.opts[-1], str(value)]
    return shlex.join(words)


def bench_provenance() -> dict[str, Any]:
    """What every ``softrom bench`` report starts with: the command that produced it and the
    machine it ran on (a figure means nothing without both)."""
    return {"command": _command_line(),
            "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or
                        platform.machine(), "python": platform.python_version()}}


def _fail(message: str, code: int) -> None:
    click.echo(f"error: {message}", err=True)
    raise SystemExit(code)


def handle_errors(func: Callable[..., Any]) -> Callable[..., Any]:
    """Turn softrom's errors into a message on stderr and the right exit code."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from softrom.pipeline.config import ConfigError
        from softrom.pipeline.graph import GraphError, ReadOnlyStore, StageFailed
        from softrom.pipeline.parallel import BackendError
        from softrom.store import StoreError

        try:
            return func(*args, **kwargs)
        except (ConfigError, BackendError) as exc:
            _fail(str(exc), EXIT_USAGE)
        except GraphError as exc:
            _fail(str(exc), EXIT_USAGE)
        except StageFailed as exc:
            if os.environ.get("SOFTROM_TRACEBACK"):
                traceback.print_exception(exc.cause, file=sys.stderr)
            hint = "" if os.environ.get("SOFTROM_TRACEBACK") else \
                " (set SOFTROM_TRACEBACK=1 for the traceback)"
            _fail(f"{exc}{hint}", EXIT_FAILURE)
        except (UsageError, ReadOnlyStore) as exc:
            _fail(str(exc), EXIT_USAGE)
        except StoreError as exc:
            _fail(str(exc), EXIT_FAILURE)
        except KeyboardInterrupt:
            # Finished chunks and stages are on disk already; the workers are gone with
            # the executor. One line, not a traceback.
            click.echo("interrupted; finished segments are kept", err=True)
            raise SystemExit(EXIT_INTERRUPTED) from None
        except OSError as exc:  # e.g. an unwritable store or a full disk
            _fail(f"{exc.filename or ''}: {exc.strerror or exc}".lstrip(": "), EXIT_FAILURE)

    return wrapper
