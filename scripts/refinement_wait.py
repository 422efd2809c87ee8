"""How long a loop closure waits for the refinement run it arrives during, with and without the interrupt.

The refinement run (docs/design.md §5.11) is one whole-graph Gauss-Newton step, its pattern analysed afresh
when the graph grew. A loop closure accepted while it goes sets its interrupt (``Jobs.loop_closure_accepted``),
and the solver stops at the next phase (before the linear system, the analysis, the numeric factorisation or
the step). Here, per graph size (:func:`pgo_chordal.bench.graphs.synthetic_graph`, at its chordal-GN optimum
so the step is the refinement's), the step is run as the back-end runs it -- a fresh optimizer (a new
analysis), the projected information given, the node's solver options, one iteration -- and an interrupt is
set from another thread at ``TRIALS`` times spread over the step's length ``T``. Printed: ``T``, and the wait
from the interrupt to the step's return, p50 / p95 / max, against ``T - tau`` (what the closure waits without
it). Then what not waiting would give: a closure's run -- three chordal Gauss-Newton iterations of a
``REGION``-pose graph, about the region a closure's local run optimises -- alone, and started at the interrupt
on this thread while the interrupted step ends its phase on the other (the two share the cores and the
interpreter), against the wait plus the run alone; and started at the interrupt while the step goes on in the
refinement's own process (:mod:`pgo_chordal.backend.refiner`, what the back-end runs by default: the graph
grown by a keyframe before each step, so each step analyses afresh), with the wait from the interrupt to the
step's return there. ``--graph FILE``: the first ``N`` vertices of a saved graph
instead (the node's ``~/save_graph`` of a soak replay: ``node_bench.py`` leaves it in
``OUT/<bag>_quiet/graph/graph.g2o``). ``--load``: one CPU-bound process beside it.

    python scripts/refinement_wait.py [--sizes 5000 20000 50000] [--graph FILE] [--load]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pgo_chordal.backend import BackendConfig  # noqa: E402
from pgo_chordal.backend.refiner import RefinementProcess  # noqa: E402
from pgo_chordal.bench.graphs import synthetic_graph  # noqa: E402
from pgo_chordal.core.graph import PoseGraph  # noqa: E402
from pgo_chordal.core.solver import STATUS_INTERRUPTED, Optimizer  # noqa: E402
from pgo_chordal.io.g2o import read_g2o  # noqa: E402

TRIALS = 12
REGION = 2000


def refinement_step(graph, options, information_12d, interrupt=None):
    """One refinement step as the back-end runs it on a graph that grew: a new optimizer, so a new analysis."""
    start = time.perf_counter()
    result = Optimizer(options).optimize(graph, options=options, information_12d=information_12d,
                                         interrupt=interrupt)
    return result, time.perf_counter() - start


def prefix(graph: PoseGraph, n: int) -> PoseGraph:
    """The first ``n`` vertices of ``graph`` and the edges among them (the graph when it had ``n`` keyframes)."""
    keep = (graph.edge_i < n) & (graph.edge_j < n)
    return PoseGraph.from_arrays(graph.ids[:n], graph.rotations[:n], graph.translations[:n], graph.fixed[:n],
                                 graph.ids[graph.edge_i[keep]], graph.ids[graph.edge_j[keep]],
                                 graph.measurement_rotations[keep],
                                 graph.measurement_translations[keep], graph.information[keep],
                                 kinds=graph.edge_kinds[keep], weights=graph.edge_weights[keep])


def measure(num_vertices: int, saved: PoseGraph | None) -> dict:
    options = replace(BackendConfig().solver_options(), robust_kernel="none", max_iterations=1)
    graph = synthetic_graph(num_vertices) if saved is None else prefix(saved, num_vertices)
    at_optimum = Optimizer(replace(options, max_iterations=30)).optimize(graph)
    graph.set_poses(at_optimum.rotations, at_optimum.translations)
    information_12d = Optimizer(options).information_12d(graph)
    refinement_step(graph, options, information_12d)  # MKL's first calls in this process
    lengths = [refinement_step(graph, options, information_12d)[1] for _ in range(3)]
    step = float(np.median(lengths))
    region = synthetic_graph(REGION, seed=1)
    region_options = replace(options, max_iterations=3, relative_chi2_tolerance=0.0, step_tolerance=0.0)
    region_optimizer = Optimizer(region_options)

    def closure_run() -> float:
        start = time.perf_counter()
        region_optimizer.optimize(region)
        return time.perf_counter() - start

    closure_run()
    alone = float(np.median([closure_run() for _ in range(5)]))
    waits, without, beside = [], [], []
    for tau in step * (np.arange(TRIALS) + 0.5) / TRIALS:
        flag = threading.Event()
        stepping = threading.Thread(target=refinement_step, args=(graph, options, information_12d, flag.is_set))
        stepping.start()
        time.sleep(tau)
        flag.set()
        beside.append(closure_run())
        stepping.join()
        flag = threading.Event()
        set_at = []

        def later(delay=tau, event=flag, stamp=set_at):
            time.sleep(delay)
            stamp.append(time.perf_counter())
            event.set()

        timer = threading.Thread(target=later)
        started = time.perf_counter()
        timer.start()
        result, _ = refinement_step(graph, options, information_12d, interrupt=flag.is_set)
        returned = time.perf_counter()
        timer.join()
        if result.status == STATUS_INTERRUPTED:
            waits.append(returned - set_at[0])
        else:  # the step ended before the interrupt came: nothing waited
            waits.append(0.0)
        without.append(max(step - (set_at[0] - started), 0.0))
    own_waits, own_beside = own_process(graph, options, step, closure_run)
    return {"keyframes": graph.num_vertices, "edges": graph.num_edges, "step_ms": 1e3 * step,
            "wait_ms": np.percentile(1e3 * np.array(waits), [50, 95, 100]).tolist(),
            "without_ms": np.percentile(1e3 * np.array(without), [50, 95, 100]).tolist(),
            "run_alone_ms": 1e3 * alone,
            "wait_and_run_ms": np.percentile(1e3 * (np.array(waits) + alone), [50, 95, 100]).tolist(),
            "beside_ms": np.percentile(1e3 * np.array(beside), [50, 95, 100]).tolist(),
            "own_wait_ms": np.percentile(1e3 * np.array(own_waits), [50, 95, 100]).tolist(),
            "own_beside_ms": np.percentile(1e3 * np.array(own_beside), [50, 95, 100]).tolist()}


def own_process(graph: PoseGraph, options, step: float, closure_run) -> tuple[list[float], list[float]]:
    """The refinement's step in its own process, interrupted at ``TRIALS`` times spread over ``step``: the wait
    from the interrupt to the step's return, and the closure's run started then (the child still in its phase)."""
    grown = graph.copy()
    refiner = RefinementProcess()
    waits, beside = [], []
    try:
        refiner.step(grown, grown.rotations, grown.translations, options, threading.Event())  # started, projected
        for tau in step * (np.arange(TRIALS) + 0.5) / TRIALS:
            last, new = grown.num_vertices - 1, int(grown.ids.max()) + 1  # a keyframe more: a fresh analysis
            grown.add_vertex(new, grown.rotations[last], grown.translations[last])
            grown.add_edge(int(grown.ids[last]), new, np.eye(3), np.zeros(3), np.eye(6))
            flag, set_at = threading.Event(), []
            stepping = threading.Thread(target=refiner.step,
                                        args=(grown, grown.rotations, grown.translations, options, flag))
            stepping.start()
            time.sleep(tau)
            set_at.append(time.perf_counter())
            flag.set()
            stepping.join()
            waits.append(time.perf_counter() - set_at[0])
            beside.append(closure_run())
            refiner.settle(threading.Event())  # the abandoned step's answer: the child idle again
    finally:
        refiner.close()
    return waits, beside


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 50000])
    parser.add_argument("--graph", type=Path, help="prefixes of this saved graph instead of synthetic graphs")
    parser.add_argument("--load", action="store_true", help="one CPU-bound process beside the measurement")
    args = parser.parse_args()
    saved = None if args.graph is None else read_g2o(args.graph)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.load else None
    try:
        print("| keyframes | refinement step [ms] | closure's wait without the interrupt p50 / p95 / max [ms] "
              "| with it p50 / p95 / max [ms] | closure's run alone [ms] | wait + run p50 / p95 / max [ms] "
              "| the run beside the interrupted step p50 / p95 / max [ms] "
              "| own process: wait p50 / p95 / max [ms] | the run beside its step p50 / p95 / max [ms] |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for size in args.sizes:
            row = measure(size, saved)
            print(f"| {row['keyframes']} | {row['step_ms']:.0f} | "
                  + " / ".join(f"{x:.0f}" for x in row["without_ms"]) + " | "
                  + " / ".join(f"{x:.1f}" for x in row["wait_ms"]) + f" | {row['run_alone_ms']:.1f} | "
                  + " / ".join(f"{x:.1f}" for x in row["wait_and_run_ms"]) + " | "
                  + " / ".join(f"{x:.1f}" for x in row["beside_ms"]) + " | "
                  + " / ".join(f"{x:.1f}" for x in row["own_wait_ms"]) + " | "
                  + " / ".join(f"{x:.1f}" for x in row["own_beside_ms"]) + " |", flush=True)
    finally:
        if busy is not None:
            busy.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
