"""Quality measures of a pose-graph estimate: chi2 under each error function, trajectory error.

* :func:`standard_chi2` is ``sum_k e_k^T Omega_k e_k`` with the standard (g2o ``EDGE_SE3:QUAT``)
  residual and the graph's 6x6 information: the number that compares results across error
  functions (the paper's "reprojected" chi2).
* :func:`chordal_chi2` is the same sum with the 12-D chordal residual and 12x12 information.
* Both scale each edge's information by the graph's edge weight (``PoseGraph.edge_weights``,
  1.0 unless changed): an edge disabled with weight 0 contributes nothing.
* :func:`absolute_trajectory_error` is the ATE of an estimate against ground truth, after
  (optionally) a rigid SE(3) alignment of the positions: Umeyama's closed form *without* scale,
  which is what ``evo_ape --align`` does.

Poses are ``(R (N, 3, 3), t (N, 3))`` as in :mod:`pgo_chordal.core.se3`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.core import chordal_error, se3, standard_error
from pgo_chordal.core.graph import PoseGraph

__all__ = ["ATE", "absolute_trajectory_error", "align_rigid", "chordal_chi2", "standard_chi2"]


def _edge_endpoints(graph: PoseGraph, R: np.ndarray | None, t: np.ndarray | None):
    R = graph.rotations if R is None else np.asarray(R, dtype=float)
    t = graph.translations if t is None else np.asarray(t, dtype=float)
    ei, ej = graph.edge_i, graph.edge_j
    return R[ei], t[ei], R[ej], t[ej]


def _weighted_sum_of_squares(e: np.ndarray, information: np.ndarray) -> float:
    return float(np.einsum("ma,mab,mb->", e, information, e))


def standard_chi2(graph: PoseGraph, R: np.ndarray | None = None, t: np.ndarray | None = None) -> float:
    """``sum e^T Omega e`` of the standard residuals at ``(R, t)`` (default: the graph's poses)."""
    e = standard_error.residuals(*_edge_endpoints(graph, R, t), graph.measurement_rotations,
                                 graph.measurement_translations)
    return _weighted_sum_of_squares(e, graph.information * graph.edge_weights[:, None, None])


def chordal_chi2(graph: PoseGraph, information_12d: np.ndarray, R: np.ndarray | None = None,
                 t: np.ndarray | None = None) -> float:
    """``sum e^T Omega_bar e`` of the 12-D chordal residuals; ``information_12d`` is ``(M, 12, 12)``."""
    e = chordal_error.residuals(*_edge_endpoints(graph, R, t), graph.measurement_rotations,
                                graph.measurement_translations)
    return _weighted_sum_of_squares(e, np.asarray(information_12d, dtype=float) * graph.edge_weights[:, None, None])


def align_rigid(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform ``(R, t)`` minimising ``sum_k |Q_k - (R P_k + t)|^2`` (no scale).

    Horn / Umeyama closed form: ``R = U diag(1, 1, det(U V^T)) V^T`` from the SVD
    ``U S V^T`` of the cross-covariance of the centred point sets, ``t = mean(Q) - R mean(P)``.
    ``P`` and ``Q`` are ``(N, 3)`` with corresponding rows.
    """
    P = np.asarray(P, dtype=float)
    Q = np.asarray(Q, dtype=float)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3 or P.shape[0] == 0:
        raise ValueError(f"align_rigid: expected two (N, 3) arrays with N >= 1, got {P.shape} and {Q.shape}")
    mean_P, mean_Q = P.mean(axis=0), Q.mean(axis=0)
    cross_covariance = (Q - mean_Q).T @ (P - mean_P)
    U, _, Vt = np.linalg.svd(cross_covariance)
    reflection_fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ reflection_fix @ Vt
    return R, mean_Q - R @ mean_P


@dataclass(frozen=True)
class ATE:
    """Absolute trajectory error of an estimate against ground truth.

    Position errors are ``|t_gt,k - (R_a t_est,k + t_a)|`` in metres and rotation errors the angle
    of ``R_gt,k^T (R_a R_est,k)`` in radians, where ``(R_a, t_a)`` is the alignment (identity
    when alignment is off).
    """

    position_rmse_m: float
    position_max_m: float
    rotation_rmse_rad: float
    rotation_max_rad: float
    alignment_rotation: np.ndarray
    alignment_translation: np.ndarray


def absolute_trajectory_error(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
                              align: bool = True) -> ATE:
    """ATE of ``(R_est, t_est)`` against ``(R_gt, t_gt)``, both ``(N, 3, 3)`` / ``(N, 3)``.

    With ``align=True`` the estimate is first moved by the rigid SE(3) transform that best fits its
    *positions* onto the ground-truth positions (:func:`align_rigid`: Umeyama without scale, as
    ``evo_ape --align``); that transform is applied to the whole poses, so the rotation errors are
    measured after the alignment rotation too.
    """
    R_est, t_est = np.asarray(R_est, dtype=float), np.asarray(t_est, dtype=float)
    R_gt, t_gt = np.asarray(R_gt, dtype=float), np.asarray(t_gt, dtype=float)
    if R_est.shape != R_gt.shape or t_est.shape != t_gt.shape or t_est.shape != R_est.shape[:-1]:
        raise ValueError(f"absolute_trajectory_error: shapes differ: estimate {R_est.shape}, "
                         f"{t_est.shape}; ground truth {R_gt.shape}, {t_gt.shape}")
    if align:
        R_align, t_align = align_rigid(t_est, t_gt)
    else:
        R_align, t_align = np.eye(3), np.zeros(3)
    R_aligned, t_aligned = se3.compose(R_align, t_align, R_est, t_est)
    position_error = np.linalg.norm(t_gt - t_aligned, axis=1)
    rotation_error = np.linalg.norm(se3.log_so3(np.swapaxes(R_gt, -1, -2) @ R_aligned), axis=1)
    return ATE(
        position_rmse_m=float(np.sqrt(np.mean(position_error**2))),
        position_max_m=float(position_error.max()),
        rotation_rmse_rad=float(np.sqrt(np.mean(rotation_error**2))),
        rotation_max_rad=float(rotation_error.max()),
        alignment_rotation=R_align,
        alignment_translation=t_align,
    )
