"""``tf2_msgs`` built into the venv by ``scripts/build_interfaces.sh`` (``make setup``) is Jazzy's.

* ``import tf2_msgs.msg`` works in the venv's python with no environment set, its C type support loads;
* ``TFMessage``'s definition and RIHS01 type hash (the installed type description and the hash the rmw
  advertises) equal Jazzy's, computed independently from ``rosbags``' Jazzy typestore; the Fast DDS
  type support names the DDS type ``tf2_msgs::msg::dds_::TFMessage_`` as a ROS install's does;
* a ``TFMessage`` published by one process reaches a subscriber in another over Fast DDS (private
  domain, loopback discovery), and the subscriber sees the publisher's type and hash;
* rclpy's CDR and ``rosbags``' CDR of a ``TFMessage`` are the same bytes, both ways.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import private_ros_domain
from rosbags.typesys import Stores, get_typestore

TYPE = "tf2_msgs/msg/TFMessage"
JAZZY_DEFINITION = "geometry_msgs/TransformStamped[] transforms\n"  # ros2/geometry2 jazzy, tf2_msgs/msg/TFMessage.msg
JAZZY_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
DOMAIN_ID = str(220 + os.getpid() % 10)  # above replay's 120-219 and the node tests' 100-199; Fast DDS max 232
SHARE = Path(sys.prefix) / "share" / "tf2_msgs"
BUILD_HINT = "tf2_msgs is not in this venv: run make setup (scripts/build_interfaces.sh)"

PUBLISHER = """
import sys, time
import rclpy
from geometry_msgs.msg import TransformStamped
from tf2_msgs.msg import TFMessage

rclpy.init()
node = rclpy.create_node("tf2_msgs_test_publisher")
publisher = node.create_publisher(TFMessage, "/tf", 10)
deadline = time.monotonic() + float(sys.argv[1])
count = 0
while time.monotonic() < deadline:
    t = TransformStamped()
    t.header.frame_id, t.child_frame_id = "map", "odom"
    t.header.stamp.sec, t.header.stamp.nanosec = 17, count
    t.transform.translation.x, t.transform.translation.y = 1.5, -2.25
    t.transform.rotation.z, t.transform.rotation.w = 0.6, 0.8
    publisher.publish(TFMessage(transforms=[t]))
    count += 1
    time.sleep(0.05)
