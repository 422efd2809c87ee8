"""``pgo_node`` as a separate process, over real rclpy and Fast DDS (loopback, private domain).

* the default sample bag's odometry and loop closures, sent by this test process: the
  published ``~/path`` beats raw odometry (ATE vs ground truth at most half), has one pose
  per keyframe; the MCAP log opens with ``rosbags``' AnyReader and every message decodes;
  the ``.rrd`` passes ``rerun rrd verify``; the services work;
* ``pgo-chordal replay --fast`` of the default bag reaches the chi2 that ``pgo-chordal
  optimize`` reaches on the graph the node saved;
* each validation case is counted, warned about, and changes nothing in the graph.

Every test process uses ``ROS_DOMAIN_ID = 100 + pid % 100`` on localhost only.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import private_ros_domain
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMessage
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader

from msg_adapters.bag import BagMessage, deserialize, read_bag
from msg_adapters.loop_closure import loop_closure_message
from msg_adapters.odometry import odometry_message
from pgo_chordal.cli.replay import NodeProcess, ReplayClient
from pgo_chordal.core import se3
from pgo_chordal.core.metrics import absolute_trajectory_error
from pgo_chordal.io.g2o import read_g2o

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BAG = REPO / "bags" / "garage_sim.mcap"
PARAMS = REPO / "config" / "pgo.yaml"
RERUN_CLI = Path(sys.executable).with_name("rerun")
DOMAIN_ID = str(100 + os.getpid() % 100)
ODOM_TYPE = "nav_msgs/msg/Odometry"
LOOP_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TOPICS = {"/odom": ODOM_TYPE, "/loop_closure": LOOP_TYPE}
NS = 1_000_000_000


@pytest.fixture(scope="module")
def ros_env():
    """This process and its children on a private domain, loopback discovery only."""
    with private_ros_domain(DOMAIN_ID) as env:
        yield env


def start_node(ros_env, tmp: Path, **overrides) -> tuple[NodeProcess, Path]:
    params = {"use_sim_time": "true", "diagnostics_period_s": "0.1", "summary_path": str(tmp / "summary.json"),
              "output_directory": str(tmp / "saved")}
    params.update({k: str(v) for k, v in overrides.items()})
    log = tmp / "node.log"
    return NodeProcess(PARAMS, params, ros_env, output=open(log, "w")), log  # the child writes it


def counts(values: dict, key: str) -> int:
    return int(values.get(key, "0") or 0)


# ============================================================== the sample bag through the node
@pytest.fixture(scope="module")
def sample_run(ros_env, tmp_path_factory):
    """Play the default bag from this process into a node logging to MCAP and Rerun; stop it."""
    tmp = tmp_path_factory.mktemp("sample_run")
    node, log = start_node(ros_env, tmp, log_backend="both", mcap_path=tmp / "run.mcap", rerun_target=tmp / "run.rrd")
    messages = list(read_bag(DEFAULT_BAG, ["/odom", "/loop_closure"]))
    paths = []  # the latest only (a replay publishes ~100 paths of up to 2000 poses)
    client = ReplayClient(TOPICS)
    try:
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

        received = [0]

        def keep_latest(msg: PathMessage) -> None:
            paths[:] = [msg]
            received[0] += 1

        client.node.create_subscription(PathMessage, "/pgo_chordal/path", keep_latest, latched)
        client.wait_for_node(node, 60)
        client.play(messages, None, node)
        client.wait_taken(node, 120)
        diagnostics = client.wait_idle(node, 120)
        keyframes = counts(diagnostics, "keyframes")
        deadline = time.monotonic() + 10
        while not (paths and len(paths[-1].poses) == keyframes) and time.monotonic() < deadline:
            client.spin_once(0.05)
        before_optimize = received[0]
        optimize = client.optimize()  # answers once the corrected path is published
        while received[0] == before_optimize and time.monotonic() < deadline + 10:
            client.spin_once(0.05)
        save = client.save_graph()
        services_diagnostics = client.wait_idle(node, 60)
    finally:
        client.close()
        status = node.stop()
    return {"tmp": tmp, "status": status, "paths": paths, "diagnostics": diagnostics, "optimize": optimize,
            "save": save, "after_services": services_diagnostics, "messages": messages, "log": log,
            "summary": json.loads((tmp / "summary.json").read_text())}


def bag_poses(topic: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for message in read_bag(DEFAULT_BAG, [topic]):
        msg = deserialize(message)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        out[msg.header.stamp.sec * NS + msg.header.stamp.nanosec] = (
            se3.quat_to_rotmat(np.array([q.x, q.y, q.z, q.w])), np.array([p.x, p.y, p.z]))
    return out


def path_arrays(path: PathMessage):
    stamps = np.array([p.header.stamp.sec * NS + p.header.stamp.nanosec for p in path.poses], dtype=np.int64)
    q = np.array([[p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w]
                  for p in path.poses])
    t = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in path.poses])
    return stamps, se3.quat_to_rotmat(q), t


def test_node_exits_cleanly_and_took_every_message(sample_run):
    assert sample_run["status"] == 0, sample_run["log"].read_text()[-3000:]
    summary = sample_run["summary"]
    n_odom = sum(m.topic == "/odom" for m in sample_run["messages"])
    n_loop = sum(m.topic == "/loop_closure" for m in sample_run["messages"])
    # no drops: every message of the bag reached the node and was processed
    assert summary["odometry_received"] == n_odom and summary["loop_closures_received"] == n_loop == 45
    assert summary["input_messages_taken"] == n_odom + n_loop
    assert summary["odometry_rejected"] == 0
    # every loop closure: stamps off their keyframes are moved onto them with the odometry (backend.py)
    assert summary["loop_closures_accepted"] == 45 and summary["loop_closures_rejected"] == 0
    assert summary["loop_closure_stamps_compensated"] >= 30
    assert summary["optimizations"] >= 1 and summary["optimizations_fatal"] == 0


def test_published_path_halves_the_odometry_error(sample_run):
    path = sample_run["paths"][-1]  # after ~/optimize, which sealed the keyframes still pending at the end
    keyframes = counts(sample_run["after_services"], "keyframes")
    assert len(path.poses) == keyframes == sample_run["summary"]["keyframes"] > 1000
    # seal_delay_s (1 s) of 20 Hz odometry at 0.3 m a keyframe: a few were pending when the input ended
    assert 0 < keyframes - counts(sample_run["diagnostics"], "keyframes") <= 5
    assert path.header.frame_id == "map" and all(p.header.frame_id == "map" for p in path.poses)
    stamps, R, t = path_arrays(path)
    assert np.all(np.diff(stamps) > 0)
    # keyframes sit on odometry samples (the bag's loop-closure stamps are sample stamps too), so
    # ground truth and raw odometry are looked up exactly, independently of the node's own bookkeeping
    truth, odometry = bag_poses("/ground_truth"), bag_poses("/odom")
    assert all(int(s) in truth for s in stamps)
    gt_R = np.array([truth[int(s)][0] for s in stamps])
    gt_t = np.array([truth[int(s)][1] for s in stamps])
    odom_R = np.array([odometry[int(s)][0] for s in stamps])
    odom_t = np.array([odometry[int(s)][1] for s in stamps])
    ate_odometry = absolute_trajectory_error(odom_R, odom_t, gt_R, gt_t).position_rmse_m
    ate_path = absolute_trajectory_error(R, t, gt_R, gt_t).position_rmse_m
    print(f"ATE raw odometry {ate_odometry:.3f} m, published path {ate_path:.3f} m")
    assert ate_odometry > 0.3  # the bag drifts: the comparison means something
    assert ate_path <= 0.5 * ate_odometry


def test_mcap_log_opens_with_rosbags_and_every_message_decodes(sample_run):
    path = sample_run["tmp"] / "run.mcap"
    decoded, log_times = {}, []
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for connection, stamp, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            decoded[connection.topic] = decoded.get(connection.topic, 0) + 1
            log_times.append(stamp)
    # use_sim_time: the node's clock is the bag's /clock, so every log time lies in the bag's time span
    bag_stamps = [m.stamp_ns for m in sample_run["messages"]]
    assert min(bag_stamps) <= min(log_times) and max(log_times) <= max(bag_stamps) + NS
    summary = sample_run["summary"]
    if summary["tf_broadcast"]:  # only where tf2_ros is importable (a ROS install, not the pip venv)
        assert types.pop("/tf") == "tf2_msgs/msg/TFMessage"
    assert types == {
        "/odom": ODOM_TYPE, "/loop_closure": LOOP_TYPE, "/pgo_chordal/path": "nav_msgs/msg/Path",
        "/pgo_chordal/pose": LOOP_TYPE, "/pgo_chordal/map_to_odom": "geometry_msgs/msg/TransformStamped",
        "/pgo_chordal/graph_markers": "visualization_msgs/msg/MarkerArray",
        "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
        "/pgo_chordal/optimization": "diagnostic_msgs/msg/DiagnosticArray",
    }
    # inputs as received, all of them; one statistics message per optimisation (the service's included) and per
    # refinement run
    assert decoded["/odom"] == summary["odometry_received"]
    assert decoded["/loop_closure"] == summary["loop_closures_received"]
    assert decoded["/pgo_chordal/optimization"] == summary["optimizations"] + summary["refinements"]
    assert decoded["/pgo_chordal/path"] >= summary["optimizations"]


def test_rerun_recording_verifies(sample_run):
    done = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(sample_run["tmp"] / "run.rrd")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def test_optimize_and_save_graph_services(sample_run):
    optimize, save = sample_run["optimize"], sample_run["save"]
    assert optimize.success and "optimisation" in optimize.message and "converged" in optimize.message
    assert save.success, save.message
    keyframes = sample_run["summary"]["keyframes"]
    graph = read_g2o(sample_run["tmp"] / "saved" / "graph.g2o")
    assert graph.num_vertices == keyframes and graph.num_edges == sample_run["summary"]["edges"]
    tum = np.loadtxt(sample_run["tmp"] / "saved" / "trajectory.tum")
    assert tum.shape == (keyframes, 8)
    # the TUM file is the path published by the forced run: same stamps and positions
    stamps, _R, t = path_arrays(sample_run["paths"][-1])
    np.testing.assert_allclose(tum[:, 0], stamps * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(tum[:, 1:4], t, rtol=0, atol=1e-7)
    # after the forced run: one more optimisation, still idle and consistent
    assert counts(sample_run["after_services"], "optimizations") == counts(sample_run["diagnostics"],
                                                                          "optimizations") + 1


# ============================================================== replay --fast vs offline optimize
def test_replay_fast_reaches_the_offline_optimum_of_the_saved_graph(ros_env, tmp_path):
    """"Same" here: the replay's ``final_chi2`` (the standard chi2 of the node's final estimate,
    which for the chordal error is the paper's reprojected chi2) equals, within 1e-6 relative,
    the ``final_chi2`` of ``pgo-chordal optimize`` run on the g2o file the node saved
    (``--save-graph``), started from a fresh odometry initialisation (so it does not just
    read back the node's estimate), with the node's settings: chordal error, Gauss-Newton,
    the default (relative) epsilon, the same in both. Both minimise the same chordal cost on the same graph: the node
    incrementally, warm-started at every loop closure; ``optimize`` in one batch.
    """
    out = tmp_path / "saved"
    done = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "replay", str(DEFAULT_BAG), "--fast", "--json",
                           "--save-graph", str(out), "--node-log", str(tmp_path / "node.log"),
                           "--mcap", str(tmp_path / "demo.mcap")],  # as make demo runs it
                          env={**ros_env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    for key in ("keyframes", "loop_closures_received", "loop_closures_accepted", "optimizations",
                "optimization_seconds", "final_chi2", "ate_position_m_odometry", "ate_position_m_optimized",
                "latency_ms_p50", "latency_ms_p95"):
        assert result[key] is not None, key
    assert result["ros_domain_id"] == int(DOMAIN_ID)
    assert result["loop_closures_received"] == result["loop_closures_accepted"] == 45
    assert result["odometry_received"] == 5497
    assert len(result["optimization_seconds"]) == result["optimizations"] >= 1
    assert result["ate_position_m_optimized"] <= 0.5 * result["ate_position_m_odometry"]
    assert "[replay]" in done.stderr  # progress line
    # the summary lists the log's topics (make demo shows /tf among them), counted from the file itself
    topics = result["mcap_log_topics"]
    assert topics["/odom"] == 5497 and topics["/loop_closure"] == 45 and topics["/tf"] >= 1
    assert topics["/pgo_chordal/optimization"] == result["optimizations"] + result["refinements"]
    offline = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "optimize", str(out / "graph.g2o"),
                              "--init", "odometry", "--error", "chordal", "--solver", "gn",
                              "--iterations", "100", "--json"],
                             env={**ros_env, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=300)
    assert offline.returncode == 0, offline.stderr
    reference = json.loads(offline.stdout)
    assert reference["status"] == "converged"
    assert reference["vertices"] == result["keyframes"]
    assert reference["initial_chi2"] > 10 * reference["final_chi2"]  # the offline run really optimised
    assert result["final_chi2"] == pytest.approx(reference["final_chi2"], rel=1e-6)


# ============================================================== bad messages
T0 = 1_700_000_000 * NS
RATE_HZ = 20
RADIUS = 5.0


def circle_pose(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``k`` of a 1 m/s drive around a circle (20 Hz), heading along the tangent."""
    angle = (k / RATE_HZ) / RADIUS
    R = se3.exp_so3(np.array([0.0, 0.0, angle + np.pi / 2]))
    return R, np.array([RADIUS * np.cos(angle), RADIUS * np.sin(angle), 0.0])


def odom_msg(k: int, **changes) -> Odometry:
    R, t = circle_pose(k)
    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]) * (k + 1)
    msg = odometry_message(T0 + k * NS // RATE_HZ, R, t, "odom", "base_link", cov)
    for field, value in changes.items():
        setattr_path(msg, field, value)
    return msg


def loop_msg(k_i: int, k_j: int, covariance=None, **changes) -> PoseWithCovarianceStamped:
    Zr, Zt = se3.relative(*circle_pose(k_i), *circle_pose(k_j))
    cov = np.diag([1e-2, 1e-2, 1e-2, 1e-4, 1e-4, 1e-4]) if covariance is None else covariance
    msg = loop_closure_message(T0 + k_i * NS // RATE_HZ, T0 + k_j * NS // RATE_HZ, Zr, Zt, cov, "base_link")
    for field, value in changes.items():
        setattr_path(msg, field, value)
    return msg


def setattr_path(msg, dotted: str, value) -> None:
    *parents, leaf = dotted.split(".")
    for name in parents:
        msg = getattr(msg, name)
    if leaf == "covariance":
        msg.covariance = np.asarray(value, dtype=float).reshape(36)
    else:
        setattr(msg, leaf, value)


def bag_message(topic: str, msg, stamp_ns: int = 0) -> BagMessage:
    return BagMessage(topic, TOPICS[topic], stamp_ns, serialize_message(msg))


@pytest.fixture(scope="module")
def live_node(ros_env, tmp_path_factory):
    """A node fed 30 s of a circle drive (600 odometry messages) and one loop closure, kept running."""
    tmp = tmp_path_factory.mktemp("live_node")
    node, log = start_node(ros_env, tmp, seal_delay_s=0.0)
    client = ReplayClient(TOPICS)
    try:
        client.wait_for_node(node, 60)
        messages = [bag_message("/odom", odom_msg(k)) for k in range(600)]
        # t_i: keyframe 0 (the first message); t_j: the newest sample, inserted as a keyframe
        messages.append(bag_message("/loop_closure", loop_msg(0, 599)))
        client.play(messages, None, node)
        client.wait_taken(node, 60)
        settled = client.wait_idle(node, 60)
        assert counts(settled, "loop_closures_accepted") == 1 and counts(settled, "optimizations") == 1
        assert counts(settled, "keyframes") > 50
        yield {"node": node, "client": client, "log": log, "saved": tmp / "saved"}
    finally:
        client.close()
        node.stop()


def send_and_settle(live_node, message: BagMessage) -> dict:
    client = live_node["client"]
    client.play([message], None, live_node["node"])
    client.wait_taken(live_node["node"], 30)
    return client.wait_idle(live_node["node"], 30)


def saved_graph_text(live_node) -> str:
    response = live_node["client"].save_graph()
    assert response.success, response.message
    return (live_node["saved"] / "graph.g2o").read_text()


def wait_for_log(log: Path, text: str, timeout_s: float = 5.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        content = log.read_text()
        if text in content:
            return content
        time.sleep(0.05)
    return log.read_text()


BAD_MESSAGES = {
    "loop_closure non-finite": ("/loop_closure", lambda: loop_msg(20, 580, **{"pose.pose.position.x": float("nan")}),
                                "loop_closures", "non_finite"),
    "loop_closure quaternion not unit": ("/loop_closure", lambda: loop_msg(20, 580, **{"pose.pose.orientation.w": 1.5}),
                                         "loop_closures", "quaternion_not_unit"),
    "loop_closure covariance not PSD": ("/loop_closure",
                                        lambda: loop_msg(20, 580, covariance=np.diag([1e-2, 1e-2, -1e-2, 1e-4, 1e-4,
                                                                                      1e-4])),
                                        "loop_closures", "covariance_not_positive_semidefinite"),
    "loop_closure unparseable frame_id": ("/loop_closure",
                                          lambda: loop_msg(20, 580, **{"header.frame_id": "base_link@1700000001.5"}),
                                          "loop_closures", "bad_frame_id"),
    "odometry non-finite": ("/odom", lambda: odom_msg(600, **{"pose.pose.position.y": float("inf")}),
                            "odometry", "non_finite"),
    "odometry quaternion not unit": ("/odom", lambda: odom_msg(600, **{"pose.pose.orientation.z": 0.9,
                                                                       "pose.pose.orientation.w": 0.9}),
                                     "odometry", "quaternion_not_unit"),
    "odometry covariance not PSD": ("/odom", lambda: odom_msg(600, **{"pose.covariance": -np.eye(6)}),
                                    "odometry", "covariance_not_positive_semidefinite"),
    # matched to no odometry: both stamps long before the first message
    "loop_closure stamps match no odometry": ("/loop_closure", lambda: loop_msg(-4000, -3000),
                                              "loop_closures", "unmatched_stamp_i"),
}


@pytest.mark.parametrize("case", list(BAD_MESSAGES))
def test_bad_message_is_counted_warned_and_changes_nothing(live_node, case):
    topic, make, prefix, reason = BAD_MESSAGES[case]
    before_graph = saved_graph_text(live_node)
    before = live_node["client"].wait_idle(live_node["node"], 30)
    after = send_and_settle(live_node, bag_message(topic, make()))
    key = f"{prefix}_rejected_by_reason.{reason}"
    assert counts(after, key) == counts(before, key) + 1
    assert counts(after, f"{prefix}_rejected") == counts(before, f"{prefix}_rejected") + 1
    assert counts(after, f"{prefix}_received") == counts(before, f"{prefix}_received") + 1
    for unchanged in ("keyframes", "edges", "loop_closures_accepted", "optimizations"):
        assert counts(after, unchanged) == counts(before, unchanged), unchanged
    assert saved_graph_text(live_node) == before_graph
    name = "odometry" if prefix == "odometry" else "loop_closure"
    log = wait_for_log(live_node["log"], f"rejected {name} message [{reason}]")
    assert f"rejected {name} message [{reason}]" in log
    live_node["node"].check_alive()


def test_unmatched_loop_closure_shows_in_diagnostics(live_node):
    """The /diagnostics array carries the rejection count and a WARN level after a rejection."""
    from diagnostic_msgs.msg import DiagnosticArray

    send_and_settle(live_node, bag_message("/loop_closure", loop_msg(-9000, -8000)))
    client, seen = live_node["client"], []
    subscription = client.node.create_subscription(DiagnosticArray, "/diagnostics", seen.append, 10)
    deadline = time.monotonic() + 5
    while not seen and time.monotonic() < deadline:
        client.spin_once(0.05)
    client.node.destroy_subscription(subscription)
    status = next(s for s in seen[-1].status if s.name.startswith("pgo_chordal:"))
    values = {kv.key: kv.value for kv in status.values}
    assert int(values["loop_closures_rejected_by_reason.unmatched_stamp_i"]) >= 1
    assert status.level == b"\x01" and "rejected" in status.message


def test_all_zero_covariance_uses_the_default_and_counts_it(live_node):
    before = live_node["client"].wait_idle(live_node["node"], 30)
    after = send_and_settle(live_node, bag_message("/loop_closure", loop_msg(0, 599, covariance=np.zeros((6, 6)))))
    assert counts(after, "all_zero_covariances.loop_closure") == counts(before, "all_zero_covariances.loop_closure") + 1
    assert counts(after, "default_covariances_used") == counts(before, "default_covariances_used") + 1
    assert counts(after, "loop_closures_accepted") == counts(before, "loop_closures_accepted") + 1
    assert counts(after, "edges") == counts(before, "edges") + 1
    saved_graph_text(live_node)
    graph = read_g2o(live_node["saved"] / "graph.g2o")
    # config/pgo.yaml defaults: sigma 0.1 m and 0.05 rad; information in the standard parametrisation (q_v = rot/2)
    expected = np.diag(1.0 / np.array([0.1, 0.1, 0.1, 0.025, 0.025, 0.025]) ** 2)
    np.testing.assert_allclose(graph.information[-1], expected, rtol=1e-9)
    assert not np.allclose(graph.information[-2], expected)  # the first loop closure kept its own covariance


def test_sigterm_stops_the_node_cleanly_with_summary_and_logs(ros_env, tmp_path):
    import rclpy

    # a domain of its own: the module's live node is still running on DOMAIN_ID
    domain = str(100 + (os.getpid() + 50) % 100)  # Fast DDS refuses (aborts on) domains above 232
    node, log = start_node({**ros_env, "ROS_DOMAIN_ID": domain}, tmp_path, log_backend="mcap",
                           mcap_path=tmp_path / "term.mcap")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(domain))
    client = ReplayClient(TOPICS, context=context)
    try:
        client.wait_for_node(node, 60)
        client.play([bag_message("/odom", odom_msg(k)) for k in range(50)], None, node)
        client.wait_taken(node, 30)
    finally:
        client.close()
        rclpy.try_shutdown(context=context)
    node.process.terminate()  # SIGTERM
    assert node.process.wait(60) == 0, log.read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["odometry_received"] == 50 and summary["keyframes"] >= 2
    assert len(summary["trajectory"]["stamps_ns"]) == summary["keyframes"]
    with AnyReader([tmp_path / "term.mcap"]) as reader:  # finished: summary section and footer written
        assert sum(1 for c, _, _ in reader.messages() if c.topic == "/odom") == 50
    assert "shutting down" in log.read_text()


def test_a_node_whose_replay_died_shuts_itself_down(ros_env, tmp_path):
    """``NodeProcess`` children watch their parent: a crashed replay (or test) leaves no node running."""
    script = ("import os, sys, time\n"
              "from pgo_chordal.cli.replay import NodeProcess\n"
              f"node = NodeProcess(None, {{}}, dict(os.environ), output=open({str(tmp_path / 'orphan.log')!r}, 'w'))\n"
              "print(node.process.pid, flush=True)\n"
              "time.sleep(2.0)\n"
              "os._exit(0)\n")
    done = subprocess.run([sys.executable, "-c", script], env={**ros_env, "PYTHONPATH": str(REPO)},
                          capture_output=True, text=True, timeout=60)
    pid = int(done.stdout.split()[0])
    deadline = time.monotonic() + 20
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not Path(f"/proc/{pid}").exists() or Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    assert "exited" in (tmp_path / "orphan.log").read_text()


def test_the_startup_line_says_when_the_kernels_are_the_numpy_fallback(ros_env, live_node, tmp_path):
    """A node without the compiled kernels runs several times slower: its startup line must say so (and a
    node with them must not)."""
    assert "listening on" in live_node["log"].read_text()
    assert "numpy fallback" not in live_node["log"].read_text()
    node, log = start_node(dict(ros_env, PGO_CHORDAL_KERNELS="numpy"), tmp_path)
    try:
        text = wait_for_log(log, "listening on", timeout_s=60.0)
    finally:
        node.stop()
    assert "per-edge kernels: numpy fallback, several times slower" in text


# ============================================================== a g2o file through the node
def test_a_g2o_file_played_through_the_node_ends_at_optimize_s_chi2_with_every_vertex(ros_env, tmp_path):
    """``g2o-to-bag parking-garage.g2o`` then ``replay``: the bag carries the node parameters under which the
    node's problem is the file's (its information in the message covariances, every vertex a keyframe), so
    the node ends where ``pgo-chordal optimize`` ends on the file with the same settings (chordal GN, the
    default epsilon), to 1e-6 relative, with all 1661 vertices."""
    from conftest import dataset_path

    # a domain of its own: the module's live node (also named pgo_chordal) is still running on DOMAIN_ID, and a
    # replay talking to two nodes of one name paces itself by the wrong one's counters
    domain = str(100 + (os.getpid() + 25) % 100)
    env = {**ros_env, "ROS_DOMAIN_ID": domain, "PYTHONPATH": str(REPO)}
    source = dataset_path("parking-garage")
    bag = tmp_path / "garage.mcap"
    made = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "g2o-to-bag", str(source), str(bag)], env=env,
                          capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    done = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "replay", str(bag), "--fast", "--json",
                           "--node-log", str(tmp_path / "node.log")], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    assert "asks for node parameters" in done.stderr
    assert result["keyframes"] == read_g2o(source).num_vertices == 1661
    assert result["loop_closures_accepted"] == result["loop_closures_received"] == 6275 - 1660
    offline = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "optimize", str(source), "--error", "chordal",
                              "--iterations", "100", "--json"], env=env, capture_output=True, text=True, timeout=300)
    assert offline.returncode == 0, offline.stderr
    reference = json.loads(offline.stdout)
    assert reference["status"] == "converged"
    assert result["final_chi2"] == pytest.approx(reference["final_chi2"], rel=1e-6)
