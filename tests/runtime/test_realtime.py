"""Driving a robot: `controller_for`, `RobotController`, its faults and its real-time mode.

The model is the paper's linear ROM replicated over 120 points (a PWA model whose dynamics
are exactly linear), published as the stages write it, its ref naming a config with the
tiny robot's `[robot]` table (4 cables of 6000 mN, 5 measured nodes); the plant is the
model itself, measured in positions only, as a motion-capture system measures a robot.
"""

from __future__ import annotations

import functools
import os
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from softrom.core.riccati import observer_gain
from softrom.runtime import ControlSettings, RobotController, controller_for
from softrom.runtime.closed_loop import run_closed_loop, summarize
from softrom.runtime.controller import rompc_controller, tpwl_controller
from softrom.runtime.plant import ModelPlant
from softrom.runtime.settings import SettingsError
from softrom.runtime.tasks import make_task
from softrom.store import Store

TINY = Path(__file__).resolve().parents[2] / "pipeline" / "configs" / "tiny.toml"


def _tiny_robot_table() -> str:
    text = TINY.read_text()
    return text[text.index("[robot]"):text.index("[sample]")]


def _config(folder: Path, control: str = "", task: str = "") -> Path:
    path = folder / "robot.toml"
    path.write_text(_tiny_robot_table() + "\n[control]\n" + control + "\n[task]\n" + task)
    return path


@pytest.fixture(scope="module")
def tiny_digest() -> str:
    import tomllib

    from softrom.core.robot_table import load_robot

    return load_robot(tomllib.loads(_tiny_robot_table())["robot"]).digest


@pytest.fixture
def store(tmp_path, linear_pwa, publish_model, tiny_digest):
    """A store whose ref ``toy`` names the paper's model and a config of the tiny robot."""
    s = Store(tmp_path / "store")
    keys = publish_model(s, linear_pwa, "toy", digest=tiny_digest)
    config = _config(tmp_path)
    s.write_ref("toy", keys, config=str(config))
    return s


def _positions(plant: ModelPlant) -> np.ndarray:
    """The measured nodes' positions (5, 3), mm: the q half of [v; q]."""
    return plant.measure()[15:].reshape(5, 3)


