"""What the node says about the back-end's outcomes, and about publishers it cannot hear (a live ``pgo_node``).

Each input the back-end takes but does not simply use is warned about by name, rate-limited per reason,
with the back-end's own words: a loop closure ahead of its odometry (``held``, then placed when the
odometry arrives), the same loop closure twice (``duplicate``), an odometry frame change (a new segment,
the back-end's ``odometry_segment`` notice: the node passes ``frame_id/child_frame_id``). A best-effort
odometry publisher (whose messages a reliable subscription never receives) is warned about and counted.
"""

from __future__ import annotations

import time

import pytest
import test_node_integration as integration
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from test_node_integration import TOPICS, bag_message, counts, loop_msg, odom_msg, start_node, wait_for_log

from pgo_chordal.cli.replay import ReplayClient

ros_env = integration.ros_env  # the fixture: private ROS_DOMAIN_ID, localhost discovery


@pytest.fixture(scope="module")
def node(ros_env, tmp_path_factory):
    """A node fed 10 s of the circle drive (200 odometry messages)."""
    tmp = tmp_path_factory.mktemp("outcomes")
    process, log = start_node(ros_env, tmp, seal_delay_s=0.0)
    client = ReplayClient(TOPICS)
    try:
        client.wait_for_node(process, 60)
        client.play([bag_message("/odom", odom_msg(k)) for k in range(200)], None, process)
        client.wait_idle(process, 60)
        yield {"node": process, "client": client, "log": log}
    finally:
        client.close()
        status = process.stop()
    assert status == 0, log.read_text()[-3000:]


def send(node, *messages) -> dict:
    client = node["client"]
    client.play(list(messages), None, node["node"])
    return client.wait_idle(node["node"], 60)


def test_a_duplicate_loop_closure_is_warned_about_and_counted(node):
    first = send(node, bag_message("/loop_closure", loop_msg(10, 190)))
    again = send(node, bag_message("/loop_closure", loop_msg(10, 190)))
    assert counts(again, "loop_closures_duplicate") == counts(first, "loop_closures_duplicate") + 1
    assert counts(again, "loop_closure_edges") == counts(first, "loop_closure_edges")
    log = wait_for_log(node["log"], "loop_closure message [duplicate]")
    assert "loop_closure message [duplicate]: the same as" in log


def test_a_loop_closure_ahead_of_its_odometry_is_held_then_placed(node):
    before = send(node)
    held = send(node, bag_message("/loop_closure", loop_msg(20, 230)))  # t_j 1.5 s after the newest odometry
    assert counts(held, "loop_closures_held") == counts(before, "loop_closures_held") + 1
    assert "loop_closure message [held]: held:" in wait_for_log(node["log"], "loop_closure message [held]")
    placed = send(node, *[bag_message("/odom", odom_msg(k)) for k in range(200, 260)])
    assert counts(placed, "loop_closures_held") == counts(before, "loop_closures_held")
    assert counts(placed, "loop_closures_accepted") == counts(before, "loop_closures_accepted") + 1


def test_an_odometry_frame_change_starts_a_segment_and_is_warned_about(node):
    before = send(node)
    restarted = [bag_message("/odom", odom_msg(k, child_frame_id="base_link_2")) for k in range(260, 300)]
    after = send(node, *restarted)
    assert counts(after, "odometry_segments") == counts(before, "odometry_segments") + 1
    log = wait_for_log(node["log"], "[odometry_segment]")
    assert "[odometry_segment] odometry segment" in log
    node["node"].check_alive()


def test_a_best_effort_publisher_is_warned_about_and_counted(node):
    client = node["client"]
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    publisher = client.node.create_publisher(Odometry, "/odom", best_effort)
    try:
        deadline = time.monotonic() + 20
        values = send(node)
        while counts(values, "odometry_incompatible_publishers") < 1 and time.monotonic() < deadline:
            publisher.publish(serialize_message(odom_msg(400)))
            values = client._fresh_diagnostics(node["node"], deadline + 5)
        assert counts(values, "odometry_incompatible_publishers") >= 1
        log = wait_for_log(node["log"], "offers QoS incompatible")
        assert "a publisher on odometry offers QoS incompatible with the node's (policy RELIABILITY)" in log
    finally:
        client.node.destroy_publisher(publisher)
