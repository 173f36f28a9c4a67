"""Stage ``plant``: the hyper-reduced model that ``control|compare --plant rom`` simulates.

The ``ecsw`` stage's model is the one the ``hrom`` controller plans on and ``bench rom``
measures: as few modes and elements as its accuracy allows. As a stand-in for the FEM a
plant must be more faithful (on the Diamond the pod stage's 23 modes double the TPWL
controller's MSE against it, whatever the weights). This stage fits the same model
(:func:`softrom.stages.ecsw.fit_model`) with the ``[ecsw]`` keys in a table of its own,
``[plant]``, and is built only for a config that has that table; without it the plant is
the ``ecsw`` artifact's model.
"""

from __future__ import annotations

from dataclasses import replace

from softrom.core.artifacts import CONTRACTS
from softrom.stages.base import Stage, StageContext
from softrom.stages.ecsw import TABLE, fit_model, summary

__all__ = ["STAGE"]


def run(ctx: StageContext) -> None:
    """Fit the element weights with the keys of ``[plant]`` and store the model."""
    fit_model(ctx, "plant")


#: The ``ecsw`` stage's contract (the runtime reads it as one: ``loader.SAME_CONTRACT``).
OUTPUTS = replace(CONTRACTS["ecsw"], stage="plant")

STAGE = Stage("plant", run, inputs=("simulate", "pod"), table=TABLE,
              outputs=OUTPUTS, uses=("robot",), summary=summary,
              description="the hyper-reduced model `--plant rom` simulates, with the [ecsw] "
                          "keys in its own [plant] table (only when the config has one)")
