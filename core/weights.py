"""The LQR tracking weight on the end effector, shared by the ``lqr`` and ``linear`` stages
and the runtime's :meth:`~softrom.runtime.model.ReducedModel.from_continuous`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["output_weight"]

#: The end effector's coordinates, in the order of its position.
_AXES = ("x", "y", "z")


def output_weight(q_weight: float, track: Sequence[str] = ("x", "y")) -> np.ndarray:
    """Weight Q (6, 6) on the end effector [v; q]: ``q_weight`` on the tracked positions.

    The state weight of the gains is then ``C_z' Q C_z`` (docs/method.md, lqr stage).

    Parameters
    ----------
    q_weight : float
        1/mm².
    track : sequence of str
        The tracked coordinates (``control.track``), some of "x", "y", "z".

    Returns
    -------
    ndarray, shape (6, 6)

    Raises
    ------
    ValueError
        A coordinate is not one of x, y, z.
    """
    bad = [a for a in track if a not in _AXES]
    if bad:
        raise ValueError(f"control.track: {bad[0]!r} is not one of x, y, z")
    rows = [3 + _AXES.index(a) for a in track]
    Q = np.zeros((6, 6))
    Q[rows, rows] = q_weight
    return Q
