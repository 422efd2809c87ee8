"""Pose graphs with known ground truth for the paper's experiments (Section V-A).

A :class:`GroundTruth` is a topology -- edges ``i -> j`` between vertex *indices* -- and the
true poses ``(R (N,3,3), t (N,3))``. Its measurements are never used: :func:`noisy_graph`
re-draws every edge's measurement from the ground truth with one Table I configuration,
``Z = perturb(X_i^-1 X_j)`` (:func:`pgo_chordal.core.noise.perturb_measurements`), and gives every
edge the information ``information_6d_for(config)`` (the inverse noise covariance in the
standard parametrisation). Vertex 0 is FIX-marked and sits at its true pose, so every initial
guess and every optimum share the ground truth's gauge.

Datasets (:data:`DATASETS`, Table II's names on the left):

* ``gar``, ``sph-a``, ``tor-a`` -- the real benchmarks ``parking-garage``, ``sphere2500``,
  ``torus3D`` from ``$PGO_DATASETS``. They come without ground truth, so **ground truth is
  their standard optimum**: the lower standard chi2 of standard Gauss-Newton (100 iterations)
  started (a) from the file's vertex estimates and (b) from the chordal initialisation of the
  file's graph (:func:`standard_optimum`). (a) alone is not enough: on torus3D it stops in a
  local minimum, chi2 1.9972e4, against 1.4575e4 from (b). The file's measurements and
  information are then discarded (the noise is re-drawn as above); only the topology and
  the geometry of that optimum are kept.
* ``sph-gt`` -- gtsam's ``Data/sphere2500_groundtruth.txt`` from the ``gtsam`` wheel: the
  sphere2500 graph with noise-free ``EDGE3`` measurements and **no vertex lines**. Vertices are
  built by composing the odometry chain ``X_{k+1} = X_k Z_{k,k+1}`` from ``X_0 = I``
  (:func:`pgo_chordal.core.initialization.odometry_initialization`); the loop closures agree with
  that composition to the file's printed precision (checked in the tests), so it is a true
  ground truth.
* ``sph-b`` -- generated :func:`sphere`: the geometry and topology of g2o's ``create_sphere``
  with its defaults (50 laps of 50 poses, radius 100 m, three loop closures to the previous lap
  per pose): 2500 poses, 9799 edges.
* ``tor-b`` -- generated :func:`torus`: 50 laps of 100 poses around a torus (major radius 16 m,
  minor radius 8 m; about 1 m between poses along and across laps), loop closures to the pose of
  the previous lap at the same major angle and from the last lap to the first: 5000 poses,
  9999 edges (torus3D: 5000 / 9048).
* ``grid`` -- generated :func:`grid_3d`: a 10 x 10 x 10 lattice, 1 m spacing, visited in
  boustrophedon order, every lattice neighbour pair an edge: 1000 poses, 2700 edges. (The
  paper's grid is presumably ``grid3D``, 8000 poses / 22236 edges, same density; 10^3 keeps
  the sweep affordable on two cores.)
* ``s-man`` -- generated :func:`sim_manhattan`: the random walk of g2o's 3D simulator
  (``test_simulator3d``: 1 m straight with probability 0.7, 90 degree turns on the spot with
  0.15 each, turning back at the borders of a 25 m world), 3500 poses, planar, with loop
  closures to earlier visits of the same place (see the function).
* ``tiny-*`` -- small versions of the generators for tests and ``--quick``.

Everything is deterministic: generators take explicit seeds, realisations draw from
:func:`realisation_seed` (a hash of dataset, noise and realisation index, stable across
processes and machines).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.core.initialization import chordal_initialization, odometry_initialization
from pgo_chordal.core.noise import NoiseConfig, information_6d_for, perturb_measurements
from pgo_chordal.core.solver import Optimizer, SolverOptions
from pgo_chordal.io.g2o import parse_g2o_lines, read_g2o

__all__ = [
    "DATASETS",
    "DatasetSpec",
    "GroundTruth",
    "datasets_dir",
    "dataset_fingerprint",
    "grid_3d",
    "gtsam_sphere_ground_truth",
    "load",
    "noisy_graph",
    "realisation_seed",
    "sim_manhattan",
    "sphere",
    "standard_optimum",
    "torus",
]

Topology = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""``(R (N,3,3), t (N,3), edge_i (M,), edge_j (M,))`` of a generator."""


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """A topology with true poses. ``edge_i``/``edge_j`` are vertex indices, ``i -> j`` measures ``X_i^-1 X_j``."""

    name: str
    description: str
    rotations: np.ndarray = field(repr=False)
    translations: np.ndarray = field(repr=False)
    edge_i: np.ndarray = field(repr=False)
    edge_j: np.ndarray = field(repr=False)
    provenance: dict = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_i.shape[0])


