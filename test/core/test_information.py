"""Information projection 6-D <-> 12-D (pgo_chordal.core.information), checked against independent truth:
Monte-Carlo sampling, first-order propagation with finite-difference Jacobians, the round trip,
an independent SVD of the conditioned covariance, and the frame equivariance of flatten."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import dataset_path

from pgo_chordal.core import information, se3
from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.noise import TABLE_I, noise_covariance_6d


def random_measurements(rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
    return se3.exp_so3(rng.normal(size=(m, 3)) * 1.5), rng.normal(size=(m, 3)) * 3.0


def stacked(matrix: np.ndarray, m: int) -> np.ndarray:
    return np.broadcast_to(matrix, (m,) + matrix.shape).copy()


def relative_frobenius(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=(-2, -1)) / np.linalg.norm(b, axis=(-2, -1))


def measurement_12d(ZR: np.ndarray, Zt: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``flatten(Z v2t_quat(delta))`` for one measurement and many ``delta`` (independent of the module)."""
    dR, dt = se3.v2t_quat(delta)
    return se3.flatten(ZR @ dR, dt @ ZR.T + Zt)


# ---------------------------------------------------------------- round trip 6-D -> 12-D -> 6-D


@pytest.mark.parametrize("name", sorted(TABLE_I))
def test_round_trip_returns_table_i_covariance(name, rng):
    ZR, Zt = random_measurements(rng, 20)
    cov_6d = noise_covariance_6d(TABLE_I[name])
    omega_12d = information.project_information_12d(ZR, Zt, stacked(np.linalg.inv(cov_6d), 20), epsilon=1e-6)
    back = np.linalg.inv(information.project_information_6d(ZR, Zt, omega_12d))

    assert np.max(relative_frobenius(back, cov_6d)) < 0.03
    # Translation never meets a nonlinearity (v2t/flatten/unflatten are linear in t): exact.
    np.testing.assert_allclose(back[:, :3, :3], stacked(cov_6d[:3, :3], 20), rtol=1e-6, atol=1e-12)


# ---------------------------------------------------------------- the 12-D Gaussian itself


def test_covariance_12d_matches_monte_carlo_for_small_noise(rng):
    cov_6d = noise_covariance_6d(TABLE_I["2A"])
    ZR, Zt = random_measurements(rng, 1)
    mean_ut, cov_ut = information.covariance_12d(ZR, Zt, np.linalg.inv(cov_6d)[None])

    delta = rng.multivariate_normal(np.zeros(6), cov_6d, size=100_000)
    samples = measurement_12d(ZR[0], Zt[0], delta)
    cov_mc = np.cov(samples.T)

    assert relative_frobenius(cov_ut[0], cov_mc) < 0.02
    # The mean is shifted off flatten(Z) by the curvature of SO(3) (second order, ~0.01 here):
    # the UT must see the same shift, to within the Monte-Carlo standard error.
    standard_error = samples.std(axis=0) / np.sqrt(len(samples))
    shift = mean_ut[0] - se3.flatten(ZR[0], Zt[0])
    assert np.linalg.norm(shift[:9]) > 10 * np.linalg.norm(standard_error[:9])
    assert np.all(np.abs(mean_ut[0] - samples.mean(axis=0)) < 4.5 * standard_error)


def test_covariance_12d_is_first_order_propagation_for_tiny_noise(rng):
    cov_6d = noise_covariance_6d(TABLE_I["1A"]) * 1e-6
    ZR, Zt = random_measurements(rng, 3)
    _, cov_ut = information.covariance_12d(ZR, Zt, stacked(np.linalg.inv(cov_6d), 3))

    h = 1e-6
    for k in range(3):
        J = np.stack(
            [
                (measurement_12d(ZR[k], Zt[k], h * e) - measurement_12d(ZR[k], Zt[k], -h * e)) / (2 * h)
                for e in np.eye(6)
            ],
            axis=1,
        )
        assert relative_frobenius(cov_ut[k], J @ cov_6d @ J.T) < 1e-5


