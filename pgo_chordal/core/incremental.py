"""Incremental optimisation: after a change to a graph at its optimum, solve only where the optimum moved.

A loop closure (or a few new keyframes) changes the optimum of a large pose graph mostly near the
vertices it touches: the rest of the map is held by many earlier measurements. :class:`IncrementalOptimizer`
optimises a region around the change, the rest held, instead of the whole graph:

1. **Region.** The *seeds* (the vertices whose edges changed since the estimate was at the optimum: new
   keyframes, endpoints of new edges and of edges whose weight changed) and the vertices within ``r`` edges
   of them; ``r`` is half the previous run's reach (consecutive loop closures revisit alike places), at
   least :attr:`LocalOptions.hops`, halved while the region would be over :attr:`LocalOptions.full_fraction`
   of the graph.
2. **Local solve.** The sub-graph of every edge touching the region, the vertices it reaches outside the
   region (the *boundary*) held, with the same error, options and projected information (rows of the whole
   graph's, so nothing is projected twice): one Gauss-Newton step while the region grows; once it has stopped
   growing, on the same sub-graph (its factorisation's analysis kept) until an iteration changes the whole graph's
   chi2 by less than the boundary test's tolerance (step 3).
3. **Boundary test.** The Gauss-Newton decrement of each boundary vertex over *all* its edges
   (:meth:`~pgo_chordal.core.solver.Optimizer.vertex_decrements`: the chi2 it would give up moving alone).
   Vertices above the tolerance (:meth:`LocalOptions.tolerance`) times the whole graph's chi2 join the region with
   their neighbours as far again as the region reached, and 2-3 repeat; none above after the converged
   solve: done. Boundary vertices left above :attr:`LocalOptions.carry_fraction` of the tolerance seed the
   next run.

Only the region's vertices move, and every edge touching them is in its sub-graph, so the whole graph's
chi2 after the run is the one before plus the sub-graph's change; the one before is the last run's, updated
on the edges that changed since (:meth:`IncrementalOptimizer._start_chi2`), and the robust kernel's share and
weights come from the kernel's edges' own chi2, evaluated where their ends moved
(:meth:`IncrementalOptimizer._kernel_chi2`). The work is the region's (plus a few O(edges) array passes: masks,
the adjacency's extension, the comparison with the last run's estimate), not the graph's. A region over
:attr:`LocalOptions.full_fraction` of the vertices, :attr:`LocalOptions.max_rounds` rounds, or a failed local
solve make it a whole-graph run, as :class:`~pgo_chordal.core.solver.Optimizer` does.

The single-vertex decrement underestimates what moving a long stretch together would give (the stiff
low-frequency modes of a chain), so the estimate after a local run is near the batch optimum, not at it
(docs/design.md §5.11 gives the figures); a whole-graph run returns it there. This is the primal
counterpart of iSAM2's fluid relinearisation (Kaess et al. 2012: re-eliminate only the cliques whose
variables moved more than a threshold), with a fresh sparse Cholesky of the region each round instead of
a Bayes tree.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from pgo_chordal.core.arrays import differing_rows
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.robust import cost, resolve_delta, robust_edge_mask, weight
from pgo_chordal.core.solver import (
    STATUS_CONVERGED,
    STATUS_FATAL,
    STATUS_INTERRUPTED,
    OptimizationResult,
    Optimizer,
    SolverOptions,
)

__all__ = ["IncrementalOptimizer", "LocalOptions", "adjacency", "extend_adjacency", "grow"]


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
    loose_tolerance: float | None = None
    """The tolerance (in place of :attr:`relative_tolerance`) of the first change's run after a whole-graph run,
    tightened tenfold for each change after it down to :attr:`relative_tolerance`. For a caller that follows local
    runs with a whole-graph step (the back-end's refinement, docs/design.md §5.11): what a loose run leaves is a
    smooth deformation of the map that step removes, and changes with no such step between them do not pile it up.
    None: :attr:`relative_tolerance` for every run."""

    def tolerance(self, changes: int) -> float:
        """The relative tolerance of the run of the ``changes``-th change (0: the first) after a whole-graph run."""
        if self.loose_tolerance is None:
            return self.relative_tolerance
        return max(self.relative_tolerance, self.loose_tolerance * 10.0 ** -changes)


def adjacency(num_vertices: int, edge_i: np.ndarray, edge_j: np.ndarray) -> sp.csr_matrix:
    """The graph's vertex adjacency (either direction), for :func:`grow`."""
    ones = np.ones(2 * edge_i.size)
    return sp.csr_matrix((ones, (np.concatenate([edge_i, edge_j]), np.concatenate([edge_j, edge_i]))),
                         shape=(num_vertices, num_vertices))


def extend_adjacency(links: sp.csr_matrix, num_vertices: int, edge_i: np.ndarray, edge_j: np.ndarray) -> sp.csr_matrix:
    """``links`` (:func:`adjacency`) grown to ``num_vertices`` with the edges ``edge_i``, ``edge_j`` added.

    Each new entry goes after its row's others: copies of the entries, not the sort of all of them that
    :func:`adjacency` does (a graph that only grows adds a few edges between two runs).
    """
    n0 = links.shape[0]
    src, dst = np.concatenate([edge_i, edge_j]), np.concatenate([edge_j, edge_i])
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    indptr = np.concatenate([links.indptr, np.full(num_vertices - n0, links.indptr[-1])])
    indices = np.insert(links.indices, indptr[src + 1], dst)
    indptr = indptr + np.concatenate([[0], np.cumsum(np.bincount(src, minlength=num_vertices))])
    return sp.csr_matrix((np.ones(indices.size), indices, indptr), shape=(num_vertices, num_vertices))


def grow(graph_adjacency: sp.csr_matrix, mask: np.ndarray, hops: int) -> np.ndarray:
    """``mask`` (``(N,)`` bool) and every vertex within ``hops`` edges of it.

    A breadth-first search limited to ``hops``: it visits the region it reaches, not the graph.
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
    free: np.ndarray  # (sub-graph vertices,) bool: in the active set (not held)


def _sub_graph(graph: PoseGraph, R: np.ndarray, t: np.ndarray, free: np.ndarray, held: np.ndarray,
               edges: np.ndarray, weights: np.ndarray | None = None) -> _SubGraph:
    """The sub-graph of ``edges``, their endpoints, ``free`` vertices not in ``held`` (``(N,)`` bools) unknown;
    ``weights``: the edges' weights (default: the graph's)."""
    ei, ej = graph.edge_i[edges], graph.edge_j[edges]
    reached = np.zeros(graph.num_vertices, dtype=bool)
    reached[ei] = reached[ej] = True
    vertices = np.flatnonzero(reached)
    local = np.full(graph.num_vertices, -1, dtype=np.int64)
    local[vertices] = np.arange(vertices.size)
    is_free = free[vertices] & ~held[vertices]
    # every array a fresh gather of the graph's (checked when they entered it): handed over, not copied again
    sub = PoseGraph.of_indices(
        R[vertices], t[vertices], ~is_free, local[ei], local[ej], graph.measurement_rotations[edges],
        graph.measurement_translations[edges], graph.information[edges], graph.edge_kinds[edges],
        graph.edge_weights[edges] if weights is None else np.array(weights, dtype=float))
    return _SubGraph(sub, vertices, is_free)


def _edge_graph(graph: PoseGraph, R: np.ndarray, t: np.ndarray, edges: np.ndarray,
                weights: np.ndarray | None = None) -> PoseGraph:
    """The sub-graph of ``edges`` at ``(R, t)``, to evaluate them (no vertex held)."""
    every = np.ones(graph.num_vertices, dtype=bool)
    return _sub_graph(graph, R, t, every, ~every, edges, weights).graph


@dataclass
class LocalRun:
    """What the last :meth:`IncrementalOptimizer.optimize` did."""

    full: bool = True
    """The whole graph was optimised (no seeds, the set grew too large, too many rounds, or a local solve failed)."""
    why: str = ""
    rounds: int = 0
    active_vertices: int = 0
    tolerance: float = 0.0
    """The relative tolerance of a local run's boundary test (:meth:`LocalOptions.tolerance`)."""


