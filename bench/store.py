"""``softrom bench store``: the cost of the store's guarantees, as ratios to plain h5py/zarr.

Each measurement is paired with a baseline taken in the same run on the same data (the
machine is shared and noisy, so absolute times mean little):

- ``publish_h5``: write one array through :class:`~softrom.store.ArtifactWriter`
  and publish (sha256 of every file, fsync, manifest, atomic rename), against writing the
  same array with plain h5py.
- ``publish_h5_vs_fsync``: the same against plain h5py followed by one fsync (what
  durability alone costs).
- ``publish_zarr``: the same for a chunked Zarr v3 array (the snapshot case).
- ``open_verified``: :meth:`Store.open` (re-hashes the files) + read, against plain h5py
  open + read.

Each pair is repeated and the fastest time of each side is kept.
"""

from __future__ import annotations

import itertools
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from softrom.store import Store

__all__ = ["bench_store"]


def _best(func: Callable[[int], Any], repeat: int) -> float:
    times = []
    for i in range(repeat):
        start = time.perf_counter()
        func(i)
        times.append(time.perf_counter() - start)
    return min(times)


def bench_store(megabytes: float = 64.0, repeat: int = 3, folder: Path | None = None
                ) -> dict[str, Any]:
    """Measure the store's overhead against plain h5py/zarr on the same data.

    Parameters
    ----------
    megabytes : float
        Size of the test array (float64), MiB.
    repeat : int
        Repetitions of every measurement (the fastest is kept).
    folder : Path, optional
        Where to write (default: a temporary directory, removed afterwards).

    Returns
    -------
    dict
        ``bytes``, and per case the baseline and softrom times (s) and their ``ratio``
        (softrom / baseline), plus ``hash_mib_per_s``.
    """
    import h5py
    import zarr

    if megabytes <= 0 or repeat < 1:
        raise ValueError("megabytes must be > 0 and repeat >= 1")
    n = max(int(megabytes * 2**20 / 8 / 1024), 1)
    data = np.random.default_rng(0).standard_normal((n, 1024))
    chunk_rows = max(n // 16, 1)
    root = Path(tempfile.mkdtemp(prefix="softrom-bench-", dir=folder))
    try:
        store = Store(root / "store")
        plain = root / "plain"
        plain.mkdir()

        def h5_plain(i: int) -> None:
            with h5py.File(plain / f"{i}.h5", "w") as f:
                f.create_dataset("x", data=data, track_times=False)

        def h5_plain_fsync(i: int) -> None:
            path = plain / f"s{i}.h5"
            with h5py.File(path, "w") as f:
                f.create_dataset("x", data=data, track_times=False)
            with open(path, "rb+") as f:
                os.fsync(f.fileno())

        published = itertools.count()  # a fresh key per publish; read_store reads key 0

        def h5_store(i: int) -> None:
            w = store.begin("bench", f"{next(published):064x}")
            w.write("x", data, units="1", description="benchmark array")
            w.publish({"parameters": {}})

        def zarr_plain(i: int) -> None:
            g = zarr.open_group(str(plain / f"{i}.zarr"), mode="w", zarr_format=3)
            g.create_array("x", shape=data.shape, dtype=data.dtype,
                           chunks=(chunk_rows, 1024),
                           compressors=zarr.codecs.ZstdCodec(level=3))[...] = data

        def zarr_store(i: int) -> None:
            w = store.begin("benchz", f"{i:064x}")
            w.create_zarr_array("x", data.shape, data.dtype, chunks=(chunk_rows, 1024),
                                units="1", description="benchmark array")[...] = data
            w.publish({"parameters": {}})

        def read_plain(i: int) -> None:
            with h5py.File(plain / "0.h5", "r") as f:
                f["x"][...]

        def read_store(i: int) -> None:
            Store(store.root).open("bench", f"{0:064x}").read("x")

        out: dict[str, Any] = {"bytes": int(data.nbytes), "repeat": repeat}
        for name, base, ours in (("publish_h5", h5_plain, h5_store),
                                 ("publish_h5_vs_fsync", h5_plain_fsync, h5_store),
                                 ("publish_zarr", zarr_plain, zarr_store),
                                 ("open_verified", read_plain, read_store)):
            t_base, t_ours = _best(base, repeat), _best(ours, repeat)
            out[name] = {"baseline_s": t_base, "softrom_s": t_ours,
                         "ratio": t_ours / t_base if t_base > 0 else float("inf")}
        from softrom.store import sha256_file

        t_hash = _best(lambda i: sha256_file(plain / "0.h5"), repeat)
        out["hash_mib_per_s"] = (plain / "0.h5").stat().st_size / 2**20 / t_hash
        return out
    finally:
        shutil.rmtree(root, ignore_errors=True)