# --------------------------------------------------------------------------- generators
def _odometry_edges(n: int) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(1, n)
    return k - 1, k


def sphere(nodes_per_level: int = 50, laps: int = 50, radius: float = 100.0) -> Topology:
    """g2o ``create_sphere``'s geometry and topology (its defaults are this function's).

    Pose ``k`` (lap ``f = k // nodes_per_level``, index ``n = k % nodes_per_level``) has
    ``R = Rz(-pi + 2 pi n / nodes_per_level) Ry(-pi/2 + (k + 1) pi / (laps nodes_per_level))``
    and ``t = R (radius, 0, 0)``: ``laps`` circles of latitude climbing from the south pole.
    Edges: the odometry chain, then from every pose of lap ``f - 1`` to the poses of lap ``f``
    with index ``nn - 1, nn, nn + 1`` (the ``nn + 1`` one is skipped in the last lap).
    """
    n_total = nodes_per_level * laps
    k = np.arange(n_total)
    yaw = -np.pi + 2.0 * np.pi * (k % nodes_per_level) / nodes_per_level
    pitch = -0.5 * np.pi + (k + 1) * np.pi / n_total
    R = se3.euler_to_rotmat(np.stack([np.zeros(n_total), pitch, yaw], axis=1))
    t = R[:, :, 0] * radius
    odo_i, odo_j = _odometry_edges(n_total)
    lap, index, offset = np.meshgrid(np.arange(1, laps), np.arange(nodes_per_level), np.array([-1, 0, 1]),
                                     indexing="ij")
    keep = ~((lap == laps - 1) & (offset == 1))
    loop_i = ((lap - 1) * nodes_per_level + index)[keep]
    loop_j = (lap * nodes_per_level + index + offset)[keep]
    return R, t, np.concatenate([odo_i, loop_i]), np.concatenate([odo_j, loop_j])


def torus(laps: int = 50, nodes_per_lap: int = 100, major_radius: float = 16.0,
          minor_radius: float = 8.0) -> Topology:
    """A helix on a torus: ``laps`` laps of ``nodes_per_lap`` poses around the major circle.

    Pose ``k`` is at major angle ``theta = 2 pi k / nodes_per_lap`` and minor angle
    ``phi = 2 pi k / (laps nodes_per_lap)`` (one turn around the tube over the whole run), at
    ``((a + b cos phi) cos theta, (a + b cos phi) sin theta, b sin phi)``. Its x axis is the
    direction of travel, its z axis the outward surface normal. Edges: the odometry chain, from
    every pose to the pose one lap later (same ``theta``), and from the last lap's poses to the
    first lap's (closing the tube).
    """
    n_total = laps * nodes_per_lap
    k = np.arange(n_total, dtype=float)
    theta = 2.0 * np.pi * k / nodes_per_lap
    phi = 2.0 * np.pi * k / n_total
    a, b = major_radius, minor_radius
    ring = a + b * np.cos(phi)
    t = np.stack([ring * np.cos(theta), ring * np.sin(theta), b * np.sin(phi)], axis=1)
    dtheta, dphi = 2.0 * np.pi / nodes_per_lap, 2.0 * np.pi / n_total
    tangent = np.stack([-ring * np.sin(theta) * dtheta - b * np.sin(phi) * np.cos(theta) * dphi,
                        ring * np.cos(theta) * dtheta - b * np.sin(phi) * np.sin(theta) * dphi,
                        b * np.cos(phi) * dphi], axis=1)
    normal = np.stack([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)], axis=1)
    x_axis = tangent / np.linalg.norm(tangent, axis=1, keepdims=True)
    R = np.stack([x_axis, np.cross(normal, x_axis), normal], axis=2)
    odo_i, odo_j = _odometry_edges(n_total)
    later = np.arange(n_total - nodes_per_lap)
    last_lap = np.arange(n_total - nodes_per_lap, n_total)
    ei = np.concatenate([odo_i, later, last_lap])
    ej = np.concatenate([odo_j, later + nodes_per_lap, last_lap - (n_total - nodes_per_lap)])
    return R, t, ei, ej


