"""Incremental runs in the back-end (docs/design.md §5.11): a drive optimised with ``incremental`` (the default)
ends at the optimum the whole-graph back-end reaches, stays near it along the way, and most runs are local."""

from __future__ import annotations

import threading
from functools import cache

import numpy as np
import pytest
from simulated import arrivals, backend_ate, before_a_late_closure, drive, feed, loop_closures, odometry

from pgo_chordal.backend import BackendConfig
from pgo_chordal.core.linear_solver import DENSE_UP_TO, make_solver
from pgo_chordal.core.metrics import standard_chi2
from pgo_chordal.core.solver import Optimizer


@cache
def backends():
    run = drive("garage")
    messages = arrivals(run, odometry(run), loop_closures(run))
    return run, {incremental: feed(messages, BackendConfig(incremental=incremental)) for incremental in (True, False)}


def test_a_drive_ends_at_the_optimum_of_the_whole_graph_back_end():
    run, by_mode = backends()
    local, whole = by_mode[True], by_mode[False]
    g_local, g_whole = local.graph_copy(), whole.graph_copy()
    assert g_local.num_vertices == g_whole.num_vertices and g_local.num_edges == g_whole.num_edges
    np.testing.assert_array_equal(g_local.edge_weights, g_whole.edge_weights)  # the same closures accepted
    # the final forced run (the end of the input) optimises the whole graph in both
    assert local.optimization_history()[-1]["local"] is False
    assert standard_chi2(g_local, g_local.rotations, g_local.translations) == pytest.approx(
        standard_chi2(g_whole, g_whole.rotations, g_whole.translations), rel=1e-8)
    assert backend_ate(run, local) == pytest.approx(backend_ate(run, whole), rel=1e-6)


def test_runs_are_local_and_each_reports_the_whole_graphs_chi2_near_its_optimum():
    _, by_mode = backends()
    backend = by_mode[True]
    history = backend.optimization_history()[:-1]  # the runs at loop closures (the last is the forced one)
    local = [r for r in history if r["local"]]
    assert len(local) >= 0.5 * len(history), [r["whole_because"] for r in history]
    assert all(0 < r["active_vertices"] < r["keyframes"] for r in local)
    # the run before the forced one is near the optimum (the keyframes after it only add odometry edges, which
    # the optimum satisfies exactly); in the standard chi2, which the chordal optimum need not minimise
    graph = backend.graph_copy()
    last = history[-1]
    optimum = Optimizer(backend.config.solver_options()).optimize(graph)
    assert last["final_chi2"] == pytest.approx(optimum.final_chi2, rel=1e-3)


def test_the_refinement_after_each_local_run_returns_the_estimate_to_the_optimum():
    """``idle_refinement``: after a local run, one whole-graph Gauss-Newton step (the node's worker runs it when
    nothing else is due); the estimate it leaves is at the batch optimum of the graph it had, where the local
    run's was not."""
    run = drive("garage")
    messages = arrivals(run, odometry(run), loop_closures(run))
    backend = feed(messages, BackendConfig(), refine=True)
    history = backend.optimization_history()[:-1]
    refinements = [k for k, r in enumerate(history) if r["refinement"]]
    assert refinements and all(history[k - 1]["local"] and not history[k]["local"] for k in refinements)
    assert all(r["iterations"] == 1 for r in (history[k] for k in refinements))
    # every local run is followed by its refinement (nothing else is due in between here)
    assert all(history[k + 1]["refinement"] for k, r in enumerate(history[:-1]) if r["local"])
    graph = backend.graph_copy()
    optimum = Optimizer(BackendConfig().solver_options()).optimize(graph).final_chi2
    last_local, last_refined = history[refinements[-1] - 1], history[refinements[-1]]
    # measured: the last local run +5e-4 of the chi2 on this drive, its refinement +1e-7
    assert last_refined["final_chi2"] <= optimum * (1 + 1e-5)
    assert last_refined["final_chi2"] < last_local["final_chi2"]
    with_refinements = [r for r in history if not r["refinement"]]
    assert len(with_refinements) == len(backends()[1][True].optimization_history()) - 1


