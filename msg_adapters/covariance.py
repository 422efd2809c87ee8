"""Covariance re-parametrisation between ROS messages and the standard error.

Conventions:

* **ROS** (``geometry_msgs/PoseWithCovariance.covariance``): 36 floats, a row-major
  6x6 matrix over ``(x, y, z, rot_x, rot_y, rot_z)``; the rotation part is a small
  rotation vector (radians, ``R_true = R exp([rot]_x)``).
* **Standard** (g2o ``EDGE_SE3:QUAT``, :mod:`pgo_chordal.core.graph`'s information): a
  6x6 matrix over ``(x, y, z, q_x, q_y, q_z)``, the imaginary part of the unit quaternion
  (``q_w >= 0``) of the same perturbation.

Both are read as perturbations of the same pose along the same axes -- the pose's own
(body) axes, a right perturbation ``X_true = X exp(delta)``, which is what g2o's error
``t2v(Z^-1 X_i^-1 X_j)`` measures. So the conversion is the change of rotation
parameter alone: ``q_v = sin(|rot|/2) rot/|rot| = rot/2 + O(|rot|^3)``, to first
order ``J = diag(1, 1, 1, 1/2, 1/2, 1/2)`` and ``cov_std = J cov_ros J^T``. A covariance
given along other axes (e.g. the parent frame's) is brought to body axes first with
:func:`rotate_covariance`.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = [
    "ROS_TO_STANDARD_SCALE",
    "covariance_to_information",
    "information_from_sigmas",
    "ros_covariance_to_standard",
    "rotate_covariance",
    "standard_covariance_to_ros",
]

# Diagonal of J = d(x, y, z, q_x, q_y, q_z) / d(x, y, z, rot_x, rot_y, rot_z) at rot = 0.
ROS_TO_STANDARD_SCALE = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])


def _as_6x6(cov) -> np.ndarray:
    """``(..., 36)`` row-major or ``(..., 6, 6)`` -> float ``(..., 6, 6)`` (a copy)."""
    a = np.array(cov, dtype=float)
    if a.shape[-1:] == (36,):
        return a.reshape(a.shape[:-1] + (6, 6))
    if a.shape[-2:] == (6, 6):
        return a
    raise ValueError(f"a covariance must have shape (..., 36) or (..., 6, 6), got {a.shape}")


def ros_covariance_to_standard(cov_ros) -> np.ndarray:
    """ROS ``(x, y, z, rot)`` covariance (36 row-major or 6x6) -> standard ``(x, y, z, q_v)`` 6x6.

    ``cov_std = J cov_ros J^T`` with ``J = diag(1, 1, 1, 1/2, 1/2, 1/2)``; batched over leading axes.
    """
    c = _as_6x6(cov_ros)
    return c * ROS_TO_STANDARD_SCALE[:, None] * ROS_TO_STANDARD_SCALE[None, :]


def standard_covariance_to_ros(cov_standard) -> list[float]:
    """Standard 6x6 covariance -> the 36 row-major floats of a ROS message (inverse of the above)."""
    c = _as_6x6(cov_standard)
    if c.shape != (6, 6):
        raise ValueError(f"expected one 6x6 covariance, got shape {c.shape}")
    inverse_scale = 1.0 / ROS_TO_STANDARD_SCALE
    return (c * inverse_scale[:, None] * inverse_scale[None, :]).reshape(36).tolist()


def rotate_covariance(cov, rotation) -> np.ndarray:
    """Covariance of ``(x, y, z, rot)`` (or ``q_v``) re-expressed along rotated axes.

    ``rotation`` maps coordinates along the old axes to the new ones (``v_new = R v_old``)
    and acts on both 3-blocks: ``C_new = B C B^T``, ``B = blockdiag(R, R)``. For a pose
    ``(R, t)`` and a covariance along its parent's axes, ``rotate_covariance(C, R.T)``
    gives it along the body axes this module assumes. Batched over leading axes.
    """
    c = _as_6x6(cov)
    r = np.asarray(rotation, dtype=float)
    block = np.zeros(np.broadcast_shapes(r.shape[:-2], c.shape[:-2]) + (6, 6))
    block[..., :3, :3] = r
    block[..., 3:, 3:] = r
    return block @ c @ np.swapaxes(block, -1, -2)


def covariance_to_information(cov, symmetry_tolerance: float = 1e-9) -> np.ndarray:
    """Information ``cov^-1`` of one 6x6 covariance (any parametrisation), checked first.

    Raises ``ValueError`` if ``cov`` is not finite, not symmetric (``|C - C^T|_max >
    symmetry_tolerance * |C|_max``) or not positive definite (its Cholesky factorisation
    fails). The inverse goes through the Cholesky factor and is returned exactly symmetric.
    Incoming messages are screened with :mod:`msg_adapters.validation`, which reports the
    same conditions as reasons instead of raising.
    """
    c = _as_6x6(cov)
    if c.shape != (6, 6):
        raise ValueError(f"expected one 6x6 covariance, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("covariance has non-finite entries")
    scale = np.max(np.abs(c))
    if np.max(np.abs(c - c.T)) > symmetry_tolerance * scale:
        raise ValueError("covariance is not symmetric")
    try:
        factor = scipy.linalg.cho_factor(0.5 * (c + c.T), lower=True)
    except np.linalg.LinAlgError as exc:
        raise ValueError("covariance is not positive definite") from exc
    information = scipy.linalg.cho_solve(factor, np.eye(6))
    return 0.5 * (information + information.T)


def information_from_sigmas(sigma_xyz, sigma_rpy) -> np.ndarray:
    """Standard-parametrisation information of independent per-axis standard deviations.

    ``sigma_xyz`` (metres) and ``sigma_rpy`` (radians, about x, y, z: for small angles
    roll/pitch/yaw and rotation-vector components coincide) are ROS units, each a scalar
    or 3 values. Returns ``diag(1/sigma_xyz^2, 1/(sigma_rpy/2)^2)``, i.e. the inverse of
    :func:`ros_covariance_to_standard` of ``diag(sigma^2)``. Raises ``ValueError`` unless
    every sigma is finite and positive.
    """
    sigmas = np.concatenate([np.broadcast_to(np.asarray(sigma_xyz, dtype=float), (3,)),
                             np.broadcast_to(np.asarray(sigma_rpy, dtype=float), (3,))])
    if not np.all(np.isfinite(sigmas) & (sigmas > 0)):
        raise ValueError(f"sigmas must be finite and positive, got {sigmas.tolist()}")
    return np.diag(1.0 / (sigmas * ROS_TO_STANDARD_SCALE) ** 2)
