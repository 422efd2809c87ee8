"""The compiled kernels (pgo_chordal/core/accel/_kernels.c) against their numpy definitions (dispatched by
pgo_chordal.core.accel), and the solver run on either: same results to rounding. The numpy side is itself
checked against finite differences and g2o elsewhere (test_error_jacobians.py, test_chi2_vs_g2o.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import dataset_path

from pgo_chordal.core import accel as kernels
from pgo_chordal.core import chordal_error, se3, standard_error
from pgo_chordal.core.chordal_error import relative_residuals
from pgo_chordal.core.information import project_information_12d
from pgo_chordal.core.solver import optimize
from pgo_chordal.io.g2o import read_g2o


def random_poses(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    return se3.exp_so3(rng.normal(size=(n, 3)) * 1.5), rng.normal(size=(n, 3)) * 5.0


def random_edges(rng, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    i = rng.integers(0, n, size=m)
    return i, (i + rng.integers(1, n, size=m)) % n


def relative_max(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def test_the_extension_is_built_and_used():
    """CI must run the compiled path (a missing compiler would otherwise pass silently on the fallback)."""
    if os.environ.get("PGO_CHORDAL_KERNELS", "").lower() == "numpy":
        pytest.fail("PGO_CHORDAL_KERNELS=numpy is set: the compiled kernels are not under test")
    assert kernels.ACTIVE == "compiled"


def test_a_stale_build_falls_back_to_numpy_with_a_warning(monkeypatch):
    """A compiled library without one of the entry points (built from an older source tree) must not make the
    package unimportable: a warning naming the file and the fix, and the numpy kernels."""
    class Stale:
        def __getattr__(self, name):
            raise AttributeError(f"undefined symbol: {name}")

    monkeypatch.setattr(kernels.ctypes, "CDLL", lambda path: Stale())
    with pytest.warns(RuntimeWarning, match=r"_kernels.*rebuild"):
        assert kernels._load() is None


def test_the_library_is_built_from_the_source_beside_it():
    """setup.py compiles the source's sha256 in; the loaded library must carry that of the file in this tree."""
    source = kernels.Path(kernels.__file__).with_name("_kernels.c")
    assert kernels._LIB.pgo_source_stamp().decode() == kernels.source_stamp(source)
    assert len(kernels.source_stamp(source)) == 16


def test_a_build_older_than_its_source_falls_back_to_numpy_with_a_warning(monkeypatch):
    """A library with every entry point but built from another _kernels.c would compute what the source no longer
    says: a warning naming both stamps and the fix, and the numpy kernels."""
    monkeypatch.setattr(kernels, "source_stamp", lambda source: "0123456789abcdef")
    with pytest.warns(RuntimeWarning, match=r"built from another version of _kernels.c .*0123456789abcdef.*rebuild"):
        assert kernels._load() is None


def test_relative_poses(rng):
    R, t = random_poses(rng, 50)
    i, j = random_edges(rng, 50, 300)
    RA, tA = kernels.relative_poses(R, t, i, j)
    expected_R, expected_t = se3.relative(R[i], t[i], R[j], t[j])
    assert relative_max(RA, expected_R) < 1e-14 and relative_max(tA, expected_t) < 1e-14
    np.testing.assert_array_equal(np.concatenate(kernels.relative_poses(R, t, i[:0], j[:0]), axis=None), [])


@pytest.mark.parametrize("d", [6, 12])
def test_quadratic_sum(rng, d):
    A = rng.normal(size=(400, d, d))
    information = A @ np.swapaxes(A, 1, 2)
    e = rng.normal(size=(400, d))
    expected = float(np.einsum("mi,mij,mj->", e, information, e))
    assert kernels.quadratic_sum(e, information) == pytest.approx(expected, rel=1e-13)
    assert kernels.quadratic_sum(e, information, use_compiled=False) == pytest.approx(expected, rel=1e-13)
    assert kernels.quadratic_sum(e[:0], information[:0]) == 0.0


