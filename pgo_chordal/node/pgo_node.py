"""``pgo_chordal`` node (executable ``pgo_node``): wires rclpy to the back-end (:mod:`pgo_chordal.backend`).

All the logic (keyframes, stamp matching, covariance models, optimisation jobs with
carry-over and coalescing) is the back-end's; messages are converted and validated by
``msg_adapters``; this module only connects topics, services, timers and a worker thread.
It reaches the back-end through its facade only: a loop closure goes subscription ->
``msg_adapters.loop_closure.parse_loop_closure`` -> :meth:`PoseGraphBackend.add_loop_closure`
(with its arrival time) -> (worker) :meth:`PoseGraphBackend.optimize_pending` -> the run's
:class:`~pgo_chordal.backend.Snapshot` published as ``~/path``; the back-end does its own locking.

Interface: topics, services and parameters are documented once, in docs/ros_interface.md (the
parameters' names, defaults and descriptions come from :mod:`pgo_chordal.node.params`).

Threads. The executor thread runs the callbacks: it validates a message, feeds the
back-end and publishes the corrected current pose the odometry input returned. A worker
thread runs the optimisations (``optimize_pending``: loop closures arriving meanwhile are
coalesced into the next run, keyframes sealed meanwhile carried over by odometry) and
publishes the path, markers and diagnostics. The path is due again whenever the back-end
has sealed more keyframes than the last published path held. Timers use the steady clock, and every stamp
the node writes comes from the messages, so ``use_sim_time`` only changes the ROS clock
(the MCAP log times).

Crash safety. With ``checkpoint_path`` set, right after the input that brings the graph to
the next multiple of ``checkpoint_every_keyframes`` keyframes the executor snapshots the
whole state (:meth:`PgoNode.checkpoint_state`: the back-end's plus the node's input counts)
and the worker writes it atomically (:mod:`pgo_chordal.io.checkpoint`); at shutdown the final
state is written too. ``resume_from`` starts the node from such a file. The MCAP log is made a
complete file at least twice per ``mcap_flush_interval_s`` (:mod:`pgo_chordal.node.logs`).

A rejected message (any :class:`~pgo_chordal.core.errors.Reason`: of its validation in
``msg_adapters``, or of the back-end such as ``unmatched_stamp_i``) is counted per reason,
warned about (rate-limited per reason, :class:`~pgo_chordal.backend.bookkeeping.WarningLimiter`)
and changes nothing in the graph. An all-zero covariance is accepted: the configured default is used and counted.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMessage
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import UInt64
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters import outputs
from msg_adapters.bag import type_name_of
from msg_adapters.loop_closure import parse_loop_closure
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.path_cdr import path_cdr
from msg_adapters.stamps import stamp_to_ns
from pgo_chordal.backend import CurrentPose, PoseGraphBackend, Snapshot
from pgo_chordal.backend.bookkeeping import (
    InputCounters,
    LatencyTracker,
    WarningLimiter,
    diagnostic_values,
    node_statistics,
)
from pgo_chordal.core import accel, se3
from pgo_chordal.core.errors import PgoError, Reason
from pgo_chordal.core.metrics import standard_chi2
from pgo_chordal.core.solver import keep_freed_memory
from pgo_chordal.io.checkpoint import read_checkpoint, write_checkpoint
from pgo_chordal.node.logs import NodeLogs
from pgo_chordal.node.params import PARAMETERS, PARENT_PID_VARIABLE, NodeSettings, settings_from_values

try:  # not in the pip venv (no tf2 wheels): ~/map_to_odom is always published, /tf only with tf2_ros
    import tf2_ros
    from tf2_msgs.msg import TFMessage
except ImportError:
    tf2_ros = None

__all__ = ["NODE_NAME", "PgoNode", "main"]

NODE_NAME = "pgo_chordal"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
LOOP_CLOSURE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
OPTIMIZE_TIMEOUT_S = 300.0


class _Waiter:
    """A ``~/optimize`` request waiting for the worker."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.success = False
        self.message = ""

    def finish(self, success: bool, message: str) -> None:
        self.success, self.message = success, message
        self.event.set()


def _qos(depth: int, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=durability)


