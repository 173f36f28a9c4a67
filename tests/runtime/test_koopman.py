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


def test_koopman_mpc_tracks_a_raised_setpoint_in_x_y_z(fitted, rompc_model):
    # Where cables A and C (3000 mN each) hold the tip of the ROM: z 9.4 mm above its rest.
    dm = rompc_model.rate(0.01)
    u = np.array([3000.0, 0.0, 3000.0, 0.0])
    target = rompc_model.output(np.linalg.solve(np.eye(42) - dm.A[0],
                                                dm.B[0] @ u + dm.d[0]))[3:6]
    table = {"center_x": target[0], "center_y": target[1], "center_z": target[2]}
    rows = 15 + np.arange(3)
    final = {}
    for track in (("x", "y"), ("x", "y", "z")):
        s = ControlSettings(noise_std=0.0, settle_time=0.5, duration=4.0,
                            track=track).for_robot([6000.0] * 4)
        ref = make_task("setpoint", table, start=0.5, track=track)
        ctrl = KoopmanController(fitted, s, ref, rows)
        run = run_closed_loop(ModelPlant(rompc_model, 0.01, 0.0, 0), ctrl, s, ref)
        assert ctrl.qp.k == len(track) and run.target.shape == (run.t.size, len(track))
        assert run.plans[-1].position.shape == (s.horizon + 1, len(track))
        assert summarize(run)["fallbacks"] == 0
        final[len(track)] = run.z[-1, 3:6] - target
    assert np.all(np.abs(final[3]) < 0.3), final[3]
    # Tracking x and y alone leaves the tip far below the target.
    assert final[2][2] < -4.0, final[2]
