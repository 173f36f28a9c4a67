"""The nonlinear MPC on the hyper-reduced model: its plan model (rollouts, affine models
exact at the guess, Jacobians kept per plan step or shared by a few), the model on its
leading modes, the controller tracking a reachable target, its
registry entry, and bad settings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import softrom.pipeline
from softrom.core.hrom import element_set, reduced_model
from softrom.core.hrom_linear import step_jacobians
from softrom.fem import FEM
from softrom.pipeline.config import load_config
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controllers import CONTROLLERS, LoadedModel
from softrom.runtime.hrom import HROMPlant
from softrom.runtime.hrom_mpc import (
    HROMPlanModel,
    hrom_controller,
    leading_modes,
)
from softrom.runtime.plant import FEMPlant
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task

CONFIGS = Path(softrom.pipeline.__file__).parent / "configs"
WIDE = (-1e3, 1e3)


@pytest.fixture(scope="module")
def model():
    """The tiny robot's POD-Galerkin model (every element) on 6 modes of a short FEM run
    under random tensions, about its static equilibrium."""
    robot = load_config(CONFIGS / "tiny.toml").robot
    fem = FEM(robot, solver="direct")
    q_eq = fem.static_equilibrium()
    rng = np.random.default_rng(0)
    u = np.repeat(rng.uniform(0, 0.5, size=(12, fem.n_inputs)) * robot.input_upper, 15, axis=0)
    Q, _ = fem.simulate(u, q0=q_eq)
    U = np.linalg.svd((Q - q_eq).T, full_matrices=False)[0][:, :6]
    elements, _ = element_set(robot)
    return reduced_model(robot, U, q_eq, elements), robot


def _settings(robot, **kw) -> ControlSettings:
    base = ControlSettings(settle_time=0.5, duration=3.0, startup_time=1.0, noise_std=0.0,
                           x_bounds=WIDE, y_bounds=WIDE)
    return dataclasses.replace(base, **kw).for_robot(robot.input_upper)


def _target(hrom, u):
    """The end effector's x, y where the model rests under ``u`` held (reachable)."""
    q, v = np.zeros(hrom.n_modes), np.zeros(hrom.n_modes)
    for _ in range(600):
        q, v = hrom.step(q, v, u)
    assert np.abs(v).max() < 1e-3
    return hrom.outputs(q, v)[0][0, :2]


def test_rollouts_and_affine_models_are_the_models(model):
    hrom, robot = model
    s = _settings(robot)
    plan = HROMPlanModel(hrom, s)
    m, n, T = hrom.n_inputs, plan.n_state, s.horizon
    rng = np.random.default_rng(1)
    x0 = np.r_[rng.normal(scale=5.0, size=hrom.n_modes), rng.normal(scale=0.5,
                                                                    size=hrom.n_modes)]
    U = rng.uniform(0, 0.6, size=(T, m)) * robot.input_upper
    U[0, 0] = 2 * robot.input_upper[0]                # beyond the box: clipped
    X, idx = plan.rollout(x0, U, s.dt)
    # one step of the model at the plan's step h = control.dt per plan step, inputs clipped
    coarse = plan.rate(s.dt).model
    assert coarse.dt == s.dt
    Uc = np.clip(U, s.u_min, np.asarray(s.u_upper))
    q, v = x0[hrom.n_modes:], x0[:hrom.n_modes]
    for j in range(T):
        q, v = coarse.step(q, v, Uc[j])
        np.testing.assert_array_equal(X[j + 1], np.r_[v, q])
    dm = plan.rate(s.dt)
    A, B, d = dm.A[idx], dm.B[idx], dm.d[idx]
    assert A.shape == (T, n, n) and B.shape == (T, n, m) and d.shape == (T, n)
    # exact at the guess: the affine models put the rollout's states on themselves
    pred = np.einsum("tij,tj->ti", A, X[:-1]) + np.einsum("tij,tj->ti", B, Uc) + d
    np.testing.assert_allclose(pred, X[1:], rtol=0, atol=1e-9 * np.abs(X).max())
    J = step_jacobians(coarse, X[2, hrom.n_modes:], X[2, :hrom.n_modes], Uc[2])
    np.testing.assert_array_equal(A[2], J.A)
    assert plan.jacobian_evaluations == T
    # the same plan steps in a later call: no new Jacobian, and the shifted plan's rollout
    # repeats the states of the plan it shifts
    plan.start(2 * s.dt)
    X2, idx2 = plan.rollout(X[2], np.r_[Uc[2:], Uc[-1:], Uc[-1:]], s.dt)
    np.testing.assert_array_equal(X2[:T - 1], X[2:])
    dm.A[idx2]
    assert plan.jacobian_evaluations == T + 2


