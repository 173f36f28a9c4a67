"""Settings of the online controller (the ``[control]`` config table)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from softrom.core.schema import Field, Float, FloatList, Int, Str, setting, settings_table

__all__ = ["AXES", "CONTROL_TABLE", "QP_SOLVERS", "ControlSettings", "SettingsError"]

#: The end effector's coordinates a controller can track, in the order of its position.
AXES = ("x", "y", "z")

#: The solvers of the tracking QP (``softrom.runtime.scp.TrackingQP``).
QP_SOLVERS = ("osqp", "daqp", "activeset")


class SettingsError(ValueError):
    """An inconsistent controller setting; ``.key`` names it (``control.<name>``)."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


@dataclass(frozen=True)
class ControlSettings:
    """The controller settings: the ``[control]`` config table, declared once.

    Every field is a config key of ``[control]`` with its default, unit and help (see
    :data:`CONTROL_TABLE`); the defaults are the paper's settings. Times in s, tensions in
    mN, positions in mm.
    """

    horizon: int = setting(Int(5, ge=1, unit="steps", help="OCP horizon T (steps of control.dt)"))
    dt: float = setting(Float(0.05, gt=0, unit="s",
                              help="OCP step; one of discretize.rates"))
    feedback_dt: float = setting(Float(0.01, gt=0, unit="s",
                                       help="feedback and estimator step; the robot's dt"))
    replan_steps: int = setting(Int(2, ge=1, unit="steps", help="OCP steps between two solves"))
    track: tuple[str, ...] = setting(Field(
        "list", ["x", "y"], item="str", choices=AXES, min_length=1,
        help="end-effector coordinates the controllers track, each once, in the order x, y, "
             "z (e.g. [\"x\", \"y\", \"z\"] or [\"y\"])"))
    q_weight: float = setting(Float(100.0, ge=0, unit="1/mm^2",
                                    help="weight on each tracked end-effector coordinate"))
    r_weight: float = setting(Float(1e-5, gt=0, unit="1/mN^2", help="input weight"))
    u_min: float | tuple[float, ...] | None = setting(Float(
        None, optional=True, unit="mN",
        help="lowest input (cable tension mN, cavity pressure kPa; a log's inputs in its "
             "units, which may be signed); default: each input's lowest (0 for cables and "
             "cavities, which it may not undercut; a log's lowest recorded value)"))
    u_max: float | tuple[float, ...] | None = setting(Float(
        None, optional=True, gt=0, unit="mN",
        help="highest input (cable tension mN, cavity pressure kPa); default: each input's "
             "limit (robot.cables[i].max_tension, robot.cavities[j].max_pressure), which it "
             "may not exceed"))
    x_bounds: tuple[float, float] = setting(FloatList([-23.0, 12.0], length=2, unit="mm",
                                                      help="end-effector x range"))
    y_bounds: tuple[float, float] = setting(FloatList([-18.5, 21.5], length=2, unit="mm",
                                                      help="end-effector y range"))
    z_bounds: tuple[float, float] | None = setting(FloatList(
        None, optional=True, length=2, unit="mm",
        help="end-effector z range; unset: z is not bounded. Only the bounds of tracked "
             "coordinates constrain the plan and count in the metrics"))
    settle_time: float = setting(Float(2.0, ge=0, unit="s",
                                       help="time before the controller starts"))
    duration: float = setting(Float(12.0, gt=0, unit="s", help="length of the closed-loop run"))
    startup_time: float = setting(Float(
        0.0, ge=0, unit="s",
        help="tracking time after settle_time left out of the metrics: the approach to a "
             "reference that starts away from the robot (a circle starts on its rim); 0, the "
             "paper's, counts every sample from settle_time"))
    # The paper's y + N(0, 0.1 I) is a covariance: std sqrt(0.1), as its recorded runs show.
    noise_std: float = setting(Float(0.31622776601683794, ge=0, unit="mm, mm/s",
                                     help="measurement noise standard deviation"))
    seed: int = setting(Int(0, ge=0, help="seed of the measurement noise"))
    scp_max_iterations: int = setting(Int(20, ge=1, help="SCP iterations per solve, at most"))
    scp_tolerance: float = setting(Float(1e-3, gt=0, unit="1",
                                         help="SCP stops when the mean scaled state change is "
                                              "below this"))
    trust_region: float = setting(Float(0.5, gt=0, unit="1",
                                        help="initial SCP trust-region radius, in units of the "
                                             "largest |x| over the points"))
    trust_region_min: float = setting(Float(1e-4, gt=0, unit="1",
                                            help="smallest trust-region radius"))
    trust_region_max: float = setting(Float(10.0, gt=0, unit="1",
                                            help="largest trust-region radius"))
    trust_mode: str = setting(Str("penalty", choices=("penalty", "constraint"),
                                  help="GuSTO penalty trust_weight / radius^2 * |dx / scale|^2 "
                                       "in the cost, or hard box rows on the scaled change"))
    trust_weight: float = setting(Float(100.0, gt=0, unit="1",
                                        help="weight of the penalised trust region"))
    acceptance: str = setting(Str("cost", choices=("cost", "accuracy"),
                                  help="accept a step that does not raise the true (PWA "
                                       "rollout) cost, or the GuSTO model-accuracy test"))
    rho_reject: float = setting(Float(0.5, ge=0, unit="1",
                                      help="accuracy test: reject and shrink above this ratio "
                                           "|rollout - linear| / |linear - guess|"))
    rho_grow: float = setting(Float(0.1, ge=0, unit="1",
                                    help="grow the radius below this ratio (accuracy test), or "
                                         "when the actual decrease is >= 1 - rho_grow of the "
                                         "predicted one (cost test)"))
    slack_penalty: float = setting(Float(1e4, gt=0, unit="1/mm",
                                         help="exact penalty per mm of output-constraint "
                                              "violation per OCP knot"))
    scp_time_limit: float = setting(Float(0.08, gt=0, unit="s",
                                          help="wall-time cap of one SCP call; the next plan is "
                                               "due after replan_steps x dt"))
    ssmr_dt: float = setting(Float(0.02, gt=0, unit="s",
                                   help="SSMR controller: OCP step and replanning period; a "
                                        "multiple of feedback_dt"))
    ssmr_horizon: int = setting(Int(10, ge=1, unit="steps",
                                    help="SSMR controller: horizon (steps of ssmr_dt)"))
    ssmr_observer: str = setting(Str("ekf", choices=("ekf", "chart"),
                                     help="SSMR state: an EKF on the SSM fed the measured "
                                          "tip every feedback step, or the chart of the "
                                          "delay window of measurements"))
    ssmr_process_std: float = setting(Float(0.05, gt=0, unit="mm",
                                            help="SSMR EKF: process noise per feedback step "
                                                 "on each reduced coordinate"))
    ssmr_disturbance_std: float = setting(Float(
        0.05, ge=0, unit="mm",
        help="SSMR EKF: random-walk step per feedback step of an offset on each measured tip "
             "coordinate, estimated beside the state and added to the planned output "
             "(offset-free tracking of the model's bias); 0: no offset"))
    hrom_modes: int = setting(Int(
        0, ge=0, unit="modes",
        help="HROM controller: plan and filter on the leading hrom_modes modes of the ecsw "
             "model (its Galerkin projection on them, the same elements and weights); 0: all "
             "of its modes"))
    hrom_jacobian_every: int = setting(Int(
        1, ge=1, unit="steps",
        help="HROM controller: one step Jacobian per this many plan steps (those from a "
             "multiple of it in time share the first's, each with the affine term of its own "
             "step); 1: every plan step its own"))
    hrom_warm_iterations: int = setting(Int(
        0, ge=0,
        help="HROM controller: SCP iterations per call, at most, in the calls after the first "
             "(those warm-started from the shifted plan); 0: control.scp_max_iterations"))
    qp_solver: str = setting(Str("auto", choices=(*QP_SOLVERS, "auto"),
                                 help="solver of the condensed tracking QP of every "
                                      "controller: DAQP (dual active set, dense, "
                                      "warm-started from the last working set, ends on "
                                      "the QP's solution), activeset (softrom's compiled "
                                      "primal active set on the QP without its slacks, "
                                      "started from the SCP's iterate, ends on the QP's "
                                      "solution; trust_mode = \"penalty\" only) or OSQP "
                                      "(ADMM, sparse, stops within qp_eps of it); all "
                                      "solve the same QP. \"auto\": activeset for the QPs "
                                      "with a trust region (TPWL + SCP, HROM + SCP; DAQP "
                                      "with trust_mode = \"constraint\"), OSQP for the "
                                      "others (ROMPC, Koopman, SSMR, ARX), the choice of the "
                                      "side-by-side measurement of docs/method.md"))
    qp_eps: float = setting(Float(1e-4, gt=0, unit="1",
                                  help="OSQP absolute and relative tolerance (DAQP solves "
                                       "to its own feasibility tolerance)"))
    qp_max_iter: int = setting(Int(4000, ge=1, help="QP iterations per solve, at most: "
                                                    "OSQP's ADMM iterations, DAQP's "
                                                    "working-set changes"))
    stale_after: float = setting(Float(0.1, gt=0, unit="s",
                                       help="driving a robot: with no valid measurement for "
                                            "this long, or no new plan this long after one "
                                            "was due, the controller holds the safe inputs "
                                            "(control.on_stale)"))
    on_stale: str = setting(Str("zero", choices=("zero", "hold"),
                                help="driving a robot: the safe inputs, zero (within the "
                                     "input limits) or the last input applied"))
    koopman_process_std: float = setting(Float(
        0.2, gt=0, unit="mm",
        help="Koopman controller on a model fitted on recordings: its state filter's process "
             "noise per model step on the lifted position (the FEM-built model plans from "
             "the measured lift, unfiltered)"))
    koopman_offset_std: float = setting(Float(
        0.02, gt=0, unit="mm",
        help="Koopman controller on a model fitted on recordings: the filter's random-walk "
             "step per model step of the tip offset"))
    arx_process_std: float = setting(Float(
        0.01, gt=0, unit="mm",
        help="ARX controller: its Kalman filter's process noise per feedback step on the "
             "newest observation"))
    arx_offset_std: float = setting(Float(
        0.001, gt=0, unit="mm",
        help="ARX controller: the filter's random-walk step per feedback step of the "
             "output offset"))

    def __post_init__(self) -> None:
        checks = [
            ("horizon", self.horizon >= 1, "must be >= 1"),
            ("replan_steps", 1 <= self.replan_steps < self.horizon,
             f"must be in [1, horizon = {self.horizon}), got {self.replan_steps}"),
            ("dt", self.dt > 0, "must be > 0"),
            ("feedback_dt", 0 < self.feedback_dt <= self.dt, "must be in (0, dt]"),
            ("u_max", self.u_max is None or self.u_min is None
             or bool(np.all(np.asarray(self.u_max) > np.asarray(self.u_min))),
             f"must exceed u_min = {self.u_min}"),
            ("x_bounds", self.x_bounds[0] < self.x_bounds[1], "lower bound must be below upper"),
            ("y_bounds", self.y_bounds[0] < self.y_bounds[1], "lower bound must be below upper"),
            ("z_bounds", self.z_bounds is None or self.z_bounds[0] < self.z_bounds[1],
             "lower bound must be below upper"),
            ("track", len(self.track) >= 1 and all(a in AXES for a in self.track)
             and list(self.track) == sorted(set(self.track), key=AXES.index),
             f"must list some of {', '.join(map(repr, AXES))}, each once and in that order, "
             f"got {list(self.track)}"),
            ("duration", self.duration > self.settle_time + self.startup_time,
             f"must exceed settle_time + startup_time = "
             f"{self.settle_time + self.startup_time:g}"),
            ("trust_region", self.trust_region_min <= self.trust_region <= self.trust_region_max,
             "must lie in [trust_region_min, trust_region_max]"),
            ("rho_grow", 0 <= self.rho_grow <= self.rho_reject, "must be in [0, rho_reject]"),
            ("trust_mode", self.trust_mode in ("penalty", "constraint"),
             f"must be 'penalty' or 'constraint', got {self.trust_mode!r}"),
            ("on_stale", self.on_stale in ("zero", "hold"),
             f"must be 'zero' or 'hold', got {self.on_stale!r}"),
            ("qp_solver", self.qp_solver in (*QP_SOLVERS, "auto"),
             f"must be one of {', '.join(map(repr, (*QP_SOLVERS, 'auto')))}, got "
             f"{self.qp_solver!r}"),
            ("qp_solver", not (self.qp_solver == "activeset" and self.trust_mode == "constraint"),
             "'activeset' takes the trust region as a penalty only, but trust_mode = "
             "'constraint' makes it rows"),
        ]
        for key, ok, msg in checks:
            if not ok:
                raise SettingsError(f"control.{key}", msg)
        ratio = self.dt / self.feedback_dt
        if abs(ratio - round(ratio)) > 1e-9:
            raise SettingsError("control.feedback_dt",
                                f"dt = {self.dt:g} must be a whole multiple of feedback_dt")

    @property
    def axes(self) -> np.ndarray:
        """Indices (0 = x, 1 = y, 2 = z) of the tracked coordinates, shape (k,)."""
        return np.array([AXES.index(a) for a in self.track], dtype=np.intp)

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the tracked coordinates, each shape (k,) (mm).

        An unset ``z_bounds`` is ``(-inf, inf)``: the coordinate is free.
        """
        bounds = {"x": self.x_bounds, "y": self.y_bounds,
                  "z": self.z_bounds if self.z_bounds is not None else (-np.inf, np.inf)}
        lo = np.array([float(bounds[a][0]) for a in self.track])
        hi = np.array([float(bounds[a][1]) for a in self.track])
        return lo, hi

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
        for key in ("x_bounds", "y_bounds", "z_bounds"):
            if values.get(key) is not None:
                values[key] = tuple(float(v) for v in values[key])
        if "track" in values:
            values["track"] = tuple(str(v) for v in values["track"])
        for key in ("u_min", "u_max"):
            if isinstance(values.get(key), list | tuple):
                values[key] = tuple(float(v) for v in values[key])
        return cls(**values)

    def for_robot(self, limits: Sequence[float], keys: Sequence[str] | None = None, *,
                  lower: Sequence[float] | None = None,
                  lower_keys: Sequence[str] | None = None) -> ControlSettings:
        """These settings with ``u_min`` and ``u_max`` resolved against the robot's limits.

        Parameters
        ----------
        limits : sequence of float
            Each input's largest admissible value (a cable's ``max_tension``, mN; a cavity's
            ``max_pressure``, kPa).
        keys : sequence of str, optional
            Where each limit comes from, for the message (default
            ``robot.cables[i].max_tension``).
        lower : sequence of float, optional
            Each input's lowest admissible value, for a robot whose inputs are signed (a
            log's lowest recorded inputs); default: 0 for every input (a cable only pulls,
            a cavity's pressure is not negative).
        lower_keys : sequence of str, optional
            Where each lower limit comes from, for the message.

        Returns
        -------
        ControlSettings
            ``u_max`` = ``limits`` and ``u_min`` = ``lower`` (0 by default) when unset;
            unchanged when they are within every limit.

        Raises
        ------
        SettingsError
            ``control.u_max`` above an input's limit or ``control.u_min`` below its lowest
            value (naming that input's key).
        """
        limits = tuple(float(v) for v in limits)
        keys = list(keys) if keys is not None else [f"robot.cables[{i}].max_tension"
                                                    for i in range(len(limits))]
        out = self
        if self.u_max is None:
            out = dataclasses.replace(out, u_max=limits)
        else:
            u_max = np.broadcast_to(np.asarray(self.u_max, dtype=float), (len(limits),))
            for value, limit, key in zip(u_max, limits, keys, strict=True):
                if value > limit:
                    raise SettingsError("control.u_max",
                                        f"{value:g} exceeds {key} = {limit:g}; lower "
                                        f"control.u_max or leave it out (it then defaults to "
                                        f"every input's limit)")
        if lower is None:
            floor = np.zeros(len(limits))
            lower_keys = ["0: cable tensions and cavity pressures are not negative"] * len(limits)
        else:
            floor = np.asarray(lower, dtype=float).reshape(len(limits))
            lower_keys = (list(lower_keys) if lower_keys is not None
                          else [f"input {i}'s lowest value" for i in range(len(limits))])
        if self.u_min is None:
            # One lower bound of 0 for every cable and cavity, as the settings always had.
            u_min = 0.0 if lower is None else tuple(float(v) for v in floor)
            return dataclasses.replace(out, u_min=u_min)
        u_min = np.broadcast_to(np.asarray(self.u_min, dtype=float), (len(limits),))
        for value, limit, key in zip(u_min, floor, lower_keys, strict=True):
            if value < limit:
                raise SettingsError("control.u_min",
                                    f"{value:g} is below {key}" + (
                                        "" if lower is None else f" = {limit:g}")
                                    + "; raise control.u_min or leave it out (it then "
                                      "defaults to every input's lowest value)")
        return out

    @property
    def u_upper(self) -> float | tuple[float, ...]:
        """``u_max``, which must be set (see :meth:`for_robot`)."""
        if self.u_max is None:
            raise SettingsError("control.u_max", "not resolved: call "
                                "ControlSettings.for_robot(limits) with the robot's input "
                                "limits first")
        return self.u_max


#: The ``[control]`` config table, derived from :class:`ControlSettings`.
CONTROL_TABLE = settings_table(ControlSettings)
