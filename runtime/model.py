"""The reduced piecewise-affine model the online controller works with.

A :class:`ReducedModel` holds the linearisation points x_i of the TPWL model, the
zero-order-hold discretisation (A_i, B_i, d_i) of the affine model around every point at
one or more rates, the scheduled LQR gains G_i, and the output maps z = C_z x + z_ref
(end effector [v; q]) and y = C_y x + y_ref (measured nodes [v; q]). The model is
piecewise affine: the dynamics used at a state x are those of the point nearest to x in
the weighted metric ``||x - x_i||_W`` (W = diag(metric_weights)).

Every method is vectorised over leading axes, so a batch of states costs one pass of
numpy kernels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from softrom.core.pwa import PointMetric, pwa_rollout
from softrom.core.riccati import dlqr
from softrom.core.weights import output_weight
from softrom.core.zoh import zoh

__all__ = ["DiscreteModel", "ModelError", "ReducedModel", "dlqr", "zoh"]


class ModelError(ValueError):
    """A model's arrays are inconsistent (wrong shape, non-finite values, missing rate)."""


@dataclass(frozen=True)
class DiscreteModel:
    """ZOH discretisation of the affine model around every point at one rate.

    Attributes
    ----------
    dt : float
        Sampling time (s).
    A : ndarray, shape (N, n, n)
    B : ndarray, shape (N, n, m)
        Input matrices (state units per mN).
    d : ndarray, shape (N, n)
        Affine terms.
    """

    dt: float
    A: np.ndarray
    B: np.ndarray
    d: np.ndarray


def _as_array(name: str, value: Any, shape: Sequence[int | None]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape,
                                                                              strict=True)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ModelError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ModelError(f"{name}: non-finite value at index {tuple(int(i) for i in bad)}")
    return arr


