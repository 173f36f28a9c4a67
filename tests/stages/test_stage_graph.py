"""The real stages through the stage graph, on a very coarse generated Diamond."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from softrom.pipeline import graph as G
from softrom.pipeline.config import ConfigError, load_config
from softrom.stages import STAGES, simulate
from softrom.stages.errors import StageError
from softrom.stages.snapshots import velocity_increments
from softrom.store import Store

CONFIG = """\
[robot]
name = "ci"
generator = "diamond"
generator_options = {{ resolution = 30.0 }}
young_modulus = 450.0
poisson_ratio = 0.45
total_mass = 0.5
rayleigh_mass = 0.1
rayleigh_stiffness = 0.1
dt = 0.01

[sample]
pod_ramps = 16
pod_steps = 12
tpwl_ramps = 12
tpwl_steps = 8
interpolation_points = 4
hold_steps = 10
settle_steps = 20
segment_steps = 120

[simulate]
chunk_steps = 32

[pod]
tolerance = 1e-3
{pod_extra}

[tpwl]
threshold = {threshold}

[koopman]
dt = 0.02

[validate]
duration = 0.5

[decay]
trajectories = 8
hold_s = 0.3
duration_s = 1.2
"""


def _config(tmp_path: Path, name: str = "ci", threshold: float = 200.0, pod_extra: str = "",
            extra: str = "") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(CONFIG.format(threshold=threshold, pod_extra=pod_extra) + extra)
    return path


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One complete build with --jobs 1 (shared by the tests of this module)."""
    tmp = tmp_path_factory.mktemp("build")
    cfg = load_config(_config(tmp))
    store = Store(tmp / "store")
    results = G.run(cfg, store, graph=G.default_graph(), jobs=1)
    return cfg, store, results, tmp


def _digests(store: Store, stage: str, key: str) -> dict[str, str]:
    return {k: v["sha256"] for k, v in store.open(stage, key).files.items()}


def test_build_is_complete_and_consistent(built):
    cfg, store, results, _ = built
    # every stage but those of a log and of an optional table the config lacks ([plant])
    assert [r.status for r in results] == ["ran"] * len(G.default_graph().for_config(cfg).stages)
    assert len(results) == len([s for s in STAGES if "log" not in s.uses]) - 1
    keys = {r.stage: r.key for r in results}
    assert store.read_ref(cfg.ref_name)["stages"] == keys
    robot = cfg.robot
    with store.open("pod", keys["pod"]).h5() as f:
        U, q_ref, C_z, z_ref = f["basis"][()], f["q_ref"][()], f["C_z"][()], f["z_ref"][()]
        C_y = f["C_y"][()]
        r = U.shape[1]
        assert f.attrs["snapshot"] == "velocity_increment"
        assert f.attrs["end_effector"] == robot.end_effector
        assert f["energy_discarded"][r] <= 1e-3 < f["energy_discarded"][r - 1]
        for name in ("basis", "q_ref", "C_z", "C_y", "singular_values"):
            assert f[name].attrs["units"] and f[name].attrs["description"]
    assert C_y.shape == (6 * len(robot.measured_nodes), 2 * r)
    z = store.open("simulate", keys["simulate"]).zarr()
    q_eq = z["q_equilibrium"][...]
    np.testing.assert_allclose(q_ref, q_eq)
    with store.open("tpwl", keys["tpwl"]).h5() as f:
        x, idx = f["x"][()], f["state_index"][()]
        A_c, B_c = f["A_c"][()], f["B_c"][()]
        N = x.shape[0]
        assert N >= 2 and idx[0] == 0
        assert A_c.shape == (N, 2 * r, 2 * r) and B_c.shape == (N, 2 * r, 4)
        np.testing.assert_array_equal(f.attrs["metric_weights"], [0] * r + [1] * r)
    # Points are projections of the stored full-order states, and C_z reads the end
    # effector of the projected state: the ROM output at a point is the FEM's, up to
    # the basis truncation.
    qf, vf = z["tpwl/q"][int(idx[-1])], z["tpwl/v"][int(idx[-1])]
    np.testing.assert_allclose(x[-1], np.concatenate([U.T @ vf, U.T @ (qf - q_ref)]),
                               atol=1e-9)
    ee = robot.end_effector
    approx = (C_z @ x[-1] + z_ref)[3:]
    exact = qf[3 * ee:3 * ee + 3]
    assert np.linalg.norm(approx - exact) < 0.5
    # The simulate artifact's snapshots: first segment starts at rest, the velocity
    # increments (not stored) are differences of the stored velocities within segments.
    X0 = np.asarray(robot.points, dtype=np.float64).ravel()
    np.testing.assert_array_equal(z["pod/q"][0], X0)
    assert "dv" not in z["pod"]
    sf = z["pod/step_from"][...]
    v_all = z["pod/v"][...]
    np.testing.assert_array_equal(np.vstack(list(velocity_increments(z, "pod"))),
                                  v_all[sf + 1] - v_all[sf])
    with store.open("discretize", keys["discretize"]).h5() as f:
        assert set(f) == {"dt_0.05", "dt_0.01"}
        A01, B01 = f["dt_0.01/A"][()], f["dt_0.01/B"][()]
    with store.open("lqr", keys["lqr"]).h5() as f:
        gain = f["gain"][()]
        assert gain.shape == (N, 4, 2 * r) and f.attrs["dt"] == 0.01
    rho = max(np.abs(np.linalg.eigvals(A01[i] + B01[i] @ gain[i])).max() for i in range(N))
    assert rho < 1
    with store.open("linear", keys["linear"]).h5() as f:
        assert f["dt_0.01/gain"].shape == (4, 2 * r)
        assert f["dt_0.01/observer_gain"].shape == (2 * r, C_y.shape[0])
        np.testing.assert_allclose(f["x"][()], np.zeros(2 * r), atol=1e-9)  # ref = eq.
    with store.open("koopman", keys["koopman"]).h5() as f:
        assert f["A"].shape == (66, 66) and f["exponents"].shape == (66, 10)
        assert f.attrs["dt"] == 0.02 and np.isfinite(f.attrs["open_loop_rms_mm"])
    v = store.open("validate", keys["validate"])
    assert 0 <= v.manifest["info"]["rms_mm"] <= v.manifest["info"]["max_mm"] < 20
    with v.h5() as f:
        assert f["ee_fem"].shape == (51, 3)
        np.testing.assert_allclose(f["ee_fem"][0], f["ee_rom"][0], atol=1e-6)


