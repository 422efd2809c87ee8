"""The node's logic without ROS (docs/design.md §5): :class:`PoseGraphBackend` and what it takes and returns."""

from pgo_chordal.backend.config import BackendConfig
from pgo_chordal.backend.files import SavedGraph
from pgo_chordal.backend.inputs import ODOMETRY_SEGMENT, CurrentPose, Notice, Outcome
from pgo_chordal.backend.pose_graph_backend import OptimizationRun, PoseGraphBackend, Snapshot

__all__ = ["ODOMETRY_SEGMENT", "BackendConfig", "CurrentPose", "Notice", "OptimizationRun", "Outcome",
           "PoseGraphBackend", "SavedGraph", "Snapshot"]
