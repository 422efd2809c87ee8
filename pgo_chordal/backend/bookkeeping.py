"""The node's bookkeeping around :class:`~pgo_chordal.backend.pose_graph_backend.PoseGraphBackend`, ROS-free.

* :class:`InputCounters`: messages received / taken per input, rejections per
  :class:`~pgo_chordal.core.errors.Reason` found before the back-end (a message's validation in
  ``msg_adapters``, a handler's internal error; the back-end counts its own, such as
  ``unmatched_stamp_i``), all-zero covariances.
* :class:`WarningLimiter`: rate limit of the warnings about rejected messages, **per
  reason** (rclpy's ``throttle_duration_sec`` throttles per call site, so one frequent
  reason would hide every other one): the first message of each ``(input, reason)`` is
  always warned about, later ones at most once per period, with the number suppressed.
* :class:`LatencyTracker`: per accepted loop closure, the time from its arrival (callback
  entry, ``time.monotonic``) to the publication of the path of the optimisation that
  included it. The node passes the arrival with the loop closure
  (``PoseGraphBackend.add_loop_closure(..., arrival=...)``) and the back-end hands it back
  with the run that included it (``OptimizationRun.arrivals``), so the assignment of loop
  closures to runs is the back-end's own. Loop closures accepted while a run is going are
  coalesced into the next run, so their latency includes the wait for the running one.
* :class:`PathSchedule`, :class:`CheckpointSchedule`: when ``~/path`` is due (keyframes sealed
  that the last published path did not hold, and ``path_publish_period_s`` passed), and when a
  checkpoint is (every ``checkpoint_every_keyframes`` keyframes).
* :func:`node_statistics`, :func:`diagnostic_values`, :func:`record_text`, :func:`node_summary`: the
  merged, JSON-ready statistics, their flat ``key -> str`` form for ``diagnostic_msgs/KeyValue``, the
  one-line text of an optimisation record and the shutdown summary.
"""

from __future__ import annotations

import threading
from collections import Counter

import numpy as np

from pgo_chordal.core import se3
from pgo_chordal.core.errors import Reason

__all__ = [
    "INPUTS",
    "CheckpointSchedule",
    "InputCounters",
    "LatencyTracker",
    "PathSchedule",
    "WarningLimiter",
    "diagnostic_values",
    "node_statistics",
    "node_summary",
    "percentile",
    "record_text",
]

INPUTS = ("odometry", "loop_closure")


class WarningLimiter:
    """Per-key rate limit: :meth:`check` says whether to warn now and how many were suppressed."""

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self._last: dict[object, float] = {}
        self._suppressed: Counter = Counter()
        self._lock = threading.Lock()

    def check(self, key, now_s: float) -> tuple[bool, int]:
        """``(emit, suppressed_since_last)``; the first call for a key always emits."""
        with self._lock:
            last = self._last.get(key)
            if last is not None and now_s - last < self.period_s:
                self._suppressed[key] += 1
                return False, 0
            self._last[key] = now_s
            return True, self._suppressed.pop(key, 0)