def test_chordal_normal_blocks_match_the_numpy_jacobian_product(rng):
    R, t = random_poses(rng, 40)
    i, j = random_edges(rng, 40, 250)
    ZR, Zt = random_poses(rng, 250)
    information = project_information_12d(ZR, Zt, np.broadcast_to(np.diag([4.0, 4, 4, 90, 90, 90]), (250, 6, 6)),
                                          epsilon=1e-3)
    RA, tA = se3.relative(R[i], t[i], R[j], t[j])
    e = relative_residuals(RA, tA, se3.flatten(ZR, Zt))
    A, g = kernels.chordal_normal_blocks(R, t, i, j, e, information)
    A_ref, g_ref = kernels.chordal_normal_blocks(R, t, i, j, e, information, use_compiled=False)
    assert relative_max(A, A_ref) < 1e-13 and relative_max(g, g_ref) < 1e-13
    np.testing.assert_array_equal(A, np.swapaxes(A, 1, 2))


def test_chordal_retract_matches_numpy_including_the_svd_fallback(rng):
    R, t = random_poses(rng, 300)
    dx = rng.normal(size=(300, 6)) * 0.4
    R[5] *= 1.01  # not orthonormal: Newton converges within its steps
    R[9] = -R[9]  # det < 0: SVD
    R[11] = rng.normal(size=(3, 3)) * 10  # far from SO(3): SVD
    R_new, t_new = kernels.chordal_retract(R, t, dx)
    R_ref, t_ref = kernels.chordal_retract(R, t, dx, use_compiled=False)
    assert relative_max(R_new, R_ref) < 1e-13 and relative_max(t_new, t_ref) < 1e-13
    np.testing.assert_allclose(np.swapaxes(R_new, 1, 2) @ R_new, np.broadcast_to(np.eye(3), (300, 3, 3)), atol=1e-12)
    assert np.all(np.linalg.det(R_new) > 0)


@pytest.mark.parametrize("g2o_compatible", [False, True])
def test_standard_retract_matches_numpy_on_both_sides_of_the_unit_ball(rng, g2o_compatible):
    """Vector parts inside the unit ball (q_w = sqrt(1 - |q_v|^2)) and outside it (our half-turn, or g2o's
    identity): the same poses as standard_error.retract."""
    R, t = random_poses(rng, 400)
    dx = rng.normal(size=(400, 6)) * 0.8
    outside = np.sum(dx[:, 3:] ** 2, axis=1) > 1.0
    assert 50 < outside.sum() < 350
    R_new, t_new = kernels.standard_retract(R, t, dx, g2o_compatible)
    R_ref, t_ref = standard_error.retract(R, t, dx, g2o_compatible)
    assert relative_max(R_new, R_ref) < 1e-14 and relative_max(t_new, t_ref) < 1e-14
    if g2o_compatible:
        np.testing.assert_allclose(R_new[outside], R[outside], atol=1e-15)


def test_an_index_outside_the_vertices_is_refused_before_the_kernel_reads_it(rng):
    R, t = random_poses(rng, 5)
    for bad in (5, -1):
        with pytest.raises(ValueError, match=r"kernels.relative_poses: an index is outside \[0, 5\)"):
            kernels.relative_poses(R, t, np.array([0, 1]), np.array([2, bad]))


def test_standard_chi2_of_relative_both_quaternion_branches(rng):
    ZR, Zt = random_poses(rng, 500)  # rotations up to ~4 rad: both the w branch and the general routine
    RA, tA = random_poses(rng, 500)
    A = rng.normal(size=(500, 6, 6))
    information = A @ np.swapaxes(A, 1, 2) + np.eye(6)
    trace = np.trace(np.swapaxes(ZR, 1, 2) @ RA, axis1=1, axis2=2)
    assert np.sum(trace > 0) > 50 and np.sum(trace <= 0) > 50
    expected = kernels.standard_chi2_of_relative(RA, tA, ZR, Zt, information, use_compiled=False)
    assert kernels.standard_chi2_of_relative(RA, tA, ZR, Zt, information) == pytest.approx(expected, rel=1e-13)


