"""Errors raised by :mod:`softrom.fem`.

Every error names what is wrong and where (config key path, file, element or node index), so
that the pipeline can show it to a user without a traceback.
"""

from __future__ import annotations


class RobotConfigError(ValueError):
    """A ``[robot]`` table value is missing, of the wrong type or out of range.

    Parameters
    ----------
    key
        Config key path of the offending value, e.g. ``robot.cables[1].attachment``.
    message
        What is wrong with it.
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


class MeshError(ValueError):
    """A mesh file cannot be used: no tetrahedra, bad coordinates, degenerate elements, ...

    Parameters
    ----------
    message
        What is wrong, naming the file and the element or node index.
    path
        The mesh file, when the mesh came from a file.
    """

    def __init__(self, message: str, path: str | None = None) -> None:
        self.path = path
        self.message = message
        super().__init__(f"{path}: {message}" if path else message)


class MeshWarning(UserWarning):
    """Something about a mesh file the user should know, though it can be used.

    E.g. cells other than tetrahedra that are ignored, or nodes used by no tet that are
    dropped. The message is one line naming the file; the CLI prints it as such.
    """


class SimulationDiverged(RuntimeError):
    """A time step produced NaN/Inf or a displacement beyond the divergence bound.

    Parameters
    ----------
    step
        Index of the step that failed (0 = the step from the initial state).
    time
        Simulation time at the start of that step, s.
    reason
        What was detected.
    """

    def __init__(self, step: int, time: float, reason: str) -> None:
        self.step = step
        self.time = time
        self.reason = reason
        super().__init__(f"simulation diverged at step {step} (t = {time:.4f} s): {reason}")


class EquilibriumNotReached(RuntimeError):
    """Newton on the static equilibrium stopped without meeting its tolerance.

    Raised only for a failed line search or too few iterations; a step matrix that is not
    positive definite raises :class:`softrom.fem.cholesky.NotPositiveDefinite` instead.
    """
