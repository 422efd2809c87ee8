"""PoseGraphBackend (pgo_chordal.backend) against independent truth: synthetic runs built here in
numpy (ground truth, noise-free or drifting odometry, loop closures from the true relative poses),
keyframe thresholds re-checked with scipy rotations, edge measurements recomputed from the fed
odometry, ATE against ground truth, carry-over compared with optimise-then-add."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pgo_chordal.backend import BackendConfig, PoseGraphBackend
from pgo_chordal.backend.covariance import compensate_loop_closure, invert_with_covariance, loewner_max
from pgo_chordal.backend.odometry_history import interpolate_pose
from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY
from pgo_chordal.core.metrics import absolute_trajectory_error
from pgo_chordal.core.solver import Optimizer
from pgo_chordal.io.g2o import read_g2o

NS = 1_000_000_000
RATE_HZ = 20.0
STEP_NS = int(NS / RATE_HZ)
START_NS = 1_700_000_000 * NS
LOOP_COV = np.diag([1e-4, 1e-4, 1e-4, 2.5e-5, 2.5e-5, 2.5e-5])


def rz(angle) -> np.ndarray:
    angle = np.asarray(angle, dtype=float)
    return Rotation.from_euler("z", angle[..., None]).as_matrix().reshape(angle.shape + (3, 3))


def std_cov(sigma_t, sigma_r) -> np.ndarray:
    return np.diag(np.concatenate([np.asarray(sigma_t, float) ** 2, (0.5 * np.asarray(sigma_r, float)) ** 2]))


@dataclass
class Run:
    stamps: np.ndarray  # (N,) int ns
    gt_R: np.ndarray
    gt_t: np.ndarray
    odom_R: np.ndarray
    odom_t: np.ndarray

    def index_of(self, stamp: int) -> int:
        k = int(np.searchsorted(self.stamps, stamp))
        assert self.stamps[k] == stamp, "stamp is not an odometry sample"
        return k


def integrate(step_R: np.ndarray, step_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``X_0 = I, X_n = X_{n-1} U_n`` of body-frame increments ``U_1 .. U_{N-1}``."""
    n = step_R.shape[0] + 1
    R, t = np.zeros((n, 3, 3)), np.zeros((n, 3))
    R[0] = np.eye(3)
    for k in range(1, n):
        R[k] = R[k - 1] @ step_R[k - 1]
        t[k] = t[k - 1] + R[k - 1] @ step_t[k - 1]
    return R, t


def circle_run(duration_s: float, radius: float = 8.0, speed: float = 1.0, yaw_bias: float = 0.0,
               sigma_t: float = 0.0, sigma_r: float = 0.0, seed: int = 0) -> Run:
    """Ground truth on a circle (with a gentle z wave); odometry integrates noisy true increments."""
    n = int(duration_s * RATE_HZ) + 1
    time_s = np.arange(n) / RATE_HZ
    theta = speed * time_s / radius
    gt_t = np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta)), 0.3 * np.sin(2 * theta)], axis=1)
    gt_R = rz(theta)
    step_R, step_t = se3.relative(gt_R[:-1], gt_t[:-1], gt_R[1:], gt_t[1:])
    rng = np.random.default_rng(seed)
    noise_w = rng.normal(scale=sigma_r, size=(n - 1, 3)) + np.array([0.0, 0.0, yaw_bias])
    noise_t = rng.normal(scale=sigma_t, size=(n - 1, 3))
    odom_R, odom_t = integrate(step_R @ se3.exp_so3(noise_w), step_t + np.einsum("nij,nj->ni", step_R, noise_t))
    return Run(START_NS + np.arange(n, dtype=np.int64) * STEP_NS, gt_R, gt_t, odom_R, odom_t)


def body_velocity_run(speed: np.ndarray, yaw_rate: np.ndarray) -> Run:
    """Noise-free odometry (= ground truth) of per-step forward speed and yaw rate."""
    dt = 1.0 / RATE_HZ
    step_t = np.stack([speed * dt, np.zeros_like(speed), np.zeros_like(speed)], axis=1)
    R, t = integrate(rz(yaw_rate * dt), step_t)
    return Run(START_NS + np.arange(R.shape[0], dtype=np.int64) * STEP_NS, R, t, R, t)


def corrected(backend: PoseGraphBackend):
    """``(stamps, R, t)`` of the corrected keyframes."""
    snapshot = backend.snapshot()
    return snapshot.stamps, snapshot.rotations, snapshot.translations


def raw_odometry(backend: PoseGraphBackend):
    """``(stamps, R, t)`` of the keyframes' raw odometry poses."""
    snapshot = backend.snapshot()
    return snapshot.stamps, snapshot.odometry_rotations, snapshot.odometry_translations


def intercept_next_run(backend: PoseGraphBackend, during=None, result=None) -> list:
    """The next optimisation calls ``during(job)`` while it runs (off the back-end's lock: inputs fed here arrive
    during the run, as the node's do) and passes its result through ``result(job, r)``. Returns the list that
    ``(job, result)`` is appended to. A test's own view into the jobs module (``_jobs``)."""
    jobs, seen = backend._jobs, []
    original = jobs.run

    def run(job):
        del jobs.run  # once
        if during is not None:
            during(job)
        r = original(job)
        if result is not None:
            r = result(job, r)
        seen.append((job, r))
        return r

    jobs.run = run
    return seen


def feed(backend: PoseGraphBackend, run: Run, start: int = 0, stop: int | None = None, covariances=None):
    for k in range(start, run.stamps.shape[0] if stop is None else stop):
        cov = None if covariances is None else covariances[k]
        outcome = backend.add_odometry(int(run.stamps[k]), run.odom_R[k], run.odom_t[k], cov)
        assert outcome.accepted, outcome


def gt_loop_closure(run: Run, stamp_i: int, stamp_j: int):
    i, j = run.index_of(stamp_i), run.index_of(stamp_j)
    return se3.relative(run.gt_R[i], run.gt_t[i], run.gt_R[j], run.gt_t[j])


def revisit_keyframe(backend: PoseGraphBackend, run: Run, j: int, min_age_s: float = 30.0, radius: float = 1.5):
    """A front-end: the earlier keyframe closest (in truth) to sample ``j``, if within ``radius``."""
    stamps, _, _ = corrected(backend)
    old = stamps[stamps < run.stamps[j] - int(min_age_s * NS)]
    if old.size == 0:
        return None
    idx = np.searchsorted(run.stamps, old)
    distances = np.linalg.norm(run.gt_t[idx] - run.gt_t[j], axis=1)
    k = int(np.argmin(distances))
    return int(old[k]) if distances[k] < radius else None


def drive_with_loop_closures(backend: PoseGraphBackend, run: Run, every: int = 40, optimise: bool = True):
    accepted = 0
    for j in range(run.stamps.shape[0]):
        backend.add_odometry(int(run.stamps[j]), run.odom_R[j], run.odom_t[j])
        if j % every or (stamp_i := revisit_keyframe(backend, run, j)) is None:
            continue
        R, t = gt_loop_closure(run, stamp_i, int(run.stamps[j]))
        outcome = backend.add_loop_closure(stamp_i, int(run.stamps[j]), R, t, LOOP_COV)
        assert outcome.accepted, outcome
        accepted += 1
        if optimise and backend.optimization_due():
            assert backend.optimize_pending() is not None
    return accepted


def graph_state(backend: PoseGraphBackend):
    g = backend.graph_copy()
    return (g.num_vertices, g.num_edges, g.rotations.copy(), g.translations.copy(), g.edge_i.copy(),
            g.edge_j.copy(), g.information.copy(), backend.statistics()["keyframes_pending"])


def assert_same_state(a, b):
    assert a[0] == b[0] and a[1] == b[1] and a[7] == b[7]
    for x, y in zip(a[2:7], b[2:7]):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------------------------------- keyframes


