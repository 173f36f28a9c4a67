"""Keeping a store sound: verify files against manifests, quarantine damage, collect garbage.

``verify`` re-hashes every data file; ``check`` is the quick version (re-hashes only files
whose size or mtime differs from the manifest); ``damaged`` names the damaged artifacts and
``quarantine`` moves one out of the way (into ``.damaged/``) so that it is rebuilt; ``gc``
removes artifacts no ref reaches, stale temporary directories, chunk areas and quarantined
artifacts.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from softrom.store.artifact import Artifact
from softrom.store.errors import ArtifactNotFound, CorruptArtifact, FileProblem, StoreError
from softrom.store.layout import (
    CHUNKS,
    DAMAGED,
    MANIFEST,
    REFS,
    artifact_dir,
    artifacts,
    check_artifact_name,
    dir_size,
    incomplete,
    ref_path,
    stage_folders,
)
from softrom.store.locks import exclusive_lock, shared_lock
from softrom.store.manifests import read_manifest
from softrom.store.refs import list_refs, read_ref
from softrom.store.writers import fsync_path

__all__ = ["check", "damaged", "dangling_refs", "gc", "quarantine", "reachable", "verify"]


def _utc_stamp() -> str:
    """The current UTC time as ``20261215T203011Z``."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")


def verify(root: Path, selection: list[tuple[str, str]] | None = None) -> list[FileProblem]:
    """Re-hash data files of the artifacts ``selection`` (default: all) against their manifests.

    Returns
    -------
    list[FileProblem]
        Corrupted, missing and unexpected files and unreadable manifests, by path and
        artifact (``stage``, ``key``); when checking the whole store also artifact
        directories without manifest, unreadable refs and artifacts a ref names but the
        store lacks.
    """
    problems: list[FileProblem] = []
    if selection is None:
        selection = list(artifacts(root))
        problems.extend(FileProblem(d / MANIFEST, "missing", "artifact directory without "
                                                            "manifest", d.parent.name, d.name)
                        for d in incomplete(root))
        problems.extend(dangling_refs(root))
    for stage, key in selection:
        try:
            manifest = read_manifest(root, stage, key)
        except CorruptArtifact as exc:
            problems.extend(exc.problems)
            continue
        except ArtifactNotFound:
            problems.append(FileProblem(artifact_dir(root, stage, key) / MANIFEST,
                                        "missing", "", stage, key))
            continue
        problems.extend(Artifact(stage, key, artifact_dir(root, stage, key), manifest).verify())
    return problems


def check(root: Path, stage: str, key: str) -> list[FileProblem]:
    """Quick damage check of one artifact: re-hash only files that look changed.

    Every listed file is stat'ed; only those whose size or ``mtime_ns`` differs from the
    manifest (or whose manifest entry has no ``mtime_ns``, as in manifests of older
    versions) are re-hashed. Missing listed files and unlisted files are reported as by
    :func:`verify`.

    This finds what writers did to the files (a write changes the mtime) at the cost of a
    few ``stat`` calls, but it trusts the mtime: a change that keeps the size and the mtime
    (the mtime restored with ``os.utime``, bit rot on the medium, a write within the same
    timestamp tick as the publish on a coarse-clock file system) goes unnoticed.
    :func:`verify` (and :meth:`Store.open`) re-hash everything and catch those.

    Parameters
    ----------
    root : Path
        The store directory.
    stage, key : str
        The artifact.

    Returns
    -------
    list[FileProblem]
        Problems naming ``stage`` and ``key``; empty when the artifact looks intact. An
        unreadable manifest is a ``"manifest"`` problem and a directory without manifest a
        ``"missing"`` one (neither raises).

    Raises
    ------
    ArtifactNotFound
        There is no directory ``stage/key`` at all.
    StoreError
        The manifest has a newer schema version than this softrom understands.
    """
    folder = artifact_dir(root, stage, key)
    try:
        manifest = read_manifest(root, stage, key)
    except CorruptArtifact as exc:
        return exc.problems
    except ArtifactNotFound:
        if not folder.is_dir():
            raise
        return [FileProblem(folder / MANIFEST, "missing",
                            "artifact directory without manifest", stage, key)]
    return Artifact(stage, key, folder, manifest).check()


def damaged(problems: list[FileProblem]) -> list[tuple[str, str]]:
    """The distinct artifacts ``(stage, key)`` that ``problems`` name, in order.

    Problems that belong to no artifact in the store (unreadable refs, artifacts a ref
    names but the store lacks) are left out.
    """
    seen: dict[tuple[str, str], None] = {}
    for p in problems:
        if p.stage is not None and p.key is not None:
            seen.setdefault((p.stage, p.key), None)
    return list(seen)


