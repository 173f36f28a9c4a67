"""Assemble the three controllers from a store and run them on one plant.

>>> from softrom.runtime.experiment import build_controller, check_reference
>>> ctrl = build_controller("tpwl", "artifacts", "diamond", settings, reference)

The plant is passed in (the runtime does not import the FEM): build it with
``FEMPlant(FEM(robot), robot.measured_nodes, robot.end_effector, noise_std, seed)``.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import numpy as np
from softrom.runtime.controller import (
    KoopmanController,
    MPCController,
    rompc_controller,
    tpwl_controller,
)
from softrom.runtime.loader import (
    load,
    load_basis_metadata,
    load_koopman,
    load_linear,
    load_ssm,
)
from softrom.runtime.model import ReducedModel
from softrom.runtime.settings import ControlSettings
from softrom.runtime.ssmr import SSMRController
from softrom.runtime.tasks import Reference, TaskError

__all__ = ["CONTROLLERS", "ModelMismatch", "build_controller", "check_data_range",
           "check_reference", "check_robot", "end_effector_rows"]

#: The controllers of the comparison: the paper's Table I order, then SSMR.
CONTROLLERS = ("rompc", "koopman", "tpwl", "ssmr")


class ModelMismatch(ValueError):
    """The model was built for another robot than the plant's."""


def check_robot(model_digest: str | None, plant_digest: str | None, what: str) -> None:
    """Refuse a model whose ``robot_digest`` differs from the plant's robot.

    Parameters
    ----------
    model_digest, plant_digest : str or None
        ``None`` (unknown) skips the check.
    what : str
        Names the model in the message (e.g. ``"pod/5552e5b9c431"``).
    """
    if model_digest and plant_digest and model_digest != plant_digest:
        raise ModelMismatch(f"{what} was built for robot {model_digest[:12]}…, but the plant is "
                            f"robot {plant_digest[:12]}… (another mesh, material or cables); "
                            f"rebuild the model with `softrom run` for this config")


def end_effector_rows(metadata: dict[str, Any], n_measured: int) -> np.ndarray:
    """Rows of y = [v (3k); q (3k)] holding the end effector's position."""
    nodes = [int(n) for n in np.atleast_1d(metadata.get("measured_nodes", []))]
    ee = int(metadata.get("end_effector", nodes[0] if nodes else 0))
    if ee not in nodes:
        raise ValueError(f"end effector {ee} is not among the measured nodes {nodes}")
    e = nodes.index(ee)
    return 3 * n_measured + 3 * e + np.arange(3)


def check_reference(reference: Reference, settings: ControlSettings,
                    model: ReducedModel | None = None) -> list[str]:
    """Check a reference against the horizon and the model's workspace.

    Raises :class:`TaskError` if the reference is shorter than one OCP horizon; returns
    (and emits as :class:`UserWarning`) warnings when it ends before the run does or when
    the target, clipped to the constraint box, leaves the range of end-effector positions
    the model's linearisation points cover by more than 10 % of that range.
    """
    s = settings
    span = reference.end - float(reference.t[0])
    out: list[str] = []
    if span < s.horizon * s.dt - 1e-9:
        raise TaskError(f"task {reference.name}: the reference lasts {span:g} s, shorter than "
                        f"the OCP horizon control.horizon × control.dt = {s.horizon * s.dt:g} s")
    # The metrics use samples up to duration - feedback_dt: a reference reaching that far
    # covers the run (the paper's figure-8 ends exactly there).
    if reference.end < s.duration - s.feedback_dt - 1e-9:
        out.append(f"task {reference.name}: the reference ends at t = {reference.end:g} s, "
                   f"before the run (control.duration = {s.duration:g} s); its last point "
                   f"is held")
    if model is not None and model.n_points > 1:
        xy = model.output(model.points)[:, 3:5]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        beyond = _beyond(reference, s, lo, hi)
        if beyond is not None:
            t, (x, y) = beyond
            out.append(
                f"task {reference.name}: at t = {t:.2f} s the target ({x:.1f}, {y:.1f}) mm "
                f"lies outside the workspace the model was built on (x {lo[0]:.1f}..{hi[0]:.1f}"
                f", y {lo[1]:.1f}..{hi[1]:.1f} mm); expect the robot to stop short of it")
    for msg in out:
        warnings.warn(msg, UserWarning, stacklevel=2)
    return out


