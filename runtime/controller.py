"""Receding-horizon controllers: TPWL + SCP (the paper's), ROMPC and Koopman MPC baselines.

A controller (:class:`Controller`) is called once per feedback step with the time and the
(noisy) measurement and returns the cable tensions to apply over the next step. Before
``settle_time`` it applies zero input (the robot settles; the estimator already runs).
:class:`ControllerBase` holds what every controller shares (settings, reference, the
statistics of its OCP calls, its plans, the feedback clock); the registry that names each
controller and the model it needs is :mod:`softrom.runtime.controllers`.

A call is four parts, which :class:`~softrom.runtime.realtime.RobotController` also runs
apart (the plan in a worker thread, beside the feedback): ``observe(t, y)`` (the estimator;
``y = None``: no valid measurement, the estimate only propagates), ``request(t)`` (what a
plan due at ``t`` starts from, or ``None``), ``make_plan(request)`` (the OCP: it touches
nothing but the solver's own state), ``adopt(plan, record)`` and ``apply(t)`` (the input
from the plan in force); ``applied(u)`` says what input the robot really got.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from softrom.core.koopman import KoopmanModel
from softrom.core.riccati import observer_gain
from softrom.runtime.estimator import EKF, Luenberger
from softrom.runtime.model import ReducedModel
from softrom.runtime.scp import SCP, SCPResult, TrackingQP, _Rollout
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import Reference

__all__ = ["CallRecord", "Controller", "ControllerBase", "HeldInputController",
           "KoopmanController", "MPCController", "Plan", "PlanRequest", "rompc_controller",
           "tpwl_controller"]


@dataclass
class CallRecord:
    """Statistics of one OCP solve (times in s)."""

    t: float
    scp_iterations: int
    qp_iterations: int
    qp_seconds: float
    wall_seconds: float
    converged: bool
    fallback: bool
    qp_failures: int
    rejected: int
    predicted_violation: float

    @classmethod
    def from_scp(cls, t: float, r: SCPResult, wall: float) -> CallRecord:
        """Record of an SCP call; ``wall`` is the whole controller call."""
        return cls(t, r.scp_iterations, r.qp_iterations, r.qp_seconds, wall, r.converged,
                   r.fallback, r.qp_failures, r.rejected, r.predicted_violation)


@dataclass
class Plan:
    """A planned trajectory: knots at ``t0 + j dt``.

    Attributes
    ----------
    t0 : float
    dt : float
    X : ndarray, shape (T + 1, n) (Koopman: lifted states)
    U : ndarray, shape (T, m)
    position : ndarray, shape (T + 1, k)
        Planned tracked end-effector coordinates (mm), in the order of ``control.track``.
    """

    t0: float
    dt: float
    X: np.ndarray
    U: np.ndarray
    position: np.ndarray

    @property
    def times(self) -> np.ndarray:
        """The knots' times (T + 1,), s: ``U[j]`` is applied from ``times[j]``."""
        return self.t0 + self.dt * np.arange(len(self.X))


@dataclass
class PlanRequest:
    """What one plan starts from: a snapshot, so the plan can be made in another thread.

    Attributes
    ----------
    t : float
        The plan's start time t0 (s).
    x0 : ndarray
        The state it starts from (reduced, lifted or the SSM's), copied.
    guess : ndarray, shape (T, m)
        Warm start of the inputs (the shifted plan in force), mN.
    extra : dict
        What else the controller's plan needs (copies).
    """

    t: float
    x0: np.ndarray
    guess: np.ndarray
    extra: dict = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """What the closed loop (:func:`~softrom.runtime.closed_loop.run_closed_loop`), the stored
    runs and the plots need of a controller.

    Attributes
    ----------
    name : str
        The controller's kind (its registry name, :data:`softrom.runtime.controllers.CONTROLLERS`).
    m : int
        Number of inputs.
    settings : ControlSettings
        The settings it runs with (those of the run).
    calls : list of CallRecord
        One record per OCP solve since :meth:`reset`.
    plans : list of Plan
        One plan per OCP solve since :meth:`reset`.
    """

    name: str
    m: int
    settings: ControlSettings
    calls: list[CallRecord]
    plans: list[Plan]

    @property
    def estimate(self) -> np.ndarray:
        """The controller's current state estimate, shape (e,)."""

    def reset(self) -> None:
        """Forget the estimate, the plans and the statistics (before a run)."""

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        """Input (m,) to apply over [t, t + feedback_dt] given the measurement ``y`` at t."""


