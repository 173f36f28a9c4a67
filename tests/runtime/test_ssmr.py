"""The SSMR controller on an exact SSM plant: the plan, the delays, the limits."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.core.ssm import SSMModel, monomial_exponents
from softrom.runtime.closed_loop import run_closed_loop, tracking_error
from softrom.runtime.scp import TrackingQP
from softrom.runtime.settings import ControlSettings
from softrom.runtime.ssmr import SSMRController
from softrom.runtime.tasks import make_task

EE_EQ = np.array([-5.0, 1.0, 100.0])


def oscillator_ssm() -> SSMModel:
    """A linear one-mode SSM (r = 2, no delays) whose chart is exact: the tip is y = V x.

    The tracked rows of V (x, y) are well conditioned: a nearly singular map would need
    huge states for a small tip motion, and no short-horizon MPC holds such a plant.
    """
    rng = np.random.default_rng(3)
    A = np.array([[-2.0, 12.0], [-12.0, -2.0]])
    B = rng.standard_normal((2, 2)) * 0.5
    V, _ = np.linalg.qr(np.array([[1.0, 0.3], [0.2, 1.0], [0.5, -0.4]]))
    return SSMModel(V=V, W=V.copy(), R=A, B=B, exponents=monomial_exponents(2, 1),
                    y_eq=np.zeros(3), delays=0, n_out=3, dt=0.01, state_bound=1e6)


def reachable_setpoint(model: SSMModel) -> tuple[np.ndarray, dict]:
    """The (x, y) the tip settles at under the admissible input (1000, 1200) mN, and the
    [task] table of a set-point there."""
    x_ss = -np.linalg.solve(model.R, model.B @ np.array([1000.0, 1200.0]))
    target = (model.output(x_ss) + EE_EQ)[:2]
    return target, {"name": "setpoint", "center_x": target[0], "center_y": target[1],
                    "amplitude_x": 0.0, "amplitude_y": 0.0, "period": 10.0}


class SSMPlant:
    """The model itself as the plant: measures the newest tip sample of the manifold."""

    dt = 0.01

    def __init__(self, model: SSMModel) -> None:
        self.model = model

    def reset(self) -> None:
        self.x = np.zeros(2)

    def step(self, u: np.ndarray) -> None:
        self.x = self.model.rollout(self.x, np.asarray(u)[None], self.dt)[-1]

    def measure(self) -> np.ndarray:
        return self.model.output(self.x) + EE_EQ

    def end_effector(self) -> np.ndarray:
        return np.r_[np.zeros(3), self.model.output(self.x) + EE_EQ]


def test_per_knot_output_equals_the_fixed_output_when_it_is_constant():
    rng = np.random.default_rng(0)
    n, m, T = 4, 2, 6
    C, c = rng.standard_normal((2, n)), rng.standard_normal(2)
    A = np.repeat((np.eye(n) + 0.01 * rng.standard_normal((n, n)))[None], T, 0)
    B = rng.standard_normal((T, n, m))
    d = rng.standard_normal((T, n))
    kw = dict(q_weight=100.0, r_weight=1e-5, u_min=0.0, u_max=10.0,
              p_lo=np.array([-50.0, -50.0]), p_hi=np.array([50.0, 50.0]), slack_penalty=1e4)
    target = rng.standard_normal((T + 1, 2))
    fixed = TrackingQP(n, m, T, C, c, **kw).solve(np.ones(n), A, B, d, target)
    knots = TrackingQP(n, m, T, np.zeros((2, n)), np.zeros(2), **kw).solve(
        np.ones(n), A, B, d, target,
        output=(np.repeat(C[None], T, 0), np.repeat(c[None], T, 0)))
    assert fixed.ok and knots.ok
    np.testing.assert_allclose(knots.u, fixed.u, atol=1e-6)


@pytest.mark.parametrize("limits", [(6000.0, 6000.0), (6000.0, 1500.0)])
def test_ssmr_tracks_a_setpoint_within_the_input_limits(limits):
    # (The chart of a delay window is exact only on the manifold; with no delays the plant's
    # tip is the observable itself.)
    model = oscillator_ssm()
    target, table = reachable_setpoint(model)
    assert np.linalg.norm(target - EE_EQ[:2]) > 1.0
    s = ControlSettings(noise_std=0.0, settle_time=0.2, duration=3.0, startup_time=1.0,
                        x_bounds=(-60.0, 60.0), y_bounds=(-60.0, 60.0)).for_robot(limits)
    ctrl = SSMRController(model, s, make_task("setpoint", table, start=0.2), np.arange(3),
                          EE_EQ)
    run = run_closed_loop(SSMPlant(model), ctrl, s, make_task("setpoint", table, start=0.2))
    err = tracking_error(run)
    # one plan every ssmr_dt = 0.02 s from the settle time to the last sample (t = 3 s)
    assert len(ctrl.calls) == int(round((3.0 - 0.2) / 0.02)) + 1
    assert not any(c.fallback for c in ctrl.calls)
    final = run.z[-1, 3:5]
    # Within 1 % of the 34 mm move (the input weight keeps it a little short), and held
    # there from 1 s after the start (the metrics' window).
    assert np.linalg.norm(final - target) < 0.01 * np.linalg.norm(target - EE_EQ[:2])
    assert np.all(run.u >= -1e-9) and np.all(run.u <= np.asarray(limits) + 1e-9)
    assert err["mse_mm2"] < 0.1


class ShiftedSSMPlant(SSMPlant):
    """The model's flow, its tip shifted by a constant: an equilibrium the model misses."""

    shift = np.array([0.8, -0.6, 0.0])

    def measure(self) -> np.ndarray:
        return super().measure() + self.shift

    def end_effector(self) -> np.ndarray:
        return super().end_effector() + np.r_[np.zeros(3), self.shift]


