"""Stage ``pod``: proper orthogonal decomposition of the snapshots (method.md §3).

Snapshots are the columns of S (3N x n). The basis is the leading r left singular vectors;
r is either fixed or the smallest r whose discarded energy
``sum_{j>=r} s_j^2 / sum_j s_j^2`` is at most the tolerance.

Two SVDs:

* ``dense`` — LAPACK thin SVD of the whole matrix (all singular values).
* ``randomized`` — a streamed randomized range finder (Halko, Martinsson & Tropp 2011,
  Alg. 4.4 with power iterations): it reads S block by block, so the snapshot matrix never
  has to be in memory; the target rank grows until the requested energy is captured. The
  total energy is accumulated exactly while streaming, so the energy curve of the computed
  singular values is exact; singular values beyond the computed ones are not known.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from softrom.stages.errors import StageError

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

    Each pass over the snapshots calls ``source()`` once; a sketch of target rank k costs
    ``2 + 2 * power_iterations`` passes. If the captured energy does not meet the tolerance,
    k doubles.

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
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((n, ell))

    def times(Z: np.ndarray) -> np.ndarray:          # S @ Z, Z (n, ell)
        out = np.zeros((n_dof, Z.shape[1]))
        j = 0
        for block in source():
            out += block @ Z[j:j + block.shape[1]]
            j += block.shape[1]
        return out

    def transpose_times(Y: np.ndarray) -> np.ndarray:  # S.T @ Y, Y (3N, ell)
        parts = [block.T @ Y for block in source()]
        return np.vstack(parts)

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


def output_matrices(basis: np.ndarray, q_ref: np.ndarray, nodes: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Reduced output map of the nodes' [v; q] (method.md §7).

    For y = [v_nodes (3k); q_nodes (3k)] and x = [v; q] reduced:
    ``y = C x + y_ref`` with ``C = blkdiag(P U, P U)`` and ``y_ref = [0; P q_ref]``, P the
    row selection of the nodes' dofs.

    Parameters
    ----------
    basis : ndarray, shape (3N, r)
    q_ref : ndarray, shape (3N,)
        mm.
    nodes : ndarray of int, shape (k,)

    Returns
    -------
    C : ndarray, shape (6k, 2r)
    y_ref : ndarray, shape (6k,)
        mm/s (zeros) then mm.
    """
    nodes = np.atleast_1d(np.asarray(nodes, dtype=np.int64))
    rows = (3 * nodes[:, None] + np.arange(3)[None, :]).ravel()
    k3, r = rows.size, basis.shape[1]
    C = np.zeros((2 * k3, 2 * r))
    C[:k3, :r] = basis[rows]
    C[k3:, r:] = basis[rows]
    y_ref = np.concatenate([np.zeros(k3), q_ref[rows]])
    return C, y_ref


def project(basis: np.ndarray, q: np.ndarray, v: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Reduced states x = [U^T v; U^T (q - q_ref)] of full states.

    Parameters
    ----------
    q, v : ndarray, shape (T, 3N) or (3N,)

    Returns
    -------
    ndarray, shape (T, 2r) or (2r,)
    """
    q = np.asarray(q)
    v = np.asarray(v)
    return np.concatenate([v @ basis, (q - q_ref) @ basis], axis=-1)


def principal_angles(U1: np.ndarray, U2: np.ndarray) -> np.ndarray:
    """Principal angles (radians, ascending) between the column spaces of two bases."""
    return sla.subspace_angles(U1, U2)[::-1]
