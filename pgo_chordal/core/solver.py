"""Gauss-Newton and Levenberg-Marquardt over the chordal or the standard error.

Conventions:

* The gauge is fixed by holding the FIX-marked vertices (else the first vertex)
  constant: they have no unknowns in the normal equations.
* ``standard``: g2o ``EDGE_SE3:QUAT`` error, increments on the right
  (``X <- X v2t(dx)``); ``chordal``: paper eq. 13 with the 12x12 information
  projected by the unscented transform (:mod:`pgo_chordal.core.information`), Euler
  increments on the left (``X <- ev2t(dx) X``); ``chordal-then-standard``: the chordal
  run (stopped at a relative chi2 change of ``chordal_phase_tolerance``, or as soon as the
  step's quadratic model predicted the new chi2 to within that tolerance), then up to
  ``finish_iterations`` standard iterations from its result. It is the default
  (:class:`SolverOptions`), with the chordal initialisation before it in ``pgo-chordal optimize``.
* ``epsilon``: the floor of the 12-D information projection, relative to each edge's own
  covariance by default (:class:`~pgo_chordal.core.information.RelativeEpsilon`), or the
  paper's absolute value.
* ``damped_fallback`` (off by default): Gauss-Newton takes one step that raises the cost; a
  second in a row is dropped and the iteration redone as a Levenberg-Marquardt one.
* Every iteration records the **standard chi2** (for chordal runs: the paper's
  "chordal reprojected chi2") besides the optimised error's own chi2.
* A step that produces non-finite numbers (without the damped fallback), or a system matrix
  that is not positive definite, ends the run with status ``fatal``; the result then holds the last
  finite estimate. Nothing numerical raises.

Memory: the first :class:`Optimizer` asks glibc (``mallopt``) to keep freed blocks
up to 32 MiB in the heap instead of returning them to the kernel
(:func:`keep_freed_memory`). Every iteration allocates the same few MB-sized numpy
temporaries; unmapped and re-faulted each time they cost as much as the arithmetic.

Stopping: ``max_iterations``, relative change of the optimised chi2 below
``relative_chi2_tolerance``, or step norm below ``step_tolerance`` (status ``converged``).
An ``interrupt`` callable given to :meth:`Optimizer.optimize` is asked before each iteration's linear
system, its factorisation's analysis, its numeric factorisation and its step; once it returns true the run
ends there with status ``interrupted`` and the estimate of the last completed iteration (the back-end's
refinement run gives way to a loop closure so: docs/design.md §5.11).
"""

from __future__ import annotations

import ctypes
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from pgo_chordal.core import accel, chordal_error, standard_error
from pgo_chordal.core.arrays import positions_in
from pgo_chordal.core.errors import PgoError, SolverError
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.information import DEFAULT_EPSILON, Epsilon, RelativeEpsilon
from pgo_chordal.core.linear_solver import DENSE_UP_TO, DenseCholeskySolver, NotPositiveDefiniteError, make_solver
from pgo_chordal.core.normal_equations import NormalEquationsPattern
from pgo_chordal.core.robust import RobustProblem, is_plain, per_edge_chi2
from pgo_chordal.core.robust import validate_options as validate_robust_options
from pgo_chordal.core.robust import wrap_problem as robust_problem
from pgo_chordal.core.se3 import flatten

__all__ = ["ERRORS", "IterationRecord", "OptimizationResult", "Optimizer", "SolverOptions", "keep_freed_memory",
           "suspect_edges",
           "optimize"]

