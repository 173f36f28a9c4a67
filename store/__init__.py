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

Read-only stores
----------------
Everything that only reads (``resolve``, ``open``, ``verify``, ``check``, ``refs``,
``manifest``, ``reading()``, ``shared_lock()``, ``gc(dry_run=True)``) works on a store this
process cannot write to (read-only mount or no permission) and creates nothing there;
``Store.writable()`` tells whether it can write.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import functools
import hashlib
import json
import os
import re
import shutil
import stat
import subprocess
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "MANIFEST_SCHEMA_VERSION", "REF_SCHEMA_VERSION", "Store", "Artifact", "ArtifactWriter",
    "ChunkArea", "FileProblem", "StoreError", "ArtifactNotFound", "CorruptArtifact",
    "sha256_file", "write_dataset", "git_commit", "git_dirty",
]

#: Version of the manifest format; readers refuse manifests with a newer one.
MANIFEST_SCHEMA_VERSION = 1
#: Version of the ref file format.
REF_SCHEMA_VERSION = 1

MANIFEST = "manifest.json"
_KEY_RE = re.compile(r"^[0-9a-f]{64}$")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
DAMAGED = ".damaged"
#: errno values of an ``open``/``mkdir`` refused because the store is not writable.
_NOT_WRITABLE = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


class StoreError(RuntimeError):
    """A problem with the artifact store (message names the path)."""


class ArtifactNotFound(StoreError, KeyError):
    """No complete artifact (or ref) matches what was asked for."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class CorruptArtifact(StoreError):
    """An artifact whose files do not match its manifest.

    Attributes
    ----------
    problems : list[FileProblem]
        Every corrupted, missing or unreadable file, by path.
    """

    def __init__(self, problems: list[FileProblem]) -> None:
        self.problems = problems
        super().__init__("corrupted artifact: " + "; ".join(str(p) for p in problems))


@dataclass(frozen=True)
class FileProblem:
    """A file that does not match its manifest.

    Attributes
    ----------
    path : Path
        The file (or the manifest).
    kind : str
        ``"corrupted"`` (digest or size differs), ``"missing"``, ``"unexpected"`` (a file
        not listed in the manifest) or ``"manifest"`` (unreadable manifest).
    detail : str
        Expected vs found values.
    stage, key : str or None
        The artifact the file belongs to, when it belongs to one that is in the store
        (None for problems of refs, and for artifacts a ref names but the store lacks).
        Group problems by artifact with :meth:`Store.damaged`.
    """

    path: Path
    kind: str
    detail: str = ""
    stage: str | None = None
    key: str | None = None

    def __str__(self) -> str:
        return f"{self.kind}: {self.path}" + (f" ({self.detail})" if self.detail else "")


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def _fsync_path(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_path(path.parent, directory=True)


def _data_files(root: Path) -> list[Path]:
    """Every regular file under ``root`` except the manifest, sorted by relative path."""
    files = [p for p in root.rglob("*") if p.is_file() and p.relative_to(root).as_posix()
             != MANIFEST]
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def _utc_stamp() -> str:
    """The current UTC time as ``20261215T203011Z``."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")


def _dir_size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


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


def write_dataset(group: Any, name: str, data: Any, *, units: str, description: str,
                  attrs: Mapping[str, Any] | None = None, compress: bool = False) -> Any:
    """Write one array with its ``units`` and ``description`` attributes.

    Works on an :class:`h5py.Group` (dataset created with ``track_times=False`` so the file
    bytes depend on the data only) and on a :class:`zarr.Group` (Zarr v3 array, zstd).

    Parameters
    ----------
    group : h5py.Group or zarr.Group
        Parent group; ``name`` may contain ``/`` to create intermediate groups.
    name : str
        Dataset name.
    data : array_like
        The values.
    units : str
        Physical units, e.g. ``"mm"``, ``"mN"``, ``"1"`` for dimensionless.
    description : str
        Meaning of the dataset, including its shape, e.g. ``"POD basis (3N, r)"``.
    attrs : Mapping, optional
        More attributes.
    compress : bool
        HDF5 only: gzip + shuffle filter (chunked). Zarr arrays are always compressed.

    Returns
    -------
    h5py.Dataset or zarr.Array
    """
    if not units or not description:
        raise ValueError(f"dataset {name!r}: units and description are required")
    array = np.asarray(data)
    if _is_zarr(group):
        import zarr

        parent = group
        *parents, leaf = name.split("/")
        for p in parents:
            parent = parent.require_group(p)
        out = parent.create_array(leaf, shape=array.shape, dtype=array.dtype,
                                  compressors=zarr.codecs.ZstdCodec(level=3))
        out[...] = array
    else:
        kwargs: dict[str, Any] = {}
        if compress and array.size > 1:
            kwargs = {"compression": "gzip", "compression_opts": 4, "shuffle": True,
                      "chunks": True}
        out = group.create_dataset(name, data=array, track_times=False, **kwargs)
    out.attrs["units"] = units
    out.attrs["description"] = description
    for k, v in (attrs or {}).items():
        out.attrs[k] = v
    return out