def test_jacobians_shared_by_every_k_plan_steps_keep_the_affine_models_exact(model):
    hrom, robot = model
    s = _settings(robot, hrom_jacobian_every=2)
    plan = HROMPlanModel(hrom, s)
    m, T, r = hrom.n_inputs, s.horizon, hrom.n_modes
    rng = np.random.default_rng(2)
    U = rng.uniform(0, 0.6, size=(T, m)) * robot.input_upper
    x0 = np.r_[rng.normal(size=r), rng.normal(scale=0.5, size=r)]
    X, idx = plan.rollout(x0, U, s.dt)
    dm = plan.rate(s.dt)
    A, B, d = dm.A[idx], dm.B[idx], dm.d[idx]
    # plan steps 0-1, 2-3 and 4 (times 0, 1 | 2, 3 | 4): one Jacobian each, at the first
    assert plan.jacobian_evaluations == 3
    coarse = dm.model
    for j in (0, 2, 4):
        J = step_jacobians(coarse, X[j, r:], X[j, :r], U[j])
        np.testing.assert_array_equal(A[j], J.A)
        np.testing.assert_array_equal(B[j], J.B)
    np.testing.assert_array_equal(A[1], A[0])
    np.testing.assert_array_equal(A[3], A[2])
    assert np.abs(A[1] - step_jacobians(coarse, X[1, r:], X[1, :r], U[1]).A).max() > 0
    pred = np.einsum("tij,tj->ti", A, X[:-1]) + np.einsum("tij,tj->ti", B, U) + d
    np.testing.assert_allclose(pred, X[1:], rtol=0, atol=1e-9 * np.abs(X).max())
    # a call from time 1 shares the Jacobians of the pairs (0, 1), (2, 3), (4, 5) the last
    # one evaluated: its plan steps 1 … 5 need none of their own
    plan.start(s.dt)
    _, idx2 = plan.rollout(X[1], np.r_[U[1:], U[-1:]], s.dt)
    A2 = dm.A[idx2]
    for j, same in enumerate((0, 2, 2, 4, 4)):
        np.testing.assert_array_equal(A2[j], A[same])
    assert plan.jacobian_evaluations == 3
    # from time 6 on, the pairs are new again
    plan.start(6 * s.dt)
    dm.A[plan.rollout(X[-1], U, s.dt)[1]]
    assert plan.jacobian_evaluations == 3 + 3


def test_leading_modes_is_the_galerkin_model_on_the_leading_basis_columns(model):
    hrom, robot = model
    fem = FEM(robot, solver="direct")
    q_eq = fem.static_equilibrium()
    rng = np.random.default_rng(0)
    u = np.repeat(rng.uniform(0, 0.5, size=(12, fem.n_inputs)) * robot.input_upper, 15, axis=0)
    Q, _ = fem.simulate(u, q0=q_eq)
    U = np.linalg.svd((Q - q_eq).T, full_matrices=False)[0][:, :4]
    elements, _ = element_set(robot)
    direct = reduced_model(robot, U, q_eq, elements)
    cut = leading_modes(hrom, 4)
    assert cut.n_modes == 4 and leading_modes(hrom, hrom.n_modes) is hrom
    # the fixed nodes' springs (1e12 mN/mm on basis rows at round-off) are round-off too:
    # they count against the tangent they add to
    stiffness = float(np.abs(direct.force_tangent(np.zeros(4))[1]).max())
    for name, value in direct.arrays().items():
        scale = stiffness if name == "spring" else (float(np.abs(value).max()) if value.size
                                                    else 0.0)
        np.testing.assert_allclose(getattr(cut, name), value, rtol=1e-12,
                                   atol=1e-12 * max(scale, 1e-300), err_msg=name)
    q, v = rng.normal(size=4), rng.normal(size=4)
    np.testing.assert_allclose(cut.step(q, v, u[3]), direct.step(q, v, u[3]), rtol=1e-10)
    s = _settings(robot, hrom_modes=4)
    assert HROMPlanModel(hrom, s).n_state == 8
    with pytest.raises(ValueError, match="modes must be >= 1"):
        leading_modes(hrom, 0)


