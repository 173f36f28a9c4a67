"""Reference tasks and their bad input."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.runtime.tasks import TASK_TABLE, TaskError, make_task


def test_figure8_is_the_papers():
    ref = make_task("figure8", start=2.0)
    # The paper samples theta = linspace(0, 2 pi, 1000) over t = 2.00 .. 11.99.
    t = 2.0 + 0.01 * np.arange(1000)
    th = np.linspace(0, 2 * np.pi, 1000)
    np.testing.assert_allclose(ref(t), np.c_[-20 * np.sin(th) - 5.5, 10 * np.sin(2 * th) + 1.5],
                               atol=1e-3)
    np.testing.assert_allclose(ref(0.0), [-5.5, 1.5])  # held before the start


def test_circle_and_setpoint_use_the_task_table():
    table = {"center_x": 1.0, "center_y": -2.0, "amplitude_x": 3.0, "amplitude_y": 4.0,
             "period": 5.0}
    c = make_task("circle", table, start=0.0, sample_dt=None)
    np.testing.assert_allclose(c(0.0), [1.0, -2.0])
    np.testing.assert_allclose(c(2.5), [1.0, 6.0], atol=1e-6)
    np.testing.assert_allclose(make_task("setpoint", table)(7.0), [1.0, -2.0])


def test_csv_task(tmp_path):
    p = tmp_path / "ref.csv"
    p.write_text("t,x,y\n0,0,0\n1,10,-10\n")
    ref = make_task(f"csv:{p}", start=2.0)
    np.testing.assert_allclose(ref(2.5), [5.0, -5.0])
    np.testing.assert_allclose(ref(10.0), [10.0, -10.0])


@pytest.mark.parametrize("text, message", [
    ("time,x,y\n0,0,0\n1,1,1\n", r"line 1: column 1 is 'time'; columns are t, x, y, z"),
    ("t,x\n0,0\n1,1\n", r"line 1: no column y; tracking x, y \(control.track\) needs "
                        r"the header 't,x,y', got 't,x'"),
    ("t,x,y,x\n0,0,0,0\n1,1,1,1\n", r"line 1: column 'x' appears twice"),
    ("t,x,y\n0,0\n", r"line 2: 2 values, the header has 3 columns"),
    ("t,x,y\n0,0,0\n1,a,1\n", r"line 3, column x: not a number: 'a'"),
    ("t,x,y\n0,0,0\n1,1,nan\n", r"line 3, column y: not a finite number: 'nan'"),
    ("t,x,y\n0,0,0\n0,1,1\n", r"line 3, column t: t must increase \(0 then 0\)"),
    ("t,x,y\n0,0,0\n", r"needs at least 2 samples"),
    # Comment and blank lines count in the line numbers the messages give.
    ("# a path\nt,x,y\n\n0,0,0\n2,1,1\n1,2,2\n", r"line 6, column t: t must increase "
                                                r"\(2 then 1\)"),
])
def test_bad_csv_is_named(tmp_path, text, message):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(TaskError, match=message) as info:
        make_task(f"csv:{p}")
    assert str(p) in str(info.value)


def test_csv_columns_follow_the_tracked_coordinates(tmp_path):
    p = tmp_path / "ref.csv"
    # Any column order; columns of untracked coordinates are read past.
    p.write_text("z,t,y,x\n-10,0,1,2\n-20,1,3,4\n")
    ref = make_task(f"csv:{p}", start=2.0, track=("x", "y", "z"))
    assert ref.coords == ("x", "y", "z") and ref.values.shape == (2, 3)
    np.testing.assert_allclose(ref(2.5), [3.0, 2.0, -15.0])
    only_y = make_task(f"csv:{p}", start=2.0, track=("y",))
    assert only_y.values.shape == (2, 1)
    np.testing.assert_allclose(only_y(3.0), [3.0])
    # The same file lacks nothing for x, y; a 2-column file lacks z for x, y, z.
    flat = tmp_path / "flat.csv"
    flat.write_text("t,x,y\n0,0,0\n1,1,1\n")
    with pytest.raises(TaskError, match=r"flat.csv, line 1: no column z; tracking x, y, z"):
        make_task(f"csv:{flat}", track=("x", "y", "z"))


def test_circle_of_a_radius_in_a_plane_of_three_coordinates():
    # The Trunk's task: a circle of radius 20 mm about the axis, in the plane z = -10 mm.
    table = {"name": "circle", "plane": "xy", "center_x": 0.0, "center_y": 0.0,
             "center_z": -10.0, "radius": 20.0, "period": 8.0}
    ref = make_task("circle", table, start=1.0, sample_dt=None, track=("x", "y", "z"))
    assert ref.coords == ("x", "y", "z") and ref.values.shape[1] == 3
    np.testing.assert_allclose(ref.values[:, 2], -10.0)
    np.testing.assert_allclose(np.hypot(ref.values[:, 0], ref.values[:, 1]), 20.0, rtol=1e-12)
    np.testing.assert_allclose(ref(1.0), [0.0, -20.0, -10.0], atol=1e-12)   # lowest point
    np.testing.assert_allclose(ref(3.0), [-20.0, 0.0, -10.0], atol=1e-9)    # a quarter on
    # The same circle in the x-z plane holds y at its centre.
    xz = make_task("circle", {**table, "plane": "xz"}, start=1.0, sample_dt=None,
                   track=("x", "y", "z"))
    np.testing.assert_allclose(xz(3.0), [-20.0, 0.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(xz(5.0), [0.0, 0.0, 10.0], atol=1e-9)


def test_one_tracked_coordinate_keeps_that_column_of_the_shape():
    both = make_task("figure8", start=2.0)
    only_y = make_task("figure8", start=2.0, track=("y",))
    assert only_y.values.shape == (both.t.size, 1) and only_y.coords == ("y",)
    np.testing.assert_array_equal(only_y.values[:, 0], both.values[:, 1])
    t = np.linspace(0, 14, 71)
    np.testing.assert_array_equal(only_y(t)[:, 0], both(t)[:, 1])


def test_tracking_z_needs_its_centre():
    with pytest.raises(TaskError, match=r"task.center_z: unset, but control.track = "
                                        r"\['x', 'y', 'z'\] tracks z"):
        make_task("figure8", track=("x", "y", "z"))
    # Not tracked, not needed: x, y of a figure in the x-z plane hold y at its centre.
    ref = make_task("figure8", {"plane": "xz", "amplitude_z": 4.0}, sample_dt=None)
    np.testing.assert_allclose(ref.values[:, 1], 1.5)
    with pytest.raises(TaskError, match=r"control.track: expected some of x, y, z"):
        make_task("figure8", track=("x", "w"))


def test_unknown_task():
    with pytest.raises(TaskError, match="unknown task 'figure9'; known: figure8"):
        make_task("figure9")
    with pytest.raises(TaskError, match="no such file"):
        make_task("csv:/nonexistent/ref.csv")


def test_setpoint_holds_the_centre_of_a_task_table():
    # A [task] table as the config gives it: every key, the centre changed.
    table = {k: f.default for k, f in TASK_TABLE.items() if not f.optional}
    table.update(name="setpoint", center_x=3.0, center_y=-4.0, csv=None)
    ref = make_task("setpoint", table, start=2.0)
    assert ref.name == "setpoint"
    t = np.r_[0.0, np.linspace(2.0, 2.0 + table["period"], 57), 30.0]
    np.testing.assert_array_equal(ref(t), np.tile([3.0, -4.0], (t.size, 1)))
    np.testing.assert_array_equal(ref.values, np.tile([3.0, -4.0], (ref.t.size, 1)))
    assert ref.t[0] == 2.0
