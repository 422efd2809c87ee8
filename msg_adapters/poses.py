"""``geometry_msgs/Pose`` and ``PoseWithCovariance`` <-> ``(R, t)`` and a standard covariance.

A ``Pose`` maps body coordinates into its frame: ``p_frame = R p_body + t`` with ``R``
the rotation of ``orientation`` (Hamilton, ``(x, y, z, w)``, :mod:`pgo_chordal.core.se3`).
Written quaternions have ``w >= 0``; read ones are normalised (after validation).
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseWithCovariance, Quaternion

from msg_adapters.covariance import ros_covariance_to_standard, standard_covariance_to_ros
from msg_adapters.validation import Reason, ValidationResult, validate_covariance, validate_pose
from pgo_chordal.core import se3

__all__ = ["rt_to_pose", "pose_to_rt", "rt_to_pose_with_covariance", "read_pose_with_covariance"]

# (R, t, covariance_standard or None)
PoseWithStandardCovariance = tuple[np.ndarray, np.ndarray, np.ndarray | None]


def pose_to_rt(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """``(R (3,3), t (3,))`` of a pose; the quaternion is normalised, not validated."""
    q = pose.orientation
    p = pose.position
    rotation = se3.quat_to_rotmat(np.array([q.x, q.y, q.z, q.w], dtype=float))
    return rotation, np.array([p.x, p.y, p.z], dtype=float)


def rt_to_pose(rotation, translation) -> Pose:
    """The ``Pose`` of ``(R, t)``; the quaternion has ``w >= 0``."""
    qx, qy, qz, qw = se3.rotmat_to_quat(np.asarray(rotation, dtype=float)).tolist()
    x, y, z = np.asarray(translation, dtype=float).tolist()
    return Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def rt_to_pose_with_covariance(rotation, translation, covariance_standard=None) -> PoseWithCovariance:
    """``PoseWithCovariance`` of ``(R, t)``; ``covariance_standard=None`` writes all zeros (unknown)."""
    msg = PoseWithCovariance(pose=rt_to_pose(rotation, translation))
    if covariance_standard is not None:
        msg.covariance = standard_covariance_to_ros(covariance_standard)
    return msg


def read_pose_with_covariance(
    pose_with_covariance: PoseWithCovariance,
    field: str = "pose",
    quaternion_tolerance: float = 1e-3,
    require_definite: bool = False,
) -> tuple[PoseWithStandardCovariance | None, ValidationResult]:
    """Validated ``(R, t, covariance_standard or None)`` of a ``PoseWithCovariance``.

    Returns ``(None, result)`` when rejected; an all-zero covariance gives
    ``covariance_standard=None`` with ``Reason.COVARIANCE_ALL_ZERO`` (accepted). ``field``
    is the path of ``pose_with_covariance`` in its message, for the reason's detail.
    """
    result = validate_pose(pose_with_covariance.pose, f"{field}.pose", quaternion_tolerance)
    if not result.ok:
        return None, result
    covariance_result = validate_covariance(pose_with_covariance.covariance, f"{field}.covariance",
                                            require_definite=require_definite)
    if not covariance_result.accepted:
        return None, covariance_result
    rotation, translation = pose_to_rt(pose_with_covariance.pose)
    covariance = None
    if covariance_result.reason is not Reason.COVARIANCE_ALL_ZERO:
        covariance = ros_covariance_to_standard(pose_with_covariance.covariance)
    return (rotation, translation, covariance), covariance_result
