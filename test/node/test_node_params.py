"""The node's parameters (generated from the settings dataclasses), config/pgo.yaml, docs/ros_interface.md's
parameter table, the node's bookkeeping and the replay helpers (no DDS)."""

from __future__ import annotations

import random
import re
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import yaml

from pgo_chordal.backend import BackendConfig
from pgo_chordal.backend.bookkeeping import (
    CheckpointSchedule,
    LatencyTracker,
    PathSchedule,
    WarningLimiter,
    diagnostic_values,
    node_statistics,
    percentile,
)
from pgo_chordal.backend.odometry_history import interpolate_pose
from pgo_chordal.cli.replay import DOMAIN_RANGE, ros_environment, trajectory_at
from pgo_chordal.core import se3
from pgo_chordal.core.errors import PgoError, Reason
from pgo_chordal.core.information import DEFAULT_EPSILON, RelativeEpsilon
from pgo_chordal.core.solver import SolverOptions
from pgo_chordal.node.params import PARAMETERS, NodeSettings, parameter_table, settings_from_values

REPO = Path(__file__).resolve().parents[2]
YAML = REPO / "config" / "pgo.yaml"


def yaml_parameters() -> dict:
    return yaml.safe_load(YAML.read_text())["pgo_chordal"]["ros__parameters"]


def test_yaml_lists_every_parameter_with_its_default():
    values = yaml_parameters()
    assert values.pop("use_sim_time") is False  # declared by rclpy itself, listed for completeness
    assert sorted(values) == sorted(p.name for p in PARAMETERS)
    for spec in PARAMETERS:
        assert values[spec.name] == spec.default, spec.name
        # same ROS type: a float default must be written as a float (rclpy types parameters by value)
        assert type(values[spec.name]) is type(spec.default), spec.name


def test_yaml_values_are_the_defaults_of_the_config_dataclasses():
    """Each key of config/pgo.yaml is a field of BackendConfig or NodeSettings, with the field's default as its
    value; every such field is in the yaml."""
    values = {k: v for k, v in yaml_parameters().items() if k != "use_sim_time"}
    defaults = {f.name: f.default for cls in (BackendConfig, NodeSettings) for f in fields(cls) if f.name != "backend"}
    assert sorted(values) == sorted(defaults)
    for name, value in values.items():
        default = defaults[name]
        assert (tuple(value) if isinstance(value, list) else value) == default, name
        assert type(value) is (list if isinstance(default, tuple) else type(default)), name
    assert settings_from_values(values) == NodeSettings() and settings_from_values(values).backend == BackendConfig()


def test_yaml_has_a_comment_before_every_parameter():
    lines = YAML.read_text().splitlines()
    for k, line in enumerate(lines):
        match = re.match(r"^    (\w+):", line)
        if match:
            assert lines[k - 1].strip().startswith("#"), f"no comment above {match[1]}"


def test_every_parameter_has_a_description():
    assert len({p.name for p in PARAMETERS}) == len(PARAMETERS)
    assert all(len(p.description) > 20 for p in PARAMETERS)


def test_settings_convert_seconds_and_keep_the_backend_fields():
    ours = {k: v for k, v in yaml_parameters().items() if k != "use_sim_time"}
    settings = settings_from_values({**ours, "stamp_tolerance_s": 0.02, "keyframe_interval_s": 3,
                                     "error_function": "standard", "solver": "lm", "max_iterations": 7})
    backend = settings.backend
    assert backend.stamp_tolerance_ns == 20_000_000 and backend.keyframe_interval_ns == 3_000_000_000
    assert backend.seal_delay_ns == 1_000_000_000
    assert (backend.error_function, backend.solver, backend.max_iterations) == ("standard", "lm", 7)
    assert backend.keyframe_interval_s == 3.0 and isinstance(backend.keyframe_interval_s, float)
    assert backend.odometry_sigma_translation_m == (0.05, 0.05, 0.02)
    assert isinstance(settings.checkpoint_every_keyframes, int) and isinstance(settings.path_publish_period_s, float)


