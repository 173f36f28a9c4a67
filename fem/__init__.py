"""softrom.fem — the full-order corotational FEM of cable- and pressure-driven soft robots.

Build a robot from a ``[robot]`` table with :func:`load_robot`, then simulate it with
:class:`FEM`. The model reproduces SOFA's scene of the paper (see ``docs/fem.md``).
"""

import importlib
from typing import TYPE_CHECKING, Any

from softrom.fem.cavity import Cavity
from softrom.fem.errors import (
    EquilibriumNotReached,
    MeshError,
    MeshWarning,
    RobotConfigError,
    SimulationDiverged,
)
from softrom.fem.robot import (
    Cable,
    Input,
    Material,
    Robot,
    load_robot,
    select_tets,
)

if TYPE_CHECKING:
    from softrom.fem.model import FEM, Linearization

#: Names imported on first use (:func:`__getattr__`): the FEM's kernels need numba, which
#: reading a robot's mesh and parameters (every ``softrom status``) never does.
_LAZY = {"softrom.fem.model": ("FEM", "Linearization")}

__all__ = [
    "Cable", "Cavity", "EquilibriumNotReached", "FEM", "Input", "Linearization", "Material",
    "MeshError", "MeshWarning", "Robot", "RobotConfigError", "SimulationDiverged", "load_robot",
    "select_tets",
]


def __getattr__(name: str) -> Any:
    for module, names in _LAZY.items():
        if name in names:
            value = getattr(importlib.import_module(module), name)
            globals()[name] = value
            return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
