"""Plants the closed loop talks to: ``reset()``, ``step(u)``, ``measure()``, ``end_effector()``.

:class:`FEMPlant` wraps a ``softrom.fem.FEM`` (passed in, so the runtime does not import
the FEM); :class:`ModelPlant` simulates a :class:`ReducedModel` (for tests and quick
checks); :class:`SSMPlant` simulates an SSM model (the only plant of a robot known from a
measured log). All add seeded Gaussian noise to the measurement.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
from softrom.core.ssm import SSMModel
from softrom.runtime.model import ReducedModel

__all__ = ["FEMPlant", "ModelPlant", "Plant", "SSMPlant"]


class Plant(Protocol):
    """What the closed loop needs of a plant."""

    dt: float

    def reset(self) -> None:
        """Back to the initial state."""

    def step(self, u: np.ndarray) -> None:
        """Advance one step ``dt`` under cable tensions ``u`` (mN)."""

    def measure(self) -> np.ndarray:
        """Noisy measurement [v (3k); q (3k)] of the measured nodes."""

    def end_effector(self) -> np.ndarray:
        """True end effector [v; q] (6,)."""


class FEMPlant:
    """The full-order FEM as the plant.

    Parameters
    ----------
    fem : softrom.fem.FEM
        Anything with ``X0``, ``dt``, ``n_inputs`` and ``step(q, v, u) -> (q, v)``.
    measured_nodes : sequence of int, length k
    end_effector : int
    noise_std : float
        Standard deviation of the measurement noise (mm, mm/s).
    seed : int
    robot_digest : str, optional
        Identifies the robot (checked against the model's).
    """

    def __init__(self, fem: Any, measured_nodes: Any, end_effector: int, noise_std: float,
                 seed: int, robot_digest: str | None = None) -> None:
        self.fem = fem
        self.dt = float(fem.dt)
        self.nodes = np.asarray(measured_nodes, dtype=np.intp)
        n_nodes = int(np.asarray(fem.X0).size // 3)
        bad = self.nodes[(self.nodes < 0) | (self.nodes >= n_nodes)]
        if bad.size or not 0 <= end_effector < n_nodes:
            raise ValueError(f"plant: node index out of range 0..{n_nodes - 1} "
                             f"(measured {bad.tolist()}, end effector {end_effector})")
        self._ee = (3 * end_effector + np.arange(3))
        self._dofs = (3 * self.nodes[:, None] + np.arange(3)).ravel()
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.robot_digest = robot_digest
        self.reset()

    def reset(self) -> None:
        """Undeformed mesh, zero velocity, noise generator re-seeded."""
        self.q = np.asarray(self.fem.X0, dtype=float).copy()
        self.v = np.zeros_like(self.q)
        self.rng = np.random.default_rng(self.seed)

    def step(self, u: np.ndarray) -> None:
        """One FEM step under ``u`` (mN)."""
        self.q, self.v = self.fem.step(self.q, self.v, np.asarray(u, dtype=float))

    def measure(self) -> np.ndarray:
        """[v; q] of the measured nodes plus N(0, noise_std²) noise."""
        y = np.r_[self.v[self._dofs], self.q[self._dofs]]
        return y + self.noise_std * self.rng.standard_normal(y.size)

    def end_effector(self) -> np.ndarray:
        """True [v; q] of the end-effector node."""
        return np.r_[self.v[self._ee], self.q[self._ee]]


class ModelPlant:
    """A reduced model simulated as the plant (PWA map at ``dt``).

    Parameters
    ----------
    model : ReducedModel
    dt : float
    noise_std : float
    seed : int
    x0 : ndarray, shape (n,), optional
        Initial reduced state (default 0).
    """

    def __init__(self, model: ReducedModel, dt: float, noise_std: float, seed: int,
                 x0: np.ndarray | None = None) -> None:
        self.model = model
        self.dt = dt
        model.rate(dt)
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.x0 = np.zeros(model.n_state) if x0 is None else np.asarray(x0, float)
        self.robot_digest = model.metadata.get("robot_digest")
        self.reset()

    def reset(self) -> None:
        """Back to ``x0``; noise re-seeded."""
        self.x = self.x0.copy()
        self.rng = np.random.default_rng(self.seed)

    def step(self, u: np.ndarray) -> None:
        """One model step; tensions clipped at 0 like the FEM's cables."""
        self.x = self.model.step(self.x, np.maximum(u, 0.0), self.dt)

    def measure(self) -> np.ndarray:
        """``C_y x + y_ref`` plus noise."""
        y = self.model.measurement(self.x)
        return y + self.noise_std * self.rng.standard_normal(y.size)

    def end_effector(self) -> np.ndarray:
        """``C_z x + z_ref``."""
        return self.model.output(self.x)


class SSMPlant:
    """An SSM model simulated as the plant, from rest, each input held over its step.

    The measurement is the tip alone, ``[v (3); p (3)]`` (one measured node, the end
    effector: rows 3..5 hold its position): p from the manifold, v its time derivative along
    the flow.

    Parameters
    ----------
    model : SSMModel
        Positions relative to the equilibrium.
    ee_equilibrium : ndarray, shape (3,)
        The tip at rest, mm.
    dt : float
        Plant step, s.
    noise_std : float
        Standard deviation of the measurement noise (mm, mm/s).
    seed : int
    robot_digest : str, optional
        Identifies the robot the model was fitted for.
    u_min : float or ndarray, shape (m,)
        Each input's lowest value; an input below it acts as it (0: cables and cavities; a
        log's signed inputs go down to their lowest recorded value).
    """

    def __init__(self, model: SSMModel, ee_equilibrium: np.ndarray, dt: float,
                 noise_std: float, seed: int, robot_digest: str | None = None,
                 u_min: float | np.ndarray = 0.0) -> None:
        self.model = model
        self.u_min = np.asarray(u_min, dtype=float)
        self.ee_eq = np.asarray(ee_equilibrium, dtype=float)
        self.dt = float(dt)
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.robot_digest = robot_digest
        self.reset()

    def reset(self) -> None:
        """At rest (reduced state 0, no input); noise re-seeded."""
        self.x = np.zeros(self.model.dim)
        self.u = np.zeros(self.model.n_inputs)
        self.rng = np.random.default_rng(self.seed)

    def step(self, u: np.ndarray) -> None:
        """One step of the flow under ``u`` (clipped at ``u_min``)."""
        self.u = np.maximum(np.asarray(u, dtype=float), self.u_min)
        self.x = self.model.rollout(self.x, self.u[None], self.dt, what="SSM plant")[-1]

    def end_effector(self) -> np.ndarray:
        """True tip [v; p] (6,), mm/s and mm."""
        p = self.model.output(self.x) + self.ee_eq
        v = self.model.output_jacobian(self.x) @ self.model.flow(self.x, self.u)
        return np.r_[v, p]

    def measure(self) -> np.ndarray:
        """Tip [v; p] plus N(0, noise_std²) noise."""
        y = self.end_effector()
        return y + self.noise_std * self.rng.standard_normal(y.size)