def test_the_node_defaults_are_the_config_defaults_defined_once():
    assert settings_from_values({}) == NodeSettings()
    assert settings_from_values({}).backend == BackendConfig()
    assert BackendConfig().keyframe_distance_m == 0.3  # the node's tuned value, which stays its behaviour
    # one epsilon rule for the node, the library and pgo-chordal optimize: the relative floor
    assert BackendConfig().epsilon_rule == DEFAULT_EPSILON == SolverOptions().epsilon
    assert isinstance(DEFAULT_EPSILON, RelativeEpsilon)
    assert settings_from_values({"epsilon": 1e-6}).backend.solver_options().epsilon == 1e-6  # the paper's
    assert BackendConfig().solver_options().robust_delta is None  # robust_delta 0: the kernel's default


@pytest.mark.parametrize("bad", [{"log_backend": "files"}, {"solver": "newton"}, {"no_such_parameter": 1},
                                 {"keyframe_distance_m": -1.0}, {"qos_depth": 1000}, {"diagnostics_period_s": 0.0},
                                 {"odometry_sigma_rotation_rad": [0.1, 0.1]}, {"epsilon": -1.0},
                                 {"relative_epsilon": 0.0}, {"epsilon": "abc"}, {"odometry_sigma_translation_m": 0.1}])
def test_invalid_settings_are_refused(bad):
    with pytest.raises(PgoError):
        settings_from_values(bad)


def test_log_backend_switches():
    for name, mcap, rerun in (("none", False, False), ("mcap", True, False), ("rerun", False, True),
                              ("both", True, True)):
        settings = settings_from_values({"log_backend": name})
        assert (settings.log_mcap, settings.log_rerun) == (mcap, rerun)


# -------------------------------------------------------------------------------- bookkeeping
def test_warning_limiter_is_per_key_and_reports_what_it_suppressed():
    limiter = WarningLimiter(5.0)
    assert limiter.check("a", 0.0) == (True, 0)
    assert limiter.check("b", 0.1) == (True, 0)  # another reason is not hidden by the first
    assert limiter.check("a", 1.0) == (False, 0)
    assert limiter.check("a", 2.0) == (False, 0)
    assert limiter.check("a", 5.5) == (True, 2)
    assert limiter.check("a", 6.0) == (False, 0)
    assert WarningLimiter(0.0).check("a", 0.0) == (True, 0)


def test_latency_tracker_records_publication_minus_arrival():
    """Which arrivals a published path covers is the back-end's to say (``OptimizationRun.arrivals``,
    test_backend's coalescing test); the tracker records the differences."""
    tracker = LatencyTracker()
    assert tracker.published([1.0, 2.0], 4.0) == [3.0, 2.0]
    tracker.published([3.0], 3.5)
    summary = tracker.summary()
    assert summary["latency_seconds"] == [3.0, 2.0, 0.5]
    assert summary["latency_ms_p50"] == pytest.approx(2000.0)
    assert summary["latency_ms_p95"] == pytest.approx(1e3 * np.percentile([3.0, 2.0, 0.5], 95))
    assert summary["latency_ms_max"] == pytest.approx(3000.0)
    assert LatencyTracker().summary()["latency_ms_p95"] is None and percentile([], 50) is None


def test_path_schedule_counts_keyframes_not_a_flag():
    """Due when inputs sealed keyframes the last published path did not hold, and the period passed."""
    path = PathSchedule(0.5, keyframes=3)
    assert not path.dirty and path.wait_s(0.0) == 0.5
    path.sealed(1)
    assert path.due(0.0)
    path.published(5, now_s=1.0)  # the snapshot already held a keyframe whose input has not reported it yet
    assert not path.due(2.0)
    path.sealed(1)  # ... which it now does: nothing new to publish
    assert not path.dirty
    path.sealed(1)  # sealed after the snapshot: due once the period has passed
    assert path.dirty and not path.due(1.2) and path.due(1.5) and path.wait_s(1.2) == pytest.approx(0.3)
    assert PathSchedule(0.5, keyframes=0, published=False).due(0.0)  # a resumed graph goes out first


def test_checkpoint_schedule_every_k_keyframes():
    schedule = CheckpointSchedule(40, keyframes=0)
    assert [k for k in range(0, 130) if schedule.due(k)] == [40, 80, 120]
    resumed = CheckpointSchedule(40, keyframes=85)
    assert not resumed.due(85) and resumed.due(121)  # jumped past 120: due, the next at 160
    assert not resumed.due(159) and resumed.due(160)
    assert not any(CheckpointSchedule(0, keyframes=0).due(k) for k in range(100))


