"""Manifests and digests: what an artifact's ``manifest.json`` says, and checking files by it.

A manifest records what produced an artifact (code digest, parameters, inputs, package
version, git commit, ...) and, under ``files``, the ``sha256``, ``size`` and ``mtime_ns`` of
every data file. Its ``inputs`` (``{stage: key}``) link artifacts into a dependency graph.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
import stat
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from softrom.store.errors import ArtifactNotFound, CorruptArtifact, FileProblem, StoreError
from softrom.store.layout import MANIFEST, artifact_dir, data_files

__all__ = ["MANIFEST_SCHEMA_VERSION", "dependency_order", "file_problems", "git_commit",
           "git_dirty", "read_manifest", "sha256_file"]

#: Version of the manifest format; readers refuse manifests with a newer one.
MANIFEST_SCHEMA_VERSION = 1


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            digest.update(chunk)
    return digest.hexdigest()


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """Commit of the checkout the package runs from, or None (not a git checkout)."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and re.fullmatch(r"[0-9a-f]{40}", commit) else None


@functools.lru_cache(maxsize=1)
def git_dirty() -> bool | None:
    """True when tracked files of the checkout differ from its commit; None if unknown."""
    if git_commit() is None:
        return None
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                             cwd=here, capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(out.stdout.strip()) if out.returncode == 0 else None


def read_manifest(root: Path, stage: str, key: str) -> dict[str, Any]:
    """The parsed manifest of the complete artifact ``stage/key`` of the store at ``root``.

    Raises
    ------
    ArtifactNotFound
        There is no manifest.
    CorruptArtifact
        It is unreadable, lacks a well-formed ``files`` table, or describes another artifact.
    StoreError
        Its schema version is newer than this softrom understands.
    """
    path = artifact_dir(root, stage, key) / MANIFEST
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ArtifactNotFound(f"no artifact {stage}/{key} in {root}") from None
    try:
        manifest = json.loads(text)
        files = manifest["files"]
        version = int(manifest["schema_version"])
        if not isinstance(files, dict):
            raise TypeError("files is not a table")
        for rel, info in files.items():
            if not (isinstance(info, dict) and isinstance(info.get("sha256"), str)
                    and isinstance(info.get("size"), int)
                    and isinstance(info.get("mtime_ns", 0), int)):
                raise TypeError(f"bad entry for {rel}: {info!r}")
    except (ValueError, KeyError, TypeError) as exc:
        raise CorruptArtifact([FileProblem(path, "manifest", f"unreadable: {exc}", stage,
                                           key)]) from None
    if version > MANIFEST_SCHEMA_VERSION:
        raise StoreError(f"{path}: manifest schema version {version} is newer than this "
                         f"softrom understands ({MANIFEST_SCHEMA_VERSION}); upgrade softrom")
    if manifest.get("stage") != stage or manifest.get("key") != key:
        raise CorruptArtifact([FileProblem(path, "manifest",
                                           f"describes {manifest.get('stage')}/"
                                           f"{manifest.get('key')}, not {stage}/{key}",
                                           stage, key)])
    return manifest


def file_problems(folder: Path, files: Mapping[str, Mapping[str, Any]], stage: str, key: str,
                  *, quick: bool) -> list[FileProblem]:
    """Compare the data files under ``folder`` with a manifest's ``files`` table.

    Parameters
    ----------
    folder : Path
        The artifact directory.
    files : Mapping
        ``{relative path: {"sha256", "size", "mtime_ns" (optional)}}`` from the manifest.
    stage, key : str
        The artifact (named in every problem).
    quick : bool
        Re-hash only files whose size or ``mtime_ns`` differs from the manifest (or whose
        entry has no ``mtime_ns``); otherwise re-hash every file.

    Returns
    -------
    list[FileProblem]
        Corrupted, missing and unexpected (unlisted) files; empty when intact.
    """
    problems = []

    def problem(path: Path, kind: str, detail: str = "") -> None:
        problems.append(FileProblem(path, kind, detail, stage, key))

    for rel, info in files.items():
        path = folder / rel
        try:
            st = path.stat()
        except OSError:
            st = None
        if st is None or not stat.S_ISREG(st.st_mode):
            problem(path, "missing")
            continue
        if st.st_size != int(info["size"]):
            problem(path, "corrupted", f"size {st.st_size} bytes, manifest says "
                                       f"{info['size']}")
            continue
        if quick and info.get("mtime_ns") is not None \
                and st.st_mtime_ns == int(info["mtime_ns"]):
            continue
        digest = sha256_file(path)
        if digest != info["sha256"]:
            problem(path, "corrupted", f"sha256 {digest[:12]}…, manifest says "
                                       f"{info['sha256'][:12]}…")
    listed = set(files)
    for path in data_files(folder):
        if path.relative_to(folder).as_posix() not in listed:
            problem(path, "unexpected", "not listed in the manifest")
    return problems


def dependency_order(root: Path, roots: Mapping[str, str]) -> dict[str, str]:
    """``{stage: key}`` of ``roots`` and, transitively, all their inputs (from the manifests).

    Ordered so that every artifact comes after its inputs (ties by stage name).

    Raises
    ------
    StoreError
        A stage appears with two keys (inconsistent inputs).
    ArtifactNotFound, CorruptArtifact
        An artifact or one of its inputs is missing or has an unreadable manifest.
    """
    found: dict[str, str] = {}
    inputs: dict[str, dict[str, str]] = {}
    todo = list(roots.items())
    while todo:
        s, k = todo.pop()
        if s in found:
            if found[s] != k:
                raise StoreError(f"inconsistent inputs: stage {s} appears with keys "
                                 f"{found[s][:12]} and {k[:12]}")
            continue
        found[s] = k
        inputs[s] = dict(read_manifest(root, s, k).get("inputs", {}))
        todo.extend(inputs[s].items())
    out: dict[str, str] = {}

    def visit(s: str) -> None:
        if s not in out:
            for dep in sorted(inputs[s]):
                visit(dep)
            out[s] = found[s]

    for s in sorted(found):
        visit(s)
    return out
