"""Sparse SPD backends (pgo_chordal.core.linear_solver) against dense numpy solves.

Each backend gets the lower triangle of a block-sparse SPD matrix in CSC order, is
refactorised with new values on the same pattern, and must refuse a matrix that is not
positive definite.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from pgo_chordal.core.linear_solver import DENSE_UP_TO, NotPositiveDefiniteError, available_backends, make_solver

BACKENDS = available_backends()


def test_every_backend_is_installed():
    # mkl (PARDISO) and cvxopt (CHOLMOD) are runtime dependencies; SuperLU and LAPACK ship with scipy
    assert BACKENDS == ["pardiso", "cholmod", "splu", "dense"]


@pytest.mark.parametrize("n", [1, DENSE_UP_TO, DENSE_UP_TO + 1])
def test_auto_is_dense_for_a_few_poses_else_pardiso_without_importing_cvxopt(n):
    """"auto" is ``dense`` up to DENSE_UP_TO unknowns, else the first installed backend; finding it must not import
    the others (cvxopt: 10 ms a process)."""
    import subprocess
    import sys

    script = ("import sys, numpy as np\n"
              "from pgo_chordal.core.linear_solver import make_solver\n"
              f"n = {n}\n"
              "s = make_solver('auto', n, np.arange(n), np.arange(n + 1))\n"
              "s.factorize(np.full(n, 4.0))\n"
              "print(s.name, 'cvxopt' in sys.modules, float(s.solve(np.full(n, 2.0))[-1]))\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["dense" if n <= DENSE_UP_TO else BACKENDS[0], "False", "0.5"]


def random_spd_pattern(rng, n_blocks=40, block=6, extra_pairs=60):
    """A chain plus random off-diagonal blocks, like a pose graph's normal equations."""
    pairs = {(k + 1, k) for k in range(n_blocks - 1)}
    while len(pairs) < n_blocks - 1 + extra_pairs:
        a, b = sorted(rng.choice(n_blocks, size=2, replace=False))[::-1]
        pairs.add((int(a), int(b)))
    mask = np.kron(np.eye(n_blocks), np.ones((block, block)))
    for a, b in pairs:
        mask[a * block:(a + 1) * block, b * block:(b + 1) * block] = 1
    lower = sp.csc_matrix(np.tril(mask))
    lower.sort_indices()
    return lower.shape[0], lower.indices.astype(np.int64), lower.indptr.astype(np.int64), np.tril(mask) > 0


def spd_values(rng, n, lower_mask):
    """Lower-triangle values of ``B B^T + I`` restricted to the pattern, made diagonally dominant (so SPD)."""
    M = np.where(lower_mask, rng.normal(size=(n, n)), 0.0)
    full = M + np.tril(M, -1).T
    full += np.eye(n) * (np.abs(full).sum(axis=1) + 1.0)
    return full


def csc_lower_values(full, rows, indptr):
    cols = np.repeat(np.arange(indptr.size - 1), np.diff(indptr))
    return full[rows, cols]