def test_hrom_mpc_tracks_a_reachable_set_point_far_better_than_zero_input(model):
    hrom, robot = model
    u_star = robot.input_upper * np.array([0.35, 0.0, 0.15, 0.0])
    target = _target(hrom, u_star)
    s = _settings(robot)
    ref = make_task("setpoint", {"center_x": float(target[0]), "center_y": float(target[1])},
                    start=s.settle_time, track=s.track)
    plant = HROMPlant(hrom, np.zeros(hrom.n_modes), 0.0, 0)
    rest = plant.end_effector()[3:5]
    zero_rmse = float(np.linalg.norm(rest - target) / np.sqrt(2))
    assert zero_rmse > 1.0                            # mm: a target worth moving to
    controller = hrom_controller(HROMPlanModel(hrom, s), s, ref)
    run = run_closed_loop(plant, controller, s, ref)
    out = summarize(run)
    rmse = float(np.sqrt(out["mse_mm2"]))
    assert rmse < 0.05 * zero_rmse, (rmse, zero_rmse)
    assert out["fallbacks"] == 0 and out["calls"] == 26
    # a run after a reset is a new controller's run: nothing of the last one carries over
    again = run_closed_loop(plant, controller, s, ref)
    np.testing.assert_array_equal(again.u, run.u)


def test_warm_calls_take_at_most_hrom_warm_iterations(model):
    hrom, robot = model
    target = _target(hrom, robot.input_upper * np.array([0.35, 0.0, 0.15, 0.0]))
    runs = {}
    for warm in (0, 1):
        s = _settings(robot, duration=1.5, startup_time=0.5, hrom_warm_iterations=warm)
        ref = make_task("setpoint", {"center_x": float(target[0]),
                                     "center_y": float(target[1])},
                        start=s.settle_time, track=s.track)
        controller = hrom_controller(HROMPlanModel(hrom, s), s, ref)
        plant = HROMPlant(hrom, np.zeros(hrom.n_modes), 0.0, 0)
        runs[warm] = [c.scp_iterations for c in run_closed_loop(plant, controller, s,
                                                                ref).calls]
    # the first call is cold either way: the same iterations; the warm ones are cut to one
    assert runs[1][0] == runs[0][0] > 1
    assert max(runs[0][1:]) > 1 and max(runs[1][1:]) == 1 and len(runs[1]) == 11


