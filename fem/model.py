"""The full-order model: linearised backward Euler on the corotational FEM (docs/fem.md §3–§11).

The inputs u are the robot's cables (tension, mN) then its cavities (pressure, kPa), each in
config order (:attr:`softrom.fem.Robot.inputs`); both act through explicit nodal forces
taken at the state at the start of the step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from softrom.fem.errors import EquilibriumNotReached, SimulationDiverged
from softrom.fem.kernels import (
    corotational,
    corotational_add,
    lame,
    local_rest,
    rest_frames,
    shape_gradients,
)
from softrom.fem.robot import Robot
from softrom.fem.solver import MODES, StepSolver


class _Diverged(Exception):
    """Raised inside a step; the caller adds the step index and time."""


@dataclass(frozen=True)
class Linearization:
    """First-order model M v̇ = f(q) − D v + H(q) u at a state q (docs/fem.md §11).

    Attributes
    ----------
    f : ndarray, shape (3N,)
        Elastic + gravity + base-spring force, mN (no damping, no cables).
    K : scipy.sparse.csr_matrix, shape (3N, 3N)
        Corotational tangent Σ R̂ K_e R̂ᵀ plus base springs, mN/mm.
    D : scipy.sparse.csr_matrix, shape (3N, 3N)
        Rayleigh damping α M + β K, mN·s/mm.
    H : ndarray, shape (3N, m)
        Input matrix: force per mN of cable tension (cable columns), per kPa of cavity
        pressure (cavity columns).
    M : scipy.sparse.csr_matrix, shape (3N, 3N)
        Lumped mass, kg (diagonal).
    """

    f: np.ndarray
    K: sp.csr_matrix
    D: sp.csr_matrix
    H: np.ndarray
    M: sp.csr_matrix


def _csr_pattern(tets: np.ndarray, n_nodes: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scalar CSR pattern of the node-coupling graph and the element scatter map.

    Returns
    -------
    indptr : (3N + 1,) int32, indices : (nnz,) int32 — sorted columns per row
    base : (E, 16) int32 — CSR position of entry (3a, 3b) of node pair (a, b) of each element
    row_len : (N,) int32 — length of the three CSR rows of each node
    """
    e = len(tets)
    dof = (3 * tets[:, :, None] + np.arange(3)).reshape(e, 12)       # (E, 12)
    rows = np.repeat(dof, 12, axis=1).ravel()
    cols = np.tile(dof, (1, 12)).ravel()
    n = 3 * n_nodes
    diag = np.arange(n)
    # sort, then drop repeats: np.unique's result, without its hash-table path that is
    # tens of times slower on millions of keys
    keys = np.sort(np.concatenate([rows * n + cols, diag * n + diag]))
    keys = keys[np.concatenate([[True], keys[1:] != keys[:-1]])]
    indptr = np.searchsorted(keys // n, np.arange(n + 1)).astype(np.int32)
    indices = (keys % n).astype(np.int32)
    scatter = np.searchsorted(keys, rows * n + cols).reshape(e, 4, 3, 4, 3)
    base = scatter[:, :, 0, :, 0].reshape(e, 16).astype(np.int32)
    row_len = np.diff(indptr)[::3].astype(np.int32)
    return indptr, indices, base, row_len


class FEM:
    """Corotational linear-tetrahedron FEM of a cable- or pressure-driven robot, SOFA's scene
    exactly.

    Parameters
    ----------
    robot
        The robot (see :func:`softrom.fem.load_robot`).
    solver
        ``"reuse"`` (default): the Cholesky factor of an earlier step matrix used as the
        preconditioner of conjugate gradients, refactorised when convergence slows; every
        solve is within ``solve_tolerance`` of the direct solution. ``"direct"``: a fresh
        factorisation of every step matrix.
    solve_tolerance
        Relative accuracy of every step solve, ‖Δv − Δv_direct‖ / ‖Δv_direct‖ (reuse solver).
    divergence_mm
        A step whose largest node displacement from rest exceeds this bound (mm) raises
        :class:`SimulationDiverged`; default 10× the diagonal of the robot's bounding box.

    Attributes
    ----------
    n_nodes, n_dof, n_inputs : int
        N, 3N and the number of inputs m (cables + cavities).
    n_cables, n_cavities : int
        The inputs of each kind: u[:n_cables] are tensions, u[n_cables:] pressures.
    dt : float
        Time step, s.
    X0 : ndarray, shape (3N,)
        Rest positions, mm, node-major.
    mass : float
        Lumped mass of each node, kg.
    """

    def __init__(self, robot: Robot, *, solver: str = "reuse", solve_tolerance: float = 1e-9,
                 divergence_mm: float | None = None) -> None:
        if solver not in MODES:
            raise ValueError(f"solver must be one of {', '.join(MODES)}; got {solver!r}")
        self.robot = robot
        self._options = {"solver": solver, "solve_tolerance": solve_tolerance,
                         "divergence_mm": divergence_mm}
        pts = np.ascontiguousarray(robot.points, dtype=np.float64)
        tets = np.ascontiguousarray(robot.tets, dtype=np.int64)
        self.n_nodes = len(pts)
        self.n_dof = 3 * self.n_nodes
        self.n_cables = len(robot.cables)
        self.n_cavities = len(robot.cavities)
        self.n_inputs = self.n_cables + self.n_cavities
        self.dt = float(robot.dt)
        self.X0 = pts.ravel().copy()
        self.X0.setflags(write=False)
        self.mass = robot.total_mass / self.n_nodes
        self._points = pts

        grads, self._volume = shape_gradients(pts, tets)
        r0 = rest_frames(pts, tets)                                   # (E, 3, 3)
        self._grads = np.ascontiguousarray(np.einsum("eki,eak->eai", r0, grads))
        self._p_local = local_rest(pts, tets, r0)
        self._lam, self._mu = lame(robot.young_modulus, robot.poisson_ratio)
        self._indptr, self._indices, self._base, self._row_len = _csr_pattern(tets,
                                                                              self.n_nodes)
        # Each stiffness layer is a second force field on its own tets: the per-element arrays
        # of those tets, and the layer's Lamé constants (docs/fem.md §4, material layers).
        self._layers = []
        for m in robot.materials:
            sel = np.asarray(m.tets, dtype=np.int64)
            sel = sel[np.argsort(tets[sel].min(axis=1), kind="stable")]
            lam_l, mu_l = lame(m.young_modulus, m.poisson_ratio)
            self._layers.append((np.ascontiguousarray(tets[sel]),
                                 np.ascontiguousarray(self._grads[sel]),
                                 np.ascontiguousarray(self._volume[sel]),
                                 np.ascontiguousarray(self._p_local[sel]), lam_l, mu_l,
                                 np.ascontiguousarray(self._base[sel])))
        self._solver = StepSolver(self._indptr, self._indices, mode=solver,
                                  tolerance=solve_tolerance)
        # The solver's two halves of the unknowns are coupled by no tet (docs/fem.md §9), so
        # the tets of each half are summed on their own thread, those touching the top (or
        # every tet, when the solver does not split) afterwards. Within a group the tets are
        # visited in the order of their lowest node: consecutive scatters into the CSR rows
        # stay close in memory, which matters once the tangent outgrows the cache.
        symbolic = self._solver.symbolic
        node_half = symbolic.owner[symbolic.perm[3 * np.arange(self.n_nodes)]][tets]
        group = np.where((node_half == 0).all(axis=1), 0,
                         np.where((node_half == 1).all(axis=1), 1, 2))
        visit = np.lexsort((tets.min(axis=1), group))
        self._element_bounds = np.searchsorted(group[visit], np.arange(4)).astype(np.int64)
        self._tets, self._grads, self._volume, self._p_local, self._base = (
            np.ascontiguousarray(a[visit]) for a in (tets, self._grads, self._volume,
                                                      self._p_local, self._base))
        nnz = len(self._indices)
        rows = np.repeat(np.arange(self.n_dof), np.diff(self._indptr))
        self._diag = np.flatnonzero(rows == self._indices)

        fixed_dof = (3 * robot.fixed_nodes[:, None] + np.arange(3)).ravel()
        self._fixed_dof = fixed_dof
        self._fixed_diag = self._diag[fixed_dof]
        self._ks = robot.fixed_stiffness
        self._gravity_force = np.tile(self.mass * robot.gravity, self.n_nodes)

        self._setup_cables(robot)
        self._setup_cavities(robot)

        h, a, b = self.dt, robot.rayleigh_mass, robot.rayleigh_stiffness
        self._c_mass = (1.0 + h * a) * self.mass
        self._c_stiff = h * (h + b)
        self._f = np.empty(self.n_dof)
        self._kdata = np.empty(nnz)
        self._adata = np.empty(nnz)
        self._K = sp.csr_matrix((self._kdata, self._indices, self._indptr),
                                shape=(self.n_dof, self.n_dof))
        extent = np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))
        self.divergence_mm = float(divergence_mm) if divergence_mm else 10.0 * extent
        self.timings = {"forces": 0.0, "assembly": 0.0, "solve": 0.0}

    def _setup_cables(self, robot: Robot) -> None:
        """Index arrays of the cable force (docs/fem.md §7), built once.

        All cable points of all cables are stacked (P points in all). The vertices of the
        cable paths are the P current points followed by the fixed pull points; segment s runs
        from vertex ``_seg_a[s]`` (the pull end) to ``_seg_b[s]``. Point p's row of J is
        ``t[_back[p]] − t[_fwd[p]]`` with t the segments' unit vectors from b towards a and an
        extra zero row standing for a missing segment.
        """
        cables = robot.cables
        if not cables:                          # a cavity-only robot
            cables = ()
        counts = np.array([c.n_points for c in cables], dtype=np.int64)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        n_points = int(counts.sum())
        self._pt_nodes = np.ascontiguousarray(
            np.concatenate([c.point_nodes for c in cables] or [np.zeros((0, 4))]),
            dtype=np.int64)                                                          # (P, 4)
        self._pt_weights = np.ascontiguousarray(
            np.concatenate([c.point_weights for c in cables] or [np.zeros((0, 4))]),
            dtype=np.float64)                                                        # (P, 4)
        self._pt_cable = np.repeat(np.arange(len(cables)), counts)                  # (P,)
        pulled = [k for k, c in enumerate(cables) if c.pull_point is not None]
        self._pull = np.array([cables[k].pull_point for k in pulled],
                              dtype=np.float64).reshape(len(pulled), 3)
        seg_a: list[int] = []
        seg_b: list[int] = []
        seg_cable: list[int] = []
        for j, k in enumerate(pulled):          # pull point → first point
            seg_a.append(n_points + j)
            seg_b.append(int(first[k]))
            seg_cable.append(k)
        for k in range(len(cables)):            # consecutive points
            for i in range(int(counts[k]) - 1):
                seg_a.append(int(first[k]) + i)
                seg_b.append(int(first[k]) + i + 1)
                seg_cable.append(k)
        n_seg = len(seg_a)
        self._seg_a = np.array(seg_a, dtype=np.int64)
        self._seg_b = np.array(seg_b, dtype=np.int64)
        self._seg_cable = np.array(seg_cable, dtype=np.int64)
        back = np.full(n_points, n_seg, dtype=np.int64)
        fwd = np.full(n_points, n_seg, dtype=np.int64)
        s = np.arange(n_seg)
        back[self._seg_b] = s
        body = self._seg_a < n_points
        fwd[self._seg_a[body]] = s[body]
        self._back, self._fwd = back, fwd
        self._n_points = n_points
        self._vertices = np.concatenate([np.zeros((n_points, 3)), self._pull])
        self._unit = np.zeros((n_seg + 1, 3))

    def _setup_cavities(self, robot: Robot) -> None:
        """Stacked vertices and triangles of all cavities (docs/fem.md §7, cavities)."""
        cavities = robot.cavities
        counts = np.array([c.n_vertices for c in cavities], dtype=np.int64)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self._cv_nodes = np.ascontiguousarray(
            np.concatenate([c.nodes for c in cavities] or [np.zeros((0, 4))]), dtype=np.int64)
        self._cv_weights = np.ascontiguousarray(
            np.concatenate([c.weights for c in cavities] or [np.zeros((0, 4))]),
            dtype=np.float64)
        self._cv_cavity = np.repeat(np.arange(len(cavities)), counts)               # (V,)
        self._tri = np.ascontiguousarray(
            np.concatenate([c.triangles + first[k] for k, c in enumerate(cavities)]
                           or [np.zeros((0, 3))]), dtype=np.int64)                   # (T, 3)
        self._tri_cavity = np.repeat(np.arange(len(cavities)),
                                     [len(c.triangles) for c in cavities])          # (T,)
        self._cavity_area = np.array([c.rest_area for c in cavities], dtype=np.float64)
        # Sparse maps, so that a step costs a few sparse products: W takes node positions
        # to vertex positions (V, N), its transpose vertex forces to nodal forces; A adds
        # every triangle's term to its three vertices (V, T).
        n_v, n_t = len(self._cv_nodes), len(self._tri)
        self._W = sp.csr_matrix((self._cv_weights.ravel(), self._cv_nodes.ravel(),
                                 np.arange(0, 4 * n_v + 1, 4)), shape=(n_v, self.n_nodes))
        self._Wt = self._W.T.tocsr()
        self._A = sp.csr_matrix((np.ones(3 * n_t), (self._tri.T.ravel(),
                                                    np.tile(np.arange(n_t), 3))),
                                shape=(n_v, n_t))

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        # Only the robot and the options travel (to worker processes): the model is rebuilt
        # from them, so no factorisation is ever pickled (docs/fem.md §8).
        return {"robot": self.robot, "options": self._options}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["robot"], **state["options"])

    # ------------------------------------------------------------------ physics
    def _forces(self, q: np.ndarray, with_tangent: bool) -> np.ndarray:
        """f(q) into self._f (and K(q) into self._kdata)."""
        x = q.reshape(-1, 3)
        corotational(x, self._tets, self._grads, self._volume, self._p_local, self._lam,
                     self._mu, self._base, self._row_len, self._element_bounds, self._f,
                     self._kdata, with_tangent)
        f = self._f
        f += self._gravity_force
        fd = self._fixed_dof
        f[fd] -= self._ks * (q[fd] - self.X0[fd])
        if with_tangent:
            self._kdata[self._fixed_diag] += self._ks
        # Layers last, as SOFA visits the force field of the layer's child node after the
        # robot node's own.
        for tets, grads, volume, p_local, lam, mu, base in self._layers:
            corotational_add(x, tets, grads, volume, p_local, lam, mu, base, self._row_len, f,
                             self._kdata, with_tangent)
        return f

    def _cable_geometry(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment vectors g = vertex a − vertex b (S, 3) and their lengths (S, 1) at q, mm."""
        x = q.reshape(-1, 3)
        vertices = self._vertices               # the pull points stay in its last rows
        vertices[:self._n_points] = np.einsum("kj,kjd->kd", self._pt_weights,
                                              x[self._pt_nodes])
        g = vertices[self._seg_a] - vertices[self._seg_b]
        # np.linalg.norm(g, axis=1, keepdims=True) operation for operation, without its
        # argument handling (this runs every step)
        return g, np.sqrt(np.add.reduce(g * g, axis=1, keepdims=True))

    def _cable_rows(self, q: np.ndarray) -> np.ndarray:
        """J at q: one 3-vector per cable point, (P, 3), −∂L/∂p of its cable's length L."""
        g, length = self._cable_geometry(q)
        t = self._unit                          # its last row stays 0: "no segment"
        np.divide(g, length, out=t[:-1])
        # Each segment pulls its later end towards the pull end and its earlier end the other
        # way. For a single point with a pull point this is (P − p)/|P − p| − 0: exactly the
        # direction of the one-point cable.
        return t[self._back] - t[self._fwd]

    def input_force(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """H(q) max(u, 0): nodal force of all inputs, cables and cavities, mN.

        Parameters
        ----------
        q : ndarray, shape (3N,)
            Positions, mm (the directions and the cavity surfaces are taken there).
        u : ndarray, shape (m,)
            Cable tensions (mN), then cavity pressures (kPa); negative values act as 0.

        Returns
        -------
        ndarray, shape (3N,)
        """
        if not self.n_cavities:
            return self.cable_force(q, u)
        if not self.n_cables:
            return self.cavity_force(q, u)
        return self.cable_force(q, u) + self.cavity_force(q, u)

    def cable_force(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nodal force of the cable tensions, mN (the cavities' pressures are not applied).

        Parameters
        ----------
        q : ndarray, shape (3N,)
            Positions, mm (the directions are taken there).
        u : ndarray, shape (m,)
            Inputs; its first ``n_cables`` entries are the tensions, mN, negative values
            acting as 0 (a cable cannot push).

        Returns
        -------
        ndarray, shape (3N,)
        """
        if not self.n_cables:
            return np.zeros(self.n_dof)
        J = self._cable_rows(q)
        up = np.maximum(np.asarray(u, dtype=np.float64)[:self.n_cables], 0.0)
        out = np.zeros((self.n_nodes, 3))
        np.add.at(out, self._pt_nodes.ravel(),
                  ((self._pt_weights * up[self._pt_cable][:, None])[:, :, None]
                   * J[:, None, :]).reshape(-1, 3))
        return out.ravel()

    def input_matrix(self, q: np.ndarray) -> np.ndarray:
        """H(q), shape (3N, m): the nodal force of a unit input.

        Column k < n_cables is the force of 1 mN tension in cable k, −∂L_k/∂q, minus the
        gradient of its length (:meth:`cable_lengths`); column n_cables + j is the force of
        1 kPa in cavity j, ∂V_j/∂q, the gradient of its volume (:meth:`cavity_volumes`).
        """
        H = np.zeros((self.n_nodes, 3, self.n_inputs))
        if self.n_cables:
            J = self._cable_rows(q)
            np.add.at(H, (self._pt_nodes, slice(None), self._pt_cable[:, None]),
                      self._pt_weights[:, :, None] * J[:, None, :])
        if self.n_cavities:
            g = self._cavity_gradient(q)
            np.add.at(H, (self._cv_nodes, slice(None),
                          self.n_cables + self._cv_cavity[:, None]),
                      self._cv_weights[:, :, None] * g[:, None, :])
        return H.reshape(self.n_dof, self.n_inputs)

    def _cavity_vertices(self, q: np.ndarray) -> np.ndarray:
        """Positions of all cavity vertices at q, (V, 3), mm."""
        return self._W @ q.reshape(-1, 3)

    def _cavity_gradient(self, q: np.ndarray) -> np.ndarray:
        """∂V/∂p of every cavity vertex p at q, (V, 3), mm² (its own cavity's volume V)."""
        x = self._cavity_vertices(q)
        tri = self._tri
        p0 = x[tri[:, 0]]
        n = np.cross(x[tri[:, 1]] - p0, x[tri[:, 2]] - p0) / 6.0
        # each triangle adds area · normal / 3 to each of its vertices (see
        # softrom.fem.cavity.volume_gradient: the exact gradient on a closed surface)
        return self._A @ n

    def cavity_force(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nodal force of the cavity pressures, Σ_j p_j ∂V_j/∂q, mN (no cable force).

        Parameters
        ----------
        q : ndarray, shape (3N,)
            Positions, mm (the surfaces are taken there).
        u : ndarray, shape (m,)
            Inputs; its entries from ``n_cables`` on are the pressures, kPa, negative values
            acting as 0 (the bounds of a cavity are [0, max_pressure]).

        Returns
        -------
        ndarray, shape (3N,)
        """
        if not self.n_cavities:
            return np.zeros(self.n_dof)
        up = np.maximum(np.asarray(u, dtype=np.float64)[self.n_cables:], 0.0)
        g = self._cavity_gradient(q) * up[self._cv_cavity][:, None]
        return (self._Wt @ g).ravel()

    def cavity_volumes(self, q: np.ndarray) -> np.ndarray:
        """Volume of every cavity at q, SOFA's formula (docs/fem.md §7, cavities).

        V = Σ_t ((p1 − p0) × (p2 − p0))ₓ (p0ₓ + p1ₓ + p2ₓ) / 6 over the cavity's triangles.

        Parameters
        ----------
        q : ndarray, shape (3N,)
            Positions, mm.

        Returns
        -------
        ndarray, shape (n_cavities,)
            Volumes, mm³.
        """
        x = self._cavity_vertices(self._check_state(q, "q"))
        tri = self._tri
        p0, p1, p2 = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
        e1, e2 = p1 - p0, p2 - p0
        per = (e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]) * (p0[:, 0] + p1[:, 0] + p2[:, 0])
        return np.bincount(self._tri_cavity, weights=per, minlength=self.n_cavities) / 6.0

    def cable_lengths(self, q: np.ndarray) -> np.ndarray:
        """Length of every cable, L = |P − p_0| + Σ_i |p_{i+1} − p_i| (docs/fem.md §7).

        The first term only for a cable with a pull point; a single-point cable's length is
        its distance to the pull point.

        Parameters
        ----------
        q : ndarray, shape (3N,)
            Positions, mm.

        Returns
        -------
        ndarray, shape (n_cables,)
            Lengths, mm.
        """
        _, length = self._cable_geometry(self._check_state(q, "q"))
        return np.bincount(self._seg_cable, weights=length[:, 0], minlength=self.n_cables)

    def cable_length_rates(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Rate dL/dt of every cable's length.

        Since H(q) = −∂L/∂q, this is −H(q)ᵀ v: per cable, minus Σ_i J_i · ṗ_i over its points.

        Parameters
        ----------
        q, v : ndarray, shape (3N,)
            Positions (mm) and velocities (mm/s).

        Returns
        -------
        ndarray, shape (n_cables,)
            Length rates, mm/s (negative while the cable is being pulled in).
        """
        q = self._check_state(q, "q")
        v = self._check_state(v, "v")
        J = self._cable_rows(q)
        pdot = np.einsum("kj,kjd->kd", self._pt_weights, v.reshape(-1, 3)[self._pt_nodes])
        return -np.bincount(self._pt_cable, weights=np.einsum("kd,kd->k", J, pdot),
                            minlength=self.n_cables)

    def _check_input(self, u: Any, where: str) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.n_inputs,):
            raise ValueError(f"{where}: u must have shape ({self.n_inputs},), got {u.shape}")
        return u

    def _check_state(self, q: Any, name: str) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n_dof,):
            raise ValueError(f"{name} must have shape ({self.n_dof},), got {q.shape}")
        return q

    def _step(self, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        h = self.dt
        f = self._forces(q, with_tangent=True)
        t1 = time.perf_counter()
        alpha = self.robot.rayleigh_mass
        beta = self.robot.rayleigh_stiffness
        adata = self._adata
        np.multiply(self._kdata, self._c_stiff, out=adata)
        adata[self._diag] += self._c_mass
        b = f - (alpha * self.mass) * v - (h + beta) * (self._K @ v) + self.input_force(q, u)
        b *= h
        t2 = time.perf_counter()
        if not np.isfinite(b.sum()):
            raise _Diverged("non-finite force (position, velocity or tension not finite)")
        try:
            dv = self._solver.solve(adata, b)
        except RuntimeError as exc:       # not positive definite; PCG: no convergence
            raise _Diverged(f"step matrix cannot be solved: {exc}") from exc
        t3 = time.perf_counter()
        tm = self.timings
        tm["forces"] += t1 - t0
        tm["assembly"] += t2 - t1
        tm["solve"] += t3 - t2
        v_next = v + dv
        return q + h * v_next, v_next

    def step(self, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One linearised backward-Euler step (docs/fem.md §8).

        Parameters
        ----------
        q, v : ndarray, shape (3N,)
            Positions (mm) and velocities (mm/s) at the start of the step, node-major.
        u : ndarray, shape (m,)
            Inputs during the step: cable tensions (mN), then cavity pressures (kPa);
            negative values act as 0.

        Returns
        -------
        q_next, v_next : ndarray, shape (3N,)

        Raises
        ------
        SimulationDiverged
            The new state has NaN/Inf or a displacement beyond ``divergence_mm``
            (step 0, time 0; :meth:`simulate` reports the real step index).
        """
        q = self._check_state(q, "q")
        v = self._check_state(v, "v")
        u = self._check_input(u, "step")
        try:
            q1, v1 = self._step(q, v, u)
        except _Diverged as exc:
            raise SimulationDiverged(0, 0.0, str(exc)) from None
        reason = self._diverged(q1, v1)
        if reason:
            raise SimulationDiverged(0, 0.0, reason)
        return q1, v1

    def _diverged(self, q: np.ndarray, v: np.ndarray) -> str | None:
        # no BLAS (np.dot) here: a threaded BLAS keeps spinning on the other core after the
        # call, right when the solver's second thread needs it
        if not (np.isfinite(q).all() and np.isfinite(v).all()):
            return "non-finite position or velocity"
        disp = np.abs(q - self.X0).max()
        if disp > self.divergence_mm:
            node = int(np.argmax(np.abs(q - self.X0))) // 3
            return (f"node {node} moved {disp:.4g} mm from rest, beyond the divergence bound "
                    f"{self.divergence_mm:.4g} mm")
        return None

    def simulate(self, u: np.ndarray, q0: np.ndarray | None = None, v0: np.ndarray | None = None,
                 *, nodes: np.ndarray | None = None,
                 callback: Callable[[int, np.ndarray, np.ndarray], Any] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Simulate a sequence of inputs.

        Parameters
        ----------
        u : ndarray, shape (T, m)
            Inputs during each step: cable tensions (mN), then cavity pressures (kPa).
        q0, v0 : ndarray, shape (3N,), optional
            Initial state; default the rest positions X0 and zero velocity.
        nodes : array_like of int, shape (k,), optional
            Record only these nodes.
        callback : callable, optional
            Called as ``callback(k, q_k, v_k)`` for every recorded state k = 0..T (the arrays
            are the model's own; copy them to keep them).

        Returns
        -------
        Q, V : ndarray
            Positions (mm) and velocities (mm/s), shape (T+1, 3N), or (T+1, k, 3) with
            ``nodes``.

        Raises
        ------
        SimulationDiverged
            With the index and start time of the failing step.
        """
        u = np.asarray(u, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != self.n_inputs:
            raise ValueError(f"u must have shape (T, {self.n_inputs}), got {u.shape}")
        bad = np.argwhere(~np.isfinite(u))
        if bad.size:
            raise ValueError(f"u[{bad[0, 0]}, {bad[0, 1]}] is not finite ({u[tuple(bad[0])]})")
        q = self.X0.copy() if q0 is None else self._check_state(q0, "q0").copy()
        v = np.zeros(self.n_dof) if v0 is None else self._check_state(v0, "v0").copy()
        T = len(u)
        if nodes is None:
            Q = np.empty((T + 1, self.n_dof))
            V = np.empty((T + 1, self.n_dof))

            def record(k: int, q: np.ndarray, v: np.ndarray) -> None:
                Q[k] = q
                V[k] = v
        else:
            nodes = np.asarray(nodes, dtype=np.int64).ravel()
            out = nodes[(nodes < 0) | (nodes >= self.n_nodes)]
            if out.size:
                raise ValueError(f"nodes: index {out[0]} out of range 0..{self.n_nodes - 1}")
            Q = np.empty((T + 1, len(nodes), 3))
            V = np.empty((T + 1, len(nodes), 3))

            def record(k: int, q: np.ndarray, v: np.ndarray) -> None:
                Q[k] = q.reshape(-1, 3)[nodes]
                V[k] = v.reshape(-1, 3)[nodes]

        record(0, q, v)
        if callback is not None:
            callback(0, q, v)
        for k in range(T):
            try:
                q, v = self._step(q, v, u[k])
            except _Diverged as exc:
                raise SimulationDiverged(k, k * self.dt, str(exc)) from None
            reason = self._diverged(q, v)
            if reason:
                raise SimulationDiverged(k, k * self.dt, reason)
            record(k + 1, q, v)
            if callback is not None:
                callback(k + 1, q, v)
        return Q, V

    def forces(self, q: np.ndarray) -> np.ndarray:
        """f(q): elastic + gravity + base-spring force, shape (3N,), mN (a copy)."""
        return self._forces(self._check_state(q, "q"), with_tangent=False).copy()

    def stiffness(self, q: np.ndarray) -> sp.csr_matrix:
        """K(q) = Σ_e R̂ K_e R̂ᵀ + base springs, (3N, 3N) csr, mN/mm (a copy)."""
        self._forces(self._check_state(q, "q"), with_tangent=True)
        return sp.csr_matrix((self._kdata.copy(), self._indices.copy(), self._indptr.copy()),
                             shape=(self.n_dof, self.n_dof))

    def mass_matrix(self) -> sp.csr_matrix:
        """Lumped mass M, (3N, 3N) diagonal csr, kg."""
        return sp.identity(self.n_dof, format="csr") * self.mass

    def linearize(self, q: np.ndarray) -> Linearization:
        """f, K, D, H and M at positions q (docs/fem.md §11).

        Parameters
        ----------
        q : ndarray, shape (3N,)
            Positions, mm.

        Returns
        -------
        Linearization
        """
        q = self._check_state(q, "q")
        f = self._forces(q, with_tangent=True).copy()
        K = sp.csr_matrix((self._kdata.copy(), self._indices.copy(), self._indptr.copy()),
                          shape=(self.n_dof, self.n_dof))
        M = self.mass_matrix()
        D = (self.robot.rayleigh_mass * M + self.robot.rayleigh_stiffness * K).tocsr()
        return Linearization(f=f, K=K, D=D, H=self.input_matrix(q), M=M)

    def static_equilibrium(self, u: np.ndarray | None = None, q0: np.ndarray | None = None, *,
                           tol: float = 1e-10, max_iter: int = 100) -> np.ndarray:
        """Positions q with f(q) + H(q) max(u, 0) = 0, by Newton with a backtracking line search.

        The cavity force p ∂V/∂q is a follower load whose derivative is left out of the Newton
        matrix as well; the contraction test below still converges with it.

        The Newton matrix is the corotational tangent K(q) (no rotation-derivative term), so
        convergence is linear with a small rate rather than quadratic.

        Parameters
        ----------
        u : ndarray, shape (m,), optional
            Cable tensions (mN), then cavity pressures (kPa); default none.
        q0 : ndarray, shape (3N,), optional
            Start, default X0.
        tol
            Stop when ‖f‖ over the free (not spring-held) nodes ≤ tol · (total weight + total
            tension + Σ pressure · rest surface area of its cavity), or tol · 1 mN when all are
            zero; or when the Newton correction is below
            1e-10 of the robot's size (or 1e-7 of it and no longer contracting: round-off).
        max_iter
            Newton iterations before giving up.

        Returns
        -------
        q : ndarray, shape (3N,)

        Raises
        ------
        EquilibriumNotReached
            No convergence within ``max_iter`` iterations, or a failed line search.
        """
        u = np.zeros(self.n_inputs) if u is None else self._check_input(u, "static_equilibrium")
        q = self.X0.copy() if q0 is None else self._check_state(q0, "q0").copy()
        # The residual on the spring-held nodes is round-off of a 1e12 spring times the
        # position (~1e-2 mN), so convergence is judged on the free nodes, against the total
        # load on the robot.
        free = np.ones(self.n_dof, dtype=bool)
        free[self._fixed_dof] = False
        up = np.maximum(u, 0.0)
        scale = max(self.robot.total_mass * np.linalg.norm(self.robot.gravity)
                    + up[:self.n_cables].sum()
                    + float(np.dot(up[self.n_cables:], self._cavity_area)), 1.0)

        def residual(q: np.ndarray, tangent: bool) -> tuple[np.ndarray, float]:
            r = self._forces(q, tangent) + self.input_force(q, u)
            return r, float(np.linalg.norm(r[free]))

        extent = float(np.linalg.norm(np.ptp(self._points, axis=0)))
        r, rn = residual(q, True)
        for _ in range(max_iter):
            if rn <= tol * scale:
                return q
            lu = self._solver.factorize(self._kdata)
            dq = lu.solve(r)
            dq_norm = float(np.linalg.norm(dq))
            dq_max = float(np.abs(dq).max())
            if dq_max <= 1e-10 * extent:
                return q      # the correction is below anything physical
            # Natural monotonicity test (Deuflhard): the simplified Newton correction at the
            # trial point must be shorter than the step (contraction: the tangent is not the
            # exact Jacobian, so no faster rate can be demanded). ‖f‖ is a poor merit function
            # here: without the rotation-derivative term a good step can raise ‖f‖ a
            # hundredfold on a slender structure.
            step = 1.0
            while True:
                q_try = q + step * dq
                r_try, _ = residual(q_try, False)
                bar = float(np.linalg.norm(lu.solve(r_try)))
                if np.isfinite(bar) and bar < dq_norm:
                    break
                step *= 0.5
                if step < 1e-3 and dq_max <= 1e-7 * extent:
                    return q  # no contraction left: the residual is at its round-off floor
                if step < 1e-6:
                    raise EquilibriumNotReached(
                        "static equilibrium: line search failed (no step reduces the Newton "
                        f"correction, |dq| = {dq_norm:.3e} mm)")
            q = q_try
            r, rn = residual(q, True)
        if rn <= tol * scale:
            return q
        raise EquilibriumNotReached(f"static equilibrium: no convergence in {max_iter} Newton "
                                    f"iterations (|f| on free nodes = {rn:.3e} mN)")
