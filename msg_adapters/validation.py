"""Why an incoming message cannot be used: reason codes, never exceptions.

Every validator returns a :class:`ValidationResult`: a :class:`Reason` code (what the
node counts; :class:`pgo_chordal.core.errors.Reason`, the one vocabulary of reasons from here to the
diagnostics key, re-exported here) and a human-readable detail naming the offending field with the path a
ROS user would write (``"pose.pose.position.x is nan"``, ``"pose.covariance[7] is inf"``).

``Reason.COVARIANCE_ALL_ZERO`` is the one non-fatal reason: publishers that do not
estimate a covariance leave it all zero, so the message is *accepted*, the adapters
return ``covariance_standard=None`` and the node substitutes its configured default
(and counts how often it did). Every other reason rejects the message.

Validators never raise, whatever the field values (nan, inf, 1e308, subnormals, huge
strings): every computation on a message's numbers is scaled so that it cannot
overflow, and strings quoted in details are shortened (:func:`quote`). Beyond what is
merely malformed, numbers the graph cannot use are rejected as ``OUT_OF_RANGE``:

* a position coordinate beyond :data:`MAX_POSITION` (1e12 m: float64 then resolves
  no better than ~1e-4 m, and relative motions lose the precision the graph is about);
* a covariance entry beyond :data:`MAX_COVARIANCE` (1e100: its information would be
  below 1e-100 and sums of squares of such entries approach float64 overflow), or a
  covariance (not all zero) whose largest entry is below :data:`MIN_COVARIANCE`
  (1e-100: no measurement is that certain, and at subnormal sizes the re-parametrisation
  to the standard covariance loses the digits its positive semi-definiteness rests on);
* with ``require_definite`` (a covariance to invert), a smallest eigenvalue below
  :data:`MIN_DEFINITE_EIGENVALUE` (1e-100), whose information would exceed 1e100 --
  reported as ``COVARIANCE_SINGULAR``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pgo_chordal.core.errors import Reason

__all__ = [
    "MAX_COVARIANCE",
    "MAX_POSITION",
    "MIN_COVARIANCE",
    "MIN_DEFINITE_EIGENVALUE",
    "ROS_COVARIANCE_AXES",
    "VALID",
    "Reason",
    "ValidationResult",
    "first_non_finite",
    "quote",
    "validate_covariance",
    "validate_pose",
    "validate_stamp",
]

# Axis names of the ROS 6x6 pose covariance, for messages naming an entry.
ROS_COVARIANCE_AXES = ("x", "y", "z", "rot_x", "rot_y", "rot_z")
MAX_POSITION = 1e12
MAX_COVARIANCE = 1e100
MIN_COVARIANCE = 1e-100
MIN_DEFINITE_EIGENVALUE = 1e-100
_QUOTE_LIMIT = 80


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
        return not self.reason.rejects

    def __str__(self) -> str:
        return self.reason.value if not self.detail else f"{self.reason.value}: {self.detail}"


VALID = ValidationResult(Reason.OK)


def quote(text: str, limit: int = _QUOTE_LIMIT) -> str:
    """``repr`` of a string from a message, cut to ``limit`` characters (a frame id can be megabytes)."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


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

    Positions beyond :data:`MAX_POSITION` are ``OUT_OF_RANGE``.

    The quaternion is rejected (``QUATERNION_NOT_UNIT``) when ``| |q| - 1 | >
    quaternion_tolerance``; within the tolerance it is normalised by the adapters.
    """
    p, q = pose.position, pose.orientation
    names = [f"{field}.position.{a}" for a in "xyz"] + [f"{field}.orientation.{a}" for a in "xyzw"]
    values = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
    result = first_non_finite(names, values)
    if not result.ok:
        return result
    for name, value in zip(names[:3], values[:3]):
        if abs(value) > MAX_POSITION:
            return ValidationResult(Reason.OUT_OF_RANGE, f"{name} = {value:.6g} is beyond {MAX_POSITION:g} m")
    norm = math.hypot(q.x, q.y, q.z, q.w)  # hypot: no overflow to inf, no underflow to 0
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
    (``COVARIANCE_ALL_ZERO``, accepted: no covariance given); no entry beyond
    :data:`MAX_COVARIANCE` and some entry above :data:`MIN_COVARIANCE` (``OUT_OF_RANGE``);
    symmetric within
    ``symmetry_tolerance * max|C|`` (``COVARIANCE_NOT_SYMMETRIC`` naming the entry pair);
    positive semi-definite, smallest eigenvalue ``>= -eigenvalue_tolerance * max|eig|``
    (``COVARIANCE_NOT_PSD``); with ``require_definite`` (the covariance will be inverted
    into an information matrix) also ``> eigenvalue_tolerance * max|eig|``
    (``COVARIANCE_SINGULAR``), and at least :data:`MIN_DEFINITE_EIGENVALUE` in absolute
    terms (``COVARIANCE_SINGULAR``: the inverse would be absurdly large). Never raises.
    """
    try:
        c = np.asarray(covariance, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        return ValidationResult(Reason.MALFORMED, f"{field} is not an array of numbers: {exc}")
    if c.size != 36:
        return ValidationResult(Reason.MALFORMED, f"{field} has {c.size} entries, not 36")
    result = first_non_finite([f"{field}[{k}]" for k in range(36)], c)
    if not result.ok:
        return result
    magnitude = np.abs(c)
    largest = float(magnitude.max())
    if largest == 0.0:
        return ValidationResult(Reason.COVARIANCE_ALL_ZERO, f"{field} is all zero")
    if largest > MAX_COVARIANCE:
        k = int(np.argmax(magnitude))
        return ValidationResult(Reason.OUT_OF_RANGE, f"{field}[{k}] = {c[k]:.6g} is beyond {MAX_COVARIANCE:g}")
    if largest < MIN_COVARIANCE:
        return ValidationResult(Reason.OUT_OF_RANGE, f"{field} has no entry above {MIN_COVARIANCE:g} "
                                                     f"(largest {largest:.6g}) but is not all zero")
    # every test on the matrix scaled to max |entry| = 1: nothing overflows or underflows
    m = c.reshape(6, 6) / largest
    asymmetry = np.abs(m - m.T)
    if asymmetry.max() > symmetry_tolerance:
        r, k = np.unravel_index(int(np.argmax(asymmetry)), (6, 6))
        a, b = ROS_COVARIANCE_AXES[r], ROS_COVARIANCE_AXES[k]
        return ValidationResult(Reason.COVARIANCE_NOT_SYMMETRIC,
                                f"{field} is not symmetric: ({a}, {b}) = {m[r, k] * largest:.6g} "
                                f"but ({b}, {a}) = {m[k, r] * largest:.6g}")
    try:
        eigenvalues = np.linalg.eigvalsh(0.5 * (m + m.T))
    except np.linalg.LinAlgError as exc:  # not seen on finite scaled input; never let it escape
        return ValidationResult(Reason.MALFORMED, f"{field}: eigenvalues do not converge ({exc})")
    scale = np.abs(eigenvalues).max()
    smallest = float(eigenvalues[0]) * largest
    if eigenvalues[0] < -eigenvalue_tolerance * scale:
        return ValidationResult(Reason.COVARIANCE_NOT_PSD,
                                f"{field} is not positive semi-definite: smallest eigenvalue "
                                f"{smallest:.6g}")
    if require_definite and eigenvalues[0] <= eigenvalue_tolerance * scale:
        return ValidationResult(Reason.COVARIANCE_SINGULAR,
                                f"{field} is singular (smallest eigenvalue {smallest:.6g}): "
                                "it has no information matrix")
    if require_definite and smallest < MIN_DEFINITE_EIGENVALUE:
        return ValidationResult(Reason.COVARIANCE_SINGULAR,
                                f"{field} is numerically singular (smallest eigenvalue {smallest:.6g} "
                                f"< {MIN_DEFINITE_EIGENVALUE:g}): its information would exceed "
                                f"{1 / MIN_DEFINITE_EIGENVALUE:g}")
    return VALID
