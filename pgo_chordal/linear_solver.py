"""Sparse symmetric positive-definite solves with a fixed sparsity pattern.

The normal equations of a pose graph keep their pattern for as long as the graph's
topology is unchanged, so a solver is built once per pattern (symbolic analysis and
fill-reducing ordering included) and then only refactorised with new values.

Backends:

* ``cholmod`` -- supernodal CHOLMOD through ``cvxopt`` (used when installed): the
  symbolic factorisation (AMD ordering) is computed once and reused.
* ``splu`` -- scipy's SuperLU, the fallback. The ``MMD_AT_PLUS_A`` column ordering of
  the first factorisation is kept and applied to later matrices by permuting the
  values, and later factorisations run in symmetric mode without re-ordering.

Both take the *lower triangle plus diagonal* in CSC order (``rows``/``indptr`` fixed,
``values`` per call). A matrix that is not numerically positive definite raises
:class:`NotPositiveDefiniteError`, which the solver reports as a ``fatal`` run.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["NotPositiveDefiniteError", "SparseSPDSolver", "available_backends", "make_solver"]


class NotPositiveDefiniteError(ArithmeticError):
    """The factorisation failed: the matrix is singular or indefinite."""


def _have_cvxopt() -> bool:
    try:
        import cvxopt.cholmod  # noqa: F401
    except ImportError:
        return False
    return True


def available_backends() -> list[str]:
    return (["cholmod"] if _have_cvxopt() else []) + ["splu"]


class SparseSPDSolver:
    """Interface: ``factorize(values)`` then ``solve(rhs)``; the pattern is fixed at construction."""

    name = "abstract"

    def __init__(self, n: int, rows: np.ndarray, indptr: np.ndarray) -> None:
        self.n = int(n)
        self.rows = np.ascontiguousarray(rows, dtype=np.int64)
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int64)
        self.cols = np.repeat(np.arange(self.n), np.diff(self.indptr))

    def factorize(self, values: np.ndarray) -> None:
        raise NotImplementedError

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class CholmodSolver(SparseSPDSolver):
    name = "cholmod"

    def __init__(self, n: int, rows: np.ndarray, indptr: np.ndarray) -> None:
        super().__init__(n, rows, indptr)
        from cvxopt import cholmod, matrix, spmatrix

        self._cholmod, self._matrix = cholmod, matrix
        # The pattern is given in CSC order without duplicates, so cvxopt keeps the entries
        # in exactly that order: later matrices only overwrite the value array (``V``),
        # which skips cvxopt's triplet sort on every iteration.
        self._A = spmatrix(matrix(np.ones(self.rows.size)), matrix(self.rows.astype(np.int32), tc="i"),
                           matrix(self.cols.astype(np.int32), tc="i"), (self.n, self.n))
        if len(self._A.V) != self.rows.size:
            raise ValueError("CSC pattern has duplicate entries")
        self._symbolic = None
        self._factor = None

    def factorize(self, values: np.ndarray) -> None:
        A = self._A
        A.V = self._matrix(np.ascontiguousarray(values, dtype=float))
        cholmod = self._cholmod
        if self._symbolic is None:
            cholmod.options["supernodal"] = 2
            self._symbolic = cholmod.symbolic(A, uplo="L")
        try:
            cholmod.numeric(A, self._symbolic)
        except ArithmeticError as exc:
            raise NotPositiveDefiniteError(f"CHOLMOD: matrix not positive definite ({exc})") from None
        self._factor = self._symbolic

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        b = self._matrix(np.ascontiguousarray(rhs, dtype=float))
        self._cholmod.solve(self._factor, b)
        return np.asarray(b).ravel()


class SuperLUSolver(SparseSPDSolver):
    name = "splu"

    def __init__(self, n: int, rows: np.ndarray, indptr: np.ndarray) -> None:
        super().__init__(n, rows, indptr)
        # full symmetric pattern: lower entries plus their transposes (diagonal once)
        off = self.rows != self.cols
        full_rows = np.concatenate([self.rows, self.cols[off]])
        full_cols = np.concatenate([self.cols, self.rows[off]])
        self._source = np.concatenate([np.arange(self.rows.size), np.flatnonzero(off)])
        order = np.lexsort((full_rows, full_cols))
        self._full_rows = full_rows[order]
        self._full_cols = full_cols[order]
        self._source = self._source[order]
        self._perm: np.ndarray | None = None
        self._permuted_source: np.ndarray | None = None
        self._permuted_pattern: tuple[np.ndarray, np.ndarray] | None = None
        self._lu = None

    def _full(self, values: np.ndarray) -> sp.csc_matrix:
        indptr = np.searchsorted(self._full_cols, np.arange(self.n + 1))
        return sp.csc_matrix((values[self._source], self._full_rows, indptr), shape=(self.n, self.n))

    def factorize(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=float)
        try:
            if self._perm is None:
                # the first factorisation only chooses the ordering, kept for every later one
                lu = spla.splu(self._full(values), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                               options={"SymmetricMode": True})
                self._perm = lu.perm_c.copy()
                self._prepare_permuted()
            rows, indptr = self._permuted_pattern
            P = sp.csc_matrix((values[self._permuted_source], rows, indptr), shape=(self.n, self.n))
            self._lu = spla.splu(P, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": True})
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise NotPositiveDefiniteError(f"SuperLU: {exc}") from None
        # SuperLU does not test definiteness; a non-positive pivot means the matrix is not SPD
        diag_u = self._lu.U.diagonal()
        if not np.all(np.isfinite(diag_u)) or np.any(diag_u <= 0):
            raise NotPositiveDefiniteError("SuperLU: non-positive pivot, matrix not positive definite")

    def _prepare_permuted(self) -> None:
        # SuperLU factors A[:, perm_c], so the reordered matrix is P[perm_c[r], perm_c[c]] = A[r, c];
        # its pattern is fixed, so its CSC values are a fixed gather of A's
        r, c = self._perm[self._full_rows], self._perm[self._full_cols]
        order = np.lexsort((r, c))
        self._permuted_source = self._source[order]
        self._permuted_pattern = (r[order], np.searchsorted(c[order], np.arange(self.n + 1)))
        self._inverse_perm = np.empty(self.n, dtype=np.int64)
        self._inverse_perm[self._perm] = np.arange(self.n)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        # P y = b[perm^-1]  <=>  A x = b  with  x = y[perm]
        y = self._lu.solve(np.asarray(rhs, dtype=float)[self._inverse_perm])
        return y[self._perm]


def make_solver(backend: str, n: int, rows: np.ndarray, indptr: np.ndarray) -> SparseSPDSolver:
    """A solver for a lower-triangular CSC pattern; ``backend``: ``auto``, ``cholmod`` or ``splu``."""
    if backend == "auto":
        backend = available_backends()[0]
    if backend == "cholmod":
        if not _have_cvxopt():
            raise ImportError("backend 'cholmod' needs cvxopt (pip install cvxopt)")
        return CholmodSolver(n, rows, indptr)
    if backend == "splu":
        return SuperLUSolver(n, rows, indptr)
    raise ValueError(f"unknown linear solver backend {backend!r} (expected auto, cholmod or splu)")
