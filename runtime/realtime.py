"""Drive a robot: one controller object for every model, fed measured positions.

:func:`controller_for` makes a :class:`RobotController` of any registered controller kind
(:data:`~softrom.runtime.controllers.CONTROLLERS`) from a store, for a model built from a
mesh or fitted on a log. ``step(t, y)`` takes the measured positions of the measured nodes
(or, for a model fitted on a log, the tip), in mm, on the user's own clock; it estimates the
velocities itself and returns the inputs to apply, always finite and within their limits.

Faults never move the robot somewhere unsafe: a measurement that is not finite or has the
wrong shape is rejected (status ``"error"``) and the estimate propagates without it; with no
valid measurement for ``control.stale_after`` seconds, or no plan in force for that long
beyond its replanning period, the controller is ``"held"`` at :meth:`RobotController.safe_inputs`
(``control.on_stale``). An exception of the planner leaves the previous plan in force.

In real-time mode (``realtime=True``) the OCP runs in a worker process
(:class:`~softrom.runtime.planner.Planner`, which builds its own copy of the controller from
the store), asked for the plans the synchronous mode asks for (the first from the estimate,
the next ones from the state the plan in force predicts, which the feedback gain keeps the
robot near); ``step`` only estimates and applies the newest finished plan (indexed by the
time since that plan's start) with its gain, so it returns in bounded time whatever a plan
costs, and never waits for the interpreter a plan holds. The synchronous mode plans inside
``step``, as the simulated closed loop does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import time
import tomllib
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from softrom.core.schema import SchemaError, validate_table
from softrom.runtime.controller import Controller, Plan
from softrom.runtime.controllers import CONTROLLERS
from softrom.runtime.experiment import (
    check_data_range,
    check_reachable,
    check_reference,
    check_robot,
)
from softrom.runtime.model import ReducedModel
from softrom.runtime.planner import Planner, timed_plan
from softrom.runtime.settings import CONTROL_TABLE, ControlSettings, SettingsError
from softrom.runtime.tasks import TASK_TABLE, Reference, make_task
from softrom.store import Store

__all__ = ["PARTS", "ControllerStats", "RobotController", "RobotSetup", "controller_for",
           "robot_settings"]


@dataclass
class ControllerStats:
    """What a :class:`RobotController` did since :meth:`~RobotController.reset`.

    Attributes
    ----------
    calls : int
        ``step`` calls.
    solve_s : list of float
        Wall time of every plan made, failed ones included (s).
    step_s : list of float
        Wall time of every ``step`` (s).
    fallbacks : int
        Plans that failed (no QP solved, or the planner raised): the previous plan stayed.
    deadline_misses : int
        ``step`` calls that took longer than the feedback period.
    rejected : int
        Measurements rejected (not finite, wrong shape).
    replans : int
        Plans put in force.
    held : int
        Steps that returned the safe inputs.
    """

    calls: int = 0
    solve_s: list[float] = field(default_factory=list)
    step_s: list[float] = field(default_factory=list)
    fallbacks: int = 0
    deadline_misses: int = 0
    rejected: int = 0
    replans: int = 0
    held: int = 0


#: What a controller must have to be planned beside its feedback.
PARTS = ("observe", "request", "make_plan", "adopt", "apply", "applied")


class _WholeCall:
    """A controller that does not split its call (only ``__call__(t, y) -> u``), driven
    whole: it plans inside its call, so synchronously only; a rejected measurement is
    replaced by the last valid one."""

    def __init__(self, controller: Controller) -> None:
        self.inner = controller
        self.m = controller.m
        self._t, self._y = 0.0, None

    @property
    def plan(self) -> Plan | None:
        return self.inner.plans[-1] if self.inner.plans else None

    def reset(self) -> None:
        self.inner.reset()
        self._y = None

    def observe(self, t: float, y: np.ndarray | None) -> None:
        self._t = t
        if y is not None:
            self._y = y

    def request(self, t: float) -> None:
        return None

    def apply(self, t: float) -> np.ndarray:
        if self._y is None:
            raise RuntimeError("no valid measurement yet")
        return self.inner(t, self._y)

    def applied(self, u: np.ndarray) -> None:
        pass


class RobotController:
    """A controller driving a robot: measured positions in, inputs within limits out.

    Made by :func:`controller_for`. ``t`` is the user's clock, 0 at :meth:`reset` (no
    settle time is imposed); call :meth:`step` every ``dt`` seconds.

    Parameters
    ----------
    controller : Controller
        A controller of the registry, made for measured positions. One with the parts of
        :data:`PARTS` (``observe``, ``request``, ``make_plan``, ``adopt``, ``apply``,
        ``applied``) is planned beside its feedback in real-time mode; one with only
        ``__call__`` is called whole, synchronously.
    kind : str
    inputs : tuple of str
        Input names, in config order.
    settings : ControlSettings
        With ``u_max`` resolved and ``settle_time`` 0.
    n_measured : int
        Points expected in ``y``.
    planner : callable() -> Controller, optional
        Real-time mode: a picklable recipe that builds, in the worker process, a copy of
        ``controller`` (the plans are made by its ``make_plan``). ``None``: plan inside
        ``step``.

    Attributes
    ----------
    kind, inputs, n_measured, settings
    u_min, u_max : ndarray, shape (m,)
        The inputs' limits, in the inputs' units (mN, kPa).
    dt : float
        Feedback period (s).
    status : str
        Of the last step: ``"ok"``, ``"held"`` (safe inputs) or ``"error"`` (measurement
        rejected, or the planner failed).
    message : str
        Why, when ``status`` is not ``"ok"``.
    stats : ControllerStats
    """

    def __init__(self, controller: Controller, kind: str, inputs: tuple[str, ...],
                 settings: ControlSettings, n_measured: int,
                 planner: Callable[[], Any] | None = None) -> None:
        whole = not all(hasattr(controller, part) for part in PARTS)
        if whole and planner is not None:
            raise ValueError(f"controller {kind!r} plans inside its call (it has no "
                             f"{', '.join(p for p in PARTS if not hasattr(controller, p))}):"
                             f" it cannot plan beside the feedback; use realtime=False")
        self.controller = _WholeCall(controller) if whole else controller
        self._whole = whole
        self.kind = kind
        self.inputs = tuple(inputs)
        self.settings = settings
        m = controller.m
        if len(self.inputs) != m:
            raise ValueError(f"{kind}: the model has {m} inputs but {len(self.inputs)} input "
                             f"names were given ({', '.join(self.inputs)})")
        self.u_min = np.broadcast_to(np.asarray(settings.u_min, float), (m,)).copy()
        self.u_max = np.broadcast_to(np.asarray(settings.u_upper, float), (m,)).copy()
        self.n_measured = int(n_measured)
        self.dt = float(settings.feedback_dt)
        self.realtime = planner is not None
        # A plan is due every period; the one in force may be that much older, and no more
        # than stale_after beyond it.
        self._period = _replan_period(controller, settings)
        self._planner = Planner(planner) if planner is not None else None
        self.reset()

    # -------------------------------------------------------------- the user's interface
    def reset(self) -> None:
        """Start over: no estimate, no plan, statistics cleared; ``t = 0`` is now."""
        if self._planner is not None:
            self._planner.forget()
        self.controller.reset()
        self.stats = ControllerStats()
        self.status, self.message = "ok", ""
        self._t, self._failure = 0.0, ""
        self._last_valid = 0.0
        self._u = self._clip(np.zeros(self.controller.m))

    @property
    def plan(self) -> Plan | None:
        """The plan in force (``None`` before the first): ``times`` (s), ``U`` (inputs),
        ``position`` (the predicted tracked tip coordinates, mm)."""
        return self.controller.plan

    def plan_age(self, t: float) -> float:
        """Seconds from the start of the plan in force to ``t`` (``inf`` without one)."""
        plan = self.controller.plan
        return float("inf") if plan is None else float(t - plan.t0)

    def safe_inputs(self) -> np.ndarray:
        """The inputs to hold when the controller cannot be trusted (``control.on_stale``):
        zero (within the limits) or the last input applied."""
        if self.settings.on_stale == "hold":
            return self._u.copy()
        return self._clip(np.zeros(self.controller.m))

    def step(self, t: float, y: Any) -> np.ndarray:
        """The inputs (m,) to apply over [t, t + dt], given the positions ``y`` at ``t``:
        :meth:`answer`, then :meth:`prepare`.

        Parameters
        ----------
        t : float
            Time since :meth:`reset` (s).
        y : array_like, shape (n_measured, 3) or (3 n_measured,)
            Measured positions (mm), in the order of the measured nodes (or markers).

        Returns
        -------
        ndarray, shape (m,)
            Always finite and within ``[u_min, u_max]``.
        """
        u = self.answer(t, y)
        self.prepare()
        return u

    def answer(self, t: float, y: Any) -> np.ndarray:
        """The part of :meth:`step` the robot waits for: estimate, put finished plans in
        force (synchronously: make the plan due at ``t``), apply the plan in force with its
        gain. :meth:`prepare` must follow before the next ``answer``; a server calls it once
        the inputs are sent. Same parameters and result as :meth:`step`; ``stats.step_s``
        and the deadline misses count this part."""
        start = time.perf_counter()
        self.stats.calls += 1
        t = float(t)
        self._t = t
        status, message = "ok", ""
        y_flat, problem = self._parse(y)
        if problem:
            self.stats.rejected += 1
            status, message = "error", problem
        else:
            self._last_valid = t
        ctrl = self.controller
        try:
            ctrl.observe(t, y_flat)
            if self._planner is None:
                failure = self._plan(t)
            else:
                self.poll()
                failure, self._failure = self._failure, ""
        except Exception as exc:
            failure = f"{type(exc).__name__}: {exc}"
        if failure:
            status, message = "error", failure
        if status == "ok" and self._planner is not None and not self._planner.alive:
            status, message = "error", "the planner process stopped"
        held = self._held(t)
        if held:
            u = self.safe_inputs()
            status, message = "held", held + (f"; {message}" if message else "")
        else:
            try:
                u = ctrl.apply(t)
            except Exception as exc:
                u = self.safe_inputs()
                status, message = "error", f"{type(exc).__name__}: {exc}"
            if not np.all(np.isfinite(u)):
                u = self.safe_inputs()
                status, message = "error", "the controller gave a non-finite input"
        u = self._clip(u)
        self._u = u
        self.status, self.message = status, message
        if status == "held":
            self.stats.held += 1
        elapsed = time.perf_counter() - start
        self.stats.step_s.append(elapsed)
        if elapsed > self.dt:
            self.stats.deadline_misses += 1
        return u.copy()

    def rehearse(self, t: float, y: Any) -> None:
        """What :meth:`answer` computes of ``(t, y)`` without changing anything (the
        measurement's checks, the plan's input with the estimate as it stands), the results
        dropped: a server calls it shortly before the robot's next measurement is due, so
        that the answer finds its code and data in the caches and its core awake."""
        _, problem = self._parse(y)
        ctrl = self.controller
        input_at = getattr(ctrl, "input_at", None)
        if problem or input_at is None or getattr(ctrl, "plan", None) is None:
            return
        with contextlib.suppress(Exception):     # the answer itself reports a failure
            input_at(float(t))

    def prepare(self) -> None:
        """What the next step needs and the last answer did not: the controller is told
        the input the robot got, and in real-time mode the plan due at the last answer's
        time is asked of the planner process."""
        ctrl = self.controller
        try:
            if self._planner is not None:
                req = ctrl.request(self._t)
                if req is not None:
                    self._planner.submit(req)
        except Exception as exc:     # reported by the next answer
            self._failure = f"{type(exc).__name__}: {exc}"
        ctrl.applied(self._u)

    @property
    def planner_fd(self) -> int | None:
        """A file descriptor readable when the planner process has finished a plan (real-time
        mode, while the process lives; ``None`` otherwise): an event loop waiting for its
        next measurement calls :meth:`poll` then, so that no plan is unpacked while the
        robot waits."""
        if self._planner is None or not self._planner.alive:
            return None
        return self._planner.fileno()

    def poll(self) -> None:
        """Put the plans the planner process finished in force (never waits; real-time
        mode). A failure is reported by the next :meth:`answer`."""
        if self._planner is not None:
            self._failure = self._put_in_force(self._planner.take()) or self._failure

    def close(self) -> None:
        """Stop the planner worker (real-time mode)."""
        if self._planner is not None:
            self._planner.close()
            self._planner = None

    def __enter__(self) -> RobotController:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        planner = getattr(self, "_planner", None)
        if planner is not None:
            planner.close()

    # -------------------------------------------------------------- the parts of a step
    def _clip(self, u: np.ndarray) -> np.ndarray:
        """``u`` (finite) within ``[u_min, u_max]``."""
        return np.minimum(np.maximum(np.asarray(u, dtype=float), self.u_min), self.u_max)

    def _parse(self, y: Any) -> tuple[np.ndarray | None, str]:
        """The positions flat (3 n_measured,), or None and what is wrong with them."""
        k = self.n_measured
        try:
            arr = np.asarray(y, dtype=float)
        except (TypeError, ValueError) as exc:
            return None, f"y: not an array of numbers ({exc})"
        if arr.shape not in ((k, 3), (3 * k,)):
            return None, (f"y: expected the positions of {k} point(s), shape ({k}, 3) or "
                          f"({3 * k},), in mm; got shape {arr.shape}")
        arr = arr.reshape(3 * k)
        if not np.isfinite(arr).all():
            bad = int(np.flatnonzero(~np.isfinite(arr))[0])
            return None, f"y: point {bad // 3} coordinate {'xyz'[bad % 3]} is {arr[bad]}"
        return arr, ""

    def _plan(self, t: float) -> str:
        """Make the plan due at ``t`` and put it in force (synchronous mode). Returns what
        failed ("" if nothing did)."""
        ctrl = self.controller
        req = ctrl.request(t)
        if req is None:
            return ""
        result, seconds = timed_plan(ctrl, req)
        if isinstance(result, Exception):
            result = f"{type(result).__name__}: {result}"
        return self._put_in_force([(result, seconds)])

    def _put_in_force(self, results: list[tuple[Any, float]]) -> str:
        """Adopt the plans of ``results`` ((plan, record) or a failure's message, seconds);
        returns what failed ("" if nothing did)."""
        ctrl = self.controller
        failure = ""
        for result, seconds in results:
            self.stats.solve_s.append(seconds)
            if isinstance(result, str):
                self.stats.fallbacks += 1
                failure = result
                continue
            plan, record = result
            if record.fallback and ctrl.plan is not None:
                self.stats.fallbacks += 1
            else:
                ctrl.adopt(plan, record)
                self.stats.replans += 1
        return f"the planner failed, the previous plan stays: {failure}" if failure else ""

    def _held(self, t: float) -> str:
        """Why the safe inputs must be applied at ``t`` ("" when they need not)."""
        s = self.settings
        # The clock's round-off must not make a measurement exactly stale_after old stale.
        if t - self._last_valid > s.stale_after + 1e-9:
            return (f"no valid measurement for {t - self._last_valid:.3f} s "
                    f"(control.stale_after = {s.stale_after:g} s)")
        if self._whole:
            return ""
        if self.controller.plan is None:
            return "no plan yet"
        age = self.plan_age(t)
        if age > self._period + s.stale_after + 1e-9:
            return (f"the plan in force is {age:.3f} s old (replanning every "
                    f"{self._period:g} s; control.stale_after = {s.stale_after:g} s)")
        return ""


def _replan_period(controller: Any, s: ControlSettings) -> float:
    """Seconds between two plans of ``controller``."""
    hold = getattr(controller, "hold", None)
    if hold is not None:
        return float(hold) * s.feedback_dt
    return s.replan_steps * s.dt


# ------------------------------------------------------------------ settings from a ref
@dataclass(frozen=True)
class RobotSetup:
    """What :func:`controller_for` takes from the config a model was built with.

    Attributes
    ----------
    settings : ControlSettings
        ``[control]`` with ``u_max`` resolved.
    task : dict
        The ``[task]`` table, completed.
    inputs : tuple of str
        Input names.
    n_measured : int
        Measured points (nodes, or the tip of a robot known from a log).
    config : Path
    robot_digest : str or None
        The ``[robot]``'s digest (``None`` for a robot known from its log).
    """

    settings: ControlSettings
    task: dict[str, Any]
    inputs: tuple[str, ...]
    n_measured: int
    config: Path
    robot_digest: str | None = None


def _config_file(store: Store, ref: Any) -> Path:
    if not isinstance(ref, str) or ref not in store.refs():
        raise SettingsError("control", f"{ref!r} is not a ref of {store.root}, so it names no "
                            f"config to take the settings from: pass settings=")
    path = store.read_ref(ref).get("config")
    if not path or not Path(path).is_file():
        raise SettingsError("control", f"ref {ref!r} names the config {path!r}, which is not "
                            f"there: pass settings=")
    return Path(path)


def robot_settings(store: Store | str | os.PathLike[str], ref: Any) -> RobotSetup:
    """The settings, task, input names and measured points of the config ``ref`` was built
    with (the path its ref records).

    ``control.u_max`` unset means each input's limit: the cables' ``max_tension`` (and the
    cavities' ``max_pressure``) of ``[robot]``; a robot known only from its log must set it.

    Raises
    ------
    SettingsError
        ``ref`` names no config, or its ``[control]`` or ``[task]`` table is invalid (the
        message names the key and the file).
    """
    store = store if isinstance(store, Store) else Store(Path(store))
    path = _config_file(store, ref)
    with path.open("rb") as f:
        try:
            raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise SettingsError("control", f"{path}: not TOML ({exc})") from None
    try:
        control = validate_table("control", CONTROL_TABLE, raw.get("control", {}), path.parent)
        task = validate_table("task", TASK_TABLE, raw.get("task", {}), path.parent)
        settings = ControlSettings.from_table(control)
    except SchemaError as exc:
        raise SettingsError(exc.key, f"{exc.message} ({path.name})") from None
    except SettingsError as exc:
        raise SettingsError(exc.key, f"{str(exc).partition(': ')[2]} ({path.name})") from None
    if "robot" in raw:
        from softrom.core.robot_table import load_robot

        robot = load_robot(raw["robot"], base_dir=path.parent)
        inputs = tuple(i.name for i in robot.inputs)
        keys = [f"robot.{'cables' if i.kind == 'cable' else 'cavities'}[{i.name}] limit"
                for i in robot.inputs]
        settings = settings.for_robot(list(robot.input_upper), keys)
        n_measured = len(robot.measured_nodes)
        digest = robot.digest
    elif "log" in raw:
        inputs = tuple(str(n) for n in raw["log"].get("inputs", []))
        if settings.u_max is None:
            raise SettingsError("control.u_max", f"the robot of {path.name} is known from its "
                                f"log only: set control.u_max, the inputs' safe limits, "
                                f"before driving it")
        settings = settings.for_robot(np.broadcast_to(np.asarray(settings.u_max, float),
                                                      (len(inputs),)).tolist(),
                                      [f"control.u_max[{n}]" for n in inputs])
        n_measured, digest = 1, None
    else:
        raise SettingsError("robot", f"{path.name} has neither a [robot] nor a [log] table")
    return RobotSetup(settings, task, inputs, n_measured, path, digest)


# ------------------------------------------------------------------ the one entry point
def controller_for(store: Store | str | os.PathLike[str], ref: Any, kind: str,
                   settings: ControlSettings | None = None, task: str | Reference | None = None,
                   *, realtime: bool = False) -> RobotController:
    """A :class:`RobotController` of controller ``kind`` on the model of ``ref``.

    Parameters
    ----------
    store : Store or path
    ref : str or mapping
        The model's ref (a name: its config gives the settings and the task), an artifact
        key, or the ``{stage: key}`` mapping; a model built from a mesh or fitted on a log.
    kind : str
        A registered controller (``"tpwl"``, ``"rompc"``, ``"koopman"``, ``"ssmr"`` ...).
    settings : ControlSettings, optional
        Default: the ``[control]`` table of the config the ref was built with, ``u_max``
        resolved (:func:`robot_settings`). ``settle_time`` is set to 0: the user's clock
        starts at :meth:`RobotController.reset`.
    task : str or Reference, optional
        A task spec (``"figure8"``, ``"circle"``, ``"setpoint"``, ``"csv:PATH"``) made with
        the config's ``[task]`` table, starting at t = 0; or a :class:`Reference` over the
        tracked coordinates. Default: the config's ``task.name``.
    realtime : bool
        Plan in a worker process beside the feedback (``step`` never waits for a plan); the
        worker loads the same model from ``store`` itself.

    Raises
    ------
    KeyError
        ``kind`` is not registered.
    LoadError
        The model's artifacts are missing or damaged.
    SettingsError
        No settings given and none can be read from the ref's config.
    ModelMismatch
        The model was built for another robot than the config's.
    TaskError
        A reference the model cannot follow (:func:`~softrom.runtime.experiment.check_reachable`).
    """
    spec = CONTROLLERS[kind]
    store = store if isinstance(store, Store) else Store(Path(store))
    setup = None
    if settings is None or task is None or isinstance(task, str):
        try:
            setup = robot_settings(store, ref)
        except SettingsError:
            if settings is None:
                raise
    if settings is None:
        settings = setup.settings
    settings = dataclasses.replace(settings, settle_time=0.0, startup_time=0.0)
    loaded = spec.load(store, ref, settings)
    loaded = dataclasses.replace(loaded, positions_only=True)
    s = loaded.settings
    if setup is not None:
        check_robot(loaded.robot_digest, setup.robot_digest, loaded.what)
    if isinstance(task, Reference):
        reference = task
    else:
        table = setup.task if setup is not None else {}
        name = task or table.get("name", "figure8")
        reference = make_task(name, table, start=0.0, sample_dt=s.feedback_dt, track=s.track)
    check_reachable(reference, s, loaded.n_inputs)
    with warnings.catch_warnings():
        # A robot runs for as long as its user likes: the run's length is no concern.
        warnings.filterwarnings("ignore", message=".*before the run.*")
        check_reference(reference, s, loaded.model if isinstance(loaded.model, ReducedModel)
                        else None)
    if loaded.data_range is not None:
        check_data_range(reference, s, loaded.data_range, loaded.data_what)
    controller = spec.make(loaded, reference)
    inputs = (setup.inputs if setup is not None
              else tuple(f"u{i + 1}" for i in range(loaded.n_inputs)))
    n_measured = int(loaded.parts.get("n_measured", setup.n_measured if setup else 1))
    planner = (functools.partial(_planning_copy, str(store.root), ref, kind, settings,
                                 reference) if realtime else None)
    return RobotController(controller, kind, inputs, s, n_measured, planner)


def _planning_copy(root: str, ref: Any, kind: str, settings: ControlSettings,
                   reference: Reference) -> Controller:
    """The controller :func:`controller_for` makes, built anew (in the planner process)."""
    return controller_for(root, ref, kind, settings, reference).controller
