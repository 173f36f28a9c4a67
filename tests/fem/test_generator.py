"""Tests of the built-in parametric Diamond (softrom.fem.generator)."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from softrom.fem.errors import RobotConfigError
from softrom.fem.generator import (
    DIAMOND_DEFAULTS,
    DIAMOND_OPTION_HELP,
    GENERATORS,
    PNEUFINGER_DEFAULTS,
    PNEUFINGER_OPTION_HELP,
    GeneratedMesh,
    diamond_outline,
    generate,
    mean_ratio,
)

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "pipeline" / "configs" / "diamond.toml"

# Coarse enough that the FEM checks stay fast (~600 nodes), fine enough to be a robot.
COARSE = {"resolution": 14.0}


@pytest.fixture(scope="module")
def default_mesh() -> GeneratedMesh:
    return generate("diamond", {})


@pytest.fixture(scope="module")
def coarse_mesh() -> GeneratedMesh:
    return generate("diamond", COARSE)


def _signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = points[tets]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]),
                     p[:, 3] - p[:, 0]) / 6


def _digest(mesh: GeneratedMesh) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.points).tobytes())
    h.update(np.ascontiguousarray(mesh.tets).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------- independent geometry


def _slice_intervals(outline: np.ndarray, z: float) -> list[tuple[float, float]]:
    """Intervals of s where the horizontal line at height z is inside the polygon."""
    a, b = outline, np.roll(outline, -1, axis=0)
    lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    # Half-open in z so that a vertex is counted once.
    crossing = (lo <= z) & (z < hi)
    s = a[crossing, 0] + (z - a[crossing, 1]) * (b[crossing, 0] - a[crossing, 0]) / (
        b[crossing, 1] - a[crossing, 1])
    s = np.sort(s)
    return list(zip(s[0::2], s[1::2], strict=True))


def _union_area(rects: list[tuple[float, float, float, float]]) -> float:
    """Exact area of a union of axis-aligned rectangles (x0, x1, y0, y1)."""
    if not rects:
        return 0.0
    xs = np.unique([r[i] for r in rects for i in (0, 1)])
    ys = np.unique([r[i] for r in rects for i in (2, 3)])
    xc, yc = (xs[1:] + xs[:-1]) / 2, (ys[1:] + ys[:-1]) / 2
    covered = np.zeros((len(xc), len(yc)), dtype=bool)
    for x0, x1, y0, y1 in rects:
        covered |= ((xc > x0) & (xc < x1))[:, None] & ((yc > y0) & (yc < y1))[None, :]
    return float((np.diff(xs)[:, None] * np.diff(ys)[None, :])[covered].sum())


def _solid_volume(options: dict) -> float:
    """Volume of the four-plate union, by integrating exact cross-section areas over z.

    Independent of gmsh: the four plates are the arm outline swept over the arm width
    in each of the four axis directions.
    """
    o = {**DIAMOND_DEFAULTS, **options}
    outline = diamond_outline(options)
    h = o["arm_width"] / 2
    breaks = np.unique(outline[:, 1])
    total = 0.0
    for z0, z1 in zip(breaks[:-1], breaks[1:], strict=True):
        # Between vertex heights every edge is linear in z, so the area is piecewise
        # linear with kinks only where an edge crosses s = ±h: a fine Simpson rule is exact
        # to far below the test's tolerance.
        zs = np.linspace(z0, z1, 401)[1:-1]
        zs = np.concatenate([[z0 + 1e-9], zs, [z1 - 1e-9]])
        areas = []
        for z in zs:
            rects = []
            for s0, s1 in _slice_intervals(outline, z):
                rects += [(s0, s1, -h, h), (-s1, -s0, -h, h), (-h, h, s0, s1), (-h, h, -s1, -s0)]
            areas.append(_union_area(rects))
        ends = (zs[0] - z0) * areas[0] + (z1 - zs[-1]) * areas[-1]
        total += float(np.trapezoid(areas, zs)) + ends
    return total


# ----------------------------------------------------------------- mesh


def test_default_node_count_and_types(default_mesh: GeneratedMesh) -> None:
    m = default_mesh
    assert 1500 <= len(m.points) <= 2000
    assert m.points.dtype == np.float64 and m.points.shape[1] == 3
    assert m.tets.dtype == np.int64 and m.tets.shape[1] == 4
    assert m.name == "diamond"
    assert m.options == DIAMOND_DEFAULTS


def test_mesh_is_valid(default_mesh: GeneratedMesh) -> None:
    points, tets = default_mesh.points, default_mesh.tets
    vol = _signed_volumes(points, tets)
    assert (vol > 0).all(), f"{(vol <= 0).sum()} tets not positively oriented"
    # No slivers: the generator's own quality measure, checked against a regular tet.
    regular = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0],
                        [0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)]])
    assert mean_ratio(regular, np.array([[0, 1, 2, 3]]))[0] == pytest.approx(1.0)
    assert mean_ratio(points, tets).min() > 0.2
    # Every node used, indices 0..N-1.
    np.testing.assert_array_equal(np.unique(tets), np.arange(len(points)))
    # No duplicate nodes (they would split the solid into glued pieces).
    assert len(np.unique(points.round(9), axis=0)) == len(points)
    # One connected solid: nodes linked through shared tets.
    n, e = len(points), len(tets)
    incidence = sp.csr_matrix((np.ones(4 * e), (np.repeat(np.arange(e), 4), tets.ravel())),
                              shape=(e, n))
    n_parts, _ = connected_components(incidence.T @ incidence, directed=False)
    assert n_parts == 1
    # Face-connected too (not just touching at a vertex or an edge): every interior face is
    # shared by exactly two tets, and boundary faces form closed surfaces.
    faces = np.sort(tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    _, counts = np.unique(faces, axis=0, return_counts=True)
    assert counts.max() == 2


def test_mesh_matches_the_described_solid(default_mesh: GeneratedMesh) -> None:
    points, tets = default_mesh.points, default_mesh.tets
    o = DIAMOND_DEFAULTS
    # Planar faces everywhere, so the mesh volume equals the solid's up to round-off.
    assert _signed_volumes(points, tets).sum() == pytest.approx(_solid_volume({}), rel=1e-6)
    lo, hi = points.min(axis=0), points.max(axis=0)
    np.testing.assert_allclose(lo, [-o["radius"], -o["radius"], o["base_z"]], atol=1e-9)
    np.testing.assert_allclose(hi, [o["radius"], o["radius"], o["base_z"] + o["height"]],
                               atol=1e-9)
    # Close to the paper's Diamond (3.92e5 mm³), with the same proportions.
    assert _signed_volumes(points, tets).sum() == pytest.approx(3.9e5, rel=0.05)


def test_geometry_options_change_the_solid() -> None:
    options = {"resolution": 12.0, "radius": 80.0, "height": 150.0, "arm_width": 18.0,
               "base_z": 0.0, "elbow_height": 70.0, "pull_height": 60.0}
    m = generate("diamond", options)
    lo, hi = m.points.min(axis=0), m.points.max(axis=0)
    np.testing.assert_allclose(lo, [-80, -80, 0], atol=1e-9)
    np.testing.assert_allclose(hi, [80, 80, 150], atol=1e-9)
    assert _signed_volumes(m.points, m.tets).sum() == pytest.approx(_solid_volume(options),
                                                                     rel=1e-6)
    # Arms are arm_width wide: away from the centre no node is farther than 9 mm off an axis.
    far = np.abs(m.points[:, :2]).max(axis=1) > 20
    assert np.abs(m.points[far, :2]).min(axis=1).max() == pytest.approx(9.0, abs=1e-9)
    cable_a = m.defaults["cables"][0]
    assert cable_a["attachment"] == [0.0, 80.0, 70.0]
    assert cable_a["pull_point"] == [0.0, 10.0, 60.0]


def test_deterministic_in_process_and_across_processes(default_mesh: GeneratedMesh) -> None:
    again = generate("diamond", {})
    np.testing.assert_array_equal(again.points, default_mesh.points)
    np.testing.assert_array_equal(again.tets, default_mesh.tets)
    assert again.defaults == default_mesh.defaults
    code = ("import hashlib, numpy as np\n"
            "from softrom.fem.generator import generate\n"
            "m = generate('diamond', {})\n"
            "h = hashlib.sha256()\n"
            "h.update(np.ascontiguousarray(m.points).tobytes())\n"
            "h.update(np.ascontiguousarray(m.tets).tobytes())\n"
            "print(h.hexdigest())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == _digest(default_mesh)


def test_worker_threads_get_the_same_mesh(coarse_mesh: GeneratedMesh) -> None:
    # gmsh is process-global: concurrent calls (thread-based joblib/dask workers) must be
    # serialised, and must work outside the main thread.
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        meshes = list(pool.map(lambda _: generate("diamond", COARSE), range(3)))
    assert {_digest(m) for m in meshes} == {_digest(coarse_mesh)}


def test_resolution_controls_the_node_count(default_mesh: GeneratedMesh,
                                            coarse_mesh: GeneratedMesh) -> None:
    finer = generate("diamond", {"resolution": 6.0})
    n_default, n_coarse, n_fine = len(default_mesh.points), len(coarse_mesh.points), len(
        finer.points)
    assert n_coarse < n_default < n_fine
    # Node count scales roughly like resolution^-3 in the bulk (^-2 on thin parts).
    assert 1.5 < n_fine / n_default < (DIAMOND_DEFAULTS["resolution"] / 6) ** 3 * 1.2
    # Same solid at every resolution.
    for m in (coarse_mesh, finer):
        assert _signed_volumes(m.points, m.tets).sum() == pytest.approx(
            _signed_volumes(default_mesh.points, default_mesh.tets).sum(), rel=1e-6)


# ----------------------------------------------------------------- robot keys


def test_end_effector_is_the_top_centre(default_mesh: GeneratedMesh) -> None:
    d, points = default_mesh.defaults, default_mesh.points
    ee = d["end_effector"]
    top = DIAMOND_DEFAULTS["base_z"] + DIAMOND_DEFAULTS["height"]
    np.testing.assert_array_equal(points[ee], [0.0, 0.0, top])
    assert points[:, 2].max() == top
    # It is the top node nearest the axis (the node a user would pick).
    on_top = np.flatnonzero(points[:, 2] == top)
    assert on_top[np.argmin(np.hypot(points[on_top, 0], points[on_top, 1]))] == ee


def test_cables_and_elbows(default_mesh: GeneratedMesh) -> None:
    d, points = default_mesh.defaults, default_mesh.points
    cables = d["cables"]
    assert [c["name"] for c in cables] == ["A", "B", "C", "D"]
    # The paper's scene (docs/fem.md).
    assert [c["attachment"] for c in cables] == [[0.0, 97.0, 45.0], [-97.0, 0.0, 45.0],
                                                 [0.0, -97.0, 45.0], [97.0, 0.0, 45.0]]
    assert [c["pull_point"] for c in cables] == [[0.0, 10.0, 30.0], [-10.0, 0.0, 30.0],
                                                 [0.0, -10.0, 30.0], [10.0, 0.0, 30.0]]
    assert all(c["max_tension"] == 6000.0 for c in cables)
    measured = d["measured_nodes"]
    assert measured[0] == d["end_effector"] and len(measured) == 5
    for cable, elbow in zip(cables, measured[1:], strict=True):
        attachment = np.array(cable["attachment"])
        # The elbow node is the node nearest the attachment point; it lies on it.
        assert elbow == int(np.argmin(np.linalg.norm(points - attachment, axis=1)))
        np.testing.assert_allclose(points[elbow], attachment, atol=1e-9)
        # It lies on the outer elbow face: the outermost point of its arm.
        direction = attachment[:2] / np.linalg.norm(attachment[:2])
        assert (points[:, :2] @ direction).max() == pytest.approx(97.0, abs=1e-9)


def test_fixed_box_holds_the_base_only(default_mesh: GeneratedMesh) -> None:
    box = np.array(default_mesh.defaults["fixed_box"])
    points = default_mesh.points
    inside = ((points >= box[:3]) & (points <= box[3:])).all(axis=1)
    base_top = DIAMOND_DEFAULTS["base_z"] + DIAMOND_DEFAULTS["base_thickness"]
    assert inside.sum() >= 30
    assert points[inside, 2].max() == pytest.approx(base_top)
    assert points[inside, 2].min() == pytest.approx(DIAMOND_DEFAULTS["base_z"])
    # Everything at the base's height within the box's footprint is fixed (no loose
    # nodes in the clamp).
    footprint = (np.abs(points[:, :2]) <= 15.0).all(axis=1) & (points[:, 2] <= base_top)
    np.testing.assert_array_equal(inside, footprint)


# ----------------------------------------------------------------- bad input


@pytest.mark.parametrize(("options", "key", "fragment"), [
    ({"resolution": -1}, "robot.generator_options.resolution", "must be > 0, got -1"),
    ({"resolution": 0.5}, "robot.generator_options.resolution", "must be >= 2"),
    ({"resolution": "fine"}, "robot.generator_options.resolution", "must be a number"),
    ({"radius": True}, "robot.generator_options.radius", "must be a number"),
    ({"height": float("nan")}, "robot.generator_options.height", "must be finite"),
    ({"arm_widht": 20}, "robot.generator_options.arm_widht", "unknown option"),
    ({"base_radius": 120}, "robot.generator_options.base_radius", "must be < radius (97)"),
    ({"pull_radius": 100}, "robot.generator_options.pull_radius", "must be < radius (97)"),
    ({"elbow_height": 20}, "robot.generator_options.elbow_height", "above the base plate"),
    ({"elbow_height": 150}, "robot.generator_options.elbow_height", "below the hub"),
    ({"lower_arm_thickness": 60}, "robot.generator_options.lower_arm_thickness", "thick"),
    ({"upper_arm_thickness": 45}, "robot.generator_options.upper_arm_thickness",
     "upper arms' inner edge"),
    ({"pull_height": 170}, "robot.generator_options.pull_height", "must be < height"),
])
def test_bad_options_name_the_key(options: dict, key: str, fragment: str) -> None:
    with pytest.raises(RobotConfigError) as info:
        generate("diamond", options)
    assert info.value.key == key
    assert fragment in str(info.value)
    assert str(info.value).startswith(key + ":")
    assert isinstance(info.value, ValueError)


def test_unknown_generator() -> None:
    with pytest.raises(RobotConfigError, match=r"robot\.generator: unknown generator 'finger' "
                                               r"\(known: diamond, pneufinger, trunk\)"):
        generate("finger", {})
    with pytest.raises(RobotConfigError, match="must be a table"):
        generate("diamond", [1, 2])  # type: ignore[arg-type]
    assert set(GENERATORS) == {"diamond", "pneufinger", "trunk"}
    assert set(DIAMOND_OPTION_HELP) == set(DIAMOND_DEFAULTS)
    assert set(PNEUFINGER_OPTION_HELP) == set(PNEUFINGER_DEFAULTS)
    from softrom.fem.generator import TRUNK_DEFAULTS, TRUNK_OPTION_HELP

    assert set(TRUNK_OPTION_HELP) == set(TRUNK_DEFAULTS)


def test_a_gmsh_failure_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import gmsh

    def fail(dim: int = 3) -> None:
        raise Exception("Invalid boundary mesh (overlapping facets) on surface 12")

    monkeypatch.setattr(gmsh.model.mesh, "generate", fail)
    with pytest.raises(RobotConfigError, match=r"robot\.generator_options: gmsh could not mesh "
                                               r"the Diamond: Invalid boundary mesh .*radius = 97"):
        generate("diamond", COARSE)
    assert not gmsh.isInitialized()  # the session was closed despite the failure


def test_a_sliver_prone_geometry_warns() -> None:
    # hub_thickness = 15 puts the upper arm's inner edge 0.14 mm from the neighbouring arm's
    # side face, which forces slivers; the user is told.
    with pytest.warns(UserWarning, match="poor tetrahedra"):
        generate("diamond", {"hub_thickness": 15.0})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        generate("diamond", COARSE)


def test_leaves_a_running_gmsh_session_alone() -> None:
    import gmsh

    gmsh.initialize(argv=[], readConfigFiles=False, run=False, interruptible=False)
    try:
        gmsh.model.add("users_model")
        gmsh.model.occ.addBox(0, 0, 0, 1, 1, 1)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.25)
        m = generate("diamond", COARSE)
        assert gmsh.isInitialized()
        assert gmsh.model.getCurrent() == "users_model"
        assert gmsh.model.getEntities(3) == [(3, 1)]
        assert gmsh.option.getNumber("Mesh.MeshSizeMax") == 0.25
    finally:
        gmsh.finalize()
    # Same mesh as from a fresh session.
    assert _digest(m) == _digest(generate("diamond", COARSE))


# ----------------------------------------------------------------- the config


def test_builtin_config_robot_table() -> None:
    table = tomllib.loads(CONFIG.read_text())["robot"]
    assert table["generator"] == "diamond" and table["name"] == "diamond"
    assert table["generator_options"] == DIAMOND_DEFAULTS
    assert (table["young_modulus"], table["poisson_ratio"], table["total_mass"]) == (
        450.0, 0.45, 0.5)
    assert (table["rayleigh_mass"], table["rayleigh_stiffness"], table["dt"]) == (0.1, 0.1, 0.01)
    assert table["gravity"] == [0.0, 0.0, -9810.0]


# ----------------------------------------------------------------- physics (softrom.fem)


@pytest.fixture(scope="module")
def coarse_fem():
    from softrom import fem
    from softrom.core.robot_table import load_robot

    table = tomllib.loads(CONFIG.read_text())["robot"]
    table["generator_options"] = {**table["generator_options"], **COARSE}
    robot = load_robot(table, base_dir=CONFIG.parent)
    return robot, fem.FEM(robot)


def test_load_robot_uses_the_generator_defaults(coarse_fem, coarse_mesh: GeneratedMesh) -> None:
    robot, _ = coarse_fem
    np.testing.assert_array_equal(robot.points, coarse_mesh.points)
    assert robot.end_effector == coarse_mesh.defaults["end_effector"]
    np.testing.assert_array_equal(robot.measured_nodes, coarse_mesh.defaults["measured_nodes"])
    assert [c.max_tension for c in robot.cables] == [6000.0] * 4
    for cable, elbow in zip(robot.cables, robot.measured_nodes[1:], strict=True):
        # The attachment is a node: its barycentric weights single it out (no extrapolation).
        assert cable.weights.min() > -1e-9
        assert cable.weights @ robot.points[cable.nodes] == pytest.approx(cable.attachment)
        assert cable.nodes[np.argmax(cable.weights)] == elbow


def test_sags_a_few_mm_and_each_cable_moves_the_end_effector(coarse_fem) -> None:
    robot, model = coarse_fem
    ee = robot.end_effector
    steps = 150  # 1.5 s: settled to < 1e-3 mm/s with the paper's damping
    rest = model.X0.reshape(-1, 3)[ee]
    q, v = model.simulate(np.zeros((steps, model.n_inputs)), nodes=[ee])
    settled = q[-1, 0]
    sag = rest - settled
    assert np.abs(v[-1]).max() < 1e-2
    assert 2.0 < sag[2] < 15.0, f"gravity sag {sag[2]:.2f} mm"
    assert np.hypot(sag[0], sag[1]) < 0.5  # symmetric robot: it sags straight down
    moves = []
    for k, cable in enumerate(robot.cables):
        u = np.zeros((steps, model.n_inputs))
        u[:, k] = 1000.0
        qk, vk = model.simulate(u, nodes=[ee])
        assert np.abs(vk[-1]).max() < 1e-2
        move = qk[-1, 0] - settled
        arm = cable.attachment[:2] / np.linalg.norm(cable.attachment[:2])
        lateral = move[:2] @ arm
        # Pulling an elbow in tilts the top away from that arm, by millimetres.
        assert -20.0 < lateral < -1.0, f"cable {cable.name}: {move}"
        assert abs(move[:2] @ [-arm[1], arm[0]]) < 0.1 * abs(lateral)
        moves.append(lateral)
    # The four arms are the same: so are their responses.
    assert np.ptp(moves) < 0.1 * abs(np.mean(moves))


# ------------------------------------------------------------------------ the built-in Trunk


def test_trunk_cables_are_the_scene_construction() -> None:
    from softrom.fem.generator import trunk_cable_points

    scene = tomllib.loads((Path(__file__).resolve().parents[2] / "pipeline" / "configs"
                           / "trunk.toml").read_text())["robot"]["cables"]
    built = trunk_cable_points()
    assert [name for name, _ in built] == [c["name"] for c in scene]
    for (_, points), cable in zip(built, scene, strict=True):
        np.testing.assert_allclose(points, cable["points"], rtol=0, atol=1e-12)
    assert [len(p) for _, p in built] == [21] * 4 + [10] * 4


def test_built_in_trunk_is_the_tapered_body_with_its_cables_inside() -> None:
    from softrom.core.robot_table import load_robot
    from softrom.fem.generator import trunk

    mesh = trunk()
    p, t = mesh.points, mesh.tets
    e = p[t]
    volume = np.einsum("ij,ij->i", np.cross(e[:, 1] - e[:, 0], e[:, 2] - e[:, 0]),
                       e[:, 3] - e[:, 0]).sum() / 6
    frustum = np.pi * 195.0 * (13.0 ** 2 + 13.0 * 5.0 + 5.0 ** 2) / 3
    assert abs(volume / frustum - 1) < 0.03      # the faceted cone is slightly smaller
    np.testing.assert_allclose(p[mesh.defaults["end_effector"]], [0.0, 0.0, 195.0], atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        robot = load_robot({"generator": "trunk", "young_modulus": 450.0,
                            "poisson_ratio": 0.45, "total_mass": 0.042, "dt": 0.01})
    assert [c.name for c in robot.cables][:2] == ["cableL0", "cableL1"]
    # Every cable point lies inside its tet: all barycentric weights within [0, 1].
    for cable in robot.cables:
        assert cable.point_weights.min() > -1e-9 and cable.point_weights.max() < 1 + 1e-9
    assert robot.input_upper.tolist() == [800.0] * 8
    assert np.all(p[robot.fixed_nodes][:, 2] <= 20.0 + 1e-9)


def test_trunk_options_are_checked() -> None:
    from softrom.fem.generator import trunk

    with pytest.raises(RobotConfigError, match="tip_radius"):
        trunk({"tip_radius": 20.0})
    with pytest.raises(RobotConfigError, match="cable cableL0 leaves the body"):
        trunk({"cable_base_radius": 12.9})
