"""Simulator (pgo_chordal.sim.simulator), the sample bags (make-bag) and g2o-to-bag."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, dataset_path
from scipy.stats import chi2

from msg_adapters.bag import BagWriter, bag_topics, deserialize, read_bag
from msg_adapters.loop_closure import parse_loop_closure
from msg_adapters.odometry import odometry_to_pose
from pgo_chordal.cli.g2o_to_bag import g2o_to_bag, invert_measurements, node_parameters
from pgo_chordal.cli.make_bag import SAMPLE_BAGS, write_run_bag
from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, PoseGraph
from pgo_chordal.core.noise import TABLE_I, noise_covariance_rotation_vector
from pgo_chordal.io.g2o import read_g2o
from pgo_chordal.sim.simulator import (
    TINY_CONFIG,
    SimConfig,
    SimNoise,
    graph_from_run,
    sim_noise,
    simulate,
    to_standard_covariance,
)

MAX_BAGS_BYTES = 5_000_000


@pytest.fixture(scope="module")
def run():
    """The default garage drive (the one of bags/garage_sim.mcap, other seed)."""
    return simulate(SimConfig(), seed=3)


def _standard_errors(ZR, Zt, Ri, ti, Rj, tj) -> np.ndarray:
    """g2o's ``t2v_quat(Z^-1 X_i^-1 X_j)`` per edge."""
    PR, Pt = se3.relative(Ri, ti, Rj, tj)
    return se3.t2v_quat(*se3.relative(ZR, Zt, PR, Pt))


def _right_errors(R_ref, t_ref, R, t) -> np.ndarray:
    """``(dt, dw)`` with ``(R, t) = (R_ref, t_ref) (exp(dw), dt)``."""
    ER, Et = se3.relative(R_ref, t_ref, R, t)
    return np.concatenate([Et, se3.log_so3(ER)], axis=-1)


