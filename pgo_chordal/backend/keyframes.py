"""The live pose graph and its keyframes: policy, pending then sealed, stamp matching, loop-closure edges.

(:class:`KeyframeGraph` is longer than a class should be: sealing, stamp matching and odometry
segments all move the same pending/sealed boundary, which one class keeps consistent under the
facade's lock; the intake and discontinuity rules are in their own modules.)

Conventions (docs/design.md §5.1-§5.4): stamps are integer nanoseconds; an odometry input is the
cumulative pose ``odom_T_base`` at its stamp; vertex ids are keyframe indices in stamp order, and
keyframe 0 (the first odometry) is the fixed gauge, so ``map`` and ``odom`` coincide until the first
correction. The graph is append-only: a keyframe is **pending** (picked by the policy, not in the
graph yet, so a loop-closure stamp can still be inserted before it) until it is ``seal_delay_s``
older than the newest odometry or a loop closure needs it; then it is **sealed**, a vertex with the
odometry edge from the previous one (§5.2). A loop-closure stamp is matched to a keyframe, or a
keyframe is inserted at it from the odometry history, and an offset between the stamp and its
keyframe is compensated with the odometry between them (§5.3).

Odometry segments (§5.9): after a discontinuity (decided by :mod:`~pgo_chordal.backend.discontinuities`)
the odometry goes on in another frame. The segment's first keyframe has no odometry edge to the
previous one but a weak *bridge* edge (kind :data:`EDGE_KIND_BRIDGE`: no motion, the
``odometry_bridge_sigma_*`` covariance) from the previous segment's last sample, which becomes a
keyframe first; stamps are matched, compensated and interpolated within their own segment only, and
the carry-over of keyframes sealed during a run is per segment. Not thread-safe: the facade's lock
guards it.
"""

from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass

import numpy as np

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.covariance import (
    OdometryNoise,
    compensate_loop_closure,
    information,
    invert_with_covariance,
)
from pgo_chordal.backend.inputs import CurrentPose, Outcome
from pgo_chordal.backend.odometry_history import OdometryHistory, OdometryPose
from pgo_chordal.core import se3
from pgo_chordal.core.errors import Reason
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, EDGE_KIND_OTHER, PoseGraph
from pgo_chordal.io.tum import stamp_text

__all__ = ["EDGE_KIND_BRIDGE", "KeyframeGraph", "Segment"]

EDGE_KIND_BRIDGE = EDGE_KIND_OTHER
"""The kind of a bridge edge between two odometry segments (neither odometry nor a loop closure)."""


@dataclass(eq=False)  # identity: two keyframes are never the same object's copies
class _Keyframe:
    stamp_ns: int
    odom_R: np.ndarray
    odom_t: np.ndarray
    covariance: np.ndarray | None
    path_length_m: float
    inserted: bool = False
    vertex_id: int | None = None
    """Set when sealed; ``None`` while pending or not inserted yet."""


@dataclass(frozen=True)
class _Match:
    """Where a loop-closure stamp goes: a keyframe, and the odometry at the stamp when it is not the keyframe's."""

    keyframe: _Keyframe
    at: OdometryPose | None = None
    """``None``: the stamp is the keyframe's own (or no odometry is known there: uncompensated)."""


@dataclass(frozen=True)
class Segment:
    """A stretch of odometry in one frame: from its first sample (``start_ns``) to the next segment's."""

    start_ns: int
    first_vertex: int
    """The vertex id of its first keyframe (its first sample)."""
    cause: str
    """Why it started: ``"start"`` (the first odometry) or the discontinuity (``discontinuities.CAUSES``)."""


def _keyframe(pose: OdometryPose, inserted: bool = False) -> _Keyframe:
    return _Keyframe(pose.stamp_ns, pose.R, pose.t, pose.covariance, pose.path_length_m, inserted=inserted)


