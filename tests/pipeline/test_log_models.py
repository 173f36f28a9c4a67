"""Models from a measured robot log: ``[ssm] log`` / ``[koopman] log``, no ``[robot]``.

The log is made by the FEM of the built-in ``tiny`` robot, the way a user would record a real
robot: at rest, then holds of random inputs each followed by a release, then ramps.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from softrom.core.ssm import fit_ssm
from softrom.pipeline.cli import main
from softrom.stages.koopman import fit_koopman, resample
from softrom.stages.log import LogError, read_log

REST, HOLD, RELEASE, TRIALS, RAMP = 20, 30, 150, 8, 40


@pytest.fixture(scope="module")
def recording():
    """Tip positions (T + 1, 3) mm, inputs (T, m) mN, cable names, tip rest position."""
    from softrom.pipeline.config import load_config
    from softrom.stages.simulate import make_fem

    robot = load_config("tiny").robot
    model = make_fem(robot)
    q_eq = model.static_equilibrium()
    ee = int(robot.end_effector)
    m = len(robot.cables)
    limits = np.array([c.max_tension for c in robot.cables])
    rng = np.random.default_rng(0)
    blocks = [np.zeros((REST, m))]
    for _ in range(TRIALS):
        blocks += [np.tile(rng.uniform(0.1, 0.6, m) * limits, (HOLD, 1)), np.zeros((RELEASE, m))]
    points = rng.uniform(0.05, 0.6, (12, m)) * limits
    blocks += [np.linspace(points[j], points[j + 1], RAMP, endpoint=False) for j in range(11)]
    u = np.vstack(blocks)
    Q, _ = model.simulate(u, q_eq, nodes=np.array([ee]))
    return Q[:, 0, :], u, [c.name for c in robot.cables], q_eq[3 * ee:3 * ee + 3]


def write_log(path: Path, p: np.ndarray, u: np.ndarray, names: list[str]) -> Path:
    u = np.vstack([u, np.zeros((1, u.shape[1]))])      # the last row's input acts on nothing
    lines = [",".join(["t", *names, "x", "y", "z"])]
    lines += [",".join([f"{0.01 * k:.4f}", *(f"{v:.17g}" for v in u[k]),
                        *(f"{v:.17g}" for v in p[k])]) for k in range(p.shape[0])]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def log_config(tmp_path, recording) -> Path:
    p, u, names, _ = recording
    write_log(tmp_path / "run.csv", p, u, names)
    config = tmp_path / "robot-log.toml"
    config.write_text('[ssm]\nlog = "run.csv"\n\n[koopman]\nlog = "run.csv"\n\n'
                      '[model]\nname = "logbot"\n')
    return config


def invoke(*args) -> object:
    return CliRunner().invoke(main, [str(a) for a in args])


def test_the_log_gives_its_releases_and_rest_position(tmp_path, recording):
    p, u, names, tip_eq = recording
    log = read_log(write_log(tmp_path / "run.csv", p, u, names))
    assert log.dt == 0.01 and log.input_names == tuple(names)
    starts = [REST + HOLD + k * (HOLD + RELEASE) for k in range(TRIALS)]
    # Each release runs until the row where the next input starts, that row included.
    assert log.decays() == [(s, s + RELEASE + 1) for s in starts]
    # The rows at rest, up to the FEM's static-equilibrium tolerance.
    np.testing.assert_allclose(log.equilibrium(), tip_eq, atol=1e-7)


def test_a_log_only_config_builds_the_ssm_and_koopman_models(tmp_path, log_config,
                                                              recording):
    p, u, names, _ = recording
    tip_eq = p[:REST + 1].mean(axis=0)
    store = tmp_path / "store"
    result = invoke("run", "--config", log_config, "--store", store, "--json")
    assert result.exit_code == 0, result.output
    built = {r["stage"]: r["key"] for r in json.loads(result.stdout)}
    assert set(built) == {"koopman", "ssm"}
    with h5py.File(store / "ssm" / built["ssm"] / "data.h5") as f:
        V, R, B = f["V"][()], f["R"][()], f["B"][()]
        assert f.attrs["robot_digest"].startswith("log:")
        assert list(f.attrs["inputs"]) == names
        np.testing.assert_allclose(f["ee_equilibrium"][()], tip_eq, rtol=1e-15)
        one_step = float(f.attrs["one_step_rms_mm"])
    # The same fit on the segments known from how the log was made.
    rel = p - tip_eq
    starts = [REST + HOLD + k * (HOLD + RELEASE) for k in range(TRIALS)]
    expected = fit_ssm([rel[s:s + RELEASE + 1] for s in starts], [(rel, u)], dt=0.01, dim=6,
                       order=1, delays=4, cut_start=0.1, holdout_fraction=0.2)
    np.testing.assert_allclose(V, expected.V, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(R, expected.R, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(B, expected.B, rtol=1e-7, atol=1e-12)
    motion = float(np.sqrt(np.mean(np.sum((rel - rel.mean(axis=0)) ** 2, axis=1))))
    assert one_step < 0.05 * motion
    with h5py.File(store / "koopman" / built["koopman"] / "data.h5") as f:
        A = f["A"][()]
    np.testing.assert_allclose(A, fit_koopman([resample(p, u, 5)], dt=0.05).A,
                               rtol=1e-9, atol=1e-12)
    status = invoke("status", "--config", log_config, "--store", store)
    assert status.exit_code == 0 and "ssm" in status.output and "sample" not in status.output


def test_an_edited_log_is_a_new_model(tmp_path, log_config, recording):
    store = tmp_path / "store"
    first = json.loads(invoke("run", "--config", log_config, "--store", store,
                              "--json").stdout)
    csv = log_config.parent / "run.csv"
    lines = csv.read_text().splitlines()
    lines[-1] = lines[-1][:-1] + ("1" if lines[-1][-1] != "1" else "2")
    csv.write_text("\n".join(lines) + "\n")
    second = json.loads(invoke("run", "--config", log_config, "--store", store,
                               "--json").stdout)
    assert all(a["key"] != b["key"] for a, b in zip(first, second, strict=True))
    assert {r["status"] for r in second} == {"ran"}


BAD_LOGS = [
    ("t,u1,x,y\n0,0,1,2\n", "missing column(s) 'z'"),
    ("t,x,y,z\n0,1,2,3\n0.01,1,2,3\n0.02,1,2,3\n", "no input column"),
    ("t,u1,x,y,z,u1\n", "column 'u1' appears twice"),
    ("t,u1,x,y,z\n0,0,1,2,3\n0.01,0,1,nan,3\n0.02,0,1,2,3\n", "line 3, column 'y'"),
    ("t,u1,x,y,z\n0,0,1,2,3\n0.01,0,1,abc,3\n0.02,0,1,2,3\n", "not a number: 'abc'"),
    ("t,u1,x,y,z\n0,0,1,2,3\n0.01,0,1,2\n", "line 3: 4 values for 5 columns"),
    ("t,u1,x,y,z\n0,0,1,2,3\n0.01,0,1,2,3\n", "2 data rows"),
    ("t,u1,x,y,z\n0,0,1,2,3\n0.01,0,1,2,3\n0.01,0,1,2,3\n0.02,0,1,2,3\n",
     "line 4: t = 0.01 s does not increase"),
    ("t,u1,x,y,z\n" + "".join(f"{0.01 * k:.2f},0,1,2,3\n" for k in (0, 1, 2, 3, 6, 7)),
     "line 6: a gap: t jumps by 0.03 s"),
    ("t,u1,x,y,z\n" + "".join(f"{t},0,1,2,3\n" for t in (0, 0.01, 0.02, 0.0312, 0.04, 0.05)),
     "uneven sampling"),
]


@pytest.mark.parametrize("text, message", BAD_LOGS)
def test_bad_logs_name_the_problem(tmp_path, text, message):
    path = tmp_path / "run.csv"
    path.write_text(text)
    with pytest.raises(LogError, match="^run.csv: ") as info:
        read_log(path)
    assert message in str(info.value)


@pytest.mark.parametrize("release, message", [
    (12, "the longest release has 2 samples after ssm.cut_start = 0.1 s"),
    (None, "line 3, column 'x'"),
])
def test_a_bad_log_is_a_config_error_before_anything_runs(tmp_path, release, message):
    rows = [f"{0.01 * k:.2f},{1.0 if 5 < k < 10 else 0.0},{1 + 0.1 * k},2,3"
            for k in range(10 + (release or 30))]
    if release is None:
        rows[1] = rows[1].replace(",1.1,", ",,")
    (tmp_path / "run.csv").write_text("t,u1,x,y,z\n" + "\n".join(rows) + "\n")
    config = tmp_path / "short.toml"
    config.write_text('[ssm]\nlog = "run.csv"\n')
    result = invoke("run", "--config", config, "--store", tmp_path / "store")
    assert result.exit_code == 2, result.output
    assert "ssm.log" in result.output and message in result.output
    assert not (tmp_path / "store" / "ssm").exists()


def test_a_log_without_releases_is_refused(tmp_path):
    (tmp_path / "run.csv").write_text("t,u1,x,y,z\n" + "".join(
        f"{0.01 * k:.2f},{1.0 + k},1,2,3\n" for k in range(30)))
    with pytest.raises(LogError, match="no free decay"):
        read_log(tmp_path / "run.csv").equilibrium()


def test_the_controllers_of_a_log_config_run_on_the_ssm_as_plant(tmp_path, log_config):
    store = tmp_path / "store"
    # The metrics from 1 s after the start: the set-point held, not the approach to it.
    log_config.write_text(log_config.read_text() + "\n[control]\nstartup_time = 1.0\n")
    result = invoke("compare", "--config", log_config, "--store", store, "--task", "setpoint",
                    "--duration", "4", "--build", "--json", "--out", tmp_path / "report")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout[result.stdout.index("{"):])
    assert {"koopman", "ssmr"} <= set(report) and "tpwl" not in report
    assert "plant: the SSM fitted on run.csv" in result.output
    # The SSMR controller on its own model holds the reachable default set-point closely
    # (to ~0.13 mm RMS under the 0.32 mm measurement noise).
    assert report["ssmr"]["mse_mm2"] < 0.05
    tpwl = invoke("control", "--config", log_config, "--store", store, "--controller", "tpwl")
    assert tpwl.exit_code == 2
    assert "builds no model for tpwl" in tpwl.output


def test_the_ssm_plant_settles_where_the_flow_says(tmp_path, log_config):
    from softrom.runtime.loader import load_ssm
    from softrom.runtime.plant import SSMPlant

    store = tmp_path / "store"
    built = json.loads(invoke("run", "--config", log_config, "--store", store,
                              "--json").stdout)
    model, meta = load_ssm(store, {"ssm": next(r["key"] for r in built
                                               if r["stage"] == "ssm")})
    plant = SSMPlant(model, meta["ee_equilibrium"], 0.01, noise_std=0.0, seed=0)
    np.testing.assert_allclose(plant.end_effector()[3:], meta["ee_equilibrium"])
    u = np.full(model.n_inputs, 300.0)
    for _ in range(2000):
        plant.step(u)
    # The model is linear (order 1): it settles at x = -R⁻¹ B u.
    x_ss = -np.linalg.solve(model.R, model.B @ u)
    np.testing.assert_allclose(plant.x, x_ss, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(plant.measure(), plant.end_effector())
    assert np.linalg.norm(plant.end_effector()[:3]) < 1e-6
