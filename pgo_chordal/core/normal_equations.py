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
  compiled kernels (:mod:`pgo_chordal.core.accel`) the assembly reads per-edge block indices and
  per-block column starts instead (:attr:`NormalEquationsPattern.block_indices`), and neither
  the operators nor their per-entry targets are built.

The CSC layout itself is computed block by block (no sort of the scalar entries): scalar column
``6c + c6`` holds rows ``c6..5`` of the diagonal block ``c``, then the 6 rows of each
off-diagonal block of block column ``c`` in increasing block row.

Per iteration only values are computed: :meth:`assemble` takes the per-edge blocks;
:meth:`assemble_symmetric_pair` the single block of an error with ``J_i = -J_j``
(the chordal error), whose operator folds ``H_ii = H_jj = A``, ``H_ij = -A`` into
one mat-vec over ``A``.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp

from pgo_chordal.core.arrays import positions_in

__all__ = ["NormalEquationsPattern"]

_ENTRIES = np.arange(36)
_R6, _C6 = np.divmod(_ENTRIES, 6)  # row and column of each entry of a row-major 6x6 block
_LOWER = _R6 >= _C6
# entry (r, c) of a 6x6 block read as entry (c, r): adds a block's transpose in place
_TRANSPOSED_ENTRIES = (np.arange(36) % 6) * 6 + np.arange(36) // 6
# signs of (H_ii, H_jj, H_ij, g_i, g_j) in the compiled assembly


