"""The refinement's own process (pgo_chordal.backend.refiner, ``refinement_process``): the step it takes is the one
this process takes, on a graph that grows between steps; a loop closure's run never waits for it, even with the
child stopped mid-step; a child that dies leaves the refinement to this process, nothing lost."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from simulated import before_a_late_closure, feed, garage_messages

from pgo_chordal.backend import BackendConfig
from pgo_chordal.backend.refiner import RefinementProcess
from pgo_chordal.bench.graphs import synthetic_graph
from pgo_chordal.core.graph import PoseGraph
from pgo_chordal.core.solver import STATUS_FATAL, STATUS_INTERRUPTED, Optimizer, SolverOptions

STEP = SolverOptions(max_iterations=1)


def _same_step(ours, theirs) -> None:
    """Two results of one Gauss-Newton step: the same status and the same estimate (to the summation order of
    another MKL thread count)."""
    assert (ours.status, ours.num_iterations) == (theirs.status, theirs.num_iterations)
    assert ours.final_chi2 == pytest.approx(theirs.final_chi2, rel=1e-10)
    np.testing.assert_allclose(ours.rotations, theirs.rotations, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ours.translations, theirs.translations, rtol=0, atol=1e-8)


def _grown_by(graph: PoseGraph, full: PoseGraph, num_vertices: int) -> None:
    """Append to ``graph`` (a prefix of ``full``) ``full``'s vertices up to ``num_vertices`` and the edges among them,
    in ``full``'s order, as the back-end's mirror grows."""
    for k in range(graph.num_vertices, num_vertices):
        graph.add_vertex(k, full.rotations[k], full.translations[k])
    have = {(e.i, e.j) for e in map(graph.edge, range(graph.num_edges))}
    for e in map(full.edge, range(full.num_edges)):
        if max(e.i, e.j) < num_vertices and (e.i, e.j) not in have:
            graph.add_edge(e.i, e.j, e.rotation, e.translation, e.information, kind=e.kind)


def test_the_childs_step_is_this_process_step_while_the_graph_grows_and_weights_change():
    full = synthetic_graph(400, seed=3)
    graph = PoseGraph()
    _grown_by(graph, full, 300)
    refiner = RefinementProcess()
    try:
        R, t = graph.rotations.copy(), graph.translations.copy()
        for stage in range(3):
            ours = refiner.step(graph, R, t, STEP, threading.Event())
            _same_step(ours, Optimizer(STEP).optimize(graph, R, t, options=STEP))
            assert refiner.pid not in (None, os.getpid()) and os.getpriority(os.PRIO_PROCESS, refiner.pid) == 19
            R, t = ours.rotations, ours.translations
            if stage == 0:  # grows: 50 vertices and their edges appended
                n0 = graph.num_vertices
                _grown_by(graph, full, n0 + 50)
                R = np.concatenate([R, full.rotations[n0:n0 + 50]])
                t = np.concatenate([t, full.translations[n0:n0 + 50]])
            if stage == 1:  # three loop closures disabled (what the gate does)
                closures = np.flatnonzero(np.abs(graph.edge_i - graph.edge_j) > 1)
                assert closures.size > 3
                graph.set_edge_weight(closures[:3], 0.0)
        assert refiner.steps == 3 and not refiner.failure
        other = synthetic_graph(200, seed=5)  # another graph object: the child's copy starts afresh
        _same_step(refiner.step(other, other.rotations, other.translations, STEP, threading.Event()),
                   Optimizer(STEP).optimize(other, options=STEP))
    finally:
        refiner.close()
    assert refiner.pid is None


def test_an_exception_in_the_childs_optimiser_is_a_fatal_result_and_the_child_goes_on():
    graph = synthetic_graph(150, seed=1)
    refiner = RefinementProcess()
    try:
        broken = replace(STEP, error="no such error")
        result = refiner.step(graph, graph.rotations, graph.translations, broken, threading.Event())
        assert result.status == STATUS_FATAL and "SolverError" in result.message and "no such error" in result.message
        assert not refiner.failure
        _same_step(refiner.step(graph, graph.rotations, graph.translations, STEP, threading.Event()),
                   Optimizer(STEP).optimize(graph, options=STEP))
    finally:
        refiner.close()


def test_a_step_returns_interrupted_at_once_while_the_child_is_stopped_and_the_next_step_is_whole():
    graph = synthetic_graph(300, seed=2)
    refiner = RefinementProcess()
    try:
        refiner.step(graph, graph.rotations, graph.translations, STEP, threading.Event())  # started, warm
        interrupt, answer = threading.Event(), {}
        waiting = threading.Thread(target=lambda: answer.update(
            result=refiner.step(graph, graph.rotations, graph.translations, STEP, interrupt)))
        os.kill(refiner.pid, signal.SIGSTOP)  # the child cannot answer, nor finish a phase
        try:
            waiting.start()
            while not refiner.stepping:
                assert waiting.is_alive()
                threading.Event().wait(0.001)
            interrupt.set()
            waiting.join(30)
            assert not waiting.is_alive() and answer["result"].status == STATUS_INTERRUPTED
        finally:
            os.kill(refiner.pid, signal.SIGCONT)
        # the abandoned step's answer is read and dropped; the next step is a whole one
        _same_step(refiner.step(graph, graph.rotations, graph.translations, STEP, threading.Event()),
                   Optimizer(STEP).optimize(graph, options=STEP))
        assert not refiner.failure
    finally:
        refiner.close()


def _state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().rsplit(")", 1)[1].split()[0]


def test_an_interrupted_step_leaves_the_child_stopped_until_the_next_step():
    """The closure's run that interrupted the step has the machine alone: the child is stopped where it was (not
    only niced), and continued by the next step, which answers as this process's step."""
    graph = synthetic_graph(5000, seed=4)
    refiner = RefinementProcess()
    try:
        refiner.step(graph, graph.rotations, graph.translations, STEP, threading.Event())  # started, projected
        for _ in range(5):  # the interrupt must come while the child steps (~0.1 s), not after its answer
            interrupt, answer = threading.Event(), {}
            waiting = threading.Thread(target=lambda event=interrupt, box=answer: box.update(
                result=refiner.step(graph, graph.rotations, graph.translations, STEP, event)))
            waiting.start()
            while not refiner.stepping and waiting.is_alive():
                threading.Event().wait(0.0005)
            interrupt.set()
            waiting.join(30)
            if answer["result"].status == STATUS_INTERRUPTED:
                break
        assert answer["result"].status == STATUS_INTERRUPTED
        assert _state(refiner.pid) == "T"  # stopped
        threading.Event().wait(0.2)
        assert _state(refiner.pid) == "T"
        _same_step(refiner.step(graph, graph.rotations, graph.translations, STEP, threading.Event()),
                   Optimizer(STEP).optimize(graph, options=STEP))
        assert _state(refiner.pid) != "T" and not refiner.failure
    finally:
        refiner.close()


