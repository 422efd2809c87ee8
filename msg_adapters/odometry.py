"""``nav_msgs/Odometry`` <-> :class:`OdometrySample`.

An odometry message carries the cumulative pose of ``child_frame_id`` (the robot's
``base_frame``) in ``header.frame_id`` (``odom_frame``) at ``header.stamp``. Only the
pose part is used; the twist is ignored on input and written as zero. Covariances are
converted to the standard parametrisation (:mod:`msg_adapters.covariance`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from nav_msgs.msg import Odometry
from std_msgs.msg import Header

from msg_adapters.poses import read_pose_with_covariance, rt_to_pose_with_covariance
from msg_adapters.stamps import ns_to_stamp, stamp_to_ns
from msg_adapters.validation import ValidationResult, validate_stamp

__all__ = ["OdometrySample", "odometry_message", "odometry_to_pose"]


@dataclass(frozen=True)
class OdometrySample:
    """The pose of ``child_frame_id`` in ``frame_id`` at ``stamp_ns``.

    ``covariance_standard`` is 6x6 over ``(x, y, z, q_x, q_y, q_z)``, or ``None`` when the
    message's covariance was all zero (unknown: the node uses its configured default).
    """

    stamp_ns: int
    rotation: np.ndarray
    translation: np.ndarray
    covariance_standard: np.ndarray | None
    frame_id: str
    child_frame_id: str


def odometry_to_pose(
    msg: Odometry, quaternion_tolerance: float = 1e-3, require_definite: bool = False
) -> tuple[OdometrySample | None, ValidationResult]:
    """Validated :class:`OdometrySample` of an ``Odometry`` message, or ``None`` and the reason.

    The result's reason is OK or ``COVARIANCE_ALL_ZERO`` when a sample is returned. The
    covariance must be symmetric positive semi-definite (definite with ``require_definite``).
    """
    result = validate_stamp(msg.header.stamp)
    if not result.ok:
        return None, result
    pose, result = read_pose_with_covariance(msg.pose, "pose", quaternion_tolerance, require_definite)
    if pose is None:
        return None, result
    rotation, translation, covariance = pose
    sample = OdometrySample(stamp_to_ns(msg.header.stamp), rotation, translation, covariance,
                            msg.header.frame_id, msg.child_frame_id)
    return sample, result


def odometry_message(
    stamp_ns: int, rotation, translation, frame_id: str, child_frame_id: str, covariance_standard=None
) -> Odometry:
    """``Odometry`` with the pose ``(R, t)`` of ``child_frame_id`` in ``frame_id``; zero twist.

    ``covariance_standard`` (6x6, standard parametrisation) is converted to ROS's; ``None``
    leaves the covariance all zero.
    """
    return Odometry(
        header=Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id),
        child_frame_id=child_frame_id,
        pose=rt_to_pose_with_covariance(rotation, translation, covariance_standard),
    )
