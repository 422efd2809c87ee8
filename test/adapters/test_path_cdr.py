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
from msg_adapters.path_cdr import QuaternionCache, path_cdr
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


def test_a_quaternion_cache_gives_the_same_bytes_along_a_growing_path_whose_poses_move(rng):
    cache = QuaternionCache()
    R, t = se3.exp_so3(rng.normal(size=(40, 3))), rng.normal(size=(40, 3))
    for step in range(6):
        n = 40 + 7 * step
        if step:  # a region moves (as after a local run), new poses are appended, one shrink (a restore)
            R = np.concatenate([R, se3.exp_so3(rng.normal(size=(n - R.shape[0], 3)))])
            t = np.concatenate([t, rng.normal(size=(n - t.shape[0], 3))])
            moved = rng.choice(n, size=5, replace=False)
            R[moved] = se3.exp_so3(rng.normal(size=(5, 3)))
        stamps = T0 + np.arange(n) * 10**8
        assert path_cdr(stamps, R, t, "map", quaternions=cache) == path_cdr(stamps, R, t, "map")
    assert path_cdr(stamps[:10], R[:10], t[:10], "map", quaternions=cache) == path_cdr(stamps[:10], R[:10], t[:10],
                                                                                       "map")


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
