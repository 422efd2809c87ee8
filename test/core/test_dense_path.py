"""The dense small-graph path against the general one.

A graph of at most ``linear_solver.DENSE_UP_TO`` unknowns runs each Gauss-Newton iteration
(:class:`pgo_chordal.core.accel.DenseProblem`) and its chordal initialisation
(:func:`pgo_chordal.core.accel.dense_chordal_initialization`) as one compiled call; with ``DENSE_UP_TO``
patched to 0 the same runs take the general path (the sparse pattern, the per-edge kernels, LAPACK's
Cholesky). Both must give the same iterates, statuses and messages, and the dense path must hand over to
the general one where its kernels do not apply.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_solver import random_graph

from pgo_chordal.core import accel, initialization, se3, solver
from pgo_chordal.core.errors import GraphError
from pgo_chordal.core.initialization import chordal_initialization
from pgo_chordal.core.solver import Optimizer, SolverOptions


def dense_initialisations(monkeypatch) -> list[int]:
    """The codes :func:`accel.dense_chordal_initialization` returns from here on (0: it did the work)."""
    codes, initialise = [], accel.dense_chordal_initialization

    def recorded(*args):
        done = initialise(*args)
        codes.append(done[0])
        return done

    monkeypatch.setattr(accel, "dense_chordal_initialization", recorded)
    return codes


def general_path(monkeypatch) -> None:
    monkeypatch.setattr(solver, "DENSE_UP_TO", 0)
    monkeypatch.setattr(initialization, "DENSE_UP_TO", 0)


def both_initialisations(graph, monkeypatch):
    """The chordal initialisation of ``graph`` by the dense path (asserted to be the one that ran), then by the
    general path (switched to for the rest of the test)."""
    codes = dense_initialisations(monkeypatch)
    dense = chordal_initialization(graph)
    assert codes == [0]
    general_path(monkeypatch)
    return dense, chordal_initialization(graph)


def run(graph, options, R=None, t=None):
    """``(result, optimizer, records handed to the callback)``."""
    optimizer, records = Optimizer(options), []
    return optimizer.optimize(graph, R, t, callback=records.append), optimizer, records


def assert_same_run(dense, general) -> None:
    assert (dense.status, dense.message, dense.backend) == (general.status, general.message, general.backend)
    assert [it.error for it in dense.iterations] == [it.error for it in general.iterations]
    np.testing.assert_allclose([it.chi2 for it in dense.iterations], [it.chi2 for it in general.iterations],
                               rtol=1e-9)
    np.testing.assert_allclose([it.error_chi2 for it in dense.iterations],
                               [it.error_chi2 for it in general.iterations], rtol=1e-9)
    np.testing.assert_allclose([it.step_norm for it in dense.iterations],
                               [it.step_norm for it in general.iterations], rtol=1e-6)
    np.testing.assert_allclose(dense.initial_chi2, general.initial_chi2, rtol=1e-12)
    np.testing.assert_allclose(dense.rotations, general.rotations, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dense.translations, general.translations, rtol=0, atol=1e-9)


def test_the_compiled_kernels_are_built():
    assert accel.ACTIVE == "compiled"  # CI builds them: every test below runs the dense path


@pytest.mark.parametrize("options", [
    SolverOptions(),
    SolverOptions(error="chordal", max_iterations=12),
    SolverOptions(error="standard", max_iterations=12),
    SolverOptions(error="standard", max_iterations=12, g2o_compatible=True),
    SolverOptions(error="chordal", epsilon=1e-6, max_iterations=5, relative_chi2_tolerance=0.0),
], ids=["default", "chordal", "standard", "standard-g2o", "chordal-abs-eps"])
def test_a_small_graphs_run_is_the_general_paths(options, rng, monkeypatch):
    g = random_graph(rng)
    dense, optimizer, records = run(g, options)
    assert optimizer._dense is not None and dense.num_iterations > 1
    assert records == dense.iterations
    general_path(monkeypatch)
    general, optimizer, _ = run(g, options)
    assert optimizer._dense is None
    assert_same_run(dense, general)


@pytest.mark.parametrize("fixed", [(), (0, 5), (3, 4, 9)])
def test_the_dense_chordal_initialisation_is_the_sparse_one(fixed, rng, monkeypatch):
    g = random_graph(rng, n=14, extra=12, noise=0.1)
    for v in fixed:
        g.set_fixed(v)  # held vertices: their terms move to the right-hand side
    dense, general = both_initialisations(g, monkeypatch)
    np.testing.assert_allclose(dense[0], general[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(dense[1], general[1], rtol=0, atol=1e-10)
    held = g.gauge_indices()
    np.testing.assert_array_equal(dense[0][held], g.rotations[held])


def test_a_vertex_no_edge_joins_to_the_gauge_keeps_its_pose(rng, monkeypatch):
    g = random_graph(rng)
    g.add_vertex(50, np.eye(3), np.ones(3))
    g.add_vertex(51, np.eye(3), np.zeros(3))
    g.add_edge(50, 51, np.eye(3), np.ones(3), np.eye(6))
    dense, general = both_initialisations(g, monkeypatch)
    np.testing.assert_allclose(dense[1], general[1], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(dense[1][-2:], g.translations[-2:])


def test_a_singular_rotation_system_raises_as_the_sparse_path_does(rng, monkeypatch):
    g = random_graph(rng)
    g.add_vertex(60, np.eye(3), np.zeros(3))
    g.add_edge(0, 60, np.eye(3), np.ones(3), np.zeros((6, 6)))  # held by an edge without information only
    with pytest.raises(GraphError) as dense:
        chordal_initialization(g)
    general_path(monkeypatch)
    with pytest.raises(GraphError) as general:
        chordal_initialization(g)
    assert str(dense.value) == str(general.value) and "rotation system is singular" in str(dense.value)


def test_a_singular_system_is_fatal_with_the_general_paths_message(rng, monkeypatch):
    g = random_graph(rng)
    g.add_vertex(99, np.eye(3), np.zeros(3))  # no edge: its block of H is zero
    dense, optimizer, _ = run(g, SolverOptions(error="standard"))
    assert optimizer._dense is not None
    general_path(monkeypatch)
    general, _, _ = run(g, SolverOptions(error="standard"))
    assert dense.status == general.status == "fatal"
    assert dense.message == general.message and "leading minor" in dense.message


def test_an_error_rotation_past_120_degrees_goes_on_along_the_general_path(rng, monkeypatch):
    """The dense kernels leave edges whose error rotation is 120 degrees or more to the general quaternion
    routine: from a start with such edges the run is the general path's, iteration for iteration."""
    g = random_graph(rng)
    R, t = g.rotations.copy(), g.translations.copy()
    R[4] = R[4] @ se3.exp_so3(np.array([0.0, 0.0, 2.8]))
    options = SolverOptions(error="standard", max_iterations=20)
    dense, optimizer, records = run(g, options, R, t)
    assert optimizer._dense is not None and records == dense.iterations
    general_path(monkeypatch)
    general, _, _ = run(g, options, R, t)
    assert_same_run(dense, general)


