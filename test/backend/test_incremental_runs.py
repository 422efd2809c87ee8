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
