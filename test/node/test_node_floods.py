"""Floods into a live ``pgo_node`` (a separate process, real Fast DDS, private domain, loopback only).

* **Inputs.** 6000 odometry messages published as fast as a reliable publisher goes (a fraction of a
  second): the node takes every one (``~/input_count``, ``/diagnostics``, the summary), and its
  ``odometry_lost`` counter exists and is 0. Formerly its keep-last-1000 subscription let the burst
  overwrite what was queued: about 1300 taken, nothing counted. A publisher that drops messages itself
  (keep-last 10, outrun by the burst) is what ``odometry_lost`` counts: taken + lost = sent.
* **Services.** 100 clients calling ``~/save_graph`` at once all get an answer and the files are whole
  (``graph.g2o`` parses, ``trajectory.tum`` has one line per keyframe); 100 calling ``~/optimize`` at
  once all get an answer, from far fewer runs (one run answers every call waiting when it starts).
  Formerly the services' keep-last-10 request queues dropped the rest, and ``~/optimize`` blocked the
  executor for every call in turn.

The clients here have a keep-all response history: rmw_fastrtps delivers every response of a service to
every client's response reader, so a client with ROS's default depth of 10 loses its own answer when more
than 10 others arrive before it takes it -- a property of the client, not of the node
(docs/ros_interface.md, "Inputs, losses and services under load").
"""

from __future__ import annotations

import itertools
import json
import time

import numpy as np
import pytest
import test_node_integration as integration
from nav_msgs.msg import Odometry
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_srvs.srv import Trigger
from test_node_integration import TOPICS, counts, start_node
from test_replay_hostile import odom

from pgo_chordal.cli.replay import ReplayClient
from pgo_chordal.io.g2o import read_g2o

ros_env = integration.ros_env  # the fixture: private ROS_DOMAIN_ID, localhost discovery
BURST = 6000
CALLS = 100
KEEP_ALL = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
_next_sample = itertools.count()  # the drive goes on from test to test (stamps keep increasing)


@pytest.fixture(scope="module")
def flood_node(ros_env, tmp_path_factory):
    """One node for the module; each test works with differences of its counters."""
    tmp = tmp_path_factory.mktemp("flood_node")
    node, log = start_node(ros_env, tmp, seal_delay_s=0.0, path_publish_period_s=0.0)
    client = ReplayClient(TOPICS)
    try:
        client.wait_for_node(node, 60)
        yield {"node": node, "client": client, "log": log, "tmp": tmp, "publishers": []}
    finally:
        client.close()
        status = node.stop(60)
    assert status == 0, log.read_text()[-3000:]
    summary = json.loads((tmp / "summary.json").read_text())
    assert summary["odometry_lost"] >= 0 and summary["loop_closures_lost"] == 0  # in the summary too


def burst(flood_node, qos: QoSProfile, n: int) -> float:
    """Publish ``n`` odometry messages (the circle drive, 200 Hz stamps) as fast as possible; the seconds taken."""
    client = flood_node["client"]
    publisher = client.node.create_publisher(Odometry, "/odom", qos)
    # kept: a keep-all writer destroyed now would take with it what it has not delivered yet
    flood_node["publishers"].append(publisher)
    deadline = time.monotonic() + 30
    while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
        client.spin_once(0.05)
    time.sleep(0.5)  # discovery both ways: the node's reader must know this writer before it floods
    data = [serialize_message(odom(next(_next_sample))) for _ in range(n)]
    start = time.monotonic()
    for cdr in data:
        publisher.publish(cdr)
    return time.monotonic() - start



def settled(flood_node, expected_taken_plus_lost: int, timeout_s: float = 90.0) -> dict:
    """``/diagnostics`` once taken + lost reach ``expected_taken_plus_lost`` (or the timeout)."""
    client, node = flood_node["client"], flood_node["node"]
    deadline = time.monotonic() + timeout_s
    while True:
        values = client._fresh_diagnostics(node, deadline + 5)
        if counts(values, "input_messages_taken") + counts(values, "odometry_lost") >= expected_taken_plus_lost:
            return values
        if time.monotonic() > deadline:
            return values


