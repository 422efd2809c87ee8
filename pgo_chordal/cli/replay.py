"""``pgo-chordal replay BAG``: play a rosbag2 MCAP bag into ``pgo_node`` (a separate process) and summarise.

(Longer than a module should be: the node process, the rclpy client with its three playing modes and
the summary are one protocol with the node -- what the client waits for is what the node publishes --
and the tests drive its parts directly; split, each part would import the others' state.)

What it does, in order:

1. reads the bag (a ``.mcap`` file or a bag directory, :func:`msg_adapters.bag.read_bag`):
   the ``/odom`` and ``/loop_closure`` messages to play (raw CDR, in log-time order) and
   ``/ground_truth`` when present;
2. picks the DDS environment: ``ROS_DOMAIN_ID`` is kept when set, else a private one is
   drawn for this run (:data:`DOMAIN_RANGE`); ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
   unless set;
3. starts ``python -m pgo_chordal.node.pgo_node --ros-args --params-file YAML -p use_sim_time:=true
   -p log_backend:=... -p summary_path:=...`` and waits until its subscriptions, its
   ``~/input_count`` and its services are matched;
4. publishes every message (with ``--resume-from FILE`` only those after the checkpoint,
   :func:`messages_after_checkpoint`) through real rclpy publishers (reliable, keep-all), with
   ``/clock`` set to each message's log time first, in one of two ways (:class:`Playback`):

   * **flow-controlled** (``--fast``: as fast as the node takes them; ``--paced R``: at R times
     real time, the default with R = 1): at most ``--window`` messages in flight, counted
     against the node's ``~/input_count`` (messages it has fully processed), and the bag's
     order kept *across* topics: each topic is a separate DDS stream the node's executor serves
     in its own order, so at every topic switch (before and after each loop closure) the
     replayer waits until the node has taken everything sent before. With ``--settle`` it also
     waits, after each loop closure, until the node is idle: the optimisation schedule then
     depends on the bag only (what makes a resumed run end like an uninterrupted one);
   * **no flow control** (``--rate R``: at R times real time; ``--rate max``: as fast as the
     publishers go), like ``ros2 bag play``: the node gets what a live front-end at that speed
     would send, bursts and loop closures overtaking their odometry included. Afterwards the
     replayer waits until the node has taken (or lost, by its ``*_lost`` counters) every message:
     after :data:`QUIET_S` without progress the rest is reported as ``unaccounted``;
5. waits until the node is idle (its ``/diagnostics`` say every message sent was taken,
   no optimisation is running or due and the path is published). Loop closures that
   arrived during a run are optimised by the node itself (coalesced into its next run);
   only when some are still pending -- ``loop_closures_per_optimization > 1`` leaves a
   remainder below the threshold -- the replayer calls ``~/optimize`` once, so the final
   estimate always includes every accepted loop closure;
   then, the bag being the end of the input, it calls ``~/optimize`` once more: the keyframes
   still pending (``seal_delay_s``) are sealed, the newest odometry sample becomes one, the
   held loop closures are placed, and the graph is optimised (every vertex of a
   ``g2o-to-bag`` bag is a keyframe);
6. calls ``~/save_graph`` with ``--save-graph DIR`` (the node's ``output_directory``);
7. stops the node with SIGINT, reads the JSON summary it writes on shutdown, computes the
   ATE against ``/ground_truth`` and prints a table (or one JSON object with ``--json``): with
   every counter of the node's statistics, whatever the back-end counts (taken, held,
   duplicate, rejected by reason, lost, ...), under the node's own key.

ATE: the ground truth is interpolated at the keyframe stamps (slerp / linear, exact at
sample stamps; keyframes outside its span are left out), then
:func:`pgo_chordal.core.metrics.absolute_trajectory_error` with a rigid alignment (Umeyama
without scale, as ``evo_ape --align``) for the raw odometry poses of the keyframes
(``ate_position_m_odometry``) and for the optimised path (``ate_position_m_optimized``).
``final_chi2`` is the standard chi2 of the final estimate (for chordal runs the paper's
chordal reprojected chi2). Latencies are the node's, from a loop closure's arrival to the
publication of the path corrected with it.

Progress goes to stderr (one updating line on a terminal, a line every 10 s otherwise);
the node's own log output goes to stderr too, or to ``--node-log FILE``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pgo_chordal.core import se3
from pgo_chordal.core.errors import BagError, PgoError
from pgo_chordal.node.params import PARENT_PID_VARIABLE

__all__ = [
    "DOMAIN_RANGE",
    "BagContents",
    "NodeProcess",
    "Playback",
    "ReplayClient",
    "ReplayError",
    "default_params_file",
    "header_stamp_ns",
    "load_bag",
    "messages_after_checkpoint",
    "ros_environment",
    "trajectory_at",
]

DOMAIN_RANGE = (120, 220)
"""Private ``ROS_DOMAIN_ID`` values drawn from (Fast DDS accepts up to 232)."""
QUIET_S = 10.0
"""Without flow control: after the last message, the node taking (or losing) none for this long [s] ends the
wait; what it has not accounted for is reported as ``unaccounted``."""
NODE_NAME = "pgo_chordal"
REPO_ROOT = Path(__file__).resolve().parents[2]


class ReplayError(PgoError):
    """The replay could not complete (node died, timeout, nothing to play)."""


class Playback(NamedTuple):
    """How messages are played: ``rate`` times real time (``None``: as fast as possible), with or without flow
    control (the window and the topic-switch waits of :meth:`ReplayClient.play`)."""

    rate: float | None
    flow_control: bool = True

    @property
    def name(self) -> str:
        if self.flow_control:
            return "fast" if self.rate is None else f"paced {self.rate:g}"
        return "rate max" if self.rate is None else f"rate {self.rate:g}"


# =============================================================================== bag
@dataclass
class BagContents:
    """What a replay plays (raw CDR in log-time order) and the ground truth it is scored against."""

    messages: list = field(repr=False)
    """``msg_adapters.bag.BagMessage`` of the played topics, sorted by log time (stable)."""
    topics: dict[str, str]
    gt_stamps_ns: np.ndarray | None = field(default=None, repr=False)
    gt_R: np.ndarray | None = field(default=None, repr=False)
    gt_t: np.ndarray | None = field(default=None, repr=False)
    node_parameters: dict[str, str] = field(default_factory=dict)
    """What the bag asks the node to run with (its ``pgo_chordal.node_parameters`` record: ``g2o-to-bag``'s)."""

    @property
    def has_ground_truth(self) -> bool:
        return self.gt_stamps_ns is not None and len(self.gt_stamps_ns) > 1


ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
LOOP_CLOSURE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"


def _warn(text: str) -> None:
    print(f"[replay] warning: {text}", file=sys.stderr, flush=True)


def load_bag(path, odom_topic: str = "/odom", loop_closure_topic: str = "/loop_closure",
             ground_truth_topic: str = "/ground_truth") -> BagContents:
    """Read the messages to play and the ground truth (``nav_msgs/Odometry`` poses) of a bag.

    The bag is checked first (:func:`msg_adapters.bag.inspect_bag`) against the types the node
    takes: every problem is warned about on stderr; a missing or wrong-typed odometry topic is a
    :class:`ReplayError` naming the file, the topic and the type found; a loop-closure or
    ground-truth topic of another type is skipped with a warning.
    """
    from msg_adapters.bag import bag_metadata, deserialize, inspect_bag, read_bag
    from msg_adapters.stamps import stamp_to_ns
    from pgo_chordal.cli.g2o_to_bag import NODE_PARAMETERS_RECORD

    expected = {odom_topic: ODOMETRY_TYPE, loop_closure_topic: LOOP_CLOSURE_TYPE, ground_truth_topic: ODOMETRY_TYPE}
    inspection = inspect_bag(path, expected)
    for problem in inspection.problems:
        _warn(problem)
    wrong = inspection.wrong_type_topics
    topics = inspection.topics()  # usable channels only: wrong-typed ones are left out
    if odom_topic not in topics:
        if odom_topic in wrong:
            raise ReplayError(f"{path}: topic {odom_topic} has type {wrong[odom_topic]}, expected {ODOMETRY_TYPE}")
        raise ReplayError(f"{path}: no usable {odom_topic} topic of type {ODOMETRY_TYPE} "
                          f"(topics: {', '.join(topics) or 'none'})")
    for topic in (loop_closure_topic, ground_truth_topic):
        if topic in wrong and topic not in topics:
            _warn(f"{path}: topic {topic} has type {wrong[topic]}, expected {expected[topic]}: skipped")
    played = [t for t in (odom_topic, loop_closure_topic) if t in topics]
    wanted = played + ([ground_truth_topic] if ground_truth_topic in topics else [])
    messages, gt = [], []
    # skipped channels were warned about above (inspection.problems): no second report
    for message in read_bag(path, wanted, expected_types=expected, on_skip=lambda _text: None):
        if message.topic == ground_truth_topic:
            msg = deserialize(message)
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            gt.append((stamp_to_ns(msg.header.stamp), q.x, q.y, q.z, q.w, p.x, p.y, p.z))
        else:
            messages.append(message)
    messages.sort(key=lambda m: m.stamp_ns)
    contents = BagContents(messages, {t: topics[t] for t in played})
    contents.node_parameters = bag_metadata(path).get(NODE_PARAMETERS_RECORD, {})
    if gt:
        gt.sort(key=lambda row: row[0])
        rows = np.array([row[1:] for row in gt], dtype=float)
        contents.gt_stamps_ns = np.array([row[0] for row in gt], dtype=np.int64)
        contents.gt_R = se3.quat_to_rotmat(rows[:, :4])
        contents.gt_t = rows[:, 4:]
    return contents


def header_stamp_ns(cdr: bytes) -> int:
    """``header.stamp`` of a serialised message that starts with a ``std_msgs/Header`` (Odometry,
    PoseWithCovarianceStamped, ...), read from the CDR bytes: after the 4-byte encapsulation header
    (``00 01`` little endian, ``00 00`` big endian) come ``sec`` (int32) and ``nanosec`` (uint32)."""
    if len(cdr) < 12 or cdr[0] != 0 or cdr[1] not in (0, 1):
        raise ReplayError(f"not a CDR message with a header ({len(cdr)} bytes)")
    sec, nanosec = struct.unpack("<iI" if cdr[1] == 1 else ">iI", cdr[4:12])
    return sec * 1_000_000_000 + nanosec


def messages_after_checkpoint(messages, meta: dict, odom_topic: str = "/odom",
                              loop_closure_topic: str = "/loop_closure") -> list:
    """What a node resumed from a checkpoint (its ``meta``) still has to be fed, in bag order.

    The odometry messages stamped after the checkpoint's newest odometry, and the loop closures
    after the ones the checkpointed node had received (it counts every message of that topic, valid
    or not): with a replay that keeps the bag's order across topics, this is exactly the rest of the
    bag after the message the checkpoint was taken at.
    """
    last_odometry = meta.get("last_odometry_stamp_ns")
    if last_odometry is None:
        last_odometry = -1
    skip_loops = int(meta.get("node", {}).get("inputs", {}).get("received", {}).get("loop_closure", 0))
    rest, loops_seen = [], 0
    for message in messages:
        if message.topic == odom_topic:
            if header_stamp_ns(message.data) > last_odometry:
                rest.append(message)
        elif message.topic == loop_closure_topic:
            loops_seen += 1
            if loops_seen > skip_loops:
                rest.append(message)
        else:
            rest.append(message)
    return rest


def trajectory_at(stamps_ns, ref_stamps_ns, ref_R, ref_t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses of a reference trajectory at ``stamps_ns``: ``(inside (N,) bool, R (K,3,3), t (K,3))``.

    Between two reference samples ``a, b``: ``R = R_a exp(tau log(R_a^T R_b))``, ``t`` linear
    (exact at sample stamps); stamps outside the reference's span are not returned (``inside``
    false). ``ref_stamps_ns`` must be strictly increasing.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    ref = np.asarray(ref_stamps_ns, dtype=np.int64)
    inside = (stamps >= ref[0]) & (stamps <= ref[-1])
    s = stamps[inside]
    b = np.clip(np.searchsorted(ref, s, side="left"), 1, len(ref) - 1)
    a = b - 1
    tau = ((s - ref[a]) / (ref[b] - ref[a]).astype(float))[:, None]
    Ra, Rb = ref_R[a], ref_R[b]
    R = Ra @ se3.exp_so3(tau * se3.log_so3(np.swapaxes(Ra, -1, -2) @ Rb))
    t = (1.0 - tau) * ref_t[a] + tau * ref_t[b]
    return inside, se3.project_to_so3(R), t


# =============================================================================== environment
def ros_environment(base: dict | None = None, rng: random.Random | None = None) -> dict[str, str]:
    """``base`` (default ``os.environ``) with ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE`` set.

    A ``ROS_DOMAIN_ID`` already set is kept; otherwise one is drawn from :data:`DOMAIN_RANGE`.
    """
    env = dict(os.environ if base is None else base)
    if not env.get("ROS_DOMAIN_ID"):
        rng = rng or random.Random(os.getpid() ^ time.time_ns())
        env["ROS_DOMAIN_ID"] = str(rng.randrange(*DOMAIN_RANGE))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def default_params_file() -> Path | None:
    """``config/pgo.yaml`` of the source tree, else of the installed package share; ``None`` if neither."""
    candidates = [REPO_ROOT / "config" / "pgo.yaml"]
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory("pgo_chordal")) / "config" / "pgo.yaml")
    except Exception:  # not an ament install (plain venv): only the source tree
        pass
    return next((p for p in candidates if p.is_file()), None)