@dataclass(eq=False)
class ReducedModel:
    """Piecewise-affine reduced-order model with its gain schedule and output maps.

    Attributes
    ----------
    points : ndarray, shape (N, n)
        Linearisation points x_i = [v_i; q_i] (n = 2r).
    point_inputs : ndarray, shape (N, m)
        Inputs at the linearisation points (mN).
    rates : dict of float to DiscreteModel
        Discretisations, keyed by sampling time (s).
    gains : ndarray, shape (N, m, n)
        LQR gain schedule at ``gain_dt`` (u = u* + G_i (x - x*)).
    gain_dt : float
        Rate the gains were designed for (s).
    C_z : ndarray, shape (6, n)
    z_ref : ndarray, shape (6,)
        End-effector output ``z = C_z x + z_ref`` = [v (mm/s); q (mm)].
    C_y : ndarray, shape (p, n)
    y_ref : ndarray, shape (p,)
        Measurement ``y = C_y x + y_ref`` = [v of the k measured nodes; q of them] (p = 6k).
    metric_weights : ndarray, shape (n,)
        Diagonal of W in the nearest-point metric.
    metadata : dict
        Basis metadata (``robot_digest``, ``end_effector``, ``measured_nodes``, ``snapshot``...).
    provenance : dict
        Where the arrays came from (stage -> artifact key, or a free description).
    """

    points: np.ndarray
    point_inputs: np.ndarray
    rates: dict[float, DiscreteModel]
    gains: np.ndarray
    gain_dt: float
    C_z: np.ndarray
    z_ref: np.ndarray
    C_y: np.ndarray
    y_ref: np.ndarray
    metric_weights: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = _as_array("points", self.points, (None, None))
        N, n = self.points.shape
        if N < 1:
            raise ModelError("points: the model has no linearisation point")
        self.point_inputs = _as_array("point_inputs", self.point_inputs, (N, None))
        m = self.point_inputs.shape[1]
        if not self.rates:
            raise ModelError("rates: the model has no discretisation")
        rates = {}
        for dt, dm in self.rates.items():
            tag = f"rates[dt={dt:g}]"
            rates[float(dt)] = DiscreteModel(
                float(dt), _as_array(f"{tag}.A", dm.A, (N, n, n)),
                _as_array(f"{tag}.B", dm.B, (N, n, m)), _as_array(f"{tag}.d", dm.d, (N, n)))
        self.rates = rates
        self.gains = _as_array("gains", self.gains, (N, m, n))
        self.C_z = _as_array("C_z", self.C_z, (6, n))
        self.z_ref = _as_array("z_ref", self.z_ref, (6,))
        self.C_y = _as_array("C_y", self.C_y, (None, n))
        self.y_ref = _as_array("y_ref", self.y_ref, (self.C_y.shape[0],))
        self.metric_weights = _as_array("metric_weights", self.metric_weights, (n,))
        if np.any(self.metric_weights < 0):
            raise ModelError("metric_weights: must be >= 0")
        self._metric = PointMetric(self.points, self.metric_weights)
        # Per-component scale of the state: largest |x| over the points (trust region, EKF).
        # A single point says nothing about the range of the states: unit scale then.
        # Otherwise velocities and positions are floored separately at 1e-3 of their
        # largest scale, so a state that hardly moves over the points cannot make the
        # trust region (or the QP's row scaling) degenerate.
        scale = np.max(np.abs(self.points), axis=0)
        if N == 1 or not np.any(scale > 0):
            scale = np.ones(n)
        else:
            for part in (slice(0, n // 2), slice(n // 2, n)):
                top = float(scale[part].max()) if scale[part].size else 0.0
                top = top if top > 0 else float(scale.max())
                scale[part] = np.maximum(scale[part], 1e-3 * top)
        self.state_scale = scale

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, points: np.ndarray, point_inputs: np.ndarray,
                    discrete: Mapping[float, tuple[np.ndarray, np.ndarray, np.ndarray]],
                    gains: np.ndarray, gain_dt: float, C_z: np.ndarray, z_ref: np.ndarray,
                    C_y: np.ndarray, y_ref: np.ndarray,
                    metric_weights: np.ndarray | None = None,
                    metadata: Mapping[str, Any] | None = None,
                    provenance: Mapping[str, Any] | None = None) -> ReducedModel:
        """Build a model from plain arrays.

        Parameters
        ----------
        points : ndarray, shape (N, n)
        point_inputs : ndarray, shape (N, m)
        discrete : mapping dt -> (A (N, n, n), B (N, n, m), d (N, n))
        gains : ndarray, shape (N, m, n) or (m, n) for a single gain
        gain_dt : float
        C_z, z_ref, C_y, y_ref : output maps (see the class attributes)
        metric_weights : ndarray, shape (n,), optional
            Default: 0 on the velocities, 1 on the positions (the paper's W = blkdiag(0, I)).
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        N, n = points.shape
        if metric_weights is None:
            metric_weights = np.r_[np.zeros(n // 2), np.ones(n - n // 2)]
        gains = np.asarray(gains, dtype=float)
        if gains.ndim == 2:
            gains = np.broadcast_to(gains, (N,) + gains.shape).copy()
        rates = {}
        for dt, (A, B, d) in discrete.items():
            A, B, d = (np.asarray(a, dtype=float) for a in (A, B, d))
            if A.ndim == 2:
                A, B, d = A[None], B[None], d[None]
            rates[float(dt)] = DiscreteModel(float(dt), A, B, d)
        return cls(points, np.atleast_2d(np.asarray(point_inputs, dtype=float)), rates, gains,
                   float(gain_dt), C_z, z_ref, C_y, y_ref, np.asarray(metric_weights, float),
                   dict(metadata or {}), dict(provenance or {}))

    @classmethod
    def from_continuous(cls, points: np.ndarray, point_inputs: np.ndarray, A_c: np.ndarray,
                        B_c: np.ndarray, d_c: np.ndarray, C_z: np.ndarray, z_ref: np.ndarray,
                        C_y: np.ndarray, y_ref: np.ndarray, *,
                        rates: Sequence[float] = (0.05, 0.01), gain_dt: float = 0.01,
                        q_weight: float = 100.0, r_weight: float = 1e-5,
                        track: Sequence[str] = ("x", "y"),
                        metric_weights: np.ndarray | None = None,
                        metadata: Mapping[str, Any] | None = None,
                        provenance: Mapping[str, Any] | None = None) -> ReducedModel:
        """Discretise continuous affine models and design their LQR gains.

        The gain of every point is the DARE gain at ``gain_dt`` with
        ``Q_G = C_z' Q C_z`` (Q = ``q_weight`` on the tracked end-effector coordinates
        ``track``, :func:`softrom.core.weights.output_weight`, as the ``lqr`` stage) and
        ``R_G = r_weight I`` (docs/method.md, lqr stage). Handy for the one-point ROMPC
        model and for tests; the pipeline's ``discretize`` and ``lqr`` stages do the same
        offline.

        Parameters
        ----------
        points : ndarray, shape (N, n) or (n,)
        point_inputs : ndarray, shape (N, m) or (m,)
        A_c, B_c, d_c : ndarrays, shapes (N, n, n), (N, n, m), (N, n) (or without N)
        track : sequence of str
            The tracked end-effector coordinates the gains weight (``control.track``).

        Raises
        ------
        softrom.core.riccati.RiccatiError
            A point whose Riccati equation has no stabilising solution (named by index).
        """
        A_c, B_c, d_c = (np.asarray(a, dtype=float) for a in (A_c, B_c, d_c))
        if A_c.ndim == 2:
            A_c, B_c, d_c = A_c[None], B_c[None], d_c[None]
        all_rates = sorted(set(rates) | {gain_dt}, reverse=True)
        discrete = {dt: zoh(A_c, B_c, d_c, dt) for dt in all_rates}
        C_z = np.asarray(C_z, dtype=float)
        Q_G = C_z.T @ output_weight(q_weight, track) @ C_z
        m = B_c.shape[-1]
        A_g, B_g, _ = discrete[gain_dt]
        gains = dlqr(A_g, B_g, Q_G, r_weight * np.eye(m))
        return cls.from_arrays(points, point_inputs, discrete, gains, gain_dt, C_z, z_ref, C_y,
                               y_ref, metric_weights, metadata, provenance)

    # ------------------------------------------------------------------ sizes
    @property
    def n_points(self) -> int:
        """Number of linearisation points N."""
        return self.points.shape[0]

    @property
    def n_state(self) -> int:
        """Reduced state size n = 2r."""
        return self.points.shape[1]

    @property
    def n_inputs(self) -> int:
        """Number of cables m."""
        return self.point_inputs.shape[1]

    def rate(self, dt: float) -> DiscreteModel:
        """The discretisation at ``dt`` (s); a clear error if the model has none."""
        for h, dm in self.rates.items():
            if abs(h - dt) <= 1e-9 * max(h, dt):
                return dm
        known = ", ".join(f"{h:g}" for h in sorted(self.rates))
        raise ModelError(f"the model has no discretisation at dt = {dt:g} s (it has: {known});"
                         f" add it to discretize.rates")

    # ------------------------------------------------------------------ the PWA map
    def nearest(self, x: np.ndarray) -> np.ndarray | int:
        """Index of the nearest linearisation point in the weighted metric.

        Parameters
        ----------
        x : ndarray, shape (..., n)

        Returns
        -------
        int or ndarray of int, shape (...)
        """
        return self._metric.nearest(x)

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """One step of the PWA model: ``x+ = A_i x + B_i u + d_i`` with i nearest to x.

        Parameters
        ----------
        x : ndarray, shape (..., n)
        u : ndarray, shape (..., m)
            Cable tensions (mN).
        dt : float
            Sampling time (s); must be one of ``rates``.

        Returns
        -------
        ndarray, shape (..., n)
        """
        dm = self.rate(dt)
        i = self.nearest(x)
        return (np.einsum("...ij,...j->...i", dm.A[i], x)
                + np.einsum("...ij,...j->...i", dm.B[i], u) + dm.d[i])

    def rollout(self, x0: np.ndarray, u: np.ndarray, dt: float
                ) -> tuple[np.ndarray, np.ndarray]:
        """Simulate the PWA model from ``x0`` under the input sequence ``u``.

        Parameters
        ----------
        x0 : ndarray, shape (n,)
        u : ndarray, shape (T, m)
        dt : float

        Returns
        -------
        X : ndarray, shape (T + 1, n)
            States x_0 … x_T.
        regions : ndarray of int, shape (T,)
            Point used for each step.
        """
        dm = self.rate(dt)
        return pwa_rollout(x0, u, self._metric, dm.A, dm.B, dm.d)

    def jacobians(self, X: np.ndarray, dt: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Affine models along a trajectory: the nearest point's (A_d, B_d, d_d) per state.

        Parameters
        ----------
        X : ndarray, shape (T, n)
        dt : float

        Returns
        -------
        A : ndarray, shape (T, n, n)
        B : ndarray, shape (T, n, m)
        d : ndarray, shape (T, n)
        regions : ndarray of int, shape (T,)
        """
        dm = self.rate(dt)
        regions = np.atleast_1d(self.nearest(X))
        return dm.A[regions], dm.B[regions], dm.d[regions], regions

    def gain(self, x: np.ndarray) -> np.ndarray:
        """Scheduled feedback gain G_i of the point nearest to ``x`` (shape (m, n))."""
        return self.gains[self.nearest(x)]

    def output(self, x: np.ndarray) -> np.ndarray:
        """End effector ``z = C_z x + z_ref``, shape (..., 6)."""
        return x @ self.C_z.T + self.z_ref

    def measurement(self, x: np.ndarray) -> np.ndarray:
        """Measurement ``y = C_y x + y_ref``, shape (..., p)."""
        return x @ self.C_y.T + self.y_ref

    def process_noise(self, dt: float) -> np.ndarray:
        """Diagonal process covariance: the largest one-step change per state over the points.

        Each point is stepped once from itself under its own input (docs/method.md, estimator).

        Returns
        -------
        ndarray, shape (n, n)
        """
        dm = self.rate(dt)
        nxt = (np.einsum("nij,nj->ni", dm.A, self.points)
               + np.einsum("nij,nj->ni", dm.B, self.point_inputs) + dm.d)
        change = np.max(np.abs(nxt - self.points), axis=0)
        # A point that is an exact equilibrium gives zero change; keep the covariance
        # positive definite so the filter can still move along that state.
        floor = max(float(change.max()), 1e-12) * 1e-9
        return np.diag(np.maximum(change, floor))
