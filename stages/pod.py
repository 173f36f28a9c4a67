"""Stage ``pod``: proper orthogonal decomposition of the snapshots.

Snapshots are the columns of S (3N x n). The basis is the leading r left singular vectors;
r is either fixed or the smallest r whose discarded energy
``sum_{j>=r} s_j^2 / sum_j s_j^2`` is at most the tolerance.

The stage computes the basis with one algorithm, :func:`pod_randomized`: a streamed
randomized range finder with power (subspace) iterations (Halko, Martinsson & Tropp 2011,
Alg. 4.4). It reads S one Zarr chunk of snapshots at a time, a few passes in all, so its
memory is O(chunk) + O(3N * l) + O(n * l) for a sketch of l = r + oversampling columns,
never O(3N * n). It was chosen over

* a Gram matrix S^T S (n x n: O(n^2) memory, quadratic in the run length, and it squares
  the condition number, losing the small retained singular values' digits), and
* a one-pass incremental SVD (its truncation error accumulates over the blocks and makes
  the basis depend on the block order),

because with a fast-decaying spectrum two power iterations make the retained modes
accurate to near round-off (see :func:`pod_randomized`), and the total energy is summed
exactly while streaming, so the energy curve of the computed modes is exact.

:func:`pod_dense` (LAPACK thin SVD, all singular values) needs S in memory; it is the
reference the streamed basis is tested against, and ``pod.svd = "dense"`` uses it on
request, e.g. to check a small build.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.outputs import output_matrices, project
from softrom.core.schema import Float, Int, Str
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.stages.sample import START_REST
from softrom.stages.snapshots import rows, velocity_increments
from softrom.store import Artifact

__all__ = ["PODResult", "choose_rank", "pod_dense", "pod_randomized", "pod_snapshots",
           "snapshot_blocks", "output_matrices", "project", "principal_angles", "STAGE"]

#: A snapshot source: calling it yields blocks of columns (3N, b) of S, in a fixed order.
BlockSource = Callable[[], Iterator[np.ndarray]]


@dataclass(frozen=True)
class PODResult:
    """A POD basis and its energy curve.

    Attributes
    ----------
    basis : ndarray, shape (3N, r)
        Orthonormal columns.
    singular_values : ndarray, shape (n,)
        Singular values of S, descending (n = all for ``dense``, the computed ones for
        ``randomized``).
    energy_discarded : ndarray, shape (n,)
        Entry j: discarded energy when keeping j modes, ``sum_{i>=j} s_i^2 / total``.
    method : str
        ``"dense"`` or ``"randomized"``.
    """

    basis: np.ndarray
    singular_values: np.ndarray
    energy_discarded: np.ndarray
    method: str

    @property
    def rank(self) -> int:
        """Basis size r."""
        return int(self.basis.shape[1])


def choose_rank(energy_discarded: np.ndarray, tolerance: float, rank: int, n_snapshots: int,
                n_dof: int) -> int:
    """The basis size: ``rank`` if > 0, else the smallest r meeting ``tolerance``.

    Raises
    ------
    StageError
        ``pod.rank`` larger than the number of snapshots or dofs, or a tolerance that keeps
        no mode (``pod.tolerance``).
    """
    if rank > 0:
        if rank > min(n_snapshots, n_dof):
            raise StageError("pod.rank", f"requested r = {rank} but there are only "
                             f"{n_snapshots} snapshots of {n_dof} dofs; lower pod.rank or "
                             f"simulate more samples")
        return rank
    if not tolerance > 0.0:
        raise StageError("pod.tolerance", f"must be > 0, got {tolerance!r}")
    if tolerance >= 1.0:
        raise StageError("pod.tolerance", f"tolerance {tolerance:g} discards all the energy, "
                         f"so it keeps r = 0 modes; it must be < 1 (paper: 5e-5), or set "
                         f"pod.rank")
    ok = np.flatnonzero(energy_discarded <= tolerance)
    if ok.size == 0:
        raise StageError("pod.tolerance", f"no basis size among the computed "
                         f"{energy_discarded.size} modes discards at most {tolerance:g}; "
                         f"there are too few snapshots for this tolerance")
    r = int(ok[0])
    return r


def _discarded(sigma: np.ndarray, total: float) -> np.ndarray:
    """Discarded energy for keeping 0..n-1 modes, from exact total energy."""
    kept = np.concatenate([[0.0], np.cumsum(sigma**2)[:-1]])
    return np.clip((total - kept) / total, 0.0, 1.0)


def pod_dense(S: np.ndarray, *, tolerance: float = 5e-5, rank: int = 0) -> PODResult:
    """POD by a dense thin SVD.

    Parameters
    ----------
    S : ndarray, shape (3N, n)
        Snapshot matrix (columns = snapshots).
    tolerance, rank
        As in :func:`choose_rank`.
    """
    import scipy.linalg as sla
    S = np.asarray(S, dtype=np.float64)
    _check_snapshots(S.shape[1], np.sum(S**2))
    U, s, _ = sla.svd(S, full_matrices=False, lapack_driver="gesdd", check_finite=False)
    total = float(np.sum(s**2))
    disc = _discarded(s, total)
    r = choose_rank(disc, tolerance, rank, S.shape[1], S.shape[0])
    return PODResult(basis=_sign_fix(U[:, :r]), singular_values=s, energy_discarded=disc,
                     method="dense")


def _check_snapshots(n: int, total: float) -> None:
    if n == 0:
        raise StageError("pod.snapshot", "no snapshots to decompose")
    if not np.isfinite(total):
        raise StageError("pod.snapshot", "snapshots contain non-finite values (the run "
                         "diverged; see simulate.divergence_mm)")
    if total == 0.0:
        raise StageError("pod.snapshot", "all snapshots are zero: the robot never moved")


def _sign_fix(U: np.ndarray) -> np.ndarray:
    """Make each column's largest-magnitude entry positive (SVD signs are arbitrary)."""
    idx = np.argmax(np.abs(U), axis=0)
    signs = np.sign(U[idx, np.arange(U.shape[1])])
    signs[signs == 0] = 1.0
    return U * signs


