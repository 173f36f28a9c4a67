"""The linear delay model (ARX) of observed positions: its least-squares fit, its batched
open-loop prediction and its state-space form for control.

With d delays the model predicts the next increment of the n observed coordinates from
the last d + 1 observations, the input and a constant::

    y_{k+1} = y_k + A [y_k; y_{k-1}; …; y_{k-d}] + B u_k + c

Its state-space form (:meth:`ARX.state_space`) stacks the last d + 1 observations, newest
first, x_k = [y_k; y_{k-1}; …; y_{k-d}] (n (d + 1),); only u_k enters, so no past input is
part of the state::

    x_{k+1} = F x_k + G u_k + h,      y_k = C x_k

F's first block row is [I 0 … 0] + A, the rows below shift the stack by one block, G and
h are B and c in the first block. Both forms give the same numbers: a rollout of one is a
rollout of the other.

The fit takes episodes that have ``y`` (T, n), ``u`` (T, m), ``kind`` and ``n_samples``
(:class:`softrom.core.prediction.Episode`); positions in mm, inputs in the episodes' units.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

__all__ = ["ARX", "ARXStateSpace"]


@dataclass(frozen=True, eq=False)
class ARXStateSpace:
    """The ARX model as x⁺ = F x + G u + h, y = C x (module docstring).

    Attributes
    ----------
    F : ndarray, shape (n (d + 1), n (d + 1))
        State matrix (1).
    G : ndarray, shape (n (d + 1), m)
        Input matrix (mm per input unit).
    h : ndarray, shape (n (d + 1),)
        Constant (mm).
    C : ndarray, shape (n, n (d + 1))
        The newest observation y_k of the state (1).
    """

    F: np.ndarray
    G: np.ndarray
    h: np.ndarray
    C: np.ndarray

    @property
    def n_state(self) -> int:
        """State size n (d + 1)."""
        return int(self.F.shape[0])

    def state(self, y_history: np.ndarray) -> np.ndarray:
        """The state of measured observations, oldest first as the prediction protocol
        orders them.

        Parameters
        ----------
        y_history : ndarray, shape (..., >= d + 1, n)
            y_{k-d} … y_k (mm), newest last; older rows are ignored.

        Returns
        -------
        ndarray, shape (..., n (d + 1))
            x_k = [y_k; …; y_{k-d}].
        """
        y_history = np.asarray(y_history, dtype=float)
        n = self.C.shape[0]
        rows = self.n_state // n
        newest_first = y_history[..., :-rows - 1:-1, :]
        return newest_first.reshape(*y_history.shape[:-2], rows * n)


@dataclass(frozen=True, eq=False)
class ARX:
    """Linear delay model of the observation increment, fitted by least squares.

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

    @property
    def n_obs(self) -> int:
        """Observed coordinates n."""
        return int(self.c.shape[0])

    @property
    def n_inputs(self) -> int:
        """Inputs m."""
        return int(self.B.shape[1])

    @classmethod
    def fit(cls, episodes: Sequence[Any], delays: int, *,
            inputs: Literal["runs", "all"] = "runs", ridge: float = 0.0) -> ARX:
        """Least-squares fit on every step of the given episodes.

        Every sample k ≥ d with a successor gives one equation for the increment
        y_{k+1} - y_k. Regressors are centred and scaled to unit standard deviation per
        column before each solve (an exact reparametrisation, for conditioning).

        Parameters
        ----------
        episodes : sequence of Episode
            Training recordings with the same observed columns and inputs; which ones
            (runs only, or decays and runs) is the caller's choice.
        delays : int
            d ≥ 0.
        inputs : {"runs", "all"}
            ``"all"``: A, B and c from one joint fit on every episode. ``"runs"``: A from
            that joint fit, then B and c refitted on the controlled runs alone with A held
            (large free decays otherwise dominate the input response); the same as
            ``"all"`` when every episode, or none, is a run.
        ridge : float
            λ ≥ 0: each solve minimises |X θ - Y|² + λ N |θ|² over the scaled
            coefficients θ (the constant is not penalised), N the number of equations, so
            λ is a share of each regressor's variance; 0 is plain least squares.

        Returns
        -------
        ARX

        Raises
        ------
        ValueError
            Naming the argument: no usable episode, mismatched columns, fewer equations than
            unknowns, a negative ridge.
        """
        if isinstance(delays, bool) or int(delays) != delays or delays < 0:
            raise ValueError(f"delays: must be a whole number >= 0, got {delays}")
        d = int(delays)
        if inputs not in ("runs", "all"):
            raise ValueError(f"inputs: must be 'runs' or 'all', got {inputs!r}")
        if not ridge >= 0:
            raise ValueError(f"ridge: must be >= 0, got {ridge}")
        episodes = list(episodes)
        if not episodes:
            raise ValueError("episodes: no episode to fit")
        for i, ep in enumerate(episodes):
            if not all(hasattr(ep, a) for a in ("y", "u", "kind", "n_samples")):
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
        coef, const = _lstsq(X, Y, "episodes", ridge)
        A, B = coef[:p].T, coef[p:].T
        runs = [ep for ep in usable if ep.kind == "run"]
        if inputs == "runs" and 0 < len(runs) < len(usable):
            X, Y = _stack([_regression(ep, d) for ep in runs])
            coef, const = _lstsq(X[:, p:], Y - X[:, :p] @ A.T, "episodes (the runs)", ridge)
            B = coef.T
        return cls(A=A, B=B, c=const, delays=d)

    def predict(self, y_history: np.ndarray, u_window: np.ndarray,
                u_history: np.ndarray) -> np.ndarray:
        """Batched open-loop rollout (the :class:`softrom.core.prediction.Predictor`
        protocol), using the newest d + 1 rows of the history.

        Parameters
        ----------
        y_history : ndarray, shape (W, >= d + 1, n_obs)
            Measured y_{k-d} … y_k (mm), newest last.
        u_window : ndarray, shape (W, H, m)
            Inputs u_k … u_{k+H-1}.
        u_history : ndarray, shape (W, d, m)
            Not used: only u_k enters a step.

        Returns
        -------
        ndarray, shape (W, H, n_obs)
            Predicted y_{k+1} … y_{k+H} (mm).
        """
        d, n = self.delays, self.n_obs
        y_history = np.asarray(y_history, dtype=float)
        if y_history.ndim != 3 or y_history.shape[1] < d + 1 or y_history.shape[2] != n:
            raise ValueError(f"y_history: this ARX model needs shape (W, >= {d + 1}, {n}) "
                             f"(its delays + 1 samples of {n} observed coordinates), got "
                             f"{y_history.shape}")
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

    def state_space(self) -> ARXStateSpace:
        """The model as x⁺ = F x + G u + h, y = C x, x = [y_k; …; y_{k-d}] (exact)."""
        n, d, m = self.n_obs, self.delays, self.n_inputs
        N = n * (d + 1)
        F = np.zeros((N, N))
        F[:n] = self.A
        F[:n, :n] += np.eye(n)
        F[n:, :-n] = np.eye(N - n)
        G = np.zeros((N, m))
        G[:n] = self.B
        h = np.zeros(N)
        h[:n] = self.c
        C = np.zeros((n, N))
        C[:, :n] = np.eye(n)
        return ARXStateSpace(F=F, G=G, h=h, C=C)


