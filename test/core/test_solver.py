"""Solver: GN/LM over both error functions, against g2o, finite differences and the datasets' references.

Organised by property:
* the assembled gradient and Hessian are those of the optimised chi2 (finite differences, dense J^T Omega J);
* standard GN reaches g2o's reference chi2 and our chi2 at our optimum equals g2o's own evaluation;
* chordal GN never ends fatal and reaches the chordal optimum from the chordal initialisation;
* numerical failures are a ``fatal`` status, never an exception;
* both linear-solver backends give the same iterates.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from conftest import dataset_path
from g2o_reference import g2o_chi2

from pgo_chordal.core import chordal_error, se3, standard_error
from pgo_chordal.core import solver as solver_module
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.initialization import (
    chordal_initialization,
    odometry_initialization,
    spanning_tree_initialization,
)
from pgo_chordal.core.linear_solver import available_backends
from pgo_chordal.core.normal_equations import NormalEquationsPattern
from pgo_chordal.core.solver import Optimizer, SolverOptions, _Problem, optimize
from pgo_chordal.io.g2o import read_g2o

# g2o GN, 30 iterations, from the file's state (the reference chi2 published with the public benchmarks)
REFERENCE_GN_CHI2 = {
    "tinyGrid3D": 6.727881e00,
    "smallGrid3D": 4.581538e02,
    "parking-garage": 1.238684e00,
    "sphere2500": 7.271492e02,
}
FOUR = list(REFERENCE_GN_CHI2)
INITS = {"odometry": odometry_initialization, "spanning-tree": spanning_tree_initialization,
         "chordal": chordal_initialization}


@cache
def load(name: str) -> PoseGraph:
    return read_g2o(dataset_path(name))


@cache
def standard_optimum(name: str):
    return optimize(load(name), SolverOptions(error="standard", max_iterations=30))


def random_graph(rng, n=12, extra=10, noise=0.05) -> PoseGraph:
    R = se3.exp_so3(rng.normal(size=(n, 3)))
    t = rng.normal(size=(n, 3)) * 3
    g = PoseGraph()
    for k in range(n):
        g.add_vertex(k, R[k], t[k])
    pairs = [(k, k + 1) for k in range(n - 1)]
    pairs += [tuple(rng.choice(n, 2, replace=False)) for _ in range(extra)]
    for i, j in pairs:
        ZR, Zt = se3.relative(R[i], t[i], R[j], t[j])
        ZR = ZR @ se3.exp_so3(rng.normal(size=3) * noise)
        A = rng.normal(size=(6, 6))
        g.add_edge(i, j, ZR, Zt + rng.normal(size=3) * noise, A @ A.T + 6 * np.eye(6), kind=1)
    # start away from the truth
    g.set_poses(R @ se3.exp_so3(rng.normal(size=(n, 3)) * 0.2), t + rng.normal(size=(n, 3)) * 0.3)
    return g


def half_chi2_derivative(problem, g: PoseGraph, pattern: NormalEquationsPattern, h: float = 1e-6) -> np.ndarray:
    """1/2 d error_chi2 / d dx by central differences through the problem's own retraction."""
    numeric = np.zeros(pattern.dim)
    for k in range(pattern.dim):
        dx = np.zeros(pattern.dim)
        dx[k] = h
        plus = problem.error_chi2(*problem.retract(g.rotations, g.translations, pattern.expand_step(dx)))
        minus = problem.error_chi2(*problem.retract(g.rotations, g.translations, pattern.expand_step(-dx)))
        numeric[k] = (plus - minus) / (4 * h)
    return numeric


# ------------------------------------------------------------------ linear system
@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_gradient_is_half_the_chi2_derivative(error, rng):
    """b = J^T Omega e is 1/2 d chi2 / d dx through the error's own retraction (central differences)."""
    g = random_graph(rng)
    opt = Optimizer(SolverOptions(error=error))
    info = opt.information_12d(g) if error == "chordal" else g.information
    problem = _Problem(error, g, info)
    pattern = NormalEquationsPattern(g.num_vertices, g.edge_i, g.edge_j, g.gauge_indices())
    (_, gradient), _ = problem.linear_system(g.rotations, g.translations, pattern)
    numeric = half_chi2_derivative(problem, g, pattern)
    np.testing.assert_allclose(gradient, numeric, rtol=1e-5, atol=1e-5 * np.abs(numeric).max())


