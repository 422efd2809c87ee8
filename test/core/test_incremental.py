"""pgo_chordal.core.incremental: the optimisation of the region a change moved.

By property: the region's growth is a breadth-first search limited in depth (against scipy's shortest
paths); the boundary test's decrement is the one-coordinate Newton decrement of the cost (against finite
differences of the chi2 along the solver's own retraction) and vanishes at the optimum; a run without seeds
is the whole graph's; a drive of loop closures optimised incrementally stays at the batch optimum of every
graph along it, while most runs solve a part of the graph; the loose tolerance after a whole-graph run solves
less, and the whole-graph step after each run returns to the optimum.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from scipy.sparse.csgraph import shortest_path

from pgo_chordal.core import chordal_error, se3
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, PoseGraph
from pgo_chordal.core.incremental import IncrementalOptimizer, LocalOptions, adjacency, extend_adjacency, grow
from pgo_chordal.core.solver import Optimizer, SolverOptions

OPTIONS = SolverOptions(error="chordal", max_iterations=30, relative_chi2_tolerance=1e-12)


@cache
def drive_graph() -> PoseGraph:
    """A simulated garage drive three times round (keyframes 3 m apart), as the back-end's graph: odometry, closures."""
    from dataclasses import replace

    from pgo_chordal.sim.simulator import SimConfig, simulate_graph

    base = SimConfig()
    return simulate_graph(replace(base, route=tuple(base.route) * 3, keyframe_spacing=3.0), seed=3).graph


def test_grow_reaches_exactly_the_vertices_within_hops(rng):
    n = 60
    edge_i = rng.integers(0, n, 90)
    edge_j = (edge_i + rng.integers(1, n, 90)) % n
    links = adjacency(n, edge_i, edge_j)
    distance = shortest_path(links, unweighted=True, directed=False)
    for hops in (0, 1, 2, 5):
        seeds = np.zeros(n, dtype=bool)
        seeds[rng.choice(n, 3, replace=False)] = True
        expected = distance[seeds].min(axis=0) <= hops
        np.testing.assert_array_equal(grow(links, seeds, hops), expected)


def test_an_adjacency_extended_piece_by_piece_is_the_adjacency_of_all_the_edges(rng):
    n, m = 80, 200
    edge_i = rng.integers(0, n, m)
    edge_j = (edge_i + rng.integers(1, n, m)) % n
    edge_i[:5], edge_j[:5] = 3, 7  # repeated edges
    links, edges, vertices = adjacency(10, edge_i[:0], edge_j[:0]), 0, 10
    for cut in (0, 1, 40, 41, 120, m):
        within = np.maximum(edge_i[:cut], edge_j[:cut]).max(initial=9) + 1
        vertices = max(vertices, int(within))
        links = extend_adjacency(links, vertices, edge_i[edges:cut], edge_j[edges:cut])
        edges = cut
        whole = adjacency(vertices, edge_i[:cut], edge_j[:cut])
        assert links.shape == whole.shape
        np.testing.assert_array_equal(links.toarray() != 0, whole.toarray() != 0)
        seeds = np.zeros(vertices, dtype=bool)
        seeds[rng.choice(vertices, 2, replace=False)] = True
        np.testing.assert_array_equal(grow(links, seeds, 3), grow(whole, seeds, 3))


def test_vertex_decrements_vanish_at_the_optimum_and_are_the_newton_decrement_of_each_coordinate():
    graph = drive_graph()
    optimizer = Optimizer(OPTIONS)
    optimum = optimizer.optimize(graph)
    R, t = optimum.rotations, optimum.translations
    at_optimum = optimizer.vertex_decrements(graph, R, t)
    assert np.all(at_optimum >= 0) and at_optimum.max() < 1e-9 * optimum.final_error_chi2
    v = 40
    dx = np.zeros((graph.num_vertices, 6))
    dx[v] = [0.02, -0.01, 0.01, 0.05, 0.03, -0.04]
    R1, t1 = chordal_error.retract(R, t, dx)
    decrement = optimizer.vertex_decrements(graph, R1, t1)
    assert np.count_nonzero(decrement > 1e-6 * decrement[v]) <= 1 + 2 * np.count_nonzero(
        (graph.edge_i == v) | (graph.edge_j == v))  # the vertex and its neighbours only
    # along each of the vertex's six coordinates of the retraction, the cost's Newton decrement d1^2 / (2 d2)
    h = 1e-5
    expected = 0.0
    for k in range(6):
        def chi2_along(s, k=k):
            step = np.zeros((graph.num_vertices, 6))
            step[v, k] = s
            return optimizer.chi2(graph, *chordal_error.retract(R1, t1, step))[1]
        f0, fp, fm = chi2_along(0.0), chi2_along(h), chi2_along(-h)
        d1, d2 = (fp - fm) / (2 * h), (fp - 2 * f0 + fm) / h ** 2
        expected += d1 ** 2 / (2 * d2)
    # Gauss-Newton's H leaves out the residuals' curvature: equal to a few per cent near the optimum
    assert decrement[v] == pytest.approx(expected, rel=0.05)


