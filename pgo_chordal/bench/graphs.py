"""The benchmark's synthetic pose graphs (10k-200k vertices) and where the public datasets are found."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from pgo_chordal.bench.config import GARAGE_SIM, SYNTHETIC_SIZES


# --------------------------------------------------------------------------- synthetic graphs
def synthetic_graph(num_vertices: int, seed: int = 0):
    """A deterministic Manhattan-world pose graph: a drive on a street grid over two floors, odometry + loop closures.

    Streets run along the lattice lines ``x = 0 (mod 8)`` and ``y = 0 (mod 8)`` of a
    square sized for about four visits per street cell. The robot moves 1 m per step;
    at an intersection it goes straight (40%), turns left or right (25% each) or takes
    the ramp to the other floor (10%), and turns back at the border. A vertex that
    re-enters a cell visited at least 20 steps earlier gets a loop closure to the most
    recent such visit with probability 0.5 (a revisited street gives a run of closures,
    as a real front-end would). Measurements are the true relative poses with
    right-multiplied noise (0.02 m, 0.005 rad); the information is the inverse
    covariance in g2o's ``(t, q_v)`` (``q_v ~ rot/2``). The initial estimate composes
    the noisy odometry. Per-step Python code is fine here: this is a generator, not a
    solver path.
    """
    from pgo_chordal.core.graph import PoseGraph
    from pgo_chordal.core.se3 import compose, exp_so3, relative

    rng = np.random.default_rng(seed)
    floors, block = 2, 8
    side = block * max(2, int(round(math.sqrt(num_vertices * block / (8.0 * floors)) / block)))
    headings = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]])
    position = np.zeros((num_vertices, 3), dtype=np.int64)
    heading = np.zeros(num_vertices, dtype=np.int64)
    choice = rng.random(num_vertices)
    for k in range(1, num_vertices):
        h, p = int(heading[k - 1]), position[k - 1].copy()
        if p[0] % block == 0 and p[1] % block == 0:  # an intersection
            if choice[k] < 0.10 and position[k - 1 - min(k - 1, 1), 2] == p[2]:
                p[2] = 1 - p[2]  # the ramp: a vertical step, same heading
                heading[k], position[k] = h, p
                continue
            if choice[k] < 0.35:
                h = (h + 1) % 4
            elif choice[k] < 0.60:
                h = (h - 1) % 4
        step = p + headings[h]
        if not (0 <= step[0] <= side and 0 <= step[1] <= side):
            h = (h + 2) % 4
            step = p + headings[h]
        heading[k], position[k] = h, step
    yaw = heading * (np.pi / 2)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((num_vertices, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    t = position * np.array([1.0, 1.0, 3.0])

    # loop closures: most recent earlier visit of the same cell, at least 20 steps back
    cell = (position[:, 2] * (side + 1) + position[:, 1]) * (side + 1) + position[:, 0]
    last_visit: dict[int, int] = {}
    loop_i, loop_j = [], []
    accept = rng.random(num_vertices) < 0.5
    for k in range(num_vertices):
        m = last_visit.get(int(cell[k]))
        if m is not None and k - m >= 20 and accept[k]:
            loop_i.append(m)
            loop_j.append(k)
        last_visit[int(cell[k])] = k
    ei = np.concatenate([np.arange(num_vertices - 1), np.asarray(loop_i, dtype=np.int64)])
    ej = np.concatenate([np.arange(1, num_vertices), np.asarray(loop_j, dtype=np.int64)])
    sigma_t, sigma_r = 0.02, 0.005
    ZR, Zt = relative(R[ei], t[ei], R[ej], t[ej])
    ZR, Zt = compose(ZR, Zt, exp_so3(rng.normal(scale=sigma_r, size=(ei.size, 3))),
                     rng.normal(scale=sigma_t, size=(ei.size, 3)))
    info = np.diag(np.r_[np.full(3, sigma_t ** -2), np.full(3, (sigma_r / 2) ** -2)])
    information = np.broadcast_to(info, (ei.size, 6, 6)).copy()
    # initial estimate: compose the noisy odometry (sequential: a prefix product)
    R0, t0 = np.empty_like(R), np.empty_like(t)
    R0[0], t0[0] = R[0], t[0]
    for k in range(1, num_vertices):
        t0[k] = R0[k - 1] @ Zt[k - 1] + t0[k - 1]
        R0[k] = R0[k - 1] @ ZR[k - 1]
    ids = np.arange(num_vertices)
    kinds = np.r_[np.zeros(num_vertices - 1, dtype=np.int64), np.ones(len(loop_i), dtype=np.int64)]
    return PoseGraph.from_arrays(ids, R0, t0, np.zeros(num_vertices, dtype=bool), ei, ej, ZR, Zt, information, kinds)


def loop_graph(num_vertices: int = 8, seed: int = 0):
    """A small closed drive: ``num_vertices`` poses evenly round a circle of 1 m a pose, odometry and the loop
    closure from the last pose to the first, noisy as :func:`synthetic_graph`'s, the initial estimate the composed
    odometry. The bench's warm-up for a few poses (a chain, without the closure, is indeterminate to GTSAM's
    ``InitializePose3``)."""
    from pgo_chordal.core.graph import PoseGraph
    from pgo_chordal.core.se3 import compose, exp_so3, relative

    rng = np.random.default_rng(seed)
    yaw = np.arange(num_vertices) * (2 * np.pi / num_vertices)
    R = exp_so3(np.outer(yaw, [0.0, 0.0, 1.0]))
    radius = num_vertices / (2 * np.pi)
    t = radius * np.stack([np.sin(yaw), 1 - np.cos(yaw), np.zeros(num_vertices)], axis=1)
    ei = np.r_[np.arange(num_vertices - 1), num_vertices - 1]
    ej = np.r_[np.arange(1, num_vertices), 0]
    sigma_t, sigma_r = 0.02, 0.005
    ZR, Zt = relative(R[ei], t[ei], R[ej], t[ej])
    ZR, Zt = compose(ZR, Zt, exp_so3(rng.normal(scale=sigma_r, size=(ei.size, 3))),
                     rng.normal(scale=sigma_t, size=(ei.size, 3)))
    info = np.diag(np.r_[np.full(3, sigma_t ** -2), np.full(3, (sigma_r / 2) ** -2)])
    R0, t0 = R.copy(), t.copy()
    for k in range(1, num_vertices):
        R0[k], t0[k] = compose(R0[k - 1], t0[k - 1], ZR[k - 1], Zt[k - 1])
    kinds = np.r_[np.zeros(num_vertices - 1, dtype=np.int64), 1]
    return PoseGraph.from_arrays(np.arange(num_vertices), R0, t0, np.zeros(num_vertices, dtype=bool), ei, ej, ZR,
                                 Zt, np.broadcast_to(info, (ei.size, 6, 6)).copy(), kinds)


def garage_sim_graph():
    """The simulator's garage drive behind ``bags/garage_sim.mcap`` (``SimConfig()``, seed 7) as a pose graph."""
    from pgo_chordal.sim.simulator import SimConfig, graph_from_run, simulate

    return graph_from_run(simulate(SimConfig(), 7)).graph


def dataset_file(name: str, cache: Path) -> Path:
    if name == GARAGE_SIM or name in SYNTHETIC_SIZES:  # generated once into the run's cache
        path = cache / f"{name}.g2o"
        if not path.exists():
            from pgo_chordal.io.g2o import write_g2o

            write_g2o(garage_sim_graph() if name == GARAGE_SIM else synthetic_graph(SYNTHETIC_SIZES[name]), path)
        return path
    directory = Path(os.environ.get("PGO_DATASETS", "/work/shared/datasets"))
    path = directory / f"{name}.g2o"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset (set PGO_DATASETS)")
    return path
