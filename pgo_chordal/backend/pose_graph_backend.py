"""The back-end's facade, :class:`PoseGraphBackend`: the node's logic without ROS, behind one small API.

Feed it plain values (docs/design.md §5.1: integer-nanosecond stamps, poses ``(R, t)``,
standard-parametrisation covariances or ``None``): :meth:`~PoseGraphBackend.add_odometry` (with its
``frame_id``), :meth:`~PoseGraphBackend.add_loop_closure`, in any order between the two: a loop
closure ahead of the odometry is held until the odometry reaches it, a duplicate is merged, an
odometry spike is rejected and a discontinuity starts a new odometry segment (§5.3, §5.9); each
returns an :class:`~pgo_chordal.backend.inputs.Outcome` whose ``notices`` say what it decided about
earlier inputs (docs/design.md §5.10). Ask it to run what is due:
:meth:`~PoseGraphBackend.optimize_pending` returns an immutable :class:`OptimizationRun` (the run
record and the :class:`Snapshot` of the state it left) or ``None``. Read the latest state with
:meth:`~PoseGraphBackend.snapshot`, :meth:`~PoseGraphBackend.current_pose` and
:meth:`~PoseGraphBackend.statistics`; write files with :meth:`~PoseGraphBackend.save`; stop and
go on with :meth:`~PoseGraphBackend.checkpoint_state` / :meth:`~PoseGraphBackend.from_checkpoint`.

Thread safety: every method may be called from any thread. One lock, internal, guards the state;
the optimisation itself runs without it, so inputs are taken while a run is going (docs/design.md
§5.5). The parts: :mod:`~pgo_chordal.backend.config` (settings), :mod:`~pgo_chordal.backend.keyframes`
(graph, keyframes, stamp matching, segments), :mod:`~pgo_chordal.backend.intake` (held loop closures,
duplicates), :mod:`~pgo_chordal.backend.discontinuities`, :mod:`~pgo_chordal.backend.bridges`,
:mod:`~pgo_chordal.backend.covariance`,
:mod:`~pgo_chordal.backend.jobs` (optimisation and the gate), :mod:`~pgo_chordal.backend.statistics`,
:mod:`~pgo_chordal.backend.checkpoint_state` and :mod:`~pgo_chordal.backend.files`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, replace
from types import MappingProxyType

import numpy as np

from pgo_chordal.backend.checkpoint_state import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    check_header,
    config_differences,
    config_from_meta,
    config_json,
)
from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.discontinuities import DiscontinuityFilter, OdometrySample
from pgo_chordal.backend.files import SavedGraph, save_graph
from pgo_chordal.backend.inputs import (
    ODOMETRY_SEGMENT,
    CurrentPose,
    Notice,
    Outcome,
    covariance_problem,
    odometry_problem,
    pose_problem,
)
from pgo_chordal.backend.intake import HeldLoopClosure, LoopClosureIntake
from pgo_chordal.backend.jobs import Jobs
from pgo_chordal.backend.keyframes import KeyframeGraph
from pgo_chordal.backend.statistics import Counts, statistics
from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError, Reason
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.solver import STATUS_INTERRUPTED
from pgo_chordal.io.tum import stamp_text

__all__ = ["OptimizationRun", "PoseGraphBackend", "Snapshot"]


def _frozen(array: np.ndarray) -> np.ndarray:
    """A read-only copy: of an array that changes in place (the poses)."""
    array = np.array(array)
    array.setflags(write=False)
    return array


def _read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view: of an array nothing writes to any more (a finished job's, a run's result), or of the
    filled rows of an append-only store (stamps, odometry, edges: a row is written once, when it is added)."""
    view = array.view()
    view.setflags(write=False)
    return view


