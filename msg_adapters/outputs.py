"""Messages the node publishes: corrected path and pose, the map -> odom TF, graph markers, diagnostics.

Inputs are the library's arrays: rotations ``(N, 3, 3)``, translations ``(N, 3)``,
integer nanosecond stamps, edges as vertex *indices* ``edge_i -> edge_j`` with kinds
from :mod:`pgo_chordal.core.graph`. Quaternions are computed for all poses in one batched
call; the per-element work left is building the message objects themselves.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (
    Point,
    Pose,
    PoseStamped,
    PoseWithCovarianceStamped,
    Quaternion,
    Transform,
    TransformStamped,
    Vector3,
)
from nav_msgs.msg import Path
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.marker_cdr import ListMarker, marker_array_cdr
from msg_adapters.poses import rt_to_pose_with_covariance
from msg_adapters.stamps import ns_to_stamp, stamp_to_ns
from pgo_chordal.core import se3
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY

__all__ = [
    "MARKER_NAMESPACES",
    "diagnostics_message",
    "graph_marker_lists",
    "graph_markers",
    "graph_markers_cdr",
    "ns_to_stamp",
    "path_message",
    "pose_with_covariance_message",
    "stamp_to_ns",
    "transform_stamped",
]

# Namespace -> RGBA of each marker graph_markers emits, in this order (ids are all 0).
MARKER_NAMESPACES: dict[str, tuple[float, float, float, float]] = {
    "keyframes": (0.9, 0.9, 0.9, 1.0),
    "keyframe_headings": (1.0, 0.55, 0.0, 1.0),
    "odometry_edges": (0.2, 0.4, 1.0, 1.0),
    "loop_closure_edges": (0.1, 0.85, 0.2, 1.0),
    "other_edges": (0.6, 0.6, 0.6, 1.0),
    "rejected_edges": (1.0, 0.1, 0.1, 1.0),
}

DIAGNOSTIC_LEVELS = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR, DiagnosticStatus.STALE)


def _header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def _points(xyz: np.ndarray) -> list[Point]:
    """``Point`` list of an ``(K, 3)`` array (one ``tolist`` instead of K*3 numpy scalar reads)."""
    return [Point(x=x, y=y, z=z) for x, y, z in np.asarray(xyz, dtype=float).reshape(-1, 3).tolist()]


def _poses(rotations: np.ndarray, translations: np.ndarray) -> list[Pose]:
    quaternions = se3.rotmat_to_quat(np.asarray(rotations, dtype=float).reshape(-1, 3, 3)).tolist()
    positions = np.asarray(translations, dtype=float).reshape(-1, 3).tolist()
    return [
        Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
        for p, q in zip(positions, quaternions)
    ]


def path_message(stamps_ns, rotations, translations, frame_id: str, header_stamp_ns: int | None = None) -> Path:
    """``nav_msgs/Path`` of N poses ``(R, t)`` in ``frame_id``, each stamped with its keyframe time.

    The path's own stamp is ``header_stamp_ns``, by default the last pose's (0 if empty).
    """
    stamps = [int(s) for s in np.asarray(stamps_ns, dtype=np.int64).reshape(-1).tolist()]
    poses = _poses(rotations, translations)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} stamps for {len(poses)} poses")
    if header_stamp_ns is None:
        header_stamp_ns = stamps[-1] if stamps else 0
    return Path(
        header=_header(header_stamp_ns, frame_id),
        poses=[PoseStamped(header=_header(s, frame_id), pose=p) for s, p in zip(stamps, poses)],
    )


def pose_with_covariance_message(
    stamp_ns: int, rotation, translation, frame_id: str, covariance_standard=None
) -> PoseWithCovarianceStamped:
    """``PoseWithCovarianceStamped`` of ``(R, t)`` in ``frame_id``; the covariance (standard
    parametrisation, 6x6) is converted to ROS's, ``None`` writes all zeros."""
    return PoseWithCovarianceStamped(
        header=_header(stamp_ns, frame_id),
        pose=rt_to_pose_with_covariance(rotation, translation, covariance_standard),
    )