def pod_randomized(source: BlockSource, n_dof: int, *, tolerance: float = 5e-5,
                   rank: int = 0, power_iterations: int = 2, oversampling: int = 10,
                   initial_rank: int = 32, seed: int = 0) -> PODResult:
    """POD by a streamed randomized SVD.

    Each pass over the snapshots calls ``source()`` once: one pass for the total energy,
    then ``2 + 2 * power_iterations`` passes for a sketch of l = k + ``oversampling``
    columns. If the captured energy does not meet the tolerance with r <= k, k doubles and
    the sketch is redone. Memory: one block, plus O(3N * l) and O(n * l).

    Accuracy against the dense SVD: the computed singular values never exceed the exact
    ones (they are those of Y^T S for an orthonormal Y), so the computed discarded energy
    is never below the exact one and r is never smaller than the dense r (larger only when
    an exact e_r lies within the sketch error of the tolerance). With q power iterations the
    relative error of sigma_j and the angle of mode j shrink like
    (sigma_{l+1} / sigma_j)^(2q+1) (Halko et al. 2011, Sec. 10.4). On real builds'
    snapshots, q = 2 and oversampling 10 give the retained singular values to a relative
    1e-11 or better, and a largest principal angle to LAPACK's basis below 1e-7 rad on the
    ``tiny`` config (checked by tests/stages/test_streaming.py) and about 4e-6 rad on the
    ``diamond`` config, whose last retained modes are close (sigma_r / sigma_{r+1} = 1.1).

    Parameters
    ----------
    source
        Yields column blocks of S (3N, b), the same blocks in the same order on each call.
    n_dof
        3N.
    tolerance, rank
        As in :func:`choose_rank`.
    power_iterations, oversampling, initial_rank, seed
        Randomized-SVD settings; the result is deterministic for a fixed seed.
    """
    # Pass 0: total energy and number of snapshots (exact).
    total, n = 0.0, 0
    for block in source():
        total += float(np.sum(np.square(block)))
        n += block.shape[1]
        del block                      # (every loop over blocks: not kept during the next read)
    _check_snapshots(n, total)
    k = max(rank, initial_rank)
    while True:
        ell = min(k + oversampling, n, n_dof)
        U, s = _randomized_range_svd(source, n_dof, n, ell, power_iterations, seed)
        disc = _discarded(s, total)
        if rank > 0:
            need = rank
        else:
            reached = np.flatnonzero(disc <= tolerance)
            need = int(reached[0]) if reached.size else n + 1
        # Keep `oversampling` spare directions beyond the modes used: the last computed
        # singular values of a sketch are the least accurate.
        if need <= k or ell >= min(n, n_dof):
            break
        k *= 2
    r = choose_rank(disc, tolerance, rank, n, n_dof)
    return PODResult(basis=_sign_fix(U[:, :r]), singular_values=s, energy_discarded=disc,
                     method="randomized")


