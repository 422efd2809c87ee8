"""Optimisation jobs: when a run is due, its snapshot, the run (with the consistency gate), applying it.

A run has three steps (docs/design.md §5.5): :meth:`Jobs.start` takes the snapshot under the
back-end's lock -- the solver's own copy of the graph, grown by the edges added since the last
run so the one :class:`~pgo_chordal.core.solver.Optimizer` keeps its cached projected
information, and the current estimate as the warm start; :meth:`Jobs.run` optimises it without
the lock; :meth:`Jobs.finish` applies the result under the lock (keyframes sealed meanwhile are
carried over by odometry, loop closures accepted meanwhile stay pending, so any number of them
are coalesced into one next run). Only one job runs at a time; a fatal or non-finite result, or
an exception in the optimiser, leaves the estimate unchanged and is counted.

With ``consistency_gate`` a run whose snapshot holds loop closures not yet gated follows
:func:`pgo_chordal.core.consistency.optimize_with_gate` (§5.6); its rejections are applied with
the result, never by a fatal run: the edge stays in the graph with weight 0, the closure moves
from ``loop_closures_accepted`` to ``loop_closures_rejected_by_reason["inconsistent"]``, and a
closure is gated once.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.keyframes import KeyframeGraph
from pgo_chordal.core.consistency import GateResult, optimize_with_gate
from pgo_chordal.core.errors import PgoError, Reason
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, PoseGraph
from pgo_chordal.core.solver import STATUS_FATAL, OptimizationResult, Optimizer

__all__ = ["Jobs", "OptimizationJob"]


@dataclass
class OptimizationJob:
    """A snapshot to optimise off the lock: the solver's graph and the warm start."""

    sequence: int
    graph: PoseGraph = field(repr=False)
    rotations: np.ndarray = field(repr=False)
    translations: np.ndarray = field(repr=False)
    num_vertices: int
    num_edges: int
    loop_closures_coalesced: int
    """Loop closures accepted since the previous snapshot (all handled by this one run)."""
    arrivals: tuple = ()
    """The tags given with those loop closures (the node's arrival times), in acceptance order."""
    gate_candidates: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    """Edge indices of the loop closures the consistency gate decides on in this run."""
    gate: GateResult | None = field(default=None, repr=False)
    """The gate's decisions, set by :meth:`Jobs.run` (``None``: not gated)."""
    run_seconds: float = 0.0
    """Wall time of :meth:`Jobs.run` (includes the information projection of new edges)."""


