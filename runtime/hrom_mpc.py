"""Nonlinear MPC on the hyper-reduced model: SCP on its implicit-Euler step (docs/method.md,
nonlinear MPC on the hyper-reduced model).

The controller is :class:`~softrom.runtime.controller.MPCController` with the TPWL
controller's SCP (:class:`~softrom.runtime.scp.SCP`: trust region, acceptance test,
condensed QP), run on :class:`HROMPlanModel` instead of the PWA model. The plan's model is
the hyper-reduced model stepped at the plan's own step ``control.dt`` (one reduced
implicit-Euler step per plan step, the same equations with h = ``control.dt``: implicit
Euler is stable at any step); a rollout is those steps, and the affine model of a plan step
along it, what the QP is built on, is its exact Jacobian
(:func:`softrom.core.hrom_linear.step_jacobians`) with the affine term that puts the
rollout's next state on it:

    A_j = ∂x_{j+1}/∂x_j,   B_j = ∂x_{j+1}/∂u_j,   d_j = x_{j+1} − A_j x_j − B_j u_j.

Each plan step is linearised once: a call's plan steps are those of the times t0 + j dt, and
the Jacobian of the plan step starting at time τ is evaluated at the state of the first
rollout that reaches τ (the call's first guess, or, for the steps the previous plan
already covered, an earlier call's) and kept for every later SCP iterate and call; the
affine term d_j is always that of the rollout the QP is built on, so the QP is exact at its
guess. A call then evaluates ``replan_steps`` new Jacobians, not ``horizon`` × (SCP
iterations); with ``control.hrom_jacobian_every`` = k the plan steps of the times from a
multiple of k dt on share the first one's Jacobian (each with its own d_j), a k-th of them.
Rollouts apply their inputs clipped to the input box (as the robot gets them) and remember
their plan steps: the shifted plan's rollout repeats the plan in force's states and costs
only its new plan steps. The calls after the first start from that shifted plan and take at
most ``control.hrom_warm_iterations`` SCP iterations; with ``control.hrom_modes`` the plans
and the filter run on the model's projection on its leading modes (:func:`leading_modes`).

The state estimate is the runtime's extended Kalman filter
(:class:`~softrom.runtime.estimator.ExtendedKalmanFilter`) on the model at its own step
(``robot.dt`` = ``control.feedback_dt``): its prediction is the step, its Jacobian the exact
one; the measured nodes' positions (and velocities) are linear in the state. The feedback
gain is the LQR gain of that step linearised at the reference state (q_r = v_r = 0, u = 0),
with ``control.q_weight`` on the tracked end-effector coordinates and ``control.r_weight``
on the inputs.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict

import numpy as np
from softrom.core.hrom import HyperReducedModel
from softrom.core.hrom_linear import step_jacobians
from softrom.core.riccati import lqr_gain
from softrom.core.weights import output_weight
from softrom.fem._blas import single_threaded
from softrom.runtime.controller import CallRecord, MPCController, Plan, PlanRequest
from softrom.runtime.estimator import ExtendedKalmanFilter
from softrom.runtime.scp import SCP
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import Reference

__all__ = ["HROMController", "HROMFilter", "HROMPlanModel", "hrom_controller",
           "leading_modes"]

#: Excitation of :meth:`HROMPlanModel.excursions`: each input alone at its upper bound for
#: this long (s) from the reference state, then released for as long.
EXCITATION_S = 1.0


class _PlanSteps:
    """The plan steps of :class:`HROMPlanModel`'s rollouts at one plan step ``dt``, by the
    indices :meth:`~HROMPlanModel.rollout` returns: ``A[idx]``, ``B[idx]``, ``d[idx]`` are
    their affine models, linearised when first asked (the SCP asks only for the rollouts it
    builds a QP on)."""

    #: Plan steps kept (a few calls' worth of rollouts).
    KEEP = 512

    def __init__(self, model: HyperReducedModel, dt: float, every: int = 1) -> None:
        m = model
        self.every = int(every)
        self.model = HyperReducedModel(dt=dt, rayleigh_mass=m.alpha,
                                       rayleigh_stiffness=m.beta, **m.arrays())
        self.dt = float(dt)
        self.r = m.n_modes
        self.evaluations = 0
        self._steps: OrderedDict[int, list] = OrderedDict()
        self._next_state: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._jacobians: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._next = 0
        self._first = 0
        self.A = _Field(self, 0)
        self.B = _Field(self, 1)
        self.d = _Field(self, 2)

    def start(self, t0: float) -> None:
        """A call's plans start at ``t0`` (s): forget the Jacobians of earlier plan steps."""
        self._first = int(round(t0 / self.dt))
        keep = self._first - self._first % self.every
        self._jacobians = {k: v for k, v in self._jacobians.items() if k >= keep}

    def reset(self) -> None:
        """Forget every plan step and Jacobian (a new run)."""
        self._steps.clear()
        self._next_state.clear()
        self._jacobians.clear()
        self._first = 0

    def advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state one plan step after x = [v; q] under u (remembered by their values)."""
        key = x.tobytes() + u.tobytes()
        x_next = self._next_state.get(key)
        if x_next is None:
            q, v = self.model.step(x[self.r:], x[:self.r], u)
            x_next = self._next_state[key] = np.concatenate((v, q))
            if len(self._next_state) > self.KEEP:
                self._next_state.popitem(last=False)
        return x_next

    def add(self, j: int, x: np.ndarray, u: np.ndarray, x_next: np.ndarray) -> int:
        """Index of plan step ``j`` of the current call, x → x_next under u."""
        i = self._next
        self._next += 1
        self._steps[i] = [self._first + j, x, u, x_next, None]
        while len(self._steps) > self.KEEP:
            self._steps.popitem(last=False)
        return i

    def affine(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, d) of plan step ``i``."""
        step = self._steps[int(i)]
        if step[4] is None:
            slot, x, u, x_next = step[:4]
            slot -= slot % self.every
            AB = self._jacobians.get(slot)
            if AB is None:
                J = step_jacobians(self.model, x[self.r:], x[:self.r], u)
                self.evaluations += 1
                AB = self._jacobians[slot] = (J.A, J.B)
            A, B = AB
            step[4] = (A, B, x_next - A @ x - B @ u)
        return step[4]