def test_unchanged_rebuild_is_cached_and_lqr_change_reruns_only_lqr(built):
    cfg, store, results, tmp = built
    again = G.run(cfg, store, graph=G.default_graph())
    assert {r.status for r in again} == {"cached"}
    changed = load_config(_config(tmp, extra="\n[lqr]\nr_weight = 2e-5\n"))
    res = {r.stage: r.status for r in G.run(changed, store, graph=G.default_graph())}
    assert [s for s, status in res.items() if status == "ran"] == ["lqr"]


def test_rerun_reproduces_every_digest(built):
    cfg, store, _, _ = built
    out = G.rerun(cfg, store, graph=G.default_graph(),
                  stages=["tpwl", "koopman"])
    assert [(r.stage, r.status) for r in out] == [(r.stage, "same") for r in out]


def test_jobs_two_is_bit_identical_and_simulation_resumes(built, tmp_path, monkeypatch):
    cfg, store, results, _ = built
    keys = {r.stage: r.key for r in results}
    ref = _digests(store, "simulate", keys["simulate"])
    # An interrupted simulation: segment 3 fails after segments 0-2 were finished.
    store2 = Store(tmp_path / "store2")
    real = simulate._segment
    calls: list[str] = []
    sample_art = store.open("sample", keys["sample"])
    n_pod = len(sample_art.read("pod/segment_start"))
    names = [f"pod-{i:05d}" for i in range(n_pod)] + \
        [f"tpwl-{i:05d}" for i in range(len(sample_art.read("tpwl/segment_start")))]
    assert len(names) >= 5

    def flaky(task):
        name = f"{task['run']}-{task['segment']:05d}"
        if name == names[3] and not calls.count("failed"):
            calls.append("failed")
            raise KeyboardInterrupt
        calls.append(name)
        return real(task)

    monkeypatch.setattr(simulate, "_segment", flaky)
    graph = G.default_graph()
    with pytest.raises(KeyboardInterrupt):
        G.run(cfg, store2, ["simulate"], graph=graph, jobs=1)
    assert calls[:3] == names[:3]
    monkeypatch.setattr(simulate, "_segment", real)
    # Resume with two worker processes: the three finished segments are not recomputed.
    res = G.run(cfg, store2, ["simulate"], graph=graph, jobs=2)
    assert res[-1].status == "ran"
    info = store2.open("simulate", res[-1].key).manifest["info"]
    n_segments = sum(len(store.open("sample", keys["sample"]).read(f"{run}/segment_start"))
                     for run in ("pod", "tpwl"))
    assert info["simulated_segments"] == n_segments - 3
    assert _digests(store2, "simulate", res[-1].key) == ref


