"""Stiffness layers ([[robot.materials]], docs/fem.md §4): selection, physics, errors."""

from __future__ import annotations

import meshio
import numpy as np
import pytest
import scipy.sparse as sp
from femtest_helpers import SHARED, beam_mesh, beam_table
from softrom.core.robot_table import MATERIAL_TABLE, ROBOT_TABLE, load_robot
from softrom.fem import FEM, RobotConfigError
from softrom.fem.kernels import element_stiffness
from softrom.fem.robot import Material, select_tets

PNEUNET_MESH = SHARED / "meshes" / "pneunet.vtk"

# beam_mesh(100, 6, 5, 12, 2, 2): 12 × 2 × 2 cells of 6 tets, cell length h = 100/12 mm
L, NX, NY, NZ = 100.0, 12, 2, 2
H = L / NX
EVERYWHERE = [-1.0, -10.0, -10.0, 101.0, 10.0, 10.0]
CLAMPED_HALF = [-1.0, -10.0, -10.0, 50.0, 10.0, 10.0]


@pytest.fixture(scope="module")
def beam_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("layers") / "beam.vtu"
    p, t = beam_mesh(L, 6.0, 5.0, NX, NY, NZ)
    meshio.write(path, meshio.Mesh(p, [("tetra", t)]))
    return str(path)


def _table(beam_path: str, materials=None, **overrides) -> dict:
    p, _ = beam_mesh(L, 6.0, 5.0, NX, NY, NZ)
    tip = int(np.argmax(p[:, 0] - 1e-3 * np.abs(p[:, 1]) - 1e-3 * np.abs(p[:, 2])))
    table = beam_table(beam_path, end_effector=tip, measured_nodes=[tip], **overrides)
    if materials is not None:
        table["materials"] = materials
    return table


def _layer(box=EVERYWHERE, **kw) -> dict:
    entry = {"name": "layer", "box": list(box), "young_modulus": 50_000.0}
    entry.update(kw)
    return entry


def _frame(p):
    ex = p[:, 1] - p[:, 0]
    ex /= np.linalg.norm(ex, axis=1, keepdims=True)
    ez = np.cross(ex, p[:, 2] - p[:, 0])
    ez /= np.linalg.norm(ez, axis=1, keepdims=True)
    return np.stack([ex, np.cross(ez, ex), ez], axis=2)


def _elastic_reference(model: FEM, q: np.ndarray, fields) -> tuple[np.ndarray, sp.csr_matrix]:
    """Σ over force fields (tet subset, E, ν) of −Q̂ K0_e (Q̂ᵀ x_e − X0_e) and Q̂ K0_e Q̂ᵀ:
    the element-matrix form of docs/fem.md §4, one field after the other (no springs, no
    gravity)."""
    x0, x = model.robot.points, q.reshape(-1, 3)
    f = np.zeros(model.n_dof)
    K = sp.csr_matrix((model.n_dof, model.n_dof))
    for sel, young, nu in fields:
        tets = model.robot.tets[sel]
        k0, _ = element_stiffness(x0, tets, young, nu)
        Q = _frame(x[tets]) @ _frame(x0[tets]).transpose(0, 2, 1)
        e = len(tets)
        Qh = np.zeros((e, 12, 12))
        for j in range(4):
            Qh[:, 3 * j:3 * j + 3, 3 * j:3 * j + 3] = Q
        local = np.einsum("eji,ej->ei", Qh, x[tets].reshape(e, 12)) - x0[tets].reshape(e, 12)
        fe = -np.einsum("eij,ejk,ek->ei", Qh, k0, local)
        ke = np.einsum("eij,ejk,elk->eil", Qh, k0, Qh)
        dof = (3 * tets[:, :, None] + np.arange(3)).reshape(e, 12)
        np.add.at(f, dof.ravel(), fe.ravel())
        K = K + sp.coo_matrix((ke.ravel(), (np.repeat(dof, 12, axis=1).ravel(),
                                            np.tile(dof, (1, 12)).ravel())),
                              shape=K.shape).tocsr()
    return f, K