def test_chordal_evaluate_is_the_evaluation_in_one_pass(rng):
    """Relative poses, chordal residual and chi2, standard chi2 (both quaternion branches) against numpy."""
    R, t = random_poses(rng, 60)
    i, j = random_edges(rng, 60, 400)
    ZR, Zt = random_poses(rng, 400)  # random measurements: many error rotations beyond 120 degrees
    A12 = rng.normal(size=(400, 12, 12))
    A6 = rng.normal(size=(400, 6, 6))
    information_12d, information_6d = A12 @ np.swapaxes(A12, 1, 2), A6 @ np.swapaxes(A6, 1, 2) + np.eye(6)
    Z_flat = se3.flatten(ZR, Zt)
    ours = kernels.chordal_evaluate(R, t, i, j, Z_flat, information_12d, ZR, Zt, information_6d)
    reference = kernels.chordal_evaluate(R, t, i, j, Z_flat, information_12d, ZR, Zt, information_6d,
                                         use_compiled=False)
    for a, b in zip(ours[:3], reference[:3]):
        assert relative_max(a, b) < 1e-14
    assert ours[3] == pytest.approx(reference[3], rel=1e-13)
    assert ours[4] == pytest.approx(reference[4], rel=1e-13)
    np.testing.assert_allclose(reference[2], chordal_error.residuals(R[i], t[i], R[j], t[j], ZR, Zt), atol=1e-13)
    RA, tA = ours[:2]
    trace = np.trace(np.swapaxes(ZR, 1, 2) @ RA, axis1=1, axis2=2)
    assert np.sum(trace > 0) > 50 and np.sum(trace <= 0) > 50


def test_standard_evaluate_is_the_evaluation_in_one_pass(rng):
    """Relative poses, the standard residual, error rotation and quaternion, and the chi2 against numpy, with
    error rotations on both sides of 120 degrees (the C pass leaves those to the general routine)."""
    R, t = random_poses(rng, 60)
    i, j = random_edges(rng, 60, 400)
    ZR, Zt = random_poses(rng, 400)
    A6 = rng.normal(size=(400, 6, 6))
    information = A6 @ np.swapaxes(A6, 1, 2) + np.eye(6)
    ours = kernels.standard_evaluate(R, t, i, j, ZR, Zt, information)
    reference = kernels.standard_evaluate(R, t, i, j, ZR, Zt, information, use_compiled=False)
    for a, b in zip(ours[:5], reference[:5]):
        assert relative_max(a, b) < 1e-13
    assert ours[5] == pytest.approx(reference[5], rel=1e-13)
    np.testing.assert_allclose(reference[2], standard_error.residuals(R[i], t[i], R[j], t[j], ZR, Zt), atol=1e-13)
    trace = np.trace(ours[3], axis1=1, axis2=2)
    assert np.sum(trace > 0) > 50 and np.sum(trace <= 0) > 50


def test_rotate_information_is_the_block_rotation(rng):
    A = rng.normal(size=(3, 12, 12))
    omega0 = A @ np.swapaxes(A, 1, 2)
    index = rng.integers(0, 3, size=40)
    R = se3.exp_so3(rng.normal(size=(40, 3)))
    K = np.zeros((40, 12, 12))
    for block in range(4):
        K[:, 3 * block:3 * block + 3, 3 * block:3 * block + 3] = R
    expected = K @ omega0[index] @ np.swapaxes(K, 1, 2)
    for use_compiled in (True, False):
        out = kernels.rotate_information(omega0, index, R, use_compiled=use_compiled)
        assert relative_max(out, expected) < 1e-13
        np.testing.assert_array_equal(out, np.swapaxes(out, 1, 2))


