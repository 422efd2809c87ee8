"""The paper's Table I noise configurations and the measurement perturbation that uses them.

Table I lists, per configuration, ``Sigma_t [m]`` and ``Sigma_R [rad]`` as
``diag(a; b; c)``. **Decision: the listed numbers are variances** -- the diagonals of
the covariance matrices, ``Sigma = diag(a, b, c)`` -- not standard deviations.
Reasons:

* the text says so in every place it is explicit: "we sampled from
  ``N_t(0, Sigma_t)`` and ``N_R(0, Sigma_R)``", "the noise covariances
  ``Sigma_t = diag(eta eta eta)``", Fig. 1 "AWGN ... has covariance
  ``Sigma_t = diag(0.5; 0.5; 0.01)``", Table I's caption "Covariances of the noise
  distribution";
* the paper's choices of ``epsilon`` only make sense with variances. Under the 12-D
  projection a translation variance ``v`` gives a singular value ``v`` and a
  rotation-vector variance ``v`` gives ``2 v`` (to first order). Read as variances,
  3A's smallest first-order singular value is its rotation one, 0.2 (0.17 out of the
  unscented transform), just above the ``epsilon = 0.1`` used for 3A, and the B
  configurations' smallest is roll/pitch's 2e-4, far above their ``epsilon = 1e-6``:
  both choices leave the problem unchanged, as V-E says they should. Read as
  standard deviations, ``epsilon = 0.1`` would weaken 3A's rotation information 6x
  and ``epsilon = 1e-6`` the B configurations' roll/pitch information 50x;
* against it: the units are written ``[m]`` / ``[rad]`` (not m^2 / rad^2), and the
  ``a;b;c`` notation is the argument format of the plugin's noise tool, which squares
  its arguments. The units are taken to name the quantity's axis, not its power.

With this reading 3A puts 0.71 m and 0.32 rad of standard deviation on every edge,
and 3B 0.71 m in x/y, 0.1 m in z, 0.01 rad in roll/pitch and 0.32 rad in yaw: the
"severe" figures under which the paper reports fatal failures of the standard error.

Perturbation convention (:func:`perturb_measurements`): translation noise
``dt ~ N(0, Sigma_t)`` and rotation noise ``dw ~ N(0, Sigma_R)`` as a *rotation
vector*, composed on the right, ``Z' = Z (exp(dw), dt)``, i.e.
``R' = R exp(dw)``, ``t' = t + R dt``. Then ``Z^-1 Z' = (exp(dw), dt)`` exactly, so
the noise is expressed in the measurement's own frame, which is the frame of the
standard error ``t2v_quat(Z^-1 X_i^-1 X_j)``. (The plugin's tool differs: it samples
the quaternion's vector part directly and adds translation noise in the parent
frame, ``t' = t + dt``.)

In the standard parametrisation ``(dt, dq_xyz)`` a rotation vector ``dw`` has
``dq = sin(|dw|/2) dw/|dw| ~ dw/2``, so the rotation block of the covariance is
``Sigma_R / 4`` to first order and the information's rotation block is
``4 Sigma_R^-1`` (:func:`noise_covariance_6d`, :func:`information_6d_for`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.core import se3

__all__ = [
    "TABLE_I",
    "NoiseConfig",
    "information_6d_for",
    "noise_covariance_6d",
    "noise_covariance_rotation_vector",
    "perturb_measurements",
]


@dataclass(frozen=True)
class NoiseConfig:
    """One row of Table I: the diagonals of the noise covariances (the table's numbers).

    ``sigma_t`` is ``diag(Sigma_t)``, translation variances over ``(x, y, z)`` in m^2;
    ``sigma_R`` is ``diag(Sigma_R)``, variances of the rotation vector's ``(x, y, z)``
    in rad^2. (Variances, not standard deviations: see the module docstring.)
    """

    name: str
    sigma_t: tuple[float, float, float]
    sigma_R: tuple[float, float, float]

    @property
    def translation_covariance(self) -> np.ndarray:
        """``Sigma_t`` (3x3, m^2)."""
        return np.diag(np.asarray(self.sigma_t, dtype=float))

    @property
    def rotation_covariance(self) -> np.ndarray:
        """``Sigma_R`` of the rotation vector (3x3, rad^2)."""
        return np.diag(np.asarray(self.sigma_R, dtype=float))

    @property
    def translation_std(self) -> np.ndarray:
        """Per-axis standard deviations of the translation noise (m)."""
        return np.sqrt(np.asarray(self.sigma_t, dtype=float))

    @property
    def rotation_std(self) -> np.ndarray:
        """Per-axis standard deviations of the rotation-vector noise (rad)."""
        return np.sqrt(np.asarray(self.sigma_R, dtype=float))


def _config(name: str, sigma_t, sigma_R) -> NoiseConfig:
    return NoiseConfig(name, tuple(float(v) for v in sigma_t), tuple(float(v) for v in sigma_R))


TABLE_I: dict[str, NoiseConfig] = {
    c.name: c
    for c in (
        _config("1A", (0.01, 0.01, 0.01), (0.001, 0.001, 0.001)),
        _config("2A", (0.1, 0.1, 0.1), (0.01, 0.01, 0.01)),
        _config("3A", (0.5, 0.5, 0.5), (0.1, 0.1, 0.1)),
        _config("1B", (0.01, 0.01, 0.001), (0.0001, 0.0001, 0.001)),
        _config("2B", (0.1, 0.1, 0.01), (0.0001, 0.0001, 0.01)),
        _config("3B", (0.5, 0.5, 0.01), (0.0001, 0.0001, 0.1)),
    )
}
"""Table I of the paper: "A" isotropic, "B" anisotropic (planar motion)."""


def noise_covariance_rotation_vector(config: NoiseConfig) -> np.ndarray:
    """6x6 covariance of ``(dt, dw)`` with ``dw`` the rotation vector: ``blockdiag(Sigma_t, Sigma_R)``."""
    cov = np.zeros((6, 6))
    cov[:3, :3] = config.translation_covariance
    cov[3:, 3:] = config.rotation_covariance
    return cov


def noise_covariance_6d(config: NoiseConfig) -> np.ndarray:
    """6x6 covariance in the standard parametrisation ``(dt, dq_xyz)``: ``blockdiag(Sigma_t, Sigma_R / 4)``.

    First order in the rotation noise (``dq ~ dw / 2``).
    """
    cov = noise_covariance_rotation_vector(config)
    cov[3:, 3:] *= 0.25
    return cov


def information_6d_for(config: NoiseConfig) -> np.ndarray:
    """Information matrix consistent with :func:`perturb_measurements`: ``noise_covariance_6d(config)^-1``."""
    return np.diag(1.0 / np.diag(noise_covariance_6d(config)))


def perturb_measurements(
    ZR: np.ndarray, Zt: np.ndarray, config: NoiseConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy copies ``Z' = Z (exp(dw), dt)`` of measurements ``ZR (M,3,3)``, ``Zt (M,3)``.

    ``dt ~ N(0, Sigma_t)``, ``dw ~ N(0, Sigma_R)`` drawn from ``rng`` (translations
    first, then rotations, all ``M`` at once): the same generator state gives the same
    measurements.
    """
    ZR = np.asarray(ZR, dtype=float)
    Zt = np.asarray(Zt, dtype=float)
    m = ZR.shape[0]
    dt = rng.standard_normal((m, 3)) * config.translation_std
    dw = rng.standard_normal((m, 3)) * config.rotation_std
    return se3.compose(ZR, Zt, se3.exp_so3(dw), dt)
