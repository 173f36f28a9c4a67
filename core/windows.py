"""Windows over recordings and the open-loop tip RMSE every model is scored by.

An :class:`Episode` is one recording sampled every ``dt`` s: times ``t`` (T,), inputs ``u``
(T, m) in the log's units (row k is held from t_k to t_{k+1}, so the last row drives
nothing) and observed coordinates ``y`` (T, n_obs) in mm, three of which (``tip``) are the
point a controller tracks.

A prediction with ``delays`` = d starts from the window's start sample k and the d samples
before it and is driven by the recorded inputs::

    y_history = y[k-d .. k]      (d + 1, n_obs)   oldest first, newest (y_k) last
    u_history = u[k-d .. k-1]    (d, m)           the inputs between those samples
    u_window  = u[k .. k+H-1]    (H, m)
    y_pred    ≈ y[k+1 .. k+H]    (H, n_obs)       the first predicted sample is one step on

:func:`windowed_rmse` places consecutive, non-overlapping windows of H steps from the first
sample with d samples before it, k = d, d + H, d + 2H, … while k + H ≤ T - 1, and pools the
squared 3-D tip distance of every predicted sample of every window and every episode. It is
the one definition of a held-out open-loop error: :mod:`softrom.core.prediction` scores
every model kind by it, and the SSM's own held-out check (:mod:`softrom.core.ssm`) uses it
too, which is why it lives below both.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Episode",
    "horizon_label",
    "horizon_steps",
    "window_starts",
    "windowed_rmse",
]

KINDS = ("decay", "run", "rest")

#: Largest deviation of a time step from ``dt``, as a share of ``dt``: a log reader resamples
#: smaller jitter to the nominal step, so anything larger here is not a sampled recording.
_STEP_TOLERANCE = 0.25


@dataclass(frozen=True, eq=False)
class Episode:
    """One recording, sampled at a constant step.

    Attributes
    ----------
    t : ndarray, shape (T,)
        Sample times (s), increasing.
    u : ndarray, shape (T, m)
        Inputs in the log's units; row k is held from ``t[k]`` to ``t[k + 1]``.
    y : ndarray, shape (T, n_obs)
        Observed coordinates (mm).
    tip : tuple of 3 int
        Columns of ``y`` holding the tracked point's x, y, z.
    kind : {"decay", "run", "rest"}
        A free decay, a controlled run or a recording at rest.
    name : str
        Where the episode comes from (a file name), for messages.
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    tip: tuple[int, int, int] = (0, 1, 2)
    kind: str = "run"
    name: str = ""

    def __post_init__(self) -> None:
        where = f"episode {self.name!r}" if self.name else "episode"
        t = np.asarray(self.t, dtype=float)
        u = np.asarray(self.u, dtype=float)
        y = np.asarray(self.y, dtype=float)
        if t.ndim != 1:
            raise ValueError(f"{where}: t must have shape (T,), got {t.shape}")
        for label, a in (("u", u), ("y", y)):
            if a.ndim != 2 or a.shape[0] != t.shape[0]:
                raise ValueError(f"{where}: {label} must have shape (T, ·) with T = "
                                 f"{t.shape[0]} rows like t, got {a.shape}")
            bad = np.argwhere(~np.isfinite(a))
            if bad.size:
                raise ValueError(f"{where}: {label}[{bad[0, 0]}, {bad[0, 1]}] is not finite")
        if t.size > 1 and not np.all(np.diff(t) > 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise ValueError(f"{where}: t must increase, but t[{k + 1}] = {t[k + 1]:g} s "
                             f"follows t[{k}] = {t[k]:g} s")
        tip = tuple(int(i) for i in self.tip)
        if len(tip) != 3 or not all(0 <= i < y.shape[1] for i in tip):
            raise ValueError(f"{where}: tip must be 3 column indices of y (0..{y.shape[1] - 1})"
                             f", got {self.tip}")
        if self.kind not in KINDS:
            raise ValueError(f"{where}: kind must be one of {', '.join(KINDS)}, got "
                             f"{self.kind!r}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "tip", tip)

    @property
    def n_samples(self) -> int:
        """Number of samples T."""
        return int(self.t.shape[0])

    def window(self, start: int, stop: int, name: str | None = None) -> Episode:
        """The samples ``start:stop`` as an episode of the same kind (a held-out part)."""
        return Episode(self.t[start:stop], self.u[start:stop], self.y[start:stop],
                       self.tip, self.kind, self.name if name is None else name)


# ------------------------------------------------------------------ windows and the metric

def horizon_label(horizon: float | str) -> str:
    """The report's key of a horizon: ``"all"`` or the seconds as ``f"{h:g}"`` (``"0.1"``)."""
    return "all" if horizon == "all" else f"{float(horizon):g}"


def horizon_steps(horizon: float | str, dt: float, what: str = "horizon") -> int | None:
    """Steps H of a horizon in seconds (``None`` for ``"all"``).

    Raises
    ------
    ValueError
        Naming ``what`` when the horizon is neither ``"all"`` nor a positive whole number of
        steps of ``dt``.
    """
    if horizon == "all":
        return None
    if isinstance(horizon, str) or isinstance(horizon, bool):
        raise ValueError(f"{what}: must be a number of seconds or 'all', got {horizon!r}")
    h = float(horizon)
    steps = h / dt
    if not math.isfinite(steps) or steps < 1 - 1e-9:
        raise ValueError(f"{what} = {h:g} s is shorter than one step (dt = {dt:g} s)")
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ValueError(f"{what} = {h:g} s is not a whole number of steps of dt = {dt:g} s")
    return int(round(steps))


def window_starts(n_samples: int, delays: int, steps: int | None) -> np.ndarray:
    """Start samples k of the consecutive, non-overlapping windows of one episode.

    k = d, d + H, d + 2H, … while k + H ≤ T - 1: the first start is the first sample with
    ``delays`` samples before it, each window predicts k+1 … k+H, the next one starts at its
    last sample, and a remainder shorter than H is not scored. ``steps=None`` is one window
    over the whole episode (H = T - 1 - d).

    Parameters
    ----------
    n_samples : int
        Samples T of the episode.
    delays : int
        Delays d (samples of history before a start).
    steps : int or None
        Window length H in steps.

    Returns
    -------
    ndarray of int, shape (W,)
        ``floor((T - 1 - d) / H)`` starts (possibly none).
    """
    span = n_samples - 1 - delays
    H = span if steps is None else steps
    if span < 1:
        return np.zeros(0, dtype=np.int64)
    return delays + H * np.arange(span // H, dtype=np.int64)


def windowed_rmse(predict: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                  episodes: Sequence[Episode], horizons_s: Sequence[float | str], dt: float,
                  delays: int) -> dict[str, float]:
    """3-D tip RMSE (mm) of open-loop predictions over windows of each horizon.

    For a horizon of H = h / dt steps, every episode is cut into the windows of
    :func:`window_starts` (``"all"``: one window of T - 1 - d steps); each window starts
    from its measured history and is driven by its recorded inputs (the protocol in the
    module docstring, one call of ``predict`` per episode and horizon with all its windows
    stacked). The error of a horizon pools every predicted sample j of every window w of
    every episode::

        RMSE_h = sqrt( sum_{w, j} ||p̂_{w,j} - p_{w,j}||² / N_h )

    with p the tip columns of y and N_h the number of predicted samples, so a long episode
    weighs by its samples. An episode too short for one window of a horizon adds nothing
    to that horizon. A prediction that is not finite (a diverged model) gives ``inf``.

    Parameters
    ----------
    predict : callable
        ``predict(y_history (W, d+1, n_obs), u_window (W, H, m), u_history (W, d, m))
        -> y_pred (W, H, n_obs)``, e.g. :meth:`Predictor.predict`. A model with fewer
        delays than ``delays`` uses the newest rows of the history.
    episodes : sequence of Episode
        Held-out recordings at the step ``dt``.
    horizons_s : sequence of float or "all"
        Horizons (s), whole multiples of ``dt``.
    dt : float
        Sample step (s).
    delays : int
        Delays d of the history every window starts from; pass the largest of the models
        compared so that all are scored on the same windows.

    Returns
    -------
    dict of str to float
        RMSE (mm) per :func:`horizon_label`, in the order of ``horizons_s``.

    Raises
    ------
    ValueError
        Naming the argument: a horizon shorter than one step or not a whole number of
        steps, a horizon no episode can hold, an episode shorter than ``delays + 2``
        samples (the history and one predicted sample) or not sampled at ``dt``, a
        prediction of the wrong shape.
    """
    dt = float(dt)
    if not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt: must be a positive number of seconds, got {dt}")
    if isinstance(delays, bool) or int(delays) != delays or delays < 0:
        raise ValueError(f"delays: must be a whole number >= 0, got {delays}")
    d = int(delays)
    episodes = list(episodes)
    if not episodes:
        raise ValueError("episodes: no episode to predict")
    for i, ep in enumerate(episodes):
        _check_episode(ep, i, dt, d)
    if len(horizons_s) == 0:
        raise ValueError("horizons_s: no horizon given")
    steps = [horizon_steps(h, dt, f"horizons_s[{i}]") for i, h in enumerate(horizons_s)]
    labels = [horizon_label(h) for h in horizons_s]
    if len(set(labels)) != len(labels):
        raise ValueError(f"horizons_s: a horizon is given twice ({', '.join(labels)})")

    out: dict[str, float] = {}
    for i, (label, H) in enumerate(zip(labels, steps, strict=True)):
        total, count = 0.0, 0
        for e, ep in enumerate(episodes):
            k = window_starts(ep.n_samples, d, H)
            if k.size == 0:
                continue
            n = ep.n_samples - 1 - d if H is None else H
            history = k[:, None] + np.arange(-d, 1)
            ahead = k[:, None] + np.arange(n)
            y_pred = np.asarray(predict(ep.y[history], ep.u[ahead], ep.u[history[:, :-1]]))
            expected = (k.size, n, ep.y.shape[1])
            if y_pred.shape != expected:
                raise ValueError(f"predict: returned shape {y_pred.shape} for episodes[{e}] "
                                 f"at horizon {label}, expected {expected}")
            tip = list(ep.tip)
            err = y_pred[..., tip] - ep.y[ahead + 1][..., tip]
            total += float(np.sum(err * err))
            count += err.shape[0] * err.shape[1]
        if count == 0:
            longest = max(ep.n_samples - 1 - d for ep in episodes)
            raise ValueError(f"horizons_s[{i}] = {label} s ({H} steps) is longer than every "
                             f"episode after its {d} delays (longest: {longest} steps)")
        out[label] = math.sqrt(total / count) if math.isfinite(total) else math.inf
    return out


def _check_episode(ep: Episode, i: int, dt: float, delays: int) -> None:
    """Refuse an episode that is not an :class:`Episode`, too short or not sampled at dt."""
    if not isinstance(ep, Episode):
        raise ValueError(f"episodes[{i}]: must be an Episode, got {type(ep).__name__}")
    where = f"episodes[{i}]" + (f" ({ep.name})" if ep.name else "")
    if ep.n_samples < delays + 2:
        raise ValueError(f"{where}: {ep.n_samples} samples are too few for delays = {delays} "
                         f"(need delays + 2 = {delays + 2}: the history and one predicted "
                         f"sample)")
    steps = np.diff(ep.t)
    worst = int(np.argmax(np.abs(steps - dt)))
    if abs(steps[worst] - dt) > _STEP_TOLERANCE * dt:
        raise ValueError(f"{where}: step t[{worst + 1}] - t[{worst}] = {steps[worst]:g} s is "
                         f"not the sample step dt = {dt:g} s (resample the episode first)")
