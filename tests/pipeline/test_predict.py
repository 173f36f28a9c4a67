"""``softrom predict`` and the prediction table of ``status`` / ``show`` on a log config.

The recordings are of a linear robot with an exact delay model: each tip coordinate follows
x_{k+1} = 2 ρ cos θ x_k − ρ² x_{k−1} + g · u_k (relative to its rest, 100 Hz, mm), three
free decays and three controlled runs; the last run is held out. Least squares on one delay
(``ssm.delays = 1``) recovers it exactly, so the ``arx`` baseline predicts it to round-off.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main

REST = np.array([100.0, -250.0, 40.0])            # mm
RHO = 0.99
HZ = np.array([1.5, 2.0, 3.0])                    # each axis' frequency
GAIN = np.array([[0.8, 0.0], [0.3, 0.6], [0.0, -0.5]])   # mm per input unit per step
DT = 0.01
HEADER = ["u1", "u2", "x", "y", "z"]


def simulate(u: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Tip positions (T, 3) mm for inputs u (T, 2), starting at rest + x0 twice (at rest)."""
    a1, a2 = 2 * RHO * np.cos(2 * np.pi * HZ * DT), -RHO ** 2
    x = np.zeros((u.shape[0], 3))
    x[0] = x[1] = x0
    for k in range(1, u.shape[0] - 1):
        x[k + 1] = a1 * x[k] + a2 * x[k - 1] + GAIN @ u[k]
    return x + REST