# =============================================================================== node process
class NodeProcess:
    """``pgo_node`` as a child process: ``python -m pgo_chordal.node.pgo_node --ros-args ...``."""

    def __init__(self, params_file: Path | None, overrides: dict[str, str], env: dict[str, str],
                 output=None, remaps: dict[str, str] | None = None) -> None:
        command = [sys.executable, "-m", "pgo_chordal.node.pgo_node", "--ros-args"]
        if params_file is not None:
            command += ["--params-file", str(params_file)]
        for name, value in overrides.items():
            command += ["-p", f"{name}:={value}"]
        for name, value in (remaps or {}).items():
            command += ["-r", f"{name}:={value}"]
        env = dict(env)
        # the package importable in the child even when it is not installed (a source checkout)
        package_root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([package_root, *filter(None, [env.get("PYTHONPATH")])])
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.command = command
        out = 2 if output is None else output  # the node's log lines go to our stderr by default
        env[PARENT_PID_VARIABLE] = str(os.getpid())  # the node stops itself if we die (no orphan left behind)
        self.process = subprocess.Popen(command, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=out)

    @property
    def alive(self) -> bool:
        return self.process.poll() is None

    def check_alive(self) -> None:
        if not self.alive:
            raise ReplayError(f"pgo_node exited with status {self.process.returncode}: {' '.join(self.command)}")

    def stop(self, timeout_s: float = 120.0) -> int:
        """SIGINT (clean shutdown: summary and logs written), SIGKILL if it does not exit in time."""
        if self.alive:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)
        return self.process.returncode


