"""``softrom bench real``: the ASL Trunk's log models measured (../shared/data/real)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main
from softrom.pipeline.commands.real import _with_log

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real" / "asl-trunk"


@pytest.fixture(scope="module")
def report() -> dict:
    if not (DATA / "observations_beta_controlled_200g.csv").is_file():
        pytest.skip(f"the ASL Trunk's recordings are not at {DATA.resolve()} "
                    f"(../shared/data/real/asl-trunk beside the repository)")
    out = CliRunner().invoke(main, ["bench", "real", "--data", str(DATA), "--json"])
    assert out.exit_code == 0, out.output
    return json.loads(out.stdout[out.stdout.index("{"):])


def test_the_predict_table_scores_every_model_and_both_baselines(report):
    p = report["predict"]
    # softrom predict's table, key for key (the numbers: tests/pipeline/test_predict.py).
    assert list(p) == ["horizons_s", "models", "baselines", "samples", "dt_s"]
    assert p["horizons_s"] == [0.1, 0.5, 1.0, "all"] and p["dt_s"] == 0.01
    assert list(p["models"]) == ["ssmr", "koopman", "arx"]
    assert list(p["baselines"]) == ["persistence", "arx"]
    # The held-out run: the config's last 22 s (2,201 samples), every fourth decay too.
    assert p["samples"] == 2201 and "runs/beta_4.csv" in report["holdout"]
    assert sum(n.startswith("decays/") for n in report["holdout"]) == 14
    # Windows after Koopman's history (one step of 50 ms: 5 samples).
    persistence = p["baselines"]["persistence"]
    assert [round(persistence[k], 2) for k in ("0.1", "0.5", "1", "all")] == \
        [3.77, 12.70, 21.05, 70.59]
    # The SSM's step-by-step flow beats holding still at every horizon, by 35 % at 1 s, and
    # the ARX baseline of its two delays at every horizon: by 5 % at 0.1 s, 13-33 % beyond.
    ssmr, baseline = p["models"]["ssmr"], p["baselines"]["arx"]
    assert all(ssmr[k] < persistence[k] for k in persistence)
    assert ssmr["1"] < 0.67 * persistence["1"] and ssmr["all"] < 0.35 * persistence["all"]
    assert ssmr["0.1"] < 0.97 * baseline["0.1"]
    assert all(ssmr[k] < 0.9 * baseline[k] for k in ("0.5", "1", "all"))
    # The arx stage (4 delays, fitted on the runs alone) beats holding still at every
    # horizon, and the ARX baseline fitted on the decays too (their rests spread).
    arx = p["models"]["arx"]
    assert all(arx[k] < persistence[k] for k in persistence)
    assert arx["1"] < 0.75 * persistence["1"] and arx["all"] < 0.5 * persistence["all"]
    assert arx["1"] < baseline["1"]


def test_identification_times_and_the_closed_loops_are_reported(report):
    ident = report["identification_s"]
    assert set(ident) >= {"ssm", "koopman", "arx", "total", "target", "meets"}
    assert ident["total"] == pytest.approx(ident["ssm"] + ident["koopman"] + ident["arx"])
    assert ident["target"] == 60.0 and ident["meets"] == (ident["total"] <= 60.0)
    loops = report["closed_loop"]
    assert set(loops) == {"ssmr", "koopman", "arx"} and report["task"] == "circle"
    for r in loops.values():
        assert r["rmse_mm"] == pytest.approx(math.sqrt(r["mse_mm2"]))
        assert r["calls"] > 0 and r["controller_ms"] > 0
    # ARX tracks the 40 mm circle on a plant fitted on data it never saw to a few mm.
    assert loops["arx"]["rmse_mm"] < 8.0 and loops["arx"]["fallbacks"] == 0


def test_the_bench_configs_set_the_log_keys_in_place():
    text = ('[model]\nname = "x"\n\n[log]\ndecays = ["decays/*.csv"]   # a comment\n'
            'runs = ["runs/*.csv"]\nholdout = ["runs/b.csv"]\n\n[ssm]\ndelays = 4\n')
    out = _with_log(text, decays=["decays/a.csv"], holdout=[], rest=[])
    assert out == ('[model]\nname = "x"\n\n[log]\nrest = []\ndecays = ["decays/a.csv"]\n'
                   'runs = ["runs/*.csv"]\nholdout = []\n\n[ssm]\ndelays = 4\n')


def test_bench_real_names_a_missing_folder(tmp_path):
    out = CliRunner().invoke(main, ["bench", "real", "--data", str(tmp_path / "nowhere")])
    assert out.exit_code == 2 and "nowhere" in out.output


def test_bench_real_names_a_folder_without_the_lab_files(tmp_path):
    out = CliRunner().invoke(main, ["bench", "real", "--data", str(tmp_path)])
    assert out.exit_code == 2 and "Traceback" not in out.output
    assert "observations_circle_decay_200g.csv" in out.output or "missing" in out.output
