"""Pneumatic cavities: a closed surface in the body, its volume and its pressure force.

A cavity is a closed triangulated surface whose vertices are tied to the tetrahedral mesh by
fixed barycentric weights, like cable points (docs/fem.md §7, pneumatic cavities). Its volume
is SOFA's ``SurfacePressureModel`` formula, the x-component form of the divergence theorem,

    V = Σ_t ((p1 − p0) × (p2 − p0))ₓ · (p0ₓ + p1ₓ + p2ₓ) / 6,

and a pressure p (kPa = mN/mm²) gives the nodal force p · ∂V/∂x (mN), applied explicitly at
the state at the start of the step like the cable force. The triangles are oriented with
their normals out of the cavity (into the material), so that V > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from softrom.fem.surface import read_surface

__all__ = ["Cavity", "read_surface", "check_surface", "surface_volume", "volume_gradient",
           "tie_points"]

#: A cavity vertex whose barycentric weights in its best tet are all above −this lies in
#: that tet (the slack covers the float32 coordinates of STL files).
INSIDE_TOLERANCE = 1e-6


@dataclass(frozen=True, eq=False)
class Cavity:
    """One pneumatic cavity: a pressure u (kPa) inside a closed surface tied to the mesh.

    Attributes
    ----------
    name : str
    surface : str
        Where the surface came from: its file, or ``generator:<robot>/<surface name>``.
    max_pressure : float
        Largest pressure the actuator gives, kPa (a bound for planners; the plant does not
        clip).
    vertices : ndarray, shape (n, 3)
        Surface vertices at rest, mm (scene coordinates).
    triangles : ndarray, shape (t, 3), int64
        Vertex indices of every triangle, normals out of the cavity.
    flipped : bool
        True when the file's triangles were oriented inwards and have been reversed.
    tets : ndarray, shape (n,), int64
        Tet each vertex is tied to.
    nodes : ndarray, shape (n, 4), int64
        Nodes of those tets.
    weights : ndarray, shape (n, 4)
        Barycentric weights of each vertex in its tet at rest (rows sum to 1).
    rest_volume : float
        Volume enclosed at rest, mm³ (> 0).
    rest_area : float
        Surface area at rest, mm² (the force of 1 kPa is of this order, mN).
    """

    name: str
    surface: str
    max_pressure: float
    vertices: np.ndarray
    triangles: np.ndarray
    flipped: bool
    tets: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    rest_volume: float
    rest_area: float

    def __post_init__(self) -> None:
        for arr in (self.vertices, self.triangles, self.tets, self.nodes, self.weights):
            arr.setflags(write=False)

    @property
    def n_vertices(self) -> int:
        """Number n of surface vertices."""
        return len(self.vertices)


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(a, axis=0, return_inverse=True, return_counts=True)`` by one lexsort.

    Parameters
    ----------
    a : ndarray, shape (n, k), integer

    Returns
    -------
    rows : ndarray, shape (u, k)
        The distinct rows, in lexicographic order.
    inverse : ndarray, shape (n,)
        Index into ``rows`` of every row of ``a``.
    counts : ndarray, shape (u,)
    """
    order = np.lexsort(a.T[::-1])
    s = a[order]
    new = np.concatenate([[True], (s[1:] != s[:-1]).any(axis=1)])
    group = np.cumsum(new) - 1
    inverse = np.empty(len(a), dtype=np.int64)
    inverse[order] = group
    return s[new], inverse, np.bincount(group)


def check_surface(vertices: np.ndarray, triangles: np.ndarray, where: str
                  ) -> tuple[np.ndarray, bool]:
    """Check that a surface is closed and consistently oriented; orient it outwards.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        mm.
    triangles : ndarray, shape (t, 3)
    where
        What the surface is (cavity name and file), for the messages.

    Returns
    -------
    triangles : ndarray, shape (t, 3), int64
        The triangles, reversed when they were oriented inwards (V < 0).
    flipped : bool
        Whether they were reversed.

    Raises
    ------
    ValueError
        A triangle repeats a vertex or has zero area; the surface is open (an edge used by
        one triangle: the message says how many), has an edge shared by more than two
        triangles, is inconsistently oriented, or encloses no volume.
    """
    triangles = np.ascontiguousarray(triangles, dtype=np.int64)
    srt = np.sort(triangles, axis=1)
    rep = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
    if rep.size:
        raise ValueError(f"{where}: triangle {rep[0]} repeats a vertex: "
                         f"{triangles[rep[0]].tolist()}")
    x = vertices[triangles]
    area = 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
    scale = np.linalg.norm(np.ptp(vertices, axis=0))
    flat = np.flatnonzero(area <= 1e-12 * scale**2)
    if flat.size:
        raise ValueError(f"{where}: triangle {flat[0]} (vertices {triangles[flat[0]].tolist()})"
                         f" has zero area ({flat.size} such triangles)")
    # Directed edges a→b of every triangle; a closed, consistently oriented surface uses
    # every undirected edge exactly twice, once in each direction.
    a = triangles.ravel()
    b = np.roll(triangles, -1, axis=1).ravel()
    undirected, _, counts = unique_rows(np.sort(np.column_stack([a, b]), axis=1))
    open_edges = undirected[counts == 1]
    if open_edges.size:
        raise ValueError(f"{where}: the surface is not closed: {len(open_edges)} of its "
                         f"{len(undirected)} edges are used by one triangle only (first: "
                         f"vertices {open_edges[0].tolist()}); a cavity needs a closed surface")
    shared = undirected[counts > 2]
    if shared.size:
        raise ValueError(f"{where}: {len(shared)} edges are shared by more than two "
                         f"triangles (first: vertices {shared[0].tolist()})")
    directed, _, dcounts = unique_rows(np.column_stack([a, b]))
    twice = directed[dcounts > 1]
    if twice.size:
        raise ValueError(f"{where}: the triangles are not consistently oriented: "
                         f"{len(twice)} edges are traversed twice in the same direction "
                         f"(first: vertices {twice[0].tolist()})")
    volume = surface_volume(vertices, triangles)
    if abs(volume) <= 1e-12 * scale**3:
        raise ValueError(f"{where}: the surface encloses no volume ({volume:.3e} mm^3)")
    if volume < 0:
        return np.ascontiguousarray(triangles[:, [0, 2, 1]]), True
    return triangles, False


