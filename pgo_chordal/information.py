"""Information projection between the standard 6-D and the chordal 12-D error spaces.

The chordal error (paper eq. 13) lives in the 12-D space of ``flatten(X)``, but an
edge's uncertainty is given as a 6x6 information matrix ``Omega`` over the standard
parametrisation ``delta = (dt, dq_x, dq_y, dq_z)`` (g2o ``EDGE_SE3:QUAT``). The
projection follows the paper (IV-A, V-E) and its reference implementation
(g2o's ``sampleUnscented`` / ``reconstructGaussian`` in ``g2o/stuff/unscented.h``,
used by the g2o_chordal_plugin's ``_remapInformationMatrix``):

* Unscented transform with ``alpha = 1e-3``, ``beta = 2``, ``lambda = alpha^2 n``:
  sigma points ``0, +L_k, -L_k`` with ``L`` the lower Cholesky factor of
  ``(n + lambda) Sigma``; mean weights ``lambda/(n+lambda)`` (centre) and
  ``1/(2(n+lambda))``; covariance weight of the centre
  ``lambda/(n+lambda) + 1 - alpha^2 + beta``, of the others ``1/(2(n+lambda))``.
* 6-D -> 12-D: ``Sigma = Omega^-1``; each 6-D sigma point ``delta`` is a *right*
  perturbation of the measurement, mapped to ``flatten(Z v2t_quat(delta))``; the
  12-D mean and covariance are reconstructed from the mapped points.
* The 12-D covariance has (to first order) rank 6, so it is conditioned before being
  inverted: with ``Sigma_bar = U S U^T`` (SVD), every singular value below
  ``epsilon`` gets ``epsilon`` added (``S_hat``) and
  ``Omega_bar = (U S_hat U^T)^-1 = U S_hat^-1 U^T``.
* 12-D -> 6-D (the inverse projection): the 12-D Gaussian ``N(flatten(Z),
  Omega_bar^-1)`` is sampled the same way (``n = 12``), each point is mapped back in
  the measurement's frame, ``t2v_quat(Z^-1 unflatten(y))`` with ``unflatten``
  projecting the 3x3 block onto SO(3), and the 6-D covariance is reconstructed and
  inverted.

Deliberate differences from the plugin's code (which DESIGN.md §3 overrides): the
plugin drops the centre sigma point when it builds the 12-D point set (so the centre's
covariance weight ``~3`` never enters), and its inverse tool maps back with
``t2v_quat(unflatten(y))`` in the parent frame instead of ``Z^-1 unflatten(y)``.
Here the centre point is kept and the inverse is taken in the measurement's frame.

Everything is batched over ``M`` edges: ``ZR (M,3,3)``, ``Zt (M,3)``, information
``(M,6,6)`` / ``(M,12,12)``; stacks of Cholesky / SVD factorisations, no loop per
edge. The projection is a deterministic function of ``(Z, Omega, epsilon)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import se3
from .errors import PgoError

__all__ = [
    "UNSCENTED_ALPHA",
    "UNSCENTED_BETA",
    "DEFAULT_EPSILON",
    "condition_covariance",
    "covariance_12d",
    "covariance_6d",
    "project_information_12d",
    "project_information_6d",
    "reconstruct_gaussian",
    "sigma_point_offsets",
    "unscented_weights",
]

UNSCENTED_ALPHA = 1e-3
UNSCENTED_BETA = 2.0
DEFAULT_EPSILON = 0.1
"""The reference implementation's default; the paper uses 1e-6 for strongly anisotropic noise."""


