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
                     segment: int = 0, time_offset: float = 0.0, run: str = "run") -> Segment:
    """Simulate one segment with the FEM.

    Parameters
    ----------
    model
        A ``softrom.fem.FEM`` whose ``divergence_mm`` is the bound of
        ``simulate.divergence_mm``; use a fresh model per segment so the result does not
        depend on which segments the same worker simulated before.
    u : ndarray, shape (L, m)
        Tensions, mN.
    q0, v0 : ndarray, shape (3N,)
        Start state, mm and mm/s.
    segment, time_offset, run
        Where the segment lies in its run, for the error message.

    Returns
    -------
    Segment

    Raises
    ------
    StageError
        ``simulate.divergence_mm`` when the run diverged (NaN/Inf or a node beyond the
        bound), naming the run, segment, step and time.
    """
    from softrom.fem import SimulationDiverged

    u = np.asarray(u, dtype=np.float64)
    try:
        q, v = model.simulate(u, q0, v0)
    except SimulationDiverged as exc:
        t = time_offset + exc.step * float(model.dt)
        raise StageError("simulate.divergence_mm",
                         f"the {run} snapshot run diverged in segment {segment} at step "
                         f"{exc.step} of the segment (run time {t:.2f} s): {exc.reason}; "
                         f"check the robot parameters and input bounds, or raise "
                         f"simulate.divergence_mm if the motion is genuine") from exc
    return Segment(q=q, v=v, dv=np.diff(v, axis=0))



def make_fem(robot: Any, divergence_mm: float | None = None) -> Any:
    """The ``softrom.fem.FEM`` every stage simulates with (one fresh model per segment).

    Its reusing step solver decides when to refactorise from counted (not timed) costs, so
    a segment's trajectory depends only on its inputs and start state: results are
    bit-identical for any number of jobs and across reruns.
    """
    from softrom.fem import FEM

    return FEM(robot, divergence_mm=divergence_mm)
