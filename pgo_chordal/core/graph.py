"""The pose graph: vertices (id -> pose, fixed flag) and edges (i, j, Z_ij, Omega_ij).

An edge ``<Z_ij, Omega_ij>`` measures ``X_i^-1 X_j``. ``Omega_ij`` is the 6x6
information matrix in the *standard* parametrisation ``(x, y, z, q_x, q_y, q_z)``
(g2o ``EDGE_SE3:QUAT``). Edges refer to vertices by *index* into the vertex
arrays; ``ids`` maps indices back to the user's ids.

The graph grows one vertex / one edge at a time (amortised O(1): the storage
doubles) and exposes contiguous numpy views for the solver. ``topology_version``
changes whenever a vertex or an edge is added, so a solver can cache the sparsity
pattern and reuse it for as long as the version is unchanged.

Edge weights (``edge_weights``, default 1.0, :meth:`PoseGraph.set_edge_weight`) scale an
edge's information: the solver and the chi2 reports (solver results,
:mod:`pgo_chordal.core.metrics`) use ``w_k Omega_k``, so weight 0 disables an edge (e.g. a loop
closure rejected by :mod:`pgo_chordal.core.consistency`) without deleting it -- the graph is
append-only and edge indices stay valid. A weight is not topology: ``topology_version``
is unchanged, ``edge_weights_version`` counts the changes. A vertex whose edges all have
weight 0 leaves the normal equations singular (a ``fatal`` solver status).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.core.errors import GraphError

__all__ = ["EDGE_KIND_LOOP_CLOSURE", "EDGE_KIND_ODOMETRY", "EDGE_KIND_OTHER", "PoseGraph"]

EDGE_KIND_OTHER = 0
EDGE_KIND_ODOMETRY = 1
EDGE_KIND_LOOP_CLOSURE = 2


def _grow(a: np.ndarray, needed: int) -> np.ndarray:
    if needed <= a.shape[0]:
        return a
    new = np.zeros((max(needed, 2 * a.shape[0], 16),) + a.shape[1:], dtype=a.dtype)
    new[: a.shape[0]] = a
    return new


@dataclass(frozen=True)
class Edge:
    """One edge, as a plain value (for iteration and tests; the solver uses the arrays)."""

    i: int
    j: int
    rotation: np.ndarray
    translation: np.ndarray
    information: np.ndarray
    kind: int


class PoseGraph:
    """A growable 3D pose graph with array views for batched computation."""

    def __init__(self) -> None:
        self._n = 0
        self._m = 0
        self._ids: list[int] = []
        self._index: dict[int, int] | None = {}  # id -> index; None: not built yet (:meth:`_lookup`)
        self._R = np.zeros((0, 3, 3))
        self._t = np.zeros((0, 3))
        self._fixed = np.zeros(0, dtype=bool)
        self._ei = np.zeros(0, dtype=np.int64)
        self._ej = np.zeros(0, dtype=np.int64)
        self._ZR = np.zeros((0, 3, 3))
        self._Zt = np.zeros((0, 3))
        self._info = np.zeros((0, 6, 6))
        self._kind = np.zeros(0, dtype=np.int8)
        self._weight = np.zeros(0)
        self.topology_version = 0
        self.edge_weights_version = 0

    # ----------------------------------------------------------------- building
    @classmethod
    def from_arrays(cls, ids, rotations, translations, fixed, edge_from_ids, edge_to_ids,
                    measurement_rotations, measurement_translations, information,
                    kinds=None, weights=None) -> PoseGraph:
        """Build a whole graph at once from arrays (no per-vertex / per-edge Python work).

        ``ids (N,)``, ``rotations (N,3,3)``, ``translations (N,3)``, ``fixed (N,)``;
        edges refer to vertices by *id* (``edge_from_ids``, ``edge_to_ids`` of shape ``(M,)``),
        ``measurement_rotations (M,3,3)``, ``measurement_translations (M,3)``,
        ``information (M,6,6)``, ``kinds (M,)`` (default :data:`EDGE_KIND_OTHER`), ``weights (M,)`` (default 1).
        Vertex and edge order is the order of the arrays. The result is the graph that the
        same sequence of :meth:`add_vertex` / :meth:`add_edge` calls would produce, and the
        same :class:`GraphError` conditions are checked (duplicate ids, unknown ids, self loops).
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = ids.shape[0]
        ei_ids = np.asarray(edge_from_ids, dtype=np.int64).reshape(-1)
        ej_ids = np.asarray(edge_to_ids, dtype=np.int64).reshape(-1)
        m = ei_ids.shape[0]
        # C order whatever the input's (a loader's column slices are strided): the kernels take C-contiguous
        # arrays and would otherwise copy them on every call
        R = np.array(rotations, dtype=float, order="C").reshape(n, 3, 3)
        t = np.array(translations, dtype=float, order="C").reshape(n, 3)
        fixed_arr = np.array(fixed, dtype=bool).reshape(n)
        ZR = np.array(measurement_rotations, dtype=float, order="C").reshape(m, 3, 3)
        Zt = np.array(measurement_translations, dtype=float, order="C").reshape(m, 3)
        info = np.array(information, dtype=float, order="C").reshape(m, 6, 6)
        kind = (np.full(m, EDGE_KIND_OTHER, dtype=np.int8) if kinds is None
                else np.array(kinds, dtype=np.int8).reshape(m))
        if ej_ids.shape[0] != m:
            raise GraphError(f"from_arrays: {m} edge start ids but {ej_ids.shape[0]} end ids")

        order = np.argsort(ids, kind="stable")
        sorted_ids = ids[order]
        dup = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1])
        if dup.size:
            raise GraphError(f"duplicate vertex id {int(sorted_ids[dup[0]])}")

        def indices_of(edge_ids: np.ndarray) -> np.ndarray:
            pos = np.minimum(np.searchsorted(sorted_ids, edge_ids), max(n - 1, 0))
            known = (sorted_ids[pos] == edge_ids) if n else np.zeros(m, dtype=bool)
            if not known.all():
                k = int(np.flatnonzero(~known)[0])
                raise GraphError(f"edge {int(ei_ids[k])}->{int(ej_ids[k])} refers to unknown vertex "
                                 f"{int(edge_ids[k])}")
            return order[pos]

        ei, ej = indices_of(ei_ids), indices_of(ej_ids)
        loops = np.flatnonzero(ei == ej)
        if loops.size:
            k = int(loops[0])
            raise GraphError(f"edge {int(ei_ids[k])}->{int(ej_ids[k])} connects a vertex to itself")

        g = cls()
        g._n, g._m = n, m
        g._ids = ids.tolist()
        g._index = None
        g._R, g._t, g._fixed = R, t, fixed_arr
        g._ei, g._ej = ei.astype(np.int64), ej.astype(np.int64)
        g._ZR, g._Zt, g._info, g._kind = ZR, Zt, info, kind
        g._weight = np.ones(m) if weights is None else np.array(weights, dtype=float).reshape(m)
        if not np.all(np.isfinite(g._weight) & (g._weight >= 0.0)):
            raise GraphError("from_arrays: edge weights must be finite numbers >= 0")
        g.topology_version = n + m  # what n add_vertex + m add_edge calls would give
        return g

    @classmethod
    def of_indices(cls, rotations: np.ndarray, translations: np.ndarray, fixed: np.ndarray, edge_i: np.ndarray,
                   edge_j: np.ndarray, measurement_rotations: np.ndarray, measurement_translations: np.ndarray,
                   information: np.ndarray, kinds: np.ndarray, weights: np.ndarray) -> PoseGraph:
        """A graph whose vertex ids are ``0 .. N-1``, its edges given by vertex index, over the arrays handed over:
        not copied and not checked, so they must be what :meth:`from_arrays` would make (C-contiguous float64 poses
        and measurements, ``int64`` indices in range and no self loop, ``int8`` kinds, weights >= 0) and no one else's
        to write. What a solver cuts out of a graph it already holds (:mod:`pgo_chordal.core.incremental`), many times
        a loop closure, where :meth:`from_arrays`' copies and checks would be most of the cost."""
        g = cls()
        g._n, g._m = rotations.shape[0], edge_i.shape[0]
        g._ids = list(range(g._n))
        g._index = None
        g._R, g._t, g._fixed = rotations, translations, fixed
        g._ei, g._ej = edge_i, edge_j
        g._ZR, g._Zt, g._info, g._kind, g._weight = (measurement_rotations, measurement_translations, information,
                                                     kinds, weights)
        g.topology_version = g._n + g._m
        return g

    def _lookup(self) -> dict[int, int]:
        """Vertex id -> index, built on first use (a graph made from arrays may never look an id up)."""
        if self._index is None:
            self._index = dict(zip(self._ids, range(self._n)))
        return self._index

    def add_vertex(self, vertex_id: int, rotation, translation, fixed: bool = False) -> int:
        """Add a vertex; returns its index. Raises :class:`GraphError` on a duplicate id."""
        vertex_id = int(vertex_id)
        index = self._lookup()
        if vertex_id in index:
            raise GraphError(f"duplicate vertex id {vertex_id}")
        k = self._n
        self._R = _grow(self._R, k + 1)
        self._t = _grow(self._t, k + 1)
        self._fixed = _grow(self._fixed, k + 1)
        self._R[k] = rotation
        self._t[k] = translation
        self._fixed[k] = bool(fixed)
        self._ids.append(vertex_id)
        index[vertex_id] = k
        self._n += 1
        self.topology_version += 1
        return k

    def add_edge(self, from_id: int, to_id: int, rotation, translation, information,
                 kind: int = EDGE_KIND_OTHER) -> int:
        """Add an edge between two existing vertex *ids*; returns the edge index."""
        try:
            index = self._lookup()
            i, j = index[int(from_id)], index[int(to_id)]
        except KeyError as exc:
            raise GraphError(f"edge {from_id}->{to_id} refers to unknown vertex {exc.args[0]}") from None
        if i == j:
            raise GraphError(f"edge {from_id}->{to_id} connects a vertex to itself")
        k = self._m
        for name in ("_ei", "_ej", "_ZR", "_Zt", "_info", "_kind", "_weight"):
            setattr(self, name, _grow(getattr(self, name), k + 1))
        self._weight[k] = 1.0
        self._ei[k], self._ej[k] = i, j
        self._ZR[k] = rotation
        self._Zt[k] = translation
        self._info[k] = information
        self._kind[k] = kind
        self._m += 1
        self.topology_version += 1
        return k

    def set_edge_weight(self, k, weight) -> None:
        """Scale the information of edge(s) ``k`` (index or index array) by ``weight >= 0`` (0: disabled): one
        number for all, or one per index (restoring weights saved earlier)."""
        k = np.asarray(k, dtype=np.int64)
        weights = np.asarray(weight, dtype=float)
        if weights.ndim and weights.shape != k.shape:
            raise GraphError(f"{weights.size} edge weights for {k.size} edge indices")
        if not np.all(np.isfinite(weights) & (weights >= 0.0)):
            raise GraphError(f"edge weight must be a finite number >= 0, got {weight!r}")
        if k.size and (k.min() < 0 or k.max() >= self._m):
            raise GraphError(f"edge index out of range (graph has {self._m} edges): {k.tolist()}")
        self._weight[k] = weights
        self.edge_weights_version += 1

    def set_fixed(self, vertex_id: int, fixed: bool = True) -> None:
        self._fixed[self.index_of(vertex_id)] = fixed
        self.topology_version += 1

    # ------------------------------------------------------------------ access
    @property
    def num_vertices(self) -> int:
        return self._n

    @property
    def num_edges(self) -> int:
        return self._m

    @property
    def ids(self) -> np.ndarray:
        return np.asarray(self._ids, dtype=np.int64)

    def index_of(self, vertex_id: int) -> int:
        try:
            return self._lookup()[int(vertex_id)]
        except KeyError:
            raise GraphError(f"unknown vertex id {vertex_id}") from None

    def has_vertex(self, vertex_id: int) -> bool:
        return int(vertex_id) in self._lookup()

    @property
    def rotations(self) -> np.ndarray:
        """``(N, 3, 3)`` view of the vertex rotations."""
        return self._R[: self._n]

    @property
    def translations(self) -> np.ndarray:
        """``(N, 3)`` view of the vertex translations."""
        return self._t[: self._n]

    @property
    def fixed(self) -> np.ndarray:
        return self._fixed[: self._n]

    @property
    def edge_i(self) -> np.ndarray:
        return self._ei[: self._m]

    @property
    def edge_j(self) -> np.ndarray:
        return self._ej[: self._m]

    @property
    def measurement_rotations(self) -> np.ndarray:
        return self._ZR[: self._m]

    @property
    def measurement_translations(self) -> np.ndarray:
        return self._Zt[: self._m]

    @property
    def information(self) -> np.ndarray:
        """``(M, 6, 6)`` information matrices in the standard parametrisation."""
        return self._info[: self._m]

    @property
    def edge_kinds(self) -> np.ndarray:
        return self._kind[: self._m]

    @property
    def edge_weights(self) -> np.ndarray:
        """``(M,)`` view of the edge weights (module docstring); change them with :meth:`set_edge_weight`."""
        return self._weight[: self._m]

    def gauge_indices(self) -> np.ndarray:
        """Indices of the vertices held constant: the FIX-marked ones, else the first vertex."""
        fixed = np.flatnonzero(self.fixed)
        if fixed.size == 0 and self._n > 0:
            return np.array([0])
        return fixed

    def edge(self, k: int) -> Edge:
        return Edge(int(self._ei[k]), int(self._ej[k]), self._ZR[k].copy(), self._Zt[k].copy(),
                    self._info[k].copy(), int(self._kind[k]))

    # ------------------------------------------------------------------ poses
    def set_poses(self, rotations: np.ndarray, translations: np.ndarray) -> None:
        """Overwrite all vertex poses (the topology is unchanged)."""
        if rotations.shape != (self._n, 3, 3) or translations.shape != (self._n, 3):
            raise GraphError(
                f"set_poses: expected ({self._n},3,3) and ({self._n},3), got "
                f"{rotations.shape} and {translations.shape}")
        self._R[: self._n] = rotations
        self._t[: self._n] = translations

    def copy(self) -> PoseGraph:
        g = PoseGraph.__new__(PoseGraph)
        g.__dict__.update({k: (v.copy() if isinstance(v, (np.ndarray, list, dict)) else v)
                           for k, v in self.__dict__.items()})
        return g

    def with_poses(self, rotations: np.ndarray, translations: np.ndarray) -> PoseGraph:
        g = self.copy()
        g.set_poses(rotations, translations)
        return g

    def __repr__(self) -> str:
        return f"PoseGraph({self._n} vertices, {self._m} edges)"