class InputCounters:
    """Counts of what arrived on each input and why messages were rejected before the back-end."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received: Counter = Counter()
        self.rejected: dict[str, Counter] = {name: Counter() for name in INPUTS}
        self.all_zero_covariance: Counter = Counter()
        self.taken = 0
        """Messages fully processed (any input, valid or not): what a replayer paces itself by."""

    def count_received(self, name: str) -> None:
        with self._lock:
            self.received[name] += 1

    def count_rejected(self, name: str, reason: Reason) -> None:
        with self._lock:
            self.rejected[name][Reason(reason).value] += 1

    def count_all_zero_covariance(self, name: str) -> None:
        with self._lock:
            self.all_zero_covariance[name] += 1

    def count_taken(self) -> None:
        with self._lock:
            self.taken += 1

    def snapshot(self) -> dict:
        with self._lock:
            return {
                "received": dict(self.received),
                "rejected": {name: dict(c) for name, c in self.rejected.items()},
                "all_zero_covariance": dict(self.all_zero_covariance),
                "taken": self.taken,
            }

    def restore(self, snapshot: dict) -> None:
        """Continue the counts of a :meth:`snapshot` (a resumed node), except ``taken``.

        ``taken`` stays this process's own: a replayer paces itself by it against what *it*
        has published, so it starts from zero in every process.
        """
        with self._lock:
            self.received = Counter(snapshot.get("received", {}))
            for name in INPUTS:
                self.rejected[name] = Counter(snapshot.get("rejected", {}).get(name, {}))
            self.all_zero_covariance = Counter(snapshot.get("all_zero_covariance", {}))


def percentile(values, q: float) -> float | None:
    """``numpy.percentile`` (linear) of ``values``, ``None`` when empty."""
    return None if len(values) == 0 else float(np.percentile(np.asarray(values, dtype=float), q))


class LatencyTracker:
    """Latencies of accepted loop closures: arrival to the publication of the path of their optimisation."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.latencies_s: list[float] = []

    def published(self, arrivals: list[float], now_s: float) -> list[float]:
        """Record the latencies of ``arrivals`` whose corrected path was published at ``now_s``."""
        latencies = [now_s - a for a in arrivals]
        with self._lock:
            self.latencies_s.extend(latencies)
        return latencies

    def summary(self) -> dict:
        with self._lock:
            values = list(self.latencies_s)

        def to_ms(value: float | None) -> float | None:
            return None if value is None else 1e3 * value

        return {
            "latency_seconds": values,
            "latency_ms_p50": to_ms(percentile(values, 50)),
            "latency_ms_p95": to_ms(percentile(values, 95)),
            "latency_ms_max": to_ms(max(values) if values else None),
        }


class PathSchedule:
    """When the path is due: an input sealed keyframes the last published path did not hold, and
    ``period_s`` has passed since that publication. Not thread-safe (the node's worker lock guards it).

    Counting keyframes, not a dirty flag, makes it immune to the order of "sealed" and "published":
    a path published from a snapshot that already holds a keyframe whose input has not reported it
    yet is not due again for it, and one sealed after the snapshot keeps it due.
    """

    def __init__(self, period_s: float, keyframes: int, published: bool = True) -> None:
        self.period_s = float(period_s)
        self._sealed = int(keyframes)
        self._published = int(keyframes) if published else -1  # -1: the first publication is due at once
        self._due_at = 0.0

    def sealed(self, count: int) -> None:
        self._sealed += int(count)

    def published(self, keyframes: int, now_s: float) -> None:
        """A path of ``keyframes`` keyframes goes out now."""
        self._published = max(self._published, int(keyframes))
        self._due_at = now_s + self.period_s

    @property
    def dirty(self) -> bool:
        return self._sealed > self._published

    def due(self, now_s: float) -> bool:
        return self.dirty and now_s >= self._due_at

    def wait_s(self, now_s: float, idle_s: float = 0.5) -> float:
        """How long the worker may sleep before the path may be due."""
        return max(self._due_at - now_s, 0.001) if self.dirty else idle_s


