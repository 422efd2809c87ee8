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
  ``epsilon`` gets ``epsilon`` added (``S_hat``; "below" up to rounding: one equal to
  ``epsilon`` to within ``1e-10`` of the largest is kept, as exact arithmetic would) and
  ``Omega_bar = (U S_hat U^T)^-1 = U S_hat^-1 U^T``. ``epsilon`` is either the paper's
  absolute value (a float, in the covariance's units) or :class:`RelativeEpsilon` (the
  default of the solver and the node): per edge, ``factor`` times the smallest singular value
  of the six measured directions. In the canonical frame the 12-D covariance splits into two
  6x6 blocks by parity: the odd one holds the translation and the rotation's first-order
  (skew) part, the measured directions; the even one the rotation matrix's symmetric part,
  second order in the rotation, the rank deficiency. The floor then never touches the measured
  directions and gives the six others ``1/factor`` times the information of the weakest
  measured one, whatever the units, the noise scale or the anisotropy (docs/design.md §3.2).
  (:func:`condition_covariance`, on a covariance with no known split, takes the sixth largest
  of the 12 values as the weakest measured one.)
* 12-D -> 6-D (the inverse projection): the 12-D Gaussian ``N(flatten(Z),
  Omega_bar^-1)`` is sampled the same way (``n = 12``), each point is mapped back in
  the measurement's frame, ``t2v_quat(Z^-1 unflatten(y))`` with ``unflatten``
  projecting the 3x3 block onto SO(3), and the 6-D covariance is reconstructed and
  inverted.

Deliberate differences from the plugin's code (which docs/design.md §3.2 overrides): the
plugin drops the centre sigma point when it builds the 12-D point set (so the centre's
covariance weight ``~3`` never enters), and its inverse tool maps back with
``t2v_quat(unflatten(y))`` in the parent frame instead of ``Z^-1 unflatten(y)``.
Here the centre point is kept and the inverse is taken in the measurement's frame.

Everything is batched over ``M`` edges: ``ZR (M,3,3)``, ``Zt (M,3)``, information
``(M,6,6)`` / ``(M,12,12)``; stacks of Cholesky / SVD factorisations, no loop per
edge. The projection is a deterministic function of ``(Z, Omega, epsilon)``. The numpy code
here is the definition and imports nothing compiled; the solver projects with
:func:`pgo_chordal.core.accel.project_information_12d`, the compiled path when it is built (the
same to rounding).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np

from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError

__all__ = [
    "DEFAULT_EPSILON",
    "Epsilon",
    "PLUGIN_EPSILON",
    "RelativeEpsilon",
    "FLOOR_RELATIVE_TOLERANCE",
    "RANK_TOLERANCE",
    "UNSCENTED_ALPHA",
    "UNSCENTED_BETA",
    "canonical_information_12d",
    "condition_covariance",
    "covariance_12d",
    "covariance_6d",
    "distinct_informations",
    "project_information_12d",
    "project_information_6d",
    "reconstruct_gaussian",
    "rotate_blocks",
    "sigma_point_offsets",
    "unscented_weights",
]

UNSCENTED_ALPHA = 1e-3
UNSCENTED_BETA = 2.0
PLUGIN_EPSILON = 0.1
"""The reference implementation's absolute default; the paper uses 1e-6 for strongly anisotropic noise."""


@dataclass(frozen=True)
class RelativeEpsilon:
    """The floor relative to each edge's own 12-D covariance: ``factor`` times the smallest singular value of
    its measured directions (module docstring). ``0 < factor <= 1``."""

    factor: float

    def __post_init__(self) -> None:
        if not (0.0 < self.factor <= 1.0):
            raise PgoError(f"the relative epsilon must be in (0, 1], got {self.factor!r}")


Epsilon = float | RelativeEpsilon
"""An absolute epsilon (the paper's, > 0) or a :class:`RelativeEpsilon`."""

DEFAULT_EPSILON = RelativeEpsilon(1.0)
"""The solver's, the CLI's and the node's default (docs/optima.md, "Epsilon": the sweep it is chosen from)."""