# =============================================================================== the rclpy side
class ReplayClient:
    """Publishers, the node's progress topics and its service clients, in a private rclpy context.

    ``node_name`` is the name of the ``pgo_node`` to talk to (its private topics are under it).
    """

    def __init__(self, topics: dict[str, str], node_name: str = NODE_NAME, window: int = 100,
                 context=None) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import UInt64
        from std_srvs.srv import Trigger

        from msg_adapters.bag import message_class

        self._rclpy = rclpy
        self.window = int(window)
        if self.window < 1:
            raise ReplayError("the window must be at least one message")
        self._own_context = context is None
        self.context = rclpy.Context() if context is None else context
        if self._own_context:
            rclpy.init(context=self.context)
        self.node = rclpy.create_node("pgo_chordal_replay", context=self.context)
        from rclpy.executors import SingleThreadedExecutor

        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        # keep-all: without flow control a keep-last history would drop what the node has not acknowledged yet;
        # keep-all makes a publisher wait instead (DDS's own back-pressure, "as fast as the publishers go")
        reliable = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        self._publishers = {topic: self.node.create_publisher(message_class(type_name), topic, reliable)
                            for topic, type_name in topics.items()}
        self._clock_pub = self.node.create_publisher(Clock, "/clock", reliable)
        self._clock_type = Clock
        self.taken = 0
        self.diagnostics: dict[str, str] | None = None
        self._input_count_seen = False
        self.node.create_subscription(UInt64, f"/{node_name}/input_count", self._on_input_count, 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self._optimize = self.node.create_client(Trigger, f"/{node_name}/optimize")
        self._save_graph = self.node.create_client(Trigger, f"/{node_name}/save_graph")
        self._trigger = Trigger
        self.published = 0
        self.taken_at_end_of_play: int | None = None
        """``~/input_count`` when the last message had been published (far below it without flow control)."""
        self._last_clock = -1
        self._node_name = node_name

    # ----------------------------------------------------------------- callbacks
    def _on_input_count(self, msg) -> None:
        self._input_count_seen = True
        self.taken = max(self.taken, int(msg.data))

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith(f"{self._node_name}:"):
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def spin_once(self, timeout_s: float) -> None:
        self._executor.spin_once(timeout_sec=timeout_s)

    # ----------------------------------------------------------------- phases
    def wait_for_node(self, node: NodeProcess | None, timeout_s: float) -> None:
        """Until the node's subscriptions, ``~/input_count`` and both services are matched."""
        deadline = time.monotonic() + timeout_s
        while True:
            if node is not None:
                node.check_alive()
            matched = all(p.get_subscription_count() > 0 for p in self._publishers.values())
            if (matched and self._input_count_seen and self._optimize.service_is_ready()
                    and self._save_graph.service_is_ready()):
                return
            if time.monotonic() > deadline:
                raise ReplayError(f"pgo_node did not come up within {timeout_s:.0f} s (subscriptions matched: "
                                  f"{matched}, input_count seen: {self._input_count_seen})")
            self.spin_once(0.05)

    def _wait_window(self, node: NodeProcess | None, stall_timeout_s: float, limit: int) -> None:
        """Until fewer than ``limit`` published messages are not yet taken."""
        last_progress, last_taken = time.monotonic(), self.taken
        while self.published - self.taken >= limit:
            self.spin_once(0.01)
            if self.taken != last_taken:
                last_progress, last_taken = time.monotonic(), self.taken
            elif time.monotonic() - last_progress > stall_timeout_s:
                raise ReplayError(f"pgo_node took no message for {stall_timeout_s:.0f} s "
                                  f"({self.taken} of {self.published} taken)")
            if node is not None:
                node.check_alive()

    def play(self, messages, rate: float | None, node: NodeProcess | None = None, progress=None,
             stall_timeout_s: float = 120.0, settle_after: str | None = None, on_published=None,
             flow_control: bool = True) -> None:
        """Publish ``messages`` (raw CDR) with ``/clock`` at ``rate`` times real time (``None``: as fast as possible).

        With ``flow_control`` (the default) "as fast as possible" is as fast as the node takes them: at most
        :attr:`window` messages not yet taken, and at each topic switch everything before taken (module
        docstring). ``settle_after`` (a topic, e.g. the loop closures'): after each message of it, wait until the
        node is idle (:meth:`wait_idle`) before the next one, so every optimisation runs on exactly the
        messages before it and nothing arrives during a run: the optimisation schedule, hence the
        result, depends on the bag only, not on timing. Without ``flow_control`` (``ros2 bag play``) nothing
        waits for the node: the messages go out on the bag's schedule, or as fast as the publishers go.
        ``on_published(count)`` after each message.
        """
        from msg_adapters.stamps import ns_to_stamp

        if not messages:
            return
        if not flow_control and settle_after is not None:
            raise ReplayError("settling after each loop closure is flow control: not without it")
        first_stamp, start = messages[0].stamp_ns, time.monotonic()
        previous_topic = None
        for message in messages:
            if rate is not None:
                due = start + (message.stamp_ns - first_stamp) * 1e-9 / rate
                while (remaining := due - time.monotonic()) > 0:
                    self.spin_once(min(remaining, 0.05))
            if flow_control:
                # Each topic is its own DDS stream and the node's executor serves them in its own order, so the
                # bag's order across topics holds only if a topic switch waits until everything before it is taken.
                switch = previous_topic is not None and message.topic != previous_topic
                self._wait_window(node, stall_timeout_s, limit=1 if switch else self.window)
            elif self.published % 200 == 0:  # keep ~/input_count (progress) current; costs one wait-set round
                self.spin_once(0.0)
            previous_topic = message.topic
            if message.stamp_ns > self._last_clock:
                self._publish(self._clock_pub, self._clock_type(clock=ns_to_stamp(message.stamp_ns)), node,
                              stall_timeout_s)
                self._last_clock = message.stamp_ns
            self._publish(self._publishers[message.topic], message.data, node, stall_timeout_s)
            self.published += 1
            if on_published is not None:
                on_published(self.published)
            if settle_after is not None and message.topic == settle_after:
                self.wait_taken(node, stall_timeout_s)
                self.wait_idle(node, stall_timeout_s)
            if progress is not None:
                progress(self.published, len(messages), message.stamp_ns - first_stamp, self.taken)
        self.spin_once(0.0)
        self.taken_at_end_of_play = self.taken

    def _publish(self, publisher, data, node: NodeProcess | None, stall_timeout_s: float) -> None:
        """Publish; a keep-all publisher whose history is full may time out: retry until the node makes room."""
        deadline = time.monotonic() + stall_timeout_s
        while True:
            try:
                publisher.publish(data)
                return
            except Exception as exc:  # rclpy's RCLError "failed to publish" (history full past max_blocking_time)
                if time.monotonic() > deadline:
                    raise ReplayError(f"cannot publish on {publisher.topic_name} for {stall_timeout_s:.0f} s: "
                                      f"{exc}") from None
                if node is not None:
                    node.check_alive()
                self.spin_once(0.01)

    def accounted(self, values: dict[str, str] | None = None) -> tuple[int, int]:
        """``(taken, lost)``: messages the node has taken (``~/input_count``, or ``values``' count when higher) and
        those its ``/diagnostics`` (``values``, default the latest) count as lost (every ``*_lost`` key)."""
        values = self.diagnostics if values is None else values
        taken, lost = self.taken, 0
        if values:
            taken = max(taken, _int(values.get("input_messages_taken")))
            lost = sum(_int(v) for k, v in values.items() if k.endswith("_lost"))
        return taken, lost

    def wait_accounted(self, node: NodeProcess | None, quiet_s: float = QUIET_S,
                       timeout_s: float = 3600.0) -> tuple[int, int]:
        """Until the node has taken or lost every message published, or done neither for ``quiet_s``.

        Without flow control the node may still be working through a backlog when the last message is out.
        Returns :meth:`accounted`; ``published - taken - lost`` of it is what the node never accounted for.
        """
        deadline = time.monotonic() + timeout_s
        last, last_change = None, time.monotonic()
        while True:
            values = self._fresh_diagnostics(node, deadline)
            now = self.accounted(values)
            if sum(now) >= self.published:
                return now
            if now != last:
                last, last_change = now, time.monotonic()
            elif time.monotonic() - last_change > quiet_s:
                return now

    def wait_taken(self, node: NodeProcess | None, timeout_s: float) -> None:
        """Until the node has taken every message published."""
        deadline = time.monotonic() + timeout_s
        while self.taken < self.published:
            if time.monotonic() > deadline:
                raise ReplayError(f"pgo_node took {self.taken} of {self.published} messages in {timeout_s:.0f} s")
            if node is not None:
                node.check_alive()
            self.spin_once(0.02)

    def _fresh_diagnostics(self, node: NodeProcess | None, deadline: float) -> dict[str, str]:
        self.diagnostics = None
        while self.diagnostics is None:
            if time.monotonic() > deadline:
                raise ReplayError("no /diagnostics from pgo_node")
            if node is not None:
                node.check_alive()
            self.spin_once(0.05)
        return self.diagnostics

    def wait_idle(self, node: NodeProcess | None, timeout_s: float, expected: int | None = None) -> dict[str, str]:
        """Until ``/diagnostics`` say: ``expected`` messages (default: every message sent) taken, idle, no loop
        closure pending.

        Pending loop closures (below ``loop_closures_per_optimization``) get one ``~/optimize``.
        Returns the last diagnostics' values.
        """
        deadline = time.monotonic() + timeout_s
        expected = self.published if expected is None else expected
        while True:
            values = self._fresh_diagnostics(node, deadline)
            if int(values.get("input_messages_taken", -1)) >= expected and values.get("idle") == "true":
                if int(values.get("loop_closures_pending", "0")) == 0:
                    return values
                self.call(self._optimize, max(deadline - time.monotonic(), 1.0))
            elif time.monotonic() > deadline:
                raise ReplayError(f"pgo_node not idle after {timeout_s:.0f} s")

    def call(self, client, timeout_s: float):
        """Call a ``std_srvs/Trigger`` service; returns the response (``ReplayError`` on timeout)."""
        future = client.call_async(self._trigger.Request())
        deadline = time.monotonic() + timeout_s
        while not future.done():
            if time.monotonic() > deadline:
                raise ReplayError(f"service {client.srv_name} did not answer within {timeout_s:.0f} s")
            self.spin_once(0.05)
        return future.result()

    def optimize(self, timeout_s: float = 300.0):
        return self.call(self._optimize, timeout_s)

    def save_graph(self, timeout_s: float = 60.0):
        return self.call(self._save_graph, timeout_s)

    def close(self) -> None:
        self._executor.remove_node(self.node)
        self._executor.shutdown()
        self.node.destroy_node()
        if self._own_context:
            self._rclpy.try_shutdown(context=self.context)


def _int(text) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):  # "" (not counted), None
        return 0


