"""softrom.runtime: load a reduced model and control a soft robot with it, in real time.

Everything online lives here: the artifact loader, the piecewise-affine model, SCP with
OSQP, the EKF, the gain schedule, the receding-horizon controllers (TPWL + SCP and the
ROMPC / Koopman baselines and SSMR, one registry of them), reference tasks and the
closed-loop runner. It depends on the
artifacts only, never on the offline stages or the CLI.
"""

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
                                         rompc_controller,
                                         tpwl_controller,
)
from softrom.runtime.controllers import CONTROLLERS, ControllerSpec, LoadedModel, register
from softrom.runtime.estimator import EKF, ExtendedKalmanFilter, Luenberger
from softrom.runtime.experiment import build_controller
from softrom.runtime.loader import LoadError, load, load_koopman, load_linear
from softrom.runtime.model import DiscreteModel, ModelError, ReducedModel, dlqr, zoh
from softrom.runtime.plant import FEMPlant, ModelPlant
from softrom.runtime.scp import SCP, TrackingQP
from softrom.runtime.settings import ControlSettings, SettingsError
from softrom.runtime.ssmr import SSMRController
from softrom.runtime.tasks import Reference, TaskError, make_task

__all__ = [
    "CONTROLLERS", "EKF", "SCP", "ControlSettings", "Controller", "ControllerBase",
    "ControllerSpec", "DiscreteModel", "ExtendedKalmanFilter", "FEMPlant", "KoopmanController",
    "KoopmanModel", "LoadError", "LoadedModel", "Luenberger", "MPCController", "ModelError",
    "ModelPlant", "ReducedModel", "Reference", "RiccatiError", "Run", "SSMRController",
    "SettingsError", "TaskError", "TrackingQP", "build_controller", "dlqr", "load",
    "load_koopman", "load_linear", "load_run", "lqr_gain", "make_task", "observer_gain",
    "register", "rompc_controller", "run_closed_loop", "save_run", "summarize",
    "tpwl_controller", "tracking_error", "zoh",
]
