"""The ``[control]`` settings against the robot's cable limits, and per-cable input limits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from softrom.core.riccati import observer_gain
from softrom.runtime.closed_loop import run_closed_loop
from softrom.runtime.controller import rompc_controller, tpwl_controller
from softrom.runtime.plant import ModelPlant
from softrom.runtime.settings import ControlSettings, SettingsError
from softrom.runtime.tasks import make_task

PAPER_NOISE = 0.1 ** 0.5
#: Cables B and D limited to 2000 mN, A and C to the paper's 6000 mN.
MIXED = (6000.0, 2000.0, 6000.0, 2000.0)
#: Cable B pulls the end effector towards +x (about 4 mm per 1000 mN at rest): x = 10 mm
#: needs about 3900 mN on it, more than its 2000 mN limit.
FAR_RIGHT = {"center_x": 10.0, "center_y": 1.5}
#: OSQP's tolerance of the default settings (on inputs scaled by their limit).
QP_EPS = ControlSettings().qp_eps


def test_for_robot_fills_an_unset_u_max_with_the_limits():
    s = ControlSettings()
    assert s.u_max is None
    with pytest.raises(SettingsError) as info:
        _ = s.u_upper
    assert info.value.key == "control.u_max"
    r = s.for_robot([6000, 2000.0, 6000, 2000])
    assert r.u_max == MIXED
    assert all(isinstance(v, float) for v in r.u_max)
    assert r.u_upper == MIXED
    # Nothing else changes.
    assert r.horizon == s.horizon and r.noise_std == s.noise_std


@pytest.mark.parametrize("u_max", [1500.0, (6000.0, 1500.0, 3000.0, 2000.0), MIXED])
def test_for_robot_keeps_a_u_max_within_the_limits(u_max):
    s = ControlSettings(u_max=u_max)
    assert s.for_robot(MIXED) == dataclasses.replace(s, u_min=0.0)
    assert s.for_robot(MIXED).u_upper == u_max


@pytest.mark.parametrize("u_max", [3000.0, (6000.0, 2500.0, 6000.0, 2000.0)])
def test_for_robot_names_the_cable_a_u_max_exceeds(u_max):
    # 3000 mN as one value: within cable A's 6000 mN, above cable B's (index 1) 2000 mN.
    with pytest.raises(SettingsError) as info:
        ControlSettings(u_max=u_max).for_robot(MIXED)
    assert info.value.key == "control.u_max"
    msg = str(info.value)
    assert "control.u_max" in msg
    assert "robot.cables[1].max_tension" in msg
    assert "robot.cables[0]" not in msg
    assert "2000" in msg


def _limited_run(controller, plant_model, limits):
    s = ControlSettings(noise_std=PAPER_NOISE, settle_time=0.5,
                        duration=3.0).for_robot(limits)
    ref = make_task("setpoint", FAR_RIGHT, start=0.5)
    ctrl = controller(s, ref)
    run = run_closed_loop(ModelPlant(plant_model, 0.01, s.noise_std, 3), ctrl, s, ref)
    planned = np.concatenate([p.U for p in run.plans])
    return run.u, planned


def _check_limits(u, planned, limits, qp_eps=QP_EPS):
    limits = np.asarray(limits)
    # Applied inputs: within the limits exactly.
    assert np.all(u <= limits + 1e-9), u.max(axis=0)
    assert np.all(u >= 0.0), u.min(axis=0)
    # Planned inputs: within the limits to OSQP's tolerance on inputs scaled by the limit.
    assert np.all(planned <= limits * (1 + qp_eps)), planned.max(axis=0)
    assert np.all(planned >= -limits * qp_eps), planned.min(axis=0)
    # The target needs more than cable B may give: its limit is reached, so the test would
    # see a controller ignoring it.
    assert u[:, 1].max() == pytest.approx(2000.0, abs=1e-6)
    assert u[:, 1].max() <= 2000.0 + 1e-9


def test_tpwl_controller_respects_each_cables_limit(linear_pwa):
    def tpwl(s, ref):
        return tpwl_controller(linear_pwa, s, ref)

    u, planned = _limited_run(tpwl, linear_pwa, MIXED)
    _check_limits(u, planned, MIXED)


def test_rompc_controller_respects_each_cables_limit(rompc_model):
    Qz = np.zeros((6, 6))
    Qz[3, 3] = Qz[4, 4] = 100.0
    m = rompc_model
    L = observer_gain(m.rate(0.01).A[0], m.C_y, m.C_z.T @ Qz @ m.C_z, 1e-3 * np.eye(30))

    def rompc(s, ref):
        return rompc_controller(m, s, ref, L)

    u, planned = _limited_run(rompc, m, MIXED)
    _check_limits(u, planned, MIXED)
    # With 6000 mN on every cable the same target drives cable B beyond 2000 mN.
    u_free, _ = _limited_run(rompc, m, [6000.0] * 4)
    assert u_free[:, 1].max() > 3000.0


def test_for_robot_names_a_cavity_limit_by_its_key():
    keys = ["robot.cables[0].max_tension (mN)", "robot.cavities[0].max_pressure (kPa)"]
    with pytest.raises(SettingsError) as info:
        ControlSettings(u_max=(100.0, 12.0)).for_robot([500.0, 10.0], keys)
    assert "12 exceeds robot.cavities[0].max_pressure (kPa) = 10" in str(info.value)
    assert ControlSettings(u_max=(100.0, 9.0)).for_robot([500.0, 10.0], keys).u_upper \
        == (100.0, 9.0)


def test_u_min_defaults_to_0_for_cables_and_may_not_undercut_it():
    s = ControlSettings().for_robot(MIXED)
    assert s.u_min == 0.0 and isinstance(s.u_min, float)
    assert ControlSettings(u_min=10.0).for_robot(MIXED).u_min == 10.0
    with pytest.raises(SettingsError) as info:
        ControlSettings(u_min=-1.0).for_robot(MIXED)
    assert info.value.key == "control.u_min"
    assert "-1 is below 0: cable tensions and cavity pressures are not negative" in str(info.value)


def test_signed_inputs_default_to_their_lowest_recorded_value():
    names = [f"the lowest logged log.inputs[{i}]" for i in range(2)]
    s = ControlSettings().for_robot([0.45, 0.4], lower=[-0.44, -0.3], lower_keys=names)
    assert s.u_min == (-0.44, -0.3) and s.u_max == (0.45, 0.4)
    assert ControlSettings(u_min=-0.2).for_robot([0.45, 0.4], lower=[-0.44, -0.3]).u_min == -0.2
    with pytest.raises(SettingsError) as info:
        ControlSettings(u_min=-0.35).for_robot([0.45, 0.4], lower=[-0.44, -0.3],
                                               lower_keys=names)
    assert info.value.key == "control.u_min"
    assert "-0.35 is below the lowest logged log.inputs[1] = -0.3" in str(info.value)
    assert "log.inputs[0]" not in str(info.value)
