"""Initial guesses for pose-graph optimisation: odometry, spanning tree, chordal relaxation.

Every initialiser takes a :class:`~pgo_chordal.core.graph.PoseGraph` and returns new arrays
``(R (N, 3, 3), t (N, 3))``; the graph itself is not modified. Conventions shared by all three:

* An edge ``i -> j`` measures ``Z_ij = X_i^-1 X_j`` (so ``X_j = X_i Z_ij`` and, walking the edge
  backwards, ``X_i = X_j Z_ij^-1``).
* The gauge vertices (``graph.gauge_indices()``: the FIX-marked ones, else the first vertex) keep
  their current pose; the first of them is the root.
* A vertex that no path of edges joins to a gauge vertex cannot be placed relative to the gauge.
  The spanning-tree and chordal initialisers leave such vertices at their current pose; the
  odometry initialiser composes them along their own odometry chain from the current pose of the
  chain's first vertex (see :func:`odometry_initialization`).

The chordal initialiser is the relaxation of Martinec & Pajdla and Carlone et al. 2015
("Initialization techniques for 3D SLAM: a survey on rotation estimation and its use in pose
graph optimization"), the method of GTSAM's ``InitializePose3``: rotations by linear least squares
on their entries, projected onto SO(3), then translations by linear least squares.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

from pgo_chordal.core import accel, se3
from pgo_chordal.core.arrays import positions_in
from pgo_chordal.core.errors import GraphError
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.linear_solver import DENSE_UP_TO, NotPositiveDefiniteError, make_solver

__all__ = ["chordal_initialization", "odometry_initialization", "spanning_tree_initialization"]


# --------------------------------------------------------------------------- spanning tree
def _first_edge_between(graph: PoseGraph, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Index of the first edge (in edge order, either direction) joining ``a[k]`` and ``b[k]``.

    Every pair must be joined by at least one edge.
    """
    n = max(graph.num_vertices, 1)
    ei, ej = graph.edge_i, graph.edge_j
    edge_keys = np.minimum(ei, ej) * n + np.maximum(ei, ej)
    unique_keys, first_edge = np.unique(edge_keys, return_index=True)
    query = np.minimum(a, b) * n + np.maximum(a, b)
    return first_edge[np.searchsorted(unique_keys, query)]


def _relative_along_edges(graph: PoseGraph, edges: np.ndarray, parents: np.ndarray):
    """``X_parent^-1 X_child`` predicted by each edge: ``Z`` if it leaves the parent, else ``Z^-1``."""
    ZR = graph.measurement_rotations[edges]
    Zt = graph.measurement_translations[edges]
    ZR_inv, Zt_inv = se3.inverse(ZR, Zt)
    forward = graph.edge_i[edges] == parents
    return (np.where(forward[:, None, None], ZR, ZR_inv),
            np.where(forward[:, None], Zt, Zt_inv))


def spanning_tree_initialization(graph: PoseGraph) -> tuple[np.ndarray, np.ndarray]:
    """Compose the measurements along a breadth-first spanning tree rooted at the gauge.

    The tree is a breadth-first search over *all* edges, used in both directions (an edge
    ``i -> j`` reached from ``j`` gives ``X_i = X_j Z_ij^-1``), started from every gauge vertex at
    once. With unit edge costs this is the tree g2o's ``computeInitialGuess`` builds (its
    Dijkstra with ``EstimatePropagatorCost`` costs 1 per ``EdgeSE3``), up to the order in which
    ties are broken. Between two vertices joined by several edges the first edge is used.

    The composition is vectorised level by level: all vertices of one BFS depth at once.
    Vertices that no edge path joins to a gauge vertex keep their current pose.
    """
    n = graph.num_vertices
    R = graph.rotations.copy()
    t = graph.translations.copy()
    gauge = graph.gauge_indices()
    if n == 0 or graph.num_edges == 0:
        return R, t

    # A virtual source joined to every gauge vertex turns the multi-root search into one BFS.
    source = n
    rows = np.concatenate([graph.edge_i, np.full(gauge.size, source)])
    cols = np.concatenate([graph.edge_j, gauge])
    adjacency = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n + 1, n + 1)).tocsr()
    order, predecessors = breadth_first_order(adjacency, source, directed=False,
                                              return_predecessors=True)

    # scipy's BFS is a FIFO queue, so along `order` the parents' positions never decrease and
    # every depth is one contiguous slice of `order`: its end is found by a binary search.
    position = np.empty(n + 1, dtype=np.int64)
    position[order] = np.arange(order.size)
    parent_position = np.concatenate([[-1], position[predecessors[order[1:]]]])
    level_bounds = [1]
    while level_bounds[-1] < order.size:
        level_bounds.append(int(np.searchsorted(parent_position, level_bounds[-1], side="left")))
    # Depth 1 (children of the virtual source) is the gauge, which keeps its pose.
    tree_vertices = order[level_bounds[1]:]
    if tree_vertices.size == 0:
        return R, t
    parents = predecessors[tree_vertices]
    edges = _first_edge_between(graph, parents, tree_vertices)
    step_R, step_t = _relative_along_edges(graph, edges, parents)

    offset = level_bounds[1]
    for start, stop in zip(level_bounds[1:-1], level_bounds[2:]):
        level = slice(start - offset, stop - offset)
        children, parent_of_level = tree_vertices[level], parents[level]
        R[children], t[children] = se3.compose(R[parent_of_level], t[parent_of_level],
                                               step_R[level], step_t[level])
    return R, t


