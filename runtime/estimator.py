"""State estimators at the feedback rate: the EKF on the PWA model and a Luenberger observer."""

from __future__ import annotations

import numpy as np
import scipy.linalg
from softrom.core.riccati import observer_gain
from softrom.runtime.model import ReducedModel

__all__ = ["EKF", "Luenberger", "observer_gain"]


class EKF:
    """Extended Kalman filter on the PWA model (docs/method.md, estimator).

    The Jacobians of the PWA map are those of the nearest point, so the prediction is
    ``x- = A_i x + B_i u + d_i`` and ``P- = A_i P A_i' + W``.

    Parameters
    ----------
    model : ReducedModel
    dt : float
        Filter step (s); the model must have this rate.
    measurement_variance : float
        Variance of the measurement noise on every output (mm², (mm/s)²).
    process_covariance : ndarray, shape (n, n), optional
        Default: :meth:`ReducedModel.process_noise` at ``dt``.
    """

    def __init__(self, model: ReducedModel, dt: float, measurement_variance: float,
                 process_covariance: np.ndarray | None = None) -> None:
        self.model = model
        self.dm = model.rate(dt)
        self.dt = dt
        self.W = model.process_noise(dt) if process_covariance is None else process_covariance
        p = model.C_y.shape[0]
        self.V = max(float(measurement_variance), 1e-12) * np.eye(p)
        self.reset()

    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Prior: ``x0`` (default 0, the reference) with covariance ``P0`` (default I)."""
        n = self.model.n_state
        self.x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).copy()
        self.P = np.eye(n) if P0 is None else np.asarray(P0, dtype=float).copy()

    def predict(self, u: np.ndarray) -> None:
        """Time update with the input applied over the last step (mN)."""
        i = self.model.nearest(self.x)
        A = self.dm.A[i]
        self.x = A @ self.x + self.dm.B[i] @ u + self.dm.d[i]
        self.P = A @ self.P @ A.T + self.W

    def correct(self, y: np.ndarray) -> np.ndarray:
        """Measurement update; returns the estimate (shape (n,))."""
        C = self.model.C_y
        PCt = self.P @ C.T
        S = C @ PCt + self.V
        try:
            cho = scipy.linalg.cho_factor(S, check_finite=False)
            K = scipy.linalg.cho_solve(cho, PCt.T, check_finite=False).T
        except np.linalg.LinAlgError:
            # Round-off made S indefinite: a least-squares gain keeps the loop running.
            K = np.linalg.lstsq(S, PCt.T, rcond=None)[0].T
        innovation = y - C @ self.x - self.model.y_ref
        self.x = self.x + K @ innovation
        # Joseph form: keeps P symmetric positive definite in floating point.
        IKC = np.eye(self.x.size) - K @ C
        self.P = IKC @ self.P @ IKC.T + K @ self.V @ K.T
        return self.x

    def update(self, y: np.ndarray, u_prev: np.ndarray | None) -> np.ndarray:
        """Predict with ``u_prev`` (skipped when ``None``: the first sample), then correct."""
        if u_prev is not None:
            self.predict(u_prev)
        return self.correct(y)


class Luenberger:
    """Fixed-gain observer on a one-point (linear) model: the ROMPC baseline's estimator.

    Parameters
    ----------
    model : ReducedModel
        Uses point 0's discretisation at ``dt``.
    dt : float
    gain : ndarray, shape (n, p)
        Observer gain L (filter form).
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

    def update(self, y: np.ndarray, u_prev: np.ndarray | None) -> np.ndarray:
        """Predict with ``u_prev`` (skipped when ``None``), then correct with ``y``."""
        if u_prev is not None:
            self.x = self.A @ self.x + self.B @ u_prev + self.d
        self.x = self.x + self.L @ (y - self.model.C_y @ self.x - self.model.y_ref)
        return self.x