def test_a_drive_refined_in_the_childs_process_equals_one_refined_in_this_one():
    messages = garage_messages()
    own, here = (feed(messages, BackendConfig(refinement_process=elsewhere), refine=True)
                 for elsewhere in (True, False))
    try:
        ours, theirs = own.optimization_history(), here.optimization_history()
        assert len(ours) == len(theirs) and sum(r["refinement"] for r in ours) > 3
        for a, b in zip(ours, theirs, strict=True):
            assert (a["refinement"], a["local"], a["status"], a["iterations"], a["fallback"]) == (
                b["refinement"], b["local"], b["status"], b["iterations"], "")
            assert a["final_chi2"] == pytest.approx(b["final_chi2"], rel=1e-9)
        assert own._jobs._refiner.steps == sum(r["refinement"] for r in ours)
        assert own.statistics()["refinement_process_failures"] == 0
        np.testing.assert_allclose(own.snapshot().translations, here.snapshot().translations, rtol=0, atol=1e-7)
    finally:
        own.close()


def test_a_loop_closure_does_not_wait_for_the_refinements_process_stopped_mid_step():
    """The child is stopped (SIGSTOP) while it takes the refinement's step: the closure arriving interrupts the
    refinement at once, its run is applied with the child still stopped, and the refinement after it (the child
    running again) is the one this process would take."""
    backend, closure = before_a_late_closure(BackendConfig())
    refiner = backend._jobs._refiner
    history, estimate = backend.optimization_history(), backend.snapshot()
    refinement = {}
    worker = threading.Thread(target=lambda: refinement.update(run=backend.optimize_pending(refinement=True)))
    worker.start()
    while not refiner.stepping:  # started, the step sent
        assert worker.is_alive()
        threading.Event().wait(0.001)
    os.kill(refiner.pid, signal.SIGSTOP)
    try:
        assert backend.add_loop_closure(closure.stamp_i_ns, closure.stamp_j_ns, closure.R, closure.t,
                                        closure.covariance).accepted
        worker.join(30)
        assert not worker.is_alive() and refinement["run"] is None
        assert backend.statistics()["refinements_interrupted"] == 1
        assert backend.optimization_history() == history
        np.testing.assert_array_equal(backend.snapshot().translations, estimate.translations)
        closure_run = backend.optimize_pending()  # the child still stopped
        assert closure_run.applied and not closure_run.record["refinement"]
        assert closure_run.record["loop_closures_coalesced"] == 1
    finally:
        os.kill(refiner.pid, signal.SIGCONT)
    refined = backend.optimize_pending(refinement=True)
    assert refined.applied and refined.record["refinement"] and refined.record["iterations"] == 1
    assert not refined.record["fallback"] and refiner.steps >= 1

    here, _ = before_a_late_closure(BackendConfig(refinement_process=False))
    here.add_loop_closure(closure.stamp_i_ns, closure.stamp_j_ns, closure.R, closure.t, closure.covariance)
    here.optimize_pending()
    same = here.optimize_pending(refinement=True)
    assert refined.record["final_chi2"] == pytest.approx(same.record["final_chi2"], rel=1e-9)
    np.testing.assert_allclose(refined.optimized[1], same.optimized[1], rtol=0, atol=1e-7)
    backend.close()


