"""examples/asl_trunk: the models its config builds beat holding still and ARX on held-out data.

Runs when ``../shared/data/real/asl-trunk/`` is present (skips with the reason otherwise).
"""

from __future__ import annotations

import importlib.util
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.core.prediction import ARX, Episode, Persistence, SSMPredictor, windowed_rmse
from softrom.pipeline.cli import main
from softrom.pipeline.config import load_config
from softrom.runtime.loader import load_ssm
from softrom.stages.log import log_of

REPO = Path(__file__).resolve().parents[2]
RAW = REPO.parent / "shared" / "data" / "real" / "asl-trunk"
pytestmark = pytest.mark.skipif(not RAW.is_dir(), reason=f"the ASL Trunk's raw recordings are "
                                                         f"not here: {RAW}")
HORIZONS = [0.1, 0.5, 1.0, "all"]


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


def test_the_ssm_beats_persistence_and_arx_at_every_horizon_on_the_held_out_run(built):
    config, store, _ = built
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # the decays that never move
        log = log_of(load_config(config))
    train, held = log.split("runs")
    assert [e.name for e in held] == ["runs/beta_4.csv"]

    def episode(e):
        return Episode(log.dt * np.arange(e.tip.shape[0]), e.u, e.tip, kind="run")

    test = [episode(e) for e in held]
    model, meta = load_ssm(store, "asl-trunk")

    def score(predict):
        return windowed_rmse(predict, test, HORIZONS, log.dt, 4)

    ssm = score(SSMPredictor(model, origin=meta["ee_equilibrium"]).predict)
    persistence = score(Persistence().predict)
    arx = score(ARX.fit([episode(e) for e in train], 1, inputs="all").predict)
    for h in ssm:
        assert ssm[h] < arx[h] < persistence[h], h
    assert ssm["1"] < 0.6 * persistence["1"]
    assert ssm["all"] < 0.9 * arx["all"]