def test_the_estimated_offset_makes_tracking_offset_free():
    model = oscillator_ssm()
    target, table = reachable_setpoint(model)
    ref = make_task("setpoint", table, start=0.2)

    def final_error(offset_std: float) -> tuple[float, SSMRController]:
        s = ControlSettings(noise_std=0.0, settle_time=0.2, duration=3.0,
                            x_bounds=(-60.0, 60.0), y_bounds=(-60.0, 60.0), r_weight=1e-9,
                            ssmr_disturbance_std=offset_std).for_robot((6000.0, 6000.0))
        ctrl = SSMRController(model, s, ref, np.arange(3), EE_EQ)
        run = run_closed_loop(ShiftedSSMPlant(model), ctrl, s, ref)
        return float(np.linalg.norm(run.z[-1, 3:5] - target)), ctrl

    biased, plain = final_error(0.0)
    free, ctrl = final_error(0.05)
    assert np.all(plain.offset == 0.0)
    assert biased > 0.3                           # the shift (1 mm in x, y) stays in part
    assert free < 0.01 * biased                   # the offset state removes it
    # It estimates the shift in the tracked coordinates (x, y) only.
    np.testing.assert_allclose(ctrl.offset, [0.8, -0.6, 0.0], atol=0.02)


def test_ssmr_never_exceeds_a_binding_input_limit():
    model = oscillator_ssm()
    target, table = reachable_setpoint(model)
    ref = make_task("setpoint", table, start=0.2)

    def peak(limit: float) -> float:
        s = ControlSettings(noise_std=0.0, settle_time=0.2, duration=2.0,
                            x_bounds=(-60.0, 60.0), y_bounds=(-60.0, 60.0)
                            ).for_robot((6000.0, limit))
        run = run_closed_loop(SSMPlant(model), SSMRController(model, s, ref, np.arange(3),
                                                              EE_EQ), s, ref)
        return float(run.u[:, 1].max())

    free = peak(6000.0)
    limit = 0.5 * free
    limited = peak(limit)
    # Half of what it would use: the input rides its limit and never exceeds it.
    assert limited <= limit + 1e-9 and limited > limit - 1e-6


def test_a_target_beyond_the_data_is_warned_about():
    from softrom.runtime.experiment import check_data_range

    s = ControlSettings(settle_time=2.0, duration=12.0)
    figure8 = make_task("figure8")                       # x in [-25.5, 14.5] mm, clipped
    inside = np.array([[-30.0, -12.0, 90.0], [15.0, 15.0, 91.0]])
    assert check_data_range(figure8, s, inside, "the data") == []
    narrow = np.array([[-10.0, -12.0, 90.0], [15.0, 15.0, 91.0]])
    with pytest.warns(UserWarning, match=r"outside the data \(x -10.0..15.0, y -12.0..15.0 mm\)"):
        assert len(check_data_range(figure8, s, narrow, "the data")) == 1
    # Tracking y alone: x leaving the data does not matter, y within it does not warn.
    only_y = ControlSettings(settle_time=2.0, duration=12.0, track=("y",))
    assert check_data_range(make_task("figure8", track=("y",)), only_y, narrow, "d") == []
    # Tracking z too: a z target beyond the data's z warns, naming z.
    xyz = ControlSettings(settle_time=2.0, duration=12.0, track=("x", "y", "z"))
    high = make_task("setpoint", {"center_z": 120.0}, track=("x", "y", "z"))
    with pytest.warns(UserWarning, match=r"target \(-5.5, 1.5, 120.0\) mm lies outside the "
                                         r"data \(x -30.0..15.0, y -12.0..15.0, z 90.0..91.0"):
        assert len(check_data_range(high, xyz, inside, "the data")) == 1