def transform_stamped(stamp_ns: int, rotation, translation, parent_frame: str, child_frame: str) -> TransformStamped:
    """TF ``parent_frame -> child_frame``: the pose ``(R, t)`` of the child in the parent
    (``p_parent = R p_child + t``), e.g. the ``map -> odom`` correction."""
    qx, qy, qz, qw = se3.rotmat_to_quat(np.asarray(rotation, dtype=float)).tolist()
    x, y, z = np.asarray(translation, dtype=float).tolist()
    return TransformStamped(
        header=_header(stamp_ns, parent_frame),
        child_frame_id=child_frame,
        transform=Transform(translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
    )


def _marker(spec: ListMarker, header: Header) -> Marker:
    r, g, b, a = spec.rgba
    marker = Marker(header=header, ns=spec.namespace, id=0, type=spec.marker_type, action=spec.action,
                    scale=Vector3(x=spec.scale, y=spec.scale, z=spec.scale), color=ColorRGBA(r=r, g=g, b=b, a=a))
    if len(spec.points):
        marker.points = _points(spec.points)
    return marker


def graph_marker_lists(
    rotations,
    translations,
    edge_i,
    edge_j,
    edge_kinds,
    accepted=None,
    keyframe_diameter: float = 0.2,
    edge_width: float = 0.05,
) -> list[ListMarker]:
    """The list markers of a pose graph, one per namespace of :data:`MARKER_NAMESPACES`.

    ``keyframes`` is a SPHERE_LIST at the positions; ``keyframe_headings`` a LINE_LIST
    along each keyframe's x axis (length ``2 * keyframe_diameter``); each edge ``i -> j``
    is a segment ``t_i -- t_j`` in the LINE_LIST of its kind (``odometry_edges``,
    ``loop_closure_edges``, ``other_edges``), except edges whose ``accepted`` entry is
    false (e.g. rejected as outliers), drawn in ``rejected_edges``. A marker without
    points is a DELETE of its namespace, so a stale marker disappears.
    """
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=float).reshape(-1, 3)
    ei = np.asarray(edge_i, dtype=np.int64).reshape(-1)
    ej = np.asarray(edge_j, dtype=np.int64).reshape(-1)
    kinds = np.asarray(edge_kinds).reshape(-1)
    keep = np.ones(ei.shape, dtype=bool) if accepted is None else np.asarray(accepted, dtype=bool).reshape(-1)
    if not (ei.shape == ej.shape == kinds.shape == keep.shape):
        raise ValueError("edge_i, edge_j, edge_kinds and accepted must have one entry per edge")
    # (M, 2, 3) -> (2M, 3): LINE_LIST takes consecutive point pairs as segments.
    segments = np.stack([t[ei], t[ej]], axis=1)
    headings = np.stack([t, t + 2.0 * keyframe_diameter * R[:, :, 0]], axis=1).reshape(-1, 3)
    odometry = keep & (kinds == EDGE_KIND_ODOMETRY)
    loop_closure = keep & (kinds == EDGE_KIND_LOOP_CLOSURE)
    other = keep & ~odometry & ~loop_closure
    points = {
        "keyframes": (Marker.SPHERE_LIST, t, keyframe_diameter),
        "keyframe_headings": (Marker.LINE_LIST, headings, edge_width),
        "odometry_edges": (Marker.LINE_LIST, segments[odometry].reshape(-1, 3), edge_width),
        "loop_closure_edges": (Marker.LINE_LIST, segments[loop_closure].reshape(-1, 3), edge_width),
        "other_edges": (Marker.LINE_LIST, segments[other].reshape(-1, 3), edge_width),
        "rejected_edges": (Marker.LINE_LIST, segments[~keep].reshape(-1, 3), edge_width),
    }
    return [ListMarker(namespace, marker_type, Marker.ADD if len(xyz) else Marker.DELETE, scale,
                       MARKER_NAMESPACES[namespace], xyz)
            for namespace, (marker_type, xyz, scale) in points.items()]


def graph_markers(rotations, translations, edge_i, edge_j, edge_kinds, frame_id: str, stamp_ns: int,
                  accepted=None, keyframe_diameter: float = 0.2, edge_width: float = 0.05) -> MarkerArray:
    """``MarkerArray`` of :func:`graph_marker_lists` (one header for all markers)."""
    header = _header(stamp_ns, frame_id)
    return MarkerArray(markers=[_marker(spec, header) for spec in graph_marker_lists(
        rotations, translations, edge_i, edge_j, edge_kinds, accepted, keyframe_diameter, edge_width)])


def graph_markers_cdr(rotations, translations, edge_i, edge_j, edge_kinds, frame_id: str, stamp_ns: int,
                      accepted=None, keyframe_diameter: float = 0.2, edge_width: float = 0.05) -> bytes:
    """CDR bytes of the :func:`graph_markers` message, written from the arrays (:mod:`msg_adapters.marker_cdr`)."""
    return marker_array_cdr(graph_marker_lists(rotations, translations, edge_i, edge_j, edge_kinds, accepted,
                                               keyframe_diameter, edge_width), frame_id, stamp_ns)


def diagnostics_message(
    stamp_ns: int, name: str, level: int | bytes, message: str, key_values: Mapping[str, object], hardware_id: str = ""
) -> DiagnosticArray:
    """``DiagnosticArray`` with one status. ``level`` is 0..3 (OK, WARN, ERROR, STALE) or the
    message's byte constant; values are written with ``str`` in the mapping's order."""
    if isinstance(level, (bytes, bytearray)):
        level_byte = bytes(level)
    else:
        level_byte = bytes([int(level)]) if 0 <= int(level) <= 3 else b""
    if level_byte not in DIAGNOSTIC_LEVELS:
        raise ValueError(f"diagnostic level must be 0..3, got {level!r}")
    status = DiagnosticStatus(
        level=level_byte, name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in key_values.items()],
    )
    return DiagnosticArray(header=Header(stamp=ns_to_stamp(stamp_ns)), status=[status])
