"""Build a controller of the registry from a store, after the checks every run needs.

>>> from softrom.runtime.experiment import build_controller, check_reference
>>> ctrl = build_controller("tpwl", "artifacts", "diamond", settings, reference)

The controllers are those of :data:`softrom.runtime.controllers.CONTROLLERS`. The plant is
passed in (the runtime does not import the FEM): build it with
``FEMPlant(FEM(robot), robot.measured_nodes, robot.end_effector, noise_std, seed)``.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from softrom.runtime.controller import Controller
from softrom.runtime.controllers import CONTROLLERS, end_effector_rows
from softrom.runtime.model import ReducedModel
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import Reference, TaskError

__all__ = ["CONTROLLERS", "ModelMismatch", "build_controller", "check_box", "check_data_range",
           "check_reachable", "check_reference", "check_robot", "end_effector_rows"]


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


def check_reference(reference: Reference, settings: ControlSettings,
                    model: ReducedModel | None = None) -> list[str]:
    """Check a reference against the horizon, the tracked coordinates, the constraint box and
    the model's workspace.

    Parameters
    ----------
    reference : Reference
    settings : ControlSettings
    model : ReducedModel, optional
        A PWA model of more than one point: its linearisation points span the workspace.

    Returns
    -------
    list of str
        The warnings (also emitted as :class:`UserWarning`): the reference ends before the
        run; it leaves the constraint box (:func:`check_box`); the target, clipped to the
        box, leaves the range of end-effector positions the model's linearisation points
        cover by more than 10 % of that range.

    Raises
    ------
    TaskError
        The reference is shorter than one OCP horizon, or its columns are not the tracked
        coordinates.
    """
    workspace = None
    if model is not None and model.n_points > 1:
        p = model.output(model.points)[:, 3:6]
        workspace = np.stack([p.min(axis=0), p.max(axis=0)])
    out = _reference_warnings(reference, settings, workspace)
    for msg in out:
        warnings.warn(msg, UserWarning, stacklevel=2)
    return out


def _reference_warnings(reference: Reference, s: ControlSettings,
                        workspace: np.ndarray | None) -> list[str]:
    """:func:`check_reference`'s errors raised and warnings returned (not emitted);
    ``workspace`` (2, 3) in mm, or None."""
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
    box = _box_warning(reference, s)
    if box:
        out.append(box)
    if workspace is not None:
        msg = _outside(reference, s, workspace, "the workspace the model was built on",
                       "expect the robot to stop short of it")
        if msg:
            out.append(msg)
    return out


def _box_warning(reference: Reference, s: ControlSettings) -> str | None:
    """The warning for a target beyond the constraint box by more than 10 % of its size (a
    target on the box's edge, as the paper's figure-8, makes the constraint active, which is
    the point): the coordinate it leaves the box in by the most, from when, by how much."""
    lo, hi = s.box
    t = _window(s)
    target = reference(t)
    with np.errstate(invalid="ignore"):      # an unset bound is infinite
        excess = np.maximum(np.maximum(lo - target, target - hi), 0.0)
        far = excess > 0.1 * (hi - lo)
    if not np.any(far):
        return None
    k, i = np.unravel_index(int(np.argmax(np.where(far, excess, 0.0))), excess.shape)
    first = int(np.argmax(far[:, i]))
    coord = s.track[i]
    return (f"task {reference.name}: from t = {t[first]:.2f} s the target leaves the "
            f"constraint box in {coord}, by up to {excess[k, i]:.1f} mm ({coord} = "
            f"{target[k, i]:.1f} mm; control.{coord}_bounds = [{lo[i]:g}, {hi[i]:g}] mm); the "
            f"plan trades tracking against the box's penalty (control.slack_penalty), so "
            f"expect the robot outside the box there")


def check_box(reference: Reference, settings: ControlSettings) -> list[str]:
    """Warn when the target leaves the constraint box in a tracked coordinate by more than
    10 % of the box's size there.

    The box is soft (an exact penalty, ``control.slack_penalty``), so a target outside it
    pulls the robot out of it. Checked over the samples the metrics use.

    Returns
    -------
    list of str
        One line (also emitted as :class:`UserWarning`) naming the task, the coordinate the
        target leaves the box in by the most, the time it first does, by how much, and the
        box; empty if the target stays inside.
    """
    msg = _box_warning(reference, settings)
    out = [msg] if msg else []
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




def build_controller(kind: str, store: Any, ref: Any, settings: ControlSettings,
                     reference: Reference, plant_digest: str | None = None) -> Controller:
    """Controller ``kind`` of :data:`~softrom.runtime.controllers.CONTROLLERS` from the
    artifacts of ``ref``.

    Loads its model, refuses a model of another robot (:func:`check_robot`), a reference
    it cannot follow (:func:`check_reachable`, :func:`check_reference`), warns about a
    target beyond the constraint box, the model's workspace or data, then makes it.

    Parameters
    ----------
    kind : str
        A registered controller (``"tpwl"``, ``"rompc"``, ``"koopman"``, ``"ssmr"`` ...).
    store : Store or path
    ref : str or mapping
        Ref name, artifact key, or the ``{stage: key}`` mapping of the model's artifacts.
    settings : ControlSettings
    reference : Reference
    plant_digest : str, optional
        The plant robot's digest; a model of another robot raises :class:`ModelMismatch`.

    Raises
    ------
    ValueError
        ``kind`` is not registered.
    TaskError
        The reference cannot be run: shorter than the horizon, or it moves in more tracked
        coordinates than the model has inputs.
    """
    if kind not in CONTROLLERS:
        raise ValueError(f"unknown controller {kind!r}; known: {', '.join(CONTROLLERS)}")
    spec = CONTROLLERS[kind]
    loaded = spec.load(store, ref, settings)
    s = loaded.settings
    check_robot(loaded.robot_digest, plant_digest, loaded.what)
    check_reachable(reference, s, loaded.n_inputs)
    out = _reference_warnings(reference, s, loaded.workspace)
    if loaded.data_range is not None:
        msg = _outside(reference, s, loaded.data_range, loaded.data_what,
                       "the model extrapolates there")
        if msg:
            out.append(msg)
    for msg in out:
        warnings.warn(msg, UserWarning, stacklevel=2)
    return spec.make(loaded, reference)
