"""Loop-closure consistency gate: accept or reject loop closures by their residual at the optimum.

The test (:func:`normalized_residual_gate`), like rtabmap's ``RGBD/OptimizeMaxError``:
after an optimisation, each candidate edge ``k`` has the standard squared Mahalanobis
residual ``s_k = e_k^T Omega_k e_k`` (g2o ``EDGE_SE3:QUAT`` residual, the edge's own 6x6
information, *without* its edge weight or any kernel: the question is whether the
measurement agrees with the map). For a correct measurement ``s_k`` is at most chi2 with
``dof = 6`` degrees of freedom (less at the optimum, which partly fits the edge), so the
normalised residual ``ratio_k = s_k / chi2_quantile(quantile, dof)`` is below 1 with
probability ``>= quantile``. An edge is accepted when ``ratio_k <= max_ratio``. The
standard residual is used whatever error function the solver optimised: its metric is
the one the measurement's covariance is given in (the chordal ``s`` depends on the
information projection and its ``epsilon`` floor).

Defaults: ``quantile = 0.99`` (``chi2_6 = 16.81``), ``max_ratio = 1``: a correct loop
closure is rejected with probability <= 1%; a wrong one of the kind front-ends produce
(metres and tens of degrees off, centimetre covariance) has ``s`` in the thousands.

Procedure (:func:`optimize_with_gate`), what the back-end runs when new loop closures
arrived since the last optimisation:

1. optimise with a robust kernel on the loop closures (default DCS, :mod:`pgo_chordal.core.robust`),
   so a wrong loop closure cannot drag the map onto itself and its residual stays large;
2. gate the new loop closures at that optimum;
3. ``graph.set_edge_weight(k, 0)`` for every rejected one (the graph is append-only: the
   edge stays, disabled);
4. re-optimise from the robust optimum with the final options (default: no kernel, i.e.
   the maximum-likelihood estimate over the accepted measurements).

Measured (test/test_robust.py, simulated garage, 717 keyframes, 44 loop closures plus 5
wrong ones, from odometry): position ATE 0.152 m without the wrong ones, 12.1 m (standard)
/ 11.2 m (chordal, ``epsilon = 1e-6``) with them and no robust handling, 0.152 m with
DCS + gate (exactly the 5 wrong ones rejected). The chordal error with ``epsilon = 0.1``
needs care: see :mod:`pgo_chordal.core.robust` (its robust optimum is wrong; the gate then
still rejected the 5 wrong closures, but 11 correct ones with them).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2 as chi2_distribution

from pgo_chordal.core import standard_error
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, PoseGraph
from pgo_chordal.core.robust import per_edge_chi2
from pgo_chordal.core.solver import STATUS_FATAL, OptimizationResult, Optimizer, SolverOptions

__all__ = ["GateResult", "GatedOptimization", "edge_standard_chi2", "normalized_residual_gate", "optimize_with_gate"]

STANDARD_DOF = 6
DEFAULT_QUANTILE = 0.99
DEFAULT_MAX_RATIO = 1.0


@dataclass(frozen=True)
class GateResult:
    """Per candidate edge: its index, ``s``, the normalised residual and the decision."""

    edge_indices: np.ndarray  # (K,) int64
    chi2: np.ndarray  # (K,) s_k at the optimum
    ratio: np.ndarray  # (K,) s_k / chi2_quantile(quantile, dof)
    accepted: np.ndarray  # (K,) bool
    threshold_chi2: float  # max_ratio * chi2_quantile(quantile, dof)

    @property
    def accepted_indices(self) -> np.ndarray:
        return self.edge_indices[self.accepted]

    @property
    def rejected_indices(self) -> np.ndarray:
        return self.edge_indices[~self.accepted]


def edge_standard_chi2(graph: PoseGraph, R: np.ndarray, t: np.ndarray, edge_indices) -> np.ndarray:
    """``s_k = e_k^T Omega_k e_k`` (standard residual, unweighted 6x6 information) of the given edges."""
    k = np.asarray(edge_indices, dtype=np.int64).reshape(-1)
    i, j = graph.edge_i[k], graph.edge_j[k]
    e = standard_error.residuals(R[i], t[i], R[j], t[j], graph.measurement_rotations[k],
                                 graph.measurement_translations[k])
    return per_edge_chi2(e, graph.information[k])


def normalized_residual_gate(graph: PoseGraph, R: np.ndarray, t: np.ndarray, edge_indices, *,
                             quantile: float = DEFAULT_QUANTILE, max_ratio: float = DEFAULT_MAX_RATIO) -> GateResult:
    """Accept edge ``k`` iff ``s_k <= max_ratio * chi2_quantile(quantile, 6)`` at the poses ``(R, t)``.

    ``edge_indices``: the candidates (typically the loop closures added since the last
    optimisation); ``(R, t)``: the optimised poses. A non-finite ``s_k`` is rejected.
    """
    if not (0.0 < quantile < 1.0):
        raise ValueError(f"quantile must be in (0, 1), got {quantile!r}")
    if not (max_ratio > 0 and np.isfinite(max_ratio)):
        raise ValueError(f"max_ratio must be a positive finite number, got {max_ratio!r}")
    k = np.asarray(edge_indices, dtype=np.int64).reshape(-1)
    s = edge_standard_chi2(graph, np.asarray(R, dtype=float), np.asarray(t, dtype=float), k)
    reference = float(chi2_distribution.ppf(quantile, STANDARD_DOF))
    ratio = s / reference
    accepted = np.isfinite(ratio) & (ratio <= max_ratio)
    return GateResult(k, s, ratio, accepted, max_ratio * reference)


@dataclass
class GatedOptimization:
    """What :func:`optimize_with_gate` did: the robust run, the gate, the final run."""

    robust: OptimizationResult
    gate: GateResult
    final: OptimizationResult


def optimize_with_gate(graph: PoseGraph, options: SolverOptions | None = None, candidates=None, *,
                       robust_kernel: str = "dcs", robust_delta: float | None = None,
                       final_kernel: str = "none", quantile: float = DEFAULT_QUANTILE,
                       max_ratio: float = DEFAULT_MAX_RATIO, optimizer: Optimizer | None = None,
                       rotations: np.ndarray | None = None,
                       translations: np.ndarray | None = None) -> GatedOptimization:
    """The module's procedure: robust optimisation, gate, weight 0 on the rejected, re-optimisation.

    ``candidates``: edge indices to gate (default: every loop closure with a non-zero
    weight). ``options`` supplies everything but the kernel (``robust_kernel`` /
    ``robust_delta`` for step 1, ``final_kernel`` for step 4; ``robust_edges`` is kept).
    The graph's edge weights are modified in place; its poses are not. A fatal robust
    run is returned as is (gate on its last finite estimate, no re-optimisation).
    ``optimizer``: reuse one (its caches) -- its options are replaced per step.
    """
    base = options or (optimizer.options if optimizer is not None else SolverOptions())
    if candidates is None:
        candidates = np.flatnonzero((graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE) & (graph.edge_weights > 0))
    robust_options = replace(base, robust_kernel=robust_kernel, robust_delta=robust_delta)
    final_options = replace(base, robust_kernel=final_kernel, robust_delta=robust_delta)
    optimizer = optimizer or Optimizer(robust_options)
    optimizer.options = robust_options
    robust_options.validate()
    final_options.validate()
    robust = optimizer.optimize(graph, rotations, translations)
    gate = normalized_residual_gate(graph, robust.rotations, robust.translations, candidates,
                                    quantile=quantile, max_ratio=max_ratio)
    if robust.status == STATUS_FATAL:
        return GatedOptimization(robust, gate, robust)
    if gate.rejected_indices.size:
        graph.set_edge_weight(gate.rejected_indices, 0.0)
    optimizer.options = final_options
    final = optimizer.optimize(graph, robust.rotations, robust.translations)
    optimizer.options = base
    return GatedOptimization(robust, gate, final)
