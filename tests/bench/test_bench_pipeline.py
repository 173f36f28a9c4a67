"""``softrom.bench.pipeline``: the report of a build, from the stages' manifests and times."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from softrom.bench.pipeline import bench_pipeline, paper_check
from softrom.pipeline.config import load_config
from softrom.store import Store


@dataclass(frozen=True)
class Run:
    stage: str
    key: str
    status: str
    seconds: float
    size: int


#: What each fake stage writes to its manifest's ``info``.
INFO = {
    "simulate": {"n_steps": {"pod": 300, "tpwl": 100}, "simulate_s": 2.0},
    "pod": {"rank": 7},
    "tpwl": {"n_points": 19},
}
SECONDS = {"simulate": 2.5, "pod": 0.25, "tpwl": 61.0}


@pytest.fixture(scope="module")
def robot():
    return load_config("tiny").robot


def _fake_build(store: Store, calls: list[bool], rebuild_status: str = "cached"):
    """A build that publishes one small artifact per stage of INFO."""

    def build(first: bool) -> list[Run]:
        calls.append(first)
        runs = []
        for i, (stage, info) in enumerate(INFO.items()):
            key = f"{i:064x}"
            if first:
                w = store.begin(stage, key)
                w.write("x", np.arange(10.0 * (i + 1)), units="1", description="test data")
                w.publish({"parameters": {}, "info": info})
            size = store.open(stage, key, verify=False).manifest["files"]["data.h5"]["size"]
            runs.append(Run(stage, key, "ran" if first else rebuild_status, SECONDS[stage],
                            size))
        return runs

    return build


def test_report_of_a_build_and_its_rebuild(tmp_path, robot):
    store = Store(tmp_path / "store")
    calls: list[bool] = []
    report = bench_pipeline("tiny", robot, store, _fake_build(store, calls), baseline_steps=10,
                            jobs=2, backend="threads")
    assert calls == [True, False]                  # the build, then the rebuild
    assert list(report) == [
        "config", "nodes", "jobs", "backend", "build_s", "rebuild_s", "rebuild_all_cached",
        "stages", "fem_steps", "baseline_step_ms", "simulate_ms_per_step",
        "ratio_simulate_step_vs_baseline", "ratio_build_vs_serial_fem", "tpwl_s", "n_points",
        "pod_rank", "targets"]                     # no paper_check: not the paper's mesh
    assert (report["config"], report["nodes"], report["jobs"], report["backend"]) == (
        "tiny", robot.points.shape[0], 2, "threads")
    assert report["rebuild_all_cached"] is True
    assert report["fem_steps"] == 400
    assert report["simulate_ms_per_step"] == 5.0   # 2.0 s of FEM over 400 steps
    assert (report["tpwl_s"], report["n_points"], report["pod_rank"]) == (61.0, 19, 7)
    base = report["baseline_step_ms"]
    assert base > 0
    assert report["ratio_simulate_step_vs_baseline"] == pytest.approx(5.0 / base, rel=1e-3)
    # build_s is reported to the millisecond and the fake build takes tens of them: the
    # ratio (of the unrounded time) may differ from one of the rounded time by that much
    serial = 400 * base * 1e-3
    assert report["ratio_build_vs_serial_fem"] == pytest.approx(
        report["build_s"] / serial, rel=1e-3, abs=0.0005 / serial + 1e-4)
    assert report["stages"]["pod"] == {
        "seconds": 0.25, "info": {"rank": 7},
        "size_bytes": store.open("pod", f"{1:064x}").manifest["files"]["data.h5"]["size"]}
    assert report["targets"] == {"build_under_15_min": True, "tpwl_under_1_min": False,
                                 "rebuild_under_2_s": True}


def test_a_rebuild_that_ran_a_stage_is_reported(tmp_path, robot):
    store = Store(tmp_path / "store")
    report = bench_pipeline("tiny", robot, store, _fake_build(store, [], "ran"),
                            baseline_steps=10)
    assert report["rebuild_all_cached"] is False
    assert (report["jobs"], report["backend"]) == (1, "loky")


def test_paper_check_needs_the_recorded_data(tmp_path, robot):
    assert paper_check(Store(tmp_path / "store"), {}, robot, sofa=tmp_path) is None


def test_the_command_refuses_a_store_that_is_not_empty(tmp_path):
    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    (tmp_path / "old").write_text("")
    result = CliRunner().invoke(main, ["bench", "pipeline", "--config", "tiny", "--store",
                                       str(tmp_path)])
    assert result.exit_code == 2
    assert f"--store {tmp_path}: must be empty" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]
