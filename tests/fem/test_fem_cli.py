"""``softrom replay`` and ``softrom bench fem`` on a small beam robot."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest
from click.testing import CliRunner
from femtest_helpers import beam_mesh
from softrom.core.robot_table import load_robot
from softrom.fem import FEM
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
max_tension = {max_tension}
"""

#: A second cable pulling the tip sideways, for the per-cable clipping test.
SIDE_CABLE = """
[[robot.cables]]
name = "side"
attachment = [100.0, 0.0, 0.0]
pull_point = [100.0, -1000000.0, 0.0]
max_tension = 50.0
"""


def _write_config(folder, name: str, max_tension: float = 100.0, extra: str = ""):
    p, t = beam_mesh(100.0, 6.0, 5.0, 8, 2, 2)
    if not (folder / "beam.vtu").exists():
        meshio.write(folder / "beam.vtu", meshio.Mesh(p, [("tetra", t)]))
    ee = int(np.argmin(np.linalg.norm(p - [100.0, 0.0, 0.0], axis=1)))
    path = folder / name
    path.write_text(ROBOT.format(ee=ee, max_tension=max_tension) + extra)
    return path


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    return _write_config(tmp_path_factory.mktemp("cfg"), "beam.toml")


@pytest.fixture(scope="module")
def config2(config):
    """The beam with two cables: "tip" (max 100 mN) and "side" (max 50 mN)."""
    return _write_config(config.parent, "beam2.toml", extra=SIDE_CABLE)


@pytest.fixture(scope="module")
def config_strong(config):
    """The beam with a cable whose actuator may pull 1e12 mN."""
    return _write_config(config.parent, "strong.toml", max_tension=1e12)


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
    # The cable's path travels with the body: its points follow the deformed tets.
    n = robot.points.shape[0]
    cable = robot.cables[0]
    path = last.points[n + (cable.pull_point is not None):][:len(cable.points)]
    assert np.abs(path - cable.points).max() > 0.1
    assert np.allclose(last.point_data["displacement"][n:][-len(cable.points):],
                       path - cable.points)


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


