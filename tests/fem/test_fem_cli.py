"""``softrom replay`` and ``softrom bench fem`` on a small beam robot."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest
from click.testing import CliRunner
from femtest_helpers import beam_mesh
from softrom.fem import FEM, load_robot
from softrom.pipeline.cli import main

ROBOT = """
[robot]
name = "beam"
mesh = "beam.vtu"
young_modulus = 50000.0
poisson_ratio = 0.3
total_mass = 0.05
rayleigh_mass = 0.1
rayleigh_stiffness = 0.05
dt = 0.01
fixed_box = [-1e-6, -100.0, -100.0, 1e-6, 100.0, 100.0]
end_effector = {ee}
measured_nodes = [{ee}, 3]

[[robot.cables]]
name = "tip"
attachment = [100.0, 0.0, 0.0]
pull_point = [100.0, 0.0, -1000000.0]
max_tension = 100.0
"""


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cfg")
    p, t = beam_mesh(100.0, 6.0, 5.0, 8, 2, 2)
    meshio.write(folder / "beam.vtu", meshio.Mesh(p, [("tetra", t)]))
    ee = int(np.argmin(np.linalg.norm(p - [100.0, 0.0, 0.0], axis=1)))
    path = folder / "beam.toml"
    path.write_text(ROBOT.format(ee=ee))
    return path


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_replay_writes_trajectories_and_vtu_series(tmp_path, config):
    u = np.zeros((30, 1))
    u[10:] = 20.0
    np.savez(tmp_path / "u.npz", u=u)
    out = tmp_path / "run" / "out.npz"
    res = _run("replay", "--config", config, "--inputs", tmp_path / "u.npz", "--out", out,
               "--vtu-every", 10, "--quiet")
    assert res.exit_code == 0, res.output
    data = np.load(out)
    assert data["t"].shape == (31,) and data["t"][-1] == pytest.approx(0.30)
    assert data["ee_q"].shape == (31, 3) and data["ee_v"].shape == (31, 3)
    assert data["measured_q"].shape == (31, 2, 3) and data["measured_v"].shape == (31, 2, 3)
    # the same numbers as the library
    import tomllib

    robot = load_robot(tomllib.loads(config.read_text())["robot"], base_dir=config.parent)
    Q, V = FEM(robot).simulate(u, nodes=[robot.end_effector])
    assert np.array_equal(data["ee_q"], Q[:, 0]) and np.array_equal(data["ee_v"], V[:, 0])
    assert np.array_equal(data["measured_q"][:, 0], Q[:, 0])
    # the cable pulls the tip down
    assert data["ee_q"][-1, 2] < data["ee_q"][10, 2] - 0.1
    folder = tmp_path / "run" / "out_vtu"
    pvd = ET.parse(folder / "mesh.pvd").getroot()
    files = [d.get("file") for d in pvd.iter("DataSet")]
    assert files == [f"mesh_{k:06d}.vtu" for k in (0, 10, 20, 30)]
    last = meshio.read(folder / files[-1])
    assert np.allclose(last.points[robot.end_effector], Q[-1, 0])
    assert np.allclose(last.point_data["velocity"][robot.end_effector], V[-1, 0])


@pytest.mark.parametrize("content,fragment", [
    (None, "inputs file not found"),
    ({"v": np.zeros((3, 1))}, "no array 'u'"),
    ({"u": np.zeros((3, 2))}, "must have shape (T, 1)"),
    ({"u": np.array([[0.0], [np.nan], [1.0]])}, "u[1, 0] is nan"),
    ({"u": np.zeros((0, 1))}, "no steps"),
])
def test_replay_bad_inputs(tmp_path, config, content, fragment):
    path = tmp_path / "u.npz"
    if content is not None:
        np.savez(path, **content)
    res = _run("replay", "--config", config, "--inputs", path, "--out", tmp_path / "o.npz")
    assert res.exit_code == 2
    assert fragment in res.output and "u.npz" in res.output
    assert not (tmp_path / "o.npz").exists()


def test_replay_not_an_npz(tmp_path, config):
    path = tmp_path / "u.npz"
    path.write_text("hello")
    res = _run("replay", "--config", config, "--inputs", path, "--out", tmp_path / "o.npz")
    assert res.exit_code == 2 and "not a readable .npz" in res.output


def test_replay_divergence_reports_step_and_time(tmp_path, config):
    u = np.zeros((40, 1))
    u[5:] = 1e9
    np.savez(tmp_path / "u.npz", u=u)
    res = _run("replay", "--config", config, "--inputs", tmp_path / "u.npz", "--out",
               tmp_path / "o.npz")
    assert res.exit_code == 1
    assert "diverged at step" in res.output and "t = " in res.output


def test_replay_bad_config(tmp_path, config):
    bad = tmp_path / "bad.toml"
    bad.write_text(config.read_text().replace("poisson_ratio = 0.3", "poisson_ratio = 0.7")
                   .replace('"beam.vtu"', f'"{config.parent / "beam.vtu"}"'))
    np.savez(tmp_path / "u.npz", u=np.zeros((3, 1)))
    res = _run("replay", "--config", bad, "--inputs", tmp_path / "u.npz", "--out",
               tmp_path / "o.npz")
    assert res.exit_code == 2
    assert "robot.poisson_ratio" in res.output and "bad.toml" in res.output


def test_bench_fem_json(config):
    res = _run("bench", "fem", "--config", config, "--steps", 40, "--json")
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    for key in ("nodes", "step_ms_median", "splu_factor_ms_median", "ratio",
                "realtime_factor", "breakdown_ms", "max_solve_rel_error"):
        assert key in report
    assert report["nodes"] == 9 * 3 * 3
    assert report["ratio"] == pytest.approx(report["step_ms_median"]
                                            / report["splu_factor_ms_median"])
    assert set(report["breakdown_ms"]) == {"forces", "assembly", "solve"}
    assert report["max_solve_rel_error"] <= 1e-9