def test_first_odometry_is_the_fixed_gauge_keyframe():
    backend = PoseGraphBackend()
    R, t = rz(0.3), np.array([1.0, 2.0, 3.0])
    assert backend.current_pose() is None
    outcome = backend.add_odometry(START_NS, R, t)
    assert outcome.accepted and outcome.keyframes_sealed == 1
    g = backend.graph_copy()
    assert g.num_vertices == 1 and g.fixed.tolist() == [True]
    np.testing.assert_allclose(g.rotations[0], R, atol=1e-12)
    np.testing.assert_allclose(g.translations[0], t)
    snapshot = backend.snapshot()
    np.testing.assert_allclose(snapshot.map_R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(snapshot.map_t, 0.0, atol=1e-12)
    np.testing.assert_allclose(backend.current_pose().t, t)
    assert not snapshot.translations.flags.writeable  # a snapshot is read-only


@pytest.mark.parametrize("thresholds", [
    dict(keyframe_distance_m=0.5, keyframe_angle_rad=0.0, keyframe_interval_s=0.0),
    dict(keyframe_distance_m=0.0, keyframe_angle_rad=0.2, keyframe_interval_s=0.0),
    dict(keyframe_distance_m=0.0, keyframe_angle_rad=0.0, keyframe_interval_s=2.0),
    dict(keyframe_distance_m=0.7, keyframe_angle_rad=0.3, keyframe_interval_s=3.0),
])
def test_keyframe_spacing_respects_thresholds(thresholds):
    n = 1200
    time_s = np.arange(n - 1) / RATE_HZ
    speed = np.clip(1.2 * np.sin(0.15 * time_s), 0.0, None)  # stops (speed 0) half the time
    yaw_rate = 0.6 * np.sin(0.4 * time_s) * (time_s % 30 < 22)
    run = body_velocity_run(speed, yaw_rate)
    cfg = BackendConfig(seal_delay_s=0.0, **thresholds)
    backend = PoseGraphBackend(cfg)
    feed(backend, run)
    stamps, _, _ = corrected(backend)
    assert backend.statistics()["keyframes_pending"] == 0
    keys = np.searchsorted(run.stamps, stamps)
    np.testing.assert_array_equal(run.stamps[keys], stamps)
    assert keys[0] == 0 and len(keys) > 10
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(run.odom_t, axis=0), axis=1))])

    def meets(a: int, b: np.ndarray) -> np.ndarray:
        angle = Rotation.from_matrix(run.odom_R[a].T @ run.odom_R[b]).magnitude()
        hit = np.zeros(b.shape, dtype=bool)
        if cfg.keyframe_distance_m > 0:
            hit |= path[b] - path[a] >= cfg.keyframe_distance_m
        if cfg.keyframe_angle_rad > 0:
            hit |= angle >= cfg.keyframe_angle_rad
        if cfg.keyframe_interval_ns > 0:
            hit |= run.stamps[b] - run.stamps[a] >= cfg.keyframe_interval_ns
        return hit

    for a, b in zip(keys, np.append(keys[1:], n)):
        between = np.arange(a + 1, b)
        assert not meets(a, between).any(), f"a sample between keyframes {a} and {b} reached a threshold"
        if b < n:
            assert meets(a, np.array([b]))[0], f"keyframe {b} reached no threshold from {a}"


def test_out_of_order_and_invalid_odometry_is_rejected_and_counted():
    backend = PoseGraphBackend()
    assert backend.add_odometry(START_NS, np.eye(3), np.zeros(3)).accepted
    before = graph_state(backend)
    bad_R = np.eye(3) * 1.1
    results = [
        backend.add_odometry(START_NS, np.eye(3), np.ones(3)),
        backend.add_odometry(START_NS - 5, np.eye(3), np.ones(3)),
        backend.add_odometry(START_NS + 10, np.eye(3), np.array([np.nan, 0, 0])),
        backend.add_odometry(START_NS + 10, bad_R, np.zeros(3)),
        backend.add_odometry(START_NS + 10, np.eye(3), np.zeros(3), -np.eye(6)),
    ]
    assert [r.reason for r in results] == ["stamp_not_increasing", "stamp_not_increasing", "non_finite",
                                           "not_a_rotation", "bad_covariance"]
    assert not any(r.accepted for r in results) and all(r.detail for r in results)
    stats = backend.statistics()
    assert stats["odometry_rejected"] == 5 and stats["odometry_received"] == 6
    assert stats["odometry_rejected_by_reason"] == {"stamp_not_increasing": 2, "non_finite": 1,
                                                    "not_a_rotation": 1, "bad_covariance": 1}
    assert_same_state(before, graph_state(backend))


# -------------------------------------------------------------------------------------- odometry edges


@pytest.mark.parametrize("model", ["fixed", "distance"])
def test_odometry_edges_equal_relative_odometry_with_configured_information(model):
    run = circle_run(40.0, yaw_bias=0.002, sigma_t=0.01, sigma_r=0.002, seed=1)
    cfg = BackendConfig(odometry_noise_model=model, odometry_sigma_translation_m=(0.04, 0.03, 0.02),
                        odometry_sigma_rotation_rad=(0.01, 0.02, 0.05), seal_delay_s=0.0)
    backend = PoseGraphBackend(cfg)
    feed(backend, run)
    g = backend.graph_copy()
    stamps, _, _ = corrected(backend)
    keys = np.searchsorted(run.stamps, stamps)
    assert np.all(g.edge_kinds == EDGE_KIND_ODOMETRY) and g.num_edges == g.num_vertices - 1
    np.testing.assert_array_equal(g.edge_i, np.arange(g.num_edges))
    np.testing.assert_array_equal(g.edge_j, np.arange(1, g.num_edges + 1))
    ZR, Zt = se3.relative(run.odom_R[keys[:-1]], run.odom_t[keys[:-1]], run.odom_R[keys[1:]], run.odom_t[keys[1:]])
    np.testing.assert_allclose(g.measurement_rotations, ZR, atol=1e-12)
    np.testing.assert_allclose(g.measurement_translations, Zt, atol=1e-12)
    base = std_cov(cfg.odometry_sigma_translation_m, cfg.odometry_sigma_rotation_rad)
    if model == "fixed":
        expected = np.broadcast_to(np.linalg.inv(base), g.information.shape)
    else:
        steps = np.linalg.norm(np.diff(run.odom_t, axis=0), axis=1)
        lengths = np.array([steps[a:b].sum() for a, b in zip(keys[:-1], keys[1:])])
        assert lengths.min() > cfg.odometry_distance_floor_m  # the floor does not bind here
        expected = np.linalg.inv(lengths[:, None, None] * base)
    np.testing.assert_allclose(g.information, expected, rtol=1e-9)
    # estimate before any loop closure: the odometry itself (odom == map at the start)
    np.testing.assert_allclose(g.rotations, run.odom_R[keys], atol=1e-9)
    np.testing.assert_allclose(g.translations, run.odom_t[keys], atol=1e-9)


def test_message_covariance_is_the_rotated_difference_of_cumulative_covariances():
    heading = 0.7
    n = 200
    run = body_velocity_run(np.full(n - 1, 2.0), np.zeros(n - 1))  # straight line, 0.1 m per step
    run.odom_R = np.broadcast_to(rz(heading), run.odom_R.shape).copy()
    run.odom_t = run.odom_t @ rz(heading).T
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    per_step = 1e-4 * (A @ A.T + np.eye(6))  # odom-frame axes, anisotropic, far above the floor
    cumulative = np.arange(n)[:, None, None] * per_step
    cfg = BackendConfig(odometry_covariance_source="message", seal_delay_s=0.0, keyframe_angle_rad=0.0)
    backend = PoseGraphBackend(cfg)
    feed(backend, run, covariances=cumulative)
    g = backend.graph_copy()
    stamps, _, _ = corrected(backend)
    keys = np.searchsorted(run.stamps, stamps)
    assert g.num_edges >= 10
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = rz(heading).T
    for e in range(g.num_edges):
        expected = (keys[e + 1] - keys[e]) * (B @ per_step @ B.T)
        np.testing.assert_allclose(np.linalg.inv(g.information[e]), expected, rtol=1e-8)
    assert backend.statistics()["default_covariances_used"] == 0

    # a constant covariance (a front-end that does not accumulate) gives the floor exactly
    backend = PoseGraphBackend(cfg)
    feed(backend, run, covariances=np.broadcast_to(per_step, (n, 6, 6)))
    floor = std_cov([cfg.odometry_message_floor_sigma_translation_m] * 3,
                    [cfg.odometry_message_floor_sigma_rotation_rad] * 3)
    np.testing.assert_allclose(np.linalg.inv(backend.graph_copy().information),
                               np.broadcast_to(floor, (g.num_edges, 6, 6)), rtol=1e-8, atol=1e-18)

    # messages without covariance: the config model, counted once per edge
    backend = PoseGraphBackend(cfg)
    feed(backend, run)
    assert backend.statistics()["default_covariances_used"] == backend.graph_copy().num_edges


