"""Spectral-submanifold reduced models (SSMR) fitted from tip trajectories.

Observable: the delay-embedded tip position, newest sample last::

    y_k = [p_{k-d}; p_{k-d+1}; ...; p_k]        (n_y = n_out (d + 1),  d = ``delays``)

with p the tip position minus its unactuated equilibrium (mm), sampled every ``dt`` s.
The model works on y - y_eq:

* chart        x = Vᵀ (y - y_eq)                  V (n_y, r), orthonormal columns
* manifold     y = y_eq + W φ(x)                  W (n_y, p)
* flow         ẋ = R φ(x) + B u                   R (r, p), B (r, m); u in the robot's units
* output       z = last n_out rows of y           the newest tip sample (mm)

φ holds every monomial of the r reduced coordinates of degree 1 to ``order`` (no constant),
in graded order with the coordinates themselves first, so the linear part of the flow is
the first r columns of R (equivalently the flow Jacobian at x = 0).

:func:`fit_ssm` builds the chart from an SVD of free decays, fits W and R on the decays and
B on input-driven data (or, ``flow="steps"``, a linear R and B together from the sampled
steps of both), and measures held-out errors. Positions are in mm, time in s,
inputs in whatever units the data use (mN for cable tensions).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from softrom.core.monomials import _monomials, monomial_exponents, monomial_jacobian, monomials
from softrom.core.windows import Episode, windowed_rmse

__all__ = [
    "SSMDiverged",
    "SSMModel",
    "delay_embed",
    "derivative",
    "fit_ssm",
]

#: Central-difference weights of the first derivative (offsets -h..h, h = order / 2).
_STENCILS = {
    2: np.array([-1 / 2, 0.0, 1 / 2]),
    4: np.array([1 / 12, -2 / 3, 0.0, 2 / 3, -1 / 12]),
    6: np.array([-1 / 60, 3 / 20, -3 / 4, 0.0, 3 / 4, -3 / 20, 1 / 60]),
    8: np.array([1 / 280, -4 / 105, 1 / 5, -4 / 5, 0.0, 4 / 5, -1 / 5, 4 / 105, -1 / 280]),
}

#: Refuse an unregularised least-squares fit whose column-equilibrated matrix has a larger
#: condition number: its coefficients would be dominated by rounding.
_MAX_CONDITION = 1e12


# ------------------------------------------------------------------ delays and derivatives

def delay_embed(p: np.ndarray, delays: int) -> np.ndarray:
    """Stack each sample with the ``delays`` samples before it, oldest first, newest last.

    Row j is ``[p_j; p_{j+1}; ...; p_{j+delays}]``: the observable y at time index
    ``j + delays`` (it uses only samples up to that time). So ``delay_embed(p, d)[j]`` ends
    with ``p[j + d]``, and the last ``d_out`` entries of every row are the newest sample.

    Parameters
    ----------
    p : ndarray, shape (T, d_out)
        Samples in time order.
    delays : int
        Number of past samples d >= 0 in each row.

    Returns
    -------
    ndarray, shape (T - delays, d_out (delays + 1))
    """
    p = np.asarray(p, dtype=float)
    delays = int(delays)
    if p.ndim != 2:
        raise ValueError(f"p: expected shape (T, d), got {p.shape}")
    if delays < 0:
        raise ValueError(f"delays: must be >= 0, got {delays}")
    T = p.shape[0]
    if T < delays + 1:
        raise ValueError(f"p: {T} samples are too few for {delays} delays (need >= "
                         f"{delays + 1})")
    n = T - delays
    return np.concatenate([p[i:i + n] for i in range(delays + 1)], axis=1)


def _stencil(order: int) -> np.ndarray:
    order = int(order)
    if order not in _STENCILS:
        raise ValueError(f"order: central differences of order {sorted(_STENCILS)} are "
                         f"available, got {order}")
    return _STENCILS[order]


def derivative(x: np.ndarray, dt: float, order: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Central finite-difference time derivative at the interior samples.

    Parameters
    ----------
    x : ndarray, shape (T, n)
        Samples every ``dt``.
    dt : float
        Sample time (s).
    order : int
        Even accuracy order (2, 4, 6 or 8): the error is O(dt**order); the stencil spans
        ``order + 1`` samples, so ``order / 2`` samples are lost at each end.

    Returns
    -------
    xdot : ndarray, shape (T - order, n)
        Units of x per s.
    index : ndarray of int64, shape (T - order,)
        Sample of x each row belongs to: ``arange(order / 2, T - order / 2)``.
    """
    c = _stencil(order)
    x = np.asarray(x, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"x: expected shape (T, n), got {x.shape}")
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be a positive finite time step, got {dt!r}")
    T, h = x.shape[0], (c.size - 1) // 2
    if T < c.size:
        raise ValueError(f"x: {T} samples are too few for a derivative of order {order} "
                         f"(need >= {c.size})")
    n = T - 2 * h
    xdot = sum(ci * x[i:i + n] for i, ci in enumerate(c) if ci != 0.0) / dt
    return xdot, np.arange(h, T - h, dtype=np.int64)


def _held_input(u: np.ndarray, times: np.ndarray, order: int) -> np.ndarray:
    """The input seen by the central difference at sample k, u held over each step.

    The difference quotient of x at sample k equals ∫ K(s) ẋ(t_k + s) ds with a kernel K of
    unit mass over the stencil; for ẋ = f(x) + B u with u_j held on [t_j, t_{j+1}) the input
    part is B Σ_j w_j u_{k+j}, w_j = K's mass on step j = -(c_{-h} + ... + c_j),
    j = -h..h-1. This is u_k wherever the input is constant across the stencil, and it does
    not shift a step change by half a sample as pairing the derivative with u_k would.

    Parameters
    ----------
    u : ndarray, shape (T - 1, m)
        ``u[j]`` acts from sample j to j + 1.
    times : ndarray of int, shape (N,)
        Samples k (each ``order / 2 <= k <= T - 1 - order / 2``).

    Returns
    -------
    ndarray, shape (N, m)
    """
    c = _stencil(order)
    h = (c.size - 1) // 2
    w = -np.cumsum(c)[:-1]                                      # steps k-h .. k+h-1
    return sum(wj * u[times - h + j] for j, wj in enumerate(w))


# ------------------------------------------------------------------------------ the model

