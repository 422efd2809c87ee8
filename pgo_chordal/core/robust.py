"""Robust kernels (Huber, Cauchy, Dynamic Covariance Scaling) and their IRLS use in the solver.

Every kernel acts on the per-edge squared Mahalanobis residual ``s = e^T Omega e``
(``Omega`` scaled by the edge weight, :attr:`pgo_chordal.core.graph.PoseGraph.edge_weights`).
An edge then costs ``rho(s)`` instead of ``s``; ``rho(0) = 0``, ``rho'(0) = 1``.
Iteratively reweighted least squares: at the current estimate each edge's information
is scaled by ``w = rho'(s)`` and one Gauss-Newton / LM step is taken on the weighted
quadratic cost. Its gradient ``sum_k w_k J_k^T Omega_k e_k`` is half the gradient of
``sum_k rho(s_k)``, the cost the solver then minimises and reports as ``error_chi2``
(g2o's ``BaseEdge::constructQuadraticForm`` builds the same system: ``rho[1] Omega``).

Kernels (``delta`` as g2o's ``RobustKernel::delta()``: a residual norm for Huber and
Cauchy, a chi2 value ``phi`` for DCS):

* Huber (``RobustKernelHuber``): ``rho(s) = s`` for ``s <= delta^2``, else
  ``2 delta sqrt(s) - delta^2``; ``w = min(1, delta / sqrt(s))``.
* Cauchy (``RobustKernelCauchy``): ``rho(s) = delta^2 log(1 + s / delta^2)``;
  ``w = 1 / (1 + s / delta^2)``.
* DCS, Agarwal et al. 2013 (``RobustKernelDCS``, ``phi = delta``): the information is
  scaled by ``w = min(1, 2 phi / (phi + s))^2``. The cost with that derivative is
  ``rho(s) = s`` for ``s <= phi``, else ``3 phi - 4 phi^2 / (phi + s)`` (bounded by
  ``3 phi``: wrong constraints stop pulling). g2o reports ``w s`` as the edge's robust
  chi2 instead, which is *not* the integral of its own weight;
  :func:`g2o_robust_chi2_per_edge` reproduces g2o's figure, :func:`cost` is what
  the solver minimises (its LM gain ratio and stopping test need the cost whose
  gradient the weighted system is). For Huber and Cauchy both agree. The weight is the
  paper's (and g2o's original ``RobustKernelDCS``); the g2o in ``g2opy`` linearises DCS
  with ``d(w s)/ds = 4 phi^2 (phi - s) / (phi + s)^3`` instead (measured: its GN step
  matches ours with that weight to 1e-10), negative beyond ``phi``, i.e. an indefinite
  system: not usable for Gauss-Newton.

Defaults (:data:`DEFAULT_DELTA`): every kernel leaves an edge untouched up to the 95%
quantile ``q = 12.59`` of chi2 with 6 degrees of freedom (an inlier's standard residual):
Huber and Cauchy ``delta = sqrt(q)``, DCS ``phi = q``. In the *chordal* error ``s`` is the
chordal Mahalanobis norm (12-D residual, unscented-projected 12x12 information with the
``epsilon`` floor): close to the standard ``s`` for small errors, different for large
ones, so widths are in that metric. Caveat (measured on :mod:`pgo_chordal.sim.simulator`'s garage):
with the default ``epsilon = 0.1`` every singular value of the 12-D covariance of a
centimetre / sub-degree edge is below the floor, so ``Omega_bar ~ 10 I`` for *every* edge
(odometry and loop closures alike): the metric no longer says that odometry is precise,
satisfying a wrong loop closure by bending the odometry becomes the cheaper robust
optimum, and no width separates outliers (DCS: ATE 11.6 m vs 0.22 m clean). With the
paper's ``epsilon = 1e-6`` for anisotropic noise the chordal kernels behave as the
standard ones (same ATE as the clean graph).

Which edges: ``robust_edges = "loop_closures"`` (default) robustifies every edge *not*
marked :data:`~pgo_chordal.core.graph.EDGE_KIND_ODOMETRY` (odometry is trusted), ``"all"``
every edge. Reports: the solver's ``chi2`` stays the plain standard chi2 (with edge
weights); :func:`robust_standard_chi2` gives the kernel applied to the standard
residuals. With kernel ``"none"`` and all edge weights 1 the solver is untouched.
"""

from __future__ import annotations

import copy

import numpy as np

from pgo_chordal.core import standard_error
from pgo_chordal.core.errors import SolverError
from pgo_chordal.core.graph import EDGE_KIND_ODOMETRY, PoseGraph