@pytest.mark.parametrize("epsilon", [1e-6, 1e-2, 0.1])
@pytest.mark.parametrize("shared", [False, True], ids=["per-edge", "per-distinct"])
def test_project_information_is_the_numpy_projection(rng, epsilon, shared):
    """Jacobi eigendecompositions in C against numpy's LAPACK path, on both of its branches (most edges with
    their own information: fused per edge; few distinct: once per information, then rotated), with
    correlated informations and one whose translation variance equals epsilon (the floor's edge)."""
    A = rng.normal(size=(30, 6, 6)) * rng.uniform(0.01, 0.5, size=(30, 1, 1))
    distinct = np.concatenate([np.linalg.inv(A @ np.swapaxes(A, 1, 2) / 6 + 1e-4 * np.eye(6)),
                               np.diag([1 / epsilon] * 3 + [400.0] * 3)[None]])
    index = rng.integers(0, 31, size=200) if shared else rng.permutation(31)
    R = se3.exp_so3(rng.normal(size=(index.size, 3)))
    got = kernels.project_information(distinct, index, R, epsilon)
    expected = kernels.project_information(distinct, index, R, epsilon, use_compiled=False)
    assert relative_max(got, expected) < 1e-9
    np.testing.assert_array_equal(got, np.swapaxes(got, 1, 2))
    # the edge on the floor's edge keeps its translation variance epsilon (floored it would read 2 epsilon)
    on_edge = np.flatnonzero(index == 30)
    translation = np.linalg.inv(got[on_edge])[:, 9:, 9:]
    np.testing.assert_allclose(translation, np.broadcast_to(epsilon * np.eye(3), translation.shape),
                               rtol=0, atol=1e-9 * epsilon)


@pytest.mark.parametrize("error", ["chordal", "standard"])
def test_solver_gives_the_same_result_on_either_path(error):
    """A whole run in a fresh process with PGO_CHORDAL_KERNELS=numpy against this one, on a real graph."""
    path = dataset_path("smallGrid3D")
    code = (
        "import json, sys; from pgo_chordal.io.g2o import read_g2o; from pgo_chordal.core.solver import optimize; "
        "from pgo_chordal.core import accel as kernels; assert kernels.ACTIVE == 'numpy'; "
        f"r = optimize(read_g2o(sys.argv[1]), error='{error}', max_iterations=8, relative_chi2_tolerance=0); "
        "print(json.dumps([[i.chi2, i.error_chi2] for i in r.iterations] + [r.translations.tolist()]))"
    )
    out = subprocess.run([sys.executable, "-c", code, str(path)], env=dict(os.environ, PGO_CHORDAL_KERNELS="numpy"),
                         capture_output=True, text=True, check=True).stdout
    numpy_run = json.loads(out)
    compiled = optimize(read_g2o(path), error=error, max_iterations=8, relative_chi2_tolerance=0)
    history = np.array([[i.chi2, i.error_chi2] for i in compiled.iterations])
    np.testing.assert_allclose(history, np.array(numpy_run[:-1]), rtol=1e-9)
    np.testing.assert_allclose(compiled.translations, np.array(numpy_run[-1]), rtol=1e-9, atol=1e-9)


def test_compiled_scatter_assembles_what_the_sparse_operators_do(rng, monkeypatch):
    from pgo_chordal.core.normal_equations import NormalEquationsPattern

    n, m = 30, 120
    i, j = random_edges(rng, n, m - 10)
    i, j = np.concatenate([i, j[:10]]), np.concatenate([j, i[:10]])  # reversed copies share a block
    pattern = NormalEquationsPattern(n, i, j, np.array([0, 7]))  # two gauge vertices: some targets are -1
    blocks = [rng.normal(size=(m, 6, 6)) for _ in range(3)]
    A = blocks[0] + np.swapaxes(blocks[0], 1, 2)
    g_i, g_j = rng.normal(size=(m, 6)), rng.normal(size=(m, 6))
    compiled = pattern.assemble(*blocks, g_i, g_j), pattern.assemble_symmetric_pair(A, g_j)
    monkeypatch.setattr(kernels, "ACTIVE", "numpy")
    operators = pattern.assemble(*blocks, g_i, g_j), pattern.assemble_symmetric_pair(A, g_j)
    for ours, reference in zip(compiled, operators):
        for a, b in zip(ours, reference):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)


