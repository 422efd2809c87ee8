"""Initialisers: exact on noise-free graphs, the right structure on noisy ones, GTSAM agreement.

Independent truths used here: ground-truth poses of synthetic graphs with exact measurements,
the edge residuals themselves (which edges an initialiser satisfies exactly), graph distances
from scipy's shortest paths, a dense least-squares solve of the relaxed rotation problem written
on the rotation *rows* (not the transposes the module solves for), and GTSAM's
``InitializePose3``.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import dataset_path
from scipy.sparse.csgraph import connected_components, shortest_path

from pgo_chordal.core import se3
from pgo_chordal.core.errors import GraphError
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.initialization import (
    _vertices_joined_to_gauge,
    chordal_initialization,
    chordal_rotation_weights,
    odometry_initialization,
    spanning_tree_initialization,
)
from pgo_chordal.core.metrics import standard_chi2
from pgo_chordal.io.g2o import read_g2o

INITIALISERS = [odometry_initialization, spanning_tree_initialization, chordal_initialization]


# ----------------------------------------------------------------------------- helpers
def random_poses(rng, n):
    return se3.exp_so3(rng.normal(size=(n, 3)) * 1.5), rng.normal(size=(n, 3)) * 10.0


def random_information(rng, m):
    A = rng.normal(size=(m, 6, 6))
    return A @ np.swapaxes(A, 1, 2) + 6.0 * np.eye(6)


def angle_between(Ra, Rb):
    return np.linalg.norm(se3.log_so3(np.swapaxes(Ra, -1, -2) @ Rb), axis=-1)


def make_graph(rng, R_gt, t_gt, pairs, *, fixed=(), rotation_noise=0.0, translation_noise=0.0,
               drop_chain=()):
    """Graph on ground-truth poses with measurements of ``pairs`` (noisy if asked).

    Vertex ids are ``10 k + 3`` (not indices). Non-gauge vertices start at random poses, the
    gauge vertices at ground truth. ``drop_chain`` removes the odometry edges ``k -> k+1``.
    """
    n = R_gt.shape[0]
    R0, t0 = random_poses(rng, n)
    ids = 10 * np.arange(n) + 3
    graph = PoseGraph()
    for k in range(n):
        graph.add_vertex(ids[k], R0[k], t0[k], fixed=k in fixed)
    gauge = graph.gauge_indices()
    R0[gauge], t0[gauge] = R_gt[gauge], t_gt[gauge]
    graph.set_poses(R0, t0)
    pairs = [(i, j) for i, j in pairs if not (j == i + 1 and i in drop_chain)]
    i, j = np.array(pairs).T
    ZR, Zt = se3.relative(R_gt[i], t_gt[i], R_gt[j], t_gt[j])
    ZR = ZR @ se3.exp_so3(rng.normal(size=(len(pairs), 3)) * rotation_noise)
    Zt = Zt + rng.normal(size=(len(pairs), 3)) * translation_noise
    info = random_information(rng, len(pairs))
    for k in range(len(pairs)):
        graph.add_edge(ids[i[k]], ids[j[k]], ZR[k], Zt[k], info[k])
    return graph


def chain_and_loops(rng, n, n_loops, reversed_fraction=0.5):
    """Odometry ``k -> k+1`` plus random loop closures, a fraction of them pointing backwards."""
    pairs = [(k, k + 1) for k in range(n - 1)]
    while len(pairs) < n - 1 + n_loops:
        a, b = sorted(rng.choice(n, 2, replace=False))
        if b > a + 1:  # never parallel to an odometry edge
            pairs.append((b, a) if rng.random() < reversed_fraction else (a, b))
    return pairs


def edge_errors(graph, R, t):
    """Rotation angle and translation norm of ``Z^-1 X_i^-1 X_j`` per edge."""
    i, j = graph.edge_i, graph.edge_j
    AR, At = se3.relative(R[i], t[i], R[j], t[j])
    ER, Et = se3.relative(graph.measurement_rotations, graph.measurement_translations, AR, At)
    return np.linalg.norm(se3.log_so3(ER), axis=1), np.linalg.norm(Et, axis=1)


@pytest.fixture
def ground_truth(rng):
    return random_poses(rng, 60)


# ------------------------------------------------------------ exact on noise-free edges
@pytest.mark.parametrize("initialise", INITIALISERS)
def test_noise_free_edges_give_ground_truth(initialise, rng, ground_truth):
    R_gt, t_gt = ground_truth
    graph = make_graph(rng, R_gt, t_gt, chain_and_loops(rng, 60, 40))
    R, t = initialise(graph)
    assert angle_between(R, R_gt).max() < 1e-9
    np.testing.assert_allclose(t, t_gt, atol=1e-9)


@pytest.mark.parametrize("initialise", INITIALISERS)
def test_several_fixed_vertices_keep_their_pose_and_root_need_not_be_first(initialise, rng, ground_truth):
    R_gt, t_gt = ground_truth
    fixed = (17, 31, 45)
    graph = make_graph(rng, R_gt, t_gt, chain_and_loops(rng, 60, 40), fixed=fixed, drop_chain=(20,))
    given_R, given_t = graph.rotations.copy(), graph.translations.copy()
    R, t = initialise(graph)
    idx = list(fixed)
    assert np.array_equal(R[idx], given_R[idx]) and np.array_equal(t[idx], given_t[idx])
    assert angle_between(R, R_gt).max() < 1e-9
    np.testing.assert_allclose(t, t_gt, atol=1e-9)
    # the graph itself is untouched
    assert np.array_equal(graph.rotations, given_R) and np.array_equal(graph.translations, given_t)


def test_odometry_breaks_fall_back_to_the_spanning_tree(rng, ground_truth):
    R_gt, t_gt = ground_truth
    # explicit loop closures keep every run joined to the root
    pairs = chain_and_loops(rng, 60, 40) + [(0, 10), (20, 31), (32, 2)]
    exact = make_graph(rng, R_gt, t_gt, pairs, drop_chain=(9, 30, 31))
    R, t = odometry_initialization(exact)
    assert angle_between(R, R_gt).max() < 1e-9
    np.testing.assert_allclose(t, t_gt, atol=1e-9)

    noisy = make_graph(rng, R_gt, t_gt, pairs, drop_chain=(9, 30, 31),
                       rotation_noise=0.05, translation_noise=0.1)
    R, t = odometry_initialization(noisy)
    tree_R, tree_t = spanning_tree_initialization(noisy)
    for start in (10, 31, 32):  # first vertices of the runs after each break
        np.testing.assert_allclose(R[start], tree_R[start], atol=1e-12)
        np.testing.assert_allclose(t[start], tree_t[start], atol=1e-12)


def test_odometry_satisfies_every_chain_edge_of_a_noisy_graph(rng, ground_truth):
    R_gt, t_gt = ground_truth
    graph = make_graph(rng, R_gt, t_gt, chain_and_loops(rng, 60, 40), rotation_noise=0.05,
                       translation_noise=0.1)
    R, t = odometry_initialization(graph)
    rot_err, trans_err = edge_errors(graph, R, t)
    chain = graph.edge_j == graph.edge_i + 1
    assert chain.sum() == 59
    assert rot_err[chain].max() < 1e-9 and trans_err[chain].max() < 1e-9
    assert rot_err[~chain].min() > 1e-3  # the loop closures are not satisfied: noise accumulated


def test_odometry_uses_the_first_of_parallel_chain_edges(rng, ground_truth):
    R_gt, t_gt = ground_truth
    pairs = [(k, k + 1) for k in range(59)]
    graph = make_graph(rng, R_gt, t_gt, pairs + pairs, rotation_noise=0.05, translation_noise=0.1)
    R, t = odometry_initialization(graph)
    rot_err, trans_err = edge_errors(graph, R, t)
    assert rot_err[:59].max() < 1e-9 and trans_err[:59].max() < 1e-9
    assert rot_err[59:].min() > 1e-4


def test_spanning_tree_is_breadth_first_over_edges_in_both_directions(rng, ground_truth):
    R_gt, t_gt = ground_truth
    # half the loop closures point backwards and the chain is broken in three places
    pairs = chain_and_loops(rng, 60, 50, reversed_fraction=0.5) + [(30, 1), (50, 26), (41, 3)]
    graph = make_graph(rng, R_gt, t_gt, pairs, drop_chain=(5, 25, 40), rotation_noise=0.05,
                       translation_noise=0.1)
    R, t = spanning_tree_initialization(graph)
    rot_err, trans_err = edge_errors(graph, R, t)
    satisfied = (rot_err < 1e-9) & (trans_err < 1e-9)
    n = graph.num_vertices
    used = sp.coo_matrix((np.ones(satisfied.sum()), (graph.edge_i[satisfied], graph.edge_j[satisfied])),
                         shape=(n, n))
    everything = sp.coo_matrix((np.ones(graph.num_edges), (graph.edge_i, graph.edge_j)), shape=(n, n))
    assert connected_components(used, directed=False)[0] == 1
    # a breadth-first tree reaches every vertex by a shortest path of the full graph
    tree_depth = shortest_path(used, directed=False, unweighted=True, indices=0)
    graph_depth = shortest_path(everything, directed=False, unweighted=True, indices=0)
    assert np.array_equal(tree_depth, graph_depth)
    assert satisfied.sum() == n - 1


@pytest.mark.parametrize("initialise", [spanning_tree_initialization, chordal_initialization])
def test_edges_are_used_against_their_direction(initialise, rng, ground_truth):
    R_gt, t_gt = ground_truth
    # every edge points from k+1 to k: the tree from vertex 0 must walk each one backwards
    pairs = [(k + 1, k) for k in range(59)] + [(50, 7), (33, 12)]
    R, t = initialise(make_graph(rng, R_gt, t_gt, pairs))
    assert angle_between(R, R_gt).max() < 1e-9
    np.testing.assert_allclose(t, t_gt, atol=1e-9)


def test_vertices_not_joined_to_the_gauge(rng, ground_truth):
    R_gt, t_gt = ground_truth
    # vertices 40..59 form their own component (no edge to 0..39)
    pairs = [(k, k + 1) for k in range(59) if k != 39] + [(3, 30), (45, 58)]
    graph = make_graph(rng, R_gt, t_gt, pairs)
    given_R, given_t = graph.rotations.copy(), graph.translations.copy()
    for initialise in (spanning_tree_initialization, chordal_initialization):
        R, t = initialise(graph)
        assert angle_between(R[:40], R_gt[:40]).max() < 1e-9
        assert np.array_equal(R[40:], given_R[40:]) and np.array_equal(t[40:], given_t[40:])
    # odometry composes the detached run from the current pose of its first vertex
    R, t = odometry_initialization(graph)
    assert np.array_equal(R[40], given_R[40]) and np.array_equal(t[40], given_t[40])
    rot_err, trans_err = edge_errors(graph, R, t)
    assert rot_err.max() < 1e-9 and trans_err.max() < 1e-9


@pytest.mark.parametrize("gap", [None, 0, 17, 58])
def test_vertices_joined_to_the_gauge_match_the_graph_components(rng, ground_truth, gap):
    """The chain shortcut (an edge between every pair of consecutive vertices) against scipy's components."""
    R_gt, t_gt = ground_truth
    pairs = [(k + 1, k) if k % 3 else (k, k + 1) for k in range(59) if k != gap] + [(5, 50)]
    graph = make_graph(rng, R_gt, t_gt, pairs)
    adjacency = sp.coo_matrix((np.ones(graph.num_edges), (graph.edge_i, graph.edge_j)), shape=(60, 60))
    _, component = connected_components(adjacency, directed=False)
    expected = component == component[graph.gauge_indices()[0]]
    assert np.array_equal(_vertices_joined_to_gauge(graph, graph.gauge_indices()), expected)
    assert expected.all() == (gap in (None, 17))  # the loop closure 5-50 bridges the gap at 17


