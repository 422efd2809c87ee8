"""The chordal error function (paper eq. 13).

Conventions:

* Edge ``<Z, Omega_bar>`` measures ``X_i^-1 X_j``. The residual is the 12-vector
  ``e = flatten(X_i^-1 X_j) - flatten(Z)`` with ``flatten = (r1, r2, r3, t)``,
  ``r_k`` the k-th column of the rotation (see :func:`pgo_chordal.se3.flatten`).
* Increments ``dx = (dt, roll, pitch, yaw)`` (Euler, ``R = Rz Ry Rx``) are applied
  on the LEFT, ``X <- ev2t(dx) X``, and the rotation is re-orthonormalised
  (:func:`pgo_chordal.se3.project_to_so3`) after the update.
* ``Omega_bar`` is the 12x12 information of the residual (the unscented
  projection of the 6x6 standard one, see ``pgo_chordal.information``).

At ``dx = 0`` the Euler increment is ``I + sum_a dphi_a G_a`` to first order, so
with ``G_a`` the so(3) generators (DESIGN.md §3):

* ``d e / d dphi_a`` (rows 0..8) ``= flatten_R(R_i^T G_a R_j)``, i.e. the block of
  column ``c`` of the rotation is ``-R_i^T [r_j,c]_x``;
* ``d e / d dt`` (rows 9..11) ``= R_i^T``; ``d e / d dphi`` (rows 9..11) ``= -R_i^T [t_j]_x``.

These form ``J_j``. The same left increment on both ends leaves ``X_i^-1 X_j``
unchanged, hence ``J_i = -J_j`` exactly: a solver needs only ``J_j``
(:func:`linearize_single`).
"""

from __future__ import annotations

import numpy as np

from .se3 import ev2t, flatten, project_to_so3, relative, skew

__all__ = ["DIM", "NAME", "chi2", "chi2_per_edge", "linearize", "linearize_single", "residuals", "retract"]

NAME = "chordal"
DIM = 12


def residuals(Ri, ti, Rj, tj, ZR, Zt) -> np.ndarray:
    """``e = flatten(X_i^-1 X_j) - flatten(Z)``, shape ``(M, 12)``."""
    RA, tA = relative(Ri, ti, Rj, tj)
    return flatten(RA, tA) - flatten(ZR, Zt)


def linearize_single(Ri, ti, Rj, tj, ZR, Zt) -> tuple[np.ndarray, np.ndarray]:
    """Residuals and ``J_j`` (M, 12, 6) w.r.t. the left increment of ``X_j`` at ``dx = 0``.

    ``J_i = -J_j``. Jacobian columns are ``(dt, roll, pitch, yaw)``.
    """
    e = residuals(Ri, ti, Rj, tj, ZR, Zt)
    Rit = np.swapaxes(Ri, -1, -2)
    batch = e.shape[:-1]
    # Rows 0..8 use the columns of R_j, rows 9..11 use t_j: one batched product
    # -R_i^T [c]_x for c in (r_j1, r_j2, r_j3, t_j).
    columns = np.concatenate([np.swapaxes(Rj, -1, -2), tj[..., None, :]], axis=-2)  # (..., 4, 3)
    rotation_block = -(Rit[..., None, :, :] @ skew(columns))  # (..., 4, 3, 3)
    J = np.zeros(batch + (12, 6))
    J[..., :, 3:] = rotation_block.reshape(batch + (12, 3))
    J[..., 9:, :3] = Rit
    return e, J


def linearize(Ri, ti, Rj, tj, ZR, Zt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(e (M, 12), J_i (M, 12, 6), J_j (M, 12, 6))`` with ``J_i = -J_j``."""
    e, J = linearize_single(Ri, ti, Rj, tj, ZR, Zt)
    return e, -J, J


def retract(R, t, dx) -> tuple[np.ndarray, np.ndarray]:
    """``X <- ev2t(dx) X`` with the rotation projected back onto SO(3); ``dx`` is ``(N, 6)``."""
    dR, dt = ev2t(dx)
    return project_to_so3(dR @ R), np.einsum("...ij,...j->...i", dR, t) + dt


def chi2_per_edge(Ri, ti, Rj, tj, ZR, Zt, information) -> np.ndarray:
    """``e_k^T Omega_bar_k e_k`` per edge, shape ``(M,)``; ``information`` is ``(M, 12, 12)``."""
    e = residuals(Ri, ti, Rj, tj, ZR, Zt)
    return np.einsum("...i,...ij,...j->...", e, information, e)


def chi2(Ri, ti, Rj, tj, ZR, Zt, information) -> float:
    """``sum_k e_k^T Omega_bar_k e_k`` (the chordal cost, not comparable with the standard chi2)."""
    return float(np.sum(chi2_per_edge(Ri, ti, Rj, tj, ZR, Zt, information)))