class _Field:
    """One of A, B, d of :class:`_PlanSteps`, indexed by plan-step indices."""

    def __init__(self, steps: _PlanSteps, which: int) -> None:
        self.steps, self.which = steps, which

    def __getitem__(self, idx: np.ndarray) -> np.ndarray:
        idx = np.atleast_1d(np.asarray(idx))
        return np.stack([self.steps.affine(i)[self.which] for i in idx])


def leading_modes(model: HyperReducedModel, modes: int) -> HyperReducedModel:
    """The model on the leading ``modes`` columns of its basis.

    Every array of the model that depends on the basis is a projection on it (the basis
    rows, M_r = Uᵀ M U, f_0 = Uᵀ (gravity + springs), S_r = k_s U_fᵀ U_f), so keeping the
    leading columns U' of U is keeping their rows and blocks: the result is the Galerkin
    projection on U' with the same kept elements and weights, what
    :func:`~softrom.core.hrom.reduced_model` builds on U' (to round-off). POD columns come by
    decreasing energy, so the leading ones are the best subspace of their size; the weights
    were fitted to the forces on all r modes, of which those on the leading ones are rows.

    Parameters
    ----------
    model : HyperReducedModel
    modes : int
        1 ≤ ``modes``; at least the model's r: the model itself.

    Returns
    -------
    HyperReducedModel
    """
    if modes < 1:
        raise ValueError(f"modes must be >= 1, got {modes}")
    if modes >= model.n_modes:
        return model
    arrays = model.arrays()
    arrays["node_basis"] = np.ascontiguousarray(arrays["node_basis"][:, :, :modes])
    arrays["mass"] = np.ascontiguousarray(arrays["mass"][:modes, :modes])
    arrays["force0"] = np.ascontiguousarray(arrays["force0"][:modes])
    arrays["spring"] = np.ascontiguousarray(arrays["spring"][:modes, :modes])
    return HyperReducedModel(dt=model.dt, rayleigh_mass=model.alpha,
                             rayleigh_stiffness=model.beta, **arrays)


