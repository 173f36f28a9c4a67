"""Assemble the three controllers from a store and run them on one plant.

>>> from softrom.runtime.experiment import build_controller, check_reference
>>> ctrl = build_controller("tpwl", "artifacts", "diamond", settings, reference)

The plant is passed in (the runtime does not import the FEM): build it with
``FEMPlant(FEM(robot), robot.measured_nodes, robot.end_effector, noise_std, seed)``.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping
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
           "check_reachable", "check_reference", "check_robot", "end_effector_rows"]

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
    """Check a reference against the horizon, the tracked coordinates and the model's workspace.

    Raises :class:`TaskError` if the reference is shorter than one OCP horizon or its columns
    are not the tracked coordinates; returns (and emits as :class:`UserWarning`) warnings
    when it ends before the run does or when the target, clipped to the constraint box,
    leaves the range of end-effector positions the model's linearisation points cover by
    more than 10 % of that range.
    """
    s = settings
    if tuple(reference.coords) != tuple(s.track):
        raise TaskError(f"task {reference.name}: the reference gives {', '.join(reference.coords)}"
                        f" but control.track = {list(s.track)}; make the task with "
                        f"track = settings.track")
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
        p = model.output(model.points)[:, 3:6]
        msg = _outside(reference, s, np.stack([p.min(axis=0), p.max(axis=0)]),
                       "the workspace the model was built on",
                       "expect the robot to stop short of it")
        if msg:
            out.append(msg)
    for msg in out:
        warnings.warn(msg, UserWarning, stacklevel=2)
    return out


def _window(s: ControlSettings) -> np.ndarray:
    """The feedback samples the metrics use (s)."""
    return np.arange(s.settle_time, s.duration, s.feedback_dt)


def _beyond(reference: Reference, s: ControlSettings, lo: np.ndarray, hi: np.ndarray
            ) -> tuple[float, np.ndarray] | None:
    """(time, target) where the target, clipped to the constraint box, leaves [lo, hi] (the
    tracked coordinates' range, shape (k,) each) by the most, if it leaves it by more than
    10 % of its size; else None."""
    margin = 0.1 * (hi - lo)
    t = _window(s)
    target = np.clip(reference(t), *s.box)
    excess = np.maximum(np.maximum(lo - margin - target, target - hi - margin), 0)
    worst = int(np.argmax(excess.max(axis=1)))
    return (float(t[worst]), target[worst]) if excess[worst].max() > 0 else None


def _outside(reference: Reference, s: ControlSettings, data_range: np.ndarray, what: str,
             consequence: str) -> str | None:
    """The warning for a target beyond ``data_range`` (2, 3) in a tracked coordinate."""
    data_range = np.asarray(data_range, dtype=float)
    if data_range.shape != (2, 3):
        raise ValueError(f"{what}: expected the lowest and highest x, y, z, shape (2, 3), "
                         f"got {data_range.shape}")
    lo, hi = data_range[0, s.axes], data_range[1, s.axes]
    beyond = _beyond(reference, s, lo, hi)
    if beyond is None:
        return None
    t, target = beyond
    point = ", ".join(f"{v:.1f}" for v in target)
    ranges = ", ".join(f"{c} {a:.1f}..{b:.1f}" for c, a, b in zip(s.track, lo, hi, strict=True))
    return (f"task {reference.name}: at t = {t:.2f} s the target ({point}) mm lies outside "
            f"{what} ({ranges} mm); {consequence}")


def check_data_range(reference: Reference, settings: ControlSettings, data_range: np.ndarray,
                     what: str) -> list[str]:
    """Warn when the target leaves the range of the data a model was fitted on.

    Parameters
    ----------
    reference : Reference
    settings : ControlSettings
        ``track`` picks the coordinates compared; the target is clipped to the box first.
    data_range : ndarray, shape (2, 3)
        Lowest and highest end-effector x, y, z in the data (mm).
    what : str
        Names the data in the message.

    Returns
    -------
    list of str
        A warning (also emitted as :class:`UserWarning`) when a tracked coordinate of the
        target leaves the range by more than 10 % of its size: the model extrapolates there.
    """
    msg = _outside(reference, settings, data_range, what, "the model extrapolates there")
    out = [msg] if msg else []
    for msg in out:
        warnings.warn(msg, UserWarning, stacklevel=2)
    return out


def check_reachable(reference: Reference, settings: ControlSettings, n_inputs: int,
                    what: str = "the robot") -> list[str]:
    """Refuse a reference that needs more independent inputs than the robot has.

    At rest each input moves the end effector along one direction, so ``m`` inputs reach an
    (at most) ``m``-dimensional set of positions: a reference that moves in ``k > m``
    tracked coordinates (an x-y figure for a one-cable finger) cannot be followed.

    Parameters
    ----------
    reference : Reference
    settings : ControlSettings
    n_inputs : int
        The robot's (and model's) number of inputs m.
    what : str
        Names the robot or model in the message.

    Returns
    -------
    list of str
        For a constant reference (a set-point) in ``k > m`` coordinates, a warning (also
        emitted as :class:`UserWarning`): only set-points on the reachable set can be held.

    Raises
    ------
    TaskError
        ``k > m`` and the reference moves over the run.
    """
    k = len(settings.track)
    if n_inputs >= k:
        return []
    track = ", ".join(settings.track)
    inputs = f"{n_inputs} input" + ("s" if n_inputs != 1 else "")
    target = reference(_window(settings))
    if bool(np.any(np.ptp(target, axis=0) > 1e-9)):
        raise TaskError(f"task {reference.name}: {what} has {inputs} but control.track = "
                        f"{list(settings.track)} asks it to follow {k} coordinates ({track}) "
                        f"along a moving reference; {inputs} reach at most a "
                        f"{n_inputs}-dimensional set of positions: track at most {n_inputs} "
                        f"(e.g. control.track = {list(settings.track[-n_inputs:])}) or use "
                        f"a robot with more inputs")
    msg = (f"task {reference.name}: {what} has {inputs} for {k} tracked coordinates "
           f"({track}): only set-points on the {n_inputs}-dimensional set its inputs reach "
           f"can be held")
    warnings.warn(msg, UserWarning, stacklevel=2)
    return [msg]


def _koopman_range(koop: Any) -> np.ndarray:
    """The end-effector positions the Koopman model was fitted on, (2, 3) (mm): its inputs
    are scaled to [-1, 1] over the training data."""
    centre, half = koop.scale_center[:3], koop.scale_half_range[:3]
    return np.stack([centre - half, centre + half])


def _from_log(ref: Any) -> bool:
    """A model fitted on a measured log: its artifacts include no POD basis."""
    return isinstance(ref, Mapping) and "pod" not in ref


def _tip_rows(store: Any, ref: Any) -> tuple[np.ndarray, str | None]:
    """Rows of the measurement holding the tip, and the robot digest of the basis.

    From the basis's measured nodes; for a model fitted on a log (no basis) the tip alone,
    y = [v (3); p (3)] as :class:`SSMPlant` gives, and no digest.
    """
    if _from_log(ref):
        return np.arange(3, 6), None
    basis = load_basis_metadata(store, ref)
    k = len(np.atleast_1d(basis.get("measured_nodes", [])))
    return end_effector_rows(basis, k), basis.get("robot_digest")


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

    Raises
    ------
    TaskError
        The reference cannot be run: shorter than the horizon, or it moves in more tracked
        coordinates than the model has inputs (:func:`check_reachable`). A target beyond the
        model's workspace or data is a warning.
    """
    if kind == "tpwl":
        model = load(store, ref)
        check_robot(model.metadata.get("robot_digest"), plant_digest,
                    f"model pod/{model.provenance.get('pod', '?')[:12]}")
        check_reachable(reference, settings, model.n_inputs)
        check_reference(reference, settings, model)
        return tpwl_controller(model, settings, reference)
    if kind == "rompc":
        model, L = load_linear(store, ref)
        check_robot(model.metadata.get("robot_digest"), plant_digest, "the linear model")
        check_reachable(reference, settings, model.n_inputs)
        check_reference(reference, settings)
        return rompc_controller(model, settings, reference, L)
    if kind == "koopman":
        koop = load_koopman(store, ref)
        rows, basis_digest = _tip_rows(store, ref)
        check_robot(koop.metadata.get("robot_digest") or basis_digest, plant_digest,
                    "the Koopman model")
        check_reachable(reference, settings, koop.n_inputs)
        if abs(koop.dt - settings.dt) > 1e-12:
            settings = dataclasses.replace(settings, dt=koop.dt)
        check_reference(reference, settings)
        check_data_range(reference, settings, _koopman_range(koop), "the Koopman model's data")
        return KoopmanController(koop, settings, reference, rows)
    if kind == "ssmr":
        ssm, meta = load_ssm(store, ref)
        check_robot(meta.get("robot_digest"), plant_digest, "the SSM model")
        check_reachable(reference, settings, ssm.B.shape[1])
        check_reference(reference, settings)
        check_data_range(reference, settings, meta["ee_range"], "the SSM's data")
        return SSMRController(ssm, settings, reference, _tip_rows(store, ref)[0],
                              meta["ee_equilibrium"])
    raise ValueError(f"unknown controller {kind!r}; known: {', '.join(CONTROLLERS)}")

