"""Optimisation jobs: when a run is due, its snapshot, the run (with the consistency gate), applying it.

A run has three steps (docs/design.md §5.5): :meth:`Jobs.start` takes the snapshot under the
back-end's lock -- the solver's own copy of the graph, grown by the edges added since the last
run so the one :class:`~pgo_chordal.core.solver.Optimizer` keeps its cached projected
information, and the current estimate as the warm start; :meth:`Jobs.run` optimises it without
the lock; :meth:`Jobs.finish` applies the result under the lock (keyframes sealed meanwhile are
carried over by odometry, loop closures accepted meanwhile stay pending, so any number of them
are coalesced into one next run). Only one job runs at a time; a fatal or non-finite result, or
an exception in the optimiser, leaves the estimate unchanged and is counted.

The refinement run (``idle_refinement``, §5.11) gives way: a loop closure that makes a run due while it
goes interrupts it (:meth:`Jobs.loop_closure_accepted`), and it ends not applied, out of the history, counted
in ``refinements_interrupted``, still due once the closure's run is done. Its step runs in its own process
(``refinement_process``, :mod:`pgo_chordal.backend.refiner`), which the interrupt stops where it is: the
closure's run starts at once. In this process instead (the option off, or that process failed) the step
ends at the next phase of its iteration, so a closure waits for at most one phase of it (the whole graph's
analysis, when it grew), not the whole step.

With ``consistency_gate`` a run whose snapshot holds loop closures not yet gated follows
:func:`pgo_chordal.core.consistency.optimize_with_gate` (§5.6); its rejections are applied with
the result, never by a fatal run: the edge stays in the graph with weight 0, the closure moves
from ``loop_closures_accepted`` to ``loop_closures_rejected_by_reason["inconsistent"]``, and a
closure is gated once.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from pgo_chordal.backend import bridges
from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.keyframes import KeyframeGraph
from pgo_chordal.backend.refiner import RefinementProcess
from pgo_chordal.core.consistency import GateResult, optimize_with_gate, plain_stage_options
from pgo_chordal.core.errors import PgoError, Reason
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, PoseGraph
from pgo_chordal.core.incremental import IncrementalOptimizer
from pgo_chordal.core.solver import STATUS_FATAL, STATUS_INTERRUPTED, OptimizationResult, Optimizer

__all__ = ["Jobs", "OptimizationJob"]


def _usable(job: OptimizationJob, result: OptimizationResult) -> bool:
    """Whether a result can be applied: not fatal, of the snapshot's shape, finite."""
    n = job.num_vertices
    return bool(result.status != STATUS_FATAL
                and np.shape(result.rotations) == (n, 3, 3) and np.shape(result.translations) == (n, 3)
                and np.all(np.isfinite(result.rotations)) and np.all(np.isfinite(result.translations))
                and np.isfinite(result.final_chi2))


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
    isolated: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    """Edges disabled after a first, unusable attempt (the run was retried without them; docs/design.md §5.5)."""
    isolation: str = ""
    """Why: the first attempt's message and which edges were named."""
    segment_of_vertex: np.ndarray | None = field(default=None, repr=False)
    num_segments: int = 1
    released: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    """Bridge edges released for this run (reconnected odometry segments, :mod:`pgo_chordal.backend.bridges`)."""
    original: tuple | None = field(default=None, repr=False)
    """The warm start before the reconnected segments were moved (for a run again with the bridges)."""
    candidate_weights: np.ndarray | None = field(default=None, repr=False)
    refinement: bool = False
    """One whole-graph Gauss-Newton step after local runs, nothing new in it (``idle_refinement``)."""
    interrupt: threading.Event = field(default_factory=threading.Event, repr=False)
    """Set when a run became due while this refinement goes: it stops at the next phase."""
    fallback: str = ""
    """Why the refinement ran in this process, though it has its own (``refinement_process``)."""


