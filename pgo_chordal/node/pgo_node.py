"""``pgo_chordal`` node (executable ``pgo_node``): wires rclpy to the back-end (:mod:`pgo_chordal.backend`).

All the logic (keyframes, stamp matching, covariance models, optimisation jobs) is the back-end's;
messages are converted and validated by ``msg_adapters``; this module connects topics, services,
timers and a worker thread, and reaches the back-end through its facade only. A loop closure goes
subscription -> ``msg_adapters.loop_closure.parse_loop_closure`` ->
:meth:`PoseGraphBackend.add_loop_closure` (with its arrival time, for the latency) -> (worker)
:meth:`PoseGraphBackend.optimize_pending` -> the run's :class:`~pgo_chordal.backend.Snapshot`
published as ``~/path``; the back-end does its own locking. Topics, services, parameters and the
behaviour (threads, time, latency, crash safety) are documented once, in docs/ros_interface.md.

Four classes: :class:`PgoNode` (parameters, subscriptions, services, timers, checkpoints),
:class:`_Outputs` (the publishers, each message also logged), :class:`_Worker` (the optimiser
thread: runs what is due and publishes after it, publishes the path when new keyframes make it due,
answers ``~/optimize``, writes the checkpoints the executor snapshotted) and :class:`_Saver` (the
``~/save_graph`` thread). They share this module, the one that imports rclpy, which is why it is
longer than a module should be. A rejected message (any :class:`~pgo_chordal.core.errors.Reason`)
is counted per reason, warned about (rate-limited per reason) and changes nothing in the graph.

Nothing a front-end sends stops the executor: the inputs are reliable and keep-all (a burst waits in
the subscription's history instead of overwriting it; what a publisher drops before we had it, the
middleware reports and :meth:`PgoNode.statistics` counts as ``*_lost``), a backlog is taken in slices
(:data:`BACKLOG_SLICE_S`) without a wait-set round per message, and the services answer from their
threads: a service callback is a coroutine awaiting a :class:`_Request` that the worker or the saver
finish, so a flood of calls costs one run or one save for all waiting, never a blocked executor.
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMessage
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_policy_name_from_kind
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import UInt64
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters import outputs
from msg_adapters.bag import type_name_of
from msg_adapters.loop_closure import parse_loop_closure
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.path_cdr import PathWriter
from msg_adapters.stamps import stamp_to_ns
from pgo_chordal.backend import CurrentPose, PoseGraphBackend, Snapshot
from pgo_chordal.backend.bookkeeping import (
    CheckpointSchedule,
    InputCounters,
    LatencyTracker,
    PathSchedule,
    WarningLimiter,
    diagnostic_values,
    node_statistics,
    node_summary,
    record_text,
)
from pgo_chordal.core import accel
from pgo_chordal.core.errors import BagError, PgoError, Reason
from pgo_chordal.core.metrics import standard_chi2
from pgo_chordal.core.solver import keep_freed_memory
from pgo_chordal.io.checkpoint import read_checkpoint, write_checkpoint
from pgo_chordal.node.logs import NodeLogs
from pgo_chordal.node.params import (
    PARAMETERS,
    PARENT_PID_VARIABLE,
    NodeSettings,
    ParameterError,
    as_parameter_error,
    check_node_settings,
    settings_from_values,
    similar_parameters,
)

try:  # a ROS install's, or the interface package `make setup` builds into the venv (scripts/build_interfaces.sh)
    from tf2_msgs.msg import TFMessage
except ImportError:
    TFMessage = None
# /tf as tf2_ros.TransformBroadcaster publishes it (its QoS: reliable, volatile, keep-last 100): a plain publisher
# of tf2_msgs/TFMessage needs no tf2_ros, which has no wheel on the registry
_TF_QOS_DEPTH = 100

__all__ = ["NODE_NAME", "PgoNode", "main"]

NODE_NAME = "pgo_chordal"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
LOOP_CLOSURE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
OPTIMIZE_TIMEOUT_S = 300.0
SAVE_TIMEOUT_S = 300.0
BACKLOG_SLICE_S = 0.02
"""A backlog of one input is taken for at most this long [s] at a time, then the executor serves the rest."""
KEEP_ALL = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
"""The inputs' and the services' QoS: reliable, keep-all (docs/ros_interface.md, "Inputs, losses and services
under load").

Keep-last would let a burst overwrite what is queued, silently: Fast DDS reports no loss for it.
Keep-all never drops what the subscription holds; when it is full the writer keeps the rest (a
keep-all writer waits, a keep-last one drops its oldest, which Fast DDS reports as lost). The same for
the services: keep-last 10 (ROS's default) dropped all but about 10 of 20 simultaneous requests."""


class _Request:
    """A service request answered from another thread: ``await request`` in the service's coroutine.

    :meth:`finish` (any thread; the first answer counts) stores the answer and wakes the executor,
    which resumes the coroutine, which returns the response. Past ``timeout_s`` it answers itself.
    """

    def __init__(self, wake, timeout_s: float) -> None:
        self._wake, self._lock = wake, threading.Lock()
        self._deadline = time.monotonic() + timeout_s
        self._timeout_s = timeout_s
        self.answer: tuple[bool, str] | None = None

    def finish(self, success: bool, message: str) -> None:
        with self._lock:
            if self.answer is not None:
                return
            self.answer = (bool(success), str(message))
        self._wake()

    def __await__(self):
        while self.answer is None:
            if time.monotonic() > self._deadline:
                self.finish(False, f"no result within {self._timeout_s:.0f} s")
                break
            yield
        return self.answer


def _qos(depth: int, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=durability)


class _Outputs:
    """The node's publishers and what goes out on them, each message also logged (:class:`NodeLogs`)."""

    def __init__(self, node: Node, settings: NodeSettings, logs: NodeLogs) -> None:
        self._node, self._settings, self._logs = node, settings, logs
        self._newest_stamp_ns = 0
        self._path_cdr = PathWriter()
        self._path = node.create_publisher(PathMessage, "~/path", _qos(1, DurabilityPolicy.TRANSIENT_LOCAL))
        self._pose = node.create_publisher(PoseWithCovarianceStamped, "~/pose", _qos(10))
        self._map_to_odom = node.create_publisher(TransformStamped, "~/map_to_odom", _qos(10))
        self._markers = (node.create_publisher(MarkerArray, "~/graph_markers", _qos(10))
                         if settings.publish_markers else None)
        self._diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", _qos(10))
        # transient-local: a monitor that matches late (discovery under load takes seconds) still gets every run
        self._optimization = node.create_publisher(DiagnosticArray, "~/optimization",
                                                   _qos(100, DurabilityPolicy.TRANSIENT_LOCAL))
        self._input_count = node.create_publisher(UInt64, "~/input_count", _qos(10))
        self.tf = (node.create_publisher(TFMessage, "/tf", _qos(_TF_QOS_DEPTH))
                   if (TFMessage is not None and settings.publish_tf) else None)
        # the newest map -> odom (stamp, R, t) and what /tf last sent: the executor's timer and the worker both send
        self._tf_lock = threading.RLock()
        self._tf_latest: tuple[int, np.ndarray, np.ndarray] | None = None
        self._tf_sent: tuple[int, np.ndarray, np.ndarray] | None = None
        logs.register_topic(self._path.topic_name, "nav_msgs/msg/Path", durability="transient_local")

    def log_stamp(self, fallback_ns: int) -> int:
        """MCAP log time: the ROS clock (``/clock`` under ``use_sim_time``), else ``fallback_ns``, else the
        newest message stamp seen; 0 only before anything arrived."""
        now = self._node.get_clock().now().nanoseconds
        if now > 0:
            return now
        if fallback_ns > 0:
            self._newest_stamp_ns = max(self._newest_stamp_ns, fallback_ns)
            return fallback_ns
        return self._newest_stamp_ns

    def _publish(self, publisher, msg, stamp_ns: int) -> float:
        """Publish, then log; returns the monotonic time right after the publication.

        The message is serialised once, for the publisher and the MCAP log alike (a 2000-pose
        Path takes ~25 ms of rclpy's conversion each time).
        """
        if not self._logs.mcap_enabled:
            publisher.publish(msg)
            return time.monotonic()
        data = serialize_message(msg)
        publisher.publish(data)
        published = time.monotonic()
        log_stamp = self.log_stamp(stamp_ns)
        if log_stamp > 0:  # not the diagnostics of a node that has seen nothing yet (no time to log them at)
            self._logs.write_serialized(publisher.topic_name, type_name_of(msg), data, log_stamp)
        return published

    def current_pose(self, current: CurrentPose | None, *, send_tf: bool = False) -> None:
        """``~/pose`` and ``~/map_to_odom``; ``/tf`` when ``send_tf`` (after an optimisation) or when
        ``transform_publish_period_s`` is 0, else the timer's (:meth:`transform_due`) sends it."""
        if current is None:
            return
        stamp, s = current.stamp_ns, self._settings
        pose = outputs.pose_with_covariance_message(stamp, current.R, current.t, s.map_frame)
        transform = outputs.transform_stamped(stamp, current.map_R, current.map_t, s.map_frame, s.odom_frame)
        with self._tf_lock:  # the executor and the worker both publish: ~/pose and /tf go out in the same order
            self._publish(self._pose, pose, stamp)
            self._publish(self._map_to_odom, transform, stamp)
            self._tf_latest = (stamp, current.map_R, current.map_t)
            if send_tf or s.transform_publish_period_s == 0:
                self.transform_due(force=True)

    def transform_due(self, force: bool = False) -> None:
        """``/tf``: the newest map -> odom, stamped with its odometry stamp plus ``transform_timeout_s``.

        Not sent again while stamp and transform are the ones /tf last carried (unless ``force``): tf2's
        buffer drops a repeated stamp of a frame pair with a TF_REPEATED_DATA warning."""
        if self.tf is None:
            return
        with self._tf_lock:
            latest, sent = self._tf_latest, self._tf_sent
            if latest is None or (not force and sent is not None and sent[0] == latest[0]
                                  and np.array_equal(sent[1], latest[1]) and np.array_equal(sent[2], latest[2])):
                return
            self._tf_sent = latest
            stamp, map_R, map_t = latest
            s = self._settings
            tf_stamp = stamp + round(s.transform_timeout_s * 1e9)
            transform = outputs.transform_stamped(tf_stamp, map_R, map_t, s.map_frame, s.odom_frame)
            self._publish(self.tf, TFMessage(transforms=[transform]), stamp)

    def graph(self, snapshot: Snapshot) -> float:
        """Path, pose, map -> odom and markers of one snapshot; returns when the path went out."""
        stamps, R, t = snapshot.stamps, snapshot.rotations, snapshot.translations
        if len(stamps) == 0:
            return time.monotonic()
        s, stamp = self._settings, snapshot.last_stamp_ns
        # CDR straight from the arrays (~1 ms for 2000 poses instead of ~60 ms through message objects)
        path_data = self._path_cdr(stamps, R, t, s.map_frame)
        self._path.publish(path_data)
        path_published = time.monotonic()
        self._logs.write_serialized(self._path.topic_name, "nav_msgs/msg/Path", path_data, self.log_stamp(stamp))
        self.current_pose(snapshot.current, send_tf=True)
        if self._markers is not None:
            # CDR from the arrays as for the path: one Point object per keyframe and edge end held this thread
            # (and the GIL) for ~30 ms at 2000 keyframes
            marker_data = outputs.graph_markers_cdr(R, t, snapshot.edge_i, snapshot.edge_j, snapshot.edge_kinds,
                                                    s.map_frame, stamp, accepted=snapshot.edge_in_use)
            self._markers.publish(marker_data)
            self._logs.write_serialized(self._markers.topic_name, "visualization_msgs/msg/MarkerArray",
                                        marker_data, self.log_stamp(stamp))
        self._logs.log_keyframes(stamp, R, t)
        return path_published

    def diagnostics(self, stats: dict, stamp: int) -> None:
        """``/diagnostics``: the status and every key of :func:`~pgo_chordal.backend.bookkeeping.diagnostic_values`."""
        if stats["optimizations_fatal"]:
            level, state = 2, "an optimisation failed"
        elif stats["odometry_rejected"] or stats["loop_closures_rejected"]:
            level, state = 1, "messages rejected"
        else:
            level, state = 0, "ok"
        message = (f"{state}: {stats['keyframes']} keyframes, {stats['edges']} edges, "
                   f"{stats['loop_closures_accepted']}/{stats['loop_closures_received']} loop closures accepted, "
                   f"{stats['optimizations']} optimisations")
        msg = outputs.diagnostics_message(stamp, f"{NODE_NAME}: pose graph", level, message, diagnostic_values(stats),
                                          hardware_id=self._node.get_fully_qualified_name())
        self._publish(self._diagnostics, msg, stamp)

    def optimization(self, record, latencies: list[float], stamp: int) -> None:
        """``~/optimization``: one run's record and the latencies of its loop closures."""
        values = dict(record)
        values["rejected_edges"] = ",".join(str(k) for k in record["rejected_edges"])
        values["latency_ms"] = ",".join(f"{1e3 * x:.3f}" for x in latencies)
        msg = outputs.diagnostics_message(stamp, f"{NODE_NAME}: optimization", 0 if record["applied"] else 2,
                                          record_text(record), values,
                                          hardware_id=self._node.get_fully_qualified_name())
        self._publish(self._optimization, msg, stamp)

    def input_count(self, taken: int) -> None:
        self._input_count.publish(UInt64(data=taken))


class _Worker:
    """The optimiser thread: runs what the back-end has due and publishes after it, answers ``~/optimize``,
    publishes the path when new keyframes make it due, writes the checkpoints the executor snapshotted.

    ``_wake`` guards its state (requests, the path schedule, the pending checkpoint, busy) and wakes it.
    """

    def __init__(self, node: PgoNode, published: bool) -> None:
        self._node, self._backend, self._out = node, node.backend, node.outputs
        self._wake = threading.Condition()
        self._waiters: list[_Request] = []
        self._path = PathSchedule(node.settings.path_publish_period_s, self._backend.num_keyframes, published)
        self._checkpoint: tuple[dict, dict] | None = None
        self.checkpoints_superseded = 0  # snapshots replaced by a newer one before they were written
        self._busy = False
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="pgo_chordal optimiser", daemon=True)
        self._thread.start()

    def keyframes_sealed(self, count: int, wake: bool = False) -> None:
        """An input sealed ``count`` keyframes (the path is due); ``wake``: a run may be due too."""
        if count or wake:
            with self._wake:
                self._path.sealed(count)
                self._wake.notify()

    def optimize(self, request: _Request) -> None:
        """A forced run when the worker gets to it: ``request`` is finished once its path is published.

        Every request waiting when a run starts is answered by that run (they all asked for the current graph).
        """
        with self._wake:
            if self._stopping:
                request.finish(False, "the node is shutting down")
                return
            self._waiters.append(request)
            self._wake.notify()

    def write_checkpoint(self, snapshot: tuple[dict, dict]) -> None:
        with self._wake:
            if self._checkpoint is not None:  # a newer snapshot supersedes one not written yet
                self.checkpoints_superseded += 1
            self._checkpoint = snapshot
            self._wake.notify()

    def idle(self) -> bool:
        with self._wake:
            return not (self._busy or self._waiters or self._path.dirty)

    def stop(self) -> None:
        """Answer the requests waiting, let a running optimisation finish (a refinement step is interrupted:
        shutting down does not wait for it, the estimate stays the last applied run's), end the thread."""
        with self._wake:
            self._stopping = True
            waiters, self._waiters = self._waiters, []
            self._wake.notify_all()
        for waiter in waiters:
            waiter.finish(False, "the node is shutting down")
        self._backend.interrupt_refinement()
        self._thread.join()

    def _pending(self) -> bool:
        """Called with ``_wake`` held."""
        if (self._waiters or self._checkpoint is not None or self._backend.optimization_due()
                or self._backend.refinement_due()):
            return True
        return self._path.due(time.monotonic())

    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping and not self._pending():
                    self._wake.wait(self._path.wait_s(time.monotonic()))
                if self._stopping:
                    return
                waiters, self._waiters = self._waiters, []
                checkpoint, self._checkpoint = self._checkpoint, None
                self._busy = True
            try:
                if checkpoint is not None:
                    self._node.write_checkpoint(checkpoint)
                self._work_once(waiters)
            except Exception as exc:  # the worker must report, not die
                self._node.get_logger().error(f"optimisation worker: {type(exc).__name__}: {exc}")
                for waiter in waiters:
                    waiter.finish(False, f"worker error: {exc}")
            finally:
                with self._wake:
                    self._busy = False

    def _publish_graph(self, snapshot: Snapshot) -> float:
        with self._wake:  # keyframes sealed after the snapshot keep the path due
            self._path.published(len(snapshot.stamps), time.monotonic())
        return self._out.graph(snapshot)

    def _work_once(self, waiters: list[_Request]) -> None:
        if waiters:  # ~/optimize: the graph of everything taken, pending keyframes and held closures included
            sealed, outcomes = self._backend.complete_input()
            for outcome in outcomes:
                if not outcome.accepted:
                    self._node.get_logger().warning(f"held loop closure rejected at ~/optimize: {outcome.detail}")
            if sealed:
                self._node.get_logger().info(f"~/optimize: {sealed} pending keyframe(s) sealed")
        run = self._backend.optimize_pending(force=bool(waiters))  # None: nothing was due
        if run is None and not waiters:  # idle: the refinement after local runs, if it is due
            run = self._backend.optimize_pending(refinement=True)
            if run is None and self._backend.optimization_due():
                return  # a loop closure came (and interrupted the refinement): its run publishes the path
        if run is None:
            for waiter in waiters:
                waiter.finish(False, "nothing to optimise: the graph has fewer than two keyframes")
            with self._wake:
                publish = self._path.due(time.monotonic())
            if publish:
                self._publish_graph(self._backend.snapshot())
            return
        record, stamp = run.record, run.snapshot.last_stamp_ns
        path_published = self._publish_graph(run.snapshot)
        latencies = self._node.latency.published(list(run.arrivals), path_published)
        self._out.optimization(record, latencies, stamp)
        self._node.logs.log_optimization(
            stamp, record["sequence"], run.initial, run.optimized, *run.edges,
            {"chi2_before": record["initial_chi2"], "chi2_after": record["final_chi2"],
             "iterations": record["iterations"], "optimization_ms": 1e3 * record["seconds"],
             "loop_closures_gated": record["loop_closures_gated"],
             "loop_closures_rejected": record["loop_closures_rejected"],
             **({"latency_ms": 1e3 * max(latencies)} if latencies else {})})
        self._node.publish_diagnostics()
        text = record_text(record)
        if run.applied:
            self._node.get_logger().info(text)
        else:
            self._node.get_logger().warning(f"{text} (not applied: {record['message']})")
        if record.get("fallback"):
            self._node.get_logger().warning(f"optimisation {record['sequence']} [fallback]: {record['fallback']}")
        if record.get("isolation"):  # edges disabled (or bridges kept) after an unusable first attempt
            self._node.get_logger().warning(f"optimisation {record['sequence']} [isolated]: {record['isolation']}")
        for waiter in waiters:
            waiter.finish(run.applied, text)


class _Saver:
    """The ``~/save_graph`` thread: one save answers every request waiting when it starts.

    They all asked for the current state, so a flood of requests costs a few saves; the executor never
    waits for the disk, and one thread writes the files, so they are always written whole.
    """

    def __init__(self, node: PgoNode) -> None:
        self._node = node
        self._wake = threading.Condition()
        self._requests: list[_Request] = []
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="pgo_chordal save_graph", daemon=True)
        self._thread.start()

    def save(self, request: _Request) -> None:
        with self._wake:
            if self._stopping:
                request.finish(False, "the node is shutting down")
                return
            self._requests.append(request)
            self._wake.notify()

    def stop(self) -> None:
        """Answer the requests waiting, let a running save finish, end the thread."""
        with self._wake:
            self._stopping = True
            requests, self._requests = self._requests, []
            self._wake.notify_all()
        for request in requests:
            request.finish(False, "the node is shutting down")
        self._thread.join()

    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping and not self._requests:
                    self._wake.wait()
                if self._stopping:
                    return
                requests, self._requests = self._requests, []
            try:
                success, message = self._node.save_graph()
            except Exception as exc:  # the thread must answer, not die
                success, message = False, f"save failed: {type(exc).__name__}: {exc}"
            for request in requests:
                request.finish(success, message)


