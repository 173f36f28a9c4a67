"""Settings of the online controller (the ``[control]`` config table)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["ControlSettings", "SettingsError"]


class SettingsError(ValueError):
    """An inconsistent controller setting; ``.key`` names it (``control.<name>``)."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


@dataclass(frozen=True)
class ControlSettings:
    """The paper's controller settings (method.md §7); defaults are the paper's.

    Times in s, tensions in mN, positions in mm.
    """

    horizon: int = 5
    dt: float = 0.05
    feedback_dt: float = 0.01
    replan_steps: int = 2
    q_weight: float = 100.0
    r_weight: float = 1e-5
    u_min: float = 0.0
    u_max: float = 6000.0
    x_bounds: tuple[float, float] = (-23.0, 12.0)
    y_bounds: tuple[float, float] = (-18.5, 21.5)
    settle_time: float = 2.0
    duration: float = 12.0
    noise_std: float = 0.1
    seed: int = 0
    scp_max_iterations: int = 20
    scp_tolerance: float = 1e-3
    #: Initial trust-region radius on the state change, in units of the per-state scale
    #: (largest |x| over the linearisation points).
    trust_region: float = 0.5
    trust_region_min: float = 1e-4
    #: ``"penalty"`` (GuSTO: ``trust_weight / radius^2 * |dx / scale|^2`` in the cost, no
    #: extra QP rows) or ``"constraint"`` (hard box rows on the scaled state change).
    trust_mode: str = "penalty"
    trust_weight: float = 100.0
    trust_region_max: float = 10.0
    #: GuSTO acceptance test on the model-accuracy ratio
    #: rho = |rollout - linear prediction| / |linear prediction - guess|:
    #: reject and shrink above ``rho_reject``, accept and grow below ``rho_grow``.
    rho_reject: float = 0.5
    rho_grow: float = 0.1
    #: ``"accuracy"``: the GuSTO model-accuracy test above; ``"cost"``: accept a step that
    #: does not increase the true (PWA rollout) cost, grow the radius when the actual
    #: decrease is at least ``1 - rho_grow`` of the predicted one.
    acceptance: str = "cost"
    #: Exact (l1) penalty per mm of output-constraint violation per OCP knot.
    slack_penalty: float = 1e4
    #: Wall-time cap of one SCP call (s): the next plan must be ready within replan time.
    scp_time_limit: float = 0.08
    qp_eps: float = 1e-4
    qp_max_iter: int = 4000

    def __post_init__(self) -> None:
        checks = [
            ("horizon", self.horizon >= 1, "must be >= 1"),
            ("replan_steps", 1 <= self.replan_steps < self.horizon,
             f"must be in [1, horizon = {self.horizon}), got {self.replan_steps}"),
            ("dt", self.dt > 0, "must be > 0"),
            ("feedback_dt", 0 < self.feedback_dt <= self.dt, "must be in (0, dt]"),
            ("u_max", self.u_max > self.u_min, f"must exceed u_min = {self.u_min}"),
            ("x_bounds", self.x_bounds[0] < self.x_bounds[1], "lower bound must be below upper"),
            ("y_bounds", self.y_bounds[0] < self.y_bounds[1], "lower bound must be below upper"),
            ("duration", self.duration > self.settle_time,
             f"must exceed settle_time = {self.settle_time}"),
            ("trust_region", self.trust_region_min <= self.trust_region <= self.trust_region_max,
             "must lie in [trust_region_min, trust_region_max]"),
            ("rho_grow", 0 <= self.rho_grow <= self.rho_reject, "must be in [0, rho_reject]"),
            ("trust_mode", self.trust_mode in ("penalty", "constraint"),
             f"must be 'penalty' or 'constraint', got {self.trust_mode!r}"),
        ]
        for key, ok, msg in checks:
            if not ok:
                raise SettingsError(f"control.{key}", msg)
        ratio = self.dt / self.feedback_dt
        if abs(ratio - round(ratio)) > 1e-9:
            raise SettingsError("control.feedback_dt",
                                f"dt = {self.dt:g} must be a whole multiple of feedback_dt")

    @property
    def substeps(self) -> int:
        """Feedback steps per OCP step."""
        return int(round(self.dt / self.feedback_dt))

    @classmethod
    def from_table(cls, table: Mapping[str, Any] | None = None, **overrides: Any
                   ) -> ControlSettings:
        """Settings from a validated ``[control]`` table; keys this class lacks are ignored.

        Parameters
        ----------
        table : mapping, optional
            The config's ``[control]`` table.
        **overrides
            Values that win over the table.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in dict(table or {}).items() if k in names}
        values.update(overrides)
        for key in ("x_bounds", "y_bounds"):
            if key in values:
                values[key] = tuple(float(v) for v in values[key])
        return cls(**values)
