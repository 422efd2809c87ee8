"""``pgo-chordal g2o-to-bag IN.g2o OUT.mcap [--rate HZ] [--ground-truth GT.g2o]``: a g2o graph as a bag.

The bag is what a front-end would have published for the graph (topics and frames as
``make-bag``'s, :mod:`pgo_chordal.cli.make_bag`):

* vertices, in id order, get synthetic stamps ``start + k / rate`` (``start`` the
  simulator's fixed epoch), so ids must be consecutive integers;
* the odometry edges (``to == from + 1``; the first one of each pair) give ``/odom``, one
  message per vertex: the first vertex at the file's estimate of it, every next one the
  previous composed with the edge, ``P_{k+1} = P_k Z_{k,k+1}``. The pose covariance is
  the sum of the edges' covariances ``Omega^-1`` so far, each rotated from its ``from``
  vertex's frame onto the odom axes (:func:`pgo_chordal.sim.simulator.cumulative_odom_covariance`),
  so ``B (C_{k+1} - C_k) B^T`` with ``B = blockdiag(R_k^T, R_k^T)`` is the edge's;
* every other edge is a ``/loop_closure`` from the earlier vertex ``i`` to the later
  ``j``: an edge stored the other way round is inverted, ``Z_ji = Z_ij^-1``, its
  covariance moved to the new frame, ``C_ji = Ad(Z_ij) C_ij Ad(Z_ij)^T`` (right
  perturbations, to first order). It is logged ``--loop-delay`` after ``t_j`` so that a
  player ordering by time delivers the odometry of ``t_j`` first;
* ``--ground-truth GT.g2o`` (the same vertex ids) adds ``/ground_truth`` in ``world``;
* an MCAP metadata record ``pgo_chordal.node_parameters`` (:data:`NODE_PARAMETERS_RECORD`) holds the
  node parameters under which the node solves the file's problem: the message covariances are the
  edges' information (``odometry_covariance_source: message``) and every vertex is a keyframe
  (``keyframe_interval_s`` half the vertex period, the distance and angle thresholds off), and no odometry step
  is a discontinuity (``odometry_max_speed_m_s`` and ``odometry_max_angular_speed_rad_s`` 0): the file's
  odometry edges are measurements, not a front-end's glitches, whatever speed the vertex rate gives them
  (sphere2500 at 10 vertices/s has steps the node's defaults reject as spikes).
  ``pgo-chordal replay`` passes them to the node (a ``-p`` of its own wins).

The vertex estimates of ``IN.g2o`` other than the first are not used: the bag's odometry
*is* the odometry chain of the edges.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pgo_chordal.cli.make_bag import (
    BASE_FRAME,
    GROUND_TRUTH_TOPIC,
    LOOP_CLOSURE_TOPIC,
    ODOM_FRAME,
    ODOM_TOPIC,
    WORLD_FRAME,
)
from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.sim.simulator import (
    DEFAULT_START_STAMP_NS,
    STANDARD_FROM_ROTATION_VECTOR,
    cumulative_odom_covariance,
)

NODE_PARAMETERS_RECORD = "pgo_chordal.node_parameters"
"""Name of the MCAP metadata record with the node parameters a bag is meant to be replayed with."""


def node_parameters(rate_hz: float) -> dict[str, str]:
    """The node parameters under which the node's graph is the file's (module docstring): the message
    covariances as they are (no floor, no ceiling but a far one), every vertex a keyframe, every step taken."""
    return {"odometry_covariance_source": "message", "keyframe_interval_s": repr(0.5 / rate_hz),
            "keyframe_distance_m": "0.0", "keyframe_angle_rad": "0.0",
            "odometry_max_speed_m_s": "0.0", "odometry_max_angular_speed_rad_s": "0.0",
            "odometry_message_floor_sigma_translation_m": repr(FLOOR_SIGMA),
            "odometry_message_floor_sigma_rotation_rad": repr(FLOOR_SIGMA),
            "odometry_bridge_sigma_translation_m": "1000000.0", "odometry_bridge_sigma_rotation_rad": "1000000.0"}


FLOOR_SIGMA = 1e-9
"""The message covariances' floor in a g2o bag, and the first vertex's covariance (``FLOOR_SIGMA^2 I``): an
all-zero covariance means "unknown" in ROS, which the node replaces by its configured model."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="input .g2o graph")
    parser.add_argument("output", help="output bag (.mcap file, or a bag directory)")
    parser.add_argument("--rate", type=float, default=10.0, help="vertices per second (default: 10)")
    parser.add_argument("--ground-truth", help="a .g2o file with the true poses of the same vertices")
    parser.add_argument("--loop-delay", type=float, default=0.001,
                        help="seconds between t_j and the loop closure's log time (default: 0.001)")


def invert_measurements(R: np.ndarray, t: np.ndarray, cov_standard: np.ndarray):
    """``Z^-1`` and its standard covariance ``C' = J Ad(Z) J^-1 C J^-1 Ad(Z)^T J`` (``J`` = rotation-vector -> q_v).

    ``Z exp(xi)`` inverted is ``exp(-xi) Z^-1 = Z^-1 exp(-Ad(Z) xi)``.
    """
    Ri, ti = se3.inverse(R, t)
    scale = STANDARD_FROM_ROTATION_VECTOR
    ad = se3.adjoint(R, t) * (scale[:, None] / scale[None, :])
    return Ri, ti, ad @ cov_standard @ np.swapaxes(ad, -1, -2)


