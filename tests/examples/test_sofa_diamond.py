"""The paper's recorded SOFA closed loops as a recording: convert, build SSMR and Koopman."""

from __future__ import annotations

import importlib.util
import json
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.core.prediction import Episode, Persistence, windowed_rmse
from softrom.pipeline.cli import main
from softrom.pipeline.config import load_config
from softrom.stages.log import log_of

REPO = Path(__file__).resolve().parents[2]
SOFA = REPO / ".." / "shared" / "data" / "sofa"
pytestmark = pytest.mark.skipif(
    not all((SOFA / f"{n}_sim.npz").is_file() for n in ("scp", "koopman", "rompc")),
    reason=f"the paper's SOFA recordings are not at {SOFA} (scp/koopman/rompc_sim.npz)")


def _convert_module():
    spec = importlib.util.spec_from_file_location(
        "sofa_convert", REPO / "examples" / "sofa_diamond" / "convert.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    out = tmp_path_factory.mktemp("sofa")
    rows = _convert_module().convert(out, SOFA)
    return out, rows


def test_each_run_gives_its_first_2_s_as_a_decay_and_the_rest_as_a_run(converted):
    out, rows = converted
    assert rows == {f"{k}/{n}.csv": (200 if k == "decays" else 1002)
                    for n in ("koopman", "rompc", "scp") for k in ("decays", "runs")}
    data = np.load(SOFA / "scp_sim.npz")
    run = np.loadtxt(out / "runs" / "scp.csv", delimiter=",", skiprows=1)
    decay = np.loadtxt(out / "decays" / "scp.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(decay[:, 0], data["t"][:200])
    assert np.all(decay[:, 1:5] == 0.0)
    np.testing.assert_array_equal(run[:, 1:5], data["u"][200:])
    np.testing.assert_array_equal(run[:, 5:], data["z"][200:, 3:])


def test_the_ssm_and_koopman_built_from_it_beat_persistence_on_the_held_out_run(converted,
                                                                               tmp_path):
    out, _ = converted
    started = time.perf_counter()
    result = CliRunner().invoke(main, ["run", "--config", str(out / "softrom.toml"),
                                       "--store", str(tmp_path / "store"), "--json"])
    elapsed = time.perf_counter() - started
    assert result.exit_code == 0, result.output
    assert elapsed < 60.0
    result = CliRunner().invoke(main, ["status", "--config", str(out / "softrom.toml"),
                                       "--store", str(tmp_path / "store"), "--json"])
    assert result.exit_code == 0, result.output
    store = tmp_path / "store"
    ref = json.loads((store / "refs" / "sofa-diamond.json").read_text())
    info = {s: json.loads((store / s / ref["stages"][s] / "manifest.json").read_text())["info"]
            for s in ("ssm", "koopman")}
    log = log_of(load_config(out / "softrom.toml"))
    held = [e for e in log.runs if log.held(e)]
    assert [e.name for e in held] == ["runs/scp.csv"]
    episodes = [Episode(log.dt * np.arange(e.tip.shape[0]), e.u, e.tip) for e in held]
    persistence = windowed_rmse(Persistence().predict, episodes, [1.0], log.dt, 1)["1"]
    assert persistence > 5.0                     # the SCP run moves the tip by centimetres
    # Both models' held-out 1 s error is below a tenth of holding still.
    assert info["ssm"]["open_loop_1s_rms_mm"] < 0.1 * persistence
    assert info["koopman"]["open_loop_rms_mm"] < 0.1 * persistence
    assert info["koopman"]["open_loop_horizon_s"] == 1.0


def test_a_missing_recording_is_refused_naming_the_file_with_exit_2(tmp_path, capsys):
    module = _convert_module()
    assert module.main([str(tmp_path / "out"), "--data", str(tmp_path)]) == 2
    assert "koopman_sim.npz: no such file" in capsys.readouterr().err


def test_an_input_before_the_release_is_refused(tmp_path):
    module = _convert_module()
    for name in ("scp", "koopman", "rompc"):
        with np.load(SOFA / f"{name}_sim.npz") as d:
            fields = {k: d[k] for k in ("t", "u", "z")}
        if name == "rompc":
            fields["u"] = fields["u"].copy()
            fields["u"][5, 2] = 1.0
        np.savez(tmp_path / f"{name}_sim.npz", **fields)
    with pytest.raises(module.RecordingError, match=r"rompc_sim.npz: u\[5, 2\] = 1 mN"):
        module.convert(tmp_path / "out", tmp_path)
