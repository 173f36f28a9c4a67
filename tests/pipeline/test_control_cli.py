"""`softrom control` / `softrom compare` end to end on the tiny robot's real model.

The model is built once (the tiny config: a coarse generated Diamond, a few seconds); every
test then checks that the commands run exactly the model the config's current keys name,
store what they say, and refuse stale, damaged or foreign models.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main
from softrom.pipeline.config import load_config
from softrom.pipeline.graph import default_graph
from softrom.pipeline.graph import run as run_stages
from softrom.runtime.closed_loop import SUMMARY_KEYS, load_run
from softrom.runtime.controller import ControllerBase
from softrom.runtime.controllers import CONTROLLERS, ControllerSpec
from softrom.store import Store

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "store"))
from readonly import run_read_only  # noqa: E402

TINY = Path(__file__).resolve().parents[2] / "pipeline" / "configs" / "tiny.toml"
MODEL = {"tpwl": ("pod", "tpwl", "discretize", "lqr"), "rompc": ("pod", "linear"),
         "koopman": ("pod", "koopman"), "ssmr": ("pod", "ssm"),
         "hrom": ("pod", "simulate", "ecsw")}


def cli(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args])


def tiny_variant(folder: Path, extra: str = "", name: str = "robot.toml",
                 keep_model_name: bool = False, threshold: float | None = None) -> Path:
    """The tiny config in ``folder`` (optionally without its [model] name, with another TPWL
    threshold) plus ``extra``."""
    text = TINY.read_text()
    if threshold is not None:
        text = text.replace("threshold = 200.0", f"threshold = {threshold}")
    if not keep_model_name:
        text = text[:text.index("[model]")]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text + "\n" + extra)
    return path


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("control") / "store"
    res = cli("run", "--config", "tiny", "--store", root, "--jobs", "2", "--quiet")
    assert res.exit_code == 0, res.output
    return root


def current_keys(config: str | Path) -> dict[str, str]:
    cfg = load_config(config)
    return {name: k.key for name, k in default_graph().for_config(cfg).keys(cfg).items()}


def test_control_json_says_what_it_is_and_stores_the_run(store, tmp_path):
    res = cli("control", "--config", "tiny", "--store", store, "--duration", "2.5", "--json",
              "--plot", tmp_path / "png")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    keys = current_keys("tiny")
    assert out["config"] == str(TINY) and out["config_digest"] == load_config("tiny").digest
    assert out["task"] == "figure8" and out["seed"] == 0 and out["package_version"]
    assert out["model"] == {s: keys[s] for s in MODEL["tpwl"]}
    assert set(SUMMARY_KEYS) <= set(out) and out["calls"] == 6
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [
        "controller_time.png", "tensions.png", "xy.png", "xy_time.png"]
    s = Store(store)
    assert s.resolve("run-tiny-figure8-tpwl")["control"] == out["run_key"]
    run = load_run(s.open("control", out["run_key"]).path / "data.h5")
    assert run["summary"]["calls"] == 6 and run["u"].shape == (251, 4)
    # One manifest dialect: a stored run says what a stage artifact says.
    manifest = s.manifest("control", out["run_key"])
    stage = s.manifest("pod", keys["pod"])
    assert set(manifest) == set(stage)
    assert manifest["config"] == str(TINY) and manifest["created_at"]
    assert manifest["inputs"] == out["model"]
    shown = cli("show", f"control/{out['run_key']}", "--store", store)
    assert shown.exit_code == 0, shown.output
    assert "None" not in shown.output and f"config: {TINY}" in shown.output


def test_compare_reports_and_reuses_identical_runs(store, tmp_path):
    res = cli("compare", "--config", "tiny", "--store", store, "--duration", "2.5", "--quiet",
              "--out", tmp_path)
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "comparison.json").read_text())
    assert data["config"] == str(TINY) and data["task"] == "figure8" and data["seed"] == 0
    keys = current_keys("tiny")
    for kind in MODEL:
        assert set(SUMMARY_KEYS) <= set(data[kind])
        assert data[kind]["model"] == {s: keys[s] for s in MODEL[kind]}
    # 0.5 s of control: OCP steps of 0.05 s (Koopman), 0.1 s (ROMPC), 0.02 s (SSMR)
    assert (data["koopman"]["calls"], data["rompc"]["calls"], data["ssmr"]["calls"]) == \
        (11, 6, 26)
    md = (tmp_path / "comparison.md").read_text()
    assert "| ROMPC |" in md and "| TPWL + SCP |" in md and "| SSMR |" in md
    rows = [line.split(" | ")[0][2:] for line in md.splitlines()[4:] if line.startswith("| ")]
    assert rows[:5] == ["ROMPC", "Koopman", "TPWL + SCP", "SSMR", "HROM + SCP"]
    # The paper's table: diamond-paper only. (Its numbers are no test: a timing column can
    # show the same digits.)
    assert "Table I" not in md and "The paper's" not in md
    assert (tmp_path / "comparison.png").stat().st_size > 10_000
    again = cli("compare", "--config", "tiny", "--store", store, "--duration", "2.5",
                "--out", tmp_path / "again")
    assert again.exit_code == 0, again.output
    assert again.output.count("(stored run control/") == 5
    assert json.loads((tmp_path / "again" / "comparison.json").read_text()) == data


def test_a_second_identical_control_reports_the_stored_run(store, monkeypatch):
    args = ("control", "--config", "tiny", "--store", store, "--duration", "2.5", "--seed", "5")
    first = cli(*args, "--json")
    assert first.exit_code == 0, first.output
    ran = json.loads(first.stdout[first.stdout.index("{"):])
    assert ran["stored"] is False

    def no_loop(*args, **kwargs):
        raise AssertionError("an identical stored run was run again")

    import softrom.runtime.closed_loop as closed_loop

    monkeypatch.setattr(closed_loop, "run_closed_loop", no_loop)
    again = cli(*args, "--json")
    assert again.exit_code == 0, again.output
    reused = json.loads(again.stdout[again.stdout.index("{"):])
    assert reused["stored"] is True and reused["run_key"] == ran["run_key"]
    # The stored summary, timings included: the numbers of the first run.
    assert {k: reused[k] for k in SUMMARY_KEYS} == {k: ran[k] for k in SUMMARY_KEYS}
    text = cli(*args)
    assert text.exit_code == 0, text.output
    assert f"stored run control/{ran['run_key'][:12]}" in text.output


def test_a_target_outside_the_box_is_warned_before_the_loop(store, tmp_path, monkeypatch):
    path = tmp_path / "far.csv"
    path.write_text("t,x,y\n0,0,0\n0.3,0,0\n0.31,0,221.5\n3,0,221.5\n")  # 200 mm above the box

    def stop(*args, **kwargs):
        raise SystemExit(7)

    import softrom.runtime.closed_loop as closed_loop

    monkeypatch.setattr(closed_loop, "run_closed_loop", stop)
    res = cli("control", "--config", "tiny", "--store", store, "--duration", "2.5", "--task",
              f"csv:{path}")
    assert res.exit_code == 7, res.output          # stopped where the loop would start
    box = [line for line in res.output.splitlines() if "constraint box" in line]
    assert box == [f"warning: task csv:{path.name}: from t = 2.31 s the target leaves the "
                   "constraint box in y, by up to 200.0 mm (y = 221.5 mm; control.y_bounds = "
                   "[-18.5, 21.5] mm); the plan trades tracking against the box's penalty "
                   "(control.slack_penalty), so expect the robot outside the box there"]


class _Hold(ControllerBase):
    """A toy controller over the TPWL model: a constant input after the settling."""

    name = "hold"

    @property
    def estimate(self):
        return np.zeros(0)

    def reset(self):
        self.calls, self.plans = [], []

    def __call__(self, t, y):
        return np.full(self.m, 300.0 if self._tick(t) >= self._start_tick else 0.0)


@pytest.fixture
def hold_controller():
    tpwl = CONTROLLERS["tpwl"]
    CONTROLLERS.register(ControllerSpec(
        "hold", "Hold (toy)", "tab:brown", tpwl.model_stages, tpwl.load,
        lambda m, ref: _Hold(m.settings, ref, m.n_inputs)))
    yield "hold"
    CONTROLLERS.unregister("hold")


def test_a_registered_controller_is_in_control_compare_and_the_plot(store, tmp_path,
                                                                     hold_controller,
                                                                     monkeypatch):
    res = cli("control", "--config", "tiny", "--store", store, "--duration", "2.5",
              "--controller", "hold", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    keys = current_keys("tiny")
    assert out["controller"] == "hold" and out["calls"] == 0
    assert out["model"] == {s: keys[s] for s in MODEL["tpwl"]}
    run = load_run(Path(out["run"]))
    assert run["controller"] == "hold"
    assert np.all(run["u"][run["t"] >= 2.0 - 1e-9] == 300.0) and np.all(run["u"][:200] == 0.0)
    assert Store(store).resolve("run-tiny-figure8-hold")["control"] == out["run_key"]

    from matplotlib.figure import Figure

    legends = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: legends.append(
        [t.get_text() for t in fig.axes[0].get_legend().get_texts()]))
    res = cli("compare", "--config", "tiny", "--store", store, "--duration", "2.5", "--quiet",
              "--out", tmp_path)
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "comparison.json").read_text())
    assert data["hold"]["run_key"] == out["run_key"] and data["hold"]["calls"] == 0
    md = (tmp_path / "comparison.md").read_text()
    rows = [line.split(" | ")[0] for line in md.splitlines() if line.startswith("| ")][1:]
    assert rows == ["| ROMPC", "| Koopman", "| TPWL + SCP", "| SSMR", "| HROM + SCP",
                    "| Hold (toy)"]
    assert "Hold (toy)" in md.split("Ordering by MSE (best first): ")[1]
    assert legends == [["target", "ROMPC", "Koopman", "TPWL + SCP", "SSMR", "HROM + SCP",
                        "Hold (toy)", "constraint box"]]
    bad = cli("control", "--config", "tiny", "--store", store, "--controller", "lqg")
    assert bad.exit_code == 2 and "'hold'" in bad.output and "'tpwl'" in bad.output


def test_a_changed_csv_or_task_table_is_a_new_run(store, tmp_path):
    path = tmp_path / "path.csv"
    path.write_text("t,x,y\n0,-5,0\n1,-5,2\n3,-5,2\n")
    args = ("--config", "tiny", "--store", store, "--duration", "2.5", "--task", f"csv:{path}")
    first = cli("compare", *args, "--out", tmp_path / "a")
    assert first.exit_code == 0, first.output
    same = cli("compare", *args, "--out", tmp_path / "b")
    assert same.output.count("(stored run control/") == 5
    path.write_text("t,x,y\n0,-5,0\n1,-5,-2\n3,-5,-2\n")      # same name, new contents
    changed = cli("compare", *args, "--out", tmp_path / "c")
    assert changed.exit_code == 0, changed.output
    assert "(stored run" not in changed.output
    a = json.loads((tmp_path / "a" / "comparison.json").read_text())
    c = json.loads((tmp_path / "c" / "comparison.json").read_text())
    assert all(a[k]["run_key"] != c[k]["run_key"] for k in MODEL)
    assert a["tpwl"]["mse_mm2"] != c["tpwl"]["mse_mm2"]
    # A changed [task] table (same task name) is a new run too.
    wider = tiny_variant(tmp_path / "wide", "[task]\namplitude_x = 15.0\n", name="tiny.toml",
                         keep_model_name=True)
    runs = [json.loads(cli("control", "--config", cfg, "--store", store, "--duration", "2.5",
                           "--json").stdout) for cfg in ("tiny", wider)]
    assert runs[0]["model"] == runs[1]["model"] and runs[0]["run_key"] != runs[1]["run_key"]


def test_refs_are_per_config_and_a_stale_model_is_refused(store, tmp_path):
    a = tiny_variant(tmp_path / "cfgA", threshold=150.0)
    b = tiny_variant(tmp_path / "cfgB", threshold=250.0)
    for cfg in (a, b):
        assert cli("run", "--config", cfg, "--store", store, "--quiet").exit_code == 0
    ref_a, ref_b = load_config(a).ref_name, load_config(b).ref_name
    assert ref_a != ref_b and ref_a.startswith("robot-") and ref_b.startswith("robot-")
    s = Store(store)
    assert s.read_ref(ref_a)["stages"]["tpwl"] == current_keys(a)["tpwl"]
    assert s.read_ref(ref_b)["stages"]["tpwl"] == current_keys(b)["tpwl"] != \
        current_keys(a)["tpwl"]
    out = json.loads(cli("control", "--config", a, "--store", store, "--duration", "2.5",
                         "--json").stdout)
    assert out["model"]["tpwl"] == current_keys(a)["tpwl"]

    # Edited and not rebuilt: status says stale, control says which stage and stops.
    a.write_text(a.read_text().replace("threshold = 150.0", "threshold = 175.0"))
    status = json.loads(cli("status", "--config", a, "--store", store, "--json").stdout)
    assert {r["stage"]: r["state"] for r in status["stages"]}["tpwl"] == "stale"
    res = cli("control", "--config", a, "--store", store, "--duration", "2.5")
    assert res.exit_code == 2
    assert "tpwl is stale" in res.output and f"softrom run --config {a}" in res.output
    built = cli("control", "--config", a, "--store", store, "--duration", "2.5", "--build",
                "--json")
    assert built.exit_code == 0, built.output
    out = json.loads(built.stdout[built.stdout.index("{"):])
    assert out["model"]["tpwl"] == current_keys(a)["tpwl"]

    # A config that names another config's ref does not take it over.
    thief = tiny_variant(tmp_path / "other", keep_model_name=True, name="tiny.toml")
    res = cli("run", "--config", thief, "--store", store)
    assert res.exit_code == 2
    assert "the ref 'tiny'" in res.output and "belongs to another config" in res.output


def test_a_damaged_model_is_refused_then_repaired(store, tmp_path):
    keys = current_keys("tiny")
    victim = Store(store).artifact_dir("lqr", keys["lqr"]) / "data.h5"
    original = victim.read_bytes()
    data = bytearray(original)
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    res = cli("control", "--config", "tiny", "--store", store, "--duration", "2.5")
    assert res.exit_code == 2 and "lqr is damaged" in res.output
    res = cli("control", "--config", "tiny", "--store", store, "--duration", "2.5", "--build")
    assert res.exit_code == 0, res.output
    assert victim.read_bytes() == original            # rebuilt bit-identically
    assert Store(store).verify() == []
    assert any((store / ".damaged" / "lqr").iterdir())


def test_u_max_above_a_cable_limit_is_refused_before_the_loop(store, tmp_path):
    cfg = tiny_variant(tmp_path, "[control]\nu_max = 9000.0\n", keep_model_name=True,
                       name="tiny.toml")
    res = cli("control", "--config", cfg, "--store", store)
    assert res.exit_code == 2
    assert "control.u_max" in res.output and "robot.cables[0].max_tension" in res.output


def test_a_read_only_store_is_read_and_results_go_to_out(store, tmp_path):
    out = tmp_path / "reports"
    code = f"""