ERRORS = ("chordal", "standard", "chordal-then-standard")
ALGORITHMS = ("gn", "lm")
STATUS_CONVERGED = "converged"
STATUS_MAX_ITERATIONS = "max_iterations"
STATUS_FATAL = "fatal"
STATUS_INTERRUPTED = "interrupted"


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_ALLOCATOR_TUNED: bool | None = None


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Make glibc serve blocks below ``mmap_threshold`` from the heap and keep up to ``trim_threshold`` freed.

    By default glibc maps large blocks fresh and unmaps them on free (its adaptive
    threshold only grows slowly), so every MB-sized numpy temporary of an iteration
    page-faults again. Process-wide and idempotent; returns whether it took effect
    (False off glibc).
    """
    global _ALLOCATOR_TUNED
    if _ALLOCATOR_TUNED is None:
        _ALLOCATOR_TUNED = False
        if sys.platform.startswith("linux"):
            try:
                # glibc by its soname: ctypes.util.find_library runs ldconfig in a subprocess, which can fail
                # (seen on a loaded machine: the node died at start in its output parsing)
                libc = ctypes.CDLL("libc.so.6")
                _ALLOCATOR_TUNED = bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))
                                        and libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
            except (OSError, AttributeError):
                pass
    return _ALLOCATOR_TUNED


@dataclass(frozen=True)
class SolverOptions:
    """Options of one optimisation run."""

    # the defaults are the pipeline that reaches the standard optimum (docs/optima.md): chordal Gauss-Newton into
    # its basin, then standard iterations until converged; the paper's single-error runs set error=
    error: str = "chordal-then-standard"
    algorithm: str = "gn"
    max_iterations: int = 30
    epsilon: Epsilon = DEFAULT_EPSILON
    relative_chi2_tolerance: float = 1e-9
    step_tolerance: float = 1e-9
    linear_solver: str = "auto"
    finish_iterations: int = 30
    # off by default: from the chordal initialisation no GN step of the pipeline ever raised the cost twice
    # in a row on the public datasets, and from far starts the damped runs ended no better than plain GN
    # (docs/optima.md, "Damped fallback")
    damped_fallback: bool = False
    """A Gauss-Newton step that raises the optimised chi2 right after another one did (or is not finite) is
    dropped and its iteration redone as a Levenberg-Marquardt one (the next tries GN again); off, every GN step
    is taken, as g2o's GN does."""
    g2o_compatible: bool = False
    """The standard error's increment exactly as g2o's: ``|dq| > 1`` gives no rotation, not a half-turn
    (:func:`pgo_chordal.core.se3.v2t_quat`)."""
    # chordal-then-standard: the chordal phase only has to bring the estimate into the standard
    # optimum's basin, so it stops at this relative change of the chordal chi2 (its own optimum
    # is not the target: docs/design.md §3.4), or once the step's quadratic model predicted the
    # chi2 it reached to within it (the step landed where the model's minimum is, and the model was
    # right: the next step would confirm the change only); the standard phase then converges as
    # usual. 1e-2: docs/performance.md gives the iterations it takes on each dataset
    chordal_phase_tolerance: float = 1e-2
    lm_initial_lambda_factor: float = 1e-5
    lm_max_trials: int = 10
    # robust kernel and edge weights: pgo_chordal.core.robust (delta None: the kernel's documented default)
    robust_kernel: str = "none"
    robust_delta: float | None = None
    robust_edges: str = "loop_closures"

    def validate(self) -> None:
        if self.error not in ERRORS:
            raise SolverError(f"error must be one of {', '.join(ERRORS)}, got {self.error!r}")
        if self.algorithm not in ALGORITHMS:
            raise SolverError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        if self.max_iterations < 0 or self.finish_iterations < 0:
            raise SolverError("iteration counts must be >= 0")
        if not isinstance(self.epsilon, RelativeEpsilon) and not (self.epsilon > 0 and np.isfinite(self.epsilon)):
            raise SolverError(f"epsilon must be a RelativeEpsilon or a positive finite number, got {self.epsilon!r}")
        validate_robust_options(self.robust_kernel, self.robust_delta, self.robust_edges)


@dataclass
class IterationRecord:
    iteration: int
    error: str
    chi2: float
    error_chi2: float
    seconds: float
    linearize_seconds: float
    factorize_seconds: float
    solve_seconds: float
    step_norm: float
    lm_lambda: float | None = None


@dataclass
class OptimizationResult:
    status: str
    message: str
    error: str
    algorithm: str
    backend: str
    initial_chi2: float
    final_chi2: float
    initial_error_chi2: float
    final_error_chi2: float
    rotations: np.ndarray = field(repr=False)
    translations: np.ndarray = field(repr=False)
    iterations: list[IterationRecord] = field(default_factory=list)
    suspect_edges: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    """A fatal run's edges whose own terms are not finite where it failed (information, residual or chi2):
    what the caller can disable to run again. Empty when no single edge is to blame."""
    damped_iterations: list[int] = field(default_factory=list)
    """The Gauss-Newton iterations redone as LM ones (``SolverOptions.damped_fallback``)."""

    @classmethod
    def not_run(cls, status: str, message: str, options: SolverOptions, rotations: np.ndarray,
                translations: np.ndarray) -> OptimizationResult:
        """A result with no iteration and no chi2 (NaN), the estimate given: what a caller reports when the solver
        raised, or a step elsewhere was interrupted."""
        nan = float("nan")
        return cls(status=status, message=message, error=options.error, algorithm=options.algorithm, backend="",
                   initial_chi2=nan, final_chi2=nan, initial_error_chi2=nan, final_error_chi2=nan,
                   rotations=rotations, translations=translations)

    @property
    def num_iterations(self) -> int:
        return len(self.iterations)

    @property
    def seconds_per_iteration(self) -> list[float]:
        return [it.seconds for it in self.iterations]

    @property
    def total_seconds(self) -> float:
        return float(sum(self.seconds_per_iteration))

    def to_dict(self) -> dict:
        """JSON-ready summary (no pose arrays)."""
        return {
            "status": self.status,
            "message": self.message,
            "error": self.error,
            "algorithm": self.algorithm,
            "linear_solver": self.backend,
            "iterations": self.num_iterations,
            "initial_chi2": self.initial_chi2,
            "final_chi2": self.final_chi2,
            "initial_error_chi2": self.initial_error_chi2,
            "final_error_chi2": self.final_error_chi2,
            "seconds_per_iteration": self.seconds_per_iteration,
            "per_iteration": [asdict(it) for it in self.iterations],
            "suspect_edges": [int(k) for k in self.suspect_edges],
            "damped_iterations": list(self.damped_iterations),
        }


def _chi2(e: np.ndarray, information: np.ndarray) -> float:
    return accel.quadratic_sum(e, information)


def suspect_edges(information: np.ndarray, residuals: np.ndarray | None = None) -> np.ndarray:
    """Indices of the edges whose information, residual or chi2 ``e^T Omega e`` is not finite (sorted)."""
    with np.errstate(all="ignore"):
        bad = ~np.all(np.isfinite(information.reshape(information.shape[0], -1)), axis=1)
        if residuals is not None:
            bad |= ~np.all(np.isfinite(residuals), axis=1)
            bad |= ~np.isfinite(np.einsum("mi,mij,mj->m", residuals, information, residuals))
    return np.flatnonzero(bad).astype(np.int64)


