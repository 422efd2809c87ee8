"""msg_adapters: ROS messages <-> library types, covariance conventions, validation reasons."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseWithCovarianceStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker

from msg_adapters.covariance import (
    covariance_to_information,
    information_from_sigmas,
    ros_covariance_to_standard,
    rotate_covariance,
    standard_covariance_to_ros,
)
from msg_adapters.loop_closure import (
    format_loop_closure_frame_id,
    loop_closure_message,
    parse_loop_closure,
    parse_loop_closure_frame_id,
)
from msg_adapters.odometry import odometry_message, odometry_to_pose
from msg_adapters.outputs import (
    MARKER_NAMESPACES,
    diagnostics_message,
    graph_markers,
    ns_to_stamp,
    path_message,
    pose_with_covariance_message,
    stamp_to_ns,
    transform_stamped,
)
from msg_adapters.validation import Reason, validate_covariance
from pgo_chordal.core import se3
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY, EDGE_KIND_OTHER

REPO = Path(__file__).resolve().parents[2]
STAMP_I = 1_700_000_123_045_000_000
STAMP_J = 1_700_000_200_000_000_007


def random_pose(rng) -> tuple[np.ndarray, np.ndarray]:
    return se3.quat_to_rotmat(rng.normal(size=4)), rng.normal(scale=10.0, size=3)


def random_spd(rng, n: int = 6, scale: float = 1e-2) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T / n + 0.1 * np.eye(n))


def round_trip(msg):
    """Through CDR, as a subscriber receives it: proves every field has a type the wire accepts."""
    return deserialize_message(serialize_message(msg), type(msg))


# ------------------------------------------------------------------------------ stamps
@pytest.mark.parametrize("stamp_ns", [0, 1, 999_999_999, 1_000_000_000, STAMP_I, STAMP_J, (2**31 - 1) * 10**9 + 5])
def test_stamp_round_trip_is_exact(stamp_ns):
    stamp = ns_to_stamp(stamp_ns)
    assert 0 <= stamp.nanosec < 10**9
    assert stamp_to_ns(stamp) == stamp_ns
    assert stamp_to_ns(round_trip(stamp)) == stamp_ns


def test_stamp_fields():
    assert ns_to_stamp(STAMP_I) == Time(sec=1_700_000_123, nanosec=45_000_000)
    assert stamp_to_ns(Time(sec=3, nanosec=7)) == 3_000_000_007


# -------------------------------------------------------------------------- covariance
def test_standard_covariance_matches_quaternion_vector_parts_of_sampled_rotations(rng):
    """Sample (t, rot) ~ N(0, C_ros), map rot to q_v with se3: their covariance is ros_covariance_to_standard(C)."""
    sigmas = np.array([0.3, 0.2, 0.1, 0.02, 0.015, 0.01])
    correlation = np.full((6, 6), 0.3) + 0.7 * np.eye(6)
    correlation[0, 5] = correlation[5, 0] = -0.5
    correlation[3, 4] = correlation[4, 3] = 0.6
    cov_ros = correlation * np.outer(sigmas, sigmas)
    samples = rng.multivariate_normal(np.zeros(6), cov_ros, size=200_000)
    q = se3.rotmat_to_quat(se3.exp_so3(samples[:, 3:]))
    standard_samples = np.concatenate([samples[:, :3], q[:, :3]], axis=1)
    sampled = np.cov(standard_samples, rowvar=False)
    predicted = ros_covariance_to_standard(cov_ros.reshape(36).tolist())
    normalise = 1.0 / np.sqrt(np.diag(predicted))
    # compare as correlation-scaled matrices so the tiny rotation block weighs as much as the translation block
    error = np.abs((sampled - predicted) * np.outer(normalise, normalise)).max()
    assert error < 0.015
    wrong_scale = np.abs((sampled - cov_ros) * np.outer(normalise, normalise)).max()
    assert wrong_scale > 1.0  # the un-converted covariance is far off: the test can tell


def test_covariance_conversion_is_row_major_and_scales_rotation_by_one_half():
    ros = np.arange(36, dtype=float)  # deliberately asymmetric: row-major order is observable
    standard = ros_covariance_to_standard(ros)
    assert standard.shape == (6, 6)
    assert standard[0, 1] == 1.0 and standard[1, 0] == 6.0
    assert standard[0, 3] == 3.0 / 2 and standard[3, 0] == 18.0 / 2
    assert standard[3, 4] == 22.0 / 4 and standard[5, 5] == 35.0 / 4
    assert np.array_equal(ros_covariance_to_standard(ros.reshape(6, 6)), standard)


def test_covariance_round_trip_ros_standard_ros(rng):
    cov_ros = random_spd(rng).reshape(36)
    back = standard_covariance_to_ros(ros_covariance_to_standard(cov_ros))
    assert isinstance(back, list) and len(back) == 36
    np.testing.assert_allclose(back, cov_ros, rtol=1e-15, atol=0)


def test_covariance_conversion_batches_and_rejects_bad_shapes(rng):
    batch = np.stack([random_spd(rng) for _ in range(4)])
    np.testing.assert_array_equal(ros_covariance_to_standard(batch)[2], ros_covariance_to_standard(batch[2]))
    with pytest.raises(ValueError, match="shape"):
        ros_covariance_to_standard(np.zeros(35))
    with pytest.raises(ValueError, match="one 6x6"):
        standard_covariance_to_ros(batch)


def test_rotate_covariance_moves_parent_axes_noise_to_body_axes(rng):
    """Noise drawn along the body axes, observed in the parent, comes back as the body covariance."""
    R, _ = random_pose(rng)
    body = random_spd(rng, scale=1e-4)
    delta = rng.multivariate_normal(np.zeros(6), body, size=100_000)
    # body perturbation (dt, dtheta): t + R dt and R exp(dtheta) = exp(R dtheta) R
    parent_translation = delta[:, :3] @ R.T
    parent_rotation = se3.log_so3(R @ se3.exp_so3(delta[:, 3:]) @ R.T)
    parent = np.cov(np.concatenate([parent_translation, parent_rotation], axis=1), rowvar=False)
    np.testing.assert_allclose(rotate_covariance(body, R), parent, atol=0.02 * np.abs(body).max())
    np.testing.assert_allclose(rotate_covariance(rotate_covariance(body, R), R.T), body, atol=1e-18)


def test_information_from_sigmas_inverts_the_converted_diagonal_covariance():
    sigma_xyz, sigma_rpy = np.array([0.1, 0.2, 0.3]), np.array([0.01, 0.02, 0.03])
    expected = np.linalg.inv(ros_covariance_to_standard(np.diag(np.concatenate([sigma_xyz, sigma_rpy]) ** 2)))
    np.testing.assert_allclose(information_from_sigmas(sigma_xyz, sigma_rpy), expected, rtol=1e-12)
    np.testing.assert_allclose(information_from_sigmas(0.1, 0.01), np.diag([100.0] * 3 + [40_000.0] * 3))
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="finite and positive"):
            information_from_sigmas(0.1, [0.01, bad, 0.01])


def test_covariance_to_information_is_the_checked_inverse(rng):
    cov = random_spd(rng)
    information = covariance_to_information(cov)
    np.testing.assert_allclose(information @ cov, np.eye(6), atol=1e-10)
    assert np.array_equal(information, information.T)
    asymmetric = cov.copy()
    asymmetric[0, 1] += 1e-3
    indefinite = cov - 1.5 * np.linalg.eigvalsh(cov)[-1] * np.eye(6)
    with_nan = cov.copy()
    with_nan[2, 2] = math.nan
    for bad, match in ((asymmetric, "not symmetric"), (indefinite, "not positive definite"),
                       (np.zeros((6, 6)), "not positive definite"), (with_nan, "non-finite")):
        with pytest.raises(ValueError, match=match):
            covariance_to_information(bad)


# -------------------------------------------------------------------- odometry round trip
def test_odometry_round_trip(rng):
    R, t = random_pose(rng)
    cov = random_spd(rng)
    msg = round_trip(odometry_message(STAMP_J, R, t, "odom", "base_link", cov))
    sample, result = odometry_to_pose(msg)
    assert result.ok and result.accepted
    assert sample.stamp_ns == STAMP_J and sample.frame_id == "odom" and sample.child_frame_id == "base_link"
    np.testing.assert_allclose(sample.rotation, R, atol=1e-12)
    np.testing.assert_allclose(sample.translation, t, atol=1e-12)
    np.testing.assert_allclose(sample.covariance_standard, cov, rtol=1e-12)


def test_odometry_message_fields_follow_ros_conventions():
    R = se3.exp_so3(np.array([0.0, 0.0, math.pi / 2]))
    cov = np.diag([1.0, 2.0, 3.0, 0.25, 0.5, 1.0])
    msg = odometry_message(STAMP_I, R, [1.0, 2.0, 3.0], "odom", "base_link", cov)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (p.x, p.y, p.z) == (1.0, 2.0, 3.0)
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-15)
    # standard q_v variances are a quarter of the rotation-vector ones
    np.testing.assert_allclose(np.diag(np.reshape(msg.pose.covariance, (6, 6))), [1, 2, 3, 1, 2, 4])
    assert msg.header.stamp == Time(sec=1_700_000_123, nanosec=45_000_000)
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    assert not np.any(odometry_message(0, R, np.zeros(3), "odom", "base_link").pose.covariance)


def test_odometry_with_all_zero_covariance_is_accepted_without_covariance(rng):
    R, t = random_pose(rng)
    sample, result = odometry_to_pose(odometry_message(5, R, t, "odom", "base_link"))
    assert result.reason is Reason.COVARIANCE_ALL_ZERO and result.accepted and not result.ok
    assert sample.covariance_standard is None
    np.testing.assert_allclose(sample.translation, t, atol=1e-12)


# ----------------------------------------------------------------------- validation reasons
def odometry_with(edit) -> Odometry:
    msg = odometry_message(STAMP_J, np.eye(3), np.zeros(3), "odom", "base_link", np.eye(6) * 0.01)
    edit(msg)
    return msg


def set_covariance(msg, cov) -> None:
    msg.pose.covariance = np.asarray(cov, dtype=float).reshape(36)


def covariance_entry(k: int, value: float):
    def edit(msg):
        cov = np.array(msg.pose.covariance)
        cov[k] = value
        msg.pose.covariance = cov
    return edit


SINGULAR = np.diag([0.01, 0.01, 0.0, 0.0, 0.0, 0.01])
ASYMMETRIC = np.eye(6) * 0.01 + np.eye(6, k=5) * 0.001
INDEFINITE = np.diag([0.01, 0.01, 0.01, -0.01, 0.01, 0.01])

VALIDATION_CASES = [
    ("position nan", lambda m: setattr(m.pose.pose.position, "x", math.nan),
     Reason.NON_FINITE, "pose.pose.position.x is nan"),
    ("position -inf", lambda m: setattr(m.pose.pose.position, "z", -math.inf),
     Reason.NON_FINITE, "pose.pose.position.z is -inf"),
    ("orientation inf", lambda m: setattr(m.pose.pose.orientation, "w", math.inf),
     Reason.NON_FINITE, "pose.pose.orientation.w is inf"),
    ("covariance nan", covariance_entry(7, math.nan), Reason.NON_FINITE, "pose.covariance[7] is nan"),
    ("quaternion half norm", lambda m: setattr(m.pose.pose.orientation, "w", 0.5),
     Reason.QUATERNION_NOT_UNIT, "pose.pose.orientation has norm 0.5"),
    ("quaternion zero", lambda m: setattr(m.pose.pose.orientation, "w", 0.0),
     Reason.QUATERNION_NOT_UNIT, "pose.pose.orientation has norm 0"),
    ("quaternion just outside tolerance", lambda m: setattr(m.pose.pose.orientation, "w", 1.002),
     Reason.QUATERNION_NOT_UNIT, "tolerance 0.001"),
    ("covariance asymmetric", lambda m: set_covariance(m, ASYMMETRIC),
     Reason.COVARIANCE_NOT_SYMMETRIC, "pose.covariance is not symmetric: (x, rot_z) = 0.001 but (rot_z, x) = 0"),
    ("covariance indefinite", lambda m: set_covariance(m, INDEFINITE),
     Reason.COVARIANCE_NOT_PSD, "pose.covariance is not positive semi-definite: smallest eigenvalue -0.01"),
    ("covariance all zero", lambda m: set_covariance(m, np.zeros(36)),
     Reason.COVARIANCE_ALL_ZERO, "pose.covariance is all zero"),
    ("stamp nanosec overflow", lambda m: setattr(m.header.stamp, "nanosec", 1_500_000_000),
     Reason.BAD_STAMP, "header.stamp.nanosec = 1500000000"),
]


@pytest.mark.parametrize(("edit", "reason", "detail"), [c[1:] for c in VALIDATION_CASES],
                         ids=[c[0] for c in VALIDATION_CASES])
def test_each_invalid_odometry_gives_its_reason(edit, reason, detail):
    sample, result = odometry_to_pose(odometry_with(edit))
    assert result.reason is reason
    assert detail in result.detail
    assert (sample is not None) == (reason is Reason.COVARIANCE_ALL_ZERO) == result.accepted


def test_quaternion_within_tolerance_is_accepted_and_normalised():
    msg = odometry_with(lambda m: setattr(m.pose.pose.orientation, "w", 1.0005))
    sample, result = odometry_to_pose(msg)
    assert result.ok
    np.testing.assert_allclose(sample.rotation, np.eye(3), atol=1e-15)
    loose_msg = odometry_with(lambda m: setattr(m.pose.pose.orientation, "w", 1.05))
    assert odometry_to_pose(loose_msg)[1].reason is Reason.QUATERNION_NOT_UNIT
    assert odometry_to_pose(loose_msg, quaternion_tolerance=0.1)[1].ok


def test_singular_covariance_is_rejected_only_where_it_must_be_inverted():
    odometry = odometry_with(lambda m: set_covariance(m, SINGULAR))
    sample, result = odometry_to_pose(odometry)
    assert result.ok and sample.covariance_standard is not None
    _, strict = odometry_to_pose(odometry, require_definite=True)
    assert strict.reason is Reason.COVARIANCE_SINGULAR
    loop = loop_closure_message(STAMP_I, STAMP_J, np.eye(3), np.zeros(3), None, "base_link")
    loop.pose.covariance = SINGULAR.reshape(36)
    closure, result = parse_loop_closure(loop)
    assert closure is None and result.reason is Reason.COVARIANCE_SINGULAR
    assert "pose.covariance is singular" in result.detail


def test_validate_covariance_reports_malformed_length():
    assert validate_covariance(np.zeros(35)).reason is Reason.MALFORMED


def test_loop_closure_validation_reasons():
    def message(frame_id: str, stamp_ns: int = STAMP_J) -> PoseWithCovarianceStamped:
        msg = loop_closure_message(STAMP_I, stamp_ns, np.eye(3), np.zeros(3), np.eye(6) * 0.01, "base_link")
        msg.header.frame_id = frame_id
        return msg

    closure, result = parse_loop_closure(message("base_link@1700000123.045"))
    assert closure is None and result.reason is Reason.BAD_FRAME_ID and "1700000123.045'" in result.detail
    _, result = parse_loop_closure(message("odom@1700000123.045000000"), expected_base_frame="base_link")
    assert result.reason is Reason.BAD_FRAME_ID and "expected 'base_link'" in result.detail
    _, result = parse_loop_closure(message("base_link@1700000123.045000000", stamp_ns=STAMP_I))
    assert result.reason is Reason.STAMP_ORDER
    _, result = parse_loop_closure(message("base_link@1700000123.045000000", stamp_ns=STAMP_I - 1))
    assert result.reason is Reason.STAMP_ORDER
    nan_msg = message("base_link@1700000123.045000000")
    nan_msg.pose.pose.orientation.y = math.nan
    _, result = parse_loop_closure(nan_msg)
    assert result.reason is Reason.NON_FINITE and result.detail == "pose.pose.orientation.y is nan"
    assert str(result) == "non_finite: pose.pose.orientation.y is nan"


# ------------------------------------------------------------------------- loop closures
def test_loop_closure_round_trip(rng):
    Ri, ti = random_pose(rng)
    Rj, tj = random_pose(rng)
    R, t = se3.relative(Ri, ti, Rj, tj)
    cov = random_spd(rng)
    msg = round_trip(loop_closure_message(STAMP_I, STAMP_J, R, t, cov, "base_link"))
    assert msg.header.frame_id == "base_link@1700000123.045000000"
    assert stamp_to_ns(msg.header.stamp) == STAMP_J
    closure, result = parse_loop_closure(msg, expected_base_frame="base_link")
    assert result.ok
    assert (closure.stamp_i_ns, closure.stamp_j_ns, closure.base_frame) == (STAMP_I, STAMP_J, "base_link")
    # the measurement composes with X_i to X_j
    Rj2, tj2 = se3.compose(Ri, ti, closure.rotation, closure.translation)
    np.testing.assert_allclose(Rj2, Rj, atol=1e-12)
    np.testing.assert_allclose(tj2, tj, atol=1e-12)
    np.testing.assert_allclose(closure.covariance_standard, cov, rtol=1e-12)


def test_loop_closure_without_covariance_is_accepted_for_the_default():
    msg = loop_closure_message(STAMP_I, STAMP_J, np.eye(3), np.ones(3), None, "base_link")
    closure, result = parse_loop_closure(msg)
    assert result.reason is Reason.COVARIANCE_ALL_ZERO and closure.covariance_standard is None


VALID_FRAME_IDS = [
    ("base_link@1700000123.045000000", "base_link", 1_700_000_123_045_000_000),
    ("base_link@0.000000000", "base_link", 0),
    ("robot1/base_link@5.500000000", "robot1/base_link", 5_500_000_000),
    ("b@0001.000000001", "b", 1_000_000_001),
    ("base_link@2147483647.999999999", "base_link", 2_147_483_647_999_999_999),
]
INVALID_FRAME_IDS = [
    "", "base_link", "base_link@", "@1.000000000", "base_link@1700000123", "base_link@1700000123.",
    "base_link@1700000123.045", "base_link@1700000123.0450000000", "base_link@.045000000",
    "base_link@-1.000000000", "base_link@+1.000000000", "base_link@1.00000000a", "base_link@1e9.000000000",
    "base_link@1.000000000\n", " base_link@1.000000000", "base link@1.000000000", "base_link@ 1.000000000",
    "base_link@1,000000000", "a@b@1.000000000", "base_link@\u0663.000000000", "base_link@1.\u0660\u0660\u0660000000",
    "base_link@2147483648.000000000", "base_link@99999999999.000000000", "base_link@1.000000000@2.000000000",
]


@pytest.mark.parametrize(("frame_id", "base", "stamp_ns"), VALID_FRAME_IDS)
def test_valid_frame_ids_parse(frame_id, base, stamp_ns):
    parsed, result = parse_loop_closure_frame_id(frame_id)
    assert result.ok and parsed == (base, stamp_ns)


@pytest.mark.parametrize("frame_id", INVALID_FRAME_IDS)
def test_invalid_frame_ids_are_rejected_with_bad_frame_id(frame_id):
    parsed, result = parse_loop_closure_frame_id(frame_id)
    assert parsed is None and result.reason is Reason.BAD_FRAME_ID and repr(frame_id) in result.detail


def test_format_frame_id_pads_nanoseconds_and_refuses_what_cannot_be_parsed():
    assert format_loop_closure_frame_id("base_link", 5_000_000_007) == "base_link@5.000000007"
    for base, stamp_ns in (("", 5), ("a@b", 5), ("base link", 5), ("base_link", -1), ("base_link", 2**31 * 10**9)):
        with pytest.raises(ValueError):
            format_loop_closure_frame_id(base, stamp_ns)


# ------------------------------------------------------------------------------- outputs
def test_path_message_contents(rng):
    n = 5
    R = se3.quat_to_rotmat(rng.normal(size=(n, 4)))
    t = rng.normal(size=(n, 3))
    stamps = np.arange(n, dtype=np.int64) * 10**9 + STAMP_I
    msg = round_trip(path_message(stamps, R, t, "map"))
    assert msg.header.frame_id == "map" and stamp_to_ns(msg.header.stamp) == int(stamps[-1])
    assert len(msg.poses) == n
    for k, pose in enumerate(msg.poses):
        assert pose.header.frame_id == "map" and stamp_to_ns(pose.header.stamp) == int(stamps[k])
        p, q = pose.pose.position, pose.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], t[k], atol=0)
        np.testing.assert_allclose(se3.quat_to_rotmat(np.array([q.x, q.y, q.z, q.w])), R[k], atol=1e-12)
    empty = path_message([], np.zeros((0, 3, 3)), np.zeros((0, 3)), "map", header_stamp_ns=42)
    assert empty.poses == [] and stamp_to_ns(empty.header.stamp) == 42
    with pytest.raises(ValueError, match="3 stamps for 5 poses"):
        path_message(stamps[:3], R, t, "map")


def test_pose_with_covariance_and_transform_messages(rng):
    R, t = random_pose(rng)
    cov = random_spd(rng)
    pose = round_trip(pose_with_covariance_message(STAMP_J, R, t, "map", cov))
    assert pose.header.frame_id == "map" and stamp_to_ns(pose.header.stamp) == STAMP_J
    np.testing.assert_allclose(ros_covariance_to_standard(pose.pose.covariance), cov, rtol=1e-12)
    tf = round_trip(transform_stamped(STAMP_J, R, t, "map", "odom"))
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "odom")
    tr, q = tf.transform.translation, tf.transform.rotation
    np.testing.assert_allclose([tr.x, tr.y, tr.z], t, atol=0)
    np.testing.assert_allclose(se3.quat_to_rotmat(np.array([q.x, q.y, q.z, q.w])), R, atol=1e-12)
    assert q.w >= 0


def marker_points(marker) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in marker.points]).reshape(-1, 3)


def test_graph_markers_split_edges_by_kind_and_acceptance(rng):
    R = se3.quat_to_rotmat(rng.normal(size=(5, 4)))
    t = rng.normal(size=(5, 3))
    edge_i = np.array([0, 1, 2, 3, 0, 1, 4])
    edge_j = np.array([1, 2, 3, 4, 3, 4, 0])
    kinds = np.array([EDGE_KIND_ODOMETRY] * 4 + [EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_OTHER])
    accepted = np.array([True, True, True, True, True, False, True])
    array = round_trip(graph_markers(R, t, edge_i, edge_j, kinds, "map", STAMP_J, accepted=accepted))
    markers = {m.ns: m for m in array.markers}
    assert list(markers) == list(MARKER_NAMESPACES)
    for m in array.markers:
        assert m.header.frame_id == "map" and stamp_to_ns(m.header.stamp) == STAMP_J and m.action == Marker.ADD

    def segments(edges):
        return np.stack([t[edge_i[edges]], t[edge_j[edges]]], axis=1).reshape(-1, 3)

    assert markers["keyframes"].type == Marker.SPHERE_LIST
    np.testing.assert_array_equal(marker_points(markers["keyframes"]), t)
    headings = marker_points(markers["keyframe_headings"]).reshape(5, 2, 3)
    np.testing.assert_array_equal(headings[:, 0], t)
    np.testing.assert_allclose(headings[:, 1] - headings[:, 0], 0.4 * R[:, :, 0], atol=1e-12)
    for ns, edges in (("odometry_edges", [0, 1, 2, 3]), ("loop_closure_edges", [4]), ("other_edges", [6]),
                      ("rejected_edges", [5])):
        assert markers[ns].type == Marker.LINE_LIST
        np.testing.assert_array_equal(marker_points(markers[ns]), segments(edges))
    colours = {ns: (m.color.r, m.color.g, m.color.b) for ns, m in markers.items()}
    assert colours["odometry_edges"] != colours["loop_closure_edges"] != colours["rejected_edges"]


def test_graph_markers_delete_empty_namespaces():
    t = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    array = graph_markers(np.stack([np.eye(3)] * 2), t, [0], [1], [EDGE_KIND_ODOMETRY], "map", 0)
    actions = {m.ns: m.action for m in array.markers}
    assert actions == {"keyframes": Marker.ADD, "keyframe_headings": Marker.ADD, "odometry_edges": Marker.ADD,
                       "loop_closure_edges": Marker.DELETE, "other_edges": Marker.DELETE,
                       "rejected_edges": Marker.DELETE}
    with pytest.raises(ValueError, match="one entry per edge"):
        graph_markers(np.stack([np.eye(3)] * 2), t, [0], [1, 0], [EDGE_KIND_ODOMETRY], "map", 0)


def test_diagnostics_message_contents():
    msg = round_trip(diagnostics_message(STAMP_J, "pgo_chordal", 1, "loop closures rejected",
                                         {"keyframes": 12, "chi2": 3.5, "solver": "gauss_newton"}, "cpu0"))
    assert stamp_to_ns(msg.header.stamp) == STAMP_J and len(msg.status) == 1
    status = msg.status[0]
    assert status.level == b"\x01" and status.name == "pgo_chordal" and status.message == "loop closures rejected"
    assert status.hardware_id == "cpu0"
    assert [(kv.key, kv.value) for kv in status.values] == [("keyframes", "12"), ("chi2", "3.5"),
                                                           ("solver", "gauss_newton")]
    assert diagnostics_message(0, "x", b"\x02", "", {}).status[0].level == b"\x02"
    for bad in (4, -1, b"\x07"):
        with pytest.raises(ValueError, match="0..3"):
            diagnostics_message(0, "x", bad, "", {})


def test_importing_the_package_loads_no_message_modules():
    code = "import sys, msg_adapters; print(any(m.endswith('.msg') for m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


# -------------------------------------------------------------------- property tests
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
stamps = st.integers(min_value=0, max_value=(2**31 - 1) * 10**9 + 999_999_999)


@st.composite
def poses(draw):
    q = np.array(draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return se3.quat_to_rotmat(q), np.array(draw(st.lists(finite, min_size=3, max_size=3)))


@st.composite
def covariances(draw):
    a = np.array(draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=36, max_size=36))).reshape(6, 6)
    return a @ a.T + 1e-3 * np.eye(6)


@settings(max_examples=60, deadline=None)
@given(poses(), covariances(), stamps)
def test_property_odometry_round_trip(pose, cov, stamp_ns):
    R, t = pose
    sample, result = odometry_to_pose(round_trip(odometry_message(stamp_ns, R, t, "odom", "base_link", cov)))
    assert result.ok and sample.stamp_ns == stamp_ns
    np.testing.assert_allclose(sample.rotation, R, atol=1e-12)
    np.testing.assert_allclose(sample.translation, t, rtol=1e-15, atol=0)
    np.testing.assert_allclose(sample.covariance_standard, cov, rtol=1e-12, atol=1e-15)


@settings(max_examples=60, deadline=None)
@given(poses(), covariances(), stamps, st.integers(min_value=1, max_value=10**12),
       st.from_regex(r"[A-Za-z0-9_/]{1,20}", fullmatch=True))
def test_property_loop_closure_round_trip(pose, cov, stamp_i_ns, gap_ns, base):
    R, t = pose
    stamp_j_ns = stamp_i_ns + gap_ns
    if stamp_j_ns // 10**9 > 2**31 - 1:
        stamp_i_ns, stamp_j_ns = stamp_i_ns - gap_ns, stamp_i_ns
    msg = round_trip(loop_closure_message(stamp_i_ns, stamp_j_ns, R, t, cov, base))
    closure, result = parse_loop_closure(msg, expected_base_frame=base)
    assert result.ok
    assert (closure.stamp_i_ns, closure.stamp_j_ns, closure.base_frame) == (stamp_i_ns, stamp_j_ns, base)
    np.testing.assert_allclose(closure.rotation, R, atol=1e-12)
    np.testing.assert_allclose(closure.translation, t, rtol=1e-15, atol=0)
    np.testing.assert_allclose(closure.covariance_standard, cov, rtol=1e-12, atol=1e-15)


frame_id_pieces = st.one_of(st.text(max_size=30), st.sampled_from(["@", ".", "0", "9", "000000000", "\n", " "]),
                            st.from_regex(r"[a-z_]{1,8}@[0-9]{0,12}\.[0-9]{0,11}", fullmatch=True))


@settings(max_examples=300, deadline=None)
@given(st.lists(frame_id_pieces, max_size=4).map("".join))
def test_property_any_frame_id_parses_or_gives_a_reason(frame_id):
    parsed, result = parse_loop_closure_frame_id(frame_id)
    if parsed is None:
        assert result.reason is Reason.BAD_FRAME_ID
        return
    assert result.ok
    base, stamp_ns = parsed
    # what parses is re-formatted to the canonical form, which parses to the same value
    assert parse_loop_closure_frame_id(format_loop_closure_frame_id(base, stamp_ns))[0] == parsed
    assert frame_id.endswith(f"@{stamp_ns // 10**9}.{stamp_ns % 10**9:09d}".split("@")[1][-9:])
    assert frame_id.rpartition("@")[0] == base


any_float = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=150, deadline=None)
@given(st.lists(any_float, min_size=7, max_size=7), st.lists(any_float, min_size=36, max_size=36),
       st.one_of(st.text(max_size=40), st.just("base_link@1.000000000")), st.integers(0, 2**32 - 1))
def test_property_any_loop_closure_message_gives_a_result_never_an_exception(pose_values, cov, frame_id, nanosec):
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame_id
    msg.header.stamp = Time(sec=5, nanosec=nanosec)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z, q.x, q.y, q.z, q.w = pose_values
    msg.pose.covariance = np.array(cov)
    closure, result = parse_loop_closure(msg)
    assert (closure is None) != result.accepted
    if closure is not None:
        assert np.all(np.isfinite(closure.rotation)) and np.all(np.isfinite(closure.translation))
