"""`softrom control` / `softrom compare` end to end on the tiny robot's FEM.

The model in the store is the paper's ROM relabelled for the tiny robot (same number of
measured nodes), so the commands' plumbing — loading, FEM plant, storing, JSON, plots,
report — runs in seconds; the control quality of such a mismatched model is not the point.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main
from softrom.pipeline.store import Store
from softrom.runtime.closed_loop import SUMMARY_KEYS, load_run


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory, linear_pwa, publish_model, publish_artifact):
    from softrom.pipeline.config import load_config

    digest = load_config("tiny").robot.digest
    root = tmp_path_factory.mktemp("cli") / "store"
    store = Store(root)
    p, m = 66, 4
    rng = np.random.default_rng(0)
    exps = np.zeros((p, 10), dtype=np.int64)
    for i in range(1, 11):
        exps[i, i - 1] = 1
    koop = {"A": 0.5 * np.eye(p), "B": 1e-6 * rng.standard_normal((p, m)), "exponents": exps,
            "scale_center": np.r_[0, 0, 115, 0, 0, 115, 3000, 3000, 3000, 3000.0],
            "scale_half_range": np.r_[30, 30, 10, 30, 30, 10, 3000, 3000, 3000, 3000.0],
            "position_index": np.arange(1, 4)}
    kk = publish_artifact(store, "koopman", koop, {"dt": 0.05}, {})
    publish_model(store, linear_pwa, name="tiny", digest=digest, extra={"koopman": kk})
    publish_model(store, linear_pwa, name="other", digest="another-robot")
    return root


def test_control_json_plots_and_stored_run(tiny_store, tmp_path):
    res = CliRunner().invoke(main, ["control", "--config", "tiny", "--store", str(tiny_store),
                                    "--duration", "2.5", "--json", "--plot",
                                    str(tmp_path / "png")])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    assert tuple(out) == SUMMARY_KEYS
    assert out["calls"] == 6
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [
        "controller_time.png", "tensions.png", "xy.png", "xy_time.png"]
    store = Store(tiny_store)
    key = store.resolve("run-tiny-figure8-tpwl")["control"]
    run = load_run(store.open("control", key).path / "data.h5")
    assert run["summary"]["calls"] == 6
    assert run["u"].shape == (251, 4)


def test_compare_writes_the_report(tiny_store, tmp_path):
    res = CliRunner().invoke(main, ["compare", "--config", "tiny", "--store", str(tiny_store),
                                    "--duration", "2.5", "--quiet", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "comparison.json").read_text())
    assert list(data) == ["tpwl", "rompc", "koopman"]
    for kind in data:
        assert tuple(data[kind]) == SUMMARY_KEYS
    assert data["koopman"]["calls"] == 11 and data["rompc"]["calls"] == 6
    md = (tmp_path / "comparison.md").read_text()
    assert "| ROMPC |" in md and "| TPWL + SCP |" in md and "5.80" in md
    assert (tmp_path / "comparison.png").stat().st_size > 10_000

    # Same model, task, settings and seed: the second compare reuses the stored runs.
    again = CliRunner().invoke(main, ["compare", "--config", "tiny", "--store", str(tiny_store),
                                      "--duration", "2.5", "--out", str(tmp_path / "again")])
    assert again.exit_code == 0, again.output
    assert again.output.count("(stored run control/") == 3
    assert json.loads((tmp_path / "again" / "comparison.json").read_text()) == data


def test_model_of_another_robot_exits_2(tiny_store, tmp_path):
    import shutil

    # Point the tiny ref at the other robot's model.
    store = Store(tiny_store)
    other = store.read_ref("other")["stages"]
    shutil.copy(tiny_store / "refs" / "tiny.json", tmp_path / "tiny.json")
    try:
        store.write_ref("tiny", other)
        res = CliRunner().invoke(main, ["control", "--config", "tiny", "--store",
                                        str(tiny_store), "--duration", "2.5"])
        assert res.exit_code == 2
        assert "built for robot another-rob" in res.output
    finally:
        shutil.copy(tmp_path / "tiny.json", tiny_store / "refs" / "tiny.json")