def test_loewner_max_is_above_both_and_keeps_a_dominating_covariance(rng):
    floor = np.diag([1e-2, 4e-2, 1e-3, 1e-4, 1e-4, 9e-4])
    for _ in range(20):
        A = rng.normal(size=(6, 6)) * rng.choice([1e-3, 1e-1, 1.0])
        S = A @ A.T - 0.5 * np.diag(rng.uniform(0, 1e-2, 6))  # may be indefinite
        M = loewner_max(S, floor)
        assert np.linalg.eigvalsh(M - floor).min() > -1e-12
        assert np.linalg.eigvalsh(M - 0.5 * (S + S.T)).min() > -1e-12
    big = np.diag([1.0, 2.0, 3.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(loewner_max(big, floor), big, rtol=1e-12)


# --------------------------------------------------------------------------------------- loop closures


def test_unmatched_and_invalid_loop_closures_are_rejected_counted_and_change_nothing():
    # keyframes 5 s apart: a stamp half-way between two is 2.5 s from both, beyond the 1 s match window
    # (closer ones are matched with their offset compensated, see the compensation tests below)
    # (loop_closure_hold_max_count 0: closures ahead of the odometry are rejected, not held; holding: test_intake.py)
    run = circle_run(30.2)
    cfg = BackendConfig(odometry_buffer_duration_s=5.0, seal_delay_s=0.0, keyframe_distance_m=0.0,
                        keyframe_angle_rad=0.0, keyframe_interval_s=5.0, loop_closure_hold_max_count=0)
    backend = PoseGraphBackend(cfg)
    assert backend.add_loop_closure(START_NS, START_NS + NS, np.eye(3), np.zeros(3)).reason == "no_odometry"
    feed(backend, run)
    stamps, _, _ = corrected(backend)
    before = graph_state(backend)
    last = int(run.stamps[-1])
    mid_old = int(stamps[3] + stamps[4]) // 2  # between two old keyframes, far older than the buffer
    mid_recent = int(stamps[-2] + stamps[-1]) // 2  # between sealed keyframes, inside the buffer
    assert min(abs(stamps - mid_recent)) > cfg.loop_closure_match_window_ns and mid_recent > last - 5 * NS
    assert min(abs(stamps - mid_old)) > cfg.loop_closure_match_window_ns
    assert min(abs(stamps - last)) > cfg.stamp_tolerance_ns  # the newest odometry is not a keyframe
    R, t = rz(0.1), np.array([0.2, 0.0, 0.0])
    cases = [
        ((mid_old, last), "unmatched_stamp_i"),
        ((int(stamps[0]), mid_old), "unmatched_stamp_j"),
        ((int(stamps[0]), last + 10 * NS), "unmatched_stamp_j"),  # in the future
        ((int(stamps[0]) - 10 * NS, last), "unmatched_stamp_i"),  # before any odometry
        ((int(stamps[2]), mid_recent), "unmatched_stamp_j"),  # would need splitting a sealed edge
        ((int(stamps[5]), int(stamps[5]) + 1000), "same_keyframe"),
        ((last + 1000, last + 2000), "same_keyframe"),  # both would insert the same new keyframe
    ]
    outcomes = [backend.add_loop_closure(i, j, R, t, LOOP_COV) for (i, j), _ in cases]
    outcomes.append(backend.add_loop_closure(int(stamps[0]), last, R, np.array([np.inf, 0, 0]), LOOP_COV))
    outcomes.append(backend.add_loop_closure(int(stamps[0]), last, R @ np.diag([1, 1, -1]), t, LOOP_COV))
    outcomes.append(backend.add_loop_closure(int(stamps[0]), last, R, t, np.diag([1.0, 1, 1, 1, 1, 0])))
    expected = [reason for _, reason in cases] + ["non_finite", "not_a_rotation", "bad_covariance"]
    assert [o.reason for o in outcomes] == expected
    assert all(not o.accepted and o.detail for o in outcomes)
    assert_same_state(before, graph_state(backend))
    stats = backend.statistics()
    assert stats["loop_closures_received"] == len(expected) + 1
    assert stats["loop_closures_rejected"] == len(expected) + 1 and stats["loop_closures_accepted"] == 0
    assert stats["loop_closures_rejected_by_reason"] == {
        "no_odometry": 1, "unmatched_stamp_i": 2, "unmatched_stamp_j": 3, "same_keyframe": 2, "non_finite": 1,
        "not_a_rotation": 1, "bad_covariance": 1}
    assert not backend.optimization_due()


def test_stamps_within_tolerance_match_the_nearest_keyframe_and_default_covariance_is_counted():
    """One odometry period (= the tolerance) off two keyframes: matched to them, and (since the
    offset is compensated) the edge is the true relative pose of the *keyframes* when the odometry
    is exact; the default covariance is used, counted, and grows by the odometry over the offsets."""
    run = circle_run(20.0)  # noise-free: odometry == ground truth
    cfg = BackendConfig(seal_delay_s=0.0)
    backend = PoseGraphBackend(cfg)
    feed(backend, run)
    stamps, _, _ = corrected(backend)
    n_before = backend.graph_copy().num_vertices
    off = cfg.stamp_tolerance_ns
    assert off == STEP_NS  # both stamps are odometry samples: the truth is known there exactly
    stamp_i, stamp_j = int(stamps[2]) + off, int(stamps[-2]) - off
    Z = gt_loop_closure(run, stamp_i, stamp_j)
    outcome = backend.add_loop_closure(stamp_i, stamp_j, *Z, None)
    assert outcome.accepted and outcome.keyframes_sealed == 0
    g = backend.graph_copy()
    assert g.num_vertices == n_before and g.edge_kinds[-1] == EDGE_KIND_LOOP_CLOSURE
    assert (g.edge_i[-1], g.edge_j[-1]) == (2, n_before - 2)
    R_true, t_true = gt_loop_closure(run, int(stamps[2]), int(stamps[-2]))
    np.testing.assert_allclose(g.measurement_rotations[-1], R_true, atol=1e-9)
    np.testing.assert_allclose(g.measurement_translations[-1], t_true, atol=1e-9)
    # covariance: the default, plus the distance model over each 5 cm offset (floored at 0.1 m), transported
    default = std_cov(cfg.loop_closure_sigma_translation_m, cfg.loop_closure_sigma_rotation_rad)
    offset_cov = cfg.odometry_distance_floor_m * std_cov(cfg.odometry_sigma_translation_m,
                                                         cfg.odometry_sigma_rotation_rad)
    i, i_off, j_off, j = (run.index_of(s) for s in (int(stamps[2]), stamp_i, stamp_j, int(stamps[-2])))
    A = se3.relative(run.odom_R[i], run.odom_t[i], run.odom_R[i_off], run.odom_t[i_off])  # forward: t_i > t_ki
    B = se3.relative(run.odom_R[j_off], run.odom_t[j_off], run.odom_R[j], run.odom_t[j])  # forward: t_j < t_kj
    _, _, expected = compensate_loop_closure(*Z, default, (*A, offset_cov), (*B, offset_cov))
    np.testing.assert_allclose(np.linalg.inv(g.information[-1]), expected, rtol=1e-9, atol=1e-15)
    assert np.all(np.diag(expected) > np.diag(default))
    stats = backend.statistics()
    assert stats["default_covariances_used"] == 1 and stats["loop_closures_accepted"] == 1
    assert stats["loop_closure_stamps_compensated"] == 2 and stats["loop_closure_stamps_uncompensated"] == 0
    assert backend.optimization_due()


def test_keyframe_inserted_from_buffered_odometry_splits_nothing():
    # straight line in the world while spinning at a constant rate: exact under SO(3) x R^3 interpolation
    n = 200
    run = body_velocity_run(np.zeros(n - 1), np.full(n - 1, 0.5))
    run.odom_t = np.outer(np.arange(n) / RATE_HZ, [0.8, 0.3, 0.05])
    run.gt_t = run.odom_t
    cfg = BackendConfig(seal_delay_s=3.0, keyframe_angle_rad=0.0, keyframe_interval_s=0.0,
                        keyframe_distance_m=0.4)
    backend = PoseGraphBackend(cfg)
    feed(backend, run)
    stats = backend.statistics()
    assert stats["keyframes_pending"] >= 3
    pending_before = stats["keyframes_pending"]
    sealed_stamps, _, _ = corrected(backend)
    # a stamp strictly between two odometry samples, inside the pending window, far from every keyframe
    k = n - 12
    stamp_j = int(run.stamps[k]) + STEP_NS // 2
    R_true = rz(0.5 * (stamp_j - START_NS) / NS)
    t_true = (stamp_j - START_NS) / NS * np.array([0.8, 0.3, 0.05])
    outcome = backend.add_loop_closure(int(sealed_stamps[0]), stamp_j, np.eye(3), np.zeros(3), LOOP_COV)
    assert outcome.accepted and outcome.keyframes_sealed >= 1
    stamps, R, t = corrected(backend)
    g = backend.graph_copy()
    v = int(np.flatnonzero(stamps == stamp_j)[0])
    assert v == g.num_vertices - 1  # sealed up to the inserted keyframe, in stamp order
    np.testing.assert_allclose(R[v], R_true, atol=1e-9)
    np.testing.assert_allclose(t[v], t_true, atol=1e-9)
    assert np.all(np.diff(stamps) > 0)
    odo = g.edge_kinds == EDGE_KIND_ODOMETRY
    np.testing.assert_array_equal(g.edge_j[odo] - g.edge_i[odo], 1)  # a chain: no edge skips the new keyframe
    assert odo.sum() == g.num_vertices - 1
    assert (g.edge_i[~odo].tolist(), g.edge_j[~odo].tolist()) == ([0], [v])
    # the edges around the inserted keyframe are the true relative motions
    e_in = int(np.flatnonzero(odo & (g.edge_j == v))[0])
    Ri, ti = rz(0.5 * (stamps[v - 1] - START_NS) / NS), (stamps[v - 1] - START_NS) / NS * np.array([0.8, 0.3, 0.05])
    ZR, Zt = se3.relative(Ri, ti, R_true, t_true)
    np.testing.assert_allclose(g.measurement_rotations[e_in], ZR, atol=1e-9)
    np.testing.assert_allclose(g.measurement_translations[e_in], Zt, atol=1e-9)
    for m in range(n, n + 80):  # the remaining pending keyframes seal after the inserted one
        t_m = m / RATE_HZ * np.array([0.8, 0.3, 0.05])
        backend.add_odometry(START_NS + m * STEP_NS, rz(0.5 * m / RATE_HZ), t_m)
    stamps, R, t = corrected(backend)
    g = backend.graph_copy()
    assert np.all(np.diff(stamps) > 0)
    odo = g.edge_kinds == EDGE_KIND_ODOMETRY
    np.testing.assert_array_equal(g.edge_j[odo] - g.edge_i[odo], 1)
    nxt = v + 1
    ZR, Zt = se3.relative(R_true, t_true, rz(0.5 * (stamps[nxt] - START_NS) / NS),
                          (stamps[nxt] - START_NS) / NS * np.array([0.8, 0.3, 0.05]))
    e_out = int(np.flatnonzero(odo & (g.edge_i == v))[0])
    np.testing.assert_allclose(g.measurement_rotations[e_out], ZR, atol=1e-9)
    np.testing.assert_allclose(g.measurement_translations[e_out], Zt, atol=1e-9)
    assert backend.statistics()["keyframes_inserted"] == 1
    # every keyframe pending at the insertion ended up in the graph, plus the inserted one
    assert np.count_nonzero(stamps <= run.stamps[-1]) == sealed_stamps.size + pending_before + 1
    assert set(sealed_stamps.tolist()) <= set(stamps.tolist())


def test_insertion_just_after_the_newest_odometry_uses_the_newest_sample():
    """Without holding (loop_closure_hold_max_count 0); held, the closure waits for the next sample (test_intake)."""
    run = circle_run(10.0)
    backend = PoseGraphBackend(BackendConfig(keyframe_distance_m=100.0, keyframe_angle_rad=0.0,
                                             keyframe_interval_s=0.0, loop_closure_hold_max_count=0))
    feed(backend, run)
    last = int(run.stamps[-1])
    outcome = backend.add_loop_closure(START_NS, last + 30_000_000, np.eye(3), np.zeros(3), LOOP_COV)
    assert outcome.accepted
    stamps, R, t = corrected(backend)
    assert stamps.tolist() == [START_NS, last]
    np.testing.assert_allclose(t[1], run.odom_t[-1], atol=1e-12)
    np.testing.assert_allclose(R[1], run.odom_R[-1], atol=1e-12)


def test_interpolate_pose_endpoints_and_midpoint():
    Ra, Rb = rz(0.2), rz(1.0) @ Rotation.from_euler("x", 0.4).as_matrix()
    ta, tb = np.array([0.0, 1.0, 2.0]), np.array([2.0, 1.0, 0.0])
    for tau, (R_e, t_e) in ((0.0, (Ra, ta)), (1.0, (Rb, tb))):
        R, t = interpolate_pose(Ra, ta, Rb, tb, tau)
        np.testing.assert_allclose(R, R_e, atol=1e-12)
        np.testing.assert_allclose(t, t_e, atol=1e-12)
    R, t = interpolate_pose(Ra, ta, Rb, tb, 0.5)
    expected = Rotation.from_matrix(np.stack([Ra, Rb]))
    mid = Rotation.from_matrix(Ra) * Rotation.from_rotvec(0.5 * (expected[0].inv() * expected[1]).as_rotvec())
    np.testing.assert_allclose(R, mid.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(t, [1.0, 1.0, 1.0])


# ---------------------------------------------------------------------- loop-closure offset compensation


@pytest.mark.parametrize("offsets", [(4, -3), (-4, 3), (6, 2), (-2, -5)])
def test_an_old_stamp_between_keyframes_is_compensated_to_the_true_keyframe_relative_pose(offsets):
    """Stamps older than the pending window, a few samples off their nearest keyframes (beyond the
    tolerance, inside the match window): with ground-truth odometry the edge is the true relative pose
    of the two keyframes, whichever side of its keyframe each stamp is on."""
    run = circle_run(60.0, radius=6.0)  # noise-free odometry == ground truth; a gentle z wave too
    cfg = BackendConfig(seal_delay_s=0.0, keyframe_distance_m=0.8, keyframe_angle_rad=0.0, keyframe_interval_s=0.0)
    backend = PoseGraphBackend(cfg)
    feed(backend, run)
    stamps, _, _ = corrected(backend)
    k_i, k_j = 5, len(stamps) - 8
    stamp_i, stamp_j = int(stamps[k_i]) + offsets[0] * STEP_NS, int(stamps[k_j]) + offsets[1] * STEP_NS
    assert all(cfg.stamp_tolerance_ns < abs(o) * STEP_NS <= cfg.loop_closure_match_window_ns for o in offsets)
    outcome = backend.add_loop_closure(stamp_i, stamp_j, *gt_loop_closure(run, stamp_i, stamp_j), LOOP_COV)
    assert outcome.accepted, outcome
    g = backend.graph_copy()
    assert (g.edge_i[-1], g.edge_j[-1]) == (k_i, k_j) and g.num_vertices == len(stamps)
    R_true, t_true = gt_loop_closure(run, int(stamps[k_i]), int(stamps[k_j]))
    np.testing.assert_allclose(g.measurement_rotations[-1], R_true, atol=1e-9)
    np.testing.assert_allclose(g.measurement_translations[-1], t_true, atol=1e-9)
    assert np.linalg.norm(t_true - gt_loop_closure(run, stamp_i, stamp_j)[1]) > 0.1  # the offset mattered
    assert backend.statistics()["loop_closure_stamps_compensated"] == 2
    assert np.all(np.linalg.eigvalsh(np.linalg.inv(g.information[-1]) - LOOP_COV) > 0)  # less certain than sent


def test_compensation_between_samples_is_exact_where_the_interpolation_is():
    # straight line in the world while spinning at a constant rate: exact under SO(3) x R^3 interpolation
    n = 600
    run = body_velocity_run(np.zeros(n - 1), np.full(n - 1, 0.4))
    run.odom_t = run.gt_t = np.outer(np.arange(n) / RATE_HZ, [0.8, 0.3, 0.05])

    def truth(stamp):
        s = (stamp - START_NS) / NS
        return rz(0.4 * s), s * np.array([0.8, 0.3, 0.05])

    backend = PoseGraphBackend(BackendConfig(seal_delay_s=0.0, keyframe_angle_rad=0.0, keyframe_interval_s=0.0,
                                             keyframe_distance_m=0.7))
    feed(backend, run)
    stamps, _, _ = corrected(backend)
    stamp_i = int(stamps[3]) - 3 * STEP_NS - STEP_NS // 3
    stamp_j = int(stamps[-4]) + 5 * STEP_NS + STEP_NS // 2
    assert backend.add_loop_closure(stamp_i, stamp_j, *se3.relative(*truth(stamp_i), *truth(stamp_j)),
                                    LOOP_COV).accepted
    g = backend.graph_copy()
    assert (g.edge_i[-1], g.edge_j[-1]) == (3, len(stamps) - 4)
    R_true, t_true = se3.relative(*truth(int(stamps[3])), *truth(int(stamps[-4])))
    np.testing.assert_allclose(g.measurement_rotations[-1], R_true, atol=1e-9)
    np.testing.assert_allclose(g.measurement_translations[-1], t_true, atol=1e-9)


def test_compensated_covariance_matches_monte_carlo(rng):
    """First-order propagation of ``A Z B`` against sampled right perturbations (standard parametrisation)."""
    def random_pose(scale):
        return se3.exp_so3(rng.normal(scale=0.8, size=3)), rng.normal(scale=scale, size=3)

    def random_cov(sigma_t, sigma_q):
        L = rng.normal(size=(6, 6)) * np.concatenate([np.full(3, sigma_t), np.full(3, sigma_q)])[:, None]
        return L @ L.T / 6 + np.diag(np.concatenate([np.full(3, sigma_t), np.full(3, sigma_q)]) ** 2) / 4

    Z, A, B = random_pose(8.0), random_pose(0.4), random_pose(0.4)
    cov_z, cov_a, cov_b = random_cov(0.03, 0.004), random_cov(0.01, 0.002), random_cov(0.01, 0.003)
    R_c, t_c, cov_c = compensate_loop_closure(*Z, cov_z, (*A, cov_a), (*B, cov_b))
    ZR, Zt = se3.compose(*se3.compose(*A, *Z), *B)
    np.testing.assert_allclose(R_c, ZR, atol=1e-12)
    np.testing.assert_allclose(t_c, Zt, atol=1e-12)
    m = 40_000

    def perturbed(pose, cov):
        return se3.compose(*pose, *se3.v2t_quat(rng.multivariate_normal(np.zeros(6), cov, size=m)))

    sample = se3.compose(*se3.compose(*perturbed(A, cov_a), *perturbed(Z, cov_z)), *perturbed(B, cov_b))
    delta = se3.t2v_quat(*se3.relative(R_c, t_c, *sample))
    empirical = np.cov(delta.T)
    assert np.linalg.norm(empirical - cov_c) < 0.03 * np.linalg.norm(cov_c)
    # the inverse on its own
    R_i, t_i, cov_i = invert_with_covariance(*A, cov_a)
    sample = se3.inverse(*perturbed(A, cov_a))
    delta = se3.t2v_quat(*se3.relative(R_i, t_i, *sample))
    assert np.linalg.norm(np.cov(delta.T) - cov_i) < 0.03 * np.linalg.norm(cov_i)


def test_message_covariance_source_compensates_with_the_cumulative_covariances():
    n = 400
    run = body_velocity_run(np.full(n - 1, 1.0), np.full(n - 1, 0.05))
    per_step = np.diag([4e-6, 1e-6, 1e-6, 1e-8, 1e-8, 4e-8])  # odom-frame axes, anisotropic
    cumulative = np.arange(n)[:, None, None] * per_step
    cfg = BackendConfig(odometry_covariance_source="message", seal_delay_s=0.0, keyframe_distance_m=1.0,
                        keyframe_angle_rad=0.0, keyframe_interval_s=0.0)
    backend = PoseGraphBackend(cfg)
    feed(backend, run, covariances=cumulative)
    stamps, _, _ = corrected(backend)
    stamp_i, stamp_j = int(stamps[2]) + 6 * STEP_NS, int(stamps[-3]) - 7 * STEP_NS
    Z = gt_loop_closure(run, stamp_i, stamp_j)
    assert backend.add_loop_closure(stamp_i, stamp_j, *Z, LOOP_COV).accepted
    i, i_off, j_off, j = (run.index_of(s) for s in (int(stamps[2]), stamp_i, stamp_j, int(stamps[-3])))
    floor = std_cov([cfg.odometry_message_floor_sigma_translation_m] * 3,
                    [cfg.odometry_message_floor_sigma_rotation_rad] * 3)

    def forward(a, b):  # the back-end's message model for the motion a -> b, computed here independently
        B = np.zeros((6, 6))
        B[:3, :3] = B[3:, 3:] = run.odom_R[a].T
        return (*se3.relative(run.odom_R[a], run.odom_t[a], run.odom_R[b], run.odom_t[b]),
                loewner_max(B @ (cumulative[b] - cumulative[a]) @ B.T, floor))

    _, _, expected = compensate_loop_closure(*Z, LOOP_COV, forward(i, i_off), forward(j_off, j))
    np.testing.assert_allclose(np.linalg.inv(backend.graph_copy().information[-1]), expected, rtol=1e-8, atol=1e-18)
    assert backend.statistics()["default_covariances_used"] == 0


def test_stamps_outside_the_bounded_odometry_history():
    run = circle_run(40.0)
    cfg = BackendConfig(seal_delay_s=0.0, odometry_buffer_max_samples=50, odometry_history_max_samples=200)
    backend = PoseGraphBackend(cfg)
    feed(backend, run)
    stats = backend.statistics()
    assert stats["odometry_history_samples"] <= 200 and stats["odometry_history_dropped"] >= len(run.stamps) - 200
    stamps, _, _ = corrected(backend)
    last = int(stamps[-1])
    # near an old keyframe, within the tolerance: matched, but no odometry is left there to compensate
    outcome = backend.add_loop_closure(int(stamps[1]) + STEP_NS, last, np.eye(3), np.zeros(3), LOOP_COV)
    assert outcome.accepted
    assert backend.statistics()["loop_closure_stamps_uncompensated"] == 1
    # beyond the tolerance: cannot be compensated, so rejected, saying why
    outcome = backend.add_loop_closure(int(stamps[1]) + 4 * STEP_NS, last, np.eye(3), np.zeros(3), LOOP_COV)
    assert outcome.reason == "unmatched_stamp_i" and "no odometry" in outcome.detail


def test_odometry_history_is_bounded_exact_at_samples_and_round_trips():
    from pgo_chordal.backend.odometry_history import BYTES_PER_SAMPLE, OdometryHistory

    run = circle_run(200.0)  # 4001 samples
    history = OdometryHistory(1000)
    sizes = []
    for k in range(len(run.stamps)):
        history.append(int(run.stamps[k]), run.odom_R[k], run.odom_t[k], float(k))
        sizes.append(history.nbytes)
    assert BYTES_PER_SAMPLE == 112 and max(sizes) == 1000 * BYTES_PER_SAMPLE
    assert 750 <= len(history) <= 1000 and history.dropped == len(run.stamps) - len(history)
    np.testing.assert_array_equal(history.stamps, run.stamps[history.dropped:])
    k = len(run.stamps) - 300
    pose = history.pose_at(int(run.stamps[k]), 0)
    assert pose.stamp_ns == run.stamps[k] and pose.path_length_m == k
    np.testing.assert_array_equal(pose.R, run.odom_R[k])
    np.testing.assert_array_equal(pose.t, run.odom_t[k])
    assert history.pose_at(int(run.stamps[history.dropped]) - 2 * STEP_NS, STEP_NS) is None
    restored = OdometryHistory.from_state(history.state(), 1000, keep_covariances=False)
    np.testing.assert_array_equal(restored.stamps, history.stamps)
    assert restored.dropped == history.dropped
    np.testing.assert_array_equal(restored.sample(-1).R, history.sample(-1).R)


# ------------------------------------------------------------ the sample bag and simulated drives, A/B
GARAGE_BAG = Path(__file__).resolve().parents[2] / "bags" / "garage_sim.mcap"


@dataclass
class Drive:
    """Odometry, loop closures (as sent) and ground truth of one drive, in arrival order."""

    events: list  # ("odom", stamp, R, t, cov) | ("loop", stamp_i, stamp_j, R, t, cov)
    gt_stamps: np.ndarray
    gt_R: np.ndarray
    gt_t: np.ndarray


def bag_drive(path) -> Drive:
    from msg_adapters.bag import deserialize, read_bag
    from msg_adapters.loop_closure import parse_loop_closure
    from msg_adapters.odometry import odometry_to_pose

    events, gt = [], []
    for message in read_bag(path, ["/odom", "/loop_closure", "/ground_truth"]):
        msg = deserialize(message)
        if message.topic == "/odom":
            sample, _ = odometry_to_pose(msg)
            events.append(("odom", sample.stamp_ns, sample.rotation, sample.translation, sample.covariance_standard))
        elif message.topic == "/loop_closure":
            c, _ = parse_loop_closure(msg)
            events.append(("loop", c.stamp_i_ns, c.stamp_j_ns, c.rotation, c.translation, c.covariance_standard))
        else:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            gt.append((msg.header.stamp.sec * NS + msg.header.stamp.nanosec, q.x, q.y, q.z, q.w, p.x, p.y, p.z))
    rows = np.array([g[1:] for g in gt])
    return Drive(events, np.array([g[0] for g in gt], dtype=np.int64), se3.quat_to_rotmat(rows[:, :4]), rows[:, 4:])


def sim_drive(seed: int) -> Drive:
    from pgo_chordal.sim.simulator import SimConfig, simulate

    run = simulate(SimConfig(), seed=seed)
    lc = run.loop_closures
    timed = [(int(s), 0, k) for k, s in enumerate(run.stamps_ns)] + [(int(s), 1, k) for k, s in
                                                                      enumerate(lc.publish_stamp_ns)]
    events = [("odom", int(run.stamps_ns[k]), run.odom_R[k], run.odom_t[k], None) if kind == 0 else
              ("loop", int(lc.stamp_i_ns[k]), int(lc.stamp_j_ns[k]), lc.R[k], lc.t[k], lc.covariance_standard[k])
              for _, kind, k in sorted(timed)]
    return Drive(events, run.stamps_ns, run.gt_R, run.gt_t)


def compensation_ab(drive: Drive) -> dict:
    """Feed a drive through the back-end (node defaults, one batch optimisation at the end, which
    reaches the incremental runs' optimum), then optimise the same graph with its loop closures
    (a) compensated, as built, (b) uncompensated (the measurements and covariances as sent), and
    both restricted to the closures exact stamp matching accepts (no offset beyond the
    tolerance: it rejects the others, and does not compensate). ATE of each against the truth."""
    from pgo_chordal.cli.replay import trajectory_at
    from pgo_chordal.core.graph import PoseGraph
    from pgo_chordal.core.solver import Optimizer
    from pgo_chordal.node.params import settings_from_values

    cfg = replace(settings_from_values({}).backend, loop_closures_per_optimization=10**9)
    backend = PoseGraphBackend(cfg)
    sent = []
    for event in drive.events:
        if event[0] == "odom":
            assert backend.add_odometry(*event[1:]).accepted
        else:
            assert backend.add_loop_closure(*event[1:]).accepted
            sent.append(event[1:])
    g = backend.graph_copy()
    stamps, _, _ = corrected(backend)
    _, gt_R, gt_t = trajectory_at(stamps, drive.gt_stamps, drive.gt_R, drive.gt_t)
    loops = np.flatnonzero(g.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
    assert len(loops) == len(sent)
    offsets = np.array([[abs(si - stamps[g.edge_i[e]]), abs(sj - stamps[g.edge_j[e]])]
                        for e, (si, sj, *_) in zip(loops, sent)])
    exact_match_accepted = offsets.max(axis=1) <= cfg.stamp_tolerance_ns
    raw_R, raw_t = g.measurement_rotations.copy(), g.measurement_translations.copy()
    raw_info = g.information.copy()
    for e, (_, _, R, t, cov) in zip(loops, sent):
        raw_R[e], raw_t[e], raw_info[e] = R, t, np.linalg.inv(cov)
    true_R, true_t = se3.relative(gt_R[g.edge_i[loops]], gt_t[g.edge_i[loops]], gt_R[g.edge_j[loops]],
                                  gt_t[g.edge_j[loops]])

    def ate(compensated: bool, keep_loops: np.ndarray) -> float:
        keep = np.ones(g.num_edges, dtype=bool)
        keep[loops[~keep_loops]] = False
        ZR, Zt, info = (g.measurement_rotations, g.measurement_translations, g.information) if compensated else (
            raw_R, raw_t, raw_info)
        graph = PoseGraph.from_arrays(g.ids, g.rotations, g.translations, g.fixed, g.edge_i[keep], g.edge_j[keep],
                                      ZR[keep], Zt[keep], info[keep], g.edge_kinds[keep])
        result = Optimizer(cfg.solver_options()).optimize(graph)
        assert result.status == "converged", result.message
        return absolute_trajectory_error(result.rotations, result.translations, gt_R, gt_t).position_rmse_m

    _, odom_R, odom_t = raw_odometry(backend)
    everything = np.ones(len(loops), dtype=bool)
    return {
        "stats": backend.statistics(), "offsets_ns": offsets, "exact_match_accepted": exact_match_accepted,
        "edge_error_compensated_m": np.linalg.norm(g.measurement_translations[loops] - true_t, axis=1),
        "edge_error_uncompensated_m": np.linalg.norm(raw_t[loops] - true_t, axis=1),
        "ate_odometry": absolute_trajectory_error(odom_R, odom_t, gt_R, gt_t).position_rmse_m,
        "ate_compensated_all": ate(True, everything), "ate_uncompensated_all": ate(False, everything),
        "ate_compensated_exact_set": ate(True, exact_match_accepted),
        "ate_exact_matching": ate(False, exact_match_accepted),
    }


def test_garage_bag_every_loop_closure_accepted_and_compensation_beats_no_compensation():
    """bags/garage_sim.mcap through the back-end: all 45 closures are accepted (exact stamp matching
    would reject the 3 whose t_i lies 100 ms from the nearest keyframe), compensated edges are nearer to
    the true keyframe-to-keyframe relative poses than the measurements as sent, and on the same
    closures compensation lowers the ATE. Measured: ATE odometry 0.697 m; exact matching (42 closures,
    uncompensated) 0.189 m; the same 42 compensated 0.158 m; all 45 compensated 0.215 m, uncompensated
    0.594 m. That the 3 extra closures raise the ATE of this realisation is not the compensation: given as
    *exact* ground-truth measurements they raise it too (0.094 -> 0.202 m with the other 42 exact), and on
    other seeds of the same simulated drive all closures compensated beat exact matching
    (test below; seeds 1-6 measured: mean ATE 0.226 m against 0.285 m)."""
    result = compensation_ab(bag_drive(GARAGE_BAG))
    stats = result["stats"]
    print({k: v for k, v in result.items() if k.startswith("ate")})
    assert stats["loop_closures_received"] == stats["loop_closures_accepted"] == 45
    assert stats["loop_closures_rejected"] == 0
    assert int((~result["exact_match_accepted"]).sum()) == 3  # what exact stamp matching rejects
    assert stats["loop_closure_stamps_compensated"] >= 30
    comp, raw = result["edge_error_compensated_m"], result["edge_error_uncompensated_m"]
    assert comp.mean() < 0.6 * raw.mean() and np.median(comp) < np.median(raw)
    assert result["ate_compensated_exact_set"] < 0.9 * result["ate_exact_matching"]
    assert result["ate_compensated_all"] < 0.5 * result["ate_uncompensated_all"]
    assert result["ate_compensated_all"] < 0.35 * result["ate_odometry"]


@pytest.mark.parametrize("seed", [1, 3])
def test_simulated_drives_compensation_beats_exact_stamp_matching(seed):
    result = compensation_ab(sim_drive(seed))
    print(seed, {k: v for k, v in result.items() if k.startswith("ate")})
    assert result["stats"]["loop_closures_rejected"] == 0
    assert (~result["exact_match_accepted"]).sum() >= 1
    assert result["ate_compensated_all"] < 0.9 * result["ate_exact_matching"]


# ---------------------------------------------------------------------------------------- optimisation


def keyframe_ate(backend: PoseGraphBackend, run: Run, optimised: bool) -> float:
    stamps, R, t = corrected(backend) if optimised else raw_odometry(backend)
    idx = np.searchsorted(run.stamps, stamps)
    np.testing.assert_array_equal(run.stamps[idx], stamps)
    return absolute_trajectory_error(R, t, run.gt_R[idx], run.gt_t[idx]).position_rmse_m


def test_loop_closures_and_optimisation_at_least_halve_the_ate():
    run = circle_run(90.0, yaw_bias=4e-4, sigma_t=0.005, sigma_r=5e-4, seed=7)
    backend = PoseGraphBackend(BackendConfig(odometry_sigma_translation_m=(0.03, 0.03, 0.03),
                                             odometry_sigma_rotation_rad=(0.01, 0.01, 0.02)))
    accepted = drive_with_loop_closures(backend, run)
    stats = backend.statistics()
    assert accepted >= 5 and stats["loop_closures_accepted"] == accepted
    assert stats["optimizations"] == accepted and stats["optimizations_fatal"] == 0
    assert stats["keyframes_inserted"] >= 1
    ate_odometry = keyframe_ate(backend, run, optimised=False)
    ate_optimised = keyframe_ate(backend, run, optimised=True)
    assert ate_odometry > 0.5, "the test needs drift to correct"
    assert ate_optimised <= 0.5 * ate_odometry, (ate_odometry, ate_optimised)
    for record in backend.optimization_history():
        assert record["applied"] and record["final_chi2"] < record["initial_chi2"]
    assert stats["last_final_chi2"] == backend.optimization_history()[-1]["final_chi2"]
    # the current pose is the latest odometry moved by map_to_odom, which the last keyframe defines
    current = backend.current_pose()
    stamp, R_cur, t_cur, R_mo, t_mo = current.stamp_ns, current.R, current.t, current.map_R, current.map_t
    np.testing.assert_allclose(R_cur, R_mo @ run.odom_R[-1], atol=1e-12)
    np.testing.assert_allclose(t_cur, R_mo @ run.odom_t[-1] + t_mo, atol=1e-12)
    _, R_kf, t_kf = corrected(backend)
    _, R_od, t_od = raw_odometry(backend)
    np.testing.assert_allclose(R_mo @ R_od[-1], R_kf[-1], atol=1e-12)
    np.testing.assert_allclose(R_mo @ t_od[-1] + t_mo, t_kf[-1], atol=1e-12)
    assert stamp == run.stamps[-1]


def _run_arrays(run) -> list[np.ndarray]:
    snapshot = run.snapshot
    return [snapshot.stamps, snapshot.rotations, snapshot.translations, snapshot.odometry_rotations,
            snapshot.odometry_translations, snapshot.edge_i, snapshot.edge_j, snapshot.edge_kinds, snapshot.edge_in_use,
            snapshot.map_R, snapshot.map_t, *run.initial, *run.optimized, *run.edges]


def test_what_a_run_hands_out_stays_as_it_was_while_the_back_end_goes_on():
    """The path publisher and the logs read a run's snapshot and arrays on another thread while the back-end takes
    more input, optimises and grows its stores: they are read-only and never change."""
    run = circle_run(90.0, yaw_bias=4e-4, sigma_t=0.005, sigma_r=5e-4, seed=7)
    backend = PoseGraphBackend(BackendConfig(incremental=True, idle_refinement=True))
    kept = []
    for j in range(run.stamps.shape[0]):
        backend.add_odometry(int(run.stamps[j]), run.odom_R[j], run.odom_t[j])
        if j % 40 or (stamp_i := revisit_keyframe(backend, run, j)) is None:
            continue
        R, t = gt_loop_closure(run, stamp_i, int(run.stamps[j]))
        assert backend.add_loop_closure(stamp_i, int(run.stamps[j]), R, t, LOOP_COV).accepted
        handed = backend.optimize_pending()
        if handed is not None:
            kept.append((handed, [np.array(a) for a in _run_arrays(handed)]))
    assert len(kept) >= 8
    assert len({h.snapshot.stamps.size for h, _ in kept}) >= 5  # the stores grew in between
    for handed, then in kept:
        for now, copy in zip(_run_arrays(handed), then):
            assert not now.flags.writeable
            np.testing.assert_array_equal(now, copy)


def loop_closing_prefix(run: Run, backend: PoseGraphBackend, stop: int) -> None:
    feed(backend, run, 0, stop)
    stamps, _, _ = corrected(backend)
    stamp_j = int(run.stamps[stop - 1])
    R, t = gt_loop_closure(run, int(stamps[1]), stamp_j)
    assert backend.add_loop_closure(int(stamps[1]), stamp_j, R, t, LOOP_COV).accepted


def test_keyframes_added_during_an_optimisation_are_carried_over_like_optimise_then_add():
    run = circle_run(70.0, yaw_bias=4e-4, seed=2)
    stop = int(52 * RATE_HZ)  # just past one lap
    during, after = PoseGraphBackend(), PoseGraphBackend()
    loop_closing_prefix(run, during, stop)
    loop_closing_prefix(run, after, stop)

    def keyframes_sealed_while_running(job):
        assert during.statistics()["optimization_running"]
        feed(during, run, stop)

    intercept_next_run(during, during=keyframes_sealed_while_running)
    optimised = during.optimize_pending()
    assert optimised.applied and optimised.record["keyframes_carried_over"] > 10

    after.optimize_pending(force=False)
    feed(after, run, stop)

    s_d, R_d, t_d = corrected(during)
    s_a, R_a, t_a = corrected(after)
    np.testing.assert_array_equal(s_d, s_a)
    np.testing.assert_allclose(R_d, R_a, atol=1e-9)
    np.testing.assert_allclose(t_d, t_a, atol=1e-9)
    # and explicitly: X_new = X*_a odom_a^-1 odom_new with a the snapshot's last keyframe
    R_opt, t_opt = optimised.optimized
    n = R_opt.shape[0]
    assert n == optimised.record["keyframes"] == optimised.initial[0].shape[0]
    np.testing.assert_allclose(R_d[:n], R_opt, atol=1e-12)
    _, R_o, t_o = raw_odometry(during)
    Rc, tc = se3.compose(R_opt[n - 1], t_opt[n - 1], *se3.inverse(R_o[n - 1], t_o[n - 1]))
    R_e, t_e = se3.compose(Rc, tc, R_o[n:], t_o[n:])
    np.testing.assert_allclose(R_d[n:], R_e, atol=1e-9)
    np.testing.assert_allclose(t_d[n:], t_e, atol=1e-9)
    # the run's snapshot is the state it left: the carried-over keyframes in it
    np.testing.assert_array_equal(optimised.snapshot.stamps, s_d)


def test_loop_closures_during_a_run_are_coalesced_into_one_next_run():
    run = circle_run(70.0, yaw_bias=4e-4, seed=4)
    stop = int(52 * RATE_HZ)
    backend = PoseGraphBackend()
    loop_closing_prefix(run, backend, stop)
    assert backend.optimization_due()

    def two_loop_closures_while_running(job):
        nonlocal stop
        assert job.loop_closures_coalesced == 1
        assert not backend.optimization_due() and backend.optimize_pending(force=True) is None  # one at a time
        for j in (stop + 20, stop + 60):
            feed(backend, run, stop, j + 1)
            stop = j + 1
            stamp_i = revisit_keyframe(backend, run, j)
            R, t = gt_loop_closure(run, stamp_i, int(run.stamps[j]))
            assert backend.add_loop_closure(stamp_i, int(run.stamps[j]), R, t, LOOP_COV, arrival=j).accepted
        assert not backend.optimization_due()  # still running

    seen = intercept_next_run(backend, during=two_loop_closures_while_running)
    first = backend.optimize_pending()
    assert first.record["loop_closures_coalesced"] == 1 and first.arrivals == ()
    assert backend.optimization_due()
    second = backend.optimize_pending()
    assert second.record["loop_closures_coalesced"] == 2
    assert second.arrivals == (stop - 41, stop - 1)  # the tags given with them, in order
    assert np.count_nonzero(second.edges[2] == EDGE_KIND_LOOP_CLOSURE) == 3
    assert not backend.optimization_due() and backend.optimize_pending() is None
    assert backend.statistics()["optimizations"] == 2
    job, result = seen[0]
    with pytest.raises(PgoError):  # a job is finished once
        backend._jobs.finish(job, result, backend._keyframes)
    assert backend.optimize_pending(force=True).record["loop_closures_coalesced"] == 0


def test_a_fatal_or_raising_optimisation_leaves_the_estimate_unchanged_and_is_counted(monkeypatch):
    run = circle_run(70.0, yaw_bias=4e-4, seed=5)
    backend = PoseGraphBackend()
    loop_closing_prefix(run, backend, int(52 * RATE_HZ))
    before = graph_state(backend)

    def fatal(job, result):
        assert not np.allclose(result.translations, job.translations)  # applying it would show
        return replace(result, status="fatal", message="synthetic failure")

    intercept_next_run(backend, result=fatal)
    outcome = backend.optimize_pending()
    assert not outcome.applied and outcome.record["message"] == "synthetic failure"
    assert outcome.optimized is outcome.initial
    assert_same_state(before, graph_state(backend))

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(backend._jobs._optimizer, "optimize", boom)
    record = backend.optimize_pending(force=True).record
    assert record["status"] == "fatal" and "exploded" in record["message"] and not record["applied"]
    assert_same_state(before, graph_state(backend))
    stats = backend.statistics()
    assert stats["optimizations_fatal"] == 2 and stats["optimizations"] == 0
    assert not backend.optimization_due()  # a failed run is not retried by itself


def test_thread_safety_smoke():
    run = circle_run(70.0, speed=1.5, yaw_bias=4e-4, seed=6)
    # no gate: which closures share a run depends on thread timing, and the gate's verdicts with it
    backend = PoseGraphBackend(BackendConfig(max_iterations=5, robust_kernel="none", consistency_gate=False))
    errors: list[BaseException] = []
    done = threading.Event()

    def guarded(fn):
        def wrapper():
            try:
                fn()
            except BaseException as exc:  # surfaced by the assertion below
                errors.append(exc)
        return wrapper

    def optimiser():
        while not done.is_set():
            # hold the snapshot a little so feeding always overlaps a run (carry-over is exercised)
            intercept_next_run(backend, during=lambda job: time.sleep(0.02))
            if backend.optimize_pending() is None:
                del backend._jobs.run
                time.sleep(0.001)

    def reader():
        while not done.is_set():
            backend.statistics()
            snapshot = backend.snapshot()
            assert snapshot.stamps.shape[0] == snapshot.rotations.shape[0] == snapshot.odometry_translations.shape[0]
            assert snapshot.edge_i.shape == snapshot.edge_in_use.shape
            backend.current_pose()

    threads = [threading.Thread(target=guarded(f)) for f in (optimiser, reader)]
    for th in threads:
        th.start()
    try:
        accepted = drive_with_loop_closures(backend, run, every=20, optimise=False)
    finally:
        time.sleep(0.05)
        done.set()
        for th in threads:
            th.join(10)
    assert not errors, errors
    backend.optimize_pending(force=True)
    stats = backend.statistics()
    g = backend.graph_copy()
    assert accepted >= 5 and stats["loop_closures_accepted"] == accepted == stats["loop_closure_edges"]
    assert stats["odometry_edges"] == g.num_vertices - 1 == stats["keyframes"] - 1
    assert stats["optimizations"] >= 2 and stats["optimizations_fatal"] == 0
    assert np.all(np.isfinite(g.translations))
    history = backend.optimization_history()
    assert sum(r["loop_closures_coalesced"] for r in history) == accepted
    assert any(r["keyframes_carried_over"] > 0 for r in history[:-1]), "no run overlapped the feeding"
    assert all(r["wall_seconds"] >= r["seconds"] for r in history)


# ----------------------------------------------------------------------------------------------- files


def test_save_tum_and_g2o_round_trip(tmp_path):
    run = circle_run(70.0, yaw_bias=4e-4, seed=8)
    backend = PoseGraphBackend()
    loop_closing_prefix(run, backend, int(52 * RATE_HZ))
    backend.optimize_pending(force=True)
    stamps, R, t = corrected(backend)
    saved = backend.save(tmp_path / "out")
    assert (saved.g2o_path.name, saved.tum_path.name) == ("graph.g2o", "trajectory.tum")
    rows = np.loadtxt(saved.tum_path, dtype=str)
    assert rows.shape == (stamps.size, 8)
    parsed_ns = [int(s.split(".")[0]) * NS + int(s.split(".")[1]) for s in rows[:, 0]]
    assert parsed_ns == stamps.tolist()
    values = rows[:, 1:].astype(float)
    np.testing.assert_allclose(values[:, :3], t, atol=1e-8)
    np.testing.assert_allclose(Rotation.from_quat(values[:, 3:]).as_matrix(), R, atol=1e-7)

    graph = read_g2o(saved.g2o_path)
    live = backend.graph_copy()
    assert (saved.vertices, saved.edges, saved.edges_in_use) == (live.num_vertices, live.num_edges, live.num_edges)
    assert str(saved) == f"wrote {saved.g2o_path} ({live.num_vertices} vertices, {live.num_edges} edges) and " \
                         f"{saved.tum_path}"
    assert (graph.num_vertices, graph.num_edges) == (live.num_vertices, live.num_edges)
    np.testing.assert_allclose(graph.translations, live.translations, atol=1e-12)
    np.testing.assert_allclose(graph.information, live.information, rtol=1e-12)
    assert graph.fixed.tolist() == live.fixed.tolist()


@pytest.mark.parametrize("change", [
    dict(keyframe_distance_m=0.0, keyframe_angle_rad=0.0, keyframe_interval_s=0.0),
    dict(stamp_tolerance_s=-1e-9),
    dict(odometry_covariance_source="imu"),
    dict(odometry_noise_model="quadratic"),
    dict(odometry_sigma_translation_m=(0.1, 0.0, 0.1)),
    dict(loop_closures_per_optimization=0),
    dict(error_function="huber"),
    dict(epsilon=-1.0),
    dict(relative_epsilon=0.0),
    dict(relative_epsilon=1.5),
    dict(loop_closure_match_window_s=0.01),  # below the tolerance
    dict(odometry_history_max_samples=100),  # below the insertion window's 2000
])
def test_invalid_config_is_refused(change):
    with pytest.raises(PgoError):
        PoseGraphBackend(BackendConfig(**change))


@pytest.mark.parametrize("kernel", ["dcs", "cauchy"])
def test_gated_run_skips_the_plain_rerun_only_where_the_kernel_is_flat(kernel):
    """Nothing rejected and every kernel weight 1 at the robust optimum (DCS, correct closures): the job's result
    is the robust run itself. Cauchy is nowhere flat, so its plain re-optimisation still follows."""
    run = circle_run(120.0, sigma_t=0.002, sigma_r=0.001, seed=3)
    backend = PoseGraphBackend(BackendConfig(robust_kernel=kernel))
    assert drive_with_loop_closures(backend, run, optimise=False) > 0
    robust = []

    def robust_alone_first(job):
        robust.append(Optimizer(backend.config.solver_options()).optimize(job.graph.copy(), job.rotations,
                                                                          job.translations))

    seen = intercept_next_run(backend, during=robust_alone_first)
    assert backend.optimize_pending(force=True) is not None
    (job, result), = seen
    robust_alone = robust[0]
    assert job.gate is not None and job.gate.rejected_indices.size == 0
    robust_chi2 = [it.chi2 for it in robust_alone.iterations]
    if kernel == "dcs":
        assert [it.chi2 for it in result.iterations] == robust_chi2
    else:
        assert [it.chi2 for it in result.iterations][:len(robust_chi2)] == robust_chi2
        assert len(result.iterations) > len(robust_chi2)


# ----------------------------------------------------------------------------------------------- checkpoints


def test_a_version_1_checkpoint_loads_with_its_configuration_translated():
    """Version 1 wrote the configuration with nanosecond fields and the old solver names; version 2 uses the
    parameter names and units. A version 1 file still loads, to the same configuration and state."""
    from pgo_chordal.backend.checkpoint_state import CHECKPOINT_VERSION

    run = circle_run(70.0, yaw_bias=4e-4, seed=9)
    cfg = BackendConfig(seal_delay_s=0.5, robust_delta=3.0, error_function="standard", solver="lm")
    backend = PoseGraphBackend(cfg)
    loop_closing_prefix(run, backend, int(52 * RATE_HZ))
    arrays, meta = backend.checkpoint_state()
    assert meta["version"] == CHECKPOINT_VERSION == 2 and meta["config"]["seal_delay_s"] == 0.5
    old = dict(meta["config"])
    for name in ("keyframe_interval", "seal_delay", "stamp_tolerance", "loop_closure_match_window",
                 "odometry_buffer_duration"):
        old[f"{name}_ns"] = int(round(old.pop(f"{name}_s") * NS))
    old["solver_error"], old["solver_algorithm"] = old.pop("error_function"), old.pop("solver")
    v1 = {**meta, "version": 1, "config": old}
    restored = PoseGraphBackend.from_checkpoint(arrays, v1)
    assert restored.config == cfg and restored.config_differences(v1) == []
    np.testing.assert_array_equal(restored.snapshot().translations, backend.snapshot().translations)
    default_delta = {**v1, "config": {**old, "robust_delta": None}}  # version 1's "kernel default"
    assert PoseGraphBackend.from_checkpoint(arrays, default_delta).config.robust_delta == 0.0
    with pytest.raises(PgoError, match="version 1 or 2"):
        PoseGraphBackend.from_checkpoint(arrays, {**meta, "version": 3})