def _beyond(reference: Reference, s: ControlSettings, lo: np.ndarray, hi: np.ndarray
            ) -> tuple[float, np.ndarray] | None:
    """(time, target) where the target, clipped to the constraint box, leaves [lo, hi] by the
    most, if it leaves it by more than 10 % of its size; else None."""
    margin = 0.1 * (hi - lo)
    t = np.arange(s.settle_time, s.duration, s.feedback_dt)
    target = np.clip(reference(t), [s.x_bounds[0], s.y_bounds[0]],
                     [s.x_bounds[1], s.y_bounds[1]])
    excess = np.maximum(np.maximum(lo - margin - target, target - hi - margin), 0)
    worst = int(np.argmax(excess.max(axis=1)))
    return (float(t[worst]), target[worst]) if excess[worst].max() > 0 else None


def check_data_range(reference: Reference, settings: ControlSettings, xy_range: np.ndarray,
                     what: str) -> list[str]:
    """Warn when the target, clipped to the constraint box, leaves ``xy_range`` (2, 2)
    ([[x_lo, y_lo], [x_hi, y_hi]], mm) by more than 10 % of its size: a model fitted on data
    extrapolates there (returns the warnings, also emitted as :class:`UserWarning`)."""
    lo, hi = np.asarray(xy_range[0], float), np.asarray(xy_range[1], float)
    beyond = _beyond(reference, settings, lo, hi)
    out = []
    if beyond is not None:
        t, (x, y) = beyond
        out.append(f"task {reference.name}: at t = {t:.2f} s the target ({x:.1f}, {y:.1f}) mm "
                   f"lies outside {what} (x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}.."
                   f"{hi[1]:.1f} mm); the model extrapolates there")
    for msg in out:
        warnings.warn(msg, UserWarning, stacklevel=2)
    return out


def build_controller(kind: str, store: Any, ref: Any, settings: ControlSettings,
                     reference: Reference, plant_digest: str | None = None
                     ) -> MPCController | KoopmanController:
    """One of the controllers from the artifacts of ``ref``.

    Parameters
    ----------
    kind : {"tpwl", "rompc", "koopman", "ssmr"}
    store : Store or path
    ref : str or mapping
        Ref name, artifact key, or the ``{stage: key}`` mapping of the model's artifacts.
    settings : ControlSettings
    reference : Reference
    plant_digest : str, optional
        The plant robot's digest; a model of another robot raises :class:`ModelMismatch`.
    """
    if kind == "tpwl":
        model = load(store, ref)
        check_robot(model.metadata.get("robot_digest"), plant_digest,
                    f"model pod/{model.provenance.get('pod', '?')[:12]}")
        check_reference(reference, settings, model)
        return tpwl_controller(model, settings, reference)
    if kind == "rompc":
        model, L = load_linear(store, ref)
        check_robot(model.metadata.get("robot_digest"), plant_digest, "the linear model")
        return rompc_controller(model, settings, reference, L)
    if kind == "koopman":
        koop = load_koopman(store, ref)
        # The measurement layout comes from the basis metadata (same robot, same nodes).
        meta = load_basis_metadata(store, ref)
        check_robot(meta.get("robot_digest"), plant_digest, "the Koopman model")
        k = len(np.atleast_1d(meta.get("measured_nodes", [])))
        rows = end_effector_rows(meta, k)
        if abs(koop.dt - settings.dt) > 1e-12:
            settings = dataclasses.replace(settings, dt=koop.dt)
        return KoopmanController(koop, settings, reference, rows)
    if kind == "ssmr":
        ssm, meta = load_ssm(store, ref)
        check_robot(meta.get("robot_digest"), plant_digest, "the SSM model")
        check_data_range(reference, settings, meta["ee_range"][:, :2], "the SSM's data")
        basis = load_basis_metadata(store, ref)
        k = len(np.atleast_1d(basis.get("measured_nodes", [])))
        return SSMRController(ssm, settings, reference, end_effector_rows(basis, k),
                              meta["ee_equilibrium"])
    raise ValueError(f"unknown controller {kind!r}; known: {', '.join(CONTROLLERS)}")

