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

import difflib
import os
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.parameters import GROUPS, ParameterSpec, from_values, parameter_specs, setting
from pgo_chordal.core.errors import PgoError

__all__ = ["LOG_BACKENDS", "PARAMETERS", "PARENT_PID_VARIABLE", "NodeSettings", "ParameterError", "ParameterSpec",
           "as_parameter_error", "check_node_settings", "parameter_table", "settings_from_values",
           "similar_parameters"]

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
        1e-3, "Reject a message whose quaternion norm differs from 1 by more than this.", group="loop closures",
        above=0)

    # -- outputs
    publish_tf: bool = setting(
        True, "Publish map -> odom on /tf (tf2_msgs/TFMessage): every transform_publish_period_s and after every "
        "optimisation.", group=_OUT)
    transform_publish_period_s: float = setting(
        0.05, "Period [s, steady clock] of map -> odom on /tf (as slam_toolbox's transform_publish_period; a "
        "transform unchanged since the last one, same stamp, is not sent again). 0: with every corrected pose.",
        group=_OUT, minimum=0)
    transform_timeout_s: float = setting(
        0.1, "/tf's map -> odom is stamped with the newest odometry stamp plus this [s] (slam_toolbox's "
        "transform_timeout), so a lookup at the newest odometry time finds it; ~/map_to_odom keeps the odometry "
        "stamp.", group=_OUT, minimum=0)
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


class ParameterError(PgoError):
    """A parameter whose value cannot work: :attr:`name` and :attr:`reason`.

    ``pgo_node`` prints it as the one line ``pgo_node: invalid parameter NAME: reason`` and exits with status 2.
    """

    def __init__(self, name: str, reason: str) -> None:
        self.name, self.reason = name, reason
        super().__init__(f"invalid parameter {name}: {reason}")


def as_parameter_error(exc: PgoError) -> ParameterError | None:
    """``exc``, a settings check's error, as the :class:`ParameterError` of the parameter its message names first.

    The checks of :func:`settings_from_values` (bounds, choices, types; ``BackendConfig.validate``) raise
    :class:`PgoError` with the parameter's name in the message; ``None`` when the message names none.
    """
    if isinstance(exc, ParameterError):
        return exc
    text = str(exc)
    named = getattr(exc, "parameter", None)
    if named not in _NAMES:
        found = [(m.start(), spec.name) for spec in PARAMETERS
                 if (m := re.search(rf"(?<![\w.]){re.escape(spec.name)}(?!\w)", text))]
        if not found:
            return None
        named = min(found)[1]
    # "parameter NAME must be ...", "invalid value of parameter NAME: ...", "NAME must be ...": the rest is the reason
    match = re.match(rf"(?:invalid value of )?(?:parameter )?{re.escape(named)}(?::\s*|\s+(?=(?:must|is|has|should)\b))"
                     r"(.+)", text, re.DOTALL)
    return ParameterError(named, match.group(1) if match else text)


def similar_parameters(name: str) -> list[str]:
    """Declared parameter names close to ``name`` (for a misspelt override)."""
    return difflib.get_close_matches(name, sorted(_NAMES), n=3, cutoff=0.75)


# ------------------------------------------------------------------------------- start-up checks
def check_node_settings(settings: NodeSettings) -> None:
    """Raise :class:`ParameterError` for the first node setting that cannot work, before anything starts.

    :func:`settings_from_values` has checked types, bounds and finiteness; this checks what needs the
    file system or more than one value: the frames (non-empty, ``base_frame`` without ``@``, map and odom
    frames distinct); every file the node will write, creatable and writable (``output_directory``,
    ``summary_path``, ``checkpoint_path``, the logs of ``log_backend``: ``mcap_path``, and ``rerun_target``,
    whose viewer URLs are checked for their syntax only); ``resume_from`` readable. Nothing is left
    behind: a probe file is created in the nearest existing directory and removed at once.
    """
    s = settings
    for name in ("map_frame", "odom_frame", "base_frame"):
        if not getattr(s, name).strip():
            raise ParameterError(name, "must not be empty")
    if "@" in s.base_frame:
        raise ParameterError("base_frame", f"must not contain '@' (a loop-closure frame_id is "
                                           f"'<base_frame>@<sec>.<nanosec>'), got {s.base_frame!r}")
    if s.odom_frame == s.map_frame:
        raise ParameterError("odom_frame", f"must differ from map_frame, both are {s.map_frame!r}")
    checks = [("output_directory", _directory_problem)]
    if s.log_mcap:
        checks.append(("mcap_path", _file_problem if s.mcap_path.endswith(".mcap") else _directory_problem))
    if s.log_rerun:
        checks.append(("rerun_target", _rerun_target_problem))
    checks += [(name, _file_problem) for name in ("summary_path", "checkpoint_path") if getattr(s, name)]
    if s.resume_from:
        checks.append(("resume_from", _readable_problem))
    for name, check in checks:
        value = getattr(s, name)
        problem = check(value) if value.strip() else "must not be empty"
        if problem is not None:
            raise ParameterError(name, problem)


def _creatable_in(directory: Path, what: str) -> str | None:
    """Why files cannot be created in ``directory`` (made with its missing parents), or ``None``: "cannot WHAT: ..."."""
    existing = Path(os.path.abspath(directory))
    while not os.path.lexists(existing):
        existing = existing.parent
    if not existing.is_dir():
        return f"cannot {what}: {existing} is not a directory"
    try:  # os.access says yes to root on /proc and read-only mounts: try it
        fd, probe = tempfile.mkstemp(prefix=".pgo_chordal_probe_", dir=existing)
    except OSError as exc:
        return f"cannot {what}: {exc.strerror or exc} (in {existing})"
    os.close(fd)
    os.unlink(probe)
    return None


def _directory_problem(text: str) -> str | None:
    path = Path(text)
    if os.path.lexists(path) and not path.is_dir():
        return f"{path} exists and is not a directory"
    return _creatable_in(path, f"write into {path}" if path.is_dir() else f"create {path}")


def _file_problem(text: str) -> str | None:
    """A file written in place or atomically through a temporary file beside it: both must be possible."""
    path = Path(text)
    if path.is_dir():
        return f"{path} is a directory"
    if path.exists():
        try:
            with open(path, "ab"):  # append: opens for writing, changes nothing
                pass
        except OSError as exc:
            return f"cannot write {path}: {exc.strerror or exc}"
    return _creatable_in(path.parent, f"create {path}" if not path.exists() else f"replace {path}")


def _readable_problem(text: str) -> str | None:
    path = Path(text)
    if not path.is_file():
        return f"{path} is not a file" if path.exists() else f"{path} does not exist"
    try:
        with open(path, "rb"):
            pass
    except OSError as exc:
        return f"cannot read {path}: {exc.strerror or exc}"
    return None


def _rerun_target_problem(text: str) -> str | None:
    from pgo_chordal.node.rerun_recorder import parse_target

    try:
        target = parse_target(text)
    except ValueError as exc:
        return str(exc)
    if target.kind == "file":
        return _file_problem(target.location)
    parts = urlsplit(target.location)
    try:
        parts.port  # noqa: B018 (raises for a port that is not a number in 0..65535)
    except ValueError:
        return f"{target.location!r} has no valid port"
    if not parts.hostname:
        return f"{target.location!r} names no host"
    return None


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
