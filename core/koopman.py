"""The Koopman (EDMD) baseline's lifted linear model (docs/method.md).

Lifted state psi(zeta) = all monomials of degree <= d of the scaled
zeta = [p_k (3), p_{k-1} (3), u_{k-1} (m)], scaled to [-1, 1] by
``(zeta - scale_center) / scale_half_range``; dynamics psi_{k+1} = A psi_k + B u~_k at
``dt``. A model fitted on a robot's recordings has no u_{k-1} observables (their exponents
are 0; the ``koopman`` stage says why); the lift still takes u_{k-1}. Scaling choice: the
paper's code fitted on scaled inputs but fed raw tensions to
its MPC. Here the scaling lives in the lift only: ``B`` acts on raw tensions (mN), which
is what the ``koopman`` stage stores (it fits with scaled inputs and converts, the input
offset going into the constant observable's column); a model whose B acts on scaled
inputs ``u~ = (u - scale_center[6:]) / scale_half_range[6:]`` is accepted with
``input_scaled=True`` and converted in :meth:`KoopmanModel.affine`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["KoopmanModel", "monomials"]


def monomials(s: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Evaluate the monomials ``prod_j s_j ** exponents[i, j]`` of every observable i.

    Parameters
    ----------
    s : ndarray, shape (..., n_vars)
        Scaled variables.
    exponents : ndarray of int, shape (p, n_vars)

    Returns
    -------
    ndarray, shape (..., p)
    """
    return np.prod(s[..., None, :] ** exponents, axis=-1)


@dataclass(eq=False)
class KoopmanModel:
    """Lifted linear model of the end-effector position.

    Attributes
    ----------
    A : ndarray, shape (p, p)
    B : ndarray, shape (p, m)
        Input matrix (per mN; per scaled unit when ``input_scaled``).
    exponents : ndarray of int, shape (p, 6 + m)
        Monomial exponents of every lifted coordinate.
    scale_center, scale_half_range : ndarray, shape (6 + m,)
    position_index : ndarray of int, shape (3,)
        Lifted coordinates holding the scaled position p_k.
    dt : float
        Sampling time (s).
    input_scaled : bool
        ``B`` acts on scaled inputs (module docstring).
    metadata : dict
        Provenance (artifact key, ref) when loaded.
    errors : dict of str to float
        Held-out prediction errors of the fit (mm; ``n_train``, ``n_test`` sample counts),
        as the ``koopman`` stage records them in its artifact's attributes; empty when
        unknown.
    """

    A: np.ndarray
    B: np.ndarray
    exponents: np.ndarray
    scale_center: np.ndarray
    scale_half_range: np.ndarray
    position_index: np.ndarray
    dt: float
    input_scaled: bool = False
    metadata: dict[str, Any] = field(default_factory=dict)
    errors: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.A = np.asarray(self.A, float)
        self.B = np.asarray(self.B, float)
        self.exponents = np.asarray(self.exponents, dtype=np.int64)
        self.scale_center = np.asarray(self.scale_center, float)
        self.scale_half_range = np.asarray(self.scale_half_range, float)
        self.position_index = np.asarray(self.position_index, dtype=np.intp)
        p, m = self.B.shape
        nz = self.exponents.shape[1] if self.exponents.ndim == 2 else -1
        problems = []
        if self.A.shape != (p, p):
            problems.append(f"A: expected ({p}, {p}), got {self.A.shape}")
        if self.exponents.shape != (p, 6 + m):
            problems.append(f"exponents: expected ({p}, {6 + m}), got {self.exponents.shape}")
        for name in ("scale_center", "scale_half_range"):
            if getattr(self, name).shape != (nz,):
                problems.append(f"{name}: expected ({nz},), got {getattr(self, name).shape}")
        if self.position_index.shape != (3,) or np.any(self.position_index >= p):
            problems.append(f"position_index: expected 3 indices < {p}")
        if np.any(self.scale_half_range <= 0):
            problems.append("scale_half_range: must be > 0")
        if problems:
            raise ValueError("koopman model: " + "; ".join(problems))

    @property
    def n_lifted(self) -> int:
        """Number of observables p."""
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of cables m."""
        return self.B.shape[1]

    def lift(self, p_now: np.ndarray, p_prev: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Lifted state psi from raw positions and input.

        Parameters
        ----------
        p_now, p_prev : ndarray, shape (..., 3)
            End-effector positions at steps k and k - 1 (mm).
        u_prev : ndarray, shape (..., m)
            Input applied over step k - 1 (mN).

        Returns
        -------
        ndarray, shape (..., p)
        """
        zeta = np.concatenate([p_now, p_prev, u_prev], axis=-1)
        return monomials((zeta - self.scale_center) / self.scale_half_range, self.exponents)

    def position_map(self) -> tuple[np.ndarray, np.ndarray]:
        """``C`` (3, p), ``c`` (3,) with position (mm) = C psi + c."""
        C = np.zeros((3, self.n_lifted))
        C[np.arange(3), self.position_index] = self.scale_half_range[:3]
        return C, self.scale_center[:3].copy()

    def affine(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The dynamics in raw input units: ``psi+ = A psi + B_u u + d`` (u in mN)."""
        if not self.input_scaled:
            return self.A, self.B, np.zeros(self.n_lifted)
        h = self.scale_half_range[6:]
        c = self.scale_center[6:]
        B_u = self.B / h
        return self.A, B_u, -B_u @ c