def grid_3d(size: int = 10, spacing: float = 1.0) -> Topology:
    """A ``size^3`` lattice visited in boustrophedon order; every pair of lattice neighbours is an edge.

    The robot snakes along x, steps in y, snakes back, ..., climbs one layer in z and snakes
    back over the layer. Its heading (a yaw, no roll/pitch) is the direction of its next
    horizontal move. Edges: the odometry chain along the visit order, then every other pair
    of 6-neighbours of the lattice, from the earlier to the later visit.
    """
    s = size
    z = np.repeat(np.arange(s), s * s)
    row = np.tile(np.repeat(np.arange(s), s), s)  # row index within the layer, in visit order
    col = np.tile(np.arange(s), s * s)
    y = np.where(z % 2 == 0, row, s - 1 - row)
    x = np.where((z * s + row) % 2 == 0, col, s - 1 - col)
    cells = np.stack([x, y, z], axis=1)
    n_total = s**3
    # heading: the direction of the next move in the plane; vertical moves keep the last heading
    step = np.diff(cells, axis=0)
    planar = np.any(step[:, :2] != 0, axis=1)
    yaw_of_step = np.arctan2(step[:, 1], step[:, 0]).astype(float)
    last_planar = np.maximum.accumulate(np.where(planar, np.arange(n_total - 1), -1))
    yaw = np.append(yaw_of_step[np.maximum(last_planar, 0)], yaw_of_step[np.maximum(last_planar[-1], 0)])
    R = se3.euler_to_rotmat(np.stack([np.zeros(n_total), np.zeros(n_total), yaw], axis=1))
    t = cells.astype(float) * spacing
    visit = np.empty((s, s, s), dtype=np.int64)
    visit[x, y, z] = np.arange(n_total)
    pairs = [np.stack([visit[:-1].ravel(), visit[1:].ravel()]),
             np.stack([visit[:, :-1].ravel(), visit[:, 1:].ravel()]),
             np.stack([visit[:, :, :-1].ravel(), visit[:, :, 1:].ravel()])]
    a, b = np.concatenate(pairs, axis=1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    closure = hi != lo + 1
    odo_i, odo_j = _odometry_edges(n_total)
    order = np.lexsort((lo[closure], hi[closure]))
    return R, t, np.concatenate([odo_i, lo[closure][order]]), np.concatenate([odo_j, hi[closure][order]])


def sim_manhattan(num_poses: int = 3500, world_size: float = 25.0, p_straight: float = 0.7,
                  p_left: float = 0.15, min_gap: int = 10, max_closures_per_pose: int = 1,
                  seed: int = 0) -> Topology:
    """g2o's 3D simulator walk (``test_simulator3d``) on a planar Manhattan lattice, with loop closures.

    Every step either moves 1 m straight ahead (probability ``p_straight``) or turns on the spot
    by +90 degrees (``p_left``) or -90 degrees (the rest). Past a border of the
    ``world_size`` square the robot turns towards the inside instead (on the spot, then straight
    on). Loop closures: each pose ``j`` is joined to up to ``max_closures_per_pose`` earlier poses
    ``i <= j - min_gap`` at the same place (drawn without replacement among them), like a place
    recogniser. The walk and the draws come from ``default_rng(seed)``.
    """
    rng = np.random.default_rng(seed)
    draws = rng.random(num_poses)
    half = 0.5 * world_size
    directions = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    cells = np.zeros((num_poses, 2), dtype=np.int64)
    heading = np.zeros(num_poses, dtype=np.int64)
    x, y, h = 0, 0, 0
    # the walk is sequential by nature (each move depends on where the robot is): one step a pose
    for k in range(1, num_poses):
        inward = 0 if x < -half else 2 if x > half else 1 if y < -half else 3 if y > half else None
        if inward is not None:
            if h == inward:
                x, y = x + directions[h, 0], y + directions[h, 1]
            h = inward
        elif draws[k] < p_straight:
            x, y = x + directions[h, 0], y + directions[h, 1]
        else:
            h = (h + 1) % 4 if draws[k] < p_straight + p_left else (h - 1) % 4
        cells[k], heading[k] = (x, y), h
    R = se3.euler_to_rotmat(np.stack([np.zeros(num_poses), np.zeros(num_poses), heading * (0.5 * np.pi)], axis=1))
    t = np.concatenate([cells.astype(float), np.zeros((num_poses, 1))], axis=1)

    # candidates: all pairs at the same cell, far enough apart in time
    place = (cells[:, 0] - cells[:, 0].min()) * (cells[:, 1].max() - cells[:, 1].min() + 1) + cells[:, 1]
    by_place = np.argsort(place, kind="stable")
    sorted_place = place[by_place]
    starts = np.searchsorted(sorted_place, sorted_place, side="left")
    rank = np.arange(num_poses) - starts  # visits of the same place before this one (in time order)
    max_rank = int(rank.max()) if num_poses else 0
    cand_i, cand_j = [], []
    for back in range(1, max_rank + 1):  # one vectorised pass per "back-th previous visit"
        later = np.flatnonzero(rank >= back)
        cand_i.append(by_place[later - back])
        cand_j.append(by_place[later])
    ci = np.concatenate(cand_i) if cand_i else np.zeros(0, dtype=np.int64)
    cj = np.concatenate(cand_j) if cand_j else np.zeros(0, dtype=np.int64)
    ok = cj - ci >= min_gap
    ci, cj = ci[ok], cj[ok]
    # keep up to max_closures_per_pose per pose j, chosen at random: sort by (j, random key)
    keys = rng.random(ci.size)
    order = np.lexsort((keys, cj))
    ci, cj = ci[order], cj[order]
    first_of_j = np.searchsorted(cj, cj, side="left")
    keep = np.arange(cj.size) - first_of_j < max_closures_per_pose
    ci, cj = ci[keep], cj[keep]
    order = np.lexsort((ci, cj))
    odo_i, odo_j = _odometry_edges(num_poses)
    return R, t, np.concatenate([odo_i, ci[order]]), np.concatenate([odo_j, cj[order]])


# --------------------------------------------------------------------------- real benchmarks
def datasets_dir() -> Path:
    """``$PGO_DATASETS``: where the public g2o benchmarks are (never copied into the repo)."""
    value = os.environ.get("PGO_DATASETS")
    if not value:
        raise PgoError("PGO_DATASETS is not set: point it at the directory with parking-garage.g2o, "
                       "sphere2500.g2o, torus3D.g2o (or pass --datasets-dir)")
    return Path(value)


def standard_optimum(graph: PoseGraph, iterations: int = 100) -> tuple[np.ndarray, np.ndarray, dict]:
    """The lower-chi2 result of standard GN from the graph's poses and from its chordal initialisation.

    Returns ``(R, t, info)`` with ``info`` recording both chi2 and which start won.
    """
    options = SolverOptions(error="standard", algorithm="gn", max_iterations=iterations,
                            relative_chi2_tolerance=1e-12, step_tolerance=1e-12)
    from_file = Optimizer(options).optimize(graph)
    R0, t0 = chordal_initialization(graph)
    from_chordal = Optimizer(options).optimize(graph, R0, t0)
    candidates = {"file": from_file, "chordal-initialisation": from_chordal}
    finite = {k: r for k, r in candidates.items() if r.status != "fatal" and np.isfinite(r.final_chi2)}
    if not finite:
        raise PgoError("standard optimum: both starts failed")
    best = min(finite, key=lambda k: finite[k].final_chi2)
    info = {"start": best, "chi2_from_file": from_file.final_chi2,
            "chi2_from_chordal_initialisation": from_chordal.final_chi2, "iterations": iterations}
    return finite[best].rotations, finite[best].translations, info


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def real_benchmark(path: Path, cache_dir: Path | None) -> tuple[Topology, dict]:
    """Topology of a g2o file and its standard optimum as ground truth (cached as ``.npz``)."""
    graph = read_g2o(path)
    digest = _file_digest(path)
    cache = None if cache_dir is None else Path(cache_dir) / f"{path.stem}-{digest}.npz"
    if cache is not None and cache.exists():
        stored = np.load(cache)
        R, t = stored["R"], stored["t"]
        info = json.loads(str(stored["info"]))
    else:
        R, t, info = standard_optimum(graph)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            partial = cache.with_name(f".{cache.name}.{os.getpid()}.npz")
            np.savez(partial, R=R, t=t, info=json.dumps(info))
            os.replace(partial, cache)  # atomic: concurrent workers never read half a file
    info = {**info, "file": path.name, "sha256_16": digest}
    return (R, t, graph.edge_i.copy(), graph.edge_j.copy()), info


def gtsam_data_file(name: str) -> Path:
    """A file of the ``gtsam`` wheel's ``Data`` directory (located without importing gtsam)."""
    spec = importlib.util.find_spec("gtsam")
    if spec is None or not spec.submodule_search_locations:
        raise PgoError("the gtsam wheel is not installed: its Data/sphere2500_groundtruth.txt is needed")
    return Path(next(iter(spec.submodule_search_locations))) / "Data" / name


def gtsam_sphere_ground_truth(path: Path) -> tuple[Topology, dict]:
    """Ground truth of an ``EDGE3``-only file: vertices composed along the odometry chain from ``X_0 = I``.

    ``VERTEX3 id 0 0 0 0 0 0`` lines are added for every id the edges name, so the file parses
    with the project's reader; then :func:`odometry_initialization` composes ``X_{k+1} = X_k Z``.
    ``info["max_loop_residual"]`` is the largest standard-error component over all edges at
    those poses: the loop closures' disagreement with the composed chain.
    """
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    ids = sorted({int(field) for line in lines if line.startswith("EDGE3") for field in line.split()[1:3]})
    graph = parse_g2o_lines([f"VERTEX3 {i} 0 0 0 0 0 0" for i in ids] + lines, str(path))
    fixed = np.zeros(graph.num_vertices, dtype=bool)
    fixed[0] = True
    graph = PoseGraph.from_arrays(graph.ids, graph.rotations, graph.translations, fixed, graph.ids[graph.edge_i],
                                  graph.ids[graph.edge_j], graph.measurement_rotations,
                                  graph.measurement_translations, graph.information, graph.edge_kinds)
    R, t = odometry_initialization(graph)
    from pgo_chordal.core import standard_error

    residual = standard_error.residuals(R[graph.edge_i], t[graph.edge_i], R[graph.edge_j], t[graph.edge_j],
                                        graph.measurement_rotations, graph.measurement_translations)
    info = {"file": Path(path).name, "vertices": "composed odometry chain from X_0 = I",
            "max_loop_residual": float(np.max(np.abs(residual)))}
    return (R, t, graph.edge_i.copy(), graph.edge_j.copy()), info


# --------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class DatasetSpec:
    """How to make one dataset: ``kind`` is a generator name, ``"g2o"`` or ``"gtsam"``; ``parameters`` its arguments."""

    kind: str
    parameters: dict
    description: str


_GENERATORS: dict[str, Callable[..., Topology]] = {
    "sphere": sphere, "torus": torus, "grid_3d": grid_3d, "sim_manhattan": sim_manhattan,
}

DATASETS: dict[str, DatasetSpec] = {
    "gar": DatasetSpec("g2o", {"file": "parking-garage.g2o"}, "parking-garage (real), ground truth = standard optimum"),
    "grid": DatasetSpec("grid_3d", {"size": 10}, "generated 3D grid 10^3, all lattice neighbours"),
    "s-man": DatasetSpec("sim_manhattan", {"num_poses": 3500, "seed": 3}, "generated sim-manhattan, 3500 poses"),
    "sph-b": DatasetSpec("sphere", {}, "generated sphere (g2o create_sphere defaults)"),
    "tor-b": DatasetSpec("torus", {}, "generated torus, 50 laps x 100 poses"),
    "sph-a": DatasetSpec("g2o", {"file": "sphere2500.g2o"}, "sphere2500 (real), ground truth = standard optimum"),
    "tor-a": DatasetSpec("g2o", {"file": "torus3D.g2o"}, "torus3D (real), ground truth = standard optimum"),
    "sph-gt": DatasetSpec("gtsam", {"file": "sphere2500_groundtruth.txt"},
                          "gtsam sphere2500 ground truth (noise-free edges, composed vertices)"),
    "tiny-sphere": DatasetSpec("sphere", {"nodes_per_level": 8, "laps": 5, "radius": 10.0}, "tiny generated sphere"),
    "tiny-torus": DatasetSpec("torus", {"laps": 6, "nodes_per_lap": 10, "major_radius": 3.0, "minor_radius": 1.5},
                              "tiny generated torus"),
    "tiny-grid": DatasetSpec("grid_3d", {"size": 3}, "tiny generated 3D grid"),
    "tiny-s-man": DatasetSpec("sim_manhattan", {"num_poses": 120, "world_size": 5.0, "seed": 3},
                              "tiny generated sim-manhattan"),
}
"""Dataset name -> how to make it. The first seven are Table II's rows, in the paper's order."""

TABLE_II_DATASETS = ("gar", "grid", "s-man", "sph-b", "tor-b", "sph-a", "tor-a")


def dataset_fingerprint(name: str) -> dict:
    """What a dataset's contents depend on (for cache keys): kind and parameters."""
    spec = _spec(name)
    return {"name": name, "kind": spec.kind, "parameters": spec.parameters}


def _spec(name: str) -> DatasetSpec:
    try:
        return DATASETS[name]
    except KeyError:
        raise PgoError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}") from None


