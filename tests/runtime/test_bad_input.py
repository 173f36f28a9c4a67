"""Bad input: short references, unreachable targets, bad settings, CLI exit codes."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main
from softrom.runtime.experiment import check_reference
from softrom.runtime.settings import ControlSettings, SettingsError
from softrom.runtime.tasks import Reference, TaskError, make_task


def test_reference_shorter_than_the_horizon_is_an_error(tmp_path):
    p = tmp_path / "short.csv"
    p.write_text("t,x,y\n0,0,0\n0.1,1,1\n")
    ref = make_task(f"csv:{p}")
    with pytest.raises(TaskError, match=r"lasts 0.1 s, shorter than the OCP horizon .* 0.25 s"):
        check_reference(ref, ControlSettings())


def test_reference_ending_early_warns(tmp_path):
    p = tmp_path / "ref.csv"
    p.write_text("t,x,y\n0,0,0\n2,1,1\n")
    with pytest.warns(UserWarning, match=r"ends at t = 4 s, before the run .* held"):
        check_reference(make_task(f"csv:{p}"), ControlSettings())


def test_target_outside_the_models_workspace_warns(linear_pwa):
    xy = linear_pwa.output(linear_pwa.points)[:, 3:5]
    far = Reference("far", np.array([0.0, 20.0]), np.tile(xy.max(axis=0) + [0.0, 30.0], (2, 1)))
    s = ControlSettings(y_bounds=(-100.0, 100.0))
    with pytest.warns(UserWarning, match=r"outside the workspace the model was built on"):
        msgs = check_reference(far, s, linear_pwa)
    assert len(msgs) == 1
    # Inside the sampled range: no warning.
    inside = Reference("in", np.array([0.0, 20.0]), np.tile(xy.mean(axis=0), (2, 1)))
    assert check_reference(inside, s, linear_pwa) == []


@pytest.mark.parametrize("kwargs, key", [
    ({"replan_steps": 5}, "control.replan_steps"),
    ({"feedback_dt": 0.03}, "control.feedback_dt"),
    ({"x_bounds": (3.0, -3.0)}, "control.x_bounds"),
    ({"settle_time": 20.0}, "control.duration"),
    ({"startup_time": 10.0}, "control.duration"),
])
def test_inconsistent_settings_name_the_key(kwargs, key):
    with pytest.raises(SettingsError) as info:
        ControlSettings(**kwargs)
    assert info.value.key == key


def test_cli_exit_codes(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["control", "--config", "tiny", "--task", "figure9",
                               "--store", str(tmp_path)])
    assert res.exit_code == 2
    assert "unknown task 'figure9'" in res.output
    res = runner.invoke(main, ["control", "--config", str(tmp_path / "none.toml"),
                               "--store", str(tmp_path)])
    assert res.exit_code == 2
    res = runner.invoke(main, ["control", "--config", "tiny", "--store", str(tmp_path / "empty"),
                               "--duration", "3"])
    assert res.exit_code == 2
    assert "pod is missing" in res.output and "softrom run --config tiny" in res.output
    assert not (tmp_path / "empty").exists()


def test_the_papers_figure8_needs_no_warning(recwarn):
    assert check_reference(make_task("figure8"), ControlSettings()) == []
    assert len(recwarn) == 0