class HROMPlanModel:
    """The hyper-reduced model as the SCP's model: state x = [v_r; q_r] (mm/s, mm).

    Provides what :class:`~softrom.runtime.scp.SCP` and
    :class:`~softrom.runtime.controller.MPCController` use of a
    :class:`~softrom.runtime.model.ReducedModel`: ``rate(dt)`` (the affine models of plan
    steps of ``dt``), ``rollout``, ``output``, ``gain``, ``C_z``, ``z_ref``, ``C_y``,
    ``y_ref``, ``metric_weights`` (the trust region bounds the positions) and
    ``state_scale``. Plan steps are linearised once per time (module docstring), so a
    caller says when each call's plans start, :meth:`start` (:class:`HROMController`
    does), and forgets a run with :meth:`reset`.

    Parameters
    ----------
    model : HyperReducedModel
    settings : ControlSettings
        ``feedback_dt`` must be the model's step (the filter's and the gain's); the plans
        step at ``dt``.
    provenance : dict, optional
        The artifacts it was loaded from (``{stage: key}``).
    metadata : dict, optional
        ``robot_digest`` and what else describes it.

    Raises
    ------
    ValueError
        ``control.feedback_dt`` is not the model's step.
    """

    def __init__(self, model: HyperReducedModel, settings: ControlSettings,
                 provenance: dict | None = None, metadata: dict | None = None) -> None:
        if abs(settings.feedback_dt - model.dt) > 1e-12:
            raise ValueError(f"control.feedback_dt = {settings.feedback_dt:g} s: the "
                             f"hyper-reduced model steps every {model.dt:g} s")
        if settings.hrom_modes:
            model = leading_modes(model, settings.hrom_modes)
        self.hrom = model
        self.settings = settings
        self.provenance = dict(provenance or {})
        self.metadata = dict(metadata or {})
        r, m = model.n_modes, model.n_inputs
        self.r, self.n_state, self.n_inputs = r, 2 * r, m
        self.dt = model.dt
        rows = model.node_basis[model.output_nodes.astype(np.int64)]        # (1 + k, 3, r)
        ref = model.node_ref[model.output_nodes.astype(np.int64)]
        self.C_z, self.z_ref = _velocity_position(rows[0], ref[0])
        k = len(rows) - 1
        self.C_y, self.y_ref = _velocity_position(rows[1:].reshape(3 * k, r),
                                                  ref[1:].ravel())
        self.metric_weights = np.r_[np.zeros(r), np.ones(r)]
        self._rates: dict[float, _PlanSteps] = {}
        self.u_min = np.broadcast_to(np.asarray(settings.u_min, dtype=float), (m,)).copy()
        self.u_max = np.broadcast_to(np.asarray(settings.u_upper, dtype=float), (m,)).copy()
        self.rate(settings.dt)
        # thousands of small products: the BLAS's threads would only wait for each other
        with single_threaded():
            states, changes = self.excursions()
            J = step_jacobians(model, np.zeros(r), np.zeros(r), np.zeros(m))
            Q = self.C_z.T @ output_weight(settings.q_weight, settings.track) @ self.C_z
            self._gain = lqr_gain(J.A, J.B, Q, settings.r_weight * np.eye(m))[0]
        self.state_scale = _scale(states)
        self.step_change = changes

    # ------------------------------------------------------------------ dynamics
    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One model step of x = [v; q] under u (m,)."""
        q, v = self.hrom.step(x[self.r:], x[:self.r], u)
        return np.concatenate((v, q))

    def rate(self, dt: float) -> _PlanSteps:
        """The plan steps of ``dt`` (s): the model stepped at h = ``dt``."""
        steps = self._rates.get(float(dt))
        if steps is None:
            steps = self._rates[float(dt)] = _PlanSteps(self.hrom, float(dt),
                                                        self.settings.hrom_jacobian_every)
        return steps

    @property
    def jacobian_evaluations(self) -> int:
        """Step Jacobians evaluated for plans since the model was made."""
        return sum(steps.evaluations for steps in self._rates.values())

    def start(self, t0: float) -> None:
        """The plans of the coming call start at ``t0`` (s) (see the module docstring)."""
        for steps in self._rates.values():
            steps.start(t0)

    def reset(self) -> None:
        """Forget the rollouts and Jacobians of a run."""
        for steps in self._rates.values():
            steps.reset()

    def rollout(self, x0: np.ndarray, u: np.ndarray, dt: float
                ) -> tuple[np.ndarray, np.ndarray]:
        """Plan steps of ``dt`` from ``x0`` under the inputs ``u`` (T, m), each held and
        clipped to the input box.

        Returns
        -------
        X : ndarray, shape (T + 1, 2r)
        steps : ndarray of int, shape (T,)
            The plan steps' indices into ``rate(dt)``'s affine models.
        """
        plan = self.rate(dt)
        u = np.clip(np.asarray(u, dtype=np.float64), self.u_min, self.u_max)
        X = np.empty((len(u) + 1, self.n_state))
        X[0] = x0
        idx = np.empty(len(u), dtype=np.intp)
        for j in range(len(u)):
            X[j + 1] = plan.advance(X[j].copy(), u[j].copy())
            idx[j] = plan.add(j, X[j].copy(), u[j].copy(), X[j + 1].copy())
        return X, idx

    # ------------------------------------------------------------------ outputs, gain
    def output(self, x: np.ndarray) -> np.ndarray:
        """End effector [v; q] (6,) or (T, 6) of states (2r,) or (T, 2r)."""
        return x @ self.C_z.T + self.z_ref

    def gain(self, x: np.ndarray) -> np.ndarray:
        """The feedback gain (m, 2r): the LQR gain at the reference state, at every x."""
        return self._gain

    def excursions(self) -> tuple[np.ndarray, np.ndarray]:
        """States of the model driven by each input alone at its upper bound for
        :data:`EXCITATION_S`, then released for as long, from the reference state; and the
        largest one-step change of each state over them (2r,).

        They set the trust region's scale (as the TPWL model's points do) and the filter's
        process noise (as :meth:`~softrom.runtime.model.ReducedModel.process_noise`).
        """
        s, m = self.settings, self.n_inputs
        hold = int(round(EXCITATION_S / self.dt))
        upper = np.broadcast_to(np.asarray(s.u_upper, dtype=float), (m,))
        states, changes = [], np.zeros(self.n_state)
        for i in range(m):
            u = np.zeros(m)
            u[i] = upper[i]
            x = np.zeros(self.n_state)
            for k in range(2 * hold):
                x_next = self.step(x, u if k < hold else np.zeros(m))
                changes = np.maximum(changes, np.abs(x_next - x))
                states.append(x_next)
                x = x_next
        return np.array(states), changes


def _velocity_position(rows: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Output map [v; p] = C [v_r; q_r] + c of positions p = ref + rows q_r: ((6k, 2r), (6k,))."""
    n, r = rows.shape
    C = np.zeros((2 * n, 2 * r))
    C[:n, :r] = rows
    C[n:, r:] = rows
    return C, np.r_[np.zeros(n), ref]


