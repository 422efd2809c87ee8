"""Simulator: a robot driving through a multi-storey parking garage, with drifting odometry and loop closures.

World. A garage of ``num_levels`` floors ``level_height`` apart, footprint
``length x width`` (x east, y north, z up). On every floor the robot drives one-way,
counter-clockwise, around the perimeter lane. Two interior lanes cross the floor from
the west wall to the east wall: the *up* lane at ``y = up_lane_y`` (driven east, its
middle part a ramp rising one floor) and the *down* lane at ``y = down_lane_y`` (driven
west, descending one floor). A route is a sequence of moves, each from the north-west
corner of the current floor back to the north-west corner (heading south there):

* ``"lap"``  one perimeter lap on the current floor;
* ``"up"``   south along the west wall, east up the ramp, north along the east wall of
  the floor above, west along its north wall;
* ``"down"`` along the west and south walls, north up the east wall, west down the ramp,
  then a full lap of the floor below.

The waypoint polyline is smoothed with a Gaussian kernel along its length (corners become
~``smoothing`` metre radius curves, ramp ends ease in and out), then driven at a speed
limited by ``max_speed``, the lateral acceleration ``max_lateral_acceleration`` in turns
and ``max_acceleration`` (start and stop at rest). The body frame is x forward, y left,
z up; x follows the path tangent (yaw, pitch on ramps), the body rolls outward in turns
(``roll_per_lateral_acceleration``). Ground truth is expressed so that the robot starts
at the identity pose; the odometry frame coincides with it at the start.

Odometry. Samples at ``rate_hz``; the increment of step ``n`` is ``U_n = X_{n-1}^-1 X_n``
and the odometry integrates noisy increments ``U_n E_n`` with ``E_n = (exp(dw), dt)``,
``(dt, dw) ~ N(0, C_step)`` (rotation vector ``dw``, composed on the right: the noise is
expressed in the step's own frame -- the convention of :func:`pgo_chordal.core.noise.perturb_measurements`).
``C_step`` is per *step*, whatever the distance driven in it.

Noise presets (:func:`sim_noise`): ``"default"`` is a lidar-odometry-like model (per step
6 mm / 3 mm and 0.03 / 0.09 degrees; about 1.6 cm and 0.23 degrees of yaw of drift per metre
at the default speed and rate, a few metres of drift over the default route); loop
closures 5 cm and 0.3 degrees. A Table I
name (``"1A"`` ... ``"3B"``, :data:`pgo_chordal.core.noise.TABLE_I`) gives the paper's
covariance to every loop closure and to every *keyframe-to-keyframe* odometry edge: the
table's covariances are per edge of graphs with about one metre between poses, so the
per-step covariance is the table's times ``step_length / keyframe_spacing`` (nominal step
length ``max_speed / rate_hz``), and the sum of the steps of one keyframe interval has the
table's covariance to first order.

Keyframes and loop closures. Keyframes are the first sample and then every sample that
is at least ``keyframe_spacing`` metres of travelled (true) distance past the previous
keyframe. Loop closures connect keyframes:
a keyframe ``j`` closes on the nearest earlier keyframe ``i`` with ground-truth distance
below ``loop_radius``, at least ``loop_min_time_gap_s`` earlier, with a relative rotation
below ``loop_max_angle`` (place recognition needs a similar view); a detected candidate is
kept with probability ``loop_detection_probability`` and when at least
``loop_min_interval_s`` passed since the last kept closure. The measurement is the true
``X_i^-1 X_j`` perturbed on the right as above with ``C_loop``. A loop closure is
published ``loop_latency_s`` after ``t_j`` (place recognition takes time).

Covariances are reported in the *standard* parametrisation ``(x, y, z, q_x, q_y, q_z)``
(``q_v ~ dw / 2``, so the rotation block is a quarter of the rotation vector's), which is
what :class:`~pgo_chordal.core.graph.PoseGraph`'s information and the ROS message adapters use.

Wrong loop closures (``wrong_loop_closure_fraction`` ``f > 0``, default 0): a front-end's
false positives. ``round(f L / (1 - f))`` of them are appended to the ``L`` correct ones, so
they are the share ``f`` of all loop closures: each joins a random keyframe ``j`` to a random
keyframe ``i`` at least ``loop_min_time_gap_s`` earlier, and measures the true ``X_i^-1 X_j``
composed on the right with a large error (translation of uniform norm in
``[wrong_loop_closure_min_error_m, wrong_loop_closure_max_error_m]`` in a uniform direction,
rotation about a uniform axis by an angle uniform in
``[wrong_loop_closure_min_angle_rad, wrong_loop_closure_max_angle_rad]``), with the normal loop
covariance ``C_loop`` (it claims to be as precise as a correct one), published
``loop_latency_s`` after ``t_j``. ``LoopClosures.wrong`` flags them.

Determinism: everything comes from ``numpy.random.default_rng(seed)``, drawn in a fixed
order (odometry step noise, then detection draws, then loop-closure noise, then, only when
``f > 0``, the wrong loop closures: a run with ``f = 0`` is the same as before the option).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.ndimage import gaussian_filter1d

from pgo_chordal.core import se3
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph

__all__ = [
    "DEFAULT_START_STAMP_NS",
    "LoopClosures",
    "SimConfig",
    "SimNoise",
    "SimulatedGraph",
    "SimulatedRun",
    "STANDARD_FROM_ROTATION_VECTOR",
    "TINY_CONFIG",
    "cumulative_odom_covariance",
    "graph_from_run",
    "route_waypoints",
    "sim_noise",
    "simulate",
    "simulate_graph",
    "to_standard_covariance",
]

DEFAULT_START_STAMP_NS = 1_700_000_000 * 1_000_000_000
"""The first sample's stamp: a fixed epoch, so runs never depend on the wall clock."""

