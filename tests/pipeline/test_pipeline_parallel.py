"""Parallel helper: loky and a real Dask LocalCluster on loopback give identical results."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import toy_stages
from pipeline_testutil import contents
from softrom.pipeline.config import load_config
from softrom.pipeline.graph import Graph, run
from softrom.pipeline.parallel import LOOPBACK_HTTP, BackendError, Executor, map_tasks
from softrom.store import Store

distributed = pytest.importorskip("distributed", reason="dask[distributed] is not installed")

TASKS = [(f"segment-{i:04d}", np.linspace(i, i + 1, 7).reshape(-1, 1) ** 2) for i in range(9)]


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None,
                                  scheduler_kwargs=LOOPBACK_HTTP,
                                  silence_logs=logging.ERROR) as c:
        assert c.scheduler_address.startswith("tcp://127.0.0.1:")
        yield c


def as_bytes(results):
    return [r["x"].tobytes() for r in results]


def test_results_identical_across_backends_and_jobs(cluster):
    serial = [toy_stages.segment(t) for t in TASKS]
    loky = map_tasks(toy_stages.segment, TASKS, jobs=2)
    dask = map_tasks(toy_stages.segment, TASKS, jobs=2, backend="dask",
                     scheduler=cluster.scheduler_address)
    assert as_bytes(loky) == as_bytes(serial) == as_bytes(dask)
    np.testing.assert_array_equal(dask[3]["x"], np.cumsum(TASKS[3][1], axis=0))


def test_on_result_comes_in_input_order_on_a_cluster(cluster):
    seen = []
    with Executor(2, "dask", cluster.scheduler_address) as ex:
        ex.map(toy_stages.segment, TASKS, on_result=lambda i, r: seen.append(i))
    assert seen == list(range(len(TASKS)))


def test_local_cluster_started_on_demand():
    with Executor(2, "dask") as ex:
        assert ex.client.scheduler.address.startswith("tcp://127.0.0.1:")
        out = ex.map(toy_stages.segment, TASKS[:3])
    assert as_bytes(out) == as_bytes([toy_stages.segment(t) for t in TASKS[:3]])


def test_graph_through_dask_matches_loky(tmp_path, cluster):
    path = tmp_path / "toy.toml"
    path.write_text("[source]\nn = 17\n[segments]\nchunk_steps = 3\n[model]\nname = \"toy\"\n")
    config = load_config(path, graph=Graph(toy_stages.STAGES))
    loky, dask = Store(tmp_path / "loky"), Store(tmp_path / "dask")
    run(config, loky, graph=Graph(toy_stages.STAGES), jobs=2)
    run(config, dask, graph=Graph(toy_stages.STAGES), jobs=2, backend="dask",
        scheduler=cluster.scheduler_address)
    keys = loky.resolve("toy")
    assert dask.resolve("toy") == keys
    for stage, key in keys.items():
        assert contents(loky.manifest(stage, key)) == contents(dask.manifest(stage, key))


def test_bad_executor_arguments():
    with pytest.raises(BackendError, match="backend must be one of loky, dask"):
        Executor(1, "threads")
    with pytest.raises(BackendError, match="jobs must be a positive integer"):
        Executor(0)
    with pytest.raises(BackendError, match="needs backend 'dask'"):
        Executor(1, "loky", "tcp://127.0.0.1:1")


def test_more_jobs_than_cores_warns_and_runs_as_asked(monkeypatch):
    import warnings

    from softrom.pipeline import parallel

    monkeypatch.setattr(parallel, "available_cores", lambda: 2)
    with pytest.warns(parallel.JobsWarning, match=r"^--jobs 3 is more than the 2 cores "):
        ex = Executor(3)
    assert ex.jobs == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Executor(2)  # as many as the cores: no warning
        Executor(3, "dask", "tcp://127.0.0.1:1")  # a remote cluster's workers are its own
