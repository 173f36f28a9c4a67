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
    ("time,x,y\n0,0,0\n1,1,1\n", r"line 1: expected the header 't,x,y'"),
    ("t,x,y\n0,0\n", r"line 2: expected 3 columns"),
    ("t,x,y\n0,0,0\n1,a,1\n", r"line 3: not a number"),
    ("t,x,y\n0,0,0\n0,1,1\n", r"line 3: t must increase"),
    ("t,x,y\n0,0,0\n", r"needs at least 2 samples"),
])
def test_bad_csv_is_named(tmp_path, text, message):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(TaskError, match=message):
        make_task(f"csv:{p}")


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
    np.testing.assert_array_equal(ref.xy, np.tile([3.0, -4.0], (ref.t.size, 1)))
    assert ref.t[0] == 2.0