print(count, flush=True)
node.destroy_node()
rclpy.shutdown()
"""


@pytest.fixture(scope="module")
def tf2_msgs():
    try:
        import tf2_msgs.msg
    except ImportError as error:
        pytest.fail(f"{BUILD_HINT}: {error}")
    return tf2_msgs.msg


@pytest.fixture(scope="module")
def jazzy():
    return get_typestore(Stores.ROS2_JAZZY)


def transform(tf2_msgs, k: int):
    from geometry_msgs.msg import TransformStamped

    t = TransformStamped()
    t.header.frame_id, t.child_frame_id = "map", f"base_link_{k}"
    t.header.stamp.sec, t.header.stamp.nanosec = 1_700_000_000 + k, 123_456_789 * k % 1_000_000_000
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = 0.5 * k, -1.25, 3.0e-7
    t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w = 0, 0, 0.6, 0.8
    return t


def test_tf2_msgs_imports_in_the_venv_with_no_environment_set():
    script = ("from rclpy.type_support import check_for_type_support\n"
              "import tf2_msgs.msg as m\n"
              "check_for_type_support(m.TFMessage)\n"
              "print(m.TFMessage.__module__, m.__file__)\n")
    done = subprocess.run([sys.executable, "-c", script], env={"PATH": "/usr/bin:/bin"}, cwd="/",
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"{BUILD_HINT}\n{done.stderr}"
    module, path = done.stdout.split()
    assert module == "tf2_msgs.msg._tf_message"
    assert Path(path).resolve().is_relative_to(Path(sys.prefix).resolve())


def test_the_definition_and_type_hash_are_jazzys(tf2_msgs, jazzy):
    import json

    expected = jazzy.hash_rihs01(TYPE)  # independent of rosidl: rosbags' own hashing of its Jazzy definitions
    assert expected == JAZZY_HASH
    assert (SHARE / "msg" / "TFMessage.msg").read_text() == JAZZY_DEFINITION
    assert jazzy.generate_msgdef(TYPE, ros_version=2)[0].startswith(JAZZY_DEFINITION + "=" * 8)
    description = json.loads((SHARE / "msg" / "TFMessage.json").read_text())
    hashes = {entry["type_name"]: entry["hash_string"] for entry in description["type_hashes"]}
    assert hashes[TYPE] == expected
    for name in ("geometry_msgs/msg/TransformStamped", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"):
        assert hashes[name] == jazzy.hash_rihs01(name), name
    # rmw_fastrtps names the DDS type <namespace>::dds_::<name>_ from the type support's strings:
    # tf2_msgs::msg::dds_::TFMessage_, as a ROS install's tf2_msgs
    for library in ("fastrtps_c", "fastrtps_cpp"):
        binary = (Path(sys.prefix) / "lib" / f"libtf2_msgs__rosidl_typesupport_{library}.so").read_bytes()
        assert b"\0tf2_msgs::msg\0" in binary and b"\0TFMessage\0" in binary, library


def test_the_rmw_advertises_jazzys_type_hash(tf2_msgs, jazzy):
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(DOMAIN_ID))
    try:
        node = rclpy.create_node("tf2_msgs_hash_check", context=context)
        node.create_publisher(tf2_msgs.TFMessage, "/tf_hash_check", 1)
        infos = node.get_publishers_info_by_topic("/tf_hash_check")
        assert [info.topic_type for info in infos] == [TYPE]
        assert str(infos[0].topic_type_hash) == jazzy.hash_rihs01(TYPE)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_a_tfmessage_published_in_one_process_is_received_in_another_over_dds(tf2_msgs, jazzy):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    received = []
    with private_ros_domain(DOMAIN_ID) as env:
        publisher = subprocess.Popen([sys.executable, "-c", PUBLISHER, "20"], env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=int(DOMAIN_ID))
        try:
            node = rclpy.create_node("tf2_msgs_test_subscriber", context=context)
            node.create_subscription(tf2_msgs.TFMessage, "/tf", received.append, 10)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            deadline = time.monotonic() + 30
            while len(received) < 3 and time.monotonic() < deadline and publisher.poll() is None:
                executor.spin_once(timeout_sec=0.1)
            infos = node.get_publishers_info_by_topic("/tf")
            executor.shutdown()
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
            publisher.terminate()
            _, stderr = publisher.communicate(timeout=30)
    assert len(received) >= 3, f"nothing received over DDS from the publisher process\n{stderr}"
    t = received[-1].transforms[0]
    assert (t.header.frame_id, t.child_frame_id, t.header.stamp.sec) == ("map", "odom", 17)
    assert (t.transform.translation.x, t.transform.translation.y) == (1.5, -2.25)
    assert (t.transform.rotation.z, t.transform.rotation.w) == (0.6, 0.8)
    counts = [m.transforms[0].header.stamp.nanosec for m in received]
    assert counts == sorted(set(counts))  # reliable, in order, no duplicates
    remote = [info for info in infos if info.node_name == "tf2_msgs_test_publisher"]
    assert [info.topic_type for info in remote] == [TYPE]
    assert str(remote[0].topic_type_hash) == jazzy.hash_rihs01(TYPE)


def test_rclpy_and_rosbags_cdr_round_trip(tf2_msgs, jazzy):
    from rclpy.serialization import deserialize_message, serialize_message

    message = tf2_msgs.TFMessage(transforms=[transform(tf2_msgs, k) for k in range(3)])
    data = serialize_message(message)
    decoded = jazzy.deserialize_cdr(data, TYPE)
    assert [t.child_frame_id for t in decoded.transforms] == ["base_link_0", "base_link_1", "base_link_2"]
    for ours, theirs in zip(message.transforms, decoded.transforms, strict=True):
        assert (theirs.header.frame_id, theirs.header.stamp.sec, theirs.header.stamp.nanosec) == (
            ours.header.frame_id, ours.header.stamp.sec, ours.header.stamp.nanosec)
        assert (theirs.transform.translation.x, theirs.transform.translation.z) == (
            ours.transform.translation.x, ours.transform.translation.z)
        assert (theirs.transform.rotation.z, theirs.transform.rotation.w) == (0.6, 0.8)
    theirs = bytes(jazzy.serialize_cdr(decoded, TYPE))
    assert deserialize_message(theirs, tf2_msgs.TFMessage) == message
    # the same layout; Fast CDR leaves the alignment padding after a string as it found it, rosbags zeroes it
    assert len(theirs) == len(data)
    assert all(b == 0 for a, b in zip(data, theirs, strict=True) if a != b)
    # with no padding (child frame id of 7 characters + NUL after 24 bytes: the doubles are aligned) the bytes match
    aligned = tf2_msgs.TFMessage(transforms=[transform(tf2_msgs, 0)])
    aligned.transforms[0].child_frame_id = "base_k0"
    data = serialize_message(aligned)
    assert bytes(jazzy.serialize_cdr(jazzy.deserialize_cdr(data, TYPE), TYPE)) == bytes(data)
    empty = tf2_msgs.TFMessage()
    assert jazzy.deserialize_cdr(serialize_message(empty), TYPE).transforms == []
    assert deserialize_message(bytes(jazzy.serialize_cdr(jazzy.deserialize_cdr(serialize_message(empty), TYPE),
                                                         TYPE)), tf2_msgs.TFMessage) == empty
