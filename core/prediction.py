"""Open-loop prediction on recordings: the windowed tip RMSE and two baselines.

Episodes (:class:`Episode`) and the metric (:func:`windowed_rmse`) are defined in
:mod:`softrom.core.windows` and re-exported here. A predictor with ``delays`` = d starts
from the window's start sample k and the d samples before it and is driven by the recorded
inputs (the :class:`Predictor` protocol)::

    y_history = y[k-d .. k]      (d + 1, n_obs)   oldest first, newest (y_k) last
    u_history = u[k-d .. k-1]    (d, m)           the inputs between those samples
    u_window  = u[k .. k+H-1]    (H, m)
    y_pred    ≈ y[k+1 .. k+H]    (H, n_obs)       the first predicted sample is one step on

:func:`windowed_rmse` places consecutive, non-overlapping windows of H steps from the first
sample with d samples before it, k = d, d + H, d + 2H, … while k + H ≤ T - 1, and pools the
squared 3-D tip distance of every predicted sample of every window and every episode. The
baselines :class:`Persistence` and :class:`ARX` implement the protocol, and
:class:`SSMPredictor` and :class:`KoopmanPredictor` adapt the SSM and Koopman models to it,
so every model kind is scored on the same windows by the same numbers.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from softrom.core.arx import ARX
from softrom.core.koopman import KoopmanModel
from softrom.core.ssm import SSMDiverged, SSMModel
from softrom.core.windows import (
    Episode,
    horizon_label,
    horizon_steps,
    window_starts,
    windowed_rmse,
)

__all__ = [
    "ARX",
    "Episode",
    "KoopmanPredictor",
    "Persistence",
    "Predictor",
    "SSMPredictor",
    "horizon_label",
    "horizon_steps",
    "window_starts",
    "windowed_rmse",
]


class Predictor(Protocol):
    """What :func:`windowed_rmse` needs of a model: its delays and a batched prediction.

    Attributes
    ----------
    delays : int
        Samples d before the window's start that a prediction uses.
    """

    delays: int

    def predict(self, y_history: np.ndarray, u_window: np.ndarray,
                u_history: np.ndarray) -> np.ndarray:
        """Predict W windows at once (module docstring for which samples).

        Parameters
        ----------
        y_history : ndarray, shape (W, d + 1, n_obs)
            Measured observations y_{k-d} … y_k (mm), newest last.
        u_window : ndarray, shape (W, H, m)
            Recorded inputs u_k … u_{k+H-1}.
        u_history : ndarray, shape (W, d, m)
            Recorded inputs u_{k-d} … u_{k-1}.

        Returns
        -------
        ndarray, shape (W, H, n_obs)
            Predicted y_{k+1} … y_{k+H} (mm).
        """
        ...


# ------------------------------------------------------------------ baselines

class Persistence:
    """Hold the last measured observation: ŷ_{k+j} = y_k for j = 1 … H.

    Nothing is fitted; the inputs are ignored. ``delays`` is 0.
    """

    delays = 0

    def predict(self, y_history: np.ndarray, u_window: np.ndarray,
                u_history: np.ndarray) -> np.ndarray:
        """Batched prediction (:class:`Predictor`): every row is ``y_history[:, -1]``."""
        y_history = np.asarray(y_history, dtype=float)
        H = np.asarray(u_window).shape[1]
        return np.repeat(y_history[:, -1:, :], H, axis=1)


# ------------------------------------------------------------------ the models as predictors

def _history(y_history: np.ndarray, delays: int, n_obs: int, what: str) -> np.ndarray:
    """``y_history`` as (W, >= delays + 1, n_obs) floats, or a ValueError saying why not."""
    y_history = np.asarray(y_history, dtype=float)
    if y_history.ndim != 3 or y_history.shape[1] < delays + 1 or y_history.shape[2] != n_obs:
        raise ValueError(f"y_history: {what} needs shape (W, >= {delays + 1}, {n_obs}) (its "
                         f"delays + 1 samples of {n_obs} observed coordinates), got "
                         f"{y_history.shape}")
    return y_history


class SSMPredictor:
    """An :class:`~softrom.core.ssm.SSMModel` of the tip as a :class:`Predictor`.

    The window's history y_{k-d} … y_k, minus ``origin``, is the delay-embedded observable;
    its chart coordinates are integrated with the recorded inputs
    (:meth:`SSMModel.rollout`) and mapped to the newest tip sample. A rollout that diverges
    predicts NaN, which :func:`windowed_rmse` scores as ``inf``.

    Parameters
    ----------
    model : SSMModel
        Fitted at the episodes' sample step.
    origin : array_like, shape (n_out,), optional
        The position (mm) the model's coordinates are relative to (a rest position);
        zero when the observations already are relative.
    """

    def __init__(self, model: SSMModel, origin: np.ndarray | None = None) -> None:
        self.model = model
        self.delays = model.delays
        self.origin = (np.zeros(model.n_out) if origin is None
                       else np.asarray(origin, dtype=float).reshape(model.n_out))

    def predict(self, y_history: np.ndarray, u_window: np.ndarray,
                u_history: np.ndarray) -> np.ndarray:
        """Batched prediction (:class:`Predictor`), n_obs = the model's ``n_out``."""
        m, d = self.model, self.delays
        y_history = _history(y_history, d, m.n_out, "an SSM model of the tip")
        W = y_history.shape[0]
        observable = (y_history[:, y_history.shape[1] - d - 1:] - self.origin).reshape(W, -1)
        u = np.swapaxes(np.asarray(u_window, dtype=float), 0, 1)           # (H, W, m)
        try:
            X = m.rollout(m.reduce(observable), u, what="prediction")
        except SSMDiverged:
            return np.full((W, u.shape[0], m.n_out), np.nan)
        return np.swapaxes(m.output(X[1:]), 0, 1) + self.origin


class KoopmanPredictor:
    """A :class:`~softrom.core.koopman.KoopmanModel` of the tip as a :class:`Predictor`.

    The lift of (p_k, p_{k-1}, u_{k-1}) is propagated by ψ⁺ = A ψ + B_u u + d with the
    recorded inputs and read out as C ψ + c (:meth:`KoopmanModel.affine`,
    :meth:`KoopmanModel.position_map`); ``delays`` is 1. The model's ``dt`` must be the
    episodes' sample step.
    """

    delays = 1

    def __init__(self, model: KoopmanModel) -> None:
        self.model = model

    def predict(self, y_history: np.ndarray, u_window: np.ndarray,
                u_history: np.ndarray) -> np.ndarray:
        """Batched prediction (:class:`Predictor`), n_obs = 3."""
        y_history = _history(y_history, 1, 3, "a Koopman model of the tip")
        u_window = np.asarray(u_window, dtype=float)
        A, B, offset = self.model.affine()
        C, c = self.model.position_map()
        psi = self.model.lift(y_history[:, -1], y_history[:, -2],
                              np.asarray(u_history, dtype=float)[:, -1])
        out = np.empty(u_window.shape[:2] + (3,))
        with np.errstate(over="ignore", invalid="ignore"):
            for j in range(u_window.shape[1]):
                psi = psi @ A.T + u_window[:, j] @ B.T + offset
                out[:, j] = psi @ C.T + c
        return out