__all__ = [
    "DEFAULT_DELTA",
    "KERNELS",
    "ROBUST_EDGES",
    "RobustProblem",
    "cost",
    "g2o_robust_chi2_per_edge",
    "is_plain",
    "per_edge_chi2",
    "resolve_delta",
    "robust_edge_mask",
    "robust_standard_chi2",
    "validate_options",
    "weight",
    "wrap_problem",
]

KERNELS = ("none", "huber", "cauchy", "dcs")
ROBUST_EDGES = ("all", "loop_closures")

_CHI2_6DOF_95 = 12.591587243743977  # scipy.stats.chi2.ppf(0.95, 6)
DEFAULT_DELTA = {"huber": float(np.sqrt(_CHI2_6DOF_95)), "cauchy": float(np.sqrt(_CHI2_6DOF_95)),
                 "dcs": _CHI2_6DOF_95}
"""Kernel width when ``robust_delta`` is ``None`` (module docstring)."""


# ----------------------------------------------------------------------------- kernels
def cost(kernel: str, s: np.ndarray, delta: float) -> np.ndarray:
    """``rho(s)`` elementwise for ``s >= 0`` (module docstring); ``"none"``: ``s``."""
    s = np.asarray(s, dtype=float)
    if kernel == "none":
        return s.copy()
    if kernel == "huber":
        d2 = delta * delta
        return np.where(s <= d2, s, 2.0 * delta * np.sqrt(s) - d2)
    if kernel == "cauchy":
        d2 = delta * delta
        return d2 * np.log1p(s / d2)
    if kernel == "dcs":
        return np.where(s <= delta, s, 3.0 * delta - 4.0 * delta * delta / (delta + s))
    raise SolverError(f"robust kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")


def weight(kernel: str, s: np.ndarray, delta: float) -> np.ndarray:
    """``w = rho'(s)`` elementwise: the factor on an edge's information in one IRLS step."""
    s = np.asarray(s, dtype=float)
    if kernel == "none":
        return np.ones_like(s)
    if kernel == "huber":
        with np.errstate(divide="ignore"):
            return np.where(s <= delta * delta, 1.0, delta / np.sqrt(s))
    if kernel == "cauchy":
        return 1.0 / (1.0 + s / (delta * delta))
    if kernel == "dcs":
        return np.minimum(1.0, 2.0 * delta / (delta + s)) ** 2
    raise SolverError(f"robust kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")


def g2o_robust_chi2_per_edge(kernel: str, s: np.ndarray, delta: float) -> np.ndarray:
    """g2o's ``rho[0]``: what ``SparseOptimizer::activeRobustChi2`` sums (DCS: ``w s``, else :func:`cost`)."""
    if kernel == "dcs":
        return weight(kernel, s, delta) * np.asarray(s, dtype=float)
    return cost(kernel, s, delta)


def resolve_delta(kernel: str, delta: float | None) -> float:
    """``delta``, or the kernel's default (:data:`DEFAULT_DELTA`) when ``None``."""
    if kernel == "none":
        return 0.0
    return DEFAULT_DELTA[kernel] if delta is None else float(delta)


