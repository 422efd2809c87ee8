"""The back-end's counters and its statistics dictionary (the diagnostics' back-end half).

:class:`Counts` holds the event counters and the rejections per :class:`~pgo_chordal.core.errors.Reason`
(keyed by its value, the diagnostics key); :func:`statistics` reads them with the graph, the
keyframes and the optimisation records into one JSON-ready dictionary.
:func:`pgo_chordal.backend.bookkeeping.node_statistics` folds the node's own counts into it; the keys
are listed in docs/ros_interface.md.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict

import numpy as np

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.discontinuities import CAUSES, DiscontinuityFilter
from pgo_chordal.backend.intake import LoopClosureIntake
from pgo_chordal.backend.jobs import Jobs
from pgo_chordal.backend.keyframes import EDGE_KIND_BRIDGE, KeyframeGraph
from pgo_chordal.core.errors import Reason
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY

__all__ = ["Counts", "statistics"]


class Counts:
    """Event counters (``events``) and rejections per reason and input."""

    def __init__(self) -> None:
        self.events: Counter[str] = Counter()
        self.odometry_rejected: Counter[str] = Counter()
        self.loop_closures_rejected: Counter[str] = Counter()

    def odometry(self, accepted: bool, reason: Reason) -> None:
        self.events["odometry_received"] += 1
        if not accepted:
            self.odometry_rejected[reason.value] += 1

    def loop_closure_received(self) -> None:
        self.events["loop_closures_received"] += 1

    def loop_closure_accepted(self) -> None:
        """Placed: an edge (maybe after being held)."""
        self.events["loop_closures_accepted"] += 1

    def loop_closure_rejected(self, reason: Reason) -> None:
        self.loop_closures_rejected[Reason(reason).value] += 1

    def state(self) -> dict:
        """JSON-ready (checkpoint ``meta``)."""
        return {"counts": dict(self.events), "odometry_rejected": dict(self.odometry_rejected),
                "loop_closures_rejected": dict(self.loop_closures_rejected)}

    def restore(self, meta: dict) -> None:
        self.events.clear()
        self.events.update(meta["counts"])
        self.odometry_rejected.clear()
        self.odometry_rejected.update(meta["odometry_rejected"])
        self.loop_closures_rejected.clear()
        self.loop_closures_rejected.update(meta["loop_closures_rejected"])


def statistics(keyframes: KeyframeGraph, jobs: Jobs, counts: Counts, config: BackendConfig,
               intake: LoopClosureIntake, discontinuities: DiscontinuityFilter) -> dict:
    """Counters and the last optimisation's figures, JSON-ready (call under the back-end's lock).

    Loop closures: ``loop_closures_received`` = ``loop_closures_accepted`` (edges in use) +
    ``loop_closures_rejected`` + ``loop_closures_duplicate`` (merged into one taken before) +
    ``loop_closures_held`` (now; ``loop_closures_held_total`` were ever held).
    """
    graph = keyframes.graph
    kinds = graph.edge_kinds
    history = jobs.history
    last = history[-1] if history else None
    events = counts.events
    causes = Counter(segment.cause for segment in keyframes.segments[1:])
    return {
        "keyframes": graph.num_vertices,
        "keyframes_pending": len(keyframes.pending),
        "keyframes_inserted": events["keyframes_inserted"],
        "edges": graph.num_edges,
        "odometry_edges": int(np.count_nonzero(kinds == EDGE_KIND_ODOMETRY)),
        "loop_closure_edges": int(np.count_nonzero(kinds == EDGE_KIND_LOOP_CLOSURE)),
        "odometry_received": events["odometry_received"],
        "odometry_rejected": sum(counts.odometry_rejected.values()),
        "odometry_rejected_by_reason": dict(counts.odometry_rejected),
        "loop_closures_received": events["loop_closures_received"],
        "loop_closures_accepted": events["loop_closures_accepted"],
        "loop_closures_rejected": sum(counts.loop_closures_rejected.values()),
        "loop_closures_rejected_by_reason": dict(counts.loop_closures_rejected),
        "loop_closures_pending": jobs.loop_closures_pending,
        "loop_closures_held": len(intake.held),
        "loop_closures_held_total": events["loop_closures_held_total"],
        "loop_closures_duplicate": events["loop_closures_duplicate"],
        "odometry_segments": len(keyframes.segments),
        "odometry_segments_by_cause": {cause: causes[cause] for cause in CAUSES if causes[cause]},
        "odometry_held": int(discontinuities.suspect is not None),
        "bridge_edges": int(np.count_nonzero(kinds == EDGE_KIND_BRIDGE)),
        "edges_isolated": events["edges_isolated"],
        "loop_closure_stamps_compensated": events["loop_closure_stamps_compensated"],
        "loop_closure_stamps_uncompensated": events["loop_closure_stamps_uncompensated"],
        "odometry_history_samples": len(keyframes.odometry),
        "odometry_history_dropped": keyframes.odometry.dropped,
        "default_covariances_used": events["default_covariances_used"],
        "optimizations": events["optimizations"],
        "optimizations_fatal": events["optimizations_fatal"],
        "refinements": events["refinements"],
        "refinements_interrupted": events["refinements_interrupted"],
        "refinement_process_failures": events["refinement_process_failures"],
        "optimization_running": jobs.running is not None,
        "optimization_seconds": [r["seconds"] for r in history if r["applied"] and not r.get("refinement")],
        "last_optimization": None if last is None else dict(last),
        "last_iterations": None if last is None else last["iterations"],
        "last_initial_chi2": None if last is None else last["initial_chi2"],
        "last_final_chi2": None if last is None else last["final_chi2"],
        "last_seconds": None if last is None else last["seconds"],
        "config": asdict(config),
    }