# ----------------------------------------------------------------------------- determinism
def test_same_seed_same_run_other_seed_other_run():
    a, b, c = simulate(TINY_CONFIG, 11), simulate(TINY_CONFIG, 11), simulate(TINY_CONFIG, 12)
    for name in ("stamps_ns", "gt_R", "gt_t", "odom_R", "odom_t", "keyframe_indices"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ("index_i", "index_j", "stamp_i_ns", "stamp_j_ns", "R", "t", "covariance_standard"):
        np.testing.assert_array_equal(getattr(a.loop_closures, name), getattr(b.loop_closures, name))
    np.testing.assert_array_equal(a.gt_t, c.gt_t)  # the world does not depend on the seed ...
    assert not np.allclose(a.odom_t, c.odom_t)  # ... the noise does


def test_same_run_gives_byte_identical_bag(tmp_path):
    paths = [tmp_path / run_name / "bag.mcap" for run_name in ("a", "b")]
    for path in paths:
        write_run_bag(simulate(TINY_CONFIG, 5), path)
    assert paths[0].read_bytes() == paths[1].read_bytes()


# Regenerated bags against the committed ones, by decoded values. make-bag pins numpy's and OpenBLAS's code
# paths, so on any x86-64 CPU the values should be equal; the tolerance covers what pinning cannot (a libm
# or package version that rounds otherwise): differences from rounding stay near 1e-11 (the unpinned Intel
# vs AMD difference), anything above the tolerance is a change of the simulator or of the writer.
BAG_VALUE_RTOL = 1e-9
BAG_VALUE_ATOL = 1e-9  # metres, quaternion components, covariance entries


def _decoded_messages(path: Path) -> list[tuple[tuple, np.ndarray]]:
    """Per message (topic, log stamp, every non-float field) and the float fields, decoded by ``rosbags``."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    out = []
    for m in read_bag(path):
        exact, floats = [m.topic, m.stamp_ns], []
        _flatten(store.deserialize_cdr(m.data, m.type_name), exact, floats)
        out.append((tuple(exact), np.asarray(floats, dtype=float)))
    return out


def _flatten(value, exact: list, floats: list) -> None:
    if isinstance(value, float):
        floats.append(value)
    elif isinstance(value, np.ndarray):
        (floats if value.dtype.kind == "f" else exact).extend(value.ravel().tolist())
    elif hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            _flatten(getattr(value, name), exact, floats)
    elif isinstance(value, list | tuple):
        for item in value:
            _flatten(item, exact, floats)
    else:
        exact.append(value)


def _metadata_records(path: Path) -> dict[str, dict[str, str]]:
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        return {record.name: dict(record.metadata) for record in make_reader(stream).iter_metadata()}


def _bag_differences(committed: Path, fresh: Path) -> list[str]:
    """What differs beyond the tolerance, one short line each (never the messages themselves)."""
    a, b = _decoded_messages(committed), _decoded_messages(fresh)
    if len(a) != len(b):
        return [f"{committed.name}: {len(a)} messages committed, {len(b)} regenerated"]
    problems, worst = [], 0.0
    meta_a, meta_b = _metadata_records(committed), _metadata_records(fresh)
    if meta_a != meta_b:
        problems.append(f"{committed.name}: metadata records {sorted(meta_a)} committed, {sorted(meta_b)} regenerated"
                        + ("" if sorted(meta_a) != sorted(meta_b) else " (same names, other values)"))
    for k, ((exact_a, floats_a), (exact_b, floats_b)) in enumerate(zip(a, b)):
        if exact_a != exact_b or floats_a.shape != floats_b.shape:
            problems.append(f"{committed.name} message {k}: topic/stamp/frames/layout differ ({exact_a[:2]})")
        elif not np.allclose(floats_b, floats_a, rtol=BAG_VALUE_RTOL, atol=BAG_VALUE_ATOL):
            worst = max(worst, float(np.max(np.abs(floats_b - floats_a))))
            problems.append(f"{committed.name} message {k} ({exact_a[0]} at {exact_a[1]} ns): max diff {worst:.3g}")
    return problems[:5] + ([f"... {len(problems) - 5} more"] if len(problems) > 5 else [])


def test_make_bag_is_reproducible_small_and_matches_committed_bags(tmp_path):
    outs = [tmp_path / "first", tmp_path / "second"]
    for out in outs:  # separate processes: nothing may depend on process state (CDR padding, hashing, time)
        subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "make-bag", "--out", str(out)], cwd=REPO,
                       check=True, capture_output=True)
    names = sorted(SAMPLE_BAGS)
    assert sorted(p.name for p in outs[0].iterdir()) == names
    for name in names:  # one machine, one process set-up: the same bytes
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    assert sum((outs[0] / n).stat().st_size for n in names) < MAX_BAGS_BYTES
    committed = REPO / "bags"
    assert sum(p.stat().st_size for p in committed.iterdir() if p.is_file()) < MAX_BAGS_BYTES
    problems = [line for name in names for line in _bag_differences(committed / name, outs[0] / name)]
    assert not problems, "\n".join(problems)


def test_bag_comparison_sees_a_change_beyond_the_tolerance(tmp_path):
    """The committed-bag check fails on a real change (one odometry pose 1e-6 m off) and passes on a copy."""
    source = REPO / "bags" / "garage_tiny.mcap"
    messages = list(read_bag(source))
    odom = next(k for k, m in enumerate(messages) if m.topic == "/odom" and k > 100)
    shifted = tmp_path / source.name  # the rosbag2 metadata record names the file
    with BagWriter(shifted) as bag:
        for name, data in _metadata_records(source).items():
            if name != "rosbag2":  # the writer's own
                bag.add_metadata(name, data)
        for topic, type_name in bag_topics(source).items():
            bag.register_topic(topic, type_name)
        for k, m in enumerate(messages):
            msg = deserialize(m)
            if k == odom:
                msg.pose.pose.position.x += 1e-6
            bag.write(m.topic, msg, m.stamp_ns)
    assert _bag_differences(source, source) == []
    problems = _bag_differences(source, shifted)
    assert len(problems) == 1 and f"message {odom} (/odom" in problems[0] and "1e-06" in problems[0]


# ----------------------------------------------------------------------------- the world
def test_several_levels_joined_by_ramps(run):
    z = run.gt_t[:, 2]
    h = run.config.level_height
    assert np.ptp(z) == pytest.approx(h * (run.config.num_levels - 1), abs=1e-6)
    for level in range(run.config.num_levels):
        assert np.mean(np.abs(z - level * h) < 0.05) > 0.1  # a real share of the drive on every floor
    on_ramp = (np.abs(z - np.round(z / h) * h) > 0.5)
    assert on_ramp.mean() > 0.02
    pitch = se3.rotmat_to_euler(run.gt_R)[:, 1]
    assert np.max(np.abs(pitch[on_ramp])) > 0.1  # climbing tilts the body


def test_smooth_trajectory_within_speed_limits(run):
    dt = 1.0 / run.config.rate_hz
    assert np.all(np.diff(run.stamps_ns) == int(1e9 * dt))
    velocity = np.diff(run.gt_t, axis=0) / dt
    speed = np.linalg.norm(velocity, axis=1)
    assert speed.max() <= run.config.max_speed * 1.01
    acceleration = np.linalg.norm(np.diff(velocity, axis=0), axis=1) / dt
    limit = np.hypot(run.config.max_lateral_acceleration, run.config.max_acceleration)
    assert acceleration.max() < 1.1 * limit  # no jumps, not even starting and stopping
    body_x = run.gt_R[1:, :, 0]  # heading follows the direction of motion
    moving = speed > 0.5
    cos = np.einsum("ni,ni->n", body_x[moving], velocity[moving]) / speed[moving]
    assert cos.min() > 0.99
    np.testing.assert_allclose(run.gt_R[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(run.odom_t[0], 0.0, atol=1e-12)


def test_keyframes_about_one_metre_apart(run):
    gaps = np.diff(run.distance[run.keyframe_indices])
    assert gaps.min() >= run.config.keyframe_spacing - 1e-9
    assert gaps.max() <= run.config.keyframe_spacing + run.config.nominal_step_length + 1e-9
    assert 300 <= run.keyframe_indices.size <= 1000


# ----------------------------------------------------------------------------- odometry noise
def test_odometry_noise_matches_configured_covariance(run):
    true_steps = se3.relative(run.gt_R[:-1], run.gt_t[:-1], run.gt_R[1:], run.gt_t[1:])
    odom_steps = se3.relative(run.odom_R[:-1], run.odom_t[:-1], run.odom_R[1:], run.odom_t[1:])
    errors = _right_errors(*true_steps, *odom_steps)
    n = errors.shape[0]
    configured = run.config.noise.step_covariance
    sigma = np.sqrt(np.diag(configured))
    np.testing.assert_array_less(np.abs(errors.mean(axis=0)), 5 * sigma / np.sqrt(n))
    measured = np.cov(errors, rowvar=False)
    # each variance within 5 standard errors (sqrt(2/n) relative), off-diagonal correlations near 0
    np.testing.assert_allclose(np.diag(measured), np.diag(configured), rtol=5 * np.sqrt(2 / n))
    correlation = measured / np.sqrt(np.outer(np.diag(measured), np.diag(measured)))
    assert np.max(np.abs(correlation - np.eye(6))) < 5 / np.sqrt(n)
    np.testing.assert_allclose(run.odom_step_covariance, to_standard_covariance(configured))


def test_published_odometry_covariance_differences_are_step_covariances(run):
    C = run.odom_pose_covariance
    assert C.shape == (run.num_samples, 6, 6)
    np.testing.assert_array_equal(C[0], 0.0)
    k = np.arange(0, run.num_samples - 1, 97)
    B = np.zeros((k.size, 6, 6))
    B[:, :3, :3] = B[:, 3:, 3:] = np.swapaxes(run.odom_R[k], 1, 2)
    steps = B @ (C[k + 1] - C[k]) @ np.swapaxes(B, 1, 2)
    np.testing.assert_allclose(steps, np.broadcast_to(run.odom_step_covariance, steps.shape),
                               atol=1e-9 * np.abs(run.odom_step_covariance).max())
    # over many steps the rotated sum stays on the order of steps x step covariance (a random walk)
    total = np.trace(C[-1])
    assert total == pytest.approx((run.num_samples - 1) * np.trace(run.odom_step_covariance), rel=1e-9)


def test_drift_grows_with_distance():
    checkpoints = [0.1, 0.4, 1.0]
    squared = []
    for seed in range(8):
        r = simulate(TINY_CONFIG, seed)
        at = [int(c * (r.num_samples - 1)) for c in checkpoints]
        squared.append(np.sum((r.odom_t[at] - r.gt_t[at]) ** 2, axis=1))
    rms = np.sqrt(np.mean(squared, axis=0))
    assert rms[0] < rms[1] < rms[2]
    assert rms[2] > 3 * rms[0]


def test_table_i_presets_scale_per_keyframe():
    config = SimConfig().with_noise("3B")
    table = noise_covariance_rotation_vector(TABLE_I["3B"])
    np.testing.assert_allclose(config.noise.loop_covariance, table)
    ratio = config.nominal_step_length / config.keyframe_spacing
    np.testing.assert_allclose(config.noise.step_covariance, table * ratio)
    with pytest.raises(ValueError, match="unknown noise preset"):
        sim_noise("4C")


def test_noise_free_axes_stay_noise_free():
    """A singular covariance (here: no z, roll or pitch noise) is sampled exactly on its support."""
    noise = SimNoise.from_sigmas("planar", (0.01, 0.01, 0.0), (0.0, 0.0, 0.002), (0.05, 0.05, 0.0), (0.0, 0.0, 0.01))
    r = simulate(replace(TINY_CONFIG, noise=noise), seed=2)
    true_steps = se3.relative(r.gt_R[:-1], r.gt_t[:-1], r.gt_R[1:], r.gt_t[1:])
    odom_steps = se3.relative(r.odom_R[:-1], r.odom_t[:-1], r.odom_R[1:], r.odom_t[1:])
    errors = _right_errors(*true_steps, *odom_steps)
    np.testing.assert_allclose(errors[:, [2, 3, 4]], 0.0, atol=1e-9)
    np.testing.assert_allclose(errors.std(axis=0)[[0, 1, 5]], [0.01, 0.01, 0.002], rtol=0.15)


# ----------------------------------------------------------------------------- loop closures
def test_loop_closures_are_true_revisits(run):
    lc = run.loop_closures
    cfg = run.config
    assert 20 <= len(lc) <= 100
    assert np.all(lc.index_i < lc.index_j)
    np.testing.assert_array_equal(lc.stamp_i_ns, run.stamps_ns[lc.index_i])
    np.testing.assert_array_equal(lc.stamp_j_ns, run.stamps_ns[lc.index_j])
    assert np.all(lc.stamp_j_ns - lc.stamp_i_ns >= cfg.loop_min_time_gap_s * 1e9)
    gt_distance = np.linalg.norm(run.gt_t[lc.index_j] - run.gt_t[lc.index_i], axis=1)
    assert np.all(gt_distance < cfg.loop_radius)
    assert np.all(np.isin(lc.index_i, run.keyframe_indices)) and np.all(np.isin(lc.index_j, run.keyframe_indices))
    assert np.all(np.diff(lc.stamp_j_ns) >= cfg.loop_min_interval_s * 1e9)
    np.testing.assert_array_equal(lc.publish_stamp_ns, lc.stamp_j_ns + int(cfg.loop_latency_s * 1e9))
    # measurement = true relative pose + noise of the stated covariance
    e = _standard_errors(lc.R, lc.t, run.gt_R[lc.index_i], run.gt_t[lc.index_i],
                         run.gt_R[lc.index_j], run.gt_t[lc.index_j])
    information = np.linalg.inv(lc.covariance_standard)
    per_edge = np.einsum("mi,mij,mj->m", e, information, e)
    assert per_edge.max() < chi2.ppf(1 - 1e-6, 6)
    assert abs(per_edge.mean() - 6) < 5 * np.sqrt(12 / len(lc))


def test_keyframe_graph_is_consistent_with_ground_truth(run):
    """At the ground truth every edge's chi2 is chi-square(6): the information is right."""
    sg = graph_from_run(run)
    g = sg.graph
    kinds = g.edge_kinds
    assert g.num_vertices == run.keyframe_indices.size
    assert np.sum(kinds == EDGE_KIND_ODOMETRY) == g.num_vertices - 1
    assert np.sum(kinds == EDGE_KIND_LOOP_CLOSURE) == len(run.loop_closures)
    np.testing.assert_array_equal(g.translations, run.odom_t[run.keyframe_indices])
    e = _standard_errors(g.measurement_rotations, g.measurement_translations, sg.gt_R[g.edge_i], sg.gt_t[g.edge_i],
                         sg.gt_R[g.edge_j], sg.gt_t[g.edge_j])
    per_edge = np.einsum("mi,mij,mj->m", e, g.information, e)
    for kind in (EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE):
        values = per_edge[kinds == kind]
        assert abs(values.mean() - 6) < 5 * np.sqrt(12 / values.size), kind


# ----------------------------------------------------------------------------- g2o-to-bag
def test_inverted_measurement_covariance_matches_monte_carlo(rng):
    R = se3.exp_so3(np.array([0.3, -0.5, 1.1]))
    t = np.array([2.0, -1.0, 0.5])
    cov_rv = np.diag([0.01, 0.02, 0.005, 1e-4, 4e-4, 9e-4])
    samples = 200_000
    xi = rng.standard_normal((samples, 6)) @ np.linalg.cholesky(cov_rv).T
    noisy = se3.compose(R, t, se3.exp_so3(xi[:, 3:]), xi[:, :3])
    Ri, ti, cov_inv_std = invert_measurements(R[None], t[None], to_standard_covariance(cov_rv)[None])
    errors = _right_errors(Ri[0], ti[0], *se3.inverse(*noisy))
    measured = to_standard_covariance(np.cov(errors, rowvar=False))
    np.testing.assert_allclose(se3.compose(R, t, Ri[0], ti[0])[1], 0.0, atol=1e-12)
    scale = np.sqrt(np.outer(np.diag(measured), np.diag(measured)))
    assert np.max(np.abs(measured - cov_inv_std[0]) / scale) < 0.03


def _graph_from_bag(path: Path, stamps_to_ids):
    """Edges ``(i, j, R, t, information)`` rebuilt from a bag's /odom and /loop_closure messages."""
    odometry, loops = [], []
    for message in read_bag(path):
        if message.topic == "/odom":
            sample, result = odometry_to_pose(deserialize(message))
            assert sample is not None, result
            odometry.append(sample)
        elif message.topic == "/loop_closure":
            closure, result = parse_loop_closure(deserialize(message))
            assert closure is not None, result
            loops.append(closure)
    edges = []
    for a, b in zip(odometry[:-1], odometry[1:]):
        cov_a = np.zeros((6, 6)) if a.covariance_standard is None else a.covariance_standard
        R, t = se3.relative(a.rotation, a.translation, b.rotation, b.translation)
        B = np.kron(np.eye(2), a.rotation.T)  # odom axes -> the frame of a, where the edge lives
        edges.append((stamps_to_ids[a.stamp_ns], stamps_to_ids[b.stamp_ns], R, t,
                      np.linalg.inv(B @ (b.covariance_standard - cov_a) @ B.T)))
    for c in loops:
        edges.append((stamps_to_ids[c.stamp_i_ns], stamps_to_ids[c.stamp_j_ns], c.rotation, c.translation,
                      np.linalg.inv(c.covariance_standard)))
    return odometry, edges


def test_g2o_to_bag_round_trip_tiny_grid(tmp_path):
    graph = read_g2o(dataset_path("tinyGrid3D"))
    bag = tmp_path / "tiny.mcap"
    rate = 4.0
    count = g2o_to_bag(graph, bag, rate_hz=rate, ground_truth=graph)
    assert count == 2 * graph.num_vertices + (graph.num_edges - graph.num_vertices + 1)
    assert bag_topics(bag) == {"/odom": "nav_msgs/msg/Odometry", "/ground_truth": "nav_msgs/msg/Odometry",
                               "/loop_closure": "geometry_msgs/msg/PoseWithCovarianceStamped"}
    ids = graph.ids
    order = np.argsort(ids)
    stamps = {1_700_000_000 * 10**9 + int(round(k * 1e9 / rate)): int(ids[v]) for k, v in enumerate(order)}
    odometry, rebuilt = _graph_from_bag(bag, stamps)
    np.testing.assert_allclose(odometry[0].translation, graph.translations[order[0]], atol=1e-12)

    remaining = list(range(graph.num_edges))
    for i, j, R, t, info in rebuilt:
        matches = [k for k in remaining if {int(ids[graph.edge_i[k]]), int(ids[graph.edge_j[k]])} == {i, j}]
        assert matches, (i, j)
        k = matches[0]
        remaining.remove(k)
        ZR, Zt, Z_info = graph.measurement_rotations[k], graph.measurement_translations[k], graph.information[k]
        if int(ids[graph.edge_i[k]]) != i:  # stored backwards in the file: the bag has the inverse
            R, t, cov = invert_measurements(R[None], t[None], np.linalg.inv(info)[None])
            R, t, info = R[0], t[0], np.linalg.inv(cov[0])
        np.testing.assert_allclose(R, ZR, atol=1e-9)
        np.testing.assert_allclose(t, Zt, atol=1e-9)
        np.testing.assert_allclose(info, Z_info, rtol=1e-9, atol=1e-9 * np.abs(Z_info).max())
    assert remaining == []


@pytest.mark.parametrize("closures_first", [False, True], ids=["odometry first", "loop closures first"])
def test_a_g2o_bag_is_taken_whole_under_its_node_parameters_whatever_the_speed_of_its_steps(tmp_path, closures_first):
    """sphere2500 (a file we did not make) at 10 vertices/s has odometry steps the node's defaults take for
    discontinuities; under the bag's node parameters every message is taken, every vertex is a keyframe and
    the back-end ends at the file's chordal optimum. Also with its 2 450 loop closures all taken before any
    odometry (what an unpaced replay's executor comes near: the closures' stream ahead of the odometry's):
    all are held and placed."""
    from pgo_chordal.backend import BackendConfig, PoseGraphBackend
    from pgo_chordal.backend.parameters import from_values
    from pgo_chordal.core.solver import Optimizer, SolverOptions

    graph = read_g2o(dataset_path("sphere2500"))
    rate = 10.0
    bag = tmp_path / "sphere.mcap"
    g2o_to_bag(graph, bag, rate_hz=rate)
    odometry, closures = [], []
    for message in read_bag(bag):
        if message.topic == "/odom":
            odometry.append(odometry_to_pose(deserialize(message))[0])
        elif message.topic == "/loop_closure":
            closures.append(parse_loop_closure(deserialize(message))[0])
    assert len(odometry) == graph.num_vertices and len(closures) == graph.num_edges - graph.num_vertices + 1

    def taken(config: BackendConfig) -> tuple[dict, PoseGraph]:
        backend = PoseGraphBackend(config)

        def feed_odometry():
            for sample in odometry:
                backend.add_odometry(sample.stamp_ns, sample.rotation, sample.translation,
                                     sample.covariance_standard)

        if not closures_first:
            feed_odometry()
        for closure in closures:
            backend.add_loop_closure(closure.stamp_i_ns, closure.stamp_j_ns, closure.rotation, closure.translation,
                                     closure.covariance_standard)
        if closures_first:
            assert backend.statistics()["loop_closures_held"] == len(closures)
            feed_odometry()
        backend.optimize_pending(force=True)
        return backend.statistics(), backend.graph_copy()

    defaults, _ = taken(BackendConfig())
    assert defaults["odometry_rejected"] > 0  # what the bag's parameters are for
    stats, ours = taken(from_values(BackendConfig, node_parameters(rate)))
    assert stats["odometry_rejected"] == 0 and stats["loop_closures_rejected"] == 0
    assert stats["keyframes"] == graph.num_vertices and stats["odometry_segments"] == 1
    options = SolverOptions(error="chordal", relative_chi2_tolerance=1e-12, max_iterations=50)
    file_optimum = Optimizer(options).optimize(graph).final_error_chi2
    assert Optimizer(options).optimize(ours).final_error_chi2 == pytest.approx(file_optimum, rel=1e-6)


def test_g2o_to_bag_needs_the_odometry_chain(tmp_path):
    graph = PoseGraph()
    for k in range(3):
        graph.add_vertex(k, np.eye(3), np.array([k, 0.0, 0.0]))
    graph.add_edge(0, 1, np.eye(3), np.array([1.0, 0, 0]), np.eye(6))
    graph.add_edge(0, 2, np.eye(3), np.array([2.0, 0, 0]), np.eye(6))
    with pytest.raises(PgoError, match="no odometry edge 1 -> 2"):
        g2o_to_bag(graph, tmp_path / "x.mcap")
    gappy = PoseGraph()
    gappy.add_vertex(0, np.eye(3), np.zeros(3))
    gappy.add_vertex(5, np.eye(3), np.zeros(3))
    with pytest.raises(PgoError, match="consecutive"):
        g2o_to_bag(gappy, tmp_path / "y.mcap")


def test_g2o_to_bag_command(tmp_path):
    out = tmp_path / "cmd.mcap"
    done = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "g2o-to-bag",
                           str(dataset_path("tinyGrid3D")), str(out), "--rate", "5"],
                          cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert sum(1 for m in read_bag(out) if m.topic == "/odom") == 9
    missing = subprocess.run([sys.executable, "-m", "pgo_chordal.cli", "g2o-to-bag", str(tmp_path / "none.g2o"),
                              str(tmp_path / "z.mcap")], cwd=REPO, capture_output=True, text=True)
    assert missing.returncode == 1 and "none.g2o" in missing.stderr