class CheckpointSchedule:
    """A checkpoint each time the graph reaches the next multiple of ``every`` keyframes (0: never)."""

    def __init__(self, every: int, keyframes: int) -> None:
        self.every = int(every)
        self._next = self._after(keyframes)

    def _after(self, keyframes: int) -> int | None:
        return None if not self.every else (keyframes // self.every + 1) * self.every

    def due(self, keyframes: int) -> bool:
        """Whether a checkpoint is due at ``keyframes`` (then the next one is scheduled)."""
        if self._next is None or keyframes < self._next:
            return False
        self._next = self._after(keyframes)
        return True


def record_text(record) -> str:
    """One line of an optimisation record (the log and the ``~/optimization`` message)."""
    return (f"optimisation {record['sequence']}{' (refinement)' if record.get('refinement') else ''}: "
            f"{record['status']}, {record['iterations']} iterations, "
            f"chi2 {record['initial_chi2']:.6g} -> {record['final_chi2']:.6g}, {1e3 * record['seconds']:.1f} ms, "
            f"{record['keyframes']} keyframes, {record['edges']} edges"
            + (f", {record['loop_closures_rejected']} of {record['loop_closures_gated']} new loop closures "
               f"rejected as inconsistent" if record.get("loop_closures_rejected") else "")
            + (f", edges {record['edges_isolated']} isolated ({record.get('isolation', '')})"
               if record.get("edges_isolated") else "")
            + (f", odometry segments reconnected (bridges {record['bridges_released']} released)"
               if record.get("bridges_released") else ""))


def _poses(R: np.ndarray, t: np.ndarray) -> list[list[float]]:
    q = se3.rotmat_to_quat(R) if len(R) else np.zeros((0, 4))
    return [[*p, *qq] for p, qq in zip(t.tolist(), q.tolist())]


def node_summary(stats: dict, final_chi2: float, latency_seconds: list[float], history: list[dict], snapshot,
                 **more) -> dict:
    """The shutdown summary (``summary_path`` JSON): ``stats`` (:func:`node_statistics`), the final chi2, the
    latencies, the optimisation records, the keyframe trajectory of ``snapshot`` (a back-end ``Snapshot``),
    then ``more``."""
    return {
        **stats,
        "final_chi2": final_chi2,
        "latency_seconds": latency_seconds,
        "optimization_history": history,
        "trajectory": {"stamps_ns": snapshot.stamps.tolist(), "pose_format": "x y z qx qy qz qw",
                       "optimized": _poses(snapshot.rotations, snapshot.translations),
                       "odometry": _poses(snapshot.odometry_rotations, snapshot.odometry_translations)},
        **more,
    }


def _merge(a: dict, b: dict) -> dict:
    out = Counter(a)
    out.update(b)
    return dict(sorted(out.items()))


def node_statistics(backend_stats: dict, inputs: dict, latency: dict, idle: bool) -> dict:
    """Back-end statistics with the node's own counts folded in (JSON-ready).

    ``*_received`` counts every message of that input; ``*_rejected_by_reason`` merges the
    validation reasons (before the back-end) with the back-end's reasons.
    """
    stats = {k: v for k, v in backend_stats.items() if k != "config"}
    for name, prefix in (("odometry", "odometry"), ("loop_closure", "loop_closures")):
        by_reason = _merge(inputs["rejected"][name], backend_stats[f"{prefix}_rejected_by_reason"])
        stats[f"{prefix}_received"] = inputs["received"].get(name, 0)
        stats[f"{prefix}_rejected_by_reason"] = by_reason
        stats[f"{prefix}_rejected"] = sum(by_reason.values())
    stats["all_zero_covariances"] = {name: inputs["all_zero_covariance"].get(name, 0) for name in INPUTS}
    stats["input_messages_taken"] = inputs["taken"]
    last_seconds = backend_stats.get("last_seconds")
    stats["last_optimization_ms"] = None if last_seconds is None else 1e3 * last_seconds
    stats.update({k: v for k, v in latency.items() if k != "latency_seconds"})
    stats["idle"] = bool(idle)
    return stats


def _text(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def diagnostic_values(stats: dict) -> dict[str, str]:
    """Flat ``key -> text`` of :func:`node_statistics` (nested reason counts as ``key.reason``)."""
    out: dict[str, str] = {}
    for key, value in stats.items():
        if key in ("last_optimization", "optimization_seconds"):
            continue
        if isinstance(value, dict):
            for sub, v in value.items():
                out[f"{key}.{sub}"] = _text(v)
        else:
            out[key] = _text(value)
    seconds = stats.get("optimization_seconds") or []
    out["optimization_seconds_total"] = repr(float(sum(seconds)))
    return out