@functools.lru_cache(maxsize=8)
def load(name: str, data_dir: str | None = None, cache_dir: str | None = None) -> GroundTruth:
    """The dataset ``name`` (memoised per process).

    ``data_dir`` is where the real benchmarks are (default ``$PGO_DATASETS``); ``cache_dir``
    keeps the real benchmarks' computed ground truth between processes (``None``: no cache).
    """
    spec = _spec(name)
    if spec.kind in _GENERATORS:
        topology, provenance = _GENERATORS[spec.kind](**spec.parameters), {"generator": spec.kind}
    elif spec.kind == "g2o":
        root = Path(data_dir) if data_dir else datasets_dir()
        topology, provenance = real_benchmark(root / spec.parameters["file"],
                                              Path(cache_dir) if cache_dir else None)
    elif spec.kind == "gtsam":
        topology, provenance = gtsam_sphere_ground_truth(gtsam_data_file(spec.parameters["file"]))
    else:  # pragma: no cover - the registry is code
        raise PgoError(f"dataset {name!r}: unknown kind {spec.kind!r}")
    R, t, ei, ej = topology
    provenance = {**provenance, **spec.parameters}
    return GroundTruth(name, spec.description, np.ascontiguousarray(R, dtype=float),
                       np.ascontiguousarray(t, dtype=float), np.asarray(ei, dtype=np.int64),
                       np.asarray(ej, dtype=np.int64), provenance)


