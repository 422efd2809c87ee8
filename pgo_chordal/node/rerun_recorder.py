"""Rerun recordings of the pose graph and of each optimisation (rerun-sdk 0.41 API).

A :class:`RerunRecorder` owns its own ``rr.RecordingStream`` (never the global one), so
several recorders, tests and the node can coexist in one process. Inputs are plain numpy
poses ``(R (N,3,3), t (N,3))`` in the map frame; no ROS type reaches this module.

Targets (the ``target`` argument)
---------------------------------
* ``"<path>.rrd"`` -- write a recording file (with a footer, so ``rerun rrd verify`` and
  ``rr.chunk.RrdReader(...).store()`` accept it).
* ``"rerun+http://host:port/proxy"``, ``"rerun+https://..."``, ``"rerun://..."`` -- stream to a
  live viewer (``rerun`` with no argument listens on ``rerun+http://127.0.0.1:9876/proxy``)
  or to a headless proxy (``rerun --serve-grpc --port P [--save out.rrd]``).
* ``"grpc://host:port"`` and ``"tcp://host:port"`` -- shorthands translated to
  ``rerun+http://host:port/proxy``. ``tcp://`` was the SDK protocol before Rerun 0.23; the
  viewer now speaks gRPC on the same port (9876), so old addresses keep working.

An unreachable viewer shows up at :meth:`flush` / :meth:`close` as a :class:`ConnectionError`.
With nothing listening, the SDK (0.41) blocks the constructor and :meth:`close` for about 5 s
each while it retries; with a viewer or proxy up, both return at once.

Timelines
---------
* ``ros_time``: a timestamp timeline, the ``stamp_ns`` of each call (ns since the epoch).
* ``optimization``: a sequence, the ``index`` of :meth:`RerunRecorder.log_optimization`.
  Keyframe updates logged between optimisations carry the index of the last one (0 before
  the first), so scrubbing either timeline shows a consistent graph.

Entities
--------
=============================== =========================================================
``world``                        view coordinates (right-handed, z up: the ROS convention)
``world/trajectory/optimized``   current corrected keyframe trajectory (line strip)
``world/trajectory/before``      trajectory before the latest optimisation
``world/keyframes/positions``    keyframe positions (points)
``world/keyframes/axes``         keyframe orientations (x/y/z arrows, red/green/blue)
``world/edges/odometry``         odometry edges, segments between optimised poses
``world/edges/loop_closures``    loop-closure edges (distinct colour)
``world/ground_truth``           optional reference path (static)
``plots/chi2/before``            log10 of the chi2 before each optimisation
``plots/chi2/after``             log10 of the chi2 after it
``plots/time_ms/optimization``   optimisation wall time [ms]
``plots/time_ms/latency``        loop closure received -> corrected path published [ms]
``plots/iterations``             solver iterations
``plots/metrics/<name>``         :meth:`RerunRecorder.log_scalar` and any other numeric stat
=============================== =========================================================

The viewer has no logarithmic plot axis (0.41), hence chi2 is logged as ``log10``; a chi2
that is not a positive finite number (a fatal run, a perfect fit) is left out of the plot.

A blueprint is sent with the recording: a 3D view of ``world`` beside the chi2 and timing
plots, with iterations and metrics as tabs below them.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import threading
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY

__all__ = [
    "ENTITY",
    "RecorderTarget",
    "RerunRecorder",
    "default_blueprint",
    "loop_closure_mask",
    "parse_target",
]

ENTITY = {
    "world": "world",
    "optimized": "world/trajectory/optimized",
    "before": "world/trajectory/before",
    "keyframes": "world/keyframes/positions",
    "keyframe_axes": "world/keyframes/axes",
    "odometry_edges": "world/edges/odometry",
    "loop_closure_edges": "world/edges/loop_closures",
    "ground_truth": "world/ground_truth",
    "chi2_before": "plots/chi2/before",
    "chi2_after": "plots/chi2/after",
    "optimization_ms": "plots/time_ms/optimization",
    "latency_ms": "plots/time_ms/latency",
    "iterations": "plots/iterations",
    "metrics": "plots/metrics",
}

ROS_TIME = "ros_time"
OPTIMIZATION = "optimization"

# (colour, series name) of every stat with a plot of its own; other numeric stats go to plots/metrics.
_SERIES = {
    "chi2_before": ((230, 140, 30), "log10 chi2 before"),
    "chi2_after": ((40, 110, 230), "log10 chi2 after"),
    "optimization_ms": ((150, 60, 200), "optimisation [ms]"),
    "latency_ms": ((20, 170, 120), "latency [ms]"),
    "iterations": ((90, 90, 90), "iterations"),
}
_COLOR_OPTIMIZED = (40, 110, 230)
_COLOR_BEFORE = (230, 140, 30)
_COLOR_KEYFRAME = (20, 60, 160)
_COLOR_ODOMETRY_EDGE = (150, 150, 150)
_COLOR_LOOP_CLOSURE_EDGE = (220, 30, 60)
_COLOR_GROUND_TRUTH = (40, 170, 70)
_AXIS_COLORS = np.array([(230, 40, 40), (40, 200, 40), (40, 90, 230)], dtype=np.uint8)

# Widths in UI points, so a parking garage and a sphere of radius 100 look alike.
_LINE_WIDTH = rr.Radius.ui_points(1.5)
_EDGE_WIDTH = rr.Radius.ui_points(0.75)
_POINT_SIZE = rr.Radius.ui_points(2.5)

_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
_HOST_PORT_SHORTHAND = re.compile(r"^(?:grpc|tcp)://(?P<host>\[[^\]]+\]|[^/:\s]+):(?P<port>\d{1,5})/?$")


@dataclass(frozen=True)
class RecorderTarget:
    """Where a recording goes: ``kind`` is ``"file"`` (``location`` a path) or ``"grpc"`` (a URL)."""

    kind: str
    location: str


def parse_target(target: str | os.PathLike) -> RecorderTarget:
    """Classify a recorder target (see the module docstring); raise ``ValueError`` if unsupported."""
    text = os.fspath(target).strip()
    if text.startswith(_URL_SCHEMES):
        return RecorderTarget("grpc", text)
    shorthand = _HOST_PORT_SHORTHAND.match(text)
    if shorthand:
        return RecorderTarget("grpc", f"rerun+http://{shorthand['host']}:{shorthand['port']}/proxy")
    if "://" not in text and text.lower().endswith(".rrd"):
        return RecorderTarget("file", text)
    raise ValueError(
        f"unsupported Rerun target {text!r}: expected a path ending in .rrd, a viewer URL "
        "rerun+http://HOST:PORT/proxy (or rerun://, rerun+https://), or grpc://HOST:PORT / tcp://HOST:PORT"
    )


def default_blueprint() -> rrb.Blueprint:
    """3D view of ``world`` beside the chi2 and timing plots (iterations / metrics as tabs)."""
    plots = rrb.Vertical(
        rrb.TimeSeriesView(origin=ENTITY["chi2_before"].rsplit("/", 1)[0], name="log10 chi2"),
        rrb.TimeSeriesView(origin=ENTITY["optimization_ms"].rsplit("/", 1)[0], name="time [ms]"),
        rrb.Tabs(
            rrb.TimeSeriesView(origin=ENTITY["iterations"], name="iterations"),
            rrb.TimeSeriesView(origin=ENTITY["metrics"], name="metrics"),
        ),
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin=ENTITY["world"], name="pose graph"), plots, column_shares=[3, 2])
    )


def loop_closure_mask(edge_i: np.ndarray, edge_j: np.ndarray, edge_kinds: np.ndarray) -> np.ndarray:
    """Which edges to draw as loop closures.

    Edges tagged :data:`~pgo_chordal.core.graph.EDGE_KIND_LOOP_CLOSURE` are, edges tagged
    :data:`~pgo_chordal.core.graph.EDGE_KIND_ODOMETRY` are not; untagged edges (graphs read from g2o
    files) count as odometry when they join consecutive vertex indices and as loop closures
    otherwise.
    """
    edge_i, edge_j, edge_kinds = (np.asarray(a).reshape(-1) for a in (edge_i, edge_j, edge_kinds))
    if not edge_i.shape == edge_j.shape == edge_kinds.shape:
        sizes = f"{edge_i.size}, {edge_j.size}, {edge_kinds.size}"
        raise ValueError(f"edge_i, edge_j, edge_kinds differ in length: {sizes}")
    non_consecutive = np.abs(edge_j.astype(np.int64) - edge_i.astype(np.int64)) != 1
    untagged = (edge_kinds != EDGE_KIND_LOOP_CLOSURE) & (edge_kinds != EDGE_KIND_ODOMETRY)
    return (edge_kinds == EDGE_KIND_LOOP_CLOSURE) | (untagged & non_consecutive)


def _checked_poses(R, t, name: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise ValueError(f"{name}: expected R (N,3,3) and t (N,3), got {R.shape} and {t.shape}")
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError(f"{name}: poses contain non-finite values")
    return R, t


def _checked_stamp(stamp_ns) -> int:
    stamp = int(stamp_ns)
    if stamp != stamp_ns or stamp < 0:
        raise ValueError(f"stamp_ns must be a non-negative integer number of nanoseconds, got {stamp_ns!r}")
    return stamp


def _is_real_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _metric_entity(name: str) -> str:
    """``plots/metrics/<name>``; ``/`` in ``name`` nests, other characters are escaped."""
    parts = [rr.escape_entity_path_part(part) for part in str(name).split("/") if part]
    if not parts:
        raise ValueError(f"metric name {name!r} is empty")
    return "/".join([ENTITY["metrics"], *parts])


def _auto_axis_length(t: np.ndarray) -> float:
    """A quarter of the median keyframe spacing, so neighbouring axes do not overlap."""
    if t.shape[0] < 2:
        return 1.0
    spacing = float(np.median(np.linalg.norm(np.diff(t, axis=0), axis=1)))
    return 0.25 * spacing if spacing > 0.0 else 1.0


def _axes_arrows(R: np.ndarray, t: np.ndarray, length: float) -> rr.Arrows3D:
    # Columns of R are the body axes in the world frame: arrow k of keyframe n is R[n, :, k].
    vectors = length * np.swapaxes(R, 1, 2).reshape(-1, 3)
    origins = np.repeat(t, 3, axis=0)
    colors = np.tile(_AXIS_COLORS, (t.shape[0], 1))
    return rr.Arrows3D(vectors=vectors, origins=origins, colors=colors, radii=_EDGE_WIDTH)


def _segments(t: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray) -> np.ndarray:
    return np.stack([t[edge_i], t[edge_j]], axis=1).reshape(-1, 2, 3)


class RerunRecorder:
    """Logs the keyframe graph and each optimisation to a ``.rrd`` file or a live viewer.

    ``keyframe_axis_length`` is the length of the drawn keyframe axes in map units; ``None``
    picks a quarter of the median keyframe spacing at each call. ``flush_timeout_s`` bounds
    how long :meth:`flush` waits for the sink. Safe to call from several threads. Usable as
    a context manager (closes on exit).
    """

    def __init__(
        self,
        target: str | os.PathLike,
        application_id: str = "pgo_chordal",
        recording_name: str | None = None,
        *,
        keyframe_axis_length: float | None = None,
        flush_timeout_s: float = 10.0,
    ) -> None:
        self.target = parse_target(target)
        self.keyframe_axis_length = keyframe_axis_length
        self.flush_timeout_s = float(flush_timeout_s)
        self._lock = threading.Lock()
        self._closed = False
        self._optimization_index = 0
        self._stream = rr.RecordingStream(application_id)
        blueprint = default_blueprint()
        if self.target.kind == "file":
            self._stream.save(self.target.location, default_blueprint=blueprint)
        else:
            try:
                self._stream.connect_grpc(self.target.location, default_blueprint=blueprint)
            except RuntimeError as exc:
                raise ValueError(f"invalid Rerun viewer address {self.target.location!r}: {exc}") from exc
            # A viewer that already shows this application keeps its layout unless told otherwise.
            self._stream.send_blueprint(blueprint, make_active=True, make_default=True)
        if recording_name is not None:
            self._stream.send_recording_name(recording_name)
        self._log_static_styles()

    @property
    def recording_id(self) -> str:
        return self._stream.get_recording_id()

    # -- public logging API -------------------------------------------------------------

    def log_keyframes(self, stamp_ns: int, R, t) -> None:
        """The current corrected keyframe trajectory and keyframe poses at ``stamp_ns``."""
        R, t = _checked_poses(R, t, "keyframes")
        with self._lock:
            self._set_time(_checked_stamp(stamp_ns), self._optimization_index)
            self._log_keyframes(R, t)

    def log_optimization(
        self,
        stamp_ns: int,
        index: int,
        before: tuple,
        after: tuple,
        edge_i,
        edge_j,
        edge_kinds,
        stats: Mapping[str, object],
    ) -> None:
        """One optimisation: trajectories before/after, edges on the optimised poses, stats.

        ``edge_i`` / ``edge_j`` are vertex indices into the pose arrays, ``edge_kinds`` the
        graph's edge kinds (see :func:`loop_closure_mask`). Recognised ``stats`` keys:
        ``chi2_before``, ``chi2_after`` (plotted as log10), ``iterations``,
        ``optimization_ms``, ``latency_ms``; each is optional. Other real-valued entries go
        to ``plots/metrics/<key>``; non-numeric ones (a status string, ...) are not logged.
        """
        R_before, t_before = _checked_poses(*before, "before")
        R_after, t_after = _checked_poses(*after, "after")
        if t_before.shape != t_after.shape:
            raise ValueError(f"before has {t_before.shape[0]} poses, after has {t_after.shape[0]}")
        edge_i = np.asarray(edge_i, dtype=np.int64).reshape(-1)
        edge_j = np.asarray(edge_j, dtype=np.int64).reshape(-1)
        loop = loop_closure_mask(edge_i, edge_j, edge_kinds)
        n = t_after.shape[0]
        if edge_i.size and (min(edge_i.min(), edge_j.min()) < 0 or max(edge_i.max(), edge_j.max()) >= n):
            raise ValueError(f"edge vertex indices out of range for {n} poses")
        index = int(index)
        stamp = _checked_stamp(stamp_ns)
        with self._lock:
            self._optimization_index = index
            self._set_time(stamp, index)
            self._log(ENTITY["before"], rr.LineStrips3D([t_before], colors=_COLOR_BEFORE, radii=_LINE_WIDTH))
            self._log_keyframes(R_after, t_after)
            self._log(
                ENTITY["odometry_edges"],
                rr.LineStrips3D(_segments(t_after, edge_i[~loop], edge_j[~loop]),
                                colors=_COLOR_ODOMETRY_EDGE, radii=_EDGE_WIDTH),
            )
            self._log(
                ENTITY["loop_closure_edges"],
                rr.LineStrips3D(_segments(t_after, edge_i[loop], edge_j[loop]),
                                colors=_COLOR_LOOP_CLOSURE_EDGE, radii=_EDGE_WIDTH),
            )
            self._log_stats(stats)

    def log_ground_truth(self, R, t) -> None:
        """A reference path, static (shown at every time). ``R`` is validated, only ``t`` is drawn."""
        _, t = _checked_poses(R, t, "ground truth")
        with self._lock:
            self._log(ENTITY["ground_truth"],
                      rr.LineStrips3D([t], colors=_COLOR_GROUND_TRUTH, radii=_LINE_WIDTH), static=True)

    def log_scalar(self, name: str, stamp_ns: int, value: float) -> None:
        """One value of the series ``plots/metrics/<name>`` at ``stamp_ns``."""
        path = _metric_entity(name)
        if not _is_real_number(value):
            raise ValueError(f"scalar {name!r}: expected a real number, got {value!r}")
        with self._lock:
            self._set_time(_checked_stamp(stamp_ns), self._optimization_index)
            self._log(path, rr.Scalars(float(value)))

    def flush(self) -> None:
        """Block until everything logged so far reached the file or the viewer."""
        with self._lock:
            self._check_open()
            self._flush()

    def close(self) -> None:
        """Flush and release the sink (writes the file footer). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._flush()
            finally:
                self._stream.disconnect()

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- internals (called with the lock held) ------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("RerunRecorder is closed")

    def _flush(self) -> None:
        try:
            self._stream.flush(timeout_sec=self.flush_timeout_s)
        except RuntimeError as exc:
            raise ConnectionError(f"Rerun sink {self.target.location!r} did not accept the data: {exc}") from exc

    def _log(self, entity: str, archetype, *, static: bool = False) -> None:
        self._check_open()
        self._stream.log(entity, archetype, static=static, strict=True)

    def _set_time(self, stamp_ns: int, optimization_index: int) -> None:
        # Time is per thread in the SDK: set both timelines on every call.
        self._stream.set_time(ROS_TIME, timestamp=np.datetime64(stamp_ns, "ns"))
        self._stream.set_time(OPTIMIZATION, sequence=optimization_index)

    def _log_static_styles(self) -> None:
        with self._lock:
            self._log(ENTITY["world"], rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            for key, (color, label) in _SERIES.items():
                self._log(ENTITY[key], rr.SeriesLines(colors=color, names=label), static=True)

    def _log_keyframes(self, R: np.ndarray, t: np.ndarray) -> None:
        length = self.keyframe_axis_length if self.keyframe_axis_length is not None else _auto_axis_length(t)
        self._log(ENTITY["optimized"], rr.LineStrips3D([t], colors=_COLOR_OPTIMIZED, radii=_LINE_WIDTH))
        self._log(ENTITY["keyframes"], rr.Points3D(t, colors=_COLOR_KEYFRAME, radii=_POINT_SIZE))
        self._log(ENTITY["keyframe_axes"], _axes_arrows(R, t, length))

    def _log_stats(self, stats: Mapping[str, object]) -> None:
        for key, value in stats.items():
            if not _is_real_number(value):
                continue
            value = float(value)
            if key in ("chi2_before", "chi2_after"):
                if math.isfinite(value) and value > 0.0:
                    self._log(ENTITY[key], rr.Scalars(math.log10(value)))
            elif key in _SERIES:
                self._log(ENTITY[key], rr.Scalars(value))
            else:
                self._log(_metric_entity(key), rr.Scalars(value))
