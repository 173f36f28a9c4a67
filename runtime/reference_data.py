"""The paper's own one-point ROM from its recorded SOFA data (the ``sofa/`` reference data).

``pod_basis.npz`` (U, q_ref) and ``equilibrium_linearization.npz`` (A_c, B_c, d_c at the
unactuated equilibrium, state [v; q]) give the ROMPC baseline model of the paper, with
the end effector at node 1354 and the elbows at nodes 726, 139, 1445, 729. Used for
tests, benchmarks and as a check of the runtime independent of the offline stages.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from softrom.runtime.model import ReducedModel

__all__ = ["PAPER_END_EFFECTOR", "PAPER_MEASURED_NODES", "output_maps", "paper_linear_model"]

PAPER_END_EFFECTOR = 1354
PAPER_MEASURED_NODES = (1354, 726, 139, 1445, 729)


def output_maps(basis: np.ndarray, q_ref: np.ndarray, nodes: tuple[int, ...] | list[int]
                ) -> tuple[np.ndarray, np.ndarray]:
    """Reduced output map of some nodes' [v; q]: ``y = C x + y_ref``, V = blkdiag(U, U).

    Parameters
    ----------
    basis : ndarray, shape (3N, r)
    q_ref : ndarray, shape (3N,)
        Reference configuration (mm).
    nodes : sequence of int, length k

    Returns
    -------
    C : ndarray, shape (6k, 2r)
    y_ref : ndarray, shape (6k,)
    """
    dofs = (3 * np.asarray(nodes)[:, None] + np.arange(3)).ravel()
    k3, r = dofs.size, basis.shape[1]
    C = np.zeros((2 * k3, 2 * r))
    C[:k3, :r] = basis[dofs]
    C[k3:, r:] = basis[dofs]
    return C, np.r_[np.zeros(k3), q_ref[dofs]]


def paper_linear_model(data_dir: Path, **kwargs) -> ReducedModel:
    """The paper's one-point linear ROM (ROMPC baseline), discretised with LQR gains.

    Parameters
    ----------
    data_dir : Path
        The reference data folder (holding ``sofa/``).
    **kwargs
        Passed to :meth:`ReducedModel.from_continuous` (``rates``, ``r_weight``...).
    """
    sofa = Path(data_dir) / "sofa"
    pod = np.load(sofa / "pod_basis.npz")
    lin = np.load(sofa / "equilibrium_linearization.npz")
    U, q_ref = pod["U"], pod["q_ref"]
    C_z, z_ref = output_maps(U, q_ref, [PAPER_END_EFFECTOR])
    C_y, y_ref = output_maps(U, q_ref, list(PAPER_MEASURED_NODES))
    x = np.r_[lin["v"], lin["q"]]
    meta = {"end_effector": PAPER_END_EFFECTOR, "measured_nodes": list(PAPER_MEASURED_NODES),
            "snapshot": "velocity_increment", "robot_digest": None}
    return ReducedModel.from_continuous(
        x, lin["u"], lin["A_c"], lin["B_c"], lin["d_c"], C_z, z_ref, C_y, y_ref,
        metadata=meta, provenance={"source": str(sofa)}, **kwargs)
