"""Models from a real robot's recordings: the ``[log]`` table, no ``[robot]``.

The recordings are made by the FEM of the built-in ``tiny`` robot, the way a user would record
a real robot: holds of random inputs each followed by a release (every release one decay file,
its row 0 holding the released input), and two controlled runs (the holds and releases, then
ramps; the last run is held out).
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
from softrom.stages.log import LOG_TABLE, read_log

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


def write_csv(path: Path, p: np.ndarray, u: np.ndarray | None, names: list[str],
              time: bool = False) -> Path:
    """One episode: positions (T, 3) mm and inputs (T, m) (None: a decay pushed by hand)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    head = (["t"] if time else []) + (names if u is not None else []) + ["x", "y", "z"]
    lines = [",".join(head)]
    for k in range(p.shape[0]):
        row = [f"{0.01 * k:.4f}"] if time else []
        row += [f"{v:.17g}" for v in u[k]] if u is not None else []
        lines.append(",".join(row + [f"{v:.17g}" for v in p[k]]))
    path.write_text("\n".join(lines) + "\n")
    return path


def starts() -> list[int]:
    return [REST + HOLD + k * (HOLD + RELEASE) for k in range(TRIALS)]


TRIALS_END = REST + TRIALS * (HOLD + RELEASE)


def write_recordings(folder: Path, recording) -> None:
    """Decay files decays/decay_<k>.csv and the runs runs/run_1.csv, runs/run_2.csv."""
    p, u, names, _ = recording
    m = u.shape[1]
    for k, s in enumerate(starts()):
        inputs = np.zeros((RELEASE + 1, m))
        inputs[0] = u[s - 1]                          # the released input
        write_csv(folder / "decays" / f"decay_{k}.csv", p[s:s + RELEASE + 1], inputs, names)
    last = np.zeros((1, m))                           # the last row's input acts on nothing
    write_csv(folder / "runs" / "run_1.csv", p[:TRIALS_END + 1],
              np.vstack([u[:TRIALS_END], last]), names, time=True)
    write_csv(folder / "runs" / "run_2.csv", p[TRIALS_END:], np.vstack([u[TRIALS_END:], last]),
              names)


def log_toml(names: list[str]) -> str:
    return ('[log]\ndecays = ["decays/*.csv"]\nruns = ["runs/*.csv"]\nlength_unit = "mm"\n'
            f"inputs = {json.dumps(names)}\ntip = [\"x\", \"y\", \"z\"]\n")


@pytest.fixture
def log_config(tmp_path, recording) -> Path:
    write_recordings(tmp_path, recording)
    config = tmp_path / "robot-log.toml"
    config.write_text(log_toml(recording[2]) + '\n[model]\nname = "logbot"\n')
    return config


def log_table(config: Path) -> dict:
    from softrom.pipeline.config import load_config

    return load_config(config).tables["log"]


def invoke(*args) -> object:
    return CliRunner().invoke(main, [str(a) for a in args])


def test_the_recordings_give_their_episodes_and_rest_position(log_config, recording):
    p, u, names, tip_eq = recording
    log = read_log(log_table(log_config), log_config.parent)
    assert log.dt == 0.01 and log.input_names == tuple(names)
    assert [e.name for e in log.decays] == [f"decays/decay_{k}.csv" for k in range(TRIALS)]
    assert [e.name for e in log.runs] == ["runs/run_1.csv", "runs/run_2.csv"]
    assert log.held_out == {"runs/run_2.csv"}
    for e, s in zip(log.decays, starts(), strict=True):
        np.testing.assert_array_equal(e.tip, p[s:s + RELEASE + 1])
    np.testing.assert_array_equal(log.runs[0].u[:-1], u[:TRIALS_END])
    # Each decay settles near the FEM's static equilibrium in 1.5 s; the mean of their tails
    # is the log's rest position.
    rests = np.array([e.rest for e in log.decays])
    np.testing.assert_allclose(log.equilibrium, rests.mean(axis=0), rtol=1e-15)
    assert np.max(np.linalg.norm(rests - tip_eq, axis=1)) < 0.05 * max(e.amplitude
                                                                        for e in log.decays)


