"""Parameters of the ``pgo_chordal`` node, generated from the settings dataclasses (ROS-free).

Every parameter is one field, declared once with its default, description, choices and bounds
(:func:`pgo_chordal.backend.parameters.setting`): a field of
:class:`~pgo_chordal.backend.config.BackendConfig` (the back-end's settings) or of
:class:`NodeSettings` (the node's own: frames, message checks, publishing, logging, crash
safety). :data:`PARAMETERS` is generated from them, and with it what the node declares
(:class:`pgo_chordal.node.pgo_node.PgoNode`), how values become settings
(:func:`settings_from_values`) and the parameter table of docs/ros_interface.md
(:func:`parameter_table`). ``config/pgo.yaml`` lists every parameter with its default
(``test_node_params`` checks each key and value against the dataclasses, and the table).
Units: metres, radians and seconds, the same names in every layer.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.parameters import GROUPS, ParameterSpec, from_values, parameter_specs, setting
from pgo_chordal.core.errors import PgoError

__all__ = ["LOG_BACKENDS", "PARAMETERS", "PARENT_PID_VARIABLE", "NodeSettings", "ParameterSpec", "parameter_table",
           "settings_from_values"]

LOG_BACKENDS = ("none", "mcap", "rerun", "both")
PARENT_PID_VARIABLE = "PGO_CHORDAL_PARENT_PID"
"""Environment variable: when set, the node shuts down (cleanly) once its parent is no longer this pid."""

_FRAMES, _OUT, _LOG, _CRASH = "frames", "outputs", "logging", "crash safety"


@dataclass(frozen=True)
class NodeSettings:
    """Everything the node reads from its parameters: its own settings, and the back-end's in :attr:`backend`."""

    # -- frames and the checks of incoming messages
    map_frame: str = setting("map", "Frame of the corrected path, pose and markers (parent of the map -> odom TF).",
                             group=_FRAMES)
    odom_frame: str = setting("odom", "Frame of the odometry poses (child of the map -> odom TF).", group=_FRAMES)
    base_frame: str = setting("base_link", "Robot body frame: the <base_frame> a loop-closure frame_id must name.",
                              group=_FRAMES)
    check_loop_closure_base_frame: bool = setting(
        True, "Reject loop closures whose frame_id names another base frame than base_frame (reason bad_frame_id).",
        group=_FRAMES)
    quaternion_tolerance: float = setting(
        1e-3, "Reject a message whose quaternion norm differs from 1 by more than this.", group="loop closures")

    # -- outputs
    publish_tf: bool = setting(True, "Also broadcast map -> odom on /tf (when tf2_ros is importable).", group=_OUT)
    publish_markers: bool = setting(
        True, "Publish ~/graph_markers (MarkerArray: keyframes, odometry and loop-closure edges).", group=_OUT)
    path_publish_period_s: float = setting(
        0.5, "Minimum wall time [s] between ~/path (and ~/graph_markers) publications caused by new keyframes "
        "(0: after every new keyframe); a publication after an optimisation is never delayed.", group=_OUT, minimum=0)
    diagnostics_period_s: float = setting(
        1.0, "Period [s, steady clock] of /diagnostics (also sent after each optimisation).", group=_OUT, above=0)
    input_count_period_s: float = setting(
        0.02, "Period [s, steady clock] of ~/input_count (messages taken so far; replay paces itself by it).",
        group=_OUT, above=0)
    qos_depth: int = setting(1000, "History depth of the reliable input subscriptions (no drops below it).",
                             group=_OUT, minimum=1)
    warning_throttle_s: float = setting(
        5.0, "Per-reason rate limit [s] of the warnings about rejected messages.", group=_OUT, minimum=0)

    # -- logging and files
    log_backend: str = setting("none", "Where to log: none, mcap, rerun or both.", group=_LOG, choices=LOG_BACKENDS)
    mcap_path: str = setting(
        "pgo_chordal_log.mcap", "rosbag2 MCAP log: a .mcap file, or a bag directory (inputs, outputs, "
        "per-optimisation statistics).", group=_LOG)
    rerun_target: str = setting(
        "pgo_chordal_log.rrd", "Rerun recording: a .rrd path or a viewer URL (rerun+http://...).", group=_LOG)
    rerun_keyframes_period_s: float = setting(
        1.0, "Minimum wall time [s] between Rerun keyframe updates outside optimisations (keeps .rrd files small).",
        group=_LOG, minimum=0)
    mcap_flush_interval_s: float = setting(
        1.0, "MCAP log: at least every this long [s, steady clock] the pending messages are written and the file is "
        "made a complete MCAP (summary, footer); after a crash everything older is readable. 0: only at shutdown.",
        group=_LOG, minimum=0)
    output_directory: str = setting(
        "pgo_chordal_output", "Directory ~/save_graph writes graph.g2o and trajectory.tum into.", group=_LOG)
    summary_path: str = setting(
        "", "JSON summary written at shutdown (statistics, latencies, trajectory); '' = off.", group=_LOG)

    # -- crash safety
    checkpoint_path: str = setting(
        "", "Checkpoint file (.npz, written atomically): the whole back-end state, to resume from; '' = no "
        "checkpoints.", group=_CRASH)
    checkpoint_every_keyframes: int = setting(
        100, "Write the checkpoint each time this many more keyframes are in the graph, and at shutdown; "
        "0 = only at shutdown.", group=_CRASH, minimum=0)
    resume_from: str = setting(
        "", "Start from this checkpoint file instead of an empty graph; '' = fresh start.", group=_CRASH)

    backend: BackendConfig = field(default_factory=BackendConfig)
    """The back-end's settings (not a parameter itself: its fields are)."""

    @property
    def log_mcap(self) -> bool:
        return self.log_backend in ("mcap", "both")

    @property
    def log_rerun(self) -> bool:
        return self.log_backend in ("rerun", "both")


PARAMETERS: tuple[ParameterSpec, ...] = tuple(sorted(
    parameter_specs(BackendConfig) + parameter_specs(NodeSettings), key=lambda spec: GROUPS.index(spec.group)))
"""Every parameter of the node, grouped (:data:`~pgo_chordal.backend.parameters.GROUPS`), in field order."""
_NAMES = frozenset(spec.name for spec in PARAMETERS)


def settings_from_values(values: Mapping[str, Any]) -> NodeSettings:
    """:class:`NodeSettings` of parameter values (missing ones take their defaults); raise :class:`PgoError`."""
    unknown = sorted(set(values) - _NAMES)
    if unknown:
        raise PgoError(f"unknown parameters: {', '.join(unknown)}")
    backend = from_values(BackendConfig, values)
    backend.validate()
    return from_values(NodeSettings, values, backend=backend)


def _default_text(default: Any) -> str:
    if isinstance(default, bool):
        return str(default).lower()
    return '""' if default == "" else str(default)


def parameter_table() -> str:
    """The Markdown table of docs/ros_interface.md: every parameter, its default and its description."""
    rows = ["| parameter | default | meaning |", "| --- | --- | --- |"]
    for spec in PARAMETERS:
        text = re.sub(r"(<\w+>)", r"`\1`", spec.text)  # <placeholder> as code: Markdown would take it for HTML
        rows.append(f"| `{spec.name}` | `{_default_text(spec.default)}` | {text} |")
    return "\n".join(rows) + "\n"
