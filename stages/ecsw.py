"""Stage ``ecsw``: element weights of the hyper-reduced POD-Galerkin model (docs/method.md,
hyper-reduction).

Training states are taken evenly over the ``simulate`` stage's runs and projected on the POD
basis, q = q_ref + U Uᵀ (q^f − q_ref): the states the reduced model itself moves through. At
each the reduced elastic force of every element g_e = U_eᵀ f_e(q) (an r-vector) is computed
with the FEM's kernel; stacked over the snapshots they form G (n_snap · r × E), and the full
reduced force is b = G 1. Non-negative weights ξ ≥ 0 with ‖G ξ − b‖ ≤ τ ‖b‖ and few nonzeros
come from Lawson and Hanson's active-set NNLS stopped as soon as the tolerance is met
(:func:`greedy_nnls`); the elements with ξ_e > 0 and everything the reduced step needs
(:func:`softrom.core.hrom.reduced_model`) are the artifact. The fit's residual on as many
held-out states (midway between the training ones) says how well the weights generalise.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Float, Int, Str
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.store import Artifact

if TYPE_CHECKING:
    from softrom.core.hrom import ElementSet

__all__ = ["NNLSResult", "STAGE", "greedy_nnls", "reduced_element_forces", "relative_residual",
           "snapshot_states"]


class NNLSResult:
    """Sparse non-negative weights of :func:`greedy_nnls`.

    Attributes
    ----------
    weights : ndarray, shape (E,)
        ξ ≥ 0; most entries exactly 0.
    residual : float
        ‖G ξ − b‖ / ‖b‖ reached.
    iterations : int
        Elements added (including ones dropped again).
    """

    def __init__(self, weights: np.ndarray, residual: float, iterations: int) -> None:
        self.weights, self.residual, self.iterations = weights, residual, iterations

    @property
    def support(self) -> np.ndarray:
        """Indices of the elements with ξ_e > 0, ascending."""
        return np.flatnonzero(self.weights > 0)


def greedy_nnls(G: np.ndarray, b: np.ndarray, tolerance: float,
                max_elements: int | None = None) -> NNLSResult:
    """Lawson–Hanson NNLS on min ‖G ξ − b‖, ξ ≥ 0, stopped once ‖G ξ − b‖ ≤ τ ‖b‖.

    Each outer iteration adds the element of largest [Gᵀ (b − G ξ)]_e (the steepest descent
    of the residual among the inactive ones), solves the least-squares problem on the active
    set (normal equations of the active columns: the Gram matrix grows one column per
    iteration, so no iteration touches G more than once), and steps back towards the last
    feasible ξ while a weight would turn negative, dropping the weights that reach 0.

    Parameters
    ----------
    G : ndarray, shape (n, E)
        One column per element.
    b : ndarray, shape (n,)
    tolerance
        τ in (0, 1).
    max_elements
        Stop (with the residual reached) when this many are active; default E.

    Returns
    -------
    NNLSResult
    """
    n, E = G.shape
    limit = E if max_elements is None else min(int(max_elements), E)
    Gtb = G.T @ b
    bb = float(b @ b)
    target = (tolerance**2) * bb
    xi = np.zeros(E)
    active: list[int] = []
    gram = np.zeros((E, 0))                          # G.T @ G[:, active]
    w = Gtb.copy()                                   # G.T (b - G xi)
    res2 = bb
    iterations = 0
    while res2 > target and len(active) < limit:
        w_in = w.copy()
        w_in[active] = -np.inf
        e = int(np.argmax(w_in))
        if w_in[e] <= 0:
            break                                    # optimal: no descent left
        iterations += 1
        active.append(e)
        gram = np.hstack([gram, G.T @ G[:, e:e + 1]])
        while True:
            P = np.asarray(active)
            A = gram[P]                              # (p, p) Gram matrix of the active set
            z = np.linalg.lstsq(A, Gtb[P], rcond=None)[0]
            if np.all(z > 0):
                xi[P] = z
                break
            neg = z <= 0
            old = xi[P]
            step = np.min(old[neg] / (old[neg] - z[neg]))
            xi[P] = old + step * (z - old)
            keep = xi[P] > 1e-14 * max(1.0, float(np.abs(xi[P]).max()))
            xi[P[~keep]] = 0.0
            active = [int(j) for j in P[keep]]
            gram = gram[:, keep]
            if not active:
                break
        P = np.asarray(active, dtype=np.int64)
        w = Gtb - gram @ xi[P]
        # ‖b − G ξ‖² = bᵀb − 2 ξᵀ Gᵀ b + ξᵀ GᵀG ξ over the active set
        res2 = max(bb - 2.0 * float(xi[P] @ Gtb[P]) + float(xi[P] @ (gram[P] @ xi[P])), 0.0)
    return NNLSResult(xi, float(np.sqrt(res2 / bb)) if bb > 0 else 0.0, iterations)


def relative_residual(G: np.ndarray, b: np.ndarray, weights: np.ndarray) -> float:
    """‖G ξ − b‖ / ‖b‖, computed directly."""
    return float(np.linalg.norm(G @ weights - b) / np.linalg.norm(b))


def snapshot_states(n_states: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` training states evenly over ``n_states`` and ``count`` held-out ones midway.

    Returns
    -------
    train, heldout : ndarray of int, each (count,) (fewer if the run is short), ascending.
    """
    edges = np.linspace(0, n_states, 2 * count + 1)
    pick = np.unique(np.minimum(edges[:-1].astype(np.int64), n_states - 1))
    return pick[0::2], pick[1::2]


