"""Stage ``ecsw``: element weights of the hyper-reduced POD-Galerkin model (docs/method.md,
hyper-reduction).

The basis is the ``pod`` stage's, or with ``ecsw.modes`` an own POD of the same snapshots
(:func:`own_basis`). Training states are taken evenly over the ``simulate`` stage's runs and
projected on the basis, q = q_ref + U Uᵀ (q^f − q_ref): the states the reduced model itself
moves through; the static equilibrium is projected alike. At each the reduced elastic force of
every element g_e = U_eᵀ f_e(q) (an r-vector) is computed with the FEM's kernel. The fit's rows
are every state's force increment from the equilibrium, scaled to norm 1
(:func:`increment_rows`; held in float32, the difference taken in float64 and every product
with them accumulated in float64, so that the stage's largest array takes half the memory),
and the reduced force at the equilibrium itself as equalities: non-negative weights ξ ≥ 0
with ‖Ĝ ξ − b̂‖ ≤ τ ‖b̂‖, G_eq ξ = b_eq and few nonzeros come from Lawson and Hanson's
active-set NNLS stopped as soon as the tolerance is met (:func:`greedy_nnls`); the
elements with ξ_e > 0 and everything the reduced step needs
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

__all__ = ["NNLSResult", "STAGE", "TABLE", "fit_model", "greedy_nnls", "increment_rows",
           "own_basis", "reduced_element_forces", "relative_residual", "snapshot_states"]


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
    exact_residual : float
        ‖C ξ − d‖ / ‖d‖ of the rows fitted as equalities (0 without them).
    """

    def __init__(self, weights: np.ndarray, residual: float, iterations: int,
                 exact_residual: float = 0.0) -> None:
        self.weights, self.residual, self.iterations = weights, residual, iterations
        self.exact_residual = exact_residual

    @property
    def support(self) -> np.ndarray:
        """Indices of the elements with ξ_e > 0, ascending."""
        return np.flatnonzero(self.weights > 0)


#: Weight of the rows fitted as equalities, relative to ‖b‖ / ‖d‖: large enough that the
#: active set matches them first (to ~1e-8 relative on the Diamond), small enough that the
#: Gram matrix keeps the training rows' digits.
EXACT_WEIGHT = 100.0


