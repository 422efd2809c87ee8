"""The back-end's settings, :class:`BackendConfig`: the one place a back-end default is defined.

Each field is a node parameter of the same name (:func:`~pgo_chordal.backend.parameters.setting`:
default, description, choices, bounds), in the parameter's units: metres, radians and **seconds**.
The back-end works in integer nanoseconds (docs/design.md §5.1); the ``*_ns`` properties are the
one conversion. The defaults are the node's (config/pgo.yaml lists them), tuned for the sample bags:
20 Hz odometry, loop closures between odometry-sample stamps, so keyframes every 0.3 m and a stamp
tolerance of one odometry period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.backend.parameters import check_fields, invalid, setting
from pgo_chordal.core.consistency import DEFAULT_MAX_RATIO, DEFAULT_QUANTILE, GateOptions
from pgo_chordal.core.errors import PgoError, SolverError
from pgo_chordal.core.incremental import LocalOptions
from pgo_chordal.core.information import DEFAULT_EPSILON, Epsilon, RelativeEpsilon
from pgo_chordal.core.robust import KERNELS
from pgo_chordal.core.solver import ALGORITHMS, ERRORS, SolverOptions

__all__ = ["COVARIANCE_SOURCES", "NOISE_MODELS", "NS_PER_S", "BackendConfig", "seconds_to_ns"]

COVARIANCE_SOURCES = ("config", "message")
NOISE_MODELS = ("fixed", "distance")
NS_PER_S = 1_000_000_000



def seconds_to_ns(seconds: float) -> int:
    """Integer nanoseconds of a duration in seconds (rounded)."""
    return int(round(float(seconds) * NS_PER_S))


def _nanoseconds(name: str) -> property:
    return property(lambda self: seconds_to_ns(getattr(self, name)),
                    doc=f"``{name}`` in integer nanoseconds.")


_K, _S, _C, _L = "keyframes", "stamp matching", "odometry edge covariance", "loop closures"
_D = "odometry discontinuities"
_SOLVER, _WRONG = "solver", "wrong loop closures"


@dataclass(frozen=True)
class BackendConfig:
    """Every tunable of the back-end (module docstring). :meth:`validate` checks them."""

    # -- keyframe policy: a new keyframe when ANY threshold is reached since the latest keyframe (§5.2)
    keyframe_distance_m: float = setting(
        0.3, "New keyframe after this travelled odometry path length [m]; 0 disables.", group=_K, minimum=0)
    keyframe_angle_rad: float = setting(
        0.26, "New keyframe after this odometry rotation angle [rad]; 0 disables.", group=_K, minimum=0, maximum=np.pi)
    keyframe_interval_s: float = setting(
        5.0, "New keyframe after this time [s] (a stationary robot); 0 disables.", group=_K, minimum=0)
    seal_delay_s: float = setting(
        1.0, "A keyframe stays pending this long [s] before it joins the graph; loop-closure stamps in this window "
        "can still insert keyframes exactly. Set it above the loop-closure front-end's latency.", group=_K, minimum=0)

    # -- odometry history and loop-closure stamp matching (§5.3)
    stamp_tolerance_s: float = setting(
        0.05, "A loop-closure stamp takes the nearest keyframe at most this far away [s]; else a stamp in the "
        "pending window inserts a keyframe; the odometry at a stamp needs a sample this close.", group=_S, minimum=0)
    loop_closure_match_window_s: float = setting(
        1.0, "Older loop-closure stamps (no insertion possible) match the nearest keyframe at most this far away "
        "[s]; the offset is compensated with the odometry between them (>= stamp_tolerance_s).", group=_S, minimum=0)
    odometry_buffer_duration_s: float = setting(
        10.0, "Keyframe insertion uses odometry at most this old, back from the newest sample [s] "
        "(>= seal_delay_s).", group=_S, minimum=0)
    odometry_buffer_max_samples: int = setting(
        2000, "Keyframe insertion uses at most this many of the newest odometry samples.", group=_S, minimum=2)
    odometry_history_max_samples: int = setting(
        360000, "Odometry samples kept for stamp offset compensation (112 bytes each; 360000 = 5 h at 20 Hz, "
        "40 MB).", group=_S, minimum=2)

    # -- odometry edge covariance (§5.4)
    odometry_covariance_source: str = setting(
        "config", "'config': the noise model below; 'message': from the Odometry messages' cumulative covariances "
        "(difference of the two keyframes' covariances rotated into the earlier frame, floored).", group=_C,
        choices=COVARIANCE_SOURCES)
    odometry_noise_model: str = setting(
        "distance", "'fixed': the sigmas are per edge; 'distance': per sqrt(metre) of travelled path (random "
        "walk).", group=_C, choices=NOISE_MODELS)
    odometry_sigma_translation_m: tuple[float, float, float] = setting(
        (0.05, 0.05, 0.02), "Odometry sigma of x, y, z (base frame) [m].", group=_C, above=0)
    odometry_sigma_rotation_rad: tuple[float, float, float] = setting(
        (0.01, 0.01, 0.03), "Odometry sigma of roll, pitch, yaw [rad].", group=_C, above=0)
    odometry_distance_floor_m: float = setting(
        0.1, "'distance' model: an edge counts as at least this long [m].", group=_C, above=0)
    odometry_message_floor_sigma_translation_m: float = setting(
        0.001, "'message' source: lower bound (Loewner order) of an edge's translation sigma [m].", group=_C, above=0)
    odometry_message_floor_sigma_rotation_rad: float = setting(
        0.001, "'message' source: lower bound (Loewner order) of an edge's rotation sigma [rad].", group=_C, above=0)

    # -- odometry discontinuities (§5.9): spikes are rejected, a discontinuity starts a new odometry segment
    odometry_max_speed_m_s: float = setting(
        50.0, "An odometry step faster than this [m/s] (beyond odometry_jump_tolerance_m) is a discontinuity: "
        "rejected as a spike when the next message continues the one before, else it starts a new odometry "
        "segment; 0 disables.", group=_D, minimum=0)
    odometry_max_angular_speed_rad_s: float = setting(
        20.0, "The same for the step's rotation [rad/s] (beyond odometry_jump_tolerance_rad); 0 disables.",
        group=_D, minimum=0)
    odometry_jump_tolerance_m: float = setting(
        0.5, "Translation [m] an odometry step may always make, whatever its duration (stamp jitter).", group=_D,
        minimum=0)
    odometry_jump_tolerance_rad: float = setting(
        0.5, "Rotation [rad] an odometry step may always make, whatever its duration.", group=_D, minimum=0)
    odometry_reset_tolerance_m: float = setting(
        1e-6, "An odometry position within this [m] of the origin after one that was not is a front-end "
        "restart (a discontinuity, as above); 0 disables.", group=_D, minimum=0)
    odometry_covariance_reset_ratio: float = setting(
        0.1, "'message' source: an odometry covariance (cumulative) whose trace falls below this fraction of the "
        "previous message's is a front-end restart (a discontinuity, as above); 0 disables.", group=_D, minimum=0,
        below=1)
    odometry_bridge_sigma_translation_m: float = setting(
        10.0, "A new odometry segment's first keyframe is tied to the previous segment's last one by a weak "
        "bridge edge (no motion, this sigma on x, y, z [m]) until loop closures reconnect the segments; also the "
        "largest sigma of a 'message' odometry edge.",
        group=_D, above=0)
    odometry_bridge_sigma_rotation_rad: float = setting(
        1.0, "Sigma of the bridge edge's roll, pitch, yaw [rad].", group=_D, above=0)

    # -- loop closures
    loop_closure_sigma_translation_m: tuple[float, float, float] = setting(
        (0.1, 0.1, 0.1), "Default covariance of a loop closure whose covariance is all zero: sigma of x, y, z [m].",
        group=_L, above=0)
    loop_closure_sigma_rotation_rad: tuple[float, float, float] = setting(
        (0.05, 0.05, 0.05), "Default covariance of a loop closure whose covariance is all zero: sigma of roll, "
        "pitch, yaw [rad].", group=_L, above=0)
    loop_closures_per_optimization: int = setting(
        1, "Accepted loop closures that make an optimisation due.", group=_L, minimum=1)
    loop_closure_hold_max_count: int = setting(
        20000, "Loop closures with a stamp ahead of the newest odometry are held, at most this many (about 1 kB "
        "each), and matched when the odometry reaches their stamps; when full, the one furthest ahead is rejected "
        "(hold_overflow). "
        "0: not held (rejected as unmatched_stamp_i / unmatched_stamp_j).", group=_L, minimum=0)
    loop_closure_hold_max_s: float = setting(
        300.0, "A loop closure is held for at most this much odometry [s, odometry stamps]: one further ahead of the "
        "newest odometry is rejected (hold_expired) when it arrives (held before any odometry: when that arrives).",
        group=_L, minimum=0)

    # -- solver (pgo_chordal.core.solver)
    error_function: str = setting("chordal", "Error function of the optimiser.", group=_SOLVER, choices=ERRORS)
    solver: str = setting("gn", "Gauss-Newton ('gn') or Levenberg-Marquardt ('lm').", group=_SOLVER,
                          choices=ALGORITHMS)
    max_iterations: int = setting(20, "Maximum iterations of one optimisation.", group=_SOLVER, minimum=1)
    epsilon: float = setting(
        0.0, "Absolute singular-value floor of the 12-D information projection (the paper's, V-E); 0: the "
        "relative floor, relative_epsilon times each edge's own weakest measured singular value.",
        group=_SOLVER, minimum=0)
    relative_epsilon: float = setting(
        DEFAULT_EPSILON.factor, "The relative floor's factor (used while epsilon is 0); the library's and "
        "pgo-chordal optimize's default too.", group=_SOLVER, above=0, maximum=1)
    incremental: bool = setting(
        True, "Optimise after a loop closure only the region its edges moved (pgo_chordal.core.incremental: around "
        "the new edges, grown while a vertex next to it holds back more than incremental_tolerance x chi2); false: "
        "the whole graph every run. ~/optimize is always a whole-graph run.", group=_SOLVER)
    incremental_tolerance: float = setting(
        LocalOptions.relative_tolerance, "A vertex next to the optimised region joins it while moving it "
        "alone would lower the chi2 by more than this times the whole graph's chi2.", group=_SOLVER, above=0,
        maximum=1)
    incremental_loose_tolerance: float = setting(
        1e-5, "With idle_refinement: the incremental tolerance of the first loop closure's run after a refinement "
        "(or any whole-graph run), ten times tighter for each run after it down to incremental_tolerance. What such "
        "a run leaves is what the refinement's step removes; 0: incremental_tolerance for every run.", group=_SOLVER,
        minimum=0, maximum=1)
    idle_refinement: bool = setting(
        True, "After a local run, once nothing else is due, one whole-graph Gauss-Newton step (a refinement run): "
        "local runs leave the estimate ~5e-4 of the chi2 above the batch optimum, a smooth deformation of the "
        "whole map that one step removes. A loop closure arriving during it interrupts it (its run starts at once "
        "with refinement_process, else at the step's next phase); it runs again after the closure's run.",
        group=_SOLVER)
    refinement_process: bool = setting(
        True, "Take the refinement's step in a child process at the lowest CPU priority with one MKL thread "
        "(pgo_chordal.backend.refiner): a loop closure's run starts at once instead of waiting for the step's "
        "factorisation to end. false: in this process (interrupted between the step's phases).", group=_SOLVER)

    # -- wrong loop closures (pgo_chordal.core.robust, pgo_chordal.core.consistency; §5.6)
    robust_kernel: str = setting(
        "dcs", "Robust kernel on the loop closures (dynamic covariance scaling, Huber, Cauchy or none).",
        group=_WRONG, choices=KERNELS)
    robust_delta: float = setting(
        0.0, "Kernel width (Huber/Cauchy: residual norm; DCS: phi, a chi2 value); 0 = the kernel's default "
        "(95% chi2 quantile, 6 dof: 12.59, or its square root).", group=_WRONG, minimum=0)
    consistency_gate: bool = setting(
        True, "Reject a new loop closure whose normalised residual after the robust optimisation exceeds "
        "gate_max_ratio (weight 0, counted as inconsistent), then re-optimise without it.", group=_WRONG)
    gate_quantile: float = setting(
        DEFAULT_QUANTILE, "Chi2 (6 dof) quantile the gate normalises a loop closure's residual by.", group=_WRONG,
        above=0, below=1)
    gate_max_ratio: float = setting(
        DEFAULT_MAX_RATIO, "A new loop closure is rejected when its residual exceeds this times the quantile.",
        group=_WRONG, above=0)

    keyframe_interval_ns = _nanoseconds("keyframe_interval_s")
    seal_delay_ns = _nanoseconds("seal_delay_s")
    stamp_tolerance_ns = _nanoseconds("stamp_tolerance_s")
    loop_closure_match_window_ns = _nanoseconds("loop_closure_match_window_s")
    odometry_buffer_duration_ns = _nanoseconds("odometry_buffer_duration_s")
    loop_closure_hold_max_ns = _nanoseconds("loop_closure_hold_max_s")

    @property
    def epsilon_rule(self) -> Epsilon:
        """The projection's floor: ``epsilon`` when it is set, else the relative one."""
        return self.epsilon if self.epsilon > 0 else RelativeEpsilon(self.relative_epsilon)

    def solver_options(self) -> SolverOptions:
        """The options of a plain run: with the robust kernel (with the gate, the robust stage's)."""
        return SolverOptions(error=self.error_function, algorithm=self.solver, max_iterations=self.max_iterations,
                             epsilon=self.epsilon_rule, robust_kernel=self.robust_kernel,
                             robust_delta=self.robust_delta or None)

    def local_options(self) -> LocalOptions:
        loose = self.incremental_loose_tolerance if self.idle_refinement and self.incremental_loose_tolerance else None
        return LocalOptions(relative_tolerance=self.incremental_tolerance, loose_tolerance=loose)

    def gate_options(self) -> GateOptions:
        return GateOptions(robust_kernel=self.robust_kernel, robust_delta=self.robust_delta or None,
                           quantile=self.gate_quantile, max_ratio=self.gate_max_ratio)

    def validate(self) -> None:
        """Raise :class:`PgoError` naming the first invalid setting and what it may be.

        The one place every back-end setting is checked: each field against its declaration (type, finite,
        bounds, choices: :func:`~pgo_chordal.backend.parameters.check_fields`), then the relations between them.
        The error's ``parameter`` attribute is the setting's name (the first one, for a relation).
        """
        check_fields(self)
        if not (self.keyframe_distance_m > 0 or self.keyframe_angle_rad > 0 or self.keyframe_interval_ns > 0):
            raise invalid("keyframe_distance_m", "at least one keyframe threshold (keyframe_distance_m, "
                          "keyframe_angle_rad, keyframe_interval_s) must be positive")
        relations = (
            ("loop_closure_match_window_s", "stamp_tolerance_s",
             self.loop_closure_match_window_ns >= self.stamp_tolerance_ns),
            ("odometry_buffer_duration_s", "seal_delay_s", self.odometry_buffer_duration_ns >= self.seal_delay_ns),
            ("odometry_history_max_samples", "odometry_buffer_max_samples",
             self.odometry_history_max_samples >= self.odometry_buffer_max_samples),
        )
        for name, other, ok in relations:
            if not ok:
                raise invalid(name, f"parameter {name} ({getattr(self, name)}) must be >= {other} "
                                    f"({getattr(self, other)})")
        try:
            self.solver_options().validate()
        except SolverError as exc:
            raise PgoError(f"solver settings: {exc}") from None
