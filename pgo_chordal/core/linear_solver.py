"""Sparse symmetric positive-definite solves with a fixed sparsity pattern.

The normal equations of a pose graph keep their pattern for as long as the graph's
topology is unchanged, so a solver is built once per pattern (symbolic analysis and
fill-reducing ordering included) and then only refactorised with new values.

Backends (``auto`` takes ``dense`` up to ``DENSE_UP_TO`` unknowns, else the first available, in this order):

* ``pardiso`` -- Intel MKL PARDISO (the ``mkl`` wheel), called through ``ctypes``:
  supernodal Cholesky (matrix type 2, real SPD) with MKL's AVX-512 kernels and MKL's
  threads (``MKL_NUM_THREADS``; default: the physical cores). Analysis (ordering: minimum
  degree below ``METIS_FROM_UNKNOWNS``, from there METIS nested dissection of the 6x6-block
  graph via pymetis, else PARDISO's own METIS; symbolic factorisation) once per pattern,
  then numeric factorisations only.
  In ``pgo-chordal bench`` it factorises 2-3.5x faster than CHOLMOD on the public datasets.
  Its OpenMP runtime also runs the per-edge kernels' second thread
  (:func:`pgo_chordal.core.accel.share_openmp_runtime`, which asks :func:`pardiso_runtime`).
* ``cholmod`` -- supernodal CHOLMOD through ``cvxopt`` (used when installed): the
  symbolic factorisation (AMD ordering) is computed once and reused.
* ``splu`` -- scipy's SuperLU, the fallback. The ``MMD_AT_PLUS_A`` column ordering of
  the first factorisation is kept and applied to later matrices by permuting the
  values, and later factorisations run in symmetric mode without re-ordering.
* ``dense`` -- LAPACK's dense Cholesky (``potrf`` / ``potrs`` from ``scipy.linalg.lapack``) of the whole matrix, for
  systems of a few poses: there a sparse solver's fixed cost per call (PARDISO's analysis, its
  thread set-up) is most of the time, and a dense factorisation of ``n`` unknowns costs ``n^3/3``.

Both take the *lower triangle plus diagonal* in CSC order (``rows``/``indptr`` fixed,
``values`` per call). A matrix that is not numerically positive definite raises
:class:`NotPositiveDefiniteError`, which the solver reports as a ``fatal`` run.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import importlib
import os
import sys
from functools import cache

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs

from pgo_chordal.core import threads

__all__ = ["DENSE_UP_TO", "DenseCholeskySolver", "NotPositiveDefiniteError", "PardisoSolver", "SparseSPDSolver",
           "available_backends", "block_nested_dissection", "make_solver", "set_mkl_threads"]

DENSE_UP_TO = 120
"""``auto`` factorises systems of at most this many unknowns (20 poses) densely (:class:`DenseCholeskySolver`)."""


class NotPositiveDefiniteError(ArithmeticError):
    """The factorisation failed: the matrix is singular or indefinite."""


def _importable(module: str) -> bool:
    """Whether ``module`` imports (an optional backend or ordering library)."""
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


@cache
def mkl_runtime() -> ctypes.CDLL | None:
    """MKL's single dynamic library ``mkl_rt``, or None.

    ``PGO_MKL_RT`` names it explicitly; otherwise the ``lib`` directory of this Python's
    prefix (where the ``mkl`` wheel installs it), then the library path (``find_library``
    runs ``ldconfig``: slow, so last).
    """
    explicit = os.environ.get("PGO_MKL_RT")
    candidates = [explicit] if explicit else sorted(glob.glob(os.path.join(sys.prefix, "lib", "libmkl_rt.so*")))
    if not candidates:
        found = ctypes.util.find_library("mkl_rt")
        candidates = [found] if found else []
    for path in candidates:
        try:
            library = ctypes.CDLL(path)
            library.pardiso  # noqa: B018  (an MKL without PARDISO is no use)
        except (OSError, AttributeError):
            continue
        return library
    return None


_PARDISO_RUNTIME: ctypes.CDLL | None = None


def pardiso_runtime() -> ctypes.CDLL | None:
    """MKL's runtime once a PARDISO solver exists in this process (its OpenMP workers are then live), else None.

    The per-edge kernels (:mod:`pgo_chordal.core.accel`) run their two halves on that runtime's threads.
    """
    return _PARDISO_RUNTIME


_THREAD_CAP: int | None = None  # set_mkl_threads' value: the most threads a PARDISO handle is given


def set_mkl_threads(threads: int) -> bool:
    """Threads MKL (PARDISO) may use in this process, like ``MKL_NUM_THREADS``; False without MKL. Also the cap
    of the threads each new PARDISO analysis chooses by the load (:mod:`pgo_chordal.core.threads`)."""
    global _THREAD_CAP
    library = mkl_runtime()
    if library is None:
        return False
    _THREAD_CAP = int(threads)
    library.MKL_Set_Num_Threads(ctypes.c_int(int(threads)))
    library.MKL_Set_Num_Threads_Local(ctypes.c_int(0))  # this thread: the process's setting again
    return True


def _thread_cap() -> int | None:
    if _THREAD_CAP is not None:
        return _THREAD_CAP
    value = os.environ.get("MKL_NUM_THREADS", "")
    return int(value) if value.isdigit() and int(value) > 0 else None


def available_backends() -> list[str]:
    return ((["pardiso"] if mkl_runtime() is not None else []) + (["cholmod"] if _importable("cvxopt.cholmod") else [])
            + ["splu", "dense"])


class SparseSPDSolver:
    """Interface: ``factorize(values)`` then ``solve(rhs)``; the pattern is fixed at construction."""

    name = "abstract"

    def __init__(self, n: int, rows: np.ndarray, indptr: np.ndarray) -> None:
        self.n = int(n)
        self.rows = np.ascontiguousarray(rows, dtype=np.int64)
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int64)
        self.cols = np.repeat(np.arange(self.n), np.diff(self.indptr))

    def analyse(self, values: np.ndarray) -> None:
        """The pattern's analysis (ordering, symbolic factorisation) if it is not done yet; :meth:`factorize` does
        it when needed. Apart, so a caller can stop between the two (an interrupted refinement run)."""

    def factorize(self, values: np.ndarray) -> None:
        raise NotImplementedError

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def solve_columns(self, rhs: np.ndarray) -> np.ndarray:
        """Solve for every column of the ``(n, k)`` ``rhs`` with the current factor."""
        return np.stack([self.solve(column) for column in np.asarray(rhs, dtype=float).T], axis=1)

    def factor_nonzeros(self) -> int | None:
        """Non-zeros of the Cholesky factor ``L`` after a factorisation (None: not known)."""
        return None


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

    def analyse(self, values: np.ndarray) -> None:
        A = self._A
        A.V = self._matrix(np.ascontiguousarray(values, dtype=float))
        if self._symbolic is None:
            self._cholmod.options["supernodal"] = 2
            self._symbolic = self._cholmod.symbolic(A, uplo="L")

    def factorize(self, values: np.ndarray) -> None:
        self.analyse(values)
        try:
            self._cholmod.numeric(self._A, self._symbolic)
        except ArithmeticError as exc:
            raise NotPositiveDefiniteError(f"CHOLMOD: matrix not positive definite ({exc})") from None
        self._factor = self._symbolic

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        b = self._matrix(np.ascontiguousarray(rhs, dtype=float))
        self._cholmod.solve(self._factor, b)
        return np.asarray(b).ravel()

    def factor_nonzeros(self) -> int | None:
        # getfactor converts the supernodal factor into a matrix: call it after the timing
        return None if self._factor is None else len(self._cholmod.getfactor(self._factor).V)


_INT32_P = ctypes.POINTER(ctypes.c_int32)
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
_PARDISO_ERRORS = {
    -1: "input inconsistent", -2: "not enough memory", -3: "reordering problem",
    -4: "zero pivot (matrix not positive definite)", -5: "unclassified internal error",
    -7: "diagonal matrix is singular", -8: "32-bit integer overflow", -9: "not enough memory for OOC",
    -10: "error opening OOC files", -11: "read/write error with OOC files",
}


# PARDISO's fill-reducing orderings (iparm[1]). Minimum degree factorises the public datasets (<= 30 000
# unknowns) as fast as METIS nested dissection (torus3D) or 1.6x faster (sphere2500: 314 vs 507 Mflop);
# on the synthetic 10k-200k-vertex graphs METIS needs fewer flops, increasingly so (795 vs 933 Mflop at
# 60 000 unknowns, 86.9 vs 178.7 Gflop at 1.2 million: the factorisation twice as fast). The switch sits
# between the two sizes measured. "metis-blocks" is METIS nested dissection of the graph of 6x6 blocks
# (pymetis), handed to PARDISO as its ordering: a graph 6x smaller than the one PARDISO's own METIS
# orders, so a faster analysis, and 3-15% fewer flops (docs/performance.md); the default from
# the same size when pymetis is installed.
_PARDISO_ORDERINGS = {"minimum-degree": 0, "metis": 2, "metis-blocks": 2}
METIS_FROM_UNKNOWNS = 50_000
BLOCK = 6  # unknowns per pose


def block_nested_dissection(n: int, rows: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """Elimination order of the ``n`` unknowns (entry k: the unknown eliminated k-th) from METIS nested
    dissection of the block graph of a lower CSC pattern of 6x6 blocks.

    Block ``r`` is adjacent to block ``b < r`` when the first column of block column ``b`` holds row
    ``6 r`` (every row of a stored block is, so each block is seen once); each block's six unknowns stay
    together, in order. Any pattern gives a valid permutation; one that is not made of whole 6x6 blocks
    only gets a poorer one. Needs pymetis and ``n`` a positive multiple of 6.
    """
    import pymetis

    if n <= 0 or n % BLOCK:
        raise ValueError(f"block_nested_dissection: {n} unknowns are not whole {BLOCK}x{BLOCK} blocks")
    blocks = n // BLOCK
    starts, ends = indptr[:-1:BLOCK], indptr[1::BLOCK]
    counts = ends - starts
    column = np.repeat(np.arange(blocks), counts)
    # the entries of each block column's first column, gathered without a Python loop
    entry = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(starts, counts)
    row = rows[entry]
    keep = (row % BLOCK == 0) & (row // BLOCK != column)
    lower, upper = row[keep] // BLOCK, column[keep]
    adjacency = sp.csr_matrix((np.ones(2 * lower.size, dtype=np.int8),
                               (np.concatenate([lower, upper]), np.concatenate([upper, lower]))),
                              shape=(blocks, blocks))
    order, _ = pymetis.nested_dissection(pymetis.CSRAdjacency(adjacency.indptr, adjacency.indices))
    return (BLOCK * np.asarray(order, dtype=np.int64)[:, None] + np.arange(BLOCK)).ravel()


class PardisoSolver(SparseSPDSolver):
    """MKL PARDISO on the pattern, matrix type 2 (real symmetric positive definite).

    The lower-triangular CSC arrays are, read as CSR, the *upper* triangle PARDISO
    expects for a symmetric matrix, so they are passed as they are (zero-based,
    ``iparm[34] = 1``); only the value array changes between factorisations.
    """

    name = "pardiso"
    _MTYPE_SPD = 2

    def __init__(self, n: int, rows: np.ndarray, indptr: np.ndarray, count_flops: bool = False,
                 ordering: str = "auto") -> None:
        super().__init__(n, rows, indptr)
        if ordering == "auto":
            ordering = ("minimum-degree" if n < METIS_FROM_UNKNOWNS
                        else "metis-blocks" if n % BLOCK == 0 and _importable("pymetis") else "metis")
        if ordering not in _PARDISO_ORDERINGS:
            raise ValueError(f"unknown PARDISO ordering {ordering!r} "
                             "(expected auto, minimum-degree, metis or metis-blocks)")
        self.ordering = ordering
        library = mkl_runtime()
        if library is None:
            raise ImportError("backend 'pardiso' needs Intel MKL (pip install mkl)")
        self._pardiso = library.pardiso
        self._pardiso.restype = None
        self._set_local = library.MKL_Set_Num_Threads_Local
        self._set_local.restype = ctypes.c_int
        global _PARDISO_RUNTIME
        _PARDISO_RUNTIME = library
        self._ia = np.ascontiguousarray(self.indptr, dtype=np.int32)
        self._ja = np.ascontiguousarray(self.rows, dtype=np.int32)
        if self._ia[-1] != self.rows.size:
            raise ValueError("pattern too large for 32-bit PARDISO indices")
        self._pt = np.zeros(64, dtype=np.int64)  # PARDISO's opaque handle: must start zeroed
        self._iparm = np.zeros(64, dtype=np.int32)
        iparm = self._iparm
        iparm[0] = 1    # the values below, not the defaults
        iparm[1] = _PARDISO_ORDERINGS[ordering]
        iparm[9] = 13   # pivot perturbation 1e-13 (unused for SPD, set as documented)
        iparm[17] = -1  # report nnz(L)
        self._count_flops = count_flops
        iparm[18] = -1 if count_flops else 0  # report the factorisation's Mflop (makes the analysis slower)
        iparm[34] = 1   # zero-based indices
        self._values = np.zeros(self.rows.size)
        self._dummy = np.zeros(1)
        self._perm = np.zeros(1, dtype=np.int32)
        self._analysed = False
        self._factorized = False
        self._threads: int | None = None  # MKL threads of this handle's phases (None: MKL's setting as it is)

    def _use_threads(self) -> None:
        if self._threads is not None:
            self._set_local(ctypes.c_int(self._threads))

    @property
    def threads(self) -> int | None:
        """The MKL threads this handle's phases run on (chosen by the load at its analysis; None: not chosen)."""
        return self._threads

    def _call(self, phase: int, values: np.ndarray, rhs: np.ndarray, out: np.ndarray, columns: int = 1) -> int:
        error = ctypes.c_int32(0)
        self._pardiso(self._pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                      ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(1)),
                      ctypes.byref(ctypes.c_int32(self._MTYPE_SPD)), ctypes.byref(ctypes.c_int32(phase)),
                      ctypes.byref(ctypes.c_int32(self.n)), values.ctypes.data_as(_DOUBLE_P),
                      self._ia.ctypes.data_as(_INT32_P), self._ja.ctypes.data_as(_INT32_P),
                      self._perm.ctypes.data_as(_INT32_P), ctypes.byref(ctypes.c_int32(columns)),
                      self._iparm.ctypes.data_as(_INT32_P), ctypes.byref(ctypes.c_int32(0)),
                      rhs.ctypes.data_as(_DOUBLE_P), out.ctypes.data_as(_DOUBLE_P), ctypes.byref(error))
        return int(error.value)

    def analyse(self, values: np.ndarray) -> None:
        # PARDISO keeps a pointer to the values between phases: hold them in our own array
        np.copyto(self._values, values, casting="same_kind")
        self._factorized = False
        if not self._analysed:
            if self.ordering == "metis-blocks":
                # PARDISO reads the elimination order from perm (the inverse order is legal but near-random:
                # its fill keeps the analysis busy for minutes)
                self._perm = block_nested_dissection(self.n, self.rows, self.indptr).astype(np.int32)
                self._iparm[4] = 1
            # the threads by the load now (core.threads), kept for every phase of this handle: the other handles of
            # the process and its other threads keep theirs (MKL's thread-local setting)
            self._threads = threads.threads_now(_thread_cap())
            self._use_threads()
            code = self._call(11, self._values, self._dummy, self._dummy)
            if code != 0:
                raise ArithmeticError(f"PARDISO analysis failed: {_PARDISO_ERRORS.get(code, code)}")
            self._analysed = True

    def factorize(self, values: np.ndarray) -> None:
        self.analyse(values)
        self._use_threads()
        code = self._call(22, self._values, self._dummy, self._dummy)
        if code != 0:
            raise NotPositiveDefiniteError(f"PARDISO: {_PARDISO_ERRORS.get(code, f'error {code}')}")
        self._factorized = True

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return self.solve_columns(np.asarray(rhs, dtype=float)[:, None])[:, 0]

    def solve_columns(self, rhs: np.ndarray) -> np.ndarray:
        # one call for all columns: PARDISO reads them column-major
        if not self._factorized:
            raise RuntimeError("solve() before a successful factorize()")
        b = np.array(rhs, dtype=float, order="F")
        x = np.empty_like(b, order="F")
        self._use_threads()
        code = self._call(33, self._values, b, x, columns=b.shape[1])
        if code != 0:
            raise ArithmeticError(f"PARDISO solve failed: {_PARDISO_ERRORS.get(code, code)}")
        return x

    def factor_nonzeros(self) -> int | None:
        return int(self._iparm[17]) if self._analysed else None

    def factor_mflop(self) -> int | None:
        """Floating-point operations of one numeric factorisation, in millions (``count_flops=True`` only)."""
        return int(self._iparm[18]) if self._analysed and self._count_flops else None

    def __del__(self) -> None:
        # phase -1 frees PARDISO's internal memory of this handle
        if getattr(self, "_analysed", False):
            try:
                self._call(-1, self._values, self._dummy, self._dummy)
            except (ImportError, TypeError, AttributeError):  # interpreter shutdown: the process frees it
                pass