# --------------------------------------------------------------------------------- odometry
def _segmented_prefix_compose(R: np.ndarray, t: np.ndarray, segment: np.ndarray):
    """Inclusive prefix product ``P_k = S_first ... S_k`` within each contiguous segment.

    Hillis-Steele scan: ``ceil(log2(longest segment))`` batched compositions instead of one
    Python step per vertex. ``segment`` must be non-decreasing.
    """
    R, t = R.copy(), t.copy()
    n = R.shape[0]
    stride = 1
    while stride < n:
        combine = np.flatnonzero(segment[stride:] == segment[:-stride]) + stride
        if combine.size == 0:
            break
        R[combine], t[combine] = se3.compose(R[combine - stride], t[combine - stride],
                                             R[combine], t[combine])
        stride *= 2
    return R, t


def odometry_initialization(graph: PoseGraph) -> tuple[np.ndarray, np.ndarray]:
    """Compose the odometry chain ``X_{k+1} = X_k Z_{k,k+1}`` in vertex order.

    The chain edge into vertex ``k`` is the first edge (in edge order) from vertex index ``k-1``
    to vertex index ``k``. The vertices split into runs, each run starting at a vertex that is a
    gauge vertex or that no chain edge reaches. A run composes its chain edges from the pose of its
    first vertex: the current pose for a gauge vertex, otherwise that vertex's pose from
    :func:`spanning_tree_initialization` (the fall-back when the chain breaks, and for the vertices
    before the root when the root is not vertex 0). A run not joined to any gauge vertex by edges
    starts from its first vertex's current pose.

    The cumulative products are a segmented parallel prefix scan (about ``log2(N)`` batched
    compositions), not a per-vertex loop.
    """
    n = graph.num_vertices
    R = graph.rotations.copy()
    t = graph.translations.copy()
    if n == 0:
        return R, t
    ei, ej = graph.edge_i, graph.edge_j
    chain_edges = np.flatnonzero(ej == ei + 1)
    from_vertex, first = np.unique(ei[chain_edges], return_index=True)
    edge_into = np.full(n, -1, dtype=np.int64)
    edge_into[from_vertex + 1] = chain_edges[first]

    is_gauge = np.zeros(n, dtype=bool)
    is_gauge[graph.gauge_indices()] = True
    run_start = (edge_into < 0) | is_gauge
    run_of_vertex = np.cumsum(run_start) - 1

    step_R, step_t = se3.identity(n)
    inner = ~run_start
    step_R[inner] = graph.measurement_rotations[edge_into[inner]]
    step_t[inner] = graph.measurement_translations[edge_into[inner]]
    prefix_R, prefix_t = _segmented_prefix_compose(step_R, step_t, run_of_vertex)

    starts = np.flatnonzero(run_start)
    anchor_R, anchor_t = R[starts], t[starts]
    floating = ~is_gauge[starts]
    if np.any(floating):
        tree_R, tree_t = spanning_tree_initialization(graph)
        anchor_R[floating], anchor_t[floating] = tree_R[starts[floating]], tree_t[starts[floating]]
    return se3.compose(anchor_R[run_of_vertex], anchor_t[run_of_vertex], prefix_R, prefix_t)


# ---------------------------------------------------------------------------------- chordal
_I3 = np.eye(3)


