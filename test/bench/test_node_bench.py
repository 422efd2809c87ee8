"""``scripts/node_bench.py``'s reference side: iSAM2 over a graph in the order it was built, and the binning.

iSAM2 fed a simulated drive edge by edge must end at the batch optimum of the same graph to its
relinearisation tolerance and give one timing record per loop closure; the bins must split the
samples by keyframe count without losing any.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))
import node_bench  # noqa: E402  (scripts/node_bench.py)

from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE  # noqa: E402
from pgo_chordal.core.metrics import standard_chi2  # noqa: E402
from pgo_chordal.core.solver import Optimizer, SolverOptions  # noqa: E402


def test_isam2_over_a_drive_ends_near_the_batch_optimum_with_a_record_per_loop_closure():
    from pgo_chordal.sim.simulator import SimConfig, simulate_graph

    graph = simulate_graph(replace(SimConfig(), keyframe_spacing=3.0), seed=5).graph
    result = node_bench.isam2_sequence(graph)
    closures = int(np.count_nonzero(graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE))
    assert closures >= 3 and len(result["closures"]) == closures
    assert all(c["update_s"] > 0 and c["estimate_s"] > 0 for c in result["closures"])
    best = Optimizer(SolverOptions(error="standard", max_iterations=50)).optimize(graph)
    isam = standard_chi2(graph, result["rotations"], result["translations"])
    assert isam >= best.final_chi2 * (1 - 1e-6)
    assert isam == pytest.approx(best.final_chi2, rel=0.02)  # iSAM2 relinearises only moves over 0.1


def test_bins_split_every_sample_once():
    keyframes = np.array([0, 10, 99, 100, 250, 399.0])
    values = np.arange(keyframes.size, dtype=float)
    edges = node_bench.bins_of(keyframes, bins=4)
    rows = node_bench.per_bin(edges, keyframes, values, quantiles=(100,))
    counts = [int(np.count_nonzero((keyframes >= lo) & (keyframes < hi))) for lo, hi in zip(edges[:-1], edges[1:])]
    assert sum(counts) == keyframes.size
    assert [r[0] for r in rows if r[0] is not None] == [values[(keyframes >= lo) & (keyframes < hi)].max()
                                                         for lo, hi in zip(edges[:-1], edges[1:])
                                                         if np.any((keyframes >= lo) & (keyframes < hi))]
