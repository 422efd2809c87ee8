"""Compiled per-edge kernels of the Gauss-Newton inner loop, with the numpy reference as fallback.

``_kernels.c`` (built by ``setup.py`` as the extension ``pgo_chordal.core.accel._kernels``, loaded here with
:mod:`ctypes`) fuses batched numpy expressions of the solver's hot path and set-up:

* :func:`relative_poses`: ``X_i^-1 X_j`` per edge, gathered from the vertex arrays (``se3.relative``);
* :func:`quadratic_sum`: ``sum_k e_k^T Omega_k e_k`` (the chi2);
* :func:`chordal_normal_blocks`: ``A = J^T Omega J``, ``g = J^T Omega e`` of the chordal error
  (:func:`pgo_chordal.core.chordal_error.normal_blocks`), without forming ``J`` in memory;
* :func:`chordal_retract`: the chordal error's retraction with its re-orthonormalisation
  (:func:`pgo_chordal.core.chordal_error.retract`);
* :func:`standard_retract`: the standard error's retraction (:func:`pgo_chordal.core.standard_error.retract`);
* :func:`standard_chi2_of_relative`: the standard chi2 from the relative poses (what a chordal
  run reports every iteration);
* :func:`chordal_evaluate`: the three above and the chordal residual in one pass (a chordal
  iteration's evaluation of its new estimate);
* :func:`standard_evaluate`: the same for the standard error (relative poses, residual, error
  rotation and quaternion, chi2);
* :func:`rotate_information`: the 12x12 information in each measurement's frame
  (``information.rotate_blocks``, set-up);
* :func:`standard_normal_blocks`: the five per-edge blocks of the standard error
  (``solver._Problem.linear_system_at`` with :func:`pgo_chordal.core.standard_error.jacobians`);
* :func:`assemble_blocks`: the assembly of per-edge blocks into ``H`` and the gradient (what
  ``normal_equations``' sparse scatter operators do, without building them);
* :func:`chordal_normal_assemble`: the chordal blocks and their assembly in one pass;
* :func:`project_information`: the 12x12 information of every edge (``information.py``, set-up);
  :func:`project_information_12d` is :func:`pgo_chordal.core.information.project_information_12d` on it;
* small graphs, dense (compiled only; the general path computes the same): :func:`dense_chordal_initialization`,
  both stages of the chordal initialisation in one call, and :class:`DenseProblem`, a Gauss-Newton iteration in
  one call (the linear system dense, factorised by a Cholesky in C). For a few poses the calls from Python, not
  the arithmetic, are the cost of a run: tens of microseconds a kernel call against a few of arithmetic.

The one dispatch point: every function here runs the compiled code when it is loaded and the numpy
definition otherwise, so callers never ask which (:data:`ACTIVE` is for reports; the dense small-graph path
is compiled only, its callers keep the general path for the rest). Layering: this package imports core's numpy
modules (the definitions, and ``linear_solver`` for MKL's runtime) inside its functions; of them only
``initialization`` imports it (its dense path), besides the solver.

Threads: from :data:`PARALLEL_FROM_EDGES` edges both evaluations, the chordal and standard blocks
and the assembly run on two threads of MKL's own OpenMP runtime (:func:`share_openmp_runtime`, once the
PARDISO backend is in use: :func:`pgo_chordal.core.linear_solver.pardiso_runtime`): the edges in two
halves, the assembly split into diagonal and off-diagonal blocks, while MKL may use two threads and the
load leaves a second core free (:func:`pgo_chordal.core.threads.threads_now`, as for PARDISO's threads).
Each entry of ``H`` is summed in the same order as serially (the same bits); the chi2 is the sum of the
two halves' sums whether or not a second thread runs them.

Why: on a graph of a few thousand edges each numpy call costs little arithmetic but a pass over
MB-sized temporaries (``Omega`` alone is 1.2 kB an edge); fused, an edge's data is read once. The
numpy expressions stay the definition: every function here computes the same thing in numpy when
the extension is not built or ``PGO_CHORDAL_KERNELS=numpy`` is set (``test_kernels.py`` holds the
two to rounding). ``ACTIVE`` says which one runs.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.machinery
import itertools
import os
import warnings
from pathlib import Path

import numpy as np

from pgo_chordal.core import threads

__all__ = ["ACTIVE", "PARALLEL_FROM_EDGES", "DenseProblem", "assemble_blocks", "chordal_evaluate",
           "chordal_normal_assemble", "chordal_normal_blocks", "chordal_retract", "dense_chordal_initialization",
           "project_information", "quadratic_sum", "relative_poses", "rotate_information", "share_openmp_runtime",
           "standard_chi2_of_relative", "standard_evaluate", "standard_normal_blocks", "standard_retract"]


def _load() -> ctypes.CDLL | None:
    if os.environ.get("PGO_CHORDAL_KERNELS", "").lower() == "numpy":
        return None
    here = Path(__file__).resolve().parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = here / f"_kernels{suffix}"
        if path.is_file():
            break
    else:
        return None
    rebuild = "rebuild them (pip install -e . or python setup.py build_ext --inplace). Using the numpy kernels."
    try:
        lib = _bind(ctypes.CDLL(str(path)))
    except (OSError, AttributeError) as exc:
        # a build left over from an older source tree (a missing entry point) would otherwise make the
        # package unimportable; the numpy definitions compute the same
        warnings.warn(f"{path}: compiled kernels not usable ({exc}); {rebuild}", RuntimeWarning, stacklevel=2)
        return None
    source = here / "_kernels.c"
    if source.is_file():  # a source tree or an editable install (an installed package ships the library only)
        built, current = lib.pgo_source_stamp().decode(), source_stamp(source)
        if built != current:
            # same entry points, older code: it would run without complaint and compute what the source no
            # longer says
            warnings.warn(f"{path}: built from another version of {source.name} (stamp {built}, source {current}); "
                          f"{rebuild}", RuntimeWarning, stacklevel=2)
            return None
    return lib


def source_stamp(source: Path) -> str:
    """The first 16 hex digits of the file's sha256: what ``setup.py`` compiles into the library."""
    return hashlib.sha256(source.read_bytes()).hexdigest()[:16]


