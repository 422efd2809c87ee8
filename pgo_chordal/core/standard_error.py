"""The standard error function: g2o ``EDGE_SE3:QUAT`` semantics (the baseline).

Conventions:

* Edge ``<Z, Omega>`` measures ``X_i^-1 X_j``. The residual is
  ``e = t2v_quat(E)`` with ``E = Z^-1 X_i^-1 X_j``: ``(t_E, q_x, q_y, q_z)`` of the
  unit quaternion of ``R_E`` normalised to ``q_w >= 0`` (g2o ``toVectorMQT``).
* Increments ``dx = (dt, dq_x, dq_y, dq_z)`` are composed on the RIGHT of each
  vertex, ``X <- X v2t_quat(dx)`` (g2o ``VertexSE3::oplusImpl``).
* ``Omega`` is the 6x6 information over ``(x, y, z, q_x, q_y, q_z)``; chi2 is
  ``sum_k e_k^T Omega_k e_k``, identical to g2o's ``activeChi2``.

The Jacobians are the closed form of g2o's ``computeEdgeSE3Gradient`` at
``dx = 0``. With ``q_E = (v, w)`` (``w >= 0``) the quaternion of ``R_E``,
``A = X_i^-1 X_j`` and Hamilton products:

* ``J_j``: ``E(dx) = E v2t(dx)``, so ``dt_E/d dt = R_E``, ``dq_E/d dq = w I + [v]_x``.
* ``J_i``: ``E(dx) = (Z^-1 v2t(dx)^-1 Z) E``, so ``dt_E/d dt = -R_Z^T``,
  ``dt_E/d dq = 2 R_Z^T [t_A]_x``, ``dq_E/d dq = -(w I - [v]_x) R_Z^T``.

Because the residual uses the ``q_w >= 0`` representative and the Jacobians are
built from that same representative, residuals and Jacobians agree wherever the
residual is differentiable, i.e. everywhere except at relative rotations of
exactly pi (``w = 0``), where the normalisation flips the sign of ``q_v``.
"""

from __future__ import annotations

import numpy as np

from pgo_chordal.core.se3 import relative, rotmat_to_quat, skew, v2t_quat

__all__ = ["DIM", "NAME", "chi2", "chi2_per_edge", "jacobians", "linearize", "relative_residuals", "residuals",
           "retract"]

NAME = "standard"
DIM = 6


def _measurement_error(Ri, ti, Rj, tj, ZR, Zt):
    """``A = X_i^-1 X_j`` and ``E = Z^-1 A`` as ``(R_A, t_A, R_E, t_E)``."""
    RA, tA = relative(Ri, ti, Rj, tj)
    RE, tE = _error_of_relative(RA, tA, np.swapaxes(ZR, -1, -2), Zt)
    return RA, tA, RE, tE


def _error_of_relative(RA, tA, ZRt, Zt):
    """``E = Z^-1 A`` from ``A = X_i^-1 X_j`` and the transposed measurement rotations."""
    return ZRt @ RA, (ZRt @ (tA - Zt)[..., None])[..., 0]


def residuals(Ri, ti, Rj, tj, ZR, Zt) -> np.ndarray:
    """``e = t2v_quat(Z^-1 X_i^-1 X_j)``, shape ``(M, 6)``."""
    _, _, RE, tE = _measurement_error(Ri, ti, Rj, tj, ZR, Zt)
    return np.concatenate([tE, _error_quaternion(RE)[..., :3]], axis=-1)


