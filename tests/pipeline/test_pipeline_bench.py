"""``softrom bench store`` runs on a small array and reports paired ratios."""

from __future__ import annotations

import json
import math

from pipeline_testutil import softrom
from softrom.pipeline.bench import bench_store


def test_bench_store_measures_the_requested_size(tmp_path):
    result = bench_store(0.5, repeat=1, folder=tmp_path)
    assert result["bytes"] == 2**19
    for case in ("publish_h5", "publish_h5_vs_fsync", "publish_zarr", "open_verified"):
        r = result[case]
        assert r["ratio"] == r["softrom_s"] / r["baseline_s"] and math.isfinite(r["ratio"])
    assert list(tmp_path.iterdir()) == []  # cleaned up


def test_bench_store_cli_json(toy_env):
    out = softrom("bench", "store", "--mb", "0.25", "--repeat", "1", "--json", env=toy_env)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["bytes"] == 2**18
    # the report names the command that re-runs it (options the user set, defaults left out)
    assert report["command"] == "softrom bench store --mb 0.25 --repeat 1 --json"
    assert report["machine"]["cpus"] >= 1