def _stack(rows: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])


def _lstsq(X: np.ndarray, Y: np.ndarray, what: str, ridge: float = 0.0
           ) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients G and constant c of the (ridge) least-squares fit Y ≈ X G + c."""
    if X.shape[0] < X.shape[1] + 1:
        raise ValueError(f"{what}: {X.shape[0]} steps are too few for the {X.shape[1] + 1} "
                         f"unknowns per coordinate")
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale == 0] = 1.0              # a constant column is carried by the constant
    Xs = np.hstack([(X - mean) / scale, np.ones((X.shape[0], 1))])
    if ridge > 0:
        # Centred columns are orthogonal to the constant: the penalty leaves it the mean.
        penalty = np.sqrt(ridge * X.shape[0]) * np.eye(X.shape[1], X.shape[1] + 1)
        Xs = np.vstack([Xs, penalty])
        Y = np.vstack([Y, np.zeros((X.shape[1], Y.shape[1]))])
    theta, *_ = np.linalg.lstsq(Xs, Y, rcond=None)
    coef = theta[:-1] / scale[:, None]
    return coef, theta[-1] - mean @ coef


def _regression(ep: Any, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows [y_k; …; y_{k-d}; u_k] and increments y_{k+1} - y_k for k = d … T-2."""
    T = ep.n_samples
    k = np.arange(d, T - 1)
    lagged = [ep.y[k - i] for i in range(d + 1)]
    X = np.hstack([*lagged, ep.u[k]])
    return X, ep.y[k + 1] - ep.y[k]
