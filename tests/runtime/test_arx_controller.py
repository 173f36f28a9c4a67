"""The ARX controller: MPC on the linear delay model, the measured history as its state."""

from __future__ import annotations

import numpy as np
import pytest
from softrom.core.arx import ARX
from softrom.runtime.arx import ARXController, held_model
from softrom.runtime.controller import Controller
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task

D, M_IN = 2, 2
REST = np.array([100.0, -300.0, 50.0])


def plant_model() -> ARX:
    """A stable, lightly damped ARX tip (mm) with 2 delays and 2 inputs (mm per unit)."""
    rng = np.random.default_rng(2)
    M = np.hstack([1.6 * np.eye(3), -0.65 * np.eye(3), np.zeros((3, 3))])
    M += 0.02 * rng.standard_normal(M.shape)
    A = M.copy()
    A[:, :3] -= np.eye(3)
    B = np.array([[2.0, 0.3], [0.1, 0.2], [-0.4, 1.5]])
    c = REST - M @ np.tile(REST, D + 1)                 # at rest at REST without input
    return ARX(A=A, B=B, c=c, delays=D)


def settings(limit: float = 5.0, **kw) -> ControlSettings:
    base = dict(noise_std=0.0, settle_time=0.2, duration=4.0, track=("x", "z"),
                x_bounds=(0.0, 200.0), y_bounds=(-400.0, -200.0), z_bounds=(0.0, 200.0),
                q_weight=1.0, r_weight=0.05, qp_solver="daqp", horizon=8)
    base.update(kw)
    return ControlSettings(**base).for_robot([limit] * M_IN, lower=[-limit] * M_IN)


def closed_loop(model: ARX, s: ControlSettings, target: np.ndarray):
    """The controller against the model itself as the plant, noise free; the tip's path."""
    ref = make_task("setpoint", {"center_x": float(target[0]), "center_z": float(target[1])},
                    start=s.settle_time, sample_dt=s.feedback_dt, track=s.track)
    ctrl = ARXController(model, s, ref, np.arange(3, 6))
    assert isinstance(ctrl, Controller)
    ss = model.state_space()
    x = ss.state(np.tile(REST, (D + 1, 1)))
    path = []
    for k in range(int(round(s.duration / s.feedback_dt))):
        p = ss.C @ x
        path.append(p)
        u = ctrl(k * s.feedback_dt, np.r_[np.zeros(3), p])
        x = ss.F @ x + ss.G @ u + ss.h
    return np.array(path), ctrl


def mpc_fixed_point(model: ARX, s: ControlSettings, target: np.ndarray) -> np.ndarray:
    """The tip where the unconstrained MPC comes to rest, derived from its cost.

    Over one plan step (input held) x⁺ = F x + G u + h. The plan minimises
    Σ_{j=1..T} q |C x_j - r|² + Σ_{j<T} r_w |u_j|²; x_j = Φ_j x + Σ_i Γ_{j,i} u_i + φ_j, so
    the first input is an affine feedback u = K x + k, and the loop rests where
    x = F x + G (K x + k) + h.
    """
    F, G, h = held_model(model, s.substeps)
    N, T = F.shape[0], s.horizon
    C = model.state_space().C[s.axes]
    Phi, phi = [np.eye(N)], [np.zeros(N)]
    Gam = [np.zeros((N, T * M_IN))]
    for j in range(T):
        Phi.append(F @ Phi[-1])
        phi.append(F @ phi[-1] + h)
        nxt = F @ Gam[-1]
        nxt[:, j * M_IN:(j + 1) * M_IN] += G
        Gam.append(nxt)
    E = np.vstack([C @ g for g in Gam[1:]])                     # (k T, T m)
    P = s.q_weight * E.T @ E + s.r_weight * np.eye(T * M_IN)
    Lx = np.vstack([C @ p for p in Phi[1:]])
    l0 = np.concatenate([C @ p - target for p in phi[1:]])
    K_all = -np.linalg.solve(P, s.q_weight * E.T @ Lx)
    k_all = -np.linalg.solve(P, s.q_weight * E.T @ l0)
    K, k = K_all[:M_IN], k_all[:M_IN]
    x_rest = np.linalg.solve(np.eye(N) - F - G @ K, G @ k + h)
    return model.state_space().C @ x_rest