class NormalEquationsPattern:
    """Sparsity pattern and scatter indices of ``H`` for one graph topology."""

    def __init__(self, num_vertices: int, edge_i: np.ndarray, edge_j: np.ndarray,
                 gauge_indices: np.ndarray, diagonal_only: bool = False) -> None:
        """``diagonal_only``: the diagonal blocks alone (every edge's ``H_ij`` dropped), for what needs only them
        (:meth:`pgo_chordal.core.solver.Optimizer.vertex_decrements`) without the off-diagonal layout's cost."""
        edge_i = np.asarray(edge_i, dtype=np.int64)
        edge_j = np.asarray(edge_j, dtype=np.int64)
        free = np.ones(num_vertices, dtype=bool)
        free[np.asarray(gauge_indices, dtype=np.int64)] = False
        self.num_vertices = num_vertices
        self.free_vertices = np.flatnonzero(free)
        self.num_free = int(self.free_vertices.size)
        self.dim = 6 * self.num_free
        free_index = positions_in(num_vertices, self.free_vertices)
        a, b = free_index[edge_i], free_index[edge_j]
        both = (a >= 0) & (b >= 0) & (not diagonal_only)

        # off-diagonal blocks: (row block, col block) with row > col, one per distinct vertex pair
        hi, lo = np.maximum(a[both], b[both]), np.minimum(a[both], b[both])
        pair_key = hi * max(self.num_free, 1) + lo
        unique_keys, off_slot = np.unique(pair_key, return_inverse=True)
        off_rows, off_cols = unique_keys // max(self.num_free, 1), unique_keys % max(self.num_free, 1)
        n_diag = self.num_free

        # lower-triangular CSC of H, laid out block by block (no sort of the scalar entries): scalar column
        # 6c + c6 holds rows c6..5 of the diagonal block c, then all 6 rows of each off-diagonal block of block
        # column c in increasing block row
        num_off = unique_keys.size
        by_column = np.lexsort((off_rows, off_cols))
        per_column = np.bincount(off_cols, minlength=n_diag)
        first_in_column = np.cumsum(per_column) - per_column
        rank = np.empty(num_off, dtype=np.int64)
        rank[by_column] = np.arange(num_off) - first_in_column[off_cols[by_column]]
        lengths = (6 - np.arange(6))[None, :] + 6 * per_column[:, None]  # (block column, c6)
        self.indptr = np.concatenate([[0], np.cumsum(lengths.ravel())])
        # where column c6 of each block starts in the value array: a diagonal block's entry (r6 >= c6, c6) is at
        # diag_start[c6] + r6 - c6, an off-diagonal block's (r6, c6) at off_start[c6] + r6
        self._diag_start = np.ascontiguousarray(self.indptr[:-1].reshape(n_diag, 6))
        self._off_start = self._diag_start[off_cols] + (6 - np.arange(6)) + 6 * rank[:, None]
        diag_position, off_position = self._entry_positions()
        diag_blocks = np.arange(n_diag)[:, None]
        nnz = int(self.indptr[-1])
        self.rows = np.empty(nnz, dtype=np.int64)
        self.rows[diag_position], self.rows[off_position] = diag_blocks * 6 + _R6[_LOWER], off_rows[:, None] * 6 + _R6
        self.diagonal_positions = self._diag_start.ravel()  # (c6, c6) of a diagonal block comes first in its column

        # per edge: the free index of i and j (-1: gauge), its off-diagonal block (-1: none) and whether H_ij (rows of
        # i, cols of j) lands in it transposed (block (max, min): as is when i is the row block)
        self._edge_a, self._edge_b = a, b
        self._edge_off = np.full(edge_i.size, -1, dtype=np.int64)
        self._edge_off[both] = off_slot
        self._edge_transposed = (both & (a <= b)).astype(np.uint8)

    def _entry_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Value-array positions of every stored entry: ``(diagonal block, lower entry)`` and ``(off block,
        entry)``, from the column starts (derived when needed rather than kept: 288 bytes an off block)."""
        return (self._diag_start[:, _C6[_LOWER]] + (_R6 - _C6)[_LOWER], self._off_start[:, _C6] + _R6)

    # per flattened block entry of every edge (36 M), the CSC position it lands on (-1: nowhere), for the sparse
    # operators of the numpy path; gathered from per-block tables whose last row (index -1) is all -1
    @cached_property
    def _block_target(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n_diag, num_off = self.num_free, self._off_start.shape[0]
        diag_position, off_position = self._entry_positions()
        diag_table = np.full((n_diag + 1, 36), -1, dtype=np.int64)
        diag_table[:n_diag, _LOWER] = diag_position
        off_tables = np.full((2, num_off + 1, 36), -1, dtype=np.int64)
        off_tables[0, :num_off] = off_position
        off_tables[1, :num_off] = off_position[:, _TRANSPOSED_ENTRIES]
        slot = np.where(self._edge_off >= 0, self._edge_off + (num_off + 1) * self._edge_transposed.astype(np.int64),
                        num_off)
        return tuple(table[index].reshape(-1) for table, index in
                     ((diag_table, self._edge_a), (diag_table, self._edge_b), (off_tables.reshape(-1, 36), slot)))

    @cached_property
    def _gradient_target(self) -> tuple[np.ndarray, np.ndarray]:
        gradient_table = np.full((self.num_free + 1, 6), -1, dtype=np.int64)
        gradient_table[:self.num_free] = np.arange(self.dim).reshape(-1, 6)
        return gradient_table[self._edge_a].reshape(-1), gradient_table[self._edge_b].reshape(-1)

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

    @cached_property
    def cols(self) -> np.ndarray:
        """The column of every stored entry (CSC: the same for a column's entries; a linear solver derives its own)."""
        return np.repeat(np.arange(self.dim, dtype=np.int64), np.diff(self.indptr))

    @property
    def nnz_lower(self) -> int:
        return int(self.rows.size)

    def assemble(self, H_ii: np.ndarray, H_jj: np.ndarray, H_ij: np.ndarray,
                 g_i: np.ndarray, g_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSC lower values of ``H`` and the dense gradient ``b`` from per-edge blocks.

        ``H_ii``, ``H_jj``, ``H_ij``: ``(M, 6, 6)``; ``g_i``, ``g_j``: ``(M, 6)``, over *all*
        edges in graph order (the operators drop the parts that touch gauge vertices).
        """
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
        return self._pair_operator @ _flat(A), self._pair_gradient_operator @ _flat(g)

    @property
    def block_indices(self) -> tuple[np.ndarray, ...]:
        """What the compiled assembly reads: per edge its free vertex indices ``a``, ``b`` (-1: gauge), its
        off-diagonal block (-1: none) and whether ``H_ij`` lands in it transposed; per block the start of each
        of its 6 columns in the value array (diagonal blocks, off-diagonal blocks)."""
        return (self._edge_a, self._edge_b, self._edge_off, self._edge_transposed, self._diag_start,
                self._off_start)

    def expand_step(self, dx_free: np.ndarray) -> np.ndarray:
        """Per-vertex ``(N, 6)`` increments from the solution over free vertices (gauge: zero)."""
        dx = np.zeros((self.num_vertices, 6))
        dx[self.free_vertices] = dx_free.reshape(-1, 6)
        return dx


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