def _randomized_range_svd(source: BlockSource, n_dof: int, n: int, ell: int, q: int,
                          seed: int) -> tuple[np.ndarray, np.ndarray]:
    """SVD of S restricted to a random range of dimension ``ell`` (streamed)."""
    import scipy.linalg as sla
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((n, ell))

    def times(Z: np.ndarray) -> np.ndarray:          # S @ Z, Z (n, ell)
        out = np.zeros((n_dof, Z.shape[1]))
        j = 0
        for block in source():
            out += block @ Z[j:j + block.shape[1]]
            j += block.shape[1]
            del block
        return out

    def transpose_times(Y: np.ndarray) -> np.ndarray:  # S.T @ Y, Y (3N, ell)
        out = np.empty((n, Y.shape[1]))
        j = 0
        for block in source():
            out[j:j + block.shape[1]] = block.T @ Y
            j += block.shape[1]
            del block
        return out

    Y, _ = np.linalg.qr(times(omega))
    for _ in range(q):
        Z, _ = np.linalg.qr(transpose_times(Y))
        Y, _ = np.linalg.qr(times(Z))
    Bt = transpose_times(Y)                            # (n, ell) = (Y.T S).T
    Ub, s, _ = sla.svd(Bt.T, full_matrices=False)
    return Y @ Ub, s


def snapshot_blocks(S: np.ndarray, block: int = 1024) -> BlockSource:
    """Wrap an in-memory matrix as a :data:`BlockSource` (for tests and small runs)."""
    def source() -> Iterator[np.ndarray]:
        for j in range(0, S.shape[1], block):
            yield S[:, j:j + block]
    return source


def principal_angles(U1: np.ndarray, U2: np.ndarray) -> np.ndarray:
    """Principal angles (radians, ascending) between the column spaces of two bases."""
    import scipy.linalg as sla
    return sla.subspace_angles(U1, U2)[::-1]


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "snapshot": Str("velocity_increment", choices=("velocity_increment", "position", "velocity"),
                    help="snapshot type; the paper uses velocity increments v_{k+1} - v_k"),
    "tolerance": Float(5e-5, gt=0, lt=1, unit="1",
                       help="largest discarded fraction of snapshot energy (paper: 5e-5)"),
    "rank": Int(0, ge=0, help="basis size r; 0 chooses it from pod.tolerance"),
    "reference": Str("equilibrium", choices=("equilibrium", "settled"),
                     help="q_ref: the static equilibrium, or the state after "
                          "pod.settled_time of settling (the paper's code)"),
    "settled_time": Float(0.45, gt=0, unit="s", help="settling time for reference = 'settled'"),
    "svd": Str("auto", choices=("auto", "dense", "randomized"),
               help="SVD of the snapshot matrix; auto = randomized: streamed chunk by "
                    "chunk; dense: LAPACK on all snapshots in memory (a reference for "
                    "small builds)"),
}
OUTPUTS = CONTRACTS["pod"]


def _reference(p: dict, z: Any, dt: float) -> np.ndarray:
    if p["reference"] == "equilibrium":
        return np.asarray(z["q_equilibrium"][...])
    k = int(round(p["settled_time"] / dt))
    offsets = np.asarray(z["pod/state_offset"][...])
    u = np.asarray(z["pod/u"][:k])
    settling = (int(z["pod/segment_start"][0]) == START_REST and k < offsets[1]
                and u.shape[0] == k and not np.any(u))
    if not settling:
        raise StageError("pod.settled_time", f"{p['settled_time']} s is not inside the POD "
                         f"run's zero-input settling phase from rest; lower it or raise "
                         f"sample.settle_steps")
    return np.asarray(z["pod/q"][k])


