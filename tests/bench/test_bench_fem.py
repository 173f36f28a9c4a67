"""``softrom.bench.fem``: the inputs of the timed replay and the fitted growth exponents."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.bench.fem import default_scale_steps, growth_exponents, synthetic_inputs
from softrom.pipeline.config import load_config


def test_growth_exponents_are_the_slopes_in_log_log():
    nodes = [1000, 4000, 16000]
    sizes = [{"nodes": n, "factor_ms": 2e-3 * n**1.5, "step_ms_median": 0.01 * n}
             for n in nodes]
    out = growth_exponents(sizes, keys=("factor_ms", "step_ms_median"))
    assert out == {"factor_ms": pytest.approx(1.5), "step_ms_median": pytest.approx(1.0)}
    assert growth_exponents(sizes[:1], keys=("factor_ms",)) == {"factor_ms": None}


def test_synthetic_inputs_rest_then_ramp_within_the_fraction_of_each_limit():
    robot = load_config("tiny").robot
    top = np.array([c.max_tension for c in robot.cables])
    u = synthetic_inputs(robot, 400, seed=3, settle=100, hold=50, fraction=0.5)
    assert u.shape == (400, len(robot.cables))
    assert np.all(u[:100] == 0.0)
    assert np.all(u >= 0.0) and np.all(u <= 0.5 * top + 1e-12)
    assert np.any(u[100:] > 0.1 * top)
    # ramped: one level to the next over ``hold`` steps, never a jump of more than a step's share
    assert np.abs(np.diff(u, axis=0)).max() <= 0.5 * top.max() / 50 + 1e-12
    np.testing.assert_array_equal(u, synthetic_inputs(robot, 400, seed=3, settle=100, hold=50,
                                                      fraction=0.5))


def test_default_scale_steps_fewer_on_larger_meshes():
    assert [default_scale_steps(n) for n in (1600, 7000, 12000, 21000)] == [600, 200, 120, 80]
