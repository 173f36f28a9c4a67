"""Reading the ``simulate`` artifact's snapshot arrays block by block.

Snapshot arrays are chunked Zarr arrays of one row per state; these helpers read them one
chunk of rows at a time, so no stage needs the whole array in memory at once. The velocity
increments v_{k+1} - v_k are not stored (they are exact differences of stored rows):
:func:`velocity_increments` forms them from the velocity chunks as they are read.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

__all__ = ["rows", "velocity_increments", "RowReader", "project_run"]


def rows(array: Any, block: int | None = None) -> Iterator[np.ndarray]:
    """Consecutive blocks of rows of ``array`` (default: one storage chunk each)."""
    block = int(block or array.chunks[0])
    for a in range(0, array.shape[0], block):
        yield np.asarray(array[a:a + block])


def velocity_increments(z: Any, run: str) -> Iterator[np.ndarray]:
    """The velocity increments of a run's steps, in step order, one chunk of ``v`` at a time.

    Step j goes from state ``step_from[j]`` to the next, so its increment is
    ``v[step_from[j] + 1] - v[step_from[j]]``, computed here exactly as the simulation's
    ``np.diff`` of a segment would (same operands, same rounding).

    Parameters
    ----------
    z : zarr.Group
        The ``simulate`` artifact's group.
    run : str
        ``"pod"`` or ``"tpwl"``.

    Yields
    ------
    ndarray, shape (b, 3N)
        Consecutive blocks of rows, mm/s; together the (n_steps, 3N) increments.
    """
    v = z[f"{run}/v"]
    step_from = np.asarray(z[f"{run}/step_from"][...], dtype=np.int64)
    n_states = int(v.shape[0])
    if step_from.size and (np.any(np.diff(step_from) <= 0) or step_from[0] < 0
                           or step_from[-1] + 1 >= n_states):
        raise ValueError(f"{run}/step_from is not an increasing list of states below "
                         f"{n_states - 1}: the simulate artifact is inconsistent")
    # starts[s]: a step leaves state s (false for the last state of every segment).
    starts = np.zeros(n_states, dtype=bool)
    starts[step_from] = True
    previous, first = None, 0           # the last row read, and the state of block row 0
    for block in rows(v):
        # Candidate increments of this block: from state `origin` on, ending in block rows
        # `upper` (row 0 pairs with the previous block's last row).
        origin = first if previous is None else first - 1
        n = block.shape[0] - (previous is None)
        upper = np.flatnonzero(starts[origin:origin + n]) + (origin + 1 - first)
        out = np.empty((upper.size, block.shape[1]))
        # One subtraction per run of consecutive rows, written in place: no chunk-sized
        # temporaries besides the output.
        breaks = np.flatnonzero(np.diff(upper) != 1) + 1
        firsts = np.concatenate([[0], breaks]).astype(np.int64) if upper.size else ()
        for k0, rows_run in zip(firsts, np.split(upper, breaks) if upper.size else (),
                                strict=True):
            u0, u1 = int(rows_run[0]), int(rows_run[-1]) + 1
            if u0 == 0:
                np.subtract(block[0], previous[0], out=out[k0])
                u0, k0 = 1, k0 + 1
            np.subtract(block[u0:u1], block[u0 - 1:u1 - 1], out=out[k0:k0 + u1 - u0])
        previous = block[-1:].copy()
        first += block.shape[0]
        del block                       # not kept while the next chunk is read
        if out.shape[0]:
            yield out
        del out


class RowReader:
    """Single rows of a chunked Zarr array, keeping the last decompressed chunk.

    Cheap for sequential or clustered access (TPWL linearises at states in run order).
    A row is returned as a copy, so keeping it does not keep its whole chunk in memory.
    """

    def __init__(self, array: Any) -> None:
        self.array, self.block = array, int(array.chunks[0])
        self._start, self._rows = -1, None

    def __getitem__(self, i: int) -> np.ndarray:
        start = (i // self.block) * self.block
        if start != self._start:
            self._rows = np.asarray(self.array[start:start + self.block])
            self._start = start
        return self._rows[i - start].copy()


def project_run(z: Any, run: str, basis: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Reduced states [Uᵀ v; Uᵀ (q − q_ref)] of every state of a run (n_states, 2r).

    Velocities and positions are projected one chunk at a time, one array after the other,
    with the products of :func:`softrom.core.outputs.project`.
    """
    r = basis.shape[1]
    x = np.empty((z[f"{run}/q"].shape[0], 2 * r))
    for name, cols, shift in (("v", slice(0, r), None), ("q", slice(r, 2 * r), q_ref)):
        a = 0
        for block in rows(z[f"{run}/{name}"]):
            x[a:a + block.shape[0], cols] = (block if shift is None else block - shift) @ basis
            a += block.shape[0]
            del block                   # not kept while the next chunk is read
    return x