@dataclass
class _State:
    """Everything the solver needs of one estimate ``(R, t)``, computed once.

    The residuals found while scoring a step are the ones the next iteration
    linearises at, and the relative poses ``X_i^-1 X_j`` serve both the optimised
    error and the standard chi2.
    """

    R: np.ndarray
    t: np.ndarray
    Ri: np.ndarray | None  # the per-edge gathers: only the generic path (_ModuleProblem) keeps them
    Rj: np.ndarray | None
    tj: np.ndarray | None
    RA: np.ndarray
    tA: np.ndarray
    e: np.ndarray
    error_chi2: float
    standard: tuple | None = None  # standard (e, R_E, q_E) once computed
    standard_chi2: float | None = None  # the plain standard chi2, when the evaluation computed it on the way


class _Problem:
    """One error function bound to a graph: chi2, linearisation, assembly, retraction."""

    def __init__(self, error: str, graph: PoseGraph, information: np.ndarray, g2o_compatible: bool = False) -> None:
        self.error = error
        self.g2o_compatible = g2o_compatible
        self.graph = graph
        self.information = information
        self.module = chordal_error if error == "chordal" else standard_error
        self._ZRt = np.ascontiguousarray(np.swapaxes(graph.measurement_rotations, -1, -2))
        self._Zt = graph.measurement_translations
        self._Z_flat = flatten(graph.measurement_rotations, graph.measurement_translations)
        self._edge_i = np.ascontiguousarray(graph.edge_i, dtype=np.int64)
        self._edge_j = np.ascontiguousarray(graph.edge_j, dtype=np.int64)

    def evaluate(self, R, t) -> _State:
        """Residuals and chi2 of the optimised error at ``(R, t)``."""
        if self.error == "chordal":
            RA, tA, e, chi2, standard_chi2 = accel.chordal_evaluate(
                R, t, self._edge_i, self._edge_j, self._Z_flat, self.information, self.graph.measurement_rotations,
                self._Zt, self.graph.information)
            return _State(R, t, None, None, None, RA, tA, e, chi2, standard_chi2=standard_chi2)
        RA, tA, e, RE, q, chi2 = accel.standard_evaluate(R, t, self._edge_i, self._edge_j,
                                                           self.graph.measurement_rotations, self._Zt,
                                                           self.information)
        return _State(R, t, None, None, None, RA, tA, e, chi2, (e, RE, q))

    def state_standard_chi2(self, state: _State) -> float:
        if self.error == "standard":
            return state.error_chi2
        if state.standard_chi2 is not None:
            return state.standard_chi2
        if state.standard is None:  # the residuals themselves are not needed: fused
            return accel.standard_chi2_of_relative(state.RA, state.tA, self.graph.measurement_rotations,
                                                     self._Zt, self.graph.information)
        return _chi2(state.standard[0], self.graph.information)

    def standard_residuals(self, state: _State) -> tuple:
        """``state.standard``, ``(e, R_E, q_E)`` of the standard error, computed on first use."""
        if state.standard is None:
            state.standard = standard_error.relative_residuals(state.RA, state.tA, self._ZRt, self._Zt)
        return state.standard

    def error_chi2(self, R, t) -> float:
        return self.evaluate(R, t).error_chi2

    def standard_chi2(self, R, t) -> float:
        return self.state_standard_chi2(self.evaluate(R, t))

    def linear_system(self, R, t, pattern: NormalEquationsPattern):
        """``((H lower CSC values, gradient), e)`` at ``(R, t)``."""
        state = self.evaluate(R, t)
        return self.linear_system_at(state, pattern), state.e

    def linear_system_at(self, state: _State, pattern: NormalEquationsPattern):
        """``(H lower CSC values, gradient)`` linearised at an evaluated state."""
        Omega = self.information
        if self.error == "chordal":
            return accel.chordal_linear_system(pattern, state.R, state.t, self._edge_i, self._edge_j, state.e, Omega)
        e, RE, q = state.standard
        return accel.assemble(pattern, *accel.standard_normal_blocks(state.tA, RE, q, self.graph.measurement_rotations,
                                                                Omega, e))

    def retract(self, R, t, dx):
        if self.error == "chordal":
            return accel.chordal_retract(R, t, dx)
        return accel.standard_retract(R, t, dx, self.g2o_compatible)


class _ModuleProblem(_Problem):
    """A caller-supplied error function (``Optimizer(error_module=...)``) through the generic path.

    ``module`` has the error-function interface (``NAME``, ``residuals``, ``linearize``,
    ``retract``); the assembly is the standard error's (separate ``J_i``, ``J_j``), any ``DIM``.
    """

    def __init__(self, module, graph: PoseGraph, information: np.ndarray) -> None:
        super().__init__(module.NAME, graph, information)
        self.module = module

    def retract(self, R, t, dx):
        return self.module.retract(R, t, dx)

    def evaluate(self, R, t) -> _State:
        i, j = self.graph.edge_i, self.graph.edge_j
        Ri, ti, Rj, tj = R[i], t[i], R[j], t[j]
        # X_i^-1 X_j as se3.relative, with batched mat-vecs instead of einsum
        Rit = np.swapaxes(Ri, -1, -2)
        RA, tA = Rit @ Rj, (Rit @ (tj - ti)[..., None])[..., 0]
        e = self.module.residuals(Ri, ti, Rj, tj, self.graph.measurement_rotations, self._Zt)
        return _State(R, t, Ri, Rj, tj, RA, tA, e, _chi2(e, self.information))

    def linear_system_at(self, state: _State, pattern: NormalEquationsPattern):
        ti = state.t[self.graph.edge_i]
        e, Ji, Jj = self.module.linearize(state.Ri, ti, state.Rj, state.tj, self.graph.measurement_rotations,
                                          self._Zt)
        Omega = self.information
        OJi, OJj = Omega @ Ji, Omega @ Jj
        Jit, Jjt = np.swapaxes(Ji, 1, 2), np.swapaxes(Jj, 1, 2)
        return accel.assemble(pattern, Jit @ OJi, Jjt @ OJj, Jit @ OJj, (e[:, None, :] @ OJi)[:, 0],
                                (e[:, None, :] @ OJj)[:, 0])