@dataclass(frozen=True)
class Snapshot:
    """One consistent state, read-only: the corrected keyframes (the published path), the edges, ``map -> odom``."""

    stamps: np.ndarray
    """``(N,)`` keyframe stamps [ns], increasing."""
    rotations: np.ndarray
    """``(N, 3, 3)`` corrected keyframe rotations in ``map``."""
    translations: np.ndarray
    odometry_rotations: np.ndarray
    """``(N, 3, 3)`` the keyframes' raw odometry poses (``odom`` frame)."""
    odometry_translations: np.ndarray
    edge_i: np.ndarray
    """``(M,)`` edge end points (keyframe indices)."""
    edge_j: np.ndarray
    edge_kinds: np.ndarray
    """``(M,)`` kinds, :data:`~pgo_chordal.core.graph.EDGE_KIND_ODOMETRY` or ``EDGE_KIND_LOOP_CLOSURE``."""
    edge_in_use: np.ndarray
    """``(M,)`` bool: false for the loop closures the consistency gate rejected (weight 0)."""
    map_R: np.ndarray
    """``map_T_odom`` (from the last keyframe): ``map_T_base = map_T_odom odom_T_base``."""
    map_t: np.ndarray
    current: CurrentPose | None
    """The corrected current pose, ``None`` before any odometry."""

    @property
    def last_stamp_ns(self) -> int:
        """The newest keyframe's stamp, 0 before any."""
        return int(self.stamps[-1]) if len(self.stamps) else 0


@dataclass(frozen=True)
class OptimizationRun:
    """One optimisation: its record, the state it left (:attr:`snapshot`) and what the run started from."""

    record: Mapping
    """``sequence``, ``status``, ``applied``, ``iterations``, chi2 before and after, seconds, keyframes, edges,
    coalesced loop closures, carried-over keyframes, the gate's figures (docs/ros_interface.md, ``~/optimization``)."""
    snapshot: Snapshot
    initial: tuple[np.ndarray, np.ndarray]
    """``(R, t)`` of the snapshot's vertices before the run (the warm start)."""
    optimized: tuple[np.ndarray, np.ndarray]
    """``(R, t)`` the run gave them (the warm start again when it was not applied)."""
    edges: tuple[np.ndarray, np.ndarray, np.ndarray]
    """``(edge_i, edge_j, kinds)`` of the graph the run optimised."""
    arrivals: tuple
    """The ``arrival`` tags of the loop closures it included (:meth:`PoseGraphBackend.add_loop_closure`)."""

    @property
    def applied(self) -> bool:
        return bool(self.record["applied"])