@dataclass
class _Chi2Memo:
    """The whole graph's chi2 without a kernel at the estimate a run returned, to start the next run from without a
    pass over every edge (a kernel's chi2 is this plus the kernel's edges' :func:`~pgo_chordal.core.robust.cost`
    less their own ``s``)."""

    graph: PoseGraph  # held: an id could be reused by another graph
    key: tuple  # the options the chi2 depends on
    rotations: np.ndarray
    translations: np.ndarray
    weights: np.ndarray
    chi2: tuple[float, float]  # (standard, optimised error's)
    runs: int = 0  # since it was computed over every edge


@dataclass
class _KernelMemo:
    """Each of the kernel's edges' ``s`` (:meth:`~pgo_chordal.core.solver.Optimizer.edge_chi2`) at the estimate
    :meth:`IncrementalOptimizer._kernel_chi2` last saw: what the kernel's weights and cost are functions of."""

    graph: PoseGraph  # held: an id could be reused by another graph
    key: tuple  # the options ``s`` depends on
    edges: np.ndarray  # the kernel's edges (the graph only grows: the next call's edges start with these)
    ends: np.ndarray  # (edges, 25): each edge's end poses and weight then
    chi2: np.ndarray


_EXACT_EVERY = 64
"""Runs between two whole-graph chi2 passes: the memo's sum of differences does not drift."""


