"""What an input did (:class:`Outcome`), and the checks of an input's plain values.

The back-end takes plain values (docs/design.md §5.1): a pose ``(R (3, 3), t (3,))`` and a
covariance in the standard parametrisation or ``None``. The node's inputs have passed the
message validation of ``msg_adapters.validation`` already, so for them these checks never fire;
they guard the library API (tests, offline replays, other callers) with the same vocabulary,
:class:`~pgo_chordal.core.errors.Reason`, on the converted values: a rotation matrix rather than
a quaternion, the standard covariance rather than ROS's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.core.errors import Reason

__all__ = ["ODOMETRY_SEGMENT", "CurrentPose", "Notice", "Outcome", "covariance_problem", "odometry_problem",
           "pose_problem"]

ROTATION_TOLERANCE = 1e-6
Problem = tuple[Reason, str]


@dataclass(frozen=True)
class CurrentPose:
    """The corrected current pose: the latest odometry composed onto the corrected last keyframe.

    ``map_R, map_t`` is ``map_T_odom`` (``map_T_base = map_T_odom odom_T_base``), from the last sealed keyframe.
    """

    stamp_ns: int
    R: np.ndarray
    t: np.ndarray
    map_R: np.ndarray
    map_t: np.ndarray


@dataclass(frozen=True)
class Notice:
    """Something an input decided about an *earlier* one, or an event the node should warn about.

    ``key`` is a :class:`Reason` value when an earlier input is rejected now (``odometry_spike``,
    ``hold_expired``, ``hold_overflow``, or a held loop closure's matching reason), or an event key:
    :data:`ODOMETRY_SEGMENT` (a new odometry segment started).
    """

    key: str
    detail: str


ODOMETRY_SEGMENT = "odometry_segment"
"""A :class:`Notice` key: an odometry discontinuity started a new segment (docs/design.md §5.9)."""


@dataclass(frozen=True)
class Outcome:
    """What an input did. ``reason`` is a :class:`Reason` (counted), ``detail`` a sentence for the log.

    ``accepted`` is false only for a rejected input (``reason`` says why); a loop closure that was
    merged into an existing edge (``duplicate``) or held until the odometry reaches its stamps
    (``held``), and an odometry sample held until the next one tells a spike from a new segment
    (``held``), are accepted.
    """

    accepted: bool
    reason: Reason = Reason.OK
    detail: str = ""
    keyframes_sealed: int = 0
    """Keyframes appended to the graph by this call (the node republishes the path when > 0)."""
    current: CurrentPose | None = None
    """After an accepted odometry input: the corrected current pose it gives (``None`` while it is held)."""
    held: bool = False
    """Taken, not placed yet (docs/design.md §5.3 and §5.9)."""
    duplicate: bool = False
    """A loop closure equal to one taken before (same stamps, same measurement): merged into it, counted."""
    edge: int | None = None
    """The loop-closure edge added (its index)."""
    loop_closures_placed: int = 0
    """An odometry input: held loop closures it let place, that became edges (an optimisation may be due)."""
    notices: tuple[Notice, ...] = ()
    """What this call decided about earlier inputs, or events to warn about (the node logs them)."""


def odometry_problem(stamp_ns: int, R, t, covariance, previous_stamp_ns: int | None) -> Problem | None:
    """Why an odometry input cannot be taken (its values, or a stamp not after ``previous_stamp_ns``), or ``None``."""
    problem = pose_problem(R, t) or covariance_problem(covariance, need_definite=False)
    if problem is None and previous_stamp_ns is not None and stamp_ns <= previous_stamp_ns:
        problem = (Reason.STAMP_NOT_INCREASING,
                   f"odometry stamp {stamp_ns} is not after the previous one {previous_stamp_ns}")
    return problem


def pose_problem(R, t) -> Problem | None:
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    if R.shape != (3, 3) or t.shape != (3,):
        return Reason.NON_FINITE, f"pose has shapes {R.shape} and {t.shape}, expected (3, 3) and (3,)"
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return Reason.NON_FINITE, "pose has non-finite values"
    if np.max(np.abs(R.T @ R - np.eye(3))) > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        return Reason.NOT_A_ROTATION, "rotation matrix is not orthonormal with determinant +1"
    return None


def covariance_problem(covariance, need_definite: bool) -> Problem | None:
    """``None`` for ``None`` (no covariance: the configured default is used)."""
    if covariance is None:
        return None
    C = np.asarray(covariance, dtype=float)
    if C.shape != (6, 6):
        return Reason.BAD_COVARIANCE, f"covariance has shape {C.shape}, expected (6, 6)"
    if not np.all(np.isfinite(C)):
        return Reason.NON_FINITE, "covariance has non-finite values"
    scale = max(float(np.max(np.abs(C))), 1e-300)
    if np.max(np.abs(C - C.T)) > 1e-9 * scale:
        return Reason.BAD_COVARIANCE, "covariance is not symmetric"
    smallest = float(np.linalg.eigvalsh(0.5 * (C + C.T))[0])
    if need_definite and smallest <= 1e-12 * scale:
        return Reason.BAD_COVARIANCE, "covariance is not positive definite"
    if smallest < -1e-9 * scale:
        return Reason.BAD_COVARIANCE, "covariance is not positive semi-definite"
    return None
