"""Exceptions of the package, and the one vocabulary of why an input was not used.

Every exception names what was wrong and, where there is one, where. :class:`Reason` is the
reason code of an input message, from its validation (``msg_adapters.validation``) through the
back-end (:mod:`pgo_chordal.backend`) to the diagnostics key
(``*_rejected_by_reason.<value>``): one enum, whose values are the keys.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["BagError", "G2oFormatError", "GraphError", "PgoError", "Reason", "SolverError"]


class Reason(StrEnum):
    """Why an input was not used (or, ``OK`` and ``COVARIANCE_ALL_ZERO``, that it was).

    The string values are stable: they are the per-reason counters' keys, in the diagnostics, the
    JSON summary and checkpoints. Every reason but ``OK`` and ``COVARIANCE_ALL_ZERO`` rejects the
    message (:attr:`rejects`); an all-zero covariance is accepted and the configured default used.
    """

    # a message's validation (msg_adapters.validation, msg_adapters.loop_closure)
    OK = "ok"
    NON_FINITE = "non_finite"
    QUATERNION_NOT_UNIT = "quaternion_not_unit"
    BAD_STAMP = "bad_stamp"
    MALFORMED = "malformed"
    COVARIANCE_ALL_ZERO = "covariance_all_zero"
    COVARIANCE_NOT_SYMMETRIC = "covariance_not_symmetric"
    COVARIANCE_NOT_PSD = "covariance_not_positive_semidefinite"
    COVARIANCE_SINGULAR = "covariance_singular"
    BAD_FRAME_ID = "bad_frame_id"
    STAMP_ORDER = "stamp_order"
    OUT_OF_RANGE = "out_of_range"
    # the back-end's checks of plain values and its placement of an input (pgo_chordal.backend)
    NOT_A_ROTATION = "not_a_rotation"
    BAD_COVARIANCE = "bad_covariance"
    STAMP_NOT_INCREASING = "stamp_not_increasing"
    NO_ODOMETRY = "no_odometry"
    UNMATCHED_STAMP_I = "unmatched_stamp_i"
    UNMATCHED_STAMP_J = "unmatched_stamp_j"
    SAME_KEYFRAME = "same_keyframe"
    INCONSISTENT = "inconsistent"
    """A loop closure the consistency gate rejected after an optimisation."""
    ODOMETRY_SPIKE = "odometry_spike"
    """One odometry message off the motion before and after it (a spike): not used, no new segment."""
    HOLD_EXPIRED = "hold_expired"
    """A loop closure held for odometry that did not reach its stamps within ``loop_closure_hold_max_s``."""
    HOLD_OVERFLOW = "hold_overflow"
    """A loop closure that did not fit into the ``loop_closure_hold_max_count`` held ones (the furthest ahead)."""
    ISOLATED = "isolated"
    """A loop closure disabled after an optimisation went fatal with its terms not finite (or, when none was
    named, one of those added since the last applied run), so that the runs after it are not."""
    # the node: a handler raised
    INTERNAL_ERROR = "internal_error"

    @property
    def rejects(self) -> bool:
        """The message is not used."""
        return self not in (Reason.OK, Reason.COVARIANCE_ALL_ZERO)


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