def _plain_key(opts: SolverOptions) -> tuple:
    """What an edge's chi2 before any kernel depends on, besides the graph and the estimate."""
    return (opts.error, opts.epsilon, opts.robust_edges, opts.g2o_compatible)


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
        self._memo: _Chi2Memo | None = None
        self._kernel_memo: _KernelMemo | None = None
        self._links: tuple[PoseGraph, int, sp.csr_matrix] | None = None  # graph, its edges then, their adjacency
        self._changes = 0  # changes (calls of changed with seeds) since the last whole-graph run
        self._tolerance = self.local.tolerance(0)  # the relative tolerance of the runs of the last change
        self.last = LocalRun()

    @property
    def options(self) -> SolverOptions:
        return self.whole.options

    def changed(self, seeds: np.ndarray | None) -> None:
        """The vertices whose edges changed since the estimate was last at the optimum (``None``: unknown)."""
        self._seeds = None if seeds is None else np.unique(np.asarray(seeds, dtype=np.int64))
        if seeds is not None:
            # every run of one change (the gate's stages) with the same tolerance
            self._tolerance = self.local.tolerance(self._changes)
            self._changes += 1

    def robust_weights(self, graph: PoseGraph, rotations, translations, *, options=None) -> np.ndarray:
        """The whole graph's IRLS weights, from the kernel's edges only (a few percent of a drive's: the loop
        closures): an edge's weight is a function of its own ``s`` (:meth:`_kernel_chi2`)."""
        opts = options or self.whole.options
        weights = np.ones(graph.num_edges)
        if opts.robust_kernel == "none":
            return weights
        robust, s = self._kernel_chi2(graph, np.asarray(rotations, dtype=float),
                                      np.asarray(translations, dtype=float), opts)
        with np.errstate(all="ignore"):
            weights[robust] = weight(opts.robust_kernel, s, resolve_delta(opts.robust_kernel, opts.robust_delta))
        return weights

    def _kernel_chi2(self, graph: PoseGraph, R: np.ndarray, t: np.ndarray,
                     opts: SolverOptions) -> tuple[np.ndarray, np.ndarray]:
        """The kernel's edges (``opts.robust_edges``) and each one's ``s`` at ``(R, t)``: the last call's for the edges
        whose end poses and weight are the same, evaluated for the others. Whatever ran in between (a local run, a
        whole-graph one, another kernel's or none), only the edges whose ends moved are evaluated."""
        robust = np.flatnonzero(robust_edge_mask(graph.edge_kinds, opts.robust_edges))
        if robust.size == 0:
            return robust, np.zeros(0)
        ei, ej = graph.edge_i[robust], graph.edge_j[robust]
        ends = np.concatenate([R[ei].reshape(-1, 9), t[ei], R[ej].reshape(-1, 9), t[ej],
                               graph.edge_weights[robust, None]], axis=1)
        memo, key = self._kernel_memo, _plain_key(opts)
        known = 0
        if memo is not None and memo.graph is graph and memo.key == key and memo.edges.size <= robust.size \
                and np.array_equal(memo.edges, robust[: memo.edges.size]):
            known = memo.edges.size
        s = np.empty(robust.size)
        redo = np.arange(known, robust.size)
        if known:
            s[:known] = memo.chi2
            redo = np.concatenate([differing_rows(ends[:known], memo.ends), redo])
        if redo.size:
            edges = robust[redo]
            sub = _edge_graph(graph, R, t, edges)
            info12 = self.whole.information_12d(graph, opts.epsilon)[edges] if opts.error == "chordal" else None
            s[redo] = Optimizer(opts).edge_chi2(sub, sub.rotations, sub.translations, options=opts,
                                                information_12d=info12)
        self._kernel_memo = _KernelMemo(graph, key, robust, ends, s)
        return robust, s

    def _kernel_share(self, graph: PoseGraph, R: np.ndarray, t: np.ndarray, opts: SolverOptions) -> float:
        """What the options' kernel adds to the whole graph's chi2 at ``(R, t)``: ``sum(rho(s) - s)`` over its
        edges (0 without a kernel)."""
        if opts.robust_kernel == "none":
            return 0.0
        _, s = self._kernel_chi2(graph, R, t, opts)
        with np.errstate(all="ignore"):
            return float(np.sum(cost(opts.robust_kernel, s, resolve_delta(opts.robust_kernel, opts.robust_delta)) - s))

    def optimize(self, graph: PoseGraph, rotations: np.ndarray | None = None,
                 translations: np.ndarray | None = None, callback=None, *,
                 options: SolverOptions | None = None, interrupt=None) -> OptimizationResult:
        """As :meth:`Optimizer.optimize`, on a region around the seeds of :meth:`changed` when there are any.

        ``interrupt`` applies to a whole-graph run (the back-end's refinement); a local run is not interrupted.
        """
        opts = options or self.whole.options
        R = np.array(graph.rotations if rotations is None else rotations, dtype=float)
        t = np.array(graph.translations if translations is None else translations, dtype=float)
        n = graph.num_vertices
        if self._seeds is None or opts.error not in ("chordal", "standard") or n == 0:
            return self._whole(graph, R, t, callback, opts, "no seeds" if self._seeds is None else "error",
                               interrupt=interrupt)
        seeds = np.union1d(self._seeds, self._carried)
        seeds = seeds[(seeds >= 0) & (seeds < n)]
        if seeds.size == 0:
            return self._whole(graph, R, t, callback, opts, "no seeds", interrupt=interrupt)
        info12 = self.whole.information_12d(graph, opts.epsilon) if opts.error == "chordal" else None
        ei, ej = graph.edge_i, graph.edge_j
        held = np.zeros(n, dtype=bool)
        held[graph.gauge_indices()] = True
        seeded = np.zeros(n, dtype=bool)
        seeded[seeds] = True
        links = self._adjacency(graph)
        # the last run's reach is the best guess of this one's (consecutive loop closures revisit alike places), but
        # not one that makes this run the whole graph's: a short reach grows where it must
        radius = max(self.local.hops, self._radius // 2)
        active = grow(links, seeded, radius)
        while radius > self.local.hops and np.count_nonzero(active) > self.local.full_fraction * n:
            radius = max(self.local.hops, radius // 2)
            active = grow(links, seeded, radius)
        run = LocalRun(full=False, tolerance=self._tolerance)
        start = self._start_chi2(graph, R, t, opts, info12)
        tolerance = run.tolerance * start[1]
        probe = replace(opts, max_iterations=1)
        iterations, backend, status, message = [], "", STATUS_CONVERGED, ""
        carried = np.zeros(0, dtype=np.int64)
        change = [0.0, 0.0]  # of the whole graph's standard and optimised chi2
        settled = False  # the region stopped growing: its sub-graph is optimised to convergence
        settled_opts = opts
        while True:
            if not settled:
                if run.rounds >= self.local.max_rounds:
                    return self._whole(graph, R, t, callback, opts, f"{self.local.max_rounds} rounds", run)
                if np.count_nonzero(active) > self.local.full_fraction * n:
                    return self._whole(graph, R, t, callback, opts, f"region over {self.local.full_fraction:g} "
                                       "of the vertices", run)
                edges = np.flatnonzero(active[ei] | active[ej])
                sub = _sub_graph(graph, R, t, active, held, edges)
                # a fresh optimizer per sub-graph: its cache is keyed by the graph's id, which a new sub-graph may
                # reuse; the same one (and its factorisation's analysis) once the region has settled
                optimizer = Optimizer(opts)
                run.rounds += 1
            # while the region grows, one Gauss-Newton step a round: where the boundary still pulls is known after
            # the first step, and iterating a region to convergence only to grow it wastes the iterations
            result = optimizer.optimize(sub.graph, R[sub.vertices], t[sub.vertices], callback,
                                        options=settled_opts if settled else probe,
                                        information_12d=None if info12 is None else info12[edges])
            if result.status == STATUS_FATAL:
                return self._whole(graph, R, t, callback, opts, f"local solve failed: {result.message}", run)
            backend, status, message = result.backend, result.status, result.message
            iterations += result.iterations
            # only the region's vertices moved, and every edge touching them is in the sub-graph: the whole graph's
            # chi2 changed by as much as the sub-graph's
            change[0] += result.final_chi2 - result.initial_chi2
            change[1] += result.final_error_chi2 - result.initial_error_chi2
            moved = sub.vertices[sub.free]
            R[moved], t[moved] = result.rotations[sub.free], result.translations[sub.free]
            run.active_vertices = int(np.count_nonzero(active))
            # the boundary, over all its edges: how much chi2 each vertex of it still holds back
            boundary = np.zeros(n, dtype=bool)
            boundary[sub.vertices[~sub.free]] = True
            boundary &= ~held
            check_edges = np.flatnonzero(boundary[ei] | boundary[ej])
            above = carried = np.zeros(0, dtype=np.int64)
            if check_edges.size:
                check = _sub_graph(graph, R, t, boundary, held, check_edges)
                decrement = self.whole.vertex_decrements(
                    check.graph, check.graph.rotations, check.graph.translations, options=opts,
                    information_12d=None if info12 is None else info12[check_edges])
                above = check.vertices[check.free & (decrement > tolerance)]
                carried = check.vertices[check.free & (decrement > self.local.carry_fraction * tolerance)]
            if above.size == 0:
                if settled or status == STATUS_CONVERGED:
                    break
                settled = True
                # converged once an iteration changes the whole graph's chi2 by less than the boundary test ignores:
                # the sub-graph's own relative tolerance would iterate a region of a large graph on to changes a
                # thousand times below it (the refinement, not the region, removes what is left)
                region_chi2 = float(result.final_error_chi2)
                relative = 1.0 if region_chi2 <= tolerance else tolerance / region_chi2
                settled_opts = replace(opts, relative_chi2_tolerance=max(opts.relative_chi2_tolerance, relative))
                continue
            # the region grows from where the boundary still pulls, as far again as it reached: a change that moves a
            # long stretch of the map is reached in a logarithmic number of rounds
            step = radius  # the reach doubles
            grown = np.zeros(n, dtype=bool)
            grown[above] = True
            active |= grow(links, grown, step)
            radius += step
            settled = False
        self.last = run
        self._carried = carried
        self._radius = radius
        final = (start[0] + change[0], start[1] + change[1])
        self._remember(graph, R, t, opts, final, self._memo.runs + 1)
        return OptimizationResult(
            status=status, message=f"local ({run.rounds} rounds, {run.active_vertices} of {n} vertices): {message}",
            error=opts.error, algorithm=opts.algorithm, backend=backend,
            initial_chi2=start[0], final_chi2=final[0], initial_error_chi2=start[1], final_error_chi2=final[1],
            rotations=R, translations=t, iterations=iterations)

    def _adjacency(self, graph: PoseGraph) -> sp.csr_matrix:
        """The graph's vertex adjacency: the last run's, extended with the vertices and edges added since."""
        n, m = graph.num_vertices, graph.num_edges
        cached = self._links
        if cached is not None and cached[0] is graph and cached[1] <= m and cached[2].shape[0] <= n:
            m0 = cached[1]
            links = extend_adjacency(cached[2], n, graph.edge_i[m0:], graph.edge_j[m0:])
        else:
            links = adjacency(n, graph.edge_i, graph.edge_j)
        self._links = (graph, m, links)
        return links

    def _whole(self, graph, R, t, callback, opts, why: str, run: LocalRun | None = None,
               interrupt=None) -> OptimizationResult:
        result = self.whole.optimize(graph, R, t, callback, options=opts, interrupt=interrupt)
        self.adopt(graph, result, opts, why, 0 if run is None else run.rounds)
        return result

    def adopt(self, graph: PoseGraph, result: OptimizationResult, options: SolverOptions | None = None,
              why: str = "", rounds: int = 0) -> None:
        """Take ``result``, a whole-graph run of ``graph`` with ``options`` (made here or elsewhere: the refinement's
        own process, :mod:`pgo_chordal.backend.refiner`), as this optimizer's last run: what the last local run left
        to do is done, and its chi2 is what the next run starts from. An interrupted run changes nothing (the
        estimate, the chi2 remembered and what the last local run left to do stand)."""
        if result.status == STATUS_INTERRUPTED:
            return
        opts = options or self.whole.options
        self._carried = np.zeros(0, dtype=np.int64)
        self.last = LocalRun(full=True, why=why, rounds=rounds)
        self._memo = None
        if result.status != STATUS_FATAL and np.isfinite(result.final_error_chi2):
            self._changes = 0
            self._remember(graph, result.rotations, result.translations, opts,
                           (result.final_chi2, result.final_error_chi2), 0)

    def _remember(self, graph: PoseGraph, R: np.ndarray, t: np.ndarray, opts: SolverOptions,
                  chi2: tuple[float, float], runs: int) -> None:
        """Keep ``chi2`` (the options' kernel's, at ``(R, t)``) as the chi2 without a kernel.

        After a run without a kernel, the kernel's edges' ``s`` too when a kernel's run keeps them for this graph: such
        a run (the back-end's refinement) moves every vertex, and the next kernel run, the one a loop closure waits
        for, would otherwise evaluate them all at its start."""
        kernel = self._kernel_memo
        if (opts.robust_kernel == "none" and kernel is not None and kernel.graph is graph
                and kernel.key == _plain_key(opts)):
            self._kernel_chi2(graph, R, t, opts)
        plain = (chi2[0], chi2[1] - self._kernel_share(graph, R, t, opts))
        self._memo = _Chi2Memo(graph, _plain_key(opts), R.copy(), t.copy(), graph.edge_weights.copy(), plain, runs)

    def _start_chi2(self, graph: PoseGraph, R: np.ndarray, t: np.ndarray, opts: SolverOptions,
                    info12: np.ndarray | None) -> tuple[float, float]:
        """The whole graph's ``(standard, optimised error's)`` chi2 at ``(R, t)``: the last run's without a kernel, less
        what the edges that changed since (new, re-weighted, or touching a vertex that moved) had then, plus what
        they have now, plus the options' kernel's share (:meth:`_kernel_share`); over every edge when nothing is
        remembered for this graph and these options, or every :data:`_EXACT_EVERY` runs. The graph only grows, and
        its edges' measurements never change."""
        memo = self._memo
        n, m = graph.num_vertices, graph.num_edges
        plain = replace(opts, robust_kernel="none")
        if (memo is None or memo.graph is not graph or memo.key != _plain_key(opts) or memo.runs >= _EXACT_EVERY
                or memo.rotations.shape[0] > n or memo.weights.size > m):
            self._memo = None
            chi2 = self.whole.chi2(graph, R, t, options=plain, information_12d=info12)
            self._remember(graph, R, t, plain, chi2, 0)
        else:
            n0, m0 = memo.rotations.shape[0], memo.weights.size
            moved = np.zeros(n0, dtype=bool)
            moved[differing_rows(R[:n0], memo.rotations)] = True
            moved[differing_rows(t[:n0], memo.translations)] = True
            old = np.flatnonzero(moved[graph.edge_i[:m0]] | moved[graph.edge_j[:m0]]
                                 | (graph.edge_weights[:m0] != memo.weights))
            then = self._edges_chi2(graph, memo.rotations, memo.translations, old, plain, info12, memo.weights[old])
            now = self._edges_chi2(graph, R, t, np.concatenate([old, np.arange(m0, m)]), plain, info12)
            chi2 = (memo.chi2[0] - then[0] + now[0], memo.chi2[1] - then[1] + now[1])
        return chi2[0], chi2[1] + self._kernel_share(graph, R, t, opts)

    def _edges_chi2(self, graph: PoseGraph, R: np.ndarray, t: np.ndarray, edges: np.ndarray, opts: SolverOptions,
                    info12: np.ndarray | None, weights: np.ndarray | None = None) -> tuple[float, float]:
        if edges.size == 0:
            return 0.0, 0.0
        sub = _edge_graph(graph, R, t, edges, weights)
        return Optimizer(opts).chi2(sub, sub.rotations, sub.translations, options=opts,
                                    information_12d=None if info12 is None else info12[edges])
