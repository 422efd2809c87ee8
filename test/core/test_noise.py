"""Table I noise (pgo_chordal.core.noise): sampled perturbations have the configured covariance, the
information matrix is consistent with them, and the draws are reproducible by seed."""

from __future__ import annotations

import numpy as np
import pytest

from pgo_chordal.core import se3
from pgo_chordal.core.noise import (
    TABLE_I,
    information_6d_for,
    noise_covariance_6d,
    noise_covariance_rotation_vector,
    perturb_measurements,
)

SAMPLES = 100_000


def random_measurements(rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
    return se3.exp_so3(rng.normal(size=(m, 3)) * 2.0), rng.normal(size=(m, 3)) * 5.0


def local_noise(ZR, Zt, config, rng) -> tuple[np.ndarray, np.ndarray]:
    """``(dt, dw)`` recovered from ``Z^-1 Z'``; independent of how the module composes."""
    noisy_R, noisy_t = perturb_measurements(ZR, Zt, config, rng)
    local_R, local_t = se3.relative(ZR, Zt, noisy_R, noisy_t)
    return local_t, se3.log_so3(local_R)


def assert_covariance_matches(samples: np.ndarray, expected_diagonal: np.ndarray) -> None:
    """Per-axis variances within 2%, correlations below 0.02 (their standard error is 0.003)."""
    cov = np.cov(samples.T)
    np.testing.assert_allclose(np.diag(cov), expected_diagonal, rtol=0.02)
    correlation = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.max(np.abs(correlation - np.eye(3))) < 0.02


@pytest.mark.parametrize("name", sorted(TABLE_I))
def test_sample_covariance_is_the_configured_covariance(name, rng):
    config = TABLE_I[name]
    ZR, Zt = random_measurements(rng, SAMPLES)
    dt, dw = local_noise(ZR, Zt, config, rng)
    assert_covariance_matches(dt, np.diag(config.translation_covariance))
    assert_covariance_matches(dw, np.diag(config.rotation_covariance))
    expected = noise_covariance_rotation_vector(config)
    np.testing.assert_allclose(np.cov(np.hstack([dt, dw]).T), expected, rtol=0.02, atol=0.02 * expected.max())
    # Zero-mean noise: the mean is within 4.5 standard errors of 0.
    assert np.all(np.abs(dt.mean(axis=0)) < 4.5 * np.sqrt(config.sigma_t) / np.sqrt(SAMPLES))
    assert np.all(np.abs(dw.mean(axis=0)) < 4.5 * np.sqrt(config.sigma_R) / np.sqrt(SAMPLES))


@pytest.mark.parametrize("name", ["1A", "2A", "1B", "2B"])
def test_information_is_consistent_with_the_noise_for_small_noise(name, rng):
    """E[e^T Omega e] = 6 for e = t2v_quat(Z^-1 Z') when Omega is the noise's information.

    Only first order in the rotation (dq ~ dw/2), hence the small-noise configurations;
    3A's 0.32 rad rotations give 2% less (sin(|dw|/2) < |dw|/2).
    """
    config = TABLE_I[name]
    ZR, Zt = random_measurements(rng, SAMPLES)
    noisy_R, noisy_t = perturb_measurements(ZR, Zt, config, rng)
    e = se3.t2v_quat(*se3.relative(ZR, Zt, noisy_R, noisy_t))
    chi2 = np.einsum("mi,ij,mj->m", e, information_6d_for(config), e)
    assert chi2.mean() == pytest.approx(6.0, rel=0.02)
    np.testing.assert_allclose(np.cov(e.T), noise_covariance_6d(config), rtol=0.02, atol=0.02 * e.var(axis=0).max())


@pytest.mark.parametrize("name", sorted(TABLE_I))
def test_information_is_the_inverse_standard_covariance(name):
    config = TABLE_I[name]
    cov = noise_covariance_6d(config)
    np.testing.assert_allclose(information_6d_for(config) @ cov, np.eye(6), atol=1e-12)
    # dq ~ dw / 2: the rotation block is a quarter of the rotation-vector covariance.
    np.testing.assert_allclose(cov[3:, 3:], noise_covariance_rotation_vector(config)[3:, 3:] / 4)
    np.testing.assert_allclose(cov[:3, :3], config.translation_covariance)


def test_table_i_is_the_papers():
    expected = {
        "1A": ((0.01, 0.01, 0.01), (0.001, 0.001, 0.001)),
        "1B": ((0.01, 0.01, 0.001), (0.0001, 0.0001, 0.001)),
        "2A": ((0.1, 0.1, 0.1), (0.01, 0.01, 0.01)),
        "2B": ((0.1, 0.1, 0.01), (0.0001, 0.0001, 0.01)),
        "3A": ((0.5, 0.5, 0.5), (0.1, 0.1, 0.1)),
        "3B": ((0.5, 0.5, 0.01), (0.0001, 0.0001, 0.1)),
    }
    assert {name: (c.sigma_t, c.sigma_R) for name, c in TABLE_I.items()} == expected
    assert all(c.name == name for name, c in TABLE_I.items())
    # Variances: the standard deviations are their square roots.
    np.testing.assert_allclose(TABLE_I["3B"].rotation_std, np.sqrt([0.0001, 0.0001, 0.1]))


def test_noise_is_applied_on_the_right(rng):
    """Z' = Z (exp(dw), dt): the translation noise is rotated by R_Z, not added in the parent frame."""
    ZR, Zt = random_measurements(rng, 50)
    config = TABLE_I["3B"]
    noisy_R, noisy_t = perturb_measurements(ZR, Zt, config, np.random.default_rng(7))
    draws = np.random.default_rng(7)
    dt = draws.standard_normal((50, 3)) * np.sqrt(config.sigma_t)
    dw = draws.standard_normal((50, 3)) * np.sqrt(config.sigma_R)
    np.testing.assert_allclose(noisy_R, ZR @ se3.exp_so3(dw), atol=1e-12)
    np.testing.assert_allclose(noisy_t, Zt + np.einsum("mij,mj->mi", ZR, dt), atol=1e-12)


def test_same_seed_same_measurements_different_seed_different(rng):
    ZR, Zt = random_measurements(rng, 200)
    config = TABLE_I["2B"]
    ZR_before, Zt_before = ZR.copy(), Zt.copy()
    a = perturb_measurements(ZR, Zt, config, np.random.default_rng(42))
    b = perturb_measurements(ZR, Zt, config, np.random.default_rng(42))
    c = perturb_measurements(ZR, Zt, config, np.random.default_rng(43))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.any(np.all(np.isclose(a[0], c[0]), axis=(1, 2)))
    assert not np.any(np.all(np.isclose(a[1], c[1]), axis=1))
    # The input measurements are left untouched and the outputs are proper rotations.
    np.testing.assert_array_equal(ZR, ZR_before)
    np.testing.assert_array_equal(Zt, Zt_before)
    np.testing.assert_allclose(a[0] @ np.swapaxes(a[0], 1, 2), np.broadcast_to(np.eye(3), (200, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(a[0]), 1.0)