def test_positions_only_the_filter_estimates_the_velocities(model):
    hrom, robot = model
    u_star = robot.input_upper * np.array([0.0, 0.3, 0.0, 0.2])
    target = _target(hrom, u_star)
    s = _settings(robot, noise_std=0.05)
    ref = make_task("setpoint", {"center_x": float(target[0]), "center_y": float(target[1])},
                    start=s.settle_time, track=s.track)
    plan = HROMPlanModel(hrom, s)
    loaded = LoadedModel(plan, "the model", hrom.n_inputs, s, positions_only=True,
                         parts={"n_measured": plan.C_y.shape[0] // 6})
    controller = CONTROLLERS["hrom"].make(loaded, ref)
    k = plan.C_y.shape[0] // 6
    assert controller.estimator.system.C.shape == (3 * k, plan.n_state)
    plant = HROMPlant(hrom, np.zeros(hrom.n_modes), s.noise_std, 0)
    zero_rmse = float(np.linalg.norm(plant.end_effector()[3:5] - target) / np.sqrt(2))

    class Positions:
        """The plant's measurement without the velocities, as a robot gives it."""

        def __getattr__(self, name):
            return getattr(plant, name)

        def measure(self):
            return plant.measure()[3 * k:]

    out = summarize(run_closed_loop(Positions(), controller, s, ref))
    assert np.sqrt(out["mse_mm2"]) < 0.1 * zero_rmse


def test_the_registry_entry_and_bad_settings(model):
    hrom, robot = model
    spec = CONTROLLERS["hrom"]
    assert spec.label == "HROM + SCP" and spec.model_stages == ("pod", "simulate", "ecsw")
    s = _settings(robot)
    with pytest.raises(ValueError, match=r"control\.feedback_dt = 0\.02 s: the hyper-reduced "
                                         r"model steps every 0\.01 s"):
        HROMPlanModel(hrom, dataclasses.replace(s, feedback_dt=0.02, dt=0.04))
    # the plans step at control.dt, a whole multiple of the feedback step (the settings')
    with pytest.raises(ValueError, match=r"dt = 0\.015 must be a whole multiple of feedback_dt"):
        dataclasses.replace(s, dt=0.015)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """The tiny config's hyper-reduced model (its ecsw stage and inputs)."""
    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    root = tmp_path_factory.mktemp("hrom") / "store"
    res = CliRunner().invoke(main, ["run", "ecsw", "--config", "tiny", "--store", str(root),
                                    "--quiet"])
    assert res.exit_code == 0, res.output
    return root


@pytest.mark.parametrize("realtime", [False, True])
def test_controller_for_drives_a_robot_with_hrom(store, realtime):
    from softrom.runtime import controller_for

    robot = load_config(CONFIGS / "tiny.toml").robot
    fem = FEM(robot)
    plant = FEMPlant(fem, robot.measured_nodes, robot.end_effector, 0.1, 0)
    for _ in range(100):                      # at rest when the user starts
        plant.step(np.zeros(fem.n_inputs))
    ctrl = controller_for(store, "tiny", "hrom", realtime=realtime)
    k = len(robot.measured_nodes)
    ctrl.reset()
    U, tips = [], []
    try:
        for step in range(150):
            u = ctrl.step(step * fem.dt, plant.measure()[3 * k:].reshape(k, 3))
            U.append(u)
            tips.append(plant.end_effector()[3:5])
            plant.step(u)
    finally:
        ctrl.close()
    U = np.array(U)
    assert np.all(np.isfinite(U)) and np.all(U >= ctrl.u_min) and np.all(U <= ctrl.u_max)
    assert ctrl.stats.rejected == 0 and ctrl.stats.replans >= 5
    assert np.ptp(np.array(tips), axis=0).max() > 1.0         # mm: it moved the robot
    assert np.max(U) > 50.0


def test_control_runs_hrom_on_the_tiny_robot(store):
    import json

    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    res = CliRunner().invoke(main, ["control", "--config", "tiny", "--store", str(store),
                                    "--controller", "hrom", "--duration", "2.5", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    assert out["controller"] == "hrom" and sorted(out["model"]) == ["ecsw", "pod", "simulate"]
    assert out["calls"] == 6 and out["fallbacks"] == 0 and out["mse_mm2"] < 50.0


def test_a_model_without_its_ecsw_artifact_is_a_load_error_naming_it(store):
    from softrom.runtime.loader import LoadError, resolve_ref

    keys = {k: v for k, v in resolve_ref(store, "tiny").items() if k != "ecsw"}
    s = load_config(CONFIGS / "tiny.toml").control_settings()
    with pytest.raises(LoadError, match="ecsw"):
        CONTROLLERS["hrom"].load(store, keys, s)
    # settings whose feedback step is not the model's: named, as a LoadError of the model
    bad = dataclasses.replace(s, feedback_dt=0.02, dt=0.04)
    with pytest.raises(LoadError, match=r"hyper-reduced model ecsw/[0-9a-f]{12}: "
                                        r"control\.feedback_dt = 0\.02 s"):
        CONTROLLERS["hrom"].load(store, "tiny", bad)
