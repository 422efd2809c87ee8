"""The back-end's facade, :class:`PoseGraphBackend`: the node's logic without ROS, behind one small API.

Feed it plain values (docs/design.md §5.1: integer-nanosecond stamps, poses ``(R, t)``,
standard-parametrisation covariances or ``None``): :meth:`~PoseGraphBackend.add_odometry`,
:meth:`~PoseGraphBackend.add_loop_closure`. Ask it to run what is due:
:meth:`~PoseGraphBackend.optimize_pending` returns an immutable :class:`OptimizationRun` (the run
record and the :class:`Snapshot` of the state it left) or ``None``. Read the latest state with
:meth:`~PoseGraphBackend.snapshot`, :meth:`~PoseGraphBackend.current_pose` and
:meth:`~PoseGraphBackend.statistics`; write files with :meth:`~PoseGraphBackend.save`; stop and
go on with :meth:`~PoseGraphBackend.checkpoint_state` / :meth:`~PoseGraphBackend.from_checkpoint`.

Thread safety: every method may be called from any thread. One lock, internal, guards the state;
the optimisation itself runs without it, so inputs are taken while a run is going (docs/design.md
§5.5). The parts: :mod:`~pgo_chordal.backend.config` (settings), :mod:`~pgo_chordal.backend.keyframes`
(graph, keyframes, stamp matching), :mod:`~pgo_chordal.backend.covariance`,
:mod:`~pgo_chordal.backend.jobs` (optimisation and the gate), :mod:`~pgo_chordal.backend.statistics`,
:mod:`~pgo_chordal.backend.checkpoint_state` and :mod:`~pgo_chordal.backend.files`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass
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
from pgo_chordal.backend.files import SavedGraph, save_graph
from pgo_chordal.backend.inputs import CurrentPose, Outcome
from pgo_chordal.backend.jobs import Jobs
from pgo_chordal.backend.keyframes import KeyframeGraph
from pgo_chordal.backend.statistics import Counts, statistics
from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.graph import PoseGraph

__all__ = ["OptimizationRun", "PoseGraphBackend", "Snapshot"]


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array)  # a copy
    array.setflags(write=False)
    return array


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
        self._jobs = Jobs(self._config, self._counts.events, self._counts.loop_closures_rejected)

    @property
    def config(self) -> BackendConfig:
        return self._config

    # ================================================================== inputs
    def add_odometry(self, stamp_ns: int, R, t, covariance_standard=None) -> Outcome:
        """One cumulative odometry pose ``odom_T_base`` at ``stamp_ns``; an accepted one carries the current pose."""
        with self._lock:
            outcome = self._keyframes.add_odometry(int(stamp_ns), R, t, covariance_standard)
            self._counts.odometry(outcome.accepted, outcome.reason)
            return outcome

    def add_loop_closure(self, stamp_i_ns: int, stamp_j_ns: int, R, t, covariance_standard=None, *,
                         arrival=None) -> Outcome:
        """The pose at ``stamp_j_ns`` in the robot frame at ``stamp_i_ns``: an edge, or nothing and the reason.

        ``arrival`` (any value, e.g. the node's arrival time) comes back in the :attr:`OptimizationRun.arrivals`
        of the run that includes this loop closure.
        """
        with self._lock:
            outcome = self._keyframes.add_loop_closure(int(stamp_i_ns), int(stamp_j_ns), R, t, covariance_standard)
            self._counts.loop_closure(outcome.accepted, outcome.reason)
            if outcome.accepted:
                self._jobs.loop_closure_accepted(arrival)
            return outcome

    # ============================================================ optimisation
    def optimization_due(self) -> bool:
        """Enough new loop closures for a run, and none running."""
        with self._lock:
            return self._jobs.due(self._keyframes.graph)

    def optimize_pending(self, force: bool = False) -> OptimizationRun | None:
        """Run one optimisation if one is due (or, with ``force``, whenever the graph has two keyframes).

        ``None`` when nothing was run: nothing due, fewer than two keyframes, or a run going on another
        thread. The optimisation runs without the lock; inputs taken meanwhile are carried over or
        coalesced into the next run (docs/design.md §5.5).
        """
        with self._lock:
            job = self._jobs.start(self._keyframes.graph, force)
        if job is None:
            return None
        result = self._jobs.run(job)
        with self._lock:
            record = self._jobs.finish(job, result, self._keyframes)
            snapshot = self._snapshot()
        m = job.num_edges
        initial = (_frozen(job.rotations), _frozen(job.translations))
        optimized = (_frozen(result.rotations), _frozen(result.translations)) if record["applied"] else initial
        return OptimizationRun(
            record=MappingProxyType(dict(record)), snapshot=snapshot, initial=initial, optimized=optimized,
            edges=(_frozen(job.graph.edge_i[:m]), _frozen(job.graph.edge_j[:m]), _frozen(job.graph.edge_kinds[:m])),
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
            stamps=_frozen(keyframes.stamps), rotations=_frozen(g.rotations), translations=_frozen(g.translations),
            odometry_rotations=_frozen(keyframes.odom_R), odometry_translations=_frozen(keyframes.odom_t),
            edge_i=_frozen(g.edge_i), edge_j=_frozen(g.edge_j), edge_kinds=_frozen(g.edge_kinds),
            edge_in_use=_frozen(g.edge_weights > 0), map_R=_frozen(map_R), map_t=_frozen(map_t),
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
            return statistics(self._keyframes, self._jobs, self._counts, self._config)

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

        Arrays (copies): the graph, the sealed then pending keyframes and the odometry history. ``meta``
        (JSON-ready): format and version, the configuration, the counters, the optimisation records and
        state. A job running now is recorded as not run: a resumed back-end re-runs it from the same warm
        start, the current estimate (docs/design.md §5.8, :mod:`pgo_chordal.backend.checkpoint_state`).
        """
        with self._lock:
            keyframes = self._keyframes
            arrays = keyframes.state()
            meta = {
                "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": config_json(self._config),
                "keyframes_sealed": len(keyframes.sealed), "keyframes_pending": len(keyframes.pending),
                "last_odometry_stamp_ns": None if keyframes.latest is None else keyframes.latest.stamp_ns,
                **self._counts.state(), **self._jobs.state(),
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
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise PgoError(f"inconsistent checkpoint: {type(exc).__name__}: {exc}") from None
        return backend
