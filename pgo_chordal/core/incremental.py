"""Incremental optimisation: after a change to a graph at its optimum, solve only where the optimum moved.

A loop closure (or a few new keyframes) changes the optimum of a large pose graph mostly near the
vertices it touches: the rest of the map is held by many earlier measurements and moves by less
than the noise. :class:`IncrementalOptimizer` finds that region and optimises it alone, the rest
held, instead of the whole graph:

1. **Active set.** The *seeds* (the vertices whose edges changed since the estimate was at the
   optimum: new keyframes, endpoints of new edges and of edges whose weight changed) and the vertices
   within :attr:`LocalOptions.hops` edges of them.
2. **Local solve.** The sub-graph of every edge touching the active set, with the vertices it reaches
   outside the set (the *boundary*) held, optimised to convergence with the same error, options and
   projected information (rows of the whole graph's, so nothing is projected twice).
3. **Boundary test.** The Gauss-Newton decrement of each boundary vertex over *all* its edges
   (:meth:`~pgo_chordal.core.solver.Optimizer.vertex_decrements`: the chi2 it would still give up if
   it moved alone). Vertices above :attr:`LocalOptions.relative_decrement_tolerance` times the
   whole graph's chi2 join the active set with their neighbours (within ``hops * 2^(round-1)``
   edges), and 2-3 repeat; none above: done.

The fixed point is the whole graph's: inside the set the gradient is zero (converged solve), on the
boundary each vertex's decrement is below the tolerance, and beyond it nothing changed since the
estimate was at the optimum. The region and so the cost depend on what the change moved, not on the
graph's size (an Ω(M) pass remains: masks over the edges and the whole graph's chi2, a few ms at
50 000 keyframes). When the set grows over :attr:`LocalOptions.full_fraction` of the vertices, or
after :attr:`LocalOptions.max_rounds` rounds, or when a local solve fails, the whole graph is
optimised as :class:`~pgo_chordal.core.solver.Optimizer` does.

This is the primal counterpart of iSAM2's fluid relinearisation (Kaess et al. 2012: re-eliminate only
the cliques whose variables moved more than a threshold): the test is on the cost's gradient where
the solve stopped, not on the step, and each local solve is a fresh sparse Cholesky of the active
set (no Bayes tree is kept). docs/design.md §5.7 gives the measurements.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.solver import STATUS_CONVERGED, STATUS_FATAL, OptimizationResult, Optimizer, SolverOptions

__all__ = ["IncrementalOptimizer", "LocalOptions", "adjacency", "grow"]


@dataclass(frozen=True)
class LocalOptions:
    """When the incremental optimisation is local, and how far it reaches."""

    relative_tolerance: float = 1e-7
    """A boundary vertex whose Gauss-Newton decrement is above this times the whole graph's chi2 (at the start of
    the run) joins the active set."""
    hops: int = 2
    """The active set starts as the seeds and the vertices within this many edges of them."""
    max_rounds: int = 12
    """Local solves before the whole graph is optimised instead."""
    full_fraction: float = 0.5
    """An active set over this fraction of the vertices: the whole graph is optimised instead."""
    carry_fraction: float = 0.1
    """Boundary vertices left with a decrement above this fraction of the tolerance are seeds of the next run too, so
    what each run leaves behind does not add up over many runs."""


def adjacency(num_vertices: int, edge_i: np.ndarray, edge_j: np.ndarray) -> sp.csr_matrix:
    """The graph's vertex adjacency (either direction), for :func:`grow`."""
    ones = np.ones(2 * edge_i.size)
    return sp.csr_matrix((ones, (np.concatenate([edge_i, edge_j]), np.concatenate([edge_j, edge_i]))),
                         shape=(num_vertices, num_vertices))


def grow(graph_adjacency: sp.csr_matrix, mask: np.ndarray, hops: int) -> np.ndarray:
    """``mask`` (``(N,)`` bool) and every vertex within ``hops`` edges of it.

    A breadth-first search limited to ``hops``: its work is the region it reaches, not the graph.
    """
    sources = np.flatnonzero(mask)
    if hops <= 0 or sources.size == 0:
        return mask.copy()
    distance = dijkstra(graph_adjacency, directed=True, indices=sources, unweighted=True, min_only=True,
                        limit=hops + 0.5)
    return np.isfinite(distance)