# =============================================================================== command
def _rate(text: str) -> float | None:
    """``--rate``'s value: a positive number, or ``max`` (``None``: as fast as the publishers go)."""
    if text.strip().lower() == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or max, got {text!r}") from None
    if not (rate > 0 and rate < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number or max, got {text!r}")
    return rate


def _positive(text: str) -> float:
    rate = _rate(text)
    if rate is None:
        raise argparse.ArgumentTypeError("expected a positive number (as fast as possible with flow control: --fast)")
    return rate


def playback(args: argparse.Namespace) -> Playback:
    """The :class:`Playback` of ``--rate`` / ``--paced`` / ``--fast`` (default: paced at real time)."""
    if args.fast:
        return Playback(None, flow_control=True)
    if args.rate is not _UNSET:
        return Playback(args.rate, flow_control=False)
    return Playback(1.0 if args.paced is None else args.paced, flow_control=True)


_UNSET = object()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="rosbag2 MCAP bag: a .mcap file or a bag directory with metadata.yaml")
    parser.add_argument("--params", help="node parameter file (default: config/pgo.yaml)")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=_rate, default=_UNSET, metavar="R|max",
                       help="publish like ros2 bag play, with no flow control: at R times real time, or as fast as "
                            "the publishers go (max); then wait for the node and report what it took, held, "
                            "rejected and lost")
    speed.add_argument("--paced", type=_positive, metavar="R",
                       help="R times real time, flow-controlled like --fast (the default, with R = 1)")
    speed.add_argument("--fast", action="store_true",
                       help="flow-controlled: as fast as the node takes the messages, the bag's order kept across "
                            "topics (never drops)")
    parser.add_argument("--mcap", help="write the node's MCAP log here (.mcap file or bag directory)")
    parser.add_argument("--rerun", help="write the node's Rerun recording here (.rrd) or stream to a viewer URL")
    parser.add_argument("--save-graph", metavar="DIR", help="call ~/save_graph at the end: graph.g2o, trajectory.tum")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="extra node parameter override (repeatable)")
    parser.add_argument("--window", type=int, default=100,
                        help="flow control: messages in flight at most (not yet taken by the node; default 100)")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the node at each phase")
    parser.add_argument("--node-log", help="write the node's log output to this file (default: stderr)")
    parser.add_argument("--settle", action="store_true",
                        help="flow control: after each loop closure wait until the node is idle: a deterministic "
                             "optimisation schedule (the result depends on the bag only)")
    parser.add_argument("--checkpoint", metavar="FILE", help="the node checkpoints its graph to FILE (checkpoint_path)")
    parser.add_argument("--resume-from", metavar="FILE",
                        help="start the node from this checkpoint and play only the rest of the bag")
    parser.add_argument("--odom-topic", default="/odom")
    parser.add_argument("--loop-closure-topic", default="/loop_closure")
    parser.add_argument("--ground-truth-topic", default="/ground_truth")


