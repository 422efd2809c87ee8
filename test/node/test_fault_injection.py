"""Fault injection: a front-end of our own attacks a live ``pgo_node`` (real processes, real DDS).

One test per scenario of ``scripts/fault_injection.py`` (the figure-eight drive, 60 correct loop
closures): the node stays alive, says what happened in its counters, and its optimised path is as good
as the clean run's. docs/reliability.md's table is regenerated from the same scenarios.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))

import fault_injection as fi  # noqa: E402

ATE_TOLERANCE = 1.10  # the "ATE within 10% of the clean run"
PACE_TOLERANCE = 1.05  # bursts and early closures: "ATE within 5% of the paced run"


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fault_injection")


@pytest.fixture(scope="module")
def clean(out) -> dict:
    row = fi.run_scenario("clean", out)
    assert row["alive"], row.get("error")
    return row


def _run(name: str, out: Path) -> dict:
    row = fi.run_scenario(name, out)
    assert row["alive"], row.get("error")
    assert row["optimizations_fatal"] == 0
    return row


def _correct_closures(row: dict) -> int:
    return row["loop_closures_received"] - sum((row.get("loop_closures_rejected_by_reason") or {}).values())


def test_clean_run_accepts_every_closure_and_beats_odometry(clean):
    assert clean["loop_closures_accepted"] == clean["loop_closures_received"] >= 50
    assert clean["ate_position_m_optimized"] < 0.2 * clean["ate_position_m_odometry"]


@pytest.mark.parametrize("name", ["wrong_10", "wrong_30"])
def test_wrong_closures_are_gated_and_the_map_holds(name, out, clean):
    row = _run(name, out)
    wrong = fi.drive(fi.SCENARIOS[name].wrong_fraction).loop_closures.wrong
    assert row["loop_closures_rejected_by_reason"].get("inconsistent", 0) >= int(wrong.sum())
    assert row["ate_position_m_optimized"] <= 1.25 * clean["ate_position_m_optimized"]


@pytest.mark.parametrize("name", ["big_covariance", "planar_covariance"])
def test_a_closure_with_a_huge_covariance_changes_almost_nothing(name, out, clean):
    row = _run(name, out)
    assert row["loop_closures_accepted"] == clean["loop_closures_accepted"]
    assert row["ate_position_m_optimized"] <= ATE_TOLERANCE * clean["ate_position_m_optimized"]


def test_an_odometry_reset_starts_a_segment_that_loop_closures_reconnect(out, clean):
    row = _run("odometry_reset", out)
    assert row["odometry_segments"] == 2  # the reset started a second segment
    reference = clean["ate_position_m_optimized"] * max(1.0, fi.reset_reference_factor())
    assert row["ate_position_m_optimized"] <= ATE_TOLERANCE * reference


def test_an_odometry_spike_is_rejected_and_counted(out, clean):
    row = _run("odometry_spike", out)
    assert row["odometry_rejected_by_reason"].get("odometry_spike") == 1
    assert row["ate_position_m_optimized"] <= ATE_TOLERANCE * clean["ate_position_m_optimized"]


def test_closures_ahead_of_their_odometry_are_held_not_lost(out, clean):
    row = _run("closures_early", out)
    assert row["loop_closures_accepted"] >= 0.99 * clean["loop_closures_accepted"]
    assert row["ate_position_m_optimized"] <= PACE_TOLERANCE * clean["ate_position_m_optimized"]


def test_a_closure_sent_twenty_times_is_one_edge(out, clean):
    row = _run("duplicated_closure", out)
    assert row["loop_closures_duplicate"] == 19
    assert row["loop_closures_accepted"] == clean["loop_closures_accepted"]
    assert row["ate_position_m_optimized"] <= PACE_TOLERANCE * clean["ate_position_m_optimized"]


@pytest.mark.parametrize("name", ["burst_10x", "burst_100x", "burst_max", "burst_max_early"])
def test_a_burst_loses_nothing_and_gives_the_paced_result(name, out, clean):
    row = _run(name, out)
    assert row["odometry_received"] == clean["odometry_received"]
    assert row["loop_closures_accepted"] >= 0.99 * clean["loop_closures_accepted"]
    assert row["ate_position_m_optimized"] <= PACE_TOLERANCE * clean["ate_position_m_optimized"]


# ------------------------------------------------------------------------- what held before, still holds
def test_malformed_messages_are_rejected_by_reason_and_the_good_copies_taken(out, clean):
    row = _run("malformed", out)
    run = fi.drive()
    broken_odometry = len(range(5, run.num_samples, 40))
    broken_loops = list(range(0, len(run.loop_closures), 5))
    # the all-zero covariance (ROS's "unknown") is taken with the configured model, not rejected
    all_zero_loops = sum(1 for k, _ in enumerate(broken_loops) if k % 8 == 6)
    assert sum(row["odometry_rejected_by_reason"].values()) == broken_odometry
    assert sum(row["loop_closures_rejected_by_reason"].values()) == len(broken_loops) - all_zero_loops
    assert row["all_zero_covariances"]["loop_closure"] == all_zero_loops
    assert {"non_finite", "quaternion_not_unit", "covariance_not_symmetric", "bad_frame_id"} <= set(
        row["loop_closures_rejected_by_reason"])
    assert row["loop_closures_accepted"] >= clean["loop_closures_accepted"]
    assert row["ate_position_m_optimized"] <= ATE_TOLERANCE * clean["ate_position_m_optimized"]


@pytest.mark.parametrize("name", ["backwards_stamps", "duplicated_stamps"])
def test_odometry_stamps_that_do_not_advance_are_rejected_and_nothing_else_changes(name, out, clean):
    row = _run(name, out)
    extra = row["odometry_received"] - clean["odometry_received"]
    assert extra > 0 and row["odometry_rejected_by_reason"] == {"stamp_not_increasing": extra}
    assert row["loop_closures_accepted"] == clean["loop_closures_accepted"]
    assert row["ate_position_m_optimized"] <= PACE_TOLERANCE * clean["ate_position_m_optimized"]


# ------------------------------------------- the sample bag's drive and a 311 s one, bursts and early closures
@pytest.fixture(scope="module")
def paced(out) -> dict:
    return {name: _run(f"{name}_paced", out) for name in ("garage", "long")}


@pytest.mark.parametrize("name", ["garage_burst_10x", "garage_burst_100x", "garage_early_100x", "long_burst_10x",
                                  "long_burst_100x", "long_early_10x", "long_early_100x"])
def test_longer_drives_published_as_bursts_or_with_early_closures_give_the_paced_result(name, out, paced):
    reference = paced[fi.SCENARIOS[name].drive]
    assert reference["loop_closures_accepted"] == reference["loop_closures_received"] >= (
        150 if name.startswith("long") else 40)
    row = _run(name, out)
    assert row["messages_lost"] == 0 and row["odometry_received"] == reference["odometry_received"]
    assert row["loop_closures_accepted"] >= 0.99 * reference["loop_closures_accepted"]
    assert row["ate_position_m_optimized"] <= PACE_TOLERANCE * reference["ate_position_m_optimized"]