class _BlockLaplacianSystem:
    """The free-vertex part of a symmetric ``3N x 3N`` system summed from per-edge 3x3 blocks.

    Both stages of the chordal initialisation solve a system of this shape on the same graph (an edge
    ``i -> j`` adds ``A`` to ``H_ii``, ``B`` to ``H_jj``, ``C`` to ``H_ij`` and ``C^T`` to ``H_ji``), so the
    lower-triangular CSC pattern, the scatter of the edges' blocks onto its values and the sparse Cholesky's
    analysis are made once for both; each stage only sums its values and factorises. The vertices that are
    not free are held at given values: their blocks move to the right-hand side.
    """

    def __init__(self, num_vertices: int, edge_i: np.ndarray, edge_j: np.ndarray, free: np.ndarray) -> None:
        index = np.full(num_vertices, -1, dtype=np.int64)
        index[free] = np.arange(free.size)
        self.dim = 3 * free.size
        self._free = free
        self._a, self._b = index[edge_i], index[edge_j]
        self._a_held = (self._a < 0) & (self._b >= 0)  # edges from a held vertex into a free one
        self._b_held = (self._b < 0) & (self._a >= 0)
        self._edge_i, self._edge_j = edge_i, edge_j
        # scalar (row, col) of every entry of the four blocks of every edge: (4, M, 3, 3), in the order
        # A = (a, a), B = (b, b), C = (a, b), C^T = (b, a)
        row_block = np.stack([self._a, self._b, self._a, self._b])
        col_block = np.stack([self._a, self._b, self._b, self._a])
        rows = 3 * row_block[:, :, None, None] + np.arange(3)[:, None]
        cols = 3 * col_block[:, :, None, None] + np.arange(3)[None, :]
        kept = (row_block >= 0)[:, :, None, None] & (col_block >= 0)[:, :, None, None] & (rows >= cols)
        self._kept = kept.ravel()
        keys = (cols * max(self.dim, 1) + rows).ravel()[self._kept]
        unique_keys, self._target = np.unique(keys, return_inverse=True)
        self.rows = unique_keys % max(self.dim, 1)
        self.indptr = np.searchsorted(unique_keys // max(self.dim, 1), np.arange(self.dim + 1))
        self._solver = make_solver("auto", self.dim, self.rows, self.indptr)

    def solve(self, block_a: np.ndarray, block_b: np.ndarray, block_c: np.ndarray, rhs: np.ndarray,
              held: np.ndarray, what: str) -> np.ndarray:
        """Solve for the free vertices with the others at ``held`` (``(N, 3, k)``); ``rhs`` is ``(N, 3, k)``.

        Returns the free vertices' values, ``(F, 3, k)``.
        """
        blocks = np.stack([block_a, block_b, block_c, np.swapaxes(block_c, -1, -2)]).reshape(-1)
        values = np.bincount(self._target, weights=blocks[self._kept], minlength=self.rows.size)
        reduced = rhs[self._free].copy()
        # a held vertex's block times its value moves to the right-hand side of the free one it joins
        np.add.at(reduced, self._b[self._a_held],
                  -np.swapaxes(block_c[self._a_held], -1, -2) @ held[self._edge_i[self._a_held]])
        np.add.at(reduced, self._a[self._b_held], -block_c[self._b_held] @ held[self._edge_j[self._b_held]])
        try:
            self._solver.factorize(values)
        except NotPositiveDefiniteError as exc:
            raise GraphError(f"chordal initialisation: the {what} system is singular "
                             f"(edges without information?): {exc}") from None
        solution = self._solver.solve_columns(reduced.reshape(self.dim, -1))
        return solution.reshape(-1, 3, rhs.shape[-1])


def _vertices_joined_to_gauge(graph: PoseGraph, gauge: np.ndarray) -> np.ndarray:
    n = graph.num_vertices
    # an edge between every pair of consecutive vertices joins them all (the odometry chain of a SLAM graph):
    # 20x cheaper than the components of the graph (~1 ms of a 125-pose graph's initialisation)
    low, high = np.minimum(graph.edge_i, graph.edge_j), np.maximum(graph.edge_i, graph.edge_j)
    chained = np.zeros(max(n - 1, 0), dtype=bool)
    chained[low[high == low + 1]] = True
    if gauge.size and np.all(chained):
        return np.ones(n, dtype=bool)
    adjacency = sp.coo_matrix((np.ones(graph.num_edges), (graph.edge_i, graph.edge_j)), shape=(n, n))
    _, component = connected_components(adjacency, directed=False)
    return np.isin(component, component[gauge])


def chordal_rotation_weights(information: np.ndarray) -> np.ndarray:
    """Scalar weight of each edge's rotation constraint: the mean rotational precision.

    ``trace(Omega_qq) / 3`` of the rotation block of the 6x6 information (over ``q_x, q_y, q_z``).
    The relaxed rotation problem is isotropic per edge (a Frobenius norm on ``R_j - R_i Z``), so
    only a scalar per edge fits; its absolute scale is irrelevant, only the ratios between edges
    matter. (GTSAM's ``InitializePose3`` uses the whitened first rotation axis instead; on
    graphs with the same rotational information on every edge both reduce to equal weights.)
    """
    return np.trace(information[:, 3:6, 3:6], axis1=1, axis2=2) / 3.0


def _dense_chordal_initialization(graph: PoseGraph, free: np.ndarray, R: np.ndarray,
                                  t: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Both stages on dense systems in one compiled call (:func:`pgo_chordal.core.accel.dense_chordal_initialization`:
    for a few poses the sparse path's set-up costs far more than its arithmetic); None where the numpy path is to
    run: no compiled kernels, or a relaxed rotation whose projection needs the SVD."""
    free_index = positions_in(graph.num_vertices, free)
    R_out, t_out = R.copy(), t.copy()
    done = accel.dense_chordal_initialization(graph.edge_i, graph.edge_j, free_index, free.size,
                                              graph.measurement_rotations, graph.measurement_translations,
                                              graph.information, R_out, t_out)
    if done is None or done[0] == 3:
        return None
    code, order = done
    if code:
        raise GraphError(f"chordal initialisation: the {('rotation', 'translation')[code - 1]} system is singular "
                         f"(edges without information?): dense Cholesky: the leading minor of order {order} is not "
                         "positive definite")
    return R_out, t_out


def chordal_initialization(graph: PoseGraph) -> tuple[np.ndarray, np.ndarray]:
    """Chordal relaxation (Martinec & Pajdla; Carlone et al. 2015), as GTSAM's ``InitializePose3``.

    1. Rotations. Each edge asks ``R_j = R_i Z_R``; with ``Y = R^T`` that is the linear
       ``Y_j - Z_R^T Y_i = 0`` on the nine entries, weighted by :func:`chordal_rotation_weights`.
       The gauge rotations are held at their current value and the weighted linear least-squares
       problem is solved on its sparse normal equations (the three columns of ``Y`` share one
       ``3N x 3N`` matrix, so one factorisation serves all nine entries). Each 3x3 result is then
       projected onto SO(3) (:func:`pgo_chordal.core.se3.project_to_so3`).
    2. Translations. With those rotations each edge asks ``t_j - t_i = R_i Z_t``; the residual
       expressed in frame ``i`` is weighted by the translational block ``Omega_tt`` of the
       edge's information (the conditional information of ``t`` given the rotation, which is the
       right one since the rotations are fixed at this stage). Gauge translations are held.

    Both stages assemble the normal equations from numpy index arrays (no per-edge Python loop)
    and solve them with a sparse Cholesky factorisation; a graph of at most ``DENSE_UP_TO / 3`` free
    vertices runs both in one compiled call on dense systems instead (the same solution to rounding;
    the numpy path where a relaxed rotation's projection needs the SVD). Vertices that no edge path joins
    to a gauge vertex keep their current pose. Raises :class:`GraphError` if a system is singular (e.g. a part of the
    graph held only by edges with zero information).
    """
    n = graph.num_vertices
    R = graph.rotations.copy()
    t = graph.translations.copy()
    gauge = graph.gauge_indices()
    if n == 0 or graph.num_edges == 0:
        return R, t
    is_free = _vertices_joined_to_gauge(graph, gauge)
    is_free[gauge] = False
    free = np.flatnonzero(is_free)
    if free.size == 0:
        return R, t
    ei, ej = graph.edge_i, graph.edge_j
    ZR, Zt, information = graph.measurement_rotations, graph.measurement_translations, graph.information

    if 3 * free.size <= DENSE_UP_TO:
        dense = _dense_chordal_initialization(graph, free, R, t)
        if dense is not None:
            return dense
    system = _BlockLaplacianSystem(n, ei, ej, free)

    # Stage 1: cost sum_e w ||Y_j - Z^T Y_i||^2 -> H_ii = H_jj = w I, H_ij = -w Z.
    w = chordal_rotation_weights(information)[:, None, None]
    weighted_identity = w * _I3
    Y = np.swapaxes(R, -1, -2)
    Y_free = system.solve(weighted_identity, weighted_identity, -w * ZR, np.zeros((n, 3, 3)), Y, "rotation")
    R[free] = se3.project_to_so3(np.swapaxes(Y_free, -1, -2))

    # Stage 2: cost sum_e r^T W r, r = t_j - t_i - d, d = R_i Z_t, W = R_i Omega_tt R_i^T.
    Ri = R[ei]
    d = np.einsum("mab,mb->ma", Ri, Zt)
    W = Ri @ information[:, :3, :3] @ np.swapaxes(Ri, -1, -2)
    Wd = np.einsum("mab,mb->ma", W, d)
    rhs = np.zeros((n, 3))
    np.add.at(rhs, ei, -Wd)
    np.add.at(rhs, ej, Wd)
    t[free] = system.solve(W, W, -W, rhs[:, :, None], t[:, :, None], "translation")[:, :, 0]
    return R, t