class Jobs:
    """The optimisation state: the solver and its graph, the job running, the pending loop closures, the records."""

    def __init__(self, config: BackendConfig, counts: Counter, loop_closures_rejected: Counter) -> None:
        self.config = config
        self._counts = counts  # the back-end's event counters (statistics), shared
        self._loop_rejected = loop_closures_rejected
        self._optimizer = Optimizer(config.solver_options())
        self._solver_graph = PoseGraph()  # the optimiser's mirror: touched only while no job runs
        self._synced_weights_version = -1  # live graph's edge_weights_version last copied to the mirror
        self.edges_gated = 0  # edges [0, edges_gated) were offered to the consistency gate (or predate it)
        self.running: OptimizationJob | None = None
        self.sequence = 0
        self.loop_closures_pending = 0  # accepted since the last snapshot
        self.requested = False  # a run is due without new loop closures (a resumed forced run)
        self.history: list[dict] = []
        self._arrivals: list = []

    def loop_closure_accepted(self, arrival=None) -> None:
        self.loop_closures_pending += 1
        if arrival is not None:
            self._arrivals.append(arrival)

    def due(self, graph: PoseGraph) -> bool:
        """True when a run should start now: enough new loop closures (or a request) and none running."""
        if self.running is not None or graph.num_vertices < 2:
            return False
        return self.requested or self.loop_closures_pending >= self.config.loop_closures_per_optimization

    def start(self, graph: PoseGraph, force: bool = False) -> OptimizationJob | None:
        """Snapshot for a run, or ``None`` when one is running or (unless ``force``) none is due."""
        if self.running is not None or graph.num_vertices < 2:
            return None
        if not (force or self.due(graph)):
            return None
        self._sync_solver_graph(graph)
        self.sequence += 1
        candidates = np.zeros(0, dtype=np.int64)
        if self.config.consistency_gate:
            new = np.arange(self.edges_gated, graph.num_edges)
            candidates = new[(graph.edge_kinds[new] == EDGE_KIND_LOOP_CLOSURE) & (graph.edge_weights[new] > 0)]
        job = OptimizationJob(
            sequence=self.sequence, graph=self._solver_graph,
            rotations=graph.rotations.copy(), translations=graph.translations.copy(),
            num_vertices=graph.num_vertices, num_edges=graph.num_edges,
            loop_closures_coalesced=self.loop_closures_pending, arrivals=tuple(self._arrivals),
            gate_candidates=candidates)
        self.loop_closures_pending = 0
        self._arrivals = []
        self.requested = False
        self.running = job
        return job

    def _sync_solver_graph(self, live: PoseGraph) -> None:
        """Append to the solver's graph what the live graph gained since the last run."""
        mirror = self._solver_graph
        for k in range(mirror.num_vertices, live.num_vertices):
            mirror.add_vertex(k, live.rotations[k], live.translations[k], fixed=bool(live.fixed[k]))
        for e in range(mirror.num_edges, live.num_edges):
            edge = live.edge(e)
            mirror.add_edge(edge.i, edge.j, edge.rotation, edge.translation, edge.information, kind=edge.kind)
        # the weights the gate set on the mirror are copied to the live graph only when the run is applied,
        # so after an unusable run the mirror is reset from the live graph (any difference is copied)
        if live.edge_weights_version != self._synced_weights_version or not np.array_equal(
                live.edge_weights, mirror.edge_weights):
            differs = np.flatnonzero(live.edge_weights != mirror.edge_weights)
            for w in np.unique(live.edge_weights[differs]):
                mirror.set_edge_weight(differs[live.edge_weights[differs] == w], float(w))
            self._synced_weights_version = live.edge_weights_version

    def run(self, job: OptimizationJob) -> OptimizationResult:
        """Optimise the job's snapshot (no lock: any thread; touches only the job and the solver). Never raises."""
        start = time.perf_counter()
        config = self.config
        try:
            if not config.consistency_gate:
                return self._optimizer.optimize(job.graph, job.rotations, job.translations,
                                                options=config.solver_options())
            gated = optimize_with_gate(
                job.graph, config.solver_options(), job.gate_candidates, optimizer=self._optimizer,
                rotations=job.rotations, translations=job.translations, gate_options=config.gate_options())
            job.gate = gated.gate
            return gated.result
        except Exception as exc:  # a worker thread must report, not die
            return OptimizationResult(
                status=STATUS_FATAL, message=f"optimiser raised {type(exc).__name__}: {exc}",
                error=config.error_function, algorithm=config.solver, backend="",
                initial_chi2=float("nan"), final_chi2=float("nan"), initial_error_chi2=float("nan"),
                final_error_chi2=float("nan"), rotations=job.rotations, translations=job.translations)
        finally:
            job.run_seconds = time.perf_counter() - start

    def finish(self, job: OptimizationJob, result: OptimizationResult, keyframes: KeyframeGraph) -> dict:
        """Apply ``result`` to the live estimate (carrying over newer keyframes); returns the run record."""
        if job is not self.running:
            raise PgoError(f"job {job.sequence} is not the running job")
        self.running = None
        n = job.num_vertices
        usable = (result.status != STATUS_FATAL
                  and np.shape(result.rotations) == (n, 3, 3) and np.shape(result.translations) == (n, 3)
                  and np.all(np.isfinite(result.rotations)) and np.all(np.isfinite(result.translations))
                  and np.isfinite(result.final_chi2))
        carried = keyframes.graph.num_vertices - n
        if usable:
            keyframes.apply_estimate(result.rotations, result.translations)
            self._counts["optimizations"] += 1
            rejected = self._apply_gate(job, keyframes.graph)
        else:
            self._counts["optimizations_fatal"] += 1
            rejected = np.zeros(0, dtype=np.int64)
        record = {
            "sequence": job.sequence, "status": result.status if usable else STATUS_FATAL,
            "message": result.message, "applied": bool(usable), "iterations": result.num_iterations,
            "initial_chi2": float(result.initial_chi2), "final_chi2": float(result.final_chi2),
            "seconds": result.total_seconds, "wall_seconds": job.run_seconds,
            "keyframes": n, "edges": job.num_edges,
            "loop_closures_coalesced": job.loop_closures_coalesced, "keyframes_carried_over": carried,
            "loop_closures_gated": int(job.gate_candidates.size) if usable else 0,
            "loop_closures_rejected": int(rejected.size), "rejected_edges": rejected.tolist(),
            "wall_time": time.time(),
        }
        self.history.append(record)
        return record

    def _apply_gate(self, job: OptimizationJob, graph: PoseGraph) -> np.ndarray:
        """After an applied run: disable the loop closures the gate rejected (live graph) and count them."""
        self.edges_gated = job.num_edges
        if job.gate is None or job.gate.rejected_indices.size == 0:
            return np.zeros(0, dtype=np.int64)
        rejected = job.gate.rejected_indices
        graph.set_edge_weight(rejected, 0.0)
        self._synced_weights_version = graph.edge_weights_version  # the mirror has them already
        self._counts["loop_closures_accepted"] -= int(rejected.size)
        self._loop_rejected[Reason.INCONSISTENT.value] += int(rejected.size)
        return rejected

    # ================================================================ checkpoints
    def state(self) -> dict:
        """The optimisation state, JSON-ready. A job running now is recorded as not run: its loop closures
        count as pending (and its sequence number is free again), so a resumed back-end re-runs it."""
        running = self.running
        return {
            "job_sequence": self.sequence - (running is not None),
            "loop_closures_pending": self.loop_closures_pending + (
                0 if running is None else running.loop_closures_coalesced),
            "optimization_requested": self.requested or (running is not None and running.loop_closures_coalesced == 0),
            "optimization_history": [dict(r) for r in self.history],
            "edges_gated": self.edges_gated,
        }

    def restore(self, meta: dict, graph: PoseGraph) -> None:
        """The state of :meth:`state` for the restored live ``graph`` (the solver's caches are rebuilt at the first
        run)."""
        self.edges_gated = int(meta.get("edges_gated", graph.num_edges))
        self._solver_graph = graph.copy()
        self._synced_weights_version = -1
        self.sequence = int(meta["job_sequence"])
        self.loop_closures_pending = int(meta["loop_closures_pending"])
        self.requested = bool(meta["optimization_requested"])
        self.history = [dict(r) for r in meta["optimization_history"]]
