"""``nav_msgs/Path`` serialised straight from numpy arrays (CDR bytes for ``Publisher.publish``).

:func:`msg_adapters.outputs.path_message` builds one Python object per pose: for a
2000-keyframe path that is ~35 ms, and rclpy's conversion to CDR another ~25 ms, on every
publication (and on the latency of every loop closure). :func:`path_cdr` writes the same
message's CDR bytes with a few vectorised numpy assignments (~1 ms), to be published as
serialised data (``publisher.publish(data)``) and logged as is.

The bytes are plain CDR, little endian (encapsulation ``00 01 00 00``), alignment relative to
the end of the encapsulation header, padding zero, as rosbags and Fast CDR write it::

    Header   int32 sec, uint32 nanosec, string frame_id   (uint32 length incl. NUL, chars, NUL)
    uint32   number of poses
    per pose int32 sec, uint32 nanosec, string frame_id, pad to 8,
             float64 position x y z, float64 orientation x y z w

Every pose carries the path's ``frame_id`` and its own stamp, as ``path_message`` does;
quaternions come from the same :func:`pgo_chordal.core.se3.rotmat_to_quat`.
"""

from __future__ import annotations

import struct
import threading

import numpy as np

from msg_adapters.stamps import NS_PER_S
from pgo_chordal.core import se3

__all__ = ["CDR_LE_HEADER", "QuaternionCache", "path_cdr"]

CDR_LE_HEADER = b"\x00\x01\x00\x00"
_POSE_BYTES = 7 * 8


def _align(offset: int, alignment: int) -> int:
    return -(-offset // alignment) * alignment


def _sec_nanosec(stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sec, nanosec = np.divmod(stamps_ns, NS_PER_S)
    if sec.size and (sec.min() < -(2**31) or sec.max() >= 2**31):
        raise ValueError("stamp seconds do not fit builtin_interfaces/Time.sec (int32)")
    return sec.astype("<i4"), nanosec.astype("<u4")


def _write_poses(block: np.ndarray, frame: bytes, pose_offset: int, sec, nanosec, values) -> None:
    """Fill ``block`` (K, size) uint8 rows, one PoseStamped each, starting 4-aligned."""
    length = len(frame)
    block[:, 0:4] = sec.view(np.uint8).reshape(-1, 4)
    block[:, 4:8] = nanosec.view(np.uint8).reshape(-1, 4)
    block[:, 8:12] = np.frombuffer(struct.pack("<I", length), dtype=np.uint8)
    block[:, 12:12 + length] = np.frombuffer(frame, dtype=np.uint8)
    block[:, pose_offset:pose_offset + _POSE_BYTES] = values.astype("<f8").view(np.uint8).reshape(-1, _POSE_BYTES)


class QuaternionCache:
    """:func:`~pgo_chordal.core.se3.rotmat_to_quat` of successive paths, computed only for the rotations that
    differ from the previous path's: a loop closure moves a region of a long path, not all of it (at 50 000
    poses the conversion is ~8 ms, the comparison ~1 ms)."""

    def __init__(self) -> None:
        self._rotations = np.zeros((0, 3, 3))
        self._quaternions = np.zeros((0, 4))
        self._lock = threading.Lock()  # the previous path's rotations and quaternions change together

    def __call__(self, rotations) -> np.ndarray:
        R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
        with self._lock:
            return self._update(R)

    def _update(self, R: np.ndarray) -> np.ndarray:
        known = min(R.shape[0], self._rotations.shape[0])
        changed = np.ones(R.shape[0], dtype=bool)
        changed[:known] = np.any(R[:known] != self._rotations[:known], axis=(1, 2))
        q = np.empty((R.shape[0], 4))
        q[:known] = self._quaternions[:known]
        redo = np.flatnonzero(changed)
        q[redo] = se3.rotmat_to_quat(R[redo])
        self._rotations, self._quaternions = R.copy(), q
        return q


def path_cdr(stamps_ns, rotations, translations, frame_id: str, header_stamp_ns: int | None = None,
             quaternions: QuaternionCache | None = None) -> bytes:
    """CDR bytes of the ``nav_msgs/Path`` that ``outputs.path_message`` builds from the same arguments;
    ``quaternions``: a cache of the previous path's (the same bytes, less work)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=float).reshape(-1, 3)
    n = stamps.shape[0]
    if R.shape[0] != n or t.shape[0] != n:
        raise ValueError(f"{n} stamps for {R.shape[0]} rotations and {t.shape[0]} translations")
    if header_stamp_ns is None:
        header_stamp_ns = int(stamps[-1]) if n else 0
    frame = frame_id.encode("utf-8") + b"\x00"
    head_sec, head_nanosec = _sec_nanosec(np.array([header_stamp_ns], dtype=np.int64))
    head = struct.pack("<iII", int(head_sec[0]), int(head_nanosec[0]), len(frame)) + frame
    count_at = _align(len(head), 4)
    first = count_at + 4
    # the first pose may start 4- but not 8-aligned; every later one starts 8-aligned (a pose ends on 8)
    first_pose_offset = _align(first + 12 + len(frame), 8) - first
    first_size = first_pose_offset + _POSE_BYTES
    rest_pose_offset = _align(12 + len(frame), 8)
    rest_size = rest_pose_offset + _POSE_BYTES
    total = first + (first_size + (n - 1) * rest_size if n else 0)
    payload = np.zeros(total, dtype=np.uint8)
    payload[: len(head)] = np.frombuffer(head, dtype=np.uint8)
    payload[count_at:first] = np.frombuffer(struct.pack("<I", n), dtype=np.uint8)
    if n:
        sec, nanosec = _sec_nanosec(stamps)
        values = np.concatenate([t, (quaternions or se3.rotmat_to_quat)(R)], axis=1)  # x y z qx qy qz qw
        _write_poses(payload[first:first + first_size].reshape(1, first_size), frame, first_pose_offset,
                     sec[:1], nanosec[:1], values[:1])
        if n > 1:
            _write_poses(payload[first + first_size:].reshape(n - 1, rest_size), frame, rest_pose_offset,
                         sec[1:], nanosec[1:], values[1:])
    return CDR_LE_HEADER + payload.tobytes()