class ControllerBase:
    """Shared state and helpers of the controllers: settings, reference, statistics, clock.

    Parameters
    ----------
    settings : ControlSettings
    reference : Reference
    n_inputs : int
        m, the number of inputs.
    """

    name = "controller"

    def __init__(self, settings: ControlSettings, reference: Reference, n_inputs: int) -> None:
        self.settings = settings
        self.reference = reference
        self.m = n_inputs
        self.calls: list[CallRecord] = []
        self.plans: list[Plan] = []
        self._start_tick = int(round(settings.settle_time / settings.feedback_dt))
        self._next_tick = self._start_tick
        self.plan: Plan | None = None

    def _tick(self, t: float) -> int:
        """The feedback step of time ``t`` (s)."""
        return int(round(t / self.settings.feedback_dt))

    def _targets(self, t0: float) -> np.ndarray:
        """The reference at the OCP knots from ``t0``, shape (horizon + 1, k) (mm)."""
        s = self.settings
        return self.reference(t0 + s.dt * np.arange(s.horizon + 1))

    @staticmethod
    def _shift(U: np.ndarray, k: int) -> np.ndarray:
        """``U`` advanced by ``k`` rows (at most its length), its last row repeated."""
        k = min(max(int(k), 0), len(U))
        return np.concatenate([U[k:], np.repeat(U[-1:], k, axis=0)])

    def _due(self, k: int, period: int) -> bool:
        """Whether a plan is due at feedback step ``k``: plans fall every ``period`` steps
        from the first; a clock that skips the step one falls on (a robot's) plans at its
        next step instead of never."""
        if k < self._next_tick:
            return False
        self._next_tick += period * ((k - self._next_tick) // period + 1)
        return True

    @staticmethod
    def _knot(t: float, plan: Plan) -> int:
        """The knot of ``plan`` in force at time ``t`` (0 .. T - 1)."""
        j = int(np.floor((t - plan.t0) / plan.dt + 1e-9))
        return min(max(j, 0), len(plan.U) - 1)

    def adopt(self, plan: Plan, record: CallRecord) -> None:
        """Put ``plan`` in force and record its call."""
        self.plan = plan
        self.plans.append(plan)
        self.calls.append(record)


class HeldInputController(ControllerBase):
    """A controller that applies its plan's inputs as they are, without a feedback gain:
    the input of the plan step the time falls in, saturated. ``_U`` is the plan in force
    (the next request's warm start) and ``_u_hold`` the input the robot got last, which the
    model's prediction holds."""

    def adopt(self, plan: Plan, record: CallRecord) -> None:
        """Put ``plan`` in force; its first input is held."""
        super().adopt(plan, record)
        self._U = plan.U
        self._u_hold = np.clip(plan.U[0], self.settings.u_min, self.settings.u_upper)

    def apply(self, t: float) -> np.ndarray:
        """The plan's input of the plan step ``t`` falls in, saturated."""
        s = self.settings
        return np.clip(self.plan.U[self._knot(t, self.plan)], s.u_min, s.u_upper)

    def applied(self, u: np.ndarray) -> None:
        """The input the robot got over the last step."""
        self._u_hold = np.asarray(u, dtype=float)


class MPCController(ControllerBase):
    """Output-feedback MPC on a reduced model (docs/method.md, receding horizon and feedback).

    OCP every ``replan_steps`` OCP steps (first from the estimate, then from the planned
    state), plan interpolated to the feedback rate, ``u = u* + G (x_hat - x*)`` with the
    gain of the point nearest to x*, saturated to ``[u_min, u_max]`` (per cable when
    ``u_max`` holds one limit per cable).

    Parameters
    ----------
    model : ReducedModel
    settings : ControlSettings
    reference : Reference
    estimator : EKF or Luenberger
        Fed the measurement ``y`` as the closed loop gives it (its rows of ``C_y``).
    trust_region : bool
        SCP with trust region (TPWL) or one QP per replan (ROMPC).
    name : str
    """

    def __init__(self, model: ReducedModel, settings: ControlSettings, reference: Reference,
                 estimator: EKF | Luenberger, trust_region: bool = True,
                 name: str = "tpwl") -> None:
        super().__init__(settings, reference, model.n_inputs)
        self.model = model
        self.name = name
        self.estimator = estimator
        self.scp = SCP(model, settings, trust_region=trust_region)
        # On the PWA model the whole input, the gain of the point nearest to the plan
        # included, is one compiled call of the SCP's kernels (the same input as numpy's
        # arithmetic, without the interpreter's cost at every feedback step); another model
        # schedules its own gain.
        rollout = self.scp._rollout
        pwa = isinstance(rollout, _Rollout) and type(model).gain is ReducedModel.gain
        self._feedback = rollout.feedback if pwa else None
        if pwa:
            m = model.n_inputs
            self._gains = np.ascontiguousarray(model.gains, dtype=float)
            self._lo = np.broadcast_to(np.asarray(settings.u_min, dtype=float), (m,)).copy()
            self._hi = np.broadcast_to(np.asarray(settings.u_upper, dtype=float), (m,)).copy()
        self._u_prev: np.ndarray | None = None
        self.x_hat = np.zeros(model.n_state)

    def reset(self) -> None:
        """Forget the plan, the statistics and the estimate."""
        self.estimator.reset()
        self.plan, self._u_prev = None, None
        self.calls, self.plans = [], []
        self._next_tick = self._start_tick

    @property
    def estimate(self) -> np.ndarray:
        """Estimated end effector [v; q] (6,)."""
        return self.model.output(self.x_hat)

    def observe(self, t: float, y: np.ndarray | None) -> None:
        """Estimator step with the input applied over the last step and ``y`` (``None``:
        predict only)."""
        self.x_hat = self.estimator.update(y, self._u_prev)

    def request(self, t: float) -> PlanRequest | None:
        """The plan due at ``t``, if one is: every ``replan_steps`` OCP steps.

        The first starts from the estimate; the next ones from the state the plan in force
        predicts for ``t``, warm-started from its inputs from ``t`` on.
        """
        s = self.settings
        if not self._due(self._tick(t), s.replan_steps * s.substeps):
            return None
        if self.plan is None:
            return PlanRequest(t, self.x_hat.copy(), np.zeros((s.horizon, self.m)))
        knots = int(round((t - self.plan.t0) / s.dt))
        return PlanRequest(t, self.plan.X[min(knots, s.horizon)], self._shift(self.plan.U, knots))

    def make_plan(self, req: PlanRequest) -> tuple[Plan, CallRecord]:
        """SCP from ``req``: the plan and the record of its call."""
        s = self.settings
        t_call = time.perf_counter()
        res = self.scp.solve(req.x0, self._targets(req.t), req.guess)
        plan = Plan(req.t, s.dt, res.X, res.U, self.model.output(res.X)[:, self.scp.rows])
        return plan, CallRecord.from_scp(req.t, res, time.perf_counter() - t_call)

    def apply(self, t: float) -> np.ndarray:
        """``u* + G (x_hat - x*)`` from the plan in force at ``t``, saturated
        (:meth:`input_at`); the estimator predicts with it."""
        self._u_prev = self.input_at(t)
        return self._u_prev

    def input_at(self, t: float) -> np.ndarray:
        """The input :meth:`apply` gives at ``t`` with the estimate as it stands, changing
        nothing."""
        s, plan = self.settings, self.plan
        tau = (t - plan.t0) / s.dt
        j = min(int(np.floor(tau + 1e-9)), s.horizon - 1)
        a = tau - j
        if a > 1.0:     # a plan older than its horizon holds its last knot
            a = 1.0
        if self._feedback is not None:
            return self._feedback(plan.X, plan.U, j, a, self.x_hat, self._gains, self._lo,
                                  self._hi)
        x_star = (1 - a) * plan.X[j] + a * plan.X[j + 1]
        u_next = plan.U[min(j + 1, s.horizon - 1)]
        u_star = (1 - a) * plan.U[j] + a * u_next
        u = u_star + self.model.gain(x_star) @ (self.x_hat - x_star)
        return np.clip(u, s.u_min, s.u_upper)

    def applied(self, u: np.ndarray) -> None:
        """The input the robot got over the last step (the estimator predicts with it, and
        prepares the next update with it now, before the next measurement comes)."""
        self._u_prev = np.asarray(u, dtype=float)
        self.estimator.prepare(self._u_prev)

    def __call__(self, t: float, y: np.ndarray | None) -> np.ndarray:
        """Input to apply over [t, t + feedback_dt] given the measurement ``y`` at t."""
        self.observe(t, y)
        if self._tick(t) < self._start_tick:
            u = np.zeros(self.m)
        else:
            req = self.request(t)
            if req is not None:
                self.adopt(*self.make_plan(req))
            u = self.apply(t)
        self._u_prev = u
        return u


def tpwl_controller(model: ReducedModel, settings: ControlSettings, reference: Reference,
                    measured_rows: np.ndarray | None = None) -> MPCController:
    """The paper's controller: SCP on the PWA model, EKF, scheduled LQR gains.

    ``measured_rows``: the rows of ``y = C_y x + y_ref`` the measurement holds (default all,
    [v; q] of the measured nodes; the positions alone: the EKF estimates the velocities).
    """
    ekf = EKF(model, settings.feedback_dt, settings.noise_std ** 2, rows=measured_rows)
    return MPCController(model, settings, reference, ekf, trust_region=True, name="tpwl")


def rompc_controller(model: ReducedModel, settings: ControlSettings, reference: Reference,
                     observer_gain: np.ndarray, measured_rows: np.ndarray | None = None
                     ) -> MPCController:
    """ROMPC baseline: one-point linear model, one QP per replan, Luenberger observer.

    The observer gain is designed for the whole measurement [v; q]; with ``measured_rows``
    (the positions alone) the estimator is the Kalman filter of the linear model on them.
    """
    if model.n_points != 1:
        raise ValueError(f"ROMPC needs a one-point (linear) model, got {model.n_points} points")
    if measured_rows is None:
        obs: EKF | Luenberger = Luenberger(model, settings.feedback_dt, observer_gain)
    else:
        obs = EKF(model, settings.feedback_dt, settings.noise_std ** 2, rows=measured_rows)
    return MPCController(model, settings, reference, obs, trust_region=False, name="rompc")


class KoopmanController(HeldInputController):
    """Koopman MPC baseline: lifted linear model, a QP every ``model.dt``, input held.

    The state is the lift of the measured (noisy) end-effector position, no estimator, no
    feedback (the paper's); or, with ``state_filter``, a steady-state Kalman filter's
    estimate at every model step of [psi; d] on psi+ = A psi + B u + d0 with the measured
    position C psi + c + d + noise, d a random-walk offset of the tip: the plan starts from
    the filtered psi and tracks C_p psi + c + d (offset-free).

    Parameters
    ----------
    model : KoopmanModel
    settings : ControlSettings
        ``horizon``, weights, bounds; the OCP step is the model's ``dt``;
        ``noise_std`` the filter's measurement noise.
    reference : Reference
    end_effector_rows : ndarray of int, shape (3,)
        Rows of the measurement y holding the end effector's position.
    state_filter : (float, float), optional
        The filter's process noise (mm per model step) on the lifted position and on the
        offset d; ``None``: the measured lift.
    """

    name = "koopman"

    def __init__(self, model: KoopmanModel, settings: ControlSettings, reference: Reference,
                 end_effector_rows: np.ndarray,
                 state_filter: tuple[float, float] | None = None) -> None:
        super().__init__(settings, reference, model.n_inputs)
        self.model = model
        self.rows = np.asarray(end_effector_rows, dtype=np.intp)
        ratio = model.dt / settings.feedback_dt
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"koopman dt = {model.dt:g} s is not a multiple of feedback_dt")
        self.hold = int(round(ratio))
        C, c = model.position_map()
        # The tracked rows of the lifted position map (x, y, z).
        self.C_p, self.p_ref = C[settings.axes], c[settings.axes]
        self.A, self.B, self.d = model.affine()
        s = settings
        lo, hi = s.box
        self.qp = TrackingQP(
            model.n_lifted, model.n_inputs, s.horizon, self.C_p, self.p_ref,
            q_weight=s.q_weight, r_weight=s.r_weight, u_min=s.u_min, u_max=s.u_upper,
            p_lo=lo, p_hi=hi, slack_penalty=s.slack_penalty, eps=s.qp_eps,
            max_iter=s.qp_max_iter, solver=s.qp_solver)
        T = s.horizon
        self._As = np.broadcast_to(self.A, (T,) + self.A.shape)
        self._Bs = np.broadcast_to(self.B, (T,) + self.B.shape)
        self._ds = np.broadcast_to(self.d, (T,) + self.d.shape)
        self.L = None if state_filter is None else self._filter_gain(*state_filter)
        self.reset()

    def _filter_gain(self, process_std: float, offset_std: float) -> np.ndarray:
        """Steady-state Kalman gain on [psi; d] at ``model.dt``: psi+ = A psi + B u + d0,
        the position C psi + c + d, d a random-walk offset of the tip (3,)."""
        p = self.model.n_lifted
        C, _ = self.model.position_map()
        Fa = np.block([[self.A, np.zeros((p, 3))], [np.zeros((3, p)), np.eye(3)]])
        Ca = np.hstack([C, np.eye(3)])
        Q = np.zeros((p + 3, p + 3))
        # Process noise on the lifted position (mm, through the scaling), none on the
        # constant observable.
        rows = self.model.position_index
        Q[rows, rows] = (process_std / self.model.scale_half_range[:3]) ** 2
        Q[p + np.arange(3), p + np.arange(3)] = offset_std ** 2
        R = max(self.settings.noise_std, 1e-3) ** 2 * np.eye(3)
        return observer_gain(Fa, Ca, Q, R)

    def _target_knots(self, t0: float) -> np.ndarray:
        return self.reference(t0 + self.model.dt * np.arange(self.settings.horizon + 1))

    def reset(self) -> None:
        """Forget the held input, previous measurement, plans and statistics."""
        self.calls, self.plans = [], []
        self.plan = None
        self._u_hold = np.zeros(self.m)
        self._p_prev: np.ndarray | None = None
        self._U = np.zeros((self.settings.horizon, self.m))
        self._p_now = np.zeros(3)
        self._z: np.ndarray | None = None
        self.qp.p_ref = self.p_ref
        # Plans fall on every hold-th step counted from settle_time (before it too: the
        # previous measurement is taken there).
        self._next_tick = self._start_tick % self.hold

    @property
    def estimate(self) -> np.ndarray:
        """The measured end-effector position used as the state (3,)."""
        return self._p_now

    def observe(self, t: float, y: np.ndarray | None) -> None:
        """Take the end effector's position from ``y`` (``None``: keep the last one)."""
        if y is not None:
            self._p_now = np.asarray(y)[self.rows]

    def request(self, t: float) -> PlanRequest | None:
        """The QP due at ``t``, if one is (every ``model.dt``): the lift of the newest and
        the previous measured position and the input held in between."""
        if not self._due(self._tick(t), self.hold):
            return None
        p_prev = self._p_now if self._p_prev is None else self._p_prev
        self._p_prev = self._p_now
        if self.L is not None:
            self._filter()
        if self._tick(t) < self._start_tick:
            return None
        psi = (self.model.lift(self._p_now, p_prev, self._u_hold) if self.L is None
               else self._z[:self.model.n_lifted])
        knots = 1 if self.plan is None else max(int(round((t - self.plan.t0) / self.model.dt)), 1)
        return PlanRequest(t, psi, self._shift(self._U, knots), {"p_ref": self.qp.p_ref.copy()})

    def _filter(self) -> None:
        """One model step of the state filter: predict under the held input, correct with
        the measured position (at the first: the lift of the position held, no offset)."""
        p = self.model.n_lifted
        if self._z is None:
            self._z = np.r_[self.model.lift(self._p_now, self._p_now, self._u_hold), np.zeros(3)]
            return
        psi = self.A @ self._z[:p] + self.B @ self._u_hold + self.d
        C, c = self.model.position_map()
        z = np.r_[psi, self._z[p:]]
        self._z = z + self.L @ (self._p_now - (C @ psi + c + z[p:]))
        self.qp.p_ref = self.p_ref + self._z[p:][self.settings.axes]

    def make_plan(self, req: PlanRequest) -> tuple[Plan, CallRecord]:
        """One QP from the lifted state of ``req``; a failed QP keeps the shifted plan."""
        t_call = time.perf_counter()
        self.qp.p_ref = req.extra["p_ref"]      # the filter's offset, made in the feedback
        res = self.qp.solve(req.x0, self._As, self._Bs, self._ds, self._target_knots(req.t),
                            u_warm=req.guess)
        U = res.u if res.ok else req.guess
        X = res.X
        plan = Plan(req.t, self.model.dt, X, U, X @ self.C_p.T + self.qp.p_ref)
        viol = float(np.max(res.slack)) if res.ok else 0.0
        record = CallRecord(req.t, 1, res.iterations, res.seconds, time.perf_counter() - t_call,
                            res.ok, not res.ok, int(not res.ok), 0, viol)
        return plan, record

    def __call__(self, t: float, y: np.ndarray | None) -> np.ndarray:
        """Input over [t, t + feedback_dt]; a new QP every ``model.dt``."""
        self.observe(t, y)
        due = self._next_tick <= self._tick(t)
        req = self.request(t)
        if req is not None:
            self.adopt(*self.make_plan(req))
        elif due and self._tick(t) < self._start_tick:
            self._u_hold = np.zeros(self.m)
        return self._u_hold
