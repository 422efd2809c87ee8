"""Parameters of the ``pgo_chordal`` node: one table, ROS-free, read by the node and the tests.

Every parameter is declared by :class:`pgo_chordal.node.pgo_node.PgoNode` from :data:`PARAMETERS`
with its description; ``config/pgo.yaml`` lists each of them (``test_node_params`` checks
both ways). Units: metres, radians and **seconds** (the node converts durations to the
integer nanoseconds of :class:`~pgo_chordal.backend.pose_graph_backend.BackendConfig`).

The defaults are the values of ``config/pgo.yaml``, tuned for the sample bags (20 Hz
odometry, loop closures between odometry-sample stamps): keyframes every 0.3 m, stamp
tolerance 0.05 s (one odometry period), older loop-closure stamps matched up to 1 s from a
keyframe with the offset compensated.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from pgo_chordal.backend.pose_graph_backend import BackendConfig
from pgo_chordal.core.errors import PgoError

__all__ = ["LOG_BACKENDS", "PARENT_PID_VARIABLE", "PARAMETERS", "NodeSettings", "ParameterSpec", "settings_from_values"]

LOG_BACKENDS = ("none", "mcap", "rerun", "both")
PARENT_PID_VARIABLE = "PGO_CHORDAL_PARENT_PID"
"""Environment variable: when set, the node shuts down (cleanly) once its parent is no longer this pid."""
NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter: its ROS name, default (which fixes its type) and description."""

    name: str
    default: Any
    description: str
    choices: tuple[str, ...] = ()