def _is_zarr(group: Any) -> bool:
    return type(group).__module__.startswith("zarr")


class Artifact:
    """A complete artifact in the store (read-only).

    Attributes
    ----------
    stage, key : str
        Which stage produced it and its cache key.
    path : Path
        Its directory.
    manifest : dict
        The parsed ``manifest.json``.
    """

    def __init__(self, stage: str, key: str, path: Path, manifest: dict[str, Any]) -> None:
        self.stage, self.key, self.path, self.manifest = stage, key, path, manifest

    def __repr__(self) -> str:
        return f"Artifact({self.stage}/{self.key[:12]})"

    @property
    def files(self) -> dict[str, dict[str, Any]]:
        """``{relative path: {"sha256": ..., "size": ..., "mtime_ns": ...}}`` of every data file.

        ``mtime_ns`` (the file's modification time when it was published) is missing in
        manifests written by older versions.
        """
        return self.manifest["files"]

    @property
    def size(self) -> int:
        """Total size of the data files in bytes."""
        return sum(int(f["size"]) for f in self.files.values())

    @property
    def inputs(self) -> dict[str, str]:
        """``{stage: key}`` of the input artifacts."""
        return dict(self.manifest.get("inputs", {}))

    def verify(self) -> list[FileProblem]:
        """Re-hash every data file against the manifest.

        Returns
        -------
        list[FileProblem]
            Corrupted, missing and unexpected (unlisted) files, each naming this
            artifact's stage and key; empty when intact.
        """
        return self._problems(quick=False)

    def check(self) -> list[FileProblem]:
        """Like :meth:`verify`, re-hashing only files whose size or mtime changed.

        See :meth:`Store.check` for what this can miss.
        """
        return self._problems(quick=True)

    def _problems(self, quick: bool) -> list[FileProblem]:
        problems = []

        def problem(path: Path, kind: str, detail: str = "") -> None:
            problems.append(FileProblem(path, kind, detail, self.stage, self.key))

        for rel, info in self.files.items():
            path = self.path / rel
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
        listed = set(self.files)
        for path in _data_files(self.path):
            if path.relative_to(self.path).as_posix() not in listed:
                problem(path, "unexpected", "not listed in the manifest")
        return problems

    def h5(self, name: str = "data.h5") -> Any:
        """Open the HDF5 file read-only (a plain :class:`h5py.File`; use as a context)."""
        import h5py

        path = self.path / name
        if name not in self.files:
            raise ArtifactNotFound(f"{self.path}: artifact has no {name}")
        return h5py.File(path, "r")

    def zarr(self, name: str = "data.zarr") -> Any:
        """Open the Zarr v3 group read-only (a plain :class:`zarr.Group`)."""
        import zarr

        if not any(rel.startswith(name + "/") for rel in self.files):
            raise ArtifactNotFound(f"{self.path}: artifact has no {name}")
        return zarr.open_group(str(self.path / name), mode="r")

    def read(self, name: str) -> np.ndarray:
        """Read one HDF5 dataset (``"basis"``, ``"dt_0.05/A"``) into memory."""
        with self.h5() as f:
            if name not in f:
                raise ArtifactNotFound(f"{self.path / 'data.h5'}: no dataset {name!r}")
            return f[name][()]

    def datasets(self) -> list[dict[str, Any]]:
        """Summary of every dataset: name, file, shape, dtype, units, description."""
        out: list[dict[str, Any]] = []
        if "data.h5" in self.files:
            import h5py

            with self.h5() as f:
                def visit(name: str, obj: Any) -> None:
                    if isinstance(obj, h5py.Dataset):
                        out.append({"name": name, "file": "data.h5", "shape": list(obj.shape),
                                    "dtype": str(obj.dtype),
                                    "units": _attr(obj.attrs.get("units")),
                                    "description": _attr(obj.attrs.get("description"))})
                f.visititems(visit)
        if any(rel.startswith("data.zarr/") for rel in self.files):
            import zarr

            for name, obj in sorted(self.zarr().members(max_depth=None)):
                if isinstance(obj, zarr.Array):
                    out.append({"name": name, "file": "data.zarr", "shape": list(obj.shape),
                                "dtype": str(obj.dtype),
                                "units": _attr(obj.attrs.get("units")),
                                "description": _attr(obj.attrs.get("description"))})
        return out