class _Progress:
    """One updating line on a terminal; a line every 10 s otherwise."""

    def __init__(self, stream=sys.stderr) -> None:
        self.stream = stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self._last = -float("inf")
        self._period = 0.25 if self.tty else 10.0

    def __call__(self, published: int, total: int, bag_ns: int, taken: int) -> None:
        now = time.monotonic()
        if now - self._last < self._period and published != total:
            return
        self._last = now
        line = (f"[replay] {published}/{total} messages ({100.0 * published / total:5.1f} %), "
                f"bag time {bag_ns * 1e-9:7.1f} s, node took {taken}")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        if self.tty and published == total:
            self.stream.write("\n")
        self.stream.flush()


def _parse_overrides(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, value = item.partition(":=")
        if not sep or not name:
            raise ReplayError(f"bad parameter override {item!r}: expected NAME:=VALUE")
        out[name] = value
    return out


def _ate(summary: dict, bag: BagContents) -> dict:
    from pgo_chordal.core.metrics import absolute_trajectory_error

    trajectory = summary.get("trajectory") or {}
    stamps = np.asarray(trajectory.get("stamps_ns", []), dtype=np.int64)
    if not bag.has_ground_truth or len(stamps) < 3:
        return {}
    inside, gt_R, gt_t = trajectory_at(stamps, bag.gt_stamps_ns, bag.gt_R, bag.gt_t)
    out = {"ate_keyframes": int(inside.sum()), "ate_alignment": "rigid (Umeyama, no scale)"}
    for key, name in (("odometry", "ate_position_m_odometry"), ("optimized", "ate_position_m_optimized")):
        poses = np.asarray(trajectory[key], dtype=float)[inside]
        ate = absolute_trajectory_error(se3.quat_to_rotmat(poses[:, 3:]), poses[:, :3], gt_R, gt_t, align=True)
        out[name] = ate.position_rmse_m
        out[name.replace("position_m", "rotation_rad")] = ate.rotation_rmse_rad
    return out


SUMMARY_LEFT_OUT = frozenset({"trajectory", "optimization_history", "latency_seconds", "parameters", "logs",
                               "last_optimization", "config", "node_wall_seconds", "tf_broadcast"})
"""Keys of the node's summary the replay's result does not copy (bulky, or reported otherwise)."""


def replay(args: argparse.Namespace) -> dict:
    """Run a replay (module docstring) and return the summary (the ``--json`` object)."""
    mode = playback(args)
    if args.settle and not mode.flow_control:
        raise ReplayError("--settle is flow control: use it with --fast or --paced, not --rate")
    bag = load_bag(args.bag, args.odom_topic, args.loop_closure_topic, args.ground_truth_topic)
    if not bag.messages:
        raise ReplayError(f"{args.bag}: nothing to play")
    params_file = Path(args.params) if args.params else default_params_file()
    if params_file is not None and not params_file.is_file():
        raise ReplayError(f"parameter file {params_file} does not exist")
    env = ros_environment()
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    backend = {(False, False): "none", (True, False): "mcap", (False, True): "rerun", (True, True): "both"}[
        (bool(args.mcap), bool(args.rerun))]
    with tempfile.TemporaryDirectory(prefix="pgo_replay_") as tmp:
        summary_path = Path(tmp) / "summary.json"
        overrides = {"use_sim_time": "true", "log_backend": backend, "summary_path": str(summary_path),
                     "diagnostics_period_s": "0.1"}
        if args.mcap:
            overrides["mcap_path"] = str(Path(args.mcap).resolve())
        if args.rerun:
            overrides["rerun_target"] = args.rerun if "://" in args.rerun else str(Path(args.rerun).resolve())
        if args.save_graph:
            overrides["output_directory"] = str(Path(args.save_graph).resolve())
        if args.checkpoint:
            overrides["checkpoint_path"] = str(Path(args.checkpoint).resolve())
        messages = bag.messages
        if args.resume_from:
            from pgo_chordal.io.checkpoint import read_checkpoint

            overrides["resume_from"] = str(Path(args.resume_from).resolve())
            messages = messages_after_checkpoint(messages, read_checkpoint(args.resume_from)[1], args.odom_topic,
                                                 args.loop_closure_topic)
        if bag.node_parameters:
            print(f"[replay] {args.bag} asks for node parameters "
                  + ", ".join(f"{k}:={v}" for k, v in bag.node_parameters.items()) + " (a -p of yours wins)",
                  file=sys.stderr, flush=True)
            overrides.update(bag.node_parameters)
        overrides.update(_parse_overrides(args.param))
        remaps = {"odom": args.odom_topic, "loop_closure": args.loop_closure_topic}
        node_log = open(args.node_log, "w") if args.node_log else None  # closed in the finally below
        node = client = None
        started = time.monotonic()
        try:
            node = NodeProcess(params_file, overrides, env, output=node_log, remaps=remaps)
            client = ReplayClient(bag.topics, window=args.window)
            client.wait_for_node(node, args.timeout)
            play_start = time.monotonic()
            if messages:
                client.play(messages, mode.rate, node, _Progress(), args.timeout,
                            settle_after=args.loop_closure_topic if args.settle else None,
                            flow_control=mode.flow_control)
            sent_seconds = time.monotonic() - play_start
            if mode.flow_control:
                client.wait_taken(node, args.timeout)
                taken, lost = client.published, 0
            else:  # the node may be working through a backlog, and may have lost some (its *_lost counters)
                taken, lost = client.wait_accounted(node, QUIET_S, args.timeout)
            play_seconds = time.monotonic() - play_start
            client.wait_idle(node, args.timeout, expected=taken)
            # the end of the bag is the end of the input: the keyframes still pending (seal_delay_s) and the held
            # loop closures join the graph, which is optimised once more
            response = client.optimize(args.timeout)
            if not response.success:
                _warn(f"the final ~/optimize: {response.message}")
            client.wait_idle(node, args.timeout, expected=taken)
            saved = None
            if args.save_graph:
                response = client.save_graph(args.timeout)
                if not response.success:
                    raise ReplayError(f"~/save_graph failed: {response.message}")
                saved = response.message
            published = client.published
        finally:
            if client is not None:
                client.close()
            status = node.stop(args.timeout) if node is not None else None
            if node_log is not None:
                node_log.close()
        if status != 0:
            raise ReplayError(f"pgo_node exited with status {status}")
        if not summary_path.is_file():
            raise ReplayError("pgo_node wrote no summary")
        summary = json.loads(summary_path.read_text())
    taken = summary.get("input_messages_taken", taken)
    lost = sum(v for k, v in summary.items() if k.endswith("_lost") and isinstance(v, int))
    result = {
        "bag": str(args.bag),
        "mode": mode.name,
        "flow_control": mode.flow_control,
        "messages_published": published,
        "input_messages_taken": taken,
        "messages_lost": lost,
        "messages_unaccounted": max(published - taken - lost, 0),
        "taken_at_end_of_play": client.taken_at_end_of_play,
        "replay_wall_seconds": time.monotonic() - started,
        "send_wall_seconds": sent_seconds,
        "play_wall_seconds": play_seconds,
        "ros_domain_id": int(env["ROS_DOMAIN_ID"]),
    }
    for key in ("keyframes", "edges", "odometry_received", "odometry_rejected", "odometry_rejected_by_reason",
                "loop_closures_received", "loop_closures_accepted", "loop_closures_rejected",
                "loop_closures_rejected_by_reason", "default_covariances_used", "all_zero_covariances",
                "optimizations", "optimizations_fatal", "optimization_seconds", "final_chi2", "last_iterations",
                "latency_ms_p50", "latency_ms_p95", "latency_ms_max"):
        result[key] = summary.get(key)
    # every other counter of the node's statistics (held, duplicate, discontinuities, lost, ...): whatever exists
    for key, value in summary.items():
        if key not in result and key not in SUMMARY_LEFT_OUT:
            result[key] = value
    result.update(_ate(summary, bag))
    result["logs"] = summary.get("logs", {})
    result["mcap_log_topics"] = _mcap_topics(result["logs"].get("mcap"))
    if saved is not None:
        result["saved_graph"] = {"directory": str(Path(args.save_graph).resolve()), "message": saved}
    return result


def _mcap_topics(path: str | None) -> dict[str, int]:
    """``topic -> messages`` of the node's MCAP log (its summary's statistics); empty without one."""
    if not path or not Path(path).is_file():
        return {}
    from msg_adapters.bag import inspect_bag  # lazily, as load_bag: msg_adapters imports rclpy

    try:
        channels = inspect_bag(path).channels
    except BagError:  # a log the node could not finish: its table row says so by its absence
        return {}
    counts: dict[str, int] = {}
    for channel in channels:
        counts[channel.topic] = counts.get(channel.topic, 0) + (channel.message_count or 0)
    return dict(sorted(counts.items()))


_INPUT_KEYS_SHOWN = ("received", "accepted", "rejected", "rejected_by_reason", "edges", "history_samples",
                     "history_dropped")


def _more_counters(result: dict, prefix: str) -> str:
    """``"held 3, duplicate 0, ..."``: every other integer counter named ``PREFIX_*`` (the back-end's as they come)."""
    items = []
    for key, value in result.items():
        if key.startswith(prefix) and isinstance(value, int) and not isinstance(value, bool):
            name = key[len(prefix):]
            if name not in _INPUT_KEYS_SHOWN:
                items.append(f"{name.replace('_', ' ')} {value}")
    return ", ".join(items)


def _table(result: dict) -> str:
    def ms(v):
        return "-" if v is None else f"{v:.1f} ms"

    seconds = result["optimization_seconds"] or []

    def reasons(key: str) -> str:
        text = ", ".join(f"{k} {v}" for k, v in (result.get(key) or {}).items())
        return f"; rejected: {text}" if text else ""

    def more(prefix: str) -> str:
        text = _more_counters(result, prefix)
        return f"; {text}" if text else ""

    unaccounted = result.get("messages_unaccounted") or 0
    rows = [
        ("bag", f"{result['bag']} ({result['messages_published']} messages, {result['mode']}, "
                f"{result['play_wall_seconds']:.1f} s played, {result['replay_wall_seconds']:.1f} s total)"),
        ("inputs taken", f"{result['input_messages_taken']} of {result['messages_published']} published, "
                         f"{result['messages_lost']} lost" + (f", {unaccounted} unaccounted" if unaccounted else "")),
        ("keyframes", f"{result['keyframes']} ({result['edges']} edges{more('edges_')})"),
        ("odometry messages", f"{result['odometry_received']} received, {result['odometry_rejected']} rejected"
                              + reasons("odometry_rejected_by_reason") + more("odometry_")),
        ("loop closures", f"{result['loop_closures_accepted']} of {result['loop_closures_received']} accepted"
                          + reasons("loop_closures_rejected_by_reason") + more("loop_closures_")),
        ("optimisations", f"{result['optimizations']}"
                          + (f", total {sum(seconds):.2f} s, mean {1e3 * np.mean(seconds):.1f} ms, "
                             f"max {1e3 * max(seconds):.1f} ms" if seconds else "")),
        ("final chi2", f"{result['final_chi2']:.6g}" if result["final_chi2"] is not None else "-"),
        ("latency p50 / p95", f"{ms(result['latency_ms_p50'])} / {ms(result['latency_ms_p95'])}"),
    ]
    if "ate_position_m_odometry" in result:
        rows.append(("ATE odometry -> optimised", f"{result['ate_position_m_odometry']:.3f} m -> "
                                                  f"{result['ate_position_m_optimized']:.3f} m "
                                                  f"({result['ate_keyframes']} keyframes)"))
    for name, location in result["logs"].items():
        rows.append((f"{name} log", location))
        if name == "mcap" and result.get("mcap_log_topics"):
            rows.append(("mcap log topics", ", ".join(f"{topic} ({count})"
                                                      for topic, count in result["mcap_log_topics"].items())))
    if "saved_graph" in result:
        rows.append(("saved graph", result["saved_graph"]["message"]))
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def run(args: argparse.Namespace) -> int:
    result = replay(args)
    if args.json:
        json.dump(result, sys.stdout)
        print()
    else:
        print(_table(result))
    return 0 if not result["optimizations_fatal"] else 3
