"""softrom.runtime: load a reduced model and control a soft robot with it, in real time.

Everything online lives here: the artifact loader, the piecewise-affine model, SCP with
OSQP or DAQP, the EKF, the gain schedule, the receding-horizon controllers (TPWL + SCP and
the ROMPC / Koopman baselines, SSMR and the nonlinear MPC on the hyper-reduced model, one
registry of them), reference tasks, the
closed-loop runner and :func:`controller_for`, the one controller object that drives a
robot (measured positions in, inputs out, the plan made beside the feedback). It depends
on the artifacts only, never on the offline stages or the CLI.
"""

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from softrom.core.koopman import KoopmanModel
    from softrom.core.riccati import RiccatiError, lqr_gain, observer_gain
    from softrom.runtime.closed_loop import (
        Run,
        load_run,
        run_closed_loop,
        save_run,
        summarize,
        tracking_error,
    )
    from softrom.runtime.controller import (
        Controller,
        ControllerBase,
        KoopmanController,
        MPCController,
        Plan,
        rompc_controller,
        tpwl_controller,
    )
    from softrom.runtime.controllers import CONTROLLERS, ControllerSpec, LoadedModel, register
    from softrom.runtime.estimator import EKF, ExtendedKalmanFilter, Luenberger
    from softrom.runtime.experiment import build_controller
    from softrom.runtime.hrom_mpc import HROMController, HROMPlanModel, hrom_controller
    from softrom.runtime.loader import LoadError, load, load_koopman, load_linear, load_ssm
    from softrom.runtime.model import DiscreteModel, ModelError, ReducedModel, dlqr, zoh
    from softrom.runtime.plant import FEMPlant, ModelPlant, SSMPlant
    from softrom.runtime.realtime import ControllerStats, RobotController, controller_for
    from softrom.runtime.scp import SCP, TrackingQP
    from softrom.runtime.settings import ControlSettings, SettingsError
    from softrom.runtime.ssmr import SSMRController
    from softrom.runtime.tasks import Reference, TaskError, make_task

#: Every public name, by the module it comes from, imported on first use
#: (:func:`__getattr__`): ``softrom status`` reads ``[control]``'s declaration from
#: :mod:`softrom.runtime.settings` and must not pay for OSQP, h5py and numba.
_LAZY = {
    "softrom.core.koopman": ("KoopmanModel",),
    "softrom.core.riccati": ("RiccatiError", "lqr_gain", "observer_gain"),
    "softrom.runtime.closed_loop": (
        "Run", "load_run", "run_closed_loop", "save_run", "summarize", "tracking_error",
    ),
    "softrom.runtime.controller": (
        "Controller", "ControllerBase", "KoopmanController", "MPCController", "Plan",
        "rompc_controller", "tpwl_controller",
    ),
    "softrom.runtime.controllers": ("CONTROLLERS", "ControllerSpec", "LoadedModel", "register"),
    "softrom.runtime.estimator": ("EKF", "ExtendedKalmanFilter", "Luenberger"),
    "softrom.runtime.experiment": ("build_controller",),
    "softrom.runtime.hrom_mpc": ("HROMController", "HROMPlanModel", "hrom_controller"),
    "softrom.runtime.loader": ("LoadError", "load", "load_koopman", "load_linear", "load_ssm"),
    "softrom.runtime.model": ("DiscreteModel", "ModelError", "ReducedModel", "dlqr", "zoh"),
    "softrom.runtime.plant": ("FEMPlant", "ModelPlant", "SSMPlant"),
    "softrom.runtime.realtime": ("ControllerStats", "RobotController", "controller_for"),
    "softrom.runtime.scp": ("SCP", "TrackingQP"),
    "softrom.runtime.settings": ("ControlSettings", "SettingsError"),
    "softrom.runtime.ssmr": ("SSMRController",),
    "softrom.runtime.tasks": ("Reference", "TaskError", "make_task"),
}

__all__ = [
    "CONTROLLERS", "EKF", "SCP", "ControlSettings", "Controller", "ControllerBase",
    "ControllerSpec", "ControllerStats", "DiscreteModel", "ExtendedKalmanFilter", "FEMPlant",
    "HROMController", "HROMPlanModel", "KoopmanController", "KoopmanModel", "LoadError",
    "LoadedModel", "Luenberger", "MPCController", "ModelError", "ModelPlant", "Plan",
    "ReducedModel", "Reference", "RiccatiError", "RobotController", "Run", "SSMPlant",
    "SSMRController", "SettingsError", "TaskError", "TrackingQP", "build_controller",
    "controller_for", "dlqr", "hrom_controller", "load", "load_koopman", "load_linear",
    "load_run", "load_ssm", "lqr_gain", "make_task", "observer_gain", "register",
    "rompc_controller", "run_closed_loop", "save_run", "summarize", "tpwl_controller",
    "tracking_error", "zoh",
]


def __getattr__(name: str) -> Any:
    for module, names in _LAZY.items():
        if name in names:
            value = getattr(importlib.import_module(module), name)
            globals()[name] = value
            return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