def test_without_seeds_a_run_is_the_whole_graphs():
    graph = drive_graph()
    incremental = IncrementalOptimizer(OPTIONS)
    incremental.changed(None)
    result = incremental.optimize(graph)
    whole = Optimizer(OPTIONS).optimize(graph)
    assert incremental.last.full and result.final_chi2 == whole.final_chi2
    np.testing.assert_array_equal(result.translations, whole.translations)


def replay_incrementally(graph: PoseGraph, incremental: IncrementalOptimizer):
    """Grow ``graph`` vertex by vertex (odometry-composed start), optimising at every loop closure as the back-end
    does; yields each run's result, the graph it optimised and what the optimizer did."""
    from pgo_chordal.core import se3

    hi = np.maximum(graph.edge_i, graph.edge_j)
    order = np.argsort(hi, kind="stable")
    growing = PoseGraph()
    position, applied_vertices, applied_edges = 0, 0, 0
    for k in range(graph.num_vertices):
        if k == 0:
            growing.add_vertex(0, graph.rotations[0], graph.translations[0])
        else:
            e = np.flatnonzero((graph.edge_i == k - 1) & (graph.edge_j == k))[0]
            Rk, tk = se3.compose(growing.rotations[k - 1:k], growing.translations[k - 1:k],
                                 graph.measurement_rotations[e:e + 1], graph.measurement_translations[e:e + 1])
            growing.add_vertex(k, Rk[0], tk[0])
        closes = False
        while position < order.size and hi[order[position]] == k:
            e = order[position]
            position += 1
            growing.add_edge(int(graph.edge_i[e]), int(graph.edge_j[e]), graph.measurement_rotations[e],
                             graph.measurement_translations[e], graph.information[e], kind=int(graph.edge_kinds[e]))
            closes |= graph.edge_kinds[e] == EDGE_KIND_LOOP_CLOSURE
        if not closes:
            continue
        incremental.changed(np.concatenate([np.arange(applied_vertices, growing.num_vertices),
                                            growing.edge_i[applied_edges:], growing.edge_j[applied_edges:]]))
        result = incremental.optimize(growing)
        growing.set_poses(result.rotations, result.translations)
        applied_vertices, applied_edges = growing.num_vertices, growing.num_edges
        yield result, growing, incremental.last


def test_loop_closures_optimised_incrementally_stay_near_the_batch_optimum_solving_a_part_of_the_graph():
    graph = drive_graph()
    incremental = IncrementalOptimizer(OPTIONS)
    batch = Optimizer(OPTIONS)
    gaps, solved, sizes = [], [], []
    for result, grown, last in replay_incrementally(graph, incremental):
        assert result.status == "converged", result.message
        solved.append(grown.num_vertices if last.full else last.active_vertices)
        sizes.append(grown.num_vertices)
        optimum = batch.optimize(grown, result.rotations, result.translations)
        assert result.final_error_chi2 == pytest.approx(batch.chi2(grown, result.rotations, result.translations)[1],
                                                        rel=1e-9)  # the chi2 it reports is the whole graph's
        gaps.append(result.final_error_chi2 / optimum.final_error_chi2 - 1.0)
    gaps = np.array(gaps)
    print(f"{gaps.size} runs, largest gap {gaps.max():.2e}, vertices solved / graph sizes "
          f"{sum(solved) / sum(sizes):.2f}")
    assert gaps.size >= 100
    # measured: largest gap 1.1e-4 (relative_tolerance 1e-7), 0.73 of the vertices whole-graph runs would solve
    assert np.all(gaps > -1e-9) and gaps.max() < 1e-3
    assert sum(solved) < 0.85 * sum(sizes)


