"""No single input poisons the solver (pgo_chordal.backend.jobs, docs/design.md §5.5): a run that goes fatal is
retried once without the edges to blame, which are then disabled for good (counted, named in the run record);
covariances from 1e-30 to 1e30 are taken and handled.

Measured (figure-eight, seed 11; 2026-12-16): one closure with information 1e300 and a 1e5 m error among the 60
correct ones: its run's first attempt is fatal ("initial chi2 is not finite (edges 497 not finite)"), the retry
without edge 497 is applied, and so is every run after it; ATE 0.0675 m, the clean run's. Before: that run and
every later one fatal, the map frozen at the 20 closures before it.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from simulated import LoopClosure, Odometry, arrivals, backend_ate, drive, feed, loop_closures, odometry

from pgo_chordal.backend import BackendConfig, PoseGraphBackend
from pgo_chordal.core.graph import EDGE_KIND_LOOP_CLOSURE, EDGE_KIND_ODOMETRY

NAME = "figure_eight"


@cache
def clean_ate() -> float:
    run = drive(NAME)
    return backend_ate(run, feed(arrivals(run, odometry(run), loop_closures(run))))


def test_a_closure_that_makes_a_run_fatal_is_isolated_and_the_runs_after_it_are_not():
    run = drive(NAME)
    lcs = loop_closures(run)
    poison = LoopClosure(lcs[20].stamp_i_ns, lcs[20].stamp_j_ns, lcs[20].R, lcs[20].t + np.array([1e5, 0.0, 0.0]),
                         np.eye(6) * 1e-300)  # information 1e300: its chi2 overflows
    messages = arrivals(run, odometry(run), lcs)
    messages.insert(messages.index(lcs[20]) + 1, poison)
    backend = PoseGraphBackend()
    records = []
    for m in messages:
        if isinstance(m, Odometry):
            backend.add_odometry(m.stamp_ns, m.R, m.t)
        else:
            outcome = backend.add_loop_closure(m.stamp_i_ns, m.stamp_j_ns, m.R, m.t, m.covariance)
            assert outcome.accepted
            if m is poison:
                poison_edge = outcome.edge
        if (done := backend.optimize_pending()) is not None:
            records.append(done.record)
    stats = backend.statistics()
    isolating = [r for r in records if r["edges_isolated"]]
    assert len(isolating) == 1 and isolating[0]["edges_isolated"] == [poison_edge]
    assert "not finite" in isolating[0]["isolation"] and "named" in isolating[0]["isolation"]
    assert all(r["applied"] for r in records) and stats["optimizations_fatal"] == 0
    assert records.index(isolating[0]) < len(records) - 30  # and 30+ runs after it, all applied
    assert stats["edges_isolated"] == 1 and stats["loop_closures_rejected_by_reason"] == {"isolated": 1}
    assert stats["loop_closures_accepted"] == len(lcs)
    assert not backend.snapshot().edge_in_use[poison_edge]
    assert backend_ate(run, backend) == pytest.approx(clean_ate(), rel=0.01)


def test_a_fatal_run_naming_no_edge_is_retried_without_the_new_loop_closures(monkeypatch):
    run = drive(NAME)
    lcs = loop_closures(run)
    backend = PoseGraphBackend()
    messages = arrivals(run, odometry(run), lcs)
    stop = messages.index(lcs[10])
    feed(messages[:stop], backend=backend)
    optimizer = backend._jobs._optimizer
    real = optimizer.optimize
    calls = []

    def fails_first(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise FloatingPointError("the factorisation went wrong")
        return real(*args, **kwargs)

    monkeypatch.setattr(optimizer, "optimize", fails_first)
    m = lcs[10]
    backend.add_loop_closure(m.stamp_i_ns, m.stamp_j_ns, m.R, m.t, m.covariance)
    record = backend.optimize_pending().record
    assert record["applied"] and "optimiser raised FloatingPointError" in record["isolation"]
    assert "the loop closures added since the last applied run" in record["isolation"]
    g = backend.graph_copy()
    last_closure = int(np.flatnonzero(g.edge_kinds == EDGE_KIND_LOOP_CLOSURE)[-1])
    assert record["edges_isolated"] == [last_closure]
    assert backend.statistics()["loop_closures_rejected_by_reason"] == {"isolated": 1}


@pytest.mark.parametrize("variance", [1e-30, 1e30])
def test_loop_closures_with_extreme_covariances_are_taken_and_handled(variance):
    """Every third closure claims the variance ``variance`` on every axis. 1e-30: far too confident; those the
    map cannot satisfy that exactly are rejected by the gate (inconsistent), nothing goes fatal: the map is as
    good as the clean run's. 1e30: no information, so the map is the one without those closures (with the
    paper's absolute epsilon their rank-deficient directions got an information of 1/epsilon whatever the
    variance, a strong rotation constraint from a closure that claims to know nothing)."""
    run = drive(NAME)
    lcs = loop_closures(run)
    claimed = set(range(0, len(lcs), 3))
    for k in claimed:
        lcs[k] = LoopClosure(lcs[k].stamp_i_ns, lcs[k].stamp_j_ns, lcs[k].R, lcs[k].t, np.eye(6) * variance)
    backend = feed(arrivals(run, odometry(run), lcs))
    stats = backend.statistics()
    assert stats["optimizations_fatal"] == 0 and stats["edges_isolated"] == 0
    assert stats["loop_closures_accepted"] + stats["loop_closures_rejected_by_reason"].get("inconsistent", 0) \
        == len(lcs)
    if variance < 1:
        reference = clean_ate()
    else:
        kept = [lc for k, lc in enumerate(loop_closures(run)) if k not in claimed]
        reference = backend_ate(run, feed(arrivals(run, odometry(run), kept)))
    assert backend_ate(run, backend) <= 1.10 * reference


@pytest.mark.parametrize("variance", [1e-30, 1e30])
def test_odometry_with_extreme_message_covariances_is_taken_and_bounded(variance):
    """``odometry_covariance_source = message`` with cumulative covariances growing by ``variance`` per second:
    1e-30 is floored (``odometry_message_floor_*``), 1e30 capped at the bridge's covariance (an odometry edge is
    never weaker than the tie between two segments): the estimate stays finite and bounded (before the cap:
    ATE 6.8e13 m). One optimisation at the end: the point is the estimate, not the schedule."""
    run = drive(NAME)
    odo = odometry(run)
    start = odo[0].stamp_ns
    for m in odo:
        m.covariance = np.eye(6) * variance * (1.0 + (m.stamp_ns - start) * 1e-9)
    config = BackendConfig(odometry_covariance_source="message", loop_closures_per_optimization=1000)  # one run
    backend = feed(arrivals(run, odo, loop_closures(run)), config)
    stats = backend.statistics()
    assert stats["optimizations_fatal"] == 0 and stats["odometry_rejected"] == 0
    g = backend.graph_copy()
    sigmas = np.sqrt(np.linalg.eigvalsh(np.linalg.inv(g.information[g.edge_kinds == EDGE_KIND_ODOMETRY])))
    assert sigmas.min() >= 0.5 * config.odometry_message_floor_sigma_rotation_rad * (1 - 1e-9)
    assert sigmas.max() <= config.odometry_bridge_sigma_translation_m * (1 + 1e-9)
    ate = backend_ate(run, backend)
    assert np.isfinite(ate) and ate < (0.2 if variance < 1 else 20.0)
