"""Closed loop, metrics, stored runs; the ROMPC baseline on the paper's ROM and on the FEM."""

from __future__ import annotations

import json

import numpy as np
import pytest
from softrom.core.riccati import observer_gain
from softrom.runtime.closed_loop import (
    SUMMARY_KEYS,
    Run,
    load_run,
    run_closed_loop,
    save_run,
    summarize,
    tracking_error,
)
from softrom.runtime.controller import rompc_controller, tpwl_controller
from softrom.runtime.plant import ModelPlant
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task

PAPER_NOISE = 0.1 ** 0.5  # the recorded runs' noise: variance 0.1 (std 0.316)
LIMITS = [6000.0] * 4  # the paper's Diamond: 4 cables limited to 6000 mN each


def _rompc_gain(m):
    Qz = np.zeros((6, 6))
    Qz[3, 3] = Qz[4, 4] = 100.0
    return observer_gain(m.rate(0.01).A[0], m.C_y, m.C_z.T @ Qz @ m.C_z, 1e-3 * np.eye(30))


@pytest.mark.parametrize("name, mse, viol, frac", [
    ("scp", 0.0661, 0.184, 0.058), ("rompc", 5.80, 2.44, 0.425), ("koopman", 0.166, 0.53, 0.336),
])
def test_metrics_reproduce_table_one_from_the_recorded_runs(data_dir, name, mse, viol, frac):
    d = np.load(data_dir / "sofa" / f"{name}_sim.npz")
    ref = make_task("figure8")
    run = Run(name, d["t"], d["z"], d["z_hat"], d["u"], ref(d["t"]), [], [], 1.0,
              ControlSettings())
    err = tracking_error(run)
    assert err["samples"] == 1000
    assert err["mse_mm2"] == pytest.approx(mse, rel=6e-3)
    assert err["max_violation_mm"] == pytest.approx(viol, abs=6e-3)
    assert err["violation_fraction"] == pytest.approx(frac, abs=2e-3)


def test_rompc_on_its_own_linear_model(rompc_model, tmp_path):
    # Plant = the controller's model: only noise and constraints separate it from the
    # target, so the paper's figure-8 is tracked to a few hundredths of a mm².
    s = ControlSettings(noise_std=PAPER_NOISE).for_robot(LIMITS)
    ref = make_task("figure8")
    ctrl = rompc_controller(rompc_model, s, ref, _rompc_gain(rompc_model))
    run = run_closed_loop(ModelPlant(rompc_model, 0.01, s.noise_std, 0), ctrl, s, ref)
    out = summarize(run)
    assert tuple(out) == SUMMARY_KEYS
    assert out["calls"] == 101 and out["fallbacks"] == 0
    assert 0.005 < out["mse_mm2"] < 0.08
    assert out["max_violation_mm"] < 0.3
    assert out["scp_iterations_mean"] == 1.0
    # One OSQP set-up for the whole run.
    assert ctrl.scp.qp.setups == 1
    path = save_run(run, tmp_path / "run.h5")
    back = load_run(path)
    np.testing.assert_array_equal(back["u"], run.u)
    assert back["summary"]["calls"] == 101
    assert back["plans"]["position"].shape == (101, 6, 2)
    assert back["track"] == ("x", "y")
    json.dumps(out)


def test_tpwl_controller_on_a_linear_pwa_plant(linear_pwa):
    # Short run (settle 0.5 s, 2.5 s in all) on a PWA model with 120 points: SCP, EKF and
    # the scheduled gains in the loop, no fallback, real tracking.
    s = ControlSettings(noise_std=PAPER_NOISE, settle_time=0.5,
                        duration=3.0).for_robot(LIMITS)
    ref = make_task("figure8", start=0.5)
    ctrl = tpwl_controller(linear_pwa, s, ref)
    run = run_closed_loop(ModelPlant(linear_pwa, 0.01, s.noise_std, 3), ctrl, s, ref)
    out = summarize(run)
    assert out["calls"] == 26 and out["fallbacks"] == 0
    assert out["mse_mm2"] < 0.1
    assert ctrl.scp.qp.setups == 1
    assert 1.0 <= out["scp_iterations_mean"] <= 4.0


@pytest.mark.slow
def test_rompc_on_the_fem_diamond_tracks_like_the_paper(data_dir, rompc_model):
    # The paper's own ROMPC model and settings against our FEM of its scene, over the first
    # half of the figure-8 (2 s settle + 5 s, which includes the stretch beyond the x bound):
    # MSE, violation and time outside must match the paper's recorded SOFA run over the
    # same window within a factor of 2.
    from softrom import fem as fem_mod
    from softrom.pipeline.config import load_config
    from softrom.runtime.plant import FEMPlant

    mesh = data_dir / "meshes" / "diamond.vtu"
    cfg = load_config("diamond-paper", mesh=mesh)
    robot = fem_mod.load_robot(cfg.robot_table, base_dir=cfg.path.parent, mesh=mesh)
    plant = FEMPlant(fem_mod.FEM(robot), robot.measured_nodes, robot.end_effector,
                     PAPER_NOISE, 0)
    s = ControlSettings(noise_std=PAPER_NOISE, duration=7.0).for_robot(
        [c.max_tension for c in robot.cables])
    ref = make_task("figure8")
    run = run_closed_loop(plant, rompc_controller(rompc_model, s, ref, _rompc_gain(rompc_model)),
                          s, ref)
    ours = tracking_error(run)
    d = np.load(data_dir / "sofa" / "rompc_sim.npz")
    n = len(run.t)
    paper = tracking_error(Run("rompc", d["t"][:n], d["z"][:n], d["z_hat"][:n], d["u"][:n],
                               ref(d["t"][:n]), [], [], 1.0, s))
    assert ours["samples"] == paper["samples"] == 500
    assert 0.5 < ours["mse_mm2"] / paper["mse_mm2"] < 2.0
    assert 0.5 < ours["max_violation_mm"] / paper["max_violation_mm"] < 2.0
    assert abs(ours["violation_fraction"] - paper["violation_fraction"]) < 0.1
    assert summarize(run)["fallbacks"] == 0
    # Before the controller starts: settled under gravity like SOFA's run.
    np.testing.assert_allclose(run.z[200, 3:], d["z"][200, 3:], atol=0.05)
