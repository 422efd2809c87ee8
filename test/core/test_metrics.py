"""Metrics: chi2 under both error functions, rigid alignment, absolute trajectory error.

References: g2o's own ``activeChi2`` (pip ``g2opy``), the chordal residual recomputed with 4x4
homogeneous matrices, trajectories built with a known alignment and a known error, and ``evo``
(``evo.core``: Umeyama alignment and APE, as ``evo_ape --align``).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import dataset_path
from evo.core import metrics as evo_metrics
from evo.core import trajectory as evo_trajectory
from evo.core.geometry import umeyama_alignment
from g2o_reference import g2o_chi2

from pgo_chordal.core import se3
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.metrics import ATE, absolute_trajectory_error, align_rigid, chordal_chi2, standard_chi2
from pgo_chordal.io.g2o import read_g2o


def random_poses(rng, n, spread=10.0):
    return se3.exp_so3(rng.normal(size=(n, 3)) * 1.5), rng.normal(size=(n, 3)) * spread


def random_rigid(rng):
    return se3.exp_so3(rng.normal(size=3) * 2.0), rng.normal(size=3) * 20.0


def homogeneous(R, t):
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def noisy_graph(rng, n=30, m=70):
    R, t = random_poses(rng, n)
    graph = PoseGraph()
    for k in range(n):
        graph.add_vertex(k, R[k], t[k])
    pairs = [(k, k + 1) for k in range(n - 1)]
    pairs += [tuple(rng.choice(n, 2, replace=False)) for _ in range(m - len(pairs))]
    for a, b in pairs:
        ZR, Zt = se3.relative(R[a], t[a], R[b], t[b])
        A = rng.normal(size=(6, 6))
        graph.add_edge(a, b, ZR @ se3.exp_so3(rng.normal(size=3) * 0.1), Zt + rng.normal(size=3) * 0.2,
                       A @ A.T + np.eye(6))
    return graph


# ---------------------------------------------------------------------------------- chi2
@pytest.mark.parametrize("name", ["smallGrid3D", "sphere2500"])
def test_standard_chi2_equals_g2o_at_the_file_state(name):
    path = dataset_path(name)
    graph = read_g2o(path)
    assert standard_chi2(graph) == pytest.approx(g2o_chi2(graph), rel=1e-9)
    # g2o's own loader keeps the printed quaternions unnormalised (off by ~1e-7): rel 2e-8 measured
    assert standard_chi2(graph) == pytest.approx(g2o_chi2(path), rel=1e-7)


def test_standard_chi2_at_given_poses_equals_g2o(rng):
    graph = noisy_graph(rng)
    R, t = random_poses(rng, graph.num_vertices)
    ours = standard_chi2(graph, R, t)
    assert ours == pytest.approx(g2o_chi2(graph, R, t), rel=1e-9)
    assert ours == pytest.approx(standard_chi2(graph.with_poses(R, t)), rel=1e-15)
    assert ours != pytest.approx(standard_chi2(graph), rel=1e-3)


def test_chordal_chi2_against_homogeneous_matrices(rng):
    graph = noisy_graph(rng)
    B = rng.normal(size=(graph.num_edges, 12, 12))
    information_12d = B @ np.swapaxes(B, 1, 2) + np.eye(12)
    R, t = random_poses(rng, graph.num_vertices)
    T = homogeneous(R, t)
    Z = homogeneous(graph.measurement_rotations, graph.measurement_translations)
    expected = 0.0
    for k in range(graph.num_edges):  # reference code: plain loop over edges
        D = np.linalg.inv(T[graph.edge_i[k]]) @ T[graph.edge_j[k]] - Z[k]
        e = D[:3, :4].T.ravel()  # columns of R, then t (paper eq. 10)
        expected += e @ information_12d[k] @ e
    assert chordal_chi2(graph, information_12d, R, t) == pytest.approx(expected, rel=1e-12)
    assert chordal_chi2(graph.with_poses(R, t), information_12d) == pytest.approx(expected, rel=1e-12)


def test_both_chi2_vanish_at_exact_measurements(rng):
    R, t = random_poses(rng, 12)
    graph = PoseGraph()
    for k in range(12):
        graph.add_vertex(k, R[k], t[k])
    for a, b in [(k, k + 1) for k in range(11)] + [(0, 7), (9, 2)]:
        graph.add_edge(a, b, *se3.relative(R[a], t[a], R[b], t[b]), information=np.eye(6) * 50.0)
    assert standard_chi2(graph) < 1e-20
    assert chordal_chi2(graph, np.broadcast_to(np.eye(12) * 50.0, (graph.num_edges, 12, 12))) < 1e-20


# ------------------------------------------------------------------------------- alignment
def test_align_rigid_recovers_a_known_transform(rng):
    P = rng.normal(size=(40, 3)) * 5.0
    R, t = random_rigid(rng)
    R_fit, t_fit = align_rigid(P, P @ R.T + t)
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)


def test_align_rigid_never_returns_a_reflection(rng):
    P = rng.normal(size=(30, 3))
    Q = P * np.array([1.0, 1.0, -1.0])  # a mirror image: the best orthogonal fit is a reflection
    R_fit, _ = align_rigid(P, Q)
    assert np.linalg.det(R_fit) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R_fit @ R_fit.T, np.eye(3), atol=1e-12)


def test_align_rigid_matches_evo_umeyama_on_noisy_points(rng):
    P = rng.normal(size=(50, 3)) * 5.0
    R, t = random_rigid(rng)
    Q = P @ R.T + t + rng.normal(size=P.shape) * 0.5
    R_evo, t_evo, scale = umeyama_alignment(P.T, Q.T, with_scale=False)
    assert scale == 1.0
    R_fit, t_fit = align_rigid(P, Q)
    np.testing.assert_allclose(R_fit, R_evo, atol=1e-12)
    np.testing.assert_allclose(t_fit, t_evo, atol=1e-10)


def test_align_rigid_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="align_rigid"):
        align_rigid(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="align_rigid"):
        align_rigid(np.zeros((0, 3)), np.zeros((0, 3)))


# ------------------------------------------------------------------------------------- ATE
def test_ate_is_zero_for_identical_trajectories(rng):
    R, t = random_poses(rng, 50)
    for align in (True, False):
        ate = absolute_trajectory_error(R, t, R, t, align=align)
        assert ate.position_rmse_m < 1e-12 and ate.position_max_m < 1e-12
        assert ate.rotation_rmse_rad < 1e-7 and ate.rotation_max_rad < 1e-7


def known_error_trajectory(rng, n=80):
    """Ground truth and an estimate whose best rigid alignment is the identity, with known errors.

    Position offsets are orthogonal (as n-vectors, per coordinate) to the constant vector and to
    the centred ground-truth coordinates, so the cross-covariance Umeyama maximises stays the
    symmetric positive-definite ground-truth scatter and the optimal alignment is the identity.
    """
    R_gt, t_gt = random_poses(rng, n)
    basis = np.column_stack([np.ones(n), t_gt - t_gt.mean(axis=0)])
    offsets = rng.normal(size=(n, 3)) * 0.3
    offsets -= basis @ np.linalg.lstsq(basis, offsets, rcond=None)[0]
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, 0.5, size=n)
    R_est = R_gt @ se3.exp_so3(axes * angles[:, None])
    return (R_gt, t_gt), (R_est, t_gt + offsets), np.linalg.norm(offsets, axis=1), angles


def test_ate_equals_the_known_error_of_a_known_perturbation(rng):
    (R_gt, t_gt), (R_est, t_est), position_errors, angles = known_error_trajectory(rng)
    for align in (False, True):
        ate = absolute_trajectory_error(R_est, t_est, R_gt, t_gt, align=align)
        assert ate.position_rmse_m == pytest.approx(np.sqrt(np.mean(position_errors**2)), rel=1e-12)
        assert ate.position_max_m == pytest.approx(position_errors.max(), rel=1e-12)
        assert ate.rotation_rmse_rad == pytest.approx(np.sqrt(np.mean(angles**2)), rel=1e-10)
        assert ate.rotation_max_rad == pytest.approx(angles.max(), rel=1e-10)
    np.testing.assert_allclose(ate.alignment_rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ate.alignment_translation, 0.0, atol=1e-12)


def test_ate_is_invariant_to_a_rigid_transform_of_the_estimate(rng):
    (R_gt, t_gt), (R_est, t_est), position_errors, angles = known_error_trajectory(rng)
    G_R, G_t = random_rigid(rng)
    moved_R, moved_t = se3.compose(G_R, G_t, R_est, t_est)
    aligned = absolute_trajectory_error(moved_R, moved_t, R_gt, t_gt, align=True)
    assert aligned.position_rmse_m == pytest.approx(np.sqrt(np.mean(position_errors**2)), rel=1e-10)
    assert aligned.rotation_rmse_rad == pytest.approx(np.sqrt(np.mean(angles**2)), rel=1e-9)
    assert aligned.rotation_max_rad == pytest.approx(angles.max(), rel=1e-9)
    np.testing.assert_allclose(aligned.alignment_rotation, G_R.T, atol=1e-12)
    # without alignment the transform shows up in full
    unaligned = absolute_trajectory_error(moved_R, moved_t, R_gt, t_gt, align=False)
    assert unaligned.position_rmse_m > 10.0 * aligned.position_rmse_m


def _evo_trajectory(R, t):
    return evo_trajectory.PoseTrajectory3D(poses_se3=list(homogeneous(R, t)), timestamps=np.arange(len(t)))


def _evo_ape(reference, estimate, relation):
    ape = evo_metrics.APE(relation)
    ape.process_data((reference, estimate))
    return (ape.get_statistic(evo_metrics.StatisticsType.rmse),
            ape.get_statistic(evo_metrics.StatisticsType.max))


def test_ate_matches_evo_ape_with_alignment(rng):
    R_gt, t_gt = random_poses(rng, 120)
    G_R, G_t = random_rigid(rng)
    noisy_R = R_gt @ se3.exp_so3(rng.normal(size=(120, 3)) * 0.1)
    noisy_t = t_gt + rng.normal(size=(120, 3)) * 0.4
    R_est, t_est = se3.compose(G_R, G_t, noisy_R, noisy_t)

    reference, estimate = _evo_trajectory(R_gt, t_gt), _evo_trajectory(R_est, t_est)
    estimate.align(reference, correct_scale=False)  # what `evo_ape --align` does
    evo_position = _evo_ape(reference, estimate, evo_metrics.PoseRelation.translation_part)
    evo_rotation = _evo_ape(reference, estimate, evo_metrics.PoseRelation.rotation_angle_rad)

    ate = absolute_trajectory_error(R_est, t_est, R_gt, t_gt)
    assert isinstance(ate, ATE)
    assert (ate.position_rmse_m, ate.position_max_m) == pytest.approx(evo_position, rel=1e-9)
    assert (ate.rotation_rmse_rad, ate.rotation_max_rad) == pytest.approx(evo_rotation, rel=1e-7)


def test_ate_rejects_mismatched_trajectories(rng):
    R, t = random_poses(rng, 10)
    with pytest.raises(ValueError, match="shapes differ"):
        absolute_trajectory_error(R, t, R[:9], t[:9])
