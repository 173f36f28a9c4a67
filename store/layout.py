"""Where things are in a store: artifact directories, keys and names, what is complete.

::

    <store>/<stage>/<key>/manifest.json    what produced the artifact + digests of its files
    <store>/<stage>/<key>/data.h5          HDF5 (h5py), and/or
    <store>/<stage>/<key>/data.zarr/       Zarr v3 (chunked, compressed; large arrays)
    <store>/refs/<name>.json               {"stages": {stage: key, ...}, ...}
    <store>/<stage>/.tmp-<key>-...         an artifact being written (never read)
    <store>/.chunks/<stage>/<key>/*.npz    finished chunks of unfinished work (resumable)
    <store>/.damaged/<stage>/<key>-<time>/ quarantined damaged artifacts (garbage for gc)
    <store>/.lock, <store>/.locks/...      advisory locks (fcntl)

An artifact is *complete* exactly when ``<stage>/<key>/manifest.json`` exists.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

from softrom.store.errors import ArtifactNotFound

__all__ = ["CHUNKS", "DAMAGED", "KEY_RE", "MANIFEST", "NAME_RE", "REFS", "artifact_dir",
           "artifacts", "check_artifact_name", "data_files", "dir_size", "exists", "find",
           "incomplete", "ref_path", "stage_folders"]

MANIFEST = "manifest.json"
#: Folder of the refs in the store root.
REFS = "refs"
#: Folder of the quarantined artifacts in the store root.
DAMAGED = ".damaged"
#: Folder of the resumable chunk areas in the store root.
CHUNKS = ".chunks"
#: A cache key: 64 lowercase hex digits (a SHA-256).
KEY_RE = re.compile(r"^[0-9a-f]{64}$")
#: A stage, ref or chunk name.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def check_artifact_name(stage: str, key: str) -> None:
    """Refuse a stage name or key that could point outside ``<store>/<stage>/<key>``."""
    if not NAME_RE.match(stage) or not KEY_RE.match(key):
        raise ValueError(f"bad artifact name {stage}/{key}")


def artifact_dir(root: Path, stage: str, key: str) -> Path:
    """Directory of the artifact ``stage/key`` (whether or not it exists)."""
    return root / stage / key


def ref_path(root: Path, name: str) -> Path:
    """File of the ref ``name`` (whether or not it exists)."""
    return root / REFS / f"{name}.json"


def exists(root: Path, stage: str, key: str) -> bool:
    """True when a complete artifact ``stage/key`` is in the store."""
    return (artifact_dir(root, stage, key) / MANIFEST).is_file()


def stage_folders(root: Path) -> list[Path]:
    """The stage folders of the store (not refs nor the hidden areas), sorted by name."""
    return sorted(p for p in root.iterdir()
                  if p.is_dir() and not p.name.startswith(".") and p.name != REFS)


def artifacts(root: Path, stage: str | None = None) -> Iterator[tuple[str, str]]:
    """Every complete artifact as ``(stage, key)``, sorted."""
    if not root.is_dir():
        return
    stages = [stage] if stage else [p.name for p in stage_folders(root)]
    for s in stages:
        folder = root / s
        if not folder.is_dir():
            continue
        for d in sorted(folder.iterdir()):
            if KEY_RE.match(d.name) and (d / MANIFEST).is_file():
                yield s, d.name


def incomplete(root: Path) -> list[Path]:
    """Artifact directories without a manifest (damaged by hand: never by a crash)."""
    if not root.is_dir():
        return []
    return sorted(d for folder in stage_folders(root) for d in folder.iterdir()
                  if KEY_RE.match(d.name) and d.is_dir() and not (d / MANIFEST).exists())


def find(root: Path, key: str) -> tuple[str, str]:
    """Find an artifact by full key, unique key prefix (>= 6 characters) or ``stage/key``.

    Raises
    ------
    ArtifactNotFound
        Nothing or more than one artifact matches.
    """
    stage = None
    if "/" in key:
        stage, _, key = key.partition("/")
    if len(key) < 6 or not re.fullmatch(r"[0-9a-f]+", key):
        raise ArtifactNotFound(f"{key!r} is not a ref in {root / REFS} nor an "
                               f"artifact key (hex, at least 6 characters)")
    matches = [(s, k) for s, k in artifacts(root, stage) if k.startswith(key)]
    if not matches:
        raise ArtifactNotFound(f"no artifact with key {key} in {root}")
    if len(matches) > 1:
        listing = ", ".join(f"{s}/{k[:12]}" for s, k in matches)
        raise ArtifactNotFound(f"key prefix {key} is ambiguous: {listing}")
    return matches[0]


def data_files(folder: Path) -> list[Path]:
    """Every regular file under ``folder`` except the manifest, sorted by relative path."""
    files = [p for p in folder.rglob("*") if p.is_file() and p.relative_to(folder).as_posix()
             != MANIFEST]
    return sorted(files, key=lambda p: p.relative_to(folder).as_posix())


def dir_size(path: Path) -> int:
    """Bytes of a file, or of every file under a directory."""
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