def surface_volume(x: np.ndarray, triangles: np.ndarray) -> float:
    """Enclosed volume, SOFA's x-component formula, mm³.

    Parameters
    ----------
    x : ndarray, shape (n, 3)
        Vertex positions, mm.
    triangles : ndarray, shape (t, 3)

    Returns
    -------
    float
        Σ_t ((p1 − p0) × (p2 − p0))ₓ (p0ₓ + p1ₓ + p2ₓ) / 6; positive for outward normals.
    """
    p0, p1, p2 = x[triangles[:, 0]], x[triangles[:, 1]], x[triangles[:, 2]]
    e1, e2 = p1 - p0, p2 - p0
    nx = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    return float(np.dot(nx, p0[:, 0] + p1[:, 0] + p2[:, 0]) / 6.0)


def volume_gradient(x: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """∂V/∂x of every vertex, (n, 3), mm².

    Each triangle adds (p1 − p0) × (p2 − p0) / 6 (its area times its unit normal, over 3) to
    each of its three vertices. On a closed surface this is the exact gradient of
    :func:`surface_volume` (the edges opposite a vertex close a loop around it, so the
    position-dependent terms of the per-triangle gradients p_j × p_k / 6 cancel), and unlike
    those terms it does not depend on where the origin is.

    Parameters
    ----------
    x : ndarray, shape (n, 3)
        Vertex positions, mm.
    triangles : ndarray, shape (t, 3)

    Returns
    -------
    ndarray, shape (n, 3)
    """
    p0 = x[triangles[:, 0]]
    n = np.cross(x[triangles[:, 1]] - p0, x[triangles[:, 2]] - p0) / 6.0
    g = np.zeros_like(x)
    for j in range(3):
        np.add.at(g, triangles[:, j], n)
    return g


def tie_points(points: np.ndarray, tets: np.ndarray, xs: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tie points to the mesh: the tet holding each point and its barycentric weights.

    A point at a mesh node (within 1e-12 of the mesh's size) is tied to the first tet using
    that node, with weight exactly 1 on it. Any other point is tied to the first tet that
    contains it (all weights ≥ −1e-12, as cable points); failing that, to the tet in which
    its smallest weight is largest.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Mesh nodes, mm.
    tets : ndarray, shape (E, 4)
    xs : ndarray, shape (n, 3)
        The points, mm.

    Returns
    -------
    tet : ndarray, shape (n,), int64
    weights : ndarray, shape (n, 4)
        Rows sum to 1.
    inside : ndarray, shape (n,)
        The smallest weight of each point in its tet: ≥ −:data:`INSIDE_TOLERANCE` when the
        point lies in the mesh.
    """
    from scipy.spatial import cKDTree

    n = len(xs)
    tet = np.empty(n, dtype=np.int64)
    weights = np.zeros((n, 4))
    inside = np.zeros(n)
    scale = float(np.linalg.norm(np.ptp(points, axis=0)))
    dist, node = cKDTree(points).query(xs)
    at_node = dist <= 1e-12 * scale
    # first tet of every node, and the node's slot in it
    flat = tets.ravel()
    order = np.argsort(flat, kind="stable")
    first = order[np.searchsorted(flat[order], np.arange(len(points)))]
    for i in np.flatnonzero(at_node):
        e, slot = divmod(int(first[node[i]]), 4)
        tet[i] = e
        weights[i, slot] = 1.0
    x = points[tets]                                              # (E, 4, 3)
    d = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    lo, hi = x.min(axis=1), x.max(axis=1)
    slack = 1e-9 * scale

    def weights_in(p: np.ndarray, cand: np.ndarray) -> np.ndarray:
        lam = np.linalg.solve(d[cand], (p - x[cand, 0])[:, :, None])[:, :, 0]
        return np.column_stack([1.0 - lam.sum(axis=1), lam])

    for i in np.flatnonzero(~at_node):
        p = xs[i]
        # only tets whose bounding box holds the point can contain it
        cand = np.flatnonzero(((lo <= p + slack) & (hi >= p - slack)).all(axis=1))
        w = weights_in(p, cand) if cand.size else np.zeros((0, 4))
        ok = np.flatnonzero(w.min(axis=1) >= -1e-12) if cand.size else cand
        if ok.size:
            j = int(ok[0])
        else:
            # just outside: the best of the tets near the point; far outside: of all tets
            near = np.flatnonzero(((lo <= p + 1e-3 * scale) & (hi >= p - 1e-3 * scale))
                                  .all(axis=1))
            cand = near if near.size else np.arange(len(tets))
            w = weights_in(p, cand)
            j = int(np.argmax(w.min(axis=1)))
        tet[i] = cand[j]
        weights[i] = w[j]
        inside[i] = w[j].min()
    return tet, weights, inside