_ADDRESS_PAIR = ctypes.c_void_p * 2  # the two estimate slots' arrays of struct dense_problem


class _DenseProblemStruct(ctypes.Structure):
    """``struct dense_problem`` of ``_kernels.c`` (:class:`DenseProblem`), field by field."""

    _fields_ = [(name, ctypes.c_int64) for name in ("n", "m", "dim")] + \
        [(name, ctypes.c_void_p) for name in ("edge_i", "edge_j", "free_index", "Z_flat", "omega12", "ZR", "Zt",
                                              "omega6")] + \
        [("g2o_compatible", ctypes.c_int64)] + \
        [(name, ctypes.c_void_p) for name in ("H", "gradient", "dx", "dx_vertex")] + \
        [(name, _ADDRESS_PAIR) for name in ("R", "t", "RA", "tA", "e", "RE", "q")] + \
        [(name, ctypes.c_void_p) for name in ("slow", "bad")]


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    """``lib`` with the signatures of every entry point declared (AttributeError: one is missing)."""
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    lib.pgo_relative_poses.argtypes = [i64, ptr, ptr, ptr, ptr, ptr, ptr]
    lib.pgo_relative_poses.restype = None
    lib.pgo_quadratic_sum.argtypes = [i64, i64, ptr, ptr]
    lib.pgo_quadratic_sum.restype = ctypes.c_double
    lib.pgo_chordal_normal_blocks.argtypes = [i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr]
    lib.pgo_chordal_normal_blocks.restype = None
    lib.pgo_chordal_retract.argtypes = [i64, ptr, ptr, ptr, i64, ptr, ptr, ptr]
    lib.pgo_chordal_retract.restype = i64
    lib.pgo_standard_chi2.argtypes = [i64, ptr, ptr, ptr, ptr, ptr, ptr]
    lib.pgo_standard_chi2.restype = ctypes.c_double
    lib.pgo_chordal_evaluate.argtypes = [i64] + [ptr] * 14 + [i64]
    lib.pgo_chordal_evaluate.restype = ctypes.c_double
    lib.pgo_standard_evaluate.argtypes = [i64] + [ptr] * 13 + [i64]
    lib.pgo_standard_evaluate.restype = ctypes.c_double
    lib.pgo_rotate_information.argtypes = [i64, ptr, ptr, ptr, ptr]
    lib.pgo_rotate_information.restype = None
    dbl = ctypes.c_double
    lib.pgo_canonical_information.argtypes = [i64, ptr, dbl, dbl, dbl, dbl, dbl, ptr, ptr]
    lib.pgo_canonical_information.restype = i64
    lib.pgo_project_information.argtypes = [i64, ptr, ptr, dbl, dbl, dbl, dbl, dbl, ptr, ptr]
    lib.pgo_project_information.restype = i64
    lib.pgo_assemble_blocks.argtypes = [i64] + [ptr] * 14 + [i64]
    lib.pgo_assemble_blocks.restype = None
    lib.pgo_chordal_normal_assemble.argtypes = [i64] + [ptr] * 16 + [i64]
    lib.pgo_chordal_normal_assemble.restype = None
    lib.pgo_set_parallel.argtypes = [ptr, ptr, ptr]
    lib.pgo_set_parallel.restype = None
    lib.pgo_standard_normal_blocks.argtypes = [i64] + [ptr] * 11 + [i64]
    lib.pgo_standard_normal_blocks.restype = None
    lib.pgo_standard_retract.argtypes = [i64, ptr, ptr, ptr, i64, ptr, ptr]
    lib.pgo_standard_retract.restype = None
    lib.pgo_indices_outside.argtypes = [i64, ptr, i64]
    lib.pgo_indices_outside.restype = i64
    lib.pgo_dense_chordal_initialization.argtypes = [i64, i64] + [ptr] * 3 + [i64] + [ptr] * 7
    lib.pgo_dense_chordal_initialization.restype = i64
    lib.pgo_dense_problem_size.argtypes = []
    lib.pgo_dense_problem_size.restype = i64
    lib.pgo_dense_evaluate.argtypes = [ptr, i64, i64, ptr]
    lib.pgo_dense_evaluate.restype = i64
    lib.pgo_dense_step.argtypes = [ptr, i64, i64, dbl, ptr]
    lib.pgo_dense_step.restype = i64
    if lib.pgo_dense_problem_size() != ctypes.sizeof(_DenseProblemStruct):
        raise AttributeError("pgo_dense_problem: the C layout differs from _DenseProblemStruct")
    lib.pgo_source_stamp.argtypes = []
    lib.pgo_source_stamp.restype = ctypes.c_char_p
    return lib


_LIB = _load()
ACTIVE = "compiled" if _LIB is not None else "numpy"
"""``"compiled"`` when ``_kernels.c`` is used, ``"numpy"`` when the fallback is."""


# Edges from which the parallel kernels (module docstring) use two threads: a parallel region costs a few
# microseconds, and below this the halves are too short to gain
PARALLEL_FROM_EDGES = 1000
_THREADS_LIBRARY: ctypes.CDLL | None = None  # MKL's runtime, asked how many threads it may use
_THREADS_REFUSED: ctypes.CDLL | None = None  # a runtime that is not libiomp5 (asked once)


def share_openmp_runtime(mkl: ctypes.CDLL) -> bool:
    """Run the parallel kernels' two halves on the OpenMP runtime of ``mkl`` (``mkl_rt``) when it is libiomp5.

    After every PARDISO call MKL's worker thread spins on the other core (``KMP_BLOCKTIME``) waiting for its
    next parallel region; a thread of our own would share that core with it, a region on the same runtime
    starts on it at once. The kernels use two threads while MKL may use two or more (``MKL_NUM_THREADS``,
    ``set_mkl_threads``: one thread keeps them serial) and the load leaves a core free. Returns whether the
    runtime was found (not with MKL's GNU or sequential threading layers: the kernels then run serially, with
    the same results). Idempotent.
    """
    global _THREADS_LIBRARY, _THREADS_REFUSED
    if _LIB is None:
        return False
    if _THREADS_LIBRARY is not None:
        return True
    mkl.MKL_Get_Max_Threads.restype = ctypes.c_int
    mkl.MKL_Get_Max_Threads()  # loads MKL's threading layer
    try:
        omp = ctypes.CDLL("libiomp5.so", mode=os.RTLD_NOLOAD)
        entry = [ctypes.cast(getattr(omp, name), ctypes.c_void_p).value
                 for name in ("GOMP_parallel", "omp_get_thread_num", "omp_get_num_threads")]
    except (OSError, AttributeError):
        _THREADS_REFUSED = mkl
        return False
    _LIB.pgo_set_parallel(*entry)
    _THREADS_LIBRARY = mkl
    return True