class Optimizer:
    """Runs optimisations and caches what depends only on the graph.

    Cached across calls: the normal-equation pattern and linear solver (symbolic
    factorisation, ordering) while the topology is unchanged, and the projected 12x12
    information of every edge already seen (edges are immutable once added, so a
    growing graph only projects its new edges).
    """

    def __init__(self, options: SolverOptions | None = None, error_module=None) -> None:
        self._options = options or SolverOptions()
        self._options.validate()
        # experiments (Section V-D variants): an error-function object used instead of options.error,
        # with an information(graph, epsilon) method; it is always scored with the standard chi2 too
        if error_module is not None and error_module.NAME in ERRORS:
            raise SolverError(f"error_module must not reuse a built-in error name: {error_module.NAME!r}")
        self.error_module = error_module
        self._pattern_key = None
        self._pattern: NormalEquationsPattern | None = None
        self._linear_solver = None
        self._info12_key = None
        self._info12 = np.zeros((0, 12, 12))
        self._info12_done = 0  # rows of _info12 projected (its capacity may be larger)
        self._dense_key = None
        self._dense: accel.DenseProblem | None = None

    @property
    def options(self) -> SolverOptions:
        """The default options of :meth:`optimize` (immutable: a run with others passes ``options=``)."""
        return self._options

    def _resolved(self, options: SolverOptions | None) -> SolverOptions:
        if options is None or options is self._options:
            return self._options
        options.validate()
        return options

    # ----------------------------------------------------------------- caches
    def information_12d(self, graph: PoseGraph, epsilon: Epsilon | None = None) -> np.ndarray:
        """The projected 12x12 information of every edge (cached per graph and ``epsilon``)."""
        epsilon = self._options.epsilon if epsilon is None else epsilon
        epsilon = epsilon if isinstance(epsilon, RelativeEpsilon) else float(epsilon)
        key = (id(graph), epsilon)
        if key != self._info12_key:
            self._info12_key, self._info12, self._info12_done = key, np.zeros((0, 12, 12)), 0
        done, m = self._info12_done, graph.num_edges
        if done < m:
            new = accel.project_information_12d(graph.measurement_rotations[done:],
                                                graph.measurement_translations[done:], graph.information[done:],
                                                epsilon=epsilon)
            if m > self._info12.shape[0]:
                # a growing graph (the back-end's) adds a few edges a run: capacity doubles, so a run copies
                # nothing in the common case instead of the whole array (23 MB at 20 000 edges)
                grown = np.empty((max(m, 2 * self._info12.shape[0]), 12, 12))
                grown[:done] = self._info12[:done]
                self._info12 = grown
            self._info12[done:m] = new
            self._info12_done = m
        return self._info12[:m]

    def _pattern_for(self, graph: PoseGraph, linear_solver: str) -> tuple[NormalEquationsPattern, object]:
        gauge = graph.gauge_indices()
        key = (id(graph), graph.num_vertices, graph.num_edges, tuple(gauge.tolist()), linear_solver)
        if key != self._pattern_key:
            pattern = NormalEquationsPattern(graph.num_vertices, graph.edge_i, graph.edge_j, gauge)
            self._linear_solver = make_solver(linear_solver, pattern.dim, pattern.rows,
                                              pattern.indptr)
            self._pattern, self._pattern_key = pattern, key
        return self._pattern, self._linear_solver

    def _dense_for(self, graph: PoseGraph, opts: SolverOptions) -> accel.DenseProblem | None:
        """The graph's :class:`~pgo_chordal.core.accel.DenseProblem` when a run of ``opts`` takes the dense path
        (:meth:`_run_dense`), else None (cached per graph topology, as the pattern)."""
        gauge = graph.gauge_indices()
        num_free = graph.num_vertices - gauge.size
        if (not 0 < 6 * num_free <= DENSE_UP_TO or accel.ACTIVE != "compiled" or self.error_module is not None
                or opts.algorithm != "gn" or opts.damped_fallback or opts.linear_solver not in ("auto", "dense")
                or graph.num_edges == 0 or not is_plain(graph, opts.robust_kernel)):
            return None
        key = (id(graph), graph.num_vertices, graph.num_edges, tuple(gauge.tolist()), opts.g2o_compatible)
        if key != self._dense_key:
            free = np.ones(graph.num_vertices, dtype=bool)
            free[gauge] = False
            free_index = positions_in(graph.num_vertices, np.flatnonzero(free))
            self._dense = accel.DenseProblem(graph.edge_i, graph.edge_j, free_index, num_free, opts.g2o_compatible)
            self._dense_key = key
        return self._dense

    def robust_weights(self, graph: PoseGraph, rotations: np.ndarray, translations: np.ndarray, *,
                       options: SolverOptions | None = None, information_12d: np.ndarray | None = None) -> np.ndarray:
        """``(M,)`` IRLS weights of the options' robust kernel at an estimate (1: edge not robustified).

        In the metric of the error a run ends with (``chordal-then-standard``: the standard
        one). All 1 means the robust cost equals the plain one around the estimate
        (Huber, DCS: every robustified edge within the kernel's width), so a robust optimum
        there is also the plain optimum.
        """
        opts = self._resolved(options)
        if self.error_module is not None:
            raise SolverError("robust_weights is not available with an error_module")
        problem = self._problem(graph, opts, information_12d)
        if not isinstance(problem, RobustProblem) or problem.kernel == "none":
            return np.ones(graph.num_edges)
        R, t = np.asarray(rotations, dtype=float), np.asarray(translations, dtype=float)
        with np.errstate(all="ignore"):
            return problem.irls_weights(problem.evaluate(R, t))

    def edge_chi2(self, graph: PoseGraph, rotations: np.ndarray, translations: np.ndarray, *,
                  options: SolverOptions | None = None, information_12d: np.ndarray | None = None) -> np.ndarray:
        """``(M,)`` each edge's ``s = e^T (w Omega) e`` at an estimate, before any kernel (``w``: the edge's weight).

        In the metric of the error a run ends with, as :meth:`robust_weights`: the options' kernel turns ``s``
        into the edge's cost and IRLS weight (:func:`pgo_chordal.core.robust.cost`, ``weight``).
        """
        opts = replace(self._resolved(options), robust_kernel="none")
        if self.error_module is not None:
            raise SolverError("edge_chi2 is not available with an error_module")
        problem = self._problem(graph, opts, information_12d)
        with np.errstate(all="ignore"):
            state = problem.evaluate(np.asarray(rotations, dtype=float), np.asarray(translations, dtype=float))
            return per_edge_chi2(state.e, problem.information)

    def chi2(self, graph: PoseGraph, rotations: np.ndarray, translations: np.ndarray, *,
             options: SolverOptions | None = None, information_12d: np.ndarray | None = None) -> tuple[float, float]:
        """``(standard chi2, optimised error's chi2)`` at an estimate, as a run reports them (weights, kernel)."""
        problem = self._problem(graph, self._resolved(options), information_12d)
        with np.errstate(all="ignore"):
            state = problem.evaluate(np.asarray(rotations, dtype=float), np.asarray(translations, dtype=float))
            return float(problem.state_standard_chi2(state)), float(state.error_chi2)

    def _problem(self, graph: PoseGraph, opts: SolverOptions, information_12d: np.ndarray | None):
        """The robust-wrapped problem of the error a run ends with (``chordal-then-standard``: the standard one)."""
        error = "standard" if opts.error == "chordal-then-standard" else opts.error
        if error == "chordal":
            information = (information_12d if information_12d is not None
                           else self.information_12d(graph, opts.epsilon))
        else:
            information = graph.information
        return robust_problem(_Problem(error, graph, information, opts.g2o_compatible), graph, opts.robust_kernel,
                              opts.robust_delta, opts.robust_edges)

    def vertex_decrements(self, graph: PoseGraph, rotations: np.ndarray, translations: np.ndarray, *,
                          options: SolverOptions | None = None,
                          information_12d: np.ndarray | None = None) -> np.ndarray:
        """``(N,)`` for each vertex not held: how much the optimised chi2 would drop if it alone moved.

        The Gauss-Newton decrement of the vertex's own block with the others held, ``g_v^T D_v^-1 g_v``, where
        ``D_v`` is the diagonal of its 6x6 block of ``H`` (Jacobi: no factorisation); 0 for held vertices. It is
        zero at a stationary point, and a chi2 (dimensionless): :mod:`pgo_chordal.core.incremental` compares it
        with a fraction of the whole graph's chi2 to decide where the estimate is not yet at the optimum.
        """
        problem = self._problem(graph, self._resolved(options), information_12d)
        pattern = NormalEquationsPattern(graph.num_vertices, graph.edge_i, graph.edge_j, graph.gauge_indices(),
                                         diagonal_only=True)
        decrement = np.zeros(graph.num_vertices)
        if pattern.dim == 0:
            return decrement
        R, t = np.asarray(rotations, dtype=float), np.asarray(translations, dtype=float)
        with np.errstate(all="ignore"):
            H_values, gradient = problem.linear_system_at(problem.evaluate(R, t), pattern)
            diagonal = H_values[pattern.diagonal_positions]
            per_dof = np.where(diagonal > 0, gradient ** 2 / np.where(diagonal > 0, diagonal, 1.0), np.inf)
        decrement[pattern.free_vertices] = per_dof.reshape(-1, 6).sum(axis=1)
        return decrement

    # ------------------------------------------------------------------- runs
    def optimize(self, graph: PoseGraph, rotations: np.ndarray | None = None,
                 translations: np.ndarray | None = None,
                 callback: Callable[[IterationRecord], None] | None = None, *,
                 options: SolverOptions | None = None,
                 information_12d: np.ndarray | None = None,
                 interrupt: Callable[[], bool] | None = None) -> OptimizationResult:
        """Optimise from the graph's poses (or the given ones) with ``options`` (default: :attr:`options`).

        The graph is not modified, nor is the optimizer's own options: one optimizer (and its caches) serves
        runs with different options, as the consistency gate's stages do. ``information_12d``: the graph's
        projected information under the options' epsilon when the caller has it (a sub-graph's rows of its
        graph's, :mod:`pgo_chordal.core.incremental`), instead of projecting (and caching) it here.
        ``interrupt``: asked between the phases of each iteration; true ends the run (status ``interrupted``,
        the last completed iteration's estimate).
        """
        opts = self._resolved(options)
        R = np.array(graph.rotations if rotations is None else rotations, dtype=float)
        t = np.array(graph.translations if translations is None else translations, dtype=float)
        if opts.error == "chordal-then-standard":
            phase_tolerance = max(opts.chordal_phase_tolerance, opts.relative_chi2_tolerance)
            first = self._run(opts, "chordal", graph, R, t, opts.max_iterations, callback,
                              relative_tolerance=phase_tolerance, model_tolerance=phase_tolerance,
                              information_12d=information_12d, interrupt=interrupt)
            if first.status in (STATUS_FATAL, STATUS_INTERRUPTED):
                first.error = opts.error
                return first
            second = self._run(opts, "standard", graph, first.rotations, first.translations,
                               opts.finish_iterations, callback, offset=first.num_iterations, interrupt=interrupt)
            second = _continued(first, second)
            second.error = opts.error
            return second
        return self._run(opts, opts.error, graph, R, t, opts.max_iterations, callback, information_12d=information_12d,
                         interrupt=interrupt)

    def _run(self, opts: SolverOptions, error: str, graph: PoseGraph, R: np.ndarray, t: np.ndarray,
             max_iterations: int, callback, offset: int = 0, relative_tolerance: float | None = None,
             model_tolerance: float | None = None, information_12d: np.ndarray | None = None,
             interrupt: Callable[[], bool] | None = None, general: bool = False) -> OptimizationResult:
        """One error's run. A small graph's Gauss-Newton run takes the dense path (:meth:`_run_dense`) unless
        ``general``."""
        if relative_tolerance is None:
            relative_tolerance = opts.relative_chi2_tolerance
        # an interrupt is asked between an iteration's phases, which the dense path runs in one call
        dense = None if general or interrupt is not None else self._dense_for(graph, opts)
        if dense is None:
            pattern, linear_solver = self._pattern_for(graph, opts.linear_solver)
        result = OptimizationResult(
            status=STATUS_MAX_ITERATIONS, message="", error=error, algorithm=opts.algorithm,
            backend=DenseCholeskySolver.name if dense is not None else linear_solver.name, initial_chi2=np.nan,
            final_chi2=np.nan, initial_error_chi2=np.nan, final_error_chi2=np.nan, rotations=R, translations=t)
        try:
            if self.error_module is not None:
                information = self.error_module.information(graph, opts.epsilon)
            elif error == "chordal":
                information = (information_12d if information_12d is not None
                               else self.information_12d(graph, opts.epsilon))
            else:
                information = graph.information
        except (np.linalg.LinAlgError, PgoError) as exc:
            # a non-finite or degenerate edge cannot be projected: a numerical failure like any other
            result.suspect_edges = suspect_edges(graph.information)
            return self._fatal(result, f"information projection failed (non-finite or degenerate edge?): {exc}")
        if dense is not None:
            done = self._run_dense(dense, result, opts, error, graph, information, R, t, max_iterations, callback,
                                   offset, relative_tolerance, model_tolerance)
            if done is not None:
                return done
            # an edge or vertex the dense kernels leave to the general routines: on from the last estimate
            rest = self._run(opts, error, graph, result.rotations, result.translations,
                             max_iterations - result.num_iterations, callback, offset + result.num_iterations,
                             relative_tolerance, model_tolerance, information_12d, general=True)
            return _continued(result, rest) if result.iterations else rest
        problem = (_Problem(error, graph, information, opts.g2o_compatible) if self.error_module is None
                   else _ModuleProblem(self.error_module, graph, information))
        problem = robust_problem(problem, graph, opts.robust_kernel, opts.robust_delta, opts.robust_edges)
        with np.errstate(all="ignore"):
            state = problem.evaluate(R, t)
            error_chi2 = state.error_chi2
            result.initial_chi2 = result.final_chi2 = problem.state_standard_chi2(state)
        result.initial_error_chi2 = result.final_error_chi2 = error_chi2
        if not (np.isfinite(error_chi2) and np.isfinite(result.initial_chi2)):
            result.suspect_edges = self._suspects(graph, information, state)
            return self._fatal(result, "initial chi2 is not finite" + _named(result.suspect_edges))
        if pattern.dim == 0:
            result.status, result.message = STATUS_CONVERGED, "no free vertices"
            return result
        lm_lambda = None
        lm_nu = 2.0
        raised_last = False  # the previous Gauss-Newton step raised the cost
        def interrupted(before: str) -> bool:
            if interrupt is None or not interrupt():
                return False
            result.status = STATUS_INTERRUPTED
            result.message = f"interrupted before iteration {offset + iteration}'s {before}"
            return True

        for iteration in range(max_iterations):
            algorithm = opts.algorithm  # a GN iteration may be redone as an LM one (damped_fallback)
            if interrupted("linear system"):
                return result
            t0 = time.perf_counter()
            with np.errstate(all="ignore"):
                H_values, gradient = problem.linear_system_at(state, pattern)
            t1 = time.perf_counter()
            if not (np.all(np.isfinite(H_values)) and np.all(np.isfinite(gradient))):
                result.suspect_edges = self._suspects(graph, information, state)
                return self._fatal(result, f"iteration {offset + iteration}: non-finite linear system"
                                   + _named(result.suspect_edges))
            factorize_s = solve_s = 0.0
            if interrupt is not None:
                # the analysis of a new pattern (the whole graph's, when it grew) costs more than the numeric
                # factorisation: its own phase, so an interrupt is answered after it, not after both
                if interrupted("factorisation's analysis"):
                    return result
                ta = time.perf_counter()
                linear_solver.analyse(H_values)
                factorize_s = time.perf_counter() - ta
                if interrupted("numeric factorisation"):
                    return result
            if algorithm == "gn":
                try:
                    ta = time.perf_counter()
                    linear_solver.factorize(H_values)
                    tb = time.perf_counter()
                    if interrupted("step"):
                        return result
                    dx = linear_solver.solve(-gradient)
                    solve_s, factorize_s = time.perf_counter() - tb, factorize_s + tb - ta
                except NotPositiveDefiniteError as exc:
                    return self._fatal(result, f"iteration {offset + iteration}: {exc}")
                # the quadratic model's value at the step (H dx = -b: chi2 + 2 b.dx + dx.H dx = chi2 + b.dx)
                model_chi2 = error_chi2 + float(np.sum(gradient * dx))
                with np.errstate(all="ignore"):
                    new_state = problem.evaluate(*problem.retract(R, t, pattern.expand_step(dx)))
                    new_error_chi2 = new_state.error_chi2
                if not (np.all(np.isfinite(dx)) and np.isfinite(new_error_chi2)):
                    if not opts.damped_fallback:
                        return self._fatal(result, f"iteration {offset + iteration}: non-finite step")
                    new_error_chi2 = np.inf
                raised = new_error_chi2 > error_chi2
                if opts.damped_fallback and raised and (raised_last or not np.isfinite(new_error_chi2)):
                    # non-monotone Gauss-Newton: one step that raises the cost is taken (a first step from a far
                    # start or the first standard one after the chordal phase overshoots and GN recovers at once:
                    # sphere2500, parking-garage; damping it costs tens of LM iterations), a second in a row is
                    # dropped and the iteration redone as an LM one, whose step lowers the cost
                    algorithm = "lm"
                    result.damped_iterations.append(offset + iteration)
                raised_last = raised and algorithm == "gn"
            if algorithm == "lm":
                if lm_lambda is None:
                    lm_lambda = opts.lm_initial_lambda_factor * float(np.max(H_values[pattern.diagonal_positions]))
                accepted = False
                for _trial in range(opts.lm_max_trials):
                    damped = H_values.copy()
                    damped[pattern.diagonal_positions] += lm_lambda
                    try:
                        ta = time.perf_counter()
                        linear_solver.factorize(damped)
                        tb = time.perf_counter()
                        dx = linear_solver.solve(-gradient)
                        solve_s += time.perf_counter() - tb
                        factorize_s += tb - ta
                    except NotPositiveDefiniteError:
                        lm_lambda *= lm_nu
                        lm_nu *= 2.0
                        continue
                    with np.errstate(all="ignore"):
                        new_state = problem.evaluate(*problem.retract(R, t, pattern.expand_step(dx)))
                        new_error_chi2 = new_state.error_chi2
                    # g2o's gain ratio: actual / predicted decrease of the optimised chi2
                    predicted = float(np.sum(dx * (lm_lambda * dx - gradient)))
                    rho = (error_chi2 - new_error_chi2) / predicted if predicted > 0 else -1.0
                    # (H + lambda I) dx = -b: the undamped model's value is chi2 + b.dx - lambda |dx|^2
                    model_chi2 = error_chi2 + float(np.sum(gradient * dx)) - lm_lambda * float(np.sum(dx * dx))
                    if np.isfinite(new_error_chi2) and rho > 0:
                        lm_lambda *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                        lm_nu = 2.0
                        accepted = True
                        break
                    lm_lambda *= lm_nu
                    lm_nu *= 2.0
                if not accepted:
                    # no damping improves the cost: the current estimate is a minimum for LM
                    result.status, result.message = STATUS_CONVERGED, "LM: no improving step found"
                    return result
            step_norm = float(np.sqrt(np.sum(dx * dx)))  # not BLAS nrm2 (see _chi2)
            state = new_state
            R, t = state.R, state.t
            with np.errstate(all="ignore"):
                std_chi2 = problem.state_standard_chi2(state)
            record = IterationRecord(
                iteration=offset + iteration, error=error, chi2=float(std_chi2), error_chi2=float(new_error_chi2),
                seconds=time.perf_counter() - t0, linearize_seconds=t1 - t0, factorize_seconds=factorize_s,
                solve_seconds=solve_s, step_norm=step_norm, lm_lambda=lm_lambda)
            if _recorded(result, record, R, t, callback, error_chi2, model_chi2, relative_tolerance, model_tolerance,
                         opts.step_tolerance):
                return result
            error_chi2 = new_error_chi2
        result.message = f"stopped after {max_iterations} iterations"
        return result

    def _run_dense(self, dense: accel.DenseProblem, result: OptimizationResult, opts: SolverOptions, error: str,
                   graph: PoseGraph, information: np.ndarray, R: np.ndarray, t: np.ndarray, max_iterations: int,
                   callback, offset: int, relative_tolerance: float,
                   model_tolerance: float | None) -> OptimizationResult | None:
        """:meth:`_run`'s Gauss-Newton loop for a small graph, each iteration one dense kernel call.

        The same iterations as the general path (its kernels, a dense Cholesky), stopping rules and records.
        Returns None where an edge or vertex needs the general routines (an error rotation of 120 degrees or
        more, a retraction Newton's iteration does not make orthonormal, a non-finite linear system: what the
        general path handles or names): ``result`` then holds the iterations done, and its estimate the one to
        go on from.
        """
        kind = 0 if error == "chordal" else 1
        code, error_chi2, standard_chi2 = dense.start(R, t, kind, graph.measurement_rotations,
                                                      graph.measurement_translations, graph.information,
                                                      information if kind == 0 else None)
        if code or not (np.isfinite(error_chi2) and np.isfinite(standard_chi2)):
            return None
        result.initial_chi2 = result.final_chi2 = standard_chi2
        result.initial_error_chi2 = result.final_error_chi2 = error_chi2
        for iteration in range(max_iterations):
            t0 = time.perf_counter()
            code, (model_chi2, new_error_chi2, std_chi2, step_norm, finite, linearize_s, factorize_s,
                   solve_s) = dense.step(kind, error_chi2)
            seconds = time.perf_counter() - t0
            if code == accel.DENSE_NOT_POSITIVE_DEFINITE:
                return self._fatal(result, f"iteration {offset + iteration}: dense Cholesky: the leading minor of "
                                   f"order {int(model_chi2)} is not positive definite")
            if code:
                return None
            if not (finite and np.isfinite(new_error_chi2)):
                return self._fatal(result, f"iteration {offset + iteration}: non-finite step")
            dense.accept()
            R, t = dense.estimate()
            record = IterationRecord(
                iteration=offset + iteration, error=error, chi2=std_chi2, error_chi2=new_error_chi2, seconds=seconds,
                linearize_seconds=linearize_s, factorize_seconds=factorize_s, solve_seconds=solve_s,
                step_norm=step_norm)
            if _recorded(result, record, R, t, callback, error_chi2, model_chi2, relative_tolerance, model_tolerance,
                         opts.step_tolerance):
                return result
            error_chi2 = new_error_chi2
        result.message = f"stopped after {max_iterations} iterations"
        return result

    @staticmethod
    def _fatal(result: OptimizationResult, message: str) -> OptimizationResult:
        result.status, result.message = STATUS_FATAL, message
        return result

    @staticmethod
    def _suspects(graph: PoseGraph, information: np.ndarray, state: _State) -> np.ndarray:
        """:func:`suspect_edges` of the optimised error's terms, and of the standard ones (the chi2 reported)."""
        found = suspect_edges(information, state.e)
        if information.shape[-1] != 6 or state.e.shape[-1] != 6:
            i, j = graph.edge_i, graph.edge_j
            with np.errstate(all="ignore"):
                e = standard_error.residuals(state.R[i], state.t[i], state.R[j], state.t[j],
                                             graph.measurement_rotations, graph.measurement_translations)
            found = np.union1d(found, suspect_edges(graph.information, e))
        return found


