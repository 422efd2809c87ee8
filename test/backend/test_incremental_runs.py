"""Incremental runs in the back-end (docs/design.md §5.11): a drive optimised with ``incremental`` (the default)
ends at the optimum the whole-graph back-end reaches, stays near it along the way, and most runs are local."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from simulated import arrivals, backend_ate, drive, feed, loop_closures, odometry

from pgo_chordal.backend import BackendConfig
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
