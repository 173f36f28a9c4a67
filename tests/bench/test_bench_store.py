"""``softrom bench store`` runs on a small array and reports paired ratios."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from softrom.bench.store import bench_store


def test_bench_store_measures_the_requested_size(tmp_path):
    result = bench_store(0.5, repeat=1, folder=tmp_path)
    assert result["bytes"] == 2**19
    for case in ("publish_h5", "publish_h5_vs_fsync", "publish_zarr", "open_verified"):
        r = result[case]
        assert r["ratio"] == r["softrom_s"] / r["baseline_s"] and math.isfinite(r["ratio"])
    assert list(tmp_path.iterdir()) == []  # cleaned up


def test_bench_store_cli_json():
    out = subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", "bench", "store",
                          "--mb", "0.25", "--repeat", "1", "--json"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["bytes"] == 2**18
    # the report names the command that re-runs it (options the user set, defaults left out)
    assert report["command"] == "softrom bench store --mb 0.25 --repeat 1 --json"
    assert report["machine"]["cpus"] >= 1
    assert {"publish_h5", "publish_h5_vs_fsync", "publish_zarr", "open_verified",
            "hash_mib_per_s", "repeat"} <= set(report)