class KeyframeGraph:
    """The live graph (current estimate in ``map``), the sealed and pending keyframes, the odometry history."""

    def __init__(self, config: BackendConfig, counts: Counter) -> None:
        self.config = config
        self._noise = OdometryNoise(config)
        self._bridge_information = information(self._noise.bridge)
        self._counts = counts  # the back-end's event counters (statistics), shared
        self.graph = PoseGraph()
        self.sealed: list[_Keyframe] = []
        self.pending: list[_Keyframe] = []  # sorted by stamp, all later than the last sealed
        self._stamps_store = np.zeros(16, dtype=np.int64)  # of the sealed keyframes (increasing), grown by doubling
        self._odom_R_store = np.zeros((16, 3, 3))  # raw odometry poses of the sealed keyframes, grown by doubling
        self._odom_t_store = np.zeros((16, 3))
        self.odometry = OdometryHistory(config.odometry_history_max_samples,
                                        keep_covariances=config.odometry_covariance_source == "message")
        self.latest: OdometryPose | None = None
        self.segments: list[Segment] = []
        self._segment_starts: list[int] = []  # their start stamps, increasing

    @property
    def stamps(self) -> np.ndarray:
        """Stamps of the sealed keyframes (a view)."""
        return self._stamps_store[: len(self.sealed)]

    @property
    def odom_R(self) -> np.ndarray:
        """Raw odometry rotations of the sealed keyframes (a view), each in its segment's odometry frame."""
        return self._odom_R_store[: len(self.sealed)]

    @property
    def odom_t(self) -> np.ndarray:
        return self._odom_t_store[: len(self.sealed)]

    # ================================================================== odometry
    def add_odometry(self, stamp_ns: int, R: np.ndarray, t: np.ndarray, covariance: np.ndarray | None = None,
                     new_segment: str | None = None) -> int:
        """One cumulative odometry pose (checked and projected onto SO(3) already, stamps increasing): kept in the
        history, maybe a new keyframe, the due ones sealed. ``new_segment`` (a cause): the sample starts a new
        odometry segment. Returns the number of keyframes sealed."""
        sealed_before = len(self.sealed)
        starts = new_segment is not None and self.latest is not None
        if starts:
            self._end_segment()
        path_length = 0.0 if self.latest is None else self.latest.path_length_m + (
            0.0 if starts else float(np.linalg.norm(t - self.latest.t)))
        sample = OdometryPose(stamp_ns, R, t, path_length, covariance)
        self.latest = sample
        self.odometry.append(stamp_ns, R, t, path_length, covariance)
        if not self.sealed or starts:
            self.segments.append(Segment(stamp_ns, len(self.sealed), "start" if not self.sealed else new_segment))
            self._segment_starts.append(stamp_ns)
            self._seal(_keyframe(sample), bridge=bool(self.sealed))
        elif self._keyframe_due(sample):
            self.pending.append(_keyframe(sample))
        while self.pending and stamp_ns - self.pending[0].stamp_ns >= self.config.seal_delay_ns:
            self._seal(self.pending.pop(0))
        return len(self.sealed) - sealed_before

    def seal_pending(self) -> int:
        """The end of the input: the newest sample becomes a keyframe and every pending one is sealed now, not
        ``seal_delay_s`` later (the odometry that would seal them is not coming). Keyframes sealed."""
        if self.latest is None:
            return 0
        before = len(self.sealed)
        self._end_segment()
        return len(self.sealed) - before

    def _end_segment(self) -> None:
        """Before a new segment: the last sample of this one becomes a keyframe, and every pending one is sealed."""
        last = self.pending[-1] if self.pending else self.sealed[-1]
        if last.stamp_ns != self.latest.stamp_ns:
            self.pending.append(_keyframe(self.latest))
        while self.pending:
            self._seal(self.pending.pop(0))

    def _keyframe_due(self, sample: OdometryPose) -> bool:
        cfg = self.config
        ref = self.pending[-1] if self.pending else self.sealed[-1]
        if cfg.keyframe_distance_m > 0 and sample.path_length_m - ref.path_length_m >= cfg.keyframe_distance_m:
            return True
        if cfg.keyframe_angle_rad > 0:
            angle = float(np.linalg.norm(se3.log_so3(ref.odom_R.T @ sample.R)))
            if angle >= cfg.keyframe_angle_rad:
                return True
        return cfg.keyframe_interval_ns > 0 and sample.stamp_ns - ref.stamp_ns >= cfg.keyframe_interval_ns

    def _seal(self, keyframe: _Keyframe, bridge: bool = False) -> None:
        """Append ``keyframe`` to the graph, placed by odometry from the previous sealed one (``bridge``: at it,
        joined by the bridge edge, the first keyframe of a new segment)."""
        vertex_id = len(self.sealed)
        if vertex_id == 0:
            self.graph.add_vertex(0, keyframe.odom_R, keyframe.odom_t, fixed=True)
        elif bridge:
            a = vertex_id - 1
            self.graph.add_vertex(vertex_id, self.graph.rotations[a].copy(), self.graph.translations[a].copy())
            self.graph.add_edge(a, vertex_id, np.eye(3), np.zeros(3), self._bridge_information, kind=EDGE_KIND_BRIDGE)
        else:
            prev = self.sealed[-1]
            R, t = self._carry(vertex_id - 1, keyframe.odom_R, keyframe.odom_t)
            self.graph.add_vertex(vertex_id, R, t)
            ZR, Zt = se3.relative(prev.odom_R, prev.odom_t, keyframe.odom_R, keyframe.odom_t)
            covariance, defaulted = self._noise.motion(prev.odom_R, prev.covariance, prev.path_length_m,
                                                       keyframe.covariance, keyframe.path_length_m)
            if defaulted:
                self._counts["default_covariances_used"] += 1
            self.graph.add_edge(vertex_id - 1, vertex_id, ZR, Zt, information(covariance), kind=EDGE_KIND_ODOMETRY)
        keyframe.vertex_id = vertex_id
        self.sealed.append(keyframe)
        if vertex_id == self._stamps_store.shape[0]:
            self._stamps_store = np.concatenate([self._stamps_store, np.zeros_like(self._stamps_store)])
        self._stamps_store[vertex_id] = keyframe.stamp_ns
        if vertex_id == self._odom_R_store.shape[0]:
            self._odom_R_store = np.concatenate([self._odom_R_store, np.zeros_like(self._odom_R_store)])
            self._odom_t_store = np.concatenate([self._odom_t_store, np.zeros_like(self._odom_t_store)])
        self._odom_R_store[vertex_id] = keyframe.odom_R
        self._odom_t_store[vertex_id] = keyframe.odom_t

    def _carry(self, anchor: int, odom_R, odom_t):
        """``X_anchor odom_anchor^-1 odom``: a pose placed by odometry relative to the estimate (same segment)."""
        Rc, tc = se3.compose(self.graph.rotations[anchor], self.graph.translations[anchor],
                             *se3.inverse(self.odom_R[anchor], self.odom_t[anchor]))
        return se3.compose(Rc, tc, odom_R, odom_t)

    # ================================================================== segments
    def segment_of(self, stamp_ns: int) -> int:
        """Index of the odometry segment a stamp belongs to (the last one started at or before it; 0 before all)."""
        return max(bisect.bisect_right(self._segment_starts, stamp_ns) - 1, 0)

    def _segment_vertices(self, segment: int) -> tuple[int, int]:
        """Vertex ids ``[first, stop)`` of a segment's sealed keyframes."""
        stop = self.segments[segment + 1].first_vertex if segment + 1 < len(self.segments) else len(self.sealed)
        return self.segments[segment].first_vertex, stop

    def _segment_samples(self, segment: int) -> tuple[int, int]:
        """Indices ``[first, stop)`` (0 = oldest held) of a segment's odometry samples in the history."""
        history = self.odometry
        first = history.first_index_since(self.segments[segment].start_ns)
        stop = (history.first_index_since(self.segments[segment + 1].start_ns) if segment + 1 < len(self.segments)
                else len(history))
        return first, stop

    def segment_ids(self) -> np.ndarray:
        """``(N,)`` the segment index of every sealed keyframe."""
        ids = np.zeros(len(self.sealed), dtype=np.int64)
        for k, segment in enumerate(self.segments[1:], 1):
            ids[segment.first_vertex:] = k
        return ids

    # ============================================================= loop closures
    def add_loop_closure(self, stamp_i: int, stamp_j: int, R, t, covariance=None) -> Outcome:
        """The edge ``kf(t_i) -> kf(t_j)`` (inserting and sealing keyframes as needed), or nothing and why.

        The pose and covariance are checked already (:func:`~pgo_chordal.backend.inputs.pose_problem`).
        """
        if not self.sealed:
            return Outcome(False, Reason.NO_ODOMETRY, "no odometry received yet")
        match_i, why_i = self._match(stamp_i)
        if match_i is None:
            return Outcome(False, Reason.UNMATCHED_STAMP_I, f"t_i {stamp_text(stamp_i)}: {why_i}")
        # a keyframe about to be inserted for t_i is a candidate for t_j too
        match_j, why_j = self._match(stamp_j, also=match_i.keyframe)
        if match_j is None:
            return Outcome(False, Reason.UNMATCHED_STAMP_J, f"t_j {stamp_text(stamp_j)}: {why_j}")
        if match_i.keyframe is match_j.keyframe:
            return Outcome(False, Reason.SAME_KEYFRAME,
                           f"t_i {stamp_text(stamp_i)} and t_j {stamp_text(stamp_j)} match the same keyframe")
        # commit: insert new keyframes into the pending list, seal up to the later one
        self._counts["loop_closure_stamps_uncompensated"] += sum(
            m.at is None and m.keyframe.stamp_ns != stamp for m, stamp in ((match_i, stamp_i), (match_j, stamp_j)))
        sealed_before = len(self.sealed)
        for keyframe in (match_i.keyframe, match_j.keyframe):
            if keyframe.vertex_id is None and not any(k is keyframe for k in self.pending):
                bisect.insort(self.pending, keyframe, key=lambda k: k.stamp_ns)
                self._counts["keyframes_inserted"] += 1
        latest_needed = max(match_i.keyframe.stamp_ns, match_j.keyframe.stamp_ns)
        while self.pending and self.pending[0].stamp_ns <= latest_needed:
            self._seal(self.pending.pop(0))
        id_i, id_j = match_i.keyframe.vertex_id, match_j.keyframe.vertex_id
        if covariance is None:
            covariance = self._noise.loop_closure_default.copy()
            self._counts["default_covariances_used"] += 1
        ZR, Zt = se3.project_to_so3(np.asarray(R, dtype=float)), np.array(t, dtype=float)
        covariance = np.asarray(covariance, dtype=float)
        before = None if match_i.at is None else self._offset_motion(match_i.keyframe, match_i.at)
        after = None if match_j.at is None else invert_with_covariance(
            *self._offset_motion(match_j.keyframe, match_j.at))
        if before is not None or after is not None:
            ZR, Zt, covariance = compensate_loop_closure(ZR, Zt, covariance, before, after)
            self._counts["loop_closure_stamps_compensated"] += (before is not None) + (after is not None)
        edge = self.graph.add_edge(id_i, id_j, ZR, Zt, information(covariance), kind=EDGE_KIND_LOOP_CLOSURE)
        return Outcome(True, detail=f"edge {id_i} -> {id_j}", keyframes_sealed=len(self.sealed) - sealed_before,
                       edge=edge)

    def _offset_motion(self, keyframe: _Keyframe, at: OdometryPose):
        """``D = odom_k^-1 odom(t)`` and its covariance (the odometry model over the offset, in either direction)."""
        R, t = se3.relative(keyframe.odom_R, keyframe.odom_t, at.R, at.t)
        if at.stamp_ns > keyframe.stamp_ns:
            return R, t, self._noise.motion(keyframe.odom_R, keyframe.covariance, keyframe.path_length_m,
                                            at.covariance, at.path_length_m)[0]
        # the odometry runs from t to t_k: D is the inverse of that forward motion S = odom(t)^-1 odom_k
        SR, St = se3.inverse(R, t)
        cov_S = self._noise.motion(at.R, at.covariance, at.path_length_m, keyframe.covariance,
                                   keyframe.path_length_m)[0]
        return invert_with_covariance(SR, St, cov_S)

    def _match(self, stamp: int, also: _Keyframe | None = None) -> tuple[_Match | None, str]:
        """Where ``stamp`` goes (docs/design.md §5.3), or ``None`` and why.

        Candidates are the sealed and pending keyframes of the stamp's odometry segment and ``also`` (one not
        inserted yet); the odometry at the stamp is that of its segment. Nothing is modified: an inserted
        keyframe is returned, not inserted.
        """
        cfg = self.config
        tol, window = cfg.stamp_tolerance_ns, cfg.loop_closure_match_window_ns
        segment = self.segment_of(stamp)
        last_segment = segment == len(self.segments) - 1
        lo, hi = self._segment_vertices(segment)
        k = lo + int(np.searchsorted(self.stamps[lo:hi], stamp, side="left"))
        candidates = [self.sealed[c] for c in (k - 1, k) if lo <= c < hi]
        if last_segment:
            candidates += self.pending
        if also is not None and self.segment_of(also.stamp_ns) == segment:
            candidates.append(also)
        best = min(candidates, key=lambda keyframe: abs(keyframe.stamp_ns - stamp))
        best_gap = abs(best.stamp_ns - stamp)
        if best_gap == 0:
            return _Match(best), ""
        history = self.odometry
        first, stop = self._segment_samples(segment)
        if best_gap <= tol:
            return _Match(best, history.pose_at(stamp, tol, first, stop)), ""
        insertable = last_segment and stamp > self.sealed[-1].stamp_ns
        if insertable and len(history):
            newest = history.sample(-1).stamp_ns
            start = max(first, history.first_index_since(newest - cfg.odometry_buffer_duration_ns),
                        len(history) - cfg.odometry_buffer_max_samples)
            at = history.pose_at(stamp, tol, start, stop)
            if at is not None:
                return _Match(_keyframe(at, inserted=True)), ""
        at = history.pose_at(stamp, tol, first, stop)
        if best_gap > window and not (at is not None and self._within_resolution(best, at)):
            return None, (f"no keyframe within {window} ns (nearest {best_gap} ns away)"
                          + ("" if at is None or cfg.keyframe_distance_m <= 0 else
                             ", nor within half the keyframe spacing of odometry motion")
                          + ("" if insertable else
                             "; a keyframe can only be inserted after the last sealed keyframe"))
        if at is None:
            span = (f"{stamp_text(int(history.stamps[0]))} .. {stamp_text(int(history.stamps[-1]))}"
                    if len(history) else "nothing")
            return None, (f"the nearest keyframe is {best_gap} ns away and there is no odometry within {tol} ns "
                          f"of the stamp to compensate the offset (odometry history spans {span})")
        return _Match(best, at), ""

    def _within_resolution(self, keyframe: _Keyframe, at: OdometryPose) -> bool:
        """The odometry moved at most half the keyframe spacing between ``keyframe`` and ``at``: half of
        ``keyframe_distance_m`` of path and, when set, half of ``keyframe_angle_rad`` -- the graph's resolution,
        whatever the time between them (a robot standing still). Never without a distance threshold."""
        cfg = self.config
        path = abs(at.path_length_m - keyframe.path_length_m)
        if cfg.keyframe_distance_m <= 0 or path > 0.5 * cfg.keyframe_distance_m:
            return False
        if cfg.keyframe_angle_rad <= 0:
            return True
        return float(np.linalg.norm(se3.log_so3(keyframe.odom_R.T @ at.R))) <= 0.5 * cfg.keyframe_angle_rad

    # ================================================================== estimate
    def apply_estimate(self, R: np.ndarray, t: np.ndarray) -> int:
        """The first ``len(R)`` vertices take ``R, t``; later ones are carried over by odometry (§5.5).

        ``X_new = X*_a odom_a^-1 odom_new`` with ``a`` the last of the given vertices in ``new``'s odometry
        segment; a segment that starts after them starts at the (carried) last keyframe of the one before
        (its bridge edge: no motion). Returns how many were carried over.
        """
        n = R.shape[0]
        rotations = np.concatenate([R, self.graph.rotations[n:]])
        translations = np.concatenate([t, self.graph.translations[n:]])
        carried = self.graph.num_vertices - n
        if carried:
            segment_ids = self.segment_ids()
            a = n - 1
            start = n
            while start < self.graph.num_vertices:
                segment = int(segment_ids[start])
                stop = self._segment_vertices(segment)[1]
                if segment_ids[a] != segment:  # a new segment: its first keyframe at the last one before it
                    rotations[start], translations[start] = rotations[start - 1], translations[start - 1]
                    a, start = start, start + 1
                Rc, tc = se3.compose(rotations[a], translations[a], *se3.inverse(self.odom_R[a], self.odom_t[a]))
                rotations[start:stop], translations[start:stop] = se3.compose(
                    Rc, tc, self.odom_R[start:stop], self.odom_t[start:stop])
                a, start = stop - 1, stop
        self.graph.set_poses(rotations, translations)
        return carried

    def map_to_odom(self) -> tuple[np.ndarray, np.ndarray]:
        """``map_T_odom`` with ``map_T_base = map_T_odom odom_T_base`` (from the last sealed keyframe)."""
        if not self.sealed:
            return np.eye(3), np.zeros(3)
        a = len(self.sealed) - 1
        return se3.compose(self.graph.rotations[a], self.graph.translations[a],
                           *se3.inverse(self.odom_R[a], self.odom_t[a]))

    def current_pose(self) -> CurrentPose | None:
        """The latest odometry composed onto the corrected last keyframe; ``None`` before any odometry."""
        if self.latest is None:
            return None
        map_R, map_t = self.map_to_odom()
        R, t = se3.compose(map_R, map_t, self.latest.R, self.latest.t)
        return CurrentPose(self.latest.stamp_ns, R, t, map_R, map_t)

    # ================================================================ checkpoints
    def state(self) -> dict[str, np.ndarray]:
        """Copies of the graph, the sealed then pending keyframes and the odometry history (checkpoint arrays)."""
        g = self.graph
        keyframes = self.sealed + self.pending
        arrays = {
            "vertex_R": g.rotations.copy(), "vertex_t": g.translations.copy(), "vertex_fixed": g.fixed.copy(),
            "edge_i": g.edge_i.copy(), "edge_j": g.edge_j.copy(), "edge_R": g.measurement_rotations.copy(),
            "edge_t": g.measurement_translations.copy(), "edge_information": g.information.copy(),
            "edge_kind": g.edge_kinds.copy(), "edge_weight": g.edge_weights.copy(),
            "keyframe_stamp": np.array([k.stamp_ns for k in keyframes], dtype=np.int64),
            "keyframe_odom_R": np.array([k.odom_R for k in keyframes]).reshape(-1, 3, 3),
            "keyframe_odom_t": np.array([k.odom_t for k in keyframes]).reshape(-1, 3),
            "keyframe_path_length": np.array([k.path_length_m for k in keyframes], dtype=float),
            "keyframe_covariance": np.array([np.full((6, 6), np.nan) if k.covariance is None else k.covariance
                                             for k in keyframes]).reshape(-1, 6, 6),
            "keyframe_inserted": np.array([k.inserted for k in keyframes], dtype=bool),
            "segment_start_stamp": np.array([seg.start_ns for seg in self.segments], dtype=np.int64),
            "segment_first_vertex": np.array([seg.first_vertex for seg in self.segments], dtype=np.int64),
            "segment_cause": np.array([seg.cause for seg in self.segments], dtype=str),
        }
        arrays.update({f"odometry_{name}": value for name, value in self.odometry.state().items()})
        return arrays

    def restore(self, arrays, sealed: int, pending: int) -> None:
        """The state of :meth:`state`'s arrays (``ValueError`` / ``KeyError`` if they are inconsistent)."""
        n = sealed
        stamps = np.asarray(arrays["keyframe_stamp"], dtype=np.int64)
        R, t = np.asarray(arrays["vertex_R"], dtype=float), np.asarray(arrays["vertex_t"], dtype=float)
        if R.shape != (n, 3, 3) or t.shape != (n, 3) or stamps.shape[0] != n + pending:
            raise ValueError(f"{n} sealed keyframes but vertices {R.shape}, {t.shape} and {stamps.shape[0]} "
                             f"keyframe stamps")
        if stamps.shape[0] > 1 and not np.all(np.diff(stamps) > 0):
            raise ValueError("keyframe stamps are not increasing")
        edge_i = np.asarray(arrays["edge_i"], dtype=np.int64)
        self.graph = PoseGraph.from_arrays(
            np.arange(n), R, t, arrays["vertex_fixed"], edge_i, arrays["edge_j"], arrays["edge_R"],
            arrays["edge_t"], arrays["edge_information"], arrays["edge_kind"])
        if "edge_weight" in arrays:
            weights = np.asarray(arrays["edge_weight"], dtype=float)
            if weights.shape != (self.graph.num_edges,):
                raise ValueError(f"{self.graph.num_edges} edges but {weights.shape} edge weights")
            self.graph.set_edge_weight(np.arange(weights.size), weights)
        odom_R = np.asarray(arrays["keyframe_odom_R"], dtype=float)
        odom_t = np.asarray(arrays["keyframe_odom_t"], dtype=float)
        path = np.asarray(arrays["keyframe_path_length"], dtype=float)
        cov = np.asarray(arrays["keyframe_covariance"], dtype=float)
        inserted = np.asarray(arrays["keyframe_inserted"], dtype=bool)
        keyframes = [_Keyframe(int(stamps[k]), odom_R[k].copy(), odom_t[k].copy(),
                               None if np.isnan(cov[k, 0, 0]) else cov[k].copy(), float(path[k]),
                               inserted=bool(inserted[k]), vertex_id=k if k < n else None)
                     for k in range(stamps.shape[0])]
        self.sealed, self.pending = keyframes[:n], keyframes[n:]
        capacity = max(16, 1 << max(n - 1, 0).bit_length())
        self._stamps_store = np.zeros(capacity, dtype=np.int64)
        self._stamps_store[:n] = stamps[:n]
        self._odom_R_store, self._odom_t_store = np.zeros((capacity, 3, 3)), np.zeros((capacity, 3))
        self._odom_R_store[:n], self._odom_t_store[:n] = odom_R[:n], odom_t[:n]
        prefix = "odometry_"
        self.odometry = OdometryHistory.from_state(
            {name[len(prefix):]: arrays[name] for name in arrays if name.startswith(prefix)},
            self.config.odometry_history_max_samples, self.odometry.keep_covariances)
        if len(self.odometry):
            self.latest = self.odometry.sample(-1)
        elif n:
            raise ValueError("keyframes but no odometry history")
        if n and self.sealed[-1].stamp_ns > self.latest.stamp_ns:
            raise ValueError("a keyframe is newer than the newest odometry")
        if "segment_start_stamp" in arrays:  # (a checkpoint of before odometry segments: one segment)
            starts = np.asarray(arrays["segment_start_stamp"], dtype=np.int64)
            first = np.asarray(arrays["segment_first_vertex"], dtype=np.int64)
            causes = [str(c) for c in np.asarray(arrays["segment_cause"])]
            self.segments = [Segment(int(a), int(b), c) for a, b, c in zip(starts, first, causes, strict=True)]
        else:
            self.segments = [Segment(int(stamps[0]), 0, "start")] if n else []
        self._segment_starts = [seg.start_ns for seg in self.segments]
        if n and not (self.segments and self.segments[0].first_vertex == 0 and all(
                0 < b.first_vertex < n and b.start_ns == stamps[b.first_vertex] and a.start_ns < b.start_ns
                for a, b in zip(self.segments, self.segments[1:]))):
            raise ValueError("inconsistent odometry segments")
