"""A complete artifact, read-only: its manifest, its data files and their datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from softrom.store.errors import ArtifactNotFound, FileProblem
from softrom.store.manifests import file_problems

__all__ = ["Artifact"]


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
        return file_problems(self.path, self.files, self.stage, self.key, quick=False)

    def check(self) -> list[FileProblem]:
        """Like :meth:`verify`, re-hashing only files whose size or mtime changed.

        See :meth:`Store.check` for what this can miss.
        """
        return file_problems(self.path, self.files, self.stage, self.key, quick=True)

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
    """An HDF5/Zarr attribute as a plain Python value (str, int, float)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value