def test_a_dead_refinement_process_leaves_the_refinement_to_this_process():
    backend, closure = before_a_late_closure(BackendConfig())
    first = backend.optimize_pending(refinement=True)  # in the child
    assert first.applied and not first.record["fallback"]
    refiner = backend._jobs._refiner
    os.kill(refiner.pid, signal.SIGKILL)
    refiner._process.wait(30)
    backend.add_loop_closure(closure.stamp_i_ns, closure.stamp_j_ns, closure.R, closure.t, closure.covariance)
    assert backend.optimize_pending().applied
    refined = backend.optimize_pending(refinement=True)
    assert refined.applied and refined.record["iterations"] == 1
    assert "refinement's process failed" in refined.record["fallback"]
    assert backend.statistics()["refinement_process_failures"] == 1
    assert backend.statistics()["optimizations_fatal"] == 0


def _gone(pid: int) -> bool:
    """The process ended (a zombie nobody reaps counts: it runs nothing)."""
    try:
        return _state(pid) in ("Z", "X")
    except FileNotFoundError:
        return True


def test_the_child_ends_when_its_parent_is_killed():
    script = (
        "import os, signal, sys, threading\n"
        "from pgo_chordal.backend.refiner import RefinementProcess\n"
        "from pgo_chordal.bench.graphs import synthetic_graph\n"
        "from pgo_chordal.core.solver import SolverOptions\n"
        "g = synthetic_graph(150)\n"
        "r = RefinementProcess()\n"
        "step = lambda: r.step(g, g.rotations, g.translations, SolverOptions(max_iterations=1), threading.Event())\n"
        "threading.Thread(target=step).start()\n"  # started from a thread that ends: the child outlives it
        "while r.steps == 0: threading.Event().wait(0.01)\n"
        "print(r.pid, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n")
    parent = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert parent.returncode == -signal.SIGKILL, parent.stderr
    child = int(parent.stdout.split()[0])
    deadline = time.monotonic() + 30
    while not _gone(child):
        assert time.monotonic() < deadline, f"the refinement's process {child} outlived its parent"
        time.sleep(0.05)


def test_the_back_end_interrupts_a_refinement_going_on_when_asked_and_nothing_else():
    """What the node's worker asks when it stops: the refinement returns at once (its child stopped mid-step here, so
    nothing but the interrupt can end it), not applied and still due."""
    backend, _ = before_a_late_closure(BackendConfig())
    assert not backend.interrupt_refinement()  # nothing running
    refiner = backend._jobs._refiner
    history = backend.optimization_history()
    refinement = {}
    worker = threading.Thread(target=lambda: refinement.update(run=backend.optimize_pending(refinement=True)))
    worker.start()
    while not refiner.stepping:
        assert worker.is_alive()
        threading.Event().wait(0.001)
    os.kill(refiner.pid, signal.SIGSTOP)
    try:
        assert backend.interrupt_refinement()
        worker.join(30)
        assert not worker.is_alive() and refinement["run"] is None
        assert backend.optimization_history() == history and backend.refinement_due()
    finally:
        os.kill(refiner.pid, signal.SIGCONT)
    backend.close()
