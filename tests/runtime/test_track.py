"""``[control] track``: the controllers, the QP, the metrics and the checks in x, y, z or one
coordinate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from softrom.core.riccati import observer_gain
from softrom.runtime.closed_loop import Run, run_closed_loop, tracking_error
from softrom.runtime.controller import rompc_controller
from softrom.runtime.experiment import build_controller, check_reachable, check_reference
from softrom.runtime.plant import ModelPlant
from softrom.runtime.scp import TrackingQP
from softrom.runtime.settings import ControlSettings, SettingsError
from softrom.runtime.tasks import Reference, TaskError, make_task
from softrom.store import Store

LIMITS = [6000.0] * 4
XYZ = ("x", "y", "z")


@pytest.mark.parametrize("kwargs, key", [
    ({"track": ("y", "x")}, "control.track"),
    ({"track": ("x", "x")}, "control.track"),
    ({"track": ()}, "control.track"),
    ({"track": ("x", "w")}, "control.track"),
    ({"z_bounds": (5.0, -5.0)}, "control.z_bounds"),
])
def test_bad_track_settings_name_the_key(kwargs, key):
    with pytest.raises(SettingsError) as info:
        ControlSettings(**kwargs)
    assert info.value.key == key


def test_box_of_the_tracked_coordinates():
    s = ControlSettings()
    assert s.track == ("x", "y")
    np.testing.assert_array_equal(s.axes, [0, 1])
    np.testing.assert_array_equal(s.box[0], [-23.0, -18.5])
    np.testing.assert_array_equal(s.box[1], [12.0, 21.5])
    # An unset z range leaves z free; a set one bounds it; y alone keeps y's bounds.
    lo, hi = ControlSettings(track=XYZ).box
    assert lo[2] == -np.inf and hi[2] == np.inf
    t = ControlSettings.from_table({"track": ["x", "z"], "z_bounds": [100, 130]})
    assert t.track == ("x", "z") and t.z_bounds == (100.0, 130.0)
    np.testing.assert_array_equal(t.axes, [0, 2])
    np.testing.assert_array_equal(np.stack(t.box), [[-23.0, 100.0], [12.0, 130.0]])
    np.testing.assert_array_equal(np.stack(ControlSettings(track=("y",)).box), [[-18.5], [21.5]])


def test_three_output_qp_is_the_least_squares_solution_and_bounds_each_output():
    # A 3-state integrator chain with every state an output: the unconstrained QP is the
    # dense least-squares minimiser over all three outputs.
    n, m, T = 3, 2, 4
    A = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.9]])
    B = np.array([[0.0, 0.01], [0.1, 0.0], [0.05, 0.1]])
    C_p = np.eye(3)
    kw = dict(q_weight=10.0, r_weight=0.1, u_min=-1e3, u_max=1e3, slack_penalty=1e3,
              eps=1e-9, max_iter=20000)
    qp = TrackingQP(n, m, T, C_p, np.zeros(3), p_lo=np.full(3, -1e6), p_hi=np.full(3, 1e6),
                    **kw)
    x0 = np.array([0.3, -0.2, 0.1])
    target = np.c_[np.linspace(0, 1, T + 1), np.zeros(T + 1), np.linspace(0, -0.5, T + 1)]
    As, Bs, ds = np.repeat(A[None], T, 0), np.repeat(B[None], T, 0), np.zeros((T, n))
    res = qp.solve(x0, As, Bs, ds, target)
    rows, rhs = [], []
    for j in range(1, T + 1):
        Gj = np.zeros((n, T * m))
        for k in range(j):
            Gj[:, k * m:(k + 1) * m] = np.linalg.matrix_power(A, j - 1 - k) @ B
        rows.append(np.sqrt(10.0) * Gj)
        rhs.append(np.sqrt(10.0) * (target[j] - np.linalg.matrix_power(A, j) @ x0))
    rows.append(np.sqrt(0.1) * np.eye(T * m))
    rhs.append(np.zeros(T * m))
    u_ls = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    assert res.ok and res.slack.shape == (T, 3)
    np.testing.assert_allclose(res.u.ravel(), u_ls, rtol=1e-5, atol=1e-6)
    # A lower bound on the third output only: the plan keeps above it, the others free.
    bounded = TrackingQP(n, m, T, C_p, np.zeros(3), p_lo=np.array([-1e6, -1e6, -0.1]),
                         p_hi=np.full(3, 1e6), **kw).solve(x0, As, Bs, ds, target)
    assert res.X[1:, 2].min() < -0.3          # free, the plan goes below -0.1 ...
    assert bounded.ok and bounded.X[1:, 2].min() > -0.1 - 1e-6   # ... bounded, it does not
    assert np.abs(bounded.slack).max() < 1e-6


def test_qp_refuses_outputs_and_bounds_of_different_sizes():
    with pytest.raises(ValueError, match="C_p has 3 rows"):
        TrackingQP(3, 1, 2, np.eye(3), np.zeros(3), q_weight=1.0, r_weight=1.0, u_min=0.0,
                   u_max=1.0, p_lo=np.zeros(2), p_hi=np.ones(2), slack_penalty=1.0)


def _still_run(track, z_bounds=None):
    """The end effector at (1, 2, 5) mm the whole time against a target (1, 2, 3) mm."""
    s = ControlSettings(settle_time=0.0, duration=1.0, track=track, z_bounds=z_bounds)
    t = np.arange(101) * 0.01
    z = np.tile([0.0, 0.0, 0.0, 1.0, 2.0, 5.0], (t.size, 1))
    target = np.tile(np.array([1.0, 2.0, 3.0])[s.axes], (t.size, 1))
    return Run("test", t, z, z, np.zeros((t.size, 1)), target, [], [], 1.0, s)


def test_metrics_are_over_the_tracked_coordinates():
    assert tracking_error(_still_run(("x", "y")))["mse_mm2"] == 0.0
    err = tracking_error(_still_run(XYZ))
    assert err["mse_mm2"] == pytest.approx(4.0) and err["max_violation_mm"] == 0.0
    # z bounded to [0, 4]: the target (3) is inside, the end effector 1 mm above.
    err = tracking_error(_still_run(XYZ, z_bounds=(0.0, 4.0)))
    assert err["mse_mm2"] == pytest.approx(4.0)
    assert err["max_violation_mm"] == pytest.approx(1.0) and err["violation_fraction"] == 1.0
    # Only z, target clipped to [0, 2.5]: (5 - 2.5)^2.
    err = tracking_error(_still_run(("z",), z_bounds=(0.0, 2.5)))
    assert err["mse_mm2"] == pytest.approx(6.25) and err["max_violation_mm"] == pytest.approx(2.5)


def test_the_start_up_is_left_out_of_the_metrics():
    # 3 mm off during the first 0.2 s of tracking, on target afterwards.
    run = _still_run(("x", "y"))
    run.z[:20, 3] += 3.0
    assert tracking_error(run)["mse_mm2"] == pytest.approx(9.0 * 20 / 100)
    run.settings = dataclasses.replace(run.settings, startup_time=0.2)
    err = tracking_error(run)
    assert err["mse_mm2"] == 0.0 and err["samples"] == 80


def _rompc_gain(m):
    Qz = np.zeros((6, 6))
    Qz[3, 3] = Qz[4, 4] = 100.0
    return observer_gain(m.rate(0.01).A[0], m.C_y, m.C_z.T @ Qz @ m.C_z, 1e-3 * np.eye(30))


@pytest.fixture(scope="module")
def raised_setpoint(rompc_model):
    """Where the tip of the paper's ROM settles under (3000, 0, 3000, 0) mN: cables A and C
    pull it up (z + 9.4 mm) and nearly cancel in x and y."""
    dm = rompc_model.rate(0.01)
    u = np.array([3000.0, 0.0, 3000.0, 0.0])
    x_ss = np.linalg.solve(np.eye(42) - dm.A[0], dm.B[0] @ u + dm.d[0])
    return rompc_model.output(x_ss)[3:6]


def _hold(model, target, track):
    s = ControlSettings(noise_std=0.1, settle_time=0.5, duration=4.0,
                        track=track).for_robot(LIMITS)
    table = {"center_x": target[0], "center_y": target[1], "center_z": target[2]}
    ref = make_task("setpoint", table, start=0.5, track=track)
    ctrl = rompc_controller(model, s, ref, _rompc_gain(model))
    run = run_closed_loop(ModelPlant(model, 0.01, s.noise_std, 0), ctrl, s, ref)
    assert run.target.shape == (run.t.size, len(track))
    assert all(p.position.shape == (s.horizon + 1, len(track)) for p in run.plans)
    assert ctrl.scp.qp.k == len(track)
    return run.z[-1, 3:6] - target


def test_tracking_z_reaches_a_raised_setpoint_that_x_y_alone_miss(rompc_model, raised_setpoint):
    rest = rompc_model.output(np.zeros(42))[3:6]
    rise = raised_setpoint[2] - rest[2]
    assert rise > 9.0
    xyz = _hold(rompc_model, raised_setpoint, XYZ)
    assert np.all(np.abs(xyz) < 0.2), xyz
    # The same set-point tracked in x and y only: both met, z left far below (the cheapest
    # inputs for x, y do not raise the tip).
    xy = _hold(rompc_model, raised_setpoint, ("x", "y"))
    assert np.all(np.abs(xy[:2]) < 0.1) and xy[2] < -0.5 * rise, xy


def test_tracking_y_alone_leaves_x_free(rompc_model, raised_setpoint):
    err = _hold(rompc_model, raised_setpoint, ("y",))
    assert abs(err[1]) < 0.05 and abs(err[0]) > 0.5, err


def test_inputs_fewer_than_moving_coordinates_are_refused():
    figure8 = make_task("figure8")
    s = ControlSettings()
    with pytest.raises(TaskError, match=r"the finger has 1 input but control.track = \['x', "
                                        r"'y'\] asks it to follow 2 coordinates \(x, y\).*"
                                        r"control.track = \['y'\]"):
        check_reachable(figure8, s, 1, "the finger")
    assert check_reachable(figure8, s, 2) == []
    assert check_reachable(figure8, s, 4) == []
    only_y = ControlSettings(track=("y",))
    assert check_reachable(make_task("figure8", track=("y",)), only_y, 1) == []
    # Three coordinates need three inputs.
    xyz = ControlSettings(track=XYZ)
    moving = make_task("circle", {"center_z": 120.0, "radius": 5.0}, track=XYZ)
    with pytest.raises(TaskError, match=r"has 2 inputs .* 3 coordinates \(x, y, z\)"):
        check_reachable(moving, xyz, 2)
    # A set-point may lie on the reachable set: a warning, not an error.
    with pytest.warns(UserWarning, match=r"has 1 input for 2 tracked coordinates"):
        assert len(check_reachable(make_task("setpoint"), s, 1)) == 1


def test_reference_of_other_coordinates_than_the_tracked_ones_is_refused():
    xy = make_task("figure8")
    with pytest.raises(TaskError, match=r"gives x, y but control.track = \['x', 'y', 'z'\]"):
        check_reference(xy, ControlSettings(track=XYZ))
    with pytest.raises(TaskError, match=r"3 coordinates x, y, z need values of shape"):
        Reference("bad", np.array([0.0, 1.0]), np.zeros((2, 2)), XYZ)


def test_the_workspace_check_compares_the_tracked_coordinates(linear_pwa):
    p = linear_pwa.output(linear_pwa.points)[:, 3:6]
    s = ControlSettings(track=XYZ)
    top = float(p[:, 2].max() + 0.5 * np.ptp(p[:, 2]))
    centre = p.mean(axis=0)
    above = make_task("setpoint", {"center_x": centre[0], "center_y": centre[1],
                                   "center_z": top}, track=XYZ)
    with pytest.warns(UserWarning, match=r"outside the workspace the model was built on "
                                         r"\(x .*, y .*, z "):
        assert len(check_reference(above, s, linear_pwa)) == 1
    # x, y of the same target lie inside: tracking them alone does not warn.
    flat = make_task("setpoint", {"center_x": centre[0], "center_y": centre[1]})
    assert check_reference(flat, ControlSettings(), linear_pwa) == []


def test_every_stored_model_builds_a_controller_of_three_coordinates(tmp_path, linear_pwa,
                                                                       publish_model):
    store = Store(tmp_path / "store")
    publish_model(store, linear_pwa)
    z = float(linear_pwa.output(linear_pwa.points)[:, 5].mean())
    s = ControlSettings(track=XYZ).for_robot(LIMITS)
    ref = make_task("figure8", {"center_z": z}, track=XYZ)
    for kind in ("tpwl", "rompc"):
        ctrl = build_controller(kind, store, "toy", s, ref)
        assert ctrl.scp.qp.k == 3
        np.testing.assert_array_equal(ctrl.scp.rows, [3, 4, 5])
        np.testing.assert_array_equal(ctrl.scp.C_p, linear_pwa.C_z[3:6])
    # The task made for x, y does not run on settings that track x, y, z.
    with pytest.raises(TaskError, match="control.track"):
        build_controller("tpwl", store, "toy", s, make_task("figure8"))