def test_the_controller_comes_to_rest_where_its_cost_says():
    model, s = plant_model(), settings()
    target = np.array([110.0, 46.0])                   # x, z (mm): 10 mm and -4 mm away
    path, ctrl = closed_loop(model, s, target)
    expected = mpc_fixed_point(model, s, target)
    # The input penalty leaves an offset: the derived rest is near, not at, the target.
    offset = np.linalg.norm(expected[[0, 2]] - target)
    assert 1e-3 < offset < 0.5
    np.testing.assert_allclose(path[-1], expected, rtol=0, atol=1e-6)
    assert np.linalg.norm(path[-1][[0, 2]] - target) < 0.5
    assert len(ctrl.calls) == int(round((s.duration - s.settle_time) / s.dt))
    assert all(c.converged and not c.fallback for c in ctrl.calls)
    # Zero input before settle_time, so the tip is still at rest then.
    np.testing.assert_allclose(path[int(s.settle_time / s.feedback_dt)], REST, atol=1e-9)


def test_a_cheap_input_tracks_closer_and_the_box_is_respected():
    model = plant_model()
    target = np.array([110.0, 46.0])
    cheap = settings(r_weight=1e-4)
    path, _ = closed_loop(model, cheap, target)
    expected = mpc_fixed_point(model, cheap, target)
    np.testing.assert_allclose(path[-1], expected, rtol=0, atol=1e-6)
    assert np.linalg.norm(path[-1][[0, 2]] - target) < 1e-2
    # An input box that cannot reach the target: the inputs stay in it.
    tight = settings(limit=0.5, r_weight=1e-4)
    assert tight.u_min == (-0.5, -0.5) and tight.u_max == (0.5, 0.5)
    path, ctrl = closed_loop(model, tight, np.array([160.0, 46.0]))
    assert max(np.abs(p.U).max() for p in ctrl.plans) <= 0.5 + 1e-9
    assert max(np.abs(p.U[0]).max() for p in ctrl.plans) > 0.5 - 1e-6     # saturated
    assert path[-1][0] < 150.0


def test_the_state_is_the_filtered_history_and_a_model_of_markers_is_refused():
    model = plant_model()
    y = [np.r_[np.zeros(3), REST + j] for j in range(4)]   # 1 mm a step off the model at rest
    newest = {}
    for noise in (0.0, 0.3):
        s = settings(noise_std=noise)
        ref = make_task("setpoint", {"center_x": 110.0, "center_z": 46.0},
                        start=s.settle_time, sample_dt=s.feedback_dt, track=s.track)
        ctrl = ARXController(model, s, ref, np.arange(3, 6))
        ctrl(0.0, y[0])
        np.testing.assert_array_equal(ctrl.estimate, np.tile(REST, D + 1))   # padded
        for j in (1, 2, 3):
            ctrl(0.01 * j, y[j])
        newest[noise] = ctrl.estimate[:3] + ctrl.offset - REST
    # Noise free (the filter's floor of 1e-3 mm): the measured history to within 0.01 mm.
    np.testing.assert_allclose(newest[0.0], 3.0, atol=0.01)
    # Measured with 0.3 mm noise, a 1 mm jump a step is mostly noise to the filter.
    assert np.all(newest[0.3] < 1.0), newest[0.3]
    ctrl.reset()
    assert not ctrl.calls and not ctrl.estimate.any()
    markers = ARX(A=np.zeros((6, 6)), B=np.zeros((6, 2)), c=np.zeros(6), delays=0)
    with pytest.raises(ValueError, match="must be a model of the tip's 3"):
        ARXController(markers, s, ref, np.arange(3, 6))