def _recorded(result: OptimizationResult, record: IterationRecord, R: np.ndarray, t: np.ndarray, callback,
              previous_chi2: float, model_chi2: float, relative_tolerance: float, model_tolerance: float | None,
              step_tolerance: float) -> bool:
    """Add an iteration's record and estimate to ``result``, hand the record to ``callback``; True (``result``
    converged, with its message) when a stopping rule holds: the optimised chi2's relative change from
    ``previous_chi2``, the step's model's prediction ``model_chi2`` (with ``model_tolerance``), the step norm."""
    result.iterations.append(record)
    result.rotations, result.translations = R, t
    result.final_chi2, result.final_error_chi2 = float(record.chi2), float(record.error_chi2)
    if callback is not None:
        callback(record)
    new_chi2 = record.error_chi2
    if abs(previous_chi2 - new_chi2) / max(previous_chi2, 1e-300) < relative_tolerance:
        result.status, result.message = STATUS_CONVERGED, "relative chi2 change below tolerance"
    elif model_tolerance is not None and abs(new_chi2 - model_chi2) < model_tolerance * new_chi2:
        result.status, result.message = STATUS_CONVERGED, "the step's model predicted the chi2 to tolerance"
    elif record.step_norm < step_tolerance:
        result.status, result.message = STATUS_CONVERGED, "step norm below tolerance"
    else:
        return False
    return True


def _continued(first: OptimizationResult, second: OptimizationResult) -> OptimizationResult:
    """``second``, a run from where ``first`` ended, with ``first``'s iterations before its own and its start."""
    second.iterations = first.iterations + second.iterations
    second.damped_iterations = first.damped_iterations + second.damped_iterations
    second.initial_chi2, second.initial_error_chi2 = first.initial_chi2, first.initial_error_chi2
    return second


def _named(edges: np.ndarray, limit: int = 5) -> str:
    if edges.size == 0:
        return ""
    shown = ", ".join(str(int(k)) for k in edges[:limit])
    return f" (edges {shown}{', ...' if edges.size > limit else ''} not finite)"


def optimize(graph: PoseGraph, options: SolverOptions | None = None, **kwargs) -> OptimizationResult:
    """One-shot :class:`Optimizer` run; keyword arguments override ``options`` fields."""
    opts = options or SolverOptions()
    if kwargs:
        opts = replace(opts, **kwargs)
    return Optimizer(opts).optimize(graph)
