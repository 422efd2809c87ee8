"""Wrong loop closures through the back-end: bags/garage_outliers.mcap against bags/garage_sim.mcap.

The two bags are the same simulated drive (same configuration and seed: the same odometry,
ground truth and 45 correct loop closures); the outlier bag adds 5 wrong loop closures (10% of
its 50), metres and tens of degrees off with a normal covariance. Both are fed message by
message (read and converted by ``msg_adapters``) to :class:`PoseGraphBackend` with the node's
defaults, optimising whenever a run is due, as the node does. Truth: the bags' /ground_truth.

Measured (node defaults: chordal GN, DCS + gate, the relative epsilon): ATE 0.200 m clean, 0.200 m
with the wrong closures (exactly the 5 rejected), 4.8 m with robust_kernel "none" and no gate.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from test_backend import bag_drive

from pgo_chordal.backend import PoseGraphBackend
from pgo_chordal.cli.replay import trajectory_at
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE
from pgo_chordal.core.metrics import absolute_trajectory_error
from pgo_chordal.node.params import settings_from_values

BAGS = Path(__file__).resolve().parents[2] / "bags"
CLEAN_BAG = BAGS / "garage_sim.mcap"
OUTLIER_BAG = BAGS / "garage_outliers.mcap"


@cache
def drive(path: Path):
    return bag_drive(path)


def replay(path: Path, **overrides) -> tuple[PoseGraphBackend, float]:
    """Feed a bag through a back-end with the node's defaults (plus ``overrides``); ``(backend, ATE m)``."""
    d = drive(path)
    backend = PoseGraphBackend(replace(settings_from_values({}).backend, **overrides))
    for event in d.events:
        if event[0] == "odom":
            assert backend.add_odometry(*event[1:]).accepted
        else:
            assert backend.add_loop_closure(*event[1:]).accepted
        backend.optimize_pending(force=False)
    backend.optimize_pending(force=True)
    snapshot = backend.snapshot()
    stamps, R, t = snapshot.stamps, snapshot.rotations, snapshot.translations
    _, gt_R, gt_t = trajectory_at(stamps, d.gt_stamps, d.gt_R, d.gt_t)
    return backend, absolute_trajectory_error(R, t, gt_R, gt_t).position_rmse_m