def unscented_weights(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance weights ``(w_m, w_c)``, each ``(2n+1,)``, centre point first.

    The order of the other points matches :func:`sigma_point_offsets`.
    """
    lam = UNSCENTED_ALPHA**2 * n
    w_m = np.full(2 * n + 1, 1.0 / (2.0 * (n + lam)))
    w_c = w_m.copy()
    w_m[0] = lam / (n + lam)
    w_c[0] = lam / (n + lam) + (1.0 - UNSCENTED_ALPHA**2 + UNSCENTED_BETA)
    return w_m, w_c


def sigma_point_offsets(covariance: np.ndarray) -> np.ndarray:
    """Zero-mean sigma points of ``N(0, covariance)``: ``(M, 2n+1, n)``.

    Row 0 is the centre, rows ``1 + 2k`` and ``2 + 2k`` are ``+L_k`` and ``-L_k``
    (g2o's order) with ``L L^T = (n + lambda) covariance``, ``L`` lower triangular.
    Raises :class:`PgoError` if a covariance is not positive definite.
    """
    covariance = np.asarray(covariance, dtype=float)
    n = covariance.shape[-1]
    lam = UNSCENTED_ALPHA**2 * n
    try:
        L = np.linalg.cholesky((n + lam) * covariance)
    except np.linalg.LinAlgError as exc:
        raise PgoError("unscented transform: a covariance is not positive definite") from exc
    columns = np.swapaxes(L, -1, -2)  # columns[..., k, :] = L[..., :, k]
    offsets = np.zeros(covariance.shape[:-2] + (2 * n + 1, n))
    offsets[..., 1::2, :] = columns
    offsets[..., 2::2, :] = -columns
    return offsets


def reconstruct_gaussian(points: np.ndarray, w_m: np.ndarray, w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean ``(M, D)`` and covariance ``(M, D, D)`` of mapped sigma points ``(M, P, D)``.

    g2o's ``reconstructGaussian``: the mean with ``w_m``, then the covariance of the
    deviations from that mean with ``w_c``.
    """
    # Kept as einsum although a batched matmul is 4x faster here: its different rounding flips the epsilon
    # floor of eigenvalues that equal epsilon exactly (sphere2500: translation variance 0.1 = the default
    # epsilon, 93% of the edges change), and every chordal figure in docs/ was computed with this rounding
    mean = np.einsum("p,mpd->md", w_m, points)
    deviation = points - mean[:, None, :]
    cov = np.einsum("p,mpd,mpe->mde", w_c, deviation, deviation)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def _symmetric_inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of a stack of symmetric positive definite matrices, symmetrised."""
    inv = np.linalg.inv(A)
    return 0.5 * (inv + np.swapaxes(inv, -1, -2))


def _check_batch(ZR: np.ndarray, Zt: np.ndarray, information: np.ndarray, dim: int):
    ZR = np.asarray(ZR, dtype=float)
    Zt = np.asarray(Zt, dtype=float)
    information = np.asarray(information, dtype=float)
    m = ZR.shape[0] if ZR.ndim == 3 else -1
    if ZR.shape != (m, 3, 3) or Zt.shape != (m, 3) or information.shape != (m, dim, dim):
        raise PgoError(
            f"expected ZR (M,3,3), Zt (M,3), information (M,{dim},{dim}); "
            f"got {ZR.shape}, {Zt.shape}, {information.shape}"
        )
    return ZR, Zt, information


def _unscented_map(
    mean_covariance: np.ndarray, mapping: Callable[[np.ndarray], np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Push ``N(0, mean_covariance)`` through ``mapping`` (offsets ``(M,P,n)`` -> points ``(M,P,D)``)."""
    offsets = sigma_point_offsets(mean_covariance)
    w_m, w_c = unscented_weights(mean_covariance.shape[-1])
    return reconstruct_gaussian(mapping(offsets), w_m, w_c)


def covariance_12d(ZR: np.ndarray, Zt: np.ndarray, information_6d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unscented 12-D mean ``(M,12)`` and covariance ``(M,12,12)`` of ``flatten(Z v2t_quat(delta))``.

    ``delta ~ N(0, information_6d^-1)`` in the standard parametrisation ``(dt, dq_xyz)``.
    The covariance is returned *before* conditioning (it has 6 near-zero singular values).
    """
    ZR, Zt, information_6d = _check_batch(ZR, Zt, information_6d, 6)

    def to_12d(offsets: np.ndarray) -> np.ndarray:
        dR, dt = se3.v2t_quat(offsets)
        R, t = se3.compose(ZR[:, None], Zt[:, None], dR, dt)
        return se3.flatten(R, t)

    return _unscented_map(_symmetric_inverse(information_6d), to_12d)


def condition_covariance(covariance: np.ndarray, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """``(U, S_hat)`` of ``covariance = U S U^T`` with ``epsilon`` added to every singular value below it.

    ``U (M,D,D)``, ``S_hat (M,D)`` (descending order of the original singular values).
    The conditioned covariance is ``U diag(S_hat) U^T``.
    """
    if not epsilon > 0.0:
        raise PgoError(f"epsilon must be > 0, got {epsilon!r}")
    # the SVD of a symmetric matrix from its eigendecomposition (what svd(hermitian=True) does), with the
    # stack split over two threads: LAPACK's per-matrix calls release the GIL and dominate the projection
    eigenvalues, U = _threaded_eigh(np.asarray(covariance, dtype=float))
    s = np.abs(eigenvalues)
    order = np.argsort(-s, axis=-1, kind="stable")
    s = np.take_along_axis(s, order, axis=-1)
    U = np.take_along_axis(U, order[..., None, :], axis=-1)
    s_hat = np.where(s < epsilon, s + epsilon, s)
    return U, s_hat


def _threaded_eigh(stack: np.ndarray, min_chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh`` of a ``(M, D, D)`` stack, in two halves on two threads when ``M`` is large."""
    m = stack.shape[0]
    if stack.ndim != 3 or m < 2 * min_chunk:
        return np.linalg.eigh(stack)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        halves = list(pool.map(np.linalg.eigh, (stack[: m // 2], stack[m // 2:])))
    return np.concatenate([halves[0][0], halves[1][0]]), np.concatenate([halves[0][1], halves[1][1]])


def project_information_12d(
    ZR: np.ndarray, Zt: np.ndarray, information_6d: np.ndarray, epsilon: float = DEFAULT_EPSILON
) -> np.ndarray:
    """Chordal information ``Omega_bar = (U S_hat U^T)^-1`` ``(M,12,12)`` of standard ``(M,6,6)`` ones."""
    _, cov = covariance_12d(ZR, Zt, information_6d)
    U, s_hat = condition_covariance(cov, epsilon)
    omega = (U / s_hat[..., None, :]) @ np.swapaxes(U, -1, -2)
    return 0.5 * (omega + np.swapaxes(omega, -1, -2))


def covariance_6d(ZR: np.ndarray, Zt: np.ndarray, information_12d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unscented 6-D mean ``(M,6)`` and covariance ``(M,6,6)`` of ``t2v_quat(Z^-1 unflatten(y))``.

    ``y ~ N(flatten(Z), information_12d^-1)``; ``unflatten`` projects onto SO(3).
    """
    ZR, Zt, information_12d = _check_batch(ZR, Zt, information_12d, 12)
    ZR_inv, Zt_inv = se3.inverse(ZR, Zt)
    mean_12d = se3.flatten(ZR, Zt)

    def to_6d(offsets: np.ndarray) -> np.ndarray:
        R, t = se3.unflatten(mean_12d[:, None, :] + offsets)
        R_local, t_local = se3.compose(ZR_inv[:, None], Zt_inv[:, None], R, t)
        return se3.t2v_quat(R_local, t_local)

    return _unscented_map(_symmetric_inverse(information_12d), to_6d)


def project_information_6d(ZR: np.ndarray, Zt: np.ndarray, information_12d: np.ndarray) -> np.ndarray:
    """Standard information ``(M,6,6)`` of chordal ``(M,12,12)`` ones (the inverse projection)."""
    _, cov = covariance_6d(ZR, Zt, information_12d)
    return _symmetric_inverse(cov)