# ------------------------------------------------------------------- chordal relaxation
def test_chordal_rotations_solve_the_relaxed_problem(rng, ground_truth):
    """Against a dense weighted least squares on the entries of R (residual R_j - R_i Z)."""
    R_gt, t_gt = ground_truth
    n = 25
    graph = make_graph(rng, R_gt[:n], t_gt[:n], chain_and_loops(rng, n, 30), rotation_noise=0.2,
                       translation_noise=0.3)
    i, j, Z = graph.edge_i, graph.edge_j, graph.measurement_rotations
    sqrt_w = np.sqrt(chordal_rotation_weights(graph.information))
    rows = []
    for k in range(graph.num_edges):  # reference code: plain loops
        for a in range(3):
            for b in range(3):
                row = np.zeros(9 * n)
                row[9 * j[k] + 3 * a + b] = 1.0
                for c in range(3):
                    row[9 * i[k] + 3 * a + c] -= Z[k, c, b]
                rows.append(sqrt_w[k] * row)
    A = np.array(rows)
    known = graph.rotations[0].ravel()
    x = np.linalg.lstsq(A[:, 9:], -A[:, :9] @ known, rcond=None)[0]
    expected = se3.project_to_so3(np.concatenate([known, x]).reshape(n, 3, 3))
    R, _ = chordal_initialization(graph)
    assert angle_between(R, expected).max() < 1e-10


