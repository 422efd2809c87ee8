"""The chordal error function (paper eq. 13).

Conventions:

* Edge ``<Z, Omega_bar>`` measures ``X_i^-1 X_j``. The residual is the 12-vector
  ``e = flatten(X_i^-1 X_j) - flatten(Z)`` with ``flatten = (r1, r2, r3, t)``,
  ``r_k`` the k-th column of the rotation (see :func:`pgo_chordal.core.se3.flatten`).
* Increments ``dx = (dt, roll, pitch, yaw)`` (Euler, ``R = Rz Ry Rx``) are applied
  on the LEFT, ``X <- ev2t(dx) X``, and the rotation is re-orthonormalised
  (:func:`pgo_chordal.core.se3.project_to_so3`) after the update.
* ``Omega_bar`` is the 12x12 information of the residual (the unscented
  projection of the 6x6 standard one, see ``pgo_chordal.core.information``).

At ``dx = 0`` the Euler increment is ``I + sum_a dphi_a G_a`` to first order, so
with ``G_a`` the so(3) generators (docs/design.md §3.1):

* ``d e / d dphi_a`` (rows 0..8) ``= flatten_R(R_i^T G_a R_j)``, i.e. the block of
  column ``c`` of the rotation is ``-R_i^T [r_j,c]_x``;
* ``d e / d dt`` (rows 9..11) ``= R_i^T``; ``d e / d dphi`` (rows 9..11) ``= -R_i^T [t_j]_x``.

These form ``J_j``. The same left increment on both ends leaves ``X_i^-1 X_j``
unchanged, hence ``J_i = -J_j`` exactly: a solver needs only ``J_j``
(:func:`linearize_single`).
"""

from __future__ import annotations

import numpy as np

from pgo_chordal.core.se3 import ev2t, flatten, project_to_so3, relative, skew

__all__ = [
    "DIM",
    "NAME",
    "chi2",
    "chi2_per_edge",
    "jacobian_j",
    "linearize",
    "linearize_single",
    "nearest_rotation",
    "normal_blocks",
    "relative_residuals",
    "residuals",
    "retract",
]

NAME = "chordal"
DIM = 12


def residuals(Ri, ti, Rj, tj, ZR, Zt) -> np.ndarray:
    """``e = flatten(X_i^-1 X_j) - flatten(Z)``, shape ``(M, 12)``."""
    RA, tA = relative(Ri, ti, Rj, tj)
    return flatten(RA, tA) - flatten(ZR, Zt)


def relative_residuals(RA, tA, Z_flat) -> np.ndarray:
    """:func:`residuals` from the relative poses ``X_i^-1 X_j`` and ``flatten(Z)`` computed beforehand."""
    return flatten(RA, tA) - Z_flat


def _skew_stack_map() -> tuple[np.ndarray, np.ndarray]:
    """Where each entry of the flattened ``(12, 6)`` matrix
    ``P = [[0, -[a_0]_x], [0, -[a_1]_x], [0, -[a_2]_x], [I, -[a_3]_x]]`` comes from.

    Every entry is one entry of ``(a_0, a_1, a_2, a_3, 1)`` times a sign in ``{-1, 0, 1}``:
    returns ``(source (72,), sign (72,))``.
    """
    E = np.zeros((13, 12, 6))
    for k in range(4):
        for n in range(3):
            E[3 * k + n, 3 * k:3 * k + 3, 3:] = -skew(np.eye(3)[n])
    E[12, 9:, :3] = np.eye(3)
    E = E.reshape(13, 72)
    assert np.all(np.count_nonzero(E, axis=0) <= 1)
    return np.argmax(np.abs(E), axis=0), E.sum(axis=0)


_P_SOURCE, _P_SIGN = _skew_stack_map()
# P as one gather from the signed copies [a, -a, 0] (13 + 13 + 1 entries): no sign multiply per edge
_P_SIGNED_SOURCE = np.where(_P_SIGN > 0, _P_SOURCE, np.where(_P_SIGN < 0, _P_SOURCE + 13, 26))


def jacobian_j(Ri, Rj, tj) -> np.ndarray:
    """``J_j`` (M, 12, 6) w.r.t. the left increment of ``X_j`` at ``dx = 0`` (columns ``(dt, rpy)``).

    Rows 0..8 use the columns ``c`` of ``R_j``, rows 9..11 use ``t_j``: each block is
    ``-R_i^T [c]_x``; rows 9..11 of the ``dt`` columns are ``R_i^T``. With
    ``R^T [c]_x = [R^T c]_x R^T`` this is ``J_j = P blockdiag(R_i^T, R_i^T)``, where ``P``
    (see :func:`_skew_stack_map`) holds signed copies of ``a = (R_i^T R_j, R_i^T t_j)``
    (columns of the relative rotation, then the translation): one gather and one batched
    product, ``P`` read as ``(24, 3)`` times ``R_i^T``, instead of per-entry arithmetic on
    3-element inner loops. ``R_i^T`` is made contiguous first: numpy's batched matmul
    with a transposed view as the right operand is 2x slower. (No multi-threaded BLAS
    call: on a loaded 2-core machine OpenBLAS's spinning worker threads would slow the
    whole iteration down.)
    """
    Ri, Rj, tj = np.asarray(Ri, dtype=float), np.asarray(Rj, dtype=float), np.asarray(tj, dtype=float)
    batch = Rj.shape[:-2]
    m = int(np.prod(batch, dtype=np.int64))
    Rit = np.ascontiguousarray(np.swapaxes(Ri.reshape(m, 3, 3), -1, -2))
    a = np.empty((m, 27))
    a[:, :9] = np.swapaxes(Rit @ Rj.reshape(m, 3, 3), -1, -2).reshape(m, 9)
    a[:, 9:12] = (Rit @ tj.reshape(m, 3, 1))[..., 0]
    a[:, 12] = 1.0
    np.negative(a[:, :13], out=a[:, 13:26])
    a[:, 26] = 0.0
    P = np.take(a, _P_SIGNED_SOURCE, axis=1).reshape(m, 24, 3)
    return (P @ Rit).reshape(batch + (12, 6))