def _parallel(m: int) -> int:
    """1 when an ``m``-edge kernel should run its halves on two threads (on PARDISO's runtime, once it is in use)."""
    if m < PARALLEL_FROM_EDGES:
        return 0
    if _THREADS_LIBRARY is None:
        from pgo_chordal.core.linear_solver import pardiso_runtime

        runtime = pardiso_runtime()
        if runtime is None or runtime is _THREADS_REFUSED or not share_openmp_runtime(runtime):
            return 0
    if _THREADS_LIBRARY.MKL_Get_Max_Threads() < 2:
        return 0
    # the load decides as it does for PARDISO's threads: a second half waiting for a core another process keeps
    # busy makes the kernel slower than one thread would
    chosen = threads.threads_now(None)
    return int(chosen is None or chosen >= 2)


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _i64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def _address(array: np.ndarray) -> int:
    """The address of a contiguous array's data: a buffer export (a quarter of ``array.ctypes.data``'s cost,
    which adds up over a dozen arguments a call on a small graph); read-only or empty arrays have none."""
    try:
        return ctypes.addressof(ctypes.c_char.from_buffer(array))
    except (TypeError, ValueError):
        return array.ctypes.data


def _shapes(name: str, **arrays: tuple[np.ndarray, tuple]) -> None:
    """Raise ValueError unless every array has its shape (``-1``: any): C reads past a wrong one, numpy would raise."""
    for label, (array, shape) in arrays.items():
        got = array.shape
        if got == shape:
            continue
        if len(got) == len(shape):
            for want, size in zip(shape, got):
                if want != -1 and want != size:
                    break
            else:
                continue
        raise ValueError(f"kernels.{name}: {label} has shape {array.shape}, expected {shape}")


def _indices(name: str, n: int, *indices: np.ndarray) -> None:
    """Raise ValueError unless every (contiguous int64) index lies in ``[0, n)``."""
    for index in indices:
        if index.size and _LIB.pgo_indices_outside(index.size, _address(index), n):
            raise ValueError(f"kernels.{name}: an index is outside [0, {n})")


