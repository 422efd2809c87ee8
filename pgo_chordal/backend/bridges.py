"""Bridge edges between odometry segments: which to release when loop closures reconnect the segments.

Segment ``s >= 1`` (docs/design.md §5.9) hangs on segment ``s - 1`` by its bridge edge (no motion,
a large covariance) until loop closures connect it to an earlier segment. From then on the bridge
is *released* (weight 0, like an edge the gate rejected): the estimate is the optimum with the
junction's motion unknown, as it is. It must go in the very run that gates the reconnecting
closures: with the chordal error a weak bridge whose rotation is far from the truth (the robot
turned while the front-end restarted) is not weak at all -- its 12-D information is floored in the
directions a large rotation error leaves -- and the optimum with it strains the reconnecting
closure until the gate rejects it (1.6 rad over a 3 s restart: standard chi2 288 at the chordal
optimum with the bridge, 13 without).

:func:`plan`: bridge ``s`` is released when segment ``s`` is connected by loop closures in use
(the run's candidates included) to a segment before it; by induction every segment stays connected
to segment 0, by its bridge or by closures. A segment that only this run's candidates reconnect
(with everything hanging on it by kept bridges) is first moved rigidly onto the candidate closure
that most of the others agree with (within :data:`AGREE_M` and :data:`AGREE_RAD`), so the robust
stage starts where the closures say, not at the bridge. :func:`holds`: after the run, whether the
released bridges' segments are still connected by the closures the gate accepted; if not, the
back-end runs again with the bridges (:mod:`pgo_chordal.backend.jobs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgo_chordal.core import se3
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_OTHER, PoseGraph

__all__ = ["AGREE_M", "AGREE_RAD", "BridgePlan", "holds", "plan"]

AGREE_M, AGREE_RAD = 1.0, 0.1
"""Two reconnecting closures agree when the segment placements they imply are this close."""


@dataclass(frozen=True)
class BridgePlan:
    release: np.ndarray
    """Edge indices of the bridges to release in this run."""
    rotations: np.ndarray
    """The warm start, reconnected segments moved onto their closures."""
    translations: np.ndarray
    moved: int
    """Vertices moved."""


class _Sets:
    """Union-find over segment indices; each set's representative is its smallest segment."""

    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: int, b: int) -> None:
        a, b = self.find(a), self.find(b)
        if a != b:
            self.parent[max(a, b)] = min(a, b)


def _sets(n: int, segment_of_vertex: np.ndarray, graph: PoseGraph, edges: np.ndarray) -> _Sets:
    sets = _Sets(n)
    for e in edges:
        sets.union(int(segment_of_vertex[graph.edge_i[e]]), int(segment_of_vertex[graph.edge_j[e]]))
    return sets


def _bridges(graph: PoseGraph, segment_of_vertex: np.ndarray) -> dict[int, int]:
    """``segment -> edge index`` of the bridges in use (kind other, weight > 0, between consecutive segments)."""
    found = {}
    for e in np.flatnonzero((graph.edge_kinds == EDGE_KIND_OTHER) & (graph.edge_weights > 0)):
        a, b = int(segment_of_vertex[graph.edge_i[e]]), int(segment_of_vertex[graph.edge_j[e]])
        if b == a + 1:
            found[b] = int(e)
    return found


def plan(graph: PoseGraph, segment_of_vertex: np.ndarray, num_segments: int, candidates: np.ndarray,
         rotations: np.ndarray, translations: np.ndarray) -> BridgePlan:
    """The bridges to release in a run gating ``candidates`` and its warm start (module docstring)."""
    R, t = rotations.copy(), translations.copy()
    bridges = _bridges(graph, segment_of_vertex)
    if not bridges:
        return BridgePlan(np.zeros(0, dtype=np.int64), R, t, 0)
    closures = np.flatnonzero((graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE) & (graph.edge_weights > 0))
    new = np.intersect1d(closures, candidates)
    old = np.setdiff1d(closures, new)
    after, before = _sets(num_segments, segment_of_vertex, graph, closures), _sets(num_segments, segment_of_vertex,
                                                                                  graph, old)
    release = [s for s in sorted(bridges) if after.find(s) < s]
    moved_total = 0
    moved_segments: set[int] = set()
    for s in release:
        if before.find(s) < s or s in moved_segments:
            continue  # connected already (or moved with an earlier one)
        group = {g for g in range(s, num_segments) if before.find(g) == s}
        for g in range(s + 1, num_segments):  # what hangs on it by kept bridges moves with it
            if g not in group and g - 1 in group and g in bridges and g not in release:
                group |= {h for h in range(g, num_segments) if before.find(h) == before.find(g)}
        inside = np.isin(segment_of_vertex, sorted(group))
        transform = _consensus(graph, new, inside, R, t)
        if transform is None:
            continue
        TR, Tt = transform
        R[inside], t[inside] = se3.compose(TR, Tt, R[inside], t[inside])
        moved_total += int(np.count_nonzero(inside))
        moved_segments |= group
    return BridgePlan(np.array([bridges[s] for s in release], dtype=np.int64), R, t, moved_total)


def _consensus(graph: PoseGraph, closures: np.ndarray, inside: np.ndarray, R: np.ndarray, t: np.ndarray):
    """``T`` moving the ``inside`` vertices onto the closure between them and the rest that most others agree
    with (ties: the first); ``None`` when no candidate joins them."""
    transforms = []
    for e in closures:
        i, j = int(graph.edge_i[e]), int(graph.edge_j[e])
        if inside[i] == inside[j]:
            continue
        ZR, Zt = graph.measurement_rotations[e], graph.measurement_translations[e]
        if inside[j]:  # X_j' = X_i Z = T X_j
            XR, Xt = se3.compose(R[i], t[i], ZR, Zt)
            transforms.append(se3.compose(XR, Xt, *se3.inverse(R[j], t[j])))
        else:  # X_i' = X_j Z^-1 = T X_i
            XR, Xt = se3.compose(R[j], t[j], *se3.inverse(ZR, Zt))
            transforms.append(se3.compose(XR, Xt, *se3.inverse(R[i], t[i])))
    if not transforms:
        return None

    def agree(a, b) -> bool:
        angle = np.arccos(np.clip(0.5 * (np.trace(a[0].T @ b[0]) - 1.0), -1.0, 1.0))
        return bool(np.linalg.norm(a[1] - b[1]) <= AGREE_M and angle <= AGREE_RAD)

    votes = [sum(agree(a, b) for b in transforms) for a in transforms]
    return transforms[int(np.argmax(votes))]


def holds(graph: PoseGraph, segment_of_vertex: np.ndarray, num_segments: int, release: np.ndarray,
          rejected: np.ndarray) -> bool:
    """Whether every released bridge's segment is still connected to an earlier one by the loop closures in use
    without the ``rejected`` ones (``graph``'s weights: the live graph's, before the run's are applied)."""
    if release.size == 0:
        return True
    closures = np.flatnonzero((graph.edge_kinds == EDGE_KIND_LOOP_CLOSURE) & (graph.edge_weights > 0))
    sets = _sets(num_segments, segment_of_vertex, graph, np.setdiff1d(closures, rejected))
    return all(sets.find(int(segment_of_vertex[graph.edge_j[b]])) < int(segment_of_vertex[graph.edge_j[b]])
               for b in release)
