"""Receding-horizon controllers: TPWL + SCP (the paper's), ROMPC and Koopman MPC baselines.

A controller (:class:`Controller`) is called once per feedback step with the time and the
(noisy) measurement and returns the cable tensions to apply over the next step. Before
``settle_time`` it applies zero input (the robot settles; the estimator already runs).
:class:`ControllerBase` holds what every controller shares (settings, reference, the
statistics of its OCP calls, its plans, the feedback clock); the registry that names each
controller and the model it needs is :mod:`softrom.runtime.controllers`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from softrom.core.koopman import KoopmanModel
from softrom.runtime.estimator import EKF, Luenberger
from softrom.runtime.model import ReducedModel
from softrom.runtime.scp import SCP, SCPResult, TrackingQP
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import Reference

__all__ = ["CallRecord", "Controller", "ControllerBase", "KoopmanController", "MPCController",
           "Plan", "rompc_controller", "tpwl_controller"]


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

    def _tick(self, t: float) -> int:
        """The feedback step of time ``t`` (s)."""
        return int(round(t / self.settings.feedback_dt))

    def _targets(self, t0: float) -> np.ndarray:
        """The reference at the OCP knots from ``t0``, shape (horizon + 1, k) (mm)."""
        s = self.settings
        return self.reference(t0 + s.dt * np.arange(s.horizon + 1))

    @staticmethod
    def _shift(U: np.ndarray, k: int) -> np.ndarray:
        """``U`` advanced by ``k`` rows, its last row repeated."""
        return np.concatenate([U[k:], np.repeat(U[-1:], k, axis=0)])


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
        self.plan: Plan | None = None
        self._u_prev: np.ndarray | None = None
        self.x_hat = np.zeros(model.n_state)

    def reset(self) -> None:
        """Forget the plan, the statistics and the estimate."""
        self.estimator.reset()
        self.plan, self._u_prev = None, None
        self.calls, self.plans = [], []

    @property
    def estimate(self) -> np.ndarray:
        """Estimated end effector [v; q] (6,)."""
        return self.model.output(self.x_hat)

    def _replan(self, t: float) -> None:
        s = self.settings
        t_call = time.perf_counter()
        if self.plan is None:
            x0 = self.x_hat
            guess = np.zeros((s.horizon, self.m))
        else:
            x0 = self.plan.X[s.replan_steps]
            guess = self._shift(self.plan.U, s.replan_steps)
        res = self.scp.solve(x0, self._targets(t), guess)
        self.plan = Plan(t, s.dt, res.X, res.U, self.model.output(res.X)[:, self.scp.rows])
        self.calls.append(CallRecord.from_scp(t, res, time.perf_counter() - t_call))
        self.plans.append(self.plan)

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        """Input to apply over [t, t + feedback_dt] given the measurement ``y`` at t."""
        s = self.settings
        self.x_hat = self.estimator.update(y, self._u_prev)
        k = self._tick(t)
        if k < self._start_tick:
            u = np.zeros(self.m)
        else:
            period = s.replan_steps * s.substeps
            if self.plan is None or (k - self._start_tick) % period == 0:
                self._replan(t)
            plan = self.plan
            tau = (t - plan.t0) / s.dt
            j = min(int(np.floor(tau + 1e-9)), s.horizon - 1)
            a = tau - j
            x_star = (1 - a) * plan.X[j] + a * plan.X[j + 1]
            u_next = plan.U[min(j + 1, s.horizon - 1)]
            u_star = (1 - a) * plan.U[j] + a * u_next
            u = u_star + self.model.gain(x_star) @ (self.x_hat - x_star)
            u = np.clip(u, s.u_min, s.u_upper)
        self._u_prev = u
        return u


def tpwl_controller(model: ReducedModel, settings: ControlSettings, reference: Reference
                    ) -> MPCController:
    """The paper's controller: SCP on the PWA model, EKF, scheduled LQR gains."""
    ekf = EKF(model, settings.feedback_dt, settings.noise_std ** 2)
    return MPCController(model, settings, reference, ekf, trust_region=True, name="tpwl")


def rompc_controller(model: ReducedModel, settings: ControlSettings, reference: Reference,
                     observer_gain: np.ndarray) -> MPCController:
    """ROMPC baseline: one-point linear model, one QP per replan, Luenberger observer."""
    if model.n_points != 1:
        raise ValueError(f"ROMPC needs a one-point (linear) model, got {model.n_points} points")
    obs = Luenberger(model, settings.feedback_dt, observer_gain)
    return MPCController(model, settings, reference, obs, trust_region=False, name="rompc")


class KoopmanController(ControllerBase):
    """Koopman MPC baseline: lifted linear model, a QP every ``model.dt``, input held.

    The state is the measured (noisy) end-effector position; no estimator, no feedback.

    Parameters
    ----------
    model : KoopmanModel
    settings : ControlSettings
        ``horizon``, weights, bounds; the OCP step is the model's ``dt``.
    reference : Reference
    end_effector_rows : ndarray of int, shape (3,)
        Rows of the measurement y holding the end effector's position.
    """

    name = "koopman"

    def __init__(self, model: KoopmanModel, settings: ControlSettings, reference: Reference,
                 end_effector_rows: np.ndarray) -> None:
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
        self.reset()

    def _target_knots(self, t0: float) -> np.ndarray:
        return self.reference(t0 + self.model.dt * np.arange(self.settings.horizon + 1))

    def reset(self) -> None:
        """Forget the held input, previous measurement, plans and statistics."""
        self.calls, self.plans = [], []
        self._u_hold = np.zeros(self.m)
        self._p_prev: np.ndarray | None = None
        self._U = np.zeros((self.settings.horizon, self.m))
        self._p_now = np.zeros(3)

    @property
    def estimate(self) -> np.ndarray:
        """The measured end-effector position used as the state (3,)."""
        return self._p_now

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        """Input over [t, t + feedback_dt]; a new QP every ``model.dt``."""
        s = self.settings
        k = self._tick(t)
        self._p_now = np.asarray(y)[self.rows]
        if (k - self._start_tick) % self.hold != 0:
            return self._u_hold
        p_prev = self._p_now if self._p_prev is None else self._p_prev
        if k >= self._start_tick:
            t_call = time.perf_counter()
            psi = self.model.lift(self._p_now, p_prev, self._u_hold)
            res = self.qp.solve(psi, self._As, self._Bs, self._ds, self._target_knots(t),
                                u_warm=self._shift(self._U, 1))
            fallback = not res.ok
            if res.ok:
                self._U = res.u
            else:
                self._U = self._shift(self._U, 1)
            X = res.X
            self.plans.append(Plan(t, self.model.dt, X, self._U, X @ self.C_p.T + self.p_ref))
            viol = float(np.max(res.slack)) if res.ok else 0.0
            self.calls.append(CallRecord(t, 1, res.iterations, res.seconds,
                                         time.perf_counter() - t_call, res.ok, fallback,
                                         int(not res.ok), 0, viol))
            self._u_hold = np.clip(self._U[0], s.u_min, s.u_upper)
        else:
            self._u_hold = np.zeros(self.m)
        self._p_prev = self._p_now
        return self._u_hold