STANDARD_FROM_ROTATION_VECTOR = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
"""Diagonal of ``d(t, q_v) / d(t, dw)`` at zero: ``q_v ~ dw / 2``."""

_EIGHT_POINTS = 96  # polyline vertices of one figure-eight lap (smoothed afterwards)
_PATH_STEP = 0.05  # metres between points of the densified / resampled path


def cumulative_odom_covariance(frame_R: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """``C_0 = 0``, ``C_k = sum_{m <= k} B_m C_m B_m^T`` with ``B_m = blockdiag(R_m, R_m)``: (K+1, 6, 6).

    ``covariances (K,6,6)`` are increment covariances along the axes of the frames whose
    rotations in the odom frame are ``frame_R (K,3,3)``; the result is along the odom
    axes (the convention the back-end reads from ``nav_msgs/Odometry``). Works for the
    rotation-vector and the standard parametrisation alike (both rotate as vectors).
    """
    B = np.zeros(frame_R.shape[:-2] + (6, 6))
    B[..., :3, :3] = frame_R
    B[..., 3:, 3:] = frame_R
    rotated = B @ covariances @ np.swapaxes(B, -1, -2)
    return np.concatenate([np.zeros((1, 6, 6)), np.cumsum(rotated, axis=0)])


def to_standard_covariance(cov_rotation_vector: np.ndarray) -> np.ndarray:
    """``(dt, dw)`` covariance(s) -> standard ``(dt, dq_v)``: ``J C J`` with ``J = diag(1,1,1,1/2,1/2,1/2)``."""
    c = np.asarray(cov_rotation_vector, dtype=float)
    return c * STANDARD_FROM_ROTATION_VECTOR[:, None] * STANDARD_FROM_ROTATION_VECTOR[None, :]


# --------------------------------------------------------------------------- noise
@dataclass(frozen=True, eq=False)  # array fields: compared and hashed by identity
class SimNoise:
    """Noise of the odometry steps and of the loop closures, as 6x6 ``(dt, dw)`` covariances.

    ``dw`` is the rotation vector of the right-composed error ``E = (exp(dw), dt)``.
    """

    name: str
    step_covariance: np.ndarray
    loop_covariance: np.ndarray

    @classmethod
    def from_sigmas(cls, name: str, step_sigma_t, step_sigma_R, loop_sigma_t, loop_sigma_R) -> SimNoise:
        """Independent per-axis standard deviations (metres, radians) of steps and loop closures."""

        def diag(st, sr):
            s = np.concatenate([np.broadcast_to(np.asarray(st, float), (3,)),
                                np.broadcast_to(np.asarray(sr, float), (3,))])
            return np.diag(s * s)

        return cls(name, diag(step_sigma_t, step_sigma_R), diag(loop_sigma_t, loop_sigma_R))

    @property
    def step_covariance_standard(self) -> np.ndarray:
        return to_standard_covariance(self.step_covariance)

    @property
    def loop_covariance_standard(self) -> np.ndarray:
        return to_standard_covariance(self.loop_covariance)


DEFAULT_NOISE = SimNoise.from_sigmas("default", step_sigma_t=(0.006, 0.006, 0.003),
                                     step_sigma_R=(0.0005, 0.0005, 0.0015),
                                     loop_sigma_t=(0.05, 0.05, 0.05), loop_sigma_R=(0.005, 0.005, 0.005))


def sim_noise(name: str = "default", *, step_length: float = 0.15, keyframe_spacing: float = 1.0) -> SimNoise:
    """The noise preset ``"default"`` or the paper's Table I configuration ``name`` (module docstring).

    For Table I the loop closures get the table's covariance and each odometry step
    ``step_length / keyframe_spacing`` of it (so a keyframe interval sums to the table's).
    """
    if name == "default":
        return DEFAULT_NOISE
    from pgo_chordal.core.noise import TABLE_I, noise_covariance_rotation_vector

    if name not in TABLE_I:
        raise ValueError(f"unknown noise preset {name!r}: 'default' or one of {sorted(TABLE_I)}")
    if not (step_length > 0 and keyframe_spacing > 0):
        raise ValueError("step_length and keyframe_spacing must be positive")
    edge = noise_covariance_rotation_vector(TABLE_I[name])
    return SimNoise(name, edge * (step_length / keyframe_spacing), edge.copy())


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class SimConfig:
    """Everything a run depends on except the seed (module docstring explains each part)."""

    # garage
    length: float = 30.0
    width: float = 18.0
    level_height: float = 3.0
    num_levels: int = 3
    up_lane_y: float = 7.0
    down_lane_y: float = 11.0
    ramp_margin: float = 5.0  # flat lane length at both ends of a ramp
    route: tuple[str, ...] = ("lap", "up", "lap", "up", "lap", "down", "down")
    smoothing: float = 2.5  # Gaussian sigma (m) along the path
    # driving
    max_speed: float = 3.0
    max_lateral_acceleration: float = 1.5
    max_acceleration: float = 1.0
    roll_per_lateral_acceleration: float = 0.015  # rad per m/s^2
    rate_hz: float = 20.0
    start_stamp_ns: int = DEFAULT_START_STAMP_NS
    # noise, keyframes, loop closures
    noise: SimNoise = field(default_factory=lambda: DEFAULT_NOISE)
    keyframe_spacing: float = 1.0
    loop_radius: float = 2.0
    loop_min_time_gap_s: float = 30.0
    loop_max_angle: float = np.pi / 3
    loop_detection_probability: float = 0.8
    loop_min_interval_s: float = 3.0
    loop_latency_s: float = 0.2
    wrong_loop_closure_fraction: float = 0.0
    """Share of *all* published loop closures that are wrong (false positives), module docstring."""
    wrong_loop_closure_min_error_m: float = 3.0
    wrong_loop_closure_max_error_m: float = 10.0
    wrong_loop_closure_min_angle_rad: float = 0.35
    wrong_loop_closure_max_angle_rad: float = 1.5

    @property
    def nominal_step_length(self) -> float:
        """Distance of one odometry step at full speed (m)."""
        return self.max_speed / self.rate_hz

    def with_noise(self, name: str) -> SimConfig:
        """This configuration with the noise preset ``name`` (:func:`sim_noise`, scaled to this rate/speed)."""
        return replace(self, noise=sim_noise(name, step_length=self.nominal_step_length,
                                             keyframe_spacing=self.keyframe_spacing))


FIGURE_EIGHT_CONFIG = SimConfig(route=("eight", "eight", "eight"), num_levels=1, loop_min_time_gap_s=15.0,
                                loop_min_interval_s=1.0, loop_detection_probability=0.9)
"""Three laps of a figure-eight on one floor (about 300 m, a loop closure a second on the revisits): the
drive of the fault-injection scenarios, another shape than the sample bags' garage."""

TINY_CONFIG = SimConfig(length=20.0, width=12.0, up_lane_y=4.0, down_lane_y=8.0, ramp_margin=4.0,
                        route=("lap", "up", "lap"), num_levels=2, loop_min_time_gap_s=15.0, loop_min_interval_s=1.5)
"""A small garage, two floors, about 200 m: for fast tests."""


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class LoopClosures:
    """``L`` loop closures ``Z_ij = X_i^-1 X_j`` (noisy) between samples ``index_i < index_j``."""

    index_i: np.ndarray  # (L,) sample indices
    index_j: np.ndarray
    stamp_i_ns: np.ndarray  # (L,) int64
    stamp_j_ns: np.ndarray
    R: np.ndarray  # (L, 3, 3)
    t: np.ndarray  # (L, 3)
    covariance_standard: np.ndarray  # (L, 6, 6)
    publish_stamp_ns: np.ndarray  # (L,) when a front-end would publish it (t_j + latency)
    wrong: np.ndarray | None = None  # (L,) bool: a false positive (None: none is)

    def __len__(self) -> int:
        return int(self.index_i.shape[0])


@dataclass(frozen=True)
class SimulatedRun:
    """One simulated drive: ground truth, odometry, keyframes and loop closures.

    Poses are ``(R, t)`` of the body in the world (ground truth) or odometry frame, both
    the identity at the first sample. ``odom_step_covariance`` is the 6x6 standard-
    parametrisation covariance of one odometry increment (in the step's own frame).
    ``odom_pose_covariance`` (K,6,6) is the covariance published with the cumulative odometry
    pose: the sum of the increments' covariances so far, each rotated onto the *odom*
    frame's axes (:func:`cumulative_odom_covariance`). Between samples ``i < j``,
    ``B (C_j - C_i) B^T`` with ``B = blockdiag(R_i^T, R_i^T)`` is then the random-walk
    covariance of the motion ``i -> j`` in the frame of ``i`` (first order, without the
    lever-arm coupling of rotation into position that :func:`graph_from_run` includes).
    """

    config: SimConfig
    seed: int
    stamps_ns: np.ndarray  # (K,) int64
    distance: np.ndarray  # (K,) true travelled distance (m)
    gt_R: np.ndarray
    gt_t: np.ndarray
    odom_R: np.ndarray
    odom_t: np.ndarray
    odom_step_covariance: np.ndarray  # (6, 6) standard
    keyframe_indices: np.ndarray  # (N,) sample indices
    loop_closures: LoopClosures

    @property
    def num_samples(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def odom_pose_covariance(self) -> np.ndarray:
        steps = np.broadcast_to(self.odom_step_covariance, (self.num_samples - 1, 6, 6))
        # each step along the axes of its start pose, the frame the back-end expresses an edge in
        return cumulative_odom_covariance(self.odom_R[:-1], steps)


@dataclass(frozen=True)
class SimulatedGraph:
    """A keyframe pose graph of a run, initialised with odometry, and its ground truth."""

    graph: PoseGraph
    gt_R: np.ndarray  # (N, 3, 3), in vertex order
    gt_t: np.ndarray
    stamps_ns: np.ndarray  # (N,)
    sample_indices: np.ndarray  # (N,) into the run's samples
    run: SimulatedRun


# --------------------------------------------------------------------------- the world
def route_waypoints(config: SimConfig) -> np.ndarray:
    """The route's waypoint polyline ``(P, 3)`` in garage coordinates, before smoothing."""
    L, W, h = config.length, config.width, config.level_height
    yu, yd, a = config.up_lane_y, config.down_lane_y, config.ramp_margin
    if not (0 < yu < yd < W and 0 < 2 * a < L):
        raise ValueError("garage lanes must satisfy 0 < up_lane_y < down_lane_y < width and 2*ramp_margin < length")
    level = 0
    points: list[tuple[float, float, float]] = [(0.0, W, 0.0)]
    for move in config.route:
        z = level * h
        if move == "lap":
            points += [(0, 0, z), (L, 0, z), (L, W, z), (0, W, z)]
        elif move == "up":
            if level + 1 >= config.num_levels:
                raise ValueError(f"route goes up from the top floor ({config.num_levels} floors)")
            z1 = z + h
            points += [(0, yu, z), (a, yu, z), (L - a, yu, z1), (L, yu, z1), (L, W, z1), (0, W, z1)]
            level += 1
        elif move == "down":
            if level == 0:
                raise ValueError("route goes down from the ground floor")
            z0 = z - h
            points += [(0, 0, z), (L, 0, z), (L, yd, z), (L - a, yd, z), (a, yd, z0), (0, yd, z0),
                       (0, 0, z0), (L, 0, z0), (L, W, z0), (0, W, z0)]
            level -= 1
        elif move == "eight":
            # a figure-eight over the floor, through its centre twice, climbing half a storey on each
            # lobe and back: the revisits of a lap come from the same heading, the centre crossing not
            theta = np.linspace(0.0, 2.0 * np.pi, _EIGHT_POINTS, endpoint=False)
            points += list(zip(0.5 * L * (1.0 + np.sin(theta)), 0.5 * W * (1.0 + np.sin(2.0 * theta)),
                               z + 0.25 * h * (1.0 - np.cos(2.0 * theta)), strict=True))
        else:
            raise ValueError(f"unknown route move {move!r} (lap, up, down, eight)")
    return np.asarray(points, dtype=float)


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` metres along a polyline (its vertices included)."""
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    keep = lengths > 0
    seg, lengths, starts = seg[keep], lengths[keep], points[:-1][keep]
    counts = np.maximum(np.ceil(lengths / step).astype(int), 1)
    owner = np.repeat(np.arange(seg.shape[0]), counts)
    fraction = (np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)) / counts[owner]
    dense = starts[owner] + fraction[:, None] * seg[owner]
    return np.vstack([dense, points[-1:]])


def _smooth_path(config: SimConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arc length ``s``, position, unit tangent and signed horizontal curvature of the smoothed route."""
    dense = _densify(route_waypoints(config), _PATH_STEP)
    smooth = gaussian_filter1d(dense, sigma=config.smoothing / _PATH_STEP, axis=0, mode="nearest")
    s_raw = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(smooth, axis=0), axis=1))])
    s = np.arange(0.0, s_raw[-1], _PATH_STEP)
    position = np.stack([np.interp(s, s_raw, smooth[:, k]) for k in range(3)], axis=1)
    tangent = np.gradient(position, s, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    curvature = np.gradient(heading, s)
    return s, position, tangent, curvature


def _speed_profile(s: np.ndarray, curvature: np.ndarray, config: SimConfig) -> np.ndarray:
    """Fastest speed along ``s`` within the speed, lateral and longitudinal limits, at rest at both ends.

    With ``w = v^2`` and ``c = 2 a ds`` the forward limit ``w[k] = min(lim[k], w[k-1] + c)``
    from ``w[0] = 0`` is ``min_j (lim[j] + (k - j) c)``: a cumulative minimum (and the
    same backwards).
    """
    lim = np.minimum(config.max_speed ** 2, config.max_lateral_acceleration / np.maximum(np.abs(curvature), 1e-9))
    lim[0] = lim[-1] = 0.0
    c = 2.0 * config.max_acceleration * np.diff(s).mean()
    k = np.arange(s.shape[0])
    forward = np.minimum.accumulate(lim - k * c) + k * c
    backward = (np.minimum.accumulate((forward - k[::-1] * c)[::-1]) + k * c)[::-1]
    return np.sqrt(np.maximum(np.minimum(forward, backward), 0.0))


def _ground_truth(config: SimConfig):
    """Sample stamps, travelled distance and ground-truth poses (starting at the identity)."""
    s, position, tangent, curvature = _smooth_path(config)
    speed = _speed_profile(s, curvature, config)
    # v^2 is linear within a path cell, i.e. constant acceleration: exact cell times and s(t) quadratic
    ds = np.diff(s)
    time = np.concatenate([[0.0], np.cumsum(2.0 * ds / (speed[1:] + speed[:-1]))])
    acceleration = (speed[1:] ** 2 - speed[:-1] ** 2) / (2.0 * ds)
    count = int(np.floor(time[-1] * config.rate_hz)) + 1
    sample_time = np.arange(count) / config.rate_hz
    cell = np.clip(np.searchsorted(time, sample_time, side="right") - 1, 0, ds.size - 1)
    tau = sample_time - time[cell]
    sample_s = np.minimum(s[cell] + speed[cell] * tau + 0.5 * acceleration[cell] * tau * tau, s[-1])
    p = np.stack([np.interp(sample_s, s, position[:, k]) for k in range(3)], axis=1)
    tan = np.stack([np.interp(sample_s, s, tangent[:, k]) for k in range(3)], axis=1)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    v = np.interp(sample_s, s, speed)
    kappa = np.interp(sample_s, s, curvature)
    rpy = np.stack([config.roll_per_lateral_acceleration * v * v * kappa,
                    -np.arcsin(np.clip(tan[:, 2], -1.0, 1.0)),
                    np.arctan2(tan[:, 1], tan[:, 0])], axis=1)
    R = se3.euler_to_rotmat(rpy)
    R0, t0 = se3.inverse(R[0], p[0])
    gt_R, gt_t = se3.compose(R0, t0, R, p)
    stamps = config.start_stamp_ns + np.round(sample_time * 1e9).astype(np.int64)
    return stamps, sample_s, gt_R, gt_t


def _noise_factor(cov: np.ndarray) -> np.ndarray:
    """``F`` with ``F F^T = cov``: Cholesky, or for a singular (e.g. noise-free axis) covariance the eigen-factor."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (cov + cov.T))
        return V * np.sqrt(np.clip(w, 0.0, None))


def _sample_right_noise(cov: np.ndarray, count: int, rng: np.random.Generator):
    """``count`` errors ``E = (exp(dw), dt)`` with ``(dt, dw) ~ N(0, cov)``."""
    factor = _noise_factor(np.asarray(cov, dtype=float))
    xi = rng.standard_normal((count, 6)) @ factor.T
    return se3.exp_so3(xi[:, 3:]), xi[:, :3]


def _integrate(R: np.ndarray, t: np.ndarray):
    """Cumulative products ``P_n = U_1 ... U_n`` of increments (``P_0`` = identity, ``U_0`` ignored)."""
    out_R = np.empty_like(R)
    out_t = np.empty_like(t)
    out_R[0], out_t[0] = np.eye(3), np.zeros(3)
    for n in range(1, R.shape[0]):  # sequential by nature; the simulator is not a hot path
        out_R[n] = out_R[n - 1] @ R[n]
        out_t[n] = out_R[n - 1] @ t[n] + out_t[n - 1]
    out_R[:] = se3.project_to_so3(out_R)  # remove the round-off of thousands of products
    return out_R, out_t


def _keyframes(distance: np.ndarray, spacing: float) -> np.ndarray:
    """Sample 0, then each first sample at least ``spacing`` beyond the previous keyframe."""
    keyframes = [0]
    while True:  # one step per keyframe (a few hundred), each a binary search
        nxt = int(np.searchsorted(distance, distance[keyframes[-1]] + spacing - 1e-9, side="left"))
        if nxt >= distance.shape[0]:
            return np.asarray(keyframes, dtype=np.int64)
        keyframes.append(nxt)


def _detect_loop_closures(config: SimConfig, stamps, gt_R, gt_t, keyframes, rng) -> LoopClosures:
    kf_t, kf_R, kf_stamp = gt_t[keyframes], gt_R[keyframes], stamps[keyframes]
    n = keyframes.shape[0]
    distance = np.linalg.norm(kf_t[:, None, :] - kf_t[None, :, :], axis=2)  # (j, i)
    cos_angle = 0.5 * (np.einsum("jab,iab->ji", kf_R, kf_R) - 1.0)
    gap_ok = (kf_stamp[:, None] - kf_stamp[None, :]) >= int(config.loop_min_time_gap_s * 1e9)
    candidate = gap_ok & (distance < config.loop_radius) & (cos_angle > np.cos(config.loop_max_angle))
    best = np.argmin(np.where(candidate, distance, np.inf), axis=1)
    has = candidate[np.arange(n), best]
    detect = rng.random(n) < config.loop_detection_probability
    min_interval = int(config.loop_min_interval_s * 1e9)
    accepted: list[int] = []
    last = None
    for j in np.flatnonzero(has & detect):  # the rate limit depends on what was kept before
        if last is None or kf_stamp[j] - last >= min_interval:
            accepted.append(int(j))
            last = kf_stamp[j]
    j = np.asarray(accepted, dtype=np.int64)
    i = best[j]
    index_i, index_j = keyframes[i], keyframes[j]
    Z_R, Z_t = se3.relative(gt_R[index_i], gt_t[index_i], gt_R[index_j], gt_t[index_j])
    E_R, E_t = _sample_right_noise(config.noise.loop_covariance, j.shape[0], rng)
    Z_R, Z_t = se3.compose(Z_R, Z_t, E_R, E_t)
    cov = np.broadcast_to(config.noise.loop_covariance_standard, (j.shape[0], 6, 6)).copy()
    latency = int(round(config.loop_latency_s * 1e9))
    loops = LoopClosures(index_i, index_j, stamps[index_i], stamps[index_j], Z_R, Z_t, cov,
                         stamps[index_j] + latency)
    if config.wrong_loop_closure_fraction > 0:
        loops = _with_wrong_loop_closures(config, loops, stamps, gt_R, gt_t, keyframes, rng)
    return loops


def _with_wrong_loop_closures(config: SimConfig, loops: LoopClosures, stamps, gt_R, gt_t, keyframes,
                              rng) -> LoopClosures:
    """``loops`` plus the false positives of the module docstring (the last entries, ``wrong`` set)."""
    f = config.wrong_loop_closure_fraction
    if not 0 <= f < 1:
        raise ValueError(f"wrong_loop_closure_fraction must be in [0, 1), got {f!r}")
    count = int(round(f * len(loops) / (1.0 - f)))
    kf_stamp = stamps[keyframes]
    gap = int(config.loop_min_time_gap_s * 1e9)
    # j among the keyframes with at least one keyframe the time gap earlier, i uniform among those
    first_j = int(np.searchsorted(kf_stamp, kf_stamp[0] + gap, side="left"))
    if first_j >= keyframes.shape[0]:
        raise ValueError("the drive is too short for wrong loop closures (no keyframe pair loop_min_time_gap_s apart)")
    j = rng.integers(first_j, keyframes.shape[0], size=count)
    last_i = np.searchsorted(kf_stamp, kf_stamp[j] - gap, side="right")  # i < last_i
    i = np.floor(rng.random(count) * last_i).astype(np.int64)
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    error_t = direction * rng.uniform(config.wrong_loop_closure_min_error_m, config.wrong_loop_closure_max_error_m,
                                      size=(count, 1))
    axis = rng.normal(size=(count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    error_R = se3.exp_so3(axis * rng.uniform(config.wrong_loop_closure_min_angle_rad,
                                              config.wrong_loop_closure_max_angle_rad, size=(count, 1)))
    index_i, index_j = keyframes[i], keyframes[j]
    Z_R, Z_t = se3.compose(*se3.relative(gt_R[index_i], gt_t[index_i], gt_R[index_j], gt_t[index_j]),
                           error_R, error_t)
    cov = np.broadcast_to(config.noise.loop_covariance_standard, (count, 6, 6))
    latency = int(round(config.loop_latency_s * 1e9))
    return LoopClosures(
        np.concatenate([loops.index_i, index_i]), np.concatenate([loops.index_j, index_j]),
        np.concatenate([loops.stamp_i_ns, stamps[index_i]]), np.concatenate([loops.stamp_j_ns, stamps[index_j]]),
        np.concatenate([loops.R, Z_R]), np.concatenate([loops.t, Z_t]),
        np.concatenate([loops.covariance_standard, cov]),
        np.concatenate([loops.publish_stamp_ns, stamps[index_j] + latency]),
        np.concatenate([np.zeros(len(loops), dtype=bool), np.ones(count, dtype=bool)]))


def simulate(config: SimConfig | None = None, seed: int = 0) -> SimulatedRun:
    """Drive the route of ``config`` once; deterministic in ``(config, seed)``."""
    config = SimConfig() if config is None else config
    rng = np.random.default_rng(seed)
    stamps, distance, gt_R, gt_t = _ground_truth(config)
    U_R, U_t = se3.relative(gt_R[:-1], gt_t[:-1], gt_R[1:], gt_t[1:])
    E_R, E_t = _sample_right_noise(config.noise.step_covariance, U_R.shape[0], rng)
    noisy_R, noisy_t = se3.compose(U_R, U_t, E_R, E_t)
    odom_R, odom_t = _integrate(np.concatenate([np.eye(3)[None], noisy_R]),
                                np.concatenate([np.zeros((1, 3)), noisy_t]))
    keyframes = _keyframes(distance, config.keyframe_spacing)
    loops = _detect_loop_closures(config, stamps, gt_R, gt_t, keyframes, rng)
    return SimulatedRun(config, int(seed), stamps, distance, gt_R, gt_t, odom_R, odom_t,
                        config.noise.step_covariance_standard, keyframes, loops)


# --------------------------------------------------------------------------- keyframe graph
def _odometry_edge_covariances(run: SimulatedRun, keyframes: np.ndarray) -> np.ndarray:
    """First-order covariance (standard parametrisation) of the odometry between consecutive keyframes.

    With ``Z_ab = (U_{a+1} E_{a+1}) ... (U_b E_b)`` and ``E_n = exp(xi_n)``, moving every
    error to the right end gives ``Z_ab = Z*_ab exp(sum_n Ad(S_n^-1) xi_n)`` with ``S_n``
    the motion after step ``n`` up to ``b``: ``S_n^-1 = P_b^-1 P_n`` (linearised at the
    odometry poses ``P``).
    """
    steps = np.arange(keyframes[0] + 1, keyframes[-1] + 1)
    interval = np.searchsorted(keyframes, steps, side="left") - 1  # step n is in (k[m], k[m+1]]
    end = keyframes[interval + 1]
    R, t = se3.relative(run.odom_R[end], run.odom_t[end], run.odom_R[steps], run.odom_t[steps])
    ad = se3.adjoint(R, t)
    step_cov = run.config.noise.step_covariance
    contribution = ad @ step_cov @ np.swapaxes(ad, -1, -2)
    cov = np.zeros((keyframes.shape[0] - 1, 6, 6))
    np.add.at(cov, interval, contribution)
    return to_standard_covariance(cov)


def graph_from_run(run: SimulatedRun) -> SimulatedGraph:
    """The keyframe pose graph of a run: odometry poses as the initial guess, ids ``0..N-1``.

    Edges: consecutive keyframes (odometry, information from :func:`_odometry_edge_covariances`),
    then the loop closures (information ``C_loop^-1``). Nothing is fixed: the gauge is the
    first vertex.
    """
    kf = run.keyframe_indices
    n = kf.shape[0]
    ids = np.arange(n)
    odo_R, odo_t = se3.relative(run.odom_R[kf[:-1]], run.odom_t[kf[:-1]], run.odom_R[kf[1:]], run.odom_t[kf[1:]])
    odo_info = np.linalg.inv(_odometry_edge_covariances(run, kf))
    loops = run.loop_closures
    vertex_of_sample = np.full(run.num_samples, -1, dtype=np.int64)
    vertex_of_sample[kf] = ids
    loop_i, loop_j = vertex_of_sample[loops.index_i], vertex_of_sample[loops.index_j]
    loop_info = np.linalg.inv(loops.covariance_standard) if len(loops) else np.zeros((0, 6, 6))
    kinds = np.concatenate([np.full(n - 1, EDGE_KIND_ODOMETRY), np.full(len(loops), EDGE_KIND_LOOP_CLOSURE)])
    graph = PoseGraph.from_arrays(
        ids, run.odom_R[kf], run.odom_t[kf], np.zeros(n, dtype=bool),
        np.concatenate([ids[:-1], loop_i]), np.concatenate([ids[1:], loop_j]),
        np.concatenate([odo_R, loops.R]), np.concatenate([odo_t, loops.t]),
        np.concatenate([0.5 * (odo_info + np.swapaxes(odo_info, -1, -2)), loop_info]), kinds)
    return SimulatedGraph(graph, run.gt_R[kf].copy(), run.gt_t[kf].copy(), run.stamps_ns[kf].copy(), kf.copy(), run)


def simulate_graph(config: SimConfig | None = None, seed: int = 0) -> SimulatedGraph:
    """``graph_from_run(simulate(config, seed))``: a keyframe graph with ground truth, for tests and experiments."""
    return graph_from_run(simulate(config, seed))
