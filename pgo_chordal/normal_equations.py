"""Block-sparse normal equations ``H dx = -b`` of a pose graph, pattern built once per topology.

Vertices held constant (the gauge) have no unknowns. Every other vertex owns a 6x6
diagonal block; every edge between two free vertices owns one off-diagonal block of
the lower triangle. :class:`NormalEquationsPattern` fixes, once per topology:

* the lower-triangular CSC pattern of ``H`` handed to the sparse Cholesky;
* for each edge, where its four 6x6 contributions land, with the transposition of
  an off-diagonal block folded into the positions;
* from those, fixed sparse *scatter operators*: sparse matrices of 0/+-1 that map the
  flattened per-edge blocks straight onto the CSC value array of ``H`` (and onto the
  gradient), summing the contributions of all edges that share an entry. One
  sparse mat-vec per block kind replaces a scatter-add and a gather, and only the
  lower triangle of a diagonal block is ever read. They are stored by column (one
  column per block entry, at most three rows each), which builds without a sort. With the
  compiled kernels (:mod:`pgo_chordal.kernels`) the same per-entry targets drive a direct
  scatter-add instead, and the operators are never built.

Per iteration only values are computed: :meth:`assemble` takes the per-edge blocks;
:meth:`assemble_symmetric_pair` the single block of an error with ``J_i = -J_j``
(the chordal error), whose operator folds ``H_ii = H_jj = A``, ``H_ij = -A`` into
one mat-vec over ``A``.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp

from . import kernels

__all__ = ["NormalEquationsPattern"]

_ENTRIES = np.arange(36)
# entry (r, c) of a 6x6 block read as entry (c, r): adds a block's transpose in place
_TRANSPOSED_ENTRIES = (np.arange(36) % 6) * 6 + np.arange(36) // 6
_PLUS = np.ones(1)
_PAIR_SIGNS = np.array([1.0, 1.0, -1.0])  # H_ii = H_jj = A, H_ij = -A
_PAIR_GRADIENT_SIGNS = np.array([1.0, -1.0])  # b_j = g, b_i = -g


class NormalEquationsPattern:
    """Sparsity pattern and scatter indices of ``H`` for one graph topology."""

    def __init__(self, num_vertices: int, edge_i: np.ndarray, edge_j: np.ndarray,
                 gauge_indices: np.ndarray) -> None:
        edge_i = np.asarray(edge_i, dtype=np.int64)
        edge_j = np.asarray(edge_j, dtype=np.int64)
        free = np.ones(num_vertices, dtype=bool)
        free[np.asarray(gauge_indices, dtype=np.int64)] = False
        self.num_vertices = num_vertices
        self.free_vertices = np.flatnonzero(free)
        self.num_free = int(self.free_vertices.size)
        self.dim = 6 * self.num_free
        free_index = np.full(num_vertices, -1, dtype=np.int64)
        free_index[self.free_vertices] = np.arange(self.num_free)
        a, b = free_index[edge_i], free_index[edge_j]
        self.i_free = a >= 0
        self.j_free = b >= 0
        both = self.i_free & self.j_free
        self.both_free = both

        # off-diagonal blocks: (row block, col block) with row > col, one per distinct vertex pair
        hi, lo = np.maximum(a[both], b[both]), np.minimum(a[both], b[both])
        pair_key = hi * max(self.num_free, 1) + lo
        unique_keys, off_slot = np.unique(pair_key, return_inverse=True)
        off_rows, off_cols = unique_keys // max(self.num_free, 1), unique_keys % max(self.num_free, 1)
        n_diag = self.num_free
        n_blocks = n_diag + unique_keys.size
        self.block_store_size = 36 * n_blocks

        # scatter positions into the block store (block id * 36 + entry)
        self.scatter_ii = (a[self.i_free][:, None] * 36 + _ENTRIES).ravel()
        self.scatter_jj = (b[self.j_free][:, None] * 36 + _ENTRIES).ravel()
        # H_ij (rows of i, cols of j) lands in block (max, min): as is when i is the row block, transposed otherwise
        i_is_row = (a[both] > b[both])[:, None]
        entries = np.where(i_is_row, _ENTRIES, _TRANSPOSED_ENTRIES)
        self.scatter_ij = ((n_diag + off_slot)[:, None] * 36 + entries).ravel()

        # gradient positions (free vertex * 6 + k)
        self.gradient_i = (a[self.i_free][:, None] * 6 + np.arange(6)).ravel()
        self.gradient_j = (b[self.j_free][:, None] * 6 + np.arange(6)).ravel()

        # lower-triangular CSC of H and the gather from the block store
        r6, c6 = np.divmod(_ENTRIES, 6)
        lower_diag = r6 >= c6
        diag_blocks = np.arange(n_diag)
        rows = np.concatenate([
            (diag_blocks[:, None] * 6 + r6[lower_diag]).ravel(),
            (off_rows[:, None] * 6 + r6).ravel(),
        ])
        cols = np.concatenate([
            (diag_blocks[:, None] * 6 + c6[lower_diag]).ravel(),
            (off_cols[:, None] * 6 + c6).ravel(),
        ])
        store = np.concatenate([
            (diag_blocks[:, None] * 36 + _ENTRIES[lower_diag]).ravel(),
            ((n_diag + np.arange(unique_keys.size))[:, None] * 36 + _ENTRIES).ravel(),
        ])
        order = np.lexsort((rows, cols))
        self.rows = rows[order]
        self.cols = cols[order]
        self.gather = store[order]
        self.indptr = np.searchsorted(self.cols, np.arange(self.dim + 1))
        self.diagonal_positions = np.flatnonzero(self.rows == self.cols)

        # block-store entry -> CSC position (-1: upper triangle of a diagonal block, never stored)
        csc_of_store = np.full(self.block_store_size, -1, dtype=np.int64)
        csc_of_store[self.gather] = np.arange(self.gather.size)
        num_edges = edge_i.size
        edge_ids = np.arange(num_edges)
        # per flattened block entry of every edge (36 M), the CSC position it lands on (-1: nowhere)
        self._block_target = (_edge_targets(csc_of_store[self.scatter_ii], edge_ids[self.i_free], num_edges, 36),
                              _edge_targets(csc_of_store[self.scatter_jj], edge_ids[self.j_free], num_edges, 36),
                              _edge_targets(csc_of_store[self.scatter_ij], edge_ids[both], num_edges, 36))
        self._gradient_target = (_edge_targets(self.gradient_i, edge_ids[self.i_free], num_edges, 6),
                                 _edge_targets(self.gradient_j, edge_ids[self.j_free], num_edges, 6))

    # the operators are built on first use: an error with J_i = -J_j needs only the pair ones
    @cached_property
    def _block_operators(self) -> tuple[sp.csc_matrix, sp.csc_matrix, sp.csc_matrix]:
        return tuple(_column_operator(self.nnz_lower, [(t, 1.0)]) for t in self._block_target)

    @cached_property
    def _gradient_operators(self) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        return tuple(_column_operator(self.dim, [(t, 1.0)]) for t in self._gradient_target)

    @cached_property
    def _pair_operator(self) -> sp.csc_matrix:
        t_ii, t_jj, t_ij = self._block_target
        return _column_operator(self.nnz_lower, [(t_ii, 1.0), (t_jj, 1.0), (t_ij, -1.0)])

    @cached_property
    def _pair_gradient_operator(self) -> sp.csc_matrix:
        g_i, g_j = self._gradient_target
        return _column_operator(self.dim, [(g_j, 1.0), (g_i, -1.0)])

    # the compiled scatter's view of the same: per entry the targets of H_ii, H_jj, H_ij (signs +, +, -) / g_j, g_i
    @cached_property
    def _pair_targets(self) -> np.ndarray:
        return np.stack(self._block_target, axis=1)

    @cached_property
    def _pair_gradient_targets(self) -> np.ndarray:
        return np.stack(self._gradient_target[::-1], axis=1)

    @property
    def nnz_lower(self) -> int:
        return int(self.rows.size)

    def assemble(self, H_ii: np.ndarray, H_jj: np.ndarray, H_ij: np.ndarray,
                 g_i: np.ndarray, g_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSC lower values of ``H`` and the dense gradient ``b`` from per-edge blocks.

        ``H_ii``, ``H_jj``, ``H_ij``: ``(M, 6, 6)``; ``g_i``, ``g_j``: ``(M, 6)``, over *all*
        edges in graph order (the operators drop the parts that touch gauge vertices).
        """
        if kernels.ACTIVE == "compiled":
            values, gradient = np.zeros(self.nnz_lower), np.zeros(self.dim)
            for target, block in zip(self._block_target, (H_ii, H_jj, H_ij)):
                kernels.scatter_add(target[:, None], _PLUS, _flat(block), values)
            for target, vector in zip(self._gradient_target, (g_i, g_j)):
                kernels.scatter_add(target[:, None], _PLUS, _flat(vector), gradient)
            return values, gradient
        op_ii, op_jj, op_ij = self._block_operators
        values = op_ii @ _flat(H_ii)
        values += op_jj @ _flat(H_jj)
        values += op_ij @ _flat(H_ij)
        grad_i, grad_j = self._gradient_operators
        gradient = grad_i @ _flat(g_i)
        gradient += grad_j @ _flat(g_j)
        return values, gradient

    def assemble_symmetric_pair(self, A: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Assembly when ``J_i = -J_j`` (chordal error): one symmetric block ``A = J^T Omega J`` per edge.

        ``H_ii = H_jj = A``, ``H_ij = -A``, ``g_j = J^T Omega e = g``, ``g_i = -g``: one
        mat-vec over ``A`` and one over ``g`` (``A`` must be symmetric: the off-diagonal
        block may be read transposed).
        """
        if kernels.ACTIVE == "compiled":
            values, gradient = np.zeros(self.nnz_lower), np.zeros(self.dim)
            kernels.scatter_add(self._pair_targets, _PAIR_SIGNS, _flat(A), values)
            kernels.scatter_add(self._pair_gradient_targets, _PAIR_GRADIENT_SIGNS, _flat(g), gradient)
            return values, gradient
        return self._pair_operator @ _flat(A), self._pair_gradient_operator @ _flat(g)

    def expand_step(self, dx_free: np.ndarray) -> np.ndarray:
        """Per-vertex ``(N, 6)`` increments from the solution over free vertices (gauge: zero)."""
        dx = np.zeros((self.num_vertices, 6))
        dx[self.free_vertices] = dx_free.reshape(-1, 6)
        return dx


def _edge_targets(positions: np.ndarray, edges: np.ndarray, num_edges: int, width: int) -> np.ndarray:
    """``(width M,)``: where entry ``k`` of each edge's flattened block (``width`` = 36) or 6-vector
    (``width`` = 6) adds to, ``positions`` given for the listed ``edges`` in order; -1 elsewhere
    (an upper-triangle entry of a diagonal block, a gauge vertex)."""
    target = np.full(width * num_edges, -1, dtype=np.int64)
    target[(edges[:, None] * width + np.arange(width)).ravel()] = positions
    return target


def _column_operator(num_rows: int, parts: list[tuple[np.ndarray, float]]) -> sp.csc_matrix:
    """Sparse ``(num_rows, K)`` operator from per-column targets: column ``k`` adds ``sign * x[k]`` to
    row ``targets[k]`` of every ``(targets, sign)`` part whose target is not -1.

    Built column by column as CSC (each column holds at most one entry per part), so no sort
    is needed; its mat-vec scatters each input entry to its few rows, as the assembly needs.
    """
    targets = np.stack([t for t, _ in parts], axis=1)
    signs = np.broadcast_to(np.array([sign for _, sign in parts]), targets.shape)
    valid = targets >= 0
    indptr = np.concatenate([[0], np.cumsum(valid.sum(axis=1))])
    return sp.csc_matrix((signs[valid], targets[valid], indptr), shape=(num_rows, targets.shape[0]))


def _flat(blocks: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(blocks, dtype=float).reshape(-1)
