"""examples/asl_trunk/folds.py: the example's [ssm] settings scored on its training runs.

Runs when ``../shared/data/real/asl-trunk/`` is present (skips with the reason otherwise).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "asl_trunk"
RAW = REPO.parent / "shared" / "data" / "real" / "asl-trunk"


def _module(name: str, file: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLE / file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module                # its dataclasses look themselves up there
    spec.loader.exec_module(module)
    return module


folds = _module("asl_trunk_folds", "folds.py")


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    if not RAW.is_dir():
        pytest.skip(f"the ASL Trunk's raw recordings are not here: {RAW}")
    root = tmp_path_factory.mktemp("asl-folds") / "out"
    _module("asl_trunk_convert_folds", "convert.py").convert(RAW, root)
    return root


@pytest.mark.filterwarnings("ignore:.*never moves")
def test_the_examples_settings_beat_the_arx_baseline_on_every_fold_and_horizon(out):
    report = folds.score_folds(out, alignments=1)
    assert list(report["folds"]) == ["runs/beta_1.csv", "runs/beta_2.csv", "runs/beta_3.csv"]
    assert report["first_start"] == 5 and report["ssm"]["delays"] == 2
    for run, row in report["folds"].items():
        assert list(row) == ["0.1", "0.5", "1", "all"]
        for h, ratio in row.items():
            scores = report["rmse_mm"][run]
            assert ratio == pytest.approx(scores["ssmr"][h] / scores["arx"][h], rel=1e-12)
            assert ratio < 1.0, (run, h)
    assert report["worst"] == max(max(r.values()) for r in report["folds"].values())
    assert report["mean"]["1"] < 0.85
    # The earlier one-delay settings lose to their baseline on the fold holding out beta_2.
    earlier = folds.score_folds(out, {"delays": 1, "dim": 6, "decay_weight": 1.0,
                                      "release_weight": 10.0, "cut_end": 0.45}, alignments=1)
    assert earlier["ssm"]["delays"] == 1 and earlier["ssm"]["cut_end"] == 0.45
    assert earlier["folds"]["runs/beta_2.csv"]["all"] > 1.0 and earlier["worst"] > 1.0


def test_a_bad_key_or_value_is_exit_2_naming_it(out, capsys):
    assert folds.main([str(out), "delay=1"]) == 2
    assert "delay: not a key of [ssm]" in capsys.readouterr().err
    assert folds.main([str(out), "delays=-1"]) == 2
    assert "ssm.delays: must be >= 0, got -1 (softrom.toml)" in capsys.readouterr().err
    assert folds.main([str(out.parent / "nowhere")]) == 2
    assert "no softrom.toml" in capsys.readouterr().err
