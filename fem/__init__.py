"""softrom.fem — the full-order corotational FEM of cable- and pressure-driven soft robots.

Build a robot from a ``[robot]`` table with :func:`load_robot`, then simulate it with
:class:`FEM`. The model reproduces SOFA's scene of the paper (see ``docs/fem.md``).
"""

from softrom.fem.cavity import Cavity
from softrom.fem.errors import (
    EquilibriumNotReached,
    MeshError,
    MeshWarning,
    RobotConfigError,
    SimulationDiverged,
)
from softrom.fem.model import FEM, Linearization
from softrom.fem.robot import (
    Cable,
    Input,
    Material,
    Robot,
    load_robot,
    select_tets,
)

__all__ = [
    "Cable", "Cavity", "EquilibriumNotReached", "FEM", "Input", "Linearization", "Material",
    "MeshError", "MeshWarning", "Robot", "RobotConfigError", "SimulationDiverged", "load_robot",
    "select_tets",
]