class Jobs:
    """The optimisation state: the solver and its graph, the job running, the pending loop closures, the records."""

    def __init__(self, config: BackendConfig, counts: Counter, loop_closures_rejected: Counter) -> None:
        self.config = config
        self._counts = counts  # the back-end's event counters (statistics), shared
        self._loop_rejected = loop_closures_rejected
        self._optimizer = (IncrementalOptimizer(config.solver_options(), config.local_options()) if config.incremental
                           else Optimizer(config.solver_options()))
        # started at the first refinement
        self._refiner = RefinementProcess() if config.incremental and config.refinement_process else None
        # the mirror when a run was last applied: what changed since seeds the next incremental run
        self._applied_vertices = 0
        self._applied_edges = 0
        self._applied_weights = np.zeros(0)
        self._solver_graph = PoseGraph()  # the optimiser's mirror: touched only while no job runs
        self._synced_weights_version = -1  # live graph's edge_weights_version last copied to the mirror
        self.edges_gated = 0  # edges [0, edges_gated) were offered to the consistency gate (or predate it)
        self.running: OptimizationJob | None = None
        self.sequence = 0
        self.loop_closures_pending = 0  # accepted since the last snapshot
        self.requested = False  # a run is due without new loop closures (a resumed forced run)
        self.history: list[dict] = []
        self._arrivals: list = []
        self._refinement_due = False  # the last applied run was local (idle_refinement)

    def loop_closure_accepted(self, arrival=None) -> None:
        """Count an accepted loop closure (``arrival``: its tag, for the latency); one that makes a run due
        interrupts a refinement going on."""
        self.loop_closures_pending += 1
        if arrival is not None:
            self._arrivals.append(arrival)
        if self.loop_closures_pending >= self.config.loop_closures_per_optimization:
            self.interrupt_refinement()

    def interrupt_refinement(self) -> bool:
        """Interrupt the refinement going on, if one is (a run became due, the node shutting down); whether one
        was."""
        running = self.running
        if running is None or not running.refinement:
            return False
        running.interrupt.set()
        return True

    def due(self, graph: PoseGraph) -> bool:
        """True when a run should start now: enough new loop closures (or a request) and none running."""
        if self.running is not None or graph.num_vertices < 2:
            return False
        return self.requested or self.loop_closures_pending >= self.config.loop_closures_per_optimization

    def refinement_due(self, graph: PoseGraph) -> bool:
        """True when a refinement run should start now: the last applied run was local, and nothing else is due
        or running."""
        return (self._refinement_due and self.config.idle_refinement and self.running is None
                and graph.num_vertices >= 2 and not self.due(graph) and self.loop_closures_pending == 0)

    def start(self, graph: PoseGraph, force: bool = False, segment_of_vertex: np.ndarray | None = None,
              num_segments: int = 1, refinement: bool = False) -> OptimizationJob | None:
        """Snapshot for a run, or ``None`` when one is running or (unless ``force``) none is due.

        ``refinement``: the refinement run if one is due (:meth:`refinement_due`), else ``None``.

        ``segment_of_vertex`` (``(N,)``, with ``num_segments`` odometry segments): the bridges the run's new loop
        closures reconnect are released for it and the reconnected segments' warm start moved onto them
        (:mod:`pgo_chordal.backend.bridges`).
        """
        if self.running is not None or graph.num_vertices < 2:
            return None
        if refinement:
            if not self.refinement_due(graph):
                return None
        elif not (force or self.due(graph)):
            return None
        self._sync_solver_graph(graph)
        self.sequence += 1
        new = np.arange(self.edges_gated, graph.num_edges)
        new = new[(graph.edge_kinds[new] == EDGE_KIND_LOOP_CLOSURE) & (graph.edge_weights[new] > 0)]
        candidates = new if self.config.consistency_gate else np.zeros(0, dtype=np.int64)
        R, t = graph.rotations.copy(), graph.translations.copy()
        job = OptimizationJob(
            sequence=self.sequence, graph=self._solver_graph, rotations=R, translations=t,
            num_vertices=graph.num_vertices, num_edges=graph.num_edges,
            loop_closures_coalesced=self.loop_closures_pending, arrivals=tuple(self._arrivals),
            gate_candidates=candidates, segment_of_vertex=segment_of_vertex, num_segments=num_segments,
            original=(R, t), candidate_weights=graph.edge_weights[candidates].copy(), refinement=refinement)
        if segment_of_vertex is not None and num_segments > 1:
            bridge_plan = bridges.plan(graph, segment_of_vertex, num_segments, new, R, t)
            if bridge_plan.release.size:
                job.released = bridge_plan.release
                job.rotations, job.translations = bridge_plan.rotations, bridge_plan.translations
                self._solver_graph.set_edge_weight(job.released, 0.0)
        if isinstance(self._optimizer, IncrementalOptimizer):
            # a forced run (~/optimize, the end of the input) or the first after a restore: the whole graph
            # (also when released bridges moved whole segments of the warm start)
            whole = force or refinement or self._applied_vertices == 0 or job.released.size > 0
            self._optimizer.changed(None if whole else self._seeds())
        self.loop_closures_pending = 0
        self._arrivals = []
        self.requested = False
        self.running = job
        return job

    def _seeds(self) -> np.ndarray:
        """The mirror's vertices whose edges changed since the last applied run: new keyframes, the endpoints of new
        edges and of edges whose weight differs (the gate's, bridges', isolation's)."""
        mirror = self._solver_graph
        old = self._applied_edges
        reweighted = np.flatnonzero(mirror.edge_weights[:old] != self._applied_weights[:old])
        edges = np.concatenate([np.arange(old, mirror.num_edges), reweighted])
        return np.concatenate([np.arange(self._applied_vertices, mirror.num_vertices),
                               mirror.edge_i[edges], mirror.edge_j[edges]])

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
            mirror.set_edge_weight(differs, live.edge_weights[differs])
            self._synced_weights_version = live.edge_weights_version

    def run(self, job: OptimizationJob) -> OptimizationResult:
        """Optimise the job's snapshot (no lock: any thread; touches only the job and the solver). Never raises.

        An unusable first attempt (fatal, non-finite, or the optimiser raised) is retried once without the edges
        to blame (:meth:`_to_isolate`), which :meth:`finish` disables for good when the retry is usable.
        """
        start = time.perf_counter()
        try:
            result = self._attempt(job)
            if result.status == STATUS_INTERRUPTED:
                return result
            if job.released.size and not (_usable(job, result) and bridges.holds(
                    job.graph, job.segment_of_vertex, job.num_segments, job.released,
                    np.zeros(0, dtype=np.int64) if job.gate is None else job.gate.rejected_indices)):
                # the reconnecting closures did not hold: run again with the bridges, from the warm start
                why = f"the run was {result.status}" if not _usable(job, result) else "the gate rejected them"
                job.isolation = (f"released bridges {job.released.tolist()} for reconnecting loop closures, but {why}; "
                                 "run again with the bridges")
                self._reset_attempt(job)
                job.graph.set_edge_weight(job.released, 1.0)
                job.released = np.zeros(0, dtype=np.int64)
                job.rotations, job.translations = job.original
                result = self._attempt(job)
            if not _usable(job, result):
                suspects, named = self._to_isolate(job, result)
                if suspects.size:
                    job.isolated = suspects
                    which = "the edges it named" if named else "the loop closures added since the last applied run"
                    job.isolation += ("; " if job.isolation else "") + (
                        f"attempt {result.status}: {result.message}; retried without {which} {suspects.tolist()}")
                    self._reset_attempt(job)
                    job.graph.set_edge_weight(suspects, 0.0)
                    keep = ~np.isin(job.gate_candidates, suspects)
                    job.gate_candidates, job.candidate_weights = job.gate_candidates[keep], job.candidate_weights[keep]
                    result = self._attempt(job)
            return result
        finally:
            job.run_seconds = time.perf_counter() - start

    @staticmethod
    def _reset_attempt(job: OptimizationJob) -> None:
        """Undo what an attempt did to the mirror: the gate's rejections."""
        job.graph.set_edge_weight(job.gate_candidates, job.candidate_weights)
        job.gate = None

    def _attempt(self, job: OptimizationJob) -> OptimizationResult:
        config = self.config
        options = config.solver_options()
        interrupt = None
        if job.refinement:
            options = replace(options, max_iterations=1)
            interrupt = job.interrupt.is_set
            if self._refiner is not None and job.gate_candidates.size == 0:
                result = self._refined_elsewhere(job, options)
                if result is not None:
                    return result
        try:
            if not config.consistency_gate:
                return self._optimizer.optimize(job.graph, job.rotations, job.translations, options=options,
                                                interrupt=interrupt)
            gated = optimize_with_gate(
                job.graph, options, job.gate_candidates, optimizer=self._optimizer,
                rotations=job.rotations, translations=job.translations, gate_options=config.gate_options(),
                interrupt=interrupt)
            job.gate = gated.gate
            return gated.result
        except Exception as exc:  # a worker thread must report, not die
            return OptimizationResult.not_run(STATUS_FATAL, f"optimiser raised {type(exc).__name__}: {exc}", options,
                                              job.rotations, job.translations)

    def _refined_elsewhere(self, job: OptimizationJob, options) -> OptimizationResult | None:
        """The refinement's step in its own process (:mod:`pgo_chordal.backend.refiner`), taken as this process's
        optimizer's last run; ``None`` when that process cannot be used (counted once; the step is taken here)."""
        if self.config.consistency_gate:  # what optimize_with_gate runs without candidates
            options = plain_stage_options(options, self.config.gate_options())
        result = self._refiner.step(job.graph, job.rotations, job.translations, options, job.interrupt)
        if result is None:
            self._counts["refinement_process_failures"] += 1
            job.fallback = f"the refinement's process failed ({self._refiner.failure}): refined in this process"
            self._refiner = None
            return None
        if isinstance(self._optimizer, IncrementalOptimizer):
            self._optimizer.adopt(job.graph, result, options, "no seeds")
        return result

    def close(self) -> None:
        """End the refinement's process, if one runs (a later refinement starts it again)."""
        if self._refiner is not None:
            self._refiner.close()

    def _to_isolate(self, job: OptimizationJob, result: OptimizationResult) -> tuple[np.ndarray, bool]:
        """The edges to disable after an unusable attempt, and whether the solver named them: the edges whose terms
        are not finite (``suspect_edges``), else the loop closures added since the last applied run."""
        m = job.num_edges
        weights = job.graph.edge_weights[:m]
        named = np.asarray(result.suspect_edges, dtype=np.int64)
        named = named[(named >= 0) & (named < m)]
        named = named[weights[named] > 0]
        if named.size:
            return named, True
        new = np.arange(min(self.edges_gated, m), m)
        return new[(job.graph.edge_kinds[new] == EDGE_KIND_LOOP_CLOSURE) & (weights[new] > 0)], False

    def finish(self, job: OptimizationJob, result: OptimizationResult, keyframes: KeyframeGraph) -> dict:
        """Apply ``result`` to the live estimate (carrying over newer keyframes); returns the run record.

        An interrupted refinement is not applied and leaves no trace but its count: not in :attr:`history`, its
        sequence number free again, the refinement still due.
        """
        if job is not self.running:
            raise PgoError(f"job {job.sequence} is not the running job")
        self.running = None
        n = job.num_vertices
        if result.status == STATUS_INTERRUPTED:
            self.sequence -= 1
            self._counts["refinements_interrupted"] += 1
            return {"sequence": job.sequence, "status": STATUS_INTERRUPTED, "message": result.message,
                    "applied": False, "refinement": job.refinement, "keyframes": n, "edges": job.num_edges,
                    "wall_seconds": job.run_seconds}
        usable = _usable(job, result)
        carried = keyframes.graph.num_vertices - n
        isolated = job.isolated if usable else np.zeros(0, dtype=np.int64)
        if usable:
            keyframes.apply_estimate(result.rotations, result.translations)
            self._applied_vertices, self._applied_edges = n, job.num_edges
            self._counts["refinements" if job.refinement else "optimizations"] += 1
            self._isolate(isolated, keyframes.graph)
            if job.released.size:
                keyframes.graph.set_edge_weight(job.released, 0.0)
                self._synced_weights_version = keyframes.graph.edge_weights_version  # the mirror has them
                self._counts["bridges_released"] += int(job.released.size)
            rejected = self._apply_gate(job, keyframes.graph)
            self._applied_weights = keyframes.graph.edge_weights[:job.num_edges].copy()
            self._refinement_due = isinstance(self._optimizer, IncrementalOptimizer) and not self._optimizer.last.full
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
            "edges_isolated": isolated.tolist(), "isolation": job.isolation,
            "bridges_released": job.released.tolist() if usable else [],
            "refinement": job.refinement, "fallback": job.fallback,
            **self._local_record(),
            "wall_time": time.time(),
        }
        self.history.append(record)
        return record

    def _local_record(self) -> dict:
        """What the run optimised: the whole graph, or a region of it (incremental)."""
        if not isinstance(self._optimizer, IncrementalOptimizer):
            return {"local": False, "active_vertices": None, "local_rounds": 0, "local_tolerance": None,
                    "whole_because": "incremental is off"}
        last = self._optimizer.last
        return {"local": not last.full, "active_vertices": None if last.full else last.active_vertices,
                "local_rounds": last.rounds, "local_tolerance": None if last.full else last.tolerance,
                "whole_because": last.why if last.full else ""}

    def _isolate(self, edges: np.ndarray, graph: PoseGraph) -> None:
        """After a usable retry: disable the edges it ran without (live graph) and count them; a loop closure among
        them moves from ``loop_closures_accepted`` to ``loop_closures_rejected_by_reason["isolated"]``."""
        if edges.size == 0:
            return
        graph.set_edge_weight(edges, 0.0)
        self._synced_weights_version = graph.edge_weights_version  # the mirror has them already
        self._counts["edges_isolated"] += int(edges.size)
        closures = int(np.count_nonzero(graph.edge_kinds[edges] == EDGE_KIND_LOOP_CLOSURE))
        self._counts["loop_closures_accepted"] -= closures
        self._loop_rejected[Reason.ISOLATED.value] += closures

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
