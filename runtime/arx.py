"""The ARX controller: MPC on the linear delay model of the tip (``--controller arx``).

The model (:class:`softrom.core.arx.ARX`, the ``arx`` artifact) steps at the log's sample
interval, which is ``control.feedback_dt``. Its state is the delay history, the last d + 1
tip positions, newest first (:meth:`ARX.state_space`), estimated from the measured positions
alone (below; at the first measurement, that tip held for d steps).

Every ``control.dt`` the condensed tracking QP (:class:`~softrom.runtime.scp.TrackingQP`, the
same cost, input box and soft output box as every controller) plans ``control.horizon``
steps of ``control.dt``, each input held over its step: the model over one plan step is the
exact s-fold composition (s = ``control.dt / feedback_dt``), x⁺ = Fˢ x + (Σ_{i<s} Fⁱ) (G u +
h). The plan's first input is held until the next plan. The model is linear, so the QP's
condensed matrices are built once; a call costs one free response and one solve. A QP that
fails keeps the shifted plan (a fallback, counted).

The state is estimated, not taken raw: a delay history of noisy measurements makes the
model's velocities noise, and its mismatch with the robot (its rest, its gains) would stay a
tracking error. A steady-state Kalman filter runs every feedback step on the model augmented
with an output offset d of the tip (offset-free MPC)::

    [x; d]⁺ = [[F, 0], [0, I]] [x; d] + [G; 0] u + [h; 0],      y = C x + d + noise

with process noise ``process_std`` on the newest observation and ``offset_std`` on d (mm per
feedback step) and measurement noise ``control.noise_std``. The plan starts from x̂ and its
tracked output is C_p x + d̂ (the QP's output offset, so the condensed matrices stay the same).
The defaults are measured on the ASL Trunk's circle (MSE 6.3 → 0.24 mm² on the log robot's
SSM, 5.6 mm² on the held-out data's SSM) and on a noisy linear tip (test_arx_log); larger
process noise lets more measurement noise through there, and an offset on the increment
instead of the output, amplified by the model's slow pole, made the loop unstable.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
from softrom.core.arx import ARX
from softrom.core.riccati import observer_gain
from softrom.runtime.controller import CallRecord, ControllerBase, Plan
from softrom.runtime.loader import (
    LoadError,
    ModelRef,
    _attr,
    _fit_errors,
    _open,
    _read,
    _reading,
    _resolve,
)
from softrom.runtime.scp import TrackingQP
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import Reference
from softrom.store import Store

__all__ = ["ARXController", "held_model", "load_arx"]

@_reading
def load_arx(store: Store | str | os.PathLike[str], ref_or_key: ModelRef
             ) -> tuple[ARX, dict[str, Any]]:
    """Load the ARX model (``arx`` artifact) and its metadata.

    Returns
    -------
    model : ARX
        Of the observed coordinates (mm) at the step ``metadata["dt"]``.
    metadata : dict
        ``dt`` (s), ``tip_index`` (3,), ``tip_range`` (2, 3) mm (lowest and highest tip
        position in the training data), ``observed`` and ``inputs`` (names),
        ``robot_digest``, ``errors`` (the held-out errors), ``arx`` (the artifact key).
    """
    keys = _resolve(store, ref_or_key)
    art = _open(store, keys, "arx", ref_or_key)
    with art.h5() as f:
        arrays = {k: _read(art, f, k) for k in ("A", "B", "c", "tip_index", "tip_range")}
        meta = {"dt": float(_attr(art, f, "dt")), "delays": int(_attr(art, f, "delays")),
                "observed": [str(n) for n in np.atleast_1d(_attr(art, f, "observed"))],
                "inputs": [str(n) for n in np.atleast_1d(_attr(art, f, "inputs"))],
                "robot_digest": str(_attr(art, f, "robot_digest")),
                "errors": _fit_errors(f.attrs), "arx": art.key}
    try:
        model = ARX(A=arrays["A"], B=arrays["B"], c=arrays["c"], delays=meta["delays"])
    except ValueError as exc:
        raise LoadError(f"arx/{art.key[:12]}: inconsistent arrays ({exc})") from None
    tip = np.asarray(arrays["tip_index"], dtype=np.intp)
    if tip.shape != (3,) or tip.min() < 0 or tip.max() >= model.n_obs:
        raise LoadError(f"arx/{art.key[:12]}: tip_index {tip.tolist()} is not 3 of the "
                        f"model's {model.n_obs} observed columns")
    return model, {**meta, "tip_index": tip, "tip_range": arrays["tip_range"]}


def held_model(model: ARX, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The state-space model over ``steps`` model steps with the input held.

    Returns
    -------
    F_s : ndarray, shape (N, N)
    G_s : ndarray, shape (N, m)
    h_s : ndarray, shape (N,)
        x_{k+s} = F_s x_k + G_s u + h_s (N = n (d + 1)).
    """
    ss = model.state_space()
    F, G, h = np.eye(ss.n_state), np.zeros_like(ss.G), np.zeros_like(ss.h)
    for _ in range(int(steps)):
        F, G, h = ss.F @ F, ss.F @ G + ss.G, ss.F @ h + ss.h
    return F, G, h