class SSMDiverged(ValueError):
    """A rollout of an SSM left its state bound or became non-finite.

    Attributes
    ----------
    step : int
        Input step (0-based) during which the state left the bound.
    time : float
        Time since the rollout's start at which it was detected (s).
    norm : float
        Euclidean norm of the reduced state there (inf or nan when non-finite).
    bound : float
        The bound it was checked against.
    what : str
        Which rollout.
    """

    def __init__(self, step: int, time: float, norm: float, bound: float,
                 what: str = "SSM rollout") -> None:
        self.step, self.time, self.norm = int(step), float(time), float(norm)
        self.bound, self.what = float(bound), str(what)
        if np.isfinite(self.norm):
            why = f"|x| = {self.norm:.6g} exceeds the state bound {self.bound:.6g}"
        else:
            why = f"the state is not finite (|x| = {self.norm})"
        super().__init__(f"{self.what} diverged in step {self.step} (t = {self.time:.6g} s): "
                         f"{why}")

    def __reduce__(self):
        return type(self), (self.step, self.time, self.norm, self.bound, self.what)


@dataclass(eq=False)
class SSMModel:
    """Polynomial SSM reduced model of a delay-embedded tip position (module docstring).

    Attributes
    ----------
    V : ndarray, shape (n_y, r)
        Chart: x = Vᵀ (y - y_eq); orthonormal columns.
    W : ndarray, shape (n_y, p)
        Manifold coefficients: y = y_eq + W φ(x) (mm).
    R : ndarray, shape (r, p)
        Flow coefficients: ẋ = R φ(x) + B u (1/s on the linear terms).
    B : ndarray, shape (r, m)
        Input matrix (mm/s per input unit, e.g. per mN).
    exponents : ndarray of int64, shape (p, r)
        Monomials φ (:func:`monomial_exponents`).
    y_eq : ndarray, shape (n_y,)
        Observable at the unactuated equilibrium (mm); zero when positions are relative.
    delays : int
        Past samples d in the observable; n_y = n_out (d + 1).
    n_out : int
        Components of one tip sample (3 for a 3-D position).
    dt : float
        Sample time of the data the model was fitted on (s).
    state_bound : float
        Largest state norm a rollout may reach before :class:`SSMDiverged` (reduced units,
        mm); :func:`fit_ssm` sets 1e3 times the largest training |x|.
    errors : dict
        Held-out errors and fit facts (:func:`fit_ssm`); empty when unknown.
    metadata : dict
        Provenance (artifact key, ref) when loaded.
    """

    V: np.ndarray
    W: np.ndarray
    R: np.ndarray
    B: np.ndarray
    exponents: np.ndarray
    y_eq: np.ndarray
    delays: int
    n_out: int
    dt: float
    state_bound: float = math.inf
    errors: dict[str, Any] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.V = np.asarray(self.V, dtype=float)
        self.W = np.asarray(self.W, dtype=float)
        self.R = np.asarray(self.R, dtype=float)
        self.B = np.asarray(self.B, dtype=float)
        self.exponents = np.ascontiguousarray(self.exponents, dtype=np.int64)
        self.y_eq = np.asarray(self.y_eq, dtype=float)
        self.delays, self.n_out = int(self.delays), int(self.n_out)
        self.dt, self.state_bound = float(self.dt), float(self.state_bound)
        problems = []
        if self.V.ndim != 2:
            raise ValueError(f"ssm model: V must be (n_y, r), got {self.V.shape}")
        n_y, r = self.V.shape
        p = self.exponents.shape[0] if self.exponents.ndim == 2 else -1
        m = self.B.shape[1] if self.B.ndim == 2 else -1
        expected = {"exponents": (p, r), "W": (n_y, p), "R": (r, p), "B": (r, m),
                    "y_eq": (n_y,)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                problems.append(f"{name}: expected {shape}, got {getattr(self, name).shape}")
        if np.any(self.exponents < 0):
            problems.append("exponents: must be >= 0")
        if self.delays < 0 or self.n_out < 1 or n_y != self.n_out * (self.delays + 1):
            problems.append(f"n_y = {n_y} must equal n_out ({self.n_out}) x (delays "
                            f"({self.delays}) + 1)")
        if not (np.isfinite(self.dt) and self.dt > 0):
            problems.append(f"dt: must be > 0, got {self.dt}")
        if not self.state_bound > 0:
            problems.append(f"state_bound: must be > 0, got {self.state_bound}")
        for name in ("V", "W", "R", "B", "y_eq"):
            if not np.all(np.isfinite(getattr(self, name))):
                problems.append(f"{name}: has non-finite entries")
        if problems:
            raise ValueError("ssm model: " + "; ".join(problems))

    @property
    def dim(self) -> int:
        """Reduced dimension r."""
        return self.V.shape[1]

    @property
    def n_inputs(self) -> int:
        """Number of inputs m."""
        return self.B.shape[1]

    def _phi(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim < 1 or x.shape[-1] != self.dim:
            raise ValueError(f"x: expected shape (..., {self.dim}), got {x.shape}")
        return _monomials(x, self.exponents)

    def reduce(self, y: np.ndarray) -> np.ndarray:
        """Reduced coordinates x = Vᵀ (y - y_eq) of observables y (..., n_y) -> (..., r)."""
        return (np.asarray(y, dtype=float) - self.y_eq) @ self.V

    def manifold(self, x: np.ndarray) -> np.ndarray:
        """Observable on the manifold, y = y_eq + W φ(x): (..., r) -> (..., n_y), mm."""
        return self.y_eq + self._phi(x) @ self.W.T

    def output(self, x: np.ndarray) -> np.ndarray:
        """Newest tip sample on the manifold (last n_out rows of y): (..., r) -> (..., n_out)."""
        rows = slice(-self.n_out, None)
        return self.y_eq[rows] + self._phi(x) @ self.W[rows].T

    def output_jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂ output / ∂x, shape (..., n_out, r) (mm per reduced unit)."""
        return np.einsum("op,...pr->...or", self.W[-self.n_out:],
                         monomial_jacobian(x, self.exponents))

    def flow(self, x: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """Reduced vector field ẋ = R φ(x) + B u: x (..., r), u (..., m) -> (..., r).

        ``u=None`` is the unactuated flow.
        """
        f = self._phi(x) @ self.R.T
        if u is not None:
            f = f + np.asarray(u, dtype=float) @ self.B.T
        return f

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂f/∂x = R ∂φ/∂x, shape (..., r, r) (1/s); at x = 0 the linear part of R."""
        return np.einsum("ip,...pj->...ij", self.R, monomial_jacobian(x, self.exponents))

    def linearize(self, x: np.ndarray, u: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Affine model f(ξ, v) ≈ A_c ξ + B_c v + d_c, exact to first order about (x, u).

        Parameters
        ----------
        x : ndarray, shape (..., r)
        u : ndarray, shape (..., m)

        Returns
        -------
        A_c : ndarray, shape (..., r, r)
            1/s.
        B_c : ndarray, shape (..., r, m)
            B, repeated over the batch (the input enters linearly).
        d_c : ndarray, shape (..., r)
            ``f(x, u) - A_c x - B u`` = R φ(x) - A_c x.

        Notes
        -----
        Discretise with :func:`softrom.core.zoh.zoh` for a sampled model.
        """
        x = np.asarray(x, dtype=float)
        A_c = self.jacobian(x)
        d_c = self._phi(x) @ self.R.T - np.einsum("...ij,...j->...i", A_c, x)
        lead = np.broadcast_shapes(x.shape[:-1], np.shape(u)[:-1])
        B_c = np.broadcast_to(self.B, lead + self.B.shape).copy()
        return A_c, B_c, d_c

    def rollout(self, x0: np.ndarray, u: np.ndarray, dt: float | None = None, *,
                bound: float | None = None, what: str = "SSM rollout") -> np.ndarray:
        """Integrate the flow with each input held over its step.

        Fixed-step classical Runge-Kutta (RK4) with ``n = ceil(4 dt / min(dt, model.dt))``
        substeps per step, so every substep is at most a quarter of both the step and the
        data's sample time (the fastest dynamics the fit can resolve). The state is checked
        after every substep.

        Parameters
        ----------
        x0 : ndarray, shape (..., r)
            Initial reduced state(s); a leading batch is integrated at once.
        u : ndarray, shape (T, ..., m)
            ``u[k]`` acts from step k to k + 1.
        dt : float, optional
            Step (s); the model's ``dt`` when omitted.
        bound : float, optional
            Largest allowed state norm; ``state_bound`` when omitted.
        what : str
            Name of the rollout in the error message.

        Returns
        -------
        ndarray, shape (T + 1, ..., r)
            ``X[0] = x0``, ``X[k + 1]`` the state after step k.

        Raises
        ------
        SSMDiverged
            When a state norm exceeds ``bound`` or a state is non-finite; never returns NaN.
        """
        x = np.array(x0, dtype=float)
        u = np.asarray(u, dtype=float)
        dt = self.dt if dt is None else float(dt)
        bound = self.state_bound if bound is None else float(bound)
        if x.ndim < 1 or x.shape[-1] != self.dim:
            raise ValueError(f"x0: expected shape (..., {self.dim}), got {x.shape}")
        if u.ndim < 2 or u.shape[-1] != self.n_inputs:
            raise ValueError(f"u: expected shape (T, ..., {self.n_inputs}), got {u.shape}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be a positive finite step, got {dt!r}")
        if not bound > 0:
            raise ValueError(f"bound: must be > 0, got {bound!r}")
        if not np.all(np.isfinite(u)):
            raise ValueError("u: has non-finite entries")
        n_sub = max(1, math.ceil(4.0 * dt / min(dt, self.dt) - 1e-9))
        h = dt / n_sub
        out = np.empty((u.shape[0] + 1,) + np.broadcast_shapes(x.shape, u.shape[1:-1] +
                                                               (self.dim,)))
        out[0] = x

        bound2 = bound * bound

        def check(state, k, t):
            # One reduction per substep; NaN fails the comparison too.
            sq = float(np.max(np.einsum("...i,...i->...", state, state), initial=0.0))
            if not sq <= bound2:
                norm = math.sqrt(sq) if not math.isnan(sq) else math.nan
                raise SSMDiverged(k, t, norm, bound, what)

        check(x, 0, 0.0)
        # A cubic flow overflows within a substep once it escapes; the check turns that
        # into SSMDiverged, so the floating-point warnings would only be noise.
        exps, RT = self.exponents, np.ascontiguousarray(self.R.T)
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(u.shape[0]):
                Bu = u[k] @ self.B.T
                for s in range(n_sub):
                    k1 = _monomials(x, exps) @ RT + Bu
                    k2 = _monomials(x + 0.5 * h * k1, exps) @ RT + Bu
                    k3 = _monomials(x + 0.5 * h * k2, exps) @ RT + Bu
                    k4 = _monomials(x + h * k3, exps) @ RT + Bu
                    x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                    check(x, k, k * dt + (s + 1) * h)
                out[k + 1] = x
        return out


# -------------------------------------------------------------------------------- the fit

def _finite_array(a: Any, name: str, ndim: int) -> np.ndarray:
    try:
        a = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    if a.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array, got shape {a.shape}")
    bad = np.count_nonzero(~np.isfinite(a))
    if bad:
        raise ValueError(f"{name}: {bad} non-finite entries (NaN or inf) of {a.size}")
    return a


def _ridge_lstsq(Phi: np.ndarray, Y: np.ndarray, ridge: float, what: str, arg: str
                 ) -> np.ndarray:
    """K (q, p) minimising ||Y - Phi Kᵀ||² + ridge ||K||², Phi (N, p), Y (N, q).

    Columns are equilibrated for the solve only (monomials of mm-sized coordinates span
    many decades); the ridge acts on the raw coefficients.
    """
    N, p = Phi.shape
    if ridge == 0 and N < p:
        raise ValueError(f"{what}: {N} samples for {p} unknowns per row; the least-squares "
                         f"problem is underdetermined: give more data or set {arg} > 0")
    scale = np.linalg.norm(Phi, axis=0)
    scale[scale == 0] = 1.0
    A, rhs = Phi / scale, Y
    if ridge > 0:
        A = np.vstack([A, np.diag(np.sqrt(ridge) / scale)])
        rhs = np.vstack([Y, np.zeros((p, Y.shape[1]))])
    sol, _, _, sv = np.linalg.lstsq(A, rhs, rcond=None)
    if ridge == 0:
        cond = sv[0] / sv[-1] if sv[-1] > 0 else math.inf
        if not cond <= _MAX_CONDITION:
            rank = int(np.count_nonzero(sv > sv[0] * _MAX_CONDITION ** -1))
            raise ValueError(f"{what}: the least-squares problem is rank-deficient (numerical "
                             f"rank {rank} of {p} unknowns over {N} samples, condition "
                             f"{cond:.3g}) with {arg} = 0; set {arg} > 0 or give more "
                             f"varied data")
    return (sol / scale[:, None]).T


def _split_count(n: int, fraction: float) -> int:
    """Test trajectories among n: round(fraction n), at least one of each when n >= 2."""
    if fraction == 0 or n < 2:
        return 0
    return min(max(int(round(fraction * n)), 1), n - 1)


def _cut(p: np.ndarray, dt: float, cut_start: float, cut_end: float | None) -> np.ndarray:
    """Samples with time k dt in [cut_start, cut_end] (a tolerance of 1e-9 samples)."""
    k0 = max(0, math.ceil(cut_start / dt - 1e-9))
    k1 = p.shape[0] if cut_end is None else math.floor(cut_end / dt + 1e-9) + 1
    return p[k0:k1]


def _heldout(model: SSMModel, segments: list[tuple[np.ndarray, np.ndarray]], label: str,
             prefix: str) -> dict[str, float]:
    """One-step and open-loop (1 s, 10 s) tip errors (mm) over held-out segments.

    Each segment (p (T, n_out), u (T - 1, m)) is an episode scored by
    :func:`softrom.core.windows.windowed_rmse` with the model's delays: the one-step error
    is its horizon of one sample step, the open-loop errors its 1 s and 10 s horizons
    (consecutive windows from k = delays, each started from x_k = reduce(y_k) with the
    recorded inputs), each sqrt(mean ||p̂ - p||²) over all predicted samples. A horizon no
    segment is long enough for is shortened to the longest segment's span (then
    reported). A rollout that diverges raises :class:`SSMDiverged`.

    Parameters
    ----------
    model : SSMModel
        The fitted model.
    segments : list of (p (T_i, n_out), u (T_i - 1, m))
        Held-out tip positions (mm, relative like the model's) and inputs; segments shorter
        than delays + 2 samples are skipped.
    label : str
        Which data (named in the message of a diverging rollout).
    prefix : str
        Prefix of the keys (``""`` or ``"decay_"``).

    Returns
    -------
    dict
        ``<prefix>one_step_rms_mm``, ``<prefix>open_loop_{1s,long}_rms_mm`` (mm) and
        ``<prefix>open_loop_{1s,long}_horizon_s`` (s); empty when no segment is usable.
    """
    d, n_out, dt = model.delays, model.n_out, model.dt
    usable = [(p, u) for p, u in segments if p.shape[0] >= d + 2]
    if not usable:
        return {}
    # The metric scores three tip columns; a lower-dimensional output is padded with
    # columns the prediction matches exactly.
    width = max(n_out, 3)

    def pad(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, np.zeros(a.shape[:-1] + (width - n_out,))], axis=-1)

    episodes = [Episode(dt * np.arange(p.shape[0]), np.vstack([u, np.zeros((1, u.shape[1]))]),
                        pad(p), tip=(0, 1, 2)) for p, u in usable]
    longest = max(p.shape[0] - 1 - d for p, _ in usable)

    def predictor(what: str):
        def predict(y_history: np.ndarray, u_window: np.ndarray, u_history: np.ndarray
                    ) -> np.ndarray:
            W = y_history.shape[0]
            x0 = model.reduce(y_history[:, -d - 1:, :n_out].reshape(W, -1))
            X = model.rollout(x0, np.swapaxes(u_window, 0, 1), what=what)
            return pad(np.swapaxes(model.output(X[1:]), 0, 1))
        return predict

    out: dict[str, float] = {}
    out[f"{prefix}one_step_rms_mm"] = windowed_rmse(
        predictor(f"held-out one-step check ({label})"), episodes, [dt], dt, d)[f"{dt:g}"]
    for name, horizon in (("1s", 1.0), ("long", 10.0)):
        H = min(max(1, int(round(horizon / dt))), longest)
        what = f"held-out {H * dt:g} s open-loop check ({label})"
        out[f"{prefix}open_loop_{name}_rms_mm"] = next(iter(windowed_rmse(
            predictor(what), episodes, [H * dt], dt, d).values()))
        out[f"{prefix}open_loop_{name}_horizon_s"] = float(H * dt)
    return out


def _check_arguments(dt: float, dim: int, order: int, delays: int, fd_order: int,
                     ridges: dict[str, float], holdout_fraction: float, cut_start: float,
                     cut_end: float | None) -> tuple[float, int, int, int, int]:
    """Validate the scalar arguments of :func:`fit_ssm`.

    Returns
    -------
    dt : float
        Sample time (s).
    dim, order, delays, fd_order : int
        As given, as integers.

    Raises
    ------
    ValueError
        Naming the argument and its value.
    """
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be a positive finite sample time, got {dt!r}")
    for name, val, lo in (("dim", dim, 1), ("order", order, 1), ("delays", delays, 0)):
        if int(val) != val or val < lo:
            raise ValueError(f"{name}: must be an integer >= {lo}, got {val!r}")
    _stencil(fd_order)
    for name, val in ridges.items():
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name}: must be a finite number >= 0, got {val!r}")
    if not 0.0 <= holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction: must be in [0, 1), got {holdout_fraction!r}")
    if not (np.isfinite(cut_start) and cut_start >= 0):
        raise ValueError(f"cut_start: must be >= 0 s, got {cut_start!r}")
    if cut_end is not None and not cut_end > cut_start:
        raise ValueError(f"cut_end: must be > cut_start ({cut_start:g} s), got {cut_end!r}")
    return dt, int(dim), int(order), int(delays), int(fd_order)


def _check_data(decays: Sequence[np.ndarray],
                controlled: Sequence[tuple[np.ndarray, np.ndarray]]
                ) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """Validate the trajectories of :func:`fit_ssm` (finite, consistent shapes).

    Parameters
    ----------
    decays : sequence of array_like, shape (T_i, n_out)
        Tip positions (mm).
    controlled : sequence of (p (T_i, n_out), u (T_i - 1, m))
        Tip positions (mm) and the inputs held over each step.

    Returns
    -------
    decays : list of ndarray, shape (T_i, n_out)
    controlled : list of (ndarray (T_i, n_out), ndarray (T_i - 1, m))
        As float arrays.

    Raises
    ------
    ValueError
        Naming the trajectory (``decays[i]``, ``controlled[i] inputs``) and the numbers.
    """
    decays = [_finite_array(p, f"decays[{i}]", 2) for i, p in enumerate(decays)]
    if not decays:
        raise ValueError("decays: need at least one decay trajectory, got none")
    n_out = decays[0].shape[1]
    for i, p in enumerate(decays):
        if p.shape[1] != n_out:
            raise ValueError(f"decays[{i}]: {p.shape[1]} components per sample, decays[0] has "
                             f"{n_out}")
    if len(controlled) == 0:
        raise ValueError("controlled: need at least one input-driven trajectory for B, got "
                         "none")
    ctrl = []
    for i, pair in enumerate(controlled):
        if len(pair) != 2:
            raise ValueError(f"controlled[{i}]: expected a pair (p, u), got {len(pair)} items")
        p = _finite_array(pair[0], f"controlled[{i}] positions", 2)
        u = _finite_array(pair[1], f"controlled[{i}] inputs", 2)
        if p.shape[1] != n_out:
            raise ValueError(f"controlled[{i}] positions: {p.shape[1]} components per sample, "
                             f"the decays have {n_out}")
        if u.shape[0] != p.shape[0] - 1:
            raise ValueError(f"controlled[{i}] inputs: {u.shape[0]} steps for {p.shape[0]} "
                             f"samples (need T - 1 = {p.shape[0] - 1})")
        if ctrl and u.shape[1] != ctrl[0][1].shape[1]:
            raise ValueError(f"controlled[{i}] inputs: {u.shape[1]} inputs, controlled[0] has "
                             f"{ctrl[0][1].shape[1]}")
        ctrl.append((p, u))
    return decays, ctrl


def _check_releases(releases: Sequence[np.ndarray | None] | None, n_decays: int, m: int,
                    flow: str, weight: float) -> list[np.ndarray | None]:
    """Validate the released inputs of :func:`fit_ssm`: one (m,) finite input or None per
    decay; weighted in only by ``flow="steps"``.

    Returns
    -------
    list of (ndarray, shape (m,)) or None
        One per decay (all None when ``releases`` is None).

    Raises
    ------
    ValueError
        Naming ``release_weight`` or the decay (``releases[i]``) and the numbers.
    """
    if not (np.isfinite(weight) and weight >= 0):
        raise ValueError(f"release_weight: must be a finite number >= 0, got {weight!r}")
    if weight > 0 and flow != "steps":
        raise ValueError("release_weight: the holds before the releases are steps of the "
                         "step fit; they need flow = 'steps'")
    if releases is None:
        return [None] * n_decays
    if len(releases) != n_decays:
        raise ValueError(f"releases: {len(releases)} entries for {n_decays} decays (one input "
                         f"or None per decay)")
    out: list[np.ndarray | None] = []
    for i, u in enumerate(releases):
        if u is not None:
            u = _finite_array(u, f"releases[{i}]", 1)
            if u.shape != (m,):
                raise ValueError(f"releases[{i}]: {u.shape[0]} inputs, the controlled data "
                                 f"have {m}")
        out.append(u)
    return out


def _split_decays(decays: list[np.ndarray], dt: float, cut_start: float,
                  cut_end: float | None, holdout_fraction: float, need: int,
                  what: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Cut every decay to its time window, then hold out the last trajectories.

    Parameters
    ----------
    decays : list of ndarray, shape (T_i, n_out)
        Tip positions (mm), every ``dt`` s.
    dt, cut_start : float
        Sample time and the window's start (s).
    cut_end : float or None
        The window's end (s); None keeps up to the end.
    holdout_fraction : float
        Share of the trajectories held out (:func:`_split_count`).
    need : int
        Samples a training decay needs after the cut.
    what : str
        Why it needs them (for the error message).

    Returns
    -------
    train, test : list of ndarray, shape (T_i', n_out)
        The cut training and held-out decays.
    """
    n_test = _split_count(len(decays), holdout_fraction)
    cut = [_cut(p, dt, cut_start, cut_end) for p in decays]
    for i, p in enumerate(cut[:len(cut) - n_test]):
        if p.shape[0] < need:
            raise ValueError(f"decays[{i}]: {p.shape[0]} samples left of {decays[i].shape[0]} "
                             f"after cut_start = {cut_start:g} s / cut_end = {cut_end} s; "
                             f"{what} need >= {need}")
    return cut[:len(cut) - n_test], cut[len(cut) - n_test:]


def _split_controlled(ctrl: list[tuple[np.ndarray, np.ndarray]], holdout_fraction: float,
                      need: int, delays: int, what: str
                      ) -> tuple[list[tuple[np.ndarray, np.ndarray]],
                                 list[tuple[np.ndarray, np.ndarray]]]:
    """Hold out the last samples of the concatenated input-driven trajectories.

    The cut falls inside one trajectory, which is split in two pieces; pieces too short for
    their use are dropped.

    Parameters
    ----------
    ctrl : list of (p (T_i, n_out), u (T_i - 1, m))
        Tip positions (mm) and held inputs.
    holdout_fraction : float
        Share of all samples held out (rounded).
    need : int
        Samples a training piece needs (delays + fd_order + 1).
    delays : int
        Past samples in the observable (a test piece needs delays + 2).
    what : str
        Why a training piece needs ``need`` samples (for the error message).

    Returns
    -------
    train, test : list of (p (T', n_out), u (T' - 1, m))
        The training and the held-out pieces.
    """
    n_ctrl = sum(p.shape[0] for p, _ in ctrl)
    n_ctrl_test = int(round(holdout_fraction * n_ctrl))
    train, test = [], []
    start = 0
    for p, u in ctrl:
        s = min(max(n_ctrl - n_ctrl_test - start, 0), p.shape[0])  # first held-out sample
        start += p.shape[0]
        if s >= need:
            train.append((p[:s], u[:s - 1]))
        if p.shape[0] - s >= delays + 2:
            test.append((p[s:], u[s:]))
    if not train:
        raise ValueError(f"controlled: no training piece has the {need} samples that {what} "
                         f"need (lengths {[p.shape[0] for p, _ in ctrl]}, holdout_fraction "
                         f"{holdout_fraction:g})")
    return train, test


def _fit_chart(Y: np.ndarray, dim: int) -> np.ndarray:
    """The chart V: leading left singular vectors of the delay-embedded decay snapshots.

    Uncentred SVD (the equilibrium is the origin); each column's sign makes its largest
    entry positive, so the chart does not depend on the SVD routine's sign choice.

    Parameters
    ----------
    Y : ndarray, shape (N, n_y)
        Delay-embedded training decay snapshots (mm), one per row.
    dim : int
        Reduced dimension r.

    Returns
    -------
    ndarray, shape (n_y, r)
        Orthonormal columns; x = Vᵀ y in mm.
    """
    n_y = Y.shape[1]
    if Y.shape[0] < dim:
        raise ValueError(f"dim: {dim} exceeds the {Y.shape[0]} training decay snapshots")
    U_svd, sv, _ = np.linalg.svd(Y.T, full_matrices=False)
    if not sv[dim - 1] > sv[0] * 1e-12:
        raise ValueError(f"dim: the training decays span only "
                         f"{int(np.count_nonzero(sv > sv[0] * 1e-12))} directions of the "
                         f"{n_y}-dim embedding, fewer than dim = {dim}")
    V = U_svd[:, :dim]
    return V * np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(dim)])


def _fit_manifold(X: np.ndarray, Y: np.ndarray, exponents: np.ndarray, ridge: float
                  ) -> np.ndarray:
    """The manifold W: ridge least squares of y ≈ W φ(x) over the training decays.

    Parameters
    ----------
    X : ndarray, shape (N, r)
        Reduced coordinates x = Vᵀ y of the snapshots (mm).
    Y : ndarray, shape (N, n_y)
        The delay-embedded snapshots (mm).
    exponents : ndarray of int64, shape (p, r)
        The monomials φ.
    ridge : float
        Ridge weight (>= 0).

    Returns
    -------
    ndarray, shape (n_y, p)
        mm per unit of each monomial.
    """
    return _ridge_lstsq(monomials(X, exponents), Y, ridge,
                        "fit of W (manifold, training decays)", "ridge_manifold")


def _fit_flow(X_dec: list[np.ndarray], exponents: np.ndarray, dt: float, fd_order: int,
              ridge: float) -> np.ndarray:
    """The autonomous flow R: ridge least squares of ẋ ≈ R φ(x) along the training decays.

    ẋ are central differences of order ``fd_order`` at the interior samples of each decay.

    Parameters
    ----------
    X_dec : list of ndarray, shape (T_i, r)
        Reduced coordinates along each training decay (mm).
    exponents : ndarray of int64, shape (p, r)
        The monomials φ.
    dt : float
        Sample time (s).
    fd_order : int
        Accuracy order of the differences (2, 4, 6 or 8).
    ridge : float
        Ridge weight (>= 0).

    Returns
    -------
    ndarray, shape (r, p)
        1/s on the linear terms.
    """
    Xd, Xs = [], []
    for Xi in X_dec:
        xdot, idx = derivative(Xi, dt, fd_order)
        Xd.append(xdot)
        Xs.append(Xi[idx])
    return _ridge_lstsq(monomials(np.vstack(Xs), exponents), np.vstack(Xd), ridge,
                        "fit of R (reduced dynamics, training decays)", "ridge_flow")


def _fit_input(X_ctrl: list[np.ndarray], u_ctrl: list[np.ndarray], R: np.ndarray,
               exponents: np.ndarray, delays: int, dt: float, fd_order: int,
               ridge: float) -> np.ndarray:
    """The input term B: ridge least squares of ẋ - R φ(x) ≈ B ū on the controlled data.

    ū_k is the input the difference quotient at sample k averages over
    (:func:`_held_input`), equal to u_k where the input is constant across the stencil.

    Parameters
    ----------
    X_ctrl : list of ndarray, shape (T_i - delays, r)
        Reduced delay-embedded controlled trajectories (mm); row j is sample j + delays.
    u_ctrl : list of ndarray, shape (T_i - 1, m)
        Their inputs, ``u[k]`` held from sample k to k + 1.
    R : ndarray, shape (r, p)
        The autonomous flow.
    exponents : ndarray of int64, shape (p, r)
        The monomials φ.
    delays : int
        Past samples in the observable.
    dt : float
        Sample time (s).
    fd_order : int
        Accuracy order of the differences.
    ridge : float
        Ridge weight (>= 0).

    Returns
    -------
    ndarray, shape (r, m)
        mm/s per input unit.
    """
    res, Ub = [], []
    for Xi, u in zip(X_ctrl, u_ctrl, strict=True):
        xdot, idx = derivative(Xi, dt, fd_order)
        res.append(xdot - monomials(Xi[idx], exponents) @ R.T)
        Ub.append(_held_input(u, idx + delays, fd_order))
    return _ridge_lstsq(np.vstack(Ub), np.vstack(res), ridge,
                        "fit of B (input matrix, training controlled data)", "ridge_input")


#: Smallest real part of an eigenvalue of a sampled step map that :func:`_log_step_map`
#: keeps: e^{-4}, a flow eigenvalue of -4 / dt, the fastest decay that RK4 at 4 substeps a
#: sample (the rollout's) integrates accurately (h λ = -1).
_FASTEST_STEP_EIGENVALUE = math.exp(-4.0)


def _log_step_map(F: np.ndarray, dt: float) -> np.ndarray:
    """The real flow matrix A_c with exp(A_c dt) = F, F's modes faster than a sample slowed.

    An eigenvalue of F with a real part below e^{-4} (:data:`_FASTEST_STEP_EIGENVALUE`) is a
    mode that all but vanishes within a sample or turns by more than a quarter turn each
    sample; on the negative real axis it flips sign every sample and has no real logarithm.
    Fitted from measured steps, such modes are the least-squares answer to measurement noise
    (they correct a noisy newest sample), not motion. They are set to e^{-4}, so they decay
    within a sample at a rate the rollout integrates; every other eigenvalue, complex pairs
    included, is kept exactly (principal logarithm).

    Parameters
    ----------
    F : ndarray, shape (r, r)
        Step map of one sample.
    dt : float
        Sample time (s).

    Returns
    -------
    ndarray, shape (r, r)
        1/s.
    """
    lam, S = np.linalg.eig(F)
    lam = np.where(lam.real < _FASTEST_STEP_EIGENVALUE, _FASTEST_STEP_EIGENVALUE + 0j,
                   lam.astype(complex))
    return np.real(S @ np.diag(np.log(lam)) @ np.linalg.inv(S)) / dt


def _fit_steps(X_dec: list[np.ndarray], X_ctrl: list[np.ndarray], u_ctrl: list[np.ndarray],
               delays: int, dt: float, ridge: float, decay_weight: float,
               holds: Sequence[tuple[np.ndarray, np.ndarray]] = (), hold_weight: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A linear flow, its input term and its rest from one-step least squares, made continuous.

    The sampled map x_{k+1} ≈ F x_k + G u_k + g is fitted by ridge least squares over
    every step of the controlled training trajectories (one offset g for all of them: a
    trajectory of its own is what the model predicts, so its offset cannot be its own
    either) and, weighted by ``decay_weight``, of the training decays (u = 0 and no offset:
    each is relative to its own rest, since a hysteretic robot settles elsewhere after each)
    and, weighted by ``hold_weight``, of the holds before the releases: a decay released from
    an input it was held at started from a steady state of that input, x_h = F x_h + G u_h
    (relative to the decay's rest), which ties the input term to the static deflection each
    release shows. The flow that reproduces that map exactly with u held over each step is

        ẋ = A_c x + B u + c,   A_c = log(F) / dt,   (B, c) = Γ⁻¹ (G, g),
        Γ = ∫_0^dt exp(A_c s) ds

    (:func:`_log_step_map` for the logarithm). Fitting the step, not a
    difference quotient, is what a prediction from noisy samples needs: the regression sees
    the measurement noise the predictions start from, and it takes no derivative of it.
    With ``delays`` = 1 and the full chart
    this is the linear delay model of :class:`softrom.core.prediction.ARX`, written as a
    flow (exactly so when no eigenvalue of the step map has a real part below e^{-4}).

    Parameters
    ----------
    X_dec : list of ndarray, shape (T_i, r)
        Reduced training decays (mm), each relative to its own rest.
    X_ctrl : list of ndarray, shape (T_i - delays, r)
        Reduced controlled trajectories (mm); row j is sample j + delays.
    u_ctrl : list of ndarray, shape (T_i - 1, m)
        Their inputs, ``u[k]`` held from sample k to k + 1.
    delays : int
        Past samples in the observable.
    dt : float
        Sample time (s).
    ridge : float
        Ridge weight (>= 0) of the step fit.
    decay_weight : float
        Weight (>= 0) of each decay step against a controlled one.
    holds : sequence of (x_h (r,), u_h (m,))
        The held state before a release (mm, relative to the decay's rest) and the input it
        was held at.
    hold_weight : float
        Weight (>= 0) of each hold against a controlled step.

    Returns
    -------
    A_c : ndarray, shape (r, r)
        1/s.
    B : ndarray, shape (r, m)
        mm/s per input unit.
    x_rest : ndarray, shape (r,)
        The flow's rest at u = 0, -A_c⁻¹ c (mm): the model's origin.

    Raises
    ------
    ValueError
        When the fitted flow has no rest (an eigenvalue 0).
    """
    import scipy.linalg  # on first use, as in core.zoh

    r, m = X_ctrl[0].shape[1], u_ctrl[0].shape[1]
    rows, targets = [], []
    for X, u in zip(X_ctrl, u_ctrl, strict=True):
        n = X.shape[0] - 1
        rows.append(np.hstack([X[:-1], u[delays:delays + n], np.ones((n, 1))]))
        targets.append(X[1:])
    w = math.sqrt(decay_weight)
    for X in X_dec if decay_weight > 0 else []:
        rows.append(w * np.hstack([X[:-1], np.zeros((X.shape[0] - 1, m + 1))]))
        targets.append(w * X[1:])
    w = math.sqrt(hold_weight)
    for x, u in holds if hold_weight > 0 else []:
        rows.append(w * np.hstack([x, u, [0.0]])[None])
        targets.append(w * x[None])
    K = _ridge_lstsq(np.vstack(rows), np.vstack(targets), ridge,
                     "fit of the step map (flow = 'steps', training runs and decays)",
                     "ridge_flow")
    F, G, g = K[:, :r], K[:, r:r + m], K[:, r + m]
    A_c = _log_step_map(F, dt)
    M = np.zeros((2 * r, 2 * r))
    M[:r, :r], M[:r, r:] = A_c * dt, np.eye(r) * dt
    gamma = scipy.linalg.expm(M)[:r, r:]
    Bc = np.linalg.solve(gamma, np.hstack([G, g[:, None]]))
    try:
        x_rest = -np.linalg.solve(A_c, Bc[:, -1])
    except np.linalg.LinAlgError:
        raise ValueError("flow = 'steps': the fitted flow has an eigenvalue 0 (no rest); "
                         "raise ridge_flow or add decays") from None
    return A_c, Bc[:, :-1], x_rest


def _linear_spectrum(model: SSMModel) -> list[list[float]]:
    """Eigenvalues of the flow's linear part, ``[[re, im], ...]`` (rad/s), ascending |im|."""
    lam = np.linalg.eigvals(model.jacobian(np.zeros(model.V.shape[1])))
    lam = lam[np.lexsort((-lam.imag, np.abs(lam.imag)))]
    return [[float(z.real), float(z.imag)] for z in lam]


def fit_ssm(decays: Sequence[np.ndarray],
            controlled: Sequence[tuple[np.ndarray, np.ndarray]], *,
            dt: float, dim: int = 6, order: int = 3, delays: int = 4,
            ridge_manifold: float = 0.0, ridge_flow: float = 0.0, ridge_input: float = 0.0,
            fd_order: int = 4, cut_start: float = 0.0, cut_end: float | None = None,
            holdout_fraction: float = 0.2, flow: str = "decays",
            decay_weight: float = 1.0, releases: Sequence[np.ndarray | None] | None = None,
            release_weight: float = 0.0) -> SSMModel:
    """Fit a polynomial SSM model to free decays and input-driven tip trajectories.

    Steps, on training data only (each a function of this module):

    0. Splits (``_split_decays``, ``_split_controlled``): cut the decays to their window
       and hold out the last trajectories and the last controlled samples.
    1. Chart (``_fit_chart``): V = the first ``dim`` left singular vectors of the
       uncentred matrix of the delay-embedded training decay snapshots (sign: largest
       entry of each positive).
    2. Manifold (``_fit_manifold``): W by ridge least squares, y ≈ W φ(Vᵀ y), over the
       training decays.
    3. Flow (``_fit_flow``): R by ridge least squares, ẋ ≈ R φ(x), ẋ from central
       differences of order ``fd_order`` of x = Vᵀ y along each training decay (interior
       samples).
    4. Input term (``_fit_input``): B by ridge least squares on the controlled training
       data, ẋ - R φ(x) ≈ B ū, with x the reduced delay-embedded controlled trajectory (the
       window ending at sample k) and ū_k the input the difference quotient at sample k
       averages over (equal to u_k where the input is constant across the stencil).
       With ``flow="steps"`` the chart and the manifold are fitted on the decays and the
       controlled data together, and steps 3 and 4 are one (``_fit_steps``, order 1 only): the
       sampled step map with one offset, fitted on the controlled
       data and the decays (weighted by ``decay_weight``) and the holds before the
       releases (``releases``, weighted by ``release_weight``), converted exactly into the
       linear flow and its input term; the flow's rest becomes ``y_eq``.
    5. Held-out checks (``_heldout``: :func:`softrom.core.windows.windowed_rmse`, the
       windows ``softrom predict`` scores) and the spectrum of the linear part
       (``_linear_spectrum``).

    Each ridge λ minimises ||residual||² + λ ||coefficients||² (sums over samples, raw
    coefficients).

    Parameters
    ----------
    decays : sequence of ndarray, shape (T_i, n_out)
        Unactuated tip trajectories relative to the equilibrium (mm), every ``dt``.
    controlled : sequence of (p (T_i, n_out), u (T_i - 1, m))
        Input-driven trajectories, ``u[k]`` held from sample k to k + 1 (e.g. mN).
    dt : float
        Sample time (s).
    dim : int
        Reduced dimension r (<= n_out (delays + 1)).
    order : int
        Largest monomial degree of φ (>= 1; 1 is a linear model).
    delays : int
        Past samples in the observable.
    ridge_manifold, ridge_flow, ridge_input : float
        Ridge weights of the W, R and B fits (>= 0).
    fd_order : int
        Accuracy order of the finite-difference derivatives (2, 4, 6 or 8).
    cut_start, cut_end : float
        Time window [cut_start, cut_end] (s, from each decay's first sample) kept of every
        decay, training and test; before embedding, so no delay window reaches back into
        the cut (fast) part. ``cut_end=None`` keeps up to the end.
    holdout_fraction : float
        In [0, 1). Decays: the last round(fraction · n) trajectories are held out (at least
        one trajectory on each side when there are two or more). Controlled data: the last
        round(fraction · N) of the N samples of the concatenated trajectories, so the cut
        falls inside one trajectory, which is split in two pieces; pieces too short for
        their use (training: delays + fd_order + 1 samples; test: delays + 2) are dropped.
    flow : {"decays", "steps"}
        ``"decays"``: the flow R from difference quotients of the decays, then B on the
        controlled data. ``"steps"``: flow and input term together from one-step least
        squares (:func:`_fit_steps`; ``order`` must be 1, ``ridge_input`` is unused), the
        choice for measured data: noisy samples, hysteresis, inputs that hardly excite the
        decays' oscillations.
    decay_weight : float
        With ``flow="steps"``: weight (>= 0) of a decay step against a controlled one.
    releases : sequence of (ndarray, shape (m,) or None), optional
        With ``flow="steps"``, one per decay: the input it was held at until its first
        sample (the release), None for a decay without one (pushed by hand). That first
        sample, before ``cut_start``, with every delayed copy equal, is then a steady state
        of the input: one step of the fit (:func:`_fit_steps`). Default: no decay has one.
    release_weight : float
        Weight (>= 0) of each such hold against a controlled step; 0 leaves them out.

    Returns
    -------
    SSMModel
        ``y_eq = 0`` for ``flow="decays"`` (positions are relative; set it for absolute
        positions), the flow's rest for ``flow="steps"``,
        ``state_bound = 1e3 · max |x|`` over the training states. ``errors`` (mm, s):
        ``one_step_rms_mm``, ``open_loop_1s_rms_mm``, ``open_loop_1s_horizon_s``,
        ``open_loop_long_rms_mm``, ``open_loop_long_horizon_s`` (10 s or the longest
        held-out segment) on the held-out controlled data, the same with a ``decay_``
        prefix on the held-out decays (u = 0), all as sqrt(mean ||p̂ - p||²) (3-D norm);
        ``eigenvalues`` of the linear part of R ([re, im] rad/s, ascending |im|);
        ``n_train`` / ``n_test`` tip samples (decays after the cut plus controlled),
        ``n_train_decays`` / ``n_test_decays`` trajectories. Held-out entries are absent
        when nothing is held out.

    Raises
    ------
    ValueError
        On bad arguments or data, naming the argument and the numbers; on a rank-deficient
        unregularised fit, naming the fit and its ridge argument.
    SSMDiverged
        When a held-out check's rollout diverges (the model is attached as ``.model``).

    Notes
    -----
    With delays, the observable of a driven robot leaves the decays' subspace by the input's
    effect within the window, and the SVD chart weighs the window's samples alike, so x
    behaves like the state near the window's middle rather than at its newest sample. The
    input is paired with the newest sample as documented; a constant-B model then errs
    after every input change, the more so the larger (highest frequency × delays × dt).
    Without delays the input term is exact up to the finite-difference error.
    """
    dt, dim, order, delays, fd_order = _check_arguments(
        dt, dim, order, delays, fd_order,
        {"ridge_manifold": ridge_manifold, "ridge_flow": ridge_flow, "ridge_input": ridge_input},
        holdout_fraction, cut_start, cut_end)
    if flow not in ("decays", "steps"):
        raise ValueError(f"flow: must be 'decays' or 'steps', got {flow!r}")
    if flow == "steps" and order != 1:
        raise ValueError(f"flow = 'steps' fits a linear flow: order must be 1, got {order}")
    if not (np.isfinite(decay_weight) and decay_weight >= 0):
        raise ValueError(f"decay_weight: must be a finite number >= 0, got {decay_weight!r}")
    decays, ctrl = _check_data(decays, controlled)
    n_out, m = decays[0].shape[1], ctrl[0][1].shape[1]
    releases = _check_releases(releases, len(decays), m, flow, release_weight)
    n_y = n_out * (delays + 1)
    if dim > n_y:
        raise ValueError(f"dim: {dim} exceeds the embedding dimension n_out (delays + 1) = "
                         f"{n_out} x {delays + 1} = {n_y}")

    need = delays + fd_order + 1
    why = f"delays {delays} and fd_order {fd_order}"
    dec_train, dec_test = _split_decays(decays, dt, cut_start, cut_end, holdout_fraction,
                                        need, why)
    ctrl_train, ctrl_test = _split_controlled(ctrl, holdout_fraction, need, delays, why)

    Y_dec = [delay_embed(p, delays) for p in dec_train]
    Y_ctrl = [delay_embed(p, delays) for p, _ in ctrl_train]       # row j: sample j + delays
    # A flow fitted on the controlled data needs a chart that spans them too: decays of a
    # real robot may explore few directions (one settling motion) that the runs leave.
    Y = np.vstack(Y_dec if flow == "decays" else Y_dec + Y_ctrl)
    V = _fit_chart(Y, dim)
    exps = monomial_exponents(dim, order)
    X_dec = [Yi @ V for Yi in Y_dec]
    X_ctrl = [Yi @ V for Yi in Y_ctrl]
    W = _fit_manifold(Y @ V, Y, exps, float(ridge_manifold))
    u_train = [u for _, u in ctrl_train]
    y_eq = np.zeros(n_y)
    if flow == "decays":
        R = _fit_flow(X_dec, exps, dt, fd_order, float(ridge_flow))
        B = _fit_input(X_ctrl, u_train, R, exps, delays, dt, fd_order, float(ridge_input))
    else:
        # Each training decay's first sample (before the cut) as the state it was held at;
        # the held-out decays are the last ones.
        n = len(dec_train)
        holds = [(np.tile(p[0], delays + 1) @ V, u)
                 for p, u in zip(decays[:n], releases[:n], strict=True) if u is not None]
        R, B, x_rest = _fit_steps(X_dec, X_ctrl, u_train, delays, dt, float(ridge_flow),
                                  float(decay_weight), holds, float(release_weight))
        # The flow's rest is the model's origin: at order 1 Vᵀ W = I, so the chart and the
        # manifold both shift by it.
        y_eq = W @ x_rest

    x_max = max(float(np.max(np.linalg.norm(Xi, axis=1))) for Xi in X_dec + X_ctrl)
    model = SSMModel(V=V, W=W, R=R, B=B, exponents=exps, y_eq=y_eq, delays=delays,
                     n_out=n_out, dt=dt, state_bound=1e3 * max(x_max, np.finfo(float).tiny))

    errors: dict[str, Any] = {
        "eigenvalues": _linear_spectrum(model),
        "n_train": int(sum(p.shape[0] for p in dec_train)
                       + sum(p.shape[0] for p, _ in ctrl_train)),
        "n_test": int(sum(p.shape[0] for p in dec_test) + sum(p.shape[0] for p, _ in ctrl_test)),
        "n_train_decays": len(dec_train),
        "n_test_decays": len(dec_test),
    }
    try:
        errors.update(_heldout(model, ctrl_test, "controlled", ""))
        errors.update(_heldout(model, [(p, np.zeros((p.shape[0] - 1, m))) for p in dec_test],
                               "decays", "decay_"))
    except SSMDiverged as exc:
        model.errors = errors
        exc.model = model
        raise
    model.errors = errors
    return model