def _deformed(model: FEM, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = model.X0.reshape(-1, 3)
    bend = np.column_stack([np.zeros(len(x)), 0.3 * x[:, 0] ** 2 / 100,
                            -0.5 * x[:, 0] ** 2 / 100])
    return (x + bend + 0.2 * rng.standard_normal(x.shape)).ravel()


def _elastic(model: FEM, q: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """Elastic force and tangent of the model at q, springs and gravity removed."""
    lin = model.linearize(q)
    fixed = (3 * model.robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    f = lin.f - np.tile(model.mass * model.robot.gravity, model.n_nodes)
    f[fixed] += model.robot.fixed_stiffness * (q[fixed] - model.X0[fixed])
    springs = np.zeros(model.n_dof)
    springs[fixed] = model.robot.fixed_stiffness
    return f, (lin.K - sp.diags(springs)).tocsr()


def _rel(a, b) -> float:
    if sp.issparse(a):
        return float(abs(a - b).max() / abs(b).max())
    return float(np.abs(a - b).max() / np.abs(b).max())


# ----------------------------------------------------------------- (a) the layer adds

def test_layer_everywhere_equals_twice_the_modulus(beam_path):
    layered = FEM(load_robot(_table(beam_path, [_layer()])))       # E + E, same ν
    double = FEM(load_robot(_table(beam_path, young_modulus=100_000.0)))
    assert layered.robot.materials[0].tets.size == len(layered.robot.tets) == 6 * NX * NY * NZ
    for q in (_deformed(layered, 0), _deformed(layered, 1), layered.X0 + 0.0):
        la, da = layered.linearize(q), double.linearize(q)
        assert _rel(la.f, da.f) <= 1e-12
        assert _rel(la.K, da.K) <= 1e-12
        assert _rel(la.D, da.D) <= 1e-12
    # and the dynamics follow: a short run under tension
    u = np.full((30, 1), 40.0)
    Qa, _ = layered.simulate(u)
    Qd, _ = double.simulate(u)
    assert np.abs(Qa - Qd).max() <= 1e-10 * np.abs(Qd - layered.X0).max()


def test_unequal_poisson_ratios_sum_the_two_element_stiffnesses(beam_path):
    layers = [_layer(CLAMPED_HALF, name="stiff", young_modulus=120_000.0, poisson_ratio=0.45),
              _layer([40.0, -10.0, -10.0, 80.0, 10.0, 10.0], name="soft", young_modulus=7_000.0,
                     poisson_ratio=-0.2, strict=False)]
    model = FEM(load_robot(_table(beam_path, layers)))
    r = model.robot
    fields = [(np.arange(len(r.tets)), r.young_modulus, r.poisson_ratio)]
    fields += [(m.tets, m.young_modulus, m.poisson_ratio) for m in r.materials]
    assert [m.poisson_ratio for m in r.materials] == [0.45, -0.2]
    for seed in (0, 1):
        q = _deformed(model, seed)
        f, K = _elastic(model, q)
        f_ref, K_ref = _elastic_reference(model, q, fields)
        assert _rel(f, f_ref) <= 1e-10
        assert _rel(K, K_ref) <= 1e-10
    # a layer is exactly zero at rest (same local rest positions as the base)
    f0, _ = _elastic(model, model.X0.copy())
    assert np.abs(f0).max() == 0.0


def test_poisson_ratio_defaults_to_the_base(beam_path):
    r = load_robot(_table(beam_path, [_layer()], poisson_ratio=0.42))
    assert r.materials[0].poisson_ratio == 0.42 and r.materials[0].strict is True
    assert "materials" in ROBOT_TABLE and set(MATERIAL_TABLE) == {
        "name", "box", "young_modulus", "poisson_ratio", "strict"}
    assert isinstance(r.materials[0], Material)


# ----------------------------------------------------- (b) a stiff layer on half a beam

def _tip_deflection(beam_path: str, materials) -> float:
    model = FEM(load_robot(_table(beam_path, materials, gravity=[0.0, 0.0, 0.0])))
    q = model.static_equilibrium(u=np.array([20.0]))     # 20 mN pulling the tip down (−z)
    x = model.robot.points
    tip = np.isclose(x[:, 0], L)
    return float(-(q - model.X0).reshape(-1, 3)[tip, 2].mean())


def test_half_layer_deflects_between_none_and_everywhere(beam_path):
    stiff = {"young_modulus": 200_000.0}
    none = _tip_deflection(beam_path, None)
    half = _tip_deflection(beam_path, [_layer(CLAMPED_HALF, **stiff)])
    full = _tip_deflection(beam_path, [_layer(**stiff)])
    assert none > half > full > 0
    # everywhere: E 50 → 250 MPa-scale, a linear-ish beam deflects ~5 times less
    assert none / full == pytest.approx(5.0, rel=0.05)
    # the clamped half carries most of the bending moment: well below the mean of the two
    assert half < 0.5 * (none + full)


def test_layer_tangent_matches_finite_differences(beam_path):
    base = FEM(load_robot(_table(beam_path)))
    model = FEM(load_robot(_table(beam_path, [_layer(CLAMPED_HALF, young_modulus=200_000.0)])))
    fixed = (3 * model.robot.fixed_nodes[:, None] + np.arange(3)).ravel()
    rng = np.random.default_rng(3)
    dq = rng.standard_normal(model.n_dof) * 1e-4
    dq[fixed] = 0.0

    def fd_error(m: FEM, q: np.ndarray, minus: FEM | None = None) -> float:
        df = m.forces(q + dq) - m.forces(q - dq)
        kdq = 2 * (m.linearize(q).K @ dq)
        if minus is not None:         # the layer's own part: layered − base model
            df -= minus.forces(q + dq) - minus.forces(q - dq)
            kdq -= 2 * (minus.linearize(q).K @ dq)
        return float(np.linalg.norm(df + kdq) / np.linalg.norm(kdq))

    # At rest there is no stress, so the missing rotation-derivative term vanishes and K is
    # the Jacobian: only the O(dq²) truncation and round-off are left.
    assert fd_error(model, model.X0.copy()) < 1e-6
    assert fd_error(model, model.X0.copy(), minus=base) < 1e-6
    # Deformed under tension: close to, not exactly, the Jacobian (docs/fem.md §4).
    q = model.static_equilibrium(u=np.array([30.0]))
    assert 1e-6 < fd_error(model, q) < 0.05
    assert 1e-6 < fd_error(model, q, minus=base) < 0.05


# ------------------------------------------------------------------- (c) selection

def test_strict_and_centroid_selection_on_the_beam(beam_path):
    points, tets = beam_mesh(L, 6.0, 5.0, NX, NY, NZ)
    cells_yz = NY * NZ
    # x ≤ 50 + 0.6 h cuts the 7th column of cells. Strict: only the 6 whole columns
    # (6 tets per cell). By centroid also the Kuhn tets of the cut cells whose centroid
    # is within 0.6 h: their centroids lie at 0.75, 0.5, 0.25, 0.25, 0.5, 0.75 h, so 4.
    box = [-1.0, -10.0, -10.0, 50.0 + 0.6 * H, 10.0, 10.0]
    strict = select_tets(points, tets, box, strict=True)
    centroid = select_tets(points, tets, box, strict=False)
    assert strict.size == 6 * 6 * cells_yz == 144
    assert centroid.size == 144 + 4 * cells_yz == 160
    assert set(strict) < set(centroid)
    # brute force, tet by tet
    lo, hi = np.array(box[:3]), np.array(box[3:])
    inside = [e for e in range(len(tets)) if all(((points[n] >= lo) & (points[n] <= hi)).all()
                                                for n in tets[e])]
    mid = [e for e in range(len(tets))
           if ((points[tets[e]].mean(axis=0) >= lo) & (points[tets[e]].mean(axis=0) <= hi)).all()]
    assert strict.tolist() == inside and centroid.tolist() == mid
    # bounds are inclusive: the box ending exactly on the grid line x = 50 keeps the
    # tets touching it in strict mode
    assert select_tets(points, tets, CLAMPED_HALF, strict=True).size == 144
    # through load_robot
    robot = load_robot(_table(beam_path, [_layer(box, name="a"),
                                          _layer(box, name="b", strict=False)]))
    assert [m.tets.size for m in robot.materials] == [144, 160]
    assert not robot.materials[0].tets.flags.writeable


def test_digest_covers_the_materials(beam_path):
    plain = load_robot(_table(beam_path))
    assert load_robot(_table(beam_path, [])).digest == plain.digest
    layered = load_robot(_table(beam_path, [_layer(CLAMPED_HALF)]))
    assert layered.digest != plain.digest
    for change in ({"young_modulus": 50_001.0}, {"poisson_ratio": 0.31}, {"strict": False},
                   {"name": "other"}, {"box": [-1.0, -10.0, -10.0, 60.0, 10.0, 10.0]}):
        entry = _layer(CLAMPED_HALF)
        entry.update(change)
        assert load_robot(_table(beam_path, [entry])).digest != layered.digest, change
    assert load_robot(_table(beam_path, [_layer(CLAMPED_HALF)])).digest == layered.digest


# ---------------------------------------------------------------------- (d) errors

@pytest.mark.parametrize(("entry", "key", "message"), [
    ({"box": [0, 0, 0, 1, 1]}, "robot.materials[1].box", "expected a list of 6 items"),
    ({"box": "everywhere"}, "robot.materials[1].box", "expected a list"),
    ({"box": [60, -10, -10, 50, 10, 10]}, "robot.materials[1].box",
     "min corner [60.0, -10.0, -10.0] exceeds max corner"),
    ({"box": [200, 0, 0, 300, 1, 1]}, "robot.materials[1].box",
     "selects no tetrahedron: strict = true needs all 4 nodes of a tet inside; the box holds "
     "0 nodes"),
    # x ≤ 4 mm < h/2: the 9 nodes of the clamped face, and the two Kuhn tets per first cell
    # whose centroid is at h/4
    ({"box": [-1, -10, -10, 4, 10, 10]}, "robot.materials[1].box",
     "the box holds 9 nodes, at most 3 of any one tet, and 8 tet centroids (strict = false "
     "would select 8)"),
    ({"box": [-1, -10, -10, 1, 10, 10], "strict": False}, "robot.materials[1].box",
     "strict = false needs a tet centroid inside; the box holds none (and 9 nodes)"),
    ({"young_modulus": 0.0}, "robot.materials[1].young_modulus", "must be > 0, got 0"),
    ({"young_modulus": -3.0}, "robot.materials[1].young_modulus", "must be > 0, got -3"),
    ({"young_modulus": "stiff"}, "robot.materials[1].young_modulus", "expected a number"),
    ({"poisson_ratio": 0.5}, "robot.materials[1].poisson_ratio", "must be in (-1, 0.5), got 0.5"),
    ({"poisson_ratio": -1.0}, "robot.materials[1].poisson_ratio", "must be in (-1, 0.5), got -1"),
    ({"strict": "yes"}, "robot.materials[1].strict", "expected true or false"),
    ({"youngs_modulus": 1.0}, "robot.materials[1].youngs_modulus", "unknown key; did you "
     "mean 'young_modulus'?"),
    ({"name": ""}, "robot.materials[1].name", "must be a non-empty string"),
    ({"name": "first"}, "robot.materials[1].name", "duplicate material name 'first'"),
])
def test_bad_material_entries_name_their_key(beam_path, entry, key, message):
    bad = _layer(CLAMPED_HALF, name="second")
    bad.update(entry)
    with pytest.raises(RobotConfigError) as info:
        load_robot(_table(beam_path, [_layer(name="first"), bad]))
    assert info.value.key == key
    assert message in str(info.value)


@pytest.mark.parametrize("missing", ["name", "box", "young_modulus"])
def test_missing_material_keys(beam_path, missing):
    entry = _layer()
    del entry[missing]
    with pytest.raises(RobotConfigError, match=r"missing") as info:
        load_robot(_table(beam_path, [entry]))
    assert info.value.key == f"robot.materials[0].{missing}"


@pytest.mark.parametrize(("value", "key"), [({"name": "x"}, "robot.materials"),
                                            ([3], "robot.materials[0]")])
def test_materials_must_be_a_list_of_tables(beam_path, value, key):
    with pytest.raises(RobotConfigError) as info:
        load_robot(_table(beam_path, value))
    assert info.value.key == key


# ------------------------------------------------------------ (e) the PneuNet layer

def _pneunet_table(materials) -> dict:
    if not PNEUNET_MESH.is_file():
        pytest.skip(f"SoftRobots meshes absent: {PNEUNET_MESH} not found")
    # docs: the PneunetGripper tutorial's finger; a cable stands in for the cavity (a robot
    # needs an input), pulling the tip node 29 (−115, 20, 0) away from the body.
    return {"mesh": str(PNEUNET_MESH), "young_modulus": 500.0, "poisson_ratio": 0.3,
            "total_mass": 0.04, "rayleigh_mass": 0.1, "rayleigh_stiffness": 0.1, "dt": 0.01,
            "gravity": [-9810.0, 0.0, 0.0], "fixed_box": [-10.0, 0.0, -20.0, 0.0, 30.0, 20.0],
            "cables": [{"name": "tip", "attachment": [-115.0, 20.0, 0.0],
                        "pull_point": [-215.0, 20.0, 0.0], "max_tension": 100.0}],
            "end_effector": 29, "materials": materials}


PNEUNET_LAYER = {"name": "stiff_layer", "box": [-100.0, 22.5, -8.0, -19.0, 28.0, 8.0],
                 "young_modulus": 1500.0, "poisson_ratio": 0.3, "strict": False}


def test_pneunet_stiff_layer_selects_100_of_1195_tets():
    robot = load_robot(_pneunet_table([PNEUNET_LAYER]))
    assert robot.n_nodes == 376 and len(robot.tets) == 1195
    assert robot.points[29].tolist() == [-115.0, 20.0, 0.0]
    (layer,) = robot.materials
    assert layer.tets.size == 100
    # the layer's stiffness is exactly what the two force fields add on those 100 tets
    plain = FEM(load_robot(_pneunet_table([])))
    model = FEM(robot)
    q = model.X0 + 0.05 * np.random.default_rng(0).standard_normal(model.n_dof)
    f, K = _elastic(model, q)
    f0, K0 = _elastic(plain, q)
    f_ref, K_ref = _elastic_reference(model, q, [(layer.tets, 1500.0, 0.3)])
    assert _rel(f - f0, f_ref) <= 1e-9
    assert _rel(K - K0, K_ref) <= 1e-9
    # strict selection of the same box takes no tet: the layer is one tet thick
    with pytest.raises(RobotConfigError, match=r"selects no tetrahedron.*strict = false would "
                                               r"select 100") as info:
        load_robot(_pneunet_table([dict(PNEUNET_LAYER, strict=True)]))
    assert info.value.key == "robot.materials[0].box"
