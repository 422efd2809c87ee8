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

Procedure (:func:`optimize_with_gate`, the one the back-end runs when new loop closures arrived since
the last optimisation; the graph is append-only, a rejected edge stays with weight 0):

1. optimise with a robust kernel on the loop closures (default DCS, :mod:`pgo_chordal.core.robust`),
   so a wrong loop closure cannot drag the map onto itself and its residual stays large;
2. gate the candidates at that optimum. When none is rejected and every closure is inside the
   kernel's width there (all IRLS weights 1), the robust cost equals the plain one around it: the
   robust optimum is the result (a plain re-optimisation would start at its own optimum);
3. second opinion when some are rejected: a correct closure after a large drift gets almost no
   weight from the kernel started at the odometry, so its residual stays large. What the new
   closures cost the map -- the increase of the plain optimum's chi2 with them over the optimum
   without them (the innovation's chi2 for a linear problem) -- is compared with ``max_ratio``
   times the ``quantile`` of chi2 with ``6 K`` dof (``K`` candidates): a wrong closure strains the
   odometry, a correct one does not. Within it, all candidates are accepted and the plain optimum
   with them is the result;
4. otherwise weight 0 on every rejected candidate and a plain re-optimisation from the robust
   optimum (the maximum-likelihood estimate over the accepted measurements).

Measured (test/core/test_robust.py, simulated garage, 717 keyframes, 44 loop closures plus 5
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
from pgo_chordal.core.solver import STATUS_FATAL, STATUS_INTERRUPTED, OptimizationResult, Optimizer, SolverOptions

__all__ = ["GateOptions", "GateResult", "GatedOptimization", "edge_standard_chi2", "normalized_residual_gate",
           "optimize_with_gate", "plain_stage_options"]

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


@dataclass(frozen=True)
class GateOptions:
    """The gate's settings: the kernel of the robust stage, the test, whether the second opinion runs."""

    robust_kernel: str = "dcs"
    robust_delta: float | None = None
    quantile: float = DEFAULT_QUANTILE
    max_ratio: float = DEFAULT_MAX_RATIO
    second_opinion: bool = True


@dataclass
class GatedOptimization:
    """What :func:`optimize_with_gate` did.

    ``result``: the estimate it ends with (the last stage's), with the first stage's initial chi2 and
    the iterations of every stage; ``gate``: the decisions on the candidates (``None`` when there were
    none, or the robust stage was fatal); ``stages``: every optimisation run, in order.
    """

    result: OptimizationResult
    gate: GateResult | None
    stages: list[OptimizationResult]

    @property
    def rejected_indices(self) -> np.ndarray:
        return self.gate.rejected_indices if self.gate is not None else np.zeros(0, dtype=np.int64)


def _merged(stages: list[OptimizationResult]) -> OptimizationResult:
    first, last = stages[0], stages[-1]
    return replace(last, initial_chi2=first.initial_chi2, initial_error_chi2=first.initial_error_chi2,
                   iterations=[it for stage in stages for it in stage.iterations])


def plain_stage_options(options: SolverOptions, gate_options: GateOptions | None = None) -> SolverOptions:
    """The options of :func:`optimize_with_gate`'s plain stage (its only stage when there is no candidate): ``options``
    without a kernel, the gate's ``robust_delta``."""
    return replace(options, robust_kernel="none", robust_delta=(gate_options or GateOptions()).robust_delta)


def optimize_with_gate(graph: PoseGraph, options: SolverOptions | None = None, candidates=None, *,
                       gate_options: GateOptions | None = None, optimizer: Optimizer | None = None,
                       rotations: np.ndarray | None = None, translations: np.ndarray | None = None,
                       interrupt=None) -> GatedOptimization:
    """The module's procedure: robust stage, gate, second opinion, weight 0 on the rejected, plain stage.

    ``options``: everything but the kernel (the robust stage uses ``gate_options.robust_kernel``, the
    others none; ``robust_edges`` is kept). ``candidates``: edge indices to gate (default: every loop
    closure with a non-zero weight); none gives one plain run. The weights of the rejected candidates
    are set to 0 in ``graph`` (its poses are not modified). A fatal robust stage is returned as it is.
    ``optimizer``: reuse one (its caches); its own options are never changed. ``interrupt``: given to every
    stage (:meth:`~pgo_chordal.core.solver.Optimizer.optimize`); an interrupted stage is returned as it is.
    """
    gate_options = gate_options or GateOptions()
    base = options or (optimizer.options if optimizer is not None else SolverOptions())
    if candidates is None:
        candidates = np.flatnonzero((graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE) & (graph.edge_weights > 0))
    candidates = np.asarray(candidates, dtype=np.int64).reshape(-1)
    plain_options = plain_stage_options(base, gate_options)
    robust_options = replace(base, robust_kernel=gate_options.robust_kernel, robust_delta=gate_options.robust_delta)
    plain_options.validate()
    robust_options.validate()
    optimizer = optimizer or Optimizer(plain_options)
    if candidates.size == 0:
        only = optimizer.optimize(graph, rotations, translations, options=plain_options, interrupt=interrupt)
        return GatedOptimization(only, None, [only])
    robust = optimizer.optimize(graph, rotations, translations, options=robust_options, interrupt=interrupt)
    if robust.status in (STATUS_FATAL, STATUS_INTERRUPTED):
        return GatedOptimization(robust, None, [robust])
    gate = normalized_residual_gate(graph, robust.rotations, robust.translations, candidates,
                                    quantile=gate_options.quantile, max_ratio=gate_options.max_ratio)
    stages = [robust]
    if not gate.rejected_indices.size:
        weights = optimizer.robust_weights(graph, robust.rotations, robust.translations, options=robust_options)
        if np.all(weights == 1.0):
            return GatedOptimization(robust, gate, stages)
    elif gate_options.second_opinion:
        plain = optimizer.optimize(graph, rotations, translations, options=plain_options, interrupt=interrupt)
        saved = graph.edge_weights[candidates].copy()
        graph.set_edge_weight(candidates, 0.0)
        without = optimizer.optimize(graph, rotations, translations, options=plain_options, interrupt=interrupt)
        graph.set_edge_weight(candidates, saved)
        stages += [plain, without]
        interrupted = [stage for stage in (plain, without) if stage.status == STATUS_INTERRUPTED]
        if interrupted:
            return GatedOptimization(interrupted[0], None, stages)
        if STATUS_FATAL not in (plain.status, without.status):
            increase = plain.final_chi2 - without.final_chi2
            threshold = gate_options.max_ratio * float(chi2_distribution.ppf(gate_options.quantile,
                                                                              STANDARD_DOF * candidates.size))
            if increase <= threshold:
                accepted_all = replace(gate, accepted=np.ones_like(gate.accepted))
                return GatedOptimization(_merged([robust, without, plain]), accepted_all, [robust, without, plain])
    if gate.rejected_indices.size:
        graph.set_edge_weight(gate.rejected_indices, 0.0)
    stages.append(optimizer.optimize(graph, robust.rotations, robust.translations, options=plain_options,
                                     interrupt=interrupt))
    if stages[-1].status == STATUS_INTERRUPTED:
        return GatedOptimization(stages[-1], None, stages)
    return GatedOptimization(_merged(stages), gate, stages)
