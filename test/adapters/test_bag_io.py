"""rosbag2 MCAP bag I/O (msg_adapters.bag): round trips, the independent ``rosbags`` reader, errors, flush."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseStamped, PoseWithCovarianceStamped
from mcap.reader import make_reader
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as RosbagsWriter
from rosbags.typesys import Stores, get_typestore
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.bag import BagMessage, BagWriter, bag_topics, canonical_cdr, deserialize, read_bag
from pgo_chordal.core.errors import BagError

T0 = 1_700_000_000 * 10**9
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


# ----------------------------------------------------------------------------- sample messages
def _odometry(k: int) -> Odometry:
    m = Odometry()
    m.header.stamp.sec, m.header.stamp.nanosec = 1_700_000_000 + k, 123_456_789
    m.header.frame_id = "odom"
    m.child_frame_id = "base_link"
    m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z = 0.5 * k, -1.25 * k, 0.1
    q = np.array([0.1, -0.2, 0.3, 0.9]) / np.linalg.norm([0.1, -0.2, 0.3, 0.9])
    m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z, m.pose.pose.orientation.w = q
    m.pose.covariance = (np.arange(36, dtype=float) * 0.01 + k).tolist()
    m.twist.twist.linear.x = 1.5
    return m


def _loop_closure(k: int) -> PoseWithCovarianceStamped:
    m = PoseWithCovarianceStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = 1_700_000_100 + k, 45_000_000
    m.header.frame_id = f"base_link@{1_700_000_000 + k}.045000000"  # odd length: CDR padding follows
    m.pose.pose.position.x = 0.25 + k
    m.pose.pose.orientation.w = 1.0
    m.pose.covariance = np.diag([0.01, 0.02, 0.03, 0.004, 0.005, 0.006]).reshape(36).tolist()
    return m


def _path(k: int) -> PathMsg:
    m = PathMsg()
    m.header.frame_id = "map"
    m.header.stamp.sec = 1_700_000_000 + k
    for p in range(3 + k):
        pose = PoseStamped()
        pose.header.frame_id = "map"
        pose.header.stamp.sec = 1_700_000_000 + p
        pose.pose.position.x, pose.pose.position.y = float(p), float(p * p)
        pose.pose.orientation.w = 1.0
        m.poses.append(pose)
    return m


def _markers(k: int) -> MarkerArray:
    line = Marker()
    line.header.frame_id = "map"
    line.ns, line.id, line.type, line.action = "edges", k, Marker.LINE_LIST, Marker.ADD
    line.scale.x = 0.05
    line.color = ColorRGBA(r=1.0, g=0.25, b=0.125, a=0.75)  # float32-exact: equality after a round trip
    line.points = [Point(x=float(i), y=float(-i), z=0.5 * i) for i in range(4)]
    sphere = Marker()
    sphere.header.frame_id = "map"
    sphere.ns, sphere.id, sphere.type = "vertices", 100 + k, Marker.SPHERE_LIST
    sphere.points = [Point(x=1.0, y=2.0, z=3.0)]
    sphere.text = "keyframes"
    return MarkerArray(markers=[line, sphere])


def _diagnostics(k: int) -> DiagnosticArray:
    status = DiagnosticStatus(level=DiagnosticStatus.WARN, name="pgo_node: optimizer", message="slow",
                              hardware_id="", values=[KeyValue(key="chi2", value=f"{12.5 * k:.3f}"),
                                                      KeyValue(key="iterations", value=str(k))])
    m = DiagnosticArray(status=[status])
    m.header.stamp.sec = 1_700_000_000 + k
    return m


SAMPLES = {
    "/odom": (_odometry, "nav_msgs/msg/Odometry"),
    "/loop_closure": (_loop_closure, "geometry_msgs/msg/PoseWithCovarianceStamped"),
    "/pgo/path": (_path, "nav_msgs/msg/Path"),
    "/pgo/markers": (_markers, "visualization_msgs/msg/MarkerArray"),
    "/diagnostics": (_diagnostics, "diagnostic_msgs/msg/DiagnosticArray"),
}
PER_TOPIC = 4


def _written() -> list[tuple[str, object, int]]:
    """(topic, message, log time) in the order written: topics interleaved, time increasing."""
    out = []
    for k in range(PER_TOPIC):
        for n, (topic, (make, _type)) in enumerate(SAMPLES.items()):
            out.append((topic, make(k), T0 + k * 10**9 + n * 1000))
    return out


def _write(path: Path, **kwargs) -> list[tuple[str, object, int]]:
    written = _written()
    with BagWriter(path, **kwargs) as bag:
        bag.register_topic("/pgo/path", "nav_msgs/msg/Path", durability="transient_local")
        for topic, msg, stamp in written:
            bag.write(topic, msg, stamp)
    return written


@pytest.fixture
def bag_file(tmp_path) -> tuple[Path, list]:
    path = tmp_path / "sample.mcap"
    return path, _write(path)


# ----------------------------------------------------------------------------- our reader
def test_round_trip_with_our_reader(bag_file):
    path, written = bag_file
    read = list(read_bag(path))
    assert [(m.topic, m.stamp_ns) for m in read] == [(t, s) for t, _, s in written]
    for message, (topic, original, _stamp) in zip(read, written):
        assert message.type_name == SAMPLES[topic][1]
        assert deserialize(message) == original
    assert bag_topics(path) == {topic: type_name for topic, (_, type_name) in SAMPLES.items()}


def test_topic_filter(bag_file):
    path, written = bag_file
    read = list(read_bag(path, topics=["/odom", "/diagnostics"]))
    assert [m.topic for m in read] == [t for t, _, _ in written if t in ("/odom", "/diagnostics")]
    assert [deserialize(m) for m in read_bag(path, topics="/pgo/path")] == [
        msg for t, msg, _ in written if t == "/pgo/path"]


# ----------------------------------------------------------------------------- the independent reader
def _same(rosbags_value, rclpy_value) -> None:
    """Recursive comparison of a rosbags message (dataclass) and the rclpy one, field by field."""
    if hasattr(rclpy_value, "get_fields_and_field_types"):
        for name in rclpy_value.get_fields_and_field_types():
            _same(getattr(rosbags_value, name), getattr(rclpy_value, name))
    elif isinstance(rclpy_value, (list, tuple)) or isinstance(rosbags_value, list):
        assert len(rosbags_value) == len(rclpy_value)
        for a, b in zip(rosbags_value, rclpy_value):
            _same(a, b)
    elif isinstance(rclpy_value, bytes):  # a ROS `byte` field: rclpy gives bytes of length 1, rosbags an int
        assert rosbags_value == rclpy_value[0] and len(rclpy_value) == 1
    elif isinstance(rosbags_value, np.ndarray) or hasattr(rclpy_value, "__array__"):
        np.testing.assert_array_equal(np.asarray(rosbags_value), np.asarray(rclpy_value))
    else:
        assert rosbags_value == rclpy_value


def test_rosbags_anyreader_decodes_every_topic(bag_file):
    path, written = bag_file
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {t: ty for t, (_, ty) in SAMPLES.items()}
        assert reader.message_count == len(written)
        decoded = [(c.topic, stamp, reader.deserialize(raw, c.msgtype)) for c, stamp, raw in reader.messages()]
    assert [(t, s) for t, s, _ in decoded] == [(t, s) for t, _, s in written]
    for (_topic, _stamp, theirs), (_t, ours, _s) in zip(decoded, written):
        _same(theirs, ours)
    # spot checks of values, not only of structure
    odom = next(m for t, _, m in decoded if t == "/odom")
    assert odom.child_frame_id == "base_link" and odom.twist.twist.linear.x == 1.5
    diag = [m for t, _, m in decoded if t == "/diagnostics"][3]
    assert [(v.key, v.value) for v in diag.status[0].values] == [("chi2", "37.500"), ("iterations", "3")]


def test_schema_channel_and_rosbag2_metadata(bag_file):
    path, written = bag_file
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    odom_schema = schemas["nav_msgs/msg/Odometry"]
    assert odom_schema.encoding == "ros2msg"
    text = odom_schema.data.decode()
    # the top-level definition, then each dependency after a separator line, as `ros2 bag record` writes
    assert text.startswith("std_msgs/Header header\nstring child_frame_id\n")
    assert "=" * 80 + "\nMSG: geometry_msgs/PoseWithCovariance\n" in text
    assert "=" * 80 + "\nMSG: builtin_interfaces/Time\n" in text
    assert all(c.message_encoding == "cdr" for c in channels.values())
    # the type hash recorded is the one the installed message package declares (independent source)
    declared = json.loads((Path(sys.prefix) / "share/nav_msgs/msg/Odometry.json").read_text())
    assert channels["/odom"].metadata["topic_type_hash"] == declared["type_hashes"][0]["hash_string"]
    qos = yaml.safe_load(channels["/pgo/path"].metadata["offered_qos_profiles"])
    assert qos[0]["durability"] == "transient_local" and qos[0]["reliability"] == "reliable"
    assert yaml.safe_load(channels["/odom"].metadata["offered_qos_profiles"])[0]["durability"] == "volatile"
    info = yaml.safe_load(metadata["rosbag2"]["serialized_metadata"])
    assert info["message_count"] == len(written)
    assert info["starting_time"]["nanoseconds_since_epoch"] == written[0][2]
    assert info["duration"]["nanoseconds"] == written[-1][2] - written[0][2]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts == {topic: PER_TOPIC for topic in SAMPLES}


# ----------------------------------------------------------------------------- bag directories
def test_bag_directory_written_and_read_by_both_readers(tmp_path):
    path = tmp_path / "run_bag"
    written = _write(path)
    assert sorted(p.name for p in path.iterdir()) == ["metadata.yaml", "run_bag_0.mcap"]
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == ["run_bag_0.mcap"] and info["storage_identifier"] == "mcap"
    assert [deserialize(m) for m in read_bag(path)] == [msg for _, msg, _ in written]
    with AnyReader([path]) as reader:  # a bag directory: rosbags reads its metadata.yaml
        assert reader.message_count == len(written)
        assert sorted(c.topic for c in reader.connections) == sorted(SAMPLES)


def test_reads_a_bag_directory_written_by_rosbags(tmp_path):
    path = tmp_path / "theirs"
    odometry = [_odometry(k) for k in range(3)]
    with RosbagsWriter(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=TYPESTORE)
        for k, msg in enumerate(odometry):
            writer.write(connection, T0 + k, serialize_message(msg))
    read = list(read_bag(path))
    assert [m.stamp_ns for m in read] == [T0, T0 + 1, T0 + 2]
    assert [deserialize(m) for m in read] == odometry


# ----------------------------------------------------------------------------- determinism
def test_same_messages_give_byte_identical_files(tmp_path):
    a, b = tmp_path / "a" / "bag.mcap", tmp_path / "b" / "bag.mcap"  # same name: it is in the metadata
    _write(a)
    _write(b)
    assert a.read_bytes() == b.read_bytes()


def test_byte_identical_across_processes(tmp_path):
    """rclpy leaves CDR padding uninitialised; the writer must not let that reach the file."""
    script = (
        "import sys; sys.path[:0] = [sys.argv[2], sys.argv[2] + '/test/adapters'];"
        "from pathlib import Path; import test_bag_io as t; t._write(Path(sys.argv[1]))")
    repo = str(Path(__file__).resolve().parents[2])
    for run in ("p", "q"):
        subprocess.run([sys.executable, "-c", script, str(tmp_path / run / "bag.mcap"), repo], check=True)
    assert (tmp_path / "p/bag.mcap").read_bytes() == (tmp_path / "q/bag.mcap").read_bytes()


def test_canonical_cdr_only_zeroes_padding():
    msg = _loop_closure(3)
    raw = serialize_message(msg)
    canonical = canonical_cdr(raw, "geometry_msgs/msg/PoseWithCovarianceStamped")
    assert len(canonical) == len(raw)
    differing = [k for k, (x, y) in enumerate(zip(raw, canonical)) if x != y]
    assert all(canonical[k] == 0 for k in differing)
    assert deserialize(BagMessage("/lc", "geometry_msgs/msg/PoseWithCovarianceStamped", 0, canonical)) == msg


# ----------------------------------------------------------------------------- errors
def test_missing_bag_names_the_file(tmp_path):
    with pytest.raises(BagError, match="nope.mcap"):
        read_bag(tmp_path / "nope.mcap")


def test_truncated_bag_is_an_error(bag_file, tmp_path):
    path, _ = bag_file
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 3, 20):
        broken = tmp_path / f"cut{cut}.mcap"
        broken.write_bytes(data[:cut])
        with pytest.raises(BagError, match=f"cut{cut}.mcap.*(truncated|unfinished)"):
            list(read_bag(broken))


def test_not_an_mcap_file(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not a bag at all, just some text" * 10)
    with pytest.raises(BagError, match="junk.mcap.*not an MCAP"):
        read_bag(junk)


def test_corrupt_chunk_is_an_error(bag_file, tmp_path):
    path, _ = bag_file
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 8] = bytes(255 - b for b in data[middle:middle + 8])
    broken = tmp_path / "flipped.mcap"
    broken.write_bytes(bytes(data))
    with pytest.raises(BagError, match="flipped.mcap.*corrupt"):
        list(read_bag(broken))


def test_bad_bag_directories(tmp_path):
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    with pytest.raises(BagError, match="empty_dir.*no metadata.yaml"):
        read_bag(empty)
    sqlite = tmp_path / "sqlite_bag"
    sqlite.mkdir()
    (sqlite / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "storage_identifier": "sqlite3", "relative_file_paths": ["x.db3"]}}))
    with pytest.raises(BagError, match="sqlite3"):
        read_bag(sqlite)
    listed_missing = tmp_path / "lost_files"
    listed_missing.mkdir()
    (listed_missing / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "storage_identifier": "mcap", "relative_file_paths": ["lost_0.mcap"]}}))
    with pytest.raises(BagError, match="lost_0.mcap"):
        read_bag(listed_missing)


def test_unknown_type_and_bad_cdr():
    with pytest.raises(BagError, match="no_such_pkg"):
        deserialize(BagMessage("/x", "no_such_pkg/msg/Thing", 0, b"\x00\x01\x00\x00"))
    with pytest.raises(BagError, match="Odometry"):
        deserialize(BagMessage("/odom", "nav_msgs/msg/Odometry", 0, b"\x00\x01\x00\x00\x05"))


def test_writer_rejects_type_change_and_use_after_close(tmp_path):
    bag = BagWriter(tmp_path / "w.mcap")
    bag.write("/odom", _odometry(0), T0)
    with pytest.raises(BagError, match="/odom"):
        bag.write("/odom", _loop_closure(0), T0 + 1)
    bag.close()
    with pytest.raises(BagError, match="closed"):
        bag.write("/odom", _odometry(1), T0 + 2)
    assert len(list(read_bag(tmp_path / "w.mcap"))) == 1


# ----------------------------------------------------------------------------- flush
def test_flush_leaves_a_recoverable_file(tmp_path):
    path = tmp_path / "live.mcap"
    snapshot = tmp_path / "killed.mcap"
    written = _written()
    bag = BagWriter(path)
    for topic, msg, stamp in written[:7]:
        bag.write(topic, msg, stamp)
    bag.flush()
    shutil.copyfile(path, snapshot)  # what a process killed now would leave behind
    for topic, msg, stamp in written[7:]:
        bag.write(topic, msg, stamp)
    bag.close()

    with pytest.raises(BagError, match="killed.mcap.*unfinished"):
        read_bag(snapshot)
    recovered = list(read_bag(snapshot, recover=True))
    assert [deserialize(m) for m in recovered] == [msg for _, msg, _ in written[:7]]
    assert [deserialize(m) for m in read_bag(path)] == [msg for _, msg, _ in written]