def test_a_burst_of_6000_odometry_messages_is_taken_whole(flood_node):
    client = flood_node["client"]
    before = client.wait_idle(flood_node["node"], 30, expected=0)
    publish_seconds = burst(flood_node, KEEP_ALL, BURST)
    start = time.monotonic()
    after = settled(flood_node, counts(before, "input_messages_taken") + BURST)
    taken = counts(after, "input_messages_taken") - counts(before, "input_messages_taken")
    print(f"{BURST} odometry messages published in {publish_seconds:.2f} s; the node took {taken}, "
          f"lost {after.get('odometry_lost')}, all taken {publish_seconds + time.monotonic() - start:.1f} s "
          f"after the first was sent")
    assert publish_seconds < 5.0  # a burst: far faster than the node takes them
    assert taken == BURST
    assert counts(after, "odometry_received") - counts(before, "odometry_received") == BURST
    assert after["odometry_lost"] == "0" and after["loop_closures_lost"] == "0"
    assert counts(after, "odometry_rejected") == counts(before, "odometry_rejected")
    assert counts(after, "keyframes") > counts(before, "keyframes") + 50
    flood_node["node"].check_alive()


def test_what_an_outrun_publisher_drops_is_counted_as_lost(flood_node):
    """A keep-last-10 publisher outrun by its own burst drops messages before the node has them; Fast DDS reports
    them (the message-lost event) and the node counts them: every message sent is taken or counted lost."""
    client = flood_node["client"]
    before = client.wait_idle(flood_node["node"], 60, expected=0)
    shallow = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    burst(flood_node, shallow, BURST)
    expected = counts(before, "input_messages_taken") + counts(before, "odometry_lost") + BURST
    after = settled(flood_node, expected)
    taken = counts(after, "input_messages_taken") - counts(before, "input_messages_taken")
    lost = counts(after, "odometry_lost") - counts(before, "odometry_lost")
    print(f"keep-last-10 publisher, {BURST} sent: {taken} taken, {lost} counted lost")
    assert lost > 0
    assert taken + lost == BURST
    assert integration.wait_for_log(flood_node["log"], "odometry messages lost before they reached the node")
    flood_node["node"].check_alive()


def concurrent_calls(client: ReplayClient, service: str, n: int, timeout_s: float = 120.0):
    """``n`` clients, each calling ``service`` once, all requests sent at once; ``(responses, seconds)``."""
    callers = [client.node.create_client(Trigger, service, qos_profile=KEEP_ALL) for _ in range(n)]
    deadline = time.monotonic() + 30
    while not all(c.service_is_ready() for c in callers) and time.monotonic() < deadline:
        client.spin_once(0.05)
    start = time.monotonic()
    futures = [c.call_async(Trigger.Request()) for c in callers]
    deadline = start + timeout_s
    while not all(f.done() for f in futures) and time.monotonic() < deadline:
        client.spin_once(0.05)
    seconds = time.monotonic() - start
    responses = [f.result() for f in futures if f.done()]
    for caller in callers:
        client.node.destroy_client(caller)
    return responses, seconds


def test_100_concurrent_save_graph_calls_are_all_answered_and_the_files_are_whole(flood_node):
    client = flood_node["client"]
    if counts(client.wait_idle(flood_node["node"], 60, expected=0), "keyframes") < 10:
        client.play([integration.bag_message("/odom", odom(next(_next_sample))) for _ in range(600)], None,
                    flood_node["node"])
    values = client.wait_idle(flood_node["node"], 60, expected=0)
    keyframes = counts(values, "keyframes")
    responses, seconds = concurrent_calls(client, "/pgo_chordal/save_graph", CALLS)
    print(f"{CALLS} concurrent ~/save_graph calls: {len(responses)} answered in {seconds:.2f} s, "
          f"{integration.wait_for_log(flood_node['log'], 'wrote').count('wrote ')} saves")
    assert len(responses) == CALLS
    assert all(r.success for r in responses), {r.message for r in responses}
    saved = flood_node["tmp"] / "saved"
    graph = read_g2o(saved / "graph.g2o")
    assert graph.num_vertices == keyframes and graph.num_edges == counts(values, "edges")
    tum = np.loadtxt(saved / "trajectory.tum")
    assert tum.shape == (keyframes, 8) and np.all(np.isfinite(tum)) and np.all(np.diff(tum[:, 0]) > 0)
    flood_node["node"].check_alive()


def test_100_concurrent_optimize_calls_are_all_answered(flood_node):
    client = flood_node["client"]
    before = client.wait_idle(flood_node["node"], 60, expected=0)
    responses, seconds = concurrent_calls(client, "/pgo_chordal/optimize", CALLS)
    after = client.wait_idle(flood_node["node"], 60, expected=0)
    runs = counts(after, "optimizations") - counts(before, "optimizations")
    print(f"{CALLS} concurrent ~/optimize calls: {len(responses)} answered in {seconds:.2f} s by {runs} runs")
    assert len(responses) == CALLS
    assert all(r.success and "optimisation" in r.message for r in responses), {r.message for r in responses}
    assert 1 <= runs < CALLS  # a run answers every call waiting when it starts
    flood_node["node"].check_alive()