def test_statistics_merge_validation_and_backend_reasons():
    backend = {"odometry_rejected_by_reason": {"stamp_not_increasing": 2},
               "loop_closures_rejected_by_reason": {"unmatched_stamp_i": 1, "non_finite": 1},
               "last_seconds": 0.25, "optimization_seconds": [0.25], "config": {}}
    inputs = {"received": {"odometry": 10, "loop_closure": 5},
              "rejected": {"odometry": {"non_finite": 1}, "loop_closure": {"non_finite": 2, "bad_frame_id": 1}},
              "all_zero_covariance": {"loop_closure": 1}, "taken": 15}
    stats = node_statistics(backend, inputs, LatencyTracker().summary(), idle=True)
    assert Reason.UNMATCHED_STAMP_I in stats["loop_closures_rejected_by_reason"]  # one vocabulary: the keys
    assert stats["loop_closures_rejected_by_reason"] == {"bad_frame_id": 1, "non_finite": 3, "unmatched_stamp_i": 1}
    assert stats["loop_closures_rejected"] == 5 and stats["odometry_rejected"] == 3
    assert stats["loop_closures_received"] == 5 and stats["input_messages_taken"] == 15
    assert stats["all_zero_covariances"] == {"odometry": 0, "loop_closure": 1}
    assert stats["last_optimization_ms"] == 250.0 and "config" not in stats
    flat = diagnostic_values(stats)
    assert flat["loop_closures_rejected_by_reason.non_finite"] == "3"
    assert flat["idle"] == "true" and flat["latency_ms_p95"] == ""
    assert float(flat["optimization_seconds_total"]) == 0.25
    assert all(isinstance(v, str) for v in flat.values())


# -------------------------------------------------------------------------------- replay helpers
def test_trajectory_at_is_exact_at_samples_and_slerps_between(rng):
    n = 20
    stamps = np.cumsum(rng.integers(10, 100, n)).astype(np.int64)
    R = se3.exp_so3(rng.normal(scale=0.5, size=(n, 3)))
    t = rng.normal(size=(n, 3))
    inside, R_at, t_at = trajectory_at(stamps, stamps, R, t)
    assert inside.all()
    np.testing.assert_allclose(R_at, R, atol=1e-12)
    np.testing.assert_allclose(t_at, t, atol=1e-12)
    query = np.array([stamps[0] - 1, (stamps[3] + stamps[4]) // 2, stamps[-1] + 5])
    inside, R_at, t_at = trajectory_at(query, stamps, R, t)
    assert inside.tolist() == [False, True, False]
    tau = (query[1] - stamps[3]) / (stamps[4] - stamps[3])
    R_ref, t_ref = interpolate_pose(R[3], t[3], R[4], t[4], tau)
    np.testing.assert_allclose(R_at[0], R_ref, atol=1e-12)
    np.testing.assert_allclose(t_at[0], t_ref, atol=1e-12)


def test_ros_environment_keeps_a_set_domain_and_draws_a_private_one_otherwise():
    env = ros_environment({"ROS_DOMAIN_ID": "42", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert env["ROS_DOMAIN_ID"] == "42" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    drawn = {ros_environment({}, random.Random(seed))["ROS_DOMAIN_ID"] for seed in range(20)}
    assert len(drawn) > 1 and all(DOMAIN_RANGE[0] <= int(d) < DOMAIN_RANGE[1] for d in drawn)
    assert ros_environment({})["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


def test_the_interface_document_lists_every_parameter_with_its_default():
    text = (REPO / "docs" / "ros_interface.md").read_text()
    assert parameter_table() in text, "regenerate docs/ros_interface.md's table with node.params.parameter_table()"
    for spec in PARAMETERS:
        default = str(spec.default).lower() if isinstance(spec.default, bool) else spec.default
        default = '""' if default == "" else default  # (not `or`: a 0.0 default is written 0.0)
        assert f"| `{spec.name}` | `{default}` |" in text, spec.name
