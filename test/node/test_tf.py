"""``map -> odom`` on ``/tf`` (tf2_msgs/TFMessage, built into the venv by ``make setup``), as RViz and Nav2 take it.

A second process subscribes to ``/tf``, composes the received ``map -> odom`` (stamped the odometry
stamp plus ``transform_timeout_s``, as slam_toolbox stamps it) with the odometry's ``odom -> base_link``
of that odometry stamp and gets the node's ``~/pose`` (to 1e-6 m); the node's MCAP log holds ``/tf`` and
``rosbags`` decodes it.
"""

from __future__ import annotations

import time

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from rosbags.highlevel import AnyReader
from test_node_integration import (  # noqa: F401  (ros_env: the fixture)
    NS,
    RATE_HZ,
    T0,
    TOPICS,
    bag_message,
    circle_pose,
    loop_msg,
    ros_env,
    start_node,
)
from tf2_msgs.msg import TFMessage

from msg_adapters.odometry import odometry_message
from pgo_chordal.cli.replay import ReplayClient
from pgo_chordal.core import se3
from pgo_chordal.node.params import NodeSettings

SAMPLES = 400
DRIFT = 1.02  # odometry travels 2% too far: the loop closure corrects it, map -> odom is not the identity
TIMEOUT_S = 0.25  # transform_timeout_s, not the default: the stamp offset is the parameter's


def _drifting_odometry(k: int):
    R, t = circle_pose(k)
    return R, t * DRIFT, odometry_message(T0 + k * NS // RATE_HZ, R, t * DRIFT, "odom", "base_link",
                                          np.diag([1e-4] * 3 + [1e-6] * 3) * (k + 1))


def _rt(transform) -> tuple[np.ndarray, np.ndarray]:
    q, p = transform.rotation, transform.translation
    return se3.quat_to_rotmat(np.array([q.x, q.y, q.z, q.w])), np.array([p.x, p.y, p.z])


def test_map_to_odom_on_tf_composes_with_odometry_to_the_corrected_pose(ros_env, tmp_path):  # noqa: F811
    assert NodeSettings().transform_timeout_s != TIMEOUT_S
    node, log = start_node(ros_env, tmp_path, seal_delay_s=0.0, log_backend="mcap", mcap_path=tmp_path / "run.mcap",
                           transform_timeout_s=TIMEOUT_S)
    client = ReplayClient(TOPICS)
    tf_by_stamp, poses = {}, {}

    def on_tf(msg):
        for transform in msg.transforms:
            if transform.header.frame_id == "map" and transform.child_frame_id == "odom":
                stamp = transform.header.stamp.sec * NS + transform.header.stamp.nanosec
                tf_by_stamp[stamp - round(TIMEOUT_S * NS)] = _rt(transform.transform)  # by odometry stamp

    def on_pose(msg):
        p = msg.pose.pose.position
        poses[msg.header.stamp.sec * NS + msg.header.stamp.nanosec] = np.array([p.x, p.y, p.z])

    client.node.create_subscription(TFMessage, "/tf", on_tf, 1000)
    client.node.create_subscription(PoseWithCovarianceStamped, "/pgo_chordal/pose", on_pose, 1000)
    odometry = [_drifting_odometry(k) for k in range(SAMPLES)]
    try:
        client.wait_for_node(node, 60)
        messages = [bag_message("/odom", msg) for _, _, msg in odometry]
        messages.append(bag_message("/loop_closure", loop_msg(0, SAMPLES - 1)))
        messages += [bag_message("/odom", _drifting_odometry(k)[2]) for k in range(SAMPLES, SAMPLES + 20)]
        client.play(messages, None, node)
        client.wait_taken(node, 60)
        client.wait_idle(node, 60)
        deadline = time.monotonic() + 10
        last = T0 + (SAMPLES + 19) * NS // RATE_HZ
        while time.monotonic() < deadline and not (last in tf_by_stamp and last in poses):
            client.spin_once(0.1)
    finally:
        client.close()
        assert node.stop() == 0, log.read_text()[-2000:]
    assert last in tf_by_stamp and last in poses, f"{len(tf_by_stamp)} /tf, {len(poses)} poses received"
    # ~/pose goes out per slice of the input backlog, /tf at its period: compare at every stamp with both
    after_closure = [k for k in range(SAMPLES, SAMPLES + 20) if T0 + k * NS // RATE_HZ in set(tf_by_stamp) & set(poses)]
    assert after_closure and after_closure[-1] == SAMPLES + 19
    worst = 0.0
    for k in after_closure:
        stamp = T0 + k * NS // RATE_HZ
        map_R, map_t = tf_by_stamp[stamp]
        R, t, _ = _drifting_odometry(k)
        worst = max(worst, float(np.linalg.norm(se3.compose(map_R, map_t, R, t)[1] - poses[stamp])))
    assert worst < 1e-6
    assert np.linalg.norm(tf_by_stamp[last][1]) > 1e-3  # a real correction, not the identity
    with AnyReader([tmp_path / "run.mcap"]) as reader:
        connections = [c for c in reader.connections if c.topic == "/tf"]
        assert connections and connections[0].msgtype == "tf2_msgs/msg/TFMessage"
        decoded = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=connections)]
    assert len(decoded) >= len(tf_by_stamp) > 0 and decoded[-1].transforms[0].child_frame_id == "odom"


def test_tf_carries_the_correction_of_an_optimisation_with_no_odometry_after_it(ros_env, tmp_path):  # noqa: F811
    """The loop closure is the last input: /tf still gets the optimised map -> odom (sent after the run), at
    the newest odometry stamp plus transform_timeout_s, equal to ~/map_to_odom's."""
    node, log = start_node(ros_env, tmp_path, seal_delay_s=0.0, transform_timeout_s=TIMEOUT_S)
    client = ReplayClient(TOPICS)
    tf_received, map_to_odom = [], []

    def on_tf(msg):
        tf_received.extend((t.header.stamp.sec * NS + t.header.stamp.nanosec, _rt(t.transform))
                           for t in msg.transforms if t.child_frame_id == "odom")

    client.node.create_subscription(TFMessage, "/tf", on_tf, 1000)
    client.node.create_subscription(
        TransformStamped, "/pgo_chordal/map_to_odom",
        lambda m: map_to_odom.append((m.header.stamp.sec * NS + m.header.stamp.nanosec, _rt(m.transform))), 1000)
    last = T0 + (SAMPLES - 1) * NS // RATE_HZ
    try:
        client.wait_for_node(node, 60)
        messages = [bag_message("/odom", _drifting_odometry(k)[2]) for k in range(SAMPLES)]
        messages.append(bag_message("/loop_closure", loop_msg(0, SAMPLES - 1)))
        client.play(messages, None, node)
        client.wait_taken(node, 60)
        client.wait_idle(node, 60)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (
                map_to_odom and tf_received and np.linalg.norm(tf_received[-1][1][1]) > 1e-3):
            client.spin_once(0.1)
    finally:
        client.close()
        assert node.stop() == 0, log.read_text()[-2000:]
    stamp, (R, t) = tf_received[-1]
    assert stamp == last + round(TIMEOUT_S * NS)
    assert np.linalg.norm(t) > 1e-3  # the optimised correction, not the odometry-only identity
    assert map_to_odom[-1][0] == last
    assert np.allclose(R, map_to_odom[-1][1][0], atol=1e-12) and np.allclose(t, map_to_odom[-1][1][1], atol=1e-12)
