"""The ROS-free logic of the pose-graph back-end node: keyframes, matching, optimisation jobs.

The rclpy node only wires topics, services and timers to :class:`PoseGraphBackend`;
messages are converted to plain values by ``msg_adapters`` first. Everything here is
plain numpy and can be driven from tests or an offline replay.

Conventions
-----------

* Stamps are integer nanoseconds; every duration in :class:`BackendConfig` is in
  nanoseconds too (the node converts its seconds-valued parameters).
* Poses are ``(R (3, 3), t (3,))`` as in :mod:`pgo_chordal.core.se3`. An odometry input is
  the cumulative pose ``odom_T_base`` at its stamp. A loop closure is the pose of the
  robot at ``t_j`` expressed in the robot frame at ``t_i``: it becomes an edge
  ``kf(t_i) -> kf(t_j)`` measuring ``X_i^-1 X_j``.
* Covariances arrive in the *standard* parametrisation ``(x, y, z, q_x, q_y, q_z)``
  (``msg_adapters`` converts ROS's ``(x, y, z, rot_x, rot_y, rot_z)``); ``None`` means
  the message had none, and a configured default is used and counted. Information
  matrices are their inverses, in the same parametrisation (the graph's convention).
  A rotation standard deviation ``s`` rad is a quaternion-vector standard deviation
  ``s / 2``.
* Vertex ids are keyframe indices ``0, 1, 2, ...`` in stamp order; keyframe 0 (the
  first odometry message) is the gauge, fixed at its odometry pose, so ``map`` and
  ``odom`` coincide until the first correction.

Keyframes (the "sealed / pending" design)
-----------------------------------------

The graph is append-only, so an odometry edge cannot be split once it exists. A
keyframe therefore goes through two stages:

1. **pending**: the keyframe policy (travelled path length, rotation angle or elapsed
   time since the latest keyframe, whichever first reaches its threshold) picks an
   odometry sample; it waits in a small sorted list, not yet in the graph;
2. **sealed**: once it is ``seal_delay_ns`` older than the newest odometry (or as soon
   as a loop closure needs it), it is appended to the graph as a vertex, with the
   odometry edge from the previous sealed keyframe.

Loop-closure stamps: matching, insertion, offset compensation
-------------------------------------------------------------

Every odometry sample is kept in an :class:`~pgo_chordal.backend.odometry_history.OdometryHistory`
(growable numpy arrays, 112 bytes per sample, bounded by ``odometry_history_max_samples``:
the default 360 000 samples are 5 hours at 20 Hz, 40 MB). A loop-closure stamp ``t`` is
placed, in this order:

1. **nearest keyframe within** ``stamp_tolerance_ns`` (sealed or pending): matched to it;
2. else, when ``t`` is later than the last sealed keyframe, **a keyframe is inserted** at
   ``t`` from the odometry (the history's samples of the last ``odometry_buffer_duration_ns``,
   at most ``odometry_buffer_max_samples`` of them, one of them within the tolerance of
   ``t``): the pose is interpolated between the two neighbouring samples
   (``R = R_a exp(tau log(R_a^T R_b))``, ``t`` linear: exact for motion linear in
   translation with a constant angular velocity, within the odometry's own accuracy at
   its usual rates), or the nearest sample when ``t`` is just outside the samples' span.
   The inserted keyframe joins the pending list, and the keyframes up to it are sealed in
   stamp order, so every odometry edge joins two keyframes consecutive in time and
   nothing is ever split. ``seal_delay_ns`` is the window in which insertion is exact:
   set it above the loop-closure front-end's latency (``seal_delay_ns = 0`` seals at once);
3. else **nearest keyframe within** ``loop_closure_match_window_ns`` (older stamps, between
   sealed keyframes): matched to it;
4. else rejected (``unmatched_stamp_i`` / ``unmatched_stamp_j``), and so is a stamp in
   cases 1 and 3 with no odometry sample within the tolerance of it.

**Offset compensation.** A stamp ``t`` matched to a keyframe ``k`` at another stamp
``t_k`` (cases 1 and 3) is moved onto the keyframe with the odometry between them,
``D = odom_k^-1 odom(t)`` (``odom(t)`` from the history, interpolated as above): the edge
``k_i -> k_j`` measures ``Z' = D_i Z D_j^-1``, i.e. ``(odom_ki^-1 odom(t_i)) Z
(odom(t_j)^-1 odom_kj)``, the relative pose of the two *keyframes* when the odometry over
the short offsets is right (with ground-truth odometry ``Z'`` is the true relative pose of
the keyframes). Its covariance grows by the odometry's over each offset, as the configured
model gives it for an odometry edge between ``t_k`` and ``t`` (``"distance"``:
``max(d, floor) * diag(s_t^2, (s_r / 2)^2)`` with ``d`` the path length travelled between
them; ``"fixed"``: one edge's covariance, the model having no notion of length; source
``"message"``: the rotated difference of the two cumulative covariances), transported to
the right end of the product with the adjoint (first order, :func:`compensate_loop_closure`).
It is not negligible: with the default sigmas (0.05 m per sqrt(m)) an offset over 0.5 m of
path adds a 0.035 m sigma to a loop closure of 0.1 m. A stamp equal to its keyframe's is
used as is (no composition, bit-identical). A stamp within the tolerance of a keyframe with
no odometry known at it (older than the history, dropped from its old end, or just after the
newest sample) is used uncompensated and counted (``loop_closure_stamps_uncompensated``).

Checkpoints
-----------

:meth:`PoseGraphBackend.checkpoint_state` returns everything needed to go on (graph, estimate,
sealed and pending keyframes, odometry history, counters, optimisation records and state) as
arrays plus a JSON-ready dictionary; :meth:`PoseGraphBackend.from_checkpoint` rebuilds the
back-end from them (:mod:`pgo_chordal.io.checkpoint` writes them as one file). Fed the same inputs
afterwards, it computes what the uninterrupted back-end computes.

Odometry edge information
-------------------------

``odometry_covariance_source = "config"``, per-axis sigmas
``odometry_sigma_translation_m`` (x, y, z) and ``odometry_sigma_rotation_rad``
(roll, pitch, yaw) with ``odometry_noise_model``:

* ``"fixed"``: ``Sigma = diag(s_t^2, (s_r / 2)^2)`` for every edge, whatever its length;
* ``"distance"``: the sigmas are per square-root metre of travelled path, the variance
  grows linearly with the path length ``d`` of the edge (a random walk):
  ``Sigma = max(d, odometry_distance_floor_m) * diag(s_t^2, (s_r / 2)^2)``. The chain's
  total covariance is then independent of where keyframes are put; the floor keeps
  turning on the spot from becoming overconfident.

``odometry_covariance_source = "message"``: the messages carry the *cumulative*
covariance ``C_k`` of ``odom_T_base`` (standard parametrisation, odom-frame axes). The
edge ``i -> j`` gets ``Sigma = max_L(B (C_j - C_i) B^T, F)`` with ``B = diag(R_i^T, R_i^T)``
(odom axes into the frame of keyframe i, where the edge is expressed) and ``max_L`` the
Loewner-order maximum with the floor ``F = diag(floor sigmas^2)``: the eigenvalues of
``F^-1/2 (.) F^-1/2`` are clipped at 1. This is the increment covariance of a random
walk whose per-step noise is independent of the past; it ignores the coupling of the
rotation uncertainty at ``i`` into the position at ``j`` (lever arm), and a front-end
that publishes a constant covariance gives the floor. If either endpoint's message had
no covariance, the config model is used for that edge and counted as a default.

Optimisation jobs
-----------------

Each accepted loop closure makes the graph *dirty*; :meth:`PoseGraphBackend.optimization_due`
says when to run. :meth:`~PoseGraphBackend.start_optimization` takes, under the lock, a
snapshot: the solver's own copy of the graph (grown by the edges added since the last
run, so the one :class:`~pgo_chordal.core.solver.Optimizer` keeps its cached projected
information) and the current estimate as the warm start. :meth:`~PoseGraphBackend.run_job`
runs the optimiser without the lock, on any thread. :meth:`~PoseGraphBackend.finish_optimization`
applies the result under the lock (and the gate's decisions, below): the snapshot's vertices take the optimised poses,
keyframes sealed meanwhile are carried over by odometry,
``X_new = X*_a odom_a^-1 odom_new`` with ``a`` the last keyframe of the snapshot, and
loop closures accepted meanwhile stay pending, so any number of them are coalesced into
one next run. A fatal result (or a non-finite one, or an exception in the optimiser)
leaves the estimate unchanged and is counted. Only one job runs at a time.

Wrong loop closures
-------------------

The solver runs with ``robust_kernel`` (default DCS, :mod:`pgo_chordal.core.robust`) on the loop
closures. With ``consistency_gate`` (default on), a run whose snapshot holds loop closures not
yet gated follows :func:`pgo_chordal.core.consistency.optimize_with_gate`: the robust optimisation,
then the gate on those new closures (standard normalised residual at the robust optimum against
``gate_max_ratio`` times the ``gate_quantile`` chi2 quantile), weight 0 on the rejected ones, and
a re-optimisation without kernel from the robust optimum (the maximum-likelihood estimate over the
accepted closures) -- skipped when nothing was rejected and every kernel weight is 1 at the robust
optimum, which is then already that estimate (:meth:`pgo_chordal.core.solver.Optimizer.robust_weights`);
runs with nothing new to gate use no kernel either. When the gate rejects
something, a second opinion first: a correct loop closure after a drift far beyond its own
covariance looks like an outlier to the kernel started from the odometry (it gets almost no weight,
so its residual stays large: on test_backend's circle, 1.7 m of drift and 1 cm closures, every
closure was rejected). So the plain optima with and without the new closures are computed; when
the chi2 increase ``chi2_with - chi2_without`` (for a linear problem the new closures' innovation
chi2 against the map's predicted uncertainty) is within ``gate_max_ratio`` times the
``gate_quantile`` quantile of chi2 with ``6 K`` dof (``K`` new closures), all are accepted and the
optimum with them is the result. A wrong closure strains the odometry and the other closures: its
increase is far above (garage_outliers.mcap: all 5 caught, no correct one lost). The record of a
gated run covers every stage (initial chi2 of the first, final of the last, all iterations) and gives
``loop_closures_gated``, ``loop_closures_rejected`` and ``rejected_edges`` (edge indices).
Rejections are applied with the result (never by a fatal run): the edge stays in the graph with
weight 0 (:meth:`PoseGraphBackend.edge_accepted` is false for it), the closure moves from
``loop_closures_accepted`` to ``loop_closures_rejected_by_reason["inconsistent"]`` (so
``loop_closures_accepted`` counts the closures in use), and a closure is gated once: it is never
re-admitted. Without the gate, the kernel alone down-weights wrong closures.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from pgo_chordal.backend.odometry_history import OdometryHistory, OdometryPose, interpolate_pose
from pgo_chordal.core import se3
from pgo_chordal.core.consistency import (
    DEFAULT_MAX_RATIO,
    DEFAULT_QUANTILE,
    GateOptions,
    GateResult,
    optimize_with_gate,
)
from pgo_chordal.core.errors import PgoError, SolverError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.core.solver import STATUS_FATAL, OptimizationResult, Optimizer, SolverOptions

__all__ = [
    "CHECKPOINT_FORMAT",
    "BackendConfig",
    "OptimizationJob",
    "Outcome",
    "PoseGraphBackend",
    "compensate_loop_closure",
    "interpolate_pose",
    "invert_with_covariance",
    "loewner_max",
]

COVARIANCE_SOURCES = ("config", "message")
NOISE_MODELS = ("fixed", "distance")

# reason codes (also the keys of the per-reason counters)
REASON_NON_FINITE = "non_finite"
REASON_NOT_A_ROTATION = "not_a_rotation"
REASON_BAD_COVARIANCE = "bad_covariance"
REASON_STAMP_NOT_INCREASING = "stamp_not_increasing"
REASON_NO_ODOMETRY = "no_odometry"
REASON_UNMATCHED_STAMP_I = "unmatched_stamp_i"
REASON_UNMATCHED_STAMP_J = "unmatched_stamp_j"
REASON_SAME_KEYFRAME = "same_keyframe"
REASON_INCONSISTENT = "inconsistent"

_ROTATION_TOLERANCE = 1e-6
CHECKPOINT_FORMAT = "pgo_chordal.backend"
CHECKPOINT_VERSION = 1


@dataclass
class BackendConfig:
    """Every tunable of the back-end. Durations are integer nanoseconds.

    Defaults suit a ground robot with wheel or visual odometry at 10-100 Hz.
    """

    # -- keyframe policy: a new keyframe when ANY threshold is reached since the latest keyframe
    keyframe_distance_m: float = 0.5
    """Travelled path length (sum of odometry steps) since the latest keyframe; 0 disables."""
    keyframe_angle_rad: float = 0.26
    """Rotation angle of the odometry since the latest keyframe (about 15 degrees); 0 disables."""
    keyframe_interval_ns: int = 5_000_000_000
    """Time since the latest keyframe (keeps a stationary robot's graph alive); 0 disables."""
    seal_delay_ns: int = 1_000_000_000
    """How long a keyframe stays pending (insertable-before) before it joins the graph."""

    # -- odometry history and loop-closure stamp matching
    stamp_tolerance_ns: int = 50_000_000
    """A loop-closure stamp takes the nearest keyframe this close, else (pending window) a keyframe is inserted;
    the odometry at a stamp needs a sample this close."""
    loop_closure_match_window_ns: int = 1_000_000_000
    """Older stamps (no insertion possible) match the nearest keyframe this close, the offset compensated."""
    odometry_buffer_duration_ns: int = 10_000_000_000
    """Keyframe insertion uses odometry at most this old, back from the newest sample (keep it >= seal_delay_ns)."""
    odometry_buffer_max_samples: int = 2000
    """Keyframe insertion uses at most this many of the newest odometry samples."""
    odometry_history_max_samples: int = 360_000
    """Odometry samples kept for offset compensation (112 bytes each; the default is 5 h at 20 Hz, 40 MB)."""

    # -- odometry edge covariance
    odometry_covariance_source: str = "config"
    """``"config"``: the noise model below; ``"message"``: from the messages' cumulative covariances."""
    odometry_noise_model: str = "distance"
    """``"fixed"`` (sigmas per edge) or ``"distance"`` (sigmas per sqrt(metre) of travelled path)."""
    odometry_sigma_translation_m: tuple[float, float, float] = (0.05, 0.05, 0.02)
    """Standard deviation of x, y, z (base frame)."""
    odometry_sigma_rotation_rad: tuple[float, float, float] = (0.01, 0.01, 0.03)
    """Standard deviation of roll, pitch, yaw (quaternion-vector sigma is half of it)."""
    odometry_distance_floor_m: float = 0.1
    """``"distance"`` model: an edge counts as at least this long (turning on the spot)."""
    odometry_message_floor_sigma_translation_m: float = 1e-3
    """``"message"`` source: lower bound (Loewner order) of the edge covariance, translation."""
    odometry_message_floor_sigma_rotation_rad: float = 1e-3
    """``"message"`` source: lower bound (Loewner order) of the edge covariance, rotation."""

    # -- loop closures
    loop_closure_sigma_translation_m: tuple[float, float, float] = (0.1, 0.1, 0.1)
    """Default for a loop closure without covariance: standard deviation of x, y, z."""
    loop_closure_sigma_rotation_rad: tuple[float, float, float] = (0.05, 0.05, 0.05)
    """Default for a loop closure without covariance: standard deviation of roll, pitch, yaw."""
    loop_closures_per_optimization: int = 1
    """Accepted loop closures that make an optimisation due."""

    # -- solver
    solver_error: str = "chordal"
    """``"chordal"``, ``"standard"`` or ``"chordal-then-standard"``."""
    solver_algorithm: str = "gn"
    """``"gn"`` or ``"lm"``."""
    max_iterations: int = 20
    epsilon: float = 1e-6
    """Singular-value floor of the 12-D information projection (paper V-E). 1e-6, the paper's value for
    anisotropic noise: with 0.1 every singular value of a centimetre edge's 12-D covariance is floored, every
    edge gets ``~10 I`` and the robust kernel cannot tell a wrong loop closure from bent odometry
    (:mod:`pgo_chordal.core.robust`)."""

    # -- wrong loop closures (pgo_chordal.core.robust, pgo_chordal.core.consistency)
    robust_kernel: str = "dcs"
    """Kernel on the loop closures: ``"none"``, ``"huber"``, ``"cauchy"`` or ``"dcs"`` (see "Wrong loop closures")."""
    robust_delta: float | None = None
    """Kernel width (Huber / Cauchy: a residual norm, DCS: phi); ``None``: the kernel's default."""
    consistency_gate: bool = True
    """Gate each new loop closure on its normalised residual after the (robust) optimisation."""
    gate_quantile: float = DEFAULT_QUANTILE
    """Chi2 (6 dof) quantile the gate normalises the residual by."""
    gate_max_ratio: float = DEFAULT_MAX_RATIO
    """A loop closure is rejected when its residual exceeds this times the quantile."""

    def solver_options(self) -> SolverOptions:
        """The options of a plain run: with the robust kernel (with the gate, the robust stage's)."""
        return SolverOptions(error=self.solver_error, algorithm=self.solver_algorithm,
                             max_iterations=self.max_iterations, epsilon=self.epsilon,
                             robust_kernel=self.robust_kernel, robust_delta=self.robust_delta)

    def validate(self) -> None:
        """Raise :class:`PgoError` naming the first invalid field."""
        if min(self.keyframe_distance_m, self.keyframe_angle_rad, self.keyframe_interval_ns) < 0:
            raise PgoError("keyframe thresholds must be >= 0")
        if not (self.keyframe_distance_m > 0 or self.keyframe_angle_rad > 0 or self.keyframe_interval_ns > 0):
            raise PgoError("at least one keyframe threshold must be positive")
        for name in ("seal_delay_ns", "stamp_tolerance_ns", "odometry_buffer_duration_ns"):
            if getattr(self, name) < 0:
                raise PgoError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.loop_closure_match_window_ns >= self.stamp_tolerance_ns:
            raise PgoError(f"loop_closure_match_window_ns ({self.loop_closure_match_window_ns}) must be >= "
                           f"stamp_tolerance_ns ({self.stamp_tolerance_ns})")
        if self.odometry_buffer_max_samples < 2:
            raise PgoError("odometry_buffer_max_samples must be >= 2")
        if self.odometry_history_max_samples < self.odometry_buffer_max_samples:
            raise PgoError(f"odometry_history_max_samples ({self.odometry_history_max_samples}) must be >= "
                           f"odometry_buffer_max_samples ({self.odometry_buffer_max_samples})")
        if self.odometry_covariance_source not in COVARIANCE_SOURCES:
            raise PgoError(f"odometry_covariance_source must be one of {COVARIANCE_SOURCES}, "
                           f"got {self.odometry_covariance_source!r}")
        if self.odometry_noise_model not in NOISE_MODELS:
            raise PgoError(f"odometry_noise_model must be one of {NOISE_MODELS}, got {self.odometry_noise_model!r}")
        for name in ("odometry_sigma_translation_m", "odometry_sigma_rotation_rad",
                     "loop_closure_sigma_translation_m", "loop_closure_sigma_rotation_rad"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (3,) or not np.all(np.isfinite(value) & (value > 0)):
                raise PgoError(f"{name} must be three positive numbers, got {getattr(self, name)!r}")
        for name in ("odometry_distance_floor_m", "odometry_message_floor_sigma_translation_m",
                     "odometry_message_floor_sigma_rotation_rad"):
            if not getattr(self, name) > 0:
                raise PgoError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.loop_closures_per_optimization < 1:
            raise PgoError("loop_closures_per_optimization must be >= 1")
        if not 0.0 < self.gate_quantile < 1.0:
            raise PgoError(f"gate_quantile must be in (0, 1), got {self.gate_quantile!r}")
        if not (np.isfinite(self.gate_max_ratio) and self.gate_max_ratio > 0):
            raise PgoError(f"gate_max_ratio must be a positive finite number, got {self.gate_max_ratio!r}")
        try:
            self.solver_options().validate()
        except SolverError as exc:
            raise PgoError(str(exc)) from None


@dataclass(frozen=True)
class Outcome:
    """What an input did. ``reason`` is a short code (counted), ``detail`` a sentence for the log."""

    accepted: bool
    reason: str = ""
    detail: str = ""
    keyframes_sealed: int = 0
    """Keyframes appended to the graph by this call (the node republishes the path when > 0)."""


@dataclass
class OptimizationJob:
    """A snapshot to optimise off the lock: the solver's graph and the warm start."""

    sequence: int
    graph: PoseGraph = field(repr=False)
    rotations: np.ndarray = field(repr=False)
    translations: np.ndarray = field(repr=False)
    num_vertices: int
    num_edges: int
    loop_closures_coalesced: int
    gate_candidates: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    """Edge indices of the loop closures the consistency gate decides on in this run."""
    gate: GateResult | None = field(default=None, repr=False)
    """The gate's decisions, set by :meth:`PoseGraphBackend.run_job` (``None``: not gated)."""
    """Loop closures accepted since the previous snapshot (all handled by this one run)."""
    run_seconds: float = 0.0
    """Wall time of :meth:`PoseGraphBackend.run_job` (includes the information projection of new edges)."""


@dataclass(eq=False)  # identity: two keyframes are never the same object's copies
class _Keyframe:
    stamp_ns: int
    odom_R: np.ndarray
    odom_t: np.ndarray
    covariance: np.ndarray | None
    path_length_m: float
    inserted: bool = False
    vertex_id: int | None = None
    """Set when sealed; ``None`` while pending or not inserted yet."""


@dataclass(frozen=True)
class _Match:
    """Where a loop-closure stamp goes: a keyframe, and the odometry at the stamp when it is not the keyframe's."""

    keyframe: _Keyframe
    at: OdometryPose | None = None
    """``None``: the stamp is the keyframe's own (or no odometry is known there: uncompensated)."""


@dataclass(frozen=True)
class _Sample:
    stamp_ns: int
    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None
    path_length_m: float


# ---------------------------------------------------------------------------- pure helpers
# standard parametrisation (x, y, z, q_x, q_y, q_z) -> right-perturbation twist (rho, phi): phi = 2 q_v
_STANDARD_TO_TWIST = np.diag([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
_TWIST_TO_STANDARD = np.diag([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])


def compensate_loop_closure(ZR: np.ndarray, Zt: np.ndarray, covariance: np.ndarray, before=None, after=None):
    """``Z' = A Z B`` and its covariance, first order; ``before = (A_R, A_t, A_cov)`` / ``after`` or ``None``.

    Covariances are in the standard parametrisation of a *right* perturbation,
    ``X_true = X v2t_quat(delta)``, which to first order is the twist ``(rho, phi) =
    (delta_t, 2 delta_q)`` of ``X Exp(xi)``. With independent perturbations
    ``A Exp(a) Z Exp(z) B Exp(b) = A Z B Exp(Ad_{(ZB)^-1} a + Ad_{B^-1} z + b)``, so
    ``Sigma' = Ad_{(ZB)^-1} Sigma_a Ad^T + Ad_{B^-1} Sigma_z Ad^T + Sigma_b`` (twist
    coordinates, converted in and out). Returns ``(R', t', covariance')``.
    """
    R, t = np.asarray(ZR, dtype=float), np.asarray(Zt, dtype=float)
    cov = _STANDARD_TO_TWIST @ np.asarray(covariance, dtype=float) @ _STANDARD_TO_TWIST
    if after is not None:
        BR, Bt, Bcov = after
        J = se3.adjoint(*se3.inverse(BR, Bt))
        cov = J @ cov @ J.T + _STANDARD_TO_TWIST @ Bcov @ _STANDARD_TO_TWIST
        R, t = se3.compose(R, t, BR, Bt)
    if before is not None:
        AR, At, Acov = before
        J = se3.adjoint(*se3.inverse(R, t))  # R, t is Z B here
        cov = J @ (_STANDARD_TO_TWIST @ Acov @ _STANDARD_TO_TWIST) @ J.T + cov
        R, t = se3.compose(AR, At, R, t)
    cov = _TWIST_TO_STANDARD @ cov @ _TWIST_TO_STANDARD
    return se3.project_to_so3(R), t, 0.5 * (cov + cov.T)


def invert_with_covariance(R: np.ndarray, t: np.ndarray, covariance: np.ndarray):
    """``X^-1`` and its covariance (standard parametrisation, right perturbation): ``Ad_X Sigma Ad_X^T``.

    ``(X Exp(x))^-1 = Exp(-x) X^-1 = X^-1 Exp(-Ad_X x)``.
    """
    J = se3.adjoint(R, t)
    cov = _TWIST_TO_STANDARD @ (J @ (_STANDARD_TO_TWIST @ covariance @ _STANDARD_TO_TWIST) @ J.T) @ _TWIST_TO_STANDARD
    Ri, ti = se3.inverse(R, t)
    return Ri, ti, 0.5 * (cov + cov.T)


def loewner_max(covariance: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Smallest-change symmetric matrix ``>= floor`` (Loewner order) from ``covariance``.

    ``floor`` is a positive diagonal matrix ``F``: the eigenvalues of the whitened
    ``F^-1/2 S F^-1/2`` (``S`` the symmetrised input) are clipped at 1, then un-whitened.
    """
    S = 0.5 * (covariance + covariance.T)
    f = np.sqrt(np.diag(floor))
    W = S / np.outer(f, f)
    values, vectors = np.linalg.eigh(W)
    W_clipped = (vectors * np.maximum(values, 1.0)) @ vectors.T
    return W_clipped * np.outer(f, f)


def _standard_covariance(sigma_translation, sigma_rotation) -> np.ndarray:
    """``diag(s_t^2, (s_r / 2)^2)``: rotation sigmas in rad to quaternion-vector sigmas."""
    sigmas = np.concatenate([np.asarray(sigma_translation, float), 0.5 * np.asarray(sigma_rotation, float)])
    return np.diag(sigmas**2)


def _information(covariance: np.ndarray) -> np.ndarray:
    information = np.linalg.inv(covariance)
    return 0.5 * (information + information.T)


def _pose_problem(R, t) -> tuple[str, str] | None:
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    if R.shape != (3, 3) or t.shape != (3,):
        return REASON_NON_FINITE, f"pose has shapes {R.shape} and {t.shape}, expected (3, 3) and (3,)"
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return REASON_NON_FINITE, "pose has non-finite values"
    if np.max(np.abs(R.T @ R - np.eye(3))) > _ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        return REASON_NOT_A_ROTATION, "rotation matrix is not orthonormal with determinant +1"
    return None


def _covariance_problem(covariance, need_definite: bool) -> tuple[str, str] | None:
    if covariance is None:
        return None
    C = np.asarray(covariance, dtype=float)
    if C.shape != (6, 6):
        return REASON_BAD_COVARIANCE, f"covariance has shape {C.shape}, expected (6, 6)"
    if not np.all(np.isfinite(C)):
        return REASON_NON_FINITE, "covariance has non-finite values"
    scale = max(float(np.max(np.abs(C))), 1e-300)
    if np.max(np.abs(C - C.T)) > 1e-9 * scale:
        return REASON_BAD_COVARIANCE, "covariance is not symmetric"
    smallest = float(np.linalg.eigvalsh(0.5 * (C + C.T))[0])
    if need_definite and smallest <= 1e-12 * scale:
        return REASON_BAD_COVARIANCE, "covariance is not positive definite"
    if smallest < -1e-9 * scale:
        return REASON_BAD_COVARIANCE, "covariance is not positive semi-definite"
    return None


class PoseGraphBackend:
    """Incremental pose graph fed by odometry and loop closures; optimised by jobs.

    All public methods are thread-safe (one re-entrant lock around every mutation and
    read of the live state), except :meth:`run_job`, which takes no lock and works on its
    job's snapshot only.
    """

    def __init__(self, config: BackendConfig | None = None) -> None:
        self.config = config or BackendConfig()
        self.config.validate()
        self.lock = threading.RLock()
        self._optimizer = Optimizer(self.config.solver_options())
        self._graph = PoseGraph()
        self._solver_graph = PoseGraph()  # the optimiser's mirror: touched only while no job runs
        self._synced_weights_version = -1  # live graph's edge_weights_version last copied to the mirror
        self._edges_gated = 0  # edges [0, _edges_gated) were offered to the consistency gate (or predate it)
        self._stamps: list[int] = []  # of sealed keyframes, increasing
        self._odom_R_store = np.zeros((16, 3, 3))  # raw odometry poses of the sealed keyframes, grown by doubling
        self._odom_t_store = np.zeros((16, 3))
        self._sealed: list[_Keyframe] = []
        self._pending: list[_Keyframe] = []  # sorted by stamp, all later than the last sealed
        self._odometry = OdometryHistory(self.config.odometry_history_max_samples,
                                         keep_covariances=self.config.odometry_covariance_source == "message")
        self._latest: _Sample | None = None
        self._running: OptimizationJob | None = None
        self._job_sequence = 0
        self._loop_closures_since_snapshot = 0
        self._optimization_requested = False
        self._counts: Counter[str] = Counter()
        self._odometry_rejected: Counter[str] = Counter()
        self._loop_rejected: Counter[str] = Counter()
        self._history: list[dict] = []

    # ================================================================== inputs
    def add_odometry(self, stamp_ns: int, R, t, covariance_standard=None) -> Outcome:
        """Feed one cumulative odometry pose ``odom_T_base`` at ``stamp_ns``."""
        with self.lock:
            self._counts["odometry_received"] += 1
            stamp_ns = int(stamp_ns)
            problem = _pose_problem(R, t) or _covariance_problem(covariance_standard, need_definite=False)
            if problem is None and self._latest is not None and stamp_ns <= self._latest.stamp_ns:
                problem = (REASON_STAMP_NOT_INCREASING,
                           f"odometry stamp {stamp_ns} is not after the previous one {self._latest.stamp_ns}")
            if problem is not None:
                self._odometry_rejected[problem[0]] += 1
                return Outcome(False, *problem)
            R = se3.project_to_so3(np.asarray(R, dtype=float))
            t = np.array(t, dtype=float)
            cov = None if covariance_standard is None else np.array(covariance_standard, dtype=float)
            path_length = 0.0 if self._latest is None else (
                self._latest.path_length_m + float(np.linalg.norm(t - self._latest.t)))
            sample = _Sample(stamp_ns, R, t, cov, path_length)
            self._latest = sample
            self._odometry.append(stamp_ns, R, t, path_length, cov)
            sealed_before = len(self._sealed)
            if not self._sealed:
                self._seal(_Keyframe(stamp_ns, R, t, cov, path_length))
            elif self._keyframe_due(sample):
                self._pending.append(_Keyframe(stamp_ns, R, t, cov, path_length))
            while self._pending and stamp_ns - self._pending[0].stamp_ns >= self.config.seal_delay_ns:
                self._seal(self._pending.pop(0))
            return Outcome(True, keyframes_sealed=len(self._sealed) - sealed_before)

    def add_loop_closure(self, stamp_i_ns: int, stamp_j_ns: int, R, t, covariance_standard=None) -> Outcome:
        """Feed the pose at ``stamp_j_ns`` expressed in the robot frame at ``stamp_i_ns``.

        Either both stamps are matched (possibly inserting keyframes) and the edge is
        added, or nothing changes and the rejection is counted under its reason.
        """
        with self.lock:
            self._counts["loop_closures_received"] += 1
            outcome = self._loop_closure(int(stamp_i_ns), int(stamp_j_ns), R, t, covariance_standard)
            if outcome.accepted:
                self._counts["loop_closures_accepted"] += 1
                self._loop_closures_since_snapshot += 1
            else:
                self._loop_rejected[outcome.reason] += 1
            return outcome

    def _loop_closure(self, stamp_i: int, stamp_j: int, R, t, covariance) -> Outcome:
        problem = _pose_problem(R, t) or _covariance_problem(covariance, need_definite=True)
        if problem is not None:
            return Outcome(False, *problem)
        if not self._sealed:
            return Outcome(False, REASON_NO_ODOMETRY, "no odometry received yet")
        match_i, why_i = self._match(stamp_i)
        if match_i is None:
            return Outcome(False, REASON_UNMATCHED_STAMP_I, f"t_i {_seconds(stamp_i)}: {why_i}")
        # a keyframe about to be inserted for t_i is a candidate for t_j too
        match_j, why_j = self._match(stamp_j, also=match_i.keyframe)
        if match_j is None:
            return Outcome(False, REASON_UNMATCHED_STAMP_J, f"t_j {_seconds(stamp_j)}: {why_j}")
        if match_i.keyframe is match_j.keyframe:
            return Outcome(False, REASON_SAME_KEYFRAME,
                           f"t_i {_seconds(stamp_i)} and t_j {_seconds(stamp_j)} match the same keyframe")
        # commit: insert new keyframes into the pending list, seal up to the later one
        self._counts["loop_closure_stamps_uncompensated"] += sum(
            m.at is None and m.keyframe.stamp_ns != stamp for m, stamp in ((match_i, stamp_i), (match_j, stamp_j)))
        sealed_before = len(self._sealed)
        for keyframe in (match_i.keyframe, match_j.keyframe):
            if keyframe.vertex_id is None and not any(k is keyframe for k in self._pending):
                bisect.insort(self._pending, keyframe, key=lambda k: k.stamp_ns)
                self._counts["keyframes_inserted"] += 1
        latest_needed = max(match_i.keyframe.stamp_ns, match_j.keyframe.stamp_ns)
        while self._pending and self._pending[0].stamp_ns <= latest_needed:
            self._seal(self._pending.pop(0))
        id_i, id_j = match_i.keyframe.vertex_id, match_j.keyframe.vertex_id
        if covariance is None:
            covariance = _standard_covariance(self.config.loop_closure_sigma_translation_m,
                                              self.config.loop_closure_sigma_rotation_rad)
            self._counts["default_covariances_used"] += 1
        ZR, Zt = se3.project_to_so3(np.asarray(R, dtype=float)), np.array(t, dtype=float)
        covariance = np.asarray(covariance, dtype=float)
        before = None if match_i.at is None else self._offset_motion(match_i.keyframe, match_i.at)
        after = None if match_j.at is None else invert_with_covariance(
            *self._offset_motion(match_j.keyframe, match_j.at))
        if before is not None or after is not None:
            ZR, Zt, covariance = compensate_loop_closure(ZR, Zt, covariance, before, after)
            self._counts["loop_closure_stamps_compensated"] += (before is not None) + (after is not None)
        self._graph.add_edge(id_i, id_j, ZR, Zt, _information(covariance), kind=EDGE_KIND_LOOP_CLOSURE)
        return Outcome(True, detail=f"edge {id_i} -> {id_j}", keyframes_sealed=len(self._sealed) - sealed_before)

    # ============================================================ keyframes
    def _latest_keyframe(self) -> _Keyframe:
        return self._pending[-1] if self._pending else self._sealed[-1]

    def _keyframe_due(self, sample: _Sample) -> bool:
        cfg = self.config
        ref = self._latest_keyframe()
        if cfg.keyframe_distance_m > 0 and sample.path_length_m - ref.path_length_m >= cfg.keyframe_distance_m:
            return True
        if cfg.keyframe_angle_rad > 0:
            angle = float(np.linalg.norm(se3.log_so3(ref.odom_R.T @ sample.R)))
            if angle >= cfg.keyframe_angle_rad:
                return True
        return cfg.keyframe_interval_ns > 0 and sample.stamp_ns - ref.stamp_ns >= cfg.keyframe_interval_ns

    def _seal(self, keyframe: _Keyframe) -> None:
        """Append ``keyframe`` to the graph, placed by odometry from the previous sealed one."""
        vertex_id = len(self._sealed)
        if vertex_id == 0:
            self._graph.add_vertex(0, keyframe.odom_R, keyframe.odom_t, fixed=True)
        else:
            prev = self._sealed[-1]
            R, t = self._carry(vertex_id - 1, keyframe.odom_R, keyframe.odom_t)
            self._graph.add_vertex(vertex_id, R, t)
            ZR, Zt = se3.relative(prev.odom_R, prev.odom_t, keyframe.odom_R, keyframe.odom_t)
            information = _information(self._odometry_covariance(prev, keyframe))
            self._graph.add_edge(vertex_id - 1, vertex_id, ZR, Zt, information, kind=EDGE_KIND_ODOMETRY)
        keyframe.vertex_id = vertex_id
        self._sealed.append(keyframe)
        self._stamps.append(keyframe.stamp_ns)
        if vertex_id == self._odom_R_store.shape[0]:
            self._odom_R_store = np.concatenate([self._odom_R_store, np.zeros_like(self._odom_R_store)])
            self._odom_t_store = np.concatenate([self._odom_t_store, np.zeros_like(self._odom_t_store)])
        self._odom_R_store[vertex_id] = keyframe.odom_R
        self._odom_t_store[vertex_id] = keyframe.odom_t

    @property
    def _odom_R(self) -> np.ndarray:
        return self._odom_R_store[: len(self._sealed)]

    @property
    def _odom_t(self) -> np.ndarray:
        return self._odom_t_store[: len(self._sealed)]

    def _carry(self, anchor: int, odom_R, odom_t):
        """``X_anchor odom_anchor^-1 odom``: a pose placed by odometry relative to the estimate."""
        Rc, tc = se3.compose(self._graph.rotations[anchor], self._graph.translations[anchor],
                             *se3.inverse(self._odom_R[anchor], self._odom_t[anchor]))
        return se3.compose(Rc, tc, odom_R, odom_t)

    def _odometry_covariance(self, a: _Keyframe, b: _Keyframe) -> np.ndarray:
        return self._segment_covariance(a.odom_R, a.covariance, a.path_length_m, b.covariance, b.path_length_m,
                                        count_default=True)

    def _segment_covariance(self, R_a: np.ndarray, cov_a, path_a: float, cov_b, path_b: float,
                            count_default: bool = False) -> np.ndarray:
        """Covariance of the odometry motion from ``a`` to the later ``b`` (module docstring), standard form."""
        cfg = self.config
        if cfg.odometry_covariance_source == "message":
            if cov_a is not None and cov_b is not None:
                B = np.zeros((6, 6))
                B[:3, :3] = B[3:, 3:] = R_a.T
                floor = _standard_covariance(np.full(3, cfg.odometry_message_floor_sigma_translation_m),
                                             np.full(3, cfg.odometry_message_floor_sigma_rotation_rad))
                return loewner_max(B @ (cov_b - cov_a) @ B.T, floor)
            if count_default:
                self._counts["default_covariances_used"] += 1
        base = _standard_covariance(cfg.odometry_sigma_translation_m, cfg.odometry_sigma_rotation_rad)
        if cfg.odometry_noise_model == "distance":
            return max(path_b - path_a, cfg.odometry_distance_floor_m) * base
        return base

    def _offset_motion(self, keyframe: _Keyframe, at: OdometryPose):
        """``D = odom_k^-1 odom(t)`` and its covariance (the odometry model over the offset, in either direction)."""
        R, t = se3.relative(keyframe.odom_R, keyframe.odom_t, at.R, at.t)
        if at.stamp_ns > keyframe.stamp_ns:
            return R, t, self._segment_covariance(keyframe.odom_R, keyframe.covariance, keyframe.path_length_m,
                                                  at.covariance, at.path_length_m)
        # the odometry runs from t to t_k: D is the inverse of that forward motion S = odom(t)^-1 odom_k
        SR, St = se3.inverse(R, t)
        cov_S = self._segment_covariance(at.R, at.covariance, at.path_length_m, keyframe.covariance,
                                         keyframe.path_length_m)
        return invert_with_covariance(SR, St, cov_S)

    # ============================================================= matching
    def _match(self, stamp: int, also: _Keyframe | None = None) -> tuple[_Match | None, str]:
        """Where ``stamp`` goes (module docstring, "Loop-closure stamps"), or ``None`` and why.

        Candidates are the sealed and pending keyframes and ``also`` (one not inserted yet).
        Nothing is modified: an inserted keyframe is returned, not inserted.
        """
        cfg = self.config
        tol, window = cfg.stamp_tolerance_ns, cfg.loop_closure_match_window_ns
        k = bisect.bisect_left(self._stamps, stamp)
        candidates = [self._sealed[c] for c in (k - 1, k) if 0 <= c < len(self._sealed)]
        candidates += self._pending + ([] if also is None else [also])
        best = min(candidates, key=lambda keyframe: abs(keyframe.stamp_ns - stamp))
        best_gap = abs(best.stamp_ns - stamp)
        if best_gap == 0:
            return _Match(best), ""
        history = self._odometry
        if best_gap <= tol:
            return _Match(best, history.pose_at(stamp, tol)), ""
        if stamp > self._stamps[-1]:
            newest = history.sample(-1).stamp_ns
            first = max(history.first_index_since(newest - cfg.odometry_buffer_duration_ns),
                        len(history) - cfg.odometry_buffer_max_samples)
            at = history.pose_at(stamp, tol, first)
            if at is not None:
                return _Match(_Keyframe(at.stamp_ns, at.R, at.t, at.covariance, at.path_length_m, inserted=True)), ""
        if best_gap > window:
            return None, (f"no keyframe within {window} ns (nearest {best_gap} ns away)"
                          + ("" if stamp > self._stamps[-1] else
                             "; a keyframe can only be inserted after the last sealed keyframe"))
        at = history.pose_at(stamp, tol)
        if at is None:
            span = (f"{_seconds(int(history.stamps[0]))} .. {_seconds(int(history.stamps[-1]))}"
                    if len(history) else "nothing")
            return None, (f"the nearest keyframe is {best_gap} ns away and there is no odometry within {tol} ns "
                          f"of the stamp to compensate the offset (odometry history spans {span})")
        return _Match(best, at), ""

    # ========================================================= optimisation
    def request_optimization(self) -> None:
        """Make an optimisation due even without new loop closures (the ``~/optimize`` service)."""
        with self.lock:
            self._optimization_requested = True

    def optimization_due(self) -> bool:
        """True when a run should start now: enough new loop closures (or a request) and none running."""
        with self.lock:
            if self._running is not None or self._graph.num_vertices < 2:
                return False
            return (self._optimization_requested
                    or self._loop_closures_since_snapshot >= self.config.loop_closures_per_optimization)

    @property
    def optimization_running(self) -> bool:
        with self.lock:
            return self._running is not None

    def start_optimization(self, force: bool = False) -> OptimizationJob | None:
        """Snapshot for a run, or ``None`` when one is running or (unless ``force``) none is due."""
        with self.lock:
            if self._running is not None or self._graph.num_vertices < 2:
                return None
            if not (force or self.optimization_due()):
                return None
            self._sync_solver_graph()
            self._job_sequence += 1
            g = self._graph
            candidates = np.zeros(0, dtype=np.int64)
            if self.config.consistency_gate:
                new = np.arange(self._edges_gated, g.num_edges)
                candidates = new[(g.edge_kinds[new] == EDGE_KIND_LOOP_CLOSURE) & (g.edge_weights[new] > 0)]
            job = OptimizationJob(
                sequence=self._job_sequence, graph=self._solver_graph,
                rotations=g.rotations.copy(), translations=g.translations.copy(),
                num_vertices=g.num_vertices, num_edges=g.num_edges,
                loop_closures_coalesced=self._loop_closures_since_snapshot, gate_candidates=candidates)
            self._loop_closures_since_snapshot = 0
            self._optimization_requested = False
            self._running = job
            return job

    def _sync_solver_graph(self) -> None:
        """Append to the solver's graph what the live graph gained since the last run."""
        live, mirror = self._graph, self._solver_graph
        for k in range(mirror.num_vertices, live.num_vertices):
            mirror.add_vertex(k, live.rotations[k], live.translations[k], fixed=bool(live.fixed[k]))
        for e in range(mirror.num_edges, live.num_edges):
            edge = live.edge(e)
            mirror.add_edge(edge.i, edge.j, edge.rotation, edge.translation, edge.information, kind=edge.kind)
        # the weights the gate set on the mirror are copied to the live graph only when the run is applied,
        # so after an unusable run the mirror is reset from the live graph (any difference is copied)
        if live.edge_weights_version != self._synced_weights_version or not np.array_equal(
                live.edge_weights, mirror.edge_weights):
            differs = np.flatnonzero(live.edge_weights != mirror.edge_weights)
            for w in np.unique(live.edge_weights[differs]):
                mirror.set_edge_weight(differs[live.edge_weights[differs] == w], float(w))
            self._synced_weights_version = live.edge_weights_version

    def run_job(self, job: OptimizationJob) -> OptimizationResult:
        """Optimise the job's snapshot (no lock: call from any thread). Never raises."""
        start = time.perf_counter()
        config = self.config
        try:
            if not config.consistency_gate:
                return self._optimizer.optimize(job.graph, job.rotations, job.translations,
                                                options=config.solver_options())
            gated = optimize_with_gate(
                job.graph, config.solver_options(), job.gate_candidates, optimizer=self._optimizer,
                rotations=job.rotations, translations=job.translations,
                gate_options=GateOptions(robust_kernel=config.robust_kernel, robust_delta=config.robust_delta,
                                         quantile=config.gate_quantile, max_ratio=config.gate_max_ratio))
            job.gate = gated.gate
            return gated.result
        except Exception as exc:  # a worker thread must report, not die
            return OptimizationResult(
                status=STATUS_FATAL, message=f"optimiser raised {type(exc).__name__}: {exc}",
                error=config.solver_error, algorithm=config.solver_algorithm, backend="",
                initial_chi2=float("nan"), final_chi2=float("nan"), initial_error_chi2=float("nan"),
                final_error_chi2=float("nan"), rotations=job.rotations, translations=job.translations)
        finally:
            job.run_seconds = time.perf_counter() - start

    def finish_optimization(self, job: OptimizationJob, result: OptimizationResult) -> dict:
        """Apply ``result`` to the live estimate (carrying over newer keyframes); returns the run record."""
        with self.lock:
            if job is not self._running:
                raise PgoError(f"finish_optimization: job {job.sequence} is not the running job")
            self._running = None
            n = job.num_vertices
            usable = (result.status != STATUS_FATAL
                      and np.shape(result.rotations) == (n, 3, 3) and np.shape(result.translations) == (n, 3)
                      and np.all(np.isfinite(result.rotations)) and np.all(np.isfinite(result.translations))
                      and np.isfinite(result.final_chi2))
            carried = self._graph.num_vertices - n
            if usable:
                R, t = self._graph.rotations.copy(), self._graph.translations.copy()
                R[:n], t[:n] = result.rotations, result.translations
                if carried:
                    a = n - 1
                    Rc, tc = se3.compose(R[a], t[a], *se3.inverse(self._odom_R[a], self._odom_t[a]))
                    R[n:], t[n:] = se3.compose(Rc, tc, self._odom_R[n:], self._odom_t[n:])
                self._graph.set_poses(R, t)
                self._counts["optimizations"] += 1
                rejected = self._apply_gate(job)
            else:
                self._counts["optimizations_fatal"] += 1
                rejected = np.zeros(0, dtype=np.int64)
            record = {
                "sequence": job.sequence, "status": result.status if usable else STATUS_FATAL,
                "message": result.message, "applied": bool(usable), "iterations": result.num_iterations,
                "initial_chi2": float(result.initial_chi2), "final_chi2": float(result.final_chi2),
                "seconds": result.total_seconds, "wall_seconds": job.run_seconds,
                "keyframes": n, "edges": job.num_edges,
                "loop_closures_coalesced": job.loop_closures_coalesced, "keyframes_carried_over": carried,
                "loop_closures_gated": int(job.gate_candidates.size) if usable else 0,
                "loop_closures_rejected": int(rejected.size), "rejected_edges": rejected.tolist(),
                "wall_time": time.time(),
            }
            self._history.append(record)
            return record

    def _apply_gate(self, job: OptimizationJob) -> np.ndarray:
        """After an applied run: disable the loop closures the gate rejected (live graph) and count them.

        A rejected loop closure moves from the accepted count to ``loop_closures_rejected_by_reason
        ["inconsistent"]``: ``loop_closures_accepted`` counts the closures in use.
        """
        self._edges_gated = job.num_edges
        if job.gate is None or job.gate.rejected_indices.size == 0:
            return np.zeros(0, dtype=np.int64)
        rejected = job.gate.rejected_indices
        self._graph.set_edge_weight(rejected, 0.0)
        self._synced_weights_version = self._graph.edge_weights_version  # the mirror has them already
        self._counts["loop_closures_accepted"] -= int(rejected.size)
        self._loop_rejected[REASON_INCONSISTENT] += int(rejected.size)
        return rejected

    def edge_accepted(self) -> np.ndarray:
        """``(M,)`` bool per edge: in use (weight > 0); false for loop closures rejected by the gate."""
        with self.lock:
            return self._graph.edge_weights > 0

    def optimize_now(self, force: bool = True) -> dict | None:
        """Start, run and finish one job on the calling thread (offline use and tests)."""
        job = self.start_optimization(force=force)
        if job is None:
            return None
        return self.finish_optimization(job, self.run_job(job))

    # ================================================================ outputs
    @property
    def graph(self) -> PoseGraph:
        """The live graph. From another thread, hold :attr:`lock` while reading it (or use :meth:`graph_copy`)."""
        return self._graph

    def graph_copy(self) -> PoseGraph:
        with self.lock:
            return self._graph.copy()

    def corrected_keyframes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(stamps_ns (N,), R (N, 3, 3), t (N, 3))`` of the sealed keyframes, current estimate in ``map``."""
        with self.lock:
            return (np.asarray(self._stamps, dtype=np.int64), self._graph.rotations.copy(),
                    self._graph.translations.copy())

    def odometry_keyframes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(stamps_ns, R, t)`` of the sealed keyframes' raw odometry poses (``odom`` frame)."""
        with self.lock:
            return np.asarray(self._stamps, dtype=np.int64), self._odom_R.copy(), self._odom_t.copy()

    def map_to_odom(self) -> tuple[np.ndarray, np.ndarray]:
        """``map_T_odom`` with ``map_T_base = map_T_odom odom_T_base`` (from the last sealed keyframe)."""
        with self.lock:
            if not self._sealed:
                return np.eye(3), np.zeros(3)
            a = len(self._sealed) - 1
            return se3.compose(self._graph.rotations[a], self._graph.translations[a],
                               *se3.inverse(self._odom_R[a], self._odom_t[a]))

    def current_pose(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """``(stamp_ns, R, t)``: the latest odometry composed onto the corrected last keyframe; None before any."""
        with self.lock:
            if self._latest is None:
                return None
            R, t = se3.compose(*self.map_to_odom(), self._latest.R, self._latest.t)
            return self._latest.stamp_ns, R, t

    def edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(from_index (M,), to_index (M,), kind (M,))`` of every edge (kinds from :mod:`pgo_chordal.core.graph`)."""
        with self.lock:
            g = self._graph
            return g.edge_i.copy(), g.edge_j.copy(), g.edge_kinds.copy()

    def edge_segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(start (M, 3), end (M, 3), kind (M,))``: edge end points at the current estimate (markers)."""
        with self.lock:
            g = self._graph
            return g.translations[g.edge_i].copy(), g.translations[g.edge_j].copy(), g.edge_kinds.copy()

    def statistics(self) -> dict:
        """Counters and the last optimisation's figures, JSON-ready."""
        with self.lock:
            kinds = self._graph.edge_kinds
            last = self._history[-1] if self._history else None
            counts = self._counts
            return {
                "keyframes": self._graph.num_vertices,
                "keyframes_pending": len(self._pending),
                "keyframes_inserted": counts["keyframes_inserted"],
                "edges": self._graph.num_edges,
                "odometry_edges": int(np.count_nonzero(kinds == EDGE_KIND_ODOMETRY)),
                "loop_closure_edges": int(np.count_nonzero(kinds == EDGE_KIND_LOOP_CLOSURE)),
                "odometry_received": counts["odometry_received"],
                "odometry_rejected": sum(self._odometry_rejected.values()),
                "odometry_rejected_by_reason": dict(self._odometry_rejected),
                "loop_closures_received": counts["loop_closures_received"],
                "loop_closures_accepted": counts["loop_closures_accepted"],
                "loop_closures_rejected": sum(self._loop_rejected.values()),
                "loop_closures_rejected_by_reason": dict(self._loop_rejected),
                "loop_closures_pending": self._loop_closures_since_snapshot,
                "loop_closure_stamps_compensated": counts["loop_closure_stamps_compensated"],
                "loop_closure_stamps_uncompensated": counts["loop_closure_stamps_uncompensated"],
                "odometry_history_samples": len(self._odometry),
                "odometry_history_dropped": self._odometry.dropped,
                "default_covariances_used": counts["default_covariances_used"],
                "optimizations": counts["optimizations"],
                "optimizations_fatal": counts["optimizations_fatal"],
                "optimization_running": self._running is not None,
                "optimization_seconds": [r["seconds"] for r in self._history if r["applied"]],
                "last_optimization": None if last is None else dict(last),
                "last_iterations": None if last is None else last["iterations"],
                "last_initial_chi2": None if last is None else last["initial_chi2"],
                "last_final_chi2": None if last is None else last["final_chi2"],
                "last_seconds": None if last is None else last["seconds"],
                "config": asdict(self.config),
            }

    def optimization_history(self) -> list[dict]:
        with self.lock:
            return [dict(r) for r in self._history]

    # ============================================================ checkpoints
    @property
    def num_keyframes(self) -> int:
        """Sealed keyframes (graph vertices)."""
        with self.lock:
            return len(self._sealed)

    def checkpoint_state(self) -> tuple[dict[str, np.ndarray], dict]:
        """Everything :meth:`from_checkpoint` needs to go on as if never stopped: ``(arrays, meta)``.

        Arrays (copies): the graph (vertices at the current estimate, fixed flags, edges with
        measurements, information and kinds), the sealed then pending keyframes (stamps, raw
        odometry poses, path lengths, cumulative covariances or NaN, inserted flags) and the
        odometry history. ``meta`` (JSON-ready): format and version, the configuration, the
        counters, the optimisation records and the optimisation state. A job running now is
        recorded as not run: its loop closures count as pending (and its sequence number is
        free again), so a resumed back-end re-runs it from the same warm start, the current
        estimate.
        """
        with self.lock:
            g = self._graph
            keyframes = self._sealed + self._pending
            arrays = {
                "vertex_R": g.rotations.copy(), "vertex_t": g.translations.copy(), "vertex_fixed": g.fixed.copy(),
                "edge_i": g.edge_i.copy(), "edge_j": g.edge_j.copy(), "edge_R": g.measurement_rotations.copy(),
                "edge_t": g.measurement_translations.copy(), "edge_information": g.information.copy(),
                "edge_kind": g.edge_kinds.copy(), "edge_weight": g.edge_weights.copy(),
                "keyframe_stamp": np.array([k.stamp_ns for k in keyframes], dtype=np.int64),
                "keyframe_odom_R": np.array([k.odom_R for k in keyframes]).reshape(-1, 3, 3),
                "keyframe_odom_t": np.array([k.odom_t for k in keyframes]).reshape(-1, 3),
                "keyframe_path_length": np.array([k.path_length_m for k in keyframes], dtype=float),
                "keyframe_covariance": np.array([np.full((6, 6), np.nan) if k.covariance is None else k.covariance
                                                 for k in keyframes]).reshape(-1, 6, 6),
                "keyframe_inserted": np.array([k.inserted for k in keyframes], dtype=bool),
            }
            arrays.update({f"odometry_{name}": value for name, value in self._odometry.state().items()})
            running = self._running
            meta = {
                "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                "config": _json_ready(asdict(self.config)),
                "keyframes_sealed": len(self._sealed), "keyframes_pending": len(self._pending),
                "last_odometry_stamp_ns": None if self._latest is None else self._latest.stamp_ns,
                "counts": dict(self._counts), "odometry_rejected": dict(self._odometry_rejected),
                "loop_closures_rejected": dict(self._loop_rejected),
                "job_sequence": self._job_sequence - (running is not None),
                "loop_closures_pending": self._loop_closures_since_snapshot + (
                    0 if running is None else running.loop_closures_coalesced),
                "optimization_requested": self._optimization_requested or (
                    running is not None and running.loop_closures_coalesced == 0),
                "optimization_history": [dict(r) for r in self._history],
                "edges_gated": self._edges_gated,
            }
            return arrays, meta

    def config_differences(self, meta: dict) -> list[str]:
        """The configuration fields whose checkpointed value differs from this back-end's."""
        ours = _json_ready(asdict(self.config))
        theirs = meta.get("config", {})
        return sorted(name for name in set(ours) | set(theirs) if ours.get(name) != theirs.get(name))

    @classmethod
    def from_checkpoint(cls, arrays, meta: dict, config: BackendConfig | None = None) -> PoseGraphBackend:
        """A back-end in the state :meth:`checkpoint_state` recorded; raise :class:`PgoError` if inconsistent.

        ``config`` is this run's configuration (default: the checkpoint's own); see
        :meth:`config_differences`. The solver's caches are rebuilt at the first run.
        """
        if meta.get("format") != CHECKPOINT_FORMAT or meta.get("version") != CHECKPOINT_VERSION:
            raise PgoError(f"not a {CHECKPOINT_FORMAT} version {CHECKPOINT_VERSION} checkpoint "
                           f"(format {meta.get('format')!r}, version {meta.get('version')!r})")
        if config is None:
            config = _config_from_json(meta["config"])
        backend = cls(config)
        try:
            backend._restore(arrays, meta)
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise PgoError(f"inconsistent checkpoint: {type(exc).__name__}: {exc}") from None
        return backend

    def _restore(self, arrays, meta: dict) -> None:
        n = int(meta["keyframes_sealed"])
        stamps = np.asarray(arrays["keyframe_stamp"], dtype=np.int64)
        R, t = np.asarray(arrays["vertex_R"], dtype=float), np.asarray(arrays["vertex_t"], dtype=float)
        if R.shape != (n, 3, 3) or t.shape != (n, 3) or stamps.shape[0] != n + int(meta["keyframes_pending"]):
            raise ValueError(f"{n} sealed keyframes but vertices {R.shape}, {t.shape} and {stamps.shape[0]} "
                             f"keyframe stamps")
        if stamps.shape[0] > 1 and not np.all(np.diff(stamps) > 0):
            raise ValueError("keyframe stamps are not increasing")
        edge_i = np.asarray(arrays["edge_i"], dtype=np.int64)
        self._graph = PoseGraph.from_arrays(
            np.arange(n), R, t, arrays["vertex_fixed"], edge_i, arrays["edge_j"], arrays["edge_R"],
            arrays["edge_t"], arrays["edge_information"], arrays["edge_kind"])
        if "edge_weight" in arrays:
            weights = np.asarray(arrays["edge_weight"], dtype=float)
            if weights.shape != (self._graph.num_edges,):
                raise ValueError(f"{self._graph.num_edges} edges but {weights.shape} edge weights")
            for w in np.unique(weights[weights != 1.0]):
                self._graph.set_edge_weight(np.flatnonzero(weights == w), float(w))
        self._edges_gated = int(meta.get("edges_gated", self._graph.num_edges))
        self._solver_graph = self._graph.copy()
        self._synced_weights_version = -1
        odom_R = np.asarray(arrays["keyframe_odom_R"], dtype=float)
        odom_t = np.asarray(arrays["keyframe_odom_t"], dtype=float)
        path = np.asarray(arrays["keyframe_path_length"], dtype=float)
        cov = np.asarray(arrays["keyframe_covariance"], dtype=float)
        inserted = np.asarray(arrays["keyframe_inserted"], dtype=bool)
        keyframes = [_Keyframe(int(stamps[k]), odom_R[k].copy(), odom_t[k].copy(),
                               None if np.isnan(cov[k, 0, 0]) else cov[k].copy(), float(path[k]),
                               inserted=bool(inserted[k]), vertex_id=k if k < n else None)
                     for k in range(stamps.shape[0])]
        self._sealed, self._pending = keyframes[:n], keyframes[n:]
        self._stamps = stamps[:n].tolist()
        capacity = max(16, 1 << max(n - 1, 0).bit_length())
        self._odom_R_store, self._odom_t_store = np.zeros((capacity, 3, 3)), np.zeros((capacity, 3))
        self._odom_R_store[:n], self._odom_t_store[:n] = odom_R[:n], odom_t[:n]
        prefix = "odometry_"
        self._odometry = OdometryHistory.from_state(
            {name[len(prefix):]: arrays[name] for name in arrays if name.startswith(prefix)},
            self.config.odometry_history_max_samples, self._odometry.keep_covariances)
        if len(self._odometry):
            newest = self._odometry.sample(-1)
            self._latest = _Sample(newest.stamp_ns, newest.R, newest.t, newest.covariance, newest.path_length_m)
        elif n:
            raise ValueError("keyframes but no odometry history")
        if n and self._stamps[-1] > self._latest.stamp_ns:
            raise ValueError("a keyframe is newer than the newest odometry")
        self._counts = Counter(meta["counts"])
        self._odometry_rejected = Counter(meta["odometry_rejected"])
        self._loop_rejected = Counter(meta["loop_closures_rejected"])
        self._job_sequence = int(meta["job_sequence"])
        self._loop_closures_since_snapshot = int(meta["loop_closures_pending"])
        self._optimization_requested = bool(meta["optimization_requested"])
        self._history = [dict(r) for r in meta["optimization_history"]]

    # ================================================================== files
    def to_g2o(self, path) -> Path:
        """Write the graph at the current estimate as a g2o file (rejected closures as comments: ``format_g2o``)."""
        from pgo_chordal.io.g2o import write_g2o

        graph = self.graph_copy()
        write_g2o(graph, path)
        return Path(path)

    def save_tum(self, path) -> Path:
        """Write the corrected keyframes in TUM format, ``stamp_s x y z qx qy qz qw`` per line."""
        stamps, R, t = self.corrected_keyframes()
        q = se3.rotmat_to_quat(R) if len(stamps) else np.zeros((0, 4))
        lines = [f"{_seconds(int(s))} " + " ".join(f"{v:.9g}" for v in (*p, *qq)) for s, p, qq in zip(stamps, t, q)]
        path = Path(path)
        path.write_text("".join(line + "\n" for line in lines))
        return path


def _json_ready(value):
    """Tuples to lists (what a JSON round trip gives), so configurations compare equal after one."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    return value


def _config_from_json(values: dict) -> BackendConfig:
    known = {f.name for f in fields(BackendConfig)}
    return BackendConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in known})


def _seconds(stamp_ns: int) -> str:
    sign = "-" if stamp_ns < 0 else ""
    sec, nsec = divmod(abs(int(stamp_ns)), 1_000_000_000)
    return f"{sign}{sec}.{nsec:09d}"