@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_hessian_equals_dense_jacobian_product(error, rng):
    """The scattered CSC lower triangle equals a dense J^T Omega J built edge by edge."""
    g = random_graph(rng, n=8, extra=6)
    g.set_fixed(3)
    opt = Optimizer(SolverOptions(error=error))
    info = opt.information_12d(g) if error == "chordal" else g.information
    problem = _Problem(error, g, info)
    pattern = NormalEquationsPattern(g.num_vertices, g.edge_i, g.edge_j, g.gauge_indices())
    (values, _), _ = problem.linear_system(g.rotations, g.translations, pattern)
    module = chordal_error if error == "chordal" else standard_error
    i, j = g.edge_i, g.edge_j
    _, Ji, Jj = module.linearize(g.rotations[i], g.translations[i], g.rotations[j], g.translations[j],
                                 g.measurement_rotations, g.measurement_translations)
    dense_J = np.zeros((g.num_edges * module.DIM, 6 * g.num_vertices))
    dense_O = np.zeros((g.num_edges * module.DIM,) * 2)
    d = module.DIM
    for k in range(g.num_edges):
        dense_J[k * d:(k + 1) * d, 6 * i[k]:6 * i[k] + 6] = Ji[k]
        dense_J[k * d:(k + 1) * d, 6 * j[k]:6 * j[k] + 6] = Jj[k]
        dense_O[k * d:(k + 1) * d, k * d:(k + 1) * d] = info[k]
    H = dense_J.T @ dense_O @ dense_J
    free = np.concatenate([np.arange(6 * v, 6 * v + 6) for v in pattern.free_vertices])
    expected = np.tril(H[np.ix_(free, free)])
    got = np.zeros_like(expected)
    got[pattern.rows, pattern.cols] = values
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10 * np.abs(expected).max())


@pytest.mark.parametrize("error", ["chordal", "standard"])
def test_a_diagonal_only_pattern_assembles_the_diagonal_blocks_and_gradient_of_the_full_one(error, rng):
    g = random_graph(rng, n=8, extra=6)
    g.set_fixed(3)
    opt = Optimizer(SolverOptions(error=error))
    problem = _Problem(error, g, opt.information_12d(g) if error == "chordal" else g.information)
    full = NormalEquationsPattern(g.num_vertices, g.edge_i, g.edge_j, g.gauge_indices())
    diagonal = NormalEquationsPattern(g.num_vertices, g.edge_i, g.edge_j, g.gauge_indices(), diagonal_only=True)
    (values, gradient), _ = problem.linear_system(g.rotations, g.translations, full)
    (diagonal_values, diagonal_gradient), _ = problem.linear_system(g.rotations, g.translations, diagonal)
    H = np.zeros((full.dim, full.dim))
    H[full.rows, full.cols] = values
    block_diagonal = np.kron(np.eye(full.num_free), np.ones((6, 6))) * H
    got = np.zeros_like(H)
    got[diagonal.rows, diagonal.cols] = diagonal_values
    assert diagonal.nnz_lower == 21 * full.num_free
    np.testing.assert_array_equal(got, block_diagonal)
    np.testing.assert_array_equal(diagonal_gradient, gradient)
    np.testing.assert_array_equal(diagonal_values[diagonal.diagonal_positions], values[full.diagonal_positions])


