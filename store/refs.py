"""Refs: named pointers ``refs/<name>.json`` at a set of artifacts, and resolving names.

A ref is ``{"schema_version": 1, "name", "stages": {stage: key}, "updated_at", ...}`` plus
what the writer adds (the pipeline: ``config``, ``config_digest``); it keeps its artifacts
and their inputs from ``gc``.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from softrom.store.errors import ArtifactNotFound, StoreError
from softrom.store.layout import NAME_RE, REFS, exists, find, ref_path
from softrom.store.manifests import dependency_order
from softrom.store.writers import write_json_atomic

__all__ = ["REF_SCHEMA_VERSION", "list_refs", "read_ref", "resolve", "write_ref"]

#: Version of the ref file format.
REF_SCHEMA_VERSION = 1


def list_refs(root: Path) -> list[str]:
    """Names of all refs of the store at ``root``, sorted."""
    folder = root / REFS
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.json") if not p.name.startswith("."))


def read_ref(root: Path, name: str) -> dict[str, Any]:
    """The parsed ref ``refs/<name>.json`` (keys ``stages``, ``config``, ``updated_at``).

    Raises
    ------
    ArtifactNotFound
        There is no such ref.
    StoreError
        It is unreadable or has no ``stages`` table.
    """
    path = ref_path(root, name)
    try:
        ref = json.loads(path.read_text(encoding="utf-8"))
        stages = ref["stages"]
        if not isinstance(stages, dict):
            raise TypeError("stages is not a table")
    except FileNotFoundError:
        raise ArtifactNotFound(f"no ref {name!r} in {root / REFS}") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise StoreError(f"{path}: unreadable ref ({exc})") from None
    return ref


def write_ref(root: Path, name: str, stages: Mapping[str, str], **extra: Any) -> Path:
    """Point ref ``name`` at ``{stage: key}`` (atomic replace). Returns the ref path.

    Raises
    ------
    ValueError
        ``name`` is not a valid ref name.
    ArtifactNotFound
        One of the artifacts is not in the store.
    """
    if not NAME_RE.match(name):
        raise ValueError(f"ref name {name!r}: use letters, digits, '_', '.', '-'")
    for s, k in stages.items():
        if not exists(root, s, k):
            raise ArtifactNotFound(f"ref {name}: no artifact {s}/{k}")
    path = ref_path(root, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    write_json_atomic(path, {"schema_version": REF_SCHEMA_VERSION, "name": name,
                             "stages": dict(sorted(stages.items())), "updated_at": now,
                             **extra})
    return path


def resolve(root: Path, ref_or_key: str) -> dict[str, str]:
    """``{stage: key}`` of a ref, or of an artifact (by key) and all its inputs.

    The result is ordered so that every artifact comes after its inputs, and checked for
    consistency (one key per stage).

    Parameters
    ----------
    root : Path
        The store directory.
    ref_or_key : str
        A ref name (``"diamond"``), a key or unique key prefix, or ``"stage/key"``.

    Raises
    ------
    ArtifactNotFound
    """
    if NAME_RE.match(ref_or_key) and ref_path(root, ref_or_key).is_file():
        return dependency_order(root, read_ref(root, ref_or_key)["stages"])
    try:
        stage, key = find(root, ref_or_key)
        return dependency_order(root, {stage: key})
    except ArtifactNotFound as exc:
        refs = ", ".join(list_refs(root)) or "none"
        raise ArtifactNotFound(f"{exc} (refs: {refs})") from None