class DenseCholeskySolver(SparseSPDSolver):
    """The pattern's matrix as a dense array, factorised by LAPACK (``potrf``): the module docstring says when."""

    name = "dense"

    def __init__(self, n: int, rows: np.ndarray, indptr: np.ndarray) -> None:
        super().__init__(n, rows, indptr)
        # entry (r, c) of the lower triangle in a C-ordered matrix is (c, r) of its F-ordered transpose: the
        # upper triangle LAPACK reads in place (no copy into Fortran order)
        self._flat = self.rows * self.n + self.cols
        self._factor: np.ndarray | None = None

    def factorize(self, values: np.ndarray) -> None:
        self._factor = None
        matrix = np.zeros(self.n * self.n)
        matrix[self._flat] = values
        factor, info = _potrf(matrix.reshape(self.n, self.n).T, lower=0, clean=0, overwrite_a=1)
        if info > 0:
            raise NotPositiveDefiniteError(f"dense Cholesky: the leading minor of order {info} is not positive "
                                           "definite")
        if info < 0:
            raise ValueError(f"dense Cholesky: LAPACK potrf's argument {-info} is invalid")
        self._factor = factor

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return self.solve_columns(rhs)

    def solve_columns(self, rhs: np.ndarray) -> np.ndarray:
        """Also a single ``(n,)`` right-hand side (:meth:`solve`)."""
        if self._factor is None:
            raise RuntimeError("solve() before a successful factorize()")
        solution, info = _potrs(self._factor, np.asarray(rhs, dtype=float), lower=0)
        if info != 0:
            raise ValueError(f"dense Cholesky: LAPACK potrs's argument {-info} is invalid")
        return solution

    def factor_nonzeros(self) -> int | None:
        return self.n * (self.n + 1) // 2 if self._factor is not None else None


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
    """A solver for a lower-triangular CSC pattern; ``backend``: ``auto``, ``pardiso``, ``cholmod``, ``splu`` or
    ``dense``."""
    if backend == "dense" or (backend == "auto" and n <= DENSE_UP_TO):
        return DenseCholeskySolver(n, rows, indptr)
    if backend == "auto":
        # the first of available_backends(), without importing cvxopt (10 ms) when MKL is there
        backend = "pardiso" if mkl_runtime() is not None else available_backends()[0]
    if backend == "pardiso":
        return PardisoSolver(n, rows, indptr)
    if backend == "cholmod":
        if not _importable("cvxopt.cholmod"):
            raise ImportError("backend 'cholmod' needs cvxopt (pip install cvxopt)")
        return CholmodSolver(n, rows, indptr)
    if backend == "splu":
        return SuperLUSolver(n, rows, indptr)
    raise ValueError(f"unknown linear solver backend {backend!r} (expected auto, pardiso, cholmod, splu or dense)")
