"""The ARX controller with a model fitted on a noisy recording, on a known linear plant
measured with noise: the state filter and the offset estimate."""

from __future__ import annotations

import numpy as np
from softrom.core.arx import ARX
from softrom.core.prediction import Episode
from softrom.runtime.arx import ARXController
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task
from test_koopman_log import DT, GAIN, NOISE, REST, NoisyTip, recording


def hold_set_point(model: ARX, **kw) -> tuple[float, np.ndarray]:
    """MSE (mm²) over the last 2 s and the mean error (mm) holding a reachable set-point."""
    target = REST + GAIN @ np.array([0.5, -0.4])
    table = {"center_x": target[0], "center_y": target[1], "center_z": target[2]}
    s = ControlSettings(noise_std=NOISE, settle_time=0.5, duration=4.0, track=("x", "z"),
                        x_bounds=(-1e3, 1e3), y_bounds=(-1e3, 1e3),
                        z_bounds=(-1e3, 1e3)).for_robot([1.0, 1.0], lower=[-1.0, -1.0])
    ref = make_task("setpoint", table, start=0.5, track=("x", "z"))
    ctrl = ARXController(model, s, ref, np.arange(3, 6), **kw)
    run = run_closed_loop(NoisyTip(), ctrl, s, ref)
    assert summarize(run)["fallbacks"] == 0
    err = run.z[run.t >= 2.0][:, [3, 5]] - target[[0, 2]]
    return float(np.mean(np.sum(err**2, axis=1))), err.mean(axis=0)


def test_the_filtered_state_and_offset_hold_a_set_point_under_noise():
    p, u = recording()
    t = DT * np.arange(p.shape[0])
    model = ARX.fit([Episode(t, np.vstack([u, np.zeros((1, 2))]), p)], 1)
    mse, bias = hold_set_point(model)
    # Trusting the measurements (process noise 100x the default, 1 mm a step), the filter
    # lets the noise through: 0.69 mm² when written (the raw measured history: 0.72).
    raw, _ = hold_set_point(model, process_std=1.0)
    assert raw > 0.6
    # Filtered, the noise passes at a fraction of its 2 x 0.3² = 0.18 mm² on x and z, and
    # the offset takes the fit's gain error out (0.19 mm², bias < 0.2 mm when written).
    assert mse < 0.3 and raw > 2.5 * mse
    assert np.all(np.abs(bias) < 0.25)


def test_the_filters_noise_is_the_configs():
    """``control.arx_process_std`` / ``arx_offset_std`` reach the filter through the
    registry: the registry's controller has the gain of one made with those values."""
    import dataclasses

    from softrom.runtime.controllers import CONTROLLERS, LoadedModel

    p, u = recording()
    t = DT * np.arange(p.shape[0])
    model = ARX.fit([Episode(t, np.vstack([u, np.zeros((1, 2))]), p)], 1)
    s = ControlSettings(noise_std=NOISE, settle_time=0.5, duration=4.0, track=("x", "z"),
                        x_bounds=(-1e3, 1e3), y_bounds=(-1e3, 1e3),
                        z_bounds=(-1e3, 1e3)).for_robot([1.0, 1.0], lower=[-1.0, -1.0])
    ref = make_task("setpoint", {"center_x": 0.0, "center_y": 0.0, "center_z": 0.0},
                    track=("x", "z"))
    gains = {}
    for std in (0.01, 1.0):
        loaded = LoadedModel(model, "the ARX model", 2, dataclasses.replace(
            s, arx_process_std=std), parts={"end_effector_rows": np.arange(3, 6),
                                           "tip_index": np.arange(3)})
        gains[std] = CONTROLLERS["arx"].make(loaded, ref).L
        direct = ARXController(model, s, ref, np.arange(3, 6), process_std=std).L
        np.testing.assert_array_equal(gains[std], direct)
    # Trusting the measurements more, the filter's gain on the newest observation grows.
    assert np.abs(gains[1.0][:3]).max() > 2 * np.abs(gains[0.01][:3]).max()
