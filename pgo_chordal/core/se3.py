"""Batched SE(3) / SO(3) helpers.

Conventions (stated once, used everywhere in the package):

* A pose is a pair ``(R, t)``: ``R`` a rotation matrix of shape ``(..., 3, 3)``
  and ``t`` a translation of shape ``(..., 3)``. It maps points of the body frame
  into the world frame, ``p_world = R @ p_body + t``.
* Quaternions are stored ``(q_x, q_y, q_z, q_w)`` -- the order of the g2o file
  format -- Hamilton convention, active rotation.
* Euler angles are ``(roll, pitch, yaw)`` with ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``
  (g2o's ``internal::fromEuler`` convention).
* ``flatten(R, t) = (r1, r2, r3, t)`` with ``r_k`` the k-th *column* of ``R``
  (paper eq. 10); its inverse projects the 3x3 block back onto SO(3).
* ``t2v_quat`` / ``v2t_quat`` are g2o's ``toVectorMQT`` / ``fromVectorMQT``: the
  6-vector ``(t, q_x, q_y, q_z)`` of the unit quaternion normalised to ``q_w >= 0``.

Every function is vectorised over any number of leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "adjoint",
    "compose",
    "euler_to_rotmat",
    "ev2t",
    "flatten",
    "identity",
    "inverse",
    "log_so3",
    "exp_so3",
    "project_to_so3",
    "quat_to_rotmat",
    "relative",
    "rotmat_to_euler",
    "rotmat_to_quat",
    "skew",
    "so3_generators",
    "t2v_quat",
    "transform_points",
    "unflatten",
    "v2t_quat",
]


def identity(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` identity poses."""
    return np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3))


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices ``[v]_x`` with ``[v]_x @ w == cross(v, w)``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def adjoint(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``Ad_T`` ``(..., 6, 6)`` of poses for twists ordered ``(rho, phi)``: ``[[R, [t]x R], [0, R]]``.

    ``T Exp(xi) = Exp(Ad_T xi) T``, so ``X Exp(xi) Y = X Y Exp(Ad_{Y^-1} xi)``.
    """
    R = np.asarray(R, dtype=float)
    out = np.zeros(R.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., :3, 3:] = skew(t) @ R
    return out


def so3_generators() -> np.ndarray:
    """The so(3) generators ``G_x, G_y, G_z`` stacked as ``(3, 3, 3)``."""
    return skew(np.eye(3))


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``(x, y, z, w)``; the input is normalised first."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


_LARGEST_COMPONENT = np.array([3, 0, 1, 2])  # Shepperd's branch (w, x, y, z largest) -> its index in (x, y, z, w)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(x, y, z, w)`` with ``w >= 0`` of rotation matrices.

    Uses the numerically stable branch on the largest of ``(w, x, y, z)``
    (Shepperd's method), so it is exact near 180 degree rotations too.
    """
    R = np.asarray(R, dtype=float)
    batch = R.shape[:-2]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R.reshape(-1, 9).T
    # 4*w^2, 4*x^2, 4*y^2, 4*z^2 up to the common +1
    diag = np.stack([r00 + r11 + r22, r00 - r11 - r22, r11 - r00 - r22, r22 - r00 - r11], axis=1)
    branch = np.argmax(diag, axis=1)
    rows = np.arange(diag.shape[0])
    s = np.sqrt(np.maximum(1.0 + diag[rows, branch], 1e-300)) * 2.0
    # (x, y, z, w) times s, one row of four a branch, each rotation's own branch picked (a masked assignment per
    # branch and component was 3x slower at 50k rotations); the largest component itself is s / 4
    a, b, c = r21 - r12, r02 - r20, r10 - r01
    d, e, f = r01 + r10, r02 + r20, r12 + r21
    # zeros, not empty: the slot of the largest component is never written, and garbage there (a NaN or inf) made
    # the division warn before the slot is overwritten
    numerators = np.zeros((diag.shape[0], 4, 4))
    numerators[:, 0, 0], numerators[:, 0, 1], numerators[:, 0, 2] = a, b, c
    numerators[:, 1, 1], numerators[:, 1, 2], numerators[:, 1, 3] = d, e, a
    numerators[:, 2, 0], numerators[:, 2, 2], numerators[:, 2, 3] = d, f, b
    numerators[:, 3, 0], numerators[:, 3, 1], numerators[:, 3, 3] = e, f, c
    q = numerators[rows, branch] / s[:, None]
    q[rows, _LARGEST_COMPONENT[branch]] = 0.25 * s
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(batch + (4,))


def euler_to_rotmat(rpy: np.ndarray) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` of ``(roll, pitch, yaw)``."""
    rpy = np.asarray(rpy, dtype=float)
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp, sp = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    cy, sy = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
    out = np.empty(rpy.shape[:-1] + (3, 3))
    out[..., 0, 0] = cy * cp
    out[..., 0, 1] = cy * sp * sr - sy * cr
    out[..., 0, 2] = cy * sp * cr + sy * sr
    out[..., 1, 0] = sy * cp
    out[..., 1, 1] = sy * sp * sr + cy * cr
    out[..., 1, 2] = sy * sp * cr - cy * sr
    out[..., 2, 0] = -sp
    out[..., 2, 1] = cp * sr
    out[..., 2, 2] = cp * cr
    return out


def rotmat_to_euler(R: np.ndarray) -> np.ndarray:
    """``(roll, pitch, yaw)`` of ``R = Rz(yaw) Ry(pitch) Rx(roll)``, pitch in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation matrices of rotation vectors ``w`` (axis * angle)."""
    w = np.asarray(w, dtype=float)
    theta2 = np.sum(w * w, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-16
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = skew(w)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (inverse of :func:`exp_so3`), angle in [0, pi].

    Goes through the quaternion, which is accurate over the whole range.
    """
    q = rotmat_to_quat(R)  # w >= 0, so the angle is in [0, pi]
    v = q[..., :3]
    sin_half = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(sin_half, q[..., 3])
    small = sin_half < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, sin_half))
    return v * scale[..., None]


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius norm) to each 3x3 matrix: SVD with the determinant fixed."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def compose(Ra, ta, Rb, tb):
    """``X_a X_b``."""
    return Ra @ Rb, np.einsum("...ij,...j->...i", Ra, tb) + ta


def inverse(R, t):
    """``X^-1``."""
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("...ij,...j->...i", Rt, t)


def relative(Ri, ti, Rj, tj):
    """``X_i^-1 X_j`` without forming the inverse explicitly."""
    Rit = np.swapaxes(Ri, -1, -2)
    return Rit @ Rj, np.einsum("...ij,...j->...i", Rit, tj - ti)


def transform_points(R, t, p):
    """``R p + t`` for batches of poses and points."""
    return np.einsum("...ij,...j->...i", R, p) + t


def flatten(R, t) -> np.ndarray:
    """``(r1, r2, r3, t)``: the columns of ``R`` then ``t`` (paper eq. 10), shape ``(..., 12)``."""
    R = np.asarray(R, dtype=float)
    cols = np.swapaxes(R, -1, -2).reshape(R.shape[:-2] + (9,))
    return np.concatenate([cols, np.asarray(t, dtype=float)], axis=-1)


def unflatten(v: np.ndarray, project: bool = True):
    """Inverse of :func:`flatten`; the rotation block is projected onto SO(3) unless told not to."""
    v = np.asarray(v, dtype=float)
    M = np.swapaxes(v[..., :9].reshape(v.shape[:-1] + (3, 3)), -1, -2)
    if project:
        M = project_to_so3(M)
    return M, v[..., 9:12].copy()


def t2v_quat(R, t) -> np.ndarray:
    """g2o ``toVectorMQT``: ``(t, q_x, q_y, q_z)`` with the quaternion normalised to ``q_w >= 0``."""
    return np.concatenate([np.asarray(t, dtype=float), rotmat_to_quat(R)[..., :3]], axis=-1)


def v2t_quat(v: np.ndarray, g2o_compatible: bool = False):
    """Pose of a ``(t, q_x, q_y, q_z)`` 6-vector, g2o's ``fromVectorMQT``: ``q_w = sqrt(1 - |q_v|^2)``.

    A vector part of norm > 1 has no such ``q_w``: here it is normalised (``q_w = 0``, the half-turn
    about it, the nearest unit quaternion); g2o (``fromCompactQuaternion``) returns the identity
    rotation instead, which ``g2o_compatible=True`` reproduces. Inside the unit ball both agree.
    """
    v = np.asarray(v, dtype=float)
    return quat_to_rotmat(quat_from_vector(v[..., 3:6], g2o_compatible)), v[..., :3].copy()


def quat_from_vector(qv: np.ndarray, g2o_compatible: bool = False) -> np.ndarray:
    """The quaternion ``(x, y, z, w)`` of :func:`v2t_quat`'s vector part ``qv (..., 3)``."""
    n2 = np.sum(qv * qv, axis=-1, keepdims=True)
    inside = n2 <= 1.0
    qw = np.sqrt(np.where(inside, 1.0 - n2, 0.0))
    if g2o_compatible:
        qw = np.where(inside, qw, 1.0)
        qv = np.where(inside, qv, 0.0)
    else:
        qv = np.where(inside, qv, qv / np.sqrt(np.where(inside, 1.0, n2)))
    return np.concatenate([qv, qw], axis=-1)


def ev2t(v: np.ndarray):
    """Pose of a ``(t, roll, pitch, yaw)`` 6-vector (the chordal error's increment)."""
    v = np.asarray(v, dtype=float)
    return euler_to_rotmat(v[..., 3:6]), v[..., :3].copy()