def test_bad_inputs_name_the_parameter(tmp_path, built):
    _, store, _, _ = built
    graph = G.default_graph()
    cases = [
        (dict(threshold=1e9), None, "tpwl", "tpwl.threshold"),
        (dict(pod_extra="rank = 5000"), None, "pod", "pod.rank"),
        (dict(pod_extra="reference = 'settled'\nsettled_time = 0.5"), None, "pod",
         "pod.settled_time"),
    ]
    for kwargs, change, stage, key in cases:
        path = _config(tmp_path, **kwargs)
        if change:
            path.write_text(path.read_text().replace(*change))
        cfg = load_config(path)
        with pytest.raises(G.StageFailed) as info:
            G.run(cfg, store, [stage], graph=graph)
        assert isinstance(info.value.cause, StageError)
        assert info.value.cause.key == key, str(info.value.cause)
    # A Koopman step that is no whole number of FEM steps stops the config, before any stage.
    path = _config(tmp_path)
    path.write_text(path.read_text().replace("dt = 0.02", "dt = 0.015"))
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert err.value.key == "koopman.dt" and "robot.dt = 0.01 s" in err.value.problem
    # A diverged snapshot run.
    diverge = tmp_path / "div.toml"
    diverge.write_text(_config(tmp_path).read_text().replace(
        "chunk_steps = 32", "chunk_steps = 32\ndivergence_mm = 0.5"))
    with pytest.raises(G.StageFailed) as info:
        G.run(load_config(diverge), Store(tmp_path / "s3"), ["simulate"], graph=graph)
    assert info.value.cause.key == "simulate.divergence_mm"
    assert "diverged in segment 0" in str(info.value.cause)


def test_ssm_data_and_model(built):
    cfg, store, results, _ = built
    keys = {r.stage: r.key for r in results}
    decay = store.open("decay", keys["decay"])
    with decay.h5() as f:
        ee, u = f["ee"][()], f["u_hold"][()]
    limits = np.array([c.max_tension for c in cfg.robot.cables])
    assert ee.shape == (8, 121, 3) and u.shape == (8, limits.size)
    assert np.all((u >= 0) & (u <= limits))
    # Released from a deformed state, every decay comes back towards the equilibrium.
    start, end = np.linalg.norm(ee[:, 0], axis=1), np.linalg.norm(ee[:, -1], axis=1)
    assert np.all(start > 0.5) and np.all(end < 0.5 * start)
    ssm = store.open("ssm", keys["ssm"])
    assert ssm.inputs == {"decay": keys["decay"], "simulate": keys["simulate"]}
    with ssm.h5() as f:
        V, eig = f["V"][()], f["eigenvalues"][()]
        np.testing.assert_allclose(V.T @ V, np.eye(V.shape[1]), atol=1e-10)
        assert f.attrs["delays"] == 4 and V.shape == (15, 6)
        assert np.all(eig[:, 0] < 0)          # the fitted free motion decays
        assert 0 < f.attrs["one_step_rms_mm"] < 5.0


def test_status_summaries(built):
    cfg, store, results, _ = built
    for stage in G.default_graph().for_config(cfg).stages.values():
        if stage.summary is None:
            continue
        key = next(r.key for r in results if r.stage == stage.name)
        text = stage.summary(store.open(stage.name, key))
        assert "nan" not in text.lower() and "none" not in text.lower(), (stage.name, text)


def test_manifests_record_selection_stats(built):
    _, store, results, _ = built
    key = next(r.key for r in results if r.stage == "tpwl")
    info = store.open("tpwl", key).manifest["info"]
    for k in ("n_points", "error_mean", "error_max", "n_tested", "select_s", "linearize_s"):
        assert k in info
    json.dumps(info)
