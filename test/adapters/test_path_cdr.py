"""``msg_adapters.path_cdr`` / ``marker_cdr``: the numpy-built Path and MarkerArray CDR is exactly what rclpy + rosbags
write."""

from __future__ import annotations

import numpy as np
import pytest
from nav_msgs.msg import Path
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import MarkerArray

from msg_adapters import outputs
from msg_adapters.bag import canonical_cdr
from msg_adapters.path_cdr import PathWriter, path_cdr
from pgo_chordal.core import se3
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, EDGE_KIND_OTHER

T0 = 1_700_000_000 * 1_000_000_000


# frame names of every length mod 8 move the pose block against the 8-byte alignment
@pytest.mark.parametrize("frame_id", ["", "m", "ma", "map", "odom", "world", "world_", "base_lin", "mäp"])
@pytest.mark.parametrize("n", [0, 1, 2, 7])
def test_bytes_equal_rclpy_serialisation_with_zero_padding(rng, frame_id, n):
    R = se3.exp_so3(rng.normal(size=(n, 3)))
    t = rng.normal(scale=50.0, size=(n, 3))
    stamps = T0 + np.cumsum(rng.integers(1, 10**9, size=n))
    ours = path_cdr(stamps, R, t, frame_id)
    reference = serialize_message(outputs.path_message(stamps, R, t, frame_id))
    # rclpy leaves padding bytes uninitialised; rosbags re-encodes with zero padding, as we write it
    assert ours == canonical_cdr(reference, "nav_msgs/msg/Path")
    assert deserialize_message(ours, Path) == outputs.path_message(stamps, R, t, frame_id)


def test_a_path_writer_gives_path_cdrs_bytes_along_a_growing_path_whose_poses_move(rng):
    writer = PathWriter()
    R, t = se3.exp_so3(rng.normal(size=(40, 3))), rng.normal(size=(40, 3))
    stamps = T0 + np.arange(40) * 10**8
    frame = "map"
    for step in range(12):
        n = 40 + 7 * step
        if step:  # a region moves (as after a local run), new poses are appended
            R = np.concatenate([R, se3.exp_so3(rng.normal(size=(n - R.shape[0], 3)))])
            t = np.concatenate([t, rng.normal(size=(n - t.shape[0], 3))])
            stamps = T0 + np.arange(n) * 10**8
            moved = rng.choice(n, size=5, replace=False)
            R[moved] = se3.exp_so3(rng.normal(size=(5, 3)))
            t[moved[:2]] += 1.0
        if step == 3:
            R[0] = se3.exp_so3(rng.normal(size=3))  # the first pose (its own alignment) moves
        if step == 5:
            stamps = stamps.copy()
            stamps[20:] += 1  # a stamp differs: that pose and every later one are written anew
        if step == 7:
            frame = "world_"  # another frame: every offset moves
        if step == 9:
            t = t + 0.5  # every pose moved (a whole-graph run)
        header = None if step % 2 else int(stamps[0]) + 3
        assert writer(stamps, R, t, frame, header) == path_cdr(stamps, R, t, frame, header), step
    for n in (10, 1, 0, 30):  # shorter (a restore), empty, then growing again
        assert writer(stamps[:n], R[:n], t[:n], frame) == path_cdr(stamps[:n], R[:n], t[:n], frame), n


def test_header_stamp_override_and_default(rng):
    R, t = se3.exp_so3(rng.normal(size=(3, 3))), rng.normal(size=(3, 3))
    stamps = T0 + np.arange(3) * 10**8
    assert deserialize_message(path_cdr(stamps, R, t, "map"), Path).header.stamp.nanosec == 2 * 10**8
    msg = deserialize_message(path_cdr(stamps, R, t, "map", header_stamp_ns=T0 + 5), Path)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (T0 // 10**9, 5)


def test_mismatched_lengths_are_refused(rng):
    with pytest.raises(ValueError):
        path_cdr(np.arange(3), np.tile(np.eye(3), (2, 1, 1)), np.zeros((3, 3)), "map")


# ---------------------------------------------------------------------------- MarkerArray (marker_cdr)
@pytest.mark.parametrize("frame_id", ["", "m", "map", "odom", "world", "base_lin", "mäp"])
@pytest.mark.parametrize("n", [1, 2, 5])
def test_marker_array_bytes_equal_rclpy_serialisation(rng, frame_id, n):
    R = se3.exp_so3(rng.normal(size=(n, 3)))
    t = rng.normal(scale=50.0, size=(n, 3))
    edge_i, edge_j = np.arange(n - 1), np.arange(1, n)
    kinds = rng.choice([EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_OTHER], size=n - 1)
    accepted = rng.random(n - 1) < 0.7  # some namespaces empty (DELETE markers), some not
    stamp = T0 + int(rng.integers(0, 10**9))
    ours = outputs.graph_markers_cdr(R, t, edge_i, edge_j, kinds, frame_id, stamp, accepted=accepted)
    message = outputs.graph_markers(R, t, edge_i, edge_j, kinds, frame_id, stamp, accepted=accepted)
    assert ours == canonical_cdr(serialize_message(message), "visualization_msgs/msg/MarkerArray")
    decoded = {m.ns: m for m in deserialize_message(ours, MarkerArray).markers}
    np.testing.assert_array_equal([[p.x, p.y, p.z] for p in decoded["keyframes"].points], t)
    assert [m.header.frame_id for m in decoded.values()] == [frame_id] * len(outputs.MARKER_NAMESPACES)
