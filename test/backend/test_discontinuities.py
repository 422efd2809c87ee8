"""Odometry discontinuities (pgo_chordal.backend.discontinuities, keyframes' segments, bridges; docs/design.md §5.9):
a spike is rejected, a restart at the origin, a jump or a frame change starts a new odometry segment that loop
closures reconnect.

The acceptance of the issue: the ATE within 10 % of the optimum with the junction's odometry edge removed
(the motion there unknown) for a restart, within 10 % of the clean run for a spike. Measured (figure-eight,
seed 11, the fault-injection scenarios; 2026-12-16): restart at the origin half-way 0.0649 m against 0.0727 m
for the optimum without the junction edge (0.89: the one closure whose t_j is the last sample before the
restart matches it exactly, as a keyframe of the old segment, where the clean graph compensates it onto the
next keyframe; on seeds 1-3 and the garage the ratio is 0.995-1.000), all 60 closures accepted; before: the
restart taken as a 31.9 m motion, 47 correct closures rejected as inconsistent, ATE 15.4 m. Spike (50 m):
0.0675 m, the clean run's (ratio 1.00000); before: accepted silently, ATE 1.75 m (26 x).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from simulated import (
    Odometry,
    arrivals,
    backend_ate,
    drive,
    feed,
    loop_closures,
    odometry,
    optimum_without_junction,
    restarted,
)
from test_backend import LOOP_COV, NS, STEP_NS, circle_run, corrected, gt_loop_closure, intercept_next_run

from pgo_chordal.backend import BackendConfig, PoseGraphBackend
from pgo_chordal.backend.discontinuities import DiscontinuityFilter, OdometrySample
from pgo_chordal.backend.keyframes import EDGE_KIND_BRIDGE
from pgo_chordal.core import se3
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY


@cache
def clean(name: str) -> PoseGraphBackend:
    run = drive(name)
    return feed(arrivals(run, odometry(run), loop_closures(run)))


def fed(name: str, R, t, keep=None, frames=None) -> PoseGraphBackend:
    run = drive(name)
    odo = odometry(run, R, t, frames)
    if keep is not None:
        odo = [odo[k] for k in keep]
    return feed(arrivals(run, odo, loop_closures(run)))


def bridges(backend: PoseGraphBackend) -> np.ndarray:
    g = backend.graph_copy()
    return g.edge_weights[g.edge_kinds == EDGE_KIND_BRIDGE]


# ---------------------------------------------------------------------------------------- restarts


@pytest.mark.parametrize("name", ["figure_eight", "garage"])
def test_a_front_end_restart_at_the_origin_is_a_segment_that_loop_closures_reconnect(name):
    """Half-way the odometry restarts at the identity (the fault-injection scenario ``odometry_reset``)."""
    run = drive(name)
    k0 = run.num_samples // 2
    R, t, _ = restarted(run, k0)
    backend = fed(name, R, t)
    stats = backend.statistics()
    closures = len(run.loop_closures)
    assert stats["odometry_segments"] == 2 and stats["odometry_segments_by_cause"] == {"origin_reset": 1}
    assert stats["loop_closures_accepted"] == closures and stats["loop_closures_rejected"] == 0
    assert stats["bridge_edges"] == 1 and bridges(backend).tolist() == [0.0]  # released once reconnected
    assert stats["odometry_rejected"] == 0 and stats["optimizations_fatal"] == 0
    ate = backend_ate(run, backend)
    reference = optimum_without_junction(run, clean(name), int(run.stamps_ns[k0]))
    known = backend_ate(run, fed(name, run.odom_R, run.odom_t,
                                 frames=["odom/base_link"] * k0 + ["odom2/base_link"] * (run.num_samples - k0)))
    print(name, "restart", ate, "reference", reference, ate / reference, "junction known", known)
    assert ate <= 1.10 * reference
    if name == "garage":
        assert ate >= 0.90 * reference
    assert ate == pytest.approx(known, rel=0.01)  # as when the new segment is declared by a frame change


def test_a_restart_after_a_gap_while_the_robot_drives_on_is_reconnected():
    """3 s without odometry (the robot drives 6.9 m and turns 1.6 rad), then the odometry starts again at the
    identity: the bridge (no motion) is far from the truth; the reconnecting closures are accepted nonetheless
    (its bridge is released for their run), only those whose t_j lies in the gap are not (no odometry there)."""
    name = "figure_eight"
    run = drive(name)
    k0, drop = run.num_samples // 2, 60
    R, t, keep = restarted(run, k0, drop)
    backend = fed(name, R, t, keep)
    stats = backend.statistics()
    in_gap = np.count_nonzero((run.loop_closures.stamp_j_ns >= run.stamps_ns[k0 - drop - 1])
                              & (run.loop_closures.stamp_j_ns < run.stamps_ns[k0]))
    assert in_gap == 3
    assert stats["loop_closures_accepted"] == len(run.loop_closures) - in_gap
    assert stats["loop_closures_rejected_by_reason"] == {"unmatched_stamp_j": in_gap}
    assert stats["odometry_segments_by_cause"] == {"origin_reset": 1} and bridges(backend).tolist() == [0.0]
    same_gap = fed(name, run.odom_R, run.odom_t, keep)  # the reference: the gap, no restart, junction edge removed
    reference = optimum_without_junction(run, same_gap, int(run.stamps_ns[k0]))
    ate = backend_ate(run, backend)
    print("restart after a gap", ate, "reference", reference, ate / reference)
    assert ate <= 1.10 * reference


def test_a_frame_change_starts_a_segment_whatever_the_pose():
    """The odometry goes on in another frame (frame_id changes), 20 m and 1 rad away from the old one."""
    name = "figure_eight"
    run = drive(name)
    k0 = run.num_samples // 2
    R, t = run.odom_R.copy(), run.odom_t.copy()
    R[k0:], t[k0:] = se3.compose(se3.exp_so3(np.array([0.1, -0.2, 1.0])), np.array([20.0, -5.0, 1.0]), R[k0:], t[k0:])
    frames = ["odom/base_link"] * k0 + ["map2/base_link"] * (run.num_samples - k0)
    backend = fed(name, R, t, frames=frames)
    stats = backend.statistics()
    assert stats["odometry_segments_by_cause"] == {"frame_change": 1}
    assert stats["loop_closures_accepted"] == len(run.loop_closures)
    reference = optimum_without_junction(run, clean(name), int(run.stamps_ns[k0]))
    assert backend_ate(run, backend) <= 1.10 * reference
    # without the frame: a jump (21 m in one step), the same segment
    jumped = fed(name, R, t)
    assert jumped.statistics()["odometry_segments_by_cause"] == {"jump": 1}
    assert backend_ate(run, jumped) == pytest.approx(backend_ate(run, backend), rel=1e-6)


# ------------------------------------------------------------------------------------------ spikes


@pytest.mark.parametrize("spike", ["50m", "origin", "turn"])
def test_a_single_odometry_spike_is_rejected_not_a_segment(spike):
    name = "figure_eight"
    run = drive(name)
    k = run.num_samples // 3
    R, t = run.odom_R.copy(), run.odom_t.copy()
    if spike == "50m":
        t[k] += np.array([50.0, 0.0, 0.0])
    elif spike == "origin":  # one message of an uninitialised front-end: the identity
        R[k], t[k] = np.eye(3), np.zeros(3)
    else:
        R[k] = R[k] @ se3.exp_so3(np.array([0.0, 0.0, 2.5]))
    backend = PoseGraphBackend()
    notices = []
    for m in arrivals(run, odometry(run, R, t), loop_closures(run)):
        if isinstance(m, Odometry):
            outcome = backend.add_odometry(m.stamp_ns, m.R, m.t)
            assert outcome.accepted and outcome.held == (m.stamp_ns == run.stamps_ns[k])
            notices += outcome.notices
        else:
            backend.add_loop_closure(m.stamp_i_ns, m.stamp_j_ns, m.R, m.t, m.covariance)
        backend.optimize_pending()
    backend.optimize_pending(force=True)
    stats = backend.statistics()
    assert stats["odometry_rejected_by_reason"] == {"odometry_spike": 1} and stats["odometry_segments"] == 1
    assert [n.key for n in notices] == ["odometry_spike"] and "spike" in notices[0].detail
    assert int(run.stamps_ns[k]) not in backend.snapshot().stamps
    assert backend_ate(run, backend) == pytest.approx(backend_ate(run, clean(name)), rel=0.10)
    print(spike, backend_ate(run, backend) / backend_ate(run, clean(name)))


def sample(stamp_s: float, x: float, yaw: float = 0.0, frame: str | None = None) -> OdometrySample:
    return OdometrySample(int(stamp_s * NS), se3.exp_so3(np.array([0.0, 0.0, yaw])), np.array([x, 0.0, 0.0]),
                          None, frame)


def test_the_discontinuity_decisions():
    f = DiscontinuityFilter(BackendConfig())
    take = [f.offer(sample(0.05 * k, 10.0 + 0.1 * k)) for k in range(5)]  # 2 m/s
    assert all(len(d.take) == 1 and d.take[0][1] is None for d in take)
    jittered = f.offer(sample(0.2001, 10.45))  # 0.1 ms after the previous one: within the jump tolerance
    assert jittered.take and not jittered.held
    held = f.offer(sample(0.25, 60.0))
    assert held.held and "jump" in held.held and not held.take
    back = f.offer(sample(0.30, 10.55))  # continues the one before the spike
    assert [s.stamp_ns for s, _ in back.spikes] == [int(0.25 * NS)] and back.take[0][1] is None
    assert f.offer(sample(0.35, 30.0)).held  # a jump ...
    confirmed = f.offer(sample(0.40, 30.1))  # ... that the next one continues: a new segment
    assert [(s.stamp_ns, cause) for s, cause, _ in confirmed.take] == [(int(0.35 * NS), "jump"), (int(0.4 * NS), None)]
    assert f.offer(sample(0.45, 0.0)).held  # the origin ...
    neither = f.offer(sample(0.50, 80.0))  # ... then something else again: both spikes? the first is, the next held
    assert len(neither.spikes) == 1 and neither.held
    restart = f.offer(sample(5.0, 0.0))  # after 5 s at 30 m: a plausible speed, but back at the origin
    assert len(restart.spikes) == 1 and restart.held and "origin_reset" in restart.held
    assert f.offer(sample(5.05, 0.1)).take[0][1] == "origin_reset"
    changed = f.offer(sample(5.10, 0.2, frame="other"))
    assert changed.take[0][1] is None  # the first frame given is no change
    assert f.offer(sample(5.15, 0.3, frame="third")).take[0][1] == "frame_change"
    # standing still at the origin is no restart; neither is turning within the angular limit
    still = DiscontinuityFilter(BackendConfig())
    assert all(not still.offer(sample(0.05 * k, 0.0, yaw=0.04 * k)).held for k in range(20))


def test_covariance_restart_in_message_mode():
    f = DiscontinuityFilter(BackendConfig(odometry_covariance_source="message"))

    def with_cov(k, scale):
        s = sample(0.05 * k, 0.1 * k)
        return OdometrySample(s.stamp_ns, s.R, s.t, np.eye(6) * scale, None)

    for k in range(5):
        assert f.offer(with_cov(k, 1e-4 * (k + 1))).take
    assert "covariance_reset" in f.offer(with_cov(5, 1e-7)).held
    assert f.offer(with_cov(6, 2e-7)).take[0][1] == "covariance_reset"


# ------------------------------------------------------------------------------- within a segment


def test_stamps_match_and_interpolate_within_their_own_segment_and_the_graph_stays_well_posed():
    run = circle_run(60.0, radius=6.0)  # noise-free
    n = len(run.stamps)
    k0 = n // 2
    R, t = run.odom_R.copy(), run.odom_t.copy()
    Ri, ti = se3.inverse(R[k0], t[k0])
    R[k0:], t[k0:] = se3.compose(Ri, ti, R[k0:], t[k0:])
    backend = PoseGraphBackend(BackendConfig(seal_delay_s=0.0))
    for k in range(n):
        backend.add_odometry(int(run.stamps[k]), R[k], t[k])
    stats = backend.statistics()
    assert stats["odometry_segments"] == 2 and stats["bridge_edges"] == 1
    g = backend.graph_copy()
    stamps = corrected(backend)[0]
    first = int(np.flatnonzero(stamps == run.stamps[k0])[0])
    assert stamps[first - 1] == run.stamps[k0 - 1]  # the old segment ends with a keyframe at its last sample
    odo = g.edge_kinds == EDGE_KIND_ODOMETRY
    assert not np.any(odo & (g.edge_i == first - 1) & (g.edge_j == first))  # no odometry edge across
    # a stamp half a sample before the restart: interpolated in the old segment (not towards the new one)
    stamp_j = int(run.stamps[k0 - 1]) + STEP_NS // 2
    stamp_i = int(stamps[3])
    truth = gt_loop_closure(run, stamp_i, int(run.stamps[k0 - 1]))
    outcome = backend.add_loop_closure(stamp_i, stamp_j, *truth, LOOP_COV)
    assert outcome.accepted
    e = outcome.edge
    g = backend.graph_copy()
    assert (g.edge_i[e], g.edge_j[e]) == (3, first - 1)
    np.testing.assert_allclose(g.measurement_translations[e], truth[1], atol=1e-9)
    # a closure inside the new segment does not reconnect it: the bridge stays, the run is well-posed
    a, b = int(run.stamps[k0 + 20]), int(run.stamps[-10])
    assert backend.add_loop_closure(a, b, *gt_loop_closure(run, a, b), LOOP_COV).accepted
    run_record = backend.optimize_pending(force=True).record
    assert run_record["applied"] and run_record["bridges_released"] == []
    assert backend.statistics()["loop_closures_rejected"] == 0


def test_keyframes_sealed_during_a_run_are_carried_over_per_segment():
    run = circle_run(70.0, yaw_bias=4e-4, seed=2)
    n = len(run.stamps)
    stop, k0 = int(52 * 20), int(60 * 20)
    R, t = run.odom_R.copy(), run.odom_t.copy()
    Ri, ti = se3.inverse(R[k0], t[k0])
    R[k0:], t[k0:] = se3.compose(Ri, ti, R[k0:], t[k0:])
    during, after = PoseGraphBackend(), PoseGraphBackend()
    for backend in (during, after):
        for k in range(stop):
            backend.add_odometry(int(run.stamps[k]), R[k], t[k])
        stamps = corrected(backend)[0]
        stamp_j = int(run.stamps[stop - 1])
        assert backend.add_loop_closure(int(stamps[1]), stamp_j, *gt_loop_closure(run, int(stamps[1]), stamp_j),
                                        LOOP_COV).accepted

    def the_rest(job):
        for k in range(stop, n):
            during.add_odometry(int(run.stamps[k]), R[k], t[k])

    intercept_next_run(during, during=the_rest)
    assert during.optimize_pending().record["keyframes_carried_over"] > 10
    after.optimize_pending()
    for k in range(stop, n):
        after.add_odometry(int(run.stamps[k]), R[k], t[k])
    assert during.statistics()["odometry_segments"] == after.statistics()["odometry_segments"] == 2
    s_d, R_d, t_d = corrected(during)
    s_a, R_a, t_a = corrected(after)
    np.testing.assert_array_equal(s_d, s_a)
    np.testing.assert_allclose(R_d, R_a, atol=1e-9)
    np.testing.assert_allclose(t_d, t_a, atol=1e-9)


def test_segments_and_a_held_odometry_sample_survive_a_checkpoint():
    run = circle_run(40.0)
    n = len(run.stamps)
    k0 = n // 2
    R, t = run.odom_R.copy(), run.odom_t.copy()
    Ri, ti = se3.inverse(R[k0], t[k0])
    R[k0:], t[k0:] = se3.compose(Ri, ti, R[k0:], t[k0:])
    t_spiked = t.copy()
    t_spiked[n - 50] += 30.0
    whole, cut = PoseGraphBackend(), PoseGraphBackend()
    for backend in (whole, cut):
        for k in range(n - 49):
            backend.add_odometry(int(run.stamps[k]), R[k], t_spiked[k])
    assert cut.statistics()["odometry_held"] == 1
    resumed = PoseGraphBackend.from_checkpoint(*cut.checkpoint_state())
    for backend in (whole, resumed):
        for k in range(n - 49, n):
            backend.add_odometry(int(run.stamps[k]), R[k], t_spiked[k])
        stats = backend.statistics()
        assert stats["odometry_segments"] == 2 and stats["odometry_rejected_by_reason"] == {"odometry_spike": 1}
    np.testing.assert_array_equal(corrected(whole)[0], corrected(resumed)[0])
    np.testing.assert_allclose(corrected(whole)[2], corrected(resumed)[2], atol=1e-12)
    kinds = resumed.graph_copy().edge_kinds
    assert np.count_nonzero(kinds == EDGE_KIND_BRIDGE) == 1 and np.count_nonzero(kinds == EDGE_KIND_LOOP_CLOSURE) == 0
