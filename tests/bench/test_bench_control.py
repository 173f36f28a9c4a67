"""``softrom.bench.control``: the numbers ``bench control`` and ``bench ssmr`` report."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from softrom.bench.control import (
    TARGETS,
    baseline_qp_ms,
    control_report,
    open_loop_errors,
    paper_table1,
    solver_comparison,
    solver_table,
)
from softrom.runtime.settings import ControlSettings


def _summary(**over):
    out = {"mse_mm2": 0.05, "max_violation_mm": 0.2, "violation_fraction": 0.01,
           "qp_ms": {"mean": 0.5, "min": 0.3, "max": 2.0},
           "controller_ms": {"mean": 2.0, "max": 9.0}, "calls": 101,
           "scp_iterations_mean": 2.0, "fallbacks": 0, "realtime_factor": 1.25}
    out.update(over)
    return out


def test_control_report_derives_its_ratios_and_checks_each_target():
    run = SimpleNamespace(t=np.arange(1201) * 0.01, settings=ControlSettings(),
                          info={"steps": 1201, "plant_seconds": 8.4,
                                "controller_seconds": 1.201})
    rep = control_report(run, _summary(), baseline_ms=0.25)
    assert rep["plant_step_ms"] == pytest.approx(7.0)            # 8.4 s / 1200 steps
    assert rep["controller_step_ms"] == pytest.approx(1.0)       # 1.201 s / 1201 samples
    assert rep["controller_realtime_factor"] == pytest.approx(10.0)
    assert rep["qp_mean_per_baseline_qp"] == pytest.approx(2.0)
    assert rep["controller_mean_per_baseline_qp"] == pytest.approx(8.0)
    assert rep["targets"] == TARGETS and all(rep["meets"].values())
    missed = control_report(run, _summary(mse_mm2=0.2, fallbacks=1, realtime_factor=0.9), 0.25)
    assert {k for k, ok in missed["meets"].items() if not ok} == {
        "mse_mm2", "fallbacks", "realtime_factor"}


def test_open_loop_errors_are_over_the_window_only():
    t = np.arange(5) * 0.5
    tip = np.zeros((5, 3))
    predicted = np.array([[9, 9, 9], [9, 9, 9], [3, 4, 0], [0, 0, 0], [0, 0, 5]], float)
    err = open_loop_errors(t, tip, predicted, start=1.0)          # rows 2, 3, 4: |e| = 5, 0, 5
    assert err["rmse_mm"] == pytest.approx(np.sqrt(50 / 3))
    assert err["mean_norm_over_sqrt3_mm"] == pytest.approx(10 / 3 / np.sqrt(3))


def test_the_papers_table_is_data_with_its_units():
    table = paper_table1()
    assert table["units"]["mse"] == "mm^2" and table["units"]["qp_mean"] == "ms"
    assert table["methods"]["tpwl"]["mse"] == 0.07
    assert table["methods"]["rompc"]["time_outside"] == 0.42
    assert table["ordering_by_mse"] == sorted(table["methods"],
                                              key=lambda k: table["methods"][k]["mse"])


def test_the_baseline_solve_takes_a_positive_time():
    assert 0.0 < baseline_qp_ms(repeats=5) < 1000.0


def test_solver_comparison_gives_the_mse_difference_and_daqps_times_per_osqps():
    osqp = _summary(qp_ms={"mean": 0.5, "min": 0.25, "max": 2.0},
                    controller_ms={"mean": 2.0, "max": 9.0})
    daqp = _summary(mse_mm2=0.05 + 4e-7, qp_ms={"mean": 0.1, "min": 0.05, "max": 1.0},
                    controller_ms={"mean": 1.5, "max": 6.0})
    out = solver_comparison({"osqp": osqp, "daqp": daqp})
    assert out["mse_difference_mm2"] == pytest.approx(4e-7, rel=1e-6) and out["same_mse"]
    assert out["load_average"] is None or out["load_average"] >= 0.0
    assert out["daqp_per_osqp"] == pytest.approx({"qp_mean": 0.2, "qp_min": 0.2,
                                                  "qp_max": 0.5, "controller_mean": 0.75})
    apart = solver_comparison({"osqp": osqp, "daqp": _summary(mse_mm2=0.05 + 2e-6)})
    assert not apart["same_mse"]
    # Every solver against OSQP: the difference reported is the largest.
    three = solver_comparison({"osqp": osqp, "daqp": daqp,
                               "activeset": _summary(mse_mm2=0.05 - 9e-7)})
    assert three["activeset_mse_difference_mm2"] == pytest.approx(9e-7, rel=1e-6)
    assert three["mse_difference_mm2"] == pytest.approx(9e-7, rel=1e-6) and three["same_mse"]
    assert three["daqp_per_osqp"] == out["daqp_per_osqp"]


def test_the_solver_table_puts_both_solvers_times_side_by_side_with_their_ratio():
    osqp = _summary(mse_mm2=0.0507026, qp_ms={"mean": 0.571, "min": 0.2, "max": 2.0},
                    controller_ms={"mean": 2.04, "max": 9.5})
    daqp = _summary(mse_mm2=0.0507019, qp_ms={"mean": 0.198, "min": 0.1, "max": 1.0},
                    controller_ms={"mean": 0.816, "max": 4.0})
    entry = {"osqp": osqp, "daqp": daqp}
    entry.update(solver_comparison(entry), load_average=3.254)
    lines = solver_table(entry).splitlines()
    row = {line.split()[0]: line.split() for line in lines[2:5]}
    assert row["osqp"][1:] == ["0.571", "2.040", "9.50", "0.050703", "2.00", "0"]
    assert row["daqp"][1:] == ["0.198", "0.816", "4.00", "0.050702", "2.00", "0"]
    assert row["daqp/osqp"][1:3] == ["0.35x", "0.40x"]   # 0.198 / 0.571, 0.816 / 2.04
    assert "7.0e-07 (same)" in lines[4]
    assert lines[-1].endswith("after the runs: 3.25)")
    entry["load_average"] = None
    assert solver_table(entry).endswith("after the runs: unknown)")


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    root = tmp_path_factory.mktemp("bench-control") / "store"
    res = CliRunner().invoke(main, ["run", "--config", "tiny", "--store", str(root), "--jobs",
                                    "2", "--quiet"])
    assert res.exit_code == 0, res.output
    return root


def test_bench_control_runs_both_solvers_in_one_run_side_by_side(tiny_store):
    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    res = CliRunner().invoke(main, ["bench", "control", "--configs", "tiny", "--store",
                                    str(tiny_store), "--duration", "4", "--quiet"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    head = next(i for i, line in enumerate(lines) if line.split()[:3] == ["solver", "QP",
                                                                          "mean"])
    rows = {line.split()[0]: line.split() for line in lines[head + 2:head + 7]}
    assert set(rows) == {"osqp", "daqp", "activeset", "daqp/osqp", "activeset/osqp"}
    qp = {solver: float(rows[solver][1]) for solver in ("osqp", "daqp", "activeset")}
    call = {solver: float(rows[solver][2]) for solver in ("osqp", "daqp", "activeset")}
    assert all(v > 0 for v in (*qp.values(), *call.values()))
    # The ratio rows are the rows' own ratios (to the printed digits).
    for solver in ("daqp", "activeset"):
        ratio = rows[f"{solver}/osqp"]
        assert float(ratio[1].rstrip("x")) == pytest.approx(qp[solver] / qp["osqp"],
                                                            abs=0.01)
        assert float(ratio[2].rstrip("x")) == pytest.approx(call[solver] / call["osqp"],
                                                            abs=0.01)
    assert "after the runs:" in lines[head + 8]
    json_res = CliRunner().invoke(main, ["bench", "control", "--configs", "tiny", "--store",
                                         str(tiny_store), "--duration", "4", "--json"])
    assert json_res.exit_code == 0, json_res.output
    entry = json.loads(json_res.output)["tiny"]
    assert set(entry["daqp_per_osqp"]) == {"qp_mean", "qp_min", "qp_max", "controller_mean"}
    assert set(entry["activeset_per_osqp"]) == set(entry["daqp_per_osqp"])
    assert entry["mse_difference_mm2"] == pytest.approx(max(
        abs(entry[solver]["mse_mm2"] - entry["osqp"]["mse_mm2"])
        for solver in ("daqp", "activeset")))