def test_chordal_translations_are_the_weighted_least_squares_optimum(rng, ground_truth):
    """Zero gradient of sum_e r^T Omega_tt r, r = R_i^T (t_j - t_i) - Z_t, at the free vertices."""
    R_gt, t_gt = ground_truth
    graph = make_graph(rng, R_gt, t_gt, chain_and_loops(rng, 60, 40), fixed=(0, 33),
                       rotation_noise=0.1, translation_noise=0.5)
    R, t = chordal_initialization(graph)
    i, j = graph.edge_i, graph.edge_j
    r = np.einsum("mba,mb->ma", R[i], t[j] - t[i]) - graph.measurement_translations
    g = 2.0 * np.einsum("mab,mbc,mc->ma", R[i], graph.information[:, :3, :3], r)
    gradient = np.zeros_like(t)
    np.add.at(gradient, j, g)
    np.add.at(gradient, i, -g)
    scale = np.abs(g).max()
    assert scale > 1.0  # the problem is not trivially satisfied
    free = np.setdiff1d(np.arange(60), [0, 33])
    assert np.abs(gradient[free]).max() < 1e-9 * scale
    # perturbing the translations raises the cost: it is a minimum, not a saddle
    cost = np.einsum("ma,mab,mb->", r, graph.information[:, :3, :3], r)
    t2 = t.copy()
    t2[free] += rng.normal(size=(free.size, 3)) * 1e-3
    r2 = np.einsum("mba,mb->ma", R[i], t2[j] - t2[i]) - graph.measurement_translations
    assert np.einsum("ma,mab,mb->", r2, graph.information[:, :3, :3], r2) > cost


