"""The controllers the runtime knows: one registry every consumer derives its lists from.

Each controller is one :class:`ControllerSpec` in :data:`CONTROLLERS`: its kind (the name
``softrom control --controller`` takes), its label and colour (tables and plots), the stages
its model is made of, how that model is loaded from a store and how the controller is made
from it. :func:`softrom.runtime.experiment.build_controller` runs the checks every controller
shares (robot, inputs, reference, data range) between the two. The registry's order is the
comparison's (the paper's Table I: ROMPC, Koopman, TPWL + SCP; then SSMR, the nonlinear MPC
on the hyper-reduced model (HROM), then ARX).

A new controller is a module with its class (a :class:`~softrom.runtime.controller.Controller`,
usually a :class:`~softrom.runtime.controller.ControllerBase`) and one :func:`register` call;
a controller on an existing model reuses that model's ``load``::

    register(ControllerSpec("zero", "zero input", "tab:brown", CONTROLLERS["tpwl"].model_stages,
                            CONTROLLERS["tpwl"].load, lambda m, ref: Zero(m.settings, ref,
                                                                           m.n_inputs)))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from softrom.runtime.arx import ARXController, load_arx
from softrom.runtime.controller import (
    Controller,
    KoopmanController,
    rompc_controller,
    tpwl_controller,
)
from softrom.runtime.hrom import load_hrom
from softrom.runtime.hrom_mpc import HROMPlanModel, hrom_controller
from softrom.runtime.loader import (
    LoadError,
    load,
    load_basis_metadata,
    load_koopman,
    load_linear,
    load_ssm,
    resolve_ref,
)
from softrom.runtime.settings import ControlSettings
from softrom.runtime.ssmr import SSMRController
from softrom.runtime.tasks import Reference

__all__ = ["BOX_COLOUR", "CONTROLLERS", "ControllerSpec", "LoadedModel", "Registry",
           "end_effector_rows", "register"]

#: The constraint box's colour in the plots; no controller may have it.
BOX_COLOUR = "0.35"


@dataclass(frozen=True)
class LoadedModel:
    """A controller's model as loaded from a store, with what the checks before a run need.

    Attributes
    ----------
    model : object
        The model (``ReducedModel``, ``KoopmanModel``, ``SSMModel`` ...).
    what : str
        Names the model in messages (e.g. ``"the Koopman model"``).
    n_inputs : int
        m.
    settings : ControlSettings
        The settings the controller runs with (the Koopman model's: its OCP step).
    robot_digest : str or None
        The robot the model was built for (``None``: unknown, not checked).
    workspace : ndarray, shape (2, 3), optional
        Lowest and highest end-effector x, y, z of the model's linearisation points (mm):
        a target beyond it is warned about (the robot stops short of it).
    data_range : ndarray, shape (2, 3), optional
        The same of the data the model was fitted on (mm): beyond it the model extrapolates.
    data_what : str
        Names that data in the warning.
    parts : mapping
        What else the controller is made of (``observer_gain``, ``end_effector_rows``,
        ``ee_equilibrium``, ``n_measured``: the points the measurement holds).
    positions_only : bool
        The controller is fed the measured positions alone (3 ``n_measured``, mm, as a
        robot's motion capture gives them; the velocities it estimates), not the simulated
        plant's [v; q]: ``make`` must honour it (see ``measured_rows``).
    """

    model: Any
    what: str
    n_inputs: int
    settings: ControlSettings
    robot_digest: str | None = None
    workspace: np.ndarray | None = None
    data_range: np.ndarray | None = None
    data_what: str = ""
    parts: Mapping[str, Any] = field(default_factory=dict)
    positions_only: bool = False

    def measured_rows(self, rows: np.ndarray) -> np.ndarray:
        """``rows`` of the plant's measurement [v (3k); q (3k)] as rows of the measurement
        the controller is fed: themselves, or, positions only, the same rows of q (3k)."""
        rows = np.asarray(rows, dtype=np.intp)
        if not self.positions_only:
            return rows
        k = int(self.parts.get("n_measured", 1))
        if np.any(rows < 3 * k):
            raise ValueError(f"{self.what}: rows {rows.tolist()} of the measurement are "
                             f"velocities, which a robot's positions do not hold")
        return rows - 3 * k

    @property
    def position_rows(self) -> np.ndarray | None:
        """Rows of y = C_y x + y_ref the measurement holds: ``None`` (all of [v; q]), or
        the positions alone."""
        if not self.positions_only:
            return None
        k = int(self.parts.get("n_measured", 1))
        return np.arange(3 * k, 6 * k)


@dataclass(frozen=True)
class ControllerSpec:
    """One controller of the registry.

    Attributes
    ----------
    kind : str
        Its name (``--controller``, stored runs, refs).
    label : str
        Its name in tables and legends.
    colour : str
        Its matplotlib colour; distinct from every other controller's and from
        :data:`BOX_COLOUR`.
    model_stages : tuple of str
        The stages its model is made of (``pod`` first, when it has a basis).
    load : callable (store, ref, settings) -> LoadedModel
        ``ref``: a ref name, an artifact key or the ``{stage: key}`` mapping of the model.
    make : callable (LoadedModel, Reference) -> Controller
    """

    kind: str
    label: str
    colour: str
    model_stages: tuple[str, ...]
    load: Callable[[Any, Any, ControlSettings], LoadedModel]
    make: Callable[[LoadedModel, Reference], Controller]


class Registry(Mapping[str, ControllerSpec]):
    """The registered controllers by kind, in the order they were registered."""

    def __init__(self) -> None:
        self._specs: dict[str, ControllerSpec] = {}

    def __getitem__(self, kind: str) -> ControllerSpec:
        try:
            return self._specs[kind]
        except KeyError:
            raise KeyError(f"unknown controller {kind!r}; known: {', '.join(self)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._specs)

    def __len__(self) -> int:
        return len(self._specs)

    def register(self, spec: ControllerSpec) -> ControllerSpec:
        """Add ``spec``; its kind and colour must be new (and its colour not the box's)."""
        if spec.kind in self._specs:
            raise ValueError(f"controller {spec.kind!r} is registered already")
        taken = {s.colour: s.kind for s in self._specs.values()}
        if spec.colour == BOX_COLOUR or spec.colour in taken:
            owner = taken.get(spec.colour, "the constraint box")
            raise ValueError(f"controller {spec.kind!r}: colour {spec.colour!r} is "
                             f"{owner}'s; give it a colour of its own")
        self._specs[spec.kind] = spec
        return spec

    def unregister(self, kind: str) -> ControllerSpec:
        """Remove and return controller ``kind``."""
        spec = self[kind]
        del self._specs[kind]
        return spec


#: Every controller the runtime can build, in the comparison's order.
CONTROLLERS = Registry()
register = CONTROLLERS.register


def end_effector_rows(metadata: Mapping[str, Any], n_measured: int) -> np.ndarray:
    """Rows of y = [v (3k); q (3k)] holding the end effector's position."""
    nodes = [int(n) for n in np.atleast_1d(metadata.get("measured_nodes", []))]
    ee = int(metadata.get("end_effector", nodes[0] if nodes else 0))
    if ee not in nodes:
        raise ValueError(f"end effector {ee} is not among the measured nodes {nodes}")
    e = nodes.index(ee)
    return 3 * n_measured + 3 * e + np.arange(3)


def _from_log(store: Any, ref: Any) -> bool:
    """A model fitted on a measured log: its artifacts (a ref's, by name or mapping) include
    no POD basis."""
    return "pod" not in resolve_ref(store, ref)


def _measurement(store: Any, ref: Any) -> tuple[np.ndarray, int]:
    """Rows of the measurement [v (3k); q (3k)] holding the tip, and k.

    From the basis's measured nodes; for a model fitted on a log (no basis) the tip alone,
    y = [v (3); p (3)] as :class:`SSMPlant` gives.
    """
    if _from_log(store, ref):
        return np.arange(3, 6), 1
    basis = load_basis_metadata(store, ref)
    k = len(np.atleast_1d(basis.get("measured_nodes", [])))
    return end_effector_rows(basis, k), k


def _load_tpwl(store: Any, ref: Any, settings: ControlSettings) -> LoadedModel:
    model = load(store, ref)
    workspace = None
    if model.n_points > 1:
        p = model.output(model.points)[:, 3:6]
        workspace = np.stack([p.min(axis=0), p.max(axis=0)])
    return LoadedModel(model, f"model pod/{model.provenance.get('pod', '?')[:12]}",
                       model.n_inputs, settings, model.metadata.get("robot_digest"),
                       workspace=workspace, parts={"n_measured": model.C_y.shape[0] // 6})


def _load_rompc(store: Any, ref: Any, settings: ControlSettings) -> LoadedModel:
    model, L = load_linear(store, ref)
    return LoadedModel(model, "the linear model", model.n_inputs, settings,
                       model.metadata.get("robot_digest"),
                       parts={"observer_gain": L, "n_measured": model.C_y.shape[0] // 6})


def _load_koopman(store: Any, ref: Any, settings: ControlSettings) -> LoadedModel:
    koop = load_koopman(store, ref)
    rows, k = _measurement(store, ref)
    if abs(koop.dt - settings.dt) > 1e-12:
        settings = dataclasses.replace(settings, dt=koop.dt)
    # Its inputs are scaled to [-1, 1] over the training data.
    centre, half = koop.scale_center[:3], koop.scale_half_range[:3]
    # A model fitted on a robot's recordings plans from a filtered state with a tip offset
    # (its one-step velocity is the noise of two measurements one model step apart); the
    # FEM-built one is the paper's, the measured lift.
    state_filter = ((settings.koopman_process_std, settings.koopman_offset_std)
                    if _from_log(store, ref) else None)
    return LoadedModel(koop, "the Koopman model", koop.n_inputs, settings,
                       koop.metadata["robot_digest"],
                       data_range=np.stack([centre - half, centre + half]),
                       data_what="the Koopman model's data",
                       parts={"end_effector_rows": rows, "n_measured": k,
                              "state_filter": state_filter})


def _load_ssmr(store: Any, ref: Any, settings: ControlSettings) -> LoadedModel:
    ssm, meta = load_ssm(store, ref)
    rows, k = _measurement(store, ref)
    return LoadedModel(ssm, "the SSM model", ssm.B.shape[1], settings, meta.get("robot_digest"),
                       data_range=meta["ee_range"], data_what="the SSM's data",
                       parts={"end_effector_rows": rows, "n_measured": k,
                              "ee_equilibrium": meta["ee_equilibrium"]})


register(ControllerSpec(
    "rompc", "ROMPC", "tab:green", ("pod", "linear"), _load_rompc,
    lambda m, ref: rompc_controller(m.model, m.settings, ref, m.parts["observer_gain"],
                                    m.position_rows)))
register(ControllerSpec(
    "koopman", "Koopman", "tab:orange", ("pod", "koopman"), _load_koopman,
    lambda m, ref: KoopmanController(m.model, m.settings, ref,
                                     m.measured_rows(m.parts["end_effector_rows"]),
                                     m.parts.get("state_filter"))))
register(ControllerSpec(
    "tpwl", "TPWL + SCP", "tab:blue", ("pod", "tpwl", "discretize", "lqr"), _load_tpwl,
    lambda m, ref: tpwl_controller(m.model, m.settings, ref, m.position_rows)))


def _load_arx(store: Any, ref: Any, settings: ControlSettings) -> LoadedModel:
    arx, meta = load_arx(store, ref)
    if abs(meta["dt"] - settings.feedback_dt) > 1e-12:
        raise LoadError(f"arx/{meta['arx'][:12]}: the model steps every {meta['dt']:g} s, "
                        f"control.feedback_dt is {settings.feedback_dt:g} s")
    rows, k = _measurement(store, ref)
    return LoadedModel(arx, "the ARX model", arx.n_inputs, settings, meta["robot_digest"],
                       data_range=meta["tip_range"], data_what="the ARX model's data",
                       parts={"end_effector_rows": rows, "n_measured": k,
                              "tip_index": meta["tip_index"]})


register(ControllerSpec(
    "ssmr", "SSMR", "tab:purple", ("pod", "ssm"), _load_ssmr,
    lambda m, ref: SSMRController(m.model, m.settings, ref,
                                  m.measured_rows(m.parts["end_effector_rows"]),
                                  m.parts["ee_equilibrium"])))


def _load_hrom(store: Any, ref: Any, settings: ControlSettings) -> LoadedModel:
    model, meta = load_hrom(store, ref)
    key = resolve_ref(store, ref).get("ecsw", "?")
    what = f"the hyper-reduced model ecsw/{key[:12]}"
    try:
        plan = HROMPlanModel(model, settings, provenance={"ecsw": key}, metadata=meta)
    except ValueError as exc:
        raise LoadError(f"{what}: {exc}") from None
    return LoadedModel(plan, what, model.n_inputs, settings, meta.get("robot_digest"),
                       parts={"n_measured": plan.C_y.shape[0] // 6})


register(ControllerSpec(
    "hrom", "HROM + SCP", "tab:cyan", ("pod", "simulate", "ecsw"), _load_hrom,
    lambda m, ref: hrom_controller(m.model, m.settings, ref, m.position_rows)))
register(ControllerSpec(
    "arx", "ARX", "tab:red", ("arx",), _load_arx,
    lambda m, ref: ARXController(m.model, m.settings, ref,
                                 m.measured_rows(m.parts["end_effector_rows"]),
                                 m.parts["tip_index"], m.settings.arx_process_std,
                                 m.settings.arx_offset_std)))