def test_the_tolerance_is_loose_after_a_whole_graph_run_and_ten_times_tighter_for_each_change_after_it():
    local = LocalOptions(relative_tolerance=1e-7, loose_tolerance=1e-5)
    assert [local.tolerance(k) for k in range(4)] == pytest.approx([1e-5, 1e-6, 1e-7, 1e-7], rel=1e-12)
    assert LocalOptions(relative_tolerance=1e-7).tolerance(0) == 1e-7
    incremental = IncrementalOptimizer(OPTIONS, local)
    step = replace(OPTIONS, max_iterations=1)
    since_whole, tolerances, second_stages = 0, [], 0
    for k, (result, grown, last) in enumerate(replay_incrementally(drive_graph(), incremental)):
        if k == 40:
            break
        if not last.full:
            assert last.tolerance == local.tolerance(since_whole)
            tolerances.append(last.tolerance)
            # a second stage of the same change (the gate's): the same tolerance, unless it became a whole-graph run
            again = incremental.optimize(grown, result.rotations, result.translations)
            if not incremental.last.full:
                assert incremental.last.tolerance == last.tolerance
                second_stages += 1
            grown.set_poses(again.rotations, again.translations)
        since_whole = 0 if incremental.last.full else since_whole + 1
        if k % 4 == 3:  # a refinement step: the next change's run is loose again
            incremental.changed(None)
            refined = incremental.optimize(grown, options=step)
            grown.set_poses(refined.rotations, refined.translations)
            since_whole = 0
    assert set(np.round(np.log10(tolerances)).astype(int)) == {-5, -6, -7} and second_stages > 5


def refined_replay(loose: float | None) -> tuple[int, np.ndarray]:
    """What the back-end does with ``idle_refinement``: a whole-graph Gauss-Newton step after each local run. The
    vertices the local runs solved, and every tenth closure's gap to the batch optimum after its run and after its
    step (relative, in the optimised error's chi2)."""
    incremental = IncrementalOptimizer(OPTIONS, LocalOptions(loose_tolerance=loose))
    batch = Optimizer(OPTIONS)
    step = replace(OPTIONS, max_iterations=1)
    solved, gaps = 0, []
    for k, (result, grown, last) in enumerate(replay_incrementally(drive_graph(), incremental)):
        solved += grown.num_vertices if last.full else last.active_vertices
        incremental.changed(None)
        refined = incremental.optimize(grown, options=step)
        grown.set_poses(refined.rotations, refined.translations)
        if k % 10 == 0:
            optimum = batch.optimize(grown).final_error_chi2
            gaps.append((result.final_error_chi2 / optimum - 1.0, refined.final_error_chi2 / optimum - 1.0))
    return solved, np.array(gaps)


def test_loose_runs_each_followed_by_a_refinement_step_solve_less_and_the_step_returns_to_the_optimum():
    tight, tight_gaps = refined_replay(None)
    loose, loose_gaps = refined_replay(1e-5)
    print(f"vertices solved {loose} loose / {tight} tight; largest gap after the run / its step: loose "
          f"{loose_gaps[:, 0].max():.2e} / {loose_gaps[:, 1].max():.2e}, tight {tight_gaps[:, 0].max():.2e} / "
          f"{tight_gaps[:, 1].max():.2e}")
    # measured: 12 377 against 56 105 vertices; after the step at most 1.0e-7 (loose) and 1.6e-10 (tight)
    assert loose < 0.7 * tight
    assert loose_gaps[:, 1].max() < 1e-6 and tight_gaps[:, 1].max() < 1e-6


