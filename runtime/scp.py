"""The tracking OCP as a condensed QP on one persistent solver object, and the SCP around it.

The OCP (docs/method.md, condensed QP and SCP) over a horizon of T steps::

    min  sum_{j=1..T} |p_j - p_d,j|_Q^2 + sum_{j<T} |u_j|_R^2 + rho * sum(s)
    s.t. x_{j+1} = A_j x_j + B_j u_j + d_j,   x_0 given
         u_min <= u_j <= u_max
         lo - s_j <= p_j <= hi + s_j,  s_j >= 0          (j = 1..T, exact-penalty slacks)
         |x_j - xbar_j| <= radius * scale                (trust region, SCP only)

with p_j = C_p x_j + p_ref the end effector's k tracked coordinates (``control.track``). The
states are eliminated (the "condensed" form): x_j is affine in the inputs, so the QP has only
T m inputs and k T slacks as variables. One solver object lives as long as the QP and is only
updated by values: OSQP (ADMM on the sparse form, whose pattern causality fixes: ``Px``,
``Ax``, ``q``, ``l``, ``u``), DAQP (a dual active-set method on the dense form, warm-started
from the previous call's working set) or the compiled primal active set of
:mod:`softrom.runtime.activeset` (the slacks eliminated into its exact-penalty objective,
started from the inputs given). All solve the same problem.

At these sizes (a few knots, tens of states) the loops cost more in the interpreter than in
arithmetic, so the PWA rollout, the condensing recurrences and an SCP step's sizes
and costs are compiled (numba), each with the operations numpy performs in numpy's order
(the same BLAS products, numpy's pairwise sums): the plans are those of the numpy
expressions bit for bit. The kernels release the GIL, so a plan made in a worker thread
(``controller_for(..., realtime=True)``) leaves the feedback thread free while they run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numba as nb
import numpy as np
import osqp
import scipy.sparse as sp
from softrom.runtime.activeset import ACTIVE_SET_STATUS, solve_with_slacks
from softrom.runtime.model import ReducedModel
from softrom.runtime.settings import QP_SOLVERS, ControlSettings

__all__ = ["QP_SOLVERS", "QPResult", "SCP", "SCPResult", "TrackingQP"]

_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)


@dataclass
class QPResult:
    """One QP solve.

    Attributes
    ----------
    u : ndarray, shape (T, m)
        Inputs (mN).
    X : ndarray, shape (T + 1, n)
        States predicted by the affine models the QP was built on.
    slack : ndarray, shape (T, k)
        Output-constraint violation the QP needed (mm).
    ok : bool
        The solver reported an optimal solution (OSQP "solved", DAQP exit flag 1; OSQP's
        "solved inaccurate" counts as failed).
    status : str
        The solver's own word for the outcome.
    iterations : int
        ADMM iterations (OSQP) or working-set changes (DAQP).
    seconds : float
        Wall time of the solver's update (or set-up) and solve.
    """

    u: np.ndarray
    X: np.ndarray
    slack: np.ndarray
    ok: bool
    status: str
    iterations: int
    seconds: float


def _vector(a: np.ndarray) -> np.ndarray:
    """``a`` as the compiled kernels take it: float, C order, writable (one numba type per
    argument, compiled before the first call); copied only when it is not already."""
    return np.require(a, dtype=float, requirements=("C", "W"))


@nb.njit(cache=True, nogil=True)
def _condense(x0: np.ndarray, A: np.ndarray, Bs: np.ndarray, d: np.ndarray, f: np.ndarray,
              G: np.ndarray, gain: bool) -> None:  # pragma: no cover - compiled
    """The states' affine dependence on the inputs, x_j = G_j w + f_j, in place: the free
    response ``f`` (T + 1, n) from ``x0`` and, with ``gain``, ``G`` (T + 1, n, T m) of the
    scaled inputs' maps ``Bs`` (T, n, m). The matrix products are the BLAS's, as numpy's
    ``@`` calls them: the same numbers bit for bit."""
    T, m = Bs.shape[0], Bs.shape[2]
    f[0] = x0
    for j in range(T):
        f[j + 1] = np.dot(A[j], f[j]) + d[j]
    if gain:
        G[0] = 0.0
        for j in range(T):
            G[j + 1] = np.dot(A[j], G[j])
            G[j + 1, :, j * m:(j + 1) * m] = Bs[j]


@nb.njit(cache=True, nogil=True)
def _output_rows(C: np.ndarray, G: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """The tracked outputs' rows E (T, k, T m), E_j = C G_j for j = 1..T: the products
    summed in the order of ``np.einsum("pi,jiu->jpu", C, G[1:])``, so the same numbers."""
    T, n, nu = G.shape[0] - 1, G.shape[1], G.shape[2]
    k = C.shape[0]
    E = np.zeros((T, k, nu))
    for j in range(T):
        for p in range(k):
            for i in range(n):
                c = C[p, i]
                for u in range(nu):
                    E[j, p, u] += c * G[j + 1, i, u]
    return E


class TrackingQP:
    """The condensed tracking QP with a fixed sparsity pattern on one solver object.

    Parameters
    ----------
    n, m, horizon : int
        State size, number of inputs, horizon T.
    C_p : ndarray, shape (k, n)
    p_ref : ndarray, shape (k,)
        Tracked output p = C_p x + p_ref (mm), one row per tracked coordinate.
    q_weight : float
        Weight on every tracked output (per mm²).
    r_weight : float
        Input weight (per mN²).
    u_min, u_max : float or ndarray, shape (m,)
        Input box (mN).
    p_lo, p_hi : ndarray, shape (k,)
        Output box (mm), softened with exact-penalty slacks; ``-inf`` / ``inf``: unbounded.
    slack_penalty : float
        l1 penalty per mm of violation per knot.
    state_scale : ndarray, shape (n,), optional
        Per-state scale of the trust region; ``None``: no trust-region rows at all.
    trust_states : ndarray of int, optional
        States the trust region bounds (default all).
    solver : {"activeset", "daqp", "osqp", "auto"}
        The backend (:data:`QP_SOLVERS`; ``control.qp_solver``); ``"auto"``: the active set
        when there is a trust region as a penalty (``state_scale``: the QPs of TPWL + SCP
        and HROM + SCP, whose Hessian changes at every solve, so a solver that keeps a
        factorisation would factorise anew each time), DAQP for one as constraint rows,
        OSQP without one (docs/method.md, the solvers compared per controller).
    eps : float
        OSQP's absolute and relative tolerance (DAQP, an active-set method, solves to its
        own feasibility tolerance).
    max_iter : int
        Iterations per solve, at most: ADMM iterations (OSQP) or working-set changes (DAQP,
        the active set).

    Attributes
    ----------
    setups : int
        How many times the solver object was set up (1 for the object's whole life).
    """

    def __init__(self, n: int, m: int, horizon: int, C_p: np.ndarray, p_ref: np.ndarray, *,
                 q_weight: float, r_weight: float, u_min: float | np.ndarray,
                 u_max: float | np.ndarray, p_lo: np.ndarray, p_hi: np.ndarray,
                 slack_penalty: float, state_scale: np.ndarray | None = None,
                 trust_states: np.ndarray | None = None, trust_mode: str = "penalty",
                 trust_weight: float = 100.0, solver: str = "daqp", eps: float = 1e-4,
                 max_iter: int = 4000) -> None:
        if trust_mode not in ("penalty", "constraint"):
            raise ValueError(f"trust_mode: 'penalty' or 'constraint', got {trust_mode!r}")
        if solver == "auto":
            solver = ("osqp" if state_scale is None
                      else "activeset" if trust_mode == "penalty" else "daqp")
        if solver not in QP_SOLVERS:
            raise ValueError(f"solver: one of {', '.join(map(repr, QP_SOLVERS))} or 'auto', "
                             f"got {solver!r}")
        T = horizon
        self.n, self.m, self.T = n, m, T
        self.C_p = np.array(C_p, dtype=float, ndmin=2)
        self.C_p.setflags(write=False)
        self.p_ref = np.atleast_1d(np.asarray(p_ref, dtype=float))
        self.k = k = self.C_p.shape[0]
        if self.p_ref.shape != (k,) or np.shape(p_lo) != (k,) or np.shape(p_hi) != (k,):
            raise ValueError(f"C_p has {k} rows (tracked outputs) but p_ref, p_lo, p_hi have "
                             f"shapes {self.p_ref.shape}, {np.shape(p_lo)}, {np.shape(p_hi)}")
        self.Q = float(q_weight)
        self.u_min = np.broadcast_to(np.asarray(u_min, float), (m,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, float), (m,)).copy()
        # Inputs are scaled to O(1) (u = u_scale * w) so OSQP's tolerances mean the same
        # on inputs and slacks.
        self.u_scale = np.maximum(np.maximum(np.abs(self.u_min), np.abs(self.u_max)), 1.0)
        self.R_w = 2.0 * r_weight * np.tile(self.u_scale ** 2, T)
        self.p_lo = np.asarray(p_lo, dtype=float)
        self.p_hi = np.asarray(p_hi, dtype=float)
        self._p_lo_T, self._p_hi_T = np.tile(self.p_lo, T), np.tile(self.p_hi, T)
        self.trust = state_scale is not None
        self.trust_mode = trust_mode
        self.trust_weight = float(trust_weight)
        # Only the constraint mode needs rows; the penalty lives in P and q.
        self.trust_rows = self.trust and trust_mode == "constraint"
        if trust_states is None:
            trust_states = np.arange(n)
        self.trust_states = np.asarray(trust_states, dtype=np.intp)
        # A run of consecutive states (the positions q) indexes as a view, not a copy.
        ts = self.trust_states
        self._ts = (slice(int(ts[0]), int(ts[-1]) + 1) if ts.size and np.array_equal(
            ts, np.arange(ts[0], ts[-1] + 1)) else ts)
        self.scale = (None if state_scale is None
                      else np.asarray(state_scale, float)[self.trust_states])
        nu, ns = T * m, k * T
        self.nu, self.ns = nu, ns
        self.nv = nu + ns
        n_tr = self.trust_states.size * T if self.trust_rows else 0
        self.nc = nu + ns + 2 * ns + n_tr

        # Causal masks: x_j (j = 1..T) depends on u_0..u_{j-1} only.
        causal = np.zeros((T, nu), dtype=bool)
        for j in range(T):
            causal[j, :(j + 1) * m] = True
        A_mask = np.zeros((self.nc, self.nv), dtype=bool)
        r0 = 0
        A_mask[r0:r0 + nu, :nu] = np.eye(nu, dtype=bool)
        r0 += nu
        A_mask[r0:r0 + ns, nu:] = np.eye(ns, dtype=bool)
        r0 += ns
        for _side in range(2):
            A_mask[r0:r0 + ns, :nu] = np.repeat(causal, k, axis=0)
            A_mask[r0:r0 + ns, nu:] = np.eye(ns, dtype=bool)
            r0 += ns
        if self.trust_rows:
            A_mask[r0:, :nu] = np.repeat(causal, self.trust_states.size, axis=0)
        P_mask = np.zeros((self.nv, self.nv), dtype=bool)
        P_mask[:nu, :nu] = np.triu(np.ones((nu, nu), dtype=bool))
        # Column-major pattern (CSC order) so data vectors can be gathered by fancy index.
        self._A_cols, self._A_rows = np.nonzero(A_mask.T)
        self._P_cols, self._P_rows = np.nonzero(P_mask.T)
        self._A = np.zeros((self.nc, self.nv))
        self._A[:nu, :nu] = np.eye(nu)
        self._A[nu:nu + ns, nu:] = np.eye(ns)
        self._A[nu + ns:nu + 2 * ns, nu:] = np.eye(ns)
        self._A[nu + 2 * ns:nu + 3 * ns, nu:] = -np.eye(ns)
        self._l = np.full(self.nc, -np.inf)
        self._u = np.full(self.nc, np.inf)
        self._l[:nu] = np.tile(self.u_min / self.u_scale, T)
        self._u[:nu] = np.tile(self.u_max / self.u_scale, T)
        self._l[nu:nu + ns] = 0.0
        self._q = np.zeros(self.nv)
        self._q[nu:] = slack_penalty
        self.slack_penalty = float(slack_penalty)
        self.u_scale_T = np.tile(self.u_scale, T)
        self._G = np.zeros((T + 1, n, nu))
        self._free = np.zeros((T + 1, n))
        self._B0 = np.zeros((T, n, m))     # a stand-in of the inputs' map when G is kept
        # Compile (or load the cached code) now, not in the first solve: for the models of
        # every kind a caller passes, writable or read-only (numba's types differ).
        for read_only in range(4):
            A0, d0 = np.zeros((T, n, n)), np.zeros((T, n))
            A0.setflags(write=not read_only & 1)
            d0.setflags(write=not read_only & 2)
            _condense(np.zeros(n), A0, self._B0, d0, self._free, self._G, False)
        _output_rows(self.C_p, self._G)
        self._condensed: tuple | None = None     # (A, B, C, E, P) of a frozen model
        self._model: tuple | None = None         # (A, B, C, E, P) of the last build
        self._gram: tuple | None = None          # (Gt, Gt' Gt) of the trust penalty on it
        self.solver = solver
        self._solver: _OSQP | _DAQP | _ActiveSet = _BACKENDS[solver](self, eps, max_iter)

    @property
    def setups(self) -> int:
        """How many times the solver object was set up."""
        return self._solver.setups

    def _csc(self, dense: np.ndarray, rows: np.ndarray, cols: np.ndarray, shape
             ) -> sp.csc_matrix:
        indptr = np.searchsorted(cols, np.arange(shape[1] + 1))
        return sp.csc_matrix((dense[rows, cols], rows, indptr), shape=shape)

    def solve(self, x0: np.ndarray, A: np.ndarray, B: np.ndarray, d: np.ndarray,
              target: np.ndarray, x_bar: np.ndarray | None = None, radius: float | None = None,
              u_warm: np.ndarray | None = None,
              output: tuple[np.ndarray, np.ndarray] | None = None) -> QPResult:
        """Build the QP from the affine models along the horizon and solve it.

        Parameters
        ----------
        x0 : ndarray, shape (n,)
        A, B, d : ndarrays, shapes (T, n, n), (T, n, m), (T, n)
            Affine model of every step.
        target : ndarray, shape (T + 1, k)
            Desired tracked coordinates at the knots (mm); knot 0 is fixed by x0 and ignored.
        x_bar : ndarray, shape (T + 1, n), optional
            Current guess (trust-region centre).
        radius : float, optional
            Trust-region radius in state-scale units; ``None`` leaves the states free.
        u_warm : ndarray, shape (T, m), optional
            Warm start of the inputs.
        output : (ndarray (T, k, n), ndarray (T, k)), optional
            A tracked output linearised per knot, p_j = C_j x_j + c_j for j = 1..T (a
            nonlinear output map); default: the fixed ``C_p``, ``p_ref``.
        """
        T, n, m, nu, ns, k = self.T, self.n, self.m, self.nu, self.ns, self.k
        G, f = self._G, self._free
        C = self.C_p if output is None else output[0]
        # A model that cannot change (read-only arrays, the same objects as at the last call:
        # a linear model's broadcast ZOH) gives the same G, E and P: only the free response
        # is new.
        frozen = (not self.trust and not A.flags.writeable and not B.flags.writeable
                  and not C.flags.writeable)
        reuse = frozen and self._condensed is not None and all(
            a is b for a, b in zip((A, B, C), self._condensed[:3], strict=True))
        same = not reuse and self._model is not None and all(
            a is b or np.array_equal(a, b)
            for a, b in zip((A, B, C), self._model[:3], strict=True))
        new = not (reuse or same)
        _condense(_vector(x0), np.ascontiguousarray(A, dtype=float),
                  np.ascontiguousarray(B * self.u_scale) if new else self._B0,
                  np.ascontiguousarray(d, dtype=float), f, G, new)
        if reuse:
            E, P = self._condensed[3], self._condensed[4]
        elif same:
            # The affine models of the last call again (an SCP iterate in the same regions as
            # its guess): G (kept in self._G), E and P are the same; the trust region may not be.
            E, P = self._model[3], self._model[4].copy()
            self._condensed = (A, B, C, E, P) if frozen else None
        else:
            if output is None:
                E = _output_rows(C, G).reshape(k * T, nu)
            else:
                E = np.einsum("jpi,jiu->jpu", C, G[1:]).reshape(k * T, nu)
            P = 2.0 * self.Q * (E.T @ E)
            P.flat[::nu + 1] += self.R_w
            self._condensed = (A, B, C, E, P) if frozen else None
            self._model = (_kept(A), _kept(B), _kept(C), E, P.copy())
            self._gram = None
        if output is None:
            e = (f[1:] @ C.T + self.p_ref).reshape(k * T)
        else:
            e = (np.einsum("jpi,ji->jp", C, f[1:]) + output[1]).reshape(k * T)
        self._q[:nu] = 2.0 * self.Q * (E.T @ (e - np.asarray(target)[1:].reshape(k * T)))
        if self.trust and self.trust_mode == "penalty" and radius is not None \
                and x_bar is not None:
            # GuSTO's penalised trust region: mu / radius^2 * |(x - xbar) / scale|^2 on the
            # states the metric sees, a proximal term that keeps P's pattern.
            ts, n_ts = self._ts, self.trust_states.size
            if self._gram is None:
                # Depends on G alone: kept while the affine models are.
                Gt = (G[1:, ts] / self.scale[None, :, None]).reshape(T * n_ts, nu)
                self._gram = (Gt, Gt.T @ Gt)
            Gt, GtGt = self._gram
            ft = ((f[1:, ts] - x_bar[1:, ts]) / self.scale).reshape(T * n_ts)
            w = 2.0 * self.trust_weight / radius ** 2
            P += w * GtGt
            self._q[:nu] += w * (Gt.T @ ft)
        lo = self._p_lo_T - e
        hi = self._p_hi_T - e
        r = nu + ns
        if new:
            self._A[r:r + ns, :nu] = E
            self._A[r + ns:r + 2 * ns, :nu] = E
        self._l[r:r + ns] = lo
        self._u[r + ns:r + 2 * ns] = hi
        if self.trust_rows:
            r0 = r + 2 * ns
            ts = self.trust_states
            self._A[r0:, :nu] = (G[1:, ts] / self.scale[None, :, None]).reshape(T * ts.size, nu)
            if radius is None or x_bar is None:
                self._l[r0:], self._u[r0:] = -np.inf, np.inf
            else:
                centre = ((x_bar[1:, ts] - f[1:, ts]) / self.scale).reshape(T * ts.size)
                self._l[r0:] = centre - radius
                self._u[r0:] = centre + radius
        # The affine models of the last call give its constraint rows (E; the trust rows
        # from G): the solver need not compare them.
        self._solver.load(P, reuse, not new)
        # QP time = what the solver does (set-up or update + solve), like the paper's
        # Gurobi times; building the condensed matrices counts in the controller's time.
        t_qp = time.perf_counter()
        w, status, iterations = self._solver.solve(u_warm)
        seconds = time.perf_counter() - t_qp
        ok = w is not None
        if not ok:
            w = np.zeros(self.nv) if u_warm is None else np.r_[
                (np.asarray(u_warm) / self.u_scale).reshape(nu), np.zeros(ns)]
        u = (w[:nu].reshape(T, m) * self.u_scale)
        X = np.empty((T + 1, n))
        X[0] = x0
        X[1:] = np.einsum("jiu,u->ji", G[1:], w[:nu]) + f[1:]
        return QPResult(u=u, X=X, slack=np.maximum(w[nu:], 0.0).reshape(T, k), ok=ok,
                        status=status, iterations=iterations, seconds=seconds)


def _kept(a: np.ndarray) -> np.ndarray:
    """``a`` itself when it is read-only (a model that cannot change: compared by identity
    at the next call), else a copy the caller cannot change."""
    return a if not a.flags.writeable else a.copy()


class _OSQP:
    """The QP on one OSQP object: the sparse pattern of :class:`TrackingQP`, set up once.

    ``load`` gathers the matrices' values (building, not solving); ``solve`` updates the
    object and solves, warm-started from the inputs given and the last solution's duals.
    """

    def __init__(self, qp: TrackingQP, eps: float, max_iter: int) -> None:
        self.qp = qp
        # No polishing: it costs a second factorisation per solve and the inputs are
        # re-checked by the rollout anyway.
        self.settings = dict(eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=False,
                             warm_starting=True, verbose=False, adaptive_rho=True)
        self._solver: osqp.OSQP | None = None
        self._Px = self._Ax = np.empty(0)      # the matrix values OSQP holds
        self._P = np.empty((0, 0))
        self._reuse = False
        self.setups = 0
        self._w = np.zeros(qp.nv)
        self._y = np.zeros(qp.nc)

    def load(self, P: np.ndarray, reuse: bool, same_rows: bool) -> None:
        """Take the Hessian's input block ``P`` (nu, nu) and the QP's current A, q, l, u;
        ``reuse``: the matrices are those of the last call; ``same_rows``: A is."""
        qp = self.qp
        self._P, self._reuse = P, reuse
        if not reuse:
            self._new_Px = P[qp._P_rows, qp._P_cols]
            self._new_Ax = self._Ax if same_rows else qp._A[qp._A_rows, qp._A_cols]
        else:
            self._new_Px, self._new_Ax = self._Px, self._Ax

    def solve(self, u_warm: np.ndarray | None) -> tuple[np.ndarray | None, str, int]:
        """Solve the loaded QP: (solution [w; s] or ``None`` on failure, status,
        iterations)."""
        qp = self.qp
        Px, Ax = self._new_Px, self._new_Ax
        if self._solver is None:
            self._solver = osqp.OSQP()
            self._solver.setup(P=qp._csc(self._P, qp._P_rows, qp._P_cols, (qp.nv, qp.nv)),
                               q=qp._q, A=qp._csc(qp._A, qp._A_rows, qp._A_cols,
                                                  (qp.nc, qp.nv)),
                               l=qp._l, u=qp._u, **self.settings)
            self.setups += 1
        else:
            # New matrix values make OSQP refactorise its KKT system; a linear model gives
            # the same matrices at every call, and only the vectors change.
            matrices = {} if self._reuse or (np.array_equal(Px, self._Px) and (
                Ax is self._Ax or np.array_equal(Ax, self._Ax))) else {"Px": Px, "Ax": Ax}
            self._solver.update(q=qp._q, l=qp._l, u=qp._u, **matrices)
        self._Px, self._Ax = Px, Ax
        if u_warm is not None:
            w = self._w.copy()
            w[:qp.nu] = (np.asarray(u_warm) / qp.u_scale).reshape(qp.nu)
            self._solver.warm_start(x=w, y=self._y)
        res = self._solver.solve(raise_error=False)
        ok = res.info.status_val == _SOLVED and res.x is not None and np.all(np.isfinite(res.x))
        if ok:
            self._w = res.x.copy()
            self._y = res.y.copy()
        return (self._w if ok else None), str(res.info.status), int(res.info.iter)


#: DAQP's exit flags (``daqp/include/constants.h``).
_DAQP_STATUS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -2: "cycling",
                -3: "unbounded", -4: "iteration limit", -5: "nonconvex",
                -6: "overdetermined initial working set", -7: "time limit",
                -8: "unsupported problem"}

#: What DAQP reads as an infinite bound.
_DAQP_INF = 1e30


class _DAQP:
    """The QP on one DAQP workspace: dense, the input and slack bounds as simple bounds.

    The rows of :class:`TrackingQP` are the identity on every variable (input box, slack
    sign: DAQP's simple bounds, which cost nothing to factorise) followed by the output
    and trust-region rows. The Hessian is ``P`` on the inputs and zero on the slacks (they
    enter the cost linearly, the exact l1 penalty); DAQP's proximal regularisation, chosen
    automatically for a singular Hessian, solves that problem itself, not a smoothed one.
    Between calls the workspace keeps its working set: the next solve starts from the last
    one's active constraints, the warm start of an active-set method (``u_warm`` is not
    used). A failed solve leaves no working set behind: the next one starts cold.

    The workspace reads the problem through pointers into the arrays it was given, so
    those are this object's own buffers, set up once and overwritten in place before each
    update: an update passes the very arrays again (no conversion, no copy) and names only
    what changed, so the Hessian is factorised only when it is new.
    """

    def __init__(self, qp: TrackingQP, eps: float, max_iter: int) -> None:
        # eps is OSQP's: an active-set method ends on the solution, to DAQP's own
        # feasibility tolerance.
        import daqp

        self.qp = qp
        self._model = daqp.Model()
        self._model.settings = {"iter_limit": int(max_iter)}
        self.setups = 0
        self._H = np.zeros((qp.nv, qp.nv))
        self._Ag = np.zeros((qp.nc - qp.nv, qp.nv))
        self._f = np.zeros(qp.nv)
        self._bu = np.zeros(qp.nc)
        self._bl = np.zeros(qp.nc)
        self._sense = np.zeros(qp.nc, dtype=np.intc)
        self._warm = False
        self._new_H = self._new_A = True

    def load(self, P: np.ndarray, reuse: bool, same_rows: bool) -> None:
        """Take the Hessian's input block ``P`` (nu, nu) and the QP's current A, q, l, u;
        ``reuse``: the matrices are those of the last call; ``same_rows``: A is."""
        qp, nu = self.qp, self.qp.nu
        H = self._H[:nu, :nu]
        if not reuse and not np.array_equal(P, H):
            H[...] = P
            self._new_H = True
        if not (reuse or same_rows):
            Ag = qp._A[qp.nv:]
            if not np.array_equal(Ag, self._Ag):
                self._Ag[...] = Ag
                self._new_A = True
        self._f[...] = qp._q
        np.minimum(qp._u, _DAQP_INF, out=self._bu)
        np.maximum(qp._l, -_DAQP_INF, out=self._bl)

    def solve(self, u_warm: np.ndarray | None) -> tuple[np.ndarray | None, str, int]:
        """Solve the loaded QP: (solution [w; s] or ``None`` on failure, status,
        iterations)."""
        model = self._model
        if self.setups == 0:
            flag, _ = model.setup(self._H, self._f, self._Ag, self._bu, self._bl, self._sense)
            if flag < 0:
                return None, f"set-up failed: {_DAQP_STATUS.get(flag, flag)}", 0
            self.setups += 1
        else:
            if not self._warm:
                self._sense[...] = 0
            flag = model.update(H=self._H if self._new_H else None,
                                A=self._Ag if self._new_A else None, f=self._f,
                                bupper=self._bu, blower=self._bl,
                                sense=None if self._warm else self._sense)
            if flag < 0:
                self._warm = False
                return None, f"update failed: {_DAQP_STATUS.get(flag, flag)}", 0
        self._new_H = self._new_A = False
        x, _, flag, info = model.solve()
        iterations = int(info["iterations"])
        if flag != 1 and self._warm:
            # The last working set may not fit the new problem: once more from scratch.
            self._sense[...] = 0
            model.update(sense=self._sense)
            x, _, flag, info = model.solve()
            iterations += int(info["iterations"])
        ok = flag == 1 and bool(np.all(np.isfinite(x)))
        self._warm = ok
        return (x if ok else None), _DAQP_STATUS.get(flag, f"exit flag {flag}"), iterations


class _ActiveSet:
    """The QP by :func:`~softrom.runtime.activeset.solve_penalty_box_qp`: the slacks
    eliminated (each is its row's distance to the output box, whose exact penalty the
    solver's objective holds), the input box as bounds.

    Nothing is kept between calls but where the last solve ended: a solve starts from the
    inputs given (the SCP's current iterate) or else from there. Only the output rows of
    :class:`TrackingQP` are penalised; its trust-region rows (``trust_mode =
    "constraint"``) are hard constraints, which this solver does not take.
    """

    def __init__(self, qp: TrackingQP, eps: float, max_iter: int) -> None:
        if qp.trust_rows:
            raise ValueError("solver 'activeset' takes the trust region as a penalty only "
                             "(trust_mode = 'penalty'), not as constraint rows")
        self.qp = qp
        self.max_iter = int(max_iter)
        self.setups = 0
        nu, ns = qp.nu, qp.ns
        r = nu + ns
        self._E = np.zeros((ns, nu))
        self._x = np.zeros(qp.nv)
        self._P = np.eye(nu)
        # Views of the QP's vectors, which it overwrites in place: made once, not per solve.
        self._g, self._w_lo, self._w_hi = qp._q[:nu], qp._l[:nu], qp._u[:nu]
        self._lo, self._hi = qp._l[r:r + ns], qp._u[r + ns:r + 2 * ns]
        # Compile (or load the cached code) now, not in the first solve.
        solve_with_slacks(self._P, self._g, self._E, self._lo, self._hi, 1.0, self._w_lo,
                           self._w_hi, np.zeros(qp.nv), 0)

    def load(self, P: np.ndarray, reuse: bool, same_rows: bool) -> None:
        """Take the Hessian's input block ``P`` (nu, nu) and the QP's current A, q, l, u;
        ``same_rows``: the output rows are those of the last call."""
        self._P = P
        if not (reuse or same_rows) or self.setups == 0:
            r = self.qp.nu + self.qp.ns
            self._E[...] = self.qp._A[r:r + self.qp.ns, :self.qp.nu]

    def solve(self, u_warm: np.ndarray | None) -> tuple[np.ndarray | None, str, int]:
        """Solve the loaded QP: (solution [w; s] or ``None`` on failure, status,
        iterations)."""
        qp, x = self.qp, self._x
        if u_warm is not None:
            np.divide(np.ravel(u_warm), qp.u_scale_T, out=x[:qp.nu])
        flag, iterations = solve_with_slacks(self._P, self._g, self._E, self._lo, self._hi,
                                              qp.slack_penalty, self._w_lo, self._w_hi, x,
                                              self.max_iter)
        self.setups = 1
        if flag != 1:
            return None, ACTIVE_SET_STATUS.get(flag, f"exit flag {flag}"), iterations
        return x.copy(), "optimal", iterations


_BACKENDS = {"osqp": _OSQP, "daqp": _DAQP, "activeset": _ActiveSet}


@nb.njit(cache=True, nogil=True)
def _nearest(x: np.ndarray, mi: np.ndarray, sw: np.ndarray, pwT: np.ndarray, pw2: np.ndarray,
             v: np.ndarray) -> int:  # pragma: no cover - compiled
    """:meth:`PointMetric.nearest` of ``x`` (n,) by its scores (``mi``, ``sw``, ``pwT``,
    ``pw2``: its weighted states and points); ``v`` (len(mi),) is scratch."""
    N = pw2.shape[0]
    best = 0
    if N > 1 and mi.shape[0] > 0:
        for a in range(mi.shape[0]):
            v[a] = x[mi[a]] * sw[a]
        # The products and sums of PointMetric.nearest in its order (the same BLAS
        # matrix-vector kernel), so the first minimum is the same point.
        score = np.dot(v, pwT)
        low = pw2[0] - 2.0 * score[0]
        for p in range(1, N):
            value = pw2[p] - 2.0 * score[p]
            if value < low:
                low, best = value, p
    return best


@nb.njit(cache=True, nogil=True)
def _feedback(X: np.ndarray, U: np.ndarray, j: int, a: float, x_hat: np.ndarray,
              mi: np.ndarray, sw: np.ndarray, pwT: np.ndarray, pw2: np.ndarray,
              v: np.ndarray, gains: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              out: np.ndarray) -> None:  # pragma: no cover - compiled
    """:meth:`_Rollout.feedback` into ``out`` (m,); ``v`` is :func:`_nearest`'s scratch."""
    n, m, T = X.shape[1], U.shape[1], U.shape[0]
    b = 1.0 - a
    x_star = np.empty(n)
    for i in range(n):
        x_star[i] = b * X[j, i] + a * X[j + 1, i]
    error = np.empty(n)
    for i in range(n):
        error[i] = x_hat[i] - x_star[i]
    # the same BLAS matrix-vector kernel as numpy's ``G @ error``
    correction = np.dot(gains[_nearest(x_star, mi, sw, pwT, pw2, v)], error)
    following = min(j + 1, T - 1)
    for k in range(m):
        u = (b * U[j, k] + a * U[following, k]) + correction[k]
        if u < lo[k]:
            u = lo[k]
        if u > hi[k]:
            u = hi[k]
        out[k] = u


@nb.njit(cache=True, nogil=True)
def _pwa_rollout(x0: np.ndarray, u: np.ndarray, mi: np.ndarray, sw: np.ndarray,
                 pwT: np.ndarray, pw2: np.ndarray, A: np.ndarray, B: np.ndarray,
                 d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """:func:`softrom.core.pwa.pwa_rollout` of ``u`` (T, m) from ``x0`` (n,): states
    (T + 1, n) and regions (T,), the nearest point by PointMetric's scores (``mi``, ``sw``,
    ``pwT``, ``pw2``: its weighted states and points), the points' models ``A``, ``B``,
    ``d``."""
    T = u.shape[0]
    X = np.empty((T + 1, x0.shape[0]))
    X[0] = x0
    regions = np.empty(T, dtype=np.intp)
    v = np.empty(mi.shape[0])
    for j in range(T):
        x = X[j]
        best = _nearest(x, mi, sw, pwT, pw2, v)
        regions[j] = best
        X[j + 1] = np.dot(A[best], x) + np.dot(B[best], u[j]) + d[best]
    return X, regions


class _Rollout:
    """:meth:`ReducedModel.rollout` at one rate, compiled: the same states and regions bit
    for bit (the same matrix-vector products), without the interpreter's cost per step,
    which dominates at these sizes.

    Parameters
    ----------
    model : ReducedModel
    dt : float
        The rate (s); the model must have it.
    """

    def __init__(self, model: ReducedModel, dt: float) -> None:
        dm = model.rate(dt)
        weights = np.asarray(model.metric_weights, dtype=float)
        # PointMetric's weighted points, computed as it computes them.
        self._mi = np.flatnonzero(weights > 0)
        self._sw = np.sqrt(weights[self._mi])
        pw = np.ascontiguousarray(np.asarray(model.points, dtype=float)[:, self._mi] * self._sw)
        self._pwT = np.ascontiguousarray(pw.T)
        self._pw2 = np.einsum("ij,ij->i", pw, pw)
        self._A, self._B, self._d = (_vector(a) for a in (dm.A, dm.B, dm.d))
        self._v = np.empty(self._mi.shape[0])
        # Compile (or load the cached code) now, not in the first controller call.
        n, m = model.n_state, model.n_inputs
        self(np.zeros(n), np.zeros((1, m)))
        self.nearest(np.zeros(n))
        self.feedback(np.zeros((2, n)), np.zeros((1, m)), 0, 0.0, np.zeros(n),
                      np.zeros((len(self._pw2), m, n)), np.zeros(m), np.zeros(m))

    def __call__(self, x0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (T + 1, n) and regions (T,) of the inputs ``u`` (T, m) from ``x0`` (n,)."""
        return _pwa_rollout(_vector(x0), _vector(u), self._mi, self._sw, self._pwT,
                            self._pw2, self._A, self._B, self._d)

    def nearest(self, x: np.ndarray) -> int:
        """:meth:`ReducedModel.nearest` of one state ``x`` (n,), compiled: the same point."""
        return _nearest(_vector(x), self._mi, self._sw, self._pwT, self._pw2, self._v)

    def feedback(self, X: np.ndarray, U: np.ndarray, j: int, a: float, x_hat: np.ndarray,
                 gains: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The plan's input at ``a`` of its step ``j`` with the gain of the point nearest to
        the plan's state there, saturated: ``clip(u* + G (x_hat − x*), lo, hi)`` with
        ``x* = (1 − a) X[j] + a X[j + 1]``, ``u* = (1 − a) U[j] + a U[min(j + 1, T − 1)]``
        and ``G = gains[nearest(x*)]``; numpy's operations in numpy's order, so the same
        input to the bit, one compiled call instead of a dozen array operations on the
        feedback path.

        Parameters
        ----------
        X, U : ndarray, shapes (T + 1, n), (T, m)
            The plan's states and inputs.
        j : int
            Its step, 0 <= j < T.
        a : float
            Where in the step, 0 <= a <= 1.
        x_hat : ndarray, shape (n,)
            The state estimate.
        gains : ndarray, shape (N, m, n)
            The points' gains, C order.
        lo, hi : ndarray, shape (m,)
            The input limits.
        """
        out = np.empty(U.shape[1])
        _feedback(_vector(X), _vector(U), j, a, _vector(x_hat), self._mi, self._sw,
                  self._pwT, self._pw2, self._v, gains, lo, hi, out)
        return out


@nb.njit(cache=True, nogil=True)
def _block_sum(a: np.ndarray, lo: int, n: int) -> float:  # pragma: no cover - compiled
    """numpy's sum of one block ``a[lo:lo + n]``, n <= 128: in order below 8 elements,
    else eight interleaved partial sums added pairwise, then the rest in order."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r = a[lo:lo + 8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@nb.njit(cache=True, nogil=True)
def _pairwise_sum(a: np.ndarray) -> float:  # pragma: no cover - compiled
    """``np.sum`` of a contiguous 1-d ``a`` to the last bit: numpy's pairwise summation
    (blocks of at most 128, each longer stretch halved at a multiple of 8), walked with an
    explicit stack (numba's cache cannot hold a recursive function)."""
    los, ns, states = np.zeros(64, np.int64), np.zeros(64, np.int64), np.zeros(64, np.int64)
    values = np.zeros(64)
    los[0], ns[0] = 0, a.size
    top, n_values = 0, 0
    while top >= 0:
        lo, n = los[top], ns[top]
        if n <= 128:
            values[n_values] = _block_sum(a, lo, n)
            n_values += 1
            top -= 1
            continue
        half = n // 2
        half -= half % 8
        if states[top] == 0:            # the first half next
            states[top] = 1
            top += 1
            los[top], ns[top], states[top] = lo, half, 0
        elif states[top] == 1:          # then the second
            states[top] = 2
            top += 1
            los[top], ns[top], states[top] = lo + half, n - half, 0
        else:                           # both done: their sum
            n_values -= 1
            values[n_values - 1] = values[n_values - 1] + values[n_values]
            top -= 1
    return values[0]


@nb.njit(cache=True, nogil=True)
def _cost(p: np.ndarray, target: np.ndarray, U: np.ndarray, lo: np.ndarray, hi: np.ndarray,
          q: float, r: float, rho: float) -> float:  # pragma: no cover - compiled
    """:meth:`SCP.cost` of the tracked outputs ``p`` (T, k) against ``target`` (T, k), the
    inputs ``U`` (T, m): its numpy expression's operations in their order."""
    T, k = p.shape
    err = np.empty(T * k)
    excess = np.empty(T * k)
    for j in range(T):
        for c in range(k):
            e = p[j, c] - target[j, c]
            err[j * k + c] = e * e
            below, above = lo[c] - p[j, c], p[j, c] - hi[c]
            worst = below if below >= above or np.isnan(below) else above
            excess[j * k + c] = worst if worst >= 0.0 or np.isnan(worst) else 0.0
    u2 = (U * U).ravel()
    return q * _pairwise_sum(err) + r * _pairwise_sum(u2) + rho * _pairwise_sum(excess)


@nb.njit(cache=True, nogil=True)
def _step_sizes(X_new: np.ndarray, X_qp: np.ndarray, X_bar: np.ndarray, scale: np.ndarray
                ) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """An SCP step's scaled state differences, as numpy computes them: the largest
    |X_new - X_qp| / scale (the model's error), the largest |X_qp - X_bar| / scale (the
    predicted step) and the mean |X_new - X_bar| / scale (the step taken)."""
    rows, n = X_new.shape
    err = pred = -np.inf
    err_nan = pred_nan = False
    taken = np.empty(rows * n)
    for j in range(rows):
        for i in range(n):
            a = np.abs(X_new[j, i] - X_qp[j, i]) / scale[i]
            b = np.abs(X_qp[j, i] - X_bar[j, i]) / scale[i]
            err_nan |= np.isnan(a)
            pred_nan |= np.isnan(b)
            err, pred = max(err, a), max(pred, b)
            taken[j * n + i] = np.abs(X_new[j, i] - X_bar[j, i]) / scale[i]
    # np.max of an array holding a NaN is NaN.
    return (np.nan if err_nan else err, np.nan if pred_nan else pred,
            _pairwise_sum(taken) / (rows * n))


@dataclass
class SCPResult:
    """One controller call.

    Attributes
    ----------
    X : ndarray, shape (T + 1, n)
        Planned states (PWA rollout of ``U`` from x0).
    U : ndarray, shape (T, m)
        Planned inputs (mN).
    scp_iterations, qp_iterations : int
    qp_seconds : float
        Cumulative QP time (update + solve) over the call.
    converged : bool
    fallback : bool
        No QP of the call succeeded: the plan is the shifted previous one.
    qp_failures : int
    rejected : int
        SCP steps the acceptance test rejected.
    predicted_violation : float
        Largest output-constraint violation of the plan's predicted end effector (mm).
    """

    X: np.ndarray
    U: np.ndarray
    scp_iterations: int = 0
    qp_iterations: int = 0
    qp_seconds: float = 0.0
    converged: bool = False
    fallback: bool = False
    qp_failures: int = 0
    rejected: int = 0
    predicted_violation: float = 0.0


class SCP:
    """Sequential convex programming for the tracking OCP on a PWA model (GuSTO-style).

    Every iterate is a PWA rollout of its inputs from x0 (so the guess is always
    dynamically consistent and the trust region centred on it is always feasible). The
    QP is built on the nearest points' affine models along the guess; its solution is
    rolled out through the PWA model and accepted when the model-accuracy ratio
    ``|rollout - prediction| / |prediction - guess|`` (scaled infinity norms) is below
    ``rho_reject``; the radius shrinks on a rejection and grows when the ratio is below
    ``rho_grow``. The call converges when the mean scaled state change of an accepted
    step is below ``scp_tolerance``.

    Parameters
    ----------
    model : ReducedModel
        Or a model with the same interface whose ``rollout(x0, u, dt)`` returns the states
        and the indices of their affine models in ``rate(dt)`` (the hyper-reduced model's
        plan steps, :mod:`softrom.runtime.hrom_mpc`).
    settings : ControlSettings
    trust_region : bool
        ``False`` (the ROMPC baseline): one QP per call, states free.
    """

    def __init__(self, model: ReducedModel, settings: ControlSettings,
                 trust_region: bool = True) -> None:
        self.model = model
        self.settings = settings
        self.trust_region = trust_region
        s = settings
        model.rate(s.dt)  # fail early on a missing rate
        # The region a state falls in is decided by the weighted metric alone, so the
        # trust region bounds exactly the states the metric sees (the positions q for the
        # paper's W = blkdiag(0, I)); the others follow from them through the dynamics.
        self.trust_states = np.flatnonzero(model.metric_weights > 0)
        if self.trust_states.size == 0:
            self.trust_states = np.arange(model.n_state)
        # The tracked rows of the end effector's [v; q]: its positions x, y, z are rows 3..5.
        self.rows = 3 + s.axes
        self.C_p, self.p_ref = model.C_z[self.rows], model.z_ref[self.rows]
        self.lo, self.hi = s.box
        self.qp = TrackingQP(
            model.n_state, model.n_inputs, s.horizon, self.C_p, self.p_ref,
            q_weight=s.q_weight, r_weight=s.r_weight, u_min=s.u_min, u_max=s.u_upper,
            p_lo=self.lo, p_hi=self.hi, slack_penalty=s.slack_penalty,
            state_scale=model.state_scale if trust_region else None,
            trust_states=self.trust_states, trust_mode=s.trust_mode,
            trust_weight=s.trust_weight, solver=s.qp_solver, eps=s.qp_eps,
            max_iter=s.qp_max_iter)
        self.radius = s.trust_region
        # The compiled rollout is the PWA model's; another model (one that linearises its
        # own nonlinear step along the plan) rolls out by its own method.
        self._rollout = (_Rollout(model, s.dt) if isinstance(model, ReducedModel)
                         else lambda x0, u: model.rollout(x0, u, s.dt))
        self._lo, self._hi = _vector(self.lo), _vector(self.hi)
        self._scale = _vector(model.state_scale)
        # Compile (or load) the step's kernels now, not in the first call.
        X0 = np.zeros((s.horizon + 1, model.n_state))
        _step_sizes(X0, X0, X0, self._scale)
        self.cost(X0, np.zeros((s.horizon, model.n_inputs)), np.zeros((s.horizon + 1,
                                                                       self.C_p.shape[0])))
        self._gathered: tuple | None = None      # (regions, A, B, d) of the last gather

    def _models(self, regions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The affine models (A, B, d) of the points ``regions``, read-only; the very arrays
        of the last call when the regions are the same (TrackingQP then knows them unchanged
        without comparing their values)."""
        g = self._gathered
        if g is None or not np.array_equal(g[0], regions):
            dm = self.model.rate(self.settings.dt)
            A, B, d = dm.A[regions], dm.B[regions], dm.d[regions]
            for a in (A, B, d):
                a.setflags(write=False)
            g = self._gathered = (regions.copy(), A, B, d)
        return g[1], g[2], g[3]

    def cost(self, X: np.ndarray, U: np.ndarray, target: np.ndarray) -> float:
        """The OCP's objective of a trajectory: tracking + input + exact penalty.

        Parameters
        ----------
        X : ndarray, shape (T + 1, n)
        U : ndarray, shape (T, m)
            mN.
        target : ndarray, shape (T + 1, k)
            mm; knot 0 is the start and not counted.
        """
        s = self.settings
        p = X[1:] @ self.C_p.T + self.p_ref
        return float(_cost(_vector(p), _vector(target[1:]), _vector(U), self._lo, self._hi,
                           s.q_weight, s.r_weight, s.slack_penalty))

    def _violation(self, X: np.ndarray) -> float:
        p = X[1:] @ self.C_p.T + self.p_ref
        return float(np.max(np.maximum(np.maximum(self.lo - p, p - self.hi), 0.0)))

    def solve(self, x0: np.ndarray, target: np.ndarray, u_guess: np.ndarray) -> SCPResult:
        """Plan from ``x0``.

        Parameters
        ----------
        x0 : ndarray, shape (n,)
        target : ndarray, shape (T + 1, k)
            Desired tracked end-effector coordinates at the knots (mm).
        u_guess : ndarray, shape (T, m)
            Warm start (the shifted previous plan), clipped to the input box.
        """
        s, model = self.settings, self.model
        t0 = time.perf_counter()
        u_bar = np.clip(u_guess, s.u_min, s.u_upper)
        X_bar, regions = self._rollout(x0, u_bar)
        j_bar = None
        scale = model.state_scale
        out = SCPResult(X=X_bar, U=u_bar)
        accepted = 0
        radius = self.radius if self.trust_region else None
        penalty = s.trust_mode == "penalty"
        free_step = False  # next QP without the trust region (the model is exact there)
        for _ in range(s.scp_max_iterations if self.trust_region else 1):
            if time.perf_counter() - t0 > s.scp_time_limit:
                break
            # The rollout already found the regions along the guess: its affine models are
            # the Jacobians (the PWA model's linearisation is its nearest point's model).
            A, B, d = self._models(regions)
            used = None if (free_step or not self.trust_region) else radius
            res = self.qp.solve(x0, A, B, d, target, X_bar, used, u_bar)
            out.scp_iterations += 1
            out.qp_iterations += res.iterations
            out.qp_seconds += res.seconds
            if not res.ok:
                out.qp_failures += 1
                break
            X_new, regions_new = self._rollout(x0, res.u)
            if not self.trust_region:
                u_bar, X_bar = res.u, X_new
                accepted += 1
                out.converged = True
                break
            err, pred, change = _step_sizes(X_new, res.X, X_bar, self._scale)
            ratio = err / max(pred, 1e-12)
            if s.acceptance == "cost":
                # Classic trust-region test on the true (PWA) cost: robust to the model's
                # discontinuities, where the accuracy ratio can be large for a good step.
                if j_bar is None:
                    j_bar = self.cost(X_bar, u_bar, target)
                j_new = self.cost(X_new, res.u, target)
                j_lin = self.cost(res.X, res.u, target)
                predicted = j_bar - j_lin
                actual = j_bar - j_new
                ratio = 0.0 if predicted <= 1e-12 * max(j_bar, 1.0) else (
                    1.0 - actual / predicted)
                reject = actual < 0 and err > s.scp_tolerance
            else:
                reject = ratio > s.rho_reject and err > s.scp_tolerance
            if reject:
                out.rejected += 1
                free_step = False
                radius = max(radius * 0.5, s.trust_region_min)
                if radius <= s.trust_region_min:
                    break
                continue
            ts = self.trust_states
            binding = used is not None and (penalty or float(
                np.max(np.abs(res.X - X_bar)[1:, ts] / scale[ts])) > radius * (1 - 1e-6))
            same = bool(np.array_equal(regions, regions_new))
            u_bar, X_bar = res.u, X_new
            regions = regions_new
            if s.acceptance == "cost":
                j_bar = j_new
            accepted += 1
            if ratio < s.rho_grow:
                radius = min(radius * 2.0, s.trust_region_max)
            # Same regions and no active trust region: the next QP would be this one
            # again, so its solution is a fixed point of the iteration. With the same
            # regions but an active trust region, the affine models are exact along the
            # whole step, so the next QP may drop the trust region.
            if change < s.scp_tolerance or (same and not binding):
                out.converged = True
                break
            free_step = same
        if self.trust_region:
            # The next call starts from a neighbouring problem: keep what the radius learnt,
            # but never below the configured start (so one bad call cannot freeze the plan).
            self.radius = max(radius, s.trust_region)
        out.fallback = accepted == 0
        out.X, out.U = X_bar, u_bar
        out.predicted_violation = self._violation(X_bar)
        return out
