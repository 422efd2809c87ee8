"""Loop closures: ``geometry_msgs/PoseWithCovarianceStamped`` <-> :class:`LoopClosure`.

Message convention (docs/design.md §4): the pose is that of the robot at ``header.stamp``
(``t_j``) expressed in the robot's own frame at an earlier time ``t_i``, and
``header.frame_id`` names that frame as ``"<base_frame>@<sec>.<nanosec>"``, e.g.
``"base_link@1700000123.045000000"``. So the measurement is ``Z_ij = X_i^-1 X_j``,
exactly an edge ``i -> j`` of :class:`pgo_chordal.core.graph.PoseGraph`.

Frame-id grammar, strictly (anything else is ``Reason.BAD_FRAME_ID``):

* ``<base_frame>``: non-empty, printable (no control characters), no ``@``, no whitespace;
* ``<sec>``: 1 to 10 ASCII digits with a value that fits ``builtin_interfaces/Time.sec``
  (int32, so at most 2147483647);
* ``<nanosec>``: exactly 9 ASCII digits -- an integer count of nanoseconds, the way a
  ``Time`` prints, *not* a decimal fraction of arbitrary length (``@5.5`` is rejected,
  ``@5.500000000`` is 5.5 s).

``t_i`` must be strictly earlier than ``t_j`` (``Reason.STAMP_ORDER``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from std_msgs.msg import Header

from msg_adapters.poses import read_pose_with_covariance, rt_to_pose_with_covariance
from msg_adapters.stamps import NS_PER_S, ns_to_stamp, stamp_to_ns
from msg_adapters.validation import VALID, Reason, ValidationResult, quote, validate_stamp

__all__ = [
    "LoopClosure",
    "format_loop_closure_frame_id",
    "loop_closure_message",
    "parse_loop_closure",
    "parse_loop_closure_frame_id",
]

INT32_MAX = 2**31 - 1
# [0-9], not \d: \d also matches non-ASCII digits such as "٣".
_FRAME_ID = re.compile(r"(?P<base>[^@\s]+)@(?P<sec>[0-9]{1,10})\.(?P<nanosec>[0-9]{9})")


@dataclass(frozen=True)
class LoopClosure:
    """Measurement ``Z_ij = X_i^-1 X_j``: the pose at ``stamp_j_ns`` in the robot frame at ``stamp_i_ns``.

    ``covariance_standard`` is 6x6 over ``(x, y, z, q_x, q_y, q_z)``, or ``None`` when
    the message's covariance was all zero (the node then uses its configured default).
    """

    stamp_i_ns: int
    stamp_j_ns: int
    base_frame: str
    rotation: np.ndarray
    translation: np.ndarray
    covariance_standard: np.ndarray | None


def format_loop_closure_frame_id(base_frame: str, stamp_ns: int) -> str:
    """``"<base_frame>@<sec>.<nanosec>"`` with ``nanosec`` zero-padded to 9 digits.

    Raises ``ValueError`` for a base frame or stamp the grammar (module docstring) cannot carry.
    """
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    frame_id = f"{base_frame}@{sec}.{nanosec:09d}"
    if not 0 <= sec <= INT32_MAX or _match_frame_id(frame_id) is None:
        raise ValueError(f"cannot name base frame {quote(str(base_frame))} at {stamp_ns} ns as a "
                         "loop-closure frame id")
    return frame_id


def _match_frame_id(frame_id: str) -> re.Match | None:
    match = _FRAME_ID.fullmatch(frame_id)
    return match if match is not None and match["base"].isprintable() else None


def parse_loop_closure_frame_id(frame_id: str) -> tuple[tuple[str, int] | None, ValidationResult]:
    """``((base_frame, stamp_ns), VALID)`` of a loop-closure frame id, or ``(None, BAD_FRAME_ID)``.

    Never raises, whatever the string.
    """
    if not isinstance(frame_id, str):
        return None, ValidationResult(Reason.BAD_FRAME_ID,
                                      f"header.frame_id is a {type(frame_id).__name__}, not a string")
    match = _match_frame_id(frame_id)
    if match is None:
        return None, ValidationResult(
            Reason.BAD_FRAME_ID,
            f"header.frame_id {quote(frame_id)} is not '<base_frame>@<sec>.<nanosec>' (nanosec: 9 digits)")
    sec = int(match["sec"])
    if sec > INT32_MAX:
        return None, ValidationResult(Reason.BAD_FRAME_ID,
                                      f"header.frame_id {quote(frame_id)}: sec {sec} does not fit int32")
    return (match["base"], sec * NS_PER_S + int(match["nanosec"])), VALID


def parse_loop_closure(
    msg: PoseWithCovarianceStamped,
    quaternion_tolerance: float = 1e-3,
    require_definite: bool = True,
    expected_base_frame: str | None = None,
) -> tuple[LoopClosure | None, ValidationResult]:
    """Validated :class:`LoopClosure` of a message, or ``None`` and the reason.

    Checks, in order: ``header.stamp``, the frame id (and that its base frame is
    ``expected_base_frame`` when given), ``t_i < t_j``, then pose and covariance. The
    covariance must be positive definite unless ``require_definite`` is false (an edge
    needs its inverse); all zero is accepted with ``covariance_standard=None``.
    """
    result = validate_stamp(msg.header.stamp)
    if not result.ok:
        return None, result
    parsed, result = parse_loop_closure_frame_id(msg.header.frame_id)
    if parsed is None:
        return None, result
    base_frame, stamp_i_ns = parsed
    if expected_base_frame is not None and base_frame != expected_base_frame:
        return None, ValidationResult(
            Reason.BAD_FRAME_ID,
            f"header.frame_id {quote(msg.header.frame_id)} names base frame {quote(base_frame)}, "
            f"expected {quote(expected_base_frame)}")
    stamp_j_ns = stamp_to_ns(msg.header.stamp)
    if not stamp_i_ns < stamp_j_ns:
        return None, ValidationResult(
            Reason.STAMP_ORDER,
            f"header.frame_id time {stamp_i_ns} ns is not earlier than header.stamp {stamp_j_ns} ns")
    pose, result = read_pose_with_covariance(msg.pose, "pose", quaternion_tolerance, require_definite)
    if pose is None:
        return None, result
    rotation, translation, covariance = pose
    return LoopClosure(stamp_i_ns, stamp_j_ns, base_frame, rotation, translation, covariance), result


def loop_closure_message(
    stamp_i_ns: int, stamp_j_ns: int, rotation, translation, covariance_standard, base_frame: str
) -> PoseWithCovarianceStamped:
    """The message of ``Z_ij = (R, t)``: pose at ``stamp_j_ns`` in the base frame at ``stamp_i_ns``.

    ``covariance_standard`` (6x6, standard parametrisation) may be ``None`` (written all zero).
    """
    return PoseWithCovarianceStamped(
        header=Header(stamp=ns_to_stamp(stamp_j_ns), frame_id=format_loop_closure_frame_id(base_frame, stamp_i_ns)),
        pose=rt_to_pose_with_covariance(rotation, translation, covariance_standard),
    )