def validate_options(kernel: str, delta: float | None, edges: str) -> None:
    """Raise :class:`SolverError` unless the robust options are usable."""
    if kernel not in KERNELS:
        raise SolverError(f"robust_kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    if edges not in ROBUST_EDGES:
        raise SolverError(f"robust_edges must be one of {', '.join(ROBUST_EDGES)}, got {edges!r}")
    if delta is not None and not (np.isfinite(delta) and delta > 0):
        raise SolverError(f"robust_delta must be a positive finite number or None, got {delta!r}")


def robust_edge_mask(edge_kinds: np.ndarray, edges: str) -> np.ndarray:
    """``(M,)`` bool: which edges the kernel applies to (``"loop_closures"``: all but odometry)."""
    if edges == "all":
        return np.ones(edge_kinds.shape, dtype=bool)
    return np.asarray(edge_kinds) != EDGE_KIND_ODOMETRY


def per_edge_chi2(e: np.ndarray, information: np.ndarray) -> np.ndarray:
    """``s_k = e_k^T Omega_k e_k``, shape ``(M,)``."""
    return np.einsum("md,md->m", e, (information @ e[..., None])[..., 0])


def _robust_sum(kernel: str, s: np.ndarray, delta: float, mask: np.ndarray) -> float:
    return float(np.sum(np.where(mask, cost(kernel, s, delta), s)))


def robust_standard_chi2(graph: PoseGraph, R: np.ndarray, t: np.ndarray, kernel: str,
                         delta: float | None = None, edges: str = "loop_closures") -> float:
    """``sum_k rho(s_k)`` over the standard residuals at ``(R, t)`` (edge weights applied, kernel on ``edges``)."""
    validate_options(kernel, delta, edges)
    i, j = graph.edge_i, graph.edge_j
    e = standard_error.residuals(R[i], t[i], R[j], t[j], graph.measurement_rotations,
                                 graph.measurement_translations)
    s = per_edge_chi2(e, graph.information * graph.edge_weights[:, None, None])
    return _robust_sum(kernel, s, resolve_delta(kernel, delta), robust_edge_mask(graph.edge_kinds, edges))


# ----------------------------------------------------------------------------- solver hook
def _with_information(problem, information: np.ndarray):
    # the problem's arrays derived from the graph are shared; only the information differs
    scaled = copy.copy(problem)
    scaled.information = information
    return scaled


class RobustProblem:
    """A solver problem (``pgo_chordal.core.solver._Problem`` interface) with edge weights and an IRLS kernel.

    ``evaluate`` returns the base problem's state with ``error_chi2`` replaced by the
    robust cost; ``linear_system_at`` assembles with every robustified edge's
    information scaled by ``rho'(s)`` at that state; ``state_standard_chi2`` is the plain
    standard chi2 with the edge weights.
    """

    def __init__(self, base, graph: PoseGraph, kernel: str, delta: float | None, edges: str) -> None:
        validate_options(kernel, delta, edges)
        self.error = base.error
        self.graph = graph
        self.kernel = kernel
        self.delta = resolve_delta(kernel, delta)
        self._base = base
        weights = np.array(graph.edge_weights, dtype=float)
        self._edge_weights = None if np.all(weights == 1.0) else weights
        self._plain = (base if self._edge_weights is None
                       else _with_information(base, base.information * weights[:, None, None]))
        self.information = self._plain.information
        self._mask = robust_edge_mask(graph.edge_kinds, edges)
        # the kernel's edges (loop closures: a few percent of a drive's): s only there, the rest is the base's chi2
        self._robust = np.flatnonzero(self._mask)
        self._robust_information = self.information[self._robust]
        self._last: tuple[object, np.ndarray] | None = None

    def _robust_chi2(self, state) -> np.ndarray:
        return per_edge_chi2(state.e[self._robust], self._robust_information)

    def _weights(self, s: np.ndarray) -> np.ndarray:
        w = np.ones(self._mask.shape)
        w[self._robust] = weight(self.kernel, s, self.delta)
        return w

    def irls_weights(self, state) -> np.ndarray:
        """``(M,)`` IRLS weights ``rho'(s)`` at an evaluated state (1 on edges the kernel skips)."""
        if self._last is not None and self._last[0] is state:
            return self._last[1]
        return self._weights(self._robust_chi2(state))

    def evaluate(self, R, t):
        state = self._plain.evaluate(R, t)
        if self.kernel != "none":
            s = self._robust_chi2(state)
            # the base chi2 sums s over every edge: the kernel's edges trade s for rho(s)
            state.error_chi2 = float(state.error_chi2 + np.sum(cost(self.kernel, s, self.delta) - s))
            self._last = (state, self._weights(s))
        return state

    def linear_system_at(self, state, pattern):
        if self.kernel == "none":
            return self._plain.linear_system_at(state, pattern)
        w = self.irls_weights(state)
        return _with_information(self._base, self.information * w[:, None, None]).linear_system_at(state, pattern)

    def linear_system(self, R, t, pattern):
        state = self.evaluate(R, t)
        return self.linear_system_at(state, pattern), state.e

    def state_standard_chi2(self, state) -> float:
        if self._edge_weights is None and (self.kernel == "none" or self.error != "standard"):
            return self._base.state_standard_chi2(state)
        e = self._base.standard_residuals(state)[0]
        information = self.graph.information
        if self._edge_weights is not None:
            information = information * self._edge_weights[:, None, None]
        return float(np.sum(per_edge_chi2(e, information)))

    def error_chi2(self, R, t) -> float:
        return self.evaluate(R, t).error_chi2

    def standard_chi2(self, R, t) -> float:
        return self.state_standard_chi2(self.evaluate(R, t))

    def retract(self, R, t, dx):
        return self._base.retract(R, t, dx)


def is_plain(graph: PoseGraph, kernel: str) -> bool:
    """Whether there is nothing to do: kernel ``"none"`` and every edge weight 1 (the plain least squares)."""
    return kernel == "none" and bool(np.all(graph.edge_weights == 1.0))


def wrap_problem(problem, graph: PoseGraph, kernel: str, delta: float | None, edges: str):
    """``problem`` itself when there is nothing to do (:func:`is_plain`), else a :class:`RobustProblem`."""
    if is_plain(graph, kernel):
        return problem
    return RobustProblem(problem, graph, kernel, delta, edges)
