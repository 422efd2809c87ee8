"""Hostile input to ``pgo-chordal replay``: wrong-typed bag topics, and an odometry flood into a live node.

* a bag whose ``/odom`` is no ``nav_msgs/Odometry`` (or has no ``/odom``) is refused before any
  node starts: exit status 1 and one error line naming the file, the topic and the type found;
* a wrong-typed ``/loop_closure`` or ``/ground_truth`` topic is skipped with a warning;
* ``pgo_node`` (a separate process, private domain, loopback only) fed 3000 odometry messages
  stamped at 200 Hz (10x the usual 20 Hz) as fast as reliable publishers allow, plus a few loop
  closures, takes every one of them, stays alive and makes keyframes.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import test_node_integration as integration
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import serialize_message
from test_node_integration import NS, T0, TOPICS, BagMessage, counts, start_node

from msg_adapters.bag import BagWriter
from msg_adapters.loop_closure import loop_closure_message
from msg_adapters.odometry import odometry_message
from pgo_chordal.cli.replay import ReplayClient, load_bag
from pgo_chordal.core import se3

REPO = Path(__file__).resolve().parents[2]
ODOM_TYPE = "nav_msgs/msg/Odometry"
LOOP_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
FLOOD_HZ = 200
ros_env = integration.ros_env  # the fixture: private ROS_DOMAIN_ID, localhost discovery
RADIUS = 5.0


def pose_at(k: int, hz: int = FLOOD_HZ) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``k`` of a 1 m/s drive around a circle, heading along the tangent."""
    angle = (k / hz) / RADIUS
    return se3.exp_so3(np.array([0.0, 0.0, angle + np.pi / 2])), np.array([RADIUS * np.cos(angle),
                                                                           RADIUS * np.sin(angle), 0.0])


def stamp(k: int, hz: int = FLOOD_HZ) -> int:
    return T0 + k * NS // hz


def odom(k: int, hz: int = FLOOD_HZ):
    R, t = pose_at(k, hz)
    return odometry_message(stamp(k, hz), R, t, "odom", "base_link", np.diag([1e-4] * 3 + [1e-6] * 3) * (k + 1))


def loop(k_i: int, k_j: int, hz: int = FLOOD_HZ):
    Zr, Zt = se3.relative(*pose_at(k_i, hz), *pose_at(k_j, hz))
    return loop_closure_message(stamp(k_i, hz), stamp(k_j, hz), Zr, Zt, np.diag([1e-2] * 3 + [1e-4] * 3),
                                "base_link")


def pose_stamped(k: int, hz: int = 20) -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id = "odom"
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp(k, hz), NS)
    msg.pose.orientation.w = 1.0
    return msg


def write_bag(path: Path, topics: dict[str, str], n: int = 40) -> Path:
    """A small bag: ``n`` messages (20 Hz) on each topic, of the type given (Odometry, loop closure or PoseStamped)."""
    make = {ODOM_TYPE: lambda k: odom(k, 20), LOOP_TYPE: lambda k: loop(0, k, 20), POSE_TYPE: pose_stamped}
    with BagWriter(path) as writer:
        for topic, type_name in topics.items():
            writer.register_topic(topic, type_name)
        for k in range(n):
            for topic, type_name in topics.items():
                writer.write(topic, make[type_name](k), stamp(k, 20))
    return path


def run_replay(bag: Path, ros_env: dict, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "replay", str(bag), "--fast", "--json"],
                          env={**ros_env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=timeout)


# ============================================================== wrong-typed topics (no DDS: refused up front)
def test_odom_of_another_type_is_refused_with_one_clear_line(tmp_path, ros_env):
    bag = write_bag(tmp_path / "pose_odom.mcap", {"/odom": POSE_TYPE, "/ground_truth": ODOM_TYPE})
    started = time.monotonic()
    done = run_replay(bag, ros_env)
    assert done.returncode == 1, done.stderr
    assert done.stdout == ""
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1, done.stderr
    assert str(bag) in errors[0] and "/odom" in errors[0] and POSE_TYPE in errors[0] and ODOM_TYPE in errors[0]
    assert "Traceback" not in done.stderr
    assert time.monotonic() - started < 30  # no node was started and waited for