def reduced_element_forces(elements: ElementSet, basis: np.ndarray, q_ref: np.ndarray,
                           states: np.ndarray) -> np.ndarray:
    """The ECSW matrix block of some full-order states: g_e = U_eᵀ f_e(q) stacked.

    Parameters
    ----------
    elements : ElementSet
        All elements, global nodes, weights 1.
    basis : ndarray, shape (3N, r)
    q_ref : ndarray, shape (3N,)
    states : ndarray, shape (s, 3N)
        Full-order positions, mm; they are projected on the basis first.

    Returns
    -------
    ndarray, shape (s · r, E)
        Rows snapshot-major (snapshot i's r rows together), mN.
    """
    r = basis.shape[1]
    rows = basis.reshape(-1, 3, r)
    out = np.empty((len(states) * r, len(elements)))
    for i, q in enumerate(states):
        x = (q_ref + basis @ (basis.T @ (q - q_ref))).reshape(-1, 3)
        out[i * r:(i + 1) * r] = elements.reduced_forces(x, rows)
    return out


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "tolerance": Float(0.01, gt=0, lt=1, unit="1",
                       help="relative residual |G xi - b| / |b| of the weight fit on the "
                            "training snapshots (SOFA's tolGIE; smaller keeps more elements)"),
    "snapshots": Int(200, ge=2, help="training states, evenly over the runs (as many "
                                     "held-out states midway between them)"),
    "runs": Str("both", choices=("pod", "tpwl", "both"),
                help="simulate runs the training states come from"),
}
OUTPUTS = CONTRACTS["ecsw"]

#: Snapshots per resumable chunk of the force matrix.
CHUNK = 25


def _chunk(task: dict[str, Any]) -> dict[str, np.ndarray]:
    """Worker: the rows of G of a block of states (read from the simulate artifact)."""
    import zarr
    from softrom.core.hrom import element_set

    elements, _ = element_set(task["robot"])
    array = zarr.open_group(task["zarr"], mode="r")[f"{task['run']}/q"]
    q = np.asarray(array.get_orthogonal_selection((task["states"], slice(None))))
    return {"G": reduced_element_forces(elements, task["basis"], task["q_ref"], q)}


def _blocks(z: Any, runs: tuple[str, ...], count: int
            ) -> tuple[list[tuple[str, np.ndarray]], int]:
    """(run, states) blocks of at most CHUNK states, the training states' blocks first, then
    the held-out ones'; ``count`` split over the runs in proportion to their lengths.

    Returns the blocks and the number of training blocks.
    """
    sizes = {run: int(z[f"{run}/q"].shape[0]) for run in runs}
    total = sum(sizes.values())
    out: list[tuple[str, np.ndarray]] = []
    n_train = 0
    for kind in (0, 1):
        for run in runs:
            n = max(1, round(count * sizes[run] / total))
            states = snapshot_states(sizes[run], n)[kind]
            out += [(run, states[a:a + CHUNK]) for a in range(0, len(states), CHUNK)]
        if kind == 0:
            n_train = len(out)
    return out, n_train