def write(path: Path, p: np.ndarray, u: np.ndarray | None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    head = HEADER if u is not None else HEADER[2:]
    rows = [",".join(head)]
    for k in range(p.shape[0]):
        values = ([*u[k]] if u is not None else []) + [*p[k]]
        rows.append(",".join(f"{v:.17g}" for v in values))
    path.write_text("\n".join(rows) + "\n")
    return path


def run_inputs(seed: int, n: int = 1500) -> np.ndarray:
    t = DT * np.arange(n)
    rng = np.random.default_rng(seed)
    f, phase = rng.uniform(0.2, 1.5, (2, 2))
    return np.column_stack([np.sin(2 * np.pi * f[j] * t + 6 * phase[j]) for j in range(2)])


def recordings(folder: Path) -> dict[str, np.ndarray]:
    """Three decays (one pushed by hand), three runs; returns each run's (p, u)."""
    for k, x0 in enumerate(([20.0, 5.0, -8.0], [-15.0, 12.0, 6.0], [6.0, -18.0, 14.0])):
        u = np.zeros((400, 2))
        p = simulate(u, np.array(x0))
        if k < 2:
            u[0] = [0.4, -0.2]                     # the input held before the release
            write(folder / "decays" / f"d{k}.csv", p, u)
        else:
            write(folder / "decays" / f"hand{k}.csv", p, None)
    runs = {}
    for k in range(3):
        u = run_inputs(k)
        p = simulate(u, np.zeros(3))
        write(folder / "runs" / f"run_{k + 1}.csv", p, u)
        runs[f"run_{k + 1}"] = (p, u)
    return runs


CONFIG = """[model]
name = "linbot"

[log]
decays = ["decays/*.csv"]
runs = ["runs/*.csv"]
length_unit = "mm"
inputs = ["u1", "u2"]
tip = ["x", "y", "z"]

[ssm]
dim = 6
delays = 1
cut_start = 0.0

[koopman]
dt = 0.05
"""


def invoke(*args) -> object:
    from softrom.pipeline import options

    options._PRINTED.clear()            # each command here is a process of its own
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A config of the recordings, with both models built: (config, store, runs)."""
    folder = tmp_path_factory.mktemp("linbot")
    runs = recordings(folder)
    (folder / "robot.toml").write_text(CONFIG)
    store = folder / "store"
    result = invoke("run", "--config", folder / "robot.toml", "--store", store, "--json")
    assert result.exit_code == 0, result.output
    return folder / "robot.toml", store, runs


def model_names(config: Path) -> list[str]:
    """The names the table gives the models the config builds, in their order."""
    from softrom.pipeline.commands.predict import LOG_MODELS
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph

    graph = default_graph().for_config(load_config(config))
    return [model.name for stage, model in LOG_MODELS.items() if stage in graph]


def predict(config: Path, store: Path, *extra) -> object:
    return invoke("predict", "--config", config, "--store", store, *extra)


def persistence_rmse(p: np.ndarray, delays: int, steps: int) -> float:
    """The tip RMSE of holding the last sample, windows k = d, d + H, … (by hand)."""
    errors = []
    k = delays
    while k + steps <= p.shape[0] - 1:
        errors += [np.sum((p[k + j] - p[k]) ** 2) for j in range(1, steps + 1)]
        k += steps
    return math.sqrt(np.mean(errors))


def test_predict_json_is_the_table_of_every_model_and_both_baselines(built, tmp_path):
    config, store, runs = built
    p, u = runs["run_3"]
    result = predict(config, store, "--log", config.parent / "runs" / "run_3.csv", "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert list(report) == ["horizons_s", "models", "baselines", "samples", "dt_s"]
    assert report["horizons_s"] == [0.1, 0.5, 1.0, "all"]
    assert list(report["models"]) == model_names(config)
    assert model_names(config)[:2] == ["ssmr", "koopman"]
    assert list(report["baselines"]) == ["persistence", "arx"]
    assert report["samples"] == 1500 and report["dt_s"] == 0.01
    for row in (*report["models"].values(), *report["baselines"].values()):
        assert list(row) == ["0.1", "0.5", "1", "all"]
    # Every window starts after the longest history: Koopman's one step of 50 ms, 5 samples.
    hold = report["baselines"]["persistence"]
    for label, steps in (("0.1", 10), ("0.5", 50), ("1", 100), ("all", 1500 - 1 - 5)):
        assert hold[label] == pytest.approx(persistence_rmse(p, 5, steps), rel=1e-12)
    # The recordings follow a one-delay linear model exactly: least squares on the training
    # episodes recovers it, and predicts the held-out run to round-off.
    assert max(report["baselines"]["arx"].values()) < 1e-6
    assert min(hold.values()) > 1.0
    # The SSM (order 1, six dimensions over [p_{k-1}; p_k]) is a linear model of the same
    # data; it beats holding still at every horizon.
    for label in hold:
        assert report["models"]["ssmr"][label] < hold[label]


def test_the_stored_models_are_scored_on_the_same_windows(built):
    from softrom.core.prediction import SSMPredictor, windowed_rmse
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph
    from softrom.runtime.loader import load_ssm
    from softrom.stages.log import read_log
    from softrom.stages.prediction import prediction_episode

    config, store, runs = built
    cfg = load_config(config)
    key = default_graph().for_config(cfg).keys(cfg)["ssm"].key
    model, meta = load_ssm(store, {"ssm": key})
    log = read_log(cfg.tables["log"], cfg.base_dir)
    held = [prediction_episode(log, e) for e in log.held_out_episodes]
    expected = windowed_rmse(SSMPredictor(model, meta["ee_equilibrium"]).predict, held,
                             [0.1, 1.0], 0.01, 5)
    result = predict(config, store, "--log", config.parent / "runs" / "run_3.csv",
                     "--horizons", "0.1,1", "--json")
    assert json.loads(result.stdout)["models"]["ssmr"] == expected


def test_the_text_table_marks_the_best_and_warns_where_a_model_loses(built):
    config, store, _ = built
    result = predict(config, store, "--log", config.parent / "runs" / "run_3.csv",
                     "--horizons", "0.1,1")
    assert result.exit_code == 0, result.output
    report = json.loads(predict(config, store, "--log", config.parent / "runs" / "run_3.csv",
                                "--horizons", "0.1,1", "--json").stdout)
    lines = result.stdout.splitlines()
    assert lines[0].endswith("run_3.csv: 1500 samples every 10 ms")
    assert lines[1].split() == ["tip", "RMSE", "(mm)", "0.1", "s", "1", "s"]
    arx = next(line for line in lines if line.startswith("arx (baseline)"))
    assert arx.split()[2:] == ["0.00*", "0.00*"]
    for name in ("ssmr", "koopman"):
        row = next(line for line in lines if line.startswith(name + " "))
        assert row.split()[1:] == [f"{report['models'][name][k]:.2f}" for k in ("0.1", "1")]
    # arx is exact: every model loses to it, at every horizon, and says so with both numbers.
    ssmr = report["models"]["ssmr"]["1"]
    assert (f"warning: ssmr loses to the arx baseline (0.00 mm) at 1 s: ssmr {ssmr:.2f} mm "
            f"tip RMSE" in result.stderr)
    assert sum(line.startswith(("warning: ssmr ", "warning: koopman "))
               for line in result.stderr.splitlines()) == 4


def test_a_model_not_built_is_a_usage_error_naming_the_command(built, tmp_path):
    config, _, _ = built
    result = predict(config, tmp_path / "empty", "--log", config.parent / "runs" / "run_3.csv")
    stages = [s for s, name in (("ssm", "ssmr"), ("koopman", "koopman"), ("arx", "arx"))
              if name in model_names(config)]
    assert result.exit_code == 2
    assert f"{', '.join(stages)} not built for robot.toml" in result.stderr
    assert f"run softrom run {' '.join(stages)} --config" in result.stderr


@pytest.mark.parametrize("horizons, message", [
    ("0.1,x", "--horizons: 'x' is not a positive number of seconds or 'all'"),
    ("0.1,0.1", "--horizons: a horizon is given twice"),
    ("0.015", "--horizons: horizons_s[0] = 0.015 s is not a whole number of steps"),
    ("100", "longer than every episode"),
])
def test_bad_horizons_are_usage_errors(built, horizons, message):
    config, store, _ = built
    result = predict(config, store, "--log", config.parent / "runs" / "run_3.csv",
                     "--horizons", horizons)
    assert result.exit_code == 2, result.output
    assert message in result.stderr


def test_a_bad_recording_is_exit_2_naming_file_line_and_column(built, tmp_path):
    config, store, runs = built
    p, u = runs["run_3"]
    bad = write(tmp_path / "bad.csv", p, u)
    lines = bad.read_text().splitlines()
    lines[7] = lines[7].rsplit(",", 1)[0] + ",nan"
    bad.write_text("\n".join(lines) + "\n")
    result = predict(config, store, "--log", bad)
    assert result.exit_code == 2
    assert "bad.csv: line 8, column 'z': nan" in result.stderr
    extra = tmp_path / "extra.csv"
    extra.write_text("u1,u2,u3,x,y,z\n0,0,0,1,2,3\n0,0,0,1,2,3\n")
    result = predict(config, store, "--log", extra)
    assert result.exit_code == 2 and "line 1: undeclared column(s) 'u3'" in result.stderr
    result = predict(config, store, "--log", tmp_path / "none.csv")
    assert result.exit_code == 2 and "none.csv: no such file" in result.stderr


def test_a_model_that_observes_every_marker_is_scored_on_them(tmp_path):
    from softrom.core.prediction import ARX
    from softrom.pipeline.config import load_config
    from softrom.stages.log import read_log
    from softrom.stages.prediction import Scored, prediction_episode, prediction_report

    runs = recordings(tmp_path)
    for k, (p, u) in enumerate(runs.values()):
        # a second marker halfway up, and the tip
        write_markers(tmp_path / "runs" / f"run_{k + 1}.csv", p, u)
    for path in (tmp_path / "decays").iterdir():
        path.unlink()
    (tmp_path / "robot.toml").write_text(
        CONFIG.replace('tip = ["x", "y", "z"]', 'tip = ["x", "y", "z"]\n'
                                                 'observed = ["a", "b", "c", "x", "y", "z"]')
        .replace('decays = ["decays/*.csv"]', "decays = []"))
    cfg = load_config(tmp_path / "robot.toml")
    log = read_log(cfg.tables["log"], cfg.base_dir)
    columns = ("a", "b", "c", "x", "y", "z")
    train = [prediction_episode(log, e, columns) for e in log.training]
    assert train[0].y.shape == (1500, 6) and train[0].tip == (3, 4, 5)
    both = Scored(ARX.fit(train, 1), 0.01, columns=columns)
    report = prediction_report({"markers": both}, log, log.held_out_episodes, [0.1, "all"], 1)
    # The second marker is the tip scaled about the rest: one more exact linear model.
    assert max(report["models"]["markers"].values()) < 1e-6


def write_markers(path: Path, p: np.ndarray, u: np.ndarray) -> None:
    lines = ["u1,u2,a,b,c,x,y,z"]
    for k in range(p.shape[0]):
        second = REST + 0.5 * (p[k] - REST)
        lines.append(",".join(f"{v:.17g}" for v in (*u[k], *second, *p[k])))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.skipif("arx" not in __import__("softrom.stages", fromlist=["FROM_LOG"]).FROM_LOG,
                    reason="this softrom has no arx stage")
def test_the_arx_stage_is_one_of_the_models(built):
    config, store, _ = built
    report = json.loads(predict(config, store, "--log", config.parent / "runs" / "run_3.csv",
                                "--json").stdout)
    # The recordings follow a delay model exactly; the stored one predicts them to round-off.
    assert max(report["models"]["arx"].values()) < 1e-6


def test_a_training_episode_is_flagged(built):
    config, store, _ = built
    result = predict(config, store, "--log", config.parent / "runs" / "run_1.csv", "--json")
    assert result.exit_code == 0
    assert "run_1.csv is a training episode of robot.toml" in result.stderr


def test_predict_needs_a_config_of_recordings(tmp_path):
    result = invoke("predict", "--config", "tiny", "--store", tmp_path, "--log",
                    tmp_path / "x.csv")
    assert result.exit_code == 2 and "has no [log] table" in result.stderr


def test_status_and_show_print_the_table_of_the_held_out_episodes(built):
    config, store, _ = built
    report = json.loads(predict(config, store, "--log", config.parent / "runs" / "run_3.csv",
                                "--json").stdout)
    status = invoke("status", "--config", config, "--store", store)
    assert status.exit_code == 0
    assert "held-out runs/run_3.csv: 1500 samples every 10 ms" in status.stdout
    assert "ssmr loses to the arx baseline" in status.stderr
    as_json = json.loads(invoke("status", "--config", config, "--store", store,
                                "--json").stdout)
    assert as_json["prediction"] == report
    shown = json.loads(invoke("show", "linbot", "--store", store, "--json").stdout)
    assert shown["prediction"] == report
    one = invoke("show", f"ssm/{as_json['stages'][1]['key']}", "--store", store)
    assert "held-out runs/run_3.csv" in one.stdout
    assert "ssmr " in one.stdout and "koopman " not in one.stdout.split("held-out")[1]


def test_status_without_models_has_no_table(tmp_path):
    recordings(tmp_path)
    (tmp_path / "robot.toml").write_text(CONFIG)
    status = invoke("status", "--config", tmp_path / "robot.toml", "--store", tmp_path / "s")
    assert status.exit_code == 0
    assert "prediction: no model built from the config's current recordings" in status.stdout
    assert "RMSE" not in status.stdout


def test_a_log_models_manifest_names_the_episodes_and_no_fem_run(built):
    from softrom.pipeline.config import load_config
    from softrom.stages.log import read_log

    config, store, _ = built
    cfg = load_config(config)
    log = read_log(cfg.tables["log"], cfg.base_dir)
    expected = {e.name: e.digest for e in (*log.decays, *log.runs)}
    assert len(expected) == 6
    for stage in ("ssm", "koopman"):
        (folder,) = (store / stage).iterdir()
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["input_files"] == dict(sorted(expected.items()))
        assert "pod" not in json.dumps(manifest["parameters"])
    shown = invoke("show", f"koopman/{folder.name}", "--store", store)
    assert "inputs: -; 6 files (sha256):" in shown.stdout
    assert f"    runs/run_1.csv  {expected['runs/run_1.csv']}" in shown.stdout


def test_a_log_models_input_units_are_the_logs(built):
    _, store, _ = built
    (folder,) = (store / "koopman").iterdir()
    with h5py.File(folder / "data.h5") as f:
        units = {name: f[name].attrs["units"] for name in ("B", "scale_center")}
    assert units == {"B": "1/the log's input unit", "scale_center": "mm, the log's input unit"}
    shown = invoke("show", f"koopman/{folder.name}", "--store", store).stdout
    assert "mN" not in shown


def test_config_defaults_of_a_log_config_hold_only_the_tables_that_apply(built, tmp_path):
    import tomllib

    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph

    config, _, _ = built
    text = invoke("config", "--defaults", "--config", config).stdout
    stages = [s.name for s in default_graph().for_config(load_config(config)).order()]
    assert {"koopman", "ssm"} <= set(stages) and not {"sample", "pod", "decay"} & set(stages)
    assert list(tomllib.loads(text)) == [*stages, "log", "control", "task", "model"]
    again = tmp_path / "robot.toml"
    again.write_text(text)
    for folder in ("decays", "runs"):
        (again.parent / folder).symlink_to(config.parent / folder)
    assert load_config(again).tables == load_config(config).tables


RAW = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "asl-trunk"


@pytest.mark.skipif(not RAW.is_dir(), reason=f"the ASL Trunk's raw recordings are not here: "
                                             f"{RAW}")
def test_predict_on_the_asl_trunk_example(tmp_path):
    import importlib.util
    import sys

    example = Path(__file__).resolve().parents[2] / "examples" / "asl_trunk" / "convert.py"
    spec = importlib.util.spec_from_file_location("asl_trunk_convert_predict", example)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    out = tmp_path / "out"
    module.convert(RAW, out)
    config, store = out / "softrom.toml", tmp_path / "store"
    assert invoke("run", "--config", config, "--store", store).exit_code == 0
    held = out / "runs" / "beta_4.csv"
    result = predict(config, store, "--log", held, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["samples"] == 2201 and report["dt_s"] == 0.01
    assert {"ssmr", "koopman"} <= set(report["models"])
    # Holding the tip still, by hand from the file (metres, tip = x3, y3, z3), on the windows
    # after the longest history of the table.
    lines = held.read_text().splitlines()
    head = lines[0].split(",")
    tip = [head.index(c) for c in ("x3", "y3", "z3")]
    p = 1000.0 * np.array([[float(line.split(",")[j]) for j in tip] for line in lines[1:]])
    from softrom.pipeline.config import load_config

    tables = load_config(config).tables
    delays = max(tables["ssm"]["delays"], round(tables["koopman"]["dt"] / 0.01))
    hold = report["baselines"]["persistence"]
    assert hold["1"] == pytest.approx(persistence_rmse(p, delays, 100), rel=1e-12)
    assert hold["all"] == pytest.approx(persistence_rmse(p, delays, 2201 - 1 - delays),
                                        rel=1e-12)
    # Least squares on the tip's delays predicts better than holding still over 0.1 s.
    assert report["baselines"]["arx"]["0.1"] < hold["0.1"]
    status = invoke("status", "--config", config, "--store", store, "--json")
    assert json.loads(status.stdout)["prediction"] == report


def test_the_held_out_table_leaves_out_horizons_no_episode_holds(built):
    from softrom.pipeline.config import load_config
    from softrom.stages.log import read_log
    from softrom.stages.prediction import prediction_report

    config, _, _ = built
    cfg = load_config(config)
    log = read_log(cfg.tables["log"], cfg.base_dir)
    report = prediction_report({}, log, log.held_out_episodes, [0.1, 14.98, 14.99, "all"], 1,
                               fitting=True)
    # 1500 samples, windows after 1 delay: 1498 steps fit, 1499 do not
    assert list(report["baselines"]["arx"]) == ["0.1", "14.98", "all"]
    assert report["horizons_s"] == [0.1, 14.98, "all"]


def test_bench_real_computes_the_table_predict_prints(built):
    """One definition: bench real's table on the held-out run is predict's, number for
    number, from the same stored models."""
    from softrom.bench.real import predict_table
    from softrom.pipeline.commands.predict import stored_models
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph
    from softrom.stages.log import read_log
    from softrom.stages.prediction import jsonable
    from softrom.store import Store

    config, store, _ = built
    cfg = load_config(config)
    models, missing = stored_models(cfg, default_graph().for_config(cfg), Store(store))
    assert not missing and list(models) == model_names(config)
    log = read_log(cfg.tables["log"], cfg.base_dir)
    table = jsonable(predict_table(log, models, cfg.tables["ssm"]["delays"]))
    printed = json.loads(predict(config, store, "--log", config.parent / "runs" / "run_3.csv",
                                 "--json").stdout)
    assert table == printed
    assert table["baselines"]["persistence"]["1"] > 1.0       # a table of numbers, not zeros