@dataclass
class _SubGraph:
    graph: PoseGraph
    vertices: np.ndarray  # the whole graph's index of each sub-graph vertex
    edges: np.ndarray  # the whole graph's index of each sub-graph edge
    free: np.ndarray  # (sub-graph vertices,) bool: in the active set (not held)


def _sub_graph(graph: PoseGraph, R: np.ndarray, t: np.ndarray, free: np.ndarray, held: np.ndarray,
               edges: np.ndarray) -> _SubGraph:
    """The sub-graph of ``edges``, their endpoints, ``free`` vertices not in ``held`` (``(N,)`` bools) unknown."""
    ei, ej = graph.edge_i[edges], graph.edge_j[edges]
    reached = np.zeros(graph.num_vertices, dtype=bool)
    reached[ei] = reached[ej] = True
    vertices = np.flatnonzero(reached)
    local = np.full(graph.num_vertices, -1, dtype=np.int64)
    local[vertices] = np.arange(vertices.size)
    is_free = free[vertices] & ~held[vertices]
    sub = PoseGraph.from_arrays(
        np.arange(vertices.size), R[vertices], t[vertices], ~is_free, local[ei], local[ej],
        graph.measurement_rotations[edges], graph.measurement_translations[edges], graph.information[edges],
        kinds=graph.edge_kinds[edges], weights=graph.edge_weights[edges])
    return _SubGraph(sub, vertices, edges, is_free)


@dataclass
class LocalRun:
    """What the last :meth:`IncrementalOptimizer.optimize` did."""

    full: bool = True
    """The whole graph was optimised (no seeds, the set grew too large, too many rounds, or a local solve failed)."""
    why: str = ""
    rounds: int = 0
    active_vertices: int = 0
    active_edges: int = 0
    boundary_max_decrement: float = 0.0
    history: list = field(default_factory=list)
    """Per round: (active vertices, sub-graph edges, iterations, boundary vertices above the tolerance)."""