def graph_with_gauges_and_reversed_edges(rng, n: int, m: int) -> tuple:
    """``(R, t, edge_i, edge_j, pattern, information_12d)``: random poses, ``m`` edges of which the last 10
    reverse earlier ones, gauge vertices 0 and 7, random SPD 12x12 informations."""
    from pgo_chordal.core.normal_equations import NormalEquationsPattern

    R, t = random_poses(rng, n)
    i, j = random_edges(rng, n, m - 10)
    i, j = np.concatenate([i, j[:10]]), np.concatenate([j, i[:10]])
    A = rng.normal(size=(m, 12, 12))
    return R, t, i, j, NormalEquationsPattern(n, i, j, np.array([0, 7])), A @ np.swapaxes(A, 1, 2)


def test_fused_chordal_assembly_is_blocks_then_assembly(rng):
    """One pass (blocks straight into H) against the two calls it fuses: the same bits, gauge vertices and
    reversed edges included; and against the numpy path's operators to rounding."""
    m = 120
    R, t, i, j, pattern, information = graph_with_gauges_and_reversed_edges(rng, 30, m)
    e = rng.normal(size=(m, 12))
    fused = kernels.chordal_normal_assemble(R, t, i, j, e, information, pattern.block_indices, pattern.nnz_lower,
                                            pattern.dim)
    blocks = kernels.chordal_normal_blocks(R, t, i, j, e, information)
    two_calls = pattern.assemble_symmetric_pair(*blocks)
    for a, b in zip(fused, two_calls):
        np.testing.assert_array_equal(a, b)
    numpy_blocks = kernels.chordal_normal_blocks(R, t, i, j, e, information, use_compiled=False)
    operators = (pattern._pair_operator @ numpy_blocks[0].reshape(-1),
                 pattern._pair_gradient_operator @ numpy_blocks[1].reshape(-1))
    for a, b in zip(fused, operators):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())


def test_the_kernels_stay_serial_while_the_load_leaves_no_second_core(monkeypatch):
    from pgo_chordal.core.linear_solver import mkl_runtime, set_mkl_threads

    mkl = mkl_runtime()
    assert mkl is not None and kernels.share_openmp_runtime(mkl)
    before = mkl.MKL_Get_Max_Threads()
    set_mkl_threads(2)
    try:
        for chosen, expected in ((1, 0), (2, 1), (None, 1)):  # None: adaptive threads off, MKL's setting decides
            monkeypatch.setattr(kernels.threads, "threads_now", lambda cap, chosen=chosen: chosen)
            assert kernels._parallel(kernels.PARALLEL_FROM_EDGES) == expected
        set_mkl_threads(1)
        assert kernels._parallel(kernels.PARALLEL_FROM_EDGES) == 0
    finally:
        set_mkl_threads(before)


@pytest.mark.parametrize("m", [120, 121])
def test_two_threads_give_the_serial_bits(rng, monkeypatch, m):
    """Both evaluations, the chordal assembly, the standard blocks and the assembly of blocks on MKL's OpenMP runtime
    (two halves of the edges; the diagonal blocks on one thread and the off-diagonal ones on the other) against
    the same calls run serially: the same bits, an odd edge count, gauge vertices and reversed edges included."""
    from pgo_chordal.core.linear_solver import mkl_runtime, set_mkl_threads

    mkl = mkl_runtime()
    assert mkl is not None and kernels.share_openmp_runtime(mkl)
    R, t, i, j, pattern, information = graph_with_gauges_and_reversed_edges(rng, 30, m)
    A6 = rng.normal(size=(m, 6, 6))
    information_6d = A6 @ np.swapaxes(A6, 1, 2) + np.eye(6)
    ZR, Zt = random_poses(rng, m)
    e = rng.normal(size=(m, 12))

    RA, tA = kernels.relative_poses(R, t, i, j)
    e6, RE, q = standard_error.relative_residuals(RA, tA, np.swapaxes(ZR, 1, 2), Zt)

    def run():
        assembled = kernels.chordal_normal_assemble(R, t, i, j, e, information, pattern.block_indices,
                                                    pattern.nnz_lower, pattern.dim)
        evaluated = kernels.chordal_evaluate(R, t, i, j, se3.flatten(ZR, Zt), information, ZR, Zt, information_6d)
        standard_blocks = kernels.standard_normal_blocks(tA, RE, q, ZR, information_6d, e6)
        standard_evaluated = kernels.standard_evaluate(R, t, i, j, ZR, Zt, information_6d)
        return (*assembled, *evaluated, *standard_blocks, *pattern.assemble(*standard_blocks), *standard_evaluated)

    before = mkl.MKL_Get_Max_Threads()
    set_mkl_threads(2)
    try:
        monkeypatch.setattr(kernels, "PARALLEL_FROM_EDGES", 1)
        monkeypatch.setattr(kernels.threads, "threads_now", lambda cap: 2)  # a free second core, whatever the load
        assert kernels._parallel(m) == 1
        parallel = run()
        monkeypatch.setattr(kernels, "PARALLEL_FROM_EDGES", 10**9)
        assert kernels._parallel(m) == 0
        serial = run()
    finally:
        set_mkl_threads(before)
    for a, b in zip(parallel, serial):
        np.testing.assert_array_equal(a, b)
    reference = kernels.chordal_evaluate(R, t, i, j, se3.flatten(ZR, Zt), information, ZR, Zt, information_6d,
                                         use_compiled=False)
    assert parallel[5] == pytest.approx(reference[3], rel=1e-13)
    assert parallel[6] == pytest.approx(reference[4], rel=1e-13)