def quarantine(root: Path, stage: str, key: str) -> Path:
    """Move a (damaged) artifact directory out of the store, into ``.damaged/``.

    The directory is renamed atomically to
    ``<store>/.damaged/<stage>/<key>-<UTC time, e.g. 20261215T203011Z>`` (with ``-1``,
    ``-2``, ... appended if that is taken), so ``stage/key`` no longer exists and is rebuilt
    by the next run; :func:`gc` removes quarantined directories. Callers hold the key lock
    of ``stage/key`` (:meth:`Store.key_lock`).

    Parameters
    ----------
    root : Path
        The store directory.
    stage, key : str
        The artifact (complete, or a directory without manifest).

    Returns
    -------
    Path
        The new location of the directory.

    Raises
    ------
    ArtifactNotFound
        There is no directory ``stage/key``.
    """
    check_artifact_name(stage, key)
    source = artifact_dir(root, stage, key)
    if not source.is_dir():
        raise ArtifactNotFound(f"no artifact {stage}/{key} in {root}")
    area = root / DAMAGED
    folder = area / stage
    created = not folder.is_dir()
    folder.mkdir(parents=True, exist_ok=True)
    base = f"{key}-{_utc_stamp()}"
    n = 0
    while True:
        target = folder / (f"{base}-{n}" if n else base)
        if not target.exists():
            try:
                os.rename(source, target)
                break
            except FileNotFoundError:
                raise ArtifactNotFound(f"no artifact {stage}/{key} in {root}") from None
            except OSError as exc:
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
        n += 1
    fsync_path(source.parent, directory=True)
    fsync_path(folder, directory=True)
    if created:
        fsync_path(area, directory=True)
        fsync_path(root, directory=True)
    return target


def dangling_refs(root: Path) -> list[FileProblem]:
    """Unreadable refs (``"manifest"`` problems) and artifacts refs name but the store lacks."""
    problems = []
    for name in list_refs(root):
        path = ref_path(root, name)
        try:
            stages = read_ref(root, name)["stages"]
        except StoreError as exc:
            problems.append(FileProblem(path, "manifest", str(exc)))
            continue
        for s, k in stages.items():
            target = artifact_dir(root, s, k)
            if not (target / MANIFEST).exists() and not target.is_dir():
                problems.append(FileProblem(target, "missing", f"artifact referenced by {path}"))
    return problems


def reachable(root: Path) -> set[tuple[str, str]]:
    """Artifacts reached from any ref (through their inputs)."""
    keep: set[tuple[str, str]] = set()
    for name in list_refs(root):
        try:
            stages = read_ref(root, name)["stages"]
        except StoreError:
            continue
        todo = list(stages.items())
        while todo:
            s, k = todo.pop()
            if (s, k) in keep:
                continue
            keep.add((s, k))
            with contextlib.suppress(StoreError):
                todo.extend(read_manifest(root, s, k).get("inputs", {}).items())
    return keep


def gc(root: Path, dry_run: bool = False,
       on_wait: Callable[[str], None] | None = None) -> list[tuple[Path, int]]:
    """Remove artifacts no ref reaches, stale temporary directories and chunk areas.

    Quarantined artifacts (``.damaged/``, see :func:`quarantine`) are removed too.

    Parameters
    ----------
    root : Path
        The store directory.
    dry_run : bool
        Only report what would be removed. This takes the shared lock instead of the
        exclusive one and writes nothing, so it works on read-only stores and beside running
        builds (whose temporary directories it then lists too).
    on_wait : callable, optional
        Called with a message if another process holds the store.

    Returns
    -------
    list of (Path, int)
        Removed (or removable) directories and their sizes in bytes.
    """
    if not root.is_dir():
        return []
    lock = shared_lock(root, on_wait) if dry_run else exclusive_lock(root, on_wait)
    with lock:
        keep = reachable(root)
        doomed: list[Path] = [artifact_dir(root, s, k) for s, k in artifacts(root)
                              if (s, k) not in keep]
        for folder in stage_folders(root):
            doomed.extend(sorted(folder.glob(".tmp-*")))
        areas = [root / CHUNKS, root / DAMAGED]
        for area in areas:
            if area.is_dir():
                doomed.extend(sorted(d for stage in area.iterdir() if stage.is_dir()
                                     for d in stage.iterdir()))
        removed = [(d, dir_size(d)) for d in doomed]
        if not dry_run:
            for d, _ in removed:
                shutil.rmtree(d, ignore_errors=True)
            # Empty stage folders (of artifacts, chunk areas and quarantine) go too.
            nested = [f for area in areas if area.is_dir() for f in area.iterdir()]
            for folder in [*nested, *root.iterdir()]:
                if (folder.is_dir() and folder.name not in (REFS, ".locks")
                        and not any(folder.iterdir())):
                    folder.rmdir()
            with contextlib.suppress(OSError):
                shutil.rmtree(root / ".locks")
        return removed