FLOOR_RELATIVE_TOLERANCE = 1e-10
RANK_TOLERANCE = 1e-12
"""A measured singular value below this times the largest of its covariance is a lost direction (the relative
floor does not scale with it)."""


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
    mean = np.matmul(w_m, points)
    deviation = points - mean[:, None, :]
    cov = np.swapaxes(deviation * w_c[:, None], -1, -2) @ deviation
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


# An orthonormal basis of the 12-D space, split by parity in delta: the odd ("first-order") coordinates
# t and the skew part of R, then the even ones, diag(R) and the symmetric off-diagonal part. Row k of the
# basis is COEF_A[k] e_{INDEX_A[k]} + COEF_B[k] e_{INDEX_B[k]} in flatten()'s coordinates (R[r, c] at 3c + r).
_INDEX_A = np.array([9, 10, 11, 5, 6, 1, 0, 4, 8, 5, 6, 1])
_INDEX_B = np.array([9, 10, 11, 7, 2, 3, 0, 4, 8, 7, 2, 3])
_COEF_A = np.array([1.0, 1, 1, *[np.sqrt(0.5)] * 3, 1, 1, 1, *[np.sqrt(0.5)] * 3])
_COEF_B = np.array([0.0, 0, 0, *[-np.sqrt(0.5)] * 3, 0, 0, 0, *[np.sqrt(0.5)] * 3])
_PARITY_BASIS = np.zeros((12, 12))
np.add.at(_PARITY_BASIS, (np.arange(12), _INDEX_A), _COEF_A)
np.add.at(_PARITY_BASIS, (np.arange(12), _INDEX_B), _COEF_B)


def _canonical_covariance_blocks(information_6d: np.ndarray) -> np.ndarray:
    """The two diagonal blocks ``(M,2,6,6)`` of :func:`covariance_12d` at ``Z = I`` in the parity basis.

    In that basis the covariance is block-diagonal in exact arithmetic: ``v2t_quat(delta)``'s
    translation and the skew part of its rotation are odd functions of ``delta``, ``diag(R)`` and
    the symmetric part even ones; the sigma points come in pairs ``+-L_k`` and the centre maps to the
    identity, so every odd-even product cancels, the odd part's mean is 0, and the map is evaluated at
    the ``+L_k`` only. ``diag(R) - 1`` is used for ``diag(R)`` (a shift: same covariance, fewer
    digits lost to the leading 1).
    """
    offsets = sigma_point_offsets(_symmetric_inverse(information_6d))[:, 1::2, :]  # +L_k: (M, 6 points, 6)
    _, w_c = unscented_weights(6)
    q = se3.quat_from_vector(offsets[..., 3:])
    q = q / np.sqrt(np.sum(q * q, axis=-1, keepdims=True))  # what quat_to_rotmat does
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    root8 = np.sqrt(8.0)
    odd = np.concatenate([offsets[..., :3], root8 * w[..., None] * q[..., :3]], axis=-1)
    even = np.stack([-2 * (y * y + z * z), -2 * (x * x + z * z), -2 * (x * x + y * y),
                     root8 * y * z, root8 * x * z, root8 * x * y], axis=-1)
    # the mean and covariance weights of the non-centre points are equal; the centre's odd and even parts are 0
    mean_even = 2 * w_c[1] * even.sum(axis=1)
    deviation = even - mean_even[:, None, :]
    cov_odd = 2 * w_c[1] * (np.swapaxes(odd, -1, -2) @ odd)
    cov_even = 2 * w_c[1] * (np.swapaxes(deviation, -1, -2) @ deviation) \
        + w_c[0] * mean_even[:, :, None] * mean_even[:, None, :]
    blocks = np.stack([cov_odd, cov_even], axis=1)
    return 0.5 * (blocks + np.swapaxes(blocks, -1, -2))


