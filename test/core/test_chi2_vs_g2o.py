"""The standard error function against g2o (pip ``g2opy``, ``EdgeSE3`` / ``VertexSE3``).

g2o's own file loader and error code are the reference: same chi2 on every public
dataset at the file's state, same per-edge residual at arbitrary states, same
vertex update.
"""

from __future__ import annotations

import g2opy
import numpy as np
import pytest
from conftest import dataset_path
from g2o_reference import build_optimizer, edge_errors, g2o_chi2, g2o_optimize, graph_of, isometry, load_optimizer

from pgo_chordal.core import se3, standard_error
from pgo_chordal.io.g2o import read_g2o

DATASETS = ["tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "torus3D"]

# Initial chi2 of each file as measured with g2o (datasets README).
README_INITIAL_CHI2 = {
    "tinyGrid3D": 2.130644e02,
    "smallGrid3D": 1.159580e05,
    "parking-garage": 1.672002e04,
    "sphere2500": 2.547811e06,
    "torus3D": 2.946826e06,
}


def our_chi2(graph, R=None, t=None) -> float:
    R = graph.rotations if R is None else R
    t = graph.translations if t is None else t
    i, j = graph.edge_i, graph.edge_j
    return standard_error.chi2(R[i], t[i], R[j], t[j], graph.measurement_rotations,
                               graph.measurement_translations, graph.information)


def perturbed_poses(graph, rng, rotation_scale: float, translation_scale: float):
    """The graph's poses with random right perturbations (large ones reach every relative angle)."""
    n = graph.num_vertices
    dR = se3.exp_so3(rng.normal(scale=rotation_scale, size=(n, 3)))
    return graph.rotations @ dR, graph.translations + rng.normal(scale=translation_scale, size=(n, 3))


@pytest.mark.parametrize("name", DATASETS)
def test_chi2_at_file_state_equals_g2o(name):
    """g2o's own loader and chi2, against our residuals on exactly the matrices g2o loaded."""
    path = dataset_path(name)
    optimizer = load_optimizer(path)
    reference = g2o_chi2(path)
    assert our_chi2(graph_of(optimizer)) == pytest.approx(reference, rel=1e-9)
    assert reference == pytest.approx(README_INITIAL_CHI2[name], rel=5e-7)


@pytest.mark.parametrize("name", DATASETS)
def test_chi2_of_our_reader_equals_g2o_on_the_same_poses(name):
    """Our reader normalises the printed quaternions, g2o's loader does not (its rotations
    are off SO(3) by up to ~5e-6): on the same, normalised, state the chi2 agree to 1e-9,
    and the normalisation itself moves the chi2 by well under 1e-6 (relative)."""
    path = dataset_path(name)
    graph = read_g2o(path)
    ours = our_chi2(graph)
    assert ours == pytest.approx(g2o_chi2(graph), rel=1e-9)
    assert ours == pytest.approx(g2o_chi2(path), rel=1e-6)


@pytest.mark.parametrize("name", ["tinyGrid3D", "smallGrid3D", "sphere2500"])
@pytest.mark.parametrize("rotation_scale", [0.05, 2.0])
def test_chi2_at_perturbed_state_equals_g2o(name, rotation_scale, rng):
    graph = read_g2o(dataset_path(name))
    R, t = perturbed_poses(graph, rng, rotation_scale, 1.0)
    assert our_chi2(graph, R, t) == pytest.approx(g2o_chi2(graph, R, t), rel=1e-9)


@pytest.mark.parametrize("rotation_scale", [0.05, 2.0])
def test_residuals_equal_g2o_edge_errors(rotation_scale, rng):
    """Per edge, including measurement errors of every angle (random rotations up to pi)."""
    graph = read_g2o(dataset_path("smallGrid3D"))
    R, t = perturbed_poses(graph, rng, rotation_scale, 1.0)
    i, j = graph.edge_i, graph.edge_j
    ours = standard_error.residuals(R[i], t[i], R[j], t[j], graph.measurement_rotations,
                                    graph.measurement_translations)
    reference = edge_errors(graph, R, t)
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-10)
    if rotation_scale > 1:
        angles = 2 * np.arcsin(np.minimum(np.linalg.norm(ours[:, 3:], axis=1), 1.0))
        assert angles.max() > 0.9 * np.pi  # the comparison did reach the q_w >= 0 flip region


def test_retract_equals_g2o_vertex_oplus(rng):
    R, t = se3.quat_to_rotmat(rng.normal(size=(30, 4))), rng.normal(scale=3.0, size=(30, 3))
    dx = rng.normal(scale=0.2, size=(30, 6))
    R_new, t_new = standard_error.retract(R, t, dx)
    for k in range(30):
        vertex = g2opy.VertexSE3()
        vertex.set_estimate(isometry(R[k], t[k]))
        vertex.oplus(np.ascontiguousarray(dx[k]))
        expected = vertex.estimate().matrix()
        np.testing.assert_allclose(R_new[k], expected[:3, :3], atol=1e-14)
        np.testing.assert_allclose(t_new[k], expected[:3, 3], atol=1e-13)


def test_built_graph_equals_g2o_loaded_file():
    """The reference helper's graph builder agrees with g2o's own loader (so either can be used)."""
    path = dataset_path("parking-garage")
    loaded = load_optimizer(path)
    rebuilt = build_optimizer(graph_of(loaded))
    assert g2o_chi2(graph_of(loaded)) == pytest.approx(g2o_chi2(path), rel=1e-12)
    assert len(rebuilt.edges()) == len(loaded.edges()) == 6275
    assert len(rebuilt.vertices()) == len(loaded.vertices()) == 1661


@pytest.mark.parametrize(("name", "algorithm", "final_chi2"), [
    ("tinyGrid3D", "gn", 6.727881e00),
    ("tinyGrid3D", "lm", 6.727881e00),
    ("smallGrid3D", "gn", 4.581538e02),
    ("smallGrid3D", "lm", 4.581538e02),
])
def test_g2o_optimize_reproduces_readme(name, algorithm, final_chi2):
    history = g2o_optimize(dataset_path(name), 30, algorithm)
    assert history[0] == pytest.approx(README_INITIAL_CHI2[name], rel=5e-7)
    assert history[-1] == pytest.approx(final_chi2, rel=5e-7)
    assert np.all(np.diff(history) <= 1e-9 * history[0])


def test_g2o_compatible_standard_gn_iterates_equal_g2o_from_a_far_start():
    """smallGrid3D's file estimate is far from the optimum: GN's first increments have ``|dq| > 1``. With g2o's
    rule (no rotation) every iterate's chi2 equals g2o's to 1e-6; with ours (a half-turn) they part at once."""
    from pgo_chordal.core.solver import Optimizer, SolverOptions

    graph = read_g2o(dataset_path("smallGrid3D"))
    reference = g2o_optimize(graph, 10, "gn")
    chi2 = {}
    for compatible in (True, False):
        options = SolverOptions(error="standard", max_iterations=10, relative_chi2_tolerance=0.0,
                                step_tolerance=0.0, g2o_compatible=compatible)
        result = Optimizer(options).optimize(graph)
        chi2[compatible] = np.array([result.initial_chi2] + [it.chi2 for it in result.iterations])
    assert len(reference) == len(chi2[True]) == 11
    np.testing.assert_allclose(chi2[True], reference, rtol=1e-6)
    assert abs(chi2[False][1] / reference[1] - 1) > 1e-3  # the rule matters from the first step
