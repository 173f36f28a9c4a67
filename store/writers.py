"""Writing artifacts: datasets with units, atomic publish, resumable chunks, leftovers.

An artifact is built in a temporary sibling directory (``<stage>/.tmp-<key>-...``), every
file is fsync'ed, the manifest is written last and the directory is renamed into place
(atomic on POSIX), so a crash leaves at most a ``.tmp-*`` directory that nobody reads.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from softrom.store.artifact import Artifact
from softrom.store.errors import StoreError
from softrom.store.layout import MANIFEST, NAME_RE, data_files
from softrom.store.manifests import MANIFEST_SCHEMA_VERSION, sha256_file

__all__ = ["ArtifactWriter", "ChunkArea", "clean_tmp", "fsync_path", "writable",
           "write_dataset", "write_json_atomic"]


def fsync_path(path: Path, directory: bool = False) -> None:
    """Flush a file, or a directory's entries, to the disk."""
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data: Any) -> None:
    """Replace ``path`` by ``data`` as indented JSON: readers see the old or the new file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent, directory=True)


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


class ArtifactWriter:
    """Builds one artifact in a temporary directory and publishes it atomically.

    Parameters
    ----------
    root : Path
        The store directory.
    stage, key : str
        The artifact (names checked by :meth:`Store.begin`).

    Attributes
    ----------
    stage, key : str
    dir : Path
        The temporary directory (a sibling of the final one).
    attrs : dict
        Root attributes written to ``data.h5`` (if any) at publish.
    """

    def __init__(self, root: Path, stage: str, key: str) -> None:
        self.root, self.stage, self.key = root, stage, key
        parent = root / stage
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
        for path in data_files(self.dir):
            with open(path, "rb+") as f:
                os.fsync(f.fileno())
            st = os.stat(path)
            files[path.relative_to(self.dir).as_posix()] = {
                "sha256": sha256_file(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
        if not files:
            self.abort()
            raise StoreError(f"stage {self.stage!r} wrote no data file")
        for d in sorted({p.parent for p in self.dir.rglob("*")} | {self.dir}, reverse=True):
            fsync_path(d, directory=True)
        manifest = {"schema_version": MANIFEST_SCHEMA_VERSION, "stage": self.stage,
                    "key": self.key, **fields, "files": files}
        write_json_atomic(self.dir / MANIFEST, manifest)
        final = self.root / self.stage / self.key
        try:
            os.rename(self.dir, final)
        except OSError as exc:
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
                self.abort()
                raise StoreError(f"{final}: artifact already exists") from None
            raise
        fsync_path(final.parent, directory=True)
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
        if not NAME_RE.match(name):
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
        fsync_path(self.path, directory=True)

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


def clean_tmp(root: Path, stage: str, key: str) -> list[Path]:
    """Remove what crashed writers left of ``stage/key`` before it is rebuilt.

    That is the temporary directories, and a final directory without manifest (which can
    only come from manual damage, and would block the atomic rename). Only call this while
    holding the key lock of the same artifact (:meth:`Store.key_lock`).

    Returns
    -------
    list of Path
        The removed directories.
    """
    folder = root / stage
    stale = sorted(folder.glob(f".tmp-{key}-*")) if folder.is_dir() else []
    final = folder / key
    if final.is_dir() and not (final / MANIFEST).exists():
        stale.append(final)
    for d in stale:
        shutil.rmtree(d, ignore_errors=True)
    return stale


def writable(root: Path) -> bool:
    """True when this process can create files in the store at ``root``.

    Tried for real, by creating and removing a probe file in the store root or, if the root
    does not exist yet, in its nearest existing ancestor (permission bits do not tell: root
    ignores them, and a read-only mount does not show in them).
    """
    folder = root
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
