"""The Koopman controller with a model fitted by the koopman stage on ROM data."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.core.koopman import KoopmanModel
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controller import KoopmanController
from softrom.runtime.plant import ModelPlant
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task


@pytest.fixture(scope="module")
def fitted(rompc_model):
    from softrom.stages import koopman as stage

    m = rompc_model
    rng = np.random.default_rng(7)
    # Random held tensions (0.25 s each) on the linear ROM, sampled at 0.01 s.
    u = np.repeat(rng.uniform(0, 3000, (160, 4)), 25, axis=0)
    X, _ = m.rollout(np.zeros(42), u, 0.01)
    z = m.output(X)[:, 3:6]
    z5, u5 = stage.resample(z, u, 5)
    fit = stage.fit_koopman([(z5, u5)], dt=0.05, degree=2, regularization=1e-8)
    assert isinstance(fit, KoopmanModel)  # the stage fits the runtime's class
    return fit


def test_lift_is_the_scaled_monomials(fitted):
    zeta = np.r_[1.0, 2.0, 110.0, 1.5, 2.5, 111.0, 100.0, 0.0, 50.0, 3000.0]
    s = (zeta - fitted.scale_center) / fitted.scale_half_range
    # Reference by plain Python products, observable by observable.
    ref = np.array([np.prod([s[j] ** int(e[j]) for j in range(s.size)])
                    for e in fitted.exponents])
    assert ref.size == 66 and ref[0] == 1.0
    np.testing.assert_allclose(ref[1:11], s)
    psi = fitted.lift(zeta[:3], zeta[3:6], zeta[6:])
    np.testing.assert_allclose(psi, ref, rtol=1e-13)
    # Batched lift = row by row.
    Z = np.stack([zeta, 0.5 * zeta])
    np.testing.assert_allclose(fitted.lift(Z[:, :3], Z[:, 3:6], Z[:, 6:])[0], psi, rtol=1e-15)
    C, c = fitted.position_map()
    np.testing.assert_allclose(C @ ref + c, zeta[:3], atol=1e-9)


def test_koopman_mpc_tracks_on_the_linear_rom(fitted, rompc_model):
    s = ControlSettings(noise_std=0.0, settle_time=1.0, duration=4.0).for_robot([6000.0] * 4)
    ref = make_task("figure8", start=1.0)
    rows = 15 + np.arange(3)  # end effector = first measured node: y[3k:3k+3], k = 5
    ctrl = KoopmanController(fitted, s, ref, rows)
    run = run_closed_loop(ModelPlant(rompc_model, 0.01, 0.0, 0), ctrl, s, ref)
    out = summarize(run)
    assert out["calls"] == 61 and out["fallbacks"] == 0
    assert ctrl.qp.setups == 1
    # Input held for 0.05 s between solves.
    k0 = 100
    np.testing.assert_array_equal(run.u[k0:k0 + 5], np.repeat(run.u[k0:k0 + 1], 5, axis=0))
    assert out["mse_mm2"] < 0.05  # 0.010 mm² when written