@pytest.mark.parametrize("backend", BACKENDS)
def test_solves_match_dense_solve_across_refactorisations(backend, rng):
    n, rows, indptr, mask = random_spd_pattern(rng)
    solver = make_solver(backend, n, rows, indptr)
    assert solver.name == backend
    for _ in range(3):  # same pattern, new values: the symbolic analysis is reused
        full = spd_values(rng, n, mask)
        rhs = rng.normal(size=n)
        solver.factorize(csc_lower_values(full, rows, indptr))
        np.testing.assert_allclose(solver.solve(rhs), np.linalg.solve(full, rhs), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_columns_matches_dense_solve_of_every_column(backend, rng):
    n, rows, indptr, mask = random_spd_pattern(rng)
    solver = make_solver(backend, n, rows, indptr)
    full = spd_values(rng, n, mask)
    rhs = rng.normal(size=(n, 3))
    solver.factorize(csc_lower_values(full, rows, indptr))
    np.testing.assert_allclose(solver.solve_columns(rhs), np.linalg.solve(full, rhs), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("ordering", ["minimum-degree", "metis", "metis-blocks"])
def test_pardiso_solves_with_either_ordering(ordering, rng):
    """The ordering chosen by size ("auto": METIS from METIS_FROM_UNKNOWNS up) changes the work, not the answer."""
    from pgo_chordal.core.linear_solver import PardisoSolver

    n, rows, indptr, mask = random_spd_pattern(rng)
    solver = PardisoSolver(n, rows, indptr, ordering=ordering)
    full = spd_values(rng, n, mask)
    rhs = rng.normal(size=n)
    solver.factorize(csc_lower_values(full, rows, indptr))
    np.testing.assert_allclose(solver.solve(rhs), np.linalg.solve(full, rhs), rtol=1e-10, atol=1e-12)
    assert PardisoSolver(n, rows, indptr).ordering == "minimum-degree"  # n = 240, far below the threshold
    with pytest.raises(ValueError, match="unknown PARDISO ordering 'amd'"):
        PardisoSolver(n, rows, indptr, ordering="amd")


def test_block_nested_dissection_is_a_permutation_of_whole_blocks(rng):
    from pgo_chordal.core.linear_solver import block_nested_dissection

    n, rows, indptr, _mask = random_spd_pattern(rng)
    order = block_nested_dissection(n, rows, indptr)
    assert sorted(order.tolist()) == list(range(n))
    blocks = order.reshape(-1, 6)
    np.testing.assert_array_equal(blocks % 6, np.tile(np.arange(6), (n // 6, 1)))  # each pose's six in order
    np.testing.assert_array_equal(blocks // 6, np.repeat(blocks[:, :1] // 6, 6, axis=1))
    with pytest.raises(ValueError, match="not whole 6x6 blocks"):
        block_nested_dissection(n - 1, rows, indptr)


def test_block_nested_dissection_orders_a_large_pose_graph_with_less_fill():
    """What it is the default for (METIS_FROM_UNKNOWNS up): synthetic-10k's normal equations (59 994 unknowns)
    solved as with PARDISO's own METIS ordering, with fewer nonzeros in the factor (measured 3.44 vs 3.50 M)."""
    from pgo_chordal.bench.graphs import synthetic_graph
    from pgo_chordal.core.linear_solver import METIS_FROM_UNKNOWNS, PardisoSolver
    from pgo_chordal.core.solver import Optimizer, SolverOptions, _Problem

    graph = synthetic_graph(10_000)
    optimizer = Optimizer(SolverOptions())
    pattern, solver = optimizer._pattern_for(graph, optimizer.options.linear_solver)
    assert pattern.dim >= METIS_FROM_UNKNOWNS and solver.ordering == "metis-blocks"  # pymetis is a dependency
    problem = _Problem("chordal", graph, optimizer.information_12d(graph))
    H, gradient = problem.linear_system_at(problem.evaluate(graph.rotations, graph.translations), pattern)
    own = PardisoSolver(pattern.dim, pattern.rows, pattern.indptr, ordering="metis")
    for s in (solver, own):
        s.factorize(H)
    np.testing.assert_allclose(solver.solve(-gradient), own.solve(-gradient), rtol=0,
                               atol=1e-9 * np.abs(own.solve(-gradient)).max())
    assert solver.factor_nonzeros() < own.factor_nonzeros()


@pytest.mark.parametrize("backend", BACKENDS)
def test_indefinite_matrix_is_refused(backend, rng):
    n, rows, indptr, mask = random_spd_pattern(rng)
    solver = make_solver(backend, n, rows, indptr)
    full = spd_values(rng, n, mask)
    solver.factorize(csc_lower_values(full, rows, indptr))
    indefinite = full.copy()
    indefinite[7, 7] = -indefinite[7, 7]  # one negative eigenvalue at least (diagonal dominance flips)
    assert np.linalg.eigvalsh(indefinite).min() < 0
    with pytest.raises(NotPositiveDefiniteError, match="positive definite"):
        solver.factorize(csc_lower_values(indefinite, rows, indptr))
    # the pattern stays usable: a positive definite matrix factorises again
    solver.factorize(csc_lower_values(full, rows, indptr))
    rhs = rng.normal(size=n)
    np.testing.assert_allclose(solver.solve(rhs), np.linalg.solve(full, rhs), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("backend", ["pardiso", "cholmod"])
def test_factor_nonzeros_cover_the_lower_triangle(backend, rng):
    n, rows, indptr, mask = random_spd_pattern(rng)
    solver = make_solver(backend, n, rows, indptr)
    full = spd_values(rng, n, mask)
    solver.factorize(csc_lower_values(full, rows, indptr))
    # L holds at least the pattern of the lower triangle and at most a dense triangle
    assert rows.size <= solver.factor_nonzeros() <= n * (n + 1) // 2


def test_pardiso_counts_a_dense_factorisation_as_n_cubed_over_three(rng):
    """The flop count the bench reports, on a matrix whose Cholesky costs n^3/3 flops whatever the ordering."""
    from pgo_chordal.core.linear_solver import PardisoSolver

    n = 360
    lower = np.tril(np.ones((n, n), dtype=bool))
    full = spd_values(rng, n, lower)
    csc = sp.csc_matrix(np.tril(full))
    csc.sort_indices()
    rows, indptr = csc.indices.astype(np.int64), csc.indptr.astype(np.int64)
    counting = PardisoSolver(n, rows, indptr, count_flops=True)
    counting.factorize(csc.data)
    assert 0.7 * n**3 / 3e6 <= counting.factor_mflop() <= 1.5 * n**3 / 3e6
    plain = PardisoSolver(n, rows, indptr)
    plain.factorize(csc.data)
    assert plain.factor_mflop() is None


def test_unknown_backend_is_named():
    with pytest.raises(ValueError, match="unknown linear solver backend 'umfpack'"):
        make_solver("umfpack", 1, np.zeros(1, dtype=np.int64), np.array([0, 1]))


def test_set_mkl_threads_changes_what_mkl_reports():
    from pgo_chordal.core.linear_solver import mkl_runtime, set_mkl_threads

    library = mkl_runtime()
    before = library.MKL_Get_Max_Threads()
    try:
        assert set_mkl_threads(1) and library.MKL_Get_Max_Threads() == 1
    finally:
        set_mkl_threads(before)
    assert library.MKL_Get_Max_Threads() == before
