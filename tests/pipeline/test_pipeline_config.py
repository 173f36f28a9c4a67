"""Config loading and validation: every error names its key path, the file and a hint."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from softrom.core.schema import FloatList, Int, SchemaError, validate_table
from softrom.pipeline.config import (
    OPTIONAL_TABLES,
    ConfigError,
    builtin_configs,
    load_config,
    schema,
)
from softrom.pipeline.graph import default_graph

SHARED_MESH = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "meshes" / \
    "diamond.vtu"


def write(tmp_path: Path, text: str, name: str = "diamond.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return info.value


def test_defaults_are_the_papers_settings(tmp_path):
    config = load_config(write(tmp_path, ""))
    assert config.name == "diamond"
    assert set(config.tables) == set(schema(default_graph())) - OPTIONAL_TABLES
    assert config["pod"]["tolerance"] == 5e-5
    assert config["pod"]["snapshot"] == "velocity_increment"
    assert config["tpwl"]["threshold"] == 200.0
    assert config["discretize"]["rates"] == [0.05, 0.01]
    assert config["lqr"]["r_weight"] == 1e-5
    assert config["control"]["x_bounds"] == [-23.0, 12.0]
    assert config["sample"]["tpwl_ramps"] == 500 and config["sample"]["pod_seed"] == 1234
    assert config.robot_table is None


def test_out_of_range_message_names_key_file_and_hint(tmp_path):
    err = error_of(write(tmp_path, "[pod]\ntolerance = 2.0\n"))
    assert str(err).splitlines()[0] == "pod.tolerance: must be in (0, 1), got 2.0 (diamond.toml)"
    assert err.key == "pod.tolerance" and err.file == "diamond.toml"
    assert "energy" in err.hint and "hint:" in str(err)


def test_open_and_closed_bounds(tmp_path):
    assert error_of(write(tmp_path, "[pod]\ntolerance = 0\n")).problem == \
        "must be in (0, 1), got 0.0"
    assert error_of(write(tmp_path, "[pod]\nrank = -1\n")).problem == "must be >= 0, got -1"
    assert load_config(write(tmp_path, "[pod]\nrank = 0\n"))["pod"]["rank"] == 0


def test_unknown_key_suggests_the_close_one(tmp_path):
    err = error_of(write(tmp_path, "[pod]\ntolerence = 1e-4\n"))
    assert err.key == "pod.tolerence" and err.problem == "unknown key"
    assert "did you mean 'tolerance'" in err.hint


def test_unknown_table(tmp_path):
    err = error_of(write(tmp_path, "[podd]\nrank = 3\n"))
    assert err.key == "podd" and err.problem == "unknown table"
    assert "did you mean 'pod'" in err.hint


def test_wrong_types(tmp_path):
    err = error_of(write(tmp_path, '[pod]\nrank = "3"\n'))
    assert err.key == "pod.rank" and err.problem == "expected an integer, got '3' (string)"
    err = error_of(write(tmp_path, "[pod]\nrank = 3.0\n"))
    assert err.problem == "expected an integer, got 3.0 (number)"
    err = error_of(write(tmp_path, "[lqr]\nq_weight = true\n"))
    assert err.problem == "expected a number, got true (boolean)"
    # an integer where a number is expected is fine and becomes a float
    config = load_config(write(tmp_path, "[tpwl]\nthreshold = 150\n"))
    assert config["tpwl"]["threshold"] == 150.0 and isinstance(config["tpwl"]["threshold"], float)


def test_choices_and_list_items(tmp_path):
    err = error_of(write(tmp_path, '[pod]\nsnapshot = "positon"\n'))
    assert err.key == "pod.snapshot" and "did you mean 'position'" in err.hint
    err = error_of(write(tmp_path, "[discretize]\nrates = [0.05, -0.01]\n"))
    assert err.key == "discretize.rates[1]" and err.problem == "must be > 0, got -0.01"
    err = error_of(write(tmp_path, "[control]\nx_bounds = [1.0, 2.0, 3.0]\n"))
    assert err.key == "control.x_bounds" and err.problem == "expected a list of 2 items, got 3"


def test_cross_checks(tmp_path):
    err = error_of(write(tmp_path, "[control]\nx_bounds = [12.0, -23.0]\n"))
    assert err.key == "control.x_bounds" and "lower bound" in err.problem
    err = error_of(write(tmp_path, "[lqr]\nrate = 0.02\n"))
    assert err.key == "lqr.rate" and "discretize.rates" in err.problem
    err = error_of(write(tmp_path, '[task]\nname = "csv"\n'))
    assert err.key == "task.csv"


def test_invalid_toml_names_the_file(tmp_path):
    err = error_of(write(tmp_path, "[pod\ntolerance = 1\n", name="broken.toml"))
    assert err.file == "broken.toml" and "invalid TOML" in err.problem


def test_relative_paths_resolve_against_the_config_folder(tmp_path, monkeypatch):
    sub = tmp_path / "experiments"
    sub.mkdir()
    (sub / "data").mkdir()
    (sub / "data" / "path.csv").write_text("t,x,y\n0,0,0\n")
    path = write(sub, '[task]\nname = "csv"\ncsv = "data/path.csv"\n', name="exp.toml")
    monkeypatch.chdir(tmp_path)  # not the config's folder
    config = load_config(Path("experiments/exp.toml"))
    assert config["task"]["csv"] == (sub / "data" / "path.csv").resolve()
    assert config.path == path.resolve()
    err = error_of(write(sub, '[task]\ncsv = "missing.csv"\n', name="exp2.toml"))
    assert err.key == "task.csv" and str(sub / "missing.csv") in err.problem


def test_unknown_config_name_lists_builtins():
    with pytest.raises(ConfigError) as info:
        load_config("no-such-config")
    assert "no built-in config" in str(info.value)
    for name in builtin_configs():
        assert name in info.value.hint


def test_builtin_configs_by_name():
    assert {"diamond", "diamond-paper", "tiny"} <= set(builtin_configs())
    for name in ("diamond", "tiny"):
        config = load_config(name)
        assert config.name == name and config.path.name == f"{name}.toml"
        assert config.path.parent.name == "configs"
        assert config.ref_name == name


def test_refs_are_unique_per_config_file(tmp_path):
    text = "[pod]\ntolerance = 1e-3\n"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = load_config(write(tmp_path / "a", text, name="robot.toml"))
    b = load_config(write(tmp_path / "b", text, name="robot.toml"))
    assert a.name == b.name == "robot"
    assert a.ref_name != b.ref_name and a.ref_name.startswith("robot-")
    named = load_config(write(tmp_path, text + '[model]\nname = "mine"\n', name="c.toml"))
    assert named.ref_name == "mine"


def test_robot_errors_become_config_errors_with_the_file(tmp_path):
    err = error_of(write(tmp_path, '[robot]\nname = "x"\nyoung_modulus = -5.0\n',
                         name="bad-robot.toml"))
    assert err.key.startswith("robot") and err.file == "bad-robot.toml"
    assert "Traceback" not in str(err)


def test_robot_is_loaded_relative_to_the_config(tmp_path):
    if not SHARED_MESH.is_file():
        pytest.skip(f"reference mesh not found at {SHARED_MESH} (../shared/data is absent)")
    builtin = load_config("diamond-paper", validate_robot=False)
    text = builtin.path.read_text()
    # the same robot, with its mesh given relative to a config in another folder
    mesh_line = next(line for line in text.splitlines() if line.startswith("mesh"))
    local = tmp_path / "meshes"
    local.mkdir()
    (local / "diamond.vtu").symlink_to(SHARED_MESH.resolve())
    path = write(tmp_path, text.replace(mesh_line, 'mesh = "meshes/diamond.vtu"'))
    config = load_config(path)
    assert config.robot.points.shape == (1628, 3)
    assert config.robot.digest == builtin.robot.digest


def test_cli_reports_config_error_without_traceback(tmp_path):
    path = write(tmp_path, "[pod]\ntolerance = 2.0\n")
    out = subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", "run", "--config",
                          str(path), "--store", str(tmp_path / "store")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "pod.tolerance: must be in (0, 1), got 2.0 (diamond.toml)" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "store").exists()  # nothing was computed


def test_a_table_is_one_declaration():
    fields = {"n": Int(3, ge=1, help="a count"), "w": FloatList([1.0], min_length=1)}
    assert validate_table("probe", fields, {"n": 4}) == {"n": 4, "w": [1.0]}
    with pytest.raises(SchemaError) as info:
        validate_table("probe", fields, {"w": []})
    assert info.value.key == "probe.w" and info.value.message == \
        "expected at least 1 items, got 0"


TINY = Path(__file__).resolve().parents[2] / "pipeline" / "configs" / "tiny.toml"


def tiny_variant(tmp_path: Path, replace: tuple[str, str] = ("", ""), extra: str = "") -> Path:
    """The built-in tiny config (a generated robot) with one text replaced and ``extra``."""
    text = TINY.read_text()
    if replace[0]:
        assert replace[0] in text
        text = text.replace(replace[0], replace[1], 1)
    return write(tmp_path, text + "\n" + extra, name="tiny-variant.toml")


def test_robot_typos_get_a_suggestion_naming_key_path_and_file(tmp_path):
    err = error_of(tiny_variant(tmp_path, ("young_modulus", "young_modulos")))
    assert (err.key, err.problem, err.file) == ("robot.young_modulos", "unknown key",
                                                "tiny-variant.toml")
    assert err.hint.startswith("did you mean 'young_modulus'?")
    cable = ('[[robot.cables]]\nname = "A"\nattachment = [0.0, 97.0, 45.0]\n'
             'pull_point = [0.0, 10.0, 30.0]\nmax_tensoin = 6000.0\n')
    text = TINY.read_text().replace("[sample]", cable + "\n[sample]", 1)
    err = error_of(write(tmp_path, text, name="tiny-cable.toml"))
    assert (err.key, err.file) == ("robot.cables[0].max_tensoin", "tiny-cable.toml")
    assert err.hint.startswith("did you mean 'max_tension'?")
    assert "robot.cables[0].max_tensoin: unknown key (tiny-cable.toml)" in str(err)


def test_robot_table_is_complete_in_the_config(tmp_path):
    config = load_config("tiny", validate_robot=False)
    robot = config.tables["robot"]
    assert robot is config.robot_table
    assert robot["gravity"] == [0.0, 0.0, -9810.0] and robot["fixed_stiffness"] == 1e12
    assert robot["generator_options"] == {"resolution": 30.0}
    assert "fixed_box" not in robot and "cables" not in robot   # the generator's
    err = error_of(tiny_variant(tmp_path, ("dt = 0.01", "dt = -0.01")))
    assert err.key == "robot.dt" and err.problem == "must be > 0, got -0.01"
    err = error_of(tiny_variant(tmp_path, ('generator = "diamond"',
                                           'generator = "diamond"\nmesh = "x.vtu"')))
    assert err.key == "robot.mesh" and "not both" in err.problem


@pytest.mark.parametrize("extra,key,value", [
    ("", "control.feedback_dt", "got 0.01 s"),
    ("[control]\nfeedback_dt = 0.02\ndt = 0.05\n[discretize]\nrates = [0.05, 0.02]\n"
     "[lqr]\nrate = 0.02\n", "control.dt", "got 0.05 s"),
    ("[control]\nfeedback_dt = 0.02\ndt = 0.04\nssmr_dt = 0.03\n[discretize]\n"
     "rates = [0.04, 0.02]\n[lqr]\nrate = 0.02\n", "control.ssmr_dt", "got 0.03 s"),
    ("[control]\nfeedback_dt = 0.02\ndt = 0.04\n[discretize]\nrates = [0.04, 0.02, 0.05]\n"
     "[lqr]\nrate = 0.02\n", "discretize.rates[2]", "got 0.05 s"),
    ("[control]\nfeedback_dt = 0.02\ndt = 0.04\n[discretize]\nrates = [0.04, 0.02]\n"
     "[lqr]\nrate = 0.02\n", "koopman.dt", "got 0.05 s"),
])
def test_every_rate_is_checked_against_robot_dt(tmp_path, extra, key, value):
    # robot.dt = 0.02 s; the rates below are whole multiples of 0.01 s but not all of 0.02 s
    path = tiny_variant(tmp_path, ("dt = 0.01", "dt = 0.02"), extra)
    err = error_of(path)
    assert err.key == key and err.file == "tiny-variant.toml"
    assert "robot.dt = 0.02 s" in err.problem and err.problem.endswith(value)
    assert f"{key}: " in str(err) and "(tiny-variant.toml)" in str(err)


def test_rates_that_fit_robot_dt_pass(tmp_path):
    extra = ("[control]\nfeedback_dt = 0.02\ndt = 0.04\nssmr_dt = 0.04\n[discretize]\n"
             "rates = [0.04, 0.02]\n[lqr]\nrate = 0.02\n")
    path = tiny_variant(tmp_path, ("dt = 0.01", "dt = 0.02"), extra)
    path.write_text(path.read_text().replace("[koopman]\n", "[koopman]\ndt = 0.06\n"))
    config = load_config(path, validate_robot=False)
    assert config.tables["robot"]["dt"] == 0.02 and config.tables["koopman"]["dt"] == 0.06


def test_the_config_module_does_not_import_the_graph():
    import ast

    source = (Path(__file__).resolve().parents[2] / "pipeline" / "config.py").read_text()
    imported = {node.module for node in ast.walk(ast.parse(source))
                if isinstance(node, ast.ImportFrom)}
    assert "softrom.pipeline.graph" not in imported
    out = subprocess.run([sys.executable, "-c", "import sys, softrom.pipeline.config as c; "
                          "c.load_config('tiny', validate_robot=False); "
                          "print('softrom.pipeline.graph' in sys.modules)"],
                         capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "False", out.stderr
