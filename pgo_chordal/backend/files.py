"""The back-end's file output (``~/save_graph``): the graph as g2o, the corrected keyframes as TUM.

The g2o file (:func:`pgo_chordal.io.g2o.write_g2o`) holds the graph at the current estimate with
loop closures rejected by the consistency gate as ``# weight 0, disabled:`` comment lines, so it is
the problem that was solved; the TUM file (:func:`pgo_chordal.io.tum.write_tum`) one corrected
keyframe a line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.io.g2o import write_g2o
from pgo_chordal.io.tum import write_tum

__all__ = ["GRAPH_FILE", "TRAJECTORY_FILE", "SavedGraph", "save_graph"]

GRAPH_FILE = "graph.g2o"
TRAJECTORY_FILE = "trajectory.tum"


@dataclass(frozen=True)
class SavedGraph:
    """What :func:`save_graph` wrote."""

    g2o_path: Path
    tum_path: Path
    vertices: int
    edges: int
    edges_in_use: int
    """Edges not disabled (the others, rejected loop closures, are comments in the g2o file)."""

    def __str__(self) -> str:
        counts = f"{self.vertices} vertices, {self.edges_in_use} edges" + (
            f", {self.edges - self.edges_in_use} rejected loop closures as comments"
            if self.edges_in_use < self.edges else "")
        return f"wrote {self.g2o_path} ({counts}) and {self.tum_path}"


def save_graph(directory, graph: PoseGraph, stamps_ns: np.ndarray) -> SavedGraph:
    """Write ``directory/graph.g2o`` and ``directory/trajectory.tum`` of ``graph`` (vertices at ``stamps_ns``)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    g2o_path = directory / GRAPH_FILE
    write_g2o(graph, g2o_path)
    tum_path = write_tum(directory / TRAJECTORY_FILE, stamps_ns, graph.rotations, graph.translations)
    return SavedGraph(g2o_path, tum_path, graph.num_vertices, graph.num_edges, int(np.count_nonzero(
        graph.edge_weights > 0)))
