"""State estimators at the feedback rate: one extended Kalman filter, a Luenberger observer.

:class:`ExtendedKalmanFilter` is the one EKF: it filters any :class:`FilterModel` (a
prediction with its Jacobian, an innovation with its Jacobian). :class:`EKF` is it on the PWA
model (the TPWL controller's); the SSMR controller runs it on its SSM with a tip offset
(:mod:`softrom.runtime.ssmr`). The observer gain of the Luenberger observer is
:func:`softrom.core.riccati.observer_gain`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs
from softrom.runtime.model import ReducedModel
from softrom.runtime.scp import _Rollout

__all__ = ["EKF", "ExtendedKalmanFilter", "FilterModel", "Luenberger"]


class FilterModel(Protocol):
    """The model an :class:`ExtendedKalmanFilter` filters, linearised where it is asked.

    Attributes
    ----------
    n_state : int
        n, the length of the filtered state.
    """

    n_state: int

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state one filter step after ``x`` (n,) under input ``u`` (m,), and the
        Jacobian F (n, n) of that map at ``x``."""

    def innovation(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The measurement ``y`` (p,) minus its prediction at ``x``, and the Jacobian H
        (p, n) of the prediction at ``x``."""


class ExtendedKalmanFilter:
    """Extended Kalman filter (docs/method.md, estimator).

    Time update ``x- = f(x, u)``, ``P- = F P F' + W``; measurement update with the gain
    ``K = P H' (H P H' + V)^-1`` (Cholesky; a least-squares gain if round-off made
    ``H P H' + V`` indefinite) and the covariance in Joseph form, which keeps P symmetric
    positive definite in floating point.

    Parameters
    ----------
    model : FilterModel
    process_covariance : ndarray, shape (n, n)
        W.
    measurement_covariance : ndarray, shape (p, p)
        V.
    """

    def __init__(self, model: FilterModel, process_covariance: np.ndarray,
                 measurement_covariance: np.ndarray) -> None:
        self.system = model
        self.W = np.asarray(process_covariance, dtype=float)
        self.V = np.asarray(measurement_covariance, dtype=float)
        # K V K' of a diagonal V is (K * diag V) K' to the last bit (the product's other
        # terms are exact zeros), one matrix product fewer per step.
        diagonal = np.array_equal(self.V, np.diag(np.diag(self.V)))
        self._v = np.diag(self.V).copy() if diagonal else None
        self._eye = np.eye(model.n_state)
        self.reset()

    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Prior: ``x0`` (default 0) with covariance ``P0`` (default I)."""
        n = self.system.n_state
        self.x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).copy()
        self.P = np.eye(n) if P0 is None else np.asarray(P0, dtype=float).copy()
        self._ready: tuple | None = None

    def predict(self, u: np.ndarray) -> None:
        """Time update with the input applied over the last step."""
        self.x, F = self.system.predict(self.x, u)
        self.P = F @ self.P @ F.T + self.W

    def correct(self, y: np.ndarray) -> np.ndarray:
        """Measurement update; returns the estimate (shape (n,))."""
        innovation, H = self.system.innovation(self.x, y)
        K = self._gain(H)
        self.x = self.x + K @ innovation
        self.P = self._corrected_covariance(K, H)
        return self.x

    def _gain(self, H: np.ndarray) -> np.ndarray:
        """The measurement update's gain K (n, p) at the prior covariance."""
        PHt = self.P @ H.T
        S = H @ PHt + self.V
        # LAPACK's Cholesky directly: scipy's cho_factor / cho_solve call these very
        # routines, behind checks that cost more than the factorisation at this size.
        c, info = _potrf(S, lower=False, overwrite_a=False, clean=False)
        if info == 0:
            K, info = _potrs(c, PHt.T, lower=False, overwrite_b=False)
            K = K.T
        if info != 0:
            # Round-off made S indefinite: a least-squares gain keeps the loop running.
            K = np.linalg.lstsq(S, PHt.T, rcond=None)[0].T
        return K

    def _corrected_covariance(self, K: np.ndarray, H: np.ndarray) -> np.ndarray:
        """The covariance after the measurement update with gain ``K`` (Joseph form)."""
        IKH = self._eye - K @ H
        KVKt = (K * self._v) @ K.T if self._v is not None else K @ self.V @ K.T
        return IKH @ self.P @ IKH.T + KVKt

    def prepare(self, u: np.ndarray) -> None:
        """Compute ahead what the next ``update(y, u)``, with this very array ``u``, needs
        before it sees ``y``: the time update, the gain and the corrected covariance (none
        depends on the measurement). That update then only corrects the state, to the
        same bits; an update with another input undoes this first."""
        before = (self.x, self.P)
        self.predict(u)
        _, H = self.system.innovation(self.x, np.zeros(self.V.shape[0]))
        K = self._gain(H)
        self._ready = (u, before, K, self._corrected_covariance(K, H))

    def update(self, y: np.ndarray | None, u_prev: np.ndarray | None) -> np.ndarray:
        """Predict with ``u_prev`` (skipped when ``None``: the first sample), then correct
        with ``y`` (skipped when ``None``: no valid measurement this step)."""
        ready, self._ready = self._ready, None
        if ready is not None:
            u, before, K, P = ready
            if u is u_prev:
                if y is not None:
                    self.x = self.x + K @ self.system.innovation(self.x, y)[0]
                    self.P = P
                return self.x
            self.x, self.P = before
        if u_prev is not None:
            self.predict(u_prev)
        return self.x if y is None else self.correct(y)