def run(ctx: StageContext) -> None:
    """Fit the element weights and store the hyper-reduced model."""
    # the element kernels (numba) are imported when the stage runs, not when keys are stated
    from softrom.core.hrom import element_set, reduced_model
    from softrom.fem._blas import single_threaded

    p = ctx.params["ecsw"]
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    with ctx.inputs["pod"].h5() as f:
        U, q_ref = f["basis"][()], f["q_ref"][()]
    runs = ("pod", "tpwl") if p["runs"] == "both" else (p["runs"],)
    blocks, split = _blocks(z, runs, p["snapshots"])
    where = str(ctx.inputs["simulate"].path / "data.zarr")
    tasks = [{"robot": robot, "basis": U, "q_ref": q_ref, "zarr": where, "run": run_,
              "states": states} for run_, states in blocks]
    names = [f"{run_}-{int(states[0]):07d}-{i:04d}" for i, (run_, states) in enumerate(blocks)]
    parts: dict[int, np.ndarray] = {}

    def keep(i: int, arrays: dict[str, np.ndarray]) -> None:
        # the held-out blocks stay in the chunk area until the weights are known: only the
        # training half of the force matrix is ever in memory
        if i < split:
            parts[i] = arrays["G"]

    started = time.perf_counter()
    ctx.map_chunks(_chunk, tasks, names, keep, desc="ecsw forces")
    t_forces = time.perf_counter() - started
    elements, _ = element_set(robot)
    G = np.vstack([parts.pop(i) for i in range(split)])
    n_train = sum(len(s) for _, s in blocks[:split])
    b = G.sum(axis=1)
    started = time.perf_counter()
    # one matrix-vector product and one small solve per iteration: waking BLAS threads for
    # each costs more than the products
    with single_threaded():
        fit = greedy_nnls(G, b, p["tolerance"])
    t_fit = time.perf_counter() - started
    if fit.residual > p["tolerance"]:
        raise StageError("ecsw.tolerance", f"the weight fit stopped at a relative residual "
                         f"{fit.residual:.3g} above the tolerance {p['tolerance']:g} with "
                         f"{fit.support.size} of {len(elements)} elements; raise it")
    kept = fit.support
    weights = fit.weights[kept]
    del G
    r2 = b2 = 0.0
    for name in names[split:]:
        G_held = ctx.chunks.load(name)["G"]
        b_held = G_held.sum(axis=1)
        r2 += float(np.sum((G_held @ fit.weights - b_held) ** 2))
        b2 += float(b_held @ b_held)
    held = float(np.sqrt(r2 / b2))
    model = reduced_model(robot, U, q_ref, elements.subset(kept, weights))
    ctx.write("elements", kept, units="1")
    ctx.write("weights", weights, units="1")
    units = {"node_basis": "1", "node_ref": "mm", "active_nodes": "1", "element_nodes": "1",
             "element_grads": "1/mm", "element_volume": "mm^3", "element_p_local": "mm",
             "element_lame": "kPa", "mass": "kg", "force0": "mN", "spring": "mN/mm",
             "pull_points": "mm"}
    for name, array in model.arrays().items():
        ctx.write(name, array, units=units.get(name, "1"))
    ctx.write("rest_state", U.T @ (np.asarray(robot.points).ravel() - q_ref), units="mm")
    ctx.attrs.update(tolerance=p["tolerance"], residual=fit.residual, heldout_residual=held,
                     n_elements=len(elements), n_snapshots=n_train, dt=float(robot.dt),
                     rayleigh_mass=float(robot.rayleigh_mass),
                     rayleigh_stiffness=float(robot.rayleigh_stiffness),
                     robot_digest=robot.digest)
    ctx.info.update(elements_kept=int(kept.size), elements=len(elements),
                    active_nodes=model.n_nodes, modes=model.n_modes, residual=fit.residual,
                    heldout_residual=held, n_snapshots=n_train, forces_s=round(t_forces, 3),
                    fit_s=round(t_fit, 3))


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"{i.get('elements_kept')} of {i.get('elements')} elements, r = {i.get('modes')}; "
            f"residual {i.get('residual', float('nan')):.3g} (held out "
            f"{i.get('heldout_residual', float('nan')):.3g})")


STAGE = Stage("ecsw", run, inputs=("simulate", "pod"), table=TABLE, outputs=OUTPUTS,
              uses=("robot",), summary=summary,
              description="ECSW element weights of the hyper-reduced POD-Galerkin model")
