"""``softrom.bench.real``: the baselines on the ASL Trunk's recordings (../shared/data/real)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from softrom.bench.real import HORIZONS_S, bench_real_baselines, load_asl_trunk

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real" / "asl-trunk"


@pytest.fixture(scope="module")
def trunk() -> Path:
    if not (DATA / "observations_beta_controlled_200g.csv").is_file():
        pytest.skip(f"the ASL Trunk's recordings are not at {DATA.resolve()} "
                    f"(../shared/data/real/asl-trunk beside the repository)")
    return DATA


def test_the_lab_files_become_a_run_and_61_decays_in_mm(trunk):
    run, decays = load_asl_trunk(trunk)
    assert run.y.shape == (8801, 9) and run.u.shape == (8801, 6) and run.tip == (6, 7, 8)
    assert run.y[0, 7] == pytest.approx(-321.6410279273987)       # y3 of sample 0, in mm
    assert run.t[-1] == pytest.approx(88.0)
    names = [ep.name.split(":")[0] for ep in decays]
    assert [names.count(n) for n in dict.fromkeys(names)] == [40, 13, 8]
    assert all(ep.kind == "decay" and not ep.u.any() for ep in decays)


def test_arx_beats_persistence_on_the_unseen_part_of_the_run(trunk):
    report = bench_real_baselines(trunk)
    assert report["horizons_s"] == list(HORIZONS_S)
    assert report["samples"] == {"train": 6160, "test": 2641, "decays": 18553,
                                 "n_decays": 61}
    persistence = report["persistence"]
    np.testing.assert_allclose([persistence[k] for k in ("0.1", "0.5", "1")],
                               [3.686, 12.958, 21.196], atol=1e-3)
    rows = {(r["observed"], r["delays"], r["training"]): r["rmse_mm"] for r in report["arx"]}
    assert len(rows) == 2 * 5 * 3
    best = rows[("tip", 1, "run")]
    assert all(best[k] < 0.75 * persistence[k] for k in ("0.1", "0.5", "1", "all"))
    # A joint fit on the large decays spoils the input response; refitting it on the run
    # recovers most of it.
    for observed in ("tip", "markers"):
        for d in range(5):
            joint = rows[(observed, d, "decays+run")]["1"]
            refit = rows[(observed, d, "decays+run, input on run")]["1"]
            assert refit < joint and rows[(observed, d, "run")]["1"] < joint


def test_bench_real_prints_the_baselines_table_and_json(trunk):
    import json

    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    out = CliRunner().invoke(main, ["bench", "real", "--data", str(trunk), "--json"])
    assert out.exit_code == 0, out.output
    report = json.loads(out.output)
    assert report["horizons_s"] == [0.1, 0.5, 1.0, "all"]
    # the best ARX beats holding the last position at every horizon on the unseen 30 %
    best = {k: min(r["rmse_mm"][k] for r in report["arx"]) for k in report["persistence"]}
    assert all(best[k] < report["persistence"][k] for k in best)
    assert report["persistence"]["1"] == pytest.approx(21.2, abs=0.05)
    text = CliRunner().invoke(main, ["bench", "real", "--data", str(trunk)])
    assert text.exit_code == 0 and text.output.splitlines()[1].startswith("persistence")


def test_bench_real_names_a_missing_folder(tmp_path):
    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    out = CliRunner().invoke(main, ["bench", "real", "--data", str(tmp_path / "nowhere")])
    assert out.exit_code == 2 and "nowhere" in out.output