class _PWAFilterModel:
    """The PWA model at one rate as a :class:`FilterModel`: the Jacobians of the PWA map are
    those of the nearest point, the measurement ``y = C x + c`` (rows of ``C_y``, ``y_ref``)
    is linear."""

    def __init__(self, model: ReducedModel, dt: float, rows: np.ndarray | None = None) -> None:
        self.model = model
        self.dm = model.rate(dt)
        # The nearest point of every step, compiled (the interpreter's cost of the metric's
        # query exceeds its arithmetic at this size): the same point as model.nearest.
        self._nearest = _Rollout(model, dt).nearest
        self.n_state = model.n_state
        rows = slice(None) if rows is None else np.asarray(rows, dtype=np.intp)
        self.C = np.ascontiguousarray(model.C_y[rows])
        self.c = model.y_ref[rows]

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = self._nearest(x)
        A = self.dm.A[i]
        return A @ x + self.dm.B[i] @ u + self.dm.d[i], A

    def innovation(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return y - self.C @ x - self.c, self.C


class EKF(ExtendedKalmanFilter):
    """The extended Kalman filter on the PWA model: ``x- = A_i x + B_i u + d_i``,
    ``P- = A_i P A_i' + W`` with i the point nearest to x.

    Parameters
    ----------
    model : ReducedModel
    dt : float
        Filter step (s); the model must have this rate.
    measurement_variance : float
        Variance of the measurement noise on every output (mm², (mm/s)²).
    process_covariance : ndarray, shape (n, n), optional
        Default: :meth:`ReducedModel.process_noise` at ``dt``.
    rows : ndarray of int, optional
        The entries of ``y = C_y x + y_ref`` the measurement holds, in that order (default
        all); the last 3k rows (the positions q) alone make the filter estimate the
        velocities.
    """

    def __init__(self, model: ReducedModel, dt: float, measurement_variance: float,
                 process_covariance: np.ndarray | None = None,
                 rows: np.ndarray | None = None) -> None:
        self.model = model
        self.dt = dt
        W = model.process_noise(dt) if process_covariance is None else process_covariance
        system = _PWAFilterModel(model, dt, rows)
        V = max(float(measurement_variance), 1e-12) * np.eye(system.C.shape[0])
        super().__init__(system, W, V)


class Luenberger:
    """Fixed-gain observer on a one-point (linear) model: the ROMPC baseline's estimator.

    Parameters
    ----------
    model : ReducedModel
        Uses point 0's discretisation at ``dt``.
    dt : float
    gain : ndarray, shape (n, p)
        Observer gain L (filter form), :func:`softrom.core.riccati.observer_gain`.
    """

    def __init__(self, model: ReducedModel, dt: float, gain: np.ndarray) -> None:
        self.model = model
        dm = model.rate(dt)
        self.A, self.B, self.d = dm.A[0], dm.B[0], dm.d[0]
        self.L = np.asarray(gain, dtype=float)
        if self.L.shape != (model.n_state, model.C_y.shape[0]):
            raise ValueError(f"observer gain: expected shape {(model.n_state, model.C_y.shape[0])}"
                             f", got {self.L.shape}")
        self.reset()

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Start from ``x0`` (default 0, the reference)."""
        self.x = np.zeros(self.model.n_state) if x0 is None else np.asarray(x0, float).copy()

    def prepare(self, u: np.ndarray) -> None:
        """Nothing to compute ahead: an update is two products."""

    def update(self, y: np.ndarray | None, u_prev: np.ndarray | None) -> np.ndarray:
        """Predict with ``u_prev`` (skipped when ``None``), then correct with ``y`` (skipped
        when ``None``: no valid measurement this step)."""
        if u_prev is not None:
            self.x = self.A @ self.x + self.B @ u_prev + self.d
        if y is not None:
            self.x = self.x + self.L @ (y - self.model.C_y @ self.x - self.model.y_ref)
        return self.x