def test_covariance_12d_is_equivariant_in_the_measurement_frame(rng):
    """flatten(Z D) = K flatten(D) + (0, t_Z) with K = blockdiag(R_Z x4), so cov(Z) = K cov(I) K^T."""
    cov_6d = noise_covariance_6d(TABLE_I["3B"])
    ZR, Zt = random_measurements(rng, 4)
    omega = stacked(np.linalg.inv(cov_6d), 4)
    _, cov_z = information.covariance_12d(ZR, Zt, omega)
    _, cov_identity = information.covariance_12d(*se3.identity(4), omega)
    K = np.zeros((4, 12, 12))
    for block in range(4):
        K[:, 3 * block : 3 * block + 3, 3 * block : 3 * block + 3] = ZR
    np.testing.assert_allclose(cov_z, K @ cov_identity @ np.swapaxes(K, 1, 2), atol=1e-12)


def test_unscented_weights_are_the_reference_ones():
    w_m, w_c = information.unscented_weights(6)
    lam = 1e-6 * 6
    assert w_m.shape == w_c.shape == (13,)
    assert w_m[0] == pytest.approx(lam / (6 + lam)) and w_c[0] == pytest.approx(lam / (6 + lam) + 3 - 1e-6)
    np.testing.assert_allclose(w_m[1:], 1 / (2 * (6 + lam)))
    np.testing.assert_allclose(w_c[1:], 1 / (2 * (6 + lam)))
    assert w_m.sum() == pytest.approx(1.0, abs=1e-15)