def rotate_blocks(A: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``K A K^T`` for ``K = blockdiag(R, R, R, R)``: ``A (M,12,12)``, ``R (M,3,3)``."""
    m = A.shape[0]
    Rt = np.ascontiguousarray(np.swapaxes(R, -1, -2))
    right = (A.reshape(m, 48, 3) @ Rt).reshape(m, 12, 12)  # A K^T, one 3-column block at a time
    both = (np.swapaxes(right, -1, -2).reshape(m, 48, 3) @ Rt).reshape(m, 12, 12)  # (K (A K^T))^T
    return 0.5 * (both + np.swapaxes(both, -1, -2))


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


def condition_covariance(covariance: np.ndarray, epsilon: Epsilon) -> tuple[np.ndarray, np.ndarray]:
    """``(U, S_hat)`` of ``covariance = U S U^T`` with ``epsilon`` added to every singular value below it.

    ``U (M,D,D)``, ``S_hat (M,D)`` (descending order of the original singular values).
    The conditioned covariance is ``U diag(S_hat) U^T``.
    """
    _check_epsilon(epsilon)
    # the SVD of a symmetric matrix from its eigendecomposition (what svd(hermitian=True) does), with the
    # stack split over two threads: LAPACK's per-matrix calls release the GIL and dominate the projection
    eigenvalues, U = _threaded_eigh(np.asarray(covariance, dtype=float))
    s = np.abs(eigenvalues)
    order = np.argsort(-s, axis=-1, kind="stable")
    s = np.take_along_axis(s, order, axis=-1)
    U = np.take_along_axis(U, order[..., None, :], axis=-1)
    return U, _floor_singular_values(s, epsilon)


def _check_epsilon(epsilon: Epsilon) -> None:
    if isinstance(epsilon, RelativeEpsilon):
        return
    if not epsilon > 0.0:
        raise PgoError(f"epsilon must be > 0, got {epsilon!r}")


def _floor_singular_values(s: np.ndarray, epsilon: Epsilon, measured: np.ndarray | None = None) -> np.ndarray:
    """``s + epsilon`` where ``s`` is below ``epsilon`` by more than rounding, else ``s``; ``s (M, D)``.

    A :class:`RelativeEpsilon` is resolved per row: ``factor`` times the smallest of ``measured (M, k)``, the
    singular values of the measured directions, or without it the row's sixth largest value."""
    if isinstance(epsilon, RelativeEpsilon):
        if measured is None:
            weakest = -np.partition(-s, 5, axis=-1)[..., 5:6]
        else:
            # a measured direction can vanish: a rotation sigma near a half-turn puts the unscented points past
            # the quaternion ball (v2t_quat's |q_v| > 1: no rotation), where the odd block loses its rotation
            # part. Those zeros are left out; the floor scales with what is left
            kept = measured > RANK_TOLERANCE * s.max(axis=-1, keepdims=True)
            weakest = np.where(kept, measured, np.inf).min(axis=-1, keepdims=True)
            weakest = np.where(np.isfinite(weakest), weakest, -np.partition(-s, 5, axis=-1)[..., 5:6])
        # an all-zero covariance row cannot be scaled against: 0 would leave infinite information
        epsilon = epsilon.factor * np.where(weakest > 0, weakest, np.finfo(float).tiny)
    # a value equal to epsilon in exact arithmetic (sphere2500's translation variance is exactly the default
    # epsilon) would otherwise be floored or not at the whim of the last bit. The tolerance is at most half
    # of epsilon: a covariance 1e10 times larger than epsilon (a loop closure with variance 1e4 at the
    # node's epsilon 1e-6) has rounding noise at epsilon's scale, and its null directions must still be
    # floored (unfloored, they are exact zeros whose inverse is infinite)
    tolerance = np.minimum(FLOOR_RELATIVE_TOLERANCE * np.maximum(epsilon, s.max(axis=-1, keepdims=True)),
                           0.5 * epsilon)
    return np.where(s < epsilon - tolerance, s + epsilon, s)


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
    ZR: np.ndarray, Zt: np.ndarray, information_6d: np.ndarray, epsilon: Epsilon = DEFAULT_EPSILON
) -> np.ndarray:
    """Chordal information ``Omega_bar = (U S_hat U^T)^-1`` ``(M,12,12)`` of standard ``(M,6,6)`` ones.

    Computed in the measurement's own frame and rotated: ``flatten(Z D) = K flatten(D) + (0, t_Z)``
    with ``K = blockdiag(R_Z x4)`` orthogonal, so the 12-D covariance is ``K Sigma_bar(I) K^T``, its
    singular values are those of ``Sigma_bar(I)`` and ``Omega_bar(Z) = K Omega_bar(I) K^T`` exactly.
    ``Sigma_bar(I)`` depends on the 6x6 information alone, so the unscented transform and the
    decomposition run once per distinct information matrix (one for all of torus3D's edges).
    """
    ZR, distinct, index = distinct_informations(ZR, Zt, information_6d, epsilon)
    return rotate_blocks(canonical_information_12d(distinct, epsilon)[index], ZR)