def _attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


class ArtifactWriter:
    """Builds one artifact in a temporary directory and publishes it atomically.

    Attributes
    ----------
    stage, key : str
    dir : Path
        The temporary directory (a sibling of the final one).
    attrs : dict
        Root attributes written to ``data.h5`` (if any) at publish.
    """

    def __init__(self, store: Store, stage: str, key: str) -> None:
        self.store, self.stage, self.key = store, stage, key
        parent = store.root / stage
        parent.mkdir(parents=True, exist_ok=True)
        self.dir = parent / f".tmp-{key}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.dir.mkdir()
        self.attrs: dict[str, Any] = {}
        self._h5: Any = None
        self._zarr: Any = None

    def h5(self) -> Any:
        """The artifact's ``data.h5`` open for writing (created on first use)."""
        if self._h5 is None:
            import h5py

            self._h5 = h5py.File(self.dir / "data.h5", "w")
        return self._h5

    def zarr(self) -> Any:
        """The artifact's ``data.zarr`` Zarr v3 group open for writing (created on first use)."""
        if self._zarr is None:
            import zarr

            self._zarr = zarr.open_group(str(self.dir / "data.zarr"), mode="w", zarr_format=3)
        return self._zarr

    def write(self, name: str, data: Any, *, units: str, description: str,
              attrs: Mapping[str, Any] | None = None, compress: bool = False) -> Any:
        """Write an HDF5 dataset with units and description (see :func:`write_dataset`)."""
        return write_dataset(self.h5(), name, data, units=units, description=description,
                             attrs=attrs, compress=compress)

    def write_zarr(self, name: str, data: Any, *, units: str, description: str,
                   attrs: Mapping[str, Any] | None = None) -> Any:
        """Write a Zarr v3 array with units and description (see :func:`write_dataset`)."""
        return write_dataset(self.zarr(), name, data, units=units, description=description,
                             attrs=attrs)

    def create_zarr_array(self, name: str, shape: tuple[int, ...], dtype: Any, *,
                          chunks: tuple[int, ...], units: str, description: str,
                          attrs: Mapping[str, Any] | None = None, filters: Any = None,
                          compressors: Any = None) -> Any:
        """Create an empty chunked Zarr v3 array to fill piece by piece (e.g. snapshots).

        Parameters
        ----------
        name : str
            Array name inside ``data.zarr``.
        shape, chunks : tuple of int
            Array and chunk shape.
        dtype : dtype-like
        units, description : str
            Required attributes.
        attrs : Mapping, optional
        filters, compressors : zarr codecs, optional
            Zarr v3 array-to-array filters and bytes-to-bytes compressors; lossless ones
            only, since artifacts are exact. Default: no filter, zstd level 3.

        Returns
        -------
        zarr.Array
        """
        import zarr

        if not units or not description:
            raise ValueError(f"array {name!r}: units and description are required")
        if compressors is None:
            compressors = zarr.codecs.ZstdCodec(level=3)
        arr = self.zarr().create_array(name, shape=shape, dtype=dtype, chunks=chunks,
                                       filters=filters or (), compressors=compressors)
        arr.attrs.update({"units": units, "description": description, **(attrs or {})})
        return arr

    def close(self) -> None:
        """Write the root attributes and close the data files (publish does this)."""
        if self._h5 is not None:
            for k, v in self.attrs.items():
                self._h5.attrs[k] = v
            self._h5.close()
            self._h5 = None
        elif self.attrs and self._zarr is not None:
            self._zarr.attrs.update(self.attrs)
        self._zarr = None

    def publish(self, fields: Mapping[str, Any]) -> Artifact:
        """Hash and fsync every file, write the manifest, rename into place.

        The manifest lists every data file with its ``sha256``, ``size`` and ``mtime_ns``
        (``os.stat`` after the file's final fsync; renaming the directory into place does
        not change the files' mtimes), which :meth:`Store.check` compares.

        Parameters
        ----------
        fields : Mapping
            Manifest fields besides ``files``/``stage``/``key``/``schema_version`` (code
            version, parameters, inputs, wall time, ...).

        Returns
        -------
        Artifact
            The published artifact.

        Raises
        ------
        StoreError
            If the stage wrote no data file, or an artifact with this key already exists.
        """
        self.close()
        files = {}
        for path in _data_files(self.dir):
            with open(path, "rb+") as f:
                os.fsync(f.fileno())
            st = os.stat(path)
            files[path.relative_to(self.dir).as_posix()] = {
                "sha256": sha256_file(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
        if not files:
            self.abort()
            raise StoreError(f"stage {self.stage!r} wrote no data file")
        for d in sorted({p.parent for p in self.dir.rglob("*")} | {self.dir}, reverse=True):
            _fsync_path(d, directory=True)
        manifest = {"schema_version": MANIFEST_SCHEMA_VERSION, "stage": self.stage,
                    "key": self.key, **fields, "files": files}
        _write_json_atomic(self.dir / MANIFEST, manifest)
        final = self.store.root / self.stage / self.key
        try:
            os.rename(self.dir, final)
        except OSError as exc:
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
                self.abort()
                raise StoreError(f"{final}: artifact already exists") from None
            raise
        _fsync_path(final.parent, directory=True)
        return Artifact(self.stage, self.key, final, manifest)

    def abort(self) -> None:
        """Throw the temporary directory away."""
        with contextlib.suppress(Exception):
            self.close()
        shutil.rmtree(self.dir, ignore_errors=True)


class ChunkArea:
    """Finished pieces of an unfinished artifact, kept across crashes.

    Each chunk is a named dict of arrays saved as ``<name>.npz`` by write-to-temporary +
    fsync + rename, so a chunk either exists completely or not at all. The area belongs to
    one (stage, key): a changed parameter gives a new key and a fresh area. The graph
    removes the area once the artifact is published.
    """

    def __init__(self, path: Path) -> None:
        self.path = path

    def _file(self, name: str) -> Path:
        if not _NAME_RE.match(name):
            raise ValueError(f"chunk name {name!r}: use letters, digits, '_', '.', '-'")
        return self.path / f"{name}.npz"

    def names(self) -> list[str]:
        """Names of the finished chunks, sorted."""
        if not self.path.is_dir():
            return []
        return sorted(p.name[:-4] for p in self.path.glob("*.npz") if not p.name.startswith("."))

    def has(self, name: str) -> bool:
        """True when chunk ``name`` was finished."""
        return self._file(name).is_file()

    def save(self, name: str, arrays: Mapping[str, Any]) -> None:
        """Publish one finished chunk (a dict of arrays) atomically."""
        target = self._file(name)
        self.path.mkdir(parents=True, exist_ok=True)
        tmp = self.path / f".{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
        _fsync_path(self.path, directory=True)

    def load(self, name: str) -> dict[str, np.ndarray]:
        """Read a finished chunk back.

        Raises
        ------
        StoreError
            If the chunk file is unreadable (then delete it with :meth:`discard`).
        """
        path = self._file(name)
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError) as exc:
            raise StoreError(f"{path}: unreadable chunk ({exc})") from None

    def discard(self, name: str) -> None:
        """Remove one chunk (e.g. an unreadable one) so it is recomputed."""
        self._file(name).unlink(missing_ok=True)

    def clear(self) -> None:
        """Remove the whole area."""
        shutil.rmtree(self.path, ignore_errors=True)
        with contextlib.suppress(OSError):
            self.path.parent.rmdir()


class _Lock:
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

    def __enter__(self) -> _Lock:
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
        return self.root / stage / key

    def exists(self, stage: str, key: str) -> bool:
        """True when a complete artifact ``stage/key`` is in the store."""
        return (self.artifact_dir(stage, key) / MANIFEST).is_file()

    def artifacts(self, stage: str | None = None) -> Iterator[tuple[str, str]]:
        """Every complete artifact as ``(stage, key)``, sorted."""
        if not self.root.is_dir():
            return
        stages = [stage] if stage else sorted(p.name for p in self.root.iterdir()
                                              if p.is_dir() and not p.name.startswith(".")
                                              and p.name != "refs")
        for s in stages:
            folder = self.root / s
            if not folder.is_dir():
                continue
            for d in sorted(folder.iterdir()):
                if _KEY_RE.match(d.name) and (d / MANIFEST).is_file():
                    yield s, d.name

    def size(self, stage: str, key: str) -> int:
        """Bytes of the artifact's data files (from its manifest)."""
        return self.open(stage, key, verify=False).size

    # -- reading -----------------------------------------------------------------------
    def manifest(self, stage: str, key: str) -> dict[str, Any]:
        """The parsed manifest of a complete artifact.

        Raises
        ------
        ArtifactNotFound, CorruptArtifact
        """
        path = self.artifact_dir(stage, key) / MANIFEST
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ArtifactNotFound(f"no artifact {stage}/{key} in {self.root}") from None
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

    def find(self, key: str) -> tuple[str, str]:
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
            raise ArtifactNotFound(f"{key!r} is not a ref in {self.root / 'refs'} nor an "
                                   f"artifact key (hex, at least 6 characters)")
        matches = [(s, k) for s, k in self.artifacts(stage) if k.startswith(key)]
        if not matches:
            raise ArtifactNotFound(f"no artifact with key {key} in {self.root}")
        if len(matches) > 1:
            listing = ", ".join(f"{s}/{k[:12]}" for s, k in matches)
            raise ArtifactNotFound(f"key prefix {key} is ambiguous: {listing}")
        return matches[0]

    def closure(self, stage: str, key: str) -> dict[str, str]:
        """``{stage: key}`` of an artifact and, transitively, all its inputs.

        Ordered so that every artifact comes after its inputs.
        """
        return self._dependency_order({stage: key})

    def _dependency_order(self, roots: Mapping[str, str]) -> dict[str, str]:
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
            inputs[s] = dict(self.manifest(s, k).get("inputs", {}))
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

    def resolve(self, ref_or_key: str) -> dict[str, str]:
        """``{stage: key}`` of a ref, or of an artifact (by key) and all its inputs.

        The result is ordered so that every artifact comes after its inputs, and checked
        for consistency (one key per stage).

        Parameters
        ----------
        ref_or_key : str
            A ref name (``"diamond"``), a key or unique key prefix, or ``"stage/key"``.

        Raises
        ------
        ArtifactNotFound
        """
        if _NAME_RE.match(ref_or_key) and (self.root / "refs" / f"{ref_or_key}.json").is_file():
            return self._dependency_order(self.read_ref(ref_or_key)["stages"])
        try:
            return self.closure(*self.find(ref_or_key))
        except ArtifactNotFound as exc:
            refs = ", ".join(self.refs()) or "none"
            raise ArtifactNotFound(f"{exc} (refs: {refs})") from None

    # -- refs --------------------------------------------------------------------------
    def refs(self) -> list[str]:
        """Names of all refs."""
        folder = self.root / "refs"
        if not folder.is_dir():
            return []
        return sorted(p.stem for p in folder.glob("*.json") if not p.name.startswith("."))

    def read_ref(self, name: str) -> dict[str, Any]:
        """The parsed ref ``refs/<name>.json`` (keys ``stages``, ``config``, ``updated_at``)."""
        path = self.root / "refs" / f"{name}.json"
        try:
            ref = json.loads(path.read_text(encoding="utf-8"))
            stages = ref["stages"]
            if not isinstance(stages, dict):
                raise TypeError("stages is not a table")
        except FileNotFoundError:
            raise ArtifactNotFound(f"no ref {name!r} in {self.root / 'refs'}") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise StoreError(f"{path}: unreadable ref ({exc})") from None
        return ref

    def write_ref(self, name: str, stages: Mapping[str, str], **extra: Any) -> Path:
        """Point ref ``name`` at ``{stage: key}`` (atomic replace). Returns the ref path."""
        if not _NAME_RE.match(name):
            raise ValueError(f"ref name {name!r}: use letters, digits, '_', '.', '-'")
        for s, k in stages.items():
            if not self.exists(s, k):
                raise ArtifactNotFound(f"ref {name}: no artifact {s}/{k}")
        folder = self.root / "refs"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{name}.json"
        now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        _write_json_atomic(path, {"schema_version": REF_SCHEMA_VERSION, "name": name,
                                  "stages": dict(sorted(stages.items())), "updated_at": now,
                                  **extra})
        return path

    # -- writing -----------------------------------------------------------------------
    def begin(self, stage: str, key: str) -> ArtifactWriter:
        """Start writing artifact ``stage/key`` in a temporary directory."""
        if not _NAME_RE.match(stage) or not _KEY_RE.match(key):
            raise ValueError(f"bad artifact name {stage}/{key}")
        return ArtifactWriter(self, stage, key)

    def chunk_area(self, stage: str, key: str) -> ChunkArea:
        """The resumable chunk area of the (unfinished) artifact ``stage/key``."""
        return ChunkArea(self.root / ".chunks" / stage / key)

    def incomplete(self) -> list[Path]:
        """Artifact directories without a manifest (damaged by hand: never by a crash)."""
        if not self.root.is_dir():
            return []
        return sorted(d for folder in self.root.iterdir()
                      if folder.is_dir() and not folder.name.startswith(".")
                      and folder.name != "refs"
                      for d in folder.iterdir()
                      if _KEY_RE.match(d.name) and d.is_dir() and not (d / MANIFEST).exists())

    def clean_tmp(self, stage: str, key: str) -> list[Path]:
        """Remove what crashed writers left of ``stage/key`` before it is rebuilt.

        That is the temporary directories, and a final directory without manifest (which
        can only come from manual damage, and would block the atomic rename). Only call
        this while holding :meth:`key_lock` for the same artifact.
        """
        folder = self.root / stage
        stale = sorted(folder.glob(f".tmp-{key}-*")) if folder.is_dir() else []
        final = folder / key
        if final.is_dir() and not (final / MANIFEST).exists():
            stale.append(final)
        for d in stale:
            shutil.rmtree(d, ignore_errors=True)
        return stale

    # -- locks -------------------------------------------------------------------------
    def shared_lock(self, on_wait: Callable[[str], None] | None = None) -> _Lock:
        """Lock held while running or reading; excludes only :meth:`exclusive_lock`.

        On a store this process cannot write to, an existing lock file is locked through
        a read-only descriptor, and without one no lock is taken (nor anything created):
        nobody who could collect the store meanwhile could then be running here.
        """
        return _Lock(self.root / ".lock", fcntl.LOCK_SH, on_wait, "the store lock",
                     optional=True)

    def reading(self) -> contextlib.AbstractContextManager[Any]:
        """The shared lock for a reader outside a run, so that ``gc`` waits for it.

        A store that does not exist cannot be collected: there this takes no lock and
        creates nothing; on a read-only store it behaves as :meth:`shared_lock`.
        """
        if not self.root.is_dir():
            return contextlib.nullcontext()
        return self.shared_lock()

    def exclusive_lock(self, on_wait: Callable[[str], None] | None = None) -> _Lock:
        """Lock held by ``gc``: no run or reader is active meanwhile."""
        return _Lock(self.root / ".lock", fcntl.LOCK_EX, on_wait, "exclusive store lock")

    def key_lock(self, stage: str, key: str,
                 on_wait: Callable[[str], None] | None = None) -> _Lock:
        """Lock serialising the computation of one artifact across processes."""
        return _Lock(self.root / ".locks" / stage / f"{key}.lock", fcntl.LOCK_EX, on_wait,
                     f"another process computing {stage}/{key[:12]}")

    def writable(self) -> bool:
        """True when this process can create files in the store.

        Tried for real, by creating and removing a probe file in the store root or, if the
        root does not exist yet, in its nearest existing ancestor (permission bits do not
        tell: root ignores them, and a read-only mount does not show in them).
        """
        folder = self.root
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        probe = folder / f".writable-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        except OSError:
            return False
        with contextlib.suppress(OSError):
            os.unlink(probe)
        return True

    # -- maintenance -------------------------------------------------------------------
    def verify(self, artifacts: list[tuple[str, str]] | None = None) -> list[FileProblem]:
        """Re-hash data files of ``artifacts`` (default: all) against their manifests.

        Returns
        -------
        list[FileProblem]
            Corrupted, missing and unexpected files and unreadable manifests, by path and
            artifact (``stage``, ``key``); when checking the whole store also artifact
            directories without manifest, unreadable refs and artifacts a ref names but the
            store lacks.
        """
        problems: list[FileProblem] = []
        if artifacts is None:
            artifacts = list(self.artifacts())
            problems.extend(FileProblem(d / MANIFEST, "missing", "artifact directory without "
                                                                "manifest", d.parent.name,
                                        d.name)
                            for d in self.incomplete())
            problems.extend(self._dangling_refs())
        for stage, key in artifacts:
            try:
                manifest = self.manifest(stage, key)
            except CorruptArtifact as exc:
                problems.extend(exc.problems)
                continue
            except ArtifactNotFound:
                problems.append(FileProblem(self.artifact_dir(stage, key) / MANIFEST,
                                            "missing", "", stage, key))
                continue
            problems.extend(Artifact(stage, key, self.artifact_dir(stage, key),
                                     manifest).verify())
        return problems

    def check(self, stage: str, key: str) -> list[FileProblem]:
        """Quick damage check of one artifact: re-hash only files that look changed.

        Every listed file is stat'ed; only those whose size or ``mtime_ns`` differs from
        the manifest (or whose manifest entry has no ``mtime_ns``, as in manifests of
        older versions) are re-hashed. Missing listed files and unlisted files are
        reported as by :meth:`verify`.

        This finds what writers did to the files (a write changes the mtime) at the cost
        of a few ``stat`` calls, but it trusts the mtime: a change that keeps the size and
        the mtime (the mtime restored with ``os.utime``, bit rot on the medium, a write
        within the same timestamp tick as the publish on a coarse-clock file system) goes
        unnoticed. :meth:`verify` (and :meth:`open`) re-hash everything and catch those.

        Parameters
        ----------
        stage, key : str
            The artifact.

        Returns
        -------
        list[FileProblem]
            Problems naming ``stage`` and ``key``; empty when the artifact looks intact. An
            unreadable manifest is a ``"manifest"`` problem and a directory without
            manifest a ``"missing"`` one (neither raises).

        Raises
        ------
        ArtifactNotFound
            There is no directory ``stage/key`` at all.
        StoreError
            The manifest has a newer schema version than this softrom understands.
        """
        folder = self.artifact_dir(stage, key)
        try:
            manifest = self.manifest(stage, key)
        except CorruptArtifact as exc:
            return exc.problems
        except ArtifactNotFound:
            if not folder.is_dir():
                raise
            return [FileProblem(folder / MANIFEST, "missing",
                                "artifact directory without manifest", stage, key)]
        return Artifact(stage, key, folder, manifest).check()

    @staticmethod
    def damaged(problems: list[FileProblem]) -> list[tuple[str, str]]:
        """The distinct artifacts ``(stage, key)`` that ``problems`` name, in order.

        Problems that belong to no artifact in the store (unreadable refs, artifacts a
        ref names but the store lacks) are left out.
        """
        seen: dict[tuple[str, str], None] = {}
        for p in problems:
            if p.stage is not None and p.key is not None:
                seen.setdefault((p.stage, p.key), None)
        return list(seen)

    def quarantine(self, stage: str, key: str) -> Path:
        """Move a (damaged) artifact directory out of the store, into ``.damaged/``.

        The directory is renamed atomically to
        ``<store>/.damaged/<stage>/<key>-<UTC time, e.g. 20261215T203011Z>`` (with ``-1``,
        ``-2``, ... appended if that is taken), so ``stage/key`` no longer
        :meth:`exists` and is rebuilt by the next run; :meth:`gc` removes quarantined
        directories. Callers hold :meth:`key_lock` for ``stage/key``.

        Parameters
        ----------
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
        if not _NAME_RE.match(stage) or not _KEY_RE.match(key):
            raise ValueError(f"bad artifact name {stage}/{key}")
        source = self.artifact_dir(stage, key)
        if not source.is_dir():
            raise ArtifactNotFound(f"no artifact {stage}/{key} in {self.root}")
        damaged = self.root / DAMAGED
        folder = damaged / stage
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
                    raise ArtifactNotFound(f"no artifact {stage}/{key} in {self.root}") \
                        from None
                except OSError as exc:
                    if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                        raise
            n += 1
        self._verified.discard((stage, key))
        _fsync_path(source.parent, directory=True)
        _fsync_path(folder, directory=True)
        if created:
            _fsync_path(damaged, directory=True)
            _fsync_path(self.root, directory=True)
        return target

    def _dangling_refs(self) -> list[FileProblem]:
        problems = []
        for name in self.refs():
            path = self.root / "refs" / f"{name}.json"
            try:
                stages = self.read_ref(name)["stages"]
            except StoreError as exc:
                problems.append(FileProblem(path, "manifest", str(exc)))
                continue
            for s, k in stages.items():
                target = self.artifact_dir(s, k)
                if not (target / MANIFEST).exists() and not target.is_dir():
                    problems.append(FileProblem(target, "missing",
                                                f"artifact referenced by {path}"))
        return problems

    def reachable(self) -> set[tuple[str, str]]:
        """Artifacts reached from any ref (through their inputs)."""
        keep: set[tuple[str, str]] = set()
        for name in self.refs():
            try:
                stages = self.read_ref(name)["stages"]
            except StoreError:
                continue
            todo = list(stages.items())
            while todo:
                s, k = todo.pop()
                if (s, k) in keep:
                    continue
                keep.add((s, k))
                with contextlib.suppress(StoreError):
                    todo.extend(self.manifest(s, k).get("inputs", {}).items())
        return keep

    def gc(self, dry_run: bool = False,
           on_wait: Callable[[str], None] | None = None) -> list[tuple[Path, int]]:
        """Remove artifacts no ref reaches, stale temporary directories and chunk areas.

        Quarantined artifacts (``.damaged/``, see :meth:`quarantine`) are removed too.

        Parameters
        ----------
        dry_run : bool
            Only report what would be removed. This takes the shared lock instead of the
            exclusive one and writes nothing, so it works on read-only stores and beside
            running builds (whose temporary directories it then lists too).
        on_wait : callable, optional
            Called with a message if another process holds the store.

        Returns
        -------
        list of (Path, int)
            Removed (or removable) directories and their sizes in bytes.
        """
        if not self.root.is_dir():
            return []
        lock = self.shared_lock(on_wait) if dry_run else self.exclusive_lock(on_wait)
        with lock:
            keep = self.reachable()
            doomed: list[Path] = [self.artifact_dir(s, k) for s, k in self.artifacts()
                                  if (s, k) not in keep]
            for folder in sorted(self.root.iterdir()):
                if folder.is_dir() and not folder.name.startswith(".") and folder.name != "refs":
                    doomed.extend(sorted(folder.glob(".tmp-*")))
            areas = [self.root / ".chunks", self.root / DAMAGED]
            for area in areas:
                if area.is_dir():
                    doomed.extend(sorted(d for stage in area.iterdir() if stage.is_dir()
                                         for d in stage.iterdir()))
            removed = [(d, _dir_size(d)) for d in doomed]
            if not dry_run:
                for d, _ in removed:
                    shutil.rmtree(d, ignore_errors=True)
                # Empty stage folders (of artifacts, chunk areas and quarantine) go too.
                nested = [f for area in areas if area.is_dir() for f in area.iterdir()]
                for folder in [*nested, *self.root.iterdir()]:
                    if (folder.is_dir() and folder.name not in ("refs", ".locks")
                            and not any(folder.iterdir())):
                        folder.rmdir()
                with contextlib.suppress(OSError):
                    shutil.rmtree(self.root / ".locks")
            return removed
