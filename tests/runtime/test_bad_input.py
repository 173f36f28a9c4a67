"""Bad input: short references, unreachable targets, bad settings, CLI exit codes."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main
from softrom.runtime.experiment import check_box, check_reference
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
    # A box wide enough that the target is inside it: the workspace warning alone.
    s = ControlSettings(x_bounds=(-100.0, 100.0), y_bounds=(-100.0, 100.0))
    with pytest.warns(UserWarning, match=r"outside the workspace the model was built on"):
        msgs = check_reference(far, s, linear_pwa)
    assert len(msgs) == 1
    # Inside the sampled range: no warning.
    inside = Reference("in", np.array([0.0, 20.0]), np.tile(xy.mean(axis=0), (2, 1)))
    assert check_reference(inside, s, linear_pwa) == []


def test_a_target_outside_the_constraint_box_is_warned_in_one_line(tmp_path):
    # 200 mm above the box's top (y 21.5 mm) from 4.01 s to 6 s of the file, which starts
    # at the end of the settling (2 s).
    p = tmp_path / "far.csv"
    p.write_text("t,x,y\n0,0,0\n4,0,0\n4.01,0,221.5\n6,0,221.5\n6.01,0,0\n12,0,0\n")
    ref = make_task(f"csv:{p}")
    s = ControlSettings()
    with pytest.warns(UserWarning) as caught:
        msgs = check_reference(ref, s)
    assert msgs == [str(w.message) for w in caught] and len(msgs) == 1
    assert msgs[0].startswith(f"task {ref.name}: from t = 6.01 s the target leaves the "
                              "constraint box in y, by up to 200.0 mm (y = 221.5 mm; "
                              "control.y_bounds = [-18.5, 21.5] mm)")
    assert "\n" not in msgs[0]
    assert check_box(ref, s) == msgs
    # Below the box in x (35 mm wide) by more than 3.5 mm: the x bound is named; by less (a
    # target on the box's edge makes the constraint active), no warning; z free (unset
    # z_bounds) never warns.
    low = Reference("low", np.array([0.0, 12.0]), np.array([[-30.0, 0.0], [-30.0, 0.0]]))
    with pytest.warns(UserWarning, match=r"from t = 2.00 s the target leaves the constraint "
                                         r"box in x, by up to 7.0 mm \(x = -30.0 mm; "
                                         r"control.x_bounds = \[-23, 12\] mm\)"):
        assert len(check_box(low, s)) == 1
    edge = Reference("edge", np.array([0.0, 12.0]), np.array([[-26.4, 0.0], [-26.4, 0.0]]))
    assert check_box(edge, s) == []
    z = Reference("z", np.array([0.0, 12.0]), np.array([[0.0, 0.0, 500.0]] * 2),
                  ("x", "y", "z"))
    assert check_box(z, ControlSettings(track=("x", "y", "z"))) == []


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
