"""Exceptions of the package. Every one names what was wrong and, where there is one, where."""

from __future__ import annotations

__all__ = ["G2oFormatError", "GraphError", "PgoError", "SolverError"]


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
