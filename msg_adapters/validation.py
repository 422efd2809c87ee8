"""Why an incoming message cannot be used: reason codes, never exceptions.

Every validator returns a :class:`ValidationResult`: a :class:`Reason` code (what the
node counts) and a human-readable detail naming the offending field with the path a
ROS user would write (``"pose.pose.position.x is nan"``, ``"pose.covariance[7] is inf"``).

``Reason.COVARIANCE_ALL_ZERO`` is the one non-fatal reason: publishers that do not
estimate a covariance leave it all zero, so the message is *accepted*, the adapters
return ``covariance_standard=None`` and the node substitutes its configured default
(and counts how often it did). Every other reason rejects the message.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = [
    "ROS_COVARIANCE_AXES",
    "VALID",
    "Reason",
    "ValidationResult",
    "first_non_finite",
    "validate_covariance",
    "validate_pose",
    "validate_stamp",
]

# Axis names of the ROS 6x6 pose covariance, for messages naming an entry.
ROS_COVARIANCE_AXES = ("x", "y", "z", "rot_x", "rot_y", "rot_z")


class Reason(str, Enum):
    """Outcome codes of message validation (the string values are stable, for counters and logs)."""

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


@dataclass(frozen=True)
class ValidationResult:
    """A :class:`Reason` and a detail sentence (empty when OK)."""

    reason: Reason
    detail: str = ""

    @property
    def ok(self) -> bool:
        """Nothing to report."""
        return self.reason is Reason.OK

    @property
    def accepted(self) -> bool:
        """The message is usable (OK, or only its covariance is missing, i.e. all zero)."""
        return self.reason in (Reason.OK, Reason.COVARIANCE_ALL_ZERO)

    def __str__(self) -> str:
        return self.reason.value if not self.detail else f"{self.reason.value}: {self.detail}"


VALID = ValidationResult(Reason.OK)


def first_non_finite(names: Sequence[str], values) -> ValidationResult:
    """``NON_FINITE`` naming the first of ``values`` that is nan or +-inf, else :data:`VALID`."""
    v = np.asarray(values, dtype=float).reshape(-1)
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size == 0:
        return VALID
    k = int(bad[0])
    return ValidationResult(Reason.NON_FINITE, f"{names[k]} is {float(v[k])}")


def validate_stamp(stamp, field: str = "header.stamp") -> ValidationResult:
    """``BAD_STAMP`` unless ``nanosec`` is in ``[0, 1e9)`` (``sec`` is any int32)."""
    if not 0 <= int(stamp.nanosec) < 1_000_000_000:
        return ValidationResult(Reason.BAD_STAMP, f"{field}.nanosec = {int(stamp.nanosec)} is not below 1e9")
    return VALID


def validate_pose(pose, field: str = "pose.pose", quaternion_tolerance: float = 1e-3) -> ValidationResult:
    """Checks a ``geometry_msgs/Pose``: finite position and orientation, unit quaternion.

    The quaternion is rejected (``QUATERNION_NOT_UNIT``) when ``| |q| - 1 | >
    quaternion_tolerance``; within the tolerance it is normalised by the adapters.
    """
    p, q = pose.position, pose.orientation
    names = [f"{field}.position.{a}" for a in "xyz"] + [f"{field}.orientation.{a}" for a in "xyzw"]
    values = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
    result = first_non_finite(names, values)
    if not result.ok:
        return result
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if not abs(norm - 1.0) <= quaternion_tolerance:
        return ValidationResult(Reason.QUATERNION_NOT_UNIT,
                                f"{field}.orientation has norm {norm:.6g} (tolerance {quaternion_tolerance:g})")
    return VALID


def validate_covariance(
    covariance,
    field: str = "pose.covariance",
    require_definite: bool = False,
    symmetry_tolerance: float = 1e-9,
    eigenvalue_tolerance: float = 1e-12,
) -> ValidationResult:
    """Checks the 36 row-major floats of a ROS pose covariance.

    In order: every entry finite (``NON_FINITE`` naming ``field[k]``); all zero
    (``COVARIANCE_ALL_ZERO``, accepted: no covariance given); symmetric within
    ``symmetry_tolerance * max|C|`` (``COVARIANCE_NOT_SYMMETRIC`` naming the entry pair);
    positive semi-definite, smallest eigenvalue ``>= -eigenvalue_tolerance * max|eig|``
    (``COVARIANCE_NOT_PSD``); with ``require_definite`` (the covariance will be inverted
    into an information matrix) also ``> eigenvalue_tolerance * max|eig|``
    (``COVARIANCE_SINGULAR``).
    """
    c = np.asarray(covariance, dtype=float).reshape(-1)
    if c.size != 36:
        return ValidationResult(Reason.MALFORMED, f"{field} has {c.size} entries, not 36")
    result = first_non_finite([f"{field}[{k}]" for k in range(36)], c)
    if not result.ok:
        return result
    if not np.any(c):
        return ValidationResult(Reason.COVARIANCE_ALL_ZERO, f"{field} is all zero")
    m = c.reshape(6, 6)
    asymmetry = np.abs(m - m.T)
    if asymmetry.max() > symmetry_tolerance * np.abs(m).max():
        r, k = np.unravel_index(int(np.argmax(asymmetry)), (6, 6))
        a, b = ROS_COVARIANCE_AXES[r], ROS_COVARIANCE_AXES[k]
        return ValidationResult(Reason.COVARIANCE_NOT_SYMMETRIC,
                                f"{field} is not symmetric: ({a}, {b}) = {m[r, k]:.6g} "
                                f"but ({b}, {a}) = {m[k, r]:.6g}")
    eigenvalues = np.linalg.eigvalsh(0.5 * (m + m.T))
    scale = np.abs(eigenvalues).max()
    if eigenvalues[0] < -eigenvalue_tolerance * scale:
        return ValidationResult(Reason.COVARIANCE_NOT_PSD,
                                f"{field} is not positive semi-definite: smallest eigenvalue "
                                f"{eigenvalues[0]:.6g}")
    if require_definite and eigenvalues[0] <= eigenvalue_tolerance * scale:
        return ValidationResult(Reason.COVARIANCE_SINGULAR,
                                f"{field} is singular (smallest eigenvalue {eigenvalues[0]:.6g}): "
                                "it has no information matrix")
    return VALID
