"""The hyper-reduced POD-Galerkin model from the ``ecsw`` artifact, and it as a plant.

>>> model, meta = load_hrom("artifacts", "diamond-paper")
>>> plant = HROMPlant(model, meta["rest_state"], noise_std=0.0, seed=0)

Nothing of the mesh is read: the artifact holds the kept elements' rest geometry, the basis
rows of the nodes they, the cables, the cavities and the outputs touch, and the projected
mass, gravity and springs (:class:`softrom.core.hrom.HyperReducedModel`).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from softrom.core.hrom import MODEL_ARRAYS, HyperReducedModel
from softrom.runtime.loader import LoadError, ModelRef, _attr, _open, _read, _reading, _resolve
from softrom.store import Store

__all__ = ["HROMPlant", "load_hrom"]


@_reading
def load_hrom(store: Store | str | os.PathLike[str], ref_or_key: ModelRef, stage: str = "ecsw"
              ) -> tuple[HyperReducedModel, dict[str, Any]]:
    """The hyper-reduced model of a ref: its ``ecsw`` artifact, or with ``stage="plant"``
    the plant's (a config with a ``[plant]`` table).

    Returns
    -------
    model : HyperReducedModel
    meta : dict
        ``robot_digest``, ``rest_state`` (r,) and the fit's ``tolerance``, ``residual``,
        ``heldout_residual``, ``n_elements``, ``elements`` (the kept ones) and ``weights``.

    Raises
    ------
    LoadError
        The ref has no artifact of ``stage``, or it lacks a declared dataset or attribute.
    """
    keys = _resolve(store, ref_or_key)
    art = _open(store, keys, stage, ref_or_key)
    with art.h5() as f:
        arrays = {name: _read(art, f, name) for name in MODEL_ARRAYS}
        scalars = {name: _attr(art, f, name) for name in (
            "dt", "rayleigh_mass", "rayleigh_stiffness")}
        meta = {name: _attr(art, f, name) for name in (
            "robot_digest", "tolerance", "residual", "heldout_residual", "n_elements")}
        meta.update(rest_state=_read(art, f, "rest_state"), elements=_read(art, f, "elements"),
                    weights=_read(art, f, "weights"))
    try:
        model = HyperReducedModel(**{k: float(v) for k, v in scalars.items()}, **arrays)
    except (ValueError, IndexError) as exc:
        raise LoadError(f"{stage}/{art.key[:12]}: inconsistent arrays ({exc}); rebuild it "
                        f"with `softrom run {stage}`") from None
    return model, meta


class HROMPlant:
    """The hyper-reduced model as the closed loop's plant.

    Parameters
    ----------
    model : HyperReducedModel
    q0 : ndarray, shape (r,)
        Reduced start position (the undeformed mesh's, ``meta["rest_state"]``, as the FEM
        plant starts from the undeformed mesh); zero velocity.
    noise_std : float
        Standard deviation of the measurement noise (mm, mm/s).
    seed : int
    robot_digest : str, optional
        Identifies the robot (checked against the controller model's).
    """

    def __init__(self, model: HyperReducedModel, q0: np.ndarray, noise_std: float, seed: int,
                 robot_digest: str | None = None) -> None:
        self.model = model
        self.dt = model.dt
        self.q0 = np.asarray(q0, dtype=np.float64)
        if self.q0.shape != (model.n_modes,):
            raise ValueError(f"HROMPlant: q0 must have shape ({model.n_modes},), got "
                             f"{self.q0.shape}")
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.robot_digest = robot_digest
        self.reset()

    def reset(self) -> None:
        """Back to ``q0`` at rest; noise re-seeded."""
        self.q = self.q0.copy()
        self.v = np.zeros_like(self.q)
        self.rng = np.random.default_rng(self.seed)

    def step(self, u: np.ndarray) -> None:
        """One reduced step under ``u`` (mN; negative tensions act as 0)."""
        self.q, self.v = self.model.step(self.q, self.v, np.asarray(u, dtype=np.float64))

    def measure(self) -> np.ndarray:
        """[v (3k); q (3k)] of the measured nodes plus N(0, noise_std²) noise."""
        pos, vel = self.model.outputs(self.q, self.v)
        y = np.r_[vel[1:].ravel(), pos[1:].ravel()]
        return y + self.noise_std * self.rng.standard_normal(y.size)

    def end_effector(self) -> np.ndarray:
        """True [v; q] of the end-effector node."""
        pos, vel = self.model.outputs(self.q, self.v)
        return np.r_[vel[0], pos[0]]