def odometry_chain(graph: PoseGraph) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex order by id, the first odometry edge into each next vertex, and the other edges.

    Returns ``(order, chain_edges, other_edges)``: vertex indices sorted by id, for
    ``k >= 1`` the edge index from ``order[k-1]`` to ``order[k]``, and the remaining edge
    indices. Raises :class:`PgoError` when ids are not consecutive or an odometry edge is
    missing.
    """
    ids = graph.ids
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    if sorted_ids.size and np.any(np.diff(sorted_ids) != 1):
        gap = int(sorted_ids[np.flatnonzero(np.diff(sorted_ids) != 1)[0]])
        raise PgoError(f"vertex ids must be consecutive integers (no vertex after {gap})")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    ri, rj = rank[graph.edge_i], rank[graph.edge_j]
    odometry = np.flatnonzero(rj == ri + 1)
    into, first = np.unique(rj[odometry], return_index=True)
    chain = np.full(order.size, -1, dtype=np.int64)
    chain[into] = odometry[first]
    missing = np.flatnonzero(chain[1:] < 0)
    if missing.size:
        k = int(missing[0]) + 1
        raise PgoError(f"no odometry edge {sorted_ids[k - 1]} -> {sorted_ids[k]}: the bag's odometry needs the chain")
    other = np.setdiff1d(np.arange(graph.num_edges), chain[1:])
    return order, chain[1:], other


def g2o_to_bag(graph: PoseGraph, output: str | Path, *, rate_hz: float = 10.0, ground_truth: PoseGraph | None = None,
               loop_delay_s: float = 0.001, start_stamp_ns: int = DEFAULT_START_STAMP_NS) -> int:
    """Write ``graph`` as a bag (module docstring); returns the number of messages."""
    from msg_adapters.bag import BagWriter
    from msg_adapters.loop_closure import loop_closure_message
    from msg_adapters.odometry import odometry_message

    if not rate_hz > 0:
        raise PgoError(f"--rate must be positive, got {rate_hz}")
    order, chain, other = odometry_chain(graph)
    n = order.size
    stamps = start_stamp_ns + np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    edge_cov = np.linalg.inv(graph.information)
    ZR, Zt = graph.measurement_rotations, graph.measurement_translations
    pose_R = np.empty((n, 3, 3))
    pose_t = np.empty((n, 3))
    pose_R[0], pose_t[0] = graph.rotations[order[0]], graph.translations[order[0]]
    for k in range(1, n):  # a cumulative product, sequential by nature; one message per vertex follows anyway
        pose_R[k], pose_t[k] = se3.compose(pose_R[k - 1], pose_t[k - 1], ZR[chain[k - 1]], Zt[chain[k - 1]])
    pose_cov = cumulative_odom_covariance(pose_R[:-1], edge_cov[chain]) + FLOOR_SIGMA**2 * np.eye(6)

    rank = np.empty_like(order)
    rank[order] = np.arange(n)
    li, lj = rank[graph.edge_i[other]], rank[graph.edge_j[other]]
    L_R, L_t, L_cov = ZR[other].copy(), Zt[other].copy(), edge_cov[other].copy()
    backwards = li > lj
    if np.any(backwards):
        L_R[backwards], L_t[backwards], L_cov[backwards] = invert_measurements(
            L_R[backwards], L_t[backwards], L_cov[backwards])
        li[backwards], lj[backwards] = lj[backwards].copy(), li[backwards].copy()
    loop_order = np.lexsort((li, lj))
    loop_log = stamps[lj[loop_order]] + int(round(loop_delay_s * 1e9))
    loop_at = np.searchsorted(stamps, loop_log, side="right")

    gt_R = gt_t = None
    if ground_truth is not None:
        try:
            gt_index = np.array([ground_truth.index_of(i) for i in graph.ids[order]])
        except PgoError as exc:
            raise PgoError(f"ground truth lacks a vertex of the graph: {exc}") from None
        gt_R, gt_t = ground_truth.rotations[gt_index], ground_truth.translations[gt_index]

    with BagWriter(output) as bag:
        bag.add_metadata(NODE_PARAMETERS_RECORD, node_parameters(rate_hz))
        bag.register_topic(ODOM_TOPIC, "nav_msgs/msg/Odometry")
        bag.register_topic(LOOP_CLOSURE_TOPIC, "geometry_msgs/msg/PoseWithCovarianceStamped")
        if gt_R is not None:
            bag.register_topic(GROUND_TRUTH_TOPIC, "nav_msgs/msg/Odometry")

        def write_loops(until: int, cursor: int) -> int:
            while cursor < loop_order.size and loop_at[cursor] <= until:
                m = loop_order[cursor]
                msg = loop_closure_message(int(stamps[li[m]]), int(stamps[lj[m]]), L_R[m], L_t[m], L_cov[m],
                                           BASE_FRAME)
                bag.write(LOOP_CLOSURE_TOPIC, msg, int(loop_log[cursor]))
                cursor += 1
            return cursor

        cursor = 0
        for k, stamp in enumerate(stamps.tolist()):
            cursor = write_loops(k, cursor)
            bag.write(ODOM_TOPIC, odometry_message(stamp, pose_R[k], pose_t[k], ODOM_FRAME, BASE_FRAME,
                                                   pose_cov[k]), stamp)
            if gt_R is not None:
                bag.write(GROUND_TRUTH_TOPIC, odometry_message(stamp, gt_R[k], gt_t[k], WORLD_FRAME, BASE_FRAME),
                          stamp)
        write_loops(n, cursor)
        return bag.message_count


def run(args: argparse.Namespace) -> int:
    from pgo_chordal.io.g2o import read_g2o

    graph = read_g2o(args.input)
    ground_truth = read_g2o(args.ground_truth) if args.ground_truth else None
    count = g2o_to_bag(graph, args.output, rate_hz=args.rate, ground_truth=ground_truth,
                       loop_delay_s=args.loop_delay)
    print(f"{args.output}: {count} messages ({graph.num_vertices} vertices, {graph.num_edges} edges)")
    return 0
