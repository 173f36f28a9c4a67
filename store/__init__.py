"""The artifact store: versioned, content-addressed stage results on disk.

Layout
------
::

    <store>/<stage>/<key>/manifest.json    what produced the artifact + digests of its files
    <store>/<stage>/<key>/data.h5          HDF5 (h5py), and/or
    <store>/<stage>/<key>/data.zarr/       Zarr v3 (chunked, compressed; large arrays)
    <store>/refs/<name>.json               {"stages": {stage: key, ...}, ...}
    <store>/<stage>/.tmp-<key>-...         an artifact being written (never read)
    <store>/.chunks/<stage>/<key>/*.npz    finished chunks of unfinished work (resumable)
    <store>/.damaged/<stage>/<key>-<time>/ quarantined damaged artifacts (garbage for gc)
    <store>/.lock, <store>/.locks/...      advisory locks (fcntl)

An artifact is *complete* exactly when ``<stage>/<key>/manifest.json`` exists: it is built
in a temporary sibling directory, every file is fsync'ed, the manifest is written last and
the directory is renamed into place (atomic on POSIX), so a crash leaves at most a
``.tmp-*`` directory that nobody reads.

Reading (no CLI needed)
-----------------------
>>> store = Store("artifacts")
>>> keys = store.resolve("diamond")            # ref name, key, key prefix or "stage/key"
>>> art = store.open("pod", keys["pod"])       # verifies every file's sha256 first
>>> with art.h5() as f:                        # plain h5py.File, read-only
...     basis = f["basis"][...]
>>> art.manifest["parameters"]

``Store.open`` raises :class:`CorruptArtifact` (naming the file) if any digest or size
differs from the manifest, and :class:`ArtifactNotFound` if there is no complete artifact.

Writing (used by :mod:`softrom.pipeline.graph`)
-----------------------------------------------
``Store.begin(stage, key) -> ArtifactWriter``; write with ``writer.write(name, data,
units=, description=)`` (HDF5, ``track_times=False`` so equal inputs give byte-identical
files) or ``writer.write_zarr(...)`` / ``writer.create_zarr_array(...)``; then
``writer.publish(manifest_fields) -> Artifact`` or ``writer.abort()``.

Concurrency
-----------
``Store.shared_lock()`` is held by runs and reruns and ``Store.reading()`` by readers
outside a run (the runtime's loader), ``Store.exclusive_lock()`` by ``gc``;
``Store.key_lock(stage, key)`` serialises the computation of one artifact, so two concurrent
runs compute it once and the second finds it cached. Locks are ``flock`` locks, released by
the kernel when a process dies.

Maintenance
-----------
``Store.verify() -> list[FileProblem]`` re-hashes every data file against its manifest;
``Store.check(stage, key)`` is the quick version (re-hashes only files whose size or mtime
differs from the manifest); ``Store.damaged(problems)`` names the damaged artifacts and
``Store.quarantine(stage, key)`` moves one out of the way (into ``.damaged/``), so that it
is rebuilt; ``Store.gc(dry_run=False) -> list[tuple[Path, int]]`` removes artifacts that
no ref reaches (plus stale temporary directories, chunk areas and quarantined artifacts).

Modules
-------
One concern each, each a set of functions of the store's root: :mod:`.layout` (paths, keys,
what is complete), :mod:`.manifests` (manifests, digests, the input graph),
:mod:`.artifact` (reading one artifact), :mod:`.writers` (datasets, atomic publish, chunk
areas), :mod:`.locks`, :mod:`.refs`, :mod:`.maintenance` (verify, quarantine, gc), and
:mod:`.store`, the :class:`Store` object that calls them; :mod:`.errors` the exceptions.
This package only re-exports their public API.

Read-only stores
----------------
Everything that only reads (``resolve``, ``open``, ``verify``, ``check``, ``refs``,
``manifest``, ``reading()``, ``shared_lock()``, ``gc(dry_run=True)``) works on a store this
process cannot write to (read-only mount or no permission) and creates nothing there;
``Store.writable()`` tells whether it can write.
"""

from __future__ import annotations

from softrom.store.artifact import Artifact
from softrom.store.errors import ArtifactNotFound, CorruptArtifact, FileProblem, StoreError
from softrom.store.manifests import MANIFEST_SCHEMA_VERSION, git_commit, git_dirty, sha256_file
from softrom.store.refs import REF_SCHEMA_VERSION
from softrom.store.store import Store
from softrom.store.writers import ArtifactWriter, ChunkArea, write_dataset

__all__ = [
    "MANIFEST_SCHEMA_VERSION", "REF_SCHEMA_VERSION", "Store", "Artifact", "ArtifactWriter",
    "ChunkArea", "FileProblem", "StoreError", "ArtifactNotFound", "CorruptArtifact",
    "sha256_file", "write_dataset", "git_commit", "git_dirty",
]