def _record_text(record: dict) -> str:
    return (f"optimisation {record['sequence']}: {record['status']}, {record['iterations']} iterations, "
            f"chi2 {record['initial_chi2']:.6g} -> {record['final_chi2']:.6g}, {1e3 * record['seconds']:.1f} ms, "
            f"{record['keyframes']} keyframes, {record['edges']} edges"
            + (f", {record['loop_closures_rejected']} of {record['loop_closures_gated']} new loop closures "
               f"rejected as inconsistent" if record.get("loop_closures_rejected") else ""))


class PgoNode(Node):
    """The pose-graph back-end node (module docstring): parameters, topics, services, worker thread."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.settings: NodeSettings = self._read_parameters()
        s = self.settings
        self.shutdown_requested = threading.Event()
        self._started = time.monotonic()
        self._counters = InputCounters()
        self.backend = self._start_backend()
        self._checkpoint_every = s.checkpoint_every_keyframes if s.checkpoint_path else 0
        self._checkpoint_next = self._next_checkpoint_at(self.backend.num_keyframes)
        self._checkpoint_pending: tuple[dict, dict] | None = None
        self._checkpoints_written = 0
        self._last_checkpoint_keyframes: int | None = None
        self._latency = LatencyTracker()
        self._warnings = WarningLimiter(s.warning_throttle_s)
        # _wake guards the worker's state (waiters, keyframe counts, busy) and wakes it. The path is due when
        # the back-end has sealed more keyframes (as its inputs reported) than the last published path held.
        self._wake = threading.Condition()
        self._waiters: list[_Waiter] = []
        self._keyframes_sealed = self.backend.num_keyframes
        self._keyframes_published = -1 if s.resume_from else self._keyframes_sealed  # resumed: publish it first
        self._path_due_at = 0.0
        self._busy = False
        self._stopping = False
        self._newest_stamp_ns = 0
        self._logs = NodeLogs(s, self.get_logger().warning)

        inputs = _qos(s.qos_depth)
        self._odom_sub = self.create_subscription(Odometry, "odom", self._on_odometry, inputs, raw=True)
        self._loop_sub = self.create_subscription(PoseWithCovarianceStamped, "loop_closure", self._on_loop_closure,
                                                  inputs, raw=True)
        self._path_pub = self.create_publisher(PathMessage, "~/path", _qos(1, DurabilityPolicy.TRANSIENT_LOCAL))
        self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, "~/pose", _qos(10))
        self._map_to_odom_pub = self.create_publisher(TransformStamped, "~/map_to_odom", _qos(10))
        self._markers_pub = (self.create_publisher(MarkerArray, "~/graph_markers", _qos(10))
                             if s.publish_markers else None)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", _qos(10))
        self._optimization_pub = self.create_publisher(DiagnosticArray, "~/optimization", _qos(100))
        self._input_count_pub = self.create_publisher(UInt64, "~/input_count", _qos(10))
        self._tf = tf2_ros.TransformBroadcaster(self) if (tf2_ros is not None and s.publish_tf) else None
        self._logs.register_topic(self._path_pub.topic_name, "nav_msgs/msg/Path", durability="transient_local")
        for subscription, type_name in ((self._odom_sub, ODOMETRY_TYPE), (self._loop_sub, LOOP_CLOSURE_TYPE)):
            self._logs.register_topic(subscription.topic_name, type_name)
        self.create_service(Trigger, "~/optimize", self._on_optimize)
        self.create_service(Trigger, "~/save_graph", self._on_save_graph)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics_guarded, clock=steady)
        self.create_timer(s.input_count_period_s, self._publish_input_count, clock=steady)
        if self._logs.flush_check_period_s is not None:
            self.create_timer(self._logs.flush_check_period_s, self._logs.flush_if_due, clock=steady)

        self._worker = threading.Thread(target=self._worker_loop, name="pgo_chordal optimiser", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"listening on {self._odom_sub.topic_name} and {self._loop_sub.topic_name}; "
            f"{s.backend.error_function} {s.backend.solver}, log_backend={s.log_backend}"
            # the numpy fallback is several times slower: say so where a user of the node looks
            + ("" if accel.ACTIVE == "compiled" else "; per-edge kernels: numpy fallback, several times slower "
               "(C extension not built or stale, or PGO_CHORDAL_KERNELS=numpy)")
            + ("" if self._tf is not None or not s.publish_tf else "; tf2_ros not importable, no /tf broadcast"))

    # ================================================================ parameters
    def _read_parameters(self) -> NodeSettings:
        for spec in PARAMETERS:
            # float parameters take integers too ("-p epsilon:=1", "[1, 1, 1]" in YAML): a ROS type error
            # for a missing ".0" helps nobody; settings_from_values converts
            floating = isinstance(spec.default, float) or (
                isinstance(spec.default, list) and all(isinstance(x, float) for x in spec.default))
            descriptor = ParameterDescriptor(description=spec.text, read_only=True, dynamic_typing=floating,
                                             additional_constraints=", ".join(spec.choices))
            self.declare_parameter(spec.name, spec.default, descriptor)
        values = {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}
        return settings_from_values(values)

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

    def _next_checkpoint_at(self, keyframes: int) -> int | None:
        every = self._checkpoint_every
        return None if not every else (keyframes // every + 1) * every

    def checkpoint_state(self) -> tuple[dict, dict]:
        """The back-end's checkpoint plus the node's own section (input counts) in ``meta["node"]``."""
        arrays, meta = self.backend.checkpoint_state()
        meta["node"] = {"inputs": self._counters.snapshot(), "wall_time": time.time(),
                        "parameters": {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}}
        return arrays, meta

    def _maybe_checkpoint(self) -> None:
        """After an input: snapshot now (executor thread, consistent with the inputs) and let the worker write it."""
        if self._checkpoint_next is None or self.backend.num_keyframes < self._checkpoint_next:
            return
        self._checkpoint_next = self._next_checkpoint_at(self.backend.num_keyframes)
        snapshot = self.checkpoint_state()
        with self._wake:
            self._checkpoint_pending = snapshot  # a newer snapshot supersedes one not written yet
            self._wake.notify()

    def _write_checkpoint(self, snapshot: tuple[dict, dict]) -> None:
        arrays, meta = snapshot
        try:
            write_checkpoint(self.settings.checkpoint_path, arrays, meta)
        except (OSError, PgoError) as exc:  # a failed checkpoint is reported, the node goes on
            self.get_logger().error(f"checkpoint {self.settings.checkpoint_path} not written: {exc}")
            return
        self._checkpoints_written += 1
        self._last_checkpoint_keyframes = int(meta["keyframes_sealed"])

    # ================================================================ inputs
    def _log_stamp(self, fallback_ns: int) -> int:
        """MCAP log time: the ROS clock (``/clock`` under ``use_sim_time``), else ``fallback_ns``, else the
        newest message stamp seen; 0 only before anything arrived."""
        now = self.get_clock().now().nanoseconds
        if now > 0:
            return now
        if fallback_ns > 0:
            self._newest_stamp_ns = max(self._newest_stamp_ns, fallback_ns)
            return fallback_ns
        return self._newest_stamp_ns

    def _reject(self, name: str, reason: Reason, detail: str, counted: bool = False) -> None:
        """Count (unless the back-end did) and warn, rate-limited per reason."""
        if not counted:
            self._counters.count_rejected(name, reason)
        emit, suppressed = self._warnings.check((name, reason), time.monotonic())
        if emit:
            more = f" ({suppressed} more suppressed)" if suppressed else ""
            self.get_logger().warning(f"rejected {name} message [{reason}]: {detail}{more}")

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

    def _on_odometry(self, data: bytes) -> None:
        self._counters.count_received("odometry")
        self._guarded("odometry", self._take_odometry, data)

    def _take_odometry(self, data: bytes) -> None:
        try:
            msg = deserialize_message(data, Odometry)
        except Exception as exc:  # rclpy raises plain RuntimeError on bad CDR
            self._logs.write_serialized(self._odom_sub.topic_name, ODOMETRY_TYPE, data, self._log_stamp(0))
            self._reject("odometry", Reason.MALFORMED, f"cannot deserialize: {exc}")
            return
        self._logs.write_serialized(self._odom_sub.topic_name, ODOMETRY_TYPE, data,
                                    self._log_stamp(stamp_to_ns(msg.header.stamp)))
        sample, result = odometry_to_pose(msg, self.settings.quaternion_tolerance)
        if sample is None:
            self._reject("odometry", result.reason, result.detail)
            return
        if result.reason is Reason.COVARIANCE_ALL_ZERO:
            self._counters.count_all_zero_covariance("odometry")
        outcome = self.backend.add_odometry(sample.stamp_ns, sample.rotation, sample.translation,
                                            sample.covariance_standard)
        if not outcome.accepted:
            self._reject("odometry", outcome.reason, outcome.detail, counted=True)
            return
        self._publish_current_pose(outcome.current)
        self._keyframes_were_sealed(outcome.keyframes_sealed)

    def _on_loop_closure(self, data: bytes) -> None:
        arrival = time.monotonic()
        self._counters.count_received("loop_closure")
        self._guarded("loop_closure", self._take_loop_closure, data, arrival)

    def _take_loop_closure(self, data: bytes, arrival: float) -> None:
        topic = self._loop_sub.topic_name
        try:
            msg = deserialize_message(data, PoseWithCovarianceStamped)
        except Exception as exc:
            self._logs.write_serialized(topic, LOOP_CLOSURE_TYPE, data, self._log_stamp(0))
            self._reject("loop_closure", Reason.MALFORMED, f"cannot deserialize: {exc}")
            return
        self._logs.write_serialized(topic, LOOP_CLOSURE_TYPE, data, self._log_stamp(stamp_to_ns(msg.header.stamp)))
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
        if not outcome.accepted:
            self._reject("loop_closure", outcome.reason, outcome.detail, counted=True)
            return
        self._keyframes_were_sealed(outcome.keyframes_sealed, wake=True)  # wake: a run may be due

    def _keyframes_were_sealed(self, count: int, wake: bool = False) -> None:
        """An input sealed ``count`` keyframes: the path is due (once ``path_publish_period_s`` has passed)."""
        if count or wake:
            with self._wake:
                self._keyframes_sealed += count
                self._wake.notify()

    def _path_due(self) -> bool:
        """Called with ``_wake`` held."""
        return self._keyframes_sealed > self._keyframes_published and time.monotonic() >= self._path_due_at

    # ================================================================ services
    def _on_optimize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        waiter = _Waiter()
        with self._wake:
            if self._stopping:
                waiter.finish(False, "the node is shutting down")
            self._waiters.append(waiter)
            self._wake.notify()
        deadline = time.monotonic() + OPTIMIZE_TIMEOUT_S
        while not waiter.event.wait(0.1):
            if self.shutdown_requested.is_set() or time.monotonic() > deadline:
                waiter.finish(False, "no result: the node is shutting down or the optimisation timed out")
        response.success, response.message = waiter.success, waiter.message
        return response

    def _on_save_graph(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        directory = Path(self.settings.output_directory)
        try:
            saved = self.backend.save(directory)  # the g2o file and the TUM trajectory of the same state
        except Exception as exc:  # OSError, PgoError, anything: an answer, not a dead executor
            response.success, response.message = False, f"cannot save the graph in {directory}: {exc}"
            return response
        response.success, response.message = True, str(saved)
        self.get_logger().info(response.message)
        return response

    # ================================================================ worker
    def _work_pending(self) -> bool:
        """Called with ``_wake`` held."""
        if self._waiters or self._checkpoint_pending is not None or self.backend.optimization_due():
            return True
        return self._path_due()

    def _worker_loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping and not self._work_pending():
                    dirty = self._keyframes_sealed > self._keyframes_published
                    timeout = max(self._path_due_at - time.monotonic(), 0.001) if dirty else 0.5
                    self._wake.wait(timeout)
                if self._stopping:
                    return
                waiters, self._waiters = self._waiters, []
                checkpoint, self._checkpoint_pending = self._checkpoint_pending, None
                self._busy = True
            try:
                if checkpoint is not None:
                    self._write_checkpoint(checkpoint)
                self._work_once(waiters)
            except Exception as exc:  # the worker must report, not die
                self.get_logger().error(f"optimisation worker: {type(exc).__name__}: {exc}")
                for waiter in waiters:
                    waiter.finish(False, f"worker error: {exc}")
            finally:
                with self._wake:
                    self._busy = False

    def _work_once(self, waiters: list[_Waiter]) -> None:
        run = None
        if waiters or self.backend.optimization_due():
            run = self.backend.optimize_pending(force=bool(waiters))
        if run is None:
            for waiter in waiters:
                waiter.finish(False, "nothing to optimise: the graph has fewer than two keyframes")
            with self._wake:
                publish = self._path_due()
            if publish:
                self._publish_graph_outputs(self.backend.snapshot())
            return
        record, stamp = run.record, run.snapshot.last_stamp_ns
        path_published = self._publish_graph_outputs(run.snapshot)
        latencies = self._latency.published(list(run.arrivals), path_published)
        self._publish_optimization(record, latencies, stamp)
        self._logs.log_optimization(
            stamp, record["sequence"], run.initial, run.optimized, *run.edges,
            {"chi2_before": record["initial_chi2"], "chi2_after": record["final_chi2"],
             "iterations": record["iterations"], "optimization_ms": 1e3 * record["seconds"],
             "loop_closures_gated": record["loop_closures_gated"],
             "loop_closures_rejected": record["loop_closures_rejected"],
             **({"latency_ms": 1e3 * max(latencies)} if latencies else {})})
        self._publish_diagnostics()
        text = _record_text(record)
        if run.applied:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(f"{text} (not applied: {record['message']})")
        for waiter in waiters:
            waiter.finish(run.applied, text)

    # ================================================================ outputs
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
        log_stamp = self._log_stamp(stamp_ns)
        if log_stamp > 0:  # not the diagnostics of a node that has seen nothing yet (no time to log them at)
            self._logs.write_serialized(publisher.topic_name, type_name_of(msg), data, log_stamp)
        return published

    def _publish_current_pose(self, current: CurrentPose | None) -> None:
        if current is None:
            return
        stamp = current.stamp_ns
        s = self.settings
        self._publish(self._pose_pub, outputs.pose_with_covariance_message(stamp, current.R, current.t, s.map_frame),
                      stamp)
        transform = outputs.transform_stamped(stamp, current.map_R, current.map_t, s.map_frame, s.odom_frame)
        self._publish(self._map_to_odom_pub, transform, stamp)
        if self._tf is not None:
            self._tf.sendTransform(transform)
            self._logs.write("/tf", TFMessage(transforms=[transform]), self._log_stamp(stamp))

    def _publish_graph_outputs(self, snapshot: Snapshot) -> float:
        """Path, pose, map -> odom and markers of one consistent state; returns when the path went out."""
        with self._wake:  # keyframes sealed after the snapshot keep the path due
            self._keyframes_published = max(self._keyframes_published, len(snapshot.stamps))
            self._path_due_at = time.monotonic() + self.settings.path_publish_period_s
        stamps, R, t = snapshot.stamps, snapshot.rotations, snapshot.translations
        if len(stamps) == 0:
            return time.monotonic()
        s = self.settings
        stamp = snapshot.last_stamp_ns
        # CDR straight from the arrays (~1 ms for 2000 poses instead of ~60 ms through message objects)
        path_data = path_cdr(stamps, R, t, s.map_frame)
        self._path_pub.publish(path_data)
        path_published = time.monotonic()
        self._logs.write_serialized(self._path_pub.topic_name, "nav_msgs/msg/Path", path_data, self._log_stamp(stamp))
        self._publish_current_pose(snapshot.current)
        if self._markers_pub is not None:
            # CDR from the arrays as for the path: one Point object per keyframe and edge end held this thread
            # (and the GIL) for ~30 ms at 2000 keyframes
            marker_data = outputs.graph_markers_cdr(R, t, snapshot.edge_i, snapshot.edge_j, snapshot.edge_kinds,
                                                    s.map_frame, stamp, accepted=snapshot.edge_in_use)
            self._markers_pub.publish(marker_data)
            self._logs.write_serialized(self._markers_pub.topic_name, "visualization_msgs/msg/MarkerArray",
                                        marker_data, self._log_stamp(stamp))
        self._logs.log_keyframes(stamp, R, t)
        return path_published

    def statistics(self) -> dict:
        """Merged node + back-end statistics (:func:`~pgo_chordal.backend.bookkeeping.node_statistics`)."""
        # inputs first: a message counted as taken has already marked its work (dirty path, due run),
        # so "taken == sent and idle" read in this order means everything sent is processed and published
        inputs = self._counters.snapshot()
        backend_stats = self.backend.statistics()
        with self._wake:
            idle = not (self._busy or self._waiters or self._keyframes_sealed > self._keyframes_published)
        idle = idle and not backend_stats["optimization_running"] and not self.backend.optimization_due()
        stats = node_statistics(backend_stats, inputs, self._latency.summary(), idle)
        stats["checkpoints_written"] = self._checkpoints_written
        stats["last_checkpoint_keyframes"] = self._last_checkpoint_keyframes
        return stats

    def _publish_diagnostics(self) -> None:
        stats = self.statistics()
        if stats["optimizations_fatal"]:
            level, state = 2, "an optimisation failed"
        elif stats["odometry_rejected"] or stats["loop_closures_rejected"]:
            level, state = 1, "messages rejected"
        else:
            level, state = 0, "ok"
        message = (f"{state}: {stats['keyframes']} keyframes, {stats['edges']} edges, "
                   f"{stats['loop_closures_accepted']}/{stats['loop_closures_received']} loop closures accepted, "
                   f"{stats['optimizations']} optimisations")
        current = self.backend.current_pose()
        stamp = 0 if current is None else current.stamp_ns
        msg = outputs.diagnostics_message(stamp, f"{NODE_NAME}: pose graph", level, message,
                                          diagnostic_values(stats), hardware_id=self.get_fully_qualified_name())
        self._publish(self._diagnostics_pub, msg, stamp)

    def _publish_diagnostics_guarded(self) -> None:
        try:
            self._publish_diagnostics()
        except Exception as exc:  # a timer callback must not take the executor down
            self.get_logger().error(f"diagnostics not published: {type(exc).__name__}: {exc}")

    def _publish_optimization(self, record, latencies: list[float], stamp: int) -> None:
        values = dict(record)
        values["rejected_edges"] = ",".join(str(k) for k in record["rejected_edges"])
        values["latency_ms"] = ",".join(f"{1e3 * x:.3f}" for x in latencies)
        msg = outputs.diagnostics_message(stamp, f"{NODE_NAME}: optimization", 0 if record["applied"] else 2,
                                          _record_text(record), values,
                                          hardware_id=self.get_fully_qualified_name())
        self._publish(self._optimization_pub, msg, stamp)

    def _publish_input_count(self) -> None:
        self._input_count_pub.publish(UInt64(data=self._counters.snapshot()["taken"]))

    # ================================================================ shutdown
    def summary(self) -> dict:
        """Final statistics, latencies, optimisation history and trajectories (the ``summary_path`` JSON)."""
        stats = self.statistics()
        graph = self.backend.graph_copy()
        snapshot = self.backend.snapshot()

        def poses(R, t):
            q = se3.rotmat_to_quat(R) if len(R) else R.reshape(0, 4)
            return [[*p, *qq] for p, qq in zip(t.tolist(), q.tolist())]

        return {
            **stats,
            "final_chi2": standard_chi2(graph) if graph.num_edges else 0.0,
            "latency_seconds": self._latency.summary()["latency_seconds"],
            "optimization_history": self.backend.optimization_history(),
            "trajectory": {"stamps_ns": snapshot.stamps.tolist(), "pose_format": "x y z qx qy qz qw",
                           "optimized": poses(snapshot.rotations, snapshot.translations),
                           "odometry": poses(snapshot.odometry_rotations, snapshot.odometry_translations)},
            "parameters": {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS},
            "logs": self._logs.files(),
            "tf_broadcast": self._tf is not None,
            "node_wall_seconds": time.monotonic() - self._started,
        }

    def close(self) -> None:
        """Stop the worker (a running optimisation finishes), write the summary, close the logs."""
        with self._wake:
            self._stopping = True
            waiters, self._waiters = self._waiters, []
            self._wake.notify_all()
        for waiter in waiters:
            waiter.finish(False, "the node is shutting down")
        self._worker.join()
        if self.settings.checkpoint_path:  # the final state, superseding any snapshot not written yet
            self._write_checkpoint(self.checkpoint_state())
        try:
            self._publish_diagnostics()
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
        self._logs.close()


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT / SIGTERM, then shut down cleanly (worker, summary, logs)."""
    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    keep_freed_memory()  # a long-lived process re-optimising the same sizes: keep the freed blocks
    try:
        node = PgoNode()
    except PgoError as exc:
        print(f"pgo_node: cannot start: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2

    def request_shutdown(signum, frame) -> None:
        node.shutdown_requested.set()

    signal.signal(signal.SIGINT, request_shutdown)
    signal.signal(signal.SIGTERM, request_shutdown)
    parent = os.environ.get(PARENT_PID_VARIABLE, "")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not node.shutdown_requested.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if parent and os.getppid() != int(parent):  # the replay that started us is gone
                node.get_logger().warning(f"parent process {parent} exited")
                node.shutdown_requested.set()
    finally:
        node.get_logger().info("shutting down")
        node.close()
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
