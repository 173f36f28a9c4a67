"""Pneumatic cavities: volume, pressure force, inputs, checks (docs/fem.md §7, cavities)."""

from __future__ import annotations

import tomllib
import warnings

import meshio
import numpy as np
import pytest
from femtest_helpers import REPO, beam_mesh, beam_table
from softrom.bench.fem import solve_accuracy
from softrom.core.robot_table import load_robot
from softrom.fem import FEM, MeshWarning, RobotConfigError
from softrom.fem.cavity import surface_volume, volume_gradient
from softrom.fem.generator import _compact, _gmsh_session, boundary_faces, generate
from softrom.fem.surface import read_surface
from test_fem_cables import PULL, ROUTE, _deformed

CENTRE = np.array([50.0, 0.2, -0.1])


def octasphere(centre: np.ndarray, radius: float, levels: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """A closed sphere-like surface, normals outwards: an octahedron subdivided ``levels``
    times, its vertices pushed onto the sphere. Returns vertices (n, 3), triangles (t, 3)."""
    v = [np.array(p, dtype=float) for p in
         ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1])]
    tri = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4),
           (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    for _ in range(levels):
        mid: dict[tuple[int, int], int] = {}

        def middle(a: int, b: int, mid: dict = mid) -> int:
            key = (min(a, b), max(a, b))
            if key not in mid:
                p = v[a] + v[b]
                v.append(p / np.linalg.norm(p))
                mid[key] = len(v) - 1
            return mid[key]

        tri = [t for a, b, c in tri
               for t in ((a, middle(a, b), middle(c, a)), (b, middle(b, c), middle(a, b)),
                         (c, middle(c, a), middle(b, c)),
                         (middle(a, b), middle(b, c), middle(c, a)))]
    return centre + radius * np.array(v), np.array(tri, dtype=np.int64)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The beam mesh and a 1.6 mm sphere-like cavity surface inside it (STL)."""
    folder = tmp_path_factory.mktemp("cavities")
    p, t = beam_mesh(100.0, 6.0, 5.0, 12, 2, 2)
    meshio.write(folder / "beam.vtu", meshio.Mesh(p, [("tetra", t)]))
    verts, tris = octasphere(CENTRE, 1.6, 2)
    meshio.write(folder / "cavity.stl", meshio.Mesh(verts, [("triangle", tris)]))
    return folder


def _cavity(surface, **extra) -> dict:
    return {"name": "bubble", "surface": str(surface), "max_pressure": 20.0} | extra


def _robot(files, cables=None, cavities=None, **overrides):
    if cavities is None:
        cavities = [_cavity(files / "cavity.stl")]
    table = beam_table(str(files / "beam.vtu"), cavities=cavities, **overrides)
    table["cables"] = [] if cables is None else cables
    return load_robot(table)


@pytest.fixture(scope="module")
def mixed(files):
    """A routed cable, the cavity, and a single-point cable: inputs cable, cable, cavity."""
    cables = [{"name": "pulled", "points": ROUTE, "pull_point": PULL, "max_tension": 100.0},
              {"name": "tip", "attachment": [100.0, 0.0, 0.0], "pull_point": [100.0, 0.0, -1e3],
               "max_tension": 50.0}]
    return FEM(_robot(files, cables=cables))


# ------------------------------------------------------------------ geometry and force

def test_volume_formula_and_gradient_on_a_surface():
    verts, tris = octasphere(np.array([3.0, -2.0, 7.0]), 2.0, 3)
    # the polyhedron's volume is the sum of the tetrahedra it makes with its centre
    c = np.array([3.0, -2.0, 7.0])
    x = verts[tris]
    cones = np.einsum("ij,ij->i", x[:, 0] - c, np.cross(x[:, 1] - c, x[:, 2] - c)).sum() / 6
    assert surface_volume(verts, tris) == pytest.approx(cones, rel=1e-13)
    assert 0.97 * 4 / 3 * np.pi * 8 < cones < 4 / 3 * np.pi * 8
    assert surface_volume(verts, tris[:, [0, 2, 1]]) == pytest.approx(-cones, rel=1e-13)
    # the gradient is exact: central differences on a randomly perturbed surface
    rng = np.random.default_rng(3)
    y = verts + 0.2 * rng.standard_normal(verts.shape)
    g = volume_gradient(y, tris)
    fd = np.zeros_like(y)
    eps = 1e-5
    for i in range(len(y)):
        for d in range(3):
            yp, ym = y.copy(), y.copy()
            yp[i, d] += eps
            ym[i, d] -= eps
            fd[i, d] = (surface_volume(yp, tris) - surface_volume(ym, tris)) / (2 * eps)
    assert np.linalg.norm(g - fd) <= 1e-8 * np.linalg.norm(g)
    # the pressure force of a closed surface has no resultant and no moment
    assert np.abs(g.sum(axis=0)).max() <= 1e-12 * np.abs(g).sum()
    assert np.abs(np.cross(y, g).sum(axis=0)).max() <= 1e-10 * np.abs(g).sum()


def test_cavity_force_is_p_times_the_volume_gradient(mixed):
    model = mixed
    assert (model.n_cables, model.n_cavities, model.n_inputs) == (2, 1, 3)
    q = _deformed(model, seed=5)
    H = model.input_matrix(q)
    # central differences of the cavity volume on a deformed state, every degree of freedom
    eps = 1e-6
    fd = np.zeros(model.n_dof)
    for i in range(model.n_dof):
        qp, qm = q.copy(), q.copy()
        qp[i] += eps
        qm[i] -= eps
        fd[i] = (model.cavity_volumes(qp)[0] - model.cavity_volumes(qm)[0]) / (2 * eps)
    assert np.linalg.norm(H[:, 2] - fd) <= 1e-6 * np.linalg.norm(fd)
    assert np.abs(H[:, 2]).max() > 1.0                      # the surface does push the nodes
    # the force is p ∂V/∂q; cables and cavity add; a negative pressure acts as 0
    u = np.array([30.0, 7.0, 12.5])
    assert np.allclose(model.cavity_force(q, u), 12.5 * H[:, 2], rtol=0, atol=1e-12)
    assert np.allclose(model.input_force(q, u), H @ u, rtol=0, atol=1e-11)
    assert np.array_equal(model.input_force(q, [30.0, 7.0, -4.0]),
                          model.cable_force(q, u))
    # and the cables' lengths still have one entry per cable
    assert model.cable_lengths(q).shape == (2,)


def test_cavity_volume_is_an_output_of_the_state(mixed, files):
    model = mixed
    robot = model.robot
    (cavity,) = robot.cavities
    verts, tris = octasphere(CENTRE, 1.6, 2)
    assert model.cavity_volumes(model.X0)[0] == pytest.approx(surface_volume(verts, tris),
                                                              rel=1e-12)
    assert cavity.rest_volume == pytest.approx(model.cavity_volumes(model.X0)[0], rel=1e-12)
    # the vertices lie inside the beam: interpolating weights, in [0, 1]
    assert cavity.weights.min() >= -1e-12 and np.allclose(cavity.weights.sum(axis=1), 1.0)
    # a uniform stretch by s of the whole body scales every volume by s³
    s = 1.01
    assert model.cavity_volumes(s * model.X0)[0] == pytest.approx(s**3 * cavity.rest_volume,
                                                                  rel=1e-12)


def test_pressure_inflates_the_cavity_in_a_step(files):
    robot = _robot(files, young_modulus=2000.0, gravity=[0.0, 0.0, 0.0])
    model = FEM(robot)
    u = np.full((30, 1), 20.0)
    q = model.X0.copy()
    v = np.zeros_like(q)
    for k in range(30):
        q, v = model.step(q, v, u[k])
    # the beam's coarse tets hold the bubble stiffly: a small but clear inflation
    assert model.cavity_volumes(q)[0] > 1.0003 * robot.cavities[0].rest_volume


def test_steps_with_a_cavity_solve_to_the_direct_solution(files):
    cables = [{"name": "pulled", "points": ROUTE, "pull_point": PULL, "max_tension": 100.0}]
    robot = _robot(files, cables=cables, young_modulus=5000.0)
    u = np.zeros((200, 2))
    u[10:110, 0] = 60.0
    u[40:, 1] = np.linspace(0.0, 400.0, 160)
    assert solve_accuracy(robot, u) <= 1e-9


def test_cavity_only_robot_simulates(files):
    robot = _robot(files, young_modulus=2000.0, gravity=[0.0, 0.0, 0.0])
    assert robot.cables == () and robot.n_inputs == 1
    model = FEM(robot)
    Q, _ = model.simulate(np.full((5, 1), 10.0), nodes=[robot.end_effector])
    assert Q.shape == (6, 1, 3)
    assert model.cable_lengths(model.X0).shape == (0,)
    q = model.static_equilibrium(np.array([20.0]))
    assert np.isfinite(q).all()


# ------------------------------------------------------------------ inputs and digest

def test_inputs_are_the_cables_then_the_cavities(mixed):
    robot = mixed.robot
    assert [(i.name, i.unit, i.lower, i.upper, i.kind) for i in robot.inputs] == [
        ("pulled", "mN", 0.0, 100.0, "cable"), ("tip", "mN", 0.0, 50.0, "cable"),
        ("bubble", "kPa", 0.0, 20.0, "cavity")]
    assert robot.input_upper.tolist() == [100.0, 50.0, 20.0]
    assert robot.input_upper.shape == (robot.n_inputs,)


def test_digest_covers_the_cavities(files, tmp_path):
    base = _robot(files)
    assert _robot(files).digest == base.digest
    assert _robot(files, cavities=[_cavity(files / "cavity.stl", max_pressure=21.0)]
                  ).digest != base.digest
    verts, tris = octasphere(CENTRE + [0.3, 0.0, 0.0], 1.6, 2)
    moved = tmp_path / "moved.stl"
    meshio.write(moved, meshio.Mesh(verts, [("triangle", tris)]))
    assert _robot(files, cavities=[_cavity(moved)]).digest != base.digest
    # the same surface in another file format (and folder) is the same robot
    same = tmp_path / "same.obj"
    verts, tris = octasphere(CENTRE, 1.6, 2)
    meshio.write(same, meshio.Mesh(verts, [("triangle", tris)]))
    assert _robot(files, cavities=[_cavity(same)]).digest == base.digest


def test_cable_only_robots_are_unchanged_by_the_cavity_code(files):
    cables = [{"name": "pulled", "points": ROUTE, "pull_point": PULL, "max_tension": 100.0}]
    robot = _robot(files, cables=cables, cavities=[])
    model = FEM(robot)
    q = _deformed(model, seed=2)
    assert np.array_equal(model.input_force(q, [40.0]), model.cable_force(q, [40.0]))
    assert robot.inputs[0].kind == "cable" and robot.cavities == ()


# ------------------------------------------------------------------ the PneuNet's cavity

def test_pneunet_cavity_volume(pneunet_table):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")             # the mesh's vertex/line/triangle cells
        robot = load_robot(pneunet_table, base_dir=REPO / "pipeline" / "configs")
    (cavity,) = robot.cavities
    assert cavity.n_vertices == 458 and len(cavity.triangles) == 912 and not cavity.flipped
    assert cavity.rest_volume == pytest.approx(8887.0, abs=1.0)
    assert FEM(robot).cavity_volumes(robot.points.ravel())[0] == pytest.approx(
        cavity.rest_volume, rel=1e-12)
    assert [(i.name, i.unit, i.upper, i.kind) for i in robot.inputs] == [
        ("cavity", "kPa", 1.5, "cavity")]
    assert robot.materials[0].tets.size == 100 and robot.end_effector == 29
    # every vertex lies in the volume mesh (up to float32 round-off of the STL)
    assert cavity.weights.min() >= -1e-6


def test_pneunet_config_is_the_scene():
    with open(REPO / "pipeline" / "configs" / "pneunet.toml", "rb") as fh:
        t = tomllib.load(fh)["robot"]
    assert (t["young_modulus"], t["poisson_ratio"], t["total_mass"]) == (500.0, 0.3, 0.04)
    assert (t["rayleigh_mass"], t["rayleigh_stiffness"]) == (0.1, 0.1)
    assert t["gravity"] == [-9810.0, 0.0, 0.0] and t["end_effector"] == 29
    assert t["fixed_box"] == [-10.0, 0.0, -20.0, 0.0, 30.0, 20.0]
    (layer,) = t["materials"]
    assert layer["box"] == [-100.0, 22.5, -8.0, -19.0, 28.0, 8.0]
    assert (layer["young_modulus"], layer["strict"]) == (1500.0, False)
    (cav,) = t["cavities"]
    assert cav["max_pressure"] == 1.5 and cav["surface"].endswith("pneunet_cavity.stl")


# ------------------------------------------------------------------ the Lamé sphere

def _shell(a: float, b: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A hollow sphere a < r < b meshed by gmsh, edge length growing from h at r = a."""
    with _gmsh_session(h) as gmsh:
        occ = gmsh.model.occ
        occ.cut([(3, occ.addSphere(0, 0, 0, b))], [(3, occ.addSphere(0, 0, 0, a))])
        occ.synchronize()
        field = gmsh.model.mesh.field.add("MathEval")
        gmsh.model.mesh.field.setString(field, "F", f"{h}*Sqrt(x*x+y*y+z*z)/{a}")
        gmsh.model.mesh.field.setAsBackgroundMesh(field)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        tets = gmsh.model.mesh.getElementsByType(4)[1]
    points, tets = _compact(np.asarray(tags, dtype=np.int64),
                            np.asarray(coords, dtype=np.float64).reshape(-1, 3),
                            np.asarray(tets, dtype=np.int64).reshape(-1, 4))
    # as read_mesh stores points, so that the cavity vertices are exactly mesh nodes
    return points.astype(np.float32).astype(str).astype(np.float64), tets


def test_thick_sphere_under_pressure_approaches_lame(tmp_path):
    a, b, young, nu, p = 10.0, 20.0, 1000.0, 0.3, 0.1
    errors = []
    for h in (3.0, 2.0, 1.4):
        points, tets = _shell(a, b, h)
        faces = boundary_faces(tets)
        r = np.linalg.norm(points, axis=1)
        inner = faces[(r[faces] < 0.5 * (a + b)).all(axis=1)]
        mesh, surface = tmp_path / f"shell{h}.vtu", tmp_path / f"inner{h}.vtk"
        meshio.write(mesh, meshio.Mesh(points, [("tetra", tets)]))
        # the boundary faces point out of the material, into the cavity: as written, the
        # surface is inward-oriented, which the robot reverses with a warning
        meshio.write(surface, meshio.Mesh(points, [("triangle", inner)]))
        table = {
            "mesh": str(mesh), "drop_unused_nodes": False, "young_modulus": young,
            "poisson_ratio": nu, "total_mass": 0.01, "gravity": [0.0, 0.0, 0.0], "dt": 0.01,
            # weak springs on every node hold the rigid motions, which the pressure (no
            # resultant, no moment) does not excite: 1e-4 mN/mm next to ~1e3 mN/mm elements
            "fixed_box": [-b - 1.0] * 3 + [b + 1.0] * 3, "fixed_stiffness": 1e-4,
            "end_effector": 0,
            "cavities": [{"name": "inner", "surface": str(surface), "max_pressure": 1.0}]}
        with pytest.warns(UserWarning, match="oriented inwards"):
            robot = load_robot(table)
        model = FEM(robot)
        # small strain: the static solve K(X0) Δq = H(X0) p, with the FEM's own factor
        H = model.input_matrix(model.X0)
        dq = model._solver.factorize(model.stiffness(model.X0).data).solve(H[:, 0] * p)
        u = dq.reshape(-1, 3)
        ur = np.einsum("ij,ij->i", u, points) / r
        exact = p * a**3 / (young * (b**3 - a**3)) * ((1 - 2 * nu) * r
                                                       + (1 + nu) * b**3 / (2 * r**2))
        errors.append(float(np.linalg.norm(ur - exact) / np.linalg.norm(exact)))
    assert errors[-1] <= 0.05
    assert errors[0] > errors[1] > errors[2]


# ------------------------------------------------------------------ the built-in finger

def test_pneufinger_generator():
    gen = generate("pneufinger", {"resolution": 5.0})
    verts, tris = gen.surfaces["cavity"]
    # the cavity's vertices are nodes of the mesh
    d = np.linalg.norm(verts[:, None, :] - gen.points[None, :, :], axis=2).min(axis=1)
    assert d.max() == 0.0
    # its volume is that of the union of the chamber and channel boxes
    from softrom.fem.generator import PNEUFINGER_DEFAULTS, _pneufinger_boxes

    _, boxes = _pneufinger_boxes(PNEUFINGER_DEFAULTS | {"resolution": 5.0})
    chambers, channel = boxes[:-1], boxes[-1]

    def vol(box: np.ndarray) -> float:
        return float(np.prod(np.maximum(box[3:] - box[:3], 0.0)))

    overlap = sum(vol(np.concatenate([np.maximum(c[:3], channel[:3]),
                                      np.minimum(c[3:], channel[3:])])) for c in chambers)
    expected = sum(vol(c) for c in chambers) + vol(channel) - overlap
    assert surface_volume(verts, tris) == pytest.approx(expected, rel=1e-9)


def test_pneufinger_config_bends_the_finger_under_pressure():
    with open(REPO / "pipeline" / "configs" / "pneufinger.toml", "rb") as fh:
        robot = load_robot(tomllib.load(fh)["robot"])
    assert 1000 <= robot.n_nodes <= 2000
    (cavity,) = robot.cavities
    assert cavity.surface == "generator:pneufinger/cavity" and not cavity.flipped
    assert robot.materials[0].name == "layer" and robot.inputs[0].unit == "kPa"
    # tied to their own nodes: one weight 1 per vertex
    assert np.array_equal(np.sort(cavity.weights, axis=1)[:, -1], np.ones(cavity.n_vertices))
    model = FEM(robot)
    rest = model.static_equilibrium()
    full = model.static_equilibrium(robot.input_upper)
    ee = robot.end_effector
    dy = full.reshape(-1, 3)[ee, 1] - rest.reshape(-1, 3)[ee, 1]
    assert dy < -2.0                          # curls towards the stiff layer's side (−y)
    assert model.cavity_volumes(full)[0] > model.cavity_volumes(rest)[0]


# ------------------------------------------------------------------ bad input

def _error(files, cavities, cables=None) -> RobotConfigError:
    with pytest.raises(RobotConfigError) as info:
        _robot(files, cavities=cavities, cables=cables)
    return info.value


def test_open_surface_says_how_many_edges_are_open(files, tmp_path):
    verts, tris = octasphere(CENTRE, 1.6, 2)
    path = tmp_path / "open.stl"
    meshio.write(path, meshio.Mesh(verts, [("triangle", tris[1:])]))
    err = _error(files, [_cavity(path)])
    assert err.key == "robot.cavities[0].surface"
    assert "not closed: 3 of" in str(err) and "bubble" in str(err) and "open.stl" in str(err)


def test_inward_surface_is_flipped_with_a_warning(files, tmp_path):
    verts, tris = octasphere(CENTRE, 1.6, 2)
    path = tmp_path / "inward.stl"
    meshio.write(path, meshio.Mesh(verts, [("triangle", tris[:, [0, 2, 1]])]))
    with pytest.warns(UserWarning, match=r"robot.cavities\[0\].surface: cavity 'bubble'.*"
                                         r"oriented inwards"):
        robot = _robot(files, cavities=[_cavity(path)])
    (cavity,) = robot.cavities
    assert cavity.flipped and cavity.rest_volume == pytest.approx(
        surface_volume(verts, tris), rel=1e-12)
    assert FEM(robot).cavity_volumes(robot.points.ravel())[0] > 0


def test_inconsistent_orientation_and_non_manifold_edges(files, tmp_path):
    verts, tris = octasphere(CENTRE, 1.6, 2)
    mixed_up = tris.copy()
    mixed_up[0] = mixed_up[0, [0, 2, 1]]
    path = tmp_path / "mixed.stl"
    meshio.write(path, meshio.Mesh(verts, [("triangle", mixed_up)]))
    assert "not consistently oriented" in str(_error(files, [_cavity(path)]))


def test_vertex_outside_the_mesh_names_the_cavity_and_vertex(files, tmp_path):
    verts, tris = octasphere(CENTRE, 1.6, 2)
    verts = verts.copy()
    verts[7] += [0.0, 0.0, 9.0]               # 6.5 mm above the beam's top face
    path = tmp_path / "poke.stl"
    meshio.write(path, meshio.Mesh(verts, [("triangle", tris)]))
    err = _error(files, [_cavity(path)])
    assert err.key == "robot.cavities[0].surface"
    # STL merges vertices by position, in order of first use: find the index it got
    read, _ = read_surface(path)
    j = int(np.argmin(np.linalg.norm(read - verts[7], axis=1)))
    assert "cavity 'bubble'" in str(err) and "lies in no tetrahedron" in str(err)
    assert f"vertex {j} " in str(err)


def test_cable_point_outside_the_mesh_names_the_cable_and_point(files):
    far = [*ROUTE[:5], [50.0, 0.0, 40.0], *ROUTE[5:]]
    err = _error(files, [], cables=[{"name": "C", "points": far, "max_tension": 1.0}])
    assert err.key == "robot.cables[0].points[5]"
    assert "cable 'C' points[5]" in str(err) and "lies in no tetrahedron" in str(err)


def test_unreadable_surface_names_the_file_and_format(files, tmp_path):
    path = tmp_path / "garbage.stl"
    path.write_bytes(b"solid nothing\n this is not an stl file\n")
    err = _error(files, [_cavity(path)])
    assert err.key == "robot.cavities[0].surface"
    assert str(err) == (f"robot.cavities[0].surface: {path}: cannot read surface as format "
                        "'stl' (ASCII): line 2: expected 'facet normal' or 'endsolid', got "
                        "'this is not an stl file'")
    err = _error(files, [_cavity(tmp_path / "missing.obj")])
    assert "missing.obj" in str(err) and "does not exist" in str(err)


def test_softrobots_obj_cavity_is_the_stl_cavity(files, tmp_path):
    """The cavity as SoftRobots stores one (an OBJ with normals, faces a//b, in groups) is
    the same cavity as the STL file of the same surface."""
    verts, tris = octasphere(CENTRE, 1.6, 2)
    lines = ["# cavity", "o bubble"] + [f"v {x!r} {y!r} {z!r}" for x, y, z in verts.tolist()]
    lines += ["vn 0 0 1", "g inner", "s 1"]
    lines += [f"f {a + 1}//1 {b + 1}//1 {c + 1}//1" for a, b, c in tris.tolist()]
    path = tmp_path / "bubble.obj"
    path.write_text("\n".join(lines) + "\n")
    (from_obj,) = _robot(files, cavities=[_cavity(path)]).cavities
    (from_stl,) = _robot(files).cavities
    assert from_obj.surface == str(path) and len(from_obj.triangles) == len(tris) == 128
    for name in ("vertices", "triangles", "tets", "nodes", "weights"):
        assert np.array_equal(getattr(from_obj, name), getattr(from_stl, name)), name
    assert from_obj.rest_volume == from_stl.rest_volume == surface_volume(verts, tris)


def test_surface_without_triangles(files, tmp_path):
    path = tmp_path / "lines.vtk"
    meshio.write(path, meshio.Mesh(np.eye(3), [("line", np.array([[0, 1], [1, 2]]))]))
    assert "no triangles (cell types: line)" in str(_error(files, [_cavity(path)]))


def test_bad_cavity_entries_name_their_key(files):
    good = _cavity(files / "cavity.stl")
    for entry, key, fragment in [
        (good | {"max_pressure": 0.0}, "robot.cavities[0].max_pressure", "must be > 0"),
        ({"name": "x", "surface": "a.stl"}, "robot.cavities[0].max_pressure", "missing"),
        (good | {"volume": 3}, "robot.cavities[0].volume", "unknown key"),
        (good | {"surface": 3}, "robot.cavities[0].surface", "expected a string"),
    ]:
        err = _error(files, [entry])
        assert err.key == key and fragment in str(err)
    err = _error(files, [good, good])
    assert err.key == "robot.cavities[1].name" and "duplicate" in str(err)
    err = _error(files, [good], cables=[{"name": "bubble", "attachment": [100.0, 0.0, 0.0],
                                         "pull_point": [100.0, 0.0, -1e3],
                                         "max_tension": 1.0}])
    assert err.key == "robot.cavities[0].name" and "unique" in str(err)
    err = _error(files, [])
    assert err.key == "robot.cables" and "at least one actuator" in str(err)


def test_mesh_dir_is_the_folder_of_the_mesh(files, tmp_path):
    robot = _robot(files, cavities=[_cavity("${MESH_DIR}/cavity.stl")])
    assert robot.cavities[0].surface == str(files / "cavity.stl")
    err = _error(files, [_cavity("${MESH_DIR}/nothing.stl")])
    assert "nothing.stl" in str(err) and "does not exist" in str(err)


def test_mesh_with_other_cells_uses_the_tets_and_warns(tmp_path):
    p, t = beam_mesh(100.0, 6.0, 5.0, 4, 1, 1)
    path = tmp_path / "mixed.vtk"
    faces = boundary_faces(t)
    meshio.write(path, meshio.Mesh(p, [("vertex", np.arange(3)[:, None]),
                                       ("triangle", faces), ("tetra", t)]), binary=False)
    with pytest.warns(MeshWarning, match=rf"using the {len(t)} tetrahedra; ignoring the other "
                                         rf"cells \(3 vertex, {len(faces)} triangle\)"):
        robot = load_robot(beam_table(str(path)))
    assert np.array_equal(robot.tets, t)


def test_overlapping_layers_add_their_stiffness(files):
    """Overlapping [[robot.materials]] boxes are allowed: each adds its force field."""
    def layer(name: str, e: float) -> dict:
        return {"name": name, "box": [-1.0, -10.0, -10.0, 101.0, 10.0, 10.0],
                "young_modulus": e}

    cables = [{"name": "tip", "attachment": [100.0, 0.0, 0.0],
               "pull_point": [100.0, 0.0, -1e3], "max_tension": 1.0}]
    two = FEM(_robot(files, cables=cables, cavities=[],
                     materials=[layer("a", 10_000.0), layer("b", 15_000.0)]))
    one = FEM(_robot(files, cables=cables, cavities=[], materials=[layer("ab", 25_000.0)]))
    q = _deformed(two, seed=1)
    f2, f1 = two.forces(q), one.forces(q)
    assert np.linalg.norm(f2 - f1) <= 1e-12 * np.linalg.norm(f1)


def test_replay_clips_every_input_to_its_own_bounds(mixed, tmp_path):
    from softrom.pipeline.commands.fem import clip_inputs, clip_warnings, read_inputs

    u = np.array([[120.0, 10.0, 25.0], [-1.0, 60.0, 5.0], [50.0, 20.0, -3.0]])
    clipped, report = clip_inputs(u, mixed.robot.inputs)
    assert clipped.tolist() == [[100.0, 10.0, 20.0], [0.0, 50.0, 5.0], [50.0, 20.0, 0.0]]
    assert [(c["key"], c["count"]) for c in report] == [
        ("robot.cables[0]", 2), ("robot.cables[1]", 1), ("robot.cavities[0]", 2)]
    assert clip_warnings(report, 3)[2] == (
        "clipped 2 of 3 pressures of cavity 'bubble' (robot.cavities[0]) to [0, 20] kPa; "
        "worst 25 kPa at step 0")
    path = tmp_path / "u.npz"
    np.savez(path, u=np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"shape \(T, 3\) for this robot's 3 inputs"):
        read_inputs(path, mixed.robot.n_inputs)
