"""softrom.stages: the offline stages, one module each, and their registry.

Each module declares its stage (``STAGE``: config table, input stages, run function) next
to the pure functions that do the work. :data:`STAGES` is the registry the pipeline builds
its graph, config schema, ``softrom status`` and the config reference from; adding a stage
is its module plus one line here.
"""

from softrom.stages import (
    arx,
    decay,
    discretize,
    ecsw,
    koopman,
    linear,
    lqr,
    plant,
    pod,
    sample,
    simulate,
    ssm,
    tpwl,
    validate,
)
from softrom.stages.base import Stage

__all__ = ["FROM_LOG", "STAGES", "Stage"]

#: Every stage of the offline pipeline, in the order ``softrom status`` lists them.
STAGES: tuple[Stage, ...] = (
    sample.STAGE,
    simulate.STAGE,
    pod.STAGE,
    tpwl.STAGE,
    discretize.STAGE,
    lqr.STAGE,
    linear.STAGE,
    koopman.STAGE,
    validate.STAGE,
    decay.STAGE,
    ssm.STAGE,
    arx.STAGE,
    ecsw.STAGE,
    plant.STAGE,
)

#: Stages that can be built from a real robot's recordings instead of FEM data: in a config
#: with a ``[log]`` table (:data:`softrom.stages.log.LOG_TABLE`), this declaration replaces the
#: registered one (same name, same table, no input stages, no ``[robot]``). A stage that
#: ``uses`` the ``[log]`` table itself (``arx``) is built from recordings only.
FROM_LOG: dict[str, Stage] = {
    "koopman": koopman.LOG_STAGE,
    "ssm": ssm.LOG_STAGE,
    "arx": arx.LOG_STAGE,
}
