"""Every back-end setting is checked in one place (BackendConfig.validate): type, finite, bounds, choices, the
relations between settings; the error names the parameter and what it may be (pgo_chordal.backend.parameters)."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest

from pgo_chordal.backend import BackendConfig, PoseGraphBackend
from pgo_chordal.backend.parameters import from_values, parameter_specs
from pgo_chordal.core.errors import PgoError

SPECS = {spec.name: spec for spec in parameter_specs(BackendConfig)}
FLOATS = [s.name for s in SPECS.values() if s.kind is float and not isinstance(s.default, list)]
LISTS = [s.name for s in SPECS.values() if isinstance(s.default, list)]


def refused(**change) -> PgoError:
    with pytest.raises(PgoError) as info:
        PoseGraphBackend(BackendConfig(**change))
    return info.value


def test_every_field_is_a_parameter_with_its_allowed_values():
    assert {f.name for f in fields(BackendConfig)} == set(SPECS)
    assert SPECS["max_iterations"].allowed == "an integer >= 1"
    assert SPECS["gate_quantile"].allowed == "a finite number in (0, 1)"
    assert SPECS["keyframe_distance_m"].allowed == "a finite number >= 0"
    assert SPECS["odometry_sigma_translation_m"].allowed == "a list of 3 finite numbers, each > 0"
    BackendConfig().validate()


@pytest.mark.parametrize("name", FLOATS)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_float_that_is_not_finite_is_refused_naming_the_parameter(name, value):
    """``keyframe_distance_m:=.nan`` used to disable the threshold silently (every comparison with nan is false)."""
    error = refused(**{name: value})
    assert f"parameter {name} must be a finite number" in str(error) and error.parameter == name


@pytest.mark.parametrize("name", LISTS)
def test_a_list_needs_three_positive_finite_numbers(name):
    for bad in [(0.1, math.nan, 0.1), (0.1, 0.0, 0.1), (0.1, 0.1), (0.1, 0.1, 0.1, 0.1)]:
        error = refused(**{name: bad})
        assert name in str(error) and "a list of 3 finite numbers, each > 0" in str(error)


@pytest.mark.parametrize("change, words", [
    (dict(max_iterations=0), "parameter max_iterations must be an integer >= 1, got 0"),
    (dict(max_iterations=2.5), "parameter max_iterations must be an integer >= 1"),
    (dict(max_iterations=True), "parameter max_iterations must be an integer >= 1"),
    (dict(loop_closures_per_optimization=0), "loop_closures_per_optimization must be an integer >= 1"),
    (dict(gate_quantile=1.0), "gate_quantile must be a finite number in (0, 1)"),
    (dict(gate_max_ratio=0.0), "gate_max_ratio must be a finite number > 0"),
    (dict(epsilon=-1.0), "epsilon must be a finite number >= 0"),
    (dict(relative_epsilon=0.0), "relative_epsilon must be a finite number in (0, 1], got 0.0"),
    (dict(relative_epsilon=1.5), "relative_epsilon must be a finite number in (0, 1], got 1.5"),
    (dict(keyframe_angle_rad=4.0), "keyframe_angle_rad must be a finite number in [0, 3.14159]"),
    (dict(odometry_history_max_samples=1), "odometry_history_max_samples must be an integer >= 2"),
    (dict(loop_closure_hold_max_count=-1), "loop_closure_hold_max_count must be an integer >= 0"),
    (dict(odometry_covariance_reset_ratio=1.0), "odometry_covariance_reset_ratio must be a finite number in [0, 1)"),
    (dict(odometry_bridge_sigma_rotation_rad=0.0), "odometry_bridge_sigma_rotation_rad must be a finite number > 0"),
    (dict(solver="newton"), "solver must be one of gn, lm"),
    (dict(consistency_gate=1), "consistency_gate must be true or false"),
    (dict(seal_delay_s=20.0), "odometry_buffer_duration_s (10.0) must be >= seal_delay_s (20.0)"),
    (dict(loop_closure_match_window_s=0.01), "loop_closure_match_window_s (0.01) must be >= stamp_tolerance_s"),
    (dict(keyframe_distance_m=0.0, keyframe_angle_rad=0.0, keyframe_interval_s=0.0), "at least one keyframe"),
])
def test_a_setting_that_makes_no_sense_is_refused_with_the_range(change, words):
    """``max_iterations:=0`` used to start, then report every correct loop closure inconsistent."""
    error = refused(**change)
    assert words in str(error), str(error)
    assert error.parameter in SPECS


def test_parameter_values_convert_strictly():
    assert from_values(BackendConfig, {"max_iterations": 7.0, "keyframe_interval_s": 3}).max_iterations == 7
    for bad in ({"max_iterations": 2.5}, {"consistency_gate": "false"}, {"epsilon": "abc"}, {"epsilon": True},
                {"odometry_sigma_translation_m": 0.1}, {"keyframe_distance_m": math.nan}):
        with pytest.raises(PgoError) as info:
            from_values(BackendConfig, bad)
        (name,) = bad
        assert name in str(info.value) and info.value.parameter == name
