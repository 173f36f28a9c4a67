"""`softrom bench rom` and `softrom control --plant rom` on a small build of the tiny robot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from pipeline_testutil import small_tiny_config
from softrom.bench.rom import REPORT_KEYS
from softrom.pipeline.cli import main
from softrom.runtime.closed_loop import load_run


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rom")
    config = small_tiny_config(folder)
    store = folder / "store"
    res = cli("run", "--config", config, "--store", store, "--quiet", "sample", "simulate",
              "pod", "tpwl", "validate", "ecsw", "discretize", "lqr")
    assert res.exit_code == 0, res.output
    return config, store


def test_bench_rom_json_has_exactly_its_keys(built):
    config, store = built
    res = cli("bench", "rom", "--config", config, "--store", store, "--json")
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    assert tuple(report) == REPORT_KEYS
    assert 0 < report["elements_kept"] < report["elements"]
    assert report["speedup"] == pytest.approx(report["fem_step_ms"] / report["step_ms"])
    assert 0 < report["tip_rmse_mm"] < 5.0 and report["tip_rmse_tpwl_mm"] > 0


def test_bench_rom_without_the_stages_says_how_to_build_them(built, tmp_path):
    config, _ = built
    res = cli("bench", "rom", "--config", config, "--store", tmp_path / "empty")
    assert res.exit_code == 2
    assert "not built" in res.output and "softrom run --config" in res.output


def test_control_on_the_rom_plant_is_a_run_of_its_own(built, tmp_path):
    config, store = built
    common = ("control", "--config", config, "--store", store, "--controller", "tpwl",
              "--duration", "3", "--json", "--out", tmp_path)
    rom = cli(*common, "--plant", "rom")
    assert rom.exit_code == 0, rom.output
    assert "plant: the hyper-reduced model ecsw/" in rom.output     # said on stderr
    out = json.loads(rom.output[rom.output.index("{"):])
    assert out["plant"] == "rom" and not out["stored"]
    fem = cli(*common)
    assert fem.exit_code == 0, fem.output
    out_fem = json.loads(fem.output[fem.output.index("{"):])
    assert "plant" not in out_fem and out_fem["run_key"] != out["run_key"]
    # the same command again reports the stored rom-plant run
    again = cli(*common, "--plant", "rom")
    assert json.loads(again.output[again.output.index("{"):])["stored"]
    z_rom, z_fem = load_run(Path(out["run"]))["z"], load_run(Path(out_fem["run"]))["z"]
    assert z_rom.shape == z_fem.shape
    # the reduced plant follows the FEM's tip closely under the same controller
    assert np.sqrt(np.mean(np.sum((z_rom[:, 3:] - z_fem[:, 3:]) ** 2, axis=1))) < 3.0
