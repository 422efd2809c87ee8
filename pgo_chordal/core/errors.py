"""Exceptions of the package. Every one names what was wrong and, where there is one, where."""

from __future__ import annotations

__all__ = ["BagError", "G2oFormatError", "GraphError", "PgoError", "SolverError"]


class PgoError(Exception):
    """Base class of all pgo_chordal errors."""


class GraphError(PgoError):
    """An inconsistent graph operation (duplicate vertex id, edge to an unknown vertex, ...)."""


class G2oFormatError(PgoError):
    """Malformed g2o input. ``str()`` is ``"<file>:<line>: <reason>"``."""

    def __init__(self, path: str, line: int, reason: str) -> None:
        self.path = str(path)
        self.line = int(line)
        self.reason = reason
        super().__init__(f"{self.path}:{self.line}: {reason}")


class SolverError(PgoError):
    """Invalid solver configuration (bad option values). Numerical failures are a status, not this."""


class BagError(PgoError):
    """An unreadable or unwritable bag (missing, truncated, corrupt, unsupported).

    ``str()`` is ``"<file>: <reason>"``; ``path`` is ``None`` for a problem that has no file
    (a message type that cannot be imported, say).
    """

    def __init__(self, path: str | None, reason: str) -> None:
        self.path = None if path is None else str(path)
        self.reason = reason
        super().__init__(reason if self.path is None else f"{self.path}: {reason}")