def test_a_log_only_config_builds_the_ssm_and_koopman_models(tmp_path, log_config,
                                                              recording):
    p, u, names, _ = recording
    log = read_log(log_table(log_config), log_config.parent)
    tip_eq = log.equilibrium
    store = tmp_path / "store"
    result = invoke("run", "--config", log_config, "--store", store, "--json")
    assert result.exit_code == 0, result.output
    built = {r["stage"]: r["key"] for r in json.loads(result.stdout)}
    assert set(built) == {"koopman", "ssm", "arx"}
    with h5py.File(store / "ssm" / built["ssm"] / "data.h5") as f:
        V, R, B = f["V"][()], f["R"][()], f["B"][()]
        assert f.attrs["robot_digest"] == f"log:{log.digest}"
        assert list(f.attrs["inputs"]) == names
        np.testing.assert_allclose(f["ee_equilibrium"][()], tip_eq, rtol=1e-15)
        one_step = float(f.attrs["one_step_rms_mm"])
    manifest = json.loads((store / "ssm" / built["ssm"] / "manifest.json").read_text())
    episodes = manifest["info"]["episodes"]
    assert set(episodes["decays"]) == {f"decays/decay_{k}.csv" for k in range(TRIALS)}
    assert episodes["holdout"] == ["runs/run_2.csv"]
    assert episodes["runs"]["runs/run_1.csv"] == log.runs[0].digest
    # The same fit on the segments known from how the recordings were made: each decay
    # relative to its own rest, the training run relative to the mean rest.
    decays = [p[s:s + RELEASE + 1] - e.rest for s, e in zip(starts(), log.decays, strict=True)]
    run_1 = p[:TRIALS_END + 1] - tip_eq
    expected = fit_ssm(decays, [(run_1, u[:TRIALS_END])], dt=0.01, dim=6, order=1, delays=4,
                       cut_start=0.1, holdout_fraction=0.0)
    np.testing.assert_allclose(V, expected.V, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(R, expected.R, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(B, expected.B, rtol=1e-7, atol=1e-12)
    # Measured on the held-out run (the ramps), which the fit never saw.
    rel = p[TRIALS_END:] - tip_eq
    motion = float(np.sqrt(np.mean(np.sum((rel - rel.mean(axis=0)) ** 2, axis=1))))
    assert one_step < 0.05 * motion
    with h5py.File(store / "koopman" / built["koopman"] / "data.h5") as f:
        A = f["A"][()]
        n_test = int(f.attrs["n_test"])
    np.testing.assert_allclose(A, fit_koopman([resample(p[:TRIALS_END + 1], u[:TRIALS_END], 5)],
                                              dt=0.05, holdout_fraction=0.0,
                                              past_input=False).A,
                               rtol=1e-9, atol=1e-12)
    assert n_test == (p.shape[0] - TRIALS_END - 1) // 5 - 1
    status = invoke("status", "--config", log_config, "--store", store)
    stages = [line.split()[0] for line in status.output.splitlines()[1:3]]
    assert status.exit_code == 0 and sorted(stages) == ["koopman", "ssm"]
    assert not any(line.startswith("sample ") for line in status.output.splitlines())


def test_an_edited_episode_is_a_new_model(tmp_path, log_config, recording):
    store = tmp_path / "store"
    first = json.loads(invoke("run", "--config", log_config, "--store", store,
                              "--json").stdout)
    csv = log_config.parent / "runs" / "run_1.csv"
    lines = csv.read_text().splitlines()
    lines[-1] = lines[-1][:-1] + ("1" if lines[-1][-1] != "1" else "2")
    csv.write_text("\n".join(lines) + "\n")
    second = json.loads(invoke("run", "--config", log_config, "--store", store,
                               "--json").stdout)
    assert all(a["key"] != b["key"] for a, b in zip(first, second, strict=True))
    assert {r["status"] for r in second} == {"ran"}
    explain = invoke("status", "--config", log_config, "--store", store)
    assert explain.exit_code == 0


def test_without_decays_only_koopman_is_built(tmp_path, log_config):
    log_config.write_text(log_config.read_text().replace('decays = ["decays/*.csv"]',
                                                         "decays = []"))
    result = invoke("run", "--config", log_config, "--store", tmp_path / "store", "--json")
    assert result.exit_code == 0, result.output
    assert [r["stage"] for r in json.loads(result.stdout)] == ["koopman", "arx"]


def test_the_log_table_is_declared_with_its_defaults():
    assert [k for k in LOG_TABLE] == ["decays", "runs", "rest", "rate_hz", "length_unit",
                                      "inputs", "tip", "observed", "holdout", "input_zero",
                                      "time"]
    assert LOG_TABLE["rate_hz"].default == 100.0 and LOG_TABLE["input_zero"].default == 1e-6
    assert LOG_TABLE["tip"].default == ["x3", "y3", "z3"]


def test_the_controllers_of_a_log_config_run_on_the_ssm_as_plant(tmp_path, log_config):
    store = tmp_path / "store"
    # The metrics from 1 s after the start: the set-point held, not the approach to it.
    log_config.write_text(log_config.read_text() + "\n[control]\nstartup_time = 1.0\n")
    result = invoke("compare", "--config", log_config, "--store", store, "--task", "setpoint",
                    "--duration", "4", "--build", "--json", "--out", tmp_path / "report")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout[result.stdout.index("{"):])
    assert {"koopman", "ssmr"} <= set(report) and "tpwl" not in report
    assert "plant: the SSM fitted on robot-log.toml" in result.output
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