def test_a_closures_run_after_a_refinement_is_loose_and_tightens_until_the_next_one():
    """``incremental_loose_tolerance``: the first closure's run after a whole-graph run has it, each run after it a
    tenth of the one before, down to ``incremental_tolerance``; without ``idle_refinement`` every run has that."""
    config = BackendConfig()
    run = drive("garage")
    messages = arrivals(run, odometry(run), loop_closures(run))
    refined = feed(messages, config, refine=True).optimization_history()[:-1]
    after = [r for before, r in zip(refined, refined[1:]) if before["refinement"] and r["local"]]
    assert after and all(r["local_tolerance"] == config.incremental_loose_tolerance for r in after)
    # fed without the refinement runs: each local run since the last whole-graph one ten times tighter
    since_whole, seen = 0, set()
    for r in backends()[1][True].optimization_history()[:-1]:
        if r["local"]:
            expected = max(config.incremental_tolerance, config.incremental_loose_tolerance * 10.0 ** -since_whole)
            assert r["local_tolerance"] == pytest.approx(expected, rel=1e-12)
            seen.add(r["local_tolerance"])
        since_whole = 0 if not r["local"] else since_whole + 1
    assert config.incremental_tolerance in seen
    without = feed(messages, BackendConfig(idle_refinement=False)).optimization_history()[:-1]
    assert {r["local_tolerance"] for r in without if r["local"]} == {config.incremental_tolerance}


def test_a_loop_closure_interrupts_the_refinement_which_runs_again_after_the_closures_run(monkeypatch):
    """A loop closure accepted while the refinement runs stops it at its next phase (docs/design.md §5.11): nothing
    applied, published or recorded but the count, the closure's run next (with the sequence number the refinement
    had), then the refinement again. The refinement is held in its analysis until the closure is in."""
    # in this process: the held analysis below is this process's (test_refiner.py: the refinement's own process)
    backend, closure = before_a_late_closure(BackendConfig(refinement_process=False))
    history = backend.optimization_history()
    estimate = backend.snapshot()
    stats = backend.statistics()

    in_analysis, release = threading.Event(), threading.Event()
    n = DENSE_UP_TO + 1  # the whole graph's size class, not a few poses' (those are factorised densely)
    solver_class = type(make_solver("auto", n, np.arange(n), np.arange(n + 1)))
    analyse = solver_class.analyse

    def held_analyse(self, values):
        if not release.is_set():
            in_analysis.set()
            assert release.wait(60)
        analyse(self, values)

    monkeypatch.setattr(solver_class, "analyse", held_analyse)
    refinement = {}
    worker = threading.Thread(target=lambda: refinement.update(run=backend.optimize_pending(refinement=True)))
    worker.start()
    assert in_analysis.wait(60)
    assert backend.add_loop_closure(closure.stamp_i_ns, closure.stamp_j_ns, closure.R, closure.t,
                                    closure.covariance).accepted
    release.set()
    worker.join(60)
    assert refinement["run"] is None  # interrupted: nothing to publish
    after = backend.statistics()
    assert after["refinements_interrupted"] == stats["refinements_interrupted"] + 1 == 1
    assert after["refinements"] == stats["refinements"] and after["optimizations_fatal"] == 0
    assert backend.optimization_history() == history
    np.testing.assert_array_equal(backend.snapshot().rotations, estimate.rotations)
    np.testing.assert_array_equal(backend.snapshot().translations, estimate.translations)

    assert backend.optimization_due()
    closure_run = backend.optimize_pending()
    assert closure_run.applied and not closure_run.record["refinement"]
    assert closure_run.record["sequence"] == history[-1]["sequence"] + 1
    assert closure_run.record["loop_closures_coalesced"] == 1
    assert backend.refinement_due()
    refined = backend.optimize_pending(refinement=True)
    assert refined.applied and refined.record["refinement"] and refined.record["iterations"] == 1
    assert refined.record["sequence"] == closure_run.record["sequence"] + 1
