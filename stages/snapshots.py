"""Reading the ``simulate`` artifact's snapshot arrays block by block.

Snapshot arrays are chunked Zarr arrays of one row per state; these helpers read them one
chunk of rows at a time, so no stage needs the whole array in memory at once.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from softrom.core.outputs import project

__all__ = ["rows", "RowReader", "project_run"]


def rows(array: Any, block: int | None = None) -> Iterator[np.ndarray]:
    """Consecutive blocks of rows of ``array`` (default: one storage chunk each)."""
    block = int(block or array.chunks[0])
    for a in range(0, array.shape[0], block):
        yield np.asarray(array[a:a + block])


class RowReader:
    """Single rows of a chunked Zarr array, keeping the last decompressed chunk.

    Cheap for sequential or clustered access (TPWL linearises at states in run order).
    """

    def __init__(self, array: Any) -> None:
        self.array, self.block = array, int(array.chunks[0])
        self._start, self._rows = -1, None

    def __getitem__(self, i: int) -> np.ndarray:
        start = (i // self.block) * self.block
        if start != self._start:
            self._rows = np.asarray(self.array[start:start + self.block])
            self._start = start
        return self._rows[i - start]


def project_run(z: Any, run: str, basis: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Reduced states [Uᵀ v; Uᵀ (q − q_ref)] of every state of a run (n_states, 2r)."""
    q_arr, v_arr = z[f"{run}/q"], z[f"{run}/v"]
    return np.vstack([project(basis, q, v, q_ref)
                      for q, v in zip(rows(q_arr), rows(v_arr), strict=True)])
