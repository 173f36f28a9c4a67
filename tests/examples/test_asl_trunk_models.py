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


def test_the_ssm_beats_both_baselines_from_half_a_second_on_and_predict_says_where_not(built):
    config, store, _ = built
    result = CliRunner().invoke(main, ["predict", "--config", str(config), "--store", str(store),
                                       "--log", str(config.parent / "runs" / "beta_4.csv"),
                                       "--json"])
    assert result.exit_code == 0, result.output
    table = json.loads(result.stdout)
    ssm = table["models"]["ssmr"]
    persistence, arx = table["baselines"]["persistence"], table["baselines"]["arx"]
    assert list(ssm) == ["0.1", "0.5", "1", "all"]
    for h in ssm:
        assert ssm[h] < persistence[h], h
    for h in ("0.5", "1", "all"):
        assert ssm[h] < arx[h], h
    assert ssm["1"] < 0.67 * persistence["1"] and ssm["1"] < 0.9 * arx["1"]
    assert ssm["all"] < 0.35 * persistence["all"]
    # At 0.1 s the least-squares baseline predicts better, and predict says so.
    assert ssm["0.1"] > arx["0.1"]
    assert (f"warning: ssmr loses to the arx baseline ({arx['0.1']:.2f} mm) at 0.1 s: ssmr "
            f"{ssm['0.1']:.2f} mm tip RMSE") in result.stderr
