"""Stage ``simulate``: full-order snapshots of the sampled input runs (method.md §2).

The stage function here simulates one segment; the wiring (``pipeline/stage_graph.py``)
runs the segments in parallel and stores them. Each segment depends only on its inputs and
its start state, so the result does not depend on how segments are spread over workers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from softrom.stages.errors import StageError
from softrom.stages.sample import START_EQUILIBRIUM, START_REST


@dataclass(frozen=True)
class Segment:
    """Snapshots of one simulated segment.

    Attributes
    ----------
    q, v : ndarray, shape (L + 1, 3N)
        Full-order positions (mm) and velocities (mm/s) at every state, start included.
    dv : ndarray, shape (L, 3N)
        Velocity increments v_{k+1} - v_k, mm/s (the paper's "acceleration" snapshots).
    """

    q: np.ndarray
    v: np.ndarray
    dv: np.ndarray


def start_state(model: Any, start: int, q_equilibrium: np.ndarray) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Initial (q, v) of a segment with start code ``start`` (see :mod:`.sample`)."""
    if start == START_REST:
        q0 = np.asarray(model.X0, dtype=np.float64).copy()
    elif start == START_EQUILIBRIUM:
        q0 = np.asarray(q_equilibrium, dtype=np.float64).copy()
    else:
        raise StageError("sample.segment_start", f"unknown segment start code {start}")
    return q0, np.zeros_like(q0)


def simulate_segment(model: Any, u: np.ndarray, q0: np.ndarray, v0: np.ndarray, *,
                     divergence_mm: float, segment: int = 0, time_offset: float = 0.0,
                     run: str = "run") -> Segment:
    """Simulate one segment with the FEM and check it stays physical.

    Parameters
    ----------
    model
        A ``softrom.fem.FEM`` (anything with ``step(q, v, u)``, ``X0``, ``dt``).
    u : ndarray, shape (L, m)
        Tensions, mN.
    q0, v0 : ndarray, shape (3N,)
        Start state, mm and mm/s.
    divergence_mm
        A run whose any node moves farther than this from the undeformed mesh, or turns
        non-finite, is reported as diverged (``simulate.divergence_mm``).
    segment, time_offset, run
        Where the segment lies in its run, for the error message.

    Returns
    -------
    Segment
    """
    u = np.asarray(u, dtype=np.float64)
    n = u.shape[0]
    ndof = q0.size
    q = np.empty((n + 1, ndof))
    v = np.empty((n + 1, ndof))
    q[0], v[0] = q0, v0
    x0 = np.asarray(model.X0, dtype=np.float64)
    dt = float(model.dt)
    for k in range(n):
        try:
            qn, vn = model.step(q[k], v[k], u[k])
        except Exception as exc:  # the FEM's own divergence/solver errors
            if type(exc).__name__ != "SimulationDiverged" and not isinstance(
                    exc, (FloatingPointError, ArithmeticError)):
                raise
            raise StageError("simulate.divergence_mm", _diverged(run, segment, k, time_offset,
                                                                 dt, str(exc))) from exc
        q[k + 1], v[k + 1] = qn, vn
        if not (np.all(np.isfinite(qn)) and np.all(np.isfinite(vn))):
            raise StageError("simulate.divergence_mm",
                             _diverged(run, segment, k + 1, time_offset, dt,
                                       "non-finite state"))
    dev = np.max(np.abs(q - x0[None, :]), axis=1)
    bad = np.flatnonzero(dev > divergence_mm)
    if bad.size:
        k = int(bad[0])
        node = int(np.argmax(np.abs(q[k] - x0)) // 3)
        raise StageError("simulate.divergence_mm",
                         _diverged(run, segment, k, time_offset, dt,
                                   f"node {node} is {dev[k]:.3g} mm from rest "
                                   f"(limit {divergence_mm:g} mm)"))
    return Segment(q=q, v=v, dv=np.diff(v, axis=0))


def _diverged(run: str, segment: int, k: int, t0: float, dt: float, why: str) -> str:
    return (f"the {run} snapshot run diverged in segment {segment} at step {k} "
            f"(t = {t0 + k * dt:.2f} s): {why}; check the robot parameters, the input "
            f"bounds, or raise the limit if the motion is genuine")