def test_a_robust_kernel_or_lm_run_takes_the_general_path(rng):
    g = random_graph(rng)
    for options in (SolverOptions(robust_kernel="huber"), SolverOptions(algorithm="lm"),
                    SolverOptions(damped_fallback=True)):
        optimizer = Optimizer(options)
        optimizer.optimize(g)
        assert optimizer._dense is None


@pytest.mark.parametrize(("error", "seed", "spread"), [("standard", 274, 0.3), ("chordal", 186, 0.5)])
def test_a_step_into_an_edge_the_dense_kernels_leave_hands_the_run_over(error, seed, spread, monkeypatch):
    """From a far start a step can take an edge's error rotation to 120 degrees or more, or give a rotation
    Newton's iteration does not make orthonormal: the iteration is redone on the general path, from the last
    dense estimate, and the run is the general path's throughout."""
    rng = np.random.default_rng(seed)
    g = random_graph(rng, noise=spread)
    R = g.rotations @ se3.exp_so3(rng.normal(size=(g.num_vertices, 3)) * spread)
    t = g.translations + rng.normal(size=g.translations.shape) * spread * 3
    codes = []
    step = accel.DenseProblem.step

    def recorded_step(self, kind, chi2):
        code, out = step(self, kind, chi2)
        codes.append(code)
        return code, out

    options = SolverOptions(error=error, max_iterations=30)
    with monkeypatch.context() as patched:
        patched.setattr(accel.DenseProblem, "step", recorded_step)
        dense, _, records = run(g, options, R, t)
    assert codes[-1] == accel.DENSE_GENERAL and len(codes) > 1 and not any(codes[:-1])
    assert records == dense.iterations and dense.num_iterations > len(codes) - 1
    general_path(monkeypatch)
    general, _, _ = run(g, options, R, t)
    assert_same_run(dense, general)