def test_replay_divergence_reports_step_and_time(tmp_path, config_strong):
    # Within this cable's limit (1e12 mN), so nothing is clipped and the tip is thrown away.
    u = np.zeros((40, 1))
    u[5:] = 1e9
    np.savez(tmp_path / "u.npz", u=u)
    res = _run("replay", "--config", config_strong, "--inputs", tmp_path / "u.npz", "--out",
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


def test_replay_in_range_inputs_warn_nothing(tmp_path, config):
    np.savez(tmp_path / "u.npz", u=np.r_[np.zeros((5, 1)), np.full((5, 1), 100.0)])
    res = _run("replay", "--config", config, "--inputs", tmp_path / "u.npz", "--out",
               tmp_path / "o.npz", "--json")
    assert res.exit_code == 0, res.output
    assert res.stderr == ""
    assert json.loads(res.stdout)["clipped"] == {"tip": 0}


def test_replay_clips_every_cable_to_its_limits_and_says_so(tmp_path, config2):
    T = 30
    u = np.zeros((T, 2))
    u[:, 0] = 40.0
    u[[3, 7, 12], 0] = [130.0, 250.5, 101.0]     # tip: 3 above its 100 mN, worst at step 7
    u[[20, 21], 0] = [-5.0, -1.0]               # and 2 below 0: 5 clipped in all
    u[:, 1] = 20.0
    u[[4, 9], 1] = [-80.0, 60.0]                # side: 2 clipped, worst -80 mN at step 4
    np.savez(tmp_path / "u.npz", u=u)
    out = tmp_path / "o.npz"
    res = _run("replay", "--config", config2, "--inputs", tmp_path / "u.npz", "--out", out,
               "--json")
    assert res.exit_code == 0, res.output
    lines = res.stderr.splitlines()
    assert lines == [
        "warning: clipped 5 of 30 tensions of cable 'tip' (robot.cables[0]) to [0, 100] mN; "
        "worst 250.5 mN at step 7",
        "warning: clipped 2 of 30 tensions of cable 'side' (robot.cables[1]) to [0, 50] mN; "
        "worst -80 mN at step 4",
    ]
    summary = json.loads(res.stdout)
    assert summary["clipped"] == {"tip": 5, "side": 2}
    # The simulation is the one of the clipped inputs, and records them.
    pre = np.clip(u, 0.0, [100.0, 50.0])
    data = np.load(out)
    np.testing.assert_array_equal(data["u"], pre)
    np.savez(tmp_path / "pre.npz", u=pre)
    res = _run("replay", "--config", config2, "--inputs", tmp_path / "pre.npz", "--out",
               tmp_path / "pre_out.npz", "--json")
    assert res.exit_code == 0, res.output
    assert res.stderr == ""
    assert json.loads(res.stdout)["clipped"] == {"tip": 0, "side": 0}
    ref = np.load(tmp_path / "pre_out.npz")
    for key in ("ee_q", "ee_v", "measured_q", "measured_v"):
        np.testing.assert_array_equal(data[key], ref[key])
    # Clipping changed the motion: the unclipped tensions would move the tip elsewhere.
    import tomllib

    robot = load_robot(tomllib.loads(config2.read_text())["robot"], base_dir=config2.parent)
    Q, _ = FEM(robot).simulate(np.maximum(u, 0.0), nodes=[robot.end_effector])
    assert not np.allclose(Q[:, 0], data["ee_q"])


def test_replay_clipping_warns_without_json_too(tmp_path, config):
    np.savez(tmp_path / "u.npz", u=np.full((4, 1), 1000.0))
    res = _run("replay", "--config", config, "--inputs", tmp_path / "u.npz", "--out",
               tmp_path / "o.npz", "--quiet")
    assert res.exit_code == 0, res.output
    assert res.stdout == ""
    assert res.stderr == ("warning: clipped 4 of 4 tensions of cable 'tip' (robot.cables[0]) "
                          "to [0, 100] mN; worst 1000 mN at step 0\n")


def test_bench_scale_json_two_coarse_diamonds():
    res = _run("bench", "scale", "--resolutions", "30,20", "--steps", 3, "--json")
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert {"command", "machine", "sizes", "exponents"} <= set(report)
    assert "--resolutions 30,20" in report["command"]
    sizes = report["sizes"]
    assert [s["resolution"] for s in sizes] == [30.0, 20.0]
    assert sizes[0]["nodes"] < sizes[1]["nodes"]
    for s in sizes:
        assert s["steps"] == 3
        for key in ("analysis_s", "factor_ms", "step_ms_median", "splu_factor_ms",
                    "step_over_splu", "factor_over_splu", "peak_rss_mib", "ordering_flops"):
            assert np.isfinite(s[key]) and s[key] > 0, (key, s[key])
        assert s["step_over_splu"] == pytest.approx(s["step_ms_median"] / s["splu_factor_ms"])
        assert s["ordering"] in s["ordering_candidates"]
        assert s["ordering_flops"] == s["ordering_candidates"][s["ordering"]]
        assert s["snapshot_bytes_per_step"] == 3 * 3 * s["nodes"] * 8
        assert 0 < s["snapshot_zstd_bytes_per_step"] <= 1.1 * s["snapshot_bytes_per_step"]
    exponents = report["exponents"]
    assert set(exponents) == {"analysis_s", "factor_ms", "step_ms_median", "splu_factor_ms"}
    assert all(np.isfinite(v) for v in exponents.values())


def test_bench_scale_markdown_table():
    res = _run("bench", "scale", "--resolutions", "30,25", "--steps", 2, "--quiet")
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].startswith("| resolution (mm) | nodes |") and "step / splu" in lines[0]
    assert lines[2].startswith("| 30 |") and lines[3].startswith("| 25 |")
    assert any(line.startswith("growth exponents") for line in lines)


@pytest.mark.parametrize("value,fragment", [
    ("30,abc", "'abc' is not a number"),
    ("30,-1", "'-1' must be a resolution"),
    ("30", "at least two"),
    ("30,30", "given twice"),
])
def test_bench_scale_bad_resolutions(value, fragment):
    res = _run("bench", "scale", "--resolutions", value, "--json")
    assert res.exit_code == 2
    assert "--resolutions" in res.output and fragment in res.output
    assert "Traceback" not in res.output


def test_bench_scale_needs_a_generated_robot(config):
    res = _run("bench", "scale", "--config", config, "--resolutions", "30,20")
    assert res.exit_code == 2
    assert "robot.generator" in res.output
