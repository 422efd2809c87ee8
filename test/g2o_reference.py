"""g2o (pip ``g2opy``) as an independent reference for tests and benchmarks.

g2o's ``EdgeSE3`` / ``VertexSE3`` define the standard error function this project
reproduces. Everything here goes through g2o's own code: either its file loader
(``SparseOptimizer.load``, independent of our reader) or a graph built vertex by
vertex from a :class:`~pgo_chordal.core.graph.PoseGraph`. Per-element Python loops are
fine here: this is reference code, not a hot path.
"""

from __future__ import annotations

from pathlib import Path

import g2opy
import numpy as np

from pgo_chordal.core.graph import PoseGraph

__all__ = [
    "build_optimizer",
    "edge_errors",
    "g2o_chi2",
    "g2o_optimize",
    "graph_of",
    "isometry",
    "load_optimizer",
    "optimizer_for",
    "poses_of",
]


def isometry(R: np.ndarray, t: np.ndarray) -> g2opy.Isometry3d:
    """g2o ``Isometry3d`` of one pose."""
    return g2opy.Isometry3d(np.hstack([np.asarray(R, dtype=float), np.asarray(t, dtype=float)[:, None]]))


def load_optimizer(path: str | Path) -> g2opy.SparseOptimizer:
    """A g2o optimizer holding the file as g2o itself reads it."""
    optimizer = g2opy.SparseOptimizer()
    if not optimizer.load(str(path)):
        raise RuntimeError(f"g2o could not load {path}")
    return optimizer


def build_optimizer(graph: PoseGraph, rotations: np.ndarray | None = None,
                    translations: np.ndarray | None = None) -> g2opy.SparseOptimizer:
    """A g2o optimizer with one ``VertexSE3`` per vertex and one ``EdgeSE3`` per edge of ``graph``.

    ``rotations`` / ``translations`` (indexed like the graph's vertices) replace the
    graph's own poses when given.
    """
    R = graph.rotations if rotations is None else rotations
    t = graph.translations if translations is None else translations
    optimizer = g2opy.SparseOptimizer()
    ids = graph.ids
    for k, vertex_id in enumerate(ids):
        vertex = g2opy.VertexSE3()
        vertex.set_id(int(vertex_id))
        vertex.set_estimate(isometry(R[k], t[k]))
        vertex.set_fixed(bool(graph.fixed[k]))
        optimizer.add_vertex(vertex)
    for k in range(graph.num_edges):
        edge = g2opy.EdgeSE3()
        edge.set_vertex(0, optimizer.vertex(int(ids[graph.edge_i[k]])))
        edge.set_vertex(1, optimizer.vertex(int(ids[graph.edge_j[k]])))
        edge.set_measurement(isometry(graph.measurement_rotations[k], graph.measurement_translations[k]))
        edge.set_information(np.ascontiguousarray(graph.information[k]))
        edge.set_id(k)
        optimizer.add_edge(edge)
    return optimizer


def optimizer_for(path_or_graph: str | Path | PoseGraph, rotations: np.ndarray | None = None,
                  translations: np.ndarray | None = None) -> g2opy.SparseOptimizer:
    """g2o's own loader for a path without poses; otherwise a graph built from a PoseGraph."""
    if isinstance(path_or_graph, PoseGraph):
        return build_optimizer(path_or_graph, rotations, translations)
    if rotations is None and translations is None:
        return load_optimizer(path_or_graph)
    from pgo_chordal.io.g2o import read_g2o

    return build_optimizer(read_g2o(path_or_graph), rotations, translations)