import json, sys
from click.testing import CliRunner
from softrom.pipeline.cli import main
store = {str(store)!r}
results = {{}}
for name, args in [
        ("status", ["status", "--config", "tiny", "--store", store]),
        ("show", ["show", "tiny", "--store", store]),
        ("verify", ["verify", "--store", store]),
        ("run", ["run", "--config", "tiny", "--store", store]),
        ("gc", ["gc", "--dry-run", "--store", store]),
        ("control", ["control", "--config", "tiny", "--store", store, "--duration", "2.5",
                     "--out", {str(out / "control")!r}]),
        ("control_bad_out", ["control", "--config", "tiny", "--store", store,
                             "--duration", "2.5", "--out", store + "/reports"]),
        ("compare", ["compare", "--config", "tiny", "--store", store, "--duration", "2.5",
                     "--seed", "3", "--quiet", "--out", {str(out / "compare")!r}])]:
    r = CliRunner().invoke(main, args)
    results[name] = {{"code": r.exit_code, "output": r.output,
                     "exc": repr(r.exception) if r.exit_code not in (0, 1, 2) else ""}}
print(json.dumps(results))
"""
    proc = run_read_only(store, code)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    for name in ("status", "show", "verify", "run", "gc", "control", "compare"):
        assert results[name]["code"] == 0, (name, results[name])
        assert "Traceback" not in results[name]["output"], name
    assert "up to date" in results["status"]["output"]
    tiny = default_graph().for_config(load_config("tiny"))
    assert f"{len(tiny.stages)} cached" in results["run"]["output"]
    assert "is read-only" in results["control"]["output"]
    assert (out / "control" / "run-tpwl.h5").is_file()
    assert json.loads((out / "compare" / "comparison.json").read_text())["seed"] == 3
    bad = results["control_bad_out"]
    assert bad["code"] == 2 and "cannot write to" in bad["output"]
    # Nothing of the read-only runs reached the store.
    assert not any(k.startswith("run-") and "seed" in k for k in Store(store).refs())


@pytest.fixture(autouse=True)
def _restore_refs(store):
    """Tests that write refs of other configs leave the tiny ref as the fixture built it."""
    saved = (store / "refs" / "tiny.json").read_bytes()
    yield
    (store / "refs" / "tiny.json").write_bytes(saved)
    shutil.rmtree(store / ".damaged", ignore_errors=True)


#: A small figure-8 about the tiny Diamond's rest position (x, y near 0, z 120.8 mm), in its
#: plane z = 122 mm (the TPWL points reach z 121..130 mm).
SMALL_FIGURE = "[task]\ncenter_x = 0.0\ncenter_y = 0.0\ncenter_z = 122.0\n" \
               "amplitude_x = 3.0\namplitude_y = 2.0\n"


def test_compare_tracks_x_y_z_with_every_controller(store, tmp_path):
    cfg = tiny_variant(tmp_path / "xyz", '[control]\ntrack = ["x", "y", "z"]\n' + SMALL_FIGURE,
                       keep_model_name=True, name="tiny.toml")
    # Its gains weight z too: build them without taking over the fixture's ref.
    run_stages(load_config(cfg), Store(store), ["lqr", "linear"], write_ref=False)
    res = cli("compare", "--config", cfg, "--store", store, "--duration", "2.5", "--quiet",
              "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "out" / "comparison.json").read_text())
    assert data["track"] == ["x", "y", "z"]
    s = Store(store)
    xy = current_keys("tiny")
    for kind in MODEL:
        # The same reduced models as the x-y runs; the gains weight the tracked coordinates,
        # so the lqr and linear stages have keys of their own.
        for st in MODEL[kind]:
            assert (data[kind]["model"][st] == xy[st]) == (st not in ("lqr", "linear")), st
        run = load_run(s.open("control", data[kind]["run_key"]).path / "data.h5")
        assert run["track"] == ("x", "y", "z") and run["target"].shape == (251, 3)
        assert run["plans"]["position"].shape[2] == 3
        # z of the target is the figure's plane; the end effector's z is tracked in the MSE.
        assert abs(run["target"][-1, 2] - 122.0) < 1e-12
        assert 0.0 < data[kind]["mse_mm2"] < 50.0
    md = (tmp_path / "out" / "comparison.md").read_text()
    assert "tracking x, y, z" in md
    # One controller's pictures: the 3-D path and x, y, z over time.
    one = cli("control", "--config", cfg, "--store", store, "--duration", "2.5", "--plot",
              tmp_path / "png")
    assert one.exit_code == 0, one.output
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [
        "controller_time.png", "tensions.png", "xyz.png", "xyz_time.png"]


def test_control_tracks_one_coordinate(store, tmp_path):
    cfg = tiny_variant(tmp_path / "y", '[control]\ntrack = ["y"]\n' + SMALL_FIGURE,
                       keep_model_name=True, name="tiny.toml")
    # Its gains weight y alone: build them without taking over the fixture's ref.
    run_stages(load_config(cfg), Store(store), ["lqr"], write_ref=False)
    res = cli("control", "--config", cfg, "--store", store, "--duration", "2.5", "--json",
              "--plot", tmp_path / "png")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    assert out["track"] == ["y"] and out["calls"] == 6
    run = load_run(Path(out["run"]))
    assert run["target"].shape == (251, 1) and run["track"] == ("y",)
    # The metric is y's alone: recomputed here from the stored trajectory.
    win = (run["t"] >= 2.0 - 1e-9) & (run["t"] < 2.5 - 1e-9)
    mse = np.mean((run["z"][win, 4] - np.clip(run["target"][win, 0], -18.5, 21.5)) ** 2)
    assert out["mse_mm2"] == pytest.approx(mse, rel=1e-12)
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [
        "controller_time.png", "tensions.png", "y_time.png"]


def test_a_csv_without_a_tracked_column_is_refused(store, tmp_path):
    cfg = tiny_variant(tmp_path / "xyz", '[control]\ntrack = ["x", "y", "z"]\n',
                       keep_model_name=True, name="tiny.toml")
    path = tmp_path / "flat.csv"
    path.write_text("t,x,y\n0,0,0\n1,1,1\n")
    res = cli("control", "--config", cfg, "--store", store, "--task", f"csv:{path}")
    assert res.exit_code == 2
    assert f"task file {path}, line 1: no column z" in res.output
    assert "Traceback" not in res.output
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,z\n0,0,0,120\n1,1,,121\n")
    res = cli("control", "--config", cfg, "--store", store, "--task", f"csv:{bad}")
    assert res.exit_code == 2 and "line 3, column y: not a number" in res.output


def test_a_robot_with_fewer_inputs_than_tracked_coordinates_is_refused(tmp_path):
    cable = load_config("tiny").robot.cables[0]
    one = ("[[robot.cables]]\nname = \"A\"\n"
           f"attachment = {cable.attachment.tolist()}\npull_point = {cable.pull_point.tolist()}\n"
           f"max_tension = {cable.max_tension}\n")
    cfg = tiny_variant(tmp_path / "one", one)
    empty = tmp_path / "store"
    res = cli("control", "--config", cfg, "--store", empty)
    assert res.exit_code == 2
    assert ("robot 'tiny' has 1 input but control.track = ['x', 'y'] asks it to follow 2 "
            "coordinates (x, y)") in res.output
    assert "pod is missing" not in res.output            # refused before the model is looked at
    # Tracking one coordinate passes the check (and stops at the model it has not built).
    cfg_y = tiny_variant(tmp_path / "one_y", one + '[control]\ntrack = ["y"]\n')
    res = cli("control", "--config", cfg_y, "--store", empty)
    assert res.exit_code == 2 and "has 1 input" not in res.output
    assert "pod is missing" in res.output