class NoisySSMPlant(SSMPlant):
    """The exact plant with seeded measurement noise (mm)."""

    def __init__(self, model: SSMModel, std: float) -> None:
        super().__init__(model)
        self.std = std

    def reset(self) -> None:
        super().reset()
        self.rng = np.random.default_rng(11)

    def measure(self) -> np.ndarray:
        return super().measure() + self.rng.normal(0.0, self.std, 3)


def test_the_ekf_filters_measurement_noise_better_than_the_chart():
    model = oscillator_ssm()
    target, table = reachable_setpoint(model)
    ref = make_task("setpoint", table, start=0.2)
    mse = {}
    for observer in ("chart", "ekf"):
        s = ControlSettings(noise_std=0.3, settle_time=0.2, duration=3.0,
                            x_bounds=(-60.0, 60.0), y_bounds=(-60.0, 60.0),
                            ssmr_observer=observer).for_robot((6000.0, 6000.0))
        run = run_closed_loop(NoisySSMPlant(model, 0.3),
                              SSMRController(model, s, ref, np.arange(3), EE_EQ), s, ref)
        # the last second, once at the set-point: what the noise leaves
        mse[observer] = float(np.mean(np.sum((run.z[-100:, 3:5] - target) ** 2, axis=1)))
    assert mse["ekf"] < 0.8 * mse["chart"], mse      # measured: 0.19 against 0.28 mm²


def test_the_general_path_agrees_with_the_linear_fast_path():
    """An order-3 model whose nonlinear coefficients are zero is the linear model: the
    per-knot linearisation and ZOH give the inputs the precomputed ones give."""
    lin = oscillator_ssm()
    exps = monomial_exponents(2, 3)
    p = exps.shape[0]
    cubic = SSMModel(V=lin.V, W=np.c_[lin.W, np.zeros((3, p - 2))],
                     R=np.c_[lin.R, np.zeros((2, p - 2))], B=lin.B, exponents=exps,
                     y_eq=lin.y_eq, delays=0, n_out=3, dt=0.01, state_bound=1e6)
    ref = make_task("figure8", start=0.2)
    s = ControlSettings(noise_std=0.1, settle_time=0.2, duration=1.5,
                        x_bounds=(-60.0, 60.0), y_bounds=(-60.0, 60.0)).for_robot((6e3, 6e3))
    runs = [run_closed_loop(NoisySSMPlant(m, 0.1), SSMRController(m, s, ref, np.arange(3),
                                                                  EE_EQ), s, ref)
            for m in (lin, cubic)]
    assert SSMRController(lin, s, ref, np.arange(3), EE_EQ)._linear
    assert not SSMRController(cubic, s, ref, np.arange(3), EE_EQ)._linear
    np.testing.assert_allclose(runs[1].u, runs[0].u, atol=1e-6 * 6e3)


@pytest.mark.parametrize("track", [("x", "y", "z"), ("y",)])
def test_ssmr_tracks_the_chosen_coordinates(track):
    model = oscillator_ssm()
    x_ss = -np.linalg.solve(model.R, model.B @ np.array([1000.0, 1200.0]))
    target = model.output(x_ss) + EE_EQ
    table = {"center_x": target[0], "center_y": target[1], "center_z": target[2]}
    s = ControlSettings(noise_std=0.0, settle_time=0.2, duration=3.0, x_bounds=(-60.0, 60.0),
                        y_bounds=(-60.0, 60.0), track=track).for_robot((6000.0, 6000.0))
    ref = make_task("setpoint", table, start=0.2, track=track)
    ctrl = SSMRController(model, s, ref, np.arange(3), EE_EQ)
    run = run_closed_loop(SSMPlant(model), ctrl, s, ref)
    axes = s.axes
    assert ctrl.qp.k == len(track) and run.plans[-1].position.shape == (s.ssmr_horizon + 1,
                                                                        len(track))
    err = run.z[-1, 3:6] - target
    start = np.linalg.norm((EE_EQ - target)[axes])
    assert np.linalg.norm(err[axes]) < 0.05 * start, err
    if track == ("y",):
        # One tracked coordinate, two inputs: the plan reaches y with the cheapest inputs,
        # not at the set-point's x.
        assert abs(err[0]) > 0.1 * abs(EE_EQ[0] - target[0]), err