class PgoNode(Node):
    """The pose-graph back-end node (module docstring): parameters, topics, services, the worker."""

    def __init__(self, **kwargs) -> None:
        """Raises :class:`ParameterError` (a parameter that cannot work) or :class:`PgoError`; every parameter is
        checked before a file is opened, a thread started or a topic subscribed (``main`` prints one line and
        exits with 2)."""
        super().__init__(NODE_NAME, **kwargs)
        self.settings: NodeSettings = self._read_parameters()
        s = self.settings
        self.shutdown_requested = threading.Event()
        self._started = time.monotonic()
        self._counters = InputCounters()
        self._lost_lock = threading.Lock()
        self._lost = {name: 0 for name in ("odometry", "loop_closure")}
        self._lost_counted = {name: True for name in self._lost}
        self._incompatible = {name: 0 for name in self._lost}
        self._pending_pose: CurrentPose | None = None
        self._sealed_in_slice, self._placed_in_slice = 0, 0
        # the back-end starts a new odometry segment when the frames change (a front-end reset): it takes them
        # from this keyword, which older back-ends do not have (then frames are not passed)
        self._odometry_frames = "frame_id" in inspect.signature(PoseGraphBackend.add_odometry).parameters
        try:
            self.backend = self._start_backend()
        except PgoError as exc:
            raise ParameterError("resume_from", str(exc)) if s.resume_from else exc from None
        self._checkpoints = CheckpointSchedule(s.checkpoint_every_keyframes if s.checkpoint_path else 0,
                                               self.backend.num_keyframes)
        self._checkpoints_written = 0
        self._last_checkpoint_keyframes: int | None = None
        self.latency = LatencyTracker()
        self._warnings = WarningLimiter(s.warning_throttle_s)
        self.logs = self._open_logs()
        self.outputs = _Outputs(self, s, self.logs)

        self._odom_sub = self._subscribe(Odometry, "odom", "odometry", self._on_odometry)
        self._loop_sub = self._subscribe(PoseWithCovarianceStamped, "loop_closure", "loop_closure",
                                         self._on_loop_closure)
        for subscription, type_name in ((self._odom_sub, ODOMETRY_TYPE), (self._loop_sub, LOOP_CLOSURE_TYPE)):
            self.logs.register_topic(subscription.topic_name, type_name)
        # Answers come from the worker / saver threads; the guard condition wakes the executor to send them.
        # Reentrant: a service coroutine waiting for its answer holds its callback group, and the default group
        # (mutually exclusive) would then hold up the inputs, the timers and every other request.
        services = ReentrantCallbackGroup()
        self._wake_guard = self.create_guard_condition(lambda: None, callback_group=services)
        self._requests_open = 0
        self.create_service(Trigger, "~/optimize", self._on_optimize, qos_profile=KEEP_ALL, callback_group=services)
        self.create_service(Trigger, "~/save_graph", self._on_save_graph, qos_profile=KEEP_ALL,
                            callback_group=services)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics_guarded, clock=steady)
        if self.outputs.tf is not None and s.transform_publish_period_s > 0:
            self.create_timer(s.transform_publish_period_s, self._publish_transform_guarded, clock=steady)
        self.create_timer(s.input_count_period_s, lambda: self.outputs.input_count(self._counters.snapshot()["taken"]),
                          clock=steady)
        if self.logs.flush_check_period_s is not None:
            self.create_timer(self.logs.flush_check_period_s, self.logs.flush_if_due, clock=steady)
        # a resumed graph's path goes out (latched) before any new input
        self._worker = _Worker(self, published=not s.resume_from)
        self._saver = _Saver(self)
        self.get_logger().info(
            f"listening on {self._odom_sub.topic_name} and {self._loop_sub.topic_name}; "
            f"{s.backend.error_function} {s.backend.solver}, log_backend={s.log_backend}"
            # the numpy fallback is several times slower: say so where a user of the node looks
            + ("" if accel.ACTIVE == "compiled" else "; per-edge kernels: numpy fallback, several times slower "
               "(C extension not built or stale, or PGO_CHORDAL_KERNELS=numpy)")
            + ("" if self.outputs.tf is not None or not s.publish_tf else "; tf2_msgs not importable, no /tf"))

    # ================================================================ parameters
    def _read_parameters(self) -> NodeSettings:
        for spec in PARAMETERS:
            # float parameters take integers too ("-p epsilon:=1", "[1, 1, 1]" in YAML): a ROS type error
            # for a missing ".0" helps nobody; settings_from_values converts
            floating = isinstance(spec.default, float) or (
                isinstance(spec.default, list) and all(isinstance(x, float) for x in spec.default))
            descriptor = ParameterDescriptor(description=spec.text, read_only=True, dynamic_typing=floating,
                                             additional_constraints=", ".join(spec.choices))
            try:
                self.declare_parameter(spec.name, spec.default, descriptor)
            except ParameterException as exc:  # e.g. "-p checkpoint_every_keyframes:=2.5": not an integer
                raise ParameterError(spec.name, _rclpy_parameter_problem(exc, spec.name)) from None
        self._warn_undeclared_overrides()
        try:
            settings = settings_from_values(self._parameter_values())
        except ParameterError:
            raise
        except PgoError as exc:  # the settings' own checks name the parameter in their message
            raise as_parameter_error(exc) or exc from None
        check_node_settings(settings)
        return settings

    def _warn_undeclared_overrides(self) -> None:
        """A ``-p name:=value`` or parameter-file entry for a name this node does not declare does nothing:
        say so, by name (rclpy keeps every override it was given for this node in ``_parameter_overrides``)."""
        for name in sorted(getattr(self, "_parameter_overrides", {})):
            if self.has_parameter(name):
                continue
            close = similar_parameters(name)
            self.get_logger().warning(
                f"parameter {name} is not a parameter of {NODE_NAME}: its value is ignored"
                + (f" (did you mean {' or '.join(close)}?)" if close else ""))

    def _parameter_values(self) -> dict:
        return {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}

    def _open_logs(self) -> NodeLogs:
        """The logs of ``log_backend`` (their paths checked already); a sink that cannot open is a parameter error."""
        s = self.settings
        try:
            return NodeLogs(s, self.get_logger().warning)
        except Exception as exc:  # BagError, the Rerun SDK's own errors, OSError
            name = "mcap_path" if s.log_mcap and (not s.log_rerun or isinstance(exc, BagError)) else "rerun_target"
            raise ParameterError(name, f"cannot open the log: {type(exc).__name__}: {exc}") from None

    # ================================================================ checkpoints
    def _start_backend(self) -> PoseGraphBackend:
        """A fresh back-end, or the one of ``resume_from`` (raises :class:`PgoError` if unusable)."""
        s = self.settings
        if not s.resume_from:
            return PoseGraphBackend(s.backend)
        arrays, meta = read_checkpoint(s.resume_from)
        backend = PoseGraphBackend.from_checkpoint(arrays, meta, s.backend)
        self._counters.restore(meta.get("node", {}).get("inputs", {}))
        differences = backend.config_differences(meta)
        if differences:
            self.get_logger().warning(f"resuming {s.resume_from} with other settings than it was written with: "
                                      f"{', '.join(differences)} (the result differs from an uninterrupted run)")
        stats = backend.statistics()
        self.get_logger().info(f"resumed from {s.resume_from}: {stats['keyframes']} keyframes, {stats['edges']} edges, "
                               f"odometry up to {meta.get('last_odometry_stamp_ns')} ns, "
                               f"{stats['loop_closures_pending']} loop closures pending")
        return backend

    def checkpoint_state(self) -> tuple[dict, dict]:
        """The back-end's checkpoint plus the node's own section (input counts) in ``meta["node"]``."""
        arrays, meta = self.backend.checkpoint_state()
        meta["node"] = {"inputs": self._counters.snapshot(), "wall_time": time.time(),
                        "parameters": self._parameter_values()}
        return arrays, meta

    def _maybe_checkpoint(self) -> None:
        """After an input: snapshot now (executor thread, consistent with the inputs) and let the worker write it."""
        if self._checkpoints.due(self.backend.num_keyframes):
            self._worker.write_checkpoint(self.checkpoint_state())

    def write_checkpoint(self, snapshot: tuple[dict, dict]) -> None:
        arrays, meta = snapshot
        try:
            write_checkpoint(self.settings.checkpoint_path, arrays, meta)
        except (OSError, PgoError) as exc:  # a failed checkpoint is reported, the node goes on
            self.get_logger().error(f"checkpoint {self.settings.checkpoint_path} not written: {exc}")
            return
        self._checkpoints_written += 1
        self._last_checkpoint_keyframes = int(meta["keyframes_sealed"])

    # ================================================================ inputs
    def _subscribe(self, message_type, topic: str, name: str, callback):
        """A raw, reliable, keep-all subscription whose losses (as the middleware reports them) are counted."""
        events = SubscriptionEventCallbacks(message_lost=lambda info: self._on_lost(name, info),
                                            incompatible_qos=lambda info: self._on_incompatible_qos(name, info))
        try:
            return self.create_subscription(message_type, topic, callback, KEEP_ALL, raw=True,
                                            event_callbacks=events)
        except UnsupportedEventTypeError:  # an rmw without the message-lost event: losses cannot be counted
            self._lost_counted[name] = False
            self.get_logger().warning(f"the middleware does not report lost {name} messages: *_lost stays empty")
            return self.create_subscription(message_type, topic, callback, KEEP_ALL, raw=True)

    def _on_lost(self, name: str, info) -> None:
        """The middleware lost messages of ``name`` before we had them (Fast DDS: a keep-last publisher dropped
        them from its history before delivering them, or a best-effort one's sequence gap)."""
        try:
            change = int(info.total_count_change)
            with self._lost_lock:
                self._lost[name] += change
                total = self._lost[name]
            self._warn(name, "lost", f"{change} {name} messages lost before they reached the node ({total} so far; "
                                     "the publisher's history was outrun: publish reliable with keep-all or a deeper "
                                     "history)")
        except Exception as exc:  # an event callback must not take the executor down
            self.get_logger().error(f"lost-message event not counted: {type(exc).__name__}: {exc}")

    def _on_incompatible_qos(self, name: str, info) -> None:
        try:
            with self._lost_lock:
                self._incompatible[name] += int(info.total_count_change)
            policy = qos_policy_name_from_kind(info.last_policy_kind)
            self._warn(name, "incompatible_qos", f"a publisher on {name} offers QoS incompatible with the node's "
                                                 f"(policy {policy}): none of its messages is received")
        except Exception as exc:
            self.get_logger().error(f"incompatible-QoS event not handled: {type(exc).__name__}: {exc}")

    def _warn(self, name: str, reason: str, text: str) -> None:
        """A warning about input ``name``, rate-limited per ``(name, reason)``."""
        emit, suppressed = self._warnings.check((name, reason), time.monotonic())
        if emit:
            self.get_logger().warning(text + (f" ({suppressed} more suppressed)" if suppressed else ""))

    def _reject(self, name: str, reason: Reason, detail: str, counted: bool = False) -> None:
        """Count (unless the back-end did) and warn, rate-limited per reason."""
        if not counted:
            self._counters.count_rejected(name, reason)
        self._warn(name, reason, f"rejected {name} message [{reason}]: {detail}")

    def _outcome(self, name: str, outcome) -> bool:
        """Report a back-end :class:`~pgo_chordal.backend.inputs.Outcome`; whether the input was accepted.

        Rejected: counted by the back-end, warned about as ``rejected NAME message [reason]``. Taken but not
        simply used, by its reason (other than ``ok``) or its flags (``held`` until the odometry reaches a
        loop closure's stamps or tells a spike from a new segment, ``duplicate`` of one taken before):
        ``NAME message [what]: detail``. What the input decided about earlier ones or started (its
        ``notices``: a spike rejected, a new odometry segment, a held closure expired): ``[key] detail``.
        Every warning is rate-limited per reason, flag or key; all of them generically, as the back-end
        names them.
        """
        reason = outcome.reason
        value = getattr(reason, "value", reason)
        if not outcome.accepted and getattr(reason, "rejects", True):
            self._reject(name, reason, outcome.detail, counted=True)
        else:
            what = [] if value in (Reason.OK.value, Reason.COVARIANCE_ALL_ZERO.value) else [value]
            if dataclasses.is_dataclass(outcome):
                what += [f.name for f in dataclasses.fields(outcome)
                         if f.name != "accepted" and getattr(outcome, f.name) is True]
            for key in what:
                self._warn(name, key, f"{name} message [{key}]: {outcome.detail or key}")
        for notice in getattr(outcome, "notices", ()):
            key = getattr(notice, "key", "notice")
            self._warn("notice", key, f"[{key}] {getattr(notice, 'detail', notice)}")
        return bool(outcome.accepted)

    def _take_backlog(self, subscription, name: str, data: bytes, take) -> None:
        """``take(data)``, then the messages queued behind it for up to :data:`BACKLOG_SLICE_S`.

        rclpy's executor builds a wait set for every message it takes (about as long as processing an
        odometry message); taking a backlog in slices halves the cost of a burst and still lets timers,
        the other input and the services in between slices.
        """
        deadline = time.monotonic() + BACKLOG_SLICE_S
        while data is not None:
            self._counters.count_received(name)
            self._guarded(name, take, data)
            if time.monotonic() > deadline:
                break
            data = self._take_queued(subscription)

    @staticmethod
    def _take_queued(subscription) -> bytes | None:
        """The next message waiting in ``subscription`` (raw), as the executor takes it; ``None`` if none."""
        try:
            with subscription.handle:
                taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
        except Exception:  # destroyed at shutdown
            return None
        return None if taken is None else taken[0]

    def _guarded(self, name: str, take, *args) -> None:
        """Run an input handler; an unexpected exception is counted and logged, never raised into the executor."""
        try:
            take(*args)
        except Exception as exc:
            self._counters.count_rejected(name, Reason.INTERNAL_ERROR)
            self.get_logger().error(f"{name} message not processed: {type(exc).__name__}: {exc}\n"
                                    + traceback.format_exc())
        finally:
            self._counters.count_taken()
        try:
            self._maybe_checkpoint()
        except Exception as exc:
            self.get_logger().error(f"checkpoint snapshot failed: {type(exc).__name__}: {exc}")

    def _deserialized(self, name: str, data: bytes, message_type, topic: str, type_name: str):
        """The message, logged as received (at its stamp); ``None`` (rejected as malformed) if it is not one."""
        try:
            msg = deserialize_message(data, message_type)
        except Exception as exc:  # rclpy raises plain RuntimeError on bad CDR
            self.logs.write_serialized(topic, type_name, data, self.outputs.log_stamp(0))
            self._reject(name, Reason.MALFORMED, f"cannot deserialize: {exc}")
            return None
        self.logs.write_serialized(topic, type_name, data, self.outputs.log_stamp(stamp_to_ns(msg.header.stamp)))
        return msg

    def _on_odometry(self, data: bytes) -> None:
        """The executor's odometry message and its backlog; then the newest corrected pose goes out, once."""
        self._pending_pose, self._sealed_in_slice, self._placed_in_slice = None, 0, 0
        try:
            self._take_backlog(self._odom_sub, "odometry", data, self._take_odometry)
        finally:
            current, sealed, placed = self._pending_pose, self._sealed_in_slice, self._placed_in_slice
            self._pending_pose, self._sealed_in_slice, self._placed_in_slice = None, 0, 0
            try:
                self.outputs.current_pose(current)
                # wake: held loop closures placed by this odometry may make a run due
                self._worker.keyframes_sealed(sealed, wake=placed > 0)
            except Exception as exc:  # the inputs are taken; an output failing must not stop the executor
                self.get_logger().error(f"current pose not published: {type(exc).__name__}: {exc}")

    def _take_odometry(self, data: bytes) -> None:
        msg = self._deserialized("odometry", data, Odometry, self._odom_sub.topic_name, ODOMETRY_TYPE)
        if msg is None:
            return
        sample, result = odometry_to_pose(msg, self.settings.quaternion_tolerance)
        if sample is None:
            self._reject("odometry", result.reason, result.detail)
            return
        if result.reason is Reason.COVARIANCE_ALL_ZERO:
            self._counters.count_all_zero_covariance("odometry")
        frames = {"frame_id": f"{msg.header.frame_id}/{msg.child_frame_id}"} if self._odometry_frames else {}
        outcome = self.backend.add_odometry(sample.stamp_ns, sample.rotation, sample.translation,
                                            sample.covariance_standard, **frames)
        self._sealed_in_slice += outcome.keyframes_sealed
        self._placed_in_slice += int(getattr(outcome, "loop_closures_placed", 0) or 0)
        if self._outcome("odometry", outcome) and outcome.current is not None:
            self._pending_pose = outcome.current

    def _on_loop_closure(self, data: bytes) -> None:
        self._take_backlog(self._loop_sub, "loop_closure", data, self._take_loop_closure)

    def _take_loop_closure(self, data: bytes) -> None:
        arrival = time.monotonic()
        msg = self._deserialized("loop_closure", data, PoseWithCovarianceStamped, self._loop_sub.topic_name,
                                 LOOP_CLOSURE_TYPE)
        if msg is None:
            return
        s = self.settings
        closure, result = parse_loop_closure(msg, s.quaternion_tolerance, require_definite=True,
                                             expected_base_frame=s.base_frame if s.check_loop_closure_base_frame
                                             else None)
        if closure is None:
            self._reject("loop_closure", result.reason, result.detail)
            return
        if result.reason is Reason.COVARIANCE_ALL_ZERO:
            self._counters.count_all_zero_covariance("loop_closure")
        outcome = self.backend.add_loop_closure(closure.stamp_i_ns, closure.stamp_j_ns, closure.rotation,
                                                closure.translation, closure.covariance_standard, arrival=arrival)
        self._outcome("loop_closure", outcome)
        # wake even when not accepted: a held closure may have released others, and a run may be due
        self._worker.keyframes_sealed(outcome.keyframes_sealed, wake=True)

    # ================================================================ services
    def _wake_executor(self) -> None:
        """From any thread: an answer is ready (the executor resumes the service coroutines)."""
        try:
            self._wake_guard.trigger()
        except Exception:  # destroyed at shutdown: nothing is waiting any more
            pass

    async def _answer(self, start, timeout_s: float, response: Trigger.Response) -> Trigger.Response:
        """Hand a :class:`_Request` to ``start`` (a thread's queue) and answer once it is finished."""
        request = _Request(self._wake_executor, timeout_s)
        self._requests_open += 1
        try:
            start(request)
            response.success, response.message = await request
        finally:
            self._requests_open -= 1
        return response

    async def _on_optimize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        return await self._answer(self._worker.optimize, OPTIMIZE_TIMEOUT_S, response)

    async def _on_save_graph(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        return await self._answer(self._saver.save, SAVE_TIMEOUT_S, response)

    def save_graph(self) -> tuple[bool, str]:
        """Write ``output_directory/graph.g2o`` and ``trajectory.tum`` of the current state (the saver thread)."""
        directory = Path(self.settings.output_directory)
        try:
            saved = self.backend.save(directory)  # the g2o file and the TUM trajectory of the same state
        except Exception as exc:  # OSError, PgoError, anything: an answer, not a dead thread
            return False, f"cannot save the graph in {directory}: {exc}"
        self.get_logger().info(str(saved))
        return True, str(saved)

    @property
    def requests_open(self) -> int:
        """Service requests not answered yet."""
        return self._requests_open

    # ================================================================ statistics
    def statistics(self) -> dict:
        """Merged node + back-end statistics (:func:`~pgo_chordal.backend.bookkeeping.node_statistics`)."""
        # inputs first: a message counted as taken has already marked its work (path due, run due),
        # so "taken == sent and idle" read in this order means everything sent is processed and published
        inputs = self._counters.snapshot()
        backend_stats = self.backend.statistics()
        idle = (self._worker.idle() and not backend_stats["optimization_running"]
                and not self.backend.optimization_due() and not self.backend.refinement_due())
        stats = node_statistics(backend_stats, inputs, self.latency.summary(), idle)
        stats["checkpoints_written"] = self._checkpoints_written
        stats["checkpoints_superseded"] = self._worker.checkpoints_superseded
        stats["last_checkpoint_keyframes"] = self._last_checkpoint_keyframes
        with self._lost_lock:  # this process's, like input_messages_taken; None: the middleware cannot say
            for name, prefix in (("odometry", "odometry"), ("loop_closure", "loop_closures")):
                stats[f"{prefix}_lost"] = self._lost[name] if self._lost_counted[name] else None
                stats[f"{prefix}_incompatible_publishers"] = self._incompatible[name]
        return stats

    def publish_diagnostics(self) -> None:
        current = self.backend.current_pose()
        self.outputs.diagnostics(self.statistics(), 0 if current is None else current.stamp_ns)

    def _publish_transform_guarded(self) -> None:
        try:
            self.outputs.transform_due()
        except Exception as exc:  # a timer callback must not take the executor down
            self.get_logger().error(f"/tf not published: {type(exc).__name__}: {exc}")

    def _publish_diagnostics_guarded(self) -> None:
        try:
            self.publish_diagnostics()
        except Exception as exc:  # a timer callback must not take the executor down
            self.get_logger().error(f"diagnostics not published: {type(exc).__name__}: {exc}")

    # ================================================================ shutdown
    def summary(self) -> dict:
        """Final statistics, latencies, optimisation history and trajectories (the ``summary_path`` JSON)."""
        stats = self.statistics()
        graph = self.backend.graph_copy()
        return node_summary(
            stats, standard_chi2(graph) if graph.num_edges else 0.0, self.latency.summary()["latency_seconds"],
            self.backend.optimization_history(), self.backend.snapshot(), parameters=self._parameter_values(),
            logs=self.logs.files(), tf_broadcast=self.outputs.tf is not None,
            node_wall_seconds=time.monotonic() - self._started)

    def stop_threads(self) -> None:
        """Stop the worker (a running optimisation finishes) and the saver; the requests waiting are answered."""
        self._worker.stop()
        self._saver.stop()
        self.backend.close()

    def close(self) -> None:
        """Stop the threads (:meth:`stop_threads`), write the final checkpoint and summary, close the logs."""
        self.stop_threads()
        if self.settings.checkpoint_path:  # the final state, superseding any snapshot not written yet
            self.write_checkpoint(self.checkpoint_state())
        try:
            self.publish_diagnostics()
        except Exception as exc:  # the context may already be shut down
            self.get_logger().warning(f"final diagnostics not published: {exc}")
        if self.settings.summary_path:
            path = Path(self.settings.summary_path)
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                partial = path.with_name(path.name + ".partial")
                partial.write_text(json.dumps(self.summary(), indent=1))
                os.replace(partial, path)  # a reader never sees half a file
            except OSError as exc:
                self.get_logger().error(f"cannot write the summary {path}: {exc}")
        self.logs.close()


def _rclpy_parameter_problem(exc: Exception, name: str) -> str:
    """rclpy's words for a parameter it refused, without its repetition of the name at the end."""
    text = str(exc).strip().removesuffix(f": {name}")
    return text[0].lower() + text[1:] if text else type(exc).__name__


def _start(args: list[str] | None) -> PgoNode | int:
    """rclpy and the node, or the exit status after one line on stderr: 2 for bad arguments or parameters."""
    try:
        rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rcl's parser: "-p name:=[1, 2" and the like
        print(f"pgo_node: invalid arguments: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    try:
        return PgoNode()
    except ParameterError as exc:
        message = f"pgo_node: {exc}"
    except PgoError as exc:
        message = f"pgo_node: cannot start: {exc}"
    except Exception as exc:  # whatever a library raised: one line, no traceback
        message = f"pgo_node: cannot start: {type(exc).__name__}: {exc}"
    print(" ".join(message.split()), file=sys.stderr)
    rclpy.try_shutdown()
    return 2


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT / SIGTERM, then shut down cleanly (worker, summary, logs).

    Exit status 0; 2 with one line ``pgo_node: invalid parameter NAME: reason`` (or ``pgo_node: cannot start:
    ...``) when it cannot start. A callback that raises is logged (rate-limited) and the executor goes on.
    """
    # the handlers first: a SIGINT while the node starts (it logs "listening on" from its constructor) must
    # end it cleanly, not as a KeyboardInterrupt wherever the start happens to be
    stop = threading.Event()

    def request_shutdown(signum, frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, request_shutdown)
    signal.signal(signal.SIGTERM, request_shutdown)
    node = _start(args)
    if isinstance(node, int):
        return node
    node.shutdown_requested = stop
    keep_freed_memory()  # a long-lived process re-optimising the same sizes: keep the freed blocks
    parent = os.environ.get(PARENT_PID_VARIABLE, "")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    errors = WarningLimiter(5.0)
    try:
        while not node.shutdown_requested.is_set() and rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.1)
            except (ExternalShutdownException, KeyboardInterrupt):
                break
            except Exception as exc:  # a callback (or sending an answer to a client that left) raised
                emit, suppressed = errors.check(type(exc).__name__, time.monotonic())
                if emit:
                    node.get_logger().error(f"executor: {type(exc).__name__}: {exc}"
                                            + (f" ({suppressed} more suppressed)" if suppressed else ""))
            if parent and os.getppid() != int(parent):  # the replay that started us is gone
                node.get_logger().warning(f"parent process {parent} exited")
                node.shutdown_requested.set()
    finally:
        node.get_logger().info("shutting down")
        node.stop_threads()  # the requests still waiting get their answer ("shutting down") ...
        deadline = time.monotonic() + 1.0
        while node.requests_open and time.monotonic() < deadline and rclpy.ok():
            try:  # ... sent here
                executor.spin_once(timeout_sec=0.05)
            except Exception:
                break
        node.close()
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