# --------------------------------------------------------------------------- noise realisations
def realisation_seed(dataset: str, noise: str, realisation: int) -> int:
    """A 63-bit seed from ``(dataset, noise, realisation)``: the same everywhere (not Python's ``hash``)."""
    digest = hashlib.sha256(f"pgo-chordal/{dataset}/{noise}/{realisation}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def noisy_graph(ground_truth: GroundTruth, config: NoiseConfig, seed: int) -> PoseGraph:
    """A :class:`PoseGraph` with every measurement re-drawn from the ground truth with ``config``.

    ``Z_ij = (X_i^-1 X_j) (exp(dw), dt)`` with ``(dt, dw)`` from ``default_rng(seed)``
    (:func:`pgo_chordal.core.noise.perturb_measurements`), information ``information_6d_for(config)``
    on every edge. Vertex poses are the ground truth; vertex 0 is fixed (the gauge). Edge kinds:
    odometry for ``j == i + 1``, else loop closure.
    """
    gt = ground_truth
    ei, ej = gt.edge_i, gt.edge_j
    ZR, Zt = se3.relative(gt.rotations[ei], gt.translations[ei], gt.rotations[ej], gt.translations[ej])
    ZR, Zt = perturb_measurements(ZR, Zt, config, np.random.default_rng(seed))
    information = np.broadcast_to(information_6d_for(config), (gt.num_edges, 6, 6))
    fixed = np.zeros(gt.num_vertices, dtype=bool)
    fixed[0] = True
    kinds = np.where(ej == ei + 1, EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE)
    ids = np.arange(gt.num_vertices)
    return PoseGraph.from_arrays(ids, gt.rotations, gt.translations, fixed, ei, ej, ZR, Zt, information, kinds)