def test_bag_without_odom_is_refused(tmp_path, ros_env):
    bag = write_bag(tmp_path / "no_odom.mcap", {"/ground_truth": ODOM_TYPE})
    done = run_replay(bag, ros_env)
    assert done.returncode == 1, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and str(bag) in errors[0] and "/odom" in errors[0], done.stderr
    assert "Traceback" not in done.stderr


def test_wrong_typed_loop_closure_and_ground_truth_are_skipped_with_a_warning(tmp_path, capsys):
    bag = write_bag(tmp_path / "wrong_side_topics.mcap",
                    {"/odom": ODOM_TYPE, "/loop_closure": ODOM_TYPE, "/ground_truth": POSE_TYPE})
    contents = load_bag(bag)  # formerly: AttributeError on PoseStamped.pose.pose
    assert contents.topics == {"/odom": ODOM_TYPE}
    assert len(contents.messages) == 40 and all(m.topic == "/odom" for m in contents.messages)
    assert not contents.has_ground_truth
    err = capsys.readouterr().err
    for topic, found in (("/loop_closure", ODOM_TYPE), ("/ground_truth", POSE_TYPE)):
        assert any("warning" in line and topic in line and found in line for line in err.splitlines()), err


def test_well_typed_bag_loads_everything(tmp_path, capsys):
    bag = write_bag(tmp_path / "good.mcap", {"/odom": ODOM_TYPE, "/loop_closure": LOOP_TYPE,
                                             "/ground_truth": ODOM_TYPE})
    contents = load_bag(bag)
    assert contents.topics == {"/odom": ODOM_TYPE, "/loop_closure": LOOP_TYPE}
    assert len(contents.messages) == 80 and contents.has_ground_truth and len(contents.gt_stamps_ns) == 40
    assert "warning" not in capsys.readouterr().err


# ============================================================== odometry flood into a live node
def test_odometry_flood_at_ten_times_the_rate_drops_nothing(ros_env, tmp_path):
    n_odom, started = 3000, time.monotonic()
    node, log = start_node(ros_env, tmp_path, seal_delay_s=0.0)
    client = ReplayClient(TOPICS, window=500)  # keep-all publishers and subscriptions: the window is the limit
    try:
        client.wait_for_node(node, 30)
        messages = [BagMessage("/odom", ODOM_TYPE, stamp(k), serialize_message(odom(k))) for k in range(n_odom)]
        # a few loop closures, each between sample stamps the node has already seen
        loops = [(0, 1000), (200, 2000), (0, 2999)]
        for k_i, k_j in loops:
            messages.insert(k_j + 1 + loops.index((k_i, k_j)),
                            BagMessage("/loop_closure", LOOP_TYPE, stamp(k_j), serialize_message(loop(k_i, k_j))))
        flood_start = time.monotonic()
        client.play(messages, None, node)  # as fast as the node takes them, never more than 500 in flight
        client.wait_taken(node, 30)
        flood_seconds = time.monotonic() - flood_start
        diagnostics = client.wait_idle(node, 30)
        node.check_alive()
        assert client.taken == client.published == len(messages)
    finally:
        client.close()
        status = node.stop(30)
    print(f"{len(messages)} messages taken in {flood_seconds:.1f} s ({len(messages) / flood_seconds:.0f} msg/s)")
    assert status == 0, log.read_text()[-3000:]
    assert counts(diagnostics, "input_messages_taken") == len(messages)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["input_messages_taken"] == len(messages)
    assert summary["odometry_received"] == n_odom and summary["odometry_rejected"] == 0
    assert summary["loop_closures_received"] == len(loops)
    assert summary["loop_closures_accepted"] == len(loops) and summary["loop_closures_rejected"] == 0
    assert summary["keyframes"] > 10 and summary["optimizations"] >= 1 and summary["optimizations_fatal"] == 0
    assert time.monotonic() - started < 60
