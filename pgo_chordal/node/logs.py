"""The node's logs (parameter ``log_backend``): a rosbag2 MCAP file and/or a Rerun recording.

MCAP (:class:`msg_adapters.bag.BagWriter`: ``ros2msg`` schemas, ``cdr`` messages, so
``ros2 bag``, Foxglove and ``rosbags`` open it) holds

* the inputs exactly as received (the subscriptions are raw, their CDR bytes are written
  untouched): ``/odom``, ``/loop_closure`` (their resolved names);
* every output the node publishes: ``~/path`` (recorded as transient-local, as offered),
  ``~/pose``, ``~/map_to_odom``, ``~/graph_markers``, ``/diagnostics`` and ``/tf`` when
  broadcast;
* one ``diagnostic_msgs/DiagnosticArray`` per optimisation on ``~/optimization``
  (``/pgo_chordal/optimization``): sequence, status, iterations, chi2 before/after,
  solver and wall time, keyframes, edges, coalesced loop closures, carried-over
  keyframes, and the loop-closure latencies of that run.

Crash safety (``mcap_flush_interval_s``, default 1 s): messages wait in memory in the chunk
being built; whenever there are some and half the interval has passed since the last flush
(checked at every write and by a node timer of that period), the chunk is written and the
file made a complete MCAP as of now (:meth:`msg_adapters.bag.BagWriter.flush` with
``complete=True``: metadata, summary and footer after the data, overwritten by the next
chunk). After a SIGKILL the file is therefore a valid rosbag2 MCAP (``rosbags``, ``ros2
bag``, Foxglove, :func:`msg_adapters.bag.read_bag`) holding everything logged more than one
interval before the kill -- flushing twice per interval keeps that true even when the kill
lands in the middle of a flush, when only ``read_bag(..., recover=True)`` reads the file, up
to the previous flush. Chunks are at most :data:`MCAP_CHUNK_BYTES` (8 MiB: a chunk ends
early only past that). No ``fsync``: a killed process loses nothing the kernel has, a power
loss may.

Log times are those a rosbag2 recorder would write: the node's ROS clock at the moment of
logging (the bag's time during a replay with ``use_sim_time``, the wall clock live), or
the message's own stamp before the clock has started.

Rerun (:class:`pgo_chordal.node.rerun_recorder.RerunRecorder`, a ``.rrd`` file or a live viewer):
the trajectory before and after each optimisation with the odometry and loop-closure edges
and the chi2 / iteration / time / latency plots; between optimisations the keyframes, at
most once per ``rerun_keyframes_period_s`` of wall time (every keyframe update would make
the recording quadratic in the trajectory length).

A sink that fails (disk full, viewer gone) is reported once through ``warn`` and closed;
the node keeps running. All methods are thread-safe (the executor logs inputs, the
optimisation worker logs outputs).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from pgo_chordal.node.params import NodeSettings

__all__ = ["MCAP_CHUNK_BYTES", "NodeLogs"]

MCAP_CHUNK_BYTES = 8 << 20


class NodeLogs:
    """MCAP and Rerun sinks of one node run; each ``None`` when its backend is off."""

    def __init__(self, settings: NodeSettings, warn: Callable[[str], None]) -> None:
        self._warn = warn
        self._lock = threading.Lock()
        self._bag = None
        self._rerun = None
        self._last_rerun_keyframes = -float("inf")
        self._rerun_period = settings.rerun_keyframes_period_s
        self._flush_interval = float(settings.mcap_flush_interval_s)
        self._last_flush = time.monotonic()
        self._unflushed = False
        if settings.log_mcap:
            from msg_adapters.bag import BagWriter

            # canonical_cdr=False: inputs are written as received; re-encoding outputs would only cost time
            self._bag = BagWriter(settings.mcap_path, canonical_cdr=False, chunk_size=MCAP_CHUNK_BYTES)
        if settings.log_rerun:
            from pgo_chordal.node.rerun_recorder import RerunRecorder

            self._rerun = RerunRecorder(settings.rerun_target, recording_name="pgo_chordal node")
        self._files = {name: location for name, location, sink in (
            ("mcap", settings.mcap_path, self._bag), ("rerun", settings.rerun_target, self._rerun)) if sink is not None}

    @property
    def mcap_enabled(self) -> bool:
        return self._bag is not None

    @property
    def rerun_enabled(self) -> bool:
        return self._rerun is not None

    # ------------------------------------------------------------------ MCAP
    def register_topic(self, topic: str, type_name: str, durability: str = "volatile") -> None:
        """Declare an MCAP topic before its first message (e.g. transient-local for ``~/path``)."""
        with self._lock:
            if self._bag is not None:
                self._guard_bag(lambda: self._bag.register_topic(topic, type_name, durability=durability))

    def write_serialized(self, topic: str, type_name: str, data: bytes, stamp_ns: int) -> None:
        """An input message as received (raw CDR)."""
        with self._lock:
            if self._bag is not None:
                self._guard_bag(lambda: self._bag.write_serialized(topic, type_name, data, max(int(stamp_ns), 0)))
                self._unflushed = True
                self._flush_if_due()

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """An rclpy message the node published."""
        with self._lock:
            if self._bag is not None:
                self._guard_bag(lambda: self._bag.write(topic, msg, max(int(stamp_ns), 0)))
                self._unflushed = True
                self._flush_if_due()

    @property
    def flush_check_period_s(self) -> float | None:
        """How often the node should call :meth:`flush_if_due` (``None``: no periodic flush)."""
        return self._flush_interval / 2 if (self._bag is not None and self._flush_interval > 0) else None

    def flush_if_due(self) -> None:
        """Write pending messages and complete the file, when due (module docstring, "Crash safety")."""
        with self._lock:
            self._flush_if_due()

    def _flush_if_due(self) -> None:
        if self._bag is None or not self._unflushed or self._flush_interval <= 0:
            return
        now = time.monotonic()
        if now - self._last_flush < self._flush_interval / 2:
            return
        self._guard_bag(lambda: self._bag.flush(complete=True))
        self._last_flush, self._unflushed = now, False

    def _guard_bag(self, action: Callable[[], None]) -> None:
        try:
            action()
        except Exception as exc:  # a failing log must not take the node down
            self._warn(f"MCAP log {self._bag.file_path} failed ({exc}); MCAP logging stopped")
            bag, self._bag = self._bag, None
            try:
                bag.close()
            except Exception:  # already reported; the file may be unusable
                pass

    # ------------------------------------------------------------------ Rerun
    def log_keyframes(self, stamp_ns: int, R: np.ndarray, t: np.ndarray, force: bool = False) -> None:
        """The current keyframes, at most once per ``rerun_keyframes_period_s`` unless ``force``."""
        if self._rerun is None or len(t) == 0:
            return
        now = time.monotonic()
        if not force and now - self._last_rerun_keyframes < self._rerun_period:
            return
        self._last_rerun_keyframes = now
        self._guard_rerun(lambda: self._rerun.log_keyframes(stamp_ns, R, t))

    def log_optimization(self, stamp_ns: int, index: int, before: tuple, after: tuple, edge_i, edge_j, edge_kinds,
                         stats: Mapping[str, object]) -> None:
        """One optimisation: trajectories before / after, edges, plots (see :class:`RerunRecorder`)."""
        if self._rerun is None:
            return
        self._last_rerun_keyframes = time.monotonic()
        self._guard_rerun(lambda: self._rerun.log_optimization(stamp_ns, index, before, after, edge_i, edge_j,
                                                               edge_kinds, stats))

    def _guard_rerun(self, action: Callable[[], None]) -> None:
        try:
            action()
        except Exception as exc:
            self._warn(f"Rerun log {self._rerun.target.location} failed ({exc}); Rerun logging stopped")
            recorder, self._rerun = self._rerun, None
            try:
                recorder.close()
            except Exception:  # already reported
                pass

    # ------------------------------------------------------------------ closing
    def files(self) -> dict[str, str]:
        """Where the logs go (for the summary)."""
        return dict(self._files)

    def close(self) -> None:
        """Finish both logs (MCAP summary and metadata, Rerun footer). Idempotent."""
        with self._lock:
            bag, self._bag = self._bag, None
        if bag is not None:
            try:
                bag.close()
            except Exception as exc:
                self._warn(f"closing MCAP log {bag.file_path} failed: {exc}")
        recorder, self._rerun = self._rerun, None
        if recorder is not None:
            try:
                recorder.close()
            except Exception as exc:
                self._warn(f"closing Rerun log {recorder.target.location} failed: {exc}")
