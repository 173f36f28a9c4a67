"""examples/asl_trunk: the SSM its config builds against holding still and ARX on held-out data.

Runs when ``../shared/data/real/asl-trunk/`` is present (skips with the reason otherwise).
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main

REPO = Path(__file__).resolve().parents[2]
RAW = REPO.parent / "shared" / "data" / "real" / "asl-trunk"
pytestmark = pytest.mark.skipif(not RAW.is_dir(), reason=f"the ASL Trunk's raw recordings are "
                                                         f"not here: {RAW}")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    spec = importlib.util.spec_from_file_location(
        "asl_trunk_convert_models", REPO / "examples" / "asl_trunk" / "convert.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module                # its dataclasses look themselves up there
    spec.loader.exec_module(module)
    root = tmp_path_factory.mktemp("asl-models")
    module.convert(RAW, root / "out")
    config, store = root / "out" / "softrom.toml", root / "store"
    started = time.perf_counter()
    result = CliRunner().invoke(main, ["run", "--config", str(config), "--store", str(store)])
    assert result.exit_code == 0, result.output
    return config, store, time.perf_counter() - started


def test_the_example_builds_its_models_within_a_minute(built):
    assert built[2] < 60.0


def test_the_ssm_beats_both_baselines_at_every_horizon_and_predict_warns_of_no_loss(built):
    config, store, _ = built
    result = CliRunner().invoke(main, ["predict", "--config", str(config), "--store", str(store),
                                       "--log", str(config.parent / "runs" / "beta_4.csv"),
                                       "--json"])
    assert result.exit_code == 0, result.output
    table = json.loads(result.stdout)
    ssm = table["models"]["ssmr"]
    persistence, arx = table["baselines"]["persistence"], table["baselines"]["arx"]
    assert list(ssm) == ["0.1", "0.5", "1", "all"]
    # The held-out 22 s, scored once: better than holding still and than least squares on
    # the same two delays, the input and a constant, at every horizon, 0.1 s included.
    for h in ssm:
        assert ssm[h] < persistence[h], h
        assert ssm[h] < arx[h], h
    assert ssm["0.1"] < 0.97 * arx["0.1"]
    assert ssm["0.5"] < 0.8 * arx["0.5"] and ssm["1"] < 0.75 * arx["1"]
    assert ssm["1"] < 0.67 * persistence["1"] and ssm["all"] < 0.35 * persistence["all"]
    assert "warning: ssmr loses" not in result.stderr
    # The stored models that do lose are named, with the horizon.
    koopman = table["models"]["koopman"]["0.1"]
    assert (f"warning: koopman loses to the arx baseline ({arx['0.1']:.2f} mm) at 0.1 s: "
            f"koopman {koopman:.2f} mm tip RMSE") in result.stderr