def linearize_single(Ri, ti, Rj, tj, ZR, Zt) -> tuple[np.ndarray, np.ndarray]:
    """Residuals and ``J_j`` (M, 12, 6) w.r.t. the left increment of ``X_j`` at ``dx = 0``.

    ``J_i = -J_j``. Jacobian columns are ``(dt, roll, pitch, yaw)``.
    """
    return residuals(Ri, ti, Rj, tj, ZR, Zt), jacobian_j(Ri, Rj, tj)


def normal_blocks(Ri, Rj, tj, e, information) -> tuple[np.ndarray, np.ndarray]:
    """Per-edge ``A = J_j^T Omega J_j`` (M, 6, 6) and ``g = J_j^T Omega e`` (M, 6).

    With ``J_i = -J_j`` these are all an edge adds to the normal equations:
    ``H_ii = H_jj = A``, ``H_ij = -A``, ``b_j = g``, ``b_i = -g``. ``A`` is symmetric up
    to rounding; the assembly reads each entry of ``H``'s lower triangle from one place.
    """
    J = jacobian_j(Ri, Rj, tj)
    OJ = information @ J
    A = np.swapaxes(J, -1, -2) @ OJ
    g = (e[..., None, :] @ OJ)[..., 0, :]
    return A, g


def linearize(Ri, ti, Rj, tj, ZR, Zt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(e (M, 12), J_i (M, 12, 6), J_j (M, 12, 6))`` with ``J_i = -J_j``."""
    e, J = linearize_single(Ri, ti, Rj, tj, ZR, Zt)
    return e, -J, J


def retract(R, t, dx) -> tuple[np.ndarray, np.ndarray]:
    """``X <- ev2t(dx) X`` with the rotation projected back onto SO(3); ``dx`` is ``(N, 6)``."""
    dR, dt = ev2t(dx)
    return nearest_rotation(dR @ R), (dR @ t[..., None])[..., 0] + dt


def nearest_rotation(M: np.ndarray, max_iterations: int = 3) -> np.ndarray:
    """The rotation closest to each near-orthonormal ``M`` (Frobenius), as :func:`pgo_chordal.core.se3.project_to_so3`.

    Newton's iteration for the polar factor, ``X <- (X + X^-T) / 2``, converges
    quadratically to the same ``U V^T`` as the SVD, keeping the sign of ``det``. After a
    retraction ``M`` is a product of rotations, orthonormal up to rounding, and one step
    reaches machine precision; further steps run only while some matrix is not yet
    orthonormal to 1e-12. Matrices still not orthonormal after ``max_iterations`` (far from
    SO(3)) or with ``det(M) <= 0`` go through the SVD.
    """
    M = np.asarray(M, dtype=float)
    X = M
    det_m = None
    for _ in range(max_iterations):
        a, b, c = X[..., :, 0], X[..., :, 1], X[..., :, 2]
        inverse_t = np.stack([_cross(b, c), _cross(c, a), _cross(a, b)], axis=-1)  # det(X) X^-T
        det = np.sum(a * inverse_t[..., :, 0], axis=-1)
        if det_m is None:
            det_m = det
        X = 0.5 * (X + inverse_t / det[..., None, None])
        gram_error = np.abs(np.swapaxes(X, -1, -2) @ X - np.eye(3)).max(axis=(-2, -1))
        if np.all(gram_error < 1e-12):
            break
    bad = ~(gram_error < 1e-12) | ~(det_m > 0)
    if np.any(bad):
        X = X.copy()
        X[bad] = project_to_so3(M[bad])
    return X


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # np.cross has a large fixed overhead on (..., 3) batches
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def chi2_per_edge(Ri, ti, Rj, tj, ZR, Zt, information) -> np.ndarray:
    """``e_k^T Omega_bar_k e_k`` per edge, shape ``(M,)``; ``information`` is ``(M, 12, 12)``."""
    e = residuals(Ri, ti, Rj, tj, ZR, Zt)
    return np.einsum("...i,...ij,...j->...", e, information, e)


def chi2(Ri, ti, Rj, tj, ZR, Zt, information) -> float:
    """``sum_k e_k^T Omega_bar_k e_k`` (the chordal cost, not comparable with the standard chi2)."""
    return float(np.sum(chi2_per_edge(Ri, ti, Rj, tj, ZR, Zt, information)))
