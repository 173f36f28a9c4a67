"""The Koopman controller with a model fitted as from a robot's recordings (signed, smooth
inputs, noisy positions), on a known linear plant."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controller import KoopmanController
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task
from softrom.stages import koopman as stage

DT = 0.01
REST = np.array([100.0, -290.0, 90.0])
# Tip displacement per unit input at steady state (mm), inputs signed in [-1, 1].
GAIN = np.array([[20.0, -10.0], [0.0, 5.0], [-8.0, 15.0]])
OMEGA, ZETA = 2 * np.pi * 1.0, 0.3   # a 1 Hz, lightly damped tip


class LinearTip:
    """p'' = -w^2 (p - rest - GAIN u) - 2 zeta w p', semi-implicit Euler at DT; y = [v; p]."""

    dt = DT

    def reset(self) -> None:
        self.p, self.v = REST.copy(), np.zeros(3)

    def step(self, u: np.ndarray) -> None:
        acc = -OMEGA**2 * (self.p - REST - GAIN @ u) - 2 * ZETA * OMEGA * self.v
        self.v = self.v + DT * acc
        self.p = self.p + DT * self.v

    def end_effector(self) -> np.ndarray:
        return np.r_[self.v, self.p]

    def measure(self) -> np.ndarray:
        return self.end_effector()


NOISE = 0.3   # mm, the measurement noise of the closed loop (motion capture)


class NoisyTip(LinearTip):
    """The linear tip measured with N(0, NOISE²) on [v; p], seeded."""

    def reset(self) -> None:
        super().reset()
        self.rng = np.random.default_rng(11)

    def measure(self) -> np.ndarray:
        return self.end_effector() + NOISE * self.rng.standard_normal(6)


def recording(seconds: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """A controlled run as a lab records it: slowly varying signed inputs, tip positions."""
    t = np.arange(int(round(seconds / DT))) * DT
    u = 0.9 * np.stack([np.sin(2 * np.pi * 0.13 * t) * np.cos(2 * np.pi * 0.05 * t),
                        np.sin(2 * np.pi * 0.21 * t + 1.0)], axis=1)
    plant = LinearTip()
    plant.reset()
    p = [plant.p.copy()]
    for uk in u:
        plant.step(uk)
        p.append(plant.p.copy())
    # Motion capture's noise on the positions.
    noise = 0.2 * np.random.default_rng(3).standard_normal((t.size + 1, 3))
    return np.array(p) + noise, u


@pytest.fixture(scope="module")
def segments():
    p, u = recording()
    return [stage.resample(p, u, 5)]


def closed_loop_error(model, plant: LinearTip | None = None, state_filter=None
                      ) -> np.ndarray:
    """Tip error (mm) over the last 2 s holding a set-point the plant reaches with
    u = (0.5, -0.4)."""
    target = REST + GAIN @ np.array([0.5, -0.4])
    table = {"center_x": target[0], "center_y": target[1], "center_z": target[2]}
    noise = 0.0 if plant is None else NOISE
    s = ControlSettings(noise_std=noise, settle_time=0.5, duration=4.0, track=("x", "z"),
                        x_bounds=(-1e3, 1e3), y_bounds=(-1e3, 1e3),
                        z_bounds=(-1e3, 1e3)).for_robot([1.0, 1.0], lower=[-1.0, -1.0])
    ref = make_task("setpoint", table, start=0.5, track=("x", "z"))
    ctrl = KoopmanController(model, s, ref, np.arange(3, 6), state_filter)
    run = run_closed_loop(LinearTip() if plant is None else plant, ctrl, s, ref)
    assert summarize(run)["fallbacks"] == 0
    return run.z[run.t >= 2.0, 3:6] - target


def test_a_log_lift_without_the_past_input_tracks_a_set_point(segments):
    # The paper's lift [p_k, p_{k-1}, u_{k-1}]: smooth recorded inputs make u_k and u_{k-1}
    # nearly collinear, and the noisy fit splits them into large, opposite one-step gains.
    paper = stage.fit_koopman(segments, dt=0.05, degree=1, holdout_fraction=0.0)
    C, _ = paper.position_map()
    now = C @ paper.B
    past = C @ paper.A[:, 7:] / paper.scale_half_range[6:]
    assert np.any((np.abs(now) > 10.0) & (np.abs(past) > 10.0) & (now * past < 0))
    # The plant's own one-step response to a unit input from rest: at most 1.2 mm.
    plant = LinearTip()
    true_step = np.empty((3, 2))
    for j in range(2):
        plant.reset()
        for _ in range(5):
            plant.step(np.eye(2)[j])
        true_step[:, j] = plant.p - REST
    assert np.max(np.abs(true_step)) < 1.2 and np.max(np.abs(now)) > 10 * 1.2
    # The MPC acts on the one-step gain and holds the tip far from the set-point.
    assert np.linalg.norm(closed_loop_error(paper)[-1]) > 5.0
    log = stage.fit_koopman(segments, dt=0.05, degree=1, holdout_fraction=0.0,
                            past_input=False)
    assert log.n_lifted == 7 and not log.exponents[:, 6:].any()
    # No offset estimate: the error left is the model's steady-state gain error, a few % of
    # the set-point's 17 mm displacement from rest (0.21 mm when written).
    assert np.linalg.norm(closed_loop_error(log)[-1]) < 0.5


def test_a_filtered_state_with_an_offset_tracks_through_noise(segments):
    from softrom.runtime.settings import ControlSettings

    s = ControlSettings()
    log = stage.fit_koopman(segments, dt=0.05, degree=1, holdout_fraction=0.0,
                            past_input=False)
    mse = {}
    filtered = (s.koopman_process_std, s.koopman_offset_std)
    for name, f in (("measured", None), ("filtered", filtered)):
        err = closed_loop_error(log, NoisyTip(), f)[:, [0, 2]]
        mse[name] = float(np.mean(np.sum(err**2, axis=1)))
    # The measured lift's one-step velocity is the noise of two measurements 50 ms apart
    # (0.41 mm² when written); filtered with the tip offset: 0.36 mm² (with process noise
    # (0.3, 0.1) mm the loop oscillates: 13 mm²).
    assert mse["filtered"] < 0.38 and mse["measured"] > 1.1 * mse["filtered"], mse