@pytest.mark.parametrize("seed", range(6))
def test_pattern_is_the_canonical_lower_csc_of_the_block_structure(seed):
    """The block-by-block CSC layout is what a sort of the scalar entries gives: canonical lower CSC
    (rows strictly increasing in each column) of exactly the lower triangle of H's block pattern,
    with parallel and reversed edges sharing one block and gauge vertices left out."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 25))
    edge_i = rng.integers(0, n, 60)
    edge_j = (edge_i + rng.integers(1, n, 60)) % n
    edge_i, edge_j = np.concatenate([edge_i, edge_j[:5]]), np.concatenate([edge_j, edge_i[:5]])  # reversed copies
    gauge = rng.choice(n, size=int(rng.integers(0, 3)), replace=False)
    pattern = NormalEquationsPattern(n, edge_i, edge_j, gauge)
    free_index = np.full(n, -1)
    free_index[pattern.free_vertices] = np.arange(pattern.num_free)
    blocks = np.eye(pattern.num_free, dtype=bool)
    a, b = free_index[edge_i], free_index[edge_j]
    both = (a >= 0) & (b >= 0)
    blocks[a[both], b[both]] = blocks[b[both], a[both]] = True
    expected = np.tril(np.kron(blocks, np.ones((6, 6), dtype=bool)))
    got = np.zeros_like(expected)
    got[pattern.rows, pattern.cols] = True
    assert pattern.rows.size == expected.sum()
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(pattern.cols, np.repeat(np.arange(pattern.dim), np.diff(pattern.indptr)))
    in_column = np.diff(pattern.rows)[np.diff(pattern.cols) == 0]
    assert (in_column > 0).all()
    np.testing.assert_array_equal(pattern.rows[pattern.diagonal_positions], np.arange(pattern.dim))
    np.testing.assert_array_equal(pattern.cols[pattern.diagonal_positions], np.arange(pattern.dim))


# ---------------------------------------------------------------- standard vs g2o
@pytest.mark.parametrize("name", FOUR)
def test_standard_gn_reaches_g2o_reference(name):
    result = standard_optimum(name)
    assert result.status != "fatal"
    assert result.final_chi2 == pytest.approx(REFERENCE_GN_CHI2[name], rel=1e-3)


@pytest.mark.parametrize("name", [*FOUR, "torus3D"])
def test_standard_chi2_at_our_optimum_equals_g2o(name):
    graph = load(name)
    result = standard_optimum(name) if name in FOUR else optimize(graph, error="standard", max_iterations=10)
    ours = result.final_chi2
    theirs = g2o_chi2(graph, result.rotations, result.translations)
    assert ours == pytest.approx(theirs, rel=1e-9)
    assert result.initial_chi2 == pytest.approx(g2o_chi2(graph), rel=1e-9)


def test_lm_matches_gn_optimum_and_decreases_monotonically():
    graph = load("smallGrid3D")
    lm = optimize(graph, error="standard", algorithm="lm", max_iterations=30)
    assert lm.final_chi2 == pytest.approx(4.581538e02, rel=1e-3)
    chi2 = [lm.initial_chi2] + [it.chi2 for it in lm.iterations]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(chi2, chi2[1:]))


# ---------------------------------------------------------------- chordal
@cache
def chordal_optimum(name: str):
    """Chordal GN started from the standard optimum: the reference chordal minimum."""
    std = standard_optimum(name)
    return Optimizer(SolverOptions(error="chordal", max_iterations=100)).optimize(load(name), std.rotations,
                                                                                   std.translations)


@pytest.mark.parametrize("name", FOUR)
@pytest.mark.parametrize("init", list(INITS))
def test_chordal_gn_never_fatal_and_reaches_chordal_optimum(name, init):
    graph = load(name)
    R, t = INITS[init](graph)
    result = Optimizer(SolverOptions(error="chordal", max_iterations=100)).optimize(graph, R, t)
    assert result.status != "fatal", result.message
    reference = chordal_optimum(name)
    if init == "chordal":
        assert result.final_chi2 == pytest.approx(reference.final_chi2, rel=1e-2)
    # the chordal minimum scored with the standard chi2 lies above the standard one (docs/design.md §3.4)
    assert reference.final_chi2 > standard_optimum(name).final_chi2


def test_chordal_then_standard_reaches_standard_optimum():
    graph = load("sphere2500")
    R, t = chordal_initialization(graph)
    result = Optimizer(SolverOptions(error="chordal-then-standard", max_iterations=10,
                                     finish_iterations=5)).optimize(graph, R, t)
    assert result.final_chi2 == pytest.approx(REFERENCE_GN_CHI2["sphere2500"], rel=1e-3)
    assert [it.error for it in result.iterations][-1] == "standard"


def test_chordal_phase_stops_when_its_step_model_was_right():
    """sphere2500 from the chordal initialisation: the first GN step overshoots (model 470, actual 5646), so the
    phase goes on; the second lands within 1% of its model's prediction and ends the phase one iteration before
    the relative-change rule would, and the pipeline still ends at the standard optimum."""
    graph = load("sphere2500")
    R, t = chordal_initialization(graph)
    pipeline = Optimizer(SolverOptions(error="chordal-then-standard")).optimize(graph, R, t)
    chordal_phase = [it for it in pipeline.iterations if it.error == "chordal"]
    change_rule_only = Optimizer(SolverOptions(error="chordal", relative_chi2_tolerance=1e-2)).optimize(graph, R, t)
    assert len(chordal_phase) == 2 and change_rule_only.num_iterations == 3
    # the same first iterations: the phase is the chordal run cut short
    np.testing.assert_allclose([it.error_chi2 for it in chordal_phase],
                               [it.error_chi2 for it in change_rule_only.iterations[:2]], rtol=1e-12)
    standard_only = Optimizer(SolverOptions(error="standard")).optimize(graph, R, t)
    assert pipeline.final_chi2 == pytest.approx(standard_only.final_chi2, rel=1e-7)


# ---------------------------------------------------------------- failures are a status
@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_non_finite_measurement_is_fatal_not_an_exception(error, rng):
    g = random_graph(rng)
    g.measurement_translations[3, 0] = np.nan
    result = optimize(g, error=error)
    assert result.status == "fatal"
    assert "finite" in result.message
    np.testing.assert_array_equal(result.rotations, g.rotations)
    np.testing.assert_array_equal(result.suspect_edges, [3])  # the edge to blame is named
    assert "edges 3 not finite" in result.message


@pytest.mark.parametrize("error", ["standard", "chordal", "chordal-then-standard"])
def test_a_fatal_run_names_the_edge_whose_chi2_overflows(error, rng):
    """Finite but absurd input (information 1e300 on a measurement 1e5 m off) overflows one edge's chi2: the
    run is fatal and names that edge only, so a caller can disable it and run again."""
    g = random_graph(rng)
    g.information[5] = 1e300 * np.eye(6)
    g.measurement_translations[5] += 1e5
    result = optimize(g, error=error, epsilon=1e-6)
    assert result.status == "fatal" and "not finite" in result.message
    np.testing.assert_array_equal(result.suspect_edges, [5])
    assert result.to_dict()["suspect_edges"] == [5]
    g.set_edge_weight(np.array([5]), 0.0)
    assert optimize(g, error=error, epsilon=1e-6).status != "fatal"


@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_unconstrained_vertex_is_fatal(error, rng):
    g = random_graph(rng)
    g.add_vertex(99, np.eye(3), np.zeros(3))  # no edge: its block of H is zero
    result = optimize(g, error=error)
    assert result.status == "fatal"
    assert "positive definite" in result.message


# ---------------------------------------------------------------- backends, caching
@pytest.mark.parametrize("backend", ["pardiso", "cholmod", "dense"])
@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_backends_agree(error, backend):
    assert backend in available_backends()  # mkl and cvxopt are runtime dependencies
    graph = load("smallGrid3D")
    a = optimize(graph, error=error, max_iterations=8, linear_solver=backend)
    b = optimize(graph, error=error, max_iterations=8, linear_solver="splu")
    assert a.backend == backend and b.backend == "splu"
    np.testing.assert_allclose([it.chi2 for it in a.iterations], [it.chi2 for it in b.iterations], rtol=1e-9)
    np.testing.assert_allclose(a.translations, b.translations, rtol=0, atol=1e-9)


def test_pattern_is_reused_while_topology_is_unchanged(rng, monkeypatch):
    monkeypatch.setattr(solver_module, "DENSE_UP_TO", 0)  # the general path's pattern (the dense path has none)
    g = random_graph(rng)
    opt = Optimizer(SolverOptions(error="chordal", max_iterations=3))
    opt.optimize(g)
    pattern, solver = opt._pattern, opt._linear_solver
    opt.optimize(g)
    assert opt._pattern is pattern and opt._linear_solver is solver
    g.add_vertex(100, np.eye(3), np.zeros(3))
    g.add_edge(0, 100, np.eye(3), np.ones(3), np.eye(6))
    opt.optimize(g)
    assert opt._pattern is not pattern
    assert opt.information_12d(g).shape == (g.num_edges, 12, 12)


# ---------------------------------------------------------------- interrupt
class InterruptAt:
    """An ``interrupt`` callable true from its ``at``-th question on (1-based); counts the questions."""

    def __init__(self, at: int | None) -> None:
        self.at, self.asked = at, 0

    def __call__(self) -> bool:
        self.asked += 1
        return self.at is not None and self.asked >= self.at


@pytest.mark.parametrize("backend", ["pardiso", "cholmod", "splu", "dense"])
@pytest.mark.parametrize("error", ["standard", "chordal", "chordal-then-standard"])
def test_an_interrupted_run_ends_at_its_last_completed_iteration(error, backend, rng, monkeypatch):
    """Asked before each iteration's linear system, analysis, numeric factorisation and step (four a GN iteration):
    true at question ``q`` ends the run with the estimate of the iterations completed before it, which a run with
    that many iterations gives; never true, the run is the one without an interrupt."""
    monkeypatch.setattr(solver_module, "DENSE_UP_TO", 0)  # a run with an interrupt takes the general path at any size
    g = random_graph(rng)
    options = SolverOptions(error=error, max_iterations=4, finish_iterations=2, relative_chi2_tolerance=0,
                            linear_solver=backend)
    plain = Optimizer(options).optimize(g)
    never = InterruptAt(None)
    unasked = Optimizer(options).optimize(g, interrupt=never)
    assert [it.chi2 for it in unasked.iterations] == [it.chi2 for it in plain.iterations]
    assert unasked.status == plain.status and never.asked == 4 * plain.num_iterations
    for at in range(1, never.asked + 1):
        interrupt = InterruptAt(at)
        result = Optimizer(options).optimize(g, interrupt=interrupt)
        assert result.status == "interrupted" and interrupt.asked == at, result.message
        completed = (at - 1) // 4
        assert result.num_iterations == completed
        assert [it.chi2 for it in result.iterations] == [it.chi2 for it in plain.iterations[:completed]]
        # the run that stops there by itself: that many iterations (split between the phases as they were)
        chordal_phase = sum(it.error == "chordal" for it in plain.iterations) if error == "chordal-then-standard" else 0
        truncated = (replace(options, max_iterations=completed) if error != "chordal-then-standard" else
                     replace(options, max_iterations=min(completed, chordal_phase),
                             finish_iterations=max(completed - chordal_phase, 0)))
        reference = Optimizer(truncated).optimize(g)
        np.testing.assert_array_equal(result.rotations, reference.rotations)
        np.testing.assert_array_equal(result.translations, reference.translations)


# ---------------------------------------------------------------- CLI
def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "pgo_chordal.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_cli_json_summary(tmp_path):
    out = tmp_path / "out.g2o"
    proc = run_cli("optimize", str(dataset_path("smallGrid3D")), "--error", "standard", "--json", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["status"] in ("converged", "max_iterations")
    assert summary["final_chi2"] == pytest.approx(4.581538e02, rel=1e-3)
    assert len(summary["seconds_per_iteration"]) == summary["iterations"]
    assert g2o_chi2(read_g2o(out)) == pytest.approx(summary["final_chi2"], rel=1e-9)


def test_cli_table(tmp_path):
    proc = run_cli("optimize", str(dataset_path("tinyGrid3D")), "--error", "chordal", "--iterations", "5")
    assert proc.returncode == 0, proc.stderr
    rows = [line for line in proc.stdout.splitlines() if not line.startswith("#") and line.strip()]
    assert rows[0].split()[:2] == ["iteration", "chi2"]
    assert 1 <= len(rows) - 1 <= 5


@pytest.mark.parametrize("corruption", ["truncate", "nan", "garbage"])
def test_cli_bad_input_names_file_and_line(tmp_path, corruption):
    lines = dataset_path("smallGrid3D").read_text().splitlines()
    bad = tmp_path / "bad.g2o"
    if corruption == "truncate":
        text = "\n".join(lines[:300]) + "\n" + lines[300][: len(lines[300]) // 2]
        line_no = 301
    elif corruption == "nan":
        fields = lines[200].split()
        fields[4] = "nan"
        lines[200] = " ".join(fields)
        text, line_no = "\n".join(lines), 201
    else:
        lines[150] = lines[150].split()[0] + " 1 2 three 4"
        text, line_no = "\n".join(lines), 151
    bad.write_text(text)
    proc = run_cli("optimize", str(bad))
    assert proc.returncode != 0
    message = proc.stderr.strip().splitlines()
    assert len(message) == 1
    assert f"{bad}:{line_no}:" in message[0]