_P = ParameterSpec
PARAMETERS: tuple[ParameterSpec, ...] = (
    # -- frames
    _P("map_frame", "map", "Frame of the corrected path, pose and markers (parent of the map -> odom TF)."),
    _P("odom_frame", "odom", "Frame of the odometry poses (child of the map -> odom TF)."),
    _P("base_frame", "base_link", "Robot body frame: the <base_frame> a loop-closure frame_id must name."),
    _P("check_loop_closure_base_frame", True,
       "Reject loop closures whose frame_id names another base frame than base_frame (reason bad_frame_id)."),
    # -- keyframes
    _P("keyframe_distance_m", 0.3, "New keyframe after this travelled odometry path length [m]; 0 disables."),
    _P("keyframe_angle_rad", 0.26, "New keyframe after this odometry rotation angle [rad]; 0 disables."),
    _P("keyframe_interval_s", 5.0, "New keyframe after this time [s] (a stationary robot); 0 disables."),
    _P("seal_delay_s", 1.0,
       "A keyframe stays pending this long [s] before it joins the graph; loop-closure stamps in this window "
       "can still insert keyframes exactly. Set it above the loop-closure front-end's latency."),
    # -- stamp matching
    _P("stamp_tolerance_s", 0.05,
       "A loop-closure stamp takes the nearest keyframe at most this far away [s]; else a stamp in the pending "
       "window inserts a keyframe; the odometry at a stamp needs a sample this close."),
    _P("loop_closure_match_window_s", 1.0,
       "Older loop-closure stamps (no insertion possible) match the nearest keyframe at most this far away [s]; "
       "the offset is compensated with the odometry between them (>= stamp_tolerance_s)."),
    _P("odometry_buffer_duration_s", 10.0,
       "Keyframe insertion uses odometry at most this old, back from the newest sample [s] (>= seal_delay_s)."),
    _P("odometry_buffer_max_samples", 2000,
       "Keyframe insertion uses at most this many of the newest odometry samples."),
    _P("odometry_history_max_samples", 360000,
       "Odometry samples kept for stamp offset compensation (112 bytes each; 360000 = 5 h at 20 Hz, 40 MB)."),
    # -- odometry edge covariance
    _P("odometry_covariance_source", "config",
       "'config': the noise model below; 'message': from the Odometry messages' cumulative covariances "
       "(difference of the two keyframes' covariances rotated into the earlier frame, floored).",
       ("config", "message")),
    _P("odometry_noise_model", "distance",
       "'fixed': the sigmas are per edge; 'distance': per sqrt(metre) of travelled path (random walk).",
       ("fixed", "distance")),
    _P("odometry_sigma_translation_m", [0.05, 0.05, 0.02], "Odometry sigma of x, y, z (base frame) [m]."),
    _P("odometry_sigma_rotation_rad", [0.01, 0.01, 0.03], "Odometry sigma of roll, pitch, yaw [rad]."),
    _P("odometry_distance_floor_m", 0.1, "'distance' model: an edge counts as at least this long [m]."),
    _P("odometry_message_floor_sigma_translation_m", 0.001,
       "'message' source: lower bound (Loewner order) of an edge's translation sigma [m]."),
    _P("odometry_message_floor_sigma_rotation_rad", 0.001,
       "'message' source: lower bound (Loewner order) of an edge's rotation sigma [rad]."),
    # -- loop closures
    _P("loop_closure_sigma_translation_m", [0.1, 0.1, 0.1],
       "Default covariance of a loop closure whose covariance is all zero: sigma of x, y, z [m]."),
    _P("loop_closure_sigma_rotation_rad", [0.05, 0.05, 0.05],
       "Default covariance of a loop closure whose covariance is all zero: sigma of roll, pitch, yaw [rad]."),
    _P("loop_closures_per_optimization", 1, "Accepted loop closures that make an optimisation due."),
    _P("quaternion_tolerance", 1e-3, "Reject a message whose quaternion norm differs from 1 by more than this."),
    # -- solver
    _P("error_function", "chordal", "Error function of the optimiser.", ("chordal", "standard",
                                                                            "chordal-then-standard")),
    _P("solver", "gn", "Gauss-Newton ('gn') or Levenberg-Marquardt ('lm').", ("gn", "lm")),
    _P("max_iterations", 20, "Maximum iterations of one optimisation."),
    _P("epsilon", 1e-6,
       "Singular-value floor of the 12-D information projection (paper V-E; 1e-6 for anisotropic noise: "
       "with 0.1 the robust kernel cannot single out wrong loop closures)."),
    # -- wrong loop closures
    _P("robust_kernel", "dcs",
       "Robust kernel on the loop closures (dynamic covariance scaling, Huber, Cauchy or none).",
       ("none", "huber", "cauchy", "dcs")),
    _P("robust_delta", 0.0,
       "Kernel width (Huber/Cauchy: residual norm; DCS: phi, a chi2 value); 0 = the kernel's default "
       "(95% chi2 quantile, 6 dof: 12.59, or its square root)."),
    _P("consistency_gate", True,
       "Reject a new loop closure whose normalised residual after the robust optimisation exceeds "
       "gate_max_ratio (weight 0, counted as inconsistent), then re-optimise without it."),
    _P("gate_quantile", 0.99, "Chi2 (6 dof) quantile the gate normalises a loop closure's residual by."),
    _P("gate_max_ratio", 1.0, "A new loop closure is rejected when its residual exceeds this times the quantile."),
    # -- outputs
    _P("publish_tf", True, "Also broadcast map -> odom on /tf (when tf2_ros is importable)."),
    _P("publish_markers", True, "Publish ~/graph_markers (MarkerArray: keyframes, odometry and loop-closure edges)."),
    _P("path_publish_period_s", 0.5,
       "Minimum wall time [s] between ~/path (and ~/graph_markers) publications caused by new keyframes "
       "(0: after every new keyframe); a publication after an optimisation is never delayed."),
    _P("diagnostics_period_s", 1.0, "Period [s, steady clock] of /diagnostics (also sent after each optimisation)."),
    _P("input_count_period_s", 0.02,
       "Period [s, steady clock] of ~/input_count (messages taken so far; replay paces itself by it)."),
    _P("qos_depth", 1000, "History depth of the reliable input subscriptions (no drops below it)."),
    _P("warning_throttle_s", 5.0, "Per-reason rate limit [s] of the warnings about rejected messages."),
    # -- logging
    _P("log_backend", "none", "Where to log: none, mcap, rerun or both.", LOG_BACKENDS),
    _P("mcap_path", "pgo_chordal_log.mcap",
       "rosbag2 MCAP log: a .mcap file, or a bag directory (inputs, outputs, per-optimisation statistics)."),
    _P("rerun_target", "pgo_chordal_log.rrd", "Rerun recording: a .rrd path or a viewer URL (rerun+http://...)."),
    _P("rerun_keyframes_period_s", 1.0,
       "Minimum wall time [s] between Rerun keyframe updates outside optimisations (keeps .rrd files small)."),
    _P("mcap_flush_interval_s", 1.0,
       "MCAP log: at least every this long [s, steady clock] the pending messages are written and the file is "
       "made a complete MCAP (summary, footer); after a crash everything older is readable. 0: only at shutdown."),
    _P("output_directory", "pgo_chordal_output", "Directory ~/save_graph writes graph.g2o and trajectory.tum into."),
    _P("summary_path", "", "JSON summary written at shutdown (statistics, latencies, trajectory); '' = off."),
    # -- crash safety
    _P("checkpoint_path", "",
       "Checkpoint file (.npz, written atomically): the whole back-end state, to resume from; '' = no checkpoints."),
    _P("checkpoint_every_keyframes", 100,
       "Write the checkpoint each time this many more keyframes are in the graph, and at shutdown; "
       "0 = only at shutdown."),
    _P("resume_from", "", "Start from this checkpoint file instead of an empty graph; '' = fresh start."),
)
_BY_NAME = {p.name: p for p in PARAMETERS}