def relative_residuals(RA, tA, ZRt, Zt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`residuals` from the relative poses ``A = X_i^-1 X_j`` and ``Z_R^T`` computed beforehand.

    Returns ``(e (M, 6), R_E (M, 3, 3), q_E (M, 4))``: the rotation and quaternion of the
    error are what :func:`jacobians` needs besides ``t_A``.
    """
    RE, tE = _error_of_relative(RA, tA, ZRt, Zt)
    q = _error_quaternion(RE)
    return np.concatenate([tE, q[..., :3]], axis=-1), RE, q


def _error_quaternion(RE: np.ndarray) -> np.ndarray:
    """:func:`pgo_chordal.core.se3.rotmat_to_quat` (``w >= 0``) with a fast path for the usual small error rotations.

    Where ``trace(R) > 0`` (rotation below 120 degrees, ``w > 1/2``) the ``w`` branch
    ``w = sqrt(1 + trace) / 2``, ``v = vee(R - R^T) / (4 w)`` is well conditioned and
    needs no branch selection (Eigen's ``Quaternion(Matrix3)``, hence g2o, takes the same
    branch there); the result is normalised. Other rotations go through the general routine.
    """
    m = RE.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    q = np.empty((m.shape[0], 4))
    q[:, 3] = 0.5 * np.sqrt(np.maximum(1.0 + trace, 0.0))
    scale = 0.25 / np.where(trace > 0.0, q[:, 3], 1.0)
    q[:, 0] = (m[:, 2, 1] - m[:, 1, 2]) * scale
    q[:, 1] = (m[:, 0, 2] - m[:, 2, 0]) * scale
    q[:, 2] = (m[:, 1, 0] - m[:, 0, 1]) * scale
    # a matrix slightly off SO(3) (g2o keeps printed quaternions) gives a slightly non-unit q: normalise like g2o
    q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
    slow = ~(trace > 0.0)
    if np.any(slow):
        q[slow] = rotmat_to_quat(m[slow])
    return q.reshape(RE.shape[:-2] + (4,))


def jacobians(tA, RE, q, ZRt) -> tuple[np.ndarray, np.ndarray]:
    """``(J_i, J_j)`` (M, 6, 6) at ``dx = 0`` from ``t_A``, ``R_E``, ``q_E`` and ``Z_R^T`` (module docstring)."""
    v = q[..., :3]
    w = q[..., 3, None, None]
    eye = np.eye(3)
    skew_v = skew(v)
    batch = v.shape[:-1]

    Jj = np.zeros(batch + (6, 6))
    Jj[..., :3, :3] = RE
    Jj[..., 3:, 3:] = w * eye + skew_v

    Ji = np.zeros(batch + (6, 6))
    Ji[..., :3, :3] = -ZRt
    Ji[..., :3, 3:] = 2.0 * (ZRt @ skew(tA))
    Ji[..., 3:, 3:] = (skew_v - w * eye) @ ZRt
    return Ji, Jj


def linearize(Ri, ti, Rj, tj, ZR, Zt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals and their Jacobians w.r.t. right increments of ``X_i`` and ``X_j`` at ``dx = 0``.

    Returns ``(e (M, 6), J_i (M, 6, 6), J_j (M, 6, 6))``; Jacobian columns are
    ``(dt, dq_x, dq_y, dq_z)``.
    """
    RA, tA = relative(Ri, ti, Rj, tj)
    ZRt = np.swapaxes(ZR, -1, -2)
    e, RE, q = relative_residuals(RA, tA, ZRt, Zt)
    Ji, Jj = jacobians(tA, RE, q, ZRt)
    return e, Ji, Jj


def retract(R, t, dx, g2o_compatible: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``X <- X v2t_quat(dx)`` (g2o ``VertexSE3::oplusImpl``), ``dx = (dt, dq_xyz)`` of shape ``(N, 6)``.

    An increment with ``|dq| > 1`` is a half-turn here and no rotation in g2o
    (:func:`pgo_chordal.core.se3.v2t_quat`; ``g2o_compatible``). The product of two rotation
    matrices stays orthonormal to rounding; like g2o (which re-orthonormalises only every
    1000 updates) no projection is done.
    """
    dR, dt = v2t_quat(dx, g2o_compatible)
    return R @ dR, t + (R @ dt[..., None])[..., 0]


def chi2_per_edge(Ri, ti, Rj, tj, ZR, Zt, information) -> np.ndarray:
    """``e_k^T Omega_k e_k`` for every edge, shape ``(M,)``; ``information`` is ``(M, 6, 6)``."""
    e = residuals(Ri, ti, Rj, tj, ZR, Zt)
    return np.einsum("...i,...ij,...j->...", e, information, e)


def chi2(Ri, ti, Rj, tj, ZR, Zt, information) -> float:
    """``sum_k e_k^T Omega_k e_k``: g2o's ``activeChi2`` of the same graph and state."""
    return float(np.sum(chi2_per_edge(Ri, ti, Rj, tj, ZR, Zt, information)))
