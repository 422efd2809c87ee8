"""Error functions: analytic Jacobians against central finite differences, and basic invariants.

Finite differences go through each module's own ``retract``, so they check the
Jacobians with respect to the increment convention the solver actually applies
(standard: right quaternion-vector increments; chordal: left Euler increments).
"""

from __future__ import annotations

import numpy as np
import pytest

from pgo_chordal.core import chordal_error, se3, standard_error

MODULES = [standard_error, chordal_error]
STEP = 1e-6
RELATIVE_TOLERANCE = 1e-6


def random_rotations(rng, n: int) -> np.ndarray:
    """Uniformly distributed rotations (normalised Gaussian quaternions)."""
    return se3.quat_to_rotmat(rng.normal(size=(n, 4)))


def random_poses(rng, n: int, scale: float = 5.0):
    return random_rotations(rng, n), rng.normal(scale=scale, size=(n, 3))


def rotations_about_random_axes(rng, angles: np.ndarray) -> np.ndarray:
    axes = rng.normal(size=(len(angles), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return se3.exp_so3(axes * np.asarray(angles)[:, None])


def edges_with_measurement_error(rng, error_rotations: np.ndarray):
    """Random ``X_i, X_j`` and ``Z = X_i^-1 X_j E^-1``, so that ``Z^-1 X_i^-1 X_j = E``.

    ``E`` has the given rotations and a random translation.
    """
    n = len(error_rotations)
    Ri, ti = random_poses(rng, n)
    Rj, tj = random_poses(rng, n)
    RA, tA = se3.relative(Ri, ti, Rj, tj)
    ER, Et = error_rotations, rng.normal(size=(n, 3))
    ZR, Zt = se3.compose(RA, tA, *se3.inverse(ER, Et))
    return Ri, ti, Rj, tj, ZR, Zt


def edges_with_relative_rotation(rng, relative_rotations: np.ndarray):
    """Random ``X_i``, ``X_j = X_i (A_R, a_t)`` and a random measurement ``Z``."""
    n = len(relative_rotations)
    Ri, ti = random_poses(rng, n)
    Rj, tj = se3.compose(Ri, ti, relative_rotations, rng.normal(scale=5.0, size=(n, 3)))
    ZR, Zt = random_poses(rng, n)
    return Ri, ti, Rj, tj, ZR, Zt


def numeric_jacobians(module, Ri, ti, Rj, tj, ZR, Zt, step: float = STEP):
    """Central differences of ``module.residuals`` through ``module.retract`` of each end."""
    m = len(Ri)
    Ji = np.empty((m, module.DIM, 6))
    Jj = np.empty((m, module.DIM, 6))
    for k in range(6):
        dx = np.zeros((m, 6))
        dx[:, k] = step
        plus_i, minus_i = module.retract(Ri, ti, dx), module.retract(Ri, ti, -dx)
        plus_j, minus_j = module.retract(Rj, tj, dx), module.retract(Rj, tj, -dx)
        Ji[:, :, k] = (module.residuals(*plus_i, Rj, tj, ZR, Zt)
                       - module.residuals(*minus_i, Rj, tj, ZR, Zt)) / (2 * step)
        Jj[:, :, k] = (module.residuals(Ri, ti, *plus_j, ZR, Zt)
                       - module.residuals(Ri, ti, *minus_j, ZR, Zt)) / (2 * step)
    return Ji, Jj


def assert_jacobians_match(module, edge):
    _, Ji, Jj = module.linearize(*edge)
    Ni, Nj = numeric_jacobians(module, *edge)
    for analytic, numeric in ((Ji, Ni), (Jj, Nj)):
        scale = np.maximum(np.abs(analytic).max(axis=(1, 2)), 1.0)
        worst = np.abs(analytic - numeric).max(axis=(1, 2)) / scale
        assert worst.max() < RELATIVE_TOLERANCE, f"{module.NAME}: worst relative error {worst.max():.3e}"
    return Ji, Jj


# ------------------------------------------------------------------ Jacobians


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
def test_jacobians_match_finite_differences_on_random_edges(module, rng):
    edge = (*random_poses(rng, 200), *random_poses(rng, 200), *random_poses(rng, 200, scale=1.0))
    assert_jacobians_match(module, edge)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
def test_jacobians_match_finite_differences_near_a_fitting_measurement(module, rng):
    """The regime a converging solver lives in: ``Z`` close to ``X_i^-1 X_j``."""
    small = rotations_about_random_axes(rng, rng.uniform(0.0, 1e-2, size=100))
    edge = edges_with_measurement_error(rng, small)
    assert_jacobians_match(module, edge)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
@pytest.mark.parametrize("angle", [np.pi - 1e-3, np.pi - 1e-5, np.pi, -(np.pi - 1e-3)])
def test_jacobians_match_with_relative_rotation_near_pi(module, angle, rng):
    """``X_i^-1 X_j`` rotated by about pi; ``Z`` random, so the standard error ``E`` is generic.

    For the chordal error nothing is special about pi. For the standard error it
    checks that the Jacobians depend on ``Z^-1 X_i^-1 X_j``, not on a
    quaternion of ``X_i^-1 X_j`` (whose ``q_w >= 0`` sign flips here).
    """
    relative = rotations_about_random_axes(rng, np.full(50, angle))
    assert_jacobians_match(module, edges_with_relative_rotation(rng, relative))


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
@pytest.mark.parametrize("angle", [np.pi - 1e-3, np.pi - 1e-4, -(np.pi - 1e-3)])
def test_jacobians_match_with_measurement_error_near_pi(module, angle, rng):
    """``E = Z^-1 X_i^-1 X_j`` rotated by nearly pi: ``q_w`` of ``E`` is ``cos(angle/2) ~ 5e-4 .. 5e-5``.

    The standard residual is differentiable there (the step of 1e-6 does not reach
    ``q_w = 0``) and its Jacobian must be the one of the ``q_w >= 0`` representative.
    Exactly at pi the residual is discontinuous (see the sign-flip test), so pi
    itself is not a meaningful finite-difference point for it.
    """
    near_pi = rotations_about_random_axes(rng, np.full(50, angle))
    assert_jacobians_match(module, edges_with_measurement_error(rng, near_pi))


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
def test_jacobians_match_with_vertex_rotations_near_pi(module, rng):
    """Absolute orientations of both vertices near pi (and ``X_i^-1 X_j`` small)."""
    Ri = rotations_about_random_axes(rng, np.full(50, np.pi - 1e-3))
    Rj = Ri @ rotations_about_random_axes(rng, rng.uniform(0, 0.1, size=50))
    edge = (Ri, rng.normal(size=(50, 3)), Rj, rng.normal(size=(50, 3)), *random_poses(rng, 50, 1.0))
    assert_jacobians_match(module, edge)


def test_standard_residual_flips_sign_across_pi_and_jacobians_follow(rng):
    """Crossing a measurement error of pi, ``q_v`` of the ``q_w >= 0`` quaternion jumps from ``+n`` to ``-n``.

    The Jacobian on either side must match finite differences of the residual on
    that side: built from the un-normalised quaternion it would have the wrong
    sign on one of them.
    """
    n = 40
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    for angle, sign in ((np.pi - 1e-3, 1.0), (np.pi + 1e-3, -1.0)):
        edge = edges_with_measurement_error(rng, se3.exp_so3(axes * angle))
        e = standard_error.residuals(*edge)
        np.testing.assert_allclose(e[:, 3:], sign * axes * abs(np.sin(angle / 2)), atol=1e-12)
        assert_jacobians_match(standard_error, edge)


# ------------------------------------------------------------------ structure


def test_chordal_jacobians_are_exact_negatives(rng):
    edge = (*random_poses(rng, 100), *random_poses(rng, 100), *random_poses(rng, 100))
    _, Ji, Jj = chordal_error.linearize(*edge)
    assert np.array_equal(Ji, -Jj)
    e_single, J_single = chordal_error.linearize_single(*edge)
    assert np.array_equal(J_single, Jj)
    assert np.array_equal(e_single, chordal_error.residuals(*edge))


def test_chordal_jacobian_blocks_follow_design_formulas(rng):
    """docs/design.md §3.1 written literally: ``flatten_R(R_i^T G_a R_j)``, ``R_i^T``, ``-R_i^T [t_j]_x``."""
    Ri, ti = random_poses(rng, 30)
    Rj, tj = random_poses(rng, 30)
    _, J = chordal_error.linearize_single(Ri, ti, Rj, tj, *random_poses(rng, 30))
    Rit = np.swapaxes(Ri, 1, 2)
    generators = se3.so3_generators()
    for a in range(3):
        rotation_part = se3.flatten(Rit @ generators[a] @ Rj, np.zeros((30, 3)))[:, :9]
        np.testing.assert_allclose(J[:, :9, 3 + a], rotation_part, atol=1e-12)
    np.testing.assert_array_equal(J[:, :9, :3], 0.0)
    np.testing.assert_allclose(J[:, 9:, :3], Rit, atol=0)
    np.testing.assert_allclose(J[:, 9:, 3:], -Rit @ se3.skew(tj), atol=1e-12)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
def test_output_shapes(module, rng):
    edge = (*random_poses(rng, 7), *random_poses(rng, 7), *random_poses(rng, 7))
    e, Ji, Jj = module.linearize(*edge)
    assert e.shape == (7, module.DIM)
    assert Ji.shape == Jj.shape == (7, module.DIM, 6)
    np.testing.assert_array_equal(e, module.residuals(*edge))


# ------------------------------------------------------------------ residuals


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
def test_residual_is_zero_when_measurement_equals_relative_pose(module, rng):
    Ri, ti = random_poses(rng, 100)
    Rj, tj = random_poses(rng, 100)
    ZR, Zt = se3.relative(Ri, ti, Rj, tj)
    np.testing.assert_allclose(module.residuals(Ri, ti, Rj, tj, ZR, Zt), 0.0, atol=1e-12)


def test_standard_residual_is_translation_and_quaternion_vector_of_the_error(rng):
    """``e = (t_E, q_v)`` of ``E = Z^-1 X_i^-1 X_j``, ``q_w >= 0``: checked through ``v2t_quat``."""
    ER = random_rotations(rng, 100)
    edge = edges_with_measurement_error(rng, ER)
    e = standard_error.residuals(*edge)
    RE, tE = se3.compose(*se3.inverse(edge[4], edge[5]), *se3.relative(*edge[:4]))
    R_back, t_back = se3.v2t_quat(e)
    np.testing.assert_allclose(R_back, RE, atol=1e-12)
    np.testing.assert_allclose(t_back, tE, atol=1e-12)
    np.testing.assert_allclose(R_back, ER, atol=1e-12)


def test_chordal_residual_norm_is_frobenius_and_translation_distance(rng):
    """With identity information the chordal chi2 is ``sum ||R_A - R_Z||_F^2 + ||t_A - t_Z||^2``."""
    edge = (*random_poses(rng, 50), *random_poses(rng, 50), *random_poses(rng, 50))
    RA, tA = se3.relative(*edge[:4])
    expected = np.sum((RA - edge[4]) ** 2, axis=(1, 2)) + np.sum((tA - edge[5]) ** 2, axis=1)
    information = np.broadcast_to(np.eye(12), (50, 12, 12))
    np.testing.assert_allclose(chordal_error.chi2_per_edge(*edge, information), expected, rtol=1e-12)
    assert chordal_error.chi2(*edge, information) == pytest.approx(expected.sum(), rel=1e-12)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
def test_chi2_is_the_weighted_squared_residual(module, rng):
    edge = (*random_poses(rng, 20), *random_poses(rng, 20), *random_poses(rng, 20))
    factors = rng.normal(size=(20, module.DIM, module.DIM))
    information = factors @ np.swapaxes(factors, 1, 2)
    e = module.residuals(*edge)
    expected = np.array([e[k] @ information[k] @ e[k] for k in range(20)])
    np.testing.assert_allclose(module.chi2_per_edge(*edge, information), expected, rtol=1e-12)
    assert module.chi2(*edge, information) == pytest.approx(expected.sum(), rel=1e-12)
    assert isinstance(module.chi2(*edge, information), float)


# ------------------------------------------------------------------ retract


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
def test_retract_of_zero_is_identity(module, rng):
    R, t = random_poses(rng, 100)
    R_new, t_new = module.retract(R, t, np.zeros((100, 6)))
    np.testing.assert_allclose(R_new, R, atol=1e-14)
    np.testing.assert_allclose(t_new, t, atol=1e-14)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.NAME)
@pytest.mark.parametrize("size", [1e-6, 0.3, 2.0])
def test_retract_stays_in_so3(module, size, rng):
    R, t = random_poses(rng, 200)
    dx = rng.normal(scale=size, size=(200, 6))
    if module is standard_error:
        dx[:, 3:] = np.clip(dx[:, 3:], -0.57, 0.57)  # a quaternion vector part of norm < 1
    R_new, _ = module.retract(R, t, dx)
    np.testing.assert_allclose(np.swapaxes(R_new, 1, 2) @ R_new, np.broadcast_to(np.eye(3), R_new.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R_new), 1.0, atol=1e-12)


def test_standard_retract_composes_on_the_right(rng):
    R, t = random_poses(rng, 50)
    dx = rng.normal(scale=0.2, size=(50, 6))
    R_new, t_new = standard_error.retract(R, t, dx)
    R_expected, t_expected = se3.compose(R, t, *se3.v2t_quat(dx))
    np.testing.assert_allclose(R_new, R_expected, atol=1e-14)
    np.testing.assert_allclose(t_new, t_expected, atol=1e-12)


def test_chordal_retract_composes_euler_increment_on_the_left(rng):
    R, t = random_poses(rng, 50)
    dx = rng.normal(scale=0.2, size=(50, 6))
    R_new, t_new = chordal_error.retract(R, t, dx)
    R_expected, t_expected = se3.compose(*se3.ev2t(dx), R, t)
    np.testing.assert_allclose(R_new, R_expected, atol=1e-12)
    np.testing.assert_allclose(t_new, t_expected, atol=1e-12)


def test_chordal_retract_reorthonormalises_a_drifted_rotation(rng):
    R, t = random_poses(rng, 20)
    drifted = R + rng.normal(scale=1e-4, size=R.shape)
    R_new, _ = chordal_error.retract(drifted, t, np.zeros((20, 6)))
    np.testing.assert_allclose(R_new, se3.project_to_so3(drifted), atol=1e-14)
    np.testing.assert_allclose(np.swapaxes(R_new, 1, 2) @ R_new, np.broadcast_to(np.eye(3), R.shape), atol=1e-13)