#: The stored array of each snapshot type read row by row (velocity increments are formed
#: from ``pod/v``, see :func:`softrom.stages.snapshots.velocity_increments`).
_SNAPSHOT_ARRAYS = {"position": "pod/q", "velocity": "pod/v"}


def pod_snapshots(z: Any, kind: str, q_ref: np.ndarray,
                  on_block: Callable[[int], Any] | None = None) -> tuple[BlockSource, int]:
    """The POD run's snapshots as a :data:`BlockSource` read chunk by chunk.

    Parameters
    ----------
    z : zarr.Group
        The ``simulate`` artifact.
    kind : str
        ``pod.snapshot``: ``"velocity_increment"`` (mm/s), ``"position"`` (q - q_ref, mm)
        or ``"velocity"`` (mm/s).
    q_ref : ndarray, shape (3N,)
    on_block : callable, optional
        Called with the number of snapshots of every block read (progress).

    Returns
    -------
    source : BlockSource
        Yields (3N, b) column blocks of S.
    n : int
        Number of snapshots (columns of S).
    """
    if kind == "velocity_increment":
        n = int(z["pod/step_from"].shape[0])
    else:
        n = int(z[_SNAPSHOT_ARRAYS[kind]].shape[0])

    def source() -> Iterator[np.ndarray]:
        if kind == "velocity_increment":
            blocks = velocity_increments(z, "pod")
        else:
            blocks = rows(z[_SNAPSHOT_ARRAYS[kind]])
        for block in blocks:
            if on_block is not None:
                on_block(block.shape[0])
            yield (block - q_ref).T if kind == "position" else block.T
            del block                   # not kept while the next chunk is read
    return source, n


def run(ctx: StageContext) -> None:
    """POD basis of the POD run's snapshots and the output maps of the robot's nodes."""
    p = ctx.params["pod"]
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    q_ref = _reference(p, z, float(robot.dt))
    kind = p["snapshot"]
    n_dof = int(q_ref.shape[0])
    method = "dense" if p["svd"] == "dense" else "randomized"
    bar = ctx.progress(total=None, desc=f"pod ({method} SVD)")
    try:
        source, n = pod_snapshots(z, kind, q_ref, bar.update)
        if p["rank"] > 0 and p["rank"] > n:
            raise StageError("pod.rank", f"requested r = {p['rank']} but the POD run has only "
                             f"{n} snapshots; lower pod.rank or raise sample.pod_ramps/"
                             f"pod_steps")
        if method == "dense":
            res = pod_dense(np.hstack(list(source())), tolerance=p["tolerance"],
                            rank=p["rank"])
        else:
            res = pod_randomized(source, n_dof, tolerance=p["tolerance"], rank=p["rank"])
    finally:
        bar.close()
    U = res.basis
    measured = np.asarray(robot.measured_nodes, dtype=np.int64)
    C_z, z_ref = output_matrices(U, q_ref, np.array([robot.end_effector]))
    C_y, y_ref = output_matrices(U, q_ref, measured)
    ctx.write("basis", U, units="1")
    ctx.write("q_ref", q_ref, units="mm")
    ctx.write("singular_values", res.singular_values, units="snapshot units")
    ctx.write("energy_discarded", res.energy_discarded, units="1")
    ctx.write("C_z", C_z, units="1")
    ctx.write("z_ref", z_ref, units="mm/s, mm")
    ctx.write("C_y", C_y, units="1")
    ctx.write("y_ref", y_ref, units="mm/s, mm")
    ctx.attrs.update(snapshot=kind, robot_digest=robot.digest,
                     end_effector=int(robot.end_effector), measured_nodes=measured,
                     svd=res.method, reference=p["reference"], rank=res.rank)
    ctx.info.update(rank=res.rank, n_snapshots=int(n), svd=res.method,
                    energy_discarded=float(res.energy_discarded[res.rank])
                    if res.rank < res.energy_discarded.size else 0.0)


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"r = {i.get('rank')} from {i.get('n_snapshots')} snapshots ({i.get('svd')} SVD), "
            f"discarded energy {i.get('energy_discarded', float('nan')):.2e}")


STAGE = Stage("pod", run, inputs=("simulate",), table=TABLE, outputs=OUTPUTS, uses=("robot",),
              summary=summary, description="POD basis and output matrices")