@dataclass(frozen=True)
class NodeSettings:
    """Everything the node reads from its parameters (plus the back-end configuration)."""

    backend: BackendConfig
    map_frame: str
    odom_frame: str
    base_frame: str
    check_loop_closure_base_frame: bool
    quaternion_tolerance: float
    publish_tf: bool
    publish_markers: bool
    path_publish_period_s: float
    diagnostics_period_s: float
    input_count_period_s: float
    qos_depth: int
    warning_throttle_s: float
    log_backend: str
    mcap_path: str
    rerun_target: str
    rerun_keyframes_period_s: float
    output_directory: str
    summary_path: str
    mcap_flush_interval_s: float
    checkpoint_path: str
    checkpoint_every_keyframes: int
    resume_from: str

    @property
    def log_mcap(self) -> bool:
        return self.log_backend in ("mcap", "both")

    @property
    def log_rerun(self) -> bool:
        return self.log_backend in ("rerun", "both")


def _seconds_to_ns(value: float) -> int:
    return int(round(float(value) * NS_PER_S))


def settings_from_values(values: Mapping[str, Any]) -> NodeSettings:
    """:class:`NodeSettings` of parameter values (missing ones take their defaults); raise :class:`PgoError`."""
    try:
        return _settings(values)
    except (TypeError, ValueError) as exc:  # e.g. "-p epsilon:=abc" on a dynamically typed float
        raise PgoError(f"invalid parameter value: {exc}") from None


def _settings(values: Mapping[str, Any]) -> NodeSettings:
    unknown = sorted(set(values) - set(_BY_NAME))
    if unknown:
        raise PgoError(f"unknown parameters: {', '.join(unknown)}")
    v = {p.name: values.get(p.name, p.default) for p in PARAMETERS}
    for spec in PARAMETERS:
        if spec.choices and v[spec.name] not in spec.choices:
            raise PgoError(f"parameter {spec.name} must be one of {', '.join(spec.choices)}, got {v[spec.name]!r}")
    for name in ("path_publish_period_s", "rerun_keyframes_period_s", "warning_throttle_s", "mcap_flush_interval_s"):
        if not float(v[name]) >= 0:
            raise PgoError(f"parameter {name} must be >= 0, got {v[name]!r}")
    for name in ("diagnostics_period_s", "input_count_period_s"):
        if not float(v[name]) > 0:
            raise PgoError(f"parameter {name} must be > 0, got {v[name]!r}")
    if int(v["checkpoint_every_keyframes"]) < 0:
        raise PgoError(f"parameter checkpoint_every_keyframes must be >= 0, got {v['checkpoint_every_keyframes']!r}")
    if not float(v["robust_delta"]) >= 0:
        raise PgoError(f"parameter robust_delta must be >= 0 (0: the kernel's default), got {v['robust_delta']!r}")
    if int(v["qos_depth"]) < 1:
        raise PgoError(f"parameter qos_depth must be >= 1, got {v['qos_depth']!r}")
    backend = BackendConfig(
        keyframe_distance_m=float(v["keyframe_distance_m"]),
        keyframe_angle_rad=float(v["keyframe_angle_rad"]),
        keyframe_interval_ns=_seconds_to_ns(v["keyframe_interval_s"]),
        seal_delay_ns=_seconds_to_ns(v["seal_delay_s"]),
        stamp_tolerance_ns=_seconds_to_ns(v["stamp_tolerance_s"]),
        loop_closure_match_window_ns=_seconds_to_ns(v["loop_closure_match_window_s"]),
        odometry_buffer_duration_ns=_seconds_to_ns(v["odometry_buffer_duration_s"]),
        odometry_buffer_max_samples=int(v["odometry_buffer_max_samples"]),
        odometry_history_max_samples=int(v["odometry_history_max_samples"]),
        odometry_covariance_source=str(v["odometry_covariance_source"]),
        odometry_noise_model=str(v["odometry_noise_model"]),
        odometry_sigma_translation_m=tuple(float(x) for x in v["odometry_sigma_translation_m"]),
        odometry_sigma_rotation_rad=tuple(float(x) for x in v["odometry_sigma_rotation_rad"]),
        odometry_distance_floor_m=float(v["odometry_distance_floor_m"]),
        odometry_message_floor_sigma_translation_m=float(v["odometry_message_floor_sigma_translation_m"]),
        odometry_message_floor_sigma_rotation_rad=float(v["odometry_message_floor_sigma_rotation_rad"]),
        loop_closure_sigma_translation_m=tuple(float(x) for x in v["loop_closure_sigma_translation_m"]),
        loop_closure_sigma_rotation_rad=tuple(float(x) for x in v["loop_closure_sigma_rotation_rad"]),
        loop_closures_per_optimization=int(v["loop_closures_per_optimization"]),
        solver_error=str(v["error_function"]),
        solver_algorithm=str(v["solver"]),
        max_iterations=int(v["max_iterations"]),
        epsilon=float(v["epsilon"]),
        robust_kernel=str(v["robust_kernel"]),
        robust_delta=float(v["robust_delta"]) or None,
        consistency_gate=bool(v["consistency_gate"]),
        gate_quantile=float(v["gate_quantile"]),
        gate_max_ratio=float(v["gate_max_ratio"]),
    )
    backend.validate()
    own = {f.name for f in fields(NodeSettings)} - {"backend"}
    return NodeSettings(backend=backend, **{name: type(_BY_NAME[name].default)(v[name]) for name in own})
