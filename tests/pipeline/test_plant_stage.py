"""The ``plant`` stage: a config's own hyper-reduced plant for ``--plant rom``, built only for a
config with a ``[plant]`` table, on a small build of the tiny robot."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from pipeline_testutil import small_tiny_config
from softrom.pipeline.cli import main
from softrom.pipeline.config import load_config
from softrom.pipeline.graph import default_graph
from softrom.runtime.hrom import load_hrom

#: The plant's own basis: more modes than the pod stage's.
PLANT = """
[plant]
snapshots = 40
modes = 9
tolerance = 0.005
"""


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_the_plant_stage_is_built_only_for_a_config_with_its_table(tmp_path):
    without = load_config(small_tiny_config(tmp_path, ""))
    assert "plant" not in default_graph().for_config(without)
    (tmp_path / "p").mkdir()
    with_plant = load_config(small_tiny_config(tmp_path / "p", PLANT))
    graph = default_graph().for_config(with_plant)
    assert "plant" in graph and "ecsw" in graph
    assert with_plant.tables["plant"]["modes"] == 9


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plant")
    config = small_tiny_config(folder, PLANT)
    store = folder / "store"
    res = cli("run", "--config", config, "--store", store, "--quiet", "sample", "simulate",
              "pod", "tpwl", "ecsw", "plant", "discretize", "lqr")
    assert res.exit_code == 0, res.output
    return config, store


def test_control_on_the_rom_plant_simulates_the_plant_stage_model(built, tmp_path):
    config, store = built
    ref = load_config(config).ref_name
    plant, meta = load_hrom(store, ref, stage="plant")
    model, _ = load_hrom(store, ref)
    # its own keys: 9 modes and a tighter fit than the controller's model of the pod basis
    assert plant.n_modes == 9 and model.n_modes < 9
    assert meta["tolerance"] == 0.005 and plant.n_elements > model.n_elements
    res = cli("control", "--config", config, "--store", store, "--controller", "tpwl",
              "--duration", "3", "--json", "--out", tmp_path, "--plant", "rom")
    assert res.exit_code == 0, res.output
    assert "plant: the hyper-reduced model plant/" in res.output
    assert "(9 modes," in res.output
    out = json.loads(res.output[res.output.index("{"):])
    assert out["plant"] == "rom"