def wrong_loop_closure_edges(backend: PoseGraphBackend, path: Path) -> np.ndarray:
    """Edge indices of the loop closures that are far from the truth (the bag's wrong ones)."""
    d = drive(path)
    g = backend.graph_copy()
    stamps = backend.snapshot().stamps
    _, gt_R, gt_t = trajectory_at(stamps, d.gt_stamps, d.gt_R, d.gt_t)
    loops = np.flatnonzero(g.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    i, j = g.edge_i[loops], g.edge_j[loops]
    true_t = np.einsum("mba,mb->ma", gt_R[i], gt_t[j] - gt_t[i])  # R_i^T (t_j - t_i)
    return loops[np.linalg.norm(g.measurement_translations[loops] - true_t, axis=1) > 1.0]


@pytest.fixture(scope="module")
def runs():
    return {"clean": replay(CLEAN_BAG), "outliers": replay(OUTLIER_BAG),
            "outliers_unprotected": replay(OUTLIER_BAG, robust_kernel="none", consistency_gate=False)}


def test_the_outlier_bag_is_the_clean_drive_plus_10_percent_wrong_loop_closures():
    clean, outliers = drive(CLEAN_BAG), drive(OUTLIER_BAG)
    clean_loops = [e for e in clean.events if e[0] == "loop"]
    outlier_loops = [e for e in outliers.events if e[0] == "loop"]
    assert len(outlier_loops) == 50 and len(clean_loops) == 45
    np.testing.assert_array_equal(clean.gt_t, outliers.gt_t)
    clean_odom = np.array([e[3] for e in clean.events if e[0] == "odom"])
    np.testing.assert_array_equal(clean_odom, np.array([e[3] for e in outliers.events if e[0] == "odom"]))


def test_wrong_loop_closures_are_rejected_and_the_map_is_as_good_as_without_them(runs):
    (clean, ate_clean), (robust, ate_robust), (_, ate_unprotected) = (runs["clean"], runs["outliers"],
                                                                      runs["outliers_unprotected"])
    print(f"ATE clean {ate_clean:.3f} m, outliers with DCS + gate {ate_robust:.3f} m, "
          f"outliers unprotected {ate_unprotected:.3f} m")
    assert ate_robust <= 1.5 * ate_clean
    assert ate_unprotected >= 3.0 * ate_clean  # the test bites: the wrong closures do wreck the plain map
    wrong = wrong_loop_closure_edges(robust, OUTLIER_BAG)
    assert wrong.size == 5
    accepted = robust.snapshot().edge_in_use
    assert not accepted[wrong].any()  # every wrong one disabled (weight 0) ...
    stats = robust.statistics()
    # ... and nearly every correct one kept (the gate rejects a correct one with probability <= 1%)
    assert stats["loop_closures_rejected_by_reason"]["inconsistent"] <= 5 + 1
    assert stats["loop_closures_accepted"] + stats["loop_closures_rejected"] == stats["loop_closures_received"] == 50
    assert stats["loop_closures_accepted"] == int(np.count_nonzero(
        accepted[robust.graph_copy().edge_kinds == EDGE_KIND_LOOP_CLOSURE]))
    history = robust.optimization_history()
    rejected = stats["loop_closures_rejected_by_reason"]["inconsistent"]
    assert sum(r["loop_closures_rejected"] for r in history) == rejected
    assert sorted(e for r in history for e in r["rejected_edges"]) == sorted(np.flatnonzero(~accepted).tolist())
    clean_stats = clean.statistics()
    assert clean_stats["loop_closures_accepted"] == 45 and clean_stats["loop_closures_rejected"] == 0


def test_rejections_survive_a_checkpoint_round_trip(runs):
    backend, _ = runs["outliers"]
    arrays, meta = backend.checkpoint_state()
    restored = PoseGraphBackend.from_checkpoint(arrays, meta)
    np.testing.assert_array_equal(restored.snapshot().edge_in_use, backend.snapshot().edge_in_use)
    assert restored.statistics()["loop_closures_rejected_by_reason"] == \
        backend.statistics()["loop_closures_rejected_by_reason"]
    # the restored solver mirror carries the weights: re-optimising changes nothing
    before = restored.snapshot().translations
    record = restored.optimize_pending(force=True).record
    assert record["applied"] and record["loop_closures_gated"] == 0
    np.testing.assert_allclose(restored.snapshot().translations, before, atol=1e-3)  # metres if the weights were lost


def test_rejected_loop_closures_are_drawn_in_their_own_marker_namespace(runs):
    """What the node publishes on ~/graph_markers: the back-end's edges with its per-edge acceptance."""
    from msg_adapters.outputs import graph_markers
    from pgo_chordal.backend.bookkeeping import diagnostic_values

    backend, _ = runs["outliers"]
    snapshot = backend.snapshot()
    R, t = snapshot.rotations, snapshot.translations
    edge_i, edge_j, kinds, accepted = snapshot.edge_i, snapshot.edge_j, snapshot.edge_kinds, snapshot.edge_in_use
    markers = {m.ns: m for m in graph_markers(R, t, edge_i, edge_j, kinds, "map", 0, accepted=accepted).markers}
    wrong = wrong_loop_closure_edges(backend, OUTLIER_BAG)
    drawn = np.array([[p.x, p.y, p.z] for p in markers["rejected_edges"].points]).reshape(-1, 2, 3)
    np.testing.assert_array_equal(drawn, np.stack([t[edge_i[~accepted]], t[edge_j[~accepted]]], axis=1))
    assert set(wrong.tolist()) <= set(np.flatnonzero(~accepted).tolist())
    in_use = int(np.count_nonzero(accepted & (kinds == EDGE_KIND_LOOP_CLOSURE)))
    assert len(markers["loop_closure_edges"].points) == 2 * in_use
    values = diagnostic_values(backend.statistics())
    assert values["loop_closures_rejected_by_reason.inconsistent"] == str(int(np.count_nonzero(~accepted)))


def test_the_saved_graph_is_the_problem_the_backend_solved(runs, tmp_path):
    """``~/save_graph``'s g2o file: the rejected closures as comments, so that optimising the file again is the
    problem the back-end solved (before: written at full weight, the wrong closures were back in it)."""
    from pgo_chordal.core.metrics import standard_chi2
    from pgo_chordal.io.g2o import DISABLED_EDGE_PREFIX, read_g2o

    backend, _ = runs["outliers"]
    files = backend.save(tmp_path)
    path = files.g2o_path
    graph, saved = backend.graph_copy(), read_g2o(path)
    accepted = backend.snapshot().edge_in_use
    assert (files.edges, files.edges_in_use) == (graph.num_edges, int(accepted.sum()))
    assert (~accepted).sum() >= 5 and saved.num_edges == int(accepted.sum())
    np.testing.assert_array_equal(saved.edge_j, graph.ids[graph.edge_j[accepted]])
    assert standard_chi2(saved) == pytest.approx(standard_chi2(graph), rel=1e-12)
    # the comments keep the rejected measurements: without the prefix the file is the whole graph again
    enabled = tmp_path / "enabled.g2o"
    enabled.write_text(path.read_text().replace(DISABLED_EDGE_PREFIX, ""))
    np.testing.assert_allclose(read_g2o(enabled).measurement_translations, graph.measurement_translations,
                               rtol=0, atol=1e-12)
