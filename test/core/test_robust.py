"""Robust kernels, edge weights and the loop-closure consistency gate.

Organised by property:
* the kernels' robust chi2 is g2o's ``activeRobustChi2`` with the kernel on every edge;
* each weight is the derivative of its cost (finite differences), so the assembled
  gradient is half the derivative of the robust cost, for both error functions;
* one robust Gauss-Newton step is g2o's (Huber, Cauchy with g2o's kernels; DCS against
  g2o's plain step on the information scaled by the paper's factor);
* edge weights: weight 0 is the edge removed, weight w is the information times w, in the
  solver and in the chi2 reports; kernel "none" with weights 1 leaves the solver untouched;
* the gate's decision is the chi2 quantile test on g2o's own edge residuals;
* a simulated garage with 10% wrong loop closures: with kernel + gate the ATE is within 1.5x
  of the graph without them, without robust handling at least 3x worse.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import g2opy
import numpy as np
import pytest
from conftest import dataset_path
from g2o_reference import build_optimizer, edge_errors, g2o_optimize, graph_of, load_optimizer, poses_of
from scipy.stats import chi2 as chi2_distribution
from test_solver import half_chi2_derivative, random_graph

from pgo_chordal.core import chordal_error, robust, se3, standard_error
from pgo_chordal.core.consistency import edge_standard_chi2, normalized_residual_gate, optimize_with_gate
from pgo_chordal.core.errors import GraphError, SolverError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.core.metrics import absolute_trajectory_error, chordal_chi2, standard_chi2
from pgo_chordal.core.normal_equations import NormalEquationsPattern
from pgo_chordal.core.solver import Optimizer, SolverOptions, _Problem
from pgo_chordal.io.g2o import read_g2o
from pgo_chordal.sim.simulator import SimConfig, simulate_graph

G2O_KERNELS = {"huber": g2opy.RobustKernelHuber, "cauchy": g2opy.RobustKernelCauchy, "dcs": g2opy.RobustKernelDCS}
KERNELS = ["huber", "cauchy", "dcs"]


def with_kernel(optimizer: g2opy.SparseOptimizer, kernel: str, delta: float) -> list:
    """Put a fresh g2o kernel on every edge; the returned list keeps the kernels alive."""
    kernels = []
    for edge in optimizer.edges():
        kernels.append(G2O_KERNELS[kernel](delta))
        edge.set_robust_kernel(kernels[-1])
    return kernels


def standard_s(graph: PoseGraph, R, t) -> np.ndarray:
    i, j = graph.edge_i, graph.edge_j
    return standard_error.chi2_per_edge(R[i], t[i], R[j], t[j], graph.measurement_rotations,
                                        graph.measurement_translations, graph.information)


@cache
def small_grid_near_optimum():
    """smallGrid3D at its standard optimum, perturbed: per-edge s from ~1 to ~10 (both sides of the kernels' knees)."""
    graph = read_g2o(dataset_path("smallGrid3D"))
    optimum = Optimizer(SolverOptions(error="standard", max_iterations=30)).optimize(graph)
    rng = np.random.default_rng(0)
    n = graph.num_vertices
    R = optimum.rotations @ se3.exp_so3(rng.normal(size=(n, 3)) * 0.01)
    t = optimum.translations + rng.normal(size=(n, 3)) * 0.05
    return graph, R, t


# ------------------------------------------------------------------ kernels vs g2o
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("delta", [0.5, 3.0])
def test_robust_chi2_equals_g2o_active_robust_chi2(kernel, delta):
    """parking-garage as g2o loads it, a kernel on every edge: our sum equals g2o's activeRobustChi2 to 1e-9.

    For Huber and Cauchy that is the cost the solver minimises; for DCS g2o reports ``w s``
    (g2o_robust_chi2_per_edge), while our cost is the integral of the weight (module docstring).
    """
    optimizer = load_optimizer(dataset_path("parking-garage"))
    graph = graph_of(optimizer)
    _kernels = with_kernel(optimizer, kernel, delta)
    optimizer.initialize_optimization()
    optimizer.compute_active_errors()
    reference = optimizer.active_robust_chi2()
    assert reference < 0.9 * optimizer.active_chi2()  # the kernel is active on this state
    s = standard_s(graph, graph.rotations, graph.translations)
    ours = robust.robust_standard_chi2(graph, graph.rotations, graph.translations, kernel, delta, "all")
    g2o_figure = float(np.sum(robust.g2o_robust_chi2_per_edge(kernel, s, delta)))
    assert g2o_figure == pytest.approx(reference, rel=1e-9)
    if kernel == "dcs":
        assert ours > 1.5 * reference  # w s is not the integral of w = (2 phi / (phi + s))^2
    else:
        assert ours == pytest.approx(reference, rel=1e-9)


@pytest.mark.parametrize("kernel", KERNELS)
def test_weight_is_the_derivative_of_the_cost(kernel):
    """rho'(s) by central differences on a grid across the knee, and rho(0) = 0, rho'(0) = 1, rho increasing."""
    delta = 2.0
    s = np.concatenate([np.geomspace(1e-3, 1e4, 400), [3.0, 4.5, 7.9]])
    s = s[np.abs(s - (delta if kernel == "dcs" else delta * delta)) > 1e-3]  # away from the knee itself
    h = 1e-6 * np.maximum(s, 1.0)
    numeric = (robust.cost(kernel, s + h, delta) - robust.cost(kernel, s - h, delta)) / (2 * h)
    np.testing.assert_allclose(robust.weight(kernel, s, delta), numeric, rtol=1e-6, atol=1e-12)
    assert robust.cost(kernel, np.array([0.0]), delta)[0] == 0.0
    assert robust.weight(kernel, np.array([0.0]), delta)[0] == 1.0
    assert np.all(np.diff(robust.cost(kernel, np.sort(s), delta)) > 0)
    assert np.all(robust.cost(kernel, s, delta) <= s + 1e-12)


def test_kernel_formulas_at_known_points():
    """Values written out by hand from the module docstring's formulas."""
    np.testing.assert_allclose(robust.cost("huber", [1.0, 16.0], 2.0), [1.0, 2 * 2 * 4 - 4])
    np.testing.assert_allclose(robust.weight("huber", [1.0, 16.0], 2.0), [1.0, 0.5])
    np.testing.assert_allclose(robust.cost("cauchy", [4.0], 2.0), [4 * np.log(2.0)])
    np.testing.assert_allclose(robust.weight("cauchy", [4.0], 2.0), [0.5])
    np.testing.assert_allclose(robust.weight("dcs", [1.0, 6.0], 2.0), [1.0, 0.25])
    np.testing.assert_allclose(robust.cost("dcs", [1.0, 6.0, 1e12], 2.0), [1.0, 6 - 16 / 8, 6.0], rtol=1e-9)
    assert robust.DEFAULT_DELTA["dcs"] == pytest.approx(chi2_distribution.ppf(0.95, 6), rel=1e-12)
    assert robust.DEFAULT_DELTA["huber"] == pytest.approx(np.sqrt(chi2_distribution.ppf(0.95, 6)), rel=1e-12)


@pytest.mark.parametrize("error", ["standard", "chordal"])
@pytest.mark.parametrize("kernel", KERNELS)
def test_gradient_is_half_the_robust_cost_derivative(error, kernel, rng):
    """b = sum_k w_k J_k^T Omega_k e_k is 1/2 d(sum rho(s_k)) / d dx (central differences), edge weights included."""
    g = random_graph(rng)
    g.set_edge_weight(3, 0.3)
    info = Optimizer(SolverOptions(error=error)).information_12d(g) if error == "chordal" else g.information
    problem = robust.RobustProblem(_Problem(error, g, info), g, kernel, 3.0, "all")
    s = robust.per_edge_chi2(problem.evaluate(g.rotations, g.translations).e, problem.information)
    assert np.mean(s > 9.0) > 0.3  # many edges beyond the knee
    pattern = NormalEquationsPattern(g.num_vertices, g.edge_i, g.edge_j, g.gauge_indices())
    (_, gradient), _ = problem.linear_system(g.rotations, g.translations, pattern)
    numeric = half_chi2_derivative(problem, g, pattern)
    np.testing.assert_allclose(gradient, numeric, rtol=1e-5, atol=1e-5 * np.abs(numeric).max())


def test_chordal_robust_cost_uses_the_chordal_mahalanobis_norm(rng):
    """error_chi2 of a chordal robust run is sum rho(e^T Omega_bar e) over the 12-D residuals."""
    g = random_graph(rng)
    opt = Optimizer(SolverOptions(error="chordal", max_iterations=0, robust_kernel="cauchy", robust_delta=1.0,
                                  robust_edges="all"))
    result = opt.optimize(g)
    i, j = g.edge_i, g.edge_j
    s = chordal_error.chi2_per_edge(g.rotations[i], g.translations[i], g.rotations[j], g.translations[j],
                                    g.measurement_rotations, g.measurement_translations, opt.information_12d(g))
    assert result.initial_error_chi2 == pytest.approx(float(np.sum(robust.cost("cauchy", s, 1.0))), rel=1e-12)
    assert result.initial_chi2 == pytest.approx(standard_chi2(g), rel=1e-12)


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_one_robust_step_is_g2os(kernel):
    """One GN iteration, a kernel on every edge: g2o's poses and robust chi2 (IRLS, w = rho'(s) = g2o's rho[1])."""
    graph, R0, t0 = small_grid_near_optimum()
    optimizer = build_optimizer(graph, R0, t0)
    _kernels = with_kernel(optimizer, kernel, 1.0)
    history = g2o_optimize(None, 1, "gn", optimizer=optimizer)
    R_g2o, t_g2o = poses_of(optimizer, graph.ids)
    options = SolverOptions(error="standard", max_iterations=1, robust_kernel=kernel, robust_delta=1.0,
                            robust_edges="all")
    ours = Optimizer(options).optimize(graph, R0, t0)
    assert np.abs(ours.translations - t0).max() > 0.1  # a real step
    np.testing.assert_allclose(ours.translations, t_g2o, atol=1e-10)
    np.testing.assert_allclose(ours.rotations, R_g2o, atol=1e-10)
    assert ours.final_error_chi2 == pytest.approx(history[1], rel=1e-9)


def test_one_dcs_step_is_g2os_plain_step_on_paper_scaled_information():
    """DCS (Agarwal et al. 2013): the step g2o takes with every Omega_k scaled by min(1, 2 phi / (phi + chi2_k))^2.

    (g2opy's own RobustKernelDCS linearises with d(w s)/ds instead, negative beyond phi: not the paper's scaling.)
    """
    graph, R0, t0 = small_grid_near_optimum()
    phi = 2.0
    optimizer = build_optimizer(graph, R0, t0)
    optimizer.initialize_optimization()
    optimizer.compute_active_errors()
    for edge in optimizer.edges():
        scale = min(1.0, 2 * phi / (phi + edge.chi2())) ** 2
        edge.set_information(np.ascontiguousarray(scale * edge.information()))
    g2o_optimize(None, 1, "gn", optimizer=optimizer)
    R_g2o, t_g2o = poses_of(optimizer, graph.ids)
    options = SolverOptions(error="standard", max_iterations=1, robust_kernel="dcs", robust_delta=phi,
                            robust_edges="all")
    ours = Optimizer(options).optimize(graph, R0, t0)
    assert np.mean(standard_s(graph, R0, t0) > phi) > 0.3
    np.testing.assert_allclose(ours.translations, t_g2o, atol=1e-10)
    np.testing.assert_allclose(ours.rotations, R_g2o, atol=1e-10)


def test_kernel_on_loop_closures_only_by_default(rng):
    """robust_edges="loop_closures": odometry edges keep s, every other edge gets rho(s)."""
    g = random_graph(rng)  # kind 1 (odometry) everywhere
    kinds_loop = np.arange(g.num_edges) % 3 == 0
    g2 = PoseGraph.from_arrays(g.ids, g.rotations, g.translations, g.fixed, g.ids[g.edge_i], g.ids[g.edge_j],
                               g.measurement_rotations, g.measurement_translations, g.information,
                               np.where(kinds_loop, EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY))
    result = Optimizer(SolverOptions(error="standard", max_iterations=0, robust_kernel="huber",
                                     robust_delta=1.0)).optimize(g2)
    s = standard_s(g2, g2.rotations, g2.translations)
    expected = np.sum(np.where(kinds_loop, robust.cost("huber", s, 1.0), s))
    assert result.initial_error_chi2 == pytest.approx(expected, rel=1e-12)
    assert result.initial_error_chi2 < 0.9 * np.sum(s)


@pytest.mark.parametrize("bad", [dict(robust_kernel="tukey"), dict(robust_edges="odometry"),
                                 dict(robust_kernel="huber", robust_delta=0.0),
                                 dict(robust_kernel="dcs", robust_delta=float("nan"))])
def test_invalid_robust_options_are_a_solver_error(bad):
    with pytest.raises(SolverError, match="robust_"):
        Optimizer(SolverOptions(**bad))


# ------------------------------------------------------------------ edge weights
def graph_without_edge(g: PoseGraph, k: int) -> PoseGraph:
    keep = np.arange(g.num_edges) != k
    return PoseGraph.from_arrays(g.ids, g.rotations, g.translations, g.fixed, g.ids[g.edge_i[keep]],
                                 g.ids[g.edge_j[keep]], g.measurement_rotations[keep],
                                 g.measurement_translations[keep], g.information[keep], g.edge_kinds[keep])


@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_zero_weight_is_the_edge_removed(error, rng):
    """Solver iterates, reported chi2 and metrics chi2 of weight 0 equal those of the graph without the edge."""
    g = random_graph(rng, n=15, extra=12)
    k = 14
    reference_graph = graph_without_edge(g, k)
    g.set_edge_weight(k, 0.0)
    options = SolverOptions(error=error, max_iterations=8)
    opt = Optimizer(options)
    ours, reference = opt.optimize(g), Optimizer(options).optimize(reference_graph)
    np.testing.assert_allclose(ours.translations, reference.translations, atol=1e-9)
    np.testing.assert_allclose(ours.rotations, reference.rotations, atol=1e-9)
    for a, b in [(ours.initial_chi2, reference.initial_chi2), (ours.final_chi2, reference.final_chi2),
                 (ours.final_error_chi2, reference.final_error_chi2)]:
        assert a == pytest.approx(b, rel=1e-9)
    assert standard_chi2(g, ours.rotations, ours.translations) == pytest.approx(reference.final_chi2, rel=1e-9)
    info12 = opt.information_12d(g)
    keep = np.arange(g.num_edges) != k
    assert chordal_chi2(g, info12, ours.rotations, ours.translations) == pytest.approx(
        chordal_chi2(reference_graph, info12[keep], ours.rotations, ours.translations), rel=1e-12)


def test_weight_scales_the_information(rng):
    g = random_graph(rng)
    scaled = PoseGraph.from_arrays(g.ids, g.rotations, g.translations, g.fixed, g.ids[g.edge_i], g.ids[g.edge_j],
                                   g.measurement_rotations, g.measurement_translations,
                                   g.information * np.where(np.arange(g.num_edges) == 5, 0.25, 1.0)[:, None, None],
                                   g.edge_kinds)
    g.set_edge_weight(5, 0.25)
    options = SolverOptions(error="standard", max_iterations=5, robust_kernel="cauchy", robust_delta=2.0,
                            robust_edges="all")
    ours, reference = Optimizer(options).optimize(g), Optimizer(options).optimize(scaled)
    np.testing.assert_allclose(ours.translations, reference.translations, atol=1e-9)
    assert ours.final_error_chi2 == pytest.approx(reference.final_error_chi2, rel=1e-9)
    assert ours.final_chi2 == pytest.approx(reference.final_chi2, rel=1e-9)


@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_no_kernel_and_unit_weights_leave_the_solver_untouched(error, rng):
    """Kernel "none": the solver's own problem object is used; weights changed and restored give identical bits."""
    g = random_graph(rng)
    problem = _Problem(error, g, g.information)
    assert robust.wrap_problem(problem, g, "none", None, "loop_closures") is problem
    options = SolverOptions(error=error, max_iterations=6)
    untouched = Optimizer(options).optimize(g.copy())
    g.set_edge_weight(np.arange(4), 0.5)
    g.set_edge_weight(np.arange(4), 1.0)
    restored = Optimizer(options).optimize(g)
    assert np.array_equal(untouched.rotations, restored.rotations)
    assert np.array_equal(untouched.translations, restored.translations)
    assert [r.chi2 for r in untouched.iterations] == [r.chi2 for r in restored.iterations]
    assert [r.error_chi2 for r in untouched.iterations] == [r.error_chi2 for r in restored.iterations]


def test_robust_run_reports_the_plain_standard_chi2_and_the_robust_cost(rng):
    """chi2 stays sum e^T Omega e (standard); error_chi2 is the robust cost the solver decreased."""
    g = random_graph(rng)
    g.add_edge(0, 6, se3.exp_so3(np.array([0.0, 1.0, 0.5])), np.array([3.0, -2.0, 1.0]), 50 * np.eye(6))  # wrong
    result = Optimizer(SolverOptions(error="standard", max_iterations=10, robust_kernel="dcs", robust_delta=1.0,
                                     robust_edges="all")).optimize(g)
    R, t = result.rotations, result.translations
    assert result.final_chi2 == pytest.approx(standard_chi2(g, R, t), rel=1e-12)
    assert result.final_error_chi2 == pytest.approx(robust.robust_standard_chi2(g, R, t, "dcs", 1.0, "all"),
                                                    rel=1e-12)
    assert result.final_error_chi2 < result.initial_error_chi2
    assert result.final_error_chi2 < result.final_chi2


def test_edge_weight_bookkeeping():
    g = PoseGraph()
    for k in range(20):
        g.add_vertex(k, np.eye(3), np.array([k, 0.0, 0.0]))
    for k in range(19):  # beyond the first storage growth: new edges must still start at weight 1
        g.add_edge(k, k + 1, np.eye(3), np.array([1.0, 0, 0]), np.eye(6), kind=EDGE_KIND_ODOMETRY)
    assert np.array_equal(g.edge_weights, np.ones(19))
    version = g.topology_version
    g.set_edge_weight(3, 0.0)
    g.set_edge_weight(np.array([5, 6]), 0.5)
    assert g.topology_version == version and g.edge_weights_version == 2
    copy = g.copy()
    g.set_edge_weight(3, 1.0)
    assert copy.edge_weights[3] == 0.0 and copy.edge_weights[5] == 0.5 and g.edge_weights[3] == 1.0
    g.set_edge_weight(np.array([7, 8, 9]), np.array([0.25, 0.0, 2.0]))  # one weight per index
    np.testing.assert_array_equal(g.edge_weights[7:10], [0.25, 0.0, 2.0])
    for bad_k, bad_w in [(19, 1.0), (-1, 1.0), (2, -0.5), (2, float("nan")), (2, float("inf")),
                         (np.array([2, 4]), np.array([1.0, -1.0])), (np.array([2, 4]), np.array([1.0, 1.0, 1.0]))]:
        with pytest.raises(GraphError):
            g.set_edge_weight(bad_k, bad_w)
    arrays = PoseGraph.from_arrays(g.ids, g.rotations, g.translations, g.fixed, g.ids[g.edge_i], g.ids[g.edge_j],
                                   g.measurement_rotations, g.measurement_translations, g.information)
    assert np.array_equal(arrays.edge_weights, np.ones(19))


# ------------------------------------------------------------------ consistency gate
def test_gate_is_the_chi2_quantile_test_on_g2os_edge_residuals():
    """s_k from g2o's EdgeSE3 errors; accepted iff s_k <= max_ratio * chi2.ppf(quantile, 6)."""
    graph, R, t = small_grid_near_optimum()
    edges = np.arange(0, graph.num_edges, 2)
    g2o_e = edge_errors(graph, R, t)[edges]
    g2o_s = np.einsum("ma,mab,mb->m", g2o_e, graph.information[edges], g2o_e)
    np.testing.assert_allclose(edge_standard_chi2(graph, R, t, edges), g2o_s, rtol=1e-9)
    for quantile, max_ratio in [(0.99, 1.0), (0.5, 0.5), (0.95, 0.3)]:
        gate = normalized_residual_gate(graph, R, t, edges, quantile=quantile, max_ratio=max_ratio)
        threshold = max_ratio * chi2_distribution.ppf(quantile, 6)
        assert np.array_equal(gate.accepted, g2o_s <= threshold)
        if max_ratio < 1.0:  # both decisions occur
            assert 0 < gate.accepted.sum() < edges.size
        assert np.array_equal(gate.rejected_indices, edges[g2o_s > threshold])
        np.testing.assert_allclose(gate.ratio * chi2_distribution.ppf(quantile, 6), g2o_s, rtol=1e-9)
    nan_R = R.copy()
    nan_R[graph.edge_i[edges[0]]] = np.nan
    assert not normalized_residual_gate(graph, nan_R, t, edges[:1]).accepted[0]


def add_wrong_loop_closures(graph: PoseGraph, rng: np.random.Generator, fraction: float = 0.1):
    """A copy with wrong loop closures making up ``fraction`` of all loop closures: random keyframe pairs (at
    least two apart), uniformly random rotation axis with an angle uniform in [0, pi], translation uniform in
    [-10, 10]^3 m, the information of a correct loop closure."""
    loops = np.flatnonzero(graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    count = int(np.ceil(fraction * loops.size / (1.0 - fraction)))
    out = graph.copy()
    wrong = []
    while len(wrong) < count:
        i, j = np.sort(rng.choice(graph.num_vertices, 2, replace=False))
        if j - i < 2:
            continue
        axis = rng.normal(size=3)
        R = se3.exp_so3(axis / np.linalg.norm(axis) * rng.uniform(0.0, np.pi))
        wrong.append(out.add_edge(int(graph.ids[i]), int(graph.ids[j]), R, rng.uniform(-10.0, 10.0, size=3),
                                  graph.information[loops[0]], kind=EDGE_KIND_LOOP_CLOSURE))
    return out, np.asarray(wrong)


@cache
def garage():
    simulated = simulate_graph(SimConfig(), seed=0)
    corrupted, wrong = add_wrong_loop_closures(simulated.graph, np.random.default_rng(100))
    return simulated, corrupted, wrong


def position_ate(result, simulated) -> float:
    return absolute_trajectory_error(result.rotations, result.translations, simulated.gt_R,
                                     simulated.gt_t).position_rmse_m


# chordal with the paper's epsilon for anisotropic noise: with the 0.1 floor every projected singular value of this
# simulator's edges is floored (Omega_bar ~ 10 I for every edge), and no kernel width in that metric separates a
# wrong loop closure from odometry drift (module docstring of pgo_chordal.core.robust)
@pytest.mark.parametrize("error, epsilon", [("standard", 0.1), ("chordal", 1e-6)])
def test_wrong_loop_closures_kernel_and_gate_keep_the_map(error, epsilon, record_property):
    """10% wrong loop closures: kernel (DCS default) + gate + re-optimisation from odometry stays within 1.5x of the
    ATE without them; the plain optimisation of the same graph is at least 3x worse."""
    simulated, corrupted, wrong = garage()
    loops = np.flatnonzero(corrupted.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    assert wrong.size / loops.size >= 0.1
    options = SolverOptions(error=error, epsilon=epsilon, max_iterations=50)
    clean = position_ate(Optimizer(options).optimize(simulated.graph), simulated)
    plain = position_ate(Optimizer(options).optimize(corrupted), simulated)
    graph = corrupted.copy()
    gated = optimize_with_gate(graph, options)
    robust_ate = position_ate(gated.result, simulated)
    record_property("ate_m", {"clean": clean, "plain_with_wrong": plain, "kernel_and_gate": robust_ate})
    print(f"\n{error}: ATE clean {clean:.4f} m, with wrong loop closures: plain {plain:.4f} m, "
          f"kernel+gate {robust_ate:.4f} m (robust stage {position_ate(gated.stages[0], simulated):.4f} m)")
    assert gated.result.status == "converged"
    assert robust_ate <= 1.5 * clean
    assert plain >= 3.0 * clean
    assert set(gated.gate.rejected_indices.tolist()) == set(wrong.tolist())
    assert np.array_equal(graph.edge_weights == 0.0, np.isin(np.arange(graph.num_edges), wrong))


# ------------------------------------------------------------------ kernel weights at an estimate
@pytest.mark.parametrize("kernel", KERNELS)
def test_robust_weights_are_the_kernel_derivative_of_each_edges_chi2(kernel):
    graph, R, t = small_grid_near_optimum()
    mask = np.zeros(graph.num_edges, dtype=bool)
    mask[::3] = True  # a third of the edges are "loop closures": the kernel's default edge set
    graph = PoseGraph.from_arrays(graph.ids, graph.rotations, graph.translations, graph.fixed,
                                  graph.ids[graph.edge_i], graph.ids[graph.edge_j], graph.measurement_rotations,
                                  graph.measurement_translations, graph.information,
                                  kinds=np.where(mask, EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY))
    s = standard_s(graph, R, t)
    # half the robustified edges beyond the kernel's width; the knee halfway between two edges' s, so that no
    # edge sits on it (the solver's s and this one agree to rounding, not to the bit)
    ordered = np.sort(s[mask])
    knee = float(ordered[ordered.size // 2 - 1: ordered.size // 2 + 1].mean())
    delta = knee if kernel == "dcs" else np.sqrt(knee)
    options = SolverOptions(error="standard", robust_kernel=kernel, robust_delta=delta)
    weights = Optimizer(options).robust_weights(graph, R, t)
    np.testing.assert_allclose(weights[mask], robust.weight(kernel, s[mask], delta), rtol=1e-12)
    assert np.all(weights[~mask] == 1.0)
    # Huber and DCS are flat (weight exactly 1) up to the knee, Cauchy nowhere but at s = 0
    beyond = s[mask] > (0.0 if kernel == "cauchy" else knee)
    assert np.array_equal(weights[mask] < 1.0, beyond) and beyond.any()
    no_kernel = Optimizer(SolverOptions(error="standard")).robust_weights(graph, R, t)
    assert np.all(no_kernel == 1.0)


@pytest.mark.parametrize("error", ["standard", "chordal"])
def test_edge_chi2_is_each_edges_weighted_chi2_before_the_kernel(error):
    graph, R, t = small_grid_near_optimum()
    graph = graph.copy()
    halved = np.arange(0, graph.num_edges, 5)
    graph.set_edge_weight(halved, 0.5)
    options = SolverOptions(error=error, robust_kernel="dcs", robust_delta=3.0, robust_edges="all")
    optimizer = Optimizer(options)
    s = optimizer.edge_chi2(graph, R, t)
    w = graph.edge_weights
    if error == "standard":
        np.testing.assert_allclose(s, w * standard_s(graph, R, t), rtol=1e-12)
    # every edge's, before the kernel: they sum to the chi2 without kernel, and the kernel of each is its weight
    plain = Optimizer(replace(options, robust_kernel="none")).chi2(graph, R, t)[1]
    assert np.sum(s) == pytest.approx(plain, rel=1e-12)
    assert np.count_nonzero(robust.weight("dcs", s, 3.0) < 1) > 10
    np.testing.assert_array_equal(robust.weight("dcs", s, 3.0), optimizer.robust_weights(graph, R, t))


def test_robust_optimum_with_unit_weights_is_the_plain_optimum():
    """The backend skips the plain re-optimisation when every kernel weight is 1 at the robust optimum: the plain
    run from there must not move (same chi2, same poses)."""
    simulated = simulate_graph(SimConfig(), seed=0)
    for error, epsilon in (("standard", 0.1), ("chordal", 1e-6)):
        options = SolverOptions(error=error, epsilon=epsilon, max_iterations=50, robust_kernel="dcs")
        optimizer = Optimizer(options)
        robust_result = optimizer.optimize(simulated.graph)
        assert np.all(optimizer.robust_weights(simulated.graph, robust_result.rotations,
                                               robust_result.translations) == 1.0)
        plain = Optimizer(replace(options, robust_kernel="none")).optimize(
            simulated.graph, robust_result.rotations, robust_result.translations)
        assert abs(plain.final_chi2 - robust_result.final_chi2) <= 1e-9 * robust_result.final_chi2
        np.testing.assert_allclose(plain.translations, robust_result.translations, rtol=0, atol=1e-7)
