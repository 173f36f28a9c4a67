"""The store object: one directory, and every operation on it by name.

:class:`Store` holds the root and the set of artifacts this object has verified; each
method is the operation of one concern module on that root (:mod:`.layout`,
:mod:`.manifests`, :mod:`.refs`, :mod:`.writers`, :mod:`.locks`, :mod:`.maintenance`),
where its details are documented.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from softrom.store import layout, locks, maintenance, manifests, refs, writers
from softrom.store.artifact import Artifact
from softrom.store.errors import CorruptArtifact, FileProblem

__all__ = ["Store"]


class Store:
    """An artifact store rooted at a directory (created on first write).

    Parameters
    ----------
    root : str or Path
        The store directory, e.g. ``artifacts``.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).expanduser().absolute()
        self._verified: set[tuple[str, str]] = set()

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # -- locations ---------------------------------------------------------------------
    def artifact_dir(self, stage: str, key: str) -> Path:
        """Directory of the artifact ``stage/key`` (whether or not it exists)."""
        return layout.artifact_dir(self.root, stage, key)

    def exists(self, stage: str, key: str) -> bool:
        """True when a complete artifact ``stage/key`` is in the store."""
        return layout.exists(self.root, stage, key)

    def artifacts(self, stage: str | None = None) -> Iterator[tuple[str, str]]:
        """Every complete artifact as ``(stage, key)``, sorted."""
        return layout.artifacts(self.root, stage)

    def incomplete(self) -> list[Path]:
        """Artifact directories without a manifest (damaged by hand: never by a crash)."""
        return layout.incomplete(self.root)

    def find(self, key: str) -> tuple[str, str]:
        """Find an artifact by full key, unique key prefix (>= 6 characters) or ``stage/key``.

        Raises
        ------
        ArtifactNotFound
            Nothing or more than one artifact matches.
        """
        return layout.find(self.root, key)

    def size(self, stage: str, key: str) -> int:
        """Bytes of the artifact's data files (from its manifest)."""
        return self.open(stage, key, verify=False).size

    # -- reading -----------------------------------------------------------------------
    def manifest(self, stage: str, key: str) -> dict[str, Any]:
        """The parsed manifest of a complete artifact (:func:`.manifests.read_manifest`).

        Raises
        ------
        ArtifactNotFound, CorruptArtifact
        """
        return manifests.read_manifest(self.root, stage, key)

    def open(self, stage: str, key: str, *, verify: bool = True) -> Artifact:
        """Open a complete artifact, re-hashing its files first.

        Parameters
        ----------
        stage, key : str
        verify : bool
            Check every file's size and sha256 against the manifest (once per
            :class:`Store` object). Only skip this for metadata-only use.

        Returns
        -------
        Artifact

        Raises
        ------
        ArtifactNotFound
            No complete artifact ``stage/key``.
        CorruptArtifact
            A file is missing, corrupted or unlisted; the message names it.
        """
        manifest = self.manifest(stage, key)
        art = Artifact(stage, key, self.artifact_dir(stage, key), manifest)
        if verify and (stage, key) not in self._verified:
            problems = art.verify()
            if problems:
                raise CorruptArtifact(problems)
            self._verified.add((stage, key))
        return art

    def closure(self, stage: str, key: str) -> dict[str, str]:
        """``{stage: key}`` of an artifact and, transitively, all its inputs.

        Ordered so that every artifact comes after its inputs.
        """
        return manifests.dependency_order(self.root, {stage: key})

    def resolve(self, ref_or_key: str) -> dict[str, str]:
        """``{stage: key}`` of a ref, or of an artifact (by key) and all its inputs.

        The result is ordered so that every artifact comes after its inputs, and checked
        for consistency (one key per stage) (:func:`.refs.resolve`).

        Parameters
        ----------
        ref_or_key : str
            A ref name (``"diamond"``), a key or unique key prefix, or ``"stage/key"``.

        Raises
        ------
        ArtifactNotFound
        """
        return refs.resolve(self.root, ref_or_key)

    # -- refs --------------------------------------------------------------------------
    def refs(self) -> list[str]:
        """Names of all refs."""
        return refs.list_refs(self.root)

    def read_ref(self, name: str) -> dict[str, Any]:
        """The parsed ref ``refs/<name>.json`` (keys ``stages``, ``config``, ``updated_at``)."""
        return refs.read_ref(self.root, name)

    def write_ref(self, name: str, stages: Mapping[str, str], **extra: Any) -> Path:
        """Point ref ``name`` at ``{stage: key}`` (atomic replace). Returns the ref path."""
        return refs.write_ref(self.root, name, stages, **extra)

    # -- writing -----------------------------------------------------------------------
    def begin(self, stage: str, key: str) -> writers.ArtifactWriter:
        """Start writing artifact ``stage/key`` in a temporary directory."""
        layout.check_artifact_name(stage, key)
        return writers.ArtifactWriter(self.root, stage, key)

    def chunk_area(self, stage: str, key: str) -> writers.ChunkArea:
        """The resumable chunk area of the (unfinished) artifact ``stage/key``."""
        return writers.ChunkArea(self.root / layout.CHUNKS / stage / key)

    def clean_tmp(self, stage: str, key: str) -> list[Path]:
        """Remove what crashed writers left of ``stage/key`` (:func:`.writers.clean_tmp`).

        Only call this while holding :meth:`key_lock` for the same artifact.
        """
        return writers.clean_tmp(self.root, stage, key)

    def writable(self) -> bool:
        """True when this process can create files in the store (:func:`.writers.writable`)."""
        return writers.writable(self.root)

    # -- locks -------------------------------------------------------------------------
    def shared_lock(self, on_wait: Callable[[str], None] | None = None) -> locks.Lock:
        """Lock held while running or reading; excludes only :meth:`exclusive_lock`.

        On a store this process cannot write to, an existing lock file is locked through
        a read-only descriptor, and without one no lock is taken (nor anything created).
        """
        return locks.shared_lock(self.root, on_wait)

    def reading(self) -> contextlib.AbstractContextManager[Any]:
        """The shared lock for a reader outside a run, so that ``gc`` waits for it.

        A store that does not exist cannot be collected: there this takes no lock and
        creates nothing; on a read-only store it behaves as :meth:`shared_lock`.
        """
        return locks.reading(self.root)

    def exclusive_lock(self, on_wait: Callable[[str], None] | None = None) -> locks.Lock:
        """Lock held by ``gc``: no run or reader is active meanwhile."""
        return locks.exclusive_lock(self.root, on_wait)

    def key_lock(self, stage: str, key: str,
                 on_wait: Callable[[str], None] | None = None) -> locks.Lock:
        """Lock serialising the computation of one artifact across processes."""
        return locks.key_lock(self.root, stage, key, on_wait)

    # -- maintenance -------------------------------------------------------------------
    def verify(self, artifacts: list[tuple[str, str]] | None = None) -> list[FileProblem]:
        """Re-hash data files of ``artifacts`` (default: all) (:func:`.maintenance.verify`)."""
        return maintenance.verify(self.root, artifacts)

    def check(self, stage: str, key: str) -> list[FileProblem]:
        """Quick damage check of one artifact: re-hash only files that look changed.

        What it can miss and what it reports: :func:`.maintenance.check`.
        """
        return maintenance.check(self.root, stage, key)

    @staticmethod
    def damaged(problems: list[FileProblem]) -> list[tuple[str, str]]:
        """The distinct artifacts ``(stage, key)`` that ``problems`` name, in order."""
        return maintenance.damaged(problems)

    def quarantine(self, stage: str, key: str) -> Path:
        """Move a (damaged) artifact into ``.damaged/`` (:func:`.maintenance.quarantine`).

        Returns the new location; ``stage/key`` is rebuilt by the next run. Callers hold
        :meth:`key_lock` for ``stage/key``.
        """
        target = maintenance.quarantine(self.root, stage, key)
        self._verified.discard((stage, key))
        return target

    def reachable(self) -> set[tuple[str, str]]:
        """Artifacts reached from any ref (through their inputs)."""
        return maintenance.reachable(self.root)

    def gc(self, dry_run: bool = False,
           on_wait: Callable[[str], None] | None = None) -> list[tuple[Path, int]]:
        """Remove artifacts no ref reaches, stale temporary directories and chunk areas.

        Also quarantined artifacts; ``dry_run`` only reports (shared lock, writes nothing).
        Returns the removed (or removable) directories and their sizes in bytes
        (:func:`.maintenance.gc`).
        """
        return maintenance.gc(self.root, dry_run, on_wait)