DISTINCT_FROM = 32
"""Batches of fewer edges are projected edge by edge (:func:`distinct_informations`): for a few edges finding the
distinct informations costs more than the decompositions it saves (compiled, about 2 µs an edge)."""


def distinct_informations(ZR: np.ndarray, Zt: np.ndarray, information_6d: np.ndarray, epsilon: Epsilon):
    """``(ZR, distinct (U,6,6), index (M,))`` of a checked batch, ``information_6d == distinct[index]``.

    The projection's input checks and its one-decomposition-per-distinct-information split (every edge its own
    below :data:`DISTINCT_FROM` edges), shared by
    :func:`project_information_12d` and the compiled path (:func:`pgo_chordal.core.accel.project_information_12d`).
    """
    ZR, Zt, information_6d = _check_batch(ZR, Zt, information_6d, 6)
    _check_epsilon(epsilon)
    if information_6d.shape[0] < DISTINCT_FROM:
        return ZR, information_6d, np.arange(information_6d.shape[0])
    distinct, index = _distinct_rows(information_6d.reshape(-1, 36))
    return ZR, distinct.reshape(-1, 6, 6), index


def canonical_information_12d(information_6d: np.ndarray, epsilon: Epsilon) -> np.ndarray:
    """``Omega_bar(I)`` ``(U,12,12)`` of ``(U,6,6)`` standard informations: the chordal information of a
    measurement ``Z = I`` (numpy; :func:`pgo_chordal.core.accel.project_information` computes the same per edge)."""
    blocks = _canonical_covariance_blocks(information_6d)
    eigenvalues, U = _threaded_eigh(blocks.reshape(-1, 6, 6))
    s = np.abs(eigenvalues).reshape(-1, 12)  # the 12 singular values of each covariance
    # the first block (odd parity: translation and the rotation's first-order, skew part) holds the six
    # measured directions, the second (the rotation's symmetric, second-order part) the rank deficiency
    s_hat = _floor_singular_values(s, epsilon, measured=s[:, :6]).reshape(-1, 2, 1, 6)
    U = U.reshape(-1, 2, 6, 6)
    omega_blocks = (U / s_hat) @ np.swapaxes(U, -1, -2)
    omega_parity = np.zeros((len(information_6d), 12, 12))
    omega_parity[:, :6, :6], omega_parity[:, 6:, 6:] = omega_blocks[:, 0], omega_blocks[:, 1]
    return _PARITY_BASIS.T @ omega_parity @ _PARITY_BASIS


@cache
def _row_key_weights(size: int) -> np.ndarray:
    """The fixed random projection of :func:`_distinct_rows` (made once: a generator costs more than the keys;
    read-only, every caller shares it)."""
    weights = np.random.default_rng(20261214).standard_normal(size)
    weights.setflags(write=False)
    return weights


def _distinct_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(distinct, index)`` with ``rows == distinct[index]``; ``np.unique(axis=0)`` but ~100x faster.

    Rows are keyed by a fixed random projection; equal keys are then checked to be equal rows,
    and any collision falls back to ``np.unique``.
    """
    weights = _row_key_weights(rows.shape[1])
    _, first, index = np.unique((rows * weights).sum(axis=1), return_index=True, return_inverse=True)
    distinct = rows[first]
    if not np.array_equal(distinct[index], rows):
        distinct, index = np.unique(rows, axis=0, return_inverse=True)
    return distinct, index.reshape(-1)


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