def relative_poses(R: np.ndarray, t: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray,
                   use_compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(R_i^T R_j (M,3,3), R_i^T (t_j - t_i) (M,3))`` of vertex poses ``R (N,3,3)``, ``t (N,3)``."""
    m = len(edge_i)
    if _LIB is None or not use_compiled:
        Rit = np.swapaxes(R[edge_i], -1, -2)
        return Rit @ R[edge_j], (Rit @ (t[edge_j] - t[edge_i])[..., None])[..., 0]
    R, t, edge_i, edge_j = _f64(R), _f64(t), _i64(edge_i), _i64(edge_j)
    _shapes("relative_poses", R=(R, (-1, 3, 3)), t=(t, (R.shape[0], 3)), edge_j=(edge_j, (m,)))
    _indices("relative_poses", R.shape[0], edge_i, edge_j)
    RA, tA = np.empty((m, 3, 3)), np.empty((m, 3))
    _LIB.pgo_relative_poses(m, _address(edge_i), _address(edge_j), _address(R), _address(t),
                            _address(RA), _address(tA))
    return RA, tA


def quadratic_sum(e: np.ndarray, information: np.ndarray, use_compiled: bool = True) -> float:
    """``sum_k e_k^T Omega_k e_k`` of ``e (M,D)``, ``information (M,D,D)``."""
    if _LIB is None or not use_compiled:
        # batched mat-vecs, no BLAS dot: OpenBLAS threads a long ddot, and its spinning threads then slow a
        # loaded 2-core machine
        return float(np.sum((information @ e[..., None])[..., 0] * e))
    e, information = _f64(e), _f64(information)
    _shapes("quadratic_sum", e=(e, (-1, -1)), information=(information, (e.shape[0], e.shape[1], e.shape[1])))
    return float(_LIB.pgo_quadratic_sum(e.shape[0], e.shape[1], _address(e), _address(information)))


def chordal_normal_blocks(R: np.ndarray, t: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray, e: np.ndarray,
                          information: np.ndarray, use_compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pgo_chordal.core.chordal_error.normal_blocks` at ``X_i = (R, t)[edge_i]``, ``X_j = (R, t)[edge_j]``.

    ``A (M,6,6)`` is exactly symmetric here (its upper triangle mirrored), the numpy product only up to
    rounding.
    """
    m = len(edge_i)
    if _LIB is None or not use_compiled:
        from pgo_chordal.core.chordal_error import normal_blocks

        return normal_blocks(R[edge_i], R[edge_j], t[edge_j], e, information)
    R, t, edge_i, edge_j, e, information = _f64(R), _f64(t), _i64(edge_i), _i64(edge_j), _f64(e), _f64(information)
    _shapes("chordal_normal_blocks", R=(R, (-1, 3, 3)), t=(t, (R.shape[0], 3)), edge_j=(edge_j, (m,)),
            e=(e, (m, 12)), information=(information, (m, 12, 12)))
    _indices("chordal_normal_blocks", R.shape[0], edge_i, edge_j)
    A, g = np.empty((m, 6, 6)), np.empty((m, 6))
    _LIB.pgo_chordal_normal_blocks(m, _address(edge_i), _address(edge_j), _address(R), _address(t),
                                   _address(e), _address(information), _address(A), _address(g))
    return A, g


def chordal_retract(R: np.ndarray, t: np.ndarray, dx: np.ndarray, max_iterations: int = 3,
                    use_compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pgo_chordal.core.chordal_error.retract`; a matrix the Newton steps do not make orthonormal (or
    with ``det <= 0``) is projected with the SVD, as there."""
    from pgo_chordal.core.chordal_error import retract
    from pgo_chordal.core.se3 import ev2t, project_to_so3

    if _LIB is None or not use_compiled:
        return retract(R, t, dx)
    R, t, dx = _f64(R), _f64(t), _f64(dx)
    n = R.shape[0]
    _shapes("chordal_retract", R=(R, (-1, 3, 3)), t=(t, (n, 3)), dx=(dx, (n, 6)))
    R_out, t_out, bad = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty(n, dtype=np.uint8)
    flagged = _LIB.pgo_chordal_retract(n, _address(R), _address(t), _address(dx), max_iterations,
                                       _address(R_out), _address(t_out), _address(bad))
    if flagged:
        bad = bad.astype(bool)
        R_out[bad] = project_to_so3(ev2t(dx[bad])[0] @ R[bad])
    return R_out, t_out


def standard_retract(R: np.ndarray, t: np.ndarray, dx: np.ndarray, g2o_compatible: bool = False,
                     use_compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pgo_chordal.core.standard_error.retract`, ``X <- X v2t_quat(dx)``."""
    if _LIB is None or not use_compiled:
        from pgo_chordal.core.standard_error import retract

        return retract(R, t, dx, g2o_compatible)
    R, t, dx = _f64(R), _f64(t), _f64(dx)
    n = R.shape[0]
    _shapes("standard_retract", R=(R, (-1, 3, 3)), t=(t, (n, 3)), dx=(dx, (n, 6)))
    R_out, t_out = np.empty((n, 3, 3)), np.empty((n, 3))
    _LIB.pgo_standard_retract(n, _address(R), _address(t), _address(dx), int(g2o_compatible), _address(R_out),
                              _address(t_out))
    return R_out, t_out


def standard_chi2_of_relative(RA: np.ndarray, tA: np.ndarray, ZR: np.ndarray, Zt: np.ndarray,
                              information: np.ndarray, use_compiled: bool = True) -> float:
    """The standard chi2 ``sum e^T Omega e``, ``e = standard_error.relative_residuals(RA, tA, ZR^T, Zt)[0]``."""
    from pgo_chordal.core.standard_error import relative_residuals

    if _LIB is None or not use_compiled:
        e = relative_residuals(RA, tA, np.swapaxes(ZR, -1, -2), Zt)[0]
        return quadratic_sum(e, information, use_compiled=False)
    RA, tA, ZR, Zt, information = _f64(RA), _f64(tA), _f64(ZR), _f64(Zt), _f64(information)
    m = RA.shape[0]
    _shapes("standard_chi2_of_relative", RA=(RA, (-1, 3, 3)), tA=(tA, (m, 3)), ZR=(ZR, (m, 3, 3)), Zt=(Zt, (m, 3)),
            information=(information, (m, 6, 6)))
    slow = np.empty(RA.shape[0], dtype=np.uint8)
    total = _LIB.pgo_standard_chi2(RA.shape[0], _address(RA), _address(tA), _address(ZR), _address(Zt),
                                   _address(information), _address(slow))
    return total + _slow_standard_chi2(slow, RA, tA, ZR, Zt, information)


def _slow_standard_chi2(slow: np.ndarray, RA, tA, ZR, Zt, information) -> float:
    """The standard chi2 of the edges the C code flagged (error rotations of 120 degrees or more): the
    general quaternion routine."""
    from pgo_chordal.core.standard_error import relative_residuals

    if not slow.any():
        return 0.0
    k = slow.astype(bool)
    e = relative_residuals(RA[k], tA[k], np.swapaxes(ZR[k], -1, -2), Zt[k])[0]
    return quadratic_sum(e, information[k], use_compiled=False)


def chordal_evaluate(R: np.ndarray, t: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray, Z_flat: np.ndarray,
                     information_12d: np.ndarray, ZR: np.ndarray, Zt: np.ndarray, information_6d: np.ndarray,
                     use_compiled: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """``(RA, tA, e, chordal chi2, standard chi2)`` at the vertex poses ``R (N,3,3)``, ``t (N,3)``.

    :func:`relative_poses`, the chordal residual ``flatten(RA, tA) - Z_flat``
    (:func:`pgo_chordal.core.chordal_error.relative_residuals`), its chi2 with ``information_12d`` and
    :func:`standard_chi2_of_relative` with ``information_6d``: what a chordal iteration evaluates at a new
    estimate, compiled as one pass over the edges.
    """
    from pgo_chordal.core.chordal_error import relative_residuals

    if _LIB is None or not use_compiled:
        RA, tA = relative_poses(R, t, edge_i, edge_j, use_compiled=False)
        e = relative_residuals(RA, tA, Z_flat)
        return (RA, tA, e, quadratic_sum(e, information_12d, use_compiled=False),
                standard_chi2_of_relative(RA, tA, ZR, Zt, information_6d, use_compiled=False))
    R, t, edge_i, edge_j, Z_flat = _f64(R), _f64(t), _i64(edge_i), _i64(edge_j), _f64(Z_flat)
    information_12d, ZR, Zt, information_6d = _f64(information_12d), _f64(ZR), _f64(Zt), _f64(information_6d)
    m = edge_i.shape[0]
    _shapes("chordal_evaluate", R=(R, (-1, 3, 3)), t=(t, (R.shape[0], 3)), edge_j=(edge_j, (m,)),
            Z_flat=(Z_flat, (m, 12)), information_12d=(information_12d, (m, 12, 12)), ZR=(ZR, (m, 3, 3)),
            Zt=(Zt, (m, 3)), information_6d=(information_6d, (m, 6, 6)))
    _indices("chordal_evaluate", R.shape[0], edge_i, edge_j)
    RA, tA, e, slow = np.empty((m, 3, 3)), np.empty((m, 3)), np.empty((m, 12)), np.empty(m, dtype=np.uint8)
    standard = np.zeros(1)
    chordal = _LIB.pgo_chordal_evaluate(m, *(_address(x) for x in (edge_i, edge_j, R, t, Z_flat, information_12d,
                                                                      ZR, Zt, information_6d, RA, tA, e, slow,
                                                                      standard)), _parallel(m))
    return RA, tA, e, float(chordal), float(standard[0] + _slow_standard_chi2(slow, RA, tA, ZR, Zt, information_6d))


def standard_evaluate(R: np.ndarray, t: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray, ZR: np.ndarray,
                      Zt: np.ndarray, information: np.ndarray, use_compiled: bool = True) -> tuple:
    """``(RA, tA, e, R_E, q_E, chi2)`` of the standard error at the vertex poses ``R (N,3,3)``, ``t (N,3)``.

    :func:`relative_poses`, :func:`pgo_chordal.core.standard_error.relative_residuals` (with ``Z_R^T``) and the
    chi2 ``sum e^T Omega e``: what a standard iteration evaluates at a new estimate, compiled as one pass.
    Error rotations of 120 degrees or more (``trace(R_E) <= 0``) get their quaternion from the general
    routine, as in numpy.
    """
    from pgo_chordal.core.standard_error import relative_residuals

    m = len(edge_i)
    if _LIB is None or not use_compiled:
        RA, tA = relative_poses(R, t, edge_i, edge_j, use_compiled=False)
        e, RE, q = relative_residuals(RA, tA, np.swapaxes(ZR, -1, -2), Zt)
        return RA, tA, e, RE, q, quadratic_sum(e, information, use_compiled=False)
    R, t, edge_i, edge_j, ZR, Zt, information = (_f64(R), _f64(t), _i64(edge_i), _i64(edge_j), _f64(ZR), _f64(Zt),
                                                 _f64(information))
    _shapes("standard_evaluate", R=(R, (-1, 3, 3)), t=(t, (R.shape[0], 3)), edge_j=(edge_j, (m,)),
            ZR=(ZR, (m, 3, 3)), Zt=(Zt, (m, 3)), information=(information, (m, 6, 6)))
    _indices("standard_evaluate", R.shape[0], edge_i, edge_j)
    RA, tA, e, RE, q = np.empty((m, 3, 3)), np.empty((m, 3)), np.empty((m, 6)), np.empty((m, 3, 3)), np.empty((m, 4))
    slow = np.empty(m, dtype=np.uint8)
    chi2 = _LIB.pgo_standard_evaluate(m, *(_address(x) for x in (edge_i, edge_j, R, t, ZR, Zt, information, RA, tA,
                                                                    e, RE, q, slow)), _parallel(m))
    if slow.any():
        k = slow.astype(bool)
        e[k], RE[k], q[k] = relative_residuals(RA[k], tA[k], np.swapaxes(ZR[k], -1, -2), Zt[k])
        chi2 += quadratic_sum(e[k], information[k], use_compiled=False)
    return RA, tA, e, RE, q, float(chi2)


def rotate_information(omega0: np.ndarray, index: np.ndarray, R: np.ndarray, use_compiled: bool = True) -> np.ndarray:
    """``K_k omega0[index_k] K_k^T``, ``K_k = blockdiag(R_k x4)``; ``omega0 (U,12,12)``, ``R (M,3,3)``."""
    if _LIB is None or not use_compiled:
        from pgo_chordal.core.information import rotate_blocks

        return rotate_blocks(omega0[index], R)
    omega0, index, R = _f64(omega0), _i64(index), _f64(R)
    _shapes("rotate_information", omega0=(omega0, (-1, 12, 12)), index=(index, (-1,)), R=(R, (index.shape[0], 3, 3)))
    _indices("rotate_information", omega0.shape[0], index)
    out = np.empty((R.shape[0], 12, 12))
    _LIB.pgo_rotate_information(R.shape[0], _address(index), _address(omega0), _address(R), _address(out))
    return out


@functools.cache
def _unscented_constants() -> tuple[float, float, float]:
    """``(n + lambda, w_c[0], w_c[1])`` of the 6-D unscented transform (``information.unscented_weights``), as
    ``pgo_project_information`` takes them."""
    from pgo_chordal.core import information as info

    n = 6
    _, w_c = info.unscented_weights(n)
    return n + info.UNSCENTED_ALPHA**2 * n, float(w_c[0]), float(w_c[1])


def project_information(distinct: np.ndarray, index: np.ndarray, R: np.ndarray, epsilon,
                        use_compiled: bool = True) -> np.ndarray:
    """``K_k Omega_bar(I; distinct[index_k]) K_k^T`` ``(M,12,12)``: the 12x12 information of every edge.

    ``distinct (U,6,6)`` standard informations, ``index (M,)`` into them, ``R (M,3,3)`` the measurements'
    rotations (``K_k = blockdiag(R_k x4)``). numpy: :func:`pgo_chordal.core.information.canonical_information_12d`
    once per distinct information, then the rotation. Compiled: the same per information, with the two
    6x6 eigendecompositions by Jacobi rotations; when most edges have their own information it runs per
    edge, so no ``(M,12,12)`` canonical stack is allocated (page faults are the set-up's main cost). A
    covariance the C code finds not positive definite sends the call down the numpy path, which names it.
    """
    from pgo_chordal.core import information as info

    if _LIB is not None and use_compiled:
        distinct, index, R = _f64(distinct), _i64(index), _f64(R)
        m = index.shape[0]
        _shapes("project_information", distinct=(distinct, (-1, 6, 6)), R=(R, (m, 3, 3)))
        _indices("project_information", distinct.shape[0], index)
        # the C code's encoding: a negative epsilon is a relative one's factor
        floor = -epsilon.factor if isinstance(epsilon, info.RelativeEpsilon) else float(epsilon)
        constants = (floor, info.FLOOR_RELATIVE_TOLERANCE, *_unscented_constants())
        out = np.empty((m, 12, 12))
        if 2 * distinct.shape[0] > m:
            per_edge = np.ascontiguousarray(distinct[index])
            failed = np.empty(m, dtype=np.uint8)
            failures = _LIB.pgo_project_information(m, _address(per_edge), _address(R), *constants,
                                                    _address(out), _address(failed))
        else:
            omega0 = np.empty((distinct.shape[0], 12, 12))
            failed = np.empty(distinct.shape[0], dtype=np.uint8)
            failures = _LIB.pgo_canonical_information(distinct.shape[0], _address(distinct), *constants,
                                                      _address(omega0), _address(failed))
            if not failures:
                _LIB.pgo_rotate_information(m, _address(index), _address(omega0), _address(R), _address(out))
        if not failures:
            return out
    return rotate_information(info.canonical_information_12d(distinct, epsilon), index, R, use_compiled=False)


def assemble_blocks(a: np.ndarray, b: np.ndarray, off: np.ndarray, transposed: np.ndarray, diag_start: np.ndarray,
                    off_start: np.ndarray, H_ii: np.ndarray, H_jj: np.ndarray, H_ij: np.ndarray, g_i: np.ndarray,
                    g_j: np.ndarray, signs: np.ndarray, values: np.ndarray, gradient: np.ndarray) -> None:
    """Add the per-edge blocks into ``H``'s lower CSC ``values`` and the ``gradient``; compiled path only.

    What :class:`pgo_chordal.core.normal_equations.NormalEquationsPattern`'s sparse operators do on the numpy path,
    from its per-edge block indices ``a``, ``b``, ``off``, ``transposed`` and per-block column starts (its
    ``_edge_*``, ``_diag_start``, ``_off_start``: in range by construction, not scanned on every call) instead
    of 108 per-entry targets an edge. ``signs``: of ``H_ii, H_jj, H_ij, g_i, g_j``.
    """
    if _LIB is None:
        raise RuntimeError("assemble_blocks needs the compiled kernels (the numpy path uses sparse operators)")
    m = a.shape[0]
    indices = _block_index_arguments("assemble_blocks", (a, b, off, transposed, diag_start, off_start), m)
    H_ii, H_jj, H_ij, g_i, g_j, signs = _f64(H_ii), _f64(H_jj), _f64(H_ij), _f64(g_i), _f64(g_j), _f64(signs)
    _shapes("assemble_blocks", H_ii=(H_ii, (m, 6, 6)), H_jj=(H_jj, (m, 6, 6)), H_ij=(H_ij, (m, 6, 6)),
            g_i=(g_i, (m, 6)), g_j=(g_j, (m, 6)), signs=(signs, (5,)))
    for label, out in (("values", values), ("gradient", gradient)):
        if not (out.flags.c_contiguous and out.dtype == np.float64):
            raise ValueError(f"assemble_blocks: {label} must be a contiguous float64 array")
    _LIB.pgo_assemble_blocks(m, *(_address(x) for x in (*indices, H_ii, H_jj, H_ij, g_i, g_j, signs, values,
                                                           gradient)), _parallel(m))


def _block_index_arguments(name: str, block_indices: tuple, m: int) -> tuple[np.ndarray, ...]:
    """``NormalEquationsPattern.block_indices`` as the C assembly reads them, shapes checked."""
    a, b, off, transposed, diag_start, off_start = block_indices
    a, b, off, diag_start, off_start = _i64(a), _i64(b), _i64(off), _i64(diag_start), _i64(off_start)
    transposed = np.ascontiguousarray(transposed, dtype=np.uint8)
    _shapes(name, a=(a, (m,)), b=(b, (m,)), off=(off, (m,)), transposed=(transposed, (m,)),
            diag_start=(diag_start, (-1, 6)), off_start=(off_start, (-1, 6)))
    return a, b, off, transposed, diag_start, off_start


def chordal_normal_assemble(R: np.ndarray, t: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray, e: np.ndarray,
                            information: np.ndarray, block_indices: tuple, nnz: int, dim: int
                            ) -> tuple[np.ndarray, np.ndarray]:
    """``(H lower CSC values, gradient)`` of the chordal error: :func:`chordal_normal_blocks` and
    :func:`assemble_blocks` in one compiled pass (the same bits), without the ``(M,6,6)`` stack of ``A``.

    ``block_indices``: :attr:`pgo_chordal.core.normal_equations.NormalEquationsPattern.block_indices`; ``nnz``,
    ``dim``: its ``nnz_lower`` and ``dim``. Compiled path only (the numpy path assembles with the pattern's
    sparse operators).
    """
    if _LIB is None:
        raise RuntimeError("chordal_normal_assemble needs the compiled kernels")
    m = len(edge_i)
    R, t, edge_i, edge_j, e, information = _f64(R), _f64(t), _i64(edge_i), _i64(edge_j), _f64(e), _f64(information)
    _shapes("chordal_normal_assemble", R=(R, (-1, 3, 3)), t=(t, (R.shape[0], 3)), edge_j=(edge_j, (m,)),
            e=(e, (m, 12)), information=(information, (m, 12, 12)))
    _indices("chordal_normal_assemble", R.shape[0], edge_i, edge_j)
    indices = _block_index_arguments("chordal_normal_assemble", block_indices, m)
    _shapes("chordal_normal_assemble", diag_start=(indices[4], (dim // 6, 6)))
    values, gradient = np.zeros(nnz), np.zeros(dim)
    parallel = _parallel(m)
    # the per-edge blocks between the two parallel steps (serially they go straight into H)
    A, g = (np.empty((m, 6, 6)), np.empty((m, 6))) if parallel else (np.empty(0), np.empty(0))
    _LIB.pgo_chordal_normal_assemble(m, *(_address(x) for x in (edge_i, edge_j, R, t, e, information, *indices,
                                                                   values, gradient, A, g)), parallel)
    return values, gradient


def standard_normal_blocks(tA: np.ndarray, RE: np.ndarray, q: np.ndarray, ZR: np.ndarray, information: np.ndarray,
                           e: np.ndarray, use_compiled: bool = True) -> tuple[np.ndarray, ...]:
    """``(H_ii, H_jj, H_ij (M,6,6), g_i, g_j (M,6))`` of the standard error at ``t_A``, ``R_E``, ``q_E``."""
    if _LIB is None or not use_compiled:
        from pgo_chordal.core.standard_error import jacobians

        Ji, Jj = jacobians(tA, RE, q, np.swapaxes(ZR, -1, -2))
        OJi, OJj = information @ Ji, information @ Jj
        Jit, Jjt = np.swapaxes(Ji, 1, 2), np.swapaxes(Jj, 1, 2)
        return (Jit @ OJi, Jjt @ OJj, Jit @ OJj, (e[:, None, :] @ OJi)[:, 0], (e[:, None, :] @ OJj)[:, 0])
    tA, RE, q, ZR, information, e = _f64(tA), _f64(RE), _f64(q), _f64(ZR), _f64(information), _f64(e)
    m = tA.shape[0]
    _shapes("standard_normal_blocks", tA=(tA, (-1, 3)), RE=(RE, (m, 3, 3)), q=(q, (m, 4)), ZR=(ZR, (m, 3, 3)),
            information=(information, (m, 6, 6)), e=(e, (m, 6)))
    out = [np.empty((m, 6, 6)) for _ in range(3)] + [np.empty((m, 6)) for _ in range(2)]
    _LIB.pgo_standard_normal_blocks(m, _address(tA), _address(RE), _address(q), _address(ZR),
                                    _address(information), _address(e), *(_address(a) for a in out), _parallel(m))
    return tuple(out)


def project_information_12d(ZR: np.ndarray, Zt: np.ndarray, information_6d: np.ndarray, epsilon) -> np.ndarray:
    """:func:`pgo_chordal.core.information.project_information_12d`, compiled when it is built."""
    from pgo_chordal.core.information import distinct_informations

    ZR, distinct, index = distinct_informations(ZR, Zt, information_6d, epsilon)
    return project_information(distinct, index, ZR, epsilon)


def assemble(pattern, H_ii: np.ndarray, H_jj: np.ndarray, H_ij: np.ndarray, g_i: np.ndarray,
             g_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`pgo_chordal.core.normal_equations.NormalEquationsPattern.assemble`, compiled when it is built."""
    if _LIB is None:
        return pattern.assemble(H_ii, H_jj, H_ij, g_i, g_j)
    values, gradient = np.zeros(pattern.nnz_lower), np.zeros(pattern.dim)
    assemble_blocks(*pattern.block_indices, H_ii, H_jj, H_ij, g_i, g_j, _PLUS_SIGNS, values, gradient)
    return values, gradient


def assemble_symmetric_pair(pattern, A: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`pgo_chordal.core.normal_equations.NormalEquationsPattern.assemble_symmetric_pair`, compiled when built."""
    if _LIB is None:
        return pattern.assemble_symmetric_pair(A, g)
    values, gradient = np.zeros(pattern.nnz_lower), np.zeros(pattern.dim)
    assemble_blocks(*pattern.block_indices, A, A, A, g, g, _PAIR_SIGNS, values, gradient)
    return values, gradient


def chordal_linear_system(pattern, R: np.ndarray, t: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray,
                          e: np.ndarray, information: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(H lower CSC values, gradient)`` of the chordal error: one fused pass compiled, blocks + assembly in numpy."""
    if _LIB is None:
        return pattern.assemble_symmetric_pair(*chordal_normal_blocks(R, t, edge_i, edge_j, e, information))
    return chordal_normal_assemble(R, t, edge_i, edge_j, e, information, pattern.block_indices, pattern.nnz_lower,
                                   pattern.dim)


# signs of (H_ii, H_jj, H_ij, g_i, g_j) in the assembly: separate blocks; one block A with J_i = -J_j
_PLUS_SIGNS = np.ones(5)
_PAIR_SIGNS = np.array([1.0, 1.0, -1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------------------- small graphs, dense
DENSE_NOT_POSITIVE_DEFINITE, DENSE_GENERAL, DENSE_NOT_FINITE = 1, 2, 3
"""Return codes of :meth:`DenseProblem.step` other than 0 (``_kernels.c``: ``DENSE_*``)."""


def dense_chordal_initialization(edge_i: np.ndarray, edge_j: np.ndarray, free_index: np.ndarray, num_free: int,
                                 ZR: np.ndarray, Zt: np.ndarray, information: np.ndarray, R: np.ndarray,
                                 t: np.ndarray) -> tuple[int, int] | None:
    """Both stages of :func:`pgo_chordal.core.initialization.chordal_initialization` on dense ``3F x 3F`` systems,
    writing the free vertices' poses into ``R (N,3,3)``, ``t (N,3)`` (contiguous float64; the held ones are read).

    ``free_index (N,)``: each free vertex's place among the ``num_free`` (-1: held). Returns ``(code, order)``:
    code 0 done; 1 / 2 the rotation / translation system is not positive definite (``order``: LAPACK potrf's
    info); 3 a relaxed rotation has no positive-determinant polar factor by Newton's iteration (``R``, ``t`` partly
    written: the numpy path, with its SVD, is the caller's). ``None`` without the compiled kernels.
    """
    if _LIB is None:
        return None
    n, m = R.shape[0], edge_i.shape[0]
    edge_i, edge_j, free_index = _i64(edge_i), _i64(edge_j), _i64(free_index)
    ZR, Zt, information = _f64(ZR), _f64(Zt), _f64(information)
    _shapes("dense_chordal_initialization", R=(R, (n, 3, 3)), t=(t, (n, 3)), edge_j=(edge_j, (m,)),
            free_index=(free_index, (n,)), ZR=(ZR, (m, 3, 3)), Zt=(Zt, (m, 3)), information=(information, (m, 6, 6)))
    for label, out in (("R", R), ("t", t)):
        if not (out.flags.c_contiguous and out.dtype == np.float64 and out.flags.writeable):
            raise ValueError(f"dense_chordal_initialization: {label} must be a writable contiguous float64 array")
    _indices("dense_chordal_initialization", n, edge_i, edge_j)
    _indices("dense_chordal_initialization", num_free, free_index[free_index >= 0])
    dim = 3 * num_free
    work, order = np.empty(dim * dim + 3 * dim), np.zeros(1, dtype=np.int64)
    code = _LIB.pgo_dense_chordal_initialization(n, m, _address(edge_i), _address(edge_j), _address(free_index),
                                                 num_free, _address(ZR), _address(Zt), _address(information),
                                                 _address(R), _address(t), _address(work), _address(order))
    return int(code), int(order[0])


class DenseProblem:
    """A small graph's Gauss-Newton iterations on dense normal equations, each one C call (``pgo_dense_step``).

    What :class:`pgo_chordal.core.solver.Optimizer` runs when the free vertices' unknowns fit a dense system
    (``solver._run_dense``): the same linearisation, assembly, retraction and evaluation as the general path's
    kernels, with the system dense and factorised by a Cholesky in C, and no array crossing into Python between
    iterations. The estimate lives in two slots: :meth:`step` writes the one :meth:`accept` then makes current.

    ``free_index (N,)``: each free vertex's place (-1: held, its increment zero). Built per topology; the
    measurements and information are copied in by every run's :meth:`start`. Compiled kernels only.
    """

    def __init__(self, edge_i: np.ndarray, edge_j: np.ndarray, free_index: np.ndarray, num_free: int,
                 g2o_compatible: bool = False) -> None:
        if _LIB is None:
            raise RuntimeError("DenseProblem needs the compiled kernels")
        n, m = free_index.shape[0], edge_i.shape[0]
        _shapes("DenseProblem", edge_j=(edge_j, (m,)))
        integers = np.concatenate([_i64(edge_i), _i64(edge_j), _i64(free_index)])
        _indices("DenseProblem", n, integers[:2 * m])
        _indices("DenseProblem", num_free, integers[2 * m:][integers[2 * m:] >= 0])
        dim = 6 * num_free
        # one buffer for every float array, in the struct's order: one address to take, the others offsets
        shared = (12 * m, 9 * m, 3 * m, 36 * m, dim * dim, dim, dim, 6 * n)  # Z_flat, ZR, Zt, omega6, H, ..
        per_slot = (9 * n, 3 * n, 9 * m, 3 * m, 12 * m, 9 * m, 4 * m)  # R, t, RA, tA, e, RE, q
        offsets = list(itertools.accumulate((*shared, *per_slot, *per_slot), initial=0))
        self._buffer = np.empty(offsets[-1])
        self._flags = np.zeros(m + n, dtype=np.uint8)
        self._integers = integers
        base, integer_base, flags_base = _address(self._buffer), _address(integers), _address(self._flags)
        at = [base + 8 * offset for offset in offsets]
        pairs = [_ADDRESS_PAIR(at[8 + k], at[15 + k]) for k in range(7)]
        self._struct = _DenseProblemStruct(n, m, dim, integer_base, integer_base + 8 * m, integer_base + 16 * m,
                                           at[0], None, at[1], at[2], at[3], int(g2o_compatible), *at[4:8],
                                           *pairs, flags_base, flags_base + m)
        self._struct_address = ctypes.addressof(self._struct)
        buffer = self._buffer
        self._measurements = buffer[:offsets[4]]  # Z_flat, ZR, Zt, omega6: each run's start copies them in
        self._measurement_offsets = offsets[:5]
        self._R = [buffer[offsets[8 + 7 * s]:offsets[9 + 7 * s]].reshape(n, 3, 3) for s in (0, 1)]
        self._t = [buffer[offsets[9 + 7 * s]:offsets[10 + 7 * s]].reshape(n, 3) for s in (0, 1)]
        self._out = np.zeros(8)
        self._out_address = _address(self._out)
        self._omega12: np.ndarray | None = None
        self.current = 0
        self.num_vertices, self.num_edges, self.dim = n, m, dim

    def start(self, R: np.ndarray, t: np.ndarray, kind: int, ZR: np.ndarray, Zt: np.ndarray, information_6d: np.ndarray,
              information_12d: np.ndarray | None = None) -> tuple[int, float, float]:
        """A run's start: the measurements ``ZR (M,3,3)``, ``Zt (M,3)`` and their ``information_6d (M,6,6)`` in,
        ``(R, t)`` the current estimate, evaluated with the chordal (``kind`` 0, with ``information_12d
        (M,12,12)``) or the standard error (1). Returns ``(code, chi2, standard chi2)``, code 0 or
        :data:`DENSE_GENERAL`."""
        from pgo_chordal.core.se3 import flatten

        m = self.num_edges
        _shapes("DenseProblem.start", ZR=(ZR, (m, 3, 3)), Zt=(Zt, (m, 3)), information_6d=(information_6d, (m, 6, 6)),
                R=(R, self._R[0].shape), t=(t, self._t[0].shape))
        o = self._measurement_offsets
        self._measurements[o[0]:o[1]] = flatten(ZR, Zt).reshape(-1)
        self._measurements[o[1]:o[2]] = ZR.reshape(-1)
        self._measurements[o[2]:o[3]] = Zt.reshape(-1)
        self._measurements[o[3]:o[4]] = information_6d.reshape(-1)
        if kind == 0:
            information_12d = _f64(information_12d)
            _shapes("DenseProblem.start", information_12d=(information_12d, (self.num_edges, 12, 12)))
            self._omega12 = information_12d  # referenced by the struct: kept alive here
            self._struct.omega12 = _address(information_12d)
        self.current = 0
        self._R[0][:], self._t[0][:] = R, t
        code = _LIB.pgo_dense_evaluate(self._struct_address, kind, 0, self._out_address)
        return int(code), float(self._out[0]), float(self._out[1])

    def step(self, kind: int, chi2: float) -> tuple[int, list[float]]:
        """One Gauss-Newton iteration from the current estimate (its optimised chi2 ``chi2``) into the other slot:
        ``(code, [model chi2, new chi2, new standard chi2, |dx|, dx finite, linearise s, factorise s, solve s])``
        (``pgo_dense_step`` in ``_kernels.c`` says what each code leaves computed)."""
        code = _LIB.pgo_dense_step(self._struct_address, kind, self.current, chi2, self._out_address)
        return int(code), self._out.tolist()

    def accept(self) -> None:
        """Make the last step's estimate the current one."""
        self.current = 1 - self.current

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the current ``(R (N,3,3), t (N,3))``."""
        return self._R[self.current].copy(), self._t[self.current].copy()