def _drive(ctrl, plant, steps: int, pace: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Run ``steps`` feedback steps; the tip's tracked coordinates and the inputs."""
    plant.reset()
    ctrl.reset()
    tips, inputs = [], []
    start = time.perf_counter()
    for k in range(steps):
        t = k * ctrl.dt
        u = ctrl.step(t, _positions(plant))
        assert np.all(np.isfinite(u)) and np.all(u >= ctrl.u_min) and np.all(u <= ctrl.u_max)
        tips.append(plant.end_effector()[3:][ctrl.settings.axes])
        inputs.append(u)
        plant.step(u)
        if pace:
            time.sleep(max(0.0, start + (k + 1) * ctrl.dt - time.perf_counter()))
    return np.array(tips), np.array(inputs)


# ---------------------------------------------------------------------- the simulated loop
@pytest.mark.parametrize("solver, tpwl_mse", [("osqp", 0.04792862895409298),
                                             ("daqp", 0.047929270714311675)])
def test_a_short_simulated_loop_is_bit_identical(data_dir, replicated, solver, tpwl_mse):
    """The simulated closed loop keeps its synchronous path: the figures measured before the
    controllers were split into observe / plan / apply, to the last bit (the models made
    here, with single-threaded BLAS, as the loop runs)."""
    from softrom.runtime.reference_data import paper_linear_model

    paper = paper_linear_model(data_dir)
    rng = np.random.default_rng(0)
    X, _ = paper.rollout(np.zeros(42), np.repeat(rng.uniform(0, 6000, (40, 4)), 3, axis=0),
                         0.05)
    pwa = replicated(paper, X)
    ref = make_task("figure8")
    s = ControlSettings(noise_std=0.1 ** 0.5, duration=4.0, qp_solver=solver
                        ).for_robot([6000.0] * 4)
    run = run_closed_loop(ModelPlant(pwa, 0.01, s.noise_std, 0), tpwl_controller(pwa, s, ref),
                          s, ref)
    assert summarize(run)["mse_mm2"] == tpwl_mse
    if solver == "osqp":
        m = paper_linear_model(data_dir, r_weight=1e-4)
        Qz = np.zeros((6, 6))
        Qz[3, 3] = Qz[4, 4] = 100.0
        L = observer_gain(m.rate(0.01).A[0], m.C_y, m.C_z.T @ Qz @ m.C_z, 1e-3 * np.eye(30))
        run = run_closed_loop(ModelPlant(m, 0.01, s.noise_std, 0),
                              rompc_controller(m, s, ref, L), s, ref)
        assert summarize(run)["mse_mm2"] == 0.04036540327101752


# ---------------------------------------------------------------------- controller_for
def test_the_settings_inputs_and_limits_come_from_the_refs_config(store):
    with controller_for(store, "toy", "tpwl") as ctrl:
        assert ctrl.kind == "tpwl" and ctrl.inputs == ("A", "B", "C", "D")
        np.testing.assert_array_equal(ctrl.u_min, np.zeros(4))
        np.testing.assert_array_equal(ctrl.u_max, np.full(4, 6000.0))
        assert ctrl.n_measured == 5 and ctrl.dt == 0.01
        assert ctrl.settings.settle_time == 0.0      # the user's clock, no settling imposed
        assert ctrl.plan is None and ctrl.plan_age(0.0) == float("inf")


def test_a_config_u_max_and_task_are_taken(tmp_path, store):
    _config(tmp_path, control="u_max = 3000.0\non_stale = \"hold\"\n", task='name = "circle"\n')
    with controller_for(store, "toy", "rompc") as ctrl:
        np.testing.assert_array_equal(ctrl.u_max, np.full(4, 3000.0))
        assert ctrl.settings.on_stale == "hold"
        assert ctrl.controller.reference.name == "circle"


def test_a_bad_config_key_is_named_with_its_file(tmp_path, store):
    _config(tmp_path, control="stale_after = -1.0\n")
    with pytest.raises(SettingsError, match=r"control.stale_after: .*robot.toml"):
        controller_for(store, "toy", "tpwl")


def test_a_ref_by_key_needs_settings(store):
    keys = store.resolve("toy")
    with pytest.raises(SettingsError, match="pass settings="):
        controller_for(store, keys, "tpwl")
    s = ControlSettings().for_robot([6000.0] * 4)
    with controller_for(store, keys, "tpwl", s, task="figure8") as ctrl:
        assert ctrl.inputs == ("u1", "u2", "u3", "u4") and ctrl.n_measured == 5


@pytest.mark.parametrize("kind, bound", [("tpwl", 0.05), ("rompc", 0.05)])
def test_positions_alone_track_the_figure8(store, linear_pwa, kind, bound):
    """The EKF estimates the velocities from the positions: after 1.5 s of approach the
    figure-8 is tracked to a few hundredths of a mm², like the simulated loop fed [v; q]."""
    plant = ModelPlant(linear_pwa, 0.01, 0.1 ** 0.5, 0)
    with controller_for(store, "toy", kind) as ctrl:
        tips, _ = _drive(ctrl, plant, 400)
        target = np.clip(ctrl.controller.reference(np.arange(400) * 0.01), *ctrl.settings.box)
        mse = float(np.mean(np.sum((tips - target) ** 2, axis=1)[150:]))
        assert mse < bound
        assert ctrl.stats.calls == 400 and ctrl.stats.replans == 40
        assert ctrl.stats.rejected == ctrl.stats.held == ctrl.stats.fallbacks == 0
        assert ctrl.status == "ok" and ctrl.message == ""
        assert len(ctrl.stats.solve_s) == 40 and len(ctrl.stats.step_s) == 400
        # The plan's knots: every control.dt from its start, its inputs and predicted tip.
        plan = ctrl.plan
        np.testing.assert_allclose(plan.times, plan.t0 + 0.05 * np.arange(6))
        assert plan.U.shape == (5, 4) and plan.position.shape == (6, 2)
        assert ctrl.plan_age(3.99) == pytest.approx(3.99 - plan.t0)


def test_an_estimate_prepared_between_steps_is_the_same_to_the_bit(store, linear_pwa):
    """The EKF's time update, gain and covariance, computed after each step for the next
    measurement, give the estimates and inputs of the filter that computes them when the
    measurement comes (rejected measurements included)."""
    runs = []
    for ahead in (True, False):
        plant = ModelPlant(linear_pwa, 0.01, 0.1 ** 0.5, 0)
        plant.reset()
        with controller_for(store, "toy", "tpwl") as ctrl:
            ekf = ctrl.controller.estimator
            if not ahead:
                ekf.prepare = lambda u: None
            ctrl.reset()
            xs, us = [], []
            for k in range(200):
                y = np.full((5, 3), np.nan) if k % 37 == 5 else _positions(plant)
                u = ctrl.step(k * 0.01, y)
                xs.append(ctrl.controller.x_hat.copy())
                us.append(u)
                plant.step(u)
            assert (ekf._ready is not None) == ahead and ctrl.stats.rejected == 6
        runs.append((np.array(xs), np.array(us)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_a_rehearsal_between_steps_changes_nothing(store, linear_pwa):
    """Rehearsing the next answer (as a server does before each request) leaves every
    estimate and input of the run as they are, to the bit."""
    runs = []
    for rehearse in (True, False):
        plant = ModelPlant(linear_pwa, 0.01, 0.1 ** 0.5, 0)
        plant.reset()
        with controller_for(store, "toy", "tpwl") as ctrl:
            ctrl.reset()
            xs, us = [], []
            for k in range(120):
                y = np.full((5, 3), np.nan) if k % 37 == 5 else _positions(plant)
                if rehearse:
                    ctrl.rehearse(k * 0.01, y)
                u = ctrl.step(k * 0.01, y)
                if rehearse:
                    ctrl.rehearse((k + 1) * 0.01, y)
                xs.append(ctrl.controller.x_hat.copy())
                us.append(u)
                plant.step(u)
        runs.append((np.array(xs), np.array(us)))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert np.ptp(runs[0][1], axis=0).max() > 0      # the inputs moved


def test_a_robots_jittery_clock_still_replans(store, linear_pwa):
    """Steps that skip a tick (a robot's clock) replan at the next one, not never."""
    plant = ModelPlant(linear_pwa, 0.01, 0.0, 0)
    with controller_for(store, "toy", "tpwl") as ctrl:
        ctrl.reset()
        for t in np.arange(0.0, 1.0, 0.03):      # every third tick only
            ctrl.step(t, _positions(plant))
        # 0.1 s between plans: one at t = 0 and at the first step past each 0.1 s.
        assert ctrl.stats.replans == 10


# ---------------------------------------------------------------------- faults
@pytest.mark.parametrize("y, problem", [
    (np.full((5, 3), np.nan), r"point 0 coordinate x is nan"),
    (np.zeros((4, 3)), r"expected the positions of 5 point\(s\), shape \(5, 3\) or \(15,\)"),
    ("markers", r"not an array of numbers"),
    ([[1.0, 2.0], [3.0]], r"not an array of numbers"),
])
def test_a_bad_measurement_is_rejected_and_the_estimate_propagates(store, linear_pwa, y,
                                                                   problem):
    plant = ModelPlant(linear_pwa, 0.01, 0.0, 0)
    with controller_for(store, "toy", "tpwl") as ctrl:
        ctrl.reset()
        for k in range(5):
            u = ctrl.step(k * 0.01, _positions(plant))
            plant.step(u)
        inner = ctrl.controller
        x, u_prev, P = inner.x_hat.copy(), inner._u_prev.copy(), inner.estimator.P.copy()
        u = ctrl.step(0.05, y)
        assert ctrl.status == "error" and re.search(problem, ctrl.message)
        assert ctrl.stats.rejected == 1
        assert np.all(np.isfinite(u)) and np.all(u >= 0) and np.all(u <= 6000.0)
        # No update: the estimate is the PWA prediction from the last one, its covariance
        # grown by the process noise.
        dm = linear_pwa.rate(0.01)
        i = linear_pwa.nearest(x)
        np.testing.assert_allclose(inner.x_hat, dm.A[i] @ x + dm.B[i] @ u_prev + dm.d[i],
                                   rtol=1e-12, atol=1e-12)
        assert np.trace(inner.estimator.P) > np.trace(P)
        ctrl.step(0.06, _positions(plant))
        assert ctrl.status == "ok" and ctrl.stats.rejected == 1


@pytest.mark.parametrize("on_stale", ["zero", "hold"])
def test_no_valid_measurement_for_stale_after_holds_the_safe_inputs(tmp_path, store,
                                                                   linear_pwa, on_stale):
    _config(tmp_path, control=f'stale_after = 0.05\non_stale = "{on_stale}"\nu_min = 10.0\n')
    plant = ModelPlant(linear_pwa, 0.01, 0.0, 0)
    with controller_for(store, "toy", "tpwl") as ctrl:
        ctrl.reset()
        for k in range(60):
            u_last = ctrl.step(k * 0.01, _positions(plant))
            plant.step(u_last)
        statuses, us = [], []
        for k in range(60, 70):
            us.append(ctrl.step(k * 0.01, np.full((5, 3), np.nan)))
            statuses.append(ctrl.status)
        # 0.05 s after the last valid one (t = 0.59 s): held from t = 0.65 s.
        assert statuses == ["error"] * 5 + ["held"] * 5
        assert "no valid measurement for 0.100 s (control.stale_after = 0.05 s)" in ctrl.message
        # Held: the last input applied (the feedback's, on the propagated estimate), or
        # zero, within the limits.
        expected = us[4] if on_stale == "hold" else np.full(4, 10.0)
        for u in us[5:]:
            np.testing.assert_array_equal(u, expected)
        np.testing.assert_array_equal(ctrl.safe_inputs(), expected)
        assert ctrl.stats.held == 5 and ctrl.stats.rejected == 10
        ctrl.step(0.70, _positions(plant))
        assert ctrl.status == "ok"


class _Failing:
    """Wraps a controller's ``make_plan``: raises (or sleeps) on the calls asked for."""

    def __init__(self, make_plan, fail_from: int | None = None, sleep: float = 0.0) -> None:
        self.make_plan, self.fail_from, self.sleep = make_plan, fail_from, sleep
        self.calls = 0
        self.threads: set[str] = set()

    def __call__(self, req):
        self.calls += 1
        self.threads.add(threading.current_thread().name)
        if self.sleep:
            time.sleep(self.sleep)
        if self.fail_from is not None and self.calls >= self.fail_from:
            raise np.linalg.LinAlgError("singular matrix")
        return self.make_plan(req)


def test_an_exception_in_the_planner_keeps_the_previous_plan_then_holds(store, linear_pwa):
    plant = ModelPlant(linear_pwa, 0.01, 0.0, 0)
    with controller_for(store, "toy", "tpwl") as ctrl:
        inner = ctrl.controller
        inner.make_plan = _Failing(inner.make_plan, fail_from=3)
        ctrl.reset()
        statuses, messages = [], []
        for k in range(40):
            u = ctrl.step(k * 0.01, _positions(plant))
            statuses.append(ctrl.status)
            messages.append(ctrl.message)
            plant.step(u)
        # Plans at 0, 0.1 s; the one of 0.2 s and 0.3 s fail: the plan of 0.1 s stays, the
        # feedback runs on it until it is 0.1 + 0.1 s (stale_after) past due.
        assert ctrl.plan.t0 == pytest.approx(0.1)
        assert ctrl.stats.fallbacks == 2 and ctrl.stats.replans == 2
        assert statuses[20] == "error" and statuses[30] == "error"
        assert statuses[21:30] == ["ok"] * 9
        assert statuses[31:] == ["held"] * 9
        assert messages[30] == ("the planner failed, the previous plan stays: LinAlgError: "
                                "singular matrix")
        assert messages[31].startswith("the plan in force is 0.210 s old (replanning every "
                                       "0.1 s; control.stale_after = 0.1 s)")


def _faulty_copy(root: str, pid_file: str | None = None, sleep: float = 0.0,
                 fail: tuple[float, float] = (np.inf, np.inf)):
    """The planner process's copy of the ``toy`` TPWL controller, its ``make_plan`` slowed
    down by ``sleep`` s and raising for plans starting in ``[fail[0], fail[1])``; it writes
    the process id it runs in to ``pid_file``."""
    ctrl = controller_for(root, "toy", "tpwl").controller
    make_plan = ctrl.make_plan

    def plan(req):
        if pid_file:
            Path(pid_file).write_text(str(os.getpid()))
        time.sleep(sleep)
        if fail[0] <= req.t < fail[1]:
            raise np.linalg.LinAlgError("singular matrix")
        return make_plan(req)

    ctrl.make_plan = plan
    return ctrl


def _realtime(store, **faults) -> RobotController:
    """The ``toy`` TPWL controller in real-time mode, its planner process's copy faulty."""
    base = controller_for(store, "toy", "tpwl")
    return RobotController(base.controller, base.kind, base.inputs, base.settings,
                           base.n_measured, functools.partial(_faulty_copy, str(store.root),
                                                              **faults))


def test_realtime_plans_in_a_process_beside_the_feedback_and_never_waits(tmp_path, store,
                                                                         linear_pwa, gone):
    """A plan costing 30 ms (3 feedback periods) delays no step: they apply the plan in
    force, which the planner process replaces when it is done (from where it stands)."""
    plant = ModelPlant(linear_pwa, 0.01, 0.1 ** 0.5, 0)
    pid_file = tmp_path / "planner.pid"
    with _realtime(store, pid_file=str(pid_file), sleep=0.03) as ctrl:
        worker = ctrl._planner.pid
        tips, _ = _drive(ctrl, plant, 300, pace=True)
        assert int(pid_file.read_text()) == worker != os.getpid()
        assert max(ctrl.stats.step_s) < 0.02
        assert ctrl.stats.replans >= 25 and ctrl.stats.fallbacks == 0
        assert min(ctrl.stats.solve_s) >= 0.03
        # Before the first plan is in: held; late plans are used from their start on.
        assert ctrl.stats.held >= 3
        assert ctrl.plan_age(2.99) >= 0.03
        target = np.clip(ctrl.controller.reference(np.arange(300) * 0.01), *ctrl.settings.box)
        mse = float(np.mean(np.sum((tips - target) ** 2, axis=1)[150:]))
        assert mse < 0.1
    assert gone(worker)


def test_realtime_plans_are_those_of_the_controller_itself(store, linear_pwa):
    """The planner process's copy, built anew from the store, makes from the requests it is
    sent the very plans (to the last bit) the controller itself makes from them; the
    requests are those of the synchronous mode."""
    plant = ModelPlant(linear_pwa, 0.01, 0.1 ** 0.5, 0)
    with controller_for(store, "toy", "tpwl", realtime=True) as ctrl:
        sent = []
        send = ctrl._planner._send
        ctrl._planner._send = lambda generation, req: (sent.append(req), send(generation, req))
        _drive(ctrl, plant, 100, pace=True)
        adopted = ctrl.controller.plans
        assert len(adopted) == len(sent) >= 8
    # As the synchronous mode: the first plan from the estimate, the next ones from the
    # state the plan in force (the one before) predicts for their start.
    for before, req in zip(adopted[:-1], sent[1:], strict=True):
        knots = int(round((req.t - before.t0) / before.dt))
        np.testing.assert_array_equal(req.x0, before.X[knots])
    same = controller_for(store, "toy", "tpwl").controller
    for req, plan in zip(sent, adopted, strict=True):
        mine, _ = same.make_plan(req)
        assert mine.t0 == plan.t0
        np.testing.assert_array_equal(mine.U, plan.U)
        np.testing.assert_array_equal(mine.X, plan.X)
        np.testing.assert_array_equal(mine.position, plan.position)


def test_realtime_planner_failures_are_fallbacks_and_the_worker_lives_on(store, linear_pwa):
    plant = ModelPlant(linear_pwa, 0.01, 0.0, 0)
    with _realtime(store, fail=(0.05, 0.6)) as ctrl:
        _drive(ctrl, plant, 60, pace=True)
        assert ctrl.stats.replans == 1 and ctrl.stats.fallbacks >= 4
        assert ctrl.status == "held" and ctrl._planner.alive
        for k in range(60, 90):
            ctrl.step(k * 0.01, _positions(plant))
            time.sleep(0.01)
        assert ctrl.status == "ok" and ctrl.stats.replans >= 2


def test_a_planner_process_that_dies_leaves_the_plan_in_force_then_holds(store, linear_pwa):
    plant = ModelPlant(linear_pwa, 0.01, 0.0, 0)
    with controller_for(store, "toy", "tpwl", realtime=True) as ctrl:
        _drive(ctrl, plant, 30, pace=True)
        assert ctrl.status == "ok" and ctrl.stats.replans >= 2
        os.kill(ctrl._planner.pid, signal.SIGKILL)
        # Dead once all its threads are (a zombie leader is not yet): reaped here.
        assert ctrl._planner._proc.wait(10) == -signal.SIGKILL
        statuses, messages = [], []
        for k in range(30, 60):
            u = ctrl.step(k * 0.01, _positions(plant))
            assert np.all(np.isfinite(u)) and np.all((u >= 0) & (u <= 6000.0))
            statuses.append(ctrl.status)
            messages.append(ctrl.message)
            plant.step(u)
        # The plan in force carries the feedback until it is a period plus stale_after old.
        assert "error" in statuses and statuses[-1] == "held"
        assert "the planner process stopped" in messages
        assert messages[-1].startswith("the plan in force is")
        assert not ctrl._planner.alive


def test_closing_ends_the_planner_process(store, gone):
    ctrl = controller_for(store, "toy", "tpwl", realtime=True)
    worker = ctrl._planner.pid
    # Running, below the feedback process: nicer, and without a real-time policy.
    from softrom.runtime.planner import NICENESS

    assert os.getpriority(os.PRIO_PROCESS, worker) == min(
        19, os.getpriority(os.PRIO_PROCESS, 0) + NICENESS)
    assert os.sched_getscheduler(worker) == os.SCHED_OTHER
    # and off the core the feedback keeps to itself
    from softrom.runtime.planner import core_split

    assert os.sched_getaffinity(worker) == set(core_split()[1])
    ctrl.close()
    assert gone(worker, within=0.5)
    ctrl.close()                            # twice is harmless


def test_a_recipe_that_cannot_build_the_controller_is_named(store):
    from softrom.runtime.planner import PlannerError

    base = controller_for(store, "toy", "tpwl")
    recipe = functools.partial(controller_for, str(store.root), "no-such-ref", "tpwl")
    with pytest.raises(PlannerError, match=r"could not build the controller: .*no-such-ref"):
        RobotController(base.controller, base.kind, base.inputs, base.settings,
                        base.n_measured, recipe)
    with pytest.raises(PlannerError, match=r"does not pickle"):
        RobotController(base.controller, base.kind, base.inputs, base.settings,
                        base.n_measured, lambda: base.controller)


def test_a_koopman_plan_carries_its_filters_offset_to_the_planner():
    """The Koopman filter's tip offset is estimated in the feedback: a copy of the controller
    that never ran (the planner process's) makes from the request the very plan the
    controller itself makes."""
    from softrom.stages import koopman as stage
    from test_koopman_log import NoisyTip, recording

    p, u = recording()
    model = stage.fit_koopman([stage.resample(p, u, 5)], dt=0.05, degree=1,
                              holdout_fraction=0.0, past_input=False)
    s = ControlSettings(noise_std=0.3, settle_time=0.0, duration=2.0, track=("x", "z"),
                        x_bounds=(-1e3, 1e3), y_bounds=(-1e3, 1e3),
                        z_bounds=(-1e3, 1e3)).for_robot([1.0, 1.0], lower=[-1.0, -1.0])
    ref = make_task("setpoint", {"center_x": 110.0, "center_y": -290.0, "center_z": 85.0},
                    track=("x", "z"))

    def made():
        from softrom.runtime.controller import KoopmanController

        return KoopmanController(model, s, ref, np.arange(3, 6),
                                 (s.koopman_process_std, s.koopman_offset_std))

    ctrl, copy = made(), made()
    plant = NoisyTip()
    plant.reset()
    requests = 0
    for k in range(100):
        ctrl.observe(k * 0.01, plant.measure())
        req = ctrl.request(k * 0.01)
        if req is not None:
            requests += 1
            plan, _ = ctrl.make_plan(req)
            theirs, _ = copy.make_plan(req)
            np.testing.assert_array_equal(theirs.U, plan.U)
            np.testing.assert_array_equal(theirs.position, plan.position)
            ctrl.adopt(plan, _)
        plant.step(ctrl.apply(k * 0.01))
    assert requests == 20
    assert np.abs(ctrl.qp.p_ref - ctrl.p_ref).max() > 0.01    # an offset was estimated


# ---------------------------------------------------------------------- a robot from its log
@pytest.fixture
def log_store(tmp_path, publish_artifact):
    """A store whose ref ``logbot`` is an SSM fitted on a log (no basis), its config a
    ``[log]`` table of two inputs."""
    from test_ssmr import EE_EQ, oscillator_ssm

    model = oscillator_ssm()
    s = Store(tmp_path / "store")
    arrays = {"V": model.V, "W": model.W, "R": model.R, "B": model.B,
              "exponents": model.exponents, "y_eq": model.y_eq, "ee_equilibrium": EE_EQ,
              "ee_range": np.stack([EE_EQ - 50.0, EE_EQ + 50.0])}
    attrs = {"dt": 0.01, "delays": 0, "n_out": 3, "state_bound": 1e6,
             "robot_digest": "log:0123", "end_effector": -1, "inputs": ["left", "right"]}
    key = publish_artifact(s, "ssm", arrays, attrs, {})
    return s, key, model


BOX = "x_bounds = [-100.0, 100.0]\ny_bounds = [-100.0, 100.0]"


def _log_config(folder: Path, control: str, task: dict) -> Path:
    path = folder / "logbot.toml"
    lines = ["[log]", 'decays = ["decays/*.csv"]', 'inputs = ["left", "right"]',
             'tip = ["x", "y", "z"]', "[control]", BOX, control, "[task]"]
    lines += [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {float(v)!r}"
              for k, v in task.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_log_built_model_by_ref_name_builds_its_controller(tmp_path, log_store):
    """No basis: the tip is the whole measurement; the ref name resolves to its stages."""
    from softrom.runtime.experiment import build_controller
    from test_ssmr import reachable_setpoint

    s, key, model = log_store
    s.write_ref("logbot", {"ssm": key})
    _, task = reachable_setpoint(model)
    settings = ControlSettings(x_bounds=(-100.0, 100.0), y_bounds=(-100.0, 100.0)
                               ).for_robot([2000.0, 2000.0])
    ctrl = build_controller("ssmr", s, "logbot", settings, make_task("setpoint", task))
    np.testing.assert_array_equal(ctrl.rows, np.arange(3, 6))


def test_controller_for_drives_a_robot_known_from_its_log(tmp_path, log_store):
    from test_ssmr import EE_EQ, reachable_setpoint

    s, key, model = log_store
    target, task = reachable_setpoint(model)
    s.write_ref("logbot", {"ssm": key},
                config=str(_log_config(tmp_path, "u_max = 2000.0", task)))
    with controller_for(s, "logbot", "ssmr") as ctrl:
        assert ctrl.inputs == ("left", "right") and ctrl.n_measured == 1
        np.testing.assert_array_equal(ctrl.u_max, [2000.0, 2000.0])
        ctrl.reset()
        x = np.zeros(2)
        for k in range(300):
            u = ctrl.step(k * 0.01, model.output(x) + EE_EQ)    # the tip, (3,) mm
            x = model.rollout(x, u[None], 0.01)[-1]
        # The setpoint the inputs (1000, 1200) mN hold, 34 mm from rest: reached within 1 %
        # of the move (the input weight keeps it a little short), as the simulated loop does.
        move = np.linalg.norm(target - EE_EQ[:2])
        assert np.linalg.norm((model.output(x) + EE_EQ)[:2] - target) < 0.01 * move
        assert ctrl.status == "ok" and ctrl.stats.replans == 150


def test_a_robot_known_from_its_log_must_name_its_input_limits(tmp_path, log_store):
    s, key, model = log_store
    s.write_ref("logbot", {"ssm": key}, config=str(_log_config(tmp_path, "", {})))
    with pytest.raises(SettingsError, match=r"control.u_max: .*logbot.toml is known from its "
                                            r"log only: set control.u_max"):
        controller_for(s, "logbot", "ssmr")


def test_a_registered_controller_that_plans_inside_its_call_is_driven_whole(store):
    """A controller of only ``__call__`` (a future kind, a user's) works synchronously."""
    from softrom.runtime.controller import ControllerBase
    from softrom.runtime.controllers import CONTROLLERS, ControllerSpec, register

    class Hold(ControllerBase):
        name = "hold"

        @property
        def estimate(self):
            return np.zeros(0)

        def reset(self):
            self.calls, self.plans, self.seen = [], [], []

        def __call__(self, t, y):
            self.seen.append(np.array(y))
            return np.full(self.m, 7000.0)          # above the limit: clipped

    tpwl = CONTROLLERS["tpwl"]
    register(ControllerSpec("hold", "Hold", "tab:brown", tpwl.model_stages, tpwl.load,
                            lambda m, ref: Hold(m.settings, ref, m.n_inputs)))
    try:
        with pytest.raises(ValueError, match=r"'hold' plans inside its call .*realtime=False"):
            controller_for(store, "toy", "hold", realtime=True)
        with controller_for(store, "toy", "hold") as ctrl:
            ctrl.reset()
            y = np.arange(15.0).reshape(5, 3)
            np.testing.assert_array_equal(ctrl.step(0.0, y), np.full(4, 6000.0))
            assert ctrl.status == "ok" and ctrl.plan is None
            ctrl.step(0.01, np.full(15, np.inf))    # rejected: the last valid one is given
            assert ctrl.status == "error" and ctrl.stats.rejected == 1
            inner = ctrl.controller.inner
            np.testing.assert_array_equal(inner.seen[1], y.ravel())
    finally:
        CONTROLLERS.unregister("hold")


def test_a_log_configs_control_settings_take_the_logged_input_range(tmp_path):
    """``Config.control_settings()`` of a robot known from its log (no ``[robot]``):
    ``u_max`` is each input's largest logged value."""
    from softrom.pipeline.config import load_config

    def episode(path: Path, u: np.ndarray, p: np.ndarray) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        rows = [",".join(f"{v:.6g}" for v in row) for row in np.c_[u, p]]
        path.write_text("\n".join(["a,b,x,y,z", *rows]) + "\n")

    t = np.arange(200) * 0.01
    for k in range(3):
        u = np.zeros((200, 2))
        u[0] = [100.0 * (k + 1), 50.0]
        episode(tmp_path / "decays" / f"d{k}.csv", u,
                np.c_[5 * np.exp(-t) * np.cos(10 * t), 3 * np.exp(-t), 100 + 0 * t])
    for k in range(2):
        episode(tmp_path / "runs" / f"r{k}.csv",
                np.c_[200 + 100 * np.sin(t + k), 80 + 20 * np.cos(t)],
                np.c_[np.sin(t), np.cos(t), 100 + 0 * t])
    config = tmp_path / "bot.toml"
    config.write_text('[log]\ndecays = ["decays/*.csv"]\nruns = ["runs/*.csv"]\n'
                      'length_unit = "mm"\ninputs = ["a", "b"]\ntip = ["x", "y", "z"]\n')
    u_max = load_config(config).control_settings().u_max
    assert u_max == pytest.approx((300.0, 100.0), abs=1e-3)


def test_koopman_takes_the_tip_from_the_measured_positions(tmp_path, linear_pwa, publish_model,
                                                           publish_artifact, tiny_digest):
    """Positions only: the tip's rows are those of q, the end effector's among the measured
    nodes (the first of five here), not of [v; q]."""
    s = Store(tmp_path / "store")
    p, m = 11, 4
    exps = np.zeros((p, 10), dtype=np.int64)
    for i in range(1, 11):
        exps[i, i - 1] = 1
    koop = publish_artifact(s, "koopman", {
        "A": 0.5 * np.eye(p), "B": np.full((p, m), 1e-6), "exponents": exps,
        "scale_center": np.zeros(10), "scale_half_range": np.full(10, 100.0),
        "position_index": np.arange(1, 4)}, {"dt": 0.05, "robot_digest": tiny_digest}, {})
    keys = publish_model(s, linear_pwa, "toy", digest=tiny_digest, extra={"koopman": koop})
    s.write_ref("toy", {**keys, "koopman": koop}, config=str(_config(tmp_path)))
    with controller_for(s, "toy", "koopman") as ctrl:
        np.testing.assert_array_equal(ctrl.controller.rows, [0, 1, 2])
        ctrl.reset()
        y = np.arange(15.0).reshape(5, 3)
        u = ctrl.step(0.0, y)
        np.testing.assert_array_equal(ctrl.controller.estimate, [0.0, 1.0, 2.0])
        assert ctrl.status == "ok" and ctrl.stats.replans == 1
        assert np.all(u >= 0) and np.all(u <= 6000.0)
        # A plan every koopman dt = 5 feedback steps.
        for k in range(1, 10):
            ctrl.step(0.01 * k, y)
        assert ctrl.stats.replans == 2 and ctrl.plan.t0 == pytest.approx(0.05)


def test_the_feedback_core_is_the_last_one_and_the_rest_the_others():
    from softrom.runtime.planner import core_split, on_cores

    allowed = sorted(os.sched_getaffinity(0))
    feedback, rest = core_split()
    if len(allowed) == 1:
        assert feedback == rest == set(allowed)
    else:
        assert feedback == {allowed[-1]} and rest == set(allowed[:-1])
    with on_cores(frozenset(allowed[:1])):
        assert os.sched_getaffinity(0) == {allowed[0]}
        # a thread started inside runs on the same cores
        seen = []
        thread = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))
        thread.start()
        thread.join()
        assert seen == [{allowed[0]}]
        assert core_split() == ({allowed[0]}, {allowed[0]})
    assert sorted(os.sched_getaffinity(0)) == allowed
