"""Covariance algebra of the back-end: default covariances, the odometry models, offset compensation.

Covariances are in the standard parametrisation ``(x, y, z, q_x, q_y, q_z)`` of a *right*
perturbation (docs/design.md §4, §5.1); informations are their inverses in the same
parametrisation. A rotation sigma ``s`` rad is a quaternion-vector sigma ``s / 2``. The odometry
models are those of docs/design.md §5.4; the first-order propagation through a product of poses,
used to move a loop closure's stamps onto their keyframes, that of §5.3.
"""

from __future__ import annotations

import numpy as np

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.core import se3

__all__ = ["OdometryNoise", "compensate_loop_closure", "information", "invert_with_covariance", "loewner_max",
           "loewner_min", "standard_covariance"]

# standard parametrisation (x, y, z, q_x, q_y, q_z) -> right-perturbation twist (rho, phi): phi = 2 q_v
_STANDARD_TO_TWIST = np.diag([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
_TWIST_TO_STANDARD = np.diag([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])


def standard_covariance(sigma_translation, sigma_rotation) -> np.ndarray:
    """``diag(s_t^2, (s_r / 2)^2)``: rotation sigmas in rad to quaternion-vector sigmas."""
    sigmas = np.concatenate([np.asarray(sigma_translation, float), 0.5 * np.asarray(sigma_rotation, float)])
    return np.diag(sigmas**2)


def information(covariance: np.ndarray) -> np.ndarray:
    """The symmetrised inverse."""
    inverse = np.linalg.inv(covariance)
    return 0.5 * (inverse + inverse.T)


def compensate_loop_closure(ZR: np.ndarray, Zt: np.ndarray, covariance: np.ndarray, before=None, after=None):
    """``Z' = A Z B`` and its covariance, first order; ``before = (A_R, A_t, A_cov)`` / ``after`` or ``None``.

    With independent perturbations ``A Exp(a) Z Exp(z) B Exp(b) = A Z B Exp(Ad_{(ZB)^-1} a +
    Ad_{B^-1} z + b)``, so ``Sigma' = Ad_{(ZB)^-1} Sigma_a Ad^T + Ad_{B^-1} Sigma_z Ad^T + Sigma_b``
    (twist coordinates ``(rho, phi) = (delta_t, 2 delta_q)``, converted in and out). Returns
    ``(R', t', covariance')``.
    """
    R, t = np.asarray(ZR, dtype=float), np.asarray(Zt, dtype=float)
    cov = _STANDARD_TO_TWIST @ np.asarray(covariance, dtype=float) @ _STANDARD_TO_TWIST
    if after is not None:
        BR, Bt, Bcov = after
        J = se3.adjoint(*se3.inverse(BR, Bt))
        cov = J @ cov @ J.T + _STANDARD_TO_TWIST @ Bcov @ _STANDARD_TO_TWIST
        R, t = se3.compose(R, t, BR, Bt)
    if before is not None:
        AR, At, Acov = before
        J = se3.adjoint(*se3.inverse(R, t))  # R, t is Z B here
        cov = J @ (_STANDARD_TO_TWIST @ Acov @ _STANDARD_TO_TWIST) @ J.T + cov
        R, t = se3.compose(AR, At, R, t)
    cov = _TWIST_TO_STANDARD @ cov @ _TWIST_TO_STANDARD
    return se3.project_to_so3(R), t, 0.5 * (cov + cov.T)


def invert_with_covariance(R: np.ndarray, t: np.ndarray, covariance: np.ndarray):
    """``X^-1`` and its covariance: ``Ad_X Sigma Ad_X^T``, as ``(X Exp(x))^-1 = X^-1 Exp(-Ad_X x)``."""
    J = se3.adjoint(R, t)
    cov = _TWIST_TO_STANDARD @ (J @ (_STANDARD_TO_TWIST @ covariance @ _STANDARD_TO_TWIST) @ J.T) @ _TWIST_TO_STANDARD
    Ri, ti = se3.inverse(R, t)
    return Ri, ti, 0.5 * (cov + cov.T)


def loewner_max(covariance: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Smallest-change symmetric matrix ``>= floor`` (Loewner order) from ``covariance``.

    ``floor`` is a positive diagonal matrix ``F``: the eigenvalues of the whitened
    ``F^-1/2 S F^-1/2`` (``S`` the symmetrised input) are clipped at 1, then un-whitened.
    """
    S = 0.5 * (covariance + covariance.T)
    f = np.sqrt(np.diag(floor))
    W = S / np.outer(f, f)
    values, vectors = np.linalg.eigh(W)
    W_clipped = (vectors * np.maximum(values, 1.0)) @ vectors.T
    return W_clipped * np.outer(f, f)


def loewner_min(covariance: np.ndarray, ceiling: np.ndarray) -> np.ndarray:
    """Smallest-change symmetric matrix ``<= ceiling`` (Loewner order) from ``covariance`` (as :func:`loewner_max`:
    the whitened eigenvalues clipped at 1 from above; ``ceiling`` a positive diagonal matrix)."""
    S = 0.5 * (covariance + covariance.T)
    f = np.sqrt(np.diag(ceiling))
    values, vectors = np.linalg.eigh(S / np.outer(f, f))
    return ((vectors * np.minimum(values, 1.0)) @ vectors.T) * np.outer(f, f)


class OdometryNoise:
    """The configured covariances: of an odometry motion (§5.4), and the loop-closure default."""

    def __init__(self, config: BackendConfig) -> None:
        self._from_messages = config.odometry_covariance_source == "message"
        self._per_distance = config.odometry_noise_model == "distance"
        self._distance_floor = config.odometry_distance_floor_m
        self._base = standard_covariance(config.odometry_sigma_translation_m, config.odometry_sigma_rotation_rad)
        self._message_floor = standard_covariance(np.full(3, config.odometry_message_floor_sigma_translation_m),
                                                  np.full(3, config.odometry_message_floor_sigma_rotation_rad))
        self.bridge = standard_covariance(np.full(3, config.odometry_bridge_sigma_translation_m),
                                          np.full(3, config.odometry_bridge_sigma_rotation_rad))
        """The bridge edge's covariance (between odometry segments), also the ceiling of a 'message' edge's."""
        self.loop_closure_default = standard_covariance(config.loop_closure_sigma_translation_m,
                                                        config.loop_closure_sigma_rotation_rad)
        """For a loop closure that came without a covariance."""

    def motion(self, R_a: np.ndarray, cov_a, path_a: float, cov_b, path_b: float) -> tuple[np.ndarray, bool]:
        """Covariance of the odometry motion from ``a`` to the later ``b``; and whether the config model stood
        in for a missing message covariance (source ``"message"`` only)."""
        if self._from_messages:
            if cov_a is not None and cov_b is not None:
                B = np.zeros((6, 6))
                B[:3, :3] = B[3:, 3:] = R_a.T
                return loewner_min(loewner_max(B @ (cov_b - cov_a) @ B.T, self._message_floor), self.bridge), False
            return self._model(path_a, path_b), True
        return self._model(path_a, path_b), False

    def _model(self, path_a: float, path_b: float) -> np.ndarray:
        if self._per_distance:
            return max(path_b - path_a, self._distance_floor) * self._base
        return self._base