def graph_of(optimizer: g2opy.SparseOptimizer) -> PoseGraph:
    """The optimizer's exact state as a PoseGraph: vertices by increasing id, edges by (from, to) id.

    Nothing is normalised: g2o's loader keeps a file's quaternions as printed, so
    its rotation matrices can be off SO(3) by ~1e-6; this graph has the very same
    matrices, which is what a bit-for-bit chi2 comparison with g2o needs.
    """
    graph = PoseGraph()
    vertices = optimizer.vertices()
    for vertex_id in sorted(vertices):
        matrix = vertices[vertex_id].estimate().matrix()
        graph.add_vertex(vertex_id, matrix[:3, :3], matrix[:3, 3], fixed=vertices[vertex_id].fixed())
    edges = sorted(optimizer.edges(), key=lambda e: (e.vertices()[0].id(), e.vertices()[1].id()))
    for edge in edges:
        matrix = edge.measurement().matrix()
        graph.add_edge(edge.vertices()[0].id(), edge.vertices()[1].id(), matrix[:3, :3], matrix[:3, 3],
                       edge.information())
    return graph


def _active_chi2(optimizer: g2opy.SparseOptimizer) -> float:
    optimizer.initialize_optimization()
    optimizer.compute_active_errors()
    return float(optimizer.active_chi2())


def g2o_chi2(path_or_graph: str | Path | PoseGraph, rotations: np.ndarray | None = None,
             translations: np.ndarray | None = None) -> float:
    """g2o's ``activeChi2`` (``EdgeSE3``) of a file or graph, at its own poses or the given ones."""
    return _active_chi2(optimizer_for(path_or_graph, rotations, translations))


def edge_errors(graph: PoseGraph, rotations: np.ndarray | None = None,
                translations: np.ndarray | None = None) -> np.ndarray:
    """g2o's ``EdgeSE3`` error vector of every edge of ``graph``, in edge order, shape ``(M, 6)``."""
    optimizer = build_optimizer(graph, rotations, translations)
    errors = np.empty((graph.num_edges, 6))
    for edge in optimizer.edges():
        edge.compute_error()
        errors[edge.id()] = edge.error
    return errors


def _fix_gauge(optimizer: g2opy.SparseOptimizer) -> None:
    """Hold the first vertex (lowest id) unless some vertex is fixed already (the README's setup)."""
    vertices = optimizer.vertices()
    if not any(v.fixed() for v in vertices.values()):
        vertices[min(vertices)].set_fixed(True)


def _algorithm(name: str):
    block_solver = g2opy.BlockSolverSE3(g2opy.LinearSolverEigenSE3())
    if name == "gn":
        return g2opy.OptimizationAlgorithmGaussNewton(block_solver)
    if name == "lm":
        return g2opy.OptimizationAlgorithmLevenberg(block_solver)
    raise ValueError(f"unknown g2o algorithm {name!r} (use 'gn' or 'lm')")


def g2o_optimize(path_or_graph: str | Path | PoseGraph, iterations: int, algorithm: str = "gn",
                 rotations: np.ndarray | None = None, translations: np.ndarray | None = None,
                 optimizer: g2opy.SparseOptimizer | None = None) -> np.ndarray:
    """Run g2o (``EdgeSE3``, Eigen sparse Cholesky, first vertex fixed) and return its chi2 history.

    The result has ``iterations + 1`` entries: the initial chi2, then the chi2 after
    each iteration (g2o's batch statistics); it is shorter if g2o stopped early.
    Pass an ``optimizer`` (e.g. from :func:`optimizer_for`) to read the poses
    afterwards with :func:`poses_of`.
    """
    if optimizer is None:
        optimizer = optimizer_for(path_or_graph, rotations, translations)
    _fix_gauge(optimizer)
    optimizer.set_algorithm(_algorithm(algorithm))
    initial = _active_chi2(optimizer)
    optimizer.set_compute_batch_statistics(True)
    done = optimizer.optimize(int(iterations))
    history = [initial] + [float(s.chi2) for s in optimizer.batch_statistics()[:done]]
    return np.asarray(history)


def poses_of(optimizer: g2opy.SparseOptimizer, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The optimizer's vertex estimates as ``(R (N,3,3), t (N,3))`` in the order of ``ids``."""
    matrices = np.array([optimizer.vertex(int(i)).estimate().matrix() for i in ids])
    return matrices[:, :3, :3].copy(), matrices[:, :3, 3].copy()