def test_standard_normal_blocks_match_the_numpy_jacobian_products(rng):
    from pgo_chordal.core.standard_error import relative_residuals as standard_residuals

    ZR, Zt = random_poses(rng, 300)
    RA, tA = random_poses(rng, 300)  # both quaternion branches
    A = rng.normal(size=(300, 6, 6))
    information = A @ np.swapaxes(A, 1, 2) + np.eye(6)
    e, RE, q = standard_residuals(RA, tA, np.swapaxes(ZR, 1, 2), Zt)
    ours = kernels.standard_normal_blocks(tA, RE, q, ZR, information, e)
    reference = kernels.standard_normal_blocks(tA, RE, q, ZR, information, e, use_compiled=False)
    for a, b in zip(ours, reference):
        assert relative_max(a, b) < 1e-13


def test_wrong_shapes_and_indices_raise_instead_of_reading_past_the_arrays(rng):
    R, t = random_poses(rng, 10)
    i, j = random_edges(rng, 10, 20)
    with pytest.raises(ValueError, match="outside"):
        kernels.relative_poses(R, t, i, np.where(j == j[0], 10, j))
    with pytest.raises(ValueError, match="information has shape"):
        kernels.chordal_normal_blocks(R, t, i, j, np.zeros((20, 12)), np.zeros((19, 12, 12)))
    with pytest.raises(ValueError, match="dx has shape"):
        kernels.chordal_retract(R, t, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="H_ij has shape"):
        edges, blocks = np.zeros(3, dtype=np.int64), np.zeros((3, 6, 6))
        kernels.assemble_blocks(edges, edges, edges, edges, np.zeros((1, 6)), np.zeros((1, 6)), blocks, blocks,
                                blocks[:2], np.zeros((3, 6)), np.zeros((3, 6)), np.ones(5), np.zeros(36), np.zeros(6))


@pytest.mark.parametrize("factor", [0.2, 1e-3])
@pytest.mark.parametrize("shared", [False, True], ids=["per-edge", "per-distinct"])
def test_project_information_is_the_numpy_projection_under_the_relative_floor(rng, factor, shared):
    from pgo_chordal.core.information import RelativeEpsilon

    A = rng.normal(size=(30, 6, 6)) * rng.uniform(0.01, 0.5, size=(30, 1, 1))
    distinct = np.linalg.inv(A @ np.swapaxes(A, 1, 2) / 6 + 1e-4 * np.eye(6))
    index = rng.integers(0, 30, size=200) if shared else rng.permutation(30)
    R = se3.exp_so3(rng.normal(size=(index.size, 3)))
    got = kernels.project_information(distinct, index, R, RelativeEpsilon(factor))
    expected = kernels.project_information(distinct, index, R, RelativeEpsilon(factor), use_compiled=False)
    assert relative_max(got, expected) < 1e-9