def test_sigma_points_reproduce_the_covariance(rng):
    A = rng.normal(size=(5, 6, 6))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    offsets = information.sigma_point_offsets(cov)
    w_m, w_c = information.unscented_weights(6)
    mean, rebuilt = information.reconstruct_gaussian(offsets, w_m, w_c)
    np.testing.assert_allclose(mean, 0.0, atol=1e-12)
    np.testing.assert_allclose(rebuilt, cov, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(offsets[:, 0], 0.0)
    np.testing.assert_allclose(offsets[:, 1::2], -offsets[:, 2::2])


# ---------------------------------------------------------------- conditioning and the information


@pytest.mark.parametrize("epsilon", [0.1, 1e-6])
@pytest.mark.parametrize("name", sorted(TABLE_I))
def test_projected_information_is_symmetric_positive_definite(name, epsilon, rng):
    ZR, Zt = random_measurements(rng, 10)
    omega_6d = stacked(np.linalg.inv(noise_covariance_6d(TABLE_I[name])), 10)
    omega_12d = information.project_information_12d(ZR, Zt, omega_6d, epsilon=epsilon)
    assert omega_12d.shape == (10, 12, 12)
    np.testing.assert_array_equal(omega_12d, np.swapaxes(omega_12d, 1, 2))
    assert np.all(np.linalg.eigvalsh(omega_12d) > 0)
    back = information.project_information_6d(ZR, Zt, omega_12d)
    np.testing.assert_array_equal(back, np.swapaxes(back, 1, 2))
    assert np.all(np.linalg.eigvalsh(back) > 0)


# variances from 1e-30 to 1e30, isotropic and as a 2-D front-end sends them (huge on z, roll, pitch)
EXTREME_VARIANCES = [np.full(6, v) for v in (1e-30, 1e-12, 1e4, 1e6, 1e12, 1e30)] + [
    np.array([1e-4, 1e-4, 1e4, 1e4, 1e4, 1e-6]), np.array([1e-4, 1e-4, 1e30, 1e30, 1e30, 1e-6])]


@pytest.mark.parametrize("epsilon", [1e-6, 0.1])
@pytest.mark.parametrize("variances", EXTREME_VARIANCES, ids=lambda v: "-".join(f"{x:.0e}" for x in v))
def test_information_of_any_scale_projects_to_a_finite_positive_semidefinite_one(variances, epsilon, rng):
    """Below a variance 1e10 times epsilon the floor used to skip the 12-D covariance's null directions
    (its rounding tolerance grew with the largest singular value past epsilon): their exact zeros were
    inverted to infinity and every later chi2 was not finite."""
    from pgo_chordal.core import accel

    ZR, Zt = random_measurements(rng, 4)
    omega_6d = stacked(np.diag(1.0 / variances), 4)
    for project in (information.project_information_12d, accel.project_information_12d):
        omega_12d = project(ZR, Zt, omega_6d, epsilon)
        assert np.all(np.isfinite(omega_12d))
        eigenvalues = np.linalg.eigvalsh(omega_12d)
        # positive semi-definite to rounding (an information 1e-30 beside 1e4 is a rounding-level eigenvalue)
        assert np.all(eigenvalues >= -1e-12 * eigenvalues.max(axis=-1, keepdims=True))
        # the floored null directions: information 1 / epsilon at most (the covariance there is >= epsilon)
        assert eigenvalues.max() <= (1 + 1e-6) / epsilon + 1.0 / variances.min()
    np.testing.assert_allclose(accel.project_information_12d(ZR, Zt, omega_6d, epsilon),
                               information.project_information_12d(ZR, Zt, omega_6d, epsilon),
                               rtol=1e-7, atol=1e-9 / epsilon)


def test_singular_values_below_epsilon_get_epsilon_added(rng):
    ZR, Zt = random_measurements(rng, 6)
    omega_6d = stacked(np.linalg.inv(noise_covariance_6d(TABLE_I["2A"])), 6)
    epsilon = 5e-3  # between 2A's first-order singular values (0.1, 0.02) and the curvature ones
    _, cov = information.covariance_12d(ZR, Zt, omega_6d)
    s = np.linalg.svd(cov, compute_uv=False)  # independent, general (non-hermitian) SVD
    expected = np.where(s < epsilon, s + epsilon, s)
    assert np.all(np.sum(s < epsilon, axis=1) >= 6) and np.all(np.sum(s >= epsilon, axis=1) >= 6)

    U, s_hat = information.condition_covariance(cov, epsilon)
    np.testing.assert_allclose(s_hat, expected, rtol=1e-9, atol=1e-15)

    omega_12d = information.project_information_12d(ZR, Zt, omega_6d, epsilon=epsilon)
    conditioned = np.linalg.inv(omega_12d)
    np.testing.assert_allclose(np.linalg.svd(conditioned, compute_uv=False), expected, rtol=1e-6)
    # U S_hat U^T: the original covariance plus epsilon on the conditioned directions only.
    added = np.einsum("mik,mk,mjk->mij", U, s_hat - s, U)
    np.testing.assert_allclose(conditioned, cov + added, rtol=1e-6, atol=1e-9 * epsilon)


def direct_information_12d(ZR, Zt, omega_6d, epsilon):
    """The projection by its definition: 12-D covariance in each measurement's frame, conditioned, inverted."""
    _, cov = information.covariance_12d(ZR, Zt, omega_6d)
    U, s_hat = information.condition_covariance(cov, epsilon)
    return np.einsum("mik,mk,mjk->mij", U, 1.0 / s_hat, U), np.einsum("mik,mk,mjk->mij", U, s_hat, U)


def random_information_6d(rng, m: int) -> np.ndarray:
    """Distinct, correlated 6x6 informations (rotation and translation coupled), std 0.01..0.5."""
    A = rng.normal(size=(m, 6, 6)) * rng.uniform(0.01, 0.5, size=(m, 1, 1))
    return np.linalg.inv(A @ np.swapaxes(A, 1, 2) / 6 + 1e-4 * np.eye(6))


@pytest.mark.parametrize("epsilon", [1e-6, 1e-3, 5e-3])
def test_projection_matches_its_definition_in_every_frame(epsilon, rng):
    """The fast path (canonical frame, parity blocks, one decomposition per distinct matrix) against the
    definition evaluated in each edge's own frame."""
    ZR, Zt = random_measurements(rng, 40)
    omega_6d = np.concatenate([random_information_6d(rng, 20), stacked(np.linalg.inv(
        noise_covariance_6d(TABLE_I["3B"])), 20)])
    expected_omega, expected_cov = direct_information_12d(ZR, Zt, omega_6d, epsilon)
    omega_12d = information.project_information_12d(ZR, Zt, omega_6d, epsilon=epsilon)
    assert np.max(relative_frobenius(omega_12d, expected_omega)) < 1e-8
    assert np.max(relative_frobenius(np.linalg.inv(omega_12d), expected_cov)) < 1e-8


def test_canonical_covariance_has_no_odd_even_coupling(rng):
    """The structure the fast path relies on, checked on the definition's own 12-D covariance."""
    omega_6d = random_information_6d(rng, 10)
    _, cov = information.covariance_12d(*se3.identity(10), omega_6d)
    basis = information._PARITY_BASIS
    np.testing.assert_allclose(basis @ basis.T, np.eye(12), atol=1e-15)
    in_basis = basis @ cov @ basis.T
    scale = np.linalg.norm(cov, axis=(1, 2))[:, None, None]
    assert np.max(np.abs(in_basis[:, :6, 6:]) / scale) < 1e-12
    assert np.min(np.linalg.norm(in_basis[:, 6:, 6:], axis=(1, 2))) > 0  # both blocks are really there


def test_a_singular_value_equal_to_epsilon_is_kept_in_every_frame(rng):
    """sphere2500's case: translation variance exactly epsilon is not "below epsilon" in any frame
    (the per-frame SVD of the definition decides it by rounding, at random)."""
    ZR, Zt = random_measurements(rng, 200)
    omega_6d = stacked(np.diag([10.0, 10.0, 10.0, 400.0, 400.0, 400.0]), 200)
    conditioned = np.linalg.inv(information.project_information_12d(ZR, Zt, omega_6d, epsilon=0.1))
    # the translation directions are eigenvectors (diagonal information): kept gives 0.1 I, floored 0.2 I
    np.testing.assert_allclose(conditioned[:, 9:, 9:], stacked(0.1 * np.eye(3), 200), rtol=0, atol=1e-12)
    # the rotation's (8 x 1/400 in the skew coordinates) and the curvature directions: floored, 0.1 + s
    s = np.sort(np.linalg.eigvalsh(conditioned), axis=1)
    np.testing.assert_allclose(s[:, -3:], 0.1 + 0.0197, rtol=1e-6)
    assert np.all(s[:, :-3] >= 0.1 - 1e-12)


def test_projection_is_deterministic(rng):
    ZR, Zt = random_measurements(rng, 8)
    omega_6d = stacked(np.linalg.inv(noise_covariance_6d(TABLE_I["3B"])), 8)
    a = information.project_information_12d(ZR, Zt, omega_6d, epsilon=1e-6)
    b = information.project_information_12d(ZR.copy(), Zt.copy(), omega_6d.copy(), epsilon=1e-6)
    np.testing.assert_array_equal(a, b)
    # Edges are independent of each other: one edge alone gives the same rows.
    np.testing.assert_allclose(information.project_information_12d(ZR[3:4], Zt[3:4], omega_6d[3:4], 1e-6), a[3:4])


def test_bad_inputs_raise():
    ZR, Zt = se3.identity(2)
    omega = stacked(np.eye(6), 2)
    with pytest.raises(PgoError, match="positive definite"):
        information.project_information_12d(ZR, Zt, stacked(np.diag([1, 1, 1, 1, 1, -1.0]), 2))
    with pytest.raises(PgoError, match="expected"):
        information.project_information_12d(ZR, Zt, omega[:1])
    with pytest.raises(PgoError, match="epsilon"):
        information.project_information_12d(ZR, Zt, omega, epsilon=0.0)


# ---------------------------------------------------------------- a real graph


def read_edges(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = [line.split()[3:] for line in path.read_text().splitlines() if line.startswith("EDGE_SE3:QUAT")]
    values = np.array(rows, dtype=float)
    upper = np.zeros((len(values), 6, 6))
    rows_index, cols_index = np.triu_indices(6)
    upper[:, rows_index, cols_index] = values[:, 7:]
    omega = upper + np.swapaxes(upper, 1, 2) - upper * np.eye(6)
    return se3.quat_to_rotmat(values[:, 3:7]), values[:, :3], omega


def test_sphere2500_projects_fast_and_positive_definite():
    ZR, Zt, omega_6d = read_edges(dataset_path("sphere2500"))
    assert len(ZR) == 4949
    start = time.perf_counter()
    omega_12d = information.project_information_12d(ZR, Zt, omega_6d)
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, f"projecting 4949 edges took {elapsed:.3f} s"
    assert np.all(np.linalg.eigvalsh(omega_12d) > 0)


# ---------------------------------------------------------------- the relative epsilon (the default)
@pytest.mark.parametrize("factor", [0.2, 1e-3])
def test_the_relative_floor_is_scale_free(factor, rng):
    """Information c * Omega projects to c * Omega_bar for any scale c: units and noise level do not move the
    chordal optimum (an absolute epsilon does: it floors measured directions of a small covariance)."""
    ZR, Zt = random_measurements(rng, 8)
    A = rng.normal(size=(8, 6, 6))
    # correlated, sigmas of ~1e-5 (m, rad) and below: where the map to 12-D is linear for the unscented points
    # (its curvature is a relative 6 sigma^2) and the second-order block, ~sigma^4, is far below the floor: the
    # rule is scale-free up to those second-order terms
    omega_6d = 1e10 * np.linalg.inv(A @ np.swapaxes(A, 1, 2) / 6 + np.eye(6))  # sigmas ~1e-5
    epsilon = information.RelativeEpsilon(factor)
    base = information.project_information_12d(ZR, Zt, omega_6d, epsilon)
    for scale in (1e2, 1e4, 1e8):
        np.testing.assert_allclose(information.project_information_12d(ZR, Zt, scale * omega_6d, epsilon),
                                   scale * base, rtol=1e-4, atol=1e-4 * scale * np.abs(base).max())
    absolute = information.project_information_12d(ZR, Zt, omega_6d, 1e-6)
    assert not np.allclose(information.project_information_12d(ZR, Zt, 1e4 * omega_6d, 1e-6), 1e4 * absolute,
                           rtol=1e-1)


@pytest.mark.parametrize("factor", [0.2, 1e-3])
def test_the_relative_floor_is_the_absolute_one_at_factor_times_the_weakest_measured_value(factor, rng):
    """Per edge, the relative floor equals the paper's absolute one with epsilon = factor times the smallest
    singular value of the odd-parity block (the measured directions), and that block is never floored."""
    A = rng.normal(size=(5, 6, 6)) * np.logspace(-4, -1.5, 6)[None, :, None]  # anisotropic, sigmas < 0.1
    omega_6d = np.linalg.inv(A @ np.swapaxes(A, 1, 2) + 1e-12 * np.eye(6))
    ZR, Zt = random_measurements(rng, 5)
    relative = information.project_information_12d(ZR, Zt, omega_6d, information.RelativeEpsilon(factor))
    for k in range(5):
        blocks = information._canonical_covariance_blocks(omega_6d[k:k + 1])
        measured = np.abs(np.linalg.eigvalsh(blocks[0, 0]))
        second_order = np.abs(np.linalg.eigvalsh(blocks[0, 1]))
        epsilon = factor * measured.min()
        assert epsilon < measured.min()  # nothing measured is floored
        absolute = information.project_information_12d(ZR[k:k + 1], Zt[k:k + 1], omega_6d[k:k + 1], epsilon)
        np.testing.assert_allclose(relative[k:k + 1], absolute, rtol=1e-6, atol=1e-12 * np.abs(absolute).max())
        assert second_order.max() < measured.max()  # the even block is the small, second-order one


@pytest.mark.parametrize("variances", EXTREME_VARIANCES, ids=lambda v: "-".join(f"{x:.0e}" for x in v))
def test_information_of_any_scale_projects_finite_under_the_relative_floor(variances, rng):
    from pgo_chordal.core import accel

    ZR, Zt = random_measurements(rng, 4)
    omega_6d = stacked(np.diag(1.0 / variances), 4)
    epsilon = information.DEFAULT_EPSILON
    numpy_path = information.project_information_12d(ZR, Zt, omega_6d, epsilon)
    compiled = accel.project_information_12d(ZR, Zt, omega_6d, epsilon)
    for omega_12d in (numpy_path, compiled):
        assert np.all(np.isfinite(omega_12d))
        eigenvalues = np.linalg.eigvalsh(omega_12d)
        assert np.all(eigenvalues >= -1e-12 * eigenvalues.max(axis=-1, keepdims=True))
    np.testing.assert_allclose(compiled, numpy_path, rtol=1e-7, atol=1e-9 * np.abs(numpy_path).max())


def test_a_relative_epsilon_is_a_fraction():
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(PgoError):
            information.RelativeEpsilon(bad)
