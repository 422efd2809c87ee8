"""Order- and pace-independent intake: loop closures ahead of the odometry are held and placed when it arrives,
late ones still match, duplicates are merged (pgo_chordal.backend.intake, docs/design.md §5.3).

The acceptance of the issue: the same messages delivered with the loop closures arbitrarily early or late
relative to the odometry (up to 30 s of data time either way, all after all odometry, all before it, the
executor's burst order, 0.5 s before the odometry of their t_j) give >= 99 % of the closures accepted and an
ATE within 5 % of the in-order delivery, on the simulator's garage and figure-eight drives. Measured
(2026-12-16): every order accepts every closure (44/44 garage, 60/60 figure-eight); ATE garage 0.1912 m in
order, 0.1900 .. 0.1912 m in the others (ratio 0.994 .. 1.000); figure-eight 0.0675 m, 0.0668 .. 0.0674 m
(0.990 .. 0.999). Before holding, every order with the closures ahead of the odometry accepted none of them
(0/44, 0/60: ``unmatched_stamp_j``, and ``unmatched_stamp_i`` when t_i is ahead too) and the path stayed raw
odometry (ATE 0.95 m, 0.80 m).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from simulated import (
    LoopClosure,
    Odometry,
    arrivals,
    backend_ate,
    drive,
    feed,
    loop_closures,
    odometry,
)
from test_backend import LOOP_COV, NS, STEP_NS, body_velocity_run, circle_run, corrected, gt_loop_closure

from pgo_chordal.backend import BackendConfig, PoseGraphBackend
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE

S = 1_000_000_000


def executor_burst(odometry_messages: list, closures: list) -> list:
    """A burst taken by a single-threaded executor that serves each ready subscription one message per turn:
    the closures' queue, short, runs far ahead of the odometry's."""
    out = []
    for k in range(max(len(odometry_messages), len(closures))):
        out += odometry_messages[k:k + 1] + closures[k:k + 1]
    return out


def orders(name: str) -> dict[str, list]:
    run = drive(name)
    odo, lcs = odometry(run), loop_closures(run)
    n = len(lcs)
    rng = np.random.default_rng(5)
    latency = run.loop_closures.publish_stamp_ns - run.loop_closures.stamp_j_ns
    return {
        "in_order": arrivals(run, odo, lcs),
        "early_up_to_30s": arrivals(run, odo, lcs, -rng.uniform(0, 30 * S, n)),
        "late_up_to_30s": arrivals(run, odo, lcs, rng.uniform(0, 30 * S, n)),
        "either_way_up_to_30s": arrivals(run, odo, lcs, rng.uniform(-30 * S, 30 * S, n)),
        "all_after_the_odometry": odo + lcs,
        "all_before_the_odometry": lcs + odo,
        "0.5s_before_the_odometry_of_t_j": arrivals(run, odo, lcs, -latency - S // 2),
        "executor_burst": executor_burst(odo, lcs),
    }


@cache
def fed(name: str, order: str) -> tuple[dict, float]:
    backend = feed(orders(name)[order])
    return backend.statistics(), backend_ate(drive(name), backend)


@pytest.mark.parametrize("order", [
    "early_up_to_30s", "late_up_to_30s", "either_way_up_to_30s", "all_after_the_odometry", "all_before_the_odometry",
    "0.5s_before_the_odometry_of_t_j", "executor_burst"])
@pytest.mark.parametrize("name", ["garage", "figure_eight"])
def test_any_arrival_order_of_the_same_messages_gives_the_same_map(name, order):
    reference, reference_ate = fed(name, "in_order")
    stats, ate = fed(name, order)
    closures = len(drive(name).loop_closures)
    print(name, order, stats["loop_closures_accepted"], closures, ate, reference_ate, ate / reference_ate)
    assert reference["loop_closures_accepted"] == closures  # the in-order delivery takes every closure
    assert stats["loop_closures_received"] == closures and stats["loop_closures_held"] == 0
    assert stats["loop_closures_accepted"] >= 0.99 * closures, stats["loop_closures_rejected_by_reason"]
    assert abs(ate / reference_ate - 1.0) <= 0.05
    assert abs(stats["keyframes"] - reference["keyframes"]) <= 0.01 * reference["keyframes"]
    assert stats["optimizations_fatal"] == 0
    if order in ("all_before_the_odometry", "0.5s_before_the_odometry_of_t_j", "executor_burst"):
        assert stats["loop_closures_held_total"] == closures  # every one was ahead of the odometry


# ------------------------------------------------------------------------------------------ holding


def test_a_closure_ahead_of_the_odometry_is_held_then_placed_as_one_in_order():
    """t_j 0.1 s ahead of the odometry taken: held (not the ``unmatched_stamp_j`` of before), placed once the
    odometry passes it -- the same edge as the one of a closure arriving 0.2 s after t_j."""
    run = circle_run(60.0)
    stamps = run.stamps
    j = len(stamps) - 40
    stamp_i, stamp_j = int(stamps[100]), int(stamps[j])
    Z = gt_loop_closure(run, stamp_i, stamp_j)
    early, in_order = PoseGraphBackend(), PoseGraphBackend()
    for k in range(len(stamps)):
        for backend in (early, in_order):
            backend.add_odometry(int(stamps[k]), run.odom_R[k], run.odom_t[k])
        if k == j - 2:  # t_j is 2 samples ahead of the newest odometry
            outcome = early.add_loop_closure(stamp_i, stamp_j, *Z, LOOP_COV, arrival="early")
            assert outcome.accepted and outcome.held and "ahead of the newest odometry" in outcome.detail
            stats = early.statistics()
            assert stats["loop_closures_held"] == 1 and stats["loop_closure_edges"] == 0
            assert not early.optimization_due()
        if k == j + 4:
            assert in_order.add_loop_closure(stamp_i, stamp_j, *Z, LOOP_COV).accepted
        if k == j:
            placed = early.statistics()
            assert placed["loop_closures_held"] == 0 and placed["loop_closures_accepted"] == 1
    for backend in (early, in_order):  # one edge each, the true relative pose of its keyframes (exact odometry)
        g = backend.graph_copy()
        (e,) = np.flatnonzero(g.edge_kinds == EDGE_KIND_LOOP_CLOSURE)
        kf = corrected(backend)[0]
        ki, kj = int(kf[g.edge_i[e]]), int(kf[g.edge_j[e]])
        assert abs(ki - stamp_i) <= backend.config.loop_closure_match_window_ns and abs(kj - stamp_j) <= STEP_NS
        R_true, t_true = gt_loop_closure(run, ki, kj)
        np.testing.assert_allclose(g.measurement_rotations[e], R_true, atol=1e-9)
        np.testing.assert_allclose(g.measurement_translations[e], t_true, atol=1e-9)
    assert stamp_j in corrected(early)[0]  # placed when the odometry reached t_j: a keyframe inserted exactly there
    stats = early.statistics()
    assert stats["loop_closures_held_total"] == 1 and stats["loop_closures_rejected"] == 0
    assert early.optimize_pending().arrivals == ("early",)  # the arrival tag comes back with its run


def test_a_closure_before_any_odometry_is_held_not_rejected():
    run = circle_run(40.0)
    backend = PoseGraphBackend()
    stamp_i, stamp_j = int(run.stamps[20]), int(run.stamps[-20])
    outcome = backend.add_loop_closure(stamp_i, stamp_j, *gt_loop_closure(run, stamp_i, stamp_j), LOOP_COV)
    assert outcome.accepted and outcome.held and "no odometry yet" in outcome.detail
    for k in range(len(run.stamps)):
        outcome = backend.add_odometry(int(run.stamps[k]), run.odom_R[k], run.odom_t[k])
        assert outcome.loop_closures_placed == (1 if run.stamps[k] == stamp_j else 0)
    stats = backend.statistics()
    assert stats["loop_closures_accepted"] == 1 and stats["loop_closures_held"] == 0


def test_held_closures_too_far_ahead_or_beyond_the_count_are_rejected_with_their_own_reasons():
    run = circle_run(30.0)
    cfg = BackendConfig(loop_closure_hold_max_count=2, loop_closure_hold_max_s=1.0)
    backend = PoseGraphBackend(cfg)
    Z = (np.eye(3), np.array([0.5, 0.0, 0.0]))
    base = int(run.stamps[10])
    # before any odometry: held; the first odometry shows it 2 s ahead, more than loop_closure_hold_max_s
    early = backend.add_loop_closure(base, int(run.stamps[0]) + 2 * NS, *Z, LOOP_COV)
    assert early.held
    notices = backend.add_odometry(int(run.stamps[0]), run.odom_R[0], run.odom_t[0]).notices
    assert [n.key for n in notices] == ["hold_expired"]
    for k in range(1, 100):
        backend.add_odometry(int(run.stamps[k]), run.odom_R[k], run.odom_t[k])
    newest = int(run.stamps[99])
    far = backend.add_loop_closure(base, newest + 2 * NS, *Z, LOOP_COV)  # 2 s ahead: not held
    assert not far.accepted and far.reason == "hold_expired" and "loop_closure_hold_max_s" in far.detail
    a = backend.add_loop_closure(base, newest + 8 * STEP_NS, *Z, LOOP_COV)
    b = backend.add_loop_closure(base + STEP_NS, newest + 10 * STEP_NS, *Z, LOOP_COV)
    assert a.held and b.held
    c = backend.add_loop_closure(base + 2 * STEP_NS, newest + 12 * STEP_NS, *Z, LOOP_COV)  # the furthest ahead
    assert not c.accepted and c.reason == "hold_overflow"
    d = backend.add_loop_closure(base + 3 * STEP_NS, newest + 4 * STEP_NS, *Z, LOOP_COV)  # pushes b out
    assert d.held and [n.key for n in d.notices] == ["hold_overflow"]
    stats = backend.statistics()
    assert stats["loop_closures_held"] == 2 and stats["loop_closures_held_total"] == 4
    assert stats["loop_closures_rejected_by_reason"] == {"hold_expired": 2, "hold_overflow": 2}
    placed = [backend.add_odometry(int(run.stamps[k]), run.odom_R[k], run.odom_t[k]).loop_closures_placed
              for k in range(100, 110)]
    assert placed == [0, 0, 0, 1, 0, 0, 0, 1, 0, 0]  # d at its t_j, then a at its
    stats = backend.statistics()
    assert stats["loop_closures_accepted"] == 2 and stats["loop_closures_held"] == 0
    assert stats["loop_closures_received"] == 6 == (stats["loop_closures_accepted"] + stats["loop_closures_rejected"]
                                                    + stats["loop_closures_duplicate"] + stats["loop_closures_held"])


def test_holding_disabled_rejects_closures_ahead_as_before():
    run = circle_run(20.0)
    backend = PoseGraphBackend(BackendConfig(loop_closure_hold_max_count=0))
    assert backend.add_loop_closure(int(run.stamps[0]), int(run.stamps[5]), np.eye(3), np.zeros(3)).reason == \
        "no_odometry"
    for k in range(200):
        backend.add_odometry(int(run.stamps[k]), run.odom_R[k], run.odom_t[k])
    outcome = backend.add_loop_closure(int(run.stamps[10]), int(run.stamps[199]) + 2 * STEP_NS, np.eye(3),
                                       np.zeros(3), LOOP_COV)
    assert outcome.reason == "unmatched_stamp_j" and not outcome.held


def test_flush_places_what_is_held_against_the_odometry_there_is():
    run = circle_run(20.0)
    backend = PoseGraphBackend()
    for k in range(len(run.stamps)):
        backend.add_odometry(int(run.stamps[k]), run.odom_R[k], run.odom_t[k])
    last = int(run.stamps[-1])
    assert backend.add_loop_closure(int(run.stamps[5]), last + STEP_NS // 2, np.eye(3), np.zeros(3), LOOP_COV).held
    assert backend.add_loop_closure(int(run.stamps[6]), last + 5 * NS, np.eye(3), np.zeros(3), LOOP_COV).held
    outcomes = backend.flush_held_loop_closures()
    assert [o.accepted for o in outcomes] == [True, False] and outcomes[1].reason == "unmatched_stamp_j"
    assert backend.statistics()["loop_closures_held"] == 0


def test_a_late_closure_during_a_stop_still_matches():
    """A closure whose t_j falls while the robot stands still, delivered 30 s late: its keyframes are sealed,
    the nearest one is seconds away (one keyframe per keyframe_interval_s), beyond loop_closure_match_window_s;
    the odometry has not moved in between, so it matches (compensated) as the closure in order does (inserted)."""
    moving, still = np.full(599, 1.0), np.zeros(200)
    speed = np.concatenate([moving, still, moving])
    run = body_velocity_run(speed, np.where(speed > 0, 0.1, 0.0))
    stop_j = 599 + 130  # 6.5 s into the 10 s stop, 1.5 s from its keyframes 5 s apart
    stamp_i, stamp_j = int(run.stamps[100]), int(run.stamps[stop_j])
    Z = gt_loop_closure(run, stamp_i, stamp_j)
    in_order, late = PoseGraphBackend(), PoseGraphBackend()
    for k in range(len(run.stamps)):
        for backend in (in_order, late):
            backend.add_odometry(int(run.stamps[k]), run.odom_R[k], run.odom_t[k])
        if k == stop_j + 4:
            assert in_order.add_loop_closure(stamp_i, stamp_j, *Z, LOOP_COV).accepted
        if k == stop_j + 600:
            outcome = late.add_loop_closure(stamp_i, stamp_j, *Z, LOOP_COV)
            assert outcome.accepted and not outcome.held, outcome
    results = []
    for backend in (in_order, late):
        backend.optimize_pending(force=True)
        g = backend.graph_copy()
        e = int(np.flatnonzero(g.edge_kinds == EDGE_KIND_LOOP_CLOSURE)[0])
        stamps, R, t = corrected(backend)
        results.append((stamps[g.edge_j[e]], R[g.edge_j[e]], t[g.edge_j[e]]))
    (s_a, R_a, t_a), (s_b, R_b, t_b) = results
    assert s_a == stamp_j and abs(s_b - stamp_j) > late.config.loop_closure_match_window_ns
    np.testing.assert_allclose(t_a, t_b, atol=1e-6)
    np.testing.assert_allclose(R_a, R_b, atol=1e-6)


def test_held_closures_and_duplicates_survive_a_checkpoint():
    run = circle_run(40.0)
    stamps = run.stamps
    stamp_i, stamp_j = int(stamps[50]), int(stamps[-30])
    Z = gt_loop_closure(run, stamp_i, stamp_j)
    first = (int(stamps[60]), int(stamps[-200]))
    Z1 = gt_loop_closure(run, *first)
    whole, cut = PoseGraphBackend(), PoseGraphBackend()
    for backend in (whole, cut):
        for k in range(len(stamps) - 100):
            backend.add_odometry(int(stamps[k]), run.odom_R[k], run.odom_t[k])
        assert backend.add_loop_closure(*first, *Z1, LOOP_COV).accepted
        assert backend.add_loop_closure(stamp_i, stamp_j, *Z, LOOP_COV).held
    arrays, meta = cut.checkpoint_state()
    resumed = PoseGraphBackend.from_checkpoint(arrays, meta)
    assert resumed.statistics()["loop_closures_held"] == 1
    for backend in (whole, resumed):
        assert backend.add_loop_closure(*first, *Z1, LOOP_COV).duplicate  # known after the checkpoint too
        for k in range(len(stamps) - 100, len(stamps)):
            backend.add_odometry(int(stamps[k]), run.odom_R[k], run.odom_t[k])
        backend.optimize_pending(force=True)
    a, b = whole.graph_copy(), resumed.graph_copy()
    assert a.num_edges == b.num_edges and np.count_nonzero(a.edge_kinds == EDGE_KIND_LOOP_CLOSURE) == 2
    np.testing.assert_allclose(a.translations, b.translations, atol=1e-9)


# ------------------------------------------------------------------------------------------ duplicates


def test_the_same_closure_sent_20_times_is_one_edge():
    """The fault-injection scenario: the middle closure of the figure-eight sent 20 times (in a row, and while it
    is still held). One edge, 19 duplicates counted, the map that of the clean drive."""
    run = drive("figure_eight")
    odo, lcs = odometry(run), loop_closures(run)
    middle = lcs[len(lcs) // 2]
    clean = feed(arrivals(run, odo, lcs))
    messages = arrivals(run, odo, lcs)
    at = messages.index(middle)
    copies = [LoopClosure(middle.stamp_i_ns, middle.stamp_j_ns, middle.R.copy(), middle.t.copy(),
                          middle.covariance.copy()) for _ in range(19)]
    ahead = next(k for k, m in enumerate(messages) if isinstance(m, Odometry) and m.stamp_ns >= middle.stamp_j_ns - S)
    messages = messages[:ahead] + copies[:5] + messages[ahead:at + 1] + copies[5:] + messages[at + 1:]
    backend = feed(messages)
    stats = backend.statistics()
    assert stats["loop_closures_received"] == len(lcs) + 19
    assert stats["loop_closures_duplicate"] == 19 and stats["loop_closure_edges"] == len(lcs)
    assert stats["loop_closures_accepted"] == len(lcs) and stats["loop_closures_rejected"] == 0
    assert backend_ate(run, backend) == pytest.approx(backend_ate(run, clean), rel=1e-6)
    # the same stamps with another measurement are another measurement: an edge of its own
    other = LoopClosure(middle.stamp_i_ns, middle.stamp_j_ns, middle.R, middle.t + 0.01, middle.covariance)
    outcome = backend.add_loop_closure(other.stamp_i_ns, other.stamp_j_ns, other.R, other.t, other.covariance)
    assert outcome.accepted and not outcome.duplicate and outcome.edge is not None

