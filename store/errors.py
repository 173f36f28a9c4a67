"""What goes wrong in the store: the exceptions and the problems of single files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["ArtifactNotFound", "CorruptArtifact", "FileProblem", "StoreError"]


class StoreError(RuntimeError):
    """A problem with the artifact store (message names the path)."""


class ArtifactNotFound(StoreError, KeyError):
    """No complete artifact (or ref) matches what was asked for."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class CorruptArtifact(StoreError):
    """An artifact whose files do not match its manifest.

    Attributes
    ----------
    problems : list[FileProblem]
        Every corrupted, missing or unreadable file, by path.
    """

    def __init__(self, problems: list[FileProblem]) -> None:
        self.problems = problems
        super().__init__("corrupted artifact: " + "; ".join(str(p) for p in problems))


@dataclass(frozen=True)
class FileProblem:
    """A file that does not match its manifest.

    Attributes
    ----------
    path : Path
        The file (or the manifest).
    kind : str
        ``"corrupted"`` (digest or size differs), ``"missing"``, ``"unexpected"`` (a file
        not listed in the manifest) or ``"manifest"`` (unreadable manifest).
    detail : str
        Expected vs found values.
    stage, key : str or None
        The artifact the file belongs to, when it belongs to one that is in the store
        (None for problems of refs, and for artifacts a ref names but the store lacks).
        Group problems by artifact with :meth:`Store.damaged`.
    """

    path: Path
    kind: str
    detail: str = ""
    stage: str | None = None
    key: str | None = None

    def __str__(self) -> str:
        return f"{self.kind}: {self.path}" + (f" ({self.detail})" if self.detail else "")
