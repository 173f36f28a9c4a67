"""softrom.runtime: load a reduced model and control a soft robot with it, in real time.

Everything online lives here: the artifact loader, the piecewise-affine model, SCP with
OSQP, the EKF, the gain schedule, the receding-horizon controllers (TPWL + SCP and the
ROMPC / Koopman baselines), reference tasks and the closed-loop runner. It depends on the
artifacts only, never on the offline stages or the CLI.
"""

from softrom.core.koopman import KoopmanModel
from softrom.core.riccati import RiccatiError, lqr_gain
from softrom.runtime.closed_loop import (
                                         Run,
                                         load_run,
                                         run_closed_loop,
                                         save_run,
                                         summarize,
                                         tracking_error,
)
from softrom.runtime.controller import (
                                         KoopmanController,
                                         MPCController,
                                         rompc_controller,
                                         tpwl_controller,
)
from softrom.runtime.estimator import EKF, Luenberger, observer_gain
from softrom.runtime.loader import LoadError, load, load_koopman, load_linear
from softrom.runtime.model import DiscreteModel, ModelError, ReducedModel, dlqr, zoh
from softrom.runtime.plant import FEMPlant, ModelPlant
from softrom.runtime.scp import SCP, TrackingQP
from softrom.runtime.settings import ControlSettings, SettingsError
from softrom.runtime.tasks import Reference, TaskError, make_task

__all__ = [
    "EKF", "SCP", "ControlSettings", "DiscreteModel", "FEMPlant", "KoopmanController",
    "KoopmanModel", "LoadError", "Luenberger", "MPCController", "ModelError", "ModelPlant",
    "ReducedModel", "Reference", "RiccatiError", "Run", "SettingsError", "TaskError",
    "TrackingQP", "dlqr", "load", "load_koopman", "load_linear", "load_run", "lqr_gain",
    "make_task", "observer_gain", "rompc_controller", "run_closed_loop", "save_run",
    "summarize", "tpwl_controller", "tracking_error", "zoh",
]