def _scale(states: np.ndarray) -> np.ndarray:
    """Largest |x| per state, velocities and positions each floored at 1e-3 of their
    largest (as :class:`~softrom.runtime.model.ReducedModel`'s ``state_scale``)."""
    scale = np.max(np.abs(states), axis=0)
    n = scale.size
    for part in (slice(0, n // 2), slice(n // 2, n)):
        top = float(scale[part].max())
        top = top if top > 0 else max(float(scale.max()), 1.0)
        scale[part] = np.maximum(scale[part], 1e-3 * top)
    return scale


class _HROMFilterModel:
    """The model step at the feedback rate as an EKF's
    :class:`~softrom.runtime.estimator.FilterModel`; the measurement is linear."""

    def __init__(self, plan: HROMPlanModel, rows: np.ndarray | None) -> None:
        m = plan.hrom
        # its own copy: the filter runs beside a plan made in another thread, and the model
        # steps in buffers of its own
        self.model = HyperReducedModel(dt=m.dt, rayleigh_mass=m.alpha,
                                       rayleigh_stiffness=m.beta, **m.arrays())
        self.r = plan.r
        self.n_state = plan.n_state
        rows = slice(None) if rows is None else np.asarray(rows, dtype=np.intp)
        self.C = np.ascontiguousarray(plan.C_y[rows])
        self.c = plan.y_ref[rows]

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        J = step_jacobians(self.model, x[self.r:], x[:self.r], u)
        return np.concatenate((J.v_next, J.q_next)), J.A

    def innovation(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return y - self.C @ x - self.c, self.C


class HROMFilter(ExtendedKalmanFilter):
    """The extended Kalman filter on the hyper-reduced model at the feedback step.

    Process covariance: diag of the largest one-step change of each state over
    :meth:`HROMPlanModel.excursions` (floored at 1e-9 of the largest); measurement covariance
    ``noise_std``² I; prior x = 0 (the reference state), P = I.

    Parameters
    ----------
    plan : HROMPlanModel
    measurement_variance : float
        mm², (mm/s)².
    rows : ndarray of int, optional
        The rows of y = C_y x + y_ref the measurement holds (default all: [v (3k); q (3k)]).
    """

    def __init__(self, plan: HROMPlanModel, measurement_variance: float,
                 rows: np.ndarray | None = None) -> None:
        system = _HROMFilterModel(plan, rows)
        change = plan.step_change
        W = np.diag(np.maximum(change, max(float(change.max()), 1e-12) * 1e-9))
        V = max(float(measurement_variance), 1e-12) * np.eye(system.C.shape[0])
        super().__init__(system, W, V)


class HROMController(MPCController):
    """:class:`~softrom.runtime.controller.MPCController` on a :class:`HROMPlanModel`: it
    tells the model when each call's plans start (the plan steps' Jacobians are kept by
    time), gives the calls after the first (warm-started from the shifted plan) at most
    ``control.hrom_warm_iterations`` SCP iterations, and :meth:`reset` forgets everything a
    run leaves behind."""

    def __init__(self, model: HROMPlanModel, settings: ControlSettings, reference: Reference,
                 estimator: HROMFilter, trust_region: bool = True, name: str = "hrom") -> None:
        super().__init__(model, settings, reference, estimator, trust_region, name)
        s = self.settings
        self._cold = s
        self._warm = (dataclasses.replace(s, scp_max_iterations=s.hrom_warm_iterations)
                      if s.hrom_warm_iterations else s)

    def reset(self) -> None:
        """Forget the plan, the statistics, the estimate, the model's rollouts and what the
        SCP carried between calls (its radius, the QP's warm start): a run after a reset is
        the run of a new controller."""
        super().reset()
        self.model.reset()
        self.scp = SCP(self.model, self.settings, trust_region=self.scp.trust_region)

    def make_plan(self, req: PlanRequest) -> tuple[Plan, CallRecord]:
        """SCP from ``req`` on the model linearised along its plan steps."""
        self.model.start(req.t)
        self.scp.settings = self._cold if self.plan is None else self._warm
        return super().make_plan(req)


def hrom_controller(plan: HROMPlanModel, settings: ControlSettings, reference: Reference,
                    measured_rows: np.ndarray | None = None) -> HROMController:
    """SCP-MPC on the hyper-reduced model, its EKF and its LQR gain (module docstring).

    Parameters
    ----------
    plan : HROMPlanModel
    settings : ControlSettings
    reference : Reference
    measured_rows : ndarray of int, optional
        Rows of y = C_y x + y_ref the measurement holds (default all; the positions alone:
        the filter estimates the velocities).
    """
    ekf = HROMFilter(plan, settings.noise_std ** 2, rows=measured_rows)
    return HROMController(plan, settings, reference, ekf, trust_region=True, name="hrom")