def test_chordal_raises_on_a_part_held_only_by_edges_without_information(rng, ground_truth):
    R_gt, t_gt = ground_truth
    graph = PoseGraph()
    for k in range(4):
        graph.add_vertex(k, R_gt[k], t_gt[k])
    info = np.eye(6)
    graph.add_edge(0, 1, np.eye(3), np.ones(3), info)
    graph.add_edge(1, 2, np.eye(3), np.ones(3), np.zeros((6, 6)))
    graph.add_edge(2, 3, np.eye(3), np.ones(3), info)
    with pytest.raises(GraphError, match="singular"):
        chordal_initialization(graph)


def _gtsam_orientations(factor_graph, n):
    values = gtsam.InitializePose3.computeOrientationsChordal(
        gtsam.InitializePose3.buildPose3graph(factor_graph))
    return np.array([values.atRot3(k).matrix() for k in range(n)])


def test_chordal_rotations_match_gtsam_initialize_pose3_on_sphere2500():
    path = dataset_path("sphere2500")
    graph = read_g2o(path)
    R, _ = chordal_initialization(graph)
    factors, values = gtsam.readG2o(str(path), True)
    n = graph.num_vertices

    # GTSAM's gauge is soft: a unit-precision prior on an anchor joined to vertex 0. Its relaxed
    # problem therefore shrinks the solution towards the anchor by (S + I)^-1, S ~ edge weights x
    # residuals, which turns into a small rotation after projection. With the edge weights scaled
    # down by eps (same ratios as ours) that effect vanishes linearly in eps.
    weights = chordal_rotation_weights(graph.information)
    eps = 1e-10
    scaled = gtsam.NonlinearFactorGraph()
    for k in range(factors.size()):
        factor = factors.at(k)
        keys = factor.keys()
        assert (keys[0], keys[1]) == (graph.edge_i[k], graph.edge_j[k])
        # GTSAM weighs an edge by the whitened first rotation axis, 1 / sigma for isotropic noise
        scaled.add(gtsam.BetweenFactorPose3(keys[0], keys[1], factor.measured(),
                                            gtsam.noiseModel.Isotropic.Sigma(6, 1.0 / (eps * weights[k]))))
    scaled.add(gtsam.PriorFactorPose3(0, values.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    assert angle_between(R, _gtsam_orientations(scaled, n)).max() < 1e-8

    # As GTSAM runs on the file (its own weights, soft gauge): close, not identical (measured 4.0e-3
    # rad at most, 1.6e-3 median).
    factors.add(gtsam.PriorFactorPose3(0, values.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    difference = angle_between(R, _gtsam_orientations(factors, n))
    assert difference.max() < 1e-2 and np.median(difference) < 3e-3


@pytest.mark.parametrize("name", ["sphere2500", "torus3D"])
def test_chordal_initialisation_beats_odometry_on_standard_chi2(name):
    graph = read_g2o(dataset_path(name))
    chi2 = {f.__name__: standard_chi2(graph, *f(graph)) for f in INITIALISERS}
    # measured: sphere2500 odometry 2.55e6, tree 2.29e6, chordal 1.23e3;
    #           torus3D   odometry 2.95e6, tree 1.30e6, chordal 1.55e4
    assert chi2["chordal_initialization"] < 0.01 * chi2["odometry_initialization"]
    assert chi2["chordal_initialization"] < 0.02 * chi2["spanning_tree_initialization"]
    # odometry composition reproduces the files' vertex estimates (made by composing odometry)
    assert chi2["odometry_initialization"] == pytest.approx(standard_chi2(graph), rel=1e-5)
