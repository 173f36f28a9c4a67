"""The SSMR controller: MPC on the spectral-submanifold model (docs/method.md, SSMR).

The reduced state comes from an EKF on the SSM (``control.ssmr_observer = "ekf"``: the
model's flow predicts over every feedback step with the input applied, the measured tip
position corrects it through the manifold's output map) or, without a filter (``"chart"``),
from the chart of the delay-embedded measured end-effector positions, x̂ = Vᵀ(y_delays −
y_eq); the EKF starts from the chart. The EKF also estimates an offset of the measured tip
(a random walk, ``control.ssmr_disturbance_std``): the SSM is fitted on decays and errs
most on slow, controlled motion, and the offset carried into the plan's output makes the
tracking offset-free (the disturbance-model MPC).

The polynomial flow ẋ = R φ(x) + B u is linearised along the shifted previous plan (its
states one knot on, starting from x̂; no rollout, so a call costs one linearisation, one
batched ZOH and one QP), each knot's affine model discretised by the exact ZOH, the output
(the manifold's newest tip sample, nonlinear in x) linearised per knot, and one QP (the
same condensed tracking QP and soft output box as the other controllers) gives the next
plan; its first input is held over the step. A QP that fails keeps the shifted plan (a
fallback, counted).
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
from softrom.core.ssm import SSMModel
from softrom.core.zoh import zoh
from softrom.runtime.controller import CallRecord, HeldInputController, Plan, PlanRequest
from softrom.runtime.estimator import ExtendedKalmanFilter
from softrom.runtime.scp import TrackingQP
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import Reference

__all__ = ["SSMRController"]


class SSMRController(HeldInputController):
    """MPC on an SSM of the end effector.

    Parameters
    ----------
    model : SSMModel
        Positions relative to the end effector's equilibrium.
    settings : ControlSettings
        Weights and bounds as for the other controllers; ``ssmr_dt`` and ``ssmr_horizon``.
    reference : Reference
    end_effector_rows : ndarray of int, shape (3,)
        Rows of the measurement y holding the end effector's position.
    ee_equilibrium : ndarray, shape (3,)
        The end effector's position at the unactuated equilibrium (mm).
    """

    name = "ssmr"

    def __init__(self, model: SSMModel, settings: ControlSettings, reference: Reference,
                 end_effector_rows: np.ndarray, ee_equilibrium: np.ndarray) -> None:
        super().__init__(settings, reference, model.B.shape[1])
        self.model = model
        self.rows = np.asarray(end_effector_rows, dtype=np.intp)
        self.ee_eq = np.asarray(ee_equilibrium, dtype=float)
        s = settings
        ratio = s.ssmr_dt / s.feedback_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"control.ssmr_dt = {s.ssmr_dt:g} s is not a multiple of "
                             f"control.feedback_dt = {s.feedback_dt:g} s")
        self.hold = int(round(ratio))
        self.dt = float(s.ssmr_dt)
        self.T = int(s.ssmr_horizon)
        # A model of order 1 is linear: its ZOH models (at the plan step and at the
        # feedback step) are the same at every state, so they are computed once.
        self._linear = int(model.exponents.sum(axis=1).max()) == 1
        if self._linear:
            r = model.V.shape[1]
            lin = model.linearize(np.zeros(r), np.zeros(self.m))
            self._plan_zoh = tuple(np.broadcast_to(a, (self.T,) + a.shape)
                                   for a in zoh(*lin, self.dt))
            self._step_zoh = zoh(*lin, s.feedback_dt)
        r = model.V.shape[1]
        # The tracked coordinates among the manifold's tip output (x, y, z).
        self.axes = s.axes
        if model.n_out < int(self.axes.max()) + 1:
            raise ValueError(f"the SSM's output has {model.n_out} coordinates; control.track "
                             f"= {list(s.track)} needs {int(self.axes.max()) + 1}")
        k = self.axes.size
        lo, hi = s.box
        self.qp = TrackingQP(
            r, self.m, self.T, np.zeros((k, r)), np.zeros(k), q_weight=s.q_weight,
            r_weight=s.r_weight, u_min=s.u_min, u_max=s.u_upper, p_lo=lo, p_hi=hi,
            slack_penalty=s.slack_penalty, eps=s.qp_eps, max_iter=s.qp_max_iter,
            solver=s.qp_solver)
        # ... and so is its output map: the QP's matrices are the same at every call.
        self._plan_output = self._output_maps(np.zeros((self.T, r))) if self._linear else None
        if self._plan_output is not None:
            self._plan_output[0].setflags(write=False)   # the QP may keep its condensed form
        # The EKF on [x; offset]: one offset per tracked coordinate (as many as the outputs
        # the plan controls), its process and measurement covariances.
        self._offset_axes = self.axes if s.ssmr_disturbance_std > 0 else self.axes[:0]
        n_off = self._offset_axes.size
        W = np.diag(np.r_[np.full(r, s.ssmr_process_std ** 2),
                          np.full(n_off, s.ssmr_disturbance_std ** 2)])
        V = np.eye(model.n_out) * max(s.noise_std ** 2, 1e-12)
        self._ekf = ExtendedKalmanFilter(_OffsetSSM(self), W, V)
        self.reset()

    def reset(self) -> None:
        """Forget the measurement history, the plan, the estimate and the statistics."""
        self.calls, self.plans = [], []
        self._history: deque[np.ndarray] = deque(maxlen=self.model.delays + 1)
        self._u_hold = np.zeros(self.m)
        self._U = np.zeros((self.T, self.m))
        self._x = np.zeros(self.model.V.shape[1])
        self._X: np.ndarray | None = None
        self._filtering = False                     # the EKF starts on a full delay window
        self._offset = np.zeros(self.model.n_out)   # estimated tip offset (mm)
        self.plan = None
        self._next_tick = self._start_tick

    @property
    def estimate(self) -> np.ndarray:
        """The current reduced-state estimate (r,)."""
        return self._x

    @property
    def offset(self) -> np.ndarray:
        """The estimated offset of the measured tip from the model's output (n_out,), mm."""
        return self._offset

    def _observe(self) -> np.ndarray:
        # Until the delay window is full the oldest sample stands in for the missing ones.
        hist = list(self._history)
        hist = [hist[0]] * (self._history.maxlen - len(hist)) + hist
        return self.model.reduce(np.concatenate(hist))

    def _filter(self, p: np.ndarray) -> None:
        """One EKF step on [x; offset]: predict over the last feedback step with the held
        input, correct with the measured tip ``p`` (relative to the equilibrium). The filter
        starts from the chart once the delay window is full."""
        ekf, r = self._ekf, self.model.V.shape[1]
        if not self._filtering:
            if len(self._history) < self._history.maxlen:
                return
            n = ekf.system.n_state
            ekf.reset(np.r_[self._observe(), np.zeros(n - r)],
                      np.eye(n) * self.settings.noise_std ** 2 + np.eye(n) * 1e-12)
            self._filtering = True
        else:
            ekf.predict(self._u_hold)
            ekf.correct(p)
        self._x = ekf.x[:r]
        self._offset[self._offset_axes] = ekf.x[r:]

    def _output_maps(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        C = self.model.output_jacobian(X)[:, self.axes, :]
        c = (self.model.output(X)[:, self.axes] + self.ee_eq[self.axes]
             - np.einsum("jpi,ji->jp", C, X))
        return C, c

    def observe(self, t: float, y: np.ndarray | None) -> None:
        """Take the tip from ``y`` into the delay window and the EKF (``None``: the EKF only
        predicts)."""
        if y is None:
            if self.settings.ssmr_observer == "ekf" and self._filtering:
                self._ekf.predict(self._u_hold)
                r = self.model.V.shape[1]
                self._x = self._ekf.x[:r]
                self._offset[self._offset_axes] = self._ekf.x[r:]
            return
        p = np.asarray(y)[self.rows] - self.ee_eq
        self._history.append(p)
        if self.settings.ssmr_observer == "ekf":
            self._filter(p)

    def request(self, t: float) -> PlanRequest | None:
        """The plan due at ``t``, if one is (every ``ssmr_dt``): from the estimate (or the
        chart), warm-started from the plan in force shifted to ``t``."""
        if not self._due(self._tick(t), self.hold):
            return None
        if self.settings.ssmr_observer == "chart" or not self._filtering:
            self._x = self._observe()
        knots = 1 if self.plan is None else max(int(round((t - self.plan.t0) / self.dt)), 1)
        X_prev = None if self._X is None else self._shift(self._X, knots)
        return PlanRequest(t, self._x.copy(), self._shift(self._U, knots),
                           {"X_prev": X_prev, "offset": self._offset.copy()})

    def _start(self, x0: np.ndarray, X_prev: np.ndarray | None) -> np.ndarray:
        """The linearisation trajectory (T + 1, r): the shifted plan from ``x0``."""
        if X_prev is None:
            return np.repeat(x0[None], self.T + 1, axis=0)
        X_bar = X_prev.copy()
        X_bar[0] = x0
        return X_bar

    def make_plan(self, req: PlanRequest) -> tuple[Plan, CallRecord]:
        """One QP on the SSM linearised along the shifted plan; a failed QP keeps it."""
        t_call = time.perf_counter()
        x0, U_guess, offset = req.x0, req.guess, req.extra["offset"]
        if self._linear:
            Ad, Bd, dd = self._plan_zoh
            C, c = self._plan_output
        else:
            X_bar = self._start(x0, req.extra["X_prev"])
            Ad, Bd, dd = zoh(*self.model.linearize(X_bar[:-1], U_guess), self.dt)
            C, c = self._output_maps(X_bar[1:])
        target = self.reference(req.t + self.dt * np.arange(self.T + 1))
        output = (C, c + offset[self.axes])
        res = self.qp.solve(x0, Ad, Bd, dd, target, u_warm=U_guess, output=output)
        U = res.u if res.ok else U_guess
        X = res.X if res.ok else self._start(x0, req.extra["X_prev"])
        position = (self.model.output(X)[:, self.axes] + self.ee_eq[self.axes]
                    + offset[self.axes])
        viol = float(np.max(res.slack)) if res.ok else 0.0
        record = CallRecord(req.t, 1, res.iterations, res.seconds, time.perf_counter() - t_call,
                            res.ok, not res.ok, int(not res.ok), 0, viol)
        return Plan(req.t, self.dt, X, U, position), record

    def adopt(self, plan: Plan, record: CallRecord) -> None:
        """Put ``plan`` in force; its states are the next linearisation's."""
        super().adopt(plan, record)
        self._X = plan.X

    def __call__(self, t: float, y: np.ndarray | None) -> np.ndarray:
        """Input over [t, t + feedback_dt]; a new plan every ``ssmr_dt``."""
        self.observe(t, y)
        if self._tick(t) < self._start_tick:
            self._u_hold = np.zeros(self.m)
            return self._u_hold
        req = self.request(t)
        if req is not None:
            self.adopt(*self.make_plan(req))
        return self._u_hold


class _OffsetSSM:
    """The SSM with a random-walk offset of the tracked tip coordinates, as the EKF's
    :class:`~softrom.runtime.estimator.FilterModel`: state [x (r); offset (n_off)], one step
    of ``control.feedback_dt`` by the exact ZOH of the flow linearised at x, the measured tip
    (relative to the equilibrium) predicted by the manifold's output plus the offset."""

    def __init__(self, controller: SSMRController) -> None:
        self.c = controller
        model = controller.model
        self.r = model.V.shape[1]
        self.n_state = self.r + controller._offset_axes.size
        self.offset_map = np.eye(model.n_out)[:, controller._offset_axes]

    def predict(self, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, r = self.c, self.r
        x = z[:r]
        if c._linear:
            A, B, d = c._step_zoh
        else:
            A, B, d = zoh(*c.model.linearize(x, u), c.settings.feedback_dt)
        F = np.eye(self.n_state)
        F[:r, :r] = A
        return np.r_[A @ x + B @ u + d, z[r:]], F

    def innovation(self, z: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        model, x = self.c.model, z[:self.r]
        H = np.hstack([model.output_jacobian(x), self.offset_map])
        return p - model.output(x) - self.offset_map @ z[self.r:], H
