"""``visualization_msgs/MarkerArray`` of list markers serialised straight from numpy arrays.

:func:`msg_adapters.outputs.graph_markers` builds one ``geometry_msgs/Point`` object per
keyframe and per edge end; at 2 500 keyframes that and rclpy's conversion to CDR hold the
optimiser thread (and the GIL) for tens of milliseconds on every publication.
:func:`marker_array_cdr` writes the same message's CDR bytes (plain CDR, little endian, as
:mod:`msg_adapters.path_cdr`), the points block as one numpy buffer, to be published as
serialised data and logged as is.

Layout of one ``Marker`` (Jazzy), alignment relative to the end of the encapsulation header::

    Header header; string ns; int32 id, type, action; Pose pose (7 float64);
    Vector3 scale (3 float64); ColorRGBA color (4 float32); Duration lifetime;
    bool frame_locked; Point[] points (3 float64 each); ColorRGBA[] colors;
    string texture_resource; CompressedImage texture (Header, string format, uint8[] data);
    UVCoordinate[] uv_coordinates; string text; string mesh_resource;
    MeshFile mesh_file (string filename, uint8[] data); bool mesh_use_embedded_materials

Only what :func:`outputs.graph_markers` sets is variable (header, namespace, type, action,
scale, colour, points); every other field has its default (identity pose, empty sequences
and strings, false).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from msg_adapters.path_cdr import CDR_LE_HEADER, _sec_nanosec

__all__ = ["ListMarker", "marker_array_cdr"]


@dataclass(frozen=True)
class ListMarker:
    """One list marker (``SPHERE_LIST``, ``LINE_LIST``, ...): what :func:`marker_array_cdr` writes per marker."""

    namespace: str
    marker_type: int
    action: int
    scale: float
    rgba: tuple[float, float, float, float]
    points: np.ndarray  # (K, 3)


class _CdrWriter:
    """Appends CDR primitives with their alignment (offsets relative to the encapsulation's end)."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0

    def _put(self, data: bytes) -> None:
        self._parts.append(data)
        self._size += len(data)

    def align(self, alignment: int) -> None:
        pad = -self._size % alignment
        if pad:
            self._put(b"\x00" * pad)

    def pack(self, alignment: int, fmt: str, *values) -> None:
        self.align(alignment)
        self._put(struct.pack("<" + fmt, *values))

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\x00"
        self.pack(4, "I", len(data))
        self._put(data)

    def empty_sequence(self) -> None:
        self.pack(4, "I", 0)

    def points(self, xyz: np.ndarray) -> None:
        self.pack(4, "I", xyz.shape[0])
        if xyz.shape[0]:
            self.align(8)
            self._put(np.ascontiguousarray(xyz, dtype="<f8").tobytes())

    def header(self, sec: int, nanosec: int, frame_id: str) -> None:
        self.pack(4, "iI", sec, nanosec)
        self.string(frame_id)

    def getvalue(self) -> bytes:
        return CDR_LE_HEADER + b"".join(self._parts)


def marker_array_cdr(markers: list[ListMarker], frame_id: str, stamp_ns: int) -> bytes:
    """CDR bytes of a ``MarkerArray`` of list markers sharing one header (marker ``id`` 0 each)."""
    secs, nanosecs = _sec_nanosec(np.array([int(stamp_ns)], dtype=np.int64))  # path_cdr's range check
    sec, nanosec = int(secs[0]), int(nanosecs[0])
    out = _CdrWriter()
    out.pack(4, "I", len(markers))
    for marker in markers:
        points = np.asarray(marker.points, dtype=float).reshape(-1, 3)
        out.header(sec, nanosec, frame_id)
        out.string(marker.namespace)
        out.pack(4, "iii", 0, int(marker.marker_type), int(marker.action))
        out.pack(8, "7d", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # identity pose
        out.pack(8, "3d", marker.scale, marker.scale, marker.scale)
        out.pack(4, "4f", *marker.rgba)
        out.pack(4, "iI", 0, 0)  # lifetime 0: forever
        out.pack(1, "?", False)  # frame_locked
        out.points(points)
        out.empty_sequence()  # colors
        out.string("")  # texture_resource
        out.header(0, 0, "")  # texture.header
        out.string("")  # texture.format
        out.empty_sequence()  # texture.data
        out.empty_sequence()  # uv_coordinates
        out.string("")  # text
        out.string("")  # mesh_resource
        out.string("")  # mesh_file.filename
        out.empty_sequence()  # mesh_file.data
        out.pack(1, "?", False)  # mesh_use_embedded_materials
    return out.getvalue()