def greedy_nnls(G: np.ndarray, b: np.ndarray, tolerance: float,
                max_elements: int | None = None,
                exact: tuple[np.ndarray, np.ndarray] | None = None) -> NNLSResult:
    """Lawson–Hanson NNLS on min ‖G ξ − b‖, ξ ≥ 0, stopped once ‖G ξ − b‖ ≤ τ ‖b‖.

    Each outer iteration adds the element of largest [Gᵀ (b − G ξ)]_e (the steepest descent
    of the residual among the inactive ones), solves the least-squares problem on the active
    set (normal equations of the active columns: the Gram matrix grows one column per
    iteration, so no iteration touches G more than once), and steps back towards the last
    feasible ξ while a weight would turn negative, dropping the weights that reach 0.

    Parameters
    ----------
    G : ndarray, shape (n, E), float64 or float32, C-contiguous
        One column per element. Only products with it are formed (in float64), never a
        copy: a float32 G fits in half the memory.
    b : ndarray, shape (n,)
    tolerance
        τ in (0, 1).
    max_elements
        Stop (with the residual reached) when this many are active; default E.
    exact : (C, d), shapes (n_c, E), (n_c,), optional
        Rows to reproduce as equalities, C ξ = d: appended to G, b with the weight
        :data:`EXACT_WEIGHT` ‖b‖ / ‖d‖, so that they dominate the descent, and left out of
        the residual that stops the fit.

    Returns
    -------
    NNLSResult
    """
    from softrom.core.nnls import transposed_product

    n, E = G.shape
    # the equality rows enter only through Gᵀb and the Gram columns (G is not copied)
    C, d = exact if exact is not None else (np.zeros((0, E)), np.zeros(0))
    w2 = (EXACT_WEIGHT * float(np.linalg.norm(b)) / float(np.linalg.norm(d))) ** 2 \
        if exact is not None else 0.0
    limit = E if max_elements is None else min(int(max_elements), E)
    Gtb = transposed_product(G, b) + w2 * (C.T @ d)
    bb = float(b @ b)
    bb_all = bb + w2 * float(d @ d)
    xi = np.zeros(E)
    active: list[int] = []
    # G.T @ G[:, active] in its first len(active) columns, grown by half when full: never
    # re-stacked per iteration (on a fine mesh a column has 10⁵ entries)
    gram = np.empty((E, min(limit, 64)))
    w_desc = Gtb.copy()                              # G.T (b - G xi)
    res = 1.0 if bb > 0 else 0.0
    iterations = 0
    while res > tolerance and len(active) < limit:
        w_in = w_desc.copy()
        w_in[active] = -np.inf
        e = int(np.argmax(w_in))
        if w_in[e] <= 0:
            break                                    # optimal: no descent left
        iterations += 1
        p = len(active)
        if p == gram.shape[1]:
            grown = np.empty((E, min(limit, p + max(p // 2, 1))))
            grown[:, :p] = gram
            gram = grown
        gram[:, p] = transposed_product(G, G[:, e]) + w2 * (C.T @ C[:, e])
        active.append(e)
        while True:
            P = np.asarray(active)
            A = gram[P, :len(P)]                     # (p, p) Gram matrix of the active set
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
            gram[:, :len(active)] = gram[:, :len(P)][:, keep]
            if not active:
                break
        P = np.asarray(active, dtype=np.int64)
        A = gram[P, :len(P)]
        w_desc = Gtb - gram[:, :len(P)] @ xi[P]
        # ‖b − G ξ‖² = bᵀb − 2 ξᵀ Gᵀ b + ξᵀ GᵀG ξ over the active set, less the equality
        # rows' share (they do not count towards the tolerance)
        res2 = bb_all - 2.0 * float(xi[P] @ Gtb[P]) + float(xi[P] @ (A @ xi[P]))
        if exact is not None:
            res2 -= w2 * float(np.sum((C[:, P] @ xi[P] - d) ** 2))
        res = float(np.sqrt(max(res2, 0.0) / bb))
    exact_res = float(np.linalg.norm(C @ xi - d) / np.linalg.norm(d)) if exact is not None \
        else 0.0
    return NNLSResult(xi, res, iterations, exact_res)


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


def increment_rows(G: np.ndarray, g_eq: np.ndarray, floor: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The fit's rows: each state's force increment from the equilibrium, scaled to norm 1.

    State i's block (G_i − G_eq) / s_i with s_i = max(‖b_i − b_eq‖, floor), b = G 1: every
    state weighs alike, however far it is from the equilibrium (unscaled, the few
    large-tension states dominate ‖b‖ and the small deflections are fitted worst).

    Parameters
    ----------
    G : ndarray, shape (s · r, E)
        :func:`reduced_element_forces` of s states; overwritten with the result.
    g_eq : ndarray, shape (r, E)
        The same at the equilibrium.
    floor : float
        Lowest scale, mN (states at the equilibrium itself).

    Returns
    -------
    G, b : ndarray, shapes (s · r, E), (s · r,)
    """
    r, E = g_eq.shape
    blocks = G.reshape(-1, r, E)
    blocks -= g_eq
    b = blocks.sum(axis=2)
    scale = 1.0 / np.maximum(np.linalg.norm(b, axis=1), floor)
    blocks *= scale[:, None, None]
    return G, (b * scale[:, None]).ravel()


def own_basis(z: Any, kind: str, q_ref: np.ndarray, modes: int, table: str = "ecsw"
              ) -> np.ndarray:
    """``modes`` POD modes of the POD run's snapshots of the pod stage's kind, about q_ref.

    Returns
    -------
    ndarray, shape (3N, modes)
        Orthonormal columns; its first columns span the pod stage's basis when that has
        fewer modes (the same snapshots and SVD).
    """
    from softrom.stages.pod import pod_randomized, pod_snapshots

    source, n = pod_snapshots(z, kind, q_ref)
    if modes > n:
        raise StageError(f"{table}.modes", f"{modes} modes asked for but the POD run has "
                         f"only {n} snapshots; lower {table}.modes")
    return pod_randomized(source, q_ref.size, rank=modes).basis


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "tolerance": Float(0.01, gt=0, lt=1, unit="1",
                       help="relative residual of the weight fit on the training snapshots "
                            "(their force increments from the equilibrium, each of norm 1); "
                            "smaller keeps more elements"),
    "snapshots": Int(200, ge=2, help="training states, evenly over the runs (as many "
                                     "held-out states midway between them)"),
    "runs": Str("both", choices=("pod", "tpwl", "both"),
                help="simulate runs the training states come from"),
    "modes": Int(0, ge=0, help="basis of the model: 0 the pod stage's, r > 0 an own POD of r "
                               "modes of the same snapshots (a plant needs more modes than "
                               "a TPWL controller)"),
}
OUTPUTS = CONTRACTS["ecsw"]

#: Snapshots per resumable chunk of the force matrix.
CHUNK = 25

#: Scale floor of a state's force increment, relative to the largest one (states at rest).
FLOOR = 1e-3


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
    """Fit the element weights and store the hyper-reduced model of ``[ecsw]``."""
    fit_model(ctx, "ecsw")


def fit_model(ctx: StageContext, table: str) -> None:
    """Fit the element weights with the keys of ``table`` and store the model."""
    # the element kernels (numba) are imported when the stage runs, not when keys are stated
    from softrom.core.hrom import element_set, reduced_model
    from softrom.fem._blas import single_threaded

    p = ctx.params[table]
    robot = ctx.config.robot
    z = ctx.inputs["simulate"].zarr()
    with ctx.inputs["pod"].h5() as f:
        U, q_ref, kind = f["basis"][()], f["q_ref"][()], str(f.attrs["snapshot"])
    if p["modes"]:
        U = own_basis(z, kind, q_ref, p["modes"], table)
    runs = ("pod", "tpwl") if p["runs"] == "both" else (p["runs"],)
    blocks, split = _blocks(z, runs, p["snapshots"])
    where = str(ctx.inputs["simulate"].path / "data.zarr")
    tasks = [{"robot": robot, "basis": U, "q_ref": q_ref, "zarr": where, "run": run_,
              "states": states} for run_, states in blocks]
    names = [f"{run_}-{int(states[0]):07d}-{i:04d}" for i, (run_, states) in enumerate(blocks)]
    started = time.perf_counter()
    elements, _ = element_set(robot)
    q_eq = np.asarray(z["q_equilibrium"][...])
    g_eq = reduced_element_forces(elements, U, q_ref, q_eq[None])
    b_eq = g_eq.sum(axis=1)
    r, n_el = U.shape[1], len(elements)
    first = np.cumsum([0] + [len(s) for _, s in blocks[:split]])
    n_train = int(first[-1])
    # the training rows, as float32 force increments from the equilibrium (the difference is
    # taken in float64 first): the largest array of any stage on a fine mesh, held once
    G = np.empty((n_train * r, n_el), dtype=np.float32)
    norms = np.empty(n_train)

    def keep(i: int, arrays: dict[str, np.ndarray]) -> None:
        # the held-out blocks stay in the chunk area until the weights are known
        if i < split:
            increments = arrays["G"].reshape(-1, r, n_el)
            if not increments.flags.writeable:
                increments = increments.copy()
            increments -= g_eq
            norms[first[i]:first[i + 1]] = np.linalg.norm(increments.sum(axis=2), axis=1)
            G[first[i] * r:first[i + 1] * r] = increments.reshape(-1, n_el)

    ctx.map_chunks(_chunk, tasks, names, keep, desc="ecsw forces")
    t_forces = time.perf_counter() - started
    floor = FLOOR * float(norms.max())
    by_state = G.reshape(n_train, r, n_el)
    for i, scale in enumerate(1.0 / np.maximum(norms, floor)):
        by_state[i] *= np.float32(scale)
    # b = G 1 of the rounded rows themselves, so that the fit is exact for the matrix it has
    b = G.sum(axis=1, dtype=np.float64)
    started = time.perf_counter()
    # one matrix-vector product and one small solve per iteration: waking BLAS threads for
    # each costs more than the products
    with single_threaded():
        fit = greedy_nnls(G, b, p["tolerance"], exact=(g_eq, b_eq))
    t_fit = time.perf_counter() - started
    if fit.residual > p["tolerance"]:
        raise StageError(f"{table}.tolerance", f"the weight fit stopped at a relative residual "
                         f"{fit.residual:.3g} above the tolerance {p['tolerance']:g} with "
                         f"{fit.support.size} of {len(elements)} elements; raise it")
    kept = fit.support
    weights = fit.weights[kept]
    G = by_state = None                           # freed before the held-out rows are read
    r2 = b2 = 0.0
    for name in names[split:]:
        G_held, b_held = increment_rows(ctx.chunks.load(name)["G"], g_eq, floor)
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
                    equilibrium_residual=fit.exact_residual, heldout_residual=held,
                    n_snapshots=n_train, forces_s=round(t_forces, 3), fit_s=round(t_fit, 3))


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"{i.get('elements_kept')} of {i.get('elements')} elements, r = {i.get('modes')}; "
            f"residual {i.get('residual', float('nan')):.3g} (held out "
            f"{i.get('heldout_residual', float('nan')):.3g})")


STAGE = Stage("ecsw", run, inputs=("simulate", "pod"), table=TABLE, outputs=OUTPUTS,
              uses=("robot",), summary=summary,
              description="ECSW element weights of the hyper-reduced POD-Galerkin model")