class IncrementalOptimizer:
    """An :class:`~pgo_chordal.core.solver.Optimizer` that, given the changed vertices, optimises only where needed.

    Same interface as the optimizer (``options``, ``optimize``, ``robust_weights``), so the consistency gate
    (:func:`pgo_chordal.core.consistency.optimize_with_gate`) runs its stages on it. :meth:`changed` sets the
    seeds for the runs that follow; without seeds a run is the whole graph's.
    """

    def __init__(self, options: SolverOptions | None = None, local: LocalOptions | None = None) -> None:
        self.whole = Optimizer(options)
        self.local = local or LocalOptions()
        self._seeds: np.ndarray | None = None
        self._carried = np.zeros(0, dtype=np.int64)  # the last local run's boundary vertices still pulling
        self._radius = 0  # how far (edges) the last local run reached from its seeds
        self.last = LocalRun()

    @property
    def options(self) -> SolverOptions:
        return self.whole.options

    def changed(self, seeds: np.ndarray | None) -> None:
        """The vertices whose edges changed since the estimate was last at the optimum (``None``: unknown)."""
        self._seeds = None if seeds is None else np.unique(np.asarray(seeds, dtype=np.int64))

    def robust_weights(self, graph: PoseGraph, rotations, translations, *, options=None) -> np.ndarray:
        return self.whole.robust_weights(graph, rotations, translations, options=options)

    def optimize(self, graph: PoseGraph, rotations: np.ndarray | None = None,
                 translations: np.ndarray | None = None, callback=None, *,
                 options: SolverOptions | None = None) -> OptimizationResult:
        opts = options or self.whole.options
        R = np.array(graph.rotations if rotations is None else rotations, dtype=float)
        t = np.array(graph.translations if translations is None else translations, dtype=float)
        n = graph.num_vertices
        if self._seeds is None or opts.error not in ("chordal", "standard") or n == 0:
            return self._whole(graph, R, t, callback, opts, "no seeds" if self._seeds is None else "error")
        seeds = np.union1d(self._seeds, self._carried)
        seeds = seeds[(seeds >= 0) & (seeds < n)]
        if seeds.size == 0:
            return self._whole(graph, R, t, callback, opts, "no seeds")
        info12 = self.whole.information_12d(graph, opts.epsilon) if opts.error == "chordal" else None
        ei, ej = graph.edge_i, graph.edge_j
        held = np.zeros(n, dtype=bool)
        held[graph.gauge_indices()] = True
        active = np.zeros(n, dtype=bool)
        active[seeds] = True
        links = adjacency(n, ei, ej)
        # the last run's reach is the best guess of this one's: consecutive loop closures revisit alike places
        radius = max(self.local.hops, self._radius // 2)
        active = grow(links, active, radius)
        run = LocalRun(full=False)
        start = self.whole.chi2(graph, R, t, options=opts, information_12d=info12)
        tolerance = self.local.relative_tolerance * start[1]
        iterations, backend, status, message = [], "", STATUS_CONVERGED, ""
        carried = np.zeros(0, dtype=np.int64)
        while True:
            if run.rounds >= self.local.max_rounds:
                return self._whole(graph, R, t, callback, opts, f"{self.local.max_rounds} rounds", run)
            if np.count_nonzero(active) > self.local.full_fraction * n:
                return self._whole(graph, R, t, callback, opts, f"region over {self.local.full_fraction:g} "
                                   "of the vertices", run)
            edges = np.flatnonzero(active[ei] | active[ej])
            sub = _sub_graph(graph, R, t, active, held, edges)
            # a fresh optimizer per sub-graph: its cache is keyed by the graph's id, which a new sub-graph may reuse
            result = Optimizer(opts).optimize(sub.graph, callback=callback, options=opts,
                                              information_12d=None if info12 is None else info12[edges])
            if result.status == STATUS_FATAL:
                return self._whole(graph, R, t, callback, opts, f"local solve failed: {result.message}", run)
            backend, status, message = result.backend, result.status, result.message
            iterations += result.iterations
            moved = sub.vertices[sub.free]
            R[moved], t[moved] = result.rotations[sub.free], result.translations[sub.free]
            run.rounds += 1
            run.active_vertices, run.active_edges = int(np.count_nonzero(active)), int(edges.size)
            # the boundary, over all its edges: how much chi2 each vertex of it still holds back
            boundary = np.zeros(n, dtype=bool)
            boundary[sub.vertices[~sub.free]] = True
            boundary &= ~held
            check_edges = np.flatnonzero(boundary[ei] | boundary[ej])
            if check_edges.size == 0:
                run.history.append((run.active_vertices, run.active_edges, result.num_iterations, 0))
                break
            check = _sub_graph(graph, R, t, boundary, held, check_edges)
            decrement = self.whole.vertex_decrements(
                check.graph, check.graph.rotations, check.graph.translations, options=opts,
                information_12d=None if info12 is None else info12[check_edges])
            above = check.vertices[check.free & (decrement > tolerance)]
            carried = check.vertices[check.free & (decrement > self.local.carry_fraction * tolerance)]
            run.boundary_max_decrement = float(decrement.max(initial=0.0))
            run.history.append((run.active_vertices, run.active_edges, result.num_iterations, int(above.size)))
            if above.size == 0:
                break
            # the region grows from where the boundary still pulls, twice as far each round: a change that moves a
            # long stretch of the map is reached in a logarithmic number of rounds
            step = self.local.hops << (run.rounds - 1)
            grown = np.zeros(n, dtype=bool)
            grown[above] = True
            active |= grow(links, grown, step)
            radius += step
        self.last = run
        self._carried = carried
        self._radius = radius
        final = self.whole.chi2(graph, R, t, options=opts, information_12d=info12)
        return OptimizationResult(
            status=status, message=f"local ({run.rounds} rounds, {run.active_vertices} of {n} vertices): {message}",
            error=opts.error, algorithm=opts.algorithm, backend=backend,
            initial_chi2=start[0], final_chi2=final[0], initial_error_chi2=start[1], final_error_chi2=final[1],
            rotations=R, translations=t, iterations=iterations)

    def _whole(self, graph, R, t, callback, opts, why: str, run: LocalRun | None = None) -> OptimizationResult:
        self._carried = np.zeros(0, dtype=np.int64)
        self.last = LocalRun(full=True, why=why, rounds=0 if run is None else run.rounds,
                             history=[] if run is None else run.history)
        return self.whole.optimize(graph, R, t, callback, options=opts)