class ARXController(ControllerBase):
    """MPC on the ARX model of the tip; its state is the measured delay history.

    Parameters
    ----------
    model : ARX
        Of the tip alone (n_obs = 3, the measured coordinates) at the step
        ``settings.feedback_dt``.
    settings : ControlSettings
        ``dt`` (plan step, a multiple of ``feedback_dt``), ``horizon``, weights and bounds.
    reference : Reference
    tip_rows : ndarray of int, shape (3,)
        Rows of the measurement y holding the tip's x, y, z.
    tip_index : ndarray of int, shape (3,), optional
        Columns of the model's observation that are the tip (default 0, 1, 2).
    process_std, offset_std : float
        The filter's process noise (mm per feedback step) on the newest observation and on
        the output offset d (module docstring; ``control.arx_process_std`` and
        ``control.arx_offset_std`` when made from a config).
    """

    name = "arx"

    def __init__(self, model: ARX, settings: ControlSettings, reference: Reference,
                 tip_rows: np.ndarray, tip_index: np.ndarray | None = None,
                 process_std: float = 0.01, offset_std: float = 0.001) -> None:
        if not (process_std > 0 and offset_std > 0):
            raise ValueError(f"process_std and offset_std must be > 0 (mm), got "
                             f"{process_std!r}, {offset_std!r}")
        super().__init__(settings, reference, model.n_inputs)
        tip_index = np.arange(3) if tip_index is None else np.asarray(tip_index, np.intp)
        if model.n_obs != 3 or sorted(tip_index.tolist()) != [0, 1, 2]:
            raise ValueError(f"the ARX model observes {model.n_obs} coordinates; its state "
                             f"is the measured tip alone, so it must be a model of the tip's "
                             f"3 (arx.observed = 'tip')")
        self.model = model
        self.rows = np.asarray(tip_rows, dtype=np.intp)[np.argsort(tip_index)]
        s = settings
        self.hold = s.substeps
        self.T = int(s.horizon)
        ss = model.state_space()
        self.ss = ss
        F, G, h = held_model(model, self.hold)
        N = ss.n_state
        self._Fa = np.block([[ss.F, np.zeros((N, 3))], [np.zeros((3, N)), np.eye(3)]])
        self._Ga = np.vstack([ss.G, np.zeros((3, self.m))])
        self._ha = np.r_[ss.h, np.zeros(3)]
        self._Ca = np.hstack([ss.C, np.eye(3)])
        Q = np.zeros((N + 3, N + 3))
        Q[np.arange(3), np.arange(3)] = process_std ** 2
        Q[N + np.arange(3), N + np.arange(3)] = offset_std ** 2
        # A noise-free measurement still gets a (tiny) weight: the DARE needs R > 0.
        R = max(s.noise_std, 1e-3) ** 2 * np.eye(3)
        self.L = observer_gain(self._Fa, self._Ca, Q, R)
        self.C_p = ss.C[tip_index][s.axes]
        # The offset's coordinates that are the tracked ones.
        self._tracked = tip_index[s.axes]
        self.C_p.setflags(write=False)
        # Read-only, the same objects at every call: the QP keeps its condensed matrices.
        self._F, self._G, self._h = (np.broadcast_to(a, (self.T,) + a.shape) for a in (F, G, h))
        lo, hi = s.box
        self.qp = TrackingQP(
            ss.n_state, self.m, self.T, self.C_p, np.zeros(len(s.track)), q_weight=s.q_weight,
            r_weight=s.r_weight, u_min=s.u_min, u_max=s.u_upper, p_lo=lo, p_hi=hi,
            slack_penalty=s.slack_penalty, eps=s.qp_eps, max_iter=s.qp_max_iter,
            solver=s.qp_solver)
        self.reset()

    def reset(self) -> None:
        """Forget the measurement history, the plan, the held input and the statistics."""
        self.calls, self.plans = [], []
        self._u_hold = np.zeros(self.m)
        self._U = np.zeros((self.T, self.m))
        self._z: np.ndarray | None = None

    @property
    def estimate(self) -> np.ndarray:
        """The estimated state: the tip history [p_k; …; p_{k-d}] (3 (d + 1),), mm."""
        N = self.ss.n_state
        return np.zeros(N) if self._z is None else self._z[:N]

    @property
    def offset(self) -> np.ndarray:
        """The estimated output offset d̂ of the tip (3,), mm, in the model's column order."""
        return np.zeros(3) if self._z is None else self._z[self.ss.n_state:]

    def _observe(self, y_tip: np.ndarray) -> None:
        """One step of the filter: predict under the input held since the last step,
        correct with the measured tip (at the first: the tip held for d steps, no offset)."""
        if self._z is None:
            self._z = np.r_[self.ss.state(np.tile(y_tip, (self.model.delays + 1, 1))),
                            np.zeros(3)]
            return
        z = self._Fa @ self._z + self._Ga @ self._u_hold + self._ha
        self._z = z + self.L @ (y_tip - self._Ca @ z)

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        """Input over [t, t + feedback_dt]; a new plan every ``control.dt``."""
        s = self.settings
        k = self._tick(t)
        self._observe(np.asarray(y, dtype=float)[self.rows])
        if k < self._start_tick:
            self._u_hold = np.zeros(self.m)
            return self._u_hold
        if (k - self._start_tick) % self.hold != 0:
            return self._u_hold
        t_call = time.perf_counter()
        target = self.reference(t + s.dt * np.arange(self.T + 1))
        guess = self._shift(self._U, 1)
        # The plan's tracked output is the model's plus the offset.
        self.qp.p_ref = self.offset[self._tracked]
        res = self.qp.solve(self.estimate, self._F, self._G, self._h, target, u_warm=guess)
        fallback = not res.ok
        self._U = res.u if res.ok else guess
        self.plans.append(Plan(t, s.dt, res.X, self._U, res.X @ self.C_p.T + self.qp.p_ref))
        viol = float(np.max(res.slack)) if res.ok else 0.0
        self.calls.append(CallRecord(t, 1, res.iterations, res.seconds,
                                     time.perf_counter() - t_call, res.ok, fallback,
                                     int(not res.ok), 0, viol))
        self._u_hold = np.clip(self._U[0], s.u_min, s.u_upper)
        return self._u_hold
