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

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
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


@dataclass(frozen=True, eq=False)
class ARX:
    """Linear delay model of the observation increment, fitted by least squares.

    One step from sample k::

        y_{k+1} = y_k + A [y_k; y_{k-1}; …; y_{k-d}] + B u_k + c

    Attributes
    ----------
    A : ndarray, shape (n_obs, n_obs (d + 1))
        Coefficients of the stacked observations, newest (y_k) first (1).
    B : ndarray, shape (n_obs, m)
        Input coefficients (mm per input unit).
    c : ndarray, shape (n_obs,)
        Constant increment (mm).
    delays : int
        d: the model uses y_{k-d} … y_k.
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    delays: int

    def __post_init__(self) -> None:
        A, B, c = (np.asarray(a, dtype=float) for a in (self.A, self.B, self.c))
        n = c.shape[0]
        if A.shape != (n, n * (self.delays + 1)) or B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"ARX: A {A.shape}, B {B.shape}, c {c.shape} do not fit "
                             f"n_obs = {n} and delays = {self.delays}")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "c", c)

    @classmethod
    def fit(cls, episodes: Sequence[Episode], delays: int, *,
            inputs: Literal["runs", "all"] = "runs") -> ARX:
        """Least-squares fit on every step of the given episodes.

        Every sample k ≥ d with a successor gives one equation for the increment
        y_{k+1} - y_k. Regressors are centred and scaled per column before each solve (an
        exact reparametrisation, for conditioning only).

        Parameters
        ----------
        episodes : sequence of Episode
            Training recordings, with the same observed columns and inputs; which ones
            (runs only, or decays and runs) is the caller's choice.
        delays : int
            d ≥ 0.
        inputs : {"runs", "all"}
            ``"all"``: A, B and c from one joint fit on every episode. ``"runs"``: A from
            that joint fit, then B and c refitted on the controlled runs alone with A held
            (large free decays otherwise dominate the input response); the same as
            ``"all"`` when every episode, or none, is a run.

        Returns
        -------
        ARX

        Raises
        ------
        ValueError
            Naming the argument: no usable episode, mismatched columns, fewer equations than
            unknowns.
        """
        if isinstance(delays, bool) or int(delays) != delays or delays < 0:
            raise ValueError(f"delays: must be a whole number >= 0, got {delays}")
        d = int(delays)
        if inputs not in ("runs", "all"):
            raise ValueError(f"inputs: must be 'runs' or 'all', got {inputs!r}")
        episodes = list(episodes)
        if not episodes:
            raise ValueError("episodes: no episode to fit")
        for i, ep in enumerate(episodes):
            if not isinstance(ep, Episode):
                raise ValueError(f"episodes[{i}]: must be an Episode, got {type(ep).__name__}")
            if (ep.y.shape[1], ep.u.shape[1]) != (episodes[0].y.shape[1],
                                                  episodes[0].u.shape[1]):
                raise ValueError(f"episodes[{i}]: {ep.y.shape[1]} observed columns and "
                                 f"{ep.u.shape[1]} inputs, episodes[0] has "
                                 f"{episodes[0].y.shape[1]} and {episodes[0].u.shape[1]}")
        usable = [ep for ep in episodes if ep.n_samples >= d + 2]
        if not usable:
            raise ValueError(f"episodes: none has the delays + 2 = {d + 2} samples a step "
                             f"needs")
        n = episodes[0].y.shape[1]
        p = n * (d + 1)
        X, Y = _stack([_regression(ep, d) for ep in usable])
        coef, const = _lstsq(X, Y, "episodes")
        A, B = coef[:p].T, coef[p:].T
        runs = [ep for ep in usable if ep.kind == "run"]
        if inputs == "runs" and 0 < len(runs) < len(usable):
            X, Y = _stack([_regression(ep, d) for ep in runs])
            coef, const = _lstsq(X[:, p:], Y - X[:, :p] @ A.T, "episodes (the runs)")
            B = coef.T
        return cls(A=A, B=B, c=const, delays=d)

    def predict(self, y_history: np.ndarray, u_window: np.ndarray,
                u_history: np.ndarray) -> np.ndarray:
        """Batched open-loop rollout (:class:`Predictor`), using the newest d + 1 rows."""
        d, n = self.delays, self.c.shape[0]
        y_history = _history(y_history, d, n, "this ARX model")
        u_window = np.asarray(u_window, dtype=float)
        W, H, _ = u_window.shape
        # newest first, as A's columns
        z = y_history[:, :-d - 2:-1, :].reshape(W, n * (d + 1))
        drive = u_window @ self.B.T + self.c                     # (W, H, n)
        out = np.empty((W, H, n))
        for j in range(H):
            nxt = z[:, :n] + z @ self.A.T + drive[:, j]
            out[:, j] = nxt
            z = np.concatenate([nxt, z[:, :-n]], axis=1) if d else nxt
        return out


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


def _stack(rows: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])


def _lstsq(X: np.ndarray, Y: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients G and constant c of the least-squares fit Y ≈ X G + c."""
    if X.shape[0] < X.shape[1] + 1:
        raise ValueError(f"{what}: {X.shape[0]} steps are too few for the {X.shape[1] + 1} "
                         f"unknowns per coordinate")
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale == 0] = 1.0              # a constant column is carried by the constant
    Xs = np.hstack([(X - mean) / scale, np.ones((X.shape[0], 1))])
    theta, *_ = np.linalg.lstsq(Xs, Y, rcond=None)
    coef = theta[:-1] / scale[:, None]
    return coef, theta[-1] - mean @ coef


def _regression(ep: Episode, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows [y_k; …; y_{k-d}; u_k] and increments y_{k+1} - y_k for k = d … T-2."""
    T = ep.n_samples
    k = np.arange(d, T - 1)
    lagged = [ep.y[k - i] for i in range(d + 1)]
    X = np.hstack([*lagged, ep.u[k]])
    return X, ep.y[k + 1] - ep.y[k]