def test_a_run_starts_from_the_whole_graphs_chi2_after_any_change_between_runs(rng):
    """The chi2 a run starts from is remembered from the run before and updated where the graph changed; whatever
    changed (vertices moved by someone else, an edge re-weighted, new keyframes and edges, other options), it is the
    chi2 of every edge."""
    from dataclasses import replace

    from pgo_chordal.core import se3

    graph = drive_graph().copy()
    options = replace(OPTIONS, robust_kernel="dcs", robust_edges="loop_closures")
    incremental = IncrementalOptimizer(options)
    batch = Optimizer(options)
    first = graph.num_vertices - 60
    part = PoseGraph.from_arrays(np.arange(first), graph.rotations[:first], graph.translations[:first],
                                 graph.fixed[:first], *_edges_within(graph, first))
    incremental.changed(None)
    part.set_poses(*_poses(incremental.optimize(part)))
    closures = np.flatnonzero(part.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    for step in range(4):
        R, t = part.rotations.copy(), part.translations.copy()
        moved = rng.choice(part.num_vertices, 3, replace=False)
        R[moved], t[moved] = se3.compose(R[moved], t[moved], se3.exp_so3(rng.normal(scale=0.01, size=(3, 3))),
                                         rng.normal(scale=0.05, size=(3, 3)))
        part.set_edge_weight(closures[step], 0.5 * step)
        if step == 2:  # new keyframes and an edge between old ones
            k = part.num_vertices
            part.add_vertex(k, R[-1], t[-1] + 1.0)
            part.add_edge(k - 1, k, np.eye(3), np.array([1.0, 0.0, 0.0]), np.eye(6))
            part.add_edge(3, k - 5, se3.exp_so3(rng.normal(size=3)), rng.normal(size=3), np.eye(6))
            R, t = np.concatenate([R, part.rotations[k:]]), np.concatenate([t, part.translations[k:]])
        run_options = options if step != 3 else replace(options, robust_kernel="none")
        incremental.changed(moved)
        result = incremental.optimize(part, R, t, options=run_options)
        assert (result.initial_chi2, result.initial_error_chi2) == pytest.approx(
            batch.chi2(part, R, t, options=run_options), rel=1e-11)
        assert (result.final_chi2, result.final_error_chi2) == pytest.approx(
            batch.chi2(part, result.rotations, result.translations, options=run_options), rel=1e-11)
        part.set_poses(*_poses(result))


def test_robust_weights_from_the_kernels_edges_are_the_whole_graphs(rng):
    from dataclasses import replace

    graph = drive_graph()
    t = graph.translations.copy()
    closures = np.flatnonzero(graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    t[graph.edge_j[closures[::4]]] += rng.normal(scale=0.5, size=(closures[::4].size, 3))
    for error in ("chordal", "standard", "chordal-then-standard"):
        options = replace(OPTIONS, error=error, robust_kernel="dcs", robust_edges="loop_closures")
        ours = IncrementalOptimizer(options).robust_weights(graph, graph.rotations, t)
        whole = Optimizer(options).robust_weights(graph, graph.rotations, t)
        assert np.count_nonzero(whole < 1.0) > 5
        np.testing.assert_array_equal(ours, whole)


def test_robust_weights_of_successive_calls_are_the_whole_graphs(rng):
    """One optimizer along a growing graph whose poses move and whose edge weights change: the weights it keeps
    from the last call are the ones a fresh evaluation of the whole graph gives."""
    from dataclasses import replace

    drive = drive_graph()
    drive_closures = np.flatnonzero(drive.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    half = int(drive_closures[drive_closures.size // 2])  # half the closures in the first graph
    graph = PoseGraph.from_arrays(
        np.arange(drive.num_vertices), drive.rotations, drive.translations, drive.fixed, drive.edge_i[:half],
        drive.edge_j[:half], drive.measurement_rotations[:half], drive.measurement_translations[:half],
        drive.information[:half], kinds=drive.edge_kinds[:half])
    options = replace(OPTIONS, robust_kernel="dcs", robust_edges="loop_closures")
    ours = IncrementalOptimizer(options)
    R, t = graph.rotations.copy(), graph.translations.copy()
    for step in range(6):
        if step == 2:  # the graph grows: new closures among the robust edges
            for k in range(half, drive.num_edges):
                e = drive.edge(k)
                graph.add_edge(e.i, e.j, e.rotation, e.translation, e.information, kind=e.kind)
        if step == 4:  # a gate's decision: a closure's weight changes, its poses do not
            graph.set_edge_weight(np.flatnonzero(graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE)[3:4], 0.5)
        closures = np.flatnonzero(graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
        moved = rng.choice(np.unique(graph.edge_j[closures]), size=15, replace=False)  # closures' ends move
        t[moved] += rng.normal(scale=0.5, size=(15, 3))
        if step == 3:
            R[moved[:5]] = R[moved[:5]] @ se3.exp_so3(rng.normal(scale=0.2, size=(5, 3)))
        whole = Optimizer(options).robust_weights(graph, R, t)
        assert np.count_nonzero(whole < 1.0) > 2
        np.testing.assert_array_equal(ours.robust_weights(graph, R, t), whole)


def test_a_kernel_run_after_a_whole_graph_run_without_kernel_evaluates_only_what_moved(rng, monkeypatch):
    """The back-end's sequence: a robust local run, the gate's weights, a whole-graph step without kernel (the
    refinement), the next robust local run. The chi2 the run starts from and the weights are every edge's, yet
    neither takes a pass over the graph: the kernel's edges are evaluated where their ends moved, the chi2 of the
    others is the refinement's."""
    from dataclasses import replace

    from pgo_chordal.core import se3

    graph = drive_graph().copy()
    options = replace(OPTIONS, robust_kernel="dcs", robust_edges="loop_closures")
    refinement = replace(options, robust_kernel="none", max_iterations=1)
    incremental = IncrementalOptimizer(options)
    batch = Optimizer(options)
    incremental.changed(None)
    graph.set_poses(*_poses(incremental.optimize(graph)))
    closures = np.flatnonzero(graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    evaluated = []
    edge_chi2 = Optimizer.edge_chi2

    def counting(self, sub, *args, **kwargs):
        evaluated.append(sub.num_edges)
        return edge_chi2(self, sub, *args, **kwargs)

    whole_passes = []

    def whole_pass(*args, **kwargs):
        whole_passes.append(1)
        return batch.chi2(*args, **kwargs)

    monkeypatch.setattr(Optimizer, "edge_chi2", counting)
    for _ in range(3):
        R, t = graph.rotations.copy(), graph.translations.copy()
        moved = graph.edge_j[closures[rng.choice(closures.size, 2, replace=False)]]
        R[moved], t[moved] = se3.compose(R[moved], t[moved], se3.exp_so3(rng.normal(scale=0.05, size=(2, 3))),
                                         rng.normal(scale=0.3, size=(2, 3)))
        incremental.changed(moved)
        whole_passes.clear()
        monkeypatch.setattr(incremental.whole, "chi2", whole_pass)
        evaluated.clear()
        local = incremental.optimize(graph, R, t)
        weights = incremental.robust_weights(graph, local.rotations, local.translations)
        monkeypatch.undo()
        assert not incremental.last.full and not whole_passes
        assert (local.initial_chi2, local.initial_error_chi2) == pytest.approx(batch.chi2(graph, R, t), rel=1e-11)
        assert (local.final_chi2, local.final_error_chi2) == pytest.approx(
            batch.chi2(graph, local.rotations, local.translations), rel=1e-11)
        np.testing.assert_array_equal(weights, batch.robust_weights(graph, local.rotations, local.translations))
        # the kernel's edges evaluated: at the start those whose ends moved since the last run (the refinement's
        # end evaluated them all), at the end those touching the vertices the run moved, then none for the weights
        def touching(vertices):
            return int(np.count_nonzero(np.isin(graph.edge_i[closures], vertices)
                                        | np.isin(graph.edge_j[closures], vertices)))
        ran = np.flatnonzero(np.any(local.translations != t, axis=1) | np.any(local.rotations != R, axis=(1, 2)))
        assert evaluated == [touching(moved), touching(ran)]
        assert touching(ran) < closures.size / 2
        graph.set_poses(*_poses(local))
        incremental.changed(None)
        monkeypatch.setattr(Optimizer, "edge_chi2", counting)
        evaluated.clear()
        whole = incremental.optimize(graph, options=refinement)
        assert whole.final_error_chi2 < local.final_error_chi2
        assert evaluated == [closures.size]  # every vertex moved: the kernel's edges, once, before the next run
        graph.set_poses(*_poses(whole))


def _poses(result):
    return result.rotations, result.translations


def _edges_within(graph: PoseGraph, n: int):
    keep = (graph.edge_i < n) & (graph.edge_j < n)
    return (graph.edge_i[keep], graph.edge_j[keep], graph.measurement_rotations[keep],
            graph.measurement_translations[keep], graph.information[keep], graph.edge_kinds[keep])
