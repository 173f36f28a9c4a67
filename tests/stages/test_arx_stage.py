"""Stage ``arx``: the linear delay model built from a log's recordings (runs alone suffice)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from softrom.core.arx import ARX
from softrom.core.prediction import Episode, windowed_rmse
from softrom.core.schema import validate_table
from softrom.pipeline.cli import main
from softrom.stages.arx import STAGE
from softrom.stages.log import LOG_TABLE

D = 2
INPUTS = ["u1", "u2"]
TIP = ["x", "y", "z"]


def true_system():
    """A stable ARX system of the tip (mm) with 2 delays and 2 inputs."""
    rng = np.random.default_rng(4)
    M = np.hstack([1.5 * np.eye(3), -0.6 * np.eye(3), np.zeros((3, 3))])
    M += 0.05 * rng.standard_normal(M.shape)
    companion = np.eye(9, k=-3)
    while True:
        companion[:3] = M
        if max(abs(np.linalg.eigvals(companion))) < 0.98:
            break
        M *= 0.98
    # The constant puts the rest near (100, -300, 50) mm.
    rest = np.array([100.0, -300.0, 50.0])
    e = rest - M @ np.tile(rest, D + 1)
    return M, 20.0 * rng.standard_normal((3, 2)), e


def simulate(M, G, e, u: np.ndarray, y0: np.ndarray) -> np.ndarray:
    y = np.zeros((u.shape[0], 3))
    y[:D + 1] = y0
    for k in range(D, u.shape[0] - 1):
        y[k + 1] = M @ y[k - np.arange(D + 1)].ravel() + G @ u[k] + e
    return y


def write(path: Path, u: np.ndarray | None, y: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    head = (INPUTS if u is not None else []) + TIP
    rows = [",".join(head)]
    for k in range(y.shape[0]):
        values = ([*u[k]] if u is not None else []) + [*y[k]]
        rows.append(",".join(repr(float(v)) for v in values))
    path.write_text("\n".join(rows) + "\n")


@pytest.fixture
def log_config(tmp_path):
    """Two decays (one pushed by hand) and three runs of the true system; the last run is
    held out."""
    M, G, e = true_system()
    rng = np.random.default_rng(0)
    rest = np.array([100.0, -300.0, 50.0])
    episodes = {}
    for k in range(3):
        u = np.repeat(rng.uniform(-0.5, 0.5, (30, 2)), 10, axis=0)
        y = simulate(M, G, e, u, rest + rng.normal(0, 2, (D + 1, 3)))
        write(tmp_path / "runs" / f"run_{k}.csv", u, y)
        episodes[f"runs/run_{k}.csv"] = Episode(0.01 * np.arange(300), u, y, kind="run")
    for k, hand in enumerate((False, True)):
        u = np.zeros((200, 2))
        y = simulate(M, G, e, u, rest + rng.normal(0, 8, (D + 1, 3)))
        write(tmp_path / "decays" / f"decay_{k}.csv", None if hand else u, y)
        episodes[f"decays/decay_{k}.csv"] = Episode(0.01 * np.arange(200), u, y, kind="decay")
    config = tmp_path / "log.toml"
    config.write_text('[model]\nname = "arxbot"\n[log]\ndecays = ["decays/*.csv"]\n'
                      'runs = ["runs/*.csv"]\nlength_unit = "mm"\n'
                      f'inputs = {json.dumps(INPUTS)}\ntip = {json.dumps(TIP)}\n'
                      f'[arx]\ndelays = {D}\ndecays = true\ninputs_from = "all"\n')
    return config, episodes, (M, G, e)


def build(config: Path, store: Path) -> dict[str, str]:
    out = CliRunner().invoke(main, ["run", "--config", str(config), "--store", str(store),
                                    "--json"])
    assert out.exit_code == 0, out.output
    return {r["stage"]: r["key"] for r in json.loads(out.stdout)}


def test_the_stage_fits_the_training_episodes_and_scores_the_held_out_run(tmp_path, log_config):
    config, episodes, (M, G, e) = log_config
    built = build(config, tmp_path / "store")
    assert {"arx", "ssm", "koopman"} <= set(built)
    train = [episodes[n] for n in ("decays/decay_0.csv", "decays/decay_1.csv",
                                   "runs/run_0.csv", "runs/run_1.csv")]
    expected = ARX.fit(train, D, inputs="all")
    art = tmp_path / "store" / "arx" / built["arx"]
    with h5py.File(art / "data.h5") as f:
        A, B, c = f["A"][()], f["B"][()], f["c"][()]
        attrs = dict(f.attrs)
        np.testing.assert_array_equal(f["tip_index"][()], [0, 1, 2])
        lo, hi = f["tip_range"][()]
    np.testing.assert_allclose(A, expected.A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(B, expected.B, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c, expected.c, rtol=0, atol=1e-9)
    # Noise-free data of an ARX system: the fit is the system.
    A_true = M.copy()
    A_true[:, :3] -= np.eye(3)
    np.testing.assert_allclose(A, A_true, atol=1e-7)
    np.testing.assert_allclose(B, G, atol=1e-6)
    assert attrs["dt"] == 0.01 and attrs["delays"] == D
    assert list(attrs["observed"]) == TIP and list(attrs["inputs"]) == INPUTS
    assert str(attrs["robot_digest"]).startswith("log:")
    held = episodes["runs/run_2.csv"]
    errors = windowed_rmse(expected.predict, [held], [0.01, 1.0, "all"], 0.01, D)
    assert attrs["one_step_rms_mm"] == pytest.approx(errors["0.01"], abs=1e-9)
    assert attrs["open_loop_1s_rms_mm"] == pytest.approx(errors["1"], abs=1e-9)
    assert attrs["whole_run_rms_mm"] == pytest.approx(errors["all"], abs=1e-9)
    assert attrs["whole_run_rms_mm"] < 1e-6
    assert attrs["n_test"] == 300 and attrs["n_train"] == 2 * (199 - D) + 2 * (299 - D)
    every = np.vstack([ep.y for ep in train])
    np.testing.assert_array_equal(lo, every.min(axis=0))
    np.testing.assert_array_equal(hi, every.max(axis=0))
    manifest = json.loads((art / "manifest.json").read_text())
    assert manifest["info"]["episodes"]["holdout"] == ["runs/run_2.csv"]
    status = CliRunner().invoke(main, ["status", "--config", str(config), "--store",
                                       str(tmp_path / "store")])
    assert status.exit_code == 0
    assert (f"held-out tip RMSE one-step (10 ms) {attrs['one_step_rms_mm']:.3g} mm, 1 s open "
            f"loop {attrs['open_loop_1s_rms_mm']:.3g} mm" in status.output)


def test_runs_alone_build_it_and_the_input_term_is_fitted_on_the_runs(tmp_path, log_config):
    config, episodes, _ = log_config
    runs = [episodes["runs/run_0.csv"], episodes["runs/run_1.csv"]]
    # Decays about another rest (hysteresis): a joint fit's constant is a compromise.
    decays = []
    for k, hand in enumerate((False, True)):
        ep = episodes[f"decays/decay_{k}.csv"]
        ep = Episode(ep.t, ep.u, ep.y + 3.0, kind="decay")
        write(config.parent / "decays" / f"decay_{k}.csv", None if hand else ep.u, ep.y)
        decays.append(ep)
    assert np.abs(ARX.fit(decays + runs, D).c - ARX.fit(runs, D).c).max() > 1e-3
    config.write_text(config.read_text().replace('inputs_from = "all"', 'inputs_from = "runs"'))
    built = build(config, tmp_path / "store")
    with h5py.File(tmp_path / "store" / "arx" / built["arx"] / "data.h5") as f:
        expected = ARX.fit(decays + runs, D, inputs="runs")
        np.testing.assert_allclose(f["A"][()], expected.A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(f["B"][()], expected.B, rtol=0, atol=1e-12)
    # The default: the runs alone, whether the log has decays or not.
    text = config.read_text().replace("decays = true\n", "")
    config.write_text(text)
    with_decays = build(config, tmp_path / "store")["arx"]
    config.write_text(text.replace('decays = ["decays/*.csv"]', "decays = []"))
    built = build(config, tmp_path / "store")
    assert "arx" in built and "ssm" not in built
    for key in (with_decays, built["arx"]):
        with h5py.File(tmp_path / "store" / "arx" / key / "data.h5") as f:
            np.testing.assert_allclose(f["A"][()], ARX.fit(runs, D).A, rtol=0, atol=1e-12)
            np.testing.assert_allclose(f["c"][()], ARX.fit(runs, D).c, rtol=0, atol=1e-9)


def test_every_run_held_out_is_a_config_error(tmp_path, log_config):
    config, _, _ = log_config
    config.write_text(config.read_text().replace(
        "[arx]", 'holdout = ["runs/run_0.csv", "runs/run_1.csv", "runs/run_2.csv"]\n[arx]'))
    out = CliRunner().invoke(main, ["run", "arx", "--config", str(config), "--store",
                                    str(tmp_path / "store")])
    assert out.exit_code == 2 and "(every run is held out: log.holdout)" in out.output
    log = tomllib.loads(config.read_text())["log"]
    tables = {"log": validate_table("log", LOG_TABLE, log, config.parent)}
    assert STAGE.checks[0](tables) == ("log.runs: no controlled run to fit arx's input term "
                                       "on (every run is held out: log.holdout)")


def test_a_fem_config_does_not_build_it():
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph

    graph = default_graph()
    assert "arx" in graph
    assert "arx" not in graph.for_config(load_config("tiny"))


def test_control_runs_the_arx_controller_on_the_logs_ssm(tmp_path, log_config):
    config, _, _ = log_config
    config.write_text(config.read_text() + (
        '[control]\ntrack = ["x", "z"]\nx_bounds = [60.0, 140.0]\ny_bounds = [-400.0, -200.0]\n'
        'z_bounds = [10.0, 90.0]\nstartup_time = 1.0\nduration = 4.0\n'
        '[task]\nname = "setpoint"\ncenter_x = 101.0\ncenter_y = -300.0\ncenter_z = 51.0\n'))
    store = tmp_path / "store"
    out = CliRunner().invoke(main, ["control", "--config", str(config), "--store", str(store),
                                    "--controller", "arx", "--build", "--json"])
    assert out.exit_code == 0, out.output
    report = json.loads(out.stdout[out.stdout.index("{"):])
    assert report["controller"] == "arx" and set(report["model"]) == {"arx"}
    # A plan every control.dt from settle_time (2 s) to the last sample at 4 s, both in.
    assert report["calls"] == int(round((4.0 - 2.0) / 0.05)) + 1 and report["fallbacks"] == 0
    assert np.isfinite(report["mse_mm2"])
    assert "plant: the SSM fitted on log.toml" in out.output
    again = CliRunner().invoke(main, ["control", "--config", str(config), "--store",
                                      str(store), "--controller", "arx", "--json"])
    assert json.loads(again.stdout[again.stdout.index("{"):])["stored"] is True