class PoseGraphBackend:
    """Incremental pose graph fed by odometry and loop closures, optimised when due (module docstring)."""

    def __init__(self, config: BackendConfig | None = None) -> None:
        self._config = config or BackendConfig()
        self._config.validate()
        self._lock = threading.Lock()
        self._counts = Counts()
        self._keyframes = KeyframeGraph(self._config, self._counts.events)
        self._filter = DiscontinuityFilter(self._config)
        self._intake = LoopClosureIntake(self._config)
        self._jobs = Jobs(self._config, self._counts.events, self._counts.loop_closures_rejected)

    @property
    def config(self) -> BackendConfig:
        return self._config

    def interrupt_refinement(self) -> bool:
        """Interrupt the refinement run going on, if one is (it ends not applied, still due); whether one was."""
        with self._lock:
            return self._jobs.interrupt_refinement()

    def close(self) -> None:
        """End the refinement's process (``refinement_process``), if one runs; the back-end stays usable (a later
        refinement starts another)."""
        self._jobs.close()

    # ================================================================== inputs
    def add_odometry(self, stamp_ns: int, R, t, covariance_standard=None, *, frame_id: str | None = None) -> Outcome:
        """One cumulative odometry pose ``odom_T_base`` at ``stamp_ns``; an accepted one carries the current pose.

        ``frame_id`` (optional; the node passes ``header.frame_id + "/" + child_frame_id``): a change of it
        starts a new odometry segment. A sample that is a discontinuity otherwise (a jump, a restart at the
        origin, a covariance restart) is held until the next one tells a spike (rejected, counted as
        ``odometry_spike``) from a new segment (docs/design.md §5.9); the outcome's ``notices`` report such
        decisions, and the held loop closures this sample let place or expire.
        """
        with self._lock:
            stamp_ns = int(stamp_ns)
            problem = odometry_problem(stamp_ns, R, t, covariance_standard, self._filter.last_stamp_ns)
            if problem is not None:
                self._counts.odometry(False, problem[0])
                return Outcome(False, *problem)
            self._counts.odometry(True, Reason.OK)
            sample = OdometrySample(stamp_ns, se3.project_to_so3(np.asarray(R, dtype=float)),
                                    np.array(t, dtype=float),
                                    None if covariance_standard is None else np.array(covariance_standard, dtype=float),
                                    None if frame_id is None else str(frame_id))
            decision = self._filter.offer(sample)
            notices: list[Notice] = []
            for spike, why in decision.spikes:
                self._counts.odometry_rejected[Reason.ODOMETRY_SPIKE.value] += 1
                notices.append(Notice(Reason.ODOMETRY_SPIKE.value,
                                      f"odometry at {stamp_text(spike.stamp_ns)} rejected as a spike: {why}"))
            sealed = 0
            for taken, cause, why in decision.take:
                sealed += self._keyframes.add_odometry(taken.stamp_ns, taken.R, taken.t, taken.covariance,
                                                       new_segment=cause)
                if cause is not None:
                    segments = self._keyframes.segments
                    notices.append(Notice(ODOMETRY_SEGMENT, (
                        f"odometry segment {len(segments) - 1} starts at {stamp_text(taken.stamp_ns)} "
                        f"(keyframe {segments[-1].first_vertex}): {cause}, {why}; it is bridged to the previous "
                        f"segment until loop closures reconnect them")))
            placed, more_sealed = self._place_held(notices)
            keyframes = self._keyframes
            return Outcome(True, detail="" if decision.held is None else f"held: {decision.held}",
                           keyframes_sealed=sealed + more_sealed,
                           current=keyframes.current_pose() if decision.take else None,
                           held=decision.held is not None, loop_closures_placed=placed, notices=tuple(notices))

    def add_loop_closure(self, stamp_i_ns: int, stamp_j_ns: int, R, t, covariance_standard=None, *,
                         arrival=None) -> Outcome:
        """The pose at ``stamp_j_ns`` in the robot frame at ``stamp_i_ns``: an edge, or nothing and the reason.

        A closure with a stamp ahead of the newest odometry is held (``Outcome.held``) and placed when the
        odometry reaches it (docs/design.md §5.3); one equal to a closure taken before is merged into it
        (``Outcome.duplicate``). ``arrival`` (any value, e.g. the node's arrival time) comes back in the
        :attr:`OptimizationRun.arrivals` of the run that includes this loop closure.
        """
        with self._lock:
            stamp_i, stamp_j = int(stamp_i_ns), int(stamp_j_ns)
            self._counts.loop_closure_received()
            problem = pose_problem(R, t) or covariance_problem(covariance_standard, need_definite=True)
            if problem is not None:
                self._counts.loop_closure_rejected(problem[0])
                return Outcome(False, *problem)
            R = se3.project_to_so3(np.asarray(R, dtype=float))
            t = np.array(t, dtype=float)
            cov = None if covariance_standard is None else np.array(covariance_standard, dtype=float)
            same = self._intake.duplicate_of(stamp_i, stamp_j, R, t, cov)
            if same is not None:
                self._counts.events["loop_closures_duplicate"] += 1
                return Outcome(True, detail=f"the same as {same} taken before: merged into it", duplicate=True)
            latest = self._keyframes.latest
            newest = None if latest is None else latest.stamp_ns
            if self._intake.enabled and self._intake.ahead(stamp_i, stamp_j, newest):
                outcome, evicted = self._intake.hold(HeldLoopClosure(stamp_i, stamp_j, R, t, cov, arrival), newest)
                notices = []
                for closure in evicted:
                    self._counts.loop_closure_rejected(Reason.HOLD_OVERFLOW)
                    notices.append(Notice(Reason.HOLD_OVERFLOW.value, (
                        f"held loop closure t_i {stamp_text(closure.stamp_i)}, t_j {stamp_text(closure.stamp_j)} "
                        f"rejected: loop_closure_hold_max_count reached and it is the furthest ahead")))
                if outcome.accepted:
                    self._counts.events["loop_closures_held_total"] += 1
                else:
                    self._counts.loop_closure_rejected(outcome.reason)
                return replace(outcome, notices=tuple(notices))
            return self._place(stamp_i, stamp_j, R, t, cov, arrival)

    def complete_input(self) -> tuple[int, list[Outcome]]:
        """The end of the input (the node's ``~/optimize``, a replay's last step): the pending keyframes sealed
        and the newest odometry sample made one (:meth:`KeyframeGraph.seal_pending`), then every held loop
        closure placed (:meth:`flush_held_loop_closures`). ``(keyframes sealed, the held closures' outcomes)``."""
        with self._lock:
            sealed = self._keyframes.seal_pending()
        return sealed, self.flush_held_loop_closures()

    def flush_held_loop_closures(self) -> list[Outcome]:
        """Place every held loop closure now, against the odometry there is (e.g. at the end of the input: a
        stamp up to ``stamp_tolerance_s`` after the newest odometry takes its last sample, later ones are
        rejected as unmatched). Their outcomes, in stamp order."""
        with self._lock:
            return [self._place(h.stamp_i, h.stamp_j, h.R, h.t, h.covariance, h.arrival)
                    for h in self._intake.take_all()]

    def _place(self, stamp_i: int, stamp_j: int, R, t, covariance, arrival) -> Outcome:
        """Match and add a loop closure (checked); count it (under the lock)."""
        outcome = self._keyframes.add_loop_closure(stamp_i, stamp_j, R, t, covariance)
        if outcome.accepted:
            self._counts.loop_closure_accepted()
            self._jobs.loop_closure_accepted(arrival)
            self._intake.remember(stamp_i, stamp_j, R, t, covariance)
        else:
            self._counts.loop_closure_rejected(outcome.reason)
        return outcome

    def _place_held(self, notices: list[Notice]) -> tuple[int, int]:
        """After odometry: place the held loop closures it reached, reject those held too long. ``(edges added,
        keyframes sealed)``; what was rejected goes to ``notices``."""
        latest = self._keyframes.latest
        if latest is None or not self._intake.held:
            return 0, 0
        placeable, expired = self._intake.due(latest.stamp_ns)
        for closure in expired:
            self._counts.loop_closure_rejected(Reason.HOLD_EXPIRED)
            notices.append(Notice(Reason.HOLD_EXPIRED.value, (
                f"held loop closure t_i {stamp_text(closure.stamp_i)}, t_j {stamp_text(closure.stamp_j)} rejected: "
                f"more than loop_closure_hold_max_s ({self._config.loop_closure_hold_max_s} s) ahead of the first "
                f"odometry")))
        placed = sealed = 0
        for closure in placeable:
            outcome = self._place(closure.stamp_i, closure.stamp_j, closure.R, closure.t, closure.covariance,
                                  closure.arrival)
            sealed += outcome.keyframes_sealed
            if outcome.accepted:
                placed += 1
            else:
                notices.append(Notice(outcome.reason.value, f"held loop closure rejected: {outcome.detail}"))
        return placed, sealed

    # ============================================================ optimisation
    def optimization_due(self) -> bool:
        """Enough new loop closures for a run, and none running."""
        with self._lock:
            return self._jobs.due(self._keyframes.graph)

    def refinement_due(self) -> bool:
        """A refinement run is due (the last applied run was local, nothing else due or running:
        ``idle_refinement``)."""
        with self._lock:
            return self._jobs.refinement_due(self._keyframes.graph)

    def optimize_pending(self, force: bool = False, refinement: bool = False) -> OptimizationRun | None:
        """Run one optimisation if one is due (or, with ``force``, whenever the graph has two keyframes;
        ``refinement``: the refinement run, if it is due).

        ``None`` when nothing was run: nothing due, fewer than two keyframes, or a run going on another
        thread; also for a refinement a loop closure interrupted (nothing applied, still due: the closure's run
        is due now). The optimisation runs without the lock; inputs taken meanwhile are carried over or
        coalesced into the next run (docs/design.md §5.5).
        """
        with self._lock:
            keyframes = self._keyframes
            job = self._jobs.start(keyframes.graph, force, keyframes.segment_ids(), len(keyframes.segments),
                                   refinement=refinement)
        if job is None:
            return None
        result = self._jobs.run(job)
        with self._lock:
            record = self._jobs.finish(job, result, self._keyframes)
            if record["status"] == STATUS_INTERRUPTED:
                return None
            snapshot = self._snapshot()
        m = job.num_edges
        initial = (_read_only(job.rotations), _read_only(job.translations))
        optimized = (_read_only(result.rotations), _read_only(result.translations)) if record["applied"] else initial
        return OptimizationRun(
            record=MappingProxyType(dict(record)), snapshot=snapshot, initial=initial, optimized=optimized,
            edges=(_read_only(job.graph.edge_i[:m]), _read_only(job.graph.edge_j[:m]),
                   _read_only(job.graph.edge_kinds[:m])),
            arrivals=job.arrivals)

    # ================================================================= reading
    def snapshot(self) -> Snapshot:
        """The latest state."""
        with self._lock:
            return self._snapshot()

    def _snapshot(self) -> Snapshot:
        keyframes = self._keyframes
        g = keyframes.graph
        map_R, map_t = keyframes.map_to_odom()
        return Snapshot(
            stamps=_read_only(keyframes.stamps), rotations=_frozen(g.rotations), translations=_frozen(g.translations),
            odometry_rotations=_read_only(keyframes.odom_R), odometry_translations=_read_only(keyframes.odom_t),
            edge_i=_read_only(g.edge_i), edge_j=_read_only(g.edge_j), edge_kinds=_read_only(g.edge_kinds),
            edge_in_use=_read_only(g.edge_weights > 0), map_R=_frozen(map_R), map_t=_frozen(map_t),
            current=keyframes.current_pose())

    def current_pose(self) -> CurrentPose | None:
        """The corrected current pose (latest odometry on the corrected last keyframe); ``None`` before any."""
        with self._lock:
            return self._keyframes.current_pose()

    @property
    def num_keyframes(self) -> int:
        """Keyframes in the graph (sealed)."""
        with self._lock:
            return len(self._keyframes.sealed)

    def statistics(self) -> dict:
        """Counters and the last optimisation's figures, JSON-ready (:mod:`pgo_chordal.backend.statistics`)."""
        with self._lock:
            return statistics(self._keyframes, self._jobs, self._counts, self._config, self._intake, self._filter)

    def optimization_history(self) -> list[dict]:
        """The record of every run so far (:attr:`OptimizationRun.record`), oldest first."""
        with self._lock:
            return [dict(r) for r in self._jobs.history]

    def graph_copy(self) -> PoseGraph:
        """A copy of the graph at the current estimate (rejected loop closures with weight 0)."""
        with self._lock:
            return self._keyframes.graph.copy()

    def save(self, directory) -> SavedGraph:
        """Write ``graph.g2o`` and ``trajectory.tum`` of the current state into ``directory``
        (:mod:`pgo_chordal.backend.files`)."""
        with self._lock:
            graph, stamps = self._keyframes.graph.copy(), self._keyframes.stamps
        return save_graph(directory, graph, stamps)

    # ============================================================= checkpoints
    def checkpoint_state(self) -> tuple[dict[str, np.ndarray], dict]:
        """Everything :meth:`from_checkpoint` needs to go on as if never stopped: ``(arrays, meta)``.

        Arrays (copies): the graph, the sealed then pending keyframes, the odometry history and segments, the
        held loop closures and those taken (for duplicates). ``meta``
        (JSON-ready): format and version, the configuration, the counters, the optimisation records and
        state, the odometry sample held for the spike decision. A job running now is recorded as not run: a
        resumed back-end re-runs it from the same warm start, the current estimate (docs/design.md §5.8,
        :mod:`pgo_chordal.backend.checkpoint_state`).
        """
        with self._lock:
            keyframes = self._keyframes
            arrays = {**keyframes.state(), **self._intake.state()}
            meta = {
                "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": config_json(self._config),
                "keyframes_sealed": len(keyframes.sealed), "keyframes_pending": len(keyframes.pending),
                "last_odometry_stamp_ns": self._filter.last_stamp_ns,  # the last taken (held for the spike test too)
                **self._counts.state(), **self._jobs.state(), "discontinuities": self._filter.state(),
            }
            return arrays, meta

    def config_differences(self, meta: dict) -> list[str]:
        """The configuration fields whose value in checkpoint ``meta`` differs from this back-end's."""
        return config_differences(self._config, meta)

    @classmethod
    def from_checkpoint(cls, arrays, meta: dict, config: BackendConfig | None = None) -> PoseGraphBackend:
        """A back-end in the state :meth:`checkpoint_state` recorded; raise :class:`PgoError` if inconsistent.

        ``config`` is this run's configuration (default: the checkpoint's own); see :meth:`config_differences`.
        """
        check_header(meta)
        backend = cls(config_from_meta(meta) if config is None else config)
        try:
            backend._keyframes.restore(arrays, int(meta["keyframes_sealed"]), int(meta["keyframes_pending"]))
            backend._jobs.restore(meta, backend._keyframes.graph)
            backend._counts.restore(meta)
            backend._intake.restore(arrays)
            backend._filter.restore(meta.get("discontinuities"), backend._keyframes.latest)
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise PgoError(f"inconsistent checkpoint: {type(exc).__name__}: {exc}") from None
        return backend
