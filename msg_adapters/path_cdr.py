"""``nav_msgs/Path`` serialised straight from numpy arrays (CDR bytes for ``Publisher.publish``).

:func:`msg_adapters.outputs.path_message` builds one Python object per pose: for a
2000-keyframe path that is ~35 ms, and rclpy's conversion to CDR another ~25 ms, on every
publication (and on the latency of every loop closure). :func:`path_cdr` writes the same
message's CDR bytes with a few vectorised numpy assignments (~1 ms), to be published as
serialised data (``publisher.publish(data)``) and logged as is. :class:`PathWriter` writes
successive paths into one buffer, rewriting only the poses that changed (what the node publishes
after each loop closure: a region moved, a few keyframes appended).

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
from pgo_chordal.core.arrays import differing_rows

__all__ = ["CDR_LE_HEADER", "PathWriter", "path_cdr"]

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
    """Fill ``block`` (K, size) uint8 rows, one PoseStamped each, starting 4-aligned; ``values``: (K, 56) bytes of
    x y z qx qy qz qw (little-endian float64)."""
    length = len(frame)
    block[:, 0:4] = sec.view(np.uint8).reshape(-1, 4)
    block[:, 4:8] = nanosec.view(np.uint8).reshape(-1, 4)
    block[:, 8:12] = np.frombuffer(struct.pack("<I", length), dtype=np.uint8)
    block[:, 12:12 + length] = np.frombuffer(frame, dtype=np.uint8)
    block[:, pose_offset:pose_offset + _POSE_BYTES] = values


class PathWriter:
    """:func:`path_cdr` of successive paths, rewriting only what differs from the previous path's bytes.

    A loop closure moves a region of a long path, and new keyframes are appended: the poses whose rotation and
    translation are those of the previous call, with the same stamp at the same index, keep their bytes (at
    50 000 poses writing every pose is ~10 ms, the comparison ~1 ms). A different frame id rewrites everything.
    The bytes returned are always :func:`path_cdr`'s for the same arguments.
    """

    def __init__(self) -> None:
        self._buffer = np.zeros(0, dtype=np.uint8)  # encapsulation header + payload, capacity >= the last path
        self._frame: bytes | None = None
        self._stamps = np.zeros(0, dtype=np.int64)
        self._rotations = np.zeros((0, 3, 3))
        self._translations = np.zeros((0, 3))
        self._lock = threading.Lock()  # the buffer and the previous path change together

    def __call__(self, stamps_ns, rotations, translations, frame_id: str,
                 header_stamp_ns: int | None = None) -> bytes:
        stamps, R, t = _arrays(stamps_ns, rotations, translations)
        with self._lock:
            return self._write(stamps, R, t, frame_id, header_stamp_ns)

    def _write(self, stamps, R, t, frame_id: str, header_stamp_ns: int | None) -> bytes:
        n = stamps.shape[0]
        layout = _Layout(frame_id, n)
        known = min(n, self._stamps.shape[0]) if layout.frame == self._frame else 0
        same = stamps[:known] == self._stamps[:known]
        if not same.all():
            known = int(np.argmin(same))  # a stamp differs: its pose and every later one are written anew
        size = len(CDR_LE_HEADER) + layout.total
        if self._buffer.size < size:
            grown = np.zeros(max(size, self._buffer.size + self._buffer.size // 2), dtype=np.uint8)
            grown[: self._buffer.size] = self._buffer
            self._buffer = grown
        buffer = self._buffer
        buffer[: len(CDR_LE_HEADER)] = np.frombuffer(CDR_LE_HEADER, dtype=np.uint8)
        payload = buffer[len(CDR_LE_HEADER):size]
        layout.write_header(payload, stamps, header_stamp_ns)
        moved = np.zeros(known, dtype=bool)
        moved[differing_rows(R[:known], self._rotations[:known])] = True
        moved[differing_rows(t[:known], self._translations[:known])] = True
        if np.count_nonzero(moved) > known // 4:  # most poses moved (a whole-graph run): slices beat scattered rows
            moved, known = moved[:0], 0
        layout.write_poses(payload, np.flatnonzero(moved), known, stamps, R, t)
        self._frame, self._stamps, self._rotations, self._translations = layout.frame, stamps.copy(), R.copy(), t.copy()
        return buffer[:size].tobytes()


def _arrays(stamps_ns, rotations, translations) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=float).reshape(-1, 3)
    n = stamps.shape[0]
    if R.shape[0] != n or t.shape[0] != n:
        raise ValueError(f"{n} stamps for {R.shape[0]} rotations and {t.shape[0]} translations")
    return stamps, R, t


class _Layout:
    """Where each part of an ``n``-pose path in ``frame_id`` lies in the payload (after the encapsulation header)."""

    def __init__(self, frame_id: str, n: int) -> None:
        self.frame = frame_id.encode("utf-8") + b"\x00"
        self.n = n
        self.count_at = _align(12 + len(self.frame), 4)
        self.first = self.count_at + 4
        # the first pose may start 4- but not 8-aligned; every later one starts 8-aligned (a pose ends on 8)
        self.first_pose_offset = _align(self.first + 12 + len(self.frame), 8) - self.first
        self.first_size = self.first_pose_offset + _POSE_BYTES
        self.rest_pose_offset = _align(12 + len(self.frame), 8)
        self.rest_size = self.rest_pose_offset + _POSE_BYTES
        self.total = self.first + (self.first_size + (n - 1) * self.rest_size if n else 0)

    def write_header(self, payload: np.ndarray, stamps: np.ndarray, header_stamp_ns: int | None) -> None:
        if header_stamp_ns is None:
            header_stamp_ns = int(stamps[-1]) if self.n else 0
        head_sec, head_nanosec = _sec_nanosec(np.array([header_stamp_ns], dtype=np.int64))
        head = struct.pack("<iII", int(head_sec[0]), int(head_nanosec[0]), len(self.frame)) + self.frame
        payload[: self.first] = 0
        payload[: len(head)] = np.frombuffer(head, dtype=np.uint8)
        payload[self.count_at:self.first] = np.frombuffer(struct.pack("<I", self.n), dtype=np.uint8)

    def write_poses(self, payload: np.ndarray, moved: np.ndarray, new_from: int, stamps: np.ndarray,
                    R: np.ndarray, t: np.ndarray) -> None:
        """Write poses ``new_from`` on whole (stamp, frame, values), and the values of poses ``moved``
        (ascending, each below ``new_from``)."""
        n = self.n
        if n == 0:
            return
        rows = np.concatenate([moved, np.arange(new_from, n)])
        values = np.concatenate([t[rows], se3.rotmat_to_quat(R[rows])], axis=1)  # x y z qx qy qz qw
        values = values.astype("<f8").view(np.uint8).reshape(-1, _POSE_BYTES)
        first = payload[self.first:self.first + self.first_size].reshape(1, self.first_size)
        rest = payload[self.first + self.first_size:self.total].reshape(n - 1, self.rest_size)
        sec, nanosec = _sec_nanosec(stamps[new_from:])
        new_values = values[moved.size:]
        if new_from == 0:
            first[:] = 0
            _write_poses(first, self.frame, self.first_pose_offset, sec[:1], nanosec[:1], new_values[:1])
        skip = 1 if new_from == 0 else 0  # the new poses after the first one
        start = max(new_from, 1) - 1
        rest[start:] = 0
        _write_poses(rest[start:], self.frame, self.rest_pose_offset, sec[skip:], nanosec[skip:], new_values[skip:])
        moved_values = values[: moved.size]
        if moved.size and moved[0] == 0:
            first[0, self.first_pose_offset:self.first_pose_offset + _POSE_BYTES] = moved_values[0]
            moved, moved_values = moved[1:], moved_values[1:]
        rest[moved - 1, self.rest_pose_offset:self.rest_pose_offset + _POSE_BYTES] = moved_values


def path_cdr(stamps_ns, rotations, translations, frame_id: str, header_stamp_ns: int | None = None) -> bytes:
    """CDR bytes of the ``nav_msgs/Path`` that ``outputs.path_message`` builds from the same arguments."""
    stamps, R, t = _arrays(stamps_ns, rotations, translations)
    layout = _Layout(frame_id, stamps.shape[0])
    payload = np.zeros(layout.total, dtype=np.uint8)
    layout.write_header(payload, stamps, header_stamp_ns)
    layout.write_poses(payload, np.zeros(0, dtype=np.int64), 0, stamps, R, t)
    return CDR_LE_HEADER + payload.tobytes()
